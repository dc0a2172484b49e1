"""The `sea-jax` command end to end on tiny configurations: train (run directory, metrics,
checkpoints, TensorBoard), resume equality, Ctrl-C checkpointing, eval, render, and every
error case (one line, exit code 2, no traceback, nothing in a run directory changed).

Most commands run in-process through `cli.main(argv)`; subprocesses only where the process
matters (SIGINT, exit codes, the console entry). The learners are the real DDPG and PPO trainers
on 4 envs with tiny networks, short training episodes and the `fused` physics backend; evaluations
use the task's full 500-step episodes (TASK_SPEC), but only 4 of them.
"""

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import workers
from sea_jax.app import cli, runs, session
from sea_jax.envs import evaluation

from sea_jax.sim import render

REPO = pathlib.Path(__file__).resolve().parent.parent

# 4 chunks of 20 vectorized steps x 4 envs = 80 env steps; evaluations after chunks 2 and 4.
DDPG = ["train", "--algo", "ddpg", "--task", "reach", "--env.backend", "fused",
        "--env.episode-length", "20",
        "--ddpg.num-timesteps", "320", "--ddpg.num-envs", "4", "--ddpg.steps-per-chunk", "20",
        "--ddpg.action-repeat", "1",
        "--ddpg.warmup-steps", "40", "--ddpg.replay-size", "1000", "--ddpg.batch-size", "16",
        "--ddpg.actor-hidden-sizes", "16", "--ddpg.critic-hidden-sizes", "16",
        "--ddpg.eval-every", "2", "--eval-episodes", "4"]
# 4 chunks of 2 iterations x 4 envs x 5 steps = 40 env steps; an evaluation after chunk 4.
PPO = ["train", "--algo", "ppo", "--task", "seed", "--env.backend", "fused",
       "--env.episode-length", "10",
       "--ppo.num-timesteps", "160", "--ppo.num-envs", "4", "--ppo.num-minibatches", "2",
       "--ppo.unroll-length", "5", "--ppo.iterations-per-chunk", "2", "--ppo.action-repeat", "1",
       "--ppo.policy-hidden-sizes", "8", "--ppo.value-hidden-sizes", "8", "--ppo.eval-every", "0",
       "--eval-episodes", "4"]
NUM_CHUNKS = 4


_run = workers.run_cli  # `cli.main(argv)` in-process: `(exit code, stdout, stderr)`


def _digest(run_dir):
  """Every file under `run_dir` with its size, mtime and content hash."""
  root = pathlib.Path(run_dir)
  return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns,
                                     hashlib.sha256(p.read_bytes()).hexdigest())
          for p in sorted(root.rglob("*")) if p.is_file()}


def _training_rows(run_dir):
  """metrics.jsonl without the timing columns (which differ between any two runs)."""
  return [{k: v for k, v in row.items() if not k.startswith("time/")}
          for row in runs.read_metrics(run_dir)]


def _final_state(run_dir):
  spec = session.load_spec(run_dir)
  state, meta = session.restore_state(session.make_setup(spec), pathlib.Path(run_dir))
  return jax.tree.map(np.asarray, state), meta


def _assert_one_line_error(code, err, command):
  assert code == 2, err
  lines = err.strip().splitlines()
  assert len(lines) == 1, err
  assert lines[0].startswith(f"sea-jax {command}: error: "), err
  assert "Traceback" not in err
  return lines[0]


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
  return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def ddpg_run(runs_dir):
  """A finished tiny DDPG run (4 chunks), with TensorBoard, a checkpoint after every chunk and
  the time breakdown of one more chunk (--profile)."""
  code = cli.main([*DDPG, "--runs-dir", str(runs_dir), "--name", "ddpg", "--tensorboard",
                   "--checkpoint-every", "1", "--profile"])
  assert code == 0
  return runs_dir / "ddpg"


# --------------------------------------------------------------------------------------------
# train
# --------------------------------------------------------------------------------------------


def test_train_writes_config_metrics_checkpoints_and_events(ddpg_run):
  config = json.loads((ddpg_run / "config.json").read_text())
  assert config["format"] == runs.FORMAT
  assert (config["algo"], config["task"]) == ("ddpg", "reach")
  assert config["env"]["task"] == "reach" and config["env"]["backend"] == "fused"
  assert config["agent"]["num_envs"] == 4 and config["agent"]["td3"] is False
  assert config["agent"]["actor_hidden_sizes"] == [16]
  assert config["agent"]["stop_success_rate"] == evaluation.SOLVE_RATE  # the CLI's default
  assert config["agent"]["eval_screen"] == evaluation.SCREEN_EPISODES  # (unused: 4 episodes)
  assert config["run"]["eval_episodes"] == 4

  rows = runs.read_metrics(ddpg_run)
  assert [r["chunk"] for r in rows] == [1, 2, 3, 4]
  assert [r["env_steps"] for r in rows] == [80, 160, 240, 320]
  for r in rows:
    assert np.isfinite(r["train/episode_reward"]) and r["time/sps"] > 0
  evals = [r["chunk"] for r in rows if "eval/success_rate" in r]
  assert evals == [2, 4]
  assert 0.0 <= rows[-1]["eval/success_rate"] <= 1.0
  assert rows[-1]["eval/episodes"] == 4 and rows[-1]["eval/final_error_median"] > 0

  ckpts = runs.Checkpoints(ddpg_run)
  assert ckpts.steps() == [3, 4]  # --keep-checkpoints 2
  ckpts.close()
  state, meta = _final_state(ddpg_run)
  assert (meta["chunk"], meta["env_steps"]) == (4, 320)
  # Everything needed to continue: networks, targets, optimizers, normalizer, replay, rng, counts.
  assert int(state.env_steps) == 320 and int(state.replay.size) == 320
  assert int(state.normalizer.count) > 0 and state.rng.shape == (2,)

  events = list(ddpg_run.glob("events.out.tfevents.*"))
  assert len(events) == 1 and events[0].stat().st_size > 100

  # --profile: one more chunk piece by piece; the run itself did not move on (320 steps above).
  profile = json.loads((ddpg_run / session.PROFILE_FILE).read_text())
  assert profile["run"] == "ddpg reach" and profile["env_steps_per_chunk"] == 80
  assert sum(profile["scopes"].values()) == pytest.approx(1.0)
  assert min(profile["scopes"][k] for k in ("env", "policy", "update", "replay")) > 0
  assert profile["compile_chunk_s"] > 0 and profile["eval_s"] > 0


def test_resume_continues_exactly_ddpg(ddpg_run, runs_dir, capsys):
  # The same run, stopped after 2 chunks and resumed for the other 2.
  code, out, _ = _run([*DDPG, "--runs-dir", runs_dir, "--name", "ddpg-resumed", "--max-chunks", 2,
                       "--tensorboard", "--checkpoint-every", 1], capsys)
  assert code == 0 and "--resume" in out
  resumed = runs_dir / "ddpg-resumed"
  assert [r["chunk"] for r in runs.read_metrics(resumed)] == [1, 2]
  code, out, _ = _run(["train", "--resume", resumed], capsys)
  assert code == 0 and "resuming" in out

  assert _training_rows(resumed) == _training_rows(ddpg_run)
  state_a, meta_a = _final_state(ddpg_run)
  state_b, meta_b = _final_state(resumed)
  assert meta_a["env_steps"] == meta_b["env_steps"] == 320
  leaves_a, leaves_b = jax.tree.leaves(state_a), jax.tree.leaves(state_b)
  assert len(leaves_a) == len(leaves_b)
  for a, b in zip(leaves_a, leaves_b):
    np.testing.assert_array_equal(a, b)  # bitwise on CPU

  # A finished run has nothing left to do.
  before = _digest(resumed)
  code, out, _ = _run(["train", "--resume", resumed], capsys)
  assert code == 0 and "nothing to do" in out
  assert _digest(resumed) == before


def test_resume_continues_exactly_ppo(runs_dir, capsys):
  code, _, err = _run([*PPO, "--runs-dir", runs_dir, "--name", "ppo"], capsys)
  assert code == 0, err
  code, _, err = _run([*PPO, "--runs-dir", runs_dir, "--name", "ppo-resumed", "--max-chunks", 2],
                      capsys)
  assert code == 0, err
  code, _, err = _run(["train", "--resume", runs_dir / "ppo-resumed"], capsys)
  assert code == 0, err
  rows = _training_rows(runs_dir / "ppo")
  assert [r["chunk"] for r in rows] == [1, 2, 3, 4] and "eval/success_rate" in rows[-1]
  assert _training_rows(runs_dir / "ppo-resumed") == rows
  state_a, _ = _final_state(runs_dir / "ppo")
  state_b, _ = _final_state(runs_dir / "ppo-resumed")
  for a, b in zip(jax.tree.leaves(state_a), jax.tree.leaves(state_b)):
    np.testing.assert_array_equal(a, b)


def test_ctrl_c_writes_a_checkpoint_and_exits_130(runs_dir, capsys):
  name = "interrupted"
  argv = [a if a != "320" else "1000000" for a in DDPG]  # far more chunks than it will run
  argv[argv.index("--ddpg.eval-every") + 1] = "0"
  proc = subprocess.Popen(
      [sys.executable, "-m", "sea_jax.app.cli", *argv, "--runs-dir", str(runs_dir), "--name", name],
      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=workers.cli_env(), cwd=REPO)
  metrics = runs_dir / name / runs.METRICS_FILE
  try:
    deadline = time.monotonic() + 240
    while not (metrics.exists() and metrics.read_text().count("\n") >= 1):
      assert proc.poll() is None, proc.communicate()
      assert time.monotonic() < deadline, "no metrics line after 240 s"
      time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 130, (out, err)
  assert "Traceback" not in err
  last = err.strip().splitlines()[-1]
  assert last.startswith("sea-jax train: interrupted: checkpoint ") and "--resume" in last
  rows = runs.read_metrics(runs_dir / name)
  ckpts = runs.Checkpoints(runs_dir / name)
  assert ckpts.latest() == rows[-1]["chunk"]  # the chunk that was running when Ctrl-C came
  ckpts.close()
  # ... and the run continues from it.
  code, out, err = _run(["train", "--resume", runs_dir / name, "--max-chunks", 1], capsys)
  assert code == 0, err
  after = runs.read_metrics(runs_dir / name)
  assert [r["chunk"] for r in after] == [r["chunk"] for r in rows] + [rows[-1]["chunk"] + 1]


# --------------------------------------------------------------------------------------------
# eval, render, bench
# --------------------------------------------------------------------------------------------


def _png(path):
  import imageio.v3 as iio
  image = iio.imread(path)
  assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300
  assert image.reshape(-1, image.shape[-1]).std(axis=0).max() > 10  # not blank
  return image


def test_eval_writes_summary_and_plots(ddpg_run, capsys):
  code, out, err = _run(["eval", ddpg_run, "--episodes", 4], capsys)
  assert code == 0, err
  assert "classical" in out and "success rate" in out
  summary = json.loads((ddpg_run / "eval" / "summary.json").read_text())
  assert summary["checkpoint"] == 4 and summary["episodes"] == 4
  for who in ("learned", "classical"):
    assert 0.0 <= summary[who]["success_rate"] <= 1.0
    assert summary[who]["final_error_median"] >= 0
  # The classical PD solves `reach` (TASK_SPEC's reference point), the 320-step DDPG does not.
  assert summary["classical"]["success_rate"] == 1.0
  assert summary["classical"]["final_error_max"] < 0.05
  assert summary["learned"]["solved"] is False
  assert "nominal" not in summary  # DDPG learns from scratch: no DMP column
  _png(ddpg_run / "eval" / "learning_curve.png")
  _png(ddpg_run / "eval" / "episode.png")


@pytest.mark.skipif(render.backend_problem() is not None, reason=f"no OpenGL backend for "
                    f"offscreen rendering: {render.backend_problem()}")
@pytest.mark.parametrize("algo", list(cli.ALGOS))
def test_every_algorithm_takes_its_flags_and_round_trips_a_resume(algo):
  # `--algo demo-dpg` once failed before parsing: its settings' field was named `demo-dpg`.
  cls = cli._train_args_class(algo)
  args = cli._parse(cls, ["--algo", algo, f"--{algo}.seed", "3"], "sea-jax train")
  spec = cli._spec_from_args(args)
  assert spec.algo == algo and spec.agent.seed == 3
  again = cli._args_from_spec(spec, cls, resume="runs/r")
  assert cli._spec_from_args(again).agent == spec.agent


@pytest.fixture
def train_spec(monkeypatch):
  """`train_spec(argv)`: the `RunSpec` that `sea-jax train argv` would start, without training."""
  specs = []

  class Captured(Exception):
    pass

  def capture(spec, *args, **kwargs):
    specs.append(spec)
    raise Captured

  monkeypatch.setattr(session, "TrainSession", capture)

  def spec_of(argv):
    with pytest.raises(Captured):
      cli.cmd_train(argv, cli._Context())
    return specs[-1]

  return spec_of


def test_torque_mode_starts_from_the_agents_torque_settings(train_spec):
  # `--env.action-mode torque` starts PPO from `ppo.TORQUE_SETTINGS` (what the time-to-solve
  # table trains `seed` with), not from its position-mode defaults; a flag still wins.
  from sea_jax.agents import ppo
  specs = [train_spec(argv) for argv in (
      ["--task", "seed", "--env.action-mode", "torque"],
      ["--task", "seed", "--env.action-mode=torque", "--ppo.unroll-length", "4"],
      ["--task", "seed"])]
  torque, flagged, position = (s.agent for s in specs)
  assert specs[0].env.action_mode == "torque" and specs[2].env.action_mode == "position"
  assert {k: getattr(torque, k) for k in ppo.TORQUE_SETTINGS} == dict(ppo.TORQUE_SETTINGS)
  assert flagged.unroll_length == 4 and flagged.action_repeat == ppo.TORQUE_SETTINGS["action_repeat"]
  assert position.action_repeat == ppo.PPOConfig().action_repeat != torque.action_repeat
  assert position.num_updates_per_batch == ppo.PPOConfig().num_updates_per_batch


def test_seed_starts_the_learners_on_shorter_episodes_without_the_time(train_spec):
  # `--task seed` starts PPO, SAC, DDPG and TD3 on `base.SHORT_EPISODES` (360 of 700 steps) with
  # the elapsed time unobserved (what the time-to-solve table trains `seed` with); `reach` and
  # demo-dpg keep the full episodes and the time; flags still win.
  from sea_jax.agents import base
  argvs = [["--algo", a, "--task", "seed", "--env.action-mode", "torque"]
           for a in ("ppo", "sac", "ddpg", "td3")]
  argvs += [["--algo", "ppo", "--task=seed"], ["--algo", "ddpg", "--task", "reach"],
            ["--algo", "ddpg"], ["--algo", "demo-dpg", "--task", "seed"],
            ["--algo", "ddpg", "--task", "seed", "--ddpg.episode-length", "700"],
            ["--algo", "ppo", "--task", "seed", "--env.observe-time"]]
  *short, short_eq, reach, default, demo, full, observed = [train_spec(a) for a in argvs]
  for spec in (*short, short_eq):
    assert spec.task == "seed" and spec.agent.episode_length == base.SHORT_EPISODES["seed"] == 360
    assert not spec.env.observe_time
    # The time limit falls on a decision in both action modes (PPO holds 20 in position mode).
    assert spec.agent.episode_length % spec.agent.action_repeat == 0
  assert short[0].agent.action_repeat == 5 and short_eq.agent.action_repeat == 20
  for spec in (reach, default, demo):
    assert spec.agent.episode_length is None and spec.env.observe_time
  assert (full.agent.episode_length, full.env.observe_time) == (700, False)
  assert (observed.agent.episode_length, observed.env.observe_time) == (360, True)
  # DDPG's own setting for `seed` (`registry.ALGOS["ddpg"].task_settings`), not TD3's or `reach`'s.
  assert [getattr(s.agent, "tau", None) for s in short] == [None, 0.01, 0.02, 0.01]
  assert (reach.agent.tau, default.agent.tau, full.agent.tau) == (0.01, 0.01, 0.02)
  assert train_spec(["--algo", "ddpg", "--task", "seed", "--ddpg.tau", "0.005"]).agent.tau == 0.005
  # PPO's (128 envs on `seed`, in either action mode; 512 on `reach`), and the flag winning.
  assert (short[0].agent.num_envs, short_eq.agent.num_envs, observed.agent.num_envs) == (128,) * 3
  assert train_spec(["--algo", "ppo", "--task", "reach"]).agent.num_envs == 512
  assert train_spec(["--algo", "ppo", "--task", "seed", "--ppo.num-envs", "256"]
                    ).agent.num_envs == 256
  # TD3's (`policy_delay` 1 on `seed`), and the flag still winning.
  assert [getattr(s.agent, "policy_delay", None) for s in short] == [None, None, 2, 1]
  assert train_spec(["--algo", "td3", "--task", "reach"]).agent.actor_delay == 2
  assert train_spec(["--algo", "td3", "--task", "seed", "--td3.policy-delay", "2"]
                    ).agent.policy_delay == 2


def test_a_demo_dpg_run_is_evaluated_beside_its_dmp_alone(tmp_path, capsys):
  from sea_jax.app import evaluate
  small = ["--demo-dpg.num-envs", 8, "--demo-dpg.steps-per-chunk", 4, "--demo-dpg.batch-size", 8,
           "--demo-dpg.replay-size", 64, "--demo-dpg.hidden-sizes", 16,
           "--demo-dpg.eval-every", 0, "--demo-dpg.variant", "linear", "--eval-episodes", 4]
  code, _, err = _run(["train", "--algo", "demo-dpg", "--task", "reach-payload", "--runs-dir",
                       tmp_path, "--name", "d", "--max-chunks", 1, *small], capsys)
  assert code == 0, err
  result = evaluate.evaluate_run(tmp_path / "d", episodes=4, notify=lambda _: None)
  nominal = result.summary["nominal"]
  assert nominal["label"] == "DMP alone (no learning)" and 0 <= nominal["success_rate"] <= 1
  assert set(result.records) == {"learned (demo-dpg)", "classical (PD + gravity compensation)",
                                 "DMP alone (no learning)"}
  # After 32 env steps of the demonstration phase the linear actor has not moved from theta = 0:
  # the learned policy is still the DMP alone, episode for episode.
  np.testing.assert_array_equal(result.records["learned (demo-dpg)"]["q"],
                                result.records["DMP alone (no learning)"]["q"])
  recording = evaluate.record_run(tmp_path / "d", "nominal", notify=lambda _: None)
  assert recording.label == "DMP alone (no learning)"
  np.testing.assert_array_equal(recording.record["q"],
                                result.records["DMP alone (no learning)"]["q"])


def test_eval_table_shows_the_nominal_controller_beside_the_others():
  import io
  import rich.console
  row = lambda rate: {"success_rate": rate, "final_error_median": 1e-3, "final_error_p90": 2e-3,
                      "final_error_max": 3e-3, "final_speed_median": 1e-4, "peak_torque_max": 9.0,
                      "return_mean": -5.0, "blowups": 0}
  summary = {"task": "reach-payload", "episodes": 256, "eval_seed": 7, "checkpoint": 3,
             "env_steps": 1000, "algo": "demo-dpg", "learned": {**row(0.97), "solved": True},
             "classical": row(0.387), "nominal": {"label": "DMP alone (no learning)", **row(0.391)}}
  console = rich.console.Console(file=io.StringIO(), width=200)
  cli._print_eval_table(console, summary)
  text = console.file.getvalue()
  assert "DMP alone (no learning)" in text
  success = next(line for line in text.splitlines() if "success rate" in line)
  assert [c.strip() for c in success.split("│")[2:5]] == ["97.0%", "38.7%", "39.1%"]


def test_render_of_the_nominal_controller_needs_a_learner_that_has_one(ddpg_run, capsys):
  code, _, err = _run(["render", ddpg_run, "--policy", "nominal"], capsys)
  if render.backend_problem() is None:
    assert code == 2 and "ddpg learns from scratch" in err and len(err.strip().splitlines()) == 1
  else:
    assert code == 2 and len(err.strip().splitlines()) == 1


@pytest.mark.skipif(render.backend_problem() is not None, reason=f"no OpenGL backend for "
                    f"offscreen rendering: {render.backend_problem()}")
def test_render_writes_gif(ddpg_run, capsys):
  import imageio.v3 as iio
  code, out, err = _run(["render", ddpg_run, "--fps", 4, "--width", 96, "--height", 72], capsys)
  assert code == 0, err
  video = ddpg_run / "videos" / "episode-0-learned.gif"
  frames = iio.imread(video)
  assert frames.shape == (21, 72, 96, 3)  # 5 s at 4 fps, first and last frame included
  assert frames.std() > 10 and np.abs(np.diff(frames.astype(int), axis=0)).max() > 0
  code, _, err = _run(["render", ddpg_run, "--policy", "classical", "--fps", 2, "--width", 64,
                       "--height", 48, "--out", ddpg_run / "videos" / "pd.gif"], capsys)
  assert code == 0, err
  assert iio.imread(ddpg_run / "videos" / "pd.gif").shape == (11, 48, 64, 3)


def test_bench_without_the_repository_is_a_clear_error(tmp_path, monkeypatch, capsys):
  monkeypatch.setattr(cli, "BENCHMARK_SCRIPT", tmp_path / "benchmarks" / "throughput.py")
  code, _, err = _run(["bench"], capsys)
  line = _assert_one_line_error(code, err, "bench")
  assert "throughput.py" in line and "pip install -e ." in line


def test_a_warning_of_the_library_is_one_line_and_the_command_goes_on(monkeypatch, capsys):
  # E.g. `base.warn_time_observed`, where `--ddpg.episode-length` is shorter than the evaluation
  # and the env observes t / T: one `sea-jax train: warning: ...` line, not Python's two with a
  # source path, and the command's own exit code.
  import warnings

  def train(rest, context):
    warnings.warn("episode_length: 350 training steps against the evaluation's 700,\n whose ...",
                  stacklevel=2)
    return 0

  monkeypatch.setitem(cli.COMMANDS, "train", train)
  before = warnings.showwarning
  code, _, err = _run(["train"], capsys)
  assert code == 0
  assert err.splitlines() == ["sea-jax train: warning: episode_length: 350 training steps "
                              "against the evaluation's 700, whose ..."]
  assert warnings.showwarning is before  # restored after the command


def test_a_failing_benchmark_script_is_one_line(tmp_path, monkeypatch, capfd):
  # The script fails in its own code (here: a deliberate ZeroDivisionError after printing part
  # of its table): one line naming it and its last error, exit code 2, no traceback; --debug
  # passes the traceback through.
  script = tmp_path / "benchmarks" / "throughput.py"
  script.parent.mkdir()
  script.write_text("import sys\nprint('| num_envs |')\nsys.stdout.flush()\n1 / 0\n")
  monkeypatch.setattr(cli, "BENCHMARK_SCRIPT", script)
  code = cli.main(["bench"])
  out, err = capfd.readouterr()
  assert code == 2 and "| num_envs |" in out
  lines = [ln for ln in err.splitlines() if ln.strip()]
  assert len(lines) == 1 and "Traceback" not in err, err
  assert "throughput.py failed (exit code 1)" in lines[0] and "ZeroDivisionError" in lines[0]
  assert cli.main(["bench", "--debug"]) == 2
  assert "Traceback" in capfd.readouterr().err


# --------------------------------------------------------------------------------------------
# Errors: one line, exit code 2, nothing changed.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, expected", [
    (["train", "--bogus", "1"], "unrecognized options: --bogus"),
    (["train", "--algo", "nope"], "'nope'"),
    (["train", "--task", "fly"], "'fly'"),
    (["train", "--algo", "ddpg", "--ddpg.num-envs", "0"], "--ddpg.num-envs: got 0"),
    (["train", "--ppo.learning-rate", "fast"], "--ppo.learning-rate"),
    (["train", "--env.backend", "warp"], "--env.backend: got 'warp'"),
    (["train", "--eval-episodes", "0"], "--eval-episodes: got 0"),
    (["train", "--ppo.eval-screen", "256"], "--ppo.eval-screen: got 256, must be an integer in "
     "[0, 255]"),
    (["train", "--ppo.eval-screen", "100"], "--ppo.eval-screen: got 100, must divide "
     "eval_episodes (256) or be 0"),
    (["train", "--algo", "ddpg", "--ddpg.td3"], "--algo td3"),
    (["train", "--algo", "ddpg", "--ddpg.guided.trust-region", "policy"],
     "--ddpg.guided.trust-region: got 'policy', expected one of 'controller', 'actor'"),
    (["train", "--algo", "demo-dpg", "--demo-dpg.exploration", "guided", "--demo-dpg.variant",
      "linear"], "--demo-dpg.variant: got 'linear'; guided exploration trains the deep"),
    (["eval"], "missing RUN_DIR"),
    (["render", "x", "--fps", "0"], "fps: got 0"),
    (["frobnicate"], "unknown command 'frobnicate'"),
])
def test_bad_arguments(argv, expected, capsys):
  code, _, err = _run(argv, capsys)
  assert expected in _assert_one_line_error(code, err, argv[0])


def test_early_mistakes_are_reported_without_the_heavy_imports(tmp_path):
  # An unknown command, a bad eval/render option or a missing or foreign run directory needs no
  # JAX, MuJoCo or Brax: its line comes in a fraction of a second, not after ~2 s of imports.
  not_a_run = tmp_path / "notes"
  not_a_run.mkdir()
  cases = [["frobnicate"], ["eval"], ["eval", str(tmp_path / "missing")],
           ["render", str(not_a_run)], ["render", "x", "--format", "avi"],
           ["eval", "x", "--episodes", "many"]]
  code = ("import sys; from sea_jax.app import cli\n"
          f"for argv in {cases!r}:\n"
          "  assert cli.main(argv) == 2, argv\n"
          "  heavy = [m for m in ('jax', 'mujoco', 'brax', 'orbax') if m in sys.modules]\n"
          "  assert not heavy, (argv, heavy)\n"
          "print('light')")
  proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        env=workers.cli_env(), timeout=120)
  assert proc.returncode == 0 and proc.stdout.strip() == "light", proc.stderr[-2000:]
  errors = proc.stderr.strip().splitlines()
  assert len(errors) == len(cases) and all(e.startswith("sea-jax ") for e in errors), errors
  assert "does not exist" in errors[2] and "not a sea-jax run directory" in errors[3]


def _copy(run_dir, tmp_path, name="copy"):
  dst = tmp_path / name
  shutil.copytree(run_dir, dst)
  return dst


def _corrupt_checkpoint(run_dir):
  latest = run_dir / runs.CHECKPOINT_DIR / "4" / "state"
  for p in latest.rglob("*"):
    if p.is_file() and "commit_success" not in p.name:
      p.write_bytes(b"\x00garbage" * 8)


@pytest.mark.parametrize("command", ["eval", "render", "resume"])
@pytest.mark.parametrize("problem, expected", [
    ("missing", "does not exist"),
    ("not_a_run", "not a sea-jax run directory"),
    ("corrupt_config", "config.json is corrupt"),
    ("foreign_config", "unknown field"),
    ("no_checkpoint", "no checkpoint"),
    ("corrupt_checkpoint", "checkpoints/4 is damaged"),
])
def test_bad_run_directory(command, problem, expected, ddpg_run, tmp_path, capsys):
  run_dir = tmp_path / "missing"
  if problem == "not_a_run":
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("mine")
  elif problem != "missing":
    run_dir = _copy(ddpg_run, tmp_path)
    if problem == "corrupt_config":
      text = (run_dir / "config.json").read_text()
      (run_dir / "config.json").write_text(text[:len(text) // 2])
    elif problem == "foreign_config":
      config = json.loads((run_dir / "config.json").read_text())
      config["agent"]["learning_speed"] = 11
      (run_dir / "config.json").write_text(json.dumps(config))
    elif problem == "no_checkpoint":
      shutil.rmtree(run_dir / runs.CHECKPOINT_DIR)
    elif problem == "corrupt_checkpoint":
      _corrupt_checkpoint(run_dir)
  before = _digest(run_dir) if run_dir.exists() else None
  argv = {"eval": ["eval", run_dir, "--episodes", 4], "render": ["render", run_dir],
          "resume": ["train", "--resume", run_dir]}[command]
  if command == "render" and render.backend_problem() is not None and problem in (
      "no_checkpoint", "corrupt_checkpoint"):
    expected = "OpenGL"  # the backend is checked before the checkpoint
  code, _, err = _run(argv, capsys)
  assert expected in _assert_one_line_error(code, err, argv[0])
  if before is not None:
    assert _digest(run_dir) == before


@pytest.mark.parametrize("flags, expected", [
    (["--ddpg.batch-size", "8"], "--ddpg.batch-size 8 contradicts"),
    (["--task", "seed"], "--task seed contradicts"),
    (["--env.kp", "150"], "--env.kp 150.0 contradicts"),
    (["--algo", "ppo"], "--algo ppo contradicts"),
])
def test_resume_with_a_contradicting_flag(flags, expected, ddpg_run, capsys):
  before = _digest(ddpg_run)
  code, _, err = _run(["train", "--resume", ddpg_run, *flags], capsys)
  assert expected in _assert_one_line_error(code, err, "train")
  assert _digest(ddpg_run) == before


def test_new_run_never_reuses_a_directory(ddpg_run, runs_dir, capsys):
  before = _digest(ddpg_run)
  code, _, err = _run([*DDPG, "--runs-dir", runs_dir, "--name", "ddpg"], capsys)
  assert "exists already" in _assert_one_line_error(code, err, "train")
  assert _digest(ddpg_run) == before


def test_the_console_script_tunes_the_garbage_collector(monkeypatch, capsys):
  import gc
  calls = []
  monkeypatch.setattr(cli, "tune_gc", lambda: calls.append(True))
  monkeypatch.setattr(sys, "argv", ["sea-jax", "--help"])
  assert cli.main() == 0 and calls == [True]  # the process: argv=None
  assert cli.main(["--help"]) == 0 and calls == [True]  # in-process: the caller's process
  monkeypatch.undo()
  before = gc.get_threshold()
  try:
    gc.set_threshold(700, 10, 10)
    cli.tune_gc()
    assert gc.get_threshold() == cli.GC_THRESHOLDS
  finally:
    gc.set_threshold(*before)


def test_subprocess_errors_and_missing_gl_backend(ddpg_run):
  """The real process: exit code 2 and one line, no traceback; and without any OpenGL backend
  (`MUJOCO_GL=osmesa` where OSMesa is absent) `render` says what to install."""
  env = workers.cli_env()
  proc = subprocess.run([sys.executable, "-m", "sea_jax.app.cli", "train", "--bogus"], env=env,
                        capture_output=True, text=True, timeout=120, cwd=REPO)
  assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
  assert proc.stderr.startswith("sea-jax train: error: unrecognized options: --bogus")
  env["MUJOCO_GL"] = "osmesa"
  probe = subprocess.run([sys.executable, "-c", "from sea_jax.sim import render; "
                          "print(render.backend_problem() is None)"], env=env,
                         capture_output=True, text=True, timeout=120, cwd=REPO)
  if probe.stdout.strip() != "False":
    pytest.skip("OSMesa is installed here, so MUJOCO_GL=osmesa does not simulate a missing backend")
  proc = subprocess.run([sys.executable, "-m", "sea_jax.app.cli", "render", str(ddpg_run)], env=env,
                        capture_output=True, text=True, timeout=120, cwd=REPO)
  assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
  assert "no OpenGL backend" in proc.stderr and "apt-get install libegl1" in proc.stderr


# --------------------------------------------------------------------------------------------
# Run-directory pieces (sea_jax.app.runs)
# --------------------------------------------------------------------------------------------


def test_checkpoint_round_trip_keeps_every_leaf_and_refuses_another_structure(tmp_path):
  import jax.numpy as jnp
  state = {"params": {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.zeros(3)},
           "act": jnp.zeros((4, 0)),  # size zero, as MJX's Data.act: orbax cannot store it
           "rng": jax.random.PRNGKey(3), "steps": jnp.asarray(7, jnp.int32)}
  ckpts = runs.Checkpoints(tmp_path, keep=2, create=True)
  for chunk in (1, 2, 3):
    ckpts.save(chunk, jax.tree.map(lambda x: x + chunk if x.dtype != jnp.uint32 else x, state),
               {"chunk": chunk, "env_steps": 10 * chunk})
  assert ckpts.steps() == [2, 3] and ckpts.latest() == 3  # the newest `keep`
  restored, meta = ckpts.restore(state)
  assert meta == {"chunk": 3, "env_steps": 30, "checksums": runs.CHECKSUM_FILE}
  np.testing.assert_array_equal(restored["params"]["w"], state["params"]["w"] + 3)
  assert restored["act"].shape == (4, 0) and restored["steps"] == 10
  np.testing.assert_array_equal(restored["rng"], state["rng"])
  _, meta = ckpts.restore(state, chunk=2)
  assert meta["chunk"] == 2
  with pytest.raises(runs.RunError, match="available: 2, 3"):
    ckpts.restore(state, chunk=1)
  bigger = {**state, "params": {**state["params"], "w": jnp.zeros((2, 4))}}
  with pytest.raises(runs.RunError, match="does not match.*shape"):
    ckpts.restore(bigger)
  with pytest.raises(runs.RunError, match="does not match"):
    ckpts.restore({**state, "extra": jnp.ones(2)})
  ckpts.close()


def test_configs_round_trip_through_json():
  from sea_jax.envs import env as env_lib
  from sea_jax.sim import model
  from sea_jax.agents import ddpg
  env = env_lib.EnvConfig(task="seed", episode_length=30, arm=model.ArmConfig(
      stiffness=(400.0, 500.0, 600.0), rotor_inertia=((1.0, 1.0, 1.0),) * 3))
  agent = ddpg.DDPGConfig(td3=True, actor_hidden_sizes=(8, 4), stop_success_rate=None)
  for config in (env, agent):
    data = json.loads(json.dumps(runs.to_jsonable(config)))
    assert runs.from_jsonable(type(config), data) == config
  with pytest.raises(runs.RunError, match=r"env.arm: stiffness: got"):
    runs.from_jsonable(env_lib.EnvConfig, {"arm": {"stiffness": [1.0, -2.0, 3.0]}}, "env")
  assert runs.diff_configs({"a": {"b": 1, "c": [1, 2]}}, {"a": {"b": 2, "c": [1, 2]}}) == [
      ("a.b", 1, 2)]


def test_a_checkpoint_of_another_config_is_refused(ddpg_run, tmp_path, capsys):
  run_dir = _copy(ddpg_run, tmp_path)
  config = json.loads((run_dir / "config.json").read_text())
  config["agent"]["actor_hidden_sizes"] = [32]
  (run_dir / "config.json").write_text(json.dumps(config))
  before = _digest(run_dir)
  for argv in (["eval", run_dir], ["train", "--resume", run_dir]):
    code, _, err = _run(argv, capsys)
    assert "does not match this run's training state" in _assert_one_line_error(code, err,
                                                                                 argv[0])
  assert _digest(run_dir) == before


def test_metrics_log_survives_a_torn_last_line(tmp_path):
  runs.append_metrics(tmp_path, {"chunk": 1, "x": np.float32(0.5)})
  runs.append_metrics(tmp_path, {"chunk": 2, "x": float("nan")})
  with open(tmp_path / runs.METRICS_FILE, "a") as f:
    f.write('{"chunk": 3, "x"')  # killed while writing
  assert runs.read_metrics(tmp_path) == [{"chunk": 1, "x": 0.5}, {"chunk": 2, "x": None}]
  runs.truncate_metrics(tmp_path, 1)
  assert runs.read_metrics(tmp_path) == [{"chunk": 1, "x": 0.5}]


def test_a_later_command_in_the_process_reuses_the_setup_and_its_programs(ddpg_run, tmp_path):
  # make_setup keeps the last setups: the same run config gives the same trainer and programs
  # (JAX then runs the compiled programs again without tracing them), with the caller's spec.
  spec = session.load_spec(ddpg_run)
  first = session.make_setup(spec)
  calls = []
  program = first.program("probe", lambda: calls.append(1) or (lambda: 7))
  again = session.make_setup(dataclasses.replace(spec, options={**spec.options,
                                                                "tensorboard": True}))
  assert again.trainer is first.trainer and again.programs is first.programs
  assert again.spec.options["tensorboard"] and again.program("probe", list) is program
  assert calls == [1]
  # Another agent config, another setup.
  other = dataclasses.replace(spec, agent=dataclasses.replace(spec.agent, tau=0.5))
  assert session.make_setup(other).trainer is not first.trainer
  # A file the agent reads (a demonstration) is part of the key: a changed file, a new setup.
  from sea_jax.agents import demo_dpg
  from sea_jax.envs import demonstration
  demo = tmp_path / "demo.npz"
  shutil.copy(demonstration.default_path("reach-payload"), demo)
  demo_spec = session.RunSpec(algo="demo-dpg", env=spec.env,
                              agent=demo_dpg.DemoDPGConfig(num_envs=8, demo=str(demo)),
                              options=dict(session.RUN_OPTIONS))
  a = session.make_setup(demo_spec)
  assert session.make_setup(demo_spec).trainer is a.trainer
  os.utime(demo, ns=(0, 0))
  assert session.make_setup(demo_spec).trainer is not a.trainer
  session.forget_setups()
  assert session.make_setup(spec).trainer is not first.trainer


def test_the_classical_controller_is_shared_by_the_runs_of_an_env():
  # The classical column of eval depends on the task and arm only: runs of other agents or
  # settings on the same env get the same controller, so its programs are traced once.
  from sea_jax.agents import ddpg, ppo
  from sea_jax.app import evaluate
  from sea_jax.envs import env as env_lib
  spec = session.RunSpec(algo="ddpg", env=env_lib.EnvConfig(task="reach", episode_length=20),
                         agent=ddpg.DDPGConfig(), options=dict(session.RUN_OPTIONS))
  first = evaluate._classical(spec)
  other_agent = dataclasses.replace(spec, algo="ppo", agent=ppo.PPOConfig())
  # The training episodes' length and the action mode are not the classical env's.
  other_env = dataclasses.replace(spec, env=dataclasses.replace(
      spec.env, episode_length=7, action_mode="torque"))
  assert evaluate._classical(other_agent) is first and evaluate._classical(other_env) is first
  built = []
  program = first._program("probe", 4, lambda: built.append(1) or (lambda p: p))
  assert evaluate._classical(other_agent)._program("probe", 4, list) is program and built == [1]
  env = first.env(None)
  assert env.episode_length == 500 and env.config.action_mode == "position"
  # Another task, another controller.
  seed = dataclasses.replace(spec, env=dataclasses.replace(spec.env, task="seed"))
  assert evaluate._classical(seed) is not first and evaluate._classical(seed).env(None) is not env


def test_training_evaluations_follow_the_agent_configs_screen():
  # `--<algo>.eval-screen N` screens the evaluations during training; `--eval-episodes` at or
  # below the screen drops it (nothing left to screen for).
  from sea_jax.agents import ppo
  from sea_jax.envs import env as env_lib
  spec = session.RunSpec(algo="ppo", env=env_lib.EnvConfig(task="reach"),
                         agent=ppo.PPOConfig(eval_screen=32), options=dict(session.RUN_OPTIONS))
  assert session.eval_schedule(spec) == (256, evaluation.EVAL_SEED, 32)
  few = dataclasses.replace(spec, options={**spec.options, "eval_episodes": 32})
  assert session.eval_schedule(few) == (32, evaluation.EVAL_SEED, 0)
  odd = dataclasses.replace(spec, options={**spec.options, "eval_episodes": 48})
  assert session.eval_schedule(odd) == (48, evaluation.EVAL_SEED, 0)  # 32 does not divide 48
  more = dataclasses.replace(spec, options={**spec.options, "eval_episodes": 512})
  assert session.eval_schedule(more) == (512, evaluation.EVAL_SEED, 32)
  plain = dataclasses.replace(spec, agent=ppo.PPOConfig())
  assert session.eval_schedule(plain) == (256, evaluation.EVAL_SEED, 0)


@pytest.mark.parametrize("interval, kept", [(3600.0, [0, 1, 4]), (0.0, [1, 2, 3, 4])])
def test_without_checkpoint_every_a_run_checkpoints_with_evaluations_at_most_once_a_minute(
    interval, kept, tmp_path, monkeypatch, capsys):
  # An evaluation after every chunk (4 chunks; the run's start is checkpoint 0): with the interval
  # not yet passed, only the first evaluation's checkpoint and the last chunk's; with every
  # evaluation allowed, one per chunk (the 4 newest kept).
  monkeypatch.setattr(session, "CHECKPOINT_INTERVAL_S", interval)
  argv = [a if a != "2" or DDPG[i - 1] != "--ddpg.eval-every" else "1" for i, a in enumerate(DDPG)]
  code, _, err = _run([*argv, "--runs-dir", tmp_path, "--name", "r", "--keep-checkpoints", 4],
                      capsys)
  assert code == 0, err
  assert sorted(int(p.name) for p in (tmp_path / "r" / runs.CHECKPOINT_DIR).iterdir()
                if p.name.isdigit()) == kept
