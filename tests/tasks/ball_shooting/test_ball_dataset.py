"""Demonstration data and the expert's branches."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.ball_shooting.dataset import (
    expert_branches,
    load_dataset,
    make_dataset,
    save_dataset,
)
from cgp_gpytorch_tasks.ball_shooting.expert import Expert
from cgp_gpytorch_tasks.ball_shooting.simulate import simulate_shots


def test_shapes_range_and_determinism():
    s, a = make_dataset(100, seed=0)
    assert s.shape == (100, 1) and a.shape == (100, 1)
    assert s.dtype == np.float64 and a.dtype == np.float64
    assert s.min() >= -15 and s.max() <= 15 and s.std() > 7
    s2, a2 = make_dataset(100, seed=0)
    s3, a3 = make_dataset(100, seed=1)
    assert np.array_equal(s, s2) and np.array_equal(a, a2)
    assert not np.array_equal(s, s3)


def test_demonstrations_succeed_and_cover_the_modes():
    s, a, paths = make_dataset(100, seed=0, noise_deg=1.0, return_paths=True)
    r = simulate_shots(s, a)
    assert r.success.mean() >= 0.97
    assert set(paths) == {"R", "L", "D"}


def test_zero_noise_gives_mode_centres():
    e = Expert()
    s, a = make_dataset(20, seed=5, noise_deg=0.0, expert=e)
    for x, y in zip(s[:, 0], a[:, 0], strict=True):
        assert min(abs(c - y) for c in e.centres(x)) < 1e-9


def test_round_trip(tmp_path):
    s, a, paths = make_dataset(30, seed=2, return_paths=True)
    settings = {"n": 30, "noise_deg": 1.0, "x_range": [-15, 15]}
    p = save_dataset(tmp_path / "demo.npz", s, a, seed=2, settings=settings, paths=paths)
    d = load_dataset(p)
    assert np.array_equal(d["states"], s) and np.array_equal(d["actions"], a)
    assert d["seed"] == 2 and d["settings"] == settings
    assert list(d["paths"]) == list(paths)
    d2 = load_dataset(save_dataset(tmp_path / "nos.npz", s, a))
    assert d2["seed"] is None and d2["settings"] == {} and "paths" not in d2


@pytest.mark.parametrize(
    "kwargs, name",
    [(dict(n=0), "n"), (dict(n=2.5), "n"), (dict(seed=-1), "seed"),
     (dict(noise_deg=-0.1), "noise_deg"), (dict(x_range=(-20, 15)), "x_range")],
)
def test_make_dataset_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_dataset(**kwargs)


def test_save_dataset_bad_arguments(tmp_path):
    s, a = make_dataset(5, seed=0)
    with pytest.raises(ValueError, match="states"):
        save_dataset(tmp_path / "x.npz", s[:, 0], a)
    with pytest.raises(ValueError, match="actions"):
        save_dataset(tmp_path / "x.npz", s, a[:3])
    with pytest.raises(ValueError, match="path"):
        save_dataset(tmp_path / "x.csv", s, a)
    with pytest.raises(ValueError, match="settings"):
        save_dataset(tmp_path / "x.npz", s, a, settings={"f": object()})


def test_expert_branches():
    b = expert_branches(np.linspace(-15, 15, 121))
    assert b.labels == ["R", "L", "D"]
    x = b.x

    def at(key, xv):
        return b.centre[key][np.argmin(np.abs(x - xv))]

    assert np.isnan(at("D", 0.0)) and not np.isnan(at("D", 5.0)) and not np.isnan(at("D", -5.0))
    assert np.isnan(at("L", 10.0)) and np.isnan(at("R", -10.0))
    # the direct branch jumps across the obstacle: left of it < 90 deg, right of it > 90 deg
    assert at("D", -5.0) < 90 < at("D", 5.0)
    ok = ~np.isnan(b.centre["R"])
    assert np.all(b.lo["R"][ok] < b.centre["R"][ok]) and np.all(b.centre["R"][ok] < b.hi["R"][ok])
    assert np.all(np.diff(b.centre["R"][ok]) > 0)  # R centre increases with x0
