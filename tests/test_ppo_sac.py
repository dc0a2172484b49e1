"""PPO and SAC trainers: config validation, the chunk's bookkeeping and determinism, learning.

The runs use a cheap SEA configuration: `reach` in position mode on the fused backend, with the
physics at 10 ms and one substep per control step (the same 100 Hz control, 10x fewer physics
steps than TASK_SPEC's 1 ms x 10, and much the same behaviour: the goal-copying policy succeeds
about as often). (DDPG and TD3: `tests/test_ddpg.py`; several devices and processes:
`tests/test_distributed.py`.)
"""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation
from sea_jax.sim import model
from sea_jax.agents import loop
from sea_jax.agents import ppo
from sea_jax.agents import sac

import probe_envs


def cheap_env(**overrides) -> env_lib.SeaEnv:
  """`reach`, position mode, fused backend, 10 ms physics steps, one per control step."""
  return env_lib.SeaEnv(env_lib.EnvConfig(arm=model.ArmConfig(timestep=0.01), substeps=1,
                                          backend="fused", **overrides))


TINY_PPO = dict(num_envs=8, action_repeat=1, unroll_length=4, num_minibatches=2,
                num_updates_per_batch=2, iterations_per_chunk=2, policy_hidden_sizes=(16,),
                value_hidden_sizes=(16,), eval_episodes=4)
TINY_SAC = dict(num_envs=8, action_repeat=1, steps_per_chunk=10, grad_updates_per_step=2,
                batch_size=16, replay_size=1024, min_replay_size=32, hidden_sizes=(16,),
                eval_episodes=4)
"""Tiny runs, one control step per action, for exact bookkeeping."""


# --------------------------------------------------------------------------------- configs


@pytest.mark.parametrize("field, value", [
    ("num_envs", 0), ("num_envs", 6), ("unroll_length", 0), ("discounting", 1.0),
    ("gae_lambda", 1.5), ("learning_rate", 0.0), ("max_grad_norm", -1.0),
    ("activation", "sigmoid"), ("distribution", "beta"), ("policy_hidden_sizes", (0,)),
    ("value_hidden_sizes", [64]), ("stop_success_rate", 1.5), ("episode_length", 0),
    ("iterations_per_chunk", 1.5), ("learning_rate_schedule", "cosine"), ("desired_kl", 0.0),
    ("action_repeat", 0)])
def test_ppo_config_rejects_bad_values_naming_the_field(field, value):
  # num_envs=6 does not divide into the default 8 minibatches.
  with pytest.raises(ValueError, match=field):
    ppo.PPOConfig(**{field: value})


@pytest.mark.parametrize("field, value", [
    ("num_envs", 0), ("batch_size", 0), ("discounting", -0.1), ("tau", 0.0), ("tau", 1.5),
    ("replay_size", 100), ("min_replay_size", -1), ("hidden_sizes", (32, 0)),
    ("activation", "gelu"), ("learning_rate", -1e-3), ("num_devices", 0)])
def test_sac_config_rejects_bad_values_naming_the_field(field, value):
  with pytest.raises(ValueError, match=field):
    sac.SACConfig(**{field: value})


def test_make_trainer_rejects_more_devices_than_exist():
  with pytest.raises(ValueError, match="num_devices"):
    ppo.make_trainer(ppo.PPOConfig(num_devices=jax.device_count() + 1), cheap_env())
  with pytest.raises(ValueError, match="num_devices"):
    sac.make_trainer(sac.SACConfig(num_devices=jax.device_count() + 1), cheap_env())


def test_brax_kwargs_give_one_rollout_per_training_step():
  kwargs = ppo.brax_kwargs(ppo.PPOConfig(num_envs=256, num_minibatches=4))
  # Brax's training step collects batch_size * num_minibatches / num_envs rollouts: one here.
  assert kwargs["batch_size"] * kwargs["num_minibatches"] == kwargs["num_envs"] == 256


def test_sac_target_entropy_follows_the_action_mode():
  # Torque commands need more exploration than link-angle references (see sac.SACConfig).
  assert sac.default_target_entropy(cheap_env(action_mode="torque")) == 0.0
  assert sac.default_target_entropy(cheap_env(action_mode="position")) == -3.0
  assert sac.default_target_entropy(probe_envs.PointMass(episode_length=5)) == -1.0


def test_evaluation_env_has_the_task_length_even_when_training_is_shorter():
  short = cheap_env(episode_length=50)
  assert short.episode_length == 50
  assert loop.full_length_env(short).episode_length == 500  # TASK_SPEC's reach
  full = cheap_env()
  assert loop.full_length_env(full) is full


# --------------------------------------------------------------------------------- chunks


def _run(trainer, chunks, seed):
  state = jax.jit(trainer.init)(jax.random.PRNGKey(seed))
  chunk = jax.jit(trainer.chunk)
  metrics = []
  for _ in range(chunks):
    state, m = chunk(state)
    metrics.append(jax.device_get(m))
  return state, metrics, chunk


def _assert_same(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)  # bitwise


def test_ppo_chunk_no_recompile_bookkeeping_and_same_seed_same_run():
  # 6-step episodes, so that the 2 x 2 x 4 steps cross auto-resets; unstaggered, so that all
  # envs end theirs together.
  trainer = ppo.make_trainer(ppo.PPOConfig(**TINY_PPO, stagger_episodes=False),
                             cheap_env(episode_length=6))
  state_a, metrics_a, chunk = _run(trainer, 2, seed=3)
  assert chunk._cache_size() == 1  # the second call reused the first's compilation
  # 2 chunks x 2 iterations; each 2 SGD passes x 2 minibatches = 16 Adam steps.
  assert int(state_a.iterations) == 4
  assert trainer.env_steps(state_a) == 4 * 8 * 4
  assert int(state_a.opt_state[1].count) == 16  # clipping, then Adam with the adaptive step
  assert 1e-5 <= float(state_a.opt_state[1].hyperparams["learning_rate"]) <= 1e-2
  assert int(state_a.normalizer.count.lo) == 4 * 8 * 4
  # 16 steps of each env with 6-step episodes: episodes end at steps 6 and 12, 2 per env (16 in
  # all), one of them in the first chunk (8 steps).
  assert metrics_a[0]["train/episodes"] == 8 and metrics_a[1]["train/episodes"] == 8
  assert metrics_a[0]["train/episode_length"] == 6
  state_b, metrics_b, _ = _run(trainer, 2, seed=3)
  _assert_same(metrics_a, metrics_b)
  _assert_same(state_a, state_b)
  _, metrics_c, _ = _run(trainer, 1, seed=4)
  assert metrics_c[0]["train/total_loss"] != metrics_a[0]["train/total_loss"]
  floats = [x for x in jax.tree.leaves(state_a) if jnp.issubdtype(x.dtype, jnp.floating)]
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in floats)


def test_ppo_shuffles_each_rollout_once_for_all_its_fields():
  # `jax.random.permutation(key, x)` per field computed the same permutation once per field
  # (9 here), each its own Threefry loops and sort in the compiled chunk (session 28: 851
  # kernels of PPO `seed`'s chunk, 707 with one). The lowered chunk calls JAX's shuffle once
  # per SGD pass body and takes every field at its indices.
  trainer = ppo.make_trainer(ppo.PPOConfig(**TINY_PPO), cheap_env())
  state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
  text = jax.jit(trainer.chunk).lower(state).as_text()
  assert text.count("call @_shuffle(") == 1
  # Each field taken at the indices (one lowered function per shape: `_take`, `_take_0`, ...).
  assert len(re.findall(r"call @_take(_\d+)?\(", text)) >= 5


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_a_run_resumed_from_a_host_copy_of_its_state_ends_the_same(algo):
  # Everything a run carries is in TrainState: a run stopped after one chunk, copied to numpy
  # (what a checkpoint stores) and continued, ends bitwise as one that ran straight through.
  module, config = {"ppo": (ppo, ppo.PPOConfig(**TINY_PPO)),
                    "sac": (sac, sac.SACConfig(**TINY_SAC))}[algo]
  trainer = module.make_trainer(config, cheap_env(episode_length=6))
  straight, metrics, chunk = _run(trainer, 2, seed=5)
  first, _, _ = _run(trainer, 1, seed=5)
  saved = jax.device_get(first)
  # Restored onto the state's own layout (as orbax restores into a target state).
  restored = jax.tree.map(lambda x, like: jax.device_put(x, like.sharding), saved, first)
  resumed, resumed_metrics = chunk(restored)
  _assert_same(straight, resumed)
  _assert_same(metrics[1], jax.device_get(resumed_metrics))
  assert chunk._cache_size() == 1  # the restored state fits the compiled chunk


def test_ppo_staggers_first_episodes():
  config = ppo.PPOConfig(**{**TINY_PPO, "num_envs": 64, "action_repeat": 5})
  trainer = ppo.make_trainer(config, cheap_env(episode_length=100))
  steps = np.asarray(jax.jit(trainer.init)(jax.random.PRNGKey(0)).env_state.info["steps"])
  # Random multiples of action_repeat in [0, 100): the first episodes end at different times.
  assert np.all(steps % 5 == 0) and steps.min() >= 0 and steps.max() < 100
  assert len(np.unique(steps)) > 10
  unstaggered = ppo.make_trainer(dataclasses.replace(config, stagger_episodes=False),
                                 cheap_env(episode_length=100))
  assert not np.any(jax.jit(unstaggered.init)(jax.random.PRNGKey(0)).env_state.info["steps"])


def test_sac_chunk_no_recompile_bookkeeping_and_same_seed_same_run():
  trainer = sac.make_trainer(sac.SACConfig(**TINY_SAC), cheap_env(episode_length=6))
  state_a, metrics_a, chunk = _run(trainer, 2, seed=3)
  assert chunk._cache_size() == 1
  # 20 vectorized steps of 8 envs; learning once the buffer holds 32 (after the 4th step):
  # steps 4..20 = 17 steps x 2 gradient steps = 34.
  assert int(state_a.steps) == 20 and trainer.env_steps(state_a) == 160
  assert int(state_a.grad_steps) == 34
  assert int(state_a.q_opt_state[0].count) == 34
  assert int(state_a.replay.size) == 160 and metrics_a[1]["train/replay_size"] == 160
  # 6-step episodes: 3 per env end in 20 steps (at steps 6, 12, 18).
  assert metrics_a[0]["train/episodes"] + metrics_a[1]["train/episodes"] == 24
  # Transitions are stored with the truncation flag at every 6th step of each env.
  trunc = np.asarray(state_a.replay.data.extras["state_extras"]["truncation"][:160])
  assert trunc.sum() == 24
  state_b, metrics_b, _ = _run(trainer, 2, seed=3)
  _assert_same(metrics_a, metrics_b)
  _assert_same(state_a, state_b)
  floats = [x for x in jax.tree.leaves(state_a) if jnp.issubdtype(x.dtype, jnp.floating)]
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in floats)


def test_policies_have_brax_shapes_and_bounds():
  env = cheap_env()
  obs = jax.random.normal(jax.random.PRNGKey(1), (5, env.observation_size)) * 3
  configs = ((ppo, ppo.PPOConfig(**TINY_PPO), False),  # a Gaussian; the env clips
             (ppo, ppo.PPOConfig(**TINY_PPO, distribution="tanh_normal"), True),
             (sac, sac.SACConfig(**TINY_SAC), True))
  for module, config, bounded in configs:
    trainer = module.make_trainer(config, env)
    params = trainer.policy_params(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    mode, _ = trainer.make_policy(params, True)(obs, jax.random.PRNGKey(2))
    sample, _ = trainer.make_policy(params, False)(obs, jax.random.PRNGKey(2))
    assert mode.shape == sample.shape == (5, 3)
    assert bool(jnp.all(jnp.isfinite(sample))) and not np.allclose(mode, sample)
    if bounded:  # tanh-squashed
      assert bool(jnp.all(jnp.abs(sample) <= 1.0)) and bool(jnp.all(jnp.abs(mode) <= 1.0))


# --------------------------------------------------------------------------------- learning


LEARN_PPO = dict(num_timesteps=1_638_400, eval_every=0, eval_episodes=64)
"""PPOConfig's defaults with a small budget: 20 iterations of 512 envs x 8 decisions x 20 steps."""


def test_ppo_learns_reach_and_evaluates_on_full_episodes():
  env = cheap_env()
  # One evaluation at step 0 (the untrained policy's) and one after the last chunk.
  config = ppo.PPOConfig(**{**LEARN_PPO, "eval_every": 5})
  progress = []
  make_policy, params, metrics = ppo.train(config, env,
                                           progress_fn=lambda s, m: progress.append((s, m)))
  assert progress[0][0] == 0
  untrained = progress.pop(0)[1]
  print("untrained", untrained["eval/episode_reward"], untrained["eval/final_error_median"],
        "trained", metrics["eval/episode_reward"], metrics["eval/final_error_median"])
  # Untrained, the references sit near the middle of the box: about -690 over 500 steps, a
  # median final error of about 2 rad. These 1.6 M env steps (5 chunks) take the error below
  # 0.5 rad and the return up by hundreds: 0.32 / 0.25 / 0.27 rad and -130 / -160 / -99 with
  # seeds 0 / 1 / 2 (session 15); 4 chunks are not enough (0.55 / 0.37 / 0.51 rad), 3 still
  # less (0.68-1.18 rad).
  assert untrained["eval/episode_reward"] < -550.0
  assert untrained["eval/final_error_median"] > 1.0
  assert metrics["eval/episode_reward"] > untrained["eval/episode_reward"] + 300.0
  assert metrics["eval/final_error_median"] < 0.5
  # One progress call per chunk of 4 iterations x 512 envs x 8 x 20 steps.
  assert [s for s, _ in progress] == [327_680 * (i + 1) for i in range(5)]
  assert "compile/chunk_s" in metrics and metrics["compile/chunk_s"] > 0
  # The returned policy is usable on its own, and the trainer's evaluation is TASK_SPEC's on
  # full (500-step) episodes: recomputing it from the returned parameters gives the same.
  result = jax.jit(lambda: evaluation.evaluate(
      env, evaluation.obs_policy(make_policy(params)), num_episodes=64))()
  assert float(result.success_rate) == pytest.approx(metrics["eval/success_rate"])
  assert float(jnp.median(result.final_error)) == pytest.approx(
      metrics["eval/final_error_median"], rel=1e-5)


@pytest.mark.slow
def test_brax_ppo_train_learns_the_same_with_the_same_config():
  env = cheap_env()
  config = ppo.PPOConfig(**{**LEARN_PPO, "eval_every": 4})
  _, params, metrics = ppo.train_brax(config, env)
  print("brax", metrics["eval/episode_reward"], metrics["eval/final_error_median"])
  # The thresholds of test_ppo_learns_reach_and_evaluates_on_full_episodes.
  assert metrics["eval/episode_reward"] > -690.0 + 300.0
  assert metrics["eval/final_error_median"] < 0.5
  assert len(params) == 3  # Brax's (normalizer, policy, value)


class _PointMass(probe_envs.PointMass):
  """PointMass that keeps the wrappers' `info` entries through a step (as Brax envs do)."""

  def step(self, state, action):
    nstate = super().step(state, action)
    return nstate.replace(info={**state.info, **nstate.info})


def _point_mass_return(make_policy, params, env, episodes=256):
  def run():
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(5), episodes))

    def body(carry, _):
      state, ret = carry
      action, _ = make_policy(params)(state.obs, None)
      state = jax.vmap(env.step)(state, action)
      return (state, ret + state.reward), None

    (_, ret), _ = jax.lax.scan(body, (state, jnp.zeros(episodes)), None,
                               length=env.episode_length)
    return jnp.mean(ret)
  return float(jax.jit(run)())


def test_sac_learns_point_mass():
  env = _PointMass(episode_length=50)
  config = sac.SACConfig(num_timesteps=20_480, num_envs=16, action_repeat=1,
                         steps_per_chunk=320, grad_updates_per_step=2, batch_size=128,
                         replay_size=50_000,
                         min_replay_size=1_000, hidden_sizes=(64, 64), learning_rate=1e-3,
                         discounting=0.95, eval_every=0)
  trainer = sac.make_trainer(config, env)
  untrained = _point_mass_return(
      trainer.make_policy, trainer.policy_params(jax.jit(trainer.init)(jax.random.PRNGKey(0))),
      env)
  state, _ = run_without_evaluation(trainer)
  trained = _point_mass_return(trainer.make_policy, trainer.policy_params(state), env)
  print("untrained", untrained, "trained", trained)
  # Staying put scores about -33 and the untrained policy about -25; reaching the goal in
  # about a second scores about -8.
  assert untrained < -20.0
  assert trained > -12.0


def run_without_evaluation(trainer):
  """The chunks of `config.num_timesteps` (probe envs have no TASK_SPEC evaluation)."""
  state = jax.jit(trainer.init)(jax.random.PRNGKey(trainer.config.seed))
  chunk = jax.jit(trainer.chunk, donate_argnums=0)
  metrics = None
  for _ in range(-(-trainer.config.num_timesteps // trainer.config.env_steps_per_chunk)):
    state, metrics = chunk(state)
  return state, metrics
