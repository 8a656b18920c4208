<!-- Velocity-controlled differential-drive robot in a walled 2-D arena (RTE's mobile robot,
     Chatzilygeroudis, Vassiliades & Mouret 2018, in MuJoCo instead of libfastsim).
     Arena: [-2, 2] x [-2, 2] m inside four walls; four box obstacles; the disc of radius
     0.7 m around the origin is free, so any action (at most 0.5 m) from the origin is
     collision-free (the repertoire is evaluated there).
     Robot: planar base with qpos = (x [m], y [m], theta [rad]) through two slides and a yaw
     hinge (gravity off, no floor contact); collision sphere of radius 0.15 m (the only geom
     of contype 1; walls and obstacles have conaffinity 1). Wheels (radius 0.05 m, axle
     0.30 m) are drawn but not simulated: the env turns two wheel speeds into body velocity
     v = r (wl + wr) / 2, omega = r (wr - wl) / axle and commands the world-frame velocity
     (v cos theta, v sin theta, omega) to three velocity servos every step.
     Stiff servos (kv = 100 mass / timestep: 5000 N s/m, 50 N m s/rad) under the
     implicitfast integrator (implicit in the actuator damping, stable in contact) reach
     the commanded velocity within 1% in one step, so away from contacts the model is the
     semi-implicit Euler discretisation of the kinematic unicycle.
     Geoms named wall_* and obstacle_* are read by jaxmdrl.envs.diffdrive.arena() as the
     planner's map: keep them axis-aligned boxes. -->
<mujoco model="diffdrive">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.02" integrator="implicitfast" gravity="0 0 0"/>
  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="0 0 0"/>
    <default class="block">
      <geom type="box" conaffinity="1" rgba="0.55 0.55 0.6 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2.2 2.2 0.1" rgba="0.92 0.92 0.88 1"/>
    <geom name="wall_e" class="block" pos="2.05 0 0.15" size="0.05 2.1 0.15"/>
    <geom name="wall_w" class="block" pos="-2.05 0 0.15" size="0.05 2.1 0.15"/>
    <geom name="wall_n" class="block" pos="0 2.05 0.15" size="2.1 0.05 0.15"/>
    <geom name="wall_s" class="block" pos="0 -2.05 0.15" size="2.1 0.05 0.15"/>
    <geom name="obstacle_0" class="block" pos="0.9 0.6 0.15" size="0.25 0.35 0.15"/>
    <geom name="obstacle_1" class="block" pos="-0.9 -0.7 0.15" size="0.4 0.2 0.15"/>
    <geom name="obstacle_2" class="block" pos="-0.6 1.1 0.15" size="0.2 0.25 0.15"/>
    <geom name="obstacle_3" class="block" pos="0.8 -1.1 0.15" size="0.3 0.2 0.15"/>
    <body name="robot" pos="0 0 0.15">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="theta" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="hull" type="sphere" size="0.15" contype="1" rgba="0.2 0.45 0.8 1"/>
      <geom name="wheel_l" type="cylinder" pos="0 0.175 -0.1" euler="1.5708 0 0" size="0.05 0.01" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_r" type="cylinder" pos="0 -0.175 -0.1" euler="1.5708 0 0" size="0.05 0.01" rgba="0.1 0.1 0.1 1"/>
      <geom name="nose" type="box" pos="0.12 0 0.02" size="0.04 0.02 0.02" rgba="0.9 0.3 0.2 1"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="5000"/>
    <velocity name="vy" joint="y" kv="5000"/>
    <velocity name="omega" joint="theta" kv="50"/>
  </actuator>
</mujoco>
