"""torchprobe.evaluation.table on hand-built episode rows: exact rates, intervals
and paired tests against direct stats/scipy calls, and the renderings."""
from __future__ import annotations

import csv
import io
import json

import pytest
from scipy import stats as st

from torchprobe.evaluation import stats
from torchprobe.evaluation.table import INTERSECTION_METRICS, LANE_CHANGE_METRICS, Metric, summarize

SEEDS = 20
# successes per planner: seeds < k succeed (so pairs are nested and hand-countable)
SUCCESSES = {"probing": 19, "no_probing": 15, "cc_mpc": 12}
R = 2000  # bootstrap resamples: enough for the tests, fast on shared cores


def _row(planner: str, seed: int) -> dict:
    ok = seed < SUCCESSES[planner]
    off = {"probing": 0.0, "no_probing": 0.3, "cc_mpc": 0.7}[planner]
    return {
        "scene": "MC", "seed": seed, "planner": planner, "predictor": "gt",
        "success": ok, "collision": (not ok) and seed % 2 == 0,
        # NaN stored as None, as EpisodeResult.to_dict writes it
        # paired differences grow with the seed: distinct, so scipy's wilcoxon is
        # exact and fast (ties are covered in test_stats)
        "time_to_merge": (5.0 + 0.1 * seed + off * (1 + 0.01 * seed * seed)) if ok else None,
        "gap_ahead": (8.0 + 0.05 * seed * seed - off * (1 + 0.02 * seed)) if ok else None,
        "gap_behind": (6.0 + (seed % 5) - off) if ok else None,
        "mean_speed": 7.0 + 0.01 * seed + 0.1 * off * (seed % 3),
        "mean_jerk": 0.4 + 0.02 * seed + 0.2 * off * (1 + 0.03 * seed),
        "mean_angular_jerk": 0.05 + 0.001 * seed,
        "min_gap": 1.5 + 0.1 * seed - off * (1 + 0.01 * seed * seed),
        # never closing in (inf) is written as None, like NaN: every fourth seed
        "min_ttc": (2.0 + 0.2 * seed - off * (1 + 0.03 * seed)) if seed % 4 else None,
        "safety_interventions": seed % 3 + int(10 * off),
        "fallbacks": 0, "planner_ms": 12.0, "agent_phi": [[0.1, 0.2, 0.3]],
    }


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    # shuffled planner order on purpose: columns must not follow row order
    return [_row(p, s) for s in range(SEEDS) for p in ("probing", "cc_mpc", "no_probing")]


@pytest.fixture(scope="module")
def table(rows):
    return summarize(rows, LANE_CHANGE_METRICS, resamples=R)


def _by(rows, planner, key):
    return [r[key] for r in sorted((r for r in rows if r["planner"] == planner), key=lambda r: r["seed"])]


def test_columns_rates_and_wilson(table):
    assert table.planners == ("cc_mpc", "no_probing", "probing")
    for p, k in SUCCESSES.items():
        s = table.cells[(p, "success")]
        assert (s.n, s.successes, s.rate) == (SEEDS, k, k / SEEDS)
        ci = st.binomtest(k, SEEDS).proportion_ci(method="wilson")
        assert (s.lo, s.hi) == stats.wilson_interval(k, SEEDS)
        assert s.lo == pytest.approx(ci.low) and s.hi == pytest.approx(ci.high)
        c = table.cells[(p, "collision")]
        assert c.successes == sum(1 for seed in range(k, SEEDS) if seed % 2 == 0)
    assert table.n_episodes == {"cc_mpc": 20, "no_probing": 20, "probing": 20}


def test_means_skip_none(table, rows):
    for p, k in SUCCESSES.items():
        s = table.cells[(p, "time_to_merge")]
        vals = [v for v in _by(rows, p, "time_to_merge") if v is not None]
        assert s.n == k == len(vals)
        assert s.mean == pytest.approx(sum(vals) / k)
        assert (s.mean, s.lo, s.hi) == stats.mean_interval(vals, resamples=R)
        assert table.cells[(p, "mean_speed")].n == SEEDS


def test_paired_tests_match_scipy(table, rows):
    for b in ("cc_mpc", "no_probing"):
        t = table.paired[(b, "success")]
        # nested successes: probing-only pairs are seeds k_b..18, never the other way
        a_only = SUCCESSES["probing"] - SUCCESSES[b]
        assert (t.a_only, t.b_only, t.n_pairs) == (a_only, 0, SEEDS)
        assert t.p == pytest.approx(st.binomtest(a_only, a_only, 0.5).pvalue)
        for key in ("time_to_merge", "gap_ahead", "mean_jerk", "min_gap", "min_ttc"):
            xa, xb = _by(rows, "probing", key), _by(rows, b, key)
            d = [x - y for x, y in zip(xa, xb) if x is not None and y is not None]
            t = table.paired[(b, key)]
            assert t.test == "wilcoxon" and t.n_pairs == len(d)
            assert t.p == pytest.approx(st.wilcoxon(d).pvalue, rel=1e-12)
            assert t.difference == pytest.approx(sum(d) / len(d))
    assert ("probing", "success") not in table.paired
    assert table.unmatched == {"cc_mpc": (0, 0), "no_probing": (0, 0)}


def test_safety_rows(table, rows):
    keys = [m.key for m in LANE_CHANGE_METRICS if not m.optional]  # optional: the estimator's, after these
    assert keys[-3:] == ["min_gap", "min_ttc", "safety_interventions"]
    assert [m.key for m in INTERSECTION_METRICS][-3:] == keys[-3:]
    for p in SUCCESSES:
        for key in keys[-3:]:
            vals = [v for v in _by(rows, p, key) if v is not None]
            s = table.cells[(p, key)]
            assert s.n == len(vals) == (15 if key == "min_ttc" else SEEDS)  # min_ttc: seeds 0, 4, ... left out
            assert (s.mean, s.lo, s.hi) == stats.mean_interval(vals, resamples=R)
    assert table.cells[("cc_mpc", "safety_interventions")].mean == pytest.approx(7 + 19 / 20)
    md = table.to_markdown()
    for title in ("| Min gap (m) ↑ |", "| Min TTC (s) ↑ |", "| Safety interventions / episode ↓ |"):
        assert md.count(title) == 2, title  # the main table and the paired tests
    t = table.paired[("cc_mpc", "safety_interventions")]
    assert t.test == "wilcoxon" and t.n_pairs == SEEDS and t.difference == pytest.approx(-7.0)
    assert "min TTC: episodes that closed in on an agent" in md


def test_markdown_content_and_determinism(table, rows):
    md = table.to_markdown()
    for p in table.planners:
        assert p in md
    for m in LANE_CHANGE_METRICS:
        assert (m.label in md) is (not m.optional)  # these rows have no estimator metrics
    lo, hi = stats.wilson_interval(19, 20)
    assert f"| 95.0 % [{100 * lo:.1f}, {100 * hi:.1f}] |" in md
    assert "95.0 % [76.4, 99.1]" in md
    t = table.cells[("probing", "time_to_merge")]
    assert f"{t.mean:.2f} [{t.lo:.2f}, {t.hi:.2f}]" in md
    assert "vs cc_mpc" in md and "vs no_probing" in md
    assert "McNemar" in md and "Wilcoxon" in md and "Wilson" in md and "bootstrap" in md
    assert "probing 20" in md  # n per planner in the footnote
    assert "(7:0)" in md  # probing-only : cc_mpc-only successes
    assert summarize(rows, resamples=R).to_markdown() == md


def test_csv_round_trip(table):
    parsed = list(csv.DictReader(io.StringIO(table.to_csv())))
    recs = table.records()
    shown = [m for m in LANE_CHANGE_METRICS if not m.optional]  # no estimator metrics in these rows
    paired_metrics = [m for m in shown if m.kind != "survival"]  # success by t: no paired test
    assert len(parsed) == len(recs) == 3 * len(shown) + 2 * len(paired_metrics)
    for got, want in zip(parsed, recs):
        for k, v in want.items():
            if v is None:
                assert got[k] == ""
            elif isinstance(v, float):
                assert float(got[k]) == v  # repr: exact
            else:
                assert got[k] == str(v)
    summ = [r for r in parsed if r["row"] == "summary"]
    assert {r["planner"] for r in summ} == set(table.planners)
    paired = [r for r in parsed if r["row"] == "paired"]
    assert {(r["planner"], r["baseline"]) for r in paired} == {("probing", "cc_mpc"), ("probing", "no_probing")}


def test_to_dict_is_json(table):
    d = json.loads(json.dumps(table.to_dict(), allow_nan=False))
    assert d["planners"] == list(table.planners) and d["reference"] == "probing"
    assert len(d["records"]) == len(table.records())


def test_single_planner_has_no_paired_section(rows):
    t = summarize([r for r in rows if r["planner"] == "cc_mpc"], resamples=R)
    assert t.planners == ("cc_mpc",) and not t.paired and t.reference is None
    md = t.to_markdown()
    assert "Paired" not in md and "McNemar" not in md
    assert all(r["row"] == "summary" for r in t.records())


def test_missing_key_is_dash_and_intersection_preset(rows):
    t = summarize(rows, INTERSECTION_METRICS, resamples=R)
    for p in t.planners:
        assert t.cells[(p, "time_to_cross")].n == 0
        assert t.cell_text(p, INTERSECTION_METRICS[2]) == "–"
    assert "| Time to cross (s) ↓ | – | – | – |" in t.to_markdown()
    assert t.paired[("cc_mpc", "time_to_cross")].n_pairs == 0


def test_planner_order_selection_and_unknown(rows):
    extra = [dict(r, planner="random") for r in rows if r["planner"] == "cc_mpc"]
    t = summarize(extra + rows, resamples=R)
    assert t.planners == ("cc_mpc", "no_probing", "probing", "random")
    t = summarize(rows, planners=["probing", "cc_mpc"], resamples=R)
    assert t.planners == ("probing", "cc_mpc") and t.baselines == ("cc_mpc",)
    with pytest.raises(ValueError, match="nonexistent") as e:
        summarize(rows, planners=["probing", "nonexistent"])
    assert "cc_mpc" in str(e.value)


def test_unmatched_episodes_are_counted_and_ignored(rows):
    # cc_mpc lacks seeds 0-4 and has an extra seed 99
    sub = [r for r in rows if not (r["planner"] == "cc_mpc" and r["seed"] < 5)]
    sub.append(dict(_row("cc_mpc", 19), seed=99))
    t = summarize(sub, resamples=R)
    assert t.unmatched["cc_mpc"] == (5, 1) and t.unmatched["no_probing"] == (0, 0)
    assert t.n_episodes["cc_mpc"] == 16
    s = t.paired[("cc_mpc", "success")]
    assert s.n_pairs == 15 and (s.a_only, s.b_only) == (7, 0)
    assert "cc_mpc 5/1" in t.to_markdown()


def test_duplicate_episode_and_bad_metric(rows):
    with pytest.raises(ValueError, match="more than one row"):
        summarize(rows + [_row("probing", 3)], resamples=R)
    with pytest.raises(ValueError, match="'success' of planner 'cc_mpc'"):
        summarize([dict(r, success=0.5) if r["planner"] == "cc_mpc" else r for r in rows], resamples=R)
    with pytest.raises(ValueError, match="kind"):
        Metric("x", "X", kind="median")


def test_t_method(rows):
    t = summarize(rows, method="t")
    vals = [v for v in _by(rows, "cc_mpc", "gap_behind") if v is not None]
    s = t.cells[("cc_mpc", "gap_behind")]
    assert (s.mean, s.lo, s.hi) == stats.mean_interval(vals, method="t")
    assert "Student t" in t.to_markdown()


# --------------------------------------------------------------------------- success by t (Kaplan–Meier)


def _timed(planner, seed, success, t, duration, collision=False):
    return {"scene": "MC", "seed": seed, "planner": planner, "predictor": "gt", "success": success,
            "collision": collision, "time_to_merge": t if success else None, "duration": duration}


def test_success_by_rows_are_cumulative_incidences():
    from torchprobe.evaluation import survival

    # a: merges at 8, 12, 12 and 18 s; one collision at 9 s (a competing event); one time-out at 25 s
    a = [_timed("a", 0, True, 8.0, 10.0), _timed("a", 1, True, 12.0, 14.0), _timed("a", 2, True, 12.0, 14.0),
         _timed("a", 3, True, 18.0, 20.0), _timed("a", 4, False, None, 9.0, collision=True),
         _timed("a", 5, False, None, 25.0)]
    # b: stopped at 12 s (max_steps) without merging, except one merge at 5 s
    b = [_timed("b", s, s == 0, 5.0, 12.0) for s in range(6)]
    t = summarize(a + b, LANE_CHANGE_METRICS, reference="a", resamples=R)
    by = {m.at: m for m in LANE_CHANGE_METRICS if m.kind == "survival"}
    assert sorted(by) == [10.0, 15.0, 20.0, 25.0] and all(m.event_time == "time_to_merge" for m in by.values())
    # nothing censored before 25 s: F(t) is the share of the 6 that merged by t (the collision counts as a failure)
    est = survival.cumulative_incidence([8, 12, 12, 18, 9, 25], [1, 1, 1, 1, 2, 0])
    for at, f_at, events in [(10.0, 1 / 6, 1), (15.0, 3 / 6, 3), (20.0, 4 / 6, 4), (25.0, 4 / 6, 4)]:
        cell = t.cells[("a", by[at].key)]
        assert (cell.n, cell.events) == (6, events)
        assert cell.rate == pytest.approx(f_at, abs=1e-12)
        lo, hi = est.success_at(at)[1:]
        assert (cell.lo, cell.hi) == (lo, hi) and lo < cell.rate < hi
    # b: every episode ended by 12 s, one merged: S(10) = 5/6 is known, S(15) is not
    assert t.cells[("b", by[10.0].key)].rate == pytest.approx(1 / 6)
    assert t.cell_text("b", by[15.0]) == "–" and t.cells[("b", by[15.0].key)].n == 6
    md = t.to_markdown()
    assert "| Success by 15 s ↑ | 50.0 % [" in md and "Aalen–Johansen" in md
    paired_part = md.split("Paired tests")[1]
    assert "Success by" not in paired_part.split("\n\n")[1]  # no paired test of these rows
    assert ("b", by[10.0].key) not in t.paired
    rec = next(r for r in t.records() if r["planner"] == "b" and r["metric"] == by[15.0].key)
    assert rec["value"] is None and rec["n"] == 6
    json.dumps(t.to_dict(), allow_nan=False)
    # rows without a duration (older lines, hand-built rows) leave the non-successes out; no rows: "–"
    assert summarize([dict(r, duration=None) for r in a], resamples=R).cells[("a", by[10.0].key)].n == 4
    inter = summarize([dict(r, duration=None) for r in a], INTERSECTION_METRICS, resamples=R)
    assert INTERSECTION_METRICS[3].event_time == "time_to_cross"
    assert inter.cell_text("a", INTERSECTION_METRICS[3]) == "–"
    with pytest.raises(ValueError, match="event_time"):
        Metric("x", "X", kind="survival")


def test_estimator_rows_only_where_defined():
    rows = [_timed("a", s, True, 8.0, 10.0) for s in range(3)] + [_timed("b", s, True, 9.0, 11.0) for s in range(3)]
    keys = lambda t: [m.key for m in t.metrics]  # noqa: E731
    plain = summarize(rows, LANE_CHANGE_METRICS, reference="a", resamples=R)
    assert "classified" not in keys(plain) and "switch_delay" not in keys(plain)
    for i, r in enumerate(rows):
        r.update(classified=100.0 * (i % 2), brier=0.1 * i, log_loss=0.2, time_to_classify=1.0)
    t = summarize(rows, LANE_CHANGE_METRICS, reference="a", resamples=R)
    assert {"classified", "brier", "log_loss", "time_to_classify"} <= set(keys(t)) and "switch_delay" not in keys(t)
    assert t.cells[("a", "classified")].mean == pytest.approx(100 / 3)
    assert "| Types classified at merge (%) ↑ |" in t.to_markdown()
