"""Success-rate statistics against direct scipy computations."""

import math

import numpy as np
import pytest
from scipy import stats

from cgp_gpytorch_tasks.evaluation import chi2_test, mean_and_spread, welch_test, wilson_interval


@pytest.mark.parametrize("k, n", [(0, 10), (10, 10), (162, 200), (76, 200), (1, 3), (57, 1000)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_wilson_matches_scipy(k, n, confidence):
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    low, high = wilson_interval(k, n, confidence)
    assert low == pytest.approx(ref.low, abs=1e-12)
    assert high == pytest.approx(ref.high, abs=1e-12)
    assert 0.0 <= low <= k / n <= high <= 1.0


def test_wilson_known_value():
    # 81 / 100 at 95 %: (0.7222, 0.8749) by the closed form
    low, high = wilson_interval(81, 100)
    assert low == pytest.approx(0.72228, abs=1e-4) and high == pytest.approx(0.87492, abs=1e-4)
    assert wilson_interval(81, 100, 0.99)[0] < low  # wider at higher confidence


@pytest.mark.parametrize("correction", [True, False])
@pytest.mark.parametrize("counts", [(162, 200, 113, 200), (162, 200, 76, 200), (5, 20, 15, 30)])
def test_chi2_matches_scipy(counts, correction):
    sa, na, sb, nb = counts
    ref = stats.chi2_contingency([[sa, na - sa], [sb, nb - sb]], correction=correction)
    chi2, p = chi2_test(sa, na, sb, nb, correction=correction)
    assert chi2 == pytest.approx(ref.statistic, rel=1e-12)
    assert p == pytest.approx(ref.pvalue, rel=1e-12)
    assert p == pytest.approx(stats.chi2.sf(chi2, df=1), rel=1e-9)


def test_chi2_default_is_yates_and_uncorrected_is_pearson():
    sa, na, sb, nb = 162, 200, 113, 200
    # Pearson's statistic by hand: sum (O - E)^2 / E
    obs = np.array([[sa, na - sa], [sb, nb - sb]], dtype=float)
    exp = obs.sum(1, keepdims=True) * obs.sum(0, keepdims=True) / obs.sum()
    pearson = ((obs - exp) ** 2 / exp).sum()
    yates = ((np.abs(obs - exp) - 0.5) ** 2 / exp).sum()
    assert chi2_test(sa, na, sb, nb, correction=False)[0] == pytest.approx(pearson)
    assert chi2_test(sa, na, sb, nb)[0] == pytest.approx(yates)
    assert yates < pearson


def test_chi2_degenerate_tables():
    assert chi2_test(50, 50, 30, 30) == (0.0, 1.0)
    assert chi2_test(0, 50, 0, 30) == (0.0, 1.0)


@pytest.mark.parametrize("a, b", [([4.1, 4.3, 3.9, 4.4], [4.6, 4.2, 4.9]),
                                  ([3.0, 3.2], [3.1, 3.3, 2.9, 3.6, 3.4]), ([1.0, 2.0], [1.0, 2.0])])
def test_welch_matches_scipy_on_the_raw_values(a, b):
    ref = stats.ttest_ind(a, b, equal_var=False)
    sa, sb = mean_and_spread(a), mean_and_spread(b)
    t, p = welch_test(sa.mean, sa.std, sa.n, sb.mean, sb.std, sb.n)
    assert t == pytest.approx(ref.statistic, rel=1e-10, abs=1e-12)
    assert p == pytest.approx(ref.pvalue, rel=1e-10)
    assert (t > 0) == (sa.mean > sb.mean) or t == 0


def test_welch_undefined_cases_and_bad_input():
    one = mean_and_spread([4.0])  # its std is NaN: one training has no spread
    assert all(math.isnan(v) for v in welch_test(one.mean, one.std, one.n, 4.0, 0.1, 5))
    assert all(math.isnan(v) for v in welch_test(4.0, 0.0, 3, 3.0, 0.0, 3))  # no spread at all
    with pytest.raises(ValueError, match="std_b"):
        welch_test(4.0, 0.1, 3, 3.0, -0.1, 3)
    with pytest.raises(ValueError, match="mean_a"):
        welch_test(float("nan"), 0.1, 3, 3.0, 0.1, 3)
    with pytest.raises(ValueError, match="n_b"):
        welch_test(4.0, 0.1, 3, 3.0, 0.1, 2.5)


def test_mean_and_spread():
    v = [0.81, 0.78, 0.85, 0.80]
    s = mean_and_spread(v)
    assert s.mean == pytest.approx(np.mean(v))
    assert s.std == pytest.approx(np.std(v, ddof=1))
    assert s.sem == pytest.approx(np.std(v, ddof=1) / 2)
    assert (s.n, s.min, s.max) == (4, 0.78, 0.85)
    assert mean_and_spread(v, ddof=0).std == pytest.approx(np.std(v))
    one = mean_and_spread([3.0])
    assert one.mean == 3.0 and math.isnan(one.std)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: wilson_interval(-1, 10), "successes"),
        (lambda: wilson_interval(11, 10), "successes"),
        (lambda: wilson_interval(2.5, 10), "successes"),
        (lambda: wilson_interval(1, 0), "n"),
        (lambda: wilson_interval(1, 10, confidence=1.5), "confidence"),
        (lambda: chi2_test(1, 10, 20, 10), "success_b"),
        (lambda: chi2_test(1, 0, 2, 10), "n_a"),
        (lambda: chi2_test(1, 10, 2, 10, correction="yes"), "correction"),
        (lambda: mean_and_spread([]), "values"),
        (lambda: mean_and_spread([1.0, np.nan]), "values"),
        (lambda: mean_and_spread([[1.0, 2.0]]), "values"),
        (lambda: mean_and_spread([1.0], ddof=-1), "ddof"),
    ],
)
def test_bad_arguments(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_with_model_options_sets_the_right_kinds():
    from cgp_gpytorch_tasks.evaluation import ModelSpec, with_model_options

    specs = [ModelSpec("GP", "GP"), ModelSpec("OMGP", "OMGP", {"num_modes": 3}),
             ModelSpec("NGGP", "NGGP"), ModelSpec("CGP", "CGP-Flow", {"num_modes": 2})]
    out = with_model_options(specs, rnode=0.1, mixing="state")
    assert out[0] is specs[0]
    assert out[1].model_kwargs == {"num_modes": 3, "mixing": "state"}
    assert out[2].model_kwargs == {"rnode": 0.1}
    assert out[3].model_kwargs == {"num_modes": 2, "rnode": 0.1, "mixing": "state"}
    assert with_model_options(specs) == specs
    with pytest.raises(ValueError, match="mixing"):
        with_model_options(specs, mixing="gated")
    with pytest.raises(ValueError, match="rnode"):
        with_model_options(specs, rnode=-1.0)
    gated = with_model_options(specs, mixing="state", gate_lr_ratio=10)
    assert gated[1].model_kwargs == {"num_modes": 3, "mixing": "state", "gate_lr_ratio": 10.0}
    assert gated[2].model_kwargs == {}  # NGGP: no mixing weights, no gate
    for bad, match in (({"gate_lr_ratio": 1.0}, "mixing='state'"),
                       ({"mixing": "constant", "gate_lr_ratio": 1.0}, "mixing='state'"),
                       ({"mixing": "state", "gate_lr_ratio": -1.0}, "gate_lr_ratio"),
                       ({"mixing": "state", "gate_lr_ratio": True}, "gate_lr_ratio"),
                       ({"gate_fit_iterations": 10}, "mixing='state'"),
                       ({"mixing": "state", "gate_fit_iterations": -1}, "gate_fit_iterations"),
                       ({"mixing": "state", "gate_fit_iterations": 2.5}, "gate_fit_iterations")):
        with pytest.raises(ValueError, match=match):
            with_model_options(specs, **bad)
    fitted = with_model_options(specs, mixing="state", gate_fit_iterations=100)
    assert fitted[3].model_kwargs == {"num_modes": 2, "mixing": "state", "gate_fit_iterations": 100}
    assert fitted[2].model_kwargs == {}
