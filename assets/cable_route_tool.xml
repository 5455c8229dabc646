<!-- The held cable, attached by symmgrid_mjx at the hand's `tcp` site (x along the cable, z the approach
     direction). A chain of capsules, r = 3 mm, 60 g/m: the held stub (24 mm, rigid in the closed fingers:
     it is part of the hand, no slip), then 7 links of 10 mm, each on a pair of bending hinges (a universal
     joint; a round cable's twist changes nothing here, and 2 dofs a link are cheaper than a ball's 3).
     Per joint: bending stiffness 0.1 N m/rad (EI = 1e-3 N m^2, a stiff 6 mm cable), damping 0.004 N m s
     and armature 2e-6 kg m^2, which keep the chain's fastest bending mode stable at the 5 ms step. The
     free end (`rope_end`) is pulled towards the scene's guide by the nut's string (a tendon). Class
     "held" collisions (contype 2 / conaffinity 1): the cable touches the table and the clip, never the
     hand, the fingers or itself. -->
<mujoco model="cable_route_tool">
  <default>
    <default class="cable">
      <joint type="hinge" stiffness="0.1" damping="0.004" armature="2e-6" springref="0"/>
      <geom type="capsule" size="0.003" mass="0.0006" rgba="0.12 0.12 0.13 1" contype="2" conaffinity="1"
            friction="0.6 0.005 0.0001" solref="0.005 1" condim="3"/>
    </default>
  </default>
  <worldbody>
    <body name="cable" childclass="cable">
      <geom name="cable_stub" fromto="-0.012 0 0 0.012 0 0" mass="0.0015"/>
      <body name="link1" pos="0.012 0 0">
        <joint name="bend1_z" axis="0 0 1"/><joint name="bend1_y" axis="0 1 0"/>
        <geom name="link1" fromto="0 0 0 0.01 0 0"/>
        <body name="link2" pos="0.01 0 0">
          <joint name="bend2_z" axis="0 0 1"/><joint name="bend2_y" axis="0 1 0"/>
          <geom name="link2" fromto="0 0 0 0.01 0 0"/>
          <body name="link3" pos="0.01 0 0">
            <joint name="bend3_z" axis="0 0 1"/><joint name="bend3_y" axis="0 1 0"/>
            <geom name="link3" fromto="0 0 0 0.01 0 0"/>
            <body name="link4" pos="0.01 0 0">
              <joint name="bend4_z" axis="0 0 1"/><joint name="bend4_y" axis="0 1 0"/>
              <geom name="link4" fromto="0 0 0 0.01 0 0"/>
              <body name="link5" pos="0.01 0 0">
                <joint name="bend5_z" axis="0 0 1"/><joint name="bend5_y" axis="0 1 0"/>
                <geom name="link5" fromto="0 0 0 0.01 0 0"/>
                <body name="link6" pos="0.01 0 0">
                  <joint name="bend6_z" axis="0 0 1"/><joint name="bend6_y" axis="0 1 0"/>
                  <geom name="link6" fromto="0 0 0 0.01 0 0"/>
                  <body name="link7" pos="0.01 0 0">
                    <joint name="bend7_z" axis="0 0 1"/><joint name="bend7_y" axis="0 1 0"/>
                    <geom name="link7" fromto="0 0 0 0.01 0 0"/>
                    <site name="rope_end" pos="0.01 0 0" size="0.002" rgba="1 0 0 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
