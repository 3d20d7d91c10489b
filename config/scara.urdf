<?xml version="1.0"?>
<!--
  Horizontal 2-link SCARA: the default simulated robot of DESIGN.md section 3 (a stand-in for the paper's
  Sony SCARA). Both revolute joints turn about z (parallel axes), so the arm moves in the x-y plane and
  gravity (along -z) gives no joint torque. Units: m, kg, kg m^2, rad, N m, rad/s.

    l1 = 0.35 m, m1 = 3 kg;  l2 = 0.30 m, m2 = 2 kg
    centre of mass at mid-link on the link's x axis: c1 = (l1/2, 0, 0), c2 = (l2/2, 0, 0)
    Izz about the COM = m l^2 / 12 (a slender link).
    Ixx = m h^2 / 6 and Iyy = m (l^2 + h^2) / 12 with h = 0.04 m (a slender bar of 4 cm section), chosen so
    that the inertia is strictly physically consistent: the mass distribution's second moments
    S = tr(I)/2 * 1 - I = m diag((2 l^2 - h^2)/24, h^2/24, h^2/8) are all positive (triangle inequalities
    Ixx + Iyy > Izz etc. hold strictly).

    link1: Ixx = 3 * 0.04^2 / 6 = 0.0008, Iyy = 3 * (0.35^2 + 0.04^2) / 12 = 0.031025, Izz = 3 * 0.35^2 / 12 = 0.030625
    link2: Ixx = 2 * 0.04^2 / 6 = 0.000533333..., Iyy = 2 * (0.30^2 + 0.04^2) / 12 = 0.0152666..., Izz = 2 * 0.30^2 / 12 = 0.015

  The tool frame (the end-effector marker the camera sees) is fixed at the tip of link 2, (l2, 0, 0) in
  link2; at q = 0 it is at (0.65, 0, 0) in base_link. Position limits are informative only: the simulated
  plant does not enforce them.
-->
<robot name="scara">
  <link name="base_link"/>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" effort="20.0" velocity="10.0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.175 0 0" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.031025" iyz="0" izz="0.030625"/>
    </inertial>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="10.0" velocity="10.0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.000533333333333" ixy="0" ixz="0" iyy="0.015266666666667" iyz="0" izz="0.015"/>
    </inertial>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="link2"/>
    <child link="tool"/>
    <origin xyz="0.30 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tool"/>
</robot>
