"""Where a training chunk's time goes: the agents' named scopes, measured with the JAX profiler.

Every agent marks the pieces of its chunk with `jax.named_scope` (`ENV`: stepping the envs, resets
and wrappers included; `POLICY`: the actor's forward pass that chooses the actions; `UPDATE`: the
gradient updates, with their critic and actor forward/backward passes, optimizers and target
networks; `REPLAY`: inserting into and sampling from a replay buffer). A scope changes no
computation: it only names the HLO instructions it lowers to (their `op_name` metadata).

`chunk_breakdown` runs one compiled chunk under `jax.profiler.trace`, reads the trace
(`jax.profiler.ProfileData`: on XLA:CPU one event per executed instruction of the compiled program,
loop bodies once per iteration), gives each event the innermost of these scopes in its
instruction's `op_name` (or `OTHER`: the agents' bookkeeping, metrics, random keys) and sums the
durations. `breakdown` adds what lies outside the chunk: its compilation, the host transfers
between chunks, and the evaluation's compilation and run. `benchmarks/breakdown.py`,
`benchmarks/time_to_solve.py --profile` and `sea-jax train --profile` report it.

Public API:
  `ENV`, `POLICY`, `UPDATE`, `REPLAY`, `OTHER`, `SCOPES`: the scope names.
  `scoped(name, fn)`: `fn` with its body in the scope `name`.
  `op_scopes(hlo_text) -> {instruction: (opcode, scope)}`; `scope_of(op_name) -> scope`;
  `marked_scopes(fn, *args)`: the scopes a function's lowering uses.
  `chunk_breakdown(compiled_chunk, state) -> dict`; `breakdown(trainer, state, evaluate_fn)`;
  `compile_phases(fn, *args)`: a compile timed by phase (trace, lower, XLA);
  `compile_profile(fn, *args)`: the same with the XLA phase split (`xla_compile_profile`:
  HLO passes, thunk emission, the kernels' code generation, CPU time and kernels);
  `format_xla_compile(rows) -> str`: a table of such splits.
  `format_breakdown(rows) -> str`: a table of several breakdowns; `bottleneck(result)`.
"""

from __future__ import annotations

import functools
import glob
import os
import re
import resource
import tempfile
import time
from typing import Any, Callable, Mapping, Optional, Sequence

import jax

from sea_jax.agents import parallel

ENV, POLICY, UPDATE, REPLAY, OTHER = "env", "policy", "update", "replay", "other"
SCOPES = (ENV, POLICY, UPDATE, REPLAY)
"""The named scopes of a chunk's pieces (see the module doc); everything else is `OTHER`."""

# Instructions whose events enclose the events of the computations they run (counted there).
_CONTAINERS = frozenset({"while", "conditional", "call", "async-start", "async-done"})
_INSTRUCTION = re.compile(
    r"^\s*(?:ROOT\s+)?%?(?P<name>[^\s=]+)\s*=\s*.*?\s(?P<op>[a-z][a-z0-9\-]*)\(")
_OP_NAME = re.compile(r'op_name="(?P<op_name>[^"]*)"')
_CALLS = re.compile(r"calls=%?(?P<name>[^\s,{}]+)")
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?(?P<name>[^\s(]+)")


def scoped(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
  """`fn` whose body lowers inside `jax.named_scope(name)` (its computation unchanged)."""
  @functools.wraps(fn)
  def wrapped(*args, **kwargs):
    with jax.named_scope(name):
      return fn(*args, **kwargs)
  return wrapped


def scope_of(op_name: str) -> str:
  """The innermost of `SCOPES` among the components of an instruction's `op_name`
  (`jit(chunk)/while/body/update/...`), else `OTHER`."""
  for part in reversed(op_name.split("/")):
    if part in SCOPES:
      return part
  return OTHER


def marked_scopes(fn: Callable[..., Any], *args: Any) -> set[str]:
  """The `SCOPES` that `jax.jit(fn)` lowers (not compiles) instructions into, for `args`."""
  text = jax.jit(fn).lower(*args).as_text(debug_info=True)
  names = set(re.findall(r'loc\("([^"]*)"', text))
  return {part for name in names for part in name.split("/") if part in SCOPES}


def op_scopes(hlo_text: str) -> dict[str, tuple[str, str]]:
  """`{instruction name: (opcode, scope)}` for every instruction of a compiled program's HLO
  text (`compiled.as_text()`): the scope of its `op_name` metadata (`scope_of`); for a fusion,
  the scope most of its fused instructions have (the fusion's own metadata is its root's)."""
  out, calls, members = {}, {}, {}
  computation = None
  for line in hlo_text.splitlines():
    if line and not line[0].isspace() and line.rstrip().endswith("{"):
      computation = _COMPUTATION.match(line)["name"]
      continue
    m = _INSTRUCTION.match(line)
    if not m:
      continue
    meta, called = _OP_NAME.search(line), _CALLS.search(line)
    scope = scope_of(meta["op_name"] if meta else "")
    out[m["name"]] = (m["op"], scope)
    members.setdefault(computation, []).append(scope)
    if m["op"] == "fusion" and called:
      calls[m["name"]] = called["name"]
  for name, computation in calls.items():
    inner = [s for s in members.get(computation, []) if s != OTHER]
    if inner:
      out[name] = ("fusion", max(SCOPES, key=inner.count))
  return out


def _trace_lines(trace_dir: str):
  """`(thread, name, duration_s)` of the events off the Python thread in the newest trace
  under `trace_dir`."""
  files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True),
                 key=os.path.getmtime)
  if not files:
    raise RuntimeError(f"the JAX profiler wrote no trace under {trace_dir}")
  data = jax.profiler.ProfileData.from_file(files[-1])
  for plane in data.planes:
    if not plane.name.startswith("/host:CPU") and not plane.name.startswith("/device:"):
      continue
    for line in plane.lines:
      if line.name == "python":
        continue
      for event in line.events:
        yield line.name, event.name, event.duration_ns * 1e-9


def _trace_events(trace_dir: str):
  """`(name, duration_s)` of the XLA events in the newest trace under `trace_dir`."""
  for _, name, seconds in _trace_lines(trace_dir):
    yield name, seconds


def chunk_breakdown(compiled: Any, state: Any) -> dict[str, Any]:
  """Runs the compiled `chunk` on `state` three times (a warm-up, a timed run, a run under the
  JAX profiler; their results discarded) and attributes the executed instructions' time to the
  named scopes.

  Args:
    compiled: `jax.jit(trainer.chunk).lower(state).compile()` (not donating `state`).
    state: a `TrainState` of the trainer.

  Returns:
    `chunk_s`: wall time of one chunk (untraced); `ops_s`: the events' summed duration (may
    exceed `chunk_s` where instructions run in parallel); `scopes`: `{scope: fraction of
    ops_s}` over `SCOPES` and `OTHER`; `events`: the number of events counted.
  """
  return _chunk_breakdown(compiled, state)[0]


def _chunk_breakdown(compiled: Any, state: Any) -> tuple[dict[str, Any], Any]:
  """`chunk_breakdown`, and the output `(state, metrics)` of its untraced timed run."""
  jax.block_until_ready(compiled(state))  # first run effects (allocations) outside the timing
  t0 = time.perf_counter()
  output = jax.block_until_ready(compiled(state))
  chunk_s = time.perf_counter() - t0
  instructions = op_scopes(compiled.as_text())
  totals = {s: 0.0 for s in SCOPES + (OTHER,)}
  count = 0
  with tempfile.TemporaryDirectory(prefix="sea_jax_profile_") as trace_dir:
    with jax.profiler.trace(trace_dir):
      jax.block_until_ready(compiled(state))
    for name, seconds in _trace_events(trace_dir):
      op, scope = instructions.get(name, (None, None))
      if op is None or op in _CONTAINERS:
        continue
      totals[scope] += seconds
      count += 1
  ops_s = sum(totals.values())
  if not count or ops_s <= 0:
    raise RuntimeError("the profiler's trace holds no event of the chunk's instructions")
  return {"chunk_s": chunk_s, "ops_s": ops_s, "events": count,
          "scopes": {k: v / ops_s for k, v in totals.items()}}, output


def compile_phases(fn: Callable, *args, donate_argnums: tuple[int, ...] = ()
                   ) -> tuple[Any, dict[str, float]]:
  """`jax.jit(fn, donate_argnums=...)` compiled for `args`, and the seconds of each phase of its
  compilation: `trace` (Python runs `fn` on abstract values into a jaxpr), `lower` (the jaxpr
  to StableHLO) and `xla` (XLA's passes and code generation, LLVM included)."""
  compiled, phases, _ = _compile(fn, args, donate_argnums, profile_xla=False)
  return compiled, phases


def compile_profile(fn: Callable, *args, donate_argnums: tuple[int, ...] = ()
                    ) -> tuple[Any, dict[str, float], dict[str, Any]]:
  """`compile_phases`, with its XLA phase compiled under the JAX profiler and split by
  `xla_compile_profile`: `(compiled, phases, xla)`."""
  return _compile(fn, args, donate_argnums, profile_xla=True)


def _compile(fn, args, donate_argnums, profile_xla):
  t0 = time.perf_counter()
  traced = jax.jit(fn, donate_argnums=donate_argnums).trace(*args)
  t1 = time.perf_counter()
  lowered = traced.lower()
  t2 = time.perf_counter()
  if profile_xla:  # the compile's own wall time, not the profiler's start or the trace's read
    compiled, xla = xla_compile_profile(lowered)
    t3 = t2 + xla["wall_s"]
  else:
    compiled, xla = lowered.compile(), None
    t3 = time.perf_counter()
  return compiled, {"trace": t1 - t0, "lower": t2 - t1, "xla": t3 - t2}, xla


# XLA:CPU's own trace events of a compilation (jaxlib 0.9.2), on the thread that compiles
# (`PjRtCompilerThreadPool`) and on its code generation pool (`xla-cpu-codegen`).
_XLA_SERIAL = {
    "hlo_passes_s": ("HLO passes through layout assignment", "HLO passes after layout assignment"),
    "thunk_emission_s": ("ThunkEmitter::EmitEntryComputation", "ThunkEmitter::ConsumeKernels"),
    "codegen_s": ("JitCompiler::Compile",),
}
_CODEGEN_TASK, _FUSION_EMITTER = "TaskDispatcher::dispatch", "FusionCompiler::Compile"


def _cpu_seconds() -> float:
  """This process's CPU time, all its threads, user and system."""
  usage = resource.getrusage(resource.RUSAGE_SELF)
  return usage.ru_utime + usage.ru_stime


def xla_compile_profile(lowered: Any) -> tuple[Any, dict[str, Any]]:
  """`lowered.compile()` under the JAX profiler, and where XLA:CPU's time went.

  Returns `(compiled, profile)`; `profile`: `wall_s` and `cpu_s` (this process's CPU time over
  the compile, every thread: `cpu_s / wall_s` is the cores XLA kept busy); on the compiling
  thread, one after the other, `hlo_passes_s` (XLA's HLO passes, before and after layout
  assignment), `thunk_emission_s` (the program's thunks and its kernels' IR emitted) and
  `codegen_s` (the wall time of the kernels' compilation to machine code, spread over the code
  generation threads); on those threads `codegen_cpu_s` (their summed time), `codegen_tasks`
  (the compilation tasks: about one per distinct kernel), `fusion_emitter_cpu_s` and
  `fusions` (the fusions lowered through XLA's MLIR emitters, within those tasks). A value
  is None where this XLA names no such event; all are, and `compiled_by_xla` is False, where
  the executable came from JAX's persistent compilation cache (for real compiles, run with the
  cache off: `jax.config.update("jax_compilation_cache_dir", None)` before the first compile).
  """
  phases = {name: 0.0 for name in _XLA_SERIAL}
  found = set()
  codegen = {"codegen_cpu_s": 0.0, "codegen_tasks": 0, "fusion_emitter_cpu_s": 0.0,
             "fusions": 0}
  with tempfile.TemporaryDirectory(prefix="sea_jax_compile_profile_") as trace_dir:
    with jax.profiler.trace(trace_dir):
      t0, c0 = time.perf_counter(), _cpu_seconds()
      compiled = lowered.compile()
      wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    for line, name, seconds in _trace_lines(trace_dir):
      if "codegen" in line:
        if name == _CODEGEN_TASK:
          codegen["codegen_cpu_s"] += seconds
          codegen["codegen_tasks"] += 1
        elif name == _FUSION_EMITTER:
          codegen["fusion_emitter_cpu_s"] += seconds
          codegen["fusions"] += 1
        continue
      for phase, names in _XLA_SERIAL.items():
        if name in names:
          phases[phase] += seconds
          found.add(phase)
  out = {"wall_s": wall, "cpu_s": cpu, "compiled_by_xla": bool(found)}
  out.update({k: (v if k in found else None) for k, v in phases.items()})
  if not codegen["codegen_tasks"]:
    codegen = dict.fromkeys(codegen)
  return compiled, {**out, **codegen}


def breakdown(trainer: Any, state: Any,
              evaluate_fn: Optional[Callable[[Any], Mapping[str, jax.Array]]] = None
              ) -> dict[str, Any]:
  """A trainer's time per chunk, piece by piece, from `state` (left unchanged).

  Args:
    trainer: any agent's `loop.Trainer`.
    state: its `TrainState` (e.g. after a few chunks, so that learning has started).
    evaluate_fn: `evaluate_fn(params) -> metrics` (e.g. `loop.task_spec_evaluation`); default
      `trainer.evaluate_params`.

  Returns:
    `chunk_breakdown`'s figures and `compile_chunk_s` (with `compile_phases_s`, its
    `compile_phases`), `host_s` (the transfers between chunks:
    metrics, env steps and the policy's parameters to the host), `compile_eval_s`, `eval_s`
    (one evaluation), `env_steps_per_chunk`, and `seconds`: `{piece: s}` for one chunk and one
    evaluation: the scopes' fractions of `chunk_s`, `host`, `evaluation`.
  """
  compiled, phases = compile_phases(trainer.chunk, state)
  compile_chunk_s = sum(phases.values())
  out, (new_state, metrics) = _chunk_breakdown(compiled, state)  # the untraced run's output
  t0 = time.perf_counter()
  parallel.to_host(metrics)
  trainer.env_steps(new_state)
  params = trainer.policy_params(new_state)
  host_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  evaluate = jax.jit(evaluate_fn or trainer.evaluate_params).lower(params).compile()
  compile_eval_s = time.perf_counter() - t0
  jax.block_until_ready(evaluate(params))
  t0 = time.perf_counter()
  jax.block_until_ready(evaluate(params))
  eval_s = time.perf_counter() - t0
  seconds = {k: f * out["chunk_s"] for k, f in out["scopes"].items()}
  seconds.update(host=host_s, evaluation=eval_s)
  return {**out, "compile_chunk_s": compile_chunk_s, "compile_phases_s": phases,
          "host_s": host_s,
          "compile_eval_s": compile_eval_s, "eval_s": eval_s,
          "env_steps_per_chunk": int(trainer.config.env_steps_per_chunk), "seconds": seconds}


PIECES = SCOPES + (OTHER, "host")


def bottleneck(result: Mapping[str, Any]) -> str:
  """The piece of a chunk that takes the most time (`breakdown`'s `seconds`, evaluation
  aside)."""
  return max(PIECES, key=lambda k: result["seconds"][k])


def format_breakdown(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
  """A table of `(label, breakdown)` rows: compiles, a chunk's wall time and env steps/s, each
  piece's share of the chunk, one evaluation, and the bottleneck."""
  head = (f"{'run':<24} {'compile s':>9} {'trace/lower/xla s':>17} {'chunk s':>8} {'env st/s':>10} "
          + " ".join(f"{k:>7}" for k in PIECES) + f" {'eval s':>7} {'ev cmp s':>8}  bottleneck")
  lines = [head, "-" * len(head)]
  for label, r in rows:
    total = r["chunk_s"] + r["host_s"]
    shares = " ".join(f"{100 * r['seconds'][k] / total:>6.1f}%" for k in PIECES)
    p = r.get("compile_phases_s")
    phases = f"{p['trace']:.1f}/{p['lower']:.1f}/{p['xla']:.1f}" if p else "-"
    lines.append(f"{label:<24} {r['compile_chunk_s']:>9.1f} {phases:>17} {r['chunk_s']:>8.3f} "
                 f"{r['env_steps_per_chunk'] / r['chunk_s']:>10,.0f} {shares} "
                 f"{r['eval_s']:>7.2f} {r['compile_eval_s']:>8.1f}  {bottleneck(r)}")
  return "\n".join(lines)


def format_xla_compile(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
  """A table of `(label, xla_compile_profile's profile)` rows: the XLA phase's wall and CPU
  seconds, its serial pieces, the parallel code generation and the kernels it compiled."""
  head = (f"{'run':<24} {'xla s':>6} {'cpu s':>6} {'cores':>5} {'hlo s':>6} {'emit s':>6} "
          f"{'codegen s':>9} {'cg cpu s':>8} {'tasks':>6} {'ms/task':>7} {'fusions':>7}")
  lines = [head, "-" * len(head)]

  def cell(value, width, fmt):
    return f"{value:>{width}{fmt}}" if value is not None else f"{'-':>{width}}"

  for label, p in rows:
    per_task = (1e3 * p["codegen_cpu_s"] / p["codegen_tasks"]
                if p.get("codegen_tasks") else None)
    lines.append(
        f"{label:<24} {p['wall_s']:>6.2f} {p['cpu_s']:>6.2f} {p['cpu_s'] / p['wall_s']:>5.2f} "
        f"{cell(p['hlo_passes_s'], 6, '.2f')} {cell(p['thunk_emission_s'], 6, '.2f')} "
        f"{cell(p['codegen_s'], 9, '.2f')} {cell(p['codegen_cpu_s'], 8, '.2f')} "
        f"{cell(p['codegen_tasks'], 6, 'd')} {cell(per_task, 7, '.1f')} "
        f"{cell(p['fusions'], 7, 'd')}")
  return "\n".join(lines)
