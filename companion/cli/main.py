"""The ``companion`` command: one entry point, one subcommand per job.

Every expected failure (bad config, unreadable session, dead port) is a
:class:`~drivers.errors.CompanionError`: it is printed as one line on stderr and the command
exits 2, with no traceback; so is an OSError the machine answers with (a full disk, a path
that cannot be written). Anything else is a bug and keeps its traceback.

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
        "demo",
        help="simulate a session and run it through the drivers (the README's main job)",
        description="Simulate a 120 s dive as a recorded session, decode it through the "
        "drivers and the clock, run it through the whole bridge (engine and MAVLink) into a "
        "bench autopilot on 127.0.0.1, and plot the truth, the fixes and what the autopilot "
        "received. Writes OUT/session, OUT/inspect.json, OUT/bridge.json and "
        "OUT/trajectory.png.",
    )
    sp.add_argument(
        "--out", default="out/demo", help="where the demo session goes (default out/demo)"
    )
    sp.add_argument(
        "--quiet",
        action="store_true",
        help="only the errors against the reference and where the files went",
    )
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
    p.add_argument("-v", "--verbose", action="count", default=0, dest="verbose_top",
                   help=_VERBOSE_HELP)  # fmt: skip
    p.add_argument("-q", "--quiet", action="store_true", dest="quiet_top", help=_QUIET_HELP)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    for sp in sub.choices.values():
        _add_log_options(sp)
    return p


_VERBOSE_HELP = "more log: -v the bridge's debug messages, -vv every library's as well"
_QUIET_HELP = "warnings and errors only"


def _add_log_options(sp: argparse.ArgumentParser) -> None:
    """``-v``/``-q`` after any subcommand too (``companion run -v``), as users type them.

    A subcommand with its own ``--quiet`` (no progress output) keeps it, and ``-q`` is the same
    switch: quiet then means both no progress and warnings only.
    """
    sp.add_argument("-v", "--verbose", action="count", default=0, help=_VERBOSE_HELP)
    if "--quiet" in sp._option_string_actions:
        sp.add_argument("-q", action="store_true", dest="quiet", help="the same as --quiet")
    else:
        sp.add_argument("-q", "--quiet", action="store_true", help=_QUIET_HELP)


#: The project's own loggers: INFO by default (page URL, health changes, estimator, origin).
_OWN_LOGGERS = ("companion", "drivers", "models", "calib")


def configure_logging(verbose: int, quiet: bool) -> None:
    """INFO from the bridge and WARNING from libraries by default; ``-q`` warnings only,
    ``-v`` the bridge's DEBUG, ``-vv`` every library's DEBUG too."""
    if quiet:
        own, other = logging.WARNING, logging.WARNING
    elif verbose <= 0:
        own, other = logging.INFO, logging.WARNING
    elif verbose == 1:
        own, other = logging.DEBUG, logging.INFO
    else:
        own, other = logging.DEBUG, logging.DEBUG
    logging.basicConfig(level=other, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(other)
    for name in _OWN_LOGGERS:
        logging.getLogger(name).setLevel(own)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``companion`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.verbose = args.verbose_top + args.verbose
    args.quiet = args.quiet_top or args.quiet
    configure_logging(args.verbose, args.quiet)
    func: Handler = args.func
    try:
        return func(args)
    except CompanionError as e:
        text = str(e)
        own = f"{args.command}: "
        if text.startswith(own):  # the message names the command already
            text = text[len(own) :]
        print(f"companion {args.command}: error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except OSError as e:
        # What the machine refused (a full disk, /proc, no permission) is the environment's
        # answer, not a bug: one line naming the file, like every other expected failure.
        where = f"{e.filename}: " if e.filename else ""
        print(f"companion {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
