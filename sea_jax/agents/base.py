"""The one agent skeleton: run settings every agent shares, and the builder of its `Trainer`.

An agent module (`ppo`, `sac`, `ddpg`) holds only its config (a subclass of `RunConfig`), its
losses, its `TrainState`, its per-device update and its policy. What every agent does the same
way lives here, once:

- `RunConfig`: the fields every agent has, under the same names (Brax's where Brax has them),
  validated once: `num_timesteps`, `num_envs`, `episode_length`, `action_repeat`, `seed`,
  `eval_every`, `eval_episodes`, `eval_seed`, `stop_success_rate`, `num_devices`.
- `make_layout(config, env, eval_env, per_device)`: the device mesh (`parallel.make_mesh`), the
  per-device split of the global sizes, the training episode length and the evaluation env.
- `SHORT_EPISODES`, `short_episodes(task)`: the training time limit (and the unobserved time)
  that `sea-jax train` and the time-to-solve table train a task's learners with.
- `check_stepping(config, layout, capacity)`: the replay capacity and action repeat of an agent
  that steps and resets its envs itself (DDPG/TD3, demo-dpg).
- `device_rng(rng)`: inside the per-device code, a key of this device's own.
- `build_trainer(config, layout, agent)`: the `loop.Trainer` from an agent's per-device functions:
  `shard_map` of its init and chunk over the mesh from its partition specs, TASK_SPEC's
  evaluation on a `SeaEnv` (`loop.task_spec_evaluation`; `generic_evaluation` for any other Brax
  env, such as the probe envs of the tests), `policy_params` and `env_steps` on the host.
- `train(make_trainer, config, env, rng, progress_fn, eval_env)`: Brax's `train` shape over the one
  host loop (`loop.run_chunks`); each agent's `train` is this with its own `make_trainer`.

Off-policy agents (SAC, DDPG, TD3) share `OffPolicyConfig` (steps per chunk, gradient steps per
env step, batch and replay sizes), `make_learn` (the gradient steps once learning has started)
and `learning_means` (their metrics over a chunk).

Public API:
  `RunConfig`, `OffPolicyConfig`, `SHORT_EPISODES`, `short_episodes`, `Layout`, `make_layout`,
  `check_stepping`, `device_rng`, `Agent`, `build_trainer`, `generic_evaluation`, `Repeated`,
  `repeat_step`, `make_learn`, `learning_means`, `train`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import types
import warnings
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from brax.envs.base import State as EnvState
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation
from sea_jax.sim import validate
from sea_jax.agents import loop
from sea_jax.agents import parallel
from sea_jax.agents import profiling

AXIS = parallel.AXIS
Policy = loop.Policy
ProgressFn = loop.ProgressFn


@dataclasses.dataclass(frozen=True)
class RunConfig:
  """The settings every agent's config has, validated on construction.

  Agents subclass it (changing defaults where theirs differ) and call
  `super().__post_init__()` first in their own `__post_init__`. Env-step counts count
  single-env control steps (Brax's convention: one vectorized step of `num_envs` envs with
  `action_repeat` is `num_envs * action_repeat` env steps). `num_envs` is a total over all
  devices and must divide by the number of devices.
  """

  num_timesteps: int = 1_000_000
  """Env steps to train for (rounded up to whole chunks); `train` may stop earlier, see
  `stop_success_rate`."""
  num_envs: int = 64
  """Envs stepped in parallel (over all devices)."""
  episode_length: Optional[int] = None
  """Training time limit in env steps, marked as truncation; None: the env's `episode_length`.
  Evaluation runs the eval env's own episodes (on a `SeaEnv`, the task's full length)."""
  action_repeat: int = 1
  """Control steps each action is held for in training (the rewards of the held steps summed)."""
  seed: int = 0
  """Seed of the run when `train` gets no `rng`: initial parameters, envs, noise, sampling."""
  eval_every: int = 1
  """Evaluate before training (the untrained policy), after every this many chunks and after
  the last one; 0: only after the last."""
  eval_episodes: int = evaluation.EVAL_EPISODES
  """Episodes per evaluation (TASK_SPEC: 256)."""
  eval_seed: int = evaluation.EVAL_SEED
  """Seed of the evaluation episodes (TASK_SPEC's fixed seed), the same at every evaluation."""
  eval_screen: int = 0
  """Screened evaluations (`loop.task_spec_evaluation`'s `screen`): run this many of the
  `eval_episodes` first and the rest only if their success rate reaches
  `evaluation.screen_threshold` of `stop_success_rate` (TASK_SPEC's 0.9 where that is None);
  0: every evaluation runs all `eval_episodes`. A divisor of `eval_episodes` below it (the
  episodes run in blocks of this many). A screened-out evaluation reports its screen's episodes
  (`eval/episodes`, `eval/screened_out`)."""
  stop_success_rate: Optional[float] = None
  """`train` stops after the first evaluation whose success rate (`eval/episode_success`) is
  >= this (TASK_SPEC's solve criterion is 0.9); None: never."""
  num_devices: Optional[int] = None
  """Devices to train on: None uses all of `jax.devices()` (every process's, under
  `jax.distributed`); otherwise the first `num_devices` (single process only)."""

  def __post_init__(self):
    for name in ("num_timesteps", "num_envs", "action_repeat", "eval_episodes"):
      validate.integer(name, getattr(self, name), low=1)
    for name in ("seed", "eval_seed", "eval_every"):
      validate.integer(name, getattr(self, name), low=0)
    validate.integer("eval_screen", self.eval_screen, low=0, high=self.eval_episodes - 1)
    if self.eval_screen and self.eval_episodes % self.eval_screen:
      raise ValueError(f"eval_screen: got {self.eval_screen}, must divide eval_episodes "
                       f"({self.eval_episodes}) or be 0")
    for name in ("episode_length", "num_devices"):
      validate.integer(name, getattr(self, name), low=1, optional=True)
    validate.real("stop_success_rate", self.stop_success_rate, low=0, high=1, optional=True)

  @property
  def env_steps_per_chunk(self) -> int:
    """Env steps of one compiled chunk (all envs, all devices); each agent defines it."""
    raise NotImplementedError(f"{type(self).__name__} defines no env_steps_per_chunk")


def screen_target(config: RunConfig) -> float:
  """The success rate a screened evaluation is held to (`RunConfig.eval_screen`): the run's
  `stop_success_rate`, or TASK_SPEC's solve rate where the run has none."""
  stop = config.stop_success_rate
  return evaluation.SOLVE_RATE if stop is None else float(stop)


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig(RunConfig):
  """`RunConfig` plus the settings every off-policy agent (SAC, DDPG, TD3) has: a replay buffer
  and gradient steps after each vectorized env step.

  `batch_size` and `replay_size` are totals over all devices and must divide by the number of
  devices (`OFF_POLICY_PER_DEVICE`).
  """

  steps_per_chunk: int = 500
  """Vectorized env steps (each `action_repeat` env steps of all envs) per compiled chunk;
  control returns to the host between chunks."""
  grad_updates_per_step: int = 1
  """Gradient steps after each vectorized env step (of `num_envs` transitions)."""
  batch_size: int = 256
  """Minibatch size of a gradient step (over all devices)."""
  replay_size: int = 1_000_000
  """Replay buffer capacity in transitions (over all devices)."""

  def __post_init__(self):
    super().__post_init__()
    for name in ("steps_per_chunk", "grad_updates_per_step", "batch_size", "replay_size"):
      validate.integer(name, getattr(self, name), low=1)
    if self.replay_size < self.batch_size:
      raise ValueError(f"replay_size: got {self.replay_size}, must be >= batch_size "
                       f"({self.batch_size})")

  @property
  def env_steps_per_step(self) -> int:
    """Env steps of one vectorized step (all envs, all devices)."""
    return self.num_envs * self.action_repeat

  @property
  def env_steps_per_chunk(self) -> int:
    """Env steps of one chunk."""
    return self.env_steps_per_step * self.steps_per_chunk


OFF_POLICY_PER_DEVICE = ("batch_size", "replay_size")
"""The `OffPolicyConfig` sizes that are split over devices (`make_layout`'s `per_device`)."""


def make_learn(update: Callable[[Any, jax.Array], tuple[Any, dict[str, jax.Array]]],
               num_updates: int, metric_keys: Sequence[str]
               ) -> Callable[[Any, jax.Array, jax.Array], tuple[Any, dict[str, jax.Array]]]:
  """An off-policy agent's gradient steps after an env step, once learning has started.

  Args:
    update: `update(state, rng) -> (state, metrics)`, one gradient step (per device); its
      metrics are the scalars named `metric_keys`.
    num_updates: gradient steps per call (`grad_updates_per_step`).
    metric_keys: the names of `update`'s metrics.

  Returns:
    `learn(state, rng, learning) -> (state, metrics)`: where `learning` (a `[]` bool),
    `num_updates` updates in a `lax.scan` over `split(rng, num_updates)` and their metrics'
    means; otherwise the state unchanged and zeros.
  """
  @functools.partial(profiling.scoped, profiling.UPDATE)
  def run(state, rng):
    state, metrics = jax.lax.scan(update, state, jax.random.split(rng, num_updates))
    return state, jax.tree.map(jnp.mean, metrics)

  def skip(state, rng):
    del rng
    return state, {k: jnp.zeros(()) for k in metric_keys}

  def learn(state, rng, learning):
    return jax.lax.cond(learning, run, skip, state, rng)

  return learn


def learning_means(metrics: dict[str, jax.Array], metric_keys: Sequence[str]
                   ) -> dict[str, jax.Array]:
  """`train/<k>`: the mean of `metrics[k]` (`[steps]`, from `make_learn`) over a chunk's steps
  that learned (`metrics['learning']`, `[steps]` of 0 or 1), 0 where none did."""
  learning = metrics["learning"]
  return {f"train/{k}": jnp.sum(metrics[k] * learning) / jnp.maximum(jnp.sum(learning), 1.0)
          for k in metric_keys}


# --------------------------------------------------------------------------------------------
# The layout: devices, per-device sizes, episode lengths.
# --------------------------------------------------------------------------------------------


class Layout(NamedTuple):
  """Where a run's arrays live and how long its episodes are (see `make_layout`).

  Attributes:
    mesh: the 1-D device mesh (`parallel.make_mesh`).
    num_devices: devices on the mesh.
    episode_length: the training time limit in env steps (the config's or the env's).
    eval_env: the env evaluations run on.
  """

  mesh: Mesh
  num_devices: int
  episode_length: int
  eval_env: Env

  def local(self, total: int) -> int:
    """This device's share of a global size that `make_layout` checked divides."""
    return total // self.num_devices


def make_layout(config: RunConfig, env: Env, eval_env: Optional[Env] = None,
                per_device: Sequence[str] = ()) -> Layout:
  """The mesh, the checked per-device split, the training episode length and the eval env.

  Args:
    config: the run's settings.
    env: the unbatched training env.
    eval_env: the env to evaluate on; default `loop.full_length_env(env)` (a `SeaEnv` at its
      task's full episode length, any other env itself).
    per_device: config fields besides `num_envs` that are global totals split over devices
      (e.g. `batch_size`, `replay_size`).

  Raises:
    ValueError: `num_devices` is more than there are; a split size does not divide by the
      number of devices; `episode_length` is None and the env has no integer `episode_length`.
  """
  mesh = parallel.make_mesh(config.num_devices)
  num_devices = mesh.devices.size
  for name in ("num_envs", *per_device):
    if getattr(config, name) % num_devices:
      raise ValueError(f"{name}: got {getattr(config, name)}, must be divisible by the "
                       f"{num_devices} devices")
  episode_length = config.episode_length or getattr(env, "episode_length", None)
  if not isinstance(episode_length, int) or isinstance(episode_length, bool) or episode_length < 1:
    raise ValueError(f"episode_length: got None and the env has no integer `episode_length`; "
                     f"set {type(config).__name__}.episode_length")
  eval_env = eval_env or loop.full_length_env(env)
  warn_time_observed(config.episode_length, eval_env)
  return Layout(mesh=mesh, num_devices=num_devices, episode_length=episode_length,
                eval_env=eval_env)


SHORT_EPISODES: Mapping[str, int] = types.MappingProxyType({"seed": 360})
"""Training time limits (env steps) of the tasks whose learners train on shorter episodes than
TASK_SPEC's evaluation runs: `seed` on 360 of its 700 control steps (about half, and a multiple of
every usual `action_repeat`: 1-6, 8, 10, 12, 15, 20). Its start is always the same, so
half-length episodes show a learner twice the swing-ups per env step and half the holding;
measured over training seeds 0-2 (sessions 25-26; README, "Shorter training episodes"), DDPG,
TD3, SAC and PPO solve `seed` after about 0.6x the env steps of the full episodes. Not on
`reach` (random starts and goals already vary every episode: PPO needed 0.87x, SAC and DDPG
more). The evaluation keeps the task's episodes, the 256 of them and the success test."""


def short_episodes(task: str) -> tuple[dict[str, Any], dict[str, Any]]:
  """`(env fields, agent fields)` of the shorter training episodes of `task` (`SHORT_EPISODES`):
  the agent's `episode_length`, and `observe_time=False` for the env, since a policy trained on
  the first half of the episodes with the elapsed fraction `t / T` observed never sees the
  fractions of the second half that every evaluation reaches (`warn_time_observed`). `({}, {})`
  for a task that trains on its full episodes. `sea-jax train` starts PPO, SAC, DDPG and TD3 from
  them (`registry.task_defaults(algo, task)`), as the time-to-solve benchmark does."""
  length = SHORT_EPISODES.get(task)
  if length is None:
    return {}, {}
  return {"observe_time": False}, {"episode_length": length}


def warn_time_observed(episode_length: Optional[int], eval_env: Env) -> None:
  """Warns where a training time limit (`RunConfig.episode_length`) differs from the episodes
  of an eval env that observes the elapsed fraction `t / T` (`EnvConfig.observe_time`): the
  policy would meet fractions in evaluation that it never trained on (session 25: PPO on `reach`
  with 200-step training episodes ended at 2% success after 23 M env steps, where the task's
  500-step episodes solve it after about 5 M; README, "Shorter training episodes")."""
  env_config = getattr(eval_env, "config", None)
  eval_length = getattr(eval_env, "episode_length", None)
  if (episode_length is None or not getattr(env_config, "observe_time", False)
      or episode_length == eval_length):
    return
  warnings.warn(f"episode_length: {episode_length} training steps against the evaluation's "
                f"{eval_length}, whose observation holds the elapsed fraction t/T: the policy "
                "meets fractions in evaluation it never trained on; EnvConfig(observe_time=False) "
                "(sea-jax train --env.no-observe-time) holds it at 0",
                stacklevel=3)


def check_stepping(config: OffPolicyConfig, layout: Layout, capacity: int) -> None:
  """The checks of an agent that steps, resets and stores its envs' transitions itself
  (`ddpg.step_envs`, as DDPG/TD3 and demo-dpg do).

  Args:
    config: the run's settings.
    layout: the run's layout.
    capacity: this device's replay capacity in transitions.

  Raises:
    ValueError: the capacity cannot hold one step of the device's envs; the training episode
      length is not a multiple of `action_repeat` (the time limit falls between decisions).
  """
  if capacity < layout.local(config.num_envs):
    raise ValueError(f"replay_size: got {config.replay_size}, must hold at least one step of "
                     f"all envs ({config.num_envs})")
  if layout.episode_length % config.action_repeat:
    raise ValueError(f"action_repeat: got {config.action_repeat}, the episode length "
                     f"{layout.episode_length} must be a multiple of it")


def device_rng(rng: jax.Array) -> jax.Array:
  """Inside `shard_map`: `rng` folded with this device's index, so devices draw differently
  (envs, noise, minibatches) from one replicated key."""
  return jax.random.fold_in(rng, jax.lax.axis_index(AXIS))


# --------------------------------------------------------------------------------------------
# The generic evaluation (any Brax env).
# --------------------------------------------------------------------------------------------


class Repeated(NamedTuple):
  """What `repeat_step` returns (leading axis `[num_envs]`)."""

  env_state: EnvState  # after the last of the repeated steps
  reward: jax.Array  # sum of the rewards of the steps up to and including the first done
  metrics: dict[str, jax.Array]  # the env's metrics, summed the same way
  done: jax.Array  # bool: the env's `done` on one of the steps
  truncation: jax.Array  # bool: that `done` was marked `info['truncation']` (a time limit)


def repeat_step(env: Env, env_state: EnvState, action: jax.Array, action_repeat: int) -> Repeated:
  """Holds `action` for `action_repeat` steps of the vmapped unbatched `env`.

  As Brax's `EpisodeWrapper(action_repeat=...)`, the env keeps being stepped after a `done`
  inside the repeat; unlike it, rewards and metrics after the first `done` are not counted.

  Args:
    env: the unbatched Brax env.
    env_state: `[num_envs]` batched state.
    action: `[num_envs, action_size]`.
    action_repeat: steps to hold the action for (static).
  """
  def body(carry, _):
    state, alive, reward, metrics, truncation = carry
    nstate = jax.vmap(env.step)(state, action)
    reward = reward + alive * nstate.reward
    metrics = {k: metrics[k] + alive * v.astype(jnp.float32) for k, v in nstate.metrics.items()}
    done = (nstate.done > 0).astype(jnp.float32)
    if "truncation" in nstate.info:  # the env (or a wrapper) marks its time limit, Brax's way
      truncation = truncation + alive * done * (nstate.info["truncation"] > 0)
    return (nstate, alive * (1.0 - done), reward, metrics, truncation), None

  zeros = jnp.zeros(action.shape[:1])
  metrics = {k: zeros for k in env_state.metrics}
  carry = (env_state, jnp.ones_like(zeros), zeros, metrics, zeros)
  (nstate, alive, reward, metrics, truncation), _ = jax.lax.scan(
      body, carry, None, length=action_repeat)
  return Repeated(env_state=nstate, reward=reward, metrics=metrics, done=alive < 1,
                  truncation=truncation > 0)


def generic_evaluation(eval_env: Env, make_policy: Callable[..., Policy], num_episodes: int,
                       seed: int, episode_length: int, action_repeat: int
                       ) -> Callable[[Any], dict[str, jax.Array]]:
  """`evaluate_params(params) -> metrics` on any Brax env, Brax's evaluator's way.

  The deterministic `make_policy(params)` runs `num_episodes` episodes of `eval_env` (reset keys
  `split(PRNGKey(seed), num_episodes)`, the same at every call), each action held for
  `action_repeat` env steps, for `episode_length // action_repeat` decisions; an episode counts
  up to its first `done` (as Brax's `EvalWrapper`). Metrics: `eval/episode_reward` (mean return)
  and `eval/episode_<m>` (mean over episodes of the env metric `m` summed over the episode; an
  env whose `success` metric is set at its last step only thus reports its success rate as
  `eval/episode_success`).
  """
  num_decisions = max(episode_length // action_repeat, 1)

  def evaluate_params(params):
    policy = make_policy(params, deterministic=True)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_episodes)
    state = jax.vmap(eval_env.reset)(keys)

    def body(carry, t):
      state, active, sums = carry
      action, _ = policy(state.obs, jax.random.fold_in(keys[0], t))  # deterministic: unused
      out = repeat_step(eval_env, state, action, action_repeat)
      values = {**out.metrics, "reward": out.reward}
      sums = {k: sums[k] + values[k] * active for k in sums}
      active = active * (1.0 - out.done)
      return (out.env_state, active, sums), None

    sums = {k: jnp.zeros((num_episodes,)) for k in (*state.metrics, "reward")}
    active = jnp.ones((num_episodes,))
    (_, _, sums), _ = jax.lax.scan(body, (state, active, sums), jnp.arange(num_decisions))
    return {f"eval/episode_{k}": jnp.mean(v) for k, v in sums.items()}

  return evaluate_params


# --------------------------------------------------------------------------------------------
# The builder.
# --------------------------------------------------------------------------------------------


class Agent(NamedTuple):
  """An agent's own part of a `Trainer`: per-device functions and how to read its state.

  Attributes:
    init: `init(rng [2]) -> TrainState`, per device (inside `shard_map`; replicated `rng`).
    chunk: `chunk(state) -> (state, metrics)`, per device: one `lax.scan` of env steps and
      updates; metrics replicated scalars (reduced over `AXIS` by the agent).
    state_specs: partition specs of `TrainState` (a pytree prefix): what is sharded along `AXIS`.
    make_policy: `make_policy(params, deterministic=True) -> Policy`.
    policy_params: `policy_params(state) -> params`, traced (what `make_policy` takes).
    steps: `steps(state) -> []` int counter of the state (iterations, vectorized steps, ...).
    env_steps_per_step: env steps per unit of `steps` (computed on the host, in Python ints, so
      that large runs do not overflow int32).
    policy_env: `policy_env(env, params) -> env` where the policy acts in another env than the
      task's (`loop.Trainer.policy_env`); default the task's env itself.
    nominal: the controller the agent builds on, with nothing learned (`loop.Trainer.nominal`).
    hyperparams, set_hyperparams: the settings that are state (`loop.Trainer.hyperparams`).
  """

  init: Callable[[jax.Array], Any]
  chunk: Callable[[Any], tuple[Any, dict[str, jax.Array]]]
  state_specs: Any
  make_policy: Callable[..., Policy]
  policy_params: Callable[[Any], Any]
  steps: Callable[[Any], jax.Array]
  env_steps_per_step: int
  policy_env: Callable[[Env, Any], Env] = loop.same_env
  nominal: Optional[loop.Nominal] = None
  hyperparams: tuple[str, ...] = ()
  set_hyperparams: Optional[Callable[[Any, Any], Any]] = None


def build_trainer(config: RunConfig, layout: Layout, agent: Agent) -> loop.Trainer:
  """The `loop.Trainer` of an agent (see `loop.Trainer` for the contract).

  `init` and `chunk` are the agent's per-device functions under `jax.shard_map` over
  `layout.mesh` with the agent's `state_specs` (`check_vma=False`: Brax's pmap semantics, which
  Brax's per-device code expects, and MJX's scans start from per-device-invariant carries that
  the check rejects; replicated outputs stay equal by `pmean` of gradients and `psum` in the
  normalizer, which the multi-device tests check), with strong dtypes on their output so a
  chunk's output is its input's type. `evaluate_params` is TASK_SPEC's evaluation
  (`loop.task_spec_evaluation`: `config.eval_episodes` episodes from `config.eval_seed`, the
  policy queried at every control step) where `layout.eval_env` is a `SeaEnv`, and
  `generic_evaluation` (each action held `config.action_repeat` steps) for any other env;
  `evaluate(state, rng=None)` is it on the state's policy (the episodes come from
  `config.eval_seed`, so `rng` is ignored).
  """
  def local_init(rng):
    return parallel.strip_weak_types(agent.init(rng))

  def local_chunk(state):
    state, metrics = agent.chunk(state)
    return parallel.strip_weak_types(state), metrics

  specs = agent.state_specs
  init = jax.shard_map(local_init, mesh=layout.mesh, in_specs=P(), out_specs=specs,
                       check_vma=False)
  chunk = jax.shard_map(local_chunk, mesh=layout.mesh, in_specs=(specs,),
                        out_specs=(specs, P()), check_vma=False)

  eval_env = layout.eval_env
  if isinstance(eval_env, env_lib.SeaEnv):
    evaluate_params = loop.task_spec_evaluation(eval_env, agent.make_policy,
                                                config.eval_episodes, config.eval_seed,
                                                agent.policy_env, screen=config.eval_screen,
                                                target=screen_target(config))
  else:
    eval_length = getattr(eval_env, "episode_length", None) or layout.episode_length
    evaluate_params = generic_evaluation(eval_env, agent.make_policy, config.eval_episodes,
                                         config.eval_seed, eval_length, config.action_repeat)

  def evaluate(state, rng: Optional[jax.Array] = None) -> dict[str, jax.Array]:
    del rng  # the episodes come from config.eval_seed
    return evaluate_params(agent.policy_params(state))

  def policy_params(state):
    return parallel.to_host(agent.policy_params(state))

  def env_steps(state) -> int:
    # A population's state (`sea_jax.agents.population`) has one counter per member, all equal.
    steps = np.asarray(parallel.to_host(agent.steps(state)))
    return int(steps.reshape(-1)[0]) * agent.env_steps_per_step

  return loop.Trainer(init=init, chunk=chunk, evaluate=evaluate, make_policy=agent.make_policy,
                      policy_params=policy_params, evaluate_params=evaluate_params,
                      env_steps=env_steps, mesh=layout.mesh, config=config,
                      policy_env=agent.policy_env, nominal=agent.nominal,
                      hyperparams=agent.hyperparams, set_hyperparams=agent.set_hyperparams)


def train(
    make_trainer: Callable[[Any, Env, Optional[Env]], loop.Trainer],
    config: RunConfig,
    env: Env,
    rng: Optional[jax.Array] = None,
    progress_fn: Optional[ProgressFn] = None,
    eval_env: Optional[Env] = None,
) -> tuple[Callable[..., Policy], Any, dict[str, float]]:
  """Trains an agent on `env`, Brax's way: `make_trainer(config, env, eval_env)`, then the one
  host loop (`loop.run_chunks`).

  Not pure: runs chunks on the devices and calls `progress_fn` on the host between them.

  Args:
    make_trainer: the agent's `make_trainer(config, env, eval_env) -> Trainer`.
    config: the run's settings.
    env: an unbatched Brax env, usually a `SeaEnv`.
    rng: `[2]` key of the run; default `jax.random.PRNGKey(config.seed)`. The same key gives
      bitwise the same run on the same devices.
    progress_fn: `progress_fn(env_steps, metrics)` at step 0 (with the untrained policy's
      evaluation, where `eval_every > 0`) and after every chunk, metrics as floats
      (see `loop.run_chunks`).
    eval_env: the env to evaluate on (default: `env`, at the task's full episode length for a
      `SeaEnv`).

  Returns:
    `(make_policy, params, metrics)`: `make_policy(params, deterministic=True)` builds the
    policy `policy(obs, rng) -> (action, extras)`, `params` (numpy) the trained policy's, and
    `metrics` those of the last chunk and last evaluation.
  """
  start = time.monotonic()
  trainer = make_trainer(config, env, eval_env)
  state, metrics = loop.run_chunks(trainer, rng, progress_fn, start)
  return trainer.make_policy, trainer.policy_params(state), metrics
