"""The one agent skeleton (`sea_jax.agents.base`): shared run settings, the trainer builder and
its evaluations.

The agents' own trainers are tested in `test_ddpg.py` and `test_ppo_sac.py`; here, what they
share: the same run-setting fields (names, defaults, validation) in every registered algorithm,
the builder on a stand-in agent whose every number is known, the generic evaluation against
hand-worked returns, and DDPG's evaluation on a `SeaEnv` against TASK_SPEC's evaluator.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from sea_jax.envs import demonstration
from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation
from sea_jax.sim import model
from sea_jax.agents import base
from sea_jax.agents import ddpg
from sea_jax.agents import loop
from sea_jax.agents import registry

import probe_envs

RUN_FIELDS = ("num_timesteps", "num_envs", "episode_length", "action_repeat", "seed",
              "eval_every", "eval_episodes", "eval_seed", "eval_screen", "stop_success_rate",
              "num_devices")
CONFIG_CLASSES = sorted({algo.load()[1] for algo in registry.ALGOS.values()},
                        key=lambda c: c.__name__)


# --------------------------------------------------------------------------------- settings


@pytest.mark.parametrize("cls", CONFIG_CLASSES, ids=lambda c: c.__name__)
def test_every_agent_config_has_the_run_settings_under_the_same_names(cls):
  assert issubclass(cls, base.RunConfig)
  names = [f.name for f in dataclasses.fields(cls)]
  assert names[:len(RUN_FIELDS)] == list(RUN_FIELDS)
  config = cls()
  # TASK_SPEC's evaluation by default: 256 episodes from the fixed seed.
  assert (config.eval_episodes, config.eval_seed) == (evaluation.EVAL_EPISODES,
                                                      evaluation.EVAL_SEED)
  # Brax's names where Brax has them; no agent keeps a name of its own for them.
  assert {"discounting", "reward_scaling"} <= set(names)
  assert not {"discount", "reward_scale", "num_eval_envs"} & set(names)
  assert config.env_steps_per_chunk >= 1


@pytest.mark.parametrize("field, value", [
    ("num_timesteps", 0), ("num_envs", True), ("episode_length", 0), ("action_repeat", 1.0),
    ("seed", -1), ("eval_every", -1), ("eval_episodes", 0), ("eval_seed", None),
    ("eval_screen", -1), ("eval_screen", 256), ("stop_success_rate", 1.5), ("stop_success_rate", float("nan")), ("num_devices", 0)])
@pytest.mark.parametrize("cls", CONFIG_CLASSES, ids=lambda c: c.__name__)
def test_run_settings_are_validated_once_for_every_agent(cls, field, value):
  with pytest.raises(ValueError, match=f"^{field}: got "):
    cls(**{field: value})


def test_run_config_leaves_the_chunk_size_to_the_agent():
  with pytest.raises(NotImplementedError, match="RunConfig"):
    base.RunConfig().env_steps_per_chunk


def test_layout_needs_an_episode_length():
  env = probe_envs.PointMass()
  env.episode_length = None  # an env without a time limit of its own
  with pytest.raises(ValueError, match="episode_length: got None .* set DDPGConfig.episode_length"):
    base.make_layout(ddpg.DDPGConfig(), env)
  layout = base.make_layout(ddpg.DDPGConfig(episode_length=30), env)
  assert layout.episode_length == 30 and layout.num_devices == jax.device_count()
  assert layout.local(64) == 64 // jax.device_count()


def test_layout_warns_where_a_shorter_time_limit_meets_an_observed_time():
  # The eval env observes t / T over its 500 steps; 250-step training episodes never show the
  # policy t / T > 0.5 (PPO on reach ended at 2% success so): a warning names the fix.
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach"))
  with pytest.warns(UserWarning, match=r"episode_length: 250 training steps against the "
                    r"evaluation's 500.*EnvConfig\(observe_time=False\)"):
    layout = base.make_layout(ddpg.DDPGConfig(episode_length=250), env)
  assert layout.episode_length == 250 and layout.eval_env.episode_length == 500
  still = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", observe_time=False))
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # no warning: the time is not observed, or the lengths agree
    base.make_layout(ddpg.DDPGConfig(episode_length=250), still)
    base.make_layout(ddpg.DDPGConfig(episode_length=500), env)
    base.make_layout(ddpg.DDPGConfig(), env)


def test_layout_refuses_more_devices_than_exist():
  with pytest.raises(ValueError, match="num_devices"):
    base.make_layout(ddpg.DDPGConfig(num_devices=jax.device_count() + 1), probe_envs.PointMass())


def test_off_policy_agents_share_the_replay_settings():
  from sea_jax.agents import sac
  for cls in (sac.SACConfig, ddpg.DDPGConfig):
    assert issubclass(cls, base.OffPolicyConfig)
    config = cls(num_envs=8, action_repeat=5, steps_per_chunk=10)
    assert (config.env_steps_per_step, config.env_steps_per_chunk) == (40, 400)  # 8 x 5, x 10
    with pytest.raises(ValueError, match="^replay_size: got 100, must be >= batch_size"):
      cls(replay_size=100, batch_size=128)
    with pytest.raises(ValueError, match="^grad_updates_per_step: got 0"):
      cls(grad_updates_per_step=0)


def test_make_learn_runs_the_updates_only_once_learning():
  # update: the state counts its calls; its metric is the count before the call.
  learn = base.make_learn(lambda n, rng: (n + 1, {"a": n.astype(jnp.float32)}), num_updates=3,
                          metric_keys=("a",))
  n, metrics = jax.jit(learn)(jnp.int32(0), jax.random.PRNGKey(0), jnp.bool_(True))
  assert int(n) == 3 and float(metrics["a"]) == 1.0  # mean of 0, 1, 2
  n, metrics = jax.jit(learn)(jnp.int32(0), jax.random.PRNGKey(0), jnp.bool_(False))
  assert int(n) == 0 and float(metrics["a"]) == 0.0
  # A chunk's means count only the steps that learned: (2 + 4) / 2 = 3; none learned: 0.
  m = {"learning": jnp.array([0.0, 1.0, 1.0]), "a": jnp.array([0.0, 2.0, 4.0])}
  assert float(base.learning_means(m, ("a",))["train/a"]) == 3.0
  m = {"learning": jnp.zeros(3), "a": jnp.zeros(3)}
  assert float(base.learning_means(m, ("a",))["train/a"]) == 0.0


# --------------------------------------------------------------------------------- builder


class _Counts(NamedTuple):
  count: jax.Array  # [] int32 chunks done
  w: jax.Array  # [] the stand-in agent's "parameter"


def test_build_trainer_on_a_stand_in_agent():
  # An agent whose state is a counter and one number: the builder must lay it out on the mesh,
  # give its outputs strong dtypes, read it on the host and evaluate it.
  env = probe_envs.Counter(episode_length=6, terminate_at=3)
  config = ddpg.DDPGConfig(eval_episodes=64, action_repeat=2, eval_seed=5)
  layout = base.make_layout(config, env)

  def init(rng):
    del rng
    return _Counts(count=jnp.zeros((), jnp.int32), w=jnp.asarray(0.5))  # w weakly typed

  def chunk(state):
    return _Counts(count=state.count + 1_000_000, w=state.w * 2), {"train/w": state.w}

  def make_policy(params, deterministic=True):
    return lambda obs, rng=None: (jnp.zeros(obs.shape[:-1] + (1,)) + params["w"], {})

  trainer = base.build_trainer(config, layout, base.Agent(
      init=init, chunk=chunk, state_specs=_Counts(count=P(), w=P()), make_policy=make_policy,
      policy_params=lambda s: {"w": s.w}, steps=lambda s: s.count, env_steps_per_step=10_000))
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  assert not state.w.weak_type  # strong dtypes, so a chunk's output has its input's type
  state, metrics = jax.jit(trainer.chunk)(state)
  assert float(metrics["train/w"]) == 0.5
  # 1e6 counts of 1e4 env steps: 1e10, past int32, computed on the host in Python ints.
  assert trainer.env_steps(state) == 10_000_000_000
  params = trainer.policy_params(state)
  assert isinstance(params["w"], np.ndarray) and float(params["w"]) == 1.0
  # Counter, 6-step episodes, each action held 2 steps (3 decisions); rewards are the step
  # count t. Episodes with k = 0 run to the time limit: 1 + 2 + ... + 6 = 21. Those with k = 1
  # terminate at t = 3, inside the second decision: 1 + 2 + 3 = 6 (t = 4, stepped within the
  # held action after the done, and the third decision are not counted).
  keys = jax.random.split(jax.random.PRNGKey(5), 64)
  k = np.array([float(env.reset(key).obs[1]) for key in keys])
  assert 0 < k.sum() < 64
  expected = np.mean(np.where(k > 0, 6.0, 21.0))
  ev = jax.device_get(jax.jit(trainer.evaluate_params)(params))
  assert float(ev["eval/episode_reward"]) == pytest.approx(expected, abs=1e-5)
  assert float(jax.jit(trainer.evaluate)(state)["eval/episode_reward"]) == pytest.approx(expected,
                                                                                          abs=1e-5)
  assert trainer.mesh is layout.mesh and trainer.config is config


def test_generic_evaluation_sums_env_metrics_per_episode():
  # PointMass sets `success` at the last step only: its episode sum is the outcome, and the
  # metric's mean over episodes a success rate in [0, 1]; `distance` is summed over the steps.
  env = probe_envs.PointMass(episode_length=10)
  evaluate = base.generic_evaluation(env, lambda p, deterministic=True: (
      lambda obs, rng=None: (jnp.zeros(obs.shape[:-1] + (1,)), {})), num_episodes=32, seed=0,
      episode_length=10, action_repeat=1)
  ev = jax.device_get(jax.jit(evaluate)(None))
  assert set(ev) == {"eval/episode_reward", "eval/episode_success", "eval/episode_distance"}
  assert 0.0 <= float(ev["eval/episode_success"]) <= 1.0
  # Zero force from rest: the mass stays put, 10 steps of |x - g| and no action cost.
  assert float(ev["eval/episode_reward"]) == pytest.approx(-float(ev["eval/episode_distance"]),
                                                           rel=1e-6)


# --------------------------------------------------------------------------------- TASK_SPEC


@pytest.mark.parametrize("algo", ["ppo", "sac", "ddpg", "demo-dpg"])
def test_every_agent_evaluates_by_task_spec_on_a_sea_env(algo, monkeypatch):
  # Training on 10-step episodes; the evaluation must be TASK_SPEC's (`loop.task_spec_evaluation`)
  # on the task's full 500 steps, from the fixed evaluation seed, in the trainer's `policy_env`
  # (the task's env itself, or demo-dpg's DMPWrapper), and be what the trainer's
  # `evaluate_params` runs. (That function against `evaluation.evaluate`: the PPO learning test
  # in `test_ppo_sac.py`.)
  calls = []

  def spy(eval_env, make_policy, num_episodes, seed, policy_env=loop.same_env, screen=0,
          target=evaluation.SOLVE_RATE):
    calls.append((eval_env, num_episodes, seed, policy_env, screen, target))
    return lambda params: {"eval/spy": params}

  monkeypatch.setattr(loop, "task_spec_evaluation", spy)
  env = env_lib.SeaEnv(env_lib.EnvConfig(arm=model.ArmConfig(timestep=0.01), substeps=1,
                                         backend="fused", episode_length=10))
  module, config_cls = registry.ALGOS[algo].load()
  trainer = module.make_trainer(config_cls(num_envs=8, eval_episodes=4), env)
  module.make_trainer(config_cls(num_envs=8, eval_episodes=4, eval_screen=2,
                                 stop_success_rate=0.75), env)
  [(eval_env, num_episodes, seed, policy_env, screen, target), screened] = calls
  assert isinstance(eval_env, env_lib.SeaEnv) and eval_env.episode_length == 500
  assert (num_episodes, seed, screen, target) == (4, evaluation.EVAL_SEED, 0, 0.9)
  assert screened[1:3] + screened[4:] == (4, evaluation.EVAL_SEED, 2, 0.75)  # held to the stop
  assert policy_env is trainer.policy_env
  acting_env = policy_env(eval_env, None)  # demo-dpg without learn_dmp: the fitted DMP
  if algo == "demo-dpg":
    assert isinstance(acting_env, demonstration.DMPWrapper) and acting_env.env is eval_env
  else:
    assert acting_env is eval_env
  assert trainer.evaluate_params("params") == {"eval/spy": "params"}
