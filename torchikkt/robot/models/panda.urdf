<?xml version="1.0"?>
<!--

  panda: a 7-DoF arm with the kinematics of the Franka Emika Panda (FR3 alike).

  Written for torchikkt from Franka's published Denavit-Hartenberg parameters (Craig's
  modified convention, frame i from frame i-1: Rx(alpha) Tx(a) Rz(q_i) Tz(d)) and joint
  limits; no file or mesh of any other model was used. Each row becomes joint i's origin
  xyz = (a, -sin(alpha) d, cos(alpha) d), rpy = (alpha, 0, 0), axis z; the flange row is
  the fixed joint to "ee".

    joint   a (m)     d (m)    alpha     range (rad)            vel (rad/s)  effort (Nm)
    1       0         0.333    0         -2.8973 .. 2.8973      2.175        87
    2       0         0        -pi/2     -1.7628 .. 1.7628      2.175        87
    3       0         0.316    pi/2      -2.8973 .. 2.8973      2.175        87
    4       0.0825    0        pi/2      -3.0718 .. -0.0698     2.175        87
    5       -0.0825   0.384    -pi/2     -2.8973 .. 2.8973      2.61         12
    6       0         0        pi/2      -0.0175 .. 3.7525      2.61         12
    7       0.088     0        pi/2      -2.8973 .. 2.8973      2.61         12
    flange  0         0.107    0         (fixed, "ee")

  Geometry: a cylinder of our own along each link to the next joint origin (a sphere
  where they coincide); no hand.
-->
<robot name="panda">
  <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="blue"><color rgba="0.2 0.4 0.8 1.0"/></material>

  <link name="link_0">
    <visual>
      <origin xyz="0 0 0.1665" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.333"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1665" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.333"/></geometry>
    </collision>
  </link>

  <joint name="joint_1" type="revolute">
    <parent link="link_0"/>
    <child link="link_1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87.0" velocity="2.175"/>
  </joint>

  <link name="link_1">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry>
    </collision>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87.0" velocity="2.175"/>
  </joint>

  <link name="link_2">
    <visual>
      <origin xyz="0 -0.158 0" rpy="0 1.5707963267948966 -1.5707963267948966"/>
      <geometry><cylinder radius="0.07" length="0.316"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 -0.158 0" rpy="0 1.5707963267948966 -1.5707963267948966"/>
      <geometry><cylinder radius="0.07" length="0.316"/></geometry>
    </collision>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87.0" velocity="2.175"/>
  </joint>

  <link name="link_3">
    <visual>
      <origin xyz="0.04125 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.065" length="0.0825"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0.04125 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.065" length="0.0825"/></geometry>
    </collision>
  </link>

  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87.0" velocity="2.175"/>
  </joint>

  <link name="link_4">
    <visual>
      <origin xyz="-0.04125 0.192 0" rpy="0 1.5707963267948966 1.7824231355605265"/>
      <geometry><cylinder radius="0.065" length="0.39276233271534583"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="-0.04125 0.192 0" rpy="0 1.5707963267948966 1.7824231355605265"/>
      <geometry><cylinder radius="0.065" length="0.39276233271534583"/></geometry>
    </collision>
  </link>

  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12.0" velocity="2.61"/>
  </joint>

  <link name="link_5">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
    </collision>
  </link>

  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12.0" velocity="2.61"/>
  </joint>

  <link name="link_6">
    <visual>
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.055" length="0.088"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.055" length="0.088"/></geometry>
    </collision>
  </link>

  <joint name="joint_7" type="revolute">
    <parent link="link_6"/>
    <child link="link_7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12.0" velocity="2.61"/>
  </joint>

  <link name="link_7">
    <visual>
      <origin xyz="0 0 0.0535" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.107"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0535" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.107"/></geometry>
    </collision>
  </link>

  <joint name="joint_ee" type="fixed">
    <parent link="link_7"/>
    <child link="ee"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>

  <link name="ee"/>
</robot>
