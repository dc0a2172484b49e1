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
  """

  module: str
  config: str
  fixed: tuple[tuple[str, Any], ...] = ()
  short_episodes: bool = False

  def load(self) -> tuple[Any, type]:
    """`(module, config class)`, imported on first use."""
    module = importlib.import_module(self.module)
    return module, getattr(module, self.config)


ALGOS: dict[str, Algo] = {
    "ppo": Algo("sea_jax.agents.ppo", "PPOConfig", short_episodes=True),
    "sac": Algo("sea_jax.agents.sac", "SACConfig", short_episodes=True),
    "ddpg": Algo("sea_jax.agents.ddpg", "DDPGConfig", (("td3", False),), short_episodes=True),
    "td3": Algo("sea_jax.agents.ddpg", "DDPGConfig", (("td3", True),), short_episodes=True),
    "demo-dpg": Algo("sea_jax.agents.demo_dpg", "DemoDPGConfig"),
}
"""Every algorithm, by the name the CLI and the benchmarks use."""


def short_episodes(algo: str, task: str) -> tuple[dict[str, Any], dict[str, Any]]:
  """`(env fields, agent fields)` that `algo` trains `task` with: `base.short_episodes(task)`
  for an algorithm of `ALGOS` with `short_episodes` (PPO, SAC, DDPG, TD3), `({}, {})` for any
  other name (demo-dpg, or a benchmark's row such as `ddpg_guided`). `sea-jax train` and the
  time-to-solve benchmark both start from it."""
  spec = ALGOS.get(algo)
  if spec is None or not spec.short_episodes:
    return {}, {}
  from sea_jax.agents import base  # jax and the envs only where an algorithm is set up
  return base.short_episodes(task)
