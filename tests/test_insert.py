"""The `insert` task: its model, contact force metric, success test, observation and env contract."""

import hashlib

import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sea_jax.control import classical
from sea_jax.envs import env as env_lib, evaluation, insert, make
from sea_jax.sim import contact, dynamics, fused, model

WEIGHT_RTOL = 0.01  # TASK_SPEC/issue 12: a resting sphere's contact forces balance its weight
MJX_FORCE_ATOL = 0.02  # N: float32 MJX against float64 native MuJoCo, the same resting state

# sha256 of `mj_saveModel` of the arm models as the package built them before the insert task
# existed (commit 4f804d4, mujoco 3.17.0): the seed/reach model, and a non-default ArmConfig.
ARM_MODEL_SHA256 = {
    "default": "e18b2e4142aa72e2aa24bfc9c5c753135bd4a72988b1b5f1508d2aef551be78b",
    "nonlinear": "a84cf5822686172a545062614e29ab94e7857447ca9f60a1ee72877bb3eaf205",
}
NONLINEAR_ARM = model.ArmConfig(stiffness=(300.0, 300.0, 300.0),
                                spring_kind=("linear", "hardening", "deadzone"),
                                spring_param=(0, 2000.0, 0.01))


def _sha256(m: mujoco.MjModel) -> str:
  buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
  mujoco.mj_saveModel(m, None, buf)
  return hashlib.sha256(buf.tobytes()).hexdigest()


@pytest.fixture(scope="module")
def env():
  return insert.InsertEnv(env_lib.EnvConfig(task="insert"))


# ------------------------------------------------------------------------------------ model
@pytest.mark.parametrize("name, arm", [("default", None), ("nonlinear", NONLINEAR_ARM)])
def test_seed_and_reach_models_are_bitwise_unchanged(name, arm):
  if mujoco.__version__ != "3.17.0":
    pytest.skip("the reference hashes are of mujoco 3.17.0's model format")
  assert _sha256(model.make_model(arm)) == ARM_MODEL_SHA256[name]
  assert _sha256(env_lib.SeaEnv(env_lib.EnvConfig(task="seed", arm=arm or model.ArmConfig())
                                ).mj_model) == ARM_MODEL_SHA256[name]


def test_insert_model_keeps_the_arm_and_adds_the_sphere():
  arm, ins = model.make_model(), model.make_model(fixture=model.InsertFixture())
  for name in model.ROTOR_BODIES + model.LINK_BODIES:
    for field in ("mass", "inertia", "pos", "ipos"):
      np.testing.assert_array_equal(getattr(ins.body(name), field), getattr(arm.body(name), field))
  ball = ins.body(model.BALL_BODY)
  assert ins.body(ball.parentid[0]).name == model.LINK_BODIES[-1]
  np.testing.assert_allclose(ball.pos, [0.0, 0.0, 1.0])  # on the upper link's axis, 1 m out
  assert ball.mass[0] == pytest.approx(0.1)
  np.testing.assert_allclose(ball.inertia, 0.4 * 0.1 * 0.02**2)  # a solid ball, 2/5 m r^2
  assert ins.geom(model.BALL_GEOM).size[0] == pytest.approx(0.02)


def test_fixture_geometry_by_ray_casting():
  fx = model.InsertFixture()
  m = model.make_model(fixture=fx)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)  # the arm straight up, far from the block
  hx, hy = fx.hole_xy
  geomid = np.zeros(1, np.int32)

  def drop(x, y):  # height of the first surface under (x, y), and its geom's name
    dist = mujoco.mj_ray(m, d, np.array([x, y, 2.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1,
                         geomid)
    return 2.0 - dist, m.geom(geomid[0]).name

  # Inside the square hole (half-width 2.6 cm) the ray reaches the floor plate 6 cm down.
  for dx, dy in ((0, 0), (0.0255, 0), (0, -0.0255), (0.025, 0.025)):
    z, name = drop(hx + dx, hy + dy)
    assert name == "hole_floor" and z == pytest.approx(0.5 - 0.06, abs=1e-9), (dx, dy)
  # Just outside it, the top face at z = 0.5 m.
  for dx, dy in ((0.0265, 0), (-0.0265, 0), (0, 0.0265), (0, -0.0265)):
    z, name = drop(hx + dx, hy + dy)
    assert name.startswith("wall_") and z == pytest.approx(0.5, abs=1e-9), (dx, dy)
  assert fx.clearance == pytest.approx(0.006)
  # Horizontal rays at mid-depth from the axis hit the walls at the hole's half-width.
  for direction in ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]):
    dist = mujoco.mj_ray(m, d, np.array([hx, hy, 0.47]), np.array(direction, float), None, 1, -1,
                         geomid)
    assert dist == pytest.approx(0.026, abs=1e-9)


@pytest.mark.parametrize("contacts", model.CONTACT_MODES)
def test_only_the_sphere_and_the_block_collide(contacts):
  m = model.make_model(fixture=model.InsertFixture(contacts=contacts))
  ball = m.geom(model.BALL_GEOM).id
  block = {m.geom(n).id for n in model.FIXTURE_GEOMS}
  assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
  colliding = set()
  if contacts == "pairs":
    colliding = {(int(a), int(b)) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)
  for g1 in range(m.ngeom):  # MuJoCo's contype/conaffinity filter
    for g2 in range(g1 + 1, m.ngeom):
      if (m.geom_contype[g1] & m.geom_conaffinity[g2]
          or m.geom_contype[g2] & m.geom_conaffinity[g1]):
        colliding.add((g1, g2) if g1 == ball else (g2, g1))
  assert colliding == {(ball, b) for b in block}


def test_fused_backend_refuses_the_contacts_naming_them():
  m = model.make_model(fixture=model.InsertFixture())
  with pytest.raises(NotImplementedError, match=r"contact \(geoms 'ball' and 'hole_floor'"):
    fused.put_model(m)
  with pytest.raises(ValueError, match="backend: got 'fused' for task 'insert'"):
    env_lib.EnvConfig(task="insert", backend="fused")
  assert env_lib.EnvConfig(task="insert").physics_backend == "mjx"
  assert env_lib.EnvConfig(task="reach").physics_backend == "fused"


def test_fixture_config_is_validated():
  with pytest.raises(ValueError, match="hole_half_width"):
    model.InsertFixture(hole_half_width=0.019)
  with pytest.raises(ValueError, match="contacts"):
    model.InsertFixture(contacts="all")
  with pytest.raises(ValueError, match="offset_range"):
    env_lib.InsertConfig(offset_range=0.2)
  with pytest.raises(ValueError, match="reward: got 'paper'"):
    insert.InsertEnv(env_lib.EnvConfig(task="insert", reward="paper"))


# ------------------------------------------------------------------------------------ contact force
def _resting_sphere_model(fx: model.InsertFixture) -> mujoco.MjModel:
  """A free 0.1 kg sphere dropped into the fixture's hole (the boxes of InsertFixture.boxes)."""
  spec = mujoco.MjSpec()
  spec.option.timestep = 0.001
  hx, hy = fx.hole_xy
  for name, (centre, half) in fx.boxes().items():
    spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX,
                            pos=(centre + [hx, hy, 0.0]).tolist(), size=half.tolist())
  ball = spec.worldbody.add_body(name="ball", pos=[hx + 0.003, hy - 0.002, 0.47])
  ball.add_freejoint()
  ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[fx.sphere_radius, 0, 0],
                mass=fx.sphere_mass)
  return spec.compile()


@pytest.mark.parametrize("lateral", [0.0, 3.0])
def test_contact_force_of_a_resting_sphere_balances_its_weight(lateral):
  """At rest on the hole's floor (lateral = 0), or pushed into a corner of the hole by a sideways
  gravity component (m/s^2 along x and y): the floor carries the weight, each wall its share."""
  fx = model.InsertFixture()
  m = _resting_sphere_model(fx)
  m.opt.gravity[:] = [lateral, lateral, -9.81]
  d = mujoco.MjData(m)
  for _ in range(1500):  # falls 1 cm onto the hole's floor (and into the corner) and rests
    mujoco.mj_step(m, d)
  mujoco.mj_forward(m, d)
  assert np.abs(d.qvel).max() < 1e-3 and d.ncon == (1 if lateral == 0 else 3)
  # Largest first: the floor's normal force carries the weight, the two walls the sideways pull.
  expected = fx.sphere_mass * np.array([9.81, lateral, lateral])[:d.ncon]
  native = np.sort(contact.native_normal_forces(m, d))[::-1]
  np.testing.assert_allclose(native, expected, rtol=WEIGHT_RTOL, atol=WEIGHT_RTOL * expected[0])

  mx = mjx.put_model(m)
  dx = jax.jit(mjx.forward)(mx, mjx.put_data(m, d))
  ours = np.sort(np.asarray(contact.normal_forces(mx, dx)))[::-1]
  # MJX has one candidate contact per box; the ones not touching carry zero force.
  np.testing.assert_allclose(ours[:d.ncon], expected, rtol=WEIGHT_RTOL,
                             atol=WEIGHT_RTOL * expected[0])
  np.testing.assert_allclose(ours[d.ncon:], 0.0, atol=1e-6)
  np.testing.assert_allclose(ours[:d.ncon], native, atol=MJX_FORCE_ATOL)
  assert float(contact.max_normal_force(mx, dx)) == pytest.approx(native[0], abs=MJX_FORCE_ATOL)


def test_contact_force_under_the_elliptic_cone_while_sliding():
  """Under the elliptic cone a contact's first row is its normal force; the others are friction,
  which a sliding sphere makes large (mu = 1), so summing them would show."""
  fx = model.InsertFixture()
  m = _resting_sphere_model(fx)
  m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
  d = mujoco.MjData(m)
  for _ in range(1500):
    mujoco.mj_step(m, d)
  d.qvel[0] = 0.3  # sliding along x on the hole's floor
  mujoco.mj_forward(m, d)
  native = contact.native_normal_forces(m, d)
  friction = np.zeros(6)
  mujoco.mj_contactForce(m, d, int(np.argmax(native)), friction)
  assert np.abs(friction[1:3]).max() > 0.3 * native.max()  # it slides: friction is large
  mx = mjx.put_model(m)
  dx = jax.jit(mjx.forward)(mx, mjx.put_data(m, d))
  ours = np.asarray(contact.normal_forces(mx, dx))
  np.testing.assert_allclose(np.sort(ours)[-len(native):], np.sort(native), atol=MJX_FORCE_ATOL)


# ------------------------------------------------------------------------------------ the task
def test_start_is_ten_centimetres_above_the_hole_elbow_up(env):
  m = env.mj_model
  d = mujoco.MjData(m)
  d.qpos[env.index.q_qpos] = env.start_q
  d.qpos[env.index.theta_qpos] = env.start_q
  mujoco.mj_kinematics(m, d)
  np.testing.assert_allclose(d.xpos[env.ball_body], [1.3, 0.0, 0.6], atol=1e-5)
  assert d.xpos[m.body("link3").id][2] > d.xpos[env.ball_body][2]  # the elbow is up
  assert 0.0 < env.start_q[0] < 0.1  # the base yaw: small, not 0 (the upper link is 5 cm aside)
  state = env.reset(jax.random.PRNGKey(0))
  np.testing.assert_array_equal(state.pipeline_state.qpos[env.index.theta_qpos],
                                state.pipeline_state.qpos[env.index.q_qpos])
  assert not np.any(state.pipeline_state.qvel)


def test_tip_forward_kinematics_matches_mujoco(env):
  m = env.mj_model
  d = mujoco.MjData(m)
  rng = np.random.default_rng(0)
  for _ in range(5):
    q = rng.uniform(-1.5, 1.5, 3)
    d.qpos[env.index.q_qpos] = q
    d.qpos[env.index.theta_qpos] = -q  # motor angles do not move the links
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(env.tip_position(jnp.asarray(q)), d.xpos[env.ball_body],
                               atol=1e-5)


def test_offsets_are_uniform_in_range_and_fixed_by_the_key(env):
  keys = evaluation.evaluation_keys(256)
  offsets = np.asarray(jax.vmap(env.sample_offset)(keys))
  r = env.config.insert.offset_range
  assert np.all(np.abs(offsets) <= r) and np.abs(offsets).max() > 0.9 * r
  assert abs(offsets.mean()) < 0.1 * r
  np.testing.assert_array_equal(env.sample_offset(keys[3]), offsets[3])


def _state_at(env, tip, offset=(0.0, 0.0), qvel=0.0, peak=0.0):
  """A hand-made state: the sphere at `tip`, the hole displaced by `offset`, link speed `qvel`,
  the episode's peak contact force `peak`."""
  q = env.inverse_kinematics(np.asarray(tip), env.goal_q)
  state = env.reset_to(jnp.asarray(q), jnp.asarray(env.goal_q), offset=jnp.asarray(offset))
  data = state.pipeline_state
  data = data.replace(qvel=data.qvel.at[env.index.q_dof].set(qvel),
                      userdata=data.userdata.at[0].set(peak))
  return state.replace(pipeline_state=data)


def test_success_test_on_hand_made_states(env):
  hx, hy = env.config.insert.fixture.hole_xy
  off = (0.015, -0.01)
  axis = np.array([hx + off[0], hy + off[1]])
  cases = {
      # inside, 4 cm below the top face, at rest, gentle
      "inside": (_state_at(env, [*axis, 0.46], off), True),
      "inside, 3.1 cm deep": (_state_at(env, [*axis, 0.469], off), True),
      # jammed on the rim: resting on the hole's edge, its centre 1.5 cm inside the edge and
      # sqrt(2^2 - 1.5^2) = 1.32 cm above the top face (inside the hole's square, not deep)
      "on the rim": (_state_at(env, [axis[0] + 0.011, axis[1], 0.5132], off), False),
      "not deep enough": (_state_at(env, [*axis, 0.475], off), False),
      "on the top face": (_state_at(env, [axis[0] + 0.05, axis[1], 0.52], off), False),
      "too much force": (_state_at(env, [*axis, 0.46], off, peak=120.0), False),
      "just below the force limit": (_state_at(env, [*axis, 0.46], off, peak=99.0), True),
      "moving": (_state_at(env, [*axis, 0.46], off, qvel=0.3), False),
      # deep enough, but 3.5 cm from the displaced hole's axis: not in the hole
      "in the nominal hole, not the displaced one": (
          _state_at(env, [hx, hy, 0.46], (0.035, 0.0)), False),
  }
  for name, (state, expected) in cases.items():
    outcome = env.final_outcome(state)
    assert bool(outcome.success) == expected, name
  shortfall = env.final_outcome(cases["not deep enough"][0]).final_error
  assert float(shortfall) == pytest.approx(0.005, abs=1e-5)
  assert float(env.final_outcome(cases["too much force"][0]).peak_contact_force) == 120.0


def test_offset_is_not_in_the_observation(env):
  keys = jax.random.split(jax.random.PRNGKey(1), 8)
  states = jax.vmap(env.reset)(keys)
  assert np.ptp(np.asarray(states.info["offset"]), axis=0).min() > 0.01  # offsets differ...
  np.testing.assert_array_equal(np.ptp(np.asarray(states.obs), axis=0), 0.0)  # ...obs do not
  # Moving the block alone (the physics state otherwise fixed) never changes the observation.
  s = states.pipeline_state
  moved = jax.tree.map(lambda a: a[0], s)
  moved = moved.replace(mocap_pos=moved.mocap_pos + jnp.array([0.03, -0.03, 0.0]))
  base = jax.tree.map(lambda a: a[0], s)
  np.testing.assert_array_equal(env._observe(moved, env.goal_q), env._observe(base, env.goal_q))
  assert env.observation_size == 25 == states.obs.shape[-1]
  # The tip entries: the sphere 10 cm above the nominal mouth is (0, 0, 1) in units of 10 cm.
  np.testing.assert_allclose(states.obs[0, 22:25], [0.0, 0.0, 1.0], atol=1e-4)


def test_make_env_picks_the_class_of_each_task():
  assert type(make.make_env(env_lib.EnvConfig(task="reach"))) is env_lib.SeaEnv
  assert type(make.make_env(env_lib.EnvConfig(task="insert"))) is insert.InsertEnv
  with pytest.raises(ValueError, match="make_env"):
    env_lib.SeaEnv(env_lib.EnvConfig(task="insert"))
  with pytest.raises(ValueError, match="runs"):
    insert.InsertEnv(env_lib.EnvConfig(task="reach"))


def test_shipped_demonstration(env):
  demo = insert.load_demonstration()
  assert demo.q.shape == (env.episode_length + 1, 3)
  np.testing.assert_allclose(demo.t[1] - demo.t[0], env.dt)
  np.testing.assert_allclose(demo.q[0], env.start_q, atol=1e-6)
  # It ends with the sphere in the nominal hole, deep enough.
  tip = np.asarray(env.tip_position(jnp.asarray(demo.q[-1])))
  np.testing.assert_allclose(tip[:2], env.config.insert.fixture.hole_xy, atol=0.006)
  assert tip[2] < 0.5 - 0.03


def test_the_demonstration_learner_wraps_insert_in_its_own_demonstrations_dmp(env):
  from sea_jax.agents import demo_dpg
  from sea_jax.envs import demonstration

  config = demo_dpg.DemoDPGConfig()
  wrapped = demo_dpg.policy_env(config, env)
  # The DMP is insert's demonstration's (the descent from the start), not reach's.
  demo = insert.load_demonstration()
  np.testing.assert_allclose(wrapped.params.q0, demo.q[0], atol=1e-6)
  np.testing.assert_allclose(wrapped.params.g, demo.q[-1], atol=1e-6)
  assert demonstration.default_path("insert") == pathlib.Path(insert.demo_path())
  assert demonstration.default_path("reach") == demonstration.DEMO_PATH
  # SeaEnv's 22 entries, the wrapper's 19 at 22:41 (the DMP's action at NOMINAL), then the
  # task's own (the tip position) at 41:.
  key = jax.random.PRNGKey(0)
  own, state = jax.jit(env.reset)(key), jax.jit(wrapped.reset)(key)
  assert wrapped.observation_size == 44 == state.obs.shape[-1]
  np.testing.assert_array_equal(state.obs[:22], own.obs[:22])
  np.testing.assert_array_equal(state.obs[41:], own.obs[22:])
  q_ref = np.asarray(state.obs[29:32])
  np.testing.assert_allclose(q_ref, env.start_q, atol=1e-5)  # the DMP starts at the start
  np.testing.assert_allclose(
      demonstration.nominal_action(wrapped.params, state.obs, env.dt),
      state.obs[demonstration.NOMINAL], atol=1e-6)


def test_step_records_contact_forces_and_is_stable(env):
  """One jitted step from the sphere pressed into the hole's floor: finite, the peak recorded
  from MuJoCo's contact forces, no recompilation on a second call."""
  # 3 mm into the floor plate; on the device, as a step's output is (an eager array is not
  # committed to a device, and a jit called with one compiles a program of its own).
  state = jax.device_put(_state_at(env, [1.3, 0.0, 0.457]), jax.devices()[0])
  step = jax.jit(env.step)
  action = env.goal_q / jnp.asarray(env_lib.POSITION_RANGE)
  s1 = step(state, action)
  assert step._cache_size() == 1
  s2 = step(s1, action)
  step(s2, action)
  assert step._cache_size() == 1  # a step's output feeds the next without a new program
  for s in (s1, s2):
    assert np.all(np.isfinite(s.obs)) and s.obs.shape == (25,)
    assert np.isfinite(float(s.reward))
  ud1, ud2 = np.asarray(s1.pipeline_state.userdata), np.asarray(s2.pipeline_state.userdata)
  assert ud1[0] > 1.0  # pressed: a contact force of some N (the sphere weighs 1 N)
  assert ud1[0] >= ud1[1] > 0 and ud2[0] == max(ud1[0], ud2[1])
  assert float(s1.metrics["contact_force"]) == ud1[1]
  # The records are the largest per-physics-step force, as MuJoCo computes it at that step, over
  # the episode ([0]) and over the control step ([1]): replayed in native MuJoCo.
  m = env.mj_model
  d = mujoco.MjData(m)
  mjx.get_data_into(d, m, state.pipeline_state)
  ref = classical.motor_reference(env.geometry, env.spring_law, jnp.asarray(env.goal_q))
  peaks = []
  for _ in range(2):
    peak = 0.0
    for _ in range(env.config.substeps):  # the internal PD, as the env runs it
      theta = d.qpos[env.index.theta_qpos]
      thetad = d.qvel[env.index.theta_dof]
      u = np.clip(np.asarray(classical.motor_pd(env.gains, ref, jnp.asarray(theta),
                                                jnp.asarray(thetad))), -100, 100)
      d.ctrl[env.index.actuator] = u
      mujoco.mj_step(m, d)
      peak = max(peak, contact.native_normal_forces(m, d).max(initial=0.0))
    peaks.append(peak)
  assert peaks[0] > 1.2 * peaks[1]  # the first step's impact is the larger
  assert ud1[1] == pytest.approx(peaks[0], rel=0.05)
  assert ud2[1] == pytest.approx(peaks[1], rel=0.05)
  assert ud2[0] == pytest.approx(max(peaks), rel=0.05)


def test_render_shows_the_block_and_the_contacts(env):
  from sea_jax.sim import render
  problem = render.backend_problem()
  if problem:
    pytest.skip(problem)
  m = env.mj_model
  q = env.inverse_kinematics(np.array([1.3, 0.0, 0.516]), env.start_q)  # 4 mm into the rim
  qpos = np.zeros(m.nq)
  qpos[env.index.q_qpos] = q
  qpos[env.index.theta_qpos] = q
  rim = np.array([[1.32, 0.015, 0.0]])  # the hole displaced so that the sphere sits on its rim
  away = np.array([[1.8, 0.6, 0.0]])
  with render.FrameRenderer(m, 96, 72, render.INSERT_CAMERA) as r:
    frames = {"rim": r.frame(qpos, None, rim), "away": r.frame(qpos, None, away)}
    r.option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTPOINT] = False
    r.option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTFORCE] = False
    plain = {"rim": r.frame(qpos, None, rim), "away": r.frame(qpos, None, away)}
  assert np.abs(frames["rim"].astype(int) - frames["away"]).sum() > 0  # the block moved
  # Contact points and force arrows are drawn where the sphere touches, and only there.
  assert np.any(frames["rim"] != plain["rim"])
  np.testing.assert_array_equal(frames["away"], plain["away"])


# ------------------------------------------------------------------ privileged path, learners
def test_privileged_path_is_the_oracle_descent_onto_the_displaced_hole(env):
  """`privileged_path` (what GPS's local controllers track on `insert`) puts the sphere on the
  scripted descent shifted by the episode's hidden offset, as the oracle baseline does; the
  contact-free tasks have none (their quintic to the goal is the reference)."""
  from sea_jax.agents import guided

  offset = jnp.asarray([0.021, -0.013])
  state = env.reset_to(jnp.asarray(env.start_q), jnp.asarray(env.goal_q), offset=offset)
  path = np.asarray(jax.jit(env.privileged_path)(state))
  assert path.shape == (env.episode_length + 1, 3)
  plan = insert.descent_plan(env)
  tips = np.asarray(jax.vmap(env.tip_position)(jnp.asarray(path)))
  np.testing.assert_allclose(tips[:, :2], plan.tip[:, :2] + np.asarray(offset), atol=1e-5)
  np.testing.assert_allclose(tips[:, 2], plan.tip[:, 2], atol=1e-5)
  np.testing.assert_allclose(path[0], env.start_q, atol=0.05)  # the start, shifted a few cm
  # The oracle policy's reference at a step is the path's point of the step ahead.
  oracle = insert.make_descent_policy(env, plan, oracle=True)
  np.testing.assert_allclose(np.asarray(oracle(state)) * np.asarray(env_lib.POSITION_RANGE),
                             path[1], atol=1e-6)
  assert env_lib.SeaEnv(env_lib.EnvConfig(task="reach")).privileged_path(state) is None
  # Guided exploration's conditions on `insert` follow it (position mode: the first controller's
  # actions are the path's link angles at the end of each hold).
  conds = guided.new_conditions(env, jax.random.PRNGKey(4)[None], 60, 5, guided.GuidedConfig(),
                                jnp.zeros(1, jnp.int32))
  reset = env.reset(jax.random.PRNGKey(4))
  own = np.asarray(env.privileged_path(reset))
  np.testing.assert_allclose(np.asarray(conds.reference.x[0, :, :3]), own[::5], atol=1e-6)
  np.testing.assert_allclose(np.asarray(conds.controller.u_bar[0]) * env_lib.POSITION_RANGE,
                             own[5::5], atol=1e-6)


def test_an_agent_initializes_on_the_mjx_backend(env):
  """An agent's init (under `shard_map`) on `insert`'s MJX envs: each env its own hole offset,
  the block's mocap body moved by it."""
  from sea_jax.agents import ddpg

  config = ddpg.DDPGConfig(**{**ddpg.SEA_SETTINGS, "num_envs": 4, "batch_size": 8,
                              "replay_size": 64, "steps_per_chunk": 1, "num_timesteps": 100})
  state = jax.jit(ddpg.make_trainer(config, env).init)(jax.random.PRNGKey(0))
  offsets = np.asarray(state.env_state.info["offset"])
  assert offsets.shape == (4, 2) and len(np.unique(offsets[:, 0])) == 4
  np.testing.assert_allclose(np.asarray(state.env_state.pipeline_state.mocap_pos[:, env.block_mocap, :2]),
                             env._block_pos[:2] + offsets, atol=1e-6)
