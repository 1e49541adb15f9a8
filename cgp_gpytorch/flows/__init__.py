"""Conditional continuous normalizing flows (cCNF) for the CGP-Flow and NGGP models.

* :class:`ConditionalODEFlow` — the invertible transform ``l -> y`` with its log-determinant;
* :class:`ConditionalDynamics`, :class:`ConcatSquashLinear` — the dynamics net :math:`g_\\beta`;
* :class:`CNFODEFunc` — the augmented ODE (trace estimators, NFE counters), bound to one solve
  as a :class:`BoundODEFunc`, whose evaluations are one autograd node each
  (:mod:`~cgp_gpytorch.flows.fused`: the forward pass unrecorded, the backward by hand);
* :class:`RNODE`, :class:`CoreStateNorm` — kinetic / Jacobian regularisation kept out of the
  solver's error control.
"""

from .activations import ACTIVATION_NAMES, Activation, get_activation
from .dynamics import ConcatSquashLinear, ConditionalDynamics
from .odefunc import NOISE_TYPES, TRACE_ESTIMATORS, BoundODEFunc, CNFODEFunc, sample_noise
from .regularization import RNODE, CoreStateNorm
from .transform import ADAPTIVE_METHODS, FIXED_STEP_METHODS, ConditionalODEFlow

__all__ = [
    "ConditionalODEFlow",
    "ConditionalDynamics",
    "ConcatSquashLinear",
    "CNFODEFunc",
    "BoundODEFunc",
    "RNODE",
    "CoreStateNorm",
    "Activation",
    "get_activation",
    "sample_noise",
    "ACTIVATION_NAMES",
    "TRACE_ESTIMATORS",
    "NOISE_TYPES",
    "ADAPTIVE_METHODS",
    "FIXED_STEP_METHODS",
]
