"""The conditional dynamics net :math:`g_\\beta(l, t, c)` of the cCNF.

The net is a stack of FFJORD-style *ConcatSquash* layers: a linear map of the state whose output
is gated and shifted by linear functions of the time and the condition,

.. math::

    \\mathrm{CS}(x; t, c) = (W x + b) \\odot \\mathrm{sigmoid}(G z + g) + B z,
    \\qquad z = [t, c] \\in \\mathbb{R}^{1 + H},

with an activation between consecutive layers. Besides the plain evaluation the net offers
:meth:`ConditionalDynamics.forward_with_tangents`, which carries Jacobian-vector products forward
through the layers alongside the values (hand-written forward-mode differentiation). That gives
the exact Jacobian trace for small state dims in one pass, with or without autograd recording.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .activations import Activation, get_activation

__all__ = ["ConcatSquashLinear", "ConditionalDynamics", "time_context"]


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return value


def time_context(t: Tensor | float, x: Tensor, context: Tensor | None) -> Tensor:
    """Build :math:`z = [t, c]` for every row of ``x``.

    :param t: a scalar time (0-d tensor or float).
    :param x: the state, ``[..., D]`` (only its leading shape, dtype and device are used).
    :param context: ``[..., H]`` with the same leading shape as ``x``, or ``None`` for ``H = 0``.
    :returns: ``[..., 1 + H]``.
    """
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device).reshape(*([1] * (x.dim() - 1)), 1)
    t = t.expand(*x.shape[:-1], 1)
    if context is None or context.shape[-1] == 0:
        return t
    return torch.cat([t, context], dim=-1)


class ConcatSquashLinear(nn.Module):
    """A linear layer on the state, gated and shifted by the time and the condition.

    .. math::

        \\mathrm{CS}(x; t, c) = (W x + b) \\odot \\mathrm{sigmoid}(G z + g) + B z,
        \\qquad z = [t, c].

    :param in_dim: state features in, :math:`\\dim x`.
    :param out_dim: features out.
    :param context_dim: condition features :math:`H` (0 for an unconditional layer).

    Shapes: ``x`` ``[..., in_dim]``, ``context`` ``[..., context_dim]``, output ``[..., out_dim]``.
    """

    def __init__(self, in_dim: int, out_dim: int, context_dim: int):
        super().__init__()
        self.in_dim = _check_int(in_dim, "in_dim", 1)
        self.out_dim = _check_int(out_dim, "out_dim", 1)
        self.context_dim = _check_int(context_dim, "context_dim", 0)
        self.linear = nn.Linear(in_dim, out_dim)
        self.hyper_gate = nn.Linear(1 + context_dim, out_dim)
        self.hyper_bias = nn.Linear(1 + context_dim, out_dim, bias=False)

    def gate_and_shift(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """:math:`(\\mathrm{sigmoid}(G z + g),\\ B z)` for ``z = [t, c]`` of shape ``[..., 1 + H]``."""
        return torch.sigmoid(self.hyper_gate(z)), self.hyper_bias(z)

    def forward_tc(self, x: Tensor, z: Tensor) -> Tensor:
        """The layer for a precomputed ``z = [t, c]`` (see :func:`time_context`)."""
        gate, shift = self.gate_and_shift(z)
        return self.linear(x) * gate + shift

    def forward(self, t: Tensor | float, x: Tensor, context: Tensor | None = None) -> Tensor:
        """:param t: scalar time. :param x: ``[..., in_dim]``. :param context: ``[..., H]``."""
        return self.forward_tc(x, time_context(t, x, context))

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, out_dim={self.out_dim}, context_dim={self.context_dim}"


class ConditionalDynamics(nn.Module):
    """:math:`g_\\beta(l, t, c)`: ConcatSquash layers with an activation in between.

    .. math::

        h_0 = l,\\quad h_{k} = \\sigma(\\mathrm{CS}_k(h_{k-1}; t, c))\\ (k < K),\\quad
        g_\\beta(l, t, c) = \\mathrm{CS}_K(h_{K-1}; t, c).

    :param dim: state dim :math:`D`.
    :param context_dim: condition dim :math:`H` (0: unconditional).
    :param hidden_dims: widths of the hidden layers; ``(256, 256, 256)`` is the paper's net.
    :param activation: ``"silu"`` (``"swish"``), ``"tanh"``, ``"softplus"``, ``"relu"``, ``"elu"``
        or an ``nn.Module`` (shared by all layers; a module other than the ``torch.nn`` versions of
        those makes :meth:`forward_with_tangents` fall back to :func:`torch.func.jvp`).
    :param init_scale: the last layer's weights and biases are the default initialisation times
        this factor, so that a new flow is close to the identity (0 makes it exactly the identity).

    Shapes: ``l`` ``[..., D]``, ``context`` ``[..., H]`` with the same leading shape, output
    ``[..., D]``.
    """

    def __init__(
        self,
        dim: int,
        context_dim: int,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str | nn.Module = "silu",
        init_scale: float = 1e-3,
    ):
        super().__init__()
        self.dim = _check_int(dim, "dim", 1)
        self.context_dim = _check_int(context_dim, "context_dim", 0)
        if isinstance(hidden_dims, int) or not isinstance(hidden_dims, Sequence):
            raise TypeError(
                f"hidden_dims must be a sequence of ints such as (256, 256, 256), got {hidden_dims!r}."
            )
        hidden_dims = tuple(_check_int(h, "hidden_dims[i]", 1) for h in hidden_dims)
        if (
            not isinstance(init_scale, (int, float))
            or isinstance(init_scale, bool)
            or init_scale < 0
        ):
            raise ValueError(f"init_scale must be a float >= 0, got {init_scale!r}.")
        self.hidden_dims = hidden_dims
        self.activation = get_activation(activation)
        dims = (dim, *hidden_dims, dim)
        self.layers = nn.ModuleList(
            ConcatSquashLinear(a, b, context_dim) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        last = self.layers[-1]
        with torch.no_grad():
            last.linear.weight.mul_(init_scale)
            last.linear.bias.mul_(init_scale)
            last.hyper_bias.weight.mul_(init_scale)

    @property
    def has_analytic_tangents(self) -> bool:
        """Whether :meth:`forward_with_tangents` runs the hand-written forward mode."""
        return isinstance(self.activation, Activation)

    def forward(self, t: Tensor | float, l: Tensor, context: Tensor | None = None) -> Tensor:  # noqa: E741
        """:math:`g_\\beta(l, t, c)`, ``[..., D]``."""
        z = time_context(t, l, context)
        h = l
        last = len(self.layers) - 1
        for k, layer in enumerate(self.layers):
            h = layer.forward_tc(h, z)
            if k < last:
                h = self.activation(h)
        return h

    @torch.no_grad()
    def frozen(self, context: Tensor | None):
        """A fast ``g(t, l)`` for one fixed ``context`` ``[N, H]``, for solves without gradients.

        The condition's share of every gate and shift, :math:`G_c c + g` and :math:`B_c c`, is
        computed once; an evaluation then costs five tensor operations per layer and no module
        calls (about 3x cheaper for one state, where the overheads dominate). The closure reads
        the weights as they are now: make a new one after changing them.
        """
        layers = []
        for layer in self.layers:
            g_w, b_w = layer.hyper_gate.weight, layer.hyper_bias.weight
            if context is None or self.context_dim == 0:
                gate_c = layer.hyper_gate.bias.unsqueeze(0)
                shift_c = torch.zeros_like(gate_c)
            else:
                gate_c = torch.addmm(layer.hyper_gate.bias, context, g_w[:, 1:].t())
                shift_c = context @ b_w[:, 1:].t()
            layers.append((layer.linear.weight.t(), layer.linear.bias, gate_c, g_w[:, 0],
                           shift_c, b_w[:, 0]))
        activation, last = self.activation, len(layers) - 1

        def g(t, l: Tensor) -> Tensor:  # noqa: E741
            t = float(t)
            h = l
            for k, (w_t, bias, gate_c, gate_t, shift_c, shift_t) in enumerate(layers):
                gate = torch.add(gate_c, gate_t, alpha=t).sigmoid_()
                h = torch.addcmul(torch.add(shift_c, shift_t, alpha=t), torch.addmm(bias, h, w_t),
                                  gate)
                if k < last:
                    h = activation(h)
            return h

        return g

    def forward_with_tangents(
        self,
        t: Tensor | float,
        l: Tensor,  # noqa: E741
        context: Tensor | None = None,
        tangents: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The dynamics and their Jacobian-vector products, in one forward pass.

        .. math::

            g = g_\\beta(l, t, c), \\qquad
            u_k = \\frac{\\partial g}{\\partial l} v_k, \\quad k = 1..K.

        :param l: ``[..., D]``.
        :param context: ``[..., H]``.
        :param tangents: the :math:`v_k` as ``[..., K, D]``; ``None`` means the standard basis
            (``K = D``), so that ``u[..., k, :]`` is the Jacobian's column :math:`k` and
            ``u.diagonal(dim1=-2, dim2=-1).sum(-1)`` its trace.
        :returns: ``(g [..., D], u [..., K, D])``. Works under :func:`torch.no_grad`; with grad
            enabled both are differentiable in the parameters.
        """
        if not self.has_analytic_tangents:
            return _func_tangents(self, t, l, context, tangents)
        z = time_context(t, l, context)
        h = l
        u = tangents
        last = len(self.layers) - 1
        for k, layer in enumerate(self.layers):
            gate, shift = layer.gate_and_shift(z)
            h = layer.linear(h) * gate + shift
            w_t = layer.linear.weight.t()  # [in, out]
            if u is None:  # identity tangents: the first product is W^T itself
                u = w_t * gate.unsqueeze(-2)
            else:
                u = torch.matmul(u, w_t) * gate.unsqueeze(-2)
            if k < last:
                h, dh = self.activation.value_and_derivative(h)
                u = u * dh.unsqueeze(-2)
        return h, u

    def extra_repr(self) -> str:
        return f"dim={self.dim}, context_dim={self.context_dim}, hidden_dims={self.hidden_dims}"


def _func_tangents(
    dynamics: nn.Module, t, x: Tensor, context: Tensor | None, tangents: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Jacobian-vector products of any ``dynamics(t, l, context)`` with :func:`torch.func.jvp`.

    ``tangents`` ``[..., K, D]`` (``None``: the standard basis); one ``jvp`` per tangent, batched
    with :func:`torch.func.vmap`. Returns ``(g [..., D], u [..., K, D])``.
    """
    from torch.func import jvp, vmap

    def f(state: Tensor) -> Tensor:
        return dynamics(t, state, context)

    if tangents is None:
        dim = x.shape[-1]
        eye = torch.eye(dim, dtype=x.dtype, device=x.device)
        tangents = eye.reshape(*([1] * (x.dim() - 1)), dim, dim).expand(*x.shape[:-1], dim, dim)
    if tangents.shape[-2] == 1:
        g, u = jvp(f, (x,), (tangents[..., 0, :],))
        return g, u.unsqueeze(-2)
    v = tangents.movedim(-2, 0)
    g, u = vmap(lambda vk: jvp(f, (x,), (vk,)), out_dims=(None, 0))(v)
    return g, u.movedim(0, -2)
