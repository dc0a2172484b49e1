"""`evaluation.host_policy`: a policy that runs outside JAX scores exactly as the same policy in JAX."""

import jax
import jax.numpy as jnp
import numpy as np

from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation


def test_host_policy_matches_the_jax_policy():
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", episode_length=20))
  gain = np.array([0.4, -0.3, 0.2], np.float32)
  calls = []

  def host(obs):  # numpy in, numpy out, one call per control step for all episodes
    calls.append(obs.shape)
    return np.tanh(obs[:, :3] * gain + obs[:, 18:21])

  def in_jax(obs, rng):
    return jnp.tanh(obs[:3] * gain + obs[18:21]), {}

  run = lambda policy: jax.jit(lambda: evaluation.evaluate(env, policy, num_episodes=8))()
  ours = run(evaluation.host_policy(host))
  ref = run(evaluation.obs_policy(in_jax))
  for a, b in zip(ours, ref):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
  # Batched: one host call per control step with every episode's observation.
  assert calls and all(shape == (8, 22) for shape in calls)
  assert len(calls) == 20
  assert not np.allclose(np.asarray(ours.final_error), 0.0)
