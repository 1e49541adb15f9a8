"""The augmented ODE function: exact / Hutchinson trace, gradients through the trace, NFE counters."""

from __future__ import annotations

import pytest
import torch
from flow_testing import DT, random_flow, randomize_, record_evaluations

from cgp_gpytorch.flows import CNFODEFunc, ConditionalDynamics, sample_noise

torch.set_num_threads(1)


def _func(dim, context_dim=2, seed=0, **kw):
    net = randomize_(ConditionalDynamics(dim, context_dim, hidden_dims=(12, 12)).to(DT), seed=seed)
    return CNFODEFunc(net, **kw)


def _ref_trace(net, t, x, c, create_graph=False):
    """Trace of the autograd Jacobian, point by point."""
    out = []
    for n in range(x.shape[0]):
        jac = torch.autograd.functional.jacobian(
            lambda z, n=n: net(t, z, c[n]), x[n], create_graph=create_graph
        )
        out.append(torch.diagonal(jac).sum())
    return torch.stack(out)


@pytest.mark.parametrize("dim", [1, 2, 4])
def test_exact_trace_equals_autograd_jacobian_trace(dim):
    func = _func(dim)
    x, c = torch.randn(5, dim, dtype=DT), torch.randn(5, 2, dtype=DT)
    t = torch.tensor(0.4, dtype=DT)
    with func.solving(c, trace="exact") as f:
        g, dlogp = f(t, (x, torch.zeros(5, dtype=DT)))
    torch.testing.assert_close(g, func.dynamics(t, x, c))
    torch.testing.assert_close(-dlogp, _ref_trace(func.dynamics, t, x, c))


def test_exact_trace_under_no_grad_and_gradients_through_the_trace():
    func = _func(3)
    x, c = torch.randn(4, 3, dtype=DT), torch.randn(4, 2, dtype=DT)
    t = torch.tensor(0.1, dtype=DT)
    params = list(func.dynamics.parameters())
    with func.solving(c, trace="exact") as f:
        with torch.no_grad():
            _, tr_nograd, _ = f.trace_and_jacobian(t, x)
        _, tr, _ = f.trace_and_jacobian(t, x)
    assert not tr_nograd.requires_grad
    torch.testing.assert_close(tr_nograd, tr.detach())
    # (the last layer's additive terms do not enter the trace: allow_unused)
    grads = torch.autograd.grad(tr.pow(2).sum(), params, allow_unused=True)
    ref = _ref_trace(func.dynamics, t, x, c, create_graph=True)
    ref_grads = torch.autograd.grad(ref.pow(2).sum(), params, allow_unused=True)
    used = 0
    for a, b in zip(grads, ref_grads, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b)
            used += int(a.abs().sum() > 0)
    assert used >= len(params) - 2


@pytest.mark.parametrize("noise", ["rademacher", "gaussian"])
def test_hutchinson_is_unbiased_for_the_exact_trace(noise):
    torch.manual_seed(1)
    func = _func(3)
    n_pts, draws = 3, 20_000
    x, c = torch.randn(n_pts, 3, dtype=DT), torch.randn(n_pts, 2, dtype=DT)
    t = torch.tensor(0.6, dtype=DT)
    with func.solving(c, trace="exact") as f:
        _, exact, cols = f.trace_and_jacobian(t, x)
    xr, cr = x.repeat(draws, 1), c.repeat(draws, 1)
    eps = sample_noise(xr.shape, noise, xr)
    with func.solving(cr, trace="hutchinson", noise=eps) as f:
        _, est, jeps = f.trace_and_jacobian(t, xr)
    est = est.reshape(draws, n_pts)
    se = est.std(0) / draws**0.5
    assert torch.all((est.mean(0) - exact).abs() < 5 * se + 1e-10)
    assert torch.all(est.std(0) > 0)  # really stochastic
    # the Frobenius estimate |J eps|^2 is unbiased too
    frob = cols.pow(2).sum((-2, -1))
    frob_est = jeps.pow(2).sum((-2, -1)).reshape(draws, n_pts)
    assert torch.all((frob_est.mean(0) - frob).abs() < 5 * frob_est.std(0) / draws**0.5 + 1e-10)


def test_rademacher_hutchinson_is_exact_in_one_dimension():
    func = _func(1)
    x, c = torch.randn(6, 1, dtype=DT), torch.randn(6, 2, dtype=DT)
    t = torch.tensor(0.2, dtype=DT)
    eps = sample_noise(x.shape, "rademacher", x)
    assert set(eps.unique().tolist()) <= {-1.0, 1.0}
    with func.solving(c, trace="hutchinson", noise=eps) as f:
        _, est, _ = f.trace_and_jacobian(t, x)
    with func.solving(c, trace="exact") as f:
        _, exact, _ = f.trace_and_jacobian(t, x)
    torch.testing.assert_close(est, exact)


def test_regulariser_rates_are_kinetic_energy_and_frobenius_norm():
    func = _func(2, kinetic=True, jacobian=True)
    x, c = torch.randn(5, 2, dtype=DT), torch.randn(5, 2, dtype=DT)
    t = torch.tensor(0.3, dtype=DT)
    with func.solving(c, trace="exact") as f:
        g, _, rates = f(t, (x, torch.zeros(5, dtype=DT), torch.zeros(5, 2, dtype=DT)))
    torch.testing.assert_close(rates[:, 0], g.pow(2).sum(-1))
    for n in range(5):
        jac = torch.autograd.functional.jacobian(lambda z, n=n: func.dynamics(t, z, c[n]), x[n])
        torch.testing.assert_close(rates[n, 1], jac.pow(2).sum())


def test_solving_rejects_bad_arguments():
    func = _func(2)
    with pytest.raises(ValueError, match="trace"):
        with func.solving(None, trace="stochastic"):
            pass
    with pytest.raises(ValueError, match="noise"):
        with func.solving(None, trace="hutchinson"):
            pass
    with pytest.raises(ValueError, match="noise"):
        sample_noise((2, 2), "uniform", torch.zeros(1))


def test_nfe_counters_count_and_reset():
    flow = random_flow(2, hidden=(8,))
    calls = record_evaluations(flow)
    x, c = torch.randn(6, 2, dtype=DT), torch.randn(6, 1, dtype=DT)
    with torch.no_grad():
        flow(x, c)
    assert flow.nfe_forward == len(calls) > 0 and flow.nfe_backward == 0
    n_forward = flow.nfe_forward
    y, logdet = flow(x, c)
    assert flow.nfe_forward == 2 * n_forward  # same solve, same steps
    assert flow.nfe_backward == 0
    (y.sum() + logdet.sum()).backward()
    assert 0 < flow.nfe_backward <= n_forward
    assert set(calls) == {6}  # every evaluation saw the whole batch
    flow.reset_nfe()
    assert flow.nfe_forward == 0 and flow.nfe_backward == 0


def test_nfe_backward_counts_adjoint_evaluations():
    flow = random_flow(1, hidden=(8,), adjoint=True)
    x, c = torch.randn(4, 1, dtype=DT), torch.randn(4, 1, dtype=DT)
    y, logdet = flow(x, c)
    assert flow.nfe_forward > 0 and flow.nfe_backward == 0
    (y.sum() + logdet.sum()).backward()
    assert flow.nfe_backward > 0


@pytest.mark.parametrize("rnode", [False, True])
def test_fused_solves_keep_the_loss_and_the_gradients(rnode):
    """A solve binds the condition's share of the net once and makes each evaluation one
    autograd node with a hand-written backward; the loss and the gradients (parameters and the
    condition itself) must equal those of the per-operation autograd path."""
    from cgp_gpytorch import settings
    from cgp_gpytorch.flows import RNODE

    kwargs = {"regularization": RNODE(0.1, 0.1)} if rnode else {}
    flow = random_flow(2, context_dim=3, hidden=(8, 8), **kwargs)
    x = torch.randn(7, 2, dtype=DT)
    c0 = torch.randn(7, 3, dtype=DT)

    def loss_and_grads():
        c = c0.clone().requires_grad_(True)
        y, logdet = flow(x, c)
        loss = (y ** 2).sum() + logdet.sum()
        if rnode:
            loss = loss + flow.regularization_loss().sum()
        params = [c, *flow.parameters()]
        return loss.detach(), torch.autograd.grad(loss, params)

    loss_fused, grads_fused = loss_and_grads()
    with settings.fused_dynamics(False):
        loss_plain, grads_plain = loss_and_grads()
    torch.testing.assert_close(loss_fused, loss_plain, rtol=1e-12, atol=1e-12)
    assert grads_fused[0].abs().max() > 0  # the condition really gets a gradient
    for a, b in zip(grads_fused, grads_plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
