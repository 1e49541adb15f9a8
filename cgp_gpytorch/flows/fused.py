"""The augmented CNF dynamics of a ConcatSquash net as one autograd node.

One evaluation of the augmented ODE (:mod:`~cgp_gpytorch.flows.odefunc`) computes the dynamics
:math:`g`, the Jacobian-vector products :math:`u` carried forward layer by layer (the exact trace,
or Hutchinson's), and the RNODE rates — some sixty small tensor operations for a 3 x 8 net. With
autograd recording each of them, a training solve of a small net on CPU is bound by the
per-operation bookkeeping, not by arithmetic. :func:`augmented_dynamics` runs the same forward pass
without recording and differentiates it by hand, so each evaluation is one node of the graph.

**Forward** (layer :math:`k = 1..K`, :math:`W_k^\\top` as ``w`` ``[in, out]``; the gate and
shift pre-activations split into constant and time parts, see
:meth:`~cgp_gpytorch.flows.ConcatSquashLinear.condition_terms`):

.. math::

    a_k = h_{k-1} W_k^\\top + b_k,\\quad s_k = \\mathrm{sigmoid}(G_c c + g + t G_t),\\quad
    z_k = a_k s_k + B_c c + t B_t,

    h_k = \\sigma(z_k),\\ m_k = s_k\\,\\sigma'(z_k)\\ (k < K);\\qquad
    h_K = z_K,\\ m_K = s_K;\\qquad
    u_k = (u_{k-1} W_k^\\top) \\odot m_k,

with :math:`u_0 = I` (exact trace) or the probe :math:`\\varepsilon` (Hutchinson). The output is
the flat derivative ``[N, D + 1 + R]`` = :math:`[g,\\ -\\operatorname{tr},\\ \\lVert g\\rVert^2,\\
\\lVert u\\rVert_F^2]` (the last two only with RNODE).

**Backward** (bars are adjoints): :math:`\\bar v_k = \\bar u_k \\odot m_k`,
:math:`\\bar m_k = \\sum_K \\bar u_k \\odot (u_{k-1} W_k^\\top)`,
:math:`\\bar u_{k-1} = \\bar v_k W_k`; then :math:`\\bar z_k = \\bar h_k \\sigma'(z_k) +
\\bar m_k s_k \\sigma''(z_k)`, :math:`\\bar s_k = \\bar z_k a_k + \\bar m_k \\sigma'(z_k)`,
:math:`\\bar a_k = \\bar z_k s_k`, :math:`\\bar h_{k-1} = \\bar a_k W_k`, and the parameter
adjoints are the matching sums over the batch. ``tests/flows/test_flow_fused.py`` checks values
and gradients against the autograd path and by ``gradcheck``.

A small net on CPU runs all of this in the C++ kernel of :mod:`~cgp_gpytorch.flows.native`; a
wider one keeps the products here and runs each layer's elementwise steps (everything above but
the products with :math:`W_k`) by the kernel, one pass each way
(:class:`~cgp_gpytorch.flows.native.NativeLayerSteps`, else
:class:`~cgp_gpytorch.flows.layer_steps.TensorLayerSteps` by tensor operations).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .layer_steps import TensorLayerSteps
from .native import native_function, native_layer_steps

__all__ = ["augmented_dynamics"]

_PER_LAYER = 6  # w_t, bias, gate_c, gate_t, shift_c (or None), shift_t


def augmented_dynamics(bound, t: float, l: Tensor, noise: Tensor | None,  # noqa: E741
                       kinetic: bool, jacobian: bool) -> Tensor:
    """The flat augmented derivative ``[N, D + 1 + R]`` at ``l`` ``[N, D]`` and time ``t``.

    :param bound: a :class:`~cgp_gpytorch.flows.dynamics.BoundDynamics` (its ``layers``
        ``[(w_t [in, out], bias [out], (gate_c, gate_t, shift_c, shift_t)), ...]``, with
        ``gate_c`` ``[N, out]`` or ``[out]`` and ``shift_c`` ``[N, out]`` or ``None``, and its
        forward pass :meth:`~cgp_gpytorch.flows.dynamics.BoundDynamics.with_tangents`).
    :param noise: ``None`` for the exact trace, else the Hutchinson probes ``[N, D]``.
    :param kinetic: append :math:`\\lVert g\\rVert^2`. :param jacobian: append
        :math:`\\lVert u\\rVert_F^2`.
    """
    params = bound.flat_parameters()
    # a small net on CPU: the same function by the C++ kernel of flows/native.py
    function = native_function(bound, l) or _AugmentedDynamics
    return function.apply(bound, float(t), bool(kinetic), bool(jacobian), l, noise, *params)


def _reduce_to(grad: Tensor, like: Tensor) -> Tensor:
    """Sum a per-sample adjoint ``[N, out]`` down to a broadcast input's shape ``[out]``."""
    return grad.sum(0) if like.dim() < grad.dim() else grad


class _AugmentedDynamics(torch.autograd.Function):
    @staticmethod
    def forward(ctx, bound, t, kinetic, jacobian, l, noise, *params):  # noqa: E741
        saved: list = []
        # a net too wide for the kernel: its elementwise steps still by the kernel, if it reads them
        steps = native_layer_steps(bound, l) or TensorLayerSteps(bound.activation)
        h, u = bound.with_tangents(t, l, None if noise is None else noise.unsqueeze(-2), saved,
                                   steps=steps)
        tr = u.diagonal(dim1=-2, dim2=-1).sum(-1) if noise is None else (u[:, 0, :] * noise).sum(-1)
        columns = [h, tr.neg().unsqueeze(-1)]
        if kinetic:
            columns.append(h.pow(2).sum(-1, keepdim=True))
        if jacobian:
            columns.append(u.pow(2).sum((-2, -1)).unsqueeze(-1))
        ctx.t, ctx.steps, ctx.kinetic, ctx.jacobian = t, steps, kinetic, jacobian
        ctx.save_for_backward(l, noise, *params)  # the inputs, with their version checks
        ctx.layers, ctx.out = saved, (h, u)  # intermediates of this forward pass
        return torch.cat(columns, dim=-1)

    @staticmethod
    @once_differentiable  # a second derivative through the solve raises instead of going wrong
    def backward(ctx, grad_out):
        t = ctx.t
        _, noise, *params = ctx.saved_tensors
        g, u = ctx.out
        n, dim = g.shape
        grad_h = grad_out[:, :dim]
        grad_tr = grad_out[:, dim].neg()
        col = dim + 1
        if ctx.kinetic:
            grad_h = grad_h + 2.0 * grad_out[:, col:col + 1] * g
            col += 1
        if noise is None:
            grad_u = torch.diag_embed(grad_tr.unsqueeze(-1).expand(n, dim))  # [N, D, D]
        else:
            grad_u = grad_tr[:, None, None] * noise.unsqueeze(-2)  # [N, 1, D]
        if ctx.jacobian:
            grad_u = grad_u + 2.0 * grad_out[:, col, None, None] * u
        grads: list[Tensor | None] = [None] * len(params)
        needs = ctx.needs_input_grad[6:]
        last = len(ctx.layers) - 1
        for k in range(last, -1, -1):
            layer = ctx.layers[k]
            h, u_prev = layer[0], layer[7]
            w_t = params[_PER_LAYER * k]
            gate_c, shift_c = params[_PER_LAYER * k + 2], params[_PER_LAYER * k + 4]
            grad_v, grad_a, grad_p, grad_z, (sum_a, sum_p, sum_z) = ctx.steps.backward(
                grad_u, grad_h, layer, k < last)
            # v = u_prev W^T (or W^T itself for identity tangents)
            if u_prev is None:
                grad_w = grad_v.sum(0)
            else:
                grad_w = u_prev.reshape(-1, u_prev.shape[-1]).t() @ grad_v.reshape(-1, grad_v.shape[-1])
                if k > 0:  # (at k = 0, u_prev is the constant Hutchinson probe)
                    grad_u = grad_v @ w_t.t()
            base = _PER_LAYER * k
            grad_w = torch.addmm(grad_w, h.t(), grad_a)
            grads[base] = grad_w
            grads[base + 1] = sum_a
            if needs[base + 2]:
                grads[base + 2] = _reduce_to(grad_p, gate_c)
            grads[base + 3] = sum_p * t
            if shift_c is not None and needs[base + 4]:
                grads[base + 4] = grad_z
            grads[base + 5] = sum_z * t
            if k > 0 or ctx.needs_input_grad[4]:
                grad_h = grad_a @ w_t.t()
        grad_l = grad_h if ctx.needs_input_grad[4] else None
        return (None, None, None, None, grad_l, None, *grads)
