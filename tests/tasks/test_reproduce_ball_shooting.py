"""A smoke run of the whole ball-shooting pipeline at the tiny preset, and the CLI."""

import json
import os

import pytest
import torch

from cgp_gpytorch_tasks.ball_shooting.reproduce import PRESETS, format_table, reproduce
from cgp_gpytorch_tasks.cli import build_parser, main


def test_tiny_pipeline_writes_table_json_csv_and_figures(tmp_path):
    report = reproduce("tiny", seeds=2, out=str(tmp_path), progress=False)
    names = [s.name for s in PRESETS["tiny"]["models"]]
    assert list(report["summary"]) == names
    for name in names:
        s = report["summary"][name]
        assert s["executions"] == 2 * PRESETS["tiny"]["executions"]
        assert 0 <= s["wilson_low"] <= s["rate"] <= s["wilson_high"] <= 1
        assert s["train_seconds"] > 0 and s["action_ms"] > 0
        if not name.startswith("CGP-Flow"):
            assert 0 <= s["p_vs_cgp_flow"] <= 1
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["preset"] == "tiny" and len(saved["runs"]) == 2 * len(names)
    assert saved["provenance"]["torch"] == torch.__version__
    lines = (tmp_path / "results.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 2 * len(names)
    pngs = sorted(p.name for p in tmp_path.glob("policy_*.png"))
    assert len(pngs) == len(names)
    assert all(os.path.getsize(tmp_path / p) > 10_000 for p in pngs)
    assert "CGP-Flow" in format_table(report["summary"])


def test_reproduce_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="preset"):
        reproduce("huge", out=str(tmp_path))
    with pytest.raises(ValueError, match="seeds"):
        reproduce("tiny", seeds=0, out=str(tmp_path))
    with pytest.raises(ValueError, match="models"):
        reproduce("tiny", models=["SVM"], out=str(tmp_path))


def test_cli_answers_a_refused_argument_in_one_line(tmp_path, capsys):
    argv = ["reproduce", "grasping", "--preset", "tiny", "--gate-lr-ratio", "10", "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("cgp-flows reproduce: error: `gate_lr_ratio`") and "Traceback" not in err
    assert "mixing=None (the default: constant)" in err
    assert not any(tmp_path.iterdir())  # refused before anything ran
    with pytest.raises(ValueError, match="gate_lr_ratio"):  # --traceback: the exception itself
        main([*argv, "--traceback"])
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "ball-shooting", "--resume", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "--resume" in capsys.readouterr().err


def test_cli_parses_and_runs_a_subset(tmp_path, capsys):
    args = build_parser().parse_args(["reproduce", "ball-shooting", "--preset", "paper", "--seeds", "3"])
    assert args.preset == "paper" and args.seeds == 3
    assert main(["reproduce", "ball-shooting", "--preset", "tiny", "--models", "OMGP",
                 "--out", str(tmp_path), "--quiet"]) == 0
    assert "OMGP" in capsys.readouterr().out


def test_gate_fit_iterations_reach_the_gated_ball_shooting_models(tmp_path):
    report = reproduce("tiny", out=str(tmp_path), models=["OMGP"], mixing="state",
                       gate_fit_iterations=5, progress=False, figures=False)
    assert report["gate_fit_iterations"] == 5
    assert [s["model_kwargs"]["gate_fit_iterations"] for s in report["specs"]] == [5]
    with pytest.raises(ValueError, match="gate_fit_iterations"):
        reproduce("tiny", out=str(tmp_path), gate_fit_iterations=5)
