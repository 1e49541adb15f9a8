"""The shipped expert table: structure, agreement with TASKS.md, and a re-simulated sample."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.ball_shooting.expert import load_table
from cgp_gpytorch_tasks.ball_shooting.make_expert_table import compute_table, merge_intervals
from cgp_gpytorch_tasks.ball_shooting.simulate import simulate_shots

TABLE = load_table()
X0 = np.array(TABLE["x0"])

# TASKS.md, "Ball-shooting": successful launch angles per x0 (degrees)
TASKS_MD = {
    0.0: [("R", 38.6, 44.2), ("L", 135.8, 141.4)],
    5.0: [("R", 41.2, 47.8), ("D", 92.6, 98.2), ("L", 138.8, 144.0)],
    10.0: [("R", 44.2, 51.6), ("D", 98.8, 107.0)],
    15.0: [("R", 47.8, 55.4), ("D", 104.8, 113.0)],
}


def _row(x0, min_width=2.0):
    i = int(np.argmin(np.abs(X0 - x0)))
    assert X0[i] == pytest.approx(x0)
    return [iv for iv in TABLE["intervals"][i] if iv["hi"] - iv["lo"] >= min_width]


def test_table_settings_and_grid():
    s = TABLE["settings"]
    assert (s["n_x"], s["n_angles"]) == (61, 701)
    assert X0[0] == -15 and X0[-1] == 15 and len(X0) == 61
    assert len(TABLE["grid"]) == 61 and all(len(g) == 701 for g in TABLE["grid"])
    for ivs in TABLE["intervals"]:
        for iv in ivs:
            assert iv["lo"] <= iv["lo_grid"] <= iv["hi_grid"] <= iv["hi"]
            assert iv["path"] in ("R", "L", "D", "other")


@pytest.mark.parametrize("x0", sorted(TASKS_MD))
def test_table_agrees_with_tasks_md(x0):
    ours = _row(x0)
    ref = TASKS_MD[x0]
    assert [iv["path"] for iv in ours] == [p for p, _, _ in ref]
    for iv, (_, lo, hi) in zip(ours, ref, strict=True):
        assert iv["lo"] == pytest.approx(lo, abs=0.5)
        assert iv["hi"] == pytest.approx(hi, abs=0.5)


def test_table_is_mirror_symmetric():
    swap = {"R": "L", "L": "R", "D": "D", "other": "other"}
    for x0 in (2.5, 5.0, 7.5, 13.0):
        a, b = _row(x0), _row(-x0)
        mirrored = sorted((swap[iv["path"]], 180 - iv["hi"], 180 - iv["lo"]) for iv in a)
        got = sorted((iv["path"], iv["lo"], iv["hi"]) for iv in b)
        assert [m[0] for m in mirrored] == [g[0] for g in got]
        assert np.allclose([m[1:] for m in mirrored], [g[1:] for g in got], atol=0.05)


def test_mode_structure_two_three_two():
    counts = {x: len(_row(x)) for x in X0}
    assert all(counts[x] == 2 for x in X0 if abs(x) <= 3.5)
    assert all(counts[x] == 3 for x in X0 if 4.5 <= abs(x) <= 7.5)
    assert all(counts[x] == 2 for x in X0 if abs(x) >= 8.5)
    assert all(iv["path"] != "D" for iv in _row(0.0))


@pytest.mark.parametrize("x0", [-15.0, -5.0, 0.0, 5.0, 12.5])
def test_sample_of_the_table_resimulated(x0):
    rows = _row(x0)
    xs, angles, want_ok, paths = [], [], [], []
    for iv in rows:
        lo, hi, w = iv["lo"], iv["hi"], iv["hi"] - iv["lo"]
        inside = [0.5 * (lo + hi), lo + 0.1 * w, hi - 0.1 * w]
        outside = [lo - 0.5, hi + 0.5]
        for a in inside + outside:
            xs.append(x0), angles.append(a), paths.append(iv["path"])
            want_ok.append(a in inside)
    r = simulate_shots(xs, angles)
    got = r.success & (r.path == np.array(paths))
    assert list(got) == want_ok


def test_merge_intervals_splits_on_failures_and_label_changes():
    angles = np.arange(10.0)
    success = np.array([0, 1, 1, 0, 1, 1, 1, 1, 0, 1], dtype=bool)
    paths = np.array(["D", "R", "R", "D", "R", "R", "D", "D", "D", "L"])
    got = [(iv["path"], iv["lo_grid"], iv["hi_grid"], iv["n_grid"])
           for iv in merge_intervals(angles, success, paths)]
    assert got == [("R", 1, 2, 2), ("R", 4, 5, 2), ("D", 6, 7, 2), ("L", 9, 9, 1)]


def test_compute_table_small_sweep_reproduces_the_shipped_edges():
    # 2 start positions x 141 angles on [30, 65] deg: the R interval at x0 = 0 and 15
    t = compute_table(n_x=2, n_angles=141, x_range=(0.0, 15.0), angle_range=(30.0, 65.0),
                      refine_iters=8, verbose=False)
    for x0, ivs in zip(t["x0"], t["intervals"], strict=True):
        r_new = [iv for iv in ivs if iv["path"] == "R" and iv["hi"] - iv["lo"] > 2]
        r_old = [iv for iv in _row(x0) if iv["path"] == "R"]
        assert len(r_new) == len(r_old) == 1
        assert r_new[0]["lo"] == pytest.approx(r_old[0]["lo"], abs=0.02)
        assert r_new[0]["hi"] == pytest.approx(r_old[0]["hi"], abs=0.02)


@pytest.mark.parametrize("kw, name", [(dict(n_x=1), "n_x"), (dict(n_angles=1), "n_angles"),
                                      (dict(refine_iters=-1), "refine_iters")])
def test_compute_table_bad_arguments(kw, name):
    with pytest.raises(ValueError, match=name):
        compute_table(verbose=False, **kw)
