"""The Gymnasium environment cgp/Grasping-v0."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cgp_gpytorch_tasks.grasping as tg
from cgp_gpytorch_tasks.grasping import GraspingEnv, modes


def test_registered_and_spaces():
    assert tg.ENV_ID == "cgp/Grasping-v0" and tg.ENV_ID in gym.registry
    env = gym.make(tg.ENV_ID)
    assert isinstance(env.unwrapped, GraspingEnv)
    o, a = env.observation_space, env.action_space
    assert o.shape == (2,) and o.dtype == np.float32
    assert list(o.low) == [-45, -180] and list(o.high) == [45, 180]
    assert a.shape == (4,) and a.dtype == np.float32
    assert list(a.low) == [-20, -20, 0, -67.5] and list(a.high) == [20, 20, 20, 67.5]
    env.close()


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_check_env(render_mode):
    env = GraspingEnv(render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker recommends a [-1, 1] action box
        check_env(env, skip_render_check=render_mode is None)


def test_one_grasp_episode_reward_and_info():
    env = GraspingEnv()
    obs, info = env.reset(seed=0, options={"state": (10.0, -170.0)})
    assert obs.dtype == np.float32 and np.array_equal(obs, [10.0, -170.0])
    assert info["num_modes"] == 4
    good = modes((10.0, -170.0))[2].astype(np.float32)
    obs2, reward, terminated, truncated, info = env.step(good)
    assert (reward, terminated, truncated) == (1.0, True, False)
    assert info["success"] and info["reason"] == "success" and info["leg"] == 2
    assert info["rise_cm"] > 4 and np.array_equal(obs2, obs)
    assert set(info) >= {"success", "reason", "leg", "state", "action", "num_modes"}
    with pytest.raises(RuntimeError, match="reset"):
        env.step(good)
    env.reset(options={"state": (10.0, 55.0)})  # obstacle in front of leg 0
    bad = modes((10.0, -170.0))[0]  # leg 0's grasp (the chair has the same rotation)
    _, reward, _, _, info = env.step(bad)
    assert reward == 0.0 and info["reason"] == "collision_obstacle" and info["leg"] == -1
    assert info["num_modes"] == 3


def test_step_before_reset_and_bad_arguments():
    env = GraspingEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4, np.float32))
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([0, 0, np.nan, 0], np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": (60.0, 0.0)})
    with pytest.raises(ValueError, match="render_mode"):
        GraspingEnv(render_mode="human")


def test_actions_outside_the_box_are_clipped():
    env = GraspingEnv()
    env.reset(options={"state": (10.0, -170.0)})
    *_, info = env.step(np.array([30.0, -3.0, 3.0, 80.0], np.float32))
    assert info["action"][0] == 20.0 and info["action"][3] == 67.5
    assert not info["success"]


def test_deterministic_under_a_seed():
    def episode(seed):
        env = gym.make(tg.ENV_ID)
        obs, _ = env.reset(seed=seed)
        out = env.step(tg.Expert(seed=0)(obs))
        env.close()
        return obs, out[1], out[4]

    o1, r1, i1 = episode(11)
    o2, r2, i2 = episode(11)
    o3, _, _ = episode(12)
    assert np.array_equal(o1, o2) and r1 == r2 and i1 == i2
    assert not np.array_equal(o1, o3)
    env = GraspingEnv()
    env.reset(seed=0)
    s = np.array([env.reset()[0] for _ in range(400)])
    assert s[:, 0].min() >= -45 and s[:, 0].max() <= 45 and s[:, 0].std() > 20
    assert s[:, 1].min() >= -180 and s[:, 1].max() <= 180 and s[:, 1].std() > 80


def test_expert_in_the_env():
    env = gym.make(tg.ENV_ID)
    expert = tg.Expert(seed=0)
    total = 0.0
    for k in range(10):
        obs, _ = env.reset(seed=100 + k)
        total += env.step(expert(obs))[1]
    assert total >= 9


def test_render_rgb_array():
    env = GraspingEnv(render_mode="rgb_array")
    env.reset(options={"state": (10.0, -170.0)})
    before = env.render()
    env.step(modes((10.0, -170.0))[1])
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    green = np.all(img == (34, 160, 60), axis=-1)
    assert green.sum() > 20 and not np.all(before == (34, 160, 60), axis=-1).any()
    # the grasp is drawn where leg 1 is (upper left of the image at chair_rot = 10)
    rows, cols = np.nonzero(green)
    assert rows.mean() < img.shape[0] / 2 and cols.mean() < img.shape[1] / 2
    env.reset(options={"state": (10.0, 55.0)})
    env.step(modes((10.0, -170.0))[0])
    assert np.all(env.render() == (210, 40, 40), axis=-1).sum() > 20
    assert GraspingEnv().render() is None
