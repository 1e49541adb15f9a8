"""Execute grasps in the MuJoCo grasping scene and decide success.

Public units: **cm** and **degrees**.  A *state* is ``(chair_rot, obstacle_rot)`` in degrees
(world azimuths about +z through the chair's centre); an *action* is ``(x, y, z, yaw)``: the grasp
point (centre between the two finger pads) in cm relative to the chair's centre on the table
(z = height above the table), and the wrist yaw in degrees (the closing axis is
``(cos yaw, sin yaw)``).

One grasp, in order (the first failure ends it; ``reason`` says which):

1. **wrist limit** -- ``|yaw| <= YAW_LIMIT_DEG`` (67.5 deg), else ``"yaw_limit"``.
2. **approach** -- the open gripper comes down vertically *outside* the chair, ``APPROACH_CM``
   (15 cm) from the grasp point along the horizontal axis perpendicular to the closing axis, on
   the side away from the chair's centre, from a safe height (grasp point 16 cm above the table:
   fingertips above the chair and the obstacle) to the grasp height, and then slides horizontally
   onto the grasp point, so a leg enters between the open fingers.  The path is swept in steps of
   ``SWEEP_STEP_CM`` (2 mm, thinner than every part) with MuJoCo's collision detection; the
   first gripper contact with the obstacle, the chair or the table gives
   ``"collision_obstacle"``, ``"collision_chair"`` or ``"collision_table"``.  (The gripper is
   kinematic here: touching anything is a failure, it does not push.)
3. **close** -- physics from here on (1 ms steps): the fingers close (position actuators, grip
   force limited to 10 N) for 0.25 s.  The grasp holds a leg when *both pads* touch the *same leg*;
   otherwise ``"no_leg_enclosed"`` (closing on nothing, on the seat, or with one pad only).
4. **lift** -- the hand rises ``LIFT_CM`` (6 cm) in 0.4 s and holds 0.2 s.  Success when the
   chair has risen by at least ``MIN_RISE_CM`` (3 cm) and both pads still hold the same leg;
   otherwise ``"dropped"``.

``leg`` is the index (0..3, leg ``k`` at azimuth ``chair_rot + 45 + 90 k``) of the leg between
the pads after closing, or -1.

Around the expert's grasp these rules give a tolerance in each coordinate: tangentially a finger
lands on the leg beyond it; radially the fingers hit the seat (inwards) or the pads hold only the
leg's edge and the chair twists out (outwards); in height the fingertips meet the table (lower)
or the pads reach past the leg's outer part or above it (higher); in yaw the light chair twists
into the pads until a finger hits the seat or the leg (the measured tolerances are in
``docs/results/grasping.md``).

Everything is deterministic (MuJoCo on one thread; a fresh ``MjData`` state per grasp), so the
same (state, action) always gives the same result.  :func:`evaluate_grasps` is a plain loop over
:func:`simulate_grasp`; a grasp that reaches the lift takes 850 physics steps, one that fails on
the approach none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .scene import (
    CHAIR_ROT_RANGE_DEG,
    OBSTACLE_HEIGHT_CM,
    OBSTACLE_ROT_RANGE_DEG,
    OPEN_HALF_GAP_CM,
    YAW_LIMIT_DEG,
    chair_base_lift_cm,
    load_model,
    obstacle_xy,
)

__all__ = [
    "REASONS",
    "APPROACH_CM",
    "SAFE_Z_CM",
    "SWEEP_STEP_CM",
    "LIFT_CM",
    "MIN_RISE_CM",
    "GraspResult",
    "GraspBatchResult",
    "simulate_grasp",
    "evaluate_grasps",
    "check_state",
    "check_action",
]

REASONS = (
    "success",
    "approach_clear",
    "yaw_limit",
    "collision_obstacle",
    "collision_chair",
    "collision_table",
    "no_leg_enclosed",
    "dropped",
)

APPROACH_CM = 15.0
SAFE_Z_CM = 16.0
SWEEP_STEP_CM = 0.2
LIFT_CM = 6.0
MIN_RISE_CM = 3.0
CLOSE_S = 0.25
LIFT_S = 0.4
HOLD_S = 0.2

_M = 0.01


@dataclass(frozen=True)
class GraspResult:
    """Outcome of one grasp (see the module docstring)."""

    success: bool
    reason: str
    leg: int
    rise_cm: float
    state: tuple[float, float]
    action: tuple[float, float, float, float]


@dataclass
class GraspBatchResult:
    """Outcomes of ``n`` grasps as arrays of length ``n``."""

    success: np.ndarray
    reason: np.ndarray
    leg: np.ndarray
    rise_cm: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    cpu_s: float = field(default=float("nan"))

    def __len__(self) -> int:
        return len(self.success)

    def __getitem__(self, i: int) -> GraspResult:
        return GraspResult(
            success=bool(self.success[i]),
            reason=str(self.reason[i]),
            leg=int(self.leg[i]),
            rise_cm=float(self.rise_cm[i]),
            state=tuple(float(v) for v in self.states[i]),
            action=tuple(float(v) for v in self.actions[i]),
        )

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success)) if len(self) else float("nan")

    def reason_counts(self) -> dict[str, int]:
        return {r: int(np.sum(self.reason == r)) for r in REASONS if np.any(self.reason == r)}


def _as_2d(name: str, value, width: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers, got {value!r}") from None
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name} must have shape [{width}] or [n, {width}], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def check_state(state) -> np.ndarray:
    """Validate states ``[2]`` or ``[n, 2]`` (degrees) and return them as ``[n, 2]`` float64.

    The chair rotation must lie in [-45, 45] deg and the obstacle rotation in [-180, 180] deg.
    """
    s = _as_2d("state", state, 2)
    lo, hi = CHAIR_ROT_RANGE_DEG
    if np.any((s[:, 0] < lo) | (s[:, 0] > hi)):
        raise ValueError(f"state: chair rotation must lie in [{lo}, {hi}] deg, got {s[:, 0]}")
    lo, hi = OBSTACLE_ROT_RANGE_DEG
    if np.any((s[:, 1] < lo) | (s[:, 1] > hi)):
        raise ValueError(f"state: obstacle rotation must lie in [{lo}, {hi}] deg, got {s[:, 1]}")
    return s


def check_action(action) -> np.ndarray:
    """Validate actions ``[4]`` or ``[n, 4]`` (cm, cm, cm, deg); returns ``[n, 4]`` float64."""
    return _as_2d("action", action, 4)


class _Sim:
    """One model + data with the ids the grasp needs."""

    def __init__(self):
        m = load_model()
        self.m = m
        self.d = mujoco.MjData(m)
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self.pads = (gid("pad_r"), gid("pad_l"))
        self.gripper = {gid(n) for n in ("palm", "pad_r", "pad_l", "shank_r", "shank_l")}
        self.legs = [gid(f"leg{k}") for k in range(4)]
        self.chair = set(self.legs) | {gid("seat")}
        self.obstacle = gid("obstacle")
        self.table = gid("table")
        self.hand_mocap = m.body_mocapid[m.body("hand_target").id]
        self.hand_qadr = m.jnt_qposadr[m.joint("hand").id]
        self.obst_mocap = m.body_mocapid[m.body("obstacle").id]
        self.chair_qadr = m.jnt_qposadr[m.joint("chair").id]
        self.finger_qadr = [m.jnt_qposadr[m.joint(n).id] for n in ("finger_r", "finger_l")]
        self.dt = float(m.opt.timestep)

    def reset(self, chair_rot: float, obstacle_rot: float) -> None:
        m, d = self.m, self.d
        mujoco.mj_resetData(m, d)
        a = math.radians(chair_rot)
        q = self.chair_qadr
        d.qpos[q : q + 3] = (0.0, 0.0, chair_base_lift_cm() * _M)
        d.qpos[q + 3 : q + 7] = (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))
        ox, oy = obstacle_xy(obstacle_rot)
        d.mocap_pos[self.obst_mocap] = (ox * _M, oy * _M, OBSTACLE_HEIGHT_CM / 2 * _M)
        d.mocap_quat[self.obst_mocap] = (1.0, 0.0, 0.0, 0.0)

    def set_hand(self, pos_cm, yaw_deg: float, *, teleport: bool = True) -> None:
        """Move the hand's mocap target; with ``teleport`` also put the hand itself there."""
        y = math.radians(yaw_deg)
        pos = np.asarray(pos_cm, dtype=np.float64) * _M
        quat = (math.cos(y / 2), 0.0, 0.0, math.sin(y / 2))
        self.d.mocap_pos[self.hand_mocap] = pos
        self.d.mocap_quat[self.hand_mocap] = quat
        if teleport:
            q = self.hand_qadr
            self.d.qpos[q : q + 3] = pos
            self.d.qpos[q + 3 : q + 7] = quat

    def first_collision(self) -> str | None:
        """Collision of the (kinematic) gripper in the current configuration, or None."""
        m, d = self.m, self.d
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        if d.ncon == 0:
            return None
        found = None
        for g1, g2 in d.contact.geom[: d.ncon]:
            if g1 in self.gripper and g2 not in self.gripper:
                other = g2
            elif g2 in self.gripper and g1 not in self.gripper:
                other = g1
            else:
                continue
            if other == self.obstacle:
                return "collision_obstacle"
            if other in self.chair:
                found = "collision_chair"
            elif other == self.table and found is None:
                found = "collision_table"
        return found

    def held_leg(self) -> int:
        """Index of the leg both pads touch (from the last ``mj_step``'s contacts), else -1."""
        d = self.d
        touched = ([], [])
        for g1, g2 in d.contact.geom[: d.ncon]:
            for side, pad in enumerate(self.pads):
                if g1 == pad and g2 in self.legs:
                    touched[side].append(g2)
                elif g2 == pad and g1 in self.legs:
                    touched[side].append(g1)
        common = set(touched[0]) & set(touched[1])
        if not common:
            return -1
        return self.legs.index(min(common))

    def chair_on_table(self) -> bool:
        """Whether the chair touches the table (from the last ``mj_step``'s contacts)."""
        for g1, g2 in self.d.contact.geom[: self.d.ncon]:
            if (g1 == self.table and g2 in self.chair) or (g2 == self.table and g1 in self.chair):
                return True
        return False

    def chair_z_cm(self) -> float:
        return float(self.d.qpos[self.chair_qadr + 2]) / _M


_SIM: _Sim | None = None


def _sim() -> _Sim:
    global _SIM
    if _SIM is None:
        _SIM = _Sim()
    return _SIM


def _segment(p0: np.ndarray, p1: np.ndarray, step: float):
    n = max(1, int(math.ceil(np.linalg.norm(p1 - p0) / step)))
    for i in range(n + 1):
        yield p0 + (p1 - p0) * (i / n)


def approach_path(action) -> np.ndarray:
    """Corner points ``[3, 3]`` (cm) of the approach: above the pre-grasp, pre-grasp, grasp."""
    x, y, z, yaw = (float(v) for v in np.asarray(action, dtype=np.float64).reshape(4))
    t = math.radians(yaw)
    n = np.array([-math.sin(t), math.cos(t)])
    if n @ np.array([x, y]) < 0:
        n = -n
    pre = np.array([x, y]) + APPROACH_CM * n
    return np.array([[pre[0], pre[1], max(z, SAFE_Z_CM)], [pre[0], pre[1], z], [x, y, z]])


def simulate_grasp(state, action, *, lift: bool = True) -> GraspResult:
    """Execute one grasp (see the module docstring) and return its :class:`GraspResult`.

    :param state: ``(chair_rot, obstacle_rot)`` in degrees.
    :param action: ``(x, y, z, yaw)``: grasp point in cm relative to the chair's centre on the
        table, wrist yaw in degrees.
    :param lift: also close and lift (default); ``False`` stops after the approach and reports
        ``success=True`` with reason ``"approach_clear"`` for a collision-free approach (no
        physics, ``leg`` = -1).
    """
    s = check_state(state)
    a = check_action(action)
    if s.shape[0] != 1 or a.shape[0] != 1:
        raise ValueError("simulate_grasp takes one state and one action; use evaluate_grasps")
    return _grasp(s[0], a[0], lift)


def _grasp(s: np.ndarray, a: np.ndarray, lift: bool) -> GraspResult:
    st = (float(s[0]), float(s[1]))
    ac = tuple(float(v) for v in a)

    def result(reason: str, leg: int = -1, rise: float = 0.0) -> GraspResult:
        return GraspResult(reason == "success", reason, leg, rise, st, ac)

    if abs(ac[3]) > YAW_LIMIT_DEG + 1e-9:
        return result("yaw_limit")
    sim = _sim()
    sim.reset(*st)
    path = approach_path(ac)
    for p0, p1 in ((path[0], path[1]), (path[1], path[2])):
        for p in _segment(p0, p1, SWEEP_STEP_CM):
            sim.set_hand(p, ac[3])
            hit = sim.first_collision()
            if hit is not None:
                return result(hit)
    if not lift:
        return GraspResult(True, "approach_clear", -1, 0.0, st, ac)

    m, d = sim.m, sim.d
    sim.reset(*st)
    sim.set_hand(path[2], ac[3])
    mujoco.mj_forward(m, d)
    z0 = sim.chair_z_cm()
    closed = OPEN_HALF_GAP_CM * _M
    n_close = int(round(CLOSE_S / sim.dt))
    ramp = max(1, int(0.6 * n_close))
    for i in range(n_close):
        d.ctrl[:] = closed * min(1.0, (i + 1) / ramp)
        mujoco.mj_step(m, d)
    leg = sim.held_leg()
    if leg < 0:
        return result("no_leg_enclosed")
    n_lift = int(round(LIFT_S / sim.dt))
    n_hold = int(round(HOLD_S / sim.dt))
    start = path[2].copy()
    for i in range(n_lift + n_hold):
        up = LIFT_CM * min(1.0, (i + 1) / n_lift)
        sim.set_hand(start + np.array([0.0, 0.0, up]), ac[3], teleport=False)
        mujoco.mj_step(m, d)
    rise = sim.chair_z_cm() - z0
    if rise >= MIN_RISE_CM and sim.held_leg() == leg and not sim.chair_on_table():
        return result("success", leg, rise)
    return result("dropped", leg, rise)


def evaluate_grasps(states, actions, *, lift: bool = True) -> GraspBatchResult:
    """Execute many grasps: ``states [n, 2]`` (or one ``[2]`` for all) and ``actions [n, 4]``.

    A loop over :func:`simulate_grasp`; ``cpu_s`` in the result is the CPU time it took.
    """
    import time

    s = check_state(states)
    a = check_action(actions)
    if s.shape[0] == 1 and a.shape[0] > 1:
        s = np.repeat(s, a.shape[0], axis=0)
    if s.shape[0] != a.shape[0]:
        raise ValueError(
            f"states and actions must have the same length, got {s.shape[0]} and {a.shape[0]}"
        )
    n = a.shape[0]
    success = np.zeros(n, dtype=bool)
    reason = np.empty(n, dtype="<U18")
    leg = np.full(n, -1, dtype=np.int64)
    rise = np.zeros(n)
    t0 = time.process_time()
    for i in range(n):
        r = _grasp(s[i], a[i], lift)
        success[i], reason[i], leg[i], rise[i] = r.success, r.reason, r.leg, r.rise_cm
    return GraspBatchResult(success, reason, leg, rise, s, a, time.process_time() - t0)
