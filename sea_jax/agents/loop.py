"""The agents' common contract: a `Trainer` of pure functions, and the host loop that runs it.

Every agent module (`ppo`, `sac`, `ddpg`) builds a `Trainer` with `make_trainer(config, env)`:
pure functions over one `TrainState` pytree that holds everything a run carries, so that a run
checkpoints and resumes exactly. `run_chunks` is the one host loop over a trainer: the agents'
`train` functions call it as it is, the `sea-jax` training session (`sea_jax.app.session`) adds
checkpoints, its metrics log and Ctrl-C through its `Hooks`, and `benchmarks/time_to_solve.py`
its timed evaluations.

Public API:
  `Trainer`: the contract.
  `run_chunks(trainer, rng, progress_fn, start, *, hooks, state, first_chunk, evaluate_fn,
    eval_at_start) -> (state, metrics)`; `Hooks`, `Progress`.
  `wait_ready(tree)`: wait for a compiled call so that Ctrl-C is handled while it runs.
  `evaluation_metrics(result)`: TASK_SPEC's evaluation as scalar metrics.
  `task_spec_evaluation(eval_env, make_policy, num_episodes, seed, policy_env, screen, target)`:
    `evaluate_params` from it, screened by its first `screen` episodes where `screen` > 0.
  `episode_metrics(num_episodes, sums)`: a chunk's per-episode training metrics over devices.
  `full_length_env(env)`: the task's full-length env for that evaluation.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from jax.sharding import Mesh

from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation
from sea_jax.sim import validate
from sea_jax.agents import parallel
from sea_jax.agents import programs as programs_lib

Policy = Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
"""`policy(obs [..., obs_size], rng) -> (action [..., action_size], extras)`, Brax's shape."""
ProgressFn = Callable[[int, Mapping[str, float]], None]
"""`progress_fn(env_steps, metrics)`, called on the host between chunks."""


class Nominal(NamedTuple):
  """The controller a learner builds on, with nothing learned (`Trainer.nominal`): e.g. the
  demonstration learner's DMP, fitted to its one demonstration, replayed through the env's
  internal controller.

  Attributes:
    label: what it is, in a few words (a table's column, a plot's title).
    env: the env it acts in, given the task's env: `env(task_env) -> env`.
    policy: `Policy` (`policy(obs, rng) -> (action, extras)`), deterministic.
  """

  label: str
  env: Callable[[Env], Env]
  policy: Policy


def same_env(env: Env, params: Any) -> Env:
  """`Trainer.policy_env` of every agent whose policy acts in the task's env itself."""
  del params
  return env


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
    policy_env: `policy_env(env, params) -> env`: the env a policy with these parameters acts in,
      given the task's env (the env itself, `same_env`, for every agent whose policy reads the
      task's observation; the demonstration learner's sees the DMP's state too). Evaluation,
      `sea-jax eval`, `render` and the benchmarks run the policy in it.
    nominal: the controller the learner builds on, with nothing learned (`Nominal`); None for
      a learner from scratch. `sea-jax eval` and `render` show it beside the learned policy.
    hyperparams: the names of the settings that are values of the state rather than constants
      of the program (a population's members may differ in them: `population.make_population`'s
      `sweep`); empty for an agent without any.
    set_hyperparams: `set_hyperparams(state, {name: value}) -> state` for those names
      (jittable); None where `hyperparams` is empty.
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
  policy_env: Callable[[Env, Any], Env] = same_env
  nominal: Optional[Nominal] = None
  hyperparams: tuple[str, ...] = ()
  set_hyperparams: Optional[Callable[[Any, Mapping[str, Any]], Any]] = None


def evaluation_metrics(result: evaluation.EvalResult) -> dict[str, jax.Array]:
  """TASK_SPEC's evaluation as scalar metrics (jittable).

  `eval/success_rate` is the solve criterion's quantity; `eval/episode_success` and
  `eval/episode_final_error` repeat the mean success and final error under the names of
  Brax's evaluator, which every `Trainer.evaluate` reports. `eval/episodes` is the number of
  episodes (TASK_SPEC: 256); `eval/action_saturation` the fraction of action components at the
  limit (`evaluation.SATURATED`), over every step of every episode. On a task with contacts
  (`insert`) also `eval/peak_contact_force_median` and `eval/peak_contact_force_max`: the
  episodes' largest contact normal force on the sphere, N.
  """
  success = result.success.astype(jnp.float32)
  contact = {} if result.peak_contact_force is None else {
      "eval/peak_contact_force_median": jnp.median(result.peak_contact_force),
      "eval/peak_contact_force_max": jnp.max(result.peak_contact_force)}
  return {**contact,
      "eval/success_rate": jnp.mean(success),
      "eval/episode_success": jnp.mean(success),
      "eval/final_error_median": jnp.median(result.final_error),
      "eval/final_error_p90": jnp.percentile(result.final_error, 90),
      "eval/final_error_max": jnp.max(result.final_error),
      "eval/episode_final_error": jnp.mean(result.final_error),
      "eval/final_speed_median": jnp.median(result.final_speed),
      "eval/episode_reward": jnp.mean(result.episode_return),
      "eval/return_mean": jnp.mean(result.episode_return),
      "eval/peak_torque_max": jnp.max(result.peak_torque),
      "eval/blowups": jnp.sum(result.blowups),
      "eval/action_saturation": jnp.mean(result.action_saturation),
      "eval/episodes": jnp.asarray(result.success.shape[0], jnp.float32),
  }


def task_spec_evaluation(eval_env: Env, make_policy: Callable[..., Policy], num_episodes: int,
                         seed: int, policy_env: Callable[[Env, Any], Env] = same_env,
                         screen: int = 0, target: float = evaluation.SOLVE_RATE
                         ) -> Callable[[Any], dict[str, jax.Array]]:
  """`evaluate_params(params) -> metrics`: TASK_SPEC's evaluation (`evaluation_metrics`) of the
  deterministic `make_policy(params)` on `num_episodes` episodes of `eval_env` from `seed`,
  in `policy_env(eval_env, params)` (see `Trainer.policy_env`).

  With `screen` > 0 (a divisor of `num_episodes`), a screened evaluation: the episodes run in
  blocks of `screen`, one block at a time (a `lax.while_loop` over one compiled rollout of
  `screen` episodes), the first block always and the others only if its success rate reaches
  `evaluation.screen_threshold(target, screen)`. Where it does, the metrics are the whole
  evaluation's (the same episodes and metrics as unscreened, to float rounding;
  `eval/screened_out` = 0); otherwise the first block's alone (`eval/episodes` = `screen`,
  `eval/screened_out` = 1), which never reach `target`. A far-off policy costs one block, a
  good one `num_episodes / screen` blocks in a row (narrower batches than one of all).
  """
  if screen:
    validate.integer("screen", screen, low=1, high=num_episodes - 1)
    if num_episodes % screen:
      raise ValueError(f"screen: got {screen}, must divide the {num_episodes} episodes")
    threshold = evaluation.screen_threshold(target, screen)

  def evaluate_params(params):
    policy = evaluation.obs_policy(make_policy(params, deterministic=True))
    env = policy_env(eval_env, params)
    if not screen:
      return evaluation_metrics(evaluation.evaluate(env, policy, num_episodes=num_episodes,
                                                    seed=seed))
    blocks = num_episodes // screen
    keys = evaluation.evaluation_keys(num_episodes, seed)
    keys = keys.reshape((blocks, screen) + keys.shape[1:])

    def block(i):
      return evaluation.evaluate_keys(env, policy, keys[i])

    shapes = jax.eval_shape(block, 0)
    results = jax.tree.map(lambda x: jnp.zeros((blocks,) + x.shape, x.dtype), shapes)

    def body(carry):
      i, results, go = carry
      result = block(i)
      results = jax.tree.map(lambda buf, x: buf.at[i].set(x), results, result)
      go = jnp.where(i == 0, result.success_rate >= threshold, go)
      return i + 1, results, go

    _, results, passed = jax.lax.while_loop(
        lambda carry: (carry[0] < blocks) & carry[2], body,
        (jnp.zeros((), jnp.int32), results, jnp.ones((), bool)))

    def whole(results):
      episodes = jax.tree.map(lambda x: x.reshape((num_episodes,) + x.shape[2:]), results)
      return {**evaluation_metrics(episodes), "eval/screened_out": jnp.zeros((), jnp.float32)}

    def screened_out(results):
      return {**evaluation_metrics(jax.tree.map(lambda x: x[0], results)),
              "eval/screened_out": jnp.ones((), jnp.float32)}

    return jax.lax.cond(passed, whole, screened_out, results)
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
    return type(env)(dataclasses.replace(env.config, episode_length=None))  # InsertEnv too
  return env


class Progress(NamedTuple):
  """Where a run stands, as `run_chunks` passes it to its hooks (host values only).

  Attributes:
    chunk: chunks done in the run, those before `run_chunks`'s `first_chunk` included.
    session_chunks: chunks done by this `run_chunks` call.
    env_steps: single-env control steps so far (`Trainer.env_steps`).
    metrics: the metrics of the last report, as floats: `train/...` of the last chunk (with
      `train/sps`, `train/chunk_s`), `eval/...` when it was evaluated (with `eval/time_s`),
      `walltime`, `compile/chunk_s` and, once compiled, `compile/eval_s`.
    evaluated: whether `metrics` holds an evaluation made for this report.
    success: the latest evaluation's `eval/episode_success`, from any chunk; None before one.
    walltime: seconds since `start`.
  """

  chunk: int
  session_chunks: int
  env_steps: int
  metrics: Mapping[str, float]
  evaluated: bool
  success: Optional[float]
  walltime: float


class Hooks(NamedTuple):
  """What a caller of `run_chunks` adds to the loop; every hook is optional and runs on the host.

  Attributes:
    on_chunk: `on_chunk(progress)` after every chunk, after its evaluation if it had one (the
      CLI writes its `metrics.jsonl` row here).
    on_eval: `on_eval(progress)` after every evaluation, the untrained policy's included.
    should_stop: `should_stop(progress) -> bool` before every chunk (also the first): True ends
      the loop, which then saves.
    should_evaluate: `should_evaluate(progress) -> bool` after every chunk, replacing the default
      schedule (after every `config.eval_every` chunks and after the chunk that reaches
      `config.num_timesteps`).
    should_save: `should_save(progress) -> bool` after every chunk (after `on_chunk`): True
      calls `save`. Default: never, except at the end.
    save: `save(state, progress)`: write a checkpoint. Called when `should_save` asks and once
      more when the loop ends (finished, solved or stopped), never twice for one chunk, and not
      when an exception (a second Ctrl-C) leaves the loop.
    on_phase: `on_phase(phase)` when the loop starts one of "compile", "train", "evaluate",
      "save" (for a progress display).
  """

  on_chunk: Optional[Callable[[Progress], None]] = None
  on_eval: Optional[Callable[[Progress], None]] = None
  should_stop: Optional[Callable[[Progress], bool]] = None
  should_evaluate: Optional[Callable[[Progress], bool]] = None
  should_save: Optional[Callable[[Progress], bool]] = None
  save: Optional[Callable[[Any, Progress], None]] = None
  on_phase: Optional[Callable[[str], None]] = None


POLL_S = 0.02
"""Longest sleep of the host while it waits for a compiled call or a compilation (see
`wait_ready`): the latency of a Ctrl-C during a chunk."""


def wait_ready(tree: Any) -> Any:
  """Waits until every array of `tree` is computed, in sleeps of at most `POLL_S`, and returns it.

  `jax.block_until_ready` waits inside C++, where Python runs no signal handler until the whole
  compiled call has finished; waiting in short sleeps instead lets a Ctrl-C raise
  `KeyboardInterrupt` here within `POLL_S` (the computation itself cannot be cancelled: the
  process that gives up on it should exit).
  """
  pause = 1e-4
  for leaf in jax.tree.leaves(tree):
    if isinstance(leaf, jax.Array):
      while not leaf.is_ready():
        time.sleep(pause)
        pause = min(2 * pause, POLL_S)
  return tree


class Background:
  """`fn()` in a daemon thread (XLA compiles without the GIL); `result()` waits for it in short
  sleeps, so that a Ctrl-C is handled while it waits, and re-raises its exception. A daemon
  thread does not hold up the exit of a process that gives up on it."""

  def __init__(self, fn: Callable[[], Any]):
    self._done = threading.Event()
    self._value: Any = None
    self._error: Optional[BaseException] = None

    def target():
      try:
        self._value = fn()
      except BaseException as e:  # re-raised by result()
        self._error = e
      finally:
        self._done.set()

    threading.Thread(target=target, daemon=True, name="sea_jax-compile").start()

  def wait(self) -> None:
    """Waits (in short sleeps) until `fn` has returned or raised."""
    while not self._done.wait(POLL_S):
      pass

  def result(self) -> Any:
    self.wait()
    if self._error is not None:
      raise self._error
    return self._value


class _PendingState(NamedTuple):
  """A state whose shapes are known before the state itself: `run_chunks` lowers the chunk on
  `lower_on` (its shapes, `_abstract`, or the state itself), then calls `resolve()` while XLA
  compiles the chunk; `wait()` (where not None) waits for work of `resolve`'s already running
  in a thread, when the loop fails before calling it (a process that exits while XLA compiles
  in a thread aborts)."""

  lower_on: Any
  resolve: Callable[[], Any]
  wait: Optional[Callable[[], None]] = None


def _abstract(tree: Any) -> Any:
  """`tree`'s leaves as `jax.ShapeDtypeStruct`s of their shapes and dtypes (weak types kept),
  without shardings: what `run_chunks` lowers a chunk on before its initial state exists (the
  chunk's `shard_map` gives the shardings; where `jax.export` needs them, as on several
  devices, a `ProgramCache` then compiles the chunk without its file)."""
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type),
                      tree)


def _pending_init(trainer: Trainer, rng: Any) -> _PendingState:
  """`trainer.init(rng)`, traced and lowered now, compiled by XLA in a thread (beside the
  chunk's tracing and lowering), run by `resolve`."""
  lowered = programs_lib.lower_jit(trainer.init, (rng,))
  compiled = Background(lowered.compile)
  return _PendingState(lower_on=_abstract(lowered.out_info),
                      resolve=lambda: compiled.result()(rng), wait=compiled.wait)


def run_chunks(trainer: Trainer, rng: Optional[jax.Array] = None,
               progress_fn: Optional[ProgressFn] = None, start: Optional[float] = None, *,
               hooks: Optional[Hooks] = None, state: Any = None, first_chunk: int = 0,
               evaluate_fn: Optional[Callable[[Any], Mapping[str, jax.Array]]] = None,
               eval_at_start: Optional[bool] = None,
               programs: Optional[programs_lib.ProgramCache] = None
               ) -> tuple[Any, dict[str, float]]:
  """The one host loop over a trainer: init, chunks, evaluations, and the caller's hooks.

  Not pure: compiles (ahead of time, timed), runs chunks, evaluates, calls `progress_fn` and
  the hooks between chunks. By default (the agents' `train`) it evaluates at step 0 (when
  `config.eval_every > 0`), after every `eval_every` chunks and after the chunk that reaches
  `config.num_timesteps`, and stops there or after the evaluation that first reaches
  `config.stop_success_rate` (on `eval/episode_success`). The `sea-jax` training session adds
  checkpoints, its metrics log and Ctrl-C through `hooks`; `benchmarks/time_to_solve.py` its
  timed evaluations.

  The initial state's program (with `state=None`), the chunk and the evaluation are traced and
  lowered one after the other, each then compiled by XLA in a background thread, side by side:
  without a state, the chunk is lowered on the initial state's shapes (`_abstract`) before
  that state exists, and the evaluation is waited for when first needed. Every wait of the
  host (compilations, chunks, evaluations) is in short sleeps (`wait_ready`), so a
  `KeyboardInterrupt` from a signal handler leaves the loop within `POLL_S` even while a
  compiled chunk runs.

  Args:
    trainer: any agent's `Trainer`.
    rng: `[2]` key of the run; default `jax.random.PRNGKey(config.seed)`. The same key gives
      bitwise the same run on the same devices. Unused when `state` is given.
    progress_fn: `progress_fn(env_steps, metrics)` at step 0 (with the untrained policy's
      evaluation) and after every chunk; the metrics are `Progress.metrics`.
    start: `time.monotonic()` at the start of the run (default: now).
    hooks: the caller's additions (`Hooks`).
    state: a `TrainState` to continue from (e.g. restored from a checkpoint, with the strong
      dtypes of `parallel.strip_weak_types`); default `trainer.init(rng)`, compiled beside the
      chunk's tracing and lowering. It counts as saved.
    first_chunk: chunks already done in `state`.
    evaluate_fn: `evaluate_fn(params) -> metrics` (jittable) in place of
      `trainer.evaluate_params`, e.g. `task_spec_evaluation` with other episodes.
    eval_at_start: evaluate before the first chunk; default: when `state` is None and
      `config.eval_every > 0`.
    programs: where the chunk and the evaluation are kept as exported programs between
      processes (`programs.ProgramCache`: a warm start then traces neither); the caller's key
      must describe the trainer and `evaluate_fn`. Default: none, both are traced.

  Returns:
    The final `TrainState` and the last metrics.
  """
  start = time.monotonic() if start is None else start
  hooks = Hooks() if hooks is None else hooks
  config = trainer.config
  phase = hooks.on_phase or (lambda name: None)
  if eval_at_start is None:
    eval_at_start = state is None and bool(config.eval_every)
  parallel.connect_processes()
  if state is None:
    rng = np.asarray(jax.random.PRNGKey(config.seed) if rng is None else rng)  # same everywhere
    pending = _pending_init(trainer, rng)
  else:
    pending = _PendingState(lower_on=state, resolve=lambda s=state: s)  # its own shardings
  phase("compile")
  # The chunk's XLA compile (most of a cold compile) runs in a thread while this one computes
  # the state (the initial state's own compile runs beside the chunk's lowering) and traces and
  # lowers the evaluation; then they compile side by side on the cores.
  t0 = time.monotonic()
  try:
    chunk_compile = Background(programs_lib.lower_program(
        "chunk", trainer.chunk, (pending.lower_on,), donate_argnums=(0,), cache=programs))
  except BaseException:
    if pending.wait is not None:  # e.g. the initial state's compile in a thread
      pending.wait()
    raise
  try:
    state = pending.resolve()
    example_params = trainer.policy_params(state)  # host copies: `state` is donated to the chunk
    t_eval = time.monotonic()
    finish_eval = programs_lib.lower_program(
        "evaluate", evaluate_fn or trainer.evaluate_params, (example_params,), cache=programs)
  except BaseException:
    chunk_compile.wait()  # a process that exits while XLA compiles in a thread aborts
    raise
  eval_compile = Background(lambda: (finish_eval(), time.monotonic() - t_eval))
  chunk = chunk_compile.result()
  compiled = {"compile/chunk_s": time.monotonic() - t0}
  evaluate = None

  def host(tree):
    return {k: float(v) for k, v in parallel.to_host(wait_ready(tree)).items()}

  def add_evaluation(metrics):
    nonlocal evaluate
    phase("evaluate")
    if evaluate is None:
      evaluate, compiled["compile/eval_s"] = eval_compile.result()
    t0 = time.monotonic()
    metrics.update(host(evaluate(trainer.policy_params(state))))
    metrics["eval/time_s"] = time.monotonic() - t0
    metrics.update(compiled)

  success = None
  chunk_count, session_chunks, saved = first_chunk, 0, first_chunk
  env_steps = int(trainer.env_steps(state))

  def progress(metrics, evaluated):
    metrics["walltime"] = time.monotonic() - start
    return Progress(chunk=chunk_count, session_chunks=session_chunks, env_steps=env_steps,
                    metrics=metrics, evaluated=evaluated, success=success,
                    walltime=metrics["walltime"])

  def report(p):
    if p.evaluated and hooks.on_eval is not None:
      hooks.on_eval(p)
    if progress_fn is not None:
      progress_fn(p.env_steps, p.metrics)

  def solved():
    return (config.stop_success_rate is not None and success is not None
            and success >= config.stop_success_rate)

  metrics: dict[str, float] = {"train/env_steps": float(env_steps), **compiled}
  if eval_at_start:  # the untrained policy, as Brax's trainers report at step 0
    add_evaluation(metrics)
    success = metrics.get("eval/episode_success")
    report(progress(metrics, True))
  p = progress(metrics, eval_at_start)
  while env_steps < config.num_timesteps and not solved():
    if hooks.should_stop is not None and hooks.should_stop(p):
      break
    phase("train")
    t0 = time.monotonic()
    state, chunk_metrics = chunk(state)
    metrics = host(chunk_metrics)
    chunk_s = time.monotonic() - t0
    chunk_count += 1
    session_chunks += 1
    prev_steps, env_steps = env_steps, int(trainer.env_steps(state))
    metrics["train/env_steps"] = float(env_steps)
    metrics["train/chunk_s"] = chunk_s
    metrics["train/sps"] = (env_steps - prev_steps) / max(chunk_s, 1e-9)
    metrics.update(compiled)
    p = progress(metrics, False)
    if hooks.should_evaluate is not None:
      due = hooks.should_evaluate(p)
    else:
      due = env_steps >= config.num_timesteps or bool(
          config.eval_every and chunk_count % config.eval_every == 0)
    if due:
      add_evaluation(metrics)
      success = metrics.get("eval/episode_success")
      p = progress(metrics, True)
    report(p)
    if hooks.on_chunk is not None:
      hooks.on_chunk(p)
    if hooks.save is not None and hooks.should_save is not None and hooks.should_save(p):
      phase("save")
      hooks.save(state, p)
      saved = chunk_count
  if hooks.save is not None and saved != chunk_count:
    phase("save")
    hooks.save(state, p)
  # A run that ends before the evaluation has compiled (e.g. Ctrl-C or --max-chunks in the first
  # chunks) waits for that compile: a process that exits while XLA compiles in a thread aborts
  # ("terminate called after throwing ..."), losing its exit code.
  eval_compile.wait()
  return state, metrics
