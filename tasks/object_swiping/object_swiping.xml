<!--
  Object-swiping scene (CGP-Flows paper, section 5.2; see /work/shared/TASKS.md "Object-swiping").

  Units: metres, kilograms, seconds.  Origin on the floor below the table centre, +z up; the
  table top is the plane z = 0.19, seen from above with +x right and +y up.

  * Table: a cylinder of radius 20 cm and height 19 cm standing on the floor.
  * Five objects: cylinders of radius 3 cm, height 1.5 cm, 50 g, on free joints, resting on the
    table 15 cm from the centre at 90 + 72 k degrees (k = 0..4, counter-clockwise from +x, so
    object 0 is at (0, 15) cm).  simulate.py sets their positions at the start of every step;
    the positions written here are the initial layout.
  * Pusher: a disc of radius 6 cm, 4 cm tall, 2 kg, standing in for the paper's robot arm.  It
    floats 1 mm above the table top (bottom face at z = 0.191) on two slide joints (x, y) driven
    by position actuators (kp = 2e4 N/m, kv = 400 N s/m: critically damped at 2 kg, 10 ms
    time constant), so its joint positions are the (x, y) of its centre in metres.
  * Collision filtering: table and floor have contype = conaffinity = 1, the pusher 2, the
    objects 3; so the pusher touches only the objects, and objects touch everything.
  * Contacts: friction 0.3, elliptic cones, solref "0.004 1" (stiff, critically damped).
  Timestep 1 ms, implicitfast integrator.
-->
<mujoco model="object_swiping">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic"/>

  <default>
    <geom friction="0.3" solref="0.004 1" contype="1" conaffinity="1" condim="3"/>
    <default class="object">
      <geom type="cylinder" size="0.03 0.0075" mass="0.05" contype="3" conaffinity="3"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 1.2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.05" rgba="0.8 0.8 0.8 1"/>
    <geom name="table" type="cylinder" pos="0 0 0.095" size="0.20 0.095" rgba="0.55 0.4 0.3 1"/>

    <body name="pusher" pos="0 0 0.211">
      <joint name="pusher_x" type="slide" axis="1 0 0"/>
      <joint name="pusher_y" type="slide" axis="0 1 0"/>
      <geom name="pusher" type="cylinder" size="0.06 0.02" mass="2"
            contype="2" conaffinity="2" rgba="0.2 0.2 0.25 1"/>
    </body>

    <body name="object0" pos="0 0.15 0.1975">
      <freejoint name="object0"/>
      <geom name="object0" class="object" rgba="0.85 0.2 0.2 1"/>
    </body>
    <body name="object1" pos="-0.1426585 0.0463525 0.1975">
      <freejoint name="object1"/>
      <geom name="object1" class="object" rgba="0.2 0.6 0.2 1"/>
    </body>
    <body name="object2" pos="-0.0881678 -0.1213525 0.1975">
      <freejoint name="object2"/>
      <geom name="object2" class="object" rgba="0.2 0.35 0.85 1"/>
    </body>
    <body name="object3" pos="0.0881678 -0.1213525 0.1975">
      <freejoint name="object3"/>
      <geom name="object3" class="object" rgba="0.9 0.6 0.1 1"/>
    </body>
    <body name="object4" pos="0.1426585 0.0463525 0.1975">
      <freejoint name="object4"/>
      <geom name="object4" class="object" rgba="0.6 0.25 0.7 1"/>
    </body>
  </worldbody>

  <actuator>
    <position name="pusher_x" joint="pusher_x" kp="20000" kv="400" ctrlrange="-0.25 0.25"/>
    <position name="pusher_y" joint="pusher_y" kp="20000" kv="400" ctrlrange="-0.25 0.25"/>
  </actuator>
</mujoco>
