"""iLQR, the box QP, fitted linear models and exact linearization of the arm.

References: the finite-horizon discrete Riccati recursion (NumPy), an exhaustive active-set
enumeration of small box-constrained QPs (NumPy), a known linear system for the fit, `jax.jacfwd`
through the fused simulator for the arm's models, and TASK_SPEC's success test.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.control import ilqr

TOL = 1e-6


def _lqr_problem(seed=0, n=3, m=2, T=12):
  r = np.random.default_rng(seed)
  A = np.eye(n) + 0.1 * r.standard_normal((n, n))
  B = r.standard_normal((n, m))
  Q = np.diag(r.uniform(0.5, 2.0, n))
  R = np.diag(r.uniform(0.1, 1.0, m))
  Qf = 10.0 * np.eye(n)
  x0 = r.standard_normal(n)
  return A, B, Q, R, Qf, x0, T


def _riccati(A, B, Q, R, Qf, x0, T):
  """Finite-horizon discrete LQR: P_T = Qf, K_t = (R + B'PB)^-1 B'PA, P = Q + A'P(A - BK)."""
  P = Qf
  gains = []
  for _ in range(T):
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    P = Q + A.T @ P @ (A - B @ K)
    gains.append(K)
  gains = gains[::-1]
  x, us = x0, []
  for K in gains:
    us.append(-K @ x)
    x = A @ x + B @ us[-1]
  return np.array(us), np.array(gains)


def _tight():
  return ilqr.ILQRConfig(max_iterations=60, tolerance=1e-14, grad_tolerance=1e-10)


def test_ilqr_equals_finite_horizon_lqr():
  A, B, Q, R, Qf, x0, T = _lqr_problem()
  u_ref, K_ref = _riccati(A, B, Q, R, Qf, x0, T)
  with jax.enable_x64(True):
    n, m = B.shape
    cost = ilqr.quadratic_cost(np.zeros(n), np.zeros(m), Q, R, Qf)
    f = lambda x, u, t: jnp.asarray(A) @ x + jnp.asarray(B) @ u
    inf = np.full(m, np.inf)
    res = jax.jit(lambda x0: ilqr.ilqr(f, cost, x0, np.zeros((T, m)), (-inf, inf), _tight()))(x0)
    assert bool(res.converged)
    np.testing.assert_allclose(np.asarray(res.u), u_ref, atol=TOL)
    # The controller's feedback is the Riccati gain: u = -K_riccati x.
    np.testing.assert_allclose(np.asarray(res.controller.K), -K_ref, atol=TOL)
    np.testing.assert_allclose(np.asarray(res.controller.k), 0.0, atol=TOL)


def _stacked_qp(A, B, Q, R, Qf, x0, T):
  """The control-limited linear-quadratic problem as one QP in U = [u_0; ...; u_{T-1}]:
  x_t = A^t x0 + sum_{s<t} A^{t-1-s} B u_s, so J(U) = 1/2 U'HU + g'U + const."""
  n, m = B.shape
  G = np.zeros(((T + 1) * n, T * m))  # x = F x0 + G U
  F = np.zeros(((T + 1) * n, n))
  for t in range(T + 1):
    F[t * n:(t + 1) * n] = np.linalg.matrix_power(A, t)
    for s in range(t):
      G[t * n:(t + 1) * n, s * m:(s + 1) * m] = np.linalg.matrix_power(A, t - 1 - s) @ B
  W = np.zeros(((T + 1) * n, (T + 1) * n))
  for t in range(T):
    W[t * n:(t + 1) * n, t * n:(t + 1) * n] = Q
  W[T * n:, T * n:] = Qf
  Rb = np.kron(np.eye(T), R)
  H = G.T @ W @ G + Rb
  g = G.T @ W @ F @ x0
  return H, g


def _enumerate_box_qp(H, g, lo, hi):
  """Exact minimizer of 1/2 x'Hx + g'x on a box: every assignment of each variable to its lower
  bound, its upper bound or free; the free ones solve the reduced equations; the best feasible
  candidate is the minimum (H positive definite, so the KKT point is unique)."""
  d = g.shape[0]
  best, best_x = np.inf, None
  for pattern in itertools.product((0, 1, 2), repeat=d):
    x = np.where(np.array(pattern) == 0, lo, hi).astype(float)
    free = np.array(pattern) == 2
    if free.any():
      fixed = ~free
      rhs = -(g[free] + H[np.ix_(free, fixed)] @ x[fixed])
      x[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
      if np.any(x[free] < lo[free] - 1e-12) or np.any(x[free] > hi[free] + 1e-12):
        continue
    v = 0.5 * x @ H @ x + g @ x
    if v < best:
      best, best_x = v, x
  return best_x


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_qp_matches_enumeration(seed):
  r = np.random.default_rng(seed)
  d = 4
  L = r.standard_normal((d, d))
  H = L @ L.T + 0.5 * np.eye(d)
  g = 3.0 * r.standard_normal(d)
  lo, hi = -np.full(d, 0.5), np.full(d, 0.7)
  x_ref = _enumerate_box_qp(H, g, lo, hi)
  with jax.enable_x64(True):
    res = ilqr.box_qp(jnp.asarray(H), jnp.asarray(g), jnp.asarray(lo), jnp.asarray(hi),
                      jnp.zeros(d))
  np.testing.assert_allclose(np.asarray(res.x), x_ref, atol=1e-9)
  at_bound = (np.isclose(x_ref, lo) | np.isclose(x_ref, hi))
  np.testing.assert_array_equal(np.asarray(res.free), ~at_bound)


def test_ilqr_with_box_limits_equals_brute_force():
  # A 1-D input over 3 steps on a 2-state system, with limits that bind on some steps only.
  A = np.array([[1.0, 0.1], [0.0, 1.0]])
  B = np.array([[0.0], [0.1]])
  Q, R, Qf = np.diag([1.0, 0.1]), np.array([[0.01]]), np.diag([100.0, 10.0])
  x0, T = np.array([1.0, 0.0]), 3
  lo, hi = np.array([-30.0]), np.array([20.0])  # unconstrained optimum [-32.5, -0.76, 30.2]
  H, g = _stacked_qp(A, B, Q, R, Qf, x0, T)
  u_ref = _enumerate_box_qp(H, g, np.tile(lo, T), np.tile(hi, T))
  u_free = np.linalg.solve(H, -g)
  assert np.any(u_free < lo[0]) or np.any(u_free > hi[0]), "the limits must bind"
  bound = np.isclose(u_ref, lo[0]) | np.isclose(u_ref, hi[0])
  assert bound.any() and not bound.all(), u_ref
  # And a dense grid over the three inputs agrees to its resolution.
  grid = np.linspace(lo[0], hi[0], 241)
  U = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, T)
  J = 0.5 * np.einsum("ki,ij,kj->k", U, H, U) + U @ g
  np.testing.assert_allclose(U[np.argmin(J)], u_ref, atol=grid[1] - grid[0])
  with jax.enable_x64(True):
    cost = ilqr.quadratic_cost(np.zeros(2), np.zeros(1), Q, R, Qf)
    f = lambda x, u, t: jnp.asarray(A) @ x + jnp.asarray(B) @ u
    res = jax.jit(lambda x0: ilqr.ilqr(f, cost, x0, np.zeros((T, 1)), (lo, hi), _tight()))(x0)
    np.testing.assert_allclose(np.asarray(res.u)[:, 0], u_ref, atol=TOL)
    # Clamped steps get no feedback (Tassa et al. eq. 12); free ones do.
    K = np.asarray(res.controller.K)[:, 0]
    np.testing.assert_allclose(K[bound], 0.0, atol=1e-12)
    assert np.all(np.abs(K[~bound]).sum(-1) > 1e-3)


def test_ilqr_nonlinear_pendulum_descends_and_respects_limits():
  # A torque-limited pendulum swing-up toward upright: nonlinear, so several iterations.
  dt = 0.05

  def f(x, u, t):
    th, om = x
    om1 = om + dt * (9.81 * jnp.sin(th) + u[0] - 0.1 * om)
    return jnp.stack([th + dt * om1, om1])

  T = 60
  cost = ilqr.quadratic_cost(np.zeros(2), np.zeros(1), np.diag([0.1, 0.01]), np.array([[1e-3]]),
                             np.diag([100.0, 10.0]))
  lim = (np.array([-6.0]), np.array([6.0]))
  with jax.enable_x64(True):
    x0 = jnp.array([np.pi - 0.1, 0.0])
    u0 = jnp.zeros((T, 1))
    res = jax.jit(lambda: ilqr.ilqr(f, cost, x0, u0, lim))()
    J0 = ilqr.trajectory_cost(cost, ilqr.rollout(f, x0, u0), u0)
    # Swung up against a limit of 0.6 g (bang-bang, then a linear phase): upright at the end.
    assert bool(res.converged)
    assert float(res.cost) < 0.05 * float(J0)
    assert np.max(np.abs(np.asarray(res.x[-1]))) < 0.02
    assert np.all(np.abs(np.asarray(res.u)) <= 6.0 + 1e-12)
    assert np.max(np.abs(np.asarray(res.u))) > 5.9  # the limit is active: a real constraint
    np.testing.assert_allclose(np.asarray(ilqr.rollout(f, x0, res.u)), np.asarray(res.x),
                               atol=1e-12)
    # The returned controller reproduces the trajectory from its own start.
    xs = [x0]
    for t in range(T):
      u = ilqr.controller_action(res.controller.replace(k=0 * res.controller.k), xs[-1], t, *lim)
      xs.append(f(xs[-1], u, t))
    np.testing.assert_allclose(np.stack(xs), np.asarray(res.x), atol=1e-9)


def test_config_validation():
  with pytest.raises(ValueError, match="max_iterations"):
    ilqr.ILQRConfig(max_iterations=0)
  with pytest.raises(ValueError, match="mu_factor"):
    ilqr.ILQRConfig(mu_factor=1.0)
  with pytest.raises(ValueError, match="min_reduction_ratio"):
    ilqr.ILQRConfig(min_reduction_ratio=1.5)


# ------------------------------------------------------------------------ fitted linear models
from sea_jax.control import linear_models  # noqa: E402


def _linear_data(A, B, c, N, noise, seed):
  """Rollouts of x_{t+1} = A_t x_t + B_t u_t + c_t + noise, with exploring inputs."""
  r = np.random.default_rng(seed)
  T, n, m = B.shape
  x = np.zeros((N, T + 1, n))
  x[:, 0] = r.standard_normal((N, n))
  u = r.standard_normal((N, T, m))
  for t in range(T):
    x[:, t + 1] = (x[:, t] @ A[t].T + u[:, t] @ B[t].T + c[t]
                   + noise * r.standard_normal((N, n)))
  return x, u


def test_fit_recovers_time_varying_linear_system():
  r = np.random.default_rng(3)
  T, n, m, N, noise = 6, 4, 2, 4000, 0.01
  A = np.eye(n) + 0.2 * r.standard_normal((T, n, n))
  B = r.standard_normal((T, n, m))
  c = 5.0 * r.standard_normal((T, n))  # large offsets: the intercept matters
  x, u = _linear_data(A, B, c, N, noise, seed=4)
  x, u = x.astype(np.float32), u.astype(np.float32)
  fit = jax.jit(linear_models.fit_linear_dynamics)(x, u, prior_strength=0.0)
  # Standard error of each coefficient ~ noise / sqrt(N) / std(regressor) ~ 2e-4.
  np.testing.assert_allclose(np.asarray(fit.A), A, atol=2e-3)
  np.testing.assert_allclose(np.asarray(fit.B), B, atol=2e-3)
  np.testing.assert_allclose(np.asarray(fit.c), c, atol=1e-2)
  np.testing.assert_allclose(np.asarray(fit.cov), noise**2 * np.broadcast_to(np.eye(n), (T, n, n)),
                             atol=0.4 * noise**2)
  pred = linear_models.predict(fit, x, u)
  assert np.sqrt(np.mean((np.asarray(pred) - x[:, 1:])**2)) < 1.2 * noise
  # The default prior (one pseudo-sample of the pooled fit against 4000 rollouts) barely biases
  # the means; it widens the covariance by its share of the pooled fit's misfit (this system's
  # steps are unrelated, so the pooled fit is poor).
  fit1 = linear_models.fit_linear_dynamics(x, u)
  np.testing.assert_allclose(np.asarray(fit1.A), A, atol=5e-3)
  np.testing.assert_allclose(np.asarray(fit1.B), B, atol=5e-3)
  assert np.all(np.diagonal(np.asarray(fit1.cov), axis1=1, axis2=2) >= 0.5 * noise**2)


def test_fit_prior_makes_small_batches_usable():
  # Fewer rollouts per step (3) than unknowns per row (n + m + 1 = 7): per-step least squares is
  # underdetermined; the pooled prior (a time-invariant system here) recovers A and B.
  r = np.random.default_rng(5)
  T, n, m, N = 200, 4, 2, 3
  A1 = np.eye(n) + 0.2 * r.standard_normal((n, n))
  B1 = r.standard_normal((n, m))
  A, B = np.broadcast_to(A1, (T, n, n)), np.broadcast_to(B1, (T, n, m))
  c = np.broadcast_to(r.standard_normal(n), (T, n))
  x, u = _linear_data(A, B, c, N, 0.01, seed=6)
  err = lambda fit: np.max(np.abs(np.asarray(fit.A) - A))
  with_prior = linear_models.fit_linear_dynamics(x, u, prior_strength=20.0)
  without = linear_models.fit_linear_dynamics(x, u, prior_strength=0.0)
  assert err(with_prior) < 0.02
  assert err(without) > 0.1


# ------------------------------------------------------------------------ the arm
from sea_jax.envs import env as env_lib  # noqa: E402
from sea_jax.envs import evaluation, model_based  # noqa: E402


def test_fitted_arm_model_predicts_like_exact_jacobians():
  # Around the nominal of one reach episode (1 s), 512 rollouts with 2 Nm action noise: the
  # fitted model's one-step prediction error on 64 fresh rollouts is that of the exact
  # linearization (jax.jacfwd through the fused step), both far below the motion itself.
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", action_mode="torque", episode_length=100))
  step = model_based.make_step_fn(env)

  def run(key):
    state = env.reset(key)
    q_ref = model_based.quintic_reference(env, state.info["start"], state.info["goal"], 1.5)
    x_ref, u_ref = model_based.reference_from_links(env, q_ref)
    x0 = model_based.arm_state(env, state.pipeline_state)
    pd = model_based.initial_controller(env, x_ref, u_ref)
    # One batch (one traced rollout loop): the PD's noise-free nominal, 512 rollouts to fit,
    # 64 fresh ones to test on, all with the same PD feedback around the reference.
    noise = jnp.concatenate([jnp.zeros(1), jnp.full(512 + 64, 0.02)])
    xa, ua = model_based.collect_rollouts(step, pd, x0, noise, 1 + 512 + 64, key)
    xn, un = xa[:1], ua[:1]
    xs, us, xh, uh = xa[1:513], ua[1:513], xa[513:], ua[513:]
    fit = linear_models.fit_linear_dynamics(xs, us)
    A, B = ilqr.exact_linearization(lambda x, u, t: step(x, u))(xn[0], un[0], None, None)
    exact = (xn[0, 1:] + jnp.einsum("tij,ntj->nti", A, xh[:, :-1] - xn[0, :-1])
             + jnp.einsum("tij,ntj->nti", B, uh - un[0]))
    rms = lambda e: jnp.sqrt(jnp.mean(e**2, axis=(0, 1)))
    truth = xh[:, 1:]
    return (rms(linear_models.predict(fit, xh, uh) - truth), rms(exact - truth),
            rms(xn[0, 1:] - truth), jnp.max(jnp.abs(fit.B - B)) / jnp.max(jnp.abs(B)))

  fit_err, exact_err, spread, b_err = map(np.asarray, jax.jit(run)(evaluation.evaluation_keys(1)[0]))
  # Per state component [q, theta, q', theta']: measured fit 1e-7..3e-5, exact 7e-8..2.4e-5,
  # spread of the rollouts about the nominal 2e-3..4e-2.
  assert np.all(fit_err < 2.0 * exact_err + 1e-5), (fit_err, exact_err)
  assert np.all(fit_err < 1e-2 * spread), (fit_err, spread)
  assert b_err < 1e-2, b_err  # measured 6e-4


def test_ilqr_with_exact_jacobians_solves_nominal_reach():
  # TASK_SPEC's success test on 3 reach episodes in torque mode, no learning: one iLQR from the
  # episode's start, executed as its time-varying linear controller.
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", action_mode="torque"))
  planner = model_based.make_planner(env)
  planned = model_based.PlanningWrapper(env, planner)
  policy = evaluation.state_policy(model_based.make_ilqr_policy(env))
  result = jax.jit(lambda: evaluation.evaluate(planned, policy, num_episodes=3))()
  assert bool(np.all(result.success)), result.summary()
  assert float(np.median(result.final_error)) < 1e-3, result.summary()  # measured ~5e-6
