<!--
  Franka Research 3 (FR3) arm with the Franka Hand, written by symmgrid_mjx from primitives.

  Kinematics: Franka's published modified (Craig) DH parameters for the FR3, one body per frame,
  body i at (a_i, -sin(alpha_i) d_i, cos(alpha_i) d_i) rotated by alpha_i about x:
      joint  a [m]     d [m]   alpha [rad]
        1    0         0.333    0
        2    0         0       -pi/2
        3    0         0.316    pi/2
        4    0.0825    0        pi/2
        5   -0.0825    0.384   -pi/2
        6    0         0        pi/2
        7    0.088     0        pi/2
    flange   0         0.107    0
  Franka Hand: mounted at the flange rotated -pi/4 about z; TCP 0.1034 m below the flange along z;
  fingers 0-0.04 m each (0-0.08 m opening). Source: Franka Robotics, "Robot and interface
  specifications" (FR3 DH table, joint and torque limits) and the Franka Hand datasheet.
  Joint limits [rad] (FR3): q1 +-2.7437, q2 +-1.7837, q3 +-2.9007, q4 [-3.0421, -0.1518],
  q5 +-2.8065, q6 [0.5445, 4.5169], q7 +-3.0159. Torque limits [Nm]: 87 x 4, 12 x 3.
  Masses and inertias are approximate (rounded from Franka's published Panda link inertial
  estimates; the FR3's differ by a few percent). Armature stands in for reflected rotor inertia.

  Collisions: arm links are visual only (contype 0). The hand, fingers and anything held
  (class "held") use contype 2 / conaffinity 1, so they touch the environment (contype 1 /
  conaffinity 2) but never each other. Only boxes, capsules and planes collide: every pair is
  supported by both MJX impls (jax and warp).
-->
<mujoco model="fr3">
  <default>
    <default class="fr3">
      <joint damping="0.5" armature="0.1" frictionloss="0.0"/>
      <geom contype="0" conaffinity="0" group="1" rgba="0.93 0.93 0.95 1"/>
      <default class="fr3_wrist">
        <joint armature="0.05" damping="0.2"/>
      </default>
      <default class="fr3_collide">
        <geom contype="2" conaffinity="1" group="0" friction="1 0.005 0.0001" solref="0.005 1" condim="3"/>
      </default>
      <default class="fr3_finger">
        <joint type="slide" range="0 0.04" damping="5" armature="0.01"/>
        <geom type="box" contype="2" conaffinity="1" group="0" rgba="0.2 0.2 0.22 1" friction="1.5 0.01 0.001"
              solref="0.005 1" condim="4"/>
      </default>
    </default>
  </default>

  <worldbody>
    <!-- The base (link 0) is welded to the world, so its geom sits in worldbody: one tree level less
         for MJWarp's per-level kernels, the same dynamics. -->
    <geom name="fr3_base" class="fr3" type="capsule" fromto="0 0 0.02 0 0 0.2" size="0.075" rgba="0.9 0.9 0.92 1"/>
    <body name="fr3_link1" childclass="fr3" pos="0 0 0.333">
        <inertial pos="0 -0.04 -0.13" mass="4.97" diaginertia="0.70 0.70 0.009"/>
        <joint name="fr3_joint1" axis="0 0 1" range="-2.7437 2.7437"/>
        <geom type="capsule" fromto="0 0 -0.18 0 0 -0.03" size="0.065"/>
        <body name="fr3_link2" quat="0.70710678 -0.70710678 0 0">
          <inertial pos="0 -0.07 0.03" mass="0.647" diaginertia="0.008 0.028 0.026"/>
          <joint name="fr3_joint2" axis="0 0 1" range="-1.7837 1.7837"/>
          <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom type="capsule" fromto="0 0 0 0 -0.2 0" size="0.06"/>
          <body name="fr3_link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0">
            <inertial pos="0.044 0.025 -0.038" mass="3.228" diaginertia="0.037 0.036 0.011"/>
            <joint name="fr3_joint3" axis="0 0 1" range="-2.9007 2.9007"/>
            <geom type="capsule" fromto="0 0 -0.14 0 0 -0.02" size="0.06"/>
            <geom type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="fr3_link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0">
              <inertial pos="-0.039 0.039 0.027" mass="3.587" diaginertia="0.026 0.025 0.011"/>
              <joint name="fr3_joint4" axis="0 0 1" range="-3.0421 -0.1518"/>
              <geom type="capsule" fromto="0 0 -0.05 0 0 0.05" size="0.055"/>
              <geom type="capsule" fromto="0 0 0 -0.0825 0.12 0" size="0.055"/>
              <body name="fr3_link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0">
                <inertial pos="0 0.038 -0.11" mass="1.226" diaginertia="0.036 0.033 0.008"/>
                <joint name="fr3_joint5" axis="0 0 1" range="-2.8065 2.8065" class="fr3_wrist"/>
                <geom type="capsule" fromto="0 0 -0.26 0 0 -0.03" size="0.05"/>
                <geom type="capsule" fromto="0 0 -0.02 0 0.08 -0.02" size="0.045"/>
                <body name="fr3_link6" quat="0.70710678 0.70710678 0 0">
                  <inertial pos="0.051 0.009 0.011" mass="1.666" diaginertia="0.002 0.004 0.005"/>
                  <joint name="fr3_joint6" axis="0 0 1" range="0.5445 4.5169" class="fr3_wrist"/>
                  <geom type="capsule" fromto="0 0 -0.03 0 0 0.03" size="0.05"/>
                  <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="fr3_link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0">
                    <inertial pos="0 0 0.08" mass="0.735" diaginertia="0.013 0.010 0.005"/>
                    <joint name="fr3_joint7" axis="0 0 1" range="-3.0159 3.0159" class="fr3_wrist"/>
                    <geom type="capsule" fromto="0 0 -0.02 0 0 0.09" size="0.045" rgba="0.3 0.3 0.32 1"/>
                    <body name="fr3_hand" pos="0 0 0.107" quat="0.92387953 0 0 -0.38268343">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <site name="flange" pos="0 0 0" size="0.01" rgba="1 0 0 0"/>
                      <geom type="box" pos="0 0 0.03" size="0.025 0.095 0.025" class="fr3_collide"
                            rgba="0.92 0.92 0.94 1"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.005" rgba="0 1 0 0"/>
                      <camera name="wrist_1" pos="0.07 0 0.03" xyaxes="0 1 0 0.846 0 0.538" fovy="58"/>
                      <camera name="wrist_2" pos="-0.07 0 0.03" xyaxes="0 -1 0 -0.846 0 0.538" fovy="58"/>
                      <body name="fr3_left_finger" pos="0 0 0.0584">
                        <inertial pos="0 0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1e-6"/>
                        <joint name="fr3_finger_joint1" axis="0 1 0" class="fr3_finger"/>
                        <geom pos="0 0.008 0.025" size="0.01 0.008 0.022" class="fr3_finger"/>
                      </body>
                      <body name="fr3_right_finger" pos="0 0 0.0584">
                        <inertial pos="0 -0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1e-6"/>
                        <joint name="fr3_finger_joint2" axis="0 -1 0" class="fr3_finger"/>
                        <geom pos="0 -0.008 0.025" size="0.01 0.008 0.022" class="fr3_finger"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
  </worldbody>

  <equality>
    <joint joint1="fr3_finger_joint1" joint2="fr3_finger_joint2" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <motor name="fr3_torque1" joint="fr3_joint1" ctrlrange="-87 87"/>
    <motor name="fr3_torque2" joint="fr3_joint2" ctrlrange="-87 87"/>
    <motor name="fr3_torque3" joint="fr3_joint3" ctrlrange="-87 87"/>
    <motor name="fr3_torque4" joint="fr3_joint4" ctrlrange="-87 87"/>
    <motor name="fr3_torque5" joint="fr3_joint5" ctrlrange="-12 12"/>
    <motor name="fr3_torque6" joint="fr3_joint6" ctrlrange="-12 12"/>
    <motor name="fr3_torque7" joint="fr3_joint7" ctrlrange="-12 12"/>
    <!-- Franka Hand: one position servo on finger 1 (finger 2 follows by the equality); ctrl is the
         opening of one finger in m, 0..0.04; force limited like the hand's 70 N continuous grasp. -->
    <position name="fr3_gripper" joint="fr3_finger_joint1" ctrlrange="0 0.04" kp="2000" kv="40"
              forcerange="-70 70"/>
  </actuator>

  <sensor>
    <force name="flange_force" site="flange"/>
    <torque name="flange_torque" site="flange"/>
  </sensor>
</mujoco>
