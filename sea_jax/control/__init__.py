"""Control laws as pure, jittable functions (no env inside): they build on `sea_jax.sim` only.

Modules:
  `classical`: Tomei's motor-side PD with gravity compensation, quintic references.
  `dmp`: dynamic movement primitives: fit from one demonstration, rollout, feedback reference.
  `ilqr`: control-limited iterative LQR (box QP of Tassa et al. 2014), time-varying linear
    controllers.
  `linear_models`: time-varying Gaussian linear dynamics fitted across a batch of rollouts.

Policies that drive these laws from an env's state live in `sea_jax.envs.baselines`.
"""

from sea_jax.control import classical, dmp, ilqr, linear_models

__all__ = ["classical", "dmp", "ilqr", "linear_models"]
