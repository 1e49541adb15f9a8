"""Simulator of the ball-shooting task: geometry, known shots, consistency of the code paths."""

import mujoco
import numpy as np
import pytest

from cgp_gpytorch_tasks.ball_shooting import simulate as sim
from cgp_gpytorch_tasks.ball_shooting.simulate import simulate_shot, simulate_shots


def _geom(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def test_xml_matches_the_constants_and_the_spec():
    m = sim.load_model()
    assert m.opt.timestep == pytest.approx(1e-3)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    ball = _geom(m, "ball")
    assert m.geom_size[ball][0] == pytest.approx(sim.BALL_RADIUS_CM / 100)
    assert m.body_mass[m.geom_bodyid[ball]] == pytest.approx(0.1)
    assert np.allclose(m.dof_damping, 0.18)
    obst = _geom(m, "obstacle")
    assert m.geom_size[obst][0] == pytest.approx(sim.OBSTACLE_RADIUS_CM / 100)
    assert m.geom_pos[obst][:2] == pytest.approx(np.array(sim.OBSTACLE_CENTER_CM) / 100)
    assert m.geom_solref[obst] == pytest.approx([0.004, 1.0])
    right = _geom(m, "wall_right")
    inner = m.geom_pos[right][0] - m.geom_size[right][0]
    assert inner == pytest.approx(sim.ARENA_HALF_CM / 100)
    assert m.geom_condim[right] == 1
    assert m.geom_solref[right] == pytest.approx([-200000, -30])
    target = _geom(m, "target")
    assert m.geom_pos[target][:2] == pytest.approx(np.array(sim.TARGET_CENTER_CM) / 100)
    assert 2 * m.geom_size[target][:2] == pytest.approx(np.array(sim.TARGET_SIZE_CM) / 100)
    assert m.geom_contype[target] == 0 and m.geom_conaffinity[target] == 0


def test_straight_up_from_the_centre_hits_the_obstacle():
    r = simulate_shot(0.0, 90.0, return_trajectory=True)
    assert not r.success and r.hit_obstacle and r.path == "D"
    # the shot ended when the ball touched the obstacle (centre distance < 3.5 cm), ~64 ms in
    d = np.hypot(*(r.trajectory[-1] - np.array(sim.OBSTACLE_CENTER_CM)))
    assert d < sim.BALL_RADIUS_CM + sim.OBSTACLE_RADIUS_CM
    assert r.steps < 100


@pytest.mark.parametrize("x0, angle, path", [(0.0, 41.3, "R"), (0.0, 138.7, "L"), (10.0, 103.0, "D")])
def test_known_successful_shots(x0, angle, path):
    r = simulate_shot(x0, angle, return_trajectory=True)
    assert r.success and not r.hit_obstacle and r.path == path
    tr = r.trajectory
    assert tr.shape == (r.steps + 1, 2)
    assert tr[0] == pytest.approx([x0, sim.START_Y_CM])
    # stopped early, with the ball centre in the target rectangle
    assert r.steps < round(sim.HORIZON_S / 1e-3)
    assert abs(tr[-1, 0]) <= 3.0 and 22.0 <= tr[-1, 1] <= 25.0
    # elastic walls: the ball stays inside (penetration below 3.2 mm)
    assert np.abs(tr).max() <= sim.ARENA_HALF_CM - sim.BALL_RADIUS_CM + 0.32


def test_a_miss_runs_to_the_horizon_and_keeps_its_path_label():
    r = simulate_shot(0.0, 60.0)
    assert not r.success and not r.hit_obstacle and r.path == "R"
    assert r.steps == round(sim.HORIZON_S / 1e-3)
    assert r.duration == pytest.approx(sim.HORIZON_S)


def test_mirror_symmetry():
    x0 = np.array([3.0, 7.0, 12.0, 5.0])
    ang = np.array([45.0, 100.0, 50.0, 141.0])
    a = simulate_shots(x0, ang, return_trajectory=True)
    b = simulate_shots(-x0, 180.0 - ang, return_trajectory=True)
    swap = {"R": "L", "L": "R", "D": "D", "other": "other"}
    assert list(a.success) == list(b.success)
    assert [swap[p] for p in a.path] == list(b.path)
    for ta, tb in zip(a.trajectories, b.trajectories, strict=True):
        assert ta.shape == tb.shape
        assert np.allclose(ta[:, 0], -tb[:, 0], atol=1e-6) and np.allclose(ta[:, 1], tb[:, 1])


def test_single_batch_order_and_backends_agree():
    rng = np.random.default_rng(1)
    x0 = rng.uniform(-15, 15, 6)
    ang = rng.uniform(30, 150, 6)
    batch = simulate_shots(x0, ang, return_trajectory=True)
    rev = simulate_shots(x0[::-1], ang[::-1], return_trajectory=True)
    loop = simulate_shots(x0[:3], ang[:3], backend="loop", return_trajectory=True)
    for i in range(6):
        one = simulate_shot(x0[i], ang[i], return_trajectory=True)
        j = 5 - i
        for other in (batch[i], rev[j]) + ((loop[i],) if i < 3 else ()):
            assert (one.success, one.hit_obstacle, one.path, one.steps) == (
                other.success, other.hit_obstacle, other.path, other.steps)
            assert np.array_equal(one.trajectory, other.trajectory)


def test_blocks_and_chunks_do_not_change_outcomes():
    x0 = np.array([0.0, 0.0, 5.0, 10.0, -7.0])
    ang = np.array([41.3, 90.0, 95.4, 60.0, 36.7])
    ref = simulate_shots(x0, ang)
    other = simulate_shots(x0, ang, block_size=2, chunk_steps=37)
    assert list(ref.success) == list(other.success) and list(ref.path) == list(other.path)
    assert list(ref.steps) == list(other.steps)
    assert list(ref.success) == [True, False, True, False, True]


def test_broadcasting_and_column_inputs():
    r = simulate_shots(np.array([[0.0], [5.0]]), np.array([[41.3], [95.4]]))
    assert len(r) == 2 and r.success.all()
    r = simulate_shots(5.0, [44.0, 95.4, 141.0])
    assert list(r.path) == ["R", "D", "L"] and r.success.all()
    assert r.success_rate == 1.0


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(x0=np.nan, angle=90.0), "x0"),
        (dict(x0=30.0, angle=90.0), "x0"),
        (dict(x0=0.0, angle="up"), "angle"),
        (dict(x0=[0.0, 1.0], angle=[1.0, 2.0, 3.0]), "broadcast"),
        (dict(x0=0.0, angle=90.0, speed=-1.0), "speed"),
        (dict(x0=0.0, angle=90.0, horizon=0.0), "horizon"),
        (dict(x0=0.0, angle=90.0, backend="gpu"), "backend"),
        (dict(x0=0.0, angle=90.0, nthread=0), "nthread"),
    ],
)
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        simulate_shots(**kwargs)


def test_simulate_shot_rejects_arrays():
    with pytest.raises(ValueError, match="scalars"):
        simulate_shot(np.array([0.0, 1.0]), 90.0)
