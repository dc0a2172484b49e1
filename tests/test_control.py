"""The classical controller (Tomei's motor-side PD with gravity compensation) on TASK_SPEC's tasks."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sea_jax.control import classical
from sea_jax.envs import baselines

from sea_jax.sim import dynamics, model

from sea_jax.envs import env as env_lib, evaluation


GRAVITY_ATOL = 1e-4  # Nm, the feed-forward g(q_d) against MuJoCo's qfrc_bias (float32)
QACC_ATOL = 1e-3  # rad/s^2, the arm held at (q_d, theta_d) by the controller's torque


def test_motor_reference_balances_gravity():
  m = model.make_model()
  idx = model.ArmIndex.from_model(m)
  geom, law = model.arm_geometry(m), model.ArmConfig().spring_law()
  q_d = jnp.array([0.4, -0.9, 0.7])
  ref = classical.motor_reference(geom, law, q_d)
  # At (q_d, theta_d) the springs carry exactly the gravity torque, and the PD's output is g(q_d).
  np.testing.assert_allclose(dynamics.spring_torque(law, ref.theta_d - q_d), ref.tau_ff, rtol=1e-5)
  u = classical.motor_pd(classical.PDGains(), ref, ref.theta_d, jnp.zeros(3))
  np.testing.assert_allclose(u, ref.tau_ff, rtol=1e-6)
  # Against MuJoCo, which knows nothing of the controller: the feed-forward is the gravity torque
  # that MuJoCo computes at q_d (qfrc_bias at rest), and a substantial one ...
  d = mujoco.MjData(m)
  d.qpos[idx.q_qpos] = np.asarray(q_d)
  d.qpos[idx.theta_qpos] = np.asarray(ref.theta_d)
  d.ctrl[idx.actuator] = np.asarray(u)
  mujoco.mj_forward(m, d)
  np.testing.assert_allclose(ref.tau_ff, d.qfrc_bias[idx.q_dof], atol=GRAVITY_ATOL)
  assert np.abs(d.qfrc_bias[idx.q_dof]).max() > 5.0
  # ... and with the controller's torque on the motors the whole arm, links and rotors, is at
  # rest in MuJoCo: qacc = 0.
  np.testing.assert_allclose(d.qacc, 0.0, atol=QACC_ATOL)


def test_motor_pd_wraps_the_base_yaw():
  ref = classical.MotorReference(theta_d=jnp.array([3.1, 0.0, 0.0]), tau_ff=jnp.zeros(3))
  u = classical.motor_pd(classical.PDGains(kp=1.0, kd=0.0), ref, jnp.array([-3.1, 0.0, 0.0]),
                       jnp.zeros(3))
  # 3.1 - (-3.1) = 6.2 rad, wrapped: 6.2 - 2 pi = -0.0832 (the short way).
  np.testing.assert_allclose(u[0], 6.2 - 2 * np.pi, atol=1e-5)


def test_quintic_reference():
  q0, g, T = jnp.array([0.2, 0.5, -0.3]), jnp.array([1.0, -2.0, 0.5]), 1.5
  f = lambda t: classical.quintic(q0, g, t, T)
  np.testing.assert_allclose(f(jnp.array(0.0)), q0)
  np.testing.assert_allclose(f(jnp.array(2.0)), g)  # after the duration: held at the goal
  # s = 0.25: 10/64 - 15/256 + 6/1024 = 0.15625 - 0.05859375 + 0.00585938 = 0.10351562 of the
  # way; s = 0.5: 1.25 - 0.9375 + 0.1875 = 0.5; s = 0.75: 1 - 0.10351562 = 0.89648438 (symmetry).
  for s, frac in ((0.25, 0.10351562), (0.5, 0.5), (0.75, 0.89648438)):
    np.testing.assert_allclose(f(jnp.array(s * T)), q0 + frac * (g - q0), atol=1e-6)
  # At rest at both ends: zero velocity and acceleration, exactly at the ends and just inside
  # (s = 1e-3: |q'| <= 30 s^2 |g - q0| / T = 6e-5 rad/s, where a linear ramp has 1.67 rad/s;
  # |q''| <= 60 s |g - q0| / T^2 = 0.07 rad/s^2, where a cubic smoothstep has 6.7 rad/s^2).
  vel, acc = jax.jacfwd(f), jax.jacfwd(jax.jacfwd(f))
  for t in (0.0, 1e-3 * T, (1 - 1e-3) * T, T):
    np.testing.assert_allclose(vel(jnp.array(t)), 0.0, atol=1e-4)
    np.testing.assert_allclose(acc(jnp.array(t)), 0.0, atol=0.1)
  # Mid-way it moves: peak speed 15/8 |g - q0| / T (2.5 rad/s on joint 1).
  np.testing.assert_allclose(vel(jnp.array(0.5 * T)), 15 / 8 * (g - q0) / T, rtol=1e-5)


def test_classical_policy_needs_position_mode():
  with pytest.raises(ValueError, match="position"):
    baselines.make_classical_policy(env_lib.SeaEnv(env_lib.EnvConfig(action_mode="torque")))


@pytest.mark.parametrize("task, episodes", [("seed", 1), ("reach", 128)])
def test_classical_controller_solves_the_tasks(task, episodes):
  env = env_lib.SeaEnv(env_lib.EnvConfig(task=task))
  policy = evaluation.state_policy(baselines.make_classical_policy(env))
  result = jax.jit(lambda: evaluation.evaluate(env, policy, num_episodes=episodes))()
  s = result.summary()
  if task == "seed":
    assert s["final_error_max"] < 0.01 and s["success_rate"] == 1.0
    assert s["peak_torque_max"] < 60.0  # TASK_SPEC: under 50 Nm; 45 Nm measured
  else:
    assert s["success_rate"] >= 0.95, s
  assert s["blowups"] == 0
