"""DDPG (Lillicrap et al. 2016, Algorithm 1) and TD3 (Fujimoto et al. 2018) as one implementation.

TD3 is DDPG with three options switched on by `DDPGConfig(td3=True)`: twin critics with the
minimum in the target (clipped double Q), target policy smoothing, and delayed actor and target
updates. Everything else is shared.

One training step, fused with the others of a chunk into a single `lax.scan` (Algorithm 1):

    a_t = clip(mu(s_t) + N_t, -1, 1)                     # exploration: OU or Gaussian N_t
    s_t+1, r_t = env.step(s_t, a_t)                      # all envs at once, a_t held for
                                                         # action_repeat env steps, auto-reset
    store (s_t, a_t, r_t, d_t, s_t+1) in the ring buffer
    repeat grad_updates_per_step times:
      sample a minibatch (s, a, r, d, s')
      a' = clip(mu'(s') + clip(eps, -c, c), -1, 1)       # eps = 0 for DDPG (TD3: smoothing)
      y = scale r + gamma d min_i Q'_i(s', a')           # one critic for DDPG, two for TD3
                                                         # (n_step > 1: r the discounted sum of
                                                         # n rewards, s' n steps on, gamma^n)
      critic step on sum_i mean (Q_i(s, a) - y)^2 / 2
      every policy_delay steps (1 for DDPG):
        actor step on -mean Q_1(s, mu(s)); soft target update w' <- tau w + (1 - tau) w'

Episode ends under auto-reset: `d = 0` only where the env *terminated* (its own `done`, e.g. a
physics blow-up); at a time limit (`episode_length`, or the env's `info['truncation']`) `d = 1`
and the target bootstraps from the true last observation, which is stored before the env is
reset, so no transition ever spans a reset. (Brax's and sea_jax's auto-reset wrappers overwrite
that observation with the reset one, so this module steps and resets the envs itself.) A reset
draws a fresh `env.reset(key)`, not a cached first state (google/brax#167).

Action repeat: at the SEA env's 100 Hz a single action barely moves the elastic arm before the
next one replaces it, so the critic sees almost no effect of an action and DDPG does not learn
(observed on `reach`: no progress in 25k gradient steps). Holding each action for
`action_repeat = 5` env steps (20 Hz decisions, the env still simulated at 100 Hz) makes it learn;
this is the usual remedy (e.g. action repeat 2-8 for DDPG/TD3 on the DeepMind control suite).

Data parallel: the `TrainState` is a global pytree laid out on a 1-D mesh over
`jax.devices()` (all processes' devices under `jax.distributed`); `shard_map` runs the per-device
step. Envs, their noise and episode statistics, and each device's replay buffer are sharded along
the mesh; parameters, optimizer states, the observation normalizer and the counters are
replicated and stay identical because every gradient is averaged with `lax.pmean` and every
normalizer update summed with `lax.psum`. One device is the same code on a 1-device mesh.

Public API:
  `DDPGConfig`, `td3_config`: settings.
  `make_trainer(config, env, eval_env) -> Trainer(init, chunk, evaluate, make_policy, ...)`:
    pure, jittable functions, for a CLI that checkpoints and resumes a `TrainState`.
  `train(config, env, rng, progress_fn, eval_env) -> (make_policy, params, metrics)`: Brax's shape.
"""

from __future__ import annotations

import dataclasses
import functools
import types
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env
from brax.envs.base import State as EnvState
from brax.training.acme import running_statistics
from flax import struct
from jax.sharding import PartitionSpec as P

from sea_jax.sim import validate
from sea_jax.agents import base
from sea_jax.agents import guided as guided_lib
from sea_jax.agents import loop
from sea_jax.agents import networks
from sea_jax.agents import parallel
from sea_jax.agents import profiling
from sea_jax.agents import replay
from sea_jax.envs import env as env_lib
from sea_jax.envs import model_based

Params = Any
AXIS = parallel.AXIS
"""Name of the mesh axis that envs and replay buffers are sharded along."""
NOISE_TYPES = ("ou", "gaussian")
EXPLORATIONS = ("noise", "guided")


@dataclasses.dataclass(frozen=True)
class DDPGConfig(base.OffPolicyConfig):
  """Settings of a DDPG or TD3 run, validated on construction (the run and replay settings:
  `base.OffPolicyConfig`, whose defaults are DDPG's).

  The defaults are generic (TD3 paper-like, one env step per action); `SEA_SETTINGS` holds the
  overrides that learn the SEA arm's tasks quickly on a 2-core CPU (the `sea-jax` CLI starts
  from them).

  Counts of env steps count single-env transitions: one vectorized step of `num_envs` envs is
  `num_envs * action_repeat` env steps. Sizes that are split across devices (`num_envs`,
  `batch_size`, `replay_size`) are global totals and must divide by the number of devices.
  """

  action_repeat: int = 1
  """Env steps each action is held for (the agent acts at the env's rate / action_repeat);
  the transition's reward is the sum over them. Training episode lengths must be multiples of
  it. The SEA arm needs about 5 (see the module docstring and `SEA_SETTINGS`)."""
  warmup_steps: int = 5_000
  """Env steps with uniform random actions before the first gradient step."""
  actor_learning_rate: float = 3e-4
  """Adam step size of the actor."""
  critic_learning_rate: float = 3e-4
  """Adam step size of the critics."""
  discounting: float = 0.99
  """Discount factor gamma per transition (per `action_repeat` env steps), in [0, 1)."""
  n_step: int = 1
  """Transitions summed in each critic target (n-step returns, as DDPGfD and D4PG):
  `y = sum_{k<n} gamma^k r_t+k + gamma^n d Q'(s_t+n, mu'(s_t+n))`, shorter where the episode ends
  or the later transitions are not stored yet (`replay.sample_n_step`); 1: the one-step target.
  The buffer stores single steps either way; above 1 it also keeps which transitions ended an
  episode."""
  tau: float = 0.005
  """Target-network soft-update rate (w' <- tau w + (1 - tau) w'), in (0, 1]; not a DMP time
  constant."""
  reward_scaling: float = 1.0
  """Factor on rewards in the critic target."""
  exploration_noise: str = "gaussian"
  """Exploration noise added to the actor's action: 'ou' (Ornstein-Uhlenbeck, as the DDPG paper)
  or 'gaussian' (independent per step, as TD3)."""
  noise_std: float = 0.1
  """Std of the Gaussian exploration noise, or sigma of the OU process, in action units."""
  ou_theta: float = 0.15
  """OU mean reversion per env step: x <- x - theta x + sigma N(0, 1) (the paper's 0.15); the
  process restarts at 0 with each episode."""
  td3: bool = False
  """TD3: twin critics, target policy smoothing and delayed actor updates."""
  policy_noise: float = 0.2
  """TD3 only: std of the target policy smoothing noise, in action units."""
  noise_clip: float = 0.5
  """TD3 only: the smoothing noise is clipped to [-noise_clip, noise_clip]."""
  policy_delay: int = 2
  """TD3 only: critic steps per actor and target update (DDPG: 1)."""
  actor_hidden_sizes: tuple[int, ...] = (256, 256)
  """Hidden layer widths of the actor."""
  critic_hidden_sizes: tuple[int, ...] = (256, 256)
  """Hidden layer widths of each critic."""
  activation: str = "relu"
  """Hidden activation of both networks: relu, elu, swish or tanh."""
  critic_layer_norm: bool = False
  """LayerNorm after each hidden layer of the critics."""
  normalize_observations: bool = True
  """Normalize observations with running mean and std (Welford over all envs and devices)."""
  obs_clip: float = 10.0
  """Normalized observations are clipped to [-obs_clip, obs_clip]."""
  exploration: str = "noise"
  """'noise': the actor plus `exploration_noise` (after `warmup_steps` of uniform actions);
  'guided': Guided Policy Search's local linear controllers, improved by iLQR on models fitted
  to their own rollouts, drive the envs, and the actor learns to reproduce them
  (`sea_jax.agents.guided`; a `SeaEnv`, whole episodes per iteration, `steps_per_chunk` a
  multiple of the decisions of an episode; in torque mode `action_repeat=1`)."""
  guided: guided_lib.GuidedConfig = dataclasses.field(default_factory=guided_lib.GuidedConfig)
  """Settings of guided exploration (used with `exploration='guided'` only)."""
  guided_alpha: float = 0.1
  """Guided only: the actor's loss is TD3+BC's, `mean |mu(s) - teacher|^2 - lambda mean Q(s,
  mu(s))` with `lambda = guided_alpha / mean |Q|`; 0: pure regression onto the controllers
  (TD3+BC's own 2.5 let the critic pull the actor away from the controllers here: 0% success
  after 1.5 M env steps on `reach-payload`)."""

  def __post_init__(self):
    super().__post_init__()
    validate.choice("exploration", self.exploration, EXPLORATIONS)
    if not isinstance(self.guided, guided_lib.GuidedConfig):
      raise ValueError(f"guided: got {type(self.guided).__name__}, expected guided.GuidedConfig")
    validate.real("guided_alpha", self.guided_alpha, low=0)
    validate.integer("policy_delay", self.policy_delay, low=1)
    validate.integer("n_step", self.n_step, low=1)
    validate.integer("warmup_steps", self.warmup_steps, low=0)
    validate.choice("exploration_noise", self.exploration_noise, NOISE_TYPES)
    validate.choice("activation", self.activation, tuple(networks.ACTIVATIONS))
    validate.real("discounting", self.discounting, low=0, high=1, high_open=True)
    validate.real("tau", self.tau, low=0, high=1, low_open=True)
    for name in ("actor_learning_rate", "critic_learning_rate", "obs_clip", "reward_scaling"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    for name in ("noise_std", "policy_noise", "noise_clip"):
      validate.real(name, getattr(self, name), low=0)
    validate.real("ou_theta", self.ou_theta, low=0, high=1)
    for name in ("actor_hidden_sizes", "critic_hidden_sizes"):
      validate.sizes(name, getattr(self, name))

  @property
  def num_critics(self) -> int:
    """Critics in the ensemble: 2 for TD3, 1 for DDPG."""
    return 2 if self.td3 else 1

  @property
  def actor_delay(self) -> int:
    """Critic steps per actor and target update: `policy_delay` for TD3, 1 for DDPG."""
    return self.policy_delay if self.td3 else 1

  @property
  def smoothing_noise(self) -> float:
    """Std of the target policy smoothing noise: `policy_noise` for TD3, 0 for DDPG."""
    return self.policy_noise if self.td3 else 0.0


SEA_SETTINGS: Mapping[str, Any] = types.MappingProxyType(dict(
    num_timesteps=40_000_000, num_envs=128, action_repeat=5, steps_per_chunk=250,
    warmup_steps=20_000, grad_updates_per_step=2, batch_size=256, discounting=0.95, tau=0.01,
    noise_std=0.2, actor_learning_rate=3e-3, critic_learning_rate=3e-3,
    actor_hidden_sizes=(128, 128), critic_hidden_sizes=(128, 128)))
"""Overrides that learned TASK_SPEC's tasks on 2 shared CPU cores, `DDPGConfig(**SEA_SETTINGS)`
(with the env's `backend='fused'`): with `benchmarks/time_to_solve.py` DDPG solved `seed` in
torque mode after 9.4 M env steps and `reach` in position mode after 2.7 M; TD3 `seed` after
12.5 M and `reach` after 4.2 M (medians over training seeds 0-2, session 23; with the step sizes
1e-3 of before, 13.3 / 5.1 / 17.1 / 6.6 M: README, "Time to solve"); `seed` on 360-step training
episodes with the time unobserved (`base.short_episodes`, the CLI's and the benchmark's `seed`
default since session 26) after 6.4 M (DDPG) and 8.0 M (TD3); there with their `seed` settings
of `registry.ALGOS` (`registry.task_defaults`: DDPG's `tau` 0.02, TD3's `policy_delay` 1) after
4.8 M and 5.4 M. `num_timesteps` is a budget that leaves room (the CLI stops at the first
solving evaluation). With the generic defaults (`action_repeat=1`) DDPG does not learn the arm."""


GUIDED_SETTINGS: Mapping[str, Any] = types.MappingProxyType(dict(
    SEA_SETTINGS, exploration="guided", num_envs=256, steps_per_chunk=100,
    grad_updates_per_step=8, replay_size=102_400, actor_learning_rate=1e-3,
    critic_learning_rate=1e-3))
"""`SEA_SETTINGS` with guided exploration (`DDPGConfig(**GUIDED_SETTINGS)`): 32 conditions of 8
rollouts (4 of them driven by the actor) on 256 envs, one iteration (one episode) per chunk on
the 500-step tasks at `action_repeat=5`, 8 gradient steps per vectorized step (the regression
onto the controllers needs more than the critic alone), a light critic term (`guided_alpha`), a
replay buffer of 4 iterations (a condition's lifetime: older labels are of retired controllers),
and the step sizes 1e-3 it was measured with (`SEA_SETTINGS`' until session 23).
See README, "Guided exploration", for what it reached on `reach-payload`."""


MDGPS_SETTINGS: Mapping[str, Any] = types.MappingProxyType(dict(
    GUIDED_SETTINGS, guided=guided_lib.GuidedConfig(trust_region="actor", kl_step=50.0)))
"""`GUIDED_SETTINGS` with mirror-descent GPS's trust region, around the linearized actor
(`guided.trust_region='actor'`), and a wider step: the KL to the actor is `kl_step` = 50, i.e.
at most ~0.2 action units per joint from the actor's action along a new nominal (the default
2, ~0.04, keeps the controllers at the untrained actor: measured on `reach-payload`, 1.2% success
at 1 M env steps against 15% with 50). See README, "Guided exploration"."""


def td3_config(**overrides) -> DDPGConfig:
  """`DDPGConfig(td3=True, **overrides)`: TD3 (Fujimoto et al.) with this module's defaults."""
  return DDPGConfig(td3=True, **overrides)


# --------------------------------------------------------------------------------------------
# State.
# --------------------------------------------------------------------------------------------


class Transition(NamedTuple):
  """One env step as stored in the replay buffer (shapes of one item).

  Attributes:
    obs: `[obs_size]` raw (unnormalized) observation s_t.
    action: `[action_size]` action a_t taken, in [-1, 1].
    reward: `[]` reward r_t.
    discount: `[]` 0 where the episode terminated at s_t+1, 1 otherwise (time-limit truncation
      included): the critic target bootstraps from s_t+1 with this factor.
    next_obs: `[obs_size]` raw observation s_t+1, the episode's own (before any reset).
    teacher: `[action_size]` guided exploration only: the local controller's mean action at s_t,
      which the actor learns to reproduce; None otherwise.
    last: `[]` n-step returns only (`DDPGConfig.n_step > 1`): 1 where the episode ended at
      s_t+1 (terminated or truncated), 0 otherwise; None otherwise.
  """

  obs: jax.Array
  action: jax.Array
  reward: jax.Array
  discount: jax.Array
  next_obs: jax.Array
  teacher: Optional[jax.Array] = None
  last: Optional[jax.Array] = None


class PolicyParams(NamedTuple):
  """What a deterministic DDPG policy needs; a tuple like Brax's `(normalizer, policy)` params.

  Attributes:
    normalizer: observation statistics (`running_statistics.RunningStatisticsState`).
    actor: the actor's parameters.
  """

  normalizer: running_statistics.RunningStatisticsState
  actor: Params


@struct.dataclass
class TrainState:
  """Everything a DDPG/TD3 run carries from step to step; a global pytree over the device mesh.

  Sharded along the mesh (`[num_envs]` leading axis, or `[num_devices * capacity]` for the
  replay data): `replay.data`, `env_state`, `noise`, `episode_steps`, `episode_metrics`.
  Replicated: the rest.

  Attributes:
    actor_params: the actor mu.
    critic_params: the critics Q_i.
    target_actor_params: the target actor mu'.
    target_critic_params: the target critics Q'_i.
    actor_opt_state: Adam state of the actor.
    critic_opt_state: Adam state of the critics.
    normalizer: running observation statistics.
    replay: the replay buffers, one per device.
    env_state: `[num_envs]` batched env state.
    noise: `[num_envs, action_size]` OU process state (zeros for Gaussian noise).
    episode_steps: `[num_envs]` int32 env steps into the current episode.
    episode_metrics: `[num_envs]` per key: sums over the current episode of the reward and
      the env's metrics.
    rng: `[2]` key of the run.
    env_steps: `[]` int32 env steps taken (all envs, all devices).
    grad_steps: `[]` int32 critic gradient steps taken.
    conditions: guided exploration only (`[M]` per device, sharded): the local controllers and
      their conditions (`guided.Conditions`); None otherwise.
  """

  actor_params: Params
  critic_params: Params
  target_actor_params: Params
  target_critic_params: Params
  actor_opt_state: optax.OptState
  critic_opt_state: optax.OptState
  normalizer: running_statistics.RunningStatisticsState
  replay: replay.ReplayState
  env_state: EnvState
  noise: jax.Array
  episode_steps: jax.Array
  episode_metrics: dict[str, jax.Array]
  rng: jax.Array
  env_steps: jax.Array
  grad_steps: jax.Array
  conditions: Optional[guided_lib.Conditions] = None


def _state_specs(guided: bool = False) -> TrainState:
  """Partition specs of `TrainState` (a pytree prefix): what is sharded along `AXIS`."""
  rep, shard = P(), P(AXIS)
  return TrainState(
      actor_params=rep, critic_params=rep, target_actor_params=rep, target_critic_params=rep,
      actor_opt_state=rep, critic_opt_state=rep, normalizer=rep,
      replay=replay.ReplayState(data=shard, position=rep, size=rep),
      env_state=shard, noise=shard, episode_steps=shard, episode_metrics=shard,
      rng=rep, env_steps=rep, grad_steps=rep, conditions=shard if guided else None)


# --------------------------------------------------------------------------------------------
# The algorithm's pure pieces.
# --------------------------------------------------------------------------------------------


class DDPGNetworks(NamedTuple):
  """The actor and the critic ensemble (see `sea_jax.agents.networks`)."""

  actor: networks.Network
  critic: networks.Network


def make_networks(config: DDPGConfig, obs_size: int, action_size: int) -> DDPGNetworks:
  """Builds the actor and the `config.num_critics` critics."""
  return DDPGNetworks(
      actor=networks.make_deterministic_actor(
          obs_size, action_size, config.actor_hidden_sizes, config.activation),
      critic=networks.make_critic(
          obs_size, action_size, config.critic_hidden_sizes, config.activation,
          num_critics=config.num_critics, layer_norm=config.critic_layer_norm))


def td_targets(reward: jax.Array, discount: jax.Array, next_q: jax.Array, gamma: float,
               reward_scaling: float = 1.0) -> jax.Array:
  """Critic targets `y = scale r + gamma d min_i Q'_i(s', a')` (clipped double Q for 2 critics).

  Args:
    reward: `[B]` rewards r.
    discount: `[B]` 0 at termination, 1 otherwise (see `Transition.discount`).
    next_q: `[B, num_critics]` target critics at `(s', a')`.
    gamma: discount factor.
    reward_scaling: factor on the rewards.

  Returns:
    `[B]` targets, without gradient.
  """
  y = reward_scaling * reward + gamma * discount * jnp.min(next_q, axis=-1)
  return jax.lax.stop_gradient(y)


def target_actions(target_action: jax.Array, rng: jax.Array, noise_std: float,
                   noise_clip: float) -> jax.Array:
  """TD3's target policy smoothing: `clip(mu'(s') + clip(eps, -c, c), -1, 1)`, eps ~ N(0, std^2).

  Args:
    target_action: `[B, action_size]` target actor output `mu'(s')`.
    rng: key of the smoothing noise.
    noise_std: std of eps (0: no smoothing, DDPG).
    noise_clip: c.

  Returns:
    `[B, action_size]` actions in [-1, 1].
  """
  if noise_std == 0.0:
    return target_action
  eps = noise_std * jax.random.normal(rng, target_action.shape)
  return jnp.clip(target_action + jnp.clip(eps, -noise_clip, noise_clip), -1.0, 1.0)


def soft_update(target: Params, online: Params, tau: float) -> Params:
  """Polyak averaging of target networks, `w' <- tau w + (1 - tau) w'` (tau: soft-update rate)."""
  return optax.incremental_update(online, target, step_size=tau)


def critic_loss(critic_params: Params, nets: DDPGNetworks, obs: jax.Array, action: jax.Array,
                target: jax.Array) -> tuple[jax.Array, jax.Array]:
  """`sum_i mean_b (Q_i(s_b, a_b) - y_b)^2 / 2` over the critic ensemble.

  Args:
    critic_params: the critics.
    nets: the networks.
    obs: `[B, obs_size]` normalized observations.
    action: `[B, action_size]` actions.
    target: `[B]` targets y.

  Returns:
    The loss and `[B, num_critics]` Q values.
  """
  q = nets.critic.apply(critic_params, obs, action)
  return 0.5 * jnp.sum(jnp.mean((q - target[:, None])**2, axis=0)), q


def actor_loss(actor_params: Params, nets: DDPGNetworks, critic_params: Params,
               obs: jax.Array) -> jax.Array:
  """Deterministic policy gradient objective `-mean_b Q_1(s_b, mu(s_b))` (first critic).

  Args:
    actor_params: the actor.
    nets: the networks.
    critic_params: the critics (held fixed).
    obs: `[B, obs_size]` normalized observations.
  """
  q = nets.critic.apply(critic_params, obs, nets.actor.apply(actor_params, obs))
  return -jnp.mean(q[:, 0])


def guided_actor_loss(actor_params: Params, nets: DDPGNetworks, critic_params: Params,
                      obs: jax.Array, teacher: jax.Array, alpha: float) -> jax.Array:
  """TD3+BC's actor objective toward the local controllers' actions (guided exploration):
  `mean_b |mu(s_b) - teacher_b|^2 - lambda mean_b Q_1(s_b, mu(s_b))`, `lambda = alpha / mean |Q_1|`
  (held fixed); `alpha = 0`: the regression alone (GPS's supervised step).

  Args:
    actor_params: the actor.
    nets: the networks.
    critic_params: the critics (held fixed).
    obs: `[B, obs_size]` normalized observations.
    teacher: `[B, action_size]` the controllers' mean actions.
    alpha: weight of the critic's term.
  """
  action = nets.actor.apply(actor_params, obs)
  regression = jnp.mean(jnp.sum((action - teacher)**2, axis=-1))
  if alpha == 0.0:
    return regression
  q = nets.critic.apply(critic_params, obs, action)[:, 0]
  lam = alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q)) + 1e-6)
  return regression - lam * jnp.mean(q)


def exploration_noise(config: DDPGConfig, noise: jax.Array, rng: jax.Array
                      ) -> tuple[jax.Array, jax.Array]:
  """One step of the exploration process.

  OU, in the discrete form of the DDPG paper: `x <- x - theta x + sigma N(0, 1)`;
  Gaussian: `sigma N(0, 1)`, independent per step.

  Args:
    config: `exploration_noise`, `noise_std` (sigma), `ou_theta`.
    noise: `[num_envs, action_size]` OU state.
    rng: key.

  Returns:
    The new OU state and `[num_envs, action_size]` noise to add to the actions.
  """
  white = config.noise_std * jax.random.normal(rng, noise.shape)
  if config.exploration_noise == "gaussian":
    return noise, white
  noise = noise - config.ou_theta * noise + white
  return noise, noise


class EnvStep(NamedTuple):
  """What `step_envs` returns."""

  env_state: EnvState  # [num_envs] after auto-reset
  transition: Transition  # [num_envs] leaves
  metrics: dict[str, jax.Array]  # [num_envs] per key: the env's metrics of this step
  done: jax.Array  # [num_envs] bool: the episode ended (terminated or truncated)
  truncated: jax.Array  # [num_envs] bool: ended by the time limit only


@functools.partial(profiling.scoped, profiling.ENV)
def step_envs(env: Env, episode_length: int, action_repeat: int, env_state: EnvState,
              episode_steps: jax.Array, action: jax.Array, rng: jax.Array) -> EnvStep:
  """Steps a batch of envs, builds the transitions and resets the envs whose episode ended.

  `env` is unbatched; this is the one place it is vmapped. The action is held for
  `action_repeat` env steps (`base.repeat_step`). The transition keeps the episode's own last
  observation, and `discount = 0` only at termination (a `done` of the env that is not marked
  `info['truncation']`); the time limit `episode_steps + action_repeat >= episode_length`
  truncates. Ended envs get a fresh `env.reset(key)`; the reset is computed only on steps where
  some env ended (a `lax.cond`), as episodes of equal length tend to end together.

  Args:
    env: the unbatched Brax env.
    episode_length: time limit in env steps (a multiple of `action_repeat`).
    action_repeat: env steps per action.
    env_state: `[num_envs]` batched state.
    episode_steps: `[num_envs]` env steps already taken in each episode.
    action: `[num_envs, action_size]`.
    rng: key of the resets.

  Returns:
    The new states, the transitions, and which episodes ended and how.
  """
  out = base.repeat_step(env, env_state, action, action_repeat)
  terminated = out.done & ~out.truncation
  truncated = (out.truncation | (episode_steps + action_repeat >= episode_length)) & ~terminated
  done = terminated | truncated
  nstate = out.env_state
  transition = Transition(
      obs=env_state.obs, action=action, reward=out.reward,
      discount=1.0 - terminated.astype(jnp.float32), next_obs=nstate.obs)

  def reset(nstate):
    fresh = cast_like(jax.vmap(env.reset)(jax.random.split(rng, done.shape[0])), nstate)
    return jax.tree.map(lambda f, s: jnp.where(_expand(done, s), f, s), fresh, nstate)

  next_state = jax.lax.cond(jnp.any(done), reset, lambda s: s, nstate)
  return EnvStep(env_state=next_state, transition=transition, metrics=out.metrics, done=done,
                 truncated=truncated)


@functools.partial(profiling.scoped, profiling.ENV)
def guided_env_step(env: Env, env_state: EnvState, action: jax.Array, teacher: jax.Array,
                    last: jax.Array, action_repeat: int) -> EnvStep:
  """One decision of guided exploration's envs: `action` held for `action_repeat` control steps,
  no auto-reset (a condition's episodes end together at the iteration's `last` decision, which
  truncates them), the transitions labelled with the controllers' `teacher` actions."""
  rep = base.repeat_step(env, env_state, action, action_repeat)
  terminated = rep.done & ~rep.truncation
  truncated = (rep.truncation | last) & ~terminated
  transition = Transition(obs=env_state.obs, action=action, reward=rep.reward,
                          discount=1.0 - terminated.astype(jnp.float32),
                          next_obs=rep.env_state.obs, teacher=teacher)
  return EnvStep(env_state=rep.env_state, transition=transition, metrics=rep.metrics,
                 done=terminated | truncated, truncated=truncated)


def cast_like(fresh: EnvState, like: EnvState) -> EnvState:
  """`fresh` (e.g. reset states) cast to the dtypes of `like` (the stepped ones): a reset may
  build weakly typed zeros, and a scan's carry must keep its types."""
  return jax.tree.map(lambda f, s: f.astype(s.dtype), fresh, like)


def make_guided_steps(env: env_lib.SeaEnv, step_env: Env, config: Any, num_decisions: int,
                      act: Callable, learn: Callable, reset: Callable) -> Callable:
  """`run_steps(ts) -> (ts, metrics)`: a guided chunk's `steps_per_chunk // num_decisions` GPS
  iterations of a learner's `TrainState` (one with `rng`, `env_state`, `conditions` and
  `replay`: DDPG's, demo-dpg's), its per-decision metrics flattened to `[steps_per_chunk]`.

  An iteration: an episode of every env driven by the local controllers (`guided.actions`, the
  transitions labelled with their actions), then `guided.end_iteration` (the fit, the C-step,
  the relabelled teachers, the conditions' turnover) and the envs' reset to the new keys.

  Args:
    env: the `SeaEnv` whose arm state the controllers see.
    step_env: the env stepped: `env`, or a wrapper of it (demo-dpg's `DMPWrapper`).
    config: the learner's config (`guided`, `action_repeat`, `steps_per_chunk`).
    num_decisions: an episode's decisions (`check_guided`).
    act: `act(ts, x) -> (actor_action, linearized)`: the actor's actions `[E, m]` at the envs
      (None where no rollout is the actor's) and, for MDGPS's trust region, `(action,
      jacobian)` at the arm states `x [E, n]` (else `()`).
    learn: `learn(ts, env_step, rng) -> (ts, step_metrics)`: store the transitions and learn.
    reset: `reset(ts, keys) -> env_state`: the envs' first states for the reset keys `[E, 2]`.
  """
  g = config.guided

  def step(ts, k):
    rng, k_noise, k_learn = jax.random.split(ts.rng, 3)
    x = guided_lib.arm_states(env, ts.env_state)
    actor_action, linearized = act(ts, x)
    action, teacher = guided_lib.actions(ts.conditions, x, k, g.rollouts, g.noise,
                                         base.device_rng(k_noise), actor_action,
                                         g.actor_rollouts)
    out = guided_env_step(step_env, ts.env_state, action, teacher, k == num_decisions - 1,
                          config.action_repeat)
    ts, step_metrics = learn(ts.replace(rng=rng), out, k_learn)
    return ts, (step_metrics, x, action, linearized)

  def iteration(ts, _):
    start = ts.replay.position
    ts, (m, xs, us, linearized) = jax.lax.scan(step, ts, jnp.arange(num_decisions))
    xs = jnp.concatenate([xs, guided_lib.arm_states(env, ts.env_state)[None]]).swapaxes(0, 1)
    rng, k_new = jax.random.split(ts.rng)
    with jax.named_scope(profiling.UPDATE):
      end = guided_lib.end_iteration(
          env, ts.conditions, xs, us.swapaxes(0, 1), ts.replay.data.teacher, start,
          base.device_rng(k_new), config.action_repeat, g,
          actor=tuple(a.swapaxes(0, 1) for a in linearized) or None)
    data = ts.replay.data._replace(teacher=end.teacher)
    env_state = cast_like(reset(ts, end.reset_keys), ts.env_state)
    ts = ts.replace(conditions=end.conditions, env_state=env_state, rng=rng,
                    replay=ts.replay._replace(data=data))
    return ts, {**m, **{k: jnp.broadcast_to(v, (num_decisions,)) for k, v in end.metrics.items()}}

  def run_steps(ts):
    ts, m = jax.lax.scan(iteration, ts, None, length=config.steps_per_chunk // num_decisions)
    return ts, jax.tree.map(lambda v: v.reshape((-1,) + v.shape[2:]), m)

  return run_steps


def _expand(mask: jax.Array, like: jax.Array) -> jax.Array:
  return jnp.reshape(mask, mask.shape + (1,) * (like.ndim - mask.ndim))


# --------------------------------------------------------------------------------------------
# The trainer: pure functions over TrainState.
# --------------------------------------------------------------------------------------------


Policy = loop.Policy
Trainer = loop.Trainer


def make_trainer(config: DDPGConfig, env: Env, eval_env: Optional[Env] = None) -> Trainer:
  """Builds the pure functions of a DDPG/TD3 run on `env` (see `sea_jax.agents.loop.Trainer`).

  `chunk` runs `steps_per_chunk` agent steps with their gradient steps. The mesh, the
  evaluation and the host views are `base.build_trainer`'s: on a `SeaEnv`, TASK_SPEC's
  evaluation (`config.eval_episodes` episodes from `config.eval_seed`, the policy queried at
  every control step; on `reach` that scored as well as holding each action for
  `action_repeat` steps); on any other Brax env, `base.generic_evaluation` (each action held
  for `action_repeat` env steps: `eval/episode_reward` and `eval/episode_<m>` per env metric).
  `make_policy(params, deterministic=True)` answers every call; not deterministic adds
  Gaussian noise of std `noise_std`.

  Args:
    config: the run's settings.
    env: an unbatched Brax env (`reset(rng) -> State`, `step(state, action) -> State`) with
      actions in [-1, 1]; batching, time limit and auto-reset happen here.
    eval_env: the env to evaluate on; default `loop.full_length_env(env)`.

  Returns:
    The trainer.

  Raises:
    ValueError: if a size does not divide by the number of devices, the replay buffer cannot
      hold one step of all envs, or the episode length is unknown or not a multiple of
      `action_repeat`.
  """
  layout = base.make_layout(config, env, eval_env, per_device=base.OFF_POLICY_PER_DEVICE)
  local_envs = layout.local(config.num_envs)
  local_batch = layout.local(config.batch_size)
  capacity = layout.local(config.replay_size)
  base.check_stepping(config, layout, capacity)
  episode_length = layout.episode_length

  obs_size, action_size = env.observation_size, env.action_size
  guided = config.exploration == "guided"
  if guided:
    num_decisions, num_conditions = check_guided(config, env, layout, local_envs)
  nets = make_networks(config, obs_size, action_size)
  buffer = replay.make_ring_buffer(capacity)
  n_step = config.n_step > 1  # the buffer keeps `last`, targets sum n transitions
  actor_opt = optax.adam(config.actor_learning_rate)
  critic_opt = optax.adam(config.critic_learning_rate)

  def normalize(obs, normalizer):
    if not config.normalize_observations:
      return obs
    return running_statistics.normalize(obs, normalizer, max_abs_value=config.obs_clip)

  # ---------------------------------------------------------------- init (per device)
  def local_init(rng):
    k_actor, k_critic, k_env, k_run = jax.random.split(rng, 4)
    actor_params = nets.actor.init(k_actor)
    critic_params = nets.critic.init(k_critic)
    env_state = jax.vmap(env.reset)(jax.random.split(base.device_rng(k_env), local_envs))
    zeros_obs = jnp.zeros((obs_size,), jnp.float32)
    zeros_action = jnp.zeros((action_size,), jnp.float32)
    example = Transition(obs=zeros_obs, action=zeros_action, reward=jnp.zeros(()),
                         discount=jnp.zeros(()), next_obs=zeros_obs,
                         teacher=zeros_action if guided else None,
                         last=jnp.zeros(()) if n_step else None)
    conditions = None
    if guided:  # every env starts its condition's episode
      conditions = guided_lib.initial_conditions(
          env, base.device_rng(jax.random.fold_in(k_env, 1)), num_conditions, num_decisions,
          config.action_repeat, config.guided)
      env_state = jax.vmap(env.reset)(guided_lib.env_keys(conditions, config.guided.rollouts))
    return TrainState(
        actor_params=actor_params, critic_params=critic_params,
        target_actor_params=actor_params, target_critic_params=critic_params,
        actor_opt_state=actor_opt.init(actor_params),
        critic_opt_state=critic_opt.init(critic_params),
        normalizer=running_statistics.init_state(zeros_obs),
        replay=buffer.init(example), env_state=env_state,
        noise=jnp.zeros((local_envs, action_size)),
        episode_steps=jnp.zeros((local_envs,), jnp.int32),
        episode_metrics=_zero_episode_metrics(env_state),
        rng=k_run, env_steps=jnp.zeros((), jnp.int32), grad_steps=jnp.zeros((), jnp.int32),
        conditions=conditions)

  # ---------------------------------------------------------------- one gradient step
  def update(ts: TrainState, rng) -> tuple[TrainState, dict[str, jax.Array]]:
    k_sample, k_smooth = jax.random.split(base.device_rng(rng))
    if n_step:  # batch.discount is the bootstrap factor, gamma^K included
      batch = replay.sample_n_step(ts.replay, k_sample, local_batch, config.n_step, local_envs,
                                   config.discounting)
      gamma = 1.0
    else:
      batch, gamma = buffer.sample(ts.replay, k_sample, local_batch), config.discounting
    obs = normalize(batch.obs, ts.normalizer)
    next_obs = normalize(batch.next_obs, ts.normalizer)

    next_action = target_actions(nets.actor.apply(ts.target_actor_params, next_obs), k_smooth,
                                 config.smoothing_noise, config.noise_clip)
    next_q = nets.critic.apply(ts.target_critic_params, next_obs, next_action)
    target = td_targets(batch.reward, batch.discount, next_q, gamma, config.reward_scaling)
    (c_loss, q), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        ts.critic_params, nets, obs, batch.action, target)
    c_grads = jax.lax.pmean(c_grads, AXIS)
    c_updates, critic_opt_state = critic_opt.update(c_grads, ts.critic_opt_state)
    critic_params = optax.apply_updates(ts.critic_params, c_updates)
    grad_steps = ts.grad_steps + 1
    ts = ts.replace(critic_params=critic_params, critic_opt_state=critic_opt_state,
                    grad_steps=grad_steps)

    def actor_and_targets(ts):
      if guided:
        a_loss, a_grads = jax.value_and_grad(guided_actor_loss)(
            ts.actor_params, nets, ts.critic_params, obs, batch.teacher, config.guided_alpha)
      else:
        a_loss, a_grads = jax.value_and_grad(actor_loss)(
            ts.actor_params, nets, ts.critic_params, obs)
      a_grads = jax.lax.pmean(a_grads, AXIS)
      a_updates, actor_opt_state = actor_opt.update(a_grads, ts.actor_opt_state)
      actor_params = optax.apply_updates(ts.actor_params, a_updates)
      ts = ts.replace(
          actor_params=actor_params, actor_opt_state=actor_opt_state,
          target_actor_params=soft_update(ts.target_actor_params, actor_params, config.tau),
          target_critic_params=soft_update(ts.target_critic_params, ts.critic_params,
                                           config.tau))
      return ts, jax.lax.pmean(a_loss, AXIS)

    if config.actor_delay == 1:
      ts, a_loss = actor_and_targets(ts)
    else:
      ts, a_loss = jax.lax.cond(grad_steps % config.actor_delay == 0, actor_and_targets,
                                lambda ts: (ts, jnp.zeros(())), ts)
    metrics = {"critic_loss": jax.lax.pmean(c_loss, AXIS), "actor_loss": a_loss,
               "q": jax.lax.pmean(jnp.mean(q), AXIS),
               "target": jax.lax.pmean(jnp.mean(target), AXIS)}
    return ts, metrics

  learn_keys = ("critic_loss", "actor_loss", "q", "target")
  learn = base.make_learn(update, config.grad_updates_per_step, learn_keys)

  # ---------------------------------------------------------------- one env step
  def train_step(ts: TrainState, _) -> tuple[TrainState, dict[str, jax.Array]]:
    rng, k_noise, k_random, k_reset, k_learn = jax.random.split(ts.rng, 5)
    obs = ts.env_state.obs
    with jax.named_scope(profiling.POLICY):
      action = nets.actor.apply(ts.actor_params, normalize(obs, ts.normalizer))
    noise, eps = exploration_noise(config, ts.noise, base.device_rng(k_noise))
    action = jnp.clip(action + eps, -1.0, 1.0)
    random_action = jax.random.uniform(base.device_rng(k_random), action.shape, minval=-1.0,
                                       maxval=1.0)
    action = jnp.where(ts.env_steps < config.warmup_steps, random_action, action)

    out = step_envs(env, episode_length, config.action_repeat, ts.env_state, ts.episode_steps,
                    action, base.device_rng(k_reset))
    ts = ts.replace(noise=jnp.where(out.done[:, None], 0.0, noise), rng=rng)
    return record_and_learn(ts, out, k_learn)

  def record_and_learn(ts: TrainState, out: EnvStep, k_learn
                       ) -> tuple[TrainState, dict[str, jax.Array]]:
    """Episode statistics, normalizer, replay insert, counters, then the gradient steps."""
    ep_metrics = {**{k: v + out.metrics[k] for k, v in ts.episode_metrics.items()
                     if k in out.metrics},
                  "reward": ts.episode_metrics["reward"] + out.transition.reward,
                  "length": ts.episode_metrics["length"] + config.action_repeat}
    finished = out.done.astype(jnp.float32)
    step_metrics = {f"episode_{k}": jnp.sum(v * finished) for k, v in ep_metrics.items()}
    step_metrics["episodes"] = jnp.sum(finished)
    step_metrics["truncations"] = jnp.sum(out.truncated.astype(jnp.float32))
    normalizer = ts.normalizer
    if config.normalize_observations:
      normalizer = running_statistics.update(normalizer, out.transition.obs,
                                             pmap_axis_name=AXIS)
    transition = out.transition
    if n_step:
      transition = transition._replace(last=out.done.astype(jnp.float32))
    ts = ts.replace(
        replay=buffer.insert(ts.replay, transition), normalizer=normalizer,
        env_state=out.env_state,
        episode_steps=jnp.where(out.done, 0, ts.episode_steps + config.action_repeat),
        episode_metrics=jax.tree.map(lambda v: jnp.where(out.done, 0.0, v), ep_metrics),
        env_steps=ts.env_steps + config.num_envs * config.action_repeat)

    learning = ts.env_steps >= config.warmup_steps
    ts, learn_metrics = learn(ts, k_learn, learning)
    step_metrics.update(learn_metrics)
    step_metrics["learning"] = learning.astype(jnp.float32)
    return ts, step_metrics

  # ---------------------------------------------------------------- guided exploration
  def actor_linearization(ts: TrainState, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The actor's actions `[E, 3]` at the envs' arm states `x [E, 12]` and their Jacobians
    `[E, 3, 12]` with respect to them (through the observation; MDGPS's trust region)."""
    def one(xi, state):
      act = lambda xa: nets.actor.apply(
          ts.actor_params, normalize(model_based.observation_at(env, state, xa), ts.normalizer))
      return act(xi), jax.jacfwd(act)(xi)
    return jax.vmap(one)(x, ts.env_state)

  def guided_act(ts: TrainState, x: jax.Array) -> tuple[Optional[jax.Array], tuple]:
    """The actor's actions for the actor-driven rollouts, and its linearization for MDGPS."""
    if config.guided.trust_region == "actor":
      with jax.named_scope(profiling.POLICY):
        actor_action, jacobian = actor_linearization(ts, x)
      return actor_action, (actor_action, jacobian)
    if not config.guided.actor_rollouts:
      return None, ()
    with jax.named_scope(profiling.POLICY):
      return nets.actor.apply(ts.actor_params, normalize(ts.env_state.obs, ts.normalizer)), ()

  if guided:
    run_steps = make_guided_steps(env, env, config, num_decisions, guided_act, record_and_learn,
                                  lambda ts, keys: jax.vmap(env.reset)(keys))
  else:
    run_steps = lambda ts: jax.lax.scan(train_step, ts, None, length=config.steps_per_chunk)

  def local_chunk(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
    ts, m = run_steps(ts)
    sums = jax.lax.psum({k: jnp.sum(v) for k, v in m.items() if k.startswith("episode")}, AXIS)
    episodes = jnp.maximum(sums.pop("episodes"), 1.0)
    metrics = {f"train/{k}": v / episodes for k, v in sums.items()}
    metrics["train/episodes"] = jax.lax.psum(jnp.sum(m["episodes"]), AXIS)
    metrics["train/truncations"] = jax.lax.psum(jnp.sum(m["truncations"]), AXIS)
    metrics.update(base.learning_means(m, learn_keys))
    metrics["train/env_steps"] = ts.env_steps
    metrics["train/grad_steps"] = ts.grad_steps
    if guided:
      metrics.update({f"train/{k}": jax.lax.pmean(jnp.mean(m[k]), AXIS)
                      for k in guided_lib.METRICS})
    return ts, metrics

  # ---------------------------------------------------------------- policy
  def make_policy(params: PolicyParams, deterministic: bool = True) -> Policy:
    def policy(obs, rng=None):
      action = nets.actor.apply(params.actor, normalize(obs, params.normalizer))
      if not deterministic:
        noise = config.noise_std * jax.random.normal(rng, action.shape)
        action = jnp.clip(action + noise, -1.0, 1.0)
      return action, {}
    return policy

  return base.build_trainer(config, layout, base.Agent(
      init=local_init, chunk=local_chunk, state_specs=_state_specs(guided),
      make_policy=make_policy,
      policy_params=lambda ts: PolicyParams(normalizer=ts.normalizer, actor=ts.actor_params),
      steps=lambda ts: ts.env_steps, env_steps_per_step=1))


def check_guided(config: base.OffPolicyConfig, env: Env, layout: base.Layout,
                 local_envs: int) -> tuple[int, int]:
  """`(decisions per episode, conditions per device)` of guided exploration, checked (a config
  with `guided`, `steps_per_chunk`, `replay_size` and `action_repeat`: DDPG's, demo-dpg's).

  Raises:
    ValueError: the env is not a `SeaEnv`; the envs do not divide into conditions;
      `steps_per_chunk` is not a multiple of an episode's decisions; torque mode with
      `action_repeat > 1` (the motor PD the controllers start from needs every control step).
  """
  if not isinstance(env, env_lib.SeaEnv):
    raise ValueError(f"exploration: 'guided' needs a SeaEnv (its arm state and reference), "
                     f"got {type(env).__name__}")
  rollouts = config.guided.rollouts
  if local_envs % rollouts:
    raise ValueError(f"guided.rollouts: got {rollouts}, the {local_envs} envs per device must be "
                     f"a multiple of it (rollouts per condition)")
  num_decisions = layout.episode_length // config.action_repeat
  if config.steps_per_chunk % num_decisions:
    raise ValueError(f"steps_per_chunk: got {config.steps_per_chunk}, guided exploration runs "
                     f"whole episodes: must be a multiple of the {num_decisions} decisions of one")
  capacity = layout.local(config.replay_size)
  if capacity < num_decisions * local_envs:
    raise ValueError(f"replay_size: got {config.replay_size}, guided exploration relabels an "
                     f"iteration's transitions: must hold at least one episode of all envs "
                     f"({num_decisions * config.num_envs})")
  if env.config.action_mode == "torque" and config.action_repeat != 1:
    raise ValueError(f"action_repeat: got {config.action_repeat}, guided exploration in torque "
                     f"mode needs 1 (its first controllers are a motor PD at every control step)")
  return num_decisions, local_envs // rollouts


def _zero_episode_metrics(env_state: EnvState) -> dict[str, jax.Array]:
  zeros = jnp.zeros(env_state.reward.shape)
  return {k: zeros for k in (*env_state.metrics, "reward", "length")}


# --------------------------------------------------------------------------------------------
# Brax-shaped entry point.
# --------------------------------------------------------------------------------------------

ProgressFn = loop.ProgressFn


def train(config: DDPGConfig, env: Env, rng: Optional[jax.Array] = None,
          progress_fn: Optional[ProgressFn] = None, eval_env: Optional[Env] = None
          ) -> tuple[Callable[..., Policy], PolicyParams, dict[str, float]]:
  """Trains DDPG or TD3 (`config.td3`) on `env` (`base.train` over `make_trainer`); `params` are
  the trained actor and normalizer (`PolicyParams`, numpy)."""
  return base.train(make_trainer, config, env, rng, progress_fn, eval_env)
