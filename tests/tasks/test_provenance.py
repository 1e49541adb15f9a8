"""The provenance stored with every study's results."""

import re
import subprocess

import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.evaluation import provenance, training_provenance


def test_provenance_names_the_library_the_checkout_and_the_environment():
    p = provenance()
    assert p["cgp_gpytorch"] == cg.__version__ and p["torch"] == torch.__version__
    assert p["torch_threads"] == torch.get_num_threads() and p["machine"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # not a git checkout: nothing to name
        assert p["git_commit"] is None and p["git_dirty"] is None
    else:
        assert re.fullmatch(r"[0-9a-f]{12}", p["git_commit"]) and p["git_commit"] == head
        assert isinstance(p["git_dirty"], bool)


def test_training_provenance_lists_the_parts_of_a_resumed_training(tmp_path, monkeypatch):
    """A fresh run starts the list, a resumed one appends its entry, a re-read of a finished
    training adds none, and a checkpoint from before the sidecar counts one unknown part."""
    import importlib
    import json

    from tests.conftest import crossing_lines

    x, y, _ = crossing_lines(n=30, seed=1)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=6)
    path = tmp_path / "run.pt"
    schedule = {"rounds": 2, "m_steps": 3, "lr": 0.02}
    assert training_provenance(None, True) == [provenance()]
    assert training_provenance(path, True) == [provenance()]  # no checkpoint yet: a fresh start
    # an interrupted run: the checkpoint after its first round, then a part under another commit
    cg.fit(model, progress=False, checkpoint=path, **{**schedule, "rounds": 1})
    payload = cg.serialization.read(path)
    payload["training"]["schedule"]["rounds"] = 2  # (as if it had been stopped after round 1)
    cg.serialization.write(payload, path)
    # the module (the package's attribute of that name is the function)
    module = importlib.import_module("cgp_gpytorch_tasks.evaluation.provenance")
    monkeypatch.setattr(module, "provenance", lambda: {"git_commit": "abc"})
    parts = training_provenance(path, True)
    assert [p["git_commit"] for p in parts] == [provenance()["git_commit"], "abc"]
    with open(f"{path}.provenance.json") as file:
        assert json.load(file) == parts
    assert training_provenance(path, False) == [{"git_commit": "abc"}]  # a fresh start again
    # a checkpoint written before the sidecar existed
    (tmp_path / "run.pt.provenance.json").unlink()
    parts = training_provenance(path, True)
    assert parts[0]["git_commit"] is None and "earlier part" in parts[0]["note"] and len(parts) == 2
    # a finished training, re-read: no part of its own
    cg.fit(cg.SparseOMGP(x, y, num_modes=2, num_inducing=6), progress=False, checkpoint=path,
           overwrite=True, **schedule)
    before = training_provenance(path, True)
    assert training_provenance(path, True) == before
