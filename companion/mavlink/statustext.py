"""One rate limit for every STATUSTEXT the bridge sends, with repeats coalesced (pure policy).

A peer that makes the bridge complain (a refused origin, an impostor, a flooding source) must
not be able to turn each of its packets into a message to the vehicle: the issue's attacker
turned 32 refused origins into 128 packets in 2 s, and 300 source ports into 900 STATUSTEXTs
in 6 s. :class:`StatusTextLimiter` takes every text the adapter is asked to send and decides
what goes out now; time is passed in, nothing is sent from here.

* A token bucket bounds the packets: ``rate_hz`` per second on average, ``burst`` at once
  (a text costs its chunk count, given by ``cost``).
* Texts are grouped by a *key* (the text itself unless the caller names one, e.g.
  ``"impostor"`` for a warning that names a different address each time). A key sent less than
  ``repeat_s`` ago is not sent again: its repeats are counted and, once ``repeat_s`` has passed,
  one summary goes out: the latest text with `` (xN)``, N the texts it stands for.
* A text that finds no token waits (at most ``max_pending`` keys; the most severe first, then
  the oldest). Beyond that the least severe waiting key is dropped and counted in one
  ``"companion: N STATUSTEXTs not sent (rate limit)"`` summary.

So whatever the input, the vehicle gets at most ``burst + rate_hz * t`` packets in ``t``
seconds, and nothing is lost silently: every text offered is either sent, or counted in a sent
summary, or counted in :attr:`dropped` until its summary goes out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

#: Key of the "N texts not sent" summary.
_OVERFLOW_KEY = "\0overflow"


@dataclass(frozen=True, slots=True)
class Announcement:
    """One STATUSTEXT to send now: ``count`` is how many offered texts it stands for."""

    severity: int
    text: str
    count: int = 1


@dataclass(frozen=True, slots=True)
class StatusTextStats:
    """What the limiter did: texts ``offered``, announcements ``sent``, offered texts that went
    out inside an (xN) summary (``summarised``), counted in the not-yet-sent overflow summary
    (``dropped``), and keys still ``pending``."""

    offered: int
    sent: int
    summarised: int
    dropped: int
    pending: int


@dataclass(slots=True)
class _Pending:
    severity: int
    text: str
    count: int
    not_before: float
    since: float


def with_count(text: str, count: int, max_len: int) -> str:
    """``text`` with its repeat count, cut so that the count survives ``max_len``."""
    if count <= 1:
        return text
    suffix = f" (x{count})"
    return text[: max(0, max_len - len(suffix))] + suffix


class StatusTextLimiter:
    """See the module doc. Times in seconds on any monotonic clock.

    Raises ValueError for a non-positive ``rate_hz``, a ``burst`` below 1 or a negative
    ``repeat_s``.
    """

    def __init__(
        self,
        *,
        rate_hz: float,
        burst: int,
        repeat_s: float = 10.0,
        max_pending: int = 16,
        max_len: int = 200,
        cost: Callable[[str], int] | None = None,
    ) -> None:
        if not rate_hz > 0.0:
            raise ValueError("rate_hz must be > 0")
        if burst < 1:
            raise ValueError("burst must be >= 1")
        if repeat_s < 0.0:
            raise ValueError("repeat_s must be >= 0")
        self._rate = float(rate_hz)
        self._burst = float(burst)
        self._repeat_s = float(repeat_s)
        self._max_pending = max(1, int(max_pending))
        self._max_len = int(max_len)
        self._cost = cost if cost is not None else (lambda _text: 1)
        self._tokens = float(burst)
        self._t: float | None = None
        self._sent_at: dict[str, float] = {}
        self._pending: dict[str, _Pending] = {}
        self.offered = 0  # texts offered
        self.sent = 0  # announcements sent (a summary counts once)
        self.summarised = 0  # offered texts that went out as part of an (xN) summary
        self.dropped = 0  # offered texts counted in the overflow summary, not yet sent

    @property
    def pending(self) -> int:
        """Keys waiting for a token or for their repeat interval."""
        return len(self._pending)

    def stats(self) -> StatusTextStats:
        """A frozen snapshot of the counters."""
        return StatusTextStats(
            self.offered, self.sent, self.summarised, self.dropped, len(self._pending)
        )

    def offer(
        self, now: float, severity: int, text: str, key: str | None = None
    ) -> list[Announcement]:
        """A text the bridge wants to send; returns what to send now (it, or others due)."""
        self.offered += 1
        k = text if key is None else key
        self._refill(now)
        p = self._pending.get(k)
        if p is not None:
            p.count += 1
            p.text = text
            p.severity = min(p.severity, severity)
            return self.due(now)
        last = self._sent_at.get(k)
        if last is not None and now - last < self._repeat_s:
            self._wait(k, _Pending(severity, text, 1, last + self._repeat_s, now))
            return self.due(now)
        out = self.due(now)
        cost = self._cost(text)
        waiting = any(q.not_before <= now for q in self._pending.values())
        if not waiting and self._tokens >= cost:
            self._tokens -= cost
            self._sent_at[k] = now
            self.sent += 1
            return [*out, Announcement(severity, text)]
        self._wait(k, _Pending(severity, text, 1, now, now))
        return out

    def due(self, now: float) -> list[Announcement]:
        """Waiting texts and summaries whose time and token have come (call every tick)."""
        self._refill(now)
        self._forget(now)
        out: list[Announcement] = []
        for k, p in sorted(self._pending.items(), key=lambda kv: (kv[1].severity, kv[1].since)):
            if p.not_before > now:
                continue
            overflow = k == _OVERFLOW_KEY
            text = p.text if overflow else with_count(p.text, p.count, self._max_len)
            cost = self._cost(text)
            if self._tokens < cost:
                break  # the most severe waits first: nothing jumps ahead of it
            self._tokens -= cost
            del self._pending[k]
            self._sent_at[k] = now
            self.sent += 1
            if overflow:
                self.dropped -= p.count
            if overflow or p.count > 1:
                self.summarised += p.count
            out.append(Announcement(p.severity, text, p.count))
        return out

    def _wait(self, key: str, p: _Pending) -> None:
        if len(self._pending) >= self._max_pending:
            victims = [kv for kv in self._pending.items() if kv[0] != _OVERFLOW_KEY]
            k_out, p_out = max(victims, key=lambda kv: (kv[1].severity, -kv[1].since))
            if (p_out.severity, -p_out.since) < (p.severity, -p.since):
                k_out, p_out = key, p  # the newcomer is the least important
            else:
                del self._pending[k_out]
            self._overflow(p_out.count, p.since)
            if k_out == key:
                return
        self._pending[key] = p

    def _overflow(self, count: int, now: float) -> None:
        self.dropped += count
        o = self._pending.get(_OVERFLOW_KEY)
        if o is None:
            o = self._pending[_OVERFLOW_KEY] = _Pending(4, "", 0, now, now)  # WARNING
        o.count += count
        o.text = f"companion: {o.count} STATUSTEXTs not sent (rate limit)"

    def _refill(self, now: float) -> None:
        if self._t is not None and now > self._t:
            self._tokens = min(self._burst, self._tokens + (now - self._t) * self._rate)
        if self._t is None or now > self._t:
            self._t = now

    def _forget(self, now: float) -> None:
        if len(self._sent_at) > 4 * self._max_pending:
            horizon = now - self._repeat_s
            self._sent_at = {k: t for k, t in self._sent_at.items() if t >= horizon}
