"""Small Brax envs with known answers, for testing learners without the SEA arm.

Each is an unbatched `brax.envs.base.Env` with actions in [-1, 1] and an `episode_length`
attribute (the time limit, which the learner's auto-reset applies); none sets `done` at the time
limit itself, as `sea_jax.envs.env.SeaEnv` does not.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class PointMass(Env):
  """A 1-D point mass that must come to rest at a random goal.

  `x'' = force * a - 0.5 x'` (semi-implicit Euler, `dt = 0.1`), start and goal uniform in
  [-1, 1], at rest. Observation `[x, x', g]`; reward `-|x - g| - 0.05 a^2` per step, so a policy
  that stays put scores about `-0.67` per step and one that reaches the goal in about a second
  close to `-0.1` per step. `metrics['success']` is 1 on the last step of an episode if
  `|x - g| < 0.1` and `|x'| < 0.2` (0 on other steps, like SeaEnv: its sum is the outcome).
  """

  def __init__(self, episode_length: int = 50, force: float = 4.0, dt: float = 0.1):
    self.episode_length = episode_length
    self._force = force
    self._dt = dt

  @property
  def observation_size(self) -> int:
    return 3

  @property
  def action_size(self) -> int:
    return 1

  @property
  def backend(self) -> str:
    return "probe"

  def reset(self, rng: jax.Array) -> State:
    x, goal = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
    pipeline_state = jnp.stack([x, 0.0, goal])
    zero = jnp.zeros(())
    return State(pipeline_state=pipeline_state, obs=pipeline_state, reward=zero, done=zero,
                 metrics={"success": zero, "distance": zero}, info={"t": jnp.zeros((), jnp.int32)})

  def step(self, state: State, action: jax.Array) -> State:
    x, v, goal = state.pipeline_state
    a = jnp.clip(action[0], -1.0, 1.0)
    v = v + self._dt * (self._force * a - 0.5 * v)
    x = x + self._dt * v
    t = state.info["t"] + 1
    dist = jnp.abs(x - goal)
    last = t >= self.episode_length
    success = (last & (dist < 0.1) & (jnp.abs(v) < 0.2)).astype(jnp.float32)
    pipeline_state = jnp.stack([x, v, goal])
    return state.replace(pipeline_state=pipeline_state, obs=pipeline_state,
                         reward=-dist - 0.05 * a**2, metrics={"success": success, "distance": dist},
                         info={"t": t})


class ConstantReward(Env):
  """Reward 1 on every step, a constant observation, never terminates.

  With a time limit treated as truncation (bootstrapped), `Q(s, a) = 1 / (1 - gamma)` for every
  action; a learner that treated the time limit as termination would learn less (and a value
  that depends on a time step the observation does not show).
  """

  def __init__(self, episode_length: int = 4):
    self.episode_length = episode_length

  @property
  def observation_size(self) -> int:
    return 1

  @property
  def action_size(self) -> int:
    return 1

  @property
  def backend(self) -> str:
    return "probe"

  def reset(self, rng: jax.Array) -> State:
    zero = jnp.zeros(())
    return State(pipeline_state=zero, obs=jnp.ones((1,)), reward=zero, done=zero, metrics={},
                 info={})

  def step(self, state: State, action: jax.Array) -> State:
    return state.replace(reward=jnp.ones(()))


class Counter(Env):
  """Counts steps; half the episodes terminate at step `terminate_at`, the rest hit the time limit.

  Observation `[t, k]`: `t` the step within the episode (0 after a reset), `k` 1 if this
  episode terminates (drawn at reset with probability 1/2), else 0. Reward `t` after the step.
  So a stored transition is right if `next_obs[0] = obs[0] + 1` (never across a reset), and its
  discount is 0 exactly when `k = 1` and `next_obs[0] = terminate_at`.
  """

  def __init__(self, episode_length: int = 5, terminate_at: int = 3):
    self.episode_length = episode_length
    self.terminate_at = terminate_at

  @property
  def observation_size(self) -> int:
    return 2

  @property
  def action_size(self) -> int:
    return 1

  @property
  def backend(self) -> str:
    return "probe"

  def reset(self, rng: jax.Array) -> State:
    k = jax.random.bernoulli(rng).astype(jnp.float32)
    zero = jnp.zeros(())
    obs = jnp.stack([zero, k])
    return State(pipeline_state=obs, obs=obs, reward=zero, done=zero, metrics={}, info={})

  def step(self, state: State, action: jax.Array) -> State:
    t, k = state.obs
    t = t + 1.0
    done = ((k > 0) & (t >= self.terminate_at)).astype(jnp.float32)
    obs = jnp.stack([t, k])
    return state.replace(pipeline_state=obs, obs=obs, reward=t, done=done)
