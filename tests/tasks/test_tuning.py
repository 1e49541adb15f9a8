"""``cgp_gpytorch_tasks.tuning`` (``cgp-flows tune``): the space, the trials' draws and seeds, the sequential
search with median stopping and resuming, the no-Ray fallback, the CLI, and the Ray runners of
the ball-shooting and grasping reproductions."""

import json
import os
import sys

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks import tuning
from cgp_gpytorch_tasks.tuning import RAY_HINT, load_space, sample_configs, trial_seed, tune

SPACE = {"model": {"num_modes": [1, 2], "num_inducing": 8, "hidden_dims": [[8], [8, 8]],
                   "rtol": {"loguniform": ["1e-3", 1e-2]}},
         "fit": {"lr": {"loguniform": [1e-3, 3e-2]}, "rounds": 2, "m_steps": 3}}


@pytest.fixture(scope="module")
def demos():
    x, y, _ = cg.datasets.changing_modality(n=80, seed=0)
    return cg.data.from_arrays(x, y, episode=np.repeat(np.arange(8), 10))


def _scores(report):
    return [(r["trial"], r["status"], r.get("val_log_prob"), r["val_log_prob_per_round"])
            for r in report["trials"]]


def test_space_file_formats_and_refusals(tmp_path):
    path = tmp_path / "space.yaml"
    path.write_text("model:\n  num_modes: [1, 2, auto]\n  hidden_dims: [[16, 16], [32]]\n"
                    "  rtol: {loguniform: [1e-4, 1e-2]}\n  mixing: constant\n"
                    "fit:\n  lr: {uniform: [0.001, 0.01]}\n  m_steps: {randint: [5, 9]}\n")
    space = load_space(str(path))
    assert space["model"]["num_modes"] == {"choice": [1, 2, "auto"]}
    assert space["model"]["rtol"] == {"loguniform": [1e-4, 1e-2]}  # YAML's string "1e-4" read
    assert space["model"]["mixing"] == {"fixed": "constant"}
    (tmp_path / "space.json").write_text(json.dumps({"fit": {"lr": [0.1, 0.2]}}))
    assert load_space(str(tmp_path / "space.json")) == {"model": {}, "fit": {"lr": {"choice": [0.1, 0.2]}}}
    for bad, match in (({"flow": {}}, "sections"), ({"model": {"rtol": []}}, "empty"),
                       ({"fit": {"lr": {"loguniform": [0, 1]}}}, "low > 0"),
                       ({"fit": {"lr": {"uniform": [2, 1]}}}, "low <= high"),
                       ({"fit": {"m_steps": {"randint": [1.5, 3]}}}, "integer"),
                       ({"fit": {"lr": {"loguniform": ["a", 1]}}}, "number"),
                       (str(tmp_path / "missing.yaml"), "no file")):
        with pytest.raises(ValueError, match=match):
            load_space(bad)
    with pytest.raises(TypeError, match="space"):
        load_space(3)


def test_same_search_seed_same_trials_and_a_trial_does_not_depend_on_the_count():
    a, b = sample_configs(SPACE, 12, seed=5), sample_configs(SPACE, 12, seed=5)
    assert a == b
    assert sample_configs(SPACE, 4, seed=5) == a[:4]
    assert sample_configs(SPACE, 12, seed=6) != a
    for c in a:
        assert c["model"]["num_modes"] in (1, 2) and c["model"]["num_inducing"] == 8
        assert 1e-3 <= c["model"]["rtol"] <= 1e-2 and 1e-3 <= c["fit"]["lr"] <= 3e-2
        assert c["fit"]["rounds"] == 2
    assert len({trial_seed(5, i) for i in range(100)}) == 100
    assert trial_seed(5, 3) == trial_seed(5, 3) != trial_seed(6, 3)
    with pytest.raises(ValueError, match="trials"):
        sample_configs(SPACE, 0)


def test_median_stopping_rule():
    rule = tuning._MedianStopping(grace=2, min_trials=2)
    rule.curves = [[-3.0, -2.0, -1.0], [-5.0, -4.0, -3.0], [-4.0]]
    rule(1, -100.0)  # before the grace rounds: never stopped
    rule(2, -2.5)  # median of -2 and -4 is -3: above
    with pytest.raises(tuning._Stop):
        rule(2, -3.5)
    rule(4, -100.0)  # no earlier trial reached round 4


def test_sequential_search_scores_held_out_episodes_and_keeps_the_best_policy(demos, tmp_path):
    out = tmp_path / "search"
    report = tune(demos, space=SPACE, trials=4, out=str(out), seed=1, progress=False,
                  min_trials=10)  # no early stopping: every trial finishes
    assert report["runner"] == "sequential" and len(report["trials"]) == 4
    train, val = demos.split(0.2, seed=1)
    assert report["validation_episodes"] == val.episodes
    assert not set(val.episodes) & set(train.episodes)
    configs = sample_configs(SPACE, 4, seed=1)
    for row, config in zip(report["trials"], configs, strict=True):
        assert row["status"] == "finished" and row["rounds"] == 2
        assert row["model_options"] == config["model"] and row["fit_options"] == config["fit"]
        # the stored policy's model scores the held-out pairs as the table says
        policy = cg.load(row["policy_file"])
        with torch.no_grad():
            ll = policy.model.predict(val.states).log_prob(val.actions).mean()
        assert float(ll) == pytest.approx(row["val_log_prob"], rel=1e-9)
    best = max(report["trials"], key=lambda r: r["val_log_prob"])
    assert report["best"]["trial"] == best["trial"]
    chosen = cg.load(str(out / "policy.pt"))
    with torch.no_grad():
        ll = chosen.model.predict(val.states).log_prob(val.actions).mean()
    assert float(ll) == pytest.approx(best["val_log_prob"], rel=1e-9)
    lines = (out / "trials.csv").read_text().strip().splitlines()
    assert len(lines) == 5 and lines[0].startswith("trial,status,rounds,val_log_prob")
    assert len(json.loads((out / "trials.json").read_text())) == 4
    assert os.path.getsize(out / "trials.png") > 10_000
    # the same search seed, in another folder: the same trials and the same numbers
    again = tune(demos, space=SPACE, trials=4, out=str(tmp_path / "again"), seed=1,
                 progress=False, min_trials=10)
    assert _scores(again) == _scores(report)
    # another search in a used folder is refused
    with pytest.raises(ValueError, match="another search"):
        tune(demos, space=SPACE, trials=4, out=str(out), seed=2, progress=False, min_trials=10)


def test_killed_search_resumes_to_the_uninterrupted_numbers(demos, tmp_path, monkeypatch):
    full = tune(demos, space=SPACE, trials=3, out=str(tmp_path / "full"), seed=0, progress=False)
    real = tuning.run_trial
    calls = []

    def killed_in_trial_1(context, index, report=None):
        if index == 1:
            def kill(round_, score):
                calls.append(round_)
                raise KeyboardInterrupt  # the search is killed after trial 1's first round

            return real(context, index, report=kill)
        return real(context, index, report=report)

    monkeypatch.setattr(tuning, "run_trial", killed_in_trial_1)
    with pytest.raises(KeyboardInterrupt):
        tune(demos, space=SPACE, trials=3, out=str(tmp_path / "killed"), seed=0, progress=False)
    assert calls == [1]
    assert os.path.exists(tmp_path / "killed" / "trials" / "0" / "result.json")
    assert not os.path.exists(tmp_path / "killed" / "trials" / "1" / "result.json")
    monkeypatch.setattr(tuning, "run_trial", real)
    resumed = tune(demos, space=SPACE, trials=3, out=str(tmp_path / "killed"), seed=0, progress=False)
    assert _scores(resumed) == _scores(full)


def test_without_ray_the_same_trials_run_sequentially(demos, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    report = tune(demos, space=SPACE, trials=2, out=str(tmp_path / "a"), ray="local", seed=3,
                  progress=False)
    assert RAY_HINT in capsys.readouterr().out
    assert report["runner"] == "sequential"
    plain = tune(demos, space=SPACE, trials=2, out=str(tmp_path / "b"), ray=None, seed=3,
                 progress=False)
    assert _scores(report) == _scores(plain)


def test_tune_refuses_bad_arguments(demos, tmp_path):
    for kwargs, match in (({"model": "SVM"}, "model"), ({"trials": 0}, "trials"),
                          ({"metric": "accuracy"}, "metric"), ({"metric": "return"}, "env"),
                          ({"ray": 3}, "ray"), ({"threads": 0}, "threads"),
                          ({"grace": 0}, "grace"), ({"validation": 1.5}, "validation")):
        with pytest.raises(ValueError, match=match):
            tune(demos, **{"space": SPACE, "out": str(tmp_path / "x"), "progress": False, **kwargs})


def test_cli_passes_the_options(tmp_path, monkeypatch, capsys):
    from cgp_gpytorch_tasks.cli import main

    seen = {}

    def fake(dataset, **kwargs):
        seen.update(kwargs, dataset=dataset)
        row = {"trial": 2, "val_log_prob": -1.5, "model_options": {"num_modes": 2}, "fit_options": {}}
        return {"runner": "sequential", "trials": [row], "wall_seconds": 1.0, "best": row,
                "policy_file": "p.pt", "figure": "t.png"}

    monkeypatch.setattr(tuning, "tune", fake)
    assert main(["tune", "--dataset", "me/data-v0", "--space", "s.yaml", "--trials", "5",
                 "--ray", "none", "--out", str(tmp_path), "--observation", "0:3", "--quiet"]) == 0
    assert seen["dataset"] == "me/data-v0" and seen["trials"] == 5 and seen["ray"] is None
    assert seen["observation"] == slice(0, 3) and seen["progress"] is False
    assert "best: trial 2" in capsys.readouterr().out
    main(["tune", "--dataset", "d", "--space", "s.yaml", "--out", str(tmp_path), "--env", "dataset"])
    assert seen["ray"] == "local" and seen["env"] is True


@pytest.mark.slow  # starts a local Ray cluster (minutes on two cores); Ray is the `ray` extra
def test_ray_tune_runs_the_same_trials(demos, tmp_path):
    ray = pytest.importorskip("ray")
    try:
        report = tune(demos, space=SPACE, trials=4, out=str(tmp_path / "ray"), ray="local",
                      seed=1, progress=False)
    finally:
        ray.shutdown()
    plain = tune(demos, space=SPACE, trials=4, out=str(tmp_path / "seq"), seed=1, progress=False,
                 min_trials=10)
    assert report["runner"] == "ray"
    finished = [(a, b) for a, b in zip(report["trials"], plain["trials"], strict=True) if a["status"] == "finished"]
    assert finished  # ASHA never stops the best trial of its first rung
    for a, b in finished:
        assert a["val_log_prob"] == b["val_log_prob"] and a["seed"] == b["seed"]
    # every trial's configuration is the search's, stopped ones included
    assert [r["model_options"] for r in report["trials"]] == [r["model_options"] for r in plain["trials"]]


# ------------------------------------------------------------------ the reproductions on Ray
class FakeRay:
    """Stand-in for an initialised ``ray``: runs each task at ``.remote`` (in this process)
    and hands the results back last first."""

    def __init__(self):
        self.options = []

    def remote(self, **options):
        self.options.append(options)

        class _Ref:
            def __init__(self, value):
                self.value = value

        class _Remote:
            def __init__(self, fn):
                self.fn = fn

            def remote(self, *args):
                return _Ref(self.fn(*args))

        return _Remote

    def wait(self, refs, num_returns=1):
        return refs[-num_returns:], refs[:-num_returns]

    def get(self, ref):
        return ref.value

def _ball_numbers(report):
    return [(r["model"], r["seed"], r["successes"]) for r in report["runs"]]


def _grasp_numbers(report):
    return [(r["model"], r["seed"], r["successes"], r["steps"]) for r in report["runs"]]


def test_ball_shooting_and_grasping_on_a_ray_handle_give_the_local_numbers(tmp_path):
    from cgp_gpytorch_tasks.ball_shooting.reproduce import reproduce as ball
    from cgp_gpytorch_tasks.grasping.reproduce import reproduce as grasp

    local = ball("tiny", seeds=2, models=["GP", "OMGP"], out=str(tmp_path / "b0"),
                 progress=False, figures=False)
    fake = FakeRay()
    remote = ball("tiny", seeds=2, models=["GP", "OMGP"], out=str(tmp_path / "b1"), ray=fake,
                  progress=False, figures=False)
    assert _ball_numbers(remote) == _ball_numbers(local) and remote["runner"] == "ray"
    assert fake.options == [{"num_cpus": 1}]
    local = grasp("tiny", seeds=1, models=["OMGP"], out=str(tmp_path / "g0"), progress=False,
                  figures=False)
    fake = FakeRay()
    remote = grasp("tiny", seeds=1, models=["OMGP"], out=str(tmp_path / "g1"), ray=fake,
                   progress=False, figures=False)
    assert _grasp_numbers(remote) == _grasp_numbers(local)
    assert fake.options == [{"num_cpus": 1}]


def test_cli_passes_ray_to_ball_shooting_and_grasping(tmp_path, monkeypatch):
    import cgp_gpytorch_tasks.ball_shooting.reproduce as ball
    import cgp_gpytorch_tasks.grasping.reproduce as grasp
    from cgp_gpytorch_tasks.cli import main

    seen = {}
    monkeypatch.setattr(ball, "reproduce", lambda *a, **k: seen.update(ball=k["ray"]) or {})
    monkeypatch.setattr(grasp, "reproduce", lambda *a, **k: seen.update(grasp=k["ray"]) or {})
    main(["reproduce", "ball-shooting", "--preset", "tiny", "--ray", "auto", "--out", str(tmp_path)])
    main(["reproduce", "grasping", "--preset", "tiny", "--ray", "local", "--out", str(tmp_path)])
    assert seen == {"ball": "auto", "grasp": "local"}


@pytest.mark.slow  # starts a local Ray cluster; Ray is the optional ``ray`` extra
def test_reproductions_on_a_local_ray_cluster_give_the_local_numbers(tmp_path):
    ray = pytest.importorskip("ray")
    from cgp_gpytorch_tasks.ball_shooting.reproduce import reproduce as ball
    from cgp_gpytorch_tasks.grasping.reproduce import reproduce as grasp

    try:
        ball_ray = ball("tiny", seeds=2, out=str(tmp_path / "b1"), ray="local", progress=False,
                        figures=False)
        grasp_ray = grasp("tiny", seeds=1, out=str(tmp_path / "g1"), ray="local", progress=False,
                          figures=False)
    finally:
        ray.shutdown()
    ball_local = ball("tiny", seeds=2, out=str(tmp_path / "b0"), progress=False, figures=False)
    grasp_local = grasp("tiny", seeds=1, out=str(tmp_path / "g0"), progress=False, figures=False)
    assert _ball_numbers(ball_ray) == _ball_numbers(ball_local)
    assert _grasp_numbers(grasp_ray) == _grasp_numbers(grasp_local)


def test_rollout_return_scores_and_ranks_the_trials(tmp_path):
    from cgp_gpytorch_tasks.cloning import make_environment, rollouts

    gen = np.random.default_rng(0)
    states = gen.normal(size=(60, 3))
    actions = np.clip(-states[:, 2:3] + 0.1 * gen.normal(size=(60, 1)), -2, 2)
    demos = cg.data.from_arrays(states, actions, episode=np.repeat(np.arange(6), 10))
    space = {"model": {"num_modes": [1, 2], "num_inducing": 6, "hidden_dims": [[8]],
                       "rtol": 1e-2, "atol": 1e-2},
             "fit": {"rounds": 1, "m_steps": 2}}
    report = tune(demos, space=space, trials=3, out=str(tmp_path), seed=0, env="Pendulum-v1",
                  episodes=2, metric="return", progress=False, min_trials=10)
    finished = [r for r in report["trials"] if r["status"] == "finished"]
    assert len(finished) == 3
    for row in finished:  # the stored policy rolled out again with the search seed
        policy = cg.load(row["policy_file"])
        again = rollouts(policy, lambda p=policy: make_environment(p, "Pendulum-v1"), 2, seed=0)
        assert row["mean_return"] == pytest.approx(float(np.mean(again["returns"])), rel=1e-9)
    assert report["best"]["trial"] == max(finished, key=lambda r: r["mean_return"])["trial"]
