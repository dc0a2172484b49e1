"""Run directories of the `sea-jax` command: resolved config, metrics log, orbax checkpoints.

A run directory (`runs/<time>-<algo>-<task>/`) holds everything needed to inspect a run and to
continue it exactly:

| path                    | contents                                                          |
|-------------------------|-------------------------------------------------------------------|
| `config.json`           | the resolved config (algorithm, task, env, agent and run options) |
| `metrics.jsonl`         | one JSON object per compiled chunk: `train/`, `eval/`, `time/...`  |
| `checkpoints/<chunk>/`  | orbax: the whole `TrainState` pytree (`state`) and a JSON `meta`, |
|                         | and `sea_jax_checksums.json` (size, SHA-256 of each file)         |
| `checkpoints.aside/`    | checkpoints that a resume from an older one moved out of the way  |
| `events.out.tfevents.*` | TensorBoard event files (with `--tensorboard`)                    |
| `eval/`, `videos/`      | written by `sea-jax eval` and `sea-jax render`                    |

A checkpoint's `state` is the trainer's complete `TrainState`: parameters, target parameters,
optimizer states, observation normalizer, replay buffer (DDPG/TD3), env states, rng keys and step
counters; restoring it and running the same compiled chunks reproduces an uninterrupted run
bitwise on CPU. (Brax's checkpoints restore parameters only, google/brax#655.)

Files are written so that a failure never leaves a half-written file in place: JSON through a
temporary file and `os.replace`, a `metrics.jsonl` line that cannot be written is taken back,
checkpoints by orbax plus their checksums (a checkpoint counts once both are written; what a
failed save wrote is removed; the older ones are removed only after the new one is intact).
Restores verify the checksums first (`Checkpoints.restore_verified`): a damaged latest
checkpoint is reported with the newest intact one, which is used only when asked
(`fallback`, or its chunk). Every function here raises `RunError` with a one-line message for a
missing, foreign or corrupt run directory, config or checkpoint, and `WriteError` (naming the
file relative to the run directory, and the reason) for a write that failed.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import os
import pathlib
import re
import shutil
import tempfile
import types
import typing
from typing import Any, Callable, Optional

import numpy as np

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
CHECKSUM_FILE = "sea_jax_checksums.json"
"""In every checkpoint directory: size and SHA-256 of each of its files, written at save time."""
ASIDE_DIR = "checkpoints.aside"
"""Where a resume from an older checkpoint moves the later (e.g. damaged) ones."""
_TMP_SUFFIX = ".orbax-checkpoint-tmp"
FORMAT = "sea_jax.run/1"
"""Version tag of the run-directory layout, stored in `config.json`."""


def _umask() -> int:
  """The process's umask (read at write time: `os.umask` can only be read by setting it)."""
  mask = os.umask(0)
  os.umask(mask)
  return mask


class RunError(Exception):
  """A problem with a run directory, its config or a checkpoint; the message is one line."""


_REASONS = (
    (r"RESOURCE_EXHAUSTED|No space left|ENOSPC|quota exceeded", "no space left on device"),
    (r"PERMISSION_DENIED|Permission denied|EACCES|Operation not permitted|EPERM",
     "permission denied"),
    (r"Read-only file system|EROFS", "read-only file system"),
    (r"DATA_LOSS|corrupt|checksum|Error reading|Unexpected end|truncated|OUT_OF_RANGE",
     "its data is corrupt or truncated"),
)


def os_reason(e: BaseException) -> str:
  """What went wrong in a write or read, in a few lower-case words (no paths, no reprs)."""
  if isinstance(e, WriteError):
    return e.reason
  if isinstance(e, OSError) and e.errno is not None:
    return os.strerror(e.errno).lower()
  return _short_reason(e)


class WriteError(RunError):
  """A file of a run that could not be written (disk full, permissions, ...).

  Attributes:
    file: the file or directory, relative to the run directory (e.g. `checkpoints/5`).
    reason: what went wrong, e.g. "no space left on device".
  """

  def __init__(self, file: str, error: BaseException | str):
    self.file = file
    self.reason = error if isinstance(error, str) else os_reason(error)
    super().__init__(f"cannot write {file}: {self.reason}")


def relative(run_dir: os.PathLike | str, path: Any) -> str:
  """`path` relative to `run_dir` where it lies inside it (else as it is)."""
  if path is None:
    return "the run directory"
  try:
    return str(pathlib.Path(path).absolute().relative_to(pathlib.Path(run_dir).absolute()))
  except ValueError:
    return str(path)


def check_writable(run_dir: os.PathLike | str) -> None:
  """Checks, before a session changes anything, that the run directory, its `checkpoints/`
  and `metrics.jsonl` can be written.

  Raises:
    RunError: naming the run, the file and what to do.
  """
  run_dir = pathlib.Path(run_dir)
  for path in (run_dir, run_dir / CHECKPOINT_DIR, run_dir / METRICS_FILE):
    if path.exists() and not os.access(path, os.W_OK | (os.X_OK if path.is_dir() else 0)):
      what = "the run directory" if path == run_dir else relative(run_dir, path)
      raise RunError(f"run {run_dir}: cannot write {what}: permission denied; make {run_dir} "
                     "writable, then run the command again")


def remove_new_run_dir(run_dir: os.PathLike | str) -> None:
  """Removes a run directory that this process has just created (after its start failed)."""
  shutil.rmtree(run_dir, ignore_errors=True)


def json_text(v: Any) -> str:
  """`v` as it reads in JSON (`false`, `null`, `"x"`)."""
  return json.dumps(to_jsonable(v))


# --------------------------------------------------------------------------------------------
# Files.
# --------------------------------------------------------------------------------------------


def write_atomic(path: os.PathLike | str, data: bytes | str) -> None:
  """Writes `data` to `path` through a temporary file in the same directory and `os.replace`,
  so `path` holds either its old or its new contents, never a part."""
  path = pathlib.Path(path)
  mode = "wb" if isinstance(data, bytes) else "w"
  fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
  try:
    with os.fdopen(fd, mode) as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's files are private (0600); these are results
    os.replace(tmp, path)
  except BaseException:
    pathlib.Path(tmp).unlink(missing_ok=True)
    raise


def write_json(path: os.PathLike | str, obj: Any) -> None:
  """`write_atomic` of `obj` as indented JSON."""
  write_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def read_json(path: os.PathLike | str) -> Any:
  """Reads a JSON file, raising `RunError` naming the file if it is missing or malformed."""
  path = pathlib.Path(path)
  try:
    text = path.read_text()
  except FileNotFoundError:
    raise RunError(f"{path} does not exist") from None
  except OSError as e:
    raise RunError(f"{path} cannot be read: {e.strerror}") from None
  try:
    return json.loads(text)
  except json.JSONDecodeError as e:
    raise RunError(f"{path} is corrupt: not valid JSON ({e.msg} at line {e.lineno} column "
                   f"{e.colno})") from None


# --------------------------------------------------------------------------------------------
# Configs <-> JSON.
# --------------------------------------------------------------------------------------------


def to_jsonable(obj: Any) -> Any:
  """A frozen config dataclass (nested ones included) as plain JSON values; tuples become lists."""
  if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
    return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
  if isinstance(obj, (tuple, list)):
    return [to_jsonable(v) for v in obj]
  if isinstance(obj, dict):
    return {str(k): to_jsonable(v) for k, v in obj.items()}
  if isinstance(obj, (np.generic,)):
    return obj.item()
  if isinstance(obj, float) and not math.isfinite(obj):
    return repr(obj)  # JSON has no inf/nan; float('inf') reads it back
  return obj


def from_jsonable(cls: type, data: Any, where: str = "config") -> Any:
  """Rebuilds a config dataclass `cls` from `to_jsonable`'s output, validating it.

  Lists become tuples (configs hold tuples), nested dataclasses are rebuilt by their field types,
  fields missing from `data` take their defaults.

  Raises:
    RunError: `data` is not an object, has a field `cls` does not have, or a value the config's
      validation refuses; the message names the field (`where.field`).
  """
  if not isinstance(data, dict):
    raise RunError(f"{where}: expected an object, got {type(data).__name__}")
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls) if f.init}
  unknown = sorted(set(data) - names)
  if unknown:
    raise RunError(f"{where}: unknown field {unknown[0]!r} for {cls.__name__}")
  kwargs = {}
  for name, value in data.items():
    kwargs[name] = _from_json_value(hints.get(name), value, f"{where}.{name}")
  try:
    return cls(**kwargs)
  except (TypeError, ValueError) as e:
    raise RunError(f"{where}: {e}") from None


def _from_json_value(hint: Any, value: Any, where: str) -> Any:
  hint = _strip_annotated(hint)
  for option in _union_members(hint):
    if dataclasses.is_dataclass(option) and isinstance(value, dict):
      return from_jsonable(option, value, where)
  if isinstance(value, list):
    return tuple(_from_json_value(_tuple_item(hint, i), v, where) for i, v in enumerate(value))
  if isinstance(value, str) and value in ("inf", "-inf", "nan") and float in _union_members(hint):
    return float(value)
  if isinstance(value, int) and not isinstance(value, bool) and float in _union_members(hint) \
      and int not in _union_members(hint):
    return float(value)
  return value


def _strip_annotated(hint: Any) -> Any:
  while typing.get_origin(hint) is typing.Annotated:
    hint = typing.get_args(hint)[0]
  return hint


def _union_members(hint: Any) -> tuple[Any, ...]:
  if typing.get_origin(hint) in (typing.Union, types.UnionType):
    return tuple(_strip_annotated(h) for h in typing.get_args(hint))
  return (hint,)


def _tuple_item(hint: Any, i: int) -> Any:
  for option in _union_members(hint):
    if typing.get_origin(option) is tuple:
      args = typing.get_args(option)
      if len(args) == 2 and args[1] is Ellipsis:
        return args[0]
      if i < len(args):
        return args[i]
  return None


def diff_configs(a: Any, b: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
  """Fields where two JSON-able configs differ, as `(dotted.name, a_value, b_value)`."""
  if isinstance(a, dict) and isinstance(b, dict):
    out = []
    for k in list(a) + [k for k in b if k not in a]:
      out += diff_configs(a.get(k), b.get(k), f"{prefix}{k}.")
    return out
  return [] if a == b else [(prefix.rstrip("."), a, b)]


# --------------------------------------------------------------------------------------------
# Run directories.
# --------------------------------------------------------------------------------------------


def new_run_dir(runs_dir: os.PathLike | str, algo: str, task: str,
                name: Optional[str] = None) -> pathlib.Path:
  """Creates a fresh run directory `runs_dir/<name>` (default `<YYYYmmdd-HHMMSS>-<algo>-<task>`).

  Never reuses an existing directory: a default name gets a `-2`, `-3`, ... suffix; an explicit
  `name` that exists is an error.

  Raises:
    RunError: the explicit `name` exists already, or the directory cannot be created.
  """
  runs_dir = pathlib.Path(runs_dir)
  try:
    runs_dir.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    raise RunError(f"cannot create the runs directory {runs_dir}: {e.strerror}") from None
  if name is not None:
    if not name or "/" in name or name in (".", ".."):
      raise RunError(f"--name: got {name!r}, must be a plain directory name")
    path = runs_dir / name
    try:
      path.mkdir()
    except FileExistsError:
      raise RunError(f"run directory {path} exists already (continue it with --resume {path}, "
                     "or choose another --name)") from None
    return path
  stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
  base = f"{stamp}-{algo}-{task}"
  for i in range(1, 1000):
    path = runs_dir / (base if i == 1 else f"{base}-{i}")
    try:
      path.mkdir()
      return path
    except FileExistsError:
      continue
  raise RunError(f"cannot find a free run directory name for {runs_dir / base}")


def check_run_dir(path: os.PathLike | str) -> pathlib.Path:
  """Checks that `path` is a run directory (a directory with a `config.json`).

  Raises:
    RunError: it does not exist, is not a directory, or holds no `config.json`.
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise RunError(f"run directory {path} does not exist")
  if not path.is_dir():
    raise RunError(f"{path} is not a directory")
  if not (path / CONFIG_FILE).is_file():
    raise RunError(f"{path} is not a sea-jax run directory (it has no {CONFIG_FILE})")
  return path


def read_config(run_dir: os.PathLike | str) -> dict[str, Any]:
  """The JSON of a run's `config.json`, checked for the keys every run has.

  Raises:
    RunError: the run directory or its config is missing or corrupt.
  """
  run_dir = check_run_dir(run_dir)
  data = read_json(run_dir / CONFIG_FILE)
  if not isinstance(data, dict) or data.get("format") != FORMAT:
    raise RunError(f"{run_dir / CONFIG_FILE} is corrupt or not a sea-jax run config "
                   f"(expected \"format\": \"{FORMAT}\")")
  for key in ("algo", "task", "env", "agent", "run"):
    if key not in data:
      raise RunError(f"{run_dir / CONFIG_FILE} is corrupt: it has no {key!r}")
  return data


# --------------------------------------------------------------------------------------------
# Metrics log.
# --------------------------------------------------------------------------------------------


def append_metrics(run_dir: os.PathLike | str, row: dict[str, Any]) -> None:
  """Appends one JSON line to `metrics.jsonl` (flushed, so a reader sees whole lines). A write
  that fails (e.g. disk full) is undone: the file is cut back to its previous size.

  Raises:
    WriteError: the line could not be written.
  """
  line = (json.dumps({k: _json_number(v) for k, v in row.items()}) + "\n").encode()
  path = pathlib.Path(run_dir) / METRICS_FILE
  try:
    f = open(path, "ab")
  except OSError as e:
    raise WriteError(METRICS_FILE, e) from None
  with f:
    size = f.tell()
    try:
      f.write(line)
      f.flush()
    except OSError as e:
      try:
        f.truncate(size)
      except OSError:
        pass  # a torn last line is ignored by `read_metrics` and dropped by a resume
      raise WriteError(METRICS_FILE, e) from None


def metrics_size(run_dir: os.PathLike | str) -> int:
  """The size of `metrics.jsonl` in bytes (0 where there is none)."""
  try:
    return (pathlib.Path(run_dir) / METRICS_FILE).stat().st_size
  except FileNotFoundError:
    return 0


def truncate_metrics_file(run_dir: os.PathLike | str, size: int) -> None:
  """Cuts `metrics.jsonl` back to `size` bytes (a size it had, at a line end); best effort."""
  path = pathlib.Path(run_dir) / METRICS_FILE
  try:
    if path.stat().st_size > size:
      os.truncate(path, size)
  except OSError:
    pass


def read_metrics(run_dir: os.PathLike | str) -> list[dict[str, Any]]:
  """The rows of `metrics.jsonl` (empty if there is none). A torn last line (the process was
  killed while writing it) is ignored; a malformed line elsewhere is an error.

  Raises:
    RunError: naming the file and line.
  """
  path = pathlib.Path(run_dir) / METRICS_FILE
  if not path.exists():
    return []
  lines = path.read_text().splitlines()
  rows = []
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError:
      if i == len(lines) - 1:
        break
      raise RunError(f"{path} is corrupt: line {i + 1} is not valid JSON") from None
  return rows


def truncate_metrics(run_dir: os.PathLike | str, chunk: int) -> None:
  """Keeps the rows of chunks `<= chunk` (those a restored checkpoint at `chunk` has seen), so a
  resumed run appends its own rows after them. Rewritten atomically, and only if that changes it."""
  path = pathlib.Path(run_dir) / METRICS_FILE
  if not path.exists():
    return
  text = "".join(json.dumps(r) + "\n" for r in read_metrics(run_dir) if r.get("chunk", 0) <= chunk)
  if text == path.read_text():
    return  # unchanged: the file stays as it is
  try:
    write_atomic(path, text)
  except OSError as e:
    raise WriteError(METRICS_FILE, e) from None


def _json_number(v: Any) -> Any:
  if isinstance(v, (np.generic, np.ndarray)):
    v = np.asarray(v).item()
  if isinstance(v, float) and not math.isfinite(v):
    return None
  return v


# --------------------------------------------------------------------------------------------
# Checkpoints.
# --------------------------------------------------------------------------------------------


class Checkpoints:
  """The orbax checkpoints of a run: the whole `TrainState` pytree plus a JSON `meta`, by chunk,
  each verified by checksums.

  The state is stored as a flat mapping from each leaf's path in the pytree (e.g.
  `0003_actor_opt_state_0_mu_params_hidden_0_kernel`) to its array, leaving out arrays of size
  zero (orbax refuses them; MJX's `Data.act` is one for a model without activation states), which
  `restore` takes from its target. Restoring into a state of another structure (another config or
  version) is refused by name.

  Integrity: after orbax has committed a checkpoint, `save` writes `CHECKSUM_FILE` into it (the
  size and SHA-256 of every file), and only then removes the oldest beyond `keep`; a checkpoint
  counts as intact when every file matches (`verify`). One whose meta promises checksums but that
  has none was interrupted between the two steps: `clean_leftovers` removes it, with orbax's
  temporary directories of interrupted saves. Checkpoints of older versions (no checksums, none
  promised) rely on orbax's own checks. Saving is synchronous (the state is on disk when `save`
  returns, so Ctrl-C right after cannot lose it).

  Args:
    run_dir: the run directory.
    keep: checkpoints to keep (the newest); an old one is removed only after a newer is intact.
    create: create `checkpoints/` (a new run).
    read_only: never change anything on disk (`eval`, `render`).

  Raises:
    RunError: `checkpoints/` is missing (and not `create`).
  """

  def __init__(self, run_dir: os.PathLike | str, keep: int = 2, create: bool = False,
               read_only: bool = False):
    import orbax.checkpoint as ocp

    self._ocp = ocp
    self.run_dir = pathlib.Path(run_dir)
    self.keep = keep
    self.read_only = read_only
    self.directory = (self.run_dir / CHECKPOINT_DIR).absolute()
    if not create and not self.directory.is_dir():
      raise RunError(f"{run_dir} has no checkpoint ({CHECKPOINT_DIR}/ is missing)")
    # Old checkpoints are removed here (`_prune`), after the new one's checksums are written.
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None, create=create, enable_async_checkpointing=False, read_only=read_only)
    self._manager = ocp.CheckpointManager(
        self.directory, options=options,
        item_handlers={"state": ocp.StandardCheckpointHandler(),
                       "meta": ocp.JsonCheckpointHandler()})

  def steps(self) -> list[int]:
    """Chunks with a committed checkpoint, ascending."""
    return sorted(self._manager.all_steps())

  def latest(self) -> Optional[int]:
    steps = self.steps()
    return steps[-1] if steps else None

  def _name(self, chunk: int) -> str:
    return f"{CHECKPOINT_DIR}/{chunk}"

  # -- writing ---------------------------------------------------------------------------------

  def save(self, chunk: int, state: Any, meta: dict[str, Any]) -> None:
    """Saves `state` (a pytree of arrays) and `meta` as the checkpoint of `chunk`, with its
    checksums, then removes the oldest beyond `keep`.

    Raises:
      WriteError: it could not be written (disk full, permissions, ...); what it had written is
        removed, the earlier checkpoints are untouched.
    """
    ocp = self._ocp
    if chunk in self._manager.all_steps():
      return  # this chunk is saved already (e.g. Ctrl-C right after a periodic checkpoint)
    items = {name: leaf for name, leaf in zip(_leaf_names(state), _leaves(state))
             if np.size(leaf) > 0}
    meta = {**meta, "checksums": CHECKSUM_FILE}
    try:
      self._manager.save(chunk, args=ocp.args.Composite(
          state=ocp.args.StandardSave(items), meta=ocp.args.JsonSave(meta)), force=True)
      self._manager.wait_until_finished()
      path = self.directory / str(chunk)
      write_json(path / CHECKSUM_FILE, {"algorithm": "sha256", "files": _checksums(path)})
    except Exception as e:  # orbax raises ValueError (TensorStore), OSError, ...
      self._remove_partial(chunk)
      raise WriteError(self._name(chunk), e) from None
    self._prune()

  def _remove_partial(self, chunk: int) -> None:
    for p in self.directory.glob(f"{chunk}{_TMP_SUFFIX}*"):
      shutil.rmtree(p, ignore_errors=True)
    path = self.directory / str(chunk)
    if path.is_dir() and not (path / CHECKSUM_FILE).is_file():
      shutil.rmtree(path, ignore_errors=True)
    try:
      self._manager.reload()
    except Exception:
      pass

  def _prune(self) -> None:
    for chunk in self.steps()[:-self.keep]:
      try:
        self._manager.delete(chunk)
      except Exception:
        pass  # a checkpoint too many is no harm; the next save tries again

  def clean_leftovers(self) -> list[str]:
    """Removes what interrupted saves left: orbax's temporary directories, and checkpoints
    committed by orbax whose checksums were never written. Returns a note for each."""
    notes = []
    for p in sorted(self.directory.glob(f"*{_TMP_SUFFIX}*")):
      shutil.rmtree(p, ignore_errors=True)
      notes.append(f"removed {CHECKPOINT_DIR}/{p.name}, left by an interrupted checkpoint write")
    for chunk in self.steps():
      if self._promised_but_missing(chunk):
        shutil.rmtree(self.directory / str(chunk), ignore_errors=True)
        notes.append(f"removed {self._name(chunk)}: its write was interrupted before its "
                     "checksums were written")
    if notes:
      self._manager.reload()
    return notes

  def set_aside_after(self, chunk: int) -> list[str]:
    """Moves the checkpoints after `chunk` (damaged ones, or newer ones when an older is resumed)
    to `checkpoints.aside/`, so the resumed run writes its own. Returns a note for each."""
    notes = []
    aside = self.run_dir / ASIDE_DIR
    for later in [c for c in self.steps() if c > chunk]:
      aside.mkdir(exist_ok=True)
      dst = aside / str(later)
      i = 1
      while dst.exists():
        i += 1
        dst = aside / f"{later}-{i}"
      os.replace(self.directory / str(later), dst)
      notes.append(f"moved {self._name(later)} to {ASIDE_DIR}/{dst.name}")
    if notes:
      self._manager.reload()
    return notes

  # -- reading ---------------------------------------------------------------------------------

  def _meta_json(self, chunk: int) -> Optional[dict[str, Any]]:
    try:
      meta = json.loads((self.directory / str(chunk) / "meta" / "metadata").read_text())
    except (OSError, ValueError):
      return None
    return meta if isinstance(meta, dict) else None

  def _promised_but_missing(self, chunk: int) -> bool:
    path = self.directory / str(chunk)
    meta = self._meta_json(chunk)
    return (not (path / CHECKSUM_FILE).is_file() and meta is not None
            and meta.get("checksums") == CHECKSUM_FILE)

  def verify(self, chunk: int) -> Optional[str]:
    """None where the checkpoint of `chunk` matches its checksums (or has none and promised
    none: an older version's), else what is wrong, in a few words naming the file."""
    path = self.directory / str(chunk)
    manifest = path / CHECKSUM_FILE
    if not manifest.is_file():
      if self._meta_json(chunk) is None and (path / "meta").exists():
        return "its meta is unreadable"
      if self._promised_but_missing(chunk):
        return f"its {CHECKSUM_FILE} is missing (an interrupted write)"
      return None
    try:
      files = json.loads(manifest.read_text())["files"]
      assert isinstance(files, dict)
    except Exception:
      return f"{self._name(chunk)}/{CHECKSUM_FILE} is unreadable"
    for rel, entry in sorted(files.items()):
      name = f"{self._name(chunk)}/{rel}"
      f = path / rel
      try:
        size, digest = int(entry[0]), str(entry[1])
        actual = f.stat().st_size
      except FileNotFoundError:
        return f"{name} is missing"
      except (OSError, TypeError, ValueError, IndexError):
        return f"{name} cannot be checked"
      if actual != size:
        return f"{name} has {actual:,} bytes, {size:,} when it was written"
      if _sha256(f) != digest:
        return f"{name} differs from its checksum"
    return None

  def restore(self, target: Any, chunk: Optional[int] = None) -> tuple[Any, dict[str, Any]]:
    """Restores a checkpoint into the structure, shapes, dtypes and shardings of `target`
    (without checking its checksums: see `restore_verified`).

    Args:
      target: a pytree like the saved state (e.g. a freshly initialized `TrainState`).
      chunk: which checkpoint; default the latest.

    Returns:
      `(state, meta)`.

    Raises:
      DamagedCheckpoint: orbax cannot read it.
      RunError: there is no such checkpoint, or it was written by a different config or version.
    """
    ocp = self._ocp
    steps = self.steps()
    if not steps:
      raise RunError(f"{self.run_dir} holds no complete checkpoint in {CHECKPOINT_DIR}/")
    if chunk is None:
      chunk = steps[-1]
    elif chunk not in steps:
      raise RunError(f"checkpoint {chunk} does not exist in {self.run_dir / CHECKPOINT_DIR} "
                     f"(available: {', '.join(map(str, steps))})")
    path = self.run_dir / CHECKPOINT_DIR / str(chunk)
    import jax

    leaves, treedef = jax.tree.flatten(target)
    names = _leaf_names(target)
    wanted = {n: leaf for n, leaf in zip(names, leaves) if np.size(leaf) > 0}
    self._check_saved(chunk, wanted, path)
    # Before the restore, not after its failure: an abandoned read can complete (and be
    # reported) between orbax closing its event loop and the exception reaching this frame.
    _silence_abandoned_reads()
    try:
      restored = self._manager.restore(chunk, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(wanted), meta=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many types (ValueError, KeyError, OSError, ...)
      raise DamagedCheckpoint(chunk, f"orbax cannot read it ({_short_reason(e)})") from None
    items, meta = restored["state"], restored["meta"]
    if not isinstance(meta, dict):
      raise DamagedCheckpoint(chunk, "its meta is not a JSON object")
    for key in ("chunk", "env_steps"):
      if not isinstance(meta.get(key), int) or isinstance(meta.get(key), bool):
        raise DamagedCheckpoint(chunk, f"its meta has no integer {key!r}")
    state = treedef.unflatten([items[n] if n in wanted else leaf for n, leaf in zip(names, leaves)])
    _check_like(target, state, path)
    return state, meta

  def restore_verified(self, target: Any, chunk: Optional[int] = None, fallback: bool = False,
                       notify: Callable[[str], None] = print
                       ) -> tuple[Any, dict[str, Any], int]:
    """`restore` of a checkpoint that `verify` finds intact: `chunk`, or the latest; where the
    latest is damaged, the newest intact one only with `fallback` (saying so in `notify`).

    Returns:
      `(state, meta, chunk)`.

    Raises:
      RunError: no checkpoint; `chunk` or (without `fallback`) the latest is damaged, naming the
        damage and the newest intact checkpoint to pass as `--checkpoint N` or with
        `--fallback`; or a checkpoint of another config.
    """
    steps = self.steps()
    if not steps:
      raise RunError(f"{self.run_dir} has no complete checkpoint in {CHECKPOINT_DIR}/")
    if chunk is not None and chunk not in steps:
      raise RunError(f"{self.run_dir}: checkpoint {chunk} does not exist (available: "
                     f"{', '.join(map(str, steps))})")
    candidates = [chunk] if chunk is not None else steps[::-1]
    damaged = []
    for c in candidates:
      problem = self.verify(c)
      if problem is None:
        try:
          state, meta = self.restore(target, c)
        except DamagedCheckpoint as e:
          problem = e.detail
      if problem is None:
        if damaged:
          notify(f"{self._name(damaged[0][0])} is damaged ({damaged[0][1]}); using "
                 f"{self._name(c)}, the newest intact checkpoint (--fallback)")
        return state, meta, c
      damaged.append((c, problem))
      if chunk is not None:
        raise RunError(f"run {self.run_dir}: {self._name(c)} is damaged ({problem}); choose "
                       f"another --checkpoint (available: {', '.join(map(str, steps))})")
      if not fallback:
        intact = next((o for o in candidates[1:] if self.verify(o) is None), None)
        hint = (f"the newest intact checkpoint is {intact}: pass --checkpoint {intact}, or "
                "--fallback to use it" if intact is not None else "no intact checkpoint is left")
        raise RunError(f"run {self.run_dir}: {self._name(c)} is damaged ({problem}); {hint}")
    raise RunError(f"run {self.run_dir}: every checkpoint is damaged ({self._name(damaged[0][0])}"
                   f": {damaged[0][1]})")

  def _check_saved(self, chunk: int, wanted: dict[str, Any], path: pathlib.Path) -> None:
    """Compares the saved arrays' names and shapes with the target's before reading any data."""
    try:
      saved = self._manager.item_metadata(chunk)["state"]
    except Exception:
      return  # no readable metadata: the restore itself reports the problem
    if saved is None or not hasattr(saved, "keys"):
      return
    missing = [n for n in wanted if n not in saved]
    extra = [n for n in saved if n not in wanted]
    if missing or extra:
      what = (f"it lacks {missing[0]}" if missing else f"it has {extra[0]}, unknown here")
      raise RunError(f"checkpoint {path} does not match this run's training state ({what}; "
                     "written by another config or version?)")
    for n, leaf in wanted.items():
      shape = getattr(saved[n], "shape", None)
      if shape is not None and tuple(shape) != tuple(np.shape(leaf)):
        raise RunError(f"checkpoint {path} does not match this run's training state ({n} has "
                       f"shape {tuple(shape)}, expected {tuple(np.shape(leaf))}; written by "
                       "another config?)")

  def close(self) -> None:
    try:
      self._manager.close()
    except Exception:
      pass


class DamagedCheckpoint(RunError):
  """A checkpoint whose files orbax cannot read (`detail` says what, in a few words)."""

  def __init__(self, chunk: int, detail: str):
    self.chunk, self.detail = chunk, detail
    super().__init__(f"{CHECKPOINT_DIR}/{chunk} is damaged ({detail})")


def _sha256(path: pathlib.Path) -> str:
  with open(path, "rb") as f:
    return hashlib.file_digest(f, "sha256").hexdigest()


def _checksums(path: pathlib.Path) -> dict[str, list[Any]]:
  """`{relative path: [size, sha256]}` of every file under `path` but `CHECKSUM_FILE`."""
  return {str(p.relative_to(path)): [p.stat().st_size, _sha256(p)]
          for p in sorted(path.rglob("*")) if p.is_file() and p.name != CHECKSUM_FILE}


def _short_reason(e: BaseException) -> str:
  """A few words on an orbax/TensorStore error: no reprs, no absolute paths."""
  text = " ".join(str(e).split())
  for pattern, words in _REASONS:
    if re.search(pattern, text, re.IGNORECASE):
      return words
  text = re.sub(r"(file://)?/[^\s'\"]+", "<file>", text)
  text = re.sub(r"\{.*\}|\[source locations=.*", "", text).strip()
  first = text.split(". ")[0].split(" [")[0]
  return (first[:120] + "...") if len(first) > 120 else (first or type(e).__name__)


def _silence_abandoned_reads() -> None:
  """Drops, for the rest of the process, the reports of the reads orbax abandons when one array
  of a checkpoint fails to read (and only those); idempotent. Installed before every restore.

  orbax reads a checkpoint's arrays concurrently (`asyncio.gather` of one coroutine per array in
  a fresh event loop that it closes when the gather fails). The other reads stay suspended,
  held by TensorStore's pending futures: when such a future completes, its callback meets the
  closed loop (asyncio's "Event loop is closed"); when the coroutine is finally closed, at a time
  set by the garbage collector and often at the interpreter's exit, orbax's `except
  BaseException` turns the `GeneratorExit` into "Encountered error while reading array index
  ..." (a TensorStore repr with absolute paths). Both arrive at `sys.unraisablehook` (from
  TensorStore's threads with no object, so its default prints a bare traceback) at any moment,
  before or after the command's one line: CI once saw two of them while `restore` was still
  turning orbax's error into `DamagedCheckpoint`, when this hook was installed only there.
  """
  import sys
  import threading

  if getattr(sys.unraisablehook, "_sea_jax_abandoned_reads", False):
    return
  unraisable_hook, thread_hook = sys.unraisablehook, threading.excepthook

  def abandoned(exc: Optional[BaseException], obj: Any = None) -> bool:
    code = getattr(obj, "cr_code", None)
    return ((code is not None and "orbax" in code.co_filename)
            or (isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"))

  def on_unraisable(unraisable) -> None:
    if not abandoned(unraisable.exc_value, unraisable.object):
      unraisable_hook(unraisable)

  def on_thread_exception(args) -> None:
    if not abandoned(args.exc_value):
      thread_hook(args)

  on_unraisable._sea_jax_abandoned_reads = True
  sys.unraisablehook = on_unraisable
  threading.excepthook = on_thread_exception


def _leaves(tree: Any) -> list[Any]:
  import jax
  return jax.tree.leaves(tree)


def _leaf_names(tree: Any) -> list[str]:
  """A unique, file-system-safe name for each leaf of `tree`, from its path in the pytree."""
  import jax
  paths = [p for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]
  return [f"{i:04d}_" + (re.sub(r"[^A-Za-z0-9]+", "_", jax.tree_util.keystr(p)).strip("_")
                         or "leaf") for i, p in enumerate(paths)]


def _check_like(target: Any, state: Any, path: pathlib.Path) -> None:
  import jax

  t_leaves, t_def = jax.tree.flatten(target)
  s_leaves, s_def = jax.tree.flatten(state)
  if t_def != s_def:
    raise RunError(f"checkpoint {path} does not match this run's training state (different "
                   "structure)")
  dtype = lambda x: getattr(x, "dtype", None) or np.asarray(x).dtype
  for t, s in zip(t_leaves, s_leaves):
    if np.shape(t) != np.shape(s) or dtype(t) != dtype(s):
      raise RunError(f"checkpoint {path} does not match this run's training state (an array "
                     f"of shape {np.shape(s)} {dtype(s)} where {np.shape(t)} {dtype(t)} is "
                     "expected)")


def one_line(text: str, limit: int = 300) -> str:
  """`text` on one line, at most `limit` characters."""
  text = " ".join(text.split())
  return text if len(text) <= limit else text[:limit - 3] + "..."
