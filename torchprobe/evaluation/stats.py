"""Confidence intervals and paired tests for Monte Carlo evaluations.

Inputs are flat sequences of per-episode values (Python scalars, None allowed).
None and NaN mean "not defined for this episode" (e.g. time to merge of an
episode that never merged) and are dropped before any statistic is computed.

- :func:`wilson_interval`: Wilson score interval of a binomial proportion.
- :func:`mean_interval`: mean with a bootstrap (BCa) or Student-t interval.
- :func:`rate_summary` / :func:`mean_summary`: the same as frozen records.
- :func:`mcnemar_exact`: paired test of two success/collision indicators.
- :func:`wilcoxon_paired`: paired test of two continuous metrics.

The heavy lifting is ``scipy.stats``; this module fixes the conventions
(dropping undefined values, degenerate cases, determinism of the bootstrap).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
from scipy import stats as _st

DEFAULT_RESAMPLES = 9999
# Fewer finite pairs than this and the Wilcoxon p-value is reported as NaN.
MIN_PAIRS = 2


def _finite(values: Iterable) -> np.ndarray:
    """(n,) float64 of the values that are neither None nor NaN/inf."""
    out = [float(v) for v in values if v is not None]
    a = np.asarray(out, dtype=np.float64)
    return a[np.isfinite(a)]


def _indicators(values: Iterable) -> np.ndarray:
    """(n,) bool of the values that are not None/NaN; each must be 0/1 or a bool."""
    out = []
    for v in values:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            continue
        if v not in (0, 1):  # True == 1, False == 0
            raise ValueError(f"a rate needs boolean (0/1) values, got {v!r}")
        out.append(bool(v))
    return np.asarray(out, dtype=bool)


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return float(_st.norm.ppf(0.5 + 0.5 * confidence))


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a proportion successes/n, both in [0, 1].

    Closed form (Wilson 1927); n = 0 gives (nan, nan). The tests check it against
    ``scipy.stats.binomtest(...).proportion_ci(method="wilson")``.
    """
    successes, n = int(successes), int(n)
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    z = _z(confidence)
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    z2n = z * z / n
    centre = (p + 0.5 * z2n) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n))
    # at k = 0 (k = n) the lower (upper) bound is exactly 0 (1); the formula
    # only gets there up to rounding, which would put k/n outside [lo, hi]
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def mean_interval(values: Iterable, confidence: float = 0.95, method: str = "bootstrap", seed: int = 0,
                  resamples: int = DEFAULT_RESAMPLES) -> tuple[float, float, float]:
    """(mean, lo, hi) of the finite values (None/NaN dropped), in the values' unit.

    method: "bootstrap" (BCa, ``resamples`` resamples, deterministic for ``seed``;
    percentile where BCa is undefined) or "t" (Student t, mean ± t_{n-1} s/√n).
    Fewer than 2 values: (mean or nan, nan, nan). Constant values: (m, m, m).
    """
    if method not in ("bootstrap", "t"):
        raise ValueError(f"method must be 'bootstrap' or 't', got {method!r}")
    _z(confidence)  # validates confidence
    x = _finite(values)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    m = float(x.mean())
    if x.size < 2:
        return m, math.nan, math.nan
    if np.ptp(x) == 0.0:
        # zero spread: every resample has the same mean; BCa would be undefined
        return m, m, m
    if method == "t":
        se = float(x.std(ddof=1)) / math.sqrt(x.size)
        h = float(_st.t.ppf(0.5 + 0.5 * confidence, x.size - 1)) * se
        return m, m - h, m + h
    lo, hi = _bootstrap(x, confidence, seed, resamples, "BCa")
    if not (math.isfinite(lo) and math.isfinite(hi)):
        # BCa degenerates for very discrete data (e.g. few nonzero paired 0/1
        # differences); the percentile interval is still meaningful there.
        lo, hi = _bootstrap(x, confidence, seed, resamples, "percentile")
    return m, lo, hi


def _bootstrap(x: np.ndarray, confidence: float, seed: int, resamples: int, method: str) -> tuple[float, float]:
    with warnings.catch_warnings():
        # DegenerateDataWarning for BCa is handled by the caller's fallback
        warnings.simplefilter("ignore")
        res = _st.bootstrap((x,), np.mean, n_resamples=int(resamples), confidence_level=confidence,
                            method=method, vectorized=True, rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


@dataclass(frozen=True)
class RateSummary:
    """A proportion over n episodes: rate = successes / n in [0, 1], Wilson (lo, hi)."""

    n: int
    successes: int
    rate: float
    lo: float
    hi: float


@dataclass(frozen=True)
class MeanSummary:
    """The mean over the n episodes where the value is defined, (lo, hi) its
    interval (``method`` "bootstrap" or "t"); all in the metric's unit."""

    n: int
    mean: float
    lo: float
    hi: float
    method: str


@dataclass(frozen=True)
class PairedTest:
    """Paired test of planner A vs planner B over matched episodes.

    test: "mcnemar_exact" (rates) or "wilcoxon" (means).
    n_pairs: matched episodes where both values are defined.
    statistic: McNemar: min(a_only, b_only); Wilcoxon: min(W+, W-) (scipy's).
    p: two-sided p-value (nan where there are too few pairs).
    difference, lo, hi: mean of (A - B) over the pairs and its interval, in the
        metric's unit (rates: difference of proportions in [-1, 1]).
    a_only, b_only: McNemar's discordant pairs (A true & B false, A false & B
        true); -1 for Wilcoxon.
    """

    test: str
    n_pairs: int
    statistic: float
    p: float
    difference: float
    lo: float
    hi: float
    a_only: int = -1
    b_only: int = -1


def rate_summary(values: Iterable, confidence: float = 0.95) -> RateSummary:
    """Rate of an iterable of bool/0/1 values (None dropped) with its Wilson interval."""
    x = _indicators(values)
    k, n = int(x.sum()), int(x.size)
    lo, hi = wilson_interval(k, n, confidence)
    return RateSummary(n=n, successes=k, rate=k / n if n else math.nan, lo=lo, hi=hi)


def mean_summary(values: Iterable, confidence: float = 0.95, method: str = "bootstrap", seed: int = 0,
                 resamples: int = DEFAULT_RESAMPLES) -> MeanSummary:
    """:func:`mean_interval` as a :class:`MeanSummary` (n counts the finite values)."""
    x = _finite(values)
    m, lo, hi = mean_interval(x, confidence, method, seed, resamples)
    return MeanSummary(n=int(x.size), mean=m, lo=lo, hi=hi, method=method)


def _pairs(a: Sequence, b: Sequence) -> list[tuple]:
    if len(a) != len(b):
        raise ValueError(f"paired sequences differ in length: {len(a)} vs {len(b)}")
    return list(zip(a, b))


def mcnemar_exact(a: Sequence, b: Sequence, confidence: float = 0.95, method: str = "bootstrap",
                  seed: int = 0, resamples: int = DEFAULT_RESAMPLES) -> PairedTest:
    """Exact McNemar test of paired indicators a[i], b[i] (len n, bool/0/1/None).

    Pairs with a None are dropped. p = two-sided binomial test of a_only out of
    a_only + b_only discordant pairs at 1/2; no discordant pair gives p = 1, no
    pair at all p = nan. The difference of rates gets a :func:`mean_interval`
    of the paired 0/1 differences.
    """
    keep = [(x, y) for x, y in _pairs(a, b) if x is not None and y is not None]
    xa = _indicators([x for x, _ in keep])
    xb = _indicators([y for _, y in keep])
    a_only, b_only = int((xa & ~xb).sum()), int((~xa & xb).sum())
    n = int(xa.size)
    if n == 0:
        p = math.nan
    elif a_only + b_only == 0:
        p = 1.0  # no discordant pair: no evidence of a difference
    else:
        p = float(_st.binomtest(a_only, a_only + b_only, 0.5, alternative="two-sided").pvalue)
    d, lo, hi = mean_interval(xa.astype(float) - xb.astype(float), confidence, method, seed, resamples)
    return PairedTest(test="mcnemar_exact", n_pairs=n, statistic=float(min(a_only, b_only)), p=p,
                      difference=d, lo=lo, hi=hi, a_only=a_only, b_only=b_only)


def wilcoxon_paired(a: Sequence, b: Sequence, confidence: float = 0.95, method: str = "bootstrap",
                    seed: int = 0, resamples: int = DEFAULT_RESAMPLES) -> PairedTest:
    """Two-sided Wilcoxon signed-rank test of a[i] - b[i] over the pairs where both
    are finite (len n each, None/NaN allowed).

    Zero differences are discarded (scipy's "wilcox"); scipy's "auto" p-value
    (exact for n <= 50 without ties, exhaustive permutations for n <= 13 with
    ties, else normal approximation; all deterministic). Fewer than
    :data:`MIN_PAIRS` pairs: p = nan; all differences zero: p = 1.
    """
    keep = []
    for x, y in _pairs(a, b):
        if x is None or y is None:
            continue
        x, y = float(x), float(y)
        if math.isfinite(x) and math.isfinite(y):
            keep.append(x - y)
    d = np.asarray(keep, dtype=np.float64)
    mean_d, lo, hi = mean_interval(d, confidence, method, seed, resamples)
    if d.size < MIN_PAIRS:
        stat, p = math.nan, math.nan
    elif not np.any(d != 0.0):
        stat, p = 0.0, 1.0
    else:
        stat, p = _wilcoxon(d)
    return PairedTest(test="wilcoxon", n_pairs=int(d.size), statistic=stat, p=p, difference=mean_d, lo=lo, hi=hi)


def _wilcoxon(d: np.ndarray) -> tuple[float, float]:
    """(min(W+, W-), two-sided p) of differences d (n,), not all zero: scipy's
    ``wilcoxon(d, method="auto")``. Where that resolves to its exhaustive
    sign-flip permutation test (ties or zeros, n <= 13) scipy evaluates the
    statistic in a Python loop (~2 s at n = 13, and times in steps of dt tie
    often), so the same permutation test is run here with a vectorised W+;
    the tests check the p-values are identical."""
    nonzero = d[d != 0.0]
    if nonzero.size == 1:  # one sign flip either way: W = min(W+, W-) = 0, every permutation as extreme
        return 0.0, 1.0
    ties = np.unique(np.abs(nonzero)).size < nonzero.size
    if (ties or nonzero.size < d.size) and d.size <= 13:
        stat = float(_st.wilcoxon(d, zero_method="wilcox", method="asymptotic").statistic)
        # |d| and so its ranks are unchanged by sign flips: rank once
        ranks = _st.rankdata(np.abs(nonzero))

        def w_plus(x, axis=-1):
            return np.sum(np.where(x > 0, ranks, 0.0), axis=axis)

        res = _st.permutation_test((nonzero,), w_plus, permutation_type="samples", n_resamples=np.inf,
                                   vectorized=True, alternative="two-sided")
        return stat, float(res.pvalue)
    r = _st.wilcoxon(d, zero_method="wilcox", alternative="two-sided", method="auto")
    return float(r.statistic), float(r.pvalue)
