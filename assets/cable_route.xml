<!-- Cable routing (SERL cable_route). The hand holds a cable (assets/cable_route_tool.xml) whose free end
     a light nut keeps snug: a string (the spatial tendon `nut_string`) runs from the end to a guide post on
     the table and pulls with the nut's weight, 0.4 N (the actuator `nut`: a constant force, its ctrl is
     always 0). Routing presses the cable into a snap clip on the table. The clip's frame (`clip`, site
     `clip_seat`) is the seat: the straight cable's axis 25 mm along it from the TCP at SERL's TARGET_POSE
     [0.4606, -0.0244, 0.0263, 3.1331, 0.0182, 1.5825], x across the slot, y along it (the target's yaw),
     z up; the guide is 220 mm along the same line. The slot is 6.6 mm wide inside for the 6 mm cable, its
     floor 1 mm under the seated cable; above it two lips (rounded bars on sprung slides, 600 N/m,
     preloaded 0.6 N against their stops, opening up to 2.5 mm) leave a 5 mm entrance: the cable goes in
     only under a press (about 1 N at the hand) and is then held below them. The clip collides as the
     environment does (contype 1 / conaffinity 2: with the hand, the fingers and the cable, not itself). -->
<mujoco model="cable_route">
  <include file="scene_common.xml"/>
  <include file="fr3.xml"/>
  <default>
    <default class="clip">
      <geom type="box" contype="1" conaffinity="2" rgba="0.85 0.3 0.2 1" friction="0.6 0.005 0.0001"
            solref="0.005 1" condim="3"/>
      <default class="clip_lip">
        <joint type="slide" axis="1 0 0" range="0 0.0025" stiffness="600" springref="-0.001" damping="2"
               armature="0.05" solreflimit="0.01 1" solimplimit="0.95 0.99 0.001"/>
        <geom type="capsule" fromto="0 -0.005 0 0 0.005 0" size="0.0015" mass="0.01" friction="0.3 0.005 0.0001"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="clip" pos="0.460307 0.000594 0.025845" quat="0.99998288 0 0 0.0058518" childclass="clip">
      <geom name="clip_base" pos="0 0 -0.0149225" size="0.0098 0.009 0.0109225" rgba="0.3 0.3 0.32 1"/>
      <geom name="clip_wall_px" pos="0.0048 0 -0.0005" size="0.0015 0.005 0.0035"/>
      <geom name="clip_wall_nx" pos="-0.0048 0 -0.0005" size="0.0015 0.005 0.0035"/>
      <site name="clip_seat" pos="0 0 0" size="0.002" rgba="0 1 0 0"/>
      <!-- The snap lips: rounded bars on sprung slides, preloaded against their stops. -->
      <body name="clip_lip_px" pos="0.004 0 0.0045">
        <joint name="clip_lip_px" class="clip_lip"/>
        <geom name="clip_lip_px" class="clip_lip"/>
      </body>
      <body name="clip_lip_nx" pos="-0.004 0 0.0045">
        <joint name="clip_lip_nx" class="clip_lip" axis="-1 0 0"/>
        <geom name="clip_lip_nx" class="clip_lip"/>
      </body>
    </body>
    <!-- The guide post the string runs over to the nut (visual only). -->
    <body name="guide" pos="0.458026 0.195548 0.0">
      <geom name="guide_post" type="capsule" fromto="0 0 0 0 0 0.018296" size="0.004" contype="0" conaffinity="0"
            rgba="0.3 0.3 0.32 1"/>
      <site name="guide" pos="0 0 0.022296" size="0.003" rgba="0.9 0.8 0.2 0"/>
    </body>
  </worldbody>
  <tendon>
    <spatial name="nut_string" width="0.0008" rgba="0.9 0.9 0.9 1">
      <site site="tool/rope_end"/>
      <site site="guide"/>
    </spatial>
  </tendon>
  <actuator>
    <!-- The nut's weight on the string: a constant pull (ctrl is always 0; force = biasprm[0]). -->
    <general name="nut" tendon="nut_string" gainprm="0" biastype="affine" biasprm="-0.4 0 0"/>
  </actuator>
</mujoco>
