"""The expert: mode counts at known states, their frequencies, sampling and success."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.grasping.dataset import sample_states
from cgp_gpytorch_tasks.grasping.expert import (
    Expert,
    candidate_grasps,
    mode_count_probabilities,
    modes,
    nearest_candidates,
    num_modes,
)
from cgp_gpytorch_tasks.grasping.scene import YAW_LIMIT_DEG, leg_azimuths, wrap180
from cgp_gpytorch_tasks.grasping.simulate import evaluate_grasps, simulate_grasp

# (state, legs that remain): chair_rot in [-22.5, 22.5] -> both leg pairs in the wrist range,
# chair_rot > 22.5 -> only legs 0/2, chair_rot < -22.5 -> only legs 1/3
KNOWN = [
    ((10.0, -170.0), [0, 1, 2, 3]),  # obstacle between legs 1 and 2
    ((10.0, 55.0), [1, 2, 3]),       # obstacle in front of leg 0
    ((30.0, -170.0), [0, 2]),        # wrist: only legs 0, 2
    ((30.0, 75.0), [2]),             # ... and the obstacle in front of leg 0
    ((-30.0, 0.0), [1, 3]),          # wrist: only legs 1, 3
    ((-30.0, -75.0), [1]),           # ... and the obstacle in front of leg 3
]


@pytest.mark.parametrize("state, legs", KNOWN)
def test_mode_counts_at_known_states(state, legs):
    g, lg = modes(state, return_legs=True)
    assert list(lg) == legs and g.shape == (len(legs), 4)
    assert num_modes(state)[0] == len(legs)
    az = leg_azimuths(state[0])[lg]
    # tangential closing axis (modulo 180), inside the wrist range, 3 cm above the table
    assert np.allclose(wrap180(2 * (g[:, 3] - az - 90.0)), 0.0, atol=1e-9)
    assert np.all(np.abs(g[:, 3]) <= YAW_LIMIT_DEG) and np.allclose(g[:, 2], 3.0)
    assert np.allclose(np.degrees(np.arctan2(g[:, 1], g[:, 0])), az)


def test_threshold_is_an_argument():
    # with a 5 cm circle the obstacle in front of leg 0 (9.3 cm away) no longer removes it
    assert len(modes((10.0, 55.0), exclusion_radius_cm=5.0)) == 4
    assert len(modes((10.0, 55.0), exclusion_radius_cm=0.0)) == 4
    with pytest.raises(ValueError, match="exclusion_radius_cm"):
        modes((10.0, 55.0), exclusion_radius_cm=-1.0)


def test_mode_count_frequencies():
    states = sample_states(4000, np.random.default_rng(0))
    n = num_modes(states)
    p = mode_count_probabilities()
    assert set(np.unique(n)) == {1, 2, 3, 4}
    assert sum(p.values()) == pytest.approx(1.0)
    for k in (1, 2, 3, 4):
        assert abs(np.mean(n == k) - p[k]) < 0.03, k
        assert p[k] > 0.1


def test_distance_rule_alone_gives_only_two_adjacent_counts():
    """Why the wrist limit is part of the task: without it a fixed-distance obstacle leaves 3 or
    4 legs, never 1 or 2."""
    counts = set()
    for c in np.linspace(-45, 44, 12):
        for o in np.linspace(-180, 179, 90):
            _, _, dist = candidate_grasps((c, o))
            counts.add(int(np.sum(dist >= 10.0)))
    assert counts == {3, 4}


def test_zero_noise_gives_the_modes_and_choice_is_uniform():
    e = Expert(noise_xy_cm=0, noise_z_cm=0, noise_yaw_deg=0)
    state = KNOWN[0][0]
    states = np.repeat(np.array([state]), 400, axis=0)
    a, legs = e.sample_with_legs(states, rng=np.random.default_rng(3))
    g = modes(state)
    assert np.allclose(a, g[legs])
    counts = np.bincount(legs, minlength=4)
    assert counts.min() > 70 and counts.max() < 130


def test_noise_levels():
    e = Expert(noise_xy_cm=0.1, noise_z_cm=0.2, noise_yaw_deg=1.0)
    state = KNOWN[3][0]  # one mode
    a = e.sample(np.repeat(np.array([state]), 2000, axis=0), rng=np.random.default_rng(4))
    d = a - modes(state)[0]
    assert np.allclose(d.std(0), [0.1, 0.1, 0.2, 1.0], rtol=0.1)
    assert np.allclose(d.mean(0), 0, atol=0.06)


def test_expert_succeeds_in_the_simulator():
    rng = np.random.default_rng(7)
    states = np.concatenate([sample_states(36, rng), [s for s, _ in KNOWN[:4]]])
    e = Expert(seed=0)
    res = evaluate_grasps(states, e.sample(states))
    assert res.success_rate >= 0.95, res.reason_counts()


def test_candidates_outside_the_rule_never_touch_the_obstacle():
    rng = np.random.default_rng(11)
    for s in sample_states(60, rng):
        g, yaw_ok, dist = candidate_grasps(s)
        for k in np.nonzero(yaw_ok & (dist >= 10.0))[0]:
            assert simulate_grasp(s, g[k], lift=False).reason == "approach_clear"


def test_policy_call_and_seed():
    obs = np.array([10.0, -170.0], np.float32)
    a1, a2 = Expert(seed=5)(obs), Expert(seed=5)(obs)
    assert a1.shape == (4,) and a1.dtype == np.float32 and np.array_equal(a1, a2)
    assert not np.array_equal(a1, Expert(seed=6)(obs))


def test_yaw_stays_in_the_wrist_range():
    e = Expert(noise_yaw_deg=5.0)
    a = e.sample(np.repeat([[22.4, 180.0]], 200, axis=0), rng=np.random.default_rng(0))
    assert np.abs(a[:, 3]).max() <= YAW_LIMIT_DEG


@pytest.mark.parametrize(
    "kwargs, name",
    [(dict(noise_xy_cm=-1), "noise_xy_cm"), (dict(noise_z_cm=np.nan), "noise_z_cm"),
     (dict(noise_yaw_deg="a"), "noise_yaw_deg"), (dict(exclusion_radius_cm=-2),
                                                   "exclusion_radius_cm")],
)
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Expert(**kwargs)


def test_bad_sample_arguments():
    e = Expert()
    with pytest.raises(ValueError, match="rng"):
        e.sample([0.0, 0.0], rng=np.random.RandomState(0))
    with pytest.raises(ValueError, match="chair rotation"):
        e.sample([60.0, 0.0])
    with pytest.raises(ValueError, match="state"):
        candidate_grasps(np.zeros((2, 2)))


def test_nearest_candidates_tell_mode_errors_from_precision_errors():
    state = (30.0, 75.0)  # legs 0 (obstacle), 1, 3 (wrist) removed; leg 2 offered
    grasps, yaw_ok, dist = candidate_grasps(state)
    assert not yaw_ok[1] and not yaw_ok[3] and dist[0] < 10.0
    offset = np.array([0.6, -0.8, 0.5, 7.0])  # 1 cm off in x-y, 0.5 cm in z, 7 deg in yaw
    actions = grasps + offset
    actions[3, 3] = grasps[3, 3] - 178.0  # the yaw is a line: -178 deg is 2 deg off
    near = nearest_candidates(np.tile(state, (4, 1)), actions)
    assert list(near["leg"]) == [0, 1, 2, 3]
    assert list(near["kind"]) == ["obstacle", "yaw", "expert", "yaw"]
    assert np.allclose(near["miss_xy_cm"], 1.0) and np.allclose(near["miss_z_cm"], 0.5)
    assert np.allclose(near["miss_yaw_deg"], [7.0, 7.0, 7.0, 2.0])
    # the expert's own grasps are all nearest a leg it offers, within its noise
    states = sample_states(200, np.random.default_rng(1))
    expert = nearest_candidates(states, Expert().sample(states, rng=np.random.default_rng(2)))
    assert set(expert["kind"]) == {"expert"} and expert["miss_xy_cm"].max() < 1.0
    with pytest.raises(ValueError, match="actions"):
        nearest_candidates(np.tile(state, (4, 1)), actions[:3])
    with pytest.raises(ValueError, match="actions"):
        nearest_candidates(state, [0.0, 0.0, np.nan, 0.0])
