"""The fused physics step against this CPU's roofline: flops and bytes per env step, peak, measured.

What one physics step of one env costs is counted two ways: XLA's own cost analysis of the
compiled `jit(vmap(fused.step))` (flops, transcendentals and bytes accessed, divided by the
number of envs), and the step's jaxpr (elementwise primitives counted by kind, unbatched). The
CPU's peak is `cores x fp32 SIMD lanes x 2 (FMA) x FMA units x clock` (from /proc/cpuinfo and
lscpu flags; FMA units per core assumed 2 on an AVX-512 Xeon, 1 otherwise, and stated in the JSON)
and its memory bandwidth is measured with a NumPy copy of a 1 GiB array (`--copy-mib`). The
roofline's bound for the step is then `min(peak flops, arithmetic intensity x bandwidth)`, and
the measured throughput (best of 3 one-second windows of 10 scanned steps, as
benchmarks/throughput.py) sits beside it.

    python benchmarks/roofline.py                     # 4096 envs; table and benchmarks/results/roofline.json
    python benchmarks/roofline.py --num-envs 1024 16384 --out /tmp/roofline.json
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import throughput  # noqa: E402  (the same workload and timing as the throughput table)

from sea_jax.sim import fused  # noqa: E402
from sea_jax.sim import model as model_lib  # noqa: E402

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
ARITHMETIC = {"add": 1, "sub": 1, "mul": 1, "div": 1, "neg": 1, "max": 1, "min": 1, "abs": 1,
              "select_n": 1, "sign": 1, "integer_pow": 1, "square": 1, "fma": 2}
TRANSCENDENTAL = {"sin", "cos", "exp", "log", "tanh", "sqrt", "rsqrt", "atan2", "pow", "logistic"}


def jaxpr_counts(fn, *args) -> dict[str, int]:
  """Primitive counts of `fn`'s jaxpr, sub-jaxprs included (unbatched, elementwise scalars)."""
  counts: collections.Counter = collections.Counter()

  def walk(jaxpr):
    for eqn in jaxpr.eqns:
      size = max((int(np.prod(v.aval.shape)) for v in eqn.outvars if hasattr(v.aval, "shape")),
                 default=1)
      counts[eqn.primitive.name] += size
      for p in eqn.params.values():
        for sub in (p if isinstance(p, (tuple, list)) else (p,)):
          if hasattr(sub, "eqns"):
            walk(sub)
          elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
            walk(sub.jaxpr)

  walk(jax.make_jaxpr(fn)(*args).jaxpr)
  return dict(counts)


def entry_kernels(hlo_text: str) -> dict[str, int]:
  """The instructions XLA:CPU runs one after another for one step (the optimized module's entry
  computation, by opcode: each `fusion` is one loop over the batch, reading its operands from
  and writing its result to memory)."""
  counts: collections.Counter = collections.Counter()
  entry = hlo_text[hlo_text.index("\nENTRY"):]
  for line in entry.splitlines()[1:]:
    if line.startswith("}"):
      break
    rhs = line.split(" = ", 1)[1] if " = " in line else ""
    words = rhs.split("(", 1)[0].split()
    if words and words[-1] not in ("parameter", "tuple", "get-tuple-element", "constant"):
      counts[words[-1]] += 1
  return dict(counts)


def cpu_peak() -> dict:
  """fp32 peak of this CPU from its flags and clock (a stated estimate, not a measurement)."""
  flags, mhz = set(), None
  with open("/proc/cpuinfo") as f:
    for line in f:
      if line.startswith("flags") and not flags:
        flags = set(line.split(":", 1)[1].split())
      if line.startswith("cpu MHz") and mhz is None:
        mhz = float(line.split(":", 1)[1])
  lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
  # Two FMA pipes per core on AVX-512 Xeons and on AMD's Zen cores (AVX2, 256 bits), else one.
  amd = any(line.startswith("vendor_id") and "AMD" in line for line in open("/proc/cpuinfo"))
  fma_units = 2 if "avx512f" in flags or (amd and "fma" in flags) else 1
  cores = os.cpu_count()
  ghz = (mhz or 2000.0) / 1000
  return {"cores": cores, "fp32_lanes": lanes, "fma": "fma" in flags, "fma_units_assumed": fma_units,
          "clock_ghz": ghz, "clock_source": "cpuinfo" if mhz else "assumed (not reported)",
          "peak_gflops": cores * lanes * 2 * fma_units * ghz}


def memory_bandwidth(size_bytes: int = 1 << 30, repeats: int = 3) -> float:
  """Bytes/s of a NumPy copy (read + write counted), best of `repeats`."""
  a = np.ones(size_bytes // 4, np.float32)
  b = np.empty_like(a)
  best = 0.0
  for _ in range(repeats):
    t0 = time.perf_counter()
    np.copyto(b, a)
    best = max(best, 2 * a.nbytes / (time.perf_counter() - t0))
  return best


def measure(num_envs: int, cfg) -> dict:
  arm = model_lib.ArmConfig()
  m = model_lib.make_model(arm)
  model = fused.put_model(m)
  d0 = fused.make_data(model)
  data = jax.vmap(lambda _: d0)(jnp.arange(num_envs))
  one_step = jax.jit(jax.vmap(fused.step, in_axes=(None, 0)))
  compiled = one_step.lower(model, data).compile()
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  kernels = entry_kernels(compiled.as_text())
  counts = jaxpr_counts(fused.step, model, d0)
  arithmetic = sum(n * ARITHMETIC[p] for p, n in counts.items() if p in ARITHMETIC)
  transcendental = sum(n for p, n in counts.items() if p in TRANSCENDENTAL)
  state_bytes = sum(np.asarray(x).nbytes for x in jax.tree.leaves(d0))
  rate = throughput.bench_fused(arm, num_envs, cfg)  # physics steps/s, 10 scanned steps per call
  steps_per_s = rate["physics_steps_per_s"]
  return {
      "num_envs": num_envs,
      "xla_flops_per_env_step": float(cost.get("flops", 0.0)) / num_envs,
      "xla_transcendentals_per_env_step": float(cost.get("transcendentals", 0.0)) / num_envs,
      "xla_bytes_per_env_step": float(cost.get("bytes accessed", 0.0)) / num_envs,
      "jaxpr_arithmetic_per_env_step": arithmetic,
      "jaxpr_transcendentals_per_env_step": transcendental,
      "state_bytes_per_env": state_bytes,
      "kernels_per_step": kernels,
      "measured_physics_steps_per_s": steps_per_s,
  }


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--num-envs", type=int, nargs="+", default=[4096])
  parser.add_argument("--seconds", type=float, default=1.0)
  parser.add_argument("--out", default=str(RESULTS / "roofline.json"))
  parser.add_argument("--copy-mib", type=int, default=1024,
                      help="size of the NumPy copy that measures the memory bandwidth (MiB); "
                           "far above the last-level cache either way")
  args = parser.parse_args(argv)
  if any(n < 1 for n in args.num_envs):
    parser.error(f"--num-envs: got {args.num_envs}, each must be >= 1")
  if args.copy_mib < 1:
    parser.error(f"--copy-mib: got {args.copy_mib}, must be >= 1")
  cfg = throughput.BenchConfig(seconds=args.seconds)
  peak = cpu_peak()
  bandwidth = memory_bandwidth(args.copy_mib << 20)
  rows = []
  for n in args.num_envs:
    r = measure(n, cfg)
    flops = r["xla_flops_per_env_step"] + 10 * r["xla_transcendentals_per_env_step"]
    # Memory: the state read and written once per step is the least traffic a step can have.
    intensity = flops / max(2 * r["state_bytes_per_env"], 1)
    bound = min(peak["peak_gflops"] * 1e9, intensity * bandwidth) / max(flops, 1)
    # What XLA's program moves: every kernel reads its operands and writes its result, so the
    # step's traffic is XLA's bytes accessed, not the state's (intermediates in memory).
    xla_bound = min(peak["peak_gflops"] * 1e9 / max(flops, 1),
                    bandwidth / max(r["xla_bytes_per_env_step"], 1))
    r.update({"flops_counted_per_env_step": flops, "arithmetic_intensity": intensity,
              "roofline_physics_steps_per_s": bound,
              "xla_traffic_bound_physics_steps_per_s": xla_bound,
              "achieved_bytes_per_s": r["measured_physics_steps_per_s"] * r[
                  "xla_bytes_per_env_step"],
              "achieved_gflops": r["measured_physics_steps_per_s"] * flops / 1e9,
              "fraction_of_roofline": r["measured_physics_steps_per_s"] / bound})
    rows.append(r)
  out = {"cpu": peak, "memory_bandwidth_bytes_per_s": bandwidth, "rows": rows,
         "load": open("/proc/loadavg").read().split()[:3],
         "note": "flops counted = XLA flops + 10 per transcendental (a sin/cos costs ~10-20 flops "
                 "in XLA:CPU's polynomial); the memory bound uses the state read and written once"}
  print(f"CPU: {peak['cores']} cores x {peak['fp32_lanes']} fp32 lanes x 2 (FMA) x "
        f"{peak['fma_units_assumed']} FMA units x {peak['clock_ghz']:.2f} GHz "
        f"({peak['clock_source']}) = "
        f"{peak['peak_gflops']:.0f} GFLOP/s peak; memory copy {bandwidth / 1e9:.1f} GB/s")
  print("| envs | flops/env step (XLA) | transcendentals | bytes/env step (XLA) | state bytes | "
        "kernels/step | roofline steps/s (state traffic) | bound at XLA's traffic | measured "
        "steps/s | achieved GFLOP/s | achieved GB/s | of roofline |")
  print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
  for r in rows:
    print(f"| {r['num_envs']} | {r['xla_flops_per_env_step']:.0f} | "
          f"{r['xla_transcendentals_per_env_step']:.0f} | {r['xla_bytes_per_env_step']:.0f} | "
          f"{r['state_bytes_per_env']} | {sum(r['kernels_per_step'].values())} | "
          f"{r['roofline_physics_steps_per_s'] / 1e6:.1f} M | "
          f"{r['xla_traffic_bound_physics_steps_per_s'] / 1e6:.1f} M | "
          f"{r['measured_physics_steps_per_s'] / 1e6:.2f} M | {r['achieved_gflops']:.1f} | "
          f"{r['achieved_bytes_per_s'] / 1e9:.1f} | {100 * r['fraction_of_roofline']:.0f}% |")
  pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(out, f, indent=1)
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
