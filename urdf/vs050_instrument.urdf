<?xml version="1.0"?>
<!-- Denso VS050-like 6-DOF arm holding a straight 0.10 m instrument (needle or light guide).
     Plain URDF, no meshes. Zero pose = arm straight up; joint values equal the DH q of the VS050
     table in docs/reference/cell.md (theta offsets absorbed). Position limits: the standard VS050 range; the
     tighter SmartArm software limits and the surgical velocity caps live in config/default.yaml.
     Frames used by the controller: instrument_tip (z axis = shaft, pointing out of the flange),
     joint3 (elbow), joint5 (wrist), flange. -->
<robot name="vs050_instrument">
  <link name="base_link">
    <visual><origin xyz="0 0 0.1725" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.345"/></geometry></visual>
  </link>
  <link name="link1"></link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" velocity="3.93" effort="100"/>
  </joint>
  <link name="link2">
    <visual><origin xyz="0 0 0.125" rpy="0 0 0"/><geometry><cylinder radius="0.035" length="0.25"/></geometry></visual>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.345" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.094395" velocity="2.62" effort="100"/>
  </joint>
  <link name="link3">
    <visual><origin xyz="0 0 0.0675" rpy="0 0 0"/><geometry><cylinder radius="0.035" length="0.135"/></geometry></visual>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.635447" velocity="2.86" effort="100"/>
  </joint>
  <link name="link4">
    <visual><origin xyz="0 0 0.06" rpy="0 0 0"/><geometry><cylinder radius="0.03" length="0.12"/></geometry></visual>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="-0.01 0 0.135" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-4.712389" upper="4.712389" velocity="3.93" effort="100"/>
  </joint>
  <link name="link5">
    <visual><origin xyz="0 0 0.035" rpy="0 0 0"/><geometry><cylinder radius="0.03" length="0.07"/></geometry></visual>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/><child link="link5"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.094395" velocity="3.02" effort="100"/>
  </joint>
  <link name="link6"></link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/><child link="link6"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" velocity="6.28" effort="100"/>
  </joint>
  <link name="flange"/>
  <joint name="flange_joint" type="fixed"><parent link="link6"/><child link="flange"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="instrument_tip"/>
  <link name="instrument_shaft">
    <visual><origin xyz="0 0 0.05" rpy="0 0 0"/><geometry><cylinder radius="0.00025" length="0.10"/></geometry></visual>
  </link>
  <joint name="instrument_shaft_joint" type="fixed"><parent link="flange"/><child link="instrument_shaft"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="instrument_tip_joint" type="fixed"><parent link="flange"/><child link="instrument_tip"/><origin xyz="0 0 0.10" rpy="0 0 0"/></joint>
</robot>
