<!--
  Parallel two-finger gripper with an ArUco marker plate, tool only.
  Derivation:
  1. Frame: the gripper body frame is the flange frame (z out of the flange). The fingers move along
     y; the `tcp` site sits between the finger pads, 142 mm from the flange, with z the approach
     direction and y the closing axis.
  2. Stroke: each finger slides 0..45 mm, so the pads open to 90 mm and close to 0 (Robotiq 2F-85
     class). The two slides are coupled by an equality constraint and driven through one fixed
     tendon (sum of both slides) by a force-limited position servo: the squeeze force per finger
     saturates at the actuator's forcerange (default 60 N, changeable at run time).
  3. Grip: four 9 x 9 mm rubber pads per finger, condim 4 (torsional friction), friction 1.0; the
     scene uses elliptic friction cones with impratio 10, which cut slip by an order of magnitude.
  4. Payload: the gripper's weight is compensated (gravcomp) like a payload configured in the
     arm's controller, so that the arm servos do not sag under it; a grasped part is not.
  5. Marker: an 80 mm plate on a bracket at the flange, offset 75 mm from the tool axis, carries the
     ArUco DICT_4X4_50 id 0 marker (60 mm black square) facing back along -z, i.e. up towards a fixed
     overhead camera when the tool points down. The `marker` site is the marker centre in the ArUco
     convention (x right, y up, z out of the face); `marker_length` holds its side length in metres.
-->
<mujoco model="gripper">
  <compiler angle="radian" autolimits="true" texturedir="textures"/>
  <option integrator="implicitfast"/>

  <default>
    <default class="gripper">
      <material specular="0.3" shininess="0.3"/>
      <joint type="slide" axis="0 -1 0" range="0 0.045" armature="0.01" damping="2"/>
      <default class="gripper_visual">
        <geom type="box" contype="0" conaffinity="0" group="2" density="0"/>
      </default>
      <default class="gripper_collision">
        <geom type="box" group="3" density="0" condim="3" friction="0.6 0.005 0.0001"/>
        <default class="pad">
          <geom size="0.0045 0.0015 0.0045" condim="4" friction="1.0 0.01 0.0001"
                solref="0.004 1" solimp="0.95 0.99 0.001" priority="1" material="rubber"/>
        </default>
      </default>
    </default>
  </default>

  <asset>
    <material class="gripper" name="aluminium" rgba="0.78 0.79 0.80 1" specular="0.6" shininess="0.5"/>
    <material class="gripper" name="anodised" rgba="0.12 0.13 0.15 1"/>
    <material class="gripper" name="rubber" rgba="0.05 0.05 0.05 1" specular="0.05"/>
    <material class="gripper" name="plate_white" rgba="0.95 0.95 0.95 1" specular="0.1"/>
    <texture name="aruco" type="2d" file="aruco_dict_4x4_50_0.png"/>
    <material name="aruco" texture="aruco" rgba="1 1 1 1" specular="0" shininess="0"/>
    <!-- An 80 x 80 x 1 mm tile; its -z face carries the whole marker texture (white quiet zone included). -->
    <mesh name="marker_tile"
          vertex="-0.04 -0.04 0  0.04 -0.04 0  0.04 0.04 0  -0.04 0.04 0
                  -0.04 -0.04 0.001  0.04 -0.04 0.001  0.04 0.04 0.001  -0.04 0.04 0.001"
          texcoord="0 0  1 0  1 1  0 1  0 0  1 0  1 1  0 1"
          face="0 2 1  0 3 2  4 5 6  4 6 7  0 1 5  0 5 4  1 2 6  1 6 5  2 3 7  2 7 6  3 0 4  3 4 7"/>
  </asset>

  <worldbody>
    <body name="gripper" childclass="gripper" gravcomp="1">
      <inertial mass="0.85" pos="0 0 0.045" diaginertia="0.0012 0.0010 0.0006"/>
      <geom class="gripper_visual" type="cylinder" size="0.04 0.006" pos="0 0 0.006" material="aluminium"/>
      <geom class="gripper_visual" size="0.03 0.05 0.03" pos="0 0 0.042" material="anodised"/>
      <geom class="gripper_visual" size="0.026 0.056 0.004" pos="0 0 0.068" material="aluminium"/>
      <geom class="gripper_collision" size="0.03 0.05 0.034" pos="0 0 0.038"/>
      <!-- marker bracket and plate -->
      <geom class="gripper_visual" size="0.02 0.012 0.003" pos="0.045 0 0.009" material="aluminium"/>
      <geom class="gripper_visual" size="0.041 0.041 0.002" pos="0.085 0 0.009" material="plate_white"/>
      <geom name="marker_tile" class="gripper_visual" type="mesh" mesh="marker_tile" material="aruco" pos="0.085 0 0.0059"/>
      <geom class="gripper_collision" size="0.041 0.041 0.003" pos="0.085 0 0.009"/>
      <site name="marker" pos="0.085 0 0.0059" quat="0 1 0 0" size="0.003" group="4"/>
      <site name="tcp" pos="0 0 0.142" size="0.004" rgba="1 0 0 1" group="4"/>

      <body name="left_finger" pos="0 0.045 0.072" gravcomp="1">
        <inertial mass="0.08" pos="0 0.006 0.04" diaginertia="5e-5 5e-5 1e-5"/>
        <joint name="left_finger_joint"/>
        <geom class="gripper_visual" size="0.012 0.0045 0.04" pos="0 0.0075 0.04" material="aluminium"/>
        <geom class="gripper_collision" size="0.012 0.0045 0.04" pos="0 0.0075 0.04"/>
        <geom class="pad" pos="0.005 0.0015 0.065"/>
        <geom class="pad" pos="-0.005 0.0015 0.065"/>
        <geom class="pad" pos="0.005 0.0015 0.075"/>
        <geom class="pad" pos="-0.005 0.0015 0.075"/>
        <geom class="gripper_visual" size="0.0095 0.0015 0.0095" pos="0 0.0015 0.07" material="rubber"/>
      </body>
      <body name="right_finger" pos="0 -0.045 0.072" quat="0 0 0 1" gravcomp="1">
        <inertial mass="0.08" pos="0 0.006 0.04" diaginertia="5e-5 5e-5 1e-5"/>
        <joint name="right_finger_joint"/>
        <geom class="gripper_visual" size="0.012 0.0045 0.04" pos="0 0.0075 0.04" material="aluminium"/>
        <geom class="gripper_collision" size="0.012 0.0045 0.04" pos="0 0.0075 0.04"/>
        <geom class="pad" pos="0.005 0.0015 0.065"/>
        <geom class="pad" pos="-0.005 0.0015 0.065"/>
        <geom class="pad" pos="0.005 0.0015 0.075"/>
        <geom class="pad" pos="-0.005 0.0015 0.075"/>
        <geom class="gripper_visual" size="0.0095 0.0015 0.0095" pos="0 0.0015 0.07" material="rubber"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="gripper" body2="left_finger"/>
    <exclude body1="gripper" body2="right_finger"/>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <tendon>
    <fixed name="grip">
      <joint joint="left_finger_joint" coef="1"/>
      <joint joint="right_finger_joint" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <joint joint1="left_finger_joint" joint2="right_finger_joint" solref="0.005 1"/>
  </equality>

  <actuator>
    <!-- ctrl = closing of both fingers together [m]: 0 open (90 mm), 0.09 fully closed. -->
    <position name="grip" tendon="grip" ctrlrange="0 0.09" kp="4000" kv="20" forcerange="-60 60"/>
  </actuator>

  <custom>
    <numeric name="marker_length" data="0.06"/>
    <numeric name="marker_id" data="0"/>
  </custom>
</mujoco>
