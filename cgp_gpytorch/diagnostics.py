"""Diagnostics of trained flow policies: how much of the likelihood is the ODE solver's error, and
how far the flow moves the data.

A flow trained through an adaptive solver at a loose tolerance is fitted to the *discretised* map
the solver computes, not to the ODE's exact flow. Nothing in the maximum-likelihood objective
stops the training from raising it through the integration error (a discretised map need not
conserve probability mass), and the policy's samples, solved the other way with other step sizes,
then do not follow the density the training saw. Solving the same learnt dynamics again at a
tight tolerance separates the two (:func:`solver_log_prob_gap`): the mean log-likelihood per pair
under the model's own tolerances minus the one under an accurate solve is the part the solver's
error contributed. :func:`flow_displacement` measures how far the accurate solve carries the
standardised actions to their latents: the more of the actions' structure the base leaves to
the flow, the farther, and the more steps its solves need.

The gaps and displacements measured on the object-swiping grid are in
``docs/results/object_swiping.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._validation import as_matrix, check_positive_float
from .likelihoods import FlowLikelihood

__all__ = ["SolverGap", "solver_log_prob_gap", "flow_displacement"]


@dataclass(frozen=True)
class SolverGap:
    """Mean log p(a | s) per pair (nats) of one flow policy on a data set, solved two ways."""

    own: float  # under the model's own solver tolerances (those it was trained at)
    accurate: float  # under rtol = atol = the accurate tolerance

    @property
    def gap(self) -> float:
        """``own - accurate``: > 0 where the loose solve's error raised the likelihood."""
        return self.own - self.accurate


def _check_flow_policy(model, x, y, tol) -> tuple[torch.Tensor, torch.Tensor, float]:
    """``(x, y, tol)`` checked against ``model`` (a flow policy), with errors naming each."""
    if not isinstance(getattr(model, "likelihood", None), FlowLikelihood):
        raise TypeError(f"`model` must be a flow policy (CGPFlow or NGGP), got {type(model).__name__}.")
    tol = check_positive_float("tol", tol)
    x = model._check_x(x)
    y = as_matrix("y", y, dtype=model.dtype, device=model.device, columns=model.num_outputs)
    if len(y) != len(x):
        raise ValueError(f"`y` must have one row per row of `x` ({len(x)}), got {len(y)}.")
    return x, y, tol


def solver_log_prob_gap(model, x, y, *, tol: float = 1e-6) -> SolverGap:
    """The mean log-likelihood of the pairs ``(x [n, Dx], y [n, D])`` (user units) under
    ``model``'s own solver tolerances and under ``rtol = atol = tol``.

    :param model: a flow policy (its ``likelihood`` a
        :class:`~cgp_gpytorch.likelihoods.FlowLikelihood`: ``CGPFlow`` or ``NGGP``).
    :param tol: the accurate solve's tolerance (finite, > 0; well below the model's own).
    :raises TypeError: ``model`` has no flow, or ``tol`` is not a number.
    :raises ValueError: ``tol`` is not finite and > 0, or ``x``/``y`` are not matching finite
        matrices with the model's widths.
    """
    x, y, tol = _check_flow_policy(model, x, y, tol)
    with torch.no_grad():
        own = model.predict(x).log_prob(y).mean().item()
        accurate = model.predict(x, rtol=tol, atol=tol).log_prob(y).mean().item()
    return SolverGap(own=own, accurate=accurate)


def flow_displacement(model, x, y, *, tol: float = 1e-6) -> float:
    r"""Mean squared distance :math:`\frac1n\sum_i \lVert \phi^{-1}(\tilde{\mathbf y}_i;
    h(\mathbf x_i)) - \tilde{\mathbf y}_i \rVert^2` the flow carries the standardised actions
    :math:`\tilde{\mathbf y}` ``[n, D]`` to their latents, solved at ``rtol = atol = tol``
    (standardised units; 0 for the identity flow). Arguments and errors as
    :func:`solver_log_prob_gap`'s."""
    x, y, tol = _check_flow_policy(model, x, y, tol)
    with torch.no_grad():
        y_std = model.y_transform(y)
        latents, _ = model.head.inverse(y_std, x, rtol=tol, atol=tol)
        return ((latents - y_std) ** 2).sum(-1).mean().item()
