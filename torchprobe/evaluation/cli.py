"""``torchprobe eval``: the Monte Carlo evaluation from the command line.

Registered on the main parser by :func:`add_eval_command`; also runnable as
``python -m torchprobe.evaluation.cli eval ...`` (the same parser, for tests
and for machines without the console script).
"""
from __future__ import annotations

import argparse
import shlex
import sys

DESCRIPTION = """\
Run every planner on the same Monte Carlo scenes and build the paper-style table.

Each (planner, seed) for seeds first_seed .. first_seed+episodes-1 is one
closed-loop episode; every planner runs the same seeds, hence the same scenes.
With --set predictors=[...] (two or more predictor names), each (planner,
predictor) pair is one arm, labelled planner/predictor, on those same seeds.
Episodes run in parallel worker processes (or Ray tasks), batch_size episodes
of one planner per batched planner call, and each finished batch is appended
to results.jsonl at once: an interrupted evaluation loses only the batches
that were running.
"""

EPILOG = """\
examples:
  # the full lane-change Monte Carlo (200 scenes x 3 planners), in a fixed folder
  torchprobe eval --preset configs/eval_lane_change.yaml --run-dir runs/mc_lane_change

  # a quick look: 10 scenes, fewer Adam iterations, 2 processes
  torchprobe eval --preset configs/eval_lane_change.yaml --set episodes=10 \\
      --set planner.iterations=20 --workers 2

  # predictors compared end to end: one arm per (planner, predictor), same seeds
  # (a plug-in's predictor too: torchprobe --import MODULE eval ...)
  torchprobe eval --preset configs/eval_lane_change.yaml --set 'planners=[probing]' \
      --set 'predictors=[glk_speed, learned, constant_velocity]'

  # on Ray: a private local Ray (one task per batch), or an existing cluster
  torchprobe eval --preset configs/eval_lane_change.yaml --backend ray
  torchprobe eval --preset configs/eval_lane_change.yaml --backend ray --set ray_address=auto

  # the config that would run, without running it
  torchprobe eval --preset configs/eval_lane_change.yaml --print-config

where results go:
  --run-dir DIR, else a new runs/<scene>__<planners>__<first_seed>__<time>/
  (under --out-root; <name>__<time>/ with --set name=...), holding:
    config.yaml    the resolved config
    results.jsonl  one episode per line, appended as each batch finishes
    table.md       the table (also printed; "success by 10/15/20/25 s":
                   cumulative incidence),
                   table.csv the same as data
    summary.json   table, episode counts, and the timing split (also printed)
    tensorboard/   the dashboard (every episode, one run per arm; the first
                   video_episodes seeds of each arm re-run recorded, with GIFs)
    figures/       metric bars with 95 % intervals, success vs time limit
                   (cumulative incidence, 95 % bands), sample trajectories, risk
                   (paper Fig. 2) and φ₂ (Fig. 4) plots

resuming:
  Run the same command again with --run-dir pointing at the run folder (the
  folder is printed when a run starts and when it is interrupted). Finished
  episodes are skipped; a finished evaluation only rebuilds its tables. The
  config must be the same as the saved one (an error lists the fields that
  differ), except name, batch_size, workers, backend and ray_address, which may
  change between sessions. Ctrl-C stops cleanly (exit code 130) and prints the
  command that resumes.
"""


def add_eval_command(sub) -> argparse.ArgumentParser:
    """Register ``eval`` on an ``argparse`` subparsers object; returns its parser."""
    p = sub.add_parser("eval", help="Monte Carlo evaluation of the planners on the same scenes, with tables "
                                    "(resumable, parallel)",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", metavar="YAML",
                   help="evaluation preset, e.g. configs/eval_lane_change.yaml or configs/eval_intersection.yaml "
                        "(default: the embedded defaults, the lane-change MC)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field (repeatable), e.g. --set episodes=20 "
                        "--set planner.iterations=20 --set planners=[probing,cc_mpc]")
    p.add_argument("--run-dir", metavar="DIR",
                   help="the run folder: created if new, resumed if it holds a run (default: a new "
                        "timestamped folder under --out-root)")
    p.add_argument("--out-root", default="runs", metavar="DIR",
                   help="parent of new timestamped run folders (default runs/)")
    p.add_argument("--backend", choices=("local", "ray"), help="same as --set backend=...")
    p.add_argument("--workers", type=int, metavar="N",
                   help="processes (0: one per core; 1: in this process, for debugging); same as --set workers=N")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=_cmd_eval)
    return p


def _resume_command(argv: list[str] | None, folder) -> str:
    """The command line that resumes: this one with ``--run-dir folder``."""
    args = list(sys.argv[1:] if argv is None else argv)
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
            continue
        if a == "--run-dir":
            skip = True
            continue
        if a.startswith("--run-dir="):
            continue
        out.append(a)
    if "eval" not in out:
        out.insert(0, "eval")
    return shlex.join(["torchprobe", *out, "--run-dir", str(folder)])


def _cmd_eval(args) -> int:
    import yaml

    from ..config import to_dict
    from .config import load_eval_config

    overrides = list(args.overrides)
    if args.backend is not None:
        overrides.append(f"backend={args.backend}")
    if args.workers is not None:
        overrides.append(f"workers={args.workers}")
    cfg = load_eval_config(args.preset, overrides)
    if args.print_config:
        print(yaml.safe_dump(to_dict(cfg), sort_keys=False), end="")
        return 0

    from ..cli import check_output_dir
    from .evaluate import EvalInterrupted, format_timing, run_evaluation

    check_output_dir(args.run_dir if args.run_dir is not None else args.out_root)  # a file in the way: now
    argv = getattr(args, "_argv", None)
    try:
        out = run_evaluation(cfg, args.run_dir, resume=True, progress=not args.no_progress,
                             runs_root=args.out_root)
    except EvalInterrupted as e:
        print(f"\ntorchprobe eval: interrupted; {e.done} of {e.total} episodes are saved in {e.folder}.\n"
              f"Resume with:\n  {_resume_command(argv, e.folder)}", file=sys.stderr)
        return 130
    if out.table is not None:
        print(out.table.to_markdown())
    print(format_timing(out.timing, out.episodes_run, out.episodes_skipped))
    print(f"\nrun folder: {out.folder}  (table.md, table.csv, summary.json, results.jsonl, config.yaml)")
    if cfg.dashboard:
        print(f"figures:    {out.folder / 'figures'}  (metric bars, success curve, sample trajectories, "
              f"Fig. 2 / Fig. 4)")
        print(f"open the dashboard:  tensorboard --logdir {out.folder / 'tensorboard'} --host 127.0.0.1")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m torchprobe.evaluation.cli eval ...`` (argv: without the program name)."""
    from ..cli import dispatch

    parser = argparse.ArgumentParser(prog="torchprobe")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_eval_command(sub)
    parser.set_defaults(_argv=argv)
    return dispatch(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
