"""State-dependent mixing weights for the OMGP: :math:`\\Pi(\\mathbf x) = \\mathrm{softmax}(g(\\mathbf x))`.

The OMGP's prior over assignments is an :math:`N \\times M` matrix :math:`\\Pi` (paper, Eq. for
:math:`p(\\mathbf Z)`), usually taken constant over the inputs. Where the number of modes changes
with the state, a constant :math:`\\Pi` keeps giving a component its share at states where its
branch has ended (that mass is wasted) and under-weights a branch that exists only in a small
region. A gate lets the weights follow the state. The OMGP strategy fits its output bias (the
constant part of the logits) in the E-step, the way the paper's constant Π is updated there, and
the whole gate in the M-step; after training it can fit the gate to the final q(Z) outright
(``fit_iterations``, :meth:`OMGPVariationalStrategy.fit_gate
<cgp_gpytorch.variational.OMGPVariationalStrategy.fit_gate>`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .._validation import check_positive_int

__all__ = ["StateGating"]


class StateGating(nn.Module):
    """Logits :math:`g(\\mathbf x)` ``[n, M]`` of the mixing weights: a small SiLU MLP.

    :param num_inputs: Dx (the strategy's inputs are standardised states).
    :param num_modes: M.
    :param hidden_dims: hidden widths.
    :param lr_ratio: the gate's M-step learning rate relative to the base's (default 0.1; 0
        leaves the state dependence at zero, which is exactly the paper's constant Π).
    :param fit_iterations: L-BFGS iterations with which the model fits the whole gate to the
        final q(Z) once training has ended (default 0: none). The M-step moves the gate only as
        far as its few hundred Adam steps per round take it, and the slow rate that keeps EM
        mobile (below) leaves it short of what the final responsibilities say (a trained gate
        can give a mode a visible weight where the responsibilities give it almost none). After
        training no E-step follows that a sharp gate could lock, so the fit is safe there. Few iterations act as
        a regulariser: a gate this flexible keeps raising its fit by learning which of several
        valid modes each demonstration took.

    The last layer starts at zero, so :math:`\\Pi(\\mathbf x) = 1/M` everywhere until the E-step
    has seen the responsibilities. Why the slower rate: a gate fitted at the base's rate follows
    the current q(Z) so closely that it becomes as sharp as q(Z) and the E-step can no longer move
    a point to another component (measured in ``docs/results/benchmarks.md``).
    """

    def __init__(self, num_inputs: int, num_modes: int, hidden_dims: Sequence[int] = (32, 32),
                 lr_ratio: float = 0.1, fit_iterations: int = 0):
        super().__init__()
        if not (isinstance(lr_ratio, (int, float)) and not isinstance(lr_ratio, bool)
                and 0.0 <= float(lr_ratio) < float("inf")):
            raise ValueError(f"`lr_ratio` must be a finite float >= 0, got {lr_ratio!r}.")
        self.lr_ratio = float(lr_ratio)
        self.fit_iterations = check_positive_int("fit_iterations", fit_iterations, minimum=0)
        dims = (int(num_inputs), *(int(h) for h in hidden_dims))
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.SiLU()]
        last = nn.Linear(dims[-1], int(num_modes))
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*layers, last)

    def forward(self, x: Tensor) -> Tensor:
        param = next(self.parameters())
        return self.net(x.to(param.dtype))

    @property
    def output_bias(self) -> nn.Parameter:
        """The last layer's bias ``[M]``: the state-independent part of the logits."""
        return self.net[-1].bias


def make_gating(mixing: str, num_inputs: int, num_modes: int, dtype: torch.dtype,
                lr_ratio: float = 0.1, fit_iterations: int = 0) -> nn.Module | None:
    """The gate for a model's ``mixing`` option: ``"constant"`` → None, ``"state"`` →
    :class:`StateGating` (with ``lr_ratio`` and ``fit_iterations``)."""
    if mixing == "constant":
        return None
    if mixing == "state":
        return StateGating(num_inputs, num_modes, lr_ratio=lr_ratio,
                           fit_iterations=fit_iterations).to(dtype)
    raise ValueError(f"`mixing` must be 'constant' or 'state', got {mixing!r}.")
