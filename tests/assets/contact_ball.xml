<mujoco model="contact_ball">
  <option timestep="0.008333333333333333" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="ball" pos="0 0 1.0">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.05" mass="0.5"/>
    </body>
  </worldbody>
</mujoco>
