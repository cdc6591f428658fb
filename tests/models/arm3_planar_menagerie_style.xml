<!-- A 3-DoF planar arm (joint axes along z, a horizontal plane) written for vacjax's own-arm
     tests in MuJoCo Menagerie's style (not a copy of any Menagerie file): meshes referenced but
     not shipped, explicit inertials, position servos with ctrlrange and forcerange, an
     implicitfast integrator, a "home" keyframe and a 2-finger gripper. Chosen values, not a
     real arm: links 0.40 / 0.35 / 0.12 m, masses 4 / 2.5 / 1.2 kg. -->
<mujoco model="arm3_planar_menagerie_style">
  <compiler angle="radian" meshdir="meshes" autolimits="true"/>
  <option integrator="implicitfast"/>
  <default>
    <default class="arm3">
      <joint axis="0 0 1" range="-3 3" damping="0.2"/>
      <position kp="500" kv="20" ctrlrange="-3 3" forcerange="-60 60"/>
      <default class="visual">
        <geom type="mesh" contype="0" conaffinity="0" group="2"/>
      </default>
      <default class="collision">
        <geom type="mesh" group="3"/>
      </default>
    </default>
  </default>
  <asset>
    <mesh name="link" file="link.stl"/>
    <mesh name="finger" file="finger.stl"/>
  </asset>
  <worldbody>
    <body name="link1" childclass="arm3" pos="0 0 0.2">
      <inertial pos="0.2 0 0" mass="4" diaginertia="0.004 0.055 0.055"/>
      <joint name="j1"/>
      <geom class="visual" mesh="link"/>
      <geom class="collision" mesh="link"/>
      <body name="link2" pos="0.4 0 0">
        <inertial pos="0.175 0 0" mass="2.5" diaginertia="0.002 0.026 0.026"/>
        <joint name="j2"/>
        <geom class="visual" mesh="link"/>
        <body name="link3" pos="0.35 0 0">
          <inertial pos="0.06 0 0" mass="1.2" diaginertia="0.001 0.003 0.003"/>
          <joint name="j3"/>
          <geom class="visual" mesh="link"/>
          <site name="grip_site" pos="0.12 0 0"/>
          <body name="finger_a" pos="0.1 0.01 0">
            <inertial pos="0.01 0 0" mass="0.04" diaginertia="1e-5 1e-5 1e-5"/>
            <joint name="fa" type="slide" axis="0 1 0" range="0 0.03"/>
            <geom class="visual" mesh="finger"/>
          </body>
          <body name="finger_b" pos="0.1 -0.01 0">
            <inertial pos="0.01 0 0" mass="0.04" diaginertia="1e-5 1e-5 1e-5"/>
            <joint name="fb" type="slide" axis="0 -1 0" range="0 0.03"/>
            <geom class="visual" mesh="finger"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position class="arm3" name="a1" joint="j1"/>
    <position class="arm3" name="a2" joint="j2"/>
    <position class="arm3" name="a3" joint="j3" forcerange="-20 20"/>
    <position name="grip" joint="fa" ctrlrange="0 0.03" kp="100"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0.0 1.6 0.8 0 0"/>
  </keyframe>
</mujoco>
