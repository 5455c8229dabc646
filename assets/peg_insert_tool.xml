<!-- The peg, attached by symmgrid_mjx at the hand's `tcp` site (z along the approach direction). -->
<mujoco model="peg_insert_tool">
  <worldbody>
    <body name="peg">
      <inertial pos="0 0 0.005" mass="0.05" diaginertia="1e-5 1e-5 3e-6"/>
      <geom name="peg" type="capsule" fromto="0 0 -0.02 0 0 0.02" size="0.01" rgba="0.85 0.55 0.15 1"
            contype="2" conaffinity="1" friction="0.8 0.005 0.0001" solref="0.005 1" condim="3"/>
      <site name="peg_tip" pos="0 0 0.03" size="0.003" rgba="1 0 0 0"/>
    </body>
  </worldbody>
</mujoco>
