"""Model-based control of the SEA tasks: the arm's Markov state, an exact step, iLQR as an env policy.

The solver and the model fit are pure control-layer functions (`sea_jax.control.ilqr`,
`sea_jax.control.linear_models`); this module connects them to a `SeaEnv`:

- `arm_state(env, data)`: the arm's full mechanical state `x = [q, theta, q', theta']` (`[12]`),
  which is Markov (the next control step depends on it and the action only), unlike the
  observation (see `linear_models`).
- `make_step_fn(env)`: one control step `x' = step(x, a)` of the env's own physics (its backend,
  its `sys`, its action mode), a pure function of the state and the action `a in [-1, 1]^3`. The
  fused backend is differentiable, so `jax.jacfwd` of it (`ilqr.exact_linearization`) gives the
  exact `A_t = dx'/dx`, `B_t = dx'/da` of the 10 physics substeps.
- `reach_problem`: the quadratic cost of a `reach`/`seed` episode around a link-angle reference
  path (by default a quintic from the start to the goal, `quintic_reference`; or a DMP's rollout),
  with the motors at the angles that hold the links against gravity and the gravity torque as the
  nominal action (`reference_from_links`); `make_planner` runs `ilqr` on it from an episode's
  reset state, with exact Jacobians or with `make_fitted_linearization` (rollouts of the
  current controller plus noise, fitted by `linear_models.fit_linear_dynamics`).
- `PlanningWrapper` plans once per episode at reset and keeps the controller in `state.info`;
  `make_ilqr_policy` executes it, so `evaluation.evaluate(PlanningWrapper(env, plan),
  evaluation.state_policy(make_ilqr_policy(env)))` is TASK_SPEC's evaluation of iLQR.

The horizon: one optimization over the whole episode from its start (500 control steps on
`reach`), executed as the time-varying linear controller `u_t = u_bar_t + k_t + K_t (x_t -
x_bar_t)`, whose feedback corrects what the plan did not foresee; no receding horizon.

Torque mode is the intended use (the actions are motor torques over the torque limit); in
position mode the same functions optimize the internal PD's references.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from sea_jax.control import classical, ilqr, linear_models
from sea_jax.envs import env as env_lib
from sea_jax.sim import dynamics
from sea_jax.sim import validate

STATE_SIZE = 12
"""`x = [q (3), theta (3), q' (3), theta' (3)]`."""

ACTION_BOUND = 1.0 - 1e-6
"""The iLQR's box on the action: the env's `[-1, 1]` shrunk by 1e-6 (1e-4 Nm), so that the env's
own `clip` is never evaluated at its corners, where its derivative is 1/2 (`jnp.clip`'s
tie rule) and `B_t` would be halved for a saturated motor."""


def action_limits(dtype=jnp.float32) -> tuple[jax.Array, jax.Array]:
  """`(lower, upper)`, `[3]` each: the box of `ilqr` for the env's actions."""
  b = jnp.full(3, ACTION_BOUND, dtype)
  return -b, b


def arm_state(env: env_lib.SeaEnv, data) -> jax.Array:
  """`[12]` state `[q, theta, q', theta']` of the arm from the physics state."""
  s = env.joint_state(data)
  return jnp.concatenate([s["q"], s["theta"], s["qvel"], s["thetavel"]])


def with_arm_state(env: env_lib.SeaEnv, data, x: jax.Array):
  """`data` with the arm's state set to `x [12]`."""
  idx = env.index
  qpos = data.qpos.at[idx.q_qpos].set(x[0:3]).at[idx.theta_qpos].set(x[3:6])
  qvel = data.qvel.at[idx.q_dof].set(x[6:9]).at[idx.theta_dof].set(x[9:12])
  return data.replace(qpos=qpos, qvel=qvel)


def observation_at(env: env_lib.SeaEnv, state: State, x: jax.Array) -> jax.Array:
  """The observation `env` would give in `state` with the arm's state set to `x [12]`: a pure
  function of `x` to differentiate a policy of the observation by (the episode's goal, step and
  parameters are `state`'s; a wrist force sensor's reading is held at `state`'s)."""
  data = with_arm_state(env, state.pipeline_state, x)
  return env._observe(data, state.info["goal"], state.info.get("sys"))  # pylint: disable=protected-access


def make_step_fn(env: env_lib.SeaEnv) -> Callable[[jax.Array, jax.Array], jax.Array]:
  """One control step of `env`'s physics as `step(x [12], a [3]) -> x' [12]` (pure).

  It runs `env.step` itself (same backend, `env.sys`, action mode and substeps), so a model fitted
  to env rollouts and the exact Jacobians describe the same map. Actions outside `[-1, 1]` are
  clipped by the env, as always.
  """
  template = env.reset_to(jnp.zeros(3), jnp.zeros(3))

  def step(x, a):
    state = template.replace(pipeline_state=with_arm_state(env, template.pipeline_state, x))
    return arm_state(env, env.step(state, a).pipeline_state)

  return step


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
  """The cost of a reach episode and the solver's settings.

  The cost (`reach_problem`) is `ilqr.quadratic_cost` around a reference `x_ref_t` (links along a
  quintic from the start to the goal over `reference_duration`, the base yaw the short way; motors
  at `theta = q + K^-1 g(q)`, velocities their finite differences) and `u_ref_t = g(q_ref_t)` over
  the torque limit (the torque that holds the links there):
  `1/2 sum_t |x_t - x_ref_t|_Q^2 + |u_t - u_ref_t|_R^2 + 1/2 |x_T - x_ref_T|_{Q_f}^2`, with
  diagonal `Q = diag(w_q, w_theta, w_qd, w_thetad)` (each for 3 joints), `R = w_u I` and
  `Q_f = final_scale * Q`.
  """

  reference_duration: float = 1.5
  """Seconds of the quintic reference from the start to the goal (then it rests at the goal)."""
  angle_weight: float = 100.0
  """`w_q`, on the link angles, 1/rad^2."""
  motor_weight: float = 10.0
  """`w_theta`, on the motor angles, 1/rad^2."""
  velocity_weight: float = 1.0
  """`w_qd = w_thetad`, on link and motor velocities, s^2/rad^2."""
  control_weight: float = 1.0
  """`w_u`, on the action (torque over the torque limit) minus its gravity reference."""
  final_scale: float = 100.0
  """`Q_f = final_scale * Q`."""
  ilqr: ilqr.ILQRConfig = dataclasses.field(default_factory=ilqr.ILQRConfig)
  """Solver settings."""

  def __post_init__(self):
    validate.real("reference_duration", self.reference_duration, low=0, low_open=True)
    for name in ("angle_weight", "motor_weight", "velocity_weight", "final_scale"):
      validate.real(name, getattr(self, name), low=0)
    validate.real("control_weight", self.control_weight, low=0, low_open=True)
    if not isinstance(self.ilqr, ilqr.ILQRConfig):
      raise ValueError(f"ilqr: got {type(self.ilqr).__name__}, expected ilqr.ILQRConfig")


def reference_from_links(env: env_lib.SeaEnv, q: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Reference states `[T+1, 12]` and actions `[T, 3]` for a link-angle path `q [T+1, 3]`.

  `q` is sampled at the control steps (a quintic, or a DMP's rollout at `env.dt`). The motors
  follow at `theta = q + spring^-1(g(q))`, the angles that hold the links against gravity
  (`classical.motor_reference`); velocities are central differences; the reference action is
  the gravity torque `g(q_t)` over the torque limit.
  """
  ref = classical.motor_reference(env.geometry, env.spring_law, q)
  vel = lambda p: jnp.gradient(p, env.dt, axis=0)
  x_ref = jnp.concatenate([q, ref.theta_d, vel(q), vel(ref.theta_d)], axis=-1)
  u_ref = dynamics.gravity_torque(env.geometry, q[:-1]) / env.config.arm.torque_limit
  return x_ref, u_ref


def quintic_reference(env: env_lib.SeaEnv, q0: jax.Array, goal: jax.Array,
                      duration: float) -> jax.Array:
  """Link angles `[T+1, 3]` along a quintic from `q0` to `goal` over `duration` s, then at rest.

  The base yaw goes the short way round (to `q0 + wrap(goal - q0)`), as the success test wraps it.
  """
  target = q0 + env_lib.wrap_error(goal, q0)
  t = jnp.arange(env.episode_length + 1) * env.dt
  return classical.quintic(q0, target, t, duration)


def reach_problem(env: env_lib.SeaEnv, q_ref: jax.Array,
                  config: PlannerConfig) -> tuple[ilqr.Cost, jax.Array, jax.Array]:
  """The episode's cost around a link-angle path `q_ref [T+1, 3]` (see `PlannerConfig`).

  Returns:
    `(cost, x_ref [T+1, 12], u_ref [T, 3])`.
  """
  x_ref, u_ref = reference_from_links(env, q_ref)
  return tracking_cost(x_ref, u_ref, config), x_ref, u_ref


def tracking_cost(x_ref: jax.Array, u_ref: jax.Array, config: PlannerConfig) -> ilqr.Cost:
  """`ilqr.quadratic_cost` around `x_ref [T+1, 12]`, `u_ref [T, 3]` with `config`'s diagonal
  weights (see `PlannerConfig`)."""
  w = jnp.repeat(jnp.asarray([config.angle_weight, config.motor_weight, config.velocity_weight,
                              config.velocity_weight], x_ref.dtype), 3)
  Q = jnp.diag(w)
  R = config.control_weight * jnp.eye(u_ref.shape[-1], dtype=x_ref.dtype)
  return ilqr.quadratic_cost(x_ref, u_ref, Q, R, config.final_scale * Q)


def make_planner(env: env_lib.SeaEnv, config: Optional[PlannerConfig] = None,
                 linearize_fn: Optional[Callable] = None,
                 reference_fn: Optional[Callable[[State], jax.Array]] = None):
  """`plan(state, rng) -> ilqr.ILQRResult`: iLQR over the episode from a reset `state`.

  The first nominal is `initial_controller` (a PD around the reference), the cost
  `reach_problem` around the reference path.

  Args:
    env: a `SeaEnv` (torque mode intended).
    config: cost and solver settings; `PlannerConfig()` if None.
    linearize_fn: `linearize_fn(step) -> ilqr.LinearizeFn` to replace the exact Jacobians, e.g.
      `lambda step: make_fitted_linearization(step, 32, 0.02)`. The forward passes always
      run the env's own physics.
    reference_fn: `reference_fn(state) -> q_ref [T+1, 3]`, the link-angle path of the episode
      (e.g. a DMP's rollout to `state.info['goal']`); None: `quintic_reference` from the start to
      the goal over `config.reference_duration`.

  Returns:
    The pure, unbatched planner (vmap it over episodes).
  """
  config = config or PlannerConfig()
  step = make_step_fn(env)
  dynamics_fn = lambda x, u, t: step(x, u)
  linearize = None if linearize_fn is None else linearize_fn(step)
  if reference_fn is None:
    reference_fn = lambda state: quintic_reference(env, state.info["start"], state.info["goal"],
                                                   config.reference_duration)

  def plan(state: State, rng: jax.Array) -> ilqr.ILQRResult:
    x0 = arm_state(env, state.pipeline_state)
    cost, x_ref, u_ref = reach_problem(env, reference_fn(state), config)
    init = initial_controller(env, x_ref, u_ref)
    return ilqr.ilqr(dynamics_fn, cost, x0, init, action_limits(x0.dtype), config.ilqr,
                     linearize=linearize, rng=rng)

  return plan


def initial_controller(env: env_lib.SeaEnv, x_ref: jax.Array,
                       u_ref: jax.Array) -> ilqr.LinearController:
  """The first nominal of `make_planner`: Tomei's motor PD around the reference, in actions.

  `a_t = u_ref_t - (Kp (theta - theta_ref_t) + Kd (theta' - theta'_ref_t)) / torque_limit` with
  the env's `kp`, `kd` (TASK_SPEC's 200 Nm/rad, 40 Nm s/rad), held for each control step. It
  keeps the first rollout of the unstable (upright) arm near the reference, and its gains
  stabilize the rollouts of a fitted linearization's first call.
  """
  T = u_ref.shape[0]
  lim = env.config.arm.torque_limit
  K = jnp.zeros((3, STATE_SIZE), x_ref.dtype)
  K = K.at[:, 3:6].set(-env.config.kp / lim * jnp.eye(3)).at[:, 9:12].set(
      -env.config.kd / lim * jnp.eye(3))
  return ilqr.LinearController(x_bar=x_ref, u_bar=u_ref, k=jnp.zeros_like(u_ref),
                               K=jnp.broadcast_to(K, (T, 3, STATE_SIZE)))


def make_fitted_linearization(step: Callable[[jax.Array, jax.Array], jax.Array],
                              num_rollouts: int, noise: float,
                              prior_strength: float = 1.0) -> ilqr.LinearizeFn:
  """`A_t, B_t` fitted to rollouts around the nominal instead of differentiated.

  Each call runs `num_rollouts` rollouts of the current controller plus Gaussian action noise,
  `u_t = clip(u_bar_t + K_t (x_t - x_bar_t) + noise * eps_t)`, from the nominal's start through
  `step`, and fits `linear_models.fit_linear_dynamics` to them: `num_rollouts * T` env steps per
  call (`ILQRResult.linearizations` counts the calls).

  Args:
    step: `step(x, a) -> x'` (`make_step_fn(env)`).
    num_rollouts: rollouts per fit (static).
    noise: standard deviation of the action noise (in actions, i.e. of the torque limit).
    prior_strength: `fit_linear_dynamics`'s `n_0`.
  """
  if not isinstance(num_rollouts, int) or num_rollouts < 1:
    raise ValueError(f"num_rollouts: got {num_rollouts!r}, must be an integer >= 1")
  if not noise > 0:
    raise ValueError(f"noise: got {noise!r}, must be > 0 (the fit needs excitation)")

  def linearize(x_bar, u_bar, gains, rng):
    controller = ilqr.LinearController(x_bar=x_bar, u_bar=u_bar, k=jnp.zeros_like(u_bar), K=gains)
    xs, us = collect_rollouts(step, controller, x_bar[0], noise, num_rollouts, rng)
    model = linear_models.fit_linear_dynamics(xs, us, prior_strength)
    return model.A, model.B

  return linearize


def collect_rollouts(step: Callable[[jax.Array, jax.Array], jax.Array],
                     controller: ilqr.LinearController, x0: jax.Array, noise: float,
                     num_rollouts: int, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Rollouts of a linear controller plus Gaussian action noise, batched over rollouts.

  `u_t = clip(u_bar_t + k_t + K_t (x_t - x_bar_t) + noise * eps_t)`, `eps_t ~ N(0, I)`, from `x0`.
  This is the exploration of guided policy search: the data for `fit_linear_dynamics`.

  Args:
    step: `step(x, a) -> x'` (`make_step_fn(env)`).
    controller: `[T, ...]` controller.
    x0: `[n]` start state (or `[num_rollouts, n]`, one per rollout).
    noise: action noise standard deviation (of the torque limit), `[]` or `[num_rollouts]`.
    num_rollouts: rollouts (static).
    rng: key.

  Returns:
    `(x [num_rollouts, T+1, n], u [num_rollouts, T, m])`, the applied (clipped) actions.
  """
  lower, upper = action_limits(controller.u_bar.dtype)
  noise = jnp.broadcast_to(jnp.asarray(noise, controller.u_bar.dtype), (num_rollouts,))
  eps = noise[:, None, None] * jax.random.normal(rng, (num_rollouts,) + controller.u_bar.shape,
                                                 controller.u_bar.dtype)
  x0 = jnp.broadcast_to(x0, (num_rollouts,) + controller.x_bar.shape[1:])

  def one(x0, eps_i):
    def body(x, inp):
      xb, ub, k, K, e = inp
      u = jnp.clip(ub + k + K @ (x - xb) + e, lower, upper)
      return step(x, u), (x, u)

    c = controller
    xT, (xs, us) = jax.lax.scan(body, x0, (c.x_bar[:-1], c.u_bar, c.k, c.K, eps_i))
    return jnp.concatenate([xs, xT[None]]), us

  return jax.vmap(one)(x0, eps)


class PlanningWrapper(Wrapper):
  """Plans at every reset and keeps the controller in `state.info['controller']`.

  `SeaEnv.step` carries `info` forward, so the controller is there at every step of the episode
  for `make_ilqr_policy`. The planner's statistics are in `state.info['plan_iterations']`,
  `['plan_converged']`, `['plan_linearizations']` and `['plan_forward_passes']` (`ILQRResult`).
  """

  def __init__(self, env: env_lib.SeaEnv, plan):
    super().__init__(env)
    self._plan = plan

  def reset(self, rng: jax.Array) -> State:
    state = self.env.reset(rng)
    result = self._plan(state, jax.random.fold_in(rng, 1))
    info = {**state.info, "controller": result.controller,
            "plan_iterations": result.iterations, "plan_converged": result.converged,
            "plan_linearizations": result.linearizations,
            "plan_forward_passes": result.forward_passes}
    return state.replace(info=info)


def make_ilqr_policy(env: env_lib.SeaEnv):
  """`policy(state) -> action [3]`: the episode's `LinearController` at the current step.

  For states of a `PlanningWrapper` (the controller is in `state.info['controller']`).
  """

  def policy(state: State) -> jax.Array:
    x = arm_state(env, state.pipeline_state)
    t = env.step_index(state.pipeline_state)
    return ilqr.controller_action(state.info["controller"], x, t, *action_limits(x.dtype))

  return policy
