"""The solver-error gap of a flow policy's likelihood: zero against its own solve, small
after a tight training, and its bad inputs."""

import math

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.diagnostics import SolverGap, solver_log_prob_gap


@pytest.fixture(scope="module")
def data():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(40, 1, generator=g, dtype=torch.float64) * 4 - 2
    y = torch.cat([torch.sin(x), torch.cos(x)], dim=1) + 0.05 * torch.randn(40, 2, generator=g,
                                                                          dtype=torch.float64)
    return x, y


def _nggp(x, y, tol):
    torch.manual_seed(0)
    model = cg.NGGP(x, y, hidden_dims=(8, 8), rtol=tol, atol=tol)
    cg.fit(model, steps=30, lr=3e-2, progress=False)
    return model


def test_the_gap_is_zero_when_the_accurate_solve_is_the_models_own(data):
    x, y = data
    model = _nggp(x, y, 1e-3)
    gap = solver_log_prob_gap(model, x, y, tol=1e-3)
    assert math.isfinite(gap.own) and gap.own == gap.accurate and gap.gap == 0.0


def test_a_tight_solve_agrees_with_a_tight_training_and_the_gap_is_own_minus_accurate(data):
    x, y = data
    model = _nggp(x, y, 1e-6)
    gap = solver_log_prob_gap(model, x, y, tol=1e-8)
    # a model trained at 1e-6 has next to no solver error left for a tighter solve to remove
    assert abs(gap.gap) < 1e-3
    assert gap.gap == gap.own - gap.accurate
    loose = solver_log_prob_gap(model, x, y, tol=1e-1)
    assert isinstance(loose, SolverGap) and loose.own == gap.own and loose.accurate != gap.own


def test_bad_inputs_raise_naming_the_argument(data):
    x, y = data
    with pytest.raises(TypeError, match="`model`"):
        solver_log_prob_gap(cg.ExactGPPolicy(x, y), x, y)
    model = cg.NGGP(x, y, hidden_dims=(8,), rtol=1e-3, atol=1e-3)
    for tol in (0.0, -1e-6, float("nan"), float("inf"), True, "1e-6"):
        with pytest.raises(ValueError, match="`tol`"):
            solver_log_prob_gap(model, x, y, tol=tol)
    with pytest.raises(ValueError, match="`y`"):
        solver_log_prob_gap(model, x, y[:-1])
    with pytest.raises(ValueError, match="`y`"):
        solver_log_prob_gap(model, x, y[:, :1])
