"""Success as a function of the time limit: Kaplan–Meier estimates of the time to
merge (lane change) or to cross (intersection).

An episode that succeeds is an *event* at its time to merge / cross; one that
never succeeds (it timed out, was cut at ``max_steps``, or collided) is
*censored* at its end (``duration``): all that is known is that it had not
succeeded by then. :func:`kaplan_meier` is the product-limit estimator

    S(t) = prod_{t_i <= t} (1 - d_i / n_i)

over the distinct event times t_i (d_i events there, n_i episodes still at risk:
event or censoring time >= t_i; a censoring tied with an event counts as at risk,
the usual convention), with Greenwood's variance

    Var S(t) = S(t)^2 sum_{t_i <= t} d_i / (n_i (n_i - d_i)).

The confidence band is by default the log-log one (Greenwood's variance carried
to log(-log S), Kalbfleisch & Prentice), which stays inside [0, 1]; "linear" is
S ± z sqrt(Var), clipped. Where S is 0 or 1 the band has zero width (Greenwood's
variance is 0 there); the table's cells (:func:`success_by`) then use a Wilson
interval instead. Past the last observed time S is undefined (NaN) unless it has
reached 0. The tests check it against scipy.stats.ecdf, a hand-computed example,
and the empirical CDF (no censoring).

"Success by t" = 1 - S(t). Collisions are censored, not failures for good, so it
estimates the success by t of episodes that do not collide; it can exceed the
success rate, which counts a collision as a failure.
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


@dataclass(frozen=True)
class KaplanMeier:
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

    def _index(self, t: float) -> int:
        """Index of the last event time <= t (-1: before the first)."""
        return int(np.searchsorted(self.times, t, side="right")) - 1

    def defined_at(self, t: float) -> bool:
        """Whether S(t) is estimable: t within the follow-up, or S already 0."""
        if self.n == 0 or not math.isfinite(t):
            return False
        if t <= self.max_time:
            return True
        return bool(self.times.size and self.survival[-1] == 0.0)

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
        end = self.max_time if math.isfinite(self.max_time) else 0.0
        last = self.times[-1] if self.times.size else 0.0
        x = np.concatenate([[0.0], self.times, [max(end, last)]])
        pad = (lambda a: np.concatenate([[1.0], a, a[-1:] if a.size else [1.0]]))
        return dict(x=x, survival=pad(self.survival), lower=pad(self.lower), upper=pad(self.upper))


def kaplan_meier(durations: Iterable[float], observed: Iterable[bool], confidence: float = 0.95,
                 method: str = "log-log") -> KaplanMeier:
    """The Kaplan–Meier estimate of durations (n,) (finite, >= 0) of which
    ``observed`` (n,) are events and the rest right-censored; ``method`` of the
    confidence band: "log-log" (default) or "linear" (see the module docstring)."""
    if method not in CI_METHODS:
        raise ValueError(f"method must be one of {CI_METHODS}, got {method!r}")
    z = _z(confidence)
    t = np.asarray(list(durations), dtype=np.float64).reshape(-1)
    e = np.asarray(list(observed), dtype=bool).reshape(-1)
    if t.shape != e.shape:
        raise ValueError(f"durations and observed differ in length: {t.size} vs {e.size}")
    if t.size and not (np.isfinite(t).all() and (t >= 0).all()):
        raise ValueError("durations must be finite and >= 0")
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


# --------------------------------------------------------------------------- from result rows


def _num(v) -> Optional[float]:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def success_times(rows: Iterable[Mapping], time_key: str) -> tuple[np.ndarray, np.ndarray]:
    """(durations (n,), observed (n,)) of result rows: a successful episode is an
    event at ``row[time_key]`` (time_to_merge / time_to_cross), any other one is
    censored at ``row["duration"]``. Rows that lack the time they need are left
    out. Times are rounded to 1e-9 s, so that k dt computed two ways ties."""
    t, e = [], []
    for r in rows:
        ok = bool(r.get("success"))
        v = _num(r.get(time_key)) if ok else _num(r.get("duration"))
        if v is None:
            continue
        t.append(round(v, 9))
        e.append(ok)
    return np.asarray(t, dtype=np.float64), np.asarray(e, dtype=bool)


def estimate(rows: Iterable[Mapping], time_key: str, confidence: float = 0.95,
             method: str = "log-log") -> KaplanMeier:
    """:func:`kaplan_meier` of :func:`success_times`."""
    t, e = success_times(rows, time_key)
    return kaplan_meier(t, e, confidence, method)


@dataclass(frozen=True)
class SuccessBy:
    """A table cell: 1 - S(at) over n episodes (events of them observed by ``at``),
    (lo, hi) its confidence interval; NaN where not estimable. interval:
    "greenwood" (the estimate's band) or "wilson" (see :func:`success_by`)."""

    n: int
    events: int
    at: float
    rate: float
    lo: float
    hi: float
    interval: str = "greenwood"


def success_by(km: KaplanMeier, at: float) -> SuccessBy:
    """The :class:`SuccessBy` cell of ``km`` at time ``at``.

    Where the estimate is 0 or 1 Greenwood's band has zero width (a 100 % [100, 100]
    from three episodes says nothing); there the interval is the Wilson score
    interval of the events by ``at`` among the episodes whose outcome at ``at`` is
    known (not censored before it): without censoring before ``at`` the estimate
    is exactly that proportion."""
    rate, lo, hi = km.success_at(at)
    events = km.events_by(at)
    if math.isfinite(rate) and lo == hi:
        from .stats import wilson_interval

        known = km.n - int(np.searchsorted(km.censored, at, side="left"))
        lo, hi = wilson_interval(events, known, km.confidence)
        return SuccessBy(n=km.n, events=events, at=float(at), rate=rate, lo=lo, hi=hi, interval="wilson")
    return SuccessBy(n=km.n, events=events, at=float(at), rate=rate, lo=lo, hi=hi)


def curves(rows: Sequence[Mapping], time_key: str, label_of=lambda r: str(r["planner"]),
           labels: Optional[Sequence[str]] = None, confidence: float = 0.95) -> dict[str, KaplanMeier]:
    """{label: its :func:`estimate`} of rows grouped by ``label_of(row)`` (in
    ``labels`` order when given, else order of appearance)."""
    groups: dict[str, list] = {lab: [] for lab in (labels or ())}
    for r in rows:
        lab = label_of(r)
        if labels is None or lab in groups:
            groups.setdefault(lab, []).append(r)
    return {lab: estimate(g, time_key, confidence) for lab, g in groups.items()}
