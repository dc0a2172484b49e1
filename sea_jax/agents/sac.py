"""SAC (Haarnoja et al. 2018) on the SEA env: Brax's own SAC math in a chunked, resumable loop.

The off-policy baseline beside `sea_jax.agents.ddpg` (DDPG, TD3). The losses (temperature,
twin-critic soft TD and actor losses, `brax.training.agents.sac.losses.make_losses`), networks
and inference function (`...sac.networks`), env stepping (`brax.training.acting.actor_step`),
observation statistics (`brax.training.acme.running_statistics`) and gradient steps
(`brax.training.gradients.gradient_update_fn`) are Brax's; the replay buffer is sea_jax's ring
buffer (`sea_jax.agents.replay`, O(batch) inserts); only the loop is written here, so that a run is
one `TrainState` pytree that a CLI can checkpoint and resume exactly (Brax's `sac.train` restores
the policy only). `train_brax` runs Brax's own `sac.train` with the same config.

One training step (Brax's `training_step`):

    a ~ pi(.|s) in all num_envs envs; step them (auto-reset); store the transitions
    update the observation statistics (psum over devices)
    once the buffers hold min_replay_size transitions, repeat grad_updates_per_step times:
      sample a minibatch from each device's buffer
      Adam step on the temperature loss (log alpha), then on the critics with the old alpha,
      then on the actor against the old critics (Brax's order); gradients pmean'd over devices
      soft target update Q' <- tau Q + (1 - tau) Q'

Before learning starts the replay is filled by the initial (random) policy, as Brax's prefill.
Time limits are truncations (Brax's episode wrapper with sea_jax's fresh auto-reset): Brax's
critic loss masks the truncated transition, whose next observation is the reset one.

Data parallel as `sea_jax.agents.ppo` (`sea_jax.agents.parallel`: a global `TrainState` on a
1-D device mesh, `shard_map` with Brax's pmap semantics): envs and replay buffers are sharded,
the rest replicated.
Evaluation is TASK_SPEC's (`sea_jax.envs.evaluation.evaluate` on the full-length task env,
`sea_jax.agents.base.build_trainer`).

Public API:
  `SACConfig`: settings.
  `make_trainer(config, env, eval_env) -> Trainer(init, chunk, evaluate, make_policy, ...)`.
  `train(config, env, rng, progress_fn, eval_env) -> (make_policy, params, metrics)`.
  `train_brax(config, env, progress_fn, eval_env)`: the same through Brax's `sac.train`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env
from brax.envs.base import State as EnvState
from brax.training import acting
from brax.training import gradients
from brax.training import types as brax_types
from brax.training.acme import running_statistics
from brax.training.agents.sac import losses as sac_losses
from brax.training.agents.sac import networks as sac_networks
from flax import struct
from jax.sharding import PartitionSpec as P

from sea_jax.envs import wrappers
from sea_jax.sim import validate
from sea_jax.agents import base
from sea_jax.agents import loop
from sea_jax.agents import networks
from sea_jax.agents import parallel
from sea_jax.agents import profiling
from sea_jax.agents import replay

Params = Any
AXIS = parallel.AXIS
ProgressFn = loop.ProgressFn


TORQUE_MODE_TARGET_ENTROPY = 0.0
"""The default `target_entropy` on a `SeaEnv` in torque mode; it learned `seed` (solved in
100-167 s, median 128 s, over training seeds 0-2). The position-mode default, `-action_size`,
lets a torque policy settle early near the start pose (0% and final errors of 1-3 rad after 25 M
env steps): torque commands need more exploration than link-angle references, where a target of 0
plateaued at about 70% success on `reach`."""


def default_target_entropy(env: Env) -> float:
  """`target_entropy` when the config leaves it None: `TORQUE_MODE_TARGET_ENTROPY` on a `SeaEnv`
  in torque mode, otherwise the SAC paper's `-action_size`."""
  if getattr(getattr(env, "config", None), "action_mode", None) == "torque":
    return TORQUE_MODE_TARGET_ENTROPY
  return -float(env.action_size)


@dataclasses.dataclass(frozen=True)
class SACConfig(base.OffPolicyConfig):
  """Settings of a SAC run, validated on construction (the run and replay settings:
  `base.OffPolicyConfig`).

  The defaults learn TASK_SPEC's `reach` in position mode and `seed` in torque mode on 2 CPU
  cores (`benchmarks/time_to_solve.py` over training seeds 0-2: README, "Time to solve").
  They are DDPG's `SEA_SETTINGS` where the two share a meaning: each action is held for 5
  control steps (`action_repeat=5`, 20 Hz decisions), 128 envs, 2 gradient steps per vectorized
  step (one per 320 env steps), a discount of 0.95 per transition (about a second), 128-unit
  networks, the step size 3e-3 (`learning_rate`, as DDPG's two), and the SAC paper's target
  entropy `-action_size` (Brax's `-0.5 * action_size` keeps the policy too wide for the success
  test's 0.05 rad). The previous defaults (64 envs, `action_repeat=10`, 8 gradient steps
  per vectorized step, Brax's target entropy) reached about 60% on `reach` in 5 minutes. In
  torque mode the target entropy is 0 by default (`default_target_entropy`).

  Env-step counts count single-env control steps (one vectorized step of `num_envs` envs with
  `action_repeat` is `num_envs * action_repeat` env steps). `num_envs`, `batch_size` and
  `replay_size` are totals over all devices and must divide by the number of devices.
  """

  num_timesteps: int = 20_000_000
  num_envs: int = 128
  action_repeat: int = 5
  """Control steps each action is held for (Brax's `EpisodeWrapper`): a transition spans 0.05 s,
  long enough for a link-angle reference to show in the return (see `sea_jax.agents.ppo`)."""
  eval_every: int = 4
  steps_per_chunk: int = 100
  grad_updates_per_step: int = 2
  replay_size: int = 500_000
  min_replay_size: int = 8_192
  """Transitions collected (by the initial policy) before the first gradient step."""
  learning_rate: float = 3e-3
  """Adam step size of the actor and the critics (Brax's `learning_rate`). 3e-3 since session 22
  (was 1e-3, DDPG's): `reach` solved after 3.2 M env steps instead of 4.5 M (medians over seeds
  0-2), `seed` after 10.6 M instead of 13.1 M (README, "Time to solve")."""
  alpha_learning_rate: float = 3e-4
  """Adam step size of the temperature's log (fixed at 3e-4 in Brax's `sac.train`)."""
  discounting: float = 0.95
  """Discount factor gamma per transition (per `action_repeat` control steps), in [0, 1)."""
  target_entropy: Optional[float] = None
  """Entropy the temperature is tuned toward, nats; None: `default_target_entropy(env)`, the SAC
  paper's `-action_size` (-3 here), or `TORQUE_MODE_TARGET_ENTROPY` (0) on a `SeaEnv` in torque
  mode (Brax's `sac.train` uses `-0.5 * action_size`)."""
  tau: float = 0.01
  """Target-critic soft-update rate (Q' <- tau Q + (1 - tau) Q'), in (0, 1]."""
  reward_scaling: float = 1.0
  """Factor on rewards in the critic target."""
  normalize_observations: bool = True
  """Normalize observations by running mean and std (Welford, over all envs and devices)."""
  hidden_sizes: tuple[int, ...] = (128, 128)
  """Hidden layer widths of the policy and of each of the two critics."""
  activation: str = "relu"
  """Hidden activation: relu, elu, swish or tanh."""

  def __post_init__(self):
    super().__post_init__()
    validate.integer("min_replay_size", self.min_replay_size, low=0)
    for name in ("learning_rate", "alpha_learning_rate", "reward_scaling"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    validate.real("discounting", self.discounting, low=0, high=1, high_open=True)
    validate.real("tau", self.tau, low=0, high=1, low_open=True)
    validate.real("target_entropy", self.target_entropy, optional=True)
    if self.replay_size < max(self.batch_size, self.num_envs, self.min_replay_size):
      raise ValueError(f"replay_size: got {self.replay_size}, must be >= batch_size, num_envs "
                       f"and min_replay_size ({self.batch_size}, {self.num_envs}, "
                       f"{self.min_replay_size})")
    validate.choice("activation", self.activation, tuple(networks.ACTIVATIONS))
    validate.sizes("hidden_sizes", self.hidden_sizes)


# --------------------------------------------------------------------------------------------
# State.
# --------------------------------------------------------------------------------------------


class PolicyParams(NamedTuple):
  """Brax's SAC inference parameters `(normalizer, policy)`, as `sac.train` returns them."""

  normalizer: running_statistics.RunningStatisticsState
  policy: Params


@struct.dataclass
class TrainState:
  """Everything a SAC run carries from step to step; a global pytree over the device mesh.

  Sharded along the mesh: `env_state` (`[num_envs]`) and `replay.data`
  (`[num_devices * capacity]`). Replicated: the rest.

  Attributes:
    policy_params: the actor.
    q_params: the two critics.
    target_q_params: the target critics.
    log_alpha: `[]` log of the entropy temperature alpha.
    policy_opt_state, q_opt_state, alpha_opt_state: Adam states.
    normalizer: running observation statistics.
    replay: the replay buffers (Brax `Transition`s), one per device.
    env_state: `[num_envs]` wrapped env state.
    rng: `[2]` key of the run.
    steps: `[]` int32 vectorized env steps done (env steps: times `config.env_steps_per_step`).
    grad_steps: `[]` int32 gradient steps done.
  """

  policy_params: Params
  q_params: Params
  target_q_params: Params
  log_alpha: jax.Array
  policy_opt_state: optax.OptState
  q_opt_state: optax.OptState
  alpha_opt_state: optax.OptState
  normalizer: running_statistics.RunningStatisticsState
  replay: replay.ReplayState
  env_state: EnvState
  rng: jax.Array
  steps: jax.Array
  grad_steps: jax.Array


def _state_specs() -> TrainState:
  rep, shard = P(), P(AXIS)
  return TrainState(
      policy_params=rep, q_params=rep, target_q_params=rep, log_alpha=rep,
      policy_opt_state=rep, q_opt_state=rep, alpha_opt_state=rep, normalizer=rep,
      replay=replay.ReplayState(data=shard, position=rep, size=rep), env_state=shard, rng=rep,
      steps=rep, grad_steps=rep)


def make_networks(config: SACConfig, obs_size: int, action_size: int
                  ) -> sac_networks.SACNetworks:
  """Brax's SAC networks (`make_sac_networks`) with the config's sizes."""
  normalize = (running_statistics.normalize if config.normalize_observations
               else brax_types.identity_observation_preprocessor)
  return sac_networks.make_sac_networks(
      obs_size, action_size, preprocess_observations_fn=normalize,
      hidden_layer_sizes=config.hidden_sizes,
      activation=networks.ACTIVATIONS[config.activation])


# --------------------------------------------------------------------------------------------
# The trainer.
# --------------------------------------------------------------------------------------------

Policy = loop.Policy
Trainer = loop.Trainer


def make_trainer(config: SACConfig, env: Env, eval_env: Optional[Env] = None) -> Trainer:
  """Builds the pure functions of a SAC run on `env` (see `sea_jax.agents.loop.Trainer`).

  `chunk` runs `steps_per_chunk` env steps with their gradient steps; `make_policy` is Brax's
  inference function. The mesh, the evaluation (TASK_SPEC's on a `SeaEnv`:
  `config.eval_episodes` episodes from `config.eval_seed`) and the host views are
  `base.build_trainer`'s.

  Args:
    config: the run's settings.
    env: an unbatched Brax env with actions in [-1, 1] (a `SeaEnv`).
    eval_env: the env to evaluate on; default `loop.full_length_env(env)`.

  Returns:
    The trainer.

  Raises:
    ValueError: see `base.make_layout`.
  """
  layout = base.make_layout(config, env, eval_env, per_device=base.OFF_POLICY_PER_DEVICE)
  num_devices = layout.num_devices
  local_envs = layout.local(config.num_envs)
  local_batch = layout.local(config.batch_size)
  train_env = wrappers.ScopedEnv(wrappers.wrap_for_training(
      env, episode_length=layout.episode_length, action_repeat=config.action_repeat),
      profiling.ENV)
  obs_size, action_size = env.observation_size, env.action_size
  nets = make_networks(config, obs_size, action_size)
  inference_fn = sac_networks.make_inference_fn(nets)
  buffer = replay.make_ring_buffer(layout.local(config.replay_size))
  policy_opt = optax.adam(config.learning_rate)
  q_opt = optax.adam(config.learning_rate)
  alpha_opt = optax.adam(config.alpha_learning_rate)
  # Brax's losses use `action_size` only for the target entropy, -0.5 * action_size.
  target_entropy = (default_target_entropy(env) if config.target_entropy is None
                    else config.target_entropy)
  entropy_size = -2.0 * target_entropy
  alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
      nets, reward_scaling=config.reward_scaling, discounting=config.discounting,
      action_size=entropy_size)
  alpha_update = gradients.gradient_update_fn(alpha_loss, alpha_opt, pmap_axis_name=AXIS)
  critic_update = gradients.gradient_update_fn(critic_loss, q_opt, pmap_axis_name=AXIS)
  actor_update = gradients.gradient_update_fn(actor_loss, policy_opt, pmap_axis_name=AXIS)

  # ---------------------------------------------------------------- init (per device)
  def local_init(rng):
    k_policy, k_q, k_env, k_run = jax.random.split(rng, 4)
    policy_params = nets.policy_network.init(k_policy)
    q_params = nets.q_network.init(k_q)
    log_alpha = jnp.zeros((), jnp.float32)
    zeros_obs = jnp.zeros((obs_size,), jnp.float32)
    example = brax_types.Transition(
        observation=zeros_obs, action=jnp.zeros((action_size,), jnp.float32),
        reward=jnp.zeros(()), discount=jnp.zeros(()), next_observation=zeros_obs,
        extras={"state_extras": {"truncation": jnp.zeros(())}, "policy_extras": {}})
    env_state = train_env.reset(jax.random.split(base.device_rng(k_env), local_envs))
    return TrainState(
        policy_params=policy_params, q_params=q_params, target_q_params=q_params,
        log_alpha=log_alpha, policy_opt_state=policy_opt.init(policy_params),
        q_opt_state=q_opt.init(q_params), alpha_opt_state=alpha_opt.init(log_alpha),
        normalizer=running_statistics.init_state(zeros_obs), replay=buffer.init(example),
        env_state=env_state, rng=k_run, steps=jnp.zeros((), jnp.int32),
        grad_steps=jnp.zeros((), jnp.int32))

  # ---------------------------------------------------------------- one gradient step
  def sgd_step(ts: TrainState, rng) -> tuple[TrainState, dict[str, jax.Array]]:
    k_sample, k_alpha, k_critic, k_actor = jax.random.split(base.device_rng(rng), 4)
    batch = buffer.sample(ts.replay, k_sample, local_batch)
    a_loss, log_alpha, alpha_opt_state = alpha_update(
        ts.log_alpha, ts.policy_params, ts.normalizer, batch, k_alpha,
        optimizer_state=ts.alpha_opt_state)
    alpha = jnp.exp(ts.log_alpha)  # the old temperature, as Brax
    c_loss, q_params, q_opt_state = critic_update(
        ts.q_params, ts.policy_params, ts.normalizer, ts.target_q_params, alpha, batch,
        k_critic, optimizer_state=ts.q_opt_state)
    p_loss, policy_params, policy_opt_state = actor_update(
        ts.policy_params, ts.normalizer, ts.q_params, alpha, batch, k_actor,
        optimizer_state=ts.policy_opt_state)
    target_q_params = optax.incremental_update(q_params, ts.target_q_params, config.tau)
    ts = ts.replace(policy_params=policy_params, q_params=q_params,
                    target_q_params=target_q_params, log_alpha=log_alpha,
                    policy_opt_state=policy_opt_state, q_opt_state=q_opt_state,
                    alpha_opt_state=alpha_opt_state, grad_steps=ts.grad_steps + 1)
    metrics = {"critic_loss": c_loss, "actor_loss": p_loss, "alpha_loss": a_loss,
               "alpha": jnp.exp(log_alpha)}
    return ts, jax.tree.map(lambda m: jax.lax.pmean(m, AXIS), metrics)

  learn_keys = ("critic_loss", "actor_loss", "alpha_loss", "alpha")
  learn = base.make_learn(sgd_step, config.grad_updates_per_step, learn_keys)

  # ---------------------------------------------------------------- one env step
  def train_step(ts: TrainState, _) -> tuple[TrainState, dict[str, jax.Array]]:
    rng, k_act, k_learn = jax.random.split(ts.rng, 3)
    policy = profiling.scoped(profiling.POLICY, inference_fn(
        (ts.normalizer, ts.policy_params), deterministic=False))
    env_state, transition = acting.actor_step(
        train_env, ts.env_state, policy, base.device_rng(k_act),
        extra_fields=("truncation", "episode_metrics", "episode_done"))
    extras = transition.extras["state_extras"]
    stored = transition._replace(extras={"state_extras": {"truncation": extras["truncation"]},
                                         "policy_extras": {}})
    normalizer = ts.normalizer
    if config.normalize_observations:
      normalizer = running_statistics.update(normalizer, transition.observation,
                                             pmap_axis_name=AXIS)
    ts = ts.replace(replay=buffer.insert(ts.replay, stored), normalizer=normalizer,
                    env_state=env_state, rng=rng, steps=ts.steps + 1)

    # Every device holds the same number of transitions, so this is the same on all of them.
    learning = ts.replay.size * num_devices >= config.min_replay_size
    ts, learn_metrics = learn(ts, k_learn, learning)
    ended = extras["episode_done"]
    metrics = {"episodes": {k: jnp.sum(v * ended) for k, v in extras["episode_metrics"].items()},
               "num_episodes": jnp.sum(ended), "learning": learning.astype(jnp.float32),
               **learn_metrics}
    return ts, metrics

  def local_chunk(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
    ts, m = jax.lax.scan(train_step, ts, None, length=config.steps_per_chunk)
    metrics = loop.episode_metrics(m["num_episodes"], m["episodes"])
    metrics.update(base.learning_means(m, learn_keys))
    metrics["train/grad_steps"] = ts.grad_steps
    metrics["train/replay_size"] = ts.replay.size * num_devices
    return ts, metrics

  return base.build_trainer(config, layout, base.Agent(
      init=local_init, chunk=local_chunk, state_specs=_state_specs(),
      make_policy=networks.make_brax_policy(inference_fn),
      policy_params=lambda ts: PolicyParams(ts.normalizer, ts.policy_params),
      steps=lambda ts: ts.steps, env_steps_per_step=config.env_steps_per_step))


def train(config: SACConfig, env: Env, rng: Optional[jax.Array] = None,
          progress_fn: Optional[ProgressFn] = None, eval_env: Optional[Env] = None
          ) -> tuple[Callable[..., Policy], PolicyParams, dict[str, float]]:
  """Trains SAC on `env` with this module's chunked loop (`base.train` over `make_trainer`);
  `params` are Brax's `(normalizer, policy)` (`PolicyParams`, numpy)."""
  return base.train(make_trainer, config, env, rng, progress_fn, eval_env)


def train_brax(
    config: SACConfig,
    env: Env,
    progress_fn: Optional[ProgressFn] = None,
    eval_env: Optional[Env] = None,
    **overrides: Any,
) -> tuple[Callable[..., Policy], tuple[Any, Any], dict[str, float]]:
  """Trains with Brax's own loop, `brax.training.agents.sac.train.train`, from `config`.

  Brax's SAC has no hook for the parameters during training, so its own evaluator runs
  (deterministic, `config.eval_episodes` episodes of `eval_env`, wrapped like the training env
  and as long as a training episode): where training episodes have the task's full length,
  `eval/episode_success` is the success rate by TASK_SPEC's test, on episodes drawn from Brax's
  evaluation key instead of the fixed seed. The returned metrics add TASK_SPEC's
  evaluation of the final parameters (`eval/success_rate`, ...). Brax's SAC uses one learning
  rate for the actor and critics, 3e-4 for the temperature and its own target entropy
  (`alpha_learning_rate` and `target_entropy` are not passed); it cannot be resumed.

  Args:
    config: the run's settings (`num_evals` is derived from `eval_every`).
    env: an unbatched Brax env (a `SeaEnv`); wrapped by `sea_jax.envs.wrappers.wrap_for_training`.
    progress_fn: Brax's `progress_fn(env_steps, metrics)` after every evaluation.
    eval_env: the `SeaEnv` to evaluate on (default: `env` at the task's full episode length).
    **overrides: further keyword arguments for Brax's `sac.train` (they win over `config`).

  Returns:
    Brax's `(make_policy, params, metrics)`, params `(normalizer, policy)`.
  """
  from brax.training.agents.sac import train as brax_sac  # heavy; only this entry point needs it

  eval_env = eval_env or loop.full_length_env(env)
  num_chunks = max(1, -(-config.num_timesteps // config.env_steps_per_chunk))
  num_evals = (num_chunks // config.eval_every if config.eval_every else 1) + 1
  network_factory = functools.partial(
      sac_networks.make_sac_networks, hidden_layer_sizes=config.hidden_sizes,
      activation=networks.ACTIVATIONS[config.activation])
  kwargs = dict(
      environment=env, num_timesteps=config.num_timesteps,
      episode_length=config.episode_length or env.episode_length,
      wrap_env_fn=wrappers.wrap_for_training, action_repeat=config.action_repeat,
      num_envs=config.num_envs, num_eval_envs=config.eval_episodes,
      learning_rate=config.learning_rate, discounting=config.discounting, seed=config.seed,
      batch_size=config.batch_size, num_evals=num_evals,
      normalize_observations=config.normalize_observations,
      max_devices_per_host=config.num_devices, reward_scaling=config.reward_scaling,
      tau=config.tau, min_replay_size=config.min_replay_size,
      max_replay_size=config.replay_size, grad_updates_per_step=config.grad_updates_per_step,
      deterministic_eval=True, network_factory=network_factory, eval_env=eval_env,
      progress_fn=progress_fn or (lambda *args: None))
  kwargs.update(overrides)
  make_policy, params, metrics = brax_sac.train(**kwargs)
  nets = make_networks(config, env.observation_size, env.action_size)
  inference_fn = sac_networks.make_inference_fn(nets)
  final = jax.jit(loop.task_spec_evaluation(eval_env, inference_fn, config.eval_episodes,
                                            config.eval_seed))(params)
  metrics = {k: float(v) for k, v in metrics.items()}
  metrics.update({k: float(v) for k, v in parallel.to_host(final).items()})
  return make_policy, params, metrics
