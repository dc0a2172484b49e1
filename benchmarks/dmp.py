"""Benchmark of sea_jax.control.dmp: fit time, and rollouts per second for batches of DMPs.

Each DMP has 3 DOF and 30 basis functions and is rolled out for 1 s at 1 ms (1001 samples of
phase, position, velocity and acceleration). Every DMP in a batch has its own weights, goal and
`tau`. The JAX rollout is `jit(vmap(dmp.rollout))`; the baseline is a plain NumPy loop over time
of the same equations, vectorized over the batch (for batch 1 it is the one-rollout-at-a-time
loop of the NumPy DMP libraries). Batches above `chunk` run as consecutive chunks, so memory
stays at one chunk's trajectories (`chunk * 1001 * 10` floats). Compilation is timed apart.

    python benchmarks/dmp.py                      # full table, writes benchmarks/results/dmp.json
    python benchmarks/dmp.py --batches 1 100 --numpy-max-batch 100
    python benchmarks/dmp.py --quick --out /tmp/dmp.json   # a smoke run in seconds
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

from sea_jax.control import dmp


@dataclasses.dataclass(frozen=True)
class BenchConfig:
  """Benchmark settings."""

  batches: tuple[int, ...] = (1, 10, 100, 1000, 10000, 100000)
  """Batch sizes (number of DMPs rolled out together)."""
  n_basis: int = 30
  """Basis functions per joint."""
  duration: float = 1.0
  """Rollout duration, s."""
  dt: float = 1e-3
  """Rollout step, s."""
  chunk: int = 10000
  """Largest batch run in one call; bigger batches run as consecutive chunks."""
  numpy_max_batch: int = 100000
  """Largest batch the NumPy baseline is run for (it is slow)."""
  min_time: float = 1.0
  """Repeat each measurement until this many seconds have passed (at least once)."""
  out: str = "benchmarks/results/dmp.json"
  """Where the JSON results go."""
  quick: bool = False
  """A smoke run in seconds: batches 1 and 16 (unless --batches is given), each measured once."""


def demo(n: int = 1001, duration: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
  """A smooth 3-DOF demonstration, at rest at both ends; joint 0 returns to its start."""
  t = np.linspace(0.0, duration, n)
  s = t / duration
  m = 10 * s**3 - 15 * s**4 + 6 * s**5
  q = np.stack([0.8 * np.sin(np.pi * m) ** 2, 1.2 * m + 0.2 * np.sin(2 * np.pi * m),
                -0.7 * m + 0.3 * np.sin(np.pi * m) ** 2], axis=1)
  return t, q


def batch_params(p: dmp.DMPParams, b: int, rng: np.random.Generator) -> dmp.DMPParams:
  """`b` DMPs around `p`: weights x (1 + 0.1 N(0, 1)), goal + U(-0.5, 0.5), tau x U(0.8, 1.2)."""
  f = lambda a: jnp.asarray(a, jnp.float32)
  rep = lambda a: jnp.broadcast_to(a, (b,) + a.shape)
  out = jax.tree.map(rep, p)
  return out.replace(
      weights=f(np.asarray(p.weights) * (1 + 0.1 * rng.standard_normal((b,) + p.weights.shape))),
      g=f(np.asarray(p.g) + rng.uniform(-0.5, 0.5, (b, p.n_dof))),
      tau=f(np.asarray(p.tau) * rng.uniform(0.8, 1.2, b)))


def numpy_rollout(p: dmp.DMPParams, n_steps: int, dt: float):
  """Plain NumPy float64 loop of the documented equations over a batch `[B, ...]` of DMPs.

  Exact phase, trapezoidal transformation system (closed form), unscaled forcing term.
  Returns x `[B, n]`, q, qd, qdd `[B, n, n_dof]`.
  """
  a = lambda v: np.asarray(v, np.float64)
  w, c, h, g, tau = a(p.weights), a(p.centres), a(p.widths), a(p.g), a(p.tau)[:, None]
  ax, az, bz = a(p.alpha_x)[:, None], a(p.alpha_z)[:, None], a(p.beta_z)[:, None]
  b, n_dof = g.shape
  k, d = az * bz / tau**2, az / tau
  decay = np.exp(-ax * dt / tau)  # [B, 1]

  def forcing(x):  # x [B, 1] -> [B, n_dof]
    logits = -h * (x - c) ** 2
    psi = np.exp(logits - logits.max(axis=1, keepdims=True))
    phi = x * psi / psi.sum(axis=1, keepdims=True)
    return np.einsum("bjn,bn->bj", w, phi)

  xs, qs, qds, qdds = (np.empty((b, n_steps)), np.empty((b, n_steps, n_dof)),
                       np.empty((b, n_steps, n_dof)), np.empty((b, n_steps, n_dof)))
  x, q, qd = np.ones((b, 1)), a(p.q0).copy(), np.zeros((b, n_dof))
  f0 = forcing(x)
  for i in range(n_steps):
    xs[:, i], qs[:, i], qds[:, i] = x[:, 0], q, qd
    qdds[:, i] = k * (g - q) - d * qd + f0 / tau**2
    x = x * decay
    f1 = forcing(x)
    acc = (k * (g - q - 0.5 * dt * qd) - d * qd + 0.5 * (f0 + f1) / tau**2) / (
        1 + 0.5 * dt * d + 0.25 * dt**2 * k)
    qd_new = qd + dt * acc
    q = q + 0.5 * dt * (qd + qd_new)
    qd, f0 = qd_new, f1
  return xs, qs, qds, qdds


def timed(fn, min_time: float) -> float:
  """Median seconds per call of `fn()` over repeats lasting at least `min_time` in total."""
  times = []
  start = time.perf_counter()
  while not times or (time.perf_counter() - start < min_time and len(times) < 50):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return float(np.median(times))


def main(cfg: BenchConfig) -> dict:
  if cfg.quick:
    batches = cfg.batches if cfg.batches != BenchConfig().batches else (1, 16)
    cfg = dataclasses.replace(cfg, batches=batches, min_time=0.0)
  n_steps = int(round(cfg.duration / cfg.dt)) + 1
  t, q = demo()
  config = dmp.DMPConfig(n_basis=cfg.n_basis)
  dmp.fit(t, q, config=config)  # warm-up (NumPy/LAPACK first call)
  fit_s = timed(lambda: dmp.fit(t, q, config=config), cfg.min_time)
  base = dmp.fit(t, q, config=config)
  rng = np.random.default_rng(0)

  run = jax.jit(jax.vmap(lambda p: dmp.rollout(p, n_steps, cfg.dt)))
  rows = []
  for b in cfg.batches:
    chunk = min(b, cfg.chunk)
    n_chunks = -(-b // chunk)
    ps = batch_params(base, chunk, rng)  # the chunks share one parameter batch: same work
    t0 = time.perf_counter()
    jax.block_until_ready(run(ps))
    compile_s = time.perf_counter() - t0

    def jax_all():
      for _ in range(n_chunks):
        jax.block_until_ready(run(ps))

    jax_s = timed(jax_all, cfg.min_time)
    row = dict(batch=b, chunk=chunk, jax_s=jax_s, jax_rollouts_per_s=b / jax_s,
               jax_compile_s=compile_s, numpy_s=None, numpy_rollouts_per_s=None, speedup=None,
               max_abs_diff_q=None)
    if b <= cfg.numpy_max_batch:
      out = None

      def np_all():
        nonlocal out
        for _ in range(n_chunks):
          out = numpy_rollout(ps, n_steps, cfg.dt)

      np_s = timed(np_all, cfg.min_time if b < 1000 else 0.0)
      diff = float(np.abs(np.asarray(run(ps).q) - out[1]).max())
      row.update(numpy_s=np_s, numpy_rollouts_per_s=b / np_s, speedup=np_s / jax_s,
                 max_abs_diff_q=diff)
    rows.append(row)
    print_row(row, header=len(rows) == 1)

  result = dict(
      benchmark="dmp", n_dof=base.n_dof, n_basis=cfg.n_basis, n_steps=n_steps, dt=cfg.dt,
      fit_ms=1e3 * fit_s, fit_samples=len(t), jax_version=jax.__version__,
      jax_backend=jax.default_backend(), devices=[str(d) for d in jax.devices()],
      cpu_count=os.cpu_count(), platform=platform.platform(), rows=rows)
  print(f"fit: {1e3 * fit_s:.2f} ms for {len(t)} samples x {base.n_dof} DOF, "
        f"{cfg.n_basis} basis functions")
  os.makedirs(os.path.dirname(cfg.out) or ".", exist_ok=True)
  tmp = cfg.out + ".tmp"
  with open(tmp, "w") as fh:
    json.dump(result, fh, indent=2)
  os.replace(tmp, cfg.out)  # a failed run leaves earlier results untouched
  print(f"wrote {cfg.out}")
  return result


def print_row(r: dict, header: bool) -> None:
  if header:
    print(f"{'batch':>7} {'jax s':>9} {'jax rollouts/s':>15} {'compile s':>9} "
          f"{'numpy s':>9} {'numpy rollouts/s':>16} {'speedup':>8} {'max|dq|':>8}")
  opt = lambda v, f: format(v, f) if v is not None else "-"
  print(f"{r['batch']:>7} {r['jax_s']:>9.4f} {r['jax_rollouts_per_s']:>15.1f} "
        f"{r['jax_compile_s']:>9.2f} {opt(r['numpy_s'], '>9.4f'):>9} "
        f"{opt(r['numpy_rollouts_per_s'], '>16.1f'):>16} {opt(r['speedup'], '>8.1f'):>8} "
        f"{opt(r['max_abs_diff_q'], '>8.1e'):>8}", flush=True)


if __name__ == "__main__":
  main(tyro.cli(BenchConfig))
