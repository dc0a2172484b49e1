"""Guided exploration (`sea_jax.agents.guided`, `ddpg.DDPGConfig(exploration='guided')`)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.agents import base, ddpg, guided
from sea_jax.control import ilqr
from sea_jax.envs import env as env_lib
from sea_jax.envs import model_based

N, M = 12, 3  # the arm's state and action sizes, which the cost's weights assume


def _controller(T, u_bar, K=None, x_bar=None):
  u_bar = jnp.broadcast_to(jnp.asarray(u_bar, jnp.float32), (T, M))
  return ilqr.LinearController(
      x_bar=jnp.zeros((T + 1, N)) if x_bar is None else x_bar, u_bar=u_bar,
      k=jnp.zeros((T, M)), K=jnp.zeros((T, M, N)) if K is None else K)


def test_kl_along_is_the_mean_squared_action_change_over_twice_the_variance():
  T, noise = 5, 0.1
  old = _controller(T, 0.0)
  new = _controller(T, [0.1, -0.2, 0.0])
  assert float(guided.kl_along(new, old, noise)) == pytest.approx((0.01 + 0.04) / (2 * 0.01),
                                                                  rel=1e-5)
  # A feedback gain of the old controller counts at the new nominal's states.
  K = jnp.zeros((T, M, N)).at[:, 0, 0].set(1.0)
  x_bar = jnp.zeros((T + 1, N)).at[:, 0].set(0.3)
  new = _controller(T, 0.0, x_bar=x_bar)
  old = _controller(T, 0.0, K=K)
  assert float(guided.kl_along(new, old, noise)) == pytest.approx(0.09 / 0.02, rel=1e-5)


def _linear_rollouts(A, B, c, controller, x0, R, noise, rng):
  """Rollouts of a linear system under `controller` plus noise (the data of a condition)."""
  step = lambda x, u: A @ x + B @ u + c
  return model_based.collect_rollouts(step, controller, x0, noise, R, rng)


def _problem(T=20):
  rng = np.random.default_rng(0)
  A = np.eye(N) + 0.05 * rng.standard_normal((N, N)) * (rng.random((N, N)) < 0.2)
  A = jnp.asarray(A * 0.98, jnp.float32)
  B = jnp.asarray(0.2 * rng.standard_normal((N, M)), jnp.float32)
  c = jnp.zeros(N)
  x_ref = jnp.zeros((T + 1, N)).at[:, :3].set(0.3)
  ref = guided.Reference(x=x_ref, u=jnp.zeros((T, M)))
  return A, B, c, ref


def test_c_step_improves_the_true_cost_and_keeps_its_trust_region():
  T = 20
  A, B, c, ref = _problem(T)
  config = guided.GuidedConfig(rollouts=32, noise=0.05, kl_step=1.0)
  old = _controller(T, 0.0)
  x0 = jnp.zeros(N)
  x, u = _linear_rollouts(A, B, c, old, x0, 32, 0.05, jax.random.PRNGKey(0))
  cost = guided.condition_cost(ref, config)
  true = lambda x, u, t: A @ x + B @ u + c
  limits = model_based.action_limits()

  def true_cost(controller):
    x, u = jnp.zeros((T + 1, N)), []
    xs = [x0]
    for t in range(T):
      ut = ilqr.controller_action(controller, xs[-1], t, *limits)
      u.append(ut)
      xs.append(true(xs[-1], ut, t))
    return float(ilqr.trajectory_cost(cost, jnp.stack(xs), jnp.stack(u)))

  # One compiled C-step for the three trust regions (the size is a traced argument).
  step = jax.jit(lambda x, u, e, kl: guided.c_step(x, u, old, e, ref, config, kl_step=kl))
  loose = step(x, u, jnp.ones(()), 1e6)
  # A loose trust region: the smallest eta is taken, and the controller is iLQR's on the fitted
  # model, which (noise-free linear dynamics) is iLQR's on the true model with the same penalty.
  assert float(loose.eta) == pytest.approx(guided.ETA_FACTORS[0], rel=1e-5)
  exact = ilqr.ilqr(true, guided.with_trust_region(cost, old, loose.eta, config.noise), x0, old,
                    limits, ilqr.ILQRConfig(max_iterations=10))
  assert true_cost(loose.controller) == pytest.approx(true_cost(exact.controller), rel=1e-3)
  assert true_cost(loose.controller) < 0.5 * true_cost(old)
  assert float(loose.model_error) < 1e-4

  tight = step(x, u, jnp.ones(()), 0.5)
  assert float(tight.kl) <= 0.5 + 1e-6
  assert float(tight.kl) < float(loose.kl)
  assert float(tight.eta) > float(loose.eta)
  assert true_cost(old) > true_cost(tight.controller) > true_cost(loose.controller)
  # An unreachable trust region takes the largest eta tried: almost the old controller.
  none = step(x, u, jnp.ones(()), 1e-9)
  assert float(none.eta) == pytest.approx(guided.ETA_FACTORS[-1], rel=1e-5)
  assert float(none.kl) < float(tight.kl)


def test_linearize_actor_is_exact_for_an_actor_linear_in_the_state():
  R, T = 5, 4
  rng = np.random.default_rng(1)
  W = jnp.asarray(rng.standard_normal((T, M, N)), jnp.float32)
  b = jnp.asarray(rng.standard_normal((T, M)), jnp.float32)
  x = jnp.asarray(rng.standard_normal((R, T + 1, N)), jnp.float32)
  u = jnp.einsum("tij,rtj->rti", W, x[:, :T]) + b
  lin = guided.linearize_actor(x, u, jnp.broadcast_to(W, (R, T, M, N)))
  np.testing.assert_allclose(lin.x_bar, jnp.mean(x, axis=0), rtol=1e-6)
  probe = jnp.asarray(rng.standard_normal((T, N)), jnp.float32)
  got = jax.vmap(lambda xk, k: guided.mean_action(lin, xk, k))(probe, jnp.arange(T))
  np.testing.assert_allclose(got, jnp.einsum("tij,tj->ti", W, probe) + b, rtol=1e-4, atol=1e-5)
  # A nonlinear actor: the expansions are averaged (the mean of the rollouts' actions at the
  # mean state when every Jacobian is zero).
  flat = guided.linearize_actor(x, u, jnp.zeros((R, T, M, N)))
  np.testing.assert_allclose(flat.u_bar, jnp.mean(u, axis=0), rtol=1e-5)


def test_c_step_around_the_actor_keeps_its_trust_region_to_the_actor():
  """MDGPS's C-step: the KL is to the anchor (the linearized actor), not to the controller that
  ran; a tight trust region gives a controller near the anchor."""
  T = 20
  A, B, c, ref = _problem(T)
  config = guided.GuidedConfig(rollouts=32, noise=0.05, trust_region="actor")
  old = _controller(T, 0.0)
  anchor = _controller(T, [0.3, -0.3, 0.2])
  x, u = _linear_rollouts(A, B, c, old, jnp.zeros(N), 32, 0.05, jax.random.PRNGKey(0))
  step = jax.jit(lambda kl, anchor: guided.c_step(x, u, old, jnp.ones(()), ref, config, anchor,
                                                  kl_step=kl))
  tight = step(0.5, anchor)
  assert float(tight.kl) <= 0.5 + 1e-6
  assert float(tight.kl) == pytest.approx(float(guided.kl_along(tight.controller, anchor,
                                                                config.noise)), rel=1e-5)
  # Near the anchor, far from the controller that ran.
  assert float(guided.kl_along(tight.controller, old, config.noise)) > 10 * float(tight.kl)
  # No anchor given: the old controller is the anchor, as with trust_region='controller'; and a
  # traced `kl_step` is the config's of the same value.
  same = step(0.5, old)
  plain = jax.jit(lambda: guided.c_step(x, u, old, jnp.ones(()), ref,
                                        dataclasses.replace(config, kl_step=0.5)))()
  np.testing.assert_allclose(same.controller.u_bar, plain.controller.u_bar, rtol=1e-6)
  with pytest.raises(ValueError, match="needs the actor's actions"):
    guided.improve(guided.Conditions(keys=jnp.zeros((1, 2), jnp.uint32), controller=jax.tree.map(
        lambda a: a[None], old), reference=jax.tree.map(lambda a: a[None], ref),
        eta=jnp.ones(1), age=jnp.zeros(1, jnp.int32)), x, u, 32, config)


def test_actions_label_every_env_with_its_conditions_controller():
  T, R = 4, 3
  ctrl = jax.tree.map(lambda *a: jnp.stack(a),
                      _controller(T, [0.1, 0.2, 0.3]), _controller(T, [-0.5, 0.0, 0.5]))
  conditions = guided.Conditions(keys=jnp.zeros((2, 2), jnp.uint32), controller=ctrl,
                                 reference=None, eta=jnp.ones(2), age=jnp.zeros(2, jnp.int32))
  x = jnp.zeros((2 * R, N))
  actor = jnp.full((2 * R, M), 0.9)
  applied, teacher = guided.actions(conditions, x, jnp.asarray(1), R, 0.0, jax.random.PRNGKey(0),
                                    actor, actor_rollouts=1)
  expected = np.repeat([[0.1, 0.2, 0.3], [-0.5, 0.0, 0.5]], R, axis=0)
  np.testing.assert_allclose(teacher, expected, rtol=1e-6)
  by_actor = np.arange(2 * R) % R == 0
  np.testing.assert_allclose(np.asarray(applied)[by_actor], 0.9, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(applied)[~by_actor], expected[~by_actor], rtol=1e-6)
  noisy, _ = guided.actions(conditions, x, jnp.asarray(1), R, 0.05, jax.random.PRNGKey(0))
  spread = np.asarray(noisy) - expected
  assert 0.01 < np.std(spread) < 0.1 and np.all(np.abs(noisy) <= 1.0)


def test_relabel_gives_each_env_its_conditions_new_action_at_its_states():
  T, R = 3, 2
  K = jnp.zeros((T, M, N)).at[:, 1, 4].set(2.0)
  ctrl = jax.tree.map(lambda *a: jnp.stack(a), _controller(T, [0.1, 0.2, 0.3], K=K),
                      _controller(T, [-0.5, 0.0, 0.5]))
  conditions = guided.Conditions(keys=jnp.zeros((2, 2), jnp.uint32), controller=ctrl,
                                 reference=None, eta=jnp.ones(2), age=jnp.zeros(2, jnp.int32))
  x = jnp.zeros((2 * R, T, N)).at[:, :, 4].set(jnp.arange(T) * 0.1)
  labels = np.asarray(guided.relabel(conditions, x, R))
  assert labels.shape == (2 * R, T, M)
  np.testing.assert_allclose(labels[:R, :, 1], np.broadcast_to(0.2 + 0.2 * np.arange(T), (R, T)),
                             atol=1e-6)
  np.testing.assert_allclose(labels[R:], np.broadcast_to([-0.5, 0.0, 0.5], (R, T, M)), rtol=1e-6)


@pytest.fixture(scope="module")
def payload_env():
  return env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload", action_mode="position",
                                          backend="fused"))


def test_reference_and_first_controller_are_the_classical_ones(payload_env):
  env = payload_env
  q0 = jnp.asarray([0.3, -0.2, 0.4])
  goal = jnp.asarray([-0.5, 0.6, -0.3])
  ref = guided.reference(env, q0, goal, 100, 5, 1.5)
  assert ref.x.shape == (101, 12) and ref.u.shape == (100, 3)
  np.testing.assert_allclose(ref.x[0, :3], q0, atol=1e-6)
  np.testing.assert_allclose(ref.x[-1, :3], goal, atol=1e-6)
  np.testing.assert_allclose(ref.u[-1], goal / env_lib.POSITION_RANGE, atol=1e-6)
  c = guided.initial_controller(env, ref)
  np.testing.assert_array_equal(c.u_bar, ref.u)
  assert float(jnp.max(jnp.abs(c.K))) == 0.0
  # A yaw goal whose short way lies beyond position mode's reach is taken the long way.
  # (3.1 -> -2.3: the short way ends at 3.98 rad, beyond 1.25 pi = 3.93.)
  far = guided.reference(env, jnp.asarray([3.1, 0.0, 0.0]), jnp.asarray([-2.3, 0.0, 0.0]),
                         100, 5, 1.5)
  assert abs(float(far.x[-1, 0]) - (-2.3)) < 1e-5
  near = guided.reference(env, jnp.asarray([3.0, 0.0, 0.0]), jnp.asarray([-2.5, 0.0, 0.0]),
                          100, 5, 1.5)
  assert abs(float(near.x[-1, 0]) - (2 * np.pi - 2.5)) < 1e-5  # the short way, within reach
  assert float(jnp.max(jnp.abs(far.u))) <= 1.0
  # The goal reference: at the goal (the same way round), at rest, from the first step; its
  # motors hold the links there, as the quintic's last point does.
  at_goal = guided.reference(env, q0, goal, 100, 5, 1.5, shape="goal")
  np.testing.assert_allclose(at_goal.x, jnp.broadcast_to(ref.x[-1], at_goal.x.shape), atol=1e-5)
  np.testing.assert_allclose(at_goal.u, jnp.broadcast_to(ref.u[-1], at_goal.u.shape), atol=1e-6)
  far_goal = guided.reference(env, jnp.asarray([3.1, 0.0, 0.0]), jnp.asarray([-2.3, 0.0, 0.0]),
                              100, 5, 1.5, shape="goal")
  np.testing.assert_allclose(far_goal.x[:, 0], far.x[-1, 0], atol=1e-5)


def test_observation_at_the_arm_state_is_the_envs_observation(payload_env):
  """`model_based.observation_at`, through which MDGPS differentiates the actor: the env's
  observation at its own state, and the link angles' part moves with `x`."""
  env = payload_env
  state = env.reset(jax.random.PRNGKey(4))
  state = env.step(state, jnp.asarray([0.2, -0.1, 0.3]))
  x = model_based.arm_state(env, state.pipeline_state)
  np.testing.assert_allclose(model_based.observation_at(env, state, x), state.obs, atol=1e-6)
  J = jax.jacfwd(lambda xa: model_based.observation_at(env, state, xa))(x)
  np.testing.assert_allclose(J[:3, :3], np.eye(3), atol=1e-6)  # wrap_error(q, goal)
  assert np.abs(np.asarray(J[:, 3:6])).max() > 0  # the spring torques see the motors


def test_aged_conditions_are_replaced_and_the_others_kept(payload_env):
  config = guided.GuidedConfig(condition_iterations=2)
  conds = guided.initial_conditions(payload_env, jax.random.PRNGKey(0), 4, 10, 5, config)
  np.testing.assert_array_equal(conds.age, [0, 1, 0, 1])
  conds = conds.replace(eta=jnp.full(4, 7.0))
  after = guided.replace_aged(payload_env, conds, jax.random.PRNGKey(1), 10, 5, config)
  np.testing.assert_array_equal(after.age, [1, 0, 1, 0])
  old = np.asarray([False, True, False, True])
  np.testing.assert_array_equal(np.asarray(after.eta), np.where(old, 1.0, 7.0))
  keys_same = np.all(np.asarray(after.keys) == np.asarray(conds.keys), axis=1)
  np.testing.assert_array_equal(keys_same, ~old)
  np.testing.assert_array_equal(after.controller.u_bar[0], conds.controller.u_bar[0])


def test_config_refuses_bad_values():
  with pytest.raises(ValueError, match="rollouts: got 1"):
    guided.GuidedConfig(rollouts=1)
  with pytest.raises(ValueError, match="actor_rollouts: got 4, must be < rollouts"):
    guided.GuidedConfig(rollouts=4, actor_rollouts=4)
  with pytest.raises(ValueError, match="exploration"):
    ddpg.DDPGConfig(exploration="curious")
  with pytest.raises(ValueError, match="trust_region: got 'policy', expected one of "
                                       "'controller', 'actor'"):
    guided.GuidedConfig(trust_region="policy")
  with pytest.raises(ValueError, match="reference: got 'step', expected one of 'quintic', 'goal'"):
    guided.GuidedConfig(reference="step")


def _tiny(**overrides):
  return ddpg.DDPGConfig(**{
      **ddpg.GUIDED_SETTINGS, "num_envs": 16, "episode_length": 50, "steps_per_chunk": 10,
      "grad_updates_per_step": 1, "batch_size": 32, "warmup_steps": 0, "replay_size": 4096,
      "actor_hidden_sizes": (32, 32), "critic_hidden_sizes": (32, 32),
      "guided": guided.GuidedConfig(rollouts=4, actor_rollouts=1, condition_iterations=2),
      **overrides})


def test_a_guided_chunk_runs_the_controllers_and_stores_their_actions(payload_env):
  trainer = ddpg.make_trainer(_tiny(), payload_env)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  chunk = jax.jit(trainer.chunk)
  new, metrics = chunk(state)
  assert trainer.env_steps(new) == 16 * 5 * 10
  assert all(np.isfinite(float(v)) for v in metrics.values())
  assert float(metrics["train/episodes"]) == 16  # every env ran one whole episode
  assert 0 < float(metrics["train/guided_kl"])
  # The transitions carry the controllers' actions; each condition's controller changed.
  size = int(new.replay.size)
  assert size == 16 * 10
  teacher = np.asarray(new.replay.data.teacher[:size])
  assert np.all(np.abs(teacher) <= 1.0) and np.std(teacher) > 0.01
  np.testing.assert_array_equal(new.conditions.age, [1, 0, 1, 0])
  changed = np.abs(np.asarray(new.conditions.controller.u_bar)
                   - np.asarray(state.conditions.controller.u_bar)).max(axis=(1, 2))
  assert np.all(changed[[0, 2]] > 0)
  # Every env restarts at its condition's start: the envs of a condition are equal.
  q = np.asarray(new.env_state.pipeline_state.qpos).reshape(4, 4, -1)
  np.testing.assert_array_equal(q, np.repeat(q[:, :1], 4, axis=1))
  # Same seed, same run.
  again, _ = chunk(state)
  for a, b in zip(jax.tree.leaves(again.actor_params), jax.tree.leaves(new.actor_params)):
    np.testing.assert_array_equal(a, b)


def test_a_guided_chunk_with_the_trust_region_around_the_actor(payload_env):
  """`trust_region='actor'` (MDGPS): the chunk linearizes the actor at every env's state; its
  C-step's KL is to that linearization (the actor is near zero at init, the classical controller
  is not: a tight trust region keeps the new controllers close to the actor)."""
  config = _tiny(guided=guided.GuidedConfig(rollouts=4, actor_rollouts=1, condition_iterations=2,
                                            trust_region="actor", kl_step=0.5))
  trainer = ddpg.make_trainer(config, payload_env)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  new, metrics = jax.jit(trainer.chunk)(state)
  assert all(np.isfinite(float(v)) for v in metrics.values())
  assert 0 < float(metrics["train/guided_kl"]) <= 0.5 + 1e-5 or \
      float(metrics["train/guided_eta"]) > 10
  # The improved controllers' actions moved from the classical controller's toward the actor's.
  policy = trainer.make_policy(trainer.policy_params(new))
  u_actor = policy(new.env_state.obs)[0]
  assert np.abs(np.asarray(u_actor)).max() < 0.5
  before = np.abs(np.asarray(state.conditions.controller.u_bar)).mean()
  after = np.abs(np.asarray(new.conditions.controller.u_bar)[[0, 2]]).mean()
  assert after < before


def test_guided_settings_are_checked_against_the_env(payload_env):
  with pytest.raises(ValueError, match="steps_per_chunk: got 15.*multiple of the 10 decisions"):
    ddpg.make_trainer(_tiny(steps_per_chunk=15), payload_env)
  with pytest.raises(ValueError, match="replay_size: got 100, guided exploration relabels"):
    ddpg.make_trainer(_tiny(replay_size=100, batch_size=32), payload_env)
  with pytest.raises(ValueError, match="guided.rollouts: got 3"):
    ddpg.make_trainer(_tiny(guided=guided.GuidedConfig(rollouts=3, actor_rollouts=1)),
                      payload_env)
  torque = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", action_mode="torque", backend="fused"))
  with pytest.raises(ValueError, match="action_repeat: got 5, guided exploration in torque"):
    ddpg.make_trainer(_tiny(), torque)


def test_local_controllers_learn_the_payload_of_their_conditions(payload_env):
  """GPS without the actor: iLQR on fitted models turns the classical controller (which droops
  under the unknown payload) into controllers that reach their goals, in two iterations."""
  env, R, AR = payload_env, 8, 5
  T = env.episode_length // AR
  config = guided.GuidedConfig(rollouts=R, condition_iterations=100, actor_rollouts=0)

  def run(conds, rng, noise):
    state = jax.vmap(env.reset)(guided.env_keys(conds, R))

    def body(state, inp):
      k, key = inp
      x = jax.vmap(lambda d: model_based.arm_state(env, d))(state.pipeline_state)
      a, _ = guided.actions(conds, x, k, R, noise, key)
      return base.repeat_step(env, state, a, AR).env_state, (x, a)

    state, (xs, us) = jax.lax.scan(body, state, (jnp.arange(T), jax.random.split(rng, T)))
    xT = jax.vmap(lambda d: model_based.arm_state(env, d))(state.pipeline_state)
    xs = jnp.concatenate([xs, xT[None]]).swapaxes(0, 1)
    return xs, us.swapaxes(0, 1), jax.vmap(env.final_outcome)(state)

  @jax.jit
  def iteration(conds, rng):
    xs, us, _ = run(conds, rng, config.noise)
    _, _, clean = run(conds, rng, 0.0)
    conds, metrics = guided.improve(conds, xs, us, R, config)
    return conds, clean.final_error

  conds = guided.initial_conditions(env, jax.random.PRNGKey(3), 4, T, AR, config)
  errors = []
  for i in range(3):
    conds, err = iteration(conds, jax.random.PRNGKey(i))
    errors.append(float(jnp.median(err)))
  assert errors[0] > 0.04  # the classical controller under the payload
  assert errors[2] < 0.3 * errors[0]
  assert errors[2] < 0.03


def test_the_benchmark_summarizes_seeds_and_refuses_bad_sizes(capsys):
  import pathlib
  import sys
  sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
  import guided as bench  # benchmarks/guided.py
  runs = [{"seed": s, "points": [{"env_steps": 0, "success": v, "final_error_median": e,
                                   "peak_contact_force_median": f}]}
          for s, v, e, f in ((0, 0.5, 0.1, 9.0), (1, 0.75, 0.01, 0.0), (2, 1.0, 0.001, 12.0))]
  (row,) = bench.summarize(runs)
  assert row["success"] == 0.75 and row["success_range"] == [0.5, 1.0]
  assert row["final_error_median"] == 0.01 and row["final_error_median_range"] == [0.001, 0.1]
  assert row["peak_contact_force_median"] == 9.0
  for argv, message in ((["--rollouts", "1"], "--rollouts: got 1, must be >= 2"),
                        (["--task", "seed"], "argument --task: invalid choice: 'seed'")):
    with pytest.raises(SystemExit) as e:
      bench.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err
