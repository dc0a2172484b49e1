"""The pure dynamics (spring laws, eq. 2, gravity) against MuJoCo and against analytic results."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sea_jax.sim import dynamics, model

# Tolerances, named once.
GRAVITY_ATOL = 1e-4  # Nm, g(q) against MuJoCo's qfrc_bias at rest (float32)
EQ2_MJX_ATOL = 2e-4  # rad, eq. (2) against MJX on a one-joint SEA over 1 s (float32 both)
FREQ_RTOL = 0.01  # analytic natural frequency, as the issue asks
ENERGY_RTOL = 1e-4  # energy drift with damping off under RK4, relative

ONE_JOINT_XML = """
<mujoco>
  <compiler inertiafromgeom="false"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler"><flag contact="disable"/></option>
  <worldbody>
    <body name="rotor"><inertial pos="0 0.1 0" mass="0.5" diaginertia="1 {J} 0.083"/>
      <joint name="theta" axis="0 1 0" damping="{B}"/></body>
    <body name="link"><inertial pos="0 0 {l}" mass="{m}" diaginertia="1 {Ic} 1"/>
      <joint name="q" axis="0 1 0" damping="{C}"/></body>
  </worldbody>
  <tendon><fixed stiffness="{K}" springlength="0">
    <joint joint="theta" coef="1"/><joint joint="q" coef="-1"/></fixed></tendon>
  <actuator><motor joint="theta"/></actuator>
</mujoco>
"""


def test_spring_laws_torque_energy_inverse():
  law = dynamics.SpringLaw.create([500.0, 537.0, 521.0, 400.0],
                                  ["linear", "hardening", "softening", "deadzone"],
                                  [0.0, 2000.0, 0.2, 0.01])
  delta = jnp.array([0.03, -0.05, 0.1, 0.025])
  tau = dynamics.spring_torque(law, delta)
  # Hand-worked: 500*0.03 = 15; 537*(-0.05) + 2000*(-0.05)^3 = -26.85 - 0.25 = -27.1;
  # 521*0.2*tanh(0.5) = 104.2*0.462117 = 48.1526; 400*(0.025-0.01) = 6.
  np.testing.assert_allclose(tau, [15.0, -27.1, 48.1526, 6.0], rtol=1e-4)
  # The energy is the torque's potential: dU/ddelta = tau_s.
  grad = jax.grad(lambda d: dynamics.spring_energy(law, d))(delta)
  np.testing.assert_allclose(grad, tau, rtol=1e-4)
  # The inverse law recovers the deflection from the torque.
  np.testing.assert_allclose(dynamics.spring_deflection(law, tau), delta, rtol=1e-4, atol=1e-6)


def _four_laws():
  return dynamics.SpringLaw.create([500.0, 537.0, 521.0, 400.0],
                                   ["linear", "hardening", "softening", "deadzone"],
                                   [0.0, 2000.0, 0.2, 0.01])


def test_spring_laws_at_negative_deflections_and_inside_the_dead_zone():
  law = _four_laws()
  # Hand-worked, each law on the other side of rest:
  #   linear:    500 * (-0.03)                         = -15
  #   hardening: 537 * 0.05 + 2000 * 0.05^3            = 26.85 + 0.25 = 27.1
  #   softening: 521 * 0.2 * tanh(-0.1 / 0.2)          = -104.2 * 0.462117 = -48.1526
  #   deadzone:  400 * (-0.025 - (-0.01))              = 400 * (-0.015) = -6
  tau = dynamics.spring_torque(law, jnp.array([-0.03, 0.05, -0.1, -0.025]))
  np.testing.assert_allclose(tau, [-15.0, 27.1, -48.1526, -6.0], rtol=1e-4)
  # Inside the dead zone (|delta| <= p = 0.01) the spring carries nothing, on either side; at its
  # edge it starts from zero: 400 * (0.011 - 0.01) = 0.4 Nm.
  dz = dynamics.SpringLaw.create([400.0], "deadzone", 0.01)
  for d, want in ((0.005, 0.0), (-0.005, 0.0), (0.0, 0.0), (0.01, 0.0), (0.011, 0.4),
                  (-0.011, -0.4)):
    np.testing.assert_allclose(dynamics.spring_torque(dz, jnp.array([d])), [want], atol=1e-5)
  # Energy stored inside the dead zone is zero too; outside 0.5 * 400 * 0.015^2 = 0.045 J.
  np.testing.assert_allclose(dynamics.spring_energy(dz, jnp.array([0.005])), 0.0, atol=1e-9)
  np.testing.assert_allclose(dynamics.spring_energy(dz, jnp.array([-0.025])), 0.045, rtol=1e-5)


def test_every_spring_law_is_odd():
  """spring(-delta) = -spring(delta) and U(-delta) = U(delta), across each law's regimes."""
  law = _four_laws()
  # Deflections from inside the dead zone to deep in the softening saturation (0.6 rad = 3 p).
  mags = jnp.array([0.004, 0.01, 0.02, 0.07, 0.25, 0.6])
  delta = jnp.stack([mags] * 4, axis=-1)  # [6, 4]: every law at every magnitude
  tau_pos = dynamics.spring_torque(law, delta)
  tau_neg = dynamics.spring_torque(law, -delta)
  np.testing.assert_allclose(tau_neg, -tau_pos, rtol=1e-6, atol=1e-6)
  assert np.all(np.asarray(tau_pos)[:, :3] > 0)  # every law but the dead zone pushes back
  np.testing.assert_allclose(dynamics.spring_energy(law, -delta),
                             dynamics.spring_energy(law, delta), rtol=1e-6)
  # The inverse law inverts the law on the negative side too (outside the dead zone, rows 2:,
  # where the dead-zone law is invertible at all).
  np.testing.assert_allclose(dynamics.spring_deflection(law, tau_neg[2:]), -delta[2:], rtol=1e-4,
                             atol=1e-6)


@pytest.mark.parametrize("kw, match", [
    (dict(stiffness=[0.0]), "stiffness"),
    (dict(stiffness=[-5.0]), "stiffness"),
    (dict(stiffness=[1.0], kind="spiral"), "spring kind"),
    (dict(stiffness=[1.0], kind="softening", param=0.0), "softening"),
    (dict(stiffness=[1.0, 2.0], kind=["linear"]), "kinds"),
])
def test_spring_law_validation(kw, match):
  with pytest.raises(ValueError, match=match):
    dynamics.SpringLaw.create(**kw)


def test_gravity_torque_matches_mujoco():
  m = model.make_model()
  idx = model.ArmIndex.from_model(m)
  geom = model.arm_geometry(m)
  d = mujoco.MjData(m)
  rng = np.random.default_rng(0)
  qs = rng.uniform(-math.pi, math.pi, size=(8, 3))
  g = dynamics.gravity_torque(geom, jnp.asarray(qs, jnp.float32))  # batched over 8
  for q, gq in zip(qs, np.asarray(g)):
    d.qpos[idx.q_qpos] = q
    d.qpos[idx.theta_qpos] = q + 0.3  # rotor angles must not matter: rotor COMs are on-axis
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(gq, d.qfrc_bias[idx.q_dof], atol=GRAVITY_ATOL)
    np.testing.assert_allclose(d.qfrc_bias[idx.theta_dof], 0.0, atol=1e-9)


def test_gravity_torque_with_a_traced_geometry_and_body_position_match():
  # The scalar form folds a concrete geometry's constants and reads a traced one's entries
  # (a geometry passed through `jit`): the same torques and positions either way.
  geom = model.arm_geometry(model.make_model())
  qs = jax.random.uniform(jax.random.PRNGKey(0), (64, 3), minval=-3.0, maxval=3.0)
  closed = jax.jit(lambda q: dynamics.gravity_torque(geom, q))(qs)
  traced = jax.jit(dynamics.gravity_torque)(geom, qs)
  np.testing.assert_allclose(traced, closed, atol=1e-5)
  body = len(geom.parent) - 1
  fk = jax.vmap(lambda q: dynamics.body_position(geom, q, body))
  p_closed = jax.jit(fk)(qs)
  p_traced = jax.jit(lambda g, q: jax.vmap(lambda qq: dynamics.body_position(g, qq, body))(q))(
      geom, qs)
  np.testing.assert_allclose(p_traced, p_closed, atol=1e-6)
  assert p_closed.shape == (64, 3) and float(jnp.std(p_closed[:, 2])) > 1e-3  # it moves with q


def test_wrap_angle_is_the_remainder():
  x = np.linspace(-50.0, 50.0, 100_001).astype(np.float32)
  got = np.asarray(dynamics.wrap_angle(jnp.asarray(x)), np.float64)
  x64 = x.astype(np.float64)
  exact = np.mod(x64 + np.pi, 2 * np.pi) - np.pi  # the exact remainder of each float32 input
  err = np.abs(got - exact)
  err = np.minimum(err, np.abs(err - 2 * np.pi))  # +-pi are the same angle
  assert err.max() < 8e-6, err.max()  # float32 rounding of a result up to pi
  assert np.all(np.abs(got) <= np.pi + 1e-6)
  small = np.abs(x64) < np.pi - 1e-3  # the angle itself where it needs no wrapping
  np.testing.assert_array_equal(got[small], x64[small])
  d = jax.vmap(jax.grad(dynamics.wrap_angle))(jnp.asarray(x[::1000]))
  np.testing.assert_array_equal(np.asarray(d), 1.0)


def test_rotor_inertia_is_present():
  """The source paper's simulation lost the rotor inertia; here it must reach the mass matrix."""
  m = model.make_model()
  idx = model.ArmIndex.from_model(m)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  M = np.zeros((m.nv, m.nv))
  mujoco.mj_fullM(m, d, M)
  # Rotor 1 turns about z with I_zz = 1; rotors 2, 3 about y with I_yy = 1 (COMs on their axes).
  np.testing.assert_allclose(np.diag(M)[idx.theta_dof], [1.0, 1.0, 1.0], rtol=1e-6)
  with pytest.raises(ValueError, match="rotor_inertia"):
    model.ArmConfig(rotor_inertia=((0.0, 0.0, 0.0),) * 3)


def _free_oscillation(m, seconds=2.0):
  """Native MuJoCo run of the elbow's SEA pair from a deflection at rest; the measured omega."""
  th, q = m.joint("theta3").qposadr[0], m.joint("q3").qposadr[0]
  d = mujoco.MjData(m)
  d.qpos[th] = 0.05  # initial deflection, everything at rest
  defl = []
  for _ in range(int(seconds / m.opt.timestep)):
    mujoco.mj_step(m, d)
    defl.append(d.qpos[th] - d.qpos[q])
  defl = np.asarray(defl)
  # Upward zero crossings, linearly interpolated.
  s = np.nonzero((defl[:-1] < 0) & (defl[1:] >= 0))[0]
  t = (s + defl[s] / (defl[s] - defl[s + 1]) + 1) * m.opt.timestep
  period = np.mean(np.diff(t))
  return 2 * math.pi / period


def _elbow_only_model(**arm_kw):
  """The arm with gravity and damping off and every joint but the elbow's pair welded."""
  arm = model.ArmConfig(rotor_damping=0.0, link_damping=0.0, gravity=0.0, **arm_kw)
  spec = model.make_spec(arm)
  for i in (1, 2):
    spec.delete(spec.actuator(f"motor{i}"))
    spec.delete(spec.tendon(f"spring{i}"))
    spec.delete(spec.joint(f"theta{i}"))
    spec.delete(spec.joint(f"q{i}"))
  return spec.compile()


def test_elbow_oscillates_at_analytic_frequency():
  m = _elbow_only_model()
  # Link 3 about its hinge: I_yy + m l^2 = 0.33 + 1 * 0.5^2 = 0.58; rotor 3: J = I_yy = 1
  # (COM on the axis). omega = sqrt(521 (1/1 + 1/0.58)) = 37.66 rad/s.
  omega = math.sqrt(521.0 * (1 / 1.0 + 1 / 0.58))
  measured = _free_oscillation(m)
  assert abs(measured - omega) / omega < FREQ_RTOL, (measured, omega)
  # A massless rotor (the paper's bug) would oscillate far faster: J -> 0 sends omega to infinity.
  light = _free_oscillation(_elbow_only_model(
      rotor_inertia=((1.0, 1.0, 1.0), (1.0, 1.0, 0.083), (0.01, 0.01, 0.015))))
  assert light > 3 * omega


def test_energy_conserved_without_damping():
  arm = model.ArmConfig(rotor_damping=0.0, link_damping=0.0)
  m = model.make_model(arm)
  m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
  m.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
  d = mujoco.MjData(m)
  idx = model.ArmIndex.from_model(m)
  d.qpos[idx.q_qpos] = [0.3, -0.8, 0.6]
  d.qpos[idx.theta_qpos] = [0.35, -0.7, 0.5]
  mujoco.mj_forward(m, d)
  energies = [d.energy.sum()]
  for _ in range(1000):  # 1 s: gravity, springs and the coupled rigid-body dynamics all at work
    mujoco.mj_step(m, d)
    energies.append(d.energy.sum())
  energies = np.asarray(energies)
  assert np.ptp(energies) / np.abs(energies).max() < ENERGY_RTOL, energies


def _eq2_joint():
  # Link: 1 kg at l = 0.5 with I_c = 0.33 -> M = 0.33 + 0.25 = 0.58; upright at q = 0, so
  # G = -m g l = -4.905 (eq. 2's G sin q with the paper's hanging-down sign).
  return dynamics.SEAJoint.create(M=0.58, C=0.01, G=-1.0 * 9.81 * 0.5, J=1.0, B=0.1, K=521.0)


def test_eq2_matches_mjx_on_one_joint():
  from mujoco import mjx
  m = mujoco.MjModel.from_xml_string(ONE_JOINT_XML.format(J=1.0, B=0.1, l=0.5, m=1.0, Ic=0.33,
                                                          C=0.01, K=521.0))
  mx = mjx.put_model(m)
  p = _eq2_joint()
  T = 1000
  t = np.arange(T) * 1e-3
  tau = jnp.asarray(20.0 * np.sin(2 * math.pi * 1.5 * t) + 5.0, jnp.float32)
  x0 = jnp.array([0.2, 0.0, 0.25, 0.0])
  xs = dynamics.sea_rollout(p, x0, tau, 1e-3, "euler")

  def mjx_run(tau):
    d = mjx.make_data(mx).replace(qpos=jnp.array([0.25, 0.2]))
    def body(d, u):
      d = mjx.step(mx, d.replace(ctrl=u[None]))
      return d, jnp.stack([d.qpos[1], d.qvel[1], d.qpos[0], d.qvel[0]])
    return jax.lax.scan(body, d, tau)[1]

  ref = jax.jit(mjx_run)(tau)
  assert float(jnp.max(jnp.abs(xs[:, 0]))) > 0.3  # it moved
  np.testing.assert_allclose(xs[:, [0, 2]], ref[:, [0, 2]], atol=EQ2_MJX_ATOL)


def test_eq2_natural_frequency_and_energy():
  p = dynamics.SEAJoint.create(M=0.58, J=1.0, K=521.0)
  x0 = jnp.array([0.0, 0.0, 0.05, 0.0])
  xs = dynamics.sea_rollout(p, x0, jnp.zeros(4000), 5e-4, "rk4")
  e = dynamics.sea_energy(p, xs)
  assert float(jnp.ptp(e) / e[0]) < ENERGY_RTOL
  d = np.asarray(xs[:, 2] - xs[:, 0])
  s = np.nonzero((d[:-1] < 0) & (d[1:] >= 0))[0]
  omega = 2 * math.pi / (np.mean(np.diff(s)) * 5e-4)
  assert abs(omega - float(p.natural_frequency())) / omega < FREQ_RTOL


def test_parameters_follow_jax_precision():
  # float32 by default; under x64 the pure dynamics run in float64 end to end, so a user can
  # check eq. (2) against a double-precision reference.
  assert _eq2_joint().spring.stiffness.dtype == jnp.float32
  with jax.enable_x64(True):
    joint = _eq2_joint()
    geom = model.arm_geometry(model.make_model(model.ArmConfig()))
    for leaf in (joint.M, joint.spring.stiffness, joint.spring.param, geom.body_pos):
      assert leaf.dtype == jnp.float64, leaf.dtype
    x = jnp.zeros(4, jnp.float64).at[0].set(0.1)
    assert dynamics.sea_step(joint, x, jnp.zeros((), jnp.float64), 1e-3).dtype == jnp.float64
