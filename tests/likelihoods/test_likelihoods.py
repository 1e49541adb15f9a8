"""The likelihoods as GPyTorch likelihoods: forward, expected_log_prob and marginal against
GPyTorch's Gaussian likelihood, the change of variables and the models' predictive."""

import math

import gpytorch
import pytest
import torch

import cgp_gpytorch as cg
from tests.conftest import crossing_lines

SMALL_FLOW = {"hidden_dims": (16, 16), "rtol": 1e-7, "atol": 1e-7}


def _data():
    x, y, _ = crossing_lines(n=25, seed=5)
    return x, torch.cat([y, 2.0 * y + 0.3 * x + 1.0], dim=-1)


def _gpytorch_gaussian(noise):
    ref = gpytorch.likelihoods.GaussianLikelihood().double()
    ref.noise = noise
    return ref


def test_component_expected_log_prob_is_gpytorchs_per_component():
    x, y = _data()
    model = cg.SparseOMGP(x, y, num_modes=2, num_inducing=8)
    lik = model.likelihood
    with torch.no_grad():
        q = model(x).components  # [D, M, N]
        ell = lik.expected_log_prob(model.train_targets, q)  # [N, M]
        ref = _gpytorch_gaussian(lik.noise)
        for m in range(2):
            expected = sum(ref.expected_log_prob(model.train_targets[:, d],
                                                 gpytorch.distributions.MultivariateNormal(
                                                     q.mean[d, m], torch.diag(q.variance[d, m])))
                           for d in range(2))
            assert torch.allclose(ell[:, m], expected, rtol=1e-12)
        r = model.responsibilities
        weighted = lik.expected_log_prob(model.train_targets, model(x), responsibilities=r)
        assert torch.allclose(weighted, (r * ell).sum(-1), rtol=1e-12)
    with pytest.raises(ValueError, match="responsibilities"):
        lik.expected_log_prob(model.train_targets, q, responsibilities=r[:3])


def test_gaussian_marginal_and_forward_are_gpytorchs():
    x, y = _data()
    model = cg.ExactGPPolicy(x, y)
    model.eval()
    lik = model.likelihood
    with torch.no_grad():
        q = model(x)  # batch [D]
        ours = lik.marginal(q)
        assert isinstance(ours, gpytorch.distributions.MultivariateNormal)
        for d in range(2):
            ref = _gpytorch_gaussian(lik.noise[d]).marginal(
                gpytorch.distributions.MultivariateNormal(q.mean[d], q.lazy_covariance_matrix[d]))
            assert torch.allclose(ours.covariance_matrix[d], ref.covariance_matrix, rtol=1e-12)
        f = q.mean
        targets = model.train_targets  # [D, N], standardised
        assert torch.allclose(lik(f).log_prob(targets),
                              torch.distributions.Normal(f, lik.noise.sqrt().unsqueeze(-1))
                              .log_prob(targets))


@pytest.mark.parametrize("cls", [cg.SparseOMGP, cg.CGPFlow, cg.ExactGPPolicy, cg.NGGP],
                         ids=lambda c: c.__name__)
def test_marginal_is_the_predictive_in_standardised_units(cls):
    """likelihood.marginal(model(x)) is the policy in the model's standardised units: its
    density is predict's times the standardisation's Jacobian."""
    x, y = _data()
    kwargs = {"num_modes": 2, "num_inducing": 8} if cls in (cg.SparseOMGP, cg.CGPFlow) else {}
    if cls in (cg.CGPFlow, cg.NGGP):
        kwargs.update(SMALL_FLOW)
    model = cls(x, y, **kwargs)
    model.eval()
    flow = cls in (cg.CGPFlow, cg.NGGP)
    with torch.no_grad():
        extra = {"x": x} if flow else {}
        standard = model.likelihood.marginal(model(x), **extra)
        y_std = model.y_transform(y)
        jacobian = model.y_transform.scale.log().sum()
        if cls is cg.ExactGPPolicy:  # GPyTorch's marginal: the joint over the states, per output;
            # the predictive is its marginal at each state
            each = torch.distributions.Normal(standard.mean, standard.variance.sqrt())
            ours = each.log_prob(y_std.mT).sum(0) - jacobian
            assert torch.allclose(ours, model.predict(x).log_prob(y), rtol=1e-9, atol=1e-9)
        else:
            assert torch.allclose(standard.log_prob(y_std) - jacobian, model.predict(x).log_prob(y),
                                  rtol=1e-9, atol=1e-9)


def test_flow_expected_log_prob_adds_the_log_det():
    x, y = _data()
    model = cg.CGPFlow(x, y, num_modes=2, num_inducing=8, **SMALL_FLOW)
    with torch.no_grad():  # a flow away from the identity
        for p in model.head.flow.parameters():
            p.add_(0.05 * torch.randn_like(p))
        lik = model.likelihood
        latents, logdet = lik.latents(model.train_targets, x)
        assert logdet.abs().max() > 1e-3
        r = model.responsibilities
        ours = lik.expected_log_prob(model.train_targets, model(x), x=x, responsibilities=r)
        base = lik.base.expected_log_prob(latents, model(x), responsibilities=r)
        assert torch.allclose(ours, base + logdet, rtol=1e-12)
        per_component = lik.expected_log_prob(model.train_targets, model(x), x=x)
        assert torch.allclose(per_component, lik.base.expected_log_prob(latents, model(x))
                              + logdet.unsqueeze(-1), rtol=1e-12)


def test_flow_forward_is_the_noise_through_the_flow():
    """forward(f) at states x: log N(φ⁻¹(y) | f, σ²) + log|det ∂φ⁻¹/∂y| (change of variables)."""
    x, y = _data()
    model = cg.NGGP(x, y, **SMALL_FLOW)
    with torch.no_grad():
        for p in model.head.flow.parameters():
            p.add_(0.05 * torch.randn_like(p))
        lik = model.likelihood
        f = 0.1 * torch.randn(25, 2, dtype=torch.float64)
        y_std = model.train_targets
        latents, logdet = lik.latents(y_std, x)
        noise = lik.noise
        expected = torch.distributions.Normal(f, noise.sqrt()).log_prob(latents).sum(-1) + logdet
        assert torch.allclose(lik.forward(f, x=x).log_prob(y_std),
                              expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="states"):
        lik.forward(f)
    with pytest.raises(ValueError, match="states"):
        lik.marginal(model(x))
    assert math.isfinite(float(lik.regularization()))
