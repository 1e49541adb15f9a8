"""Condition extractors h(x): shapes, training, conversion and errors."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cgp_gpytorch.conditions import (
    FunctionCondition,
    IdentityCondition,
    MLPCondition,
    as_condition,
)

torch.set_num_threads(1)


def test_identity_condition():
    cond = IdentityCondition(3)
    x = torch.randn(4, 5, 3)
    assert cond.out_dim == 3 and cond(x) is x
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        cond(torch.randn(4, 2))
    unbound = IdentityCondition()
    assert unbound.out_dim is None
    assert as_condition(unbound, 2) is unbound and unbound.out_dim == 2
    with pytest.raises(ValueError, match="dim 2"):
        as_condition(unbound, 5)
    with pytest.raises(ValueError, match="in_dim"):
        IdentityCondition(0)


def test_mlp_condition_shapes_and_training():
    torch.manual_seed(0)
    cond = MLPCondition(4, 2, hidden=(16, 8), activation="tanh")
    x = torch.randn(7, 4)
    out = cond(x)
    assert out.shape == (7, 2) and cond.out_dim == 2 and cond.in_dim == 4
    assert cond(torch.randn(3, 7, 4)).shape == (3, 7, 2)
    out.pow(2).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in cond.parameters())
    linear = MLPCondition(4, 2, hidden=())
    assert len(list(linear.parameters())) == 2
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\]"):
        cond(torch.randn(7, 3))
    with pytest.raises(ValueError, match="activation"):
        MLPCondition(4, 2, activation="sigmoidish")
    with pytest.raises(TypeError, match="hidden"):
        MLPCondition(4, 2, hidden=64)
    with pytest.raises(ValueError, match="out_dim"):
        MLPCondition(4, 0)


def test_function_condition_plain_callable_and_module():
    cond = FunctionCondition(lambda x: x[..., :1] ** 2, out_dim=1)
    assert cond(torch.randn(5, 3)).shape == (5, 1)
    assert list(cond.parameters()) == []  # a plain function is not trained
    lin = nn.Linear(3, 2)
    mod = FunctionCondition(lin, out_dim=2)
    assert {id(p) for p in mod.parameters()} == {id(p) for p in lin.parameters()}
    assert "fn.weight" in mod.state_dict()
    with pytest.raises(ValueError, match="out_dim=2"):
        FunctionCondition(lambda x: x, out_dim=2)(torch.randn(5, 3))
    with pytest.raises(ValueError, match=r"returned \(3,\)"):
        FunctionCondition(lambda x: x.sum(0), out_dim=3)(torch.randn(5, 3))
    with pytest.raises(TypeError, match="not a torch.Tensor"):
        FunctionCondition(lambda x: 1.0, out_dim=1)(torch.randn(5, 3))
    with pytest.raises(TypeError, match="callable"):
        FunctionCondition(3, out_dim=1)


def test_as_condition_conversions():
    ident = as_condition(None, 3)
    assert isinstance(ident, IdentityCondition) and ident.out_dim == 3
    assert isinstance(as_condition("identity", 2), IdentityCondition)
    mlp = MLPCondition(3, 2)
    assert as_condition(mlp, 3) is mlp
    with pytest.raises(ValueError, match="dim 3"):
        as_condition(mlp, 4)
    lin = as_condition(nn.Linear(3, 5), 3)
    assert isinstance(lin, FunctionCondition) and lin.out_dim == 5
    probed = as_condition(lambda x: torch.cat([x, x.sin()], -1), 3)
    assert probed.out_dim == 6 and probed(torch.randn(2, 3)).shape == (2, 6)
    seq = as_condition(nn.Sequential(nn.Linear(3, 4), nn.Tanh()), 3)
    assert seq.out_dim == 4 and len(list(seq.parameters())) == 2


def test_as_condition_errors():
    with pytest.raises(TypeError, match="FunctionCondition"):
        as_condition(lambda x: x.numpy(force=False, bogus=1), 3)
    with pytest.raises(TypeError, match=r"\[N, H\]"):
        as_condition(lambda x: x.sum(), 3)
    with pytest.raises(TypeError, match="condition must be"):
        as_condition(42, 3)
    with pytest.raises(ValueError, match="identity"):
        as_condition("pca", 3)
    with pytest.raises(ValueError, match="in_dim"):
        as_condition(None, 0)
    with pytest.raises(TypeError, match="in_dim"):
        as_condition(None, 2.0)
