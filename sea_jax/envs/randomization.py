"""Domain randomization of the SEA arm's physical parameters, in Brax's signature.

`make_randomization_fn(ranges)` returns `randomization_fn(sys, rng) -> (sys_v, in_axes)`, the
callable that `brax.training.agents.*.train(randomization_fn=...)` and
`brax.envs.training.wrap` take: `rng` is a batch of keys `[B, 2]`, `sys_v` the batch of `B`
randomized `SeaSystem`s and `in_axes` marks every field as batched on axis 0.

Each parameter is multiplied by an independent factor per env, drawn log-uniformly in
`[low, high]` (so 0.5-2 is symmetric around 1), and per joint:

| field           | default range | what varies                                       |
|-----------------|---------------|---------------------------------------------------|
| `stiffness`     | 0.8 - 1.25    | spring stiffness K of each joint                  |
| `rotor_inertia` | 0.8 - 1.25    | rotor inertia (all three axes of a rotor alike)   |
| `link_mass`     | 0.9 - 1.1     | link mass, and the link's inertia with it         |
| `damping`       | 0.5 - 2.0     | rotor and link joint damping                      |

The env's internal position controller keeps using the nominal model, as a real one would.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sea_jax.envs.env import SeaSystem
from sea_jax.sim import validate


@dataclasses.dataclass(frozen=True)
class DomainRandomization:
  """Ranges `(low, high)` of the multiplicative factors on the nominal parameters."""

  stiffness: tuple[float, float] = (0.8, 1.25)
  """Factor on each joint's spring stiffness K."""
  rotor_inertia: tuple[float, float] = (0.8, 1.25)
  """Factor on each rotor's inertia."""
  link_mass: tuple[float, float] = (0.9, 1.1)
  """Factor on each link's mass and inertia."""
  damping: tuple[float, float] = (0.5, 2.0)
  """Factor on each joint's damping (rotor and link drawn independently)."""

  def __post_init__(self):
    for f in dataclasses.fields(self):
      lo, hi = validate.reals(f.name, getattr(self, f.name), (2,), low=0, low_open=True)
      if not lo <= hi:
        raise ValueError(f"{f.name}: got range ({lo:g}, {hi:g}), need 0 < low <= high")


def randomize(ranges: DomainRandomization, sys: SeaSystem, rng: jax.Array) -> SeaSystem:
  """One randomized system (unbatched).

  Args:
    ranges: factor ranges.
    sys: the nominal system.
    rng: a key.
  """
  keys = jax.random.split(rng, 5)

  def factor(key, rng_range, shape=(3,)):
    lo, hi = jnp.log(rng_range[0]), jnp.log(rng_range[1])
    return jnp.exp(jax.random.uniform(key, shape, minval=lo, maxval=hi))

  mass = factor(keys[2], ranges.link_mass)
  return sys.replace(
      stiffness=sys.stiffness * factor(keys[0], ranges.stiffness),
      rotor_inertia=sys.rotor_inertia * factor(keys[1], ranges.rotor_inertia)[:, None],
      link_mass=sys.link_mass * mass,
      link_inertia=sys.link_inertia * mass[:, None],
      rotor_damping=sys.rotor_damping * factor(keys[3], ranges.damping),
      link_damping=sys.link_damping * factor(keys[4], ranges.damping),
  )


def make_randomization_fn(ranges: DomainRandomization | None = None):
  """Brax-style `randomization_fn(sys, rng) -> (sys_v, in_axes)` over a batch of keys."""
  ranges = ranges or DomainRandomization()

  def randomization_fn(sys: SeaSystem, rng: jax.Array):
    sys_v = jax.vmap(lambda k: randomize(ranges, sys, k))(rng)
    in_axes = jax.tree.map(lambda _: 0, sys)
    return sys_v, in_axes

  return randomization_fn
