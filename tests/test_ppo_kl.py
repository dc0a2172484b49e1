"""PPO's KL-penalty objective (Schulman et al. 2017, sec. 4), what the source paper ran."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.agents import ppo
from sea_jax.envs import env as env_lib


def test_beta_schedule_on_synthetic_kl_values():
  # d_targ = 0.01: below 0.01/1.5 = 0.00667 halve, above 0.015 double, in between keep.
  beta = jnp.full((5,), 2.0)
  kl = jnp.array([0.001, 0.0066, 0.01, 0.0151, 0.5])
  np.testing.assert_array_equal(np.asarray(ppo.adapt_kl_beta(beta, kl, 0.01)),
                                [1.0, 1.0, 2.0, 4.0, 4.0])
  # Repeated: a KL that stays high doubles beta every iteration (2 -> 4 -> 8 -> 16).
  b = jnp.asarray(2.0)
  for _ in range(3):
    b = ppo.adapt_kl_beta(b, jnp.asarray(0.1), 0.01)
  assert float(b) == 16.0


def test_config_validates_the_objective():
  with pytest.raises(ValueError, match="objective"):
    ppo.PPOConfig(objective="trust_region")
  with pytest.raises(ValueError, match="kl_target"):
    ppo.PPOConfig(objective="kl_penalty", kl_target=float("nan"))


def _small(objective, **kw):
  return ppo.PPOConfig(num_envs=64, num_minibatches=4, unroll_length=8, action_repeat=5,
                       num_updates_per_batch=4, iterations_per_chunk=2, objective=objective,
                       learning_rate_schedule="none", eval_every=0, **kw)


@pytest.fixture(scope="module")
def env():
  return env_lib.SeaEnv(env_lib.EnvConfig(task="reach", episode_length=100))


def test_kl_penalty_moves_beta_and_differs_from_the_clipped_objective(env):
  # Initial beta 1 and a tiny d_targ: the measured KL exceeds 1.5 d_targ, so beta doubles at
  # every iteration (two per chunk: 1 -> 4); the clipped objective leaves beta at its init.
  tr = ppo.make_trainer(_small("kl_penalty", kl_target=1e-7), env)
  state, metrics = jax.jit(tr.chunk)(jax.jit(tr.init)(jax.random.PRNGKey(0)))
  assert float(state.kl_beta) == pytest.approx(4.0)
  assert float(metrics["train/kl_penalty"]) > 0
  clipped = ppo.make_trainer(_small("clipped"), env)
  cstate, _ = jax.jit(clipped.chunk)(jax.jit(clipped.init)(jax.random.PRNGKey(0)))
  assert float(cstate.kl_beta) == 1.0
  a = jax.tree.leaves(state.params.policy)
  b = jax.tree.leaves(cstate.params.policy)
  assert any(not np.allclose(x, y) for x, y in zip(a, b))


def test_brax_loop_refuses_the_kl_penalty(env):
  with pytest.raises(ValueError, match="objective"):
    ppo.train_brax(_small("kl_penalty"), env)


@pytest.mark.slow
def test_kl_penalty_ppo_learns_reach(env):
  # The defaults with the paper's objective, 3 chunks (983 k env steps): the mean final error on
  # 64 of TASK_SPEC's episodes (1 s long here) falls from the untrained policy's 2.01 rad to
  # 1.59 rad (measured, seed 0; 1.23 rad after 3 M steps, slower than the clipped objective).
  # A penalty of the wrong sign pushes the policy away from its data: 2.67 rad after the same 3
  # chunks, worse than untrained. (A beta frozen at 1 learns faster here, 0.15 rad after 3 M:
  # the adaptive schedule's doubling is what slows this objective down.)
  config = dataclasses.replace(ppo.PPOConfig(), objective="kl_penalty",
                               num_timesteps=3_000_000, eval_every=0, eval_episodes=64)
  tr = ppo.make_trainer(config, env, eval_env=env)
  init = jax.jit(tr.init)(jax.random.PRNGKey(0))
  before = float(jax.jit(tr.evaluate)(init)["eval/episode_final_error"])
  chunk = jax.jit(tr.chunk)
  state = init
  for _ in range(3):
    state, _ = chunk(state)
  assert tr.env_steps(state) == 3 * 327_680
  after = float(jax.jit(tr.evaluate)(state)["eval/episode_final_error"])
  assert after < 0.85 * before, (before, after)
