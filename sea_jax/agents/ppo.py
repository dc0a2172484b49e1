"""PPO (Schulman et al. 2017) on the SEA env: Brax's own PPO math in a chunked, resumable loop.

The losses, GAE, networks, inference function, rollout, observation statistics and adaptive-KL
step size are Brax's own (`brax.training.agents.ppo.losses.compute_ppo_loss`,
`...ppo.networks.make_ppo_networks` and `make_inference_fn`, `...ppo.optimizer`,
`brax.training.acting.generate_unroll`, `brax.training.acme.running_statistics`,
`brax.training.gradients.loss_and_pgrad`); only the loop is written here, so that everything a
run carries is one `TrainState` pytree that a CLI can checkpoint and resume exactly (Brax's
`ppo.train` restores parameters only, google/brax#655). `train_brax` runs Brax's own loop
(`brax.training.agents.ppo.train.train`) with the same config, for users who want it unchanged
and to cross-check this loop against it.

One training iteration (Brax's `training_step`, with `batch_size * num_minibatches == num_envs`):

    roll out the stochastic policy for unroll_length decisions in all num_envs envs  # [B, T]
      (each action held for action_repeat control steps, rewards summed)
    update the observation statistics with the rollout (psum over devices)
    repeat num_updates_per_batch times:                     # SGD passes over the rollout
      shuffle the B trajectories into num_minibatches minibatches
      for each: Adam step on compute_ppo_loss (clipped surrogate + value + entropy, GAE inside),
                gradients averaged over devices with lax.pmean; with the adaptive-KL schedule
                the step size first follows the minibatch's KL divergence (Brax's rule)

(Under the adaptive-KL schedule the statistics are updated after the SGD passes, as in Brax.)

Episodes: Brax's vmap and episode wrappers with sea_jax's fresh auto-reset
(`sea_jax.envs.wrappers.wrap_for_training`); the time limit is marked as truncation, and Brax's GAE
drops the truncated step, so no advantage spans a reset. The first episodes are cut short at
random (`stagger_episodes`), so envs do not all reset at once.

Data parallel (`sea_jax.agents.parallel`): the `TrainState` is a global pytree on a 1-D mesh over
`jax.devices()` (all processes' devices under `jax.distributed`) and `shard_map` runs the
per-device iteration. Envs are sharded along the mesh; parameters, optimizer state, normalizer,
key and counters are replicated and stay identical because gradients are averaged with
`lax.pmean` and the normalizer's sums with `lax.psum`. The per-device code is Brax's pmap code
(`check_vma=False`: under `shard_map`'s replication typing, the gradient with respect to a
replicated parameter would already be summed over devices, and Brax's `pmean` would then see a
sum instead of a mean).

Evaluation is TASK_SPEC's (`sea_jax.agents.base.build_trainer`):
`sea_jax.envs.evaluation.evaluate`, the deterministic policy on 256 full episodes of the task from
the fixed evaluation seed, on the task's full-length env even where training uses shorter
episodes.

Public API:
  `PPOConfig`: settings, with defaults tuned for the SEA tasks.
  `make_trainer(config, env, eval_env) -> Trainer` (`sea_jax.agents.loop.Trainer`).
  `train(config, env, rng, progress_fn, eval_env) -> (make_policy, params, metrics)`.
  `train_brax(config, env, progress_fn, eval_env)`: the same through Brax's `ppo.train`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import types
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env
from brax.envs.base import State as EnvState
from brax.training import acting
from brax.training import gradients
from brax.training import types as brax_types
from brax.training.acme import running_statistics
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import optimizer as ppo_optimizer
from flax import struct
from jax.sharding import PartitionSpec as P

from sea_jax.envs import wrappers
from sea_jax.sim import validate
from sea_jax.agents import base
from sea_jax.agents import loop
from sea_jax.agents import networks
from sea_jax.agents import parallel
from sea_jax.agents import profiling

Params = Any
AXIS = parallel.AXIS
DISTRIBUTIONS = ("tanh_normal", "normal")
LR_SCHEDULES = ("none", "adaptive_kl")
OBJECTIVES = ("clipped", "kl_penalty")
NO_CLIP = 1e9
"""The probability ratio's clip range that leaves it unclipped (the KL-penalty objective)."""


@dataclasses.dataclass(frozen=True)
class PPOConfig(base.RunConfig):
  """Settings of a PPO run, validated on construction (the run settings: `base.RunConfig`).

  The defaults are tuned for `reach` in position mode (see `benchmarks/time_to_solve.py`). An
  action is a link-angle reference, and the arm answers it over a few hundred milliseconds: at
  100 Hz a single action barely changes the return, and PPO's credit assignment drowns in the
  noise of the others. So each action is held for 20 control steps (5 decisions per second,
  `action_repeat`), discounted over about a second (`discounting=0.8` per decision). Samples are
  what costs (the physics), so each rollout is reused for 16 SGD passes in 8 minibatches, with
  Brax's adaptive-KL step size keeping those passes stable as the policy's std shrinks. Episodes
  are staggered so that each rollout mixes reaching and holding. The networks are small: the
  best policy is close to "hold the goal as the reference".

  Env-step counts count single-env control steps (Brax's convention: one vectorized step of
  `num_envs` envs with `action_repeat` is `num_envs * action_repeat` env steps). `num_envs` is a
  total over all devices and must divide by the number of devices times `num_minibatches`.
  """

  num_timesteps: int = 20_000_000
  num_envs: int = 512
  """Envs stepped in parallel (over all devices); one iteration's batch is `[num_envs,
  unroll_length]`."""
  action_repeat: int = 20
  """Control steps each action is held for (Brax's `EpisodeWrapper`); the policy decides every
  `action_repeat` control steps in training. (Evaluated, it is a state feedback called at
  every control step.)"""
  eval_every: int = 2
  unroll_length: int = 8
  """Decisions per env per iteration; GAE runs over these and bootstraps from the last."""
  num_minibatches: int = 8
  """Minibatches per SGD pass; each holds `num_envs / num_minibatches` whole trajectories."""
  num_updates_per_batch: int = 16
  """SGD passes over each rollout (Brax's `num_updates_per_batch`, PPO's epochs)."""
  iterations_per_chunk: int = 4
  """Training iterations per compiled chunk; control returns to the host between chunks."""
  learning_rate: float = 3e-3
  """Adam step size (the initial one under `learning_rate_schedule='adaptive_kl'`)."""
  learning_rate_schedule: str = "adaptive_kl"
  """'none' (constant) or 'adaptive_kl' (Brax's: after every minibatch, the step size is divided
  by 1.5 where the policy's KL divergence from the rollout's exceeds 2 `desired_kl`, and
  multiplied by 1.5 where it is below `desired_kl` / 2, within [1e-5, 1e-2])."""
  desired_kl: float = 0.02
  """Target KL divergence per minibatch of the 'adaptive_kl' schedule."""
  max_grad_norm: Optional[float] = 1.0
  """Gradients are clipped to this global norm before Adam; None: no clipping."""
  entropy_cost: float = 1e-3
  """Weight of the entropy bonus."""
  discounting: float = 0.8
  """Discount factor gamma per decision (per `action_repeat` control steps), in [0, 1)."""
  gae_lambda: float = 0.95
  """GAE's lambda, in [0, 1]."""
  clipping_epsilon: float = 0.2
  """Clip range of the probability ratio in the surrogate objective, > 0 (`objective='clipped'`)."""
  objective: str = "clipped"
  """'clipped' (PPO's clipped surrogate, Schulman et al. 2017 sec. 3; Brax's) or 'kl_penalty'
  (their sec. 4, what the source paper ran: `L = E[r A] - beta KL(pi_old, pi)`, the ratio
  unclipped, with `beta` adapted after every iteration: halved where the rollout's measured KL is
  below `kl_target / 1.5`, doubled where above `1.5 kl_target`)."""
  kl_target: float = 0.01
  """d_targ of the KL-penalty objective (Schulman et al. tried 0.003-0.03)."""
  kl_beta: float = 1.0
  """Initial beta of the KL-penalty objective (the paper's 1; the schedule adapts it)."""
  vf_loss_coefficient: float = 0.5
  """Weight of the value loss."""
  reward_scaling: float = 1.0
  """Factor on rewards."""
  normalize_advantage: bool = True
  """Normalize advantages per minibatch."""
  normalize_observations: bool = True
  """Normalize observations by running mean and std (Welford, over all envs and devices)."""
  policy_hidden_sizes: tuple[int, ...] = (64, 64)
  """Hidden layer widths of the policy network."""
  value_hidden_sizes: tuple[int, ...] = (128, 128)
  """Hidden layer widths of the value network."""
  activation: str = "swish"
  """Hidden activation: relu, elu, swish or tanh."""
  distribution: str = "normal"
  """Action distribution: 'tanh_normal' (a tanh-squashed Gaussian with state-dependent std,
  Brax's default) or 'normal' (a Gaussian with a learned state-independent std; the env clips
  actions to [-1, 1])."""
  init_noise_std: float = 0.5
  """Initial std of the 'normal' distribution (ignored by 'tanh_normal')."""
  stagger_episodes: bool = True
  """Start each env's first episode at a random step of the time limit (that episode is cut
  short, as a truncation), so that the envs' episodes end at different times: otherwise all
  envs reset together and a rollout holds one phase of the episode at a time (all reaching,
  or all holding still)."""

  def __post_init__(self):
    super().__post_init__()
    for name in ("unroll_length", "num_minibatches", "num_updates_per_batch",
                 "iterations_per_chunk"):
      validate.integer(name, getattr(self, name), low=1)
    if self.num_envs % self.num_minibatches:
      raise ValueError(f"num_envs: got {self.num_envs}, must be divisible by num_minibatches "
                       f"({self.num_minibatches})")
    for name in ("learning_rate", "clipping_epsilon", "init_noise_std", "reward_scaling",
                 "desired_kl", "kl_target", "kl_beta"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    for name in ("entropy_cost", "vf_loss_coefficient"):
      validate.real(name, getattr(self, name), low=0)
    validate.real("max_grad_norm", self.max_grad_norm, low=0, low_open=True, optional=True)
    validate.real("discounting", self.discounting, low=0, high=1, high_open=True)
    validate.real("gae_lambda", self.gae_lambda, low=0, high=1)
    validate.choice("activation", self.activation, tuple(networks.ACTIVATIONS))
    validate.choice("learning_rate_schedule", self.learning_rate_schedule, LR_SCHEDULES)
    validate.choice("objective", self.objective, OBJECTIVES)
    validate.choice("distribution", self.distribution, DISTRIBUTIONS)
    for name in ("policy_hidden_sizes", "value_hidden_sizes"):
      validate.sizes(name, getattr(self, name))

  @property
  def env_steps_per_iteration(self) -> int:
    """Env steps of one training iteration (all envs, all devices)."""
    return self.num_envs * self.unroll_length * self.action_repeat

  @property
  def env_steps_per_chunk(self) -> int:
    """Env steps of one chunk."""
    return self.env_steps_per_iteration * self.iterations_per_chunk


TORQUE_SETTINGS: Mapping[str, Any] = types.MappingProxyType(dict(
    action_repeat=5, discounting=0.95, unroll_length=16, num_updates_per_batch=8))
"""Overrides of the defaults (tuned in position mode) for torque mode (`seed` as TASK_SPEC's
time-to-solve table runs it; `sea-jax train --env.action-mode torque`): a torque acts at once,
so each is held for 5 control steps instead of 20 (20 decisions per second), discounted over
about the same time (0.95 per decision), 16 decisions per env per rollout; 8 SGD passes over
each rollout instead of 16 (the updates are most of a torque-mode chunk: a chunk with 8 costs
0.51x one with 16, `benchmarks/chunk_ab.py`, and `seed` needs about 15% more env steps, so it is
solved in a quarter to a third less time; session 17's A/Bs over 3 seeds, README "Time to
solve"). On `seed` the CLI and the time-to-solve benchmark also train on 128 envs instead of 512
(`registry.ALGOS["ppo"].task_settings`, session 29)."""


# --------------------------------------------------------------------------------------------
# State.
# --------------------------------------------------------------------------------------------


class PolicyParams(NamedTuple):
  """Brax's PPO inference parameters `(normalizer, policy, value)`, as `ppo.train` returns them.

  Attributes:
    normalizer: observation statistics (`running_statistics.RunningStatisticsState`).
    policy: the policy network's parameters.
    value: the value network's parameters (not needed to act).
  """

  normalizer: running_statistics.RunningStatisticsState
  policy: Params
  value: Params


@struct.dataclass
class TrainState:
  """Everything a PPO run carries from iteration to iteration; a global pytree over the mesh.

  Sharded along the mesh (leading `[num_envs]` axis): `env_state`. Replicated: the rest.

  Attributes:
    params: policy and value parameters (`ppo_losses.PPONetworkParams`).
    opt_state: optimizer state (gradient clipping and Adam).
    normalizer: running observation statistics.
    env_state: `[num_envs]` wrapped env state (episode counters, auto-reset keys and episode
      metrics of Brax's wrappers inside `info`).
    rng: `[2]` key of the run.
    kl_beta: `[]` float32 beta of the KL-penalty objective (its initial value, unused, under
      the clipped one).
    hparams: the loss's weights of `HYPERPARAMS` as `[]` float32 values (the config's at
      `init`; `set_hyperparams` gives a population's members their own, `sea-jax train
      --sweep`). The learning rate is the optimizer's (`opt_state`, `inject_hyperparams`).
    iterations: `[]` int32 training iterations done (env steps: times
      `config.env_steps_per_iteration`).
  """

  params: ppo_losses.PPONetworkParams
  opt_state: optax.OptState
  normalizer: running_statistics.RunningStatisticsState
  env_state: EnvState
  rng: jax.Array
  kl_beta: jax.Array
  hparams: dict[str, jax.Array]
  iterations: jax.Array


HYPERPARAMS = ("learning_rate", "entropy_cost", "discounting", "gae_lambda", "clipping_epsilon",
               "vf_loss_coefficient", "reward_scaling")
"""The settings that are values of the state, not constants of the program: a population's
members may differ in them (`population.make_population(..., sweep=...)`). Under
`learning_rate_schedule='adaptive_kl'` the learning rate is the schedule's initial one."""
_LOSS_NAMES = {"entropy_cost": "entropy_cost", "discounting": "discounting",
               "gae_lambda": "gae_lambda", "clipping_epsilon": "clipping_epsilon",
               "vf_loss_coefficient": "vf_coefficient", "reward_scaling": "reward_scaling"}
"""`compute_ppo_loss`'s argument of each loss weight in `HYPERPARAMS`."""


def _adam_state(opt_state: optax.OptState) -> Any:
  """The `inject_hyperparams` state of `make_optimizer`'s Adam (last in the chain)."""
  return opt_state if hasattr(opt_state, "hyperparams") else opt_state[-1]


def set_hyperparams(ts: TrainState, values: dict[str, Any]) -> TrainState:
  """`ts` with some of `HYPERPARAMS` replaced (jittable, vmappable: a population's members'
  `init` calls it with their own values).

  Raises:
    ValueError: a name not in `HYPERPARAMS`.
  """
  unknown = sorted(set(values) - set(HYPERPARAMS))
  if unknown:
    raise ValueError(f"hyperparameters: got {unknown}, PPO's are {', '.join(HYPERPARAMS)}")
  hparams = dict(ts.hparams)
  opt_state = ts.opt_state
  for name, value in values.items():
    value = jnp.asarray(value, jnp.float32)
    if name == "learning_rate":
      opt_state = jax.tree.map(lambda x: x, opt_state)  # a copy: the caller's stays as it was
      _adam_state(opt_state).hyperparams["learning_rate"] = value
    else:
      hparams[name] = value
  return ts.replace(hparams=hparams, opt_state=opt_state)


def _state_specs() -> TrainState:
  """Partition specs of `TrainState` (a pytree prefix): what is sharded along `AXIS`."""
  rep = P()
  return TrainState(params=rep, opt_state=rep, normalizer=rep, env_state=P(AXIS), rng=rep,
                    kl_beta=rep, hparams=rep, iterations=rep)


# --------------------------------------------------------------------------------------------
# Pieces.
# --------------------------------------------------------------------------------------------


def make_networks(config: PPOConfig, obs_size: int, action_size: int
                  ) -> ppo_networks.PPONetworks:
  """Brax's PPO networks (`make_ppo_networks`) with the config's sizes and distribution."""
  normalize = (running_statistics.normalize if config.normalize_observations
               else brax_types.identity_observation_preprocessor)
  return ppo_networks.make_ppo_networks(
      obs_size, action_size, preprocess_observations_fn=normalize,
      policy_hidden_layer_sizes=config.policy_hidden_sizes,
      value_hidden_layer_sizes=config.value_hidden_sizes,
      activation=networks.ACTIVATIONS[config.activation],
      distribution_type=config.distribution, noise_std_type="log",
      init_noise_std=config.init_noise_std)


def make_network_factory(config: PPOConfig) -> Callable[..., ppo_networks.PPONetworks]:
  """`network_factory(obs_size, action_size, preprocess_observations_fn)` for Brax's `ppo.train`."""
  return functools.partial(
      ppo_networks.make_ppo_networks,
      policy_hidden_layer_sizes=config.policy_hidden_sizes,
      value_hidden_layer_sizes=config.value_hidden_sizes,
      activation=networks.ACTIVATIONS[config.activation],
      distribution_type=config.distribution, noise_std_type="log",
      init_noise_std=config.init_noise_std)


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
  """Adam, after clipping the global gradient norm (as Brax's `ppo.train` with max_grad_norm),
  with its step size in the state (`inject_hyperparams`): the 'adaptive_kl' schedule changes
  it, and a population's members may start from their own (`set_hyperparams`)."""
  adam = optax.inject_hyperparams(optax.adam)(learning_rate=config.learning_rate)
  if config.max_grad_norm is None:
    return adam
  return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)


def adapt_kl_beta(beta: jax.Array, kl: jax.Array, target: float) -> jax.Array:
  """Schulman et al. 2017, sec. 4: `beta / 2` where `kl < target / 1.5`, `beta * 2` where
  `kl > 1.5 target`, else `beta` (elementwise, jittable)."""
  return jnp.where(kl < target / 1.5, beta / 2, jnp.where(kl > 1.5 * target, beta * 2, beta))


def kl_penalty_loss(params: ppo_losses.PPONetworkParams, normalizer_params: Any,
                    data: brax_types.Transition, rng: jax.Array, beta: jax.Array,
                    ppo_network: ppo_networks.PPONetworks, **kwargs: Any
                    ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """PPO's KL-penalty loss: Brax's `compute_ppo_loss` with the ratio unclipped (its surrogate is
  then `E[r A]`), plus `beta KL(pi_old, pi)` (the KL from the rollout's distribution to the
  current one, mean over the minibatch `[B, T]`).

  Args:
    params, normalizer_params, data, rng: as `compute_ppo_loss`.
    beta: `[]` the penalty's weight.
    ppo_network: Brax's PPO networks.
    **kwargs: `compute_ppo_loss`'s settings (its `clipping_epsilon` is replaced by `NO_CLIP`).

  Returns:
    `(loss, metrics)`: `compute_ppo_loss`'s metrics plus `kl_penalty` (the mean KL(pi_old, pi)).
  """
  kwargs = {**kwargs, "clipping_epsilon": NO_CLIP}
  loss, metrics = ppo_losses.compute_ppo_loss(params, normalizer_params, data, rng,
                                              ppo_network=ppo_network, **kwargs)
  dist = ppo_network.parametric_action_distribution
  logits = ppo_network.policy_network.apply(normalizer_params, params.policy, data.observation)
  old = dist.create_dist(data.extras["policy_extras"]["distribution_params"])
  kl = jnp.mean(old.kl_divergence(dist.create_dist(logits)))
  metrics = {**metrics, "kl_penalty": kl}
  return loss + beta * kl, metrics


def stagger(env_state: EnvState, rng: jax.Array, episode_length: int, action_repeat: int
            ) -> EnvState:
  """Sets the step counters of Brax's `EpisodeWrapper` (`info['steps']`, `[num_envs]`) to
  random multiples of `action_repeat` in `[0, episode_length)`, so first episodes end early and
  at different times. The env itself is at its start; only the time limit comes sooner."""
  steps = env_state.info["steps"]
  start = jax.random.randint(rng, steps.shape, 0, max(episode_length // action_repeat, 1))
  return env_state.replace(info={**env_state.info,
                                 "steps": (start * action_repeat).astype(steps.dtype)})


# --------------------------------------------------------------------------------------------
# The trainer: pure functions over TrainState.
# --------------------------------------------------------------------------------------------

Policy = loop.Policy
Trainer = loop.Trainer


def make_trainer(config: PPOConfig, env: Env, eval_env: Optional[Env] = None) -> Trainer:
  """Builds the pure functions of a PPO run on `env` (see `sea_jax.agents.loop.Trainer`).

  `chunk` runs `iterations_per_chunk` training iterations; `make_policy` is Brax's inference
  function. The mesh, the evaluation (TASK_SPEC's on a `SeaEnv`: `config.eval_episodes`
  episodes from `config.eval_seed`) and the host views are `base.build_trainer`'s.

  Args:
    config: the run's settings.
    env: an unbatched Brax env with actions in [-1, 1] (a `SeaEnv`); batching, time limit and
      auto-reset happen here.
    eval_env: the env to evaluate on; default `loop.full_length_env(env)`.

  Returns:
    The trainer.

  Raises:
    ValueError: `num_envs` does not divide by the devices times `num_minibatches`, or see
      `base.make_layout`.
  """
  layout = base.make_layout(config, env, eval_env)
  if config.num_envs % (layout.num_devices * config.num_minibatches):
    raise ValueError(f"num_envs: got {config.num_envs}, must be divisible by the "
                     f"{layout.num_devices} devices times num_minibatches "
                     f"({config.num_minibatches})")
  local_envs = layout.local(config.num_envs)
  episode_length = layout.episode_length

  train_env = wrappers.ScopedEnv(wrappers.wrap_for_training(
      env, episode_length=episode_length, action_repeat=config.action_repeat), profiling.ENV)
  nets = make_networks(config, env.observation_size, env.action_size)
  inference_fn = ppo_networks.make_inference_fn(nets)
  optimizer = make_optimizer(config)
  loss_settings = dict(ppo_network=nets, normalize_advantage=config.normalize_advantage)
  kl_penalty = config.objective == "kl_penalty"

  def loss_fn(p, n, d, r, beta, hparams):  # the weights are the state's (`TrainState.hparams`)
    weights = {_LOSS_NAMES[k]: v for k, v in hparams.items()}
    if kl_penalty:
      return kl_penalty_loss(p, n, d, r, beta, **loss_settings, **weights)
    return ppo_losses.compute_ppo_loss(p, n, d, r, **loss_settings, **weights)  # beta unused

  loss_and_pgrad = gradients.loss_and_pgrad(loss_fn, pmap_axis_name=AXIS, has_aux=True)
  adaptive_kl = config.learning_rate_schedule == "adaptive_kl"

  # ---------------------------------------------------------------- init (per device)
  def local_init(rng):
    k_policy, k_value, k_env, k_stagger, k_run = jax.random.split(rng, 5)
    params = ppo_losses.PPONetworkParams(policy=nets.policy_network.init(k_policy),
                                         value=nets.value_network.init(k_value))
    env_state = train_env.reset(jax.random.split(base.device_rng(k_env), local_envs))
    if config.stagger_episodes:
      env_state = stagger(env_state, base.device_rng(k_stagger), episode_length,
                          config.action_repeat)
    normalizer = running_statistics.init_state(jnp.zeros((env.observation_size,), jnp.float32))
    return TrainState(params=params, opt_state=optimizer.init(params), normalizer=normalizer,
                      env_state=env_state, rng=k_run,
                      kl_beta=jnp.asarray(config.kl_beta, jnp.float32),
                      hparams={k: jnp.asarray(getattr(config, k), jnp.float32)
                               for k in _LOSS_NAMES},
                      iterations=jnp.zeros((), jnp.int32))

  # ---------------------------------------------------------------- one SGD pass
  def sgd_pass(carry, rng, data, normalizer, beta, hparams):
    opt_state, params = carry
    k_perm, k_loss = jax.random.split(rng)

    def minibatch_step(carry, inputs):
      opt_state, params = carry
      minibatch, key = inputs
      (_, metrics), grads = loss_and_pgrad(params, normalizer, minibatch, key, beta,
                                           hparams)  # pmean'd
      if adaptive_kl:
        kl_mean = jax.lax.pmean(metrics["kl_mean"], AXIS)
        opt_state, metrics["learning_rate"] = ppo_optimizer.adaptive_kl_learning_rate(
            opt_state, kl_mean, config.desired_kl)
      updates, opt_state = optimizer.update(grads, opt_state, params)
      return (opt_state, optax.apply_updates(params, updates)), metrics

    # Shuffle whole trajectories ([B, T] -> [num_minibatches, B / num_minibatches, T]).
    # One permutation for every leaf: `jax.random.permutation(k_perm, x)` of an array of rank
    # >= 2 is `x` taken at `permutation(k_perm, len(x))`, but per leaf XLA compiled the shuffle
    # (its Threefry loops and sort) once per leaf; bitwise the same.
    perm = jax.random.permutation(k_perm, jax.tree.leaves(data)[0].shape[0])
    shuffled = jax.tree.map(
        lambda x: jnp.take(x, perm, axis=0, unique_indices=True).reshape(
            (config.num_minibatches, -1) + x.shape[1:]), data)
    keys = jax.random.split(k_loss, config.num_minibatches)
    return jax.lax.scan(minibatch_step, (opt_state, params), (shuffled, keys))

  # ---------------------------------------------------------------- one training iteration
  def iteration(ts: TrainState, _) -> tuple[TrainState, dict[str, jax.Array]]:
    rng, k_unroll, k_sgd = jax.random.split(ts.rng, 3)
    policy = profiling.scoped(profiling.POLICY, inference_fn(
        (ts.normalizer, ts.params.policy), deterministic=False))
    env_state, data = acting.generate_unroll(
        train_env, ts.env_state, policy, base.device_rng(k_unroll), config.unroll_length,
        extra_fields=("truncation", "episode_metrics", "episode_done"))
    data = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), data)  # [T, B, ...] -> [B, T, ...]

    def update_normalizer(normalizer):
      if not config.normalize_observations:
        return normalizer
      return running_statistics.update(normalizer, data.observation, pmap_axis_name=AXIS)

    # As Brax: the statistics are updated before the SGD passes, except under the adaptive KL
    # schedule, where the rollout's action distributions must stay those of the old statistics.
    normalizer = ts.normalizer if adaptive_kl else update_normalizer(ts.normalizer)
    keys = jax.random.split(base.device_rng(k_sgd), config.num_updates_per_batch)
    with jax.named_scope(profiling.UPDATE):
      (opt_state, params), loss_metrics = jax.lax.scan(
          functools.partial(sgd_pass, data=data, normalizer=normalizer, beta=ts.kl_beta,
                            hparams=ts.hparams),
          (ts.opt_state, ts.params), keys)
    if adaptive_kl:
      normalizer = update_normalizer(normalizer)

    # Episodes that ended in this rollout: sums of their metrics, and their number.
    extras = data.extras["state_extras"]
    ended = extras["episode_done"]
    episode_sums = {k: jnp.sum(v * ended) for k, v in extras["episode_metrics"].items()}
    kl_beta = ts.kl_beta
    if kl_penalty:  # d: the KL after the update, the last pass's minibatches, over devices
      kl = jax.lax.pmean(jnp.mean(loss_metrics["kl_penalty"][-1]), AXIS)
      kl_beta = adapt_kl_beta(ts.kl_beta, kl, config.kl_target)
    loss_metrics = jax.tree.map(jnp.mean, loss_metrics)
    if kl_penalty:
      loss_metrics["kl_beta"] = kl_beta
    ts = ts.replace(params=params, opt_state=opt_state, normalizer=normalizer,
                    env_state=env_state, rng=rng, kl_beta=kl_beta,
                    iterations=ts.iterations + 1)
    return ts, {"loss": loss_metrics, "episodes": episode_sums,
                "num_episodes": jnp.sum(ended)}

  def local_chunk(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
    ts, m = jax.lax.scan(iteration, ts, None, length=config.iterations_per_chunk)
    metrics = loop.episode_metrics(m["num_episodes"], m["episodes"])
    metrics.update({f"train/{k}": jax.lax.pmean(jnp.mean(v), AXIS)
                    for k, v in m["loss"].items()})
    metrics["train/iterations"] = ts.iterations
    return ts, metrics

  def policy_params(ts: TrainState) -> PolicyParams:
    return PolicyParams(ts.normalizer, ts.params.policy, ts.params.value)

  return base.build_trainer(config, layout, base.Agent(
      init=local_init, chunk=local_chunk, state_specs=_state_specs(),
      make_policy=networks.make_brax_policy(inference_fn), policy_params=policy_params,
      steps=lambda ts: ts.iterations, env_steps_per_step=config.env_steps_per_iteration,
      hyperparams=HYPERPARAMS, set_hyperparams=set_hyperparams))


# --------------------------------------------------------------------------------------------
# Brax-shaped entry points.
# --------------------------------------------------------------------------------------------

ProgressFn = loop.ProgressFn


def train(config: PPOConfig, env: Env, rng: Optional[jax.Array] = None,
          progress_fn: Optional[ProgressFn] = None, eval_env: Optional[Env] = None
          ) -> tuple[Callable[..., Policy], PolicyParams, dict[str, float]]:
  """Trains PPO on `env` with this module's chunked loop (`base.train` over `make_trainer`);
  `params` are Brax's `(normalizer, policy, value)` (`PolicyParams`, numpy)."""
  return base.train(make_trainer, config, env, rng, progress_fn, eval_env)


def brax_kwargs(config: PPOConfig) -> dict[str, Any]:
  """The arguments of Brax's `ppo.train` that `config` sets (one rollout of `num_envs` envs per
  training step: `batch_size * num_minibatches == num_envs`)."""
  return dict(
      num_envs=config.num_envs, action_repeat=config.action_repeat,
      unroll_length=config.unroll_length, batch_size=config.num_envs // config.num_minibatches,
      num_minibatches=config.num_minibatches,
      num_updates_per_batch=config.num_updates_per_batch,
      learning_rate=config.learning_rate, max_grad_norm=config.max_grad_norm,
      learning_rate_schedule=config.learning_rate_schedule.upper(),
      desired_kl=config.desired_kl,
      entropy_cost=config.entropy_cost, discounting=config.discounting,
      gae_lambda=config.gae_lambda, clipping_epsilon=config.clipping_epsilon,
      vf_loss_coefficient=config.vf_loss_coefficient, reward_scaling=config.reward_scaling,
      normalize_advantage=config.normalize_advantage,
      normalize_observations=config.normalize_observations,
      network_factory=make_network_factory(config), seed=config.seed,
      max_devices_per_host=config.num_devices)


def train_brax(
    config: PPOConfig,
    env: Env,
    progress_fn: Optional[ProgressFn] = None,
    eval_env: Optional[Env] = None,
    **overrides: Any,
) -> tuple[Callable[..., Policy], tuple[Any, Any, Any], dict[str, float]]:
  """Trains with Brax's own loop, `brax.training.agents.ppo.train.train`, from `config`.

  Brax's evaluator is replaced by TASK_SPEC's (`sea_jax.envs.evaluation.evaluate` on the full-length
  task env, from Brax's `policy_params_fn` hook), so its metrics read like `train`'s. Brax's loop
  evaluates `num_evals` times, at steps it chooses from `num_timesteps`; here `num_evals` is the
  number of chunks `train` would evaluate after. `stop_success_rate` is not supported (Brax's
  loop has no early stop), nor is `stagger_episodes` (Brax resets all envs together), and the run
  cannot be resumed (Brax restores parameters only).

  Args:
    config: the run's settings.
    env: an unbatched Brax env (a `SeaEnv`); wrapped by `sea_jax.envs.wrappers.wrap_for_training`.
    progress_fn: `progress_fn(env_steps, metrics)` after every evaluation, metrics as floats:
      `eval/...` (TASK_SPEC's), Brax's `training/...`, `walltime`.
    eval_env: the `SeaEnv` to evaluate on (default: `env` at the task's full episode length).
    **overrides: further keyword arguments for Brax's `ppo.train` (they win over `config`).

  Returns:
    Brax's `(make_policy, params, metrics)`, params `(normalizer, policy, value)`.
  """
  from brax.training.agents.ppo import train as brax_ppo  # heavy; only this entry point needs it

  if config.objective != "clipped":
    raise ValueError(f"objective: got {config.objective!r}; Brax's ppo.train has only the "
                     "'clipped' objective (train() runs both)")

  start = time.monotonic()
  eval_env = eval_env or loop.full_length_env(env)
  nets_for_eval = make_networks(config, env.observation_size, env.action_size)
  policy_of = networks.make_brax_policy(ppo_networks.make_inference_fn(nets_for_eval))
  evaluate_jit = jax.jit(loop.task_spec_evaluation(eval_env, policy_of, config.eval_episodes,
                                                   config.eval_seed))
  latest: dict[str, Any] = {}
  history: list[dict[str, float]] = []

  def on_params(step, make_policy, params):  # Brax calls this first, with the parameters ...
    del make_policy
    latest["params"] = params

  def on_progress(step, training_metrics):  # ... then this, with its training metrics
    metrics = {k: float(v) for k, v in parallel.to_host(evaluate_jit(latest["params"])).items()}
    metrics.update({k: float(v) for k, v in training_metrics.items()})
    metrics["walltime"] = time.monotonic() - start
    history.append(metrics)
    if progress_fn is not None:
      progress_fn(int(step), metrics)

  num_chunks = max(1, math.ceil(config.num_timesteps / config.env_steps_per_chunk))
  num_evals = (num_chunks // config.eval_every if config.eval_every else 1) + 1
  kwargs = dict(
      environment=env, num_timesteps=config.num_timesteps,
      episode_length=config.episode_length or env.episode_length,
      wrap_env_fn=wrappers.wrap_for_training, num_evals=num_evals, run_evals=False,
      progress_fn=on_progress, policy_params_fn=on_params, **brax_kwargs(config))
  kwargs.update(overrides)
  make_policy, params, _ = brax_ppo.train(**kwargs)
  return make_policy, params, history[-1] if history else {}
