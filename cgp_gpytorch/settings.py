"""Global numerical settings as context managers, in the style of :mod:`gpytorch.settings`.

Example::

    with cg.settings.ode_tolerance(rtol=1e-3, atol=1e-3):
        pred = model.predict(x)
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

__all__ = ["cholesky_jitter", "ode_tolerance", "trace_estimator", "max_jitter_tries",
           "skip_unowned_points", "native_solver", "fused_exact_gp", "fused_rbf_statistics"]

_state = threading.local()


def _get(name: str, default):
    return getattr(_state, name, default)


class _Setting:
    """A value with a default that a ``with`` block overrides for the current thread."""

    name: str = ""
    default = None

    @classmethod
    def value(cls):
        return _get(cls.name, cls.default)

    def __init__(self, value):
        self._value = value
        self._saved = None

    def __enter__(self):
        self._saved = _get(self.name, self.default)
        setattr(_state, self.name, self._value)
        return self

    def __exit__(self, *exc):
        setattr(_state, self.name, self._saved)
        return False


class cholesky_jitter(_Setting):
    """Jitter added to the diagonal of inducing-point covariances before a Cholesky factorisation.

    ``None`` (the default) defers to :class:`gpytorch.settings.cholesky_jitter` (1e-6 in float32
    and 1e-8 in float64 unless a GPyTorch context sets other values), so that
    ``with gpytorch.settings.cholesky_jitter(double_value=1e-6): model.predict(x)`` applies to
    every model built without an explicit ``jitter=``.
    """

    name = "cholesky_jitter"
    default = None

    @classmethod
    def for_dtype(cls, dtype) -> float:
        import gpytorch
        import torch

        val = cls.value()
        if val is not None:
            return float(val)
        if dtype not in (torch.float32, torch.float64):
            dtype = torch.float32
        return float(gpytorch.settings.cholesky_jitter.value(dtype))


class max_jitter_tries(_Setting):
    """How many times a failed Cholesky is retried with ten times more jitter (default 4)."""

    name = "max_jitter_tries"
    default = 4


class skip_unowned_points(_Setting):
    """Whether the OMGP statistics skip the points a component does not own (zero
    responsibility; default True). The sums are the same without their zero terms; ``False``
    takes every point, e.g. to time the difference (``cgp_gpytorch_tasks.benchmarks.omgp_bench``)."""

    name = "skip_unowned_points"
    default = True


class minibatch_bound(_Setting):
    """Which OMGP bound a mini-batch M-step estimates (``cg.fit(..., batch_size=B)``).

    * ``"uncollapsed"`` (default): the unbiased estimate of the uncollapsed bound at the E-step's
      whitened q(f̄), held fixed through the M-step.
    * ``"collapsed"``: the collapsed bound of the batch with every point weighted N/B — q(f̄)
      re-optimised for the batch at each step, as the full-batch M-step re-optimises it for all
      points; biased (it equals J* only at B = N) but it keeps the full-batch coupling of the
      GP to the latents the flow moves.
    """

    name = "minibatch_bound"
    default = "uncollapsed"
    choices = ("uncollapsed", "collapsed")

    def __init__(self, value):
        super().__init__(self.check(value))

    @classmethod
    def check(cls, value) -> str:
        """``value`` if it is one of :attr:`choices`, else a ``ValueError`` naming the setting."""
        if value not in cls.choices:
            raise ValueError(f"minibatch_bound must be one of {cls.choices}, got {value!r}.")
        return value


class native_solver(_Setting):
    """Whether a flow's dopri5 solves run whole in the optional C++ extension
    (:mod:`cgp_gpytorch.native`; default False). Inside ``with cg.settings.native_solver(True):``
    a solve of a net of layers at most :data:`cgp_gpytorch.native.MAX_WIDTH` wide on CPU runs as
    one C++ call each way (the same steps, NFE and results to round-off); any other solve runs the
    default path. The extension is built the first time it is used, with
    :func:`torch.utils.cpp_extension.load` (``pip install "cgp-gpytorch[native]"`` brings ninja;
    a C++ compiler is needed)."""

    name = "native_solver"
    default = False


class fused_exact_gp(_Setting):
    """Whether the exact GPs of ``ExactGPPolicy`` and ``NGGP`` take their log marginal
    likelihood's gradients from the Cholesky factor in closed form (default True): the default
    scaled-RBF kernel fused in (:func:`cgp_gpytorch.mlls.rbf_log_marginal`), any other kernel
    through :func:`cgp_gpytorch.mlls.exact_log_marginal` on GPyTorch's kernel matrix. ``False``:
    GPyTorch's ``likelihood(prior).log_prob`` (:class:`gpytorch.mlls.ExactMarginalLogLikelihood`)
    under autograd, Cholesky forced: the same values, the plain path that the closed forms are
    tested against, and the one for second derivatives (the closed forms are first order)."""

    name = "fused_exact_gp"
    default = True


class fused_rbf_statistics(_Setting):
    """Whether the sparse OMGP's bounds and kernel quantities evaluate the default scaled-RBF
    kernel directly, with the fused statistics and their hand-written backward
    (:mod:`cgp_gpytorch.variational._rbf_statistics`; default True). ``False``: the default
    kernel goes through GPyTorch's kernel call and autograd like any other kernel (the same
    values; the plain path that the fused one is tested against)."""

    name = "fused_rbf_statistics"
    default = True


class trace_estimator(_Setting):
    """Override the trace estimator of every flow: ``"exact"`` or ``"hutchinson"`` (default: the flow's own)."""

    name = "trace_estimator"
    default = None


@contextmanager
def ode_tolerance(rtol: float | None = None, atol: float | None = None):
    """Override the ODE solver tolerances of every flow inside the block."""
    saved = (_get("ode_rtol", None), _get("ode_atol", None))
    _state.ode_rtol, _state.ode_atol = rtol, atol
    try:
        yield
    finally:
        _state.ode_rtol, _state.ode_atol = saved


def current_ode_tolerance() -> tuple[float | None, float | None]:
    """The (rtol, atol) set by :func:`ode_tolerance`, or ``(None, None)``."""
    return _get("ode_rtol", None), _get("ode_atol", None)
