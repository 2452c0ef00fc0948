"""The ``torchprobe`` command.

Every subcommand's arguments are defined here or in a module that imports only
the standard library (``bench``, ``eval``), and each command's module is
imported when the command runs: ``torchprobe --help`` and ``torchprobe <command>
--help`` import neither torch nor numpy (tests/test_plugins.py checks it).
"""
from __future__ import annotations

import argparse
import os
import sys


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML preset (default: the embedded defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set objective.alpha3=0 (repeatable)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def _cmd_demo(args) -> int:
    from .config import DemoConfig, load_config, to_dict
    from .demo import format_demo, run_demo

    cfg = load_config(DemoConfig, args.config, args.overrides)
    if args.print_config:
        import yaml
        print(yaml.safe_dump(to_dict(cfg), sort_keys=False))
        return 0
    print(format_demo(run_demo(cfg), cfg))
    return 0


def _cmd_bench(args) -> int:
    from .bench.planner_bench import run_from_args

    if args.out:  # written after the (minutes-long) benchmark: a bad path must fail now, not then
        check_output_file(args.out)
    return run_from_args(args)


def check_output_dir(path) -> None:
    """Fail early, creating nothing, where folder ``path`` could not be created or
    used: it, or the nearest of its parents that exists, is not a folder
    (``NotADirectoryError`` naming it: clearer than ``mkdir``'s "File exists")."""
    import errno
    from pathlib import Path

    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(p))


def check_output_file(path) -> None:
    """Fail early (``OSError`` naming the path) where a file that a command writes at
    its end could not be created: its folder is created now (as the writer would),
    and the path must not be a folder. Call it before long work."""
    import errno
    from pathlib import Path

    p = Path(path)
    check_output_dir(p.parent)
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(p))
    if not os.access(p.parent, os.W_OK):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(p.parent))


def add_note(e: BaseException, note: str) -> BaseException:
    """``e.add_note(note)`` (also on Python 3.10): context that :func:`dispatch` prints
    on the same line as the error, e.g. how many episodes were saved."""
    notes = getattr(e, "__notes__", None)
    if notes is None:
        notes = []
        e.__notes__ = notes
    notes.append(note)
    return e


def user_error_message(e: BaseException) -> str | None:
    """The one line ``torchprobe: ...`` for a user error (a bad config value or
    file, a path that cannot be read or written, a damaged result file or
    checkpoint), or None for anything else, i.e. a bug, which keeps its traceback."""
    if isinstance(e, BrokenPipeError):  # handled by main
        return None
    config = sys.modules.get("torchprobe.config")  # not loaded: no ConfigError was raised
    if config is not None and isinstance(e, config.ConfigError):
        what = f"config error: {e}"
    elif isinstance(e, OSError):
        what = _os_error_message(e)
    elif isinstance(e, _loaded_types()):
        what = str(e)
    else:
        return None
    notes = [str(n) for n in getattr(e, "__notes__", None) or ()]
    return "torchprobe: " + "; ".join([what, *notes])


#: (module, class) of the other user errors; looked up only once their module is
#: loaded (if it is not, they were not raised), so the CLI does not import torch for them
USER_ERRORS = (("torchprobe.evaluation.store", "StoreError"),
               ("torchprobe.predictors.learned_model", "CheckpointError"),
               ("torchprobe.registry", "PluginError"))


def _loaded_types() -> tuple[type, ...]:
    mods = ((sys.modules.get(m), name) for m, name in USER_ERRORS)
    return tuple(getattr(m, name) for m, name in mods if m is not None and hasattr(m, name))


def _os_error_message(e: OSError) -> str:
    if e.strerror is None:  # OSError("text")
        return str(e)
    text = str(e.strerror)
    if e.filename is not None:
        text += f": {os.fsdecode(e.filename)}"
        if getattr(e, "filename2", None) is not None:
            text += f" -> {os.fsdecode(e.filename2)}"
    return text


def step_errors(group: str, step_attr: str):
    """A decorator for the steps of a command group (``torchprobe GROUP STEP``): a
    ValueError (a file or value that does not fit) is one line ``torchprobe GROUP STEP:
    error: ...`` on stderr and exit code 2, from any entry point; with ``--debug`` it is
    raised. An ``OSError`` is reported the same way by :func:`dispatch`."""

    def wrap(fn):
        def run(args) -> int:
            try:
                return fn(args)
            except ValueError as e:
                if getattr(args, "debug", False):
                    raise
                print(f"torchprobe {group} {getattr(args, step_attr, '')}: error: {' '.join(str(e).split())}",
                      file=sys.stderr)
                return 2

        run.__name__ = run.__qualname__ = fn.__name__
        run.__doc__ = fn.__doc__
        return run

    return wrap


def _lazy(module: str, name: str):
    """A command ``func`` that imports ``module`` (relative to this package) only
    when the command runs, and calls its function ``name`` with the arguments."""

    def run(args) -> int:
        import importlib

        return getattr(importlib.import_module(module, __package__), name)(args)

    run.__name__ = run.__qualname__ = name
    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchprobe",
        description="Batched motion planning under multimodal predictions with active probing.",
        epilog="A user error (a bad config value or file, a path that cannot be read or written, a damaged "
               "result file, a plug-in that cannot be imported) is one line on stderr and exit code 2; --debug "
               "shows its traceback instead. Plug-ins: --import MODULE (repeatable, before or after the "
               "command) imports a module that registers e.g. a predictor; installed packages may also offer "
               "predictors through the entry-point group torchprobe.predictors.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("demo", help="score candidate plans on a synthetic merge scene, printing each cost term")
    _add_config_args(p)
    p.set_defaults(func=_cmd_demo)
    from .bench.planner_bench import add_arguments as _add_bench_arguments  # stdlib-only import

    p = sub.add_parser("bench", help="planner benchmark: latency, throughput, peak memory, gap to IPOPT")
    _add_bench_arguments(p)
    p.set_defaults(func=_cmd_bench)
    add_predictor_commands(sub)
    add_run_command(sub)
    from .evaluation.cli import add_eval_command  # stdlib-only import

    add_eval_command(sub)
    from .behaviour_cli import add_behaviour_command  # stdlib-only import

    add_behaviour_command(sub)
    return parser


# --------------------------------------------------------------------------- torchprobe run

def add_run_command(sub) -> argparse.ArgumentParser:
    """Register ``run`` (:mod:`torchprobe.run_command`) on an ``add_subparsers()`` object."""
    p = sub.add_parser(
        "run", help="run a scene in closed loop; writes results, a summary, a dashboard and a GIF under runs/",
        description="Run one scene (default: the lane change A.2 with the probing planner) in closed loop in\n"
                    "highway-env and write runs/<scene>__<planner>__<seed>__<time>/ with config.yaml,\n"
                    "results.jsonl, summary.md, tensorboard/ (with GIFs) and figures/. Progress (steps,\n"
                    "episodes done, ETA) and the report's phases go to stderr (--no-progress: none).",
        epilog="examples:\n  torchprobe run\n  torchprobe run --config configs/scene_A1.yaml\n"
               "  torchprobe run --scene A.3 --set planner.name=no_probing --seeds 0-4\n"
               "  torchprobe run --set loop.reference.progress_weight=2 --print-config\n"
               "  torchprobe --import my_predictor.py run --set loop.predictor=stand_still",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML preset, e.g. configs/scene_A2.yaml (default: embedded defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field, e.g. --set planner.name=no_probing or --set loop.predictor=glk "
                        "(repeatable)")
    p.add_argument("--scene", help="shortcut for --set scene=…: A.1, A.2, A.3, B.1, B.2, MC")
    p.add_argument("--seeds", help='shortcut for --set seeds=…, e.g. "0", "0-9", "1,5,7"')
    p.add_argument("--max-steps", type=int, help="shortcut for --set max_steps=… (0.1 s steps per episode)")
    p.add_argument("--out-dir", default="runs", help="parent folder of the run folder (default runs/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or report phases on stderr")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=_lazy(".run_command", "_cmd_run"))
    return p


# --------------------------------------------------------------------------- torchprobe predictors

PREDICTORS_DESCRIPTION = """\
Record trajectories from torchprobe's own highway-env lane-change scenes, train
the learned predictor on them, and compare predictors on held-out episodes.

  1. record  simulate episodes (scripted ego, reactive drivers) -> .npz
  2. train   fit the learned predictor on a recording -> checkpoint (.pt),
             by default runs/predictors/learned.pt
  3. bench   minADE / minFDE / miss rate / NLL of constant velocity, GLK and
             the learned model on another recording -> Markdown + CSV table

Record the benchmark set with seeds the training set did not use (e.g.
--seed 10000): episode e of a recording uses seed SEED + e.
"""

#: the checkpoint ``predictors train`` writes unless --out says otherwise (never the shipped one)
DEFAULT_TRAIN_OUT = "runs/predictors/learned.pt"

PREDICTORS_EPILOG = f"""\
example (a few minutes on 2 CPU cores):
  torchprobe predictors record --episodes 300 --seed 0 --out runs/data/lane_change_train.npz
  torchprobe predictors train --data runs/data/lane_change_train.npz --logdir runs/predictor_train
  torchprobe predictors record --episodes 60 --seed 10000 --out runs/data/lane_change_test.npz
  torchprobe predictors bench --data runs/data/lane_change_test.npz --checkpoint {DEFAULT_TRAIN_OUT} \\
      --out-dir runs/predictor_bench
  tensorboard --logdir runs

train writes {DEFAULT_TRAIN_OUT} unless --out names another file; the
shipped checkpoint (torchprobe/predictors/checkpoints/learned_lane_change.pt,
used by make_predictor('learned') and bench without --checkpoint) is replaced
only when --out names it.
"""


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: ...)" only where there is a default worth showing."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def add_predictor_commands(subparsers) -> argparse.ArgumentParser:
    """Add ``predictors {record, train, bench}`` (:mod:`torchprobe.predictors.cli`)
    to an argparse ``add_subparsers()`` object.

    Returns the ``predictors`` parser. Each leaf sets ``func`` (call ``args.func(args)``,
    which returns an exit code); ``predictors`` alone prints its help and sets a
    ``func`` that returns 2.
    """
    top = subparsers.add_parser("predictors",
                                help="record trajectories, train the learned predictor, benchmark predictors",
                                description=PREDICTORS_DESCRIPTION, epilog=PREDICTORS_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    top.set_defaults(func=lambda args: (top.print_help(), 2)[1])
    add_predictor_steps(top.add_subparsers(dest="predictors_command", metavar="STEP"))
    return top


def add_predictor_steps(sub) -> None:
    """``record``, ``train`` and ``bench`` on an ``add_subparsers()`` object."""
    fmt = _DefaultsFormatter
    cmd = ".predictors.cli"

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
    p.set_defaults(func=_lazy(cmd, "_cmd_record"))

    p = sub.add_parser("train", formatter_class=fmt, help="train the learned predictor on a recording",
                       description="Fit the learned predictor's MLP on a recording (episodes split into train / "
                                   "validation), with a progress bar and TensorBoard curves, and save the "
                                   f"best-validation checkpoint to --out ({DEFAULT_TRAIN_OUT} by default). Use "
                                   "it with `torchprobe predictors bench --checkpoint OUT` or "
                                   "make_predictor('learned', checkpoint=OUT). The shipped checkpoint "
                                   "(torchprobe/predictors/checkpoints/learned_lane_change.pt) is replaced only "
                                   "when --out names it.")
    p.add_argument("--data", required=True, help="a recording from `torchprobe predictors record`")
    p.add_argument("--out", default=DEFAULT_TRAIN_OUT, help="checkpoint to write (.pt)")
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
    p.set_defaults(func=_lazy(cmd, "_cmd_train"))

    p = sub.add_parser("bench", formatter_class=fmt, help="compare predictors on recorded (held-out) episodes",
                       description="Feed every step of every recorded episode to each predictor in order (GLK "
                                   "keeps its Bayes state) and score the predicted mixtures against the true "
                                   "futures: minADE, minFDE over the modes, miss rate (minFDE > 2 m), NLL of the "
                                   "true future under the mixture, fallback rate. Prints a Markdown table.")
    p.add_argument("--data", required=True, help="a recording, e.g. one recorded with --seed 10000")
    p.add_argument("--predictors", nargs="+", default=["constant_velocity", "glk", "learned"],
                   help="registered predictor names")
    p.add_argument("--checkpoint", default=None,
                   help=f"checkpoint of the learned predictor, e.g. {DEFAULT_TRAIN_OUT} (default: the shipped one)")
    p.add_argument("--out-dir", default=None, help="write prediction_benchmark.md and .csv here")
    p.add_argument("--logdir", default=None, help="TensorBoard folder for the scalars predictor/<name>/<metric>")
    p.add_argument("--partial", action="store_true", help="also score samples whose future runs past the episode end")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_lazy(cmd, "_cmd_bench"))


# --------------------------------------------------------------------------- entry point and global flags

def main(argv: list[str] | None = None) -> int:
    try:
        return dispatch(build_parser(), argv)
    except BrokenPipeError:
        # output piped into e.g. `head`, which stopped reading: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


DEBUG_HELP = "show the traceback of a user error instead of its one-line message"
IMPORT_HELP = ("import MODULE first, e.g. a plug-in registering a predictor: a module on sys.path or in the "
               "current folder, or a .py file (repeatable; eval's workers import it too)")


def add_global_flags(parser: argparse.ArgumentParser, _depth: int = 0) -> None:
    """``--debug`` and ``--import MODULE`` on ``parser`` and on every subcommand's
    parser below it, so they may come before or after the subcommand. Idempotent.

    Each level keeps its ``--import`` values in its own attribute (``imports``,
    ``imports_1``, ...: a subparser's values replace its parent's same-named
    ones); :func:`plugin_specs` collects them in command-line order.
    """
    if "--debug" not in parser._option_string_actions:
        # below the top: SUPPRESS, so that a subcommand without the flag keeps the top's value
        parser.add_argument("--debug", action="store_true", help=DEBUG_HELP,
                            default=False if _depth == 0 else argparse.SUPPRESS)
    if "--import" not in parser._option_string_actions:
        parser.add_argument("--import", dest="imports" if _depth == 0 else f"imports_{_depth}", action="append",
                            metavar="MODULE", help=IMPORT_HELP, default=[] if _depth == 0 else argparse.SUPPRESS)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
                add_global_flags(sub, _depth + 1)


#: the former name of :func:`add_global_flags`
add_debug_flag = add_global_flags


def plugin_specs(args: argparse.Namespace) -> list[str]:
    """The ``--import`` values of every level, top level first."""
    levels = sorted((int(k.rpartition("_")[2]), v) for k, v in vars(args).items()
                    if k.startswith("imports_") and k.rpartition("_")[2].isdigit())
    out = list(getattr(args, "imports", None) or [])
    for _, values in levels:
        out.extend(values or [])
    return out


def dispatch(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, import the ``--import`` modules, run the chosen subcommand's ``func``.

    A user error (see :func:`user_error_message`: ConfigError, OSError, StoreError,
    CheckpointError, PluginError) is one line ``torchprobe: ...`` on stderr and
    exit code 2; with ``--debug`` it is raised, with its traceback. Anything else
    is a bug and keeps its traceback.
    """
    add_global_flags(parser)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        specs = plugin_specs(args)
        if specs:
            from .registry import import_plugins

            import_plugins(specs)
        return args.func(args)
    except Exception as e:
        message = None if getattr(args, "debug", False) else user_error_message(e)
        if message is None:
            raise
        print(message, file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
