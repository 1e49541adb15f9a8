"""The augmented ODE of a continuous normalizing flow: state, log-determinant, regularisers.

.. math::

    \\frac{\\mathrm{d}}{\\mathrm{d}t}
    \\begin{bmatrix} l \\\\ s \\\\ k \\\\ b \\end{bmatrix}
    =
    \\begin{bmatrix}
        g_\\beta(l, t, c) \\\\
        -\\operatorname{Tr}\\dfrac{\\partial g_\\beta}{\\partial l} \\\\
        \\lVert g_\\beta \\rVert^2 \\\\
        \\bigl\\lVert \\partial g_\\beta / \\partial l \\bigr\\rVert_F^2
    \\end{bmatrix}

(instantaneous change of variables, Chen et al. 2018; :math:`k, b` only with RNODE). Integrated
from :math:`0` to :math:`t_1`, :math:`s(t_1) - s(0) = -\\log|\\det \\partial y/\\partial l|`.

The trace is

* ``"exact"``: all :math:`D` Jacobian columns by forward-mode differentiation in one pass of the
  net (:meth:`ConditionalDynamics.forward_with_tangents`; any other dynamics module goes through
  ``torch.func.vmap(torch.func.jvp)``). Noise-free; works under :func:`torch.no_grad` and, with
  grad, is differentiable in the parameters. The default for :math:`D \\le 4`.
* ``"hutchinson"``: :math:`\\varepsilon^\\top (\\partial g/\\partial l)\\,\\varepsilon` with
  Rademacher or Gaussian :math:`\\varepsilon` drawn once per solve (one JVP per evaluation).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
from torch import Tensor, nn

from .dynamics import _func_tangents

__all__ = ["CNFODEFunc", "TRACE_ESTIMATORS", "NOISE_TYPES", "sample_noise"]

#: Accepted values of ``trace``.
TRACE_ESTIMATORS = ("exact", "hutchinson")
#: Accepted Hutchinson noise distributions.
NOISE_TYPES = ("rademacher", "gaussian")


def sample_noise(shape: torch.Size | tuple[int, ...], noise: str, like: Tensor) -> Tensor:
    """Hutchinson probe vectors with :math:`\\mathbb{E}[\\varepsilon\\varepsilon^\\top] = I`.

    :param shape: e.g. ``[N, D]``.
    :param noise: ``"rademacher"`` (entries :math:`\\pm 1`) or ``"gaussian"``.
    :param like: supplies dtype and device.
    """
    if noise == "rademacher":
        return torch.randint(0, 2, tuple(shape), device=like.device).to(like.dtype).mul_(2).sub_(1)
    if noise == "gaussian":
        return torch.randn(tuple(shape), dtype=like.dtype, device=like.device)
    raise ValueError(f"noise must be one of {NOISE_TYPES}, got {noise!r}.")


class CNFODEFunc(nn.Module):
    """``f(t, (l, s[, r]))`` for torchdiffeq, with trace estimation and NFE counters.

    :param dynamics: ``g(t, l, context) -> [N, D]``; if it has ``forward_with_tangents`` (as
        :class:`ConditionalDynamics` does) that is used for the Jacobian-vector products.
    :param kinetic: integrate :math:`\\lVert g\\rVert^2` as an extra state.
    :param jacobian: integrate :math:`\\lVert\\partial g/\\partial l\\rVert_F^2` as an extra state.

    State shapes: ``l`` ``[N, D]``, ``s`` ``[N]``, ``r`` ``[N, R]`` (``R`` = number of enabled
    regularisers; ``r`` absent when ``R = 0``). The context ``[N, H]``, the trace estimator and the
    Hutchinson noise ``[N, D]`` are set for one solve with :meth:`solving`.

    **NFE counters.** ``nfe_forward`` counts evaluations of this function made while a solve runs
    (every stage of every step, rejected steps included, with or without grad). ``nfe_backward``
    counts evaluations that the backward pass pays for: with backprop through the solver these are
    the recorded evaluations whose output a gradient reaches (counted by a tensor hook; each costs
    one backward pass through the net), with the adjoint method the evaluations of the adjoint
    system (made outside any forward solve). Both count since the last :meth:`reset_nfe`.
    """

    def __init__(self, dynamics: nn.Module, kinetic: bool = False, jacobian: bool = False):
        super().__init__()
        self.dynamics = dynamics
        self.kinetic = bool(kinetic)
        self.jacobian = bool(jacobian)
        self.nfe_forward = 0
        self.nfe_backward = 0
        self._context: Tensor | None = None
        self._trace = "exact"
        self._noise: Tensor | None = None
        self._in_solve = False
        self._hook_backward = True

    @property
    def num_reg_states(self) -> int:
        return int(self.kinetic) + int(self.jacobian)

    def reset_nfe(self) -> None:
        """Set both counters to 0."""
        self.nfe_forward = 0
        self.nfe_backward = 0

    @contextmanager
    def solving(
        self,
        context: Tensor | None,
        trace: str = "exact",
        noise: Tensor | None = None,
        hook_backward: bool = True,
    ):
        """Fix the context, trace estimator and noise for one solve.

        :param context: ``[N, H]`` or ``None``.
        :param trace: ``"exact"`` or ``"hutchinson"``.
        :param noise: ``[N, D]`` Hutchinson probes (required for ``"hutchinson"``).
        :param hook_backward: count backward NFE with tensor hooks (backprop through the solver);
            ``False`` for the adjoint method, whose backward evaluations are counted directly.
        """
        if trace not in TRACE_ESTIMATORS:
            raise ValueError(f"trace must be one of {TRACE_ESTIMATORS}, got {trace!r}.")
        if trace == "hutchinson" and noise is None:
            raise ValueError("the Hutchinson estimator needs noise of shape [N, D].")
        saved = (self._context, self._trace, self._noise, self._in_solve, self._hook_backward)
        self._context, self._trace, self._noise = context, trace, noise
        self._in_solve, self._hook_backward = True, hook_backward
        try:
            yield self
        finally:
            self._in_solve = False
            # keep context/trace/noise: the adjoint backward pass evaluates the function again
            self._hook_backward = saved[4]

    def _count_backward(self, grad: Tensor) -> None:
        self.nfe_backward += 1

    def trace_and_jacobian(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(g [N, D], trace [N], tangents [N, K, D])`` at time ``t`` for the current solve."""
        if self._trace == "exact":
            tangents = None
        else:
            tangents = self._noise.unsqueeze(-2)
        fwt = getattr(self.dynamics, "forward_with_tangents", None)
        if fwt is not None:
            g, u = fwt(t, x, self._context, tangents)
        else:
            g, u = _func_tangents(self.dynamics, t, x, self._context, tangents)
        if self._trace == "exact":
            tr = u.diagonal(dim1=-2, dim2=-1).sum(-1)
        else:
            tr = (u[..., 0, :] * self._noise).sum(-1)
        return g, tr, u

    def forward(self, t: Tensor, state: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        g, tr, u = self.trace_and_jacobian(t, state[0])
        out: tuple[Tensor, ...] = (g, -tr)
        if self.kinetic or self.jacobian:
            rates = []
            if self.kinetic:
                rates.append(g.pow(2).sum(-1))
            if self.jacobian:
                rates.append(u.pow(2).sum((-2, -1)))
            out = out + (torch.stack(rates, dim=-1),)
        if self._in_solve:
            self.nfe_forward += 1
            if self._hook_backward and g.requires_grad:
                g.register_hook(self._count_backward)
        else:
            self.nfe_backward += 1
        return out
