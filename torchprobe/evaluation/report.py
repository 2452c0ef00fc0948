"""What an evaluation leaves besides its tables: a TensorBoard dashboard of every
episode (one sub-run per arm: the planner, or ``planner/predictor`` when
predictors are compared), a bar chart of the metrics with their intervals, the
success-by-time-limit curves (cumulative incidence, :mod:`.survival`), and a few
episodes re-run with recording and rendering (trajectory plots, Fig. 2 / Fig. 4
figures, GIFs) so that the numbers can be looked at.

Re-running is exact: an episode depends on its seed and configs only, so the
recorded episode is the one in the table (tests/runner checks determinism).
"""
from __future__ import annotations

from pathlib import Path

from ..config import to_dict
from . import survival
from .config import EvalConfig

#: The event time of the success curves, per metric set: (row key, axis label).
EVENT_TIME = {"lane_change": ("time_to_merge", "time to merge (s)"),
              "intersection": ("time_to_cross", "time to cross (s)")}


def sample_episodes(cfg: EvalConfig, progress: bool = False) -> list:
    """The first ``cfg.video_episodes`` seeds of each arm, re-run recorded and
    rendered (``progress``: a bar on stderr over their steps)."""
    from ..run_command import StepProgress, run_batch

    seeds = cfg.seeds[: cfg.video_episodes]
    out: list = []
    if not seeds:
        return out
    arms = cfg.arms
    with StepProgress(len(seeds) * len(arms), f"eval {cfg.scene} sample episodes", enabled=progress) as bar:
        for a in arms:
            out.extend(run_batch(cfg.scene, cfg.planner_config(a.planner), list(seeds), cfg.loop_config(a.predictor),
                                 max_steps=cfg.max_steps, record=True, render=True, progress=bar))
    return out


def success_curves(cfg: EvalConfig, rows: list[dict]) -> dict:
    """{arm label: :class:`survival.CumulativeIncidence`} of success (time to merge / cross),
    arms in config order (those with rows)."""
    key, _ = EVENT_TIME[cfg.metrics]
    present = {cfg.row_label(r) for r in rows}
    return survival.curves(rows, key, label_of=cfg.row_label,
                           labels=[a.label for a in cfg.arms if a.label in present])


def estimator_arms(cfg: EvalConfig, rows: list[dict]) -> dict:
    """{arm label: dict(p, y, t, share)} for :func:`figures.estimator_figure`, the
    arms whose episodes have drivers with types (none in the intersection)."""
    from ..runner import estimation

    out = {}
    for a in cfg.arms:
        mine = [r for r in rows if cfg.row_label(r) == a.label]
        p, y = estimation.merge_step_pairs(mine)
        if p.size:
            dt = float(mine[0].get("dt") or 0.1)
            t, share, _ = estimation.classification_over_time(mine, dt)
            out[a.label] = dict(p=p, y=y, t=t, share=share)
    return out


def _log_figure(log_dir: Path, tag: str, fig) -> None:
    """``fig`` as ``tag`` in the dashboard's root run (an event file of its own
    beside write_dashboard's: TensorBoard reads every file of a run folder)."""
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(log_dir=str(log_dir)) as w:
        w.add_figure(tag, fig, 0, close=False)


def write_eval_report(cfg: EvalConfig, folder: Path, rows: list[dict], table, phases=None) -> list[Path]:
    """Dashboard under ``folder/tensorboard``, PNGs under ``folder/figures``; returns
    the files written (GIFs and PNGs; the event files are listed by TensorBoard).
    ``phases``: a :class:`torchprobe.run_command.Phases` that reports each phase
    (sample episodes, dashboard with its videos, figures) on stderr."""
    from ..report.tensorboard import write_dashboard
    from ..run_command import Phases
    from ..runner.metrics import result_from_dict

    phases = phases if phases is not None else Phases("torchprobe eval", enabled=False)
    n_samples = len(cfg.seeds[: cfg.video_episodes]) * len(cfg.arms)
    with phases(f"sample episodes ({n_samples} re-run recorded and rendered)", own_output=True):
        samples = sample_episodes(cfg, progress=phases.enabled)
    sampled = {(r.planner, r.predictor, r.seed) for r in samples}
    # the stored line of a sampled episode is replaced by its recorded twin (same numbers, plus trajectories)
    results = [result_from_dict(d) for d in rows
               if (d["planner"], d.get("predictor"), d["seed"]) not in sampled] + samples
    records = table.records() if table is not None else None
    configs = {a.label: to_dict(cfg.planner_config(a.planner)) for a in cfg.arms}
    labels = [cfg.row_label(r) for r in results]
    videos = f", {len(samples)} video{'s' * (len(samples) != 1)}" if samples else ""
    with phases(f"dashboard ({len(results)} episode{'s' * (len(results) != 1)}{videos})"):
        dash = write_dashboard(folder / "tensorboard", results, config=configs, table_rows=records, labels=labels)
    files: list[Path] = list(dash.gifs) + list(dash.mp4s)
    missing = None
    with phases("figures"):
        try:
            from ..report import figures

            if records:
                files.append(figures.save(figures.metric_bars(records), folder / "figures" / "metrics.png"))
            curves = success_curves(cfg, rows)
            if any(km.n for km in curves.values()):
                fig = figures.success_curve(curves, xlabel=EVENT_TIME[cfg.metrics][1], marks=survival.SUCCESS_BY_S)
                _log_figure(folder / "tensorboard", "eval/success_curve", fig)
                files.append(figures.save(fig, folder / "figures" / "success_curve.png"))
            arms = estimator_arms(cfg, rows)
            if arms:
                fig = figures.estimator_figure(arms)
                _log_figure(folder / "tensorboard", "eval/estimator", fig)
                files.append(figures.save(fig, folder / "figures" / "estimator.png"))
            for r in samples:
                stem = f"{cfg.row_label(r).replace('/', '_')}_seed{r.seed}"
                files.append(figures.save(figures.trajectory_plot(r), folder / "figures" / f"trajectory_{stem}.png"))
                files.append(figures.save(figures.risk_figure(r), folder / "figures" / f"risk_{stem}.png"))
                files.append(figures.save(figures.phi2_figure(r), folder / "figures" / f"phi2_{stem}.png"))
        except ImportError as e:  # the plots extra is missing: the dashboard's scalars are still there
            missing = e
    if missing is not None:
        print(f"torchprobe eval: no figures ({missing})")
    return files
