"""The benchmark scripts themselves, run for real in a subprocess on tiny sizes.

`benchmarks/throughput.py` (also through `sea-jax bench`) and `benchmarks/dmp.py`: their `--help`,
and a smoke run that must print its table, write its JSON where `--out` says (a temporary
directory, never `benchmarks/results/`) and report rates above zero. The subprocesses use the
test session's compilation cache (`workers.cache_env`); `--help` runs each script as `__main__`
in this process (`runpy`), which has imported what the scripts import already.
"""

import ast
import contextlib
import io
import json
import os
import pathlib
import re
import runpy
import subprocess
import sys
from unittest import mock

import pytest

import workers

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


def _run(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
  env = dict(workers.cli_env(), JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **workers.cache_env())
  res = subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=timeout)
  assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
  return res


def _help(script: pathlib.Path) -> str:
  """What `python SCRIPT --help` prints, the script run as `__main__` in this process; fails the
  test unless it exits with 0."""
  out = io.StringIO()
  with (mock.patch.object(sys, "argv", [str(script), "--help"]), contextlib.redirect_stdout(out),
        pytest.raises(SystemExit) as exit_):
    runpy.run_path(str(script), run_name="__main__")
  assert exit_.value.code in (0, None), (script.name, exit_.value.code, out.getvalue()[-2000:])
  return out.getvalue()


@pytest.fixture
def results_untouched():
  """The committed results in `benchmarks/results/` are not rewritten by a test run."""
  before = {p.name: p.stat().st_mtime_ns for p in (BENCH / "results").iterdir()}
  yield
  assert {p.name: p.stat().st_mtime_ns for p in (BENCH / "results").iterdir()} == before


@pytest.mark.parametrize("script, flags", [
    ("throughput.py", ("--quick", "--num-envs", "--backends", "--out")),
    ("dmp.py", ("--quick", "--batches", "--out")),
    ("chunk_ab.py", ("--agent", "--task", "--variant", "--rounds", "--quick", "--out")),
    ("warm_start.py", ("--runs", "--repeats", "--out")),
    ("population.py", ("--agent", "--members", "--cap", "--batching", "--out")),
])
def test_help_lists_the_options(script, flags):
  out = _help(BENCH / script)
  for flag in flags:
    assert flag in out, (flag, out)


def test_throughput_quick_run(tmp_path, results_untouched):
  out = tmp_path / "throughput.json"
  res = _run(str(BENCH / "throughput.py"), "--quick", "--num-envs", "8", "--backends", "native",
             "fused", "fused-plain", "--out", str(out))
  result = json.loads(out.read_text())
  # The explicit size is kept under --quick, one row per backend, each with a real rate.
  assert [(r["backend"], r["num_envs"]) for r in result["rows"]] == [
      ("native", 8), ("fused", 8), ("fused-plain", 8)]
  assert all(r["finite"] for r in result["rows"])
  for row in result["rows"]:
    assert row["physics_steps_per_s"] > 0 and row["env_steps_per_s"] > 0, row
    assert row["env_steps_per_s"] == pytest.approx(row["physics_steps_per_s"] / 10)
  assert result["rows"][0]["ratio_vs_native"] == pytest.approx(1.0)
  assert result["config"]["quick"] and result["config"]["repeats"] == 2
  # The printed table: a row per backend, with the same rates (M physics steps/s, 3 decimals).
  for row in result["rows"]:
    line = next(l for l in res.stdout.splitlines() if f" {row['backend']} " in f" {l} "
                and "│" in l)
    cells = [c.strip() for c in line.split("│") if c.strip()]
    assert cells[:3] == [row["backend"], "8", f"{row['physics_steps_per_s'] / 1e6:.3f}"], line
    assert float(cells[2]) > 0
  assert f"wrote {out}" in res.stdout.replace("\n", "")


def test_dmp_quick_run(tmp_path, results_untouched):
  out = tmp_path / "dmp.json"
  res = _run(str(BENCH / "dmp.py"), "--quick", "--out", str(out))
  result = json.loads(out.read_text())
  assert [r["batch"] for r in result["rows"]] == [1, 16]
  for row in result["rows"]:
    assert row["jax_rollouts_per_s"] > 0 and row["numpy_rollouts_per_s"] > 0, row
    # The JAX rollout (float32) is the NumPy loop of the same equations (float64): 1.4e-5 rad
    # measured.
    assert row["max_abs_diff_q"] < 1e-4, row
  assert result["fit_ms"] > 0 and result["n_steps"] == 1001
  assert f"wrote {out}" in res.stdout


def test_sea_jax_bench_runs_the_real_script(tmp_path, results_untouched):
  from sea_jax.app import cli
  assert cli.BENCHMARK_SCRIPT == BENCH / "throughput.py"
  out = tmp_path / "bench.json"
  res = _run("-m", "sea_jax.app.cli", "bench", "--quick", "--num-envs", "8", "--backends",
             "native", "--out", str(out))
  rows = json.loads(out.read_text())["rows"]
  assert [(r["backend"], r["num_envs"]) for r in rows] == [("native", 8)]
  assert rows[0]["physics_steps_per_s"] > 0 and "SEA arm throughput" in res.stdout


def test_roofline_counts_the_kernels_and_bounds_the_step_by_its_traffic(tmp_path, results_untouched):
  # In-process: the counts and the bounds on a small batch (the timing itself is a short window).
  sys.path.insert(0, str(BENCH))
  import roofline
  text = ("HloModule m\n\nfused { ... }\n\nENTRY %main (p: f32[4]) -> f32[4] {\n"
          "  %p = f32[4]{0} parameter(0)\n  %f = f32[4]{0} fusion(%p), kind=kLoop\n"
          "  %g = f32[4]{0} fusion(%f), kind=kLoop\n  %c = f32[4]{0} copy(%g)\n"
          "  ROOT %t = (f32[4]{0}) tuple(%c)\n}\n")
  assert roofline.entry_kernels(text) == {"fusion": 2, "copy": 1}
  out = tmp_path / "roofline.json"
  assert roofline.main(["--num-envs", "64", "--seconds", "0.05", "--copy-mib", "64",
                        "--out", str(out)]) == 0
  [row] = json.loads(out.read_text())["rows"]
  assert row["kernels_per_step"]["fusion"] > 10  # the step is many loops, not one
  assert row["xla_bytes_per_env_step"] > 10 * row["state_bytes_per_env"]
  assert row["xla_flops_per_env_step"] > 1000 and row["measured_physics_steps_per_s"] > 0
  assert row["xla_traffic_bound_physics_steps_per_s"] < row["roofline_physics_steps_per_s"]
  assert row["achieved_bytes_per_s"] == pytest.approx(
      row["measured_physics_steps_per_s"] * row["xla_bytes_per_env_step"])


def _gpu_steps() -> list[list[str]]:
  """The Python commands of `benchmarks/gpu.sh`'s steps, as argument lists (shell variables as
  they are written)."""
  text = (BENCH / "gpu.sh").read_text().replace("\\\n", " ")
  steps = []
  for line in text.splitlines():
    line = line.strip()
    if line.startswith("step ") and "python3" in line:
      steps.append(line.split("python3", 1)[1].split())
  return steps


def test_the_gpu_script_refuses_a_bad_argument_and_pins_the_project_versions():
  res = subprocess.run(["bash", str(BENCH / "gpu.sh"), "--fast"], capture_output=True, text=True,
                       timeout=60)
  assert res.returncode == 2 and res.stderr.strip().count("\n") == 0, res
  assert "'--fast'" in res.stderr and "--smoke" in res.stderr
  # The wheels it carries to the GPU machine are the versions pyproject.toml pins.
  pyproject = (ROOT / "pyproject.toml").read_text()
  script = (BENCH / "gpu.sh").read_text()
  for name in ("mujoco", "mujoco-mjx", "brax"):
    pin = next(l.strip().strip('",') for l in pyproject.splitlines()
               if l.strip().startswith(f'"{name}=='))
    assert re.search(rf'(^|[\s"]){re.escape(pin)}([\s"]|$)', script), (pin, "not in gpu.sh")


def test_every_gpu_step_names_a_benchmark_and_options_it_has():
  steps = _gpu_steps()
  assert [s[0] for s in steps] == ["benchmarks/throughput.py", "benchmarks/time_to_solve.py",
                                   "benchmarks/population.py"]
  tree = ast.parse((BENCH / "throughput.py").read_text())
  backends = next(ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                  and getattr(n.targets[0], "id", None) == "BACKENDS")
  for argv in steps:
    help_text = _help(ROOT / argv[0])
    for flag in (a for a in argv[1:] if a.startswith("--")):
      assert flag in help_text, (argv[0], flag)
    if argv[0].endswith("throughput.py"):  # the backends it names exist
      names = argv[argv.index("--backends") + 1:]
      names = names[:next((i for i, a in enumerate(names) if a.startswith("--")), len(names))]
      assert names and set(names) <= set(backends), names


def _load_script(name: str):
  import importlib.util
  spec = importlib.util.spec_from_file_location(name.removesuffix(".py"), BENCH / name)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_chunk_ab_alternates_the_variants_programs_in_one_process():
  # `measure` in-process (main would turn the test session's compilation cache off).
  chunk_ab = _load_script("chunk_ab.py")
  variants = [{}, chunk_ab.parse_variant("num_updates_per_batch=2; learning_rate=1e-3")]
  assert variants[1] == {"num_updates_per_batch": 2, "learning_rate": 1e-3}
  rows = chunk_ab.measure("ppo", "seed", variants, rounds=3, quick=True)
  base, variant = rows
  assert base["variant"] == "base" and base["ratio_to_base"] == 1.0
  assert variant["variant"] == "num_updates_per_batch=2; learning_rate=0.001"
  # 8 envs x 4 decisions x 5 control steps x 2 iterations, for both: the same rollouts.
  assert base["env_steps_per_chunk"] == variant["env_steps_per_chunk"] == 320
  for row in rows:
    assert len(row["chunk_s"]) == 3 and min(row["chunk_s"]) == row["chunk_min_s"] > 0
    assert row["env_steps_per_s"] == pytest.approx(320 / row["chunk_median_s"])
    assert row["compile_s"] > 0
  assert variant["ratio_to_base"] == pytest.approx(variant["chunk_median_s"]
                                                   / base["chunk_median_s"])
  table = chunk_ab.format_table(rows).splitlines()
  assert table[0].startswith("variant") and table[2].startswith("base ")
  assert table[3].startswith("num_updates_per_batch=2; learning_rate=0.001")


def test_chunk_ab_measures_populations_beside_one_run():
  chunk_ab = _load_script("chunk_ab.py")
  variants = [{}, chunk_ab.parse_variant("members=2"),
              chunk_ab.parse_variant("members=2; batching=sequential; learning_rate=1e-3")]
  assert variants[2] == {"members": 2, "batching": "sequential", "learning_rate": 1e-3}
  assert chunk_ab.split_population(variants[2]) == (
      {"learning_rate": 1e-3}, {"members": 2, "batching": "sequential"})
  rows = chunk_ab.measure("ppo", "seed", variants, rounds=2, quick=True)
  # Every member's env steps: 2 x 320 a chunk.
  assert [(r["members"], r["env_steps_per_chunk"]) for r in rows] == [(1, 320), (2, 640),
                                                                       (2, 640)]
  for row in rows:
    assert row["env_steps_per_s"] == pytest.approx(row["env_steps_per_chunk"]
                                                   / row["chunk_median_s"])


@pytest.mark.parametrize("argv, expected", [
    (["--variant", "members=0"], "--variant: members: got 0, expected an integer >= 1"),
    (["--variant", "members=2;batching=scan"], "--variant: batching: got 'scan', allowed"),
    (["--variant", "batching=vmap"], "batching is a population's: add members=N"),
    (["--variant", "nonsense=3"], "--variant: PPOConfig has no field 'nonsense'"),
    (["--task", "seed", "--variant", "num_envs=0"], "num_envs: got 0"),
    (["--variant", ";"], "expected FIELD=VALUE"),
    ([], "give at least one"),
    (["--variant", "num_envs=256", "--rounds", "0"], "--rounds: got 0"),
])
def test_chunk_ab_refuses_bad_variants_before_compiling(argv, expected, capsys):
  _assert_refused("chunk_ab.py", argv, expected, capsys)


def _assert_refused(script: str, argv, expected: str, capsys) -> None:
  """`main(argv)` of a benchmark script exits 2 with `expected` in its one line."""
  with pytest.raises(SystemExit) as exit_:
    _load_script(script).main(argv)
  err = capsys.readouterr().err
  assert exit_.value.code == 2 and expected in err, err


def test_warm_start_runs_each_start_with_its_caches_in_order():
  warm_start = _load_script("warm_start.py")
  calls = []

  def run(argv, env, run_dir):
    calls.append((argv, env["SEA_JAX_CACHE_DIR"], env["SEA_JAX_PROGRAM_CACHE"], run_dir))
    n = len(calls)
    return {"chunk_s": float(n), "eval_s": n / 10, "wall_s": 10.0 * n}

  rows = warm_start.measure("ddpg", "seed", "torque", repeats=2, run=run)
  assert [r["phase"] for r in rows] == ["cold", "warm XLA", "programs, 1st", "programs, warm"]
  assert [len(r["runs"]) for r in rows] == [1, 2, 1, 2] and len(calls) == 6
  xla = {c[1] for c in calls}
  assert len(xla) == 1  # one XLA cache, warmed by the first run
  programs = [c[2] for c in calls]
  assert programs[:3] == ["off"] * 3 and programs[3] == programs[4] == programs[5] != "off"
  assert pathlib.Path(programs[3]).parent == pathlib.Path(next(iter(xla))).parent
  argv = calls[0][0]
  assert argv[argv.index("--algo") + 1] == "ddpg" and argv[argv.index("--task") + 1] == "seed"
  assert argv[argv.index("--env.action-mode") + 1] == "torque"
  assert argv[argv.index("--max-chunks") + 1] == "1" and "--ddpg.eval-every" in argv
  assert len({c[3] for c in calls}) == 6  # a run directory each
  assert rows[1]["chunk_s"] == 2.5 and rows[3]["wall_s"] == 55.0  # medians of the repeats
  table = warm_start.format_table(rows).splitlines()
  assert table[0].startswith("run") and "programs, warm" in table[-1]


@pytest.mark.parametrize("argv, expected", [
    (["--runs", "ppo"], "expected ALGO:TASK"),
    (["--runs", "dqn:reach"], "algorithm 'dqn'"),
    (["--runs", "ppo:fly"], "task 'fly'"),
    (["--runs", "ppo:reach:velocity"], "action mode 'velocity'"),
    (["--repeats", "0"], "--repeats: got 0"),
])
def test_warm_start_refuses_bad_runs(argv, expected, capsys):
  _assert_refused("warm_start.py", argv, expected, capsys)
