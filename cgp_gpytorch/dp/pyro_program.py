r"""The Dirichlet-process OMGP written as a Pyro model and guide.

:class:`~cgp_gpytorch.dp.DirichletProcessOMGP` evaluates its bound in closed form where it can;
these two programs state the same probabilistic model in Pyro, with the assignment ``z`` enumerated
in parallel by :class:`pyro.infer.TraceEnum_ELBO`. They use the model's own tensors (no
``pyro.param`` store), so gradients of :func:`pyro_elbo` flow into the model's parameters and
``cg.fit`` could train on it as well.

Sites (standardised units; T components, D outputs, P inducing points, n points):

==========  ========================================================  ======================
site        model                                                      guide
==========  ========================================================  ======================
``alpha``   Gamma(a₀, b₀) (only with ``alpha="gamma"``)                Gamma(shape, rate)
``v``       Beta(1, α) ``[T-1]``                                       Beta(a, b)
``u``       N(0, I) ``[D, T, P]`` (whitened inducing values)           N(m, C Cᵀ)
``f``       p(f | u) = N(Ãᵀu, λ) ``[T, n, D]``                          the same conditional
``z``       Categorical(w) in ``plate("data", n)``, enumerated         —
``y``       N(f[z, n], σ² I) (observed)                                —
==========  ========================================================  ======================
"""

from __future__ import annotations

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import TraceEnum_ELBO

from .sticks import log_stick_weights

__all__ = ["model_program", "guide_program", "pyro_elbo"]


def _conditional(model, kt, u: torch.Tensor):
    """p(f | u): loc ``[T, n, D]`` and scale."""
    loc = torch.einsum("tpn,dtp->tnd", kt.a, u)
    scale = kt.lam.clamp_min(1e-12).sqrt().unsqueeze(-1).expand_as(loc)
    return dist.Normal(loc, scale).to_event(3)


def model_program(model, kt, y: torch.Tensor) -> None:
    """The generative model; ``kt`` are the components' kernel terms at the inputs of ``y`` ``[n, D]``."""
    t = model.truncation
    d, p = model.num_outputs, model.components.whitened_mean.shape[-1]
    dtype, device = y.dtype, y.device
    if model.learn_alpha:
        alpha = pyro.sample("alpha", dist.Gamma(model.alpha_prior_shape, model.alpha_prior_rate))
    else:
        alpha = model.alpha_value
    if t > 1:
        ones = torch.ones(t - 1, dtype=dtype, device=device)
        v = pyro.sample("v", dist.Beta(ones, alpha * ones).to_event(1))
        log_w = log_stick_weights(v)
    else:
        log_w = torch.zeros(1, dtype=dtype, device=device)
    zeros = torch.zeros(d, t, p, dtype=dtype, device=device)
    u = pyro.sample("u", dist.Normal(zeros, 1.0).to_event(3))
    f = pyro.sample("f", _conditional(model, kt, u))  # [T, n, D]
    n = y.shape[0]
    index = torch.arange(n, device=device)
    noise_std = model.likelihood.noise.sqrt()
    with pyro.plate("data", n):
        z = pyro.sample("z", dist.Categorical(logits=log_w), infer={"enumerate": "parallel"})
        pyro.sample("y", dist.Normal(f[z, index], noise_std).to_event(1), obs=y)


def guide_program(model, kt, y: torch.Tensor) -> None:
    """The guide (mean field over α, v, u; f from its prior conditional)."""
    if model.learn_alpha:
        q_a = model.alpha_posterior
        pyro.sample("alpha", dist.Gamma(q_a.concentration, q_a.rate))
    if model.truncation > 1:
        pyro.sample("v", dist.Beta(model.raw_stick_a.exp(), model.raw_stick_b.exp()).to_event(1))
    comps = model.components
    u = pyro.sample("u", dist.MultivariateNormal(comps.whitened_mean,
                                                 scale_tril=comps.whitened_chol).to_event(2))
    pyro.sample("f", _conditional(model, kt, u))


def pyro_elbo(model, num_particles: int = 1) -> torch.Tensor:
    """The ELBO estimate ``-TraceEnum_ELBO(max_plate_nesting=1).differentiable_loss(...)`` on the
    model's training data (standardised units; total over the points, like ``model.objective()``)."""
    x, y = model.train_inputs, model.train_targets
    kt = model.components.kernel_terms(x)
    elbo = TraceEnum_ELBO(max_plate_nesting=1, num_particles=num_particles)
    return -elbo.differentiable_loss(model_program, guide_program, model, kt, y)
