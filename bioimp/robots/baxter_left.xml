<!--
  Rethink Baxter, left arm only (S0 S1 E0 E1 W0 W1 W2), for joint-space torque control at 2000 Hz.

  Transcribed by the bioimp authors from baxter_description/urdf/baxter.urdf (baxter_common v1.2.0):
  Copyright (c) 2013-2015, Rethink Robotics. All rights reserved. BSD-3-Clause licence.
  Joint origins, axes, limits, damping and link inertials are the URDF's numbers; frames follow the URDF
  (body quaternions are MuJoCo's conversion of the URDF rpy). The world frame is Baxter's `base` frame
  (the torso is fixed at the base origin); the arm mount is the fixed torso -> left_arm_mount joint.

  Additions that are not in the URDF, and why:
  - armature 0.03 kg m^2 on every joint. The URDF gives no rotor inertia, and W2's own inertia about its
    axis is only ~0.0006 kg m^2. The controller's damping D = 2 sqrt(K) is explicit: at the paper's
    K_max = 200 N m/rad, D = 28.3 N m s/rad, and explicit stability at dt = 0.5 ms needs D dt / I < 2,
    i.e. I > 0.007 kg m^2 for W2. An armature of 0.03 (what a small motor's ~3e-6 kg m^2 rotor reflects
    through a 100:1 gear) puts W2 at D dt / I = 0.46, a four-fold margin; the same value on every joint
    keeps the model to one invented number (it adds < 1 % to diag M of S0 and S1).
    tests/test_robots.py checks that K = 200 with D = 2 sqrt(K) is stable on every joint.
  - contacts are disabled (free-motion and interaction forces are applied as external wrenches);
    the collision cylinders are kept as visuals only.
  - actuators are plain motors with the URDF effort limits as force limits (S1: 100 N m in the URDF,
    50 N m in the 1.2.0 xacro; bioimp.robots.load(..., s1_effort=...) selects).
-->
<mujoco model="baxter_left">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0005" integrator="Euler">
    <flag contact="disable"/>
  </option>

  <default>
    <joint axis="0 0 1" damping="0.7" frictionloss="0" armature="0.03"/>
    <geom type="cylinder" contype="0" conaffinity="0" group="1" rgba="0.5 0.1 0.1 1"/>
    <motor ctrllimited="true"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <body name="left_arm_mount" pos="0.024645 0.219645 0.118588" quat="0.92388 0 0 0.382683">
      <body name="left_upper_shoulder" pos="0.055695 0 0.011038">
        <joint name="S0" range="-1.70167993878 1.70167993878"/>
        <inertial pos="0.01783 0.00086 0.19127" mass="5.70044"
                  fullinertia="0.04709102262 0.03766976455 0.03595988478 0.00012787556 0.00614870039 0.00078086899"/>
        <geom size="0.06 0.1361" pos="0 0 0.1361"/>
        <body name="left_lower_shoulder" pos="0.069 0 0.27035" quat="0.707107 -0.707107 0 0">
          <joint name="S1" range="-2.147 1.047"/>
          <inertial pos="0.06845 0.00269 -0.00529" mass="3.22698"
                    fullinertia="0.01175209419 0.0278859752 0.02078749298 -0.00030096398 0.00207675762 -0.00018821993"/>
          <geom size="0.06 0.06"/>
          <body name="left_upper_elbow" pos="0.102 0 0" quat="0.5 0.5 0.5 0.5">
            <joint name="E0" range="-3.05417993878 3.05417993878"/>
            <inertial pos="-0.00276 0.00132 0.18086" mass="4.31272"
                      fullinertia="0.02661733557 0.02844355207 0.01248008322 0.00029270634 0.00392189887 0.0010838933"/>
            <geom size="0.06 0.0535" pos="0 0 -0.0535"/>
            <body name="left_lower_elbow" pos="0.069 0 0.26242" quat="0.5 -0.5 -0.5 -0.5">
              <joint name="E1" range="-0.05 2.618"/>
              <inertial pos="0.02611 0.00159 -0.01117" mass="2.07206"
                        fullinertia="0.00711582686 0.01318227876 0.00926852064 0.00036036173 0.0007459496 -0.00019663418"/>
              <geom size="0.06 0.05"/>
              <body name="left_upper_forearm" pos="0.10359 0 0" quat="0.5 0.5 0.5 0.5">
                <joint name="W0" range="-3.059 3.059"/>
                <inertial pos="-0.00168 0.0046 0.13952" mass="2.24665"
                          fullinertia="0.01667742825 0.01675457264 0.0037463115 0.00018403705 0.00018657629 -0.00064732352"/>
                <geom size="0.06 0.044" pos="0 0 -0.044"/>
                <body name="left_lower_forearm" pos="0.01 0 0.2707" quat="0.5 -0.5 -0.5 -0.5">
                  <joint name="W1" range="-1.57079632679 2.094"/>
                  <inertial pos="0.06041 0.00697 0.006" mass="1.60979"
                            fullinertia="0.00387607152 0.00700537914 0.0055275524 -0.00044384784 -0.00021115038 0.00015348067"/>
                  <geom size="0.06 0.05"/>
                  <body name="left_wrist" pos="0.115975 0 0" quat="0.5 0.5 0.5 0.5">
                    <joint name="W2" range="-3.059 3.059"/>
                    <inertial pos="0.00198 0.00125 0.01855" mass="0.35093"
                              fullinertia="0.00025289155 0.0002688601 0.0003074118 5.75311e-6 -1.59345e-6 -5.19818e-6"/>
                    <geom size="0.06 0.0825"/>
                    <body name="left_hand" pos="0 0 0.11355">
                      <inertial pos="0.01093 0.00042 -0.01532" mass="0.19125"
                                fullinertia="0.00017588 0.00021166377 0.00023745397 1.47073e-6 2.43633e-5 1.72689e-6"/>
                      <geom size="0.04 0.0232" pos="0 0 -0.0232"/>
                      <!-- left_gripper_base coincides with the hand; the end point is 25 mm beyond it -->
                      <site name="end_effector" pos="0 0 0.025" size="0.01"/>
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

  <actuator>
    <motor name="S0" joint="S0" ctrlrange="-50 50"/>
    <motor name="S1" joint="S1" ctrlrange="-100 100"/>
    <motor name="E0" joint="E0" ctrlrange="-50 50"/>
    <motor name="E1" joint="E1" ctrlrange="-50 50"/>
    <motor name="W0" joint="W0" ctrlrange="-15 15"/>
    <motor name="W1" joint="W1" ctrlrange="-15 15"/>
    <motor name="W2" joint="W2" ctrlrange="-15 15"/>
  </actuator>

  <keyframe>
    <!-- baxter_interface's "neutral" pose -->
    <key name="neutral" qpos="0 -0.55 0 0.75 0 1.26 0"/>
  </keyframe>
</mujoco>
