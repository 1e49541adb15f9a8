"""RNODE regularisation (Finlay et al., 2020, "How to train your neural ODE").

Two integrals are added to the ODE state and penalised in the loss:

.. math::

    \\mathcal{K} = \\int_{0}^{t_1} \\lVert g_\\beta(l(t), t, c) \\rVert^2\\,\\mathrm{d}t,
    \\qquad
    \\mathcal{B} = \\int_{0}^{t_1} \\Bigl\\lVert \\frac{\\partial g_\\beta}{\\partial l}
    \\Bigr\\rVert_F^2\\,\\mathrm{d}t,

    \\mathcal{R} = \\lambda_K\\,\\overline{\\mathcal{K}} + \\lambda_B\\,\\overline{\\mathcal{B}}

(bars: means over the batch). Both favour straight, slowly varying trajectories that an adaptive
solver integrates in few steps. The Frobenius norm is exact when the trace is (the Jacobian
columns are at hand) and a Hutchinson estimate :math:`\\lVert J\\varepsilon\\rVert^2` otherwise.

The extra states must stay out of the adaptive solver's error control, otherwise the solver spends
steps resolving the regulariser itself (measured here: NFE rose instead of falling). Every solve
therefore passes :class:`CoreStateNorm` as torchdiffeq's ``norm``: it measures only the
:math:`[l, \\log\\det]` part of the state.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .solvers import _rms  # the root mean square that both norms (and dopri5's default) use

__all__ = ["RNODE", "CoreStateNorm", "CoreColumnsNorm"]




@dataclass(frozen=True)
class RNODE:
    """Weights of the RNODE penalties.

    :param kinetic: :math:`\\lambda_K \\ge 0`, weight of the kinetic energy
        :math:`\\int \\lVert g\\rVert^2 \\mathrm{d}t`.
    :param jacobian: :math:`\\lambda_B \\ge 0`, weight of the Jacobian Frobenius norm
        :math:`\\int \\lVert \\partial g/\\partial l\\rVert_F^2 \\mathrm{d}t`.

    At least one weight must be positive. ``RNODE(kinetic=0.1, jacobian=0.1)`` cut the NFE of a
    1-D, 3x256 flow from 62 to 36 in an earlier measurement.
    """

    kinetic: float = 0.1
    jacobian: float = 0.1

    def __post_init__(self):
        for name in ("kinetic", "jacobian"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"RNODE {name} must be a float, got {type(value).__name__}.")
            if not (value >= 0.0) or value == float("inf"):
                raise ValueError(f"RNODE {name} must be a finite float >= 0, got {value}.")
        if self.kinetic == 0 and self.jacobian == 0:
            raise ValueError(
                "RNODE needs kinetic > 0 or jacobian > 0; to switch regularisation off pass "
                "regularization=None instead."
            )

    @property
    def terms(self) -> tuple[str, ...]:
        """Names of the integrated penalties, in state order (``"kinetic"``, ``"jacobian"``)."""
        return tuple(n for n in ("kinetic", "jacobian") if getattr(self, n) > 0)

    @property
    def num_states(self) -> int:
        """How many extra ODE states the penalties need."""
        return len(self.terms)

    def loss(self, integrals: Tensor) -> Tensor:
        """:math:`\\mathcal{R}` from the per-point integrals ``[N, num_states]`` (a scalar)."""
        weights = torch.tensor(
            [getattr(self, n) for n in self.terms], dtype=integrals.dtype, device=integrals.device
        )
        if integrals.shape[0] == 0:
            return integrals.new_zeros(())
        return (integrals.mean(0) * weights).sum()


class CoreStateNorm:
    """A torchdiffeq ``norm`` that looks only at the first ``num_core`` tensors of a tuple state.

    .. math::

        \\lVert (l, \\log\\det, r) \\rVert = \\max(\\mathrm{rms}(l), \\mathrm{rms}(\\log\\det))

    which is torchdiffeq's default mixed norm with the regulariser states ``r`` left out. Used as
    ``odeint(..., options=dict(norm=CoreStateNorm(2)))``.
    """

    def __init__(self, num_core: int = 2):
        if num_core < 1:
            raise ValueError(f"num_core must be >= 1, got {num_core}.")
        self.num_core = int(num_core)

    def __call__(self, state: tuple[Tensor, ...] | Tensor) -> Tensor:
        if isinstance(state, Tensor):
            return _rms(state)
        core = state[: self.num_core]
        return torch.stack([_rms(s) for s in core]).max()

    def __repr__(self) -> str:
        return f"CoreStateNorm(num_core={self.num_core})"


class CoreColumnsNorm:
    """:class:`CoreStateNorm` for a flat state ``[N, D + 1 + R]`` = ``[l, log-det, r]``.

    .. math::

        \\lVert e \\rVert = \\max(\\mathrm{rms}(e_{:, :D}), \\mathrm{rms}(e_{:, D}))

    (the columns of ``r`` are left out). Used by the built-in integrators
    (:mod:`cgp_gpytorch.flows.solvers`).
    """

    def __init__(self, dim: int):
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}.")
        self.dim = int(dim)

    def __call__(self, error: Tensor) -> Tensor:
        d = self.dim
        return torch.maximum(_rms(error[..., :d]), _rms(error[..., d]))

    def __repr__(self) -> str:
        return f"CoreColumnsNorm(dim={self.dim})"
