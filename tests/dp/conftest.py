"""Data and fitted models shared by the Dirichlet-process tests (fits are small and seeded)."""

import pytest
import torch

import cgp_gpytorch as cg
import cgp_gpytorch.serialization as serialization
from cgp_gpytorch.dp import DirichletProcessOMGP
from tests.dp.dp_data import branch_data

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def fitted_branches():
    """``{k: (model, x, y, branch, history)}`` for k = 1, 2, 4 branches, each fitted with ``cg.fit`` defaults."""
    out = {}
    for k in (1, 2, 4):
        x, y, branch = branch_data(k)
        torch.manual_seed(0)
        model = DirichletProcessOMGP(x, y, truncation=10)
        history = cg.fit(model, progress=False)
        out[k] = (model, x, y, branch, history)
    return out


@pytest.fixture
def registry(monkeypatch):
    """Make ``cg.load`` know the DP model before the lead adds it to ``cgp_gpytorch.models.__all__``."""
    original = serialization._registry
    monkeypatch.setattr(serialization, "_registry",
                        lambda: {**original(), "DirichletProcessOMGP": DirichletProcessOMGP})
