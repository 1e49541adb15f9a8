"""num_modes="auto": the Dirichlet-process OMGP chooses M."""

import pytest
import torch

import cgp_gpytorch as cg
from tests.conftest import crossing_lines


@pytest.mark.parametrize("cls", [cg.SparseOMGP, cg.CGPFlow], ids=lambda c: c.__name__)
def test_auto_picks_two_modes_on_crossing_lines(cls, tmp_path):
    x, y, _ = crossing_lines(n=100, seed=0)
    kwargs = {"hidden_dims": (8, 8)} if cls is cg.CGPFlow else {}
    model = cls(x, y, num_modes="auto", **kwargs)
    assert model.num_modes_chosen == 2
    assert model.responsibilities.shape == (100, 2)
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = cg.load(path)  # the choice is saved: no refit, same predictions
    xs = torch.tensor([[0.3]], dtype=torch.float64)
    assert torch.equal(loaded.predict(xs).log_prob(xs), model.predict(xs).log_prob(xs))


def test_bad_num_modes_string():
    x, y, _ = crossing_lines(n=20)
    with pytest.raises(ValueError, match="num_modes.*'auto'"):
        cg.SparseOMGP(x, y, num_modes="many")
