"""Learning from one demonstration (`sea_jax.agents.demo_dpg`, `sea_jax.envs.demonstration`).

A scalar linear system with a quadratic cost checks the linear DPG against its known answer (the
discounted LQR gain); the SEA arm checks the DMP wrapper, the demonstration phase, `learn_dmp`
and checkpoint/resume. Configs are small: these check behaviour, not the benchmark.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from sea_jax.agents import demo_dpg, guided, registry
from sea_jax.app import runs
from sea_jax.control import dmp
from sea_jax.envs import demonstration
from sea_jax.envs import env as env_lib

SMALL = dict(num_envs=8, steps_per_chunk=4, batch_size=8, replay_size=64, eval_episodes=4,
             hidden_sizes=(16,))
"""A SEA run small enough to compile and run in seconds: each chunk is 4 steps of 8 envs."""


def _leaves_equal(a, b) -> bool:
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                    for x, y in zip(la, lb))


# --------------------------------------------------------------------------------- config


@pytest.mark.parametrize("field, value", [("variant", "nonlinear"), ("features", "pixels"),
                                          ("optimizer", "rmsprop"), ("discounting", 1.0),
                                          ("k_c", -1.0), ("demo_phase_steps", -1),
                                          ("noise_std", float("nan"))])
def test_config_rejects_bad_values_naming_the_field(field, value):
  with pytest.raises(ValueError, match=field):
    demo_dpg.DemoDPGConfig(**{field: value})


def test_registered_as_demo_dpg():
  module, config = registry.ALGOS["demo-dpg"].load()
  assert module is demo_dpg and config is demo_dpg.DemoDPGConfig


# --------------------------------------------------------------------------------- critic


def test_compatible_critic_gradient_in_u_is_w():
  k = jax.random.split(jax.random.PRNGKey(0), 5)
  critic = {"w": jax.random.normal(k[0], (4, 3)), "v": jax.random.normal(k[1], (8,))}
  phi = jax.random.normal(k[2], (5, 4))
  u, mu = jax.random.normal(k[3], (5, 3)), jax.random.normal(k[4], (5, 3))
  grad_u = jax.vmap(jax.grad(lambda u, phi, mu: demo_dpg.compatible_q(
      critic, phi[None], u[None], mu[None])[0]))(u, phi, mu)
  np.testing.assert_allclose(grad_u, phi @ critic["w"], rtol=1e-5, atol=1e-6)
  # At u = mu the advantage vanishes: Q(s, mu(s)) = V_v(s) = v^T [phi, phi^2].
  np.testing.assert_allclose(demo_dpg.compatible_q(critic, phi, mu, mu),
                             jnp.concatenate([phi, phi**2], -1) @ critic["v"], rtol=1e-5)


class ScalarLQ(Env):
  """`x' = a x + b u`, reward `-(q x^2 + r u^2)`, x0 uniform in [-0.3, 0.3]; obs `[x]`."""

  a, b, q, r = 1.02, 0.2, 1.0, 0.1
  episode_length = 20
  observation_size = 1
  action_size = 1
  backend = "probe"

  def reset(self, rng):
    x = jax.random.uniform(rng, (1,), minval=-0.3, maxval=0.3)
    zero = jnp.zeros(())
    return State(pipeline_state=x, obs=x, reward=zero, done=zero, metrics={}, info={})

  def step(self, state, action):
    x, u = state.obs, jnp.clip(action, -1.0, 1.0)
    x1 = self.a * x + self.b * u
    return state.replace(pipeline_state=x1, obs=x1, reward=-(self.q * x[0]**2 + self.r * u[0]**2))


def _discounted_lqr_gain(a, b, q, r, gamma) -> float:
  # Riccati iteration of the discounted problem: P = q + g a^2 P - (g a b P)^2 / (r + g b^2 P),
  # optimal u = -K x with K = g a b P / (r + g b^2 P).
  p = q
  for _ in range(10_000):
    p = q + gamma * a * a * p - (gamma * a * b * p)**2 / (r + gamma * b * b * p)
  return gamma * a * b * p / (r + gamma * b * b * p)


def test_linear_dpg_converges_to_the_lqr_gain():
  env = ScalarLQ()
  gamma = 0.9
  gain = _discounted_lqr_gain(env.a, env.b, env.q, env.r, gamma)  # 2.21
  config = demo_dpg.DemoDPGConfig(
      variant="linear", features="obs", discounting=gamma, num_envs=256, steps_per_chunk=50,
      demo_phase_steps=256 * 200,
      noise_std=0.1, actor_learning_rate=1e-2, critic_learning_rate=1e-2, value_learning_rate=1e-2,
      eval_episodes=16)
  trainer = demo_dpg.make_trainer(config, env)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  chunk = jax.jit(trainer.chunk)
  for _ in range(60):
    state, _ = chunk(state)
  theta = np.asarray(state.actor["theta"])  # [x, 1] -> u: the gain and an offset
  assert abs(theta[0, 0] + gain) < 0.1 * gain, (theta, gain)
  assert abs(theta[1, 0]) < 0.1
  # The learned law scores like the LQR law (episode returns, from the same starts).
  lqr = jax.jit(trainer.evaluate_params)(demo_dpg.PolicyParams(
      actor={"theta": jnp.array([[-gain], [0.0]], jnp.float32)}))
  learned = jax.jit(trainer.evaluate_params)(trainer.policy_params(state))
  zero = jax.jit(trainer.evaluate_params)(demo_dpg.PolicyParams(
      actor={"theta": jnp.zeros((2, 1), jnp.float32)}))
  # Returns are negative: within 10% of the optimum, where no feedback costs several times more.
  assert learned["eval/episode_reward"] > 1.1 * lqr["eval/episode_reward"]
  assert zero["eval/episode_reward"] < 2 * lqr["eval/episode_reward"]


def test_action_repeat_holds_each_action_and_counts_its_env_steps():
  # The run settings are `base.RunConfig`'s, `action_repeat` included: 5 decisions of 4 envs,
  # each held 2 env steps, are 40 env steps, and each episode is 10 env steps in.
  config = demo_dpg.DemoDPGConfig(variant="linear", features="obs", num_envs=4,
                                  steps_per_chunk=5, action_repeat=2, demo_phase_steps=0,
                                  eval_episodes=2)
  assert config.env_steps_per_chunk == 40
  trainer = demo_dpg.make_trainer(config, ScalarLQ())
  state, metrics = jax.jit(trainer.chunk)(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
  assert trainer.env_steps(state) == int(metrics["train/env_steps"]) == 40
  np.testing.assert_array_equal(state.episode_steps, 10)
  with pytest.raises(ValueError, match="^action_repeat: got 3, the episode length 20"):
    demo_dpg.make_trainer(demo_dpg.DemoDPGConfig(
        variant="linear", features="obs", num_envs=4, action_repeat=3), ScalarLQ())


# --------------------------------------------------------------------------------- demonstration


@pytest.fixture(scope="module")
def fitted():
  return demonstration.fit(demonstration.load())


def test_shipped_demonstration_is_what_regenerate_records():
  shipped = demonstration.load()
  assert shipped.q.shape == (501, 3) and shipped.t[-1] == pytest.approx(5.0)
  np.testing.assert_allclose(shipped.q[0], demonstration.DEMO_START, atol=1e-6)
  np.testing.assert_allclose(shipped.q[-1], demonstration.DEMO_GOAL, atol=1e-3)
  fresh = demonstration.record_demo()
  np.testing.assert_allclose(fresh.q, shipped.q, atol=1e-5)
  np.testing.assert_allclose(fresh.qd, shipped.qd, atol=1e-4)


@pytest.mark.parametrize("content, message", [
    (None, "is not a file"),
    (b"not a zip archive", "demo: "),
    ({"t": np.arange(50) * 0.01, "q": np.zeros((50, 2))}, "2 joints"),
    ({"t": np.arange(50) * 0.01, "q": np.full((50, 3), np.nan)}, "non-finite"),
    ({"t": np.arange(50) * 0.01}, "no array 'q'"),
])
def test_a_bad_demonstration_file_raises_one_clear_value_error(tmp_path, content, message):
  path = tmp_path / "demo.npz"
  if isinstance(content, bytes):
    path.write_bytes(content)
  elif content is not None:
    np.savez(path, **content)
  config = demo_dpg.DemoDPGConfig(demo=str(path), **SMALL)
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload"))
  with pytest.raises(ValueError, match=message) as info:
    demo_dpg.make_trainer(config, env)
  text = str(info.value)
  assert "\n" not in text and str(path) in text


def test_retargeted_dmp_starts_at_the_start_and_ends_at_the_goal(fitted):
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach"))
  wrapped = demonstration.DMPWrapper(env, fitted)
  keys = jax.random.split(jax.random.PRNGKey(1), 16)
  state = jax.vmap(wrapped.reset)(keys)
  start, goal = state.info["start"], state.info["goal"]
  np.testing.assert_array_equal(state.info["dmp"].q, start)
  np.testing.assert_array_equal(state.info["dmp"].x, 1.0)
  # Over the demonstration's duration (the episode) the retargeted DMP goes from the start to
  # the goal, the base yaw the short way round (its goal within pi of the start).
  g = state.info["dmp_g"]
  assert float(jnp.max(jnp.abs(g[:, 0] - start[:, 0]))) <= np.pi
  np.testing.assert_allclose(env_lib.wrap_error(g, goal), 0.0, atol=1e-5)
  ref = jax.vmap(lambda p: dmp.rollout(p, env.episode_length + 1, env.dt))(
      jax.vmap(lambda s, g: demonstration.retarget(fitted, s, g))(start, goal))
  np.testing.assert_allclose(ref.q[:, 0], start, atol=1e-6)
  np.testing.assert_allclose(env_lib.wrap_error(ref.q[:, -1], goal), 0.0, atol=3e-3)
  # The wrapper advances the same DMP: its state after 3 steps is the rollout's sample 3.
  step = jax.jit(jax.vmap(wrapped.step))
  s = state
  for _ in range(3):
    s = step(s, s.obs[:, demonstration.NOMINAL])
  np.testing.assert_allclose(s.info["dmp"].q, ref.q[:, 3], atol=1e-5)
  # The observation's DMP action is what `nominal_action` recomputes from the observation.
  np.testing.assert_allclose(demonstration.nominal_action(fitted, s.obs, env.dt),
                             s.obs[:, demonstration.NOMINAL], atol=1e-6)


def test_phase_stopping_slows_the_dmp_while_the_arm_lags(fitted):
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach"))
  k_c = 100.0
  free, coupled = demonstration.DMPWrapper(env, fitted), demonstration.DMPWrapper(env, fitted, k_c)
  start = free.reset(jax.random.PRNGKey(2)).info["start"]
  # Hold the arm at its start (action = the start): it lags the DMP, so the coupled phase waits.
  hold = start / jnp.asarray(env_lib.POSITION_RANGE)

  def run(wrapped):
    s = jax.lax.fori_loop(0, 99, lambda _, s: wrapped.step(s, hold),
                          wrapped.reset(jax.random.PRNGKey(2)))
    return s, wrapped.step(s, hold)

  (free_99, free_100), (coupled_99, coupled_100) = jax.jit(lambda: (run(free), run(coupled)))()
  assert float(coupled_100.info["dmp"].x) > float(free_100.info["dmp"].x) + 0.02
  # The last step's phase decay is exp(-alpha_x dt / tau_eff), tau_eff = tau (1 + k_c |e|^2),
  # with e the tracking error in the observation before the step.
  for before, after, gain in ((free_99, free_100, 0.0), (coupled_99, coupled_100, k_c)):
    e = before.obs[25:28]
    tau_eff = fitted.tau * (1 + gain * jnp.sum(e**2))
    np.testing.assert_allclose(after.info["dmp"].x,
                               before.info["dmp"].x * jnp.exp(-fitted.alpha_x * env.dt / tau_eff),
                               rtol=1e-5)
  assert float(jnp.sum(coupled_99.obs[25:28]**2)) > 1e-3  # the arm did lag


# --------------------------------------------------------------------------------- the learner


@pytest.fixture(scope="module")
def linear_run():
  """A linear run on reach-payload: chunk 1 in the demonstration phase, chunks 2-3 after it."""
  config = demo_dpg.DemoDPGConfig(variant="linear", demo_phase_steps=32, **SMALL)
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload"))
  trainer = demo_dpg.make_trainer(config, env)
  chunk = jax.jit(trainer.chunk)
  states = [jax.jit(trainer.init)(jax.random.PRNGKey(0))]
  for _ in range(3):
    states.append(chunk(states[-1])[0])
  return trainer, chunk, states


def test_demo_phase_trains_the_critic_and_not_the_actor(linear_run):
  _, _, (s0, s1, s2, _) = linear_run
  assert int(s1.env_steps) == 32
  assert not _leaves_equal(s0.critic, s1.critic)
  assert _leaves_equal(s0.actor, s1.actor) and _leaves_equal(s0.actor_opt_state, s1.actor_opt_state)
  assert not _leaves_equal(s1.actor, s2.actor)  # the actor moves after the phase


def test_without_learn_dmp_the_dmp_stays_bitwise_the_fit(linear_run, fitted):
  trainer, _, states = linear_run
  assert "dmp_weights" not in states[-1].actor
  for s in states:
    np.testing.assert_array_equal(s.env_state.info["dmp_weights"],
                                  np.broadcast_to(fitted.weights, (8,) + fitted.weights.shape))
    np.testing.assert_array_equal(s.env_state.info["dmp_goal_offset"], 0.0)
  env = demo_dpg.policy_env(trainer.config, env_lib.SeaEnv(), trainer.policy_params(states[-1]))
  np.testing.assert_array_equal(env.params.weights, fitted.weights)


def test_the_nominal_controller_is_the_dmp_replayed_alone(linear_run):
  # `Trainer.nominal` (what `sea-jax eval` and `render --policy nominal` show): the fitted DMP
  # through the internal controller, i.e. the linear policy at theta = 0, not the learned one.
  from sea_jax.agents import loop
  from sea_jax.envs import evaluation

  trainer, _, states = linear_run
  nominal = trainer.nominal
  assert nominal.label == "DMP alone (no learning)"
  task_env = loop.full_length_env(env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload")))
  record = lambda env, policy: jax.jit(lambda: evaluation.record_episode(
      env, evaluation.obs_policy(policy), episode=1))()
  alone = record(nominal.env(task_env), nominal.policy)
  params = [trainer.policy_params(s) for s in (states[0], states[-1])]
  assert not params[0].actor["theta"].any() and params[1].actor["theta"].any()
  at_zero, learned = (record(trainer.policy_env(task_env, p), trainer.make_policy(p))
                      for p in params)
  np.testing.assert_array_equal(alone["q"], at_zero["q"])
  assert not np.array_equal(alone["q"], learned["q"])
  from sea_jax.agents import ddpg
  scratch = ddpg.make_trainer(ddpg.DDPGConfig(num_envs=8, steps_per_chunk=4, batch_size=8,
                                              replay_size=64), env_lib.SeaEnv())
  assert scratch.nominal is None  # a learner from scratch has none


def test_resume_from_a_checkpoint_continues_bitwise(linear_run, tmp_path):
  trainer, chunk, states = linear_run
  ckpt = runs.Checkpoints(tmp_path, create=True)
  ckpt.save(2, states[2], {"chunk": 2, "env_steps": trainer.env_steps(states[2])})
  target = jax.jit(trainer.init)(jax.random.PRNGKey(1))  # a state of the same structure
  restored, _ = runs.Checkpoints(tmp_path).restore(target, 2)
  resumed = chunk(jax.tree.map(jnp.asarray, restored))[0]
  assert _leaves_equal(resumed, states[3])


def test_learn_dmp_makes_the_dmp_an_actor_parameter(fitted):
  config = demo_dpg.DemoDPGConfig(variant="deep", learn_dmp=True, demo_phase_steps=32, **SMALL)
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload"))
  trainer = demo_dpg.make_trainer(config, env)
  chunk = jax.jit(trainer.chunk)
  s0 = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  np.testing.assert_array_equal(s0.actor["dmp_weights"], fitted.weights)  # the fit, initially
  s1 = chunk(s0)[0]
  assert not _leaves_equal(s0.critic, s1.critic) and _leaves_equal(s0.actor, s1.actor)
  s2 = chunk(s1)[0]
  assert not np.array_equal(s2.actor["dmp_weights"], fitted.weights)
  assert not np.array_equal(s2.actor["goal_offset"], 0.0)
  # The envs step with the learned DMP, and the policy's env carries it for evaluation.
  np.testing.assert_array_equal(s2.env_state.info["dmp_weights"][0], s2.actor["dmp_weights"])
  params = trainer.policy_params(s2)
  np.testing.assert_array_equal(demo_dpg.policy_env(config, env, params).params.weights,
                                params.actor["dmp_weights"])
  metrics = jax.jit(trainer.evaluate_params)(params)
  assert 0.0 <= float(metrics["eval/success_rate"]) <= 1.0
  assert np.isfinite(float(metrics["eval/final_error_median"]))


# --------------------------------------------------------------------------------- guided


def test_guided_config_is_checked():
  with pytest.raises(ValueError, match="exploration: got 'curious'"):
    demo_dpg.DemoDPGConfig(exploration="curious")
  with pytest.raises(ValueError, match="variant: got 'linear'; guided exploration"):
    demo_dpg.DemoDPGConfig(exploration="guided", variant="linear")
  with pytest.raises(ValueError, match="guided.trust_region: got 'actor'"):
    demo_dpg.DemoDPGConfig(exploration="guided",
                           guided=guided.GuidedConfig(trust_region="actor"))
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload", backend="fused"))
  with pytest.raises(ValueError, match="guided.rollouts: got 3"):
    demo_dpg.make_trainer(demo_dpg.DemoDPGConfig(**{
        **demo_dpg.GUIDED_SETTINGS, "num_envs": 16,
        "guided": guided.GuidedConfig(rollouts=3, actor_rollouts=1)}), env)


def test_a_guided_chunk_drives_the_envs_by_the_controllers_and_trains_dmp_plus_residual():
  """Guided exploration with the actor `DMP + residual`: the controllers act, their actions are
  the stored teachers (relabelled after the C-step), and the residual moves toward them."""
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload", backend="fused"))
  config = demo_dpg.DemoDPGConfig(**{
      **demo_dpg.GUIDED_SETTINGS, "num_envs": 16, "episode_length": 50, "steps_per_chunk": 10,
      "grad_updates_per_step": 2, "batch_size": 32, "replay_size": 4096, "hidden_sizes": (32,),
      "guided": guided.GuidedConfig(rollouts=4, actor_rollouts=1, condition_iterations=2)})
  trainer = demo_dpg.make_trainer(config, env)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  # Every env starts its condition's episode, and the DMP in its state is that episode's.
  q = np.asarray(state.env_state.pipeline_state.qpos).reshape(4, 4, -1)
  np.testing.assert_array_equal(q, np.repeat(q[:, :1], 4, axis=1))
  new, metrics = jax.jit(trainer.chunk)(state)
  assert trainer.env_steps(new) == 16 * 5 * 10
  assert float(metrics["train/episodes"]) == 16
  assert all(np.isfinite(float(v)) for v in metrics.values())
  assert 0 < float(metrics["train/guided_kl"]) and float(metrics["train/guided_model_error"]) < 0.01
  np.testing.assert_array_equal(new.conditions.age, [1, 0, 1, 0])
  # The stored teachers are the improved controllers' actions at the visited states.
  size = int(new.replay.size)
  assert size == 16 * 10
  data = jax.tree.map(lambda a: np.asarray(a[:size]), new.replay.data)
  assert np.all(np.abs(data.teacher) <= 1.0) and np.std(data.teacher) > 0.01
  # The applied actions of the controller-driven envs are their teachers plus the noise (std
  # 0.02), before the relabelling moved the labels by the C-step's change.
  driven = (np.arange(size) % 4) != 0  # env 0 of each condition is the actor's
  diff = data.action[driven] - data.teacher[driven]
  assert np.median(np.abs(diff)) < 0.2
  # The actor is the DMP plus its residual (bounded by residual_scale): at the start it is the
  # DMP's command in the observation, and training moved it.
  obs = new.env_state.obs
  before = trainer.make_policy(trainer.policy_params(state))(obs)[0]
  after = trainer.make_policy(trainer.policy_params(new))(obs)[0]
  nominal = np.asarray(obs[:, demonstration.NOMINAL])
  assert np.abs(np.asarray(before) - np.clip(nominal, -1, 1)).max() <= config.residual_scale + 1e-6
  assert np.abs(np.asarray(after) - np.asarray(before)).max() > 1e-4
