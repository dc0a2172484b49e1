"""Populations (`sea_jax.agents.population`): many runs of one agent in one compiled program."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import workers
from sea_jax.agents import loop, population, ppo
from sea_jax.envs import env as env_lib
from sea_jax.sim import model

TINY_PPO = dict(num_envs=8, action_repeat=1, unroll_length=4, num_minibatches=2,
                num_updates_per_batch=2, iterations_per_chunk=2, policy_hidden_sizes=(16,),
                value_hidden_sizes=(16,), eval_episodes=4, num_timesteps=128, eval_every=1)


def cheap_env(**overrides) -> env_lib.SeaEnv:
  """`reach`, position mode, fused backend, 10 ms physics steps, one per control step."""
  return env_lib.SeaEnv(env_lib.EnvConfig(arm=model.ArmConfig(timestep=0.01), substeps=1,
                                          backend="fused", episode_length=20, **overrides))


def _max_difference(a, b) -> float:
  return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
             if np.size(x) else 0.0 for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


SWEEP = {"entropy_cost": (0.05, 1e-3)}
"""Members (seed 2, 0.05), (seed 5, 0.05), (seed 2, 1e-3), (seed 5, 1e-3): member 1 is the run
alone (seed 5 with entropy_cost 0.05), member 3 the same seed with the config's 1e-3."""


@pytest.fixture(scope="module")
def runs():
  """Seed 5 alone with entropy_cost 0.05, and a population of seeds (2, 5) times entropy costs
  (0.05, 1e-3) from the config's 1e-3, through the same host loop."""
  env = cheap_env()
  trainer = ppo.make_trainer(ppo.PPOConfig(**TINY_PPO, seed=5, entropy_cost=0.05), env)
  alone, alone_metrics = loop.run_chunks(trainer)
  pop = population.make_population(ppo.make_trainer(ppo.PPOConfig(**TINY_PPO, seed=5), env),
                                   (2, 5), SWEEP)
  together, pop_metrics = loop.run_chunks(pop)
  return trainer, pop, alone, alone_metrics, together, pop_metrics


def test_a_member_is_the_run_alone_up_to_float32_rounding(runs):
  trainer, pop, alone, alone_metrics, together, pop_metrics = runs
  # The same number of chunks and env steps (the loop counts a stacked state's first member).
  assert pop.env_steps(together) == trainer.env_steps(alone) == 128
  assert pop_metrics["train/env_steps"] == alone_metrics["train/env_steps"]
  # Every leaf of member 1 (seed 5) equals the run alone's to float32 rounding; integer leaves
  # (counters, keys) exactly.
  mine = population.member(together, 1)
  for x, y in zip(jax.tree.leaves(alone), jax.tree.leaves(mine)):
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype
    if np.issubdtype(x.dtype, np.integer) or x.dtype == bool:
      np.testing.assert_array_equal(x, y)
    else:
      np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-5)
  with pytest.raises(ValueError, match="seeds"):  # checked before anything is built
    population.make_population(trainer, (1, 1))
  # Member 0 (seed 2) is another run, not a copy; member 3 (seed 5, the config's entropy cost)
  # too: the swept setting is what the members differ in.
  assert _max_difference(population.member(together, 0), alone) > 1e-2
  assert _max_difference(population.member(together, 3), alone) > 1e-3
  assert [float(population.member(together, i).hparams["entropy_cost"]) for i in range(4)] == [
      pytest.approx(v) for v in (0.05, 0.05, 1e-3, 1e-3)]
  # Its metrics under member/1/..., the medians under the plain names.
  mine = population.member_metrics(pop_metrics, 1)
  # The losses to float32 rounding; the evaluation to 1%: it is a closed loop of 500 control
  # steps of an unstable arm from parameters that agree to float32 rounding, which it amplifies
  # (the median final error moved 0.1% when the env step's arithmetic was reordered).
  for name, rel in (("train/policy_loss", 1e-3), ("train/entropy_loss", 1e-3),
                    ("eval/episode_reward", 1e-2), ("eval/final_error_median", 1e-2)):
    assert mine[name] == pytest.approx(alone_metrics[name], rel=rel, abs=1e-5), name
  members = [population.member_metrics(pop_metrics, i) for i in range(4)]
  assert pop_metrics["eval/final_error_median"] == pytest.approx(
      np.median([m["eval/final_error_median"] for m in members]), rel=1e-6)
  best = int(pop_metrics["population/best_member"])
  assert best in range(4)
  assert members[best]["eval/success_rate"] == max(m["eval/success_rate"] for m in members)


@pytest.fixture(scope="module")
def sequential():
  """The population of `runs` with its members one after another in the program."""
  pop = population.make_population(ppo.make_trainer(ppo.PPOConfig(**TINY_PPO, seed=5),
                                                     cheap_env()), (2, 5), SWEEP,
                                   batching="sequential")
  together, metrics = loop.run_chunks(pop)
  return pop, together, metrics


def test_a_sequential_member_is_bitwise_the_run_alone(runs, sequential):
  trainer, _, alone, alone_metrics, vmapped, _ = runs
  pop, together, pop_metrics = sequential
  assert pop.env_steps(together) == trainer.env_steps(alone) == 128
  # Every leaf of member 1 (seed 5, entropy cost 0.05) is the run alone's, bit for bit, floats
  # included; and so is every metric of its training and evaluation.
  mine = population.member(together, 1)
  leaves = list(zip(jax.tree.leaves(alone), jax.tree.leaves(mine)))
  assert len(leaves) == len(jax.tree.leaves(alone)) > 50
  for x, y in leaves:
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype
    np.testing.assert_array_equal(y, x)
  metrics = population.member_metrics(pop_metrics, 1)
  shared = [k for k in alone_metrics if k.startswith(("train/", "eval/")) and k in metrics]
  assert {"train/policy_loss", "eval/episode_reward", "eval/final_error_median"} <= set(shared)
  assert {k: metrics[k] for k in shared} == {k: alone_metrics[k] for k in shared}
  # The other members are the vmapped population's, to float32 rounding (the same runs), and
  # differ from member 1 (seed 2; seed 5 with the config's entropy cost).
  for i in range(4):
    a, b = population.member(together, i), population.member(vmapped, i)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
      np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-5)
  assert _max_difference(population.member(together, 0), alone) > 1e-2
  assert _max_difference(population.member(together, 3), alone) > 1e-3
  with pytest.raises(ValueError, match=r"^batching: got 'map', allowed \('vmap', 'sequential'\)$"):
    population.make_population(trainer, (0, 1), batching="map")


def test_member_policies_act_as_the_run_alone(runs):
  trainer, pop, alone, _, together, _ = runs
  params = pop.policy_params(together)
  assert {np.shape(x)[0] for x in jax.tree.leaves(params)} == {4}
  obs = np.linspace(-1, 1, 3 * 22, dtype=np.float32).reshape(3, 22)
  a_alone, _ = trainer.make_policy(trainer.policy_params(alone))(obs, jax.random.PRNGKey(0))
  a_member, _ = pop.make_policy(population.member(params, 1))(obs, jax.random.PRNGKey(0))
  np.testing.assert_allclose(a_member, a_alone, rtol=1e-4, atol=1e-5)


def test_set_hyperparams_replaces_the_learning_rate_and_loss_weights_of_a_state(runs):
  _, _, alone, _, _, _ = runs
  changed = ppo.set_hyperparams(alone, {"learning_rate": 0.5, "discounting": 0.9})
  lr = lambda ts: float(ppo._adam_state(ts.opt_state).hyperparams["learning_rate"])
  assert lr(changed) == 0.5 and float(changed.hparams["discounting"]) == pytest.approx(0.9)
  assert lr(alone) != 0.5 and float(alone.hparams["discounting"]) == pytest.approx(0.8)  # kept
  assert float(changed.hparams["entropy_cost"]) == pytest.approx(0.05)  # the others as they were
  with pytest.raises(ValueError, match=r"hyperparameters: got \['tau'\], PPO's are"):
    ppo.set_hyperparams(alone, {"tau": 0.1})


def test_summaries_and_the_best_member():
  stacked = {"eval/success_rate": np.array([0.5, 0.9, 0.9], np.float32),
             "eval/final_error_median": np.array([0.01, 0.03, 0.02], np.float32)}
  out = population.evaluation_summary(stacked)
  assert float(out["eval/success_rate"]) == pytest.approx(0.9)  # the median
  assert float(out["member/0/eval/success_rate"]) == 0.5
  assert int(out["population/best_member"]) == 2  # best success, then the lower error
  assert int(out["population/solved_members"]) == 2
  assert population.member_metrics({"member/1/a": 1.0, "member/11/a": 2.0, "a": 3.0}, 1) == {
      "a": 1.0}


@pytest.mark.parametrize("batching", population.BATCHINGS)
def test_a_screened_evaluation_screens_each_member_on_its_own(monkeypatch, batching):
  # The episodes are stood in for (no physics): episode i of the evaluation seed succeeds where
  # i < p, p a member's parameter (carried into the stand-in as its env), with final error
  # 1 + i. A member with p = 8 passes the screen of 4 episodes and reports all 8; one with p = 1
  # (1 of 4) is screened out and reports its first 4. In one program, vmapped (where the
  # screen's `while_loop` runs as long as any member goes on) or sequential, each member's
  # metrics are its own evaluation's alone.
  from sea_jax.envs import evaluation
  keys = evaluation.evaluation_keys(8)

  def episodes(p, policy, episode_keys):
    index = jnp.argmax(jnp.all(episode_keys[:, None] == keys[None], axis=-1), axis=1)
    f = index.astype(jnp.float32)
    return evaluation.EvalResult(success=f < p, final_error=1 + f, final_speed=0 * f,
                                 episode_return=f, peak_torque=f, blowups=0 * f,
                                 action_saturation=0 * f)

  monkeypatch.setattr(evaluation, "evaluate_keys", episodes)
  evaluate = loop.task_spec_evaluation(
      None, lambda params, deterministic=True: None, 8, evaluation.EVAL_SEED,
      policy_env=lambda env, params: params, screen=4, target=0.9)
  params = jnp.asarray([8.0, 1.0, 6.0])
  members = population.members_evaluation(evaluate, batching)
  out = {k: float(v) for k, v in jax.jit(members)(params).items()}
  for i, p in enumerate(params):
    alone = {k: float(v) for k, v in jax.jit(evaluate)(p).items()}
    assert population.member_metrics(out, i) == pytest.approx(alone), i
  assert [out[f"member/{i}/eval/episodes"] for i in range(3)] == [8.0, 4.0, 8.0]
  assert [out[f"member/{i}/eval/screened_out"] for i in range(3)] == [0.0, 1.0, 0.0]
  assert [out[f"member/{i}/eval/success_rate"] for i in range(3)] == [1.0, 0.25, 0.75]
  assert [out[f"member/{i}/eval/final_error_median"] for i in range(3)] == [4.5, 2.5, 4.5]
  assert out["population/best_member"] == 0.0 and out["population/solved_members"] == 1.0


def test_the_member_grid_is_every_setting_with_every_seed():
  grid = population.member_grid((3, 4), {"learning_rate": (1e-3, 1e-2), "entropy_cost": (0.0,)})
  assert [(m.seed, m.hyperparams) for m in grid] == [
      (3, {"learning_rate": 1e-3, "entropy_cost": 0.0}),
      (4, {"learning_rate": 1e-3, "entropy_cost": 0.0}),
      (3, {"learning_rate": 1e-2, "entropy_cost": 0.0}),
      (4, {"learning_rate": 1e-2, "entropy_cost": 0.0})]
  assert grid[2].describe() == "seed 3, learning_rate=0.01, entropy_cost=0"
  assert [m.seed for m in population.member_grid((7, 8))] == [7, 8]  # no sweep: the seeds
  assert [m.seed for m in population.member_grid(range(3))] == [0, 1, 2]  # README's range(8)


@pytest.mark.parametrize("sweep, message", [
    ({"tau": (0.1,)}, r"^sweep: got field 'tau', sweepable: learning_rate, entropy_cost"),
    ({"entropy_cost": ()}, r"^sweep: entropy_cost: got \(\), expected distinct finite"),
    ({"entropy_cost": (0.1, 0.1)}, r"^sweep: entropy_cost: got \(0.1, 0.1\), expected distinct"),
    ({"entropy_cost": (float("nan"),)}, r"^sweep: entropy_cost: got \(nan,\), expected"),
    ({"entropy_cost": ("x",)}, r"^sweep: entropy_cost: got \('x',\), expected"),
    ({"discounting": (0.9, 1.5)}, r"^sweep: discounting: got 1.5, must be a finite number in"),
])
def test_bad_sweeps_are_refused_in_one_line(sweep, message):
  trainer = ppo.make_trainer(ppo.PPOConfig(**TINY_PPO), cheap_env())  # nothing compiled
  with pytest.raises(ValueError, match=message):
    population.make_population(trainer, (0,), sweep)


@pytest.mark.parametrize("seeds", [(), (1, 1), (-1,), (0.5,), "01", (True,), None])
def test_bad_seeds_are_refused_in_one_line(seeds):
  with pytest.raises(ValueError, match=r"^seeds: got .*distinct integers >= 0"):
    population.check_seeds(seeds)
  assert population.check_seeds([3, np.int64(1)]) == (3, 1)


# --------------------------------------------------------------------------------------------
# `sea-jax train --seeds N`, its resume, and eval of a member.
# --------------------------------------------------------------------------------------------

# 4 chunks of 2 iterations x 4 envs x 5 steps = 160 env steps; evaluations after chunks 2, 4.
CLI_PPO = ["train", "--algo", "ppo", "--task", "seed", "--env.backend", "fused",
           "--env.episode-length", "10", "--ppo.num-timesteps", "160", "--ppo.num-envs", "4",
           "--ppo.num-minibatches", "2", "--ppo.unroll-length", "5",
           "--ppo.iterations-per-chunk", "2", "--ppo.action-repeat", "1",
           "--ppo.policy-hidden-sizes", "8", "--ppo.value-hidden-sizes", "8",
           "--ppo.eval-every", "2", "--eval-episodes", "4", "--seeds", "2", "--ppo.seed", "4",
           "--sweep", "entropy_cost=1e-3,0.02"]


_cli = workers.run_cli  # `cli.main(argv)` in-process: `(exit code, stdout, stderr)`


def _rows(run_dir):
  from sea_jax.app import runs
  return [{k: v for k, v in row.items() if not k.startswith("time/")}
          for row in runs.read_metrics(run_dir)]


def test_the_cli_trains_resumes_and_evaluates_a_population(tmp_path, capsys):
  import json
  from sea_jax.app import runs, session
  code, out, err = _cli([*CLI_PPO, "--runs-dir", tmp_path, "--name", "pop"], capsys)
  assert code == 0, err
  assert "median of 4 members" in out
  run = tmp_path / "pop"
  stored = json.loads((run / "config.json").read_text())["run"]
  assert stored["seeds"] == 2 and stored["sweep"] == {"entropy_cost": [1e-3, 0.02]}
  rows = _rows(run)
  assert [r["chunk"] for r in rows] == [1, 2, 3, 4]
  last = rows[-1]
  for i in range(4):
    assert 0.0 <= last[f"member/{i}/eval/success_rate"] <= 1.0
    assert np.isfinite(last[f"member/{i}/train/policy_loss"])
  assert last["member/0/train/policy_loss"] != last["member/1/train/policy_loss"]  # two seeds
  # Seed 4 with entropy cost 1e-3 and with 0.02: the entropy term is the weight's.
  assert last["member/2/train/entropy_loss"] / last["member/0/train/entropy_loss"] > 5
  assert last["population/best_member"] in (0.0, 1.0, 2.0, 3.0)
  # The state holds the members; the checkpoint's meta names the best.
  spec = session.load_spec(run)
  setup = session.make_setup(spec)
  assert [(m.seed, m.hyperparams) for m in setup.members] == [
      (4, {"entropy_cost": 1e-3}), (5, {"entropy_cost": 1e-3}), (4, {"entropy_cost": 0.02}),
      (5, {"entropy_cost": 0.02})]
  state, meta = session.restore_state(setup, run)
  assert meta["best_member"] == int(last["population/best_member"])
  assert {np.shape(x)[0] for x in jax.tree.leaves(setup.policy_params(state))} == {4}
  # A resumed population continues exactly.
  code, _, err = _cli([*CLI_PPO, "--runs-dir", tmp_path, "--name", "pop2", "--max-chunks", 2],
                      capsys)
  assert code == 0, err
  code, out, err = _cli(["train", "--resume", tmp_path / "pop2", "--profile"], capsys)
  assert code == 0, err
  assert _rows(tmp_path / "pop2") == rows
  # --profile of a population: its one chunk program, every member's envs counted.
  profile = json.loads((tmp_path / "pop2" / session.PROFILE_FILE).read_text())
  assert profile["run"] == "ppo seed (4 members)" and profile["members"] == 4
  assert profile["env_steps_per_chunk"] == 4 * 40  # 2 iterations x 4 envs x 5 steps, 4 members
  assert sum(profile["scopes"].values()) == pytest.approx(1.0) and profile["scopes"]["env"] > 0
  assert "ppo seed (4 members)" in out
  # --seeds is the run's: a resume may not change it.
  code, _, err = _cli(["train", "--resume", run, "--seeds", "3"], capsys)
  assert code == 2 and "--seeds 3 contradicts the run" in err
  code, _, err = _cli(["train", "--resume", run, "--sweep", "entropy_cost=1e-3"], capsys)
  assert code == 2 and "--sweep entropy_cost=0.001 contradicts the run" in err
  assert "trained with entropy_cost=0.001,0.02" in err
  # eval: the best member by default, another by --member, one that does not exist refused.
  code, out, err = _cli(["eval", run, "--episodes", 4], capsys)
  assert code == 0, err
  summary = json.loads((run / "eval" / "summary.json").read_text())
  best = setup.members[meta["best_member"]]
  assert summary["member"] == {"index": meta["best_member"], "members": 4, "seed": best.seed,
                               "hyperparams": best.hyperparams}
  assert summary["learned"]["success_rate"] == last[
      f"member/{meta['best_member']}/eval/success_rate"]
  other = (meta["best_member"] + 1) % 4
  code, out, err = _cli(["eval", run, "--episodes", 4, "--member", other,
                         "--out", tmp_path / "other"], capsys)
  assert code == 0, err
  assert json.loads((tmp_path / "other" / "summary.json").read_text())["member"]["index"] == other
  before = (run / "eval" / "summary.json").read_bytes()
  code, _, err = _cli(["eval", run, "--member", 4], capsys)
  assert code == 2 and "--member: got 4" in err and "4 members (0-3)" in err
  assert (run / "eval" / "summary.json").read_bytes() == before  # nothing lost
  # Bad --seeds values: one line, exit 2, no run directory.
  for bad in ("0", "-2", "x"):
    code, _, err = _cli([*CLI_PPO[:-6], "--seeds", bad, "--runs-dir", tmp_path, "--name",
                         "bad"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "seeds" in err, err
  # Bad --sweep items and fields: one line, exit 2, no run directory.
  for bad in ("entropy_cost", "entropy_cost=x", "tau=0.1", "discounting=0.5,1.5"):
    code, _, err = _cli([*CLI_PPO[:-2], "--sweep", bad, "--runs-dir", tmp_path, "--name",
                         "bad"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--sweep" in err, err
  assert not (tmp_path / "bad").exists()
  del runs


def test_the_cli_runs_a_sequential_population_bitwise_as_the_runs_alone(tmp_path, capsys):
  import json
  # Seeds 4 and 5 with no sweep: 2 members one after another in one program; member 1 is the
  # run alone from --ppo.seed 5, metric for metric.
  cli_pop = [*CLI_PPO[:-2], "--population", "sequential"]
  code, out, err = _cli([*cli_pop, "--runs-dir", tmp_path, "--name", "seq"], capsys)
  assert code == 0, err
  assert json.loads((tmp_path / "seq" / "config.json").read_text())["run"]["population"] == (
      "sequential")
  alone = [*CLI_PPO[:-6], "--ppo.seed", "5"]  # no --seeds, no --sweep
  code, _, err = _cli([*alone, "--runs-dir", tmp_path, "--name", "alone"], capsys)
  assert code == 0, err
  together, by_itself = _rows(tmp_path / "seq"), _rows(tmp_path / "alone")
  assert len(together) == len(by_itself) == 4
  compared = set()
  for row, single in zip(together, by_itself):
    mine = {k[len("member/1/"):]: v for k, v in row.items() if k.startswith("member/1/")}
    shared = [k for k in single if k in mine]
    assert {k: mine[k] for k in shared} == {k: single[k] for k in shared}
    compared.update(shared)
  assert {"train/policy_loss", "eval/success_rate", "eval/final_error_median"} <= compared
  # A resume keeps it; another value, and the option on one run, are refused in one line.
  code, _, err = _cli(["train", "--resume", tmp_path / "seq", "--population", "vmap"], capsys)
  assert code == 2 and "--population vmap contradicts the run" in err, err
  code, _, err = _cli([*alone, "--population", "sequential", "--runs-dir", tmp_path, "--name",
                       "bad"], capsys)
  assert code == 2 and len(err.strip().splitlines()) == 1, err
  assert "population: got 'sequential' for one run" in err and "--seeds N" in err
  code, _, err = _cli([*cli_pop[:-1], "scan", "--runs-dir", tmp_path, "--name", "bad"], capsys)
  assert code == 2 and "population" in err and "sequential" in err, err
  assert not (tmp_path / "bad").exists()
