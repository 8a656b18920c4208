<!-- Hexapod after the pexod robot (resibots/hexapod_common pexod.urdf; Cully et al. 2015 IT&E,
     Chatzilygeroudis et al. 2018 RTE). Units: m, kg, s, rad.
     - torso: box 0.24 x 0.20 x 0.04 m, 1.031 kg; free joint (qpos[0:3] position, qpos[3:7] quaternion).
     - 6 legs x 3 hinges (18 DoF), numbered as pexod: 0 back-left, 1 middle-left, 2 front-left,
       3 front-right, 4 middle-right, 5 back-right. Mounts at x in {-0.14, -0.01, 0.12} m,
       y = +-0.08 m, yawed outward by 0.3 rad (front and back legs). The robot faces +x.
     - per leg: coxa 0.06 m (0.02 kg), femur 0.085 m (0.184 kg), tibia 0.14 m from knee to sole
       (0.04 kg) ending in a foot sphere of radius 0.025 m; total mass 2.495 kg.
     - joints: hipN (yaw, range +-pi/2), kneeN and ankleN (same axis; a positive angle lifts the
       femur / swings the tibia outward, so ankle = -knee keeps the tibia vertical), range +-pi/4.
       Armature 0.003 kg m^2 (servo reflected inertia) keeps the light links stable at large steps.
     - actuators: position servos, ctrl = target angle [rad], kp 10 N m/rad, kv 1 N m s/rad
       (implicit in implicitfast), after the MX-28 servos of the real robot: about 2.5 N m
       at a 0.25 rad error and a speed of ~kp err / kv (<= 7 rad/s, the URDF's velocity limit,
       for errors up to 0.7 rad). No forcerange: MJX keeps the implicit kv term of a clamped
       actuator while MuJoCo C drops it, so a torque limit makes the two backends disagree
       from the first step; kv caps the servo speed instead. The earlier kp 30 / kv 1.5
       (3x the real torque, ~20 rad/s) made gaits bounce and chaotic: a 1 % change of the
       tibia length moved the 5-s distance of the map's 200 best gaits by a median 5 cm (0.7 cm
       now); doubling kv from 0.5 to 1 also cut the share of 300 good gaits that flip the
       robot with its back-left leg removed from 39 % to 23 %.
     - contacts: ONLY the explicit pairs below (6 sphere feet + torso box against the floor); every
       geom has contype = conaffinity = 0, so there is no broad phase and no self-collision.
       Friction 1.0 (the DART simulation of IT&E), condim 3.
     - solver: Newton, 4 iterations, 6 line-search iterations at timestep 0.015 s (the IT&E
       robdyn/DART timestep). Fewer iterations are faster (shared/reference/measurements.md) but
       leave contacts unresolved: with 2, random gaits spend ~20 % of the time airborne and a
       1e-6 rad perturbation changes the 5-s displacement by a median 18 cm (chaotic); with 4,
       airborne time is ~0.5 % and MJX (float32) matches MuJoCo C (float64) to the millimetre
       for most gaits over 5 s. Islands are off (one robot is one island: same result, ~10 %
       faster in MuJoCo C) and autoreset is off (a diverging simulation stays NaN, so it can be
       flagged invalid instead of silently restarting).
     - sensors: world position of each foot centre (18 values), used for the duty-factor descriptor. -->
<mujoco model="hexapod">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.015" integrator="implicitfast" solver="Newton" iterations="4" ls_iterations="6">
    <flag eulerdamp="disable" autoreset="disable" island="disable"/>
  </option>
  <size memory="1M"/>
  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="1.0 0.005 0.0001" solref="0.03 1"/>
    <joint armature="0.003" damping="0.0"/>
    <position kp="10" kv="1.0"/>
    <default class="hip">
      <joint axis="0 0 1" range="-1.5707963 1.5707963"/>
      <position ctrlrange="-0.3926991 0.3926991"/>
    </default>
    <default class="lift">
      <joint axis="0 -1 0" range="-0.7853982 0.7853982"/>
      <position ctrlrange="-0.7853982 0.7853982"/>
    </default>
    <default class="coxa">
      <geom type="capsule" fromto="0 0 0 0.06 0 0" size="0.02" mass="0.02" rgba="0.8 0.2 0.2 1"/>
    </default>
    <default class="femur">
      <geom type="capsule" fromto="0 0 0 0.085 0 0" size="0.02" mass="0.184" rgba="0.2 0.3 0.8 1"/>
    </default>
    <default class="tibia">
      <geom type="capsule" fromto="0 0 0 0 0 -0.115" size="0.015" mass="0.03" rgba="0.8 0.2 0.2 1"/>
    </default>
    <default class="foot">
      <geom type="sphere" pos="0 0 -0.115" size="0.025" mass="0.01" rgba="0.9 0.6 0.2 1"/>
      <site pos="0 0 -0.115" size="0.005"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.8 0.8 0.8 1"/>
    <body name="torso" pos="0 0 0.16">
      <freejoint name="root"/>
      <geom name="torso" type="box" size="0.12 0.1 0.02" mass="1.031" rgba="0.2 0.3 0.8 1"/>
      <!-- leg 0: back-left -->
      <body name="coxa0" pos="-0.14 0.08 0" euler="0 0 1.870796">
        <joint name="hip0" class="hip"/>
        <geom name="coxa0" class="coxa"/>
        <body name="femur0" pos="0.06 0 0">
          <joint name="knee0" class="lift"/>
          <geom name="femur0" class="femur"/>
          <body name="tibia0" pos="0.085 0 0">
            <joint name="ankle0" class="lift"/>
            <geom name="tibia0" class="tibia"/>
            <geom name="foot0" class="foot"/>
            <site name="foot0" class="foot"/>
          </body>
        </body>
      </body>
      <!-- leg 1: middle-left -->
      <body name="coxa1" pos="-0.01 0.08 0" euler="0 0 1.570796">
        <joint name="hip1" class="hip"/>
        <geom name="coxa1" class="coxa"/>
        <body name="femur1" pos="0.06 0 0">
          <joint name="knee1" class="lift"/>
          <geom name="femur1" class="femur"/>
          <body name="tibia1" pos="0.085 0 0">
            <joint name="ankle1" class="lift"/>
            <geom name="tibia1" class="tibia"/>
            <geom name="foot1" class="foot"/>
            <site name="foot1" class="foot"/>
          </body>
        </body>
      </body>
      <!-- leg 2: front-left -->
      <body name="coxa2" pos="0.12 0.08 0" euler="0 0 1.270796">
        <joint name="hip2" class="hip"/>
        <geom name="coxa2" class="coxa"/>
        <body name="femur2" pos="0.06 0 0">
          <joint name="knee2" class="lift"/>
          <geom name="femur2" class="femur"/>
          <body name="tibia2" pos="0.085 0 0">
            <joint name="ankle2" class="lift"/>
            <geom name="tibia2" class="tibia"/>
            <geom name="foot2" class="foot"/>
            <site name="foot2" class="foot"/>
          </body>
        </body>
      </body>
      <!-- leg 3: front-right -->
      <body name="coxa3" pos="0.12 -0.08 0" euler="0 0 -1.270796">
        <joint name="hip3" class="hip"/>
        <geom name="coxa3" class="coxa"/>
        <body name="femur3" pos="0.06 0 0">
          <joint name="knee3" class="lift"/>
          <geom name="femur3" class="femur"/>
          <body name="tibia3" pos="0.085 0 0">
            <joint name="ankle3" class="lift"/>
            <geom name="tibia3" class="tibia"/>
            <geom name="foot3" class="foot"/>
            <site name="foot3" class="foot"/>
          </body>
        </body>
      </body>
      <!-- leg 4: middle-right -->
      <body name="coxa4" pos="-0.01 -0.08 0" euler="0 0 -1.570796">
        <joint name="hip4" class="hip"/>
        <geom name="coxa4" class="coxa"/>
        <body name="femur4" pos="0.06 0 0">
          <joint name="knee4" class="lift"/>
          <geom name="femur4" class="femur"/>
          <body name="tibia4" pos="0.085 0 0">
            <joint name="ankle4" class="lift"/>
            <geom name="tibia4" class="tibia"/>
            <geom name="foot4" class="foot"/>
            <site name="foot4" class="foot"/>
          </body>
        </body>
      </body>
      <!-- leg 5: back-right -->
      <body name="coxa5" pos="-0.14 -0.08 0" euler="0 0 -1.870796">
        <joint name="hip5" class="hip"/>
        <geom name="coxa5" class="coxa"/>
        <body name="femur5" pos="0.06 0 0">
          <joint name="knee5" class="lift"/>
          <geom name="femur5" class="femur"/>
          <body name="tibia5" pos="0.085 0 0">
            <joint name="ankle5" class="lift"/>
            <geom name="tibia5" class="tibia"/>
            <geom name="foot5" class="foot"/>
            <site name="foot5" class="foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="hip0" joint="hip0" class="hip"/>
    <position name="knee0" joint="knee0" class="lift"/>
    <position name="ankle0" joint="ankle0" class="lift"/>
    <position name="hip1" joint="hip1" class="hip"/>
    <position name="knee1" joint="knee1" class="lift"/>
    <position name="ankle1" joint="ankle1" class="lift"/>
    <position name="hip2" joint="hip2" class="hip"/>
    <position name="knee2" joint="knee2" class="lift"/>
    <position name="ankle2" joint="ankle2" class="lift"/>
    <position name="hip3" joint="hip3" class="hip"/>
    <position name="knee3" joint="knee3" class="lift"/>
    <position name="ankle3" joint="ankle3" class="lift"/>
    <position name="hip4" joint="hip4" class="hip"/>
    <position name="knee4" joint="knee4" class="lift"/>
    <position name="ankle4" joint="ankle4" class="lift"/>
    <position name="hip5" joint="hip5" class="hip"/>
    <position name="knee5" joint="knee5" class="lift"/>
    <position name="ankle5" joint="ankle5" class="lift"/>
  </actuator>
  <contact>
    <pair name="foot0" geom1="floor" geom2="foot0"/>
    <pair name="foot1" geom1="floor" geom2="foot1"/>
    <pair name="foot2" geom1="floor" geom2="foot2"/>
    <pair name="foot3" geom1="floor" geom2="foot3"/>
    <pair name="foot4" geom1="floor" geom2="foot4"/>
    <pair name="foot5" geom1="floor" geom2="foot5"/>
    <pair name="torso" geom1="floor" geom2="torso"/>
  </contact>
  <sensor>
    <framepos name="foot0" objtype="site" objname="foot0"/>
    <framepos name="foot1" objtype="site" objname="foot1"/>
    <framepos name="foot2" objtype="site" objname="foot2"/>
    <framepos name="foot3" objtype="site" objname="foot3"/>
    <framepos name="foot4" objtype="site" objname="foot4"/>
    <framepos name="foot5" objtype="site" objname="foot5"/>
  </sensor>
</mujoco>
