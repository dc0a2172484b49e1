"""A Stable-Baselines3 `VecEnv` over the batched JAX env: all its envs in one `jit(vmap(step))`.

Stable-Baselines3 steps a `VecEnv`; wrapping Gymnasium envs one by one in a `DummyVecEnv` makes
every env its own Python round trip into JAX. `SeaVecEnv` steps the whole batch in one compiled
call (`sea_jax.envs.gym.Batched`) and hands SB3 its layout: observations `[num_envs, 22]`
float32, rewards `[num_envs]` float32, `dones = terminated | truncated`, and per env an info dict
with `is_success` (TASK_SPEC's success test, on an episode's last step, which SB3 logs as
`rollout/success_rate`), `TimeLimit.truncated` and `terminal_observation` where an episode ended
(the next episode starts in the same step, as SB3's own vector envs do).

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
    from sea_jax.envs import sb3

    venv = VecNormalize(VecMonitor(sb3.SeaVecEnv(num_envs=8, task="reach")))
    PPO("MlpPolicy", venv).learn(100_000)

Needs the optional extra: `pip install -e ".[compare]"` (Stable-Baselines3 and a CPU PyTorch).
Seeding follows SB3: `venv.seed(s)` seeds the next `reset()`, whose JAX key derives from `s`
(equal seeds give equal episodes).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from sea_jax.envs import env as env_lib
from sea_jax.envs import gym as gym_lib


class SeaVecEnv(VecEnv):
  """`num_envs` SEA envs as one Stable-Baselines3 `VecEnv` (see the module docstring).

  Args:
    num_envs: envs in the batch.
    config: the env's settings (default `EnvConfig()`: `reach`, position actions).
    **overrides: `EnvConfig` fields replacing those of `config` (e.g. `task="seed"`).
  """

  def __init__(self, num_envs: int = 8, config: Optional[env_lib.EnvConfig] = None,
               **overrides):
    self._batch = gym_lib.Batched(num_envs, config, overrides)
    self.sea_env = self._batch.env
    self.render_mode = None  # read by VecEnv.__init__ through get_attr
    self._actions = None
    self._rng = np.random.default_rng()
    observation_space, action_space = gym_lib.spaces_of(self.sea_env)
    super().__init__(num_envs, observation_space, action_space)

  def reset(self) -> np.ndarray:
    seed = self._seeds[0]
    if seed is not None:  # VecEnv.seed(s) set s, s + 1, ...: the batch takes the first
      self._rng = np.random.default_rng(seed)
    obs, info = self._batch.reset(int(self._rng.integers(0, 2**31 - 1)))
    self.reset_infos = [{"start": info["start"][i], "goal": info["goal"][i]}
                        for i in range(self.num_envs)]
    self._reset_seeds()
    self._reset_options()
    return obs

  def step_async(self, actions: np.ndarray) -> None:
    self._actions = actions

  def step_wait(self):
    obs, reward, terminated, truncated, info, final_obs = self._batch.step(self._actions)
    dones = terminated | truncated
    infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
    for i in np.flatnonzero(dones):
      infos[i] = {"terminal_observation": final_obs[i],
                  "TimeLimit.truncated": bool(truncated[i]),
                  "is_success": bool(info["is_success"][i]),
                  "max_error": float(info["max_error"][i]),
                  "blowup": bool(info["blowup"][i])}
    return obs, reward.astype(np.float32), dones, infos

  def close(self) -> None:
    self._batch.state = None

  # The batch is one env object: attributes and methods are this VecEnv's own, for every index.
  def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
    return [getattr(self, attr_name) for _ in self._get_indices(indices)]

  def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
    setattr(self, attr_name, value)

  def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                 **method_kwargs) -> list[Any]:
    method = getattr(self, method_name)
    return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

  def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
    return [False for _ in self._get_indices(indices)]

  def get_images(self) -> Sequence[Optional[np.ndarray]]:
    return [None for _ in range(self.num_envs)]
