"""ConditionalODEFlow: invertibility, log-determinants against autograd, densities, settings, errors."""

from __future__ import annotations

import math

import pytest
import torch
from flow_testing import DT, linear_flow, random_flow, record_evaluations
from torch import nn

from cgp_gpytorch import settings
from cgp_gpytorch.errors import SolverError
from cgp_gpytorch.flows import RNODE, CNFTransform, ConditionalODEFlow

torch.set_num_threads(1)

TIGHT = {"rtol": 1e-9, "atol": 1e-9}


@pytest.mark.parametrize("dim", [1, 2, 4])
def test_inverse_of_forward_is_identity(dim):
    flow = random_flow(dim, **TIGHT)
    lat, c = torch.randn(8, dim, dtype=DT), torch.randn(8, 1, dtype=DT)
    y, logdet = flow(lat, c)
    assert (y - lat).abs().max() > 0.05  # a non-trivial map
    back, logdet_inv = flow.inverse(y, c)
    torch.testing.assert_close(back, lat, rtol=0, atol=1e-6)
    torch.testing.assert_close(logdet_inv, -logdet, rtol=0, atol=1e-6)


@pytest.mark.parametrize("dim", [1, 2, 4])
def test_logdet_equals_slogdet_of_autograd_jacobian(dim):
    flow = random_flow(dim, seed=dim, **TIGHT)
    lat, c = torch.randn(3, dim, dtype=DT), torch.randn(3, 1, dtype=DT)
    _, logdet = flow(lat, c)
    _, logdet_inv = flow.inverse(lat, c)
    for n in range(3):
        jac = torch.autograd.functional.jacobian(lambda z, n=n: flow(z, c[n])[0], lat[n])
        sign, ref = torch.linalg.slogdet(jac)
        assert sign > 0  # an ODE flow preserves orientation
        torch.testing.assert_close(logdet[n], ref, rtol=0, atol=1e-6)
        jac_inv = torch.autograd.functional.jacobian(
            lambda z, n=n: flow.inverse(z, c[n])[0], lat[n]
        )
        torch.testing.assert_close(
            logdet_inv[n], torch.linalg.slogdet(jac_inv)[1], rtol=0, atol=1e-6
        )
    assert logdet.abs().max() > 1e-2


def test_linear_dynamics_match_the_matrix_exponential():
    a = torch.tensor([[0.3, -1.0], [0.8, -0.2]], dtype=DT)
    flow = linear_flow(a, 1.5, **TIGHT)
    lat = torch.randn(5, 2, dtype=DT)
    y, logdet = flow(lat)
    torch.testing.assert_close(y, lat @ torch.linalg.matrix_exp(1.5 * a).T, rtol=0, atol=1e-7)
    torch.testing.assert_close(logdet, torch.full((5,), 1.5 * 0.1, dtype=DT), rtol=0, atol=1e-7)


def test_pushed_forward_density_integrates_to_one():
    flow = random_flow(1, hidden=(16, 16), std=0.6, seed=3, rtol=1e-7, atol=1e-7)
    c = torch.tensor([[0.4]], dtype=DT)
    y = torch.linspace(-12.0, 12.0, 3001, dtype=DT).unsqueeze(-1)
    with torch.no_grad():
        lat, logdet_inv = flow.inverse(y, c)
        density = torch.exp(-0.5 * lat[:, 0] ** 2 - 0.5 * math.log(2 * math.pi) + logdet_inv)
        # the flow really changes the density (not a standard normal any more)
        normal = torch.exp(-0.5 * y[:, 0] ** 2) / math.sqrt(2 * math.pi)
    assert (density - normal).abs().max() > 0.02
    mass = torch.trapezoid(density, y[:, 0])
    assert abs(float(mass) - 1.0) < 1e-4


def test_shapes_broadcast_and_one_batched_solve():
    flow = random_flow(2, context_dim=3)
    rows = record_evaluations(flow)
    lat = torch.randn(4, 5, 2, dtype=DT)
    c = torch.randn(5, 3, dtype=DT)
    y, logdet = flow(lat, c)
    assert y.shape == (4, 5, 2) and logdet.shape == (4, 5)
    assert set(rows) == {20}
    y2, logdet2 = flow(lat[1, 2], c[2])  # one point, no batch dims
    assert y2.shape == (2,) and logdet2.shape == ()
    torch.testing.assert_close(y2, y[1, 2], rtol=0, atol=1e-4)
    # the context matters
    y3, _ = flow(lat, c + 1.0)
    assert (y3 - y).abs().max() > 1e-3


def test_unconditional_flow_and_empty_batch():
    flow = random_flow(2, context_dim=0)
    y, logdet = flow(torch.randn(3, 2, dtype=DT))
    assert y.shape == (3, 2) and logdet.shape == (3,)
    y0, ld0 = flow(torch.zeros(0, 2, dtype=DT))
    assert y0.shape == (0, 2) and ld0.shape == (0,)


def test_new_flow_is_near_identity():
    flow = ConditionalODEFlow(2, 1, hidden_dims=(32, 32)).to(DT)
    lat, c = torch.randn(6, 2, dtype=DT), torch.randn(6, 1, dtype=DT)
    y, logdet = flow(lat, c)
    assert (y - lat).abs().max() < 1e-2 and logdet.abs().max() < 1e-2


def test_tolerance_overrides_per_call_and_by_settings():
    flow = random_flow(2)
    lat, c = torch.randn(6, 2, dtype=DT), torch.randn(6, 1, dtype=DT)

    def nfe(**kw):
        flow.reset_nfe()
        with torch.no_grad():
            flow(lat, c, **kw)
        return flow.nfe_forward

    default = nfe()
    tight = nfe(rtol=1e-10, atol=1e-10)
    assert tight > default
    with settings.ode_tolerance(rtol=1e-10, atol=1e-10):
        assert nfe() == tight
        assert nfe(rtol=1e-5, atol=1e-5) == default  # call arguments win over settings
    with settings.ode_tolerance(rtol=1e-3):
        assert flow.tolerances() == (1e-3, flow.atol)
    assert nfe() == default
    with pytest.raises(ValueError, match="rtol"):
        flow(lat, c, rtol=0.0)


def test_trace_estimator_auto_and_settings_override():
    lat5, c = torch.randn(4, 5, dtype=DT), torch.randn(4, 1, dtype=DT)
    flow5 = random_flow(5)
    assert flow5.trace_estimator() == "hutchinson"
    with torch.no_grad():
        a, b = flow5(lat5, c)[1], flow5(lat5, c)[1]
        assert (a - b).abs().max() > 1e-6  # stochastic
        with settings.trace_estimator("exact"):
            assert flow5.trace_estimator() == "exact"
            torch.testing.assert_close(flow5(lat5, c)[1], flow5(lat5, c)[1])
    flow2 = random_flow(2)
    assert flow2.trace_estimator() == "exact"
    lat2 = lat5[:, :2]
    with torch.no_grad():
        exact = flow2(lat2, c)[1]
        with settings.trace_estimator("hutchinson"):
            est = flow2(lat2, c)[1]
    assert (est - exact).abs().max() > 1e-6
    with settings.trace_estimator("bogus"), pytest.raises(ValueError, match="trace_estimator"):
        flow2(lat2, c)


def test_exact_trace_flow_under_no_grad_matches_grad_mode():
    flow = random_flow(3)
    lat, c = torch.randn(5, 3, dtype=DT), torch.randn(5, 1, dtype=DT)
    y, logdet = flow(lat, c)
    with torch.no_grad():
        y_ng, logdet_ng = flow(lat, c)
    assert not logdet_ng.requires_grad
    torch.testing.assert_close(y_ng, y.detach())
    torch.testing.assert_close(logdet_ng, logdet.detach())
    logdet.sum().backward()
    assert all(p.grad is not None for p in flow.dynamics.layers[0].parameters())


def test_solver_failures_raise_solver_error():
    lat, c = torch.randn(4, 2, dtype=DT), torch.randn(4, 1, dtype=DT)
    flow = random_flow(2, max_num_steps=2, rtol=1e-12, atol=1e-12)
    with pytest.raises(SolverError, match="max_num_steps") as info:
        flow(lat, c)
    assert "loosen the tolerances" in str(info.value) and "RNODE" in str(info.value)
    nan_flow = random_flow(2)
    with torch.no_grad():
        nan_flow.dynamics.layers[-1].linear.bias.fill_(float("nan"))
    with pytest.raises(SolverError, match="learning rate"):
        nan_flow(lat, c)
    with pytest.raises(SolverError, match="learning rate"):
        nan_flow(lat, c, logdet=False)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"dim": 0}, ValueError, "dim"),
        ({"dim": 1.5}, TypeError, "dim"),
        ({"context_dim": -1}, ValueError, "context_dim"),
        ({"activation": "sine"}, ValueError, "activation"),
        ({"rtol": 0.0}, ValueError, "rtol"),
        ({"atol": -1e-5}, ValueError, "atol"),
        ({"t1": 0.0}, ValueError, "t1"),
        ({"method": "rk45"}, ValueError, "method"),
        ({"trace": "stochastic"}, ValueError, "trace"),
        ({"noise": "uniform"}, ValueError, "noise"),
        ({"max_num_steps": 0}, ValueError, "max_num_steps"),
        ({"regularization": 0.1}, TypeError, "regularization"),
        ({"activation": nn.PReLU()}, TypeError, "activation"),
        ({"method": "rk4"}, ValueError, "method"),
        ({"adjoint": True}, ValueError, "adjoint"),
        ({"step_size": 0.1}, ValueError, "step_size"),
    ],
)
def test_constructor_argument_errors(kwargs, exc, match):
    args = {"dim": 2, "context_dim": 1, **kwargs}
    with pytest.raises(exc, match=match):
        ConditionalODEFlow(**args)


def test_call_argument_errors():
    flow = random_flow(2, context_dim=1)
    lat, c = torch.randn(4, 2, dtype=DT), torch.randn(4, 1, dtype=DT)
    with pytest.raises(ValueError, match=r"l must have shape \[\.\.\., 2\]"):
        flow(torch.randn(4, 3, dtype=DT), c)
    with pytest.raises(ValueError, match=r"y must have shape"):
        flow.inverse(torch.randn(4, 3, dtype=DT), c)
    with pytest.raises(ValueError, match=r"context must have shape \[\.\.\., 1\]"):
        flow(lat, torch.randn(4, 2, dtype=DT))
    with pytest.raises(ValueError, match="broadcast"):
        flow(lat, torch.randn(3, 1, dtype=DT))
    with pytest.raises(ValueError, match="context is required"):
        flow(lat)
    with pytest.raises(TypeError, match="dtype"):
        flow(lat.float(), c.float())
    with pytest.raises(TypeError, match="context has dtype"):
        flow(lat, c.float())
    with pytest.raises(TypeError, match="torch.Tensor"):
        flow(lat.tolist(), c)
    with pytest.raises(ValueError, match="NaN"):
        flow(torch.full((4, 2), float("nan"), dtype=DT), c)
    with pytest.raises(ValueError, match="NaN"):
        flow(lat, torch.full((4, 1), float("inf"), dtype=DT))


def test_the_flow_at_a_condition_is_a_torch_transform():
    """``flow.transform(c)`` in a TransformedDistribution: sample, rsample and log_prob agree
    with the flow's own solves, and log_prob costs one solve (its log-det comes with inv)."""
    from torch.distributions import Independent, Normal, TransformedDistribution

    flow = random_flow(2, context_dim=1, **TIGHT)
    c = torch.randn(5, 1, dtype=DT)
    loc = torch.zeros(5, 2, dtype=DT, requires_grad=True)
    transform = flow.transform(c)
    assert isinstance(transform, CNFTransform) and transform.bijective
    dist = TransformedDistribution(Independent(Normal(loc, 1.0), 1), [transform])
    assert dist.batch_shape == (5,) and dist.event_shape == (2,) and dist.has_rsample
    y = dist.sample(torch.Size([3]))
    assert y.shape == (3, 5, 2) and not y.requires_grad
    flow.reset_nfe()
    lp = dist.log_prob(y)
    one_solve = flow.nfe_forward
    lat, logdet_inv = flow.inverse(y, c)
    assert flow.nfe_forward == 2 * one_solve  # log_prob solved once
    base = Normal(0.0, 1.0).log_prob(lat).sum(-1)
    torch.testing.assert_close(lp, base + logdet_inv)
    # rsample is differentiable in the base's parameters, through the flow
    draws = dist.rsample(torch.Size([4]))
    (grad,) = torch.autograd.grad(draws.sum(), loc)
    assert grad.abs().max() > 0
    # log_abs_det_jacobian of a forward pair solves forward with the trace
    x = torch.randn(5, 2, dtype=DT)
    yx = transform(x)
    torch.testing.assert_close(transform.log_abs_det_jacobian(x, yx), flow(x, c)[1])
    torch.testing.assert_close(transform.inv(yx), x, rtol=0, atol=1e-6)
    # values of another dtype are solved in the flow's and returned in theirs
    assert transform(x.float()).dtype == torch.float32
    with pytest.raises(TypeError, match="ConditionalODEFlow"):
        CNFTransform(torch.nn.Linear(2, 2), c)


def test_solves_create_their_tensors_on_the_inputs_device():
    """Under ``torch.device("meta")`` every tensor made without an explicit device lands on
    "meta": a solve of CPU inputs that made one (instead of following its inputs' device, as
    on CUDA it must) would fail to combine it with them."""
    from torch.distributions import Independent, Normal, TransformedDistribution

    for kwargs in ({}, {"trace": "hutchinson", "regularization": RNODE(0.1, 0.1)}):
        flow = random_flow(2, context_dim=1, hidden=(8,), **kwargs)
        lat, c = torch.randn(5, 2, dtype=DT), torch.randn(5, 1, dtype=DT)
        base = Independent(Normal(torch.zeros(5, 2, dtype=DT), 1.0), 1)
        with torch.device("meta"):
            y, logdet = flow(lat, c)
            back, logdet_inv = flow.inverse(y, c)
            (back.sum() + logdet_inv.sum() + flow.regularization_loss()).backward()
            sample, _ = flow(lat, c, logdet=False)
            dist = TransformedDistribution(base, [flow.transform(c)])
            lp = dist.log_prob(dist.sample())
        for out in (y, logdet, back, sample, lp, flow.regularization_loss()):
            assert out.device.type == "cpu"
        assert all(p.grad.device.type == "cpu" for p in flow.parameters() if p.grad is not None)
