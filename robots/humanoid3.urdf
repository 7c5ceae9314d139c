<?xml version="1.0" encoding="utf-8"?>
<!-- torchmove bundled robot "humanoid3": humanoid model 3: short upper arm, long forearm.
     Right arm, ROS base frame (x forward, y left, z up). Zero pose: arm hanging straight down, elbow straight.
     Upper arm 0.22 m (shoulder to elbow), forearm 0.36 m (elbow to the hand reference point, the wrist/palm centre).
     Joint convention shared by all torchmove bundled robots: see torchmove/robots/README.md.
     Kinematics only: links carry no inertia, visuals or meshes. -->
<robot name="humanoid3">
  <link name="torso"/>
  <link name="shoulder_base"/>
  <link name="shoulder_link1"/>
  <link name="shoulder_link2"/>
  <link name="upper_arm"/>
  <link name="forearm"/>
  <link name="hand"/>

  <joint name="torso_to_shoulder" type="fixed">
    <parent link="torso"/>
    <child link="shoulder_base"/>
    <origin xyz="0 -0.18 0.45" rpy="0 0 0"/>
  </joint>
  <!-- positive raises the arm sideways (to -y); pi = overhead -->
  <joint name="shoulder_abduction" type="revolute">
    <parent link="shoulder_base"/>
    <child link="shoulder_link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.5" upper="3.1" effort="50.0" velocity="3.0"/>
  </joint>
  <!-- positive raises the arm forward (+x) -->
  <joint name="shoulder_flexion" type="revolute">
    <parent link="shoulder_link1"/>
    <child link="shoulder_link2"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.9" upper="3.1" effort="50.0" velocity="3.0"/>
  </joint>
  <!-- about the upper arm's long axis; positive = internal rotation -->
  <joint name="shoulder_rotation" type="revolute">
    <parent link="shoulder_link2"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="50.0" velocity="3.0"/>
  </joint>
  <!-- positive bends the forearm forward -->
  <joint name="elbow_flexion" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 -0.22" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.05" upper="2.6" effort="50.0" velocity="3.0"/>
  </joint>

  <joint name="forearm_to_hand" type="fixed">
    <parent link="forearm"/>
    <child link="hand"/>
    <origin xyz="0 0 -0.36" rpy="0 0 0"/>
  </joint>
</robot>
