"""PPO and SAC data-parallel over several devices: two local CPU devices, and two processes.

Each test runs a worker in fresh Python processes, since the device count is fixed when JAX starts
(`XLA_FLAGS=--xla_force_host_platform_device_count=2`) and `jax.distributed.initialize` runs once
per process. (The DDPG/TD3 counterparts live in `tests/test_ddpg.py`.)
"""

import textwrap

import numpy as np

import workers

_PPO_WORKER = textwrap.dedent("""
    import os, sys
    import jax
    if len(sys.argv) > 1:  # two processes: process id, port
      jax.config.update("jax_cpu_collectives_implementation", "gloo")
      jax.distributed.initialize(f"127.0.0.1:{sys.argv[2]}", num_processes=2,
                                 process_id=int(sys.argv[1]))
    import numpy as np
    from sea_jax.envs import env as env_lib
    from sea_jax.agents import parallel, ppo
    parallel.connect_processes()  # before the compilations, which may take the processes unequally long
    assert jax.device_count() == 2, jax.devices()
    env = env_lib.SeaEnv(env_lib.EnvConfig(episode_length=6))
    try:
      ppo.make_trainer(ppo.PPOConfig(num_envs=6, num_minibatches=2), env)
      raise AssertionError("num_envs=6 on 2 devices x 2 minibatches was accepted")
    except ValueError as e:
      assert "num_envs" in str(e), e
    config = ppo.PPOConfig(num_envs=8, action_repeat=1, unroll_length=4, num_minibatches=2,
                           iterations_per_chunk=2, policy_hidden_sizes=(16,),
                           value_hidden_sizes=(16,), eval_episodes=4)
    trainer = ppo.make_trainer(config, env, eval_env=env)
    state = jax.jit(trainer.init)(np.asarray(jax.random.PRNGKey(0)))
    chunk = jax.jit(trainer.chunk)
    for _ in range(2):
      state, metrics = chunk(state)
    # Every device (in every process) holds the same replicated parameters ...
    for leaf in jax.tree.leaves((state.params, state.opt_state, state.normalizer)):
      shards = [np.asarray(s.data) for s in leaf.addressable_shards]
      assert all(np.array_equal(s, shards[0]) for s in shards)
    # ... which were learned from all 8 envs: 4 iterations x 8 envs x 4 steps.
    assert trainer.env_steps(state) == 128, trainer.env_steps(state)
    assert int(parallel.to_host(state.normalizer.count.lo)) == 128
    # Each device steps its own envs: the goals of its 4 envs are not the other device's.
    goals = [np.asarray(s.data) for s in state.env_state.info["goal"].addressable_shards]
    assert all(g.shape == (8 // jax.device_count(), 3) for g in goals), [g.shape for g in goals]
    params = trainer.policy_params(state)
    ev = parallel.to_host(jax.jit(trainer.evaluate_params)(params))
    flat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(params)])
    assert np.all(np.isfinite(flat)) and np.isfinite(ev["eval/episode_reward"])
    np.save(os.environ["OUT"], flat)
    np.save(os.environ["OUT"] + ".goals.npy", np.concatenate(goals))
    print("ok", jax.process_index(), flush=True)
""")


_SAC_WORKER = textwrap.dedent("""
    import jax
    import numpy as np
    from sea_jax.envs import env as env_lib
    from sea_jax.agents import sac
    assert jax.device_count() == 2, jax.devices()
    env = env_lib.SeaEnv(env_lib.EnvConfig(episode_length=6, backend="fused"))
    config = sac.SACConfig(num_envs=8, action_repeat=1, steps_per_chunk=10,
                           grad_updates_per_step=2, batch_size=16, replay_size=1024,
                           min_replay_size=32, hidden_sizes=(16,), eval_episodes=4)
    trainer = sac.make_trainer(config, env, eval_env=env)
    state = jax.jit(trainer.init)(np.asarray(jax.random.PRNGKey(0)))
    chunk = jax.jit(trainer.chunk)
    for _ in range(2):
      state, metrics = chunk(state)
    for leaf in jax.tree.leaves((state.policy_params, state.q_params, state.target_q_params,
                                 state.log_alpha, state.q_opt_state, state.normalizer)):
      shards = [np.asarray(s.data) for s in leaf.addressable_shards]
      assert all(np.array_equal(s, shards[0]) for s in shards)
    # Each device's replay buffer holds its own 4 envs' transitions: 20 steps x 4.
    obs = state.replay.data.observation
    assert [s.data.shape[0] for s in obs.addressable_shards] == [512, 512]
    assert int(state.replay.size) == 80 and float(metrics["train/replay_size"]) == 160
    # Learning from the 4th step on (4 x 8 = 32 >= min_replay_size): 17 steps x 2.
    assert int(state.grad_steps) == 34, int(state.grad_steps)
    print("ok", flush=True)
""")


def test_ppo_two_local_devices(tmp_path):
  out = tmp_path / "params.npy"
  workers.run_local(_PPO_WORKER, out, devices=2, timeout=400)
  assert np.all(np.isfinite(np.load(out)))
  goals = np.load(str(out) + ".goals.npy")  # [device 0's 4 envs; device 1's 4 envs]
  assert not np.allclose(goals[:4], goals[4:])


def test_ppo_two_processes_end_with_identical_params(tmp_path):
  p0, p1 = workers.run_two_processes(_PPO_WORKER, tmp_path, timeout=400)
  # Both processes end with bitwise the same parameters and normalizer ...
  np.testing.assert_array_equal(np.load(p0), np.load(p1))
  # ... learned from different envs: each process stepped its own.
  g0, g1 = np.load(str(p0) + ".goals.npy"), np.load(str(p1) + ".goals.npy")
  assert not np.allclose(g0, g1)


def test_sac_two_local_devices(tmp_path):
  workers.run_local(_SAC_WORKER, tmp_path / "unused", devices=2, timeout=400)
