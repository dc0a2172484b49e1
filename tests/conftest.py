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
