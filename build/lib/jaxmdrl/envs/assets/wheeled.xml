<!-- Dynamic differential-drive robot in the role Gazebo's Turtlebot 2 played in seed 001.
     Chassis 6.3 kg (Turtlebot 2 with Kobuki base), a cylinder of radius 0.175 m (only its
     inertia matters: it does not collide); two driven wheels of radius 0.035 m, 0.23 m apart,
     0.1 kg each, modelled as spheres on hinge joints (one contact point each, friction 1.0,
     so they roll forward and grip sideways); a frictionless caster sphere front and back.
     Each wheel has a velocity servo (kv = 0.3 N m s/rad, torque limited to +-1.5 N m), rotor
     armature 0.005 kg m^2 (the reflected motor inertia) and viscous joint damping
     0.01 N m s/rad. ctrl = target wheel speeds (left, right) [rad/s]. The env
     (jaxmdrl/envs/wheeled.py) maps (u, omega) + disturbance to wheel speeds.
     Physics steps at 0.02 s with Euler: the servo damping is explicit, so the torque clamp
     acts the same in MJX and MuJoCo C (implicitfast differs between them when clamped).
     The control period (0.1 s) is the env's. -->
<mujoco model="wheeled">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.02" integrator="Euler" iterations="4" ls_iterations="4">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" friction="1.0 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="10 10 0.1" contype="1" conaffinity="1" rgba="0.8 0.8 0.8 1"/>
    <body name="chassis" pos="0 0 0.035">
      <freejoint name="root"/>
      <inertial pos="0 0 0.05" mass="6.3" diaginertia="0.055 0.055 0.096"/>
      <geom name="chassis" type="cylinder" pos="0 0 0.05" size="0.175 0.04" rgba="0.2 0.2 0.2 1"/>
      <geom name="caster_front" type="sphere" pos="0.13 0 -0.015" size="0.02" contype="1"
            conaffinity="0" condim="1" priority="1" friction="0 0 0" rgba="0.5 0.5 0.5 1"/>
      <geom name="caster_back" type="sphere" pos="-0.13 0 -0.015" size="0.02" contype="1"
            conaffinity="0" condim="1" priority="1" friction="0 0 0" rgba="0.5 0.5 0.5 1"/>
      <body name="wheel_left" pos="0 0.115 0">
        <joint name="wheel_left" type="hinge" axis="0 1 0" damping="0.01" armature="0.005"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="4e-5 6e-5 4e-5"/>
        <geom name="wheel_left" type="sphere" size="0.035" contype="1" conaffinity="0"
              condim="3" rgba="0.1 0.1 0.1 1"/>
      </body>
      <body name="wheel_right" pos="0 -0.115 0">
        <joint name="wheel_right" type="hinge" axis="0 1 0" damping="0.01" armature="0.005"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="4e-5 6e-5 4e-5"/>
        <geom name="wheel_right" type="sphere" size="0.035" contype="1" conaffinity="0"
              condim="3" rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <velocity name="wheel_left" joint="wheel_left" kv="0.3" forcerange="-1.5 1.5" forcelimited="true"/>
    <velocity name="wheel_right" joint="wheel_right" kv="0.3" forcerange="-1.5 1.5" forcelimited="true"/>
  </actuator>
</mujoco>
