"""The success check: hand-placed good and bad grasps, determinism, batches, arguments."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.grasping.expert import candidate_grasps, grasp_radius_cm
from cgp_gpytorch_tasks.grasping.scene import OBSTACLE_DISTANCE_CM, leg_azimuths
from cgp_gpytorch_tasks.grasping.simulate import REASONS, evaluate_grasps, simulate_grasp

FOUR_MODES = (10.0, -170.0)  # both leg pairs within the wrist range, obstacle between legs 1, 2


def leg_grasp(state, k, *, radial=0.0, tangential=0.0, dz=0.0, dyaw=0.0):
    """The expert's noise-free grasp of leg k, shifted in the leg's radial/tangential frame."""
    g = candidate_grasps(state)[0][k].copy()
    az = np.deg2rad(leg_azimuths(state[0])[k])
    u = np.array([np.cos(az), np.sin(az)])
    v = np.array([-u[1], u[0]])
    g[:2] += radial * u + tangential * v
    g[2] += dz
    g[3] += dyaw
    return g


@pytest.mark.parametrize("k", range(4))
def test_good_grasp_on_each_leg_lifts_the_chair(k):
    r = simulate_grasp(FOUR_MODES, leg_grasp(FOUR_MODES, k))
    assert r.success and r.reason == "success" and r.leg == k
    assert 4.0 < r.rise_cm < 6.5  # the hand rises 6 cm


def test_small_errors_within_the_tolerance_still_succeed():
    for kw in (dict(tangential=0.6), dict(tangential=-0.6), dict(radial=0.3), dict(radial=-0.2),
               dict(dz=1.5), dict(dyaw=8.0)):
        r = simulate_grasp(FOUR_MODES, leg_grasp(FOUR_MODES, 1, **kw))
        assert r.success, (kw, r.reason)


@pytest.mark.parametrize(
    "state, k, kw, reason",
    [
        ((10.0, 55.0), 0, {}, "collision_obstacle"),          # obstacle in front of leg 0
        ((10.0, 55.0 + 12.0), 0, {}, "collision_obstacle"),   # ... and 12 deg beside it
        (FOUR_MODES, 0, dict(dz=11.0), "no_leg_enclosed"),     # too high: pads above the seat
        (FOUR_MODES, 0, dict(dz=-2.0), "collision_table"),     # too low: fingertips in the table
        (FOUR_MODES, 0, dict(dyaw=30.0), "collision_chair"),   # wrong yaw: finger hits the seat
        (FOUR_MODES, 0, dict(radial=-0.8), "collision_chair"), # too far in: fingers hit the seat
        (FOUR_MODES, 0, dict(radial=1.5), "no_leg_enclosed"),  # too far out: closes on air
        (FOUR_MODES, 0, dict(tangential=1.3), "collision_chair"),  # finger lands on the leg
        (FOUR_MODES, 0, dict(radial=0.8), "dropped"),          # holds only the leg's outer edge
    ],
)
def test_bad_grasps_fail_for_the_right_reason(state, k, kw, reason):
    r = simulate_grasp(state, leg_grasp(state, k, **kw))
    assert not r.success and r.reason == reason


def test_between_two_legs_encloses_nothing():
    az = np.deg2rad(leg_azimuths(FOUR_MODES[0])[0] + 45.0)
    rg = grasp_radius_cm()
    yaw = np.degrees(az) + 90.0 - 180.0  # tangential closing axis, inside the wrist range
    r = simulate_grasp(FOUR_MODES, [rg * np.cos(az), rg * np.sin(az), 3.0, yaw])
    assert r.reason == "no_leg_enclosed" and r.leg == -1


def test_yaw_beyond_the_wrist_range():
    r = simulate_grasp(FOUR_MODES, [4.0, 0.0, 3.0, 70.0])
    assert r.reason == "yaw_limit" and not r.success


def test_physical_obstacle_window_is_inside_the_expert_rule():
    """The approach corridor meets the obstacle within ~16 deg of a leg; the 10 cm rule removes
    the leg within ~28 deg, so every collision is inside the rule's window."""
    chair = 10.0
    az0 = leg_azimuths(chair)[0]
    hits = []
    for rel in range(0, 36, 1):
        state = (chair, az0 + rel)
        g, _, dist = candidate_grasps(state)
        r = simulate_grasp(state, g[0], lift=False)
        hits.append(r.reason == "collision_obstacle")
        if hits[-1]:
            assert dist[0] < 10.0
        else:
            assert r.reason == "approach_clear"
    hits = np.array(hits)
    assert hits[:16].all() and not hits[17:].any()  # boundary at asin(3.9 / 14) = 16.2 deg
    assert np.isclose(OBSTACLE_DISTANCE_CM, 14.0)


def test_deterministic():
    a = leg_grasp(FOUR_MODES, 2, tangential=0.4, dyaw=3.0)
    r1 = simulate_grasp(FOUR_MODES, a)
    simulate_grasp((-20.0, 30.0), leg_grasp((-20.0, 30.0), 1))  # something else in between
    r2 = simulate_grasp(FOUR_MODES, a)
    assert r1 == r2 and r1.success


def test_evaluate_grasps_matches_single_grasps():
    states = np.array([FOUR_MODES, (10.0, 55.0), (30.0, 75.0)])
    actions = np.array([leg_grasp(FOUR_MODES, 3), leg_grasp((10.0, 55.0), 0),
                        leg_grasp((30.0, 75.0), 2)])
    res = evaluate_grasps(states, actions)
    assert len(res) == 3 and res.cpu_s > 0
    assert list(res.success) == [True, False, True]
    assert list(res.reason) == ["success", "collision_obstacle", "success"]
    assert list(res.leg) == [3, -1, 2]
    assert res.success_rate == pytest.approx(2 / 3)
    assert res.reason_counts() == {"success": 2, "collision_obstacle": 1}
    for i in range(3):
        assert res[i] == simulate_grasp(states[i], actions[i])
    # one state for all actions
    one = evaluate_grasps(FOUR_MODES, np.array([leg_grasp(FOUR_MODES, k) for k in range(2)]))
    assert one.states.shape == (2, 2) and one.success.all()
    assert set(res.reason) <= set(REASONS)


@pytest.mark.parametrize(
    "state, action, name",
    [
        ((0.0,), [4, 0, 3, 0], "state"),
        ((50.0, 0.0), [4, 0, 3, 0], "chair rotation"),
        ((0.0, 190.0), [4, 0, 3, 0], "obstacle rotation"),
        ((0.0, np.nan), [4, 0, 3, 0], "state"),
        ((0.0, 0.0), [4, 0, 3], "action"),
        ((0.0, 0.0), [4, 0, np.inf, 0], "action"),
        ((0.0, 0.0), "abc", "action"),
        ((0.0, 0.0), [[4, 0, 3, 0], [4, 0, 3, 0]], "one state and one action"),
    ],
)
def test_bad_arguments(state, action, name):
    with pytest.raises(ValueError, match=name):
        simulate_grasp(state, action)


def test_evaluate_grasps_bad_lengths():
    with pytest.raises(ValueError, match="same length"):
        evaluate_grasps(np.zeros((3, 2)), np.zeros((2, 4)))
