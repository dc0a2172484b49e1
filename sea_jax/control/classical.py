"""Classical control of the SEA arm: motor-side PD with gravity compensation (Tomei 1991).

For an elastic-joint arm `M(q) q'' + c(q, q') + g(q) = spring(theta - q)`,
`J theta'' + spring(theta - q) = u`, the regulator

    u = Kp (theta_d - theta) - Kd theta' + g(q_d),      theta_d = q_d + spring^-1(g(q_d))

(for a linear spring `theta_d = q_d + K^-1 g(q_d)`) makes `(q, theta) = (q_d, theta_d)` a globally
asymptotically stable equilibrium when `Kp` dominates the gravity stiffness (Tomei, "A simple PD
controller for robots with elastic joints", IEEE TAC 1991). It feeds back motor-side quantities only,
as real SEA drives do. Driven along a smooth (quintic) reference toward the goal it is the baseline
every learned controller is compared with, and the internal controller of the env's `position` mode.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from sea_jax.sim import dynamics


@struct.dataclass
class PDGains:
  """Motor-side PD gains (traced, so they can be vmapped over).

  Attributes:
    kp: proportional gain, Nm/rad (scalar or `[3]`).
    kd: derivative gain, Nm s/rad (scalar or `[3]`).
  """

  kp: float | jax.Array = 200.0
  kd: float | jax.Array = 40.0


class MotorReference(NamedTuple):
  """What the PD needs from a link reference `q_d`: its motor angle and feed-forward torque."""

  theta_d: jax.Array  # [..., 3] motor-angle reference, rad
  tau_ff: jax.Array  # [..., 3] gravity feed-forward g(q_d), Nm


def motor_reference(geom: dynamics.ArmGeometry, law: dynamics.SpringLaw,
                    q_d: jax.Array) -> MotorReference:
  """Motor angle holding the links at `q_d` against gravity: `theta_d = q_d + spring^-1(g(q_d))`.

  Args:
    geom: the arm's geometry (for `g(q)`).
    law: the spring law.
    q_d: `[..., 3]` link-angle reference.
  """
  g = dynamics.gravity_torque(geom, q_d)
  return MotorReference(theta_d=q_d + dynamics.spring_deflection(law, g), tau_ff=g)


def motor_pd(gains: PDGains, ref: MotorReference, theta: jax.Array, thetavel: jax.Array,
             continuous: tuple[bool, ...] = (True, False, False)) -> jax.Array:
  """Tomei's PD: `u = Kp (theta_d - theta) - Kd theta' + g(q_d)`, Nm (unclipped).

  Args:
    gains: PD gains.
    ref: motor reference from `motor_reference`.
    theta: `[..., 3]` motor angles; thetavel: `[..., 3]` motor velocities.
    continuous: per joint (static), whether it turns without limit, so that its angle error is
      wrapped to [-pi, pi] (the base yaw: references pi and -pi are the same pose, and the motor
      takes the short way).
  """
  err = ref.theta_d - theta
  wrapped = dynamics.wrap_angle(err)
  err = jnp.where(jnp.asarray(continuous), wrapped, err)
  return gains.kp * err - gains.kd * thetavel + ref.tau_ff


def quintic(q0: jax.Array, goal: jax.Array, t: jax.Array, duration: float) -> jax.Array:
  """Minimum-jerk (quintic) interpolation from `q0` at t=0 to `goal` at `t >= duration`, at rest.

  `q_d(t) = q0 + (g - q0) (10 s^3 - 15 s^4 + 6 s^5)`, `s = clip(t / duration, 0, 1)`.

  Args:
    q0, goal: `[..., 3]` start and goal.
    t: `[...]` time, s.
    duration: s.
  """
  s = jnp.clip(t / duration, 0.0, 1.0)[..., None]
  return q0 + (goal - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5)
