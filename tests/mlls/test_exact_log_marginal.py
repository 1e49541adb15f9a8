"""The exact GP log marginal likelihood and its closed-form gradients."""

import pytest
import torch

from cgp_gpytorch.mlls import exact_log_marginal
from cgp_gpytorch.mlls.exact import GaussianLogLikelihood


def _spd(d: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(d, n, n, generator=g, dtype=torch.float64)
    return x @ x.mT / n + 0.1 * torch.eye(n, dtype=torch.float64)


@pytest.mark.parametrize("shared", [False, True])
def test_value_is_the_sum_of_gaussian_log_densities(shared):
    d, n = 3, 7
    k = _spd(1 if shared else d, n, 0)
    y = torch.randn(d, n, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    noise = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    cov = (k[0] if shared else k) + noise.reshape(-1, 1, 1) * torch.eye(n, dtype=torch.float64)
    expected = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=torch.float64), cov).log_prob(y).sum()
    got = exact_log_marginal(k[0] if shared else k, y, noise)
    assert torch.allclose(got, expected, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("a_batch", [3, 1])
def test_gradients_pass_gradcheck(a_batch):
    """Finite differences of the covariance (full or shared over the outputs) and targets."""
    base = _spd(a_batch, 5, 2)
    sym = torch.zeros_like(base, requires_grad=True)
    y = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)

    def f(s, t):
        return GaussianLogLikelihood.apply(base + s + s.mT, t, 0.0)

    assert torch.autograd.gradcheck(f, (sym, y))


def test_gradients_equal_autograd_through_the_cholesky_factor():
    k = _spd(2, 30, 3).requires_grad_()
    y = torch.randn(2, 30, dtype=torch.float64, requires_grad=True)
    noise = torch.tensor([0.05, 0.5], dtype=torch.float64, requires_grad=True)
    exact_log_marginal(k, y, noise).backward()
    got = (k.grad, y.grad, noise.grad)
    k2, y2, noise2 = (t.detach().clone().requires_grad_() for t in (k, y, noise))
    cov = k2 + noise2.reshape(-1, 1, 1) * torch.eye(30, dtype=torch.float64)
    chol = torch.linalg.cholesky(cov)
    alpha = torch.linalg.solve_triangular(chol, y2.unsqueeze(-1), upper=False)
    (-0.5 * alpha.square().sum() - chol.diagonal(dim1=-2, dim2=-1).log().sum()).backward()
    # the closed form's ∂/∂K is symmetric; autograd's through the factor may not be: compare the
    # symmetric parts (a symmetric K only sees those)
    assert torch.allclose(got[0], 0.5 * (k2.grad + k2.grad.mT), atol=1e-10)
    assert torch.allclose(got[1], y2.grad, atol=1e-10)
    assert torch.allclose(got[2], noise2.grad, atol=1e-10)
