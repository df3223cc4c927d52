<?xml version="1.0"?>
<!-- KUKA LBR Med 14 R820 kinematics from public dimensions (usoctl DESIGN.md).
     At q = 0 the arm stands straight up; every joint origin lies on the base z axis.
     Masses from a public Med 14 description; inertias are solid-cylinder estimates. -->
<robot name="lbr_med14">
  <link name="base_link">
    <inertial><origin xyz="0 0 0.07875"/><mass value="8.15"/><inertia ixx="0.0298876" iyy="0.0298876" izz="0.02608" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.07875"/><geometry><cylinder radius="0.08" length="0.1575"/></geometry></visual>
  </link>
  <joint name="A1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" velocity="1.4835298642" effort="320"/>
  </joint>
  <link name="link_1">
    <inertial><origin xyz="0 0 0.10125"/><mass value="5.59"/><inertia ixx="0.0259498" iyy="0.0259498" izz="0.0136955" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.10125"/><geometry><cylinder radius="0.07" length="0.2025"/></geometry></visual>
  </link>
  <joint name="A2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0.2025" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.09439510239" upper="2.09439510239" velocity="1.4835298642" effort="320"/>
  </joint>
  <link name="link_2">
    <inertial><origin xyz="0 0 0.10225"/><mass value="6.01"/><inertia ixx="0.0283072" iyy="0.0283072" izz="0.0147245" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.10225"/><geometry><cylinder radius="0.07" length="0.2045"/></geometry></visual>
  </link>
  <joint name="A3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.2045" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" velocity="1.74532925199" effort="176"/>
  </joint>
  <link name="link_3">
    <inertial><origin xyz="0 0 0.10775"/><mass value="3.66"/><inertia ixx="0.0174583" iyy="0.0174583" izz="0.006588" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.10775"/><geometry><cylinder radius="0.06" length="0.2155"/></geometry></visual>
  </link>
  <joint name="A4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-2.09439510239" upper="2.09439510239" velocity="1.308996939" effort="176"/>
  </joint>
  <link name="link_4">
    <inertial><origin xyz="0 0 0.09225"/><mass value="4.36"/><inertia ixx="0.016292" iyy="0.016292" izz="0.007848" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.09225"/><geometry><cylinder radius="0.06" length="0.1845"/></geometry></visual>
  </link>
  <joint name="A5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0 0 0.1845" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" velocity="2.26892802759" effort="110"/>
  </joint>
  <link name="link_5">
    <inertial><origin xyz="0 0 0.10775"/><mass value="1.65"/><inertia ixx="0.00763335" iyy="0.00763335" izz="0.00249563" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.10775"/><geometry><cylinder radius="0.055" length="0.2155"/></geometry></visual>
  </link>
  <joint name="A6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.09439510239" upper="2.09439510239" velocity="2.35619449019" effort="40"/>
  </joint>
  <link name="link_6">
    <inertial><origin xyz="0 0 0.0405"/><mass value="2.6"/><inertia ixx="0.00304655" iyy="0.00304655" izz="0.00325" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.0405"/><geometry><cylinder radius="0.05" length="0.081"/></geometry></visual>
  </link>
  <joint name="A7" type="revolute">
    <parent link="link_6"/><child link="link_7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.05432619099" upper="3.05432619099" velocity="2.35619449019" effort="40"/>
  </joint>
  <link name="link_7">
    <inertial><origin xyz="0 0 0.0225"/><mass value="0.28"/><inertia ixx="0.00015925" iyy="0.00015925" izz="0.000224" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.0225"/><geometry><cylinder radius="0.04" length="0.045"/></geometry></visual>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="link_7"/><child link="flange"/><origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
  <link name="flange"/>
</robot>
