"""The Stable-Baselines3 VecEnv over the batched JAX env (skipped where SB3 is not installed)."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecCheckNan, VecMonitor, VecNormalize  # noqa: E402

from sea_jax.envs import sb3  # noqa: E402


@pytest.fixture(scope="module")
def venv():
  # 3-step episodes, so episode ends come quickly.
  return sb3.SeaVecEnv(num_envs=4, episode_length=3)


def test_layout_and_episode_ends(venv):
  venv.seed(0)
  obs = venv.reset()
  assert obs.shape == (4, 22) and obs.dtype == np.float32
  assert [set(i) for i in venv.reset_infos] == [{"start", "goal"}] * 4
  actions = np.zeros((4, 3), np.float32)
  for t in range(1, 4):
    obs, reward, dones, infos = venv.step(actions)
    assert obs.shape == (4, 22) and reward.shape == (4,) and reward.dtype == np.float32
    assert dones.dtype == bool and len(infos) == 4
    if t < 3:
      assert not dones.any() and infos == [{}] * 4
  # The time limit: every env ended on its 3rd step, truncated, with its last observation kept
  # and a new episode already started (same-step auto-reset, as SB3's vector envs do).
  assert dones.all()
  for i, info in enumerate(infos):
    assert info["TimeLimit.truncated"] is True
    assert info["is_success"] in (True, False) and info["blowup"] is False
    term = info["terminal_observation"]
    assert term.shape == (22,)
    assert term[21] == pytest.approx(1.0)  # elapsed fraction: the ended episode's last step
    assert obs[i, 21] == pytest.approx(0.0)  # ... and the new episode's first
    assert not np.allclose(term[18:21], obs[i, 18:21])  # a fresh goal, not the old one


def test_seed_gives_equal_episodes(venv):
  venv.seed(7)
  a = venv.reset()
  venv.seed(7)
  b = venv.reset()
  venv.seed(8)
  c = venv.reset()
  np.testing.assert_array_equal(a, b)
  assert not np.allclose(a, c)


def test_sb3_wrappers_and_ppo_run_on_it(venv, tmp_path, monkeypatch):
  # SB3's logger makes a folder (`$SB3_LOGDIR`, else `/tmp/SB3-<date>`, left behind) at `learn`.
  monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))
  wrapped = VecNormalize(VecMonitor(VecCheckNan(venv, raise_exception=True)))
  wrapped.seed(0)
  wrapped.reset()
  actions = np.zeros((4, 3), np.float32)
  for _ in range(3):
    _, _, dones, infos = wrapped.step(actions)
  # VecMonitor writes SB3's episode statistics from our dones and rewards.
  assert dones.all() and all(info["episode"]["l"] == 3 for info in infos)
  model = PPO("MlpPolicy", wrapped, n_steps=6, batch_size=12, n_epochs=1, seed=0, device="cpu")
  model.learn(total_timesteps=48)
  assert model.num_timesteps >= 48
  # SB3 logs TASK_SPEC's success from our infos.
  assert len(model.ep_success_buffer) > 0
  assert (tmp_path / "sb3").is_dir()


def test_compare_driver_runs_each_seed_and_tables_median_and_range(tmp_path, monkeypatch,
                                                                   capsys):
  import importlib.util
  import json
  import pathlib
  import sys
  bench = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
  sys.path.insert(0, str(bench))
  spec = importlib.util.spec_from_file_location("sb3_compare", bench / "sb3_compare.py")
  compare = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(compare)
  seen = []

  def run_one(agent, task, seed, args, cpus=None):
    seen.append((agent, task, seed))
    curve = [dict(wall_s=30.0, env_steps=1000 * (seed + 1), success_rate=0.2 + 0.1 * seed,
                  final_error_median=0.5, train_sps=100.0 * (seed + 1))]
    return {"agent": agent, "task": task, "seed": seed, "curve": curve}

  monkeypatch.setattr(compare, "run_one", run_one)
  out = tmp_path / "cmp.json"
  assert compare.main(["--agents", "sb3_td3", "--tasks", "reach", "--seeds", "0,1,2",
                       "--project", str(tmp_path / "none.json"), "--out", str(out)]) == 0
  assert seen == [("sb3_td3", "reach", s) for s in (0, 1, 2)]
  row = json.loads(out.read_text())["rows"][0]
  assert row["solved_seeds"] == 0 and row["best_success_rate"] == pytest.approx(0.3)
  assert row["train_sps"] == 200.0 and row["train_sps_range"] == [100.0, 300.0]
  assert "| sb3_td3 | reach | 0/3 | - | 0.00 M [0.00-0.00] | 30.0% [20.0-40.0] |" in (
      capsys.readouterr().out)
  with pytest.raises(SystemExit) as e:
    compare.main(["--seeds", "0,0", "--out", str(out)])
  assert e.value.code == 2
