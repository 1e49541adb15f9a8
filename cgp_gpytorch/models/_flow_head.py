"""The conditional flow with its condition extractor: the piece shared by ``NGGP`` and ``CGPFlow``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from gpytorch import Module

from ..conditions import as_condition
from ..flows import RNODE, ConditionalODEFlow
from ..transforms import Standardizer

__all__ = ["FlowHead", "flow_arguments"]


def flow_arguments(hidden_dims: Sequence[int], activation, method: str, rtol: float, atol: float,
                   trace: str, adjoint: bool, rnode, max_num_steps: int, step_size) -> dict:
    """Normalise the flow options of a model (``rnode`` may be a float λ for both penalties);
    :class:`~cgp_gpytorch.flows.ConditionalODEFlow` checks them (``method`` must be ``"dopri5"``,
    ``adjoint`` False and ``step_size`` None)."""
    if rnode is not None and not isinstance(rnode, RNODE):
        if isinstance(rnode, bool) or not isinstance(rnode, (int, float)):
            raise TypeError(f"`rnode` must be None, a float λ or an RNODE(...), got {type(rnode).__name__}.")
        rnode = RNODE(kinetic=float(rnode), jacobian=float(rnode))
    return {"hidden_dims": tuple(hidden_dims), "activation": activation, "method": method,
            "rtol": rtol, "atol": atol, "trace": trace, "adjoint": adjoint,
            "regularization": rnode, "max_num_steps": max_num_steps, "step_size": step_size}


class FlowHead(Module):
    r"""The cCNF :math:`\phi(\cdot; h(\mathbf x))` between base latents and standardised actions.

    The condition extractor :math:`h` receives states in the user's units (so a task-designed map
    such as "which objects remain" can read them as they are); its output is standardised with
    the statistics of :math:`h(\mathbf X_\text{train})` at construction, so the default identity
    condition feeds the flow standardised states.

    :param train_x: user-unit training states ``[N, Dx]``.
    :param num_outputs: D.
    :param condition: ``None`` (identity), a :class:`~cgp_gpytorch.conditions.Condition`, an
        ``nn.Module`` or a callable ``[n, Dx] -> [n, H]``.
    :param flow_dtype: dtype of the flow network (float32: faster, and precise enough for it).
    :param flow_kwargs: see :class:`~cgp_gpytorch.flows.ConditionalODEFlow`.
    """

    def __init__(self, train_x: torch.Tensor, num_outputs: int, condition=None, *,
                 flow_dtype: torch.dtype = torch.float32, **flow_kwargs):
        super().__init__()
        self.condition = as_condition(condition, train_x.shape[-1])
        self.condition.to(flow_dtype)  # a learned condition trains with the flow, in its dtype
        with torch.no_grad():
            features = self._features(train_x).to(train_x.dtype)
        if features.dim() != 2 or features.shape[0] != train_x.shape[0]:
            raise ValueError(f"`condition` must map [N, Dx] states to [N, H] features, got {list(features.shape)}.")
        self.context_transform = Standardizer(features)
        self.flow = ConditionalODEFlow(num_outputs, features.shape[-1], **flow_kwargs).to(flow_dtype)

    @property
    def flow_dtype(self) -> torch.dtype:
        return next(self.flow.parameters()).dtype

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        param = next(self.condition.parameters(), None)
        return self.condition(x if param is None else x.to(param.dtype))

    def context(self, x: torch.Tensor) -> torch.Tensor:
        """Standardised condition :math:`h(\\mathbf x)` ``[n, H]`` (in the flow's dtype)."""
        features = self._features(x).to(self.context_transform.mean.dtype)
        return self.context_transform(features).to(self.flow_dtype)

    def inverse(self, y_std: torch.Tensor, x: torch.Tensor, **solver):
        """Latents and :math:`\\log|\\det\\partial\\mathbf l/\\partial\\tilde{\\mathbf y}|` for
        standardised actions ``[N, D]`` at states ``x`` ``[N, Dx]`` (both in the GP's dtype)."""
        latent, logdet = self.flow.inverse(y_std.to(self.flow_dtype), self.context(x), **solver)
        return latent.to(y_std.dtype), logdet.to(y_std.dtype)

    @torch.no_grad()
    def reset_identity(self) -> None:
        """Zero the last ConcatSquash layer of the dynamics net (its weights, bias and the
        condition's shift): :math:`g_\\beta \\equiv 0`, so the flow is exactly the identity with
        log-determinant 0, and the first gradient step reaches that layer (the others follow)."""
        last = self.flow.odefunc.dynamics.layers[-1]
        last.linear.weight.zero_()
        last.linear.bias.zero_()
        last.hyper_bias.weight.zero_()

    def regularization(self) -> torch.Tensor:
        """The weighted RNODE penalty of the last solve, per point (0 without RNODE)."""
        return self.flow.regularization_loss()

    def take_nfe(self) -> dict[str, int]:
        """Forward/backward NFE since the last call, then reset."""
        out = {"nfe_forward": self.flow.nfe_forward, "nfe_backward": self.flow.nfe_backward}
        self.flow.reset_nfe()
        return out
