<!-- Reacher2d: a two-link planar arm (torchrl_lamo's own model of the LaMo paper's task).
     Links 0.55 + 0.50 m (reach 0.05..1.05 m, so every target at radius 0.5..1.0 is reachable),
     hinge joints about z with damping, torque motors with ctrlrange [-1, 1].
     The target is a mocap body (no joint: it is not part of qpos/qvel). -->
<mujoco model="reacher2d">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="implicitfast" gravity="0 0 0"/>
  <default>
    <joint type="hinge" axis="0 0 1" limited="false" damping="0.5" armature="0.01"/>
    <geom contype="0" conaffinity="0" friction="0 0 0" rgba="0.7 0.7 0 1" density="500"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="1"/>
  </default>
  <visual>
    <global offwidth="480" offheight="480"/>
  </visual>
  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1"/>
    <geom name="ground" type="plane" pos="0 0 -0.05" size="1.3 1.3 0.02" rgba="0.9 0.9 0.9 1"/>
    <geom name="root" type="cylinder" fromto="0 0 -0.02 0 0 0.02" size="0.03" rgba="0.2 0.2 0.2 1"/>
    <body name="link0" pos="0 0 0">
      <joint name="joint0" pos="0 0 0"/>
      <geom name="link0" type="capsule" fromto="0 0 0 0.55 0 0" size="0.02"/>
      <body name="link1" pos="0.55 0 0">
        <joint name="joint1" pos="0 0 0"/>
        <geom name="link1" type="capsule" fromto="0 0 0 0.5 0 0" size="0.02"/>
        <body name="fingertip" pos="0.5 0 0">
          <site name="fingertip" pos="0 0 0" size="0.025" rgba="0 0.8 0.6 1"/>
        </body>
      </body>
    </body>
    <body name="target" mocap="true" pos="0.75 0 0">
      <site name="target" type="box" pos="0 0 0" size="0.1 0.1 0.005" euler="0 0 0.785398" rgba="0.9 0.2 0.2 0.4"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="joint0" joint="joint0"/>
    <motor name="joint1" joint="joint1"/>
  </actuator>
</mujoco>
