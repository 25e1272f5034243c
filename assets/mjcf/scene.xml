<!--
  The sorting cell: workstation table, the arm (included), six sorting bins, lights and the fixed
  eye-to-hand RGB-D camera. The world frame is the robot base frame (DH base): x forward over the
  table, z up, the table top at z = 0 and the floor 0.8 m below it. The gripper and the parts are
  composed onto this scene in code (twin.scene.compose) with MjSpec.
  Derivation:
  1. Camera: the D435 colour stream at 640 x 480 (fx 612, fy 611, cx 314, cy 238, no distortion),
     0.80 m above the table over the middle of the work area, tilted 7 degrees about the x axis so the
     arm approaches from the image bottom. MuJoCo's principal offset is measured from the image
     centre with the sign flipped,
     in GL pixel-edge coordinates (checked by render tests): (320 - 314 - 0.5, 240 - 238 - 0.5) px.
  2. Rendering: no shadows and no multisampling (10x cost on a software rasteriser, and clean
     segmentation ids need offsamples 0); headlight plus two directional lights; the offscreen
     buffer is the camera's 640 x 480 (a larger one costs every pass a larger clear).
     The floor and table top are geom group 1 (background surfaces): the camera's segmentation
     pass hides that group.
  3. Contacts: elliptic friction cones and impratio 10 for slip-free grasps; implicitfast.
-->
<mujoco model="sorting_cell">
  <include file="ur5e.xml"/>

  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <statistic center="0.35 0 0.1" extent="1.6"/>

  <visual>
    <global offwidth="640" offheight="480" azimuth="150" elevation="-30"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <map znear="0.01" zfar="20"/>
    <rgba haze="0.15 0.25 0.35 1"/>
  </visual>

  <default>
    <default class="cell_visual">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
    <default class="cell_collision">
      <geom group="3" condim="3" friction="0.8 0.01 0.001"/>
    </default>
    <default class="bin">
      <geom type="box" group="2" condim="3" friction="0.6 0.01 0.001" material="bin_grey"/>
    </default>
  </default>

  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.32 0.33 0.35" rgb2="0.28 0.29 0.31"
             width="256" height="256" mark="none"/>
    <material name="floor" texture="floor" texrepeat="6 6" reflectance="0"/>
    <texture name="tabletop" type="2d" builtin="flat" rgb1="0.55 0.56 0.54" width="64" height="64"
             random="0.04" rgb2="0.45 0.46 0.44" mark="random" markrgb="0.5 0.5 0.5"/>
    <material name="tabletop" texture="tabletop" texrepeat="4 4" specular="0.1" shininess="0.1"/>
    <material name="table_frame" rgba="0.2 0.22 0.25 1" specular="0.3"/>
    <material name="bin_grey" rgba="0.35 0.38 0.42 1" specular="0.1"/>
    <material name="camera_body" rgba="0.15 0.15 0.16 1" specular="0.4"/>
    <material name="camera_glass" rgba="0.02 0.02 0.03 1" specular="0.9" shininess="0.9"/>
    <material name="label_screwdriver" rgba="0.85 0.25 0.2 1"/>
    <material name="label_valve" rgba="0.95 0.6 0.1 1"/>
    <material name="label_tee_valve" rgba="0.9 0.85 0.15 1"/>
    <material name="label_elbow" rgba="0.25 0.7 0.3 1"/>
    <material name="label_six_port_valve" rgba="0.2 0.45 0.85 1"/>
    <material name="label_flange_coupling" rgba="0.6 0.3 0.75 1"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.6 -0.6 1.6" dir="-0.3 0.4 -1" directional="true" castshadow="false"
           diffuse="0.45 0.45 0.45" specular="0.2 0.2 0.2"/>
    <light name="fill" pos="0.2 0.8 1.4" dir="0.1 -0.5 -1" directional="true" castshadow="false"
           diffuse="0.25 0.25 0.27" specular="0.05 0.05 0.05"/>
    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 -0.8" material="floor" class="cell_collision" group="1"/>

    <!-- Workstation table: 1.5 x 1.4 m, top surface at z = 0. -->
    <body name="table">
      <geom name="table_top" type="box" size="0.75 0.7 0.02" pos="0.3 0 -0.02" material="tabletop"
            class="cell_collision" group="1"/>
      <geom class="cell_visual" type="box" size="0.03 0.03 0.39" pos="-0.4 -0.65 -0.43" material="table_frame"/>
      <geom class="cell_visual" type="box" size="0.03 0.03 0.39" pos="-0.4 0.65 -0.43" material="table_frame"/>
      <geom class="cell_visual" type="box" size="0.03 0.03 0.39" pos="1.0 -0.65 -0.43" material="table_frame"/>
      <geom class="cell_visual" type="box" size="0.03 0.03 0.39" pos="1.0 0.65 -0.43" material="table_frame"/>
      <site name="work_area" type="box" size="0.19 0.23 0.001" pos="0.52 0 0.001" rgba="0.2 0.8 0.2 0.2" group="5"/>
    </body>

    <!-- Camera mast and the D435 body, behind the work area. -->
    <body name="camera_mount">
      <geom class="cell_visual" type="cylinder" size="0.015 0.43" pos="1.0 0.10 0.43" material="table_frame"/>
      <geom class="cell_visual" type="box" size="0.24 0.012 0.012" pos="0.76 0.10 0.81" material="table_frame"/>
      <geom class="cell_visual" type="box" size="0.0125 0.045 0.0125" pos="0.52 0.10 0.815" material="camera_body"/>
      <geom class="cell_visual" type="cylinder" size="0.006 0.001" pos="0.52 0.10 0.8015" material="camera_glass"/>
      <camera name="d435_color" mode="fixed" pos="0.52 0.10 0.80" xyaxes="0 -0.99237 0.12380 1 0 0"
              resolution="640 480" sensorsize="0.00384 0.00288" focalpixel="612 611" principalpixel="5.5 1.5"/>
    </body>

    <!-- Six sorting bins, one per part class: 19.4 x 19.4 cm inside, 9 cm deep. The six-port valve's
         (132 x 126 x 81 mm: one to a 19.4 cm floor, and a third valve lay 16 cm up and slid off into the
         next bin) reaches 12 cm further out, to the table's edge: 19.4 x 31.4 cm, two valves side by
         side. The extension (its last three geoms, the outer wall moved out) lies outside the camera's
         view, so the frames are the same as with the square bin. The labelled wall faces the work area. -->
    <body name="bin_screwdriver" pos="0.20 -0.47 0">
      <geom class="bin" size="0.105 0.105 0.004" pos="0 0 0.004"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 -0.101 0.045"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 0.101 0.045" material="label_screwdriver"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="-0.101 0 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="0.101 0 0.045"/>
      <site name="bin_screwdriver" pos="0 0 0.008" size="0.01" group="5"/>
    </body>
    <body name="bin_valve" pos="0.42 -0.47 0">
      <geom class="bin" size="0.105 0.105 0.004" pos="0 0 0.004"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 -0.101 0.045"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 0.101 0.045" material="label_valve"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="-0.101 0 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="0.101 0 0.045"/>
      <site name="bin_valve" pos="0 0 0.008" size="0.01" group="5"/>
    </body>
    <body name="bin_tee_valve" pos="0.64 -0.47 0">
      <geom class="bin" size="0.105 0.105 0.004" pos="0 0 0.004"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 -0.101 0.045"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 0.101 0.045" material="label_tee_valve"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="-0.101 0 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="0.101 0 0.045"/>
      <site name="bin_tee_valve" pos="0 0 0.008" size="0.01" group="5"/>
    </body>
    <body name="bin_elbow" pos="0.20 0.47 0">
      <geom class="bin" size="0.105 0.105 0.004" pos="0 0 0.004"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 -0.101 0.045" material="label_elbow"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 0.101 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="-0.101 0 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="0.101 0 0.045"/>
      <site name="bin_elbow" pos="0 0 0.008" size="0.01" group="5"/>
    </body>
    <body name="bin_six_port_valve" pos="0.42 0.47 0">
      <geom class="bin" size="0.105 0.105 0.004" pos="0 0 0.004"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 -0.101 0.045" material="label_six_port_valve"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 0.221 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="-0.101 0 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="0.101 0 0.045"/>
      <geom class="bin" size="0.105 0.06 0.004" pos="0 0.165 0.004"/>
      <geom class="bin" size="0.004 0.06 0.045" pos="-0.101 0.157 0.045"/>
      <geom class="bin" size="0.004 0.06 0.045" pos="0.101 0.157 0.045"/>
      <site name="bin_six_port_valve" pos="0 0 0.008" size="0.01" group="5"/>
    </body>
    <body name="bin_flange_coupling" pos="0.64 0.47 0">
      <geom class="bin" size="0.105 0.105 0.004" pos="0 0 0.004"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 -0.101 0.045" material="label_flange_coupling"/>
      <geom class="bin" size="0.105 0.004 0.045" pos="0 0.101 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="-0.101 0 0.045"/>
      <geom class="bin" size="0.004 0.097 0.045" pos="0.101 0 0.045"/>
      <site name="bin_flange_coupling" pos="0 0 0.008" size="0.01" group="5"/>
    </body>
  </worldbody>
</mujoco>
