"""Tests of DDPG/TD3 (`sea_jax.agents.ddpg`), its ring replay buffer and its networks.

Unit tests check hand-worked values (arithmetic in comments); probe envs (`probe_envs.py`) check
the episode-end handling and that the learner learns; subprocesses check 2 devices and 2 processes.
"""

from __future__ import annotations

import os
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.agents import ddpg, networks, replay

sys.path.insert(0, os.path.dirname(__file__))
import probe_envs  # noqa: E402
import workers  # noqa: E402

TOL = 1e-6
"""Tolerance of float32 arithmetic checks."""

TINY = dict(actor_hidden_sizes=(32, 32), critic_hidden_sizes=(32, 32), eval_episodes=16)
"""Small networks for tests that check plumbing, not learning."""


def _run_chunks(trainer: ddpg.Trainer, num_chunks: int, seed: int = 0):
  chunk = jax.jit(trainer.chunk)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(seed))
  metrics = []
  for _ in range(num_chunks):
    state, m = chunk(state)
    metrics.append(jax.device_get(m))
  return state, metrics, chunk


# --------------------------------------------------------------------------------- config


@pytest.mark.parametrize("field, value", [
    ("num_envs", 0), ("tau", 0.0), ("tau", 1.5), ("discounting", 1.0),
    ("exploration_noise", "pink"), ("batch_size", 2_000_000), ("actor_hidden_sizes", [64]),
    ("n_step", 0),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
  with pytest.raises(ValueError, match=field if field != "batch_size" else "replay_size"):
    ddpg.DDPGConfig(**{field: value})


def test_td3_is_ddpg_with_options():
  d, t = ddpg.DDPGConfig(), ddpg.td3_config()
  assert (d.num_critics, d.actor_delay, d.smoothing_noise) == (1, 1, 0.0)
  assert (t.num_critics, t.actor_delay, t.smoothing_noise) == (2, 2, 0.2)


def test_make_trainer_rejects_more_devices_than_exist():
  with pytest.raises(ValueError, match="num_devices"):
    ddpg.make_trainer(ddpg.DDPGConfig(num_devices=jax.device_count() + 1), probe_envs.PointMass())


# --------------------------------------------------------------------------------- replay


def test_ring_buffer_insert_and_wrap_around():
  buf = replay.make_ring_buffer(5)
  state = buf.init({"x": jnp.zeros(())})
  state = buf.insert(state, {"x": jnp.array([1.0, 2.0, 3.0])})
  np.testing.assert_array_equal(state.data["x"], [1, 2, 3, 0, 0])
  assert (int(state.position), int(state.size)) == (3, 3)
  # Three more: slots 3, 4, then 0 (wrapping over the oldest item, 1).
  state = buf.insert(state, {"x": jnp.array([4.0, 5.0, 6.0])})
  np.testing.assert_array_equal(state.data["x"], [6, 2, 3, 4, 5])
  assert (int(state.position), int(state.size)) == (1, 5)


def test_ring_buffer_samples_only_filled_slots():
  buf = replay.make_ring_buffer(100)
  state = buf.insert(buf.init(jnp.zeros(2)), jnp.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))
  sample = buf.sample(state, jax.random.PRNGKey(0), 1000)
  assert sample.shape == (1000, 2)
  assert set(np.unique(sample[:, 0])) == {1.0, 2.0, 3.0}  # never an empty (zero) slot


def test_ring_buffer_insert_is_in_place():
  # Donated to a jitted insert, the buffer keeps its memory: no copy of the whole buffer.
  buf = replay.make_ring_buffer(100_000)
  state = buf.init(jnp.zeros(8))
  insert = jax.jit(buf.insert, donate_argnums=0)
  before = state.data.unsafe_buffer_pointer()
  state = insert(state, jnp.ones((64, 8)))
  state = insert(state, jnp.ones((64, 8)))
  assert state.data.unsafe_buffer_pointer() == before
  assert int(state.size) == 128


def _vectorized_buffer(num_envs, capacity, steps, seed):
  """A ring buffer that `num_envs` envs filled for `steps` steps, as a trainer does, with random
  rewards and episode ends (a tenth terminated, a tenth truncated); `obs = (step, env)`."""
  rng = np.random.default_rng(seed)
  buf = replay.make_ring_buffer(capacity)
  one = jnp.zeros(())
  state = buf.init(ddpg.Transition(obs=jnp.zeros(2), action=jnp.zeros(1), reward=one,
                                   discount=one, next_obs=jnp.zeros(2), last=one))
  rows = {}
  for t in range(steps):
    end = rng.random(num_envs)
    terminated, truncated = end < 0.1, (end >= 0.1) & (end < 0.2)
    obs = np.stack([np.full(num_envs, t), np.arange(num_envs)], axis=1).astype(np.float32)
    batch = ddpg.Transition(
        obs=obs, action=np.zeros((num_envs, 1), np.float32),
        reward=rng.normal(size=num_envs).astype(np.float32),
        discount=np.where(terminated, 0.0, 1.0).astype(np.float32), next_obs=obs + [0.5, 0],
        last=(terminated | truncated).astype(np.float32))
    state = buf.insert(state, jax.tree.map(jnp.asarray, batch))
    for e in range(num_envs):
      rows[t, e] = jax.tree.map(lambda x: x[e], batch)
  return state, rows


@pytest.mark.parametrize("n", [1, 3])
def test_n_step_samples_match_the_episodes_they_come_from(n):
  # 3 envs in 17 slots (not a multiple of 3: the rows of an env wrap at different offsets), 12
  # steps: the oldest rows overwritten. Each sampled row is recomputed from the host's record of
  # its env's transitions: rewards summed up to n, stopped after the episode's end and at the
  # newest step; the bootstrap gamma^K d of the last summed transition and its next obs.
  gamma, num_envs, steps = 0.9, 3, 12
  state, rows = _vectorized_buffer(num_envs, 17, steps, seed=n)
  out = jax.device_get(replay.sample_n_step(state, jax.random.PRNGKey(0), 400, n, num_envs,
                                            gamma))
  stored = {(int(t), int(e)) for t, e in np.asarray(state.data.obs)}
  assert {(int(t), int(e)) for t, e in out.obs} == stored  # every stored row is drawn
  summed = 0
  for i, (t, e) in enumerate(out.obs.astype(int)):
    ret, k = 0.0, 0
    while True:
      row = rows[t + k, e]
      ret += gamma**k * row.reward
      k += 1
      if row.last or k == n or t + k == steps:
        break
    summed += k > 1
    np.testing.assert_allclose(out.reward[i], ret, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.discount[i], gamma**k * row.discount, rtol=1e-6)
    np.testing.assert_array_equal(out.next_obs[i], row.next_obs)
  assert (summed > 100) == (n > 1)  # the test saw multi-step sums (and none for n = 1)


def test_n_step_one_is_the_one_step_sample():
  state, _ = _vectorized_buffer(4, 64, 10, seed=0)
  key = jax.random.PRNGKey(1)
  one = replay.sample_n_step(state, key, 32, 1, 4, 0.95)
  plain = replay.make_ring_buffer(64).sample(state, key, 32)
  np.testing.assert_array_equal(one.obs, plain.obs)
  np.testing.assert_array_equal(one.reward, plain.reward)
  np.testing.assert_array_equal(one.next_obs, plain.next_obs)
  np.testing.assert_allclose(one.discount, 0.95 * plain.discount, rtol=1e-7)


# --------------------------------------------------------------------------------- targets


def test_td_targets_hand_worked():
  reward = jnp.array([1.0, 1.0, -2.0])
  discount = jnp.array([1.0, 0.0, 1.0])  # the second transition terminated
  next_q = jnp.array([[3.0, 5.0], [3.0, 5.0], [10.0, 4.0]])
  # TD3 (min over the twin critics), gamma 0.9, reward scale 2:
  #   2*1 + 0.9*1*min(3, 5) = 2 + 2.7 = 4.7
  #   2*1 + 0.9*0*3        = 2            (termination: no bootstrap)
  #   2*-2 + 0.9*1*min(10, 4) = -4 + 3.6 = -0.4
  y = ddpg.td_targets(reward, discount, next_q, gamma=0.9, reward_scaling=2.0)
  np.testing.assert_allclose(y, [4.7, 2.0, -0.4], atol=TOL)
  # DDPG (one critic): 1 + 0.9*3 = 3.7; 1 + 0 = 1; -2 + 0.9*10 = 7.
  y = ddpg.td_targets(reward, discount, next_q[:, :1], gamma=0.9)
  np.testing.assert_allclose(y, [3.7, 1.0, 7.0], atol=TOL)


def test_soft_update_hand_worked():
  target = {"w": jnp.array([1.0, -2.0])}
  online = {"w": jnp.array([3.0, 2.0])}
  # tau 0.1: 0.1*3 + 0.9*1 = 1.2;  0.1*2 + 0.9*-2 = 0.2 - 1.8 = -1.6
  new = ddpg.soft_update(target, online, tau=0.1)
  np.testing.assert_allclose(new["w"], [1.2, -1.6], atol=TOL)


def test_target_policy_smoothing_is_clipped():
  a = jnp.full((1000, 2), 0.9)
  smoothed = ddpg.target_actions(a, jax.random.PRNGKey(0), noise_std=10.0, noise_clip=0.5)
  # Noise clipped to +-0.5, then the action to [-1, 1]: values in [0.4, 1.0], both ends hit.
  assert float(smoothed.min()) == pytest.approx(0.4, abs=TOL)
  assert float(smoothed.max()) == 1.0
  np.testing.assert_array_equal(ddpg.target_actions(a, jax.random.PRNGKey(0), 0.0, 0.5), a)


def test_ou_noise_hand_worked():
  config = ddpg.DDPGConfig(exploration_noise="ou", noise_std=0.0, ou_theta=0.15)
  # No diffusion: x <- x - 0.15 x, so 0.5 -> 0.425 and -1 -> -0.85.
  x, eps = ddpg.exploration_noise(config, jnp.array([[0.5, -1.0]]), jax.random.PRNGKey(0))
  np.testing.assert_allclose(x, [[0.425, -0.85]], atol=TOL)
  np.testing.assert_array_equal(eps, x)
  # Stationary std of x <- (1 - theta) x + sigma N: sigma / sqrt(1 - (1 - theta)^2).
  config = ddpg.DDPGConfig(exploration_noise="ou", noise_std=0.2, ou_theta=0.15)
  x = jnp.zeros((1, 4000))
  for i in range(200):
    x, _ = ddpg.exploration_noise(config, x, jax.random.PRNGKey(i))
  assert float(jnp.std(x)) == pytest.approx(0.2 / np.sqrt(1 - 0.85**2), rel=0.05)


def test_networks_shapes_and_bounds():
  actor = networks.make_deterministic_actor(5, 3, (16,))
  critic = networks.make_critic(5, 3, (16,), num_critics=2)
  pa, pc = actor.init(jax.random.PRNGKey(0)), critic.init(jax.random.PRNGKey(1))
  obs = 100.0 * jax.random.normal(jax.random.PRNGKey(2), (7, 5))
  a = actor.apply(pa, obs)
  assert a.shape == (7, 3) and bool(jnp.all(jnp.abs(a) <= 1.0))
  q = critic.apply(pc, obs, a)
  assert q.shape == (7, 2) and not np.allclose(q[:, 0], q[:, 1])  # independent critics
  # The output layer starts small (3e-3, Lillicrap et al.): first actions far from saturation.
  assert float(jnp.max(jnp.abs(actor.apply(pa, obs / 100.0)))) < 0.1


# --------------------------------------------------------------------------------- episodes


@pytest.mark.parametrize("repeat", [1, 2])
def test_truncation_and_termination_in_stored_transitions(repeat):
  # Counter: t counts env steps; episodes with k = 1 terminate at t = 3, the others are
  # truncated by the time limit at t = 6. Each action is held for `repeat` env steps. Only random
  # (warmup) actions: this checks the stored data, not learning.
  env = probe_envs.Counter(episode_length=6, terminate_at=3)
  config = ddpg.DDPGConfig(num_envs=8, steps_per_chunk=40, warmup_steps=10_000,
                           replay_size=320, batch_size=8, action_repeat=repeat, **TINY)
  trainer = ddpg.make_trainer(config, env)
  state, metrics, _ = _run_chunks(trainer, 1)
  data = jax.device_get(state.replay.data)
  assert int(state.replay.size) == 320  # 40 steps x 8 envs, the buffer exactly full
  t, k, t_next = data.obs[:, 0], data.obs[:, 1], data.next_obs[:, 0]
  np.testing.assert_array_equal(t_next, t + repeat)  # the episode's own next obs, never a reset's
  np.testing.assert_array_equal(data.next_obs[:, 1], k)
  terminal = (k == 1) & (t_next >= 3)
  truncated = (k == 0) & (t_next == 6)
  assert terminal.any() and truncated.any()
  np.testing.assert_array_equal(data.discount, np.where(terminal, 0.0, 1.0))
  # Resets at the right steps: the last observed t of an episode is 6 - repeat (truncated) or
  # below 3 (terminating).
  assert t.max() == 6 - repeat and (t[k == 1] < 3).all()
  # The reward of a held action sums the steps up to termination: sum_{i=1..n} (t + i) with
  # n = repeat, or 3 - t where the episode terminates inside (n t + n (n + 1) / 2).
  n = np.where(k == 1, np.minimum(repeat, 3 - t), repeat)
  np.testing.assert_array_equal(data.reward, n * t + n * (n + 1) / 2)
  m = metrics[0]
  # Returns of finished episodes: 1 + 2 + 3 = 6 (terminated) or 1 + ... + 6 = 21 (truncated).
  assert m["train/episodes"] > 0 and 6.0 < m["train/episode_reward"] < 21.0
  assert m["train/truncations"] == np.sum(truncated)


def test_critic_bootstraps_through_truncation():
  # ConstantReward: reward 1 forever, time limit 4 steps. Bootstrapping through the time limit,
  # Q = 1 / (1 - 0.5) = 2 for every action; stopping at it would give (1 + 1.5 + 1.75 + 1.875)/4
  # = 1.53 on average over the episode's steps (Q at step t: sum_{i<4-t} 0.5^i).
  env = probe_envs.ConstantReward(episode_length=4)
  config = ddpg.DDPGConfig(num_envs=8, steps_per_chunk=300, warmup_steps=0, replay_size=4096,
                           batch_size=64, discounting=0.5, tau=0.05, critic_learning_rate=3e-3,
                           normalize_observations=False, **TINY)
  trainer = ddpg.make_trainer(config, env)
  _, metrics, _ = _run_chunks(trainer, 2)
  assert metrics[-1]["train/target"] == pytest.approx(2.0, abs=0.05)
  assert metrics[-1]["train/q"] == pytest.approx(2.0, abs=0.05)


def test_n_step_critic_bootstraps_through_truncation():
  # As above with 3-step targets: y = 1 + 0.5 + 0.25 + 0.125 Q' = 2 at Q' = 2 (a target with
  # gamma^2 instead of gamma^3 would settle at 1.75 / 0.75 = 2.33). The stored `last` is the
  # time limit (every 4th step of each env).
  env = probe_envs.ConstantReward(episode_length=4)
  config = ddpg.DDPGConfig(num_envs=8, steps_per_chunk=300, warmup_steps=0, replay_size=4096,
                           batch_size=64, discounting=0.5, tau=0.05, critic_learning_rate=3e-3,
                           normalize_observations=False, n_step=3, **TINY)
  trainer = ddpg.make_trainer(config, env)
  state, metrics, _ = _run_chunks(trainer, 2)
  assert metrics[-1]["train/target"] == pytest.approx(2.0, abs=0.05)
  assert metrics[-1]["train/q"] == pytest.approx(2.0, abs=0.05)
  assert np.mean(jax.device_get(state.replay.data.last)[:int(state.replay.size)]) == 0.25


# --------------------------------------------------------------------------------- trainer


def test_chunk_no_recompile_td3_delay_and_same_seed_same_run():
  env = probe_envs.PointMass()
  config = ddpg.td3_config(num_envs=8, steps_per_chunk=20, warmup_steps=32, replay_size=2048,
                           batch_size=32, exploration_noise="ou", grad_updates_per_step=3,
                           policy_delay=2, **TINY)
  trainer = ddpg.make_trainer(config, env)
  state_a, metrics_a, chunk = _run_chunks(trainer, 2, seed=3)
  assert chunk._cache_size() == 1  # the second call reused the first's compilation
  # 2 x 20 env steps of 8 envs, learning from the 4th (env_steps = 32 >= warmup): 37 steps of
  # 3 critic updates = 111; actor (and target) updates on every 2nd: 111 // 2 = 55.
  assert int(state_a.grad_steps) == 111
  assert int(state_a.critic_opt_state[0].count) == 111
  assert int(state_a.actor_opt_state[0].count) == 55
  state_b, metrics_b, _ = _run_chunks(trainer, 2, seed=3)
  for ma, mb in zip(metrics_a, metrics_b):
    for key in ma:
      np.testing.assert_array_equal(ma[key], mb[key], err_msg=key)  # bitwise
  for a, b in zip(jax.tree.leaves(state_a), jax.tree.leaves(state_b)):
    np.testing.assert_array_equal(a, b)
  _, metrics_c, _ = _run_chunks(trainer, 1, seed=4)
  assert metrics_c[0]["train/critic_loss"] != metrics_a[0]["train/critic_loss"]
  leaves = jax.tree.leaves(state_a)
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves
             if jnp.issubdtype(x.dtype, jnp.floating))


POINT_MASS = dict(num_timesteps=24_000, num_envs=16, steps_per_chunk=250, warmup_steps=1000,
                  replay_size=50_000, batch_size=128, actor_hidden_sizes=(64, 64),
                  critic_hidden_sizes=(64, 64), actor_learning_rate=1e-3,
                  critic_learning_rate=1e-3, eval_episodes=64, eval_every=6)
"""A run that learns PointMass in about 1,500 gradient steps."""


@pytest.mark.parametrize("td3", [False, True], ids=["ddpg", "td3"])
def test_train_learns_point_mass(td3):
  env = probe_envs.PointMass(episode_length=50)
  config = ddpg.DDPGConfig(td3=td3, **POINT_MASS)
  progress = []
  make_policy, params, metrics = ddpg.train(
      config, env, progress_fn=lambda step, m: progress.append((step, m)))
  # Evaluated before training (step 0) and after the 6th, last chunk of 4,000 env steps.
  assert [step for step, _ in progress] == [4000 * i for i in range(7)]
  untrained = progress[0][1]["eval/episode_reward"]
  # Staying put scores about -33 (mean |x - g| of 2/3 over 50 steps); the untrained actor is
  # near that; reaching the goal in ~1 s scores about -8.
  assert untrained < -25.0
  assert metrics["eval/episode_reward"] > -15.0
  assert metrics["eval/episode_success"] > 0.2
  # The returned policy is usable on its own (numpy params, any batch shape).
  action, _ = make_policy(params)(jnp.zeros((2, 3)))
  assert action.shape == (2, 1)


def test_learns_sea_reach_in_position_mode():
  env_lib = pytest.importorskip("sea_jax.envs.env")
  # reach in position mode, 1 s episodes: the actor must map the goal in the observation to the
  # link-angle reference. Actions held for 5 control steps: at 100 Hz a single action barely
  # moves the elastic arm, and DDPG's critic sees no effect of it.
  backend = "fused" if "fused" in env_lib.BACKENDS else "mjx"  # same physics, faster on CPU
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", action_mode="position",
                                         episode_length=100, backend=backend))
  config = ddpg.DDPGConfig(num_timesteps=480_000, num_envs=32, action_repeat=5,
                           steps_per_chunk=250, warmup_steps=1280, replay_size=480_000,
                           batch_size=128, grad_updates_per_step=4, discounting=0.95, tau=0.01,
                           noise_std=0.2, actor_hidden_sizes=(64, 64),
                           critic_hidden_sizes=(64, 64), actor_learning_rate=2e-3,
                           critic_learning_rate=2e-3, eval_episodes=64)
  trainer = ddpg.make_trainer(config, env, eval_env=env)  # TASK_SPEC's test on 1 s episodes
  evaluate = jax.jit(trainer.evaluate)
  rng = jax.random.PRNGKey(config.eval_seed)
  state, metrics, _ = _run_chunks(trainer, 12)
  untrained = jax.device_get(evaluate(jax.jit(trainer.init)(jax.random.PRNGKey(0)), rng))
  trained = jax.device_get(evaluate(state, rng))
  assert metrics[-1]["train/env_steps"] == 480_000
  # Fixed policies on these 64 evaluation episodes (return; mean final error):
  #   zero references (a = 0):                              -120.4; 1.72 rad (the untrained actor)
  #   copying the goal as the action (a = obs[18:21] = g / half_width, i.e. q_ref = 1.25 g):
  #                                                          -71.2; 0.59 rad
  #   the exact reference (a = g / (1.25 half_width)):       -56.3; 0.25 rad
  # This run, measured with seeds 0 / 1 / 2 after 12 chunks (480k env steps, 3000 steps of 32
  # envs, 12k gradient steps): -59.3 / -55.5 / -57.4 and 0.26 / 0.16 / 0.21 rad. (Session 15:
  # 32 envs at learning rates 2e-3 instead of 16 envs at 1e-3 halve the gradient steps and the
  # run's time, 20 s -> 7-8 s, and learn as well or better: 16 envs at 1e-3 ended at -60.7 /
  # -66.5 / -68.1, 0.24 / 0.31 / 0.37 rad; 32 envs at 1e-3 -55.9 / -60.1 / -69.9; 64 envs,
  # with 4 or 8 gradient steps per step, -69.6 to -80.1.) The thresholds beat copying the goal
  # on both: a learner that only learned to copy its input, or learned nothing, fails.
  assert untrained["eval/episode_reward"] < -110.0
  assert trained["eval/episode_reward"] > -70.0, trained
  assert trained["eval/episode_final_error"] < 0.45, trained


# --------------------------------------------------------------------------------- scale

_WORKER = textwrap.dedent("""
    import os, sys
    import jax
    if len(sys.argv) > 1:  # two processes: process id, port
      jax.config.update("jax_cpu_collectives_implementation", "gloo")
      jax.distributed.initialize(f"127.0.0.1:{sys.argv[2]}", num_processes=2,
                                 process_id=int(sys.argv[1]))
    import numpy as np
    sys.path.insert(0, TESTS_DIR)
    import probe_envs
    from sea_jax.agents import ddpg, parallel
    assert jax.device_count() == 2, jax.devices()
    config = ddpg.td3_config(num_timesteps=2 * 20 * 8, num_envs=8, steps_per_chunk=20,
                             warmup_steps=32, replay_size=2048, batch_size=32,
                             actor_hidden_sizes=(32, 32), critic_hidden_sizes=(32, 32),
                             eval_episodes=16, eval_every=0)
    env = probe_envs.PointMass()
    if len(sys.argv) > 1:
      # Two processes, one device each: the Brax-shaped entry point, as on a cluster.
      _, params, metrics = ddpg.train(config, env)
      assert metrics["train/env_steps"] == 320 and np.isfinite(metrics["eval/episode_reward"])
    else:
      # Two local devices: the pure trainer, and what is sharded and what replicated.
      try:
        ddpg.make_trainer(ddpg.DDPGConfig(num_envs=7), env)
        raise AssertionError("num_envs=7 on 2 devices was accepted")
      except ValueError as e:
        assert "num_envs" in str(e), e
      trainer = ddpg.make_trainer(config, env)
      state = jax.jit(trainer.init)(np.asarray(jax.random.PRNGKey(0)))
      chunk = jax.jit(trainer.chunk)
      for _ in range(2):
        state, metrics = chunk(state)
      # Both devices hold the same replicated parameters ...
      for leaf in jax.tree.leaves((state.actor_params, state.critic_params, state.normalizer)):
        shards = [np.asarray(s.data) for s in leaf.addressable_shards]
        assert len(shards) == 2 and all(np.array_equal(s, shards[0]) for s in shards)
      # ... learned from both devices' data: 37 learning steps (from env step 32 of 8 envs);
      # the normalizer saw 2 chunks x 20 steps x 8 envs.
      assert int(state.grad_steps) == 37, int(state.grad_steps)
      assert int(parallel.to_host(state.normalizer.count.lo)) == 320
      # Each device steps its own envs and fills its own buffer (4 envs x 40 steps).
      goals = [np.asarray(s.data) for s in state.env_state.pipeline_state.addressable_shards]
      assert not np.allclose(goals[0][:, 2], goals[1][:, 2])
      assert state.replay.data.obs.shape[0] == 2048 and int(state.replay.size) == 160
      params = trainer.policy_params(state)
      ev = parallel.to_host(jax.jit(trainer.evaluate)(state, np.asarray(jax.random.PRNGKey(1))))
      assert np.isfinite(ev["eval/episode_reward"])
    flat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(params)])
    assert np.all(np.isfinite(flat))
    np.save(os.environ["OUT"], flat)
    print("ok", jax.process_index(), flush=True)
""").replace("TESTS_DIR", repr(os.path.dirname(os.path.abspath(__file__))))


def test_two_devices_and_two_processes_end_with_identical_params(tmp_path):
  # Two local devices (the pure trainer; the worker checks sharding and replication) ...
  workers.run_local(_WORKER, tmp_path / "local.npy", devices=2, timeout=240)
  # ... and two processes of one device each on 127.0.0.1 (`train`, gloo collectives).
  out0, out1 = workers.run_two_processes(_WORKER, tmp_path, timeout=300)
  p0, p1 = np.load(out0), np.load(out1)
  np.testing.assert_array_equal(p0, p1)  # both processes end with the same parameters
  # The same global computation on the same 2-device mesh: bitwise the local devices' result.
  np.testing.assert_array_equal(p0, np.load(tmp_path / "local.npy"))
