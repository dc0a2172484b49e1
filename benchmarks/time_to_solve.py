"""Time to solve TASK_SPEC's tasks: PPO, SAC, DDPG and TD3 against a time cap, and the classical PD.

TASK_SPEC: the time to solve is the wall-clock time from the start of the training process
(imports and compilation included) to the first evaluation that meets the solve criterion (the
deterministic policy succeeds on >= 90% of 256 evaluation episodes from the fixed seed), on a
named machine. So every (agent, task) run is its own Python process, started by this driver,
and its clock starts when the driver starts it. The driver prints a table and writes JSON with
each run's learning curve (wall time, env steps, success rate, final error at every
evaluation).

    python benchmarks/time_to_solve.py                       # all agents, both tasks, 300 s cap
    python benchmarks/time_to_solve.py --cap 60 --agents ppo --tasks reach
    python benchmarks/time_to_solve.py --agents sac --tasks reach --set num_envs=128 \
        --out /tmp/sac.json                              # a config field changed (repeatable)
    python benchmarks/time_to_solve.py --agents sac --tasks seed --no-classical --merge
                                                         # re-measure one row of the table
    python benchmarks/time_to_solve.py --agents ppo --tasks reach --seeds 0,1,2
                                                         # 3 training seeds (the default)

Learning results are over training seeds (`--seeds`, default 0,1,2: the agent config's `seed`,
one process each): a row of the table is the median over its seeds with the range [min-max] of
each figure, and how many seeds solved; an unsolved seed counts as slower than every solved one,
so the median time exists only where most seeds solved. The JSON holds the aggregated `rows`,
each seed's row (`seed_rows`) and each seed's run with its learning curve (`runs`).

Physics: TASK_SPEC's (1 ms steps, 10 per control step), computed by the env's `fused` backend by
default (`--backend`): the same MuJoCo dynamics as the `mjx` reference, about 10x faster on CPU
(`tests/test_fused.py` compares them). Training and the timed evaluations use `--backend`; the
policy that solved (or the last one) is evaluated once more on `mjx` after the run, outside the
timed part, and both results are in the JSON (`mjx_check`).

Every learner runs the library's one host loop, `sea_jax.agents.loop.run_chunks`, on its
module's `make_trainer(config, env)` functions: `init`, then the training chunk compiled ahead of
time (its compile time is a column of the table), then chunks, with TASK_SPEC's evaluation
(`loop.task_spec_evaluation` on the task's full-length env, compiled by XLA beside the chunk) whenever `--eval-interval` seconds of training have passed since the last one
(the loop's hooks). Evaluations count in the time, like everything else. The run
stops at the first solving evaluation or at the cap (an evaluation that starts before the cap
is finished and counted only if it ends before the cap). `ppo_brax` (not in the default set)
runs Brax's own `ppo.train` loop (`sea_jax.agents.ppo.train_brax`) for comparison; its
evaluation points are Brax's `num_evals`, and its compile time is not separable.

The classical row is `sea_jax.envs.baselines.make_classical_policy` (Tomei's PD with a quintic
reference), evaluated the same way: the reference a learned controller is measured against.

XLA's persistent compilation cache is switched off in the runs, so compile times are real.
"""

from __future__ import annotations

import time

_T_IMPORT = time.time()  # the worker's clock, when it is one, starts before its imports

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
from typing import Any, Optional

AGENTS = ("ppo", "sac", "ddpg", "td3")
OPTIONAL_AGENTS = ("ppo_brax", "dmp", "demo_dpg", "demo_dpg_linear", "demo_dpg_no_demo_phase",
                   "demo_dpg_learn_dmp", "ddpg_guided", "td3_guided", "ddpg_mdgps",
                   "demo_dpg_guided")
TASKS = ("seed", "reach", "reach-payload", "insert")
DEFAULT_TASKS = ("seed", "reach")  # TASK_SPEC v2's tasks on request: --tasks reach-payload,insert
RESULTS = pathlib.Path(__file__).resolve().parent / "results"
EVAL_INTERVAL = 2.0
"""Default seconds of training between evaluations (`--eval-interval`)."""
EVAL_SHARE = 0.1
"""Default largest share of the time for evaluations (`--eval-share`, `eval_wait`)."""
EVAL_SCREEN = 64
"""Default episodes of an evaluation's screen (`--eval-screen`, `loop.task_spec_evaluation`'s
`screen`, as `sea-jax train`'s): a policy far from solving costs a fraction of an evaluation, so
evaluations can come often; a solve is still only ever declared on all 256 episodes."""

# --------------------------------------------------------------------------------------------
# Agent settings per task. Everything not named here is the module's default.
# --------------------------------------------------------------------------------------------


ACTION_MODES = {"seed": "torque", "reach": "position", "reach-payload": "position",
                "insert": "position"}
"""The learners' action mode per task. `seed` (the source paper's task) in torque mode: in
position mode its goal, the zero pose, is the reference an untrained policy already outputs, so it
would measure nothing. `reach` in position mode (the env's default). The classical controller
always drives position mode (it is a reference generator for the env's internal PD). `insert`
(contacts) in position mode: its baselines and demonstration act through the internal position
controller."""


def task_defaults(agent: str, task: str) -> tuple[dict[str, Any], dict[str, Any]]:
  """`(env fields, agent fields)` that `sea-jax train` starts the agent on for the task
  (`registry.task_defaults`: the task's shorter training episodes and the algorithm's own
  settings for it, `registry.ALGOS[agent].task_settings`), for the algorithms of
  `registry.ALGOS`; not the guided, demonstration or Brax-PPO rows: `({}, {})`."""
  from sea_jax.agents import registry
  return registry.task_defaults(agent, task)


def env_config(agent: str, task: str, backend: str,
               overrides: Optional[dict[str, Any]] = None):
  """The env of a run: TASK_SPEC's task in the action mode of `ACTION_MODES` (position mode for
  the classical controller), on `backend`, with the time unobserved where the agent trains on
  shorter episodes (`task_defaults`); a task with contacts (`insert`) always on MJX (the
  fused backend refuses contacts); `overrides` (`--env-set FIELD=VALUE`, e.g.
  `observe_time=True`) applied last, to the training and the evaluation env alike."""
  from sea_jax.envs import env as env_lib
  demo = agent == "dmp" or agent.startswith("demo_dpg")  # the DMP drives the position mode
  mode = "position" if agent == "classical" or demo else ACTION_MODES[task]
  if task in env_lib.CONTACT_TASKS:
    backend = "mjx"
  config = env_lib.EnvConfig(task=task, action_mode=mode, backend=backend,
                             **task_defaults(agent, task)[0])
  return with_overrides(config, overrides, "--env-set") if overrides else config


def agent_config(agent: str, task: str, overrides: Optional[dict[str, Any]] = None):
  """The agent's config for a task (long `num_timesteps`: the cap ends the run), with
  `overrides` (`--set FIELD=VALUE`) applied last.

  Over the settings below, `task_defaults` (e.g. `seed`'s 360-step episodes for PPO, SAC, DDPG
  and TD3, the env config leaving the time unobserved, and DDPG's and TD3's own `seed`
  settings in `registry.ALGOS`). PPO and SAC: the modules' defaults (tuned on `reach` in
  position mode); on `seed` in torque mode, PPO's `ppo.TORQUE_SETTINGS` (each torque held for 5
  control steps instead of 20, 8 SGD passes instead of 16; SAC's default target entropy follows
  the action mode by itself, `sac.default_target_entropy`). DDPG and TD3: the DDPG
  module's `SEA_SETTINGS`; `ddpg_guided` and `td3_guided` its `GUIDED_SETTINGS` (guided
  exploration, `sea_jax.agents.guided`), `ddpg_mdgps` its `MDGPS_SETTINGS` (the trust region around
  the linearized actor, mirror-descent GPS). The learning-from-demonstration rows
  (`sea_jax.agents.demo_dpg`, in position mode, their policy acting in `demo_dpg.policy_env(config, env, params)`): `demo_dpg`
  its defaults (deep), `demo_dpg_linear` the linear variant, `demo_dpg_no_demo_phase` without
  the critic's demonstration phase, `demo_dpg_learn_dmp` with DMP updates, `demo_dpg_guided`
  its `GUIDED_SETTINGS` (guided exploration, the actor `DMP + residual`; a guided agent's chunk is
  one episode's decisions on every task), and `dmp` the DMP
  alone (the actor never moves, so every evaluation is the DMP's).
  """
  long = dict(num_timesteps=200_000_000)
  if agent in ("ppo", "ppo_brax"):
    from sea_jax.agents import ppo
    if ACTION_MODES[task] == "torque":
      config = ppo.PPOConfig(**ppo.TORQUE_SETTINGS, **long)
    else:
      config = ppo.PPOConfig(**long)
  elif agent == "dmp" or agent.startswith("demo_dpg"):
    from sea_jax.agents import demo_dpg
    variant = {"dmp": {"demo_phase_steps": 2**31 - 1}, "demo_dpg": {},
               "demo_dpg_linear": {"variant": "linear"},
               "demo_dpg_no_demo_phase": {"demo_phase_steps": 0},
               "demo_dpg_learn_dmp": {"learn_dmp": True},
               "demo_dpg_guided": dict(demo_dpg.GUIDED_SETTINGS)}[agent]
    config = demo_dpg.DemoDPGConfig(**{**long, **variant})
  elif agent == "sac":
    from sea_jax.agents import sac
    config = sac.SACConfig(**long)
  else:
    from sea_jax.agents import ddpg
    settings = (ddpg.GUIDED_SETTINGS if agent.endswith("_guided") else
                ddpg.MDGPS_SETTINGS if agent.endswith("_mdgps") else ddpg.SEA_SETTINGS)
    config = ddpg.DDPGConfig(**{**settings, "td3": agent.startswith("td3"), **long})
  if getattr(config, "exploration", "noise") == "guided":
    # One iteration (an episode of every env) per chunk on every task: `insert`'s 3 s episodes
    # have 60 decisions at action_repeat 5, where the settings' 100 are `reach-payload`'s 5 s.
    from sea_jax.envs import env as env_lib
    horizon = env_lib.EnvConfig(task=task).horizon
    config = dataclasses.replace(config, steps_per_chunk=horizon // config.action_repeat)
  config = dataclasses.replace(config, **task_defaults(agent, task)[1])
  return with_overrides(config, overrides) if overrides else config


def with_overrides(config, overrides: dict[str, Any], flag: str = "--set"):
  """`config` with `overrides` (`--set FIELD=VALUE` items, or `flag`'s; `a.b` names field `b`
  of the dataclass in field `a`), each checked by the config's own validation."""
  # Sequences arrive as JSON lists from the driver; the configs take tuples.
  overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
  return _replace_fields(config, overrides, flag=flag)


def _replace_fields(config, overrides: dict[str, Any], prefix: str = "", flag: str = "--set"):
  """`config` with `overrides` set; `a.b` names field `b` of the dataclass in field `a`."""
  fields = {f.name for f in dataclasses.fields(config)}
  nested: dict[str, dict[str, Any]] = {}
  flat = {}
  for key, value in overrides.items():
    head, dot, rest = key.partition(".")
    if head not in fields:
      raise ValueError(f"{flag}: {type(config).__name__} has no field {prefix + head!r}; "
                       f"its fields: {sorted(fields)}")
    if dot:
      if not dataclasses.is_dataclass(getattr(config, head)):
        raise ValueError(f"{flag}: {prefix + head!r} is not a dataclass, so {prefix + key!r} "
                         f"names nothing")
      nested.setdefault(head, {})[rest] = value
    else:
      flat[head] = value
  for head, sub in nested.items():
    flat[head] = _replace_fields(getattr(config, head), sub, f"{prefix}{head}.", flag)
  return dataclasses.replace(config, **flat)


def parse_overrides(items: list[str], flag: str = "--set",
                    example: str = "num_envs=256") -> dict[str, Any]:
  """`--set FIELD=VALUE` items (or `flag`'s, `example` the item its error shows) as a dict; VALUE
  is a Python literal (`3`, `1e-3`, `(64, 64)`, `None`) or else a string."""
  import ast
  out = {}
  for item in items:
    name, sep, text = item.partition("=")
    if not sep or not all(part.isidentifier() for part in name.split(".")):
      raise ValueError(f"{flag}: got {item!r}, expected FIELD=VALUE, e.g. {example}")
    try:
      out[name] = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      out[name] = text
  return out


def agent_module(agent: str):
  import importlib
  name = {"ppo": "ppo", "ppo_brax": "ppo", "sac": "sac", "ddpg": "ddpg", "td3": "ddpg",
          "ddpg_guided": "ddpg", "td3_guided": "ddpg", "ddpg_mdgps": "ddpg", "dmp": "demo_dpg"}.get(
              agent, "demo_dpg" if agent.startswith("demo_dpg") else None)
  return importlib.import_module(f"sea_jax.agents.{name}")


# --------------------------------------------------------------------------------------------
# Worker: one run in its own process.
# --------------------------------------------------------------------------------------------


class Curve:
  """A run's record, rewritten to disk after every point so that a killed run keeps its curve."""

  def __init__(self, path: pathlib.Path, start: float, **info: Any):
    self.path, self.start = path, start
    self.data: dict[str, Any] = {**info, "curve": []}
    self.write()

  def now(self) -> float:
    return time.time() - self.start

  def add(self, **point: Any) -> None:
    self.data["curve"].append(point)
    self.write()

  def set(self, **info: Any) -> None:
    self.data.update(info)
    self.write()

  def write(self) -> None:
    tmp = self.path.with_suffix(".tmp")
    tmp.write_text(json.dumps(self.data, indent=1, default=float))
    os.replace(tmp, self.path)


def worker(args: argparse.Namespace) -> None:
  """Trains one agent on one task until it solves or the cap is reached (see the module doc)."""
  start = args.start if args.start else _T_IMPORT
  curve = Curve(pathlib.Path(args.curve), start, agent=args.agent, task=args.task, cap_s=args.cap)
  from sea_jax.app import cli
  cli.tune_gc()  # as `sea-jax train` runs
  import jax
  jax.config.update("jax_compilation_cache_dir", None)  # real compile times
  from sea_jax.agents import loop, parallel
  from sea_jax.envs import env as env_lib
  from sea_jax.envs import make
  from sea_jax.envs import evaluation
  curve.set(imported_s=curve.now(), jax_version=jax.__version__,
            device=str(jax.devices()[0].device_kind), num_devices=jax.device_count())

  env_overrides = json.loads(args.env_overrides)
  task_env = make.make_env(env_config(args.agent, args.task, args.backend, env_overrides))
  curve.set(backend=task_env.config.backend)
  if args.agent == "classical":
    return _classical(curve, task_env)

  config = agent_config(args.agent, args.task, json.loads(args.overrides))
  train_env = make.make_env(env_config(args.agent, args.task, args.backend, env_overrides))
  module = agent_module(args.agent)
  if args.agent == "ppo_brax":
    curve.set(config=_jsonable(dataclasses.asdict(config)),
              env_config=_jsonable(dataclasses.asdict(train_env.config)))
    return _ppo_brax(curve, module, config, train_env, task_env, args.cap)
  timed_training(curve, args, module, config, train_env, task_env)


CONTACT_KEYS = ("peak_contact_force_median", "peak_contact_force_max")
"""Evaluation figures of a task with contacts (`insert`): the episodes' peak contact normal force
on the sphere, N (median and max over the 256 episodes)."""


def score(metrics) -> dict[str, float]:
  """A curve's point from TASK_SPEC's evaluation metrics (`loop.evaluation_metrics`), with the
  contact forces where the task has them."""
  keys = ("success_rate", "final_error_median", "final_error_p90", "final_speed_median",
          "return_mean", "action_saturation")
  keys += tuple(k for k in CONTACT_KEYS if f"eval/{k}" in metrics)
  return {k: float(metrics[f"eval/{k}"]) for k in keys}


def timed_training(curve: "Curve", args: argparse.Namespace, module, config, train_env,
                   task_env, mjx_check: bool = True, training_clock: bool = False) -> None:
  """Trains `module.make_trainer(config, train_env)` under the clock (see the module doc),
  scoring on `task_env`, until the first solving evaluation or `args.cap`; then, outside the
  timed part, the profile (`args.profile`) and the final policy on MJX (`mjx_check`).

  `training_clock`: the clock (the cap, every point's `wall_s`) restarts at the first training
  chunk, so imports and the chunk's compile are not counted (`ready_s` keeps when it started,
  from the process start)."""
  import jax
  from sea_jax.agents import loop, parallel
  from sea_jax.envs import evaluation
  from sea_jax.envs import make
  curve.set(config=_jsonable(dataclasses.asdict(config)),
            env_config=_jsonable(dataclasses.asdict(train_env.config)))
  trainer = module.make_trainer(config, train_env)
  # The one host loop (sea_jax.agents.loop.run_chunks): it compiles the chunk ahead of time (a
  # column of the table) and the evaluation beside it, in a thread; the hooks
  # below make its evaluations timed (every --eval-interval s of training) and stop it at the
  # first solving evaluation or at the cap.
  evaluate_fn = loop.task_spec_evaluation(task_env, trainer.make_policy,
                                          evaluation.EVAL_EPISODES, evaluation.EVAL_SEED,
                                          trainer.policy_env, screen=args.eval_screen)
  clock = {"last_eval_end": None, "stop": False, "last_eval_s": 0.0}

  def on_phase(phase):
    if phase == "train" and clock["last_eval_end"] is None:
      curve.set(ready_s=curve.now())
      if training_clock:
        curve.start = time.time()
        curve.set(clock="training")
      clock["last_eval_end"] = curve.now()

  def on_chunk(p):
    if p.session_chunks == 1:
      curve.set(compile_chunk_s=p.metrics["compile/chunk_s"])

  def should_evaluate(p):
    now = curve.now()
    return now < args.cap and now - clock["last_eval_end"] >= eval_wait(
        args.eval_interval, args.eval_share, clock["last_eval_s"])

  def on_eval(p):
    end = curve.now()
    if "compile_eval_s" not in curve.data:
      curve.set(compile_eval_s=p.metrics["compile/eval_s"], eval_ready_s=end)
    if end > args.cap:  # the evaluation ran past the cap: it does not count
      clock["stop"] = True
      return
    clock["last_eval_end"], clock["last_eval_s"] = end, p.metrics["eval/time_s"]
    result = score(p.metrics)
    episodes = int(p.metrics["eval/episodes"])
    curve.add(wall_s=end, env_steps=p.env_steps, chunks=p.chunk, eval_s=p.metrics["eval/time_s"],
              episodes=episodes, **result)
    # Solved only on all 256 episodes (a screened-out evaluation has fewer, and a lower rate).
    if result["success_rate"] >= evaluation.SOLVE_RATE and episodes == evaluation.EVAL_EPISODES:
      clock["stop"] = True

  def should_stop(p):
    started = clock["last_eval_end"] is not None or not training_clock
    return clock["stop"] or (started and curve.now() >= args.cap)

  hooks = loop.Hooks(on_chunk=on_chunk, on_eval=on_eval, should_stop=should_stop,
                     should_evaluate=should_evaluate, on_phase=on_phase)
  state, _ = loop.run_chunks(trainer, start=time.monotonic(), hooks=hooks,
                             evaluate_fn=evaluate_fn, eval_at_start=False)
  curve.set(finished_s=curve.now())
  if args.profile:  # outside the timed part: the last state's chunk, piece by piece
    from sea_jax.agents import profiling
    result = profiling.breakdown(trainer, state, evaluate_fn)
    result["compile_chunk_s"] = curve.data.get("compile_chunk_s", result["compile_chunk_s"])
    curve.set(breakdown=result)
  if mjx_check and task_env.config.backend != "mjx":
    # Outside the timed part: the final policy on the reference backend.
    mjx_env = make.make_env(dataclasses.replace(task_env.config, backend="mjx"))
    mjx_eval = loop.task_spec_evaluation(mjx_env, trainer.make_policy, evaluation.EVAL_EPISODES,
                                         evaluation.EVAL_SEED, trainer.policy_env)
    metrics = parallel.to_host(jax.jit(mjx_eval)(trainer.policy_params(state)))
    curve.set(mjx_check={"backend": "mjx", **score(metrics)}, mjx_check_of_last=True)


def _classical(curve: Curve, task_env) -> None:
  import jax
  from sea_jax.envs import baselines
  from sea_jax.envs import evaluation
  from sea_jax.envs import make
  from sea_jax.envs import env as env_lib
  policy = evaluation.state_policy(baselines.make_classical_policy(task_env))
  t0 = curve.now()
  s = jax.jit(lambda: evaluation.evaluate(task_env, policy))().summary()
  curve.add(wall_s=curve.now(), env_steps=0, eval_s=curve.now() - t0,
            success_rate=s["success_rate"], final_error_median=s["final_error_median"],
            final_error_p90=s["final_error_p90"], final_speed_median=s["final_speed_median"],
            return_mean=s["return_mean"])
  curve.set(finished_s=curve.now())
  if task_env.config.backend != "mjx":
    mjx_env = make.make_env(dataclasses.replace(task_env.config, backend="mjx"))
    policy = evaluation.state_policy(baselines.make_classical_policy(mjx_env))
    s = jax.jit(lambda: evaluation.evaluate(mjx_env, policy))().summary()
    curve.set(mjx_check={"backend": "mjx", "success_rate": s["success_rate"],
                         "final_error_median": s["final_error_median"]})


def _ppo_brax(curve: Curve, module, config, train_env, task_env, cap: float) -> None:
  # Brax's loop evaluates num_evals times over num_timesteps; pick num_timesteps that the cap
  # allows at the speed of this machine is not knowable beforehand, so use a fixed budget.
  config = dataclasses.replace(config, num_timesteps=int(os.environ.get(
      "PPO_BRAX_STEPS", 4_000_000)), eval_every=4)

  from sea_jax.envs import evaluation
  solve_rate = evaluation.SOLVE_RATE

  class Stop(Exception):
    pass

  def progress(step, metrics):
    wall = curve.now()
    if wall > cap:
      raise Stop
    curve.add(wall_s=wall, env_steps=int(step),
              success_rate=metrics["eval/success_rate"],
              final_error_median=metrics["eval/final_error_median"],
              final_error_p90=metrics["eval/final_error_p90"],
              final_speed_median=metrics["eval/final_speed_median"],
              return_mean=metrics["eval/episode_reward"])
    if metrics["eval/success_rate"] >= solve_rate:
      raise Stop

  try:
    module.train_brax(config, train_env, progress_fn=progress, eval_env=task_env)
  except Stop:
    pass
  curve.set(finished_s=curve.now())


def _jsonable(tree: Any) -> Any:
  if isinstance(tree, dict):
    return {k: _jsonable(v) for k, v in tree.items()}
  if isinstance(tree, (list, tuple)):
    return [_jsonable(v) for v in tree]
  if isinstance(tree, (int, float, str, bool)) or tree is None:
    return tree
  return repr(tree)


# --------------------------------------------------------------------------------------------
# Driver.
# --------------------------------------------------------------------------------------------


def episode_length(run: dict[str, Any]) -> int:
  """Env steps of one training episode of a run: the agent config's time limit
  (`RunConfig.episode_length`, `--set episode_length=L`), else its env config's, else its task's
  default."""
  from sea_jax.envs import env as env_lib
  config = run.get("env_config") or {}
  return ((run.get("config") or {}).get("episode_length") or config.get("episode_length")
          or env_lib.TASK_EPISODE_LENGTH[config.get("task", run["task"])])


def summarize(run: dict[str, Any]) -> dict[str, Any]:
  """The table row of a run's record."""
  from sea_jax.envs import evaluation
  points = run.get("curve", [])
  # Evaluations of all 256 episodes (a screened-out one has only its screen's: `episodes`).
  whole = [p for p in points if p.get("episodes", evaluation.EVAL_EPISODES)
           == evaluation.EVAL_EPISODES]
  solved = [p for p in whole if p["success_rate"] >= evaluation.SOLVE_RATE]
  best = max(whole or points, key=lambda p: (p["success_rate"], -p["final_error_median"]),
             default=None)
  at = solved[0] if solved else (points[-1] if points else None)
  steps = at["env_steps"] if at else None
  return {
      "agent": run["agent"], "task": run["task"], "solved": bool(solved),
      "time_to_solve_s": solved[0]["wall_s"] if solved else None,
      "env_steps": steps,
      "episodes": steps / episode_length(run) if steps is not None else None,
      "best_success_rate": best["success_rate"] if best else None,
      # The solving (or last) evaluation's success: what the run reached, where it did not solve.
      "last_success_rate": at["success_rate"] if at else None,
      "final_error_median": best["final_error_median"] if best else None,
      "compile_chunk_s": run.get("compile_chunk_s"),
      "mjx_check_success_rate": (run.get("mjx_check") or {}).get("success_rate"),
      "evaluations": len(points),
      "whole_evaluations": len(whole),
      # The solving (or last) evaluation's contact forces, on a task with contacts.
      **{k: at.get(k) if at else None for k in CONTACT_KEYS},
      "status": run.get("status", "ok"),
  }


def aggregate(rows: list[dict[str, Any]], extra_keys: tuple[str, ...] = ()
              ) -> list[dict[str, Any]]:
  """One row per (agent, task) over its seeds' rows (`summarize`), in their order: `seeds`,
  `solved_seeds`, `solved` (a majority solved), and for each figure (and each of `extra_keys`)
  its median and `*_range` `[min, max]` over the seeds that have it; `time_to_solve_s` counts an
  unsolved seed as slower than every solved one (None where most seeds did not solve)."""
  import numpy as np

  groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
  for r in rows:
    groups.setdefault((r["agent"], r["task"]), []).append(r)
  out = []
  for (agent, task), group in groups.items():
    n, solved = len(group), [r for r in group if r["solved"]]
    row = {"agent": agent, "task": task, "seeds": [r.get("seed") for r in group],
           "solved_seeds": len(solved), "solved": 2 * len(solved) > n,
           "status": ", ".join(sorted({r["status"] for r in group}))}
    times = sorted(r["time_to_solve_s"] for r in solved)
    row["time_to_solve_s"] = (float(np.median(times + [float("inf")] * (n - len(solved))))
                              if row["solved"] else None)
    row["time_to_solve_s_range"] = [times[0], times[-1]] if solved and len(solved) == n else (
        [times[0], None] if solved else None)
    for key in ("env_steps", "episodes", "best_success_rate", "last_success_rate",
                "final_error_median",
                "compile_chunk_s", "mjx_check_success_rate", "evaluations") + CONTACT_KEYS + (
                    extra_keys):
      values = [r[key] for r in group if r.get(key) is not None]
      row[key] = float(np.median(values)) if values else None
      row[f"{key}_range"] = [min(values), max(values)] if values else None
    if row["env_steps"] is not None:
      row["env_steps"] = int(row["env_steps"])
    out.append(row)
  return out


def _load() -> str:
  try:
    with open("/proc/loadavg") as f:
      return " ".join(f.read().split()[:3])
  except OSError:
    return "unknown"


def parse_list(parser: argparse.ArgumentParser, flag: str, text: str,
               allowed: tuple[str, ...]) -> list[str]:
  """The comma-separated names of `flag`, each checked against `allowed` (else exit 2)."""
  names = [x for x in text.split(",") if x]
  for name in names:
    if name not in allowed:
      parser.error(f"{flag}: got {name!r}, allowed {allowed}")
  return names


def parse_seeds(parser: argparse.ArgumentParser, text: str) -> list[int]:
  """`--seeds`: distinct comma-separated integers >= 0 (else exit 2)."""
  try:
    seeds = [int(x) for x in text.split(",") if x.strip()]
  except ValueError:
    parser.error(f"--seeds: got {text!r}, expected comma-separated integers, e.g. 0,1,2")
  if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
    parser.error(f"--seeds: got {text!r}, expected distinct integers >= 0, e.g. 0,1,2")
  return seeds


def run_pinned(jobs: list[Any], parallel: int, run: Any) -> list[Any]:
  """`[run(job, cpus) for job in jobs]`, `parallel` at a time: with more than one, each run is
  pinned to its own CPU core (`cpus`, a set); with one, `cpus` is None (every core)."""
  import concurrent.futures
  cores = sorted(os.sched_getaffinity(0))
  if parallel > len(cores):
    raise ValueError(f"--parallel: got {parallel}, this machine has {len(cores)} core(s)")
  slots = [{cores[i]} for i in range(parallel)] if parallel > 1 else [None]
  free = list(range(len(slots)))

  def one(job):
    slot = free.pop()
    try:
      return run(job, slots[slot])
    finally:
      free.append(slot)

  with concurrent.futures.ThreadPoolExecutor(len(slots)) as pool:
    return list(pool.map(one, jobs))


def format_range(row: dict[str, Any], key: str, spec: str, scale: float = 1.0,
                 unit: str = "") -> str:
  """`row[key]` (a median over seeds) for a Markdown table, with its `[min-max]` over the seeds
  where they differ (`>cap` for a seed that did not get there); `-` where there is none."""
  value, span = row.get(key), row.get(f"{key}_range")
  if value is None:
    return "-"
  text = format(value * scale, spec) + unit
  if span and len(row.get("seeds") or []) > 1 and span[0] != span[1]:
    text += " [" + "-".join(format(x * scale, spec) if x is not None else ">cap"
                            for x in span) + "]"
  return text


def eval_wait(interval: float, share: float, last_eval_s: float) -> float:
  """Seconds of training before the next evaluation: `interval`, or longer where the last
  evaluation took so long that evaluations would be more than `share` of the time (0: always
  `interval`). With a screen, a far-off policy's evaluations are short and come every
  `interval`; once the screen passes, the whole evaluations are about 4x longer and come less
  often, instead of taking a quarter of the time while the policy closes in."""
  if share <= 0:
    return interval
  return max(interval, last_eval_s * (1.0 - share) / share)


def run_one(agent: str, task: str, cap: float, eval_interval: float, backend: str,
            curve_path: pathlib.Path, overrides: dict[str, Any], profile: bool = False,
            script: str = __file__, cpus: Optional[set[int]] = None,
            cache_dir: Optional[str] = None, eval_screen: int = 0,
            eval_share: float = 0.0,
            env_overrides: Optional[dict[str, Any]] = None) -> dict[str, Any]:
  """Starts the worker process of one run (`script --worker ...`, this one's by default) and
  waits for it (at most the cap and a grace, and a grace for compiles); `cpus` pins it to
  those CPU cores; `cache_dir` is the persistent compilation cache of a worker that uses one
  (`SEA_JAX_CACHE_DIR`; off by default); `env_overrides` the `--env-set` items of its envs."""
  start = time.time()
  cmd = [sys.executable, os.path.abspath(script), "--worker", "--agent", agent, "--task", task,
         "--cap", str(cap), "--eval-interval", str(eval_interval), "--backend", backend,
         "--curve", str(curve_path), "--overrides", json.dumps(overrides),
         "--env-overrides", json.dumps(env_overrides or {}),
         "--start", repr(start), "--eval-screen", str(eval_screen), "--eval-share", str(eval_share)
         ] + (["--profile"] if profile else [])
  env = dict(os.environ)
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  env["SEA_JAX_CACHE_DIR"] = cache_dir or "off"
  grace = 120.0 if cache_dir is None else 240.0  # a training clock's cap starts after compiles
  status = "ok"
  with open(curve_path.with_suffix(".log"), "w") as log:
    pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, preexec_fn=pin)
    try:
      proc.wait(timeout=cap + grace)
    except subprocess.TimeoutExpired:
      proc.kill()
      proc.wait()
      status = "killed at cap + grace"
  if proc.returncode not in (0, None) and status == "ok":
    status = f"exit code {proc.returncode}"
  run = json.loads(curve_path.read_text()) if curve_path.exists() else {
      "agent": agent, "task": task, "curve": []}
  if status != "ok":
    run["log_tail"] = curve_path.with_suffix(".log").read_text()[-3000:]
  run["status"] = "reference (no training)" if agent == "classical" and status == "ok" else status
  run["process_wall_s"] = time.time() - start
  return run


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--cap", type=float, default=300.0, help="time cap per run, s")
  parser.add_argument("--agents", default=",".join(AGENTS),
                      help=f"comma-separated, of {AGENTS + OPTIONAL_AGENTS}")
  parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS),
                      help=f"comma-separated, of {TASKS} (default {','.join(DEFAULT_TASKS)})")
  parser.add_argument("--eval-interval", type=float, default=EVAL_INTERVAL,
                      help="seconds of training between evaluations")
  parser.add_argument("--eval-screen", type=int, default=EVAL_SCREEN,
                      help="episodes of each evaluation's screen, a divisor of 256 (the rest "
                           "run only if these succeed at evaluation.screen_threshold; 0: every "
                           "evaluation runs all 256)")
  parser.add_argument("--eval-share", type=float, default=EVAL_SHARE,
                      help="largest share of the time that evaluations may take: after a long "
                           "evaluation the next waits longer than --eval-interval (0: never)")
  parser.add_argument("--backend", default="fused", choices=("fused", "mjx"),
                      help="physics backend of the training and evaluation envs")
  parser.add_argument("--out", default=str(RESULTS / "time_to_solve.json"))
  parser.add_argument("--no-classical", action="store_true", help="skip the classical rows")
  parser.add_argument("--merge", action="store_true",
                      help="replace only these runs' rows in an existing --out (same cap, eval "
                           "interval and backend), keeping the others")
  parser.add_argument("--seeds", default="0,1,2",
                      help="comma-separated training seeds (the agent config's `seed`), one run "
                           "each; the table gives the median and range over them")
  parser.add_argument("--profile", action="store_true",
                      help="after each run (outside its timing), time one more chunk piece by "
                           "piece (sea_jax.agents.profiling) and print a breakdown table")
  parser.add_argument("--parallel", type=int, default=1,
                      help="runs at a time; with more than one, each run is pinned to its own "
                           "CPU core (the table's times are then one core's)")
  parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                      help="override a field of the agents' configs (repeatable), e.g. "
                           "--set num_envs=256 --set 'hidden_sizes=(64, 64)'")
  parser.add_argument("--env-set", action="append", default=[], metavar="FIELD=VALUE",
                      help="override a field of the runs' env config (sea_jax.envs.env.EnvConfig,"
                           " training and evaluation alike; repeatable), e.g. "
                           "--env-set observe_time=False")
  # Worker arguments (one run, started by the driver).
  parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  parser.add_argument("--agent", help=argparse.SUPPRESS)
  parser.add_argument("--task", help=argparse.SUPPRESS)
  parser.add_argument("--curve", help=argparse.SUPPRESS)
  parser.add_argument("--start", type=float, default=None, help=argparse.SUPPRESS)
  parser.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
  parser.add_argument("--env-overrides", default="{}", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    worker(args)
    return 0

  agents = parse_list(parser, "--agents", args.agents, AGENTS + OPTIONAL_AGENTS)
  tasks = parse_list(parser, "--tasks", args.tasks, TASKS)
  seeds = parse_seeds(parser, args.seeds)
  if not (0 <= args.eval_screen < 256 and (args.eval_screen == 0 or 256 % args.eval_screen == 0)):
    parser.error(f"--eval-screen: got {args.eval_screen}, must be 0 (off) or a divisor of the "
                 "256 episodes below them (1, 2, 4, ..., 128)")
  if not 0 <= args.eval_share < 1:
    parser.error(f"--eval-share: got {args.eval_share}, must be in [0, 1) (0: off)")
  if not 1 <= args.parallel <= len(os.sched_getaffinity(0)):
    parser.error(f"--parallel: got {args.parallel}, must be 1 to the "
                 f"{len(os.sched_getaffinity(0))} core(s) this process may use")
  try:  # checked here, before any run starts
    overrides = parse_overrides(args.set)
    if "seed" in overrides:
      raise ValueError("--set seed=...: the training seeds are --seeds")
    env_overrides = parse_overrides(args.env_set, "--env-set", "observe_time=False")
    for a in agents:
      for t in tasks:
        agent_config(a, t, overrides)
        env_config(a, t, args.backend, env_overrides)
  except (ValueError, TypeError) as e:
    parser.error(str(e))
  out = pathlib.Path(args.out)
  earlier = None
  if args.merge:
    try:
      earlier = json.loads(out.read_text())
    except (OSError, ValueError) as e:
      parser.error(f"--merge: cannot read {out}: {e}")
    for key, value in (("cap_s", args.cap), ("eval_interval_s", args.eval_interval),
                       ("backend", args.backend), ("eval_screen", args.eval_screen),
                       ("eval_share", args.eval_share)):
      if earlier.get(key, 0 if key in ("eval_screen", "eval_share") else None) != value:
        parser.error(f"--merge: {out} has {key}={earlier.get(key)!r}, this run {value!r}; "
                     "merged rows must be measured alike")
  out.parent.mkdir(parents=True, exist_ok=True)
  # Each run's record and log while it runs; the records end up in `out`, a failed run's log tail
  # with them.
  work = pathlib.Path(tempfile.mkdtemp(prefix="time_to_solve_"))
  print(f"run records and logs in {work}", flush=True)

  machine = {"platform": platform.platform(), "processor": platform.processor(),
             "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
             "python": platform.python_version(), "load_at_start": _load()}
  runs = []
  # The classical controller has no training seed: one run per task.
  jobs = [("classical", t, None) for t in tasks if not args.no_classical]
  # Nor does the DMP alone (its actor never moves: every seed evaluates the same DMP).
  jobs += [(a, t, None if a == "dmp" else seed) for a in agents for t in tasks
           for seed in (seeds[:1] if a == "dmp" else seeds)]

  def one(job, cpus):
    agent, task, seed = job
    load = _load()
    print(f"[{time.strftime('%H:%M:%S')}] {agent} on {task}"
          f"{'' if seed is None else f', seed {seed}'} (load {load}"
          f"{'' if cpus is None else f', core {sorted(cpus)}'}) ...", flush=True)
    run_overrides = {} if agent == "classical" else {
        **overrides, **({} if seed is None else {"seed": seed})}
    run = run_one(agent, task, args.cap, args.eval_interval, args.backend,
                  work / f"{agent}_{task}_{seed}.json", run_overrides, args.profile, cpus=cpus,
                  eval_screen=args.eval_screen, eval_share=args.eval_share,
                  env_overrides=env_overrides)
    run["seed"] = seed
    run["load_before"], run["load_after"] = load, _load()
    run["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
    run["overrides"] = run_overrides
    run["env_overrides"] = env_overrides
    run["cpus"] = None if cpus is None else sorted(cpus)
    row = summarize(run)
    print(f"  {agent} on {task}, seed {seed}: solved={row['solved']} "
          f"time={row['time_to_solve_s']} best={row['best_success_rate']} "
          f"status={row['status']}", flush=True)
    return run

  runs = run_pinned(jobs, args.parallel, one)
  machine["load_at_end"] = _load()
  machine["parallel"] = args.parallel
  record = machine  # the JSON's machine record; the table's line names this call's machine

  if earlier is not None:  # a merged (agent, task) replaces all of its earlier seeds
    new = {(r["agent"], r["task"]) for r in runs}
    runs = [r for r in earlier["runs"] if (r["agent"], r["task"]) not in new] + runs
    order = {a: i for i, a in enumerate(("classical",) + AGENTS + OPTIONAL_AGENTS)}
    runs.sort(key=lambda r: (order.get(r["agent"], len(order)), TASKS.index(r["task"]),
                             r.get("seed") or 0))
    record = {**earlier["machine"], "merged": earlier["machine"].get("merged", []) + [
        {**machine, "runs": sorted(f"{a} {t}" for a, t in new)}]}
  seed_rows = [{**summarize(r), "seed": r.get("seed")} for r in runs]
  rows = aggregate(seed_rows)
  result = {"task_spec": "TASK_SPEC v2: solved = >= 90% of 256 deterministic episodes",
            "cap_s": args.cap, "eval_interval_s": args.eval_interval, "backend": args.backend,
            "eval_screen": args.eval_screen, "eval_share": args.eval_share,
            "machine": record,
            "rows": rows, "seed_rows": seed_rows, "runs": runs}
  tmp = out.with_suffix(".tmp")
  tmp.write_text(json.dumps(result, indent=1, default=float))
  os.replace(tmp, out)  # a failed write leaves earlier results untouched
  print_table(rows, args.cap, machine)
  profiled = [(f"{r['agent']} {r['task']} {r.get('seed')}", r["breakdown"]) for r in runs
              if r.get("breakdown")]
  if profiled:
    from sea_jax.agents import profiling
    print("\nTime per chunk by piece (the last state of each run; sea_jax.agents.profiling)")
    print(profiling.format_breakdown(profiled))
  print(f"wrote {out}")
  return 0


def cpu_model() -> Optional[str]:
  """The CPU's model name (Linux's /proc/cpuinfo), e.g. 'Intel(R) Xeon(R) Processor @ 2.60GHz';
  None where it cannot be read. `platform.processor()` is empty on most Linux machines, and
  this project's 2-core machines differ by 1.6x in compile time between models."""
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      key, _, value = line.partition(":")
      if key.strip() == "model name":
        return value.strip()
  except OSError:
    pass
  return None


def print_table(rows: list[dict[str, Any]], cap: float, machine: dict[str, Any]) -> None:
  """The aggregated rows (`aggregate`): each figure's median over the seeds and, where there
  are several, its range in brackets; on a task with contacts also the solving (or last)
  evaluation's peak contact force, median and max over its episodes."""
  def fmt(r, key, spec, width):
    return format_range(r, key, spec).rjust(width)

  contact = any(r.get(CONTACT_KEYS[0]) is not None for r in rows)
  parallel = machine.get("parallel", 1)
  pinned = f", {parallel} runs at a time, one core each" if parallel > 1 else ""
  print(f"\nTime to solve (cap {cap:.0f} s; {machine['cpu_count']} CPU cores{pinned}; load "
        f"{machine['load_at_start']} -> {machine['load_at_end']}); medians over the seeds "
        "[range]")
  force_head = f" {'peak force N':>19} {'max N':>17}" if contact else ""
  head = (f"{'agent':<22} {'task':<13} {'solved':>6} {'time s':>17} {'env steps':>25} "
          f"{'episodes':>17} "
          f"{'best succ':>19} {'last succ':>19} {'err med':>21} {'compile s':>15} "
          f"{'mjx succ':>8}{force_head}"
          "  status")
  print(head)
  print("-" * len(head))
  for r in rows:
    n = len(r.get("seeds") or [None])
    mjx = r["mjx_check_success_rate"]
    force = (f" {fmt(r, CONTACT_KEYS[0], '.1f', 19)} {fmt(r, CONTACT_KEYS[1], '.1f', 17)}"
             if contact else "")
    print(f"{r['agent']:<22} {r['task']:<13} {r['solved_seeds']:>4}/{n} "
          f"{fmt(r, 'time_to_solve_s', '.1f', 17)} {fmt(r, 'env_steps', ',.0f', 25)} "
          f"{fmt(r, 'episodes', ',.0f', 17)} "
          f"{fmt(r, 'best_success_rate', '.3f', 19)} {fmt(r, 'last_success_rate', '.3f', 19)} "
          f"{fmt(r, 'final_error_median', '.4f', 21)} {fmt(r, 'compile_chunk_s', '.1f', 15)} "
          f"{format(mjx, '.3f') if mjx is not None else '-':>8}{force}  {r['status']}")


if __name__ == "__main__":
  sys.exit(main())
