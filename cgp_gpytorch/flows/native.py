"""The fused augmented dynamics of a small ConcatSquash net as a C++ kernel (CPU).

:mod:`~cgp_gpytorch.flows.fused` already makes each evaluation of the augmented ODE one autograd
node, but inside it a 3 x 8 net on a few hundred points still runs some sixty forward and ninety
backward tensor operations of a few hundred flops each, and on CPU each costs its few
microseconds of dispatch and allocation: the object-swiping M-step spent three quarters of its
time there. ``csrc/augmented_dynamics.cpp`` computes the same values and the same hand-written
backward in one call each way, over blocks of 16 points whose intermediates are laid out
[features][16] so that the compiler vectorises the loops over a block's points (the exponentials
included, by a polynomial ``fast_exp``: relative error ~1e-7 in float32, 1e-15 in float64). The
backward recomputes a block's forward pass before its adjoints: that is faster than keeping the
intermediates of all blocks (0.66-0.82x, measured), which leave the caches before they are read
back, and it needs no memory between the two passes. A training solve
of the object-swiping net is ~2.2x faster, its whole M-step ~1.7x (the rest is the solver's and
the bound's own work).

With the per-evaluation work in C++, the Python integrator around it (its stage combinations,
error norms and step control, and one autograd node per evaluation) became most of a training
solve, so :func:`native_dopri5` runs the whole dopri5 solve of the augmented ODE as one C++ call,
and its backward pass through the accepted steps as another (the same steps, NFE and results as
:func:`~cgp_gpytorch.flows.solvers.dopri5` around the kernel, to round-off): a training solve of
the object-swiping net another ~2.3x faster. :func:`native_state_dopri5` does the same for a
sampling solve of the state alone (no trace, no gradient; ~2.8x). ``cg.settings.native_solver
(False)`` keeps the Python integrator (with the kernel's evaluations).

The kernel is used by :func:`~cgp_gpytorch.flows.fused.augmented_dynamics` (and the C++ solve by
``ConditionalODEFlow`` for ``method="dopri5"``) when all of these hold, else the tensor-operation
path runs, with the same results to round-off:

* ``cg.settings.native_dynamics`` is on (the default);
* the state is a float32 or float64 ``[N, D]`` CPU tensor and every layer is at most
  :data:`MAX_WIDTH` wide (wider nets are bound by arithmetic, which BLAS does better: they keep
  the tensor path's products, with each layer's elementwise steps by the kernel,
  :class:`NativeLayerSteps`, under the same conditions but the width);
* the activation is one of :mod:`~cgp_gpytorch.flows.activations`;
* the kernel builds: it is compiled with :func:`torch.utils.cpp_extension.load` on first use
  (about a minute; cached under ``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``).
  Where that fails (no C++ compiler or ninja) a warning says so once and the tensor path is used.

The kernel runs on one thread (torch's intra-op threads are not used): it is meant for the small
nets and one-thread processes of CPU studies; with many threads and many points, turning it off
may be faster.

``tests/flows/test_flow_native.py`` checks values and gradients against the tensor path and by
``gradcheck``, and the C++ solve's steps, NFE, end points and gradients against the Python
integrator's; ``tasks/benchmarks/flows_bench.py --only 6 7`` times the three paths.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import sys
import warnings

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .. import settings

__all__ = ["MAX_WIDTH", "extension", "native_available", "native_function", "native_layer_steps",
           "NativeLayerSteps", "native_dopri5", "native_state_dopri5"]

#: The widest layer the kernel takes. A training solve by the C++ solve against the tensor path
#: (``flows_bench --only 6``): the swiping 3 x 8 net ~5x faster, 3 x 64 1.7x, 2 x 64 at D = 4
#: 2.2x, 2 x 96 1.55x, 3 x 128 0.58x, 2 x 128 at D = 4 0.71x, the grasping 2 x 180 0.70x: from
#: about 100 units the tensor path's BLAS products beat the kernel's loops. (With the kernel
#: alone, before the C++ solve and its blocks of 16 points, the limit was 32. With its
#: exponentials vectorised, 3 x 128: 0.83x.)
MAX_WIDTH = 64

#: The kernel's activation ids (``enum Activation`` in the C++ source).
_ACTIVATION_IDS = {"silu": 0, "tanh": 1, "softplus": 2, "relu": 3, "elu": 4}

_SOURCE = os.path.join(os.path.dirname(__file__), "csrc", "augmented_dynamics.cpp")


def _build_name() -> str:
    """The extension's name, unique to this CPU's instruction sets: it is built for the machine
    it runs on (``-march=native``), and a build cached in a home directory shared by machines of
    other CPUs must not be loaded there."""
    features = platform.machine()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            features += next((line for line in cpuinfo if line.startswith("flags")), "")
    except OSError:
        pass
    return f"cgp_gpytorch_augmented_dynamics_{hashlib.sha1(features.encode()).hexdigest()[:10]}"


def _is_built(name: str) -> bool:
    """Whether a build of ``name`` is cached and newer than the C++ source (ninja rebuilds an
    older one: after an upgrade, or in a fresh clone); False where that cannot be told."""
    try:
        from torch.utils.cpp_extension import _get_build_directory  # private: may go away

        built = os.path.join(_get_build_directory(name, verbose=False), f"{name}.so")
        return os.path.getmtime(built) >= os.path.getmtime(_SOURCE)
    except Exception:  # noqa: BLE001 - only decides whether to print a message
        return False


@functools.cache
def extension():
    """The compiled kernel module, or ``None`` (with one warning) if it cannot be built here."""
    try:
        from torch.utils.cpp_extension import load

        name = _build_name()
        if not _is_built(name):  # say why the first training pauses
            sys.stderr.write("cgp_gpytorch: building the C++ kernel of the flow dynamics (once "
                             "per machine, about a minute)...\n")
        # -fno-trapping-math (as torch's own build): without it gcc keeps the clamps of
        # fast_exp as branches, and no loop with an exponential vectorises
        return load(name=name, sources=[_SOURCE],
                    extra_cflags=["-O3", "-march=native", "-fno-trapping-math"], verbose=False)
    except Exception as error:  # noqa: BLE001 - any build failure means: use the tensor path
        warnings.warn("cgp_gpytorch: the C++ kernel of the flow dynamics could not be built "
                      f"({type(error).__name__}: {str(error).strip()[:500]}); using the "
                      "tensor-operation path instead (same results, slower for small nets on "
                      "CPU). cg.settings.native_dynamics(False) silences this.", stacklevel=3)
        return None


def native_available() -> bool:
    """Whether the kernel builds (and loads) on this machine."""
    return extension() is not None


def _kernel_reads(bound, l: Tensor) -> bool:  # noqa: E741
    """Whether the kernel's functions can read this evaluation (its width aside)."""
    if not settings.native_dynamics.value():
        return False
    if l.device.type != "cpu" or l.dtype not in (torch.float32, torch.float64) or l.dim() != 2:
        return False
    if getattr(bound.activation, "name", None) not in _ACTIVATION_IDS:
        return False
    # the kernel reads a condition's terms row by row: [N, out] (or a shared [out]) only; other
    # shapes broadcast in the tensor path
    for w_t, _, (gate_c, _, shift_c, _) in bound.layers:
        rows = (l.shape[0], w_t.shape[-1])
        if gate_c.shape not in (rows, rows[1:]) or (shift_c is not None and shift_c.shape != rows):
            return False
    return True


def native_function(bound, l: Tensor):  # noqa: E741
    """The autograd function of the kernel if it applies to this evaluation, else ``None``."""
    if max(w_t.shape[-1] for w_t, _, _ in bound.layers) > MAX_WIDTH or not _kernel_reads(bound, l):
        return None
    if extension() is None:
        return None
    return _NativeAugmentedDynamics


def native_layer_steps(bound, l: Tensor) -> NativeLayerSteps | None:  # noqa: E741
    """The kernel's elementwise steps of one layer for the tensor path
    (:mod:`~cgp_gpytorch.flows.fused`) of a net too wide for :func:`native_function`, or
    ``None`` where the kernel cannot read this evaluation (then the tensor operations run)."""
    if not _kernel_reads(bound, l) or extension() is None:
        return None
    return NativeLayerSteps(_activation_spec(bound.activation))


class NativeLayerSteps:
    r"""One layer's elementwise steps by the kernel, each way, in one pass over ``[N, out]``
    (``layer_forward`` and ``layer_backward`` in the C++ source): what the tensor path does
    around its two matrix products per layer in some fifteen tensor operations
    (:class:`~cgp_gpytorch.flows.layer_steps.TensorLayerSteps`, whose interface this is; see
    :mod:`~cgp_gpytorch.flows.fused` for the equations). A training solve of the grasping
    2 x 180 net on 256 points is 1.1-1.25x faster with them, NGGP's on 2000 points 1.3-1.5x
    (``flows_bench --only 8``)."""

    def __init__(self, spec: tuple[int, float, float, float]):
        self.spec = spec

    def forward(self, t: float, a: Tensor, v: Tensor, terms, hidden: bool):
        """``(gate, z, y, d, m, u)`` of a layer from ``a = h W^T + b`` ``[N, out]``, ``v = u W^T``
        ``[N, K, out]`` (or a shared ``[K, out]``) and its condition ``terms``; ``y`` is ``z`` and
        ``d`` ``None`` for the last layer."""
        gate_c, gate_t, shift_c, shift_t = terms
        shift_c = a.new_empty(0) if shift_c is None else shift_c
        gate, z, y, d, m, u = extension().layer_forward(float(t), a, v, gate_c, gate_t, shift_c,
                                                         shift_t, hidden, *self.spec)
        return (gate, z, y, d, m, u) if hidden else (gate, z, z, None, m, u)

    def backward(self, grad_u: Tensor, grad_h: Tensor, layer, hidden: bool):
        """``(grad_v, grad_a, grad_p, grad_z, (Σ grad_a, Σ grad_p, Σ grad_z))`` of a layer's
        intermediates ``layer`` (as saved by the forward pass) from the adjoints of its outputs
        ``u`` and ``y``; the sums are over the points."""
        _, a, gate, z, y, d, m, _, v = layer
        empty = a.new_empty(0)
        grad_v, grad_a, grad_p, grad_z, sums = extension().layer_backward(
            grad_u, grad_h, v, a, gate, z, empty if not hidden else y,
            empty if d is None else d, m, hidden, *self.spec)
        return grad_v, grad_a, grad_p, grad_z, sums.unbind()


def _activation_spec(activation) -> tuple[int, float, float, float]:
    return (_ACTIVATION_IDS[activation.name], activation.beta, activation.threshold,
            activation.alpha)


class _NativeAugmentedDynamics(torch.autograd.Function):
    """:class:`~cgp_gpytorch.flows.fused._AugmentedDynamics` by the C++ kernel (same inputs)."""

    @staticmethod
    def forward(ctx, bound, t, kinetic, jacobian, l, noise, *params):  # noqa: E741
        empty = l.new_empty(0)
        # the kernel reads raw memory: contiguous inputs, and an empty tensor for a None
        inputs = [empty if p is None else p.contiguous() for p in params]
        l, probe = l.contiguous(), empty if noise is None else noise.contiguous()  # noqa: E741
        spec = _activation_spec(bound.activation)
        out = extension().forward(t, l, probe, kinetic, jacobian, *spec, inputs)
        ctx.args = (t, kinetic, jacobian, spec)
        ctx.save_for_backward(l, probe, *inputs)
        return out

    @staticmethod
    @once_differentiable  # as the tensor path: first order only
    def backward(ctx, grad_out):
        t, kinetic, jacobian, spec = ctx.args
        l, probe, *inputs = ctx.saved_tensors  # noqa: E741
        grads = extension().backward(t, l, probe, kinetic, jacobian, *spec, inputs, grad_out)
        needs = ctx.needs_input_grad
        grad_l = grads[0] if needs[4] else None
        params = [None if not needs[6 + i] or p.numel() == 0 else g
                  for i, (p, g) in enumerate(zip(inputs, grads[1:], strict=True))]
        return (None, None, None, None, grad_l, None, *params)


def native_dopri5(f, y0: Tensor, t0: float, t1: float, *, rtol: float, atol: float,
                  max_num_steps: int) -> Tensor | None:
    """``y(t1)`` of the flat augmented ODE ``dy/dt = f.flat(t, y)`` by the C++ dopri5, or
    ``None`` where it does not apply (then :func:`~cgp_gpytorch.flows.solvers.dopri5` runs).

    The whole solve is one call: the Python integrator's per-stage work (its stage combinations,
    error norm and step control, and one autograd node per evaluation, on a 3 x 8 net some 60 %
    of a training solve after the kernel) moves into C++. The method, tableau, initial step,
    controller, error norm (:class:`~cgp_gpytorch.flows.regularization.CoreColumnsNorm`) and
    error messages are :func:`~cgp_gpytorch.flows.solvers.dopri5`'s; the backward pass
    differentiates the accepted steps (discretise-then-optimise, as autograd through the Python
    integrator does), from their stage inputs, which the forward pass keeps only when a gradient
    is needed (``A x 6 x N x S`` values for ``A`` accepted steps). The NFE counters of the flow
    count as they do on the Python integrator: every evaluation forward, and ``6 A`` backward.

    :param f: the solve's :class:`~cgp_gpytorch.flows.odefunc.BoundODEFunc`; applies when its
        dynamics are a :class:`~cgp_gpytorch.flows.dynamics.BoundDynamics` (backprop through the
        solver, fused evaluations) with its own ``augmented``, :func:`native_function` takes
        them, and ``cg.settings.native_solver`` is on.
    :param y0: ``[N, S]`` = ``[l, log-det, r]``.
    """
    from .dynamics import BoundDynamics  # (dynamics imports this module through fused)

    bound = f.bound
    if bound is None or not settings.native_solver.value() or y0.dim() != 2:
        return None
    # only the library's own evaluation: a replaced `augmented` (a wrapper that records or
    # changes evaluations) is called by the Python integrator
    augmented = getattr(bound, "augmented", None)
    if getattr(augmented, "__func__", None) is not BoundDynamics.augmented:
        return None
    dim = y0.shape[-1] - 1 - f.func.num_reg_states
    if dim < 1 or native_function(bound, y0[:, :dim]) is None:
        return None
    noise = f.noise if f.trace == "hutchinson" else None
    options = (float(t0), float(t1), float(rtol), float(atol), int(max_num_steps))
    return _NativeDopri5.apply(f.func, options, _activation_spec(bound.activation), y0, noise,
                               *bound.flat_parameters())


class _NativeDopri5(torch.autograd.Function):
    """A whole dopri5 solve by the C++ kernel (see :func:`native_dopri5`)."""

    @staticmethod
    def forward(ctx, func, options, spec, y0, noise, *params):
        t0, t1, rtol, atol, max_num_steps = options
        empty = y0.new_empty(0)
        inputs = [empty if p is None else p.contiguous() for p in params]
        probe = empty if noise is None else noise.contiguous()
        record = any(ctx.needs_input_grad)
        y1, stages, steps, nfe = extension().solve(
            t0, t1, y0.contiguous(), probe, func.kinetic, func.jacobian, *spec, inputs, rtol, atol,
            max_num_steps, record)
        func.nfe_forward += nfe
        ctx.func, ctx.spec = func, spec
        ctx.save_for_backward(stages, steps, probe, *inputs)
        return y1

    @staticmethod
    @once_differentiable  # as the tensor path: first order only
    def backward(ctx, grad_y1):
        func = ctx.func
        stages, steps, probe, *inputs = ctx.saved_tensors
        grads = extension().solve_backward(stages, steps, probe, func.kinetic, func.jacobian,
                                           *ctx.spec, inputs, grad_y1)
        func.nfe_backward += 6 * steps.shape[0]
        needs = ctx.needs_input_grad
        params = [None if not needs[5 + i] or p.numel() == 0 else g
                  for i, (p, g) in enumerate(zip(inputs, grads[1:], strict=True))]
        return (None, None, None, grads[0] if needs[3] else None, None, *params)


def native_state_dopri5(bound, x: Tensor, t0: float, t1: float, *, rtol: float, atol: float,
                        max_num_steps: int) -> tuple[Tensor, int] | None:
    """``(l(t1), NFE)`` of ``dl/dt = g(t, l)`` alone (no trace: sampling) by the C++ dopri5, or
    ``None`` where it does not apply (then the Python integrator runs): as
    :func:`native_dopri5`, but without gradients (it applies only where none is needed) and with
    :func:`~cgp_gpytorch.flows.solvers.dopri5`'s default error norm, the RMS over the state.

    :param bound: the dynamics bound to the solve's context (a
        :class:`~cgp_gpytorch.flows.dynamics.BoundDynamics`). :param x: ``[N, D]``.
    """
    from .dynamics import BoundDynamics

    # only the library's own dynamics (not a subclass with another evaluation)
    if not isinstance(bound, BoundDynamics) or type(bound).__call__ is not BoundDynamics.__call__:
        return None
    if not settings.native_solver.value() or native_function(bound, x) is None:
        return None
    params = bound.flat_parameters()
    if torch.is_grad_enabled() and (x.requires_grad or any(
            p is not None and p.requires_grad for p in params)):
        return None
    empty = x.new_empty(0)
    inputs = [empty if p is None else p.detach().contiguous() for p in params]
    return extension().solve_state(float(t0), float(t1), x.detach().contiguous(),
                                   *_activation_spec(bound.activation), inputs, float(rtol),
                                   float(atol), int(max_num_steps))
