<!--
  F450-class quadrotor (Pixhawk flight controller), X configuration.

  Frames: world ENU (z up); body FLU (x forward, y left, z up).
  Rotors: 1 front-right (CCW seen from above), 2 rear-left (CCW),
          3 front-left (CW), 4 rear-right (CW) -- the PX4 "Quad X" numbering.

  Parameters (published sources):
  * Mass 1.4 kg, inertia diag(0.0211, 0.0219, 0.0366) kg m^2, arm (centre to
    rotor) 0.225 m, thrust coefficient c_T = 1.105e-5 N/(rad/s)^2, torque
    coefficient c_M = 1.779e-7 N m/(rad/s)^2, motor time constant 0.02 s,
    throttle->speed 1148*u - 141.4 rad/s (so omega_max = 1006.6 rad/s):
    the F450 model of Quan Quan, "Introduction to Multicopter Design and
    Control", Springer 2017, ch. 6 (the RflySim F450 parameter set).
  * Thrust limit per rotor: c_T * omega_max^2 = 11.2 N.
  * Reaction torque per newton of thrust: c_M / c_T = 0.0161 m.

  Each actuator is a first-order lag on thrust (dyntype filterexact, tau =
  0.02 s); its activation is the rotor's thrust in newtons, its control the
  commanded thrust.  The transmission is the rotor site: gear[2] = 1 pushes
  along the site's +z (body up), gear[5] = +-c_M/c_T is the reaction torque
  (a CCW rotor, seen from above, pushes the airframe CW: negative yaw torque).

  Ground contact is not computed by MuJoCo (all geoms have contype=0): the
  harness applies a compliant landing-gear force (harness/vehicle.py) so that
  flight steps carry no constraint solve.
-->
<mujoco model="f450_quadrotor">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 -9.81" density="0" viscosity="0"
          integrator="Euler">
    <flag contact="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <general dyntype="filterexact" dynprm="0.02" gaintype="fixed" gainprm="1"
             biastype="none" ctrllimited="true" ctrlrange="0 11.1967"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.6 0.6 0.6 1"/>
    <body name="quad" pos="0 0 0.1">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="1.4" diaginertia="0.0211 0.0219 0.0366"/>
      <geom name="plate" type="box" size="0.07 0.07 0.02" rgba="0.2 0.2 0.2 1"/>
      <geom name="arm13" type="capsule" fromto="-0.159 -0.159 0  0.159 0.159 0" size="0.012" rgba="0.8 0.1 0.1 1"/>
      <geom name="arm24" type="capsule" fromto="-0.159 0.159 0  0.159 -0.159 0" size="0.012" rgba="0.9 0.9 0.9 1"/>
      <site name="rotor1" pos=" 0.1591 -0.1591 0.03" size="0.127 0.005" type="cylinder"/>
      <site name="rotor2" pos="-0.1591  0.1591 0.03" size="0.127 0.005" type="cylinder"/>
      <site name="rotor3" pos=" 0.1591  0.1591 0.03" size="0.127 0.005" type="cylinder"/>
      <site name="rotor4" pos="-0.1591 -0.1591 0.03" size="0.127 0.005" type="cylinder"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <site name="sonar" pos="0 0 -0.04" size="0.01"/>
      <site name="camera" pos="0 0 -0.04" size="0.01"/>
      <!-- F450 landing-gear feet (contact points of the compliant gear model). -->
      <site name="gear1" pos=" 0.12 -0.12 -0.10" size="0.01"/>
      <site name="gear2" pos="-0.12  0.12 -0.10" size="0.01"/>
      <site name="gear3" pos=" 0.12  0.12 -0.10" size="0.01"/>
      <site name="gear4" pos="-0.12 -0.12 -0.10" size="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <general name="thrust1" site="rotor1" gear="0 0 1 0 0 -0.0160995"/>
    <general name="thrust2" site="rotor2" gear="0 0 1 0 0 -0.0160995"/>
    <general name="thrust3" site="rotor3" gear="0 0 1 0 0  0.0160995"/>
    <general name="thrust4" site="rotor4" gear="0 0 1 0 0  0.0160995"/>
  </actuator>
</mujoco>
