<mujoco model="contact_box">
  <option timestep="0.008333333333333333" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.5" friction="1 0.005 0.0001"/>
    <body name="box" pos="0 0 0.05">
      <freejoint name="box"/>
      <geom name="box" type="box" size="0.2 0.2 0.05" mass="2" friction="0.5 0.005 0.0001"/>
    </body>
  </worldbody>
</mujoco>
