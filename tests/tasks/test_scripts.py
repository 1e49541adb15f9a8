"""The scripts a user runs by hand still run: every benchmark at a tiny size, ``cgp-flows demo``,
and the generated notebooks match the ``make_notebook`` scripts that write them.

The benchmarks are not tests of speed (nothing here asserts a time); these checks only keep
them from rotting while the library changes under them.
"""

import importlib
import json
import math
import os
import pathlib
import subprocess
import sys

import nbformat
import pytest

from cgp_gpytorch_tasks.cli import main
from cgp_gpytorch_tasks.notebook_builder import build_notebook

ROOT = pathlib.Path(__file__).resolve().parents[2]

# (module, tiny arguments, a line its report must print)
BENCHMARKS = [
    ("cgp_gpytorch_tasks.benchmarks.auto_modes_bench", ["--seeds", "1", "--rounds", "1", "--m-steps", "2"], "crossing lines"),
    ("cgp_gpytorch_tasks.benchmarks.cgp_flow_bench", ["--scale", "0.002", "--rnode", "0.0"], "NFE/step"),
    ("cgp_gpytorch_tasks.benchmarks.dp_bench", ["--repeats", "1", "--sizes", "50", "--steps", "2"], "SVI step median"),
    ("cgp_gpytorch_tasks.benchmarks.exact_gp_bench", ["--n", "50", "--outputs", "1", "--repeats", "1"], "fused"),
    ("cgp_gpytorch_tasks.benchmarks.flows_bench", ["--before", "none", "--rounds", "1", "--repeats", "1",
                                      "--only", "swiping", "--no-native"], "after  default"),
    ("cgp_gpytorch_tasks.benchmarks.omgp_bench", ["--repeats", "1", "--predict-only"], "median"),
    ("experiments.quality_check", ["--seeds", "1", "--n", "40", "--steps-scale", "0.01",
                                   "--width", "8", "--only", "SparseOMGP (M=4)"],
     "medians over 1 seeds"),
    ("cgp_gpytorch_tasks.ball_shooting.benchmark", ["--batch", "10", "--single", "2", "--repeats", "1"], "per shot"),
    ("cgp_gpytorch_tasks.object_swiping.benchmark", ["--steps", "2", "--episodes", "2", "--repeats", "1",
                                        "--random-episodes", "5"], "random actions"),
]


@pytest.mark.parametrize("module, argv, expected", BENCHMARKS, ids=[b[0] for b in BENCHMARKS])
def test_benchmark_script_runs_at_a_tiny_size(module, argv, expected, monkeypatch, capsys):
    script = importlib.import_module(module)
    monkeypatch.setattr(sys, "argv", [module, *argv])  # some scripts read sys.argv themselves
    script.main()
    assert expected in capsys.readouterr().out


def test_demo_command_writes_its_figure_and_summary(tmp_path, capsys):
    assert main(["demo", "--rounds", "1", "--quiet", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary == json.loads(capsys.readouterr().out)
    assert summary["num_modes"] == 4 and math.isfinite(summary["test_nll"])
    assert (tmp_path / "omgp_demo.png").stat().st_size > 10_000


@pytest.mark.parametrize("module", ["cgp_gpytorch_tasks.object_swiping.make_notebook", "cgp_gpytorch_tasks.grasping.make_notebook"])
def test_committed_notebook_is_what_its_script_writes(module):
    script = importlib.import_module(module)
    built = script.build()
    committed = nbformat.read(script.DEFAULT_PATH, as_version=4)
    cells = lambda nb: [(c.cell_type, c.source) for c in nb.cells]  # noqa: E731
    assert cells(committed) == cells(built), (
        f"{script.DEFAULT_PATH.name} differs from {module}: run `python -m {module}`")
    assert [c.id for c in committed.cells] == [c.id for c in built.cells]
    assert script.DEFAULT_PATH.parent == ROOT / "notebooks"


def test_notebook_cell_ids_are_stable_and_unique():
    cells = [("md", "# Title"), ("code", "x = 1"), ("code", "x = 1"), ("md", "x = 1")]
    ids = [c.id for c in build_notebook(cells).cells]
    assert ids == [c.id for c in build_notebook(cells).cells]  # nbformat's own ids are random
    assert len(set(ids)) == len(ids)
    # inserting a cell leaves the other cells' ids as they were
    inserted = [c.id for c in build_notebook([cells[0], ("md", "new"), *cells[1:]]).cells]
    assert [inserted[0], *inserted[2:]] == ids
    nbformat.validate(build_notebook(cells))


def test_the_plotting_helpers_leave_matplotlibs_backend_as_it_is():
    """Importing the tasks' plotting modules must not switch the backend (it had been set to Agg
    at import, which turned a notebook's inline figures off); a fresh process, since the switch
    happened once per process."""
    code = ("import matplotlib; matplotlib.use('svg'); "
            "import cgp_gpytorch_tasks.ball_shooting.plots, cgp_gpytorch_tasks.grasping.plots, cgp_gpytorch_tasks.object_swiping.plots; "
            "import cgp_gpytorch_tasks.ball_shooting.reproduce, cgp_gpytorch_tasks.grasping.reproduce, cgp_gpytorch_tasks.object_swiping.study; "
            "print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.stdout.strip() == "svg"
