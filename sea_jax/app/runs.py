"""Run directories of the `sea-jax` command: resolved config, metrics log, orbax checkpoints.

A run directory (`runs/<time>-<algo>-<task>/`) holds everything needed to inspect a run and to
continue it exactly:

| path                    | contents                                                          |
|-------------------------|-------------------------------------------------------------------|
| `config.json`           | the resolved config (algorithm, task, env, agent and run options) |
| `metrics.jsonl`         | one JSON object per compiled chunk: `train/`, `eval/`, `time/...`  |
| `checkpoints/<chunk>/`  | orbax: the whole `TrainState` pytree (`state`) and a JSON `meta`  |
| `events.out.tfevents.*` | TensorBoard event files (with `--tensorboard`)                    |
| `eval/`, `videos/`      | written by `sea-jax eval` and `sea-jax render`                    |

A checkpoint's `state` is the trainer's complete `TrainState`: parameters, target parameters,
optimizer states, observation normalizer, replay buffer (DDPG/TD3), env states, rng keys and step
counters; restoring it and running the same compiled chunks reproduces an uninterrupted run
bitwise on CPU. (Brax's checkpoints restore parameters only, google/brax#655.)

Files are written so that a failure never leaves a half-written file in place: JSON through a
temporary file and `os.replace`, checkpoints by orbax (a checkpoint directory only counts once
orbax has committed it, and the older ones are removed only after the new one is complete).
Every function here raises `RunError` with a one-line message for a missing, foreign or
corrupt run directory, config or checkpoint.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import pathlib
import re
import tempfile
import types
import typing
from typing import Any, Optional

import numpy as np

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
FORMAT = "sea_jax.run/1"
"""Version tag of the run-directory layout, stored in `config.json`."""


def _umask() -> int:
  """The process's umask (read at write time: `os.umask` can only be read by setting it)."""
  mask = os.umask(0)
  os.umask(mask)
  return mask


class RunError(Exception):
  """A problem with a run directory, its config or a checkpoint; the message is one line."""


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
  """Appends one JSON line to `metrics.jsonl` (flushed, so a reader sees whole lines)."""
  line = json.dumps({k: _json_number(v) for k, v in row.items()}) + "\n"
  with open(pathlib.Path(run_dir) / METRICS_FILE, "a") as f:
    f.write(line)
    f.flush()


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
  resumed run appends its own rows after them. Rewritten atomically."""
  rows = [r for r in read_metrics(run_dir) if r.get("chunk", 0) <= chunk]
  path = pathlib.Path(run_dir) / METRICS_FILE
  if path.exists():
    write_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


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
  """The orbax checkpoints of a run: the whole `TrainState` pytree plus a JSON `meta`, by chunk.

  The state is stored as a flat mapping from each leaf's path in the pytree (e.g.
  `0003_actor_opt_state_0_mu_params_hidden_0_kernel`) to its array, leaving out arrays of size
  zero (orbax refuses them; MJX's `Data.act` is one for a model without activation states), which
  `restore` takes from its target. Restoring into a state of another structure (another config or
  version) is refused by name. Saving is synchronous (the state is on disk when `save` returns,
  so Ctrl-C right after cannot lose it) and keeps the newest `keep` checkpoints; orbax removes an
  old one only after the new one is committed.
  """

  def __init__(self, run_dir: os.PathLike | str, keep: int = 2, create: bool = False):
    import orbax.checkpoint as ocp

    self._ocp = ocp
    self.directory = (pathlib.Path(run_dir) / CHECKPOINT_DIR).absolute()
    if not create and not self.directory.is_dir():
      raise RunError(f"{run_dir} has no checkpoint ({CHECKPOINT_DIR}/ is missing)")
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=create, enable_async_checkpointing=False)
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

  def save(self, chunk: int, state: Any, meta: dict[str, Any]) -> None:
    """Saves `state` (a pytree of arrays) and `meta` as the checkpoint of `chunk`."""
    ocp = self._ocp
    if chunk in self._manager.all_steps():
      return  # this chunk is saved already (e.g. Ctrl-C right after a periodic checkpoint)
    items = {name: leaf for name, leaf in zip(_leaf_names(state), _leaves(state))
             if np.size(leaf) > 0}
    self._manager.save(chunk, args=ocp.args.Composite(
        state=ocp.args.StandardSave(items), meta=ocp.args.JsonSave(meta)), force=True)
    self._manager.wait_until_finished()

  def restore(self, target: Any, chunk: Optional[int] = None) -> tuple[Any, dict[str, Any]]:
    """Restores a checkpoint into the structure, shapes, dtypes and shardings of `target`.

    Args:
      target: a pytree like the saved state (e.g. a freshly initialized `TrainState`).
      chunk: which checkpoint; default the latest.

    Returns:
      `(state, meta)`.

    Raises:
      RunError: there is no such checkpoint, or it cannot be read into `target` (corrupt, or
        written by a different config or version).
    """
    ocp = self._ocp
    steps = self.steps()
    if not steps:
      raise RunError(f"{self.directory} holds no complete checkpoint")
    if chunk is None:
      chunk = steps[-1]
    elif chunk not in steps:
      raise RunError(f"checkpoint {chunk} does not exist in {self.directory} "
                     f"(available: {', '.join(map(str, steps))})")
    path = self.directory / str(chunk)
    import jax

    leaves, treedef = jax.tree.flatten(target)
    names = _leaf_names(target)
    wanted = {n: leaf for n, leaf in zip(names, leaves) if np.size(leaf) > 0}
    self._check_saved(chunk, wanted, path)
    try:
      restored = self._manager.restore(chunk, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(wanted), meta=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many types (ValueError, KeyError, OSError, ...)
      raise RunError(f"checkpoint {path} cannot be restored: {_one_line(e)}") from None
    items, meta = restored["state"], restored["meta"]
    if not isinstance(meta, dict):
      raise RunError(f"checkpoint {path} is corrupt: its meta is not a JSON object")
    state = treedef.unflatten([items[n] if n in wanted else leaf for n, leaf in zip(names, leaves)])
    _check_like(target, state, path)
    return state, meta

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
    self._manager.close()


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


def _one_line(e: BaseException, limit: int = 300) -> str:
  text = " ".join(str(e).split()) or type(e).__name__
  return text if len(text) <= limit else text[:limit - 3] + "..."
