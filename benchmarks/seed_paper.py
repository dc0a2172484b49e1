"""Why the source paper's DDPG and PPO failed on `seed`: its setup, then one cause at a time.

Clark, Guan and Kamat trained DDPG and KL-penalty PPO on the SEA arm's `seed` task (torque mode)
in PyBullet; DDPG converged to torques at only the maximum or minimum, PPO never converged. Each
row of this study trains both learners from the paper's setup (`sea_jax.agents.paper.setup`:
massless rotors with PyBullet's velocity clamp, eq. (3)'s reward, one env, action repeat 1, no
observation normalization; OU noise for DDPG, the KL penalty for PPO) with one cause switched to
this project's choice (real rotors; the bounded shaped reward; parallel envs; action repeat 5;
observation normalization), and a last row with all of them switched.

Every run is its own process and trains until the first of TASK_SPEC's 256-episode evaluations
(every `--eval-interval` s of training) with >= 90% success, or the cap, over training seeds
(`--seeds`, default 0,1,2). The clock is the training's: it starts at the first training chunk,
so imports and compiles are not counted (`time_to_solve.py` counts them; this study compares
causes, and a row's programs compile once into the study's own persistent cache, loaded by its
later seeds; the compile time is in the JSON, `ready_s`). A run's evaluations score the
deterministic policy in the env it trains in (the defect-reproduction arm in the rows that keep
it: the paper's claims are about its simulation), by TASK_SPEC's success test. Each row reports
success, median final error, the fraction of the policy's torque components at the limit
(|a| >= 0.99, `evaluation.SATURATED`, over every step of the 256 episodes: the paper's DDPG
failure signature; in brackets the highest of the evaluations up to there, since the paper saw
it "almost immediately"), time and env steps, median [min-max] over the seeds; where a run did not
solve, success and error are its best evaluation's, saturation and env steps its last one's.

`--parallel 2` runs two runs at a time, each pinned to its own CPU core (`--parallel 1`: one at a
time on every core); the times of the table are then one core's.

    python benchmarks/seed_paper.py                        # both learners, all 7 rows, 3 seeds
    python benchmarks/seed_paper.py --agents ddpg --rows paper,all --seeds 0 --cap 60
"""

from __future__ import annotations

import time

_T_IMPORT = time.time()  # the worker's clock, when it is one, starts before its imports

import argparse
import json
import os
import pathlib
import sys
import tempfile
from typing import Any, Optional

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import time_to_solve  # noqa: E402  (the clock, the worker's training loop, the aggregation)

AGENTS = ("ddpg", "ppo")
CAUSES = ("real_rotors", "shaped_reward", "parallel_envs", "action_repeat", "obs_normalization")
"""`sea_jax.agents.paper.CAUSES` (spelled out so that the driver does not import JAX)."""
ROWS: dict[str, tuple[str, ...]] = {"paper": (), **{c: (c,) for c in CAUSES}, "all": CAUSES}
"""The study's rows: the paper's setup, each cause switched alone, all of them switched."""
RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def worker(args: argparse.Namespace) -> None:
  """One run: `args.agent` from the paper's setup with row `args.task`'s causes switched."""
  start = args.start if args.start else _T_IMPORT
  curve = time_to_solve.Curve(pathlib.Path(args.curve), start, agent=args.agent, task=args.task,
                              cap_s=args.cap)
  import jax
  from sea_jax.agents import ddpg, paper, ppo
  from sea_jax.app import session
  from sea_jax.envs import make
  session.setup_compilation_cache()  # the study's own cache ($SEA_JAX_CACHE_DIR, see main)
  curve.set(imported_s=curve.now(), jax_version=jax.__version__,
            device=str(jax.devices()[0].device_kind), num_devices=jax.device_count(),
            causes=list(ROWS[args.task]), cpus=sorted(os.sched_getaffinity(0)))
  overrides = {"num_timesteps": 2_000_000_000, **json.loads(args.overrides)}
  env_config, config = paper.setup(args.agent, ROWS[args.task], **overrides)
  train_env = make.make_env(env_config)
  task_env = make.make_env(env_config)
  module = ddpg if args.agent == "ddpg" else ppo
  time_to_solve.timed_training(curve, args, module, config, train_env, task_env, mjx_check=False,
                               training_clock=True)


def summarize(run: dict[str, Any]) -> dict[str, Any]:
  """`time_to_solve.summarize`, plus the action saturation at the last evaluation."""
  from sea_jax.envs import evaluation
  row = time_to_solve.summarize(run)
  points = run.get("curve", [])
  solved = [p for p in points if p["success_rate"] >= evaluation.SOLVE_RATE]
  at = solved[0] if solved else (points[-1] if points else None)
  row["action_saturation"] = at.get("action_saturation") if at else None
  # The highest over the evaluations up to there: DDPG's saturation in the paper came "almost
  # immediately" and may fade later.
  upto = points[:points.index(at) + 1] if at else []
  row["action_saturation_peak"] = max((p["action_saturation"] for p in upto), default=None)
  row["row"] = run["task"]
  return row


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
  """`time_to_solve.aggregate` over the seeds, the saturation included."""
  return time_to_solve.aggregate(rows, extra_keys=("action_saturation",
                                                  "action_saturation_peak"))


def print_table(rows: list[dict[str, Any]], cap: float) -> None:
  """The study's table in Markdown (medians [min-max] over the seeds)."""
  fmt = time_to_solve.format_range
  print(f"\n| learner | row: switched to the project's | solved | time to solve (cap {cap:.0f} s) "
        "| env steps | success | median final error | torques at the limit (peak) |")
  print("|---|---|---|---:|---:|---:|---:|---:|")
  for r in rows:
    n = len(r.get("seeds") or [None])
    print(f"| {r['agent'].upper()} | {r['task']} | {r['solved_seeds']}/{n} | "
          f"{fmt(r, 'time_to_solve_s', '.1f', unit=' s')} | "
          f"{fmt(r, 'env_steps', '.2f', 1e-6, ' M')} | "
          f"{fmt(r, 'best_success_rate', '.1f', 100, '%')} | "
          f"{fmt(r, 'final_error_median', '.3g', unit=' rad')} | "
          f"{fmt(r, 'action_saturation', '.1f', 100, '%')} "
          f"({fmt(r, 'action_saturation_peak', '.1f', 100, '%')}) |")


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--agents", default=",".join(AGENTS), help=f"comma-separated, of {AGENTS}")
  parser.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of {tuple(ROWS)}")
  parser.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
  parser.add_argument("--cap", type=float, default=180.0, help="time cap per run, s")
  parser.add_argument("--eval-interval", type=float, default=10.0,
                      help="seconds of training between evaluations")
  parser.add_argument("--parallel", type=int, default=2, choices=(1, 2),
                      help="runs at a time; 2 pins each run to its own CPU core")
  parser.add_argument("--out", default=str(RESULTS / "seed_paper.json"))
  parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  parser.add_argument("--agent", help=argparse.SUPPRESS)
  parser.add_argument("--task", help=argparse.SUPPRESS)
  parser.add_argument("--curve", help=argparse.SUPPRESS)
  parser.add_argument("--start", type=float, default=None, help=argparse.SUPPRESS)
  parser.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
  parser.add_argument("--backend", default="fused", help=argparse.SUPPRESS)
  parser.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
  parser.add_argument("--eval-screen", type=int, default=0, help=argparse.SUPPRESS)  # unscreened
  parser.add_argument("--eval-share", type=float, default=0.0, help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    worker(args)
    return 0
  agents = time_to_solve.parse_list(parser, "--agents", args.agents, AGENTS)
  rows = time_to_solve.parse_list(parser, "--rows", args.rows, tuple(ROWS))
  seeds = time_to_solve.parse_seeds(parser, args.seeds)
  for name in ("cap", "eval_interval"):
    value = getattr(args, name)
    if not (value > 0 and value != float("inf")):
      parser.error(f"--{name.replace('_', '-')}: got {value}, must be a finite number > 0")
  if args.parallel > len(os.sched_getaffinity(0)):
    parser.error(f"--parallel: got {args.parallel}, this machine has "
                 f"{len(os.sched_getaffinity(0))} core(s)")
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  work = pathlib.Path(tempfile.mkdtemp(prefix="seed_paper_"))
  print(f"run records and logs in {work}", flush=True)

  # Seed by seed: the first seed's runs compile each row's programs into the study's cache, the
  # later seeds' (the same programs) load them.
  jobs = [(a, r, s) for s in seeds for a in agents for r in rows]

  def run(job, cpus):
    agent, row, seed = job
    load = time_to_solve._load()
    print(f"[{time.strftime('%H:%M:%S')}] {agent} {row} seed {seed} (cores "
          f"{'all' if cpus is None else sorted(cpus)}, load {load}) ...", flush=True)
    result = time_to_solve.run_one(agent, row, args.cap, args.eval_interval, "fused",
                                   work / f"{agent}_{row}_{seed}.json", {"seed": seed},
                                   script=__file__, cpus=cpus, cache_dir=str(work / "xla_cache"))
    result.update(seed=seed, load_before=load, load_after=time_to_solve._load(),
                  date=time.strftime("%Y-%m-%d %H:%M:%S"))
    r = summarize(result)
    print(f"  {agent} {row} seed {seed}: solved={r['solved']} time={r['time_to_solve_s']} "
          f"best={r['best_success_rate']} saturation={r['action_saturation']} "
          f"status={r['status']}", flush=True)
    return result

  machine = {"cpu_count": os.cpu_count(), "parallel": args.parallel,
             "load_at_start": time_to_solve._load()}
  runs = time_to_solve.run_pinned(jobs, args.parallel, run)
  machine["load_at_end"] = time_to_solve._load()
  seed_rows = [{**summarize(r), "seed": r["seed"]} for r in runs]
  table = aggregate(seed_rows)
  result = {"study": "seed_paper", "cap_s": args.cap, "eval_interval_s": args.eval_interval,
            "rows_causes": {r: list(ROWS[r]) for r in rows}, "machine": machine,
            "rows": table, "seed_rows": seed_rows, "runs": runs}
  tmp = out.with_suffix(".tmp")
  tmp.write_text(json.dumps(result, indent=1, default=float))
  os.replace(tmp, out)  # a failed write leaves earlier results untouched
  print_table(table, args.cap)
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
