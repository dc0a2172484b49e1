"""Time-varying linear dynamics fitted across a batch of rollouts, with a prior from pooled data.

Guided Policy Search (Levine and Koltun 2013; Levine and Abbeel 2014, "Learning neural network
policies with guided policy search under unknown dynamics") fits, at every time step `t`, a
Gaussian linear model

    x_{t+1} ~ N(A_t x_t + B_t u_t + c_t, Sigma_t)

to the samples `(x_t, u_t, x_{t+1})` of the rollouts at that step. A real robot gives a handful of
rollouts per iteration, too few for `n + m + 1` unknowns per row, so GPS adds a prior fitted to
all the data. A vectorized simulator gives thousands of rollouts per time step, where each step's
own fit is already well-posed; the prior then only matters for small batches.

The fit (`fit_linear_dynamics`), per time step, of the joint vector `w = [x_t, u_t, x_{t+1}]`:

1. The step's empirical mean `mu_t` and covariance `S_t` over the `N` rollouts.
2. A normal-inverse-Wishart prior in the form of GPS's `gauss_fit_joint_prior`, with `n_0 =
   prior_strength` pseudo-samples whose scatter is the *pooled within-step* covariance
   `S_bar = mean_t S_t` (all `N T` samples, each centred at its own step's mean) and whose mean is
   the step's own mean (empirical Bayes):

       Sigma_t = (N S_t + n_0 S_bar) / (N + n_0).

   Conditioning `S_bar` alone gives one time-invariant set of slopes for all steps (the pooled
   fit), so the prior is a ridge of the slopes toward the pooled fit, of weight `n_0` samples
   against the step's `N`. `n_0 = 0` is per-step least squares. Deliberate deviation: GPS's prior
   is a Gaussian mixture over the raw points; one Gaussian over the raw points would mix the
   trajectory's drift between steps into the slopes (on the tests' system, an error of 0.05 in
   `A` at `n_0 = 1` with 4000 rollouts, against 3e-3 with the within-step prior).
3. Every component is standardized by `sqrt(diag(S_bar))` before the ridge, so that it acts alike
   on angles (rad), velocities (rad/s) and controls. Conditioning `x_{t+1}` on `z = [x_t, u_t]`
   gives the model: `[A_t B_t] = Sigma_yz (Sigma_zz + ridge I)^-1`,
   `c_t = mu_y - [A_t B_t] mu_z`, mapped back to physical units, and `cov_t` the residual
   covariance (GPS's dynamics covariance: `Sigma_yy - [A_t B_t] Sigma_zy` in exact arithmetic),
   computed from the residuals of the samples and of the prior's pseudo-samples.

Which state: the arm's full mechanical state `x = [q, theta, q', theta']` (`[12]`; see
`sea_jax.envs.model_based.arm_state`) is Markov: the next control step depends on it and the
action only. The env's observation is not quite: it holds `sin q, cos q` and the spring torque
but not `theta` itself (only `theta - q` through the spring), wraps the base yaw error, and mixes
in the goal and the elapsed time, so a model on observations would carry a bias from everything
the observation leaves out. A learner that records rollouts should record `arm_state` beside its
observations for the fit.

Everything is pure and un-jitted (`jax.jit` / `jax.vmap` at the call site).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax.typing import ArrayLike


@struct.dataclass
class LinearDynamics:
  """A time-varying Gaussian linear model `x_{t+1} ~ N(A_t x_t + B_t u_t + c_t, cov_t)`.

  Attributes:
    A: `[T, n, n]` state matrices.
    B: `[T, n, m]` control matrices.
    c: `[T, n]` offsets.
    cov: `[T, n, n]` residual covariance.
  """

  A: jax.Array
  B: jax.Array
  c: jax.Array
  cov: jax.Array


def fit_linear_dynamics(x: ArrayLike, u: ArrayLike, prior_strength: ArrayLike = 1.0,
                        ridge: ArrayLike = 1e-6) -> LinearDynamics:
  """Per-time-step linear dynamics from a batch of rollouts (see the module docstring).

  Args:
    x: `[N, T+1, n]` states of `N` rollouts (for the arm: `model_based.arm_state`, the full
      Markov state, not the observation).
    u: `[N, T, m]` controls applied between them.
    prior_strength: `n_0`, pseudo-samples of the pooled fit added at every step (0: none).
    ridge: added to the standardized `[x, u]` covariance (keeps directions the data do not
      excite, e.g. rollouts that all start at one state, solvable).

  Returns:
    `LinearDynamics` with `[T, ...]` fields.
  """
  x, u = jnp.asarray(x), jnp.asarray(u)
  N, T, m = u.shape
  n = x.shape[-1]
  w = jnp.concatenate([x[:, :-1], u, x[:, 1:]], axis=-1)  # [N, T, d]
  d = w.shape[-1]
  mu_t = jnp.mean(w, axis=0)  # [T, d]
  dev = w - mu_t
  scatter = jnp.einsum("ntd,nte->tde", dev, dev)  # N S_t, [T, d, d]
  within = jnp.sum(scatter, axis=0) / (N * T)  # S_bar, the pooled within-step covariance
  std = jnp.sqrt(jnp.diagonal(within))
  scale = jnp.where(std > 1e-12 * (1.0 + jnp.max(std)), std, 1.0)
  inv = 1.0 / scale
  n0 = jnp.asarray(prior_strength, w.dtype)
  sigma = (scatter + n0 * within) / (N + n0) * inv[:, None] * inv  # standardized
  sigma = 0.5 * (sigma + jnp.swapaxes(sigma, -1, -2))

  nz = n + m
  szz = sigma[:, :nz, :nz] + ridge * jnp.eye(nz, dtype=w.dtype)
  szy = sigma[:, :nz, nz:]
  F = jnp.swapaxes(jnp.linalg.solve(szz, szy), -1, -2)  # [T, n, nz], standardized units

  # Back to physical units (z' = z / s_z, y' = y / s_y): [A B] = s_y F / s_z, c = mu_y - [A B] mu_z.
  s_z, s_y = scale[:nz], scale[nz:]
  AB = s_y[:, None] * F / s_z
  c = mu_t[:, nz:] - jnp.einsum("tij,tj->ti", AB, mu_t[:, :nz])
  # The residual covariance from the residuals themselves (and the prior's pseudo-samples'
  # residual scatter), not as the Schur complement `Sigma_yy - F Sigma_zy`, which loses the
  # small noise variance to cancellation in float32 where the states vary much more than it.
  res = dev[..., nz:] - jnp.einsum("tij,ntj->nti", AB, dev[..., :nz])
  wzz, wzy, wyy = within[:nz, :nz], within[:nz, nz:], within[nz:, nz:]
  prior_res = (wyy - jnp.einsum("tij,jk->tik", AB, wzy) - jnp.einsum("ji,tkj->tik", wzy, AB)
               + jnp.einsum("tij,jk,tlk->til", AB, wzz, AB))
  cov = (jnp.einsum("nti,ntj->tij", res, res) + n0 * prior_res) / (N + n0)
  cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
  return LinearDynamics(A=AB[..., :n], B=AB[..., n:], c=c, cov=cov)


def linear_dynamics_fn(model: LinearDynamics):
  """The model's mean as dynamics `f(x [n], u [m], t []) -> A_t x + B_t u + c_t`, for `ilqr`.

  `t` is clipped to the model's horizon.
  """
  T = model.c.shape[0]

  def f(x, u, t):
    t = jnp.clip(t, 0, T - 1)
    return model.A[t] @ x + model.B[t] @ u + model.c[t]

  return f


def predict(model: LinearDynamics, x: ArrayLike, u: ArrayLike) -> jax.Array:
  """One-step predictions `A_t x_t + B_t u_t + c_t` for every rollout and step.

  Args:
    model: `[T, ...]` model.
    x: `[N, T, n]` (or `[N, T+1, n]`: the last state is dropped) states.
    u: `[N, T, m]` controls.

  Returns:
    `[N, T, n]` predicted next states.
  """
  x, u = jnp.asarray(x), jnp.asarray(u)
  x = x[:, :u.shape[1]]
  return (jnp.einsum("tij,ntj->nti", model.A, x) + jnp.einsum("tij,ntj->nti", model.B, u)
          + model.c)
