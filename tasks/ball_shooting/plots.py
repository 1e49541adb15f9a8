"""Figures of the ball-shooting task (matplotlib, Agg), in the style of the paper's Fig. 4.

* :func:`plot_policy` -- launch angle over start x: the expert's branches (black lines, the
  successful intervals shaded), training data (blue) and actions sampled from a policy (red).
* :func:`plot_paths` -- ball paths in the arena for a list of (x0, angle), coloured by the angle,
  with the walls, the obstacle, the start line and the target.

``python -m cgp_gpytorch_tasks.ball_shooting.plots --out DIR`` writes both for the expert as an example.
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patches

from .dataset import Branches, expert_branches
from .simulate import (
    ARENA_HALF_CM,
    OBSTACLE_CENTER_CM,
    OBSTACLE_RADIUS_CM,
    START_Y_CM,
    TARGET_CENTER_CM,
    TARGET_SIZE_CM,
    X_RANGE_CM,
    BatchResult,
    simulate_shots,
)

__all__ = ["plot_policy", "plot_paths", "draw_arena"]


def _flat(name, v):
    if v is None:
        return None
    arr = np.asarray(v, dtype=np.float64).reshape(-1)
    return arr


def plot_policy(
    ax=None,
    *,
    branches: Branches | None = None,
    train_states=None,
    train_actions=None,
    sample_states=None,
    sample_actions=None,
    shade: bool = True,
    title: str | None = None,
):
    """Actions (degrees) over start x (cm) with the expert's branches.

    :param branches: from :func:`cgp_gpytorch_tasks.ball_shooting.dataset.expert_branches` (default: computed).
    :param train_states, train_actions: ``[n]`` or ``[n, 1]`` demonstrations (blue dots).
    :param sample_states, sample_actions: ``[k]`` or ``[k, 1]`` sampled actions (red crosses).
    :param shade: shade the successful intervals of each branch.
    :returns: the axes.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 4), layout="constrained")
    b = expert_branches() if branches is None else branches
    for i, key in enumerate(b.labels):
        if shade:
            ax.fill_between(b.x, b.lo[key], b.hi[key], color="0.85", lw=0, zorder=0)
        ax.plot(b.x, b.centre[key], "k-", lw=1.5, zorder=1, label="expert" if i == 0 else None)
    for s, a, style, lab in (
        (train_states, train_actions, dict(c="tab:blue", marker="o", s=12), "training data"),
        (sample_states, sample_actions, dict(c="tab:red", marker="x", s=14, lw=0.8), "sampled"),
    ):
        s, a = _flat("states", s), _flat("actions", a)
        if s is None and a is None:
            continue
        if s is None or a is None or s.shape != a.shape:
            raise ValueError(f"{lab}: states and actions must both be given with equal lengths")
        ax.scatter(s, a, zorder=2, label=lab, **style)
    ax.set_xlim(*X_RANGE_CM)
    ax.set_ylim(0, 180)
    ax.set_yticks(range(0, 181, 30))
    ax.set_xlabel("start x (cm)")
    ax.set_ylabel("launch angle (deg)")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    if title:
        ax.set_title(title)
    return ax


def draw_arena(ax):
    """Walls, start line, obstacle and target (cm) on ``ax``."""
    h = ARENA_HALF_CM
    ax.add_patch(patches.Rectangle((-h, -h), 2 * h, 2 * h, fill=False, lw=2, ec="0.3"))
    tw, th = TARGET_SIZE_CM
    ax.add_patch(patches.Rectangle((TARGET_CENTER_CM[0] - tw / 2, TARGET_CENTER_CM[1] - th / 2),
                                   tw, th, color="tab:red", alpha=0.6, lw=0))
    ax.add_patch(patches.Circle(OBSTACLE_CENTER_CM, OBSTACLE_RADIUS_CM, color="0.15"))
    ax.plot(X_RANGE_CM, [START_Y_CM, START_Y_CM], "-", color="tab:blue", lw=1)
    ax.set_xlim(-h - 1, h + 1)
    ax.set_ylim(-h - 1, h + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    return ax


def plot_paths(
    x0=None,
    angle=None,
    *,
    results: BatchResult | None = None,
    ax=None,
    cmap: str = "viridis",
    colorbar: bool = True,
    title: str | None = None,
):
    """Ball paths for shots ``(x0[i], angle[i])`` (cm, degrees), coloured by the launch angle.

    Successful shots are drawn solid, failed ones dotted.  Pass ``results`` (from
    :func:`simulate_shots` with ``return_trajectory=True``) to skip the simulation.
    :returns: the axes.
    """
    if results is None:
        if x0 is None or angle is None:
            raise ValueError("give x0 and angle, or results")
        results = simulate_shots(x0, angle, return_trajectory=True)
    elif results.trajectories is None:
        raise ValueError("results must be simulated with return_trajectory=True")
    if ax is None:
        _, ax = plt.subplots(figsize=(5.2, 4), layout="constrained")
    draw_arena(ax)
    norm = matplotlib.colors.Normalize(0, 180)
    cm = plt.get_cmap(cmap)
    for i in range(len(results)):
        tr = results.trajectories[i]
        ax.plot(tr[:, 0], tr[:, 1], ls="-" if results.success[i] else ":", lw=0.8,
                color=cm(norm(results.angle[i])), alpha=0.9)
    if colorbar:
        sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cm)
        ax.figure.colorbar(sm, ax=ax, label="launch angle (deg)", fraction=0.046, pad=0.04)
    if title:
        ax.set_title(title)
    return ax


def main(argv=None) -> None:
    from .dataset import make_dataset
    from .expert import Expert

    matplotlib.use("Agg")  # files only; at import it would switch a notebook's inline backend off

    ap = argparse.ArgumentParser(description="Write example figures of the ball-shooting expert.")
    ap.add_argument("--out", default="/tmp", help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    states, actions = make_dataset(100, seed=args.seed)
    rng = np.random.default_rng(args.seed + 1)
    xs = rng.uniform(*X_RANGE_CM, 200)
    samples = Expert().sample(xs, rng=rng)
    ax = plot_policy(train_states=states, train_actions=actions, sample_states=xs,
                     sample_actions=samples, title="ball-shooting expert")
    ax.figure.savefig(out / "ball_fig_policy.png", dpi=130)
    plt.close(ax.figure)
    ax = plot_paths(xs[:60], samples[:60], title="expert shots")
    ax.figure.savefig(out / "ball_fig_paths.png", dpi=130)
    plt.close(ax.figure)
    print(f"wrote {out / 'ball_fig_policy.png'} and {out / 'ball_fig_paths.png'}")


if __name__ == "__main__":
    main()
