"""Offscreen rendering: frames of the arm are rendered here (EGL) and are not blank; videos are
written and read back; frame timing; clear errors."""

import sys

import numpy as np
import pytest

from sea_jax.sim import model, render

PROBLEM = render.backend_problem()
needs_gl = pytest.mark.skipif(PROBLEM is not None,
                              reason=f"no OpenGL backend can be loaded here: {PROBLEM}")


@pytest.fixture(scope="module")
def mj_model():
  return model.make_model()


def _poses(m, n=3):
  from sea_jax.sim.model import ArmIndex
  idx = ArmIndex.from_model(m)
  qpos = np.zeros((n, m.nq))
  for i, q in enumerate(np.linspace([0.0, -0.3, 0.4], [2.0, 0.9, -1.2], n)):
    qpos[i, idx.q_qpos] = q
    qpos[i, idx.theta_qpos] = q
  return qpos


@needs_gl
def test_frames_are_not_blank_and_follow_the_pose(mj_model):
  frames = render.render_frames(mj_model, _poses(mj_model), width=96, height=72)
  assert frames.shape == (3, 72, 96, 3) and frames.dtype == np.uint8
  for f in frames:
    colours = np.unique(f.reshape(-1, 3) // 16, axis=0)
    assert f.std() > 10 and len(colours) > 20  # floor, arm, lights: not a blank or flat image
  # The pose moves the arm: consecutive frames differ.
  assert (np.abs(frames[1].astype(int) - frames[0]).sum(-1) > 30).mean() > 0.002
  # Links are blue/green and rotors orange (the MJCF's colours): both hues are on screen.
  r, g, b = (frames[0][..., c].astype(int) for c in range(3))
  assert ((b > r + 40) & (b > 100)).sum() > 5  # blue lower link
  assert ((r > b + 60) & (r > 120) & (g > 40)).sum() > 5  # orange rotors


@needs_gl
def test_goal_marker_is_drawn(mj_model):
  qpos = _poses(mj_model, 1)
  plain = render.render_frames(mj_model, qpos, width=96, height=72)[0]
  marked = render.render_frames(mj_model, qpos, width=96, height=72, goal=[0.5, 0.5, 0.5])[0]
  assert (np.abs(marked.astype(int) - plain).sum(-1) > 30).sum() > 3


@needs_gl
def test_gif_round_trip(mj_model, tmp_path):
  import imageio.v3 as iio
  frames = render.render_frames(mj_model, _poses(mj_model), width=64, height=48)
  path = render.write_video(tmp_path / "arm.gif", frames, fps=10)
  back = iio.imread(path)
  assert back.shape == frames.shape
  assert np.abs(back.astype(int) - frames).mean() < 12  # GIF's 256-colour palette
  assert not list(tmp_path.glob(".*tmp*"))  # written through a temporary file, then moved


def test_frame_indices_play_in_real_time():
  # 501 states 10 ms apart (a 5 s reach episode) at 25 fps: every 4th state, 0.00 s ... 5.00 s.
  idx = render.frame_indices(501, 0.01, 25)
  assert len(idx) == 126 and idx[0] == 0 and idx[-1] == 500
  np.testing.assert_array_equal(np.diff(idx), 4)
  with pytest.raises(render.RenderError, match="fps"):
    render.frame_indices(501, 0.01, 0)


def test_bad_requests_are_clear_errors(mj_model, tmp_path):
  with pytest.raises(render.RenderError, match="frame size"):
    render.make_renderer(mj_model, 8, 8)
  with pytest.raises(render.RenderError, match=r"expected \[T, 6\]"):
    render.render_frames(mj_model, np.zeros((2, 3)))
  frames = np.zeros((2, 16, 16, 3), np.uint8)
  with pytest.raises(render.RenderError, match=".gif or .mp4"):
    render.write_video(tmp_path / "arm.avi", frames, 10)
  if not render.have_ffmpeg():
    with pytest.raises(render.RenderError, match="imageio-ffmpeg"):
      render.write_video(tmp_path / "arm.mp4", frames, 10)
    assert not (tmp_path / "arm.mp4").exists()


def test_mp4_without_ffmpeg_is_one_clear_error(tmp_path, monkeypatch):
  # imageio-ffmpeg is a dependency, so hide it: `import imageio_ffmpeg` now raises ImportError,
  # as on a machine without it, and the real probe and the real writer run.
  monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
  assert not render.have_ffmpeg()
  out = tmp_path / "arm.mp4"
  out.write_bytes(b"an earlier video")
  frames = np.zeros((2, 16, 16, 3), np.uint8)
  with pytest.raises(render.RenderError, match=r"MP4 needs an ffmpeg plugin .*imageio-ffmpeg.*"
                                               r"--format gif") as err:
    render.write_video(out, frames, 10)
  assert "\n" not in str(err.value)
  assert out.read_bytes() == b"an earlier video"  # left as it was, no temporary file behind
  assert sorted(p.name for p in tmp_path.iterdir()) == ["arm.mp4"]
  # GIF still works without it.
  assert render.write_video(tmp_path / "arm.gif", frames, 10).stat().st_size > 0


def test_mp4_round_trip_with_ffmpeg(tmp_path):
  if not render.have_ffmpeg():
    pytest.skip("imageio-ffmpeg is not installed")
  import imageio.v3 as iio
  # A bright square moving across a dark frame (no OpenGL needed).
  frames = np.zeros((6, 48, 64, 3), np.uint8)
  for i in range(6):
    frames[i, 16:32, 8 * i:8 * i + 16] = 220
  path = render.write_video(tmp_path / "arm.mp4", frames, fps=10)
  back = iio.imread(path, plugin="FFMPEG")
  assert back.shape == frames.shape
  assert np.abs(back.astype(int) - frames).mean() < 12  # lossy H.264, but the same pictures
