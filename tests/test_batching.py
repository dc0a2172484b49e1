"""`sim.batching.batched_like`: a loop's carry batched from the start, its values unchanged."""

from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

from sea_jax.sim import batching


def _loop(x0, tie):
  """A while loop whose counter, flag and accumulator start unbatched."""

  def body(c):
    i, done, acc, x = c
    x = 0.5 * x + 1.0
    acc = acc + x
    return i + 1, done | (acc > 3.0), acc, x

  carry = (jnp.int32(0), jnp.bool_(False), jnp.float32(0.0), x0)
  if tie:
    carry = batching.batched_like(carry, x0)
  return jax.lax.while_loop(lambda c: (c[0] < 5) & ~c[1], body, carry)


def test_values_are_unchanged_and_the_body_is_batched_once():
  # JAX traces the body once; its batching rule then batches the body's jaxpr once per pass of
  # its fixed point over the carries (counted at `batching.batch_jaxpr`, JAX 0.9's entry point).
  from jax._src.interpreters import batching as jax_batching  # pylint: disable=g-import-not-at-top

  xs = jnp.asarray([0.0, 1.0, -2.0, 4.0], jnp.float32)
  results, calls = {}, {}
  for tie in (False, True):
    fn = jax.jit(jax.vmap(lambda x, tie=tie: _loop(x, tie)))
    with mock.patch.object(jax_batching, "batch_jaxpr", wraps=jax_batching.batch_jaxpr) as spy:
      fn.lower(xs)
    calls[tie] = spy.call_count
    results[tie] = fn(xs)
  for a, b in zip(results[False], results[True]):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert a.dtype == b.dtype
  # Untied: the cond and two passes of the body (the counter, flag and sum turn out batched after
  # the first); tied: the cond and one pass.
  assert calls[True] < calls[False], calls


def test_ties_every_dtype_without_changing_it():
  tree = {"f": jnp.asarray([-0.0, 1.5, jnp.inf], jnp.float32), "i": jnp.arange(3),
          "b": jnp.asarray([True, False, True]), "u": jnp.asarray([1, 2], jnp.uint32)}
  for anchor in (jnp.float32(2.0), jnp.float32(jnp.nan), jnp.float32(-jnp.inf)):
    out = batching.batched_like(tree, anchor)
    for k in tree:
      assert out[k].dtype == tree[k].dtype, k
      np.testing.assert_array_equal(np.abs(np.asarray(out[k])), np.abs(np.asarray(tree[k])))
      np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(tree[k]))
  # Under vmap the outputs are batched along with the anchor.
  batched = jax.vmap(lambda a: batching.batched_like(tree, a))(jnp.arange(4.0))
  assert all(x.shape[0] == 4 for x in jax.tree.leaves(batched))
