"""The augmented dynamics as one autograd node (``cgp_gpytorch.flows.fused``) against autograd."""

from __future__ import annotations

import pytest
import torch
from flow_testing import DT, randomize_

from cgp_gpytorch.flows import ConditionalDynamics
from cgp_gpytorch.flows.fused import augmented_dynamics

torch.set_num_threads(1)


def _reference(bound, t, l, noise, kinetic, jacobian):  # noqa: E741
    """The same derivative by recorded tensor operations (the per-op autograd path)."""
    tangents = None if noise is None else noise.unsqueeze(-2)
    g, u = bound.with_tangents(t, l, tangents)
    tr = u.diagonal(dim1=-2, dim2=-1).sum(-1) if noise is None else (u[..., 0, :] * noise).sum(-1)
    columns = [g, -tr.unsqueeze(-1)]
    if kinetic:
        columns.append(g.pow(2).sum(-1, keepdim=True))
    if jacobian:
        columns.append(u.pow(2).sum((-2, -1)).unsqueeze(-1))
    return torch.cat(columns, -1)


def _problem(activation="silu", dim=2, context_dim=3, hidden=(8, 8), hutchinson=False, seed=0):
    torch.manual_seed(seed)
    dyn = randomize_(ConditionalDynamics(dim, context_dim, hidden, activation).to(DT), seed=seed)
    lat = torch.randn(6, dim, dtype=DT, requires_grad=True)
    c = torch.randn(6, context_dim, dtype=DT, requires_grad=True) if context_dim else None
    noise = torch.randn(6, dim, dtype=DT) if hutchinson else None
    return dyn, lat, c, noise


@pytest.mark.parametrize("activation", ["silu", "tanh", "softplus", "elu", "relu"])
@pytest.mark.parametrize("case", ["exact", "hutchinson", "no_context", "rnode", "one_dim"])
def test_fused_dynamics_equal_the_autograd_path(activation, case):
    dyn, lat, c, noise = _problem(activation, dim=1 if case == "one_dim" else 2,
                                  context_dim=0 if case == "no_context" else 3,
                                  hutchinson=case == "hutchinson")
    rnode = case in ("rnode", "one_dim")
    weights = torch.randn(6, lat.shape[-1] + 1 + 2 * rnode, dtype=DT)  # a random cotangent
    results = []
    for fused in (True, False):
        bound = dyn.bind(c)
        out = (augmented_dynamics(bound, 0.37, lat, noise, rnode, rnode)
               if fused else _reference(bound, 0.37, lat, noise, rnode, rnode))
        inputs = [lat, *dyn.parameters()] + ([c] if c is not None else [])
        grads = torch.autograd.grad((out * weights).sum(), inputs, allow_unused=True)
        results.append((out.detach(), grads))
    (out_f, grads_f), (out_r, grads_r) = results
    torch.testing.assert_close(out_f, out_r, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads_f, grads_r, strict=True):
        if b is None:
            assert a is None or a.abs().max() == 0
        else:
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("hutchinson", [False, True])
def test_fused_dynamics_pass_gradcheck(hutchinson):
    dyn, lat, c, noise = _problem("silu", hidden=(4, 3), hutchinson=hutchinson, seed=3)
    linear = torch.nn.functional.linear

    def f(lat, c, *ps):
        # per layer: linear.weight, linear.bias, hyper_gate.weight, hyper_gate.bias,
        # hyper_bias.weight (the registration order), bound as BoundDynamics binds them
        bound = dyn.bind(c)
        bound.layers = []
        for i in range(0, len(ps), 5):
            w, b, gw, gb, bw = ps[i:i + 5]
            terms = (linear(c, gw[:, 1:], gb), gw[:, 0], linear(c, bw[:, 1:]), bw[:, 0])
            bound.layers.append((w.t().contiguous(), b, terms))
        return augmented_dynamics(bound, 0.61, lat, noise, True, True)

    ps = tuple(p.detach().clone().requires_grad_(True) for p in dyn.parameters())
    assert torch.autograd.gradcheck(f, (lat, c, *ps), eps=1e-6, atol=1e-6)


def test_a_second_derivative_through_the_fused_node_raises():
    dyn, lat, c, _ = _problem("silu")
    out = augmented_dynamics(dyn.bind(c), 0.2, lat, None, False, False)
    (grad,) = torch.autograd.grad(out.sum(), lat, create_graph=True)
    with pytest.raises(RuntimeError):
        grad.sum().backward()
