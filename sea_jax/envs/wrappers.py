"""Training wrappers: Brax's vmap and episode wrappers, with an auto-reset that draws fresh episodes.

Brax's `AutoResetWrapper` returns a finished env to a cached copy of its *first* state
(google/brax#167, #275): on `reach`, each of the `num_envs` envs would replay one start and goal
forever. `FreshAutoResetWrapper` instead resets a finished env with a new key, so every episode has
a new start and goal (and, under domain randomization, keeps that env's randomized parameters).
Cost: a reset is computed for every env on every step and selected with `jnp.where`; for this env a
reset is a few hundred flops, next to the 10 physics substeps of a step.

`wrap_for_training` has the signature of `brax.envs.training.wrap`, so it can be passed to Brax's
trainers as `wrap_env_fn`.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers import training as brax_training


class FreshAutoResetWrapper(Wrapper):
  """Resets a done env to a newly sampled episode (batched: wraps a vmapped env).

  Keeps `state.info['reset_rng']` `[B, 2]`; the key is split on every step, so the sequence of
  episodes is a pure function of the initial key.
  """

  def reset(self, rng: jax.Array) -> State:
    state = self.env.reset(rng)
    state.info["reset_rng"] = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng)
    return state

  def step(self, state: State, action: jax.Array) -> State:
    if "steps" in state.info:  # EpisodeWrapper's counter restarts after a done
      state.info["steps"] = jnp.where(state.done, 0, state.info["steps"])
    rng, reset_rng = jax.vmap(lambda k: tuple(jax.random.split(k)), out_axes=(0, 0))(
        state.info["reset_rng"])
    state = state.replace(done=jnp.zeros_like(state.done))
    state = self.env.step(state, action)
    fresh = self.env.reset(reset_rng)

    def where_done(new, old):
      d = jnp.reshape(state.done, state.done.shape + (1,) * (new.ndim - state.done.ndim))
      return jnp.where(d > 0, new, old)

    info = dict(state.info)
    for k in fresh.info:  # the episode's own info (goal, start, ...) is reset with it
      if k in info and k not in ("steps", "truncation", "episode_metrics", "episode_done"):
        info[k] = jax.tree.map(where_done, fresh.info[k], info[k])
    info["reset_rng"] = rng
    return state.replace(
        pipeline_state=jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state),
        obs=jax.tree.map(where_done, fresh.obs, state.obs), info=info)


class ScopedEnv(Wrapper):
  """The wrapped env's `reset` and `step` lowered inside `jax.named_scope(name)`: their HLO
  instructions carry the name (profiles attribute their time to it); nothing else changes."""

  def __init__(self, env: Env, name: str):
    super().__init__(env)
    self.scope_name = name

  def reset(self, rng: jax.Array) -> State:
    with jax.named_scope(self.scope_name):
      return self.env.reset(rng)

  def step(self, state: State, action: jax.Array) -> State:
    with jax.named_scope(self.scope_name):
      return self.env.step(state, action)


def wrap_for_training(
    env: Env,
    episode_length: int = 1000,
    action_repeat: int = 1,
    randomization_fn: Optional[Callable] = None,
) -> Wrapper:
  """Vmap (with optional domain randomization), episode limit, and fresh auto-reset.

  Same arguments as `brax.envs.training.wrap`; the time limit is marked as truncation in
  `info['truncation']`, so learners bootstrap through it.
  """
  if randomization_fn is None:
    env = brax_training.VmapWrapper(env)
  else:
    env = brax_training.DomainRandomizationVmapWrapper(env, randomization_fn)
  env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
  return FreshAutoResetWrapper(env)
