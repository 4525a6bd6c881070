<?xml version="1.0"?>
<!--

  ur5e: a 6-DoF arm with the kinematics of the Universal Robots UR5e.

  Written for torchikkt from Universal Robots' published Denavit-Hartenberg parameters
  of the UR5e (standard convention, frame i from frame i-1: Rz(q_i) Tz(d) Tx(a)
  Rx(alpha)) and joint data; no file or mesh of any other model was used. Joint 1 sits
  at the base frame; row i becomes the origin of joint i+1 (the last row: the fixed
  joint to the tool flange "ee"), xyz = (a, 0, d), rpy = (alpha, 0, 0), axes z.

    joint   a (m)     d (m)    alpha     range (rad)     vel (rad/s)  effort (Nm)
    1       0         0.1625   pi/2      -2pi .. 2pi     pi           150
    2       -0.425    0        0         -2pi .. 2pi     pi           150
    3       -0.3922   0        0         -pi .. pi       pi           150
    4       0         0.1333   pi/2      -2pi .. 2pi     pi           28
    5       0         0.0997   -pi/2     -2pi .. 2pi     pi           28
    6       0         0.0996   0         -2pi .. 2pi     pi           28

  The elbow (joint 3) is limited to +-pi as the arm's own self-collision limit; the
  manufacturer rates every joint +-360 degrees. Geometry: a cylinder of our own along
  each link to the next joint origin (a sphere where they coincide).
-->
<robot name="ur5e">
  <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="blue"><color rgba="0.2 0.4 0.8 1.0"/></material>

  <link name="link_0">
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.1"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.1"/></geometry>
    </collision>
  </link>

  <joint name="joint_1" type="revolute">
    <parent link="link_0"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_1">
    <visual>
      <origin xyz="0 0 0.08125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.1625"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.08125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.1625"/></geometry>
    </collision>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0.1625" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_2">
    <visual>
      <origin xyz="-0.2125 0 0" rpy="0 1.5707963267948966 3.141592653589793"/>
      <geometry><cylinder radius="0.06" length="0.425"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="-0.2125 0 0" rpy="0 1.5707963267948966 3.141592653589793"/>
      <geometry><cylinder radius="0.06" length="0.425"/></geometry>
    </collision>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="150.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_3">
    <visual>
      <origin xyz="-0.1961 0 0" rpy="0 1.5707963267948966 3.141592653589793"/>
      <geometry><cylinder radius="0.05" length="0.3922"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="-0.1961 0 0" rpy="0 1.5707963267948966 3.141592653589793"/>
      <geometry><cylinder radius="0.05" length="0.3922"/></geometry>
    </collision>
  </link>

  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="-0.3922 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_4">
    <visual>
      <origin xyz="0 0 0.06665" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.1333"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.06665" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.1333"/></geometry>
    </collision>
  </link>

  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 0.1333" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_5">
    <visual>
      <origin xyz="0 0 0.04985" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.0997"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04985" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.0997"/></geometry>
    </collision>
  </link>

  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0.0997" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="28.0" velocity="3.141592653589793"/>
  </joint>

  <link name="link_6">
    <visual>
      <origin xyz="0 0 0.0498" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.0996"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0498" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.0996"/></geometry>
    </collision>
  </link>

  <joint name="joint_ee" type="fixed">
    <parent link="link_6"/>
    <child link="ee"/>
    <origin xyz="0 0 0.0996" rpy="0 0 0"/>
  </joint>

  <link name="ee"/>
</robot>
