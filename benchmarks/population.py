"""Populations: N training seeds in one compiled program against one run alone.

    python benchmarks/population.py                      # PPO on reach: 8 seeds vs seed 0 alone
    python benchmarks/population.py --members 4 --cap 300 --agent sac
    python benchmarks/population.py --batching sequential   # the members one after another

Each measurement is its own process (cold start, XLA's persistent compilation cache off, the
clock from the process start, as `time_to_solve.py`): first the agent alone from `seeds[0]`,
then the population of `--members` seeds (`sea_jax.agents.population`, one program, its members
`vmap`ped or, with `--batching sequential`, one after another),
both with `time_to_solve.py`'s settings for the agent and task and TASK_SPEC's evaluation
(256 episodes from the evaluation seed) every `--eval-interval` seconds of training; the
population evaluates all its members at once. A run ends when every member has solved (>= 90%
success) or at the cap. The table gives the time to solve of the run alone, each member's time
to solve inside the population (the time of the population's first evaluation at which that
member succeeds), when all had solved, the compile time and the training throughput (env
steps/s summed over the members). The target of issue 15: the population's last member solves
within 3x the time of the run alone. JSON: `benchmarks/results/population.json`.
"""

from __future__ import annotations

import time

_T_START = time.time()  # a worker's clock starts before its imports

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
from typing import Any

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def _time_to_solve():
  import importlib.util
  path = pathlib.Path(__file__).resolve().parent / "time_to_solve.py"
  spec = importlib.util.spec_from_file_location("time_to_solve", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def worker(args: argparse.Namespace) -> dict[str, Any]:
  """One measurement: the agent alone (`--members 1` from `--seeds[0]`, the plain trainer) or
  a population; returns its record."""
  import jax
  jax.config.update("jax_compilation_cache_dir", None)  # real compile times
  from sea_jax.agents import loop, population
  from sea_jax.envs import evaluation, make

  tts = _time_to_solve()
  seeds = [int(s) for s in args.seeds.split(",")]
  config = tts.agent_config(args.agent, args.task, {"seed": seeds[0]})
  env = make.make_env(tts.env_config(args.agent, args.task, "fused"))
  trainer = tts.agent_module(args.agent).make_trainer(config, env)
  alone = len(seeds) == 1 and not args.as_population
  run = trainer if alone else population.make_population(trainer, seeds, batching=args.batching)
  base_eval = loop.task_spec_evaluation(loop.full_length_env(env), trainer.make_policy,
                                        evaluation.EVAL_EPISODES, evaluation.EVAL_SEED,
                                        trainer.policy_env)
  evaluate_fn = base_eval if alone else population.members_evaluation(base_eval, args.batching)
  record: dict[str, Any] = {"seeds": seeds, "members": len(seeds), "alone": alone,
                            "batching": None if alone else args.batching,
                            "agent": args.agent, "task": args.task, "curve": [],
                            "imported_s": time.time() - _T_START}
  solved_at: dict[int, float] = {}
  clock = {"last": None}

  def now():
    return time.time() - _T_START

  def on_phase(phase):
    if phase == "train" and clock["last"] is None:
      clock["last"] = now()
      record["ready_s"] = clock["last"]

  def should_evaluate(p):
    return now() - clock["last"] >= args.eval_interval

  def on_eval(p):
    clock["last"] = now()
    m = p.metrics
    rates = ([m["eval/success_rate"]] if alone else
             [population.member_metrics(m, i)["eval/success_rate"] for i in range(len(seeds))])
    for i, r in enumerate(rates):
      if r >= evaluation.SOLVE_RATE and i not in solved_at:
        solved_at[i] = clock["last"]
    record["curve"].append({"wall_s": clock["last"], "env_steps": p.env_steps,
                            "success_rates": rates, "eval_s": m["eval/time_s"],
                            "sps": m.get("train/sps")})
    record.setdefault("compile_chunk_s", m.get("compile/chunk_s"))
    record.setdefault("compile_eval_s", m.get("compile/eval_s"))

  def should_stop(p):
    return len(solved_at) == len(seeds) or now() >= args.cap

  hooks = loop.Hooks(on_eval=on_eval, should_stop=should_stop,
                     should_evaluate=should_evaluate, on_phase=on_phase)
  loop.run_chunks(run, hooks=hooks, evaluate_fn=evaluate_fn, eval_at_start=False)
  record["finished_s"] = now()
  # No evaluation before the cap (a cap shorter than start-up and compile): the keys, empty.
  record.setdefault("compile_chunk_s", None)
  record.setdefault("compile_eval_s", None)
  record["solved_at_s"] = [solved_at.get(i) for i in range(len(seeds))]
  record["all_solved_s"] = max(solved_at.values()) if len(solved_at) == len(seeds) else None
  sps = [p["sps"] for p in record["curve"] if p["sps"]]
  record["train_sps_per_member"] = sorted(sps)[len(sps) // 2] if sps else None
  record["train_sps_total"] = (record["train_sps_per_member"] * len(seeds)
                               if record["train_sps_per_member"] else None)
  return record


def run_worker(args: argparse.Namespace, seeds: list[int], as_population: bool) -> dict:
  out = pathlib.Path(tempfile.mkdtemp(prefix="population_")) / "record.json"
  cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--agent", args.agent,
         "--task", args.task, "--seeds", ",".join(map(str, seeds)), "--cap", str(args.cap),
         "--eval-interval", str(args.eval_interval), "--record", str(out),
         "--batching", args.batching]
  cmd += ["--as-population"] if as_population else []
  env = dict(os.environ)
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  env["SEA_JAX_CACHE_DIR"] = "off"
  log = out.with_suffix(".log")
  with open(log, "w") as f:
    proc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT,
                          timeout=args.cap + 600)
  if proc.returncode != 0:
    raise RuntimeError(f"worker failed ({proc.returncode}): {log.read_text()[-2000:]}")
  return json.loads(out.read_text())


def print_table(result: dict[str, Any]) -> None:
  alone, pop = result["alone"], result["population"]
  ratio = result["ratio_all_solved_to_alone"]
  print(f"\nPopulation ({pop.get('batching', 'vmap')}) vs one run ({result['agent']} on "
        f"{result['task']}; "
        f"{result['machine']['cpu_count']} CPU cores; cap {result['cap_s']:.0f} s)")
  print(f"{'':<28} {'members':>7} {'compile s':>9} {'env steps/s':>12} {'solved':>7} "
        f"{'time to solve s (each member)':<40}")
  for label, r in (("alone", alone), ("population", pop)):
    times = ", ".join("-" if t is None else f"{t:.1f}" for t in r["solved_at_s"])
    solved = sum(t is not None for t in r["solved_at_s"])
    sps = f"{r['train_sps_total']:,.0f}" if r["train_sps_total"] else "-"
    print(f"{label:<28} {r['members']:>7} {r['compile_chunk_s'] or 0:>9.1f} {sps:>12} "
          f"{solved:>4}/{r['members']:<2} {times}")
  print(f"last member solved at {pop['all_solved_s']} s; alone {alone['solved_at_s'][0]} s; "
        f"ratio {ratio if ratio is None else round(ratio, 2)} (target <= 3)")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--agent", default="ppo", choices=("ppo", "sac", "ddpg", "td3"))
  parser.add_argument("--task", default="reach", choices=("seed", "reach", "reach-payload"))
  parser.add_argument("--members", type=int, default=8)
  parser.add_argument("--cap", type=float, default=300.0, help="cap per measurement, s")
  parser.add_argument("--eval-interval", type=float, default=5.0)
  parser.add_argument("--batching", default="vmap", choices=("vmap", "sequential"),
                      help="how the population's program runs its members")
  parser.add_argument("--out", default=str(RESULTS / "population.json"))
  parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  parser.add_argument("--seeds", default=None, help=argparse.SUPPRESS)
  parser.add_argument("--record", help=argparse.SUPPRESS)
  parser.add_argument("--as-population", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    record = worker(args)
    pathlib.Path(args.record).write_text(json.dumps(record, indent=1, default=float))
    return 0
  if args.members < 1:
    parser.error(f"--members: got {args.members}, must be >= 1")
  if args.cap <= 0 or args.eval_interval <= 0:
    parser.error(f"--cap/--eval-interval: got {args.cap}/{args.eval_interval}, must be > 0")
  seeds = list(range(args.members))
  load = " ".join(open("/proc/loadavg").read().split()[:3])
  print(f"[{time.strftime('%H:%M:%S')}] {args.agent} on {args.task}: seed 0 alone", flush=True)
  alone = run_worker(args, seeds[:1], as_population=False)
  print(f"[{time.strftime('%H:%M:%S')}] a population of {args.members}", flush=True)
  pop = run_worker(args, seeds, as_population=True)
  t_alone, t_all = alone["solved_at_s"][0], pop["all_solved_s"]
  result = {"agent": args.agent, "task": args.task, "cap_s": args.cap, "batching": args.batching,
            "eval_interval_s": args.eval_interval,
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                        "load_at_start": load,
                        "load_at_end": " ".join(open("/proc/loadavg").read().split()[:3])},
            "alone": alone, "population": pop,
            "ratio_all_solved_to_alone": (t_all / t_alone) if t_alone and t_all else None}
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_suffix(".tmp")
  tmp.write_text(json.dumps(result, indent=1, default=float))
  os.replace(tmp, out)
  print_table(result)
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
