"""Benchmark of model-based control: iLQR with exact Jacobians and with fitted linear models.

On `reach` episodes with nominal parameters in torque mode (the nominal-parameter episodes of
`reach-payload`; the evaluation keys are TASK_SPEC's, the first `--episodes` of the 256), each
episode is planned once from its start over the whole 5 s horizon (500 control steps), then
executed in the env as the time-varying linear controller `u_t = u_bar_t + k_t + K_t (x_t -
x_bar_t)` (`sea_jax.envs.model_based`). Two linearizations:

- exact: `jax.jacfwd` of one control step of the fused backend (10 physics substeps);
- fitted: at every iLQR linearization, `--fit-rollouts` rollouts of the current controller with
  `--noise` action noise, fitted per time step by `linear_models.fit_linear_dynamics`. The forward
  line searches run the env in both cases; "env steps" counts every simulated control step of the
  fits and of the line searches (and of the first rollout).

Reported per variant: TASK_SPEC success rate, median / max final error, plan iterations, wall
time of planning (compiled; the compilation is timed apart) and env steps.

The model comparison (the figure): around the exact iLQR solution of one episode, rollouts of its
controller plus noise; the fitted models from `N` rollouts against the exact linearization, on
fresh rollouts: the one-step prediction error at every step, and the open-loop prediction error of
the linear models run over the whole horizon from the true start with the true actions.

    python benchmarks/ilqr.py                 # writes benchmarks/results/ilqr.json, docs/ilqr_models.png
    python benchmarks/ilqr.py --episodes 4 --fit-rollouts 32
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from sea_jax.control import ilqr, linear_models
from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation, model_based


@dataclasses.dataclass(frozen=True)
class BenchConfig:
  """Benchmark settings."""

  episodes: int = 8
  """Evaluation episodes (the first of TASK_SPEC's 256 `reach` episodes)."""
  fit_rollouts: int = 32
  """Rollouts per fitted linearization."""
  noise: float = 0.02
  """Action noise of the fitting rollouts (of the torque limit: 0.02 = 2 Nm)."""
  model_batches: tuple[int, ...] = (16, 128, 1024)
  """Rollouts per fit in the model comparison."""
  max_iterations: int = 100
  """iLQR iterations."""
  skip_fitted: bool = False
  """Only the exact-Jacobian iLQR and the model comparison."""
  out: str = "benchmarks/results/ilqr.json"
  """Where the JSON results go."""
  figure: str = "docs/ilqr_models.png"
  """Where the model-comparison figure goes ('' for none)."""


def _timed(fn, *args):
  """Compiles `jax.jit(fn)` for `args`, then runs it once: (output, compile s, run s)."""
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  t1 = time.perf_counter()
  out = jax.block_until_ready(compiled(*args))
  return out, t1 - t0, time.perf_counter() - t1


def run_variant(env, planner, keys, name: str, fit_rollouts: int, line_search_steps: int) -> dict:
  """Plans every episode at reset, executes the controllers, scores by TASK_SPEC's test."""
  planned = model_based.PlanningWrapper(env, planner)
  states, t_compile, t_plan = _timed(jax.vmap(planned.reset), keys)
  policy = model_based.make_ilqr_policy(env)

  def execute(states):
    def body(s, _):
      return jax.vmap(planned.step)(s, jax.vmap(policy)(s)), None

    s, _ = jax.lax.scan(body, states, None, length=env.episode_length)
    js = jax.vmap(env.joint_state)(s.pipeline_state)
    goal = s.info["goal"]
    err = jnp.max(jnp.abs(env_lib.wrap_error(js["q"], goal)), axis=-1)
    ok = env_lib.success(js["q"], js["qvel"], goal) & (s.done == 0)
    return ok, err, jnp.max(jnp.abs(js["qvel"]), axis=-1)

  (ok, err, speed), _, t_exec = _timed(execute, states)
  info = jax.tree.map(np.asarray, states.info)
  T, E = env.episode_length, len(keys)
  fits = int(info["plan_linearizations"].sum()) if fit_rollouts else 0
  env_steps = (fits * fit_rollouts * T + int(info["plan_forward_passes"].sum())
               * line_search_steps * T + E * T)
  err = np.asarray(err)
  return {
      "variant": name, "episodes": E, "success_rate": float(np.mean(np.asarray(ok))),
      "final_error_median": float(np.median(err)), "final_error_max": float(err.max()),
      "final_speed_median": float(np.median(np.asarray(speed))),
      "iterations_median": float(np.median(info["plan_iterations"])),
      "converged": float(np.mean(info["plan_converged"])),
      "plan_wall_s": t_plan, "plan_compile_s": t_compile, "execute_wall_s": t_exec,
      "env_steps": env_steps, "env_steps_fitting": fits * fit_rollouts * T,
  }


def model_comparison(env, key, batches, noise) -> dict:
  """One-step and open-loop prediction errors of fitted models and the exact linearization."""
  step = model_based.make_step_fn(env)
  planner = model_based.make_planner(env)

  def run(key):
    state = env.reset(key)
    res = planner(state, key)
    x0 = res.x[0]
    c = res.controller
    nominal = c.replace(k=jnp.zeros_like(c.k))
    A, B = ilqr.exact_linearization(lambda x, u, t: step(x, u))(res.x, res.u, None, None)
    xh, uh = model_based.collect_rollouts(step, nominal, x0, noise, 64, jax.random.fold_in(key, 9))
    truth = xh[:, 1:]

    def exact_one(x, u):
      return res.x[1:] + jnp.einsum("tij,ntj->nti", A, x - res.x[:-1]) + jnp.einsum(
          "tij,ntj->nti", B, u - res.u)

    def open_loop(pred_fn):
      def body(xhat, inp):
        t, u = inp
        x1 = pred_fn(xhat, u, t)
        return x1, x1

      def one(u):
        _, xs = jax.lax.scan(body, x0, (jnp.arange(u.shape[0]), u))
        return xs

      return jax.vmap(one)(uh)

    exact_fn = lambda x, u, t: res.x[t + 1] + A[t] @ (x - res.x[t]) + B[t] @ (u - res.u[t])
    # Per step: RMS over the fresh rollouts of the largest link-angle error (rad).
    q_err = lambda p: jnp.sqrt(jnp.mean(jnp.max(jnp.abs(p[..., :3] - truth[..., :3]), -1)**2, 0))
    out = {"exact": (q_err(exact_one(xh[:, :-1], uh)), q_err(open_loop(exact_fn))),
           "spread": q_err(jnp.broadcast_to(res.x[1:], truth.shape))}
    for b in batches:
      xs, us = model_based.collect_rollouts(step, nominal, x0, noise, b, jax.random.fold_in(key, b))
      fit = linear_models.fit_linear_dynamics(xs, us)
      out[f"fit_{b}"] = (q_err(linear_models.predict(fit, xh, uh)),
                         q_err(open_loop(linear_models.linear_dynamics_fn(fit))))
    return out

  out, t_compile, t_run = _timed(run, key)
  return {k: (np.asarray(v[0]).tolist(), np.asarray(v[1]).tolist()) if isinstance(v, tuple)
          else np.asarray(v).tolist() for k, v in out.items()}


def plot(models: dict, dt: float, path: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=False)
  names = ["exact"] + sorted((k for k in models if k.startswith("fit_")),
                             key=lambda k: int(k.split("_")[1]))
  for name in names:
    one, ol = models[name]
    t = (np.arange(len(one)) + 1) * dt
    label = "exact Jacobians" if name == "exact" else f"fitted, {name.split('_')[1]} rollouts"
    axes[0].semilogy(t, one, label=label)
    axes[1].semilogy(t, ol, label=label)
  t = (np.arange(len(models["spread"])) + 1) * dt
  for ax in axes:
    ax.semilogy(t, models["spread"], "k:", label="rollouts about the nominal")
    ax.set_xlabel("time, s")
    ax.grid(True, which="both", alpha=0.3)
  axes[0].set_ylabel("RMS max-joint link-angle error, rad")
  axes[0].set_title("one-step prediction")
  axes[1].set_title("open-loop prediction over the horizon")
  axes[1].legend(fontsize=8)
  fig.tight_layout()
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  fig.savefig(path, dpi=110)


def main(cfg: BenchConfig) -> dict:
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="reach", action_mode="torque"))
  keys = evaluation.evaluation_keys(cfg.episodes)
  pcfg = model_based.PlannerConfig(ilqr=ilqr.ILQRConfig(max_iterations=cfg.max_iterations))
  load0 = os.getloadavg()
  rows = []
  ls = pcfg.ilqr.line_search_steps
  exact = model_based.make_planner(env, pcfg)
  rows.append(run_variant(env, exact, keys, "exact Jacobians", 0, ls))
  print(rows[-1], flush=True)
  if not cfg.skip_fitted:
    fitted = model_based.make_planner(
        env, pcfg, linearize_fn=lambda step: model_based.make_fitted_linearization(
            step, cfg.fit_rollouts, cfg.noise))
    rows.append(run_variant(env, fitted, keys, f"fitted ({cfg.fit_rollouts} rollouts/fit)",
                            cfg.fit_rollouts, ls))
    print(rows[-1], flush=True)
  models = model_comparison(env, keys[0], cfg.model_batches, cfg.noise)
  load1 = os.getloadavg()

  print(f"\n| variant | episodes | success | median final error | max final error | iterations "
        f"(median) | plan wall time | compile | env steps (fitting) |")
  print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
  for r in rows:
    print(f"| {r['variant']} | {r['episodes']} | {100 * r['success_rate']:.0f}% | "
          f"{r['final_error_median']:.1e} rad | {r['final_error_max']:.1e} rad | "
          f"{r['iterations_median']:.0f} | {r['plan_wall_s']:.1f} s | {r['plan_compile_s']:.1f} s | "
          f"{r['env_steps'] / 1e6:.2f} M ({r['env_steps_fitting'] / 1e6:.2f} M) |")
  print("\nmodel comparison (episode 0; RMS max-joint link-angle error, rad, at t = 0.1 / 1 / 5 s):")
  for name in ["exact"] + [k for k in models if k.startswith("fit_")]:
    one, ol = (np.asarray(a) for a in models[name])
    pick = lambda a: " / ".join(f"{a[i]:.1e}" for i in (9, 99, len(a) - 1))
    print(f"  {name:10s} one-step {pick(one)}   open-loop {pick(ol)}")
  print(f"load average {load0[0]:.1f} -> {load1[0]:.1f}")

  result = {"rows": rows, "models": models, "config": dataclasses.asdict(cfg),
            "machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "cpus": os.cpu_count(), "device": str(jax.devices()[0]),
                        "load_average_start": load0, "load_average_end": load1}}
  os.makedirs(os.path.dirname(cfg.out) or ".", exist_ok=True)
  with open(cfg.out, "w") as f:
    json.dump(result, f, indent=1)
  if cfg.figure:
    plot(models, env.dt, cfg.figure)
  return result


if __name__ == "__main__":
  main(tyro.cli(BenchConfig))
