<!--
  Five-link pendulum chain hanging from the world (test model of warp_sim.mjcf, also used by the
  dynamics parity tests). Hinge joints with anchor offsets, springs, damping and armature; nested
  default classes and childclass; capsules from fromto, boxes and spheres; euler, axisangle,
  xyaxes and quat orientations; one motor and one position actuator. Link geoms do not collide
  (contype = conaffinity = 0), no joint is limited, body masses are 0.3 - 3 kg.
-->
<mujoco model="hinge_chain">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>

  <default>
    <joint type="hinge" damping="0.05" armature="0.01"/>
    <geom contype="0" conaffinity="0" density="800" rgba="0.7 0.5 0.3 1"/>
    <motor ctrlrange="-1 1" gear="2"/>
    <default class="link">
      <joint damping="0.1" stiffness="0.5"/>
      <geom type="capsule" size="0.04"/>
      <default class="heavy">
        <joint armature="0.02" springref="10"/>
        <geom density="1500" friction="0.8"/>
      </default>
    </default>
    <default class="servo">
      <position kp="20" kv="1.5" forcerange="-15 15"/>
    </default>
  </default>

  <worldbody>
    <body name="link1" pos="0 0 2" childclass="link">
      <joint name="hinge1" axis="0 1 0" pos="0 0 0.05"/>
      <geom name="rod1" fromto="0 0 0 0 0 -0.4"/>
      <geom name="knob1" type="sphere" size="0.06" pos="0 0 -0.4"/>
      <body name="link2" pos="0 0 -0.4" euler="0 15 30">
        <joint name="hinge2" axis="1 0 0" pos="0 0.02 0.01"/>
        <geom name="rod2" fromto="0 0 0 0.05 0 -0.35"/>
        <geom name="plate2" type="box" size="0.08 0.03 0.01" pos="0.03 0 -0.2" axisangle="0 0 1 30"/>
        <body name="link3" pos="0.05 0 -0.35" axisangle="1 1 0 40" childclass="heavy">
          <joint name="hinge3" axis="0 1 1" pos="0.01 0 0"/>
          <geom name="block3" type="box" size="0.05 0.04 0.06" pos="0 0 -0.1" xyaxes="1 1 0 -1 1 0.2"/>
          <body name="link4" pos="0 0 -0.25" xyaxes="0 1 0 -1 0 0">
            <joint name="hinge4" class="link" axis="1 0 0" pos="0 0 0.03"/>
            <geom name="rod4" class="link" fromto="0 0 0 0 0.1 -0.3" size="0.03"/>
            <body name="link5" pos="0 0.1 -0.3" quat="0.9 0.1 0.3 0.2">
              <joint name="hinge5" axis="0 0 1" pos="0.02 0.02 0"/>
              <geom name="tip5" type="sphere" size="0.05" pos="0 0 -0.05" mass="0.3"/>
              <geom name="fin5" type="box" size="0.02 0.06 0.04" pos="0.04 0 -0.08" euler="10 20 30"/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <!-- static scene geometry, declared after the bodies (MuJoCo still numbers it first) -->
    <geom name="floor" type="plane" size="5 5 0.1"/>
  </worldbody>

  <actuator>
    <motor name="m1" joint="hinge1"/>
    <position name="p3" joint="hinge3" class="servo" ctrlrange="-1.5 1.5"/>
    <motor name="m5" joint="hinge5" gear="0.5" forcerange="-3 3"/>
  </actuator>
</mujoco>
