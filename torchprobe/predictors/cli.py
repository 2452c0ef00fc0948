"""``torchprobe predictors record | train | bench``: the learned predictor's pipeline.

Typical use (a few minutes on 2 CPU cores)::

    torchprobe predictors record --episodes 300 --seed 0 --out runs/data/lane_change_train.npz
    torchprobe predictors train --data runs/data/lane_change_train.npz \\
        --out torchprobe/predictors/checkpoints/learned_lane_change.pt --logdir runs/predictor_train
    torchprobe predictors record --episodes 60 --seed 10000 --out runs/data/lane_change_test.npz
    torchprobe predictors bench --data runs/data/lane_change_test.npz --out-dir runs/predictor_bench \\
        --logdir runs/predictor_bench

Also ``python -m torchprobe.predictors.cli record ...``. Add the subcommands to
another argparse parser with :func:`add_predictor_commands`.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Optional

_DESCRIPTION = """\
Record trajectories from torchprobe's own highway-env lane-change scenes, train
the learned predictor on them, and compare predictors on held-out episodes.

  1. record  simulate episodes (scripted ego, reactive drivers) -> .npz
  2. train   fit the learned predictor on a recording -> checkpoint (.pt)
  3. bench   minADE / minFDE / miss rate / NLL of constant velocity, GLK and
             the learned model on another recording -> Markdown + CSV table

Record the benchmark set with seeds the training set did not use (e.g.
--seed 10000): episode e of a recording uses seed SEED + e.
"""

_EPILOG = """\
example (a few minutes on 2 CPU cores):
  torchprobe predictors record --episodes 300 --seed 0 --out runs/data/lane_change_train.npz
  torchprobe predictors train --data runs/data/lane_change_train.npz \\
      --out torchprobe/predictors/checkpoints/learned_lane_change.pt --logdir runs/predictor_train
  torchprobe predictors record --episodes 60 --seed 10000 --out runs/data/lane_change_test.npz
  torchprobe predictors bench --data runs/data/lane_change_test.npz --out-dir runs/predictor_bench
  tensorboard --logdir runs
"""


def _user_errors(fn):
    """Report a bad file or value (ValueError: a recording or checkpoint that does not
    fit, a bad size) as one line and exit code 2, from either entry point (with
    ``--debug``: raised). An ``OSError`` (a path that cannot be read or written) is
    reported the same way by :func:`torchprobe.cli.dispatch`."""

    def run(args) -> int:
        try:
            return fn(args)
        except ValueError as e:
            if getattr(args, "debug", False):
                raise
            print(f"torchprobe predictors {args.predictors_command}: error: {' '.join(str(e).split())}",
                  file=sys.stderr)
            return 2

    run.__name__ = run.__qualname__ = fn.__name__
    run.__doc__ = fn.__doc__
    return run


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


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: ...)" only where there is a default worth showing."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def add_predictor_commands(subparsers) -> argparse.ArgumentParser:
    """Add ``predictors {record, train, bench}`` to an argparse ``add_subparsers()`` object.

    Returns the ``predictors`` parser. Each leaf sets ``func`` (call ``args.func(args)``,
    which returns an exit code); ``predictors`` alone prints its help and sets a
    ``func`` that returns 2.
    """
    top = subparsers.add_parser("predictors",
                                help="record trajectories, train the learned predictor, benchmark predictors",
                                description=_DESCRIPTION, epilog=_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    top.set_defaults(func=lambda args: (top.print_help(), 2)[1])
    _add_steps(top.add_subparsers(dest="predictors_command", metavar="STEP"))
    return top


def _add_steps(sub) -> None:
    fmt = _Formatter

    p = sub.add_parser("record", formatter_class=fmt, help="simulate lane-change episodes and save agent trajectories",
                       description="Run the lane-change scene with a scripted ego (speed, merge time and "
                                   "steering drawn per episode; some never merge) and reactive drivers, and save "
                                   "every agent's "
                                   "history, candidate lanes and true future at every step to one .npz. Episode e "
                                   "uses seed SEED + e, so the same command gives the same file.")
    p.add_argument("--out", required=True, help="the .npz to write, e.g. runs/data/lane_change_train.npz")
    p.add_argument("--episodes", type=int, default=300, help="number of episodes (about 450 samples each)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; use a separate range for test sets")
    p.add_argument("--scene", default="MC",
                   help="lane-change preset: MC (randomised per seed), A.1, A.2, A.3, B.1, B.2")
    p.add_argument("--duration", type=float, default=None, help="episode length [s] (default: the scene's, 15 s)")
    p.add_argument("--history", type=int, default=10, help="H, history steps per sample (including now)")
    p.add_argument("--horizon", type=int, default=25, help="T, future steps per sample (0.1 s each)")
    p.add_argument("--lane-points", type=int, default=12, help="P, points per candidate lane (4 m apart)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes simulating in parallel, e.g. 2 on an idle 2-core machine "
                   "(the file does not depend on it)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("train", formatter_class=fmt, help="train the learned predictor on a recording",
                       description="Fit the learned predictor's MLP on a recording (episodes split into train / "
                                   "validation), with a progress bar and TensorBoard curves, and save the "
                                   "best-validation checkpoint. Use it with make_predictor('learned', "
                                   "checkpoint=OUT), or write it over the shipped one.")
    p.add_argument("--data", required=True, help="a recording from `torchprobe predictors record`")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    p.add_argument("--logdir", default=None, help="TensorBoard folder, e.g. runs/predictor_train (default: none)")
    p.add_argument("--epochs", type=int, default=30, help="passes over the training episodes")
    p.add_argument("--batch-size", type=int, default=512, help="samples per Adam step")
    p.add_argument("--lr", type=float, default=2e-3, help="AdamW learning rate (cosine-decayed to 5 %%)")
    p.add_argument("--val-fraction", type=float, default=0.15, help="fraction of episodes held out for validation")
    p.add_argument("--hidden", type=int, default=256, help="width of the two hidden layers")
    p.add_argument("--neighbours", type=int, default=2, help="nearest other agents the network sees")
    p.add_argument("--wta-weight", type=float, default=1.0, help="weight of the winner-takes-all loss term")
    p.add_argument("--seed", type=int, default=0, help="seed of the initialisation, shuffling and split")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("bench", formatter_class=fmt, help="compare predictors on recorded (held-out) episodes",
                       description="Feed every step of every recorded episode to each predictor in order (GLK "
                                   "keeps its Bayes state) and score the predicted mixtures against the true "
                                   "futures: minADE, minFDE over the modes, miss rate (minFDE > 2 m), NLL of the "
                                   "true future under the mixture, fallback rate. Prints a Markdown table.")
    p.add_argument("--data", required=True, help="a recording, e.g. one recorded with --seed 10000")
    p.add_argument("--predictors", nargs="+", default=["constant_velocity", "glk", "learned"],
                   help="registered predictor names")
    p.add_argument("--checkpoint", default=None, help="checkpoint of the learned predictor (default: the shipped one)")
    p.add_argument("--out-dir", default=None, help="write prediction_benchmark.md and .csv here")
    p.add_argument("--logdir", default=None, help="TensorBoard folder for the scalars predictor/<name>/<metric>")
    p.add_argument("--partial", action="store_true", help="also score samples whose future runs past the episode end")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bench)


def main(argv: Optional[list[str]] = None) -> int:
    """``python -m torchprobe.predictors.cli {record, train, bench} ...``"""
    from ..cli import dispatch

    parser = argparse.ArgumentParser(prog="python -m torchprobe.predictors.cli", description=_DESCRIPTION,
                                     epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_steps(parser.add_subparsers(dest="predictors_command", metavar="STEP"))
    return dispatch(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
