"""The MuJoCo scene agrees with the documented geometry and the chair stands still."""

import mujoco
import numpy as np

from cgp_gpytorch_tasks.grasping import scene as S
from cgp_gpytorch_tasks.grasping.simulate import _sim


def _leg_ends_cm(m, d, k):
    g = m.geom(f"leg{k}").id
    c, r, size = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    top, foot = c + r[:, 2] * size[2], c - r[:, 2] * size[2]
    corners = np.array([c + r @ (np.array([i, j, k2]) * size)
                        for i in (-1, 1) for j in (-1, 1) for k2 in (-1, 1)])
    return top * 100, foot * 100, corners * 100


def test_model_matches_the_constants():
    m = S.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    seat = m.geom("seat")
    assert np.allclose(seat.size[:2] * 100, [S.SEAT_RADIUS_CM, S.SEAT_THICKNESS_CM / 2])
    assert np.isclose((d.geom_xpos[seat.id][2] + seat.size[1]) * 100,
                      S.CHAIR_HEIGHT_CM + S.chair_base_lift_cm())
    obst = m.geom("obstacle")
    assert np.allclose(obst.size[:2] * 100, [S.OBSTACLE_RADIUS_CM, S.OBSTACLE_HEIGHT_CM / 2])
    assert np.isclose(m.body_subtreemass[m.body("chair").id], S.CHAIR_MASS_KG)
    lowest = []
    for k in range(4):
        top, foot, corners = _leg_ends_cm(m, d, k)
        assert np.isclose(np.hypot(*top[:2]), S.LEG_TOP_RADIUS_CM, atol=1e-4)
        assert np.isclose(np.hypot(*foot[:2]), S.LEG_FOOT_RADIUS_CM, atol=1e-4)
        az = np.degrees(np.arctan2(foot[1], foot[0]))
        assert np.isclose(S.wrap180(az - S.leg_azimuths(0.0)[k]), 0.0, atol=1e-6)
        # leg corners: the leg is a square 0.7 cm bar, its outer faces flush with the seat rim
        assert np.hypot(*corners[:, :2].T).max() < S.LEG_FOOT_RADIUS_CM + S.LEG_WIDTH_CM
        lowest.append(corners[:, 2].min())
    assert np.allclose(lowest, 0.0, atol=1e-4)  # all four legs stand on the table
    assert np.isclose(S.leg_axis_radius(0.0), 5.0) and np.isclose(S.leg_axis_radius(10.5), 3.65)


def test_reset_places_chair_and_obstacle():
    sim = _sim()
    sim.reset(20.0, -120.0)
    mujoco.mj_forward(sim.m, sim.d)
    leg0 = sim.d.geom_xpos[sim.legs[0]] * 100
    assert np.isclose(np.degrees(np.arctan2(leg0[1], leg0[0])), 20.0 + 45.0, atol=1e-6)
    o = sim.d.geom_xpos[sim.obstacle] * 100
    assert np.isclose(np.hypot(o[0], o[1]), S.OBSTACLE_DISTANCE_CM)
    assert np.isclose(np.degrees(np.arctan2(o[1], o[0])), -120.0)
    assert np.isclose(o[2], S.OBSTACLE_HEIGHT_CM / 2)


def test_chair_stands_still_without_the_gripper():
    sim = _sim()
    sim.reset(5.0, 90.0)
    sim.set_hand([0.0, 0.0, 40.0], 0.0)  # far above everything
    q0 = sim.d.qpos[sim.chair_qadr:sim.chair_qadr + 7].copy()
    for _ in range(300):
        mujoco.mj_step(sim.m, sim.d)
    q1 = sim.d.qpos[sim.chair_qadr:sim.chair_qadr + 7]
    assert np.abs(q1[:3] - q0[:3]).max() * 100 < 0.05  # < 0.5 mm
    assert np.abs(q1[3:] - q0[3:]).max() < 1e-3
    assert sim.chair_on_table()


def test_xml_text():
    xml = S.scene_xml()
    assert xml.count('type="box" mass') >= 4 and 'model="grasping"' in xml
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.nu == 2 and m.neq == 1 and m.nmocap == 2
