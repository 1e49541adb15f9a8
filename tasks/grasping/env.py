"""Gymnasium environment of the object-grasping task: one grasp per episode.

* observation: ``(chair_rot, obstacle_rot)`` in **degrees**,
  ``Box([-45, -180], [45, 180], (2,), float32)`` (the chair is four-fold symmetric, so every
  rotation is one in [-45, 45));
* action: ``(x, y, z, yaw)``: grasp point in **cm** relative to the chair's centre on the table and
  wrist yaw in **degrees**, ``Box([-20, -20, 0, -67.5], [20, 20, 20, 67.5], (4,), float32)``
  (values outside are clipped; the yaw box is the wrist range);
* reward 1.0 if the grasp lifts the chair (see :mod:`cgp_gpytorch_tasks.grasping.simulate`), else 0.0;
* every ``step`` ends the episode (``terminated=True``, ``truncated=False``); ``info`` holds
  ``success``, ``reason`` (``"success"``, ``"collision_obstacle"``, ``"collision_chair"``,
  ``"collision_table"``, ``"no_leg_enclosed"``, ``"dropped"``), ``leg`` (index of the leg between
  the pads, -1 if none), ``rise_cm``, ``state``, ``action`` (the clipped one) and ``num_modes``
  (the expert's number of modes at this state).

``reset(seed=...)`` draws the state uniformly from the observation box with the env's
``np_random``; ``reset(options={"state": (chair_rot, obstacle_rot)})`` sets it.
``render_mode="rgb_array"`` draws a top view (pure numpy, no OpenGL): seat, legs, obstacle, the
expert's 10 cm exclusion circle and, after a step, the grasp (green: success, red: failure).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..checks import check_action, check_options
from .expert import EXCLUSION_RADIUS_CM, num_modes
from .scene import (
    CHAIR_ROT_RANGE_DEG,
    FINGER_DEPTH_CM,
    FINGER_THICKNESS_CM,
    LEG_WIDTH_CM,
    OBSTACLE_RADIUS_CM,
    OBSTACLE_ROT_RANGE_DEG,
    OPEN_HALF_GAP_CM,
    SEAT_RADIUS_CM,
    YAW_LIMIT_DEG,
    leg_axis_radius,
    leg_azimuths,
    obstacle_xy,
)
from .simulate import GraspResult, check_state, simulate_grasp

__all__ = ["GraspingEnv", "render_top_view", "ACTION_LOW", "ACTION_HIGH"]

ACTION_LOW = np.array([-20.0, -20.0, 0.0, -YAW_LIMIT_DEG], dtype=np.float32)
ACTION_HIGH = np.array([20.0, 20.0, 20.0, YAW_LIMIT_DEG], dtype=np.float32)


class GraspingEnv(gym.Env):
    """One-grasp object-grasping task (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        low = np.array([CHAIR_ROT_RANGE_DEG[0], OBSTACLE_ROT_RANGE_DEG[0]], dtype=np.float32)
        high = np.array([CHAIR_ROT_RANGE_DEG[1], OBSTACLE_ROT_RANGE_DEG[1]], dtype=np.float32)
        self.observation_space = spaces.Box(low=low, high=high, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(low=ACTION_LOW, high=ACTION_HIGH, shape=(4,),
                                       dtype=np.float32)
        self._state: np.ndarray | None = None
        self._done = True
        self._last: GraspResult | None = None

    def _obs(self) -> np.ndarray:
        return self._state.astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_options(options, ("state",))
        if options.get("state") is not None:
            try:
                st = check_state(options["state"])
            except ValueError as err:
                raise ValueError(f"options['state']: {err}") from None
            if st.shape[0] != 1:
                raise ValueError(f"options['state'] must be one state [2], got {st.shape}")
            st = st[0]
        else:
            lo, hi = self.observation_space.low, self.observation_space.high
            st = self.np_random.uniform(lo.astype(np.float64), hi.astype(np.float64))
        # the episode uses exactly the float32 values the agent observes
        self._state = np.asarray(st, dtype=np.float32).astype(np.float64)
        self._done = False
        self._last = None
        return self._obs(), {"state": tuple(float(v) for v in self._state),
                             "num_modes": int(num_modes(self._state)[0])}

    def step(self, action):
        if self._state is None or self._done:
            raise RuntimeError("call reset() before step(): each episode is a single grasp")
        a = check_action(action, 4, "4 numbers (x, y, z cm, yaw deg)")
        a = np.clip(a, ACTION_LOW.astype(np.float64), ACTION_HIGH.astype(np.float64))
        res = simulate_grasp(self._state, a)
        self._last = res
        self._done = True
        info = {
            "success": res.success,
            "reason": res.reason,
            "leg": res.leg,
            "rise_cm": res.rise_cm,
            "state": res.state,
            "action": res.action,
            "num_modes": int(num_modes(self._state)[0]),
        }
        return self._obs(), float(res.success), True, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        grasp = None
        if self._last is not None:
            grasp = (self._last.action, self._last.success)
        return render_top_view(self._state, grasp)


def render_top_view(state=None, grasp=None, px_per_cm: int = 8, half_cm: float = 18.0) -> np.ndarray:
    """Top view as an ``[H, W, 3]`` uint8 image (+x right, +y up, chair centre in the middle).

    :param state: ``(chair_rot, obstacle_rot)`` in degrees (None: the chair at 0, no obstacle).
    :param grasp: optional ``(action, success)``: the gripper's open fingers at the grasp point,
        green (34, 160, 60) for success, red (210, 40, 40) for failure.
    """
    s = int(px_per_cm)
    size = int(round(2 * half_cm * s))
    img = np.full((size, size, 3), 235, dtype=np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    cx = (xx + 0.5) / s - half_cm
    cy = half_cm - (yy + 0.5) / s
    chair_rot, obst_rot = (0.0, None) if state is None else (float(state[0]), float(state[1]))

    if obst_rot is not None:
        ox, oy = obstacle_xy(obst_rot)
        ring = np.abs(np.hypot(cx - ox, cy - oy) - EXCLUSION_RADIUS_CM) <= 0.6 / s * 2
        img[ring] = (230, 200, 40)
    img[np.hypot(cx, cy) <= SEAT_RADIUS_CM] = (200, 160, 110)
    for az in np.deg2rad(leg_azimuths(chair_rot)):
        u = np.array([np.cos(az), np.sin(az)])
        v = np.array([-u[1], u[0]])
        for z in np.linspace(0.0, 10.5, 8):
            c = leg_axis_radius(z) * u
            du = (cx - c[0]) * u[0] + (cy - c[1]) * u[1]
            dv = (cx - c[0]) * v[0] + (cy - c[1]) * v[1]
            img[(np.abs(du) <= LEG_WIDTH_CM / 2) & (np.abs(dv) <= LEG_WIDTH_CM / 2)] = (120, 75, 35)
    if obst_rot is not None:
        img[np.hypot(cx - ox, cy - oy) <= OBSTACLE_RADIUS_CM] = (30, 30, 30)
    if grasp is not None:
        action, success = grasp
        x, y, _, yaw = (float(v) for v in np.asarray(action, dtype=np.float64).reshape(4))
        t = np.deg2rad(yaw)
        u = np.array([np.cos(t), np.sin(t)])
        v = np.array([-u[1], u[0]])
        du = (cx - x) * u[0] + (cy - y) * u[1]
        dv = (cx - x) * v[0] + (cy - y) * v[1]
        fc = OPEN_HALF_GAP_CM + FINGER_THICKNESS_CM / 2
        fingers = (np.abs(np.abs(du) - fc) <= FINGER_THICKNESS_CM / 2) & (
            np.abs(dv) <= FINGER_DEPTH_CM / 2
        )
        bar = (np.abs(du) <= fc) & (np.abs(dv) <= 0.12)
        img[fingers | bar] = (34, 160, 60) if success else (210, 40, 40)
    return img
