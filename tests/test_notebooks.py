"""Every notebook runs top to bottom in smoke mode (CGP_SMOKE=1 shrinks the schedules)."""

import os
import pathlib
import re

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((pathlib.Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))
#: a call that draws: pyplot's, or one of the tasks' ``plot_*`` helpers
DRAWS = re.compile(r"\b(plt\.\w+|plot_\w+)\(")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("CGP_SMOKE", "1")
    # the kernel's own inline backend, so that a figure the notebook draws must show as an image
    monkeypatch.delenv("MPLBACKEND", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    root = str(path.parents[1])
    monkeypatch.setenv("PYTHONPATH", root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    blank = [c.source.splitlines()[0] for c in nb.cells if c.cell_type == "code"
             and DRAWS.search(c.source) and not any("image/png" in o.get("data", {}) for o in c.outputs)]
    assert not blank, f"cells that draw but show no figure: {blank}"
