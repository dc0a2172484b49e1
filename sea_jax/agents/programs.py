"""Compiled programs kept on disk as exported StableHLO, so a warm start does not trace them.

XLA's persistent compilation cache (`sea-jax train`'s `~/.cache/sea_jax/xla`) skips XLA's own
compile of a program it has seen, but its key is the lowered program: every start still traces
the Python into a jaxpr and lowers it to StableHLO before the cache can answer (a PPO `reach`
chunk: about 4 s of a 5.6 s warm compile in a slow hour, 1.4 s being the cache's read). A
`ProgramCache` keeps each program as `jax.export` serialized it, under a key that is known
without tracing: a fingerprint of everything the program is built from (this package's files,
the versions of the libraries it traces through, JAX's settings that change programs), the
caller's own description of the program (the session's: algorithm, env and agent configs,
population, devices, the content of files the agent reads), the program's name and its inputs'
shapes, dtypes and shardings. A hit deserializes the program and compiles it (XLA's cache
answers that); a miss exports it, writes it and compiles the same exported program, so a run
computes the same with and without the file.

`compile_program(name, fn, args)` without a cache is `jax.jit(fn).lower(*args).compile()`. Any
failure of the cache itself (an unwritable or full directory, a damaged file, a program that
`jax.export` cannot serialize) falls back to that: the cache only ever saves time.

`SEA_JAX_PROGRAM_CACHE=off` (or the XLA cache off) turns it off for `sea-jax`.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import importlib.metadata
import os
import pathlib
import pickle
import sys
import tempfile
import threading
from typing import Any, Callable, Optional, Sequence

import jax

FORMAT = 1
"""Version of the files' layout (a pickled `(FORMAT, key, serialized, out_tree)`)."""

SUFFIX = ".jaxexport"

LIBRARIES = ("jax", "jaxlib", "brax", "flax", "optax", "mujoco", "mujoco-mjx", "numpy",
             "ml_dtypes", "chex")
"""Installed distributions whose code a program is traced through (their versions are part of
every key)."""

JAX_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_default_prng_impl",
                "jax_threefry_partitionable", "jax_numpy_dtype_promotion",
                "jax_numpy_rank_promotion", "jax_enable_checks", "jax_debug_nans",
                "jax_debug_infs", "jax_disable_jit")
"""JAX settings that change what a function traces to."""


@functools.cache
def code_fingerprint() -> str:
  """sha256 of every file of the `sea_jax` package (its Python, models and data), the Python
  version and `LIBRARIES`' versions: any change of the code a program is traced from gives new
  keys."""
  h = hashlib.sha256()
  root = pathlib.Path(__file__).resolve().parents[1]
  for path in sorted(root.rglob("*")):
    if path.is_file() and "__pycache__" not in path.parts:
      h.update(str(path.relative_to(root)).encode())
      h.update(path.read_bytes())
  h.update(sys.version.encode())
  for name in LIBRARIES:
    try:
      h.update(f"{name}={importlib.metadata.version(name)}".encode())
    except importlib.metadata.PackageNotFoundError:
      h.update(f"{name}=-".encode())
  return h.hexdigest()


def _settings() -> str:
  return repr([(name, getattr(jax.config, name, None)) for name in JAX_SETTINGS])


def _devices() -> str:
  return repr([jax.process_count(), jax.process_index(),
               [(d.platform, d.device_kind, d.id) for d in jax.devices()]])


def _inputs(leaves: Sequence[Any], tree: Any) -> str:
  """The inputs' tree, and each leaf's type (shape, dtype, weak type) and sharding."""
  return repr([str(tree), [(str(jax.typeof(x)), repr(getattr(x, "sharding", None)))
                           for x in leaves]])


def _flat(fn: Callable[..., Any], tree: Any, out_trees: list) -> Callable[..., Any]:
  """`fn` on flat leaves (`jax.export` serializes only registered pytree types; the trees stay
  here), recording its output's tree."""
  def flat(*leaves):
    out, out_tree = jax.tree.flatten(fn(*jax.tree.unflatten(tree, leaves)))
    out_trees.append(out_tree)
    return out
  return flat


def _donated(args: Sequence[Any], donate_argnums: Sequence[int]) -> tuple[int, ...]:
  """The flat leaf indices of the arguments in `donate_argnums`."""
  indices, i = [], 0
  for n, arg in enumerate(args):
    count = len(jax.tree.leaves(arg))
    if n in donate_argnums:
      indices.extend(range(i, i + count))
    i += count
  return tuple(indices)


def _on_leaves(compiled: Any, out_tree: Any) -> Callable[..., Any]:
  def call(*args):
    return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(args)))
  return call


class ProgramCache:
  """Exported programs in `directory`, keyed by `code_fingerprint()`, `key` and each program's
  name and inputs (see the module docstring).

  Attributes:
    directory: where the files are (created when the first is written).
    key: the caller's description of what its programs are built from (e.g. a JSON of the
      configs); two callers with the same key must build the same programs.
    hits, misses, failures: counts of this cache's `compile` calls (a failure compiled the
      program without the cache; `last_error` is why).
  """

  def __init__(self, directory: os.PathLike | str, key: str):
    self.directory = pathlib.Path(directory)
    self.key = key
    self.hits = self.misses = self.failures = 0
    self._counting = threading.Lock()  # `finish()`es of one cache may run in several threads
    self.last_error: Optional[BaseException] = None

  def path(self, name: str, args: Sequence[Any]) -> pathlib.Path:
    """The file of program `name` on inputs like `args`."""
    return self._path(name, *jax.tree.flatten(tuple(args)))

  def _path(self, name: str, leaves: Sequence[Any], tree: Any) -> pathlib.Path:
    h = hashlib.sha256()
    for part in (code_fingerprint(), self.key, name, _inputs(leaves, tree), _settings(),
                 _devices()):
      h.update(part.encode())
      h.update(b"\0")
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
    return self.directory / f"{safe}-{h.hexdigest()[:40]}{SUFFIX}"

  def compile(self, name: str, fn: Callable[..., Any], args: Sequence[Any],
              donate_argnums: Sequence[int] = ()) -> Callable[..., Any]:
    """`fn` compiled for `args` (called like `fn`, on arguments like `args`), from this cache's
    file of it where there is one."""
    return self.lower(name, fn, args, donate_argnums)()

  def lower(self, name: str, fn: Callable[..., Any], args: Sequence[Any],
            donate_argnums: Sequence[int] = ()) -> Callable[[], Callable[..., Any]]:
    """`compile`'s Python part (looking up, tracing and exporting, or reading the file, and
    lowering), in the calling thread; returns `finish()`, XLA's compile (see `lower_program`)."""
    args = tuple(args)
    leaves, tree = jax.tree.flatten(args)
    donate = _donated(args, donate_argnums)
    loaded = path = None
    try:
      with _TRACING:
        path = self._path(name, leaves, tree)
        key = (str(path), donate)
        if key in _COMPILED:  # compiled earlier in this process
          _COMPILED.move_to_end(key)
          self._count("hits")
          done = _COMPILED[key]
          return lambda: done
        loaded = _load(path)
        if loaded is not None:
          (exported, out_tree), serialized = loaded, None
        else:
          out_trees: list = []
          exported = jax.export.export(jax.jit(_flat(fn, tree, out_trees),
                                               donate_argnums=donate))(*leaves)
          serialized, out_tree = exported.serialize(), out_trees[-1]
        lowered = jax.jit(exported.call, donate_argnums=donate).lower(*leaves)
    except Exception as e:  # noqa: BLE001 - a program jax.export cannot take, ...
      return self._fallback(e, loaded, path, lambda: lower_program(name, fn, args,
                                                                   donate_argnums))

    def finish() -> Callable[..., Any]:
      try:
        compiled = lowered.compile()
      except Exception as e:  # noqa: BLE001 - a failure compiling the exported form
        return self._fallback(e, loaded, path, lambda: lower_program(name, fn, args,
                                                                     donate_argnums))()
      if serialized is None:
        self._count("hits")
      else:  # written once it has compiled
        _store(path, (FORMAT, path.name, serialized, out_tree))
        self._count("misses")
      return _keep(key, _on_leaves(compiled, out_tree))

    return finish

  def _count(self, counter: str) -> None:
    with self._counting:
      setattr(self, counter, getattr(self, counter) + 1)

  def _fallback(self, error: BaseException, loaded: Any, path: Optional[pathlib.Path],
                lower: Callable[[], Any]) -> Any:
    """Counts the failure and lowers the program without the cache; a file that was read but
    does not compile is removed (not read again)."""
    self._count("failures")
    self.last_error = error
    if loaded is not None and path is not None:
      _remove(path)
    return lower()


KEEP_COMPILED = 16
"""How many compiled programs a process keeps (the most recently used), so that a second run of
the same program in one process (a resume in a notebook or a test) neither reads nor compiles."""
_COMPILED: "collections.OrderedDict[tuple, Callable[..., Any]]" = collections.OrderedDict()


def _keep(key: tuple, fn: Callable[..., Any]) -> Callable[..., Any]:
  _COMPILED[key] = fn
  while len(_COMPILED) > KEEP_COMPILED:
    _COMPILED.popitem(last=False)
  return fn


def _load(path: pathlib.Path) -> Optional[tuple[Any, Any]]:
  """`(exported, out_tree)` from `path`; None where there is no such file or it is damaged (it
  is then removed, to be written again)."""
  try:
    data = path.read_bytes()
  except OSError:
    return None
  try:
    fmt, name, serialized, out_tree = pickle.loads(data)
    if fmt != FORMAT or name != path.name:
      raise ValueError("another format or file")
    exported = jax.export.deserialize(bytearray(serialized))
  except Exception:  # noqa: BLE001 - truncated, corrupt, from another version
    _remove(path)
    return None
  try:
    os.utime(path)  # recently used (`MAX_FILES`)
  except OSError:
    pass
  return exported, out_tree


def _remove(path: pathlib.Path) -> None:
  try:
    path.unlink()
  except OSError:
    pass


MAX_FILES = 200
"""Programs a directory keeps (the most recently used; every code version writes new ones)."""


def _store(path: pathlib.Path, payload: tuple) -> None:
  """Writes `payload` to `path` atomically (a temporary file renamed), then removes the least
  recently used files beyond `MAX_FILES`; a directory that cannot be written (read-only, full)
  is left alone."""
  tmp = None
  try:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
    with os.fdopen(fd, "wb") as f:
      f.write(pickle.dumps(payload))
    os.replace(tmp, path)
    tmp = None
    files = sorted(path.parent.glob("*" + SUFFIX), key=lambda p: p.stat().st_mtime_ns)
    for old in files[:max(0, len(files) - MAX_FILES)]:
      old.unlink()
  except OSError:
    pass
  finally:
    if tmp is not None:
      _remove(pathlib.Path(tmp))


_TRACING = threading.RLock()
"""Held while `lower_program` traces and lowers, so that tracing takes turns: a PPO chunk and its
evaluation traced in two threads at once compiled into a chunk "compiled for 181 inputs but
called with 112" (its state's leaves); which trace-time state the two shared is not known (plain
functions with closed-over constants traced side by side did not fail). XLA's compiles, which
`finish()` runs, are safe side by side."""


def lower_jit(fn: Callable[..., Any], args: Sequence[Any],
              donate_argnums: Sequence[int] = ()) -> Any:
  """`jax.jit(fn, donate_argnums=...).lower(*args)` (a `jax.stages.Lowered`), taking turns with
  the tracing of other threads (`_TRACING`)."""
  with _TRACING:
    return jax.jit(fn, donate_argnums=tuple(donate_argnums)).lower(*args)


def lower_program(name: str, fn: Callable[..., Any], args: Sequence[Any],
                  donate_argnums: Sequence[int] = (),
                  cache: Optional[ProgramCache] = None) -> Callable[[], Callable[..., Any]]:
  """The Python part of `compile_program` (tracing and lowering, through `cache` where given),
  done now in the calling thread; returns `finish()`, which runs XLA's compile and returns the
  compiled program. `finish` may run in another thread (XLA compiles without the GIL) while
  this thread lowers the next program: two programs then compile side by side."""
  if cache is not None:
    return cache.lower(name, fn, args, donate_argnums)
  del name
  return lower_jit(fn, args, donate_argnums).compile


def compile_program(name: str, fn: Callable[..., Any], args: Sequence[Any],
                    donate_argnums: Sequence[int] = (),
                    cache: Optional[ProgramCache] = None) -> Callable[..., Any]:
  """`fn` compiled ahead of time for `args`: through `cache` where given, otherwise
  `jax.jit(fn, donate_argnums=...).lower(*args).compile()`."""
  return lower_program(name, fn, args, donate_argnums, cache)()
