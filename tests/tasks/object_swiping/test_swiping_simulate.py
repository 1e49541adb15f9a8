"""The MuJoCo scene and the swipe step."""

import mujoco
import numpy as np
import pytest

from cgp_gpytorch_tasks.object_swiping import simulate as S
from cgp_gpytorch_tasks.object_swiping.simulate import (
    INITIAL_POSITIONS_CM,
    load_model,
    minimum_jerk,
    pusher_reference,
    simulate_swipe,
    simulate_swipes,
)

P0 = np.array(INITIAL_POSITIONS_CM)


def _toward(k, d=8.0, positions=P0):
    return d * positions[k] / np.linalg.norm(positions[k])


def _bisector(k, d=8.0):
    th = np.deg2rad(S.OBJECT_ANGLES_DEG[k] + 36.0)
    return d * np.array([np.cos(th), np.sin(th)])


def test_xml_agrees_with_the_constants():
    m = load_model(sleep=False)
    assert m.opt.timestep == 0.001
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    table = m.geom("table")
    assert table.type == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert np.allclose(table.size[:2], [0.20, 0.095]) and np.isclose(table.pos[2], 0.095)
    assert np.isclose(table.pos[2] + table.size[1], S.TABLE_HEIGHT_CM / 100)
    for k in range(5):
        g = m.geom(f"object{k}")
        b = int(g.bodyid[0])
        assert g.type == mujoco.mjtGeom.mjGEOM_CYLINDER
        assert np.allclose(g.size[:2], [S.OBJECT_RADIUS_CM / 100, S.OBJECT_HEIGHT_CM / 200])
        assert np.isclose(m.body_mass[b], S.OBJECT_MASS_KG)
        assert m.jnt_type[m.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE
        assert np.allclose(m.body_pos[b][:2] * 100, P0[k], atol=1e-5)
        assert np.isclose(g.friction[0], 0.3) and np.allclose(g.solref, [0.004, 1])
        assert np.isclose(np.linalg.norm(P0[k]), 15.0)
    ang = np.rad2deg(np.arctan2(P0[:, 1], P0[:, 0])) % 360
    assert np.allclose(np.diff(ang) % 360, 72.0)
    pusher = m.geom("pusher")
    pb = int(pusher.bodyid[0])
    assert np.allclose(pusher.size[:2], [0.06, 0.02]) and np.isclose(m.body_mass[pb], 2)
    bottom = m.body_pos[pb][2] - pusher.size[1]
    assert np.isclose(bottom - S.TABLE_HEIGHT_CM / 100, 0.001)
    assert [int(m.joint(j).type[0]) for j in ("pusher_x", "pusher_y")] == [mujoco.mjtJoint.mjJNT_SLIDE] * 2
    assert np.allclose(m.actuator_gainprm[:, 0], 2e4) and np.allclose(m.actuator_biasprm[:, 1:3], [-2e4, -400])

    def collide(a, b):
        a, b = m.geom(a), m.geom(b)
        return bool((a.contype[0] & b.conaffinity[0]) or (b.contype[0] & a.conaffinity[0]))

    assert not collide("pusher", "table") and not collide("pusher", "floor")
    assert collide("pusher", "object0") and collide("object0", "table")
    assert collide("object0", "object1") and collide("object0", "floor")
    assert load_model(sleep=True).opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP
    assert not m.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP


def test_minimum_jerk_reference():
    assert minimum_jerk(0.0) == 0.0 and minimum_jerk(1.0) == 1.0 and minimum_jerk(0.5) == 0.5
    t = np.array([0.0, 0.06, 0.12, 0.22, 0.32, 0.5, 0.72])
    ref = pusher_reference([8.0, -4.0], t)
    assert np.allclose(ref[[0, 4, 5, 6]], 0.0) and np.allclose(ref[2], [8.0, -4.0])
    assert np.allclose(ref[1], [4.0, -2.0]) and np.allclose(ref[3], [4.0, -2.0])


@pytest.mark.parametrize("k", range(5))
def test_expert_direction_swipes_exactly_that_object(k):
    r = simulate_swipe(P0, _toward(k))
    expected = np.arange(5) == k
    assert np.array_equal(r.fallen, expected) and r.n_fallen == 1
    assert np.array_equal(r.remaining, ~expected)
    assert np.all(r.positions[k] == 0.0)
    assert np.allclose(r.positions[~expected], P0[~expected], atol=0.01)


@pytest.mark.parametrize("sleep", [True, False])
def test_the_swipe_moves_the_pusher_out_and_back_and_the_scene_settles(sleep):
    r = simulate_swipe(P0, _toward(2), return_trajectory=True, sleep=sleep)
    tr = r.trajectory
    assert tr["time"].shape == (721,) and tr["pusher"].shape == (721, 2)
    assert tr["objects"].shape == (721, 5, 3)
    reach = np.linalg.norm(tr["pusher"], axis=1)
    assert 7.8 < reach.max() <= 8.05  # the servo follows the 8 cm reference closely
    lag = tr["time"][reach.argmax()] - S.OUT_TIME_S
    assert 0 <= lag < 0.04  # the critically damped servo (10 ms time constant) lags a little
    assert np.linalg.norm(tr["pusher"][-1]) < 0.01  # back at the centre
    obj = tr["objects"]
    assert obj[-1, 2, 2] < -10  # object 2 lies on the floor, 19 cm below the table top
    speed = np.linalg.norm(obj[-1] - obj[-2], axis=-1) / 0.001  # cm/s
    assert np.all(speed[r.remaining] < 0.1)  # the objects left are at rest


@pytest.mark.parametrize("k", range(5))
def test_an_action_on_the_bisector_knocks_nothing_off(k):
    for d in (8.0, 10.0):
        r = simulate_swipe(P0, _bisector(k, d))
        assert r.n_fallen == 0 and r.remaining.all()
        assert np.allclose(r.positions, P0, atol=0.05)


def test_removed_objects_stay_removed_and_reach_matters():
    state = P0.copy()
    state[[0, 3]] = 0.0
    r = simulate_swipe(state, _toward(0))  # aims at an empty spot
    assert r.n_fallen == 0 and np.array_equal(r.remaining, [False, True, True, False, True])
    assert np.all(r.positions[[0, 3]] == 0.0)
    short = simulate_swipe(P0, _toward(1, d=4.0))  # the pusher's edge stops at 10 cm < 12 cm
    assert short.n_fallen == 0 and np.allclose(short.positions, P0, atol=0.01)


def test_batch_loop_and_sleep_agree():
    rng = np.random.default_rng(0)
    acts = np.vstack([rng.uniform(-10, 10, (5, 2)), _toward(3), _bisector(1)])
    batch = simulate_swipes(P0, acts, block_size=3)
    rev = simulate_swipes(P0, acts[::-1])
    assert np.array_equal(batch.positions, rev.positions[::-1])
    loop = simulate_swipes(P0, acts[:3], backend="loop")
    assert np.array_equal(loop.positions, batch.positions[:3])
    threads = simulate_swipes(P0, acts[:4], nthread=2)
    assert np.array_equal(threads.positions, batch.positions[:4])
    awake = simulate_swipes(P0, acts, sleep=False)
    assert np.array_equal(awake.fallen, batch.fallen)
    assert np.abs(awake.positions - batch.positions).max() < 0.2
    assert batch.fallen.any() and (~batch.fallen).all(axis=1).any()
    one = simulate_swipe(P0, acts[0])
    assert np.array_equal(one.positions, batch.positions[0]) and len(batch) == len(acts)


@pytest.mark.parametrize(
    "positions, action, name",
    [
        (np.zeros((4, 2)), [0, 8], "positions"),
        (np.full((5, 2), np.nan), [0, 8], "positions"),
        (np.vstack([[0, 21.0], P0[1:]]), [0, 8], "off the table"),
        (np.vstack([[0, 5.0], P0[1:]]), [0, 8], "overlaps the pusher"),
        (np.vstack([P0[1] + [0, 1.0], P0[1:]]), [0, 8], "overlap"),
        (P0, [0, 8, 1], "action"),
        (P0, [np.inf, 0], "action"),
        (P0, [0, 25.0], "action"),
    ],
)
def test_bad_arguments(positions, action, name):
    with pytest.raises(ValueError, match=name):
        simulate_swipe(positions, action)


def test_bad_keyword_arguments():
    with pytest.raises(ValueError, match="backend"):
        simulate_swipe(P0, [0, 8], backend="gpu")
    with pytest.raises(ValueError, match="nthread"):
        simulate_swipe(P0, [0, 8], nthread=0)
    with pytest.raises(ValueError, match="block_size"):
        simulate_swipes(P0, [0, 8], block_size=0)
    with pytest.raises(ValueError, match="remaining"):
        simulate_swipe(P0, [0, 8], remaining=[True, False])
    with pytest.raises(ValueError, match="actions"):
        simulate_swipes(np.stack([P0, P0, P0]), np.zeros((2, 2)))
