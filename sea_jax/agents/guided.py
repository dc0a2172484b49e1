"""Guided exploration: local linear models across the batch, control-limited iLQR, a trust region.

The first source's "efficient exploration", after Guided Policy Search (Levine and Koltun 2013;
Levine and Abbeel 2014, "Learning neural network policies with guided policy search under unknown
dynamics"; Montgomery and Levine 2016, mirror-descent GPS): instead of noise around the actor, the
envs are driven by time-varying linear controllers, one per *condition* (an episode's start,
goal and hidden parameters), which are improved between iterations by iLQR on dynamics fitted
to their own rollouts; the actor is trained to reproduce them (`sea_jax.agents.ddpg` and
`sea_jax.agents.demo_dpg` with `exploration='guided'`; `end_iteration` is their shared step
after an iteration's rollouts).

One iteration (one episode of every env, all envs in lockstep):

1. Conditions: the `num_envs` envs form `M = num_envs / rollouts` conditions of `rollouts` envs
   each; the envs of a condition reset from the same key, so they share the start, the goal and
   (on `reach-payload`) the unknown payload and stiffness.
2. Rollouts: every env runs its condition's controller plus Gaussian noise,
   `u_k = clip(u_bar_k + k_k + K_k (x_k - x_bar_k) + noise * eps_k)`, at the agent's decisions
   (`action_repeat` control steps each); `x` is the arm's Markov state
   `model_based.arm_state = [q, theta, q', theta']` at each decision.
3. Fit (`linear_models.fit_linear_dynamics`, per condition): `x_{k+1} = A_k x_k + B_k u_k + c_k`
   from the condition's `rollouts` rollouts, with the pooled-data prior that makes a handful of
   rollouts per step usable (GPS's); the vectorized batch gives every condition its own
   rollouts, and the fit sees the condition's real parameters, which the nominal model lacks.
4. C-step (`c_step`): `ilqr.ilqr` on the fitted model with the box limits `[-1, 1]` (Tassa et
   al.'s projected-Newton QP) minimizes the task cost (`condition_cost`: link angles along a
   quintic to the goal, or along the env's privileged path of the episode where it has one
   (`SeaEnv.privileged_path`: on `insert`, the descent onto the hole it displaced), velocities, the action's deviation from its reference, a heavy final
   term) plus the trust region's penalty toward the previous controller,
   `eta / (2 noise^2) |u - u_old(x)|^2`, the KL between the two controllers' Gaussian action
   distributions (of std `noise`) at `x`. GPS's dual step on `eta`, done in parallel: iLQR is
   solved for `eta * ETA_FACTORS` at once (`vmap`), and the smallest `eta` whose KL along the
   new nominal, `mean_k |u_new - u_old|^2 / (2 noise^2)`, is within `kl_step` is taken (the
   largest if none is); it is kept for the condition's next iteration.
5. Conditions live for `condition_iterations` iterations (staggered, so `1 / L` of them are new
   at each iteration); a new condition starts from `initial_controller`, the classical
   controller (position mode: the quintic reference itself, which the env's internal PD tracks;
   torque mode: Tomei's motor PD around it), and `eta = 1`.

The actor is fit to the controllers' mean actions at the visited states, stored in the replay
buffer beside each transition as the `teacher` action and relabelled after the C-step with the
improved controller's action (`relabel`; GPS's supervised step follows its C-step, so no label
is the classical controller's); the transitions feed the critic as always (`ddpg`); the actor's loss is TD3+BC's (Fujimoto and Gu 2021): `mean |mu(s) - teacher|^2
- lambda mean Q(s, mu(s))` with `lambda = alpha / mean |Q|`, so `alpha = 0` is GPS's pure
supervised step.

The trust region's anchor (`trust_region`): 'controller' (the default) is the condition's previous
local controller (Levine and Abbeel 2014); 'actor' is mirror-descent GPS's (Montgomery and Levine
2016): the actor linearized along the condition's rollouts (`linearize_actor`, from the exact
Jacobian of the actor composed with the observation of the arm's state, averaged over the
condition's rollouts), so each C-step moves the controllers at most `kl_step` away from what the
actor already does, and what the actor is taught stays within its reach; a new condition's iLQR
still starts from its classical controller.

Where this differs from GPS: the local controllers' noise is a fixed isotropic `noise` (GPS uses
`Q_uu^-1` of the C-step), so the KL is the mean-action term only; `kl_step` is fixed (MDGPS adapts
it from the predicted against the actual improvement); conditions are replaced as they age, so
the actor sees many of them.

Everything here is pure and un-jitted; the learners' `make_trainer` call it inside their chunk.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from flax import struct

from sea_jax.control import classical, ilqr, linear_models
from sea_jax.envs import env as env_lib
from sea_jax.envs import model_based
from sea_jax.sim import validate

ETA_FACTORS = (0.1, 0.3, 1.0, 3.0, 10.0, 100.0, 1e3, 1e4)
"""The trust region's `eta` values solved at once, as factors on the condition's last `eta`."""
ETA_RANGE = (1e-4, 1e6)
"""`eta` is kept inside this range."""
REFERENCES = ("quintic", "goal")
"""`GuidedConfig.reference`'s values: the shape of the cost's reference for the link angles."""
TRUST_REGIONS = ("controller", "actor")
"""`GuidedConfig.trust_region`'s values: the C-step's KL to the previous controller, or to the
linearized actor (mirror-descent GPS)."""
METRICS = ("guided_kl", "guided_eta", "guided_predicted_cost", "guided_model_error")
"""The C-step's metrics (`improve`), `train/<name>` in a learner's chunk metrics."""


GUIDED_COST = model_based.PlannerConfig(motor_weight=0.0,
                                        ilqr=ilqr.ILQRConfig(max_iterations=10))
"""The default `GuidedConfig.cost`: the planner's weights without the motor term."""


@dataclasses.dataclass(frozen=True)
class GuidedConfig:
  """Settings of guided exploration (see the module docstring), validated on construction."""

  rollouts: int = 8
  """Envs (rollouts) per condition; `num_envs` must be a multiple of it (per device)."""
  condition_iterations: int = 4
  """Iterations a condition lives for before a new one replaces it."""
  noise: float = 0.02
  """Std of the Gaussian noise on the controllers' actions (action units); it excites the
  rollouts for the fit and sets the KL's scale."""
  kl_step: float = 2.0
  """The trust region: the largest mean KL per decision between a condition's new controller
  and its anchor (the old controller, or the linearized actor), in units of `1 / (2 noise^2)`
  times the squared action change: 2 allows ~0.04 action units per joint at `noise` 0.02.
  Around the actor, a wider step (`ddpg.MDGPS_SETTINGS`: 50) lets the controllers lead it."""
  prior_strength: float = 1.0
  """`fit_linear_dynamics`'s pseudo-samples of the pooled fit."""
  cost: model_based.PlannerConfig = dataclasses.field(default_factory=lambda: GUIDED_COST)
  """The task cost around each condition's reference (its weights and the quintic's duration;
  `motor_weight` 0: the motors' reference holds the links with the nominal model's gravity,
  wrong on `reach-payload`) and the iLQR settings of a C-step (the fitted model is linear, so 10
  iterations are plenty). In position mode `control_weight` is on the action's distance to the
  quintic reference, in torque mode to the nominal gravity torque."""
  actor_rollouts: int = 4
  """Rollouts of each condition driven by the actor (plus the same noise) instead of the
  controller, still labelled with the controller's action at the states they visit (DAgger's
  remedy for the actor drifting off the controllers' states); the fit uses every rollout."""

  reference: str = "quintic"
  """The cost's reference (`REFERENCES`): 'quintic', the links along a quintic from the start
  to the goal over `cost.reference_duration`; 'goal', at the goal from the first step. On a task
  whose env has a privileged path (`SeaEnv.privileged_path`; `insert`: the descent onto the
  displaced hole), 'quintic' follows that path and 'goal' holds its last point. The
  quintic's cost at a state depends on the episode's start, which the actor does not observe,
  so the controllers' actions are not a function of the observation until the quintic ends;
  the goal's cost is (its optimal controller is the state's and the goal's alone, up to the
  hidden parameters)."""
  trust_region: str = "controller"
  """What the C-step's KL is measured against (`TRUST_REGIONS`): 'controller', the condition's
  previous controller; 'actor', the actor linearized along the condition's rollouts (MDGPS)."""

  def __post_init__(self):
    for name, allowed in (("reference", REFERENCES), ("trust_region", TRUST_REGIONS)):
      if getattr(self, name) not in allowed:
        raise ValueError(f"{name}: got {getattr(self, name)!r}, expected one of "
                         f"{', '.join(map(repr, allowed))}")
    for name in ("rollouts", "condition_iterations"):
      validate.integer(name, getattr(self, name), low=1)
    if self.rollouts < 2:
      raise ValueError(f"rollouts: got {self.rollouts}, must be >= 2 (a fit needs a spread)")
    validate.integer("actor_rollouts", self.actor_rollouts, low=0)
    if self.actor_rollouts >= self.rollouts:
      raise ValueError(f"actor_rollouts: got {self.actor_rollouts}, must be < rollouts "
                       f"({self.rollouts}): the controllers need rollouts of their own")
    for name in ("noise", "kl_step"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    validate.real("prior_strength", self.prior_strength, low=0)
    if not isinstance(self.cost, model_based.PlannerConfig):
      raise ValueError(f"cost: got {type(self.cost).__name__}, expected "
                       f"model_based.PlannerConfig")


class Reference(NamedTuple):
  """A condition's reference at the decisions: `x_ref [T+1, 12]`, `u_ref [T, 3]`."""

  x: jax.Array
  u: jax.Array


@struct.dataclass
class Conditions:
  """The local controllers and their conditions (leading axis `[M]`, per device).

  Attributes:
    keys: `[M, 2]` reset keys (every env of a condition resets from its key).
    controller: `[M, ...]` time-varying linear controllers over the decisions.
    reference: `[M, ...]` each condition's cost reference.
    eta: `[M]` trust-region weights.
    age: `[M]` int32 iterations the condition has run.
  """

  keys: jax.Array
  controller: ilqr.LinearController
  reference: Reference
  eta: jax.Array
  age: jax.Array


def reference(env: env_lib.SeaEnv, q0: jax.Array, goal: jax.Array, num_decisions: int,
              action_repeat: int, duration: float, shape: str = "quintic",
              path: jax.Array | None = None) -> Reference:
  """A condition's reference at its decisions, from its start `q0` and `goal`.

  Links along a quintic to the goal over `duration` (`shape='quintic'`), or at the goal
  throughout (`'goal'`, at rest), the base yaw the short way round, or the long way where
  the short way's target lies outside position mode's reach; or along the episode's
  privileged `path` `[>= num_decisions * action_repeat + 1, 3]` where the env has one
  (`SeaEnv.privileged_path`: on `insert`, the descent onto the displaced hole; `'goal'`: its
  last point throughout). Motors at the angles that hold the links against gravity
  (`model_based.reference_from_links`, nominal model). The action's reference for decision `k`
  is the one for the end of its hold, step `(k + 1) action_repeat`: in position mode the link
  angles over `POSITION_RANGE`, in torque mode the nominal gravity torque over the torque limit.
  """
  steps = num_decisions * action_repeat + 1
  if path is not None:
    q = path[:steps]
    if shape == "goal":
      q = jnp.broadcast_to(q[-1], q.shape)
  else:
    target = q0 + env_lib.wrap_error(goal, q0)
    reach = jnp.asarray(env_lib.POSITION_RANGE[0], target.dtype)
    yaw = jnp.where(jnp.abs(target[0]) > reach, target[0] - 2 * jnp.pi * jnp.sign(target[0]),
                    target[0])
    target = target.at[0].set(yaw)
    t = jnp.arange(steps) * env.dt
    if shape == "goal":
      q = jnp.broadcast_to(target, t.shape + target.shape)
    else:
      q = classical.quintic(q0, target, t, duration)
  x_ref, u_torque = model_based.reference_from_links(env, q)
  ends = jnp.arange(1, num_decisions + 1) * action_repeat
  if env.config.action_mode == "position":
    u_ref = q[ends] / jnp.asarray(env_lib.POSITION_RANGE, q.dtype)
  else:
    u_ref = u_torque[ends - 1]
  return Reference(x=x_ref[::action_repeat], u=jnp.clip(u_ref, -1.0, 1.0))


def initial_controller(env: env_lib.SeaEnv, ref: Reference) -> ilqr.LinearController:
  """A new condition's controller: the classical one around its reference.

  Position mode: the reference actions themselves (`K = 0`: the env's internal PD is the
  feedback, as the classical baseline). Torque mode: Tomei's motor PD around the reference
  (`model_based.initial_controller`), which needs one decision per control step.
  """
  if env.config.action_mode == "position":
    T, m = ref.u.shape
    return ilqr.LinearController(x_bar=ref.x, u_bar=ref.u, k=jnp.zeros_like(ref.u),
                                 K=jnp.zeros((T, m, ref.x.shape[-1]), ref.u.dtype))
  return model_based.initial_controller(env, ref.x, ref.u)


def condition_cost(ref: Reference, config: GuidedConfig) -> ilqr.Cost:
  """The task cost of a condition around its reference (`config.cost`'s weights)."""
  return model_based.tracking_cost(ref.x, ref.u, config.cost)


def mean_action(controller: ilqr.LinearController, x: jax.Array, t: jax.Array) -> jax.Array:
  """`u_bar_t + k_t + K_t (x - x_bar_t)` (unclipped), `[m]`."""
  return controller.u_bar[t] + controller.k[t] + controller.K[t] @ (x - controller.x_bar[t])


def with_trust_region(cost: ilqr.Cost, old: ilqr.LinearController, eta: jax.Array,
                      noise: float) -> ilqr.Cost:
  """`cost` plus `eta / (2 noise^2) |u - u_old(x, t)|^2`, the KL penalty toward `old`."""
  scale = eta / (2.0 * noise**2)

  def running(x, u, t):
    du = u - mean_action(old, x, t)
    return cost.running(x, u, t) + scale * du @ du

  return ilqr.Cost(running=running, final=cost.final)


def kl_along(new: ilqr.LinearController, old: ilqr.LinearController, noise: float) -> jax.Array:
  """`mean_k |u_new(x_k) - u_old(x_k)|^2 / (2 noise^2)` along `new`'s nominal states: the KL
  between the two controllers' action distributions (std `noise`), averaged over the decisions."""
  t = jnp.arange(new.u_bar.shape[0])
  du = jax.vmap(lambda x, k: mean_action(new, x, k) - mean_action(old, x, k))(new.x_bar[:-1], t)
  return jnp.mean(jnp.sum(du**2, axis=-1)) / (2.0 * noise**2)


def linearize_actor(x: jax.Array, u: jax.Array, jacobian: jax.Array) -> ilqr.LinearController:
  """The actor as one time-varying linear controller of a condition (MDGPS's linearized policy).

  Each rollout's first-order expansion of the actor at its state, `u_r + J_r (x - x_r)`, is
  taken around the rollouts' mean state and averaged: `x_bar_t = mean_r x_r,t`,
  `u_bar_t = mean_r [u_r,t + J_r,t (x_bar_t - x_r,t)]`, `K_t = mean_r J_r,t` (exact for an actor
  linear in the state).

  Args:
    x: `[R, T+1, n]` arm states of the rollouts at the decisions and after the last.
    u: `[R, T, m]` the actor's actions at the first `T`.
    jacobian: `[R, T, m, n]` their Jacobians with respect to the arm's state.
  """
  T = u.shape[1]
  x_t = x[:, :T]
  x_bar = jnp.mean(x, axis=0)
  u_bar = jnp.mean(u + jnp.einsum("rtij,rtj->rti", jacobian, x_bar[None, :T] - x_t), axis=0)
  return ilqr.LinearController(x_bar=x_bar, u_bar=u_bar, k=jnp.zeros_like(u_bar),
                               K=jnp.mean(jacobian, axis=0))


class CStep(NamedTuple):
  """What `c_step` returns for one condition."""

  controller: ilqr.LinearController
  eta: jax.Array  # [] the trust-region weight taken
  kl: jax.Array  # [] its KL to the old controller
  predicted_cost: jax.Array  # [] task cost of its nominal under the fitted model
  model_error: jax.Array  # [] one-step prediction error of the fit on its own data, rad (q)


def c_step(x: jax.Array, u: jax.Array, old: ilqr.LinearController, eta: jax.Array,
           ref: Reference, config: GuidedConfig,
           anchor: Optional[ilqr.LinearController] = None,
           kl_step: Optional[jax.Array] = None) -> CStep:
  """One condition's new controller from its rollouts (see the module docstring).

  Args:
    x: `[R, T+1, 12]` arm states of the condition's rollouts at the decisions.
    u: `[R, T, 3]` the actions applied (clipped, noise included).
    old: the controller that ran them (iLQR's starting point).
    eta: `[]` the condition's last trust-region weight.
    ref: the condition's reference.
    config: settings.
    anchor: what the trust region is around: `old` if None (`trust_region='controller'`), the
      linearized actor (`linearize_actor`) with `trust_region='actor'`.
    kl_step: `[]` the trust region's size, `config.kl_step` if None; a traced value lets one
      compiled C-step serve every size (a schedule that adapts it, as MDGPS does).
  """
  anchor = old if anchor is None else anchor
  kl_step = config.kl_step if kl_step is None else kl_step
  model = linear_models.fit_linear_dynamics(x, u, config.prior_strength)
  pred = linear_models.predict(model, x, u)
  model_error = jnp.sqrt(jnp.mean((pred[..., :3] - x[:, 1:, :3])**2))
  dynamics = linear_models.linear_dynamics_fn(model)
  cost = condition_cost(ref, config)
  x0 = jnp.mean(x[:, 0], axis=0)
  limits = model_based.action_limits(x.dtype)
  solver = config.cost.ilqr
  etas = jnp.clip(eta * jnp.asarray(ETA_FACTORS, x.dtype), *ETA_RANGE)

  def solve(e):
    result = ilqr.ilqr(dynamics, with_trust_region(cost, anchor, e, config.noise), x0, old,
                       limits, solver)
    c = result.controller
    return c, kl_along(c, anchor, config.noise), ilqr.trajectory_cost(cost, result.x, result.u)

  controllers, kls, costs = jax.vmap(solve)(etas)
  ok = kls <= kl_step
  i = jnp.where(jnp.any(ok), jnp.argmax(ok), etas.shape[0] - 1)
  pick = lambda a: a[i]
  return CStep(controller=jax.tree.map(pick, controllers), eta=etas[i], kl=kls[i],
               predicted_cost=costs[i], model_error=model_error)


def new_conditions(env: env_lib.SeaEnv, keys: jax.Array, num_decisions: int, action_repeat: int,
                   config: GuidedConfig, age: jax.Array) -> Conditions:
  """Conditions for reset keys `[M, 2]`: their references, initial controllers, `eta = 1`."""
  def one(key):
    state = env.reset(key)
    ref = reference(env, state.info["start"], state.info["goal"], num_decisions, action_repeat,
                    config.cost.reference_duration, config.reference,
                    path=env.privileged_path(state))
    return initial_controller(env, ref), ref

  controller, ref = jax.vmap(one)(keys)
  return Conditions(keys=keys, controller=controller, reference=ref,
                    eta=jnp.ones(keys.shape[:1], jnp.float32), age=age)


def replace_aged(env: env_lib.SeaEnv, conditions: Conditions, rng: jax.Array, num_decisions: int,
                 action_repeat: int, config: GuidedConfig) -> Conditions:
  """Conditions one iteration older, the ones at `condition_iterations` replaced by new ones."""
  age = conditions.age + 1
  fresh = new_conditions(env, jax.random.split(rng, age.shape[0]), num_decisions, action_repeat,
                         config, jnp.zeros_like(age))
  old = age >= config.condition_iterations
  aged = conditions.replace(age=age)
  return jax.tree.map(lambda f, c: jnp.where(old.reshape(old.shape + (1,) * (c.ndim - 1)), f, c),
                      fresh, aged)


def initial_conditions(env: env_lib.SeaEnv, rng: jax.Array, num_conditions: int,
                       num_decisions: int, action_repeat: int,
                       config: GuidedConfig) -> Conditions:
  """The first conditions, their ages staggered (`m mod L`) so that they are replaced in turn."""
  age = jnp.arange(num_conditions, dtype=jnp.int32) % config.condition_iterations
  return new_conditions(env, jax.random.split(rng, num_conditions), num_decisions, action_repeat,
                        config, age)


def arm_states(env: env_lib.SeaEnv, env_state) -> jax.Array:
  """`[E, 12]` arm states (`model_based.arm_state`) of a batch of `E` envs' states."""
  return jax.vmap(lambda d: model_based.arm_state(env, d))(env_state.pipeline_state)


def env_keys(conditions: Conditions, rollouts: int) -> jax.Array:
  """`[M * rollouts, 2]` reset keys of the envs: each condition's key `rollouts` times."""
  return jnp.repeat(conditions.keys, rollouts, axis=0)


def actions(conditions: Conditions, x: jax.Array, k: jax.Array, rollouts: int, noise: float,
            rng: jax.Array, actor_action: Optional[jax.Array] = None,
            actor_rollouts: int = 0) -> tuple[jax.Array, jax.Array]:
  """The envs' actions at decision `k`: `(applied, teacher)`, `[M * rollouts, 3]` each.

  `teacher` is the condition's controller's mean action at the env's state (clipped), what the
  actor learns to reproduce; `applied` adds the exploration noise (clipped) to it, or, in the
  first `actor_rollouts` envs of each condition, to `actor_action` (`[M * rollouts, 3]`).
  """
  lower, upper = model_based.action_limits(x.dtype)
  M = conditions.keys.shape[0]
  # Each condition's controller is applied to its own envs' states (no per-env copy of it).
  per_condition = lambda c, xs: jax.vmap(
      lambda xi: ilqr.controller_action(c, xi, k, lower, upper))(xs)
  mean = jax.vmap(per_condition)(conditions.controller,
                                 x.reshape((M, rollouts) + x.shape[1:])).reshape(x.shape[:1] + (-1,))
  base = mean
  if actor_rollouts:
    by_actor = (jnp.arange(mean.shape[0]) % rollouts) < actor_rollouts
    base = jnp.where(by_actor[:, None], actor_action, mean)
  applied = jnp.clip(base + noise * jax.random.normal(rng, mean.shape, mean.dtype), lower, upper)
  return applied, mean


def relabel(conditions: Conditions, x: jax.Array, rollouts: int) -> jax.Array:
  """The conditions' (new) controllers' mean actions at states their envs visited.

  Args:
    conditions: `[M]` conditions.
    x: `[M * rollouts, T, 12]` arm states at the decisions (`T` of them).
    rollouts: envs per condition.

  Returns:
    `[M * rollouts, T, 3]` actions, clipped to the box.
  """
  lower, upper = model_based.action_limits(x.dtype)
  M = conditions.keys.shape[0]
  t = jnp.arange(x.shape[1])
  one = lambda c, xs: jax.vmap(lambda xk, k: ilqr.controller_action(c, xk, k, lower, upper))(xs, t)
  per_condition = lambda c, xs: jax.vmap(lambda xi: one(c, xi))(xs)
  labels = jax.vmap(per_condition)(conditions.controller,
                                   x.reshape((M, rollouts) + x.shape[1:]))
  return labels.reshape(x.shape[:2] + labels.shape[-1:])


def improve(conditions: Conditions, x: jax.Array, u: jax.Array, rollouts: int,
            config: GuidedConfig, actor: Optional[tuple[jax.Array, jax.Array]] = None
            ) -> tuple[Conditions, dict[str, jax.Array]]:
  """The C-step of every condition from the envs' rollouts.

  Args:
    conditions: `[M]` conditions that ran.
    x: `[M * rollouts, T+1, 12]` arm states at the decisions.
    u: `[M * rollouts, T, 3]` applied actions.
    rollouts: envs per condition.
    config: settings.
    actor: with `trust_region='actor'` (required there): the actor's actions `[M * rollouts, T,
      3]` at the envs' states and their Jacobians `[M * rollouts, T, 3, 12]` with respect to
      the arm's state, which `linearize_actor` turns into each condition's anchor.

  Returns:
    The conditions with their new controllers and `eta`, and metrics (means over conditions):
    `guided_kl`, `guided_eta`, `guided_predicted_cost`, `guided_model_error`.
  """
  M = conditions.keys.shape[0]
  group = lambda a: a.reshape((M, rollouts) + a.shape[1:])
  if config.trust_region == "actor":
    if actor is None:
      raise ValueError("trust_region 'actor' needs the actor's actions and Jacobians (actor=)")
    anchors = jax.vmap(linearize_actor)(group(x), group(actor[0]), group(actor[1]))
  else:
    anchors = conditions.controller
  step = jax.vmap(lambda xs, us, c, e, r, a: c_step(xs, us, c, e, r, config, a))(
      group(x), group(u), conditions.controller, conditions.eta, conditions.reference, anchors)
  conditions = conditions.replace(controller=step.controller, eta=step.eta)
  metrics = {"guided_kl": jnp.mean(step.kl), "guided_eta": jnp.exp(jnp.mean(jnp.log(step.eta))),
             "guided_predicted_cost": jnp.mean(step.predicted_cost),
             "guided_model_error": jnp.mean(step.model_error)}
  return conditions, metrics


class IterationEnd(NamedTuple):
  """What `end_iteration` returns."""

  conditions: Conditions  # one iteration older, improved, the aged ones replaced
  teacher: jax.Array  # the replay buffer's `teacher` rows, the iteration's relabelled
  reset_keys: jax.Array  # `[M * rollouts, 2]` the envs' reset keys for the next iteration
  metrics: dict[str, jax.Array]  # `METRICS`, means over the conditions


def end_iteration(env: env_lib.SeaEnv, conditions: Conditions, x: jax.Array, u: jax.Array,
                  teacher: jax.Array, start: jax.Array, rng: jax.Array, action_repeat: int,
                  config: GuidedConfig, actor: Optional[tuple[jax.Array, jax.Array]] = None
                  ) -> IterationEnd:
  """A learner's steps after an iteration's rollouts: the C-step (`improve`), the relabelling of
  the iteration's transitions in the replay buffer with the improved controllers' actions
  (`relabel`), and the conditions' turnover (`replace_aged`).

  Args:
    env: the `SeaEnv` the conditions reset.
    conditions: `[M]` the conditions that ran.
    x: `[E, T+1, 12]` the envs' arm states at the decisions and after the last (`E = M *
      rollouts`).
    u: `[E, T, 3]` the applied actions.
    teacher: `[capacity, 3]` the replay buffer's `teacher` rows; the iteration's transitions are
      the last `T` inserts of `E` rows each, from row `start` on (a ring).
    start: `[]` the buffer's insert position before the iteration.
    rng: key of the new conditions.
    action_repeat: control steps per decision.
    config: settings.
    actor: the actor's actions and Jacobians (`improve`'s, with `trust_region='actor'`).
  """
  rollouts = config.rollouts
  conditions, metrics = improve(conditions, x, u, rollouts, config, actor)
  labels = relabel(conditions, x[:, :-1], rollouts)  # [E, T, 3]
  E, T = labels.shape[:2]
  rows = (start + jnp.arange(T * E)) % teacher.shape[0]
  teacher = teacher.at[rows].set(labels.swapaxes(0, 1).reshape(-1, labels.shape[-1]))
  conditions = replace_aged(env, conditions, rng, T, action_repeat, config)
  return IterationEnd(conditions=conditions, teacher=teacher,
                      reset_keys=env_keys(conditions, rollouts), metrics=metrics)
