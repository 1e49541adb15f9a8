"""The hand-written backward passes of the M-step's hot path, checked against autograd.

``_rbf_statistics`` (the whitened [M, P, N] kernel statistics) and ``_collapsed_core`` (the
[P, P] algebra of the collapsed bound) replace autograd with closed-form gradients; each is
compared with finite differences (gradcheck) and with the plain autograd formula it replaces, and
the whole bound with the generic-kernel path that does not use them. The last tests check that
the bound and its gradients stay accurate where K_uu is ill-conditioned.
"""

import copy

import gpytorch
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch._linalg import negligible
from cgp_gpytorch.variational import _omgp_math as om
from cgp_gpytorch.variational._collapsed_core import collapsed_core
from cgp_gpytorch.variational._rbf_statistics import rbf_weighted_statistics
from tests.conftest import crossing_lines

F64 = torch.float64


@pytest.mark.parametrize("num_inputs,ard", [(1, True), (2, True), (3, False)])
def test_rbf_statistics_values_and_gradients(num_inputs, ard):
    torch.manual_seed(num_inputs)
    m, p, n, d = 2, 4, 7, 3
    lengthscale = (torch.rand(m, 1, num_inputs if ard else 1, dtype=F64) + 0.5).requires_grad_()
    outputscale = (torch.rand(m, dtype=F64) + 0.5).requires_grad_()
    z = torch.randn(m, p, num_inputs, dtype=F64, requires_grad=True)
    x = torch.randn(n, num_inputs, dtype=F64, requires_grad=True)
    w = torch.rand(m, n, dtype=F64, requires_grad=True)
    y = torch.randn(n, d, dtype=F64, requires_grad=True)
    chol = _lower_factor(m, p, seed=num_inputs).requires_grad_()
    inputs = (lengthscale, outputscale, z, chol, x, w, y)
    assert torch.autograd.gradcheck(rbf_weighted_statistics, inputs)

    stat, c = rbf_weighted_statistics(*inputs)
    a = torch.linalg.solve_triangular(chol, om.scaled_rbf(lengthscale, outputscale, z, x), upper=False)
    aw = a * w.unsqueeze(-2)
    torch.testing.assert_close(stat, aw @ a.mT, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(c, aw @ y, rtol=1e-12, atol=1e-14)


def _lower_factor(m, p, seed):
    """A well-conditioned lower-triangular factor ``[m, p, p]`` (positive diagonal)."""
    gen = torch.Generator().manual_seed(100 + seed)
    low = 0.3 * torch.randn(m, p, p, generator=gen, dtype=F64).tril(-1)
    return low + torch.diag_embed(torch.rand(m, p, generator=gen, dtype=F64) + 0.8)


@pytest.mark.parametrize("num_inputs", [1, 2])
def test_rbf_statistics_skip_the_points_a_component_does_not_own(num_inputs):
    """Zero weights (a component's q(Z) after EM) take the compacted path: values and every
    gradient equal the plain formula over all points, and finite differences."""
    from cgp_gpytorch.variational._rbf_statistics import _owned_points

    gen = torch.Generator().manual_seed(10 + num_inputs)
    m, p, n, d = 3, 4, 30, 2
    lengthscale = (torch.rand(m, 1, num_inputs, generator=gen, dtype=F64) + 0.5).requires_grad_()
    outputscale = (torch.rand(m, generator=gen, dtype=F64) + 0.5).requires_grad_()
    z = torch.randn(m, p, num_inputs, generator=gen, dtype=F64, requires_grad=True)
    x = torch.randn(n, num_inputs, generator=gen, dtype=F64, requires_grad=True)
    y = torch.randn(n, d, generator=gen, dtype=F64, requires_grad=True)
    owner = torch.arange(n) % m  # each point owned by one component, plus a few shared
    w = torch.zeros(m, n, dtype=F64)
    w[owner, torch.arange(n)] = torch.rand(n, generator=gen, dtype=F64) + 0.1
    w[:, :3] = 0.5
    w[2] = 0.0  # an empty component
    order = _owned_points(w)
    assert order is not None and order.shape == (m, 12)  # 10 own + 2 shared; 30 in all
    chol = _lower_factor(m, p, seed=num_inputs).requires_grad_()
    params = (lengthscale, outputscale, z, chol, x, y)

    def fused(ls, os_, z, chol, x, y):
        return rbf_weighted_statistics(ls, os_, z, chol, x, w, y)

    def plain(ls, os_, z, chol, x, y):
        a = torch.linalg.solve_triangular(chol, om.scaled_rbf(ls, os_, z, x), upper=False)
        aw = a * w.unsqueeze(-2)
        return aw @ a.mT, aw @ y

    assert torch.autograd.gradcheck(fused, params)
    got, want = fused(*params), plain(*params)
    probe = [torch.randn(t.shape, generator=gen, dtype=F64) for t in want]
    g_got = torch.autograd.grad(sum((a * b).sum() for a, b in zip(got, probe, strict=True)), params)
    g_want = torch.autograd.grad(sum((a * b).sum() for a, b in zip(want, probe, strict=True)), params)
    for a, b in zip((*got, *g_got), (*want, *g_want), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)
    assert _owned_points(w.clone().requires_grad_()) is None  # ∂/∂w needs every point
    assert _owned_points(torch.ones(m, n, dtype=F64)) is None  # nothing to skip
    with cg.settings.skip_unowned_points(False):
        assert _owned_points(w) is None


def test_collapsed_core_matches_finite_differences_and_direct_formula():
    m, p, d = 2, 5, 3
    gen = torch.Generator().manual_seed(0)
    b = torch.randn(m, p, 2 * p, generator=gen, dtype=F64)
    c = torch.randn(m, p, d, generator=gen, dtype=F64)

    def core(b, c):  # S̃ from an unconstrained factor, so gradcheck stays in the PSD cone
        return collapsed_core(b @ b.mT, c)

    args = tuple(t.clone().requires_grad_() for t in (b, c))
    assert torch.autograd.gradcheck(core, args)

    s = b @ b.mT
    q = torch.eye(p, dtype=F64) + s
    expected = torch.stack([torch.logdet(q).sum(), (c * torch.linalg.solve(q, c)).sum(),
                            s.diagonal(dim1=-2, dim2=-1).sum()])
    torch.testing.assert_close(core(b, c), expected, rtol=1e-10, atol=1e-10)


def _trained_state(seed=0):
    """A fitted state moved off the E-step's optimum, with a well-conditioned K_uu (cond ≈ 1e2:
    round-off then stays far below the tolerances; at cond 1e10 the two paths differ by 1e-8)."""
    x, y, _ = crossing_lines(n=60, seed=seed)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=6)
    cg.fit(model, rounds=1, m_steps=5, progress=False)
    with torch.no_grad():
        model.base.gp.covar_module.base_kernel.lengthscale = torch.tensor([[[0.3]], [[0.45]]], dtype=F64)
        model.likelihood.noise = torch.tensor(0.05, dtype=F64)
    return model


def _grads(value, model):
    params = model.base.hyperparameters()
    return torch.autograd.grad(value, params, allow_unused=True, retain_graph=True)


def test_minibatch_bound_equals_the_per_point_formula():
    """The mini-batch bound from statistics = Σ_n r_nm E log N summed per point (the E-step's
    formula), in value and in every hyperparameter's gradient, for a q(f̄) that is not optimal."""
    model = _trained_state()
    strategy = model.base.strategy
    batch = torch.arange(0, 60, 3)
    x, y = model.train_inputs[batch], model.train_targets[batch]
    noise = model.likelihood.noise
    fused = strategy.elbo(x, y, noise, batch=batch)

    r = strategy.responsibilities[batch]
    mean, chol = (t.detach() for t in strategy.whitened_inducing_distribution())
    ell = om.expected_log_likelihood(strategy.kernel_terms(x), mean, chol, y, noise)
    per_point = (60 / 20) * ((r * ell).sum() - om.assignment_kl(r, strategy.mixing_matrix(x))) \
        - om.whitened_kl(mean, chol)
    torch.testing.assert_close(fused, per_point, rtol=1e-10, atol=1e-9)
    for a, b in zip(_grads(fused, model), _grads(per_point, model), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


class _SameScaleKernel(gpytorch.kernels.ScaleKernel):
    """A ScaleKernel by another name: routes the bound through the generic (autograd) path."""


@pytest.mark.parametrize("batched", [False, True])
def test_fused_bound_equals_the_generic_kernel_path(batched):
    model = _trained_state(seed=1)
    batch = torch.arange(1, 60, 2) if batched else None
    fused = model.objective(batch=batch)
    g_fused = _grads(fused, model)

    generic = copy.deepcopy(model)
    old = generic.base.gp.covar_module
    kernel = _SameScaleKernel(old.base_kernel, batch_shape=old.batch_shape).to(F64)
    kernel.raw_outputscale = old.raw_outputscale
    generic.base.gp.covar_module = kernel
    assert om.scaled_rbf_hyperparameters(kernel) is None
    reference = generic.objective(batch=batch)
    torch.testing.assert_close(fused, reference, rtol=1e-10, atol=1e-9)
    for a, b in zip(g_fused, _grads(reference, generic), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


def test_subnormal_responsibilities_are_flushed():
    """q(Z) never holds subnormal numbers (x86 computes with them ~100× slower), and tiny
    weights contribute to the statistics exactly what zeros do."""
    x, y, _ = crossing_lines(n=80, seed=2)
    model = cg.SparseOMGP(x, y, num_modes=3, num_inducing=12)
    model.e_step()
    r = model.responsibilities
    assert bool(((r == 0) | (r >= negligible(F64))).all())

    strategy = model.base.strategy
    ls, os_ = om.scaled_rbf_hyperparameters(strategy.model.covar_module)
    w = torch.rand(3, 80, dtype=F64)
    w_tiny = w.clone()
    w_tiny[:, ::7] = 1e-320
    w_zero = w.clone()
    w_zero[:, ::7] = 0.0
    with torch.no_grad():
        chol = strategy.kernel_terms(model.train_inputs).chol_uu
        tiny = rbf_weighted_statistics(ls, os_, strategy.inducing_points, chol, model.train_inputs,
                                       w_tiny, model.train_targets)
        zero = rbf_weighted_statistics(ls, os_, strategy.inducing_points, chol, model.train_inputs,
                                       w_zero, model.train_targets)
    for a, b in zip(tiny, zero, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("batched", [False, True])
def test_cgp_flow_objective_gradients_match_the_generic_path(batched):
    """CGP-Flow's latents enter the fused statistics as targets: the flow's gradients through them
    equal those of the generic-kernel path, full batch and mini-batch."""
    x, y, _ = crossing_lines(n=40, seed=3)
    model = cg.CGPFlow(x, y, num_modes=2, num_inducing=6, hidden_dims=(8,), rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        for p in model.head.parameters():
            p.add_(0.1 * torch.randn_like(p))
    generic = copy.deepcopy(model)
    old = generic.base.gp.covar_module
    kernel = _SameScaleKernel(old.base_kernel, batch_shape=old.batch_shape).to(F64)
    kernel.raw_outputscale = old.raw_outputscale
    generic.base.gp.covar_module = kernel
    batch = torch.arange(0, 40, 2) if batched else None
    values, grads = [], []
    for m in (model, generic):
        value = m.objective(batch=batch)
        values.append(value)
        grads.append(torch.autograd.grad(value, list(m.head.parameters())))
    torch.testing.assert_close(values[0], values[1], rtol=1e-9, atol=1e-8)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("used", ["stat", "targets"])
def test_rbf_statistics_backward_when_one_output_is_unused_and_the_batch_is_small(used):
    """Fewer points than inducing inputs (a small mini-batch) and only one statistic in the
    loss: the gradients still equal autograd's through the plain formula."""
    torch.manual_seed(5)
    m, p, n, d = 2, 6, 3, 2
    lengthscale = (torch.rand(m, 1, 1, dtype=F64) + 0.5).requires_grad_()
    outputscale = (torch.rand(m, dtype=F64) + 0.5).requires_grad_()
    z = torch.randn(m, p, 1, dtype=F64, requires_grad=True)
    x = torch.randn(n, 1, dtype=F64)
    w = torch.rand(m, n, dtype=F64)
    y = torch.randn(n, d, dtype=F64, requires_grad=True)
    chol = _lower_factor(m, p, seed=7).requires_grad_()
    pick = 0 if used == "stat" else 1

    def loss(*params):
        return rbf_weighted_statistics(*params[:4], x, w, params[4])[pick].square().sum()

    def reference(*params):
        a = torch.linalg.solve_triangular(params[3], om.scaled_rbf(*params[:3], x), upper=False)
        aw = a * w.unsqueeze(-2)
        return (aw @ a.mT if pick == 0 else aw @ params[4]).square().sum()

    params = (lengthscale, outputscale, z, chol, y)
    got = torch.autograd.grad(loss(*params), params, allow_unused=True, materialize_grads=True)
    want = torch.autograd.grad(reference(*params), params, allow_unused=True,
                               materialize_grads=True)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def _redundant_inducing_state():
    """50 inducing inputs on a line with lengthscale 4 (where the README's crossing-lines OMGP
    ends up after training): K_uu has cond ≈ 1e9 with the jitter."""
    x, y, _ = cg.datasets.crossing_lines(n=100)
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=50)
    with torch.no_grad():
        model.base.gp.covar_module.base_kernel.lengthscale = torch.tensor(4.0, dtype=F64)
        model.likelihood.noise = torch.tensor(0.03, dtype=F64)
    model.e_step(max_iters=5)
    return model


def test_bound_and_gradients_are_accurate_with_redundant_inducing_inputs():
    """A 1e-13 relative change of q(Z) moves the bound by round-off, not by 1e-3, and every
    hyperparameter's gradient by a small part of itself or by 1e-8 (the inducing inputs' is
    ≈ 2e-6 here; with the unwhitened statistics it moved by ≈ 5e5 and came out at ≈ 2e5)."""
    model = _redundant_inducing_state()
    strategy = model.base.strategy
    x, y = model.train_inputs, model.train_targets
    params = model.base.hyperparameters()
    r = strategy.responsibilities.clone()
    gen = torch.Generator().manual_seed(0)
    values, grads = [], []
    for _ in range(4):
        with torch.no_grad():
            strategy.responsibilities.copy_(r * (1 + 1e-13 * torch.rand(r.shape, generator=gen, dtype=F64)))
        value = strategy.collapsed_bound(x, y, model.likelihood.noise)
        grads.append(torch.autograd.grad(value, params))
        values.append(float(value.detach()))
    assert max(values) - min(values) < 1e-9 * abs(values[0])
    for per_param in zip(*grads, strict=True):
        stacked = torch.stack(per_param)
        spread = (stacked.max(0).values - stacked.min(0).values).norm()
        assert spread <= 1e-4 * stacked[0].norm() + 1e-8, (spread, stacked[0].norm())


def test_e_step_is_monotone_and_agrees_with_the_m_step_bound_with_redundant_inducing_inputs():
    model = _redundant_inducing_state()
    strategy, noise = model.base.strategy, model.likelihood.noise
    bounds = torch.tensor(model.e_step(max_iters=30, tol=0.0), dtype=F64)
    assert (bounds.diff() >= -1e-10 * bounds[-1].abs()).all(), bounds.diff().min()
    with torch.no_grad():
        m_step = float(strategy.collapsed_bound(model.train_inputs, model.train_targets, noise))
    assert m_step == pytest.approx(float(bounds[-1]), rel=1e-10)
