"""Heartbeats both ways and link loss, as pure timing (the time passed in, decisions out).

The link to the autopilot is *up* from its first HEARTBEAT (:meth:`LinkWatch.heard` says when
one brought it up) and *lost* once no HEARTBEAT came for ``heartbeat_timeout_s``
(:meth:`~LinkWatch.check`). Our own HEARTBEAT is due every ``1 / heartbeat_rate_hz``
(:meth:`~LinkWatch.heartbeat_due`), the next one a period after the last (never closer than
half a period to now, so a late poll does not send a burst). A heartbeat repeated byte for
byte (the adapter's cheap path) is written to the tlog at most ``log_per_s`` times a second
(:meth:`~LinkWatch.log_repeat`); the rest are counted.
"""

from __future__ import annotations


class LinkWatch:
    """See the module doc. Times are the adapter's clock (host monotonic seconds)."""

    def __init__(self, heartbeat_timeout_s: float, heartbeat_rate_hz: float, log_per_s: float):
        self._timeout_s = heartbeat_timeout_s
        self._period_s = 1.0 / heartbeat_rate_hz
        self._log_interval_s = 1 / log_per_s
        self._up = False
        self._last_hb: float | None = None
        self._next_heartbeat: float | None = None
        self._logged_at: float | None = None
        self._coalesced = 0

    @property
    def up(self) -> bool:
        """The autopilot's heartbeat arrived within ``heartbeat_timeout_s``."""
        return self._up

    def age_s(self, now: float) -> float | None:
        """Seconds since the autopilot's last heartbeat (None before the first)."""
        return None if self._last_hb is None else now - self._last_hb

    def heard(self, now: float) -> bool:
        """A HEARTBEAT from the autopilot at ``now``; True when it brought the link up."""
        self._last_hb = now
        if self._up:
            return False
        self._up = True
        return True

    def check(self, now: float) -> float | None:
        """The link is lost at ``now`` (the autopilot silent for longer than the timeout): the
        seconds of silence, and the link is down from now; else None."""
        if not self._up or self._last_hb is None:
            return None
        silent = now - self._last_hb
        if silent <= self._timeout_s:
            return None
        self._up = False
        return silent

    def heartbeat_due(self, now: float) -> bool:
        """Our HEARTBEAT is due at ``now`` (the next one is then scheduled)."""
        nxt = self._next_heartbeat
        if nxt is not None and now < nxt:
            return False
        base = now if nxt is None else nxt
        self._next_heartbeat = max(base + self._period_s, now + 0.5 * self._period_s)
        return True

    def log_repeat(self, now: float, *, logging: bool = True) -> bool:
        """A repeated heartbeat at ``now``: True when it is to be written to the tlog, False
        when it is only counted (:attr:`coalesced`; always, when not ``logging``)."""
        logged = self._logged_at
        if logging and (logged is None or now - logged >= self._log_interval_s):
            self._logged_at = now
            return True
        self._coalesced += 1
        return False

    @property
    def coalesced(self) -> int:
        """Repeated heartbeats counted and not written to the tlog."""
        return self._coalesced
