"""The Gymnasium adapters: Gymnasium's env checker, seeding, episode ends, the registered ids, and
the vector env's same-step autoreset against the JAX env it batches."""

import warnings

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sea_jax.envs import env as env_lib
from sea_jax.envs import gym as sea_gym
from sea_jax.sim import render

FAST = dict(backend="fused")  # the elementwise backend compiles faster; same Gymnasium contract
# Gymnasium's checker nudges every unbounded Box; the SEA observation is unbounded by nature
# (velocities, spring torques), so these two and only these are expected.
UNBOUNDED = ("observation space minimum value is -infinity",
             "observation space maximum value is infinity")


@pytest.fixture(scope="module")
def env():
  e = gymnasium.make("sea_jax/Reach-v1", render_mode="rgb_array", episode_length=5, **FAST)
  yield e.unwrapped
  e.close()


def test_gymnasium_env_checker_passes(env):
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    if render.backend_problem() is not None:
      env.render_mode = None  # the checker would call render(); see test_render for the backend
    check_env(env, skip_render_check=env.render_mode is None)
  unexpected = [str(w.message) for w in caught
                if not any(u in str(w.message) for u in UNBOUNDED)]
  assert unexpected == []


def test_spaces_seeding_and_episode_end(env):
  assert env.observation_space.shape == (env_lib.OBS_SIZE,)
  assert env.action_space.shape == (3,) and env.action_space.dtype == np.float32
  obs_a, info_a = env.reset(seed=7)
  obs_b, info_b = env.reset(seed=7)
  obs_c, _ = env.reset(seed=8)
  np.testing.assert_array_equal(obs_a, obs_b)
  np.testing.assert_array_equal(info_a["goal"], info_b["goal"])
  assert not np.array_equal(obs_a, obs_c)
  assert obs_a.dtype == np.float32 and env.observation_space.contains(obs_a)
  ends = []
  for _ in range(5):  # episode_length=5: truncated (TASK_SPEC's time limit) on the 5th step
    obs, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
    ends.append((terminated, truncated))
    assert isinstance(reward, float) and np.isfinite(obs).all()
    assert set(info) == {"is_success", "max_error", "blowup"}
  assert info["is_success"] is False  # zero actions do not reach the goal
  assert ends == [(False, False)] * 4 + [(False, True)]


def test_reset_to_a_given_start_and_goal(env):
  start, goal = np.array([0.3, -0.2, 0.1]), np.array([0.3, -0.2, 0.1])
  obs, info = env.reset(options={"start": start, "goal": goal})
  np.testing.assert_allclose(obs[0:3], 0.0, atol=1e-6)  # wrap(q - g): at the goal
  np.testing.assert_allclose(info["goal"], goal, atol=1e-6)
  with pytest.raises(ValueError, match="both"):
    env.reset(options={"goal": goal})


def test_registered_ids_make_and_make_vec():
  single = gymnasium.make("sea_jax/Seed-v1", **FAST)
  assert single.unwrapped.sea_env.config.task == "seed"
  assert single.unwrapped.horizon == env_lib.TASK_EPISODE_LENGTH["seed"]
  vec = gymnasium.make_vec("sea_jax/Reach-v1", num_envs=3, episode_length=4, **FAST)
  assert isinstance(vec, sea_gym.SeaVectorEnv) and vec.num_envs == 3
  assert vec.observation_space.shape == (3, env_lib.OBS_SIZE)
  single.close()
  vec.close()


def test_vector_env_batches_the_jax_env_with_same_step_autoreset():
  vec = sea_gym.SeaVectorEnv(num_envs=3, episode_length=4, **FAST)
  assert vec.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
  obs, info = vec.reset(seed=0)
  assert obs.shape == (3, env_lib.OBS_SIZE) and obs.dtype == np.float32
  np.testing.assert_array_equal(vec.reset(seed=0)[0], obs)  # seeded reset is reproducible

  # The same episodes through the unbatched JAX env: reset to the vector env's start and goal.
  sea = env_lib.SeaEnv(vec.sea_env.config)
  reset_to, step = jax.jit(jax.vmap(sea.reset_to)), jax.jit(jax.vmap(sea.step))
  state = reset_to(info["start"], info["goal"])
  np.testing.assert_allclose(obs, state.obs, rtol=1e-6, atol=1e-6)
  actions = np.linspace(-0.5, 0.5, 9, dtype=np.float32).reshape(3, 3)
  for t in range(4):
    obs, reward, terminated, truncated, info = vec.step(actions)
    state = step(state, actions)
    np.testing.assert_allclose(reward, state.reward, rtol=1e-6, atol=1e-6)
    if t < 3:
      np.testing.assert_allclose(obs, state.obs, rtol=1e-6, atol=1e-6)
      assert not truncated.any() and not info["_final_obs"].any()
  # Step 4 ends every episode (the time limit); the returned obs already start new episodes, and
  # info["final_obs"] holds the ended ones' last observations.
  assert truncated.all() and not terminated.any() and info["_final_obs"].all()
  np.testing.assert_allclose(info["final_obs"], state.obs, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(info["final_obs"][:, -1], 1.0)  # elapsed fraction t / T at the end
  np.testing.assert_allclose(obs[:, -1], 0.0)  # ... and at a fresh start
  obs, *_ = vec.step(actions)
  assert np.isfinite(obs).all()
  vec.close()


def test_bad_arguments():
  with pytest.raises(ValueError, match="render_mode"):
    sea_gym.SeaGymEnv(render_mode="human", **FAST)
  with pytest.raises(ValueError, match="num_envs"):
    sea_gym.SeaVectorEnv(num_envs=0, **FAST)
  with pytest.raises(gymnasium.error.ResetNeeded):
    sea_gym.SeaGymEnv(**FAST).step(np.zeros(3))
