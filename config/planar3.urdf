<?xml version="1.0"?>
<!--
  Horizontal planar 3R arm: a redundant arm for a 2-D image point (n = 3 > p = 2), the second robot of the
  package (issue 6). Revolute joints about parallel z axes, motion in the x-y plane, no gravity torque.
  Units: m, kg, kg m^2. l = (0.30, 0.25, 0.15) m, m = (2.5, 1.8, 0.8) kg, centres of mass at mid-link,
  Izz = m l^2/12, Ixx = m h^2/6, Iyy = m (l^2 + h^2)/12 with h = 0.04 m (as config/scara.urdf). The tool
  frame is at the tip of link 3; at q = 0 it is at (0.70, 0, 0).
-->
<robot name="planar3">
  <link name="base_link"/>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" effort="20.0" velocity="10.0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.000666666666667" ixy="0" ixz="0" iyy="0.0190833333333" iyz="0" izz="0.01875"/>
    </inertial>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" effort="10.0" velocity="10.0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.00048" ixy="0" ixz="0" iyy="0.009615" iyz="0" izz="0.009375"/>
    </inertial>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" effort="5.0" velocity="10.0"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.000213333333333" ixy="0" ixz="0" iyy="0.00160666666667" iyz="0" izz="0.0015"/>
    </inertial>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="link3"/>
    <child link="tool"/>
    <origin xyz="0.15 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tool"/>
</robot>
