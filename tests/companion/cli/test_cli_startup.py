"""The command line starts fast: building the parser imports nothing heavy."""

from __future__ import annotations

import subprocess
import sys

import pytest

from support import ROOT

HEAVY = ("numpy", "scipy", "torch", "matplotlib", "cantools", "pymavlink", "serial", "can")


def _modules_after(code: str) -> list[str]:
    probe = "import sys\n" + code + f"\nprint(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT
    )
    return [m for m in out.stdout.strip().split(",") if m]


def test_parser_imports_nothing_heavy() -> None:
    assert _modules_after("from companion.cli.main import build_parser; build_parser()") == []


@pytest.mark.parametrize("command", ["--help", "run --help", "evaluate --help", "play --help"])
def test_help_imports_nothing_heavy(command: str) -> None:
    code = (
        "import contextlib, io\n"
        "from companion.cli.main import main\n"
        "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        f"    main({command.split()!r})"
    )
    assert _modules_after(code) == []
