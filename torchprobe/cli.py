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

    return run_from_args(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchprobe",
        description="Batched motion planning under multimodal predictions with active probing.",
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


def dispatch(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, run the chosen subcommand's ``func``; a config error is one line and exit code 2."""
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"torchprobe: config error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
