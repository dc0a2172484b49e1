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

`sample_n_step` samples n-step transitions from a buffer that vectorized envs fill, one row per
env per step (DDPG's and TD3's `n_step`, as in DDPGfD and D4PG): the same env's next transition
is `stride` (the number of envs) rows later, so the returns are summed at sampling time and the
buffer stores single steps; a run can change `n` without a new buffer.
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
    idx = draw_rows(state, rng, batch_size)
    return jax.tree.map(lambda buf: buf[idx], state.data)

  return RingBuffer(init=init, insert=insert, sample=sample, capacity=capacity)


def draw_rows(state: ReplayState, rng: jax.Array, batch_size: int) -> jax.Array:
  """`[batch_size]` int32 rows drawn uniformly with replacement over the filled slots `[0,
  size)` (`RingBuffer.sample`'s and `sample_n_step`'s draw); an empty buffer yields row 0
  (zeros): callers wait for data."""
  return jax.random.randint(rng, (batch_size,), 0, jnp.maximum(state.size, 1))


@functools.partial(profiling.scoped, profiling.REPLAY)
def sample_n_step(state: ReplayState, rng: jax.Array, batch_size: int, n: int, stride: int,
                  gamma: float) -> PyTree:
  """Uniform n-step transitions from a ring buffer of vectorized-env transitions.

  The buffer's items are transitions with `reward`, `discount` (0 where the episode terminated
  at the next observation), `last` (1 where the episode ended there, by termination or by a
  time limit) and `next_obs`, inserted `stride` at a time (one per env, in the same env order
  at every insert): the transition after row `i` of the same env is row `(i + stride) %
  capacity`. From a uniformly drawn row `t` (as `RingBuffer.sample`), the n-step transition sums
  the rewards of up to `n` transitions of its env,

      R = sum_{k<K} gamma^k r_t+k,    bootstrap = gamma^K d_t+K-1,    s' = next_obs_t+K-1,

  where `K <= n` stops after the first transition that ends its episode (`last`) and at the
  newest rows, whose later transitions are not in the buffer yet. A critic's target is
  `R + bootstrap Q'(s', mu'(s'))`. With `n = 1` it is the one-step transition with
  `bootstrap = gamma d`.

  Args:
    state: the buffer (`RingBuffer.init`'s, filled by `insert`s of `stride` rows).
    rng: the sampling key.
    batch_size: transitions to draw.
    n: the most transitions to sum, >= 1 (static).
    stride: rows per insert (the envs of this buffer's device).
    gamma: the discount factor per transition.

  Returns:
    The items at the drawn rows with `reward` replaced by `R`, `discount` by the bootstrap
    factor (gamma included) and `next_obs` by `s'`.
  """
  data = state.data
  capacity = jax.tree.leaves(data)[0].shape[0]
  idx = draw_rows(state, rng, batch_size)
  later = (state.position - 1 - idx) % capacity  # rows inserted after row idx
  alive = jnp.ones((batch_size,), jnp.float32)  # transition k of the sum is included
  ret = jnp.zeros((batch_size,), jnp.float32)
  final, bootstrap = idx, jnp.zeros((batch_size,), jnp.float32)
  for k in range(n):
    row = (idx + k * stride) % capacity
    if k:
      alive = alive * (k * stride <= later)
    ret = ret + alive * gamma**k * data.reward[row]
    final = jnp.where(alive > 0, row, final)
    bootstrap = jnp.where(alive > 0, gamma**(k + 1) * data.discount[row], bootstrap)
    alive = alive * (1.0 - data.last[row])
  batch = jax.tree.map(lambda buf: buf[idx], data._replace(next_obs=None))
  return batch._replace(reward=ret, discount=bootstrap, next_obs=data.next_obs[final])
