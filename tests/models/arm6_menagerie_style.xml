<!-- A 6-DoF arm written for vacjax's own-arm tests in the style of MuJoCo Menagerie's arms (not a
     copy of any Menagerie file): mesh assets referenced but not shipped, visual/collision classes,
     explicit inertials, position servos with ctrlrange (rad) and forcerange (N*m), joint damping
     and armature, implicitfast integrator, a "home" keyframe and a 2-finger gripper (slide
     fingers coupled by an equality, driven through a tendon). Kinematics and masses: the UR5e DH
     arm of ur5e_dh.xml (Universal Robots' published DH parameters); inertias approximate. -->
<mujoco model="arm6_menagerie_style">
  <compiler angle="radian" meshdir="assets" autolimits="true"/>
  <option integrator="implicitfast" timestep="0.002"/>
  <default>
    <default class="arm6">
      <joint axis="0 0 1" range="-6.28 6.28" damping="0.5" armature="0.1"/>
      <position ctrlrange="-6.28 6.28" kp="2000" kv="100" forcerange="-150 150"/>
      <default class="wrist">
        <position forcerange="-28 28"/>
      </default>
      <default class="visual">
        <geom type="mesh" contype="0" conaffinity="0" group="2"/>
      </default>
      <default class="collision">
        <geom type="mesh" group="3"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" damping="1" armature="0"/>
      </default>
    </default>
  </default>
  <asset>
    <material name="grey" rgba="0.6 0.6 0.6 1"/>
    <mesh name="base" file="base.obj"/>
    <mesh name="upperarm" file="upperarm.obj"/>
    <mesh name="forearm" file="forearm.obj"/>
    <mesh name="wrist" file="wrist.obj"/>
    <mesh name="hand" file="hand.stl"/>
    <mesh name="finger" file="finger.stl"/>
  </asset>
  <worldbody>
    <body name="base" childclass="arm6">
      <inertial pos="0 0 0.05" mass="4" diaginertia="0.0044 0.0044 0.0072"/>
      <geom class="visual" mesh="base" material="grey"/>
      <geom class="collision" mesh="base"/>
      <body name="shoulder_link">
        <inertial pos="0 -0.00193 0.13689" mass="3.761" diaginertia="0.0103 0.0103 0.0067"/>
        <joint name="shoulder_pan"/>
        <geom class="visual" mesh="base"/>
        <body name="upper_arm_link" pos="0 0 0.1625" quat="0.707106781 0.707106781 0 0">
          <inertial pos="-0.2125 0 0.11336" mass="8.058" diaginertia="0.0082 0.1254 0.1254"/>
          <joint name="shoulder_lift"/>
          <geom class="visual" mesh="upperarm"/>
          <geom class="collision" mesh="upperarm"/>
          <body name="forearm_link" pos="-0.425 0 0">
            <inertial pos="-0.2422 0 0.0265" mass="2.846" diaginertia="0.0029 0.0379 0.0379"/>
            <joint name="elbow"/>
            <geom class="visual" mesh="forearm"/>
            <body name="wrist_1_link" pos="-0.3922 0 0">
              <inertial pos="0 -0.01634 0.1315" mass="1.37" diaginertia="0.0016 0.0016 0.0012"/>
              <joint name="wrist_1"/>
              <geom class="visual" mesh="wrist"/>
              <body name="wrist_2_link" pos="0 0 0.1333" quat="0.707106781 0.707106781 0 0">
                <inertial pos="0 0.01634 0.0979" mass="1.3" diaginertia="0.0016 0.0016 0.0012"/>
                <joint name="wrist_2"/>
                <geom class="visual" mesh="wrist"/>
                <body name="wrist_3_link" pos="0 0 0.0997" quat="0.707106781 -0.707106781 0 0">
                  <inertial pos="0 0 0.0984" mass="0.365" diaginertia="0.0002 0.0002 0.0002"/>
                  <joint name="wrist_3"/>
                  <geom class="visual" mesh="wrist"/>
                  <site name="attachment_site" pos="0 0 0.0996"/>
                  <body name="hand" pos="0 0 0.0996">
                    <inertial pos="0 0 0.04" mass="0.6" diaginertia="0.0008 0.0008 0.0005"/>
                    <geom class="visual" mesh="hand"/>
                    <geom class="collision" mesh="hand"/>
                    <site name="pinch" pos="0 0 0.12"/>
                    <body name="left_finger" pos="0 0 0.1">
                      <inertial pos="0 0.01 0.02" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                      <joint name="finger_left" class="finger"/>
                      <geom class="visual" mesh="finger"/>
                    </body>
                    <body name="right_finger" pos="0 0 0.1" quat="0 0 0 1">
                      <inertial pos="0 0.01 0.02" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                      <joint name="finger_right" class="finger"/>
                      <geom class="visual" mesh="finger"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="split">
      <joint joint="finger_left" coef="0.5"/>
      <joint joint="finger_right" coef="0.5"/>
    </fixed>
  </tendon>
  <equality>
    <joint joint1="finger_left" joint2="finger_right" solimp="0.95 0.99 0.001"/>
  </equality>
  <actuator>
    <position class="arm6" name="shoulder_pan" joint="shoulder_pan"/>
    <position class="arm6" name="shoulder_lift" joint="shoulder_lift"/>
    <position class="arm6" name="elbow" joint="elbow" ctrlrange="-3.14 3.14"/>
    <position class="wrist" name="wrist_1" joint="wrist_1"/>
    <position class="wrist" name="wrist_2" joint="wrist_2"/>
    <position class="wrist" name="wrist_3" joint="wrist_3"/>
    <general name="fingers" tendon="split" ctrlrange="0 255" forcerange="-5 5"
             gainprm="0.0157 0 0" biasprm="0 -100 -10" biastype="affine"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0.3 -1.2 1.5 -1.9 -1.57 0.4 0 0" ctrl="0.3 -1.2 1.5 -1.9 -1.57 0.4 0"/>
  </keyframe>
</mujoco>
