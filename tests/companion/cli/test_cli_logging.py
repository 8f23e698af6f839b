"""``-v`` / ``-q`` where users type them, and INFO from the bridge by default."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterator

import pytest

from companion.cli.main import build_parser, configure_logging, main


@pytest.fixture
def restore_levels() -> Iterator[None]:
    names = ("", "companion", "drivers", "models", "calib")
    saved = {n: logging.getLogger(n).level for n in names}
    yield
    for n, level in saved.items():
        logging.getLogger(n).setLevel(level)


@pytest.mark.parametrize(
    ("argv", "verbose", "quiet"),
    [
        (["run", "--config", "x.toml"], 0, False),
        (["run", "-v", "--config", "x.toml"], 1, False),  # was "unrecognized arguments: -v"
        (["run", "--config", "x.toml", "-vv"], 2, False),
        (["-v", "run", "--config", "x.toml"], 1, False),
        (["run", "-q", "--config", "x.toml"], 0, True),
        (["replay", "s", "-q"], 0, True),  # replay's own --quiet: -q is the same switch
        (["replay", "s", "--quiet"], 0, True),
        (["-q", "status", "--file", "f"], 0, True),
    ],
)
def test_log_options_after_any_subcommand(argv: list[str], verbose: int, quiet: bool) -> None:
    args = build_parser().parse_args(argv)
    assert args.verbose_top + args.verbose == verbose
    assert (args.quiet_top or args.quiet) is quiet


def test_every_subcommand_takes_v_and_q() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        assert {"-v", "-q"} <= set(sp._option_string_actions), name


@pytest.mark.usefixtures("restore_levels")
@pytest.mark.parametrize(
    ("verbose", "quiet", "own", "library"),
    [
        (0, False, logging.INFO, logging.WARNING),  # the default: page URL, health changes
        (1, False, logging.DEBUG, logging.INFO),
        (2, False, logging.DEBUG, logging.DEBUG),
        (0, True, logging.WARNING, logging.WARNING),
    ],
)
def test_levels(verbose: int, quiet: bool, own: int, library: int) -> None:
    configure_logging(verbose, quiet)
    ours = logging.getLogger("companion.service.run")
    theirs = logging.getLogger("can.interfaces.slcan")
    assert ours.getEffectiveLevel() == own
    assert theirs.getEffectiveLevel() == library


@pytest.mark.usefixtures("restore_levels")
def test_a_subcommand_with_v_runs(capsys: pytest.CaptureFixture[str]) -> None:
    """``companion status -v --file F`` is accepted and works (here: no such file, exit 2)."""
    rc = main(["status", "-v", "--file", "/nonexistent/status.json"])
    assert rc != 0
    assert "unrecognized arguments" not in capsys.readouterr().err
    assert logging.getLogger("companion").getEffectiveLevel() == logging.DEBUG
