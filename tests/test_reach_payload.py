"""TASK_SPEC v2's `reach-payload` task: per-episode parameters, and the classical PD's figures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.envs import baselines, evaluation, wrappers
from sea_jax.envs import env as env_lib


@pytest.fixture(scope="module")
def payload():
  return env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload"))


def test_episode_parameters_are_drawn_from_the_key_in_their_ranges(payload):
  reach = env_lib.SeaEnv(env_lib.EnvConfig(task="reach"))
  keys = jax.random.split(jax.random.PRNGKey(3), 512)
  s = jax.jit(jax.vmap(payload.reset))(keys)
  r = jax.jit(jax.vmap(reach.reset))(keys)
  # Same starts and goals as `reach` for the same keys; `reach` carries no episode parameters.
  np.testing.assert_array_equal(s.info["start"], r.info["start"])
  np.testing.assert_array_equal(s.info["goal"], r.info["goal"])
  assert "sys" not in r.info
  sys = s.info["sys"]
  nominal = payload.sys
  mass = np.asarray(sys.link_mass[:, 2] / nominal.link_mass[2])
  stiff = np.asarray(sys.stiffness / nominal.stiffness)
  assert mass.min() >= 1.0 and mass.max() <= 3.0 and mass.max() - mass.min() > 1.8
  assert stiff.min() >= 0.6 and stiff.max() <= 1.0 and stiff.max() - stiff.min() > 0.35
  # Uniform: the means of 512 draws are within 4 standard errors of 2 and 0.8.
  assert abs(mass.mean() - 2.0) < 4 * (2 / np.sqrt(12)) / np.sqrt(512)
  assert abs(stiff.mean() - 0.8) < 4 * (0.4 / np.sqrt(12)) / np.sqrt(512 * 3)
  # The upper link's inertia scales with its mass; the other links and the rotors stay nominal.
  np.testing.assert_allclose(sys.link_inertia[:, 2], mass[:, None] * np.asarray(nominal.link_inertia[2]),
                             rtol=1e-6)
  np.testing.assert_array_equal(sys.link_mass[:, :2], np.broadcast_to(nominal.link_mass[:2], (512, 2)))
  np.testing.assert_array_equal(sys.rotor_inertia, np.broadcast_to(nominal.rotor_inertia, (512, 3, 3)))


def test_auto_reset_draws_fresh_parameters():
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach-payload", episode_length=2))
  wrapped = wrappers.wrap_for_training(env, episode_length=2)
  state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
  step = jax.jit(wrapped.step)
  first = np.asarray(state.info["sys"].link_mass[:, 2])
  state = step(state, jnp.zeros((4, 3)))
  np.testing.assert_array_equal(state.info["sys"].link_mass[:, 2], first)  # within the episode
  state = step(state, jnp.zeros((4, 3)))  # the time limit: every env resets
  assert np.all(np.asarray(state.info["sys"].link_mass[:, 2]) != first)


def test_the_episode_parameters_reach_the_physics(payload):
  # The same start, goal and actions with 3 kg on the upper link and with the nominal arm: the
  # heavier link sags further under the same (nominal) internal controller.
  q0, goal = jnp.array([0.0, 0.6, 0.6]), jnp.array([0.0, 0.6, 0.6])
  sys = payload.sys
  heavy = sys.replace(link_mass=sys.link_mass.at[2].multiply(3.0),
                      link_inertia=sys.link_inertia.at[2].multiply(3.0))
  action = goal / jnp.asarray(env_lib.POSITION_RANGE)

  def final_q(sys):
    s = payload.reset_to(q0, goal, sys)
    s = jax.lax.fori_loop(0, 200, lambda _, s: payload.step(s, action), s)
    return payload.joint_state(s.pipeline_state)["q"]

  nominal_q, heavy_q = jax.jit(jax.vmap(final_q))(jax.tree.map(lambda a, b: jnp.stack([a, b]),
                                                               sys, heavy))
  assert float(jnp.max(jnp.abs(nominal_q - goal))) < 1e-2
  assert float(jnp.max(jnp.abs(heavy_q - goal))) > 5e-2


class _FixedMismatch(env_lib.SeaEnv):
  """`reach-payload` at one fixed mismatch: upper link x `mass`, every K x `stiffness`."""

  def __init__(self, mass, stiffness):
    super().__init__(env_lib.EnvConfig(task="reach-payload"))
    self._mass, self._stiffness = mass, stiffness

  def reset(self, rng):
    state = super().reset(rng)
    sys = self.sys
    sys = sys.replace(link_mass=sys.link_mass.at[2].multiply(self._mass),
                      link_inertia=sys.link_inertia.at[2].multiply(self._mass),
                      stiffness=sys.stiffness * self._stiffness)
    return state.replace(info={**state.info, "sys": sys})


def test_classical_pd_matches_task_spec_figures(payload):
  # TASK_SPEC: over the task's distribution 33% success (16 draws x 32 episodes); at 2 kg, K x 1:
  # 27% (median final error 0.076 rad), both with 256 episodes. The binomial standard error of
  # 256 episodes at p = 0.3 is 2.9%, so 20-50% and 27% +- 8% leave room for sampling noise.
  fixed = _FixedMismatch(2.0, 1.0)
  policy = evaluation.state_policy(baselines.make_classical_policy(payload))

  @jax.jit
  def both():
    return evaluation.evaluate(payload, policy), evaluation.evaluate(fixed, policy)

  over, at_2kg = both()
  over, at_2kg = over.summary(), at_2kg.summary()
  assert 0.20 <= over["success_rate"] <= 0.50, over
  assert 0.04 < over["final_error_median"] < 0.15, over
  assert abs(at_2kg["success_rate"] - 0.27) <= 0.08, at_2kg
  assert abs(at_2kg["final_error_median"] - 0.076) <= 0.02, at_2kg
