"""Faults injected into `sea-jax` (issue 16): every one ends in a single line on stderr and exit
code 2 (a second Ctrl-C in 130), and every file that existed before is byte-identical after.

Disk full and permission errors are simulated with patched writers (no tmpfs, no root tricks);
checkpoints are damaged by truncation and byte flips. Commands run in-process through
`cli.main(argv)`, except where the process itself matters (signals, the exit path).
"""

import errno
import hashlib
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest

import workers
from sea_jax.app import cli, runs, session
from sea_jax.sim import render

REPO = pathlib.Path(__file__).resolve().parent.parent

# 20 vectorized steps x 4 envs = 80 env steps per chunk; a checkpoint after every chunk.
DDPG = ["train", "--algo", "ddpg", "--task", "reach", "--env.backend", "fused",
        "--env.episode-length", "20",
        "--ddpg.num-timesteps", "400", "--ddpg.num-envs", "4", "--ddpg.steps-per-chunk", "20",
        "--ddpg.action-repeat", "1",
        "--ddpg.warmup-steps", "40", "--ddpg.replay-size", "1000", "--ddpg.batch-size", "16",
        "--ddpg.actor-hidden-sizes", "16", "--ddpg.critic-hidden-sizes", "16",
        "--ddpg.eval-every", "0", "--eval-episodes", "4", "--checkpoint-every", "1",
        "--keep-checkpoints", "3"]


_run = workers.run_cli  # `cli.main(argv)` in-process: `(exit code, stdout, stderr)`


def _digest(root):
  root = pathlib.Path(root)
  return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
          for p in sorted(root.rglob("*")) if p.is_file()}


def _unchanged(before, after):
  """Every file of `before` is in `after` with the same bytes (new files may exist)."""
  changed = [f for f in before if after.get(f) != before[f]]
  assert not changed, f"changed or removed: {changed[:5]}"


def _one_line(code, err, command, expected_code=2):
  assert code == expected_code, err
  lines = err.strip().splitlines()
  assert len(lines) == 1, err
  assert lines[0].startswith(f"sea-jax {command}: error: "), err
  for noise in ("Traceback", "Event loop is closed", "TensorStore", "<bound method"):
    assert noise not in err
  return lines[0]


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
  """A tiny DDPG run stopped after 3 chunks: checkpoints 1, 2, 3 and 3 metrics rows."""
  runs_dir = tmp_path_factory.mktemp("fault_runs")
  assert cli.main([*DDPG, "--runs-dir", str(runs_dir), "--name", "base", "--max-chunks", "3"]) == 0
  return runs_dir / "base"


@pytest.fixture
def run_dir(base_run, tmp_path):
  dst = tmp_path / "run"
  shutil.copytree(base_run, dst)
  return dst


def _largest_state_file(run_dir, chunk=3):
  """The largest array data file of a checkpoint (OCDBT's `d/` files: damage there is damage
  orbax must meet on restore; its `_sharding` or `_METADATA`, sometimes as large, it may not
  read at all)."""
  files = [p for p in (run_dir / "checkpoints" / str(chunk) / "state").rglob("*")
           if p.is_file() and p.parent.name == "d"]
  return max(files, key=lambda p: p.stat().st_size)


def _damage(run_dir, how):
  path = _largest_state_file(run_dir)
  data = bytearray(path.read_bytes())
  if how == "truncate":
    path.write_bytes(bytes(data[:len(data) // 2]))
  else:  # flip bytes in the middle: same size, other content
    for i in range(len(data) // 2, len(data) // 2 + 8):
      data[i] ^= 0xFF
    path.write_bytes(bytes(data))
  return path


COMMANDS = {"eval": ["eval", "{run}", "--episodes", "4"], "render": ["render", "{run}"],
            "resume": ["train", "--resume", "{run}"]}


# --------------------------------------------------------------------------------------------
# Checkpoint integrity.
# --------------------------------------------------------------------------------------------


def test_checkpoints_carry_checksums_of_every_file(base_run):
  ckpts = runs.Checkpoints(base_run, read_only=True)
  assert ckpts.steps() == [1, 2, 3]
  for chunk in ckpts.steps():
    manifest = json.loads((base_run / "checkpoints" / str(chunk) / runs.CHECKSUM_FILE).read_text())
    files = {str(p.relative_to(base_run / "checkpoints" / str(chunk)))
             for p in (base_run / "checkpoints" / str(chunk)).rglob("*")
             if p.is_file() and p.name != runs.CHECKSUM_FILE}
    assert set(manifest["files"]) == files and any("state/" in f for f in files)
    assert ckpts.verify(chunk) is None
  ckpts.close()


@pytest.mark.parametrize("how", ["truncate", "flip"])
@pytest.mark.parametrize("command", ["eval", "render", "resume"])
def test_a_damaged_latest_checkpoint_is_reported_not_replaced(command, how, run_dir, capsys):
  if command == "render" and render.backend_problem() is not None:
    pytest.skip(f"no OpenGL backend: {render.backend_problem()}")
  damaged = _damage(run_dir, how)
  before = _digest(run_dir)
  argv = [a.format(run=run_dir) for a in COMMANDS[command]]
  code, _, err = _run(argv, capsys)
  line = _one_line(code, err, argv[0])
  rel = str(damaged.relative_to(run_dir))
  assert f"run {run_dir}: checkpoints/3 is damaged ({rel} " in line
  assert ("bytes" if how == "truncate" else "differs from its checksum") in line
  assert "--checkpoint 2, or --fallback" in line
  assert _digest(run_dir) == before


def test_eval_falls_back_only_when_asked(run_dir, capsys):
  _damage(run_dir, "flip")
  code, out, err = _run(["eval", run_dir, "--episodes", 4, "--fallback"], capsys)
  assert code == 0, err
  assert "checkpoints/3 is damaged" in out and "using checkpoints/2" in out and "--fallback" in out
  assert json.loads((run_dir / "eval" / "summary.json").read_text())["checkpoint"] == 2
  code, _, err = _run(["eval", run_dir, "--episodes", 4, "--checkpoint", 2, "--out",
                       run_dir / "eval2"], capsys)
  assert code == 0, err
  # Asking for the damaged one by number is an error too.
  code, _, err = _run(["eval", run_dir, "--checkpoint", 3], capsys)
  assert "checkpoints/3 is damaged" in _one_line(code, err, "eval")


def test_resume_with_fallback_sets_the_damaged_checkpoint_aside(run_dir, capsys):
  damaged = _damage(run_dir, "truncate")
  damaged_bytes = damaged.read_bytes()
  code, out, err = _run(["train", "--resume", run_dir, "--fallback", "--max-chunks", 1], capsys)
  assert code == 0, err
  assert "using checkpoints/2" in out and "moved checkpoints/3 to checkpoints.aside/3" in out
  assert [r["chunk"] for r in runs.read_metrics(run_dir)] == [1, 2, 3]  # chunk 3 again
  ckpts = runs.Checkpoints(run_dir, read_only=True)
  assert ckpts.steps() == [1, 2, 3] and ckpts.verify(3) is None  # a new, intact chunk 3
  ckpts.close()
  kept = run_dir / "checkpoints.aside" / "3" / damaged.relative_to(run_dir / "checkpoints" / "3")
  assert kept.read_bytes() == damaged_bytes  # nothing is deleted


def test_leftovers_of_interrupted_saves_are_removed_with_a_message(run_dir, capsys):
  tmp = run_dir / "checkpoints" / "4.orbax-checkpoint-tmp-1234"
  (tmp / "state").mkdir(parents=True)
  (tmp / "state" / "partial").write_bytes(b"\x00" * 100)
  # Checkpoint 3 as if killed after orbax committed it, before its checksums were written.
  (run_dir / "checkpoints" / "3" / runs.CHECKSUM_FILE).unlink()
  before = _digest(run_dir)
  code, _, err = _run(["eval", run_dir, "--episodes", 4], capsys)  # read-only: changes nothing
  assert "checksums.json is missing (an interrupted write)" in _one_line(code, err, "eval")
  assert _digest(run_dir) == before and tmp.exists()
  code, out, err = _run(["train", "--resume", run_dir, "--max-chunks", 1], capsys)
  assert code == 0, err
  assert "removed checkpoints/4.orbax-checkpoint-tmp-1234, left by an interrupted" in out
  assert "removed checkpoints/3: its write was interrupted" in out
  assert "resuming" in out and "at chunk 2" in out
  assert not tmp.exists()
  assert [r["chunk"] for r in runs.read_metrics(run_dir)] == [1, 2, 3]


# --------------------------------------------------------------------------------------------
# Disk full, permissions, the learner's own errors.
# --------------------------------------------------------------------------------------------


def test_disk_full_during_a_checkpoint(run_dir, capsys, monkeypatch):
  import orbax.checkpoint as ocp

  def full_disk(self, step, *args, **kwargs):  # as TensorStore reports ENOSPC
    tmp = pathlib.Path(self.directory) / f"{step}.orbax-checkpoint-tmp-99" / "state"
    tmp.mkdir(parents=True)
    (tmp / "d").write_bytes(b"\x00" * 1000)
    raise ValueError("RESOURCE_EXHAUSTED: Error writing local file \"/x/d/abc\": "
                     "No space left on device [source locations='tensorstore/...']")

  before = _digest(run_dir)
  monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
  code, _, err = _run(["train", "--resume", run_dir, "--max-chunks", 1], capsys)
  line = _one_line(code, err, "train")
  assert f"run {run_dir}: cannot write checkpoints/4: no space left on device" in line
  assert "checkpoint 3 and metrics.jsonl are intact: free disk space" in line
  assert f"sea-jax train --resume {run_dir}" in line
  assert _digest(run_dir) == before  # the row of chunk 4 is taken back, the partial save removed
  assert not list((run_dir / "checkpoints").glob("*tmp*"))


class _FailingFile:
  """A file whose writes write half and then fail, as on a full disk."""

  def __init__(self, f, error):
    self._f, self._error = f, error

  def write(self, data):
    self._f.write(data[:len(data) // 2])
    self._f.flush()
    raise self._error

  def __getattr__(self, name):
    return getattr(self._f, name)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self._f.close()


def _fail_metrics_appends(monkeypatch, error):
  """Appends to metrics.jsonl write half a line, then raise `error`."""
  real_open = open

  def failing_open(path, mode="r", *args, **kwargs):
    f = real_open(path, mode, *args, **kwargs)
    return _FailingFile(f, error) if str(path).endswith(runs.METRICS_FILE) and "a" in mode else f

  monkeypatch.setattr(runs, "open", failing_open, raising=False)


def test_append_metrics_undoes_a_failed_write(tmp_path, monkeypatch):
  runs.append_metrics(tmp_path, {"chunk": 1, "x": 0.5})
  before = (tmp_path / runs.METRICS_FILE).read_bytes()
  _fail_metrics_appends(monkeypatch, OSError(errno.ENOSPC, "No space left on device"))
  with pytest.raises(runs.WriteError, match="cannot write metrics.jsonl: no space left on device"):
    runs.append_metrics(tmp_path, {"chunk": 2, "x": 1.0})
  assert (tmp_path / runs.METRICS_FILE).read_bytes() == before  # no torn line


@pytest.mark.parametrize("error, expected", [
    (OSError(errno.ENOSPC, "No space left on device"), "no space left on device; checkpoint 3 "
     "and metrics.jsonl are intact: free disk space"),
    (PermissionError(errno.EACCES, "Permission denied"), "permission denied; checkpoint 3 and "
     "metrics.jsonl are intact: make"),
])
def test_a_failed_metrics_write_leaves_the_log_valid(error, expected, run_dir, capsys,
                                                     monkeypatch):
  _fail_metrics_appends(monkeypatch, error)
  before = _digest(run_dir)
  code, _, err = _run(["train", "--resume", run_dir, "--max-chunks", 1], capsys)
  line = _one_line(code, err, "train")
  assert f"run {run_dir}: cannot write metrics.jsonl: {expected}" in line
  assert _digest(run_dir) == before
  assert [r["chunk"] for r in runs.read_metrics(run_dir)] == [1, 2, 3]


def test_resume_into_a_run_that_cannot_be_written(run_dir, capsys, monkeypatch):
  # As `chattr +i` or a read-only mount: the file system refuses writes under the run.
  real_access = os.access
  monkeypatch.setattr(runs.os, "access", lambda p, mode, **kw: False if str(p).startswith(
      str(run_dir)) and mode & os.W_OK else real_access(p, mode, **kw))
  before = _digest(run_dir)
  code, _, err = _run(["train", "--resume", run_dir], capsys)
  line = _one_line(code, err, "train")
  assert f"run {run_dir}: cannot write the run directory: permission denied; make {run_dir} " \
         "writable" in line
  assert _digest(run_dir) == before


def test_a_new_run_that_cannot_start_leaves_nothing(tmp_path, capsys, monkeypatch):
  import orbax.checkpoint as ocp

  def denied(self, step, *args, **kwargs):
    raise PermissionError(errno.EACCES, "Permission denied")

  monkeypatch.setattr(ocp.CheckpointManager, "save", denied)
  code, _, err = _run([*DDPG, "--runs-dir", tmp_path, "--name", "new"], capsys)
  line = _one_line(code, err, "train")
  assert "cannot start the run" in line and "permission denied" in line
  assert not (tmp_path / "new").exists()


def test_a_learner_error_names_the_run_and_keeps_the_checkpoint(run_dir, capsys, monkeypatch):
  from sea_jax.agents import loop

  def boom(*args, **kwargs):
    raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 9 GiB")

  monkeypatch.setattr(loop, "run_chunks", boom)
  before = _digest(run_dir)
  code, _, err = _run(["train", "--resume", run_dir], capsys)
  line = _one_line(code, err, "train")
  assert f"run {run_dir}: training failed: RuntimeError: RESOURCE_EXHAUSTED: Out of memory" in line
  assert "checkpoint 3 and metrics.jsonl are intact" in line and "--debug" in line
  assert _digest(run_dir) == before
  code, _, err = _run(["--debug", "train", "--resume", run_dir], capsys)
  assert code == 2 and "Traceback" in err and "in boom" in err
  assert err.strip().splitlines()[-1].startswith("sea-jax train: error: run ")


def test_an_unexpected_error_is_one_line_and_exit_2(run_dir, capsys, monkeypatch):
  from sea_jax.app import evaluate
  monkeypatch.setattr(evaluate, "evaluate_run", lambda *a, **k: 1 / 0)
  code, _, err = _run(["eval", run_dir], capsys)
  line = _one_line(code, err, "eval")
  assert "internal error: ZeroDivisionError: division by zero (run again with --debug" in line


# --------------------------------------------------------------------------------------------
# Hand-edited configs.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("edit, expected", [
    (lambda c: c.update(algo="td3"), "\"algo\": 'td3' contradicts \"agent\".td3 = false (a ddpg "
     "run)"),
    (lambda c: c.update(task="seed"), "\"task\": 'seed' contradicts \"env\".task = 'reach'"),
    (lambda c: c["run"].update(checkpoints=3), "run: unknown option 'checkpoints'"),
    (lambda c: c["agent"].update(noise_std=-1.0), "agent: noise_std: got -1.0"),
])
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_hand_edited_config(command, edit, expected, run_dir, capsys):
  config = json.loads((run_dir / "config.json").read_text())
  edit(config)
  (run_dir / "config.json").write_text(json.dumps(config))
  before = _digest(run_dir)
  argv = [a.format(run=run_dir) for a in COMMANDS[command]]
  code, _, err = _run(argv, capsys)
  line = _one_line(code, err, argv[0])
  assert expected in line and "config.json" in line and "--td3" not in line
  assert _digest(run_dir) == before


@pytest.mark.parametrize("argv, expected", [
    (["train", "--algo", "ddpg", "--ddpg.noise-std", "-1"], "--ddpg.noise-std: got -1.0"),
    (["train", "--checkpoint", "2"], "--checkpoint chooses the checkpoint of a resumed run"),
    (["eval", "x", "--checkpoint", "-1"], "checkpoint: got -1"),
])
def test_config_value_errors_are_one_line(argv, expected, capsys):
  code, _, err = _run(argv, capsys)
  assert expected in _one_line(code, err, argv[0])


def test_a_config_the_trainer_refuses_is_one_line(run_dir, capsys, monkeypatch):
  from sea_jax.agents import ddpg

  def refuse(config, env, *args):
    raise ValueError("noise_std: got nan, must be finite")

  monkeypatch.setattr(ddpg, "make_trainer", refuse)
  session.forget_setups()  # an earlier command's setup of this run would not ask make_trainer
  before = _digest(run_dir)
  code, _, err = _run(["train", "--resume", run_dir], capsys)
  assert "--ddpg: noise_std: got nan, must be finite" in _one_line(code, err, "train")
  assert _digest(run_dir) == before


# --------------------------------------------------------------------------------------------
# The process: a second Ctrl-C inside a running chunk, and the exit path.
# --------------------------------------------------------------------------------------------


def test_second_ctrl_c_aborts_within_a_second_inside_a_chunk(tmp_path):
  # Chunks of 8000 vectorized steps: seconds each (4.3 s on a 2-core AMD EPYC, against a 0.08 s
  # latency), so both presses land inside one chunk.
  argv = [a for a in DDPG]
  argv[argv.index("--ddpg.steps-per-chunk") + 1] = "8000"  # a chunk of seconds, on any machine
  argv[argv.index("--ddpg.num-timesteps") + 1] = "10000000"
  proc = subprocess.Popen(
      [sys.executable, "-m", "sea_jax.app.cli", *argv, "--runs-dir", str(tmp_path), "--name", "r"],
      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=workers.cli_env(), cwd=REPO)
  metrics = tmp_path / "r" / runs.METRICS_FILE
  saved = tmp_path / "r" / "checkpoints" / "1" / runs.CHECKSUM_FILE  # checkpoint 1 is complete
  try:
    deadline = time.monotonic() + 300
    while not saved.exists():
      assert proc.poll() is None, proc.communicate()
      assert time.monotonic() < deadline, "no metrics line after 300 s"
      time.sleep(0.05)
    chunk_s = json.loads(metrics.read_text().splitlines()[0])["time/chunk_s"]
    time.sleep(min(0.3, chunk_s / 4))  # inside chunk 2
    proc.send_signal(signal.SIGINT)
    time.sleep(0.2)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    latency = time.monotonic() - t0
    print(f"second Ctrl-C to exit: {latency:.3f} s (chunks of {chunk_s:.1f} s)")
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 130, (out, err)
  assert metrics.read_text().count("\n") == 1, "chunk 2 was not given up on"
  assert chunk_s > 2 * latency, (chunk_s, latency)
  assert latency < 1.0, latency
  assert "Traceback" not in err and "WARNING" not in err and "Event loop" not in err
  lines = err.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("sea-jax train: aborted; the last checkpoint is "
                                                 "checkpoints/1"), err
  ckpts = runs.Checkpoints(tmp_path / "r", read_only=True)
  assert ckpts.latest() == 1 and ckpts.verify(1) is None
  ckpts.close()


@pytest.mark.filterwarnings("ignore:coroutine .* was never awaited")
def test_reports_of_reads_orbax_abandoned_are_dropped_and_others_kept(monkeypatch):
  # After a failed restore, orbax's other reads die later, at a moment set by the garbage
  # collector: their reports (orbax coroutines; asyncio's "Event loop is closed") reach
  # sys.unraisablehook. Only those are dropped.
  import threading
  import types

  passed = []
  monkeypatch.setattr(sys, "unraisablehook", lambda u: passed.append(str(u.exc_value)))
  monkeypatch.setattr(threading, "excepthook", lambda a: passed.append(str(a.exc_value)))
  namespace = {}
  exec(compile("async def read():\n  pass\n", "/site-packages/orbax/checkpoint/x.py", "exec"),
       namespace)
  orbax_read, own = namespace["read"](), _own_coroutine()
  report = lambda exc, obj: types.SimpleNamespace(exc_type=type(exc), exc_value=exc,
                                                 exc_traceback=None, err_msg=None, object=obj)
  runs._silence_abandoned_reads()
  runs._silence_abandoned_reads()  # idempotent: one layer
  sys.unraisablehook(report(Exception("Encountered error while reading array index"), orbax_read))
  sys.unraisablehook(report(RuntimeError("Event loop is closed"), None))
  threading.excepthook(types.SimpleNamespace(exc_type=RuntimeError,
                                             exc_value=RuntimeError("Event loop is closed"),
                                             exc_traceback=None, thread=None))
  assert passed == []
  sys.unraisablehook(report(ValueError("a bug of our own"), own))
  threading.excepthook(types.SimpleNamespace(exc_type=ValueError, exc_value=ValueError("thread bug"),
                                             exc_traceback=None, thread=None))
  assert passed == ["a bug of our own", "thread bug"]
  orbax_read.close()
  own.close()


async def _own_coroutine():
  pass


def test_the_abandoned_reads_filter_is_in_place_before_orbax_reads(run_dir, monkeypatch, capsys):
  # A read orbax abandons can be reported from TensorStore's threads before orbax's error
  # reaches `restore` (CI once printed two bare "Event loop is closed" tracebacks there): the
  # filter is installed before orbax starts reading, not when its error arrives.
  import threading
  import orbax.checkpoint as ocp
  monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)
  monkeypatch.setattr(threading, "excepthook", threading.__excepthook__)
  seen, real = [], ocp.CheckpointManager.restore

  def restore(self, *args, **kwargs):
    seen.append(getattr(sys.unraisablehook, "_sea_jax_abandoned_reads", False))
    return real(self, *args, **kwargs)

  monkeypatch.setattr(ocp.CheckpointManager, "restore", restore)
  code, _, err = _run([c.format(run=run_dir) for c in COMMANDS["eval"]], capsys)
  assert code == 0, err
  assert seen == [True]


def test_the_process_prints_one_line_for_a_damaged_checkpoint(run_dir):
  # The whole process, exit path included: no asyncio or absl lines after the error.
  _damage(run_dir, "truncate")
  (run_dir / "checkpoints" / "3" / runs.CHECKSUM_FILE).unlink()  # orbax itself meets the damage
  meta_file = run_dir / "checkpoints" / "3" / "meta" / "metadata"
  meta = json.loads(meta_file.read_text())
  meta.pop("checksums")  # as written by an older version, without checksums
  meta_file.write_text(json.dumps(meta))
  before = _digest(run_dir)
  proc = subprocess.run([sys.executable, "-m", "sea_jax.app.cli", "eval", str(run_dir),
                         "--episodes", "4"], capture_output=True, text=True, env=workers.cli_env(),
                        timeout=300, cwd=REPO)
  line = _one_line(proc.returncode, proc.stderr, "eval")
  assert "checkpoints/3 is damaged" in line and "--fallback" in line
  assert _digest(run_dir) == before
