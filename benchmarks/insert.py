"""The `insert` task's calibration baselines and MJX's speed on its model (issue 12).

Calibration (`--calibrate`, default on): TASK_SPEC's evaluation (256 episodes, fixed seed) of
`sea_jax.envs.insert`'s baselines, each through the internal position controller:

- `descent`: the scripted descent onto the nominal hole (how the shipped demonstration is
  recorded);
- `dmp`: a DMP fit to the shipped demonstration (`sea_jax/envs/data/insert_demo.npz`), replayed;
- `oracle`: the scripted descent onto the displaced hole (it reads the offset, which no
  observation holds).

for each offset range of `--offset-ranges` (and hole half-width `--half-width`): success rate,
final depth shortfall, peak contact force (median, max).

Speed (`--speed`): physics steps/s of the insert model (sphere on the arm, block with its hole, 5
candidate contacts) under random motor torques, the sphere starting in the hole's mouth so that it
is in contact much of the time: native MuJoCo C (`mujoco.rollout`, all cores) against MJX
(`jit(vmap(scan of 10 mjx.step))`, float32) at `--num-envs`; `--experiments` measures each MJX
setting (contact pairs or contype filter, `opt.cone`, solver `iterations`, `ls_iterations`) at
`--experiment-envs`. The machine is shared: each rate is the best of `--repeats` windows, and the
load average is recorded.

    python benchmarks/insert.py                                  # calibration, ~offset 2 and 4 cm
    python benchmarks/insert.py --no-calibrate --speed --experiments
    python benchmarks/insert.py --no-calibrate --learners        # a tiny chunk of every learner

Learners (`--learners`): PPO, SAC, DDPG and TD3, each built by its own `make_trainer` on the
unchanged `InsertEnv` (position mode), run one tiny training chunk and one evaluation (TASK_SPEC's
success test of the task, on 2 episodes): that they run, and their metrics are finite.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import throughput  # noqa: E402  (the arm's benchmark: timing helpers, machine info)

from sea_jax.envs import env as env_lib, evaluation, insert  # noqa: E402
from sea_jax.sim import model as model_lib  # noqa: E402

POLICIES = ("descent", "dmp", "oracle")
SUBSTEPS = 10
MJX_EXPERIMENTS = {
    "pairs (default)": {},
    "contype filter": {"contacts": "filter"},
    "elliptic cone": {"cone": "mjCONE_ELLIPTIC"},
    "iterations 4": {"iterations": 4},
    "iterations 2": {"iterations": 2},
    "ls_iterations 4": {"ls_iterations": 4},
    "iterations 2, ls_iterations 4": {"iterations": 2, "ls_iterations": 4},
    "solver CG": {"solver": "mjSOL_CG"},
}
"""MJX variants of the insert model, one change each from MuJoCo's defaults (Newton solver,
100 iterations, 50 line-search iterations, pyramidal cone)."""


@dataclasses.dataclass(frozen=True)
class InsertBenchConfig:
  """Benchmark settings."""

  calibrate: bool = True
  """Run the calibration baselines."""
  offset_ranges: tuple[float, ...] = (0.02, 0.04)
  """Offset ranges (m) at which to calibrate."""
  half_width: float = 0.026
  """Hole half-width of the calibration, m."""
  policies: tuple[str, ...] = POLICIES
  """Baselines to calibrate: descent, dmp, oracle."""
  episodes: int = evaluation.EVAL_EPISODES
  """Evaluation episodes (TASK_SPEC: 256)."""
  speed: bool = False
  """Measure MJX's and native MuJoCo's physics steps/s on the insert model."""
  num_envs: tuple[int, ...] = (64, 256, 1024, 4096)
  """Sizes of the speed rows."""
  experiments: bool = False
  """Measure each MJX setting of MJX_EXPERIMENTS (at experiment_envs)."""
  experiment_envs: int = 1024
  """num_envs of the experiments."""
  variants: tuple[str, ...] = tuple(MJX_EXPERIMENTS)
  """Which MJX_EXPERIMENTS to measure (each compiles anew: minutes on a busy 2-core machine)."""
  seconds: float = 1.0
  """Length of one timing window, s."""
  repeats: int = 2
  """Timing windows per measurement; the best is reported."""
  learners: bool = False
  """Run one tiny training chunk and evaluation of each learner on the insert env."""
  algos: tuple[str, ...] = ("ppo", "sac", "ddpg", "td3")
  """Learners of `--learners`."""
  out: str = "benchmarks/results/insert.json"
  """Where the JSON results go (written at the end; a failed run leaves the old file)."""

  def __post_init__(self):
    bad = [p for p in self.policies if p not in POLICIES]
    if bad:
      raise ValueError(f"policies: got {bad}, allowed {POLICIES}")
    bad = [v for v in self.variants if v not in MJX_EXPERIMENTS]
    if bad:
      raise ValueError(f"variants: got {bad}, allowed {tuple(MJX_EXPERIMENTS)}")
    if self.episodes < 1 or any(n < 1 for n in self.num_envs) or self.experiment_envs < 1:
      raise ValueError("episodes, num_envs, experiment_envs: each must be >= 1")


# ---------------------------------------------------------------------------------------------
# Calibration.
# ---------------------------------------------------------------------------------------------


def make_policy(env: insert.InsertEnv, name: str):
  """The baseline `name` as an evaluation policy (see the module docstring)."""
  if name == "descent":
    return insert.make_descent_policy(env)
  if name == "oracle":
    return insert.make_descent_policy(env, oracle=True)
  return insert.make_dmp_policy(env)


def calibrate_one(offset_range: float, half_width: float, policy: str, episodes: int) -> dict:
  """TASK_SPEC's evaluation of one baseline at one offset range; summary, timings, load."""
  fixture = model_lib.InsertFixture(hole_half_width=half_width)
  config = env_lib.EnvConfig(task="insert", insert=env_lib.InsertConfig(
      fixture=fixture, offset_range=offset_range))
  env = insert.InsertEnv(config)
  fn = evaluation.state_policy(make_policy(env, policy))
  t0 = time.perf_counter()
  compiled = jax.jit(lambda: evaluation.evaluate(env, fn, episodes)).lower().compile()
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  result = jax.block_until_ready(compiled())
  run_s = time.perf_counter() - t0
  physics = episodes * env.episode_length * SUBSTEPS
  return {"policy": policy, "offset_range": offset_range, "half_width": half_width,
          "clearance": fixture.clearance, **result.summary(), "compile_s": compile_s,
          "run_s": run_s, "physics_steps_per_s": physics / run_s,
          "load_average": os.getloadavg()}


# ---------------------------------------------------------------------------------------------
# Speed.
# ---------------------------------------------------------------------------------------------


def insert_model(settings: dict | None = None) -> mujoco.MjModel:
  """The insert model with the MJX settings of `settings` (see MJX_EXPERIMENTS)."""
  settings = settings or {}
  fixture = model_lib.InsertFixture(contacts=settings.get("contacts", "pairs"))
  m = insert.make_mj_model(env_lib.EnvConfig(task="insert",
                                             insert=env_lib.InsertConfig(fixture=fixture)))
  if "cone" in settings:
    m.opt.cone = getattr(mujoco.mjtCone, settings["cone"])
  if "solver" in settings:
    m.opt.solver = getattr(mujoco.mjtSolver, settings["solver"])
  for name in ("iterations", "ls_iterations"):
    if name in settings:
      setattr(m.opt, name, settings[name])
  return m


def _starts(m: mujoco.MjModel, n: int, rng: np.random.Generator) -> np.ndarray:
  """`[n, nq]` start poses around the insert start, the sphere near or in the hole's mouth."""
  env = _env()
  q = env.inverse_kinematics(env.mouth + np.array([0.0, 0.0, 0.01]), env.start_q)
  qpos = np.tile(m.qpos0, (n, 1))
  jitter = rng.uniform(-0.01, 0.01, (n, 3))
  qpos[:, env.index.q_qpos] = q + jitter
  qpos[:, env.index.theta_qpos] = q + jitter
  return qpos


_ENV = []


def _env() -> insert.InsertEnv:
  if not _ENV:
    _ENV.append(insert.InsertEnv())
  return _ENV[0]


def _ctrl(m: mujoco.MjModel, n: int, rng: np.random.Generator) -> np.ndarray:
  """Gravity-holding torques plus a random push, Nm: the sphere presses on the block and slides."""
  env = _env()
  from sea_jax.sim import dynamics  # noqa: PLC0415
  g = np.asarray(dynamics.gravity_torque(env.geometry, jnp.asarray(env.start_q, float)))
  return g + rng.uniform(-5.0, 5.0, (n, m.nu))


def bench_native(m: mujoco.MjModel, n: int, cfg: InsertBenchConfig) -> dict:
  """Native MuJoCo C via `mujoco.rollout` on all cores (`throughput.native_rate`)."""
  rng = np.random.default_rng(0)
  nstep = int(np.clip(100_000 // n, 50, 1_000))
  return throughput.native_rate(m, _starts(m, n, rng), _ctrl(m, n, rng), nstep, cfg.seconds,
                                cfg.repeats)


def bench_mjx(m: mujoco.MjModel, n: int, cfg: InsertBenchConfig) -> dict:
  """`jit(vmap(scan of 10 mjx.step))`, float32, on the insert model."""
  from mujoco import mjx  # noqa: PLC0415

  rng = np.random.default_rng(0)
  mx = mjx.put_model(m)
  d0 = mjx.make_data(mx)
  data = jax.vmap(lambda q: d0.replace(qpos=q))(jnp.asarray(_starts(m, n, rng), jnp.float32))
  ctrl = jnp.asarray(_ctrl(m, n, rng), jnp.float32)

  def control_step(d, u):
    d = d.replace(ctrl=u)
    return jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=SUBSTEPS)[0]

  timing = throughput.BenchConfig(seconds=cfg.seconds, repeats=cfg.repeats)
  # throughput's timer negates the controls every call; here they are torques around gravity
  # compensation, so it alternates +-(g + push): bounded, and the sphere keeps hitting the block.
  return throughput._bench_jax(jax.vmap(control_step), (data, ctrl), n, timing, SUBSTEPS)


# ---------------------------------------------------------------------------------------------
# Learners.
# ---------------------------------------------------------------------------------------------

TINY_LEARNERS = {
    "ppo": dict(num_envs=8, unroll_length=4, num_minibatches=2, num_updates_per_batch=1,
                iterations_per_chunk=1, policy_hidden_sizes=(16,), value_hidden_sizes=(16,),
                eval_episodes=2),
    "sac": dict(num_envs=8, steps_per_chunk=4, grad_updates_per_step=1, batch_size=16,
                replay_size=1024, min_replay_size=16, hidden_sizes=(16,), eval_episodes=2),
    "ddpg": dict(num_envs=8, steps_per_chunk=4, warmup_steps=16, replay_size=1024, batch_size=16,
                 actor_hidden_sizes=(16,), critic_hidden_sizes=(16,), num_eval_envs=2),
    "td3": dict(num_envs=8, steps_per_chunk=4, warmup_steps=16, replay_size=1024, batch_size=16,
                actor_hidden_sizes=(16,), critic_hidden_sizes=(16,), num_eval_envs=2),
}
"""Tiny settings: plumbing, not learning."""


def run_learner(algo: str) -> dict:
  """One tiny chunk and one evaluation of `algo` on the insert env, via its `make_trainer`."""
  from sea_jax.agents import registry  # noqa: PLC0415

  entry = registry.ALGOS[algo]
  module, config_cls = entry.load()
  config = config_cls(**{**TINY_LEARNERS[algo], **dict(entry.fixed)})
  env = insert.InsertEnv()
  trainer = module.make_trainer(config, env)
  t0 = time.perf_counter()
  state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  chunk = jax.jit(trainer.chunk).lower(state).compile()
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  state, metrics = jax.block_until_ready(chunk(state))
  chunk_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  evaluated = jax.device_get(jax.jit(trainer.evaluate_params)(trainer.policy_params(state)))
  eval_s = time.perf_counter() - t0
  metrics = {k: float(v) for k, v in {**jax.device_get(metrics), **evaluated}.items()}
  return {"algo": algo, "finite": all(np.isfinite(v) for v in metrics.values()),
          "env_steps": float(trainer.env_steps(state)), "compile_s": compile_s, "chunk_s": chunk_s,
          "eval_with_compile_s": eval_s, "eval_success": metrics.get("eval/episode_success"),
          "metrics": metrics, "load_average": os.getloadavg()}


# ---------------------------------------------------------------------------------------------
# Main.
# ---------------------------------------------------------------------------------------------


def main(cfg: InsertBenchConfig) -> None:
  from rich.console import Console  # noqa: PLC0415
  from rich.table import Table  # noqa: PLC0415

  console = Console(width=120)

  def save():
    """Writes what is measured so far (a run stopped midway keeps it); parts not run this time
    keep their previous results."""
    os.makedirs(os.path.dirname(cfg.out) or ".", exist_ok=True)
    old = {}
    if os.path.exists(cfg.out):
      with open(cfg.out) as f:
        old = json.load(f)
    tmp = cfg.out + ".tmp"
    with open(tmp, "w") as f:
      json.dump({**old, **result, "load_average_now": os.getloadavg()}, f, indent=1, default=float)
    os.replace(tmp, cfg.out)

  result = {"benchmark": "insert", "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "machine": throughput.machine_info(), "load_average_start": os.getloadavg(),
            "config": dataclasses.asdict(cfg)}
  if cfg.calibrate:
    rows = []
    for offset in cfg.offset_ranges:
      for policy in cfg.policies:
        r = calibrate_one(offset, cfg.half_width, policy, cfg.episodes)
        rows.append(r)
        result["calibration"] = rows
        save()
        print(f"{policy:8s} offset +-{offset * 100:.1f} cm: success {r['success_rate']:.3f}, "
              f"peak force median {r['peak_contact_force_median']:.1f} N max "
              f"{r['peak_contact_force_max']:.1f} N (run {r['run_s']:.1f} s, compile "
              f"{r['compile_s']:.1f} s, load {r['load_average'][0]:.1f})", flush=True)
    result["calibration"] = rows
    table = Table(title=f"insert calibration ({cfg.episodes} episodes, half-width "
                        f"{cfg.half_width * 100:.1f} cm)")
    for col in ("baseline", "offset", "success", "shortfall p90 (mm)", "peak force median (N)",
                "peak force max (N)"):
      table.add_column(col, justify="right")
    for r in rows:
      table.add_row(r["policy"], f"+-{r['offset_range'] * 100:.0f} cm",
                    f"{100 * r['success_rate']:.1f}%", f"{1e3 * r['final_error_p90']:.1f}",
                    f"{r['peak_contact_force_median']:.1f}", f"{r['peak_contact_force_max']:.1f}")
    console.print(table)

  if cfg.speed or cfg.experiments:
    rows = []
    base = insert_model()
    native = {}
    if cfg.speed:
      for n in cfg.num_envs:
        for backend in ("native", "mjx"):
          r = bench_native(base, n, cfg) if backend == "native" else bench_mjx(base, n, cfg)
          if backend == "native":
            native[n] = r["physics_steps_per_s"]
          rows.append({"backend": backend, "num_envs": n, **r,
                       "ratio_vs_native": r["physics_steps_per_s"] / native[n],
                       "load_average": os.getloadavg()})
          result["speed"] = rows
          save()
          print(f"{backend:6s} {n:5d} envs: {r['physics_steps_per_s'] / 1e3:8.1f} k physics "
                f"steps/s (x{rows[-1]['ratio_vs_native']:.2f} native, compile "
                f"{r['compile_s']:.1f} s, load {os.getloadavg()[0]:.1f})", flush=True)
    result["speed"] = rows
    if cfg.experiments:
      n = cfg.experiment_envs
      exp = []
      for name in cfg.variants:
        settings = MJX_EXPERIMENTS[name]
        r = bench_mjx(insert_model(settings), n, cfg)
        exp.append({"variant": name, "settings": settings, "num_envs": n, **r,
                    "load_average": os.getloadavg()})
        result["experiments"] = exp
        save()
        print(f"  mjx {name:32s} {r['physics_steps_per_s'] / 1e3:8.1f} k/s (compile "
              f"{r['compile_s']:.1f} s, load {os.getloadavg()[0]:.1f})", flush=True)
      result["experiments"] = exp
  if cfg.learners:
    rows = []
    for algo in cfg.algos:
      r = run_learner(algo)
      rows.append(r)
      result["learners"] = rows
      save()
      print(f"{algo:5s} on insert: finite {r['finite']}, {r['env_steps']:.0f} env steps, compile "
            f"{r['compile_s']:.1f} s, chunk {r['chunk_s']:.2f} s, evaluation "
            f"{r['eval_with_compile_s']:.1f} s (load {r['load_average'][0]:.1f})", flush=True)
    result["learners"] = rows
  result["load_average_end"] = os.getloadavg()
  save()
  console.print(f"wrote {cfg.out}")


if __name__ == "__main__":
  try:
    main(tyro.cli(InsertBenchConfig))
  except (ValueError, NotImplementedError) as e:
    raise SystemExit(f"error: {e}") from None
