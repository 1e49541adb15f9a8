"""Figures of the object-swiping task (matplotlib, Agg), in the style of the paper's Fig. 10.

* :func:`draw_table` -- the table (large black circle) seen from above, cm.
* :func:`plot_actions` -- a state: the objects on the table (coloured discs) and, optionally,
  sampled actions as pusher targets (red marks), the expert's modes (black crosses) and the
  pusher's footprint at the modes (dashed circles), which shows what an action must reach.

``python -m cgp_gpytorch_tasks.object_swiping.plots --out DIR`` writes the example of Fig. 10: 100 expert
actions at a state with four objects left.
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patches

from .env import OBJECT_COLOURS
from .expert import DISTANCE_CM, expert_modes
from .simulate import (
    ACTION_RANGE_CM,
    INITIAL_POSITIONS_CM,
    N_OBJECTS,
    OBJECT_RADIUS_CM,
    PUSHER_RADIUS_CM,
    TABLE_CENTER_CM,
    TABLE_RADIUS_CM,
    remaining_from_positions,
)

__all__ = ["draw_table", "plot_actions"]


def draw_table(ax, *, action_box: bool = True):
    """The table outline, its centre and (optionally) the action box [-10, 10]^2 (cm) on ``ax``."""
    ax.add_patch(patches.Circle(TABLE_CENTER_CM, TABLE_RADIUS_CM, fill=False, lw=2.5, ec="k"))
    ax.plot(*TABLE_CENTER_CM, "+", color="0.4", ms=8)
    if action_box:
        lo, hi = ACTION_RANGE_CM
        ax.add_patch(patches.Rectangle((lo, lo), hi - lo, hi - lo, fill=False, lw=0.8,
                                       ls=":", ec="0.5"))
    lim = TABLE_RADIUS_CM + 2
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    return ax


def _state(state) -> np.ndarray:
    s = np.asarray(INITIAL_POSITIONS_CM if state is None else state, dtype=np.float64)
    if s.size != 2 * N_OBJECTS:
        raise ValueError(f"state must have 10 entries (five (x, y) in cm), got shape {s.shape}")
    return s.reshape(N_OBJECTS, 2)


def plot_actions(
    state=None,
    actions=None,
    *,
    modes="expert",
    footprint: bool = True,
    ax=None,
    title: str | None = None,
    label: str = "sampled actions",
):
    """A state from above with sampled actions (as pusher targets) and the expert's modes.

    :param state: ``[10]`` or ``[5, 2]`` (cm, (0, 0) for objects off the table); default: the
        initial layout.
    :param actions: optional ``[k, 2]`` actions (cm), drawn as red crosses.
    :param modes: ``"expert"`` (the expert's noise-free actions, d = 8 cm), ``None`` (none) or a
        ``[m, 2]`` array (cm), drawn as black crosses.
    :param footprint: outline the pusher (radius 6 cm) at each mode.
    :returns: the axes.
    """
    p = _state(state)
    rem = remaining_from_positions(p)
    if ax is None:
        _, ax = plt.subplots(figsize=(5.8, 4.4), layout="constrained")
    draw_table(ax)
    for k in range(N_OBJECTS):
        if rem[k]:
            ax.add_patch(patches.Circle(p[k], OBJECT_RADIUS_CM, color=np.array(OBJECT_COLOURS[k]) / 255,
                                        alpha=0.85, lw=0, label=f"object {k}"))
    if isinstance(modes, str):
        if modes != "expert":
            raise ValueError(f"modes must be 'expert', None or an [m, 2] array, got {modes!r}")
        m = expert_modes(p.reshape(-1), DISTANCE_CM)
    elif modes is None:
        m = np.zeros((0, 2))
    else:
        m = np.asarray(modes, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 2:
            raise ValueError(f"modes must have shape [m, 2] (cm), got {m.shape}")
    if footprint:
        for c in m:
            ax.add_patch(patches.Circle(c, PUSHER_RADIUS_CM, fill=False, lw=0.8, ls="--", ec="0.35"))
    if len(m):
        ax.scatter(m[:, 0], m[:, 1], marker="x", c="k", s=60, lw=2, zorder=4, label="expert modes")
    if actions is not None:
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"actions must have shape [k, 2] (cm), got {a.shape}")
        ax.scatter(a[:, 0], a[:, 1], marker="x", c="tab:red", s=16, lw=0.8, zorder=5, label=label)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def main(argv=None) -> None:
    import matplotlib

    from .expert import Expert

    matplotlib.use("Agg")  # files only; at import it would switch a notebook's inline backend off

    ap = argparse.ArgumentParser(description="Write the Fig. 10-style example of the expert.")
    ap.add_argument("--out", default="/tmp", help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=100, help="number of sampled actions")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state = np.array(INITIAL_POSITIONS_CM).reshape(-1)
    state[0:2] = 0.0  # object 0 swiped off: four objects left
    actions = Expert(seed=args.seed).sample(np.tile(state, (args.n, 1)))
    ax = plot_actions(state, actions, title=f"{args.n} expert actions, four objects left")
    path = out / "swiping_fig_actions.png"
    ax.figure.savefig(path, dpi=130)
    plt.close(ax.figure)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
