"""Compile time of `sea-jax train` from a cold start, a warm XLA cache, and warm exported programs.

Each measurement is a fresh `sea-jax train --max-chunks 1` process (an evaluation after the
chunk) with caches of its own in a temporary directory, in this order:

  cold            no cache: trace, lower, XLA compile (of the chunk and of the evaluation);
  warm XLA        XLA's persistent cache warm, exported programs off: trace and lower, then
                  XLA's cache answers (what a warm start cost before `sea_jax.agents.programs`);
  programs, 1st   exported programs on, none written yet: export, then XLA compiles the exported
                  program (once per code version; XLA's cache then has it);
  programs, warm  both warm: no tracing, no lowering of the training code, XLA's cache answers.

The table gives the chunk's and the evaluation's compile (`time/compile_s` and
`time/eval_compile_s` of `metrics.jsonl`; XLA compiles the two side by side, in threads) and the whole process's wall time, per agent and task.

    python benchmarks/warm_start.py --runs ppo:reach ddpg:seed:torque --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable, Optional, Sequence

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import tables  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
PHASES = (("cold", False), ("warm XLA", False), ("programs, 1st", True),
          ("programs, warm", True))
"""`(name, exported programs on)` in the order they run; warm phases repeat `--repeats` times."""
ALGOS = ("ppo", "sac", "ddpg", "td3", "demo-dpg")
TASKS = ("seed", "reach", "reach-payload", "insert")


def parse_run(text: str) -> tuple[str, str, str]:
  """`'ALGO:TASK[:MODE]'` as `(algo, task, action mode)`, the mode `position` by default."""
  parts = text.split(":")
  if len(parts) not in (2, 3):
    raise ValueError(f"--runs: got {text!r}, expected ALGO:TASK[:position|torque]")
  algo, task, mode = parts[0], parts[1], parts[2] if len(parts) == 3 else "position"
  if algo not in ALGOS:
    raise ValueError(f"--runs: got algorithm {algo!r} in {text!r}, choose from {', '.join(ALGOS)}")
  if task not in TASKS:
    raise ValueError(f"--runs: got task {task!r} in {text!r}, choose from {', '.join(TASKS)}")
  if mode not in ("position", "torque"):
    raise ValueError(f"--runs: got action mode {mode!r} in {text!r}, choose position or torque")
  return algo, task, mode


def command(algo: str, task: str, mode: str, runs_dir: pathlib.Path, name: str) -> list[str]:
  return [sys.executable, "-m", "sea_jax.app.cli", "train", "--algo", algo, "--task", task,
          "--env.action-mode", mode, f"--{algo}.eval-every", "1",
          "--max-chunks", "1", "--runs-dir", str(runs_dir), "--name", name]


def one_run(argv: Sequence[str], env: dict[str, str], run_dir: pathlib.Path) -> dict[str, float]:
  """Runs `argv`; its compile times (from `metrics.jsonl`) and wall time."""
  t0 = time.perf_counter()
  proc = subprocess.run(list(argv), env=env, capture_output=True, text=True)
  wall = time.perf_counter() - t0
  if proc.returncode != 0:
    raise RuntimeError(f"{' '.join(argv[3:])} failed ({proc.returncode}): "
                       f"{proc.stderr.strip().splitlines()[-1:]}")
  rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
  last = rows[-1]
  first = next(r for r in rows if "time/eval_compile_s" in r)
  return {"chunk_s": float(rows[0]["time/compile_s"]),
          "eval_s": float(first["time/eval_compile_s"]), "wall_s": wall}


def measure(algo: str, task: str, mode: str, repeats: int = 1,
            run: Callable[..., dict[str, float]] = one_run) -> list[dict[str, Any]]:
  """One row per phase (`PHASES`), the warm ones the median of `repeats` runs."""
  rows = []
  with tempfile.TemporaryDirectory(prefix="sea_jax_warm_start_") as tmp:
    tmp = pathlib.Path(tmp)
    for phase, programs in PHASES:
      times = []
      for i in range(1 if phase in ("cold", "programs, 1st") else repeats):
        name = f"{phase.replace(',', '').replace(' ', '-')}-{i}"
        env = dict(os.environ, SEA_JAX_CACHE_DIR=str(tmp / "xla"),
                   SEA_JAX_PROGRAM_CACHE=str(tmp / "programs") if programs else "off")
        env.pop("SEA_JAX_DEBUG", None)
        times.append(run(command(algo, task, mode, tmp / "runs", name), env,
                         tmp / "runs" / name))
      rows.append({"algo": algo, "task": task, "mode": mode, "phase": phase,
                   "programs": programs, "runs": times,
                   **{k: statistics.median(t[k] for t in times)
                      for k in ("chunk_s", "eval_s", "wall_s")}})
  return rows


def format_table(rows: list[dict[str, Any]]) -> str:
  head = ("run", "start", "chunk compile s", "evaluation compile s", "process s")
  body = [(f"{r['algo']} {r['task']} ({r['mode']})", r["phase"], f"{r['chunk_s']:.2f}",
           f"{r['eval_s']:.2f}", f"{r['wall_s']:.1f}") for r in rows]
  return tables.aligned(head, body)


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--runs", nargs="+", default=["ppo:reach"], metavar="ALGO:TASK[:MODE]",
                      help="what to start (default ppo:reach); MODE position (default) or torque")
  parser.add_argument("--repeats", type=int, default=1,
                      help="runs of each warm start (their median; default 1)")
  parser.add_argument("--out", default=str(RESULTS / "warm_start.json"))
  args = parser.parse_args(argv)
  if args.repeats < 1:
    parser.error(f"--repeats: got {args.repeats}, expected an integer >= 1")
  try:
    runs = [parse_run(r) for r in args.runs]
  except ValueError as e:
    parser.error(str(e))
  machine = {"platform": platform.platform(), "cpu_count": os.cpu_count(),
             "load_at_start": os.getloadavg()[0]}
  rows = []
  for algo, task, mode in runs:
    print(f"[{time.strftime('%H:%M:%S')}] {algo} on {task} ({mode}) ...", flush=True)
    rows.extend(measure(algo, task, mode, args.repeats))
  machine["load_at_end"] = os.getloadavg()[0]
  print(f"\n`sea-jax train --max-chunks 1` from the process start ({machine['cpu_count']} CPU "
        f"cores; warm starts the median of {args.repeats}; load {machine['load_at_start']:.1f} "
        f"-> {machine['load_at_end']:.1f})")
  print(format_table(rows))
  out = tables.write_json(args.out, {"machine": machine, "repeats": args.repeats, "rows": rows})
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
