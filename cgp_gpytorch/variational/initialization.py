"""Deterministic initialisation of q(Z) that finds the data association on crossing branches.

Random restarts of q(Z) found the right optimum on two crossing lines only 1 time in 8. Instead we
grow the assignment along the inputs, as the original OMGP code does: order the points along the
first principal direction of the inputs, split the first window by 1-D k-means of its outputs, then
repeatedly (i) fit q(f̄) to the points assigned so far, (ii) assign the next chunk by the predictive
responsibilities — the GPs extrapolate each branch's trend across a crossing — and (iii) run a few
E-step sweeps on everything seen. Hyperparameters stay at their initial values meanwhile.
"""

from __future__ import annotations

import math

import torch

from . import _omgp_math as om

__all__ = ["principal_order", "kmeans_1d", "sequential_responsibilities", "initial_inducing_points"]


def principal_order(x: torch.Tensor) -> torch.Tensor:
    """Indices that sort ``x`` ``[N, Dx]`` along its first principal direction (stable, deterministic)."""
    if x.shape[-1] == 1:
        return torch.argsort(x[:, 0], stable=True)
    centred = x - x.mean(0)
    _, _, vh = torch.linalg.svd(centred, full_matrices=False)
    direction = vh[0] * torch.sign(vh[0][vh[0].abs().argmax()])  # fix the SVD's sign ambiguity
    return torch.argsort(centred @ direction, stable=True)


def kmeans_1d(values: torch.Tensor, k: int) -> torch.Tensor:
    r"""Labels ``[n]`` of the optimal 1-D k-means clustering of ``values`` ``[n]``.

    In one dimension the clusters of the least within-cluster sum of squares are contiguous runs
    of the sorted values, so the global optimum follows from a dynamic programme over the cut
    points (Wang & Song, 2011): with :math:`S(i, j)` the sum of squares of the sorted values
    :math:`i..j`,

    .. math::

        D_c(j) = \min_{i \le j} D_{c-1}(i - 1) + S(i, j), \qquad D_1(j) = S(1, j),

    in :math:`O(k n^2)` (n is one window of the initialisation, a few dozen points). Unlike
    Lloyd's algorithm started at the quantiles, which can put two centres in a large group and
    one across two small ones (``docs/results/benchmarks.md``), separated groups each get a
    cluster whatever their sizes. Labels are numbered from the lowest values up; with fewer than ``k`` points the last
    labels stay unused.
    """
    n = values.shape[0]
    k = max(1, min(int(k), n))
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=values.device)
    v, order = torch.sort(values.double(), stable=True)
    c1 = torch.cat([v.new_zeros(1), torch.cumsum(v, 0)])
    c2 = torch.cat([v.new_zeros(1), torch.cumsum(v * v, 0)])
    i = torch.arange(n, device=v.device).unsqueeze(1)  # run start
    j = torch.arange(n, device=v.device).unsqueeze(0)  # run end (inclusive)
    count = (j - i + 1).clamp_min(1).to(v.dtype)
    total = c1[j + 1] - c1[i]
    sse = (c2[j + 1] - c2[i]) - total * total / count  # S(i, j) [n, n], valid for i <= j
    sse = torch.where(i <= j, sse.clamp_min(0.0), torch.full_like(sse, float("inf")))
    cost = sse[0].clone()  # D_1(j)
    starts = []  # starts[c][j]: where the last run of the best c + 2 runs ending at j begins
    for _ in range(1, k):
        prev = torch.cat([v.new_full((1,), float("inf")), cost[:-1]])  # D_{c-1}(i - 1)
        candidates = prev.unsqueeze(1) + sse  # [i, j]
        cost, start = candidates.min(0)
        starts.append(start)
    labels_sorted = torch.empty(n, dtype=torch.long, device=v.device)
    end = n - 1
    for c in range(k - 1, 0, -1):
        begin = int(starts[c - 1][end])
        labels_sorted[begin: end + 1] = c
        end = begin - 1
    labels_sorted[: end + 1] = 0
    labels = torch.empty_like(labels_sorted)
    labels[order] = labels_sorted
    return labels


def _subset(kt: om.KernelTerms, idx: torch.Tensor) -> om.KernelTerms:
    return om.KernelTerms(kt.chol_uu, kt.a[..., idx], kt.lam[..., idx])


@torch.no_grad()
def sequential_responsibilities(kt: om.KernelTerms, y: torch.Tensor, noise: torch.Tensor,
                                order: torch.Tensor, num_modes: int, *, num_chunks: int = 20,
                                sweeps: int = 3) -> torch.Tensor:
    """Responsibilities ``[N, M]`` grown along ``order``.

    :param kt: kernel terms at all N (standardised) inputs.
    :param y: standardised targets ``[N, D]``.
    :param noise: noise variance σ².
    :param order: the order in which points join (e.g. :func:`principal_order`).
    """
    n, m = y.shape[0], num_modes
    dtype, device = y.dtype, y.device
    uniform = torch.full((m,), 1.0 / m, dtype=dtype, device=device)
    chunk = max(1, math.ceil(n / num_chunks))
    active = order[: max(chunk, m)]
    y0 = y[active]
    direction = _first_direction(y0)
    labels = kmeans_1d(y0 @ direction, m)
    resp = torch.nn.functional.one_hot(labels, m).to(dtype)
    start = active.shape[0]
    while start < n:
        new = order[start: start + chunk]
        pt = om.posterior_terms(_subset(kt, active), resp, y[active], noise)
        ell = om.expected_log_likelihood(_subset(kt, new), pt.whitened_mean,
                                         pt.whitened_covariance_cholesky(), y[new], noise)
        resp = torch.cat([resp, torch.softmax(ell + uniform.log(), -1)])
        active = torch.cat([active, new])
        start += new.shape[0]
        kt_a, y_a = _subset(kt, active), y[active]
        for _ in range(sweeps):
            pt = om.posterior_terms(kt_a, resp, y_a, noise)
            ell = om.expected_log_likelihood(kt_a, pt.whitened_mean,
                                             pt.whitened_covariance_cholesky(), y_a, noise)
            resp = torch.softmax(ell + uniform.log(), -1)
    out = torch.empty(n, m, dtype=dtype, device=device)
    out[active] = resp
    return out


def _first_direction(y: torch.Tensor) -> torch.Tensor:
    if y.shape[-1] == 1 or y.shape[0] < 2:
        return torch.ones(y.shape[-1], dtype=y.dtype, device=y.device) / math.sqrt(y.shape[-1])
    _, _, vh = torch.linalg.svd(y - y.mean(0), full_matrices=False)
    return vh[0]


def initial_inducing_points(x: torch.Tensor, num_inducing: int, iters: int = 10) -> torch.Tensor:
    """Deterministic inducing inputs ``[P, Dx]`` spread over ``x`` ``[N, Dx]``.

    P = N returns the data; 1-D inputs take evenly spaced order statistics; otherwise farthest-point
    seeding refined by a few Lloyd (k-means) iterations.
    """
    n = x.shape[0]
    if num_inducing >= n:
        return x.clone()
    if x.shape[-1] == 1:
        ranks = torch.linspace(0, n - 1, num_inducing, dtype=x.dtype).round().long()
        return torch.sort(x[:, 0]).values[ranks].unsqueeze(-1).clone()
    chosen = [int(torch.argmin((x - x.mean(0)).square().sum(-1)))]
    dist = (x - x[chosen[0]]).square().sum(-1)
    for _ in range(num_inducing - 1):
        nxt = int(torch.argmax(dist))
        chosen.append(nxt)
        dist = torch.minimum(dist, (x - x[nxt]).square().sum(-1))
    centres = x[chosen].clone()
    for _ in range(iters):
        labels = torch.cdist(x, centres).argmin(-1)
        for j in range(num_inducing):
            members = x[labels == j]
            if members.shape[0]:
                centres[j] = members.mean(0)
    return centres
