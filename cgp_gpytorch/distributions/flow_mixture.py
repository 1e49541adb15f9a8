"""A base predictive pushed through the conditional flow: the NGGP / CGP-Flow policy."""

from __future__ import annotations

import torch
from torch.distributions import AffineTransform, Distribution, TransformedDistribution

from .._validation import check_value_shape
from ..flows import CNFTransform

__all__ = ["FlowMixture"]


class FlowMixture(TransformedDistribution):
    r"""The distribution of :math:`\mathbf y = \mathbf s\odot\phi(\mathbf l; h(\mathbf x)) + \mathbf m`
    with :math:`\mathbf l` drawn from a base predictive (the sparse OMGP's Gaussian mixture or the
    GP's Gaussian, in standardised units), :math:`\phi` the conditional flow and
    :math:`(\mathbf m, \mathbf s)` the output standardisation: a
    :class:`~torch.distributions.TransformedDistribution` of the base with the transforms
    ``[flow.transform(context), AffineTransform(shift, scale, event_dim=1)]``. By the
    instantaneous change of variables (paper, Eq. 16)

    .. math::
        \log p(\mathbf y\mid\mathbf x) = \log p_\text{base}(\mathbf l\mid\mathbf x)
        + \log\Big|\det\frac{\partial\mathbf l}{\partial\tilde{\mathbf y}}\Big| - \sum_j\log s_j,
        \qquad (\mathbf l, \cdot) = \phi^{-1}(\tilde{\mathbf y}; h(\mathbf x)),\ \tilde{\mathbf y} = (\mathbf y - \mathbf m)/\mathbf s.

    ``sample`` draws from the base and solves forward (the state alone); ``rsample`` does the
    same differentiably where the base has ``rsample``; ``log_prob`` solves backward once, with
    the log-determinant. Each is one ODE solve over all states and samples.

    :param base: the base predictive, batch ``[n]``, event ``[D]`` (standardised units), e.g. a
        :class:`~cgp_gpytorch.distributions.GaussianMixture`.
    :param flow: a :class:`~cgp_gpytorch.flows.ConditionalODEFlow`.
    :param context: the flow's condition :math:`h(\mathbf x)` per state, ``[n, H]``.
    :param shift: ``[D]``, the output standardisation's shift.
    :param scale: ``[D]``, its scale.
    :param rtol: optional solver tolerance override for this distribution's solves.
    :param atol: optional solver tolerance override.
    """

    def __init__(self, base: Distribution, flow, context: torch.Tensor, shift: torch.Tensor,
                 scale: torch.Tensor, *, rtol: float | None = None, atol: float | None = None):
        self.flow, self.shift, self.scale = flow, shift, scale
        self.rtol, self.atol = rtol, atol
        self.flow_transform = CNFTransform(flow, context, rtol=rtol, atol=atol)
        self.context = self.flow_transform.context
        super().__init__(base, [self.flow_transform, AffineTransform(shift, scale, event_dim=1)],
                         validate_args=False)

    @property
    def base(self) -> Distribution:
        """The base predictive (``base_dist``)."""
        return self.base_dist

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Log-density of actions ``[..., n, D]`` (user units) → ``[..., n]``; the solve records
        gradients only when ``value`` requires them (e.g. to optimise actions).

        :raises ValueError: if ``value`` does not end in this distribution's ``[n, D]`` (or a
            shape that broadcasts to it).
        """
        check_value_shape("value", value, self.batch_shape, self.event_shape)
        with torch.set_grad_enabled(torch.is_grad_enabled() and value.requires_grad):
            return super().log_prob(value)

    @torch.no_grad()
    def push(self, latent: torch.Tensor) -> torch.Tensor:
        """Base latents ``[..., n, D]`` through the flow at this distribution's states:
        standardised actions ``[..., n, D]`` in the latents' dtype (user units are
        ``push(l) * scale + shift``). One batched solve over the leading dimensions."""
        return self.flow_transform(latent)

    @torch.no_grad()
    def component_sample(self, sample_shape: torch.Size = torch.Size()) -> torch.Tensor:  # noqa: B008
        """Draws of every base component pushed through the flow, ``[*sample_shape, n, M, D]``
        actions in user units: column ``m`` is what :meth:`sample` returns when it picks
        component m (the flow bends each component on its own, so this shows where each base
        mode goes). One batched solve for all of them."""
        latent = self.base.component_sample(sample_shape).movedim(-2, -3)  # [*S, M, n, D]
        return (self.push(latent) * self.scale + self.shift).movedim(-3, -2)

    @property
    def mean(self) -> torch.Tensor:
        """Monte Carlo estimate (1000 draws) of the mean, ``[n, D]``."""
        return self.sample(torch.Size([1000])).mean(0)

    def __repr__(self) -> str:
        n, d = self.batch_shape[0], self.event_shape[0]
        components = getattr(self.base, "num_components", 1)
        return f"FlowMixture(n={n}, dim={d}, base_components={components})"
