"""sea_jax: JAX-accelerated learning of controllers for series-elastic-actuated robot arms.

The subpackages are layers; each imports only the ones below it (a test checks it):

    app      the `sea-jax` command: CLI, training session, run directories, plots
    agents   learners (PPO, SAC, DDPG/TD3) and their shared loop, networks, replay, devices
    envs     TASK_SPEC's tasks as Brax envs, evaluation, wrappers, randomization, baselines, Gymnasium
    control  pure control laws: Tomei's PD, quintic references, dynamic movement primitives
    sim      the MJCF arm, pure SEA dynamics, the fused physics backend, offscreen rendering

Import modules, not names:

    from sea_jax.sim import model, dynamics
    from sea_jax.control import dmp, classical
    from sea_jax.envs import env, evaluation, baselines
    from sea_jax.agents import ppo, sac, ddpg

`import sea_jax` itself is light; `sea_jax.sim`, `sea_jax.envs`, ... load on first attribute access.
"""

import importlib as _importlib

__version__ = "0.1.0"
__all__ = ["sim", "control", "envs", "agents", "app"]


def __getattr__(name):  # PEP 562: subpackages on first use, so `import sea_jax` stays cheap
  if name in __all__:
    return _importlib.import_module(f"sea_jax.{name}")
  raise AttributeError(f"module 'sea_jax' has no attribute {name!r}")
