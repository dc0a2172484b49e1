"""The SEA env: MJX against native MuJoCo, the applied spring law, the Brax contract, failure cases."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sea_jax.sim import dynamics, model

from sea_jax.envs import env as env_lib, randomization, wrappers

MJX_NATIVE_ATOL = 2e-3  # rad: float32 MJX against float64 mj_step over 1 s under torque
SPRING_ATOL = 1e-3  # Nm: applied spring torque against the hand-worked law (float32)


@pytest.fixture(scope="module")
def env():
  return env_lib.SeaEnv(env_lib.EnvConfig(task="reach", episode_length=20))


def test_mjx_matches_native_mujoco():
  m = model.make_model()
  mx = mjx.put_model(m)
  T = 1000  # 1 s at 1 ms
  t = np.arange(T)[:, None] * 1e-3
  ctrl = 30.0 * np.sin(2 * math.pi * np.array([0.7, 1.1, 1.9]) * t + np.array([0.0, 1.0, 2.0]))
  qpos0 = np.array([0.1, 0.0, -0.6, -0.7, 0.4, 0.3])

  d = mujoco.MjData(m)
  d.qpos[:] = qpos0
  native = []
  for u in ctrl:
    d.ctrl[:] = u
    mujoco.mj_step(m, d)
    native.append(d.qpos.copy())
  native = np.asarray(native)

  def run(ctrl):
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos0, jnp.float32))
    def body(dx, u):
      dx = mjx.step(mx, dx.replace(ctrl=u))
      return dx, dx.qpos
    return jax.lax.scan(body, dx, ctrl)[1]

  ours = np.asarray(jax.jit(run)(jnp.asarray(ctrl, jnp.float32)))
  assert np.ptp(native, axis=0).min() > 0.1  # every joint moved
  np.testing.assert_allclose(ours, native, atol=MJX_NATIVE_ATOL)


# TASK_SPEC's arm, written out here (not read from the code): the seed preset's table.
SPEC_K = (500.0, 537.0, 521.0)  # Nm/rad, joints 1-3
SPEC_BODIES = {  # name: (parent, pos in parent, mass, COM, diag inertia)
    "rotor1": ("world", (0, 0, 0), 0.5, (0, 0, 0.1), (1, 1, 1)),
    "link1": ("world", (0, 0, 0), 1.0, (0, 0, 0.55), (1, 0.083, 1)),  # the platform
    "rotor2": ("link1", (0, 0.05, 1), 0.5, (0, 0.1, 0), (1, 1, 0.083)),
    "link2": ("link1", (0, 0, 1), 1.0, (0, -0.1, 0.5), (1, 0.083, 1)),  # the lower link
    "rotor3": ("link2", (0, 0, 1), 0.5, (0, 0.1, 0), (1, 1, 0.083)),
    "link3": ("link2", (0, -0.05, 1), 1.0, (0, 0, 0.5), (1, 0.33, 1)),  # the upper link
}
SPEC_AXES = {"1": (0, 0, 1), "2": (0, 1, 0), "3": (0, 1, 0)}  # base yaw z; shoulder, elbow y


def test_model_has_task_spec_parameters():
  """The hidden parameters of the model the env simulates, against TASK_SPEC's table."""
  e = env_lib.SeaEnv(env_lib.EnvConfig(task="seed"))
  m = e.mj_model
  for name, (parent, pos, mass, com, inertia) in SPEC_BODIES.items():
    b = m.body(name)
    assert m.body(int(b.parentid[0])).name == parent, name
    np.testing.assert_allclose(b.pos, pos, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(b.quat, [1, 0, 0, 0], atol=1e-12, err_msg=name)  # no rotation
    np.testing.assert_allclose(b.mass, mass, rtol=1e-12, err_msg=name)
    np.testing.assert_allclose(b.ipos, com, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(b.inertia, inertia, rtol=1e-12, err_msg=name)
    np.testing.assert_allclose(b.iquat, [1, 0, 0, 0], atol=1e-12, err_msg=name)
  for i, axis in SPEC_AXES.items():
    for joint, body, damping in ((f"theta{i}", f"rotor{i}", 0.1), (f"q{i}", f"link{i}", 0.01)):
      j = m.joint(joint)
      assert m.body(int(j.bodyid[0])).name == body and j.type[0] == mujoco.mjtJoint.mjJNT_HINGE
      np.testing.assert_allclose(j.axis, axis, atol=1e-12, err_msg=joint)
      np.testing.assert_allclose(j.pos, 0.0, atol=1e-12, err_msg=joint)  # hinge at body origin
      np.testing.assert_allclose(m.dof_damping[j.dofadr[0]], damping, rtol=1e-12, err_msg=joint)
    # The spring: stiffness K_i on theta_i - q_i, at rest at zero deflection.
    t = m.tendon(f"spring{i}").id
    np.testing.assert_allclose(m.tendon_stiffness[t], SPEC_K[int(i) - 1], rtol=1e-12)
    np.testing.assert_allclose(m.tendon_lengthspring[t], 0.0, atol=1e-12)
    wraps = range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t])
    assert {(m.joint(int(m.wrap_objid[w])).name, m.wrap_prm[w]) for w in wraps} == {
        (f"theta{i}", 1.0), (f"q{i}", -1.0)}
    np.testing.assert_allclose(m.actuator(f"motor{i}").ctrlrange, [-100, 100])
  np.testing.assert_allclose(m.opt.timestep, 0.001)
  np.testing.assert_allclose(m.opt.gravity, [0, 0, -9.81])
  assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT  # no contacts
  assert m.nbody == 7 and m.njnt == 6 and m.nu == 3
  # The values the env steps with (its randomizable system) are the same ones.
  np.testing.assert_allclose(e.sys.stiffness, SPEC_K)
  np.testing.assert_allclose(e.sys.link_mass, [1, 1, 1])
  np.testing.assert_allclose(e.sys.rotor_inertia, [SPEC_BODIES[f"rotor{i}"][4] for i in "123"],
                             rtol=1e-6)
  np.testing.assert_allclose(e.sys.link_inertia, [SPEC_BODIES[f"link{i}"][4] for i in "123"],
                             rtol=1e-6)
  np.testing.assert_allclose(e.sys.rotor_damping, 0.1, rtol=1e-6)
  np.testing.assert_allclose(e.sys.link_damping, 0.01, rtol=1e-6)
  assert e.dt == pytest.approx(0.01)  # 100 Hz control over 1 ms physics


# Hand-worked spring torques at the deflection delta = theta - q = (0.03, -0.06, 0.09) rad with
# TASK_SPEC's K = (500, 537, 521) Nm/rad (the torques at -delta are their negatives):
SPRING_CASES = {
    # K delta: 500 * 0.03 = 15; 537 * -0.06 = -32.22; 521 * 0.09 = 46.89.
    ("linear", 0.0): (15.0, -32.22, 46.89),
    # K delta + p delta^3, p = 3000: 15 + 0.081; -32.22 - 0.648; 46.89 + 2.187.
    ("hardening", 3000.0): (15.081, -32.868, 49.077),
    # K p tanh(delta / p), p = 0.05: 25 tanh(0.6) = 25 * 0.537050; 26.85 tanh(-1.2) =
    # 26.85 * -0.833655; 26.05 tanh(1.8) = 26.05 * 0.946806.
    ("softening", 0.05): (13.426239, -22.383626, 24.664297),
    # K (delta - clip(delta, -p, p)), p = 0.01: 500 * 0.02; 537 * -0.05; 521 * 0.08.
    ("deadzone", 0.01): (10.0, -26.85, 41.68),
}


@pytest.mark.parametrize("kind, param", sorted(SPRING_CASES))
def test_simulator_applies_the_spring_law(kind, param):
  cfg = env_lib.EnvConfig(task="seed", action_mode="torque", substeps=1, backend="mjx", arm=model.ArmConfig(
      spring_kind=(kind,) * 3, spring_param=(param,) * 3))
  e = env_lib.SeaEnv(cfg)
  s = jax.jit(e.reset)(jax.random.PRNGKey(0))
  m = e.mj_model
  adr = lambda kind, attr: jnp.array([getattr(m.joint(f"{kind}{i}"), attr)[0] for i in "123"])
  q = jnp.array([0.2, -0.5, 0.4])
  assert not np.any(np.asarray(s.pipeline_state.qvel))

  @jax.jit
  def applied_force(sign):
    theta = q + sign * jnp.array([0.03, -0.06, 0.09])
    data = s.pipeline_state.replace(qpos=s.pipeline_state.qpos.at[adr("q", "qposadr")].set(q)
                                    .at[adr("theta", "qposadr")].set(theta))
    # What the simulator applies: passive force (tendon springs) plus applied force (nonlinear
    # laws), at rest so that damping contributes nothing. `mjx.step` runs `forward` at the
    # state it starts from (these positions, zero velocity) and keeps its passive force, so the
    # stepped data's `qfrc_passive` is the spring force at `data` (one substep).
    stepped = e.step(s.replace(pipeline_state=data), jnp.zeros(3)).pipeline_state
    return stepped.qfrc_passive + stepped.qfrc_applied

  for sign in (1.0, -1.0):  # both sides of rest; one compilation
    expect = sign * np.array(SPRING_CASES[(kind, param)])
    applied = np.asarray(applied_force(jnp.float32(sign)))
    np.testing.assert_allclose(applied[adr("q", "dofadr")], expect, atol=SPRING_ATOL)
    np.testing.assert_allclose(applied[adr("theta", "dofadr")], -expect, atol=SPRING_ATOL)


@pytest.mark.parametrize("action_mode", ["position", "torque"])
def test_the_batched_step_is_elementwise(action_mode):
  # No `remainder` (XLA:CPU calls the scalar fmodf per element: it cost the position-mode step a
  # third of its speed) and no `dot_general` (batched 3x3 products, one slow kernel each) in the
  # batched env step; the physics and the gravity torque are scalar expressions (`sim.scalar`).
  e = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", action_mode=action_mode))
  state = jax.vmap(e.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
  text = jax.jit(jax.vmap(e.step)).lower(state, jnp.zeros((4, 3))).as_text()
  assert "stablehlo.sine" not in text and "stablehlo.cosine" not in text
  assert "stablehlo.remainder" not in text
  assert "stablehlo.dot_general" not in text


def test_brax_contract_shapes_and_finiteness(env):
  keys = jax.random.split(jax.random.PRNGKey(1), 8)
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  s = reset(keys)
  assert s.obs.shape == (8, env.observation_size) == (8, env_lib.OBS_SIZE)
  assert env.action_size == 3
  a = jax.random.uniform(jax.random.PRNGKey(2), (8, 3), minval=-1, maxval=1)
  s2 = step(s, a)
  assert s2.obs.shape == (8, 22) and s2.reward.shape == (8,) and s2.done.shape == (8,)
  assert set(s2.metrics) == set(s.metrics)
  for k in ("success", "final_error", "within_tolerance", "error_0", "blowup", "reward/error"):
    assert k in s2.metrics
  assert jnp.all(jnp.isfinite(s2.obs)) and jnp.all(jnp.isfinite(s2.reward))
  # The physics advanced by one control step of 10 ms.
  np.testing.assert_allclose(s2.pipeline_state.time, 0.01, atol=1e-6)


def test_observation_slices(env):
  """Every documented slice of the observation, computed here from the MuJoCo state by name."""
  # Starts and goals chosen so that the base yaw error wraps: 3.0 - (-3.0) = 6.0 rad is
  # 6.0 - 2 pi = -0.2832 rad the short way.
  q0 = jnp.array([[3.0, -0.4, 0.6], [-1.0, 1.2, -0.9], [0.2, 0.0, 0.3]])
  goal = jnp.array([[-3.0, 0.5, -0.2], [1.5, -1.0, 1.1], [0.2, 0.1, -0.3]])
  s = jax.vmap(env.reset_to)(q0, goal)
  step = jax.jit(jax.vmap(env.step))
  actions = jnp.array([[0.9, -0.5, 0.7], [-0.3, 0.8, -0.6], [0.5, 0.5, -0.5]])
  for _ in range(3):
    s = step(s, actions)
  m = env.mj_model
  adr = lambda kind, attr: [getattr(m.joint(f"{kind}{i}"), attr)[0] for i in "123"]
  qpos, qvel = np.asarray(s.pipeline_state.qpos), np.asarray(s.pipeline_state.qvel)
  q, theta = qpos[:, adr("q", "qposadr")], qpos[:, adr("theta", "qposadr")]
  qd, thetad = qvel[:, adr("q", "dofadr")], qvel[:, adr("theta", "dofadr")]
  g = np.asarray(goal)
  err = q - g
  err[:, 0] = (err[:, 0] + np.pi) % (2 * np.pi) - np.pi
  assert abs(err[0, 0]) < 0.5 and abs(q[0, 0] - g[0, 0]) > 5.0  # env 0's yaw error wrapped
  obs = np.asarray(s.obs)
  K = np.array([500.0, 537.0, 521.0])  # TASK_SPEC's stiffness, Nm/rad; torque limit 100 Nm
  half_width = np.array([np.pi, np.pi / 2, np.pi / 2])  # TASK_SPEC's reach box B
  np.testing.assert_allclose(obs[:, 0:3], err, atol=1e-5)
  np.testing.assert_allclose(obs[:, 3:6], np.sin(q), atol=1e-6)
  np.testing.assert_allclose(obs[:, 6:9], np.cos(q), atol=1e-6)
  np.testing.assert_allclose(obs[:, 9:12] * 10, qd, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(obs[:, 12:15] * 100.0, K * (theta - q), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(obs[:, 15:18] * 10, thetad, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(obs[:, 18:21], g / half_width, atol=1e-6)
  np.testing.assert_allclose(obs[:, 21], 3 / 20, atol=1e-6)  # 3 of the episode's 20 steps
  # The state moved, so that none of these compares zeros with zeros.
  for x in (qd, thetad, theta - q):
    assert np.abs(x).min(axis=1).max() > 1e-3 and np.abs(x).max() > 1e-2


def test_observe_time_false_holds_the_elapsed_fraction_at_zero():
  """`observe_time=False`: entry 21 is 0 at every step (a stationary observation), every other
  entry is the default env's; the default observes t / T."""
  timed = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", episode_length=20))
  still = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", episode_length=20, observe_time=False))
  q0, goal = jnp.array([0.3, -0.4, 0.6]), jnp.array([-1.0, 0.5, -0.2])
  a, b = timed.reset_to(q0, goal), still.reset_to(q0, goal)
  action = jnp.array([0.2, -0.3, 0.4])
  for k in range(1, 4):
    a, b = timed.step(a, action), still.step(b, action)
    np.testing.assert_allclose(a.obs[21], k / 20, atol=1e-6)
    assert b.obs[21] == 0.0 and b.obs.shape == (env_lib.OBS_SIZE,)
    np.testing.assert_array_equal(b.obs[:21], a.obs[:21])
  with pytest.raises(ValueError, match="observe_time: got 0, expected True or False"):
    env_lib.EnvConfig(observe_time=0)


def test_no_recompilation_on_second_call(env):
  traces = []

  def f(s, a):
    traces.append(1)
    return jax.vmap(env.step)(s, a)

  step = jax.jit(f)
  s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
  a = jnp.zeros((4, 3))
  s = step(s, a)
  s = step(s, a + 0.5)
  jax.block_until_ready(s)
  assert len(traces) == 1


def test_nan_and_out_of_range_actions(env):
  s = env.reset(jax.random.PRNGKey(0))
  s2 = jax.jit(env.step)(s, jnp.array([jnp.nan, 5.0, -jnp.inf]))
  assert jnp.all(jnp.isfinite(s2.obs)) and jnp.isfinite(s2.reward)
  assert float(s2.metrics["bad_action"]) == 2.0
  assert float(s2.metrics["clipped_action"]) == 1.0
  assert float(s2.done) == 0.0


def test_blowup_during_a_step_keeps_the_last_finite_state():
  # Rotors of 1e-4 kg m^2 on K = 500 Nm/rad springs ring at sqrt(500 / 1e-4) = 2236 rad/s, too
  # fast for 1 ms steps: under 1 Nm the fastest joint reaches 0.3 rad/s in a control step (a
  # normal step), under 100 Nm 31 rad/s (measured), beyond a max_speed of 20 rad/s.
  light = model.ArmConfig(rotor_inertia=((1e-4,) * 3,) * 3)
  e = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque", max_speed=20.0,
                                       arm=light))
  s = e.reset(jax.random.PRNGKey(0))
  step = jax.jit(e.step)
  s1 = step(s, jnp.full(3, 0.01))  # 1 Nm: a normal step
  assert float(s1.done) == 0.0 and float(s1.metrics["blowup"]) == 0.0
  s2 = step(s1, jnp.ones(3))
  assert float(s2.done) == 1.0 and float(s2.metrics["blowup"]) == 1.0
  assert float(s2.reward) == e.config.blowup_penalty
  # The step's state is the one before it (time included), and so is its observation.
  for new, old in zip(jax.tree.leaves(s2.pipeline_state), jax.tree.leaves(s1.pipeline_state)):
    np.testing.assert_array_equal(new, old)
  np.testing.assert_array_equal(s2.obs[:21], s1.obs[:21])
  assert 0.1 < float(jnp.max(jnp.abs(s2.pipeline_state.qvel))) < 20.0


def test_blowup_ends_episode_without_nan():
  e = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque", max_speed=50.0))
  s = e.reset(jax.random.PRNGKey(0))
  # A state far beyond the speed guard, as an untrained policy can cause in a weak model.
  data = s.pipeline_state.replace(qvel=s.pipeline_state.qvel.at[0].set(1e3))
  s2 = jax.jit(e.step)(s.replace(pipeline_state=data), jnp.ones(3))
  assert float(s2.done) == 1.0 and float(s2.metrics["blowup"]) == 1.0
  assert float(s2.reward) == e.config.blowup_penalty
  # The last finite state is kept, as documented: here the state the step started from.
  for new, old in zip(jax.tree.leaves(s2.pipeline_state), jax.tree.leaves(data)):
    np.testing.assert_array_equal(new, old)
  # NaN in the physics (MJX's failure mode) is caught the same way.
  data = s.pipeline_state.replace(qpos=s.pipeline_state.qpos.at[1].set(jnp.nan))
  s3 = jax.jit(e.step)(s.replace(pipeline_state=data), jnp.ones(3))
  assert float(s3.done) == 1.0
  assert jnp.all(jnp.isfinite(s3.obs)) and jnp.isfinite(s3.reward)


@pytest.mark.parametrize("kw, match", [
    (dict(task="juggle"), "task"),
    (dict(action_mode="velocity"), "action_mode"),
    (dict(reward="sparse"), "reward"),
    (dict(backend="bullet"), "backend"),
    (dict(substeps=0), "substeps"),
    (dict(episode_length=0), "episode_length"),
    (dict(arm=model.ArmConfig), "arm"),
])
def test_env_config_errors(kw, match):
  with pytest.raises(ValueError, match=match):
    env_lib.EnvConfig(**kw)


@pytest.mark.parametrize("kw, match", [
    (dict(stiffness=(500.0, 0.0, 521.0)), "stiffness"),
    (dict(timestep=0.0), "timestep"),
    (dict(timestep=-1e-3), "timestep"),
    (dict(torque_limit=0.0), "torque_limit"),
    (dict(spring_kind=("linear", "linear", "bouncy")), "spring kind"),
])
def test_arm_config_errors(kw, match):
  with pytest.raises(ValueError, match=match) as err:
    model.ArmConfig(**kw)
  assert "got" in str(err.value)


def test_tasks_follow_task_spec():
  seed = env_lib.SeaEnv(env_lib.EnvConfig(task="seed"))
  s = seed.reset(jax.random.PRNGKey(3))
  js = seed.joint_state(s.pipeline_state)
  np.testing.assert_allclose(js["q"], [0, -math.pi / 2, -math.pi / 4], atol=1e-6)
  np.testing.assert_allclose(js["theta"], js["q"])
  assert seed.episode_length == 700 and seed.dt == pytest.approx(0.01)
  reach = env_lib.SeaEnv(env_lib.EnvConfig(task="reach"))
  assert reach.episode_length == 500
  s = jax.vmap(reach.reset)(jax.random.split(jax.random.PRNGKey(0), 2000))
  for x in (s.info["start"], s.info["goal"]):
    assert jnp.all(jnp.abs(x) <= env_lib.REACH_HALF_WIDTH)
    np.testing.assert_allclose(jnp.max(jnp.abs(x), axis=0), env_lib.REACH_HALF_WIDTH, rtol=0.01)


def test_success_test_wraps_yaw():
  goal = jnp.zeros(3)
  assert env_lib.success(jnp.array([2 * math.pi - 0.01, 0.0, 0.0]), jnp.zeros(3), goal)
  assert not env_lib.success(jnp.array([0.06, 0.0, 0.0]), jnp.zeros(3), goal)
  assert not env_lib.success(jnp.zeros(3), jnp.array([0.0, 0.3, 0.0]), goal)


def test_success_metric_counts_only_the_last_step():
  e = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", episode_length=3))
  s = e.reset_to(jnp.zeros(3), jnp.zeros(3))  # already at the goal, at rest (upright balance)
  step = jax.jit(e.step)
  outs = []
  for _ in range(3):
    s = step(s, jnp.zeros(3))
    outs.append((float(s.metrics["within_tolerance"]), float(s.metrics["success"])))
  assert outs == [(1.0, 0.0), (1.0, 0.0), (1.0, 1.0)]


def test_randomized_parameters_reach_the_physics(env):
  """Two randomized systems under Brax's DR wrapper step as two native models with those values."""
  fn = randomization.make_randomization_fn()
  wrapped = wrappers.wrap_for_training(env, episode_length=20, randomization_fn=lambda sys: fn(
      sys, jax.random.split(jax.random.PRNGKey(5), 2)))
  s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
  a = jnp.array([[0.3, -0.2, 0.1], [0.3, -0.2, 0.1]])
  s2 = jax.jit(wrapped.step)(s, a)
  sys_v = fn(env.sys, jax.random.split(jax.random.PRNGKey(5), 2))[0]
  assert float(jnp.abs(sys_v.stiffness[0] - sys_v.stiffness[1]).max()) > 1.0
  idx = env.index
  for i in range(2):
    arm = dataclasses.replace(
        env.config.arm, stiffness=tuple(map(float, sys_v.stiffness[i])),
        rotor_inertia=tuple(tuple(map(float, r)) for r in sys_v.rotor_inertia[i]),
        link_mass=tuple(map(float, sys_v.link_mass[i])))
    m = model.make_model(arm)
    m.body_inertia[idx.link_body] = np.asarray(sys_v.link_inertia[i])
    m.dof_damping[idx.theta_dof] = np.asarray(sys_v.rotor_damping[i])
    m.dof_damping[idx.q_dof] = np.asarray(sys_v.link_damping[i])
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.pipeline_state.qpos[i])
    # Replay the internal controller with the nominal model, like the env does.
    ref = env_lib.classical.motor_reference(env.geometry, env.spring_law,
                                          env_lib.POSITION_RANGE * a[i])
    for _ in range(env.config.substeps):
      u = env_lib.classical.motor_pd(env.gains, ref, d.qpos[idx.theta_qpos], d.qvel[idx.theta_dof])
      d.ctrl[:] = np.clip(np.asarray(u), -100, 100)
      mujoco.mj_step(m, d)
    np.testing.assert_allclose(s2.pipeline_state.qpos[i], d.qpos, atol=1e-4)


def test_fresh_auto_reset_draws_new_episodes(env):
  wrapped = wrappers.wrap_for_training(env, episode_length=3)
  s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
  step = jax.jit(wrapped.step)
  goals = [s.info["goal"]]
  for _ in range(3):
    s = step(s, jnp.zeros((4, 3)))
  assert jnp.all(s.done == 1) and jnp.all(s.info["truncation"] == 1)
  s = step(s, jnp.zeros((4, 3)))
  goals.append(s.info["goal"])
  # New goals after the reset (Brax's AutoResetWrapper would replay the first ones), time restarted.
  assert float(jnp.min(jnp.abs(goals[1] - goals[0]))) > 1e-3
  np.testing.assert_allclose(s.pipeline_state.time, 0.01, atol=1e-6)
  np.testing.assert_allclose(s.obs[:, 18:21] * env_lib.REACH_HALF_WIDTH, s.info["goal"], atol=1e-5)


def test_double_precision_env_keeps_its_state_types():
  # Under x64 every float of the state is float64 and a step returns the types it was given
  # (a lax.scan over steps, as the trainers run, needs that).
  with jax.enable_x64(True):
    env = env_lib.SeaEnv(env_lib.EnvConfig(action_mode="torque"))
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    after = jax.jit(env.step)(state, jnp.full(3, 0.3))
    dtypes = lambda s: jax.tree.map(lambda x: x.dtype, s)
    assert dtypes(after) == dtypes(state)
    assert {str(x.dtype) for x in jax.tree.leaves(state) if jnp.issubdtype(x.dtype, jnp.floating)
            } == {"float64"}


def _physics_calls(e: env_lib.SeaEnv) -> list:
  """The inner jaxprs of the nested `jit(step)` calls in the jaxpr of `e.step` (scans walked)."""
  state = jax.eval_shape(e.reset, jax.random.PRNGKey(0))
  found = []

  def walk(jaxpr):
    for eqn in jaxpr.eqns:
      if eqn.primitive.name in ("jit", "pjit") and eqn.params.get("name") == "step":
        found.append(eqn.params["jaxpr"])
      for value in eqn.params.values():
        inner = getattr(value, "jaxpr", value)
        if hasattr(inner, "eqns"):
          walk(inner)

  walk(jax.make_jaxpr(e.step)(state, jnp.zeros(3)).jaxpr)
  return found


def test_every_env_of_an_arm_reuses_one_traced_physics_step():
  # The physics step is a nested jit (`env._jitted_step`): traced once per model structure and
  # shapes, its jaxpr is the same object in the step of every env of the arm, in either mode.
  a = _physics_calls(env_lib.SeaEnv(env_lib.EnvConfig(task="reach")))
  b = _physics_calls(env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque")))
  assert len(a) == len(b) == 1
  assert a[0] is b[0]


def test_an_env_traces_its_own_step_and_reset_once_for_every_program():
  # `step` and `reset` are nested jits of the env (`env._per_env_jit`): a second program over
  # the same env (another batch size, another policy) reuses their traced jaxprs, so the env's
  # own Python (observation, reward, metrics) runs once per input structure, not per program.
  e = env_lib.SeaEnv(env_lib.EnvConfig(task="reach"))
  calls = []
  observe = e._observe
  e._observe = lambda *a: calls.append(1) or observe(*a)
  for n in (4, 8):
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    jax.jit(jax.vmap(e.reset)).trace(keys)
    jax.jit(lambda k: jax.vmap(e.step)(jax.vmap(e.reset)(k), jnp.zeros((n, 3)))).trace(keys)
  assert len(calls) == 2, calls  # once in reset, once in step
  # The domain-randomization wrapper sets `env.sys` while it traces: the step reads it as an
  # argument, so a randomized env's step differs from the nominal one, and `env.sys` is intact.
  sys = e.sys
  heavy = sys.replace(link_mass=sys.link_mass * 3.0)
  s = e.reset(jax.random.PRNGKey(1))
  a = jnp.full(3, 0.5)
  nominal = e.step(s, a)
  e.sys = heavy
  randomized = e.step(s, a)
  e.sys = sys
  assert not np.allclose(nominal.pipeline_state.qvel, randomized.pipeline_state.qvel)
  np.testing.assert_array_equal(e.step(s, a).pipeline_state.qvel, nominal.pipeline_state.qvel)
