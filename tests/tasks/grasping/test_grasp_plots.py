"""Figure helpers render and draw what they are given."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cgp_gpytorch_tasks.grasping.expert import modes  # noqa: E402
from cgp_gpytorch_tasks.grasping.plots import (  # noqa: E402
    FAILURE_COLOR,
    SUCCESS_COLOR,
    draw_scene,
    grasp_glyph,
    plot_grasps,
)

STATE = (10.0, 55.0)  # three modes


def _grasp_lines(ax):
    return [ln for ln in ax.lines if ln.get_gid() == "grasp"]


def test_plot_grasps_given_success(tmp_path):
    g = modes(STATE)
    actions = np.vstack([g, g[:1] + [3.0, 3.0, 0.0, 0.0]])
    ax = plot_grasps(STATE, actions, success=[True, True, True, False])
    lines = _grasp_lines(ax)
    colors = [matplotlib.colors.to_hex(ln.get_color()) for ln in lines]
    assert colors.count(matplotlib.colors.to_hex(SUCCESS_COLOR)) == 3
    assert colors.count(matplotlib.colors.to_hex(FAILURE_COLOR)) == 1
    # each glyph is centred on its grasp point
    for ln, a in zip(lines, actions, strict=True):
        assert np.allclose(np.nanmean(ln.get_xydata()[:2], axis=0), a[:2])
    ax.figure.savefig(tmp_path / "grasps.png")
    assert (tmp_path / "grasps.png").stat().st_size > 5000
    plt.close(ax.figure)


def test_plot_grasps_simulates_when_success_is_missing():
    g = modes(STATE)
    leg0 = np.array([[2.0, 4.0, 3.0, -35.0]])  # roughly leg 0, removed by the obstacle
    ax = plot_grasps(STATE, np.vstack([g[:1], leg0]), legend=False)
    colors = [matplotlib.colors.to_hex(ln.get_color()) for ln in _grasp_lines(ax)]
    assert colors == [matplotlib.colors.to_hex(SUCCESS_COLOR),
                      matplotlib.colors.to_hex(FAILURE_COLOR)]
    plt.close(ax.figure)


def test_scene_and_glyph_geometry():
    fig, ax = plt.subplots()
    draw_scene(ax, STATE)
    assert len(ax.lines) == 8  # four legs: axis line + foot square
    offsets = [c.get_offsets() for c in ax.collections]
    assert sorted(len(o) for o in offsets) == [1, 3]  # 3 modes, 1 leg removed by the obstacle
    plt.close(fig)
    gl = grasp_glyph([1.0, 2.0, 3.0, 90.0])
    assert np.allclose(gl[0], [1.0, 2.0 - 1.6]) and np.allclose(gl[1], [1.0, 2.0 + 1.6])
    assert np.isnan(gl[2]).all() and gl.shape == (8, 2)


def test_bad_arguments():
    with pytest.raises(ValueError, match="success"):
        plot_grasps(STATE, modes(STATE), success=[True])
    with pytest.raises(ValueError, match="state"):
        plot_grasps((1.0, 2.0, 3.0), modes(STATE), success=[True, True, True])
    plt.close("all")


def test_example_figure_and_benchmark_scripts(tmp_path, capsys):
    from cgp_gpytorch_tasks.grasping import benchmark, plots

    plots.main(["--out", str(tmp_path)])
    assert (tmp_path / "grasp_fig14.png").stat().st_size > 20000
    benchmark.main(["--n", "3", "--states", "200", "--physical", "1"])
    out = capsys.readouterr().out
    assert "expert: success 1.0000 over 3 grasps" in out and "physically graspable" in out
