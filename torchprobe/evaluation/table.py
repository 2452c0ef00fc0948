"""Paper-style result tables (Tables II/III) from per-episode result rows.

Rows are the dicts of :meth:`torchprobe.runner.metrics.EpisodeResult.to_dict`
(NaN stored as None; extra keys ignored). :func:`summarize` gives, per planner
(columns) and metric (rows), n, the rate or mean and its interval, and for each
baseline a paired test of the reference planner against it over episodes
matched on (scene, seed). :class:`EvalTable` renders Markdown, CSV and JSON.

A column is whatever the rows' ``planner`` holds: ``torchprobe eval`` comparing
predictors relabels its rows ``planner/predictor`` (one column per arm) first.
The "success by t" rows are cumulative incidences of success (:mod:`.survival`,
Aalen–Johansen): the share that merged / crossed by t, a collision a competing
event, a time-out censored at its end.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

from . import stats, survival

DEFAULT_ORDER = ("cc_mpc", "no_probing", "probing")
MISSING = "–"  # en dash: cell with no defined value (n = 0)


@dataclass(frozen=True)
class Metric:
    """One table row. kind "rate": bool per episode, shown in %; kind "mean":
    float per episode in ``unit``, averaged where defined (not None/NaN); kind
    "survival": the cumulative incidence of success F(``at``) of the row key
    ``event_time`` (collisions competing, other episodes censored at ``duration``), in %,
    with no paired test. higher_is_better: None where neither direction is
    better; digits: decimals of a mean cell; optional: the row is left out where
    no episode defines the value (a switch delay without a switching driver,
    result lines written before the metric existed)."""

    key: str
    label: str
    kind: str = "mean"
    unit: str = ""
    higher_is_better: Optional[bool] = None
    digits: int = 2
    event_time: Optional[str] = None  # kind "survival": time_to_merge / time_to_cross
    at: Optional[float] = None  # kind "survival": [s]
    optional: bool = False

    def __post_init__(self):
        if self.kind not in ("rate", "mean", "survival"):
            raise ValueError(f"Metric {self.key!r}: kind must be 'rate', 'mean' or 'survival', got {self.kind!r}")
        if self.kind == "survival" and (not self.event_time or self.at is None):
            raise ValueError(f"Metric {self.key!r}: kind 'survival' needs event_time and at")

    @property
    def title(self) -> str:
        """Row label with unit and direction, e.g. "Time to merge (s) ↓"."""
        unit = f" ({self.unit})" if self.unit else ""
        arrow = {True: " ↑", False: " ↓", None: ""}[self.higher_is_better]
        return f"{self.label}{unit}{arrow}"


_SUCCESS = Metric("success", "Success", "rate", "", True)
_COLLISION = Metric("collision", "Collision", "rate", "", False)
_SPEED = Metric("mean_speed", "Velocity", "mean", "m/s", True)
_JERK = Metric("mean_jerk", "Longitudinal jerk", "mean", "m/s³", False)
_ANG_JERK = Metric("mean_angular_jerk", "Angular jerk", "mean", "rad/s²", False, 3)
# closest approach of the bodies, soonest time to collision, and how often the safety layer braked
_SAFETY = (Metric("min_gap", "Min gap", "mean", "m", True),
           Metric("min_ttc", "Min TTC", "mean", "s", True),
           Metric("safety_interventions", "Safety interventions / episode", "mean", "", False))



def success_by_metric(event_time: str, at: float) -> Metric:
    """The "Success by <at> s" row: the cumulative incidence of success at ``at`` (by ``event_time``)."""
    return Metric(f"success_by_{at:g}s", f"Success by {at:g} s", "survival", "", True, event_time=event_time,
                  at=float(at))


# how well the belief reads the drivers' types at the merge step (runner/estimation.py)
_ESTIMATOR = tuple(Metric(*a, optional=True) for a in (
    ("classified", "Types classified at merge", "mean", "%", True, 1),
    ("brier", "Brier score of P(defensive)", "mean", "", False, 3),
    ("log_loss", "Log-loss of P(defensive)", "mean", "", False, 3),
    ("time_to_classify", "Time to classify", "mean", "s", False),
    ("switch_delay", "Switch detection delay", "mean", "s", False)))

LANE_CHANGE_METRICS: tuple[Metric, ...] = (
    _SUCCESS, _COLLISION,
    Metric("time_to_merge", "Time to merge", "mean", "s", False),
    *(success_by_metric("time_to_merge", t) for t in survival.SUCCESS_BY_S),
    Metric("gap_ahead", "Gap to vehicle ahead", "mean", "m", True),
    Metric("gap_behind", "Gap to vehicle behind", "mean", "m", True),
    _SPEED, _JERK, _ANG_JERK, *_SAFETY, *_ESTIMATOR,
)
INTERSECTION_METRICS: tuple[Metric, ...] = (
    _SUCCESS, _COLLISION,
    Metric("time_to_cross", "Time to cross", "mean", "s", False),
    *(success_by_metric("time_to_cross", t) for t in survival.SUCCESS_BY_S),
    _SPEED, _JERK, _ANG_JERK, *_SAFETY,
)

Summary = Union[stats.RateSummary, stats.MeanSummary, survival.SuccessBy]


def _num(x: Any) -> Any:
    """JSON-able float: NaN -> None."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _p_text(p: float) -> str:
    if not math.isfinite(p):
        return MISSING
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


@dataclass(frozen=True)
class EvalTable:
    """Summaries of one evaluation.

    cells[(planner, metric.key)]: RateSummary / MeanSummary / survival.SuccessBy
        (n = 0 where the metric is never defined for that planner).
    paired[(baseline, metric.key)]: PairedTest of ``reference`` (A) vs baseline (B).
    n_episodes[planner]: rows of that planner.
    unmatched[baseline]: (reference episodes without a baseline match, baseline
        episodes without a reference match); they are left out of the tests.
    """

    metrics: tuple[Metric, ...]
    planners: tuple[str, ...]
    cells: Mapping[tuple[str, str], Summary]
    paired: Mapping[tuple[str, str], stats.PairedTest]
    n_episodes: Mapping[str, int]
    unmatched: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    reference: Optional[str] = None
    confidence: float = 0.95
    method: str = "bootstrap"
    resamples: int = stats.DEFAULT_RESAMPLES
    seed: int = 0

    @property
    def baselines(self) -> tuple[str, ...]:
        """Planners the reference was tested against, in column order."""
        return tuple(p for p in self.planners if any((p, m.key) in self.paired for m in self.metrics))

    # ------------------------------------------------------------------ text

    def cell_text(self, planner: str, metric: Metric) -> str:
        """"98.0 % [93.0, 99.5]" (rate) or "6.87 [6.61, 7.12]" (mean); "–" if n = 0."""
        s = self.cells[(planner, metric.key)]
        if s.n == 0:
            return MISSING
        if isinstance(s, survival.SuccessBy):
            if not math.isfinite(s.rate):  # every episode ended before t: S(t) unknown
                return MISSING
            return f"{100 * s.rate:.1f} % [{100 * s.lo:.1f}, {100 * s.hi:.1f}]"
        if isinstance(s, stats.RateSummary):
            return f"{100 * s.rate:.1f} % [{100 * s.lo:.1f}, {100 * s.hi:.1f}]"
        d = metric.digits
        if not math.isfinite(s.lo):  # a single value has no interval
            return f"{s.mean:.{d}f}"
        return f"{s.mean:.{d}f} [{s.lo:.{d}f}, {s.hi:.{d}f}]"

    def paired_text(self, baseline: str, metric: Metric) -> str:
        """"+5.0 pp, p = 0.021 (9:1)" (rate: difference, McNemar, discordant pairs
        reference-only:baseline-only) or "Δ -0.52 [-0.80, -0.21], p = 0.003 (n = 95)"."""
        t = self.paired.get((baseline, metric.key))
        if t is None or t.n_pairs == 0:
            return MISSING
        if t.test == "mcnemar_exact":
            return f"{100 * t.difference:+.1f} pp, {_p_text(t.p)} ({t.a_only}:{t.b_only})"
        d = metric.digits
        ci = f" [{t.lo:+.{d}f}, {t.hi:+.{d}f}]" if math.isfinite(t.lo) else ""
        return f"Δ {t.difference:+.{d}f}{ci}, {_p_text(t.p)} (n = {t.n_pairs})"

    def footnote(self) -> str:
        """Methods, n per planner and tests, as one paragraph."""
        c = f"{100 * self.confidence:g} %"
        ns = ", ".join(f"{p} {self.n_episodes[p]}" for p in self.planners)
        ci = (f"bootstrap BCa ({self.resamples} resamples, seed {self.seed})" if self.method == "bootstrap"
              else "Student t")
        text = (f"Episodes: {ns}. Rates: Wilson score {c} CI. Means: {ci} {c} CI over the episodes where "
                f"the value is defined (times and gaps: episodes that merged/crossed; min TTC: episodes that "
                f"closed in on an agent).")
        if any(m.kind == "survival" for m in self.metrics):
            text += (f" Success by t: cumulative incidence (Aalen–Johansen) of merging/crossing by t, a collision "
                     f"a competing event, a time-out censored at its end; log-log delta-method {c} CI (at 0 "
                     f"or 100 %, where it has no width: Wilson over the episodes not censored before t); "
                     f"– where every episode ended before t; not in the paired tests.")
        if self.baselines:
            um = "; ".join(f"{b} {self.unmatched.get(b, (0, 0))[0]}/{self.unmatched.get(b, (0, 0))[1]}"
                           for b in self.baselines)
            text += (f" Paired tests of {self.reference} vs each baseline over episodes matched on (scene, seed): "
                     f"exact McNemar (two-sided binomial test on discordant pairs, shown as "
                     f"{self.reference}-only:baseline-only) for rates, difference in percentage points; "
                     f"Wilcoxon signed-rank (two-sided) for means over pairs where both values are defined, "
                     f"Δ = mean paired difference ({self.reference} - baseline) with its {c} CI. "
                     f"Unmatched episodes (reference/baseline), left out of the tests: {um}.")
        return text

    def to_markdown(self) -> str:
        """Main table (rows = metrics, columns = planners), the paired table if any,
        and the footnote. Deterministic (fixed formats)."""
        def table(header: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
            lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
            return lines + ["| " + " | ".join(r) + " |" for r in body]

        out = table(["Metric", *self.planners],
                    ([m.title, *(self.cell_text(p, m) for p in self.planners)] for m in self.metrics))
        if self.baselines:
            out += ["", f"Paired tests, {self.reference} vs baseline:", ""]
            out += table(["Metric", *(f"vs {b}" for b in self.baselines)],
                         ([m.title, *(self.paired_text(b, m) for b in self.baselines)] for m in self.metrics
                          if m.kind != "survival"))
        out += ["", self.footnote()]
        return "\n".join(out) + "\n"

    # ------------------------------------------------------------------ data

    CSV_FIELDS = ("row", "planner", "baseline", "metric", "label", "n", "value", "lo", "hi", "statistic", "p")

    def records(self) -> list[dict]:
        """Long format, one dict per cell (row "summary": planner, metric, label, n, value,
        lo, hi) then per paired test (row "paired": planner = reference, baseline,
        n = pairs, value = mean difference, lo, hi, statistic, p); NaN -> None."""
        recs = []
        for p in self.planners:
            for m in self.metrics:
                s = self.cells[(p, m.key)]
                value = s.mean if isinstance(s, stats.MeanSummary) else s.rate
                recs.append(dict(row="summary", planner=p, baseline=None, metric=m.key, label=m.title, n=s.n,
                                 value=value, lo=s.lo, hi=s.hi, statistic=None, p=None))
        for b in self.baselines:
            for m in self.metrics:
                t = self.paired.get((b, m.key))
                if t is not None:
                    recs.append(dict(row="paired", planner=self.reference, baseline=b, metric=m.key, label=m.title,
                                     n=t.n_pairs,
                                     value=t.difference, lo=t.lo, hi=t.hi, statistic=t.statistic, p=t.p))
        return [{k: _num(v) for k, v in r.items()} for r in recs]

    def to_csv(self) -> str:
        """:meth:`records` as CSV (header :attr:`CSV_FIELDS`); floats as repr
        (exact round trip), None as an empty field."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.CSV_FIELDS)
        for r in self.records():
            w.writerow(["" if r[k] is None else (repr(r[k]) if isinstance(r[k], float) else r[k])
                        for k in self.CSV_FIELDS])
        return buf.getvalue()

    def to_dict(self) -> dict:
        """JSON-able dict: settings, metrics, n_episodes, unmatched, records (NaN -> None)."""
        return dict(reference=self.reference, confidence=self.confidence, method=self.method,
                    resamples=self.resamples, seed=self.seed, planners=list(self.planners),
                    metrics=[asdict(m) for m in self.metrics], n_episodes=dict(self.n_episodes),
                    unmatched={b: list(v) for b, v in self.unmatched.items()}, records=self.records())


# ---------------------------------------------------------------------- building


def _planner_order(rows: Sequence[Mapping], planners: Optional[Sequence[str]]) -> tuple[str, ...]:
    found = list(dict.fromkeys(str(r["planner"]) for r in rows))
    if planners is not None:
        unknown = [p for p in planners if p not in found]
        if unknown:
            raise ValueError(f"planner(s) {unknown} not in the rows; planners present: {sorted(found)}")
        return tuple(dict.fromkeys(planners))
    return tuple(p for p in DEFAULT_ORDER if p in found) + tuple(p for p in found if p not in DEFAULT_ORDER)


def _by_episode(rows: Sequence[Mapping], planner: str) -> dict[tuple, Mapping]:
    out: dict[tuple, Mapping] = {}
    for r in rows:
        k = (r.get("scene"), r.get("seed"))
        if k in out:
            # two results for one episode cannot be paired unambiguously
            raise ValueError(f"planner {planner!r} has more than one row for (scene, seed) = {k}")
        out[k] = r
    return out


def summarize(rows: Iterable[Mapping], metrics: Sequence[Metric] = LANE_CHANGE_METRICS,
              planners: Optional[Sequence[str]] = None, reference: Optional[str] = "probing",
              confidence: float = 0.95, method: str = "bootstrap", seed: int = 0,
              resamples: int = stats.DEFAULT_RESAMPLES) -> EvalTable:
    """Table of ``rows`` (episode dicts) over ``metrics``.

    planners: column order (and selection); default cc_mpc, no_probing, probing
    present in the rows, then the others in order of appearance. Unknown names
    raise ValueError. reference: the planner tested against every other column
    (no paired section if it is None or not a column). A metric key absent from
    a planner's rows gives n = 0 (shown "–"). method/seed/resamples: interval of
    the means and of the paired differences (see :func:`stats.mean_interval`).
    Kind "survival" metrics: :func:`survival.success_by` of the planner's rows
    (n: the rows with the times they need), no paired test.
    """
    rows = list(rows)
    cols = _planner_order(rows, planners)
    per = {p: [r for r in rows if str(r["planner"]) == p] for p in cols}
    kw = dict(confidence=confidence, method=method, seed=seed, resamples=resamples)
    cells: dict[tuple[str, str], Summary] = {}
    for p in cols:
        for m in metrics:
            if m.kind == "survival":
                km = survival.estimate(per[p], m.event_time, confidence)
                cells[(p, m.key)] = survival.success_by(km, m.at)
                continue
            vals = [r.get(m.key) for r in per[p]]
            try:
                cells[(p, m.key)] = (stats.rate_summary(vals, confidence) if m.kind == "rate"
                                     else stats.mean_summary(vals, **kw))
            except (TypeError, ValueError) as e:  # say which cell the bad value is in
                raise ValueError(f"metric {m.key!r} of planner {p!r}: {e}") from e
    metrics = [m for m in metrics if not m.optional or any(getattr(cells[(p, m.key)], "n", 0) for p in cols)]
    paired: dict[tuple[str, str], stats.PairedTest] = {}
    unmatched: dict[str, tuple[int, int]] = {}
    if reference in cols and len(cols) > 1:
        ref = _by_episode(per[reference], reference)
        for b in cols:
            if b == reference:
                continue
            base = _by_episode(per[b], b)
            keys = [k for k in ref if k in base]  # reference order: deterministic
            unmatched[b] = (len(ref) - len(keys), len(base) - len(keys))
            for m in metrics:
                if m.kind == "survival":
                    continue
                xa = [ref[k].get(m.key) for k in keys]
                xb = [base[k].get(m.key) for k in keys]
                test = stats.mcnemar_exact if m.kind == "rate" else stats.wilcoxon_paired
                paired[(b, m.key)] = test(xa, xb, **kw)
    return EvalTable(metrics=tuple(metrics), planners=cols, cells=cells, paired=paired,
                     n_episodes={p: len(per[p]) for p in cols}, unmatched=unmatched,
                     reference=reference if paired else None, confidence=confidence, method=method,
                     resamples=resamples, seed=seed)
