"""Demonstration data: shapes, determinism, content and the .npz round trip."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.grasping.dataset import (
    load_dataset,
    make_dataset,
    sample_states,
    save_dataset,
)
from cgp_gpytorch_tasks.grasping.expert import Expert, modes


@pytest.fixture(scope="module")
def data():
    return make_dataset(2000, seed=0)


def test_shapes_ranges_and_determinism(data):
    s, a = data["states"], data["actions"]
    assert s.shape == (2000, 2) and a.shape == (2000, 4)
    assert s.dtype == np.float64 and a.dtype == np.float64
    assert data["legs"].shape == (2000,) and data["num_modes"].shape == (2000,)
    assert s[:, 0].min() >= -45 and s[:, 0].max() < 45 and s[:, 1].min() >= -180
    assert s[:, 1].max() < 180 and s[:, 0].std() > 20 and s[:, 1].std() > 90
    assert np.abs(a[:, 3]).max() <= 67.5 and 2 < a[:, 2].mean() < 4
    d2 = make_dataset(2000, seed=0)
    assert np.array_equal(d2["states"], s) and np.array_equal(d2["actions"], a)
    assert not np.array_equal(make_dataset(50, seed=1)["states"], s[:50])
    assert data["seed"] == 0 and data["settings"]["n"] == 2000
    assert data["settings"]["exclusion_radius_cm"] == 10.0


def test_actions_are_noisy_modes_and_all_counts_occur(data):
    counts = np.bincount(data["num_modes"], minlength=5)
    assert counts[0] == 0 and np.all(counts[1:] > 200)
    for i in range(0, 2000, 97):
        g, legs = modes(data["states"][i], return_legs=True)
        assert data["legs"][i] in legs and len(legs) == data["num_modes"][i]
        err = data["actions"][i] - g[list(legs).index(data["legs"][i])]
        assert np.all(np.abs(err) < [0.6, 0.6, 1.2, 6.0])


def test_round_trip(tmp_path, data):
    p = save_dataset(tmp_path / "demo.npz", data)
    d = load_dataset(p)
    for key in ("states", "actions", "legs", "num_modes"):
        assert np.array_equal(d[key], data[key])
    assert d["seed"] == 0 and d["settings"] == data["settings"]
    with np.load(p, allow_pickle=False) as z:  # plain arrays, no pickles
        assert set(z.files) == {"states", "actions", "legs", "num_modes", "seed", "settings"}
    d2 = load_dataset(save_dataset(tmp_path / "kw.npz", states=data["states"][:5],
                                   actions=data["actions"][:5]))
    assert d2["seed"] is None and d2["settings"] == {} and "legs" not in d2
    assert np.array_equal(d2["states"], data["states"][:5])


def test_custom_expert_settings_are_stored():
    d = make_dataset(10, seed=3, expert=Expert(noise_xy_cm=0.0, exclusion_radius_cm=8.0))
    assert d["settings"]["noise_xy_cm"] == 0.0 and d["settings"]["exclusion_radius_cm"] == 8.0


@pytest.mark.parametrize(
    "kwargs, name",
    [(dict(n=0), "n"), (dict(n=2.5), "n"), (dict(seed=-1), "seed"), (dict(seed=True), "seed"),
     (dict(expert="expert"), "expert")],
)
def test_make_dataset_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_dataset(**kwargs)


def test_save_dataset_bad_arguments(tmp_path):
    d = make_dataset(5, seed=0)
    s, a = d["states"], d["actions"]
    with pytest.raises(ValueError, match="states"):
        save_dataset(tmp_path / "x.npz", states=s[:, 0], actions=a)
    with pytest.raises(ValueError, match="actions"):
        save_dataset(tmp_path / "x.npz", states=s, actions=a[:, :3])
    with pytest.raises(ValueError, match="required"):
        save_dataset(tmp_path / "x.npz", states=s)
    with pytest.raises(ValueError, match="path"):
        save_dataset(tmp_path / "x.csv", d)
    with pytest.raises(ValueError, match="settings"):
        save_dataset(tmp_path / "x.npz", d, settings={"f": object()})
    with pytest.raises(ValueError, match="legs"):
        save_dataset(tmp_path / "x.npz", d, legs=np.zeros(5))
    with pytest.raises(ValueError, match="seed"):
        save_dataset(tmp_path / "x.npz", d, seed=-3)
    with pytest.raises(ValueError, match="rng"):
        sample_states(3, rng=0)
