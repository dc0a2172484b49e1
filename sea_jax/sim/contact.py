"""Contact normal forces, as MuJoCo computes them, from MJX and from native MuJoCo data.

MuJoCo solves for constraint forces `efc_force` in its own coordinates: a contact of dimension
`condim` (3 here: normal and two frictional directions) has `2 (condim - 1)` rows under the default
pyramidal friction cone, the forces along the cone's edges, or `condim` rows under the elliptic
cone, the first of which is the normal force. The contact's normal force `f_n` is

    pyramidal:  f_n = sum_k efc_force[adr + k],  k = 0 .. 2 (condim - 1) - 1
    elliptic:   f_n = efc_force[adr],

the first component of what `mujoco.mj_contactForce` returns in the contact frame (a test checks
this against it). MJX keeps its contacts, and their rows, in its JAX implementation's part of the
data (`Data._impl`); MJX's public API has no accessor for them (`mjx._src.support.contact_force`
does this for one contact but is private), hence the attribute access here. Its contacts have a
fixed layout (every candidate pair always has its contact and rows; one out of reach has zero force),
so their addresses are static numpy arrays and the forces are one gather.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


def _rows(cone: int, dim: np.ndarray) -> np.ndarray:
  """Rows per contact that sum to its normal force."""
  if int(cone) == int(mujoco.mjtCone.mjCONE_ELLIPTIC):
    return np.ones_like(dim)
  return np.where(dim == 1, 1, 2 * (dim - 1))


def normal_forces(m, d) -> jax.Array:
  """Normal force of each contact of MJX data (0 for a candidate contact that is not touching), N.

  Args:
    m: `mjx.Model`.
    d: `mjx.Data` after a step (or `mjx.forward`).

  Returns:
    `[ncon]` normal forces (`ncon`: MJX's fixed number of candidate contacts; may be 0).
  """
  contact = d._impl.contact
  adr = np.asarray(contact.efc_address)
  if adr.size == 0:
    return jnp.zeros((0,), d.qpos.dtype)
  n = _rows(m.opt.cone, np.asarray(contact.dim))
  # [ncon, max rows] gather with a mask: the rows of contact i are adr[i] .. adr[i] + n[i] - 1.
  k = np.arange(int(n.max()))
  rows = np.where(k[None] < n[:, None], adr[:, None] + k[None], 0)
  mask = (k[None] < n[:, None]) & (adr[:, None] >= 0)
  return jnp.sum(jnp.where(mask, d._impl.efc_force[rows], 0.0), axis=1)


def max_normal_force(m, d) -> jax.Array:
  """The largest contact normal force in MJX data, N (0 without contacts); a scalar."""
  f = normal_forces(m, d)
  return jnp.max(f, initial=0.0) if f.shape[0] else jnp.zeros((), d.qpos.dtype)


def native_normal_forces(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
  """`[ncon]` normal force of each active contact of native MuJoCo data, by `mj_contactForce`, N."""
  out = np.zeros(d.ncon)
  f = np.zeros(6)
  for i in range(d.ncon):
    mujoco.mj_contactForce(m, d, i, f)
    out[i] = f[0]
  return out
