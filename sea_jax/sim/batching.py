"""A tracing aid for loops under `vmap`: a loop's initial carry batched from the start."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def batched_like(tree, anchor: jax.Array):
  """`tree` with each leaf made to depend on `anchor` (a value of the loop's inputs), adding 0.

  `lax.scan`'s and `lax.while_loop`'s batching rules find which carries are batched one pass at
  a time: a carry that starts unbatched (a counter, a flag, the physics state's `ctrl` or `qacc`)
  and becomes batched in the body costs another batching of the whole body, and for a body
  holding the physics step each pass is seconds of tracing. Under `vmap`, a carry passed through
  this is batched wherever `anchor` is, so the body is batched once. The values are unchanged
  (`x + 0`, `b | False`), and where nothing is batched XLA folds the added zero away.

  Args:
    tree: a pytree of arrays (floating, integer or boolean).
    anchor: a scalar from the loop's inputs (e.g. the first entry of its start state).
  """
  zero = jnp.where(jnp.isfinite(anchor), anchor - anchor, 0)

  def tie(a):
    a = jnp.asarray(a)
    if jnp.issubdtype(a.dtype, jnp.floating):
      return a + zero.astype(a.dtype)
    if a.dtype == jnp.bool_:
      return a | (zero > 0)
    return a + (zero > 0).astype(a.dtype)

  return jax.tree.map(tie, tree)
