"""What an evaluation leaves besides its tables: a TensorBoard dashboard of every
episode, a bar chart of the metrics with their intervals, and a few episodes
re-run with recording and rendering (trajectory plots, Fig. 2 / Fig. 4 figures,
GIFs) so that the numbers can be looked at.

Re-running is exact: an episode depends on its seed and configs only, so the
recorded episode is the one in the table (tests/runner checks determinism).
"""
from __future__ import annotations

from pathlib import Path

from ..config import to_dict
from .config import EvalConfig


def sample_episodes(cfg: EvalConfig) -> list:
    """The first ``cfg.video_episodes`` seeds of each planner, re-run recorded and rendered."""
    from ..runner import run_episodes

    seeds = cfg.seeds[: cfg.video_episodes]
    out = []
    for p in cfg.planners if seeds else ():
        out.extend(run_episodes(cfg.scene, cfg.planner_config(p), seeds=seeds, max_steps=cfg.max_steps,
                                record=True, render=True, loop=cfg.loop))
    return out


def write_eval_report(cfg: EvalConfig, folder: Path, rows: list[dict], table) -> list[Path]:
    """Dashboard under ``folder/tensorboard``, PNGs under ``folder/figures``; returns
    the files written (GIFs and PNGs; the event files are listed by TensorBoard)."""
    from ..report.tensorboard import write_dashboard
    from ..runner.metrics import result_from_dict

    samples = sample_episodes(cfg)
    sampled = {(r.planner, r.seed) for r in samples}
    # the stored line of a sampled episode is replaced by its recorded twin (same numbers, plus trajectories)
    results = [result_from_dict(d) for d in rows if (d["planner"], d["seed"]) not in sampled] + samples
    records = table.records() if table is not None else None
    configs = {p: to_dict(cfg.planner_config(p)) for p in cfg.planners}
    dash = write_dashboard(folder / "tensorboard", results, config=configs, table_rows=records)
    files: list[Path] = list(dash.gifs) + list(dash.mp4s)
    from ..report import figures

    try:
        if records:
            files.append(figures.save(figures.metric_bars(records), folder / "figures" / "metrics.png"))
        for r in samples:
            stem = f"{r.planner}_seed{r.seed}"
            files.append(figures.save(figures.trajectory_plot(r), folder / "figures" / f"trajectory_{stem}.png"))
            files.append(figures.save(figures.risk_figure(r), folder / "figures" / f"risk_{stem}.png"))
            files.append(figures.save(figures.phi2_figure(r), folder / "figures" / f"phi2_{stem}.png"))
    except ImportError as e:  # the plots extra is missing: the dashboard's scalars are still there
        print(f"torchprobe eval: no figures ({e})")
    return files
