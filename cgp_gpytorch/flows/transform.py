"""The conditional continuous normalizing flow (cCNF) as an invertible transform.

.. math::

    y = l + \\int_0^{t_1} g_\\beta(l(t), t, c)\\,\\mathrm{d}t, \\qquad
    \\log\\Bigl|\\det\\frac{\\partial y}{\\partial l}\\Bigr|
    = \\int_0^{t_1} \\operatorname{Tr}\\frac{\\partial g_\\beta(l(t), t, c)}{\\partial l(t)}\\,\\mathrm{d}t

(paper, eqs. for the NGGP / CGP-Flow transformation). The inverse integrates the same ODE from
:math:`t_1` back to 0. A density pushed through the flow is

.. math::

    \\log p_Y(y \\mid c) = \\log p_L(l \\mid c) + \\log\\Bigl|\\det\\frac{\\partial l}{\\partial y}\\Bigr|,
    \\qquad (l, \\log|\\det \\partial l/\\partial y|) = \\texttt{flow.inverse}(y, c).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torchdiffeq import odeint, odeint_adjoint

from .. import settings
from ..errors import SolverError
from .dynamics import ConditionalDynamics, _check_int
from .native import native_dopri5, native_state_dopri5
from .odefunc import NOISE_TYPES, TRACE_ESTIMATORS, CNFODEFunc, sample_noise
from .regularization import RNODE, CoreColumnsNorm, CoreStateNorm
from .solvers import BUILTIN_METHODS, dopri5, rk4

__all__ = ["ConditionalODEFlow", "ADAPTIVE_METHODS", "FIXED_STEP_METHODS", "INTEGRATORS"]

#: Adaptive-step torchdiffeq solvers (error-controlled by ``rtol``/``atol``).
ADAPTIVE_METHODS = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")
#: Who integrates: ``"auto"`` (the built-in end-point integrators of :mod:`.solvers` for dopri5 and
#: rk4 without the adjoint, torchdiffeq otherwise) or ``"torchdiffeq"`` (always torchdiffeq).
INTEGRATORS = ("auto", "torchdiffeq")
#: Fixed-step torchdiffeq solvers (need ``step_size``; allowed only with RNODE).
FIXED_STEP_METHODS = (
    "rk4",
    "euler",
    "midpoint",
    "heun2",
    "heun3",
    "explicit_adams",
    "implicit_adams",
)

_ADVICE = (
    "To fix it: loosen the tolerances (rtol/atol, or cgp_gpytorch.settings.ode_tolerance), raise "
    "max_num_steps, lower the learning rate (the dynamics may have become stiff), or add RNODE "
    "regularisation (regularization=RNODE(kinetic=0.1, jacobian=0.1))."
)


def _check_positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a positive float, got {type(value).__name__}.")
    value = float(value)
    if not (value > 0.0) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite float > 0, got {value}.")
    return value


class ConditionalODEFlow(nn.Module):
    """Invertible conditional CNF :math:`l \\mapsto y` with its log-determinant.

    :param dim: data dim :math:`D \\ge 1`.
    :param context_dim: condition dim :math:`H \\ge 0` (0: unconditional; ``context`` may be None).
    :param hidden_dims: hidden widths of :class:`ConditionalDynamics` (paper: ``(256, 256, 256)``).
    :param activation: activation name or ``nn.Module`` (paper: SiLU).
    :param t1: integration end time :math:`t_1 > 0`.
    :param method: torchdiffeq solver; adaptive (:data:`ADAPTIVE_METHODS`, default ``"dopri5"``)
        or fixed-step (:data:`FIXED_STEP_METHODS`, only with ``regularization`` and ``step_size``:
        unregularised, a fixed-step flow learns dynamics that exploit the coarse steps and stop
        being the ODE the density formula assumes).
    :param rtol: relative tolerance of adaptive solvers (paper: 1e-5).
    :param atol: absolute tolerance of adaptive solvers (paper: 1e-5).
    :param trace: ``"auto"`` (exact for :math:`D \\le 4`, Hutchinson above), ``"exact"`` or
        ``"hutchinson"``; :class:`cgp_gpytorch.settings.trace_estimator` overrides it. The exact
        trace carries D tangent columns through the net, Hutchinson's one probe (noise-free
        against unbiased): for a wide net at D = 4 Hutchinson's training solve is ≈ 1.9× faster
        (2 × 180, ``python -m tasks.benchmarks.flows_bench --only 5``), for a small one the
        two cost the same (3 × 8 at D = 2: per-operation overhead dominates).
    :param adjoint: use ``torchdiffeq.odeint_adjoint`` (constant memory; measured 1.5-2.8x slower
        here, hence off) instead of backprop through the solver.
    :param regularization: ``None`` or an :class:`RNODE`.
    :param max_num_steps: step limit of adaptive solvers; exceeding it raises
        :class:`~cgp_gpytorch.errors.SolverError`.
    :param step_size: step of fixed-step solvers.
    :param noise: Hutchinson noise, ``"rademacher"`` or ``"gaussian"``.
    :param dynamics: a custom ``nn.Module`` ``g(t, l, context) -> [N, D]`` replacing
        :class:`ConditionalDynamics` (then ``hidden_dims``/``activation`` are unused).
    :param integrator: ``"auto"`` solves ``dopri5``/``rk4`` (backprop mode) with the lean
        end-point integrators of :mod:`cgp_gpytorch.flows.solvers` — the same method and step-size
        controller as torchdiffeq, without its interpolation and tuple bookkeeping (measured here:
        the same NFE, about 1.1x faster per training solve and 2-3x per one-state sample; it also
        never steps past the end time, which torchdiffeq sometimes does by several units) — and
        everything else with torchdiffeq; ``"torchdiffeq"`` always uses torchdiffeq.

    Attributes: ``dynamics``, ``odefunc`` (:class:`CNFODEFunc`), ``nfe_forward``,
    ``nfe_backward`` (see :class:`CNFODEFunc` for what they count).
    """

    def __init__(
        self,
        dim: int,
        context_dim: int,
        hidden_dims: Sequence[int] = (256, 256, 256),
        activation: str | nn.Module = "silu",
        t1: float = 1.0,
        method: str = "dopri5",
        rtol: float = 1e-5,
        atol: float = 1e-5,
        trace: str = "auto",
        adjoint: bool = False,
        regularization: RNODE | None = None,
        max_num_steps: int = 10_000,
        step_size: float | None = None,
        noise: str = "rademacher",
        dynamics: nn.Module | None = None,
        integrator: str = "auto",
    ):
        super().__init__()
        self.dim = _check_int(dim, "dim", 1)
        self.context_dim = _check_int(context_dim, "context_dim", 0)
        self.t1 = _check_positive(t1, "t1")
        self.rtol = _check_positive(rtol, "rtol")
        self.atol = _check_positive(atol, "atol")
        self.max_num_steps = _check_int(max_num_steps, "max_num_steps", 1)
        if not isinstance(method, str) or method not in ADAPTIVE_METHODS + FIXED_STEP_METHODS:
            raise ValueError(
                f"method={method!r} is not supported; expected an adaptive solver "
                f"{ADAPTIVE_METHODS} or, with RNODE regularisation, a fixed-step solver "
                f"{FIXED_STEP_METHODS}."
            )
        if regularization is not None and not isinstance(regularization, RNODE):
            raise TypeError(
                "regularization must be None or an RNODE(kinetic=..., jacobian=...), got "
                f"{type(regularization).__name__}."
            )
        if method in FIXED_STEP_METHODS:
            if regularization is None:
                raise ValueError(
                    f"method={method!r} is a fixed-step solver and is only allowed together with "
                    "regularization=RNODE(...): without it the flow learns dynamics that exploit "
                    "the coarse steps (the discrete map stops matching the ODE the log-density "
                    "assumes). Use an adaptive method such as 'dopri5', or add RNODE."
                )
            if step_size is None:
                raise ValueError(f"method={method!r} needs step_size (e.g. step_size=0.25).")
        if step_size is not None:
            step_size = _check_positive(step_size, "step_size")
        self.method = method
        self.step_size = step_size
        if trace not in ("auto",) + TRACE_ESTIMATORS:
            raise ValueError(f"trace must be 'auto', 'exact' or 'hutchinson', got {trace!r}.")
        self.trace = trace
        if noise not in NOISE_TYPES:
            raise ValueError(f"noise must be one of {NOISE_TYPES}, got {noise!r}.")
        self.noise = noise
        self.adjoint = bool(adjoint)
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}.")
        self.integrator = integrator
        self.regularization = regularization
        if dynamics is None:
            dynamics = ConditionalDynamics(dim, context_dim, hidden_dims, activation)
        elif not isinstance(dynamics, nn.Module):
            raise TypeError(
                f"dynamics must be an nn.Module g(t, l, context), got {type(dynamics).__name__}."
            )
        terms = regularization.terms if regularization is not None else ()
        self.odefunc = CNFODEFunc(
            dynamics, kinetic="kinetic" in terms, jacobian="jacobian" in terms
        )
        self._last_reg: Tensor | None = None

    def __getstate__(self):
        # the last RNODE integral may carry an autograd graph: never copy or pickle it
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__
        state = dict(state)
        state["_last_reg"] = None
        return state

    # ------------------------------------------------------------------ counters and settings
    @property
    def dynamics(self) -> nn.Module:
        """The dynamics net :math:`g_\\beta`."""
        return self.odefunc.dynamics

    @property
    def nfe_forward(self) -> int:
        """Function evaluations made by forward solves since :meth:`reset_nfe`."""
        return self.odefunc.nfe_forward

    @property
    def nfe_backward(self) -> int:
        """Function evaluations paid for by backward passes since :meth:`reset_nfe`."""
        return self.odefunc.nfe_backward

    def reset_nfe(self) -> None:
        """Set ``nfe_forward`` and ``nfe_backward`` to 0."""
        self.odefunc.reset_nfe()

    def trace_estimator(self) -> str:
        """The estimator the next solve uses (``"exact"``/``"hutchinson"``), settings included."""
        override = settings.trace_estimator.value()
        if override is not None:
            if override not in TRACE_ESTIMATORS:
                raise ValueError(
                    f"settings.trace_estimator must be 'exact' or 'hutchinson', got {override!r}."
                )
            return override
        if self.trace == "auto":
            return "exact" if self.dim <= 4 else "hutchinson"
        return self.trace

    def tolerances(
        self, rtol: float | None = None, atol: float | None = None
    ) -> tuple[float, float]:
        """``(rtol, atol)`` of the next solve: call arguments, else settings, else the flow's."""
        s_rtol, s_atol = settings.current_ode_tolerance() or (None, None)
        rtol = rtol if rtol is not None else (s_rtol if s_rtol is not None else self.rtol)
        atol = atol if atol is not None else (s_atol if s_atol is not None else self.atol)
        return _check_positive(rtol, "rtol"), _check_positive(atol, "atol")

    def regularization_loss(self) -> Tensor:
        """The weighted RNODE integral :math:`\\mathcal{R}` of the last solve (a scalar).

        0 when ``regularization`` is None or nothing has been solved yet. Add it to the loss
        after the solve whose trajectories it should straighten.
        """
        if self._last_reg is None:
            p = next(self.parameters(), None)
            if p is None:
                return torch.zeros(())
            return torch.zeros((), dtype=p.dtype, device=p.device)
        return self._last_reg

    # ------------------------------------------------------------------ public transforms
    def forward(
        self,
        l: Tensor,  # noqa: E741
        context: Tensor | None = None,
        *,
        rtol: float | None = None,
        atol: float | None = None,
        logdet: bool = True,
    ) -> tuple[Tensor, Tensor | None]:
        """Push latents through the flow.

        :param l: ``[..., D]``.
        :param context: ``[..., H]``, leading dims broadcastable with those of ``l``.
        :param rtol: per-call relative tolerance (overrides settings and the flow's).
        :param atol: per-call absolute tolerance.
        :param logdet: ``False`` integrates the state alone (no trace: about half the cost per
            evaluation, for sampling) and returns ``None`` for the log-determinant.
        :returns: ``y`` ``[B..., D]`` and ``logdet`` ``[B...]`` :math:`= \\log|\\det\\partial y/
            \\partial l|`, with ``B...`` the broadcast leading shape. All points are solved in one
            batched solve.
        :raises SolverError: the solver failed (any ``AssertionError``/``RuntimeError`` from
            torchdiffeq or the dynamics, chained as ``__cause__``) or produced NaN/Inf. Failures
            of an adjoint backward pass surface from ``loss.backward()`` unwrapped.
        """
        if not logdet:
            xf, cf, batch = self._check_inputs(l, context, "l")
            return self._solve_state(xf, cf, rtol=rtol, atol=atol).reshape(*batch, self.dim), None
        return self._transform(l, context, reverse=False, rtol=rtol, atol=atol, name="l")

    def inverse(
        self,
        y: Tensor,
        context: Tensor | None = None,
        *,
        rtol: float | None = None,
        atol: float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Pull data back to latents (integrates from :math:`t_1` to 0).

        :param y: ``[..., D]``.
        :param context: ``[..., H]``, broadcastable with ``y``'s leading dims.
        :returns: ``l`` ``[B..., D]`` and ``logdet_inv`` ``[B...]``
            :math:`= \\log|\\det\\partial l/\\partial y|`, so that
            :math:`\\log p_Y(y) = \\log p_L(l) + \\texttt{logdet\\_inv}`.
        """
        return self._transform(y, context, reverse=True, rtol=rtol, atol=atol, name="y")

    @torch.no_grad()
    def validate_with_adaptive(
        self,
        l: Tensor,  # noqa: E741
        context: Tensor | None = None,
        *,
        method: str = "dopri5",
        rtol: float = 1e-7,
        atol: float = 1e-7,
    ) -> dict[str, float]:
        """Compare this flow's solver with an accurate adaptive solve of the same dynamics.

        Meant for flows trained with a fixed-step method: if the gaps are not small the learned
        dynamics rely on the discretisation and the log-densities are not trustworthy.

        :returns: ``{"state_error": max |y - y_ref|, "logdet_error": max |logdet - logdet_ref|}``.
        """
        if method not in ADAPTIVE_METHODS:
            raise ValueError(
                f"method must be an adaptive solver {ADAPTIVE_METHODS}, got {method!r}."
            )
        saved = (self.method, self.step_size, self._last_reg)
        try:
            y, ld = self.forward(l, context)
            self.method, self.step_size = method, None
            y_ref, ld_ref = self.forward(l, context, rtol=rtol, atol=atol)
        finally:
            self.method, self.step_size, self._last_reg = saved
        return {
            "state_error": float((y - y_ref).abs().max()) if y.numel() else 0.0,
            "logdet_error": float((ld - ld_ref).abs().max()) if ld.numel() else 0.0,
        }

    # ------------------------------------------------------------------ internals
    def _check_inputs(
        self, x: Tensor, context: Tensor | None, name: str
    ) -> tuple[Tensor, Tensor | None, torch.Size]:
        if not isinstance(x, Tensor):
            raise TypeError(
                f"{name} must be a torch.Tensor of shape [..., {self.dim}], got {type(x).__name__}."
            )
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}.")
        if x.dim() < 1 or x.shape[-1] != self.dim:
            raise ValueError(
                f"{name} must have shape [..., {self.dim}] (last dim = the flow's dim), got "
                f"{tuple(x.shape)}."
            )
        p = next(self.parameters(), None)
        if p is not None and p.dtype != x.dtype:
            raise TypeError(
                f"{name} has dtype {x.dtype} but the flow's parameters are {p.dtype}; convert one "
                f"of them (e.g. flow.to({x.dtype}))."
            )
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or Inf.")
        if context is None:
            if self.context_dim > 0:
                raise ValueError(
                    f"context is required: the flow was built with context_dim={self.context_dim}; "
                    f"pass a tensor of shape [..., {self.context_dim}]."
                )
            batch = x.shape[:-1]
            return x.reshape(-1, self.dim), None, batch
        if not isinstance(context, Tensor):
            raise TypeError(
                f"context must be a torch.Tensor or None, got {type(context).__name__}."
            )
        if context.dim() < 1 or context.shape[-1] != self.context_dim:
            raise ValueError(
                f"context must have shape [..., {self.context_dim}] (last dim = context_dim), got "
                f"{tuple(context.shape)}."
            )
        if context.dtype != x.dtype:
            raise TypeError(
                f"context has dtype {context.dtype} but {name} has {x.dtype}; use one dtype."
            )
        if context.device != x.device:
            raise ValueError(f"context is on {context.device} but {name} is on {x.device}.")
        if not torch.isfinite(context).all():
            raise ValueError("context contains NaN or Inf.")
        try:
            batch = torch.broadcast_shapes(x.shape[:-1], context.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"the leading dims of {name} {tuple(x.shape[:-1])} and context "
                f"{tuple(context.shape[:-1])} do not broadcast."
            ) from err
        xf = x.expand(*batch, self.dim).reshape(-1, self.dim)
        cf = context.expand(*batch, self.context_dim).reshape(-1, self.context_dim)
        return xf, cf, batch

    def _transform(self, x, context, *, reverse: bool, rtol, atol, name: str):
        xf, cf, batch = self._check_inputs(x, context, name)
        z, logdet, reg = self._solve(xf, cf, reverse=reverse, rtol=rtol, atol=atol)
        if self.regularization is not None:
            self._last_reg = self.regularization.loss(reg)
        return z.reshape(*batch, self.dim), logdet.reshape(batch)

    def _uses_builtin(self) -> bool:
        """Whether the next solve runs on the built-in integrators (see ``integrator``)."""
        return (
            self.integrator == "auto"
            and self.method in BUILTIN_METHODS
            and not (self.adjoint and torch.is_grad_enabled())
        )

    def _integrate_flat(self, f, y0: Tensor, t0: float, t1: float, rtol: float, atol: float,
                        norm=None) -> Tensor:
        """End point of ``dy/dt = f(t, y)`` by the built-in integrator of ``self.method``
        (``norm``: dopri5's error norm, default the RMS over the whole state)."""
        if self.method == "dopri5":
            extra = {} if norm is None else {"norm": norm}
            return dopri5(f, y0, t0, t1, rtol=rtol, atol=atol, max_num_steps=self.max_num_steps,
                          **extra)
        return rk4(f, y0, t0, t1, step_size=self.step_size)

    def _failure(self, err: Exception, direction: str, rtol: float, atol: float) -> SolverError:
        hint = ""
        if "underflow" in str(err):
            hint = " (the step size collapses when the dynamics become stiff or return NaN/Inf)"
        return SolverError(
            f"The ODE solve of the flow failed ({direction}, method={self.method!r}, "
            f"rtol={rtol:g}, atol={atol:g}, max_num_steps={self.max_num_steps}): {err}{hint}. "
            f"{_ADVICE}"
        )

    def _solve(
        self, x: Tensor, context: Tensor | None, *, reverse: bool, rtol=None, atol=None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """One batched solve of ``x`` ``[N, D]``; returns ``(z [N, D], logdet [N], reg [N, R])``."""
        rtol, atol = self.tolerances(rtol, atol)
        n, d = x.shape
        func = self.odefunc
        num_reg = func.num_reg_states
        if n == 0:
            reg = x.new_zeros(0, num_reg) if num_reg else None
            return x.clone(), x.new_zeros(0), reg
        trace = self.trace_estimator()
        noise = sample_noise(x.shape, self.noise, x) if trace == "hutchinson" else None
        t0, t1 = (self.t1, 0.0) if reverse else (0.0, self.t1)
        direction = "inverse" if reverse else "forward"
        try:
            with func.solving(
                context, trace=trace, noise=noise, hook_backward=not self.adjoint
            ) as f:
                if self._uses_builtin():
                    y0 = torch.cat([x, x.new_zeros(n, 1 + num_reg)], dim=-1)
                    y1 = None
                    if self.method == "dopri5":  # the whole solve in C++, where it applies
                        y1 = native_dopri5(f, y0, t0, t1, rtol=rtol, atol=atol,
                                           max_num_steps=self.max_num_steps)
                    if y1 is None:
                        y1 = self._integrate_flat(f.flat, y0, t0, t1, rtol, atol,
                                                  CoreColumnsNorm(d))
                    z, s1, r1 = y1[:, :d], y1[:, d], (y1[:, d + 1:] if num_reg else None)
                else:
                    z, s1, r1 = self._solve_torchdiffeq(f, x, t0, t1, rtol, atol, num_reg)
        except (AssertionError, RuntimeError) as err:
            raise self._failure(err, direction, rtol, atol) from err
        logdet = -s1
        if not (torch.isfinite(z).all() and torch.isfinite(logdet).all()):
            raise SolverError(
                f"The ODE solve of the flow returned NaN or Inf ({direction}, "
                f"method={self.method!r}, rtol={rtol:g}, atol={atol:g}). {_ADVICE}"
            )
        reg = None
        if num_reg:
            reg = -r1 if reverse else r1  # integrated over a decreasing time span when reversed
        return z, logdet, reg

    def _solve_torchdiffeq(self, f, x: Tensor, t0: float, t1: float, rtol: float, atol: float,
                           num_reg: int) -> tuple[Tensor, Tensor, Tensor | None]:
        """The same solve on torchdiffeq (tuple state); returns the end ``(l, s, r)``."""
        n = x.shape[0]
        state0: tuple[Tensor, ...] = (x, x.new_zeros(n))
        if num_reg:
            state0 = state0 + (x.new_zeros(n, num_reg),)
        t = torch.tensor([t0, t1], dtype=x.dtype, device=x.device)
        if self.method in ADAPTIVE_METHODS:
            options = {"max_num_steps": self.max_num_steps, "norm": CoreStateNorm(2)}
            adjoint_options = {"max_num_steps": self.max_num_steps, "norm": "seminorm"}
        else:
            options = {"step_size": self.step_size}
            adjoint_options = dict(options)
        if self.adjoint and torch.is_grad_enabled():
            func = self.odefunc
            params = tuple(p for p in func.parameters() if p.requires_grad)
            if f.context is not None and f.context.requires_grad:
                params = params + (f.context,)
            sol = odeint_adjoint(f, state0, t, rtol=rtol, atol=atol, method=self.method,
                                 options=options, adjoint_options=adjoint_options,
                                 adjoint_params=params)
        else:
            sol = odeint(f, state0, t, rtol=rtol, atol=atol, method=self.method, options=options)
        return sol[0][-1], sol[1][-1], (sol[2][-1] if num_reg else None)

    def _solve_state(self, x: Tensor, context: Tensor | None, *, rtol=None, atol=None) -> Tensor:
        """Forward solve of the state alone, dl/dt = g (no trace, no regularisers)."""
        rtol, atol = self.tolerances(rtol, atol)
        if x.shape[0] == 0:
            return x.clone()
        dynamics = self.dynamics
        # bound once for the solve: no module calls per evaluation (not for the adjoint, which
        # differentiates each evaluation afresh)
        bound = dynamics.bind(context) if isinstance(dynamics, ConditionalDynamics) and not (
            self.adjoint and torch.is_grad_enabled()) else None

        def func(t, state):
            self.odefunc.nfe_forward += 1
            if bound is not None:
                return bound(t, state)
            if not isinstance(t, Tensor):
                t = torch.as_tensor(t, dtype=state.dtype, device=state.device)
            return dynamics(t, state, context)

        try:
            native = None
            if bound is not None and self.method == "dopri5" and self._uses_builtin():
                # the whole solve in C++, where it applies (small nets, no gradient)
                native = native_state_dopri5(bound, x, 0.0, self.t1, rtol=rtol, atol=atol,
                                             max_num_steps=self.max_num_steps)
            if native is not None:
                z, nfe = native
                self.odefunc.nfe_forward += nfe
            elif self._uses_builtin():
                z = self._integrate_flat(func, x, 0.0, self.t1, rtol, atol)
            else:
                t = torch.tensor([0.0, self.t1], dtype=x.dtype, device=x.device)
                options = ({"max_num_steps": self.max_num_steps}
                           if self.method in ADAPTIVE_METHODS else {"step_size": self.step_size})
                z = odeint(func, x, t, rtol=rtol, atol=atol, method=self.method,
                           options=options)[-1]
        except (AssertionError, RuntimeError) as err:
            raise self._failure(err, "forward", rtol, atol) from err
        if not torch.isfinite(z).all():
            raise SolverError(f"The ODE solve of the flow returned NaN or Inf (forward). {_ADVICE}")
        return z

    def extra_repr(self) -> str:
        reg = f", regularization={self.regularization}" if self.regularization is not None else ""
        return (
            f"dim={self.dim}, context_dim={self.context_dim}, t1={self.t1}, method={self.method!r}, "
            f"rtol={self.rtol:g}, atol={self.atol:g}, trace={self.trace!r}, adjoint={self.adjoint}"
            f"{reg}{'' if self.integrator == 'auto' else f', integrator={self.integrator!r}'}"
        )
