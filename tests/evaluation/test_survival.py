"""torchprobe.evaluation.survival: the Kaplan–Meier estimator against a hand-computed
example with censoring, the empirical CDF (no censoring) and scipy.stats.ecdf
(an independent implementation, Greenwood's variance included); the cumulative
incidence with collisions competing against a hand-computed example, its two
closed-form special cases (no collisions: 1 - KM with Greenwood's variance; no
censoring: the empirical share with the binomial variance) and the coverage of
its band by simulation; result rows to (time, outcome); the success-curve figure."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats as st

from torchprobe.evaluation import survival
from torchprobe.evaluation.survival import COLLISION, CENSORED, SUCCESS, cumulative_incidence, kaplan_meier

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


# --------------------------------------------------------------------------- competing risks

# successes at 1, 2, 2, 5; collisions at 2, 4; time-outs at 3, 6 (n = 8)
CT = [1, 2, 2, 5, 2, 4, 3, 6]
CO = [SUCCESS] * 4 + [COLLISION] * 2 + [CENSORED] * 2


def test_cumulative_incidence_by_hand():
    ci = cumulative_incidence(CT, CO)
    # event times 1, 2, 4, 5: at risk 8, 7, 3 (the time-out at 3 has left), 2; events 1, 3, 1, 1;
    # successes 1, 2, 0, 1
    assert ci.times.tolist() == [1, 2, 4, 5]
    assert (ci.at_risk.tolist(), ci.events.tolist(), ci.successes.tolist()) == ([8, 7, 3, 2], [1, 3, 1, 1],
                                                                                  [1, 2, 0, 1])
    S = [7 / 8, 7 / 8 * 4 / 7, 7 / 8 * 4 / 7 * 2 / 3, 7 / 8 * 4 / 7 * 2 / 3 * 1 / 2]
    F = [1 / 8, 1 / 8 + 7 / 8 * 2 / 7, 1 / 8 + 7 / 8 * 2 / 7, 1 / 8 + 7 / 8 * 2 / 7 + S[2] * 1 / 2]
    np.testing.assert_allclose(ci.survival, S, atol=1e-15)
    np.testing.assert_allclose(ci.incidence, F, atol=1e-15)
    # the delta-method variance at t = 2, term by term (j = 1, 2; S(t_j-) = 1, 7/8)
    v2 = ((F[1] - F[0]) ** 2 * 1 / (8 * 7) + 0.0
          + 1 ** 2 * 1 * 7 / 8 ** 3 + (7 / 8) ** 2 * 2 * 5 / 7 ** 3
          - 2 * (F[1] - F[0]) * 1 * 1 / 8 ** 2 - 0.0)
    assert ci.stderr[1] == pytest.approx(math.sqrt(v2), rel=1e-12)
    # success by t: a step, 0 before the first success, constant across the collision at 4
    assert ci.success_at(0.5) == (0.0, 0.0, 0.0) and ci.success_at(4.5)[0] == pytest.approx(F[2])
    assert ci.events_by(4.0) == 3 and not ci.defined_at(6.5) and not ci.complete
    # log-log band at t = 2, by hand
    a = Z * ci.stderr[1] / (F[1] * abs(math.log(F[1])))
    assert ci.success_at(2.0)[1:] == pytest.approx((F[1] ** math.exp(a), F[1] ** math.exp(-a)), abs=1e-12)
    assert F[3] == pytest.approx(13 / 24)
    # 1 - KM with the collisions censored counts them as episodes that might still succeed: higher
    km = kaplan_meier(CT, [o == SUCCESS for o in CO])
    assert km.success_at(5.0)[0] == pytest.approx(1 - 7 / 8 * 5 / 7 * 1 / 2) and km.success_at(5.0)[0] > F[3]


def test_without_collisions_it_is_one_minus_kaplan_meier():
    rng = np.random.default_rng(4)
    t = np.round(rng.gamma(3.0, 3.0, size=70), 1)
    o = np.where(rng.random(70) < 0.3, CENSORED, SUCCESS)
    ci, km = cumulative_incidence(t, o), kaplan_meier(t, o == SUCCESS)
    np.testing.assert_allclose(ci.incidence, 1.0 - km.survival, atol=1e-14)
    ok = np.isfinite(km.greenwood)
    np.testing.assert_allclose(ci.stderr[ok] ** 2, km.survival[ok] ** 2 * km.greenwood[ok], rtol=1e-9, atol=1e-16)


def test_without_censoring_it_is_the_empirical_share_with_binomial_variance():
    rng = np.random.default_rng(5)
    t = np.round(rng.gamma(3.0, 3.0, size=90), 1)
    o = rng.choice([SUCCESS, COLLISION], size=90, p=[0.7, 0.3])
    ci = cumulative_incidence(t, o)
    emp = np.array([np.mean((t <= x) & (o == SUCCESS)) for x in ci.times])
    np.testing.assert_allclose(ci.incidence, emp, atol=1e-14)
    np.testing.assert_allclose(ci.stderr ** 2, emp * (1 - emp) / 90, atol=1e-15)
    assert ci.complete and ci.defined_at(1e3) and ci.success_at(1e3)[0] == pytest.approx(np.mean(o == SUCCESS))


@pytest.mark.parametrize("seed", range(5))
def test_the_two_incidences_add_up_to_one_minus_overall_kaplan_meier(seed):
    """F_success(t) + F_collision(t) = 1 - S(t), S the Kaplan–Meier estimate of "no
    event of either kind yet" (an identity of the Aalen–Johansen estimator); F is
    non-decreasing and within its band."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 60))
    t = np.round(rng.uniform(0, 20, n), 1)
    o = rng.choice([CENSORED, SUCCESS, COLLISION], size=n)
    if not (o != CENSORED).any():
        o[0] = SUCCESS
    f1 = cumulative_incidence(t, o)
    f2 = cumulative_incidence(t, np.where(o == SUCCESS, COLLISION, np.where(o == COLLISION, SUCCESS, o)))
    km = kaplan_meier(t, o != CENSORED)
    for x in np.unique(np.concatenate([t, [0.0, 25.0]])):
        if km.defined_at(x):
            assert f1.success_at(x)[0] + f2.success_at(x)[0] == pytest.approx(1 - km.survival_at(x)[0], abs=1e-12)
    assert np.all(np.diff(f1.incidence) >= -1e-15) and np.all((f1.lower <= f1.incidence + 1e-15)
                                                              & (f1.incidence <= f1.upper + 1e-15))


def test_band_covers_the_true_incidence():
    """Exponential success (rate 1) and collision (rate 0.5) times, uniform censoring:
    the true F(t) = (2/3)(1 - e^{-1.5 t}). 400 samples of 80: the 95 % log-log band
    covers F(1) in 93-97.5 % of them (binomial sd 1.1 %)."""
    rng = np.random.default_rng(11)
    truth = 2 / 3 * (1 - math.exp(-1.5))
    hits = 0
    for _ in range(400):
        s, c, cens = rng.exponential(1.0, 80), rng.exponential(2.0, 80), rng.uniform(0.5, 4.0, 80)
        t = np.minimum(np.minimum(s, c), cens)
        o = np.where(t == cens, CENSORED, np.where(s < c, SUCCESS, COLLISION))
        _, lo, hi = cumulative_incidence(t, o).success_at(1.0)
        hits += lo <= truth <= hi
    assert 0.93 <= hits / 400 <= 0.975


def test_cumulative_incidence_errors():
    with pytest.raises(ValueError, match="differ in length"):
        cumulative_incidence([1.0, 2.0], [1])
    with pytest.raises(ValueError, match="outcomes must be >= 0"):
        cumulative_incidence([1.0], [-1])
    with pytest.raises(ValueError, match="finite"):
        cumulative_incidence([float("nan")], [1])
    empty = cumulative_incidence([], [])
    assert empty.n == 0 and all(math.isnan(v) for v in empty.success_at(1.0))


def test_rows_to_times_and_curves():
    rows = [dict(planner="p", predictor="a", success=True, time_to_merge=0.1 * 83, duration=10.3),
            dict(planner="p", predictor="a", success=False, time_to_merge=None, duration=25.0),
            dict(planner="p", predictor="a", success=False, time_to_merge=None, duration=4.2, collision=True),
            dict(planner="p", predictor="b", success=True, time_to_merge=None, duration=9.0),  # no time: left out
            dict(planner="p", predictor="b", success=True, time_to_merge=8.3, duration=10.3)]
    t, o = survival.outcome_times(rows[:3], "time_to_merge")
    assert t.tolist() == [8.3, 25.0, 4.2] and o.tolist() == [SUCCESS, CENSORED, COLLISION]  # 8.3: rounded
    curves = survival.curves(rows, "time_to_merge", label_of=lambda r: f"{r['planner']}/{r['predictor']}")
    assert list(curves) == ["p/a", "p/b"] and curves["p/b"].n == 1
    # the collision at 4.2 s is a failure for good: F(10) = 1/3 (1 - KM censoring it would say 1/2)
    assert curves["p/a"].success_at(10.0)[0] == pytest.approx(1 / 3)
    cell = survival.success_by(curves["p/a"], 10.0)
    assert (cell.n, cell.events, cell.at) == (3, 1, 10.0)


def test_cells_at_0_and_100_percent_get_a_wilson_interval():
    from torchprobe.evaluation.stats import wilson_interval

    # three merges and a time-out at 2 s (censored): F(10) = 1, the band has no width
    ci = cumulative_incidence([5.0, 6.0, 7.0, 2.0], [SUCCESS] * 3 + [CENSORED])
    assert ci.success_at(10.0)[0] == pytest.approx(1.0)
    cell = survival.success_by(ci, 10.0)
    assert (cell.interval, cell.events) == ("wilson", 3)
    assert (cell.lo, cell.hi) == wilson_interval(3, 3)  # the timed-out episode's outcome at 10 s is unknown
    # before any event: 0 %, Wilson over the episodes not censored before t (censored at t itself: known)
    cell = survival.success_by(ci, 2.0)
    assert (cell.rate, cell.interval, (cell.lo, cell.hi)) == (0.0, "wilson", wilson_interval(0, 4))
    cell = survival.success_by(ci, 3.0)
    assert (cell.rate, (cell.lo, cell.hi)) == (0.0, wilson_interval(0, 3))
    # otherwise the estimate's band
    est = cumulative_incidence(CT, CO)
    cell = survival.success_by(est, 3.0)
    assert cell.interval == "delta" and (cell.lo, cell.hi) == est.success_at(3.0)[1:]


def test_success_curve_figure(tmp_path):
    pytest.importorskip("matplotlib")
    from torchprobe.report import figures

    curves = {"probing/glk_speed": cumulative_incidence(CT, CO),
              "probing/constant_velocity": cumulative_incidence([3, 4, 8], [SUCCESS, COLLISION, SUCCESS])}
    fig = figures.success_curve(curves, marks=survival.SUCCESS_BY_S)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["probing/glk_speed (n=8)", "probing/constant_velocity (n=3)"]
    x, y = ax.lines[0].get_data()  # the first step curve: F from 0 to the last observation
    assert list(x) == [0, 1, 2, 4, 5, 6] and y[0] == 0.0
    assert y[-1] == pytest.approx(cumulative_incidence(CT, CO).incidence[-1])
    x2, y2 = [line for line in ax.lines if line.get_linestyle() == "-"][1].get_data()
    assert x2[-1] == 8 and y2[-1] == pytest.approx(2 / 3)  # complete: every episode had an event
    assert len(ax.collections) == 2  # one band per arm
    path = figures.save(fig, tmp_path / "success_curve.png")
    assert path.stat().st_size > 1000
    # a plain mapping works too, and a Kaplan–Meier estimate (drawn as 1 - S)
    figures.success_curve({"x": cumulative_incidence(CT, CO).step()})
    x, y = figures.success_curve({"km": kaplan_meier(T, E)}).axes[0].lines[0].get_data()
    assert list(x) == [0, 1, 2, 5, 6] and y[-1] == pytest.approx(1 - 2 / 7)
    with pytest.raises(ValueError, match="at least one"):
        figures.success_curve({})
