<!-- Kinova Gen3 7-DoF in MuJoCo Menagerie's style, written for vacjax's tests from the project's
     reference parameters (shared reference gen3.json: the manufacturer's URDF values as the
     Menagerie's kinova_gen3 reproduces them; not a copy of the Menagerie file): meshes
     referenced but not shipped, position servos with forcerange (105 / 52 N*m, the user guide's
     hard limits), implicitfast, a "home" keyframe. The arm only: no F/T sensor or handle; its
     "pinch_site" sits where the shipped gen3's handle site is (flange + 0.0875 m along the tool
     axis), so model.payload = 0.57 kg (FT-300 0.3 kg + handle 0.27 kg, lumped at the site)
     stands in for the shipped model's distributed sensor and handle. -->
<mujoco model="gen3_menagerie_style">
  <compiler angle="radian" meshdir="assets" autolimits="true"/>
  <option integrator="implicitfast"/>
  <default>
    <default class="gen3">
      <joint axis="0 0 1" damping="0"/>
      <default class="large"><joint/><position kp="2000" kv="100" ctrlrange="-6.28 6.28" forcerange="-105 105"/></default>
      <default class="small"><joint/><position kp="500" kv="50" ctrlrange="-6.28 6.28" forcerange="-52 52"/></default>
      <default class="visual"><geom type="mesh" contype="0" conaffinity="0" group="2"/></default>
      <default class="collision"><geom type="mesh" group="3"/></default>
    </default>
  </default>
  <asset>
    <mesh name="base_link" file="base_link.stl"/>
    <mesh name="shoulder_link" file="shoulder_link.stl"/>
    <mesh name="half_arm_1_link" file="half_arm_1_link.stl"/>
    <mesh name="half_arm_2_link" file="half_arm_2_link.stl"/>
    <mesh name="forearm_link" file="forearm_link.stl"/>
    <mesh name="spherical_wrist_1_link" file="spherical_wrist_1_link.stl"/>
    <mesh name="spherical_wrist_2_link" file="spherical_wrist_2_link.stl"/>
    <mesh name="bracelet_link" file="bracelet_link.stl"/>
  </asset>
  <worldbody>
    <frame childclass="gen3">
      <body name="base_link" pos="0 0 0" quat="1 0 0 0">
        <inertial pos="-0.000648 -0.000166 0.084487" quat="0.999294 0.00139618 -0.0118387 0.035636" mass="1.697" diaginertia="0.00462407 0.00449437 0.00207755"/>
        <geom class="visual" mesh="base_link"/>
        <geom class="collision" mesh="base_link"/>
        <body name="shoulder_link" pos="0 0 0.15643" quat="0 1 0 0">
          <inertial pos="-2.3e-05 -0.010364 -0.07336" quat="0.707051 0.0451246 -0.0453544 0.704263" mass="1.3773" diaginertia="0.00488868 0.00457 0.00135132"/>
          <joint name="joint_1" class="large" limited="false"/>
          <geom class="visual" mesh="shoulder_link"/>
          <geom class="collision" mesh="shoulder_link"/>
          <body name="half_arm_1_link" pos="0 0.005375 -0.12838" quat="1 1 0 0">
            <inertial pos="-4.4e-05 -0.09958 -0.013278" quat="0.482348 0.516286 -0.516862 0.483366" mass="1.1636" diaginertia="0.0113017 0.011088 0.00102532"/>
            <joint name="joint_2" class="large" range="-2.24 2.24"/>
            <geom class="visual" mesh="half_arm_1_link"/>
            <geom class="collision" mesh="half_arm_1_link"/>
            <body name="half_arm_2_link" pos="0 -0.21038 -0.006375" quat="1 -1 0 0">
              <inertial pos="-4.4e-05 -0.006641 -0.117892" quat="0.706144 0.0213722 -0.0209128 0.707437" mass="1.1636" diaginertia="0.0111633 0.010932 0.00100671"/>
              <joint name="joint_3" class="large" limited="false"/>
              <geom class="visual" mesh="half_arm_2_link"/>
              <geom class="collision" mesh="half_arm_2_link"/>
              <body name="forearm_link" pos="0 0.006375 -0.21038" quat="1 1 0 0">
                <inertial pos="-1.8e-05 -0.075478 -0.015006" quat="0.483678 0.515961 -0.515859 0.483455" mass="0.9302" diaginertia="0.00834839 0.008147 0.000598606"/>
                <joint name="joint_4" class="large" range="-2.57 2.57"/>
                <geom class="visual" mesh="forearm_link"/>
                <geom class="collision" mesh="forearm_link"/>
                <body name="spherical_wrist_1_link" pos="0 -0.20843 -0.006375" quat="1 -1 0 0">
                  <inertial pos="1e-06 -0.009432 -0.063883" quat="0.703558 0.0707492 -0.0707492 0.703558" mass="0.6781" diaginertia="0.00165901 0.001596 0.000346988"/>
                  <joint name="joint_5" class="small" limited="false"/>
                  <geom class="visual" mesh="spherical_wrist_1_link"/>
                  <geom class="collision" mesh="spherical_wrist_1_link"/>
                  <body name="spherical_wrist_2_link" pos="0 0.00017505 -0.10593" quat="1 1 0 0">
                    <inertial pos="1e-06 -0.045483 -0.00965" quat="0.44426 0.550121 -0.550121 0.44426" mass="0.6781" diaginertia="0.00170087 0.001641 0.00035013"/>
                    <joint name="joint_6" class="small" range="-2.09 2.09"/>
                    <geom class="visual" mesh="spherical_wrist_2_link"/>
                    <geom class="collision" mesh="spherical_wrist_2_link"/>
                    <body name="bracelet_link" pos="0 -0.10593 -0.00017505" quat="1 -1 0 0">
                      <inertial pos="0.000281 0.011402 -0.029798" quat="0.394358 0.596779 -0.577293 0.393789" mass="0.5" diaginertia="0.000657336 0.000587019 0.000320645"/>
                      <joint name="joint_7" class="small" limited="false"/>
                      <geom class="visual" mesh="bracelet_link"/>
                      <geom class="collision" mesh="bracelet_link"/>
                      <site name="pinch_site" pos="0 0 -0.149025" quat="0 1 0 0"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </frame>
  </worldbody>
  <actuator>
    <position class="large" name="joint_1" joint="joint_1"/>
    <position class="large" name="joint_2" joint="joint_2"/>
    <position class="large" name="joint_3" joint="joint_3"/>
    <position class="large" name="joint_4" joint="joint_4"/>
    <position class="small" name="joint_5" joint="joint_5"/>
    <position class="small" name="joint_6" joint="joint_6"/>
    <position class="small" name="joint_7" joint="joint_7"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0.35 0 1.9 0 0.85 1.5708"/>
  </keyframe>
</mujoco>
