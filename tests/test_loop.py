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


def test_an_evaluation_that_fails_to_trace_is_raised_once_the_chunk_has_compiled(monkeypatch):
  """The error of the evaluation's tracing reaches the caller, but only after the chunk's
  compile, running in a thread, has finished (a process that exits while XLA compiles in a
  thread aborts)."""
  lower = loop.programs_lib.lower_program
  chunk_done = []

  def recording(name, fn, args, donate_argnums=(), cache=None):
    finish = lower(name, fn, args, donate_argnums, cache)

    def slow_finish():
      time.sleep(0.3)
      compiled = finish()
      chunk_done.append(True)
      return compiled
    return slow_finish

  def broken(params):
    raise ValueError("no evaluation here")

  monkeypatch.setattr(loop.programs_lib, "lower_program", recording)
  with pytest.raises(ValueError, match="no evaluation here"):
    loop.run_chunks(toy_trainer(ToyConfig(num_timesteps=20)), evaluate_fn=broken)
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
