"""Stable-Baselines3 beside the project's agents: same tasks, same success test, same time cap.

SB3's PPO (default settings, 8 envs, `VecNormalize` of observations and rewards, as TASK_SPEC's
reference run) and TD3 (default settings, one env, one gradient step per env step) train through
the project's own adapters on TASK_SPEC's tasks, in the action mode `time_to_solve.py` uses
(`seed` torque, `reach` position). Every run is its own process and its clock starts with the
process (imports included), as in `time_to_solve.py`; every `--eval-interval` seconds of training
the deterministic policy is scored by TASK_SPEC's evaluation (`sea_jax.envs.evaluation.evaluate`
on the 256 fixed episodes, the SB3 network called from JAX through `evaluation.host_policy`), and
the run stops at the first evaluation with >= 90% success or at the cap. The table puts the
project's rows from `benchmarks/results/time_to_solve.json` beside them.

    pip install -e ".[compare]"                     # Stable-Baselines3 and a CPU PyTorch
    python benchmarks/sb3_compare.py                # SB3 PPO and TD3 on reach and seed, 300 s cap
    python benchmarks/sb3_compare.py --agents sb3_ppo --tasks reach --cap 120
    python benchmarks/sb3_compare.py --speed        # the adapters' env steps/s only

`--adapter` picks how SB3 sees the env: `batched` (default; `sea_jax.envs.sb3.SeaVecEnv`, all envs
in one compiled call) or `dummy` (SB3's `DummyVecEnv` over `gymnasium.make("sea_jax/...-v1")`, one
env at a time, what a new user writes first). `--speed` measures both adapters' raw env steps/s
(zero actions, no learning) and SB3 PPO's training env steps/s through each, in one table.
"""

from __future__ import annotations

import time

_T_START = time.time()  # a worker's clock starts before its imports

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
from typing import Any, Optional

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from time_to_solve import (  # noqa: E402  (the same load reading, seeds and table cells)
    _load, aggregate, format_range, parse_seeds, run_pinned)

AGENTS = ("sb3_ppo", "sb3_td3")
TASKS = ("reach", "seed")
ACTION_MODES = {"seed": "torque", "reach": "position"}  # as time_to_solve.py
GYM_IDS = {"reach": "sea_jax/Reach-v1", "seed": "sea_jax/Seed-v1"}
RESULTS = pathlib.Path(__file__).resolve().parent / "results"
SOLVE_RATE = 0.9  # TASK_SPEC


def make_venv(agent: str, task: str, adapter: str, num_envs: Optional[int] = None):
  """The SB3 vector env of a run: SB3's defaults (PPO: 8 envs and VecNormalize, TD3: one env;
  `num_envs` replaces the count), over the batched adapter or a DummyVecEnv of Gymnasium envs."""
  import gymnasium
  from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

  import sea_jax.envs.gym  # noqa: F401  (registers the ids)
  from sea_jax.envs import sb3

  num_envs = num_envs or (8 if agent == "sb3_ppo" else 1)
  mode = ACTION_MODES[task]
  if adapter == "batched":
    venv = sb3.SeaVecEnv(num_envs, task=task, action_mode=mode)
  else:
    venv = DummyVecEnv([lambda: gymnasium.make(GYM_IDS[task], action_mode=mode)] * num_envs)
  venv = VecMonitor(venv)
  return VecNormalize(venv) if agent == "sb3_ppo" else venv


def make_model(agent: str, venv, seed: int, **kwargs):
  from stable_baselines3 import PPO, TD3
  cls = PPO if agent == "sb3_ppo" else TD3
  return cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)


def make_evaluator(task: str, model, venv):
  """`evaluate() -> summary`: TASK_SPEC's 256 episodes under the model's deterministic policy
  (observations normalized by the VecNormalize statistics where there are some)."""
  import jax
  import numpy as np
  from stable_baselines3.common.vec_env import VecNormalize

  from sea_jax.envs import env as env_lib
  from sea_jax.envs import evaluation

  eval_env = env_lib.SeaEnv(env_lib.EnvConfig(task=task, action_mode=ACTION_MODES[task]))

  def act(obs):
    if isinstance(venv, VecNormalize):
      obs = venv.normalize_obs(obs)
    action, _ = model.predict(obs, deterministic=True)
    return np.asarray(action, np.float32)

  policy = evaluation.host_policy(act)
  run = jax.jit(lambda: evaluation.evaluate(eval_env, policy))
  return lambda: run().summary()


def worker(args: argparse.Namespace) -> None:
  """One timed run; writes its record (JSON) to `args.record`."""
  from stable_baselines3.common.callbacks import BaseCallback

  record: dict[str, Any] = {"agent": args.agents[0], "task": args.tasks[0], "cap_s": args.cap,
                            "adapter": args.adapter, "curve": [], "load_before": _load()}
  agent, task = args.agents[0], args.tasks[0]
  venv = make_venv(agent, task, args.adapter)
  model = make_model(agent, venv, args.seed)
  evaluate = make_evaluator(task, model, venv)
  record["ready_s"] = time.time() - _T_START

  class Timed(BaseCallback):
    def __init__(self):
      super().__init__()
      self.last_eval = time.time()
      self.train_s = 0.0
      self.t0 = time.time()

    def _on_step(self) -> bool:
      now = time.time()
      if now - _T_START >= args.cap:
        return False
      if now - self.last_eval < args.eval_interval:
        return True
      self.train_s += now - self.t0
      summary = evaluate()
      wall = time.time() - _T_START
      if wall > args.cap:
        return False
      point = {"wall_s": wall, "env_steps": int(self.num_timesteps),
               "success_rate": summary["success_rate"],
               "final_error_median": summary["final_error_median"],
               "train_sps": self.num_timesteps / max(self.train_s, 1e-9)}
      record["curve"].append(point)
      _write(args.record, record)
      self.last_eval = self.t0 = time.time()
      return summary["success_rate"] < SOLVE_RATE

  model.learn(total_timesteps=10**9, callback=Timed())
  record["finished_s"] = time.time() - _T_START
  record["load_after"] = _load()
  _write(args.record, record)


def _write(path: str, data: Any) -> None:
  tmp = f"{path}.tmp"
  with open(tmp, "w") as f:
    json.dump(data, f, indent=1)
  os.replace(tmp, path)


def summarize(run: dict[str, Any]) -> dict[str, Any]:
  points = run.get("curve", [])
  solved = [p for p in points if p["success_rate"] >= SOLVE_RATE]
  best = max(points, key=lambda p: (p["success_rate"], -p["final_error_median"]), default=None)
  at = solved[0] if solved else (points[-1] if points else None)
  return {"agent": run["agent"], "task": run["task"], "solved": bool(solved),
          "time_to_solve_s": solved[0]["wall_s"] if solved else None,
          "env_steps": at["env_steps"] if at else None,
          "best_success_rate": best["success_rate"] if best else None,
          "final_error_median": best["final_error_median"] if best else None,
          "train_sps": at["train_sps"] if at else None, "adapter": run.get("adapter"),
          "status": run.get("status", "ok")}


def run_one(agent: str, task: str, seed: int, args: argparse.Namespace,
            cpus: Optional[set[int]] = None) -> dict[str, Any]:
  """One run in its own process (pinned to `cpus` where given); its record."""
  with tempfile.TemporaryDirectory() as tmp:
    record = os.path.join(tmp, "run.json")
    cmd = [sys.executable, __file__, "--worker", "--record", record, "--agents", agent,
           "--tasks", task, "--cap", str(args.cap), "--eval-interval", str(args.eval_interval),
           "--adapter", args.adapter, "--seed", str(seed)]
    pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.cap + 300,
                          preexec_fn=pin)
    if os.path.exists(record):
      with open(record) as f:
        run = json.load(f)
    else:
      run = {"agent": agent, "task": task, "curve": []}
    if proc.returncode != 0:
      run["status"] = f"failed (exit {proc.returncode})"
      run["log_tail"] = proc.stderr[-2000:]
    run["seed"] = seed
    run["cpus"] = sorted(cpus) if cpus else None
    return run


def run_all(args: argparse.Namespace, seeds: list[int]) -> list[dict[str, Any]]:
  """Every (agent, task, seed) run, `args.parallel` at a time (each pinned to its own core when
  more than one)."""
  jobs = [(a, t, s) for s in seeds for t in args.tasks for a in args.agents]

  def run(job, cpus):
    print(f"[{time.strftime('%H:%M:%S')}] {job[0]} {job[1]} seed {job[2]} (load {_load()})",
          flush=True)
    result = run_one(*job, args, cpus=cpus)
    row = summarize(result)
    print(f"  {job[0]} {job[1]} seed {job[2]}: solved={row['solved']} "
          f"best={row['best_success_rate']} status={row['status']}", flush=True)
    return result

  return run_pinned(jobs, args.parallel, run)


def print_table(rows: list[dict[str, Any]], cap: float) -> None:
  """SB3's rows and the project's (both aggregated over seeds: median [min-max])."""
  fmt = format_range
  print(f"| agent | task | solved (cap {cap:.0f} s) | time to solve | env steps | best success "
        "| median final error | training env steps/s |")
  print("|---|---|---|---:|---:|---:|---:|---:|")
  for r in sorted(rows, key=lambda r: (r["task"], r["agent"])):
    n = len(r.get("seeds") or [None])
    print(f"| {r['agent']} | {r['task']} | {r.get('solved_seeds', int(r['solved']))}/{n} | "
          f"{fmt(r, 'time_to_solve_s', '.1f', unit=' s')} | "
          f"{fmt(r, 'env_steps', '.2f', 1e-6, ' M')} | "
          f"{fmt(r, 'best_success_rate', '.1f', 100, '%')} | "
          f"{fmt(r, 'final_error_median', '.3g', unit=' rad')} | {fmt(r, 'train_sps', ',.0f')} |")


def speed(args: argparse.Namespace) -> list[dict[str, Any]]:
  """Raw env steps/s of each adapter (zero actions) and SB3 PPO's training env steps/s: SB3's
  defaults (8 envs) over both adapters, and the batched adapter with more envs (`--speed-envs`,
  PPO's rollout kept at 16384 steps: `n_steps = 16384 / envs`). Training is timed over 4
  rollouts and updates after a first one, counted by SB3's own `num_timesteps`."""
  import numpy as np
  import torch

  torch.set_num_threads(1)  # torch and XLA would otherwise each start a thread per core
  rows = []
  cases = [("dummy", 8), ("batched", 8)] + [("batched", n) for n in args.speed_envs if n != 8]
  for adapter, num_envs in cases:
    venv = make_venv("sb3_ppo", "reach", adapter, num_envs)
    venv.reset()
    zeros = np.zeros((venv.num_envs, 3), np.float32)
    for _ in range(20):
      venv.step(zeros)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.speed_seconds:
      venv.step(zeros)
      n += venv.num_envs
    raw = n / (time.perf_counter() - t0)
    model = make_model("sb3_ppo", venv, args.seed, n_steps=16384 // num_envs)
    model.learn(total_timesteps=1)  # warm-up: the first rollout and update
    before, t0 = model.num_timesteps, time.perf_counter()
    model.learn(total_timesteps=4 * 16384, reset_num_timesteps=False)
    train = (model.num_timesteps - before) / (time.perf_counter() - t0)
    rows.append({"adapter": adapter, "num_envs": num_envs, "env_steps_per_s": raw,
                 "ppo_train_env_steps_per_s": train, "load": _load()})
  return rows


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
  parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
  parser.add_argument("--cap", type=float, default=300.0, help="wall-clock cap per run, s")
  parser.add_argument("--eval-interval", type=float, default=30.0,
                      help="seconds of training between evaluations (they count in the time)")
  parser.add_argument("--adapter", default="batched", choices=("batched", "dummy"))
  parser.add_argument("--seeds", default="0,1,2",
                      help="comma-separated training seeds (SB3's `seed`), one run each")
  parser.add_argument("--parallel", type=int, default=1, choices=(1, 2),
                      help="runs at a time; 2 pins each run to its own CPU core")
  parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)  # a worker's
  parser.add_argument("--speed", action="store_true", help="measure the adapters' speed only")
  parser.add_argument("--speed-seconds", type=float, default=5.0)
  parser.add_argument("--speed-envs", default="8,64,256",
                      help="--speed: envs of the batched adapter (comma-separated)")
  parser.add_argument("--out", default=str(RESULTS / "sb3_compare.json"))
  parser.add_argument("--project", default=str(RESULTS / "time_to_solve.json"),
                      help="the project's time-to-solve results, for the same table")
  parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  parser.add_argument("--record", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  try:
    args.speed_envs = [int(x) for x in args.speed_envs.split(",") if x.strip()]
    if not args.speed_envs or min(args.speed_envs) < 1 or any(16384 % n for n in args.speed_envs):
      raise ValueError
  except ValueError:
    parser.error(f"--speed-envs: got {args.speed_envs!r}, expected comma-separated divisors of "
                 "16384 (PPO's rollout), e.g. 8,64,256")
  seeds = parse_seeds(parser, args.seeds)
  if args.parallel > len(os.sched_getaffinity(0)):
    parser.error(f"--parallel: got {args.parallel}, this machine has "
                 f"{len(os.sched_getaffinity(0))} core(s)")
  for name in ("cap", "eval_interval", "speed_seconds"):
    value = getattr(args, name)
    if not (value > 0 and value != float("inf")):
      parser.error(f"--{name.replace('_', '-')}: got {value}, must be a finite number > 0")
  try:
    import stable_baselines3  # noqa: F401
  except ImportError:
    print("sb3_compare: Stable-Baselines3 is not installed (pip install -e \".[compare]\")",
          file=sys.stderr)
    return 2
  if args.worker:
    worker(args)
    return 0
  out: dict[str, Any] = {"cap_s": args.cap, "eval_interval_s": args.eval_interval,
                         "machine": {"cpus": os.cpu_count(), "load_before": _load()}}
  if args.speed:
    out["speed"] = rows = speed(args)
    print("| adapter | envs | env steps/s (zero actions) | SB3 PPO training env steps/s | load |")
    print("|---|---:|---:|---:|---|")
    for r in rows:
      print(f"| {r['adapter']} | {r['num_envs']} | {r['env_steps_per_s']:,.0f} | "
            f"{r['ppo_train_env_steps_per_s']:,.0f} | {r['load']} |")
  else:
    out["runs"] = runs = run_all(args, seeds)
    out["seed_rows"] = seed_rows = [{**summarize(r), "seed": r["seed"]} for r in runs]
    out["rows"] = rows = aggregate(seed_rows, extra_keys=("train_sps",))
    project = []
    if os.path.exists(args.project):
      with open(args.project) as f:
        project = [r for r in json.load(f).get("rows", []) if r["task"] in args.tasks]
    print_table(rows + project, args.cap)
  out["machine"]["load_after"] = _load()
  pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
  _write(args.out, out)
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
