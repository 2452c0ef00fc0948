"""``torchprobe behaviour record | fit``: the belief's reward model fitted to what it scores.

Typical use (about 2 minutes on one core):

    torchprobe behaviour record --preset configs/eval_lane_change.yaml --set episodes=100 \\
        --out runs/behaviour/updates.npz
    torchprobe behaviour fit --data runs/behaviour/updates.npz --out runs/behaviour/fit.json

``fit`` prints the ``--set`` lines that make ``torchprobe eval`` / ``run`` use the
fitted model in the belief's update (:mod:`torchprobe.runner.behaviour_fit`).
This module imports no torch at the top, so ``--help`` is fast.
"""
from __future__ import annotations

import argparse
import json
import sys

from .cli import step_errors

DESCRIPTION = ("Record what the belief's update scores in closed loop, with the drivers' true φ, and fit the "
               "update's reward model (rationality λ, distance cap, feature scales) to it by maximum likelihood.")
EPILOG = """examples (about 2 minutes on one core):
  torchprobe behaviour record --preset configs/eval_lane_change.yaml --set episodes=100 \\
      --out runs/behaviour/updates.npz
  torchprobe behaviour fit --data runs/behaviour/updates.npz --out runs/behaviour/fit.json"""
_PARAMETERS = ("rationality", "distance_cap", "speed_scale", "lane_scale")  # behaviour_fit.PARAMETERS


def add_behaviour_command(sub) -> argparse.ArgumentParser:
    """Add ``behaviour {record, fit}`` to an argparse ``add_subparsers()`` object."""
    top = sub.add_parser("behaviour", help="record belief updates and fit the belief's reward model to them",
                         description=DESCRIPTION, epilog=EPILOG,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    top.set_defaults(func=lambda args: (top.print_help(), 2)[1])
    steps = top.add_subparsers(dest="behaviour_command", metavar="STEP")
    fmt = argparse.ArgumentDefaultsHelpFormatter

    p = steps.add_parser("record", formatter_class=fmt, help="run a preset's scenes and save every belief update",
                         description="Run one planner on an evaluation preset's scenes and seeds (one process, "
                                     "batch_size episodes a batch) and save each belief update's parts with the "
                                     "driver's true φ to one .npz.")
    p.add_argument("--out", required=True, help="the .npz to write, e.g. runs/behaviour/updates.npz")
    p.add_argument("--preset", default=None, help="evaluation preset (default: the embedded lane-change MC)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset field, e.g. --set episodes=100 (repeatable)")
    p.add_argument("--planner", default="probing", help="the planner that drives the ego")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_record)

    p = steps.add_parser("fit", formatter_class=fmt, help="fit the update's reward model to a recording",
                         description="Maximum likelihood of the free parameters on the training episodes; "
                                     "prints the mean log-likelihood per update and an offline type "
                                     "classification on the held-out episodes for the start and the fit, and "
                                     "the --set lines of the fit.")
    p.add_argument("--data", required=True, help="a recording from `torchprobe behaviour record`")
    p.add_argument("--free", default=",".join(_PARAMETERS),
                   help=f"comma-separated parameters to fit, of {', '.join(_PARAMETERS)}")
    p.add_argument("--val-fraction", type=float, default=0.3, help="fraction of the episodes held out")
    p.add_argument("--seed", type=int, default=0, help="seed of the split")
    p.add_argument("--preset", default=None, help="preset whose model is the start (default: the embedded one)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset field of the start model (repeatable)")
    p.add_argument("--out", default=None, help="write the figures and the fitted parameters as JSON here")
    p.set_defaults(func=_cmd_fit)
    return top


_user_errors = step_errors("behaviour", "behaviour_command")


@_user_errors
def _cmd_record(args) -> int:
    import time

    from .cli import check_output_file
    from .evaluation.config import load_eval_config
    from .runner.behaviour_fit import record_updates

    cfg = load_eval_config(args.preset, list(args.overrides))
    check_output_file(args.out)  # written at the end: a bad path must fail before the simulation
    t0 = time.perf_counter()
    n = len(cfg.seeds)

    def progress(done: int) -> None:
        if not args.quiet:
            print(f"{done}/{n} episodes, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    rec = record_updates(cfg.scene, cfg.planner_config(args.planner), cfg.seeds, cfg.loop, cfg.batch_size,
                         cfg.max_steps, progress)
    rec.save(args.out)
    print(f"wrote {args.out}: {len(rec)} updates of {len(set(zip(rec.episode, rec.agent)))} drivers in {n} "
          f"episodes ({cfg.scene}, {args.planner}, seeds {cfg.first_seed}-{cfg.first_seed + n - 1}) in "
          f"{time.perf_counter() - t0:.0f} s")
    return 0


@_user_errors
def _cmd_fit(args) -> int:
    from .cli import check_output_file
    from .evaluation.config import load_eval_config
    from .runner.behaviour_fit import ModelParams, UpdateRecord, fit, mean_log_likelihood, type_scores

    free = tuple(f.strip() for f in args.free.split(",") if f.strip())
    cfg = load_eval_config(args.preset, list(args.overrides))
    if args.out:
        check_output_file(args.out)
    rec = UpdateRecord.load(args.data)
    train, held = rec.split(args.val_fraction, args.seed)
    start = ModelParams.of(cfg.planner.effective_objective().behaviour, cfg.loop.belief)
    result = fit(train, start, free)
    types = cfg.loop.belief.type_means
    rows = []
    for label, params in (("start", start), ("fitted", result.params)):
        rows.append(dict(model=label, **vars(params), train_ll=mean_log_likelihood(train, params),
                         held_out_ll=mean_log_likelihood(held, params),
                         held_out_types=type_scores(held, params, types)))
    print(f"{len(train)} training updates ({len(set(train.episode))} episodes), {len(held)} held out "
          f"({len(set(held.episode))}); fitted {', '.join(free)} in {result.iterations} L-BFGS iterations, "
          f"{result.seconds:.1f} s")
    print("| model | λ | d_max (m) | speed scale | lane scale | log-lik / update, train | held out | "
          "held-out drivers classified (%) | Brier |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        t = r["held_out_types"]
        print(f"| {r['model']} | {r['rationality']:.4g} | {r['distance_cap']:.4g} | {r['speed_scale']:.4g} | "
              f"{r['lane_scale']:.4g} | {r['train_ll']:.4f} | {r['held_out_ll']:.4f} | {t['classified']:.1f} | "
              f"{t['brier']:.3f} |")
    if result.at_bound:
        print(f"at a bound of the fit (the data want them beyond it): {', '.join(result.at_bound)}")
    lines = result.params.set_lines()
    print("use the fit in the belief's update: " + " ".join(f"--set {s}" for s in lines))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump({"data": str(args.data), "free": list(free), "val_fraction": args.val_fraction,
                       "seed": args.seed, "iterations": result.iterations, "at_bound": list(result.at_bound),
                       "models": rows, "set": lines}, f,
                      indent=2)
    return 0
