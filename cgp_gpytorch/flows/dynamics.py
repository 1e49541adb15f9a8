"""The conditional dynamics net :math:`g_\\beta(l, t, c)` of the cCNF.

The net is a stack of FFJORD-style *ConcatSquash* layers: a linear map of the state whose output
is gated and shifted by linear functions of the time and the condition,

.. math::

    \\mathrm{CS}(x; t, c) = (W x + b) \\odot \\mathrm{sigmoid}(G z + g) + B z,
    \\qquad z = [t, c] \\in \\mathbb{R}^{1 + H},

with an activation between consecutive layers. :meth:`ConditionalDynamics.forward_with_tangents`
carries Jacobian-vector products forward through the layers alongside the values (forward-mode
differentiation written out by hand): the exact Jacobian trace for small state dims in one pass.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .activations import Activation, get_activation

__all__ = ["ConcatSquashLinear", "ConditionalDynamics", "BoundDynamics"]


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return value


def _affine_in_time(const: Tensor, slope: Tensor, t: Tensor | float) -> Tensor:
    """:math:`c + t\\,w` (one operation for a plain time; tensor arithmetic for a tensor time)."""
    if isinstance(t, Tensor):
        return const + t * slope
    return torch.add(const, slope, alpha=t)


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

    def condition_terms(self, context: Tensor | None) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """The gate's and shift's pre-activations split into their constant and time parts,

        .. math::

            G z + g = (G_c c + g) + t\\,G_t, \\qquad B z = B_c c + t\\,B_t,

        returned as ``(G_c c + g, G_t, B_c c, B_t)``: ``[..., out]`` (``[out]`` and ``None``
        without a condition), ``[out]``, ``[..., out]``, ``[out]``. Within one ODE solve the
        condition is fixed, so these are computed once per solve (:class:`BoundDynamics`
        computes all layers' at once).
        """
        g_w, b_w = self.hyper_gate.weight, self.hyper_bias.weight
        if context is None or context.shape[-1] == 0:
            return self.hyper_gate.bias, g_w[:, 0], None, b_w[:, 0]
        return (F.linear(context, g_w[:, 1:], self.hyper_gate.bias), g_w[:, 0],
                F.linear(context, b_w[:, 1:]), b_w[:, 0])

    @staticmethod
    def gate_and_shift(terms, t: Tensor | float) -> tuple[Tensor, Tensor]:
        """:math:`(\\mathrm{sigmoid}(G z + g),\\ B z)` at time ``t`` from :meth:`condition_terms`."""
        gate_c, gate_t, shift_c, shift_t = terms
        gate = torch.sigmoid(_affine_in_time(gate_c, gate_t, t))
        shift = shift_t * t if shift_c is None else _affine_in_time(shift_c, shift_t, t)
        return gate, shift

    def forward(self, t: Tensor | float, x: Tensor, context: Tensor | None = None) -> Tensor:
        """:param t: scalar time. :param x: ``[..., in_dim]``. :param context: ``[..., H]``."""
        gate, shift = self.gate_and_shift(self.condition_terms(context), t)
        return torch.addcmul(shift, self.linear(x), gate)

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, out_dim={self.out_dim}, context_dim={self.context_dim}"


class ConditionalDynamics(nn.Module):
    """:math:`g_\\beta(l, t, c)`: ConcatSquash layers with an activation in between.

    .. math::

        h_0 = l,\\quad h_{k} = \\sigma(\\mathrm{CS}_k(h_{k-1}; t, c))\\ (k < K),\\quad
        g_\\beta(l, t, c) = \\mathrm{CS}_K(h_{K-1}; t, c).

    :param dim: state dim :math:`D`.
    :param context_dim: condition dim :math:`H` (0: unconditional).
    :param hidden_dims: widths of the hidden layers; ``(256, 256, 256)`` is the paper's net, ``()``
        a single ConcatSquash layer.
    :param activation: ``"silu"`` (``"swish"``), ``"tanh"``, ``"softplus"``, ``"relu"``, ``"elu"``
        or the ``torch.nn`` module of one of them (shared by all layers).
    :param init_scale: the last layer's weights and biases are the default initialisation times
        this factor, so that a new flow is close to the identity (0 makes it exactly the identity).
    :raises TypeError: an activation module other than those five (the flow needs its
        derivative in closed form).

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
        if (not isinstance(init_scale, (int, float)) or isinstance(init_scale, bool)
                or init_scale < 0):
            raise ValueError(f"init_scale must be a float >= 0, got {init_scale!r}.")
        self.hidden_dims = hidden_dims
        self.activation = get_activation(activation)
        if not isinstance(self.activation, Activation):
            raise TypeError(
                f"activation must be a name or a torch.nn module of silu, tanh, softplus, relu or "
                f"elu (the flow needs its derivative in closed form), got "
                f"{type(activation).__name__}."
            )
        dims = (dim, *hidden_dims, dim)
        self.layers = nn.ModuleList(
            ConcatSquashLinear(a, b, context_dim) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        last = self.layers[-1]
        with torch.no_grad():
            last.linear.weight.mul_(init_scale)
            last.linear.bias.mul_(init_scale)
            last.hyper_bias.weight.mul_(init_scale)

    def bind(self, context: Tensor | None) -> BoundDynamics:
        """The dynamics for one fixed condition ``context`` ``[..., H]`` (``None`` for H = 0):
        a :class:`BoundDynamics` with the condition's share of every gate and shift computed
        once. Under autograd the bound terms stay in the graph; the binding reads the weights as
        they are now, so bind again after an optimiser step."""
        return BoundDynamics(self, context)

    def forward(self, t: Tensor | float, l: Tensor, context: Tensor | None = None) -> Tensor:  # noqa: E741
        """:math:`g_\\beta(l, t, c)`, ``[..., D]``."""
        return self.bind(context)(t, l)

    def forward_with_tangents(self, t: Tensor | float, l: Tensor,  # noqa: E741
                              context: Tensor | None = None,
                              tangents: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The dynamics and their Jacobian-vector products, in one forward pass.

        .. math::

            g = g_\\beta(l, t, c), \\qquad
            u_k = \\frac{\\partial g}{\\partial l} v_k, \\quad k = 1..K.

        :param l: ``[..., D]``. :param context: ``[..., H]``.
        :param tangents: the :math:`v_k` as ``[..., K, D]``; ``None`` means the standard basis
            (``K = D``), so that ``u[..., k, :]`` is the Jacobian's column :math:`k` and
            ``u.diagonal(dim1=-2, dim2=-1).sum(-1)`` its trace.
        :returns: ``(g [..., D], u [..., K, D])``; differentiable in the parameters by autograd.
        """
        return self.bind(context).with_tangents(t, l, tangents)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, context_dim={self.context_dim}, hidden_dims={self.hidden_dims}"


class BoundDynamics:
    """:math:`g_\\beta(\\cdot, t, c)` of a :class:`ConditionalDynamics` for one fixed condition.

    Made by :meth:`ConditionalDynamics.bind`. The condition's and the time's shares of all
    layers' gates and shifts are packed side by side (:math:`S` = ``width``, the layers' summed
    widths, split by ``sizes``; see :meth:`ConcatSquashLinear.condition_terms`):

    * ``cond`` ``[..., 2S]`` (``[2S]`` without a condition): :math:`G_c c + g` of all layers,
      then :math:`B_c c` of all layers (zeros without a condition), from one matrix product;
    * ``slope`` ``[2S]``: :math:`G_t` of all layers, then :math:`B_t`,

    so that all gates and shifts at a time :math:`t` are one affine map and one sigmoid,
    :math:`[\\mathrm{sigmoid}(p_{:S}),\\ p_{S:}]` with :math:`p = \\texttt{cond} + t\\,
    \\texttt{slope}` (:meth:`gates_and_shifts`), and an evaluation is a few tensor operations per
    layer and no module calls. ``weights`` and ``biases`` are the layers' :math:`W_k` ``[out,
    in]`` and :math:`b_k`; :meth:`flat` packs them with ``slope`` into one vector. ``layers``
    gives per layer ``(W^T [in, out], b, (G_c c + g, G_t, B_c c or None, B_t))``.
    ``__call__(t, l)`` gives ``g`` ``[..., D]``; :meth:`with_tangents` gives ``(g, u)`` as
    :meth:`ConditionalDynamics.forward_with_tangents`.
    """

    def __init__(self, dynamics: ConditionalDynamics, context: Tensor | None):
        self.activation = dynamics.activation
        modules = list(dynamics.layers)
        self.sizes = [layer.out_dim for layer in modules]
        self.width = width = sum(self.sizes)
        self.weights = [layer.linear.weight for layer in modules]
        self.biases = [layer.linear.bias for layer in modules]
        self._w_t = [w.t().contiguous() for w in self.weights]  # W_k^T [in, out], for the GEMMs
        hyper = torch.cat([layer.hyper_gate.weight for layer in modules]
                          + [layer.hyper_bias.weight for layer in modules])  # [2S, 1 + H]
        self.slope = hyper[:, 0]
        const = torch.cat([layer.hyper_gate.bias for layer in modules] + [hyper.new_zeros(width)])
        self.conditioned = context is not None and context.shape[-1] > 0
        self.cond = F.linear(context, hyper[:, 1:], const) if self.conditioned else const

    def flat(self) -> Tensor:
        """``[W_0, ..., W_K, b_0, ..., b_K, slope]`` flattened into one vector."""
        return torch.cat([w.reshape(-1) for w in self.weights] + self.biases + [self.slope])

    @property
    def layers(self) -> list[tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor | None, Tensor]]]:
        """Per layer ``(W^T, b, (G_c c + g, G_t, B_c c or None, B_t))``, views of the packed
        tensors."""
        width, sizes = self.width, self.sizes
        gate_cs = self.cond[..., :width].split_with_sizes(sizes, -1)
        shift_cs = self.cond[..., width:].split_with_sizes(sizes, -1)
        gate_ts = self.slope[:width].split_with_sizes(sizes)
        shift_ts = self.slope[width:].split_with_sizes(sizes)
        return [(self._w_t[k], self.biases[k],
                 (gate_cs[k], gate_ts[k], shift_cs[k] if self.conditioned else None, shift_ts[k]))
                for k in range(len(sizes))]

    def gates_and_shifts(self, t: Tensor | float) -> tuple[Tensor, list[Tensor]]:
        """All layers' gates :math:`\\mathrm{sigmoid}(G z + g)` ``[..., S]`` at time ``t``, and
        the list of every layer's gate, then every layer's shift :math:`B z` (views of one
        tensor, two per layer)."""
        pre = _affine_in_time(self.cond, self.slope, t)
        gate = pre[..., :self.width].sigmoid_()  # pre is this call's own tensor
        return gate, pre.split_with_sizes(self.sizes + self.sizes, -1)

    @staticmethod
    def _affine(h: Tensor, w_t: Tensor, bias: Tensor, flat: bool) -> Tensor:
        """:math:`h W^\\top + b` for ``h`` ``[..., in]`` (``flat``: ``h`` is ``[N, in]``)."""
        return torch.addmm(bias, h, w_t) if flat else torch.matmul(h, w_t) + bias

    def __call__(self, t: Tensor | float, l: Tensor) -> Tensor:  # noqa: E741
        _, parts = self.gates_and_shifts(t)
        h, last, flat = l, len(self.sizes) - 1, l.dim() == 2
        affine, activation = self._affine, self.activation
        for k, (w_t, bias) in enumerate(zip(self._w_t, self.biases, strict=True)):
            h = torch.addcmul(parts[last + 1 + k], affine(h, w_t, bias, flat), parts[k])
            if k < last:
                h = activation(h)
        return h

    def with_tangents(self, t: Tensor | float, l: Tensor,  # noqa: E741
                      tangents: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(g [..., D], u [..., K, D])``: the dynamics and the Jacobian-vector products
        :math:`u_k = (\\partial g/\\partial l)\\,v_k` of ``tangents`` ``[..., K, D]`` (``None``: the
        standard basis); see :meth:`tangents_first`."""
        g, u = self.tangents_first(t, l, None if tangents is None else tangents.movedim(-2, 0))
        return g, u.movedim(0, -2)

    def tangents_first(self, t: Tensor | float, l: Tensor,  # noqa: E741
                       tangents: Tensor | None = None,
                       saved: list | None = None) -> tuple[Tensor, Tensor]:
        """:meth:`with_tangents` with the tangents first: ``tangents`` ``[K, ..., D]``
        (``None``: the standard basis, ``K = D``), returning ``(g [..., D], u [K, ..., D])``.
        Carried forward layer by layer: through layer :math:`k`,
        :math:`u \\leftarrow (u W_k^\\top) \\odot m_k`, :math:`m_k = \\mathrm{gate}_k \\odot
        \\sigma'(z_k)` (:math:`m_K = \\mathrm{gate}_K` for the last layer). (The tangent index
        leads so that the products with :math:`m_k` broadcast over whole ``[..., out]`` blocks.)

        :param saved: if a list, it receives all layers' gates ``[..., S]`` (from
            :meth:`gates_and_shifts`), then per layer ``(h_in, a, gate, z, h_out, sigma'(z) or
            None, m, u_in or None, u_in W^T)``, the intermediates of the hand-written backward
            pass of :mod:`~cgp_gpytorch.flows.odefunc`.
        """
        gate_all, parts = self.gates_and_shifts(t)
        if saved is not None:
            saved.append(gate_all)
        h, u, last, flat = l, tangents, len(self.sizes) - 1, l.dim() == 2
        for k, (w_t, bias) in enumerate(zip(self._w_t, self.biases, strict=True)):
            a = self._affine(h, w_t, bias, flat)
            if u is None:  # identity tangents: u W^T is W^T itself, row k for tangent k
                v = w_t.reshape(w_t.shape[0], *([1] * (l.dim() - 1)), w_t.shape[1])
            else:
                v = torch.matmul(u, w_t)
            gate = parts[k]
            z = torch.addcmul(parts[last + 1 + k], a, gate)
            if k < last:
                y, d = self.activation.value_and_derivative(z)
                m = gate * d
            else:
                y, d, m = z, None, gate
            if saved is not None:
                saved.append((h, a, gate, z, y, d, m, u, v))
            u, h = v * m, y
        # without a condition the gates carry no batch dims; give u those of g
        return h, u.expand(u.shape[0], *h.shape[:-1], u.shape[-1])
