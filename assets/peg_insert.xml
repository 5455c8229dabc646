<!-- Peg insertion (SERL peg_insert). The peg is a capsule (r = 10 mm) held rigidly in the closed hand
     (it is a child of the hand: no slip); the board has a square hole of half-width 10.75 mm, i.e.
     1.5 mm clearance across, 25 mm deep. The board frame (`peg_board`) sits at the peg tip of SERL's
     TARGET_POSE [0.5906, 0.0777, 0.0938, 3.1100, 0.0147, -0.0079] with its z axis along the peg's
     axis there (2 degrees off vertical, as SERL's recorded target is; the safety box keeps |rx| within
     0.01 of it). Seated = TCP at the target pose; the peg's tip is 30 mm below the TCP. -->
<mujoco model="peg_insert">
  <include file="scene_common.xml"/>
  <include file="fr3.xml"/>
  <default>
    <default class="board">
      <geom type="box" contype="1" conaffinity="2" rgba="0.25 0.45 0.7 1" friction="0.8 0.005 0.0001"
            solref="0.005 1" condim="3"/>
    </default>
  </default>
  <worldbody>
    <body name="peg_board" pos="0.59015176 0.07675589 0.06381821" quat="0.999841 -0.015766 0.007411 -0.003833"
          childclass="board">
      <geom name="board_base" pos="0 0 -0.0319" size="0.06 0.06 0.0319"/>
      <geom name="board_wall_px" pos="0.035375 0 0.0125" size="0.024625 0.06 0.0125"/>
      <geom name="board_wall_nx" pos="-0.035375 0 0.0125" size="0.024625 0.06 0.0125"/>
      <geom name="board_wall_py" pos="0 0.035375 0.0125" size="0.01075 0.024625 0.0125"/>
      <geom name="board_wall_ny" pos="0 -0.035375 0.0125" size="0.01075 0.024625 0.0125"/>
      <site name="hole_bottom" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
