"""Tests of sea_jax.control.dmp: fitting, rollout, scaling, batching, gradients, feedback law, file I/O.

The references are independent of the library: a plain NumPy float64 loop of the same discrete
equations, a fine RK4 integration of the continuous equations, central finite differences, and the
analytic demonstration itself.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.control import dmp

T = 1.0  # demonstration duration, s
DT = 1e-3  # rollout and demonstration step, s
N = 1001  # samples covering [0, T] at DT
REPRO_TOL = 1e-3  # RMS reproduction error / amplitude (issue 3)
GOAL_TOL = 1e-3  # goal error at 1.5 T (issue 3)
DATA = os.path.join(os.path.dirname(__file__), "data", "dmp_demo.csv")


def demo_q(t: np.ndarray) -> np.ndarray:
  """Smooth 3-DOF demonstration `[T, 3]`, at rest at both ends (minimum-jerk time law `m`).

  Joint 0 starts and ends at 0 (like the seed task's base joint): start equals goal.
  """
  s = t / T
  m = 10 * s**3 - 15 * s**4 + 6 * s**5
  return np.stack([0.8 * np.sin(np.pi * m) ** 2,
                   1.2 * m + 0.2 * np.sin(2 * np.pi * m),
                   -0.7 * m + 0.3 * np.sin(np.pi * m) ** 2], axis=1)


T_DEMO = np.linspace(0.0, T, N)
Q_DEMO = demo_q(T_DEMO)
AMP = Q_DEMO.max(0) - Q_DEMO.min(0)  # [0.8, ~1.3, ~0.75]


@pytest.fixture(scope="module")
def params() -> dmp.DMPParams:
  return dmp.fit(T_DEMO, Q_DEMO)


@pytest.fixture(scope="module")
def run():
  """Jitted single rollout `(params, n_steps, dt) -> Reference`, compiled once per shape."""
  return jax.jit(dmp.rollout, static_argnums=(1, 2))


def rms_rel(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
  return np.sqrt(np.mean((np.asarray(q) - ref) ** 2, axis=0)) / AMP


def to_f64(tree):
  return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tree)


# --------------------------------------------------------------------------------------------
# Independent references.
# --------------------------------------------------------------------------------------------


def np_forcing(p: dmp.DMPParams, x: float) -> np.ndarray:
  """`f(x) = s theta @ (x psi / sum psi)`, with the basis exponentials written out directly."""
  c, h, w = (np.asarray(a, np.float64) for a in (p.centres, p.widths, p.weights))
  psi = np.exp(-h * (x - c) ** 2)
  f = w @ (x * psi / psi.sum())
  if p.scaled:
    amp = np.asarray(p.amplitude, np.float64)
    s = np.ones_like(amp)
    ok = amp != 0
    s[ok] = (np.asarray(p.g, np.float64) - np.asarray(p.q0, np.float64))[ok] / amp[ok]
    f = s * f
  return f


def np_rollout(p: dmp.DMPParams, n_steps: int, dt: float) -> np.ndarray:
  """Plain NumPy float64 loop of the documented discrete equations; returns q `[n_steps, n_dof]`.

  Trapezoidal rule, solved here by a 2x2 linear solve per joint (the library uses a closed form).
  """
  ax, az, bz, tau = (float(np.asarray(a)) for a in (p.alpha_x, p.alpha_z, p.beta_z, p.tau))
  g = np.asarray(p.g, np.float64)
  x, q, qd = 1.0, np.asarray(p.q0, np.float64).copy(), np.zeros(p.n_dof)
  k, d = az * bz / tau**2, az / tau
  # [q1, qd1] - dt/2 A [q1, qd1] = [q, qd] + dt/2 (A [q, qd] + b0 + b1), A = [[0, 1], [-k, -d]]
  a = np.array([[0.0, 1.0], [-k, -d]])
  lhs = np.eye(2) - 0.5 * dt * a
  out = []
  for _ in range(n_steps):
    out.append(q.copy())
    x1 = x * np.exp(-ax * dt / tau)
    f0, f1 = np_forcing(p, x), np_forcing(p, x1)
    for j in range(p.n_dof):
      y = np.array([q[j], qd[j]])
      b = lambda f: np.array([0.0, k * g[j] + f / tau**2])
      rhs = y + 0.5 * dt * (a @ y + b(f0[j]) + b(f1[j]))
      q[j], qd[j] = np.linalg.solve(lhs, rhs)
    x = x1
  return np.array(out)


def rk4_exact(p: dmp.DMPParams, t_end: float, h: float) -> np.ndarray:
  """The continuous equations integrated by RK4 at a fine step `h`; returns q at `t_end`."""
  ax, az, bz, tau = (float(np.asarray(a)) for a in (p.alpha_x, p.alpha_z, p.beta_z, p.tau))
  g = np.asarray(p.g, np.float64)

  def rhs(y):
    x, q, qd = y[0], y[1:1 + p.n_dof], y[1 + p.n_dof:]
    qdd = (az * (bz * (g - q) - tau * qd) + np_forcing(p, x)) / tau**2
    return np.concatenate([[-ax * x / tau], qd, qdd])

  y = np.concatenate([[1.0], np.asarray(p.q0, np.float64), np.zeros(p.n_dof)])
  for _ in range(int(round(t_end / h))):
    k1 = rhs(y)
    k2 = rhs(y + 0.5 * h * k1)
    k3 = rhs(y + 0.5 * h * k2)
    k4 = rhs(y + h * k3)
    y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
  return y[1:1 + p.n_dof]


# --------------------------------------------------------------------------------------------
# Basis and defaults.
# --------------------------------------------------------------------------------------------


def test_defaults_centres_and_widths(params):
  # alpha_x = -ln 0.01 = 4.60517...: the phase is 0.01 at t = tau.
  np.testing.assert_allclose(params.alpha_x, np.log(100.0), rtol=1e-6)
  np.testing.assert_allclose(params.alpha_z, 25.0)
  np.testing.assert_allclose(params.beta_z, 25.0 / 4)
  np.testing.assert_allclose(params.tau, T)
  assert params.weights.shape == (3, 30)
  # Centres evenly spaced in time: t_i = -tau ln(c_i) / alpha_x = i / 29 s.
  t_c = -np.log(np.asarray(params.centres, np.float64)) / np.log(100.0)
  np.testing.assert_allclose(t_c, np.linspace(0, 1, 30), atol=1e-6)
  # Each psi_i equals the overlap 0.5 at the next centre.
  c, h = np.asarray(params.centres, np.float64), np.asarray(params.widths, np.float64)
  np.testing.assert_allclose(np.exp(-h[:-1] * (c[1:] - c[:-1]) ** 2), 0.5, rtol=1e-5)


def test_basis_is_normalized_and_finite_where_psi_underflows():
  p = dmp.make_params([0.0], [1.0], 1.0, config=dmp.DMPConfig(n_basis=200))
  x = jnp.array([1.0, 0.3, 1e-2, 1e-6])
  phi = dmp.basis(p, x)
  assert phi.shape == (4, 200)
  np.testing.assert_allclose(phi.sum(-1), x, rtol=1e-5)  # sum_i phi_i = x
  # At x = 1e-6 every psi_i < exp(-87) underflows in float32; the softmax form does not.
  assert float(jnp.exp(-p.widths * (1e-6 - p.centres) ** 2).max()) == 0.0
  assert np.all(np.isfinite(np.asarray(phi)))
  c, h = np.asarray(p.centres, np.float64), np.asarray(p.widths, np.float64)
  psi = np.exp(-h * (0.3 - c) ** 2)
  np.testing.assert_allclose(phi[1], 0.3 * psi / psi.sum(), atol=1e-6)


# --------------------------------------------------------------------------------------------
# Reproduction, goals, temporal scaling.
# --------------------------------------------------------------------------------------------


def test_reproduces_demonstration(params, run):
  traj = run(params, N, DT)
  assert traj.q.shape == (N, 3) and traj.qd.shape == (N, 3) and traj.x.shape == (N,)
  err = rms_rel(traj.q, Q_DEMO)
  assert np.all(err < REPRO_TOL), err
  np.testing.assert_allclose(traj.x[-1], 0.01, rtol=1e-4)  # x(T) = final_phase


def test_reproduces_from_given_velocities_and_accelerations(run):
  h = 1e-6  # the demonstration's exact derivatives, by central differences of the formula
  qd = (demo_q(T_DEMO + h) - demo_q(T_DEMO - h)) / (2 * h)
  qdd = (demo_q(T_DEMO + 1e-4) - 2 * Q_DEMO + demo_q(T_DEMO - 1e-4)) / 1e-8
  p = dmp.fit(T_DEMO, Q_DEMO, qd, qdd)
  assert np.all(rms_rel(run(p, N, DT).q, Q_DEMO) < REPRO_TOL)


def test_converges_to_goal_and_to_changed_goal(params, run):
  n = int(round(1.5 * T / DT)) + 1
  q_end = run(params, n, DT).q[-1]
  np.testing.assert_array_less(np.abs(q_end - Q_DEMO[-1]), GOAL_TOL)
  new_g = jnp.array([0.5, -1.0, 2.0])
  new_q0 = jnp.array([0.2, 0.1, -0.3])
  for p in (params.replace(g=new_g), params.replace(g=new_g, q0=new_q0)):
    traj = run(p, n, DT)
    np.testing.assert_array_less(np.abs(traj.q[-1] - new_g), GOAL_TOL)
    np.testing.assert_array_less(np.abs(traj.qd[-1]), 1e-2)
    np.testing.assert_allclose(traj.q[0], p.q0)


def test_temporal_scaling(params, run):
  base = np.asarray(run(params, N, DT).q)
  # Every update depends on dt / tau only: 2 tau with 2 dt is the same rollout, sample for sample.
  slow_same_steps = run(params.replace(tau=2 * params.tau), N, 2 * DT).q
  np.testing.assert_allclose(slow_same_steps, base, atol=1e-5)
  # The same path in proportionally more or less time at the same dt.
  slow = np.asarray(run(params.replace(tau=2 * params.tau), 2 * N - 1, DT).q)
  np.testing.assert_allclose(slow[::2], base, atol=2e-4)
  assert np.all(rms_rel(slow[::2], Q_DEMO) < REPRO_TOL)
  fast = np.asarray(run(params.replace(tau=0.5 * params.tau), (N + 1) // 2, DT).q)
  np.testing.assert_allclose(fast, base[::2], atol=2e-4)


def test_start_equal_to_goal_no_blowup(params, run):
  # Joint 0 starts at 0 and ends at sin(pi)^2 = 1.5e-32: Ijspeert's (g - q0) normalization
  # divides by that (pydmps then learns weights of ~1e34).
  assert Q_DEMO[0, 0] == 0.0 and abs(Q_DEMO[-1, 0]) < 1e-30
  assert np.all(np.isfinite(np.asarray(params.weights)))
  assert float(jnp.abs(params.weights).max()) < 1e4
  for config in (dmp.DMPConfig(), dmp.DMPConfig(scaled=True)):
    p = dmp.fit(T_DEMO, Q_DEMO, config=config)
    traj = run(p, N, DT)
    assert np.all(np.isfinite(np.asarray(traj.q)))
    assert rms_rel(traj.q, Q_DEMO)[0] < REPRO_TOL  # the demonstrated out-and-back shape
    assert float(jnp.abs(traj.q[:, 0]).max()) > 0.7  # it really moves (peak 0.8 rad)
  # A start only 1e-7 rad off the goal is guarded too, not divided by.
  q = Q_DEMO.copy()
  q[:, 0] += 1e-7 * T_DEMO
  p = dmp.fit(T_DEMO, q, config=dmp.DMPConfig(scaled=True))
  assert float(p.amplitude[0]) == 0.0 and float(p.amplitude[1]) != 0.0
  assert rms_rel(run(p, N, DT).q, q)[0] < REPRO_TOL


def test_scaled_forcing_scales_the_movement(run):
  # With f scaled by s = (g - q0) / a, the solution is q0 + s (q_demo_dmp - q0): the ODE in
  # y = q - q0 is linear with its inputs (g - q0 and f) both multiplied by s.
  p = dmp.fit(T_DEMO, Q_DEMO, config=dmp.DMPConfig(scaled=True))
  base = np.asarray(run(p, N, DT).q)
  q0, g = np.asarray(p.q0), np.asarray(p.g)
  new_g = q0 + np.array([1.0, 2.0, -0.5]) * (g - q0)  # joint 0: g - q0 = 0, stays unscaled
  moved = np.asarray(run(p.replace(g=jnp.asarray(new_g, jnp.float32)), N, DT).q)
  s = np.array([1.0, 2.0, -0.5])
  np.testing.assert_allclose(moved, q0 + s * (base - q0), atol=1e-4)
  # The unscaled DMP does not scale its shape: its joint-1 detour keeps its size.
  p_unscaled = dmp.fit(T_DEMO, Q_DEMO)
  moved_u = np.asarray(run(p_unscaled.replace(g=jnp.asarray(new_g, jnp.float32)), N, DT).q)
  assert np.abs(moved_u[:, 1] - (q0 + s * (base - q0))[:, 1]).max() > 0.05


# --------------------------------------------------------------------------------------------
# Differential tests: NumPy loop, continuous solution, step vs rollout.
# --------------------------------------------------------------------------------------------


def test_scan_matches_numpy_loop(run):
  t = np.linspace(0.0, T, 201)
  p = dmp.fit(t, demo_q(t), config=dmp.DMPConfig(n_basis=15))
  p = p.replace(g=p.g + jnp.array([0.3, -0.2, 0.1]), q0=p.q0 - 0.1)  # off the demonstration
  ref = np_rollout(p, 301, 5e-3)
  np.testing.assert_allclose(run(p, 301, 5e-3).q, ref, atol=1e-5)
  sp = dmp.fit(t, demo_q(t), config=dmp.DMPConfig(n_basis=15, scaled=True))
  sp = sp.replace(g=sp.g * 1.5)
  np.testing.assert_allclose(run(sp, 301, 5e-3).q, np_rollout(sp, 301, 5e-3), atol=1e-5)


def test_rollout_converges_to_continuous_solution_second_order(params):
  with jax.enable_x64(True):
    p64 = to_f64(params)
    exact = rk4_exact(params, 0.5, 2.5e-4)
    errs = []
    for dt in (4e-3, 2e-3, 1e-3):
      n = int(round(0.5 / dt)) + 1
      errs.append(np.abs(np.asarray(dmp.rollout(p64, n, dt).q[-1]) - exact).max())
  assert errs[-1] < 1e-4 * AMP.min(), errs
  # Halving dt divides the error by ~4 (trapezoidal rule); semi-implicit Euler would give ~2.
  assert errs[0] / errs[1] > 3.5 and errs[1] / errs[2] > 3.5, errs


def test_step_reference_and_rollout_agree(params, run):
  traj = run(params, 50, DT)
  acc = jax.jit(dmp.acceleration)
  s = dmp.init(params)
  step = jax.jit(dmp.step, static_argnums=2)
  ref_fn = jax.jit(dmp.reference, static_argnums=2)
  for k in range(49):
    s_ref, ref = ref_fn(params, s, DT, s.q)  # zero tracking error: no slowing
    s = step(params, s, DT)
    np.testing.assert_allclose(s_ref.q, s.q, atol=1e-7)
    np.testing.assert_allclose(ref.qdd, acc(params, s), rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(s.q, traj.q[49], atol=1e-6)
  np.testing.assert_allclose(s.x, traj.x[49], rtol=1e-6)
  np.testing.assert_allclose(traj.qdd[10], acc(
      params, dmp.DMPState(x=traj.x[10], q=traj.q[10], qd=traj.qd[10])), rtol=1e-5, atol=1e-4)


# --------------------------------------------------------------------------------------------
# Batching.
# --------------------------------------------------------------------------------------------


def test_vmap_1000_goals_equals_single_rollouts(params):
  n = 101
  goals = jnp.asarray(np.random.default_rng(0).uniform(-1.5, 1.5, (1000, 3)), jnp.float32)
  single = jax.jit(lambda g: dmp.rollout(params.replace(g=g), n, DT).q)
  batched = jax.jit(jax.vmap(lambda g: dmp.rollout(params.replace(g=g), n, DT).q))(goals)
  assert batched.shape == (1000, n, 3)
  singles = np.stack([np.asarray(single(g)) for g in goals])
  assert single._cache_size() == 1  # one compilation for 1000 goals
  np.testing.assert_allclose(batched, singles, atol=1e-5)
  assert np.all(np.isfinite(singles))


def test_vmap_over_parameter_sets_and_tau(params, run):
  rng = np.random.default_rng(1)
  noise = lambda: 1 + 0.1 * rng.standard_normal(params.weights.shape)
  ps = [params.replace(weights=params.weights * noise(), tau=jnp.float32(rng.uniform(0.5, 2.0)),
                       q0=jnp.asarray(rng.uniform(-0.5, 0.5, 3), jnp.float32))
        for _ in range(4)]
  stacked = jax.tree.map(lambda *a: jnp.stack(a), *ps)
  batched = jax.jit(jax.vmap(lambda p: dmp.rollout(p, 101, DT).q))(stacked)
  for i, p in enumerate(ps):
    np.testing.assert_allclose(batched[i], run(p, 101, DT).q, atol=1e-5)


# --------------------------------------------------------------------------------------------
# Gradients.
# --------------------------------------------------------------------------------------------


def _cost(p: dmp.DMPParams, target: jax.Array) -> jax.Array:
  traj = dmp.rollout(p, 301, 2e-3)
  return jnp.mean(jnp.sum((traj.q - target) ** 2, -1)) + 1e-3 * jnp.mean(traj.qd**2)


def test_gradients_match_finite_differences():
  t = np.linspace(0.0, T, 201)
  base = dmp.fit(t, demo_q(t), config=dmp.DMPConfig(n_basis=10))
  with jax.enable_x64(True):
    p = to_f64(base)
    target = jnp.asarray(demo_q(np.arange(301) * 2e-3 / 1.2) + 0.05, jnp.float64)
    cost = jax.jit(_cost)
    grad = jax.jit(jax.grad(_cost))(p, target)
    rng = np.random.default_rng(2)
    for field in ("weights", "g", "tau", "q0"):
      v = np.asarray(getattr(p, field))
      direction = rng.standard_normal(v.shape)
      eps = 1e-5 * max(1.0, float(np.abs(v).max()))
      plus = cost(p.replace(**{field: jnp.asarray(v + eps * direction)}), target)
      minus = cost(p.replace(**{field: jnp.asarray(v - eps * direction)}), target)
      fd = (plus - minus) / (2 * eps)
      analytic = np.sum(np.asarray(getattr(grad, field)) * direction)
      assert np.isfinite(analytic) and abs(analytic) > 1e-8, (field, analytic)
      np.testing.assert_allclose(analytic, fd, rtol=1e-5, err_msg=field)
  # float32 gradients are finite too, through the scaled variant and the coupled feedback law.
  sp = dmp.fit(t, demo_q(t), config=dmp.DMPConfig(n_basis=10, scaled=True))
  g32 = jax.jit(jax.grad(_cost))(sp, jnp.asarray(target, jnp.float32))
  assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(g32))

  def coupled(p):
    s, _ = dmp.reference(p, dmp.init(p), DT, q_robot=p.q0 + 0.1, k_c=10.0)
    return jnp.sum(s.q) + s.x

  gc = jax.jit(jax.grad(coupled))(sp)
  assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(gc))
  assert float(jnp.abs(gc.tau)) > 0


# --------------------------------------------------------------------------------------------
# Feedback law with error coupling.
# --------------------------------------------------------------------------------------------


def test_coupling_slows_phase_while_robot_lags_then_reaches_goal(params):
  ref_fn = jax.jit(dmp.reference, static_argnums=2)

  def simulate(k_c, hold_steps, n_steps=1500):
    """A robot that is held at its start for `hold_steps`, then tracks the reference exactly."""
    s = dmp.init(params)
    q_robot = params.q0
    xs = []
    for k in range(n_steps):
      s, ref = ref_fn(params, s, DT, q_robot, k_c)
      q_robot = params.q0 if k < hold_steps else ref.q
      xs.append(float(ref.x))
    return np.array(xs), s

  x_free, _ = simulate(0.0, 300)
  x_coupled, s_coupled = simulate(100.0, 300)
  # Uncoupled, the phase ignores the robot: x(k dt) = exp(-alpha_x k dt / tau).
  np.testing.assert_allclose(x_free[299], np.exp(-np.log(100.0) * 0.3), rtol=1e-4)
  # Coupled, it waits while the robot is held back (tau_eff grows with the error)...
  assert x_coupled[299] > 1.5 * x_free[299]
  # ...and the movement then completes: the phase decays again and the DMP reaches its goal.
  assert x_coupled[-1] < 0.02
  np.testing.assert_array_less(np.abs(s_coupled.q - params.g), 5e-3)


# --------------------------------------------------------------------------------------------
# Bad demonstrations, bad configs.
# --------------------------------------------------------------------------------------------


def _bad(name):
  t, q = T_DEMO[:101].copy(), Q_DEMO[:101].copy()
  qd = None
  if name == "t_repeated":
    t[50] = t[49]
  elif name == "t_decreasing":
    t = t[::-1].copy()
  elif name == "t_nan":
    t[3] = np.nan
  elif name == "t_2d":
    t = t[:, None]
  elif name == "q_nan":
    q[7, 1] = np.nan
  elif name == "q_inf":
    q[7, 1] = np.inf
  elif name == "q_rows":
    q = q[:-1]
  elif name == "q_3d":
    q = q[:, :, None]
  elif name == "qd_shape":
    qd = np.zeros((101, 2))
  elif name == "qd_nan":
    qd = np.zeros_like(q)
    qd[0, 0] = np.nan
  elif name == "too_few":
    t, q = t[:20], q[:20]
  return t, q, qd


@pytest.mark.parametrize("name, match", [
    ("t_repeated", r"t: time stamps must be strictly increasing; got t\[49\]"),
    ("t_decreasing", r"t: time stamps must be strictly increasing"),
    ("t_nan", r"t: got a non-finite time stamp at sample 3"),
    ("t_2d", r"t: got shape \(101, 1\), must be 1-D"),
    ("q_nan", r"q: got a non-finite value \(NaN or inf\) at sample 7, joint 1"),
    ("q_inf", r"q: got a non-finite value"),
    ("q_rows", r"q: got shape \(100, 3\), expected \[101\]"),
    ("q_3d", r"q: got shape \(101, 3, 1\)"),
    ("qd_shape", r"qd: got shape \(101, 2\), must equal q's shape \(101, 3\)"),
    ("qd_nan", r"qd: got a non-finite value"),
    ("too_few", r"t: got 20 samples, fewer than the 30 needed"),
])
def test_bad_demonstrations_raise(name, match):
  t, q, qd = _bad(name)
  with pytest.raises(ValueError, match=match):
    dmp.fit(t, q, qd)


@pytest.mark.parametrize("kwargs, match", [
    (dict(n_basis=1), "n_basis: got 1"),
    (dict(n_basis=2.5), "n_basis: got 2.5"),
    (dict(alpha_z=-1.0), "alpha_z: got -1.0"),
    (dict(final_phase=0.0), "final_phase: got 0.0"),
    (dict(overlap=1.0), "overlap: got 1.0"),
    (dict(regularization=np.nan), "regularization: got nan"),
])
def test_bad_config_raises(kwargs, match):
  with pytest.raises(ValueError, match=match):
    dmp.DMPConfig(**kwargs)


def test_make_params_validates(run):
  with pytest.raises(ValueError, match="tau: got 0.0"):
    dmp.make_params([0.0, 0.0], [1.0, 1.0], 0.0)
  with pytest.raises(ValueError, match="q0, g: got shapes"):
    dmp.make_params([0.0, 0.0], [1.0], 1.0)
  with pytest.raises(ValueError, match=r"weights: got shape \(2, 3\)"):
    dmp.make_params([0.0, 0.0], [1.0, 1.0], 1.0, weights=np.zeros((2, 3)))
  # Zero weights: a plain critically damped point-to-point movement, reaching g.
  p = dmp.make_params([0.0, 1.0], [1.0, -1.0], 1.0)
  np.testing.assert_allclose(run(p, 1501, DT).q[-1], [1.0, -1.0], atol=1e-3)


# --------------------------------------------------------------------------------------------
# Demonstration files.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".npz", ".csv"])
@pytest.mark.parametrize("with_derivatives", [False, True])
def test_save_load_round_trip(tmp_path, ext, with_derivatives):
  t, q = T_DEMO[::10], Q_DEMO[::10]
  qd = np.gradient(q, t, axis=0) if with_derivatives else None
  qdd = np.gradient(qd, t, axis=0) if with_derivatives else None
  path = tmp_path / f"demo{ext}"
  dmp.save_demo(path, t, q, qd, qdd)
  demo = dmp.load_demo(path)
  np.testing.assert_array_equal(demo.t, t)
  np.testing.assert_array_equal(demo.q, q)
  if with_derivatives:
    np.testing.assert_array_equal(demo.qd, qd)
    np.testing.assert_array_equal(demo.qdd, qdd)
  else:
    assert demo.qd is None and demo.qdd is None
  a, b = dmp.fit(*demo), dmp.fit(t, q, qd, qdd)
  np.testing.assert_array_equal(a.weights, b.weights)


def test_load_checked_in_csv_and_fit(run):
  demo = dmp.load_demo(DATA)  # 101 samples at 10 ms, 7 decimals, written by hand-style code
  assert demo.q.shape == (101, 3)
  np.testing.assert_allclose(demo.q, demo_q(demo.t), atol=1e-7)
  traj = run(dmp.fit(*demo), int(round(1.5 * T / DT)) + 1, DT)
  assert np.all(rms_rel(traj.q[:N], Q_DEMO) < REPRO_TOL)
  np.testing.assert_array_less(np.abs(traj.q[-1] - Q_DEMO[-1]), GOAL_TOL)


def test_csv_variants_and_file_errors(tmp_path):
  headerless = tmp_path / "plain.csv"
  np.savetxt(headerless, np.column_stack([T_DEMO[::20], Q_DEMO[::20]]), delimiter=",")
  demo = dmp.load_demo(headerless)
  assert demo.q.shape == (51, 3)
  unknown = tmp_path / "unknown.csv"
  unknown.write_text("t,q0,foo\n0,0,0\n1,1,1\n")
  with pytest.raises(ValueError, match="unknown column 'foo'"):
    dmp.load_demo(unknown)
  no_t = tmp_path / "no_t.csv"
  no_t.write_text("time,q0\n0,0\n1,1\n")
  with pytest.raises(ValueError, match="no column .t."):
    dmp.load_demo(no_t)
  gap = tmp_path / "gap.csv"
  gap.write_text("t,q0,q2\n0,0,0\n1,1,1\n")
  with pytest.raises(ValueError, match="numbered 0..n-1"):
    dmp.load_demo(gap)
  bad_t = tmp_path / "bad_t.csv"
  bad_t.write_text("t,q0\n0,0\n0,1\n")
  with pytest.raises(ValueError, match="strictly increasing"):
    dmp.load_demo(bad_t)
  npz = tmp_path / "no_q.npz"
  np.savez(npz, t=T_DEMO)
  with pytest.raises(ValueError, match="no array 'q'"):
    dmp.load_demo(npz)
  with pytest.raises(ValueError, match="extension '.txt'"):
    dmp.load_demo(tmp_path / "demo.txt")
  with pytest.raises(ValueError, match="extension '.json'"):
    dmp.save_demo(tmp_path / "demo.json", T_DEMO, Q_DEMO)
