<!--
  Ball-shooting arena (CGP-Flows paper, section 5.1; see /work/shared/TASKS.md "Ball-shooting").

  Units: metres, kilograms, seconds.  Origin at the arena centre, the table is the z = 0 plane seen
  from above (+x right, +y towards the target).

  * Walled 50 cm x 50 cm arena: x, y in [-0.25, 0.25]; the inner wall faces are at +-0.25.
    Walls are frictionless (condim=1) and elastic: direct (stiffness, damping) solref
    "-200000 -30" with solimp "0.95 0.99 0.001" gives restitution ~0.90, penetration <= 3.2 mm.
  * Ball: radius 1.5 cm, 0.1 kg, on two slide joints (x, y) so it moves in the table plane only;
    viscous joint damping 0.18 N s/m stands in for rolling resistance (max travel ~83 cm at 1.5 m/s).
    Its body sits at the origin, so qpos = (x, y) of the ball centre in metres.
  * Obstacle: cylinder, radius 2 cm, at (0, -0.10); inelastic (solref "0.004 1", critically damped).
  * Target: 6 cm x 3 cm, centred at (0, 0.235), i.e. x in [-0.03, 0.03], y in [0.22, 0.25];
    visual only (no collision): success is decided from the ball centre in simulate.py.
  * Start line y = -0.20 (visual only).
  Timestep 1 ms, Euler integrator; no gravity needed (the ball has no z degree of freedom).
-->
<mujoco model="ball_shooting">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 0"/>

  <default>
    <geom contype="0" conaffinity="0" condim="1" friction="0 0 0"/>
    <default class="wall">
      <geom type="box" contype="1" conaffinity="1" condim="1"
            solref="-200000 -30" solimp="0.95 0.99 0.001" rgba="0.35 0.35 0.4 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <geom name="table" type="plane" size="0.27 0.27 0.01" rgba="0.85 0.85 0.8 1"/>

    <geom name="wall_right"  class="wall" pos=" 0.26 0 0.02" size="0.01 0.27 0.02"/>
    <geom name="wall_left"   class="wall" pos="-0.26 0 0.02" size="0.01 0.27 0.02"/>
    <geom name="wall_top"    class="wall" pos="0  0.26 0.02" size="0.27 0.01 0.02"/>
    <geom name="wall_bottom" class="wall" pos="0 -0.26 0.02" size="0.27 0.01 0.02"/>

    <geom name="obstacle" type="cylinder" pos="0 -0.10 0.02" size="0.02 0.02"
          contype="1" conaffinity="1" condim="1" solref="0.004 1" rgba="0.2 0.2 0.2 1"/>

    <geom name="target" type="box" pos="0 0.235 0.0005" size="0.03 0.015 0.0005" rgba="0.9 0.1 0.1 0.6"/>
    <geom name="start_line" type="box" pos="0 -0.20 0.0005" size="0.15 0.001 0.0005" rgba="0.1 0.1 0.9 0.6"/>

    <body name="ball" pos="0 0 0.015">
      <joint name="ball_x" type="slide" axis="1 0 0" damping="0.18"/>
      <joint name="ball_y" type="slide" axis="0 1 0" damping="0.18"/>
      <geom name="ball" type="sphere" size="0.015" mass="0.1"
            contype="1" conaffinity="1" condim="1" rgba="0.9 0.6 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
