<mujoco model="contact_drop">
  <!-- a capsule and a sphere dropped on the floor, a sphere dropped on a free box object -->
  <option timestep="0.008333333333333333" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.5"/>
    <body name="capsule" pos="0 0 1.0" euler="30 0 0">
      <freejoint name="capsule"/>
      <geom name="capsule" type="capsule" fromto="-0.2 0 0 0.2 0 0" size="0.05" mass="1"/>
    </body>
    <body name="crate" pos="2 0 0.15">
      <freejoint name="crate"/>
      <geom name="crate" type="box" size="0.15 0.15 0.15" mass="5"/>
    </body>
    <body name="ball" pos="2 0 1.5">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.06" mass="0.5"/>
    </body>
  </worldbody>
</mujoco>
