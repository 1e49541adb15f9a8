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
import torch.nn.functional as F
from torch import Tensor, nn

from .activations import Activation, get_activation
from .fused import augmented_dynamics
from .layer_steps import TensorLayerSteps, gate_and_shift

__all__ = ["ConcatSquashLinear", "ConditionalDynamics", "BoundDynamics"]


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return value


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
        condition is fixed, so these are computed once per solve (with autograd, the gradients
        of all evaluations then flow back through one product with the condition).
        """
        g_w, b_w = self.hyper_gate.weight, self.hyper_bias.weight
        if context is None or context.shape[-1] == 0:
            return self.hyper_gate.bias, g_w[:, 0], None, b_w[:, 0]
        return (F.linear(context, g_w[:, 1:], self.hyper_gate.bias), g_w[:, 0],
                F.linear(context, b_w[:, 1:]), b_w[:, 0])

    #: :math:`(\mathrm{sigmoid}(G z + g),\ B z)` at time ``t`` from :meth:`condition_terms`
    #: (:func:`~cgp_gpytorch.flows.layer_steps.gate_and_shift`)
    gate_and_shift = staticmethod(gate_and_shift)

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

    def bind(self, context: Tensor | None) -> BoundDynamics:
        """The dynamics for one fixed condition ``context`` ``[..., H]`` (``None`` for H = 0):
        a :class:`BoundDynamics` with the condition's share of every gate and shift computed
        once. An ODE solve binds once and evaluates many times. Under autograd the bound terms
        stay in the graph; the binding reads the weights as they are now, so bind again after
        an optimiser step."""
        return BoundDynamics(self, context)

    def forward(self, t: Tensor | float, l: Tensor, context: Tensor | None = None) -> Tensor:  # noqa: E741
        """:math:`g_\\beta(l, t, c)`, ``[..., D]``."""
        return self.bind(context)(t, l)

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
        return self.bind(context).with_tangents(t, l, tangents)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, context_dim={self.context_dim}, hidden_dims={self.hidden_dims}"


class BoundDynamics:
    """:math:`g_\\beta(\\cdot, t, c)` of a :class:`ConditionalDynamics` for one fixed condition.

    Made by :meth:`ConditionalDynamics.bind`. Each layer keeps :math:`(W, b, G_c c + g, G_t,
    B_c c, B_t)` (see :meth:`ConcatSquashLinear.condition_terms`), so an evaluation is a few
    tensor operations per layer and no module calls: an ODE solve of a small net on CPU is
    bound by the per-operation overhead, not by arithmetic.

    ``__call__(t, l)`` gives ``g`` ``[..., D]``; :meth:`with_tangents` gives ``(g, u)`` as
    :meth:`ConditionalDynamics.forward_with_tangents` does (it needs one of the activations of
    :mod:`~cgp_gpytorch.flows.activations`).
    """

    def __init__(self, dynamics: ConditionalDynamics, context: Tensor | None):
        self.activation = dynamics.activation
        # W^T contiguous once per solve: the products below then need no transposes or copies
        self.layers = [(layer.linear.weight.t().contiguous(), layer.linear.bias,
                        layer.condition_terms(context)) for layer in dynamics.layers]

    @staticmethod
    def _affine(h: Tensor, w_t: Tensor, bias: Tensor) -> Tensor:
        """:math:`h W^\\top + b` for ``h`` ``[..., in]``."""
        return torch.addmm(bias, h, w_t) if h.dim() == 2 else torch.matmul(h, w_t) + bias

    def __call__(self, t: Tensor | float, l: Tensor) -> Tensor:  # noqa: E741
        h, last = l, len(self.layers) - 1
        for k, (w_t, bias, terms) in enumerate(self.layers):
            gate, shift = gate_and_shift(terms, t)
            h = torch.addcmul(shift, self._affine(h, w_t, bias), gate)
            if k < last:
                h = self.activation(h)
        return h

    def with_tangents(self, t: Tensor | float, l: Tensor,  # noqa: E741
                      tangents: Tensor | None = None, saved: list | None = None,
                      steps=None) -> tuple[Tensor, Tensor]:
        """``(g [..., D], u [..., K, D])``: the dynamics and the Jacobian-vector products
        :math:`u_k = (\\partial g/\\partial l)\\,v_k` of ``tangents`` ``[..., K, D]`` (``None``: the
        standard basis), carried forward layer by layer: through layer :math:`k`,
        :math:`u \\leftarrow (u W_k^\\top) \\odot m_k`, :math:`m_k = \\mathrm{gate}_k \\odot
        \\sigma'(z_k)` (the two elementwise factors multiplied first: they are ``[..., out]``,
        ``u`` is ``[..., K, out]``).

        :param saved: if a list, each layer appends its intermediates
            ``(h_in, a, gate, z, h_out, sigma'(z) or None, m, u_in or None, u_in W^T)``, which
            is what the hand-written backward pass of :mod:`~cgp_gpytorch.flows.fused` reads.
        :param steps: the layers' elementwise steps: a
            :class:`~cgp_gpytorch.flows.layer_steps.TensorLayerSteps` (``None``: this net's, by
            tensor operations) or a :class:`~cgp_gpytorch.flows.native.NativeLayerSteps` (C++,
            no autograd).
        """
        steps = TensorLayerSteps(self.activation) if steps is None else steps
        h, u, last = l, tangents, len(self.layers) - 1
        for k, (w_t, bias, terms) in enumerate(self.layers):
            a = self._affine(h, w_t, bias)
            v = w_t if u is None else torch.matmul(u, w_t)  # identity tangents: W^T itself
            gate, z, y, d, m, u_out = steps.forward(t, a, v, terms, k < last)
            if saved is not None:
                saved.append((h, a, gate, z, y, d, m, u, v))
            u, h = u_out, y
        # without a condition the gates carry no batch dims; give u those of g
        return h, u.expand(*h.shape[:-1], *u.shape[-2:])

    def flat_parameters(self) -> list[Tensor | None]:
        """The layers' tensors in one list, six per layer: ``w_t`` ``[in, out]``, ``bias``,
        ``gate_c`` (``[N, out]`` or ``[out]``), ``gate_t``, ``shift_c`` (``[N, out]`` or
        ``None``), ``shift_t`` — the inputs of the fused and native evaluations and solves."""
        params: list[Tensor | None] = []
        for w_t, bias, (gate_c, gate_t, shift_c, shift_t) in self.layers:
            params += [w_t, bias, gate_c, gate_t, shift_c, shift_t]
        return params

    def augmented(self, t: Tensor | float, l: Tensor, noise: Tensor | None,  # noqa: E741
                  kinetic: bool, jacobian: bool) -> Tensor:
        """The flat augmented derivative ``[N, D + 1 + R]`` :math:`= [g,\\ -\\operatorname{tr},
        \\ \\lVert g\\rVert^2,\\ \\lVert u\\rVert_F^2]` at ``l`` ``[N, D]`` (the regulariser
        columns only if asked for; ``noise`` ``[N, D]``: Hutchinson's trace, ``None``: exact), as
        one autograd node (:mod:`~cgp_gpytorch.flows.fused`; needs an analytic activation)."""
        return augmented_dynamics(self, t, l, noise, kinetic, jacobian)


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
