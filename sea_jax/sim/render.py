"""Offscreen rendering of SEA arm episodes with MuJoCo's renderer, and writing them as GIF or MP4.

`render_frames(mj_model, qpos)` replays a recorded trajectory (`qpos [T, nq]`, e.g. from
`sea_jax.envs.evaluation.record_episode`) through `mujoco.mj_forward` and renders each pose with
`mujoco.Renderer`; the MJCF brings the floor, the two lights and the colours (rotors orange,
links blue and green). A translucent green sphere marks where the arm's tip is at the goal. On a
model with contacts (the `insert` task's: the red sphere and the grey block) the frames show
MuJoCo's contact points and force arrows, and `mocap_pos` places the (displaced) block.

Headless rendering needs an OpenGL backend, which MuJoCo reads from `MUJOCO_GL`. Importing this
module changes nothing; making a renderer (`make_renderer`, `FrameRenderer`, `render_frames`) on a
Linux machine without a display and without `MUJOCO_GL` first selects `MUJOCO_GL=egl`
(`choose_gl_backend`), which renders offscreen through Mesa's EGL (its software rasterizer
included) without an X server. A `MUJOCO_GL` the user set is left alone. Where no backend can be loaded, `RenderError` says what to install.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
from typing import Optional, Sequence

import mujoco
import numpy as np

from sea_jax.sim import model as model_lib
from sea_jax.sim import validate

GOAL_RGBA = (0.15, 0.85, 0.3, 0.45)
INSTALL_HINT = (
    "install Mesa's EGL (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) and set "
    "MUJOCO_GL=egl, or OSMesa (apt-get install libosmesa6) and set MUJOCO_GL=osmesa; on a machine "
    "with a display MUJOCO_GL=glfw works")


class RenderError(Exception):
  """Rendering is impossible here (no OpenGL backend) or the request is invalid; one line."""


@dataclasses.dataclass(frozen=True)
class Camera:
  """A free camera looking at the arm (about 3 m tall, reaching 2 m around the shoulder)."""

  lookat: tuple[float, float, float] = (0.0, 0.0, 1.25)
  """Point the camera looks at, m (world frame)."""
  distance: float = 5.6
  """Distance from `lookat`, m (> 0)."""
  azimuth: float = 120.0
  """Azimuth, degrees."""
  elevation: float = -12.0
  """Elevation, degrees."""

  def __post_init__(self):
    validate.reals("lookat", self.lookat, (3,))
    validate.real("distance", self.distance, low=0, low_open=True)
    for name in ("azimuth", "elevation"):
      validate.real(name, getattr(self, name))


INSERT_CAMERA = Camera(lookat=(1.3, 0.0, 0.5), distance=0.5, azimuth=200.0, elevation=-35.0)
"""A close view of the insert task's block, sphere and contacts."""


def choose_gl_backend() -> str:
  """Selects `MUJOCO_GL=egl` on a Linux machine without a display where `MUJOCO_GL` is unset, and
  returns the backend in use. Not pure: sets the environment variable; called when a renderer is
  made, never at import.

  MuJoCo's renderer looks its GL context class up in `mujoco.rendering.classic.gl_context` at each
  construction, and that module chose it from `MUJOCO_GL` when it was imported; re-evaluating it
  after the variable changed switches to EGL.
  """
  headless = (sys.platform.startswith("linux") and not os.environ.get("DISPLAY")
              and not os.environ.get("WAYLAND_DISPLAY") and "MUJOCO_GL" not in os.environ)
  if headless:
    os.environ["MUJOCO_GL"] = "egl"
    try:
      import importlib
      from mujoco.rendering.classic import gl_context
      importlib.reload(gl_context)
    except Exception:  # another mujoco layout: make_renderer's error then says what to set
      pass
  return gl_backend()


def gl_backend() -> str:
  """The OpenGL backend MuJoCo uses here (`MUJOCO_GL`, or `glfw` where it is unset)."""
  return os.environ.get("MUJOCO_GL", "").lower() or "glfw"


def make_renderer(mj_model: mujoco.MjModel, width: int = 480, height: int = 360
                  ) -> mujoco.Renderer:
  """A `mujoco.Renderer` of `width x height` pixels (the offscreen buffer grown to fit).

  Not pure: creates an OpenGL context; close it with `.close()`.

  Raises:
    RenderError: the size is invalid, or no OpenGL backend can be loaded (the message says what
      to install).
  """
  if not (isinstance(width, int) and isinstance(height, int) and 16 <= width <= 4096
          and 16 <= height <= 4096):
    raise RenderError(f"frame size: got {width}x{height}, each side must be 16-4096 pixels")
  choose_gl_backend()
  # The offscreen buffer (MJCF <visual><global offwidth/offheight>) must hold the frame.
  mj_model.vis.global_.offwidth = max(mj_model.vis.global_.offwidth, width)
  mj_model.vis.global_.offheight = max(mj_model.vis.global_.offheight, height)
  try:
    return mujoco.Renderer(mj_model, height=height, width=width)
  except Exception as e:  # ImportError, RuntimeError, mujoco.FatalError, GLError, ...
    reason = " ".join(str(e).split()) or type(e).__name__
    raise RenderError(f"no OpenGL backend for offscreen rendering (MUJOCO_GL={gl_backend()}: "
                      f"{reason[:200]}); {INSTALL_HINT}") from None


def backend_problem() -> Optional[str]:
  """None where an offscreen frame can be rendered here, else the reason (for tests to skip)."""
  try:
    renderer = make_renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 16, 16)
  except RenderError as e:
    return str(e)
  renderer.close()
  return None


def goal_tip_position(mj_model: mujoco.MjModel, goal: Sequence[float]) -> np.ndarray:
  """`[3]` world position of the arm's tip with the links (and motors) at `goal`: the `tip`
  site, or the centre of the insert task's sphere where the model has one."""
  idx = model_lib.ArmIndex.from_model(mj_model)
  data = mujoco.MjData(mj_model)
  data.qpos[idx.q_qpos] = goal
  data.qpos[idx.theta_qpos] = goal
  mujoco.mj_kinematics(mj_model, data)
  if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, model_lib.BALL_BODY) >= 0:
    return data.body(model_lib.BALL_BODY).xpos.copy()
  return data.site("tip").xpos.copy()


class FrameRenderer:
  """Renders poses of the arm: a `mujoco.Renderer`, a camera and scratch `MjData`.

  Not pure (OpenGL). Build once, call `frame` per pose, then `close` (or use it in a `with`).

  Raises:
    RenderError: see `make_renderer`.
  """

  def __init__(self, mj_model: mujoco.MjModel, width: int = 480, height: int = 360,
               camera: Camera = Camera()):
    self.model = mj_model
    self.data = mujoco.MjData(mj_model)
    self.camera = mujoco.MjvCamera()
    self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    self.camera.lookat[:] = camera.lookat
    self.camera.distance = camera.distance
    self.camera.azimuth = camera.azimuth
    self.camera.elevation = camera.elevation
    self._renderer = make_renderer(mj_model, width, height)
    self._goal: Optional[tuple[float, ...]] = None
    self._marker: Optional[np.ndarray] = None
    self.option = mujoco.MjvOption()
    if not mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
      self.option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTPOINT] = True
      self.option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTFORCE] = True

  def frame(self, qpos: np.ndarray, goal: Optional[Sequence[float]] = None,
            mocap_pos: Optional[np.ndarray] = None) -> np.ndarray:
    """`[height, width, 3]` uint8 image of the arm at `qpos` `[nq]`, with the goal marked, mocap
    bodies at `mocap_pos` `[nmocap, 3]` (default: their model positions) and any contacts."""
    if goal is not None and tuple(goal) != self._goal:
      self._goal = tuple(float(g) for g in goal)
      self._marker = goal_tip_position(self.model, self._goal)
    self.data.qpos[:] = qpos
    if mocap_pos is not None:
      self.data.mocap_pos[:] = mocap_pos
    mujoco.mj_forward(self.model, self.data)
    self._renderer.update_scene(self.data, camera=self.camera, scene_option=self.option)
    if goal is not None:
      _add_sphere(self._renderer.scene, self._marker, 0.07, GOAL_RGBA)
    return self._renderer.render()

  def close(self) -> None:
    self._renderer.close()

  def __enter__(self) -> "FrameRenderer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def render_frames(mj_model: mujoco.MjModel, qpos: np.ndarray, width: int = 480,
                  height: int = 360, goal: Optional[Sequence[float]] = None,
                  camera: Camera = Camera(), mocap_pos: Optional[np.ndarray] = None
                  ) -> np.ndarray:
  """Renders each row of `qpos` as one RGB frame.

  Not pure (OpenGL), deterministic for a given backend.

  Args:
    mj_model: the compiled model (`SeaEnv.mj_model`).
    qpos: `[T, nq]` joint positions, one frame each.
    width, height: frame size in pixels.
    goal: `[3]` goal link angles; a sphere marks the tip's goal position. None: no marker.
    camera: the view.
    mocap_pos: `[T, nmocap, 3]` positions of the mocap bodies per frame (the insert task's
      block, from `evaluation.record_episode`), or None: their model positions.

  Returns:
    `[T, height, width, 3]` uint8 frames.

  Raises:
    RenderError: see `make_renderer`.
  """
  qpos = np.asarray(qpos, np.float64)
  if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
    raise RenderError(f"qpos: got shape {qpos.shape}, expected [T, {mj_model.nq}]")
  frames = np.empty((qpos.shape[0], height, width, 3), np.uint8)
  with FrameRenderer(mj_model, width, height, camera) as renderer:
    for i, q in enumerate(qpos):
      frames[i] = renderer.frame(q, goal, None if mocap_pos is None else mocap_pos[i])
  return frames


def _add_sphere(scene: mujoco.MjvScene, pos: np.ndarray, radius: float, rgba) -> None:
  if scene.ngeom >= scene.maxgeom:
    return
  mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                      np.array([radius, 0.0, 0.0]), np.asarray(pos, np.float64),
                      np.eye(3).ravel(), np.asarray(rgba, np.float32))
  scene.ngeom += 1


def frame_indices(num_states: int, control_dt: float, fps: int) -> np.ndarray:
  """Which of `num_states` recorded states (one per control step) to show at `fps` in real time."""
  if not isinstance(fps, int) or not 1 <= fps <= 120:
    raise RenderError(f"fps: got {fps!r}, must be an integer in 1-120")
  duration = (num_states - 1) * control_dt
  times = np.arange(0.0, duration + 1e-9, 1.0 / fps)
  return np.minimum(np.round(times / control_dt).astype(int), num_states - 1)


VIDEO_FORMATS = ("gif", "mp4")


def write_video(path: os.PathLike | str, frames: np.ndarray, fps: int) -> pathlib.Path:
  """Writes frames as a GIF (imageio with Pillow) or an MP4 (imageio with imageio-ffmpeg).

  Written to a temporary file beside `path`, then moved over it, so an existing video is only
  replaced by a complete one.

  Args:
    path: output file; its suffix (`.gif` or `.mp4`) picks the format.
    frames: `[T, H, W, 3]` uint8.
    fps: frames per second.

  Raises:
    RenderError: unknown suffix, or MP4 without an ffmpeg plugin.
  """
  import imageio.v3 as iio

  path = pathlib.Path(path)
  fmt = path.suffix.lower().lstrip(".")
  if fmt not in VIDEO_FORMATS:
    raise RenderError(f"video file {path}: the suffix must be .gif or .mp4")
  if fmt == "mp4" and not have_ffmpeg():
    raise RenderError("MP4 needs an ffmpeg plugin for imageio (pip install imageio-ffmpeg); "
                      "or write a GIF (--format gif)")
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  try:
    if fmt == "gif":
      iio.imwrite(tmp, frames, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
      iio.imwrite(tmp, frames, extension=".mp4", plugin="FFMPEG", fps=fps, codec="libx264",
                  macro_block_size=8)
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)
  return path


def have_ffmpeg() -> bool:
  """Whether imageio can write MP4 here (the imageio-ffmpeg package)."""
  try:
    import imageio_ffmpeg  # noqa: F401
  except ImportError:
    return False
  return True
