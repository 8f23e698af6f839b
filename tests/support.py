"""What tests of every layer share: the repository's paths, a poll-with-deadline in place of
fixed sleeps, and simulated dives made once per test session.

Fixed sleeps make a test slow on a fast machine and flaky on a loaded one; ``wait_until`` returns
as soon as the condition holds and fails with what it last saw when it never does.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

#: The repository's root, its test data and its docs (test files live one or two levels down).
ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
DOCS = ROOT / "docs"

T = TypeVar("T")

#: ``simulated_session(duration_s=, seed=, scenario=, depth_m=, overrides=)`` (tests/conftest.py).
SessionFactory = Callable[..., Path]


def poll(
    probe: Callable[[], T], ok: Callable[[T], bool], timeout_s: float, interval_s: float = 0.05
) -> T:
    """Call ``probe`` until ``ok`` holds for its value; return that value.

    Raises AssertionError naming the last value seen when ``timeout_s`` passes first.
    """
    t_end = time.monotonic() + timeout_s
    while True:
        value = probe()
        if ok(value):
            return value
        if time.monotonic() >= t_end:
            raise AssertionError(f"not reached within {timeout_s:g} s; last seen: {value!r}")
        time.sleep(interval_s)


def read_json(path: Path) -> dict[str, Any]:
    """A JSON object file another process is rewriting (a status file): {} while it is missing
    or half written, so a :func:`poll` on it simply tries again."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return dict(value) if isinstance(value, dict) else {}


def wait_until(ok: Callable[[], object], timeout_s: float, interval_s: float = 0.05) -> None:
    """Wait until ``ok()`` is truthy (AssertionError after ``timeout_s``)."""
    poll(ok, bool, timeout_s, interval_s)


def eventually(ok: Callable[[], object], timeout_s: float, interval_s: float = 0.05) -> bool:
    """Like :func:`wait_until`, for tests that assert the outcome themselves: True when ``ok()``
    held within ``timeout_s``."""
    try:
        wait_until(ok, timeout_s, interval_s)
    except AssertionError:
        return False
    return True


#: The fields of a plausible ``$VNYMR`` line (yaw, pitch, roll, mag, accel, gyro).
VNYMR_FIELDS = ("+100.949", "-007.330", "+000.715", "-00.0049", "-00.2449", "+00.5397",
                "-01.258", "-00.100", "-09.701", "-00.000018", "+00.001122", "-00.000551")  # fmt: skip


def vnymr(**changes: str) -> bytes:
    """A ``$VNYMR`` line with fields replaced by name (yaw, pitch, ..., gz), checksummed."""
    from drivers.codecs.framing import nmea_xor

    names = ["yaw", "pitch", "roll", "mx", "my", "mz", "ax", "ay", "az", "gx", "gy", "gz"]
    fields = list(VNYMR_FIELDS)
    for k, v in changes.items():
        fields[names.index(k)] = v
    body = ("VNYMR," + ",".join(fields)).encode()
    return b"$" + body + b"*%02X" % nmea_xor(body) + b"\r\n"
