"""`sea-jax eval` and `sea-jax render` as library functions: a run's policy beside the classical
controller on TASK_SPEC's evaluation episodes, its plots and videos.

Not pure: these restore checkpoints, compile, and (`write_evaluation`, `render_run`) write
files. Errors are `runs.RunError` / `session.ConfigError` / `render.RenderError` with one-line
messages.

Public API:
  `load_policy(run_dir, checkpoint, fallback, notify) -> LoadedPolicy`.
  `evaluate_run(run_dir, checkpoint, episodes, episode, fallback, notify) -> Evaluation`.
  `write_evaluation(evaluation, out)`: summary.json, learning_curve.png, episode.png.
  `record_run(run_dir, policy, checkpoint, episode, fallback, notify) -> Recording`.
  `render_run(recording, out, width, height, fps) -> frames written`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
from typing import Any, Callable, Optional

import numpy as np

from sea_jax.agents import loop
from sea_jax.agents import population
from sea_jax.agents import programs as programs_lib
from sea_jax.app import runs
from sea_jax.app import session


@dataclasses.dataclass
class LoadedPolicy:
  """A run's learned policy at one checkpoint.

  Attributes:
    spec: the run's config.
    setup: its envs and trainer.
    params: the policy's parameters (host arrays); of a population run, one member's.
    meta: the checkpoint's meta (`chunk`, `env_steps`, ...).
    member: a population run's member that `params` are (None for a single run).
  """

  spec: session.RunSpec
  setup: session.Setup
  params: Any
  meta: dict[str, Any]
  member: Optional[int] = None


def load_policy(run_dir: os.PathLike | str, checkpoint: Optional[int] = None,
                fallback: bool = False, notify: Callable[[str], None] = print,
                member: Optional[int] = None) -> LoadedPolicy:
  """The learned policy of a run at a verified checkpoint (`session.restore_state`); of a
  population run (`sea-jax train --seeds N`), member `member`'s, by default the best at the
  checkpoint's evaluation (its meta's `best_member`; member 0 where none was evaluated).

  Raises:
    RunError: a missing or corrupt run directory, config or checkpoint; `member` out of range
      or given for a run that is not a population.
    ConfigError: the run's config is refused by the env or trainer.
  """
  run_dir = runs.check_run_dir(run_dir)
  spec = session.load_spec(run_dir)
  if member is not None and not (spec.options.get("seeds") or spec.options.get("sweep")):
    raise runs.RunError(f"--member {member}: the run {run_dir} is one run, not a population "
                        "(sea-jax train --seeds N / --sweep FIELD=V1,V2)")
  setup = session.make_setup(spec)
  if member is not None and not 0 <= member < len(setup.members):
    raise runs.RunError(f"--member: got {member}, the run {run_dir} has {len(setup.members)} "
                        f"members (0-{len(setup.members) - 1})")
  state, meta = session.restore_state(setup, run_dir, checkpoint, fallback, notify)
  params = setup.policy_params(state)
  del state
  if setup.members is not None:
    if member is None:
      member = int(meta.get("best_member") or 0)
    params = population.member(params, member)
  return LoadedPolicy(spec=spec, setup=setup, params=params, meta=meta, member=member)


@dataclasses.dataclass
class Evaluation:
  """`evaluate_run`'s result.

  Attributes:
    run_dir: the run.
    summary: what `summary.json` holds: run, algo, task, checkpoint, env_steps, episodes,
      eval_seed, solve_rate, and `learned` / `classical` (`EvalResult.summary()`, the learned one
      with `solved`: TASK_SPEC's >= 90% of 256 episodes); for a learner that builds on a
      nominal controller (`Trainer.nominal`, e.g. demo-dpg's DMP) also `nominal`, with its
      `label`.
    records: one recorded episode per controller (`evaluation.record_episode`, numpy), by label.
    episode: which evaluation episode `records` holds.
  """

  run_dir: pathlib.Path
  summary: dict[str, Any]
  records: dict[str, dict[str, np.ndarray]]
  episode: int


@dataclasses.dataclass
class _Controller:
  """A controller of `sea-jax eval` / `render`: its env and policy as functions of `params`
  (the learned policy's parameters, passed to the compiled programs as arguments; None for a
  controller with nothing learned). Its functions for `jax.jit` are kept in `programs` under
  `key` (a setup's `programs`, or the classical controller's own per env config), so a later
  command in the same process runs them again without tracing."""

  label: str
  env: Callable[[Any], Any]
  policy: Callable[[Any], Any]
  params: Any = None
  programs: dict[Any, Callable[[Any], Any]] = dataclasses.field(default_factory=dict, repr=False)
  key: str = ""
  disk: Callable[[], Any] = lambda: None
  """`disk()`: where its programs are kept between processes (an `agents.programs.ProgramCache`
  whose key describes the controller's env and policy), or None."""
  compiling: dict[Any, loop.Background] = dataclasses.field(default_factory=dict, repr=False)
  """Programs lowered by `prepare` whose XLA compile runs in a thread, until first run."""

  def _program(self, name: str, arg: int, build: Callable[[], Callable[[Any], Any]]):
    return session.kept_program(self.programs, (self.key, name, arg), build)

  def _start(self, name: str, arg: int, fn: Callable[[Any], Any]) -> None:
    """Lowers `fn` now (unless compiled or started already) and starts its XLA compile in a
    thread."""
    key = (self.key, name, arg)
    if key not in self.programs and key not in self.compiling:
      self.compiling[key] = loop.Background(programs_lib.lower_program(
          f"{self.key}-{name}-{arg}", fn, (self.params,), cache=self.disk()))

  def _run(self, name: str, arg: int, fn: Callable[[Any], Any]):
    """`fn(self.params)`, compiled once per `(name, arg)`: in this process through `programs`,
    between processes through `disk()`."""
    self._start(name, arg, fn)
    key = (self.key, name, arg)
    return self._program(name, arg, lambda: self.compiling.pop(key).result())(self.params)

  def _evaluate_fn(self, episodes: int) -> Callable[[Any], Any]:
    from sea_jax.envs import evaluation
    env, policy = self.env, self.policy
    return lambda p: evaluation.evaluate(env(p), policy(p), num_episodes=episodes)

  def _record_fn(self, episode: int) -> Callable[[Any], Any]:
    from sea_jax.envs import evaluation
    env, policy = self.env, self.policy
    return lambda p: evaluation.record_episode(env(p), policy(p), episode=episode)

  def prepare(self, episodes: int, episode: int) -> None:
    """Lowers `evaluate(episodes)`'s and `record(episode)`'s programs and starts their XLA
    compiles in threads, so that the programs of several controllers compile side by side."""
    self._start("evaluate", episodes, self._evaluate_fn(episodes))
    self._start("record", episode, self._record_fn(episode))

  def evaluate(self, episodes: int):
    """TASK_SPEC's evaluation on `episodes` episodes (`evaluation.evaluate`), compiled."""
    return self._run("evaluate", episodes, self._evaluate_fn(episodes))

  def record(self, episode: int) -> dict[str, np.ndarray]:
    """One evaluation episode (`evaluation.record_episode`), as numpy arrays."""
    record = self._run("record", episode, self._record_fn(episode))
    return {k: np.asarray(v) for k, v in record.items()}


def _learned(loaded: LoadedPolicy, label: str) -> _Controller:
  return _Controller(label, loaded.setup.policy_env, loaded.setup.policy_fn, loaded.params,
                     loaded.setup.programs, "learned",
                     disk=lambda: session.program_cache(loaded.spec, command="eval"))


def _classical(spec: session.RunSpec) -> _Controller:
  """Tomei's PD with gravity compensation on the run's task."""
  return _classical_controller(session.classical_env_config(spec.env))


@functools.lru_cache(maxsize=session.SETUP_CACHE_SIZE)
def _classical_controller(config) -> _Controller:
  """The classical controller on the env of `config`, kept per config (as many as
  `make_setup`'s setups): it depends on the task and arm only, so runs of other agents or
  settings on the same env share its env and compiled programs."""
  from sea_jax.envs import baselines
  from sea_jax.envs import evaluation
  env = session.make_env(config)
  fn = evaluation.state_policy(baselines.make_classical_policy(env))

  def disk():
    directory = session.programs_directory()
    return None if directory is None else programs_lib.ProgramCache(
        directory, json.dumps({"classical": runs.to_jsonable(config)}, sort_keys=True))

  return _Controller("classical (PD + gravity compensation)", lambda p: env, lambda p: fn,
                     key="classical", disk=disk)


def _nominal(setup: session.Setup) -> Optional[_Controller]:
  """The learner's nominal controller alone (`Trainer.nominal`), None for one from scratch."""
  nominal = setup.nominal()
  if nominal is None:
    return None
  label, env, fn = nominal
  return _Controller(label, lambda p: env, lambda p: fn, programs=setup.programs, key="nominal",
                     disk=lambda: session.program_cache(setup.spec, command="eval"))


def evaluate_run(run_dir: os.PathLike | str, checkpoint: Optional[int] = None,
                 episodes: int = 256, episode: int = 0, fallback: bool = False,
                 notify: Callable[[str], None] = print, member: Optional[int] = None
                 ) -> Evaluation:
  """TASK_SPEC's evaluation of a run's learned policy, of the classical controller (Tomei's
  PD with gravity compensation) and, where the learner has one, of its nominal controller alone
  (demo-dpg: the DMP replayed through the internal controller) on the same `episodes` episodes
  from the fixed evaluation seed, and one recorded episode of each.

  Raises:
    RunError, ConfigError: see `load_policy`.
  """
  from sea_jax.envs import evaluation

  loaded = load_policy(run_dir, checkpoint, fallback, notify, member)
  spec = loaded.spec
  columns = {"learned": _learned(loaded, f"learned ({spec.algo})"),
             "classical": _classical(spec)}
  nominal = _nominal(loaded.setup)
  if nominal is not None:  # the learner's own starting point, e.g. the DMP replayed alone
    columns["nominal"] = nominal
  summary = {
      "run": str(run_dir), "algo": spec.algo, "task": spec.task,
      "checkpoint": loaded.meta["chunk"], "env_steps": loaded.meta["env_steps"],
      "episodes": episodes, "eval_seed": evaluation.EVAL_SEED,
      "solve_rate": evaluation.SOLVE_RATE,
  }
  if loaded.member is not None:  # a population run: which member, from which seed
    chosen = loaded.setup.members[loaded.member]
    summary["member"] = {"index": loaded.member, "seed": chosen.seed,
                         "members": len(loaded.setup.members)}
    if chosen.hyperparams:  # a sweep: the member's own settings
      summary["member"]["hyperparams"] = dict(chosen.hyperparams)
  try:
    for controller in columns.values():  # every program lowered, their compiles side by side
      controller.prepare(episodes, episode)
  except Exception:
    for controller in columns.values():  # a process that exits while XLA compiles aborts
      for compiling in controller.compiling.values():
        compiling.wait()
    raise
  records = {}
  for key, controller in columns.items():
    summary[key] = controller.evaluate(episodes).summary()
    records[controller.label] = controller.record(episode)
  summary["learned"]["solved"] = bool(summary["learned"]["success_rate"] >= evaluation.SOLVE_RATE
                                      and episodes >= evaluation.EVAL_EPISODES)
  if nominal is not None:
    summary["nominal"] = {"label": nominal.label, **summary["nominal"]}
  return Evaluation(run_dir=pathlib.Path(run_dir), summary=summary, records=records,
                    episode=episode)


def write_evaluation(result: Evaluation, out: os.PathLike | str) -> list[pathlib.Path]:
  """Writes `summary.json`, `learning_curve.png` and `episode.png` into `out` (each atomically:
  a failed write leaves an earlier file as it was).

  Returns:
    The files written.

  Raises:
    RunError: `out` cannot be created or written (naming the file and the reason).
  """
  from sea_jax.app import plots

  out = pathlib.Path(out)
  s = result.summary
  files = [out / "learning_curve.png", out / "episode.png", out / "summary.json"]
  current = out
  try:
    out.mkdir(parents=True, exist_ok=True)
    title = f"{result.run_dir.name}: {s['algo']} on {s['task']}, checkpoint {s['checkpoint']}"
    current = files[0]
    plots.learning_curve(runs.read_metrics(result.run_dir), files[0], title)
    current = files[1]
    plots.episode(result.records, files[1],
                  f"{result.run_dir.name}: evaluation episode {result.episode} of {s['task']}")
    current = files[2]
    runs.write_json(files[2], s)
  except OSError as e:
    raise runs.RunError(f"cannot write {current}: {runs.os_reason(e)}") from None
  return files


@dataclasses.dataclass
class Recording:
  """One evaluation episode of a run, for `render_run`.

  Attributes:
    env: the env it ran in (its `mj_model` and `dt`).
    record: `evaluation.record_episode`'s arrays (numpy): `qpos [T, nq]`, `goal [3]`, ...
    label: what drove it (`checkpoint N` or `classical controller`).
    task: the run's task.
    episode: which evaluation episode.
  """

  env: Any
  record: dict[str, np.ndarray]
  label: str
  task: str
  episode: int


def record_run(run_dir: os.PathLike | str, policy: str = "learned",
               checkpoint: Optional[int] = None, episode: int = 0, fallback: bool = False,
               notify: Callable[[str], None] = print, member: Optional[int] = None
               ) -> Recording:
  """One evaluation episode (TASK_SPEC's evaluation seed) of the run's learned policy
  (`policy="learned"`), of the classical controller (`"classical"`) or of the learner's nominal
  controller alone (`"nominal"`, e.g. demo-dpg's DMP).

  Raises:
    RunError, ConfigError: see `load_policy`; also for `"nominal"` where the run's learner has
      none (a learner from scratch).
  """
  if policy == "learned":
    loaded = load_policy(run_dir, checkpoint, fallback, notify, member)
    controller = _learned(loaded, f"checkpoint {loaded.meta['chunk']}" + (
        "" if loaded.member is None else f", member {loaded.member}"))
    spec, env = loaded.spec, loaded.setup.policy_env(loaded.params)
  else:
    spec = session.load_spec(runs.check_run_dir(run_dir))
    if policy == "nominal":
      controller = _nominal(session.make_setup(spec))
      if controller is None:
        raise runs.RunError(f"run {run_dir}: --policy nominal: {spec.algo} learns from scratch, "
                            "with no nominal controller (choose learned or classical)")
    else:
      controller = dataclasses.replace(_classical(spec), label="classical controller")
    env = controller.env(None)
  return Recording(env=env, record=controller.record(episode), label=controller.label,
                   task=spec.task, episode=episode)


def render_run(recording: Recording, out: os.PathLike | str, width: int = 480, height: int = 360,
               fps: int = 25) -> int:
  """Renders a recorded episode in real time at `fps` into the video `out` (GIF or MP4 by its
  suffix), written atomically.

  Returns:
    The number of frames.

  Raises:
    RenderError: no OpenGL backend, or no ffmpeg for MP4.
    RunError: `out` cannot be written.
  """
  from sea_jax.sim import render

  out = pathlib.Path(out)
  qpos = recording.record["qpos"]
  idx = render.frame_indices(qpos.shape[0], recording.env.dt, fps)
  mocap = recording.record.get("mocap_pos")  # the insert task's block, displaced per episode
  insert = recording.env.config.task == "insert"
  frames = render.render_frames(recording.env.mj_model, qpos[idx], width, height,
                                goal=None if insert else recording.record["goal"],
                                camera=render.INSERT_CAMERA if insert else render.Camera(),
                                mocap_pos=None if mocap is None else mocap[idx])
  try:
    out.parent.mkdir(parents=True, exist_ok=True)
    render.write_video(out, frames, fps)
  except OSError as e:
    raise runs.RunError(f"cannot write {out}: {runs.os_reason(e)}") from None
  return len(idx)
