"""Condition extractors :math:`h(x)`: what the flow's dynamics see of the state.

The cCNF dynamics are :math:`g_\\beta(l, t, h(x))`; :math:`h` turns a (possibly high-dimensional)
state :math:`x \\in \\mathbb{R}^{D_x}` into a low-dimensional condition
:math:`c \\in \\mathbb{R}^{H}` (paper, Sec. NGGP). Three kinds:

* :class:`IdentityCondition` — :math:`h(x) = x` (the paper's choice for 1-D states), ``H = D_x``;
* :class:`MLPCondition` — a learned MLP, trained with the flow;
* :class:`FunctionCondition` — any callable, e.g. a task-designed feature map (trained only if it
  is an ``nn.Module`` with parameters).

:func:`as_condition` turns ``None``, a callable or a module into one of these. Every condition is
an ``nn.Module`` mapping ``[..., D_x]`` to ``[..., out_dim]`` and has ``in_dim`` and ``out_dim``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from .flows.activations import get_activation

__all__ = ["Condition", "IdentityCondition", "MLPCondition", "FunctionCondition", "as_condition"]


def _check_dim(value, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return value


class Condition(nn.Module):
    """Base class: :math:`h: \\mathbb{R}^{D_x} \\to \\mathbb{R}^{H}`, ``[..., in_dim] -> [..., out_dim]``.

    ``in_dim`` may be ``None`` until the condition is bound to a model by :func:`as_condition`.
    """

    in_dim: int | None
    out_dim: int | None

    def _check_input(self, x: Tensor) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}.")
        if x.dim() < 1:
            raise ValueError(f"x must have shape [..., {self.in_dim}], got a 0-d tensor.")
        if self.in_dim is not None and x.shape[-1] != self.in_dim:
            raise ValueError(
                f"x must have shape [..., {self.in_dim}] for {type(self).__name__}, got {tuple(x.shape)}."
            )

    def bind(self, in_dim: int) -> Condition:
        """Check (or, if unset, fix) the input dim; returns ``self``."""
        in_dim = _check_dim(in_dim, "in_dim")
        if self.in_dim is None:
            self.in_dim = in_dim
        elif self.in_dim != in_dim:
            raise ValueError(
                f"{type(self).__name__} expects inputs of dim {self.in_dim} but the model's inputs "
                f"have dim {in_dim}."
            )
        return self


class IdentityCondition(Condition):
    """:math:`h(x) = x`; ``out_dim = in_dim``.

    :param in_dim: :math:`D_x`; may be left ``None`` and fixed later by :func:`as_condition`.
    """

    def __init__(self, in_dim: int | None = None):
        super().__init__()
        self.in_dim = None if in_dim is None else _check_dim(in_dim, "in_dim")

    @property
    def out_dim(self) -> int | None:
        return self.in_dim

    def forward(self, x: Tensor) -> Tensor:
        """``[..., D_x] -> [..., D_x]``."""
        self._check_input(x)
        return x

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}"


class MLPCondition(Condition):
    """A learned condition :math:`h(x) = W_K \\sigma(\\cdots \\sigma(W_1 x + b_1) \\cdots) + b_K`.

    :param in_dim: :math:`D_x`.
    :param out_dim: :math:`H`.
    :param hidden: hidden widths (``()`` gives a linear map).
    :param activation: ``"silu"``, ``"tanh"``, ``"softplus"``, ``"relu"``, ``"elu"`` or a module.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int] = (64,),
        activation: str | nn.Module = "silu",
    ):
        super().__init__()
        self.in_dim = _check_dim(in_dim, "in_dim")
        self.out_dim = _check_dim(out_dim, "out_dim")
        if isinstance(hidden, int) or not isinstance(hidden, Sequence):
            raise TypeError(f"hidden must be a sequence of ints such as (64,), got {hidden!r}.")
        hidden = tuple(_check_dim(h, "hidden[i]") for h in hidden)
        act = get_activation(activation)
        dims = (self.in_dim, *hidden, self.out_dim)
        layers: list[nn.Module] = []
        for k, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if k < len(dims) - 2:
                layers.append(act)
        self.net = nn.Sequential(*layers)
        self.hidden = hidden

    def forward(self, x: Tensor) -> Tensor:
        """``[..., D_x] -> [..., H]``."""
        self._check_input(x)
        return self.net(x)

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, out_dim={self.out_dim}, hidden={self.hidden}"


class FunctionCondition(Condition):
    """Wrap a callable ``fn: [..., D_x] -> [..., out_dim]`` (e.g. task-designed features).

    If ``fn`` is an ``nn.Module`` it is registered as a submodule, so its parameters are trained
    and saved with the model; a plain function has no parameters and is not trained (and a
    lambda cannot be pickled: prefer a module-level function for models you save whole).

    :param fn: the map.
    :param out_dim: :math:`H`, checked on every call.
    :param in_dim: :math:`D_x` if known (else fixed by :func:`as_condition`).
    """

    def __init__(self, fn: Callable[[Tensor], Tensor], out_dim: int, in_dim: int | None = None):
        super().__init__()
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}.")
        self.out_dim = _check_dim(out_dim, "out_dim")
        self.in_dim = None if in_dim is None else _check_dim(in_dim, "in_dim")
        if isinstance(fn, nn.Module):
            self.fn = fn
        else:
            self._fn = fn

    def _callable(self) -> Callable[[Tensor], Tensor]:
        return self.fn if "fn" in self._modules else self._fn

    def forward(self, x: Tensor) -> Tensor:
        """``[..., D_x] -> [..., out_dim]``."""
        self._check_input(x)
        c = self._callable()(x)
        if not isinstance(c, Tensor):
            raise TypeError(
                f"the condition function returned {type(c).__name__}, not a torch.Tensor."
            )
        if c.shape[:-1] != x.shape[:-1] or c.dim() != x.dim() or c.shape[-1] != self.out_dim:
            raise ValueError(
                f"the condition function must map [..., {x.shape[-1]}] to [..., {self.out_dim}] "
                f"(out_dim={self.out_dim}); for input {tuple(x.shape)} it returned {tuple(c.shape)}."
            )
        return c

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, out_dim={self.out_dim}"


def _probe_out_dim(fn: Callable[[Tensor], Tensor], in_dim: int) -> int:
    p = next(fn.parameters(), None) if isinstance(fn, nn.Module) else None
    dtype = p.dtype if p is not None else torch.get_default_dtype()
    device = p.device if p is not None else None
    try:
        with torch.no_grad():
            out = fn(torch.zeros(2, in_dim, dtype=dtype, device=device))
    except Exception as err:  # noqa: BLE001 - any failure means we cannot infer the dim
        raise TypeError(
            f"could not infer the output dim of the condition {fn!r} by calling it on a "
            f"[2, {in_dim}] tensor ({type(err).__name__}: {err}); wrap it as "
            "FunctionCondition(fn, out_dim=...)."
        ) from err
    if not isinstance(out, Tensor) or out.dim() != 2 or out.shape[0] != 2:
        raise TypeError(
            f"the condition {fn!r} must map [N, {in_dim}] to [N, H]; on a [2, {in_dim}] input it "
            f"returned {tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__}."
        )
    return int(out.shape[-1])


def as_condition(
    obj: Condition | nn.Module | Callable[[Tensor], Tensor] | None, in_dim: int
) -> Condition:
    """Turn ``obj`` into a :class:`Condition` for inputs of dim ``in_dim``.

    * ``None`` or ``"identity"`` -> :class:`IdentityCondition` (``out_dim = in_dim``);
    * a :class:`Condition` -> itself, its ``in_dim`` checked (or fixed, if unset);
    * another ``nn.Module`` or callable -> :class:`FunctionCondition`, with ``out_dim`` taken from
      the module's ``out_dim`` / ``out_features`` attribute or found by calling it on a
      ``[2, in_dim]`` zero tensor.

    :raises TypeError: for anything else, or when the output dim cannot be inferred.
    :raises ValueError: for a bad ``in_dim`` or a dim mismatch.
    """
    in_dim = _check_dim(in_dim, "in_dim")
    if obj is None or (isinstance(obj, str) and obj.lower() == "identity"):
        return IdentityCondition(in_dim)
    if isinstance(obj, Condition):
        return obj.bind(in_dim)
    if isinstance(obj, str):
        raise ValueError(f"condition={obj!r} is not known; the only named condition is 'identity'.")
    if isinstance(obj, nn.Module) or callable(obj):
        out_dim = getattr(obj, "out_dim", None) or getattr(obj, "out_features", None)
        if isinstance(out_dim, bool) or not isinstance(out_dim, int):
            out_dim = _probe_out_dim(obj, in_dim)
        return FunctionCondition(obj, out_dim, in_dim=in_dim)
    raise TypeError(
        "condition must be None, a Condition, an nn.Module or a callable mapping [..., D_x] to "
        f"[..., H], got {type(obj).__name__}."
    )
