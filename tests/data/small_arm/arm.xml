<!-- three hinges in a serial chain, frames and axes off the world axes: the tests' small arm -->
<mujoco model="small_arm">
  <compiler angle="radian"/>
  <option timestep="0.0005" integrator="Euler" gravity="0.4 -0.3 -9.81">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="base" pos="0.1 -0.2 0.5" quat="0.9 0.1 0.3 0.2">
      <joint name="j1" axis="0.2 0.3 1" pos="0.02 -0.01 0.03" damping="0.5" armature="0.02"
             ref="0.3" />
      <inertial pos="0.05 0.01 0.1" mass="2.0"
                fullinertia="0.03 0.02 0.025 0.004 -0.003 0.002"/>
      <body name="link2" pos="0.1 0.05 0.3" quat="0.7 0.7 0.1 0">
        <joint name="j2" type="hinge" axis="1 0.1 0" pos="-0.03 0.02 0.01" damping="0.3"
               armature="0.01" />
        <inertial pos="0.02 0.03 0.15" mass="1.5"
                  fullinertia="0.02 0.018 0.006 -0.002 0.001 0.003"/>
        <body name="bracket" pos="0.05 0 0.25" quat="0.8 0 0.6 0">
          <inertial pos="0.01 0.0 0.02" mass="0.3" diaginertia="0.001 0.0008 0.0005"/>
          <body name="link3" pos="0 0.1 0.1" quat="0.6 0 0 0.8">
            <joint name="j3" axis="0 1 0.3" pos="0.01 0.01 -0.02" damping="0.2"
                   armature="0.005" />
            <inertial pos="0.03 -0.01 0.12" mass="0.8"
                      fullinertia="0.006 0.007 0.002 0.0005 -0.0004 0.0003"/>
            <site name="end_effector" pos="0.05 0.02 0.2" quat="0.9 0.3 0.1 0.3"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1" ctrlrange="-20 20" ctrllimited="true" />
    <motor joint="j2" ctrlrange="-15 15" ctrllimited="true"/>
    <motor joint="j3" ctrlrange="-10 10" ctrllimited="true"/>
  </actuator>
</mujoco>
