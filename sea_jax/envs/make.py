"""`make_env(config)`: the env of any TASK_SPEC task, the class chosen by `config.task`."""

from __future__ import annotations

from sea_jax.envs import env as env_lib, insert

ENV_CLASSES = {"seed": env_lib.SeaEnv, "reach": env_lib.SeaEnv, "reach-payload": env_lib.SeaEnv,
               "insert": insert.InsertEnv}
"""The env class of each task (`env_lib.TASKS`)."""


def make_env(config: env_lib.EnvConfig | None = None) -> env_lib.SeaEnv:
  """The env of `config.task` (`SeaEnv`, or `insert.InsertEnv` for `insert`).

  Args:
    config: the env's settings; `EnvConfig()` (reach) if None.

  Raises:
    ValueError: an invalid config (see `EnvConfig`), or a task without an env class here.
  """
  config = config or env_lib.EnvConfig()
  cls = ENV_CLASSES.get(config.task)
  if cls is None:
    raise ValueError(f"task: got {config.task!r}, make_env knows {tuple(ENV_CLASSES)}")
  return cls(config)
