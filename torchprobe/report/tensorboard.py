"""A TensorBoard dashboard of closed-loop results, one sub-run per planner.

``write_dashboard(log_dir, results)`` writes ``log_dir/<planner>/`` event files
(so TensorBoard overlays the planners' curves), ``log_dir/<planner>/hparams/``
(the hparams table across planners), ``log_dir/<planner>/videos/*.gif`` (and
``.mp4`` when imageio-ffmpeg is installed) and, with ``table_rows``, a
cross-planner ``log_dir/`` run. Open it with :func:`tensorboard_command`.

Tags (``{ep}`` = ``<scene>_seed<seed>``; agent i is 0-based, agent0 = the
trailing "vehicle 1"; φ components are named as in the paper, phi1 speed,
phi2 safety, phi3 path weight):

- ``eval/<metric>`` per episode (global step = episode index within the
  planner; NaN and inf values, e.g. time_to_merge without a merge or min_ttc
  of an episode that never closed in on an agent, are left out; min_gap and
  min_ttc are the body gap and time to collision of
  :mod:`torchprobe.runner.metrics`),
  ``eval/success_rate`` / ``eval/collision_rate`` over the episodes so far;
  ``belief/classified``, ``belief/brier``, ``belief/log_loss``,
  ``belief/time_to_classify``, ``belief/switch_delay`` (the estimator's
  metrics, :mod:`torchprobe.runner.estimation`);
  figures ``eval/trajectory/{ep}``; videos ``eval/video/{ep}`` (animated GIF)
  and ``eval/video/{ep}/frames`` (a few still frames); with ``table_rows`` in
  the root run ``eval/table`` (text) and ``eval/metric_bars`` (figure).
- ``planner/fallbacks``, ``planner/safety_interventions`` (steps the safety
  layer's braking fallback was used), ``planner/constraint_violation``,
  ``planner/planner_ms`` per episode; per control step of recorded episodes
  ``planner/a/{ep}`` [m/s²], ``planner/omega/{ep}`` [rad/s],
  ``planner/candidate/{ep}``, ``planner/fell_back/{ep}``,
  ``planner/safety_intervened/{ep}``, ``planner/info/vehicle{n}/{ep}``.
- ``belief/vehicle{n}/phi{d}/{ep}`` weighted particle histograms per step,
  ``belief/phi_hat/vehicle{n}/phi{d}/{ep}`` posterior means per step,
  ``belief/p_defensive/vehicle{n}/{ep}`` the belief's P(defensive) per step,
  ``belief/phi2/{ep}`` (paper Fig. 4); per episode ``belief/final_phi2/vehicle{n}``
  and ``belief/phi2_abs_error/vehicle{n}``.
- ``predictor/risk/{ep}`` (paper Fig. 2), ``predictor/probs/vehicle{n}/mode{k}/{ep}``.
- ``timing/planner_ms`` per episode; ``timing/<stage>_s`` and ``timing/wall_s``
  per distinct batch (global step = batch index).
- ``config``: the resolved config as YAML text.
- a custom-scalars layout in the root run (:func:`step_layout`; open
  :data:`DASHBOARD_URL`): per recorded episode its per-step curves, every
  planner's line in one chart.

Vehicles are numbered from 1, trailing first, as in the figures and the docs.

Figures and images need the ``plots`` extra; without it they are skipped
(listed in ``DashboardFiles.notes``) and the scalars / histograms are still written.
"""
from __future__ import annotations

import dataclasses
import math
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

from . import video as _video

EVAL_SCALARS = ("success", "collision", "time_to_merge", "time_to_cross", "gap_ahead", "gap_behind",
                "mean_speed", "mean_jerk", "mean_angular_jerk", "min_distance", "min_gap", "min_ttc", "duration")
PLANNER_SCALARS = ("fallbacks", "safety_interventions", "constraint_violation", "planner_ms")
HPARAM_METRICS = ("time_to_merge", "time_to_cross", "gap_ahead", "gap_behind", "mean_speed", "mean_jerk",
                  "mean_angular_jerk", "min_distance", "min_gap", "min_ttc", "fallbacks", "safety_interventions",
                  "constraint_violation", "planner_ms")


@dataclass
class DashboardFiles:
    """What :func:`write_dashboard` wrote.

    runs: planner -> its sub-run folder; event_files: the event files created by
    this call (hparams sub-runs included); gifs / mp4s: the video files;
    notes: what was skipped and why (e.g. no imageio-ffmpeg for MP4).
    """

    log_dir: Path
    runs: dict = field(default_factory=dict)
    event_files: list = field(default_factory=list)
    gifs: list = field(default_factory=list)
    mp4s: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def command(self) -> str:
        """The command that opens this dashboard."""
        return tensorboard_command(self.log_dir)


def tensorboard_command(log_dir: Union[str, Path]) -> str:
    """``tensorboard --logdir <dir> --host 127.0.0.1`` (the path shell-quoted)."""
    return f"tensorboard --logdir {shlex.quote(str(log_dir))} --host 127.0.0.1"


#: The page that opens on the per-step curves (the custom-scalars layout).
DASHBOARD_URL = "http://127.0.0.1:6006/#custom_scalars"


def step_layout(episodes: Sequence[str]) -> dict:
    """The custom-scalars layout: per recorded episode, one section of per-step
    charts, each chart with every planner's line (tags matched by regex)."""
    layout = {}
    for ep in episodes:
        e = re.escape(ep)
        layout[f"per step: {ep}"] = {
            "acceleration [m/s²] and yaw rate [rad/s]": ["Multiline", [rf"^planner/a/{e}$", rf"^planner/omega/{e}$"]],
            "φ̂₂ (safety weight) per vehicle": ["Multiline", [rf"^belief/phi_hat/vehicle\d+/phi2/{e}$"]],
            "P(defensive) per vehicle": ["Multiline", [rf"^belief/p_defensive/vehicle\d+/{e}$"]],
            "information gain per vehicle": ["Multiline", [rf"^planner/info/vehicle\d+/{e}$"]],
            "mode probabilities": ["Multiline", [rf"^predictor/probs/vehicle\d+/mode\d+/{e}$"]],
            "candidate reference": ["Multiline", [rf"^planner/candidate/{e}$"]],
            "fallbacks and safety interventions": ["Multiline", [rf"^planner/fell_back/{e}$",
                                                                 rf"^planner/safety_intervened/{e}$"]],
        }
    layout["per episode"] = {
        "success and collision rate": ["Multiline", [r"^eval/success_rate$", r"^eval/collision_rate$"]],
        "time to merge / cross [s]": ["Multiline", [r"^eval/time_to_merge$", r"^eval/time_to_cross$"]],
        "drivers' types: classified at merge [%]": ["Multiline", [r"^belief/classified$"]],
        "Brier score and log-loss of P(defensive)": ["Multiline", [r"^belief/brier$", r"^belief/log_loss$"]],
        "least gap [m]": ["Multiline", [r"^eval/min_gap$", r"^eval/min_distance$"]],
    }
    return layout


# --------------------------------------------------------------------------- helpers


def _safe_name(name: str) -> str:
    return re.sub(r"[^\w.\-]", "_", str(name)) or "_"


def _finite(v) -> Optional[float]:
    """float(v), or None for None / NaN / inf (TensorBoard would draw them as gaps or spikes)."""
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _episode_keys(results: Sequence) -> list[str]:
    """``<scene>_seed<seed>`` per result, ``_2``, ``_3``... on repeats (a planner may
    run one episode twice, e.g. with different batch companions)."""
    seen: dict[str, int] = {}
    keys = []
    for r in results:
        k = _safe_name(f"{r.scene}_seed{r.seed}")
        seen[k] = seen.get(k, 0) + 1
        keys.append(k if seen[k] == 1 else f"{k}_{seen[k]}")
    return keys


def _dt(r) -> float:
    return float(r.duration) / r.steps if r.steps else 0.1


def _plain(v: Any) -> Any:
    from ..config import to_dict

    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def config_markdown(config: Any) -> str:
    """A config dataclass, nested mapping or YAML text as a Markdown YAML block."""
    import yaml

    text = config if isinstance(config, str) else yaml.safe_dump(_plain(config), sort_keys=False)
    return f"```yaml\n{text.rstrip()}\n```"


def _planner_config(cfg: Any):
    """A PlannerConfig found in ``cfg`` (itself, one of its fields / values, or a
    ``planner:`` mapping), else None."""
    from ..config import ConfigError, PlannerConfig, from_dict

    if isinstance(cfg, PlannerConfig):
        return cfg
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        cfg = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if not isinstance(cfg, Mapping):
        return None
    for v in cfg.values():
        if isinstance(v, PlannerConfig):
            return v
    sub = cfg.get("planner")
    names = {f.name for f in dataclasses.fields(PlannerConfig)}
    for cand in ((sub,) if isinstance(sub, Mapping) else ()) + ((cfg,) if set(cfg) <= names else ()):
        try:
            return from_dict(PlannerConfig, dict(cand), "config.planner")
        except (ConfigError, TypeError, ValueError):
            pass
    return None


def _per_planner(config: Any, planners: Sequence[str]) -> dict:
    """{planner: its config}: ``config`` given per planner name, or one for all."""
    if isinstance(config, Mapping) and config and set(config) <= set(planners):
        return {p: config.get(p) for p in planners}
    return {p: config for p in planners}


def _plots():
    """(figures module, None) or (None, why) when matplotlib / Pillow is missing."""
    from importlib.util import find_spec

    if find_spec("PIL") is None:  # add_image / add_figure encode PNGs with Pillow
        return None, "figures and images skipped: Pillow is not installed (pip install torchprobe[plots])"
    try:
        from . import figures
        figures._plt()
        return figures, None
    except ImportError as e:
        return None, f"figures and images skipped: {e}"


# --------------------------------------------------------------------------- per planner


def _log_episodes(w, results: Sequence) -> None:
    from ..runner.estimation import ESTIMATOR_KEYS  # the estimator's metrics, as belief/{key}

    succ = coll = 0
    for idx, r in enumerate(results):
        for k in EVAL_SCALARS:
            v = _finite(getattr(r, k, None))
            if v is not None:
                w.add_scalar(f"eval/{k}", v, idx)
        succ += bool(r.success)
        coll += bool(r.collision)
        w.add_scalar("eval/success_rate", succ / (idx + 1), idx)
        w.add_scalar("eval/collision_rate", coll / (idx + 1), idx)
        for k in PLANNER_SCALARS:
            v = _finite(getattr(r, k, None))
            if v is not None:
                w.add_scalar(f"planner/{k}", v, idx)
        for k in ESTIMATOR_KEYS:
            v = _finite(getattr(r, k, None))
            if v is not None:
                w.add_scalar(f"belief/{k}", v, idx)
        ms = _finite(r.planner_ms)
        if ms is not None:
            w.add_scalar("timing/planner_ms", ms, idx)
        phi = np.asarray(r.phi_mean, dtype=float)
        true = np.asarray(r.agent_phi, dtype=float)
        if phi.ndim == 3 and phi.shape[0]:
            for i in range(phi.shape[1]):
                w.add_scalar(f"belief/final_phi2/vehicle{i + 1}", float(phi[-1, i, 1]), idx)
                if true.ndim == 2 and i < true.shape[0]:
                    w.add_scalar(f"belief/phi2_abs_error/vehicle{i + 1}", abs(float(phi[-1, i, 1] - true[i, 1])), idx)


def _log_timing(w, results: Sequence) -> None:
    batches: dict[str, Any] = {}
    for j, r in enumerate(results):
        batches.setdefault(r.batch_id or f"episode{j}", r)  # all episodes of a batch share one timing
    for b, r in enumerate(batches.values()):
        for k, v in sorted((r.timing or {}).items()):
            if _finite(v) is not None:
                w.add_scalar(f"timing/{k}", float(v), b)
        if _finite(r.wall_s) is not None:
            w.add_scalar("timing/wall_s", float(r.wall_s), b)


def _weighted_histogram(w, tag: str, x: np.ndarray, logw: np.ndarray, edges: np.ndarray, step: int) -> None:
    """A histogram of particles ``x (M,)`` weighted by their posterior weights
    (counts scaled to sum to M): unweighted counts would misstate the belief
    between resampling steps."""
    lw = logw - logw.max()
    p = np.exp(lw)
    p = p / p.sum() * x.size
    counts, _ = np.histogram(x, bins=edges, weights=p)
    w.add_histogram_raw(tag, min=float(x.min()), max=float(x.max()), num=float(x.size), sum=float((p * x).sum()),
                        sum_squares=float((p * x * x).sum()), bucket_limits=edges[1:].tolist(),
                        bucket_counts=counts.tolist(), global_step=step)


def _log_steps(w, r, ep: str, hist_every: Optional[int], figures) -> None:
    """Per control step quantities of one recorded episode."""
    traj = r.trajectory
    controls = traj.get("controls")
    if controls is not None:
        for s, (a, om) in enumerate(np.asarray(controls, dtype=float)):
            w.add_scalar(f"planner/a/{ep}", a, s)
            w.add_scalar(f"planner/omega/{ep}", om, s)
    for s, c in enumerate(np.asarray(r.candidate).reshape(-1)):
        w.add_scalar(f"planner/candidate/{ep}", int(c), s)
    for s, fb in enumerate(np.asarray(traj.get("fell_back", []), dtype=float).reshape(-1)):
        w.add_scalar(f"planner/fell_back/{ep}", fb, s)
    for s, si in enumerate(np.asarray(traj.get("safety_intervened", []), dtype=float).reshape(-1)):
        w.add_scalar(f"planner/safety_intervened/{ep}", si, s)
    info = traj.get("info")
    if info is not None:
        for (s, i), v in np.ndenumerate(np.asarray(info, dtype=float)):
            w.add_scalar(f"planner/info/vehicle{i + 1}/{ep}", v, s)
    phi = np.asarray(r.phi_mean, dtype=float)
    for (s, i, d), v in np.ndenumerate(phi):
        w.add_scalar(f"belief/phi_hat/vehicle{i + 1}/phi{d + 1}/{ep}", v, s)
    p_def = np.asarray(getattr(r, "p_defensive", np.zeros((0, 0))), dtype=float)
    if p_def.ndim == 2:
        for (s, i), v in np.ndenumerate(p_def):
            w.add_scalar(f"belief/p_defensive/vehicle{i + 1}/{ep}", v, s)
    parts, logw = traj.get("particles"), traj.get("log_weights")
    if parts is not None and logw is not None:
        parts, logw = np.asarray(parts, dtype=float), np.asarray(logw, dtype=float)
        S1, N, M, D = parts.shape
        every = hist_every or max(1, math.ceil(S1 / 50))  # ~50 histograms per series at most
        steps = sorted(set(range(0, S1, every)) | {S1 - 1})  # the final belief always
        for i in range(N):
            for d in range(D):
                lo, hi = float(parts[:, i, :, d].min()), float(parts[:, i, :, d].max())
                if hi - lo < 1e-6:
                    lo, hi = lo - 1e-3, hi + 1e-3
                edges = np.linspace(lo, hi, 31)  # one binning for all steps: shapes comparable over time
                for s in steps:
                    _weighted_histogram(w, f"belief/vehicle{i + 1}/phi{d + 1}/{ep}", parts[s, i, :, d], logw[s, i], edges, s)
    probs = traj.get("probs")
    if probs is not None:
        for (s, i, k), v in np.ndenumerate(np.asarray(probs, dtype=float)):
            w.add_scalar(f"predictor/probs/vehicle{i + 1}/mode{k + 1}/{ep}", v, s)
    if figures is None:
        return
    dt = _dt(r)
    if traj.get("risk") is not None:
        w.add_figure(f"predictor/risk/{ep}", figures.risk_figure(r, dt=dt), 0)
    w.add_figure(f"belief/phi2/{ep}", figures.phi2_figure(r, dt=dt), 0)
    if all(traj.get(k) is not None for k in ("pred_means", "pred_covs", "probs", "plan")) and r.steps:
        w.add_figure(f"eval/trajectory/{ep}", figures.trajectory_plot(r), 0)


def _log_video(w, r, ep: str, run_dir: Path, files: DashboardFiles, fps: float, scale: float, plots_ok: bool,
               annotate: bool = True) -> None:
    frames = _video.check_frames(r.trajectory["frames"], "trajectory['frames']")
    vdir = run_dir / "videos"
    files.gifs.append(_video.write_gif(frames, vdir / f"{ep}.gif", fps))
    if annotate and plots_ok and all(r.trajectory.get(k) is not None for k in ("pred_means", "plan")):
        from .annotate import annotated_frames

        frames = annotated_frames(r)  # the dashboard shows the annotated one
        files.gifs.append(_video.write_gif(frames, vdir / f"{ep}_annotated.gif", fps))
    if _video.mp4_available():
        files.mp4s.append(_video.write_mp4(frames, vdir / f"{ep}.mp4", fps))
    elif not any("mp4" in n for n in files.notes):
        files.notes.append("mp4 skipped: imageio-ffmpeg is not installed (pip install imageio-ffmpeg)")
    if not plots_ok:
        return
    # add_video needs moviepy 1.x; an image summary holding GIF bytes plays in TensorBoard's image tab
    from tensorboard.compat.proto.summary_pb2 import Summary

    data = _video.gif_bytes(frames, fps, scale)
    F, H, W, _ = frames.shape
    img = Summary.Image(height=max(1, round(H * scale)), width=max(1, round(W * scale)), colorspace=3,
                        encoded_image_string=data)
    w.file_writer.add_summary(Summary(value=[Summary.Value(tag=f"eval/video/{ep}", image=img)]), 0)
    pick = np.unique(np.linspace(0, F - 1, min(4, F)).round().astype(int))
    w.add_images(f"eval/video/{ep}/frames", frames[pick], 0, dataformats="NHWC")


def _hparams(results: Sequence, planner: str, all_cfgs: dict) -> dict:
    hp: dict[str, Any] = dict(planner=planner, predictor=",".join(sorted({str(r.predictor) for r in results})),
                              scenes=",".join(sorted({str(r.scene) for r in results})), episodes=len(results))
    found = {p: _planner_config(c) for p, c in all_cfgs.items()}
    pc = found.get(planner)
    # numbers only if every planner has them: the hparams table needs one key set
    if pc is not None and all(v is not None for v in found.values()):
        if pc.name != str(results[0].planner):  # one config for all: the name decides the effective weights
            pc = dataclasses.replace(pc, name=str(results[0].planner))
        obj = pc.effective_objective()
        hp.update(alpha1=obj.alpha1, alpha2=obj.alpha2, alpha3=obj.alpha3, horizon=obj.horizon,
                  iterations=pc.iterations, lr=pc.lr, guesses=len(pc.guesses))
    return hp


def _hparam_metrics(results: Sequence) -> dict:
    m = {"hparam/success_rate": float(np.mean([bool(r.success) for r in results])),
         "hparam/collision_rate": float(np.mean([bool(r.collision) for r in results]))}
    for k in HPARAM_METRICS:
        vals = [v for v in (_finite(getattr(r, k, None)) for r in results) if v is not None]
        if vals:
            m[f"hparam/{k}"] = float(np.mean(vals))
    return m


def _table_markdown(rows: Sequence[Mapping]) -> str:
    head = "| planner | metric | value | lo | hi | n |\n|---|---|---|---|---|---|"

    def num(v):
        f = _finite(v)
        return "–" if f is None else f"{f:.4g}"

    body = [f"| {r['planner']} | {r.get('label') or r['metric']} | {num(r['value'])} | {num(r['lo'])} | "
            f"{num(r['hi'])} | {r['n']} |" for r in rows if r.get("row", "summary") == "summary"]
    return "\n".join([head, *body])


# --------------------------------------------------------------------------- entry point


def write_dashboard(log_dir: Union[str, Path], results: Sequence, config: Any = None,
                    table_rows: Optional[Sequence[Mapping]] = None, videos: bool = True,
                    max_detailed: Optional[int] = 10, hist_every: Optional[int] = None, fps: float = 10.0,
                    video_scale: float = 0.5, annotate: bool = True,
                    labels: Optional[Sequence[str]] = None) -> DashboardFiles:
    """Write the dashboard of ``results`` (EpisodeResults of one or more planners).

    Args:
        log_dir: the root folder; one sub-run ``log_dir/<planner>/`` per planner.
        results: episodes, with or without recorded trajectories, in any order
            (the episode index of a planner's scalars follows this order).
        config: the resolved config (a config dataclass, nested mapping or YAML
            text), or a dict {planner name: its config}; logged as ``config``
            text; a PlannerConfig found in it adds the planners' effective
            weights (α1..α3, horizon, iterations...) to the hparams table.
        table_rows: long-format summary rows (see :func:`figures.metric_bars`):
            a table and a bar chart in the root run.
        videos: write GIF (and MP4) files of rendered episodes and log them.
        max_detailed: per planner, how many recorded episodes get per-step
            curves, histograms, figures and videos (None: all); the dashboard of a
            100-episode evaluation stays small.
        hist_every: belief histograms every this many steps (None: about 50 per episode).
        fps: video frame rate [1/s] (10 = real time at dt = 0.1 s).
        video_scale: size of the GIF logged to TensorBoard relative to the
            frames (the files beside keep full size).
        annotate: also write ``<episode>_annotated.gif``, each frame above a
            panel of the predictions, the plan and the belief
            (:mod:`torchprobe.report.annotate`), and log that one.
        labels: per result, the sub-run it goes in (default: its planner), e.g.
            ``planner/predictor`` arms; ``config`` may then be given per label.
    """
    from torch.utils.tensorboard import SummaryWriter

    results = list(results)
    if not results:
        raise ValueError("results: expected at least one EpisodeResult")
    root = Path(log_dir)
    root.mkdir(parents=True, exist_ok=True)
    before = set(root.rglob("events.out.tfevents.*"))
    files = DashboardFiles(log_dir=root)
    figures, why = _plots()
    if why:
        files.notes.append(why)
    groups: dict[str, list] = {}
    for r, lab in zip(results, labels if labels is not None else [str(r.planner) for r in results], strict=True):
        groups.setdefault(str(lab), []).append(r)
    cfgs = _per_planner(config, list(groups)) if config is not None else {p: None for p in groups}
    domain = {"planner": list(groups), "predictor": sorted({",".join(sorted({str(r.predictor) for r in g}))
                                                            for g in groups.values()}),
              "scenes": sorted({",".join(sorted({str(r.scene) for r in g})) for g in groups.values()})}
    # one metric set for every planner (NaN where undefined): the hparams table takes its columns from one run
    hp_metrics = {p: _hparam_metrics(g) for p, g in groups.items()}
    metric_keys = list(dict.fromkeys(k for m in hp_metrics.values() for k in m))
    stepped: list[str] = []
    for planner, group in groups.items():
        run_dir = root / _safe_name(planner)
        files.runs[planner] = run_dir
        keys = _episode_keys(group)
        with SummaryWriter(log_dir=str(run_dir)) as w:
            if cfgs[planner] is not None:
                w.add_text("config", config_markdown(cfgs[planner]), 0)
            _log_episodes(w, group)
            _log_timing(w, group)
            detailed = [(r, k) for r, k in zip(group, keys) if r.trajectory is not None]
            if max_detailed is not None and len(detailed) > max_detailed:
                files.notes.append(f"{planner}: per-step details for the first {max_detailed} of "
                                   f"{len(detailed)} recorded episodes (max_detailed)")
                detailed = detailed[:max_detailed]
            for r, k in detailed:
                _log_steps(w, r, k, hist_every, figures)
                if k not in stepped:
                    stepped.append(k)
                if videos and r.trajectory.get("frames") is not None:
                    _log_video(w, r, k, run_dir, files, fps, video_scale, figures is not None, annotate)
            metrics = {k: hp_metrics[planner].get(k, math.nan) for k in metric_keys}
            w.add_hparams(_hparams(group, planner, cfgs), metrics, hparam_domain_discrete=domain, run_name="hparams")
    with SummaryWriter(log_dir=str(root)) as w:
        w.add_custom_scalars(step_layout(stepped))
        if table_rows is not None:
            w.add_text("eval/table", _table_markdown(table_rows), 0)
            if figures is not None:
                w.add_figure("eval/metric_bars", figures.metric_bars(table_rows), 0)
    files.event_files = sorted(set(root.rglob("events.out.tfevents.*")) - before)
    return files
