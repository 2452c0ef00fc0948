"""torchprobe.evaluation.survival: the Kaplan–Meier estimator against a hand-computed
example with censoring, the empirical CDF (no censoring) and scipy.stats.ecdf
(an independent implementation, Greenwood's variance included); result rows to
(time, event); the success-curve figure."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats as st

from torchprobe.evaluation import survival
from torchprobe.evaluation.survival import kaplan_meier

Z = st.norm.ppf(0.975)

# events at 1, 2, 2, 5; censored at 2, 3, 6 (n = 7)
T = [1, 2, 2, 5, 2, 3, 6]
E = [1, 1, 1, 1, 0, 0, 0]


def test_hand_computed_example_with_censoring():
    km = kaplan_meier(T, E)
    # t=1: 7 at risk, 1 event; t=2: 6 at risk (the censoring at 2 counts), 2 events; t=5: 2 at risk, 1 event
    assert km.times.tolist() == [1, 2, 5]
    assert km.at_risk.tolist() == [7, 6, 2] and km.events.tolist() == [1, 2, 1]
    s = [6 / 7, 6 / 7 * 4 / 6, 6 / 7 * 4 / 6 * 1 / 2]
    np.testing.assert_allclose(km.survival, s, rtol=0, atol=1e-15)
    gw = np.cumsum([1 / (7 * 6), 2 / (6 * 4), 1 / (2 * 1)])  # Greenwood: d / (n (n - d))
    np.testing.assert_allclose(km.greenwood, gw, rtol=1e-14)
    assert (km.n, km.max_time, km.censored.tolist()) == (7, 6.0, [2, 3, 6])
    # S(t) is a right-continuous step: 1 before the first event, constant between events, S(6) = S(5)
    for t, want in [(0.0, 1.0), (0.99, 1.0), (1.0, s[0]), (1.5, s[0]), (2.0, s[1]), (4.9, s[1]), (5.0, s[2]),
                    (6.0, s[2])]:
        assert km.survival_at(t)[0] == pytest.approx(want, abs=1e-15), t
    assert km.survival_at(0.5)[1:] == (1.0, 1.0)
    # past the last observation (censored, S > 0): unknown
    assert all(math.isnan(v) for v in km.survival_at(6.5)) and not km.defined_at(6.5)
    assert km.events_by(2.0) == 3 and km.events_by(0.5) == 0
    # linear Greenwood band at t = 5, by hand: S ± z S sqrt(gw), clipped to [0, 1]
    lin = kaplan_meier(T, E, method="linear")
    half = Z * s[2] * math.sqrt(gw[2])
    assert lin.survival_at(5.0)[1:] == pytest.approx((max(0.0, s[2] - half), min(1.0, s[2] + half)), abs=1e-12)
    # log-log band: S^exp(±z sqrt(gw) / |log S|)
    se = math.sqrt(gw[1]) / abs(math.log(s[1]))
    assert km.survival_at(2.0)[1:] == pytest.approx((s[1] ** math.exp(Z * se), s[1] ** math.exp(-Z * se)),
                                                    abs=1e-12)
    # success by t is the complement, the band flipped
    sv, lo, hi = km.survival_at(3.0)
    assert km.success_at(3.0) == pytest.approx((1 - sv, 1 - hi, 1 - lo))


def test_without_censoring_it_is_the_empirical_cdf():
    rng = np.random.default_rng(3)
    t = np.round(rng.gamma(4.0, 3.0, size=60), 1)  # ties, as at dt = 0.1 s
    km = kaplan_meier(t, np.ones_like(t, dtype=bool))
    for x in np.concatenate([t, np.linspace(0, t.max() + 5, 57)]):
        assert km.success_at(x)[0] == pytest.approx(np.mean(t <= x), abs=1e-12), x
    assert km.survival[-1] == 0.0 and km.defined_at(t.max() + 100)  # all succeeded: known from then on
    assert km.survival_at(t.max() + 1)[1:] == (0.0, 0.0)


@pytest.mark.parametrize("method", ["log-log", "linear"])
def test_matches_scipy_ecdf(method):
    rng = np.random.default_rng(0)
    t = np.round(rng.exponential(8.0, size=80), 1)
    e = rng.random(80) < 0.7
    km = kaplan_meier(t, e, method=method)
    ref = st.ecdf(st.CensoredData(uncensored=t[e], right=t[~e])).sf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # scipy: the log-log band is undefined where S = 0
        ci = ref.confidence_interval(0.95, method=method)
    grid = np.linspace(0.0, t.max(), 301)
    np.testing.assert_allclose([km.survival_at(x)[0] for x in grid], ref.evaluate(grid), atol=1e-12)
    at_events = np.isin(ref.quantiles, km.times)
    ok = np.isfinite(ci.low.probabilities[at_events])
    np.testing.assert_allclose(km.lower[ok], ci.low.probabilities[at_events][ok], atol=1e-12)
    np.testing.assert_allclose(km.upper[ok], ci.high.probabilities[at_events][ok], atol=1e-12)


def test_edge_cases_and_errors():
    empty = kaplan_meier([], [])
    assert empty.n == 0 and math.isnan(empty.survival_at(1.0)[0])
    none = kaplan_meier([3.0, 4.0], [False, False])  # no event: S = 1 up to the last observation
    assert none.survival_at(4.0) == (1.0, 1.0, 1.0) and math.isnan(none.survival_at(4.5)[0])
    step = kaplan_meier(T, E).step()
    assert step["x"].tolist() == [0, 1, 2, 5, 6] and step["survival"][0] == 1.0
    assert step["survival"][-1] == step["survival"][-2]
    for bad, match in [(([1, 2], [1]), "length"), (([-1.0], [1]), ">= 0"), (([math.nan], [1]), "finite")]:
        with pytest.raises(ValueError, match=match):
            kaplan_meier(*bad)
    with pytest.raises(ValueError, match="method"):
        kaplan_meier(T, E, method="plain")
    with pytest.raises(ValueError, match="confidence"):
        kaplan_meier(T, E, confidence=1.0)


def test_rows_to_times_and_curves():
    rows = [dict(planner="p", predictor="a", success=True, time_to_merge=0.1 * 83, duration=10.3),
            dict(planner="p", predictor="a", success=False, time_to_merge=None, duration=25.0),
            dict(planner="p", predictor="a", success=False, time_to_merge=None, duration=4.2, collision=True),
            dict(planner="p", predictor="b", success=True, time_to_merge=None, duration=9.0),  # no time: left out
            dict(planner="p", predictor="b", success=True, time_to_merge=8.3, duration=10.3)]
    t, e = survival.success_times(rows[:3], "time_to_merge")
    assert t.tolist() == [8.3, 25.0, 4.2] and e.tolist() == [True, False, False]  # 0.1 * 83 rounded to 8.3
    curves = survival.curves(rows, "time_to_merge", label_of=lambda r: f"{r['planner']}/{r['predictor']}")
    assert list(curves) == ["p/a", "p/b"] and curves["p/b"].n == 1
    # the collision at 4.2 s is censored: S(10) = 1 - 1/2, not 1 - 1/3
    assert curves["p/a"].success_at(10.0)[0] == pytest.approx(0.5)
    cell = survival.success_by(curves["p/a"], 10.0)
    assert (cell.n, cell.events, cell.at) == (3, 1, 10.0)


def test_cells_at_0_and_100_percent_get_a_wilson_interval():
    from torchprobe.evaluation.stats import wilson_interval

    # three merges and a collision at 2 s (censored): S(10) = 0, Greenwood's band has no width
    km = kaplan_meier([5.0, 6.0, 7.0, 2.0], [1, 1, 1, 0])
    assert km.success_at(10.0) == (1.0, 1.0, 1.0)
    cell = survival.success_by(km, 10.0)
    assert (cell.rate, cell.interval, cell.events) == (1.0, "wilson", 3)
    assert (cell.lo, cell.hi) == wilson_interval(3, 3)  # the collided episode's outcome at 10 s is unknown
    # before any event: 0 %, Wilson over the episodes not censored before t (censored at t itself: known)
    cell = survival.success_by(km, 2.0)
    assert (cell.rate, cell.interval, (cell.lo, cell.hi)) == (0.0, "wilson", wilson_interval(0, 4))
    cell = survival.success_by(km, 3.0)
    assert (cell.rate, (cell.lo, cell.hi)) == (0.0, wilson_interval(0, 3))
    # otherwise Greenwood's band
    cell = survival.success_by(kaplan_meier(T, E), 3.0)
    assert cell.interval == "greenwood" and (cell.lo, cell.hi) == kaplan_meier(T, E).success_at(3.0)[1:]


def test_success_curve_figure(tmp_path):
    pytest.importorskip("matplotlib")
    from torchprobe.report import figures

    curves = {"probing/glk_speed": kaplan_meier(T, E), "probing/constant_velocity": kaplan_meier([3, 4, 8], [1, 1, 0])}
    fig = figures.success_curve(curves, marks=survival.SUCCESS_BY_S)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["probing/glk_speed (n=7)", "probing/constant_velocity (n=3)"]
    x, y = ax.lines[0].get_data()  # the first step curve: 1 - S from 0 to the last observation
    assert list(x) == [0, 1, 2, 5, 6] and y[0] == 0.0 and y[-1] == pytest.approx(1 - 2 / 7)
    assert len(ax.collections) == 2  # one band per arm
    path = figures.save(fig, tmp_path / "success_curve.png")
    assert path.stat().st_size > 1000
    # a plain mapping works too
    figures.success_curve({"x": kaplan_meier(T, E).step()})
    with pytest.raises(ValueError, match="at least one"):
        figures.success_curve({})
