<?xml version="1.0"?>
<!-- Copyright 2026 The arm2dof_mpc authors -->
<!-- SPDX-License-Identifier: Apache-2.0 -->
<!--
  The planar two-link arm of the paper (Table I): m = 1 kg, l = 1 m, lc = 0.5 m per link,
  I = m l^2 / 3 about each link's pivot, i.e. m l^2 / 12 about its centre of mass (below).
  The arm moves in the x-y plane of `world` with y up; both joints turn about +z
  (counter-clockwise seen from +z). At zero angles the arm hangs straight down along -y:
  joint1 is at the origin, the elbow (joint2) at (0, -l1), the tip at (0, -l1 - l2).
  joint1 = theta1 (from the negative y axis), joint2 = theta2 (relative to link 1), as in
  /joint_states. Limits: effort tau_max = 10 N m, velocity omega_max = 2.5 rad/s.
  robot_state_publisher with /ground_truth/joint_states (remapped to joint_states) shows
  the true arm in the frame `world`, the fixed frame of the package's markers.
-->
<robot name="arm2dof">
  <material name="link_blue">
    <color rgba="0.12 0.47 0.71 1.0"/>
  </material>
  <material name="link_orange">
    <color rgba="1.0 0.5 0.05 1.0"/>
  </material>

  <link name="world"/>

  <joint name="joint1" type="revolute">
    <parent link="world"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" effort="10.0" velocity="2.5"/>
  </joint>

  <link name="link1">
    <inertial>
      <!-- centre of mass lc1 = 0.5 m down the link; izz = m1 l1^2 / 12 -->
      <origin xyz="0 -0.5 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0833333333" ixy="0" ixz="0" iyy="0.0003125" iyz="0" izz="0.0833333333"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.5 0" rpy="1.5707963268 0 0"/>
      <geometry>
        <cylinder radius="0.025" length="1.0"/>
      </geometry>
      <material name="link_blue"/>
    </visual>
    <collision>
      <origin xyz="0 -0.5 0" rpy="1.5707963268 0 0"/>
      <geometry>
        <cylinder radius="0.025" length="1.0"/>
      </geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <!-- the elbow: the end of link 1 (l1 = 1 m) -->
    <origin xyz="0 -1.0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" effort="10.0" velocity="2.5"/>
  </joint>

  <link name="link2">
    <inertial>
      <!-- centre of mass lc2 = 0.5 m from the elbow; izz = m2 l2^2 / 12 -->
      <origin xyz="0 -0.5 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0833333333" ixy="0" ixz="0" iyy="0.0003125" iyz="0" izz="0.0833333333"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.5 0" rpy="1.5707963268 0 0"/>
      <geometry>
        <cylinder radius="0.025" length="1.0"/>
      </geometry>
      <material name="link_orange"/>
    </visual>
    <collision>
      <origin xyz="0 -0.5 0" rpy="1.5707963268 0 0"/>
      <geometry>
        <cylinder radius="0.025" length="1.0"/>
      </geometry>
    </collision>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <!-- the end of link 2 (l2 = 1 m): the point that should reach (0, 2) -->
    <origin xyz="0 -1.0 0" rpy="0 0 0"/>
  </joint>

  <link name="tip"/>
</robot>
