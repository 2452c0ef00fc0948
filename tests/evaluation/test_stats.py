"""torchprobe.evaluation.stats against independent references: scipy, textbook
values, hand computations and simulation."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as st

from torchprobe.evaluation import stats


def _wilson_roots(k: int, n: int, confidence: float) -> tuple[float, float]:
    """Wilson bounds as the roots in p of (k/n - p)^2 = z^2 p (1 - p) / n,
    i.e. (1 + z²/n) p² - (2 k/n + z²/n) p + (k/n)² = 0 (a different route than
    the library's centre ± half-width form)."""
    z = st.norm.ppf(0.5 + 0.5 * confidence)
    ph = k / n
    r = np.sort(np.roots([1 + z * z / n, -(2 * ph + z * z / n), ph * ph]).real)
    return float(r[0]), float(r[1])


# ---------------------------------------------------------------------- Wilson


@pytest.mark.parametrize("k,n", [(0, 20), (1, 29), (15, 148), (81, 263), (50, 50), (7, 10), (49, 50)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_wilson_matches_quadratic_roots_and_scipy(k, n, confidence):
    lo, hi = stats.wilson_interval(k, n, confidence)
    r_lo, r_hi = _wilson_roots(k, n, confidence)
    ci = st.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    assert lo == pytest.approx(r_lo, abs=1e-9) and hi == pytest.approx(r_hi, abs=1e-9)
    assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_textbook_values():
    # Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (score), 95 %
    expected = {(81, 263): (0.2553, 0.3662), (15, 148): (0.0624, 0.1605),
                (0, 20): (0.0, 0.1611), (1, 29): (0.0061, 0.1718)}
    for (k, n), (elo, ehi) in expected.items():
        lo, hi = stats.wilson_interval(k, n)
        assert round(lo, 4) == elo and round(hi, 4) == ehi


def test_wilson_edge_cases():
    assert all(math.isnan(v) for v in stats.wilson_interval(0, 0))
    assert stats.wilson_interval(0, 10)[0] == 0.0
    assert stats.wilson_interval(10, 10)[1] == 1.0
    for bad in [(-1, 5), (6, 5), (0, -1)]:
        with pytest.raises(ValueError):
            stats.wilson_interval(*bad)
    with pytest.raises(ValueError):
        stats.wilson_interval(1, 2, confidence=1.0)


def test_wilson_coverage_by_simulation():
    rng = np.random.default_rng(7)
    p, n = 0.1, 50
    ks = rng.binomial(n, p, size=2000)
    covered = np.mean([lo <= p <= hi for lo, hi in (stats.wilson_interval(int(k), n) for k in ks)])
    assert 0.92 <= covered <= 0.98


# ---------------------------------------------------------------------- means


def test_t_interval_matches_hand_computation():
    x = [4.1, 5.3, 6.0, 5.5, 4.8, 6.6, 5.1]
    m, lo, hi = stats.mean_interval(x, 0.9, method="t")
    n, xbar = len(x), sum(x) / len(x)
    s = math.sqrt(sum((v - xbar) ** 2 for v in x) / (n - 1))
    h = st.t.ppf(0.95, n - 1) * s / math.sqrt(n)
    assert m == pytest.approx(xbar) and lo == pytest.approx(xbar - h) and hi == pytest.approx(xbar + h)


def test_bootstrap_contains_mean_shrinks_and_is_deterministic():
    rng = np.random.default_rng(3)
    big = rng.gamma(2.0, 1.5, size=400)  # skewed, like times or jerks
    small = big[:25]
    m_s, lo_s, hi_s = stats.mean_interval(small, resamples=2000)
    m_b, lo_b, hi_b = stats.mean_interval(big, resamples=2000)
    assert lo_s < m_s < hi_s and lo_b < m_b < hi_b
    assert (hi_b - lo_b) < 0.5 * (hi_s - lo_s)  # ~ 1/sqrt(n): 4x the n -> half the width
    assert stats.mean_interval(big, seed=5, resamples=2000) == stats.mean_interval(big, seed=5, resamples=2000)
    assert stats.mean_interval(big, seed=5, resamples=2000) != stats.mean_interval(big, seed=6, resamples=2000)
    # close to the t interval for n = 400
    _, lo_t, hi_t = stats.mean_interval(big, method="t")
    assert lo_b == pytest.approx(lo_t, abs=0.05) and hi_b == pytest.approx(hi_t, abs=0.05)


def test_bootstrap_discrete_data_gives_finite_interval():
    # paired 0/1 differences with a single nonzero value: BCa is undefined here
    d = [0.0] * 19 + [1.0]
    m, lo, hi = stats.mean_interval(d, resamples=2000)
    assert m == 0.05 and math.isfinite(lo) and math.isfinite(hi) and lo <= m <= hi


def test_mean_interval_none_nan_and_small_samples():
    m, lo, hi = stats.mean_interval([1.0, None, float("nan"), 3.0], method="t")
    assert m == 2.0 and lo < 2.0 < hi
    assert stats.mean_interval([1.0, None, 3.0], method="t") == stats.mean_interval([1.0, 3.0], method="t")
    m, lo, hi = stats.mean_interval([2.5, None])
    assert m == 2.5 and math.isnan(lo) and math.isnan(hi)
    assert all(math.isnan(v) for v in stats.mean_interval([None, float("nan")]))
    assert stats.mean_interval([4.0, 4.0, 4.0]) == (4.0, 4.0, 4.0)
    with pytest.raises(ValueError):
        stats.mean_interval([1.0, 2.0], method="normal")


def test_summaries():
    r = stats.rate_summary([True, False, None, True, 1, 0])
    assert (r.n, r.successes, r.rate) == (5, 3, 0.6)
    assert (r.lo, r.hi) == stats.wilson_interval(3, 5)
    assert math.isnan(stats.rate_summary([None]).rate)
    with pytest.raises(ValueError, match="boolean"):
        stats.rate_summary([0.5])
    s = stats.mean_summary([1.0, None, 2.0, 4.0], method="t")
    assert s.n == 3 and s.mean == pytest.approx(7 / 3) and s.method == "t"


# ---------------------------------------------------------------------- paired tests


def test_mcnemar_hand_example():
    # 10 discordant pairs, 9 for A and 1 for B, plus 5 concordant successes and 3 failures
    a = [True] * 9 + [False] + [True] * 5 + [False] * 3
    b = [False] * 9 + [True] + [True] * 5 + [False] * 3
    t = stats.mcnemar_exact(a, b, resamples=2000)
    # p = 2 P(X <= 1), X ~ Bin(10, 1/2) = 2 * 11 / 1024
    assert t.p == pytest.approx(0.021484375, abs=1e-15)
    assert (t.a_only, t.b_only, t.n_pairs, t.statistic, t.test) == (9, 1, 18, 1.0, "mcnemar_exact")
    assert t.difference == pytest.approx(8 / 18)
    assert t.lo <= t.difference <= t.hi
    # symmetric: swapping A and B keeps p, flips the sign
    u = stats.mcnemar_exact(b, a, resamples=2000)
    assert u.p == t.p and (u.a_only, u.b_only) == (1, 9) and u.difference == pytest.approx(-t.difference)


def test_mcnemar_degenerate_and_none():
    t = stats.mcnemar_exact([True, False, True], [True, False, True])
    assert t.p == 1.0 and t.a_only == t.b_only == 0
    assert math.isnan(stats.mcnemar_exact([], []).p)
    assert math.isnan(stats.mcnemar_exact([None], [True]).p)
    t = stats.mcnemar_exact([True, None, True, False], [False, True, False, None])
    assert (t.n_pairs, t.a_only, t.b_only) == (2, 2, 0)
    assert t.p == pytest.approx(st.binomtest(2, 2).pvalue)
    with pytest.raises(ValueError, match="length"):
        stats.mcnemar_exact([True], [True, False])


def test_wilcoxon_hand_cases():
    # d = 1..5 all positive: W- = 0, exact two-sided p = 2 / 2^5
    t = stats.wilcoxon_paired([1, 2, 3, 4, 5], [0, 0, 0, 0, 0])
    assert t.p == pytest.approx(0.0625) and t.statistic == 0.0 and t.difference == 3.0 and t.n_pairs == 5
    # d = 1, -2, 3, 4, 5: W- = 2; rank subsets with sum <= 2: {}, {1}, {2} -> p = 2 * 3 / 32
    t = stats.wilcoxon_paired([1, -2, 3, 4, 5], [0, 0, 0, 0, 0])
    assert t.p == pytest.approx(0.1875) and t.statistic == 2.0


def test_wilcoxon_drops_undefined_pairs_and_matches_scipy():
    rng = np.random.default_rng(11)
    a = rng.normal(1.0, 1.0, 30)
    b = rng.normal(0.6, 1.0, 30)
    ref = st.wilcoxon(a - b)
    a_gap = list(a) + [None, 2.0, float("nan")]
    b_gap = list(b) + [1.0, None, 0.0]
    t = stats.wilcoxon_paired(a_gap, b_gap, method="t")
    assert t.n_pairs == 30 and t.test == "wilcoxon"
    assert t.p == pytest.approx(ref.pvalue, rel=1e-12) and t.statistic == ref.statistic
    assert t.difference == pytest.approx(np.mean(a - b))
    _, lo, hi = stats.mean_interval(a - b, method="t")
    assert (t.lo, t.hi) == pytest.approx((lo, hi))


def test_wilcoxon_too_few_and_all_zero():
    t = stats.wilcoxon_paired([1.0, None], [0.0, 2.0])
    assert t.n_pairs == 1 and math.isnan(t.p) and math.isnan(t.statistic)
    assert math.isnan(stats.wilcoxon_paired([], []).p)
    t = stats.wilcoxon_paired([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert t.p == 1.0 and t.difference == 0.0


def test_wilcoxon_ties_and_zeros_match_scipy_auto():
    # ties and zeros (times are multiples of dt): scipy's "auto" runs an
    # exhaustive permutation test for n <= 13; the library's vectorised one
    # must give the identical p-value and statistic
    rng = np.random.default_rng(5)
    cases = [np.array([0.1, 0.1, 0.2, 0.0, -0.1, 0.3, 0.2, 0.1]), np.full(6, 0.3), np.array([0.0, 0.5, 0.5])]
    cases += [rng.integers(-3, 4, size=int(rng.integers(3, 10))) * 0.1 for _ in range(6)]
    for d in cases:
        if not np.any(d != 0):
            continue
        ref = st.wilcoxon(d)
        t = stats.wilcoxon_paired(list(d), [0.0] * len(d), method="t")
        assert t.p == pytest.approx(float(ref.pvalue), rel=1e-12, abs=0)
        assert t.statistic == float(ref.statistic)
    # n = 13 with ties: the case scipy itself computes slowly
    d = np.arange(13) % 4 + 1.0
    assert stats.wilcoxon_paired(list(d), [0.0] * 13, method="t").p == pytest.approx(2 / 2 ** 13)


def test_wilcoxon_with_one_nonzero_difference():
    # mostly-zero counts (safety interventions): one nonzero pair is no evidence either way
    from torchprobe.evaluation.stats import wilcoxon_paired

    t = wilcoxon_paired([0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0])
    assert t.p == 1.0 and t.n_pairs == 6
