<!--
  Free-floating two-limb model with ball joints and hinges (test model of warp_sim.mjcf, also used
  by the dynamics parity tests). Bodies with several geoms, explicit <inertial> (fullinertia and
  rotated diaginertia), a welded (jointless) hand, radians with eulerseq="zyx", zaxis/quat
  orientations, contact excludes, a motor and a position actuator. Geoms do not collide
  (contype = conaffinity = 0), no joint is limited, body masses are 0.1 - 5 kg.
-->
<mujoco model="ball_chain">
  <compiler angle="radian" eulerseq="zyx"/>
  <option timestep="0.005" gravity="0 0 -9.81"/>

  <default>
    <joint damping="0.02" armature="0.005"/>
    <geom contype="0" conaffinity="0" density="600" rgba="0.3 0.5 0.8 1"/>
    <default class="ball">
      <joint type="ball" damping="0.03"/>
    </default>
  </default>

  <worldbody>
    <body name="torso" pos="0.1 -0.2 1.5" euler="0.3 0.2 0.1">
      <freejoint name="root"/>
      <geom name="chest" type="box" size="0.1 0.07 0.12" mass="3"/>
      <geom name="belly" type="sphere" size="0.07" pos="0 0 -0.16"/>
      <geom name="shoulders" type="capsule" fromto="0 -0.2 0.12 0 0.2 0.12" size="0.04" mass="0.8"/>
      <body name="upper_arm" pos="0 0.25 0.12" zaxis="0 1 0.2">
        <joint name="shoulder" class="ball" pos="0 0 -0.03"/>
        <geom name="upper_arm" type="capsule" fromto="0 0 0 0 0 0.3" size="0.04"/>
        <body name="forearm" pos="0 0 0.3">
          <joint name="elbow" axis="1 0 0" pos="0 0 0.01"/>
          <inertial pos="0.01 0 0.12" mass="0.8" fullinertia="0.004 0.0035 0.001 0.0002 -0.0001 0.00005"/>
          <geom name="forearm" type="capsule" fromto="0 0 0 0 0 0.25" size="0.035"/>
          <body name="hand" pos="0 0 0.27" euler="0 0 0.5">
            <geom name="palm" type="box" size="0.04 0.015 0.05" pos="0 0 0.05"/>
            <geom name="thumb" type="capsule" fromto="0.04 0 0.02 0.07 0 0.06" size="0.012"/>
          </body>
        </body>
      </body>
      <body name="thigh" pos="0 -0.08 -0.25">
        <joint name="hip" type="ball" pos="0 0 0.02"/>
        <geom name="thigh" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.05"/>
        <geom name="knee_cap" type="sphere" size="0.04" pos="0.03 0 -0.4" mass="0.2"/>
        <body name="shin" pos="0 0 -0.42">
          <joint name="knee" type="hinge" axis="0 1 0" stiffness="1" springref="0.3"/>
          <inertial pos="0 0 -0.2" mass="1.5" diaginertia="0.02 0.018 0.003" quat="0.98 0.1 0 0.17"/>
          <geom name="shin" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.045"/>
          <body name="foot" pos="0 0 -0.42" quat="0 0 0 1">
            <joint name="ankle" class="ball"/>
            <geom name="foot" type="box" size="0.1 0.05 0.03" pos="0.05 0 -0.03"/>
            <geom name="heel" type="sphere" size="0.03" pos="-0.03 0 -0.03"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="thigh" body2="torso"/>
    <exclude body1="hand" body2="upper_arm"/>
  </contact>

  <actuator>
    <motor name="elbow" joint="elbow" gear="5" ctrlrange="-1 1"/>
    <position name="knee" joint="knee" kp="30" kv="2"/>
  </actuator>
</mujoco>
