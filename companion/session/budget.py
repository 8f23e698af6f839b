"""Per-source budgets: what one source may cost the service, however much it sends.

Policy only (no threads, no sockets, no clock of its own: times are passed in), used by
:class:`~companion.session.acquire.Acquisition`:

* every source has its own **bounded queue** (:class:`SourceQueue`): at most
  ``queue_bytes`` / ``queue_records``; when full, the *oldest* records are dropped and counted
  (records and bytes). A byte record longer than ``slice_bytes`` is queued as pieces of that
  size with the same reception time (a 64 KiB read of garbage costs one piece at a time, and
  drop-oldest keeps the newest bytes); the codecs are chunking-independent, so the pieces decode
  exactly as the whole read would, live and in replay;
* every source has a **decode budget** (:class:`SourceBudget`): token buckets of bytes and of
  decode seconds per second, by priority class (INS first, then DVL, then the rest:
  :data:`PRIORITY_BY_CODEC`). The consumer charges what each record cost
  (:meth:`Scheduler.charge`); a source whose bucket is empty waits (its queue fills, and drops);
* a source that drops is **flooding** for ``calm_s`` after its last drop: its queue is cut to
  ``flood_queue_bytes`` (what is left after the flood is a few pieces, not seconds of
  garbage), it is decoded (and logged) at ``flood_bytes_per_s`` and ``flood_cpu_share`` only,
  one piece per poll, and only right after an INS record (within ``ins_gap_s``, at most
  ``ins_gap_share`` of the INS interval: done before the next INS record comes), so it does
  not delay an INS tick; a source other than the INS with more than ``backlog_bytes`` queued is
  taken the same way (the first moments of a flood, before its queue overflows);
* the flood state, the drops and what each source cost are in :meth:`Scheduler.status`;
  :func:`write_drops` keeps a session's ``queue-drops.json``;
* :meth:`Scheduler.next` picks the record to decode next: among the sources whose budget
  allows it, the one whose oldest queued record is the oldest (so in normal operation records
  are decoded in reception order, exactly as a replay of the field log merges them); sources
  other than the INS get at most ``poll_cpu_s`` of decoding per poll between them.
"""

from __future__ import annotations

import json
import math
import os
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.frames import Received

#: Priority classes: the INS is decoded first, the DVL next, everything else after.
INS, DVL, OTHER = 0, 1, 2
PRIORITY_BY_CODEC: dict[str, int] = {
    "vectornav": INS,
    "dvl_can": DVL,
    "wl_dvl_json": DVL,
    "wl_dvl_serial": DVL,
    "nortek_dvl": DVL,
    "pd6": DVL,
}


def priorities_of(codecs: Mapping[str, str]) -> dict[str, int]:
    """Source -> priority class, from each source's codec name."""
    return {name: PRIORITY_BY_CODEC.get(codec, OTHER) for name, codec in codecs.items()}


#: Queue accounting size of a CAN record (its data is at most 8 bytes; the frame is more).
CAN_RECORD_BYTES = 16


@dataclass(frozen=True, slots=True)
class BudgetSettings:
    """The limits of every source (per priority class where a tuple: INS, DVL, other).

    Sizes are bytes, rates per second, CPU in seconds of decode time (wall time measured around
    each record's decode). The normal rates are far above any sensor's (a 921600 baud serial
    line carries 92 kB/s); a flood is what exceeds them.
    """

    queue_bytes: int = 64 * 1024
    #: A source other than the INS with more than this queued is taken like a flooding one.
    backlog_bytes: int = 8 * 1024
    queue_records: int = 4096
    slice_bytes: int = 512
    bytes_per_s: tuple[float, float, float] = (1024 * 1024, 256 * 1024, 128 * 1024)
    burst_bytes: tuple[float, float, float] = (256 * 1024, 64 * 1024, 64 * 1024)
    #: The INS's share is a whole core: its decode time includes the navigation step it
    #: drives (the estimator's), which the service never throttles; it has its byte budget.
    cpu_share: tuple[float, float, float] = (1.0, 0.2, 0.1)
    burst_cpu_s: float = 0.05
    poll_cpu_s: float = 0.003
    flood_queue_bytes: int = 8 * 1024
    flood_bytes_per_s: float = 8 * 1024
    flood_cpu_share: float = 0.02
    calm_s: float = 1.0
    #: A flooding source is decoded in the INS gap: within this long after an INS record was
    #: decoded (at most ``ins_gap_share`` of the INS's own interval, so the piece is done
    #: before the next INS record comes), or when the INS has been silent longer than
    #: ``ins_silent_s`` (or there is none).
    ins_gap_s: float = 0.003
    ins_gap_share: float = 0.25
    ins_silent_s: float = 0.1


def record_bytes(rec: Received) -> int:
    """The queue accounting size of one record."""
    return CAN_RECORD_BYTES if rec.can is not None else len(rec.data)


def slices(rec: Received, size: int) -> Iterable[Received]:
    """``rec`` as pieces of at most ``size`` bytes with its reception time (CAN: itself)."""
    data = rec.data
    if rec.can is not None or len(data) <= size:
        return (rec,)
    return [
        Received(rec.source, rec.t_host_s, data[i : i + size]) for i in range(0, len(data), size)
    ]


class SourceQueue:
    """One source's records waiting for decode: bounded, drop-oldest, counted. Not locked:
    the owner (:class:`Scheduler`) is used under one lock."""

    __slots__ = ("bytes", "dropped_bytes", "dropped_records", "items", "last_drop_t")

    def __init__(self) -> None:
        self.items: deque[Received] = deque()
        self.bytes = 0
        self.dropped_records = 0
        self.dropped_bytes = 0
        self.last_drop_t: float | None = None

    def put(self, rec: Received) -> None:
        self.items.append(rec)
        self.bytes += record_bytes(rec)

    def trim(self, max_bytes: int, max_records: int, now: float) -> int:
        """Drop the oldest records until within the bounds; how many were dropped."""
        n = 0
        items = self.items
        while items and (self.bytes > max_bytes or len(items) > max_records):
            old = items.popleft()
            size = record_bytes(old)
            self.bytes -= size
            self.dropped_records += 1
            self.dropped_bytes += size
            n += 1
        if n:
            self.last_drop_t = now
        return n

    def pop(self) -> Received:
        rec = self.items.popleft()
        self.bytes -= record_bytes(rec)
        return rec


class _Bucket:
    """A token bucket: ``level`` refills at ``rate`` per second up to ``cap``; may go negative
    (a record costs what it costs; the source then waits until the level is positive again)."""

    __slots__ = ("cap", "level", "rate", "t")

    def __init__(self, rate: float, cap: float, now: float) -> None:
        self.rate = rate
        self.cap = cap
        self.level = cap
        self.t = now

    def refill(self, now: float) -> None:
        if now > self.t:
            self.level = min(self.cap, self.level + self.rate * (now - self.t))
        self.t = now

    def set(self, rate: float, cap: float) -> None:
        self.rate = rate
        self.cap = cap
        self.level = min(self.level, cap)


@dataclass
class SourceBudget:
    """One source's queue, buckets, cost estimate and counts."""

    name: str
    priority: int
    queue: SourceQueue
    bytes_bucket: _Bucket
    cpu_bucket: _Bucket
    #: Estimated decode seconds per byte (running average of what was charged).
    cost_per_byte_s: float = 2e-8
    cost_per_record_s: float = 2e-6
    flooding: bool = False
    floods: int = 0
    in_records: int = 0
    in_bytes: int = 0
    taken_records: int = 0
    taken_bytes: int = 0
    cpu_s: float = 0.0
    flood_since: float | None = None

    def estimate(self, rec: Received) -> float:
        return self.cost_per_record_s + self.cost_per_byte_s * record_bytes(rec)


class Scheduler:
    """Queues and budgets of all sources (see the module docstring). Not thread-safe: the
    acquisition calls it under its lock."""

    def __init__(
        self,
        priorities: Mapping[str, int],
        settings: BudgetSettings | None = None,
        *,
        now: float = 0.0,
    ) -> None:
        self.settings = s = settings or BudgetSettings()
        self.sources: dict[str, SourceBudget] = {}
        for name, prio in priorities.items():
            p = min(max(int(prio), INS), OTHER)
            self.sources[name] = SourceBudget(
                name,
                p,
                SourceQueue(),
                _Bucket(s.bytes_per_s[p], s.burst_bytes[p], now),
                _Bucket(s.cpu_share[p], s.burst_cpu_s, now),
            )
        self._has_ins = any(b.priority == INS for b in self.sources.values())
        self._last_ins_t: float | None = None
        #: The INS's interval between records taken (running average), seconds.
        self._ins_period_s: float | None = None
        self._poll_cpu_s = 0.0
        self._poll_flood_taken: set[str] = set()
        #: Flood state changes since the last :meth:`take_events`: (source, flooding, detail).
        self._events: list[tuple[str, bool, str]] = []

    # -- readers -----------------------------------------------------------------------------
    def put(self, rec: Received, now: float) -> bool:
        """Queue one received record (in pieces); True if its queue was empty before."""
        b = self.sources.get(rec.source)
        if b is None:  # a source without a budget (not configured): its own default one
            b = self.sources[rec.source] = SourceBudget(
                rec.source,
                OTHER,
                SourceQueue(),
                _Bucket(self.settings.bytes_per_s[OTHER], self.settings.burst_bytes[OTHER], now),
                _Bucket(self.settings.cpu_share[OTHER], self.settings.burst_cpu_s, now),
            )
        q = b.queue
        was_empty = not q.items
        b.in_records += 1
        b.in_bytes += record_bytes(rec)
        for piece in slices(rec, self.settings.slice_bytes):
            q.put(piece)
        s = self.settings
        limit = min(s.flood_queue_bytes, s.queue_bytes) if b.flooding else s.queue_bytes
        if q.trim(limit, s.queue_records, now) and not b.flooding:
            self._enter_flood(b, now)
        return was_empty

    def _enter_flood(self, b: SourceBudget, now: float) -> None:
        s = self.settings
        b.flooding = True
        b.floods += 1
        b.flood_since = now
        b.bytes_bucket.set(s.flood_bytes_per_s, s.flood_bytes_per_s)
        b.cpu_bucket.set(s.flood_cpu_share, s.flood_cpu_share)
        b.queue.trim(min(s.flood_queue_bytes, s.queue_bytes), s.queue_records, now)
        self._events.append((b.name, True, self.detail(b.name) or "flooding"))

    def _leave_flood(self, b: SourceBudget, now: float) -> None:
        s = self.settings
        b.flooding = False
        b.flood_since = None
        b.bytes_bucket.set(s.bytes_per_s[b.priority], s.burst_bytes[b.priority])
        b.cpu_bucket.set(s.cpu_share[b.priority], s.burst_cpu_s)
        self._events.append((b.name, False, "the flood is over"))

    # -- the consumer ------------------------------------------------------------------------
    def begin_poll(self, now: float) -> None:
        """A new poll: refill the buckets, end floods that calmed down, reset the poll's caps."""
        s = self.settings
        for b in self.sources.values():
            b.bytes_bucket.refill(now)
            b.cpu_bucket.refill(now)
            last = b.queue.last_drop_t
            if b.flooding and (last is None or now - last >= s.calm_s):
                self._leave_flood(b, now)
        self._poll_cpu_s = 0.0
        self._poll_flood_taken.clear()

    def queued(self) -> bool:
        """True when any source has a record waiting."""
        return any(b.queue.items for b in self.sources.values())

    def _eligible(self, b: SourceBudget, now: float) -> bool:
        q = b.queue
        if not q.items:
            return False
        head = q.items[0]
        if b.bytes_bucket.level < min(record_bytes(head), b.bytes_bucket.cap):
            return False
        if b.cpu_bucket.level <= 0.0:
            return False
        if b.priority == INS and not b.flooding:
            return True
        if (
            self._poll_cpu_s > 0.0
            and self._poll_cpu_s + b.estimate(head) > self.settings.poll_cpu_s
        ):
            return False
        if self._throttled(b):
            if b.name in self._poll_flood_taken:
                return False
            if self._has_ins and b.priority != INS:
                last = self._last_ins_t
                s = self.settings
                gap = s.ins_gap_s
                if self._ins_period_s is not None:
                    gap = min(gap, s.ins_gap_share * self._ins_period_s)
                if last is not None and gap < now - last <= s.ins_silent_s:
                    return False
        return True

    def _throttled(self, b: SourceBudget) -> bool:
        """Flooding, or (not the INS) with a backlog no sensor makes: one piece per poll, in
        the INS gap (a flood's first moments, before its queue overflows, cost the INS
        nothing either)."""
        return b.flooding or (b.priority != INS and b.queue.bytes > self.settings.backlog_bytes)

    def next(self, now: float) -> Received | None:
        """The record to decode next (taken off its queue), or None when no source may."""
        best: SourceBudget | None = None
        best_key: tuple[float, int] = (math.inf, 0)
        for b in self.sources.values():
            if not self._eligible(b, now):
                continue
            key = (b.queue.items[0].t_host_s, b.priority)
            if key < best_key:
                best, best_key = b, key
        if best is None:
            return None
        rec = best.queue.pop()
        size = record_bytes(rec)
        best.bytes_bucket.level -= size
        best.taken_records += 1
        best.taken_bytes += size
        if self._throttled(best):
            self._poll_flood_taken.add(best.name)
        if best.priority == INS and not best.flooding:
            last = self._last_ins_t
            if last is not None and now > last:
                dt = now - last
                p = self._ins_period_s
                self._ins_period_s = dt if p is None else 0.9 * p + 0.1 * dt
            self._last_ins_t = now
        return rec

    def charge(self, rec: Received, seconds: float) -> None:
        """What decoding ``rec`` cost (wall seconds): from its source's budget, into its
        estimate."""
        b = self.sources.get(rec.source)
        if b is None:
            return
        seconds = max(0.0, seconds)
        b.cpu_bucket.level -= seconds
        b.cpu_s += seconds
        if b.priority != INS or b.flooding:
            self._poll_cpu_s += seconds
        n = record_bytes(rec)
        if n >= 64:
            b.cost_per_byte_s = 0.7 * b.cost_per_byte_s + 0.3 * (seconds / n)
        else:
            b.cost_per_record_s = 0.7 * b.cost_per_record_s + 0.3 * seconds

    def drain(self) -> list[Received]:
        """Everything still queued, oldest first per source (at stop: it reaches the log)."""
        out: list[Received] = []
        for b in self.sources.values():
            while b.queue.items:
                out.append(b.queue.pop())
        out.sort(key=lambda r: r.t_host_s)
        return out

    # -- what it did -------------------------------------------------------------------------
    def take_events(self) -> list[tuple[str, bool, str]]:
        """Flood state changes since the last call: (source, flooding, detail)."""
        ev, self._events = self._events, []
        return ev

    def detail(self, name: str) -> str | None:
        """Why a source is flooding (None when it is not)."""
        b = self.sources.get(name)
        if b is None or not b.flooding:
            return None
        q = b.queue
        return (
            f"flood: {q.dropped_bytes / 1024:.0f} KiB dropped ({q.dropped_records} pieces, "
            f"oldest first); taken at most {self.settings.flood_bytes_per_s / 1024:.0f} KiB/s"
        )

    def status(self) -> dict[str, Any]:
        """Per source: its flood state and counts (the status file's ``queues``)."""
        out: dict[str, Any] = {}
        for name, b in self.sources.items():
            q = b.queue
            out[name] = {
                "state": "flooding" if b.flooding else "ok",
                "floods": b.floods,
                "queued_records": len(q.items),
                "queued_bytes": q.bytes,
                "dropped_records": q.dropped_records,
                "dropped_bytes": q.dropped_bytes,
                "in_bytes": b.in_bytes,
                "decoded_bytes": b.taken_bytes,
                "decode_s": round(b.cpu_s, 3),
            }
        return out


#: The file of a session that counts what its sources' queues dropped before it was logged.
DROPS_FILE = "queue-drops.json"


def write_drops(directory: Path, queues: Mapping[str, Mapping[str, Any]]) -> bool:
    """Replace ``DROPS_FILE`` in a session directory with the queues' drop counts (per source:
    ``dropped_records``, ``dropped_bytes``, ``floods``; :meth:`Scheduler.status`). Nothing is
    written when nothing was dropped; False when the file system refused it (never raises)."""
    body = {
        name: {k: int(q.get(k, 0)) for k in ("dropped_records", "dropped_bytes", "floods")}
        for name, q in queues.items()
    }
    if not any(v["dropped_records"] for v in body.values()):
        return True
    path = Path(directory) / DROPS_FILE
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(body, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError:
        return False
    return True


def read_drops(directory: Path) -> dict[str, dict[str, int]]:
    """The counts of ``DROPS_FILE`` in a session (empty when there is none); a file that is
    not what :func:`write_drops` writes counts as none (it is a report, not data)."""
    try:
        body = json.loads((Path(directory) / DROPS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    out: dict[str, dict[str, int]] = {}
    if isinstance(body, dict):
        for name, counts in body.items():
            if isinstance(counts, dict):
                out[str(name)] = {
                    k: v
                    for k, v in counts.items()
                    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**63
                }
    return out
