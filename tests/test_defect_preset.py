"""The source paper's PyBullet defect as a preset: massless rotors and a 100 rad/s speed clamp.

The real arm passes the analytic-frequency check of the elbow's SEA pair; the defect preset fails
it, through the same env (so the env's clamp is what is tested, not a separate loop).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.envs import env as env_lib
from sea_jax.sim import model

# Elbow pair: link 3 about its hinge I_yy + m l^2 = 0.33 + 1 * 0.5^2 = 0.58 kg m^2, rotor 3
# J = 1 kg m^2: omega = sqrt(521 (1/1 + 1/0.58)) = 37.66 rad/s (tests/test_dynamics.py).
ELBOW_OMEGA = math.sqrt(521.0 * (1 / 1.0 + 1 / 0.58))


def _elbow_frequency(arm: model.ArmConfig, seconds: float = 1.0) -> float:
  """omega of theta3 - q3 from a 0.05 rad deflection at rest, zero torque, 1 kHz samples; inf
  where the deflection never crosses zero upward twice."""
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque", arm=arm,
                                         substeps=1, episode_length=int(seconds * 1000)))
  state = env.reset_to(jnp.zeros(3), jnp.zeros(3))
  th3 = env.index.theta_qpos[2]
  state = state.replace(pipeline_state=state.pipeline_state.replace(
      qpos=state.pipeline_state.qpos.at[th3].set(0.05)))

  def body(s, _):
    s = env.step(s, jnp.zeros(3))
    js = env.joint_state(s.pipeline_state)
    return s, js["theta"][2] - js["q"][2]

  _, defl = jax.jit(lambda s: jax.lax.scan(body, s, None, length=env.episode_length))(state)
  defl = np.asarray(defl)
  s = np.nonzero((defl[:-1] < 0) & (defl[1:] >= 0))[0]
  if len(s) < 2:
    return math.inf
  t = (s + defl[s] / (defl[s] - defl[s + 1]) + 1) * 1e-3
  return 2 * math.pi / np.mean(np.diff(t))


def test_real_arm_passes_the_analytic_frequency_check():
  # The whole arm: the free shoulder and base take part in the motion (the two-body formula
  # ignores them), which puts the measured 42.6 rad/s 13% above it; the elbow-only model of
  # tests/test_dynamics.py matches it to 1%. The defect is off by far more (below).
  arm = model.ArmConfig(gravity=0.0, rotor_damping=0.0, link_damping=0.0)
  assert _elbow_frequency(arm) == pytest.approx(ELBOW_OMEGA, rel=0.15)


def test_pybullet_defect_fails_it_and_saturates_at_the_clamp():
  arm = model.pybullet_defect(gravity=0.0, rotor_damping=0.0, link_damping=0.0)
  assert arm.velocity_clamp == 100.0
  assert np.all(np.asarray(arm.rotor_inertia) <= 1e-6)
  omega = _elbow_frequency(arm)
  # It chatters at the 1 kHz step's Nyquist rate (pi / 1 ms = 3142 rad/s), not at 38 rad/s.
  assert omega > 10 * ELBOW_OMEGA, omega
  # The clamp holds: no joint speed beyond 100 rad/s, and the massless rotor reaches it.
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque", arm=arm))
  state = env.reset(jax.random.PRNGKey(0))
  step = jax.jit(env.step)
  peak = 0.0
  for _ in range(20):
    state = step(state, jnp.ones(3))
    peak = max(peak, float(jnp.max(jnp.abs(state.pipeline_state.qvel))))
  assert peak == pytest.approx(100.0, abs=1e-3)


def test_velocity_clamp_is_validated():
  with pytest.raises(ValueError, match="velocity_clamp"):
    model.ArmConfig(velocity_clamp=0.0)
  with pytest.raises(ValueError, match="velocity_clamp"):
    model.ArmConfig(velocity_clamp=float("inf"))
  assert model.ArmConfig().velocity_clamp is None
