<!--
  EyeSight hand (thesis 004, Fig. 3.1 / §3; DESIGN.md §4), built by the project: a right hand with three digits
  (thumb, index, middle), three joints each, on a 6-DoF floating palm = 15 DoF, 15 position actuators.

  Frame: the palm body's origin is the wrist (kp_wrist_0). At qpos = 0 the palm faces -z (palm down), the fingers
  point along +x and the thumb lies in the palm plane along +y (right hand). Curling is a positive rotation that
  moves a finger toward -z (the palm side). Human-sized: palm 9 x 8 cm, index 9 cm, middle 10 cm, thumb 11 cm.

  Joint order (qpos), CONTRACT naming:
    root_x root_y root_z (slides along the parent frame's x, y, z)  root_rx root_ry root_rz (hinges, in sequence)
    thumb_rot (rotation about the palm's long axis, orthogonal to curling: swings the thumb under the palm,
               i.e. opposition)  thumb_mcp thumb_ip (curl)
    index_sway (side-to-side, about the palm normal)  index_mcp index_pip (curl)
    middle_sway middle_mcp middle_pip
  Actuators: act_<joint>, one per joint in the same order; ctrl = joint position targets (m or rad).
  The finger actuators are low-gain and back-drivable (the real hand is compliant and meant to collide); the root
  actuators stand in for the arm. Every actuator has a finite forcerange.
  Sensors: touch_thumb, touch_index, touch_middle (normal contact force on each distal phalanx, N).
  Sites: kp_tip_thumb, kp_tip_index, kp_tip_middle, kp_wrist_0 (wrist), kp_wrist_1 (index MCP),
         kp_wrist_2 (little-finger MCP side of the palm).
  Contact and joint defaults follow thesis Table 3.2 (damping 0.05, condim 3, friction 3, solimp 0.99 0.99 0.001,
  solref 0.0002 1, margin 1e-5); solver options (Table 3.1) belong to the scene that uses the hand.
-->
<mujoco model="eyesight_hand">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="eyesight">
      <joint damping="0.05" armature="0.001"/>
      <geom type="capsule" density="1000" condim="3" friction="3 1 0.0001" solimp="0.99 0.99 0.001"
            solref="0.0002 1" margin="1e-5" contype="1" conaffinity="1" rgba="0.85 0.85 0.8 1"/>
      <site group="4" rgba="1 0.2 0.2 0.5"/>
      <position kp="2" dampratio="0.7" forcerange="-1 1"/>
      <default class="root_slide">
        <joint type="slide" damping="5" armature="0"/>
        <position kp="600" dampratio="1" forcerange="-60 60"/>
      </default>
      <default class="root_hinge">
        <joint type="hinge" damping="0.5" armature="0.001"/>
        <position kp="20" dampratio="1" forcerange="-8 8"/>
      </default>
      <default class="finger">
        <geom size="0.009"/>
      </default>
      <default class="touch">
        <site type="capsule" size="0.0115" group="3" rgba="0.2 0.6 1 0.3"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="palm" childclass="eyesight">
      <joint name="root_x" class="root_slide" axis="1 0 0" range="-1 1"/>
      <joint name="root_y" class="root_slide" axis="0 1 0" range="-1 1"/>
      <joint name="root_z" class="root_slide" axis="0 0 1" range="-1 1"/>
      <joint name="root_rx" class="root_hinge" axis="1 0 0" range="-3.1416 3.1416"/>
      <joint name="root_ry" class="root_hinge" axis="0 1 0" range="-3.1416 3.1416"/>
      <joint name="root_rz" class="root_hinge" axis="0 0 1" range="-3.1416 3.1416"/>
      <geom name="palm" type="box" pos="0.045 0 0" size="0.045 0.04 0.011"/>
      <site name="kp_wrist_0" pos="0 0 0" size="0.005"/>
      <site name="kp_wrist_1" pos="0.09 0.024 0" size="0.005"/>
      <site name="kp_wrist_2" pos="0.085 -0.036 0" size="0.005"/>

      <!-- thumb: CMC near the wrist on the +y side; thumb_rot swings it from the palm plane (0) under the palm
           (about 1.6) and past the palm's midline (2.2), the opposition range of a human thumb -->
      <body name="thumb_metacarpal" pos="0.02 0.038 -0.006">
        <joint name="thumb_rot" axis="-1 0 0" range="0 2.2"/>
        <geom name="thumb_metacarpal" class="finger" fromto="0 0 0 0 0.04 0" size="0.0105"/>
        <body name="thumb_proximal" pos="0 0.04 0">
          <joint name="thumb_mcp" axis="0 0 -1" range="-0.2 1.2"/>
          <geom name="thumb_proximal" class="finger" fromto="0 0 0 0 0.035 0" size="0.0095"/>
          <body name="thumb_distal" pos="0 0.035 0">
            <joint name="thumb_ip" axis="0 0 -1" range="-0.2 1.4"/>
            <geom name="thumb_distal" class="finger" fromto="0 0 0 0 0.027 0" size="0.009"/>
            <site name="touch_thumb" class="touch" fromto="0 0.002 0 0 0.027 0"/>
            <site name="kp_tip_thumb" pos="0 0.036 0" size="0.004"/>
          </body>
        </body>
      </body>

      <!-- index: MCP is a universal joint (sway about the palm normal, then curl); PIP curls the fused
           middle+distal phalanx -->
      <body name="index_proximal" pos="0.09 0.024 0">
        <joint name="index_sway" axis="0 0 1" range="-0.35 0.35"/>
        <joint name="index_mcp" axis="0 1 0" range="-0.2 1.6"/>
        <geom name="index_proximal" class="finger" fromto="0 0 0 0.045 0 0"/>
        <body name="index_distal" pos="0.045 0 0">
          <joint name="index_pip" axis="0 1 0" range="0 1.8"/>
          <geom name="index_distal" class="finger" fromto="0 0 0 0.038 0 0" size="0.0085"/>
          <site name="touch_index" class="touch" fromto="0.002 0 0 0.038 0 0"/>
          <site name="kp_tip_index" pos="0.0465 0 0" size="0.004"/>
        </body>
      </body>

      <body name="middle_proximal" pos="0.09 0 0">
        <joint name="middle_sway" axis="0 0 1" range="-0.35 0.35"/>
        <joint name="middle_mcp" axis="0 1 0" range="-0.2 1.6"/>
        <geom name="middle_proximal" class="finger" fromto="0 0 0 0.05 0 0"/>
        <body name="middle_distal" pos="0.05 0 0">
          <joint name="middle_pip" axis="0 1 0" range="0 1.8"/>
          <geom name="middle_distal" class="finger" fromto="0 0 0 0.042 0 0" size="0.0085"/>
          <site name="touch_middle" class="touch" fromto="0.002 0 0 0.042 0 0"/>
          <site name="kp_tip_middle" pos="0.0505 0 0" size="0.004"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="act_root_x" class="root_slide" joint="root_x" ctrlrange="-1 1"/>
    <position name="act_root_y" class="root_slide" joint="root_y" ctrlrange="-1 1"/>
    <position name="act_root_z" class="root_slide" joint="root_z" ctrlrange="-1 1"/>
    <position name="act_root_rx" class="root_hinge" joint="root_rx" ctrlrange="-3.1416 3.1416"/>
    <position name="act_root_ry" class="root_hinge" joint="root_ry" ctrlrange="-3.1416 3.1416"/>
    <position name="act_root_rz" class="root_hinge" joint="root_rz" ctrlrange="-3.1416 3.1416"/>
    <position name="act_thumb_rot" class="eyesight" joint="thumb_rot" ctrlrange="0 2.2"/>
    <position name="act_thumb_mcp" class="eyesight" joint="thumb_mcp" ctrlrange="-0.2 1.2"/>
    <position name="act_thumb_ip" class="eyesight" joint="thumb_ip" ctrlrange="-0.2 1.4"/>
    <position name="act_index_sway" class="eyesight" joint="index_sway" ctrlrange="-0.35 0.35"/>
    <position name="act_index_mcp" class="eyesight" joint="index_mcp" ctrlrange="-0.2 1.6"/>
    <position name="act_index_pip" class="eyesight" joint="index_pip" ctrlrange="0 1.8"/>
    <position name="act_middle_sway" class="eyesight" joint="middle_sway" ctrlrange="-0.35 0.35"/>
    <position name="act_middle_mcp" class="eyesight" joint="middle_mcp" ctrlrange="-0.2 1.6"/>
    <position name="act_middle_pip" class="eyesight" joint="middle_pip" ctrlrange="0 1.8"/>
  </actuator>

  <sensor>
    <touch name="touch_thumb" site="touch_thumb"/>
    <touch name="touch_index" site="touch_index"/>
    <touch name="touch_middle" site="touch_middle"/>
  </sensor>
</mujoco>
