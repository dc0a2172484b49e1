"""The SEA arm's MuJoCo model: the MJCF in `sea_jax/sim/xml/`, with physical parameters set from Python.

`ArmConfig` holds every physical parameter of TASK_SPEC's "seed" preset; `make_model(arm)` loads
`xml/sea_arm.xml` and overrides them through `mujoco.MjSpec`, so that nothing needs editing in XML.
Body, joint, tendon and actuator ids are looked up by name (`ArmIndex`), never hard-coded.

`make_model(arm, fixture=InsertFixture())` is the variant of TASK_SPEC's v2 `insert` task: a sphere
at the upper link's tip and a block with a square hole (`InsertFixture`, `add_insert_fixture`), the
only pair of things in the model that collide. Without a fixture the model is the arm alone, exactly
as before (a test compares the compiled models bit for bit).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
from typing import Sequence

import mujoco
import numpy as np

from sea_jax.sim import dynamics
from sea_jax.sim import validate

NUM_JOINTS = 3
ROTOR_BODIES = ("rotor1", "rotor2", "rotor3")
LINK_BODIES = ("link1", "link2", "link3")
MOTOR_JOINTS = ("theta1", "theta2", "theta3")
LINK_JOINTS = ("q1", "q2", "q3")
SPRING_TENDONS = ("spring1", "spring2", "spring3")
ACTUATORS = ("motor1", "motor2", "motor3")


def xml_path(name: str = "sea_arm.xml") -> str:
  """Path of a model file shipped in `sea_jax/sim/xml/`."""
  return str(importlib.resources.files("sea_jax.sim") / "xml" / name)


@dataclasses.dataclass(frozen=True)
class ArmConfig:
  """Physical parameters of the 3-DOF SEA arm (defaults: TASK_SPEC's seed preset).

  Per-joint tuples are ordered base yaw, shoulder pitch, elbow pitch.
  """

  stiffness: tuple[float, float, float] = (500.0, 537.0, 521.0)
  """Spring stiffness K per joint, Nm/rad (> 0)."""
  spring_kind: tuple[str, str, str] = ("linear", "linear", "linear")
  """Spring law per joint: linear, hardening, softening or deadzone (see dynamics.SpringLaw)."""
  spring_param: tuple[float, float, float] = (0.0, 0.0, 0.0)
  """Second spring parameter per joint (hardening: Nm/rad^3; softening, deadzone: rad)."""
  rotor_inertia: tuple[tuple[float, float, float], ...] = (
      (1.0, 1.0, 1.0), (1.0, 1.0, 0.083), (1.0, 1.0, 0.083))
  """Diagonal inertia of each rotor body about its COM, kg m^2 (all > 0: a massless rotor is the
  modelling error of the source paper)."""
  rotor_mass: tuple[float, float, float] = (0.5, 0.5, 0.5)
  """Rotor masses, kg."""
  link_mass: tuple[float, float, float] = (1.0, 1.0, 1.0)
  """Link masses, kg."""
  rotor_damping: float = 0.1
  """Viscous damping of each rotor joint, Nm s/rad (>= 0)."""
  link_damping: float = 0.01
  """Viscous damping of each link joint, Nm s/rad (>= 0)."""
  torque_limit: float = 100.0
  """Motor torque limit, Nm (> 0)."""
  timestep: float = 0.001
  """Physics step, s (> 0)."""
  gravity: float = 9.81
  """Gravity along -z, m/s^2."""
  velocity_clamp: float | None = None
  """Every joint speed clipped to +-this after each physics step, rad/s, as PyBullet's
  `maxJointVelocity` (default 100) does; None: no clamp (MuJoCo's physics, TASK_SPEC's arm). Only
  the defect reproduction `pybullet_defect()` sets it."""

  def __post_init__(self):
    validate.reals("stiffness", self.stiffness, (NUM_JOINTS,), low=0, low_open=True)
    validate.reals("spring_param", self.spring_param, (NUM_JOINTS,))
    validate.reals("rotor_inertia", self.rotor_inertia, (NUM_JOINTS, 3), low=0, low_open=True)
    for name in ("rotor_mass", "link_mass"):
      validate.reals(name, getattr(self, name), (NUM_JOINTS,), low=0, low_open=True)
    for name in ("rotor_damping", "link_damping"):
      validate.real(name, getattr(self, name), low=0)
    validate.real("torque_limit", self.torque_limit, low=0, low_open=True)
    validate.real("timestep", self.timestep, low=0, low_open=True)
    validate.real("gravity", self.gravity)
    validate.real("velocity_clamp", self.velocity_clamp, low=0, low_open=True, optional=True)
    self.spring_law()  # validates kinds and parameters

  def spring_law(self) -> dynamics.SpringLaw:
    """The per-joint spring law as a pytree for `dynamics.spring_torque`."""
    return dynamics.SpringLaw.create(self.stiffness, self.spring_kind, self.spring_param)


MASSLESS_ROTOR_INERTIA = 1e-6
"""kg m^2 (and kg): the "massless" rotor of the defect reproduction; MuJoCo needs moving bodies to
have some mass, and 1e-6 is 10^5 times below the real rotors' (an eigenfrequency of ~22,000 rad/s
against the real elbow's 38 rad/s)."""
PYBULLET_VELOCITY_CLAMP = 100.0
"""rad/s: PyBullet's default `maxJointVelocity`, the clamp the source paper's rotors saturated at."""


def pybullet_defect(**overrides) -> ArmConfig:
  """DEFECT REPRODUCTION, not a model of the arm: the source paper's PyBullet simulation.

  Clark, Guan and Kamat loaded the URDF without its inertias (`URDF_USE_INERTIA_FROM_FILE` unset),
  so the rotors were (nearly) massless, and PyBullet clamps every joint speed at 100 rad/s, where
  those rotors saturated. This preset reproduces both: rotor masses and inertias of
  `MASSLESS_ROTOR_INERTIA` and `velocity_clamp = PYBULLET_VELOCITY_CLAMP`. It exists for the
  reproduction study (`benchmarks/seed_paper.py`); nothing else uses it, and it fails the arm's
  analytic-frequency check (tests/test_defect_preset.py).

  Args:
    **overrides: further `ArmConfig` fields.
  """
  tiny = MASSLESS_ROTOR_INERTIA
  fields = dict(rotor_inertia=((tiny,) * 3,) * 3, rotor_mass=(tiny,) * 3,
                velocity_clamp=PYBULLET_VELOCITY_CLAMP)
  fields.update(overrides)
  return ArmConfig(**fields)


BALL_BODY = "ball"
BALL_GEOM = "ball"
BLOCK_BODY = "block"
FIXTURE_GEOMS = ("hole_floor", "wall_px", "wall_nx", "wall_py", "wall_ny")
"""The block's collision boxes: the floor plate under the hole and the four walls around it."""
WRIST_SITE = "wrist"
WRIST_SENSOR = "wrist_force"
CONTACT_MODES = ("pairs", "filter")
# contype/conaffinity bit of the `filter` mode: the sphere has contype 2, the block conaffinity 2,
# and every other geom 0 and 0, so only sphere-block pairs pass MuJoCo's filter.
_CONTACT_BIT = 2


@dataclasses.dataclass(frozen=True)
class InsertFixture:
  """Geometry of TASK_SPEC's `insert` fixture: a sphere on the arm and a block with a square hole.

  The block is a mocap body (`BLOCK_BODY`) whose frame is the nominal hole axis at floor level, so a
  task displaces the hole per episode by setting `mocap_pos`, without rebuilding the model. Lengths
  in m, masses in kg. MuJoCo's default soft contacts (`solref`, `solimp`), condim 3.
  """

  sphere_radius: float = 0.02
  """Radius of the sphere at the upper link's tip (its centre on the link's axis, 1 m from the
  elbow, where the `tip` site's height puts it)."""
  sphere_mass: float = 0.1
  """Mass of the sphere (a solid ball: inertia 2/5 m r^2); part of the nominal model."""
  hole_half_width: float = 0.026
  """Half-width of the square hole (0.026: 6 mm more than the sphere's radius on each side)."""
  hole_depth: float = 0.06
  """Depth of the hole below the block's top face."""
  top_height: float = 0.5
  """Height of the block's top face above the world origin (z)."""
  hole_xy: tuple[float, float] = (1.3, 0.0)
  """Nominal position of the hole's axis, (x, y)."""
  wall_thickness: float = 0.06
  """Thickness of the walls around the hole (the flat top face around it is this wide)."""
  plate_thickness: float = 0.02
  """Thickness of the floor plate under the hole."""
  friction: float = 1.0
  """Sliding friction coefficient of the sphere-block contacts."""
  contacts: str = "pairs"
  """How only the sphere and the block collide: `pairs` (explicit MJCF contact pairs, one per box;
  every geom's contype/conaffinity 0) or `filter` (contype/conaffinity bits: MuJoCo's broad phase
  finds the same pairs)."""
  wrist_sensor: bool = False
  """Add a 3-axis MuJoCo `force` sensor (`WRIST_SENSOR`) at the sphere's centre (`WRIST_SITE`): the
  force between the sphere and the upper link, in the link's frame, N."""

  def __post_init__(self):
    for name in ("sphere_radius", "sphere_mass", "hole_depth", "wall_thickness",
                 "plate_thickness", "hole_half_width", "top_height"):
      validate.real(name, getattr(self, name), low=0, low_open=True)
    validate.real("friction", self.friction, low=0)
    if not self.hole_half_width > self.sphere_radius:
      raise ValueError(f"hole_half_width: got {self.hole_half_width!r}, must be larger than "
                       f"sphere_radius ({self.sphere_radius}) for the sphere to fit")
    if not self.top_height - self.hole_depth - self.plate_thickness > 0:
      raise ValueError(f"top_height: got {self.top_height!r}, the block (hole_depth + "
                       f"plate_thickness = {self.hole_depth + self.plate_thickness}) must stand "
                       "above z = 0")
    if len(self.hole_xy) != 2 or not np.all(np.isfinite(self.hole_xy)):
      raise ValueError(f"hole_xy: got {self.hole_xy!r}, expected two finite numbers")
    if self.contacts not in CONTACT_MODES:
      raise ValueError(f"contacts: got {self.contacts!r}, allowed {CONTACT_MODES}")

  @property
  def clearance(self) -> float:
    """Gap between the sphere and a wall when the sphere is centred in the hole, m."""
    return self.hole_half_width - self.sphere_radius

  def boxes(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The block's collision boxes in the block frame: name -> (centre `[3]`, half-sizes `[3]`)."""
    w, t, d = self.hole_half_width, self.wall_thickness, self.hole_depth
    z_wall = self.top_height - d / 2
    outer = w + t
    plate = self.plate_thickness
    return {
        "hole_floor": (np.array([0.0, 0.0, self.top_height - d - plate / 2]),
                       np.array([outer, outer, plate / 2])),
        "wall_px": (np.array([w + t / 2, 0.0, z_wall]), np.array([t / 2, outer, d / 2])),
        "wall_nx": (np.array([-w - t / 2, 0.0, z_wall]), np.array([t / 2, outer, d / 2])),
        "wall_py": (np.array([0.0, w + t / 2, z_wall]), np.array([w, t / 2, d / 2])),
        "wall_ny": (np.array([0.0, -w - t / 2, z_wall]), np.array([w, t / 2, d / 2])),
    }


def add_insert_fixture(spec: mujoco.MjSpec, fixture: InsertFixture) -> mujoco.MjSpec:
  """Adds the `insert` task's sphere and block to the arm's spec (in place; returns it).

  The sphere is a body (`BALL_BODY`) welded to the upper link; its geom (`BALL_GEOM`) and the
  block's five boxes (`FIXTURE_GEOMS`) are the only geoms that collide, with each other only.
  Contacts are enabled (the arm's MJCF disables them).

  Args:
    spec: the arm's spec (`make_spec` without a fixture).
    fixture: the geometry.
  """
  spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
  pairs = fixture.contacts == "pairs"
  bit = 0 if pairs else _CONTACT_BIT
  friction = [fixture.friction, 0.005, 0.0001]  # MuJoCo's default torsional and rolling friction

  upper = spec.body(LINK_BODIES[-1])
  tip = spec.site("tip")
  tip_height = float(tip.pos[2])
  tip.group = 4  # hidden in renders: the sphere is the tip here
  r, m = fixture.sphere_radius, fixture.sphere_mass
  ball = upper.add_body(name=BALL_BODY, pos=[0.0, 0.0, tip_height], mass=m,
                        inertia=[0.4 * m * r * r] * 3, explicitinertial=True)
  ball.add_geom(name=BALL_GEOM, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0.0, 0.0],
                contype=bit, conaffinity=0, condim=3, friction=friction,
                rgba=[0.85, 0.2, 0.2, 1.0], group=1)
  ball.add_site(name=WRIST_SITE, pos=[0.0, 0.0, 0.0], size=[0.005, 0.0, 0.0], group=4)
  # Visual only (massless, no contact): the upper link's capsule (4 cm thick, 5 cm off its axis)
  # ends 12 cm short of the tip, so that it does not seem to pierce the block, and a thin rod
  # joins it to the sphere.
  capsule = upper.first_geom()
  end = tip_height - 0.12
  capsule.fromto = [0.0, -0.05, 0.0, 0.0, -0.05, end]
  upper.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.012, 0.0, 0.0],
                 fromto=[0.0, -0.05, end, 0.0, 0.0, tip_height - r], contype=0, conaffinity=0,
                 rgba=[0.25, 0.65, 0.35, 1.0], group=1)

  hx, hy = fixture.hole_xy
  block = spec.worldbody.add_body(name=BLOCK_BODY, pos=[hx, hy, 0.0], mocap=True)
  for name, (centre, half) in fixture.boxes().items():
    block.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=centre.tolist(),
                   size=half.tolist(), contype=0, conaffinity=bit, condim=3, friction=friction,
                   rgba=[0.55, 0.5, 0.45, 1.0], group=1)
  # Visual only: the pedestal from the floor up to the plate.
  floor_z, plate_bottom = -0.05, fixture.top_height - fixture.hole_depth - fixture.plate_thickness
  outer = fixture.hole_half_width + fixture.wall_thickness
  block.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX,
                 pos=[0.0, 0.0, (floor_z + plate_bottom) / 2],
                 size=[0.8 * outer, 0.8 * outer, (plate_bottom - floor_z) / 2],
                 contype=0, conaffinity=0, rgba=[0.4, 0.37, 0.33, 1.0], group=1)
  if pairs:
    for name in FIXTURE_GEOMS:
      spec.add_pair(geomname1=BALL_GEOM, geomname2=name, condim=3,
                    friction=[fixture.friction, fixture.friction, 0.005, 0.0001, 0.0001])
  # Contact points and force arrows at the sphere's scale (MuJoCo sizes them by the whole arm's).
  spec.visual.scale.contactwidth = 0.03
  spec.visual.scale.contactheight = 0.01
  spec.visual.scale.forcewidth = 0.012
  if fixture.wrist_sensor:
    spec.add_sensor(name=WRIST_SENSOR, type=mujoco.mjtSensor.mjSENS_FORCE,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname=WRIST_SITE)
  return spec


def make_model(arm: ArmConfig | None = None, xml: str | None = None,
               fixture: InsertFixture | None = None) -> mujoco.MjModel:
  """Compiles the SEA arm with the given physical parameters (see `make_spec`)."""
  return make_spec(arm, xml, fixture).compile()


def make_spec(arm: ArmConfig | None = None, xml: str | None = None,
              fixture: InsertFixture | None = None) -> mujoco.MjSpec:
  """The SEA arm's `mujoco.MjSpec` with the given physical parameters, for further editing.

  Linear springs are the MJCF fixed tendons' stiffness. A joint with a nonlinear spring law gets
  tendon stiffness 0: the env applies its torque through `qfrc_applied` every physics step
  (see `sea_jax.envs.env`).

  Args:
    arm: physical parameters; defaults to the seed preset.
    xml: path of an MJCF file with the same names; defaults to `xml/sea_arm.xml`.
    fixture: the `insert` task's sphere and block (`add_insert_fixture`); None: the arm alone.

  Returns:
    The spec; `.compile()` gives the model.
  """
  arm = arm or ArmConfig()
  spec = mujoco.MjSpec.from_file(xml or xml_path())
  spec.option.timestep = arm.timestep
  spec.option.gravity = [0.0, 0.0, -arm.gravity]
  for i in range(NUM_JOINTS):
    rotor = spec.body(ROTOR_BODIES[i])
    rotor.mass = arm.rotor_mass[i]
    rotor.inertia = list(arm.rotor_inertia[i])
    spec.body(LINK_BODIES[i]).mass = arm.link_mass[i]
    spec.joint(MOTOR_JOINTS[i]).damping = [arm.rotor_damping, 0.0, 0.0]
    spec.joint(LINK_JOINTS[i]).damping = [arm.link_damping, 0.0, 0.0]
    tendon = spec.tendon(SPRING_TENDONS[i])
    linear = arm.spring_kind[i] == "linear"
    tendon.stiffness = [arm.stiffness[i] if linear else 0.0, 0.0, 0.0]
    tendon.springlength = [0.0, 0.0]
    act = spec.actuator(ACTUATORS[i])
    act.ctrlrange = [-arm.torque_limit, arm.torque_limit]
  if fixture is not None:
    add_insert_fixture(spec, fixture)
  return spec


@dataclasses.dataclass(frozen=True)
class ArmIndex:
  """Indices of the arm's quantities in MuJoCo's arrays, looked up by name."""

  theta_qpos: np.ndarray  # [3] qpos addresses of the motor joints
  q_qpos: np.ndarray  # [3] qpos addresses of the link joints
  theta_dof: np.ndarray  # [3] dof addresses of the motor joints
  q_dof: np.ndarray  # [3] dof addresses of the link joints
  actuator: np.ndarray  # [3] actuator ids
  rotor_body: np.ndarray  # [3]
  link_body: np.ndarray  # [3]
  tendon: np.ndarray  # [3]

  @classmethod
  def from_model(cls, m: mujoco.MjModel) -> "ArmIndex":
    def ids(kind, names: Sequence[str]):
      out = np.array([mujoco.mj_name2id(m, kind, n) for n in names])
      if np.any(out < 0):
        missing = [n for n, i in zip(names, out) if i < 0]
        raise ValueError(f"model lacks {kind.name} named {missing}")
      return out

    J = mujoco.mjtObj.mjOBJ_JOINT
    th, q = ids(J, MOTOR_JOINTS), ids(J, LINK_JOINTS)
    return cls(
        theta_qpos=m.jnt_qposadr[th], q_qpos=m.jnt_qposadr[q],
        theta_dof=m.jnt_dofadr[th], q_dof=m.jnt_dofadr[q],
        actuator=ids(mujoco.mjtObj.mjOBJ_ACTUATOR, ACTUATORS),
        rotor_body=ids(mujoco.mjtObj.mjOBJ_BODY, ROTOR_BODIES),
        link_body=ids(mujoco.mjtObj.mjOBJ_BODY, LINK_BODIES),
        tendon=ids(mujoco.mjtObj.mjOBJ_TENDON, SPRING_TENDONS),
    )


def arm_geometry(m: mujoco.MjModel) -> dynamics.ArmGeometry:
  """The arm's geometry for `dynamics.gravity_torque`, with `q` ordered as `LINK_JOINTS`."""
  return dynamics.ArmGeometry.from_model(m, LINK_JOINTS)
