"""Figure helpers render without errors and draw what they are given."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cgp_gpytorch_tasks.ball_shooting.dataset import expert_branches  # noqa: E402
from cgp_gpytorch_tasks.ball_shooting.plots import plot_paths, plot_policy  # noqa: E402
from cgp_gpytorch_tasks.ball_shooting.simulate import simulate_shots  # noqa: E402


def test_plot_policy(tmp_path):
    b = expert_branches(np.linspace(-15, 15, 61))
    s = np.array([[0.0], [5.0]])
    a = np.array([[41.0], [95.0]])
    ax = plot_policy(branches=b, train_states=s, train_actions=a,
                     sample_states=[1.0, 2.0, 3.0], sample_actions=[40.0, 139.0, 42.0])
    assert len(ax.lines) == len(b.labels)  # one black line per branch
    scatters = [c for c in ax.collections if isinstance(c, matplotlib.collections.PathCollection)]
    offsets = [c.get_offsets() for c in scatters]
    assert sorted(len(o) for o in offsets) == [2, 3]
    ax.figure.savefig(tmp_path / "policy.png")
    assert (tmp_path / "policy.png").stat().st_size > 1000
    plt.close(ax.figure)
    with pytest.raises(ValueError, match="states and actions"):
        plot_policy(branches=b, train_states=s, train_actions=a[:1])


def test_plot_paths(tmp_path):
    r = simulate_shots([0.0, 0.0, 5.0], [41.3, 90.0, 95.4], return_trajectory=True)
    ax = plot_paths(results=r)
    styles = [ln.get_linestyle() for ln in ax.lines if len(ln.get_xdata()) > 2]
    assert styles == ["-", ":", "-"]  # the obstacle hit is dotted
    ax.figure.savefig(tmp_path / "paths.png")
    plt.close(ax.figure)
    with pytest.raises(ValueError, match="return_trajectory"):
        plot_paths(results=simulate_shots(0.0, 41.3))
    with pytest.raises(ValueError, match="x0 and angle"):
        plot_paths()
