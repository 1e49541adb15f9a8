"""The grasping expert: one candidate grasp per leg, minus the infeasible ones, one at random.

Units: states ``(chair_rot, obstacle_rot)`` in **degrees**; actions ``(x, y, z, yaw)`` in **cm**
(relative to the chair's centre on the table) and **degrees**.

Candidate grasps (the paper's "grasping points given the chair's rotation")
---------------------------------------------------------------------------
Leg ``k`` (k = 0..3) stands at the azimuth ``alpha_k = chair_rot + 45 + 90 k``.  Its grasp is

* position: on the leg's radial line at ``GRASP_HEIGHT_CM`` = 3 cm above the table, at the radius
  of the leg axis there (4.61 cm) plus ``GRASP_RADIAL_OFFSET_CM`` = 0.1 cm, inside the
  simulator's radial tolerance around the leg axis (too far in, the fingers hit the seat; too far
  out, the pads hold only the leg's outer edge and the chair twists out of the grasp);
* yaw: the closing axis tangential, ``alpha_k + 90`` deg, taken modulo 180 into [-90, 90).

A candidate is **removed** when

1. its yaw is outside the wrist range ``|yaw| <= YAW_LIMIT_DEG`` (67.5 deg), or
2. the obstacle's axis is closer than ``exclusion_radius_cm`` (default 10 cm, the paper's value)
   to the grasp point.

The expert picks one of the remaining candidates uniformly and adds independent Gaussian noise
(``noise_xy_cm`` on x and y, ``noise_z_cm`` on z, ``noise_yaw_deg`` on the yaw; the noisy yaw is
clipped into the wrist range).

Why the wrist limit (rule 1)
----------------------------
With the obstacle at a *fixed* distance D from the centre of a four-fold symmetric chair, the
distance rule alone removes the legs within a fixed angular window (of width w) around the
obstacle; the window holds either floor(w/90) or ceil(w/90) legs, so only two *adjacent* mode
counts can occur (e.g. 3 and 4, never 1 and 4), whatever D and the threshold are.  The paper's
Fig. 12(c) says the chair's rotation itself makes a state unimodal, so something besides the
obstacle depends on the chair's rotation in the world frame: we take the robot's wrist range.
Opposite legs need the same yaw (modulo 180), so the limit removes *pairs* of opposite legs:
with chair_rot in [-45, 45), legs 0 and 2 need yaw ``chair_rot - 45`` and legs 1 and 3 need
``chair_rot + 45``; both pairs are reachable for |chair_rot| <= 22.5 deg, one pair otherwise.
The obstacle then removes at most one leg (its window, 2 x 26.4 deg here, is narrower than the
90 deg between legs), so 4 or 3 modes occur when both pairs are reachable and 2 or 1 when one is.
Under the uniform state distribution (chair_rot in [-45, 45), obstacle_rot in [-180, 180)):

    P(1) = 0.147, P(2) = 0.353, P(3) = 0.293, P(4) = 0.207

(exact values from :func:`mode_count_probabilities`; Monte Carlo agrees, see the tests).

The rules are conservative with respect to the simulator:

* obstacle: the approach corridor (fingers 3.8 cm wide, sliding in radially from 15 cm outside)
  meets the obstacle only within +-16.2 deg of a leg's azimuth (asin(3.9 / 14)); the 10 cm rule
  removes the leg within +-26.4 deg, i.e. with 2.3 cm of tangential clearance to spare, so a
  remaining candidate never touches the obstacle (tested);
* wrist: the simulator accepts a yaw error (the pads land on the square leg's edges and the light
  chair twists into line), so a leg whose tangential yaw lies a little beyond the wrist limit can
  still be lifted with the yaw at the limit.  The expert never does this; physically graspable
  legs are therefore more often 3 or 4 than the expert's modes (``python -m
  cgp_gpytorch_tasks.grasping.benchmark --physical 500`` counts them; the measured tolerances
  and counts are in ``docs/results/grasping.md``).
"""

from __future__ import annotations

import math

import numpy as np

from ..checks import check_nonnegative
from .scene import (
    CHAIR_ROT_RANGE_DEG,
    LEG_AZIMUTH_OFFSET_DEG,
    N_LEGS,
    OBSTACLE_DISTANCE_CM,
    OBSTACLE_ROT_RANGE_DEG,
    YAW_LIMIT_DEG,
    leg_axis_radius,
    leg_azimuths,
    obstacle_xy,
)
from .simulate import check_state

__all__ = [
    "GRASP_HEIGHT_CM",
    "GRASP_RADIAL_OFFSET_CM",
    "EXCLUSION_RADIUS_CM",
    "candidate_grasps",
    "modes",
    "num_modes",
    "LEG_KINDS",
    "nearest_candidates",
    "mode_count_probabilities",
    "Expert",
]

GRASP_HEIGHT_CM = 3.0
GRASP_RADIAL_OFFSET_CM = 0.1
EXCLUSION_RADIUS_CM = 10.0


def _yaw_mod180(angle_deg):
    """Angle(s) modulo 180 into [-90, 90)."""
    return (np.asarray(angle_deg, dtype=np.float64) + 90.0) % 180.0 - 90.0


def grasp_radius_cm() -> float:
    """Distance (cm) of the candidate grasp points from the chair's axis."""
    return float(leg_axis_radius(GRASP_HEIGHT_CM)) + GRASP_RADIAL_OFFSET_CM


def candidate_grasps(state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All four candidate grasps of a state, before any removal.

    :param state: ``(chair_rot, obstacle_rot)`` in degrees.
    :returns: ``(grasps [4, 4], yaw_ok [4] bool, obstacle_distance_cm [4])`` in leg order.
    """
    s = check_state(state)
    if s.shape[0] != 1:
        raise ValueError(f"state must be one state of shape [2], got {np.shape(state)}")
    chair, obst = s[0]
    az = leg_azimuths(chair)
    r = grasp_radius_cm()
    a = np.deg2rad(az)
    xy = r * np.stack([np.cos(a), np.sin(a)], axis=-1)
    yaw = _yaw_mod180(az + 90.0)
    grasps = np.column_stack([xy, np.full(N_LEGS, GRASP_HEIGHT_CM), yaw])
    dist = np.linalg.norm(xy - obstacle_xy(obst), axis=-1)
    yaw_ok = np.abs(yaw) <= YAW_LIMIT_DEG
    return grasps, yaw_ok, dist


def modes(state, exclusion_radius_cm: float = EXCLUSION_RADIUS_CM, *, return_legs: bool = False):
    """The noise-free candidate grasps the expert chooses from at ``state``.

    :returns: ``[M, 4]`` grasps (x, y, z cm; yaw deg) in leg order, M in 1..4; with
        ``return_legs`` also their leg indices ``[M]``.
    """
    t = check_nonnegative("exclusion_radius_cm", exclusion_radius_cm)
    grasps, yaw_ok, dist = candidate_grasps(state)
    keep = yaw_ok & (dist >= t)
    legs = np.nonzero(keep)[0]
    if return_legs:
        return grasps[keep], legs
    return grasps[keep]


def num_modes(states, exclusion_radius_cm: float = EXCLUSION_RADIUS_CM) -> np.ndarray:
    """Number of modes ``[n]`` for states ``[n, 2]`` (or one ``[2]``)."""
    s = check_state(states)
    return np.array([len(modes(x, exclusion_radius_cm)) for x in s], dtype=np.int64)


#: What :func:`nearest_candidates` calls the candidate a grasp is nearest: one the expert offers,
#: one the obstacle removes, one outside the wrist's yaw range.
LEG_KINDS = ("expert", "obstacle", "yaw")


def nearest_candidates(states, actions, exclusion_radius_cm: float = EXCLUSION_RADIUS_CM) -> dict:
    """For each grasp, the candidate (leg) nearest to it in x-y and how far off it is.

    It separates a policy's two kinds of error: aiming at a leg the expert would not choose (a
    *mode* error: kinds ``"obstacle"`` and ``"yaw"``) and missing a leg it would (a *precision*
    error: kind ``"expert"`` with a large miss).

    :param states: ``[n, 2]`` (degrees). :param actions: ``[n, 4]`` (cm, degrees).
    :returns: ``leg`` ``[n]`` (0..3), ``kind`` ``[n]`` (one of :data:`LEG_KINDS`),
        ``miss_xy_cm`` ``[n]`` (x-y distance to that candidate), ``miss_z_cm`` ``[n]`` and
        ``miss_yaw_deg`` ``[n]`` (absolute, the yaw difference taken modulo 180 into [0, 90]).
    """
    t = check_nonnegative("exclusion_radius_cm", exclusion_radius_cm)
    s = check_state(states)
    a = np.asarray(actions, dtype=np.float64)
    a = a.reshape(1, -1) if a.ndim == 1 else a
    if a.shape != (s.shape[0], 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"actions must be finite, shaped [n, 4] with n = {s.shape[0]} states, "
                         f"got shape {np.shape(actions)}")
    out = {"leg": np.zeros(len(s), np.int64), "kind": np.empty(len(s), dtype=object),
           "miss_xy_cm": np.zeros(len(s)), "miss_z_cm": np.zeros(len(s)),
           "miss_yaw_deg": np.zeros(len(s))}
    for i, (state, action) in enumerate(zip(s, a, strict=True)):
        grasps, yaw_ok, dist = candidate_grasps(state)
        d = np.linalg.norm(grasps[:, :2] - action[:2], axis=-1)
        k = int(np.argmin(d))
        out["leg"][i] = k
        out["kind"][i] = "yaw" if not yaw_ok[k] else ("obstacle" if dist[k] < t else "expert")
        out["miss_xy_cm"][i] = d[k]
        out["miss_z_cm"][i] = abs(action[2] - grasps[k, 2])
        out["miss_yaw_deg"][i] = abs(_yaw_mod180(action[3] - grasps[k, 3]))
    return out


def mode_count_probabilities(exclusion_radius_cm: float = EXCLUSION_RADIUS_CM) -> dict[int, float]:
    """Exact probabilities of 1..4 modes under the uniform state distribution.

    Uses the structure derived in the module docstring: both leg pairs are reachable for a
    fraction ``p_both`` of chair rotations; the obstacle removes one leg with probability
    ``w / 90`` (both pairs) or ``w / 180`` (one pair), w = the window width in degrees (< 90).
    """
    t = check_nonnegative("exclusion_radius_cm", exclusion_radius_cm)
    lo, hi = CHAIR_ROT_RANGE_DEG
    y = YAW_LIMIT_DEG
    # legs 0/2 need yaw c - 45, legs 1/3 need c + 45 (c in [-45, 45))
    both = max(0.0, min(hi, y - 45.0) - max(lo, 45.0 - y)) / (hi - lo)
    r, d = grasp_radius_cm(), OBSTACLE_DISTANCE_CM
    c = (d * d + r * r - t * t) / (2 * d * r)
    w = 0.0 if c >= 1 else (360.0 if c <= -1 else 2 * math.degrees(math.acos(c)))
    if w >= 90.0:
        raise ValueError("mode_count_probabilities assumes an exclusion window narrower than 90 deg")
    return {
        1: (1 - both) * w / 180.0,
        2: (1 - both) * (1 - w / 180.0),
        3: both * w / 90.0,
        4: both * (1 - w / 90.0),
    }


class Expert:
    """The multimodal grasping expert (see the module docstring).

    :param exclusion_radius_cm: candidates closer than this to the obstacle's axis are removed.
    :param noise_xy_cm: standard deviation of the noise on x and y (cm).
    :param noise_z_cm: standard deviation of the noise on z (cm).
    :param noise_yaw_deg: standard deviation of the noise on the yaw (deg).
    :param seed: seed of the expert's own generator (used when no ``rng`` is passed).
    """

    def __init__(
        self,
        *,
        exclusion_radius_cm: float = EXCLUSION_RADIUS_CM,
        noise_xy_cm: float = 0.1,
        noise_z_cm: float = 0.2,
        noise_yaw_deg: float = 1.0,
        seed: int | None = None,
    ):
        self.exclusion_radius_cm = check_nonnegative("exclusion_radius_cm", exclusion_radius_cm)
        self.noise_xy_cm = check_nonnegative("noise_xy_cm", noise_xy_cm)
        self.noise_z_cm = check_nonnegative("noise_z_cm", noise_z_cm)
        self.noise_yaw_deg = check_nonnegative("noise_yaw_deg", noise_yaw_deg)
        self.rng = np.random.default_rng(seed)

    @property
    def settings(self) -> dict:
        return {
            "exclusion_radius_cm": self.exclusion_radius_cm,
            "noise_xy_cm": self.noise_xy_cm,
            "noise_z_cm": self.noise_z_cm,
            "noise_yaw_deg": self.noise_yaw_deg,
            "grasp_height_cm": GRASP_HEIGHT_CM,
            "grasp_radial_offset_cm": GRASP_RADIAL_OFFSET_CM,
            "yaw_limit_deg": YAW_LIMIT_DEG,
            "obstacle_distance_cm": OBSTACLE_DISTANCE_CM,
            "chair_rot_range_deg": list(CHAIR_ROT_RANGE_DEG),
            "obstacle_rot_range_deg": list(OBSTACLE_ROT_RANGE_DEG),
            "leg_azimuth_offset_deg": LEG_AZIMUTH_OFFSET_DEG,
        }

    def modes(self, state, *, return_legs: bool = False):
        """Noise-free candidate grasps ``[M, 4]`` at ``state`` (see :func:`modes`)."""
        return modes(state, self.exclusion_radius_cm, return_legs=return_legs)

    def num_modes(self, states) -> np.ndarray:
        return num_modes(states, self.exclusion_radius_cm)

    def sample_with_legs(self, states, rng: np.random.Generator | None = None):
        """One noisy grasp per state.

        :param states: ``[n, 2]`` (or one ``[2]``) in degrees.
        :param rng: a numpy ``Generator`` (default: the expert's own).
        :returns: ``(actions [n, 4], legs [n])``.
        """
        rng = self.rng if rng is None else rng
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        s = check_state(states)
        actions = np.empty((s.shape[0], 4))
        legs = np.empty(s.shape[0], dtype=np.int64)
        for i, x in enumerate(s):
            g, lg = self.modes(x, return_legs=True)
            if len(g) == 0:  # cannot happen with the shipped geometry (>= 1 mode); kept explicit
                raise RuntimeError(f"no expert mode at state {x}")
            j = int(rng.integers(len(g)))
            noise = rng.standard_normal(4) * np.array(
                [self.noise_xy_cm, self.noise_xy_cm, self.noise_z_cm, self.noise_yaw_deg]
            )
            a = g[j] + noise
            a[3] = np.clip(a[3], -YAW_LIMIT_DEG, YAW_LIMIT_DEG)
            actions[i] = a
            legs[i] = lg[j]
        return actions, legs

    def sample(self, states, rng: np.random.Generator | None = None) -> np.ndarray:
        """Noisy grasps ``[n, 4]`` (see :meth:`sample_with_legs`)."""
        return self.sample_with_legs(states, rng=rng)[0]

    def __call__(self, observation) -> np.ndarray:
        """Gymnasium-style policy: observation ``[2]`` -> action ``[4]`` float32."""
        return self.sample(observation).astype(np.float32).reshape(4)
