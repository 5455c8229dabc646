<!-- Shared stage for every task: table, light, fixed `front` camera. Uniform table colour and a single
     directional light from straight above keep wrist images translation-invariant (SymmGrid's
     assumption); they stop being so near the table's edge (|x - 0.55| or |y| > 0.55 m) and where the
     robot's own base enters a wrist view. -->
<mujoco model="scene_common">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" iterations="20" ls_iterations="10">
    <flag warmstart="enable"/>
  </option>
  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light name="top" directional="true" pos="0.5 0 2" dir="0 0 -1" diffuse="0.7 0.7 0.7" specular="0 0 0"
           castshadow="false"/>
    <geom name="table" type="plane" size="1.1 1.1 0.05" pos="0.55 0 0" rgba="0.55 0.5 0.45 1"
          contype="1" conaffinity="2" friction="1 0.005 0.0001"/>
    <camera name="front" pos="1.05 0.05 0.55" xyaxes="0 1 0 -0.70710678 0 0.70710678" fovy="45"/>
  </worldbody>
</mujoco>
