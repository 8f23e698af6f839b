"""Hysteresis on stale / fresh: a pure rule (raw observations and times in, a debounced state out).

A source whose gaps hover around its stale limit, or a solution whose age hovers around the
MAVLink ``stale_after_s``, would otherwise flip stale -> fresh -> stale several times a second
(about 12 announcements in 4 s were seen). :class:`StaleHysteresis` goes stale at once (a gap is
news) and fresh again only once the raw state has stayed fresh for ``fresh_after_s`` without a
break; the flips in between are counted (``suppressed``), not announced.
"""

from __future__ import annotations


class StaleHysteresis:
    """Debounced stale flag of one thing (a source, the MAVLink solution).

    :meth:`update` takes the raw state (``stale_now``) at ``now_s`` (seconds, any monotonic
    clock) and returns the debounced one: True as soon as ``stale_now`` is; False again only
    after ``stale_now`` was False at every update for at least ``fresh_after_s``.
    """

    __slots__ = ("_fresh_since", "fresh_after_s", "stale", "suppressed")

    def __init__(self, fresh_after_s: float) -> None:
        if not fresh_after_s >= 0.0:
            raise ValueError(f"fresh_after_s must be >= 0, not {fresh_after_s!r}")
        self.fresh_after_s = fresh_after_s
        #: The debounced state (False until the first stale observation).
        self.stale = False
        #: Raw fresh spells that ended stale again before ``fresh_after_s`` (not announced).
        self.suppressed = 0
        self._fresh_since: float | None = None

    def update(self, stale_now: bool, now_s: float) -> bool:
        """The debounced state after one raw observation."""
        if stale_now:
            if self._fresh_since is not None:
                self.suppressed += 1  # fresh for a moment only: a flap, not news
            self._fresh_since = None
            self.stale = True
        elif self.stale:
            if self._fresh_since is None:
                self._fresh_since = now_s
            if now_s - self._fresh_since >= self.fresh_after_s:
                self.stale = False
                self._fresh_since = None
        return self.stale
