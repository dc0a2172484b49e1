"""Differential tests of the fused physics backend against MuJoCo C (`mj_step`) and MJX.

Models: the SEA arm and three small test models in `tests/models/` (a double pendulum, a 4-joint
arm with armature and tendon springs, and a model with every supported feature). Each run is 1 s of
simulated time (1000 steps of 1 ms) under non-zero, clamped torques and applied forces, compared
with the named tolerances below. Measured when they were set: float64 within 4e-14 rad of mj_step;
float32 within 1e-4 rad on the (chaotic) double pendulum and 6e-6 rad on the others, as close as
MJX in float32 gets (8e-5 and 1e-5). A broken step misses them by orders of magnitude: a dropped
damping or armature term moves the 4-joint arm by 11 and 1.7 rad in 1 s
(`test_tolerances_detect_missing_damping_and_armature`); a wrong mass matrix or a missing Coriolis
term is also caught directly, against `mj_fullM` and `qfrc_bias`
(`test_mass_matrix_bias_and_qacc_match_mj_forward`).
"""

import functools
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sea_jax.sim import fused
from sea_jax.sim import scalar
from sea_jax.sim import model as sea_model

MODEL_DIR = pathlib.Path(__file__).parent / "models"

STEPS = 1000  # 1 s at 1 ms
QPOS_TOL = {"float64": 1e-10, "float32": 1e-3}
"""Max abs qpos error after 1 s against mj_step, rad (or m)."""
QVEL_TOL = {"float64": 1e-9, "float32": 1e-2}
"""Max abs qvel error after 1 s against mj_step, rad/s (or m/s)."""
MJX_QPOS_TOL = 5e-4
"""Max abs qpos difference after 1 s between fused and MJX, both float32 (measured <= 2e-5)."""
FORWARD_RTOL = {"float64": 1e-11, "float32": 2e-5}
"""Mass matrix, bias force and qacc at a random state, relative to the largest entry."""
DETECT_MIN = 0.1
"""A missing damping or armature term must move qpos at least this much in 1 s (100x QPOS_TOL)."""


def _load(name: str) -> mujoco.MjModel:
  if name == "sea_arm":
    return sea_model.make_model()
  return mujoco.MjModel.from_xml_path(str(MODEL_DIR / f"{name}.xml"))


MODELS = ("sea_arm", "double_pendulum", "arm4", "features")


def _inputs(m: mujoco.MjModel, steps: int = STEPS):
  """Smooth controls that overshoot ctrlrange (to exercise clamping), and applied forces."""
  t = np.arange(steps)[:, None] * m.opt.timestep
  scale = np.where(m.actuator_ctrllimited, np.abs(m.actuator_ctrlrange).max(axis=1) * 1.3, 2.0)
  ctrl = scale * np.sin(2 * np.pi * (0.6 + 0.4 * np.arange(m.nu)) * t + np.arange(m.nu))
  qfrc = 0.3 * np.cos(2 * np.pi * 1.3 * t + np.arange(m.nv))
  return ctrl, qfrc


def _initial_state(m: mujoco.MjModel):
  rng = np.random.default_rng(0)
  return m.qpos0 + rng.uniform(-0.4, 0.4, m.nq), rng.uniform(-0.5, 0.5, m.nv)


def _mj_rollout(m: mujoco.MjModel, steps: int = STEPS):
  """qpos and qvel `[steps, n]` from MuJoCo C."""
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = _initial_state(m)
  ctrl, qfrc = _inputs(m, steps)
  qpos, qvel = [], []
  for k in range(steps):
    d.ctrl[:], d.qfrc_applied[:] = ctrl[k], qfrc[k]
    mujoco.mj_step(m, d)
    qpos.append(d.qpos.copy())
    qvel.append(d.qvel.copy())
  return np.array(qpos), np.array(qvel)


@jax.jit
def _fused_rollout_jit(model, data, ctrl, qfrc):
  def body(d, u):
    d = fused.step(model, d.replace(ctrl=u[0], qfrc_applied=u[1]))
    return d, (d.qpos, d.qvel)
  return jax.lax.scan(body, data, (ctrl, qfrc))[1]


def _fused_rollout(m: mujoco.MjModel, steps: int = STEPS):
  model = fused.put_model(m)
  qpos0, qvel0 = _initial_state(m)
  data = fused.make_data(model, qpos0, qvel0)
  ctrl, qfrc = _inputs(m, steps)
  dtype = data.qpos.dtype
  qpos, qvel = _fused_rollout_jit(model, data, jnp.asarray(ctrl, dtype), jnp.asarray(qfrc, dtype))
  return np.asarray(qpos), np.asarray(qvel)


@functools.lru_cache(maxsize=None)
def _reference(name: str, integrator: int):
  m = _load(name)
  m.opt.integrator = integrator
  return _mj_rollout(m)


@functools.lru_cache(maxsize=None)
def _fused_f32(name: str):
  return _fused_rollout(_load(name))


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
  with jax.enable_x64(request.param == "float64"):
    yield request.param


# ---------------------------------------------------------------------------------------------
# Against MuJoCo C.
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", MODELS)
def test_matches_mj_step_over_one_second(name, dtype):
  if name == "features" and dtype == "float32":
    pytest.skip("float64 checks the feature model exactly; float32 is covered by the others")
  qpos_ref, qvel_ref = _reference(name, int(mujoco.mjtIntegrator.mjINT_EULER))
  qpos, qvel = _fused_f32(name) if dtype == "float32" else _fused_rollout(_load(name))
  assert qpos.dtype == np.dtype(dtype)
  assert np.abs(qpos_ref - qpos_ref[0]).max() > 0.3, "the test trajectory should move"
  np.testing.assert_array_less(np.abs(qpos - qpos_ref).max(), QPOS_TOL[dtype])
  np.testing.assert_array_less(np.abs(qvel - qvel_ref).max(), QVEL_TOL[dtype])


@pytest.mark.parametrize("name", ("double_pendulum",))
def test_rk4_matches_mj_step(name):
  with jax.enable_x64(True):
    m = _load(name)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    qpos_ref, qvel_ref = _reference(name, int(mujoco.mjtIntegrator.mjINT_RK4))
    qpos, qvel = _fused_rollout(m)
  np.testing.assert_array_less(np.abs(qpos - qpos_ref).max(), QPOS_TOL["float64"])
  np.testing.assert_array_less(np.abs(qvel - qvel_ref).max(), QVEL_TOL["float64"])


@pytest.mark.parametrize("name", MODELS)
def test_mass_matrix_bias_and_qacc_match_mj_forward(name, dtype):
  """M (mj_fullM), qfrc_bias and qacc at a random moving state: catches a wrong inertia,
  a missing Coriolis term or a wrong passive force directly, not only through a trajectory."""
  m = _load(name)
  model = fused.put_model(m)
  d = mujoco.MjData(m)
  rng = np.random.default_rng(1)
  d.qpos[:] = m.qpos0 + rng.uniform(-1.5, 1.5, m.nq)
  d.qvel[:] = rng.uniform(-3, 3, m.nv)
  d.ctrl[:] = rng.uniform(-2, 2, m.nu)
  d.qfrc_applied[:] = rng.uniform(-1, 1, m.nv)
  mujoco.mj_forward(m, d)
  M = np.zeros((m.nv, m.nv))
  mujoco.mj_fullM(m, d, M)

  data = fused.make_data(model, d.qpos, d.qvel).replace(
      ctrl=jnp.asarray(d.ctrl.copy(), dtype), qfrc_applied=jnp.asarray(d.qfrc_applied.copy(), dtype))
  rtol = FORWARD_RTOL[dtype]
  for got, want in ((fused.mass_matrix(model, data.qpos), M),
                    (fused.bias_force(model, data.qpos, data.qvel), d.qfrc_bias),
                    (fused.forward(model, data).qacc, d.qacc)):
    assert got.dtype == np.dtype(dtype)
    np.testing.assert_array_less(np.abs(np.asarray(got) - want).max(), rtol * np.abs(want).max())


def test_tolerances_detect_missing_damping_and_armature():
  """The trajectory tolerance is far below what a dropped damping or armature term does."""
  qpos_ref, _ = _reference("arm4", int(mujoco.mjtIntegrator.mjINT_EULER))
  model = fused.put_model(_load("arm4"))
  qpos0, qvel0 = _initial_state(_load("arm4"))
  ctrl, qfrc = _inputs(_load("arm4"))
  for broken in (model.replace(dof_damping=model.dof_damping * 0),
                 model.replace(dof_armature=model.dof_armature * 0)):
    qpos, _ = _fused_rollout_jit(broken, fused.make_data(broken, qpos0, qvel0),
                                 jnp.asarray(ctrl, jnp.float32), jnp.asarray(qfrc, jnp.float32))
    assert np.abs(np.asarray(qpos) - qpos_ref).max() > max(DETECT_MIN, 100 * QPOS_TOL["float32"])


# ---------------------------------------------------------------------------------------------
# Against MJX.
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ("sea_arm", "double_pendulum", "arm4"))
def test_matches_mjx_over_one_second(name):
  from mujoco import mjx  # pylint: disable=g-import-not-at-top

  m = _load(name)
  mx = mjx.put_model(m)
  qpos0, qvel0 = _initial_state(m)
  dx = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos0, jnp.float32),
                                 qvel=jnp.asarray(qvel0, jnp.float32))
  ctrl, qfrc = _inputs(m)

  @jax.jit
  def run(dx, ctrl, qfrc):
    def body(d, u):
      d = mjx.step(mx, d.replace(ctrl=u[0], qfrc_applied=u[1]))
      return d, d.qpos
    return jax.lax.scan(body, dx, (ctrl, qfrc))[1]

  qpos_mjx = np.asarray(run(dx, jnp.asarray(ctrl, jnp.float32), jnp.asarray(qfrc, jnp.float32)))
  qpos, _ = _fused_f32(name)
  np.testing.assert_array_less(np.abs(qpos - qpos_mjx).max(), MJX_QPOS_TOL)


# ---------------------------------------------------------------------------------------------
# Randomized parameters, batching, gradients, dtypes.
# ---------------------------------------------------------------------------------------------


def test_randomized_parameters_reach_the_step():
  """vmap over two models differing in every randomizable field matches two MuJoCo models."""
  m0 = _load("arm4")
  m1 = _load("arm4")
  m1.tendon_stiffness[:] = [80.0, 1.0]
  m1.body_mass[2] *= 1.7
  m1.body_inertia[3] *= 0.5
  m1.body_ipos[4] += 0.03
  m1.dof_damping[:] *= 0.3
  m1.dof_armature[1] = 0.4
  m1.actuator_gear[0, 0] = 4.0
  m1.opt.gravity[:] = [0.0, 1.0, -5.0]
  fields = ("tendon_stiffness", "body_mass", "body_inertia", "body_ipos", "dof_damping",
            "dof_armature", "actuator_gear")
  base = fused.put_model(m0)
  other = fused.put_model(m1)
  batched = base.replace(
      **{f: jnp.stack([getattr(base, f), getattr(other, f)]) for f in fields},
      opt=base.opt.replace(gravity=jnp.stack([base.opt.gravity, other.opt.gravity])))
  axes = jax.tree_util.tree_map(lambda _: None, base).replace(
      **{f: 0 for f in fields}, opt=jax.tree_util.tree_map(lambda _: None, base.opt).replace(gravity=0))

  steps = 200
  qpos0, qvel0 = _initial_state(m0)
  ctrl, qfrc = _inputs(m0, steps)
  data = fused.make_data(base, qpos0, qvel0)
  data = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), data)

  @jax.jit
  def run(model, data):
    def body(d, u):
      d = d.replace(ctrl=jnp.stack([u[0]] * 2), qfrc_applied=jnp.stack([u[1]] * 2))
      return jax.vmap(fused.step, in_axes=(axes, 0))(model, d), None
    return jax.lax.scan(body, data, (jnp.asarray(ctrl, jnp.float32), jnp.asarray(qfrc, jnp.float32)))[0]

  out = run(batched, data)
  for i, m in enumerate((m0, m1)):
    qpos_ref, _ = _mj_rollout(m, steps)
    np.testing.assert_array_less(np.abs(np.asarray(out.qpos[i]) - qpos_ref[-1]).max(),
                                 QPOS_TOL["float32"])
  assert np.abs(np.asarray(out.qpos[0] - out.qpos[1])).max() > 0.05


def test_forward_derivative_matches_finite_differences():
  """d(final state)/d(a body mass) through 50 steps of the 4-joint arm, forward mode, float64."""
  with jax.enable_x64(True):
    m = _load("arm4")
    model = fused.put_model(m)
    qpos0, qvel0 = _initial_state(m)
    data = fused.make_data(model, qpos0, qvel0)
    ctrl = jnp.asarray(_inputs(m, 50)[0])

    def final_state(mass):
      step = lambda d, u: (fused.step(model.replace(body_mass=mass), d.replace(ctrl=u)), None)
      d = jax.lax.scan(step, data, ctrl)[0]
      return jnp.concatenate([d.qpos, d.qvel])

    tangent = jnp.zeros_like(model.body_mass).at[-1].set(1.0)
    jvp = jax.jit(lambda mass: jax.jvp(final_state, (mass,), (tangent,)))
    _, derivative = jvp(model.body_mass)
    eps = 1e-6
    plus, minus = jvp(model.body_mass + eps * tangent)[0], jvp(model.body_mass - eps * tangent)[0]
    assert np.all(np.isfinite(derivative)) and np.abs(derivative).max() > 1e-3
    np.testing.assert_allclose(derivative, (plus - minus) / (2 * eps), rtol=1e-5, atol=1e-8)


def test_reverse_mode_matches_forward_mode_and_finite_differences():
  """Reverse mode through 100 steps of the double pendulum, w.r.t. controls, initial state and
  masses, per argument i: <J_i^T u, v_i> from jax.vjp equals <u, J_i v_i> from jax.jvp (reverse
  mode is forward mode transposed) and the central finite difference of <u, f> along v_i (so
  both are the true derivative a learner or an optimizer would use). Float64, so the agreement
  is far below what a wrong derivative rule does."""
  with jax.enable_x64(True):
    m = _load("double_pendulum")
    model = fused.put_model(m)
    qpos0, qvel0 = _initial_state(m)
    data = fused.make_data(model, qpos0, qvel0)
    ctrl = jnp.asarray(_inputs(m, 100)[0])

    def final_state(ctrl, qpos, mass):
      step = lambda d, u: (fused.step(model.replace(body_mass=mass), d.replace(ctrl=u)), None)
      d = jax.lax.scan(step, data.replace(qpos=qpos), ctrl)[0]
      return jnp.concatenate([d.qpos, d.qvel])

    primals = (ctrl, data.qpos, model.body_mass)
    rng = np.random.default_rng(3)
    v = tuple(jnp.asarray(rng.standard_normal(x.shape)) for x in primals)
    v = (v[0], v[1], v[2].at[0].set(0.0))  # the world body's mass does not matter
    u = jnp.asarray(rng.standard_normal(2 * m.nv))
    # The three tangents (v_0, 0, 0), (0, v_1, 0), (0, 0, v_2), stacked for one vmap.
    tangents = tuple(jnp.stack([x if i == j else jnp.zeros_like(x) for j in range(3)])
                     for i, x in enumerate(v))

    @jax.jit
    def reverse_and_fd(primals, u, tangents, eps=1e-6):
      _, vjp = jax.vjp(final_state, *primals)
      ju = vjp(u)  # J_i^T u per argument
      reverse = jnp.stack([jnp.vdot(a, b) for a, b in zip(ju, v)])
      along = lambda h: jax.vmap(lambda t: u @ final_state(
          *(x + h * dx for x, dx in zip(primals, t))))(tangents)
      return reverse, (along(eps) - along(-eps)) / (2 * eps), ju

    @jax.jit
    def forward(primals, u, tangents):
      return jax.vmap(lambda t: jax.jvp(final_state, primals, t)[1])(tangents) @ u

    reverse, fd, ju = reverse_and_fd(primals, u, tangents)
    for g in ju:
      assert g.dtype == jnp.float64 and np.all(np.isfinite(g)) and np.abs(g).max() > 0
    assert np.all(np.abs(reverse) > 1e-3), reverse  # each argument matters
    np.testing.assert_allclose(reverse, fd, rtol=1e-6)
    np.testing.assert_allclose(reverse, forward(primals, u, tangents), rtol=1e-9)


def test_partitioned_step_equals_the_plain_expressions():
  """The kernel partition changes where values are materialized, not what is computed (up to
  XLA contracting a*b+c into fused multiply-adds differently in different kernels)."""
  with jax.enable_x64(True):  # eager, on the small model (its partition has 10 cuts)
    m = _load("double_pendulum")
    model = fused.put_model(m)
    qpos0, qvel0 = _initial_state(m)
    rng = np.random.default_rng(2)
    data = jax.vmap(lambda q: fused.make_data(model, qpos0, qvel0).replace(qpos=q))(
        jnp.asarray(qpos0 + rng.uniform(-1, 1, (8, m.nq))))
    data = data.replace(ctrl=jnp.asarray(rng.uniform(-50, 50, (8, m.nu))))
    a = jax.vmap(fused.step, in_axes=(None, 0))(model, data)
    b = jax.vmap(fused.step, in_axes=(None, 0))(model.replace(partition=False), data)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
      np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-13)


def test_make_data_dtypes_shapes_and_no_recompilation(dtype):
  m = _load("double_pendulum")
  model = fused.put_model(m)
  data = fused.make_data(model)
  assert data.qpos.shape == (m.nq,) and data.qvel.shape == (m.nv,)
  assert data.ctrl.shape == (m.nu,) and data.qacc.shape == (m.nv,) and data.time.shape == ()
  np.testing.assert_allclose(data.qpos, m.qpos0, rtol=1e-7)
  step = jax.jit(fused.step)
  out = step(model, data)
  for leaf in jax.tree_util.tree_leaves(out):
    assert leaf.dtype == np.dtype(dtype)
  compiled = step._cache_size()  # pylint: disable=protected-access
  step(model, out.replace(ctrl=out.ctrl + 1))
  assert step._cache_size() == compiled  # pylint: disable=protected-access
  assert float(out.time) == pytest.approx(m.opt.timestep)
  with pytest.raises(ValueError, match="qpos"):
    fused.make_data(model, np.zeros(m.nq + 1))


def test_sincos_matches_numpy(dtype):
  x = np.concatenate([np.linspace(-30, 30, 10001), [0.0, np.pi / 4, np.pi / 2, -np.pi, 1e3]])
  x = x.astype(dtype).astype(np.float64)  # exactly representable inputs
  s, c = jax.jit(scalar.sincos)(jnp.asarray(x, dtype))
  tol = 2e-7 if dtype == "float32" else 1e-15
  np.testing.assert_array_less(np.abs(np.asarray(s, np.float64) - np.sin(x)).max(), tol)
  np.testing.assert_array_less(np.abs(np.asarray(c, np.float64) - np.cos(x)).max(), tol)


# ---------------------------------------------------------------------------------------------
# Refused features.
# ---------------------------------------------------------------------------------------------

_INERTIAL = '<inertial pos="0 0 -0.5" mass="1" diaginertia="0.1 0.1 0.1"/>'
_JOINT = '<joint name="j" axis="0 1 0"/>'


def _xml(body: str = "", extra: str = "", option: str = "", flags: str = "",
         body_attrs: str = "", joint: str = _JOINT) -> str:
  """A one-body pendulum, with `body` inside the body and `extra` after the worldbody."""
  return (f'<mujoco><option {option}>{flags}</option><worldbody>'
          f'<body name="b" pos="0 0 1" {body_attrs}>{_INERTIAL}{joint}{body}</body>'
          f'</worldbody>{extra}</mujoco>')


_FLOOR = '<geom name="ball" size="0.1"/>'
REFUSED = {
    "ball": _xml(joint='<joint name="j" type="ball"/>'),
    "free": _xml(joint='<freejoint name="j"/>'),
    "contact": _xml(_FLOOR, extra="").replace(
        "</worldbody>", '<geom name="floor" type="plane" size="1 1 1"/></worldbody>'),
    "equality": _xml(extra='<equality><joint joint1="j"/></equality>'),
    "joint limit": _xml(joint='<joint name="j" axis="0 1 0" range="-1 1" limited="true"/>'),
    "friction loss": _xml(joint='<joint name="j" axis="0 1 0" frictionloss="0.1"/>'),
    "actuator bias": _xml(extra='<actuator><position joint="j" kp="10"/></actuator>'),
    "actuator gain": _xml(extra='<actuator><general joint="j" gaintype="affine"/></actuator>'),
    "activation": _xml(extra='<actuator><general joint="j" dyntype="filter"/></actuator>'),
    "spatial tendon": _xml('<site name="s1"/>', extra=(
        '<tendon><spatial><site site="s0"/><site site="s1"/></spatial></tendon>')).replace(
            "</worldbody>", '<site name="s0" pos="0 0 2"/></worldbody>'),
    "tendon limit": _xml(extra='<tendon><fixed range="-1 1" limited="true">'
                                '<joint joint="j" coef="1"/></fixed></tendon>'),
    "integrator": _xml(option='integrator="implicitfast"'),
    "fluid force": _xml(option='density="1.2"'),
    "gravity compensation": _xml(body_attrs='gravcomp="1"'),
    "sensor": _xml(extra='<sensor><jointpos joint="j"/></sensor>'),
    "mocap body": _xml().replace("<worldbody>", '<worldbody><body name="m" mocap="true"/>'),
    "actuator transmission": _xml('<site name="s"/>', extra=(
        '<actuator><motor site="s" gear="1 0 0 0 0 0"/></actuator>')),
}


@pytest.mark.parametrize("feature", sorted(REFUSED))
def test_refuses_unsupported_feature(feature):
  m = mujoco.MjModel.from_xml_string(REFUSED[feature])
  with pytest.raises(NotImplementedError, match=f"fused backend: .*{feature}"):
    fused.put_model(m)


def test_contacts_allowed_when_disabled_or_filtered():
  """A ball that lies in the floor: where MuJoCo's contacts are disabled or the ball's are
  filtered (contype = conaffinity = 0), MuJoCo finds no contact, the fused backend accepts the
  model and steps it as mj_step does; with the filter removed it is refused (a contact would
  matter there: MuJoCo finds one)."""
  floor = '<geom name="floor" type="plane" size="1 1 1"/></worldbody>'
  # The pendulum's body sits at z = 1 and swings its ball (radius 0.1, on the hinge axis 1 m
  # down at pos 0 0 -1) through the floor at z = 0.
  ball = '<geom name="ball" size="0.1" pos="0 0 -1" {}/>'
  models = {
      "disabled": _xml(ball.format(""), flags='<flag contact="disable"/>'),
      "filtered": _xml(ball.format('contype="0" conaffinity="0"')),
  }
  for name, xml in models.items():
    m = mujoco.MjModel.from_xml_string(xml.replace("</worldbody>", floor))
    d = mujoco.MjData(m)
    d.qpos[:] = [0.1]
    mujoco.mj_forward(m, d)
    assert d.ncon == 0, name
    qpos_ref, qvel_ref = _mj_rollout(m, 200)
    with jax.enable_x64(True):
      qpos, qvel = _fused_rollout(m, 200)  # put_model accepts it
    assert np.abs(qpos_ref - qpos_ref[0]).max() > 0.05, name  # it swings
    np.testing.assert_array_less(np.abs(qpos - qpos_ref).max(), QPOS_TOL["float64"])
    np.testing.assert_array_less(np.abs(qvel - qvel_ref).max(), QVEL_TOL["float64"])
  # The same ball without the filter touches the floor in MuJoCo, and the fused backend refuses it.
  m = mujoco.MjModel.from_xml_string(_xml(ball.format("")).replace("</worldbody>", floor))
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  assert d.ncon > 0
  with pytest.raises(NotImplementedError, match="contact.*'ball' and 'floor'|contact.*'floor' and 'ball'"):
    fused.put_model(m)


def test_a_second_trace_of_the_same_structure_reuses_the_partitioned_jaxpr(monkeypatch):
  # Tracing the step again (a new env of the same task) must not flatten and partition the
  # jaxpr again: one cache entry per (step, model structure, shapes, x64), the same equations.
  m = sea_model.make_model()
  calls = []
  real = fused._partition
  monkeypatch.setattr(fused, "_partition", lambda *a: calls.append(1) or real(*a))
  monkeypatch.setattr(fused, "_JAXPR_CACHE", {})
  jaxprs = []
  for _ in range(2):  # two models put from the same MjModel, as two envs do
    model = fused.put_model(m)
    data = fused.make_data(model)
    # A new function each time: JAX's own trace cache (keyed on the function) must not answer.
    jaxprs.append(str(jax.make_jaxpr(lambda mm, dd: fused.step(mm, dd))(model, data)))
  assert len(calls) == 1 and len(fused._JAXPR_CACHE) == 1
  assert jaxprs[0] == jaxprs[1]
  # Other shapes (a batch of data under vmap sees per-env shapes: the same key) and another
  # model structure are other keys.
  model2 = fused.put_model(_load("double_pendulum"))
  jax.make_jaxpr(lambda mm, dd: fused.step(mm, dd))(model2, fused.make_data(model2))
  assert len(calls) == 2 and len(fused._JAXPR_CACHE) == 2
