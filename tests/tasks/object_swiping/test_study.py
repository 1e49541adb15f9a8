"""The object-swiping study at the tiny preset: outputs, runner equivalence, bad arguments."""

import csv
import json
import math
import os
import shutil

import numpy as np
import pytest
import scipy.stats
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.evaluation.parallel import run_jobs
from cgp_gpytorch_tasks.object_swiping.study import (
    PRESETS,
    build_cells,
    evaluate_policy,
    read_cells,
    reproduce,
    run_cell,
)
from cgp_gpytorch_tasks.object_swiping.summary import (
    compare_with_nggp,
    format_comparisons,
    format_summary,
    format_table2,
    paper_seconds,
    remaining_estimate,
    summarise,
    table2,
    time_spent,
    training_cost_model,
)


class FakeRay:
    """Stand-in for an initialised ``ray`` (remote/wait/get), finishing jobs in reverse order."""

    class _Ref:
        def __init__(self, value):
            self.value = value

    def __init__(self):
        self.options = []

    def remote(self, **options):
        self.options.append(options)

        def decorate(fn):
            class _Remote:
                @staticmethod
                def remote(*args):
                    return FakeRay._Ref(fn(*args))

            return _Remote()

        return decorate

    def wait(self, refs, num_returns=1):
        return list(refs)[-num_returns:], list(refs)[:-num_returns]

    def get(self, ref):
        return ref.value


def _numbers(rows):
    """What must not depend on the runner (everything but the timings)."""
    keys = ("model", "num_modes", "tol", "depth", "training", "seed", "score", "episode_scores",
            "nfe_forward", "nfe_backward", "steps", "final_objective", "fig_actions", "error")
    return [{k: r.get(k) for k in keys} for r in rows]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("swiping_tiny")
    report = reproduce("tiny", out=str(out), workers=0, progress=False)
    return out, report


def test_tiny_study_writes_csv_json_and_figures(tiny_run):
    out, report = tiny_run
    cfg = PRESETS["tiny"]
    n_cells = len(cfg.modes) * len(cfg.tolerances) * len(cfg.depths) * cfg.trainings
    n_cells += len(cfg.tolerances) * len(cfg.depths) * cfg.trainings  # NGGP
    assert len(report["cells"]) == n_cells
    for r in report["cells"]:
        assert r["error"] is None
        assert 0.0 <= r["score"] <= 5.0 and len(r["episode_scores"]) == cfg.episodes
        assert r["nfe_forward"] > 0 and r["nfe_backward"] > 0 and r["train_seconds"] > 0
        assert 0 < r["train_cpu_seconds"] and r["failed_actions"] == 0
        assert len(r["step_rewards"]) == 5 and math.isclose(sum(r["step_rewards"]), r["score"])
        assert np.asarray(r["fig_actions"]).shape == (cfg.fig_samples, 2)
    saved = json.loads((out / "results.json").read_text())
    assert saved["preset"] == "tiny" and len(saved["cells"]) == n_cells
    assert saved["provenance"]["cgp_gpytorch"] == cg.__version__
    assert {c["provenance"]["git_commit"] for c in saved["cells"]} == {saved["provenance"]["git_commit"]}
    assert saved["demonstrations"] == 5 * cfg.demonstrations
    with open(out / "cells.csv") as f:
        assert len(list(csv.DictReader(f))) == n_cells
    with open(out / "table2.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(cfg.depths) * len(cfg.tolerances)
    assert {"depth", "tol", "NGGP", "M=2"} <= set(rows[0])
    assert (out / "summary.csv").exists() and (out / "demonstrations.npz").exists()
    for name in ("fig8_score", "fig9_nfe", "fig10_actions"):
        assert os.path.getsize(out / f"{name}.png") > 10_000
    assert "CGP-Flow" in format_summary(report["summary"])
    assert "NGGP" in format_table2(report["table2"])


def test_parallel_and_ray_runners_give_the_serial_numbers(tiny_run):
    from cgp_gpytorch_tasks.object_swiping import make_dataset

    _, report = tiny_run
    cfg = PRESETS["tiny"]
    states, actions = make_dataset(cfg.demonstrations, seed=0)
    cells = build_cells(cfg, states, actions)
    serial = _numbers(report["cells"])
    pooled = run_jobs(run_cell, cells, workers=2, progress=False)
    assert _numbers(pooled) == serial
    fake = FakeRay()
    assert _numbers(run_jobs(run_cell, cells, ray=fake, progress=False)) == serial
    assert fake.options == [{"num_cpus": 1}]


def test_summary_spread_and_table2_from_rows():
    rows = [
        {"model": "CGP-Flow", "num_modes": 3, "depth": 3, "tol": 1e-2, "score": s, "error": None,
         "nfe_forward": 10.0, "nfe_backward": 8.0, "nfe_forward_per_step": 1.0,
         "nfe_backward_per_step": 0.8, "train_seconds": t, "train_cpu_seconds": t}
        for s, t in ((2.0, 1.0), (4.0, 3.0))
    ] + [{"model": "NGGP", "num_modes": None, "depth": 3, "tol": 1e-2, "score": float("nan"),
          "error": "SolverError: too many steps"}]
    summary = summarise(rows)
    cgp = next(s for s in summary if s["model"] == "CGP-Flow")
    assert cgp["score_mean"] == 3.0 and math.isclose(cgp["score_std"], math.sqrt(2.0))
    assert cgp["trainings"] == 2 and cgp["failed"] == 0
    ng = next(s for s in summary if s["model"] == "NGGP")
    assert ng["failed"] == 1 and math.isnan(ng["score_mean"])
    t2 = table2(summary)
    assert t2[0]["M=3"] == 2.0 and math.isnan(t2[0]["NGGP"])
    # a partial grid: NGGP only at a later (depth, tol); every row still has its column
    partial = summarise([dict(rows[0], tol=1e-3), dict(rows[1], tol=1e-3),
                         dict(rows[0], model="NGGP", num_modes=None, tol=1e-2)])
    t2 = table2(partial)
    assert [set(r) for r in t2] == [{"depth", "tol", "NGGP", "M=3"}] * 2
    assert "NGGP" in format_table2(t2).splitlines()[0]


def test_comparisons_with_nggp_and_the_paper_table():
    def row(model, m, score, nfe, cpu, tol=1e-4):
        return {"model": model, "num_modes": m, "depth": 3, "tol": tol, "score": score,
                "error": None, "nfe_forward": nfe, "nfe_backward": nfe / 2,
                "nfe_forward_per_step": 1.0, "nfe_backward_per_step": 0.5, "train_seconds": cpu,
                "train_cpu_seconds": cpu}

    rows = [row("NGGP", None, 4.0, 100.0, 300.0),
            row("CGP-Flow", 3, 4.5, 80.0, 100.0), row("CGP-Flow", 3, 4.7, 80.0, 118.0),
            row("CGP-Flow", 4, 3.5, 120.0, 150.0),
            row("CGP-Flow", 2, 5.0, 1.0, 1.0, tol=1e-2)]  # no NGGP at this tolerance
    comparisons = compare_with_nggp(summarise(rows))
    assert [c["num_modes"] for c in comparisons] == [3, 4]
    m3, m4 = comparisons
    assert m3["score_difference"] == pytest.approx(4.6 - 4.0) and m3["nfe_ratio"] == 0.8
    assert m3["paper_seconds"] == 218 and m3["paper_ratio"] == pytest.approx(218 / 109)
    assert m3["trainings"] == 2 and m3["trainings_nggp"] == 1
    assert m4["score_difference"] == pytest.approx(-0.5) and m4["nfe_ratio"] == 1.2
    assert m4["paper_ratio"] == pytest.approx(207 / 150)
    assert paper_seconds("NGGP", None, 1e-2) == 236 and math.isnan(paper_seconds("NGGP", None, 0.5))
    text = format_comparisons(comparisons).splitlines()
    assert text[-1] == "CGP-Flow vs NGGP: higher score in 1 of 2, fewer NFE in 1 of 2"  # no test
    assert "score 4.60 ± 0.10 (n=2) vs 4.00 (n=1) (+0.60); " in text[0]
    assert math.isnan(m3["score_p"])  # one NGGP training: no test
    # two NGGP trainings: Welch's test of the trainings' scores, as scipy computes it on them
    rows.append(row("NGGP", None, 4.2, 100.0, 300.0))
    m3, m4 = compare_with_nggp(summarise(rows))
    assert m3["score_p"] == pytest.approx(
        scipy.stats.ttest_ind([4.5, 4.7], [4.0, 4.2], equal_var=False).pvalue)
    assert m4["score_p"] != m4["score_p"]  # one M = 4 training
    text = format_comparisons([m3, m4], alpha=0.1).splitlines()
    assert f"(+0.50, Welch p = {m3['score_p']:.2g})" in text[0] and m3["score_p"] < 0.1
    assert "(Welch p < 0.1: 1 higher, 0 lower)" in text[-1]
    assert "(Welch p < 0.01: 0 higher, 0 lower)" in format_comparisons([m3, m4], alpha=0.01)
    # a tolerance the paper has no row for: no ratio to it
    (odd,) = compare_with_nggp(summarise([dict(r, tol=0.5) for r in rows[:2]]))
    assert math.isnan(odd["paper_seconds"]) and math.isnan(odd["paper_ratio"])
    assert "Table 2 - (-x ours)" in format_comparisons([odd])
    assert "NFE 120 vs 150 (0.80x NGGP's); CPU s 109, Table 2 218 (2.00x ours)" in text[0]


def test_read_cells_skips_only_a_cut_off_last_row(tmp_path):
    path = tmp_path / "cells.jsonl"
    rows = [{"model": "NGGP", "training": 0}, {"model": "NGGP", "training": 1}]
    lines = [json.dumps({"header": {"preset": "tiny"}}), *map(json.dumps, rows)]
    path.write_text("\n".join(lines) + "\n" + lines[1][:10])  # a row being appended
    assert read_cells(path) == ({"preset": "tiny"}, rows)
    path.write_text("\n".join([lines[0], lines[1][:10], lines[2]]) + "\n")  # broken in the middle
    with pytest.raises(json.JSONDecodeError):
        read_cells(path)


def test_time_spent_sums_the_finished_trainings():
    rows = [{"train_cpu_seconds": 100.0, "eval_seconds": 5.0},
            {"train_cpu_seconds": 50.0, "eval_seconds": 2.5},
            {"train_cpu_seconds": float("nan"), "eval_seconds": float("nan")}]  # a failed training
    assert time_spent(rows) == {"trainings": 3, "train_cpu_seconds": 150.0, "eval_seconds": 7.5}
    assert time_spent([]) == {"trainings": 0, "train_cpu_seconds": 0.0, "eval_seconds": 0.0}


def test_training_cost_model_recovers_a_linear_cost_per_model_and_depth():
    def row(model, depth, nfe, cpu, error=None):
        return {"model": model, "depth": depth, "nfe_forward": 0.6 * nfe, "nfe_backward": 0.4 * nfe,
                "train_cpu_seconds": cpu, "error": error}

    # CGP-Flow depth 3: 60 s + 50 s per million NFE, exactly; NGGP: one point too few
    rows = [row("CGP-Flow", 3, n, 60.0 + 50.0 * n / 1e6) for n in (0.5e6, 1.0e6, 1.6e6)]
    rows += [row("CGP-Flow", 3, 2e6, float("nan"), error="FittingError: ..."),  # failed: skipped
             row("NGGP", 3, 1e6, 100.0), row("NGGP", 3, 2e6, 150.0),
             row("CGP-Flow", 5, 1e6, 80.0), row("CGP-Flow", 5, 1e6, 90.0), row("CGP-Flow", 5, 1e6, 85.0)]
    (fit,) = training_cost_model(rows)  # depth 5: no spread in NFE, no fit
    assert (fit["model"], fit["depth"], fit["trainings"]) == ("CGP-Flow", 3, 3)
    assert fit["fixed_seconds"] == pytest.approx(60.0) and fit["r2"] == pytest.approx(1.0)
    assert fit["seconds_per_million_nfe"] == pytest.approx(50.0)
    noisy = training_cost_model(rows[:3] + [row("CGP-Flow", 3, 1.0e6, 140.0)])[0]
    assert noisy["trainings"] == 4 and 0.0 < noisy["r2"] < 1.0


def test_remaining_estimate_counts_each_training_at_its_configurations_mean():
    from types import SimpleNamespace

    def row(model, m, cpu):
        return {"model": model, "num_modes": m, "depth": 3, "tol": 1e-2, "train_cpu_seconds": cpu}

    finished = [row("CGP-Flow", 3, 100.0), row("CGP-Flow", 3, 200.0), row("NGGP", None, 50.0),
                row("NGGP", None, float("nan"))]  # a failed training counts for nothing
    todo = [SimpleNamespace(key=("CGP-Flow", 3, 3, 1e-2)),  # its configuration's mean: 150
            SimpleNamespace(key=("CGP-Flow", 5, 3, 1e-2))]  # none yet: the mean of all, 350 / 3
    est = remaining_estimate(todo, finished)
    assert est["trainings"] == 2 and math.isclose(est["cpu_seconds"], 150.0 + 350.0 / 3)
    assert remaining_estimate([], finished) == {"trainings": 0, "cpu_seconds": 0.0}
    assert math.isnan(remaining_estimate(todo[:1], [])["cpu_seconds"])


def test_evaluate_policy_scores_a_perfect_policy():
    """A stand-in policy that samples the expert's action: scores near 5, deterministic by seed."""
    import torch

    from cgp_gpytorch_tasks.object_swiping import Expert

    class ExpertPolicy:
        dtype, device = torch.float64, torch.device("cpu")

        def predict(self, x):
            a = Expert(seed=int(torch.randint(0, 2**31 - 1, ()))).sample(x.numpy())
            return torch.distributions.Normal(torch.as_tensor(a), 1e-6)

    a = evaluate_policy(ExpertPolicy(), 3, seed=5)
    b = evaluate_policy(ExpertPolicy(), 3, seed=5)
    assert a.shape == (3,) and np.array_equal(a, b) and a.mean() >= 4.0


class _FailingExpert:
    """The expert's action, except that a draw below ``rate`` fails its "solve" (as a flow's
    sampling solve that meets non-finite dynamics): the whole batch's sample raises."""

    dtype, device, num_outputs = torch.float64, torch.device("cpu"), 2

    def __init__(self, rate):
        self.rate = rate

    def predict(self, x):
        from cgp_gpytorch_tasks.object_swiping import Expert

        rate = self.rate

        class Dist:
            def sample(self):
                if bool((torch.rand(len(x)) < rate).any()):
                    raise cg.SolverError("non-finite values in the dynamics")
                return torch.as_tensor(Expert(seed=int(torch.randint(0, 2**31 - 1, ()))).sample(x.numpy()))

        return Dist()


def test_evaluate_policy_counts_failed_actions_as_steps_that_swipe_nothing():
    """Every draw failing: nothing is swiped and every step counts; a third failing: the episodes
    go on around the failed steps, deterministically, and an episode's score never exceeds what
    its successful steps could swipe with the table's five objects."""
    ev = evaluate_policy(_FailingExpert(1.0), 3, seed=1, details=True)
    assert ev["scores"].tolist() == [0.0] * 3 and ev["failed"].tolist() == [5] * 3
    ev = evaluate_policy(_FailingExpert(0.3), 8, seed=2, details=True)
    again = evaluate_policy(_FailingExpert(0.3), 8, seed=2, details=True)
    scores, failed = ev["scores"], ev["failed"]
    assert all(np.array_equal(ev[k], again[k]) for k in ev)
    assert ev["step_rewards"].shape == (8, 5) and np.array_equal(ev["step_rewards"].sum(1), scores)
    assert 0 < failed.sum() < 5 * 8 and (scores[failed == 5] == 0).all()
    assert scores[failed == 0].mean() >= 4.0  # the expert where it did not fail


@pytest.mark.parametrize("kwargs, name", [
    ({"preset": "huge"}, "preset"),
    ({"trainings": 0}, "trainings"),
    ({"workers": -2}, "workers"),
    ({"encoding": "binary"}, "encoding"),
    ({"modes": [0, 2]}, "modes"),
    ({"tolerances": [0.0]}, "tolerances"),
    ({"depths": []}, "depths"),
    ({"episodes": 1.5}, "episodes"),
    ({"context": "fork"}, "context"),
    ({"nggp": "yes"}, "nggp"),
    ({"mixing": "gated"}, "mixing"),
    ({"gate_lr_ratio": -1.0}, "gate_lr_ratio"),
    ({"gate_lr_ratio": 1.0}, "gate_lr_ratio.*mixing='state'"),  # the preset's Π is constant
    ({"seed": -1}, "seed"),
    ({"out": ""}, "out"),
    ({"ray": object()}, "ray"),
])
def test_bad_arguments_raise_value_error_naming_them(kwargs, name, tmp_path):
    kwargs = {"out": str(tmp_path), **kwargs}
    preset = kwargs.pop("preset", "tiny")
    with pytest.raises(ValueError, match=name):
        reproduce(preset, progress=False, figures=False, **kwargs)


def test_cli_entry_point_passes_the_namespace_on(tmp_path):
    import argparse

    from cgp_gpytorch_tasks.object_swiping.study import run_from_args

    args = argparse.Namespace(preset="tiny", out=str(tmp_path), trainings=0, quiet=True)
    with pytest.raises(ValueError, match="trainings"):
        run_from_args(args)
    with pytest.raises(ValueError, match="encoding"):
        run_from_args(argparse.Namespace(preset="tiny", out=str(tmp_path), encoding="bits"))


def test_resume_runs_only_the_unfinished_trainings(tiny_run, tmp_path, monkeypatch):
    """A study cut after its first training: ``resume=True`` keeps that row, runs the rest and
    reports the uninterrupted study's numbers; other settings are refused."""
    import cgp_gpytorch_tasks.object_swiping.study as study

    full_out, report = tiny_run
    lines = (full_out / "cells.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["header"]["preset"] == "tiny" and len(lines) == 1 + len(report["cells"])
    (tmp_path / "cells.jsonl").write_text("\n".join(lines[:2]) + "\n")  # header + one training
    ran = []
    real = study.run_cell
    monkeypatch.setattr(study, "run_cell", lambda cell: ran.append(study._cell_id(cell)) or real(cell))
    resumed = reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False, resume=True)
    assert len(ran) == len(report["cells"]) - 1 and study._cell_id(json.loads(lines[1])) not in ran
    assert _numbers(resumed["cells"]) == _numbers(report["cells"])
    with pytest.raises(ValueError, match=r"resume.*other settings \(settings\)"):
        reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False, resume=True,
                  episodes=3)


def test_resume_evaluates_again_a_training_whose_evaluation_failed(tiny_run, tmp_path, monkeypatch):
    """A row whose evaluation failed as a whole is not finished: ``resume=True`` evaluates that
    training again from its finished checkpoint (no optimiser step) and keeps the other rows."""
    import cgp_gpytorch_tasks.object_swiping.study as study

    full_out, report = tiny_run
    shutil.copytree(full_out / "checkpoints", tmp_path / "checkpoints")
    lines = (full_out / "cells.jsonl").read_text().splitlines()
    broken = dict(json.loads(lines[1]), score=float("nan"), error="evaluation: SolverError: boom")
    (tmp_path / "cells.jsonl").write_text("\n".join([lines[0], json.dumps(broken)] + lines[2:]) + "\n")
    ran, steps = [], []
    real_cell = study.run_cell
    monkeypatch.setattr(study, "run_cell", lambda cell: ran.append(study._cell_id(cell)) or real_cell(cell))
    for cls in (cg.CGPFlow, cg.NGGP):
        monkeypatch.setattr(cls, "objective", lambda *a, _real=cls.objective, **k:
                            steps.append(1) or _real(*a, **k))
    resumed = reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False, resume=True)
    assert ran == [study._cell_id(broken)] and steps == []
    assert _numbers(resumed["cells"]) == _numbers(report["cells"])


def test_state_mixing_reaches_the_cgp_flows_only_and_is_a_training_setting(tiny_run, tmp_path):
    """``mixing="state"``: the CGP-Flows get a gate (NGGP has no mixing weights); the setting is
    in the header, so a folder of constant-Π trainings does not resume under it, while the
    header of the constant (default) grid is the one written before the option existed."""
    from dataclasses import replace

    from cgp_gpytorch_tasks.object_swiping.study import cell_spec

    full_out, _ = tiny_run
    cfg = replace(PRESETS["tiny"], mixing="state", gate_lr_ratio=1.0)
    kwargs = cell_spec("CGP-Flow", 2, 1e-2, 3, cfg).model_kwargs
    assert kwargs["mixing"] == "state" and kwargs["gate_lr_ratio"] == 1.0
    assert "mixing" not in cell_spec("NGGP", None, 1e-2, 3, cfg).model_kwargs
    assert "mixing" not in cell_spec("CGP-Flow", 2, 1e-2, 3, PRESETS["tiny"]).model_kwargs
    header = json.loads((full_out / "cells.jsonl").read_text().splitlines()[0])["header"]
    assert "mixing" not in header["settings"]
    (tmp_path / "cells.jsonl").write_text((full_out / "cells.jsonl").read_text())
    with pytest.raises(ValueError, match=r"other settings \(settings\)"):
        reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False,
                  resume=True, mixing="state")
    report = reproduce("tiny", out=str(tmp_path / "state"), workers=0, progress=False,
                       figures=False, mixing="state", gate_lr_ratio=1.0, nggp=False)
    assert report["settings"]["mixing"] == "state" and report["settings"]["gate_lr_ratio"] == 1.0
    assert all(r["error"] is None for r in report["cells"])


def test_resume_grows_the_grid(tiny_run, tmp_path, monkeypatch):
    """Trainings of a smaller grid are kept when the study grows (here: a second training per
    configuration); only the new ones run."""
    import cgp_gpytorch_tasks.object_swiping.study as study

    full_out, report = tiny_run
    (tmp_path / "cells.jsonl").write_text((full_out / "cells.jsonl").read_text())
    ran = []
    real = study.run_cell
    monkeypatch.setattr(study, "run_cell", lambda cell: ran.append(cell.training) or real(cell))
    grown = reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False,
                      resume=True, trainings=2)
    assert ran == [1] * len(report["cells"])  # one new training per configuration
    kept = [r for r in grown["cells"] if r["training"] == 0]
    assert _numbers(kept) == _numbers(report["cells"])
    assert all(s["trainings"] == 2 for s in grown["summary"])


def test_resume_continues_a_training_killed_mid_round(tiny_run, tmp_path, monkeypatch):
    """A kill inside a CGP-Flow's M-step: the resumed study continues that training from its
    checkpoint and reports the uninterrupted study's numbers (NFE counts included)."""
    import cgp_gpytorch as cg
    import cgp_gpytorch_tasks.object_swiping.study as study

    _, report = tiny_run
    monkeypatch.setattr(study, "CHECKPOINT_EVERY", 0.0)  # a checkpoint after every step
    objective, calls = cg.CGPFlow.objective, [0]

    def dying(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 2:  # the second M-step: the checkpoint after the first one is on disk
            raise KeyboardInterrupt
        return objective(self, *args, **kwargs)

    monkeypatch.setattr(cg.CGPFlow, "objective", dying)
    with pytest.raises(KeyboardInterrupt):
        reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False)
    stored = list((tmp_path / "checkpoints").glob("CGP-Flow_M2_*.pt"))
    assert len(stored) == 1 and isinstance(cg.load(stored[0]), cg.CGPFlow)

    def counting(self, *args, **kwargs):
        calls[0] += 1
        return objective(self, *args, **kwargs)

    monkeypatch.setattr(cg.CGPFlow, "objective", counting)
    calls[0] = 0
    resumed = reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False,
                        resume=True)
    resumed_calls, calls[0] = calls[0], 0
    reproduce("tiny", out=str(tmp_path / "fresh"), workers=0, progress=False, figures=False)
    assert resumed_calls == calls[0] - 1  # the resumed flow ran only its remaining step
    assert _numbers(resumed["cells"]) == _numbers(report["cells"])
    assert all(r["train_cpu_seconds"] > 0 for r in resumed["cells"])
    # the killed training ran in two parts, the others in one
    parts = sorted(len(r["provenance_parts"]) for r in resumed["cells"])
    assert parts[-1] == 2 and parts[:-1] == [1] * (len(parts) - 1)


def test_report_summarises_the_finished_trainings_without_training(tiny_run, tmp_path, monkeypatch):
    """``train=False`` on a grid half done (its last row cut off mid-write, as by a kill or a
    running call): the finished trainings are summarised, nothing trains, cells.jsonl is only
    read; a resumed run drops the cut-off row and finishes the grid."""
    import cgp_gpytorch_tasks.object_swiping.study as study

    full_out, report = tiny_run
    lines = (full_out / "cells.jsonl").read_text().splitlines()
    log = tmp_path / "cells.jsonl"
    log.write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])  # one row and a partial second
    before = log.read_text()
    monkeypatch.setattr(study, "run_cell", lambda cell: pytest.fail("trained"))
    partial = reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False,
                        train=False, trainings=2)  # a larger grid: only what is finished
    assert log.read_text() == before and not (tmp_path / "demonstrations.npz").exists()
    assert _numbers(partial["cells"]) == _numbers(report["cells"][:1])
    assert (tmp_path / "results.json").exists() and (tmp_path / "table2.csv").exists()
    # the rest of the grid, at the one finished training's CPU s where its configuration has none
    rest = partial["remaining_before"]
    assert rest["trainings"] == 2 * len(report["cells"]) - 1
    assert rest["cpu_seconds"] > 0
    (row,) = report["cells"][:1]
    assert partial["spent"] == {"trainings": 1, "train_cpu_seconds": row["train_cpu_seconds"],
                                "eval_seconds": row["eval_seconds"]}
    assert partial["cost_model"] == []  # one training fits no line
    with pytest.raises(ValueError, match="no finished training"):
        reproduce("tiny", out=str(tmp_path / "empty"), workers=0, progress=False, train=False)
    monkeypatch.undo()
    resumed = reproduce("tiny", out=str(tmp_path), workers=0, progress=False, figures=False,
                        resume=True)
    assert _numbers(resumed["cells"]) == _numbers(report["cells"])
    assert len(log.read_text().splitlines()) == 1 + len(report["cells"])


def test_cli_carries_resume(tmp_path, monkeypatch):
    import cgp_gpytorch_tasks.object_swiping.study as study
    from cgp_gpytorch_tasks.cli import main

    seen = {}
    monkeypatch.setattr(study, "reproduce", lambda *a, **k: seen.update(k) or {})
    assert main(["reproduce", "object-swiping", "--preset", "tiny", "--resume", "--out", str(tmp_path)]) == 0
    assert seen["resume"] is True and seen["train"] is True
    assert main(["reproduce", "object-swiping", "--report", "--out", str(tmp_path)]) == 0
    assert seen["train"] is False
    with pytest.raises(ValueError, match="--resume"):
        main(["reproduce", "ball-shooting", "--preset", "tiny", "--resume", "--traceback",
              "--out", str(tmp_path)])


#: The paper grid's record, complete (docs/results/object_swiping.md reports it).
PAPER_GRID_RECORD = os.path.join(os.path.dirname(__file__), "..", "..", "..", "docs", "results",
                                 "runs", "object_swiping_paper", "cells.jsonl")
PAPER_GRID = {"trainings": 10, "tolerances": (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)}


def test_the_committed_paper_grid_is_complete_and_its_report_reads_from_its_rows(tmp_path, monkeypatch):
    """The committed ``cells.jsonl`` is still this code's paper grid (its header is what
    ``reproduce`` writes, else ``--resume`` would refuse it), holds all 500 trainings once each
    (50 configurations of ten), and ``--report`` gives, without training, every CGP-Flow against
    NGGP as computed from those rows: each side's mean score, Welch's test of the two sets of
    scores (scipy's), and the NFE ratio."""
    import cgp_gpytorch_tasks.object_swiping.study as study

    _, rows = read_cells(PAPER_GRID_RECORD)
    assert len(rows) == 500 and len({study._cell_id(r) for r in rows}) == 500
    configs = {(r["model"], r["num_modes"], r["depth"], r["tol"]) for r in rows}
    expected = {(model, m, depth, tol) for depth in (3, 5) for tol in PAPER_GRID["tolerances"]
                for model, m in [("NGGP", None)] + [("CGP-Flow", m) for m in (2, 3, 4, 5)]}
    assert configs == expected
    shutil.copy(PAPER_GRID_RECORD, tmp_path / "cells.jsonl")
    monkeypatch.setattr(study, "run_cell", lambda cell: pytest.fail("trained"))
    report = reproduce("paper", out=str(tmp_path), progress=False, figures=False, train=False,
                       **PAPER_GRID)
    assert len(report["cells"]) == 500 and report["remaining_before"]["trainings"] == 0
    assert all(r["error"] is None and math.isfinite(r["score"]) for r in report["cells"])
    comparisons = report["comparisons"]
    assert len(comparisons) == 40
    by_config: dict[tuple, list[dict]] = {}
    for r in rows:
        by_config.setdefault((r["model"], r["num_modes"], r["depth"], r["tol"]), []).append(r)
    for c in comparisons:
        flow = by_config[("CGP-Flow", c["num_modes"], c["depth"], c["tol"])]
        nggp = by_config[("NGGP", None, c["depth"], c["tol"])]
        assert c["trainings"] == c["trainings_nggp"] == 10
        scores, scores_nggp = [r["score"] for r in flow], [r["score"] for r in nggp]
        assert c["score_difference"] == pytest.approx(np.mean(scores) - np.mean(scores_nggp))
        assert c["score_p"] == pytest.approx(
            scipy.stats.ttest_ind(scores, scores_nggp, equal_var=False).pvalue)
        nfe = lambda rs: np.mean([r["nfe_forward"] + r["nfe_backward"] for r in rs])  # noqa: E731
        assert c["nfe_ratio"] == pytest.approx(nfe(flow) / nfe(nggp))
        assert c["paper_ratio"] == pytest.approx(
            paper_seconds("CGP-Flow", c["num_modes"], c["tol"])
            / np.mean([r["train_cpu_seconds"] for r in flow]))


def test_solver_gaps_of_the_grid_read_every_trainings_checkpoint(tiny_run, tmp_path, capsys):
    """At the trainings' own tolerance the gap is exactly zero; a missing checkpoint is named."""
    from cgp_gpytorch_tasks.object_swiping.solver_gap import (
        grid_solver_gaps,
        main,
        read_solver_gaps,
    )

    out, report = tiny_run
    same = grid_solver_gaps(str(out), [1e-2], tol=1e-2, progress=False)
    assert len(same) == len(report["cells"]) and all(r["gap"] == 0.0 for r in same)
    main(["--out", str(out), "--tolerances", "1e-2"])
    written = read_solver_gaps(str(out / "solver_gap.csv"))
    assert [{k: r[k] for k in ("model", "num_modes", "tol", "training", "score")} for r in written] == \
        [{k: r[k] for k in ("model", "num_modes", "tol", "training", "score")} for r in same]
    assert all(math.isfinite(r["accurate"]) for r in written)
    assert "mean gap" in capsys.readouterr().out
    for name in ("cells.jsonl", "demonstrations.npz"):
        shutil.copy(out / name, tmp_path / name)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        grid_solver_gaps(str(tmp_path), [1e-2], progress=False)
