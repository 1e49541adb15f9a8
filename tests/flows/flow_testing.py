"""Helpers shared by the flow tests (imported as a plain module; not collected by pytest)."""

from __future__ import annotations

import torch

from cgp_gpytorch.flows import ConditionalODEFlow

torch.set_num_threads(1)

DT = torch.float64


def randomize_(module: torch.nn.Module, std: float = 0.5, seed: int = 0) -> torch.nn.Module:
    """Overwrite every parameter with N(0, std^2) draws (far from the near-identity init)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * std)
    return module


def random_flow(dim: int, context_dim: int = 1, *, hidden=(16, 16), std=0.5, seed=0, **kw):
    """A float64 flow whose weights are random N(0, std^2)."""
    torch.manual_seed(seed)
    flow = ConditionalODEFlow(dim, context_dim, hidden_dims=hidden, **kw).to(DT)
    return randomize_(flow, std=std, seed=seed)


def record_evaluations(flow) -> list[int]:
    """Patch ``flow``'s dynamics so that every evaluation of the augmented ODE (one per NFE of a
    solve with the log-determinant) appends its batch size to the returned list."""
    rows: list[int] = []
    bind = flow.dynamics.bind

    def recording_bind(context):  # a solve binds the dynamics once and evaluates them many times
        bound = bind(context)
        inner = bound.tangents_first

        def recorded(t, state, *args, **kwargs):
            rows.append(state.shape[0])
            return inner(t, state, *args, **kwargs)

        bound.tangents_first = recorded
        return bound

    flow.dynamics.bind = recording_bind
    return rows


def linear_flow(a: torch.Tensor, t1: float, **kw) -> ConditionalODEFlow:
    """A flow with g(t, l) = l A^T exactly (one ConcatSquash layer, its gate saturated at 1 and
    its shift 0), whose map is y = expm(t1 A) l with log-det t1 tr A; ``kw``: further
    :class:`ConditionalODEFlow` options (tolerances, regularisation)."""
    flow = ConditionalODEFlow(a.shape[0], 0, hidden_dims=(), t1=t1, **kw).to(DT)
    layer = flow.dynamics.layers[0]
    with torch.no_grad():
        layer.linear.weight.copy_(a)
        layer.linear.bias.zero_()
        layer.hyper_gate.weight.zero_()
        layer.hyper_gate.bias.fill_(40.0)  # sigmoid(40) = 1 in float64
        layer.hyper_bias.weight.zero_()
    return flow
