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
  Measured at D = 4, N = 100, 3x256 SiLU (``tasks/benchmarks/flows_bench.py``, CPU): 1.7x faster per
  evaluation + backward and 1.5x per solve + backward than an autograd loop over the D output
  dims; ``torch.func.vmap(jvp)`` was 0.6-0.7x (slower than the loop), hence the hand-written
  forward mode.
* ``"hutchinson"``: :math:`\\varepsilon^\\top (\\partial g/\\partial l)\\,\\varepsilon` with
  Rademacher or Gaussian :math:`\\varepsilon` drawn once per solve (one JVP per evaluation).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from .. import settings
from .dynamics import _func_tangents

__all__ = ["CNFODEFunc", "BoundODEFunc", "TRACE_ESTIMATORS", "NOISE_TYPES", "sample_noise"]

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
    """The augmented dynamics ``(t, (l, s[, r])) -> (dl/dt, ds/dt[, dr/dt])``, with NFE counters.

    :param dynamics: ``g(t, l, context) -> [N, D]``; if it has ``forward_with_tangents`` (as
        :class:`ConditionalDynamics` does) that is used for the Jacobian-vector products, else
        ``torch.func.vmap(torch.func.jvp)``.
    :param kinetic: integrate :math:`\\lVert g\\rVert^2` as an extra state.
    :param jacobian: integrate :math:`\\lVert\\partial g/\\partial l\\rVert_F^2` as an extra state.

    State shapes: ``l`` ``[N, D]``, ``s`` ``[N]``, ``r`` ``[N, R]`` (``R`` = number of enabled
    regularisers; ``r`` absent when ``R = 0``); context ``[N, H]``; Hutchinson noise ``[N, D]``.

    A solve does not call this module directly: :meth:`solving` returns a function bound to that
    solve's context, estimator and noise (so a later solve cannot change what an adjoint backward
    pass of an earlier one evaluates), and that function does the counting.

    **NFE counters.** ``nfe_forward`` counts evaluations made while a solve runs (every stage of
    every step, rejected steps included, with or without grad). ``nfe_backward`` counts the
    evaluations the backward pass pays for: with backprop through the solver, the recorded
    evaluations whose output a gradient reaches (counted by a tensor hook; each costs one backward
    pass through the net, no re-evaluation); with the adjoint method, the evaluations of the
    adjoint system. Both count since the last :meth:`reset_nfe`.
    """

    def __init__(self, dynamics: nn.Module, kinetic: bool = False, jacobian: bool = False):
        super().__init__()
        self.dynamics = dynamics
        self.kinetic = bool(kinetic)
        self.jacobian = bool(jacobian)
        self.nfe_forward = 0
        self.nfe_backward = 0

    @property
    def num_reg_states(self) -> int:
        """How many regulariser states the ODE carries (0, 1 or 2)."""
        return int(self.kinetic) + int(self.jacobian)

    def reset_nfe(self) -> None:
        """Set both counters to 0."""
        self.nfe_forward = 0
        self.nfe_backward = 0

    def trace_and_jacobian(
        self,
        t: Tensor | float,
        x: Tensor,
        context: Tensor | None,
        trace: str = "exact",
        noise: Tensor | None = None,
        bound=None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The dynamics, the trace (estimate) and the Jacobian-vector products.

        :param t: scalar time. :param x: ``[N, D]``. :param context: ``[N, H]`` or None.
        :param trace: ``"exact"`` or ``"hutchinson"``.
        :param noise: ``[N, D]`` probes for ``"hutchinson"``.
        :param bound: the dynamics already bound to ``context``
            (:meth:`ConditionalDynamics.bind`), used instead of the module when given.
        :returns: ``g [N, D]``; ``trace [N]`` (:math:`\\operatorname{Tr} J` or
            :math:`\\varepsilon^\\top J \\varepsilon`); ``u [N, K, D]``, the columns :math:`J e_k`
            (``K = D``) or :math:`J\\varepsilon` (``K = 1``).
        """
        tangents = None if trace == "exact" else noise.unsqueeze(-2)
        if bound is not None:
            g, u = bound.with_tangents(t, x, tangents)
        elif (fwt := getattr(self.dynamics, "forward_with_tangents", None)) is not None:
            g, u = fwt(t, x, context, tangents)
        else:
            g, u = _func_tangents(self.dynamics, t, x, context, tangents)
        if trace == "exact":
            tr = u.diagonal(dim1=-2, dim2=-1).sum(-1)
        else:
            tr = (u[..., 0, :] * noise).sum(-1)
        return g, tr, u

    def forward(
        self,
        t: Tensor,
        state: tuple[Tensor, ...],
        context: Tensor | None = None,
        trace: str = "exact",
        noise: Tensor | None = None,
    ) -> tuple[Tensor, ...]:
        """``(g, -trace[, rates])`` for ``state = (l, s[, r])``; not counted (see :meth:`solving`)."""
        g, tr, u = self.trace_and_jacobian(t, state[0], context, trace, noise)
        out: tuple[Tensor, ...] = (g, -tr)
        if self.kinetic or self.jacobian:
            rates = []
            if self.kinetic:
                rates.append(g.pow(2).sum(-1))
            if self.jacobian:
                rates.append(u.pow(2).sum((-2, -1)))
            out = out + (torch.stack(rates, dim=-1),)
        return out

    @contextmanager
    def solving(
        self,
        context: Tensor | None,
        trace: str = "exact",
        noise: Tensor | None = None,
        hook_backward: bool = True,
    ) -> Iterator[BoundODEFunc]:
        """A counted function ``f(t, state)`` for one solve (pass it to ``odeint``).

        :param context: ``[N, H]`` or ``None``.
        :param trace: ``"exact"`` or ``"hutchinson"``.
        :param noise: ``[N, D]`` Hutchinson probes (required for ``"hutchinson"``), fixed for the
            whole solve (and its adjoint backward pass).
        :param hook_backward: count backward NFE with tensor hooks (backprop through the solver);
            pass ``False`` for the adjoint method, whose backward evaluations call ``f`` again and
            are counted there.

        Inside the block, calls count as forward NFE; after it (the adjoint backward pass) they
        count as backward NFE.
        """
        if trace not in TRACE_ESTIMATORS:
            raise ValueError(f"trace must be one of {TRACE_ESTIMATORS}, got {trace!r}.")
        if trace == "hutchinson" and noise is None:
            raise ValueError("the Hutchinson estimator needs noise of shape [N, D].")
        bound = BoundODEFunc(self, context, trace, noise, hook_backward)
        try:
            yield bound
        finally:
            bound.in_solve = False


class BoundODEFunc:
    """:class:`CNFODEFunc` bound to one solve's context, estimator and noise; counts its calls.

    With backprop through the solver, dynamics that offer ``bind`` with an analytic activation
    (as :class:`ConditionalDynamics` does) are bound to the context once for the solve, so each
    evaluation skips the condition's share of the net, and each evaluation is one autograd node
    (:func:`~cgp_gpytorch.flows.fused.augmented_dynamics`; off with
    ``cg.settings.fused_dynamics(False)``). The adjoint method evaluates the module afresh each
    time instead: its backward pass differentiates every evaluation on its own, after the
    forward solve ran without a graph.
    """

    def __init__(self, func: CNFODEFunc, context, trace: str, noise, hook_backward: bool):
        self.func = func
        self.context = context
        self.trace = trace
        self.noise = noise
        self.hook_backward = hook_backward
        self.in_solve = True
        bind = getattr(func.dynamics, "bind", None)
        analytic = getattr(func.dynamics, "has_analytic_tangents", False)
        fuse = hook_backward and analytic and bind is not None and settings.fused_dynamics.value()
        self.bound = bind(context) if fuse else None

    def _count_backward(self, grad: Tensor) -> None:
        self.func.nfe_backward += 1

    def _count(self, out: Tensor) -> None:
        """Count one evaluation whose (first) output is ``out``."""
        if self.in_solve:
            self.func.nfe_forward += 1
            if self.hook_backward and out.requires_grad:
                out.register_hook(self._count_backward)
        else:
            self.func.nfe_backward += 1

    def _fused(self, t: Tensor | float, l: Tensor) -> Tensor:  # noqa: E741
        """The flat augmented derivative ``[N, D + 1 + R]`` by the bound dynamics, as one
        autograd node (:func:`~cgp_gpytorch.flows.fused.augmented_dynamics`); counted."""
        noise = self.noise if self.trace == "hutchinson" else None
        out = self.bound.augmented(t, l, noise, self.func.kinetic, self.func.jacobian)
        self._count(out)
        return out

    def trace_and_jacobian(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`CNFODEFunc.trace_and_jacobian` with this solve's settings (not counted)."""
        return self.func.trace_and_jacobian(t, x, self.context, self.trace, self.noise, self.bound)

    def flat(self, t: float, y: Tensor) -> Tensor:
        """The augmented dynamics on a flat state ``y = [l, s, r]`` ``[N, D + 1 + R]`` (the form
        the built-in integrators of :mod:`cgp_gpytorch.flows.solvers` use); counted like
        :meth:`__call__`."""
        dim = y.shape[-1] - 1 - self.func.num_reg_states
        if self.bound is not None:
            return self._fused(t, y[..., :dim])
        t = torch.as_tensor(t, dtype=y.dtype, device=y.device)  # a user's module may expect one
        out = self(t, (y[..., :dim],))
        return torch.cat([out[0], out[1].unsqueeze(-1), *out[2:]], dim=-1)

    def __call__(self, t: Tensor, state: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        # torchdiffeq's time carries the gradient of its step sizes, which flows into the stage
        # combinations too; the fused node takes a plain time, so cut neither path alone
        if self.bound is not None and not (isinstance(t, Tensor) and t.requires_grad):
            dim = state[0].shape[-1]
            out = self._fused(t, state[0])
            rates = (out[..., dim + 1:],) if self.func.num_reg_states else ()
            return (out[..., :dim], out[..., dim]) + rates
        out = self.func(t, state, self.context, self.trace, self.noise)
        self._count(out[0])
        return out
