"""The figure helper renders without errors and draws what it is given."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib import patches  # noqa: E402

from cgp_gpytorch_tasks.object_swiping import INITIAL_POSITIONS_CM, Expert  # noqa: E402
from cgp_gpytorch_tasks.object_swiping.plots import plot_actions  # noqa: E402


def _four_left():
    s = np.array(INITIAL_POSITIONS_CM).reshape(-1)
    s[0:2] = 0.0
    return s


def test_plot_actions(tmp_path):
    s = _four_left()
    acts = Expert(seed=0).sample(np.tile(s, (100, 1)))
    ax = plot_actions(s, acts)
    circles = [p for p in ax.patches if isinstance(p, patches.Circle)]
    filled = [c for c in circles if c.get_fill()]
    assert len(filled) == 4  # the four objects left
    assert len(circles) == 1 + 4 + 4  # table, objects, pusher footprints at the four modes
    offsets = sorted(len(c.get_offsets()) for c in ax.collections)
    assert offsets == [4, 100]  # expert modes and sampled actions
    ax.figure.savefig(tmp_path / "actions.png")
    assert (tmp_path / "actions.png").stat().st_size > 5000
    plt.close(ax.figure)
    ax = plot_actions(None, None, modes=None, footprint=False)
    assert len(ax.collections) == 0 and sum(c.get_fill() for c in ax.patches
                                            if isinstance(c, patches.Circle)) == 5
    plt.close(ax.figure)


def test_plot_actions_bad_arguments():
    with pytest.raises(ValueError, match="actions"):
        plot_actions(_four_left(), np.zeros(4))
    with pytest.raises(ValueError, match="modes"):
        plot_actions(_four_left(), modes="all")
    with pytest.raises(ValueError, match="state"):
        plot_actions(np.zeros(8))
    plt.close("all")
