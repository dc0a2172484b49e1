"""Baseline controllers of the SEA tasks as env policies: the classical PD along a quintic reference.

The control laws themselves are pure functions of `sea_jax.control`; this module drives them from an
episode's `State` (its start, goal and time), so that they run through `sea_jax.envs.evaluation`
exactly like a learned policy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sea_jax.control import classical
from sea_jax.envs import env as env_lib
from sea_jax.sim import dynamics


def make_classical_policy(env, duration: float = 1.5):
  """The classical controller as a policy of a `position`-mode `SeaEnv`.

  The env's internal controller is Tomei's PD; this policy feeds it a quintic reference from the
  episode's start to its goal over `duration` seconds (TASK_SPEC: Kp 200, Kd 40, 1.5 s). The base
  yaw goes the short way round (its error is wrapped, as in the success test).

  Args:
    env: a `SeaEnv` with `action_mode='position'`.
    duration: length of the reference, s.

  Returns:
    `policy(state: brax State) -> action [3]`, unbatched and pure.

  Raises:
    ValueError: the env is not in position mode.
  """
  if env.config.action_mode != "position":
    raise ValueError(f"make_classical_policy: env action_mode is {env.config.action_mode!r}, "
                     "the classical controller drives the 'position' mode")

  def policy(state) -> jax.Array:
    q0, goal = state.info["start"], state.info["goal"]
    # The goal as seen from the start the short way round, then clipped into the reference box.
    target = q0 + env_lib.wrap_error(goal, q0)
    t = (env.step_index(state.pipeline_state) + 1) * env.dt  # reference for the step ahead
    q_d = classical.quintic(q0, target, t, duration)
    q_d = q_d.at[0].set(dynamics.wrap_angle(q_d[0]))
    return q_d / jnp.asarray(env_lib.POSITION_RANGE, q_d.dtype)

  return policy
