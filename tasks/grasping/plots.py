"""Figures of the grasping task (matplotlib, Agg), in the style of the paper's Fig. 14.

* :func:`draw_scene` -- top view of the chair (seat outline, legs from under the seat to the
  feet), the obstacle (black disc), the expert's exclusion circle (dashed, yellow) and the
  expert's candidate grasp points (open circles: modes; grey crosses: legs the wrist cannot
  reach at this chair rotation; orange crosses: legs removed by the obstacle).
* :func:`plot_grasps` -- the scene with a set of grasps drawn as short gripper glyphs (the open
  fingers' span along the closing axis, with the two fingers as ticks), green for success and
  red for failure (simulated unless ``success`` is given).

``python -m cgp_gpytorch_tasks.grasping.plots --out DIR`` writes ``grasp_fig14.png``: 20 expert grasps and 20
grasps of a unimodal Gaussian fitted to them, at a three-mode state.
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patches

from .expert import EXCLUSION_RADIUS_CM, candidate_grasps
from .scene import (
    FINGER_DEPTH_CM,
    FINGER_THICKNESS_CM,
    LEG_TOP_Z_CM,
    LEG_WIDTH_CM,
    OBSTACLE_RADIUS_CM,
    OPEN_HALF_GAP_CM,
    SEAT_RADIUS_CM,
    leg_axis_radius,
    leg_azimuths,
    obstacle_xy,
)
from .simulate import check_action, check_state, evaluate_grasps

__all__ = ["draw_scene", "plot_grasps", "grasp_glyph", "SUCCESS_COLOR", "FAILURE_COLOR"]

SUCCESS_COLOR = "tab:green"
FAILURE_COLOR = "tab:red"


def _square(centre, u, half):
    v = np.array([-u[1], u[0]])
    corners = [centre + half * (su * u + sv * v) for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return np.array(corners + corners[:1])


def draw_scene(ax, state, *, exclusion_radius_cm: float = EXCLUSION_RADIUS_CM,
               show_candidates: bool = True, half_cm: float = 16.0):
    """Top view of the scene at ``state`` = (chair_rot, obstacle_rot) degrees on ``ax`` (cm)."""
    s = check_state(state)
    if s.shape[0] != 1:
        raise ValueError(f"state must be one state [2], got {np.shape(state)}")
    chair, obst = s[0]
    ax.add_patch(patches.Circle((0, 0), SEAT_RADIUS_CM, fill=False, ec="k", lw=1.2))
    for az in np.deg2rad(leg_azimuths(chair)):
        u = np.array([np.cos(az), np.sin(az)])
        top, foot = leg_axis_radius(LEG_TOP_Z_CM) * u, leg_axis_radius(0.0) * u
        ax.plot([top[0], foot[0]], [top[1], foot[1]], "k-", lw=1.2)
        sq = _square(foot, u, LEG_WIDTH_CM / 2)
        ax.plot(sq[:, 0], sq[:, 1], "k-", lw=1.0)
    o = obstacle_xy(obst)
    ax.add_patch(patches.Circle(o, OBSTACLE_RADIUS_CM, color="k"))
    if exclusion_radius_cm > 0:
        ax.add_patch(patches.Circle(o, exclusion_radius_cm, fill=False, ec="gold", ls="--", lw=1.2))
    if show_candidates:
        g, yaw_ok, dist = candidate_grasps(s[0])
        keep = yaw_ok & (dist >= exclusion_radius_cm)
        ax.scatter(g[keep, 0], g[keep, 1], s=40, facecolors="none", edgecolors="tab:blue",
                   lw=1.2, zorder=3, label="expert modes")
        if np.any(~yaw_ok):
            ax.scatter(g[~yaw_ok, 0], g[~yaw_ok, 1], s=30, marker="x", c="0.55", zorder=3,
                       label="beyond wrist range")
        obs_cut = yaw_ok & (dist < exclusion_radius_cm)
        if np.any(obs_cut):
            ax.scatter(g[obs_cut, 0], g[obs_cut, 1], s=30, marker="x", c="tab:orange", zorder=3,
                       label="near obstacle")
    ax.set_xlim(-half_cm, half_cm)
    ax.set_ylim(-half_cm, half_cm)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    return ax


def grasp_glyph(action) -> np.ndarray:
    """Polyline ``[k, 2]`` (cm, NaN-separated) of the open gripper at ``action``: the span between
    the fingers along the closing axis and the two fingers as ticks across it."""
    x, y, _, yaw = (float(v) for v in np.asarray(action, dtype=np.float64).reshape(4))
    t = np.deg2rad(yaw)
    u = np.array([np.cos(t), np.sin(t)])
    v = np.array([-u[1], u[0]])
    c = np.array([x, y])
    f = OPEN_HALF_GAP_CM + FINGER_THICKNESS_CM / 2
    h = FINGER_DEPTH_CM / 2
    nan = np.array([np.nan, np.nan])
    return np.array([c - f * u, c + f * u, nan,
                     c - f * u - h * v, c - f * u + h * v, nan,
                     c + f * u - h * v, c + f * u + h * v])


def plot_grasps(state, actions, success=None, *, ax=None,
                exclusion_radius_cm: float = EXCLUSION_RADIUS_CM, show_candidates: bool = True,
                legend: bool = True, title: str | None = None):
    """Top view with grasps ``actions [k, 4]`` at ``state``; green = success, red = failure.

    :param success: ``[k]`` booleans; None simulates the grasps (:func:`evaluate_grasps`).
    :returns: the axes; each grasp is one ``Line2D`` in ``ax.lines`` after the chair's lines,
        with ``gid`` ``"grasp"``.
    """
    a = check_action(actions)
    if success is None:
        success = evaluate_grasps(state, a).success
    success = np.asarray(success, dtype=bool).reshape(-1)
    if success.shape != (a.shape[0],):
        raise ValueError(f"success must have shape [{a.shape[0]}], got {success.shape}")
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5), layout="constrained")
    draw_scene(ax, state, exclusion_radius_cm=exclusion_radius_cm, show_candidates=show_candidates)
    for act, ok in zip(a, success, strict=True):
        gl = grasp_glyph(act)
        ax.plot(gl[:, 0], gl[:, 1], "-", color=SUCCESS_COLOR if ok else FAILURE_COLOR, lw=1.6,
                alpha=0.85, gid="grasp", zorder=4)
    if legend:
        ax.plot([], [], "-", color=SUCCESS_COLOR, label=f"success ({int(success.sum())})")
        ax.plot([], [], "-", color=FAILURE_COLOR, label=f"failure ({int((~success).sum())})")
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def main(argv=None) -> None:
    import matplotlib

    from .expert import Expert

    matplotlib.use("Agg")  # files only; at import it would switch a notebook's inline backend off

    ap = argparse.ArgumentParser(description="Write a Fig. 14-like figure of expert grasps.")
    ap.add_argument("--out", default="/tmp", help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state = np.array([10.0, 55.0])  # both leg pairs reachable, obstacle in front of leg 0
    rng = np.random.default_rng(args.seed)
    expert = Expert()
    samples = expert.sample(np.repeat(state[None], 20, axis=0), rng=rng)
    mean, cov = samples.mean(0), np.cov(samples.T)
    gauss = rng.multivariate_normal(mean, cov, size=20)
    fig, axes = plt.subplots(1, 2, figsize=(10, 5), layout="constrained")
    n_modes = len(expert.modes(state))
    plot_grasps(state, samples, ax=axes[0], title=f"expert, 20 grasps ({n_modes} modes)")
    plot_grasps(state, gauss, ax=axes[1], title="unimodal Gaussian fit, 20 grasps")
    path = out / "grasp_fig14.png"
    fig.savefig(path, dpi=130)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
