"""Throughput of the SEA arm's physics: native MuJoCo C, MJX, the fused backend and the env.

Every row steps TASK_SPEC's arm (1 ms Euler steps, contacts off) for `num_envs` independent envs
from random start states under random torques, and reports physics steps/s (and env steps/s: one
env step is one 100 Hz control step, 10 physics steps). Compile time is measured apart from run
time. Rows (`--backends`):

- `native`: MuJoCo C through `mujoco.rollout` with a thread pool over all cores; the reference.
- `mjx-naive`: `jit(vmap(scan of 10 mjx.step))`, float32, the model as compiled.
- `mjx`: the same with the settings that measured fastest without changing the arm's physics
  (see `MJX_SETTINGS` and `--experiments`).
- `fused`: `jit(vmap(scan of 10 fused.step))` (sea_jax.sim.fused), float32.
- `fused-plain`: the same without the partitioner (`put_model(m, partition=False)`): XLA fuses
  the step as it likes. The partitioner's cost model is XLA:CPU's; on a GPU, where a kernel
  launch costs more and recomputation less, this row says whether it still pays.
- `env-mjx`, `env-fused`: `jit(vmap(SeaEnv.step))` with the default EnvConfig (position actions
  through the internal PD, rewards, metrics) on each backend.

The ratio column is physics steps/s over native's at the same num_envs. Each number is the best of
`--repeats` timing windows of `--seconds` each (the machine is shared; best-of is the least noisy
estimate of what the code can do). `--experiments` also measures, at one size, what each MJX
setting does and the accuracy and speed of coarser RK4 steps against a 0.1 ms reference.

    python benchmarks/throughput.py                     # all sizes and rows, ~5 minutes
    python benchmarks/throughput.py --quick             # 1, 1024, 4096 envs, short windows
    python benchmarks/throughput.py --num-envs 4096 --backends native mjx fused --experiments
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import time
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
import tyro

from sea_jax.sim import fused
from sea_jax.sim import model as model_lib

BACKENDS = ("native", "mjx-naive", "mjx", "fused", "fused-plain", "env-mjx", "env-fused")
DEFAULT_BACKENDS = tuple(b for b in BACKENDS if b != "fused-plain")  # 10x slower on CPU
SUBSTEPS = 10  # physics steps per control step, as TASK_SPEC's env


@dataclasses.dataclass(frozen=True)
class BenchConfig:
  """Benchmark settings."""

  num_envs: tuple[int, ...] = (1, 64, 256, 1024, 4096, 16384)
  """Numbers of envs stepped together."""
  backends: tuple[str, ...] = DEFAULT_BACKENDS
  """Rows to measure: native, mjx-naive, mjx, fused, fused-plain, env-mjx, env-fused (all but
  fused-plain by default)."""
  seconds: float = 1.0
  """Length of one timing window, s."""
  repeats: int = 3
  """Timing windows per measurement; the best is reported."""
  quick: bool = False
  """Sizes 1, 1024 and 4096 (unless --num-envs is given), windows of 0.3 s, 2 repeats."""
  experiments: bool = False
  """Also measure each MJX setting and RK4 at coarser steps (at `experiment_envs`)."""
  experiment_envs: int = 4096
  """num_envs of the experiments."""
  out: str = "benchmarks/results/throughput.json"
  """Where the JSON results go (written once, at the end)."""

  def __post_init__(self):
    bad = [b for b in self.backends if b not in BACKENDS]
    if bad:
      raise ValueError(f"backends: got {bad}, allowed {BACKENDS}")
    if not self.num_envs or any(n < 1 for n in self.num_envs):
      raise ValueError(f"num_envs: got {self.num_envs}, each must be >= 1")
    if not self.seconds > 0 or self.repeats < 1:
      raise ValueError(f"seconds, repeats: got {self.seconds}, {self.repeats}; need > 0, >= 1")


# The MJX settings of the `mjx` row: none of them changes the arm's physics (it has no contacts,
# constraints or sensors, and a sparse mass matrix is the same matrix). Each one's effect is
# measured by `--experiments` (MJX_EXPERIMENTS, cumulative).
_FLAGS = ("mjDSBL_CONSTRAINT", "mjDSBL_EQUALITY", "mjDSBL_LIMIT", "mjDSBL_FRICTIONLOSS",
          "mjDSBL_SENSOR", "mjDSBL_WARMSTART")
MJX_EXPERIMENTS = {
    "naive (as compiled: dense jacobian)": {},
    "+jacobian sparse": {"jacobian": "mjJAC_SPARSE"},
    "+disable constraint, limit, equality, frictionloss, sensor, warmstart": {
        "jacobian": "mjJAC_SPARSE", "disableflags": _FLAGS},
    "+XLA:CPU legacy fusion emitters (jit compiler option)": {
        "jacobian": "mjJAC_SPARSE", "disableflags": _FLAGS,
        "compiler_options": {"xla_cpu_use_fusion_emitters": False}},
    "+scan unroll 10": {
        "jacobian": "mjJAC_SPARSE", "disableflags": _FLAGS,
        "compiler_options": {"xla_cpu_use_fusion_emitters": False}, "scan_unroll": 10},
}
MJX_SETTINGS = MJX_EXPERIMENTS["+XLA:CPU legacy fusion emitters (jit compiler option)"]


# ---------------------------------------------------------------------------------------------
# Timing.
# ---------------------------------------------------------------------------------------------


def _best_rate(run_once: Callable[[], None], work_per_call: float, seconds: float,
               repeats: int) -> tuple[float, int]:
  """Best work/s over `repeats` windows of at least `seconds` (and 2 calls) each."""
  best, calls_total = 0.0, 0
  for _ in range(repeats):
    calls, t0 = 0, time.perf_counter()
    while True:
      run_once()
      calls += 1
      elapsed = time.perf_counter() - t0
      if elapsed >= seconds and calls >= 2:
        break
    best = max(best, calls * work_per_call / elapsed)
    calls_total += calls
  return best, calls_total


def _initial_qpos(m: mujoco.MjModel, n: int, rng: np.random.Generator) -> np.ndarray:
  """Random start states within TASK_SPEC's reach box, motors at the link angles."""
  idx = model_lib.ArmIndex.from_model(m)
  q = rng.uniform([-np.pi, -np.pi / 2, -np.pi / 2], [np.pi, np.pi / 2, np.pi / 2], (n, 3))
  qpos = np.tile(m.qpos0, (n, 1))
  qpos[:, idx.q_qpos] = q
  qpos[:, idx.theta_qpos] = q
  return qpos


def _torques(m: mujoco.MjModel, n: int, rng: np.random.Generator) -> np.ndarray:
  """Random motor torques, Nm. The JAX rows flip their sign every control step (a square wave,
  so the arm keeps moving but never spins up); native holds them for at most 2 s per rollout."""
  return rng.uniform(-30, 30, (n, m.nu))


def native_rate(m: mujoco.MjModel, qpos: np.ndarray, ctrl: np.ndarray, nstep: int,
                seconds: float, repeats: int) -> dict:
  """Physics steps/s of MuJoCo C through `mujoco.rollout` on all cores: `len(qpos)` envs from
  `qpos [n, nq]` at rest under constant `ctrl [n, nu]`, `nstep` physics steps per call, the best
  of `repeats` windows of `seconds` (`benchmarks/insert.py` uses it too)."""
  n = len(qpos)
  nthread = os.cpu_count() or 1
  d = mujoco.MjData(m)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state0 = np.zeros((n, mujoco.mj_stateSize(m, spec)))
  for i, q in enumerate(qpos):
    d.qpos[:] = q
    mujoco.mj_getState(m, d, state0[i], spec)
  control = np.repeat(ctrl[:, None, :], nstep, axis=1)
  datas = [mujoco.MjData(m) for _ in range(nthread)]
  out = np.zeros((n, nstep, state0.shape[1]))
  with mujoco.rollout.Rollout(nthread=nthread) as pool:
    run = lambda: pool.rollout([m] * n, datas, state0, control, state=out)
    t0 = time.perf_counter()
    run()
    setup = time.perf_counter() - t0
    rate, calls = _best_rate(run, n * nstep, seconds, repeats)
  return {"physics_steps_per_s": rate, "compile_s": 0.0, "first_call_s": setup, "calls": calls,
          "threads": nthread, "nstep_per_call": nstep, "finite": bool(np.all(np.isfinite(out)))}


def bench_native(m: mujoco.MjModel, n: int, cfg: BenchConfig) -> dict:
  """MuJoCo C via `mujoco.rollout` on all cores (`native_rate`) from random start states under
  random torques."""
  rng = np.random.default_rng(0)
  nstep = int(np.clip(200_000 // n, 100, 2_000))
  result = native_rate(m, _initial_qpos(m, n, rng), _torques(m, n, rng), nstep, cfg.seconds,
                       cfg.repeats)
  assert result["finite"]
  return result


def _bench_jax(fn, args, n: int, cfg: BenchConfig, physics_per_call: int) -> dict:
  """Times `jit(fn)(*args)` fed back on itself: compile apart, then best-of windows.

  `args[1]` (controls or actions) is negated on every call, so the motion stays bounded.
  """
  jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
  t0 = time.perf_counter()
  compiled = jitted.lower(*args).compile()
  compile_s = time.perf_counter() - t0
  state = list(args)
  inputs = [args[1], -args[1]]
  count = [0]

  def run_once():
    count[0] += 1
    state[1] = inputs[count[0] % 2]
    state[0] = compiled(*state)

  t0 = time.perf_counter()
  run_once()
  jax.block_until_ready(state[0])
  first = time.perf_counter() - t0

  def run_and_block():
    run_once()
    jax.block_until_ready(state[0])

  # Block once per call, as an env loop does; the dispatch of one call overlaps nothing.
  rate, calls = _best_rate(run_and_block, n * physics_per_call, cfg.seconds, cfg.repeats)
  leaves = jax.tree_util.tree_leaves(state[0])
  finite = all(bool(jnp.all(jnp.isfinite(x))) for x in leaves
               if jnp.issubdtype(x.dtype, jnp.floating))
  return {"physics_steps_per_s": rate, "compile_s": compile_s, "first_call_s": first,
          "calls": calls, "finite": finite}


def _mjx_model(m: mujoco.MjModel, settings: dict | None) -> mujoco.MjModel:
  """`m` with the options of `settings` (disable flags, jacobian, integrator, timestep) applied."""
  if settings:
    for flag in settings.get("disableflags", ()):
      m.opt.disableflags |= getattr(mujoco.mjtDisableBit, flag)
    if settings.get("jacobian"):
      m.opt.jacobian = getattr(mujoco.mjtJacobian, settings["jacobian"])
    if settings.get("integrator"):
      m.opt.integrator = getattr(mujoco.mjtIntegrator, settings["integrator"])
    if settings.get("timestep"):
      m.opt.timestep = settings["timestep"]
  return m


def bench_mjx(arm: model_lib.ArmConfig, n: int, cfg: BenchConfig, settings: dict | None,
              substeps: int = SUBSTEPS, dtype=jnp.float32) -> dict:
  from mujoco import mjx  # pylint: disable=g-import-not-at-top

  settings = settings or {}
  m = _mjx_model(model_lib.make_model(arm), settings)
  rng = np.random.default_rng(0)
  mx = mjx.put_model(m)
  d0 = mjx.make_data(mx)
  # Under float64 mjx.step returns some int32 fields of make_data as int64: start from its types.
  d0 = jax.tree_util.tree_map(lambda x, s: x.astype(s.dtype), d0, jax.eval_shape(mjx.step, mx, d0))
  data = jax.vmap(lambda q: d0.replace(qpos=q))(jnp.asarray(_initial_qpos(m, n, rng), dtype))
  ctrl = jnp.asarray(_torques(m, n, rng), dtype)
  unroll = settings.get("scan_unroll", 1)

  def control_step(d, u):
    d = d.replace(ctrl=u)
    return jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=substeps,
                        unroll=unroll)[0]

  fn = jax.jit(jax.vmap(control_step), compiler_options=settings.get("compiler_options") or None)
  return _bench_jax(fn, (data, ctrl), n, cfg, substeps)


def bench_fused(arm: model_lib.ArmConfig, n: int, cfg: BenchConfig, substeps: int = SUBSTEPS,
                settings: dict | None = None, dtype=jnp.float32, partition: bool = True) -> dict:
  m = _mjx_model(model_lib.make_model(arm), settings)
  rng = np.random.default_rng(0)
  model = fused.put_model(m, partition=partition)
  d0 = fused.make_data(model)
  data = jax.vmap(lambda q: d0.replace(qpos=q))(jnp.asarray(_initial_qpos(m, n, rng), dtype))
  ctrl = jnp.asarray(_torques(m, n, rng), dtype)

  def control_step(d, u, model):
    d = d.replace(ctrl=u)
    return jax.lax.scan(lambda d, _: (fused.step(model, d), None), d, None, length=substeps)[0]

  fn = jax.jit(jax.vmap(control_step, in_axes=(0, 0, None)))
  return _bench_jax(fn, (data, ctrl, model), n, cfg, substeps)


def bench_env(backend: str, n: int, cfg: BenchConfig) -> dict:
  from sea_jax.envs import env  # pylint: disable=g-import-not-at-top

  e = env.SeaEnv(env.EnvConfig(backend=backend))
  state = jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.PRNGKey(0), n))
  action = jax.random.uniform(jax.random.PRNGKey(1), (n, e.action_size), minval=-1, maxval=1)
  fn = jax.jit(jax.vmap(e.step))
  out = _bench_jax(fn, (state, action), n, cfg, e.config.substeps)
  out["env_config"] = {"task": e.config.task, "action_mode": e.config.action_mode,
                       "substeps": e.config.substeps}
  return out


# ---------------------------------------------------------------------------------------------
# Experiments: what each MJX setting does, and RK4 at coarser steps.
# ---------------------------------------------------------------------------------------------


def _trajectory_error(m: mujoco.MjModel, reference: np.ndarray, seconds: float,
                      ctrl: np.ndarray) -> float:
  d = mujoco.MjData(m)
  d.qpos[:] = _initial_qpos(m, 1, np.random.default_rng(3))[0]
  d.ctrl[:] = ctrl
  for _ in range(int(round(seconds / m.opt.timestep))):
    mujoco.mj_step(m, d)
  return float(np.abs(d.qpos - reference).max()) if reference is not None else d.qpos.copy()


def integrator_accuracy(arm: model_lib.ArmConfig, seconds: float = 1.0) -> list[dict]:
  """Max |qpos - reference| after `seconds` under constant torques, for Euler and RK4 at several
  steps, against RK4 at 0.1 ms (MuJoCo C, float64)."""
  ctrl = np.array([20.0, -30.0, 25.0])
  ref_m = _mjx_model(model_lib.make_model(arm), {"integrator": "mjINT_RK4", "timestep": 1e-4})
  reference = _trajectory_error(ref_m, None, seconds, ctrl)
  rows = []
  for integrator, dt in (("mjINT_EULER", 1e-4), ("mjINT_EULER", 1e-3), ("mjINT_RK4", 1e-3),
                         ("mjINT_RK4", 2e-3), ("mjINT_RK4", 2.5e-3), ("mjINT_RK4", 5e-3),
                         ("mjINT_RK4", 1e-2)):
    m = _mjx_model(model_lib.make_model(arm), {"integrator": integrator, "timestep": dt})
    err = _trajectory_error(m, reference, seconds, ctrl)
    evals = 4 if integrator == "mjINT_RK4" else 1
    rows.append({"integrator": integrator[6:], "timestep": dt, "max_qpos_error_rad": err,
                 "dynamics_evaluations_per_10ms": evals * 0.01 / dt})
  return rows


def run_experiments(cfg: BenchConfig, arm: model_lib.ArmConfig) -> dict:
  """MJX settings one by one, float64, and RK4 at coarser steps, at `cfg.experiment_envs`."""
  n = cfg.experiment_envs
  out = {"num_envs": n, "mjx": [], "dtype": [], "rk4": [],
         "integrator_accuracy": integrator_accuracy(arm)}
  for name, settings in MJX_EXPERIMENTS.items():
    r = bench_mjx(arm, n, cfg, settings)
    out["mjx"].append({"variant": name, "settings": settings, **r})
    print(f"  mjx {name:70s} {r['physics_steps_per_s'] / 1e6:7.3f} M/s "
          f"(compile {r['compile_s']:.1f} s)", flush=True)
  with jax.enable_x64(True):
    for backend in ("mjx", "fused"):
      r = (bench_mjx(arm, n, cfg, MJX_SETTINGS, dtype=jnp.float64) if backend == "mjx"
           else bench_fused(arm, n, cfg, dtype=jnp.float64))
      out["dtype"].append({"backend": backend, "dtype": "float64", **r})
      print(f"  {backend} float64: {r['physics_steps_per_s'] / 1e6:7.3f} M/s "
            f"(compile {r['compile_s']:.1f} s)", flush=True)
  # Coarser steps with RK4: a 10 ms control step as `substeps` RK4 steps of 10/substeps ms.
  for substeps in (10, 4, 2, 1):
    dt = 0.01 / substeps
    for backend in ("mjx", "fused"):
      settings = {**(MJX_SETTINGS if backend == "mjx" else {}), "integrator": "mjINT_RK4",
                  "timestep": dt}
      r = (bench_mjx(arm, n, cfg, settings, substeps=substeps) if backend == "mjx"
           else bench_fused(arm, n, cfg, substeps=substeps, settings=settings))
      control_rate = r["physics_steps_per_s"] / substeps
      out["rk4"].append({"backend": backend, "timestep": dt, "substeps": substeps,
                         "control_steps_per_s": control_rate, **r})
      print(f"  {backend} RK4 {dt * 1e3:4.1f} ms x{substeps:2d}: "
            f"{control_rate / 1e3:8.1f} k control steps/s = "
            f"{control_rate * SUBSTEPS / 1e6:.3f} M Euler-1ms-equivalent physics steps/s", flush=True)
  return out


# ---------------------------------------------------------------------------------------------
# Main.
# ---------------------------------------------------------------------------------------------


def machine_info() -> dict:
  cpu = platform.processor()
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
  except (OSError, StopIteration):
    pass
  return {"cpu_count": os.cpu_count(), "cpu": cpu, "platform": platform.platform(),
          "python": platform.python_version(), "jax": jax.__version__,
          "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else None,
          "mujoco": mujoco.__version__, "device": str(jax.devices()[0]),
          "xla_flags": os.environ.get("XLA_FLAGS", "")}


def main(cfg: BenchConfig) -> None:
  from rich.console import Console  # pylint: disable=g-import-not-at-top
  from rich.table import Table  # pylint: disable=g-import-not-at-top

  console = Console(width=120)
  if cfg.quick:
    # Explicit sizes are kept (`--quick --num-envs 8` runs 8 envs, not the quick set).
    sizes = cfg.num_envs if cfg.num_envs != BenchConfig().num_envs else (1, 1024, 4096)
    cfg = dataclasses.replace(cfg, num_envs=sizes, seconds=min(cfg.seconds, 0.3),
                              repeats=min(cfg.repeats, 2))
  arm = model_lib.ArmConfig()
  m = model_lib.make_model(arm)
  result = {"benchmark": "throughput", "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "machine": machine_info(), "load_average_start": os.getloadavg(),
            "config": dataclasses.asdict(cfg), "mjx_settings": MJX_SETTINGS,
            "substeps": SUBSTEPS, "timestep": m.opt.timestep, "rows": [], "skipped": []}
  env_ok = True
  try:
    from sea_jax.envs import env as _  # noqa: F401  pylint: disable=g-import-not-at-top
  except ImportError as e:  # the env is another issue's; benchmark it when present
    env_ok = False
    result["skipped"].append(f"env rows: {e}")
    console.print(f"[yellow]env rows skipped: {e}[/yellow]")

  native = {}
  for n in cfg.num_envs:
    for backend in cfg.backends:
      if backend.startswith("env-") and not env_ok:
        continue
      if backend == "native":
        r = bench_native(m, n, cfg)
        native[n] = r["physics_steps_per_s"]
      elif backend == "mjx-naive":
        r = bench_mjx(arm, n, cfg, None)
      elif backend == "mjx":
        r = bench_mjx(arm, n, cfg, MJX_SETTINGS)
      elif backend in ("fused", "fused-plain"):
        r = bench_fused(arm, n, cfg, partition=backend == "fused")
      else:
        r = bench_env(backend[4:], n, cfg)
      row = {"backend": backend, "num_envs": n, **r,
             "env_steps_per_s": r["physics_steps_per_s"] / SUBSTEPS,
             "ratio_vs_native": r["physics_steps_per_s"] / native[n] if n in native else None}
      result["rows"].append(row)
      ratio = f"{row['ratio_vs_native']:.2f}" if row["ratio_vs_native"] else "-"
      print(f"{backend:10s} {n:6d} envs: {row['physics_steps_per_s'] / 1e6:8.3f} M physics "
            f"steps/s, x{ratio} native, compile {row['compile_s']:.1f} s", flush=True)

  if cfg.experiments:
    print(f"experiments at {cfg.experiment_envs} envs:", flush=True)
    result["experiments"] = run_experiments(cfg, arm)
  result["load_average_end"] = os.getloadavg()

  table = Table(title=f"SEA arm throughput ({result['machine']['cpu_count']} cores, "
                      f"{result['machine']['cpu']}, load {result['load_average_start'][0]:.1f})")
  for col in ("backend", "num_envs", "M physics steps/s", "k env steps/s", "x native",
              "compile s"):
    table.add_column(col, justify="right")
  for row in result["rows"]:
    table.add_row(row["backend"], str(row["num_envs"]), f"{row['physics_steps_per_s'] / 1e6:.3f}",
                  f"{row['env_steps_per_s'] / 1e3:.1f}",
                  f"{row['ratio_vs_native']:.2f}" if row["ratio_vs_native"] else "-",
                  f"{row['compile_s']:.1f}")
  console.print(table)
  os.makedirs(os.path.dirname(cfg.out) or ".", exist_ok=True)
  tmp = cfg.out + ".tmp"
  with open(tmp, "w") as f:
    json.dump(result, f, indent=1, default=float)
  os.replace(tmp, cfg.out)  # a failed run leaves earlier results untouched
  console.print(f"wrote {cfg.out}")


if __name__ == "__main__":
  try:
    main(tyro.cli(BenchConfig))
  except (ValueError, NotImplementedError) as e:
    raise SystemExit(f"error: {e}") from None
