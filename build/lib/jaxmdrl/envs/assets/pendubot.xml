<!-- Pendubot (two-link pendulum actuated at the shoulder) with the parameters of Black-DROPS /
     GP-MI (pendubot.cpp): m1 = m2 = 0.5 kg, l1 = l2 = 0.5 m, both links uniform rods
     (centre of mass at l/2, I = m l^2 / 12), joint friction b1 = b2 = 0.1 N m/(rad/s),
     g = 9.82 m/s^2, shoulder torque limit 3.5 N m, elbow passive.
     qpos = (q1 [rad] absolute shoulder angle, q2 [rad] elbow angle relative to link 1);
     q = (0, 0) is upright (the goal), (pi, 0) hangs down (the start).
     Physics steps at 0.005 s (RK4); the control period (0.05 s) is the env's business. -->
<mujoco model="pendubot">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.005" integrator="RK4" gravity="0 0 -9.82">
    <flag contact="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <inertial pos="0 0 0.25" mass="0.5" diaginertia="0.0104166667 0.0104166667 1e-6"/>
      <geom name="link1" type="capsule" fromto="0 0 0 0 0 0.5" size="0.02" rgba="0.3 0.4 0.8 1"/>
      <body name="link2" pos="0 0 0.5">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <inertial pos="0 0 0.25" mass="0.5" diaginertia="0.0104166667 0.0104166667 1e-6"/>
        <geom name="link2" type="capsule" fromto="0 0 0 0 0 0.5" size="0.02" rgba="0.9 0.5 0.2 1"/>
        <site name="tip" pos="0 0 0.5" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="shoulder" gear="1" ctrlrange="-3.5 3.5" ctrllimited="true"/>
  </actuator>
  <sensor>
    <jointpos name="q1" joint="shoulder"/>
    <jointpos name="q2" joint="elbow"/>
    <jointvel name="q1dot" joint="shoulder"/>
    <jointvel name="q2dot" joint="elbow"/>
  </sensor>
</mujoco>
