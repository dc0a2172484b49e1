"""Guided exploration's local controllers alone: iLQR on fitted models, per condition, no actor.

The model-based baseline of issue 13 on `reach-payload` (TASK_SPEC v2): each condition (an
episode's start, goal and unknown payload and stiffness, from its reset key) starts from the
classical controller (the quintic reference through the internal PD, which droops under the
payload), and every iteration runs `--rollouts` noisy rollouts of its current controller, fits
per-decision linear dynamics to them and takes one trust-region iLQR step
(`sea_jax.agents.guided.improve`), exactly as `ddpg.DDPGConfig(exploration='guided')` does
inside its chunks. After each iteration the controllers are also run without noise, and scored by
TASK_SPEC's success test: the success of the local controllers on their own conditions, and the
env steps spent (the noisy rollouts only; the noiseless scoring runs are not counted).

What this is not: a policy. A condition's controller is fitted to that one episode's hidden
parameters from rollouts of that same episode, which a real task does not allow; the actor of
the guided learner is what must generalize to new episodes (its rows are
`benchmarks/time_to_solve.py --agents ddpg_guided`).

    python benchmarks/guided.py                     # 32 conditions x 8 rollouts, 6 iterations, seeds 0,1,2
    python benchmarks/guided.py --conditions 16 --rollouts 16 --iterations 8 --seeds 0
    python benchmarks/guided.py --task insert      # the controllers track each episode's descent
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import time_to_solve  # noqa: E402  (the shared helpers: parse_seeds, format_range)

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
TASKS = ("reach-payload", "insert")


def make_run(task: str, conditions: int, rollouts: int, iterations: int, noise: float,
             action_repeat: int = 5):
  """`run(seed) -> {"seed", "points"}`: one seed's conditions' success and final error after
  each iteration (the programs compiled once, for every seed)."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from sea_jax.agents import base, guided
  from sea_jax.envs import env as env_lib
  from sea_jax.envs import make, model_based

  env = make.make_env(env_lib.EnvConfig(task=task, action_mode="position"))
  config = guided.GuidedConfig(rollouts=rollouts, condition_iterations=iterations + 1,
                               noise=noise, actor_rollouts=0)
  T = env.episode_length // action_repeat
  arm = jax.vmap(lambda d: model_based.arm_state(env, d))

  def rollouts_of(conds, rng, noise):
    state = jax.vmap(env.reset)(guided.env_keys(conds, rollouts))

    def body(state, inp):
      k, key = inp
      x = arm(state.pipeline_state)
      a, _ = guided.actions(conds, x, k, rollouts, noise, key)
      return base.repeat_step(env, state, a, action_repeat).env_state, (x, a)

    state, (xs, us) = jax.lax.scan(body, state, (jnp.arange(T), jax.random.split(rng, T)))
    xs = jnp.concatenate([xs, arm(state.pipeline_state)[None]]).swapaxes(0, 1)
    return xs, us.swapaxes(0, 1), jax.vmap(env.final_outcome)(state)

  @jax.jit
  def score(conds, rng):
    _, _, clean = rollouts_of(conds, rng, 0.0)
    pick = lambda a: a[::rollouts]
    return pick(clean.success), pick(clean.final_error), pick(clean.peak_contact_force)

  @jax.jit
  def iteration(conds, rng):
    xs, us, _ = rollouts_of(conds, rng, config.noise)
    conds, metrics = guided.improve(conds, xs, us, rollouts, config)
    return conds, metrics, score(conds, jax.random.fold_in(rng, 1))

  first = jax.jit(lambda rng: guided.initial_conditions(env, rng, conditions, T, action_repeat,
                                                        config))

  def point(i, scored, wall_s, metrics):
    success, error, force = (np.asarray(a) for a in scored)
    return {"iteration": i, "env_steps": i * conditions * rollouts * env.episode_length,
            "success": float(np.mean(success)), "final_error_median": float(np.median(error)),
            "peak_contact_force_median": float(np.median(force)), "wall_s": wall_s,
            **{k: float(v) for k, v in metrics.items()}}

  def run(seed: int) -> dict:
    rng = jax.random.PRNGKey(seed)
    conds = first(rng)
    points = [point(0, score(conds, rng), 0.0, {})]
    start = time.monotonic()
    for i in range(1, iterations + 1):
      conds, metrics, scored = iteration(conds, jax.random.fold_in(rng, i))
      jax.block_until_ready(scored)
      points.append(point(i, scored, time.monotonic() - start, metrics))
      print(f"  seed {seed} iteration {i}: success {points[-1]['success']:.1%}, median final "
            f"error {points[-1]['final_error_median']:.2e}, KL {metrics['guided_kl']:.2f}",
            flush=True)
    return {"seed": seed, "points": points}

  return run


def summarize(runs: list[dict]) -> list[dict]:
  """Per iteration: the median over seeds of success and final error, with `<key>_range`
  `[min, max]` (`time_to_solve.format_range`'s row format)."""
  import numpy as np
  rows = []
  for i in range(len(runs[0]["points"])):
    pts = [r["points"][i] for r in runs]
    row = {"iteration": i, "env_steps": pts[0]["env_steps"], "seeds": [r["seed"] for r in runs]}
    for key in ("success", "final_error_median", "peak_contact_force_median"):
      vals = [p[key] for p in pts]
      row[key] = float(np.median(vals))
      row[f"{key}_range"] = [min(vals), max(vals)]
    rows.append(row)
  return rows


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--task", default="reach-payload", choices=TASKS,
                      help="reach-payload (fused backend) or insert (MJX with contacts; the "
                           "controllers track the descent onto each episode's hole)")
  parser.add_argument("--conditions", type=int, default=32)
  parser.add_argument("--rollouts", type=int, default=8)
  parser.add_argument("--iterations", type=int, default=6)
  parser.add_argument("--noise", type=float, default=0.02)
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--out", type=pathlib.Path, default=None,
                      help="default results/guided.json (reach-payload), guided_insert.json")
  args = parser.parse_args(argv)
  seeds = time_to_solve.parse_seeds(parser, args.seeds)
  if args.out is None:
    args.out = RESULTS / ("guided.json" if args.task == "reach-payload" else "guided_insert.json")
  for name in ("conditions", "rollouts", "iterations"):
    if getattr(args, name) < 1 or (name == "rollouts" and args.rollouts < 2):
      parser.error(f"--{name}: got {getattr(args, name)}, must be >= {2 if name == 'rollouts' else 1}")
  load = os.getloadavg()
  run = make_run(args.task, args.conditions, args.rollouts, args.iterations, args.noise)
  runs = [run(s) for s in seeds]
  rows = summarize(runs)
  fmt = time_to_solve.format_range
  unit = "m" if args.task == "insert" else "rad"
  print(f"\nlocal controllers alone on {args.task} ({args.conditions} conditions x "
        f"{args.rollouts} rollouts, seeds {seeds}; median [min-max])")
  print(f"{'iteration':>9} {'env steps':>10} {'success':>22} {'median final error, ' + unit:>30} "
        f"{'peak contact force, N':>26}")
  for r in rows:
    print(f"{r['iteration']:>9} {r['env_steps'] / 1e6:>9.2f}M "
          f"{fmt(r, 'success', '.1f', 100, '%'):>22} {fmt(r, 'final_error_median', '.1e'):>30} "
          f"{fmt(r, 'peak_contact_force_median', '.1f'):>26}")
  out = {"task": args.task, "action_mode": "position", "conditions": args.conditions,
         "rollouts": args.rollouts, "noise": args.noise, "seeds": seeds, "rows": rows,
         "runs": runs, "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                   "load_before": load, "load_after": os.getloadavg()}}
  args.out.parent.mkdir(parents=True, exist_ok=True)
  tmp = args.out.with_suffix(".tmp")
  tmp.write_text(json.dumps(out, indent=1))
  os.replace(tmp, args.out)
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
