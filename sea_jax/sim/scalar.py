"""Trace-time scalar algebra: the arm's kinematics and dynamics as unrolled scalar expressions.

A scalar is a Python float (a constant of the model, folded at trace time: multiplying by 0 or 1
adds no operation) or a traced array (`[]`-shaped, `[num_envs]` under `vmap`). Vectors are tuples
of 3 scalars, matrices tuples of 3 rows. Written this way, a batched computation is elementwise
only: XLA:CPU emits it as vectorized loop fusions, where `[..., 3, 3]` matrix products under
`vmap` would be batched `dot` calls of 3x3 matrices, each its own kernel. The fused physics
backend (`sea_jax.sim.fused`) and the gravity torque of `sea_jax.sim.dynamics` are built on it.
"""

from __future__ import annotations

import math
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np

Scalar = Union[float, jax.Array]
Vec = tuple  # (Scalar, Scalar, Scalar)
Mat = tuple  # (Vec, Vec, Vec), rows


def const(x) -> bool:
  return isinstance(x, (int, float))


def add(a: Scalar, b: Scalar) -> Scalar:
  if const(a) and const(b):
    return a + b
  if const(a) and a == 0:
    return b
  if const(b) and b == 0:
    return a
  return a + b


def sub(a: Scalar, b: Scalar) -> Scalar:
  if const(a) and const(b):
    return a - b
  if const(b) and b == 0:
    return a
  if const(a) and a == 0:
    return -b
  return a - b


def mul(a: Scalar, b: Scalar) -> Scalar:
  if const(a) and const(b):
    return a * b
  for c, x in ((a, b), (b, a)):
    if const(c):
      if c == 0:
        return 0.0
      if c == 1:
        return x
      if c == -1:
        return -x
  return a * b


def add_all(*xs: Scalar) -> Scalar:
  out = 0.0
  for x in xs:
    out = add(out, x)
  return out


def dot(u: Vec, v: Vec) -> Scalar:
  return add_all(*(mul(a, b) for a, b in zip(u, v)))


def vadd(u: Vec, v: Vec) -> Vec:
  return tuple(add(a, b) for a, b in zip(u, v))


def vsub(u: Vec, v: Vec) -> Vec:
  return tuple(sub(a, b) for a, b in zip(u, v))


def vscale(u: Vec, s: Scalar) -> Vec:
  return tuple(mul(a, s) for a in u)


def cross(u: Vec, v: Vec) -> Vec:
  return (sub(mul(u[1], v[2]), mul(u[2], v[1])),
          sub(mul(u[2], v[0]), mul(u[0], v[2])),
          sub(mul(u[0], v[1]), mul(u[1], v[0])))


def matvec(R: Mat, v: Vec) -> Vec:
  return tuple(dot(row, v) for row in R)


def matmul(A: Mat, B: Mat) -> Mat:
  cols = tuple(zip(*B))
  return tuple(tuple(dot(row, col) for col in cols) for row in A)


def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
  """`(sin x, cos x)` as polynomials, within 1-2 ulp of `jnp.sin`, `jnp.cos` for |x| < 1e4.

  XLA:CPU lowers `sin` and `cos` to scalar libm calls (about 40 times the cost of a vectorized
  multiply-add here), which would be a third of the step. This is Cephes' `sinf`/`cosf` (float32)
  and `sin`/`cos` (float64): reduction to `r = x - k pi/2`, `|r| <= pi/4`, in three parts
  (Cody-Waite), minimax polynomials in `r`, and the quadrant `k mod 4` by selects.
  """
  if x.dtype == jnp.float64:
    p1, p2, p3 = 1.57079632673412561417e+00, 6.07710050650619224932e-11, 2.02226624879595063154e-21
    sc = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
          -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
    cc = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
          2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)
  else:
    p1, p2, p3 = 1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8
    sc = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
    cc = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
  k = jnp.round(x * (2 / math.pi))
  r = ((x - k * p1) - k * p2) - k * p3
  z = r * r
  ps, pc = sc[0], cc[0]
  for a in sc[1:]:
    ps = ps * z + a
  for a in cc[1:]:
    pc = pc * z + a
  s = r + r * z * ps
  c = 1.0 - 0.5 * z + z * z * pc
  quadrant = k - 4.0 * jnp.floor(k * 0.25)  # k mod 4, in {0, 1, 2, 3}
  odd = (quadrant == 1.0) | (quadrant == 3.0)
  sin = jnp.where(odd, c, s)
  cos = jnp.where(odd, s, c)
  sin = jnp.where(quadrant >= 2.0, -sin, sin)
  cos = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos, cos)
  return sin, cos


ZERO3 = (0.0, 0.0, 0.0)
EYE3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def clean(x: float) -> float:
  """A host constant with round-off snapped to 0 and +-1, so the folding above sees exact values."""
  x = float(x)
  for c in (0.0, 1.0, -1.0):
    if abs(x - c) < 1e-12:
      return c
  return x


def cvec(v) -> Vec:
  return tuple(clean(x) for x in v)


def cmat(R) -> Mat:
  return tuple(cvec(row) for row in np.asarray(R).reshape(3, 3))
