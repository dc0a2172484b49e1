"""PPO, SAC and DDPG data-parallel over several devices: two local CPU devices, and two processes.

Each test runs a worker in fresh Python processes, since the device count is fixed when JAX starts
(`XLA_FLAGS=--xla_force_host_platform_device_count=2`) and `jax.distributed.initialize` runs once
per process. (The DDPG/TD3 counterparts live in `tests/test_ddpg.py`.)
"""

import os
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
    from sea_jax.agents import loop, parallel, ppo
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
    # The host loop lowers the chunk on the state's shapes, before the state exists ...
    state, _ = loop.run_chunks(trainer, eval_at_start=False,
                               hooks=loop.Hooks(should_stop=lambda p: p.session_chunks >= 2))
    # ... and computes bitwise what the chunk lowered on the state itself does.
    same = jax.jit(trainer.init)(np.asarray(jax.random.PRNGKey(0)))
    chunk = jax.jit(trainer.chunk)
    for _ in range(2):
      same, metrics = chunk(same)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(same)):
      assert a.sharding.is_equivalent_to(b.sharding, a.ndim), (a.sharding, b.sharding)
      for x, y in zip(a.addressable_shards, b.addressable_shards):
        np.testing.assert_array_equal(np.asarray(x.data), np.asarray(y.data))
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


_ONE_VS_TWO_DEVICES = textwrap.dedent("""
    import dataclasses, sys
    import jax
    import numpy as np
    sys.path.insert(0, TESTS_DIR)
    import probe_envs
    from sea_jax.agents import ddpg, parallel, ppo
    assert jax.device_count() == 2, jax.devices()

    # Identical data on every device and in every env: a constant observation and reward, no
    # terminations, a deterministic reset; DDPG acts deterministically (no noise, no warm-up) and
    # its buffer holds one step of identical transitions, so any minibatch is the same. PPO's
    # actions are random per device, but with one step per rollout every advantage is the same,
    # so the normalized advantages are 0 and the sampled actions do not reach the gradient. So a
    # 2-device run must reproduce the 1-device run: each device's gradient is the 1-device one,
    # and only their mean is; a sum, a missed normalizer psum or a summed metric differs. (A
    # summed gradient barely moves the parameters, Adam's step being scale-invariant up to its
    # eps, but it doubles Adam's first moment and quadruples the second: the state holds both.)
    env = probe_envs.ConstantReward(episode_length=4)
    CASES = {
        "ddpg": (ddpg.make_trainer, ddpg.DDPGConfig(
            num_envs=8, steps_per_chunk=1, warmup_steps=0, noise_std=0.0,
            grad_updates_per_step=4, batch_size=16, replay_size=64,
            actor_hidden_sizes=(16, 16), critic_hidden_sizes=(16, 16))),
        "ppo": (ppo.make_trainer, ppo.PPOConfig(
            num_envs=8, action_repeat=1, unroll_length=1, num_minibatches=2,
            num_updates_per_batch=2, iterations_per_chunk=2, stagger_episodes=False,
            distribution="normal", policy_hidden_sizes=(16,), value_hidden_sizes=(16,),
            # The minibatch KL here is about 3e-4, so a KL summed over the 2 devices (6e-4)
            # crosses the adaptive schedule's desired_kl / 2 = 4e-4 where the mean does not,
            # and the step sizes part.
            desired_kl=8e-4)),
    }

    def one_chunk(make_trainer, config):
      trainer = make_trainer(config, env)
      state = jax.jit(trainer.init)(np.asarray(jax.random.PRNGKey(0)))
      state, metrics = jax.jit(trainer.chunk)(state)
      host = lambda tree: [np.asarray(x) for x in jax.tree.leaves(tree)]
      return (trainer.mesh.devices.size, jax.tree.leaves(state),
              host(trainer.policy_params(state)), parallel.to_host(metrics))

    for name in CASES:
      make_trainer, config = CASES[name]
      one = one_chunk(make_trainer, dataclasses.replace(config, num_devices=1))
      two = one_chunk(make_trainer, config)
      assert (one[0], two[0]) == (1, 2), (name, one[0], two[0])
      # Everything the 2-device run replicates and that is floating: parameters, target
      # networks, optimizer moments, normalizer statistics. (Not the replay buffers' fill
      # counters: integers, per device by design.)
      keep = [x.sharding.is_fully_replicated and np.issubdtype(x.dtype, np.floating)
              for x in two[1]]
      state = [[np.asarray(parallel.to_host(x)) for x, k in zip(run[1], keep) if k]
               for run in (one, two)]
      assert len(one[1]) == len(two[1]) and len(state[0]) >= 10, (name, len(state[0]))
      for what, a, b in (("state", *state), ("policy params", one[2], two[2])):
        for i, (x, y) in enumerate(zip(a, b)):
          assert x.shape == y.shape, (name, what, i, x.shape, y.shape)
          np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-7,
                                     err_msg=f"{name}: {what} leaf {i} of {len(a)}")
      assert one[3]["train/env_steps" if name == "ddpg" else "train/iterations"] > 0, name
      assert one[3].keys() == two[3].keys(), name
      for k in one[3]:
        np.testing.assert_allclose(two[3][k], one[3][k], rtol=1e-5, atol=1e-7,
                                   err_msg=f"{name}: metric {k}")
      print("ok", name, len(state[0]), "replicated float leaves", flush=True)
""").replace("TESTS_DIR", repr(os.path.dirname(os.path.abspath(__file__))))


def test_one_chunk_on_one_and_two_devices_agrees(tmp_path):
  """DDPG and PPO: one chunk on a 1-device mesh and on a 2-device mesh, with identical data on
  every device, end with the same parameters, optimizer states, normalizer and metrics."""
  workers.run_local(_ONE_VS_TWO_DEVICES, tmp_path / "unused", devices=2, timeout=600)
