"""Geometry and MuJoCo scene of the object-grasping task (CGP-Flows paper, section 6).

Public units: **cm** for lengths and **degrees** for angles; MuJoCo works in metres and radians.
World frame: the table is the plane z = 0, the chair's centre stands at the origin, +z is up.

The chair-like object (one rigid body on a free joint, 60 g)
------------------------------------------------------------
* height 12 cm; a round **seat** of radius 4 cm ("upper radius"), 1.5 cm thick (z in [10.5, 12]);
* four square **legs** 0.7 cm x 0.7 cm under the seat, splayed outwards: the leg axes run from
  radius 3.65 cm under the seat (outer faces flush with the seat's rim) to radius 5 cm on the
  table ("lower radius"), 7.3 deg off vertical.  Leg ``k`` (k = 0..3) points at the azimuth
  ``chair_rot + 45 + 90 k`` deg, so at ``chair_rot = 0`` the legs stand on the diagonals and the
  chair's front faces +x.  The legs' side faces are radial/tangential.

The obstacle
------------
A cylinder of radius 2 cm and height 10 cm whose axis is ``OBSTACLE_DISTANCE_CM`` = 14 cm from the
chair's centre, at the azimuth ``obstacle_rot`` (deg, world frame) -- the paper's "fixed distance".
It is a kinematic (mocap) body.

The gripper
-----------
A parallel two-finger gripper pointing straight down, yaw = rotation of the hand about +z.  The
hand is a free body welded (stiff ``weld`` equality) to a kinematic mocap target that the grasp
moves: a mocap body itself has no velocity, so friction could not lift anything with it.  The **closing axis** is the hand's x axis ``(cos yaw, sin yaw)``.

* fingers: boxes 0.6 cm thick (along the closing axis), 1.0 cm deep, 12 cm long, on slide joints;
  open, their inner faces are 2.6 cm apart (1.3 cm either side of the grasp point); the lowest 3 cm
  of each finger is a high-friction **pad**; fingertips are 1.5 cm below the grasp point;
* palm: a box 4.4 cm x 2.0 cm x 2.0 cm whose underside is 10.5 cm above the grasp point;
* the grasp point (the action's x, y, z) is the centre between the two pads.

The fingers cannot close radially onto a leg: the inner finger would have to pass through the
seat.  They must close tangentially, so the grasp yaw of leg ``k`` is its azimuth + 90 deg (modulo
180, the gripper is symmetric).  The **wrist** turns the hand only within ``+-YAW_LIMIT_DEG`` =
67.5 deg (see ``expert.py`` for why this limit is part of the task).
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np

__all__ = [
    "SEAT_RADIUS_CM",
    "SEAT_THICKNESS_CM",
    "CHAIR_HEIGHT_CM",
    "LEG_WIDTH_CM",
    "LEG_TOP_RADIUS_CM",
    "LEG_FOOT_RADIUS_CM",
    "LEG_TOP_Z_CM",
    "LEG_AZIMUTH_OFFSET_DEG",
    "N_LEGS",
    "CHAIR_MASS_KG",
    "OBSTACLE_RADIUS_CM",
    "OBSTACLE_HEIGHT_CM",
    "OBSTACLE_DISTANCE_CM",
    "FINGER_THICKNESS_CM",
    "FINGER_DEPTH_CM",
    "FINGER_LENGTH_CM",
    "PAD_HEIGHT_CM",
    "OPEN_HALF_GAP_CM",
    "TIP_BELOW_GRASP_CM",
    "PALM_HALF_SIZE_CM",
    "YAW_LIMIT_DEG",
    "CHAIR_ROT_RANGE_DEG",
    "OBSTACLE_ROT_RANGE_DEG",
    "leg_axis_radius",
    "leg_azimuths",
    "obstacle_xy",
    "wrap180",
    "scene_xml",
    "load_model",
]

# ----------------------------------------------------------------------------- geometry (cm)
SEAT_RADIUS_CM = 4.0
SEAT_THICKNESS_CM = 1.5
CHAIR_HEIGHT_CM = 12.0
LEG_WIDTH_CM = 0.7
LEG_TOP_Z_CM = CHAIR_HEIGHT_CM - SEAT_THICKNESS_CM  # 10.5: the legs end under the seat
LEG_TOP_RADIUS_CM = SEAT_RADIUS_CM - LEG_WIDTH_CM / 2  # 3.65: outer faces flush with the rim
LEG_FOOT_RADIUS_CM = 5.0
LEG_AZIMUTH_OFFSET_DEG = 45.0
N_LEGS = 4
SEAT_MASS_KG = 0.04
LEG_MASS_KG = 0.005
CHAIR_MASS_KG = SEAT_MASS_KG + N_LEGS * LEG_MASS_KG

OBSTACLE_RADIUS_CM = 2.0
OBSTACLE_HEIGHT_CM = 10.0
OBSTACLE_DISTANCE_CM = 14.0

FINGER_THICKNESS_CM = 0.6
FINGER_DEPTH_CM = 1.0
FINGER_LENGTH_CM = 12.0
PAD_HEIGHT_CM = 3.0
OPEN_HALF_GAP_CM = 1.3
TIP_BELOW_GRASP_CM = PAD_HEIGHT_CM / 2
PALM_HALF_SIZE_CM = (2.2, 1.0, 1.0)
FINGER_MASS_KG = 0.02

YAW_LIMIT_DEG = 67.5
CHAIR_ROT_RANGE_DEG = (-45.0, 45.0)
OBSTACLE_ROT_RANGE_DEG = (-180.0, 180.0)

_M = 0.01  # metres per cm


def wrap180(angle_deg):
    """Angle(s) in degrees wrapped to [-180, 180)."""
    return (np.asarray(angle_deg, dtype=np.float64) + 180.0) % 360.0 - 180.0


def leg_axis_radius(z_cm):
    """Distance (cm) of a leg's axis from the chair's vertical axis at height ``z_cm``."""
    z = np.asarray(z_cm, dtype=np.float64)
    t = z / LEG_TOP_Z_CM
    return LEG_FOOT_RADIUS_CM + (LEG_TOP_RADIUS_CM - LEG_FOOT_RADIUS_CM) * t


def leg_azimuths(chair_rot_deg) -> np.ndarray:
    """World azimuths (deg, in [-180, 180)) of the four legs, ``[..., 4]``."""
    c = np.asarray(chair_rot_deg, dtype=np.float64)[..., None]
    return wrap180(c + LEG_AZIMUTH_OFFSET_DEG + 90.0 * np.arange(N_LEGS))


def obstacle_xy(obstacle_rot_deg) -> np.ndarray:
    """Obstacle axis position (cm) for the obstacle rotation(s), ``[..., 2]``."""
    a = np.deg2rad(np.asarray(obstacle_rot_deg, dtype=np.float64))
    return OBSTACLE_DISTANCE_CM * np.stack([np.cos(a), np.sin(a)], axis=-1)


def _leg_tilt() -> float:
    return math.atan2(LEG_FOOT_RADIUS_CM - LEG_TOP_RADIUS_CM, LEG_TOP_Z_CM)


def chair_base_lift_cm() -> float:
    """Height of the chair body's origin above the table when it stands on it (the tilted legs'
    lowest edges touch z = 0)."""
    return 0.5 * LEG_WIDTH_CM * math.sin(_leg_tilt())


def _leg_quat(az: float, tilt: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of R_z(az) R_y(-tilt): box z along the leg, tilted inwards going up."""
    qz = (math.cos(az / 2), 0.0, 0.0, math.sin(az / 2))
    qy = (math.cos(-tilt / 2), 0.0, math.sin(-tilt / 2), 0.0)
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qy
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def _f(*v) -> str:
    return " ".join(f"{x:.10g}" for x in v)


def scene_xml() -> str:
    """The MJCF text of the scene (metres), generated from the constants of this module."""
    tilt = _leg_tilt()
    leg_len = math.hypot(LEG_FOOT_RADIUS_CM - LEG_TOP_RADIUS_CM, LEG_TOP_Z_CM)
    legs = []
    for k in range(N_LEGS):
        az = math.radians(LEG_AZIMUTH_OFFSET_DEG + 90.0 * k)
        rm = 0.5 * (LEG_TOP_RADIUS_CM + LEG_FOOT_RADIUS_CM)
        cx, cy, cz = rm * math.cos(az), rm * math.sin(az), 0.5 * LEG_TOP_Z_CM
        # box local x: radial, y: tangential, z: along the leg; tilted outwards about local y
        legs.append(
            f'      <geom name="leg{k}" class="chair" type="box" mass="{LEG_MASS_KG}" '
            f'pos="{_f(cx * _M, cy * _M, cz * _M)}" '
            f'quat="{_f(*_leg_quat(az, tilt))}" '
            f'size="{_f(LEG_WIDTH_CM / 2 * _M, LEG_WIDTH_CM / 2 * _M, leg_len / 2 * _M)}"/>'
        )
    fx = OPEN_HALF_GAP_CM + FINGER_THICKNESS_CM / 2
    shank_len = FINGER_LENGTH_CM - PAD_HEIGHT_CM
    pad_z = -TIP_BELOW_GRASP_CM + PAD_HEIGHT_CM / 2  # = 0: the pads are centred on the grasp point
    shank_z = -TIP_BELOW_GRASP_CM + PAD_HEIGHT_CM + shank_len / 2
    palm_z = -TIP_BELOW_GRASP_CM + FINGER_LENGTH_CM + PALM_HALF_SIZE_CM[2]
    ft, fd = FINGER_THICKNESS_CM / 2 * _M, FINGER_DEPTH_CM / 2 * _M
    fingers = []
    for side, sign in (("r", 1.0), ("l", -1.0)):
        fingers.append(
            f"""      <body name="finger_{side}" pos="{_f(sign * fx * _M, 0, 0)}" gravcomp="1">
        <joint name="finger_{side}" type="slide" axis="{_f(-sign, 0, 0)}" range="0 {OPEN_HALF_GAP_CM * _M:.10g}"
               damping="12" armature="0.001"/>
        <geom name="pad_{side}" class="pad" type="box" mass="{FINGER_MASS_KG / 2}"
              pos="0 0 {pad_z * _M:.10g}" size="{_f(ft, fd, PAD_HEIGHT_CM / 2 * _M)}"/>
        <geom name="shank_{side}" class="gripper" type="box" mass="{FINGER_MASS_KG / 2}"
              pos="0 0 {shank_z * _M:.10g}" size="{_f(ft, fd, shank_len / 2 * _M)}"/>
      </body>"""
        )
    lift = chair_base_lift_cm()
    return f"""<!--
  Object-grasping scene (CGP-Flows paper, section 6), generated by tasks/grasping/scene.py.
  Units: metres, kilograms, seconds.  See the module docstring for the geometry.
-->
<mujoco model="grasping">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>
  <size memory="4M"/>
  <default>
    <geom contype="1" conaffinity="1" condim="3" friction="0.8 0.005 0.0001"/>
    <default class="chair">
      <geom rgba="0.65 0.45 0.25 1" friction="1.0 0.005 0.0001"/>
    </default>
    <default class="gripper">
      <geom rgba="0.3 0.3 0.35 1"/>
    </default>
    <default class="pad">
      <geom rgba="0.15 0.15 0.2 1" condim="4" friction="1.2 0.01 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <geom name="table" type="plane" size="0.4 0.4 0.01" rgba="0.85 0.85 0.8 1" friction="0.6 0.005 0.0001"/>
    <body name="chair" pos="0 0 {lift * _M:.10g}">
      <freejoint name="chair"/>
      <geom name="seat" class="chair" type="cylinder" mass="{SEAT_MASS_KG}"
            pos="0 0 {(CHAIR_HEIGHT_CM - SEAT_THICKNESS_CM / 2) * _M:.10g}"
            size="{_f(SEAT_RADIUS_CM * _M, SEAT_THICKNESS_CM / 2 * _M)}"/>
{chr(10).join(legs)}
    </body>
    <body name="obstacle" mocap="true" pos="{OBSTACLE_DISTANCE_CM * _M:.10g} 0 {OBSTACLE_HEIGHT_CM / 2 * _M:.10g}">
      <geom name="obstacle" type="cylinder" size="{_f(OBSTACLE_RADIUS_CM * _M, OBSTACLE_HEIGHT_CM / 2 * _M)}"
            rgba="0.2 0.2 0.2 1"/>
    </body>
    <body name="hand_target" mocap="true" pos="0.3 0 0.3">
      <site name="hand_target" size="0.002" rgba="1 0 0 0.3"/>
    </body>
    <body name="hand" pos="0.3 0 0.3" gravcomp="1">
      <freejoint name="hand"/>
      <geom name="palm" class="gripper" type="box" pos="0 0 {palm_z * _M:.10g}"
            size="{_f(*(s * _M for s in PALM_HALF_SIZE_CM))}"/>
{chr(10).join(fingers)}
    </body>
  </worldbody>
  <equality>
    <weld name="hand" body1="hand" body2="hand_target" relpose="0 0 0 1 0 0 0" solref="0.004 1"/>
  </equality>
  <actuator>
    <position name="finger_r" joint="finger_r" kp="2000" forcerange="-10 10" ctrlrange="0 0.013"/>
    <position name="finger_l" joint="finger_l" kp="2000" forcerange="-10 10" ctrlrange="0 0.013"/>
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=1)
def load_model() -> mujoco.MjModel:
    """Compile the scene once per process and return the (shared, read-only) model."""
    return mujoco.MjModel.from_xml_string(scene_xml())


if __name__ == "__main__":  # pragma: no cover
    print(scene_xml())
