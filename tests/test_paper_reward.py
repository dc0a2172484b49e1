"""Eq. (3) of the source paper, `r = 1/x + h(x)`, on hand-computed values, and in the env."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.envs import env as env_lib


@pytest.mark.parametrize("error, expected", [
    # x = 0.1 + 0.2 + 0.2 = 0.5: 1/0.5 + (2.5 - 0.5) = 2 + 2 = 4
    ((0.1, -0.2, 0.2), 4.0),
    # x = 2.5: 1/2.5 + (2.5 - 2.5) = 0.4 (h is 0 at the edge, continuous)
    ((1.0, -1.0, 0.5), 0.4),
    # x = 3 > 2.5: h = 0, r = 1/3
    ((1.0, 1.0, -1.0), 1.0 / 3.0),
    # x = 0.01: 100 + 2.49 = 102.49 (the unbounded term dominates near the goal)
    ((0.01, 0.0, 0.0), 102.49),
    # x = 0: guarded at 1e-6 rad: 1e6 + 2.5
    ((0.0, 0.0, 0.0), 1e6 + 2.5),
])
def test_paper_reward_hand_computed(error, expected):
  r, terms = env_lib.paper_reward(jnp.asarray(error))
  assert float(r) == pytest.approx(expected, rel=1e-6)
  assert float(terms["distance"]) == pytest.approx(sum(abs(e) for e in error), abs=1e-7)


def test_env_pays_the_paper_reward():
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque", reward="paper"))
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  state = jax.jit(env.step)(state, jnp.zeros(3))
  e = env_lib.wrap_error(env.joint_state(state.pipeline_state)["q"], state.info["goal"])
  x = float(jnp.sum(jnp.abs(e)))  # ~ pi/2 + pi/4 = 2.356 at the seed start
  assert 2.2 < x < 2.5
  np.testing.assert_allclose(float(state.reward), 1 / x + 2.5 - x, rtol=1e-5)
  assert set(k for k in state.metrics if k.startswith("reward/")) == {
      "reward/distance", "reward/inverse", "reward/linear"}
