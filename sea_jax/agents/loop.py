"""The agents' common contract: a `Trainer` of pure functions, and the host loop that runs it.

Every agent module (`ppo`, `sac`, `ddpg`) builds a `Trainer` with `make_trainer(config, env)`:
pure functions over one `TrainState` pytree that holds everything a run carries, so that a run
checkpoints and resumes exactly. `run_chunks` is the one host loop over a trainer (the agents'
`train` functions call it; the `sea-jax` CLI and `benchmarks/time_to_solve.py` run their own,
with checkpoints and timed evaluations, over the same functions).

Public API:
  `Trainer`: the contract.
  `run_chunks(trainer, rng, progress_fn, start) -> (state, metrics)`.
  `evaluation_metrics(result)`: TASK_SPEC's evaluation as scalar metrics.
  `task_spec_evaluation(eval_env, make_policy, num_episodes, seed)`: `evaluate_params` from it.
  `episode_metrics(num_episodes, sums)`: a chunk's per-episode training metrics over devices.
  `full_length_env(env)`: the task's full-length env for that evaluation.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from jax.sharding import Mesh

from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation
from sea_jax.agents import parallel

Policy = Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
"""`policy(obs [..., obs_size], rng) -> (action [..., action_size], extras)`, Brax's shape."""
ProgressFn = Callable[[int, Mapping[str, float]], None]
"""`progress_fn(env_steps, metrics)`, called on the host between chunks."""


class Trainer(NamedTuple):
  """Pure functions of a run; jit them at the top (`run_chunks` does).

  Attributes:
    init: `init(rng [2]) -> TrainState`, laid out on the mesh.
    chunk: `chunk(state) -> (state, metrics)`: one `lax.scan` of env steps and updates; metrics
      are replicated scalars (`train/...`, with `train/env_steps`).
    evaluate: `evaluate(state, rng) -> metrics`: the deterministic policy's evaluation
      (`eval/...`, with `eval/episode_success`, the mean TASK_SPEC success, and
      `eval/episode_reward`); see the agent's `make_trainer` for its episodes.
    make_policy: `make_policy(params, deterministic=True) -> Policy`.
    policy_params: `policy_params(state) -> params` on the host (numpy), usable anywhere.
    evaluate_params: `evaluate_params(params) -> metrics`, `evaluate` from host parameters
      with the config's evaluation seed.
    env_steps: `env_steps(state) -> int` on the host: single-env control steps so far.
    mesh: the device mesh (`sea_jax.agents.parallel`).
    config: the run's settings (a frozen dataclass with `num_timesteps`, `seed`, `eval_every`,
      `stop_success_rate` and the property `env_steps_per_chunk`).
  """

  init: Callable[[jax.Array], Any]
  chunk: Callable[[Any], tuple[Any, dict[str, jax.Array]]]
  evaluate: Callable[[Any, jax.Array], dict[str, jax.Array]]
  make_policy: Callable[..., Policy]
  policy_params: Callable[[Any], Any]
  evaluate_params: Callable[[Any], dict[str, jax.Array]]
  env_steps: Callable[[Any], int]
  mesh: Mesh
  config: Any


def evaluation_metrics(result: evaluation.EvalResult) -> dict[str, jax.Array]:
  """TASK_SPEC's evaluation as scalar metrics (jittable).

  `eval/success_rate` is the solve criterion's quantity; `eval/episode_success` and
  `eval/episode_final_error` repeat the mean success and final error under the names of
  Brax's evaluator, which every `Trainer.evaluate` reports.
  """
  success = result.success.astype(jnp.float32)
  return {
      "eval/success_rate": jnp.mean(success),
      "eval/episode_success": jnp.mean(success),
      "eval/final_error_median": jnp.median(result.final_error),
      "eval/final_error_p90": jnp.percentile(result.final_error, 90),
      "eval/episode_final_error": jnp.mean(result.final_error),
      "eval/final_speed_median": jnp.median(result.final_speed),
      "eval/episode_reward": jnp.mean(result.episode_return),
      "eval/peak_torque_max": jnp.max(result.peak_torque),
      "eval/blowups": jnp.sum(result.blowups),
  }


def task_spec_evaluation(eval_env: Env, make_policy: Callable[..., Policy], num_episodes: int,
                         seed: int) -> Callable[[Any], dict[str, jax.Array]]:
  """`evaluate_params(params) -> metrics`: TASK_SPEC's evaluation (`evaluation_metrics`) of the
  deterministic `make_policy(params)` on `num_episodes` episodes of `eval_env` from `seed`."""
  def evaluate_params(params):
    policy = evaluation.obs_policy(make_policy(params, deterministic=True))
    return evaluation_metrics(evaluation.evaluate(eval_env, policy, num_episodes=num_episodes,
                                                  seed=seed))
  return evaluate_params


def episode_metrics(num_episodes: jax.Array, sums: Mapping[str, jax.Array]
                    ) -> dict[str, jax.Array]:
  """A chunk's per-episode training metrics from one device's counts, inside `shard_map`:
  `train/episode_<k>` (mean over the episodes that ended on all devices) and `train/episodes`.

  Args:
    num_episodes: episodes that ended on this device (any shape; summed).
    sums: per metric, the sums of those episodes' values on this device (any shape; summed).
  """
  total = jax.lax.psum(jnp.sum(num_episodes), parallel.AXIS)
  sums = jax.lax.psum(jax.tree.map(jnp.sum, dict(sums)), parallel.AXIS)
  metrics = {f"train/episode_{k}": v / jnp.maximum(total, 1.0) for k, v in sums.items()}
  metrics["train/episodes"] = total
  return metrics


def full_length_env(env: Env) -> Env:
  """The task's full-length env for TASK_SPEC's evaluation: `env` itself unless it is a `SeaEnv`
  whose config shortens the episode, in which case a copy with the task's own length."""
  if isinstance(env, env_lib.SeaEnv) and env.config.episode_length is not None:
    return env_lib.SeaEnv(dataclasses.replace(env.config, episode_length=None))
  return env


def run_chunks(trainer: Trainer, rng: Optional[jax.Array] = None,
               progress_fn: Optional[ProgressFn] = None, start: Optional[float] = None
               ) -> tuple[Any, dict[str, float]]:
  """Runs a trainer, Brax's way: init, the untrained policy's evaluation, chunks, evaluations.

  Not pure: compiles (ahead of time, timed), runs chunks, evaluates and calls `progress_fn`
  between chunks. Evaluates at step 0 (when `config.eval_every > 0`), after every `eval_every`
  chunks and after the last; stops after the evaluation that first reaches
  `config.stop_success_rate` (on `eval/episode_success`).

  Args:
    trainer: any agent's `Trainer`.
    rng: `[2]` key of the run; default `jax.random.PRNGKey(config.seed)`. The same key gives
      bitwise the same run on the same devices.
    progress_fn: `progress_fn(env_steps, metrics)` at step 0 and after every chunk, metrics as
      floats: `train/...` (with `train/sps`, env steps per second of the chunk), `eval/...`
      after evaluations (with `eval/time_s`), `walltime` (s since `start`), `compile/chunk_s`
      and `compile/eval_s`.
    start: `time.monotonic()` at the start of the run (default: now).

  Returns:
    The final `TrainState` and the last metrics.
  """
  start = time.monotonic() if start is None else start
  config = trainer.config
  rng = np.asarray(jax.random.PRNGKey(config.seed) if rng is None else rng)  # same everywhere
  parallel.connect_processes()
  state = jax.jit(trainer.init)(rng)
  t0 = time.monotonic()
  chunk = jax.jit(trainer.chunk, donate_argnums=0).lower(state).compile()
  compiled = {"compile/chunk_s": time.monotonic() - t0}
  t0 = time.monotonic()
  evaluate = jax.jit(trainer.evaluate_params).lower(trainer.policy_params(state)).compile()
  compiled["compile/eval_s"] = time.monotonic() - t0

  def host(tree):
    return {k: float(v) for k, v in parallel.to_host(tree).items()}

  def add_evaluation(metrics):
    t0 = time.monotonic()
    metrics.update(host(evaluate(trainer.policy_params(state))))
    metrics["eval/time_s"] = time.monotonic() - t0

  def report(metrics):
    metrics["walltime"] = time.monotonic() - start
    if progress_fn is not None:
      progress_fn(int(metrics["train/env_steps"]), metrics)

  def solved(metrics):
    success = metrics.get("eval/episode_success")
    return (config.stop_success_rate is not None and success is not None
            and success >= config.stop_success_rate)

  metrics: dict[str, float] = {"train/env_steps": 0.0, **compiled}
  if config.eval_every:  # the untrained policy, as Brax's trainers report at step 0
    add_evaluation(metrics)
    report(metrics)
  num_chunks = max(1, math.ceil(config.num_timesteps / config.env_steps_per_chunk))
  for i in range(num_chunks):
    if solved(metrics):
      break
    t0 = time.monotonic()
    state, chunk_metrics = chunk(state)
    metrics = host(chunk_metrics)
    metrics["train/sps"] = config.env_steps_per_chunk / (time.monotonic() - t0)
    metrics["train/env_steps"] = float(trainer.env_steps(state))
    metrics.update(compiled)
    if i == num_chunks - 1 or (config.eval_every and (i + 1) % config.eval_every == 0):
      add_evaluation(metrics)
    report(metrics)
  return state, metrics
