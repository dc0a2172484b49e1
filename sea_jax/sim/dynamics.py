"""Pure SEA dynamics: spring laws, the single-joint SEA model (eq. 2), the arm's gravity torque.

Everything here is a pure, un-jitted, vmappable JAX function over small frozen pytrees; the caller
jits. Nothing depends on MuJoCo except `ArmGeometry.from_model`, which reads constants off an
`mujoco.MjModel` once, on the host.

Notation (Clark, Guan and Kamat, eq. 2): `q` link angle, `theta` motor (rotor) angle, `K` spring
stiffness, `J` rotor inertia, `M` link inertia, `delta = theta - q` the spring deflection.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.typing import ArrayLike

from sea_jax.sim import scalar

SPRING_KINDS = ("linear", "hardening", "softening", "deadzone")
"""Spring laws a joint may have (see `SpringLaw`)."""


@struct.dataclass
class SpringLaw:
  """Joint-space spring law of each SEA joint: `tau_s = spring(theta - q)`.

  Per joint `i`, with deflection `delta = theta_i - q_i` and `K = stiffness[i]`, `p = param[i]`:

  - `linear`:    `tau_s = K delta`.
  - `hardening`: `tau_s = K delta + p delta^3`, `p >= 0` in Nm/rad^3 (a stiffening spring, as in
    variable-stiffness SEAs with cam profiles).
  - `softening`: `tau_s = K p tanh(delta / p)`, `p > 0` in rad: slope `K` at rest, saturating at
    `K p` (an elastomer spring that yields).
  - `deadzone`:  `tau_s = K (delta - clip(delta, -p, p))`, `p >= 0` in rad: backlash of half-width
    `p` in the gearbox before the spring engages.

  The torque acts on the link; its reaction `-tau_s` acts on the rotor.

  Attributes:
    kind: per-joint law names from `SPRING_KINDS` (static).
    stiffness: `[n]` K in Nm/rad (traced, so it can be randomized).
    param: `[n]` the law's second parameter (traced); ignored for `linear`.
  """

  kind: tuple[str, ...] = struct.field(pytree_node=False)
  stiffness: jax.Array
  param: jax.Array

  @classmethod
  def create(
      cls,
      stiffness: ArrayLike,
      kind: str | Sequence[str] = "linear",
      param: ArrayLike = 0.0,
  ) -> "SpringLaw":
    """Builds and validates a spring law on the host.

    Args:
      stiffness: `[n]` K in Nm/rad, each > 0.
      kind: one law for all joints or one per joint.
      param: scalar or `[n]` second parameter (see class docstring).

    Raises:
      ValueError: naming the bad kind, stiffness or parameter.
    """
    stiffness = np.atleast_1d(np.asarray(stiffness, dtype=np.float64))
    n = stiffness.shape[0]
    kinds = (kind,) * n if isinstance(kind, str) else tuple(kind)
    if len(kinds) != n:
      raise ValueError(f"spring kind: got {len(kinds)} kinds for {n} joints")
    for k in kinds:
      if k not in SPRING_KINDS:
        raise ValueError(f"spring kind: got {k!r}, allowed {SPRING_KINDS}")
    if not np.all(np.isfinite(stiffness)) or np.any(stiffness <= 0):
      raise ValueError(f"stiffness: got {stiffness.tolist()}, each K must be finite and > 0 Nm/rad")
    param = np.broadcast_to(np.asarray(param, dtype=np.float64), (n,)).copy()
    for i, k in enumerate(kinds):
      if k == "softening" and not param[i] > 0:
        raise ValueError(f"spring param[{i}] for 'softening': got {param[i]}, must be > 0 rad")
      if k in ("hardening", "deadzone") and not param[i] >= 0:
        raise ValueError(f"spring param[{i}] for {k!r}: got {param[i]}, must be >= 0")
    # JAX's default float: float32, or float64 under x64.
    return cls(kind=kinds, stiffness=jnp.asarray(stiffness, float),
               param=jnp.asarray(param, float))

  @property
  def is_linear(self) -> bool:
    return all(k == "linear" for k in self.kind)


def spring_torque(law: SpringLaw, delta: jax.Array) -> jax.Array:
  """Spring torque on the links, `tau_s = spring(theta - q)`.

  Args:
    law: the per-joint spring law.
    delta: `[..., n]` deflection `theta - q` in rad.

  Returns:
    `[..., n]` torque in Nm acting on the links (the rotors get the negative).
  """
  cols = []
  for i, kind in enumerate(law.kind):  # static per-joint choice: unrolled at trace time
    d, k, p = delta[..., i], law.stiffness[..., i], law.param[..., i]
    if kind == "linear":
      tau = k * d
    elif kind == "hardening":
      tau = k * d + p * d**3
    elif kind == "softening":
      tau = k * p * jnp.tanh(d / p)
    else:  # deadzone
      tau = k * (d - jnp.clip(d, -p, p))
    cols.append(tau)
  return jnp.stack(cols, axis=-1)


def spring_energy(law: SpringLaw, delta: jax.Array) -> jax.Array:
  """Potential energy stored in the springs, `U = int_0^delta spring(s) ds`, summed over joints.

  Args:
    law: the per-joint spring law.
    delta: `[..., n]` deflection in rad.

  Returns:
    `[...]` energy in J.
  """
  total = 0.0
  for i, kind in enumerate(law.kind):
    d, k, p = delta[..., i], law.stiffness[..., i], law.param[..., i]
    if kind == "linear":
      u = 0.5 * k * d**2
    elif kind == "hardening":
      u = 0.5 * k * d**2 + 0.25 * p * d**4
    elif kind == "softening":
      # int K p tanh(s/p) ds = K p^2 log cosh(delta/p), written overflow-free.
      x = jnp.abs(d / p)
      u = k * p**2 * (x + jnp.log1p(jnp.exp(-2 * x)) - jnp.log(2.0))
    else:
      e = d - jnp.clip(d, -p, p)
      u = 0.5 * k * e**2
    total = total + u
  return total


def spring_deflection(law: SpringLaw, tau: jax.Array) -> jax.Array:
  """Inverse spring law: the deflection `delta` at which the spring carries torque `tau`.

  Used by gravity compensation (`theta_d = q_d + spring^-1(g(q_d))`). For `softening` the torque
  is clipped to 99.9% of the saturation torque `K p`, which the spring can never exceed.

  Args:
    law: the per-joint spring law.
    tau: `[..., n]` link-side torque in Nm.

  Returns:
    `[..., n]` deflection in rad.
  """
  cols = []
  for i, kind in enumerate(law.kind):
    t, k, p = tau[..., i], law.stiffness[..., i], law.param[..., i]
    if kind == "linear":
      d = t / k
    elif kind == "hardening":
      # k d + p d^3 = t is monotone in d: a few Newton steps from the linear guess converge
      # (the cubic is convex on the side of the root away from zero, so no overshoot past it).
      d = t / k
      for _ in range(8):
        d = d - (k * d + p * d**3 - t) / (k + 3 * p * d**2)
    elif kind == "softening":
      sat = 0.999 * k * p
      d = p * jnp.arctanh(jnp.clip(t, -sat, sat) / (k * p))
    else:
      d = t / k + p * jnp.sign(t)
    cols.append(d)
  return jnp.stack(cols, axis=-1)


# --------------------------------------------------------------------------------------------
# Single-joint SEA, eq. (2) of Clark, Guan and Kamat.
# --------------------------------------------------------------------------------------------


@struct.dataclass
class SEAJoint:
  """Parameters of one series-elastic joint, eq. (2):

      M q''     + C q' + G sin q = tau_s,         tau_s = spring(theta - q)
      J theta'' + B theta'       = tau_m + d - tau_s

  With a linear spring, `tau_s = K (theta - q)`, which is the paper's form. `B` (rotor viscous
  damping) is zero in the paper; it is here so the model matches a MuJoCo joint with damping. The
  sign convention of `G sin q` is the paper's: `G > 0` is a pendulum hanging at `q = 0`; for a
  link balanced upright at `q = 0` (as the arm of TASK_SPEC), `G = -m g l_c`.

  Attributes:
    M: link inertia about the axis, kg m^2.
    C: link viscous damping, Nm s/rad.
    G: gravity torque amplitude, Nm.
    J: rotor inertia about the axis, kg m^2.
    B: rotor viscous damping, Nm s/rad.
    spring: the joint's spring law (one joint).
  """

  M: jax.Array
  C: jax.Array
  G: jax.Array
  J: jax.Array
  B: jax.Array
  spring: SpringLaw

  @classmethod
  def create(cls, M=1.0, C=0.0, G=0.0, J=1.0, B=0.0, K=500.0, kind="linear", param=0.0):
    """Builds a validated single-joint model; raises ValueError on non-positive M, J or K."""
    for name, v in (("M", M), ("J", J)):
      if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: got {v}, must be finite and > 0 kg m^2")
    f = lambda v: jnp.asarray(v, float)  # float32, or float64 under x64
    return cls(M=f(M), C=f(C), G=f(G), J=f(J), B=f(B),
               spring=SpringLaw.create([K], kind, param))

  def natural_frequency(self) -> jax.Array:
    """Free oscillation frequency of rotor against link, gravity and damping off, linear spring:
    `omega = sqrt(K (1/J + 1/M))` rad/s (two inertias coupled by a spring)."""
    return jnp.sqrt(self.spring.stiffness[0] * (1 / self.J + 1 / self.M))


def sea_derivative(p: SEAJoint, x: jax.Array, tau_m: ArrayLike, d: ArrayLike = 0.0) -> jax.Array:
  """Right-hand side of eq. (2): `x' = f(x, tau_m)`.

  Args:
    p: joint parameters.
    x: `[..., 4]` state `[q, q', theta, theta']`.
    tau_m: `[...]` motor torque, Nm.
    d: `[...]` disturbance torque on the rotor, Nm.

  Returns:
    `[..., 4]` time derivative `[q', q'', theta', theta'']`.
  """
  q, qd, th, thd = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
  tau_s = spring_torque(p.spring, (th - q)[..., None])[..., 0]
  qdd = (tau_s - p.C * qd - p.G * jnp.sin(q)) / p.M
  thdd = (tau_m + d - tau_s - p.B * thd) / p.J
  return jnp.stack([qd, qdd, thd, thdd], axis=-1)


def sea_step(
    p: SEAJoint, x: jax.Array, tau_m: ArrayLike, dt: float, method: str = "euler",
    d: ArrayLike = 0.0,
) -> jax.Array:
  """One integration step of eq. (2).

  Args:
    p: joint parameters.
    x: `[..., 4]` state `[q, q', theta, theta']`.
    tau_m: motor torque held over the step, Nm.
    dt: step, s (static).
    method: `euler`: MuJoCo's semi-implicit Euler with implicit joint damping (velocities first,
      damping solved implicitly, then positions from the new velocities), so this model and a
      MuJoCo joint take identical steps; `rk4`: classical 4th-order Runge-Kutta.
    d: disturbance torque on the rotor.

  Returns:
    `[..., 4]` the next state.
  """
  if method == "rk4":
    f = lambda y: sea_derivative(p, y, tau_m, d)
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
  if method != "euler":
    raise ValueError(f"method: got {method!r}, allowed ('euler', 'rk4')")
  q, qd, th, thd = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
  tau_s = spring_torque(p.spring, (th - q)[..., None])[..., 0]
  # (M + dt C) qd+ = M qd + dt (tau_s - G sin q): damping implicit, as mj_Euler does.
  qd_new = (p.M * qd + dt * (tau_s - p.G * jnp.sin(q))) / (p.M + dt * p.C)
  thd_new = (p.J * thd + dt * (tau_m + d - tau_s)) / (p.J + dt * p.B)
  return jnp.stack([q + dt * qd_new, qd_new, th + dt * thd_new, thd_new], axis=-1)


def sea_rollout(
    p: SEAJoint, x0: jax.Array, tau_m: jax.Array, dt: float, method: str = "euler"
) -> jax.Array:
  """Integrates eq. (2) under a torque sequence with `lax.scan`.

  Args:
    p: joint parameters.
    x0: `[4]` initial state.
    tau_m: `[T]` motor torque per step.
    dt: step, s.
    method: see `sea_step`.

  Returns:
    `[T, 4]` the states after each step.
  """
  def body(x, u):
    x = sea_step(p, x, u, dt, method)
    return x, x

  return jax.lax.scan(body, x0, tau_m)[1]


def sea_energy(p: SEAJoint, x: jax.Array) -> jax.Array:
  """Total mechanical energy of eq. (2): kinetic + spring + gravity (`G (1 - cos q)`), J."""
  q, qd, th, thd = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
  return (0.5 * p.M * qd**2 + 0.5 * p.J * thd**2 + p.G * (1 - jnp.cos(q))
          + spring_energy(p.spring, (th - q)[..., None]))


_TWO_PI_HI = 6.28125
_TWO_PI_LO = 2 * np.pi - 6.28125  # 2 pi = hi + lo; k * hi is exact for |k| < 2^16 in float32


def wrap_angle(x: jax.Array) -> jax.Array:
  """`x` wrapped to [-pi, pi] (a continuous joint's angle or angle error), rad.

  `x - 2 pi round(x / 2 pi)` with 2 pi in two parts (Cody-Waite), so the result is within an ulp
  or so of the exact remainder, and `x` itself where `|x| < pi`. Unlike `jnp.mod`, which XLA:CPU
  lowers to a scalar `fmodf` call per element, it is a few vectorized multiply-adds. The
  derivative is 1, as the remainder's.
  """
  k = jnp.round(x * (1 / (2 * np.pi)))
  return (x - k * _TWO_PI_HI) - k * _TWO_PI_LO


# --------------------------------------------------------------------------------------------
# Gravity torque of the arm, for controllers.
# --------------------------------------------------------------------------------------------


def _axis_angle(axis: scalar.Vec, angle: jax.Array) -> scalar.Mat:
  """Rotation matrix of `angle` about the unit `axis` (Rodrigues), in scalar form: the axis's
  zero entries (a hinge about a coordinate axis) fold away."""
  x, y, z = axis
  s, c = scalar.sincos(angle)
  C = scalar.sub(1.0, c)
  m, a = scalar.mul, scalar.add
  return ((a(c, m(m(x, x), C)), scalar.sub(m(m(x, y), C), m(z, s)), a(m(m(x, z), C), m(y, s))),
          (a(m(m(y, x), C), m(z, s)), a(c, m(m(y, y), C)), scalar.sub(m(m(y, z), C), m(x, s))),
          (scalar.sub(m(m(z, x), C), m(y, s)), a(m(m(z, y), C), m(x, s)), a(c, m(m(z, z), C))))


def _row(a: jax.Array, i: int) -> scalar.Vec:
  """Row `i` of a `[n, 3]` geometry constant: host floats (folded) when it is concrete, traced
  scalars when it is traced (a geometry passed through `jit`)."""
  if isinstance(a, jax.core.Tracer):
    return tuple(a[i, k] for k in range(3))
  return scalar.cvec(np.asarray(a)[i])


def _rows(a: jax.Array, i: int) -> scalar.Mat:
  """Matrix `i` of a `[n, 3, 3]` geometry constant (see `_row`)."""
  if isinstance(a, jax.core.Tracer):
    return tuple(tuple(a[i, r, k] for k in range(3)) for r in range(3))
  return scalar.cmat(np.asarray(a)[i])


def _quat_mat(q: np.ndarray) -> np.ndarray:
  w, x, y, z = q
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ])


@struct.dataclass
class ArmGeometry:
  """What the gravity torque of an SEA arm depends on, read once from its MjModel.

  Bodies are kept in MuJoCo's tree order. Each body has at most one hinge. Rotor joints carry the
  motor angle `theta`, link joints the link angle `q`; a rotor's centre of mass must lie on its own
  axis (true of the TASK_SPEC arm), so gravity depends on `q` alone and `g(q)` is exact.

  Attributes:
    parent: body parent ids, static.
    joint_slot: per body, the index into `q` of its link joint, or -1 for rotor and fixed bodies.
    body_pos, body_rot, body_ipos, axis: `[nbody, 3]`, `[nbody, 3, 3]` constants.
    body_mass: `[nbody]` masses, kg (traced, so randomized masses can be passed).
    gravity: `[3]` m/s^2.
  """

  parent: tuple[int, ...] = struct.field(pytree_node=False)
  joint_slot: tuple[int, ...] = struct.field(pytree_node=False)
  body_pos: jax.Array
  body_rot: jax.Array
  body_ipos: jax.Array
  axis: jax.Array
  body_mass: jax.Array
  gravity: jax.Array

  @classmethod
  def from_model(cls, m, link_joints: Sequence[str]) -> "ArmGeometry":
    """Reads the geometry from an `mujoco.MjModel`.

    Args:
      m: the model.
      link_joints: names of the link joints, in the order of `q`.

    Raises:
      ValueError: a body has more than one joint, or a named joint is missing or not a hinge.
    """
    import mujoco  # host-only dependency

    slot = [-1] * m.nbody
    axis = np.zeros((m.nbody, 3))
    for i, name in enumerate(link_joints):
      j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
      if j < 0:
        raise ValueError(f"link joint {name!r} not found in the model")
      if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
        raise ValueError(f"link joint {name!r} is not a hinge")
      b = m.jnt_bodyid[j]
      if m.body_jntnum[b] != 1:
        raise ValueError(f"body {m.body(b).name!r} has {m.body_jntnum[b]} joints, expected 1")
      slot[b] = i
      axis[b] = m.jnt_axis[j]
    rot = np.stack([_quat_mat(q) for q in m.body_quat])
    f = lambda a: jnp.asarray(a, float)  # float32, or float64 under x64
    return cls(parent=tuple(int(p) for p in m.body_parentid), joint_slot=tuple(slot),
               body_pos=f(m.body_pos), body_rot=f(rot), body_ipos=f(m.body_ipos),
               axis=f(axis), body_mass=f(m.body_mass), gravity=f(m.opt.gravity))


def potential_energy(geom: ArmGeometry, q: jax.Array) -> jax.Array:
  """Gravitational potential energy `U(q) = -sum_b m_b gravity . c_b(q)` of all bodies, J.

  Args:
    geom: the arm's geometry.
    q: `[n]` link angles.
  """
  pos, rot = _body_frames(geom, q)
  gravity = _row(geom.gravity[None], 0)
  u = 0.0
  for b in range(1, len(geom.parent)):
    com = scalar.vadd(pos[b], scalar.matvec(rot[b], _row(geom.body_ipos, b)))
    u = scalar.sub(u, scalar.mul(geom.body_mass[b], scalar.dot(gravity, com)))
  return jnp.asarray(u, q.dtype)


def _body_frames(geom: ArmGeometry, q: jax.Array) -> tuple[list, list]:
  """Per body, the world position (a vector) and rotation (a matrix) of its frame at link angles
  `q`, in `sea_jax.sim.scalar`'s form: batched, only elementwise operations (no `[3, 3]` matrix
  products, which `vmap` would make batched `dot` kernels)."""
  pos = [None] * len(geom.parent)
  rot = [None] * len(geom.parent)
  for b, p in enumerate(geom.parent):  # tree order: parents come first
    if b == 0:
      pos[0], rot[0] = scalar.ZERO3, scalar.EYE3
      continue
    R = scalar.matmul(rot[p], _rows(geom.body_rot, b))
    if geom.joint_slot[b] >= 0:
      R = scalar.matmul(R, _axis_angle(_row(geom.axis, b), q[geom.joint_slot[b]]))
    pos[b] = scalar.vadd(pos[p], scalar.matvec(rot[p], _row(geom.body_pos, b)))
    rot[b] = R
  return pos, rot


def body_position(geom: ArmGeometry, q: jax.Array, body: int) -> jax.Array:
  """Forward kinematics: the world position of body `body`'s frame at link angles `q`, m.

  Rotor angles do not enter (rotor bodies end their branch), so this is the kinematics of the
  link chain alone, as a robot computes its tool position from its joint encoders.

  Args:
    geom: the arm's geometry.
    q: `[n]` link angles.
    body: body id (static), e.g. `mj_name2id(m, mjOBJ_BODY, name)`.

  Returns:
    `[3]` position. A mocap body is at its model position here, not its `mocap_pos`.
  """
  return jnp.stack([jnp.asarray(x, q.dtype) for x in _body_frames(geom, q)[0][body]])


def gravity_torque(geom: ArmGeometry, q: jax.Array) -> jax.Array:
  """Link-side gravity torque `g(q) = dU/dq` of the arm, Nm.

  The static torque the springs must carry at `q`: at equilibrium `spring(theta - q) = g(q)`.

  Args:
    geom: the arm's geometry.
    q: `[..., n]` link angles (batched over leading axes).

  Returns:
    `[..., n]` gravity torque.
  """
  static = _static_geometry(geom)
  if static is None:  # a traced geometry (e.g. passed through `jit`): its entries stay traced
    return _gravity_torque(geom, q)
  return _gravity_torque_static(static, q)


_GEOMETRY_ARRAYS = ("body_pos", "body_rot", "body_ipos", "axis", "body_mass", "gravity")


def _static_geometry(geom: ArmGeometry):
  """A concrete geometry as a hashable tuple of host floats (None if any field is traced)."""
  values = [getattr(geom, f) for f in _GEOMETRY_ARRAYS]
  if any(isinstance(v, jax.core.Tracer) for v in values):
    return None
  flat = lambda a: tuple(np.asarray(a, np.float64).ravel().tolist())
  return (geom.parent, geom.joint_slot, *((np.shape(v), flat(v)) for v in values))


def _host_geometry(static) -> ArmGeometry:
  parent, slot, *arrays = static
  fields = {f: np.asarray(v, np.float64).reshape(shape)
            for f, (shape, v) in zip(_GEOMETRY_ARRAYS, arrays)}
  fields["body_mass"] = tuple(float(m) for m in fields["body_mass"])  # weakly typed floats
  return ArmGeometry(parent=parent, joint_slot=slot, **fields)


@functools.partial(jax.jit, static_argnums=0)
def _gravity_torque_static(static, q: jax.Array) -> jax.Array:
  # Behind a `jit` of a fixed function with the geometry as a static argument: its constants
  # fold into the scalar expressions (a hinge about z, a zero offset: no operation), and tracing
  # it again with the same geometry and shapes (every env step, every new env) reuses JAX's
  # cached jaxpr of the gradient.
  return _gravity_torque_of(_host_geometry(static), q)


@jax.jit
def _gravity_torque(geom: ArmGeometry, q: jax.Array) -> jax.Array:
  return _gravity_torque_of(geom, q)


def _gravity_torque_of(geom: ArmGeometry, q: jax.Array) -> jax.Array:
  fn = jax.grad(lambda qq: potential_energy(geom, qq))
  for _ in range(q.ndim - 1):
    fn = jax.vmap(fn)
  return fn(q)
