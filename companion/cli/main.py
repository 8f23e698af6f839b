"""The ``companion`` command: one entry point, one subcommand per job.

Every expected failure (bad config, unreadable session, dead port) is a
:class:`~drivers.errors.CompanionError`: it is printed as one line on stderr and the command
exits 2, with no traceback. Anything else is a bug and keeps its traceback.

Building the parser imports nothing heavy (no numpy, scipy, torch or matplotlib): each handler
imports what its command needs when it runs, so ``companion --help`` answers at once.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from companion import __version__
from companion.cli.research_cmds import add_calibrate, add_evaluate, add_train
from companion.cli.service_cmds import add_run, add_status
from companion.cli.session_cmds import add_export, add_inspect, add_play, add_record, add_replay
from companion.cli.simulate import add_simulate
from companion.cli.smooth_cmds import add_smooth
from companion.fusion.names import ESTIMATORS
from drivers.errors import CompanionError

Handler = Callable[[argparse.Namespace], int]


def _add_demo(sub: Any) -> None:
    sp = sub.add_parser(
        "demo", help="simulate a session and run it through the drivers (the README's main job)"
    )
    sp.add_argument(
        "--out", default="out/demo", help="where the demo session goes (default out/demo)"
    )
    sp.add_argument("--quiet", action="store_true")
    sp.add_argument(
        "--estimator",
        default=None,
        choices=ESTIMATORS,
        help="the online estimator (default: the bundled engine's)",
    )
    sp.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from companion.cli.demo import run_demo

    return run_demo(Path(args.out), quiet=args.quiet, estimator=args.estimator)


#: Every subcommand, in the order ``--help`` lists them.
SUBCOMMANDS: tuple[Callable[[Any], None], ...] = (
    _add_demo,
    add_record,
    add_inspect,
    add_replay,
    add_export,
    add_play,
    add_simulate,
    add_train,
    add_calibrate,
    add_evaluate,
    add_smooth,
    add_run,
    add_status,
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand (kept in one place for --help)."""
    p = argparse.ArgumentParser(
        prog="companion",
        description="Underwater navigation bridge: drivers on one clock, fusion, MAVLink to ArduSub.",
    )
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``companion`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    func: Handler = args.func
    try:
        return func(args)
    except CompanionError as e:
        print(f"companion {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
