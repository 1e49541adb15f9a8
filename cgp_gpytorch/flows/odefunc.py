"""The solve of the cCNF: the augmented ODE, its evaluation as one autograd node, and dopri5.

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
The trace is exact (all :math:`D` Jacobian columns carried forward through the net,
:meth:`~cgp_gpytorch.flows.ConditionalDynamics.forward_with_tangents`) or Hutchinson's
:math:`\\varepsilon^\\top (\\partial g/\\partial l)\\,\\varepsilon` with one probe per solve.

**One evaluation, one autograd node.** :class:`_AugmentedDynamics` computes the flat derivative
``[N, D + 1 + R]`` without recording and differentiates it by hand (an evaluation without
gradients is the same computation outside the node). Layer :math:`k` (``w`` =
:math:`W_k^\\top`; gate and shift split into constant and time parts, see
:meth:`~cgp_gpytorch.flows.ConcatSquashLinear.condition_terms`):

.. math::

    a_k = h_{k-1} W_k^\\top + b_k,\\quad s_k = \\mathrm{sigmoid}(G_c c + g + t G_t),\\quad
    z_k = a_k s_k + B_c c + t B_t,

    h_k = \\sigma(z_k),\\ m_k = s_k\\,\\sigma'(z_k)\\ (k < K);\\qquad
    h_K = z_K,\\ m_K = s_K;\\qquad
    u_k = (u_{k-1} W_k^\\top) \\odot m_k,

with :math:`u_0 = I` (exact trace) or :math:`\\varepsilon` (Hutchinson). Backward (bars are
adjoints): :math:`\\bar v_k = \\bar u_k \\odot m_k`, :math:`\\bar m_k = \\sum \\bar u_k \\odot
(u_{k-1} W_k^\\top)`, :math:`\\bar u_{k-1} = \\bar v_k W_k`; :math:`\\bar z_k = \\bar h_k
\\sigma'(z_k) + \\bar m_k s_k \\sigma''(z_k)`, :math:`\\bar s_k = \\bar z_k a_k + \\bar m_k
\\sigma'(z_k)`, :math:`\\bar a_k = \\bar z_k s_k`, :math:`\\bar h_{k-1} = \\bar a_k W_k`, and the
parameters' adjoints are the matching sums over the points.

**The integrator** is Dormand–Prince 5(4) (Shampine's error estimator, first-same-as-last, local
extrapolation, Hairer's initial step; the controller :math:`h \\leftarrow h\\,\\min(10,
\\max(0.9\\,\\epsilon^{-1/5}, f))` with :math:`f = 0.2` after a rejection and 1 after an
acceptance), with

.. math::

    \\epsilon = \\max\\bigl(\\mathrm{rms}(e_l / \\tau_l),\\ \\mathrm{rms}(e_s / \\tau_s)\\bigr),
    \\qquad \\tau = \\mathrm{atol} + \\mathrm{rtol}\\max(|y_0|, |y_1|),

so the RNODE states stay out of the error control (else the solver spends steps resolving the
regulariser itself). It returns the end point only and lands on :math:`t_1`. Step sizes are
chosen under ``no_grad``, so backprop runs through the accepted steps (discretise-then-optimise).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from .. import native, settings
from .dynamics import BoundDynamics

__all__ = ["CNFODEFunc", "TRACE_ESTIMATORS", "NOISE_TYPES", "sample_noise", "dopri5"]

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
    """The augmented ODE of a :class:`~cgp_gpytorch.flows.ConditionalDynamics` net, its solves
    and their NFE counters.

    :param dynamics: the net :math:`g_\\beta`.
    :param kinetic: integrate :math:`\\lVert g\\rVert^2` as an extra state.
    :param jacobian: integrate :math:`\\lVert\\partial g/\\partial l\\rVert_F^2` as an extra state
        (exact with the exact trace, :math:`\\lVert J\\varepsilon\\rVert^2` with Hutchinson's).

    **NFE counters.** ``nfe_forward`` counts the evaluations of solves (every stage of every
    step, rejected steps included, with or without grad); ``nfe_backward`` the evaluations whose
    backward pass ran (each one pass back through the net, no re-evaluation). Both count since
    the last :meth:`reset_nfe`.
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

    def trace_and_jacobian(self, t: Tensor | float, x: Tensor, context: Tensor | None,
                           trace: str = "exact",
                           noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """The dynamics, the trace (estimate) and the Jacobian-vector products, differentiable
        by autograd (the reference the solves' hand-written backward pass is tested against).

        :param x: ``[N, D]``. :param context: ``[N, H]`` or None.
        :param noise: ``[N, D]`` probes for ``trace="hutchinson"``.
        :returns: ``g [N, D]``; ``trace [N]`` (:math:`\\operatorname{Tr} J` or
            :math:`\\varepsilon^\\top J \\varepsilon`); ``u [N, K, D]``, the columns :math:`J e_k`
            (``K = D``) or :math:`J\\varepsilon` (``K = 1``).
        """
        self._check_trace(trace, noise)
        tangents = None if trace == "exact" else noise.unsqueeze(-2)
        g, u = self.dynamics.forward_with_tangents(t, x, context, tangents)
        tr = u.diagonal(dim1=-2, dim2=-1).sum(-1) if trace == "exact" else (u[..., 0, :] * noise).sum(-1)
        return g, tr, u

    def forward(self, t: float, x: Tensor, context: Tensor | None = None, trace: str = "exact",
                noise: Tensor | None = None) -> Tensor:
        """The flat augmented derivative ``[N, D + 1 + R]`` :math:`= [g,\\ -\\operatorname{tr},
        \\ \\lVert g\\rVert^2,\\ \\lVert u\\rVert_F^2]` at ``x`` ``[N, D]`` (the regulariser
        columns as enabled), as one autograd node; not counted. First-order only: a second
        derivative through it raises."""
        self._check_trace(trace, noise)
        bound = self.dynamics.bind(context)
        return _AugmentedDynamics.apply(self, bound, float(t), x,
                                        noise if trace == "hutchinson" else None,
                                        bound.flat(), bound.cond)

    @staticmethod
    def _check_trace(trace: str, noise: Tensor | None) -> None:
        if trace not in TRACE_ESTIMATORS:
            raise ValueError(f"trace must be one of {TRACE_ESTIMATORS}, got {trace!r}.")
        if trace == "hutchinson" and noise is None:
            raise ValueError("the Hutchinson estimator needs noise of shape [N, D].")

    # ------------------------------------------------------------------ solves
    def solve(self, x: Tensor, context: Tensor | None, t0: float, t1: float, *, trace: str,
              noise: Tensor | None, rtol: float, atol: float,
              max_num_steps: int) -> tuple[Tensor, Tensor, Tensor | None]:
        """One batched solve of the augmented ODE from ``x`` ``[N, D]`` at ``t0`` to ``t1``.

        :returns: the end ``(l [N, D], s [N], r [N, R] or None)``.
        :raises RuntimeError: from :func:`dopri5`.

        Under ``cg.settings.native_solver(True)`` a solve that qualifies runs whole in the
        optional C++ extension (:mod:`cgp_gpytorch.native`), with the same steps and results.
        """
        self._check_trace(trace, noise)
        n, d = x.shape
        bound = self.dynamics.bind(context)
        probe = noise if trace == "hutchinson" else None
        theta = None

        def f(t: float, y: Tensor) -> Tensor:
            self.nfe_forward += 1
            if torch.is_grad_enabled():
                return _AugmentedDynamics.apply(self, bound, t, y[:, :d], probe, theta, bound.cond)
            return _augmented(self, bound, t, y[:, :d], probe)[0]  # nothing to save

        def norm(e: Tensor) -> Tensor:  # the RMS of the state's and the log-det's errors
            return torch.maximum(_rms(e[:, :d]), _rms(e[:, d]))

        y0 = torch.cat([x, x.new_zeros(n, 1 + self.num_reg_states)], dim=-1)
        if settings.native_solver.value() and native.applies(bound, x):  # the opt-in extension
            y1 = native.solve(self, bound, _flat_parameters(bound), y0, probe, t0, t1, rtol=rtol,
                              atol=atol, max_num_steps=max_num_steps)
        else:
            theta = bound.flat() if torch.is_grad_enabled() else None
            y1 = dopri5(f, y0, t0, t1, rtol=rtol, atol=atol, norm=norm,
                        max_num_steps=max_num_steps)
        return y1[:, :d], y1[:, d], (y1[:, d + 1:] if self.num_reg_states else None)

    def solve_state(self, x: Tensor, context: Tensor | None, t0: float, t1: float, *,
                    rtol: float, atol: float, max_num_steps: int) -> Tensor:
        """The end ``l(t1)`` ``[N, D]`` of :math:`\\mathrm{d}l/\\mathrm{d}t = g_\\beta(l, t, c)`
        alone (no trace: sampling), differentiable by autograd when grad is enabled."""
        bound = self.dynamics.bind(context)
        if settings.native_solver.value() and not torch.is_grad_enabled() and native.applies(bound, x):
            z, nfe = native.solve_state(bound, _flat_parameters(bound), x, t0, t1, rtol=rtol,
                                        atol=atol, max_num_steps=max_num_steps)
            self.nfe_forward += nfe
            return z

        def f(t: float, y: Tensor) -> Tensor:
            self.nfe_forward += 1
            return bound(t, y)

        return dopri5(f, x, t0, t1, rtol=rtol, atol=atol, max_num_steps=max_num_steps)


_PER_LAYER = 6  # w_t, bias, gate_c, gate_t, shift_c (or None), shift_t


def _flat_parameters(bound: BoundDynamics) -> list[Tensor | None]:
    """The bound layers' tensors in one list, :data:`_PER_LAYER` per layer (the inputs of the
    optional C++ solve, so that their gradients flow back through it)."""
    params: list[Tensor | None] = []
    for w_t, bias, (gate_c, gate_t, shift_c, shift_t) in bound.layers:
        params += [w_t, bias, gate_c, gate_t, shift_c, shift_t]
    return params


def _augmented(func: CNFODEFunc, bound: BoundDynamics, t: float, l: Tensor,  # noqa: E741
               noise: Tensor | None, saved: list | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """``(flat derivative [N, D + 1 + R], g, u)`` of one evaluation (no recording); ``saved``
    as :meth:`~cgp_gpytorch.flows.BoundDynamics.tangents_first` fills it."""
    h, u = bound.tangents_first(t, l, None if noise is None else noise.unsqueeze(0), saved)
    # u [K, N, D]: the trace from the columns J e_k, or the probe's epsilon^T J epsilon
    tr = (u.diagonal(dim1=0, dim2=2) if noise is None else u[0] * noise).sum(-1, keepdim=True)
    columns = [h, tr.neg_()]
    if func.kinetic:
        columns.append(h.pow(2).sum(-1, keepdim=True))
    if func.jacobian:
        columns.append(u.pow(2).sum((0, 2)).unsqueeze(-1))
    return torch.cat(columns, dim=-1), h, u


class _AugmentedDynamics(torch.autograd.Function):
    """The flat augmented derivative (see the module's docstring for the equations); its inputs
    are the state ``l``, the probe, and the bound net's two tensors ``theta``
    (:meth:`~cgp_gpytorch.flows.BoundDynamics.flat`) and ``cond``, read through ``bound``."""

    @staticmethod
    def forward(ctx, func, bound, t, l, noise, theta, cond):  # noqa: E741
        saved: list = []
        out, h, u = _augmented(func, bound, t, l, noise, saved)
        ctx.func, ctx.t, ctx.bound = func, t, bound
        # the inputs and the weights the backward pass reads, with their version checks
        ctx.save_for_backward(noise, theta, cond, *bound.weights)
        ctx.layers, ctx.out = saved, (h, u)
        return out

    @staticmethod
    @once_differentiable  # a second derivative through the solve raises instead of going wrong
    def backward(ctx, grad_out):
        func, t, bound = ctx.func, ctx.t, ctx.bound
        activation, width, sizes = bound.activation, bound.width, bound.sizes
        func.nfe_backward += 1
        noise, _, cond, *weights = ctx.saved_tensors
        g, u = ctx.out
        n, dim = g.shape
        grad_h = grad_out[:, :dim]
        grad_tr = grad_out[:, dim].neg()
        col = dim + 1
        if func.kinetic:
            grad_h = grad_h + 2.0 * grad_out[:, col:col + 1] * g
            col += 1
        if func.jacobian:
            grad_u = (2.0 * grad_out[:, col, None]) * u
        else:
            grad_u = g.new_zeros(u.shape)
        if noise is None:  # [D, N, D]: grad_tr[n] at [k, n, k]
            grad_u.diagonal(dim1=0, dim2=2).add_(grad_tr.unsqueeze(-1))
        else:
            grad_u.add_((grad_tr.unsqueeze(-1) * noise).unsqueeze(0))  # [1, N, D]
        gate_all, *layers = ctx.layers
        # [N, 3S]: the adjoints of the affine outputs a_k (the biases' per point), of the gates'
        # pre-activations and of the shifts (cond's per point), all layers side by side
        packed = g.new_empty(n, 3 * width)
        grad_as = packed[:, :width].split_with_sizes(sizes, -1)
        grad_gates = packed[:, width:2 * width].split_with_sizes(sizes, -1)
        grad_shifts = packed[:, 2 * width:].split_with_sizes(sizes, -1)
        grad_weights: list[Tensor] = []
        last = len(layers) - 1
        for k in range(last, -1, -1):
            h, a, s, z, y, d, m, u_prev, v = layers[k]
            weight = weights[k]  # W [out, in]
            # u_k = v m,  m = s sigma'(z) (hidden) or s (last),  y = sigma(z) or z,  z = a s + q
            grad_v = grad_u * m  # the tangents lead: [K, N, out]
            grad_m = (grad_u * v).sum(0)
            grad_z, grad_a = grad_shifts[k], grad_as[k]
            if k < last:
                grad_s = grad_m * d
                torch.addcmul(grad_h * d, grad_m * s, activation.second_derivative(z, y, d),
                              out=grad_z)
            else:
                grad_s = grad_m
                grad_z.copy_(grad_h)
            torch.mul(grad_z, s, out=grad_a)
            torch.addcmul(grad_s, grad_z, a, out=grad_gates[k])  # the sigmoid's comes below
            # v = u_prev W^T (or W^T itself for identity tangents)
            if u_prev is None:
                grad_w = grad_v.sum(1).t()
            else:
                grad_w = grad_v.reshape(-1, grad_v.shape[-1]).t() @ u_prev.reshape(-1, u_prev.shape[-1])
                if k > 0:  # (at k = 0, u_prev is the constant Hutchinson probe)
                    grad_u = grad_v @ weight
            grad_weights.append(torch.addmm(grad_w, grad_a.t(), h).reshape(-1))
            if k > 0 or ctx.needs_input_grad[3]:
                grad_h = grad_a.mm(weight)
        packed[:, width:2 * width].mul_(torch.addcmul(gate_all, gate_all, gate_all, value=-1.0))
        sums = packed.sum(0)  # [grad b (all layers), grad cond summed over the points]
        grad_cond = packed[:, width:] if cond.dim() == 2 else sums[width:].clone()
        sums[width:].mul_(t)  # grad slope
        grad_theta = torch.cat(grad_weights[::-1] + [sums])
        grad_l = grad_h if ctx.needs_input_grad[3] else None
        return None, None, None, grad_l, None, grad_theta, grad_cond


# ---------------------------------------------------------------------- the integrator
# Dormand & Prince (1980) 5(4): nodes, stage weights and the 5th-order weights (= the last stage
# row, FSAL); the error weights b5 - b4 use Shampine's embedded 4th-order solution.
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_E = (35 / 384 - 1951 / 21600, 0.0, 500 / 1113 - 22642 / 50085, 125 / 192 - 451 / 720,
      -2187 / 6784 + 12231 / 42400, 11 / 84 - 649 / 6300, -1 / 60)
_SAFETY, _MAX_GROWTH, _MAX_SHRINK, _ORDER = 0.9, 10.0, 0.2, 5


_TABLEAUS: dict = {}  # (dtype, device) -> the rows of _A and the error weights _E as tensors


def _tableau(like: Tensor) -> list[Tensor]:
    """The rows of :data:`_A`, then :data:`_E`, as tensors of ``like``'s dtype and device."""
    key = (like.dtype, like.device)
    rows = _TABLEAUS.get(key)
    if rows is None:
        rows = _TABLEAUS[key] = [torch.tensor(row, dtype=like.dtype, device=like.device)
                                 for row in (*_A, _E)]
    return rows


def _combine(y: Tensor, h: float, i: int, stages) -> Tensor:
    """:math:`y + h \\sum_{j < i} A_{ij} k_j`: one scaled addition per nonzero weight, or for
    more than three of them one stack and one contraction."""
    weights = _A[i]
    if i < 4:
        out = y
        for w, k in zip(weights, stages, strict=False):
            if w != 0.0:
                out = out.add(k, alpha=h * w)
        return out
    return torch.add(y, torch.tensordot(_tableau(y)[i], torch.stack(stages[:i]), dims=1),
                     alpha=h)


def _rms(x: Tensor) -> Tensor:
    return x.pow(2).mean().sqrt()


def _initial_step(func, t0: float, y0: Tensor, f0: Tensor, rtol: float, atol: float, norm,
                  direction: float) -> float:
    """Hairer, Nørsett & Wanner, *Solving ODEs I*, II.4: a first step size (one evaluation)."""
    with torch.no_grad():
        scale = atol + y0.abs() * rtol
        d0 = float(norm(y0 / scale))
        d1 = float(norm(f0 / scale))
        h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
        f1 = func(t0 + direction * h0, y0 + (direction * h0) * f0)
        d2 = float(norm((f1 - f0) / scale)) / h0
        h1 = max(1e-6, h0 * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1 / _ORDER)
    return min(100.0 * h0, h1)


def dopri5(func, y0: Tensor, t0: float, t1: float, *, rtol: float, atol: float, norm=_rms,
           max_num_steps: int = 10_000) -> Tensor:
    """Integrate ``dy/dt = func(t, y)`` from ``t0`` to ``t1`` (either direction); return ``y(t1)``.

    :param func: ``func(t: float, y) -> dy/dt`` shaped like ``y``.
    :param y0: the initial state (any shape).
    :param norm: maps a scaled error to a scalar, homogeneous (``norm(c e) = |c| norm(e)``;
        default: the RMS over all entries).
    :param max_num_steps: limit on attempted steps.
    :raises RuntimeError: more than ``max_num_steps`` steps, a step size that underflows, or
        non-finite dynamics.
    """
    t0, t1 = float(t0), float(t1)
    if t0 == t1:
        return y0
    direction = 1.0 if t1 > t0 else -1.0
    y, t = y0, t0
    weights = _tableau(y0)[-1]
    k1 = func(t, y)
    h = _initial_step(func, t, y, k1, rtol, atol, norm, direction)
    with torch.no_grad():
        y_abs = y.abs()
    steps = 0
    while (t1 - t) * direction > 0.0:
        if steps >= max_num_steps:
            raise RuntimeError(f"max_num_steps exceeded ({max_num_steps})")
        steps += 1
        h = min(h, (t1 - t) * direction)  # land on t1
        dt = direction * h
        if t + dt == t:
            raise RuntimeError(f"underflow in dt {dt}")
        stages = [k1]
        for i in range(1, 6):
            stages.append(func(t + _C[i] * dt, _combine(y, dt, i, stages)))
        y_new = _combine(y, dt, 6, stages)  # 5th-order solution, also the FSAL stage's input
        stages.append(func(t + dt, y_new))
        with torch.no_grad():  # the error h sum_j e_j k_j, its norm taken before the factor |h|
            error = torch.tensordot(weights, torch.stack(stages), dims=1)
            y_new_abs = y_new.abs()
            scale = torch.maximum(y_abs, y_new_abs).mul_(rtol).add_(atol)
            ratio = h * float(norm(error.div_(scale)))
        if not math.isfinite(ratio):
            if not all(bool(torch.isfinite(k).all()) for k in stages):
                raise RuntimeError("non-finite values in the dynamics")
            ratio = math.inf
        if ratio <= 1.0:
            t, y, k1 = (t1 if h == (t1 - t) * direction else t + dt), y_new, stages[6]
            y_abs = y_new_abs
            shrink = 1.0
        else:
            shrink = _MAX_SHRINK
        if ratio == 0.0:
            factor = _MAX_GROWTH
        elif math.isinf(ratio):
            factor = _MAX_SHRINK
        else:
            factor = min(_MAX_GROWTH, max(_SAFETY * ratio ** (-1.0 / _ORDER), shrink))
        h = h * factor
    return y
