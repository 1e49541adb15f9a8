import os

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("CGP_SMOKE", "1")


def crossing_lines(n=100, noise=0.1, seed=0, dtype=torch.float64):
    """y = ±x on x ∈ [-1, 1]; returns (x [n,1], y [n,1], branch sign [n])."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen, dtype=dtype) * 2 - 1
    sign = torch.where(torch.rand(n, generator=gen) < 0.5, 1.0, -1.0).to(dtype)
    y = sign.unsqueeze(-1) * x + noise * torch.randn(n, 1, generator=gen, dtype=dtype)
    return x, y, sign


def association_accuracy(resp, labels):
    """Purity of the hard assignment: each component counts as the branch most of its points
    belong to (so a spare component that takes part of one branch is not an error, while a
    component that bounces between branches at a crossing is)."""
    pred = resp.argmax(-1)
    correct = 0
    for comp in pred.unique():
        members = labels[pred == comp]
        correct += int(max((members == c).sum() for c in members.unique()))
    return correct / labels.numel()


@pytest.fixture
def lines():
    return crossing_lines()
