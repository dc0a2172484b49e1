"""Control-limited iterative LQR (iLQR) as pure, jittable, vmappable JAX.

The problem, for a horizon of `T` steps, states `x [n]` and controls `u [m]`:

    minimize_u   sum_{t<T} l(x_t, u_t, t) + l_f(x_T)
    subject to   x_{t+1} = f(x_t, u_t, t),   x_0 given,   lower <= u_t <= upper.

`f` is any function `f(x, u, t) -> x'`: the simulator (`sea_jax.envs.model_based.make_step_fn`),
a fitted time-varying linear model (`sea_jax.control.linear_models.linear_dynamics_fn`) or a test
system; `l` and `l_f` are any twice-differentiable functions (`jax.hessian`), e.g. `quadratic_cost`.

Each iteration (Tassa, Mansard and Todorov, "Control-limited differential dynamic programming",
ICRA 2014; their `iLQG.m` is the reference for the schedule):

1. Linearize along the nominal `(x_bar, u_bar)`: `A_t = df/dx`, `B_t = df/du` (by default
   `jax.jacfwd` of `f`; a `linearize` function can supply fitted ones instead) and the cost's
   gradients and Hessians.
2. Backward pass (a `lax.scan` from `T - 1` down to 0) of the Riccati recursion with
   Levenberg-Marquardt regularization `mu` of the value Hessian (Tassa et al. eq. 10):

       Q_x  = l_x + A^T V_x'                      Q_u  = l_u + B^T V_x'
       Q_xx = l_xx + A^T V_xx' A                  Q_uu = l_uu + B^T (V_xx' + mu I) B
       Q_ux = l_ux + B^T (V_xx' + mu I) A

   The open-loop step is the box-constrained QP (eq. 11)

       k = argmin_{lower - u_bar <= du <= upper - u_bar}  1/2 du^T Q_uu du + Q_u^T du,

   solved by a projected-Newton method (`box_qp`, Tassa's `boxQP`), and the feedback gain is the
   unconstrained one on the free controls and zero on the clamped ones (eq. 12):
   `K_free = -Q_uu,ff^-1 Q_ux,f`, `K_clamped = 0`. The value function then follows as
   `V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k`, `V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K`
   (with the unregularized `Q_uu`, `Q_ux`). A non-positive-definite `Q_uu` fails the pass.
3. Forward pass: the new controls `u_t = clip(u_bar_t + alpha k_t + K_t (x_t - x_bar_t))` rolled
   through `f` for every step size `alpha` of the line search (`10^linspace(0, -3, n)`), in
   parallel (`vmap`); the largest `alpha` whose actual cost reduction is at least
   `min_reduction_ratio` of the expected one `-(alpha dV_1 + alpha^2 dV_2)` is taken.
4. Regularization schedule: `mu` shrinks (by a growing factor) after an accepted step and grows
   after a failed backward pass or line search; the run stops when the relative step
   `mean_t max_i |k_ti| / (|u_ti| + 1)` is below `grad_tolerance` (with `mu < 1e-5`), when the cost
   improvement is below `tolerance`, when `mu` exceeds `mu_max`, or after `max_iterations`.

The output is a time-varying linear controller `u_t = u_bar_t + k_t + K_t (x_t - x_bar_t)`
(`LinearController`, applied by `controller_action`), from a final backward pass at the optimized
trajectory, so `K` is the feedback of the trajectory it is returned with.

Everything is pure and un-jitted; `jax.jit` (and `jax.vmap`, e.g. over start states) at the call
site. Settings are a frozen `ILQRConfig`, validated on the host.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.typing import ArrayLike

from sea_jax.sim import batching, validate


class DynamicsFn(Protocol):
  def __call__(self, x: jax.Array, u: jax.Array, t: jax.Array) -> jax.Array:
    """`x [n], u [m], t [] (int) -> x_next [n]`."""


class LinearizeFn(Protocol):
  def __call__(self, x: jax.Array, u: jax.Array, gains: jax.Array,
               rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`x [T+1, n], u [T, m], gains K [T, m, n], rng -> (A [T, n, n], B [T, n, m])`.

    The nominal trajectory and the current feedback gains (a fitted model can use them to
    collect stabilized rollouts around the nominal); `rng` is fresh for every call.
    """


class Cost(NamedTuple):
  """A trajectory cost: `sum_t running(x_t, u_t, t) + final(x_T)`."""

  running: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # (x [n], u [m], t []) -> []
  final: Callable[[jax.Array], jax.Array]  # (x [n]) -> []


@dataclasses.dataclass(frozen=True)
class ILQRConfig:
  """Static settings of `ilqr` (Tassa et al. 2014's `iLQG.m` defaults where they exist)."""

  max_iterations: int = 100
  """Iterations (one backward pass and, if it succeeds, one forward line search each)."""
  line_search_steps: int = 11
  """Step sizes tried in parallel by the forward pass: `alpha = 10^linspace(0, -3, n)`."""
  tolerance: float = 1e-7
  """Stop when an accepted step lowers the cost by less than `tolerance * (1 + |cost|)`."""
  grad_tolerance: float = 1e-4
  """Stop when `mean_t max_i |k_ti| / (|u_ti| + 1)` is below this (and `mu < 1e-5`)."""
  mu_init: float = 1.0
  """Initial Levenberg-Marquardt regularization of the value Hessian."""
  mu_factor: float = 1.6
  """Base factor of the regularization schedule."""
  mu_min: float = 1e-6
  """Below this `mu` is set to 0."""
  mu_max: float = 1e10
  """Above this the run stops (no descent found)."""
  min_reduction_ratio: float = 0.0
  """Accept a step whose actual/expected cost reduction exceeds this."""
  box_qp_iterations: int = 50
  """Projected-Newton iterations of the box QP at each time step."""

  def __post_init__(self):
    for name in ("max_iterations", "line_search_steps", "box_qp_iterations"):
      validate.integer(name, getattr(self, name), low=1)
    for name in ("tolerance", "grad_tolerance", "mu_min", "mu_max"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    validate.real("mu_init", self.mu_init, low=0)
    validate.real("mu_factor", self.mu_factor, low=1, low_open=True)
    if not self.mu_max > self.mu_min:
      raise ValueError(f"mu_max: got {self.mu_max!r}, must be > mu_min ({self.mu_min!r})")
    validate.real("min_reduction_ratio", self.min_reduction_ratio, low=0, high=1, high_open=True)


@struct.dataclass
class LinearController:
  """A time-varying linear controller `u_t = u_bar_t + k_t + K_t (x_t - x_bar_t)`.

  Attributes:
    x_bar: `[T+1, n]` nominal states.
    u_bar: `[T, m]` nominal controls.
    k: `[T, m]` feed-forward corrections (near 0 at convergence).
    K: `[T, m, n]` feedback gains.
  """

  x_bar: jax.Array
  u_bar: jax.Array
  k: jax.Array
  K: jax.Array


def controller_action(controller: LinearController, x: ArrayLike, t: ArrayLike,
                      lower: ArrayLike, upper: ArrayLike) -> jax.Array:
  """`clip(u_bar_t + k_t + K_t (x - x_bar_t), lower, upper)`, `[m]`.

  Args:
    controller: the controller.
    x: `[n]` current state.
    t: `[]` integer time step, clipped to `[0, T - 1]` (so the last gain holds after the horizon).
    lower, upper: `[m]` control limits.
  """
  T = controller.u_bar.shape[0]
  t = jnp.clip(t, 0, T - 1)
  u = controller.u_bar[t] + controller.k[t] + controller.K[t] @ (x - controller.x_bar[t])
  return jnp.clip(u, lower, upper)


@struct.dataclass
class ILQRResult:
  """Outcome of `ilqr`.

  Attributes:
    x: `[T+1, n]` optimized state trajectory (a rollout of `u` through the dynamics).
    u: `[T, m]` optimized controls.
    controller: the time-varying linear controller around `(x, u)`.
    cost: `[]` total cost of `(x, u)`.
    iterations: `[]` iterations run.
    converged: `[]` bool, stopped by `tolerance` or `grad_tolerance` (not by `max_iterations` or
      `mu_max`).
    mu: `[]` final regularization.
    linearizations: `[]` calls of the linearization (for counting a fitted model's rollouts).
    forward_passes: `[]` line searches run (each `line_search_steps` rollouts of the dynamics).
  """

  x: jax.Array
  u: jax.Array
  controller: LinearController
  cost: jax.Array
  iterations: jax.Array
  converged: jax.Array
  mu: jax.Array
  linearizations: jax.Array
  forward_passes: jax.Array


# ------------------------------------------------------------------------------------------ costs
def quadratic_cost(x_ref: ArrayLike, u_ref: ArrayLike, Q: ArrayLike, R: ArrayLike,
                   Q_final: ArrayLike) -> Cost:
  """Tracking cost `1/2 |x_t - x_ref_t|_Q^2 + 1/2 |u_t - u_ref_t|_R^2`, final `1/2 |x_T - x_ref_T|_Qf^2`.

  With a constant `x_ref` it regulates to a goal; with a reference trajectory (e.g. a DMP's
  rollout) it tracks it.

  Args:
    x_ref: `[T+1, n]` (or `[n]`, the same at every step) reference states.
    u_ref: `[T, m]` (or `[m]`) reference controls.
    Q: `[n, n]` or `[T, n, n]` state weights (symmetric, positive semi-definite).
    R: `[m, m]` or `[T, m, m]` control weights (symmetric, positive definite).
    Q_final: `[n, n]` final state weight.
  """
  x_ref, u_ref = jnp.asarray(x_ref), jnp.asarray(u_ref)
  Q, R, Q_final = jnp.asarray(Q), jnp.asarray(R), jnp.asarray(Q_final)
  at = lambda a, t, nd: a[t] if a.ndim > nd else a

  def running(x, u, t):
    dx, du = x - at(x_ref, t, 1), u - at(u_ref, t, 1)
    return 0.5 * dx @ at(Q, t, 2) @ dx + 0.5 * du @ at(R, t, 2) @ du

  def final(x):
    dx = x - (x_ref[-1] if x_ref.ndim > 1 else x_ref)
    return 0.5 * dx @ Q_final @ dx

  return Cost(running=running, final=final)


def trajectory_cost(cost: Cost, x: jax.Array, u: jax.Array) -> jax.Array:
  """`sum_t cost.running(x_t, u_t, t) + cost.final(x_T)` for `x [T+1, n]`, `u [T, m]`."""
  t = jnp.arange(u.shape[0])
  return jnp.sum(jax.vmap(cost.running)(x[:-1], u, t)) + cost.final(x[-1])


def rollout(dynamics: DynamicsFn, x0: jax.Array, u: jax.Array) -> jax.Array:
  """Open-loop states `[T+1, n]` of `x_{t+1} = f(x_t, u_t, t)` (a `lax.scan`)."""

  def body(x, inp):
    ut, t = inp
    x1 = dynamics(x, ut, t)
    return x1, x1

  _, xs = jax.lax.scan(body, x0, (u, jnp.arange(u.shape[0])))
  return jnp.concatenate([x0[None], xs])


def exact_linearization(dynamics: DynamicsFn) -> LinearizeFn:
  """`A_t, B_t` by `jax.jacfwd` of `dynamics` along the nominal (the gains and rng are unused)."""
  jac = jax.jacfwd(dynamics, argnums=(0, 1))

  def linearize(x, u, gains, rng):
    del gains, rng
    return jax.vmap(jac)(x[:-1], u, jnp.arange(u.shape[0]))

  return linearize


# ------------------------------------------------------------------------------------------ box QP
class BoxQPResult(NamedTuple):
  """Solution of `box_qp`."""

  x: jax.Array  # [m] minimizer
  free: jax.Array  # [m] bool: not clamped at a bound by the gradient at x
  iterations: jax.Array  # []


def box_qp(H: jax.Array, g: jax.Array, lower: jax.Array, upper: jax.Array, x0: jax.Array,
           max_iterations: int = 50, grad_tolerance: float = 1e-8,
           armijo: float = 0.1, step_decrease: float = 0.6,
           line_search_steps: int = 30) -> BoxQPResult:
  """`argmin_{lower <= x <= upper} 1/2 x^T H x + g^T x` by projected Newton (Tassa et al. 2014, Alg. 3).

  Each iteration: the clamped set is the variables at a bound whose gradient pushes outward;
  the Newton step over the free variables (the clamped ones held) is projected onto the box and
  shortened (by `step_decrease`, all candidates at once) until the Armijo condition
  `value(x_new) - value(x) < armijo * step * grad^T search` holds. It stops when every variable
  is clamped, the free gradient norm is below `grad_tolerance`, the search direction is not a
  descent direction, no step passes the Armijo test, or after `max_iterations`.

  Args:
    H: `[m, m]` symmetric positive-definite Hessian.
    g: `[m]` gradient.
    lower, upper: `[m]` bounds (`lower <= upper`).
    x0: `[m]` warm start (clipped into the box).
    max_iterations: iterations (static).
    grad_tolerance: free-gradient norm to stop at.
    armijo: sufficient-decrease fraction.
    step_decrease: step shrinking factor of the projected line search.
    line_search_steps: candidate steps `step_decrease^i`, `i < line_search_steps` (static).

  Returns:
    `BoxQPResult`; `free` is evaluated at the returned `x`, so the feedback gain of the
    constrained problem is `-H_ff^-1 Q_ux,f` on the free rows.
  """
  m = g.shape[0]
  eye = jnp.eye(m, dtype=H.dtype)
  steps = step_decrease ** jnp.arange(line_search_steps, dtype=H.dtype)
  value = lambda x: g @ x + 0.5 * x @ H @ x

  def clamped_at(x, grad):
    return ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))

  def body(carry):
    x, val, it, _ = carry
    grad = g + H @ x
    clamped = clamped_at(x, grad)
    free = ~clamped
    # Newton point of the free variables with the clamped ones held at their bounds.
    H_free = jnp.where(free[:, None] & free[None, :], H, eye)
    grad_clamped = g + H @ jnp.where(clamped, x, 0.0)
    newton = -jnp.linalg.solve(H_free, jnp.where(free, grad_clamped, 0.0))
    search = jnp.where(free, newton - x, 0.0)
    slope = search @ grad
    stop = (jnp.all(clamped) | (jnp.linalg.norm(jnp.where(free, grad, 0.0)) < grad_tolerance)
            | ~(slope < 0))
    cand = jnp.clip(x + steps[:, None] * search, lower, upper)
    vals = jax.vmap(value)(cand)
    ok = (vals - val) < armijo * steps * slope
    found = jnp.any(ok)
    i = jnp.argmax(ok)
    take = ~stop & found
    x = jnp.where(take, cand[i], x)
    val = jnp.where(take, vals[i], val)
    return x, val, it + 1, ~take

  def cond(carry):
    _, _, it, done = carry
    return (~done) & (it < max_iterations)

  x = jnp.clip(x0, lower, upper)
  x, _, it, _ = jax.lax.while_loop(cond, body, (x, value(x), jnp.zeros((), jnp.int32),
                                                jnp.zeros((), bool)))
  free = ~clamped_at(x, g + H @ x)
  return BoxQPResult(x=x, free=free, iterations=it)


# ------------------------------------------------------------------------------------------ iLQR
class _Derivatives(NamedTuple):
  A: jax.Array  # [T, n, n]
  B: jax.Array  # [T, n, m]
  lx: jax.Array  # [T, n]
  lu: jax.Array  # [T, m]
  lxx: jax.Array  # [T, n, n]
  luu: jax.Array  # [T, m, m]
  lux: jax.Array  # [T, m, n]
  fx: jax.Array  # [n]  final cost gradient
  fxx: jax.Array  # [n, n]


class _Backward(NamedTuple):
  k: jax.Array  # [T, m]
  K: jax.Array  # [T, m, n]
  dV: jax.Array  # [2]: sum k^T Q_u, sum 1/2 k^T Q_uu k
  ok: jax.Array  # [] every Q_uu positive definite


def _cost_derivatives(cost: Cost, x: jax.Array, u: jax.Array):
  t = jnp.arange(u.shape[0])
  lx, lu = jax.vmap(jax.grad(cost.running, argnums=(0, 1)))(x[:-1], u, t)
  (lxx, lxu), (_, luu) = jax.vmap(jax.hessian(cost.running, argnums=(0, 1)))(x[:-1], u, t)
  fx = jax.grad(cost.final)(x[-1])
  fxx = jax.hessian(cost.final)(x[-1])
  return lx, lu, lxx, luu, jnp.swapaxes(lxu, -1, -2), fx, fxx


def _backward_pass(d: _Derivatives, u: jax.Array, mu: jax.Array, lower: jax.Array,
                   upper: jax.Array, qp_iterations: int) -> _Backward:
  n = d.fx.shape[0]
  m = u.shape[-1]
  eye_n = jnp.eye(n, dtype=d.fxx.dtype)
  eye_m = jnp.eye(m, dtype=d.fxx.dtype)

  def step(carry, inp):
    Vx, Vxx, k_next, ok = carry
    A, B, lx, lu, lxx, luu, lux, ut = inp
    Qx = lx + A.T @ Vx
    Qu = lu + B.T @ Vx
    Qxx = lxx + A.T @ Vxx @ A
    Qux = lux + B.T @ Vxx @ A
    Quu = luu + B.T @ Vxx @ B
    Vreg = Vxx + mu * eye_n
    Qux_r = lux + B.T @ Vreg @ A
    Quu_r = luu + B.T @ Vreg @ B
    Quu_r = 0.5 * (Quu_r + Quu_r.T)
    pd = jnp.min(jnp.linalg.eigvalsh(Quu_r)) > 0
    # A failed step's values are never used (the whole pass is rejected); keep them finite.
    Quu_safe = jnp.where(pd, Quu_r, eye_m)
    qp = box_qp(Quu_safe, Qu, lower - ut, upper - ut, k_next, qp_iterations)
    k = qp.x
    H_free = jnp.where(qp.free[:, None] & qp.free[None, :], Quu_safe, eye_m)
    K = -jnp.linalg.solve(H_free, jnp.where(qp.free[:, None], Qux_r, 0.0))
    dV = jnp.stack([k @ Qu, 0.5 * k @ Quu @ k])
    Vx = Qx + K.T @ Quu @ k + K.T @ Qu + Qux.T @ k
    Vxx = Qxx + K.T @ Quu @ K + K.T @ Qux + Qux.T @ K
    Vxx = 0.5 * (Vxx + Vxx.T)
    ok = ok & pd & jnp.all(jnp.isfinite(Vxx)) & jnp.all(jnp.isfinite(k))
    return (Vx, Vxx, k, ok), (k, K, dV)

  init = (d.fx, d.fxx, jnp.zeros(m, u.dtype), jnp.ones((), bool))
  (_, _, _, ok), (k, K, dV) = jax.lax.scan(
      step, init, (d.A, d.B, d.lx, d.lu, d.lxx, d.luu, d.lux, u), reverse=True)
  return _Backward(k=k, K=K, dV=jnp.sum(dV, axis=0), ok=ok)


def _forward_pass(dynamics, cost, x0, x_bar, u_bar, k, K, alpha, lower, upper):
  def body(x, inp):
    xb, ub, kt, Kt, t = inp
    u = jnp.clip(ub + alpha * kt + Kt @ (x - xb), lower, upper)
    x1 = dynamics(x, u, t)
    return x1, (x1, u)

  T = u_bar.shape[0]
  # Batched with `alpha` (the line search's vmap) from the start: one batching of the body.
  _, (xs, us) = jax.lax.scan(body, batching.batched_like(x0, alpha),
                             (x_bar[:-1], u_bar, k, K, jnp.arange(T)))
  x = jnp.concatenate([x0[None], xs])
  return x, us, trajectory_cost(cost, x, us)


class _State(NamedTuple):
  x: jax.Array
  u: jax.Array
  cost: jax.Array
  deriv: _Derivatives
  fresh: jax.Array  # deriv is the linearization at (x, u)
  mu: jax.Array
  dmu: jax.Array
  iteration: jax.Array
  done: jax.Array
  converged: jax.Array
  gains: jax.Array  # [T, m, n] gains of the last successful backward pass
  rng: jax.Array
  linearizations: jax.Array
  forward_passes: jax.Array


def ilqr(dynamics: DynamicsFn, cost: Cost, x0: ArrayLike,
         init: ArrayLike | LinearController, limits: tuple[ArrayLike, ArrayLike],
         config: Optional[ILQRConfig] = None, *, linearize: Optional[LinearizeFn] = None,
         rng: Optional[jax.Array] = None) -> ILQRResult:
  """Control-limited iLQR from `x0` (see the module docstring).

  Args:
    dynamics: `f(x [n], u [m], t []) -> x' [n]`, used by the forward passes (and, by default,
      differentiated for `A_t, B_t`).
    cost: running and final cost (`quadratic_cost` or any twice-differentiable pair).
    x0: `[n]` start state.
    init: the initial nominal: `[T, m]` controls (rolled out open loop), or a `LinearController`
      (rolled out in closed loop from `x0`, e.g. a PD around a reference, which keeps the first
      nominal of an unstable system near the reference; its `K` is also the first `gains` given
      to `linearize`).
    limits: `(lower, upper)`, each `[m]` (use `+-inf` for an unconstrained control).
    config: settings; `ILQRConfig()` if None.
    linearize: `linearize(x [T+1, n], u [T, m], K [T, m, n], rng) -> (A, B)`; None:
      `exact_linearization(dynamics)`. Fitted models plug in here (e.g. rollouts of the current
      controller plus noise, fitted by `linear_models.fit_linear_dynamics`).
    rng: key passed (split) to `linearize`; only needed by a stochastic one.

  Returns:
    `ILQRResult` with the optimized trajectory and its `LinearController`.
  """
  config = config or ILQRConfig()
  x0 = jnp.asarray(x0)
  dtype = x0.dtype
  lower, upper = (jnp.asarray(b, dtype) for b in limits)
  n = x0.shape[0]
  if isinstance(init, LinearController):
    T, m = init.u_bar.shape
    start = jax.tree.map(lambda a: jnp.asarray(a, dtype), init)
  else:
    u0 = jnp.asarray(init, dtype)
    T, m = u0.shape
    start = LinearController(x_bar=jnp.zeros((T + 1, n), dtype), u_bar=u0,
                             k=jnp.zeros((T, m), dtype), K=jnp.zeros((T, m, n), dtype))
  linearize = linearize or exact_linearization(dynamics)
  rng = jax.random.PRNGKey(0) if rng is None else rng
  alphas = jnp.asarray(10.0 ** np.linspace(0.0, -3.0, config.line_search_steps), dtype)
  f = config.mu_factor

  def backward(deriv, u, mu):
    return _backward_pass(deriv, u, mu, lower, upper, config.box_qp_iterations)

  def body(s: _State) -> _State:
    # The linearization is traced once, at the end of the body: the first iteration only
    # linearizes the initial nominal (its backward and forward results are discarded).
    bp = backward(s.deriv, s.u, s.mu)
    ok = s.fresh & bp.ok
    step = jnp.mean(jnp.max(jnp.abs(bp.k) / (jnp.abs(s.u) + 1.0), axis=-1))
    small_step = ok & (step < config.grad_tolerance) & (s.mu < 1e-5)

    xs, us, costs = jax.vmap(lambda a: _forward_pass(dynamics, cost, x0, s.x, s.u, bp.k, bp.K, a,
                                                     lower, upper))(alphas)
    expected = -(alphas * bp.dV[0] + alphas**2 * bp.dV[1])
    actual = s.cost - costs
    ratio = jnp.where(expected > 0, actual / jnp.where(expected > 0, expected, 1.0),
                      jnp.sign(actual))
    good = jnp.isfinite(costs) & (ratio > config.min_reduction_ratio) & (actual > 0)
    accept = ok & ~small_step & jnp.any(good)
    i = jnp.argmax(good)
    x_new = jnp.where(accept, xs[i], s.x)
    u_new = jnp.where(accept, us[i], s.u)
    cost_new = jnp.where(accept, costs[i], s.cost)
    gains = jnp.where(ok, bp.K, s.gains)

    # Tassa's schedule: shrink mu faster after each success, grow it faster after each failure.
    dmu_down = jnp.minimum(s.dmu / f, 1.0 / f)
    mu_down = jnp.where(s.mu * dmu_down > config.mu_min, s.mu * dmu_down, 0.0)
    dmu_up = jnp.maximum(s.dmu * f, f)
    mu_up = jnp.maximum(s.mu * dmu_up, config.mu_min)
    success = accept | small_step
    mu = jnp.where(s.fresh, jnp.where(success, mu_down, mu_up), s.mu)
    dmu = jnp.where(s.fresh, jnp.where(success, dmu_down, dmu_up), s.dmu)

    relinearize = accept | ~s.fresh
    rng, key = jax.random.split(s.rng)
    deriv = jax.lax.cond(
        relinearize,
        lambda: _Derivatives(*linearize(x_new, u_new, gains, key),
                             *_cost_derivatives(cost, x_new, u_new)),
        lambda: s.deriv)
    small_improvement = accept & (actual[i] < config.tolerance * (1.0 + jnp.abs(s.cost)))
    converged = small_step | small_improvement
    done = converged | (mu > config.mu_max)
    return _State(x=x_new, u=u_new, cost=cost_new, deriv=deriv, fresh=jnp.ones((), bool), mu=mu,
                  dmu=dmu, iteration=s.iteration + s.fresh.astype(jnp.int32), done=done,
                  converged=converged, gains=gains, rng=rng,
                  linearizations=s.linearizations + relinearize.astype(jnp.int32),
                  forward_passes=s.forward_passes + (ok & ~small_step).astype(jnp.int32))

  def cond(s: _State):
    return (~s.done) & (s.iteration < config.max_iterations)

  x, u, c = _forward_pass(dynamics, cost, x0, start.x_bar, start.u_bar, start.k, start.K,
                          jnp.ones((), dtype), lower, upper)
  zero = jnp.zeros((), jnp.int32)
  zeros = lambda *shape: jnp.zeros(shape, dtype)
  deriv = _Derivatives(A=zeros(T, n, n), B=zeros(T, n, m), lx=zeros(T, n), lu=zeros(T, m),
                       lxx=zeros(T, n, n), luu=jnp.broadcast_to(jnp.eye(m, dtype=dtype), (T, m, m)),
                       lux=zeros(T, m, n), fx=zeros(n), fxx=zeros(n, n))
  s = _State(x=x, u=u, cost=c, deriv=deriv, fresh=jnp.zeros((), bool),
             mu=jnp.asarray(config.mu_init, dtype), dmu=jnp.ones((), dtype), iteration=zero,
             done=jnp.zeros((), bool), converged=jnp.zeros((), bool), gains=start.K, rng=rng,
             linearizations=zero, forward_passes=zero)
  s = jax.lax.while_loop(cond, body, batching.batched_like(s, x0[0]))

  # The controller's gains: a backward pass at the final trajectory (its derivatives are current),
  # with mu raised until Q_uu is positive definite everywhere.
  def final_cond(c):
    mu, bp = c
    return (~bp.ok) & (mu <= config.mu_max)

  def final_body(c):
    mu, _ = c
    mu = jnp.maximum(mu * f, config.mu_min)
    return mu, backward(s.deriv, s.u, mu)

  mu, bp = jax.lax.while_loop(final_cond, final_body, (s.mu, backward(s.deriv, s.u, s.mu)))
  controller = LinearController(x_bar=s.x, u_bar=s.u, k=bp.k, K=bp.K)
  return ILQRResult(x=s.x, u=s.u, controller=controller, cost=s.cost, iterations=s.iteration,
                    converged=s.converged, mu=mu, linearizations=s.linearizations,
                    forward_passes=s.forward_passes)
