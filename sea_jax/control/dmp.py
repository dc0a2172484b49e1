"""Discrete dynamic movement primitives (DMPs) as pure, jittable, vmappable, differentiable JAX.

A DMP (Ijspeert, Nakanishi, Hoffmann, Pastor and Schaal, Neural Computation 25, 2013) is a
critically damped spring towards the goal `g`, pushed along a learned path by a forcing term that
fades with a phase variable `x`. All `n_dof` joints share one phase. With `tau` the DMP's time
constant in seconds (not a torque):

    canonical system:       tau x'    = -alpha_x x,                           x(0) = 1
    transformation system:  tau^2 q'' = alpha_z (beta_z (g - q) - tau q') + f(x)
    forcing term:           f_j(x)    = s_j phi(x)^T theta_j
    basis:                  phi_i(x)  = x psi_i(x) / sum_k psi_k(x)
                            psi_i(x)  = exp(-h_i (x - c_i)^2)

`theta` (`weights`, `[n_dof, n_basis]`) is learned by `fit`. The factor `x` in `phi` makes the
forcing term vanish as the phase decays, so `q -> g` for any weights. Defaults (`DMPConfig`):
`alpha_z = 25`, `beta_z = alpha_z / 4` (critical damping), `tau` = the demonstration's duration
and `alpha_x = -ln(0.01)`, so that the phase is 0.01 at the end of the demonstration. The centres
`c_i = exp(-alpha_x i / (n_basis - 1))` are evenly spaced in time over `[0, tau]` (not in phase),
and the widths `h_i = -ln(overlap) / (c_{i+1} - c_i)^2` make each basis function equal `overlap`
at its neighbour's centre (the last copies the one before).

Forcing-term scaling `s_j`: by default `s_j = 1`. Ijspeert's variant multiplies `f` by `(g - q0)`,
which makes a demonstration whose start equals its goal unlearnable (pydmps divides by `g - q0`
and gets weights of ~1e34 for such a joint). With `DMPConfig(scaled=True)` this module offers the
same scaling written relative to the demonstration: `s_j = (g_j - q0_j) / a_j`, with `a_j` the
demonstration's `g - q0`, so the weights are learned unscaled (`s = 1` on the demonstration) and
never blow up; a joint whose demonstrated `|a_j|` is below `scale_eps` of its range is not scaled
(`a_j` is stored as 0, `s_j = 1`).

Integration (`step`): the phase exactly, `x1 = x exp(-alpha_x dt / tau)`; the transformation
system by the trapezoidal rule at the step `dt`, solved in closed form (it is linear in `q, qd`):
`q1 = q + dt/2 (qd + qd1)`, `qd1 = qd + dt/2 (q''(x, q, qd) + q''(x1, q1, qd1))`. It is second
order (a 1 ms rollout of a 1 s movement is within ~1e-5 of the exact solution, where semi-implicit
Euler is ~1e-3 off) and A-stable, so any `dt` is stable. Every update depends on `dt / tau` only,
so doubling `tau` and `dt` reproduces a rollout sample for sample.

Deliberate deviation in `fit`: past the end of the demonstration only the last basis function is
active, and its weight, seen by samples on one side only, can be large; the forcing term would then
keep pushing after the demonstration ends and hold the DMP off its goal. `fit` therefore also asks
the forcing term to be zero over `DMPConfig.tail` of the duration past the end, as if the
demonstration rested at its goal there (its target forcing term then is exactly zero). This keeps
the goal error of the tests' demonstration at 1.5x its duration at 3e-4 instead of 2e-3.

Feedback-law view (`reference`, after Karlsson, Bagge Carlson, Robertsson and Johansson, "Two-
degree-of-freedom control for trajectory tracking and perturbation recovery during execution of
dynamical movement primitives", IFAC 2017, Lund University): the DMP state is the reference a
controller tracks. Given the robot's measured position `q_robot`, the error `e = q_robot - q_ref`
slows the whole DMP through a temporal coupling

    tau_eff = tau (1 + k_c |e|^2),

used in place of `tau` in both systems, so the reference waits while the robot lags behind it
and resumes when it catches up. (Karlsson et al. low-pass filter `e` first; here the caller
passes whatever error it wants coupled, filtered or not.) The law can also be run as a pure
state feedback of the robot: `reference(params, state.replace(q=q_meas, qd=qd_meas), dt)`.

Everything here is pure and un-jitted; the caller jits. `fit`, `make_params` and the file I/O run
on the host, validate their input and raise `ValueError` naming the field.
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.typing import ArrayLike

from sea_jax.sim import validate


@dataclasses.dataclass(frozen=True)
class DMPConfig:
  """Static settings for building and fitting a DMP (host side; not traced)."""

  n_basis: int = 30
  """Number of radial basis functions per joint (>= 2)."""
  alpha_z: float = 25.0
  """Spring-damper gain of the transformation system (> 0)."""
  beta_z: float | None = None
  """Spring gain (> 0); None means `alpha_z / 4`, critical damping."""
  final_phase: float = 0.01
  """Phase `x` at the end of the demonstration, in (0, 1); sets `alpha_x = -ln(final_phase)`."""
  overlap: float = 0.5
  """Value of each basis function at its neighbour's centre, in (0, 1); sets the widths."""
  regularization: float = 1e-8
  """Ridge penalty of `fit`, relative to each basis function's energy (>= 0): the normal
  equations are `(A + regularization diag(A)) w = b`."""
  tail: float = 0.5
  """Fraction of the demonstration's duration past its end over which `fit` also asks the
  forcing term to be zero, as if the demonstration rested at its goal (>= 0; 0: samples only)."""
  scaled: bool = False
  """Scale the forcing term by `(g - q0)` relative to the demonstration (see module docstring)."""
  scale_eps: float = 1e-2
  """With `scaled`, a joint whose demonstrated `|g - q0|` is below `scale_eps` times its range
  (max q - min q, or 1 where the joint does not move) is not scaled (>= 0)."""

  def __post_init__(self):
    validate.integer("n_basis", self.n_basis, low=2)
    validate.real("alpha_z", self.alpha_z, low=0, low_open=True)
    validate.real("beta_z", self.beta_z, low=0, low_open=True, optional=True)
    for name in ("final_phase", "overlap"):
      validate.real(name, getattr(self, name), low=0, high=1, low_open=True, high_open=True)
    for name in ("regularization", "tail", "scale_eps"):
      validate.real(name, getattr(self, name), low=0)

  @property
  def beta(self) -> float:
    """`beta_z`, with the default `alpha_z / 4` filled in."""
    return self.alpha_z / 4 if self.beta_z is None else float(self.beta_z)

  @property
  def alpha_x(self) -> float:
    """Canonical-system gain `-ln(final_phase)`: `x(tau) = final_phase`."""
    return float(-np.log(self.final_phase))


@struct.dataclass
class DMPParams:
  """A DMP: every traced number of its equations (see the module docstring).

  All fields but `scaled` are traced, so gradients flow to each of them, and a batch of DMPs is
  either a closure over one field (`jax.vmap(lambda g: rollout(params.replace(g=g), n, dt))(goals)`)
  or this pytree with a leading axis on every field (`jax.tree.map(lambda *a: jnp.stack(a), *ps)`,
  then `jax.vmap(lambda p: rollout(p, n, dt))`). Change the start, goal or timing with
  `.replace(q0=..., g=..., tau=...)`.

  Attributes:
    weights: `[n_dof, n_basis]` forcing-term weights `theta`.
    centres: `[n_basis]` basis centres `c_i` in phase.
    widths: `[n_basis]` basis widths `h_i`.
    q0: `[n_dof]` start position (`init` starts here; the scaled forcing term uses it).
    g: `[n_dof]` goal position.
    tau: `[]` time constant, s: the movement's duration (the demonstration's for `fit`).
    alpha_x: `[]` canonical-system gain.
    alpha_z: `[]` transformation-system damping gain.
    beta_z: `[]` transformation-system spring gain.
    amplitude: `[n_dof]` the demonstration's `g - q0`, 0 where not scaled; used only if `scaled`.
    scaled: static; whether the forcing term is scaled by `(g - q0) / amplitude`.
  """

  weights: jax.Array
  centres: jax.Array
  widths: jax.Array
  q0: jax.Array
  g: jax.Array
  tau: jax.Array
  alpha_x: jax.Array
  alpha_z: jax.Array
  beta_z: jax.Array
  amplitude: jax.Array
  scaled: bool = struct.field(pytree_node=False, default=False)

  @property
  def n_dof(self) -> int:
    return self.weights.shape[-2]

  @property
  def n_basis(self) -> int:
    return self.weights.shape[-1]


@struct.dataclass
class DMPState:
  """What `step` carries: the phase and the transformation system's state.

  Attributes:
    x: `[]` phase, 1 at the start, decaying to 0.
    q: `[n_dof]` position.
    qd: `[n_dof]` velocity.
  """

  x: jax.Array
  q: jax.Array
  qd: jax.Array


@struct.dataclass
class Reference:
  """Reference for a tracking controller: one sample (`reference`) or a time series (`rollout`).

  Attributes:
    x: `[]` or `[T]` phase.
    q: `[n_dof]` or `[T, n_dof]` position.
    qd: `[n_dof]` or `[T, n_dof]` velocity.
    qdd: `[n_dof]` or `[T, n_dof]` acceleration of the transformation system at that state.
  """

  x: jax.Array
  q: jax.Array
  qd: jax.Array
  qdd: jax.Array


class Demonstration(NamedTuple):
  """One demonstration, as NumPy arrays on the host; `fit(*demo)` learns from it.

  Attributes:
    t: `[T]` strictly increasing time stamps, s.
    q: `[T, n_dof]` positions.
    qd: `[T, n_dof]` velocities, or None (then `fit` differentiates `q`).
    qdd: `[T, n_dof]` accelerations, or None (then `fit` differentiates `qd`).
  """

  t: np.ndarray
  q: np.ndarray
  qd: np.ndarray | None = None
  qdd: np.ndarray | None = None


# --------------------------------------------------------------------------------------------
# Building and fitting (host).
# --------------------------------------------------------------------------------------------


def _centres_widths(config: DMPConfig) -> tuple[np.ndarray, np.ndarray]:
  """Basis centres evenly spaced in time over `[0, tau]`, widths from the neighbour overlap."""
  c = np.exp(-config.alpha_x * np.linspace(0.0, 1.0, config.n_basis))
  h = np.empty_like(c)
  h[:-1] = -np.log(config.overlap) / np.diff(c) ** 2
  h[-1] = h[-2]
  return c, h


def _basis_host(c: np.ndarray, h: np.ndarray, x: np.ndarray) -> np.ndarray:
  """NumPy float64 twin of `basis`, for `fit`: `[T] -> [T, n_basis]`."""
  logits = -h * (x[:, None] - c) ** 2
  psi = np.exp(logits - logits.max(axis=1, keepdims=True))  # normalized, so the shift cancels
  return x[:, None] * psi / psi.sum(axis=1, keepdims=True)


def _as_matrix(name: str, a: ArrayLike, n: int) -> np.ndarray:
  a = np.asarray(a, dtype=np.float64)
  if a.ndim == 1:
    a = a[:, None]
  if a.ndim != 2 or a.shape[0] != n:
    raise ValueError(f"{name}: got shape {a.shape}, expected [{n}] or [{n}, n_dof] to match t")
  if not np.all(np.isfinite(a)):
    bad = np.argwhere(~np.isfinite(a))[0]
    raise ValueError(f"{name}: got a non-finite value (NaN or inf) at sample {bad[0]}, "
                     f"joint {bad[1]}; every value must be finite")
  return a


def check_demo(t: ArrayLike, q: ArrayLike, qd: ArrayLike | None = None,
               qdd: ArrayLike | None = None, n_basis: int = 2) -> Demonstration:
  """Validates a demonstration on the host and returns it as float64 arrays, `q` as `[T, n_dof]`.

  Args:
    t: `[T]` time stamps, s.
    q: `[T]` or `[T, n_dof]` positions.
    qd: optional velocities, the shape of `q`.
    qdd: optional accelerations, the shape of `q`.
    n_basis: the demonstration needs at least this many samples.

  Raises:
    ValueError: naming the field and the reason: `t` not 1-D, not finite or not strictly
      increasing; a shape that does not match; a NaN or inf; fewer samples than `n_basis`.
  """
  t = np.asarray(t, dtype=np.float64)
  if t.ndim != 1:
    raise ValueError(f"t: got shape {t.shape}, must be 1-D [T]")
  if not np.all(np.isfinite(t)):
    raise ValueError(f"t: got a non-finite time stamp at sample {np.argmax(~np.isfinite(t))}")
  if t.shape[0] < max(2, n_basis):
    raise ValueError(f"t: got {t.shape[0]} samples, fewer than the {max(2, n_basis)} needed "
                     f"(at least n_basis={n_basis} samples, to fit one weight per basis function)")
  dt = np.diff(t)
  if np.any(dt <= 0):
    k = int(np.argmax(dt <= 0))
    raise ValueError(f"t: time stamps must be strictly increasing; got t[{k}]={t[k]} followed "
                     f"by t[{k + 1}]={t[k + 1]}")
  q = _as_matrix("q", q, t.shape[0])
  out = [t, q]
  for name, a in (("qd", qd), ("qdd", qdd)):
    if a is not None:
      a = _as_matrix(name, a, t.shape[0])
      if a.shape != q.shape:
        raise ValueError(f"{name}: got shape {a.shape}, must equal q's shape {q.shape}")
    out.append(a)
  return Demonstration(*out)


def make_params(
    q0: ArrayLike, g: ArrayLike, tau: float, weights: ArrayLike | None = None,
    config: DMPConfig | None = None, amplitude: ArrayLike | None = None,
) -> DMPParams:
  """Builds and validates a DMP from given numbers (no demonstration), on the host.

  With zero weights this is a plain point-to-point spring-damper movement from `q0` to `g`.

  Args:
    q0: `[n_dof]` start position.
    g: `[n_dof]` goal position.
    tau: time constant (movement duration), s, > 0.
    weights: `[n_dof, n_basis]` forcing-term weights, or None for zeros.
    config: basis and gains; `DMPConfig()` if None.
    amplitude: `[n_dof]` reference `g - q0` of the scaled forcing term (0: joint not scaled);
      None means `g - q0`, with 0 where `|g - q0| < scale_eps`.

  Returns:
    float32 parameters.

  Raises:
    ValueError: naming the field with a bad shape or value.
  """
  config = DMPConfig() if config is None else config
  q0 = np.atleast_1d(np.asarray(q0, dtype=np.float64))
  g = np.atleast_1d(np.asarray(g, dtype=np.float64))
  if q0.ndim != 1 or g.shape != q0.shape:
    raise ValueError(f"q0, g: got shapes {q0.shape} and {g.shape}, must both be [n_dof]")
  n = q0.shape[0]
  if weights is None:
    weights = np.zeros((n, config.n_basis))
  weights = np.asarray(weights, dtype=np.float64)
  if weights.shape != (n, config.n_basis):
    raise ValueError(f"weights: got shape {weights.shape}, expected [n_dof, n_basis] = "
                     f"{[n, config.n_basis]}")
  if amplitude is None:
    amplitude = np.where(np.abs(g - q0) < config.scale_eps, 0.0, g - q0)
  amplitude = np.broadcast_to(np.asarray(amplitude, dtype=np.float64), (n,))
  tau = float(tau)
  if not (np.isfinite(tau) and tau > 0):
    raise ValueError(f"tau: got {tau}, must be finite and > 0 s")
  for name, a in (("q0", q0), ("g", g), ("weights", weights), ("amplitude", amplitude)):
    if not np.all(np.isfinite(a)):
      raise ValueError(f"{name}: got non-finite values {a.tolist()}; all must be finite")
  c, h = _centres_widths(config)
  f = lambda a: jnp.asarray(a, jnp.float32)
  return DMPParams(weights=f(weights), centres=f(c), widths=f(h), q0=f(q0), g=f(g), tau=f(tau),
                   alpha_x=f(config.alpha_x), alpha_z=f(config.alpha_z), beta_z=f(config.beta),
                   amplitude=f(amplitude), scaled=bool(config.scaled))


def fit(
    t: ArrayLike, q: ArrayLike, qd: ArrayLike | None = None, qdd: ArrayLike | None = None,
    config: DMPConfig | None = None,
) -> DMPParams:
  """Learns a DMP from one demonstration by regularized least squares (host, float64).

  The demonstration sets `q0 = q[0]`, `g = q[-1]`, `tau = t[-1] - t[0]`. Missing velocities and
  accelerations are taken by second-order finite differences (`np.gradient`, any spacing). The
  target forcing term is the transformation system solved for `f`:

      f_target(t) = tau^2 q''(t) - alpha_z (beta_z (g - q(t)) - tau q'(t)),
      x(t) = exp(-alpha_x (t - t[0]) / tau),

  and per joint `theta_j = argmin mean_t (f_target_j - phi(x)^T theta_j)^2` with the ridge of
  `DMPConfig.regularization`, the mean running over the samples and over `DMPConfig.tail` of the
  duration past the end at the same rate, where `f_target = 0` (see the module docstring). The
  scaled variant learns the same weights (`s = 1` on the demonstration). The DMP starts at rest:
  for a demonstration that does not, pass `init(params, qd=qd[0])` to `rollout`.

  Args:
    t: `[T]` strictly increasing time stamps, s.
    q: `[T]` or `[T, n_dof]` positions.
    qd: optional `[T, n_dof]` velocities.
    qdd: optional `[T, n_dof]` accelerations.
    config: basis, gains and regularization; `DMPConfig()` if None.

  Returns:
    float32 parameters, with `weights` `[n_dof, n_basis]`.

  Raises:
    ValueError: a bad demonstration (see `check_demo`) or config.
  """
  config = DMPConfig() if config is None else config
  t, q, qd, qdd = check_demo(t, q, qd, qdd, n_basis=config.n_basis)
  if qd is None:
    qd = np.gradient(q, t, axis=0, edge_order=2)
  if qdd is None:
    qdd = np.gradient(qd, t, axis=0, edge_order=2)
  q0, g = q[0], q[-1]
  tau = t[-1] - t[0]
  alpha_z, beta_z = config.alpha_z, config.beta
  f_target = tau**2 * qdd - alpha_z * (beta_z * (g - q) - tau * qd)  # [T, n_dof]
  x = np.exp(-config.alpha_x * (t - t[0]) / tau)
  if config.tail > 0:
    # Rest at the goal past the end (target 0), so that the last weights, otherwise seen from one
    # side only, do not keep pushing after the demonstration is over.
    n_tail = max(1, int(round(config.tail * (t.shape[0] - 1))))
    x_tail = x[-1] * np.exp(-config.alpha_x * config.tail * np.arange(1, n_tail + 1) / n_tail)
    f_target = np.concatenate([f_target, np.zeros((n_tail, f_target.shape[1]))])
    x = np.concatenate([x, x_tail])
  c, h = _centres_widths(config)
  phi = _basis_host(c, h, x)  # [T + n_tail, n_basis]
  a = phi.T @ phi / x.shape[0]
  b = phi.T @ f_target / x.shape[0]
  weights = np.linalg.solve(a + config.regularization * np.diag(np.diag(a)), b).T
  span = q.max(axis=0) - q.min(axis=0)
  span = np.where(span > 0, span, 1.0)
  amp = np.where(np.abs(g - q0) < config.scale_eps * span, 0.0, g - q0)
  return make_params(q0, g, tau, weights, config, amplitude=amp)


# --------------------------------------------------------------------------------------------
# The equations (pure, traced).
# --------------------------------------------------------------------------------------------


def basis(params: DMPParams, x: jax.Array) -> jax.Array:
  """Normalized basis functions times the phase, `phi_i(x) = x psi_i(x) / sum_k psi_k(x)`.

  The normalization is a softmax of `-h_i (x - c_i)^2`, so it stays finite where every `psi_i`
  underflows (far past the last centre, with many narrow basis functions).

  Args:
    params: the DMP.
    x: `[...]` phase.

  Returns:
    `[..., n_basis]`.
  """
  x = jnp.asarray(x)[..., None]
  return x * jax.nn.softmax(-params.widths * (x - params.centres) ** 2, axis=-1)


def forcing(params: DMPParams, x: jax.Array) -> jax.Array:
  """Forcing term `f_j(x) = s_j phi(x)^T theta_j`, with `s_j` as in the module docstring.

  Args:
    params: the DMP (unbatched).
    x: `[]` phase.

  Returns:
    `[n_dof]`.
  """
  # `weights @ basis(params, x)`, written so that the n_basis-vector is divided by nothing: one
  # exp per basis function is the rollout's main cost. Shifting the logits by their max cancels
  # in the ratio (so its gradient is not needed) and keeps the sum from underflowing.
  logits = -params.widths * (x - params.centres) ** 2
  psi = jnp.exp(logits - jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True)))
  f = x * (params.weights @ psi) / jnp.sum(psi, axis=-1)
  if params.scaled:
    ok = params.amplitude != 0
    s = jnp.where(ok, (params.g - params.q0) / jnp.where(ok, params.amplitude, 1.0), 1.0)
    f = s * f
  return f


def _accel(params: DMPParams, q: jax.Array, qd: jax.Array, f: jax.Array,
           tau: jax.Array) -> jax.Array:
  return (params.alpha_z * (params.beta_z * (params.g - q) - tau * qd) + f) / tau**2


def acceleration(params: DMPParams, state: DMPState, tau: ArrayLike | None = None) -> jax.Array:
  """Transformation system solved for the acceleration:
  `q'' = (alpha_z (beta_z (g - q) - tau q') + f(x)) / tau^2`.

  Args:
    params: the DMP.
    state: phase, position `[n_dof]` and velocity `[n_dof]`.
    tau: time constant to use in place of `params.tau` (the coupled `tau_eff`), s.

  Returns:
    `[n_dof]` acceleration.
  """
  tau = params.tau if tau is None else tau
  return _accel(params, state.q, state.qd, forcing(params, state.x), tau)


def init(params: DMPParams, q: ArrayLike | None = None, qd: ArrayLike | None = None) -> DMPState:
  """The state at the start of a movement: phase 1, at `params.q0` (or `q`), at rest (or `qd`).

  Args:
    params: the DMP.
    q: optional `[n_dof]` start position other than `params.q0` (e.g. the robot's; the scaled
      forcing term still uses `params.q0`).
    qd: optional `[n_dof]` start velocity; zero if None.
  """
  q = params.q0 if q is None else jnp.asarray(q, params.q0.dtype)
  qd = jnp.zeros_like(q) if qd is None else jnp.asarray(qd, q.dtype)
  return DMPState(x=jnp.ones_like(params.tau), q=q, qd=qd)


def _coupled_tau(params: DMPParams, error: ArrayLike | None, k_c: ArrayLike) -> jax.Array:
  """`tau_eff = tau (1 + k_c |e|^2)` (Karlsson et al. 2017); `tau` without an error."""
  if error is None:
    return params.tau
  return params.tau * (1 + k_c * jnp.sum(jnp.square(error), axis=-1))


def _advance(params: DMPParams, state: DMPState, f0: jax.Array, f1: jax.Array, x1: jax.Array,
             dt: float, tau: jax.Array) -> DMPState:
  """Trapezoidal step of the transformation system, forcing `f0 = f(x)`, `f1 = f(x1)`.

  With `K = alpha_z beta_z / tau^2`, `D = alpha_z / tau` and `a = K (g - q) - D qd + f / tau^2`,
  the trapezoidal rule `q1 = q + dt/2 (qd + qd1)`, `qd1 = qd + dt/2 (a(q, qd, f0) + a(q1, qd1,
  f1))` is linear in `(q1, qd1)` and solved in closed form.
  """
  k = params.alpha_z * params.beta_z / tau**2
  d = params.alpha_z / tau
  a = (k * (params.g - state.q - 0.5 * dt * state.qd) - d * state.qd
       + 0.5 * (f0 + f1) / tau**2) / (1 + 0.5 * dt * d + 0.25 * dt**2 * k)
  qd = state.qd + dt * a
  return DMPState(x=x1, q=state.q + 0.5 * dt * (state.qd + qd), qd=qd)


def _next_phase(params: DMPParams, x: jax.Array, dt: float, tau: jax.Array) -> jax.Array:
  return x * jnp.exp(-params.alpha_x * dt / tau)


def step(
    params: DMPParams, state: DMPState, dt: float, error: ArrayLike | None = None,
    k_c: ArrayLike = 0.0,
) -> DMPState:
  """One integration step of phase and transformation system (see the module docstring).

      x1  = x exp(-alpha_x dt / tau_eff)                                  (exact)
      q1  = q + dt/2 (qd + qd1)                                           (trapezoidal rule)
      qd1 = qd + dt/2 (q''(x, q, qd) + q''(x1, q1, qd1))

  Args:
    params: the DMP.
    state: the current state.
    dt: step, s.
    error: optional `[n_dof]` tracking error `q_robot - q`, for the coupling
      `tau_eff = tau (1 + k_c |error|^2)`; None means `tau_eff = tau`.
    k_c: `[]` coupling gain, 1/rad^2 (>= 0).

  Returns:
    The state one step `dt` later.
  """
  tau = _coupled_tau(params, error, k_c)
  x1 = _next_phase(params, state.x, dt, tau)
  return _advance(params, state, forcing(params, state.x), forcing(params, x1), x1, dt, tau)


def reference(
    params: DMPParams, state: DMPState, dt: float, q_robot: ArrayLike | None = None,
    k_c: ArrayLike = 0.0,
) -> tuple[DMPState, Reference]:
  """The DMP as a feedback law: the reference for the next control step.

  From the current phase and state, advances one `step` (slowed by the coupling
  `tau_eff = tau (1 + k_c |q_robot - q|^2)` when `q_robot` is given) and returns the new state
  with the reference position, velocity and acceleration a tracking controller should aim at in
  the next control step. To run it as a pure state feedback of the robot, pass the robot's
  measured `q`, `qd` in `state`.

  Args:
    params: the DMP.
    state: the DMP's current state (its phase and its reference position and velocity).
    dt: control step, s.
    q_robot: optional `[n_dof]` measured position of the robot.
    k_c: `[]` coupling gain, 1/rad^2 (>= 0); 0 disables the coupling.

  Returns:
    `(state, ref)`: the advanced state and `ref` with `x []`, `q, qd, qdd [n_dof]`, where `qdd`
    is the transformation system's acceleration at the advanced state (with `tau_eff`).
  """
  error = None if q_robot is None else jnp.asarray(q_robot) - state.q
  tau = _coupled_tau(params, error, k_c)
  x1 = _next_phase(params, state.x, dt, tau)
  f1 = forcing(params, x1)
  state = _advance(params, state, forcing(params, state.x), f1, x1, dt, tau)
  return state, Reference(x=state.x, q=state.q, qd=state.qd,
                          qdd=_accel(params, state.q, state.qd, f1, tau))


def rollout(
    params: DMPParams, n_steps: int, dt: float, state: DMPState | None = None,
) -> Reference:
  """Integrates the DMP for `n_steps` samples of `dt` with `lax.scan` (uncoupled).

  Sample `k` is the state at time `k dt` (sample 0 is the start), so `n_steps = round(T / dt) + 1`
  covers `[0, T]`. Each sample equals `step` applied `k` times; the scan carries the forcing
  term at the current phase so that it is evaluated once per step. Vmap over any fields of
  `params` (starts, goals, `tau`, weights) for a batch.

  Args:
    params: the DMP.
    n_steps: number of samples (static).
    dt: step, s.
    state: start state; `init(params)` if None.

  Returns:
    `Reference` with `x [n_steps]` and `q, qd, qdd [n_steps, n_dof]`.
  """
  state = init(params) if state is None else state
  tau = params.tau

  def body(carry, _):
    s, f0 = carry
    x1 = _next_phase(params, s.x, dt, tau)
    f1 = forcing(params, x1)
    out = Reference(x=s.x, q=s.q, qd=s.qd, qdd=_accel(params, s.q, s.qd, f0, tau))
    return (_advance(params, s, f0, f1, x1, dt, tau), f1), out

  return jax.lax.scan(body, (state, forcing(params, state.x)), None, length=n_steps)[1]


# --------------------------------------------------------------------------------------------
# Demonstration files (host).
# --------------------------------------------------------------------------------------------

_CSV_COLUMN = re.compile(r"^(q|qd|qdd)_?(\d+)$")


def save_demo(path: str | os.PathLike, t: ArrayLike, q: ArrayLike, qd: ArrayLike | None = None,
              qdd: ArrayLike | None = None) -> None:
  """Writes a demonstration as `.npz` (arrays `t`, `q`, optional `qd`, `qdd`) or `.csv`.

  The CSV has a header `t,q0,q1,...[,qd0,...][,qdd0,...]` and one row per sample.

  Raises:
    ValueError: a bad demonstration (see `check_demo`) or an extension other than .npz, .csv.
  """
  demo = check_demo(t, q, qd, qdd)
  ext = os.path.splitext(os.fspath(path))[1].lower()
  if ext == ".npz":
    np.savez(path, **{k: v for k, v in demo._asdict().items() if v is not None})
  elif ext == ".csv":
    n = demo.q.shape[1]
    names, cols = ["t"], [demo.t[:, None]]
    for key in ("q", "qd", "qdd"):
      a = getattr(demo, key)
      if a is not None:
        names += [f"{key}{j}" for j in range(n)]
        cols.append(a)
    np.savetxt(path, np.hstack(cols), delimiter=",", header=",".join(names), comments="",
               fmt="%.17g")
  else:
    raise ValueError(f"path: got extension {ext!r}, allowed '.npz', '.csv'")


def load_demo(path: str | os.PathLike) -> Demonstration:
  """Reads and validates a demonstration written by `save_demo` (or by hand).

  `.npz`: arrays `t` `[T]` and `q` `[T]` or `[T, n_dof]`, optional `qd`, `qdd`. `.csv`: a header
  naming the columns `t`, `q0..q{n-1}` (or `q_0`), optional `qd0..`, `qdd0..`; without a header,
  column 0 is `t` and the others are `q`.

  Returns:
    the demonstration; `fit(*load_demo(path))` learns a DMP from it.

  Raises:
    ValueError: an unknown extension, missing or unknown columns, or a bad demonstration.
  """
  ext = os.path.splitext(os.fspath(path))[1].lower()
  if ext == ".npz":
    with np.load(path) as z:
      for key in ("t", "q"):
        if key not in z:
          raise ValueError(f"{os.fspath(path)}: no array {key!r}; found {sorted(z.files)}")
      arrays = {k: (z[k] if k in z else None) for k in ("t", "q", "qd", "qdd")}
    return check_demo(**arrays)
  if ext != ".csv":
    raise ValueError(f"path: got extension {ext!r}, allowed '.npz', '.csv'")
  with open(path) as fh:
    first = fh.readline()
  names = [s.strip() for s in first.split(",")]
  try:
    [float(s) for s in names]
    has_header = False
  except ValueError:
    has_header = True
  data = np.loadtxt(path, delimiter=",", skiprows=int(has_header), ndmin=2)
  if not has_header:
    return check_demo(data[:, 0], data[:, 1:])
  if len(names) != data.shape[1]:
    raise ValueError(f"{os.fspath(path)}: header has {len(names)} columns, rows have "
                     f"{data.shape[1]}")
  if "t" not in names:
    raise ValueError(f"{os.fspath(path)}: no column 't' in header {names}")
  groups: dict[str, dict[int, int]] = {"q": {}, "qd": {}, "qdd": {}}
  for col, name in enumerate(names):
    if name == "t":
      continue
    m = _CSV_COLUMN.match(name)
    if m is None:
      raise ValueError(f"{os.fspath(path)}: unknown column {name!r}; allowed t, q<j>, qd<j>, "
                       "qdd<j>")
    groups[m.group(1)][int(m.group(2))] = col
  arrays = {}
  for key, cols in groups.items():
    if not cols:
      arrays[key] = None
      continue
    if sorted(cols) != list(range(len(cols))):
      raise ValueError(f"{os.fspath(path)}: columns {key}<j> must be numbered 0..n-1; got "
                       f"{sorted(cols)}")
    arrays[key] = data[:, [cols[j] for j in range(len(cols))]]
  if arrays["q"] is None:
    raise ValueError(f"{os.fspath(path)}: no position columns q0, q1, ...")
  return check_demo(data[:, names.index("t")], arrays["q"], arrays["qd"], arrays["qdd"])
