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
Progress goes to stderr (``--no-progress``: none): a bar over the episodes'
control steps with the episodes finished and an ETA, then one line per report
phase with its time (:class:`StepProgress`, :class:`Phases`, also used by
``torchprobe eval``).

The command's arguments are defined in :mod:`torchprobe.cli` (no torch import
for ``--help``); this module runs it.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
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


def check_predictor(name: str, path: str = "config.loop.predictor") -> None:
    """``ConfigError`` naming ``path`` (with a did-you-mean and the known names)
    unless predictor ``name`` is registered or an entry point of the group
    ``torchprobe.predictors`` provides it: checked before any folder is made."""
    from .predictors import PREDICTORS, find_predictor

    if find_predictor(name):
        return
    import difflib

    from .registry import PREDICTOR_GROUP, entry_point_names

    known = sorted(set(PREDICTORS) | set(entry_point_names(PREDICTOR_GROUP)))
    hint = difflib.get_close_matches(name, known, n=1)
    extra = f" (did you mean {hint[0]!r}?)" if hint else ""
    raise ConfigError(f"{path}: unknown predictor {name!r}{extra}; known: {', '.join(known)} (a plug-in's "
                      f"predictor: torchprobe --import MODULE ...)")


def run_scene(cfg: RunConfig, out_root: str | Path = "runs", progress: bool = False) -> tuple[Path, list]:
    """Run the episodes, write the run folder; returns (folder, EpisodeResults).
    ``progress``: a bar on stderr over the episodes' steps, with an ETA."""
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
    bar = StepProgress(len(seeds), f"run {cfg.scene} {cfg.planner.name}", enabled=progress)
    try:
        with bar, open(path, "ab", buffering=0) as fh:
            for group, render in groups:
                for k in range(0, len(group), step):
                    batch = run_batch(cfg.scene, cfg.planner, group[k:k + step], cfg.loop, max_steps=cfg.max_steps,
                                      record=cfg.dashboard, render=render and cfg.dashboard, progress=bar)
                    _append(fh, [r.to_dict() for r in batch])
                    results.extend(batch)
    except OSError as e:  # e.g. disk full: say what the file holds
        from .cli import add_note

        add_note(e, f"{len(results)} of {len(seeds)} episodes were written to {path} before the error")
        raise
    results.sort(key=lambda r: seeds.index(r.seed))
    return folder, results


# --------------------------------------------------------------------------- progress


class StepProgress:
    """A tqdm bar (stderr) over the control steps of ``episodes`` episodes, run in
    one or more batches by :func:`run_batch`: the ETA comes from the steps, the
    postfix says how many episodes have finished. An episode that ends early
    (a crash, a merge settled) counts all of its steps at once. The total is
    estimated from the step limits of the episodes seen (max_steps or the
    scene's duration). A context manager (closes the bar); ``enabled=False``:
    nothing is shown.
    """

    def __init__(self, episodes: int, desc: str, enabled: bool = True):
        from tqdm.auto import tqdm

        self.episodes = episodes
        self.enabled = enabled
        self.bar = tqdm(total=None, unit="step", desc=desc, disable=not enabled, file=sys.stderr,
                        dynamic_ncols=True, smoothing=0.1)
        self._done_steps = 0  # the steps of finished batches
        self._done_episodes = 0
        self._seen = 0  # episodes of finished batches and the current one
        self._seen_limit = 0  # sum of their step limits
        self._batch: list = []
        self._limits: list[int] = []
        self.n = 0  # steps counted so far (finished episodes: all of theirs)
        self.total: Optional[int] = None  # the estimate, once a batch has started
        self.finished = 0  # episodes finished

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.bar.close()

    @staticmethod
    def step_limit(loop, ep) -> int:
        """The most control steps episode ``ep`` of ``loop`` (a ClosedLoop) may run."""
        scene = getattr(ep.env.unwrapped, "scene", None)
        limit = getattr(scene, "duration_steps", None)
        if limit is None:  # an env without a scene config: its duration and policy frequency
            conf = getattr(ep.env.unwrapped, "config", {}) or {}
            limit = round(float(conf.get("duration", 0)) * float(conf.get("policy_frequency", 1)))
        if loop.max_steps is not None:
            limit = min(limit, loop.max_steps) if limit else loop.max_steps
        return max(int(limit or 0), 1)

    def start_batch(self, loop) -> None:
        """After ``loop.reset``: its episodes are the current batch."""
        self._batch = list(loop.episodes)
        self._limits = [self.step_limit(loop, ep) for ep in self._batch]
        self._seen += len(self._batch)
        self._seen_limit += sum(self._limits)
        per_episode = self._seen_limit / max(self._seen, 1)
        self.total = self._done_steps + sum(self._limits) + round(per_episode * (self.episodes - self._seen))
        self.bar.total = self.total
        self.update()
        self.bar.refresh()

    def update(self) -> None:
        """After a control step of the current batch (drawn at tqdm's own pace)."""
        steps = sum(lim if ep.done else min(ep.steps, lim) for ep, lim in zip(self._batch, self._limits))
        self._show(self._done_steps + steps, self._done_episodes + sum(bool(ep.done) for ep in self._batch))

    def end_batch(self) -> None:
        """After the current batch has ended."""
        self._done_steps += sum(self._limits)
        self._done_episodes += len(self._batch)
        self._batch, self._limits = [], []
        self._show(self._done_steps, self._done_episodes)
        self.bar.refresh()

    def _show(self, n: int, finished: int) -> None:
        self.finished = finished
        self.bar.set_postfix_str(f"{finished}/{self.episodes} episodes done", refresh=False)
        self.bar.update(n - self.n)
        self.n = n


def run_batch(scene: str, planner_cfg, seeds, loop_cfg=None, *, max_steps: Optional[int] = None,
              record: bool = True, render: bool = False, progress: Optional[StepProgress] = None) -> list:
    """``runner.run_episodes(scene, planner_cfg, seeds, loop_cfg, ...)`` as one
    batch, reporting each control step to ``progress``; the same episodes."""
    from .runner import ClosedLoop

    if render:
        from .report.video import ensure_runtime_dir

        ensure_runtime_dir()  # before pygame starts: SDL warns on every run otherwise
    if progress is None:
        return ClosedLoop(scene, planner_cfg, loop_cfg, record=record, render=render).run(seeds, max_steps)

    class _Reporting(ClosedLoop):
        def reset(self, seeds, max_steps=None) -> None:
            super().reset(seeds, max_steps)
            progress.start_batch(self)

        def step(self) -> bool:
            more = super().step()
            progress.update()
            return more

    out = _Reporting(scene, planner_cfg, loop_cfg, record=record, render=render).run(seeds, max_steps)
    progress.end_batch()
    return out


class Phases:
    """The report's phases on stderr, one line each with its time::

        phases = Phases("torchprobe run", enabled=True)
        with phases("dashboard"):
            ...

    prints ``torchprobe run: dashboard ... 12.3 s``. A phase with output of its
    own (a progress bar) passes ``own_output=True``: its line comes when it ends.
    ``times`` holds each phase's seconds.
    """

    def __init__(self, prefix: str, enabled: bool = True, file=None):
        self.prefix, self.enabled = prefix, enabled
        self.file = file
        self.times: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str, own_output: bool = False):
        out = self.file or sys.stderr
        if self.enabled and not own_output:
            print(f"{self.prefix}: {name} ...", end="", file=out, flush=True)
        t0 = time.perf_counter()
        ok = False
        try:
            yield
            ok = True
        finally:
            dt = self.times[name] = time.perf_counter() - t0
            if self.enabled:
                text = f"{dt:.1f} s" if ok else f"failed after {dt:.1f} s"
                if own_output:
                    print(f"{self.prefix}: {name}: {text}", file=out, flush=True)
                else:
                    print(f" {text}", file=out, flush=True)


def write_report(folder: Path, cfg: RunConfig, results: list, progress: bool = False) -> dict:
    """summary.md, and with ``cfg.dashboard`` the dashboard and figures; returns
    {"summary": text, "files": [...], "tensorboard": command or None}.
    ``progress``: one stderr line per phase, with its time."""
    from .evaluation.table import INTERSECTION_METRICS, LANE_CHANGE_METRICS, summarize

    from .envs.registration import is_intersection

    phases = Phases("torchprobe run", enabled=progress)
    with phases("summary"):
        rows = [r.to_dict() for r in results]
        metrics = INTERSECTION_METRICS if is_intersection(cfg.scene) else LANE_CHANGE_METRICS
        table = summarize(rows, metrics)
        text = format_summary(rows) + "\n\n" + table.to_markdown()
        (folder / "summary.md").write_text(text + "\n")
    files = [folder / "results.jsonl", folder / "config.yaml", folder / "summary.md"]
    command = None
    if cfg.dashboard:
        from .report.tensorboard import tensorboard_command, write_dashboard

        videos = sum(r.trajectory is not None and r.trajectory.get("frames") is not None for r in results)
        with phases(f"dashboard ({videos} video{'s' * (videos != 1)})" if videos else "dashboard"):
            dash = write_dashboard(folder / "tensorboard", results, config=to_dict(cfg),
                                   table_rows=table.records())
        files += list(dash.gifs) + list(dash.mp4s)
        command = tensorboard_command(folder / "tensorboard")
        try:
            from .report import figures
        except ImportError:  # the plots extra is missing: the dashboard said so
            figures = None
        if figures is not None and results[0].trajectory is not None:
            first = results[0]
            with phases("figures"):
                for name, make in (("trajectory", figures.trajectory_plot), ("risk", figures.risk_figure),
                                   ("phi2", figures.phi2_figure)):
                    files.append(figures.save(make(first), folder / "figures" / f"{name}.png"))
    return {"summary": text, "files": files, "tensorboard": command}


def _vehicle(index) -> str:
    """A result's 0-based agent index as the vehicle number the figures and the
    dashboard show (from 1); '-' for none (-1 or missing)."""
    return "-" if index is None or int(index) < 0 else f"vehicle {int(index) + 1}"


def format_summary(rows: list[dict]) -> str:
    head = ("| seed | success | collision | time to merge / cross [s] | merged ahead of | merged behind | "
            "final φ₂ per vehicle | min distance [m] | fallbacks | planner ms/step |")
    lines = [head, "|---:|---|---|---:|---:|---:|---|---:|---:|---:|"]
    for d in rows:
        ttm = d.get("time_to_cross") if d.get("time_to_cross") is not None else d.get("time_to_merge")
        phi = d.get("phi_mean") or []
        phi2 = ", ".join(f"{p[1]:.2f}" for p in phi[-1]) if phi else "-"
        lines.append(f"| {d['seed']} | {d['success']} | {d['collision']} | "
                     f"{'-' if ttm is None else f'{ttm:.1f}'} | {_vehicle(d.get('merged_ahead_of'))} | "
                     f"{_vehicle(d.get('merged_behind'))} | {phi2} | {d['min_distance']:.2f} | {d['fallbacks']} | "
                     f"{d['planner_ms']:.0f} |")
    return "\n".join(lines)


def add_run_command(sub):
    """Register ``run`` on an ``add_subparsers()`` object (its arguments are
    defined in :func:`torchprobe.cli.add_run_command`)."""
    from .cli import add_run_command as add

    return add(sub)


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

    check_predictor(cfg.loop.predictor)
    check_output_dir(args.out_dir)
    progress = not getattr(args, "no_progress", False)
    folder, results = run_scene(cfg, args.out_dir, progress=progress)
    try:
        report = write_report(folder, cfg, results, progress=progress)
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
