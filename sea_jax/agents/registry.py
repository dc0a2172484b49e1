"""The learning algorithms by name: where each one's trainer and config live.

The `sea-jax` command, the benchmarks and the tests look an algorithm up here, so adding a learner
is one entry: a module with `make_trainer(config, env)` and its config dataclass.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any


@dataclasses.dataclass(frozen=True)
class Algo:
  """Where an algorithm's trainer lives.

  Attributes:
    module: the module with `make_trainer(config, env)` and the config class.
    config: name of the config dataclass in `module`.
    fixed: config fields this algorithm name implies (TD3 is DDPG with `td3=True`).
    short_episodes: `sea-jax train` starts it on the tasks of `base.SHORT_EPISODES` with their
      shorter training episodes and the elapsed time unobserved (`base.short_episodes`), as
      measured for it; False: the task's full episodes.
    task_settings: `(task, ((field, value), ...))` pairs: config fields measured to learn that
      task faster with this algorithm than its module's settings do (the time-to-solve table's
      rows; README, "Settings per task"), over the module's and below any flag.
  """

  module: str
  config: str
  fixed: tuple[tuple[str, Any], ...] = ()
  short_episodes: bool = False
  task_settings: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

  def load(self) -> tuple[Any, type]:
    """`(module, config class)`, imported on first use."""
    module = importlib.import_module(self.module)
    return module, getattr(module, self.config)


ALGOS: dict[str, Algo] = {
    # PPO `seed`: 128 envs instead of 512 (each rollout a quarter of the samples, reused by the
    # same 8 SGD passes) solved after 0.37-0.70 M env steps instead of 0.98-1.80 M, in about half
    # the training time after the first chunk (training seeds 0-4 alternated with 512 in one
    # hour, session 29; in position mode too, seeds 0-2); `reach` with 128 or 256 envs needed
    # more env steps and more time.
    "ppo": Algo("sea_jax.agents.ppo", "PPOConfig", short_episodes=True,
                task_settings=(("seed", (("num_envs", 128),)),)),
    "sac": Algo("sea_jax.agents.sac", "SACConfig", short_episodes=True),
    # DDPG `seed`: target networks that follow twice as fast (tau 0.02, `SEA_SETTINGS`' 0.01)
    # solved after 0.74x the env steps (median of training seeds 0-4, session 26), and 0.77x
    # the env steps in 0.70x the time beside 0.01 in one hour (seeds 0-2, session 27); TD3
    # `seed` and both on `reach` were not faster with it, so it is DDPG's on `seed` alone.
    "ddpg": Algo("sea_jax.agents.ddpg", "DDPGConfig", (("td3", False),), short_episodes=True,
                 task_settings=(("seed", (("tau", 0.02),)),)),
    # TD3 `seed`: the actor and the targets updated at every critic step (policy_delay 1, TD3's
    # 2 elsewhere) solved after 0.66x the env steps in 0.69x the time beside 2 in one hour
    # (every one of training seeds 0-2 fewer, session 27).
    "td3": Algo("sea_jax.agents.ddpg", "DDPGConfig", (("td3", True),), short_episodes=True,
                task_settings=(("seed", (("policy_delay", 1),)),)),
    "demo-dpg": Algo("sea_jax.agents.demo_dpg", "DemoDPGConfig"),
}
"""Every algorithm, by the name the CLI and the benchmarks use."""


def task_defaults(algo: str, task: str) -> tuple[dict[str, Any], dict[str, Any]]:
  """`(env fields, agent fields)` that `algo` trains `task` with, over the module's settings:
  `base.short_episodes(task)` for an algorithm of `ALGOS` with `short_episodes` (PPO, SAC, DDPG,
  TD3), then its `task_settings` for the task; `({}, {})` for any other name (demo-dpg, or a
  benchmark's row such as `ddpg_guided`). `sea-jax train` and the time-to-solve benchmark both
  start from it, so the table measures what the command trains."""
  spec = ALGOS.get(algo)
  if spec is None:
    return {}, {}
  env_fields: dict[str, Any] = {}
  agent_fields: dict[str, Any] = {}
  if spec.short_episodes:
    from sea_jax.agents import base  # jax and the envs only where an algorithm is set up
    env_fields, agent_fields = base.short_episodes(task)
  agent_fields = {**agent_fields, **dict(dict(spec.task_settings).get(task, ()))}
  return env_fields, agent_fields
