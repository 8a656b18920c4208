<!-- Cart-pole with PILCO's parameters (Deisenroth & Rasmussen 2011; Black-DROPS cartpole.cpp):
     cart M = 0.5 kg, pole m = 0.5 kg as a uniform rod of length l = 0.5 m (centre of mass at l/2,
     I = m l^2 / 12 about it), cart friction b = 0.1 N/(m/s), g = 9.82 m/s^2, force limit 10 N.
     qpos = (x [m], theta [rad]); theta = 0 hangs down, theta = pi is upright.
     Physics steps at 0.01 s (RK4); the control period (0.1 s) is the env's business. -->
<mujoco model="cartpole">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.82">
    <flag contact="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1" range="-100 100" limited="false"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.1 0.05 0.05" rgba="0.3 0.4 0.8 1"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0"/>
        <inertial pos="0 0 -0.25" mass="0.5" diaginertia="0.0104166667 0.0104166667 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" rgba="0.9 0.5 0.2 1"/>
        <site name="tip" pos="0 0 -0.5" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="1" ctrlrange="-10 10" ctrllimited="true"/>
  </actuator>
  <sensor>
    <jointpos name="x" joint="slider"/>
    <jointpos name="theta" joint="hinge"/>
    <jointvel name="xdot" joint="slider"/>
    <jointvel name="thetadot" joint="hinge"/>
  </sensor>
</mujoco>
