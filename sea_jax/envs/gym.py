"""Gymnasium adapters of the SEA tasks: one env (`SeaGymEnv`) and a vector env over the batched
JAX env (`SeaVectorEnv`), so Stable-Baselines3 and other Gymnasium tools run them unchanged.

    import gymnasium
    import sea_jax.envs.gym  # registers the ids below

    env = gymnasium.make("sea_jax/Reach-v1")                    # or SeaGymEnv(EnvConfig(...))
    envs = gymnasium.make_vec("sea_jax/Reach-v1", num_envs=64)  # one jit(vmap) step for all

| id                  | task (TASK_SPEC) | episode          |
|---------------------|------------------|------------------|
| `sea_jax/Reach-v1`  | `reach`          | 500 control steps|
| `sea_jax/Seed-v1`   | `seed`           | 700 control steps|

Keyword arguments of `make` are `EnvConfig` fields (`action_mode="torque"`, `backend="fused"`,
...). Spaces: observation `Box(-inf, inf, (22,), float32)` (see `sea_jax.envs.env`), action
`Box(-1, 1, (3,), float32)`. An episode is *truncated* at the task's length (TASK_SPEC's
episode: `info["is_success"]` on that step is TASK_SPEC's success test, the key Stable-Baselines3
logs as its success rate) and *terminated* only by a physics blow-up. Seeding follows Gymnasium:
`reset(seed=s)` seeds `np_random`, from which each episode's JAX key is drawn, so equal seeds give
equal episodes.

Each step is one compiled JAX call and one device-to-host transfer (tens of microseconds on CPU
beside the physics), which is the price of Gymnasium's per-step API; for Stable-Baselines3,
`sea_jax.envs.sb3.SeaVecEnv` steps a whole batch in one call; for throughput, train on the JAX
env directly (`sea-jax train`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from sea_jax.envs import env as env_lib
from sea_jax.sim import render

ENV_IDS = {"sea_jax/Reach-v1": "reach", "sea_jax/Seed-v1": "seed"}


def _config(config: Optional[env_lib.EnvConfig], overrides: dict[str, Any]) -> env_lib.EnvConfig:
  config = config or env_lib.EnvConfig()
  return dataclasses.replace(config, **overrides) if overrides else config


def spaces_of(env: env_lib.SeaEnv) -> tuple[spaces.Box, spaces.Box]:
  """A SEA env's Gymnasium spaces: observation `Box(-inf, inf, (22,))`, action `Box(-1, 1, (3,))`."""
  obs = spaces.Box(-np.inf, np.inf, (env.observation_size,), np.float32)
  act = spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
  return obs, act


def _info(metrics: dict[str, jax.Array], last: jax.Array) -> dict[str, jax.Array]:
  """Per-step info (jittable): TASK_SPEC's success, only on an episode's last step, the largest
  link-angle error (rad) and whether the physics blew up."""
  return {"is_success": (metrics["within_tolerance"] > 0) & last,
          "max_error": metrics["max_error"].astype(jnp.float32),
          "blowup": metrics["blowup"] > 0}


def _reset_info(state) -> dict[str, np.ndarray]:
  """The episode's start and goal link angles, `[..., 3]` rad."""
  return {"start": np.asarray(state.info["start"]), "goal": np.asarray(state.info["goal"])}


class SeaGymEnv(gymnasium.Env):
  """One SEA env with Gymnasium's API (see the module docstring).

  Args:
    config: the env's settings (default `EnvConfig()`: `reach`, position actions).
    render_mode: None or `"rgb_array"` (`render()` returns a `[360, 480, 3]` frame).
    **overrides: `EnvConfig` fields replacing those of `config` (e.g. `task="seed"`).
  """

  metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

  def __init__(self, config: Optional[env_lib.EnvConfig] = None,
               render_mode: Optional[str] = None, **overrides):
    if render_mode not in (None, "rgb_array"):
      raise ValueError(f"render_mode: got {render_mode!r}, allowed None or 'rgb_array'")
    self.sea_env = env_lib.SeaEnv(_config(config, overrides))
    self.observation_space, self.action_space = spaces_of(self.sea_env)
    self.render_mode = render_mode
    self.horizon = self.sea_env.episode_length
    env, horizon = self.sea_env, self.horizon

    def step(state, t, action):
      state = env.step(state, action)
      t = t + 1
      terminated = state.done > 0
      truncated = (t >= horizon) & ~terminated
      return state, (state.obs.astype(jnp.float32), state.reward, terminated, truncated,
                     _info(state.metrics, truncated))

    self._reset = jax.jit(self.sea_env.reset)
    self._reset_to = jax.jit(self.sea_env.reset_to)
    # One compiled call and one device-to-host transfer per step: Gymnasium's per-step API
    # costs a Python round trip, not a dozen small eager JAX ops.
    self._step = jax.jit(step)
    self._state = None
    self._t = 0
    self._renderer = None

  def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
    """Starts an episode; `options={"start": q0, "goal": g}` (`[3]` link angles) fixes both."""
    super().reset(seed=seed)
    options = options or {}
    if "start" in options or "goal" in options:
      if not ("start" in options and "goal" in options):
        raise ValueError("reset options: give both 'start' and 'goal' link angles")
      self._state = self._reset_to(jnp.asarray(options["start"], jnp.float32),
                                   jnp.asarray(options["goal"], jnp.float32))
    else:
      key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
      self._state = self._reset(key)
    self._t = 0
    return np.asarray(self._state.obs, np.float32), _reset_info(self._state)

  def step(self, action):
    if self._state is None:
      raise gymnasium.error.ResetNeeded("call reset() before step()")
    self._state, out = self._step(self._state, self._t, np.asarray(action, np.float32))
    obs, reward, terminated, truncated, info = jax.device_get(out)
    self._t += 1
    return (obs, float(reward), bool(terminated), bool(truncated),
            {k: v.item() for k, v in info.items()})

  def render(self):
    if self.render_mode != "rgb_array" or self._state is None:
      return None
    if self._renderer is None:
      self._renderer = render.FrameRenderer(self.sea_env.mj_model)
    return self._renderer.frame(np.asarray(self._state.pipeline_state.qpos),
                                np.asarray(self._state.info["goal"]))

  def close(self):
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None


class Batched:
  """`num_envs` SEA envs stepped by one `jit(vmap(step))` with same-step auto-reset: the core of
  `SeaVectorEnv` (Gymnasium) and `sea_jax.envs.sb3.SeaVecEnv` (Stable-Baselines3).

  Not pure: holds the batch's state, step counters and key on the device. Each `step` is one
  compiled call and one device-to-host transfer of the small outputs.

  Args:
    num_envs: envs in the batch.
    config: the env's settings.
    overrides: `EnvConfig` fields replacing those of `config`.
  """

  def __init__(self, num_envs: int, config: Optional[env_lib.EnvConfig],
               overrides: dict[str, Any]):
    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
      raise ValueError(f"num_envs: got {num_envs!r}, must be an integer >= 1")
    self.env = env = env_lib.SeaEnv(_config(config, overrides))
    self.num_envs = num_envs
    self.horizon = horizon = env.episode_length

    def reset(key):
      state = jax.vmap(env.reset)(jax.random.split(key, num_envs))
      return state, state.obs.astype(jnp.float32), state.info["start"], state.info["goal"]

    def step(state, t, action, key):
      state = jax.vmap(env.step)(state, action)
      t = t + 1
      terminated = state.done > 0
      truncated = (t >= horizon) & ~terminated
      ended = terminated | truncated
      info = _info(state.metrics, truncated)
      final_obs, reward = state.obs.astype(jnp.float32), state.reward
      fresh = jax.vmap(env.reset)(jax.random.split(key, num_envs))
      fresh = jax.tree.map(lambda f, s: f.astype(s.dtype), fresh, state)
      state = jax.tree.map(
          lambda f, s: jnp.where(jnp.reshape(ended, ended.shape + (1,) * (s.ndim - 1)), f, s),
          fresh, state)
      out = (state.obs.astype(jnp.float32), reward, terminated, truncated, info, final_obs)
      return state, jnp.where(ended, 0, t), out

    self._reset_fn = jax.jit(reset)
    self._step_fn = jax.jit(step)
    self.state = None
    self._t = None
    self._key = None

  def reset(self, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """New episodes in every env from `seed`: `(obs [num_envs, 22], {start, goal [num_envs, 3]})`."""
    key, k_reset = jax.random.split(jax.random.PRNGKey(seed))
    self._key = key
    self.state, *out = self._reset_fn(k_reset)
    obs, start, goal = jax.device_get(out)
    self._t = jnp.zeros((self.num_envs,), jnp.int32)
    return obs, {"start": start, "goal": goal}

  def step(self, actions) -> tuple:
    """`(obs, reward, terminated, truncated, info, final_obs)` as numpy arrays over the batch
    (`final_obs` is the ended episodes' last observation, `obs` the new episodes' first)."""
    if self.state is None:
      raise gymnasium.error.ResetNeeded("call reset() before step()")
    self._key, key = jax.random.split(self._key)
    self.state, self._t, out = self._step_fn(self.state, self._t,
                                             np.asarray(actions, np.float32), key)
    return jax.device_get(out)


class SeaVectorEnv(gymnasium.vector.VectorEnv):
  """`num_envs` SEA envs stepped by one `jit(vmap(step))`, with Gymnasium's vector API.

  Autoreset is `SAME_STEP`: an env whose episode ended is reset within the same `step`, which
  returns the new episode's first observation, and `info["final_obs"]` `[num_envs, 22]` holds the
  ended episode's last observation where `info["_final_obs"]` is True.

  Args:
    num_envs: envs in the batch.
    config: the env's settings.
    **overrides: `EnvConfig` fields replacing those of `config`.
  """

  metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

  def __init__(self, num_envs: int = 16, config: Optional[env_lib.EnvConfig] = None,
               **overrides):
    self._batch = Batched(num_envs, config, overrides)
    self.sea_env = self._batch.env
    self.num_envs = num_envs
    self.single_observation_space, self.single_action_space = spaces_of(self.sea_env)
    self.observation_space = batch_space(self.single_observation_space, num_envs)
    self.action_space = batch_space(self.single_action_space, num_envs)
    self.horizon = self._batch.horizon

  def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
    if seed is not None:
      self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(seed)
    return self._batch.reset(int(self.np_random.integers(0, 2**31 - 1)))

  def step(self, actions):
    obs, reward, terminated, truncated, info, final_obs = self._batch.step(actions)
    infos = dict(info)
    infos["final_obs"] = final_obs
    infos["_final_obs"] = terminated | truncated
    return obs, np.asarray(reward, np.float64), terminated, truncated, infos


def register_envs() -> None:
  """Registers `sea_jax/Reach-v1` and `sea_jax/Seed-v1` with Gymnasium (idempotent)."""
  for env_id, task in ENV_IDS.items():
    if env_id not in gymnasium.registry:
      gymnasium.register(env_id, entry_point="sea_jax.envs.gym:SeaGymEnv",
                         vector_entry_point="sea_jax.envs.gym:SeaVectorEnv", kwargs={"task": task},
                         disable_env_checker=False)


register_envs()
