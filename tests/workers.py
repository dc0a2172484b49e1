"""Running a test's worker script in fresh Python processes (several devices, several processes).

The device count is fixed when JAX starts (`XLA_FLAGS=--xla_force_host_platform_device_count`) and
`jax.distributed.initialize` runs once per process, so multi-device tests run their code as
`python -c WORKER [process_id port]` and read back what it saved to `$OUT`.
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys
import time


def cache_env() -> dict[str, str]:
  """The variables that point a fresh Python process at the test session's persistent
  compilation cache (`conftest.py`), so that its programs compile once across runs of the suite
  like the tests' own; empty when the session has none."""
  import jax

  cache = jax.config.jax_compilation_cache_dir
  if not cache:
    return {}
  return {"JAX_COMPILATION_CACHE_DIR": cache,
          "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(
              jax.config.jax_persistent_cache_min_compile_time_secs),
          "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def worker_env(out: os.PathLike | str, devices: int) -> dict[str, str]:
  """The environment of a worker: CPU only, `devices` local devices, `OUT` the file it writes,
  and the test session's persistent compilation cache (`cache_env`)."""
  env = dict(os.environ, OUT=str(out), JAX_PLATFORMS="cpu", **cache_env())
  env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
  return env


def cli_env() -> dict[str, str]:
  """The environment of a `sea-jax` subprocess in a test: this session's compilation cache
  (`SEA_JAX_CACHE_DIR`), and as in a fresh shell otherwise (no `SEA_JAX_DEBUG`; no
  `TF_CPP_MIN_LOG_LEVEL`, which jax sets in this process)."""
  import jax

  env = dict(os.environ)
  env["SEA_JAX_CACHE_DIR"] = jax.config.jax_compilation_cache_dir or "off"
  for name in ("SEA_JAX_DEBUG", "TF_CPP_MIN_LOG_LEVEL"):
    env.pop(name, None)
  return env


def worker_code(code: str) -> str:
  """`code` after tuning the garbage collector as `sea-jax` and this session's processes do
  (`cli.tune_gc`)."""
  return f"from sea_jax.app import cli as _cli; _cli.tune_gc(); del _cli\n{code}"


def run_local(code: str, out: os.PathLike | str, devices: int, timeout: float) -> None:
  """Runs `code` in one process with `devices` local devices; fails the test if it fails."""
  def run():
    return subprocess.run([sys.executable, "-c", worker_code(code)],
                          env=worker_env(out, devices), capture_output=True, text=True,
                          timeout=timeout)

  res = run()
  if res.returncode != 0 and "Traceback" not in res.stderr:
    # A worker that died without a Python error (seen once in a CI run of the 2-device worker:
    # no traceback, no message) is run once more; a failing check raises a traceback and fails
    # at once, and a second silent death fails with both outputs.
    first = f"exit {res.returncode}: " + res.stdout[-1500:] + res.stderr[-1500:]
    res = run()
    assert res.returncode == 0, first + " / again: " + res.stdout[-1500:] + res.stderr[-1500:]
  assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


# Prefixed to a two-process worker: both processes find the test session's cache entries under the
# same keys. JAX keys an entry by, among others, the serialized topology of the program's devices
# (`jax._src.cache_key._hash_accelerator_config`), which on CPU differs between the processes of
# one job: process 1 never found what process 0 wrote (only process 0 writes) and compiled every
# program on every run. The devices' global ids, processes and kinds, which both processes see
# alike, identify the topology as well; the executable process 1 loads is the one process 0
# compiled for the same program and device assignment (what `jax_share_binary_between_hosts`
# sends between processes).
#
# And a program that runs on this process's devices only (e.g. an evaluation of host parameters
# on process 1's device) is one no other process compiles, but JAX writes cache entries from
# process 0 only, so process 1 compiled its own such programs on every run (PPO's two-process
# test: its evaluation, 3.1 s of compile, and a dozen small ones): a process writes the entries
# of the programs whose devices are all its own, which no other process can write.
SAME_CACHE_KEYS_IN_EVERY_PROCESS = """
from jax._src import cache_key as _cache_key, compiler as _compiler, distributed as _distributed
assert callable(getattr(_cache_key, "_hash_accelerator_config", None)), "jax changed its cache key"
def _hash_devices_alike(hash_obj, devices):
  for d in devices.flat:
    hash_obj.update(f"{d.platform}:{d.device_kind}:{d.id}:{d.process_index};".encode())
_cache_key._hash_accelerator_config = _hash_devices_alike
_compile_and_write = _compiler._compile_and_write_cache
assert _compile_and_write.__code__.co_varnames[:3] == (
    "backend", "computation", "executable_devices"), "jax changed _compile_and_write_cache"
def _write_own_programs_too(backend, computation, executable_devices, *args, **kwargs):
  state = _distributed.global_state
  own = state.process_id != 0 and all(
      d.process_index == state.process_id for d in executable_devices)
  if not own:
    return _compile_and_write(backend, computation, executable_devices, *args, **kwargs)
  process_id, state.process_id = state.process_id, 0  # _cache_write's test of the writer
  try:
    return _compile_and_write(backend, computation, executable_devices, *args, **kwargs)
  finally:
    state.process_id = process_id
_compiler._compile_and_write_cache = _write_own_programs_too
del _cache_key, _hash_devices_alike, _write_own_programs_too
"""


def run_two_processes(code: str, out_dir: pathlib.Path, timeout: float) -> list[pathlib.Path]:
  """Runs `code` as processes 0 and 1 of a `jax.distributed` job on 127.0.0.1 (one device each,
  argv: process id, port; with `SAME_CACHE_KEYS_IN_EVERY_PROCESS` run first); fails the test if
  either fails. Returns their `OUT` files."""
  code = SAME_CACHE_KEYS_IN_EVERY_PROCESS + code
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  outs = [out_dir / f"p{i}.npy" for i in range(2)]
  # Each process writes its output to a file, not a pipe: a pipe that is not read while the
  # other process is waited for fills up (64 KiB of XLA's log lines), and the process blocked
  # writing to it blocks the other one in their next collective.
  logs = [out_dir / f"p{i}.log" for i in range(2)]
  with open(logs[0], "w") as log0, open(logs[1], "w") as log1:
    procs = [subprocess.Popen([sys.executable, "-c", worker_code(code), str(i), str(port)],
                              env=worker_env(outs[i], 1), stdout=f, stderr=subprocess.STDOUT)
             for i, f in enumerate((log0, log1))]
    try:
      deadline = time.monotonic() + timeout
      for p in procs:
        p.wait(timeout=max(deadline - time.monotonic(), 0.1))
    finally:
      for p in procs:
        if p.poll() is None:
          p.kill()
  for p, log in zip(procs, logs):
    assert p.returncode == 0, log.read_text()[-4000:]
  return outs


def run_cli(argv, capsys) -> tuple[int, str, str]:
  """`sea-jax` in-process (`cli.main(argv)`, each argument as a string): `(exit code, stdout,
  stderr)` of this command alone (pytest's `capsys` is read before and after)."""
  from sea_jax.app import cli

  capsys.readouterr()
  code = cli.main([str(a) for a in argv])
  out, err = capsys.readouterr()
  return code, out, err
