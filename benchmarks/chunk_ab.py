"""A/B of training-chunk cost: an agent's time-to-solve config against variants, in one process.

This machine's speed drifts by 1.5-3x within an hour, so a before/after taken in two processes
minutes apart can show the drift instead of the change. Here every variant's chunk program is
compiled first, in this one process, and then the chunks run in rounds, each round one chunk of
every variant in turn: the drift moves all of them alike, and the ratio to the first (`base`, the
config `benchmarks/time_to_solve.py` trains) is what is left. It measures the cost per env step
only: whether a variant needs more env steps to solve is the time-to-solve benchmark's question
(`--set` there takes the same FIELD=VALUE items).

    python benchmarks/chunk_ab.py --agent ppo --task seed --variant num_updates_per_batch=16
    python benchmarks/chunk_ab.py --agent sac --task reach --variant 'num_envs=256;batch_size=512'
    python benchmarks/chunk_ab.py --agent ddpg --task reach --variant grad_updates_per_step=4 \\
        --rounds 8 --out /tmp/ab.json
    python benchmarks/chunk_ab.py --agent ppo --task reach --variant members=8 \\
        --variant 'members=8;batching=sequential'      # populations against one run

Each `--variant` is one or more FIELD=VALUE items separated by `;` (VALUE a Python literal, as
`time_to_solve.py --set`); the table gives each variant's compile, its chunk's median and
fastest wall time over the rounds, env steps per second and the ratio of its median chunk to
`base`'s (the env steps of a chunk may differ between variants: compare the steps/s then).
Two items are not config fields: `members=N` makes the variant a population of N seeds
(`sea_jax.agents.population`; its env steps count every member's) and `batching=vmap|sequential`
how its program runs them (default vmap).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import statistics
import sys
import time
from typing import Any, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import breakdown  # noqa: E402  (its --quick sizes)
import tables  # noqa: E402
import time_to_solve  # noqa: E402  (the benchmark's agent settings)

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


POPULATION_ITEMS = ("members", "batching")
"""Items of a variant that make it a population rather than change the config."""


def parse_variant(text: str) -> dict[str, Any]:
  """`'a=1;b=(64, 64)'` as `{'a': 1, 'b': (64, 64)}` (`time_to_solve.parse_overrides` items;
  `members` and `batching` as `split_population` checks them)."""
  items = [item.strip() for item in text.split(";") if item.strip()]
  if not items:
    raise ValueError(f"--variant: got {text!r}, expected FIELD=VALUE[;FIELD=VALUE...]")
  overrides = time_to_solve.parse_overrides(items)
  split_population(overrides)
  return overrides


def split_population(overrides: dict[str, Any]) -> tuple[dict[str, Any], Optional[dict]]:
  """`(config overrides, population)`: the population `{"members": N, "batching": B}` of a
  variant that has `members` (None without).

  Raises:
    ValueError: one line naming a bad `members` or `batching`, or `batching` without `members`.
  """
  from sea_jax.agents import population
  rest = {k: v for k, v in overrides.items() if k not in POPULATION_ITEMS}
  if "members" not in overrides:
    if "batching" in overrides:
      raise ValueError("--variant: batching is a population's: add members=N")
    return rest, None
  members = overrides["members"]
  if not isinstance(members, int) or isinstance(members, bool) or members < 1:
    raise ValueError(f"--variant: members: got {members!r}, expected an integer >= 1")
  batching = overrides.get("batching", "vmap")
  try:
    population.check_batching(batching)
  except ValueError as e:
    raise ValueError(f"--variant: {e}") from None
  return rest, {"members": members, "batching": batching}


def measure(agent: str, task: str, variants: list[dict[str, Any]], rounds: int,
            quick: bool = False) -> list[dict[str, Any]]:
  """One row per variant (`variants[0]` is the base, usually `{}`): compile seconds, chunk wall
  times over `rounds` alternated rounds, env steps per chunk."""
  import jax
  from sea_jax.agents import population
  from sea_jax.envs import make

  module = time_to_solve.agent_module(agent)
  base = time_to_solve.agent_config(agent, task)
  if quick:
    base = dataclasses.replace(base, **breakdown.QUICK[module.__name__.rsplit(".", 1)[-1]])
  env_config = time_to_solve.env_config(agent, task, "fused")
  if quick:
    env_config = dataclasses.replace(env_config, episode_length=20)
  env = make.make_env(env_config)
  runs = []
  for overrides in variants:  # every program compiled before any is timed
    fields, members = split_population(overrides)
    config = time_to_solve.with_overrides(base, fields)
    trainer = module.make_trainer(config, env)
    count = 1
    if members:
      count = members["members"]
      trainer = population.make_population(trainer, range(count), batching=members["batching"])
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    chunk = jax.jit(trainer.chunk, donate_argnums=(0,)).lower(state).compile()
    compile_s = time.perf_counter() - t0
    steps_before = int(trainer.env_steps(state))
    state, _ = chunk(state)  # the first run of a program is not timed
    jax.block_until_ready(state)
    # A population's counter is its first member's: every member steps alike.
    runs.append(dict(chunk=chunk, state=state, compile_s=compile_s, times=[], members=count,
                     env_steps_per_chunk=count * (int(trainer.env_steps(state)) - steps_before)))
  for _ in range(rounds):
    for run in runs:
      t0 = time.perf_counter()
      run["state"], _ = run["chunk"](run["state"])
      jax.block_until_ready(run["state"])
      run["times"].append(time.perf_counter() - t0)
  base_median = statistics.median(runs[0]["times"])
  rows = []
  for overrides, run in zip(variants, runs):
    median = statistics.median(run["times"])
    rows.append(dict(variant=format_variant(overrides), overrides=overrides,
                     compile_s=run["compile_s"], chunk_s=run["times"], chunk_median_s=median,
                     chunk_min_s=min(run["times"]), members=run["members"],
                     env_steps_per_chunk=run["env_steps_per_chunk"],
                     env_steps_per_s=run["env_steps_per_chunk"] / median,
                     ratio_to_base=median / base_median))
  return rows


def format_variant(overrides: dict[str, Any]) -> str:
  return "; ".join(f"{k}={v!r}" for k, v in overrides.items()) or "base"


def format_table(rows: list[dict[str, Any]]) -> str:
  head = ("variant", "compile s", "chunk median s", "fastest s", "env steps/chunk",
          "env steps/s", "x base")
  body = [(r["variant"], f"{r['compile_s']:.1f}", f"{r['chunk_median_s']:.3f}",
           f"{r['chunk_min_s']:.3f}", f"{r['env_steps_per_chunk']:,}",
           f"{r['env_steps_per_s']:,.0f}", f"{r['ratio_to_base']:.2f}") for r in rows]
  return tables.aligned(head, body)


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  allowed = time_to_solve.AGENTS + tuple(a for a in time_to_solve.OPTIONAL_AGENTS
                                         if a != "ppo_brax")
  parser.add_argument("--agent", default="ppo", choices=allowed)
  parser.add_argument("--task", default="reach", choices=time_to_solve.TASKS)
  parser.add_argument("--variant", action="append", default=[], metavar="FIELD=VALUE[;...]",
                      help="a variant of the config (repeatable); the base is always run first")
  parser.add_argument("--rounds", type=int, default=6,
                      help="timed rounds, one chunk of every variant each (default 6)")
  parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test")
  parser.add_argument("--out", default=str(RESULTS / "chunk_ab.json"))
  args = parser.parse_args(argv)
  if not args.variant:
    parser.error("--variant: give at least one FIELD=VALUE[;FIELD=VALUE...] to compare")
  if args.rounds < 1:
    parser.error(f"--rounds: got {args.rounds}, expected an integer >= 1")
  try:
    variants = [{}] + [parse_variant(v) for v in args.variant]
    for overrides in variants[1:]:  # a bad field or value is named before anything compiles
      time_to_solve.agent_config(args.agent, args.task, split_population(overrides)[0])
  except ValueError as e:
    parser.error(str(e).replace("--set:", "--variant:"))

  import jax
  jax.config.update("jax_compilation_cache_dir", None)  # real compile times
  machine = {"platform": platform.platform(), "cpu_count": os.cpu_count(),
             "device": str(jax.devices()[0].device_kind), "load_at_start": time_to_solve._load()}
  print(f"[{time.strftime('%H:%M:%S')}] {args.agent} on {args.task}: {len(variants)} programs, "
        f"{args.rounds} rounds ...", flush=True)
  rows = measure(args.agent, args.task, variants, args.rounds, args.quick)
  machine["load_at_end"] = time_to_solve._load()
  print(f"\nChunk cost, {args.agent} on {args.task} (time-to-solve settings; {args.rounds} "
        f"rounds alternated in one process; {machine['cpu_count']} CPU cores, "
        f"{machine['device']}; load {machine['load_at_start']} -> {machine['load_at_end']})")
  print(format_table(rows))
  out = tables.write_json(args.out, {"machine": machine, "agent": args.agent, "task": args.task,
                                     "rounds": args.rounds, "quick": args.quick, "rows": rows})
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
