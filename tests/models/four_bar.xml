<mujoco model="four-bar">
  <option timestep="0.002"/>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body name="crank">
      <joint name="j_crank" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0.1"/>
      <body name="coupler" pos="0.1 0 0">
        <joint name="j_coupler" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0.1 0 0.25" size="0.01" mass="0.2"/>
        <site name="c_end" pos="0.1 0 0.25"/>
      </body>
    </body>
    <body name="rocker" pos="0.3 0 0">
      <joint name="j_rocker" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 -0.1 0 0.25" size="0.01" mass="0.15"/>
      <site name="r_end" pos="-0.1 0 0.25"/>
    </body>
  </worldbody>
  <equality><connect site1="c_end" site2="r_end"/></equality>
  <actuator><motor name="drive" joint="j_crank" ctrlrange="-0.03 0.03" ctrllimited="true"/></actuator>
</mujoco>
