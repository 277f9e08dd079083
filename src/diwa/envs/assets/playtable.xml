<!--
  PlayTable: a CALVIN-like tabletop for diwa.
  Frame: table top at z = 0, the robot stands at -y looking towards +y (so "left" is -x).
  Collision groups: static scenery contype 1, articulated objects contype 2 (they collide
  only with the gripper and the blocks), gripper and blocks contype 4 / conaffinity 7.
-->
<mujoco model="playtable">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="pyramidal"/>
  <size nuserdata="3"/>  <!-- userdata: led_on, bulb_on, button_latched -->
  <visual>
    <global offwidth="256" offheight="256"/>
    <quality shadowsize="0"/>
  </visual>

  <default>
    <geom friction="1 0.01 0.001" solref="0.01 1"/>
    <default class="static">
      <geom contype="1" conaffinity="0" rgba="0.62 0.5 0.38 1"/>
    </default>
    <default class="articulated">
      <geom contype="2" conaffinity="0" rgba="0.85 0.85 0.8 1"/>
    </default>
    <default class="handle">
      <geom contype="2" conaffinity="0" rgba="0.2 0.2 0.22 1" type="capsule" size="0.008"/>
    </default>
    <default class="dynamic">
      <geom contype="4" conaffinity="7"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>

  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.3 0.3 0.32" rgb2="0.25 0.25 0.27" width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="6 6"/>
  </asset>

  <worldbody>
    <light pos="0 -0.3 1.2" dir="0 0.2 -1" diffuse="0.9 0.9 0.9"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" material="floor" class="visual"/>
    <geom name="table" class="static" type="box" pos="0 0 -0.02" size="0.45 0.35 0.02" rgba="0.7 0.58 0.44 1"/>

    <!-- Back cabinet with the sliding door in front of it, the lightbulb on top. -->
    <geom name="cabinet" class="static" type="box" pos="-0.17 0.27 0.15" size="0.23 0.05 0.15"/>
    <geom name="lightbulb" class="visual" type="sphere" pos="-0.32 0.27 0.33" size="0.025" rgba="0.3 0.3 0.25 1"/>
    <body name="slider" pos="-0.17 0.2075 0.15">
      <joint name="slider" type="slide" axis="1 0 0" range="-0.12 0.12" damping="8" frictionloss="0.3" armature="0.05"/>
      <geom name="slider_door" class="articulated" type="box" size="0.1 0.0075 0.11" mass="0.5" rgba="0.55 0.7 0.85 1"/>
      <geom name="slider_handle" class="handle" fromto="-0.04 -0.0575 0 0.04 -0.0575 0" mass="0.02"/>
      <geom class="handle" fromto="-0.04 -0.0075 0 -0.04 -0.0575 0" size="0.006" mass="0.01"/>
      <geom class="handle" fromto="0.04 -0.0075 0 0.04 -0.0575 0" size="0.006" mass="0.01"/>
    </body>

    <!-- Drawer chest on the right; the drawer opens towards the robot (-y). -->
    <geom name="chest_top" class="static" type="box" pos="0.25 0.2 0.13" size="0.13 0.12 0.01"/>
    <geom name="chest_left" class="static" type="box" pos="0.125 0.2 0.06" size="0.005 0.12 0.06"/>
    <geom name="chest_right" class="static" type="box" pos="0.375 0.2 0.06" size="0.005 0.12 0.06"/>
    <geom name="chest_back" class="static" type="box" pos="0.25 0.315 0.06" size="0.13 0.005 0.06"/>
    <body name="drawer" pos="0.25 0.08 0.06">
      <joint name="drawer" type="slide" axis="0 -1 0" range="0 0.16" damping="6" frictionloss="0.3" armature="0.05"/>
      <geom name="drawer_front" class="articulated" type="box" pos="0 0 0" size="0.115 0.005 0.055" mass="0.3" rgba="0.8 0.75 0.6 1"/>
      <geom class="articulated" type="box" pos="0 0.11 -0.05" size="0.11 0.11 0.005" mass="0.2"/>
      <geom class="articulated" type="box" pos="0 0.22 -0.02" size="0.11 0.005 0.03" mass="0.1"/>
      <geom name="drawer_handle" class="handle" fromto="-0.06 -0.055 -0.005 0.06 -0.055 -0.005" mass="0.02"/>
      <geom class="handle" fromto="-0.06 -0.005 -0.005 -0.06 -0.055 -0.005" size="0.006" mass="0.01"/>
      <geom class="handle" fromto="0.06 -0.005 -0.005 0.06 -0.055 -0.005" size="0.006" mass="0.01"/>
    </body>

    <!-- Switch on top of the chest: sliding it back (+y) turns the lightbulb on. -->
    <geom name="switch_rail" class="visual" type="box" pos="0.25 0.21 0.141" size="0.006 0.06 0.001" rgba="0.2 0.2 0.2 1"/>
    <body name="switch" pos="0.25 0.16 0.165">
      <joint name="switch" type="slide" axis="0 1 0" range="0 0.08" damping="3" frictionloss="0.2" armature="0.02"/>
      <geom name="switch_knob" class="articulated" type="box" size="0.016 0.01 0.025" mass="0.05" rgba="0.9 0.8 0.1 1"/>
    </body>

    <!-- Push button on the left front of the table: each press toggles the LED. -->
    <geom name="button_housing" class="static" type="cylinder" pos="-0.25 -0.05 0.01" size="0.034 0.01" rgba="0.3 0.3 0.3 1"/>
    <body name="button" pos="-0.25 -0.05 0.03">
      <joint name="button" type="slide" axis="0 0 1" range="-0.02 0" stiffness="60" springref="0.01" damping="8" armature="0.01"/>
      <geom name="button_cap" class="articulated" type="cylinder" size="0.022 0.008" mass="0.02" rgba="0.85 0.15 0.15 1"/>
    </body>
    <geom name="led" class="visual" type="sphere" pos="-0.16 -0.05 0.008" size="0.012" rgba="0.2 0.3 0.2 1"/>

    <!-- Coloured blocks. -->
    <body name="block_red" pos="-0.05 -0.05 0.02">
      <freejoint name="block_red"/>
      <geom class="dynamic" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.85 0.2 0.2 1"/>
    </body>
    <body name="block_blue" pos="0.05 -0.1 0.02">
      <freejoint name="block_blue"/>
      <geom class="dynamic" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.2 0.3 0.85 1"/>
    </body>
    <body name="block_pink" pos="-0.12 -0.15 0.02">
      <freejoint name="block_pink"/>
      <geom class="dynamic" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.9 0.5 0.7 1"/>
    </body>

    <!-- The gripper: a free body welded to a mocap target; fingers point down (-z). -->
    <body name="gripper_target" mocap="true" pos="0 -0.1 0.25"/>
    <body name="gripper" pos="0 -0.1 0.25" gravcomp="1">
      <freejoint name="gripper"/>
      <geom name="palm" class="dynamic" type="box" size="0.02 0.035 0.01" mass="0.5" rgba="0.25 0.25 0.28 1"/>
      <site name="ee" pos="0 0 -0.085" size="0.005" rgba="1 0 0 0"/>
      <camera name="gripper_cam" pos="0 -0.04 -0.01" xyaxes="1 0 0 0 0.87 0.5" fovy="75"/>
      <body name="finger_left" pos="0 0.008 -0.05" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.03" damping="2" armature="0.01"/>
        <geom name="finger_left" class="dynamic" type="box" size="0.008 0.006 0.04" mass="0.05" rgba="0.4 0.4 0.45 1" friction="1.5 0.01 0.001"/>
      </body>
      <body name="finger_right" pos="0 -0.008 -0.05" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.03" damping="2" armature="0.01"/>
        <geom name="finger_right" class="dynamic" type="box" size="0.008 0.006 0.04" mass="0.05" rgba="0.4 0.4 0.45 1" friction="1.5 0.01 0.001"/>
      </body>
    </body>

    <camera name="static_cam" pos="0 -0.75 0.55" xyaxes="1 0 0 0 0.6 0.8" fovy="50"/>
  </worldbody>

  <equality>
    <weld name="gripper_weld" body1="gripper_target" body2="gripper" solref="0.01 1"/>
  </equality>

  <actuator>
    <position name="finger_left" joint="finger_left" kp="300" ctrlrange="0 0.03"/>
    <position name="finger_right" joint="finger_right" kp="300" ctrlrange="0 0.03"/>
  </actuator>
</mujoco>
