"""``cgp-flows train`` / ``evaluate`` / ``demonstrations`` on tiny Minari datasets."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.cli import main
from cgp_gpytorch_tasks.cloning import parse_selection, rollouts, summarise
from cgp_gpytorch_tasks.demonstrations import run_episode, write_minari
from cgp_gpytorch_tasks.pendulum import SwingUpExpert

pytest.importorskip("minari")


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    """Three 10-step episodes of the swing-up expert in Pendulum-v1, as a Minari dataset."""
    root = tmp_path_factory.mktemp("minari")
    env = gym.make("Pendulum-v1", max_episode_steps=10)
    expert = SwingUpExpert(0)
    episodes = []
    for i in range(3):
        expert.reset()
        episodes.append(run_episode(env, expert, seed=i))
    write_minari("cgp/tiny-pendulum-v0", episodes, env=env, root=root)
    return root / "cgp/tiny-pendulum-v0", episodes


def train_args(path, out, *extra):
    return ["train", "--dataset", str(path), "--out", str(out), "--quiet", *extra]


def test_train_writes_a_policy_of_the_datasets_pairs(pendulum, tmp_path, capsys):
    path, episodes = pendulum
    out = tmp_path / "run"
    assert main(train_args(path, out, "--model", "SparseOMGP", "--num-modes", "2",
                           "--num-inducing", "5", "--rounds", "1", "--m-steps", "2",
                           "--validation", "0.34", "--sticky", "--observation", "0:3")) == 0
    assert "held-out mean log-density" in capsys.readouterr().out
    report = json.loads((out / "train.json").read_text())
    policy = cg.load(out / "policy.pt")
    assert isinstance(policy, cg.Policy) and policy.sticky and policy.selection == "sample"
    held = report["validation_episodes"]
    assert len(held) == 1 and report["episodes"] == 2
    kept = np.concatenate([e["observations"][:-1] for i, e in enumerate(episodes) if i not in held])
    assert torch.equal(policy.model.train_x, torch.as_tensor(kept, dtype=torch.float64))
    # the dataset's action box and environment travel with the policy
    assert policy.settings()["action_low"] == [-2.0] and policy.info["source"]["env_spec"]
    assert (out / "checkpoint.pt").exists()


def test_evaluate_equals_a_plain_rollout_and_counts_successes(pendulum, tmp_path, capsys):
    path, _ = pendulum
    out = tmp_path / "run"
    main(train_args(path, out, "--model", "CGPFlow", "--num-modes", "2", "--num-inducing", "5",
                    "--hidden-dims", "4", "--rounds", "1", "--m-steps", "2",
                    "--option", "rtol=1e-4", "--option", "atol=1e-4", "--selection", "mode"))
    assert main(["evaluate", "--policy", str(out), "--episodes", "3", "--seed", "5",
                 "--success-return", "-20"]) == 0
    printed = capsys.readouterr().out
    assert "mean return" in printed and "success rate" in printed
    report = json.loads((out / "evaluation.json").read_text())
    # "mode" is deterministic: a plain loop, one episode after another, gives the same returns
    policy = cg.load(out / "policy.pt")
    env = cg.data.make_env(policy.info["source"])
    plain = []
    for i in range(3):
        obs, _ = env.reset(seed=5 + i)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(policy(obs))
            total += r
            done = terminated or truncated
        plain.append(total)
    np.testing.assert_allclose(report["returns"], plain, rtol=1e-6)
    assert report["lengths"] == [10, 10, 10] and report["env"] == "Pendulum-v1"
    assert report["successes"] == sum(r >= -20 for r in report["returns"])
    lo, hi = report["return_interval"]
    assert lo <= report["mean_return"] <= hi
    # any registered Gymnasium id; the options of the saved policy can be overridden
    assert main(["evaluate", "--policy", str(out / "policy.pt"), "--episodes", "2",
                 "--env", "Pendulum-v1", "--max-steps", "3", "--selection", "sample", "--sticky",
                 "--out", str(tmp_path / "e.json")]) == 0
    other = json.loads((tmp_path / "e.json").read_text())
    assert other["lengths"] == [3, 3] and other["sticky"] and other["success_rate"] is None


def test_resume_continues_the_checkpointed_run(pendulum, tmp_path):
    path, _ = pendulum
    args = ["--model", "ExactGPPolicy", "--steps", "4"]
    main(train_args(path, tmp_path / "a", *args))
    main(train_args(path, tmp_path / "a", *args, "--resume"))
    main(train_args(path, tmp_path / "b", *args))
    a, b = cg.load(tmp_path / "a" / "policy.pt"), cg.load(tmp_path / "b" / "policy.pt")
    for key, value in a.model.state_dict().items():
        torch.testing.assert_close(value, b.model.state_dict()[key])
    assert json.loads((tmp_path / "a" / "train.json").read_text())["resumed"]


def test_bad_arguments_end_with_a_message(pendulum, tmp_path, capsys):
    path, _ = pendulum
    with pytest.raises(SystemExit) as err:
        main(train_args(path, tmp_path / "c", "--model", "Transformer"))
    assert err.value.code == 2 and "`model` must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(train_args(path, tmp_path / "c", "--resume"))
    assert "`resume`: no checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(train_args(tmp_path / "none", tmp_path / "c"))
    assert "`dataset`" in capsys.readouterr().err
    main(train_args(path, tmp_path / "d", "--model", "GP", "--steps", "2"))
    with pytest.raises(SystemExit):
        main(["evaluate", "--policy", str(tmp_path / "d"), "--env", "MountainCarContinuous-v0"])
    assert "`obs` must give states [3]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["evaluate", "--policy", str(tmp_path / "d"), "--env", "NoSuchEnv-v9"])
    assert "not a registered Gymnasium id" in capsys.readouterr().err


def test_parse_selection_and_summarise():
    assert parse_selection(None) is None
    assert parse_selection("1:3") == slice(1, 3) and parse_selection(":2") == slice(None, 2)
    assert parse_selection("0,2") == [0, 2] and parse_selection("pos,goal/xy") == ["pos", "goal/xy"]
    s = summarise([1.0, 2.0, 3.0], [True, False, True])
    assert s["successes"] == 2 and s["success_rule"] == "the environment's success flag"
    assert s["return_interval"][0] < 2.0 < s["return_interval"][1]
    assert summarise([1.0, 2.0], [None, None])["success_rate"] is None


def test_rollouts_in_lock_step_keep_one_sticky_component_per_episode():
    x, y, _ = cg.datasets.crossing_lines(n=40)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=5)

    class Line(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (1,))
        action_space = gym.spaces.Box(-5, 5, (1,))

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.array([-0.9]), {}

        def step(self, action):
            self.t += 1
            return np.array([-0.9 + 0.3 * self.t]), float(action[0]), self.t >= 4 + self.np_random.integers(3), False, {}

    policy = model.as_policy(sticky=True)
    res = rollouts(policy, Line, 8, seed=0)
    assert res["lengths"].min() >= 4 and len(set(res["lengths"].tolist())) > 1
    assert policy.components.shape == (8,)


def test_committed_notebook_07_is_what_its_script_writes():
    import nbformat

    from cgp_gpytorch_tasks.pendulum import make_notebook

    committed = nbformat.read(make_notebook.DEFAULT_PATH, as_version=4)
    built = make_notebook.build()
    assert [(c.cell_type, c.source) for c in committed.cells] == \
        [(c.cell_type, c.source) for c in built.cells], "run `python -m cgp_gpytorch_tasks.pendulum.make_notebook`"
