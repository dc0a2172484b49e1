"""The training session of `sea-jax train`, and what every command builds from a run directory.

A session is one process's part of a run: a new run (a fresh run directory with its config and
checkpoint 0) or a resumed one (its latest intact checkpoint). It drives the one host loop,
`sea_jax.agents.loop.run_chunks`, with hooks that write a `metrics.jsonl` row per chunk,
TensorBoard scalars, checkpoints (`sea_jax.app.runs.Checkpoints`) and a progress display, and
that stop on Ctrl-C or `max_chunks`.

Not pure: everything here compiles, trains or writes files. Functions raise `runs.RunError`
(a run directory, config or checkpoint problem) or `ConfigError` (a config the trainer or env
refuses), each with a one-line message; the CLI prints it and exits with code 2.

Public API:
  `RunSpec`, `load_spec(run_dir)`, `spec_options(...)`: a run's resolved config.
  `make_env(config)`: the one place an env is built from its config;
    `classical_env_config(config)`: that of the classical controller's env.
  `Setup`, `make_setup(spec)`: envs and trainer of a run (kept for reuse in the process;
    `forget_setups()`); `initial_state(setup)`; `kept_program(programs, key, build)`: a
    function for `jax.jit` built once per key (a setup's, `eval`'s controllers').
  `restore_state(setup, run_dir, chunk, fallback, notify)`: a checkpoint's `TrainState`.
  `eval_schedule(spec)`: episodes, seed and screen of the evaluations during training.
  `TrainSession(...).run() -> exit code`.
  `setup_compilation_cache()`: XLA's persistent compilation cache for the commands;
    `programs_directory()`, `program_cache(spec, ...)`: the commands' exported programs (no
    tracing when warm).
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import signal
import sys
import threading
import time
from typing import Any, Callable, Optional, Sequence

from sea_jax.agents import base
from sea_jax.agents import loop
from sea_jax.agents import population
from sea_jax.agents import programs as programs_lib
from sea_jax.agents import registry
from sea_jax.envs import env as env_lib
from sea_jax.envs import make
from sea_jax.envs import evaluation
from sea_jax.app import runs

PROG = "sea-jax"
EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
"""Exit code of a session stopped by Ctrl-C (128 + SIGINT, the shell's convention); a session
stopped by `max_chunks` did what it was asked and exits with 0."""
PROFILE_FILE = "profile.json"
CHECKPOINT_INTERVAL_S = 60.0
"""Without `--checkpoint-every`, a run checkpoints with an evaluation at most once per this many
seconds (and after its last chunk, on Ctrl-C and at `--max-chunks`): a kill -9 loses at most
about this much training."""
"""`sea-jax train --profile`'s output in the run directory (`agents.profiling.breakdown`)."""
RUN_OPTIONS = {"checkpoint_every": None, "keep_checkpoints": 2, "eval_episodes": None,
               "tensorboard": False, "seeds": None, "sweep": None, "population": "vmap"}
"""The run options stored in `config.json` (`run`), with their defaults."""


class ConfigError(Exception):
  """A config that the env or the trainer refuses; the message is one line."""


# --------------------------------------------------------------------------------------------
# A run's config.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """A run's resolved configuration (what `config.json` holds).

  Attributes:
    algo: the algorithm's name in `registry.ALGOS`.
    env: the env's config (its `task` is the run's task).
    agent: the algorithm's config dataclass.
    options: the run options (`RUN_OPTIONS`).
  """

  algo: str
  env: env_lib.EnvConfig
  agent: Any
  options: dict[str, Any]

  @property
  def task(self) -> str:
    return self.env.task

  def to_json(self, command: Sequence[str] = ()) -> dict[str, Any]:
    return {"format": runs.FORMAT, "algo": self.algo, "task": self.task,
            "env": runs.to_jsonable(self.env), "agent": runs.to_jsonable(self.agent),
            "run": runs.to_jsonable(self.options),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": [PROG, *command]}


def algo_module(algo: str) -> tuple[Any, type]:
  """`(module, config class)` of an algorithm.

  Raises:
    ConfigError: unknown, or not part of this installation.
  """
  spec = registry.ALGOS.get(algo)
  if spec is None:
    raise ConfigError(f"--algo: got {algo!r}, choose from {', '.join(registry.ALGOS)}")
  try:
    return spec.load()
  except ModuleNotFoundError as e:
    if e.name and spec.module.startswith(e.name):
      raise ConfigError(f"--algo {algo}: {spec.module} is not part of this installation") from None
    raise


def load_spec(run_dir: os.PathLike | str) -> RunSpec:
  """The `RunSpec` of a run directory, checked against itself: the top-level `algo` and `task`
  must agree with the agent and env configs (a hand-edited `config.json` is refused by name).

  Raises:
    RunError: missing or corrupt run directory or config.
  """
  data = runs.read_config(run_dir)
  where = f"{pathlib.Path(run_dir) / runs.CONFIG_FILE}"
  algo = data["algo"]
  if algo not in registry.ALGOS:
    raise runs.RunError(f"{where}: unknown algorithm {algo!r} (known: "
                        f"{', '.join(registry.ALGOS)})")
  try:
    _, config_cls = algo_module(algo)
  except ConfigError as e:
    raise runs.RunError(f"{where}: {e}") from None
  env = runs.from_jsonable(env_lib.EnvConfig, data["env"], f"{where}: env")
  agent = runs.from_jsonable(config_cls, data["agent"], f"{where}: agent")
  for name, value in registry.ALGOS[algo].fixed:
    if getattr(agent, name) != value:
      others = [a for a, s in registry.ALGOS.items() if s.module == registry.ALGOS[algo].module
                and dict(s.fixed).get(name) == getattr(agent, name)]
      raise runs.RunError(
          f"{where}: \"algo\": {algo!r} contradicts \"agent\".{name} = "
          f"{runs.json_text(getattr(agent, name))}" + (f" (a {others[0]} run)" if others else ""))
  if data["task"] != env.task:
    raise runs.RunError(f"{where}: \"task\": {data['task']!r} contradicts \"env\".task = "
                        f"{env.task!r}")
  if not isinstance(data["run"], dict):
    raise runs.RunError(f"{where}: run: expected an object")
  unknown = sorted(set(data["run"]) - set(RUN_OPTIONS))
  if unknown:
    raise runs.RunError(f"{where}: run: unknown option {unknown[0]!r}")
  return RunSpec(algo=algo, env=env, agent=agent, options={**RUN_OPTIONS, **data["run"]})


def eval_schedule(spec: RunSpec) -> tuple[int, int, int]:
  """Episodes, seed and screen of the evaluations during training: the agent config's
  `eval_episodes`, `eval_seed` and `eval_screen` (TASK_SPEC's 256 episodes from its fixed seed,
  unscreened, by default), with the run option `eval_episodes` (`--eval-episodes`) where it is
  set (a screen that is not a divisor of those episodes below them is dropped)."""
  agent = spec.agent  # every agent's fields (agents.base.RunConfig)
  episodes = int(spec.options.get("eval_episodes") or agent.eval_episodes)
  screen = int(agent.eval_screen)
  screen = screen if screen and screen < episodes and episodes % screen == 0 else 0
  return episodes, int(agent.eval_seed), screen


# --------------------------------------------------------------------------------------------
# Envs, trainer, states.
# --------------------------------------------------------------------------------------------


def make_env(config: env_lib.EnvConfig) -> env_lib.SeaEnv:
  """The env of `config`: the one place where the app builds an env (a task registry can take
  over here).

  Raises:
    ConfigError: the env refuses the config.
  """
  try:
    return make.make_env(config)
  except ValueError as e:
    raise ConfigError(f"--env: {e}") from None


def classical_env_config(config: env_lib.EnvConfig) -> env_lib.EnvConfig:
  """The config of the env on which the classical controller runs: the run's task and arm at
  the task's full length, in position mode (the classical PD is the position mode's internal
  controller)."""
  return dataclasses.replace(config, episode_length=None, action_mode="position")


def kept_program(programs: dict, key: Any,
                 build: Callable[[], Callable[..., Any]]) -> Callable[..., Any]:
  """`programs[key]`, built by `build()` the first time: handing JAX the same function object
  again lets its in-process caches skip the tracing, lowering and compiling of a program it has
  run (all of a program's inputs are its arguments)."""
  if key not in programs:
    programs[key] = build()
  return programs[key]


@dataclasses.dataclass
class Setup:
  """What a command builds from a `RunSpec`.

  Attributes:
    spec: the run's config.
    train_env: the env of training.
    eval_env: the task's full-length env (TASK_SPEC's evaluation, `loop.full_length_env`).
    trainer: the agent's `loop.Trainer` (for a population, `population.make_population`'s).
    members: a population's members (`population.Member`: run option `seeds`, N seeds from
      the agent's `seed`, times the settings of run option `sweep`); None for a single run.
    programs: the setup's own functions for `jax.jit` (`program`), shared by every `Setup`
      that `make_setup` returns for the same envs and trainer.
  """

  spec: RunSpec
  train_env: env_lib.SeaEnv
  eval_env: env_lib.SeaEnv
  trainer: loop.Trainer
  members: Optional[tuple[population.Member, ...]] = None
  programs: dict[Any, Callable[..., Any]] = dataclasses.field(default_factory=dict, repr=False,
                                                              compare=False)

  def program(self, key: Any, build: Callable[[], Callable[..., Any]]) -> Callable[..., Any]:
    """`build()`'s function, built once per `key` for these envs and trainer (`kept_program`)."""
    return kept_program(self.programs, key, build)

  def evaluate_fn(self, episodes: int, seed: int, screen: int = 0) -> Callable[[Any], Any]:
    """TASK_SPEC's evaluation of the policy parameters during training
    (`loop.task_spec_evaluation`, every member in one program for a population), on `episodes`
    episodes from `seed`, screened by the first `screen` of them (not in a vmapped population:
    under `vmap` every member's blocks run while any member's screen passes: 2.1x an unscreened
    evaluation for 8 PPO members, README "Screened evaluations"; a sequential one screens each
    member on its own)."""
    screen = screen if self.members is None or self.batching == "sequential" else 0
    target = base.screen_target(self.trainer.config)

    def build():
      fn = loop.task_spec_evaluation(self.eval_env, self.trainer.make_policy, episodes, seed,
                                     self.trainer.policy_env, screen=screen, target=target)
      # A population: every member on the same episodes, in one program.
      return fn if self.members is None else population.members_evaluation(fn, self.batching)
    return self.program(("evaluate", episodes, seed, screen, target), build)

  @property
  def batching(self) -> str:
    """How a population's program runs its members (`population_batching`)."""
    return population_batching(self.spec)

  def policy_params(self, state: Any) -> Any:
    return self.trainer.policy_params(state)

  def policy_fn(self, params: Any) -> evaluation.PolicyFn:
    """The deterministic learned policy as an `evaluation.PolicyFn` (it acts in
    `policy_env(params)`)."""
    return evaluation.obs_policy(self.trainer.make_policy(params, deterministic=True))

  def policy_env(self, params: Any) -> Any:
    """The task's full-length env as the learned policy sees it (`Trainer.policy_env`)."""
    return self.trainer.policy_env(self.eval_env, params)

  def nominal(self) -> Optional[tuple[str, Any, evaluation.PolicyFn]]:
    """`(label, env, policy_fn)` of the controller the learner builds on, with nothing learned,
    in the task's full-length env (`Trainer.nominal`); None for a learner from scratch."""
    nominal = self.trainer.nominal
    if nominal is None:
      return None
    return nominal.label, nominal.env(self.eval_env), evaluation.obs_policy(nominal.policy)


SETUP_CACHE_SIZE = 4
"""How many setups `make_setup` keeps for reuse in one process (the most recently used)."""
_SETUPS: "collections.OrderedDict[str, Setup]" = collections.OrderedDict()


def _agent_files(spec: RunSpec) -> list[str]:
  """The files the agent's config names (a demonstration)."""
  return [value for value in dataclasses.asdict(spec.agent).values()
          if isinstance(value, (str, os.PathLike)) and os.path.isfile(value)]


def population_batching(spec: RunSpec) -> str:
  """How a population's program runs its members: run option `population`
  (`population.BATCHINGS`; "vmap" for a config written before the option existed)."""
  return spec.options.get("population") or "vmap"


def _setup_key(spec: RunSpec) -> str:
  """What a setup is built from: the algorithm, the env's and agent's configs, the population's
  size, the devices, and the size and time of a file the agent reads (a demonstration)."""
  import jax

  files = []
  for path in _agent_files(spec):
    st = os.stat(path)
    files.append([os.path.abspath(path), st.st_size, st.st_mtime_ns])
  return json.dumps({"algo": spec.algo, "env": runs.to_jsonable(spec.env),
                     "agent": runs.to_jsonable(spec.agent), "seeds": spec.options.get("seeds"),
                     "sweep": spec.options.get("sweep"),
                     "population": population_batching(spec),
                     "devices": [str(d) for d in jax.devices()], "files": files},
                    sort_keys=True, default=str)


_OFF = ("0", "off", "none", "false")
"""Values of `SEA_JAX_CACHE_DIR` and `SEA_JAX_PROGRAM_CACHE` that turn the cache off."""


def programs_directory() -> Optional[str]:
  """Where the commands keep their exported programs (`agents.programs.ProgramCache`):
  `$SEA_JAX_PROGRAM_CACHE`, or beside XLA's persistent cache (`~/.cache/sea_jax/xla-programs`).
  None (trace as usual) where XLA's cache is off, where `SEA_JAX_PROGRAM_CACHE` is `off`, and
  for runs over several processes (each process must compile the same program, and
  `jax.export` is a single-process tool)."""
  import jax

  setting = (os.environ.get("SEA_JAX_PROGRAM_CACHE") or "").strip()
  xla = jax.config.jax_compilation_cache_dir
  if not xla or setting.lower() in _OFF or jax.process_count() > 1:
    return None
  return setting or f"{str(xla).rstrip(os.sep)}-programs"


def program_cache(spec: RunSpec, **extra: Any) -> Optional[programs_lib.ProgramCache]:
  """The exported programs of a run's setup (`programs_directory`; None where off), so that a
  warm start, a `--resume`, an `eval` or the same config again traces none of them. Its key is
  the setup's (`make_setup`: algorithm, env and agent configs, population, devices) with the
  content of any file the agent reads and `extra` (e.g. the evaluation's episodes and seed)."""
  directory = programs_directory()
  if directory is None:
    return None
  files = [hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()
           for path in _agent_files(spec)]
  key = json.dumps({"setup": _setup_key(spec), "files": files, **extra}, sort_keys=True,
                   default=str)
  return programs_lib.ProgramCache(directory, key)


def forget_setups() -> None:
  """Drops the setups `make_setup` keeps (e.g. after replacing an agent's `make_trainer`)."""
  _SETUPS.clear()


def make_setup(spec: RunSpec) -> Setup:
  """Builds the envs and the trainer of a run (before any file is written: the trainer
  validates the config against the env and the devices).

  A process keeps the last `SETUP_CACHE_SIZE` setups: a command with the same algorithm, env
  and agent configs as an earlier one in the same process (a resume, `eval` after `train` in a
  notebook or a test) gets the same envs, trainer and `programs`, so JAX runs their compiled
  programs again without tracing them (the returned `Setup` carries this `spec`).

  Raises:
    ConfigError: the env or the trainer refuses the config (e.g. sizes that do not divide).
  """
  key = _setup_key(spec)
  if key in _SETUPS:
    _SETUPS.move_to_end(key)
    return dataclasses.replace(_SETUPS[key], spec=spec)
  module, _ = algo_module(spec.algo)
  train_env = make_env(spec.env)
  try:
    trainer = module.make_trainer(spec.agent, train_env)
  except ValueError as e:
    raise ConfigError(f"--{spec.algo}: {e}") from None
  members = None
  sweep = spec.options.get("sweep")
  if spec.options.get("seeds") or sweep:  # a population: N runs in one program
    seeds = tuple(range(spec.agent.seed, spec.agent.seed + int(spec.options.get("seeds") or 1)))
    try:
      members = population.member_grid(seeds, sweep, trainer.hyperparams)
      trainer = population.make_population(trainer, seeds, sweep, population_batching(spec))
    except ValueError as e:
      raise ConfigError(f"--{e}") from None
  setup = Setup(spec=spec, train_env=train_env, eval_env=loop.full_length_env(train_env),
                trainer=trainer, members=members)
  _SETUPS[key] = setup
  while len(_SETUPS) > SETUP_CACHE_SIZE:
    _SETUPS.popitem(last=False)
  return setup


def initial_state(setup: Setup) -> Any:
  """`trainer.init` from the agent's seed with strong dtypes throughout (a restored checkpoint
  has none, and the compiled chunk must be one program for both); compiled once per setup, and
  kept as an exported program between processes (`program_cache`)."""
  import jax
  import numpy as np
  from sea_jax.agents import parallel

  rng = np.asarray(jax.random.PRNGKey(setup.spec.agent.seed))

  def build():  # kept between processes too (`program_cache`): the restore target of eval
    return programs_lib.compile_program(
        "init", lambda r: parallel.strip_weak_types(setup.trainer.init(r)), (rng,),
        cache=program_cache(setup.spec))
  return setup.program("init", build)(rng)


def restore_state(setup: Setup, run_dir: os.PathLike | str, chunk: Optional[int] = None,
                  fallback: bool = False, notify: Callable[[str], None] = print
                  ) -> tuple[Any, dict[str, Any]]:
  """The run's `TrainState` from a verified checkpoint, and the checkpoint's meta.

  Args:
    setup: the run's `Setup` (its initial state is the restore target).
    run_dir: the run directory.
    chunk: the checkpoint; default the latest.
    fallback: where the latest is damaged, use the newest intact one (saying so in `notify`).
    notify: where notes go (the checkpoint used in place of a damaged one).

  Raises:
    RunError: no checkpoint, a damaged one (naming the newest intact one, to pass as `--checkpoint
      N` or with `--fallback`), or one that does not belong to this run's config.
  """
  ckpts = runs.Checkpoints(run_dir, read_only=True)  # changes nothing on disk
  try:
    state, meta, _ = ckpts.restore_verified(initial_state(setup), chunk, fallback, notify)
    return state, meta
  finally:
    ckpts.close()


def setup_compilation_cache() -> None:
  """XLA's persistent compilation cache in `~/.cache/sea_jax/xla` or `$SEA_JAX_CACHE_DIR`
  (`off` disables it), so `eval`, `render` and `--resume` do not compile again; left alone where
  the calling program set one."""
  import jax

  if jax.config.jax_compilation_cache_dir:
    return
  cache = os.environ.get("SEA_JAX_CACHE_DIR")
  if cache is None:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    cache = os.path.join(base, "sea_jax", "xla")
  if cache.strip().lower() in ("", *_OFF):
    return
  try:
    os.makedirs(cache, exist_ok=True)
  except OSError:
    return
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# --------------------------------------------------------------------------------------------
# The session.
# --------------------------------------------------------------------------------------------


class Interrupt:
  """SIGINT while training: the first Ctrl-C asks to stop after the running chunk (with a
  checkpoint); the second raises `KeyboardInterrupt` at once, which the host loop sees within
  `loop.POLL_S` even inside a running chunk (it waits for compiled calls in short sleeps)."""

  def __init__(self, say: Callable[[str], None]):
    self.requested = False
    self._say = say
    self._previous = None

  def __enter__(self) -> "Interrupt":
    if threading.current_thread() is threading.main_thread():
      self._previous = signal.signal(signal.SIGINT, self._handle)
    return self

  def _handle(self, signum, frame):
    if self.requested:
      raise KeyboardInterrupt
    self.requested = True
    self._say("Ctrl-C: stopping after this chunk and writing a checkpoint (Ctrl-C again to "
              "abort at once, keeping the last checkpoint)")

  def __exit__(self, *exc) -> None:
    if self._previous is not None:
      signal.signal(signal.SIGINT, self._previous)


def _fix_for(reason: str, run_dir: pathlib.Path) -> str:
  if "space" in reason or "quota" in reason:
    return "free disk space"
  if "permission" in reason or "read-only" in reason or "not permitted" in reason:
    return f"make {run_dir} writable"
  return "check the file system"


class TrainSession:
  """One `sea-jax train` session: a new run or a resumed one.

  Args:
    spec: the run's config.
    command: the command line (stored in a new run's `config.json`).
    resume_dir: the run to continue; None: a new run in `runs_dir`.
    runs_dir: where a new run gets its directory.
    name: the new run directory's name (default `<time>-<algo>-<task>`).
    max_chunks: stop after this many chunks (with a checkpoint).
    checkpoint: resume from this checkpoint instead of the latest.
    fallback: resume from the newest intact checkpoint where the latest is damaged.
    profile: after training, time one more chunk piece by piece (`agents.profiling`), print
      the table and write `RUN_DIR/profile.json` (the run's state is not advanced).
    console: a `rich.console.Console` (default: a new one on stdout).
  """

  def __init__(self, spec: RunSpec, command: Sequence[str], resume_dir: Optional[pathlib.Path],
               runs_dir: os.PathLike | str = "runs", name: Optional[str] = None,
               max_chunks: Optional[int] = None, checkpoint: Optional[int] = None,
               fallback: bool = False, console: Any = None, profile: bool = False):
    from rich.console import Console
    self.spec = spec
    self.command = list(command)
    self.resume_dir = resume_dir
    self.runs_dir = runs_dir
    self.name = name
    self.max_chunks = max_chunks
    self.checkpoint = checkpoint
    self.fallback = fallback
    self.profile = profile
    self.console = console or Console(highlight=False, soft_wrap=True)
    self.aborted = False
    """True after a second Ctrl-C: computations may still run; the process should exit."""

  def _err(self, text: str) -> None:
    print(f"{PROG} train: {text}", file=sys.stderr, flush=True)

  def run(self) -> int:
    """Trains until the run is complete, solved, stopped by Ctrl-C or `max_chunks`.

    Returns:
      The exit code: `EXIT_OK` (finished, solved, or `max_chunks`), `EXIT_INTERRUPTED` (Ctrl-C).

    Raises:
      RunError: a run-directory problem, e.g. a damaged checkpoint, or a file that cannot be
        written (disk full, permissions): the message names the run, the file and what to do;
        the last checkpoint and `metrics.jsonl` stay valid.
      ConfigError: the env or trainer refuses the config.
    """
    spec = self.spec
    setup = make_setup(spec)  # before any file is written
    self._best_member = None
    t_start = time.monotonic()
    state = initial_state(setup)
    keep = spec.options["keep_checkpoints"]
    if self.resume_dir is not None:
      run_dir = self.resume_dir
      runs.check_writable(run_dir)
      ckpts = runs.Checkpoints(run_dir, keep=keep)
      try:
        for note in ckpts.clean_leftovers():
          self.console.print(note)
        state, meta, chunk = ckpts.restore_verified(state, self.checkpoint, self.fallback,
                                                    self.console.print)
        for note in ckpts.set_aside_after(chunk):
          self.console.print(note)
      except BaseException:
        ckpts.close()
        raise
      steps = meta["env_steps"]
      self._best_member = meta.get("best_member")
      walltime0 = float(meta.get("walltime_s") or 0.0)
      last_success = meta.get("success_rate")
      if self._complete(steps, last_success):
        ckpts.close()
        self.console.print(
            f"{run_dir}: the run is complete ({steps:,} env steps"
            + (f", success {100 * last_success:.1f}%" if last_success is not None else "")
            + f"); nothing to do. To train on, pass a larger --{spec.algo}.num-timesteps.")
        return EXIT_OK
      runs.truncate_metrics(run_dir, chunk)
      self.console.print(f"resuming [bold]{run_dir}[/bold] at chunk {chunk} ({steps:,} env "
                         "steps)")
    else:
      run_dir = runs.new_run_dir(self.runs_dir, spec.algo, spec.task, self.name)
      try:
        runs.write_json(run_dir / runs.CONFIG_FILE, spec.to_json(["train", *self.command]))
        ckpts = runs.Checkpoints(run_dir, keep=keep, create=True)
        # Chunk 0, the initial state: a run directory always holds a checkpoint to resume from.
        ckpts.save(0, state, {"chunk": 0, "env_steps": 0, "walltime_s": 0.0,
                              "success_rate": None, "reason": "start"})
      except (OSError, runs.RunError) as e:
        runs.remove_new_run_dir(run_dir)  # it holds nothing of value yet
        reason = e.reason if isinstance(e, runs.WriteError) else runs.os_reason(e)
        raise runs.RunError(f"cannot start the run {run_dir}: {reason}; "
                            f"{_fix_for(reason, run_dir)} and run the command again") from None
      chunk, steps, walltime0, last_success = 0, 0, 0.0, None
      self.console.print(f"run directory [bold]{run_dir}[/bold] ({spec.algo} on {spec.task}, "
                         f"{spec.agent.num_timesteps:,} env steps at most)")
    return self._train(setup, state, run_dir, ckpts, chunk, steps, walltime0, last_success,
                       t_start)

  def _complete(self, steps: int, success: Optional[float]) -> bool:
    agent = self.spec.agent
    stop = agent.stop_success_rate
    return steps >= agent.num_timesteps or (
        stop is not None and success is not None and success >= stop)

  def _train(self, setup: Setup, state: Any, run_dir: pathlib.Path, ckpts: runs.Checkpoints,
             chunk: int, steps: int, walltime0: float, last_success: Optional[float],
             t_start: float) -> int:
    spec = self.spec
    ckpt_every = spec.options.get("checkpoint_every")
    episodes, seed, screen = eval_schedule(spec)
    evaluate_fn = setup.evaluate_fn(episodes, seed, screen)
    reporter = Reporter(self.console, spec.agent.num_timesteps, steps)
    writer = None
    saved = {"chunk": chunk, "metrics_size": runs.metrics_size(run_dir)}
    track = {"steps": steps, "success": last_success, "best_member": self._best_member}
    status = {"value": "finished"}
    max_chunks = self.max_chunks

    def on_chunk(p: loop.Progress) -> None:
      m = p.metrics
      row = {"chunk": p.chunk, "env_steps": p.env_steps}
      row.update({k: v for k, v in m.items() if k.startswith("train/")
                  and k not in ("train/env_steps", "train/sps", "train/chunk_s")})
      # A population's members (`member/<i>/train/...`, `member/<i>/eval/...`) and its best.
      row.update({k: v for k, v in m.items() if k.startswith(("member/", "population/"))})
      if "population/best_member" in m:
        track["best_member"] = int(m["population/best_member"])
      row["train/env_steps"] = float(p.env_steps)
      if p.evaluated:
        row.update({k: v for k, v in m.items() if k.startswith("eval/") and k != "eval/time_s"})
        row["eval/solved"] = float(m["eval/success_rate"] >= evaluation.SOLVE_RATE
                                   and m["eval/episodes"] >= evaluation.EVAL_EPISODES)
        row["time/eval_s"] = m["eval/time_s"]
        if not track.get("eval_compiled") and "compile/eval_s" in m:
          track["eval_compiled"] = True  # the evaluation's compile, at this session's first
          row["time/eval_compile_s"] = m["compile/eval_s"]
      row["time/chunk_s"] = m["train/chunk_s"]
      row["time/sps"] = m["train/sps"]
      row["time/walltime_s"] = walltime0 + p.walltime
      if p.session_chunks == 1:
        row["time/compile_s"] = m["compile/chunk_s"]
      runs.append_metrics(run_dir, row)
      if writer is not None:
        for k, v in row.items():
          if k not in ("chunk", "env_steps") and v is not None and math.isfinite(v):
            writer.add_scalar(k, v, global_step=p.env_steps)
        writer.flush()
      reporter.update(row)
      track["steps"] = p.env_steps
      if p.success is not None:
        track["success"] = p.success

    def should_stop(p: loop.Progress) -> bool:
      if interrupt.requested:
        status["value"] = "interrupted"
        return True
      if max_chunks is not None and p.session_chunks >= max_chunks:
        status["value"] = "paused"
        return True
      return False

    def should_save(p: loop.Progress) -> bool:
      if ckpt_every is not None:
        return p.chunk % ckpt_every == 0
      # With an evaluation, at most once per CHECKPOINT_INTERVAL_S (a DDPG `seed` run evaluates
      # after every chunk, and each checkpoint holds its 145 MB replay buffer).
      last = saved.get("time")
      return p.evaluated and (last is None or time.monotonic() - last >= CHECKPOINT_INTERVAL_S)

    def save(state: Any, p: loop.Progress) -> None:
      meta = {"chunk": p.chunk, "env_steps": p.env_steps,
              "walltime_s": walltime0 + time.monotonic() - t_start, "success_rate": p.success,
              "reason": "periodic" if should_save(p) else status["value"],
              "algo": spec.algo, "task": spec.task}
      if setup.members is not None:
        meta["best_member"] = track.get("best_member")
      ckpts.save(p.chunk, state, meta)
      saved["chunk"], saved["metrics_size"] = p.chunk, runs.metrics_size(run_dir)
      saved["time"] = time.monotonic()

    hooks = loop.Hooks(on_chunk=on_chunk, should_stop=should_stop, should_save=should_save,
                       save=save, on_phase=reporter.phase)
    try:
      writer = self._tensorboard(run_dir, steps)
      with Interrupt(lambda text: self.console.print(f"[yellow]{text}[/yellow]")) as interrupt:
        reporter.start()
        state, last = loop.run_chunks(setup.trainer, progress_fn=None, start=t_start,
                                      hooks=hooks, state=state, first_chunk=chunk,
                                      evaluate_fn=evaluate_fn, eval_at_start=False,
                                      programs=program_cache(spec, eval_episodes=episodes,
                                                             eval_seed=seed))
    except KeyboardInterrupt:  # a second Ctrl-C: no checkpoint of the running chunk
      reporter.close()
      self.aborted = True
      self._err(f"aborted; the last checkpoint is {runs.CHECKPOINT_DIR}/{saved['chunk']} of "
                f"{run_dir} (continue with: {PROG} train --resume {run_dir})")
      return EXIT_INTERRUPTED
    except Exception as e:  # disk full, permissions, the learner's own runtime errors
      reporter.close()
      # Back to the state of the last checkpoint: rows after it would be dropped by a resume.
      runs.truncate_metrics_file(run_dir, saved["metrics_size"])
      intact = (f"checkpoint {saved['chunk']} and {runs.METRICS_FILE} are intact")
      if isinstance(e, (OSError, runs.WriteError)):
        if isinstance(e, runs.WriteError):
          what, reason = e.file, e.reason
        else:
          what, reason = runs.relative(run_dir, e.filename), runs.os_reason(e)
        raise runs.RunError(
            f"run {run_dir}: cannot write {what}: {reason}; {intact}: "
            f"{_fix_for(reason, run_dir)}, then continue with {PROG} train --resume {run_dir}"
        ) from None
      if isinstance(e, (runs.RunError, ConfigError)):
        raise
      raise runs.RunError(
          f"run {run_dir}: training failed: {type(e).__name__}: "
          f"{runs.one_line(str(e), 200)}; {intact} (continue with {PROG} train --resume "
          f"{run_dir}; --debug shows the traceback)") from e
    finally:
      reporter.close()
      if writer is not None:
        try:
          writer.close()
        except Exception:
          pass
      ckpts.close()

    chunk, steps, last_success = saved["chunk"], track["steps"], track["success"]
    elapsed = walltime0 + time.monotonic() - t_start
    where = f"{run_dir / runs.CHECKPOINT_DIR / str(chunk)}"
    if status["value"] == "interrupted":
      self._err(f"interrupted: checkpoint {where} written (chunk {chunk}, {steps:,} env "
                f"steps); continue with: {PROG} train --resume {run_dir}")
      return EXIT_INTERRUPTED
    if status["value"] == "paused":
      self.console.print(f"stopped after {max_chunks} chunks (--max-chunks): checkpoint {where}; "
                         f"continue with: {PROG} train --resume {run_dir}")
      if self.profile:
        self._profile(setup, state, evaluate_fn, last, run_dir)
      return EXIT_OK
    solved = last_success is not None and last_success >= evaluation.SOLVE_RATE
    result = (f"success {100 * last_success:.1f}%" + (" (solved)" if solved else "")
              if last_success is not None else "not evaluated")
    if setup.members is not None and last_success is not None:
      best = track.get("best_member")
      result += (f" (the median of {len(setup.members)} members; the best is member {best}"
                 + (f": {setup.members[best].describe()}" if best is not None else "") + ")")
    self.console.print(f"done: {steps:,} env steps in {_duration(elapsed)}, {result}; "
                       f"checkpoint {where}")
    if self.profile:
      self._profile(setup, state, evaluate_fn, last, run_dir)
    self.console.print(f"next: {PROG} eval {run_dir}   |   {PROG} render {run_dir}")
    return EXIT_OK

  def _profile(self, setup: Setup, state: Any, evaluate_fn: Any, last: dict[str, float],
               run_dir: pathlib.Path) -> None:
    """`--profile`: the final state's chunk, piece by piece (`profiling.breakdown`)."""
    from sea_jax.agents import profiling
    self.console.print("profiling one more chunk (compiled again, without donation) ...")
    result = profiling.breakdown(setup.trainer, state, evaluate_fn)
    if "compile/chunk_s" in last:  # this session's own compile, not the profile's
      result["compile_chunk_s"] = last["compile/chunk_s"]
      result.pop("compile_phases_s")  # the profile's own compile's, partly from traces cached
    label = f"{self.spec.algo} {self.spec.task}"
    if setup.members is not None:  # a population's chunk steps every member's envs
      result["members"] = len(setup.members)
      result["env_steps_per_chunk"] *= len(setup.members)
      label += f" ({len(setup.members)} members)"
    self.console.print(profiling.format_breakdown([(label, result)]), markup=False)
    try:
      runs.write_json(run_dir / PROFILE_FILE, {"run": label, **result})
    except (OSError, runs.WriteError) as e:
      reason = e.reason if isinstance(e, runs.WriteError) else runs.os_reason(e)
      raise runs.RunError(f"run {run_dir}: cannot write {PROFILE_FILE}: {reason}; the run's "
                          "checkpoints and metrics are intact") from None
    self.console.print(f"time per piece written to {run_dir / PROFILE_FILE}")

  def _tensorboard(self, run_dir: pathlib.Path, steps: int):
    if not self.spec.options.get("tensorboard"):
      return None
    from tensorboardX import SummaryWriter
    # purge_step: TensorBoard drops events of an earlier session logged after this step.
    return SummaryWriter(logdir=str(run_dir), purge_step=steps if steps else None)


def _duration(seconds: float) -> str:
  seconds = int(round(seconds))
  h, rem = divmod(seconds, 3600)
  m, s = divmod(rem, 60)
  return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Reporter:
  """Progress while training: a live rich progress bar on a terminal, otherwise plain lines."""

  PHASES = {"compile": "compiling", "train": "training", "evaluate": "evaluating",
            "save": "saving"}

  def __init__(self, console, total: int, start: int):
    self.console = console
    self.total = total
    self.start_steps = start
    self.live = console.is_terminal
    self.progress = None
    self.task = None
    self.success: Optional[float] = None
    self.ret: Optional[float] = None
    self._last_line = 0.0
    self._sps: Optional[float] = None
    self._compiled = False

  def start(self) -> None:
    if not self.live:
      return
    from rich import progress as rp
    self.progress = rp.Progress(
        rp.SpinnerColumn(), rp.TextColumn("{task.fields[phase]:<10}"), rp.BarColumn(),
        rp.TextColumn("{task.fields[steps]} steps"), rp.TextColumn("{task.fields[sps]} steps/s"),
        rp.TextColumn("return {task.fields[ret]}"), rp.TextColumn("success {task.fields[succ]}"),
        rp.TextColumn("ETA {task.fields[eta]}"), console=self.console, transient=False)
    self.progress.start()
    self.task = self.progress.add_task(
        "train", total=self.total, completed=self.start_steps, phase="starting",
        steps=_count(self.start_steps, self.total), sps="-", ret="-", succ="-", eta="-")

  def phase(self, name: str) -> None:
    if self.progress is not None:
      self.progress.update(self.task, phase=self.PHASES.get(name, name))

  def update(self, row: dict[str, Any]) -> None:
    from sea_jax.app import plots
    if "time/compile_s" in row and not self._compiled:
      self._compiled = True
      self.console.print(f"compiled the training chunk in {row['time/compile_s']:.1f} s")
    steps = row["env_steps"]
    sps = row.get("time/sps")
    self._sps = sps if self._sps is None else 0.7 * self._sps + 0.3 * sps
    if row.get("eval/success_rate") is not None:
      self.success = row["eval/success_rate"]
    ret = plots.training_return(row)
    if ret is not None:
      self.ret = ret  # else no episode ended in this chunk: keep showing the last return
    fields = dict(steps=_count(steps, self.total), sps=f"{self._sps:,.0f}",
                  ret="-" if self.ret is None else f"{self.ret:.1f}",
                  succ="-" if self.success is None else f"{100 * self.success:.0f}%",
                  eta=_duration(max(self.total - steps, 0) / max(self._sps, 1e-9)))
    if self.progress is not None:
      self.progress.update(self.task, completed=min(steps, self.total), **fields)
      return
    now = time.monotonic()
    if "eval/success_rate" in row or now - self._last_line >= 5.0 or steps >= self.total:
      self._last_line = now
      self.console.print(f"chunk {row['chunk']} | {fields['steps']} steps | {fields['sps']} "
                         f"steps/s | return {fields['ret']} | success {fields['succ']} | "
                         f"ETA {fields['eta']}")

  def close(self) -> None:
    if self.progress is not None:
      self.progress.stop()
      self.progress = None


def _count(steps: int, total: int) -> str:
  return f"{_si(steps)}/{_si(total)}"


def _si(n: float) -> str:
  for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
    if abs(n) >= scale:
      return f"{n / scale:.2f}{unit}"
  return f"{n:.0f}"
