<?xml version="1.0"?>
<!--
  hand2f: a two-finger planar hand on a fixed-base positioner, 10 DoF, for the box
  sliding task (Sec. 6.4 of the inverse KKT paper). Written for torchikkt.

  Design (all lengths in metres, world z up, the table top at z = 0):

    joint       type       parent      child       placement / range
    base_x      prismatic  world       carriage_x  axis x, -1 .. 1
    base_y      prismatic  carriage_x  carriage_y  axis y, -1 .. 1
    base_z      prismatic  carriage_y  carriage_z  axis z, 0 .. 0.5 (palm height)
    base_yaw    revolute   carriage_z  palm        axis z, +-pi (palm: x forward, z up)
    f1_joint_1  revolute   palm        f1_link_1   at (0.02, 0.04, 0), axis z, +-60 deg
    f1_joint_2  revolute   f1_link_1   f1_link_2   at (0.05, 0, 0), axis z, +-90 deg
    f1_joint_3  revolute   f1_link_2   f1_link_3   at (0.04, 0, 0), axis z, +-90 deg
    f1_tip_joint fixed     f1_link_3   f1_tip      at (0.03, 0, 0), the fingertip point
    finger 2 is the mirror image at y = -0.04 (f2_*).

  The fingers move in the palm's horizontal plane, so with base_z at the box's
  half height the fingertips push the box sideways on the table. DoF order:
  base_x, base_y, base_z, base_yaw, f1_joint_1..3, f2_joint_1..3. The fixed link
  "hand" marks the palm centre. Geometry is boxes and cylinders.
-->
<robot name="hand2f">
  <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="blue"><color rgba="0.2 0.3 0.8 1.0"/></material>

  <link name="world"/>
  <link name="carriage_x"/>
  <link name="carriage_y"/>
  <link name="carriage_z"/>

  <joint name="base_x" type="prismatic">
    <parent link="world"/>
    <child link="carriage_x"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.0" upper="1.0" effort="100" velocity="1.0"/>
  </joint>
  <joint name="base_y" type="prismatic">
    <parent link="carriage_x"/>
    <child link="carriage_y"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="1.0" effort="100" velocity="1.0"/>
  </joint>
  <joint name="base_z" type="prismatic">
    <parent link="carriage_y"/>
    <child link="carriage_z"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.5" effort="100" velocity="1.0"/>
  </joint>
  <joint name="base_yaw" type="revolute">
    <parent link="carriage_z"/>
    <child link="palm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="10" velocity="2.0"/>
  </joint>

  <link name="palm">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.12 0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.12 0.02"/></geometry>
    </collision>
  </link>
  <joint name="hand_frame" type="fixed">
    <parent link="palm"/>
    <child link="hand"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="hand"/>

  <!-- finger 1 (left, +y) -->
  <joint name="f1_joint_1" type="revolute">
    <parent link="palm"/>
    <child link="f1_link_1"/>
    <origin xyz="0.02 0.04 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.0471975511965976" upper="1.0471975511965976" effort="5" velocity="3.0"/>
  </joint>
  <link name="f1_link_1">
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.05"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.025 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.05"/></geometry>
    </collision>
  </link>
  <joint name="f1_joint_2" type="revolute">
    <parent link="f1_link_1"/>
    <child link="f1_link_2"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5707963267948966" upper="1.5707963267948966" effort="5" velocity="3.0"/>
  </joint>
  <link name="f1_link_2">
    <visual>
      <origin xyz="0.02 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.04"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="f1_joint_3" type="revolute">
    <parent link="f1_link_2"/>
    <child link="f1_link_3"/>
    <origin xyz="0.04 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5707963267948966" upper="1.5707963267948966" effort="5" velocity="3.0"/>
  </joint>
  <link name="f1_link_3">
    <visual>
      <origin xyz="0.015 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.03"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.015 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.03"/></geometry>
    </collision>
  </link>
  <joint name="f1_tip_joint" type="fixed">
    <parent link="f1_link_3"/>
    <child link="f1_tip"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
  </joint>
  <link name="f1_tip"/>

  <!-- finger 2 (right, -y) -->
  <joint name="f2_joint_1" type="revolute">
    <parent link="palm"/>
    <child link="f2_link_1"/>
    <origin xyz="0.02 -0.04 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.0471975511965976" upper="1.0471975511965976" effort="5" velocity="3.0"/>
  </joint>
  <link name="f2_link_1">
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.05"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.025 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.05"/></geometry>
    </collision>
  </link>
  <joint name="f2_joint_2" type="revolute">
    <parent link="f2_link_1"/>
    <child link="f2_link_2"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5707963267948966" upper="1.5707963267948966" effort="5" velocity="3.0"/>
  </joint>
  <link name="f2_link_2">
    <visual>
      <origin xyz="0.02 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.04"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="f2_joint_3" type="revolute">
    <parent link="f2_link_2"/>
    <child link="f2_link_3"/>
    <origin xyz="0.04 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5707963267948966" upper="1.5707963267948966" effort="5" velocity="3.0"/>
  </joint>
  <link name="f2_link_3">
    <visual>
      <origin xyz="0.015 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.03"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.015 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.008" length="0.03"/></geometry>
    </collision>
  </link>
  <joint name="f2_tip_joint" type="fixed">
    <parent link="f2_link_3"/>
    <child link="f2_tip"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
  </joint>
  <link name="f2_tip"/>
</robot>
