"""Control laws as pure, jittable functions (no env inside): they build on `sea_jax.sim` only.

Modules:
  `classical`: Tomei's motor-side PD with gravity compensation, quintic references.
  `dmp`: dynamic movement primitives: fit from one demonstration, rollout, feedback reference.

Policies that drive these laws from an env's state live in `sea_jax.envs.baselines`.
"""

from sea_jax.control import classical, dmp

__all__ = ["classical", "dmp"]
