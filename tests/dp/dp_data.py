"""Synthetic data with a known number of branches for the Dirichlet-process tests."""

import torch

import cgp_gpytorch as cg


def parallel_curves(n=200, num_branches=4, separation=2.0, noise=0.1, seed=0, dtype=torch.float64):
    """``num_branches`` parallel curves y = sin(2x) + offset, offsets ``separation`` apart, x ~ U(-1, 1),
    each point on a branch chosen uniformly. Returns ``(x [n, 1], y [n, 1], branch [n])``."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=dtype) * 2 - 1
    branch = torch.randint(0, num_branches, (n,), generator=gen)
    offset = (branch.to(dtype) - (num_branches - 1) / 2) * separation
    y = offset.unsqueeze(-1) + torch.sin(2 * x) + noise * torch.randn(n, 1, generator=gen, dtype=dtype)
    return x, y, branch


def branch_data(num_branches, seed=0):
    """The 1-, 2- and 4-branch sets: one curve, two crossing lines, four well-separated curves."""
    if num_branches == 1:
        return parallel_curves(n=150, num_branches=1, seed=seed)
    if num_branches == 2:
        return cg.datasets.crossing_lines(n=150, seed=seed)
    if num_branches == 4:
        return parallel_curves(n=200, num_branches=4, seed=seed)
    raise ValueError(num_branches)
