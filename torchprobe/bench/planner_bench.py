"""Planner benchmark: latency, batched throughput, peak memory, and the objective gap
to CasADi + IPOPT on the no-probing problem.

Run it as ``torchprobe bench`` or ``python -m torchprobe.bench.planner_bench``
(``--quick`` for a smoke run of well under a minute). It is a script, not a timed
test: it prints a Markdown report (machine, thread count, load average first) and,
with ``--out``, writes the same numbers as JSON.

Sections:

* **latency**: one full replanning step, ``Planner(cfg).plan(...)`` with the default
  guesses and iteration budget, on ``random_scene(1, N=3, K=3, M=100, T=25)``, a
  different seed per repeat (scenes built before the clock starts), warm-up calls
  excluded; median and p99.
* **throughput**: scene-plans/s for every (N, M, B) in the grid, K = 3, T = 25, with
  the planner's guesses or ``--throughput-guesses``. Each
  row runs in a fresh subprocess so that its peak memory is its own: peak RSS is
  ``getrusage(RUSAGE_SELF).ru_maxrss`` of that child (tracemalloc does not see
  torch's allocations), and ΔRSS subtracts the child's RSS after imports and a
  small warm-up solve. A row first times a 1- and a k-iteration solve of its batch
  (no early stop; k such that the second takes about a tenth of
  ``--max-plan-seconds``) to predict a full solve, ``t(1) + (I - 1)(t(k) - t(1))/(k - 1)``;
  when that prediction is at most ``--max-plan-seconds`` the row times full solves (as
  many as fit in ``--row-seconds``, at least 1, at most ``--repeats``) and reports
  their median; otherwise it reports the prediction, marked "est." (its peak
  memory is still measured: the per-iteration working set does not depend on the
  iteration count).
* **compile** (``--compile``): in a fresh subprocess, the first compiled call
  (compile time included), steady-state latency, a new batch shape and a return
  to the first shape, with torch._dynamo's frame-compile and graph counters and
  inductor's FX-graph cache hits/misses per call, against the eager reference
  (latency and the largest control difference on the same scene).
* **IPOPT**: on the same float64 scenes, the no-probing planner
  (``PlannerConfig(name='no_probing')``) at several iteration budgets against
  :func:`~torchprobe.bench.ipopt.solve_no_probing_ipopt` started from zero controls,
  both plans scored by the same torch objective; relative gap
  ``(J_adam - J_ipopt) / |J_ipopt|`` (negative: Adam found a better local optimum
  than IPOPT), for the default β and Table I's β = 0.02. Needs casadi, the
  ``bench`` extra; skipped with a note otherwise.

Only the standard library is imported at module level (the CLI builds its parser from
:func:`add_arguments`); torch is imported by the functions that need it.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.util
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

#: Targets of the issue (N = 3, K = 3, M = 100, T = 25, probing on).
TARGET_LATENCY_MS = 5.0
TARGET_THROUGHPUT = 3000.0  # scene-plans/s at B = 1024 on 2 cores
TARGET_GAP = 0.01  # relative objective gap to IPOPT on the no-probing problem
TARGET_MEMORY_GIB = 8.0  # B = 1024, N = 7, M = 1000

NUM_MODES = 3
HORIZON = 25
LATENCY_AGENTS = 3
LATENCY_PARTICLES = 100
TABLE_I_BETA = 0.02

_WORKER_FLAG = "--worker"
_RESULT_MARK = "@@PLANNER_BENCH_RESULT@@ "

#: Settings of a full run and of ``--quick``; explicit flags override either.
#: The safety layer may cost at most this ratio of a replan without it (issue 15).
TARGET_SAFETY_RATIO = 1.15
#: The native solve's targets against IPOPT in the same run (issue 17): the one-scene probing
#: replan, and the per-scene time at B = 1024 with two guesses.
TARGET_LATENCY_IPOPT = 0.2
TARGET_THROUGHPUT_IPOPT = 0.02

DEFAULTS = {
    "full": dict(batch_sizes=[1, 16, 64, 256, 1024], agents=[3, 7], particles=[100, 1000], repeats=5,
                 latency_repeats=100, row_seconds=8.0, max_plan_seconds=30.0, ipopt_scenes=20,
                 ipopt_iterations=None, compile_repeats=20),
    "quick": dict(batch_sizes=[1, 16, 64], agents=[3], particles=[100], repeats=3, latency_repeats=20,
                  row_seconds=2.0, max_plan_seconds=5.0, ipopt_scenes=5, ipopt_iterations=None, compile_repeats=5),
}


# --------------------------------------------------------------------------- small helpers


def _percentile(xs: Sequence[float], q: float) -> float:
    """Linear-interpolation percentile (numpy's default), q in [0, 100]."""
    s = sorted(xs)
    if not s:
        return math.nan
    pos = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def _int_list(text: str) -> list[int]:
    try:
        out = [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    if not out or any(v <= 0 for v in out):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return out


def _float_list(text: str) -> list[float]:
    try:
        out = [float(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    if not out or any(not v > 0 for v in out):
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return out


def _str_list(text: str) -> list[str]:
    out = [t for t in text.replace(" ", "").split(",") if t]
    if not out:
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return out


def _maxrss_mib() -> float:
    """Peak resident set size of this process so far [MiB] (ru_maxrss is KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


def _current_rss_mib() -> float:
    """Current RSS [MiB] from /proc (falls back to the peak where /proc is missing)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return _maxrss_mib()


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _total_ram_gib() -> Optional[float]:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return float(line.split()[1]) / 1024.0**2
    except OSError:
        pass
    return None


def _loadavg() -> Optional[list[float]]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def _git_info() -> Optional[dict]:
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "torchprobe"],
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head or None, "modified": [ln[3:] for ln in dirty if ln.strip()]}


def _set_threads(threads: Optional[int]) -> None:
    import torch

    if threads:
        torch.set_num_threads(int(threads))


def _cpu_s() -> float:
    """User + system CPU time of this process so far [s], all threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _scene_args(sc):
    return sc.ego, sc.reference, sc.prediction, sc.belief, sc.agents


def _timed_plan(planner, sc, **kw) -> tuple[float, Any]:
    t0 = time.perf_counter()
    res = planner.plan(*_scene_args(sc), **kw)
    return time.perf_counter() - t0, res


def _planner_config(name: str, compile_: bool = False, **overrides):
    from ..config import PlannerConfig

    return dataclasses.replace(PlannerConfig(name=name, compile=compile_), **overrides)


def _native_isa() -> str:
    """Which build of the native kernels this machine runs: avx2 or baseline."""
    from ..native import isa_flags

    return "avx2" if isa_flags()[0] else "baseline"


def machine_info(threads: Optional[int] = None) -> dict:
    """Header facts: machine, cores, threads, versions, date, load average."""
    import torch

    _set_threads(threads)
    casadi_version = None
    if importlib.util.find_spec("casadi") is not None:
        try:
            import casadi

            casadi_version = casadi.__version__
        except Exception:  # pragma: no cover - a broken casadi install
            casadi_version = None
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "torch_version": torch.__version__,
        "native_isa": _native_isa(),
        "python_version": platform.python_version(),
        "casadi_version": casadi_version,
        "ram_gib": _total_ram_gib(),
        "loadavg_start": _loadavg(),
        "git": _git_info(),
    }


# --------------------------------------------------------------------------- latency


def measure_latency(planner_name: str = "probing", repeats: int = 100, warmup: int = 3, compile_: bool = False,
                    seed: int = 0) -> dict:
    """One full replanning step for one scene (N = 3, K = 3, M = 100, T = 25): median / p99 [ms].

    Every repeat plans a different scene (seed + i), built before timing; ``warmup``
    calls on other seeds run first and are excluded.
    """
    from ..planner import Planner
    from ..synthetic import random_scene

    cfg = _planner_config(planner_name, compile_)
    planner = Planner(cfg)
    kw = dict(num_agents=LATENCY_AGENTS, num_modes=NUM_MODES, horizon=HORIZON, num_particles=LATENCY_PARTICLES)
    warm_times = []
    for i in range(warmup):
        t, _ = _timed_plan(planner, random_scene(1, seed=seed + 100_000 + i, **kw))
        warm_times.append(t)
    scenes = [random_scene(1, seed=seed + i, **kw) for i in range(repeats)]
    times, iters, fell_back = [], [], 0
    cpu0 = _cpu_s()
    for sc in scenes:
        t, res = _timed_plan(planner, sc)
        times.append(t)
        iters.append(float(res.diagnostics.iterations.float().mean()))
        fell_back += int(res.diagnostics.fell_back.sum())
    cpu_per_wall = (_cpu_s() - cpu0) / max(sum(times), 1e-12)
    ms = [1e3 * t for t in times]
    return {
        "planner": planner_name, "compile": compile_, "N": LATENCY_AGENTS, "K": NUM_MODES, "M": LATENCY_PARTICLES,
        "T": HORIZON, "B": 1, "dtype": "float32", "iterations_budget": cfg.iterations, "guesses": list(cfg.guesses),
        "repeats": repeats, "warmup": warmup, "warmup_ms": [1e3 * t for t in warm_times],
        "median_ms": statistics.median(ms), "p99_ms": _percentile(ms, 99.0), "mean_ms": statistics.fmean(ms),
        "min_ms": min(ms), "max_ms": max(ms), "mean_iterations": statistics.fmean(iters), "fell_back": fell_back,
        "cpu_per_wall": cpu_per_wall,
    }


def _alternating(first, second, batch_sizes: Sequence[int], repeats: int, seed: int) -> list[dict]:
    """Median plan time of two planners on the same scenes, alternating call by call
    (so that load drifts hit both alike): per batch size a_ms, b_ms, their ratio
    (a / b) and the median of the per-pair ratios."""
    from ..synthetic import random_scene

    kw = dict(num_agents=LATENCY_AGENTS, num_modes=NUM_MODES, horizon=HORIZON, num_particles=LATENCY_PARTICLES)
    rows = []
    for B in batch_sizes:
        n = max(3, repeats if B == 1 else repeats // 8)
        scenes = [random_scene(B, seed=seed + i, **kw) for i in range(n + 2)]
        for sc in scenes[:2]:  # warm-up, excluded
            _timed_plan(first, sc), _timed_plan(second, sc)
        t_a, t_b = [], []
        for i, sc in enumerate(scenes[2:]):
            x, y = (first, second) if i % 2 == 0 else (second, first)
            tx, _ = _timed_plan(x, sc)
            ty, _ = _timed_plan(y, sc)
            t_a.append(tx if x is first else ty)
            t_b.append(ty if x is first else tx)
        m_a, m_b = statistics.median(t_a), statistics.median(t_b)
        rows.append({"B": B, "repeats": n, "a_ms": 1e3 * m_a, "b_ms": 1e3 * m_b, "ratio": m_a / m_b,
                     "pair_ratio_median": statistics.median(a / b for a, b in zip(t_a, t_b))})
    return rows


def measure_safety_cost(planner_name: str = "probing", repeats: int = 40, batch_sizes: Sequence[int] = (1, 64),
                        seed: int = 0) -> dict:
    """The safety layer's share of a replan: the same scenes planned with the layer
    on and off (:func:`_alternating`). Returns per batch size the median plan time
    with and without the layer [ms] and their ratio (on / off)."""
    from ..config import SafetyConfig
    from ..planner import Planner

    on = Planner(_planner_config(planner_name))
    off = Planner(_planner_config(planner_name, safety=SafetyConfig(enabled=False)))
    rows = [{"B": r["B"], "repeats": r["repeats"], "on_ms": r["a_ms"], "off_ms": r["b_ms"], "ratio": r["ratio"],
             "pair_ratio_median": r["pair_ratio_median"]}
            for r in _alternating(on, off, batch_sizes, repeats, seed)]
    return {"planner": planner_name, "N": LATENCY_AGENTS, "K": NUM_MODES, "M": LATENCY_PARTICLES, "T": HORIZON,
            "rows": rows}


def measure_backends(planner_name: str = "probing", repeats: int = 40, batch_sizes: Sequence[int] = (1, 64),
                     seed: int = 0) -> dict:
    """``planner.backend: native`` (the whole solve in one C++ call where it covers the
    planner) against ``torch`` (autograd), on the same scenes (:func:`_alternating`):
    per batch size the median plan time of each [ms] and native / torch."""
    from ..native import build_error, load
    from ..planner import Planner
    from ..planner.native_solve import native_solve_applies

    if load() is None:
        return {"skipped": f"the native kernels could not be built ({build_error()})"}
    native = _planner_config(planner_name, backend="native")
    rows = [{"B": r["B"], "repeats": r["repeats"], "native_ms": r["a_ms"], "torch_ms": r["b_ms"],
             "ratio": r["ratio"], "pair_ratio_median": r["pair_ratio_median"]}
            for r in _alternating(Planner(native), Planner(_planner_config(planner_name, backend="torch")),
                                  batch_sizes, repeats, seed)]
    return {"planner": planner_name, "native_solve": native_solve_applies(native, "cpu"), "N": LATENCY_AGENTS,
            "K": NUM_MODES, "M": LATENCY_PARTICLES, "T": HORIZON, "rows": rows}


# --------------------------------------------------------------------------- throughput (worker side)


def _throughput_worker(spec: dict) -> dict:
    """One (N, M, B) row, in its own process. See the module docstring for the protocol."""
    import torch

    from ..planner import Planner
    from ..synthetic import random_scene

    _set_threads(spec.get("threads"))
    N, M, B = int(spec["N"]), int(spec["M"]), int(spec["B"])
    K, T = int(spec.get("K", NUM_MODES)), int(spec.get("T", HORIZON))
    overrides = {"guesses": tuple(spec["guesses"])} if spec.get("guesses") else {}
    cfg = _planner_config(spec["planner"], bool(spec.get("compile", False)), **overrides)
    planner = Planner(cfg)
    kw = dict(num_agents=N, num_modes=K, horizon=T, num_particles=M)
    seed = int(spec.get("seed", 0))

    # warm-up on a small batch of the same kind (lazy initialisation, thread pools)
    t0 = time.perf_counter()
    planner.plan(*_scene_args(random_scene(min(B, 4), seed=seed + 7919, **kw)))
    warmup_s = time.perf_counter() - t0
    rss_base = _current_rss_mib()

    sc = random_scene(B, seed=seed, **kw)
    # Predict a full solve from a 1-iteration and a k-iteration solve (no early stop),
    # k chosen so that the second takes about a tenth of --max-plan-seconds: short
    # probes would multiply a one-off stall from other load by (I - 1). The 1-iteration
    # probe runs twice and the faster run counts (the first pays the first touch of the
    # batch's memory, and compilation under cfg.compile); so does the k-iteration probe
    # when it is short. The probes also warm the allocator up at this batch size.
    I = cfg.iterations
    p1 = Planner(dataclasses.replace(cfg, iterations=1, tol=0.0))
    t1 = min(_timed_plan(p1, sc)[0] for _ in range(2))
    probe_budget = 0.1 * float(spec["max_plan_seconds"])
    k = int(min(max(probe_budget // max(t1, 1e-6), 2), max(I, 2)))
    pk = Planner(dataclasses.replace(cfg, iterations=k, tol=0.0))
    cpu0 = _cpu_s()
    tks = [_timed_plan(pk, sc)[0] for _ in range(2 if k * t1 < 1.0 or cfg.compile else 1)]
    probe_cpu_per_wall = (_cpu_s() - cpu0) / max(sum(tks), 1e-12)
    tk = min(tks)
    per_iter = max((tk - t1) / (k - 1), 1e-9)  # <= 0 only from timing noise
    predicted = t1 + (I - 1) * per_iter

    out = {"N": N, "M": M, "B": B, "K": K, "T": T, "planner": cfg.name, "compile": cfg.compile,
           "threads": torch.get_num_threads(), "iterations_budget": cfg.iterations, "rows_per_scene": len(cfg.guesses),
           "warmup_s": warmup_s, "probe_1it_s": t1, "probe_k": k, "probe_kit_s": tk, "per_iteration_s": per_iter,
           "per_iteration_noisy": tk <= t1, "probe_cpu_per_wall": probe_cpu_per_wall, "predicted_plan_s": predicted,
           "rss_baseline_mib": rss_base,
           "loadavg_row_start": _loadavg()}
    if predicted <= float(spec["max_plan_seconds"]):
        n = int(max(1, min(int(spec["repeats"]), float(spec["row_seconds"]) // max(predicted, 1e-9))))
        times, iters, fell_back = [], [], 0
        cpu0 = _cpu_s()
        for _ in range(n):
            t, res = _timed_plan(planner, sc)
            times.append(t)
            iters.append(float(res.diagnostics.iterations.float().mean()))
            fell_back += int(res.diagnostics.fell_back.sum())
        plan_s = statistics.median(times)
        out.update(measured=True, repeats=n, times_s=times, plan_s=plan_s, mean_iterations=statistics.fmean(iters),
                   fell_back=fell_back, cpu_per_wall=(_cpu_s() - cpu0) / max(sum(times), 1e-12))
    else:
        plan_s = predicted
        out.update(measured=False, repeats=0, times_s=[], plan_s=plan_s, mean_iterations=float(cfg.iterations),
                   fell_back=None, cpu_per_wall=probe_cpu_per_wall)
    peak = _maxrss_mib()
    out.update(scene_plans_per_s=B / plan_s, peak_rss_mib=peak, delta_rss_mib=peak - rss_base,
               loadavg_row_end=_loadavg())
    return out


# --------------------------------------------------------------------------- compile (worker side)


def _dynamo_counters() -> dict:
    try:
        from torch._dynamo.utils import counters
    except Exception:  # pragma: no cover - torch without dynamo
        return {}
    return {"frames": int(counters["frames"]["total"]), "graphs": int(counters["stats"]["unique_graphs"]),
            "fx_cache_hit": int(counters["inductor"]["fxgraph_cache_hit"]),
            "fx_cache_miss": int(counters["inductor"]["fxgraph_cache_miss"]),
            "graph_breaks": int(sum(counters["graph_break"].values()))}


def _counter_delta(before: dict, after: dict) -> dict:
    return {k: after.get(k, 0) - before.get(k, 0) for k in after}


def _compile_worker(spec: dict) -> dict:
    """cfg.compile = True against the eager reference, in a fresh process (cold caches)."""
    import torch

    from ..planner import Planner
    from ..synthetic import random_scene

    _set_threads(spec.get("threads"))
    repeats = int(spec["repeats"])
    kw = dict(num_agents=LATENCY_AGENTS, num_modes=NUM_MODES, horizon=HORIZON, num_particles=LATENCY_PARTICLES)
    eager = Planner(_planner_config(spec["planner"], False))
    comp = Planner(_planner_config(spec["planner"], True))
    scenes = [random_scene(1, seed=i, **kw) for i in range(repeats)]

    for i in range(2):  # eager warm-up
        eager.plan(*_scene_args(random_scene(1, seed=100_000 + i, **kw)))
    eager_ms = [1e3 * _timed_plan(eager, sc)[0] for sc in scenes]

    calls = []

    def call(label, sc):
        c0 = _dynamo_counters()
        t, res = _timed_plan(comp, sc)
        calls.append({"call": label, "B": sc.ego.batch_size, "time_s": t, **_counter_delta(c0, _dynamo_counters())})
        return t, res

    call("first call, B=1 (includes compilation)", scenes[0])
    c0 = _dynamo_counters()
    steady = [1e3 * _timed_plan(comp, sc)[0] for sc in scenes]
    steady_counts = _counter_delta(c0, _dynamo_counters())
    sc16a, sc16b = random_scene(16, seed=1, **kw), random_scene(16, seed=2, **kw)
    call("first call, B=16 (new shape)", sc16a)
    call("second call, B=16", sc16b)
    call("B=1 again", scenes[-1])
    sc64 = random_scene(64, seed=3, **kw)
    call("first call, B=64 (new shape)", sc64)

    # eager stays the reference: same scene, both paths
    res_e = eager.plan(*_scene_args(scenes[0]))
    res_c = comp.plan(*_scene_args(scenes[0]))
    du = float((res_e.controls - res_c.controls).abs().max())
    dj = float(((res_e.diagnostics.total - res_c.diagnostics.total).abs()
                / res_e.diagnostics.total.abs().clamp_min(1e-12)).max())
    total = _dynamo_counters()
    return {"planner": spec["planner"], "threads": torch.get_num_threads(), "repeats": repeats,
            "eager_median_ms": statistics.median(eager_ms), "eager_p99_ms": _percentile(eager_ms, 99.0),
            "compiled_median_ms": statistics.median(steady), "compiled_p99_ms": _percentile(steady, 99.0),
            "compile_time_s": calls[0]["time_s"], "steady_state_counters": steady_counts, "calls": calls,
            "total_counters": total, "compiled_anything": total.get("frames", 0) > 0,
            "max_abs_control_diff": du, "max_rel_objective_diff": dj}


# --------------------------------------------------------------------------- subprocess plumbing


def _run_worker(kind: str, spec: dict, timeout_s: float) -> dict:
    """Run ``kind`` ('throughput' or 'compile') in a fresh interpreter; its result, or an error entry."""
    payload = json.dumps({"kind": kind, "spec": spec})
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if spec.get("threads"):
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(spec["threads"])
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "torchprobe.bench.planner_bench", _WORKER_FLAG, payload],
                              capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timed out after {timeout_s:.0f} s", "wall_s": time.perf_counter() - t0}
    wall = time.perf_counter() - t0
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(_RESULT_MARK):
            out = json.loads(line[len(_RESULT_MARK):])
            out["wall_s"] = wall
            return out
    if proc.returncode < 0:
        why = f"killed by signal {-proc.returncode}" + (" (out of memory?)" if proc.returncode == -9 else "")
    else:
        why = f"exit status {proc.returncode}"
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
    return {**spec, "error": why + (": " + " | ".join(tail) if tail else ""), "wall_s": wall}


def _worker_main(payload: str) -> int:
    msg = json.loads(payload)
    fn = {"throughput": _throughput_worker, "compile": _compile_worker}[msg["kind"]]
    try:
        out = fn(msg["spec"])
    except Exception as e:  # reported in the table rather than aborting the run
        out = {**msg["spec"], "error": f"{type(e).__name__}: {e}"}
    print(_RESULT_MARK + json.dumps(out), flush=True)
    return 0


# --------------------------------------------------------------------------- IPOPT comparison


def compare_ipopt(num_scenes: int = 20, budgets: Optional[Sequence[int]] = None,
                  betas: Optional[Sequence[float]] = None, seed: int = 1000,
                  guesses: Optional[Sequence[str]] = None) -> dict:
    """No-probing Adam plans vs IPOPT's optimum on the same float64 scenes (B = 1 each).

    IPOPT starts from zero controls; Adam from ``guesses`` (default: the planner's), no
    warm start; both plans are scored by the planner's own torch objective
    (``Objective.from_config(cfg.effective_objective())``) on the same PreparedScene.
    Per (β, budget): median plan time, median / max relative gap.
    """
    import torch

    from ..config import BarrierConfig, ObjectiveConfig, PlannerConfig, SafetyConfig
    from ..objective import Objective
    from ..planner import Planner
    from ..scene import prepare_scene
    from ..synthetic import random_scene
    from .ipopt import solve_no_probing_ipopt

    default_its = PlannerConfig().iterations
    guesses = tuple(guesses or PlannerConfig().guesses)
    budgets = sorted(set(budgets or [default_its, 2 * default_its, 100]))
    betas = list(betas or [ObjectiveConfig().barrier.beta, TABLE_I_BETA])
    scenes = [random_scene(1, dtype=torch.float64, seed=seed + s) for s in range(num_scenes)]
    out = {"scenes": num_scenes, "N": 3, "K": NUM_MODES, "M": 100, "T": HORIZON, "dtype": "float64",
           "default_iterations": default_its, "ipopt_start": "zero controls", "guesses": list(guesses),
           "by_beta": []}
    for beta in betas:
        obj_cfg = dataclasses.replace(ObjectiveConfig(), barrier=dataclasses.replace(BarrierConfig(), beta=beta))
        # the problem IPOPT solves: the objective alone, without the safety layer's term and check
        base = PlannerConfig(name="no_probing", objective=obj_cfg, safety=SafetyConfig(enabled=False), guesses=guesses)
        oc = base.effective_objective()
        objective = Objective.from_config(oc)
        prepared = [prepare_scene(sc.ego, sc.reference, sc.prediction, oc) for sc in scenes]
        ip = [solve_no_probing_ipopt(p, 0, base.accel_bounds, base.yaw_rate_bounds) for p in prepared]
        with torch.no_grad():
            j_ip = [float(objective(p, torch.as_tensor(r.controls[None], dtype=torch.float64)).total[0])
                    for p, r in zip(prepared, ip)]
        entry = {"beta": beta, "ipopt_solve_ms_median": 1e3 * statistics.median(r.solve_time_s for r in ip),
                 "ipopt_build_ms_median": 1e3 * statistics.median(r.build_time_s for r in ip),
                 "ipopt_iterations_median": statistics.median(r.iterations for r in ip),
                 "ipopt_success": sum(r.success for r in ip), "ipopt_objective": j_ip, "budgets": []}
        for its in budgets:
            planner = Planner(dataclasses.replace(base, iterations=its))
            planner.plan(scenes[0].ego, scenes[0].reference, scenes[0].prediction)  # warm-up
            times, gaps, iters = [], [], []
            for sc, p, j in zip(scenes, prepared, j_ip):
                t0 = time.perf_counter()
                res = planner.plan(sc.ego, sc.reference, sc.prediction)
                times.append(time.perf_counter() - t0)
                with torch.no_grad():
                    j_adam = float(objective(p, res.controls).total[0])
                gaps.append((j_adam - j) / max(abs(j), 1e-12))
                iters.append(float(res.diagnostics.iterations.float().mean()))
            entry["budgets"].append({
                "iterations": its, "default": its == default_its, "plan_ms_median": 1e3 * statistics.median(times),
                "mean_iterations_used": statistics.fmean(iters), "gap_median": statistics.median(gaps),
                "gap_max": max(gaps), "gap_min": min(gaps), "adam_better": sum(g < 0 for g in gaps),
                "within_1pct": sum(g <= TARGET_GAP for g in gaps), "gaps": gaps})
        out["by_beta"].append(entry)
    return out


# --------------------------------------------------------------------------- the run


def run_benchmark(planner: str = "probing", quick: bool = False, compile_: bool = False,
                  batch_sizes: Optional[Sequence[int]] = None, agents: Optional[Sequence[int]] = None,
                  particles: Optional[Sequence[int]] = None, threads: Optional[int] = None,
                  repeats: Optional[int] = None, latency_repeats: Optional[int] = None,
                  row_seconds: Optional[float] = None, max_plan_seconds: Optional[float] = None,
                  row_timeout: float = 900.0, ipopt: bool = True, ipopt_scenes: Optional[int] = None,
                  ipopt_iterations: Optional[Sequence[int]] = None, betas: Optional[Sequence[float]] = None,
                  compile_repeats: Optional[int] = None, throughput_guesses: Optional[Sequence[str]] = None,
                  ipopt_guesses: Optional[Sequence[str]] = None, progress=None) -> dict:
    """Run every section; returns the nested result dict (what ``--out`` writes).

    ``None`` arguments take the full-run defaults, or the ``--quick`` ones (``DEFAULTS``).
    ``throughput_guesses``: the initial guesses of the throughput rows (default: the
    planner's; the latency rows always use the planner's); ``ipopt_guesses``: Adam's in the
    IPOPT comparison (default: the planner's).
    ``progress``: optional callable(str) for progress lines (stderr in the CLI).
    """
    d = DEFAULTS["quick" if quick else "full"]
    batch_sizes = list(batch_sizes or d["batch_sizes"])
    agents = list(agents or d["agents"])
    particles = list(particles or d["particles"])
    repeats = int(repeats or d["repeats"])
    latency_repeats = int(latency_repeats or d["latency_repeats"])
    row_seconds = float(row_seconds if row_seconds is not None else d["row_seconds"])
    max_plan_seconds = float(max_plan_seconds if max_plan_seconds is not None else d["max_plan_seconds"])
    ipopt_scenes = int(ipopt_scenes or d["ipopt_scenes"])
    ipopt_iterations = ipopt_iterations or d["ipopt_iterations"]
    compile_repeats = int(compile_repeats or d["compile_repeats"])
    say = progress or (lambda s: None)
    t_start = time.perf_counter()

    results: dict[str, Any] = {"header": machine_info(threads)}
    results["settings"] = {
        "planner": planner, "quick": quick, "compile": compile_, "batch_sizes": batch_sizes, "agents": agents,
        "particles": particles, "K": NUM_MODES, "T": HORIZON, "threads": threads, "repeats": repeats,
        "latency_repeats": latency_repeats, "row_seconds": row_seconds, "max_plan_seconds": max_plan_seconds,
        "memory_method": "peak RSS (getrusage ru_maxrss) of a fresh subprocess per row; delta = peak - RSS after "
                         "imports and a small warm-up solve"}
    cfg = _planner_config(planner, compile_)
    results["settings"]["iterations"] = cfg.iterations
    results["settings"]["guesses"] = list(cfg.guesses)
    if throughput_guesses:
        _planner_config(planner, guesses=tuple(throughput_guesses))  # an unknown guess fails here, not in every row
    results["settings"]["throughput_guesses"] = list(throughput_guesses or cfg.guesses)
    if ipopt_guesses:
        _planner_config("no_probing", guesses=tuple(ipopt_guesses))

    say(f"latency: {latency_repeats} repeats")
    t0 = time.perf_counter()
    results["latency"] = measure_latency(planner, latency_repeats, compile_=compile_)
    results["latency"]["section_s"] = time.perf_counter() - t0

    say("safety layer: on vs off")
    t0 = time.perf_counter()
    results["safety"] = measure_safety_cost(planner, max(latency_repeats // 2, 5),
                                            batch_sizes=(1, 16) if quick else (1, 64))
    results["safety"]["section_s"] = time.perf_counter() - t0

    say("backends: native vs torch")
    t0 = time.perf_counter()
    results["backends"] = measure_backends(planner, max(latency_repeats // 2, 5),
                                           batch_sizes=(1, 16) if quick else (1, 64))
    results["backends"]["section_s"] = time.perf_counter() - t0

    rows = []
    t0 = time.perf_counter()
    for n in agents:
        for m in particles:
            for b in sorted(batch_sizes):
                spec = {"planner": planner, "compile": compile_, "N": n, "M": m, "B": b, "K": NUM_MODES,
                        "T": HORIZON, "threads": threads, "repeats": repeats, "row_seconds": row_seconds,
                        "max_plan_seconds": max_plan_seconds, "seed": 0,
                        "guesses": results["settings"]["throughput_guesses"]}
                say(f"throughput: N={n} M={m} B={b}")
                row = _run_worker("throughput", spec, row_timeout)
                rows.append(row)
                if "error" in row:
                    say(f"  error: {row['error']}")
                else:
                    say(f"  {row['scene_plans_per_s']:.1f} scene-plans/s ({'measured' if row['measured'] else 'est.'})"
                        f", peak RSS {row['peak_rss_mib']:.0f} MiB, {row['wall_s']:.1f} s")
    results["throughput"] = rows
    results["throughput_section_s"] = time.perf_counter() - t0

    if compile_:
        say("compile: cold process")
        t0 = time.perf_counter()
        results["compile"] = _run_worker("compile", {"planner": planner, "threads": threads,
                                                     "repeats": compile_repeats}, row_timeout)
        results["compile"]["section_s"] = time.perf_counter() - t0

    if not ipopt:
        results["ipopt"] = {"skipped": "--no-ipopt"}
    elif importlib.util.find_spec("casadi") is None:
        results["ipopt"] = {"skipped": "casadi is not installed (pip install 'torchprobe[bench]')"}
    else:
        say(f"ipopt: {ipopt_scenes} scenes")
        t0 = time.perf_counter()
        results["ipopt"] = compare_ipopt(ipopt_scenes, ipopt_iterations, betas, guesses=ipopt_guesses)
        results["ipopt"]["section_s"] = time.perf_counter() - t0

    results["targets"] = _targets(results)
    results["header"]["loadavg_end"] = _loadavg()
    results["total_s"] = time.perf_counter() - t_start
    return results


def _gap_target(ip: dict) -> str:
    """The gap target's label for an IPOPT comparison ``ip``: the target is the default
    planner's, so it names the guesses where ``--ipopt-guesses`` changed Adam's start."""
    from ..config import PlannerConfig

    beta = ip["by_beta"][0]["beta"] if ip.get("by_beta") else None
    default = list(PlannerConfig().guesses)
    start = "" if ip.get("guesses", default) == default else f", guesses {','.join(ip['guesses'])}"
    return (f"objective gap to IPOPT <= {100 * TARGET_GAP:g} % (no probing, β={_f(beta, '{:g}')}, "
            f"default budget{start}; median, max)")


def _targets(r: dict) -> list[dict]:
    """The issue's targets, measured against this run (None where the run lacks the row)."""
    out = []
    lat = r.get("latency", {})
    out.append({"target": f"one scene, median latency <= {TARGET_LATENCY_MS:g} ms (N=3, M=100, {lat.get('planner')})",
                "value": lat.get("median_ms"), "unit": "ms",
                "met": None if lat.get("median_ms") is None else lat["median_ms"] <= TARGET_LATENCY_MS})

    def row(n, m, b):
        for x in r.get("throughput", []):
            if x.get("N") == n and x.get("M") == m and x.get("B") == b and "error" not in x:
                return x
        return None

    x = row(3, 100, 1024)
    out.append({"target": f">= {TARGET_THROUGHPUT:g} scene-plans/s at B=1024 (N=3, M=100) on 2 cores "
                          f"(this run: {r['header']['torch_threads']} threads)",
                "value": None if x is None else x["scene_plans_per_s"], "unit": "scene-plans/s",
                "estimated": None if x is None else not x["measured"],
                "met": None if x is None else x["scene_plans_per_s"] >= TARGET_THROUGHPUT})
    ip = r.get("ipopt", {})
    gap = None
    for e in ip.get("by_beta", []):
        for bud in e["budgets"]:
            if bud["default"] and gap is None:  # the first beta is the library default
                gap = bud
    out.append({"target": _gap_target(ip),
                "value": None if gap is None else [gap["gap_median"], gap["gap_max"]], "unit": "relative",
                "met": None if gap is None else gap["gap_max"] <= TARGET_GAP,
                "met_median": None if gap is None else gap["gap_median"] <= TARGET_GAP})
    ip_ms = None
    for e in r.get("ipopt", {}).get("by_beta", [])[:1]:  # the library default β
        ip_ms = e["ipopt_solve_ms_median"]
    ratio = None if ip_ms is None or lat.get("median_ms") is None else lat["median_ms"] / ip_ms
    out.append({"target": f"one scene, median latency <= {TARGET_LATENCY_IPOPT:g}x one IPOPT solve of the no-probing "
                          f"problem, same run ({lat.get('planner')}, {len(lat.get('guesses', []))} guesses)",
                "value": ratio, "unit": "x IPOPT", "met": None if ratio is None else ratio <= TARGET_LATENCY_IPOPT})
    x = row(3, 100, 1024)
    per_scene = None if x is None or ip_ms is None else 1e3 / x["scene_plans_per_s"] / ip_ms
    guesses = len(r["settings"].get("throughput_guesses") or r["settings"].get("guesses") or [])
    out.append({"target": f"B=1024 (N=3, M=100), time per scene <= {TARGET_THROUGHPUT_IPOPT:g}x one IPOPT solve, "
                          f"same run ({guesses} guesses, {r['header']['torch_threads']} threads)",
                "value": per_scene, "unit": "x IPOPT", "estimated": None if x is None else not x["measured"],
                "met": None if per_scene is None else per_scene <= TARGET_THROUGHPUT_IPOPT})
    x = row(7, 1000, 1024)
    out.append({"target": f"B=1024, N=7, M=1000 fits in {TARGET_MEMORY_GIB:g} GB (peak RSS)",
                "value": None if x is None else x["peak_rss_mib"] / 1024.0, "unit": "GiB",
                "met": None if x is None else x["peak_rss_mib"] / 1024.0 <= TARGET_MEMORY_GIB})
    for x in (r.get("safety") or {}).get("rows", []):
        out.append({"target": f"safety layer <= {100 * (TARGET_SAFETY_RATIO - 1):g} % of a replan (B={x['B']}, "
                              "layer on / off, medians)",
                    "value": x["ratio"], "unit": "on / off", "met": x["ratio"] <= TARGET_SAFETY_RATIO})
    return out


# --------------------------------------------------------------------------- report


def _f(v, fmt="{:.2f}", none="–") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return fmt.format(v)


def _pct(v) -> str:
    return _f(None if v is None else 100.0 * v, "{:+.3f} %")


def _contended_rows(r: dict) -> list[str]:
    """'N/M/B' of the throughput rows whose CPU s / wall s fell below 80 % of the thread count."""
    threads = r["header"]["torch_threads"] or 1
    return [f"{x['N']}/{x['M']}/{x['B']}" for x in r.get("throughput", [])
            if x.get("cpu_per_wall") is not None and x["cpu_per_wall"] < 0.8 * threads]


def _paired_table(title: str, text: str, names: tuple[str, str, str], rows: list[dict],
                  keys: tuple[str, str]) -> list[str]:
    """A section of two planners timed against each other (:func:`_alternating`)."""
    a, b, ratio = names
    out = [title, "", text, "",
           f"| B | repeats | {a} [ms] | {b} [ms] | {ratio} | median per-pair ratio |",
           "|---:|---:|---:|---:|---:|---:|"]
    out += [f"| {x['B']} | {x['repeats']} | {x[keys[0]]:.2f} | {x[keys[1]]:.2f} | {x['ratio']:.3f} "
            f"| {x['pair_ratio_median']:.3f} |" for x in rows]
    return out + [""]


def format_report(r: dict) -> str:
    """The Markdown report printed to stdout."""
    h, s = r["header"], r["settings"]
    L = ["## torchprobe planner benchmark", ""]
    git = h.get("git") or {}
    mod = git.get("modified") or []
    L += [f"- date: {h['date']}",
          f"- machine: {h['cpu_model']} ({h['processor']}), {h['platform']}, "
          f"{_f(h.get('ram_gib'), '{:.1f}')} GiB RAM",
          f"- cores: os.cpu_count() = {h['cpu_count']}; torch threads = {h['torch_threads']} "
          f"(interop {h['torch_interop_threads']}); native kernels: {h.get('native_isa', '?')} build",
          f"- load average (1/5/15 min): start {h.get('loadavg_start')}, end {h.get('loadavg_end')}",
          f"- torch {h['torch_version']}, python {h['python_version']}, "
          f"casadi {h.get('casadi_version') or 'not installed'}",
          f"- torchprobe: commit {git.get('commit') or '?'}"
          + (f", uncommitted changes in {', '.join(mod)}" if mod else (", clean" if git else "")),
          f"- planner: {s['planner']}, iteration budget {s['iterations']}, guesses {','.join(s['guesses'])} "
          f"({len(s['guesses'])} rows per scene), float32, compile={s['compile']}, K={s['K']}, T={s['T']}"
          + ("" if s.get("throughput_guesses", s["guesses"]) == s["guesses"] else
             f"; throughput rows: guesses {','.join(s['throughput_guesses'])}"),
          f"- memory: {s['memory_method']}",
          ""]

    lat = r["latency"]
    L += ["### Latency: one full replanning step, one scene",
          "",
          f"random_scene(1, N={lat['N']}, K={lat['K']}, M={lat['M']}, T={lat['T']}), a new seed per repeat, "
          f"{lat['warmup']} warm-up calls excluded "
          f"(first: {_f(lat['warmup_ms'][0] if lat['warmup_ms'] else None, '{:.1f}')} ms).",
          "",
          "| planner | repeats | median [ms] | p99 [ms] | mean [ms] | min [ms] | max [ms] | mean iterations "
          "| CPU s / wall s |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
          f"| {lat['planner']} | {lat['repeats']} | {lat['median_ms']:.2f} | {lat['p99_ms']:.2f} "
          f"| {lat['mean_ms']:.2f} "
          f"| {lat['min_ms']:.2f} | {lat['max_ms']:.2f} | {lat['mean_iterations']:.1f} "
          f"| {_f(lat.get('cpu_per_wall'))} |",
          ""]
    if lat.get("cpu_per_wall") is not None and lat["cpu_per_wall"] < 0.8 * (h["torch_threads"] or 1):
        L += ["**Other load competed during the latency repeats (CPU s / wall s below 80 % of the thread count).**",
              ""]

    sf = r.get("safety")
    if sf:
        L += _paired_table("### Safety layer: its share of a replan",
                           f"The same random scenes (N={sf['N']}, K={sf['K']}, M={sf['M']}, T={sf['T']}) planned "
                           f"with the layer on and off, alternating call by call; medians.",
                           ("layer on", "layer off", "on / off"), sf["rows"], ("on_ms", "off_ms"))

    bk = r.get("backends")
    if bk and "skipped" in bk:
        L += ["### Backends: native against torch", "", f"Skipped: {bk['skipped']}.", ""]
    elif bk:
        how = "the whole solve in one C++ call" if bk["native_solve"] else "native kernels in the torch solve"
        L += _paired_table("### Backends: native against torch",
                           f"The same random scenes (N={bk['N']}, K={bk['K']}, M={bk['M']}, T={bk['T']}) planned "
                           f"with `planner.backend` native ({how}) and torch (autograd), alternating call by call; "
                           f"medians.", ("native", "torch", "native / torch"), bk["rows"], ("native_ms", "torch_ms"))

    L += ["### Throughput and peak memory",
          "",
          f"K={s['K']}, T={s['T']}, float32; one fresh subprocess per row. 'measured': median of the timed full "
          f"solves; 'est.': predicted plan time t(1 it) + (I-1)(t(k it) - t(1 it))/(k-1) where a full solve was "
          f"predicted to exceed {s['max_plan_seconds']:g} s (memory still measured). CPU s / wall s over the timed "
          f"solves (of the k-iteration probe for 'est.' rows): about the thread count when the machine is otherwise "
          f"idle, less when other load competes.",
          "",
          "| N | M | B | plan time [ms] | scene-plans/s | timing | repeats | mean iterations | per iteration [ms] "
          "| CPU s / wall s | peak RSS [MiB] | ΔRSS [MiB] | row wall [s] | load 1 min (start/end) |",
          "|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for x in r["throughput"]:
        if "error" in x:
            L.append(f"| {x['N']} | {x['M']} | {x['B']} | – | – | error: {x['error'][:120]} | | | | | | | "
                     f"{_f(x.get('wall_s'), '{:.1f}')} | |")
            continue
        la, lb = x.get("loadavg_row_start"), x.get("loadavg_row_end")
        load = f"{la[0]:.2f} / {lb[0]:.2f}" if la and lb else "–"
        per_it = "–" if x.get("per_iteration_noisy") else f"{1e3 * x['per_iteration_s']:.1f}"
        L.append(f"| {x['N']} | {x['M']} | {x['B']} | {1e3 * x['plan_s']:.1f} | {x['scene_plans_per_s']:.1f} "
                 f"| {'measured' if x['measured'] else 'est.'} | {x['repeats']} | {x['mean_iterations']:.1f} "
                 f"| {per_it} | {_f(x.get('cpu_per_wall'))} | {x['peak_rss_mib']:.0f} | {x['delta_rss_mib']:.0f} "
                 f"| {x['wall_s']:.1f} | {load} |")
    L.append("")
    contended = _contended_rows(r)
    if contended:
        L += [f"**Other load competed during {len(contended)} of {len(r['throughput'])} rows (CPU s / wall s below "
              f"80 % of the {h['torch_threads']} threads; N/M/B = {', '.join(contended)}): their times are "
              f"inflated, and an 'est.' row's prediction multiplies any stall by up to I - 1.**", ""]

    c = r.get("compile")
    if c is not None:
        L += ["### torch.compile (cfg.compile=True), fresh process", ""]
        if "error" in c:
            L += [f"error: {c['error']}", ""]
        else:
            if not c["compiled_anything"]:
                L += ["**cfg.compile=True compiled no frame (torch._dynamo counted 0): this build of the planner "
                      "has no compiled path, so the 'compiled' numbers below are eager.**", ""]
            L += [f"compile time (first call, B=1): {c['compile_time_s']:.2f} s; steady state over {c['repeats']} "
                  f"scenes: compiled median {c['compiled_median_ms']:.2f} ms (p99 {c['compiled_p99_ms']:.2f}) vs "
                  f"eager median {c['eager_median_ms']:.2f} ms (p99 {c['eager_p99_ms']:.2f}); compiles during "
                  f"steady state: {c['steady_state_counters'].get('frames', 0)}. Eager reference on the same scene: "
                  f"max |Δu| = {c['max_abs_control_diff']:.2e}, "
                  f"max relative |ΔJ| = {c['max_rel_objective_diff']:.2e}.",
                  "FX cache hits are inductor's on-disk cache, shared across processes (a hit on a first call means "
                  "an earlier process compiled that graph); frames compiled counts dynamo (re)compiles.",
                  "",
                  "| call | B | time [s] | frames compiled | graphs | FX cache hits | FX cache misses | graph breaks |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
            for k in c["calls"]:
                L.append(f"| {k['call']} | {k['B']} | {k['time_s']:.3f} | {k.get('frames', 0)} | {k.get('graphs', 0)} "
                         f"| {k.get('fx_cache_hit', 0)} | {k.get('fx_cache_miss', 0)} | {k.get('graph_breaks', 0)} |")
            L.append("")

    ip = r.get("ipopt", {})
    L += ["### No-probing planner vs CasADi + IPOPT", ""]
    if "skipped" in ip:
        L += [f"skipped: {ip['skipped']}", ""]
    else:
        L += [f"{ip['scenes']} scenes random_scene(1, N={ip['N']}, K={ip['K']}, T={ip['T']}, {ip['dtype']}); "
              f"IPOPT (exact Hessian, multiple shooting) from {ip['ipopt_start']}; both plans scored by the same torch "
              f"objective; Adam from the guesses {','.join(ip.get('guesses', []))}. gap = (J_adam - J_ipopt)/|J_ipopt|; "
              f"negative: Adam beat IPOPT's local optimum. "
              f"Budget {ip['default_iterations']} is the planner's default.",
              "",
              "| β | Adam iterations | IPOPT solve [ms] (median) | IPOPT build [ms] | IPOPT success | torch plan [ms] "
              "(median) | gap median | gap max | gap min | ≤ 1 % | Adam better |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for e in ip["by_beta"]:
            for b in e["budgets"]:
                its = f"{b['iterations']}" + (" (default)" if b["default"] else "")
                L.append(f"| {e['beta']:g} | {its} | {e['ipopt_solve_ms_median']:.1f} "
                         f"| {e['ipopt_build_ms_median']:.0f} "
                         f"| {e['ipopt_success']}/{ip['scenes']} | {b['plan_ms_median']:.1f} | {_pct(b['gap_median'])} "
                         f"| {_pct(b['gap_max'])} | {_pct(b['gap_min'])} | {b['within_1pct']}/{ip['scenes']} "
                         f"| {b['adam_better']}/{ip['scenes']} |")
        L.append("")

    L += ["### Targets", "", "| target | this run | met |", "|---|---|---|"]
    for t in r["targets"]:
        v = t["value"]
        if v is None:
            vs = "not measured"
        elif isinstance(v, list):
            vs = f"median {_pct(v[0])}, max {_pct(v[1])}"
        elif t["unit"] == "GiB":
            vs = f"{v:.2f} GiB"
        elif t["unit"] in ("x IPOPT", "on / off"):  # ratios: three significant digits
            vs = f"{v:.3g} {t['unit']}" + (" (est.)" if t.get("estimated") else "")
        else:
            vs = f"{v:.1f} {t['unit']}" + (" (est.)" if t.get("estimated") else "")
        met = "–" if t["met"] is None else ("yes" if t["met"] else "no")
        if "met_median" in t and t["met_median"] is not None and t["met"] is not None and t["met"] != t["met_median"]:
            met += f" (median: {'yes' if t['met_median'] else 'no'})"
        L.append(f"| {t['target']} | {vs} | {met} |")
    L += ["", f"total benchmark time: {r['total_s']:.1f} s"]
    return "\n".join(L) + "\n"


# --------------------------------------------------------------------------- command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The benchmark's options (shared by ``torchprobe bench`` and ``python -m``)."""
    p.add_argument("--quick", action="store_true", help="smoke run (<~60 s): small batch list, few repeats")
    p.add_argument("--planner", default="probing", choices=["probing", "no_probing", "cc_mpc"],
                   help="planner of the latency and throughput sections (default probing)")
    p.add_argument("--compile", action="store_true",
                   help="set PlannerConfig.compile=True; adds compile time / cache behaviour vs eager")
    p.add_argument("--batch-sizes", type=_int_list, help="comma-separated B (default 1,16,64,256,1024)")
    p.add_argument("--agents", type=_int_list, help="comma-separated N (default 3,7)")
    p.add_argument("--particles", type=_int_list, help="comma-separated M (default 100,1000)")
    p.add_argument("--threads", type=int, help="torch.set_num_threads (default: torch's default)")
    p.add_argument("--repeats", type=int, help="max timed solves per throughput row (default 5, quick 3)")
    p.add_argument("--latency-repeats", type=int, help="latency repeats (default 100, quick 20)")
    p.add_argument("--row-seconds", type=float, help="time budget of one throughput row's repeats (default 8)")
    p.add_argument("--max-plan-seconds", type=float,
                   help="a row whose full solve is predicted to take longer is estimated, not timed (default 30)")
    p.add_argument("--row-timeout", type=float, default=900.0, help="kill a row's subprocess after this [s]")
    p.add_argument("--no-ipopt", action="store_true", help="skip the CasADi + IPOPT comparison")
    p.add_argument("--ipopt-scenes", type=int, help="scenes of the IPOPT comparison (default 20, quick 5)")
    p.add_argument("--ipopt-iterations", type=_int_list,
                   help="Adam iteration budgets of the IPOPT comparison (default: the planner default, 2x it, 100)")
    p.add_argument("--betas", type=_float_list,
                   help="barrier β of the IPOPT comparison (default: library default, 0.02)")
    p.add_argument("--throughput-guesses", type=_str_list,
                   help="comma-separated initial guesses of the throughput rows (default: the planner's; "
                        "issue 17's B = 1024 target uses warm,coast)")
    p.add_argument("--ipopt-guesses", type=_str_list,
                   help="comma-separated initial guesses of Adam in the IPOPT comparison (default: the planner's; "
                        "reference,coast,brake,accelerate starts from each reference's own controls)")
    p.add_argument("--out", help="write the results as JSON to this path")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def run_from_args(args: argparse.Namespace) -> int:
    progress = None if args.quiet else (lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True))
    results = run_benchmark(
        planner=args.planner, quick=args.quick, compile_=args.compile, batch_sizes=args.batch_sizes,
        agents=args.agents, particles=args.particles, threads=args.threads, repeats=args.repeats,
        latency_repeats=args.latency_repeats, row_seconds=args.row_seconds, max_plan_seconds=args.max_plan_seconds,
        row_timeout=args.row_timeout, ipopt=not args.no_ipopt, ipopt_scenes=args.ipopt_scenes,
        ipopt_iterations=args.ipopt_iterations, betas=args.betas, throughput_guesses=args.throughput_guesses,
        ipopt_guesses=args.ipopt_guesses, progress=progress)
    print(format_report(results), end="")
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchprobe.bench.planner_bench",
                                description="Planner latency, throughput, memory and IPOPT gap benchmark.")
    add_arguments(p)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == _WORKER_FLAG:
        return _worker_main(argv[1])
    return run_from_args(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
