"""The SEA arm benchmark tasks as a Brax environment over MJX (or the fused backend).

`SeaEnv(EnvConfig(...))` follows Brax's env contract (`reset(rng) -> State`,
`step(state, action) -> State`, `observation_size`, `action_size`) with an unbatched state, so
`brax.training.agents.ppo.train(environment=SeaEnv(...))` takes it unchanged, and
`jit(vmap(env.step))` runs it over many thousands of envs.

Physics: TASK_SPEC's arm (`sea_jax.sim.model`), 1 ms steps, an action held for `substeps` physics steps
(100 Hz control by default). `env.sys` is a small pytree of the physical parameters that domain
randomization varies (`SeaSystem`); each step builds the backend model from it, so randomized values
reach the physics (Brax's `DomainRandomizationVmapWrapper` swaps `env.sys` while tracing).

Observation (`[22]`, every entry O(1)):

| slice   | quantity                                                    |
|---------|-------------------------------------------------------------|
| 0:3     | link-angle error `wrap(q - g)` (base yaw wrapped to [-pi, pi]), rad |
| 3:6     | `sin q`                                                     |
| 6:9     | `cos q`                                                     |
| 9:12    | link velocity `q' / 10`, rad/s                              |
| 12:15   | spring torque `spring(theta - q) / torque_limit`            |
| 15:18   | motor velocity `theta' / 10`, rad/s                         |
| 18:21   | goal `g / half_width(B)` (B the reach box of TASK_SPEC)     |
| 21      | elapsed fraction of the episode, `t / T` (0 with `observe_time=False`) |

Actions (`[3]` in [-1, 1]; NaN becomes 0, values outside are clipped, both counted in metrics):
- `torque`: motor torque `tau_m = torque_limit * a`, held for the control step.
- `position`: a link-angle reference `q_ref = 1.25 half_width(B) * a` (`POSITION_RANGE`: goals at
  B's edges need |a| = 0.8, not a saturated tanh) for the internal motor-side PD
  with gravity compensation (`sea_jax.control.classical`, Tomei 1991) run at every physics step, the way real
  robot controllers take position commands. The internal controller uses the nominal (not the
  randomized) model, as a real one would.

Episode: TASK_SPEC's `seed`, `reach` and `reach-payload` tasks (its v2 `insert` contact task is
`sea_jax.envs.insert.InsertEnv`, a subclass; `sea_jax.envs.make.make_env(config)` picks the class
for `config.task`). `reach-payload` is `reach` (the same
start and goal for the same key) on an arm that differs from the nominal model per episode, drawn
from the episode's key at reset (`PAYLOAD_MASS`, `PAYLOAD_STIFFNESS`) and kept in
`state.info['sys']` (a `SeaSystem`), so that auto-reset draws fresh parameters and the evaluation
episodes get theirs from the evaluation seed; the internal controller keeps the nominal model and
the parameters are not observed (only their effect, through the spring torques). The env never ends an episode at the time limit
itself (Brax's `EpisodeWrapper` does, marking it as truncation); it ends one when the physics state
stops being finite or a speed exceeds `max_speed` (a numerical blow-up, which MJX would turn into
NaN and native MuJoCo would silently reset): the previous, finite state is kept, the step's reward
is `blowup_penalty`, and `metrics['blowup']` is 1. The step index is `round(time / control_dt)`
of the physics state, so it resets with it under any auto-reset wrapper.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct

from sea_jax.control import classical

from sea_jax.sim import batching, dynamics, model as model_lib, scalar
from sea_jax.sim import validate

TASKS = ("seed", "reach", "reach-payload", "insert")
ACTION_MODES = ("torque", "position")
REWARDS = ("shaped", "paper")
BACKENDS = ("mjx", "fused")
CONTACT_TASKS = ("insert",)
"""Tasks with contacts, which only MJX simulates (their default backend)."""

# The reach box B of TASK_SPEC: uniform starts and goals in [-pi, pi] x [-pi/2, pi/2]^2.
REACH_HALF_WIDTH = np.array([math.pi, math.pi / 2, math.pi / 2])
SEED_START = np.array([0.0, -math.pi / 2, -math.pi / 4])
SEED_GOAL = np.zeros(3)
# Position mode: a in [-1, 1]^3 maps to q_ref = POSITION_RANGE * a, 25% wider than B, so that goals
# at B's edges (the base yaw at +-pi) need |a| = 0.8, not a saturated squashing function.
POSITION_RANGE = 1.25 * REACH_HALF_WIDTH
TASK_EPISODE_LENGTH = {"seed": 700, "reach": 500, "reach-payload": 500, "insert": 300}
# reach-payload (TASK_SPEC v2): per episode, the upper link's mass (and inertia) times a factor
# uniform in PAYLOAD_MASS (1-3 kg on TASK_SPEC's 1 kg link), each joint's K times a factor
# uniform in PAYLOAD_STIFFNESS (independently per joint).
PAYLOAD_MASS = (1.0, 3.0)
PAYLOAD_STIFFNESS = (0.6, 1.0)
# TASK_SPEC's success test at the last control step.
SUCCESS_ANGLE = 0.05  # rad, max_i |wrap(q_i - g_i)|
SUCCESS_SPEED = 0.25  # rad/s, max_i |q_i'|
OBS_SIZE = 22
VELOCITY_SCALE = 0.1


def wrap_error(q: jax.Array, goal: jax.Array) -> jax.Array:
  """`q - g` with the base yaw (joint 0) wrapped to [-pi, pi], as TASK_SPEC's success test.

  Args:
    q, goal: `[..., 3]` link angles and goal, rad.
  """
  e = q - goal
  return e.at[..., 0].set(dynamics.wrap_angle(e[..., 0]))


def success(q: jax.Array, qvel: jax.Array, goal: jax.Array) -> jax.Array:
  """TASK_SPEC's success test: `max|wrap(q - g)| < 0.05 rad` and `max|q'| < 0.25 rad/s`."""
  err = jnp.max(jnp.abs(wrap_error(q, goal)), axis=-1)
  return (err < SUCCESS_ANGLE) & (jnp.max(jnp.abs(qvel), axis=-1) < SUCCESS_SPEED)


PAPER_REWARD_MIN_DISTANCE = 1e-6
"""rad: the only guard of the paper's reward, `1 / max(x, 1e-6)` (at most 1e6 at the goal)."""


def paper_reward(error: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Eq. (3) of Clark, Guan and Kamat, as written: `r = 1/x + h(x)`, `x = sum_i |q_i - g_i|`,
  `h(x) = 2.5 - x` for `x <= 2.5`, else 0 (TASK_SPEC). The `1/x` term is unbounded near the goal
  (the reproduction studies its effect); the only guard is `x >= PAPER_REWARD_MIN_DISTANCE`.

  Args:
    error: `[3]` link-angle error `wrap(q - g)` (the base yaw wrapped, as the success test).

  Returns:
    `(reward, terms)`, terms `distance` (x, rad), `inverse` (1 / x) and `linear` (h(x)).
  """
  x = jnp.sum(jnp.abs(error))
  inverse = 1.0 / jnp.maximum(x, PAPER_REWARD_MIN_DISTANCE)
  linear = jnp.where(x <= 2.5, 2.5 - x, 0.0)
  return inverse + linear, {"distance": x, "inverse": inverse, "linear": linear}


@dataclasses.dataclass(frozen=True)
class RewardScales:
  """Scales of the `shaped` reward's raw terms; the reward is `sum_k scale_k * raw_k`.

  Every raw term is bounded, so the reward is too (in about [-3.2, 2]); each is logged as
  `metrics['reward/<term>']`.
  """

  error: float = -0.5
  """Raw: `||wrap(q - g)||_2` in rad (at most pi sqrt(3)); pulls from afar."""
  precision: float = 1.0
  """Raw: `exp(-||wrap(q - g)||^2 / 0.01)` in (0, 1]; sharpens the optimum near the goal."""
  velocity: float = -0.2
  """Raw: `tanh(||q'||^2 / 4)` in [0, 1); asks for rest."""
  torque: float = -0.05
  """Raw: mean squared motor torque over the torque limit, in [0, 1]."""
  success: float = 1.0
  """Raw: 1 while TASK_SPEC's success test holds."""

  def __post_init__(self):
    validate.every_field_real(self)  # any sign: a term can be a reward or a penalty


@dataclasses.dataclass(frozen=True)
class InsertRewardScales:
  """Scales of the `insert` task's shaped reward, `sum_k scale_k * raw_k` (each raw term bounded
  and logged as `metrics['reward/<term>']`; see `sea_jax.envs.insert`)."""

  distance: float = -2.0
  """Raw: distance of the sphere's centre from the hole's target point, m (at most ~0.2 here)."""
  precision: float = 1.0
  """Raw: `exp(-distance^2 / 0.03^2)` in (0, 1]."""
  velocity: float = -0.2
  """Raw: `tanh(||q'||^2 / 4)` in [0, 1)."""
  force: float = -1.0
  """Raw: `tanh(f / 100 N)` of the control step's peak contact normal force `f`."""
  torque: float = -0.05
  """Raw: mean squared motor torque over the torque limit, in [0, 1]."""
  success: float = 1.0
  """Raw: 1 while the insert success test holds."""

  def __post_init__(self):
    validate.every_field_real(self)  # any sign: a term can be a reward or a penalty


@dataclasses.dataclass(frozen=True)
class InsertConfig:
  """Settings of the `insert` task (used when `task='insert'`; see `sea_jax.envs.insert`)."""

  fixture: model_lib.InsertFixture = dataclasses.field(default_factory=model_lib.InsertFixture)
  """The sphere and the block with its hole (geometry, friction, optional wrist force sensor)."""
  offset_range: float = 0.03
  """Per episode the hole is displaced by an offset uniform in [-offset_range, offset_range] in x
  and in y, m (never observed). Frozen at 3 cm: at TASK_SPEC's first 2 cm the scripted descent
  onto the nominal hole still succeeded on 54% of the evaluation episodes (the rim guides the soft
  arm in); see `sea_jax.envs.insert`."""
  start_height: float = 0.1
  """The episode starts at rest with the sphere's centre this high above the nominal hole's
  mouth, m."""
  success_depth: float = 0.03
  """Success: at the last control step the sphere's centre is at least this far below the block's
  top face, m (and inside the hole, at rest, gently)."""
  max_contact_force: float = 100.0
  """Success: every contact normal force on the sphere during the episode stays below this, N."""
  reward_scales: InsertRewardScales = dataclasses.field(default_factory=InsertRewardScales)
  """Scales of the insert task's shaped reward."""

  def __post_init__(self):
    if not isinstance(self.fixture, model_lib.InsertFixture):
      raise ValueError(f"fixture: got {type(self.fixture).__name__}, expected "
                       "sea_jax.sim.model.InsertFixture")
    validate.real("offset_range", self.offset_range, low=0,
                  high=self.fixture.hole_half_width + self.fixture.wall_thickness, high_open=True)
    for name in ("start_height", "success_depth", "max_contact_force"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    if not self.success_depth < self.fixture.hole_depth:
      raise ValueError(f"success_depth: got {self.success_depth!r}, must be less than the hole's "
                       f"depth ({self.fixture.hole_depth} m)")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Static settings of the SEA env, validated on construction."""

  task: str = "reach"
  """`seed` (TASK_SPEC's fixed task of the paper), `reach` (random starts and goals),
  `reach-payload` (`reach` with an unknown upper-link mass and spring stiffness per episode) or
  `insert` (TASK_SPEC v2: a sphere into a hole displaced by an unknown offset; contacts, MJX)."""
  action_mode: str = "position"
  """`position` (link-angle references to an internal PD with gravity compensation) or `torque`."""
  reward: str = "shaped"
  """`shaped` (bounded, see RewardScales) or `paper` (eq. 3 of the source paper, `1/x + h(x)`,
  unbounded near the goal; see `paper_reward`)."""
  backend: Optional[str] = None
  """Physics backend: `fused` (elementwise JAX compiled from the same MjModel, the fast default on
  CPU, see sea_jax.sim.fused) or `mjx` (the reference, and the general path for any MJCF). None:
  the task's default, `mjx` for tasks with contacts (`insert`), which `fused` refuses, else
  `fused`."""
  arm: model_lib.ArmConfig = dataclasses.field(default_factory=model_lib.ArmConfig)
  """Physical parameters of the arm."""
  substeps: int = 10
  """Physics steps per control step (10 x 1 ms = 100 Hz control)."""
  episode_length: Optional[int] = None
  """Control steps per episode; None: the task's (seed 700, reach 500)."""
  reward_scales: RewardScales = dataclasses.field(default_factory=RewardScales)
  """Scales of the shaped reward's terms."""
  kp: float = 200.0
  """Proportional gain of the internal motor-side PD (position mode), Nm/rad."""
  kd: float = 40.0
  """Derivative gain of the internal motor-side PD (position mode), Nm s/rad."""
  max_speed: float = 500.0
  """Any joint speed above this (rad/s) counts as a numerical blow-up and ends the episode."""
  blowup_penalty: float = -10.0
  """Reward of the step on which the physics blew up."""
  insert: InsertConfig = dataclasses.field(default_factory=InsertConfig)
  """Settings of the `insert` task (ignored by the other tasks)."""
  observe_time: bool = True
  """Observe the elapsed fraction of the episode `t / T` (entry 21). False: the entry is held at
  0, so that the observation is stationary, a state feedback's; then a learner may train on
  episodes shorter than the task's (the agent configs' `episode_length`, a truncation it
  bootstraps through) and still meet, in the task's full-length evaluation, only observations it
  trained on. With the fraction observed, a shorter training time limit shows the policy
  fractions in evaluation it never saw (`sea_jax.agents.base.make_layout` warns)."""

  def __post_init__(self):
    validate.choice("task", self.task, TASKS)
    validate.choice("action_mode", self.action_mode, ACTION_MODES)
    validate.choice("reward", self.reward, REWARDS)
    if self.backend is not None:
      validate.choice("backend", self.backend, BACKENDS)
    if self.task in CONTACT_TASKS and self.physics_backend == "fused":
      raise ValueError(f"backend: got 'fused' for task {self.task!r}, whose contacts the fused "
                       "backend does not simulate; allowed 'mjx' (or None)")
    validate.integer("substeps", self.substeps, low=1)
    validate.integer("episode_length", self.episode_length, low=1, optional=True)
    for name in ("kp", "kd", "max_speed"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    validate.real("blowup_penalty", self.blowup_penalty)
    if not isinstance(self.observe_time, bool):
      raise ValueError(f"observe_time: got {self.observe_time!r}, expected True or False")
    if not isinstance(self.arm, model_lib.ArmConfig):
      raise ValueError(f"arm: got {type(self.arm).__name__}, expected sea_jax.sim.model.ArmConfig")
    if not isinstance(self.reward_scales, RewardScales):
      raise ValueError(f"reward_scales: got {type(self.reward_scales).__name__}, expected "
                       "sea_jax.envs.env.RewardScales")
    if not isinstance(self.insert, InsertConfig):
      raise ValueError(f"insert: got {type(self.insert).__name__}, expected InsertConfig")

  @property
  def physics_backend(self) -> str:
    """The backend in use: `backend`, or the task's default where it is None."""
    if self.backend is not None:
      return self.backend
    return "mjx" if self.task in CONTACT_TASKS else "fused"

  @property
  def horizon(self) -> int:
    """Control steps per episode."""
    return self.episode_length or TASK_EPISODE_LENGTH[self.task]

  @property
  def control_dt(self) -> float:
    return self.arm.timestep * self.substeps


@struct.dataclass
class SeaSystem:
  """Physical parameters that domain randomization varies (the env's `sys`).

  Attributes:
    stiffness: `[3]` spring stiffness K, Nm/rad.
    rotor_inertia: `[3, 3]` diagonal inertia of each rotor body, kg m^2.
    link_mass: `[3]` link masses, kg.
    link_inertia: `[3, 3]` diagonal inertia of each link body, kg m^2.
    rotor_damping: `[3]` rotor joint damping, Nm s/rad.
    link_damping: `[3]` link joint damping, Nm s/rad.
  """

  stiffness: jax.Array
  rotor_inertia: jax.Array
  link_mass: jax.Array
  link_inertia: jax.Array
  rotor_damping: jax.Array
  link_damping: jax.Array

  @classmethod
  def from_model(cls, m: mujoco.MjModel, arm: model_lib.ArmConfig) -> "SeaSystem":
    idx = model_lib.ArmIndex.from_model(m)
    f = lambda a: jnp.asarray(a, float)
    return cls(
        stiffness=f(arm.stiffness), rotor_inertia=f(m.body_inertia[idx.rotor_body]),
        link_mass=f(m.body_mass[idx.link_body]), link_inertia=f(m.body_inertia[idx.link_body]),
        rotor_damping=f(m.dof_damping[idx.theta_dof]), link_damping=f(m.dof_damping[idx.q_dof]))


class Outcome(NamedTuple):
  """An episode's outcome by its task's success test (`SeaEnv.final_outcome`)."""

  success: jax.Array  # [] bool, TASK_SPEC's success test of the task
  final_error: jax.Array  # [] the task's final error (seed, reach: rad; insert: m)
  peak_contact_force: jax.Array  # [] largest contact normal force over the episode, N


@functools.cache
def _jitted_step(module):
  """`jit(module.step)`, one per backend module for the whole process.

  Called inside an env step's trace, it is a nested `jit`: JAX traces the physics step once per
  model structure and input shapes and reuses the jaxpr (and, under `vmap`, its batched jaxpr)
  in every later trace, in any env of the same model; XLA inlines the call, so the compiled
  program computes the same values. A new env of a task traces its step in about half the time
  (the fused backend), a third (MJX).
  """
  return jax.jit(module.step)


def _per_env_jit(env: "SeaEnv", method):
  """`jit(method)` for one env, called as `fn(sys, *args)` with the env's `sys` passed in.

  Called inside a trace (an agent's chunk, an evaluation, a recording), it is a nested `jit`:
  JAX traces the env's reset or step once per input structure and shapes and reuses the jaxpr
  (under `vmap`, its batched jaxpr) in every later trace of the same env: the programs of a run
  (training chunk, initial state, evaluations, `eval`'s recordings) trace the env's own code
  once, not once each. XLA inlines the call; the compiled programs compute the same values.
  `env.sys` is an argument, not a constant captured at the first trace, because Brax's
  `DomainRandomizationVmapWrapper` sets it to a batched value while it traces: during the
  method's trace `env.sys` is the argument, and is restored afterwards.
  """
  def call(sys, *args):
    outer = env.sys
    env.sys = sys
    try:
      return method(*args)
    finally:
      env.sys = outer
  call.__name__ = call.__qualname__ = f"env{method.__name__}"  # env_step, env_reset
  return jax.jit(call)


class _Backend:
  """The physics backend: `mjx` or `fused`, both with MJX's `put_model`/`make_data`/`step`
  (`step`: the module's, behind a process-wide `jit`)."""

  def __init__(self, name: str, m: mujoco.MjModel):
    if name == "mjx":
      from mujoco import mjx
      self.module = mjx
    else:
      from sea_jax.sim import fused
      self.module = fused
    self.model = self.module.put_model(m)
    self.step = _jitted_step(self.module)
    # The reset template, made once, outside any trace: MJX's `make_data` places its arrays on
    # a device (`jax.device_put`), which an agent's init run eagerly (`shard_map` without
    # `jit`) refuses.
    self.data = self.module.make_data(self.model)

  def with_system(self, idx: model_lib.ArmIndex, sys: SeaSystem, linear: np.ndarray):
    """The backend model with `sys`'s parameters written in (traced values reach the step)."""
    mdl = self.model
    mass = mdl.body_mass.at[idx.link_body].set(sys.link_mass)
    inertia = (mdl.body_inertia.at[idx.rotor_body].set(sys.rotor_inertia)
               .at[idx.link_body].set(sys.link_inertia))
    damping = (mdl.dof_damping.at[idx.theta_dof].set(sys.rotor_damping)
               .at[idx.q_dof].set(sys.link_damping))
    # Linear springs are tendon stiffness; nonlinear ones are applied as forces (stiffness 0).
    stiffness = mdl.tendon_stiffness.at[idx.tendon].set(jnp.where(linear, sys.stiffness, 0.0))
    return mdl.replace(body_mass=mass, body_inertia=inertia, dof_damping=damping,
                       tendon_stiffness=stiffness)


class SeaEnv(Env):
  """TASK_SPEC's SEA arm tasks with Brax's env API (see the module docstring).

  Attributes:
    config: the env's static settings.
    mj_model: the compiled MuJoCo model (for native MuJoCo, rendering and tests).
    sys: the randomizable physical parameters (`SeaSystem`).
  """

  tasks: tuple[str, ...] = tuple(t for t in TASKS if t not in CONTACT_TASKS)
  """The tasks this class runs (`sea_jax.envs.make.make_env` picks the class for a task)."""

  def __init__(self, config: EnvConfig | None = None):
    self.config = config = config or EnvConfig()
    if config.task not in self.tasks:
      raise ValueError(f"task: got {config.task!r}, {type(self).__name__} runs {self.tasks}; "
                       "sea_jax.envs.make.make_env(config) builds the env of any task")
    self.mj_model = self.make_mj_model(config)
    self.index = model_lib.ArmIndex.from_model(self.mj_model)
    self.sys = SeaSystem.from_model(self.mj_model, config.arm)
    self.spring_law = config.arm.spring_law()
    self._linear = np.array([k == "linear" for k in self.spring_law.kind])
    self.geometry = model_lib.arm_geometry(self.mj_model)
    self.gains = classical.PDGains(kp=config.kp, kd=config.kd)
    self._backend = _Backend(config.physics_backend, self.mj_model)
    self._half_width = jnp.asarray(REACH_HALF_WIDTH, float)
    self._position_range = jnp.asarray(POSITION_RANGE, float)
    self._torque_limit = float(config.arm.torque_limit)
    self._reset_jit = _per_env_jit(self, self._reset)
    self._step_jit = _per_env_jit(self, self._step)

  # ------------------------------------------------------------------ Brax API
  @property
  def observation_size(self) -> int:
    return OBS_SIZE

  @property
  def action_size(self) -> int:
    return 3

  @property
  def backend(self) -> str:
    return self.config.physics_backend

  def make_mj_model(self, config: EnvConfig) -> mujoco.MjModel:
    """The task's compiled MuJoCo model (a hook: a task with a fixture adds it here)."""
    return model_lib.make_model(config.arm)

  def physics_step(self, physics, data):
    """One physics step of the backend (a hook: a task may also record per-step quantities in
    `data`, e.g. the insert task's peak contact force)."""
    return self._backend.step(physics, data)

  def final_outcome(self, state: State) -> "Outcome":
    """TASK_SPEC's outcome of an episode that ended in `state` (its last control step).

    Args:
      state: an unbatched state.

    Returns:
      The success test, the final error (here max_i |wrap(q_i - g_i)|, rad) and the episode's
      peak contact force (0: no contacts).
    """
    js = self.joint_state(state.pipeline_state)
    goal = state.info["goal"]
    return Outcome(success=success(js["q"], js["qvel"], goal),
                   final_error=jnp.max(jnp.abs(wrap_error(js["q"], goal))),
                   peak_contact_force=jnp.zeros((), js["q"].dtype))

  def privileged_path(self, state: State) -> jax.Array | None:
    """Link angles `[T+1, 3]` at the control steps of a path that solves the episode of a reset
    `state`, from what only a privileged controller knows (GPS's local controllers, an oracle
    baseline); None where the task's own reference, a quintic from the start to the goal (both
    in `state.info`), already is one (`seed`, `reach`, `reach-payload`). A hook: the insert task
    returns its descent onto the episode's displaced hole, which no observation reveals."""
    del state
    return None

  @property
  def dt(self) -> float:
    return self.config.control_dt

  @property
  def episode_length(self) -> int:
    return self.config.horizon

  def sample_task(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Start link angles and goal of one episode, `([3], [3])`."""
    if self.config.task == "seed":
      return jnp.asarray(SEED_START, float), jnp.asarray(SEED_GOAL, float)
    k0, k1 = jax.random.split(rng)
    box = lambda k: jax.random.uniform(k, (3,), minval=-self._half_width, maxval=self._half_width)
    return box(k0), box(k1)

  def sample_system(self, rng: jax.Array) -> SeaSystem:
    """The physical parameters of one `reach-payload` episode (TASK_SPEC v2), from `env.sys`.

    Upper link: mass and diagonal inertia times `m ~ U(PAYLOAD_MASS)` (1-3 kg on TASK_SPEC's
    1 kg link); springs: `K_i` times `k_i ~ U(PAYLOAD_STIFFNESS)`, independently per joint.
    """
    k_mass, k_stiff = jax.random.split(rng)
    m = jax.random.uniform(k_mass, (), minval=PAYLOAD_MASS[0], maxval=PAYLOAD_MASS[1])
    k = jax.random.uniform(k_stiff, (3,), minval=PAYLOAD_STIFFNESS[0], maxval=PAYLOAD_STIFFNESS[1])
    sys = self.sys
    return sys.replace(stiffness=sys.stiffness * k, link_mass=sys.link_mass.at[2].multiply(m),
                       link_inertia=sys.link_inertia.at[2].multiply(m))

  def reset(self, rng: jax.Array) -> State:
    return self._reset_jit(self.sys, rng)

  def step(self, state: State, action: jax.Array) -> State:
    return self._step_jit(self.sys, state, action)

  def _reset(self, rng: jax.Array) -> State:
    """`reset`'s computation (a hook: a task that samples more per episode, e.g. the insert
    task's hole offset, overrides this), run behind the env's nested `jit` (`_per_env_jit`)."""
    q0, goal = self.sample_task(rng)
    if self.config.task == "reach-payload":
      # fold_in: the start and goal stay those of `reach` for the same key.
      return self.reset_to(q0, goal, self.sample_system(jax.random.fold_in(rng, 2)))
    return self.reset_to(q0, goal)

  def reset_to(self, q0: jax.Array, goal: jax.Array, sys: SeaSystem | None = None) -> State:
    """Resets to given start link angles (motors at the same angles, at rest) and goal.

    Args:
      q0: `[3]` start link angles, rad.
      goal: `[3]` goal, rad.
      sys: this episode's physical parameters, kept in `info['sys']` and used by every step in
        place of `env.sys`; None: `env.sys` (and no `info['sys']`).
    """
    idx = self.index
    data = self._backend.data
    qpos = data.qpos.at[idx.q_qpos].set(q0).at[idx.theta_qpos].set(q0)
    data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel))
    zeros = jnp.zeros(3)
    info = {"goal": goal, "start": q0, "ctrl": zeros, "q_ref": q0}
    if sys is not None:
      info["sys"] = sys
    obs = self._observe(data, goal, sys)
    metrics = self._metrics(data, goal, zeros, jnp.zeros(()), jnp.zeros(()), jnp.zeros(()),
                            self._reward_terms(data, goal, zeros)[1])
    return State(pipeline_state=data, obs=obs, reward=jnp.zeros(()), done=jnp.zeros(()),
                 metrics=metrics, info=info)

  def _step(self, state: State, action: jax.Array) -> State:
    """`step`'s computation, run behind the env's nested `jit` (`_per_env_jit`)."""
    cfg, idx = self.config, self.index
    goal = state.info["goal"]
    bad_action = jnp.sum(~jnp.isfinite(action)).astype(float)
    a = jnp.clip(jnp.nan_to_num(action, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    clipped = jnp.sum(jnp.isfinite(action) & (jnp.abs(action) > 1.0)).astype(float)

    sys = state.info.get("sys", self.sys)  # the episode's own parameters, where it has them
    physics = self._backend.with_system(idx, sys, self._linear)
    law = self.spring_law.replace(stiffness=sys.stiffness)
    if cfg.action_mode == "torque":
      q_ref = state.info["q_ref"]
      ref = None
      fixed_ctrl = self._torque_limit * a
    else:
      q_ref = self._position_range * a
      ref = classical.motor_reference(self.geometry, self.spring_law, q_ref)

    def substep(data, _):
      theta, thetad = data.qpos[idx.theta_qpos], data.qvel[idx.theta_dof]
      if ref is None:
        ctrl = fixed_ctrl
      else:
        ctrl = classical.motor_pd(self.gains, ref, theta, thetad)
        ctrl = jnp.clip(ctrl, -self._torque_limit, self._torque_limit)
      data = data.replace(ctrl=data.ctrl.at[idx.actuator].set(ctrl))
      if not self._linear.all():
        tau_s = dynamics.spring_torque(law, theta - data.qpos[idx.q_qpos])
        tau_s = jnp.where(self._linear, 0.0, tau_s)
        qfrc = (jnp.zeros_like(data.qvel).at[idx.q_dof].set(tau_s)
                .at[idx.theta_dof].set(-tau_s))
        data = data.replace(qfrc_applied=qfrc)
      qpos = data.qpos
      data = self.physics_step(physics, data)
      if cfg.arm.velocity_clamp is not None:  # the PyBullet defect reproduction only
        # As PyBullet, the clamped speed is the one that moves the joints: in semi-implicit
        # Euler qpos' = qpos + dt qvel', so the step is redone with qvel' clipped (hinges only).
        qvel = jnp.clip(data.qvel, -cfg.arm.velocity_clamp, cfg.arm.velocity_clamp)
        data = data.replace(qvel=qvel, qpos=qpos + cfg.arm.timestep * qvel)
      return data, ctrl

    # The carry batched from the start (its ctrl and qacc become batched in the body): under
    # vmap the substep, the physics step, is then batched once, not once per pass.
    data, ctrls = jax.lax.scan(substep, batching.batched_like(state.pipeline_state, a[0]), None,
                               length=cfg.substeps)
    ctrl = ctrls[-1]

    ok = (jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
          & (jnp.max(jnp.abs(data.qvel)) < cfg.max_speed))
    # On a blow-up keep the last finite state, so no NaN reaches an observation or a reward.
    data = jax.tree.map(lambda new, old: jnp.where(ok, new, old), data, state.pipeline_state)
    ctrl = jnp.where(ok, ctrl, 0.0)
    reward, terms = self._reward_terms(data, goal, ctrl)
    reward = jnp.where(ok, reward, cfg.blowup_penalty)
    blowup = (~ok).astype(float)
    done = jnp.maximum(state.done, blowup)
    info = {**state.info, "ctrl": ctrl, "q_ref": q_ref}
    # Keep metrics that wrappers added (Brax's EvalWrapper adds 'reward').
    metrics = {**state.metrics,
               **self._metrics(data, goal, ctrl, blowup, bad_action, clipped, terms)}
    # Belt and braces: a state that was already non-finite (set from outside) still yields a
    # finite observation.
    obs = jnp.nan_to_num(self._observe(data, goal, state.info.get("sys")), nan=0.0, posinf=0.0, neginf=0.0)
    return state.replace(pipeline_state=data, obs=obs, reward=reward,
                         done=done, metrics=metrics, info=info)

  # ------------------------------------------------------------------ pieces
  def step_index(self, data) -> jax.Array:
    """Control steps since the episode's reset, from the physics time."""
    return jnp.round(data.time / self.config.control_dt).astype(jnp.int32)

  def joint_state(self, data) -> dict[str, jax.Array]:
    """Link and motor angles and velocities, `[3]` each, from the physics state."""
    idx = self.index
    return {"q": data.qpos[idx.q_qpos], "qvel": data.qvel[idx.q_dof],
            "theta": data.qpos[idx.theta_qpos], "thetavel": data.qvel[idx.theta_dof]}

  def spring_torques(self, data, sys: SeaSystem | None = None) -> jax.Array:
    """`[3]` spring torques on the links, `spring(theta - q)`, with the stiffness of `sys`
    (an episode's `info['sys']`) or else this env's."""
    s = self.joint_state(data)
    sys = self.sys if sys is None else sys
    return dynamics.spring_torque(self.spring_law.replace(stiffness=sys.stiffness),
                                  s["theta"] - s["q"])

  def _observe(self, data, goal: jax.Array, sys: SeaSystem | None = None) -> jax.Array:
    s = self.joint_state(data)
    q = s["q"]
    frac = self.step_index(data).astype(float) / self.config.horizon
    if not self.config.observe_time:
      frac = jnp.zeros_like(frac)
    sin_q, cos_q = scalar.sincos(q)  # vectorized polynomials; XLA:CPU's sin/cos are libm calls
    return jnp.concatenate([
        wrap_error(q, goal), sin_q, cos_q, VELOCITY_SCALE * s["qvel"],
        self.spring_torques(data, sys) / self._torque_limit, VELOCITY_SCALE * s["thetavel"],
        goal / self._half_width, frac[None],
    ])

  def _reward_terms(self, data, goal, ctrl) -> tuple[jax.Array, dict[str, jax.Array]]:
    s = self.joint_state(data)
    e = wrap_error(s["q"], goal)
    if self.config.reward == "paper":
      return paper_reward(e)
    sq = jnp.sum(e**2)
    terms = {
        "error": jnp.sqrt(sq),
        "precision": jnp.exp(-sq / 0.01),
        "velocity": jnp.tanh(jnp.sum(s["qvel"]**2) / 4.0),
        "torque": jnp.mean((ctrl / self._torque_limit)**2),
        "success": success(s["q"], s["qvel"], goal).astype(float),
    }
    scales = dataclasses.asdict(self.config.reward_scales)
    return sum(scales[k] * v for k, v in terms.items()), terms

  def _metrics(self, data, goal, ctrl, blowup, bad_action, clipped, terms) -> dict[str, jax.Array]:
    """The step's metrics: the task's (`task_metrics`), then the action's and the reward's."""
    metrics = self.task_metrics(data, goal)
    metrics.update({"max_torque": jnp.max(jnp.abs(ctrl)), "blowup": blowup,
                    "bad_action": bad_action, "clipped_action": clipped})
    metrics.update({f"reward/{k}": v for k, v in terms.items()})
    return metrics

  def task_metrics(self, data, goal) -> dict[str, jax.Array]:
    """The task's metrics of a step (a hook: a task with another success test gives its own).

    Per step; Brax's evaluator sums these over an episode, so the last-step-only ones (`success`,
    `final_error`) sum to the episode's TASK_SPEC outcome.
    """
    s = self.joint_state(data)
    err = jnp.abs(wrap_error(s["q"], goal))
    ok = success(s["q"], s["qvel"], goal).astype(float)
    last = (self.step_index(data) >= self.config.horizon).astype(float)
    return {"success": ok * last, "final_error": jnp.max(err) * last, "within_tolerance": ok,
            "max_error": jnp.max(err), "error_0": err[0], "error_1": err[1], "error_2": err[2]}
