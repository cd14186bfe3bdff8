<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 14 R820, written for spinemotion from the public facts in DESIGN.md:
  joint offsets along the chain 0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081 m and the
  flange 0.045 m further (1.306 m from the base to the flange at the zero pose, arm upright),
  every axis z of its own frame, frames alternating by +-90 degrees about x; position limits
  +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg and velocity limits 85, 85, 100, 75, 130, 135,
  135 deg/s (in rad and rad/s below). Joint effort limits are the datasheet torques.
  Inertial values are rough estimates (about 30 kg in total, masses spread along the links) used only
  by the emulator for plausible gravity torques; kinematics does not depend on them.
-->
<robot name="lbr_iiwa14_r820">
  <link name="link_0">
    <inertial><origin xyz="-0.1 0 0.07"/><mass value="5.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/></inertial>
  </link>
  <link name="link_1">
    <inertial><origin xyz="0 -0.03 0.12"/><mass value="4.0"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.09" iyz="0" izz="0.02"/></inertial>
  </link>
  <link name="link_2">
    <inertial><origin xyz="0.0003 0.059 0.042"/><mass value="4.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.044"/></inertial>
  </link>
  <link name="link_3">
    <inertial><origin xyz="0 0.03 0.13"/><mass value="3.0"/>
      <inertia ixx="0.08" ixy="0" ixz="0" iyy="0.075" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="link_4">
    <inertial><origin xyz="0 0.067 0.034"/><mass value="2.7"/>
      <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.029"/></inertial>
  </link>
  <link name="link_5">
    <inertial><origin xyz="0.0001 0.021 0.076"/><mass value="1.7"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.005"/></inertial>
  </link>
  <link name="link_6">
    <inertial><origin xyz="0 0.0006 0.0004"/><mass value="1.8"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.0036" iyz="0" izz="0.0047"/></inertial>
  </link>
  <link name="link_7">
    <inertial><origin xyz="0 0 0.02"/><mass value="0.3"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <link name="flange"/>

  <joint name="A1" type="revolute">
    <parent link="link_0"/><child link="link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="320" velocity="1.48353"/>
  </joint>
  <joint name="A2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0.2025" rpy="1.5707963267948966 0 3.141592653589793"/><axis xyz="0 0 1"/>
    <limit lower="-2.09440" upper="2.09440" effort="320" velocity="1.48353"/>
  </joint>
  <joint name="A3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0.2045 0" rpy="1.5707963267948966 0 3.141592653589793"/><axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="176" velocity="1.74533"/>
  </joint>
  <joint name="A4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.09440" upper="2.09440" effort="176" velocity="1.30900"/>
  </joint>
  <joint name="A5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0 0.1845 0" rpy="-1.5707963267948966 3.141592653589793 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="110" velocity="2.26893"/>
  </joint>
  <joint name="A6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.09440" upper="2.09440" effort="40" velocity="2.35619"/>
  </joint>
  <joint name="A7" type="revolute">
    <parent link="link_6"/><child link="link_7"/>
    <origin xyz="0 0.081 0" rpy="-1.5707963267948966 3.141592653589793 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.05433" upper="3.05433" effort="40" velocity="2.35619"/>
  </joint>
  <joint name="flange_fixed" type="fixed">
    <parent link="link_7"/><child link="flange"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
</robot>
