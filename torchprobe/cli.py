"""The ``torchprobe`` command."""
from __future__ import annotations

import argparse
import os
import sys

from .config import ConfigError, DemoConfig, load_config, to_dict


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML preset (default: the embedded defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set objective.alpha3=0 (repeatable)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def _cmd_demo(args) -> int:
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
    if isinstance(e, ConfigError):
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
               ("torchprobe.predictors.learned_model", "CheckpointError"))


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchprobe",
        description="Batched motion planning under multimodal predictions with active probing.",
        epilog="A user error (a bad config value or file, a path that cannot be read or written, a damaged "
               "result file) is one line on stderr and exit code 2; --debug shows its traceback instead.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("demo", help="score candidate plans on a synthetic merge scene, printing each cost term")
    _add_config_args(p)
    p.set_defaults(func=_cmd_demo)
    from .bench.planner_bench import add_arguments as _add_bench_arguments  # stdlib-only import

    p = sub.add_parser("bench", help="planner benchmark: latency, throughput, peak memory, gap to IPOPT")
    _add_bench_arguments(p)
    p.set_defaults(func=_cmd_bench)
    from .predictors.cli import add_predictor_commands  # stdlib-only import

    add_predictor_commands(sub)
    from .run_command import add_run_command

    add_run_command(sub)
    from .evaluation.cli import add_eval_command

    add_eval_command(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        return dispatch(build_parser(), argv)
    except BrokenPipeError:
        # output piped into e.g. `head`, which stopped reading: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


DEBUG_HELP = "show the traceback of a user error instead of its one-line message"


def add_debug_flag(parser: argparse.ArgumentParser, _top: bool = True) -> None:
    """``--debug`` on ``parser`` and on every subcommand's parser below it, so it may
    come before or after the subcommand. Idempotent."""
    if "--debug" not in parser._option_string_actions:
        # below the top: SUPPRESS, so that a subcommand without the flag keeps the top's value
        parser.add_argument("--debug", action="store_true", help=DEBUG_HELP,
                            default=False if _top else argparse.SUPPRESS)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
                add_debug_flag(sub, _top=False)


def dispatch(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, run the chosen subcommand's ``func``.

    A user error (see :func:`user_error_message`: ConfigError, OSError, StoreError,
    CheckpointError) is one line ``torchprobe: ...`` on stderr and exit code 2;
    with ``--debug`` it is raised, with its traceback. Anything else is a bug and
    keeps its traceback.
    """
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return args.func(args)
    except Exception as e:
        message = None if getattr(args, "debug", False) else user_error_message(e)
        if message is None:
            raise
        print(message, file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
