"""XLA:CPU flags against a training chunk's compile time and speed (time-to-solve settings).

Each (flags, agent, task) runs in its own process (XLA reads `XLA_FLAGS` once, at start): the
agent's trainer as `benchmarks/time_to_solve.py` builds it, its chunk compiled ahead of time
(timed, persistent cache off; its XLA phase split by `sea_jax.agents.profiling.compile_profile`:
the cores it kept busy, the code generation's tasks), then `--chunks` chunks timed one by one (the
median is reported).
A flag that shortens the compile but slows the chunk pays only in runs shorter than
`compile saved / (chunk slowdown per chunk) x chunk time`; the table gives both.

    python benchmarks/xla_flags.py                                  # the flag sets below, PPO/DDPG
    python benchmarks/xla_flags.py --agents ppo --flags "" \
        --flags=--xla_backend_optimization_level=1         # a set that starts with -- needs "="
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time
from typing import Any, Optional

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
FLAG_SETS = (
    "",
    "--xla_backend_optimization_level=1",
    "--xla_backend_optimization_level=0",
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_parallel_codegen_split_count=2",
    "--xla_cpu_use_fusion_emitters=false",
)
"""The default flag sets: XLA's defaults first, then one change each."""


def worker(agent: str, task: str, chunks: int) -> dict[str, Any]:
  sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
  import jax
  jax.config.update("jax_compilation_cache_dir", None)
  import time_to_solve
  from sea_jax.agents import profiling
  from sea_jax.envs import make

  module = time_to_solve.agent_module(agent)
  trainer = module.make_trainer(time_to_solve.agent_config(agent, task),
                                make.make_env(time_to_solve.env_config(agent, task, "fused")))
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  chunk, phases, xla = profiling.compile_profile(trainer.chunk, state, donate_argnums=(0,))
  compile_s = sum(phases.values())  # trace, lower and XLA; `xla` splits the last
  times = []
  for _ in range(chunks):
    t0 = time.perf_counter()
    state, metrics = chunk(state)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - t0)
  chunk_s = statistics.median(times[1:] if len(times) > 1 else times)
  steps = int(trainer.config.env_steps_per_chunk)
  return {"agent": agent, "task": task, "compile_s": compile_s, "chunk_s": chunk_s,
          "chunk_times_s": times, "env_steps_per_s": steps / chunk_s,
          "env_steps_per_chunk": steps, "xla_profile": xla}


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--agents", default="ppo,ddpg")
  parser.add_argument("--tasks", default="reach")
  parser.add_argument("--flags", action="append", default=None, metavar="XLA_FLAGS",
                      help="a flag set (repeatable; '' is XLA's defaults); default: FLAG_SETS")
  parser.add_argument("--chunks", type=int, default=4, help="chunks timed after the compile")
  parser.add_argument("--out", default=str(RESULTS / "xla_flags.json"))
  parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    print(json.dumps(worker(args.agents, args.tasks, args.chunks)))
    return 0
  if args.chunks < 1:
    parser.error(f"--chunks: got {args.chunks}, expected an integer >= 1")
  flag_sets = FLAG_SETS if args.flags is None else tuple(args.flags)
  rows = []
  for agent in [a for a in args.agents.split(",") if a]:
    for task in [t for t in args.tasks.split(",") if t]:
      for flags in flag_sets:
        print(f"[{time.strftime('%H:%M:%S')}] {agent} {task} XLA_FLAGS={flags!r} ...", flush=True)
        env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        res = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", "--agents",
                              agent, "--tasks", task, "--chunks", str(args.chunks)],
                             env=env, capture_output=True, text=True)
        if res.returncode != 0:
          rows.append({"agent": agent, "task": task, "flags": flags,
                       "error": res.stderr.strip().splitlines()[-1:]})
          print(f"  failed: {rows[-1]['error']}", flush=True)
          continue
        rows.append({"flags": flags, **json.loads(res.stdout.strip().splitlines()[-1])})
  print(f"\n{'agent':<6} {'task':<7} {'compile s':>9} {'xla s':>6} {'cores':>5} {'tasks':>6} "
        f"{'chunk s':>8} {'env steps/s':>12}  XLA_FLAGS")
  for r in rows:
    if "error" in r:
      print(f"{r['agent']:<6} {r['task']:<7} {'failed':>9}  {r['flags'] or '(defaults)'}")
      continue
    xla = r.get("xla_profile") or {}
    split = (f"{xla['wall_s']:>6.1f} {xla['cpu_s'] / xla['wall_s']:>5.2f} "
             f"{xla['codegen_tasks'] if xla.get('codegen_tasks') is not None else '-':>6}"
             if xla.get("wall_s") else f"{'-':>6} {'-':>5} {'-':>6}")
    print(f"{r['agent']:<6} {r['task']:<7} {r['compile_s']:>9.1f} {split} {r['chunk_s']:>8.3f} "
          f"{r['env_steps_per_s']:>12,.0f}  {r['flags'] or '(defaults)'}")
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_suffix(".tmp")
  tmp.write_text(json.dumps({"rows": rows, "load": os.getloadavg()}, indent=1))
  os.replace(tmp, out)
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
