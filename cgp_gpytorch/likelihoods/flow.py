"""The cCNF likelihood: a base likelihood composed with the conditional flow."""

from __future__ import annotations

from gpytorch.likelihoods import Likelihood

from ..distributions import FlowMixture

__all__ = ["FlowLikelihood"]


class FlowLikelihood(Likelihood):
    r"""Maps a latent GP predictive to the flow policy :math:`p(\mathbf a\mid\mathbf s)`.

    The base likelihood (Gaussian noise on the latents :math:`\mathbf l`) gives a Gaussian mixture
    over :math:`\mathbf l`; the flow, conditioned on :math:`h(\mathbf x)`, moves it to the actions.
    For training, :meth:`latents` moves data to latents and returns the log-determinant.

    :param base: a :class:`~cgp_gpytorch.likelihoods.PolicyGaussianLikelihood` (its output
        transform is used to return to user units).
    :param head: the model's :class:`~cgp_gpytorch.models._flow_head.FlowHead` (flow + condition).
    """

    def __init__(self, base, head):
        super().__init__()
        self.base = base
        # the head belongs to the model; keep a plain reference so it is not registered twice
        object.__setattr__(self, "_head", head)

    @property
    def noise(self):
        return self.base.noise

    def forward(self, *args, **kwargs):  # pragma: no cover - required by gpytorch, unused
        raise NotImplementedError("FlowLikelihood maps predictive distributions; call it on model(x).")

    def latents(self, y_std, x, **solver):
        """``(L [N, D], log|det ∂L/∂y| [N])`` for standardised actions at user-unit states ``x``."""
        return self._head.inverse(y_std, x, **solver)

    def __call__(self, latent, *args, x=None, rtol=None, atol=None, temperature: float = 1.0,
                 **kwargs) -> FlowMixture:
        """The policy at user-unit states ``x`` from ``model(x)``.

        :param rtol: per-distribution override of the flow's relative tolerance (and ``atol``).
        :param temperature: τ > 0 scales the base components' standard deviations before the
            flow (see :meth:`PolicyGaussianLikelihood.__call__`). With a mixture base (CGP-Flow)
            each mode keeps its weight and its samples move towards the flow's image of its
            centre; with a single Gaussian (NGGP) the modes are all made by the flow spreading
            that one Gaussian, so a small τ draws the samples towards one image point.
        """
        if x is None:
            raise ValueError("FlowLikelihood needs the states: call likelihood(model(x), x=x).")
        if kwargs:
            raise TypeError(f"unexpected argument(s) {sorted(kwargs)}")
        transform = self.base.output_transform
        return FlowMixture(self.base.standardized(latent, temperature), self._head.flow,
                           self._head.context(x), transform.mean, transform.scale, rtol=rtol,
                           atol=atol)
