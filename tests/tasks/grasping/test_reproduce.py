"""A smoke run of the grasping study at the tiny preset, its outputs and its argument checks."""

import csv
import json
import math
import os

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.grasping.expert import num_modes
from cgp_gpytorch_tasks.grasping.reproduce import (
    FIGURE_STATE,
    PRESETS,
    REFERENCE_MODEL,
    estimate_training_time,
    format_table,
    reproduce,
)


def test_figure_state_has_three_modes():
    assert num_modes(np.array(FIGURE_STATE))[0] == 3


def test_tiny_pipeline_writes_json_csv_and_figure(tmp_path):
    report = reproduce("tiny", out=str(tmp_path), progress=False)
    config = PRESETS["tiny"]
    names = [s.name for s in config["models"]]
    assert list(report["summary"]) == names and REFERENCE_MODEL in names
    for name in names:
        s = report["summary"][name]
        assert s["executions"] == config["executions"]
        assert s["executions_40"] == config["paper_executions"]
        assert 0 <= s["wilson_low"] <= s["rate"] <= s["wilson_high"] <= 1
        assert 0 <= s["wilson_low_40"] <= s["rate_40"] <= s["wilson_high_40"] <= 1
        assert s["train_seconds"] > 0 and s["action_ms"] > 0
        assert 0 < s["train_cpu_seconds"] < math.inf  # the fit's own count, not the wall time
        if name != REFERENCE_MODEL:
            assert 0 <= s["p"] <= 1 and 0 <= s["p_40"] <= 1
        assert sum(s["failures_by_leg_kind"].values()) == s["executions"] - s["successes"]
    runs = {r["model"]: r for r in report["runs"]}
    assert runs["NGGP"]["batch_size"] is None  # exact GP: always full batch
    assert runs[REFERENCE_MODEL]["batch_size"] == 32
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["preset"] == "tiny" and len(saved["runs"]) == len(names)
    assert saved["provenance"]["cgp_gpytorch"] == cg.__version__
    assert os.path.basename(saved["figure"]) == "fig14_grasps.png"
    assert set(saved["summary"]) == set(names)
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["model"] for r in rows] == names
    assert all(float(r["train_cpu_seconds"]) > 0 for r in rows)
    with open(tmp_path / "executions.csv") as f:
        execs = list(csv.DictReader(f))
    assert len(execs) == len(names) * config["executions"]
    assert {r["success"] for r in execs} <= {"0", "1"}
    assert {r["leg_kind"] for r in execs} <= {"expert", "obstacle", "yaw"}
    assert all(float(r["miss_xy_cm"]) >= 0 for r in execs)
    assert (tmp_path / "demonstrations_seed0.npz").exists()
    assert os.path.getsize(tmp_path / "fig14_grasps.png") > 20_000
    table = format_table(report["summary"])
    assert all(name in table for name in names)
    assert f"χ² test against {REFERENCE_MODEL}" in table
    one = format_table({REFERENCE_MODEL: report["summary"][REFERENCE_MODEL]})
    assert "no other model to compare" in one


class _ExpertFailingAtWideObstacles:
    """The expert's grasp, except that its "sampling solve" fails (as a flow's that meets
    non-finite dynamics) for every state with the obstacle rotated past 20 degrees."""

    dtype, device, num_outputs = torch.float64, torch.device("cpu"), 4

    def predict(self, x):
        from cgp_gpytorch_tasks.grasping import Expert

        class Dist:
            def sample(self, shape=()):
                if bool((x[:, 1] > 20.0).any()):
                    raise cg.SolverError("non-finite values in the dynamics")
                a = Expert(seed=int(torch.randint(0, 2**31 - 1, ()))).sample(x.numpy())
                return torch.as_tensor(a).expand(*shape, *a.shape)

        return Dist()


def test_evaluation_counts_an_action_the_policy_failed_to_sample_as_a_failure():
    from cgp_gpytorch_tasks.grasping.reproduce import evaluate_policy, figure_grasps

    ev = evaluate_policy(_ExpertFailingAtWideObstacles(), 60, seed=3)
    wide = ev["states"][:, 1] > 20.0
    assert 0 < wide.sum() < 60
    assert (ev["reason"][wide] == "no_action").all() and not ev["success"][wide].any()
    assert ev["failures_by_leg_kind"]["no_action"] == wide.sum() == ev["reasons"]["no_action"]
    assert sum(ev["failures_by_leg_kind"].values()) == ev["executions"] - ev["successes"]
    assert np.isnan(ev["actions"][wide]).all() and (ev["nearest"]["leg"][wide] == -1).all()
    assert ev["success"][~wide].mean() > 0.9  # the expert, where it sampled
    grasps, ok = figure_grasps(_ExpertFailingAtWideObstacles(), 0, state=(10.0, 40.0), k=5)
    assert grasps.shape == (0, 4) and ok.shape == (0,)


def test_batch_size_override_and_subset(tmp_path):
    report = reproduce("tiny", out=str(tmp_path), models=["CGP-Flow (M=3)", "NGGP"],
                       batch_size=0, executions=4, progress=False, figures=False)
    assert list(report["summary"]) == ["NGGP", "CGP-Flow (M=3)"]
    assert all(r["batch_size"] is None and r["executions"] == 4 for r in report["runs"])
    assert not (tmp_path / "fig14_grasps.png").exists()


def test_estimate_training_time_extrapolates():
    est = estimate_training_time("tiny", models=["OMGP (M=3)", "NGGP"], steps=1, progress=False)
    assert set(est) == {"OMGP (M=3)", "NGGP"}
    assert est["OMGP (M=3)"]["steps"] == 5 and est["NGGP"]["steps"] == 3
    assert all(e["estimated_seconds"] > 0 for e in est.values())


@pytest.mark.parametrize("kwargs, name", [
    (dict(preset="huge"), "preset"),
    (dict(seeds=0), "seeds"),
    (dict(seeds=1.5), "seeds"),
    (dict(models=["SVM"]), "models"),
    (dict(models="OMGP"), "models"),
    (dict(models=[]), "models"),
    (dict(batch_size=-1), "batch_size"),
    (dict(batch_size=2.5), "batch_size"),
    (dict(executions=0), "executions"),
    (dict(workers=-1), "workers"),
    (dict(rnode="big"), "rnode"),
    (dict(out=3), "out"),
    (dict(scaling="log"), "scaling"),
    (dict(minibatch_bound="exact"), "minibatch_bound"),
])
def test_reproduce_rejects_bad_arguments(tmp_path, kwargs, name):
    kwargs = {"preset": "tiny", "out": str(tmp_path), "progress": False, **kwargs}
    with pytest.raises(ValueError, match=name):
        reproduce(**kwargs)


def test_estimate_rejects_bad_arguments():
    with pytest.raises(ValueError, match="preset"):
        estimate_training_time("huge")
    with pytest.raises(ValueError, match="steps"):
        estimate_training_time("tiny", steps=0)


def test_task_scaling_and_scaled_policy_predict_in_task_units():
    from cgp_gpytorch_tasks.evaluation import ModelSpec
    from cgp_gpytorch_tasks.grasping.dataset import make_dataset
    from cgp_gpytorch_tasks.grasping.policy import ScaledPolicy, TaskScaling, train_grasp_policy

    data = make_dataset(60, seed=1)
    t = TaskScaling.fit(data["states"], data["actions"])
    assert t.action_scale[0] == t.action_scale[1] == t.action_scale[2]
    np.testing.assert_allclose(t.states(data["states"]).std(0), 1.0)
    assert t.actions(data["actions"])[:, 2].std() < 0.2  # the height jitter stays small
    spec = ModelSpec("OMGP", "OMGP", {"num_modes": 2, "num_inducing": 8}, {"rounds": 1, "m_steps": 2})
    policy, _, seconds = train_grasp_policy(spec, data["states"], data["actions"], seed=0,
                                            progress=False)
    assert isinstance(policy, ScaledPolicy) and seconds > 0
    pred = policy.predict(data["states"][:5])
    assert pred.sample(torch.Size([3])).shape == (3, 5, 4)
    assert pred.log_prob(torch.as_tensor(data["actions"][:5])).shape == (5,)
    mean = pred.sample(torch.Size([400])).mean(0)  # in cm: near the expert's height of 3 cm
    assert torch.all((mean[:, 2] > 2) & (mean[:, 2] < 4))
    with pytest.raises(ValueError, match="scaling"):
        train_grasp_policy(spec, data["states"], data["actions"], seed=0, scaling="log")


def test_parallel_workers_give_the_serial_counts(tmp_path):
    kwargs = dict(models=["OMGP (M=3)", "CGP-Flow (M=3)"], executions=6, progress=False,
                  figures=False)
    serial = reproduce("tiny", out=str(tmp_path / "serial"), **kwargs)
    parallel = reproduce("tiny", out=str(tmp_path / "parallel"), workers=2, **kwargs)
    for name in serial["summary"]:
        assert serial["summary"][name]["successes"] == parallel["summary"][name]["successes"]

    def actions(folder):
        with open(tmp_path / folder / "executions.csv") as f:
            return np.array([[float(r[k]) for k in ("x_cm", "y_cm", "z_cm", "yaw_deg")]
                             for r in csv.DictReader(f)])

    np.testing.assert_allclose(actions("serial"), actions("parallel"), atol=1e-3)


def test_rounds_and_mixing_overrides():
    from cgp_gpytorch_tasks.grasping.reproduce import _select_specs

    specs = _select_specs("quick", ["OMGP (M=4)", "NGGP", "CGP-Flow (M=3)"], None, None, "state", 7)
    by_name = {s.name: s for s in specs}
    assert by_name["OMGP (M=4)"].fit_kwargs["rounds"] == 7
    assert by_name["CGP-Flow (M=3)"].fit_kwargs["rounds"] == 7
    assert "rounds" not in by_name["NGGP"].fit_kwargs
    assert by_name["CGP-Flow (M=3)"].model_kwargs["mixing"] == "state"
    assert "mixing" not in by_name["NGGP"].model_kwargs
    with pytest.raises(ValueError, match="rounds"):
        _select_specs("quick", None, None, None, None, 0)
    spread = {s.name: s for s in _select_specs("paper", None, None, None, None, 50, 100)}
    assert spread["CGP-Flow (M=3)"].fit_kwargs["m_steps"] == 100
    assert spread["CGP-Flow (M=3)"].fit_kwargs["rounds"] == 50
    assert "m_steps" not in spread["NGGP"].fit_kwargs
    with pytest.raises(ValueError, match="m_steps"):
        _select_specs("quick", None, None, None, None, None, 0)
    slow = {s.name: s for s in _select_specs("paper", None, None, None, None, 50, 100, 0.979)}
    assert slow["CGP-Flow (M=3)"].fit_kwargs["lr_decay"] == 0.979
    assert slow["NGGP"].fit_kwargs["lr_decay"] == 0.9  # its own schedule, per 500 steps
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match="lr_decay"):
            _select_specs("quick", None, None, None, None, None, None, bad)


def _record_bounds(monkeypatch) -> list:
    """The mini-batch bound each training of :func:`reproduce` runs under, in order."""
    import cgp_gpytorch as cg
    import cgp_gpytorch_tasks.grasping.reproduce as rep

    seen = []
    train = rep.train_grasp_policy

    def recording(*args, **kwargs):
        seen.append(cg.settings.minibatch_bound.value())
        return train(*args, **kwargs)

    monkeypatch.setattr(rep, "train_grasp_policy", recording)
    return seen


def test_minibatch_bound_reaches_the_training(tmp_path, monkeypatch):
    import cgp_gpytorch as cg

    seen = _record_bounds(monkeypatch)
    report = reproduce("tiny", models=["OMGP (M=3)"], out=str(tmp_path), progress=False,
                       minibatch_bound="collapsed", figures=False)
    assert seen == ["collapsed"] and report["minibatch_bound"] == "collapsed"
    assert cg.settings.minibatch_bound.value() == "uncollapsed"


def test_full_batch_rounds_reach_the_mini_batched_models_only():
    from cgp_gpytorch_tasks.grasping.reproduce import _select_specs

    specs = {s.name: s for s in _select_specs("quick", None, None, None, full_batch_rounds=2)}
    assert specs["CGP-Flow (M=3)"].fit_kwargs["full_batch_rounds"] == 2
    assert specs["OMGP (M=3)"].fit_kwargs["full_batch_rounds"] == 2
    assert "full_batch_rounds" not in specs["NGGP"].fit_kwargs  # never mini-batched
    full = {s.name: s for s in _select_specs("quick", None, 0, None, full_batch_rounds=2)}
    assert "full_batch_rounds" not in full["CGP-Flow (M=3)"].fit_kwargs  # already full batch
    with pytest.raises(ValueError, match="full_batch_rounds"):
        _select_specs("quick", None, None, None, full_batch_rounds=13)  # CGP-Flow has 12 rounds
    with pytest.raises(ValueError, match="full_batch_rounds"):
        _select_specs("quick", None, None, None, full_batch_rounds=-1)


def test_cli_carries_full_batch_rounds(tmp_path, monkeypatch):
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--preset", "tiny", "--full-batch-rounds", "1",
                 "--out", str(tmp_path)]) == 0
    assert seen["full_batch_rounds"] == 1


def test_presets_choose_their_mini_batch_bound(tmp_path, monkeypatch):
    """``minibatch_bound=None`` takes the preset's bound (quick and paper: collapsed); an
    explicit one wins; a preset without one (tiny) uses the library's default."""
    assert PRESETS["quick"]["minibatch_bound"] == PRESETS["paper"]["minibatch_bound"] == "collapsed"
    assert "minibatch_bound" not in PRESETS["tiny"]
    seen = _record_bounds(monkeypatch)
    kwargs = {"models": ["OMGP (M=3)"], "progress": False, "figures": False}
    assert reproduce("tiny", out=str(tmp_path / "a"), **kwargs)["minibatch_bound"] == "uncollapsed"
    monkeypatch.setitem(PRESETS, "tiny", {**PRESETS["tiny"], "minibatch_bound": "collapsed"})
    assert reproduce("tiny", out=str(tmp_path / "b"), **kwargs)["minibatch_bound"] == "collapsed"
    assert reproduce("tiny", out=str(tmp_path / "c"), minibatch_bound="uncollapsed",
                     **kwargs)["minibatch_bound"] == "uncollapsed"
    assert seen == ["uncollapsed", "collapsed", "uncollapsed"]


def test_a_killed_study_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch):
    """Kill the study inside the flow's training: ``resume=True`` keeps the finished OMGP's run,
    continues the flow's from its checkpoint and reports what the uninterrupted study reports."""
    import cgp_gpytorch as cg
    import cgp_gpytorch_tasks.grasping.reproduce as rep

    monkeypatch.setattr(rep, "CHECKPOINT_EVERY", 0.0)  # a checkpoint after every step
    kwargs = {"models": ["OMGP (M=3)", "CGP-Flow (M=2)"], "executions": 6, "progress": False,
              "figures": False}
    expected = reproduce("tiny", out=str(tmp_path / "whole"), **kwargs)
    objective, calls = cg.CGPFlow.objective, [0]

    def dying(self, *args, **kw):
        calls[0] += 1
        if calls[0] == 2:  # the second of its three steps
            raise KeyboardInterrupt
        return objective(self, *args, **kw)

    monkeypatch.setattr(cg.CGPFlow, "objective", dying)
    with pytest.raises(KeyboardInterrupt):
        reproduce("tiny", out=str(tmp_path / "killed"), **kwargs)
    stored = cg.serialization.read(tmp_path / "killed" / "checkpoints" / "CGP-Flow_M_2_seed0.pt")
    assert (stored["training"]["period"], stored["training"]["step"]) == (0, 1)
    calls[0] = -100  # count the resumed run's objective calls; no more kills
    assert sorted(f for f in os.listdir(tmp_path / "killed" / "checkpoints")
                  if f.endswith(".pt")) == ["CGP-Flow_M_2_seed0.pt", "OMGP_M_3_seed0.pt"]
    resumed = reproduce("tiny", out=str(tmp_path / "killed"), resume=True, **kwargs)
    assert calls[0] == -100 + 3  # steps 2 and 3 and the round's state value: not a fresh run
    for name in kwargs["models"]:
        for key in ("successes", "successes_40"):
            assert resumed["summary"][name][key] == expected["summary"][name][key], (name, key)
    assert [r["steps"] for r in resumed["runs"]] == [r["steps"] for r in expected["runs"]]
    # the flow trained in two parts, the OMGP (finished before the kill, re-read) in one
    parts = {r["model"]: r["provenance_parts"] for r in resumed["runs"]}
    assert len(parts["CGP-Flow (M=2)"]) == 2 and len(parts["OMGP (M=3)"]) == 1


def test_cli_carries_resume_and_no_figures(tmp_path, monkeypatch):
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--preset", "tiny", "--out", str(tmp_path)]) == 0
    assert seen["resume"] is False and seen["figures"] is True
    assert main(["reproduce", "grasping", "--preset", "tiny", "--resume", "--no-figures",
                 "--out", str(tmp_path)]) == 0
    assert seen["resume"] is True and seen["figures"] is False


def test_gate_rate_reaches_the_gated_models_and_needs_state_mixing(tmp_path, monkeypatch):
    """``--gate-lr-ratio`` reaches grasping's OMGP-based rows (as a constructor argument, so a
    checkpoint of another rate is refused on resume) and is refused without ``--mixing state``,
    where there is no gate it could set."""
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    specs = rep._select_specs("tiny", None, None, None, mixing="state", gate_lr_ratio=10)
    gated = [s for s in specs if s.kind in ("OMGP", "CGP-Flow")]
    assert gated and all(s.model_kwargs["gate_lr_ratio"] == 10.0 for s in gated)
    assert all("gate_lr_ratio" not in s.model_kwargs for s in specs if s.kind == "NGGP")
    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--preset", "tiny", "--mixing", "state",
                 "--gate-lr-ratio", "10", "--out", str(tmp_path)]) == 0
    assert seen["gate_lr_ratio"] == 10.0 and seen["mixing"] == "state"
    with pytest.raises(ValueError, match="gate_lr_ratio.*mixing='state'"):
        rep._select_specs("tiny", None, None, None, gate_lr_ratio=10)
    with pytest.raises(ValueError, match="gate_lr_ratio"):
        rep._select_specs("tiny", None, None, None, mixing="state", gate_lr_ratio=float("nan"))


def test_gate_fit_iterations_reach_the_gated_models_from_the_command_line(tmp_path, monkeypatch):
    """``--gate-fit-iterations``: passed to the OMGP-based models with ``--mixing state``,
    refused without it and for object swiping (whose grid has no such option)."""
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    specs = rep._select_specs("tiny", None, None, None, mixing="state", gate_fit_iterations=100)
    assert {s.name: s.model_kwargs.get("gate_fit_iterations") for s in specs} == {
        "OMGP (M=3)": 100, "OMGP (M=4)": 100, "NGGP": None, "CGP-Flow (M=2)": 100,
        "CGP-Flow (M=3)": 100}
    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--preset", "tiny", "--mixing", "state",
                 "--gate-fit-iterations", "100", "--out", str(tmp_path)]) == 0
    assert seen["gate_fit_iterations"] == 100
    with pytest.raises(ValueError, match="gate_fit_iterations.*mixing='state'"):
        rep._select_specs("tiny", None, None, None, gate_fit_iterations=100)
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "object-swiping", "--gate-fit-iterations", "100", "--out", str(tmp_path)])
    assert exit_.value.code == 2


def test_flow_modes_replace_the_cgp_flow_rows(tmp_path, monkeypatch):
    from cgp_gpytorch_tasks.cli import main
    from cgp_gpytorch_tasks.grasping.reproduce import _select_specs

    specs = _select_specs("paper", None, None, None, flow_modes=[4, 2])
    flows = [s for s in specs if s.kind == "CGP-Flow"]
    assert [s.name for s in flows] == ["CGP-Flow (M=4)", "CGP-Flow (M=2)"]
    assert [s.model_kwargs["num_modes"] for s in flows] == [4, 2]
    three = next(s for s in PRESETS["paper"]["models"] if s.name == "CGP-Flow (M=3)")
    assert {k: v for k, v in flows[0].model_kwargs.items() if k != "num_modes"} == {
        k: v for k, v in three.model_kwargs.items() if k != "num_modes"}
    assert flows[0].fit_kwargs == three.fit_kwargs
    picked = _select_specs("paper", ["CGP-Flow (M=4)"], None, None, flow_modes=[4])
    assert [s.name for s in picked] == ["CGP-Flow (M=4)"]
    for bad in ([], [0], "3", [True]):
        with pytest.raises(ValueError, match="flow_modes"):
            _select_specs("paper", None, None, None, flow_modes=bad)
    import cgp_gpytorch_tasks.grasping.reproduce as rep

    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--modes", "4", "--flow-noise-std", "0.02",
                 "--out", str(tmp_path)]) == 0
    assert seen["flow_modes"] == [4] and seen["flow_noise_std"] == 0.02


def test_flow_noise_std_reaches_the_flows_only():
    from cgp_gpytorch_tasks.grasping.reproduce import _select_specs

    specs = _select_specs("paper", None, None, None, flow_noise_std=0.05)  # no preset's value
    assert {s.name: s.model_kwargs["noise_std"] for s in specs} == {
        "OMGP (M=3)": 0.02, "OMGP (M=4)": 0.02, "NGGP": 0.1, "CGP-Flow (M=2)": 0.05,
        "CGP-Flow (M=3)": 0.05}
    with pytest.raises(ValueError, match="flow_noise_std"):
        _select_specs("paper", None, None, None, flow_noise_std=0.0)


def test_trace_reaches_the_flow_models_only_and_is_checked():
    from cgp_gpytorch_tasks.cli import build_parser
    from cgp_gpytorch_tasks.grasping.reproduce import _select_specs

    specs = _select_specs("paper", None, None, None, trace="hutchinson")
    assert {s.name: s.model_kwargs.get("trace") for s in specs} == {
        "OMGP (M=3)": None, "OMGP (M=4)": None, "NGGP": "hutchinson",
        "CGP-Flow (M=2)": "hutchinson", "CGP-Flow (M=3)": "hutchinson"}
    with pytest.raises(ValueError, match="trace"):
        _select_specs("paper", None, None, None, trace="brute")
    args = build_parser().parse_args(["reproduce", "grasping", "--trace", "hutchinson"])
    assert args.trace == "hutchinson"


def test_module_entry_point_is_the_cli_with_scaling_and_estimate(monkeypatch):
    import cgp_gpytorch_tasks.cli as cli
    import cgp_gpytorch_tasks.grasping.reproduce as rep

    seen = {}
    monkeypatch.setattr(cli, "_reproduce", lambda args: seen.update(vars(args)) or 0)
    assert rep.main(["--preset", "tiny", "--scaling", "standardize", "--estimate",
                     "--trace", "exact"]) == 0
    assert seen["task"] == "grasping" and seen["preset"] == "tiny"
    assert seen["scaling"] == "standardize" and seen["estimate"] and seen["trace"] == "exact"


def test_cli_estimate_prints_the_extrapolated_time(monkeypatch, capsys):
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    calls = []

    def fake(preset, **kwargs):
        calls.append((preset, kwargs))
        return {"OMGP (M=3)": {"estimated_seconds": 90.0}, "NGGP": {"estimated_seconds": 30.0}}

    monkeypatch.setattr(rep, "estimate_training_time", fake)
    assert main(["reproduce", "grasping", "--preset", "paper", "--estimate", "--quiet"]) == 0
    assert calls == [("paper", {"models": None, "batch_size": None, "progress": False})]
    assert "estimated training time of the paper preset: 2.0 min" in capsys.readouterr().out


def test_summary_pools_the_seeds_and_compares_every_model_with_the_reference():
    """Each model's row pools its seeds' executions, and its χ² test against the reference model
    is the contingency test of the two pooled tables (scipy's, with Yates' correction)."""
    import scipy.stats

    from cgp_gpytorch_tasks.evaluation import ModelSpec
    from cgp_gpytorch_tasks.grasping.reproduce import FAILURE_KINDS, _summarise

    def run(model, seed, successes, executions=400):
        return {"model": model, "seed": seed, "successes": successes, "executions": executions,
                "rate": successes / executions, "successes_40": successes // 10,
                "executions_40": 40, "train_seconds": 10.0 + seed, "train_cpu_seconds": 9.0 + seed,
                "seconds_per_step": 0.1, "action_ms": 5.0,
                "by_num_modes": {"1": {"successes": successes, "executions": executions}},
                "failures_by_leg_kind": {k: (executions - successes if k == "expert" else 0)
                                         for k in FAILURE_KINDS}}

    specs = [ModelSpec(REFERENCE_MODEL, "CGP-Flow"), ModelSpec("NGGP", "NGGP")]
    rows = [run(REFERENCE_MODEL, 0, 380), run(REFERENCE_MODEL, 1, 370),
            run("NGGP", 0, 350), run("NGGP", 1, 360)]
    summary = _summarise(specs, rows)
    ref, other = summary[REFERENCE_MODEL], summary["NGGP"]
    assert (ref["successes"], ref["executions"]) == (750, 800)
    assert (other["successes"], other["executions"]) == (710, 800)
    assert ref["train_cpu_seconds_max"] == 10.0 and "p" not in ref
    expected = scipy.stats.chi2_contingency([[750, 50], [710, 90]], correction=True)
    assert other["reference"] == REFERENCE_MODEL
    assert other["chi2"] == pytest.approx(expected.statistic)
    assert other["p"] == pytest.approx(expected.pvalue)
    assert ref["rate_by_num_modes"] == {"1": 750 / 800}
    assert ref["failures_by_leg_kind"]["expert"] == 50


def test_temperature_reaches_the_evaluation_and_is_chosen_on_validation_states(tmp_path, monkeypatch):
    """``temperature``: a number executes every policy at it; ``"validation"`` picks, per
    training, the largest τ within one standard error of the best validation success (at states
    other than the test states); bad values are refused before any training."""
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    assert rep.pick_temperature({"1.0": 0.90, "0.5": 0.95, "0.3": 0.951}, 400) == 0.5
    assert rep.pick_temperature({"1.0": 0.90, "0.5": 0.80}, 400) == 1.0
    assert rep.pick_temperature({"1.0": 1.0, "0.5": 1.0}, 10) == 1.0
    assert not np.array_equal(rep.draw_validation_states(5, 0), rep.draw_test_states(5, 0))
    for bad in ([], [0.5, -1.0]):
        with pytest.raises(ValueError, match="temperature"):
            rep.choose_temperature(None, 0, temperatures=bad)
    report = rep.reproduce("tiny", out=str(tmp_path), models=["CGP-Flow (M=2)"],
                           temperature="validation", progress=False, figures=False)
    run = report["runs"][0]
    assert run["temperature"] in rep.TEMPERATURES
    assert set(run["validation_rates"]) == {str(t) for t in rep.TEMPERATURES}
    assert run["temperature"] == rep.pick_temperature(run["validation_rates"], 12 * rep.VALIDATION_DRAWS)
    cold = rep.reproduce("tiny", out=str(tmp_path), models=["CGP-Flow (M=2)"], temperature=0.3,
                         resume=True, progress=False, figures=False)["runs"][0]
    assert cold["temperature"] == 0.3 and "validation_rates" not in cold
    for bad in (0, -1.0, "warm"):
        with pytest.raises(ValueError, match="temperature"):
            rep.reproduce("tiny", out=str(tmp_path / "bad"), temperature=bad, progress=False)
    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--preset", "tiny", "--temperature", "validation",
                 "--out", str(tmp_path)]) == 0 and seen["temperature"] == "validation"
    assert main(["reproduce", "grasping", "--preset", "tiny", "--temperature", "0.5",
                 "--out", str(tmp_path)]) == 0 and seen["temperature"] == 0.5
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "grasping", "--temperature", "cold", "--out", str(tmp_path)])
    assert exit_.value.code == 2
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "ball-shooting", "--temperature", "0.5", "--out", str(tmp_path)])
    assert exit_.value.code == 2


def test_threads_reach_the_training_and_are_refused_when_bad(tmp_path, monkeypatch):
    """``threads``: each training runs on that many torch threads (recorded in its provenance),
    the caller's count is put back, and a bad count is refused before any training."""
    import cgp_gpytorch_tasks.grasping.reproduce as rep
    from cgp_gpytorch_tasks.cli import main

    before = torch.get_num_threads()
    report = rep.reproduce("tiny", out=str(tmp_path), models=["OMGP (M=3)"], threads=2,
                           progress=False, figures=False)
    assert report["threads"] == 2
    assert [p["torch_threads"] for p in report["runs"][0]["provenance_parts"]] == [2]
    assert torch.get_num_threads() == before
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            rep.reproduce("tiny", out=str(tmp_path / "bad"), threads=bad, progress=False)
    seen = {}
    monkeypatch.setattr(rep, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "grasping", "--preset", "tiny", "--threads", "2",
                 "--out", str(tmp_path)]) == 0 and seen["threads"] == 2
    assert main(["reproduce", "grasping", "--preset", "tiny", "--out", str(tmp_path)]) == 0
    assert seen["threads"] == 1
    with pytest.raises(SystemExit) as exit_:  # argparse refuses a count < 1
        main(["reproduce", "grasping", "--preset", "tiny", "--threads", "0", "--out", str(tmp_path)])
    assert exit_.value.code == 2
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "ball-shooting", "--threads", "2", "--out", str(tmp_path)])
    assert exit_.value.code == 2
