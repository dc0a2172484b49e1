"""On-device ring replay buffer for off-policy agents (DDPG, TD3, later SAC).

`make_ring_buffer(capacity)` returns a `RingBuffer` of pure functions in optax's manner:

    buffer = replay.make_ring_buffer(capacity=100_000)
    state = buffer.init(example_transition)         # zeros, [capacity, ...] per leaf
    state = buffer.insert(state, batch)              # batch leaves [B, ...], B <= capacity
    sample = buffer.sample(state, rng, batch_size)   # leaves [batch_size, ...]

An insert writes the `B` rows at `(position + arange(B)) % capacity` with one scatter per leaf, so
it wraps around without the `jnp.roll` of the whole buffer that Brax's `UniformSamplingQueue` does
when full. Inside a jitted `lax.scan` (the buffer a loop carry) and across jitted calls with the
state donated, XLA updates the buffer in place: an insert costs `O(B)`, not `O(capacity)`.

Sampling is uniform with replacement over the filled slots only (`[0, size)`), never over the
zeros of a buffer that has not filled yet.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from sea_jax.agents import profiling

PyTree = Any


class ReplayState(NamedTuple):
  """Contents of a ring buffer.

  Attributes:
    data: the stored items, every leaf `[capacity, ...]`.
    position: `[]` int32, the slot the next insert writes first.
    size: `[]` int32, how many slots hold data (grows to `capacity`, then stays).
  """

  data: PyTree
  position: jax.Array
  size: jax.Array


class InitFn(Protocol):

  def __call__(self, example: PyTree) -> ReplayState:
    ...


class InsertFn(Protocol):

  def __call__(self, state: ReplayState, batch: PyTree) -> ReplayState:
    ...


class SampleFn(Protocol):

  def __call__(self, state: ReplayState, rng: jax.Array, batch_size: int) -> PyTree:
    ...


class RingBuffer(NamedTuple):
  """A ring buffer's pure functions (see the module docstring).

  Attributes:
    init: `init(example) -> ReplayState`; `example` is one item (leaves without the batch axis).
    insert: `insert(state, batch) -> ReplayState`; `batch` leaves `[B, ...]`.
    sample: `sample(state, rng, batch_size) -> batch`, uniform over the filled slots.
    capacity: number of slots (static).
  """

  init: InitFn
  insert: InsertFn
  sample: SampleFn
  capacity: int


def make_ring_buffer(capacity: int) -> RingBuffer:
  """Builds a ring buffer of `capacity` items.

  Args:
    capacity: number of slots, >= 1.

  Returns:
    The buffer's `init`, `insert` and `sample` functions.

  Raises:
    ValueError: if `capacity` is not a positive integer.
  """
  if not isinstance(capacity, int) or capacity < 1:
    raise ValueError(f"capacity: got {capacity!r}, must be an integer >= 1")

  def init(example: PyTree) -> ReplayState:
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.result_type(x)), example)
    return ReplayState(data=data, position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))

  @functools.partial(profiling.scoped, profiling.REPLAY)
  def insert(state: ReplayState, batch: PyTree) -> ReplayState:
    num = jax.tree.leaves(batch)[0].shape[0]
    if num > capacity:
      raise ValueError(f"insert: batch of {num} items exceeds the capacity of {capacity}")
    slots = (state.position + jnp.arange(num, dtype=jnp.int32)) % capacity
    data = jax.tree.map(
        lambda buf, x: buf.at[slots].set(x.astype(buf.dtype), unique_indices=True,
                                         mode="promise_in_bounds"),
        state.data, batch)
    return ReplayState(
        data=data,
        position=(state.position + num) % capacity,
        size=jnp.minimum(state.size + num, capacity))

  @functools.partial(profiling.scoped, profiling.REPLAY)
  def sample(state: ReplayState, rng: jax.Array, batch_size: int) -> PyTree:
    # Uniform over [0, size); an empty buffer yields slot 0 (zeros): callers wait for data.
    idx = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[idx], state.data)

  return RingBuffer(init=init, insert=insert, sample=sample, capacity=capacity)
