"""Stick-breaking algebra against brute force and Monte Carlo."""

import pytest
import torch
from torch.distributions import Beta, Gamma

from cgp_gpytorch.dp import sticks


def test_log_stick_weights_match_the_product_and_sum_to_one():
    gen = torch.Generator().manual_seed(0)
    v = torch.rand(5, 6, generator=gen, dtype=torch.float64)
    w = sticks.stick_weights(v)
    assert w.shape == (5, 7)
    brute = torch.empty(5, 7, dtype=torch.float64)
    for t in range(7):
        rest = torch.prod(1 - v[:, :t], -1)
        brute[:, t] = (v[:, t] if t < 6 else 1.0) * rest
    assert torch.allclose(w, brute, rtol=1e-12)
    assert torch.allclose(w.sum(-1), torch.ones(5, dtype=torch.float64))


def test_single_stick_is_weight_one():
    w = sticks.stick_weights(torch.zeros(3, 0, dtype=torch.float64))
    assert torch.equal(w, torch.ones(3, 1, dtype=torch.float64))


def test_expectations_match_monte_carlo():
    a = torch.tensor([2.0, 0.7, 5.0, 1.3], dtype=torch.float64)
    b = torch.tensor([1.5, 3.0, 0.4, 2.2], dtype=torch.float64)
    torch.manual_seed(0)
    v = Beta(a, b).sample(torch.Size([200_000]))
    log_w = sticks.log_stick_weights(v)
    mean_w = sticks.expected_stick_weights(a, b)
    assert float(mean_w.sum()) == pytest.approx(1.0, abs=1e-12)
    se = log_w.exp().std(0) / 200_000**0.5
    assert ((mean_w - log_w.exp().mean(0)).abs() < 5 * se).all()
    exp_log = sticks.expected_log_stick_weights(a, b)
    se = log_w.std(0) / 200_000**0.5
    assert ((exp_log - log_w.mean(0)).abs() < 5 * se).all()


def test_stick_kl_with_gamma_alpha_matches_monte_carlo():
    """E_q(α) KL(q(v) ‖ p(v | α)) + KL(q(α) ‖ p(α)) against a Monte-Carlo estimate of
    E_q[log q(v) + log q(α) - log p(v | α) - log p(α)]."""
    a = torch.tensor([3.0, 1.2], dtype=torch.float64)
    b = torch.tensor([0.8, 2.5], dtype=torch.float64)
    q_alpha = Gamma(torch.tensor(4.0, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64))
    p_alpha = Gamma(torch.tensor(1.0, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
    exact = sticks.stick_kl(a, b, q_alpha=q_alpha, p_alpha=p_alpha)
    torch.manual_seed(1)
    num = 400_000
    v = Beta(a, b).sample(torch.Size([num]))
    alpha = q_alpha.sample(torch.Size([num]))
    prior_v = Beta(torch.ones_like(v), alpha.unsqueeze(-1).expand_as(v))
    terms = (Beta(a, b).log_prob(v).sum(-1) + q_alpha.log_prob(alpha)
             - prior_v.log_prob(v).sum(-1) - p_alpha.log_prob(alpha))
    assert float(exact) == pytest.approx(float(terms.mean()), abs=5 * float(terms.std()) / num**0.5)
    fixed = sticks.stick_kl(a, b, alpha=torch.tensor(2.0, dtype=torch.float64))
    direct = torch.distributions.kl_divergence(Beta(a, b), Beta(torch.ones(2, dtype=torch.float64),
                                                                 torch.full((2,), 2.0, dtype=torch.float64)))
    assert torch.allclose(fixed, direct.sum())
