"""Small synthetic multimodal data sets for examples, tests and benchmarks."""

from __future__ import annotations

import torch

__all__ = ["crossing_lines", "changing_modality", "changing_modality_branches"]


def crossing_lines(n: int = 100, noise: float = 0.1, seed: int = 0, dtype=torch.float64):
    """Two lines y = x and y = -x crossing at the origin, x ~ U(-1, 1).

    :return: ``(x [n, 1], y [n, 1], branch [n])`` with branch 0 for y = x and 1 for y = -x.
    """
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=dtype) * 2 - 1
    branch = (torch.rand(n, generator=gen) < 0.5).long()
    sign = 1 - 2 * branch.to(dtype)
    y = sign.unsqueeze(-1) * x + noise * torch.randn(n, 1, generator=gen, dtype=dtype)
    return x, y, branch


def changing_modality_branches(x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The branches of :func:`changing_modality` at inputs ``x`` ``[n]``: a list of
    ``(mean [n], active [n] bool)``."""
    return [
        (1.5 + 0.5 * torch.sin(2 * x), x < 3.0),  # top branch, ends at x = 3
        (0.5 + 0.3 * torch.cos(3 * x), x < 2.0),  # ends at x = 2
        (-0.5 + 0.3 * x.clamp_max(1.0) - 0.3, x < 1.0),  # ends at x = 1
        (-1.5 + 0.4 * torch.sin(x), torch.ones_like(x, dtype=torch.bool)),  # always there
    ]


def changing_modality(n: int = 400, noise: float = 0.05, seed: int = 0, low: float = 0.0,
                      high: float = 4.0, dtype=torch.float64):
    """A 1-D policy whose number of modes changes with the state: 4 branches for x < 1, then
    3, 2 and 1 (branches end abruptly at x = 1, 2, 3). Each point picks one of the branches
    active at its x uniformly.

    :return: ``(x [n, 1], y [n, 1], branch [n])``.
    """
    gen = torch.Generator().manual_seed(seed)
    x = low + (high - low) * torch.rand(n, generator=gen, dtype=dtype)
    branches = changing_modality_branches(x)
    means = torch.stack([b[0] for b in branches], -1)  # [n, 4]
    active = torch.stack([b[1] for b in branches], -1).to(dtype)
    choice = torch.multinomial(active, 1, generator=gen).squeeze(-1)
    y = means.gather(-1, choice.unsqueeze(-1)) + noise * torch.randn(n, 1, generator=gen, dtype=dtype)
    return x.unsqueeze(-1), y, choice
