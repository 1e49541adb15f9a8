"""The Gymnasium environment cgp/BallShooting-v0."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cgp_gpytorch_tasks.ball_shooting as bs
from cgp_gpytorch_tasks.ball_shooting import BallShootingEnv


def test_registered_and_spaces():
    assert bs.ENV_ID == "cgp/BallShooting-v0" and bs.ENV_ID in gym.registry
    env = gym.make(bs.ENV_ID)
    assert isinstance(env.unwrapped, BallShootingEnv)
    obs_space, act_space = env.observation_space, env.action_space
    assert obs_space.shape == (1,) and obs_space.dtype == np.float32
    assert obs_space.low[0] == -15 and obs_space.high[0] == 15
    assert act_space.shape == (1,) and act_space.dtype == np.float32
    assert act_space.low[0] == 0 and act_space.high[0] == 180
    env.close()


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_check_env(render_mode):
    env = BallShootingEnv(render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker recommends a [-1, 1] action box
        check_env(env)


def test_one_shot_episode_reward_and_info():
    env = BallShootingEnv()
    obs, info = env.reset(seed=0, options={"x0": 0.0})
    assert obs.shape == (1,) and obs.dtype == np.float32 and obs[0] == 0.0
    obs2, reward, terminated, truncated, info = env.step(np.array([90.0], np.float32))
    assert (reward, terminated, truncated) == (0.0, True, False)
    assert info["hit_obstacle"] and not info["success"] and info["path"] == "D"
    assert np.array_equal(obs2, obs)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([41.3], np.float32))
    env.reset(options={"x0": 0.0})
    _, reward, terminated, _, info = env.step(np.array([41.3], np.float32))
    assert reward == 1.0 and terminated and info["success"] and info["path"] == "R"
    assert set(info) >= {"success", "path", "hit_obstacle"}


def test_step_before_reset_and_bad_actions():
    env = BallShootingEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([90.0], np.float32))
    env.reset(seed=1)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan], np.float32))
    with pytest.raises(ValueError, match="x0"):
        env.reset(options={"x0": 20.0})
    with pytest.raises(ValueError, match="render_mode"):
        BallShootingEnv(render_mode="human")


def test_actions_outside_the_box_are_clipped():
    env = BallShootingEnv()
    env.reset(options={"x0": 3.0})
    *_, info = env.step(np.array([200.0], np.float32))
    assert info["angle"] == 180.0


def test_deterministic_under_a_seed():
    def episode(seed):
        env = gym.make(bs.ENV_ID)
        obs, _ = env.reset(seed=seed)
        out = env.step(np.array([100.0], np.float32))
        env.close()
        return obs, out[1], out[4]

    o1, r1, i1 = episode(11)
    o2, r2, i2 = episode(11)
    o3, _, _ = episode(12)
    assert np.array_equal(o1, o2) and r1 == r2 and i1 == i2
    assert not np.array_equal(o1, o3)
    # successive resets draw different, uniformly spread start positions
    env = BallShootingEnv()
    env.reset(seed=0)
    xs = np.array([env.reset()[0][0] for _ in range(300)])
    assert xs.min() >= -15 and xs.max() <= 15 and abs(xs.mean()) < 1.5 and xs.std() > 8


def test_expert_in_the_env():
    env = gym.make(bs.ENV_ID)
    expert = bs.Expert(seed=0)
    total = 0.0
    for k in range(30):
        obs, _ = env.reset(seed=k)
        total += env.step(expert(obs))[1]
    assert total >= 28


def test_render_rgb_array():
    env = BallShootingEnv(render_mode="rgb_array")
    env.reset(options={"x0": 0.0})
    env.step(np.array([41.3], np.float32))
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    orange = (img[..., 0] == 240) & (img[..., 1] == 150) & (img[..., 2] == 20)
    cols = np.nonzero(orange.any(axis=0))[0]
    # the path bounces off the right wall: it reaches the right edge of the arena
    assert orange.sum() > 100 and cols.max() > 0.9 * img.shape[1]
    assert BallShootingEnv().render() is None
