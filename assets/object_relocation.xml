<!-- Object relocation (SERL bin relocation, on the SymmGrid authors' FR3). Two trays side by side along y
     at the centre of the workspace and a soft foam ball; the forward policy (task_id 0) moves the ball from
     tray 0 to tray 1, the backward one (task_id 1) back. Tray k is centred 5 mm outwards of SERL's reset
     pose of task_id k (TARGET_POSE [0.485, 0.025, 0.0476, 3.1331, 0.0182, 1.5825], reset y = target y +-
     0.1, franka_bin_relocation.py:129-134): 17 cm (x) by 16 cm (y) outside, 5 mm walls 3 cm high on a 42 mm
     plinth, whose top is 2.6 mm under the fingertips at the safety box's lowest TCP. The two inner walls lie
     inside SERL's inner safety box (target y +- 0.03, up to 4 cm above the target), which keeps the TCP above
     them; the walls across x stand 1 cm (a finger's half width) outside the safety box's x range. Trays
     collide as the environment does (contype 1 / conaffinity 2).

     The ball (r = 20 mm, 30 g) is a sphere with soft contacts (priority 1: its solref, solimp and friction
     win in every pair): the hand's servo closing on it (about 33 N) compresses it by about 4 mm a side, while
     resting on the floor it sinks 0.1 mm. Its free joint's damping (0.001 N s/m, N m s/rad: on the rotation
     a strong brake, on the translation negligible) stands in for a foam ball's rolling resistance: dropped,
     it stops where it lands instead of rolling to a wall. It collides with everything that has collisions.
     Contacts are sphere-plane and sphere-box (and the hand's boxes with the trays'), pairs both MuJoCo C
     and MJX (jax, warp) support.

     The gripper: the standard Franka hand turned by pi/2 about the global z axis (at the task's poses; about
     the hand's own z axis, which points down, that is -pi/2: the custom numeric `gripper_yaw`, applied by
     `envs.assets.compile_scene`), so the fingers close along the world's y axis and the fixed front camera
     (scene_common.xml, looking along -x) sees the ball between them. The TCP frame is unchanged (SERL's
     poses mean what they say). The wrist camera `wrist_1` turns with the hand to its rear (the robot's
     side); `wrist_2`, which would now face the front camera, is removed (`remove_cameras`).

     The front camera: SERL does not crop the relocation's front image (franka_bin_relocation.py:82-88), it
     resizes the whole 640x480 frame to the square. `squash_cameras` makes the square render that squashed
     frame (`envs.assets._squash_cameras`): the vertical field stays the 45 degree fovy, the horizontal one is
     the 4:3 frame's (tangent 4/3 times wider), so its pixels are 3/4 as wide as tall. -->
<mujoco model="object_relocation">
  <include file="scene_common.xml"/>
  <include file="fr3.xml"/>
  <custom>
    <numeric name="gripper_yaw" data="-1.5707963267948966"/>
    <text name="remove_cameras" data="wrist_2"/>
    <text name="squash_cameras" data="front"/>
    <numeric name="squash_aspect" data="1.3333333333333333"/>
  </custom>
  <default>
    <default class="tray">
      <geom type="box" contype="1" conaffinity="2" friction="0.8 0.005 0.0001" solref="0.005 1" condim="3"/>
      <default class="tray_wall">
        <geom rgba="0.85 0.85 0.88 1"/>
      </default>
    </default>
  </default>
  <worldbody>
    <!-- Tray 0 (forward start, backward goal): centre (0.485, 0.13), floor top z = 0.042. -->
    <body name="tray0" pos="0.485 0.13 0.042" childclass="tray">
      <geom name="tray0_floor" pos="0 0 -0.021" size="0.085 0.08 0.021" rgba="0.25 0.45 0.75 1"/>
      <geom name="tray0_wall_px" class="tray_wall" pos="0.0825 0 0.015" size="0.0025 0.08 0.015"/>
      <geom name="tray0_wall_nx" class="tray_wall" pos="-0.0825 0 0.015" size="0.0025 0.08 0.015"/>
      <geom name="tray0_wall_py" class="tray_wall" pos="0 0.0775 0.015" size="0.08 0.0025 0.015"/>
      <geom name="tray0_wall_ny" class="tray_wall" pos="0 -0.0775 0.015" size="0.08 0.0025 0.015"/>
      <site name="tray0" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
    </body>
    <!-- Tray 1 (forward goal, backward start): centre (0.485, -0.08). -->
    <body name="tray1" pos="0.485 -0.08 0.042" childclass="tray">
      <geom name="tray1_floor" pos="0 0 -0.021" size="0.085 0.08 0.021" rgba="0.3 0.65 0.35 1"/>
      <geom name="tray1_wall_px" class="tray_wall" pos="0.0825 0 0.015" size="0.0025 0.08 0.015"/>
      <geom name="tray1_wall_nx" class="tray_wall" pos="-0.0825 0 0.015" size="0.0025 0.08 0.015"/>
      <geom name="tray1_wall_py" class="tray_wall" pos="0 0.0775 0.015" size="0.08 0.0025 0.015"/>
      <geom name="tray1_wall_ny" class="tray_wall" pos="0 -0.0775 0.015" size="0.08 0.0025 0.015"/>
      <site name="tray1" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
    </body>
    <body name="ball" pos="0.485 0.13 0.062">
      <joint name="ball" type="free" damping="0.001"/>
      <geom name="ball" type="sphere" size="0.02" mass="0.03" rgba="0.95 0.45 0.1 1" contype="3" conaffinity="3"
            priority="1" friction="1 0.005 0.0001" condim="3" solref="0.01 1" solimp="0.9 0.95 0.005"/>
    </body>
  </worldbody>
</mujoco>
