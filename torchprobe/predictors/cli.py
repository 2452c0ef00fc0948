"""``torchprobe predictors record | train | bench``: the learned predictor's pipeline.

Typical use (a few minutes on 2 CPU cores)::

    torchprobe predictors record --episodes 300 --seed 0 --out runs/data/lane_change_train.npz
    torchprobe predictors train --data runs/data/lane_change_train.npz --logdir runs/predictor_train
    torchprobe predictors record --episodes 60 --seed 10000 --out runs/data/lane_change_test.npz
    torchprobe predictors bench --data runs/data/lane_change_test.npz --checkpoint runs/predictors/learned.pt \\
        --out-dir runs/predictor_bench --logdir runs/predictor_bench

``train`` writes ``runs/predictors/learned.pt`` by default; the shipped
checkpoint ``torchprobe/predictors/checkpoints/learned_lane_change.pt`` is
replaced only when ``--out`` names it.

Also ``python -m torchprobe.predictors.cli record ...``. The arguments are
defined in :mod:`torchprobe.cli` (which imports no torch, so ``--help`` is
fast); add the subcommands to another argparse parser with
:func:`add_predictor_commands`.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Optional

from ..cli import PREDICTORS_DESCRIPTION as _DESCRIPTION
from ..cli import PREDICTORS_EPILOG as _EPILOG
from ..cli import add_predictor_commands, add_predictor_steps, step_errors

__all__ = ["add_predictor_commands", "main"]


#: a bad recording or checkpoint, or a bad size: one line and exit code 2 (raised with --debug)
_user_errors = step_errors("predictors", "predictors_command")


@_user_errors
def _cmd_record(args) -> int:
    from ..cli import check_output_file
    from .recording import record

    check_output_file(args.out)  # written at the end: a bad path must fail before the simulation

    s = record(args.out, args.episodes, args.seed, scene=args.scene, history=args.history, horizon=args.horizon,
               lane_points=args.lane_points, progress=not args.quiet, workers=args.workers, duration=args.duration)
    print(f"wrote {s['path']}: {s['samples']} samples from {s['episodes']} episodes (seeds {args.seed}-"
          f"{args.seed + args.episodes - 1}; ego merged in {s['merged']}, crashed in {s['crashed']}) "
          f"in {s['seconds']:.1f} s")
    return 0


@_user_errors
def _cmd_train(args) -> int:
    from ..cli import check_output_file
    from .training import TrainConfig, train

    check_output_file(args.out)  # written at the end: a bad path must fail before training

    cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, val_fraction=args.val_fraction,
                      seed=args.seed, threads=args.threads, hidden=args.hidden, neighbours=args.neighbours,
                      wta_weight=args.wta_weight)
    m = train(args.data, args.out, cfg, logdir=args.logdir, progress=not args.quiet)
    size = os.path.getsize(args.out) / 1024
    print(f"wrote {args.out} ({size:.0f} KiB), epoch {m['epoch']} of {args.epochs}: "
          f"val minADE {m['val_min_ade']:.3f} m, "
          f"minFDE {m['val_min_fde']:.3f} m, miss rate {m['val_miss_rate']:.3f}, NLL {m['val_nll']:.3f} nats/step "
          f"({m['train_episodes']} train / {m['val_episodes']} val episodes, {m['train_samples']} / "
          f"{m['val_samples']} samples) in {m['train_seconds']:.0f} s")
    return 0


@_user_errors
def _cmd_bench(args) -> int:
    from ..cli import check_output_file
    from .benchmark import benchmark

    if args.out_dir:  # written at the end: a bad path must fail before the benchmark
        check_output_file(os.path.join(args.out_dir, "prediction_benchmark.md"))

    kwargs = {"learned": {"checkpoint": args.checkpoint}} if args.checkpoint else {}
    r = benchmark(args.data, tuple(args.predictors), out_dir=args.out_dir, logdir=args.logdir,
                  predictor_kwargs=kwargs, complete_only=not args.partial, progress=not args.quiet)
    if args.out_dir:
        print(f"\nwrote {os.path.join(args.out_dir, 'prediction_benchmark.md')} and .csv in {r['seconds']:.1f} s")
    return 0


def main(argv: Optional[list[str]] = None) -> int:
    """``python -m torchprobe.predictors.cli {record, train, bench} ...``"""
    from ..cli import dispatch

    parser = argparse.ArgumentParser(prog="python -m torchprobe.predictors.cli", description=_DESCRIPTION,
                                     epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_predictor_steps(parser.add_subparsers(dest="predictors_command", metavar="STEP"))
    return dispatch(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
