"""State-dependent mixing weights for the OMGP: :math:`\\Pi(\\mathbf x) = \\mathrm{softmax}(g(\\mathbf x))`.

The OMGP's prior over assignments is an :math:`N \\times M` matrix :math:`\\Pi` (paper, Eq. for
:math:`p(\\mathbf Z)`), usually taken constant over the inputs. Where the number of modes changes
with the state, a constant :math:`\\Pi` keeps giving a component its share at states where its
branch has ended (that mass is wasted) and under-weights a branch that exists only in a small
region. A gate lets the weights follow the state; the OMGP strategy fits it in the M-step.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["StateGating"]


class StateGating(nn.Module):
    """Logits :math:`g(\\mathbf x)` ``[n, M]`` of the mixing weights: a small SiLU MLP.

    :param num_inputs: Dx (the strategy's inputs are standardised states).
    :param num_modes: M.
    :param hidden_dims: hidden widths.

    The last layer starts at zero, so :math:`\\Pi(\\mathbf x) = 1/M` everywhere until the M-step
    has seen the responsibilities.
    """

    def __init__(self, num_inputs: int, num_modes: int, hidden_dims: Sequence[int] = (32, 32)):
        super().__init__()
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


def make_gating(mixing: str, num_inputs: int, num_modes: int, dtype: torch.dtype) -> nn.Module | None:
    """The gate for a model's ``mixing`` option: ``"constant"`` → None, ``"state"`` → :class:`StateGating`."""
    if mixing == "constant":
        return None
    if mixing == "state":
        return StateGating(num_inputs, num_modes).to(dtype)
    raise ValueError(f"`mixing` must be 'constant' or 'state', got {mixing!r}.")
