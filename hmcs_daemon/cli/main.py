"""``hmcs``: one command with subcommands.

Each subcommand lives in ``hmcs_daemon/cli/<name>.py`` and provides ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Subcommand modules import heavy libraries
(rerun, serial) inside ``run`` so that ``hmcs --help`` stays fast and a missing optional
dependency breaks only its own command.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import logging
import sys

from drivers.errors import HMCSError
from hmcs_daemon.errors import UsageError

#: subcommand name -> module under hmcs_daemon.cli (order is the order in --help)
SUBCOMMANDS = {
    "run": "run",
    "replay": "replay",
    "record": "record",
    "simulate": "simulate",
    "fuse": "fuse",
    "export": "export",
    "calibrate": "calibrate",
    "ports": "ports",
    "bench": "bench",
}


def version() -> str:
    """The installed package's version (``unknown`` when run from a source tree that is not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("hmcs")
    except PackageNotFoundError:
        return "unknown"


def seconds(text: str) -> float:
    """argparse type of a duration: a positive, finite number of seconds."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and 0 < value <= 1e7):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds (at most 1e7), got {text!r}")
    return value


class _VersionAction(argparse.Action):
    """``--version``: the installed version, looked up only when asked (the package metadata lookup
    costs tens of milliseconds at every start otherwise)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"hmcs {version()}")
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``hmcs`` parser with every subcommand, or with subcommand ``only`` alone (what a run of
    that subcommand needs: the other modules, e.g. the simulator's scenarios, are not imported)."""
    parser = argparse.ArgumentParser(prog="hmcs", description="Inertial/magnetic human motion capture daemon. "
                                     "Start with `hmcs run` (the built-in demo: two simulated arm nodes).")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for debug, and the traceback of an error)")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        if only is not None and name != only:
            continue
        try:
            module = importlib.import_module(f"hmcs_daemon.cli.{module_name}")
        except ModuleNotFoundError as err:
            if err.name != f"hmcs_daemon.cli.{module_name}":
                raise
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv[0] if argv and argv[0] in SUBCOMMANDS else None)
    if not argv:  # `hmcs` alone: what it can do (the demo is `hmcs run`)
        parser.print_help()
        return 0
    args = parser.parse_args(argv)
    # a crash inside a native library (liblsl, the Rerun SDK, the compiled filter) prints the Python
    # stack of every thread on stderr instead of dying without a word
    try:
        faulthandler.enable()
    except (AttributeError, ValueError, OSError):  # stderr without a file descriptor (embedded, tests)
        pass
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not hasattr(args, "_run"):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UsageError as err:  # arguments or configuration rejected before anything started
        if args.verbose >= 2:
            raise
        print(f"hmcs {args.command}: error: {err}", file=sys.stderr)
        return 2
    except HMCSError as err:
        if args.verbose >= 2:
            raise
        print(f"hmcs {args.command}: error: {err}", file=sys.stderr)
        return 1
    except ValueError as err:
        # library functions reject bad arguments with ValueError naming the argument
        if args.verbose >= 2:
            raise
        print(f"hmcs {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
