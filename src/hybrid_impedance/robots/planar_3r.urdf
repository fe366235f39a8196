<?xml version="1.0"?>
<!--
  planar_3r: three revolute joints about z, moving in the vertical x-y plane.
  Uniform slender links (rods of radius 2 cm for visuals only):
    lengths 1.0 / 0.7 / 0.5 m, masses 5 / 3.5 / 2.5 kg,
    inertia about the link's centre of mass: Izz = Iyy = m l^2 / 12, Ixx ~ 0 (slender).
  Joint limits +-170 deg, torque limits 400 Nm, velocity limits 5 rad/s (ours).
  Gravity is -y: hybrid_impedance's registry sets model.gravity accordingly
  (a URDF cannot state gravity).
-->
<robot name="planar_3r">
  <link name="base_link"/>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="400" velocity="5.0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="0.4166666666666667" iyz="0" izz="0.4166666666666667"/>
    </inertial>
    <visual>
      <origin xyz="0.5 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.02" length="1.0"/></geometry>
      <material name="link_blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="400" velocity="5.0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.35 0 0" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="0.14291666666666666" iyz="0" izz="0.14291666666666666"/>
    </inertial>
    <visual>
      <origin xyz="0.35 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.02" length="0.7"/></geometry>
      <material name="link_blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.7 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="400" velocity="5.0"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="0.052083333333333336" iyz="0" izz="0.052083333333333336"/>
    </inertial>
    <visual>
      <origin xyz="0.25 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.02" length="0.5"/></geometry>
      <material name="link_blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
