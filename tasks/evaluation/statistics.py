"""Statistics for success rates and scores: Wilson intervals, chi-square tests, Welch's t-test
of two means over trainings, multi-seed summaries.

The paper (section 5.1) compares success frequencies of two policies with a chi-square test on the
2 x 2 contingency table (successes / failures x policy A / policy B).  Which convention it used
(with or without Yates' continuity correction) cannot be read off without its counts, so
:func:`chi2_test` defaults to :func:`scipy.stats.chi2_contingency`'s default (Yates' correction)
and lets the caller choose.
"""

from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import numpy as np
from scipy import stats

__all__ = ["wilson_interval", "chi2_test", "welch_test", "mean_and_spread", "Spread"]


def _count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, numbers.Real) and not isinstance(value, bool) and float(value).is_integer():
            return int(value)
        raise ValueError(f"{name} must be a non-negative integer count, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be a non-negative integer count, got {value!r}")
    return int(value)


def _counts(sname: str, s, nname: str, n) -> tuple[int, int]:
    s, n = _count(sname, s), _count(nname, n)
    if n < 1:
        raise ValueError(f"{nname} must be >= 1, got {n}")
    if s > n:
        raise ValueError(f"{sname} must be <= {nname} ({n}), got {s}")
    return s, n


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    r"""Wilson score interval for a binomial proportion.

    .. math::
        \frac{\hat p + \frac{z^2}{2n} \pm z\sqrt{\frac{\hat p(1-\hat p)}{n} + \frac{z^2}{4n^2}}}
             {1 + \frac{z^2}{n}},
        \qquad \hat p = \frac{k}{n},\ z = \Phi^{-1}\!\left(\tfrac{1 + c}{2}\right)

    (no continuity correction; the same as
    ``scipy.stats.binomtest(k, n).proportion_ci(confidence, method="wilson")``).

    :param successes: number of successes k, ``0 <= k <= n``.
    :param n: number of trials, ``n >= 1``.
    :param confidence: confidence level c in (0, 1).
    :returns: ``(low, high)`` with ``0 <= low <= k/n <= high <= 1``.
    """
    k, n = _counts("successes", successes, "n", n)
    if not (isinstance(confidence, numbers.Real) and 0.0 < float(confidence) < 1.0):
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    z = float(stats.norm.ppf(0.5 + 0.5 * float(confidence)))
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2) / (1 + z2n)
    half = z / (1 + z2n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def chi2_test(
    success_a: int, n_a: int, success_b: int, n_b: int, correction: bool = True
) -> tuple[float, float]:
    """Chi-square test of equal success probability for two policies (1 degree of freedom).

    Builds the table ``[[success_a, n_a - success_a], [success_b, n_b - success_b]]`` and calls
    :func:`scipy.stats.chi2_contingency`.  When one outcome never occurs (both policies always
    succeed, or always fail) the test is degenerate and ``(0.0, 1.0)`` is returned.

    :param success_a: successes of policy A out of ``n_a`` trials.
    :param success_b: successes of policy B out of ``n_b`` trials.
    :param correction: Yates' continuity correction (scipy's default).
    :returns: ``(chi2, p)``.
    """
    sa, n_a = _counts("success_a", success_a, "n_a", n_a)
    sb, n_b = _counts("success_b", success_b, "n_b", n_b)
    if not isinstance(correction, (bool, np.bool_)):
        raise ValueError(f"correction must be a bool, got {correction!r}")
    table = np.array([[sa, n_a - sa], [sb, n_b - sb]])
    if np.any(table.sum(axis=0) == 0):
        return 0.0, 1.0
    res = stats.chi2_contingency(table, correction=bool(correction))
    return float(res.statistic), float(res.pvalue)


def welch_test(mean_a: float, std_a: float, n_a: int, mean_b: float, std_b: float,
               n_b: int) -> tuple[float, float]:
    r"""Welch's two-sided t-test of equal means from two groups' summaries (unequal variances).

    .. math::
        t = \frac{\bar a - \bar b}{\sqrt{s_a^2/n_a + s_b^2/n_b}},\qquad
        \nu = \frac{(s_a^2/n_a + s_b^2/n_b)^2}{\frac{(s_a^2/n_a)^2}{n_a - 1} + \frac{(s_b^2/n_b)^2}{n_b - 1}}

    (the same as :func:`scipy.stats.ttest_ind` with ``equal_var=False`` on the raw values).  Used
    for mean scores over independent trainings, e.g. a swiping cell's CGP-Flow against NGGP.

    :param std_a: sample standard deviation of group A (ddof = 1), likewise ``std_b``.
    :param n_a: group sizes; with fewer than two values in either group, or no spread in both,
        the test is undefined and ``(nan, nan)`` is returned.
    :returns: ``(t, p)``; t > 0 when A's mean is the higher.
    """
    n_a, n_b = _count("n_a", n_a), _count("n_b", n_b)
    if n_a < 2 or n_b < 2:  # a single training's spread is undefined (NaN in a Spread)
        return float("nan"), float("nan")
    for name, v in {"mean_a": mean_a, "std_a": std_a, "mean_b": mean_b, "std_b": std_b}.items():
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        if name.startswith("std") and v < 0:
            raise ValueError(f"{name} must be >= 0, got {v!r}")
    if std_a == 0 and std_b == 0:
        return float("nan"), float("nan")
    res = stats.ttest_ind_from_stats(float(mean_a), float(std_a), n_a, float(mean_b), float(std_b),
                                     n_b, equal_var=False)
    return float(res.statistic), float(res.pvalue)


class Spread(NamedTuple):
    """Summary of repeated measurements (e.g. one per training seed)."""

    mean: float
    std: float  #: sample standard deviation (ddof as requested; NaN when undefined)
    sem: float  #: standard error of the mean, std / sqrt(n)
    n: int
    min: float
    max: float


def mean_and_spread(values, ddof: int = 1) -> Spread:
    """Mean, standard deviation, standard error, count, min and max of a 1-D set of values.

    :param values: a non-empty sequence of finite numbers.
    :param ddof: delta degrees of freedom of the standard deviation (1 = sample std).  With
        ``n <= ddof`` the std and sem are NaN.
    """
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"values must be a sequence of numbers, got {values!r}") from None
    if arr.ndim != 1:
        raise ValueError(f"values must be 1-D, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError("values must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"values must be finite, got {values!r}")
    if isinstance(ddof, bool) or not isinstance(ddof, numbers.Integral) or ddof < 0:
        raise ValueError(f"ddof must be a non-negative integer, got {ddof!r}")
    n = int(arr.size)
    std = float(np.std(arr, ddof=ddof)) if n > ddof else float("nan")
    return Spread(
        mean=float(arr.mean()),
        std=std,
        sem=std / math.sqrt(n),
        n=n,
        min=float(arr.min()),
        max=float(arr.max()),
    )
