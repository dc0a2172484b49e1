"""One demonstration and the DMP learned from it as the nominal controller of a `SeaEnv`.

The method of Bagge Carlson et al. (Lund, "Fast learning of assembly tasks using dynamic movement
primitives and deterministic policy gradients"): a DMP fitted to ONE demonstration drives the
robot through its own internal position controller (the env's `position` mode), and a learner
adds a feedback law around it (`sea_jax.agents.demo_dpg`).

The demonstration: the classical controller (`baselines.make_classical_policy`: Tomei's PD along a
quintic reference) on the NOMINAL arm (`reach`), from `DEMO_START` to `DEMO_GOAL`, one full episode
(5 s) recorded at the control rate: link angles `q` and velocities `q'` at `t = 0, 10 ms, ...,
5 s`. The package ships it (`DEMO_PATH`, written by `regenerate`); `load` reads it or any file
`dmp.load_demo` reads (`.npz`, `.csv`) and checks that it fits this arm.

`DMPWrapper(env, params, k_c)` runs the DMP inside the env state, so that auto-reset and
evaluation see it: every reset retargets the DMP to the episode (`q0` = the start, `g` = the goal
reached the short way round in the base yaw) and starts it (phase 1, at rest); every step
advances it by one control step, with the phase-stopping coupling
`tau_eff = tau (1 + k_c |wrap(q - q_ref)|^2)` (Karlsson et al. 2017, `dmp.reference`) when
`k_c > 0`. Its observation is `SeaEnv`'s 22 entries (`env.OBS_SIZE`), then the wrapper's
(`EXTRA_OBS`, `[19]` more), then any entries a task adds beyond `SeaEnv`'s (`insert`: the tip
position and the optional wrist force, at `41:`), so that the slices below hold for every task:

| slice | quantity                                                                      |
|-------|-------------------------------------------------------------------------------|
| 22:25 | the DMP's action for this step: `wrap(q_ref[k+1]) / POSITION_RANGE`           |
| 25:28 | tracking error `wrap(q - q_ref[k])`, rad                                      |
| 28    | phase `x[k]`                                                                  |
| 29:32 | DMP position `q_ref[k]`, rad                                                  |
| 32:35 | DMP velocity `q_ref'[k] / 10`, rad/s                                          |
| 35:38 | the episode's DMP start `q0`, rad                                             |
| 38:41 | the episode's DMP goal `g` (before any learned offset), rad                   |

so a policy of the observation alone can act as `DMP + feedback` (`nominal_action` recomputes the
DMP's action from these entries with other weights or a goal offset, for learners that update
the DMP). The DMP's weights and goal offset that the wrapper advances with are in
`state.info['dmp_weights']` and `state.info['dmp_goal_offset']` (a reset sets them to the
wrapper's), so a learner can step its envs with the DMP it is learning.
"""

from __future__ import annotations

import os
import pathlib
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State, Wrapper

from sea_jax.control import dmp
from sea_jax.envs import baselines
from sea_jax.envs import env as env_lib
from sea_jax.envs import insert
from sea_jax.sim import dynamics

DEMO_PATH = pathlib.Path(__file__).resolve().parent / "data" / "reach_demo.npz"
"""The demonstration the package ships (`regenerate` writes it)."""
DEMO_START = (-1.0, -0.9, 0.9)
"""Start link angles of the shipped demonstration, rad (every joint moves, so that the scaled
forcing term retargets each one)."""
DEMO_GOAL = (1.0, 0.7, -0.7)
"""Goal of the shipped demonstration, rad."""
DMP_CONFIG = dmp.DMPConfig(scaled=True)
"""The DMP fitted to the demonstration: 30 basis functions, the forcing term scaled by the
episode's `g - q0` relative to the demonstration's, so that one demonstration retargets."""
EXTRA_OBS = 19
"""Entries the wrapper appends to the env's observation."""
NOMINAL = slice(env_lib.OBS_SIZE, env_lib.OBS_SIZE + 3)
"""Observation slice of the DMP's action for the step (22:25, on every task)."""


def record_demo(start=DEMO_START, goal=DEMO_GOAL,
                config: Optional[env_lib.EnvConfig] = None) -> dmp.Demonstration:
  """Records the classical controller on the nominal arm from `start` to `goal`, one episode.

  Args:
    start: `[3]` start link angles, rad.
    goal: `[3]` goal, rad.
    config: the env (default: TASK_SPEC's `reach`, position mode, `fused` backend); its task
      must be a nominal one (`reach` or `seed`).

  Returns:
    `t [T + 1]` (0 to the episode's length at the control step), `q`, `qd` `[T + 1, 3]` of the
    links.

  Raises:
    ValueError: a `reach-payload` config (the demonstration is on the nominal arm).
  """
  config = config or env_lib.EnvConfig(task="reach")
  if config.task == "reach-payload":
    raise ValueError("config.task: got 'reach-payload'; the demonstration runs on the nominal arm "
                     "('reach' or 'seed')")
  env = env_lib.SeaEnv(config)
  policy = baselines.make_classical_policy(env)

  def run():
    state = env.reset_to(jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32))

    def body(s, _):
      s = env.step(s, policy(s))
      js = env.joint_state(s.pipeline_state)
      return s, (js["q"], js["qvel"])

    _, (q, qd) = jax.lax.scan(body, state, None, length=env.episode_length)
    js = env.joint_state(state.pipeline_state)
    return jnp.concatenate([js["q"][None], q]), jnp.concatenate([js["qvel"][None], qd])

  q, qd = jax.jit(run)()
  t = np.arange(env.episode_length + 1) * env.dt
  return dmp.check_demo(t, np.asarray(q, np.float64), np.asarray(qd, np.float64))


def regenerate(path: str | os.PathLike = DEMO_PATH) -> pathlib.Path:
  """Records the shipped demonstration (`record_demo()`) and writes it with `dmp.save_demo`.

  Not pure: writes `path` (by default the package's own `DEMO_PATH`).
  """
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  demo = record_demo()
  dmp.save_demo(path, demo.t, demo.q, demo.qd)
  return path


def default_path(task: str | None = None) -> pathlib.Path:
  """The shipped demonstration of `task`: `insert`'s scripted descent into the nominal hole
  (`insert.demo_path()`) for `insert`, else `DEMO_PATH` (the classical controller on `reach`)."""
  if task == "insert":
    return pathlib.Path(insert.demo_path())
  return DEMO_PATH


def load(path: str | os.PathLike | None = None, task: str | None = None) -> dmp.Demonstration:
  """Reads a demonstration (`.npz` or `.csv`, as `dmp.load_demo`) for this arm; None: the one
  shipped for `task` (`default_path`).

  Raises:
    ValueError: one line naming the file and the reason: missing, unreadable, a bad
      demonstration (see `dmp.check_demo`), not 3 joints, or shorter than 10 samples.
  """
  path = default_path(task) if path is None else pathlib.Path(path)
  if not path.is_file():
    raise ValueError(f"demo: {os.fspath(path)!r} is not a file")
  try:
    demo = dmp.load_demo(path)
  except ValueError as e:
    raise ValueError(f"demo: {os.fspath(path)!r}: {e}") from None
  except (OSError, EOFError, KeyError) as e:  # a corrupt archive or an unreadable file
    raise ValueError(f"demo: {os.fspath(path)!r}: cannot read it ({type(e).__name__}: {e})"
                     ) from None
  if demo.q.shape[1] != 3:
    raise ValueError(f"demo: {os.fspath(path)!r}: got {demo.q.shape[1]} joints, the arm has 3")
  if demo.t.shape[0] < DMP_CONFIG.n_basis:
    raise ValueError(f"demo: {os.fspath(path)!r}: got {demo.t.shape[0]} samples, need at least "
                     f"{DMP_CONFIG.n_basis} (one per basis function)")
  return demo


def fit(demo: dmp.Demonstration, config: dmp.DMPConfig = DMP_CONFIG) -> dmp.DMPParams:
  """The DMP of one demonstration (`dmp.fit`, scaled forcing term by default)."""
  return dmp.fit(*demo, config=config)


def retarget(params: dmp.DMPParams, start: jax.Array, goal: jax.Array) -> dmp.DMPParams:
  """The DMP moved to an episode: `q0 = start`, `g = start + wrap(goal - start)` (the base yaw
  the short way round, as the classical controller and the success test)."""
  return params.replace(q0=start, g=start + env_lib.wrap_error(goal, start))


def _wrap_yaw(q: jax.Array) -> jax.Array:
  return q.at[..., 0].set(dynamics.wrap_angle(q[..., 0]))


def advance(params: dmp.DMPParams, state: dmp.DMPState, error: jax.Array, dt: float,
            k_c: float) -> dmp.DMPState:
  """One control step of an episode's DMP (`dmp.reference`), coupled to the tracking error
  `error = wrap(q - q_ref)` `[3]` by `k_c` (static; 0: uncoupled)."""
  if k_c == 0:
    return dmp.reference(params, state, dt)[0]
  return dmp.reference(params, state, dt, q_robot=state.q + error, k_c=k_c)[0]


def to_action(q_ref: jax.Array) -> jax.Array:
  """The position-mode action of a link reference: `wrap(q_ref) / POSITION_RANGE`, `[..., 3]`."""
  return _wrap_yaw(q_ref) / jnp.asarray(env_lib.POSITION_RANGE, q_ref.dtype)


def nominal_action(params: dmp.DMPParams, obs: jax.Array, dt: float, k_c: float = 0.0,
                   weights: jax.Array | None = None, goal_offset: jax.Array | None = None
                   ) -> jax.Array:
  """The DMP's action for a `DMPWrapper` observation, recomputed from its DMP entries.

  With the wrapper's own weights and no offset this equals `obs[..., NOMINAL]`; with others it
  is the action of that DMP from the same DMP state (differentiable in `weights` and
  `goal_offset`).

  Args:
    params: the DMP as fitted (its gains and basis; start and goal come from `obs`).
    obs: `[..., 41]` wrapper observations.
    dt: control step, s.
    k_c: phase-stopping coupling, 1/rad^2 (static).
    weights: `[3, n_basis]` forcing-term weights; None: `params.weights`.
    goal_offset: `[3]` added to the episode's goal; None: 0.

  Returns:
    `[..., 3]` position-mode actions.
  """
  weights = params.weights if weights is None else weights
  goal_offset = jnp.zeros(3) if goal_offset is None else goal_offset

  def one(o):
    p = params.replace(weights=weights, q0=o[35:38], g=o[38:41] + goal_offset)
    s = dmp.DMPState(x=o[28], q=o[29:32], qd=o[32:35] / env_lib.VELOCITY_SCALE)
    return to_action(advance(p, s, o[25:28], dt, k_c).q)

  flat = obs.reshape((-1, obs.shape[-1]))
  return jax.vmap(one)(flat).reshape(obs.shape[:-1] + (3,))


class DMPWrapper(Wrapper):
  """A `SeaEnv` (position mode) with an episode's DMP in its state (see the module docstring).

  Unbatched, like the env: `jax.vmap(wrapper.reset)`, `jax.vmap(wrapper.step)`. Every env
  attribute (`config`, `episode_length`, `joint_state`, ...) passes through.

  Attributes:
    params: the fitted DMP (start and goal are replaced per episode).
    k_c: phase-stopping coupling gain, 1/rad^2 (0: none).
    goal_offset: `[3]` added to every episode's DMP goal (a learned correction), rad.
  """

  def __init__(self, env: env_lib.SeaEnv, params: dmp.DMPParams, k_c: float = 0.0,
               goal_offset: jax.Array | None = None):
    super().__init__(env)
    if env.config.action_mode != "position":
      raise ValueError(f"action_mode: got {env.config.action_mode!r}; the DMP drives the env's "
                       "'position' mode")
    if not (np.isfinite(k_c) and k_c >= 0):
      raise ValueError(f"k_c: got {k_c!r}, must be finite and >= 0")
    if params.n_dof != 3:
      raise ValueError(f"params: got a DMP of {params.n_dof} joints, the arm has 3")
    self.params, self.k_c = params, float(k_c)
    self.goal_offset = jnp.zeros(3) if goal_offset is None else jnp.asarray(goal_offset)

  @property
  def observation_size(self) -> int:
    return self.env.observation_size + EXTRA_OBS

  def _episode_params(self, info) -> dmp.DMPParams:
    return self.params.replace(weights=info["dmp_weights"], q0=info["dmp_q0"],
                               g=info["dmp_g"] + info["dmp_goal_offset"])

  def _error(self, state: State, ds: dmp.DMPState) -> jax.Array:
    q = self.env.joint_state(state.pipeline_state)["q"]
    return env_lib.wrap_error(q, ds.q)

  def _with_obs(self, state: State) -> State:
    info = state.info
    ds = info["dmp"]
    error = self._error(state, ds)
    nxt = advance(self._episode_params(info), ds, error, self.env.dt, self.k_c)
    extra = jnp.concatenate([
        to_action(nxt.q), error, ds.x[None], ds.q, env_lib.VELOCITY_SCALE * ds.qd,
        info["dmp_q0"], info["dmp_g"]])
    own = state.obs[..., :self.env.observation_size]  # SeaEnv's entries, then the task's own
    obs = jnp.concatenate([own[..., :env_lib.OBS_SIZE], extra, own[..., env_lib.OBS_SIZE:]])
    return state.replace(obs=jnp.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0))

  def reset(self, rng: jax.Array) -> State:
    state = self.env.reset(rng)
    p = retarget(self.params, state.info["start"], state.info["goal"])
    info = {**state.info, "dmp": dmp.init(p), "dmp_q0": p.q0, "dmp_g": p.g,
            "dmp_weights": self.params.weights, "dmp_goal_offset": self.goal_offset}
    return self._with_obs(state.replace(info=info))

  def step(self, state: State, action: jax.Array) -> State:
    ds = state.info["dmp"]
    nxt = advance(self._episode_params(state.info), ds, self._error(state, ds), self.env.dt,
                  self.k_c)
    state = self.env.step(state, action)
    return self._with_obs(state.replace(info={**state.info, "dmp": nxt}))


def dmp_policy(env: DMPWrapper):
  """The DMP alone (no feedback) as a `policy(state) -> action` of `env` (for
  `evaluation.state_policy`): the action in the observation."""
  return lambda state: state.obs[NOMINAL]
