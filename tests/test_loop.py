"""The one host loop, `sea_jax.agents.loop.run_chunks`, on a toy trainer with known numbers:
its default schedule (the agents' `train`), each hook, resuming from a state, and a Ctrl-C that
lands inside a running compiled chunk."""

import dataclasses
import signal
import threading
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sea_jax.agents import loop, parallel


@dataclasses.dataclass(frozen=True)
class ToyConfig:
  num_timesteps: int = 50
  env_steps_per_chunk: int = 10
  eval_every: int = 2
  stop_success_rate: Optional[float] = None
  seed: int = 0
  work: int = 1
  """Matrix products per chunk (a slow chunk for the Ctrl-C test)."""


def toy_trainer(config: ToyConfig) -> loop.Trainer:
  """State: `steps` (+10 per chunk) and `w` (`config.work` products of 512x512 matrices per
  chunk); the evaluation's success is steps / 40."""

  def init(rng):
    return {"steps": jnp.zeros((), jnp.int32), "w": jnp.ones((512, 512)) / 512}

  def chunk(state):
    w = jax.lax.fori_loop(0, config.work, lambda i, w: jnp.tanh(w @ w) + 1.0 / 512, state["w"])
    steps = state["steps"] + config.env_steps_per_chunk
    return {"steps": steps, "w": w}, {"train/loss": steps.astype(jnp.float32) / 100}

  def policy_params(state):
    return parallel.to_host({"steps": state["steps"]})

  def evaluate_params(params):
    return {"eval/episode_success": jnp.minimum(params["steps"] / 40.0, 1.0)}

  return loop.Trainer(init=init, chunk=chunk, evaluate=None, make_policy=None,
                      policy_params=policy_params, evaluate_params=evaluate_params,
                      env_steps=lambda s: int(np.asarray(s["steps"])),
                      mesh=None, config=config)


def test_default_schedule_is_the_agents_train():
  calls = []
  state, metrics = loop.run_chunks(toy_trainer(ToyConfig()),
                                   progress_fn=lambda s, m: calls.append((s, "eval/episode_success"
                                                                          in m)))
  # Step 0 evaluated, then every 2nd chunk and the last (50 steps: 5 chunks).
  assert calls == [(0, True), (10, False), (20, True), (30, False), (40, True), (50, True)]
  assert int(state["steps"]) == 50 and metrics["train/env_steps"] == 50
  assert metrics["train/loss"] == pytest.approx(0.5) and metrics["train/sps"] > 0
  assert metrics["compile/chunk_s"] > 0 and metrics["compile/eval_s"] > 0


def test_the_evaluation_is_lowered_while_the_chunk_compiles(monkeypatch):
  """The chunk's XLA compile runs while the evaluation is traced and lowered, then both compile
  side by side: the chunk's compile here waits until the evaluation has been lowered, which a
  loop that compiled the chunk before lowering the evaluation would never see (10 s, then
  fail)."""
  lower = loop.programs_lib.lower_program
  evaluation_lowered = threading.Event()
  seen = []

  def recording(name, fn, args, donate_argnums=(), cache=None):
    finish = lower(name, fn, args, donate_argnums, cache)
    if name == "evaluate":
      evaluation_lowered.set()
      return finish

    def finish_chunk():
      seen.append(evaluation_lowered.wait(10))
      return finish()
    return finish_chunk

  monkeypatch.setattr(loop.programs_lib, "lower_program", recording)
  state, metrics = loop.run_chunks(toy_trainer(ToyConfig(num_timesteps=20)))
  assert seen == [True] and int(state["steps"]) == 20
  assert metrics["eval/episode_success"] == 0.5 and metrics["compile/eval_s"] > 0


def _slow_compiles(monkeypatch) -> list:
  """`lower_program` whose XLA compiles take 0.3 s longer; returns the list that each compile
  appends True to once it has finished."""
  lower = loop.programs_lib.lower_program
  done = []

  def recording(name, fn, args, donate_argnums=(), cache=None):
    finish = lower(name, fn, args, donate_argnums, cache)

    def slow_finish():
      time.sleep(0.3)
      compiled = finish()
      done.append(True)
      return compiled
    return slow_finish

  monkeypatch.setattr(loop.programs_lib, "lower_program", recording)
  return done


def _wrap_first_lowering(monkeypatch, wrap) -> None:
  """`lower_jit` whose first result (the initial state's lowered program) is `wrap(lowered)`."""
  lower_jit = loop.programs_lib.lower_jit
  count = []

  def first_wrapped(fn, args, donate_argnums=()):
    count.append(1)
    lowered = lower_jit(fn, args, donate_argnums)
    return wrap(lowered) if len(count) == 1 else lowered
  monkeypatch.setattr(loop.programs_lib, "lower_jit", first_wrapped)


def test_an_evaluation_that_fails_to_trace_is_raised_once_the_chunk_has_compiled(monkeypatch):
  """The error of the evaluation's tracing reaches the caller, but only after the chunk's
  compile, running in a thread, has finished (a process that exits while XLA compiles in a
  thread aborts)."""
  chunk_done = _slow_compiles(monkeypatch)

  def broken(params):
    raise ValueError("no evaluation here")

  with pytest.raises(ValueError, match="no evaluation here"):
    loop.run_chunks(toy_trainer(ToyConfig(num_timesteps=20)), evaluate_fn=broken)
  assert chunk_done == [True]


def _recording_chunk_lowering(monkeypatch, chunk_lowered: threading.Event):
  """`lower_program` that sets `chunk_lowered` once the chunk has been traced and lowered."""
  lower = loop.programs_lib.lower_program

  def recording(name, fn, args, donate_argnums=(), cache=None):
    finish = lower(name, fn, args, donate_argnums, cache)
    if name == "chunk":
      chunk_lowered.set()
    return finish
  monkeypatch.setattr(loop.programs_lib, "lower_program", recording)


def test_the_initial_state_compiles_while_the_chunk_is_lowered(monkeypatch):
  """With no state, the initial state's program is lowered first and compiled in a thread
  while the chunk is traced and lowered on its shapes: its compile here waits until the chunk
  has been lowered, which a loop that made the state before lowering the chunk would never see
  (10 s, then fail). The run is the same as one from that state."""
  chunk_lowered = threading.Event()
  _recording_chunk_lowering(monkeypatch, chunk_lowered)
  seen = []

  class Lowered:
    def __init__(self, lowered):
      self._lowered, self.out_info = lowered, lowered.out_info

    def compile(self):
      seen.append(chunk_lowered.wait(10))
      return self._lowered.compile()

  _wrap_first_lowering(monkeypatch, Lowered)
  trainer = toy_trainer(ToyConfig(num_timesteps=20, work=3))
  state, metrics = loop.run_chunks(trainer)
  assert seen == [True] and int(state["steps"]) == 20
  again, _ = loop.run_chunks(trainer, state=jax.jit(trainer.init)(None))
  np.testing.assert_array_equal(np.asarray(state["w"]), np.asarray(again["w"]))


def test_an_initial_state_that_fails_to_compile_is_raised_once_the_chunk_has_compiled(
    monkeypatch):
  """The error of the initial state's compile (in its thread) reaches the caller after the
  chunk's compile, running in another thread, has finished."""
  chunk_done = _slow_compiles(monkeypatch)

  class Failing:
    def __init__(self, lowered):
      self.out_info = lowered.out_info

    def compile(self):
      raise RuntimeError("no initial state here")

  _wrap_first_lowering(monkeypatch, Failing)
  with pytest.raises(RuntimeError, match="no initial state here"):
    loop.run_chunks(toy_trainer(ToyConfig(num_timesteps=20)))
  assert chunk_done == [True]


def test_stops_after_the_first_evaluation_that_solves():
  steps = []
  state, metrics = loop.run_chunks(
      toy_trainer(ToyConfig(num_timesteps=1000, eval_every=1, stop_success_rate=0.5)),
      progress_fn=lambda s, m: steps.append(s))
  assert steps == [0, 10, 20]  # success 20/40 = 0.5 at chunk 2
  assert metrics["eval/episode_success"] == 0.5


def test_hooks_stop_save_evaluate_and_report():
  events = []
  hooks = loop.Hooks(
      on_chunk=lambda p: events.append(("chunk", p.chunk, p.evaluated, p.success)),
      on_eval=lambda p: events.append(("eval", p.chunk)),
      should_stop=lambda p: p.session_chunks >= 4,
      should_evaluate=lambda p: p.chunk == 3,
      should_save=lambda p: p.chunk % 2 == 0,
      save=lambda state, p: events.append(("save", p.chunk, int(state["steps"]))),
      on_phase=lambda name: events.append(name) if name == "compile" else None)
  loop.run_chunks(toy_trainer(ToyConfig(num_timesteps=1000)), hooks=hooks)
  assert events == [
      "compile", ("eval", 0),  # eval_every > 0 and a fresh state: the untrained policy
      ("chunk", 1, False, 0.0), ("chunk", 2, False, 0.0), ("save", 2, 20),
      ("eval", 3), ("chunk", 3, True, 0.75), ("chunk", 4, False, 0.75), ("save", 4, 40)]
  # The end-of-loop save covers the last chunk only when should_save did not.
  saves = []
  loop.run_chunks(toy_trainer(ToyConfig(num_timesteps=30)),
                  hooks=loop.Hooks(save=lambda s, p: saves.append(p.chunk),
                                   should_save=lambda p: p.chunk == 1))
  assert saves == [1, 3]


def test_resumes_from_a_state_and_counts_on():
  trainer = toy_trainer(ToyConfig(num_timesteps=50, eval_every=0))
  start = jax.jit(lambda s: {"steps": s["steps"] + 30, "w": s["w"]})(trainer.init(None))
  seen = []
  state, _ = loop.run_chunks(trainer, state=start, first_chunk=3,
                             hooks=loop.Hooks(on_chunk=lambda p: seen.append(
                                 (p.chunk, p.session_chunks, p.env_steps, p.evaluated))),
                             evaluate_fn=lambda params: {"eval/episode_success": jnp.float32(1)})
  assert seen == [(4, 1, 40, False), (5, 2, 50, True)]  # no step-0 evaluation; the last is
  assert int(state["steps"]) == 50


def test_a_given_state_is_what_the_chunk_is_lowered_on(monkeypatch):
  """A state that is given (a resume) is lowered on itself, shardings included: `jax.export`
  (a `ProgramCache`) needs them on several devices, where it refused the chunk lowered on
  shapes alone and the run then traced the chunk at every start."""
  lower = loop.programs_lib.lower_program
  lowered_on = {}

  def recording(name, fn, args, donate_argnums=(), cache=None):
    lowered_on[name] = args
    return lower(name, fn, args, donate_argnums, cache)

  monkeypatch.setattr(loop.programs_lib, "lower_program", recording)
  trainer = toy_trainer(ToyConfig(num_timesteps=20, eval_every=0))
  start = jax.jit(trainer.init)(None)
  loop.run_chunks(trainer, state=start)
  (state,) = lowered_on["chunk"]
  assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(state))
  assert state["w"].sharding == start["w"].sharding


def test_ctrl_c_inside_a_running_chunk_leaves_the_loop_at_once():
  class Abort(Exception):
    pass

  def handler(signum, frame):
    raise Abort

  # A chunk of about 1.5 s on this machine: the cost of one unit of work measured first (a fixed
  # work count took 1.5 s on one machine and 15 s on a slower one).
  probe = toy_trainer(ToyConfig(num_timesteps=10, eval_every=0, work=40))
  probe_chunk = jax.jit(probe.chunk).lower(probe.init(None)).compile()
  jax.block_until_ready(probe_chunk(probe.init(None)))
  t0 = time.monotonic()
  jax.block_until_ready(probe_chunk(probe.init(None)))
  work = max(40, int(1.5 / ((time.monotonic() - t0) / 40)))
  trainer = toy_trainer(ToyConfig(num_timesteps=10, eval_every=0, work=work))
  t_chunk = {}

  def on_phase(name):
    if name == "train":
      t_chunk["start"] = time.monotonic()
      threading.Timer(0.3, lambda: signal.raise_signal(signal.SIGINT)).start()

  previous = signal.signal(signal.SIGINT, handler)
  try:
    with pytest.raises(Abort):
      loop.run_chunks(trainer, hooks=loop.Hooks(on_phase=on_phase))
    left = time.monotonic() - t_chunk["start"]  # Ctrl-C came 0.3 s into the chunk
  finally:
    signal.signal(signal.SIGINT, previous)
  # The same chunk run to its end, for comparison.
  chunk = jax.jit(trainer.chunk).lower(trainer.init(None)).compile()
  t0 = time.monotonic()
  jax.block_until_ready(chunk(trainer.init(None)))
  chunk_s = time.monotonic() - t0
  assert left - 0.3 < 0.5 and left < 0.7 * chunk_s, (left, chunk_s)


def test_evaluation_metrics_report_contact_forces_only_where_the_task_has_them():
  import jax.numpy as jnp
  from sea_jax.envs import evaluation
  e = jnp.arange(4, dtype=jnp.float32)
  result = evaluation.EvalResult(success=e > 1, final_error=e, final_speed=e, episode_return=e,
                                 peak_torque=e, blowups=0 * e, action_saturation=0 * e)
  metrics = loop.evaluation_metrics(result)
  assert float(metrics["eval/success_rate"]) == 0.5
  assert not any("contact" in k for k in metrics)
  forces = jnp.asarray([10.0, 20.0, 30.0, 120.0])
  metrics = loop.evaluation_metrics(result._replace(peak_contact_force=forces))
  assert float(metrics["eval/peak_contact_force_median"]) == 25.0
  assert float(metrics["eval/peak_contact_force_max"]) == 120.0


def test_a_screened_evaluation_is_the_whole_one_or_its_first_episodes(monkeypatch):
  # The episodes are stood in for (no physics): episode i of the evaluation seed succeeds where
  # `succeeds[i]`, its return is i, and its final error 1 / (i + 1); so which episodes an
  # evaluation ran shows in its metrics.
  from sea_jax.envs import evaluation
  keys = evaluation.evaluation_keys(8)
  succeeds = jnp.asarray([True, True, False, True, True, True, True, True])

  blocks_run = []

  def episodes(env, policy, episode_keys):
    jax.debug.callback(lambda: blocks_run.append(1))  # once per block that runs
    index = jnp.argmax(jnp.all(episode_keys[:, None] == keys[None], axis=-1), axis=1)
    f = index.astype(jnp.float32)
    return evaluation.EvalResult(success=succeeds[index], final_error=1 / (f + 1),
                                 final_speed=0 * f, episode_return=f, peak_torque=f,
                                 blowups=0 * f, action_saturation=0 * f)

  monkeypatch.setattr(evaluation, "evaluate_keys", episodes)
  monkeypatch.setattr(evaluation, "evaluate",
                      lambda env, policy, num_episodes, seed: episodes(
                          env, policy, evaluation.evaluation_keys(num_episodes, seed)))
  make_policy = lambda params, deterministic=True: None  # noqa: E731

  def run(episodes, **screen):
    metrics = jax.jit(loop.task_spec_evaluation(None, make_policy, episodes,
                                                evaluation.EVAL_SEED, **screen))(0.0)
    return {k: float(v) for k, v in metrics.items()}

  whole, first = run(8), run(4)
  assert (whole["eval/success_rate"], whole["eval/return_mean"]) == (7 / 8, 3.5)
  assert (first["eval/success_rate"], first["eval/return_mean"]) == (3 / 4, 1.5)
  # 3 of the first 4 succeed: a screen of 4 passes where its threshold is at most 3/4 and
  # reports all 8 episodes (thresholds: 0 for a target of 0, 0.9 - 3 x 0.15 = 0.45 for 0.9),
  for target in (0.0, 0.9):
    blocks_run.clear()
    passed = run(8, screen=4, target=target)
    assert passed.pop("eval/screened_out") == 0.0 and passed == pytest.approx(whole), target
    assert len(blocks_run) == 2
  # and fails above it (0.84 for 0.99, 1 for 1), reporting the screen's 4 episodes.
  for target in (0.99, 1.0):
    blocks_run.clear()
    out = run(8, screen=4, target=target)
    assert out.pop("eval/screened_out") == 1.0 and out == pytest.approx(first), target
    assert len(blocks_run) == 1  # the other block did not run
  # Blocks of 2: the first (episodes 0 and 1) passes a target of 1, then all 4 blocks run.
  assert run(8, screen=2, target=1.0) == pytest.approx({**whole, "eval/screened_out": 0.0})
  with pytest.raises(ValueError, match="screen: got 3, must divide the 8 episodes"):
    loop.task_spec_evaluation(None, make_policy, 8, evaluation.EVAL_SEED, screen=3)
  with pytest.raises(ValueError, match=r"screen: got 8, must be an integer in \[1, 7\]"):
    loop.task_spec_evaluation(None, make_policy, 8, evaluation.EVAL_SEED, screen=8)


def test_the_screen_threshold_is_the_target_less_three_binomial_deviations():
  from sea_jax.envs import evaluation
  assert evaluation.screen_threshold(0.9, 32) == pytest.approx(0.9 - 3 * (0.09 / 32) ** 0.5)
  assert 23 / 32 < evaluation.screen_threshold(0.9, 32) < 24 / 32  # 24 of 32 pass, 23 do not
  assert evaluation.screen_threshold(1.0, 32) == 1.0  # one failure already misses 100%
  assert evaluation.screen_threshold(0.0, 32) == 0.0
  assert evaluation.screen_threshold(0.5, 4) == 0.0  # too few episodes to screen anything out
  # The first keys of a larger evaluation are a smaller one's: a screen's episodes are its
  # evaluation's first.
  np.testing.assert_array_equal(evaluation.evaluation_keys(256)[:32],
                                evaluation.evaluation_keys(32))


def test_the_learning_curve_marks_screened_out_evaluations(tmp_path, monkeypatch):
  # `sea-jax eval`'s learning curve from a metrics log whose first evaluations were screened out.
  from matplotlib.axes import Axes
  from sea_jax.app import plots
  rows = [{"chunk": i, "env_steps": 100 * i, "eval/success_rate": s, "eval/episodes": n,
           "eval/screened_out": float(n == 64), "eval/final_error_median": 0.1,
           "eval/final_error_p90": 0.2} for i, (s, n) in enumerate(
               [(0.0, 64), (0.3, 64), (0.85, 256), (0.93, 256)], 1)]
  drawn = []
  original = Axes.plot

  def plot(self, *args, **kwargs):
    drawn.append(kwargs.get("label"))
    return original(self, *args, **kwargs)

  monkeypatch.setattr(Axes, "plot", plot)
  path = tmp_path / "curve.png"
  plots.learning_curve(rows, path)
  assert path.stat().st_size > 0 and "screen only (64 episodes)" in drawn
