"""One ConcatSquash layer's elementwise steps: everything in a layer of the cCNF's dynamics net
(:mod:`~cgp_gpytorch.flows.dynamics`) but its products with the weights, each way.

:class:`TensorLayerSteps` does them by tensor operations; the C++ kernel's
:class:`~cgp_gpytorch.flows.native.NativeLayerSteps` has the same interface and does them in one
pass over the layer's ``[N, out]`` values each way. The equations are in
:mod:`~cgp_gpytorch.flows.fused`, whose hand-written backward pass calls :meth:`backward`.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["TensorLayerSteps", "gate_and_shift"]


def _affine_in_time(const: Tensor, slope: Tensor, t: Tensor | float) -> Tensor:
    """:math:`c + t\\,w` in one operation for a plain time; by tensor arithmetic for a time that
    requires grad (so that, e.g., torchdiffeq's adjoint can differentiate in it)."""
    if isinstance(t, Tensor) and t.requires_grad:
        return const + t * slope
    return torch.add(const, slope, alpha=float(t))


def gate_and_shift(terms, t: Tensor | float) -> tuple[Tensor, Tensor]:
    """:math:`(\\mathrm{sigmoid}(G z + g),\\ B z)` at time ``t`` from a layer's
    :meth:`~cgp_gpytorch.flows.ConcatSquashLinear.condition_terms`."""
    gate_c, gate_t, shift_c, shift_t = terms
    gate = torch.sigmoid(_affine_in_time(gate_c, gate_t, t))
    shift = shift_t * t if shift_c is None else _affine_in_time(shift_c, shift_t, t)
    return gate, shift


class TensorLayerSteps:
    """One layer's elementwise steps each way by tensor operations (any activation of
    :mod:`~cgp_gpytorch.flows.activations`; differentiable by autograd in the forward direction):
    everything in a layer but its products with :math:`W_k`. Its interface is that of
    :class:`~cgp_gpytorch.flows.native.NativeLayerSteps`, which does the same in C++."""

    def __init__(self, activation):
        self.activation = activation

    def forward(self, t, a: Tensor, v: Tensor, terms, hidden: bool):
        """``(gate, z, y, d, m, u)`` of a layer from ``a = h W^T + b`` ``[..., out]``,
        ``v = u W^T`` ``[..., K, out]`` and its condition ``terms``
        (:meth:`~cgp_gpytorch.flows.ConcatSquashLinear.condition_terms`); ``y`` is ``z`` and
        ``d`` ``None`` for the last layer."""
        gate, shift = gate_and_shift(terms, t)
        z = torch.addcmul(shift, a, gate)
        if hidden:
            y, d = self.activation.value_and_derivative(z)
            m = gate * d
        else:
            y, d, m = z, None, gate
        return gate, z, y, d, m, v * m.unsqueeze(-2)

    def backward(self, grad_u: Tensor, grad_h: Tensor, layer, hidden: bool):
        """``(grad_v, grad_a, grad_p, grad_z, (Σ grad_a, Σ grad_p, Σ grad_z))``: the adjoints of
        the layer's elementwise steps (:mod:`~cgp_gpytorch.flows.fused`'s backward) from those of its outputs
        ``u`` ``[N, K, out]`` and ``y`` ``[N, out]``, given its intermediates ``layer`` as
        :meth:`~cgp_gpytorch.flows.dynamics.BoundDynamics.with_tangents` saves them; ``grad_p``
        is the gate's pre-activation's, the sums are over the points."""
        _, a, s, z, y, d, m, _, v = layer
        # u_k = v * m
        grad_v = grad_u * m.unsqueeze(-2)
        grad_m = (grad_u * v).sum(-2)
        # m = s sigma'(z) (hidden) or s (last); y = sigma(z) or z
        if hidden:
            grad_s = grad_m * d
            grad_z = torch.addcmul(grad_h * d, grad_m * s,
                                   self.activation.second_derivative(z, y, d))
        else:
            grad_s = grad_m
            grad_z = grad_h
        # z = a s + q
        grad_a = grad_z * s
        grad_s = torch.addcmul(grad_s, grad_z, a)
        grad_p = grad_s * torch.addcmul(s, s, s, value=-1.0)  # through the sigmoid: s (1 - s)
        return grad_v, grad_a, grad_p, grad_z, (grad_a.sum(0), grad_p.sum(0), grad_z.sum(0))
