"""The pure parts of `benchmarks/time_to_solve.py`: config overrides and the table rows.

(The benchmark itself trains for minutes per run; its figures are in `benchmarks/results/`.)
"""

import importlib.util
import pathlib
import time

import pytest

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "time_to_solve.py"


@pytest.fixture(scope="module")
def tts():
  spec = importlib.util.spec_from_file_location("time_to_solve", _PATH)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_overrides_parse_literals_and_reach_the_config(tts):
  over = tts.parse_overrides(["num_envs=256", "hidden_sizes=(64, 64)", "target_entropy=None",
                              "activation=tanh"])
  assert over == {"num_envs": 256, "hidden_sizes": (64, 64), "target_entropy": None,
                  "activation": "tanh"}
  config = tts.agent_config("sac", "reach", over)
  assert (config.num_envs, config.hidden_sizes, config.activation) == (256, (64, 64), "tanh")
  # As the driver passes them to a worker: JSON lists back to tuples.
  assert tts.agent_config("sac", "reach", {"hidden_sizes": [32]}).hidden_sizes == (32,)
  # DDPG and TD3 start from SEA_SETTINGS, TD3 with its options on.
  td3 = tts.agent_config("td3", "seed", {"noise_std": 0.3})
  assert td3.td3 and td3.action_repeat == 5 and td3.noise_std == 0.3
  # A dotted name reaches a field of a nested config; `ddpg_mdgps` is guided exploration with
  # the trust region around the actor.
  over = tts.parse_overrides(["guided.kl_step=20", "guided.cost.angle_weight=10.0"])
  mdgps = tts.agent_config("ddpg_mdgps", "reach-payload", over)
  assert (mdgps.exploration, mdgps.guided.trust_region) == ("guided", "actor")
  assert mdgps.guided.kl_step == 20 and mdgps.guided.cost.angle_weight == 10.0
  assert mdgps.guided.rollouts == tts.agent_config("ddpg_guided", "reach-payload").guided.rollouts
  # A guided chunk is one episode's decisions: 100 on reach-payload's 5 s, 60 on insert's 3 s.
  assert tts.agent_config("ddpg_guided", "reach-payload").steps_per_chunk == 100
  assert tts.agent_config("demo_dpg_guided", "insert").steps_per_chunk == 60
  assert tts.agent_config("ddpg", "insert").steps_per_chunk == tts.agent_config(
      "ddpg", "reach").steps_per_chunk


def test_seed_trains_the_registered_learners_on_shorter_episodes_without_the_time(tts):
  # PPO, SAC, DDPG and TD3 train `seed` on `base.SHORT_EPISODES` (360 of 700 steps) with the
  # elapsed time unobserved, as `sea-jax train` starts them; the evaluation env keeps 700 steps.
  from sea_jax.agents import base
  from sea_jax.envs import make
  for agent in ("ppo", "sac", "ddpg", "td3"):
    assert tts.agent_config(agent, "seed").episode_length == base.SHORT_EPISODES["seed"] == 360
    assert tts.agent_config(agent, "reach").episode_length is None
    env = tts.env_config(agent, "seed", "fused")
    assert not env.observe_time and make.make_env(env).episode_length == 700
  # `--set` still wins, and the rows measured otherwise keep the full episodes and the time.
  assert tts.agent_config("ddpg", "seed", {"episode_length": 700}).episode_length == 700
  for agent in ("ddpg_guided", "ppo_brax", "demo_dpg", "classical"):
    assert tts.task_defaults(agent, "seed") == ({}, {})
    assert tts.env_config(agent, "seed", "fused").observe_time
  assert tts.agent_config("ddpg_guided", "seed").episode_length is None


def test_ddpg_and_td3_train_seed_with_their_measured_settings_and_nothing_else_does(tts):
  # `registry.ALGOS[...].task_settings`: DDPG's tau 0.02 on `seed` (SEA_SETTINGS' 0.01 elsewhere)
  # and TD3's policy_delay 1 there (2 elsewhere); the two share the module and its settings but
  # not each other's measurements, and the guided rows keep theirs.
  from sea_jax.agents import ddpg
  assert ddpg.SEA_SETTINGS["tau"] == 0.01 and ddpg.DDPGConfig().policy_delay == 2
  seed_ddpg, seed_td3 = tts.agent_config("ddpg", "seed"), tts.agent_config("td3", "seed")
  assert (seed_ddpg.tau, seed_ddpg.policy_delay, seed_ddpg.td3) == (0.02, 2, False)
  assert (seed_td3.tau, seed_td3.policy_delay, seed_td3.actor_delay, seed_td3.td3) == (
      0.01, 1, 1, True)
  assert tts.agent_config("ddpg", "seed", {"tau": 0.005}).tau == 0.005
  assert tts.agent_config("td3", "seed", {"policy_delay": 3}).policy_delay == 3
  for task in ("reach", "reach-payload"):
    assert tts.agent_config("ddpg", task).tau == tts.agent_config("td3", task).tau == 0.01
    assert tts.agent_config("td3", task).actor_delay == 2
  assert tts.agent_config("ddpg_guided", "seed").tau == 0.01
  assert tts.agent_config("td3_guided", "seed").actor_delay == 2


def test_ppo_trains_seed_on_a_quarter_of_its_envs_and_reach_on_all(tts):
  # `registry.ALGOS["ppo"].task_settings` (session 29): 128 envs on `seed` over the torque
  # settings, PPOConfig's 512 on the other tasks; `--set` still wins.
  from sea_jax.agents import ppo
  seed, reach = tts.agent_config("ppo", "seed"), tts.agent_config("ppo", "reach")
  assert (seed.num_envs, reach.num_envs, ppo.PPOConfig().num_envs) == (128, 512, 512)
  assert {k: getattr(seed, k) for k in ppo.TORQUE_SETTINGS} == dict(ppo.TORQUE_SETTINGS)
  assert seed.num_envs % seed.num_minibatches == 0
  assert tts.agent_config("ppo", "seed", {"num_envs": 512}).num_envs == 512
  for agent in ("sac", "ddpg", "td3", "ppo_brax"):
    assert tts.agent_config(agent, "seed").num_envs == tts.agent_config(agent, "reach").num_envs


@pytest.mark.parametrize("items, match", [
    (["num_envs"], "FIELD=VALUE"), (["=3"], "FIELD=VALUE"), (["2x=3"], "FIELD=VALUE")])
def test_malformed_overrides_are_refused(tts, items, match):
  with pytest.raises(ValueError, match=match):
    tts.parse_overrides(items)


def test_unknown_or_bad_fields_name_themselves(tts):
  with pytest.raises(ValueError, match="'bogus'"):
    tts.agent_config("ppo", "reach", {"bogus": 1})
  with pytest.raises(ValueError, match="'guided.bogus'"):
    tts.agent_config("ddpg_guided", "reach-payload", {"guided.bogus": 1})
  with pytest.raises(ValueError, match="'num_envs' is not a dataclass"):
    tts.agent_config("ddpg", "reach", {"num_envs.x": 1})
  with pytest.raises(ValueError, match="num_envs"):
    tts.agent_config("ddpg", "reach", {"num_envs": -1})


def test_env_overrides_reach_the_training_and_evaluation_env_config(tts):
  over = tts.parse_overrides(["observe_time=True", "kp=150.0"], "--env-set")
  config = tts.env_config("ddpg", "seed", "fused", over)
  assert (config.observe_time, config.kp, config.action_mode) == (True, 150.0, "torque")
  # `seed`'s learners train on shorter episodes with the time unobserved; `reach` observes it.
  assert not tts.env_config("ddpg", "seed", "fused").observe_time
  assert tts.env_config("ddpg", "reach", "fused").observe_time
  with pytest.raises(ValueError, match="--env-set: EnvConfig has no field 'bogus'"):
    tts.env_config("ppo", "reach", "fused", {"bogus": 1})
  with pytest.raises(ValueError, match="--env-set: got 'observe_time', expected FIELD=VALUE"):
    tts.parse_overrides(["observe_time"], "--env-set")


def test_driver_rejects_bad_flags_before_any_run(tts, tmp_path, capsys):
  out = tmp_path / "result.json"
  out.write_text("earlier results")
  with pytest.raises(SystemExit) as e:
    tts.main(["--agents", "sac", "--set", "bogus=1", "--out", str(out)])
  assert e.value.code == 2 and "bogus" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    tts.main(["--agents", "a2c", "--out", str(out)])
  with pytest.raises(SystemExit) as e:
    tts.main(["--agents", "ppo", "--env-set", "observe_time=maybe", "--out", str(out)])
  assert e.value.code == 2 and "observe_time: got 'maybe'" in capsys.readouterr().err
  assert out.read_text() == "earlier results"


def test_summary_row_is_the_first_solving_evaluation(tts):
  run = {"agent": "ppo", "task": "reach", "compile_chunk_s": 9.0,
         "mjx_check": {"success_rate": 0.93},
         "curve": [dict(wall_s=20.0, env_steps=100, success_rate=0.5, final_error_median=0.2),
                   dict(wall_s=30.0, env_steps=200, success_rate=0.92, final_error_median=0.03),
                   dict(wall_s=40.0, env_steps=300, success_rate=0.95, final_error_median=0.02)]}
  row = tts.summarize(run)
  assert row["solved"] and row["time_to_solve_s"] == 30.0 and row["env_steps"] == 200
  assert row["episodes"] == 200 / 500  # reach: 500 env steps an episode (TASK_SPEC)
  assert tts.summarize({**run, "env_config": {"episode_length": 50}})["episodes"] == 4
  # A training time limit of the agent's (shorter episodes) counts its own episodes.
  assert tts.summarize({**run, "config": {"episode_length": 100}})["episodes"] == 2
  assert row["best_success_rate"] == 0.95 and row["mjx_check_success_rate"] == 0.93
  unsolved = tts.summarize({**run, "curve": run["curve"][:1]})
  assert not unsolved["solved"] and unsolved["time_to_solve_s"] is None
  assert unsolved["env_steps"] == 100


def test_merge_replaces_only_the_rerun_rows(tts, tmp_path, monkeypatch):
  def fake_run(success):
    def run_one(agent, task, cap, eval_interval, backend, curve_path, overrides, profile,
              cpus=None, eval_screen=0, eval_share=0.0, env_overrides=None):
      return {"agent": agent, "task": task, "status": "ok", "curve": [dict(
          wall_s=10.0, env_steps=1, success_rate=success, final_error_median=0.01)]}
    return run_one

  out = tmp_path / "tts.json"
  monkeypatch.setattr(tts, "run_one", fake_run(0.5))
  assert tts.main(["--agents", "ppo,sac", "--no-classical", "--out", str(out)]) == 0
  import json
  # A table whose machine record was assembled by hand (no loads of its own) still merges and
  # prints: the table's line names the merging call's machine.
  table = json.loads(out.read_text())
  table["machine"] = {"note": "assembled by hand", "cpu_count": 2}
  out.write_text(json.dumps(table))
  monkeypatch.setattr(tts, "run_one", fake_run(1.0))
  assert tts.main(["--agents", "sac", "--tasks", "seed", "--no-classical", "--merge",
                   "--out", str(out)]) == 0
  merged = json.loads(out.read_text())["machine"]
  assert merged["note"] == "assembled by hand" and "load_at_start" in merged["merged"][0]
  rows = {(r["agent"], r["task"]): r["solved"] for r in json.loads(out.read_text())["rows"]}
  assert rows == {("ppo", "seed"): False, ("ppo", "reach"): False, ("sac", "seed"): True,
                  ("sac", "reach"): False}
  # Rows measured differently are not merged, and the file stays as it was.
  before = out.read_text()
  with pytest.raises(SystemExit):
    tts.main(["--agents", "sac", "--cap", "60", "--merge", "--out", str(out)])
  with pytest.raises(SystemExit):  # another evaluation schedule
    tts.main(["--agents", "sac", "--eval-screen", "0", "--merge", "--out", str(out)])
  assert out.read_text() == before
  assert json.loads(before)["eval_screen"] == tts.EVAL_SCREEN


def test_only_a_whole_evaluation_solves_and_is_the_best(tts):
  # A screened-out evaluation (32 episodes) is in the curve but never the solving point, nor
  # the best where whole evaluations exist.
  curve = [dict(wall_s=5.0, env_steps=10, episodes=32, success_rate=0.72, final_error_median=0.1),
           dict(wall_s=7.0, env_steps=20, episodes=256, success_rate=0.70, final_error_median=0.1),
           dict(wall_s=9.0, env_steps=30, episodes=32, success_rate=0.70, final_error_median=0.1),
           dict(wall_s=11.0, env_steps=40, episodes=256, success_rate=0.93,
                final_error_median=0.02)]
  row = tts.summarize({"agent": "ppo", "task": "reach", "curve": curve[:3]})
  assert not row["solved"] and row["best_success_rate"] == 0.70 and row["whole_evaluations"] == 1
  row = tts.summarize({"agent": "ppo", "task": "reach", "curve": curve})
  assert row["solved"] and row["time_to_solve_s"] == 11.0 and row["env_steps"] == 40
  assert row["evaluations"] == 4 and row["whole_evaluations"] == 2
  # A curve from before the screen (no `episodes`): every point is a whole evaluation.
  old = [{k: v for k, v in p.items() if k != "episodes"} for p in curve]
  assert tts.summarize({"agent": "ppo", "task": "reach", "curve": old})["time_to_solve_s"] == 11.0


def test_seeds_run_one_process_each_and_the_row_is_their_median_and_range(tts, tmp_path,
                                                                           monkeypatch):
  times = {0: 30.0, 1: 50.0, 2: None}  # seed 2 never solves
  seen, envs = [], []

  def run_one(agent, task, cap, eval_interval, backend, curve_path, overrides, profile,
              cpus=None, eval_screen=0, eval_share=0.0, env_overrides=None):
    seen.append((agent, overrides.get("seed")))
    envs.append(env_overrides)
    t = times[overrides["seed"]] if agent != "classical" else 1.0
    curve = [dict(wall_s=t or 60.0, env_steps=int(10 * (t or 60)), success_rate=0.95 if t else
                  0.5, final_error_median=0.01 if t else 0.2)]
    return {"agent": agent, "task": task, "status": "ok", "curve": curve}

  monkeypatch.setattr(tts, "run_one", run_one)
  out = tmp_path / "tts.json"
  assert tts.main(["--agents", "ppo", "--tasks", "reach", "--out", str(out)]) == 0
  assert seen == [("classical", None), ("ppo", 0), ("ppo", 1), ("ppo", 2)]
  import json
  result = json.loads(out.read_text())
  ppo = next(r for r in result["rows"] if r["agent"] == "ppo")
  assert ppo["seeds"] == [0, 1, 2] and ppo["solved_seeds"] == 2 and ppo["solved"]
  assert ppo["time_to_solve_s"] == 50.0  # median of 30, 50 and "slower than both"
  assert ppo["time_to_solve_s_range"] == [30.0, None]  # one seed did not solve
  assert ppo["env_steps"] == 500 and ppo["env_steps_range"] == [300, 600]
  assert [r["seed"] for r in result["seed_rows"] if r["agent"] == "ppo"] == [0, 1, 2]
  assert envs == [{}] * 4
  # --env-set reaches every run's envs and its record.
  envs.clear()
  assert tts.main(["--agents", "ppo", "--tasks", "seed", "--seeds", "0", "--no-classical",
                   "--env-set", "observe_time=False", "--out", str(out)]) == 0
  assert envs == [{"observe_time": False}]
  assert json.loads(out.read_text())["runs"][0]["env_overrides"] == {"observe_time": False}
  # Seeds are validated before any run; a seed in --set is refused (it is --seeds).
  seen.clear()
  for bad in (["--seeds", "0,x"], ["--seeds", "1,1"], ["--seeds", "-1"], ["--set", "seed=3"]):
    with pytest.raises(SystemExit) as e:
      tts.main(["--agents", "ppo", "--out", str(out), *bad])
    assert e.value.code == 2
  assert seen == []


def test_a_majority_of_unsolved_seeds_leaves_no_median_time(tts):
  rows = [dict(agent="sac", task="seed", seed=s, solved=s == 0, time_to_solve_s=40.0 if s == 0
               else None, env_steps=100, best_success_rate=0.9 if s == 0 else 0.4,
               final_error_median=0.02, compile_chunk_s=5.0, mjx_check_success_rate=None,
               evaluations=3, status="ok") for s in range(3)]
  (row,) = tts.aggregate(rows)
  assert row["solved_seeds"] == 1 and not row["solved"] and row["time_to_solve_s"] is None
  assert row["best_success_rate"] == 0.4 and row["best_success_rate_range"] == [0.4, 0.9]
  assert row["mjx_check_success_rate"] is None


def test_profile_asks_each_run_for_its_breakdown_and_prints_the_table(tts, tmp_path,
                                                                      monkeypatch, capsys):
  asked = []
  breakdown = {"chunk_s": 1.0, "host_s": 0.1, "compile_chunk_s": 5.0, "compile_eval_s": 2.0,
               "eval_s": 0.5, "env_steps_per_chunk": 1000,
               "seconds": {"env": 0.7, "policy": 0.05, "update": 0.1, "replay": 0.05,
                           "other": 0.1, "host": 0.1, "evaluation": 0.5}}

  def run_one(agent, task, cap, eval_interval, backend, curve_path, overrides, profile,
              cpus=None, eval_screen=0, eval_share=0.0, env_overrides=None):
    asked.append(profile)
    return {"agent": agent, "task": task, "status": "ok", "breakdown": breakdown, "curve": [
        dict(wall_s=10.0, env_steps=1, success_rate=1.0, final_error_median=0.01)]}

  monkeypatch.setattr(tts, "run_one", run_one)
  out = tmp_path / "tts.json"
  assert tts.main(["--agents", "ddpg", "--tasks", "seed", "--seeds", "0", "--no-classical",
                   "--profile", "--out", str(out)]) == 0
  assert asked == [True]
  table = capsys.readouterr().out.split("Time per chunk by piece")[1]
  (line,) = [l for l in table.splitlines() if l.startswith("ddpg seed 0")]
  assert line.endswith("env")  # the bottleneck: 0.7 s of the chunk's 1.1 s


def test_xla_flags_runs_each_flag_set_in_its_own_process_and_reports_failures(tmp_path,
                                                                             monkeypatch,
                                                                             capsys):
  import json
  import subprocess
  spec = importlib.util.spec_from_file_location("xla_flags", _PATH.parent / "xla_flags.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  seen = []

  def run(cmd, env, capture_output, text):
    seen.append(env["XLA_FLAGS"])
    if "bogus" in env["XLA_FLAGS"]:
      return subprocess.CompletedProcess(cmd, 1, "", "F0000 Unknown flag: --bogus")
    row = {"agent": "ppo", "task": "reach", "compile_s": 8.0, "chunk_s": 1.5,
           "chunk_times_s": [1.6, 1.5], "env_steps_per_s": 2e5, "env_steps_per_chunk": 300000,
           "xla_profile": {"wall_s": 6.0, "cpu_s": 10.2, "codegen_tasks": 431}}
    return subprocess.CompletedProcess(cmd, 0, "log line\n" + json.dumps(row) + "\n", "")

  monkeypatch.setattr(module.subprocess, "run", run)
  out = tmp_path / "flags.json"
  assert module.main(["--agents", "ppo", "--flags", "", "--flags=--bogus=1",
                      "--out", str(out)]) == 0
  assert seen == ["", "--bogus=1"]
  rows = json.loads(out.read_text())["rows"]
  assert rows[0]["flags"] == "" and rows[0]["compile_s"] == 8.0
  assert rows[1]["error"] == ["F0000 Unknown flag: --bogus"]
  table = capsys.readouterr().out
  assert "(defaults)" in table and "failed" in table
  (line,) = [l for l in table.splitlines() if l.endswith("(defaults)")]
  assert line.split()[2:6] == ["8.0", "6.0", "1.70", "431"]  # compile, XLA, cores, tasks


def test_insert_runs_on_mjx_and_its_rows_carry_the_peak_contact_force(tts, tmp_path, monkeypatch,
                                                                      capsys):
  # The contact task always runs on MJX (the fused backend refuses contacts), in position mode.
  config = tts.env_config("ppo", "insert", "fused")
  assert (config.task, config.backend, config.action_mode) == ("insert", "mjx", "position")
  assert tts.env_config("ppo", "reach", "fused").backend == "fused"
  # A contact task's evaluation adds its forces to the curve's point; the others do not.
  metrics = {f"eval/{k}": 1.0 for k in ("success_rate", "final_error_median", "final_error_p90",
                                         "final_speed_median", "return_mean",
                                         "action_saturation")}
  assert set(tts.score(metrics)).isdisjoint(tts.CONTACT_KEYS)
  point = tts.score({**metrics, "eval/peak_contact_force_median": 12.0,
                     "eval/peak_contact_force_max": 30.0})
  assert (point["peak_contact_force_median"], point["peak_contact_force_max"]) == (12.0, 30.0)
  # Two runs at a time, each pinned to its own core; the row's force is the last evaluation's.
  seen = []

  def run_one(agent, task, cap, eval_interval, backend, curve_path, overrides, profile,
              cpus=None, eval_screen=0, eval_share=0.0, env_overrides=None):
    seen.append((overrides["seed"], frozenset(cpus)))
    time.sleep(0.3)  # long enough for the runs to overlap, so both cores are in use
    curve = [dict(wall_s=w, env_steps=100 * w, success_rate=0.1 * w,
                  final_error_median=0.05, peak_contact_force_median=10.0 + w + overrides["seed"],
                  peak_contact_force_max=40.0 + w) for w in (1, 2)]
    return {"agent": agent, "task": task, "status": "ok", "curve": curve}

  monkeypatch.setattr(tts, "run_one", run_one)
  out = tmp_path / "insert.json"
  assert tts.main(["--agents", "ppo", "--tasks", "insert", "--no-classical", "--parallel", "2",
                   "--out", str(out)]) == 0
  assert sorted(s for s, _ in seen) == [0, 1, 2]
  assert all(len(c) == 1 for _, c in seen) and len({c for _, c in seen}) == 2
  import json
  (row,) = json.loads(out.read_text())["rows"]
  assert row["peak_contact_force_median"] == 13.0  # median of 12, 13, 14 (the last points)
  assert row["peak_contact_force_median_range"] == [12.0, 14.0]
  assert row["peak_contact_force_max"] == 42.0
  assert "peak force N" in capsys.readouterr().out
  # A --parallel beyond the cores this process may use is refused before any run.
  seen.clear()
  with pytest.raises(SystemExit) as e:
    tts.main(["--agents", "ppo", "--tasks", "insert", "--parallel", "99", "--out", str(out)])
  assert e.value.code == 2 and seen == []


def test_evaluations_wait_longer_after_a_long_one(tts):
  # At most a tenth of the time in evaluations: a screen (0.11 s) every 2 s, a whole
  # evaluation (0.49 s) only after 4.4 s of training.
  assert tts.eval_wait(2.0, 0.1, 0.11) == 2.0
  assert tts.eval_wait(2.0, 0.1, 0.49) == pytest.approx(4.41)
  assert tts.eval_wait(5.0, 0.0, 3.0) == 5.0  # share 0: the fixed interval
  with pytest.raises(SystemExit):
    tts.main(["--eval-share", "1", "--agents", "ppo"])
