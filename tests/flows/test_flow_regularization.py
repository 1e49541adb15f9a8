"""RNODE: analytic integrals, zero for zero dynamics, kept out of the solver's error control."""

from __future__ import annotations

import math

import pytest
import torch
from flow_testing import DT, linear_flow, random_flow

from cgp_gpytorch.flows import RNODE, ConditionalODEFlow

torch.set_num_threads(1)


def test_rnode_arguments():
    assert RNODE(0.1, 0.0).terms == ("kinetic",)
    assert RNODE(0.0, 0.2).terms == ("jacobian",) and RNODE().num_states == 2
    with pytest.raises(ValueError, match="regularization=None"):
        RNODE(0.0, 0.0)
    with pytest.raises(ValueError, match="kinetic"):
        RNODE(-1.0, 0.1)
    with pytest.raises(ValueError, match="jacobian"):
        RNODE(0.1, float("nan"))
    with pytest.raises(TypeError, match="kinetic"):
        RNODE("big", 0.1)


def test_regularisation_is_zero_for_zero_dynamics():
    flow = ConditionalODEFlow(
        2, 1, hidden_dims=(8,), regularization=RNODE(1.0, 1.0), rtol=1e-8, atol=1e-8
    ).to(DT)
    with torch.no_grad():
        last = flow.dynamics.layers[-1]
        for p in (last.linear.weight, last.linear.bias, last.hyper_bias.weight):
            p.zero_()
    lat, c = torch.randn(5, 2, dtype=DT), torch.randn(5, 1, dtype=DT)
    y, logdet = flow(lat, c)
    torch.testing.assert_close(y, lat, rtol=0, atol=1e-12)  # dopri5 interpolation rounding
    assert torch.equal(logdet, torch.zeros(5, dtype=DT))
    assert flow.regularization_loss().detach().item() == 0.0
    # and positive as soon as the dynamics move
    with torch.no_grad():
        flow.dynamics.layers[-1].linear.bias.fill_(0.5)
    flow(lat, c)
    assert flow.regularization_loss().detach().item() > 0.0


@pytest.mark.parametrize("reverse", [False, True])
def test_regularisers_match_analytic_integrals(reverse):
    a, t1 = 0.7, 1.3
    # g = a l exactly: l(t) = l0 e^{a t}
    flow = linear_flow(torch.tensor([[a]], dtype=DT), t1, regularization=RNODE(kinetic=2.0, jacobian=3.0),
                       rtol=1e-10, atol=1e-10)
    x = torch.tensor([[0.5], [-1.2], [2.0]], dtype=DT)
    y, _ = flow.inverse(x) if reverse else flow(x)
    start = y if reverse else x  # the point at t = 0
    kinetic = a * start[:, 0] ** 2 * (math.exp(2 * a * t1) - 1) / 2  # int a^2 l0^2 e^{2at} dt
    jacobian = a**2 * t1
    expected = 2.0 * kinetic.mean() + 3.0 * jacobian
    loss = flow.regularization_loss()
    torch.testing.assert_close(loss, expected, rtol=1e-7, atol=0)
    (grad,) = torch.autograd.grad(loss, flow.dynamics.layers[0].linear.weight)
    assert grad > 0  # the penalty pushes the dynamics towards zero


def test_regularization_loss_without_rnode_is_zero():
    flow = random_flow(1)
    flow(torch.randn(3, 1, dtype=DT), torch.randn(3, 1, dtype=DT))
    loss = flow.regularization_loss()
    assert loss.shape == () and float(loss) == 0.0


def test_regulariser_states_do_not_change_the_solve():
    lat, c = torch.randn(16, 2, dtype=DT), torch.randn(16, 1, dtype=DT)
    plain = random_flow(2, seed=0)
    reg = random_flow(2, seed=0, regularization=RNODE(kinetic=1.0, jacobian=1.0))
    with torch.no_grad():
        y0, ld0 = plain(lat, c)
        y1, ld1 = reg(lat, c)
    assert reg.nfe_forward == plain.nfe_forward
    torch.testing.assert_close(y0, y1, rtol=0, atol=1e-12)
    torch.testing.assert_close(ld0, ld1, rtol=0, atol=1e-12)
    assert reg.regularization_loss().detach().item() > 0


def test_regularisation_gradients_reach_the_dynamics():
    flow = random_flow(1, regularization=RNODE(kinetic=1.0, jacobian=0.0))
    flow(torch.randn(4, 1, dtype=DT), torch.randn(4, 1, dtype=DT))
    flow.regularization_loss().backward()
    assert flow.dynamics.layers[-1].linear.weight.grad.abs().sum() > 0


def test_flow_with_a_pending_regulariser_can_be_copied_and_pickled():
    import copy
    import io

    flow = random_flow(1, regularization=RNODE())
    lat, c = torch.randn(3, 1, dtype=DT), torch.randn(3, 1, dtype=DT)
    y, _ = flow(lat, c)
    assert flow.regularization_loss().requires_grad  # holds a graph
    clone = copy.deepcopy(flow)
    buf = io.BytesIO()
    torch.save(flow, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    for other in (clone, loaded):
        assert other.regularization_loss().detach().item() == 0.0
        torch.testing.assert_close(other(lat, c)[0], y.detach())
