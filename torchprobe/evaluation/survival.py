"""Success as a function of the time limit: the cumulative incidence of success
(time to merge, lane change; time to cross, intersection), with collisions as a
competing event.

An episode ends in one of three ways: it succeeds (the event of interest, at its
time to merge / cross), it collides (a competing event, at its end: a collided
episode can no longer succeed), or it runs out of time or steps (censored at its
end: all that is known is that nothing had happened by then).

Why not 1 - Kaplan–Meier: censoring the collisions treats a collided episode as
one that might still have succeeded later, so 1 - KM estimates the success of a
world without collisions, and overstates it. The Aalen–Johansen
estimate of the cumulative incidence of success,

    F(t) = sum_{t_j <= t} S(t_j-) d1_j / n_j,

over the distinct times t_j of any event (d_j events there, d1_j of them
successes, n_j episodes at risk: event or censoring time >= t_j; a censoring
tied with an event counts as at risk), with S the Kaplan–Meier estimate of
"nothing has happened yet" (both kinds of event), counts a collision as a
failure for good: without censoring before t, F(t) is exactly the share of
episodes that succeeded by t.

Its variance is the delta-method one (Marubini & Valsecchi; as in Stata's
stcompet):

    Var F(t) = sum_{t_j <= t} ( [F(t) - F(t_j)]^2 d_j / (n_j (n_j - d_j))
                                + S(t_j-)^2 d1_j (n_j - d1_j) / n_j^3
                                - 2 [F(t) - F(t_j)] S(t_j-) d1_j / n_j^2 ),

which is Greenwood's without collisions and the binomial F (1 - F) / n without
censoring (the tests check both, and the band's coverage by simulation). The
band is by default the log-log one (F^exp(±z se / (F log F))), which stays
inside [0, 1]; "linear" is F ± z se, clipped. Where F is 0 or 1 the band has
zero width; the table's cells (:func:`success_by`) then use a Wilson interval.
Past the last observed time F is undefined (NaN) unless nobody is left at risk.

:func:`kaplan_meier` (the product-limit estimate with Greenwood's variance,
checked against scipy.stats.ecdf) is kept for single-cause data.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np

#: [s] the time limits of the table's "success by t" rows.
SUCCESS_BY_S: tuple[float, ...] = (10.0, 15.0, 20.0, 25.0)
CI_METHODS = ("log-log", "linear")


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    from scipy.stats import norm

    return float(norm.ppf(0.5 + 0.5 * confidence))


def _inputs(durations: Iterable[float], labels: Iterable, dtype, name: str, confidence: float,
            method: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(z of ``confidence``, durations (n,) float64, ``labels`` (n,) as ``dtype``),
    checked: a known band ``method``, equal lengths, durations finite and >= 0."""
    if method not in CI_METHODS:
        raise ValueError(f"method must be one of {CI_METHODS}, got {method!r}")
    z = _z(confidence)
    t = np.asarray(list(durations), dtype=np.float64).reshape(-1)
    lab = np.asarray(list(labels), dtype=dtype).reshape(-1)
    if t.shape != lab.shape:
        raise ValueError(f"durations and {name} differ in length: {t.size} vs {lab.size}")
    if t.size and not (np.isfinite(t).all() and (t >= 0).all()):
        raise ValueError("durations must be finite and >= 0")
    return z, t, lab


class _StepEstimate:
    """What a step-function estimate over ``times`` (K,) shares: where it is
    known, and its plotting grid. Needs ``times``, ``survival`` (the probability
    that nothing has happened yet, just after each time), ``n`` and ``max_time``."""

    @property
    def complete(self) -> bool:
        """Nobody is left at risk after the last event: the estimate is known from then on."""
        return bool(self.times.size and self.survival[-1] == 0.0)

    def _index(self, t: float) -> int:
        """Index of the last event time <= t (-1: before the first)."""
        return int(np.searchsorted(self.times, t, side="right")) - 1

    def defined_at(self, t: float) -> bool:
        """Whether the estimate at t is known: t within the follow-up, or :attr:`complete`."""
        if self.n == 0 or not math.isfinite(t):
            return False
        return t <= self.max_time or self.complete

    def _step_x(self) -> np.ndarray:
        """(K+2,) 0, the event times, then max_time (or the last event time)."""
        end = self.max_time if math.isfinite(self.max_time) else 0.0
        last = self.times[-1] if self.times.size else 0.0
        return np.concatenate([[0.0], self.times, [max(end, last)]])


def _padded(a: np.ndarray, start: float) -> np.ndarray:
    """``a`` (K,) on the :meth:`_StepEstimate._step_x` grid: ``start`` first, its last value repeated."""
    return np.concatenate([[start], a, a[-1:] if a.size else [start]])


@dataclass(frozen=True)
class KaplanMeier(_StepEstimate):
    """A product-limit estimate (see the module docstring).

    times (K,): the distinct event times, increasing; at_risk (K,), events (K,):
    n_i and d_i there; survival (K,): S just after each; lower / upper (K,): its
    confidence band; greenwood (K,): the cumulative sum d_i / (n_i (n_i - d_i))
    (inf once S = 0). n: observations; max_time: the largest observed time
    (event or censoring; nan without observations); censored (C,): the
    censoring times, sorted (for tick marks).
    """

    times: np.ndarray
    at_risk: np.ndarray
    events: np.ndarray
    survival: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    greenwood: np.ndarray
    n: int
    max_time: float
    censored: np.ndarray
    confidence: float = 0.95
    method: str = "log-log"

    def survival_at(self, t: float) -> tuple[float, float, float]:
        """(S(t), lower, upper); (1, 1, 1) before the first event; NaNs where not
        :meth:`defined_at`."""
        if not self.defined_at(t):
            return math.nan, math.nan, math.nan
        i = self._index(t)
        if i < 0:
            return 1.0, 1.0, 1.0
        return float(self.survival[i]), float(self.lower[i]), float(self.upper[i])

    def success_at(self, t: float) -> tuple[float, float, float]:
        """(1 - S(t), lower, upper): the estimated share that succeeded by t."""
        s, lo, hi = self.survival_at(t)
        return 1.0 - s, 1.0 - hi, 1.0 - lo

    def events_by(self, t: float) -> int:
        """Events observed at or before t."""
        i = self._index(t)
        return int(self.events[: i + 1].sum())

    def step(self) -> dict:
        """The step function for plotting: ``x`` (K+2,) 0, the event times, then
        max_time (or the last event time); ``survival`` / ``lower`` / ``upper``
        (K+2,) the values from each x on (to be drawn ``where="post"``)."""
        return dict(x=self._step_x(), survival=_padded(self.survival, 1.0), lower=_padded(self.lower, 1.0),
                    upper=_padded(self.upper, 1.0))


def kaplan_meier(durations: Iterable[float], observed: Iterable[bool], confidence: float = 0.95,
                 method: str = "log-log") -> KaplanMeier:
    """The Kaplan–Meier estimate of durations (n,) (finite, >= 0) of which
    ``observed`` (n,) are events and the rest right-censored; ``method`` of the
    confidence band: "log-log" (default) or "linear" (see the module docstring)."""
    z, t, e = _inputs(durations, observed, bool, "observed", confidence, method)
    times = np.unique(t[e])
    at_risk = (t[None, :] >= times[:, None]).sum(1)
    events = (e[None, :] & (t[None, :] == times[:, None])).sum(1)
    surv = np.cumprod(1.0 - events / at_risk)
    with np.errstate(divide="ignore", invalid="ignore"):
        gw = np.cumsum(np.where(at_risk > events, events / (at_risk * (at_risk - events)), np.inf))
        if method == "linear":
            half = z * surv * np.sqrt(gw)
            half = np.where(surv > 0, half, 0.0)
            lo, hi = np.clip(surv - half, 0.0, 1.0), np.clip(surv + half, 0.0, 1.0)
        else:
            # theta = log(-log S), se(theta) = sqrt(gw) / |log S|; S = exp(-exp(theta))
            se = np.sqrt(gw) / np.abs(np.log(surv))
            lo, hi = surv ** np.exp(z * se), surv ** np.exp(-z * se)
            zero = surv <= 0.0
            lo, hi = np.where(zero, 0.0, lo), np.where(zero, 0.0, hi)
    return KaplanMeier(times=times, at_risk=at_risk, events=events, survival=surv, lower=lo, upper=hi,
                       greenwood=gw, n=int(t.size), max_time=float(t.max()) if t.size else math.nan,
                       censored=np.sort(t[~e]), confidence=confidence, method=method)


# --------------------------------------------------------------------------- competing risks


@dataclass(frozen=True)
class CumulativeIncidence(_StepEstimate):
    """An Aalen–Johansen estimate of the cumulative incidence of success (see the
    module docstring).

    times (K,): the distinct times of any event, increasing; at_risk (K,), events
    (K,) (of any kind), successes (K,): n_j, d_j, d1_j there; incidence (K,): F just
    after each; lower / upper (K,): its confidence band; stderr (K,): the
    delta-method standard error; survival (K,): S, nothing has happened yet,
    just after each. n: observations; max_time: the largest observed time
    (nan without observations); censored (C,): the censoring times, sorted (for
    tick marks); complete: nobody is left at risk after the last event (F is
    known from then on).
    """

    times: np.ndarray
    at_risk: np.ndarray
    events: np.ndarray
    successes: np.ndarray
    incidence: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    stderr: np.ndarray
    survival: np.ndarray
    n: int
    max_time: float
    censored: np.ndarray
    confidence: float = 0.95
    method: str = "log-log"

    def success_at(self, t: float) -> tuple[float, float, float]:
        """(F(t), lower, upper): the estimated share that succeeded by t; (0, 0, 0)
        before the first event; NaNs where not :meth:`defined_at`."""
        if not self.defined_at(t):
            return math.nan, math.nan, math.nan
        i = self._index(t)
        if i < 0:
            return 0.0, 0.0, 0.0
        return float(self.incidence[i]), float(self.lower[i]), float(self.upper[i])

    def events_by(self, t: float) -> int:
        """Successes observed at or before t."""
        return int(self.successes[: self._index(t) + 1].sum())

    def step(self) -> dict:
        """The step function for plotting: ``x`` (K+2,) 0, the event times, then
        max_time; ``incidence`` / ``lower`` / ``upper`` (K+2,) the values from each x
        on (to be drawn ``where="post"``); ``complete`` (see the class)."""
        return dict(x=self._step_x(), incidence=_padded(self.incidence, 0.0), lower=_padded(self.lower, 0.0),
                    upper=_padded(self.upper, 0.0), complete=self.complete)


def cumulative_incidence(durations: Iterable[float], outcomes: Iterable[int], confidence: float = 0.95,
                         method: str = "log-log") -> CumulativeIncidence:
    """The Aalen–Johansen cumulative incidence of SUCCESS in ``durations`` (n,)
    (finite, >= 0) with ``outcomes`` (n,) SUCCESS, COLLISION (any other nonzero
    code counts as a competing event too) or CENSORED; ``method`` of the band:
    "log-log" (default) or "linear" (see the module docstring)."""
    z, t, o = _inputs(durations, outcomes, np.int64, "outcomes", confidence, method)
    if (o < 0).any():
        raise ValueError(f"outcomes must be >= 0 (0 censored, 1 success, 2 collision), got {int(o.min())}")
    event = o > 0
    times = np.unique(t[event])
    at = t[None, :] == times[:, None]  # (K, n)
    n_j = (t[None, :] >= times[:, None]).sum(1).astype(np.float64)
    d_j = (at & event[None]).sum(1).astype(np.float64)
    d1_j = (at & (o == SUCCESS)[None]).sum(1).astype(np.float64)
    surv = np.cumprod(1.0 - d_j / n_j)
    before = np.concatenate([[1.0], surv[:-1]])  # S(t_j-)
    F = np.cumsum(before * d1_j / n_j)
    # where everyone at risk had an event, S = 0 and F is constant from there on: the term is 0
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(n_j > d_j, d_j / (n_j * (n_j - d_j)), 0.0)
    diff = np.tril(F[:, None] - F[None, :])  # (K, K): F(t_k) - F(t_j), j <= k
    low = np.tril(np.ones_like(diff))
    var = ((diff ** 2) * g[None]).sum(1) + (low * (before ** 2 * d1_j * (n_j - d1_j) / n_j ** 3)[None]).sum(1) \
        - 2.0 * (diff * (before * d1_j / n_j ** 2)[None]).sum(1)
    se = np.sqrt(np.clip(var, 0.0, None))
    inner = (F > 0.0) & (F < 1.0) & (se > 0.0)
    if method == "linear":
        lo, hi = np.clip(F - z * se, 0.0, 1.0), np.clip(F + z * se, 0.0, 1.0)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(inner, z * se / (F * np.abs(np.log(np.where(inner, F, 0.5)))), 0.0)
        lo, hi = F ** np.exp(a), F ** np.exp(-a)
    lo, hi = np.where(inner, lo, F), np.where(inner, hi, F)
    return CumulativeIncidence(times=times, at_risk=n_j.astype(np.int64), events=d_j.astype(np.int64),
                               successes=d1_j.astype(np.int64), incidence=F, lower=lo, upper=hi, stderr=se,
                               survival=surv, n=int(t.size), max_time=float(t.max()) if t.size else math.nan,
                               censored=np.sort(t[~event]), confidence=confidence, method=method)


# --------------------------------------------------------------------------- from result rows


def _num(v) -> Optional[float]:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


#: Outcome codes of :func:`outcome_times` and :func:`cumulative_incidence`.
CENSORED, SUCCESS, COLLISION = 0, 1, 2


def outcome_times(rows: Iterable[Mapping], time_key: str) -> tuple[np.ndarray, np.ndarray]:
    """(times (n,), outcomes (n,)) of result rows: a successful episode is a
    SUCCESS at ``row[time_key]`` (time_to_merge / time_to_cross), a collided one a
    COLLISION at ``row["duration"]``, any other one CENSORED at its duration. Rows
    that lack the time they need are left out. Times are rounded to 1e-9 s, so
    that k dt computed two ways ties."""
    t, o = [], []
    for r in rows:
        ok = bool(r.get("success"))
        v = _num(r.get(time_key)) if ok else _num(r.get("duration"))
        if v is None:
            continue
        t.append(round(v, 9))
        o.append(SUCCESS if ok else COLLISION if bool(r.get("collision")) else CENSORED)
    return np.asarray(t, dtype=np.float64), np.asarray(o, dtype=np.int64)


def estimate(rows: Iterable[Mapping], time_key: str, confidence: float = 0.95,
             method: str = "log-log") -> "CumulativeIncidence":
    """:func:`cumulative_incidence` of success in :func:`outcome_times`."""
    t, o = outcome_times(rows, time_key)
    return cumulative_incidence(t, o, confidence, method)


@dataclass(frozen=True)
class SuccessBy:
    """A table cell: F(at), the cumulative incidence of success, over n episodes
    (events: the successes by ``at``), (lo, hi) its confidence interval; NaN where
    not estimable. interval: "delta" (the estimate's band) or "wilson" (see
    :func:`success_by`)."""

    n: int
    events: int
    at: float
    rate: float
    lo: float
    hi: float
    interval: str = "delta"


def success_by(est: CumulativeIncidence, at: float) -> SuccessBy:
    """The :class:`SuccessBy` cell of ``est`` at time ``at``.

    Where the estimate is 0 or 1 its band has zero width (a 100 % [100, 100] from
    three episodes says nothing); there the interval is the Wilson score interval
    of the successes by ``at`` among the episodes whose outcome at ``at`` is known
    (not censored before it): without censoring before ``at`` the estimate is
    exactly that proportion."""
    rate, lo, hi = est.success_at(at)
    events = est.events_by(at)
    if math.isfinite(rate) and lo == hi:
        from .stats import wilson_interval

        known = est.n - int(np.searchsorted(est.censored, at, side="left"))
        lo, hi = wilson_interval(events, known, est.confidence)
        return SuccessBy(n=est.n, events=events, at=float(at), rate=rate, lo=lo, hi=hi, interval="wilson")
    return SuccessBy(n=est.n, events=events, at=float(at), rate=rate, lo=lo, hi=hi)


def curves(rows: Sequence[Mapping], time_key: str, label_of=lambda r: str(r["planner"]),
           labels: Optional[Sequence[str]] = None, confidence: float = 0.95) -> dict[str, CumulativeIncidence]:
    """{label: its :func:`estimate`} of rows grouped by ``label_of(row)`` (in
    ``labels`` order when given, else order of appearance)."""
    groups: dict[str, list] = {lab: [] for lab in (labels or ())}
    for r in rows:
        lab = label_of(r)
        if labels is None or lab in groups:
            groups.setdefault(lab, []).append(r)
    return {lab: estimate(g, time_key, confidence) for lab, g in groups.items()}
