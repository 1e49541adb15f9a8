"""The condition extractor h: which objects remain (31 non-empty subsets)."""

import itertools

import numpy as np
import pytest
import torch

from cgp_gpytorch_tasks.object_swiping import INITIAL_POSITIONS_CM
from cgp_gpytorch_tasks.object_swiping.condition import (
    N_SUBSETS,
    RemainingObjectsCondition,
    remaining_mask,
    subset_from_index,
    subset_index,
)

P0 = torch.as_tensor(np.array(INITIAL_POSITIONS_CM))


def _state(mask, dtype=torch.float64):
    """The observation of the initial layout with the objects not in ``mask`` set to 0."""
    m = torch.as_tensor(mask, dtype=torch.bool)
    return (P0 * m[:, None]).reshape(10).to(dtype)


ALL_MASKS = [np.array(bits, dtype=bool) for bits in itertools.product([False, True], repeat=5)
             if any(bits)]


def test_all_31_subsets():
    assert N_SUBSETS == 31 and len(ALL_MASKS) == 31
    mask_h, onehot_h, index_h = (RemainingObjectsCondition(e) for e in ("mask", "one_hot", "index"))
    assert (mask_h.out_dim, onehot_h.out_dim, index_h.out_dim) == (5, 31, 1)
    seen = set()
    for m in ALL_MASKS:
        i = subset_index(m)
        assert isinstance(i, int) and 0 <= i < 31 and i == int((m * 2 ** np.arange(5)).sum()) - 1
        assert np.array_equal(subset_from_index(i), m)
        seen.add(i)
        s = _state(m)
        assert torch.equal(mask_h(s), torch.as_tensor(m, dtype=torch.float64))
        oh = onehot_h(s)
        assert oh.shape == (31,) and oh.sum() == 1 and int(oh.argmax()) == i
        assert index_h(s).item() == i + 1  # the paper's integer 1..31
    assert seen == set(range(31))
    # batched: all 31 states at once agree with the one-by-one results
    batch = torch.stack([_state(m) for m in ALL_MASKS])
    oh = onehot_h(batch)
    assert oh.shape == (31, 31) and torch.equal(oh, torch.eye(31, dtype=torch.float64)[
        [subset_index(m) for m in ALL_MASKS]])
    idx = subset_index(mask_h(batch).bool())
    assert isinstance(idx, torch.Tensor) and idx.tolist() == [subset_index(m) for m in ALL_MASKS]
    assert subset_index(np.stack(ALL_MASKS)).tolist() == idx.tolist()


def test_zero_for_fallen_convention_and_shapes():
    h = RemainingObjectsCondition("mask")
    s = _state([True, False, True, True, False], dtype=torch.float32)
    assert torch.equal(h(s), torch.tensor([1.0, 0, 1, 1, 0]))
    assert h(s).dtype == torch.float32
    # an object anywhere on the table counts, however it was disturbed; only (0, 0) means fallen
    s2 = s.clone()
    s2[0:2] = torch.tensor([0.0, -19.5])
    s2[4:6] = torch.tensor([9.1, 0.0])
    assert torch.equal(h(s2), h(s))
    empty = torch.zeros(10)
    assert torch.equal(h(empty), torch.zeros(5))
    assert torch.equal(RemainingObjectsCondition("one_hot")(empty), torch.zeros(31))
    assert RemainingObjectsCondition("index")(empty).item() == 0
    # any batch shape
    x = torch.stack([s, empty, s2]).reshape(3, 1, 10).expand(3, 4, 10)
    assert h(x).shape == (3, 4, 5) and RemainingObjectsCondition("one_hot")(x).shape == (3, 4, 31)
    assert torch.equal(remaining_mask(np.zeros((2, 10))), torch.zeros(2, 5, dtype=torch.bool))


def test_under_autograd():
    h = RemainingObjectsCondition("one_hot")
    s = torch.stack([_state(m) for m in ALL_MASKS[:4]]).requires_grad_(True)
    out = h(s)
    assert not out.requires_grad
    loss = (s**2).sum() + (out * torch.arange(31.0, dtype=torch.float64)).sum()
    loss.backward()
    assert torch.allclose(s.grad, 2 * s.detach())  # h adds nothing to the gradient
    assert len(list(h.parameters())) == 0 and "one_hot" in repr(h)


def test_bad_arguments():
    with pytest.raises(ValueError, match="encoding"):
        RemainingObjectsCondition("binary")
    with pytest.raises(ValueError, match="threshold_cm"):
        RemainingObjectsCondition(threshold_cm=-1.0)
    h = RemainingObjectsCondition()
    with pytest.raises(ValueError, match="states"):
        h(torch.zeros(3, 8))
    with pytest.raises(ValueError, match="mask"):
        subset_index([False] * 5)
    with pytest.raises(ValueError, match="mask"):
        subset_index([1, 0, 1])
    with pytest.raises(ValueError, match="mask"):
        subset_index([2, 0, 0, 0, 0])
    for bad in (-1, 31, 2.0, True):
        with pytest.raises(ValueError, match="i must"):
            subset_from_index(bad)
