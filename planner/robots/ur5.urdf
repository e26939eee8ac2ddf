<?xml version="1.0"?>
<!--
  Universal Robots UR5 with a wrist camera, for the bundled cell "ur5-shelf".

  Kinematics and limits: ur5_robot.urdf of example-robot-data 6.0.0 (upstream
  ros-industrial/universal_robot, ur_description), BSD-3-Clause license:
  Copyright (c) 2013-2017, Universal Robots A/S and the ROS-Industrial contributors;
  redistribution with or without modification permitted provided this notice and the
  license's disclaimer are kept (https://opensource.org/license/bsd-3-clause).

  Collision geometry: one capsule per link, derived here from that package's collision
  meshes (meshes/ur5/collision/*.stl) by planner.shapes.Shape.swept_sphere (principal
  axis, radius = farthest vertex from it, cylindrical part as short as the caps allow),
  then rounded up: radius +1 mm, lengths to the next mm. tests/test_ur5_cell.py checks
  that every capsule contains every vertex of its mesh when example-robot-data is
  installed. The capsule "length" is that of the cylindrical part (drake/pybullet).
  The camera, bracket and gripper are this project's (inference, no datasheet).
-->
<robot name="ur5">
  <link name="base_link">
    <collision name="base">
      <origin xyz="0.0000 -0.0183 0.0090" rpy="3.1271 1.5664 -1.5708" />
      <geometry>
        <capsule radius="0.076" length="0.053" />
      </geometry>
    </collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link" />
    <child link="shoulder_link" />
    <origin rpy="0.0 0.0 0.0" xyz="0.0 0.0 0.089159" />
    <axis xyz="0 0 1" />
    <limit effort="150.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.15" />
    <dynamics damping="0.0" friction="0.0" />
  </joint>
  <link name="shoulder_link">
    <collision name="shoulder">
      <origin xyz="0.0001 0.0048 -0.0004" rpy="-3.1001 -0.2745 -1.5708" />
      <geometry>
        <capsule radius="0.089" length="0.007" />
      </geometry>
    </collision>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link" />
    <child link="upper_arm_link" />
    <origin rpy="0.0 1.57079632679 0.0" xyz="0.0 0.13585 0.0" />
    <axis xyz="0 1 0" />
    <limit effort="150.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.15" />
    <dynamics damping="0.0" friction="0.0" />
  </joint>
  <link name="upper_arm_link">
    <collision name="upper_arm">
      <origin xyz="-0.0002 0.0017 0.2126" rpy="-0.0015 0.0010 1.5708" />
      <geometry>
        <capsule radius="0.091" length="0.427" />
      </geometry>
    </collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link" />
    <child link="forearm_link" />
    <origin rpy="0.0 0.0 0.0" xyz="0.0 -0.1197 0.425" />
    <axis xyz="0 1 0" />
    <limit effort="150.0" lower="-3.14159265359" upper="3.14159265359" velocity="3.15" />
    <dynamics damping="0.0" friction="0.0" />
  </joint>
  <link name="forearm_link">
    <collision name="forearm">
      <origin xyz="0.0003 -0.0012 0.1853" rpy="0.0015 -0.0903 1.5708" />
      <geometry>
        <capsule radius="0.079" length="0.420" />
      </geometry>
    </collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link" />
    <child link="wrist_1_link" />
    <origin rpy="0.0 1.57079632679 0.0" xyz="0.0 0.0 0.39225" />
    <axis xyz="0 1 0" />
    <limit effort="28.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.2" />
    <dynamics damping="0.0" friction="0.0" />
  </joint>
  <link name="wrist_1_link">
    <collision name="wrist_1">
      <origin xyz="0.0001 0.0900 -0.0045" rpy="0.0110 0.0438 1.5708" />
      <geometry>
        <capsule radius="0.059" length="0.023" />
      </geometry>
    </collision>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link" />
    <child link="wrist_2_link" />
    <origin rpy="0.0 0.0 0.0" xyz="0.0 0.093 0.0" />
    <axis xyz="0 0 1" />
    <limit effort="28.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.2" />
    <dynamics damping="0.0" friction="0.0" />
  </joint>
  <link name="wrist_2_link">
    <collision name="wrist_2">
      <origin xyz="-0.0001 -0.0047 0.0913" rpy="3.1295 -1.5484 -1.5708" />
      <geometry>
        <capsule radius="0.058" length="0.027" />
      </geometry>
    </collision>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link" />
    <child link="wrist_3_link" />
    <origin rpy="0.0 0.0 0.0" xyz="0.0 0.0 0.09465" />
    <axis xyz="0 1 0" />
    <limit effort="28.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.2" />
    <dynamics damping="0.0" friction="0.0" />
  </joint>
  <link name="wrist_3_link">
    <collision name="wrist_3">
      <origin xyz="-0.0000 0.0646 0.0026" rpy="3.1305 0.0940 -1.5708" />
      <geometry>
        <capsule radius="0.043" length="0.010" />
      </geometry>
    </collision>
  </link>
  <joint name="ee_fixed_joint" type="fixed">
    <parent link="wrist_3_link" />
    <child link="ee_link" />
    <origin rpy="0.0 0.0 1.57079632679" xyz="0.0 0.0823 0.0" />
  </joint>
  <link name="ee_link">
    </link>
  <link name="base">
    </link>
  <joint name="base_link-base_fixed_joint" type="fixed">
    <origin rpy="0 0 -3.14159265359" xyz="0 0 0" />
    <parent link="base_link" />
    <child link="base" />
  </joint>
  <link name="tool0">
    </link>
  <joint name="wrist_3_link-tool0_fixed_joint" type="fixed">
    <origin rpy="-1.57079632679 0 0" xyz="0 0.0823 0" />
    <parent link="wrist_3_link" />
    <child link="tool0" />
  </joint>
  <link name="world" />
  <joint name="world_joint" type="fixed">
    <parent link="world" />
    <child link="base_link" />
    <origin rpy="0.0 0.0 0.0" xyz="0.0 0.0 0.0" />
  </joint>

  <!-- Wrist camera and tool (this project's, not from the description): a 90 x 42 x 25 mm
       camera on a bracket 7 cm off the flange axis, looking along tool0's z; a 70 mm
       diameter, 11 cm long gripper on the flange. eTc below is the cell's camera.mount inverted. -->
  <joint name="tool_joint" type="fixed">
    <parent link="tool0"/>
    <child link="tool"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
  </joint>
  <link name="tool">
    <collision name="gripper">
      <origin xyz="0 0 -0.065" rpy="0 0 0"/>
      <geometry><capsule radius="0.035" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="tool0"/>
    <child link="camera"/>
    <origin xyz="0 0.07 0.03" rpy="0 0 0"/>
  </joint>
  <link name="camera">
    <collision name="camera_body">
      <origin xyz="0 0 -0.005" rpy="0 1.5707963 0"/>
      <geometry><capsule radius="0.026" length="0.064"/></geometry>
    </collision>
    <collision name="camera_bracket">
      <origin xyz="0 -0.035 -0.02" rpy="1.5707963 0 0"/>
      <geometry><capsule radius="0.012" length="0.05"/></geometry>
    </collision>
  </link>
</robot>
