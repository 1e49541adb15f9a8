"""The expert: its modes, its samples and its score."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.object_swiping import (
    INITIAL_POSITIONS_CM,
    Expert,
    ObjectSwipingEnv,
    expert_modes,
)

P0 = np.array(INITIAL_POSITIONS_CM)
S0 = P0.reshape(-1)


def _run(policy, episodes, seed=0):
    env = ObjectSwipingEnv()
    scores = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            obs, _, done, _, info = env.step(policy(obs))
        scores.append(info["score"])
    return np.array(scores, dtype=float)


def test_modes():
    m = expert_modes(S0)
    assert m.shape == (5, 2) and np.allclose(np.linalg.norm(m, axis=1), 8.0)
    assert np.allclose(m, 8.0 * P0 / 15.0)
    s = S0.copy()
    s[2:4] = 0.0
    m, idx = expert_modes(s, return_objects=True)
    assert list(idx) == [0, 2, 3, 4] and np.allclose(m, 8.0 * P0[[0, 2, 3, 4]] / 15.0)
    assert expert_modes(np.zeros(10)).shape == (0, 2)
    # a disturbed object: r is its actual distance, the mode stays 8 cm out on its ray
    s = S0.copy()
    s[0:2] = [1.0, 17.0]
    assert np.allclose(expert_modes(s)[0], 8.0 * np.array([1.0, 17.0]) / np.hypot(1, 17))
    assert np.allclose(Expert(distance_cm=6.0).modes(S0), 6.0 * P0 / 15.0)


def test_samples_are_modes_plus_gaussian_noise():
    e = Expert(noise_cm=0.2)
    s = S0.copy()
    s[6:8] = 0.0  # four objects left
    states = np.tile(s, (2000, 1))
    a, target = e.sample_with_targets(states, rng=np.random.default_rng(0))
    assert a.shape == (2000, 2) and target.shape == (2000,)
    assert set(np.unique(target)) == {0, 1, 2, 4}
    counts = np.bincount(target, minlength=5)
    assert counts[3] == 0 and np.all(np.abs(counts[[0, 1, 2, 4]] - 500) < 90)  # uniform choice
    err = a - expert_modes(s)[np.searchsorted([0, 1, 2, 4], target)]
    assert np.allclose(err.std(axis=0), 0.2, atol=0.02) and np.allclose(err.mean(axis=0), 0, atol=0.02)
    a0 = e.sample(states[:5], rng=np.random.default_rng(1), noise_cm=0.0)
    assert np.allclose(np.linalg.norm(a0, axis=1), 8.0)
    # reproducible with a seed; the empty table keeps the pusher at the centre
    assert np.array_equal(Expert(seed=3).sample(states[:4]), Expert(seed=3).sample(states[:4]))
    a_empty, t_empty = e.sample_with_targets(np.zeros(10))
    assert np.array_equal(a_empty, [0.0, 0.0]) and t_empty == -1
    out = e(S0.astype(np.float32))
    assert out.shape == (2,) and out.dtype == np.float32


def test_the_expert_clears_the_table_and_beats_random_actions():
    expert = _run(Expert(noise_cm=0.2, seed=0), 10)
    assert expert.mean() >= 4.8
    rng = np.random.default_rng(0)
    random = _run(lambda obs: rng.uniform(-10, 10, 2), 10)
    assert 0.8 <= random.mean() <= 3.2  # TASKS.md: about 2/5 for uniformly random actions


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: Expert(noise_cm=-1), "noise_cm"),
        (lambda: Expert(distance_cm="far"), "distance_cm"),
        (lambda: expert_modes(np.zeros(9)), "state"),
        (lambda: expert_modes(np.zeros((2, 10))), "state"),
        (lambda: Expert().sample(np.full(10, np.nan)), "state"),
        (lambda: Expert().sample(S0, rng=0), "rng"),
        (lambda: Expert().sample(S0, noise_cm=-0.1), "noise_cm"),
    ],
)
def test_bad_arguments(call, name):
    with pytest.raises(ValueError, match=name):
        call()
