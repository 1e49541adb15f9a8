"""The deterministic initialisation separates crossing branches without restarts."""

import itertools

import torch

import cgp_gpytorch as cg
from cgp_gpytorch.datasets import changing_modality
from cgp_gpytorch.variational import initial_inducing_points, principal_order
from cgp_gpytorch.variational.initialization import kmeans_1d
from tests.conftest import association_accuracy, crossing_lines


def _sum_of_squares(values, labels):
    return sum(float((values[labels == c] - values[labels == c].mean()).square().sum())
               for c in labels.unique())


def test_kmeans_1d_is_the_global_optimum():
    """Against every labelling of a few points: the dynamic programme finds the least sum of squares."""
    gen = torch.Generator().manual_seed(0)
    for _ in range(40):
        n = int(torch.randint(1, 7, (1,), generator=gen))
        k = int(torch.randint(1, 4, (1,), generator=gen))
        values = torch.randn(n, generator=gen, dtype=torch.float64)
        labels = kmeans_1d(values, k)
        assert labels.shape == (n,) and int(labels.max()) < k
        best = min(_sum_of_squares(values, torch.tensor(p))
                   for p in itertools.product(range(min(k, n)), repeat=n))
        assert abs(_sum_of_squares(values, labels) - best) < 1e-9


def test_kmeans_1d_gives_small_groups_their_own_cluster():
    """Four separated groups of sizes 5, 2, 2, 1 (Lloyd's algorithm from the quantiles puts two
    centres in the large group and merges the small ones)."""
    groups = [[1.5, 1.52, 1.49, 1.51, 1.5], [0.8, 0.82], [-0.8, -0.78], [-1.5]]
    values = torch.tensor([v for g in groups for v in g], dtype=torch.float64)
    labels = kmeans_1d(values, 4).split([len(g) for g in groups])
    assert all(len(g.unique()) == 1 for g in labels)  # no group is split
    firsts = [int(g[0]) for g in labels]
    assert len(set(firsts)) == 4  # no two groups share a cluster
    assert firsts == sorted(firsts, reverse=True)  # labels count up from the lowest values


def test_four_branches_are_not_merged_at_initialisation():
    """Where four branches are active (x < 1), each component holds one branch right after the
    initialisation (seeds where the quantile-started k-means merged the two lower branches)."""
    for seed in (0, 1):
        x, y, branch = changing_modality(n=200, noise=0.05, seed=seed)
        model = cg.SparseOMGP(x, y, num_modes=4, seed=seed)
        early = x[:, 0] < 1
        assert association_accuracy(model.responsibilities[early], branch[early]) > 0.95, seed


def test_crossing_lines_separated_from_default_initialisation():
    x, y, sign = crossing_lines(n=100, noise=0.1, seed=0)
    model = cg.SparseOMGP(x, y, num_modes=2)
    assert association_accuracy(model.responsibilities, sign) > 0.9  # before any training
    cg.fit(model, rounds=4, m_steps=100, lr=0.01, progress=False)
    assert association_accuracy(model.responsibilities, sign) > 0.95


def _oracle_accuracy(x, y, sign, slopes=None):
    """Accuracy of assigning each point to the nearer true branch ±slopes·x: the noise ceiling."""
    slopes = torch.ones(y.shape[-1], dtype=y.dtype) if slopes is None else slopes
    up = (y - x * slopes).square().sum(-1)
    down = (y + x * slopes).square().sum(-1)
    pred = torch.where(up < down, 1.0, -1.0)
    return float((pred == sign).double().mean())


def test_initialisation_reaches_the_noise_ceiling_on_many_seeds():
    """Points near the crossing are ambiguous at noise 0.1; the assignment from the deterministic
    initialisation (+ E-step, no hyperparameter training) is within 3 points of an oracle that
    knows the true lines, on every seed."""
    for seed in range(6):
        x, y, sign = crossing_lines(n=100, noise=0.1, seed=seed)
        for m in (2, 3):
            model = cg.SparseOMGP(x, y, num_modes=m)
            model.e_step()
            assert association_accuracy(model.responsibilities, sign) >= _oracle_accuracy(x, y, sign) - 0.03, (seed, m)


def test_initialisation_is_deterministic_and_beats_random_restarts():
    x, y, sign = crossing_lines(n=100, noise=0.1, seed=4)
    a = cg.SparseOMGP(x, y, num_modes=2)
    b = cg.SparseOMGP(x, y, num_modes=2)
    assert torch.equal(a.responsibilities, b.responsibilities)
    seq = association_accuracy(a.responsibilities, sign)
    rand = []
    for seed in range(4):
        m = cg.SparseOMGP(x, y, num_modes=2, init="random", seed=seed)
        m.e_step()
        rand.append(association_accuracy(m.responsibilities, sign))
    a.e_step()
    assert association_accuracy(a.responsibilities, sign) >= seq - 0.02
    assert seq > 0.9 and seq >= min(rand)


def test_multi_output_shares_one_assignment():
    for d in (2, 4):
        x, y1, sign = crossing_lines(n=100, noise=0.1, seed=1)
        gen = torch.Generator().manual_seed(d)
        slopes = torch.linspace(0.8, 1.2, d, dtype=torch.float64)  # steep crossings: see the note in _omgp_base
        y = sign.unsqueeze(-1) * x * slopes + 0.1 * torch.randn(100, d, generator=gen, dtype=torch.float64)
        model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=20)
        cg.fit(model, rounds=2, m_steps=50, lr=0.01, progress=False)
        assert model.responsibilities.shape == (100, 2)
        assert association_accuracy(model.responsibilities, sign) >= _oracle_accuracy(x, y, sign, slopes) - 0.02
        pred = model.predict(torch.tensor([[0.8]], dtype=torch.float64))
        assert pred.event_shape == torch.Size([d])
        means = pred.component_means[0]  # [M, D]: one component per branch, all outputs together
        expected = torch.stack([0.8 * slopes, -0.8 * slopes])
        err = min((means - expected).abs().max(), (means.flip(0) - expected).abs().max())
        assert err < 0.15


def test_inducing_point_initialisation():
    x = torch.linspace(0, 1, 40, dtype=torch.float64).unsqueeze(-1)
    z = initial_inducing_points(x, 5)
    assert torch.allclose(z[:, 0], torch.tensor([0, 0.2564, 0.5128, 0.7436, 1.0], dtype=torch.float64), atol=2e-2)
    assert torch.equal(initial_inducing_points(x, 40), x)
    gen = torch.Generator().manual_seed(0)
    x2 = torch.cat([torch.randn(50, 2, generator=gen, dtype=torch.float64) + 5,
                    torch.randn(50, 2, generator=gen, dtype=torch.float64) - 5])
    z2 = initial_inducing_points(x2, 2)
    assert sorted(z2[:, 0].round().tolist()) == [-5.0, 5.0]


def test_principal_order_sorts_along_main_direction():
    t = torch.linspace(-1, 1, 20, dtype=torch.float64)
    x = torch.stack([t, 2 * t], -1)[torch.randperm(20, generator=torch.Generator().manual_seed(0))]
    order = principal_order(x)
    proj = x[order, 0]
    assert (proj.diff() > 0).all() or (proj.diff() < 0).all()
