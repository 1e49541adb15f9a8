"""The Gymnasium environment cgp/ObjectSwiping-v0."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cgp_gpytorch_tasks.object_swiping as osw
from cgp_gpytorch_tasks.object_swiping import INITIAL_POSITIONS_CM, ObjectSwipingEnv

P0 = np.array(INITIAL_POSITIONS_CM)


def _toward(k, d=8.0):
    return (d * P0[k] / 15.0).astype(np.float32)


def test_registered_and_spaces():
    assert osw.ENV_ID == "cgp/ObjectSwiping-v0" and osw.ENV_ID in gym.registry
    env = gym.make(osw.ENV_ID)
    assert isinstance(env.unwrapped, ObjectSwipingEnv)
    obs_space, act_space = env.observation_space, env.action_space
    assert obs_space.shape == (10,) and obs_space.dtype == np.float32
    assert np.all(obs_space.low == -20) and np.all(obs_space.high == 20)
    assert act_space.shape == (2,) and act_space.dtype == np.float32
    assert np.all(act_space.low == -10) and np.all(act_space.high == 10)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and np.allclose(obs, P0.reshape(-1), atol=1e-5)
    assert info["score"] == 0 and info["remaining"].all() and info["step"] == 0
    env.close()


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_check_env(render_mode):
    env = ObjectSwipingEnv(render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker recommends a [-1, 1] action box
        check_env(env)


def test_an_episode_rewards_and_info():
    env = ObjectSwipingEnv()
    obs, _ = env.reset(seed=0)
    order = [3, 3, 0, 1, 4]  # the second swipe aims at an object that is gone already
    rewards, scores = [], []
    for t, k in enumerate(order):
        obs, reward, terminated, truncated, info = env.step(_toward(k))
        rewards.append(reward)
        scores.append(info["score"])
        assert terminated == (t == 4) and truncated is False
        assert info["step"] == t + 1
        assert np.all(obs.reshape(5, 2)[~info["remaining"]] == 0)  # zeros for fallen objects
        assert np.all(np.linalg.norm(obs.reshape(5, 2)[info["remaining"]], axis=1) > 14)
    assert rewards == [1.0, 0.0, 1.0, 1.0, 1.0] and scores == [1, 1, 2, 3, 4]
    assert np.array_equal(info["remaining"], [False, False, True, False, False])
    assert np.array_equal(info["fallen"], [False, False, False, False, True])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(_toward(2))


def test_cleared_table_keeps_the_episode_going_with_zero_reward():
    env = ObjectSwipingEnv()
    state = np.zeros(10, np.float32)
    state[4:6] = P0[2]
    obs, info = env.reset(options={"state": state})
    assert np.array_equal(info["remaining"], np.arange(5) == 2) and np.array_equal(obs, state)
    _, r, term, _, info = env.step(_toward(2))
    assert r == 1.0 and not term and info["score"] == 1 and not info["remaining"].any()
    for _ in range(4):
        obs, r, term, _, info = env.step(_toward(2))
        assert r == 0.0 and np.all(obs == 0)
    assert term


def test_actions_outside_the_box_are_clipped():
    env = ObjectSwipingEnv()
    env.reset()
    *_, info = env.step(np.array([0.0, 50.0], np.float32))
    assert np.array_equal(info["action"], [0.0, 10.0])
    assert info["fallen"][0]  # clipped to (0, 10): still knocks object 0 off


def test_deterministic_under_a_seed():
    def episode(seed):
        env = gym.make(osw.ENV_ID)
        expert = osw.Expert(noise_cm=1.0, seed=seed)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(5):
            obs, r, *_ = env.step(expert(obs))
            out += [obs, np.array([r])]
        env.close()
        return np.concatenate(out)

    a, b, c = episode(3), episode(3), episode(4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # two environments fed the same actions agree bit for bit
    rng = np.random.default_rng(0)
    acts = rng.uniform(-10, 10, (5, 2)).astype(np.float32)
    runs = []
    for seed in (0, 1):
        env = ObjectSwipingEnv()
        env.reset(seed=seed)
        runs.append(np.concatenate([env.step(x)[0] for x in acts]))
    assert np.array_equal(*runs)


def test_bad_arguments():
    with pytest.raises(ValueError, match="render_mode"):
        ObjectSwipingEnv(render_mode="human")
    with pytest.raises(ValueError, match="max_steps"):
        ObjectSwipingEnv(max_steps=0)
    env = ObjectSwipingEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": np.zeros(9)})
    bad = P0.reshape(-1).copy()
    bad[:2] = [0.0, 3.0]  # under the pusher
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": bad})


def test_render_rgb_array():
    env = ObjectSwipingEnv(render_mode="rgb_array")
    env.reset()
    full = env.render()
    assert full.ndim == 3 and full.shape[2] == 3 and full.dtype == np.uint8
    env.step(_toward(0))
    img = env.render()
    red = np.all(img == (220, 50, 50), axis=-1)  # object 0's colour
    green = np.all(img == (50, 160, 50), axis=-1)
    assert np.all(full == (220, 50, 50), axis=-1).sum() > 100 and red.sum() == 0
    assert green.sum() > 100
    assert ObjectSwipingEnv().render() is None


def test_batched_random_score_equals_the_environment_driven_one():
    """The benchmark's batched random-action score = the Gymnasium environment's episodes fed
    the same actions."""
    from cgp_gpytorch_tasks.object_swiping.benchmark import random_action_score

    episodes = 6
    mean, se = random_action_score(episodes, seed=3)
    rng = np.random.default_rng(3)
    draws = [rng.uniform(-10, 10, (episodes, 2)) for _ in range(5)]
    scores = []
    for e in range(episodes):
        env = ObjectSwipingEnv()
        env.reset(seed=0)
        for k in range(5):
            _, _, _, _, info = env.step(draws[k][e])
        scores.append(info["score"])
    assert mean == pytest.approx(float(np.mean(scores)), abs=1e-12)
    assert se > 0
