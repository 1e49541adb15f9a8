"""Demonstration data: shapes, content, determinism and the .npz round trip."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.object_swiping import load_dataset, make_dataset, save_dataset
from cgp_gpytorch_tasks.object_swiping.dataset import dataset_settings
from cgp_gpytorch_tasks.object_swiping.expert import expert_modes


@pytest.fixture(scope="module")
def demo():
    return make_dataset(50, seed=0, return_info=True)


def test_paper_sized_data_set(demo):
    s, a, info = demo
    assert s.shape == (250, 10) and a.shape == (250, 2)
    assert s.dtype == np.float64 and a.dtype == np.float64
    assert np.array_equal(info["episode"], np.repeat(np.arange(50), 5))
    assert np.array_equal(info["step"], np.tile(np.arange(5), 50))
    assert info["scores"].mean() >= 4.8 and info["rewards"].sum() == info["scores"].sum()
    # every episode starts from the fixed layout and loses one object per step
    n_left = (s.reshape(-1, 5, 2) != 0).any(-1).sum(-1)
    assert np.array_equal(n_left[info["step"] == 0], np.full(50, 5))
    assert np.bincount(n_left, minlength=6)[1:].min() >= 40
    # each action lies near the expert's mode towards the object it aimed at
    for i in range(0, 250, 7):
        modes, idx = expert_modes(s[i], return_objects=True)
        j = list(idx).index(info["target"][i])
        assert np.linalg.norm(a[i] - modes[j]) < 1.2
    assert np.all(np.abs(a) <= 10)


def test_determinism():
    s1, a1 = make_dataset(2, seed=5)
    s2, a2 = make_dataset(2, seed=5)
    s3, a3 = make_dataset(2, seed=6)
    assert np.array_equal(s1, s2) and np.array_equal(a1, a2)
    assert not np.array_equal(a1, a3)
    assert s1.shape == (10, 10)


def test_round_trip(tmp_path, demo):
    s, a, info = demo
    settings = dataset_settings(50)
    p = save_dataset(tmp_path / "demo.npz", s, a, seed=0, settings=settings,
                     episode=info["episode"], step=info["step"], rewards=info["rewards"])
    d = load_dataset(p)
    assert np.array_equal(d["states"], s) and np.array_equal(d["actions"], a)
    assert d["seed"] == 0 and d["settings"] == settings and d["settings"]["noise_cm"] == 0.2
    assert np.array_equal(d["episode"], info["episode"]) and np.array_equal(d["step"], info["step"])
    assert np.array_equal(d["rewards"], info["rewards"])
    with np.load(p, allow_pickle=False) as z:  # plain arrays, no pickles
        assert set(z.files) == {"states", "actions", "seed", "settings", "episode", "step", "rewards"}
    d2 = load_dataset(save_dataset(tmp_path / "nos.npz", s, a))
    assert d2["seed"] is None and d2["settings"] == {} and "episode" not in d2


@pytest.mark.parametrize(
    "kwargs, name",
    [(dict(n_episodes=0), "n_episodes"), (dict(n_episodes=1.5), "n_episodes"),
     (dict(seed=-1), "seed"), (dict(noise_cm=-0.1), "noise_cm"), (dict(expert="x"), "expert")],
)
def test_make_dataset_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_dataset(**kwargs)


def test_save_dataset_bad_arguments(tmp_path):
    s, a = np.zeros((5, 10)), np.zeros((5, 2))
    with pytest.raises(ValueError, match="states"):
        save_dataset(tmp_path / "x.npz", s[:, :9], a)
    with pytest.raises(ValueError, match="actions"):
        save_dataset(tmp_path / "x.npz", s, a[:3])
    with pytest.raises(ValueError, match="path"):
        save_dataset(tmp_path / "x.csv", s, a)
    with pytest.raises(ValueError, match="settings"):
        save_dataset(tmp_path / "x.npz", s, a, settings={"f": object()})
    with pytest.raises(ValueError, match="episode"):
        save_dataset(tmp_path / "x.npz", s, a, episode=np.zeros(4))
    with pytest.raises(ValueError, match="seed"):
        save_dataset(tmp_path / "x.npz", s, a, seed=-2)
