"""The tasks' experts write their demonstrations as local Minari datasets that read back as the
arrays the tasks' own ``make_dataset`` gives."""

import numpy as np
import pytest

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.cli import main

pytest.importorskip("minari")


def test_object_swiping_episodes_are_make_datasets_pairs(tmp_path):
    from cgp_gpytorch_tasks.object_swiping.dataset import (
        MINARI_ID,
        make_dataset,
        write_minari_dataset,
    )

    ds = write_minari_dataset(tmp_path, 3, seed=4)
    assert ds.total_episodes == 3 and ds.total_steps == 15
    demos = cg.data.from_minari(tmp_path / MINARI_ID)
    states, actions, info = make_dataset(3, seed=4, return_info=True)
    assert np.array_equal(demos.states.numpy(), states.astype(np.float32))
    assert np.array_equal(demos.actions.numpy(), actions.astype(np.float32))
    assert np.array_equal(demos.episode.numpy(), info["episode"])
    rewards = np.concatenate([ep.rewards for ep in ds.iterate_episodes()])
    assert np.array_equal(rewards, info["rewards"])
    assert cg.data.make_env(demos.source).spec.id == "cgp/ObjectSwiping-v0"


def test_ball_shooting_one_step_episodes_replay_the_demonstrations(tmp_path):
    from cgp_gpytorch_tasks.ball_shooting.dataset import (
        MINARI_ID,
        make_dataset,
        write_minari_dataset,
    )
    from cgp_gpytorch_tasks.ball_shooting.simulate import simulate_shot

    ds = write_minari_dataset(tmp_path, 6, seed=2)
    states, actions = make_dataset(6, seed=2)
    demos = cg.data.from_minari(tmp_path / MINARI_ID)
    assert np.array_equal(demos.states.numpy(), states.astype(np.float32))
    assert np.array_equal(demos.actions.numpy(), actions.astype(np.float32))
    assert demos.episodes == list(range(6))
    for ep, x, a in zip(ds.iterate_episodes(), demos.states[:, 0], demos.actions[:, 0], strict=True):
        assert ep.rewards.tolist() == [float(simulate_shot(float(x), float(a)).success)]


def test_demonstrations_command_writes_a_readable_dataset(tmp_path, capsys):
    assert main(["demonstrations", "pendulum", "--out", str(tmp_path), "--episodes", "2",
                 "--id", "cgp/pendulum-test-v0"]) == 0
    assert "2 episodes, 400 steps" in capsys.readouterr().out
    demos = cg.data.from_minari(tmp_path / "cgp/pendulum-test-v0")
    assert demos.states.shape == (400, 3) and demos.actions.abs().max() <= 2.0
    with pytest.raises(SystemExit):  # the same id again is refused
        main(["demonstrations", "pendulum", "--out", str(tmp_path), "--episodes", "1",
              "--id", "cgp/pendulum-test-v0"])
    assert "exists already" in capsys.readouterr().err


def test_the_swing_up_expert_is_symmetric():
    from cgp_gpytorch_tasks.pendulum import SwingUpExpert

    expert = SwingUpExpert(0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        theta, w = rng.uniform(-np.pi, np.pi), rng.uniform(-8, 8)
        obs = np.array([np.cos(theta), np.sin(theta), w])
        mirrored = np.array([np.cos(theta), -np.sin(theta), -w])
        np.testing.assert_allclose(expert.noise_free(obs, 1), -expert.noise_free(mirrored, -1),
                                   atol=1e-12)
    assert {expert.reset() for _ in range(20)} == {-1, 1}


def test_object_swiping_reproduction_trains_on_a_minari_dataset(tmp_path):
    from cgp_gpytorch_tasks.demonstrations import load_demonstrations
    from cgp_gpytorch_tasks.object_swiping.dataset import MINARI_ID, write_minari_dataset
    from cgp_gpytorch_tasks.object_swiping.study import reproduce

    write_minari_dataset(tmp_path / "minari", 3, seed=7)
    path = tmp_path / "minari" / MINARI_ID
    report = reproduce("tiny", out=str(tmp_path / "out"), workers=0, progress=False, nggp=False,
                       figures=False, demonstrations=path)
    demos = cg.data.from_minari(path)
    saved = load_demonstrations(tmp_path / "out" / "demonstrations.npz")
    assert np.array_equal(saved["states"], demos.states.numpy())
    assert np.array_equal(saved["actions"], demos.actions.numpy())
    assert saved["settings"]["source"]["dataset_id"] == MINARI_ID
    assert report["demonstrations"] == 15 and len(report["cells"]) == 1


@pytest.mark.parametrize("task", ["ball_shooting", "grasping"])
def test_one_step_reproductions_train_on_a_minari_dataset(task, tmp_path, monkeypatch):
    """A reproduction given a Minari dataset trains on its pairs: the same runs as the
    reproduction whose expert draws exactly those pairs."""
    import importlib

    from cgp_gpytorch_tasks.demonstrations import read_pairs

    dataset = importlib.import_module(f"tasks.{task}.dataset")
    study = importlib.import_module(f"tasks.{task}.reproduce")
    dataset.write_minari_dataset(tmp_path / "minari", 12, seed=5)
    path = tmp_path / "minari" / dataset.MINARI_ID
    kinds = ["GP"] if task == "ball_shooting" else ["OMGP"]
    report = study.reproduce("tiny", out=str(tmp_path / "a"), models=kinds, progress=False,
                             figures=False, demonstrations=path)
    assert report["dataset"] == str(path)

    states, actions = read_pairs(path)
    assert states.shape[0] == 12
    if task == "ball_shooting":
        monkeypatch.setattr(study, "make_dataset", lambda n, seed=0: (states, actions))
    else:
        monkeypatch.setattr(study, "make_dataset", lambda n, seed=0: {"states": states,
                                                                       "actions": actions})
    plain = study.reproduce("tiny", out=str(tmp_path / "b"), models=kinds, progress=False,
                            figures=False)
    keys = ("model", "seed", "successes", "executions")
    assert [{k: r[k] for k in keys} for r in report["runs"]] == \
        [{k: r[k] for k in keys} for r in plain["runs"]]
    with pytest.raises(ValueError, match="demonstrations"):
        study.reproduce("tiny", out=str(tmp_path / "c"), models=kinds, progress=False,
                        figures=False, demonstrations=tmp_path / "none")
