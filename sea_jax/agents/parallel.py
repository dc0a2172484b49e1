"""Data parallelism of the agents over JAX devices and processes.

Every agent (`ppo`, `sac`, `ddpg`) lays its `TrainState` out as one global pytree on a 1-D mesh
over `jax.devices()` (all processes' devices under `jax.distributed`), with envs and replay
buffers sharded along `AXIS` and everything else replicated, and runs its per-device code under
`jax.shard_map`. Replicated values stay identical because gradients are averaged with
`lax.pmean` and normalizer sums taken with `lax.psum` over `AXIS`.

Public API:
  `AXIS`: the mesh axis name (the `pmap_axis_name` of Brax's per-device code).
  `make_mesh(num_devices)`: the mesh.
  `connect_processes()`: meet all processes once before the first compilation.
  `to_host(tree)`: replicated global arrays to numpy.
  `strip_weak_types(tree)`: strong dtypes, so a chunk's output matches its input's types.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

AXIS = "devices"
"""Name of the mesh axis that envs and replay buffers are sharded along."""


def make_mesh(num_devices: Optional[int]) -> Mesh:
  """A 1-D mesh over all devices (every process's), or the first `num_devices` (one process).

  Raises:
    ValueError: `num_devices` more than there are, or not all of them under several processes.
  """
  devices = jax.devices()
  if num_devices is not None:
    if jax.process_count() > 1 and num_devices != len(devices):
      raise ValueError(f"num_devices: got {num_devices}; with {jax.process_count()} processes "
                       f"use None (all {len(devices)} devices)")
    if num_devices > len(devices):
      raise ValueError(f"num_devices: got {num_devices}, only {len(devices)} devices")
    devices = devices[:num_devices]
  return Mesh(np.array(devices), (AXIS,))


def connect_processes() -> None:
  """Runs one tiny collective over all processes' devices; a no-op in a single process.

  Call it right after `jax.distributed.initialize` (the agents' `train` does). On CPU, collectives
  across processes go through gloo, whose first collective over a set of devices creates their
  shared context and gives up if a peer has not arrived within 30 s. Without this, that first
  collective is in the first training chunk, and a process that compiles more than 30 s faster
  than another fails. Once the context exists, later collectives wait for slow peers.
  """
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices("sea_jax: all processes connected")


def to_host(tree: Any) -> Any:
  """Replicated (global) arrays to numpy, from this process's first shard of each."""
  def get(x):
    return np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array) else x
  return jax.tree.map(get, tree)


def strip_weak_types(tree: Any) -> Any:
  """Gives every leaf a strong dtype, so a chunk's output has its input's types (no recompile)."""
  return jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), tree)
