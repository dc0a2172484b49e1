<!--
  The 3-DOF series-elastic arm of Clark, Guan and Kamat ("seed" preset of shared/TASK_SPEC.md),
  with its rotor inertia actually present.

  Each joint i is a rotor body (joint theta_i, driven by motor_i) and a link body (joint q_i),
  siblings on the same axis under the previous link. The spring between them is the fixed tendon
  spring_i with length theta_i - q_i, stiffness K_i and rest length 0, so that MuJoCo applies
  tau_s = K (theta - q) to the link and -tau_s to the rotor (measured faster in MJX than the same
  spring through qfrc_applied).

  All numeric parameters here are the seed preset; sea_jax.model.make_model() overrides them from an
  ArmConfig, so nothing needs to be edited in this file. Geoms are for rendering only: they have no
  mass (explicit <inertial> everywhere) and take part in no contact.
-->
<mujoco model="sea_arm">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" group="1"/>
    <default class="rotor">
      <joint damping="0.1"/>
      <geom type="cylinder" rgba="0.85 0.45 0.1 1"/>
    </default>
    <default class="link">
      <joint damping="0.01"/>
      <geom type="capsule" rgba="0.2 0.45 0.8 1"/>
    </default>
  </default>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.9 0.9 0.9" rgb2="0.75 0.75 0.75"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="4 4" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light name="key" pos="2 -2 4" dir="-0.5 0.5 -1" diffuse="0.7 0.7 0.7"/>
    <light name="fill" pos="-2 2 3" dir="0.5 -0.5 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="grid" pos="0 0 -0.05"/>

    <!-- joint 1: base yaw about z -->
    <body name="rotor1" pos="0 0 0" childclass="rotor">
      <inertial pos="0 0 0.1" mass="0.5" diaginertia="1 1 1"/>
      <joint name="theta1" type="hinge" axis="0 0 1"/>
      <geom size="0.12 0.05" pos="0 0 0.1"/>
      <geom type="box" size="0.02 0.13 0.02" pos="0 0 0.16" rgba="0.95 0.8 0.2 1"/>
    </body>
    <body name="link1" pos="0 0 0" childclass="link">
      <inertial pos="0 0 0.55" mass="1" diaginertia="1 0.083 1"/>
      <joint name="q1" type="hinge" axis="0 0 1"/>
      <geom fromto="0 0 0.2 0 0 1" size="0.05"/>

      <!-- joint 2: shoulder pitch about y, 1 m above the base -->
      <body name="rotor2" pos="0 0.05 1" childclass="rotor">
        <inertial pos="0 0.1 0" mass="0.5" diaginertia="1 1 0.083"/>
        <joint name="theta2" type="hinge" axis="0 1 0"/>
        <geom size="0.09 0.04" pos="0 0.1 0" euler="1.5708 0 0"/>
        <geom type="box" size="0.1 0.02 0.015" pos="0 0.15 0" rgba="0.95 0.8 0.2 1"/>
      </body>
      <body name="link2" pos="0 0 1" childclass="link">
        <inertial pos="0 -0.1 0.5" mass="1" diaginertia="1 0.083 1"/>
        <joint name="q2" type="hinge" axis="0 1 0"/>
        <geom fromto="0 -0.05 0 0 -0.05 1" size="0.045"/>

        <!-- joint 3: elbow pitch about y, 1 m along the lower link -->
        <body name="rotor3" pos="0 0 1" childclass="rotor">
          <inertial pos="0 0.1 0" mass="0.5" diaginertia="1 1 0.083"/>
          <joint name="theta3" type="hinge" axis="0 1 0"/>
          <geom size="0.08 0.04" pos="0 0.1 0" euler="1.5708 0 0"/>
          <geom type="box" size="0.09 0.02 0.015" pos="0 0.15 0" rgba="0.95 0.8 0.2 1"/>
        </body>
        <body name="link3" pos="0 -0.05 1" childclass="link">
          <inertial pos="0 0 0.5" mass="1" diaginertia="1 0.33 1"/>
          <joint name="q3" type="hinge" axis="0 1 0"/>
          <geom fromto="0 -0.05 0 0 -0.05 1" size="0.04" rgba="0.25 0.65 0.35 1"/>
          <site name="tip" pos="0 -0.05 1" size="0.03"/>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="spring1" stiffness="500" springlength="0">
      <joint joint="theta1" coef="1"/>
      <joint joint="q1" coef="-1"/>
    </fixed>
    <fixed name="spring2" stiffness="537" springlength="0">
      <joint joint="theta2" coef="1"/>
      <joint joint="q2" coef="-1"/>
    </fixed>
    <fixed name="spring3" stiffness="521" springlength="0">
      <joint joint="theta3" coef="1"/>
      <joint joint="q3" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="motor1" joint="theta1" ctrlrange="-100 100"/>
    <motor name="motor2" joint="theta2" ctrlrange="-100 100"/>
    <motor name="motor3" joint="theta3" ctrlrange="-100 100"/>
  </actuator>
</mujoco>
