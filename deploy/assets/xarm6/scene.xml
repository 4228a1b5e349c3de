<!-- The mock of the paper's real-world task: an xArm6 on a table, workpieces to pick, an open drawer to place them in,
     and a fixed RealSense-like camera. Open it as it is in MuJoCo's viewer (python -m mujoco.viewer - -mjcf scene.xml). -->
<mujoco model="xarm6 pick-and-place">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight diffuse="0.4 0.4 0.4" ambient="0.25 0.25 0.25" specular="0 0 0"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <model name="xarm6" file="xarm6.xml"/>
    <texture name="table_wood" type="2d" builtin="flat" rgb1="0.62 0.5 0.36" rgb2="0.55 0.43 0.3" width="64" height="64"
      mark="random" random="0.3" markrgb="0.5 0.38 0.26"/>
    <material name="table" texture="table_wood" texrepeat="3 3" rgba="1 1 1 1"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.3 0.3 0.32" rgb2="0.25 0.25 0.27" width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    <material name="drawer" rgba="0.85 0.85 0.8 1"/>
  </asset>

  <default>
    <default class="scene_visual"><geom contype="0" conaffinity="0" group="2"/></default>
    <default class="workpiece"><geom type="box" size="0.02 0.02 0.02" density="600" friction="1 0.01 0.001"
      condim="4" solref="0.004 1"/></default>
    <default class="drawer"><geom type="box" material="drawer" friction="0.8 0.01 0.001"/></default>
  </default>

  <worldbody>
    <light name="key" pos="0.6 -0.6 1.6" dir="-0.2 0.4 -1" diffuse="0.7 0.7 0.7" specular="0.2 0.2 0.2" castshadow="true"/>
    <light name="fill" pos="-0.2 0.8 1.4" dir="0.3 -0.5 -1" diffuse="0.35 0.35 0.35" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.75" material="floor" contype="0" conaffinity="0"/>
    <body name="table">
      <geom name="table_top" type="box" pos="0.35 0 -0.02" size="0.55 0.6 0.02" material="table"/>
      <geom class="scene_visual" type="box" pos="0.35 0 -0.39" size="0.5 0.55 0.35" rgba="0.35 0.3 0.25 1"/>
    </body>

    <attach model="xarm6" body="link_base" prefix=""/>

    <!-- The workpieces: workpiece0 is the one the task asks for; the others are there to be ignored. -->
    <body name="workpiece0" pos="0.4 -0.1 0.02">
      <freejoint name="workpiece0"/>
      <geom name="workpiece0" class="workpiece" rgba="0.85 0.2 0.15 1"/>
    </body>
    <body name="workpiece1" pos="0.3 -0.2 0.02">
      <freejoint name="workpiece1"/>
      <geom name="workpiece1" class="workpiece" type="cylinder" size="0.018 0.02" rgba="0.15 0.35 0.85 1"/>
    </body>

    <!-- The open drawer: its inner space is 0.16 x 0.20 m and 0.06 m deep. -->
    <body name="drawer" pos="0.42 0.26 0">
      <geom name="drawer_bottom" class="drawer" pos="0 0 0.005" size="0.09 0.11 0.005"/>
      <geom name="drawer_front" class="drawer" pos="-0.085 0 0.035" size="0.005 0.11 0.03"/>
      <geom name="drawer_back" class="drawer" pos="0.085 0 0.035" size="0.005 0.11 0.03"/>
      <geom name="drawer_left" class="drawer" pos="0 0.105 0.035" size="0.08 0.005 0.03"/>
      <geom name="drawer_right" class="drawer" pos="0 -0.105 0.035" size="0.08 0.005 0.03"/>
      <site name="drawer_inside" pos="0 0 0.035" size="0.08 0.1 0.03" type="box" rgba="0 1 0 0.1" group="4"/>
    </body>

    <!-- A RealSense D435-like colour camera (vertical field of view 42 degrees) on a fixed mount. -->
    <camera name="realsense" pos="1.1 -0.55 0.75" xyaxes="0.6402 0.7682 0 -0.4468 0.3723 0.8135" fovy="42"/>
    <site name="camera_target" pos="0.38 0.05 0.08" size="0.01" group="4"/>
  </worldbody>
</mujoco>
