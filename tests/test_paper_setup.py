"""The reproduction study's pieces: the paper's training setup, its causes, the saturation
measure, and `benchmarks/seed_paper.py`'s driver (its runs train for minutes; the figures are in
`benchmarks/results/seed_paper.json`)."""

import dataclasses
import importlib.util
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import pytest

from sea_jax.agents import ddpg, loop, paper, ppo
from sea_jax.envs import env as env_lib
from sea_jax.envs import evaluation
from sea_jax.sim import model

_BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def _changed(a, b) -> set[str]:
  return {f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)}


def test_the_paper_setup_is_the_papers():
  env_config, config = paper.setup("ddpg")
  assert (env_config.task, env_config.action_mode, env_config.reward) == ("seed", "torque", "paper")
  assert env_config.arm == model.pybullet_defect()
  assert env_config.arm.velocity_clamp == model.PYBULLET_VELOCITY_CLAMP
  assert isinstance(config, ddpg.DDPGConfig) and not config.td3
  assert (config.num_envs, config.action_repeat, config.normalize_observations,
          config.exploration_noise, config.grad_updates_per_step) == (1, 1, False, "ou", 1)
  _, config = paper.setup("ppo")
  assert isinstance(config, ppo.PPOConfig)
  assert (config.objective, config.num_envs, config.action_repeat,
          config.normalize_observations, config.num_minibatches) == (
              "kl_penalty", 1, 1, False, 1)


@pytest.mark.parametrize("algo", paper.ALGOS)
def test_each_cause_switches_only_its_own_fields(algo):
  env0, agent0 = paper.setup(algo)
  expected = {
      "real_rotors": ({"arm"}, set()),
      "shaped_reward": ({"reward"}, set()),
      "parallel_envs": (set(), {"num_envs", "grad_updates_per_step"} if algo == "ddpg" else
                        {"num_envs", "unroll_length", "num_minibatches",
                         "iterations_per_chunk"}),
      "action_repeat": (set(), {"action_repeat"}),
      "obs_normalization": (set(), {"normalize_observations"}),
  }
  assert set(expected) == set(paper.CAUSES)
  for cause, (env_fields, agent_fields) in expected.items():
    env1, agent1 = paper.setup(algo, (cause,))
    assert _changed(env1, env0) == env_fields, cause
    assert _changed(agent1, agent0) == agent_fields, cause
  # All causes switched: the real arm with the bounded reward, and for DDPG the project's own
  # settings (ddpg.SEA_SETTINGS) except the paper's OU noise, which every row keeps, and the step
  # sizes the study was measured with.
  env_all, agent_all = paper.setup(algo, paper.CAUSES)
  assert env_all == env_lib.EnvConfig(task="seed", action_mode="torque")
  if algo == "ddpg":
    assert agent_all == ddpg.DDPGConfig(**{**ddpg.SEA_SETTINGS, "exploration_noise": "ou",
                                           "actor_learning_rate": 1e-3,
                                           "critic_learning_rate": 1e-3})
  else:
    assert (agent_all.num_envs, agent_all.action_repeat, agent_all.objective) == (
        512, 5, "kl_penalty")
  # Overrides come last; a cause's description names what it changes.
  assert paper.setup(algo, seed=3)[1].seed == 3
  assert set(paper.describe(algo, ("real_rotors",))["env"]) == {"arm"}


def test_bad_names_are_refused_with_the_allowed_ones():
  with pytest.raises(ValueError, match=r"causes: got 'rotors'.*real_rotors"):
    paper.setup("ddpg", ("rotors",))
  with pytest.raises(ValueError, match=r"algo: got 'sac'.*'ddpg', 'ppo'"):
    paper.setup("sac")


def test_action_saturation_counts_the_components_at_the_limit():
  env = env_lib.SeaEnv(env_lib.EnvConfig(task="seed", action_mode="torque", backend="fused",
                                         episode_length=4))

  @jax.jit
  def run(action):  # one compile for every action below
    result = evaluation.evaluate(env, lambda state, rng: action, num_episodes=2)
    return result.action_saturation, loop.evaluation_metrics(result)["eval/action_saturation"]

  def saturation(action):
    per_episode, metric = run(jnp.asarray(action, jnp.float32))
    assert float(metric) == pytest.approx(float(jnp.mean(per_episode)))
    return per_episode

  assert saturation([0.0, 0.0, 0.0]).tolist() == [0.0, 0.0]
  assert saturation([1.0, -1.0, 0.995]).tolist() == [1.0, 1.0]  # >= SATURATED counts
  assert saturation([2.0, 0.5, 0.98]) == pytest.approx([1 / 3, 1 / 3])  # clipped to 1 counts


@pytest.fixture(scope="module")
def study():
  sys.path.insert(0, str(_BENCH))
  spec = importlib.util.spec_from_file_location("seed_paper", _BENCH / "seed_paper.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_the_study_rows_are_the_paper_each_cause_and_all(study):
  assert study.CAUSES == paper.CAUSES
  assert list(study.ROWS) == ["paper", *paper.CAUSES, "all"]
  assert study.ROWS["paper"] == () and study.ROWS["all"] == paper.CAUSES


def _run(agent, row, seed, solved_at=None, saturation=0.9):
  curve = [dict(wall_s=10.0 * (i + 1), env_steps=1000 * (i + 1),
                success_rate=0.95 if solved_at == i else 0.1 * i, final_error_median=1.0 - 0.1 * i,
                action_saturation=saturation - 0.1 * i) for i in range(3)]
  return {"agent": agent, "task": row, "seed": seed, "status": "ok", "curve": curve,
          "env_config": {"task": "seed"}}


def test_a_row_is_its_seeds_median_with_the_saturation_where_it_stopped(study, capsys):
  runs = [_run("ddpg", "paper", s, saturation=0.9 + 0.01 * s) for s in range(3)]
  runs += [_run("ppo", "all", s, solved_at=1) for s in range(3)]
  rows = study.aggregate([{**study.summarize(r), "seed": r["seed"]} for r in runs])
  by = {(r["agent"], r["task"]): r for r in rows}
  paper_row, all_row = by[("ddpg", "paper")], by[("ppo", "all")]
  assert paper_row["solved_seeds"] == 0 and paper_row["time_to_solve_s"] is None
  # Unsolved: the saturation (and env steps) of the last evaluation, the median over seeds.
  assert paper_row["action_saturation"] == pytest.approx(0.71)
  assert paper_row["action_saturation_range"] == pytest.approx([0.70, 0.72])
  assert paper_row["action_saturation_peak"] == pytest.approx(0.91)  # the first evaluation's
  assert all_row["solved_seeds"] == 3 and all_row["time_to_solve_s"] == 20.0
  assert all_row["action_saturation"] == pytest.approx(0.8)  # at the solving evaluation
  assert all_row["episodes"] == pytest.approx(2000 / 700)  # `seed`'s 700 steps per episode
  study.print_table(rows, 150.0)
  out = capsys.readouterr().out
  assert "| DDPG | paper | 0/3 | - |" in out and "| PPO | all | 3/3 | 20.0 s |" in out
  assert "71.0% [70.0-72.0] (91.0% [90.0-92.0])" in out


@pytest.mark.parametrize("argv, match", [
    (["--agents", "sac"], "--agents: got 'sac'"),
    (["--rows", "paper,rotors"], "--rows: got 'rotors'"),
    (["--seeds", "0,0"], "--seeds: got '0,0'"),
    (["--cap", "0"], "--cap: got 0.0"),
])
def test_the_driver_refuses_bad_flags_before_any_run(study, tmp_path, capsys, argv, match):
  out = tmp_path / "study.json"
  with pytest.raises(SystemExit) as e:
    study.main([*argv, "--out", str(out)])
  assert e.value.code == 2
  assert match in capsys.readouterr().err
  assert not out.exists()


def test_the_driver_runs_every_job_seed_by_seed_and_writes_the_table(study, tmp_path,
                                                                     monkeypatch):
  seen = []

  def run_one(agent, task, cap, eval_interval, backend, curve_path, overrides, profile=False,
              script=None, cpus=None, cache_dir=None):
    seen.append((agent, task, overrides["seed"], cache_dir is not None))
    return _run(agent, task, overrides["seed"], solved_at=0 if task == "all" else None)

  monkeypatch.setattr(study.time_to_solve, "run_one", run_one)
  out = tmp_path / "study.json"
  assert study.main(["--agents", "ddpg", "--rows", "paper,all", "--seeds", "0,1",
                     "--parallel", "1", "--out", str(out)]) == 0
  assert seen == [("ddpg", "paper", 0, True), ("ddpg", "all", 0, True),
                  ("ddpg", "paper", 1, True), ("ddpg", "all", 1, True)]
  result = json.loads(out.read_text())
  assert [(r["agent"], r["task"], r["solved_seeds"]) for r in result["rows"]] == [
      ("ddpg", "paper", 0), ("ddpg", "all", 2)]
  assert result["rows_causes"]["all"] == list(paper.CAUSES)


def test_the_cli_preset_starts_from_the_papers_setup(capsys):
  from sea_jax.app import cli
  argv = ["--algo", "ddpg", "--preset", "paper", "--ddpg.seed", "3", "--env.substeps", "5"]
  args = cli._parse(cli._train_args_class("ddpg", "paper"), argv, "sea-jax train")
  spec = cli._spec_from_args(args)
  env_config, config = paper.setup("ddpg", seed=3, stop_success_rate=evaluation.SOLVE_RATE,
                                  eval_screen=evaluation.SCREEN_EPISODES)
  assert spec.env == dataclasses.replace(env_config, substeps=5)  # other flags change it further
  assert spec.agent == config
  # The plain defaults are untouched by the preset's existence.
  plain = cli._spec_from_args(cli._parse(cli._train_args_class("ddpg"), ["--algo", "ddpg"],
                                         "sea-jax train"))
  assert plain.env.arm == model.ArmConfig() and plain.agent.num_envs == 128
  for argv, match in ((["--algo", "sac", "--preset", "paper"], "--preset paper: got --algo sac"),
                      (["--preset", "pybullet"], "pybullet")):
    capsys.readouterr()
    assert cli.main(["train", *argv]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1, err
