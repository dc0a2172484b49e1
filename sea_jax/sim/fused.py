"""A fused physics backend: MuJoCo's smooth dynamics for small hinge/slide trees, unrolled.

MJX runs any MuJoCo model through one generic pipeline of gathers, scans over the kinematic tree and
batched 6x6 products. For a small tree with no contacts that structure costs more than the physics.
This backend reads the tree once from an `mujoco.MjModel` on the host and writes every step as
scalar expressions unrolled over bodies and dofs at trace time (about 1800 for the SEA arm). Under
`jax.vmap` every scalar becomes a `[num_envs]` array, and the step runs as about 100 vectorized
elementwise XLA kernels, chosen by a cost model so that no value is computed twice where that costs
more than a kernel (see "Partitioned evaluation" below).

The API mirrors MJX so an env can treat both alike:

    model = fused.put_model(mj_model)     # host: validates, refuses unsupported features
    data = fused.make_data(model)
    data = fused.step(model, data)        # pure, un-jitted, unbatched; the caller vmaps and jits

What it simulates (and `put_model` refuses anything else, naming the feature): trees of hinge and
slide joints (several per body allowed) with body masses, inertias and centres of mass, joint damping,
armature and stiffness, gravity, fixed tendons with springs (including MuJoCo's spring dead band) and
dampers, motor actuators (fixed gain, no bias, no activation dynamics) on joints or fixed tendons with
control and force clamping, `qfrc_applied`, and the Euler (with implicit joint damping, as MuJoCo's)
or RK4 integrator. No contacts, equality constraints, limits, friction loss, sensors or fluid forces.

Algorithm (Featherstone's composite rigid body and recursive Newton-Euler algorithms, in MuJoCo's
world-aligned frame). All spatial quantities of a kinematic tree are expressed in world axes about one
fixed reference point, the tree root's origin, so that motion subspaces, velocities and composite
inertias of different bodies add without coordinate transforms (as MuJoCo's com-based `cdof`,
`cvel`, `cinert`):

1. Kinematics: `R_b = R_parent Q_b Rot(axis_j, q_j - qpos0_j) ...`, `p_b`, centre of mass `c_b`.
   Each hinge contributes the motion subspace `S_j = (a_j, o_j x a_j)` (axis `a_j` through anchor
   `o_j`), each slide `S_j = (0, a_j)`.
2. Spatial inertia of each body about the reference point, from mass `m`, first moment `h = m c`
   and rotational inertia `J = R I R^T + m (|c|^2 1 - c c^T)`: `I (w, v) = (J w + h x v, m v + w x h)`.
3. Mass matrix (CRBA): composite inertias `I^C_b = I_b + sum_children I^C`, then
   `M_ij = S_j . (I^C_b(i) S_i)` for every dof `j` on the path from dof `i` to the root, plus armature.
4. Bias forces (RNEA, `qacc = 0`, base acceleration `-gravity`): `v_b = v_parent + sum S_j qvel_j`,
   `a_b = a_parent + sum (v x S_j) qvel_j`, `f_b = I_b a_b + v_b x* (I_b v_b)`, accumulated to the
   root; `qfrc_bias_j = S_j . f_subtree`.
5. `qfrc = qfrc_passive + qfrc_actuator + qfrc_applied - qfrc_bias`. Euler solves
   `(M + h diag(dof_damping)) qacc = qfrc` (MuJoCo's implicit damping), by the tree-sparse `L^T D L`
   factorization MuJoCo uses (`mj_factorI`, no fill-in), then `qvel += h qacc`, `qpos += h qvel`.
   RK4 is MuJoCo's `mj_RungeKutta` with `N = 4` (explicit damping).

Constants of the tree (body positions and orientations, joint axes and anchors, tendon coefficients)
are compiled into the step: zeros and ones are folded at trace time, so an axis-aligned hinge costs a
few multiplies. Physical parameters (masses, inertias, centres of mass, damping, armature,
stiffness, gear, ranges, timestep, gravity) are traced `Model` fields read by every step, so
`model.replace(body_mass=...)`, also batched under `jax.vmap(..., in_axes=...)`, reaches the physics.

Differences from MuJoCo, by design: `Data` holds only the state and the inputs; `Data.qacc` is the
acceleration the integrator used (`(qvel_next - qvel) / h`, i.e. with implicit damping for Euler),
where `mj_step` leaves the explicit `M^-1 qfrc` of the start state in `d.qacc` (`forward` returns
that one).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.extend
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax.typing import ArrayLike

# The scalar algebra of the step (`sea_jax.sim.scalar`), under the short private names the step
# is written in.
from sea_jax.sim.scalar import EYE3 as _EYE3, ZERO3 as _ZERO3, Mat, Scalar, Vec
from sea_jax.sim.scalar import add as _add, add_all as _sum, cmat as _cmat
from sea_jax.sim.scalar import clean as _clean, const as _const, cross as _cross
from sea_jax.sim.scalar import cvec as _cvec, dot as _dot, matmul as _matmul
from sea_jax.sim.scalar import matvec as _matvec, mul as _mul, sincos as _sincos
from sea_jax.sim.scalar import sub as _sub, vadd as _vadd, vscale as _vscale
from sea_jax.sim.scalar import vsub as _vsub


def _quat2mat(q) -> np.ndarray:
  out = np.zeros(9)
  mujoco.mju_quat2Mat(out, np.asarray(q, dtype=np.float64))
  return out.reshape(3, 3)


# ----------------------------------------------------------------------------------------------
# The static tree, read once from the MjModel.
# ----------------------------------------------------------------------------------------------

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


@dataclasses.dataclass(frozen=True)
class _Joint:
  id: int
  hinge: bool  # hinge, else slide
  qposadr: int
  dofadr: int
  axis: Vec  # in the body frame, unit
  pos: Vec  # anchor in the body frame
  qpos0: float
  # Rot(axis, angle) = outer + cosc * cos(angle) + sinc * sin(angle), as constant 3x3 tables.
  outer: Mat
  cosc: Mat
  sinc: Mat


@dataclasses.dataclass(frozen=True)
class _Body:
  id: int
  parent: int  # 0 is the world
  pos: Vec  # in the parent frame (the tree root's origin is the reference point: root pos = 0)
  rot: Mat | None  # body_quat as a matrix, None if identity
  irot: Mat | None  # body_iquat as a matrix, None if identity
  joints: tuple[_Joint, ...]


@dataclasses.dataclass(frozen=True)
class _Tendon:
  id: int
  terms: tuple[tuple[int, int, float], ...]  # (qposadr, dofadr, coef)


@dataclasses.dataclass(frozen=True)
class _Actuator:
  id: int
  # ((dofadr, coef), ...): the actuator moment is gear * coef on each dof.
  dofs: tuple[tuple[int, float], ...]
  ctrllimited: bool
  forcelimited: bool


@dataclasses.dataclass(frozen=True)
class _Tree:
  """Everything static about the model: sizes, topology and geometry (hashable, compared by value)."""

  nq: int
  nv: int
  nu: int
  nbody: int
  njnt: int
  ntendon: int
  bodies: tuple[_Body, ...]  # world excluded, in MuJoCo's tree order (parents first)
  dof_parent: tuple[int, ...]  # parent dof of each dof, -1 at a root
  dof_body: tuple[int, ...]
  dof_hinge: tuple[bool, ...]
  jnt_qposadr: tuple[int, ...]
  jnt_dofadr: tuple[int, ...]
  tendons: tuple[_Tendon, ...]
  actuators: tuple[_Actuator, ...]


# ----------------------------------------------------------------------------------------------
# Model and Data.
# ----------------------------------------------------------------------------------------------

EULER = int(mujoco.mjtIntegrator.mjINT_EULER)
RK4 = int(mujoco.mjtIntegrator.mjINT_RK4)
_INTEGRATORS = {EULER: "Euler", RK4: "RK4"}


@struct.dataclass
class Option:
  """Physics options (MuJoCo's `opt`).

  Attributes:
    timestep: `[]` physics step h, s (traced).
    gravity: `[3]` m/s^2 (traced).
    integrator: `mujoco.mjtIntegrator` value, Euler or RK4 (static).
    disableflags: `mujoco.mjtDisableBit` bits (static); gravity, spring, damper, actuation,
      clampctrl and eulerdamp are honoured, the constraint bits are what made the model acceptable.
  """

  timestep: jax.Array
  gravity: jax.Array
  integrator: int = struct.field(pytree_node=False)
  disableflags: int = struct.field(pytree_node=False)


@struct.dataclass
class Model:
  """The physics of a supported MjModel: static tree plus traced physical parameters.

  Field names and shapes are MuJoCo's. Every array field is read at run time by `step`, so replacing
  it (e.g. with a randomized, batched value) changes the physics. Geometry (body positions and
  orientations, joint axes and anchors, `qpos0`, tendon coefficients) is static: it is part of
  `tree` and compiled into the step.

  Attributes:
    tree: the static topology and geometry.
    opt: timestep, gravity, integrator and flags.
    body_mass: `[nbody]` kg.
    body_inertia: `[nbody, 3]` principal inertia about the centre of mass, kg m^2.
    body_ipos: `[nbody, 3]` centre of mass in the body frame, m.
    dof_damping: `[nv]` viscous damping, Nm s/rad (N s/m for slides).
    dof_armature: `[nv]` armature inertia added to the mass matrix diagonal.
    jnt_stiffness: `[njnt]` joint spring stiffness about `qpos_spring`.
    qpos_spring: `[nq]` joint spring rest positions.
    tendon_stiffness: `[ntendon]` tendon spring stiffness.
    tendon_damping: `[ntendon]` tendon damping.
    tendon_lengthspring: `[ntendon, 2]` the spring's rest band [lower, upper]: no force inside it.
    actuator_gear: `[nu, 6]` transmission gear (column 0 used).
    actuator_gainprm: `[nu, 10]` gain parameters (column 0: force = gain * ctrl).
    actuator_ctrlrange: `[nu, 2]` control range, applied where ctrl-limited.
    actuator_forcerange: `[nu, 2]` force range, applied where force-limited.
    partition: evaluate the step in the kernels of `_partitioned` (static). True suits batched
      use (`vmap` over envs: 10x faster at 4096 envs); False halves the cost of one unbatched env,
      where kernel launches dominate.
  """

  tree: _Tree = struct.field(pytree_node=False)
  opt: Option
  body_mass: jax.Array
  body_inertia: jax.Array
  body_ipos: jax.Array
  dof_damping: jax.Array
  dof_armature: jax.Array
  jnt_stiffness: jax.Array
  qpos_spring: jax.Array
  tendon_stiffness: jax.Array
  tendon_damping: jax.Array
  tendon_lengthspring: jax.Array
  actuator_gear: jax.Array
  actuator_gainprm: jax.Array
  actuator_ctrlrange: jax.Array
  actuator_forcerange: jax.Array
  partition: bool = struct.field(pytree_node=False, default=True)

  @property
  def nq(self) -> int:
    return self.tree.nq

  @property
  def nv(self) -> int:
    return self.tree.nv

  @property
  def nu(self) -> int:
    return self.tree.nu

  @property
  def nbody(self) -> int:
    return self.tree.nbody

  @property
  def njnt(self) -> int:
    return self.tree.njnt

  @property
  def ntendon(self) -> int:
    return self.tree.ntendon


@struct.dataclass
class Data:
  """The simulation state and inputs of one env (batched by the caller).

  Attributes:
    qpos: `[nq]` joint positions.
    qvel: `[nv]` joint velocities.
    ctrl: `[nu]` actuator controls (clamped to ctrlrange inside the step where ctrl-limited).
    qfrc_applied: `[nv]` generalized forces applied by the user, held over the step.
    time: `[]` simulation time, s.
    qacc: `[nv]` the acceleration used by the last step (`(qvel_new - qvel_old) / h`); zeros from
      `make_data`. `forward` gives MuJoCo's explicit `qacc` at the current state.
  """

  qpos: jax.Array
  qvel: jax.Array
  ctrl: jax.Array
  qfrc_applied: jax.Array
  time: jax.Array
  qacc: jax.Array


# ----------------------------------------------------------------------------------------------
# Partitioned evaluation.
#
# Unrolled, the arm's step is ~2000 scalar operations from 15 inputs to 19 outputs, nearly all of
# them shared between outputs. XLA:CPU fuses elementwise producers into every consumer fusion that
# needs them (duplicating anything it does not deem expensive) and has no multi-output loop fusion,
# so left alone it recomputed most of the step once per output and ran 10x slower than this.
# `_partitioned` traces the step to a jaxpr, decides with a cost model which scalars to
# materialize (a kernel launch costs about as much as `_KERNEL_COST` vectorized operations on
# 4096 envs; recomputing a value in k kernels costs k times its operations), and evaluates the jaxpr
# with each chosen value divided by a runtime 1: XLA never duplicates a divide into its consumers,
# so that value becomes the output of its own kernel, and `x / 1` is exact, so results are those
# of the plain expressions (up to where LLVM contracts a*b+c into a fused multiply-add). The cuts
# are cached with the flattened jaxpr, per step function, model structure, shapes and x64 mode.
# ----------------------------------------------------------------------------------------------

_KERNEL_COST = 40.0
"""Cost of one extra kernel, in vectorized scalar operations (measured best at 4096 envs)."""
_PARTITION_ITERATIONS = 4
_FREE_PRIMITIVES = frozenset({"slice", "squeeze", "broadcast_in_dim", "convert_element_type",
                              "reshape", "copy", "concatenate"})
_JAXPR_CACHE: dict = {}


def _flatten_jaxpr(closed) -> tuple[list, list, list]:
  """Inlines nested `jit`s of a closed jaxpr.

  Returns:
    `(invars, outvars, eqns)`: variables are ints, literals `("lit", value)`; each eqn is
    `(primitive, params, in_vars, out_vars, out_avals)`.
  """
  counter = iter(range(1, 1 << 62))
  eqns = []

  def inline(jaxpr, consts, args):
    env = dict(zip(jaxpr.constvars, [("lit", c) for c in consts]))
    env.update(zip(jaxpr.invars, args))
    read = lambda v: ("lit", v.val) if isinstance(v, jax.extend.core.Literal) else env[v]
    for e in jaxpr.eqns:
      ins = [read(v) for v in e.invars]
      if e.primitive.name in ("jit", "pjit"):
        inner = e.params["jaxpr"]
        outs = inline(inner.jaxpr, inner.consts, ins)
      else:
        outs = [next(counter) for _ in e.outvars]
        eqns.append((e.primitive, e.params, ins, outs, [v.aval for v in e.outvars]))
      env.update(zip(e.outvars, outs))
    return [read(v) for v in jaxpr.outvars]

  invars = [next(counter) for _ in closed.jaxpr.invars]
  outvars = inline(closed.jaxpr, closed.consts, invars)
  return invars, outvars, eqns


def _partition(eqns: list, outvars: list) -> tuple[bool, ...]:
  """Chooses the eqns whose (scalar, float) result is materialized. See the section comment.

  Iterates: given an estimate u of how many kernels need each value, cut a value when recomputing
  its cone (the operations back to the nearest cut) in u kernels costs more than a kernel; then
  recount u from the resulting kernels.
  """
  n = len(eqns)
  producer = {o: i for i, e in enumerate(eqns) for o in e[3]}
  operands = [[producer[v] for v in e[2] if not isinstance(v, tuple) and v in producer]
              for e in eqns]
  consumers = [0] * n
  for ops in operands:
    for j in set(ops):
      consumers[j] += 1
  roots_out = {producer[v] for v in outvars if not isinstance(v, tuple) and v in producer}
  candidate = [len(e[3]) == 1 and e[0].name not in _FREE_PRIMITIVES and e[4][0].shape == ()
               and jnp.issubdtype(e[4][0].dtype, jnp.floating) for e in eqns]
  work = 0  # bitmask of eqns that cost one operation (divides count three)
  divides = 0
  for i, e in enumerate(eqns):
    if e[0].name not in _FREE_PRIMITIVES:
      work |= 1 << i
      if e[0].name == "div":
        divides |= 1 << i
  cost = lambda cone: (cone & work).bit_count() + 2 * (cone & divides).bit_count()

  need = [consumers[i] + (i in roots_out) for i in range(n)]
  cut = [False] * n
  for _ in range(_PARTITION_ITERATIONS):
    cone = [0] * n
    for i in range(n):
      c = 1 << i
      for j in operands[i]:
        if not cut[j]:
          c |= cone[j]
      cone[i] = c
      cut[i] = candidate[i] and need[i] >= 2 and (need[i] - 1) * cost(c) > _KERNEL_COST
    for i in range(n):  # cones under this pass's final cuts
      c = 1 << i
      for j in operands[i]:
        if not cut[j]:
          c |= cone[j]
      cone[i] = c
    kernels = [[] for _ in range(n)]
    for k in range(n):
      if not (cut[k] or k in roots_out):
        continue
      c = cone[k]
      while c:
        low = c & -c
        e = low.bit_length() - 1
        c ^= low
        kernels[e].append(k)
        for j in operands[e]:
          if cut[j]:
            kernels[j].append(k)
    need = [len(set(ks)) for ks in kernels]
  return tuple(cut)


def _partitioned(fn, model: Model, data: Data):
  """Evaluates `fn(model, data)` with the materialization points of `_partition`.

  The flattened jaxpr of `fn` and its cuts depend only on `fn`, the model's static structure
  (the treedef) and the shapes and dtypes of the inputs: they are computed once per such key
  (`_JAXPR_CACHE`), so that tracing the step again (a new env of the same task, another
  evaluation) only binds the equations.
  """
  leaves, treedef = jax.tree_util.tree_flatten((model, data))
  avals = tuple(jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x),
                                     weak_type=getattr(jax.typeof(x), "weak_type", False))
                for x in leaves)
  key = (fn, treedef, tuple((a.shape, str(a.dtype), a.weak_type) for a in avals),
         bool(jax.config.jax_enable_x64))
  cached = _JAXPR_CACHE.get(key)
  if cached is None:
    closed, out_shape = jax.make_jaxpr(
        lambda *xs: fn(*jax.tree_util.tree_unflatten(treedef, xs)), return_shape=True)(*avals)
    invars, outvars, eqns = _flatten_jaxpr(closed)
    cached = _JAXPR_CACHE[key] = (invars, outvars, eqns,
                                  jax.tree_util.tree_structure(out_shape),
                                  _partition(eqns, outvars))
  invars, outvars, eqns, out_tree, cut = cached

  ones = {}
  env = dict(zip(invars, leaves))
  read = lambda v: v[1] if isinstance(v, tuple) else env[v]
  for i, (prim, params, ins, outs, out_avals) in enumerate(eqns):
    res = prim.bind(*[read(v) for v in ins], **params)
    if not prim.multiple_results:
      res = [res]
    if cut[i]:
      dtype = out_avals[0].dtype
      if dtype not in ones:  # a 1 that XLA cannot fold away (time is finite)
        ones[dtype] = (data.time * 0 + 1).astype(dtype)
      res = [r / ones[dtype] for r in res]
    env.update(zip(outs, res))
  return jax.tree_util.tree_unflatten(out_tree, [read(v) for v in outvars])


# ----------------------------------------------------------------------------------------------
# Host side: validation and conversion.
# ----------------------------------------------------------------------------------------------


def _refuse(what: str) -> None:
  raise NotImplementedError(f"fused backend: {what} is not supported (use the mjx backend)")


def _name(m: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
  return mujoco.mj_id2name(m, obj, i) or f"#{i}"


def _could_collide(m: mujoco.MjModel) -> tuple[int, int] | None:
  """A pair of geoms that MuJoCo's broadphase filter would pass, or None.

  Mirrors MuJoCo's filters: contype/conaffinity masks, same weld body, parent-child (unless
  disabled; never with the world), both static, and explicit `<exclude>`s. Geometric distance is
  not considered: a pair that can touch at some configuration counts.
  """
  if m.npair:
    return int(m.pair_geom1[0]), int(m.pair_geom2[0])
  excluded = {(int(s >> 16), int(s & 0xFFFF)) for s in m.exclude_signature}
  filterparent = not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
  weld, parent = m.body_weldid, m.body_parentid
  for g1 in range(m.ngeom):
    for g2 in range(g1 + 1, m.ngeom):
      if not (m.geom_contype[g1] & m.geom_conaffinity[g2]
              or m.geom_contype[g2] & m.geom_conaffinity[g1]):
        continue
      b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
      w1, w2 = int(weld[b1]), int(weld[b2])
      if w1 == w2:
        continue
      wp1, wp2 = int(weld[parent[w1]]), int(weld[parent[w2]])
      if filterparent and w1 != 0 and w2 != 0 and (w1 == wp2 or w2 == wp1):
        continue
      if (min(b1, b2), max(b1, b2)) in excluded:
        continue
      return g1, g2
  return None


def _validate(m: mujoco.MjModel) -> None:
  """Raises NotImplementedError naming the first model feature the fused step does not implement."""
  D = mujoco.mjtDisableBit
  E = mujoco.mjtEnableBit
  dsbl = lambda bit: bool(m.opt.disableflags & bit)
  constraint_off = dsbl(D.mjDSBL_CONSTRAINT)

  if int(m.opt.integrator) not in _INTEGRATORS:
    _refuse(f"integrator {mujoco.mjtIntegrator(m.opt.integrator).name} (only Euler and RK4)")
  for bit in (E.mjENBL_SLEEP,):
    if m.opt.enableflags & bit:
      _refuse(f"enable flag {bit.name}")
  known = 0
  for bit in (E.mjENBL_OVERRIDE, E.mjENBL_ENERGY, E.mjENBL_FWDINV, E.mjENBL_INVDISCRETE,
              E.mjENBL_DIAGEXACT, E.mjENBL_IPC, E.mjENBL_SLEEP):
    known |= int(bit)
  if m.opt.enableflags & ~known:
    _refuse(f"enable flag {m.opt.enableflags & ~known:#x}")
  if m.opt.density or m.opt.viscosity or np.any(m.opt.wind):
    _refuse(f"fluid force (density {m.opt.density}, viscosity {m.opt.viscosity}, "
            f"wind {m.opt.wind.tolist()})")
  if m.opt.disableactuator:
    _refuse(f"a disabled actuator group (disableactuator={m.opt.disableactuator})")

  for j in range(m.njnt):
    if m.jnt_type[j] not in (_HINGE, _SLIDE):
      _refuse(f"joint type '{mujoco.mjtJoint(m.jnt_type[j]).name[6:].lower()}' "
              f"(joint '{_name(m, mujoco.mjtObj.mjOBJ_JOINT, j)}')")
    if np.any(m.jnt_stiffnesspoly[j]):
      _refuse(f"polynomial joint stiffness (joint '{_name(m, mujoco.mjtObj.mjOBJ_JOINT, j)}')")
    if m.jnt_actfrclimited[j]:
      _refuse(f"joint actuator force limit (joint '{_name(m, mujoco.mjtObj.mjOBJ_JOINT, j)}')")
    if m.jnt_limited[j] and not (constraint_off or dsbl(D.mjDSBL_LIMIT)):
      _refuse(f"joint limit (joint '{_name(m, mujoco.mjtObj.mjOBJ_JOINT, j)}' is limited; "
              "remove the range or disable the limit constraint)")
  for i in range(m.nv):
    if np.any(m.dof_dampingpoly[i]):
      _refuse(f"polynomial joint damping (dof {i})")
    if m.dof_frictionloss[i] > 0 and not (constraint_off or dsbl(D.mjDSBL_FRICTIONLOSS)):
      _refuse(f"joint friction loss (dof {i}, frictionloss {m.dof_frictionloss[i]})")
  # Contacts first: a model with contacts is refused for them, whatever else it has.
  if not (constraint_off or dsbl(D.mjDSBL_CONTACT)):
    pair = _could_collide(m)
    if pair is not None:
      g1, g2 = (_name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in pair)
      _refuse(f"contact (geoms '{g1}' and '{g2}' could collide; set their contype/conaffinity "
              "to 0 or disable contacts with <flag contact=\"disable\"/>)")
  for b in range(m.nbody):
    if m.body_mocapid[b] >= 0:
      _refuse(f"mocap body (body '{_name(m, mujoco.mjtObj.mjOBJ_BODY, b)}')")
    if m.body_gravcomp[b]:
      _refuse(f"gravity compensation (body '{_name(m, mujoco.mjtObj.mjOBJ_BODY, b)}')")
  if m.neq and not (constraint_off or dsbl(D.mjDSBL_EQUALITY)):
    _refuse(f"equality constraint ({m.neq}, first '{_name(m, mujoco.mjtObj.mjOBJ_EQUALITY, 0)}')")
  for name in ("nflex", "nplugin"):
    if getattr(m, name):
      _refuse(f"{name[1:]} ({name}={getattr(m, name)})")  # flex, plugin
  if m.nsensor and not dsbl(D.mjDSBL_SENSOR):
    _refuse(f"sensor ({m.nsensor}, first '{_name(m, mujoco.mjtObj.mjOBJ_SENSOR, 0)}'; "
            "the fused Data has no sensordata)")
  if m.na:
    _refuse(f"actuator activation (na={m.na})")

  for t in range(m.ntendon):
    tname = _name(m, mujoco.mjtObj.mjOBJ_TENDON, t)
    adr, num = m.tendon_adr[t], m.tendon_num[t]
    types = m.wrap_type[adr:adr + num]
    if np.any(types != int(mujoco.mjtWrap.mjWRAP_JOINT)):
      _refuse(f"spatial tendon (tendon '{tname}')")
    if m.tendon_limited[t] and not (constraint_off or dsbl(D.mjDSBL_LIMIT)):
      _refuse(f"tendon limit (tendon '{tname}')")
    if m.tendon_frictionloss[t] > 0 and not (constraint_off or dsbl(D.mjDSBL_FRICTIONLOSS)):
      _refuse(f"tendon friction loss (tendon '{tname}')")
    if m.tendon_armature[t]:
      _refuse(f"tendon armature (tendon '{tname}')")
    if np.any(m.tendon_stiffnesspoly[t]) or np.any(m.tendon_dampingpoly[t]):
      _refuse(f"polynomial tendon stiffness or damping (tendon '{tname}')")
    if m.tendon_actfrclimited[t]:
      _refuse(f"tendon actuator force limit (tendon '{tname}')")

  trn_ok = {int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT),
            int(mujoco.mjtTrn.mjTRN_TENDON)}
  for a in range(m.nu):
    aname = _name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
    if int(m.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE):
      _refuse(f"actuator dynamics {mujoco.mjtDyn(m.actuator_dyntype[a]).name} "
              f"(actuator '{aname}'; only motors)")
    if int(m.actuator_gaintype[a]) != int(mujoco.mjtGain.mjGAIN_FIXED):
      _refuse(f"actuator gain {mujoco.mjtGain(m.actuator_gaintype[a]).name} "
              f"(actuator '{aname}'; only motors)")
    if int(m.actuator_biastype[a]) != int(mujoco.mjtBias.mjBIAS_NONE):
      _refuse(f"actuator bias {mujoco.mjtBias(m.actuator_biastype[a]).name} "
              f"(actuator '{aname}'; only motors)")
    if int(m.actuator_trntype[a]) not in trn_ok:
      _refuse(f"actuator transmission {mujoco.mjtTrn(m.actuator_trntype[a]).name} "
              f"(actuator '{aname}')")
    if m.actuator_ctrlnum[a] != 1 or m.actuator_ctrladr[a] != a:
      _refuse(f"multi-control actuator (actuator '{aname}')")
    if (m.actuator_damping[a] or m.actuator_armature[a] or np.any(m.actuator_dampingpoly[a])):
      _refuse(f"actuator damping or armature (actuator '{aname}')")
    if m.actuator_delay[a] or np.any(m.actuator_history[a]):
      _refuse(f"actuator delay (actuator '{aname}')")


def _rot_tables(axis: Vec) -> tuple[Mat, Mat, Mat]:
  """Rodrigues' formula as constant tables: `Rot(a, t) = a a^T + (1 - a a^T) cos t + [a]x sin t`."""
  a = np.asarray(axis)
  outer = np.outer(a, a)
  cross = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
  return _cmat(outer), _cmat(np.eye(3) - outer), _cmat(cross)


def _tree(m: mujoco.MjModel) -> _Tree:
  bodies = []
  for b in range(1, m.nbody):
    joints = []
    for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
      axis = _cvec(m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j]))
      joints.append(_Joint(
          id=j, hinge=bool(m.jnt_type[j] == _HINGE), qposadr=int(m.jnt_qposadr[j]),
          dofadr=int(m.jnt_dofadr[j]), axis=axis, pos=_cvec(m.jnt_pos[j]),
          qpos0=_clean(m.qpos0[m.jnt_qposadr[j]]), **dict(zip(("outer", "cosc", "sinc"),
                                                              _rot_tables(axis)))))
    parent = int(m.body_parentid[b])
    rot = _cmat(_quat2mat(m.body_quat[b]))
    irot = _cmat(_quat2mat(m.body_iquat[b]))
    bodies.append(_Body(
        id=b, parent=parent,
        # A root body's origin is its tree's reference point (see the module docstring).
        pos=_ZERO3 if parent == 0 else _cvec(m.body_pos[b]),
        rot=None if rot == _EYE3 else rot, irot=None if irot == _EYE3 else irot,
        joints=tuple(joints)))

  tendons = []
  for t in range(m.ntendon):
    adr, num = m.tendon_adr[t], m.tendon_num[t]
    terms = tuple((int(m.jnt_qposadr[m.wrap_objid[w]]), int(m.jnt_dofadr[m.wrap_objid[w]]),
                   _clean(m.wrap_prm[w])) for w in range(adr, adr + num))
    tendons.append(_Tendon(id=t, terms=terms))

  actuators = []
  for a in range(m.nu):
    target = int(m.actuator_trnid[a, 0])
    if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_TENDON):
      dofs = tuple((dof, coef) for _, dof, coef in tendons[target].terms)
    else:
      dofs = ((int(m.jnt_dofadr[target]), 1.0),)
    actuators.append(_Actuator(
        id=a, dofs=dofs, ctrllimited=bool(m.actuator_ctrllimited[a]),
        forcelimited=bool(m.actuator_forcelimited[a])))

  return _Tree(
      nq=m.nq, nv=m.nv, nu=m.nu, nbody=m.nbody, njnt=m.njnt, ntendon=m.ntendon,
      bodies=tuple(bodies), dof_parent=tuple(int(p) for p in m.dof_parentid),
      dof_body=tuple(int(b) for b in m.dof_bodyid),
      dof_hinge=tuple(bool(m.jnt_type[j] == _HINGE) for j in m.dof_jntid),
      jnt_qposadr=tuple(int(a) for a in m.jnt_qposadr),
      jnt_dofadr=tuple(int(a) for a in m.jnt_dofadr),
      tendons=tuple(tendons), actuators=tuple(actuators))


def put_model(m: mujoco.MjModel, *, partition: bool = True) -> Model:
  """Builds the fused model of an MjModel, on the host.

  Arrays take JAX's default float dtype (float32, or float64 under `jax_enable_x64`), as MJX does.

  Args:
    m: a compiled MuJoCo model.
    partition: see `Model.partition` (keep True under `vmap`; False for a single unbatched env).

  Returns:
    The fused model.

  Raises:
    NotImplementedError: naming the first feature of `m` that the fused step does not implement
      (joint types other than hinge and slide, contacts, equality constraints, limits, friction loss,
      non-motor actuators, spatial tendons, integrators other than Euler and RK4, ...).
  """
  _validate(m)
  f = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64))
  return Model(
      tree=_tree(m),
      opt=Option(timestep=f(m.opt.timestep), gravity=f(m.opt.gravity),
                 integrator=int(m.opt.integrator), disableflags=int(m.opt.disableflags)),
      body_mass=f(m.body_mass), body_inertia=f(m.body_inertia), body_ipos=f(m.body_ipos),
      dof_damping=f(m.dof_damping), dof_armature=f(m.dof_armature),
      jnt_stiffness=f(m.jnt_stiffness), qpos_spring=f(m.qpos_spring),
      tendon_stiffness=f(m.tendon_stiffness).reshape(m.ntendon),
      tendon_damping=f(m.tendon_damping).reshape(m.ntendon),
      tendon_lengthspring=f(m.tendon_lengthspring).reshape(m.ntendon, 2),
      actuator_gear=f(m.actuator_gear).reshape(m.nu, 6),
      actuator_gainprm=f(m.actuator_gainprm).reshape(m.nu, mujoco.mjNGAIN),
      actuator_ctrlrange=f(m.actuator_ctrlrange).reshape(m.nu, 2),
      actuator_forcerange=f(m.actuator_forcerange).reshape(m.nu, 2),
      partition=bool(partition),
  )


def make_data(model: Model, qpos: ArrayLike | None = None, qvel: ArrayLike | None = None) -> Data:
  """The initial state: `qpos0` (or `qpos`), at rest (or `qvel`), zero inputs, time 0.

  Args:
    model: the fused model; its float dtype is the data's.
    qpos: optional `[nq]` initial positions (default: the model's qpos0).
    qvel: optional `[nv]` initial velocities (default: zeros).

  Raises:
    ValueError: `qpos` or `qvel` has the wrong shape.
  """
  t = model.tree
  dtype = model.body_mass.dtype

  def array(x):
    if isinstance(x, jax.Array):
      return jnp.asarray(x, dtype)
    # A copy: on CPU `jnp.asarray` may alias a NumPy buffer such as `MjData.qpos`, which mj_step
    # then changes under the (asynchronously running) JAX computation.
    return jnp.array(np.array(x, dtype=np.float64, copy=True), dtype)

  if qpos is None:
    qpos = np.zeros(t.nq)
    for b in t.bodies:
      for j in b.joints:
        qpos[j.qposadr] = j.qpos0
  qpos = array(qpos)
  qvel = jnp.zeros(t.nv, dtype) if qvel is None else array(qvel)
  if qpos.shape != (t.nq,) or qvel.shape != (t.nv,):
    raise ValueError(f"qpos, qvel: got shapes {qpos.shape}, {qvel.shape}, expected "
                     f"({t.nq},), ({t.nv},)")
  return Data(qpos=qpos, qvel=qvel, ctrl=jnp.zeros(t.nu, dtype),
              qfrc_applied=jnp.zeros(t.nv, dtype), time=jnp.zeros((), dtype),
              qacc=jnp.zeros(t.nv, dtype))


# ----------------------------------------------------------------------------------------------
# The step, unrolled over the tree. Lists indexed by body id / dof address hold scalars.
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Kin:
  """Per-body and per-dof kinematics of one configuration (trace-time container, not a pytree)."""

  rot: list  # [nbody] world rotation (Mat)
  pos: list  # [nbody] origin relative to the tree's reference point (Vec)
  cdof: list  # [nv] motion subspace (angular Vec, linear Vec) about the reference point
  inert: list  # [nbody] spatial inertia (m, h Vec, J (xx, yy, zz, xy, xz, yz)) about the reference


def _kinematics(model: Model, qpos: Sequence[Scalar]) -> _Kin:
  t = model.tree
  rot = [None] * t.nbody
  pos = [None] * t.nbody
  cdof = [None] * t.nv
  inert = [None] * t.nbody
  rot[0], pos[0] = _EYE3, _ZERO3
  for b in t.bodies:
    R = rot[b.parent] if b.parent else _EYE3
    p = _vadd(pos[b.parent], _matvec(R, b.pos)) if b.parent else _ZERO3
    if b.rot is not None:
      R = _matmul(R, b.rot)
    for j in b.joints:
      axis = _matvec(R, j.axis)
      q = qpos[j.qposadr]
      q = _sub(q, j.qpos0)
      if j.hinge:
        anchor = _vadd(p, _matvec(R, j.pos))
        cdof[j.dofadr] = (axis, _cross(anchor, axis))
        s, c = _sincos(q)
        rloc = tuple(tuple(_add(_add(j.outer[r][k], _mul(j.cosc[r][k], c)), _mul(j.sinc[r][k], s))
                           for k in range(3)) for r in range(3))
        R = _matmul(R, rloc)
        p = _vsub(anchor, _matvec(R, j.pos))
      else:
        cdof[j.dofadr] = (_ZERO3, axis)
        p = _vadd(p, _vscale(axis, q))
    rot[b.id], pos[b.id] = R, p

    # Spatial inertia about the reference point.
    m = model.body_mass[b.id]
    c = _vadd(p, _matvec(R, tuple(model.body_ipos[b.id, k] for k in range(3))))
    Ri = R if b.irot is None else _matmul(R, b.irot)
    d = tuple(model.body_inertia[b.id, k] for k in range(3))
    # R diag(d) R^T, entries (xx, yy, zz, xy, xz, yz).
    idx = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    Iw = [_sum(*(_mul(_mul(Ri[r][k], Ri[s][k]), d[k]) for k in range(3))) for r, s in idx]
    h = _vscale(c, m)
    # J = Iw + m (|c|^2 1 - c c^T): diagonal adds the other two components of h.c.
    hc = tuple(_mul(h[k], c[k]) for k in range(3))
    J = (_add(Iw[0], _add(hc[1], hc[2])), _add(Iw[1], _add(hc[0], hc[2])),
         _add(Iw[2], _add(hc[0], hc[1])),
         _sub(Iw[3], _mul(h[0], c[1])), _sub(Iw[4], _mul(h[0], c[2])), _sub(Iw[5], _mul(h[1], c[2])))
    inert[b.id] = (m, h, J)
  return _Kin(rot=rot, pos=pos, cdof=cdof, inert=inert)


def _inert_add(a, b):
  return (_add(a[0], b[0]), _vadd(a[1], b[1]), tuple(_add(x, y) for x, y in zip(a[2], b[2])))


def _inert_mul(inert, mot):
  """Spatial inertia times motion: `(J w + h x v, m v + w x h)`."""
  m, h, J = inert
  w, v = mot
  Jw = (_sum(_mul(J[0], w[0]), _mul(J[3], w[1]), _mul(J[4], w[2])),
        _sum(_mul(J[3], w[0]), _mul(J[1], w[1]), _mul(J[5], w[2])),
        _sum(_mul(J[4], w[0]), _mul(J[5], w[1]), _mul(J[2], w[2])))
  return _vadd(Jw, _cross(h, v)), _vadd(_vscale(v, m), _cross(w, h))


def _cross_motion(a, b):
  """Spatial motion cross product `a x b`."""
  return _cross(a[0], b[0]), _vadd(_cross(a[0], b[1]), _cross(a[1], b[0]))


def _cross_force(a, f):
  """Spatial force cross product `a x* f`."""
  return _vadd(_cross(a[0], f[0]), _cross(a[1], f[1])), _cross(a[0], f[1])


def _sdot(a, b) -> Scalar:
  return _add(_dot(a[0], b[0]), _dot(a[1], b[1]))


def _sadd(a, b):
  return _vadd(a[0], b[0]), _vadd(a[1], b[1])


def _ancestors(t: _Tree, i: int):
  """Dof i and the dofs on its path to the root, deepest first."""
  while i >= 0:
    yield i
    i = t.dof_parent[i]


def _mass_matrix(model: Model, kin: _Kin) -> dict:
  """CRBA: `{(i, j): M_ij}` for j on i's path to the root (the nonzeros of the lower triangle)."""
  t = model.tree
  comp = list(kin.inert)
  for b in reversed(t.bodies):
    if b.parent:
      comp[b.parent] = _inert_add(comp[b.parent], comp[b.id])
  M = {}
  for i in range(t.nv):
    F = _inert_mul(comp[t.dof_body[i]], kin.cdof[i])
    for j in _ancestors(t, i):
      M[i, j] = _sdot(kin.cdof[j], F)
  for i in range(t.nv):
    M[i, i] = _add(M[i, i], model.dof_armature[i])
  return M


def _bias(model: Model, kin: _Kin, qvel: Sequence[Scalar]) -> list:
  """RNEA with zero acceleration: Coriolis, centrifugal and gravity forces `[nv]`."""
  t = model.tree
  if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
    a0 = (_ZERO3, _ZERO3)
  else:
    a0 = (_ZERO3, tuple(-model.opt.gravity[k] for k in range(3)))
  vel = [None] * t.nbody
  acc = [None] * t.nbody
  frc = [None] * t.nbody
  vel[0], acc[0] = (_ZERO3, _ZERO3), a0
  for b in t.bodies:
    v, a = vel[b.parent] if b.parent else vel[0], acc[b.parent] if b.parent else a0
    for j in b.joints:
      s = kin.cdof[j.dofadr]
      qd = qvel[j.dofadr]
      # d/dt cdof = v x cdof (v before this joint's own motion; the same after, as s x s = 0).
      a = _sadd(a, tuple(_vscale(x, qd) for x in _cross_motion(v, s)))
      v = _sadd(v, tuple(_vscale(x, qd) for x in s))
    vel[b.id], acc[b.id] = v, a
    frc[b.id] = _sadd(_inert_mul(kin.inert[b.id], a),
                      _cross_force(v, _inert_mul(kin.inert[b.id], v)))
  for b in reversed(t.bodies):
    if b.parent:
      frc[b.parent] = _sadd(frc[b.parent], frc[b.id])
  return [_sdot(kin.cdof[i], frc[t.dof_body[i]]) for i in range(t.nv)]


def _applied(model: Model, qpos, qvel, ctrl, qfrc_applied) -> list:
  """Passive, actuator and user forces `[nv]` (everything but the bias)."""
  t = model.tree
  D = mujoco.mjtDisableBit
  flags = model.opt.disableflags
  frc = [qfrc_applied[i] for i in range(t.nv)]
  if not flags & D.mjDSBL_SPRING:
    for b in t.bodies:
      for j in b.joints:
        k = model.jnt_stiffness[j.id]
        frc[j.dofadr] = _sub(frc[j.dofadr],
                             _mul(k, _sub(qpos[j.qposadr], model.qpos_spring[j.qposadr])))
  if not flags & D.mjDSBL_DAMPER:
    for i in range(t.nv):
      frc[i] = _sub(frc[i], _mul(model.dof_damping[i], qvel[i]))
  for ten in t.tendons:
    f = 0.0
    if not flags & D.mjDSBL_SPRING:
      length = _sum(*(_mul(c, qpos[qa]) for qa, _, c in ten.terms))
      lower = model.tendon_lengthspring[ten.id, 0]
      upper = model.tendon_lengthspring[ten.id, 1]
      k = model.tendon_stiffness[ten.id]
      # MuJoCo's dead band: no force while lower <= length <= upper.
      f = jnp.where(length < lower, k * (lower - length),
                    jnp.where(length > upper, k * (upper - length), 0.0))
    if not flags & D.mjDSBL_DAMPER:
      velocity = _sum(*(_mul(c, qvel[da]) for _, da, c in ten.terms))
      f = _sub(f, _mul(model.tendon_damping[ten.id], velocity))
    for _, da, c in ten.terms:
      frc[da] = _add(frc[da], _mul(c, f))
  if not flags & D.mjDSBL_ACTUATION:
    for act in t.actuators:
      u = ctrl[act.id]
      if act.ctrllimited and not flags & D.mjDSBL_CLAMPCTRL:
        u = jnp.clip(u, model.actuator_ctrlrange[act.id, 0], model.actuator_ctrlrange[act.id, 1])
      force = _mul(model.actuator_gainprm[act.id, 0], u)
      if act.forcelimited:
        force = jnp.clip(force, model.actuator_forcerange[act.id, 0],
                         model.actuator_forcerange[act.id, 1])
      force = _mul(model.actuator_gear[act.id, 0], force)
      for da, c in act.dofs:
        frc[da] = _add(frc[da], _mul(c, force))
  return frc


def _solve(t: _Tree, M: dict, f: Sequence[Scalar]) -> list:
  """Solves `M x = f` by MuJoCo's tree-sparse `M = L^T D L` (`mj_factorI`, `mj_solveLD`)."""
  M = dict(M)
  inv_d = [None] * t.nv
  for k in reversed(range(t.nv)):
    inv_d[k] = 1.0 / M[k, k]
    for i in _ancestors(t, t.dof_parent[k]):
      tmp = M[k, i]
      for j in _ancestors(t, i):
        M[i, j] = _sub(M[i, j], _mul(_mul(tmp, inv_d[k]), M[k, j]))
      M[k, i] = _mul(tmp, inv_d[k])
  x = list(f)
  for k in reversed(range(t.nv)):  # x = L^-T x
    for i in _ancestors(t, t.dof_parent[k]):
      x[i] = _sub(x[i], _mul(M[k, i], x[k]))
  x = [_mul(x[k], inv_d[k]) for k in range(t.nv)]
  for k in range(t.nv):  # x = L^-1 x
    for i in _ancestors(t, t.dof_parent[k]):
      x[k] = _sub(x[k], _mul(M[k, i], x[i]))
  return x


def _acceleration(model: Model, qpos, qvel, ctrl, qfrc_applied, implicit_damping: bool) -> list:
  """`M^-1 qfrc` (or `(M + h D)^-1 qfrc`), as a list of `[nv]` scalars."""
  kin = _kinematics(model, qpos)
  M = _mass_matrix(model, kin)
  if implicit_damping:
    h = model.opt.timestep
    for i in range(model.tree.nv):
      M[i, i] = _add(M[i, i], _mul(h, model.dof_damping[i]))
  bias = _bias(model, kin, qvel)
  frc = _applied(model, qpos, qvel, ctrl, qfrc_applied)
  return _solve(model.tree, M, [_sub(f, b) for f, b in zip(frc, bias)])


def _unstack(x: jax.Array, n: int) -> list:
  return [x[i] for i in range(n)]


def _stack(xs: Sequence[Scalar], like: jax.Array) -> jax.Array:
  if not xs:
    return jnp.zeros((0,), like.dtype)
  return jnp.stack([jnp.broadcast_to(jnp.asarray(x, like.dtype), like.shape[1:]) for x in xs])


def _step(model: Model, data: Data) -> Data:
  """The step as plain scalar expressions (see `step`)."""
  t = model.tree
  h = model.opt.timestep
  qpos, qvel = _unstack(data.qpos, t.nq), _unstack(data.qvel, t.nv)
  ctrl, qfrc_applied = _unstack(data.ctrl, t.nu), _unstack(data.qfrc_applied, t.nv)
  if model.opt.integrator == EULER:
    # MuJoCo integrates dof damping implicitly unless eulerdamp or the damper itself is disabled.
    implicit = not model.opt.disableflags & (mujoco.mjtDisableBit.mjDSBL_EULERDAMP
                                             | mujoco.mjtDisableBit.mjDSBL_DAMPER)
    qacc = _acceleration(model, qpos, qvel, ctrl, qfrc_applied, implicit)
    qvel_new = [_add(v, _mul(h, a)) for v, a in zip(qvel, qacc)]
    qpos_new = list(qpos)
    for i, qa in enumerate(_dof_qposadr(t)):  # hinge and slide: one qpos per dof
      qpos_new[qa] = _add(qpos[qa], _mul(h, qvel_new[i]))
  else:  # RK4, MuJoCo's mj_RungeKutta(m, d, 4)
    qpos_new, qvel_new, qacc = _rk4(model, qpos, qvel, ctrl, qfrc_applied)
  return data.replace(qpos=_stack(qpos_new, data.qpos), qvel=_stack(qvel_new, data.qvel),
                      time=data.time + h, qacc=_stack(qacc, data.qacc))


def step(model: Model, data: Data) -> Data:
  """Advances the simulation by one physics step (`mj_step` for the supported models).

  Pure and unbatched: the caller `jax.vmap`s over envs (and over randomized `Model` fields with
  `in_axes`) and jits. The plain scalar expressions are evaluated in kernels chosen by
  `_partitioned`, so that XLA:CPU computes each value once.

  Args:
    model: the fused model.
    data: `Data` of one env; `ctrl` and `qfrc_applied` are held over the step.

  Returns:
    The data after one step of `model.opt.timestep`.
  """
  return _partitioned(_step, model, data) if model.partition else _step(model, data)


def _dof_qposadr(t: _Tree) -> list:
  return [t.jnt_qposadr[t.jnt_dofadr.index(i)] for i in range(t.nv)]


def _rk4(model: Model, qpos, qvel, ctrl, qfrc_applied):
  t = model.tree
  h = model.opt.timestep
  qadr = _dof_qposadr(t)
  acc = lambda qp, qv: _acceleration(model, qp, qv, ctrl, qfrc_applied, False)

  def positions(dv: Sequence[Scalar], scale: Scalar) -> list:
    out = list(qpos)
    for i in range(t.nv):
      out[qadr[i]] = _add(qpos[qadr[i]], _mul(scale, dv[i]))
    return out

  # Stage k evaluates the derivative at X_k = X_0 + h a_k F_{k-1}; the step is X_0 + h sum b_k F_k.
  v1 = list(qvel)
  a1 = acc(qpos, v1)
  v2 = [_add(v, _mul(0.5 * h, a)) for v, a in zip(qvel, a1)]
  a2 = acc(positions(v1, 0.5 * h), v2)
  v3 = [_add(v, _mul(0.5 * h, a)) for v, a in zip(qvel, a2)]
  a3 = acc(positions(v2, 0.5 * h), v3)
  v4 = [_add(v, _mul(h, a)) for v, a in zip(qvel, a3)]
  a4 = acc(positions(v3, h), v4)
  vsum = [_sum(_mul(1 / 6, w1), _mul(1 / 3, w2), _mul(1 / 3, w3), _mul(1 / 6, w4))
          for w1, w2, w3, w4 in zip(v1, v2, v3, v4)]
  asum = [_sum(_mul(1 / 6, b1), _mul(1 / 3, b2), _mul(1 / 3, b3), _mul(1 / 6, b4))
          for b1, b2, b3, b4 in zip(a1, a2, a3, a4)]
  qvel_new = [_add(v, _mul(h, a)) for v, a in zip(qvel, asum)]
  return positions(vsum, h), qvel_new, asum


def _forward(model: Model, data: Data) -> Data:
  t = model.tree
  qacc = _acceleration(model, _unstack(data.qpos, t.nq), _unstack(data.qvel, t.nv),
                       _unstack(data.ctrl, t.nu), _unstack(data.qfrc_applied, t.nv), False)
  return data.replace(qacc=_stack(qacc, data.qacc))


def forward(model: Model, data: Data) -> Data:
  """Sets `data.qacc` to MuJoCo's explicit acceleration `M^-1 qfrc` at the current state.

  The same as `mj_forward`'s `qacc` for the supported models (no implicit damping).
  """
  return _partitioned(_forward, model, data) if model.partition else _forward(model, data)


def mass_matrix(model: Model, qpos: jax.Array) -> jax.Array:
  """The joint-space inertia matrix `M(qpos)` including armature (`mj_fullM`), `[nv, nv]`."""
  t = model.tree
  M = _mass_matrix(model, _kinematics(model, _unstack(qpos, t.nq)))
  rows = [[M.get((i, j), M.get((j, i), 0.0)) for j in range(t.nv)] for i in range(t.nv)]
  return jnp.stack([_stack(r, qpos) for r in rows]) if t.nv else jnp.zeros((0, 0), qpos.dtype)


def bias_force(model: Model, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
  """Coriolis, centrifugal and gravity forces `qfrc_bias` (MuJoCo's name), `[nv]`."""
  t = model.tree
  kin = _kinematics(model, _unstack(qpos, t.nq))
  return _stack(_bias(model, kin, _unstack(qvel, t.nv)), qvel)
