"""Is the bridge that wrote a status file still running? (What ``companion status`` says first.)

A status file outlives its writer: after ``kill -9`` it keeps the last snapshot, after a clean
stop it says ``stopped``. Reading it as live would show every source ``ok`` on a dead bridge.
The writer's pid and its rewrite interval are in the file; from them, the file's age and
whether that pid still exists, :func:`assess` decides (pure: the caller reads the clock and
asks the OS).
"""

from __future__ import annotations

import datetime as _dt
import errno
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

State = Literal["running", "starting", "stopped", "stale", "gone"]

#: Ages below this are never stale (a status writer under load may lag a few intervals).
MIN_STALE_S = 5.0


@dataclass(frozen=True, slots=True)
class Liveness:
    """``state``: running / starting (no snapshot yet) / stopped (a clean stop wrote it) /
    stale (not rewritten for ``age_s``) / gone (its process no longer exists, e.g. a start
    that failed); ``line``: one sentence for people."""

    state: State
    age_s: float | None
    line: str

    @property
    def running(self) -> bool:
        return self.state == "running"


def pid_exists(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (one we may not signal counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except OSError as e:
        return e.errno == errno.EPERM
    return True


def stale_after_s(status: Mapping[str, Any], max_age_s: float | None = None) -> float:
    """How old the file may be before it is stale: ``max_age_s``, else three of the writer's
    intervals and at least :data:`MIN_STALE_S`."""
    if max_age_s is not None:
        return max_age_s
    interval = status.get("status_interval_s")
    if not isinstance(interval, int | float) or not interval > 0:
        interval = 1.0
    return max(3.0 * float(interval), MIN_STALE_S)


def assess(
    status: Mapping[str, Any],
    now_utc: _dt.datetime,
    alive: bool | None,
    max_age_s: float | None = None,
) -> Liveness:
    """The state of the bridge behind ``status`` at ``now_utc``; ``alive``: whether its pid
    exists (None: unknown, e.g. a file without a pid)."""
    age: float | None = None
    try:
        written = _dt.datetime.fromisoformat(str(status["updated_utc"]))
        if written.tzinfo is None:
            written = written.replace(tzinfo=_dt.UTC)
        age = (now_utc - written).total_seconds()
    except (KeyError, ValueError, TypeError, OverflowError):
        pass
    when = f"{age:.0f} s ago" if age is not None else "at an unknown time"
    if status.get("stopped"):
        return Liveness("stopped", age, f"stopped {when}: this is its last status, not live")
    if alive is False:
        return Liveness(
            "gone", age, f"its process (pid {status.get('pid')}) is gone; last status {when}"
        )
    limit = stale_after_s(status, max_age_s)
    if status.get("starting") and alive is not False and (age is None or age <= 60.0):
        return Liveness("starting", age, "starting: no snapshot yet (sources opening)")
    if age is None:
        return Liveness("stale", None, "the status file has no time: cannot tell if it is live")
    if age > limit:
        return Liveness(
            "stale", age, f"not updated for {age:.0f} s (more than {limit:g} s): hung or killed?"
        )
    return Liveness("running", age, f"running, updated {age:.1f} s ago")
