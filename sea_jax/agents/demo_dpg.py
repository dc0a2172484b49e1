"""Learning from one demonstration: a DMP nominal controller and a DPG feedback law around it.

The method of Bagge Carlson et al. (Lund, "Fast learning of assembly tasks using dynamic movement
primitives and deterministic policy gradients"). A DMP fitted to ONE demonstration
(`sea_jax.envs.demonstration`, the shipped one or `DemoDPGConfig.demo`) drives the arm through
the env's internal position controller, retargeted to each episode's start and goal and run
inside the env state (`DMPWrapper`, so auto-reset and evaluation see it). An actor-critic learns
the feedback law around it, off-policy:

    mu(s) = DMP(s) + theta^T phi(s)                      # variant 'linear' (the source's shallow)
    mu(s) = DMP(s) + c tanh(MLP(s))                      # variant 'deep', c = residual_scale

Linear variant: the critic compatible with the deterministic policy (Silver et al. 2014,
COPDAC-Q), with `w(s) = W^T phi(s)` (`W` the shape of `theta`) and `V_v(s) = v^T phi_V(s)`,
`phi_V = [phi, phi^2]`:

    Q(s, u)  = (u - mu(s))^T w(s) + V_v(s),              so  grad_u Q(s, u) = w(s)
    delta    = r + gamma d Q(s', mu(s')) - Q(s, u)  =  r + gamma d V_v(s') - Q(s, u)
    W, v    += a_w, a_v * mean_b delta grad_{W, v} Q(s, u)         # TD(0) on the batch
    theta   += a_theta * mean_b grad_theta mu(s) w(s)              # the DPG, grad_u Q at u = mu

on the batch of all parallel envs' latest transitions (or, with `use_replay`, a minibatch of
the replay buffer). The steps are taken by `optimizer` (`sgd`: exactly the updates above; `adam`,
the default: the same directions with Adam's per-parameter step sizes, because the features'
scales differ by orders of magnitude). Deep variant: DDPG/TD3's losses (`sea_jax.agents.ddpg`:
`td_targets`, `critic_loss`, `actor_loss`, target networks, smoothing) with the DMP as the actor's
offset, from the replay buffer.

Demonstration phase: for the first `demo_phase_steps` env steps only the critic learns, from
DMP-only rollouts (the behaviour is the DMP plus exploration noise, the actor being the DMP
alone at its initial value); the actor moves afterwards. A demonstration file holds link angles
only, not the env's full observation (motor angles, spring torques), so its own samples cannot
be replayed as transitions; the DMP-only rollouts from the demonstration's start to its goal on
the nominal arm are the demonstration.

`learn_dmp`: the DMP's weights and a goal offset become actor parameters (initial values: the
one-demonstration fit and 0). The gradient reaches them through the DMP's step from the state
in the observation (one control step; the DMP's state itself is part of the env state and
follows the learned weights, which the learner writes into the envs' `info` before each step).

`exploration='guided'` (deep variant): Guided Policy Search's local linear controllers drive the
envs instead of noise around the actor, and the actor `DMP + residual` regresses onto their
actions (`sea_jax.agents.guided`; the same iteration as DDPG's `exploration='guided'`).

Data parallel like the other agents: one `TrainState` pytree on a 1-D mesh, envs and replay
sharded, everything else replicated with `pmean`-averaged gradients. The run settings, the mesh,
the `shard_map`, the evaluation and the gradient steps' scan are the shared skeleton's
(`sea_jax.agents.base`); this module holds the config, the losses, the state and the update.

The learner also runs on any Brax env with actions in [-1, 1] (then without a DMP: the nominal
is 0 and `features` must be 'obs'), which the tests use for a linear system with a quadratic
cost, where the optimal `theta` is the LQR gain.

Public API:
  `DemoDPGConfig`: settings (a `base.OffPolicyConfig`).
  `make_trainer(config, env, eval_env) -> loop.Trainer`.
  `policy_env(config, env, params)`: the env a trained policy acts in (the DMPWrapper with the
    learned DMP), for evaluation and rendering.
  `features`, `compatible_q`, `linear_critic_loss`, `dpg_objective`: the linear variant's pieces.
  `train(config, env, rng, progress_fn, eval_env)`: Brax's shape (`base.train`).
"""

from __future__ import annotations

import dataclasses
import functools
import types
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env
from brax.envs.base import State as EnvState
from flax import struct
from jax.sharding import PartitionSpec as P

from sea_jax.sim import validate
from sea_jax.agents import base
from sea_jax.agents import ddpg
from sea_jax.agents import guided as guided_lib
from sea_jax.agents import loop
from sea_jax.agents import networks
from sea_jax.agents import parallel
from sea_jax.agents import profiling
from sea_jax.agents import replay
from sea_jax.control import dmp
from sea_jax.envs import demonstration
from sea_jax.envs import env as env_lib

Params = Any
AXIS = parallel.AXIS
VARIANTS = ("linear", "deep")
FEATURES = ("tracking", "obs")
OPTIMIZERS = ("adam", "sgd")
LEARN_KEYS = ("critic_loss", "actor_loss", "td_error")
"""The metrics of one update (`train/<key>`: their means over a chunk)."""


@dataclasses.dataclass(frozen=True)
class DemoDPGConfig(base.OffPolicyConfig):
  """Settings of a learning-from-demonstration run, validated on construction (the run and
  replay settings: `base.OffPolicyConfig`, with this learner's defaults).

  Env steps count single-env control steps; `num_envs`, `batch_size` and `replay_size` are
  totals over all devices (`batch_size` and `replay_size` matter only where the updates sample
  the replay buffer, `replays`).
  """

  num_timesteps: int = 20_000_000
  num_envs: int = 256
  steps_per_chunk: int = 100
  """Vectorized env steps (each followed by the updates) per compiled chunk."""
  batch_size: int = 512
  """Replay minibatch size (over all devices)."""
  replay_size: int = 500_000
  """Replay capacity in transitions (over all devices)."""
  variant: str = "deep"
  """'deep' (mu = DMP + MLP, TD3's critics; the default: it solved reach-payload, see README) or
  'linear' (mu = DMP + theta^T phi, the compatible critic of the source's shallow variant)."""
  features: str = "tracking"
  """Features phi(s) of the linear variant: 'tracking' (DMP tracking error, link velocity,
  spring torque, sin q, cos q, phase, 1; `[17]`) or 'obs' (the observation and 1). Any env that
  is not a SeaEnv needs 'obs'."""
  demo: Optional[str] = None
  """Demonstration file (.npz or .csv, `dmp.load_demo`'s format); None: the one shipped for the
  env's task (`sea_jax.envs.demonstration.default_path`: `insert`'s scripted descent on `insert`,
  the classical controller's `reach` episode on the other tasks)."""
  k_c: float = 0.0
  """Phase-stopping coupling of the DMP, `tau_eff = tau (1 + k_c |q - q_ref|^2)`, 1/rad^2."""
  learn_dmp: bool = False
  """The DMP's weights and goal offset are actor parameters too (the fit is the initial value)."""
  demo_phase_steps: int = 128_000
  """Env steps at the start in which only the critic learns (from DMP-only rollouts); the actor
  learns afterwards. The default is one episode of each of the 256 envs."""
  discounting: float = 0.98
  """Discount factor gamma per transition (per `action_repeat` control steps), in [0, 1)."""
  reward_scaling: float = 1.0
  """Factor on rewards in the critic target, > 0."""
  noise_std: float = 0.02
  """Std of the Gaussian exploration noise on the actions (action units; 0.02 is 0.06-0.08 rad
  of link reference on the SEA arm)."""
  optimizer: str = "adam"
  """Step rule of every update: 'adam' or 'sgd' (the plain updates of Silver et al.)."""
  actor_learning_rate: float = 3e-4
  """Step size a_theta of the feedback law (theta, or the MLP)."""
  critic_learning_rate: float = 3e-3
  """Step size a_w of the compatible critic's W (linear), or of the critics (deep)."""
  value_learning_rate: float = 3e-3
  """Step size a_v of the baseline V_v (linear variant)."""
  dmp_learning_rate: float = 1e-5
  """Step size of the DMP's weights and goal offset (with `learn_dmp`). Small: with Adam every
  step moves the goal offset by up to this many rad (1e-3 drifted it by radians on
  reach-payload within 1 M env steps)."""
  use_replay: bool = False
  """Linear variant: learn from replay minibatches instead of the latest batch of transitions
  (the deep variant always does)."""
  hidden_sizes: tuple[int, ...] = (64, 64)
  """Deep variant: hidden widths of the actor's MLP and of each critic."""
  residual_scale: float = 0.1
  """Deep variant: bound c of the MLP's correction, `c tanh(.)`, in action units."""
  tau: float = 0.005
  """Deep variant: target-network soft-update rate, in (0, 1] (not a DMP time constant)."""
  td3: bool = True
  """Deep variant: TD3's twin critics, target smoothing and delayed actor updates."""
  policy_noise: float = 0.02
  """Deep variant with td3: std of the target smoothing noise, action units."""
  noise_clip: float = 0.05
  """Deep variant with td3: the smoothing noise is clipped to +-noise_clip."""
  policy_delay: int = 2
  """Deep variant with td3: critic steps per actor and target update."""
  exploration: str = "noise"
  """Deep variant: 'noise' (Gaussian `noise_std` around `DMP + residual`) or 'guided' (Guided
  Policy Search's local linear controllers, as `ddpg.DDPGConfig.exploration`: they drive the
  envs, and the actor `DMP + residual` regresses onto their actions; `sea_jax.agents.guided`)."""
  guided: guided_lib.GuidedConfig = dataclasses.field(default_factory=guided_lib.GuidedConfig)
  """Settings of guided exploration (`exploration='guided'` only; `trust_region` 'controller')."""
  guided_alpha: float = 0.1
  """Guided only: the actor's loss is TD3+BC's toward the controllers' actions, as DDPG's
  (`ddpg.guided_actor_loss`)."""

  def __post_init__(self):
    super().__post_init__()
    validate.choice("exploration", self.exploration, ddpg.EXPLORATIONS)
    if not isinstance(self.guided, guided_lib.GuidedConfig):
      raise ValueError(f"guided: got {type(self.guided).__name__}, expected guided.GuidedConfig")
    validate.real("guided_alpha", self.guided_alpha, low=0)
    if self.exploration == "guided" and self.variant != "deep":
      raise ValueError(f"variant: got {self.variant!r}; guided exploration trains the deep "
                       f"variant's actor by regression: use variant='deep'")
    if self.exploration == "guided" and self.guided.trust_region != "controller":
      raise ValueError(f"guided.trust_region: got {self.guided.trust_region!r}; demo-dpg's "
                       f"guided exploration keeps it around the controller: use 'controller'")
    validate.integer("policy_delay", self.policy_delay, low=1)
    validate.integer("demo_phase_steps", self.demo_phase_steps, low=0)
    validate.choice("variant", self.variant, VARIANTS)
    validate.choice("features", self.features, FEATURES)
    validate.choice("optimizer", self.optimizer, OPTIMIZERS)
    validate.real("discounting", self.discounting, low=0, high=1, high_open=True)
    validate.real("tau", self.tau, low=0, high=1, low_open=True)
    for name in ("actor_learning_rate", "critic_learning_rate", "value_learning_rate",
                 "dmp_learning_rate", "residual_scale", "reward_scaling"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    for name in ("noise_std", "policy_noise", "noise_clip", "k_c"):
      validate.real(name, getattr(self, name), low=0)
    validate.sizes("hidden_sizes", self.hidden_sizes)
    if self.demo is not None and not isinstance(self.demo, str):
      raise ValueError(f"demo: got {self.demo!r}, must be a file path or None")

  @property
  def replays(self) -> bool:
    """Whether the updates sample the replay buffer (always for the deep variant)."""
    return self.variant == "deep" or self.use_replay


GUIDED_SETTINGS = types.MappingProxyType(dict(
    exploration="guided", action_repeat=5, steps_per_chunk=100, grad_updates_per_step=8,
    batch_size=256, replay_size=102_400, demo_phase_steps=0))
"""Overrides for guided exploration (`DemoDPGConfig(**GUIDED_SETTINGS)`), as DDPG's
`ddpg.GUIDED_SETTINGS`: 32 conditions of 8 rollouts (4 driven by the actor) on 256 envs, one
iteration per chunk at `action_repeat=5` (the C-step's horizon: 100 decisions), 8 gradient steps
per decision, a replay buffer of 4 iterations; no demonstration phase (the actor regresses onto
the controllers from the first iteration). See README, "Guided exploration"."""


# --------------------------------------------------------------------------------------------
# The linear variant's pieces (pure).
# --------------------------------------------------------------------------------------------


def features(kind: str, obs: jax.Array) -> jax.Array:
  """Features phi(s) of the linear feedback law and its compatible critic.

  Args:
    kind: 'tracking' (a `DMPWrapper` observation: tracking error `[25:28]`, link velocity / 10
      `[9:12]`, spring torque / limit `[12:15]`, sin q and cos q `[3:9]`, phase `[28]`, 1) or
      'obs' (the observation and 1).
    obs: `[..., obs_size]`.

  Returns:
    `[..., 17]` ('tracking') or `[..., obs_size + 1]` ('obs').
  """
  one = jnp.ones(obs.shape[:-1] + (1,), obs.dtype)
  if kind == "obs":
    return jnp.concatenate([obs, one], axis=-1)
  return jnp.concatenate([obs[..., 25:28], obs[..., 9:12], obs[..., 12:15], obs[..., 3:9],
                          obs[..., 28:29], one], axis=-1)


def value_features(phi: jax.Array) -> jax.Array:
  """Features of the baseline `V_v(s) = v^T phi_V(s)`: `phi_V = [phi, phi^2]`, `[..., 2 n]`."""
  return jnp.concatenate([phi, phi**2], axis=-1)


def compatible_q(critic: Params, phi: jax.Array, u: jax.Array, mu: jax.Array) -> jax.Array:
  """The compatible critic `Q(s, u) = (u - mu(s))^T W^T phi(s) + v^T phi_V(s)`.

  Args:
    critic: `{'w': [n, action_size], 'v': [2 n]}`.
    phi: `[B, n]` features of s.
    u: `[B, action_size]` actions.
    mu: `[B, action_size]` the policy's actions at s.

  Returns:
    `[B]`; its gradient in `u` is `w(s) = W^T phi(s)`.
  """
  return jnp.sum((u - mu) * (phi @ critic["w"]), axis=-1) + value_features(phi) @ critic["v"]


def linear_critic_loss(critic: Params, phi: jax.Array, u: jax.Array, mu: jax.Array,
                       target: jax.Array) -> tuple[jax.Array, jax.Array]:
  """`mean_b (y_b - Q(s_b, u_b))^2 / 2`; its negative gradient is `mean_b delta_b grad Q`.

  Args:
    critic: the compatible critic.
    phi, u, mu: as `compatible_q`.
    target: `[B]` TD targets `y = r + gamma d V_v(s')` (no gradient).

  Returns:
    The loss and `[B]` TD errors delta.
  """
  delta = target - compatible_q(critic, phi, u, mu)
  return 0.5 * jnp.mean(delta**2), delta


def dpg_objective(actor: Params, mu_fn: Callable[[Params, jax.Array], jax.Array], critic: Params,
                  obs: jax.Array, phi: jax.Array) -> jax.Array:
  """`-mean_b w(s_b)^T mu(s_b)` with `w(s) = W^T phi(s)` held fixed: its negative gradient is the
  deterministic policy gradient `mean_b grad mu(s_b) grad_u Q(s_b, u)|_{u = mu(s_b)}`.

  Args:
    actor: the actor's parameters.
    mu_fn: `mu_fn(actor, obs [B, obs_size]) -> [B, action_size]`.
    critic: the compatible critic.
    obs: `[B, obs_size]`.
    phi: `[B, n]` features of obs.
  """
  w = jax.lax.stop_gradient(phi @ critic["w"])
  return -jnp.mean(jnp.sum(w * mu_fn(actor, obs), axis=-1))


# --------------------------------------------------------------------------------------------
# State.
# --------------------------------------------------------------------------------------------


class PolicyParams(NamedTuple):
  """What the policy needs: the actor's parameters (theta or the MLP, and with `learn_dmp`
  `dmp_weights` `[3, n_basis]` and `goal_offset` `[3]`)."""

  actor: Params


@struct.dataclass
class TrainState:
  """Everything a run carries; a global pytree over the device mesh.

  Sharded along the mesh: `env_state`, `episode_steps`, `episode_metrics`, `replay.data`.
  Replicated: the rest. The linear variant keeps its target copies equal to the online
  parameters (unused) so that both variants have one state layout.

  Attributes:
    actor: the actor's parameters (see `PolicyParams`).
    critic: `{'w', 'v'}` (linear) or the critic ensemble's parameters (deep).
    target_actor, target_critic: target networks (deep).
    actor_opt_state, critic_opt_state: optimizer states.
    replay: the replay buffers (one per device; capacity 1 where unused).
    env_state: `[num_envs]` batched env state (with the DMP in `info`).
    episode_steps: `[num_envs]` int32 env steps into the current episode.
    episode_metrics: `[num_envs]` per key: sums over the current episode.
    rng: `[2]` key of the run.
    env_steps: `[]` int32 env steps taken (all envs).
    grad_steps: `[]` int32 critic updates taken.
    conditions: guided exploration only (`[M]` per device, sharded): the local controllers and
      their conditions (`guided.Conditions`); None otherwise.
  """

  actor: Params
  critic: Params
  target_actor: Params
  target_critic: Params
  actor_opt_state: optax.OptState
  critic_opt_state: optax.OptState
  replay: replay.ReplayState
  env_state: EnvState
  episode_steps: jax.Array
  episode_metrics: dict[str, jax.Array]
  rng: jax.Array
  env_steps: jax.Array
  grad_steps: jax.Array
  conditions: Optional[guided_lib.Conditions] = None


def _state_specs(guided: bool = False) -> TrainState:
  rep, shard = P(), P(AXIS)
  return TrainState(
      actor=rep, critic=rep, target_actor=rep, target_critic=rep, actor_opt_state=rep,
      critic_opt_state=rep, replay=replay.ReplayState(data=shard, position=rep, size=rep),
      env_state=shard, episode_steps=shard, episode_metrics=shard, rng=rep, env_steps=rep,
      grad_steps=rep, conditions=shard if guided else None)


def load_dmp(config: DemoDPGConfig, task: Optional[str] = None) -> dmp.DMPParams:
  """The DMP of `config.demo` (or the demonstration shipped for `task`:
  `demonstration.default_path`), fitted on the host.

  Raises:
    ValueError: one line, naming the file, for a missing or bad demonstration.
  """
  return demonstration.fit(demonstration.load(config.demo, task))


def policy_env(config: DemoDPGConfig, env: Env, params: Optional[PolicyParams] = None,
               base_dmp: Optional[dmp.DMPParams] = None) -> Env:
  """The env a trained policy acts in: a `SeaEnv` wrapped in the `DMPWrapper` of the run's DMP
  (with the learned weights and goal offset in `params`, under `learn_dmp`); any other env as
  it is. Evaluation and rendering of a run use this env with `make_policy(params)`.

  Args:
    config: the run's settings.
    env: the unwrapped env (e.g. the task's full-length `SeaEnv`).
    params: the policy's parameters (may be traced); None: the fitted DMP.
    base_dmp: the fitted DMP; None: fitted from `config.demo`.
  """
  if not isinstance(env, env_lib.SeaEnv):
    return env
  fitted = load_dmp(config, env.config.task) if base_dmp is None else base_dmp
  offset = None
  if params is not None and config.learn_dmp:
    fitted = fitted.replace(weights=jnp.asarray(params.actor["dmp_weights"]))
    offset = jnp.asarray(params.actor["goal_offset"])
  return demonstration.DMPWrapper(env, fitted, config.k_c, goal_offset=offset)


# --------------------------------------------------------------------------------------------
# The trainer.
# --------------------------------------------------------------------------------------------


def _optimizer(config: DemoDPGConfig, rates: dict[str, float]) -> optax.GradientTransformation:
  """One optimizer per top-level parameter group, each with its own step size."""
  make = optax.adam if config.optimizer == "adam" else optax.sgd
  return optax.multi_transform({k: make(lr) for k, lr in rates.items()},
                               lambda params: {k: k for k in params})


def make_trainer(config: DemoDPGConfig, env: Env, eval_env: Optional[Env] = None) -> loop.Trainer:
  """Builds the pure functions of a run on `env` (see `sea_jax.agents.loop.Trainer`).

  A `SeaEnv` (position mode) is wrapped in the `DMPWrapper` of the demonstration's DMP
  (`policy_env`, also the trainer's `policy_env`). The mesh, the evaluation and the host views
  are `base.build_trainer`'s: on a `SeaEnv`, TASK_SPEC's evaluation (`eval_episodes` episodes
  from `eval_seed` on the task's full-length env, in its `DMPWrapper` with the policy's DMP;
  `evaluate(state, rng)` ignores `rng`); other envs run without a DMP (nominal 0) and are
  evaluated by `base.generic_evaluation` (`eval/episode_<metric>`: the metrics summed over an
  episode).

  Args:
    config: the run's settings.
    env: an unbatched Brax env with actions in [-1, 1] (a `SeaEnv` in position mode for the
      DMP); batching, time limit and auto-reset happen here.
    eval_env: the env to evaluate on (unwrapped: the trainer wraps it in the policy's
      `DMPWrapper`); default `loop.full_length_env(env)`.

  Raises:
    ValueError: a bad demonstration file (naming it), 'tracking' features or `learn_dmp` on an
      env that is not a SeaEnv, sizes that do not divide by the devices, a replay buffer that
      cannot hold one step of all envs, an episode length that is unknown or not a multiple of
      `action_repeat`.
  """
  sea = isinstance(env, env_lib.SeaEnv)
  if not sea and (config.features != "obs" or config.learn_dmp):
    raise ValueError(f"features: got {config.features!r}{' with learn_dmp' * config.learn_dmp}; "
                     "an env that is not a SeaEnv has no DMP: use features='obs', learn_dmp=False")
  layout = base.make_layout(config, env, eval_env,
                            per_device=base.OFF_POLICY_PER_DEVICE if config.replays else ())
  local_envs = layout.local(config.num_envs)
  local_batch = layout.local(config.batch_size)
  capacity = layout.local(config.replay_size) if config.replays else local_envs
  base.check_stepping(config, layout, capacity)
  episode_length = layout.episode_length

  guided = config.exploration == "guided"
  if guided:
    num_decisions, num_conditions = ddpg.check_guided(config, env, layout, local_envs)
  base_dmp = load_dmp(config, env.config.task) if sea else None
  train_env = policy_env(config, env, base_dmp=base_dmp)
  obs_size, action_size = train_env.observation_size, env.action_size
  dt = float(env.dt) if sea else 0.0
  buffer = replay.make_ring_buffer(capacity)

  # ---------------------------------------------------------------- the actor
  def nominal(actor: Params, obs: jax.Array) -> jax.Array:
    if not sea:
      return jnp.zeros(obs.shape[:-1] + (action_size,), obs.dtype)
    if not config.learn_dmp:
      return obs[..., demonstration.NOMINAL]
    return demonstration.nominal_action(base_dmp, obs, dt, config.k_c, actor["dmp_weights"],
                                        actor["goal_offset"])

  mlp = networks.make_deterministic_actor(obs_size, action_size, config.hidden_sizes)
  n_features = features(config.features, jnp.zeros((1, obs_size))).shape[-1]

  def mu(actor: Params, obs: jax.Array) -> jax.Array:
    """The deterministic policy, `[B, obs_size] -> [B, action_size]`."""
    if config.variant == "linear":
      return nominal(actor, obs) + features(config.features, obs) @ actor["theta"]
    return jnp.clip(nominal(actor, obs) + config.residual_scale * mlp.apply(actor["mlp"], obs),
                    -1.0, 1.0)

  def init_actor(rng) -> Params:
    if config.variant == "linear":
      actor = {"theta": jnp.zeros((n_features, action_size))}
    else:
      actor = {"mlp": mlp.init(rng)}
    if config.learn_dmp:
      actor.update(dmp_weights=base_dmp.weights, goal_offset=jnp.zeros(3))
    return actor

  actor_rates = {"theta": config.actor_learning_rate, "mlp": config.actor_learning_rate,
                 "dmp_weights": config.dmp_learning_rate, "goal_offset": config.dmp_learning_rate}
  actor_opt = _optimizer(config, actor_rates)

  # ---------------------------------------------------------------- the critic
  if config.variant == "deep":
    critic_net = networks.make_critic(obs_size, action_size, config.hidden_sizes,
                                      num_critics=2 if config.td3 else 1)
    nets = ddpg.DDPGNetworks(actor=networks.Network(init=init_actor, apply=mu), critic=critic_net)
    critic_opt = _optimizer(config, {"params": config.critic_learning_rate})
  else:
    critic_opt = _optimizer(config, {"w": config.critic_learning_rate,
                                     "v": config.value_learning_rate})

  def init_critic(rng) -> Params:
    if config.variant == "deep":
      return critic_net.init(rng)
    return {"w": jnp.zeros((n_features, action_size)), "v": jnp.zeros((2 * n_features,))}

  smoothing = config.policy_noise if (config.variant == "deep" and config.td3) else 0.0
  actor_delay = config.policy_delay if (config.variant == "deep" and config.td3) else 1

  def with_dmp(env_state: EnvState, actor: Params) -> EnvState:
    """The envs' DMP follows the learned one (learn_dmp)."""
    if not config.learn_dmp:
      return env_state
    n = env_state.reward.shape[0]
    info = {**env_state.info,
            "dmp_weights": jnp.broadcast_to(actor["dmp_weights"], (n,) + base_dmp.weights.shape),
            "dmp_goal_offset": jnp.broadcast_to(actor["goal_offset"], (n, 3))}
    return env_state.replace(info=info)

  # ---------------------------------------------------------------- init (per device)
  def local_init(rng):
    k_actor, k_critic, k_env, k_run = jax.random.split(rng, 4)
    actor, critic = init_actor(k_actor), init_critic(k_critic)
    conditions = None
    if guided:  # every env starts its condition's episode
      conditions = guided_lib.initial_conditions(env, base.device_rng(k_env), num_conditions,
                                                 num_decisions, config.action_repeat,
                                                 config.guided)
      keys = guided_lib.env_keys(conditions, config.guided.rollouts)
    else:
      keys = jax.random.split(base.device_rng(k_env), local_envs)
    env_state = with_dmp(jax.vmap(train_env.reset)(keys), actor)
    zeros_obs = jnp.zeros((obs_size,), jnp.float32)
    zeros_action = jnp.zeros((action_size,), jnp.float32)
    example = ddpg.Transition(obs=zeros_obs, action=zeros_action, reward=jnp.zeros(()),
                              discount=jnp.zeros(()), next_obs=zeros_obs,
                              teacher=zeros_action if guided else None)
    zeros = jnp.zeros((local_envs,))
    return TrainState(
        actor=actor, critic=critic, target_actor=actor, target_critic=critic,
        actor_opt_state=actor_opt.init(actor), critic_opt_state=critic_opt.init(critic),
        replay=buffer.init(example), env_state=env_state,
        episode_steps=jnp.zeros((local_envs,), jnp.int32),
        episode_metrics={k: zeros for k in (*env_state.metrics, "reward")},
        rng=k_run, env_steps=jnp.zeros((), jnp.int32), grad_steps=jnp.zeros((), jnp.int32),
        conditions=conditions)

  # ---------------------------------------------------------------- one update
  def apply(opt, grads, opt_state, params):
    grads = jax.lax.pmean(grads, AXIS)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state

  def linear_update(ts: TrainState, batch: ddpg.Transition, actor_moves: jax.Array):
    phi = features(config.features, batch.obs)
    m = jax.lax.stop_gradient(mu(ts.actor, batch.obs))
    next_v = value_features(features(config.features, batch.next_obs)) @ ts.critic["v"]
    # Q(s', mu(s')) = V_v(s'): the advantage term vanishes at u = mu.
    target = jax.lax.stop_gradient(config.reward_scaling * batch.reward
                                   + config.discounting * batch.discount * next_v)
    (c_loss, delta), c_grads = jax.value_and_grad(linear_critic_loss, has_aux=True)(
        ts.critic, phi, batch.action, m, target)
    # The actor steps along the critic of before this update (simultaneous, as COPDAC-Q).
    a_obj, a_grads = jax.value_and_grad(dpg_objective)(ts.actor, mu, ts.critic, batch.obs, phi)
    critic, critic_opt_state = apply(critic_opt, c_grads, ts.critic_opt_state, ts.critic)
    actor, actor_opt_state = jax.lax.cond(
        actor_moves, lambda: apply(actor_opt, a_grads, ts.actor_opt_state, ts.actor),
        lambda: (ts.actor, ts.actor_opt_state))
    ts = ts.replace(critic=critic, critic_opt_state=critic_opt_state, actor=actor,
                    actor_opt_state=actor_opt_state, target_actor=actor, target_critic=critic,
                    grad_steps=ts.grad_steps + 1)
    return ts, {"critic_loss": jax.lax.pmean(c_loss, AXIS),
                "actor_loss": jax.lax.pmean(a_obj, AXIS),
                "td_error": jax.lax.pmean(jnp.mean(jnp.abs(delta)), AXIS)}

  def deep_update(ts: TrainState, batch: ddpg.Transition, actor_moves: jax.Array, rng):
    next_action = ddpg.target_actions(mu(ts.target_actor, batch.next_obs), rng, smoothing,
                                      config.noise_clip)
    next_q = critic_net.apply(ts.target_critic, batch.next_obs, next_action)
    target = ddpg.td_targets(batch.reward, batch.discount, next_q, config.discounting,
                             config.reward_scaling)
    (c_loss, q), c_grads = jax.value_and_grad(ddpg.critic_loss, has_aux=True)(
        ts.critic, nets, batch.obs, batch.action, target)
    critic, critic_opt_state = apply(critic_opt, c_grads, ts.critic_opt_state, ts.critic)
    grad_steps = ts.grad_steps + 1
    ts = ts.replace(critic=critic, critic_opt_state=critic_opt_state, grad_steps=grad_steps)

    def actor_and_targets(ts):
      if guided:
        a_loss, a_grads = jax.value_and_grad(ddpg.guided_actor_loss)(
            ts.actor, nets, ts.critic, batch.obs, batch.teacher, config.guided_alpha)
      else:
        a_loss, a_grads = jax.value_and_grad(ddpg.actor_loss)(ts.actor, nets, ts.critic,
                                                              batch.obs)
      actor, actor_opt_state = apply(actor_opt, a_grads, ts.actor_opt_state, ts.actor)
      return ts.replace(
          actor=actor, actor_opt_state=actor_opt_state,
          target_actor=ddpg.soft_update(ts.target_actor, actor, config.tau),
          target_critic=ddpg.soft_update(ts.target_critic, ts.critic, config.tau)
      ), jax.lax.pmean(a_loss, AXIS)

    def critic_targets_only(ts):
      return ts.replace(target_critic=ddpg.soft_update(ts.target_critic, ts.critic, config.tau)
                        ), jnp.zeros(())

    due = actor_moves & (grad_steps % actor_delay == 0)
    ts, a_loss = jax.lax.cond(due, actor_and_targets, critic_targets_only, ts)
    return ts, {"critic_loss": jax.lax.pmean(c_loss, AXIS), "actor_loss": a_loss,
                "td_error": jax.lax.pmean(jnp.mean(jnp.abs(q - target[:, None])), AXIS)}

  def update(ts: TrainState, rng, latest: ddpg.Transition):
    """One update, on a replay minibatch or on `latest` (this step's transitions)."""
    k_sample, k_smooth = jax.random.split(base.device_rng(rng))
    batch = buffer.sample(ts.replay, k_sample, local_batch) if config.replays else latest
    if config.variant == "linear":
      return linear_update(ts, batch, actor_moves(ts))
    return deep_update(ts, batch, actor_moves(ts), k_smooth)

  def actor_moves(ts: TrainState) -> jax.Array:
    # After the demonstration phase: the batch's newest data (this step, already counted in
    # env_steps) lies past its first demo_phase_steps env steps.
    return ts.env_steps > config.demo_phase_steps

  # ---------------------------------------------------------------- one env step
  def train_step(ts: TrainState, _):
    rng, k_noise, k_reset, k_learn = jax.random.split(ts.rng, 4)
    obs = ts.env_state.obs
    noise = config.noise_std * jax.random.normal(base.device_rng(k_noise),
                                                 (local_envs, action_size))
    with jax.named_scope(profiling.POLICY):
      action = jnp.clip(mu(ts.actor, obs) + noise, -1.0, 1.0)
    out = ddpg.step_envs(train_env, episode_length, config.action_repeat, ts.env_state,
                         ts.episode_steps, action, base.device_rng(k_reset))
    return record_and_learn(ts.replace(rng=rng), out, k_learn)

  def record_and_learn(ts: TrainState, out: ddpg.EnvStep, k_learn):
    """Episode statistics, replay insert, counters, then the updates."""
    sums = {k: ts.episode_metrics[k] + (out.transition.reward if k == "reward" else out.metrics[k])
            for k in ts.episode_metrics}
    finished = out.done.astype(jnp.float32)
    step_metrics = {"episodes": jnp.sum(finished),
                    **{f"sum_{k}": jnp.sum(v * finished) for k, v in sums.items()}}
    ts = ts.replace(
        replay=buffer.insert(ts.replay, out.transition) if config.replays else ts.replay,
        env_state=out.env_state,
        episode_steps=jnp.where(out.done, 0, ts.episode_steps + config.action_repeat),
        episode_metrics=jax.tree.map(lambda v: jnp.where(out.done, 0.0, v), sums),
        env_steps=ts.env_steps + config.num_envs * config.action_repeat)
    # The critic learns from the first step on; the actor after the demonstration phase.
    learn = base.make_learn(functools.partial(update, latest=out.transition),
                            config.grad_updates_per_step, LEARN_KEYS)
    ts, learn_metrics = learn(ts, k_learn, True)
    step_metrics.update(learn_metrics, actor_moves=actor_moves(ts).astype(jnp.float32))
    # The envs (reset ones included) step on with the DMP as just learned.
    ts = ts.replace(env_state=with_dmp(ts.env_state, ts.actor))
    return ts, step_metrics

  # ---------------------------------------------------------------- guided exploration
  def guided_act(ts: TrainState, x: jax.Array) -> tuple[Optional[jax.Array], tuple]:
    """The actor's actions for the actor-driven rollouts (`DMP + residual`)."""
    del x  # the actor acts on the wrapper's observation
    if not config.guided.actor_rollouts:
      return None, ()
    with jax.named_scope(profiling.POLICY):
      return mu(ts.actor, ts.env_state.obs), ()

  if guided:
    run_steps = ddpg.make_guided_steps(
        env, train_env, config, num_decisions, guided_act, record_and_learn,
        lambda ts, keys: with_dmp(jax.vmap(train_env.reset)(keys), ts.actor))
  else:
    run_steps = lambda ts: jax.lax.scan(train_step, ts, None, length=config.steps_per_chunk)

  def local_chunk(ts: TrainState):
    ts, m = run_steps(ts)
    metrics = loop.episode_metrics(m.pop("episodes"), {k[4:]: m.pop(k) for k in list(m)
                                                       if k.startswith("sum_")})
    metrics.update({f"train/{k}": jnp.mean(v) for k, v in m.items()})
    if guided:  # the C-step's metrics are the device's conditions'
      metrics.update({f"train/{k}": jax.lax.pmean(jnp.mean(m[k]), AXIS)
                      for k in guided_lib.METRICS})
    metrics["train/env_steps"] = ts.env_steps
    metrics["train/grad_steps"] = ts.grad_steps
    return ts, metrics

  # ---------------------------------------------------------------- policy
  def make_policy(params: PolicyParams, deterministic: bool = True) -> loop.Policy:
    def policy(obs, rng=None):
      batched = obs.ndim > 1
      o = obs if batched else obs[None]
      action = mu(params.actor, o)
      if not deterministic:
        action = jnp.clip(action + config.noise_std * jax.random.normal(rng, action.shape),
                          -1.0, 1.0)
      return (action if batched else action[0]), {}
    return policy

  def replay_dmp(obs, rng=None):
    """The DMP's command alone (the `DMPWrapper`'s `NOMINAL` slice of the observation)."""
    del rng
    return obs[..., demonstration.NOMINAL], {}

  nominal_controller = loop.Nominal(
      label="DMP alone (no learning)", env=lambda env_: policy_env(config, env_, None, base_dmp),
      policy=replay_dmp) if sea else None

  return base.build_trainer(config, layout, base.Agent(
      init=local_init, chunk=local_chunk, state_specs=_state_specs(guided),
      make_policy=make_policy,
      policy_params=lambda ts: PolicyParams(actor=ts.actor), steps=lambda ts: ts.env_steps,
      env_steps_per_step=1,
      policy_env=lambda env_, params: policy_env(config, env_, params, base_dmp),
      nominal=nominal_controller))


def train(config: DemoDPGConfig, env: Env, rng: Optional[jax.Array] = None,
          progress_fn: Optional[loop.ProgressFn] = None, eval_env: Optional[Env] = None
          ) -> tuple[Callable[..., loop.Policy], PolicyParams, dict[str, float]]:
  """Trains on `env` (`base.train` over `make_trainer`); the policy of `params` acts in
  `policy_env(config, env, params)`."""
  return base.train(make_trainer, config, env, rng, progress_fn, eval_env)
