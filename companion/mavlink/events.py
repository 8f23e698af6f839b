"""What the MAVLink adapter reports: one event kind per thing that happened, and the throttle
for the events a peer can repeat at will.

The policy objects (:mod:`~companion.mavlink.schedule`, :mod:`~companion.mavlink.peer`,
:mod:`~companion.mavlink.commands`) return these events instead of writing them anywhere, so
they can be checked without a link; :class:`~companion.mavlink.adapter.MavlinkAdapter`
collects them and hands them out from ``poll``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class EventKind(enum.Enum):
    """What :meth:`MavlinkAdapter.poll` reports."""

    LINK_UP = "link_up"
    LINK_DOWN = "link_down"
    AUTOPILOT_REBOOTED = "autopilot_rebooted"
    ORIGIN_SET_SENT = "origin_set_sent"
    ORIGIN_ESTABLISHED = "origin_established"
    ORIGIN_MISMATCH = "origin_mismatch"
    ORIGIN_CHANGED = "origin_changed"
    ORIGIN_FAILED = "origin_failed"
    STATUSTEXT = "statustext"
    POSITION_ACCEPTED = "position_accepted"
    POSITION_NOT_ACCEPTED = "position_not_accepted"
    STALE = "stale"
    FRESH = "fresh"
    COMMAND_RESULT = "command_result"
    AUTOPILOT_IMPOSTOR = "autopilot_impostor"
    ORIGIN_REJECTED = "origin_rejected"
    ORIGIN_REFUSED = "origin_refused"
    REBOOT_CLAIM_IGNORED = "reboot_claim_ignored"


@dataclass(frozen=True, slots=True)
class MavlinkEvent:
    """One thing that happened, at ``t_s`` (adapter clock); ``severity`` for STATUSTEXT."""

    kind: EventKind
    t_s: float
    text: str = ""
    severity: int | None = None


class EventThrottle:
    """Events a peer can repeat at will (a refused origin per packet): at most one per
    ``repeat_s`` per kind, the next one saying how many were not reported."""

    def __init__(self, repeat_s: float) -> None:
        self._repeat_s = repeat_s
        self._last: dict[EventKind, tuple[float | None, int]] = {}

    def offer(
        self, kind: EventKind, now: float, text: str, severity: int | None = None
    ) -> MavlinkEvent | None:
        """The event to report now, or None when it is held back (and counted)."""
        last, quiet = self._last.get(kind, (None, 0))
        if last is not None and now - last < self._repeat_s:
            self._last[kind] = (last, quiet + 1)
            return None
        self._last[kind] = (now, 0)
        more = f" ({quiet} more since the last report)" if quiet else ""
        return MavlinkEvent(kind, now, text + more, severity)
