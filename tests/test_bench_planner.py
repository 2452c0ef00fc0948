"""The planner benchmark (torchprobe.bench.planner_bench) in --quick mode with tiny
settings: the structure of its output, not its numbers (it is not a timed test)."""
from __future__ import annotations

import importlib.util
import json
import math

import pytest

from torchprobe.bench import planner_bench
from torchprobe.cli import build_parser
from torchprobe.config import PlannerConfig

HAVE_CASADI = importlib.util.find_spec("casadi") is not None


def _finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "results.json"
    argv = ["--quick", "--quiet", "--batch-sizes", "1,4", "--agents", "3", "--particles", "20", "--repeats", "3",
            "--latency-repeats", "3", "--row-seconds", "1", "--throughput-guesses", "warm,coast", "--out", str(out)]
    argv += ["--ipopt-scenes", "2", "--ipopt-iterations", "30"] if HAVE_CASADI else ["--no-ipopt"]
    args = build_parser().parse_args(["bench", *argv])  # through the `torchprobe bench` subcommand
    return args, out


def test_quick_benchmark_output(bench, capsys):
    args, out = bench
    assert args.func(args) == 0
    text = capsys.readouterr().out
    for heading in ("## torchprobe planner benchmark", "### Latency", "### Throughput", "### No-probing planner",
                    "### Targets", "load average", "torch threads"):
        assert heading in text
    r = json.loads(out.read_text())

    h = r["header"]
    for key in ("date", "cpu_model", "cpu_count", "torch_threads", "torch_version", "python_version", "loadavg_start",
                "loadavg_end"):
        assert key in h
    assert h["cpu_count"] >= 1 and h["torch_threads"] >= 1

    lat = r["latency"]
    assert lat["repeats"] == 3 and (lat["N"], lat["K"], lat["M"], lat["T"]) == (3, 3, 100, 25)
    for key in ("median_ms", "p99_ms", "mean_ms", "min_ms", "max_ms"):
        assert _finite_positive(lat[key]), key
    assert lat["min_ms"] <= lat["median_ms"] <= lat["p99_ms"] <= lat["max_ms"]

    rows = r["throughput"]
    assert [(x["N"], x["M"], x["B"]) for x in rows] == [(3, 20, 1), (3, 20, 4)]
    # the throughput rows take --throughput-guesses, the latency rows the planner's four
    assert r["settings"]["throughput_guesses"] == ["warm", "coast"] and len(lat["guesses"]) == 4
    assert all(x["rows_per_scene"] == 2 for x in rows) and "throughput rows: guesses warm,coast" in text
    for x in rows:
        assert "error" not in x, x.get("error")
        for key in ("plan_s", "scene_plans_per_s", "peak_rss_mib", "predicted_plan_s", "probe_1it_s", "wall_s"):
            assert _finite_positive(x[key]), key
        assert math.isfinite(x["delta_rss_mib"])
        assert x["measured"] and 1 <= x["repeats"] <= 3 and len(x["times_s"]) == x["repeats"]
        assert x["scene_plans_per_s"] == pytest.approx(x["B"] / x["plan_s"])

    ip = r["ipopt"]
    if HAVE_CASADI:
        assert ip["scenes"] == 2 and len(ip["by_beta"]) == 2  # the default β and Table I's 0.02
        for e in ip["by_beta"]:
            assert _finite_positive(e["ipopt_solve_ms_median"])
            assert len(e["ipopt_objective"]) == 2 and all(math.isfinite(j) for j in e["ipopt_objective"])
            (b,) = e["budgets"]
            assert b["iterations"] == 30 and b["default"]
            assert _finite_positive(b["plan_ms_median"])
            assert len(b["gaps"]) == 2 and all(math.isfinite(g) for g in b["gaps"])
            assert b["gap_min"] <= b["gap_median"] <= b["gap_max"]
            # Adam cannot be far below a converged IPOPT optimum, nor far above it at 30 iterations
            assert -0.05 < b["gap_min"] and b["gap_max"] < 0.5
        assert "| 0.02 | 30 (default) |" in text
    else:
        assert "skipped" in ip

    sf = r["safety"]
    assert [x["B"] for x in sf["rows"]] == [1, 16] and "### Safety layer" in text
    for x in sf["rows"]:
        assert _finite_positive(x["on_ms"]) and _finite_positive(x["off_ms"])
        assert x["ratio"] == pytest.approx(x["on_ms"] / x["off_ms"])

    bk = r["backends"]
    assert [x["B"] for x in bk["rows"]] == [1, 16] and bk["native_solve"] and "### Backends" in text
    for x in bk["rows"]:
        assert _finite_positive(x["native_ms"]) and _finite_positive(x["torch_ms"])
        assert x["ratio"] == pytest.approx(x["native_ms"] / x["torch_ms"])

    names = [t["target"] for t in r["targets"]]
    assert len(names) == 6 + len(sf["rows"])
    assert r["targets"][0]["value"] == pytest.approx(lat["median_ms"])
    vs_ipopt = next(t for t in r["targets"] if "x one IPOPT solve of the no-probing" in t["target"])
    if HAVE_CASADI:  # the latency over IPOPT's median solve, both from this run
        assert vs_ipopt["value"] == pytest.approx(lat["median_ms"] / ip["by_beta"][0]["ipopt_solve_ms_median"])
    else:
        assert vs_ipopt["value"] is None and vs_ipopt["met"] is None
    assert _finite_positive(r["total_s"])


def test_unknown_throughput_guess_is_rejected_before_any_row():
    from torchprobe.config import ConfigError

    with pytest.raises(ConfigError, match="unknown guess 'wram'"):
        planner_bench.run_benchmark(quick=True, batch_sizes=[1], agents=[3], particles=[20], latency_repeats=1,
                                    ipopt=False, throughput_guesses=["warm", "wram"])


def test_unknown_ipopt_guess_is_rejected_before_any_row():
    from torchprobe.config import ConfigError

    with pytest.raises(ConfigError, match="unknown guess 'refrence'"):
        planner_bench.run_benchmark(quick=True, batch_sizes=[1], agents=[3], particles=[20], latency_repeats=1,
                                    ipopt_guesses=["refrence", "coast"])


def test_ipopt_comparison_starts_adam_from_the_guesses_given():
    pytest.importorskip("casadi")
    out = planner_bench.compare_ipopt(2, budgets=[3], betas=[1.0], guesses=["reference", "coast"])
    assert out["guesses"] == ["reference", "coast"]
    default = planner_bench.compare_ipopt(2, budgets=[3], betas=[1.0])
    assert default["guesses"] == list(PlannerConfig().guesses)
    # another start, other plans: the gaps differ (3 iterations leave them far from IPOPT's optimum)
    assert out["by_beta"][0]["budgets"][0]["gaps"] != default["by_beta"][0]["budgets"][0]["gaps"]
    # the gap target names a start other than the default planner's
    assert "guesses reference,coast" in planner_bench._gap_target(out)
    assert "guesses" not in planner_bench._gap_target(default)


def test_parsers_reject_bad_lists():
    p = planner_bench.build_parser()
    with pytest.raises(SystemExit):
        p.parse_args(["--batch-sizes", "1,x"])
    with pytest.raises(SystemExit):
        p.parse_args(["--agents", "0"])
    assert p.parse_args(["--batch-sizes", "1, 16,64"]).batch_sizes == [1, 16, 64]


def test_percentile_matches_linear_interpolation():
    xs = [5.0, 1.0, 3.0, 2.0, 4.0]
    assert planner_bench._percentile(xs, 50) == 3.0
    assert planner_bench._percentile(xs, 99) == pytest.approx(4.96)
    assert planner_bench._percentile(xs, 0) == 1.0
