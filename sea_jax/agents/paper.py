"""The source paper's training setup, and the causes of its failure one at a time.

Clark, Guan and Kamat trained DDPG and KL-penalty PPO on the SEA arm's `seed` task in PyBullet:
DDPG "converged almost immediately to torque outputs of only maximum or minimum values", PPO never
converged. This module names their setup as a preset and lists what this project does
differently, as switchable causes, for the reproduction study (`benchmarks/seed_paper.py`):

    from sea_jax.agents import paper
    env_config, config = paper.setup("ddpg")                      # the paper's setup
    env_config, config = paper.setup("ddpg", ("real_rotors",))     # one cause switched
    env_config, config = paper.setup("ppo", paper.CAUSES)         # all of them

The paper's setup (`PAPER_ENV` and `PAPER_SETTINGS`): the `seed` task in torque mode; the rotors
massless and clamped at PyBullet's 100 rad/s (`sea_jax.sim.model.pybullet_defect`, a DEFECT
REPRODUCTION); eq. (3)'s reward, `1/x + h(x)`; one env; action repeat 1 (a new torque every
10 ms); no observation normalization; Ornstein-Uhlenbeck exploration for DDPG with one gradient
step per env step (their Algorithm 1); for PPO the adaptive-KL-penalty objective (Schulman et al.
2017, sec. 4) on batches of one env's 2048 steps, one minibatch.

Each cause switches one of those to this project's choice (the settings its agents solve `seed`
with, `ddpg.SEA_SETTINGS` and PPO's torque-mode settings for `seed` with 16 SGD passes):
`real_rotors` (the arm's real rotor inertias, no clamp), `shaped_reward` (the bounded shaped
reward), `parallel_envs` (128 envs and 2 gradient steps per vectorized step for DDPG; 512 envs,
unrolls of 16 steps and 8 minibatches for PPO), `action_repeat` (each action held for 5 control
steps), `obs_normalization` (running mean/std of the observations). Everything else stays as in
the paper's setup in every row (DDPG's OU noise, PPO's KL penalty), and as the project's settings
where the paper says nothing (network sizes, learning rates, discount, batch size).
"""

from __future__ import annotations

import dataclasses
import types
from typing import Any, Iterable, Mapping

from sea_jax.agents import registry
from sea_jax.envs import env as env_lib
from sea_jax.sim import model as model_lib

ALGOS = ("ddpg", "ppo")
"""The paper's two learners: DDPG (`sea_jax.agents.ddpg`) and KL-penalty PPO
(`sea_jax.agents.ppo`)."""

PAPER_ENV: Mapping[str, Any] = types.MappingProxyType(dict(
    task="seed", action_mode="torque", reward="paper", arm=model_lib.pybullet_defect()))
"""`EnvConfig` fields of the paper's simulation: `seed` in torque mode, eq. (3)'s reward, massless
rotors with PyBullet's velocity clamp (a defect reproduction, `model.pybullet_defect`)."""

PAPER_SETTINGS: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "ddpg": types.MappingProxyType(dict(
        num_envs=1, action_repeat=1, normalize_observations=False, exploration_noise="ou",
        grad_updates_per_step=1)),
    "ppo": types.MappingProxyType(dict(
        objective="kl_penalty", num_envs=1, action_repeat=1, normalize_observations=False,
        unroll_length=2048, num_minibatches=1, iterations_per_chunk=1)),
})
"""Agent config fields of the paper's training setup, per learner, over `_PROJECT` (one env, no
observation normalization, action repeat 1; OU noise and one gradient step per env step for
DDPG; the KL-penalty objective for PPO)."""

_PROJECT: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "ddpg": types.MappingProxyType(dict(
        exploration_noise="ou", actor_learning_rate=1e-3, critic_learning_rate=1e-3)),
    "ppo": types.MappingProxyType(dict(
        objective="kl_penalty", action_repeat=5, discounting=0.95, unroll_length=16)),
})
"""The project's settings the presets start from (besides `ddpg.SEA_SETTINGS` / `PPOConfig()`),
as the reproduction study measured them: PPO's torque-mode settings (`ppo.TORQUE_SETTINGS` with
16 SGD passes; the time-to-solve table runs 8 since session 17), DDPG's step sizes 1e-3
(`SEA_SETTINGS` has 3e-3 since session 23); the paper's noise and objective, which every row
keeps."""

CAUSES = ("real_rotors", "shaped_reward", "parallel_envs", "action_repeat", "obs_normalization")
"""The paper's choices that this project makes differently, each switchable on its own."""

_CAUSE_ENV: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "real_rotors": {"arm": model_lib.ArmConfig()},
    "shaped_reward": {"reward": "shaped"},
})

_CAUSE_AGENT: Mapping[str, Mapping[str, Mapping[str, Any]]] = types.MappingProxyType({
    "parallel_envs": {"ddpg": dict(num_envs=128, grad_updates_per_step=2),
                      "ppo": dict(num_envs=512, unroll_length=16, num_minibatches=8,
                                  iterations_per_chunk=4)},
    "action_repeat": {"ddpg": dict(action_repeat=5), "ppo": dict(action_repeat=5)},
    "obs_normalization": {"ddpg": dict(normalize_observations=True),
                          "ppo": dict(normalize_observations=True)},
})


def setup(algo: str, causes: Iterable[str] = (), **config_overrides
          ) -> tuple[env_lib.EnvConfig, Any]:
  """`(env_config, agent_config)` of the paper's setup with `causes` switched to this project's.

  Args:
    algo: 'ddpg' or 'ppo' (the KL-penalty PPO).
    causes: names from `CAUSES`, each switched to the project's choice.
    **config_overrides: further agent config fields (e.g. `seed`, `num_timesteps`), applied last.
  """
  if algo not in ALGOS:
    raise ValueError(f"algo: got {algo!r}, allowed {ALGOS}")
  causes = tuple(causes)
  for c in causes:
    if c not in CAUSES:
      raise ValueError(f"causes: got {c!r}, allowed {CAUSES}")
  env_fields = dict(PAPER_ENV)
  agent_fields = {**_project(algo), **PAPER_SETTINGS[algo]}
  for c in causes:
    env_fields.update(_CAUSE_ENV.get(c, {}))
    agent_fields.update(_CAUSE_AGENT.get(c, {}).get(algo, {}))
  agent_fields.update(config_overrides)
  return env_lib.EnvConfig(**env_fields), _config_class(algo)(**agent_fields)


def _project(algo: str) -> dict[str, Any]:
  module, _ = registry.ALGOS[algo].load()
  return {**getattr(module, "SEA_SETTINGS", {}), **_PROJECT[algo]}


def _config_class(algo: str) -> type:
  return registry.ALGOS[algo].load()[1]


def describe(algo: str, causes: Iterable[str] = ()) -> dict[str, Any]:
  """The fields a row of the study changes from the paper's setup (for tables and logs)."""
  env_config, config = setup(algo, causes)
  paper_env, paper_config = setup(algo)
  return {"env": {f.name: getattr(env_config, f.name) for f in dataclasses.fields(env_config)
                  if getattr(env_config, f.name) != getattr(paper_env, f.name)},
          "agent": {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                    if getattr(config, f.name) != getattr(paper_config, f.name)}}
