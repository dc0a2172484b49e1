"""Test-session settings shared by every test file."""

import os
import tempfile

import jax

# Many tests build the same env steps and trainers: XLA's persistent compilation cache lets later
# tests, and later runs of the suite, load the compiled executables instead of compiling them
# again (a cache entry is keyed by the program's HLO, the compile options and the jax version, so
# a changed program never hits a stale entry). It lives in ~/.cache/sea_jax/xla-tests (or
# $SEA_JAX_TEST_CACHE); SEA_JAX_TEST_CACHE=fresh uses a new temporary directory, for a cold run.
# Every program is cached, however quick its compile (a read is faster than most compiles here:
# 13% off a warm run of the CLI, fault and env tests). Worker processes of the multi-device tests
# use it too (`workers.worker_env`); pytest-xdist's workers (pyproject's `-n`) share it.
_base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
_CACHE = os.environ.get("SEA_JAX_TEST_CACHE") or os.path.join(_base, "sea_jax", "xla-tests")
if _CACHE == "fresh":
  _CACHE = tempfile.mkdtemp(prefix="sea_jax_xla_cache_")
os.makedirs(_CACHE, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# pytest-xdist (`--dist loadfile`) hands each worker a whole file at a time, in collection order
# (`--no-loadscope-reorder` in pyproject: its default orders files by their number of tests,
# which sent the few long multi-process files last and left a worker idle at the end). The
# files go longest first (longest-processing-time scheduling), by their seconds in a warm run of
# the suite on the project's 2-core machine (`--durations=0`, summed per file, session 7);
# a file not listed counts as 10 s. The order of the tests inside a file is kept.
FILE_SECONDS = {
    "test_cli.py": 249, "test_faults.py": 164, "test_ppo_sac.py": 140, "test_ddpg.py": 138,
    "test_distributed.py": 132, "test_env.py": 98, "test_ilqr.py": 84, "test_guided.py": 80,
    "test_ppo_kl.py": 56, "test_demo_dpg.py": 56, "test_fused.py": 53, "test_readme.py": 51,
    "test_insert.py": 41, "test_benchmark_scripts.py": 41, "test_loop.py": 30,
    "test_profiling.py": 23, "test_reach_payload.py": 23, "test_host_policy.py": 16,
    "test_architecture.py": 16, "test_dmp.py": 12, "test_control.py": 11,
}


def pytest_collection_modifyitems(session, config, items):
  del session, config
  weight = lambda item: -FILE_SECONDS.get(os.path.basename(str(item.path)), 10)
  items.sort(key=weight)  # stable: each file's own order is kept
