r"""Truncated stick-breaking: fractions :math:`v_t` to weights :math:`w_t`, and the Beta/Gamma
expectations the Dirichlet-process bound needs.

With T components and fractions :math:`v_1,\dots,v_{T-1}\in(0,1)` (:math:`v_T = 1`, the truncation),

.. math::
    w_t = v_t\prod_{s<t}(1 - v_s),\qquad \sum_{t=1}^T w_t = 1.

Under a factorised :math:`q(\mathbf v)=\prod_t\mathrm{Beta}(v_t\mid a_t, b_t)` the posterior mean
weights are :math:`\mathbb E[w_t] = \frac{a_t}{a_t+b_t}\prod_{s<t}\frac{b_s}{a_s+b_s}` (exact, by
independence), and they still sum to one.
"""

from __future__ import annotations

import torch
from torch.distributions import Beta, Gamma, kl_divergence

__all__ = ["log_stick_weights", "stick_weights", "expected_stick_weights",
           "expected_log_stick_weights", "expected_log_beta_prior", "stick_kl"]


def _clamp_unit(v: torch.Tensor) -> torch.Tensor:
    eps = torch.finfo(v.dtype).eps
    return v.clamp(eps, 1.0 - eps)


def log_stick_weights(v: torch.Tensor) -> torch.Tensor:
    r""":math:`\log w_t` ``[..., T]`` from fractions ``v`` ``[..., T-1]`` (clamped into (0, 1))."""
    v = _clamp_unit(v)
    zero = torch.zeros(*v.shape[:-1], 1, dtype=v.dtype, device=v.device)
    log_v = torch.cat([v.log(), zero], -1)
    prefix = torch.cat([zero, torch.log1p(-v).cumsum(-1)], -1)
    return log_v + prefix


def stick_weights(v: torch.Tensor) -> torch.Tensor:
    """Weights ``[..., T]`` from fractions ``[..., T-1]``."""
    return log_stick_weights(v).exp()


def expected_stick_weights(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    r""":math:`\mathbb E_q[w_t]` ``[T]`` under independent :math:`\mathrm{Beta}(a_t, b_t)` ``[T-1]``."""
    mean_v = a / (a + b)
    one = torch.ones(1, dtype=a.dtype, device=a.device)
    return torch.cat([mean_v, one]) * torch.cat([one, torch.cumprod(1 - mean_v, 0)])


def expected_log_stick_weights(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    r""":math:`\mathbb E_q[\log w_t]` ``[T]``: :math:`\psi(a_t)-\psi(a_t+b_t)+\sum_{s<t}[\psi(b_s)-\psi(a_s+b_s)]`."""
    total = torch.digamma(a + b)
    zero = torch.zeros(1, dtype=a.dtype, device=a.device)
    log_v = torch.cat([torch.digamma(a) - total, zero])
    log_1mv = torch.digamma(b) - total
    return log_v + torch.cat([zero, log_1mv.cumsum(0)])


def expected_log_beta_prior(a: torch.Tensor, b: torch.Tensor, mean_alpha: torch.Tensor,
                            mean_log_alpha: torch.Tensor) -> torch.Tensor:
    r""":math:`\sum_t\mathbb E_{q(v_t)q(\alpha)}\log\mathrm{Beta}(v_t\mid 1,\alpha)
    = \sum_t\big[\mathbb E\log\alpha + (\mathbb E\alpha - 1)(\psi(b_t) - \psi(a_t+b_t))\big]`."""
    log_1mv = torch.digamma(b) - torch.digamma(a + b)
    return (mean_log_alpha + (mean_alpha - 1) * log_1mv).sum()


def stick_kl(a: torch.Tensor, b: torch.Tensor, alpha: torch.Tensor | None = None,
             q_alpha: Gamma | None = None, p_alpha: Gamma | None = None) -> torch.Tensor:
    r"""The stick part of the KL:
    :math:`\mathbb E_{q(\alpha)}\mathrm{KL}(q(\mathbf v)\|p(\mathbf v\mid\alpha)) + \mathrm{KL}(q(\alpha)\|p(\alpha))`
    for :math:`q(v_t) = \mathrm{Beta}(a_t, b_t)` ``[T-1]`` and either a fixed ``alpha`` or
    ``q_alpha``/``p_alpha`` (Gamma guide and prior). All terms in closed form.
    """
    if q_alpha is None:
        if a.numel() == 0:
            return torch.zeros((), dtype=a.dtype, device=a.device)
        return kl_divergence(Beta(a, b), Beta(torch.ones_like(a), alpha.expand_as(a))).sum()
    kl_alpha = kl_divergence(q_alpha, p_alpha)
    if a.numel() == 0:
        return kl_alpha
    mean_log_alpha = torch.digamma(q_alpha.concentration) - q_alpha.rate.log()
    cross = expected_log_beta_prior(a, b, q_alpha.mean, mean_log_alpha)
    return kl_alpha - cross - Beta(a, b).entropy().sum()
