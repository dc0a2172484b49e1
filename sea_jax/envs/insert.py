"""TASK_SPEC v2's `insert` task: a sphere on the arm into a hole it cannot see, felt through the springs.

`InsertEnv(EnvConfig(task="insert"))` (or `make.make_env(config)`) is a `SeaEnv` whose model has
the fixture of `sea_jax.sim.model.InsertFixture`: a sphere (radius 2 cm, 0.1 kg) at the upper
link's tip and a block with a square hole, the only pair of things that collide (MuJoCo's default
soft contacts, friction 1). Physics on MJX (the fused backend refuses contacts); 1 ms steps,
100 Hz control, both action modes of `SeaEnv`.

Frozen values (TASK_SPEC v2 `insert`, calibrated on TASK_SPEC's 256 evaluation episodes; the
measured baselines are in README's "The insert task"):

| what | value |
|---|---|
| hole | square, half-width 2.6 cm (6 mm clearance around the sphere), 6 cm deep, top face at z = 0.5 m, nominal axis at (1.3, 0) m |
| offset | per episode, uniform in [-3, 3] cm in x and in y (from the episode's key; never observed); widened from TASK_SPEC's first +-2 cm, at which the scripted descent onto the nominal hole succeeded on 54% of the episodes |
| start | at rest, the sphere's centre 10 cm above the nominal hole's mouth (inverse kinematics, elbow up; motors at the link angles) |
| episode | 3 s = 300 control steps |

Success of an episode (`success`): at the last control step the sphere's centre is at least 3 cm
below the block's top face, inside the hole's square (a sphere that went round the block is not
inserted), and max_i |q_i'| < 0.25 rad/s; and over the whole episode every contact normal force on
the sphere stays below 100 N. The contact force is MuJoCo's own (`sea_jax.sim.contact`, from the
constraint forces), taken at every physics step: `data.userdata[0]` carries the episode's peak
(the success test reads it), `userdata[1]` the current control step's.

Observation (`[25]`, or `[28]` with the wrist sensor): `SeaEnv`'s 22 entries (with the goal
`g` = the link angles that rest the sphere on the nominal hole's floor, the same every episode),
then

| slice | quantity |
|---|---|
| 22:25 | the sphere's position from forward kinematics of the link angles, relative to the nominal hole's mouth, / 0.1 m |
| 25:28 | (with `InsertFixture(wrist_sensor=True)`) the wrist force sensor, N / 10 |

The hole's offset is never observed: it lives in `state.info["offset"]` and in the block's
`mocap_pos`, which only the reward, the metrics and the success test read.

Reward (`shaped`; `InsertRewardScales`): the distance of the sphere from the target (the hole's
floor under the displaced axis), a precision bonus near it, the joint speed, the control step's
peak contact force, the motor torque and the success test; `paper` is not defined for this task
(it is a distance in joint space to a goal the hole's offset moves) and is refused.

Baselines (env policies, `position` mode): `make_descent_policy` (a scripted straight descent
through the internal position controller, onto the nominal hole or, as an oracle, onto the
displaced one), `make_dmp_policy` (a DMP fit to the shipped demonstration, replayed), and
`record_demonstration` / `load_demonstration` (the shipped `data/insert_demo.npz`: the scripted
descent into the nominal hole, the measured link angles at 100 Hz).
"""

from __future__ import annotations

import importlib.resources
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State

from sea_jax.control import classical, dmp
from sea_jax.envs import env as env_lib
from sea_jax.sim import contact, dynamics, model as model_lib

TIP_SCALE = 0.1
"""m: the observed tip position is relative to the nominal hole's mouth, in units of 10 cm."""
FORCE_SCALE = 10.0
"""N: the observed wrist force is in units of 10 N."""
DEMO_FILE = "insert_demo.npz"
"""The shipped demonstration in `sea_jax/envs/data/`."""
NUM_USERDATA = 2  # data.userdata: [episode's peak contact force, control step's peak], N


def demo_path() -> str:
  """Path of the shipped demonstration (`sea_jax/envs/data/insert_demo.npz`)."""
  return str(importlib.resources.files("sea_jax.envs") / "data" / DEMO_FILE)


def solve_ik(geom: dynamics.ArmGeometry, body: int, target: jax.Array, q_init: jax.Array,
             iterations: int = 8) -> jax.Array:
  """Link angles that put body `body`'s frame at `target`: Newton's method on forward kinematics.

  `q <- q - J(q)^-1 (p(q) - target)` with `p = dynamics.body_position`, `J = dp/dq` (`[3, 3]`:
  three link angles for a point in space). Pure and jittable; which of the arm's solutions it
  finds is set by `q_init` (start elbow up for elbow up).

  Args:
    geom: the arm's geometry.
    body: body id (static).
    target: `[3]` world position, m.
    q_init: `[3]` first guess.
    iterations: Newton steps (static).

  Returns:
    `[3]` link angles.
  """
  fk = lambda q: dynamics.body_position(geom, q, body)

  def newton(q, _):
    err = fk(q) - target
    return q - jnp.linalg.solve(jax.jacfwd(fk)(q), err), None

  return jax.lax.scan(newton, jnp.asarray(q_init, float), None, length=iterations)[0]


_solve_ik_jit = jax.jit(solve_ik, static_argnames=("body", "iterations"))


def success(tip: jax.Array, qvel: jax.Array, hole_xy: jax.Array, peak_force: jax.Array,
            config: env_lib.InsertConfig) -> jax.Array:
  """The insert task's success test (module docstring) at an episode's last control step.

  Args:
    tip: `[..., 3]` the sphere's centre, m.
    qvel: `[..., 3]` link velocities, rad/s.
    hole_xy: `[..., 2]` the (displaced) hole's axis, m.
    peak_force: `[...]` the episode's largest contact normal force on the sphere, N.
    config: the task's settings (thresholds and fixture).

  Returns:
    `[...]` bool.
  """
  fx = config.fixture
  inside = jnp.max(jnp.abs(tip[..., :2] - hole_xy), axis=-1) < fx.hole_half_width
  deep = tip[..., 2] <= fx.top_height - config.success_depth
  still = jnp.max(jnp.abs(qvel), axis=-1) < env_lib.SUCCESS_SPEED
  gentle = peak_force < config.max_contact_force
  return inside & deep & still & gentle


def make_mj_model(config: env_lib.EnvConfig) -> mujoco.MjModel:
  """The insert task's model: the arm with `config.insert.fixture`, and the env's userdata slots."""
  spec = model_lib.make_spec(config.arm, fixture=config.insert.fixture)
  spec.nuserdata = NUM_USERDATA
  return spec.compile()


class InsertEnv(env_lib.SeaEnv):
  """TASK_SPEC v2's `insert` task with Brax's env API (see the module docstring).

  Attributes (besides `SeaEnv`'s):
    start_q: `[3]` link angles of the start (the sphere 10 cm above the nominal hole).
    mouth: `[3]` the nominal hole's mouth (its axis at the top face), m.
    target: `[3]` where the sphere rests on the nominal hole's floor, m.
  """

  tasks = ("insert",)

  def __init__(self, config: env_lib.EnvConfig | None = None):
    config = config or env_lib.EnvConfig(task="insert")
    if config.reward == "paper":
      raise ValueError("reward: got 'paper' for task 'insert', allowed 'shaped' (the paper's "
                       "reward is a joint-space distance to a fixed goal)")
    super().__init__(config)
    ins, fx = config.insert, config.insert.fixture
    m = self.mj_model
    self.ball_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, model_lib.BALL_BODY)
    block = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, model_lib.BLOCK_BODY)
    self.block_mocap = int(m.body_mocapid[block])
    self._block_pos = np.asarray(m.body_pos[block], float)  # mocap_pos of the nominal hole
    hx, hy = fx.hole_xy
    self.mouth = np.array([hx, hy, fx.top_height])
    self.target = np.array([hx, hy, fx.top_height - fx.hole_depth + fx.sphere_radius])
    self.start_tip = self.mouth + np.array([0.0, 0.0, ins.start_height])
    self.start_q = self.inverse_kinematics(self.start_tip, elbow_up_guess(self.start_tip))
    self.goal_q = self.inverse_kinematics(self.target, self.start_q)
    for name, q, p in (("start", self.start_q, self.start_tip), ("target", self.goal_q, self.target)):
      reached = np.asarray(self.tip_position(jnp.asarray(q)))
      if not (np.all(np.isfinite(q)) and np.linalg.norm(reached - p) < 1e-4 and q[2] > 0):
        raise ValueError(f"insert: the {name} position {p.tolist()} is out of the arm's reach "
                         "(elbow up)")
    self._wrist = None
    self._descent = None  # `descent_plan`'s (tip, q), made when first needed
    if fx.wrist_sensor:
      sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, model_lib.WRIST_SENSOR)
      self._wrist = int(m.sensor_adr[sid])

  # ------------------------------------------------------------------ hooks of SeaEnv
  def make_mj_model(self, config: env_lib.EnvConfig) -> mujoco.MjModel:
    return make_mj_model(config)

  def physics_step(self, physics, data):
    # Before the step: a control step's first physics step restarts the control step's record.
    phase = jnp.round(data.time / self.config.arm.timestep).astype(jnp.int32) % self.config.substeps
    data = super().physics_step(physics, data)
    f = contact.max_normal_force(physics, data)
    step_peak = jnp.where(phase == 0, f, jnp.maximum(data.userdata[1], f))
    return data.replace(userdata=data.userdata.at[0].max(f).at[1].set(step_peak))

  @property
  def observation_size(self) -> int:
    return env_lib.OBS_SIZE + 3 + (3 if self._wrist is not None else 0)

  def final_outcome(self, state: State) -> env_lib.Outcome:
    """The insert success test; the final error is how far the sphere's centre still is above
    the success depth, m (0 when deep enough)."""
    data = state.pipeline_state
    tip = self.tip_position(data.qpos[self.index.q_qpos])
    ok = success(tip, data.qvel[self.index.q_dof], self.hole_xy(data), data.userdata[0],
                 self.config.insert)
    return env_lib.Outcome(success=ok, final_error=self._shortfall(tip),
                           peak_contact_force=data.userdata[0])

  # ------------------------------------------------------------------ episodes
  def sample_offset(self, rng: jax.Array) -> jax.Array:
    """`[2]` the episode's hole offset (x, y), uniform in [-offset_range, offset_range], m."""
    r = self.config.insert.offset_range
    return jax.random.uniform(rng, (2,), minval=-r, maxval=r)

  def sample_task(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    return jnp.asarray(self.start_q, float), jnp.asarray(self.goal_q, float)

  def _reset(self, rng: jax.Array) -> State:
    return self.reset_to(*self.sample_task(rng), offset=self.sample_offset(rng))

  def reset_to(self, q0: jax.Array, goal: jax.Array, offset: jax.Array | None = None) -> State:
    """Resets to given link angles (at rest, motors alike), goal and hole offset `[2]` (default 0)."""
    state = super().reset_to(q0, goal)
    offset = jnp.zeros(2) if offset is None else jnp.asarray(offset, float)
    data = state.pipeline_state
    block = jnp.asarray(self._block_pos, data.mocap_pos.dtype).at[:2].add(offset)
    data = data.replace(mocap_pos=data.mocap_pos.at[self.block_mocap].set(block))
    zeros, zero = jnp.zeros(3), jnp.zeros(())
    metrics = self._metrics(data, goal, zeros, zero, zero, zero,
                            self._reward_terms(data, goal, zeros)[1])
    return state.replace(pipeline_state=data, metrics=metrics,
                         info={**state.info, "offset": offset})

  # ------------------------------------------------------------------ pieces
  def tip_position(self, q: jax.Array) -> jax.Array:
    """`[3]` the sphere's centre at link angles `q` `[3]` (forward kinematics), m."""
    return dynamics.body_position(self.geometry, q, self.ball_body)

  def inverse_kinematics(self, target, q_init) -> np.ndarray:
    """Host: `[3]` link angles that put the sphere's centre at `target` `[3]` (from `q_init`)."""
    return np.asarray(_solve_ik_jit(self.geometry, self.ball_body, jnp.asarray(target, float),
                                    jnp.asarray(q_init, float), iterations=20))

  def privileged_path(self, state: State) -> jax.Array:
    """`[T+1, 3]` link angles of the descent onto the episode's displaced hole: the oracle
    baseline's path (`make_descent_policy(oracle=True)`: `descent_plan`'s sphere path shifted
    by `state.info["offset"]`, by inverse kinematics from the nominal path's angles), which
    GPS's local controllers may follow since they act for one known episode."""
    if self._descent is None:
      with jax.ensure_compile_time_eval():  # host work, also when first called under a trace
        plan = descent_plan(self)
      self._descent = plan  # host arrays: no tracer is kept
    tips, qs = (jnp.asarray(a, float) for a in self._descent)
    return jax.vmap(lambda p, q: shifted_links(self, p, q, state.info["offset"]))(tips, qs)

  def hole_xy(self, data) -> jax.Array:
    """`[2]` the (displaced) hole's axis, from the block's mocap position, m."""
    return data.mocap_pos[self.block_mocap, :2]

  def _shortfall(self, tip: jax.Array) -> jax.Array:
    ins = self.config.insert
    return jnp.maximum(tip[2] - (ins.fixture.top_height - ins.success_depth), 0.0)

  def _observe(self, data, goal: jax.Array, sys: env_lib.SeaSystem | None = None) -> jax.Array:
    tip = self.tip_position(data.qpos[self.index.q_qpos])
    parts = [super()._observe(data, goal, sys), (tip - jnp.asarray(self.mouth, tip.dtype)) / TIP_SCALE]
    if self._wrist is not None:
      parts.append(data.sensordata[self._wrist:self._wrist + 3] / FORCE_SCALE)
    return jnp.concatenate(parts)

  def _target(self, data) -> jax.Array:
    return jnp.concatenate([self.hole_xy(data), jnp.asarray(self.target[2:], data.qpos.dtype)])

  def _now_success(self, data) -> jax.Array:
    tip = self.tip_position(data.qpos[self.index.q_qpos])
    return success(tip, data.qvel[self.index.q_dof], self.hole_xy(data), data.userdata[0],
                   self.config.insert)

  def _reward_terms(self, data, goal, ctrl) -> tuple[jax.Array, dict[str, jax.Array]]:
    tip = self.tip_position(data.qpos[self.index.q_qpos])
    dist = jnp.linalg.norm(tip - self._target(data))
    terms = {
        "distance": dist,
        "precision": jnp.exp(-dist**2 / 0.03**2),
        "velocity": jnp.tanh(jnp.sum(data.qvel[self.index.q_dof]**2) / 4.0),
        "force": jnp.tanh(data.userdata[1] / self.config.insert.max_contact_force),
        "torque": jnp.mean((ctrl / self._torque_limit)**2),
        "success": self._now_success(data).astype(float),
    }
    scales = self.config.insert.reward_scales
    return sum(getattr(scales, k) * v for k, v in terms.items()), terms

  def task_metrics(self, data, goal) -> dict[str, jax.Array]:
    del goal  # the hole, displaced per episode, is the goal here
    tip = self.tip_position(data.qpos[self.index.q_qpos])
    ok = self._now_success(data).astype(float)
    last = (self.step_index(data) >= self.config.horizon).astype(float)
    top = self.config.insert.fixture.top_height
    # Per step; the last-step-only ones sum over an episode to its outcome (as SeaEnv's).
    return {"success": ok * last, "final_error": self._shortfall(tip) * last,
            "peak_contact_force": data.userdata[0] * last, "within_tolerance": ok,
            "depth": top - tip[2], "lateral_error": jnp.linalg.norm(tip[:2] - self.hole_xy(data)),
            "contact_force": data.userdata[1]}


def elbow_up_guess(tip: np.ndarray) -> np.ndarray:
  """Host: a first guess of elbow-up link angles for a sphere at `tip` `[3]` in front of the arm
  (planar two-link inverse kinematics with TASK_SPEC's 1 m links; `solve_ik` refines it)."""
  x, y, z = (float(v) for v in tip)
  rho, h = math.hypot(x, y), z - 1.0
  d = min(math.hypot(rho, h), 1.999)
  beta = math.acos(d / 2)
  return np.array([math.atan2(y, x), math.atan2(rho, h) - beta, 2 * beta])


# --------------------------------------------------------------------------------------------
# Baselines as env policies (position mode).
# --------------------------------------------------------------------------------------------


class DescentPlan(NamedTuple):
  """A scripted descent: the sphere's path over the episode and its nominal link angles."""

  tip: np.ndarray  # [T + 1, 3] the sphere's reference at control steps 0..T, nominal hole, m
  q: np.ndarray  # [T + 1, 3] link angles of that path (inverse kinematics)


def descent_plan(env: InsertEnv, duration: float = 2.0, press: float = 0.01) -> DescentPlan:
  """Host: a straight vertical descent of the sphere from the start onto the nominal hole's floor.

  The sphere's reference goes down along the nominal hole's axis by a quintic (minimum-jerk)
  profile over `duration` seconds, to `press` below where it would rest on the hole's floor, and
  stays there (pressing with the position controller's small Cartesian stiffness, a few N).

  Args:
    env: the insert env.
    duration: s.
    press: m.
  """
  n = env.episode_length
  t = np.arange(n + 1) * env.dt
  end = env.target - np.array([0.0, 0.0, press])
  s = np.asarray(classical.quintic(jnp.zeros(1), jnp.ones(1), jnp.asarray(t), duration))
  tip = env.start_tip + s * (end - env.start_tip)
  ik = jax.jit(jax.vmap(lambda p, q: solve_ik(env.geometry, env.ball_body, p, q, 20),
                        in_axes=(0, None)))
  q = np.asarray(ik(jnp.asarray(tip, float), jnp.asarray(env.start_q, float)))
  return DescentPlan(tip=tip, q=q)


def make_descent_policy(env: InsertEnv, plan: DescentPlan | None = None, oracle: bool = False):
  """The scripted descent as a policy of a `position`-mode `InsertEnv`.

  Args:
    env: the env (`action_mode='position'`).
    plan: the descent (`descent_plan(env)` by default).
    oracle: aim at the displaced hole (the policy reads `state.info["offset"]`, which no
      observation holds: an upper bound on what feedback can do), instead of the nominal one.

  Returns:
    `policy(state) -> action [3]`, unbatched and pure (for `evaluation.state_policy`).
  """
  _check_position_mode(env, "make_descent_policy")
  plan = plan or descent_plan(env)
  tips = jnp.asarray(plan.tip, float)
  qs = jnp.asarray(plan.q, float)
  last = qs.shape[0] - 1
  scale = jnp.asarray(env_lib.POSITION_RANGE, float)

  def policy(state) -> jax.Array:
    k = jnp.minimum(env.step_index(state.pipeline_state) + 1, last)  # the step ahead
    q_ref = shifted_links(env, tips[k], qs[k], state.info["offset"]) if oracle else qs[k]
    return q_ref / scale

  return policy


def shifted_links(env: InsertEnv, tip: jax.Array, q: jax.Array, offset: jax.Array) -> jax.Array:
  """`[3]` link angles that put the sphere at `tip` `[3]` shifted by the hole's `offset` `[2]`
  (Newton from `q`, the angles at `tip`: 3 steps suffice for the few-cm shift)."""
  target = tip.at[:2].add(jnp.asarray(offset, tip.dtype))
  return solve_ik(env.geometry, env.ball_body, target, q, iterations=3)


def _check_position_mode(env, who: str) -> None:
  if env.config.action_mode != "position":
    raise ValueError(f"{who}: env action_mode is {env.config.action_mode!r}, the baseline drives "
                     "the 'position' mode")


def record_demonstration(env: InsertEnv, plan: DescentPlan | None = None) -> dmp.Demonstration:
  """The scripted descent into the nominal hole (offset 0), run in `env`: the demonstration.

  Returns:
    `t [T + 1]` s and the measured link angles `q [T + 1, 3]` at every control step.
  """
  policy = make_descent_policy(env, plan)

  def run():
    state = env.reset_to(jnp.asarray(env.start_q, float), jnp.asarray(env.goal_q, float))

    def body(s, _):
      s = env.step(s, policy(s))
      return s, s.pipeline_state.qpos[env.index.q_qpos]

    return state.pipeline_state.qpos[env.index.q_qpos], jax.lax.scan(
        body, state, None, length=env.episode_length)[1]

  q0, qs = jax.jit(run)()
  q = np.concatenate([np.asarray(q0)[None], np.asarray(qs)])
  return dmp.Demonstration(t=np.arange(q.shape[0]) * env.dt, q=q)


def write_demonstration(path: str | None = None, env: InsertEnv | None = None) -> str:
  """Host, not pure: records the demonstration and saves it with `dmp.save_demo`; returns the path."""
  env = env or InsertEnv(env_lib.EnvConfig(task="insert"))
  demo = record_demonstration(env)
  path = path or demo_path()
  dmp.save_demo(path, demo.t, demo.q)
  return path


def load_demonstration(path: str | None = None) -> dmp.Demonstration:
  """The shipped demonstration (or the one at `path`), validated by `dmp.load_demo`."""
  return dmp.load_demo(path or demo_path())


def make_dmp_policy(env: InsertEnv, params: dmp.DMPParams | None = None):
  """A DMP replayed through the internal position controller, as a `position`-mode policy.

  The DMP (by default `dmp.fit` to the shipped demonstration) is rolled out once at the control
  step from the episode's start; its sample for the step ahead is the link reference.

  Returns:
    `policy(state) -> action [3]`, unbatched and pure.
  """
  _check_position_mode(env, "make_dmp_policy")
  if params is None:
    params = dmp.fit(*load_demonstration())
  params = params.replace(q0=jnp.asarray(env.start_q, jnp.float32))
  ref = dmp.rollout(params, env.episode_length + 1, env.dt).q
  scale = jnp.asarray(env_lib.POSITION_RANGE, float)

  def policy(state) -> jax.Array:
    k = jnp.minimum(env.step_index(state.pipeline_state) + 1, env.episode_length)
    return ref[k].astype(scale.dtype) / scale

  return policy
