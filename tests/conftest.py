"""Test-session settings shared by every test file."""

import os
import tempfile

import jax
import pytest

# Many tests build the same env steps and trainers: XLA's persistent compilation cache lets later
# tests, and later runs of the suite, load the compiled executables instead of compiling them
# again (a cache entry is keyed by the program's HLO, the compile options and the jax version, so
# a changed program never hits a stale entry). It lives in ~/.cache/sea_jax/xla-tests (or
# $SEA_JAX_TEST_CACHE); SEA_JAX_TEST_CACHE=fresh uses a new temporary directory, for a cold run,
# and off (or 0, none, false: `sea-jax`'s own values for its caches) none at all.
# Every program is cached, however quick its compile (a read is faster than most compiles here:
# 13% off a warm run of the CLI, fault and env tests). Worker processes of the multi-device tests
# use it too (`workers.worker_env`); pytest-xdist's workers (pyproject's `-n`) share it.
_base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
_CACHE = os.environ.get("SEA_JAX_TEST_CACHE") or os.path.join(_base, "sea_jax", "xla-tests")
if _CACHE == "fresh":
  _CACHE = tempfile.mkdtemp(prefix="sea_jax_xla_cache_")
if _CACHE.strip().lower() in ("0", "off", "none", "false"):  # not a directory named "off"
  jax.config.update("jax_compilation_cache_dir", None)
else:
  os.makedirs(_CACHE, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", _CACHE)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# `sea-jax train` keeps its chunk and evaluation as exported programs between processes
# (`sea_jax.agents.programs`), keyed by a fingerprint of the package's code: on CI every commit
# is new code, so every lookup would miss and pay the export on top of the tracing. The tests
# (and the processes they start, which inherit this) trace as before;
# `tests/test_programs.py` turns it on where it tests it.
os.environ["SEA_JAX_PROGRAM_CACHE"] = "off"

# Python's garbage collector as `sea-jax` sets it (`cli.tune_gc`: a young generation of 10,000
# objects instead of 700): at the default it took 11% of the PPO/SAC and guided-exploration test
# files' time, most of it in full collections over every cached jaxpr; with it, 3%. The worker
# processes of the multi-device tests set it too (`workers.py`). Applied again after collection
# (`pytest_collection_finish`), so the imported test modules are frozen out of the scans too.
from sea_jax.app import cli as _cli  # noqa: E402

_cli.tune_gc()


def pytest_collection_finish(session):
  _cli.tune_gc()


# The longest test files first (longest-processing-time-first scheduling): pytest-xdist hands out
# whole files (`--dist loadfile`) in collection order, so a long file handed out last keeps one
# worker busy while the other waits. The files' test time in session 16, warm: test_cli 61 s,
# test_ppo_sac 53, test_guided 39, test_distributed 39, test_ddpg 37, test_population 29,
# test_faults 27, test_ilqr 25; every other file under 24 s. A stable sort: the other files, and
# the tests within each file, keep their order.
_LONGEST_FIRST = {name: rank for rank, name in enumerate((
    "test_cli.py", "test_ppo_sac.py", "test_guided.py", "test_distributed.py", "test_ddpg.py",
    "test_population.py", "test_faults.py", "test_ilqr.py"))}


def pytest_collection_modifyitems(session, config, items):
  items.sort(key=lambda item: _LONGEST_FIRST.get(item.path.name, len(_LONGEST_FIRST)))


# This machine's speed drifts by up to 1.5x within an hour (session 15: the same commit's warm
# suite took 290 s and, 40 minutes later, 447 s), so a suite time means little on its own. The
# main process times a fixed CPU-bound workload before the workers start and after they finish,
# and prints both with the summary: compare suite times only at similar probes. It is a rough
# guide: five fresh processes in a row timed it at 188-304 ms (this machine is noisy at the
# second's scale too); a slow hour shows as a probe that stays high.
def _speed_probe_ms(repeats: int = 3) -> float:
  """Best of `repeats` timings (ms) of a fixed pure-Python loop and small NumPy ops (tracing and
  lowering, most of a warm run, are Python-bound), after one untimed run (an idle CPU's clock
  first ramps up)."""
  import time

  import numpy as np

  best = float("inf")
  for run in range(repeats + 1):
    a = np.full((64, 64), 0.5, np.float32)
    t0 = time.perf_counter()
    total = 0
    for i in range(2_400_000):
      total += i * i % 7
    for _ in range(2400):
      a = np.tanh(a @ a * 0.01)
    if run:
      best = min(best, time.perf_counter() - t0)
  return 1e3 * best


def _main_process(config) -> bool:
  return not hasattr(config, "workerinput")  # pytest-xdist's workers have it


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist starts its workers
def pytest_sessionstart(session):
  if _main_process(session.config):
    session.config._sea_jax_probe = _speed_probe_ms()


@pytest.hookimpl(trylast=True)  # after the durations: beside the suite's time
def pytest_terminal_summary(terminalreporter, config):
  start = getattr(config, "_sea_jax_probe", None)
  if start is not None and _main_process(config):
    terminalreporter.write_line(
        f"machine speed probe: {start:.0f} ms before the tests, {_speed_probe_ms():.0f} ms after "
        f"(a fixed Python + NumPy workload, best of 3; compare suite times at similar probes)")
