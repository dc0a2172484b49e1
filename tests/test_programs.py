"""Exported programs kept between processes (`sea_jax.agents.programs`): a hit does not trace,
computes bitwise what the traced program computes, and every failure of the cache falls back to
tracing; `sea-jax train` uses it for its chunk, evaluation and initial state, `sea-jax eval`
for its controllers' evaluations and recorded episodes."""

import json
import os
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.agents import programs
from sea_jax.app import cli, evaluate, session


class State(NamedTuple):  # a pytree node type that jax.export cannot serialize by itself
  w: jax.Array
  steps: jax.Array


def _step(traced):
  def step(state, scale):
    traced.append(1)  # runs only while JAX traces the function
    w = jnp.tanh(state.w @ state.w * scale) + 0.01
    return State(w, state.steps + 1), {"loss": jnp.sum(w), "steps": state.steps}
  return step


def _state():
  return State(jnp.linspace(-1, 1, 64, dtype=jnp.float32).reshape(8, 8), jnp.zeros((), jnp.int32))


@pytest.fixture(autouse=True)
def _fresh_process_memory():
  programs._COMPILED.clear()  # as in a new process
  yield
  programs._COMPILED.clear()


def _assert_same(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_hit_does_not_trace_and_computes_what_the_traced_program_does(tmp_path):
  expected = jax.jit(_step([]))(_state(), 0.5)
  traced = []
  cache = programs.ProgramCache(tmp_path, "toy")
  fn = cache.compile("step", _step(traced), (_state(), 0.5))
  assert (cache.hits, cache.misses, cache.failures) == (0, 1, 0) and traced
  files = list(tmp_path.glob(f"step-*{programs.SUFFIX}"))
  assert len(files) == 1 and files[0] == cache.path("step", (_state(), 0.5))
  _assert_same(fn(_state(), 0.5), expected)

  programs._COMPILED.clear()  # a new process: the file, not the memory
  traced.clear()
  again = programs.ProgramCache(tmp_path, "toy")
  fn = again.compile("step", _step(traced), (_state(), 0.5))
  assert (again.hits, again.misses) == (1, 0) and not traced
  out = fn(_state(), 0.5)
  assert isinstance(out[0], State) and set(out[1]) == {"loss", "steps"}  # the output's tree
  _assert_same(out, expected)
  # In the same process the compiled program is kept: no read, no compile.
  assert again.compile("step", _step(traced), (_state(), 0.5)) is fn and not traced


def test_the_key_covers_the_callers_key_the_inputs_and_the_code(tmp_path, monkeypatch):
  cache = programs.ProgramCache(tmp_path, "toy")
  base = cache.path("step", (_state(), 0.5))
  wider = State(jnp.zeros((16, 16)), jnp.zeros((), jnp.int32))
  others = {
      "name": cache.path("other", (_state(), 0.5)),
      "key": programs.ProgramCache(tmp_path, "toy2").path("step", (_state(), 0.5)),
      "shape": cache.path("step", (wider, 0.5)),
      "dtype": cache.path("step", (_state()._replace(steps=jnp.zeros((), jnp.int16)), 0.5)),
      "tree": cache.path("step", ((_state().w, _state().steps), 0.5)),
  }
  with jax.enable_x64(True):
    others["x64"] = cache.path("step", (_state(), 0.5))
  monkeypatch.setattr(programs, "code_fingerprint", lambda: "edited")
  others["code"] = cache.path("step", (_state(), 0.5))
  assert all(p != base for p in others.values()), others
  assert len(set(others.values())) == len(others)
  # Only the values of the inputs are not part of it.
  monkeypatch.undo()
  assert cache.path("step", (State(_state().w + 1, _state().steps + 3), 0.25)) == base


def test_the_fingerprint_follows_the_package_files(tmp_path, monkeypatch):
  fp = programs.code_fingerprint()
  assert fp == programs.code_fingerprint() and len(fp) == 64
  package = tmp_path / "sea_jax"
  (package / "agents").mkdir(parents=True)
  (package / "agents" / "programs.py").write_text("x = 1\n")
  monkeypatch.setattr(programs, "__file__", str(package / "agents" / "programs.py"))
  programs.code_fingerprint.cache_clear()
  try:
    first = programs.code_fingerprint()
    programs.code_fingerprint.cache_clear()
    (package / "agents" / "programs.py").write_text("x = 2\n")
    assert programs.code_fingerprint() != first
  finally:
    programs.code_fingerprint.cache_clear()


def test_donated_inputs_are_donated(tmp_path):
  cache = programs.ProgramCache(tmp_path, "toy")
  state = _state()
  fn = cache.compile("step", _step([]), (state, 0.5), donate_argnums=(0,))
  new, _ = fn(state, 0.5)
  assert state.w.is_deleted() and not new.w.is_deleted()


@pytest.mark.parametrize("damage", ["garbage", "truncated", "renamed"])
def test_a_damaged_file_is_written_again(tmp_path, damage):
  traced = []
  cache = programs.ProgramCache(tmp_path, "toy")
  cache.compile("step", _step(traced), (_state(), 0.5))
  path = cache.path("step", (_state(), 0.5))
  if damage == "garbage":
    path.write_bytes(b"not a program")
  elif damage == "truncated":
    path.write_bytes(path.read_bytes()[:1000])
  else:  # another program's file under this name
    other = cache.path("step", (State(jnp.zeros((4, 4)), jnp.zeros((), jnp.int32)), 0.5))
    cache.compile("step", _step([]), (State(jnp.zeros((4, 4)), jnp.zeros((), jnp.int32)), 0.5))
    path.write_bytes(other.read_bytes())
  programs._COMPILED.clear()
  traced.clear()
  again = programs.ProgramCache(tmp_path, "toy")
  fn = again.compile("step", _step(traced), (_state(), 0.5))
  assert (again.hits, again.misses, again.failures) == (0, 1, 0) and traced
  _assert_same(fn(_state(), 0.5), jax.jit(_step([]))(_state(), 0.5))
  programs._COMPILED.clear()
  assert programs._load(path) is not None  # written again, readable


def test_an_unwritable_directory_or_an_unexportable_program_only_costs_the_cache(tmp_path):
  blocked = tmp_path / "a-file"
  blocked.write_text("")
  cache = programs.ProgramCache(blocked / "programs", "toy")  # cannot be created
  fn = cache.compile("step", _step([]), (_state(), 0.5))
  assert cache.misses == 1
  _assert_same(fn(_state(), 0.5), jax.jit(_step([]))(_state(), 0.5))

  def with_callback(x):  # a host callback: jax.export refuses it
    jax.debug.callback(lambda v: None, x)
    return x * 2

  cache = programs.ProgramCache(tmp_path / "ok", "toy")
  fn = cache.compile("cb", with_callback, (jnp.ones(3),))
  assert cache.failures == 1 and not list((tmp_path / "ok").glob("*" + programs.SUFFIX))
  np.testing.assert_array_equal(np.asarray(fn(jnp.ones(3))), [2.0, 2.0, 2.0])


def test_programs_lowered_one_after_the_other_compile_side_by_side(tmp_path):
  """`lower_program` traces now and leaves XLA's compile to `finish()`, which another thread may
  run while this one lowers the next program; with or without a cache, the programs compute what
  `jax.jit` does, and the cache counts (and writes) a program once it has compiled."""
  import threading

  expected = jax.jit(_step([]))(_state(), 0.5)
  for cache in (None, programs.ProgramCache(tmp_path, "toy")):
    programs._COMPILED.clear()
    traced = []
    finish_a = programs.lower_program("a", _step(traced), (_state(), 0.5), cache=cache)
    assert traced  # traced in this thread, before finish()
    if cache is not None:  # not counted, not written before its compile
      assert cache.misses == 0 and not list(tmp_path.glob("*" + programs.SUFFIX))
    finish_b = programs.lower_program("b", _step(traced), (_state(), 0.25), cache=cache)
    out = {}
    threads = [threading.Thread(target=lambda k=k, f=f: out.__setitem__(k, f()))
               for k, f in (("a", finish_a), ("b", finish_b))]
    for t in threads:
      t.start()
    for t in threads:
      t.join()
    _assert_same(out["a"](_state(), 0.5), expected)
    _assert_same(out["b"](_state(), 0.25), jax.jit(_step([]))(_state(), 0.25))
    if cache is not None:
      assert (cache.hits, cache.misses, cache.failures) == (0, 2, 0)
      assert len(list(tmp_path.glob("*" + programs.SUFFIX))) == 2


def test_lowering_takes_turns_across_threads(monkeypatch):
  """Two threads lowering at once trace one after the other (`programs._TRACING`): tracing two
  of this package's programs side by side gave one the other's inputs."""
  import threading
  import time

  inside, overlaps = [0], []

  def slow(x):  # a new function each time: JAX traces each (its trace cache is per function)
    inside[0] += 1
    overlaps.append(inside[0])
    time.sleep(0.05)  # a long trace: the other threads would enter here without the lock
    inside[0] -= 1
    return x + 1

  finished = []
  threads = [threading.Thread(target=lambda: finished.append(programs.lower_program(
      "slow", lambda x: slow(x), (jnp.ones(3),))())) for _ in range(3)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert overlaps == [1, 1, 1] and len(finished) == 3
  np.testing.assert_array_equal(np.asarray(finished[0](jnp.ones(3))), [2.0, 2.0, 2.0])


def test_an_eval_controller_compiles_what_it_prepared_once(monkeypatch):
  """`sea-jax eval` lowers every controller's programs first (`_Controller.prepare`), their XLA
  compiles then run side by side in threads; running a program waits for the compile that was
  started, and a second run neither lowers nor compiles."""
  lower = programs.lower_program
  lowered = []
  monkeypatch.setattr(programs, "lower_program",
                      lambda name, *a, **k: lowered.append(name) or lower(name, *a, **k))
  controller = evaluate._Controller("toy", env=None, policy=None, params=jnp.ones(3), key="toy")
  controller._start("double", 1, lambda p: p * 2)
  assert lowered == ["toy-double-1"] and ("toy", "double", 1) in controller.compiling
  # The started program runs (a function given now is not lowered again).
  run = lambda: np.asarray(controller._run("double", 1, lambda p: p * 3))
  np.testing.assert_array_equal(run(), [2.0] * 3)
  assert lowered == ["toy-double-1"] and not controller.compiling
  np.testing.assert_array_equal(run(), [2.0] * 3)
  controller._start("double", 1, lambda p: p * 3)  # compiled already: nothing to start
  assert lowered == ["toy-double-1"] and not controller.compiling


# ------------------------------------------------------------------------------- the session

TINY = ["train", "--algo", "ddpg", "--task", "reach", "--env.backend", "fused",
        "--env.episode-length", "20", "--ddpg.num-timesteps", "160", "--ddpg.num-envs", "4",
        "--ddpg.steps-per-chunk", "20", "--ddpg.action-repeat", "1", "--ddpg.warmup-steps", "40",
        "--ddpg.replay-size", "1000", "--ddpg.batch-size", "16",
        "--ddpg.actor-hidden-sizes", "16", "--ddpg.critic-hidden-sizes", "16",
        "--ddpg.eval-every", "2", "--eval-episodes", "4"]


def _rows(run_dir: pathlib.Path):
  rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
  return [{k: v for k, v in r.items() if k.startswith(("train/", "eval/episode"))
           and not k.endswith(("_s", "sps"))} for r in rows]


def test_a_training_run_started_again_traces_neither_its_chunk_nor_its_evaluation(
    tmp_path, monkeypatch, capsys):
  store = tmp_path / "programs"
  monkeypatch.setenv("SEA_JAX_PROGRAM_CACHE", str(store))
  exported = []
  real_export = jax.export.export
  monkeypatch.setattr(jax.export, "export",
                      lambda *a, **k: exported.append(1) or real_export(*a, **k))
  session.forget_setups()
  assert cli.main([*TINY, "--runs-dir", str(tmp_path), "--name", "first"]) == 0
  names = sorted(p.name.split("-")[0] for p in store.glob("*" + programs.SUFFIX))
  assert names == ["chunk", "evaluate", "init"] and len(exported) == 3

  programs._COMPILED.clear()  # as a new process would: the files only
  session.forget_setups()
  exported.clear()
  assert cli.main([*TINY, "--runs-dir", str(tmp_path), "--name", "again"]) == 0
  assert not exported  # every program came from the files
  assert _rows(tmp_path / "again") == _rows(tmp_path / "first")  # bitwise the same run

  # eval: the learned and the classical controller's evaluation and recorded episode, and the
  # restore target (init), kept too; the second eval (as a new process) exports nothing and
  # reports the same.
  summaries = []
  for _ in range(2):
    programs._COMPILED.clear()
    session.forget_setups()
    evaluate._classical_controller.cache_clear()
    exported.clear()
    # `eval`'s computation without its plots (tests/test_cli.py runs the command itself).
    summaries.append(evaluate.evaluate_run(tmp_path / "first", episodes=8).summary)
  assert exported == [] and summaries[0] == summaries[1]
  assert {"learned-evaluate-8", "learned-record-0", "classical-evaluate-8",
          "classical-record-0"} <= {p.name.rsplit("-", 1)[0] for p in store.iterdir()}
  capsys.readouterr()
  # (Off, the session traces as before: the rest of the suite runs so; that an exported program
  # computes bitwise what the traced one does is the first test's.)


def test_the_program_cache_is_off_without_the_xla_cache_and_over_several_processes(monkeypatch):
  from sea_jax.agents import ddpg
  from sea_jax.envs import env as env_lib
  spec = session.RunSpec(algo="ddpg", env=env_lib.EnvConfig(task="reach"),
                         agent=ddpg.DDPGConfig(), options=dict(session.RUN_OPTIONS))
  monkeypatch.delenv("SEA_JAX_PROGRAM_CACHE")
  on = session.program_cache(spec, eval_episodes=256, eval_seed=0)
  assert on is not None
  assert str(on.directory) == str(jax.config.jax_compilation_cache_dir).rstrip("/") + "-programs"
  assert session.program_cache(spec, eval_episodes=256, eval_seed=0).key == on.key
  assert session.program_cache(spec, eval_episodes=64, eval_seed=0).key != on.key  # the evaluation is part of it
  monkeypatch.setenv("SEA_JAX_PROGRAM_CACHE", "off")
  assert session.program_cache(spec, eval_episodes=256, eval_seed=0) is None
  monkeypatch.delenv("SEA_JAX_PROGRAM_CACHE")
  with monkeypatch.context() as m:
    m.setattr(jax, "process_count", lambda: 2)
    assert session.program_cache(spec, eval_episodes=256, eval_seed=0) is None
  xla = jax.config.jax_compilation_cache_dir
  jax.config.update("jax_compilation_cache_dir", None)  # read by program_cache only
  try:
    assert session.program_cache(spec, eval_episodes=256, eval_seed=0) is None
  finally:
    jax.config.update("jax_compilation_cache_dir", xla)


def test_a_directory_keeps_the_most_recently_used_programs(tmp_path, monkeypatch):
  monkeypatch.setattr(programs, "MAX_FILES", 2)
  cache = programs.ProgramCache(tmp_path, "toy")
  shapes = [(2, 2), (3, 3), (4, 4)]
  paths = []
  for i, shape in enumerate(shapes[:2]):
    args = (State(jnp.zeros(shape), jnp.zeros((), jnp.int32)), 0.5)
    cache.compile("step", _step([]), args)
    paths.append(cache.path("step", args))
    os.utime(paths[-1], (1_000_000_000 + i,) * 2)  # written in this order, long ago
  programs._COMPILED.clear()
  first = (State(jnp.zeros(shapes[0]), jnp.zeros((), jnp.int32)), 0.5)
  cache.compile("step", _step([]), first)  # a hit: the first is now the most recently used
  assert cache.hits == 1
  third = (State(jnp.zeros(shapes[2]), jnp.zeros((), jnp.int32)), 0.5)
  cache.compile("step", _step([]), third)
  kept = set(tmp_path.glob("*" + programs.SUFFIX))
  assert kept == {paths[0], cache.path("step", third)}  # the second, least recently used, went
