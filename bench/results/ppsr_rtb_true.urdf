<?xml version="1.0"?>
<robot name="ppsr_folded">
  <link name="l0"/>
  <link name="l1"><inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="3.7000000000000002"/><inertia ixx="0.010267495893" ixy="0" ixz="0" iyy="0.010267495893" iyz="0" izz="0.0066600000000000001"/></inertial></link>
  <joint name="shoulder_pan_joint" type="revolute"><parent link="l0"/><child link="l1"/><origin xyz="0.45000000000000001 0 0.089159000000000002" rpy="0 -0 3.1415926535897931"/><axis xyz="0 0 1"/><limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="1000" velocity="10"/></joint>
  <link name="l2"><inertial><origin xyz="0 0 0.28000000000000003" rpy="0 0 0"/><mass value="8.3930000000000007"/><inertia ixx="0.22689067591000001" ixy="0" ixz="0" iyy="0.22689067591000001" iyz="0" izz="0.0151074"/></inertial></link>
  <joint name="shoulder_lift_joint" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0.13585 0" rpy="0 1.57079632679 0"/><axis xyz="0 1 0"/><limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="1000" velocity="10"/></joint>
  <link name="l3"><inertial><origin xyz="0 0 0.24999999999999994" rpy="0 0 0"/><mass value="2.2749999999999999"/><inertia ixx="0.049443313555999999" ixy="0" ixz="0" iyy="0.049443313555999999" iyz="0" izz="0.0040949999999999997"/></inertial></link>
  <joint name="elbow_joint" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0 -0.1197 0.42499999999999999" rpy="0 -0 0"/><axis xyz="0 1 0"/><limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="1000" velocity="10"/></joint>
  <link name="l4"><inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.2190000000000001"/><inertia ixx="0.11117275553100001" ixy="0" ixz="0" iyy="0.11117275553100001" iyz="0" izz="0.21942"/></inertial></link>
  <joint name="wrist_1_joint" type="revolute"><parent link="l3"/><child link="l4"/><origin xyz="0 0 0.39224999999999999" rpy="0 1.57079632679 0"/><axis xyz="0 1 0"/><limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="1000" velocity="10"/></joint>
  <link name="l5"><inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.2190000000000001"/><inertia ixx="0.11117275553100001" ixy="0" ixz="0" iyy="0.11117275553100001" iyz="0" izz="0.21942"/></inertial></link>
  <joint name="wrist_2_joint" type="revolute"><parent link="l4"/><child link="l5"/><origin xyz="0 0.092999999999999999 0" rpy="0 -0 0"/><axis xyz="0 0 1"/><limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="1000" velocity="10"/></joint>
  <link name="l6"><inertial><origin xyz="0 0.1881162060937342 5.9479364107005812e-13" rpy="0 0 0"/><mass value="0.9879"/><inertia ixx="0.031587589404940442" ixy="0" ixz="0" iyy="0.017616473145400002" iyz="-5.4166887378615246e-14" izz="0.048273116259540443"/></inertial></link>
  <joint name="wrist_3_joint" type="revolute"><parent link="l5"/><child link="l6"/><origin xyz="0 0 0.094649999999999998" rpy="0 -0 0"/><axis xyz="0 1 0"/><limit lower="-3.1415926535897931" upper="3.1415926535897931" effort="1000" velocity="10"/></joint>
  <link name="l7"><inertial><origin xyz="0 0 -0.28500000000000003" rpy="0 0 0"/><mass value="0.25"/><inertia ixx="5.2083333333333337e-05" ixy="0" ixz="0" iyy="5.2083333333333337e-05" iyz="0" izz="6.666666666666667e-05"/></inertial></link>
  <joint name="needle_insertion" type="prismatic"><parent link="l6"/><child link="l7"/><origin xyz="0 0.38229999999999997 1.4689915950327759e-12" rpy="-1.57079632679 -0 0"/><axis xyz="0 0 1"/><limit lower="0" upper="0.25" effort="1000" velocity="10"/></joint>
</robot>
