r"""The closed-form algebra of the sparse OMGP (Titsias-style variational bound), shared by the
E-step (:mod:`.omgp_strategy`) and the M-step objective (:mod:`cgp_gpytorch.mlls`).

Notation (one component m; the D output dimensions share the kernel and the assignment):

* :math:`\mathbf K_m = \mathbf K^{(m)}_{\bar X\bar X} = \mathbf L_m \mathbf L_m^\top` ``[M, P, P]``,
  :math:`\tilde{\mathbf A}_m = \mathbf L_m^{-1}\mathbf K^{(m)}_{\bar X X}` ``[M, P, N]``,
* :math:`\lambda_{mn} = k_m(\mathbf x_n,\mathbf x_n) - \|\tilde{\mathbf a}_{mn}\|^2` ``[M, N]``,
* :math:`\mathbf B_m = \operatorname{diag}(r_{nm}/\sigma^2)` with responsibilities :math:`r_{nm} = q(z_{nm}=1)`,
* :math:`\tilde{\mathbf Q}_m = \mathbf I + \tilde{\mathbf A}_m\mathbf B_m\tilde{\mathbf A}_m^\top
  = \mathbf L_m^{-1}\mathbf Q_m\mathbf L_m^{-\top}` (the paper's :math:`\mathbf Q_L` whitened),
  :math:`\tilde{\mathbf Q}_m = \mathbf R_m\mathbf R_m^\top`,
* :math:`\tilde{\mathbf c}_m = \tilde{\mathbf A}_m\mathbf B_m\mathbf Y` ``[M, P, D]``,
  :math:`\mathbf v_m = \mathbf R_m^{-1}\tilde{\mathbf c}_m`.

The bound is the Jensen bound of the paper's Eq. (11) with the conditional
:math:`p(\mathbf f\mid\bar{\mathbf f})` integrated exactly (Titsias 2009), so it is a lower bound of
the exact OMGP marginal likelihood and equals the exact GP marginal likelihood at M = 1, r = 1,
:math:`\bar X = X`:

.. math::
    J(q(\bar f), q(Z)) = \sum_{nm} r_{nm}\,\mathbb E_{q(f^{(m)}_n)}\log\mathcal N(\mathbf y_n\mid
    \mathbf f^{(m)}_n,\sigma^2\mathbf I) - \sum_{m,d}\mathrm{KL}(q(\bar f^{(m)}_d)\,\|\,p(\bar f^{(m)}_d))
    - \mathrm{KL}(q(Z)\,\|\,p(Z)).

The optimal :math:`q(\bar f^{(m)}_d)` given q(Z) (whitened, :math:`\bar f = \mathbf L\mathbf u`) is
:math:`\mathcal N(\mathbf u\mid\tilde{\mathbf Q}_m^{-1}\tilde{\mathbf c}_{md},\ \tilde{\mathbf Q}_m^{-1})`,
which in unwhitened form is the paper's Eq. (B.1) with :math:`\mathbf B = \operatorname{diag}(r/\sigma^2)`.
Substituting it gives the collapsed bound (the M-step objective)

.. math::
    J^*(q(Z)) = \sum_m\Big[-D\log|\mathbf R_m| - \tfrac D2\sum_n r_{nm}\log 2\pi\sigma^2
    - \tfrac12\sum_{nd}\frac{r_{nm}}{\sigma^2}y_{nd}^2 + \tfrac12\|\mathbf v_m\|^2
    - \tfrac D2\sum_n\frac{r_{nm}}{\sigma^2}\lambda_{mn}\Big] - \mathrm{KL}(q(Z)\,\|\,p(Z)),

which is :math:`\sum_{md}\log\mathcal N(\mathbf y_d\mid 0, \mathbf K_{X\bar X}\mathbf K^{-1}\mathbf K_{\bar XX}
+ \mathbf B_m^{-1}) + \tfrac D2\sum_{nm}\log(2\pi\sigma^2/r_{nm}) - \tfrac D2\sum_{nm}r_{nm}\log 2\pi\sigma^2 - \dots`
written so that it stays finite as :math:`r_{nm}\to 0`. (The ``+ D/2 Σ log(σ²/r)`` normaliser term
is the one a public OMGP implementation drops, which makes its bound diverge when σ is learned.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import settings
from .._linalg import psd_cholesky
from ._collapsed_core import collapsed_core
from ._rbf_statistics import rbf_weighted_statistics

__all__ = ["KernelTerms", "kernel_terms", "kernel_matrices", "inducing_kernel_matrix",
           "cross_kernel_matrices", "inducing_cholesky", "weighted_statistics", "posterior_terms",
           "collapsed_bound", "whitened_collapsed_bound", "uncollapsed_data_term",
           "predictive_moments", "whitened_kl",
           "expected_log_likelihood", "assignment_kl"]


@dataclass
class KernelTerms:
    """Kernel quantities that depend on hyperparameters and inducing inputs only."""

    chol_uu: torch.Tensor  # [M, P, P]
    a: torch.Tensor  # [M, P, N]   L^{-1} K_uf
    lam: torch.Tensor  # [M, N]     diag(K_ff - Q_ff) >= 0


def kernel_terms(kernel, inducing_points: torch.Tensor, x: torch.Tensor, jitter: float,
                 chol_uu: torch.Tensor | None = None) -> KernelTerms:
    """Per-point kernel quantities (for the E-step) of a batch-[M] ``kernel`` at inducing inputs
    ``[M, P, Dx]`` and data ``[N, Dx]``. ``chol_uu``: the factor of ``K_uu`` if already known
    (:func:`inducing_cholesky`, e.g. cached between predictions), else it is computed."""
    if chol_uu is None:
        k_uu, k_uf, k_ff_diag = kernel_matrices(kernel, inducing_points, x)
        chol = inducing_cholesky(kernel, inducing_points, jitter, k_uu=k_uu)
    else:
        chol, (k_uf, k_ff_diag) = chol_uu, cross_kernel_matrices(kernel, inducing_points, x)
    a = torch.linalg.solve_triangular(chol, k_uf, upper=False)
    lam = (k_ff_diag - a.square().sum(-2)).clamp_min(0.0)
    return KernelTerms(chol, a, lam)


@dataclass
class PosteriorTerms:
    """Closed-form optimal q(f̄) given q(Z), in whitened coordinates."""

    chol_q: torch.Tensor  # [M, P, P]  R, with Q̃ = R R^T
    v: torch.Tensor  # [M, P, D]  R^{-1} c̃
    b: torch.Tensor  # [M, N]     r_nm / σ²

    @property
    def whitened_mean(self) -> torch.Tensor:
        """Optimal whitened mean Q̃^{-1} c̃ ``[M, P, D]``."""
        return torch.linalg.solve_triangular(self.chol_q.mT, self.v, upper=True)

    def whitened_covariance_cholesky(self) -> torch.Tensor:
        """Lower Cholesky factor of the optimal whitened covariance Q̃^{-1} ``[M, P, P]``."""
        cov = torch.cholesky_inverse(self.chol_q)
        return torch.linalg.cholesky(0.5 * (cov + cov.mT))


def posterior_terms(kt: KernelTerms, responsibilities: torch.Tensor, y: torch.Tensor,
                    noise: torch.Tensor) -> PosteriorTerms:
    """Optimal q(f̄) given responsibilities ``[N, M]``, targets ``[N, D]`` and noise variance σ²."""
    b = responsibilities.mT / noise  # [M, N]
    ab = kt.a * b.unsqueeze(-2)  # [M, P, N]
    eye = torch.eye(kt.a.shape[-2], dtype=y.dtype, device=y.device)
    q = eye + ab @ kt.a.mT
    chol_q = psd_cholesky(q, jitter=0.0, what="The whitened posterior precision I + A B Aᵀ")
    v = torch.linalg.solve_triangular(chol_q, ab @ y, upper=False)
    return PosteriorTerms(chol_q, v, b)


def assignment_kl(responsibilities: torch.Tensor, mixing_weights: torch.Tensor) -> torch.Tensor:
    r""":math:`\mathrm{KL}(q(Z)\,\|\,p(Z)) = \sum_{nm} r_{nm}\log(r_{nm}/\Pi_m)`, with 0 log 0 = 0."""
    r = responsibilities
    return torch.special.xlogy(r, r).sum() - (r * mixing_weights.clamp_min(1e-300).log()).sum()


def scaled_rbf_hyperparameters(kernel) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(lengthscale [M, 1, Dx], outputscale [M])`` if ``kernel`` is a plain batch-[M]
    ``ScaleKernel(RBFKernel)`` (the models' default) and ``cg.settings.fused_rbf_statistics`` is
    on, else ``None`` (every kernel then goes through GPyTorch's kernel call and autograd)."""
    from gpytorch.kernels import RBFKernel, ScaleKernel

    if (type(kernel) is not ScaleKernel or type(kernel.base_kernel) is not RBFKernel
            or kernel.active_dims is not None or kernel.base_kernel.active_dims is not None
            or not settings.fused_rbf_statistics.value()):
        return None
    # GPyTorch's batch_shape of a ScaleKernel(RBFKernel) is the broadcast of the two kernels' own
    # _batch_shape (read here without its walk over the modules): it must be the RBF's, [M]
    rbf_batch = kernel.base_kernel._batch_shape
    if len(rbf_batch) != 1 or torch.broadcast_shapes(kernel._batch_shape, rbf_batch) != rbf_batch:
        return None
    return kernel.base_kernel.lengthscale, kernel.outputscale


def scaled_rbf(lengthscale: torch.Tensor, outputscale: torch.Tensor, a: torch.Tensor,
               b: torch.Tensor) -> torch.Tensor:
    r""":math:`s_m \exp(-\tfrac12 \lVert (a_i - b_j) / \ell_m \rVert^2)` for ``a`` ``[M, P, Dx]``
    and ``b`` ``[N, Dx]`` or ``[M, N, Dx]``: ``[M, P, N]`` (differentiable in everything)."""
    # the factors ½ and s are folded into the small operands: every operation on the big
    # [M, P, N] result (and its backward) costs a pass over memory, which dominates the M-step
    scale = lengthscale * math.sqrt(2.0)
    a = a / scale
    b = b / scale
    if a.shape[-1] == 1:  # one input dim: the difference is exact and as cheap
        half_sq = (a - b.mT).square()
    else:  # the expanded form, clamped like GPyTorch's sq_dist
        half_sq = (a.square().sum(-1, keepdim=True) + b.square().sum(-1).unsqueeze(-2)
                   - 2.0 * a @ b.mT).clamp_min(0.0)
    return torch.exp(outputscale.log()[:, None, None] - half_sq)


def kernel_matrices(kernel, inducing_points: torch.Tensor, x: torch.Tensor):
    """``K_uu`` ``[M, P, P]``, ``K_uf`` ``[M, P, N]`` and ``diag K_ff`` ``[M, N]`` of a batch-[M] kernel.

    The default scaled RBF is evaluated directly (:func:`scaled_rbf`): the same numbers as
    GPyTorch's kernel call without its lazy-tensor and caching machinery, which costs more than
    the arithmetic for mini-batches and single states."""
    hyper = scaled_rbf_hyperparameters(kernel)
    return (inducing_kernel_matrix(kernel, inducing_points, hyper),
            *cross_kernel_matrices(kernel, inducing_points, x, hyper))


_UNSET = object()


def inducing_kernel_matrix(kernel, inducing_points: torch.Tensor, hyper=_UNSET) -> torch.Tensor:
    """``K_uu`` ``[M, P, P]`` (see :func:`kernel_matrices`; ``hyper``: the kernel's
    :func:`scaled_rbf_hyperparameters` if already read)."""
    hyper = scaled_rbf_hyperparameters(kernel) if hyper is _UNSET else hyper
    if hyper is not None:
        return scaled_rbf(*hyper, inducing_points, inducing_points)
    return kernel(inducing_points).to_dense()


def cross_kernel_matrices(kernel, inducing_points: torch.Tensor, x: torch.Tensor, hyper=_UNSET):
    """``K_uf`` ``[M, P, N]`` and ``diag K_ff`` ``[M, N]`` (see :func:`inducing_kernel_matrix`)."""
    hyper = scaled_rbf_hyperparameters(kernel) if hyper is _UNSET else hyper
    if hyper is not None:
        lengthscale, outputscale = hyper
        k_ff_diag = outputscale.unsqueeze(-1).expand(outputscale.shape[0], x.shape[-2])
        return scaled_rbf(lengthscale, outputscale, inducing_points, x), k_ff_diag
    xb = x.expand(inducing_points.shape[0], *x.shape)
    return kernel(inducing_points, xb).to_dense(), kernel(xb, diag=True)


def inducing_cholesky(kernel, inducing_points: torch.Tensor, jitter: float,
                      k_uu: torch.Tensor | None = None) -> torch.Tensor:
    """The lower Cholesky factor ``L`` ``[M, P, P]`` of ``K_uu`` (with ``jitter``)."""
    k_uu = inducing_kernel_matrix(kernel, inducing_points) if k_uu is None else k_uu
    return psd_cholesky(k_uu, jitter=jitter, what="The inducing-point covariance K_uu")


def weighted_statistics(kernel, inducing_points: torch.Tensor, x: torch.Tensor,
                        responsibilities: torch.Tensor, y: torch.Tensor, jitter: float):
    r"""What the bounds need of a batch-[M] kernel, whitened by the factor ``L`` of ``K_uu``
    (+ ``jitter``): :math:`\tilde{\mathbf S} = \tilde{\mathbf A}\mathrm{diag}(\mathbf r_m)
    \tilde{\mathbf A}^\top` ``[M, P, P]``, :math:`\tilde{\mathbf c} = \tilde{\mathbf A}
    \mathrm{diag}(\mathbf r_m)\mathbf Y` ``[M, P, D]`` (:math:`\tilde{\mathbf A} = \mathbf L^{-1}
    \mathbf K_{\bar XX}`) and ``diag K_ff`` ``[M, N]``, for responsibilities ``[N, M]`` and
    targets ``[N, D]``; differentiable in everything (``L`` through autograd's Cholesky).

    The default scaled RBF goes through the fused statistics of :mod:`._rbf_statistics` (same
    values, hand-written backward: the M-step's hot path; why whitened: its docstring); any
    other kernel through autograd."""
    hyper = scaled_rbf_hyperparameters(kernel)
    r = responsibilities.mT  # [M, N]
    if hyper is not None:
        lengthscale, outputscale = hyper
        k_uu = scaled_rbf(lengthscale, outputscale, inducing_points, inducing_points)
        chol = psd_cholesky(k_uu, jitter=jitter, what="The inducing-point covariance K_uu")
        stat, c = rbf_weighted_statistics(lengthscale, outputscale, inducing_points, chol, x, r, y)
        k_ff_diag = outputscale.unsqueeze(-1).expand(outputscale.shape[0], x.shape[-2])
        return stat, c, k_ff_diag
    k_uu, k_uf, k_ff_diag = kernel_matrices(kernel, inducing_points, x)
    chol = psd_cholesky(k_uu, jitter=jitter, what="The inducing-point covariance K_uu")
    a = torch.linalg.solve_triangular(chol, k_uf, upper=False)
    ar = a * r.unsqueeze(-2)
    return ar @ a.mT, ar @ y, k_ff_diag


def _collapsed_from_pieces(log_det_q: torch.Tensor, quad: torch.Tensor, b_lambda: torch.Tensor,
                           responsibilities: torch.Tensor, mixing_weights: torch.Tensor,
                           y: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    r""":math:`J^*` from :math:`\sum_m\log|\tilde{\mathbf Q}_m|`, :math:`\sum_m\lVert\mathbf v_m\rVert^2`
    and :math:`\sum_{mn} b_{mn}\lambda_{mn}` (the module docstring's formula)."""
    d = y.shape[-1]
    r = responsibilities
    fit = (r.mT / noise * y.square().sum(-1)).sum() - quad
    normaliser = r.sum() * torch.log(2 * math.pi * noise)
    return (-0.5 * d * log_det_q - 0.5 * d * normaliser - 0.5 * fit - 0.5 * d * b_lambda
            - assignment_kl(r, mixing_weights)).reshape(())


def collapsed_bound(weighted_cov: torch.Tensor, weighted_targets: torch.Tensor,
                    k_ff_diag: torch.Tensor, responsibilities: torch.Tensor,
                    mixing_weights: torch.Tensor, y: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    r"""The collapsed sparse OMGP bound :math:`J^*` (a scalar); see the module docstring.

    Takes the whitened statistics of :func:`weighted_statistics` (``weighted_cov`` =
    :math:`\tilde{\mathbf S}`, ``weighted_targets`` = :math:`\tilde{\mathbf c}`):
    :math:`\tilde{\mathbf Q} = \mathbf I + \tilde{\mathbf S}/\sigma^2`,
    :math:`\|\mathbf v\|^2 = \tilde{\mathbf c}^\top\tilde{\mathbf Q}^{-1}\tilde{\mathbf c}/\sigma^4` and
    :math:`\sum_n B_n\lambda_n = \sum_n B_n k_{nn} - \operatorname{tr}\tilde{\mathbf S}/\sigma^2`.
    """
    log_det, quad, tr_s = collapsed_core(weighted_cov / noise, weighted_targets / noise).unbind()
    b_lambda = (responsibilities.mT / noise * k_ff_diag).sum() - tr_s
    return _collapsed_from_pieces(log_det, quad, b_lambda, responsibilities, mixing_weights, y, noise)


def whitened_collapsed_bound(kt: KernelTerms, pt: PosteriorTerms, responsibilities: torch.Tensor,
                             mixing_weights: torch.Tensor, y: torch.Tensor,
                             noise: torch.Tensor) -> torch.Tensor:
    r""":math:`J^*` (a scalar) from the E-step's pieces, :func:`kernel_terms` and
    :func:`posterior_terms`: the value of :func:`collapsed_bound` without forming the statistics
    again (:math:`\log|\tilde{\mathbf Q}| = 2\log|\mathbf R|`, :math:`\mathbf v`, and λ directly)."""
    log_det = 2.0 * pt.chol_q.diagonal(dim1=-2, dim2=-1).log().sum()
    return _collapsed_from_pieces(log_det, pt.v.square().sum(), (pt.b * kt.lam).sum(),
                                  responsibilities, mixing_weights, y, noise)


def uncollapsed_data_term(weighted_cov: torch.Tensor, weighted_targets: torch.Tensor,
                          k_ff_diag: torch.Tensor, responsibilities: torch.Tensor, y: torch.Tensor,
                          noise: torch.Tensor, whitened_mean: torch.Tensor,
                          whitened_chol: torch.Tensor) -> torch.Tensor:
    r""":math:`\sum_{nm} r_{nm}\,\mathbb E_{q(f^{(m)}_n)}\log\mathcal N(\mathbf y_n\mid\mathbf f^{(m)}_n,
    \sigma^2\mathbf I)` (a scalar) for a fixed whitened q(f̄) (mean ``[M, P, D]``, covariance
    Cholesky ``[M, P, P]``), from the whitened statistics of :func:`weighted_statistics`.

    With :math:`\tilde{\mathbf S} = \tilde{\mathbf A}\mathbf R\tilde{\mathbf A}^\top` and
    :math:`\tilde{\mathbf c} = \tilde{\mathbf A}\mathbf R\mathbf Y` per component, the per-point
    moments of :func:`predictive_moments` sum to
    :math:`\sum_n r_n\|\mathbf y_n - \mathbf m^\top\tilde{\mathbf a}_n\|^2 = \sum_n r_n\|\mathbf y_n\|^2
    - 2\operatorname{tr}(\mathbf m^\top\tilde{\mathbf c}) + \operatorname{tr}(\mathbf m^\top\tilde{\mathbf S}\mathbf m)` and
    :math:`\sum_n r_n v_n = \sum_n r_n k_{nn} - \operatorname{tr}\tilde{\mathbf S}
    + \operatorname{tr}(\mathbf C^\top\tilde{\mathbf S}\mathbf C)`, so a mini-batch costs the
    ``[M, P, B]`` statistics and a few ``[P, P]`` products.
    """
    d = y.shape[-1]
    r = responsibilities
    mean, chol_q = whitened_mean, whitened_chol
    residual = ((r * y.square().sum(-1, keepdim=True)).sum()
                + (mean * (weighted_cov @ mean - 2.0 * weighted_targets)).sum())
    variance = ((r.mT * k_ff_diag).sum() - weighted_cov.diagonal(dim1=-2, dim2=-1).sum()
                + (chol_q * (weighted_cov @ chol_q)).sum())
    return (-0.5 * d * r.sum() * torch.log(2 * math.pi * noise)
            - 0.5 * (residual + d * variance) / noise).reshape(())


def predictive_moments(kt: KernelTerms, whitened_mean: torch.Tensor, whitened_chol: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Mean ``[M, N, D]`` and variance ``[M, N]`` of :math:`q(f^{(m)}(\mathbf x_n))` for a whitened
    q(f̄) with mean ``[M, P, D]`` and covariance Cholesky factor ``[M, P, P]``:
    :math:`\tilde{\mathbf a}_n^\top\mathbf m` and :math:`\lambda_n + \|\mathbf C^\top\tilde{\mathbf a}_n\|^2`."""
    mean = kt.a.mT @ whitened_mean
    var = (whitened_chol.mT @ kt.a).square().sum(-2) + kt.lam
    return mean, var


def expected_log_likelihood(kt: KernelTerms, whitened_mean: torch.Tensor,
                            whitened_chol: torch.Tensor, y: torch.Tensor,
                            noise: torch.Tensor) -> torch.Tensor:
    r""":math:`\mathbb E_{q(f^{(m)}_n)}\log\mathcal N(\mathbf y_n\mid\mathbf f^{(m)}_n,\sigma^2\mathbf I)`
    summed over the D outputs, ``[N, M]``, for a whitened q(f̄) (see :func:`predictive_moments`).
    """
    d = y.shape[-1]
    mean, var = predictive_moments(kt, whitened_mean, whitened_chol)
    sq = (y.unsqueeze(0) - mean).square().sum(-1)  # [M, N]
    ell = -0.5 * d * torch.log(2 * math.pi * noise) - 0.5 * (sq + d * var) / noise
    return ell.mT


def whitened_kl(mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    r""":math:`\sum_{m,d}\mathrm{KL}(\mathcal N(\mathbf m_{md}, \mathbf C_m\mathbf C_m^\top)\,\|\,\mathcal N(0, \mathbf I))`
    for a whitened q(f̄) with mean ``[M, P, D]`` and covariance Cholesky ``[M, P, P]`` (shared by
    the D outputs)."""
    d, p = mean.shape[-1], mean.shape[-2]
    log_det = 2 * chol.diagonal(dim1=-2, dim2=-1).abs().log().sum(-1)
    trace = chol.square().sum((-2, -1))
    return 0.5 * (d * (trace - p - log_det) + mean.square().sum((-2, -1))).sum()
