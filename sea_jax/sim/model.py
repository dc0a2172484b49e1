"""The SEA arm's MuJoCo model: the MJCF in `sea_jax/sim/xml/`, with physical parameters set from Python.

`ArmConfig` holds every physical parameter of TASK_SPEC's "seed" preset; `make_model(arm)` loads
`xml/sea_arm.xml` and overrides them through `mujoco.MjSpec`, so that nothing needs editing in XML.
Body, joint, tendon and actuator ids are looked up by name (`ArmIndex`), never hard-coded.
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


def make_model(arm: ArmConfig | None = None, xml: str | None = None) -> mujoco.MjModel:
  """Compiles the SEA arm with the given physical parameters (see `make_spec`)."""
  return make_spec(arm, xml).compile()


def make_spec(arm: ArmConfig | None = None, xml: str | None = None) -> mujoco.MjSpec:
  """The SEA arm's `mujoco.MjSpec` with the given physical parameters, for further editing.

  Linear springs are the MJCF fixed tendons' stiffness. A joint with a nonlinear spring law gets
  tendon stiffness 0: the env applies its torque through `qfrc_applied` every physics step
  (see `sea_jax.envs.env`).

  Args:
    arm: physical parameters; defaults to the seed preset.
    xml: path of an MJCF file with the same names; defaults to `xml/sea_arm.xml`.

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
