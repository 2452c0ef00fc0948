"""``torchprobe run``: one scene in closed loop, with its report.

Writes ``runs/<scene>__<planner>__<seed>__<time>/``:

    config.yaml       the fully resolved :class:`RunConfig`
    results.jsonl     one episode per line, flushed and fsync'd as each batch ends
    summary.md        per-episode table and the metrics with 95 % intervals
    tensorboard/      the dashboard (``tensorboard --logdir …``), GIFs of the
                      rendered episodes under ``tensorboard/<planner>/videos/``
    figures/          trajectory, risk (paper Fig. 2) and φ₂ (Fig. 4) PNGs of the
                      first episode

and prints the summary, the files and the command that opens the dashboard.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import yaml

from .config import CheckedConfig, ConfigError, PlannerConfig, load_config, to_dict
from .runner.config import LoopConfig


@dataclass(frozen=True)
class RunConfig(CheckedConfig):
    """One closed-loop run of a scene (presets: ``configs/scene_*.yaml``).

    scene: A.1, A.2, A.3, B.1, B.2, MC, or an intersection scene.
    seeds: "0", "0-9", "1,5,7".
    max_steps: stop each episode after this many 0.1 s steps (None: the scene's duration).
    batch_size: episodes stepped together (None: all).
    video_episodes: how many of the first episodes are rendered (GIF); 0: none.
    dashboard: write the TensorBoard dashboard and the figures.
    planner / loop: the planner's and the closed loop's configs.
    """

    scene: str = "A.2"
    seeds: str = "0"
    max_steps: Optional[int] = None
    batch_size: Optional[int] = None
    video_episodes: int = 1
    dashboard: bool = True
    # two initial guesses in closed loop: the warm start does most of the work (the same
    # outcomes as four in A.1, A.2, A.3 and B.2 at seed 0, measured, and again with the
    # scenes of the release that reproduced A.2: the same merges in all five; half the rows)
    planner: PlannerConfig = field(default_factory=lambda: PlannerConfig(guesses=("warm", "coast")))
    loop: LoopConfig = field(default_factory=LoopConfig)

    def check(self, path: str) -> None:
        try:
            parse_seeds(self.seeds)
        except ValueError as e:
            raise ConfigError(f"{path}.seeds: {e}") from None
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"{path}.max_steps: expected an integer >= 1 or null, got {self.max_steps}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"{path}.batch_size: expected an integer >= 1 or null, got {self.batch_size}")
        if self.video_episodes < 0:
            raise ConfigError(f"{path}.video_episodes: expected an integer >= 0, got {self.video_episodes}")


def parse_seeds(text: str) -> list[int]:
    """"0,3,7" or "0-9" (inclusive) or a mix, "0-2,10"; seeds are >= 0."""
    seeds: list[int] = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        lo, _, hi = part.partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()):
            raise ValueError(f"expected N, N-M or a comma list of them, got {part!r}")
        seeds.extend(range(int(lo), int(hi or lo) + 1))
    if not seeds:
        raise ValueError(f"no seed in {text!r}")
    return seeds


def _append(fh, rows: list[dict]) -> None:
    """Write ``rows`` as JSON lines to ``fh`` (unbuffered binary: nothing is left in a
    buffer to fail again on close), then fsync; an ``OSError`` names the file."""
    view = memoryview("".join(json.dumps(d) + "\n" for d in rows).encode("utf-8"))
    try:
        while view:
            view = view[fh.write(view):]  # a short write (the disk filling up) is followed by an error
        os.fsync(fh.fileno())
    except OSError as e:
        if e.filename is None:
            e.filename = fh.name
        raise


def run_scene(cfg: RunConfig, out_root: str | Path = "runs") -> tuple[Path, list]:
    """Run the episodes, write the run folder; returns (folder, EpisodeResults)."""
    from .runner import run_episodes

    seeds = parse_seeds(cfg.seeds)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    folder = Path(out_root) / f"{cfg.scene.replace('.', '')}__{cfg.planner.name}__{seeds[0]}__{stamp}"
    folder.mkdir(parents=True, exist_ok=False)
    (folder / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    # the first video_episodes seeds are rendered, in their own batch (frames are large)
    groups = [(seeds[:cfg.video_episodes], True), (seeds[cfg.video_episodes:], False)]
    step = cfg.batch_size or len(seeds)
    results = []
    path = folder / "results.jsonl"
    try:
        with open(path, "ab", buffering=0) as fh:
            for group, render in groups:
                for k in range(0, len(group), step):
                    batch = run_episodes(cfg.scene, cfg.planner, seeds=group[k:k + step], max_steps=cfg.max_steps,
                                         record=cfg.dashboard, render=render and cfg.dashboard, loop=cfg.loop)
                    _append(fh, [r.to_dict() for r in batch])
                    results.extend(batch)
    except OSError as e:  # e.g. disk full: say what the file holds
        from .cli import add_note

        add_note(e, f"{len(results)} of {len(seeds)} episodes were written to {path} before the error")
        raise
    results.sort(key=lambda r: seeds.index(r.seed))
    return folder, results


def write_report(folder: Path, cfg: RunConfig, results: list) -> dict:
    """summary.md, and with ``cfg.dashboard`` the dashboard and figures; returns
    {"summary": text, "files": [...], "tensorboard": command or None}."""
    from .evaluation.table import INTERSECTION_METRICS, LANE_CHANGE_METRICS, summarize

    from .envs.registration import is_intersection

    rows = [r.to_dict() for r in results]
    metrics = INTERSECTION_METRICS if is_intersection(cfg.scene) else LANE_CHANGE_METRICS
    table = summarize(rows, metrics)
    text = format_summary(rows) + "\n\n" + table.to_markdown()
    (folder / "summary.md").write_text(text + "\n")
    files = [folder / "results.jsonl", folder / "config.yaml", folder / "summary.md"]
    command = None
    if cfg.dashboard:
        from .report.tensorboard import tensorboard_command, write_dashboard

        dash = write_dashboard(folder / "tensorboard", results, config=to_dict(cfg), table_rows=table.records())
        files += list(dash.gifs) + list(dash.mp4s)
        command = tensorboard_command(folder / "tensorboard")
        try:
            from .report import figures
        except ImportError:  # the plots extra is missing: the dashboard said so
            figures = None
        if figures is not None and results[0].trajectory is not None:
            first = results[0]
            for name, fig in (("trajectory", figures.trajectory_plot(first)), ("risk", figures.risk_figure(first)),
                              ("phi2", figures.phi2_figure(first))):
                files.append(figures.save(fig, folder / "figures" / f"{name}.png"))
    return {"summary": text, "files": files, "tensorboard": command}


def format_summary(rows: list[dict]) -> str:
    head = ("| seed | success | collision | time to merge / cross [s] | merged ahead of | merged behind | "
            "final φ₂ per agent | min distance [m] | fallbacks | planner ms/step |")
    lines = [head, "|---:|---|---|---:|---:|---:|---|---:|---:|---:|"]
    for d in rows:
        ttm = d.get("time_to_cross") if d.get("time_to_cross") is not None else d.get("time_to_merge")
        phi = d.get("phi_mean") or []
        phi2 = ", ".join(f"{p[1]:.2f}" for p in phi[-1]) if phi else "-"
        lines.append(f"| {d['seed']} | {d['success']} | {d['collision']} | "
                     f"{'-' if ttm is None else f'{ttm:.1f}'} | {d.get('merged_ahead_of')} | "
                     f"{d.get('merged_behind')} | {phi2} | {d['min_distance']:.2f} | {d['fallbacks']} | "
                     f"{d['planner_ms']:.0f} |")
    return "\n".join(lines)


def add_run_command(sub) -> None:
    p = sub.add_parser(
        "run", help="run a scene in closed loop; writes results, a summary, a dashboard and a GIF under runs/",
        description="Run one scene (default: the lane change A.2 with the probing planner) in closed loop in "
                    "highway-env and write runs/<scene>__<planner>__<seed>__<time>/ with config.yaml, "
                    "results.jsonl, summary.md, tensorboard/ (with GIFs) and figures/.",
        epilog="examples:\n  torchprobe run\n  torchprobe run --config configs/scene_A1.yaml\n"
               "  torchprobe run --scene A.3 --set planner.name=no_probing --seeds 0-4\n"
               "  torchprobe run --set loop.reference.progress_weight=2 --print-config",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML preset, e.g. configs/scene_A2.yaml (default: embedded defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field, e.g. --set planner.name=no_probing or --set loop.predictor=glk "
                        "(repeatable)")
    p.add_argument("--scene", help="shortcut for --set scene=…: A.1, A.2, A.3, B.1, B.2, MC")
    p.add_argument("--seeds", help='shortcut for --set seeds=…, e.g. "0", "0-9", "1,5,7"')
    p.add_argument("--max-steps", type=int, help="shortcut for --set max_steps=… (0.1 s steps per episode)")
    p.add_argument("--out-dir", default="runs", help="parent folder of the run folder (default runs/)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args) -> int:
    overrides = list(args.overrides)
    # quoted, so that YAML reads "0" or "A.1" as the strings they are
    for key, value in (("scene", args.scene), ("seeds", args.seeds)):
        if value is not None:
            overrides.insert(0, f"{key}={json.dumps(str(value))}")
    if args.max_steps is not None:
        overrides.insert(0, f"max_steps={args.max_steps}")
    cfg = load_config(RunConfig, args.config, overrides)
    if args.print_config:
        print(yaml.safe_dump(to_dict(cfg), sort_keys=False))
        return 0
    from .cli import check_output_dir

    check_output_dir(args.out_dir)
    folder, results = run_scene(cfg, args.out_dir)
    try:
        report = write_report(folder, cfg, results)
    except OSError as e:
        from .cli import add_note

        add_note(e, f"writing the report of {folder}; its results.jsonl holds all {len(results)} episodes")
        raise
    print(report["summary"])
    print(f"\nrun folder: {folder}")
    for f in report["files"]:
        print(f"  {f}")
    if report["tensorboard"]:
        print(f"\nopen the dashboard:  {report['tensorboard']}")
    return 0
