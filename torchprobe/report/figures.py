"""Matplotlib figures of closed-loop results (Agg backend; each returns a Figure).

- :func:`metric_bars`: one panel per metric, one bar per planner with its 95 %
  interval (from the long-format rows of ``EvalTable.to_dict()["records"]``).
- :func:`trajectory_plot`: snapshots of one episode (a window around the ego
  at chosen steps) with the agents' predicted modes (1-σ ellipses) and the
  ego's plan.
- :func:`risk_figure`: each mode's peak risk along the chosen plan vs time
  (paper Fig. 2).
- :func:`phi2_figure`: posterior mean ± 1 std of the safety weight φ₂ per
  vehicle vs time, true φ₂ dashed (paper Fig. 4).

``result`` arguments are :class:`~torchprobe.runner.metrics.EpisodeResult`
objects (or anything with the same attributes); the trajectory arrays are those
its docstring lists (S steps, N agents, K modes, T horizon, M particles). Agent
index i is drawn as "vehicle i+1" (agent 0 = the trailing vehicle). Times are
in seconds at ``dt`` (0.1 s). Needs the ``plots`` extra (matplotlib).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

#: highway-env's lane change road: three lanes 4 m wide, centred at y = 0, 4, 8 m.
LANE_CENTERS = (0.0, 4.0, 8.0)
LANE_WIDTH = 4.0
ROW_KEYS = ("planner", "metric", "value", "lo", "hi", "n")  # "label" optional (defaults to metric)


def _plt():
    try:
        # Bare Figures (no pyplot) always render with Agg and leave the user's backend alone.
        from matplotlib.figure import Figure
        from matplotlib.patches import Ellipse
    except ImportError as e:
        raise ImportError("torchprobe.report.figures needs matplotlib: pip install torchprobe[plots]") from e
    return Figure, Ellipse


def _figure(figsize):
    Figure, _ = _plt()
    # Not pyplot: nothing registered globally, garbage-collected when dropped.
    return Figure(figsize=figsize, layout="constrained")


def save(fig, path: Union[str, Path], dpi: int = 120) -> Path:
    """Write ``fig`` as PNG at ``dpi`` (parent folders created) and release it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:  # a figure made with pyplot stays registered until closed
        plt.close(fig)
    return path


def _colors(n: int) -> list:
    cycle = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]
    return [cycle[i % len(cycle)] for i in range(n)]


def _f(v) -> float:
    return math.nan if v is None else float(v)


# --------------------------------------------------------------------------- metric bars


def metric_bars(table_rows: Sequence[Mapping[str, Any]], metrics: Optional[Sequence[str]] = None,
                planners: Optional[Sequence[str]] = None, ncols: int = 4):
    """Per metric a panel with one bar per planner and its interval as error bars.

    Args:
        table_rows: long-format dicts ``{"planner", "metric", "label", "value",
            "lo", "hi", "n"}`` (``label`` optional; None values allowed: no bar /
            no error bar). Rows with a ``row`` key other than "summary" (the
            paired tests of ``EvalTable.records()``) are skipped.
        metrics: metric keys to draw, in order (default: all, in order of first
            appearance); planners likewise.
        ncols: panels per row.
    """
    rows = []
    for i, r in enumerate(table_rows):
        if not isinstance(r, Mapping):
            raise TypeError(f"table_rows[{i}]: expected a dict, got {type(r).__name__}")
        missing = [k for k in ROW_KEYS if k not in r]
        if missing:
            raise KeyError(f"table_rows[{i}]: missing key {missing[0]!r} (needs {', '.join(ROW_KEYS)})")
        if r.get("row", "summary") != "summary":
            continue
        try:
            vals = {k: _f(r[k]) for k in ("value", "lo", "hi")}
        except (TypeError, ValueError):
            bad = next(k for k in ("value", "lo", "hi") if not _is_num(r[k]))
            raise ValueError(f"table_rows[{i}]: key {bad!r} must be a number or None, got {r[bad]!r}") from None
        rows.append(dict(planner=str(r["planner"]), metric=str(r["metric"]), label=str(r.get("label") or r["metric"]),
                         n=r["n"], **vals))
    metric_keys = list(metrics) if metrics is not None else list(dict.fromkeys(r["metric"] for r in rows))
    planner_keys = list(planners) if planners is not None else list(dict.fromkeys(r["planner"] for r in rows))
    if not metric_keys or not planner_keys:
        raise ValueError("table_rows: no summary rows to draw")
    cell = {(r["planner"], r["metric"]): r for r in rows}
    ncols = max(1, min(ncols, len(metric_keys)))
    nrows = math.ceil(len(metric_keys) / ncols)
    fig = _figure((3.2 * ncols, 2.8 * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    colors = _colors(len(planner_keys))
    x = np.arange(len(planner_keys))
    for ax, m in zip(axes, metric_keys):
        found = [cell.get((p, m)) for p in planner_keys]
        if not any(found):
            raise KeyError(f"metrics: no row for metric {m!r}; metrics present: "
                           f"{sorted({r['metric'] for r in rows})}")
        v = np.array([c["value"] if c else math.nan for c in found])
        lo = np.array([c["lo"] if c else math.nan for c in found])
        hi = np.array([c["hi"] if c else math.nan for c in found])
        ok = np.isfinite(v)  # an undefined cell (n = 0) gets no bar, only its tick
        # error bars as distances from the value; an undefined end draws none
        err = np.nan_to_num(np.stack([v - lo, hi - v]), nan=0.0).clip(min=0.0)
        ax.bar(x[ok], v[ok], color=[c for c, o in zip(colors, ok) if o], yerr=err[:, ok], capsize=4,
               ecolor="black")
        ticks = [p if c is None or c["n"] is None else f"{p}\nn={c['n']}" for p, c in zip(planner_keys, found)]
        ax.set_xticks(x, ticks, fontsize=8)
        ax.set_xlim(-0.6, len(x) - 0.4)
        label = next((c["label"] for c in found if c), m)
        ax.set_title(label, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[len(metric_keys):]:
        ax.set_visible(False)
    return fig


def _is_num(v) -> bool:
    try:
        _f(v)
        return True
    except (TypeError, ValueError):
        return False


# --------------------------------------------------------------------------- trajectory


def covariance_ellipse(cov, n_std: float = 1.0) -> tuple[float, float, float]:
    """(semi-major, semi-minor [same unit as sqrt(cov)], angle [deg] of the major
    axis from +x towards +y) of the ``n_std``-σ ellipse of a 2x2 covariance.

    From the eigen-decomposition C = V diag(λ) Vᵀ: semi-axes n_std·sqrt(λ) along
    the eigenvectors. The angle is in data coordinates, as matplotlib's
    ``Ellipse`` expects (an inverted y axis flips it on screen consistently).
    """
    c = np.asarray(cov, dtype=float)
    if c.shape != (2, 2):
        raise ValueError(f"cov: expected shape (2, 2), got {c.shape}")
    c = 0.5 * (c + c.T)  # float32 predictions can be slightly asymmetric
    lam, vec = np.linalg.eigh(c)  # ascending
    lam = np.clip(lam, 0.0, None)
    major = vec[:, 1]
    angle = math.degrees(math.atan2(major[1], major[0]))
    angle = (angle + 90.0) % 180.0 - 90.0  # an axis, not a direction: (-90, 90]
    return n_std * math.sqrt(lam[1]), n_std * math.sqrt(lam[0]), angle


def _trajectory(result) -> Mapping[str, np.ndarray]:
    traj = getattr(result, "trajectory", None)
    if traj is None:
        raise ValueError("result.trajectory is None: run the closed loop with record=True")
    return traj


def _need(traj: Mapping, *keys: str) -> None:
    missing = [k for k in keys if traj.get(k) is None]
    if missing:
        raise ValueError(f"result.trajectory: missing {', '.join(missing)} (record=True records them)")


def _title(result) -> str:
    parts = [str(getattr(result, k)) for k in ("planner", "scene") if getattr(result, k, None) is not None]
    seed = getattr(result, "seed", None)
    return " ".join(parts) + (f" seed {seed}" if seed is not None else "")


def mode_names(traj: Mapping, K: int) -> list[str]:
    """The recorded predictor's names of its K modes ("mode k" where unknown)."""
    names = list(traj.get("mode_names") or ())
    return names if len(names) == K else [f"mode {k + 1}" for k in range(K)]


def draw_road(ax, centers: Sequence[float] = LANE_CENTERS, width: float = LANE_WIDTH) -> None:
    """Lane lines of a straight road along x: solid edges, dashed lane dividers."""
    edges = sorted({c - width / 2 for c in centers} | {c + width / 2 for c in centers})
    for j, y in enumerate(edges):
        outer = j in (0, len(edges) - 1)
        ax.axhline(y, color="0.3" if outer else "0.6", lw=1.2 if outer else 0.8, ls="-" if outer else "--",
                   zorder=0)


#: [m] the local window of a snapshot panel, along x relative to the ego (behind, ahead)
WINDOW = (-25.0, 45.0)


def draw_step(ax, traj: Mapping, s: int, horizon_steps: Sequence[int], n_std: float = 1.0,
              names: Optional[Sequence[str]] = None, paths: bool = True) -> None:
    """At control step ``s``: the ego and the agents (squares), their paths so far
    (with ``paths``), each agent's predicted modes (line style per mode, opacity
    growing with its probability) with ``n_std``-σ ellipses at ``horizon_steps``,
    and the ego's chosen plan (dashed black)."""
    _, Ellipse = _plt()
    ego, agents = np.asarray(traj["ego"]), np.asarray(traj["agents"])
    means, covs, probs, plan = (np.asarray(traj[k]) for k in ("pred_means", "pred_covs", "probs", "plan"))
    N, K = means.shape[1:3]
    colors, ls = _colors(N), ["-", "--", ":", "-."]
    if paths:
        ax.plot(ego[: s + 1, 0], ego[: s + 1, 1], "-", color="black", lw=1.5, alpha=0.5)
    ax.plot(plan[s, :, 0], plan[s, :, 1], "--", color="black", lw=1.2, alpha=0.9)
    ax.plot(ego[s, 0], ego[s, 1], "s", color="black", ms=6)
    for i in range(N):
        if paths:
            ok = np.isfinite(agents[: s + 1, i, :2]).all(-1)
            ax.plot(agents[: s + 1][ok, i, 0], agents[: s + 1][ok, i, 1], "-", color=colors[i], lw=1.2, alpha=0.5)
        ax.plot(agents[s, i, 0], agents[s, i, 1], "s", color=colors[i], ms=6)
        for k in range(K):
            p = float(probs[s, i, k])
            if not np.isfinite(p) or not np.isfinite(means[s, i, k]).all():
                continue
            a = 0.05 + 0.9 * min(max(p, 0.0), 1.0)  # faint for unlikely modes, never invisible
            ax.plot(means[s, i, k, :, 0], means[s, i, k, :, 1], ls[k % len(ls)], color=colors[i], alpha=a, lw=1)
            for t in horizon_steps:
                w, h, ang = covariance_ellipse(covs[s, i, k, t], n_std)
                # outlines with a light fill: metre-scale ellipses of neighbouring agents overlap
                ax.add_patch(Ellipse(tuple(means[s, i, k, t]), 2 * w, 2 * h, angle=ang, facecolor=colors[i],
                                     edgecolor=colors[i], alpha=a, lw=0.8, fill=False))
                ax.add_patch(Ellipse(tuple(means[s, i, k, t]), 2 * w, 2 * h, angle=ang, facecolor=colors[i],
                                     alpha=0.08 * a, lw=0))


def _legend_handles(ax, N: int, names: Sequence[str]) -> None:
    colors, ls = _colors(N), ["-", "--", ":", "-."]
    ax.plot([], [], "s", color="black", label="ego")
    ax.plot([], [], "--", color="black", lw=1.2, label="ego plan")
    for i in range(N):
        ax.plot([], [], "s", color=colors[i], label=f"vehicle {i + 1}")
    for k, name in enumerate(names):
        ax.plot([], [], ls[k % len(ls)], color="0.3", lw=1, label=name)


def local_limits(ax, traj: Mapping, s: int, lane_centers: Sequence[float], lane_width: float,
                 straight: bool = True) -> None:
    """A window around the ego at step ``s``, true proportions, y pointing down."""
    x, y = (float(v) for v in np.asarray(traj["ego"])[s, :2])
    if straight:
        half = lane_width / 2
        ax.set_xlim(x + WINDOW[0], x + WINDOW[1])
        ax.set_ylim(max(lane_centers) + half + 1, min(lane_centers) - half - 1)
    else:  # intersections: a square around the ego
        r = max(-WINDOW[0], WINDOW[1]) * 0.6
        ax.set_xlim(x - r, x + r)
        ax.set_ylim(y + r, y - r)
    ax.set_aspect("equal", adjustable="datalim" if not straight else "box")


def trajectory_plot(result, steps: Optional[Sequence[int]] = None, horizon_steps: Optional[Sequence[int]] = None,
                    n_std: float = 1.0, ax=None, lane_centers: Sequence[float] = LANE_CENTERS,
                    lane_width: float = LANE_WIDTH):
    """Snapshots of one recorded episode, y axis pointing down as in the frames.

    One panel per control step of ``steps`` (0..S-1; default three spread over
    the episode), each a window around the ego at that step in true proportions
    (:data:`WINDOW` along the road): the road, the paths so far (ego (S+1, 4),
    agents (S+1, N, 4)), the agents' predicted mode means (pred_means
    (S, N, K, T, 2)) with ``n_std``-σ ellipses of pred_covs at ``horizon_steps``
    (indices into T; default T/4, T/2, T-1), drawn with an opacity growing with
    the mode probability (probs (S, N, K)), and the ego's chosen plan (plan
    (S, T+1, 4)) dashed. Modes are named as the predictor names them
    (``mode_names``). With ``ax``, every step is drawn on that one axes instead.
    """
    traj = _trajectory(result)
    _need(traj, "ego", "agents", "pred_means", "pred_covs", "probs", "plan")
    means = np.asarray(traj["pred_means"])
    S, N, K, T = means.shape[:4]
    if steps is None:
        steps = sorted(set(np.linspace(0, max(S - 1, 0), min(3, S)).round().astype(int).tolist())) if S else []
    for s in steps:
        if not 0 <= s < S:
            raise ValueError(f"steps: {s} is outside 0..{S - 1} (control steps of this episode)")
    if horizon_steps is None:
        horizon_steps = sorted({max(T // 4 - 1, 0), T // 2 - 1, T - 1})
    names = mode_names(traj, K)
    straight = np.isfinite(float(getattr(result, "target_lane_y", 0.0) or 0.0))
    dt = float(getattr(result, "dt", 0.1) or 0.1)
    if ax is not None:
        draw_road(ax, lane_centers, lane_width)
        for s in steps:
            draw_step(ax, traj, s, horizon_steps, n_std, names, paths=s == steps[-1])
        _legend_handles(ax, N, names)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=7, ncol=N + 2 + K, frameon=False)
        ax.invert_yaxis()
        return ax.figure
    rows = max(len(steps), 1)
    fig = _figure((9, 2.1 * rows + 0.8) if straight else (4.2 * rows, 4.8))
    axes = fig.subplots(rows, 1, squeeze=False).ravel() if straight else fig.subplots(1, rows, squeeze=False).ravel()
    for a, s in zip(axes, steps):
        if straight:
            draw_road(a, lane_centers, lane_width)
        draw_step(a, traj, s, horizon_steps, n_std, names)
        local_limits(a, traj, s, lane_centers, lane_width, straight)
        a.set_title(f"t = {s * dt:.1f} s", fontsize=9)
        a.set_ylabel("y [m]")
        a.grid(alpha=0.2)
    axes[-1].set_xlabel("x [m]")
    _legend_handles(axes[-1], N, names)
    fig.legend(*axes[-1].get_legend_handles_labels(), loc="outside lower center", fontsize=7, ncol=N + 2 + K,
               frameon=False)
    fig.suptitle(f"{_title(result)}: predictions and plan", fontsize=10)
    return fig


# --------------------------------------------------------------------------- risk (Fig. 2)


def risk_figure(result, dt: float = 0.1, threshold: Optional[float] = None, ax=None):
    """Each mode's peak risk along the chosen plan vs time (risk (S, N, K)): one
    line per agent (colour) and mode (line style); ``threshold`` draws a
    horizontal line (e.g. the information cutoff τ on the raw scale)."""
    traj = _trajectory(result)
    _need(traj, "risk")
    risk = np.asarray(traj["risk"], dtype=float)
    S, N, K = risk.shape
    fig = None
    if ax is None:
        fig = _figure((7, 3.6))
        ax = fig.add_subplot()
    t = np.arange(S) * dt
    colors, ls = _colors(N), ["-", "--", ":", "-."]
    names = mode_names(traj, K)
    for i in range(N):
        for k in range(K):
            ax.plot(t, risk[:, i, k], ls[k % len(ls)], color=colors[i], lw=1.3, label=f"vehicle {i + 1}, {names[k]}")
    if threshold is not None:
        ax.axhline(threshold, color="red", lw=1, ls="-.", label=f"threshold {threshold:g}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("risk")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=max(1, K), loc="upper right")
    ax.set_title(f"{_title(result)}: mode risk", fontsize=10)
    return fig if fig is not None else ax.figure


# --------------------------------------------------------------------------- φ₂ belief (Fig. 4)


def weighted_moments(particles, log_weights) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and std per component: particles (..., M, D) and
    log_weights (..., M) (unnormalised) -> two arrays (..., D)."""
    x = np.asarray(particles, dtype=float)
    lw = np.asarray(log_weights, dtype=float)
    lw = lw - np.max(lw, axis=-1, keepdims=True)  # softmax without overflow
    w = np.exp(lw)
    w = w / w.sum(-1, keepdims=True)
    mean = np.einsum("...m,...md->...d", w, x)
    var = np.einsum("...m,...md->...d", w, (x - mean[..., None, :]) ** 2)
    return mean, np.sqrt(np.clip(var, 0.0, None))


def phi2_series(result) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(mean (S+1, N), std (S+1, N) or None) of φ₂ per step: from the recorded
    particles if there are any, else ``result.phi_mean`` (no std)."""
    traj = getattr(result, "trajectory", None) or {}
    if traj.get("particles") is not None and traj.get("log_weights") is not None:
        mean, std = weighted_moments(traj["particles"], traj["log_weights"])
        return mean[..., 1], std[..., 1]
    phi = getattr(result, "phi_mean", None)
    if phi is None or np.asarray(phi).size == 0:
        raise ValueError("result: no particles in the trajectory and no phi_mean to plot")
    return np.asarray(phi, dtype=float)[..., 1], None


def phi2_figure(results, dt: float = 0.1):
    """Posterior mean of φ₂ per vehicle vs time, a ±1 weighted-std band from the
    particles, and the true φ₂ (``agent_phi[:, 1]``) dashed; one panel per
    result (a single result or a list, e.g. probing next to no_probing)."""
    results = list(results) if isinstance(results, (list, tuple)) else [results]
    if not results:
        raise ValueError("results: expected at least one result")
    fig = _figure((4.6 * len(results), 3.4))
    axes = fig.subplots(1, len(results), squeeze=False, sharey=True).ravel()
    for ax, r in zip(axes, results):
        mean, std = phi2_series(r)
        steps, N = mean.shape
        t = np.arange(steps) * dt
        colors = _colors(N)
        true = getattr(r, "agent_phi", None)
        for i in range(N):
            ax.plot(t, mean[:, i], color=colors[i], lw=1.5, label=f"vehicle {i + 1}")
            if std is not None:
                ax.fill_between(t, mean[:, i] - std[:, i], mean[:, i] + std[:, i], color=colors[i], alpha=0.2, lw=0)
            if true is not None and i < len(true):
                ax.axhline(float(np.asarray(true)[i, 1]), color=colors[i], ls="--", lw=1)
        ax.set_xlabel("time [s]")
        ax.set_title(_title(r), fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("φ₂ (safety weight)")
    axes[0].plot([], [], "--", color="0.3", lw=1, label="true")
    axes[0].legend(fontsize=7, loc="best")
    return fig


# --------------------------------------------------------------------------- success vs time limit


def success_curve(curves: Mapping[str, Any], xlabel: str = "time to merge (s)",
                  marks: Sequence[float] = (), censor_ticks: bool = True):
    """Success as a function of the time limit: one step curve per arm of the
    cumulative incidence of success F(t) (collisions a competing event) with its
    confidence band shaded.

    Args:
        curves: {label: estimate}, each a ``CumulativeIncidence``
            (:mod:`torchprobe.evaluation.survival`: its ``step()`` gives ``x``,
            ``incidence``, ``lower``, ``upper``, the values from each x on, and
            ``complete``), or a mapping with those keys (optionally ``censored``:
            times to tick, and ``n``). A ``KaplanMeier``'s step (``survival``
            instead of ``incidence``) is drawn as 1 - S.
        xlabel: the time axis' label.
        marks: times [s] drawn as dotted vertical lines (the table's "success by" times).
        censor_ticks: a "|" on each curve at each censored episode's end.

    A curve with nobody left at risk (every episode succeeded or collided) is
    known from then on and is drawn on to the end of the longest one. The band
    is the estimate's as given: it has no width where the estimate is 0 or 100 %.
    """
    if not curves:
        raise ValueError("curves: expected at least one arm")
    fig = _figure((6.4, 4.0))
    ax = fig.subplots()
    steps = {label: (est.step() if hasattr(est, "step") else est) for label, est in curves.items()}
    x_end = max((float(np.asarray(st["x"], dtype=float)[-1]) for st in steps.values() if len(st["x"])), default=0.0)
    for (label, est), color in zip(curves.items(), _colors(len(curves))):
        step = steps[label]
        x = np.asarray(step["x"], dtype=float)
        if "incidence" in step:
            y = np.asarray(step["incidence"], dtype=float)
            lo, hi = np.asarray(step["lower"], dtype=float), np.asarray(step["upper"], dtype=float)
            complete = bool(step.get("complete", False))
        else:  # a Kaplan–Meier step: success by t = 1 - S
            y = 1.0 - np.asarray(step["survival"], dtype=float)
            lo, hi = 1.0 - np.asarray(step["upper"], dtype=float), 1.0 - np.asarray(step["lower"], dtype=float)
            complete = bool(y.size and y[-1] == 1.0)
        if x.size and complete and x[-1] < x_end:  # nothing left to happen
            x, y, lo, hi = (np.append(a, v) for a, v in ((x, x_end), (y, y[-1]), (lo, lo[-1]), (hi, hi[-1])))
        n = getattr(est, "n", None) if hasattr(est, "step") else est.get("n")
        ax.step(x, y, where="post", color=color, lw=1.6, label=label if n is None else f"{label} (n={n})")
        ax.fill_between(x, lo, hi, step="post", color=color, alpha=0.18, lw=0)
        cens = getattr(est, "censored", None) if hasattr(est, "step") else est.get("censored")
        if censor_ticks and cens is not None and len(cens) and x.size:
            c = np.asarray(cens, dtype=float)
            idx = np.clip(np.searchsorted(x, c, side="right") - 1, 0, x.size - 1)
            ax.plot(c, y[idx], "|", color=color, ms=7, mew=1.2)
    for t in marks:
        ax.axvline(float(t), color="0.5", ls=":", lw=0.9)
    ax.set_xlim(left=0.0)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success by t (cumulative incidence)")
    ax.set_title("Success as a function of the time limit", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return fig


# --------------------------------------------------------------------------- the estimator


def estimator_figure(arms: Mapping[str, Mapping[str, Any]], bins: int = 10):
    """How well the belief reads the drivers' types, per arm: a reliability diagram
    of P(defensive) at the merge step (left: the share of drivers that were
    defensive against the mean P(defensive) in each of ``bins`` equal-width bins,
    the marker's area the bin's count; the diagonal is a calibrated belief), and
    the share classified correctly over time (right).

    Args:
        arms: {label: dict(p=(k,), y=(k,) bool, t=(S,), share=(S,))}, from
            :func:`torchprobe.runner.estimation.merge_step_pairs` and
            :func:`~torchprobe.runner.estimation.classification_over_time`.
    """
    if not arms:
        raise ValueError("arms: expected at least one arm")
    fig = _figure((10.0, 4.0))
    cal, over = fig.subplots(1, 2)
    cal.plot([0, 1], [0, 1], color="0.6", ls="--", lw=1.0)
    edges = np.linspace(0.0, 1.0, bins + 1)
    for (label, a), color in zip(arms.items(), _colors(len(arms))):
        p, y = np.asarray(a["p"], float), np.asarray(a["y"], bool)
        if p.size:
            idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
            n = np.bincount(idx, minlength=bins)
            keep = n > 0
            mean_p = np.bincount(idx, weights=p, minlength=bins)[keep] / n[keep]
            freq = np.bincount(idx, weights=y.astype(float), minlength=bins)[keep] / n[keep]
            brier = float(np.mean((p - y) ** 2))
            cal.plot(mean_p, freq, "-", color=color, lw=1.2, label=f"{label} (Brier {brier:.3f}, n={p.size})")
            cal.scatter(mean_p, freq, s=12 + 200 * n[keep] / n.max(), color=color, alpha=0.7, lw=0)
        t, share = np.asarray(a["t"], float), np.asarray(a["share"], float)
        if t.size:
            over.plot(t, 100.0 * share, color=color, lw=1.4, label=label)
    cal.set_xlim(-0.02, 1.02)
    cal.set_ylim(-0.02, 1.02)
    cal.set_xlabel("P(defensive) at the merge step")
    cal.set_ylabel("share defensive")
    cal.set_title("Calibration", fontsize=10)
    cal.grid(alpha=0.3)
    cal.legend(fontsize=7, loc="upper left")
    over.axhline(50.0, color="0.6", ls=":", lw=0.9)
    over.set_ylim(0, 102)
    over.set_xlabel("time (s)")
    over.set_ylabel("drivers classified correctly (%)")
    over.set_title("Classification over time (episodes still running)", fontsize=10)
    over.grid(alpha=0.3)
    over.legend(fontsize=7, loc="lower right")
    return fig
