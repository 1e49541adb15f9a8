"""Diagnostics of flow policies: the solver-error gap of the likelihood (zero against the
model's own solve, small after a tight training), the flow's displacement (zero for the identity
flow) and their bad inputs."""

import math

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.diagnostics import SolverGap, flow_displacement, solver_log_prob_gap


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


def test_a_tight_solve_agrees_with_a_tight_training_and_a_loose_one_does_not(data):
    x, y = data
    model = _nggp(x, y, 1e-6)
    gap = solver_log_prob_gap(model, x, y, tol=1e-8)
    # a model trained at 1e-6 has next to no solver error left for a tighter solve to remove
    assert abs(gap.gap) < 1e-3
    loose = solver_log_prob_gap(model, x, y, tol=1e-1)
    assert isinstance(loose, SolverGap) and loose.own == gap.own and loose.accurate != gap.own


def test_the_displacement_is_zero_for_the_identity_flow_and_grows_with_training(data):
    x, y = data
    model = cg.NGGP(x, y, hidden_dims=(8, 8), rtol=1e-3, atol=1e-3)
    with torch.no_grad():  # zero dynamics: the flow is the identity map
        for p in model.head.flow.parameters():
            p.zero_()
    assert flow_displacement(model, x, y) < 1e-12
    trained = _nggp(x, y, 1e-3)
    moved = flow_displacement(trained, x, y)
    assert 1e-3 < moved < math.inf
    # the same latents in the model's own terms: the training targets are its standardised y
    with torch.no_grad():
        latents, _ = trained.head.inverse(trained.train_targets, trained.train_x, rtol=1e-6, atol=1e-6)
    assert moved == pytest.approx(((latents - trained.train_targets) ** 2).sum(-1).mean().item())


def test_bad_inputs_raise_naming_the_argument(data):
    x, y = data
    with pytest.raises(TypeError, match="`model`"):
        solver_log_prob_gap(cg.ExactGPPolicy(x, y), x, y)
    model = cg.NGGP(x, y, hidden_dims=(8,), rtol=1e-3, atol=1e-3)
    for tol in (0.0, -1e-6, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="`tol`"):
            solver_log_prob_gap(model, x, y, tol=tol)
    for tol in (True, "1e-6"):
        with pytest.raises(TypeError, match="`tol`"):
            solver_log_prob_gap(model, x, y, tol=tol)
    with pytest.raises(ValueError, match="`y`"):
        solver_log_prob_gap(model, x, y[:-1])
    with pytest.raises(ValueError, match="`y`"):
        solver_log_prob_gap(model, x, y[:, :1])
    with pytest.raises(TypeError, match="`model`"):
        flow_displacement(cg.ExactGPPolicy(x, y), x, y)
    with pytest.raises(ValueError, match="`tol`"):
        flow_displacement(model, x, y, tol=0.0)
    with pytest.raises(ValueError, match="`x`"):
        flow_displacement(model, x[:, :0], y)
