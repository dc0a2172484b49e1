"""Where each agent's training time goes: a chunk piece by piece, with the time-to-solve settings.

For every (agent, task): the agent's config and env exactly as `benchmarks/time_to_solve.py` runs
them (`agent_config`, `env_config`), `--warm-chunks` chunks trained first (so that off-policy
learners are past their warm-up and learning), then `sea_jax.agents.profiling.breakdown`: one more
chunk under the JAX profiler, its executed instructions' time split by the agents' named scopes
(env stepping, policy forward, gradient updates, replay), the host transfers between chunks, one
TASK_SPEC evaluation (256 episodes), and the compile times of the chunk and of the evaluation
(XLA's persistent cache off: real compiles), the chunk's XLA phase split by XLA:CPU's own
profiler events (`profiling.compile_profile`). Prints two tables (each piece's share of a chunk,
the bottleneck; the XLA compile's pieces and kernels) and writes JSON.

    python benchmarks/breakdown.py                         # PPO, SAC, DDPG, TD3 x seed, reach
    python benchmarks/breakdown.py --agents ppo,demo_dpg --tasks reach-payload
    python benchmarks/breakdown.py --quick --out /tmp/b.json       # tiny sizes (a smoke test)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import sys
import time
from typing import Any, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import time_to_solve  # noqa: E402  (the benchmark's agent settings)

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
QUICK = {"ppo": dict(num_envs=8, unroll_length=4, num_minibatches=2, iterations_per_chunk=2,
                     policy_hidden_sizes=(8,), value_hidden_sizes=(8,)),
         "sac": dict(num_envs=8, steps_per_chunk=4, batch_size=8, replay_size=256,
                     min_replay_size=8, hidden_sizes=(8,)),
         "ddpg": dict(num_envs=8, steps_per_chunk=4, batch_size=8, replay_size=256,
                      warmup_steps=0, actor_hidden_sizes=(8,), critic_hidden_sizes=(8,)),
         "demo_dpg": dict(num_envs=8, steps_per_chunk=4, batch_size=8, replay_size=256,
                          hidden_sizes=(8,))}
"""`--quick`: small sizes per agent module (a smoke test of the script, not a measurement)."""


def measure(agent: str, task: str, warm_chunks: int, quick: bool) -> dict[str, Any]:
  import jax
  from sea_jax.agents import loop, profiling
  from sea_jax.envs import evaluation, make

  module = time_to_solve.agent_module(agent)
  config = time_to_solve.agent_config(agent, task)
  if quick:
    config = dataclasses.replace(config, **QUICK[module.__name__.rsplit(".", 1)[-1]])
  env_config = time_to_solve.env_config(agent, task, "fused")
  if quick:
    env_config = dataclasses.replace(env_config, episode_length=20)
  env = make.make_env(env_config)
  trainer = module.make_trainer(config, env)
  episodes = 4 if quick else evaluation.EVAL_EPISODES
  evaluate_fn = loop.task_spec_evaluation(env, trainer.make_policy, episodes,
                                          evaluation.EVAL_SEED, trainer.policy_env)
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  chunk, phases, xla = profiling.compile_profile(trainer.chunk, state, donate_argnums=(0,))
  for _ in range(warm_chunks):
    state, _ = chunk(state)
  jax.block_until_ready(state)
  result = profiling.breakdown(trainer, state, evaluate_fn)
  # The training loop's (donating) program, cold: the breakdown's own second compile of the
  # chunk reuses the traces of the functions inside it.
  result["compile_chunk_s"], result["compile_phases_s"] = sum(phases.values()), phases
  result["compile_xla_profile"] = xla
  result.update(agent=agent, task=task, warm_chunks=warm_chunks,
                env_steps=int(trainer.env_steps(state)),
                env_steps_per_s=result["env_steps_per_chunk"] / result["chunk_s"],
                bottleneck=profiling.bottleneck(result))
  return result


def main(argv: Optional[list[str]] = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--agents", default=",".join(time_to_solve.AGENTS),
                      help="comma-separated, of "
                           f"{time_to_solve.AGENTS + time_to_solve.OPTIONAL_AGENTS[1:]}")
  parser.add_argument("--tasks", default=",".join(time_to_solve.DEFAULT_TASKS),
                      help=f"comma-separated, of {time_to_solve.TASKS}")
  parser.add_argument("--warm-chunks", type=int, default=5,
                      help="chunks trained before the profiled one (default 5)")
  parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test")
  parser.add_argument("--out", default=str(RESULTS / "breakdown.json"))
  args = parser.parse_args(argv)
  allowed = time_to_solve.AGENTS + tuple(a for a in time_to_solve.OPTIONAL_AGENTS
                                         if a != "ppo_brax")
  agents = time_to_solve.parse_list(parser, "--agents", args.agents, allowed)
  tasks = time_to_solve.parse_list(parser, "--tasks", args.tasks, time_to_solve.TASKS)
  if args.warm_chunks < 0:
    parser.error(f"--warm-chunks: got {args.warm_chunks}, expected an integer >= 0")

  import jax
  jax.config.update("jax_compilation_cache_dir", None)  # real compile times
  from sea_jax.agents import profiling

  machine = {"platform": platform.platform(), "cpu_count": os.cpu_count(),
             "device": str(jax.devices()[0].device_kind), "load_at_start": time_to_solve._load()}
  rows = []
  for agent in agents:
    for task in tasks:
      print(f"[{time.strftime('%H:%M:%S')}] {agent} on {task} ...", flush=True)
      rows.append(measure(agent, task, args.warm_chunks, args.quick))
  machine["load_at_end"] = time_to_solve._load()
  print(f"\nTime per training chunk by piece ({machine['cpu_count']} CPU cores, "
        f"{machine['device']}; load {machine['load_at_start']} -> {machine['load_at_end']})")
  print(profiling.format_breakdown([(f"{r['agent']} {r['task']}", r) for r in rows]))
  print("\nThe chunk's XLA compile, from XLA:CPU's own profiler events (serial: HLO passes, "
        "thunk and kernel emission; then the kernels' code generation on every core)")
  print(profiling.format_xla_compile([(f"{r['agent']} {r['task']}", r["compile_xla_profile"])
                                      for r in rows]))
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_suffix(".tmp")
  tmp.write_text(json.dumps({"machine": machine, "quick": args.quick, "rows": rows}, indent=1))
  os.replace(tmp, out)
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
