"""The built-in end-point integrators (``cgp_gpytorch.flows.solvers``) against closed forms and
against torchdiffeq, on their own and inside :class:`ConditionalODEFlow`."""

import math

import pytest
import torch
from torchdiffeq import odeint

from cgp_gpytorch.errors import SolverError
from cgp_gpytorch.flows import RNODE, ConditionalODEFlow
from cgp_gpytorch.flows.solvers import dopri5, rk4


def _linear(rate: torch.Tensor):
    def f(t, y):
        return rate * y * (1.0 + 0.5 * math.cos(t))  # y(t) = y0 exp(rate (t + 0.5 sin t))

    return f


def _exact(y0, rate, t):
    return y0 * torch.exp(rate * (t + 0.5 * math.sin(t)))


@pytest.mark.parametrize("t0,t1", [(0.0, 1.3), (1.3, 0.0), (0.2, 2.0)])
@pytest.mark.parametrize("tol", [1e-4, 1e-8])
def test_dopri5_reaches_the_closed_form_to_tolerance(t0, t1, tol):
    rate = torch.tensor([[-1.5, 0.7, 2.0]], dtype=torch.float64)
    y0 = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    y_t0 = _exact(torch.ones(1, 3, dtype=torch.float64), rate, t0)
    start = y0 * y_t0  # the solution through y0 * y(t0)
    y = dopri5(_linear(rate), start, t0, t1, rtol=tol, atol=tol)
    target = y0 * _exact(torch.ones(1, 3, dtype=torch.float64), rate, t1)
    err = ((y - target).abs() / (tol + tol * target.abs())).max()
    assert err < 50  # global error a small multiple of the local tolerance
    loose = dopri5(_linear(rate), start, t0, t1, rtol=1e-2, atol=1e-2)
    assert (loose - target).abs().max() > (y - target).abs().max()  # tolerance controls the error


def test_dopri5_needs_about_as_many_evaluations_as_torchdiffeq():
    rate = torch.tensor([[-1.5, 0.7, 2.0]], dtype=torch.float64)
    y0 = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    calls = {"ours": 0, "torchdiffeq": 0}
    f = _linear(rate)

    def counted(key):
        def g(t, y):
            calls[key] += 1
            return f(float(t), y)

        return g

    ours = dopri5(counted("ours"), y0, 0.0, 3.0, rtol=1e-6, atol=1e-6)
    ref = odeint(counted("torchdiffeq"), y0, torch.tensor([0.0, 3.0], dtype=torch.float64),
                 rtol=1e-6, atol=1e-6, method="dopri5")[-1]
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)
    # same method and controller; ours lands on t1 instead of stepping past it and interpolating
    assert calls["ours"] <= calls["torchdiffeq"] + 7


def test_rk4_is_torchdiffeqs_rk4():
    rate = torch.tensor([[-1.5, 0.7]], dtype=torch.float64)
    y0 = torch.tensor([[1.0, -2.0]], dtype=torch.float64)
    f = _linear(rate)
    for step in (0.25, 0.3):
        ours = rk4(f, y0, 0.0, 1.0, step_size=step)
        ref = odeint(lambda t, y: f(float(t), y), y0, torch.tensor([0.0, 1.0], dtype=torch.float64),
                     method="rk4", options={"step_size": step})[-1]
        torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-12)
    back = rk4(f, ours, 1.0, 0.0, step_size=0.3)
    torch.testing.assert_close(back, y0, rtol=1e-2, atol=1e-2)  # the reverse solve is RK4 too


def test_dopri5_errors():
    y0 = torch.ones(1, 1, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="max_num_steps"):
        dopri5(lambda t, y: 50.0 * y, y0, 0.0, 1.0, rtol=1e-10, atol=1e-10, max_num_steps=3)
    with pytest.raises(RuntimeError, match="non-finite"):
        dopri5(lambda t, y: y * float("nan"), y0, 0.0, 1.0, rtol=1e-5, atol=1e-5)
    assert dopri5(lambda t, y: y, y0, 0.5, 0.5, rtol=1e-5, atol=1e-5) is y0


def _flow(integrator: str, reg=None, method="dopri5", step_size=None):
    torch.manual_seed(0)
    flow = ConditionalODEFlow(2, 1, (16, 16), "silu", rtol=1e-9, atol=1e-9, integrator=integrator,
                              regularization=reg, method=method, step_size=step_size).double()
    with torch.no_grad():
        for p in flow.parameters():
            p.normal_(0.0, 0.5)
    return flow


@pytest.mark.parametrize("reverse", [False, True])
def test_flow_solve_and_gradients_match_torchdiffeq(reverse):
    """Same solution and the same parameter gradients (tight tolerance, float64), RNODE included."""
    y = torch.randn(7, 2, dtype=torch.float64)
    c = torch.rand(7, 1, dtype=torch.float64)
    results = {}
    for integrator in ("auto", "torchdiffeq"):
        flow = _flow(integrator, RNODE(0.1, 0.1))
        out, logdet = flow.inverse(y, c) if reverse else flow(y, c)
        loss = out.pow(2).sum() + logdet.sum() + flow.regularization_loss()
        loss.backward()
        results[integrator] = (out.detach(), logdet.detach(), flow.regularization_loss().detach(),
                               [p.grad.clone() for p in flow.parameters()])
    (o1, l1, r1, g1), (o2, l2, r2, g2) = results["auto"], results["torchdiffeq"]
    torch.testing.assert_close(o1, o2, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(l1, l2, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(r1, r2, rtol=1e-6, atol=1e-6)
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_flow_rk4_and_sampling_path_match_torchdiffeq():
    y = torch.randn(5, 2, dtype=torch.float64)
    c = torch.rand(5, 1, dtype=torch.float64)
    a = _flow("auto", RNODE(0.1, 0.1), method="rk4", step_size=0.25)
    b = _flow("torchdiffeq", RNODE(0.1, 0.1), method="rk4", step_size=0.25)
    with torch.no_grad():
        for x, z in zip(a(y, c), b(y, c), strict=True):
            torch.testing.assert_close(x, z, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(a(y, c, logdet=False)[0], b(y, c, logdet=False)[0],
                                   rtol=1e-10, atol=1e-10)
    a, b = _flow("auto"), _flow("torchdiffeq")
    with torch.no_grad():
        torch.testing.assert_close(a(y, c, logdet=False)[0], b(y, c, logdet=False)[0],
                                   rtol=1e-6, atol=1e-6)


def test_flow_integrator_argument():
    with pytest.raises(ValueError, match="integrator"):
        ConditionalODEFlow(1, 0, (8,), integrator="scipy")
    flow = ConditionalODEFlow(1, 0, (8,), integrator="auto")
    assert flow._uses_builtin()
    flow.adjoint = True
    assert not flow._uses_builtin()  # the adjoint needs torchdiffeq
    with torch.no_grad():
        assert flow._uses_builtin()  # no backward pass: nothing to adjoin
    assert not ConditionalODEFlow(1, 0, (8,), method="bosh3")._uses_builtin()


def test_flow_builtin_failure_is_a_solver_error():
    flow = ConditionalODEFlow(1, 0, (8,), max_num_steps=2, rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        for p in flow.parameters():
            p.normal_(0.0, 3.0)
    with pytest.raises(SolverError, match="max_num_steps"):
        flow(torch.randn(4, 1))


@pytest.mark.parametrize("context_dim", [0, 2])
def test_bound_dynamics_equal_the_layer_stack(context_dim):
    from cgp_gpytorch.flows import ConditionalDynamics

    torch.manual_seed(1)
    dyn = ConditionalDynamics(2, context_dim, (8, 8), "silu").double()
    with torch.no_grad():
        for p in dyn.parameters():
            p.normal_(0.0, 0.5)
    l = torch.randn(5, 2, dtype=torch.float64)  # noqa: E741
    c = torch.randn(5, context_dim, dtype=torch.float64) if context_dim else None

    def stack(t):  # the ConcatSquash layers one by one (each checked against its formula)
        h = l
        for k, layer in enumerate(dyn.layers):
            h = layer(torch.tensor(t, dtype=torch.float64), h, c)
            h = dyn.activation(h) if k < len(dyn.layers) - 1 else h
        return h

    g = dyn.bind(c)
    for t in (0.0, 0.37, 1.0):
        torch.testing.assert_close(g(t, l), stack(t), rtol=1e-12, atol=1e-12)
        value, tangents = g.with_tangents(t, l)
        torch.testing.assert_close(value, stack(t), rtol=1e-12, atol=1e-12)
        assert tangents.shape == (5, 2, 2)
