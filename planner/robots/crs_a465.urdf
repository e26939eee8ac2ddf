<?xml version="1.0"?>
<!--
  CRS A465, 6-DoF, with a flange-mounted Sony XC-HR70 camera and a two-finger gripper.

  Sources (docs/paper.md, "The robot: CRS A465"):
  - Kinematics: standard DH table (a [m], alpha, d [m], theta offset) of the public
    MATLAB script, the robotkinematicscatalogue CRS_A465 class and ReaK's
    build_P3R3R_model.cc, which agree:
      1: (0,     -90, 0.330,   0)   2: (0.305, 0, 0, -90)   3: (0, -90, 0, -90)
      4: (0,      90, 0.330,   0)   5: (0,   -90, 0,   0)   6: (0,   0, 0.076, 180)
    Link frame "link_i" is DH frame i-1 turned by joint i, so joint i's origin is the
    fixed part of DH row i-1 (Tz(d) Tx(a) Rx(alpha)) followed by Rz(theta offset of i).
    At q = 0 the arm points straight up and the flange is at z = 1.041 m.
  - Joint limits [deg]: +-175, +-90, +-110, +-180, +-105, +-180.
  - Max joint speeds [rad/s]: 3.14159, 3.14159, 3.14159, 2.98451, 3.01942, 2.98451.
  - Collision geometry: ReaK's proxy capped cylinders (length x radius [m]):
    shoulder housing 0.34 x 0.09, upper arm 0.30 x 0.07, forearm 0.33 x 0.07,
    forearm cable housing 0.15 x 0.075, wrist 0.0762 x 0.05. The fixed base column
    (0.30 x 0.10) never moves and is on base_link. Capsule "length" below is the
    length of the cylindrical part (URDF capsule convention, as in drake and pybullet).
    ReaK's end-effector sphere (r = 0.11) is replaced by explicit gripper and camera
    geometry, which is tighter and still covers both.
  - Camera: Sony XC-HR70 body about 29 x 29 x 30 mm plus a 4.8 mm C-mount lens
    (modelled as a 28 mm diameter, 30 mm long cylinder), on a bracket to the wrist.
    The "camera" frame is the paper's hand-measured cTe "Rz(90deg) Ry(-12.5deg)
    T(0, -0.085, 0.070)", read as the paper reads every pose (Table III, the object
    estimate): origin (0, -0.085, 0.070), rotation Rz(90) Ry(-12.5); inverted here,
    eTc = cTe^-1 (flange -> camera), z along the optical axis.
  - Gripper: two-finger servo gripper, inference (no datasheet in the paper): a
    90 x 50 x 60 mm body and two 12 x 20 x 50 mm fingers; tool frame between the
    fingertips, 0.10 m out of the flange.
-->
<robot name="crs_a465">
  <link name="base_link">
    <collision name="base_column">
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <geometry><cylinder radius="0.10" length="0.30"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05432619" upper="3.05432619" velocity="3.14159" effort="100"/>
  </joint>

  <link name="link1">
    <!-- shoulder housing 0.34 x 0.09, vertical on the turning column up to the shoulder axis -->
    <collision name="shoulder_housing">
      <origin xyz="0 0 0.28" rpy="0 0 0"/>
      <geometry><capsule radius="0.09" length="0.10"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <!-- DH row 1 fixed part Tz(0.330) Rx(-90) then Rz(-90) offset of joint 2 -->
    <origin xyz="0 0 0.330" rpy="-1.5707963267948966 -1.5707963267948966 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5707963267948966" upper="1.5707963267948966" velocity="3.14159" effort="100"/>
  </joint>

  <link name="link2">
    <!-- upper arm 0.30 x 0.07 along x (a2 = 0.305) -->
    <collision name="upper_arm">
      <origin xyz="0.1525 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><capsule radius="0.07" length="0.305"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <!-- DH row 2 fixed part Tx(0.305) then Rz(-90) offset of joint 3 -->
    <origin xyz="0.305 0 0" rpy="0 0 -1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.9198621771937625" upper="1.9198621771937625" velocity="3.14159" effort="100"/>
  </joint>

  <link name="link3">
    <!-- forearm cable housing 0.15 x 0.075: from the elbow along DH z3 (= +y here, alpha3 = -90) -->
    <collision name="forearm_cable_housing">
      <origin xyz="0 0.075 0" rpy="1.5707963267948966 0 0"/>
      <geometry><capsule radius="0.075" length="0.15"/></geometry>
    </collision>
  </link>

  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <!-- DH row 3 fixed part Rx(-90), no offset on joint 4 -->
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="2.98451" effort="50"/>
  </joint>

  <link name="link4">
    <!-- forearm 0.33 x 0.07 along z from the elbow to the wrist centre (d4 = 0.330); the
         outer 0.18 m roll with joint 4 (0.150 + 0.1802 split) -->
    <collision name="forearm">
      <origin xyz="0 0 0.24" rpy="0 0 0"/>
      <geometry><capsule radius="0.07" length="0.18"/></geometry>
    </collision>
  </link>

  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <!-- DH row 4 fixed part Tz(0.330) Rx(90), no offset on joint 5 -->
    <origin xyz="0 0 0.330" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.8325957145940461" upper="1.8325957145940461" velocity="3.01942" effort="50"/>
  </joint>

  <link name="link5">
    <!-- wrist 0.0762 x 0.05 from the wrist centre along DH z5 (= +y here, alpha5 = -90) -->
    <collision name="wrist">
      <origin xyz="0 0.038 0" rpy="1.5707963267948966 0 0"/>
      <geometry><capsule radius="0.05" length="0.0762"/></geometry>
    </collision>
  </link>

  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <!-- DH row 5 fixed part Rx(-90) then Rz(180) offset of joint 6 -->
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="2.98451" effort="50"/>
  </joint>

  <link name="link6"/>

  <joint name="flange_joint" type="fixed">
    <parent link="link6"/>
    <child link="flange"/>
    <!-- DH row 6 fixed part Tz(0.076) -->
    <origin xyz="0 0 0.076" rpy="0 0 0"/>
  </joint>

  <!-- the end-effector frame of the paper (DH frame 6) -->
  <link name="flange">
    <collision name="camera_bracket">
      <origin xyz="0.045 0 -0.075" rpy="0 0 0"/>
      <geometry><box size="0.04 0.03 0.03"/></geometry>
    </collision>
  </link>

  <joint name="gripper_joint" type="fixed">
    <parent link="flange"/>
    <child link="gripper"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="gripper">
    <collision name="gripper_body">
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.09 0.05 0.06"/></geometry>
    </collision>
    <collision name="finger_left">
      <origin xyz="0.03 0 0.085" rpy="0 0 0"/>
      <geometry><box size="0.012 0.02 0.05"/></geometry>
    </collision>
    <collision name="finger_right">
      <origin xyz="-0.03 0 0.085" rpy="0 0 0"/>
      <geometry><box size="0.012 0.02 0.05"/></geometry>
    </collision>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="flange"/>
    <child link="tool"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
  </joint>

  <link name="tool"/>

  <joint name="camera_joint" type="fixed">
    <parent link="flange"/>
    <child link="camera"/>
    <!-- eTc = cTe^-1 with cTe = origin (0, -0.085, 0.070), rotation Rz(90) Ry(-12.5):
         camera origin -R^T p = (0.06783, 0, -0.08674) in the flange frame, rotation R^T -->
    <origin xyz="0.0678343876 0 -0.0867380877" rpy="-0.2181661564992912 0 -1.5707963267948966"/>
  </joint>

  <link name="camera">
    <collision name="camera_body">
      <origin xyz="0 0 -0.045" rpy="0 0 0"/>
      <geometry><box size="0.029 0.029 0.030"/></geometry>
    </collision>
    <collision name="camera_lens">
      <origin xyz="0 0 -0.015" rpy="0 0 0"/>
      <geometry><cylinder radius="0.014" length="0.030"/></geometry>
    </collision>
  </link>
</robot>
