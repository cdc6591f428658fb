<?xml version="1.0"?>
<!-- A 6-DoF arm written for vacjax's own-arm tests in the style of a ROS description package
     (not a copy of one): package:// meshes that are not shipped, fixed links (base_link,
     base_link_inertia, flange, tool0), effort limits and joint damping/friction. Kinematics and
     masses: the UR5e DH arm of ur5e_dh.xml; inertias approximate. -->
<robot name="arm6_ros">
  <link name="base_link"/>
  <link name="base_link_inertia">
    <visual><geometry><mesh filename="package://arm6_description/meshes/visual/base.dae"/></geometry></visual>
    <collision><geometry><mesh filename="package://arm6_description/meshes/collision/base.stl"/></geometry></collision>
    <inertial><mass value="4.0"/><inertia ixx="0.0044" ixy="0" ixz="0" iyy="0.0044" iyz="0" izz="0.0072"/></inertial>
  </link>
  <link name="shoulder_link">
    <collision><geometry><mesh filename="package://arm6_description/meshes/collision/shoulder.stl"/></geometry></collision>
    <inertial><origin xyz="0 -0.00193 -0.02561"/><mass value="3.761"/><inertia ixx="0.0103" ixy="0" ixz="0" iyy="0.0103" iyz="0" izz="0.0067"/></inertial>
  </link>
  <link name="upper_arm_link">
    <collision><geometry><mesh filename="package://arm6_description/meshes/collision/upperarm.stl"/></geometry></collision>
    <inertial><origin xyz="-0.2125 0 0.11336"/><mass value="8.058"/><inertia ixx="0.0082" ixy="0" ixz="0" iyy="0.1254" iyz="0" izz="0.1254"/></inertial>
  </link>
  <link name="forearm_link">
    <collision><geometry><mesh filename="package://arm6_description/meshes/collision/forearm.stl"/></geometry></collision>
    <inertial><origin xyz="-0.2422 0 0.0265"/><mass value="2.846"/><inertia ixx="0.0029" ixy="0" ixz="0" iyy="0.0379" iyz="0" izz="0.0379"/></inertial>
  </link>
  <link name="wrist_1_link">
    <inertial><origin xyz="0 -0.01634 -0.0018"/><mass value="1.37"/><inertia ixx="0.0016" ixy="0" ixz="0" iyy="0.0016" iyz="0" izz="0.0012"/></inertial>
  </link>
  <link name="wrist_2_link">
    <inertial><origin xyz="0 0.01634 -0.0018"/><mass value="1.3"/><inertia ixx="0.0016" ixy="0" ixz="0" iyy="0.0016" iyz="0" izz="0.0012"/></inertial>
  </link>
  <link name="wrist_3_link">
    <inertial><origin xyz="0 0 -0.001159"/><mass value="0.365"/><inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/></inertial>
  </link>
  <link name="flange"/>
  <link name="tool0"/>
  <joint name="base_link-base_link_inertia" type="fixed">
    <parent link="base_link"/><child link="base_link_inertia"/><origin rpy="0 0 3.141592653589793" xyz="0 0 0"/>
  </joint>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link_inertia"/><child link="shoulder_link"/><origin xyz="0 0 0.1625"/>
    <axis xyz="0 0 1"/><limit effort="150" lower="-6.28" upper="6.28" velocity="3.14"/><dynamics damping="0.3" friction="0.2"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/><origin rpy="1.570796327 0 0" xyz="0 0 0"/>
    <axis xyz="0 0 1"/><limit effort="150" lower="-6.28" upper="6.28" velocity="3.14"/><dynamics damping="0.3" friction="0.2"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/><origin xyz="-0.425 0 0"/>
    <axis xyz="0 0 1"/><limit effort="150" lower="-3.14" upper="3.14" velocity="3.14"/><dynamics damping="0.3" friction="0.2"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/><child link="wrist_1_link"/><origin xyz="-0.3922 0 0.1333"/>
    <axis xyz="0 0 1"/><limit effort="28" lower="-6.28" upper="6.28" velocity="6.28"/><dynamics damping="0.1" friction="0.05"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/><origin rpy="1.570796327 0 0" xyz="0 -0.0997 0"/>
    <axis xyz="0 0 1"/><limit effort="28" lower="-6.28" upper="6.28" velocity="6.28"/><dynamics damping="0.1" friction="0.05"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/><origin rpy="-1.570796327 0 0" xyz="0 0.0996 0"/>
    <axis xyz="0 0 1"/><limit effort="28" lower="-6.28" upper="6.28" velocity="6.28"/><dynamics damping="0.1" friction="0.05"/>
  </joint>
  <joint name="wrist_3-flange" type="fixed">
    <parent link="wrist_3_link"/><child link="flange"/><origin xyz="0 0 0"/>
  </joint>
  <joint name="flange-tool0" type="fixed">
    <parent link="flange"/><child link="tool0"/><origin rpy="0 0 0" xyz="0 0 0.05"/>
  </joint>
</robot>
