"""Acquisition: every source of a vehicle as one stream of host-stamped records, logged first.

The one loop through which every record reaches the frontend, in the water and on the bench:

* ``companion record`` and ``companion run`` give it live transports (serial, UDP, python-can):
  one reader thread per transport blocks on :meth:`Transport.read` (the base class supervises
  and reopens it) and queues what it returns, stamped at the moment the read returned;
* ``replay``, ``inspect``, the training table and ``replay --mavlink`` give it one recorded
  session as a transport (:class:`~companion.session.replay.SessionTransport`), read in the
  caller's thread (``threaded=False``) so the order of records is the recording's, exactly.

:meth:`Acquisition.poll` (or :meth:`Acquisition.records`, one at a time) hands out what arrived,
after writing it to the field log (when there is one), so the service decodes exactly what the
log holds. Live, every source has its own bounded queue and decode budget
(:mod:`companion.session.budget`): a source that floods drops its oldest records (counted), is
decoded and logged at a trickle, and cannot starve the others; the service charges each
record's decode time (:meth:`Acquisition.charge`).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from companion.session.budget import OTHER, BudgetSettings, Scheduler
from companion.session.format import SessionWriter
from drivers.errors import CompanionError, ConfigError, TransportClosed, TransportError
from drivers.frames import Received
from drivers.transports.base import Transport

log = logging.getLogger(__name__)


@dataclass
class AcquisitionStats:
    """Records and bytes delivered, per source."""

    records: Counter[str] = field(default_factory=Counter)
    bytes: Counter[str] = field(default_factory=Counter)


class Acquisition:
    """Transports in, records out (see the module docstring). Not reusable after :meth:`stop`."""

    def __init__(
        self,
        transports: Sequence[Transport],
        *,
        writer: SessionWriter | None = None,
        threaded: bool = True,
        read_timeout_s: float = 0.2,
        batch: int = 256,
        priorities: Mapping[str, int] | None = None,
        budget: BudgetSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``priorities``: source -> class (:data:`~companion.session.budget.PRIORITY_BY_CODEC`;
        sources not named are ``OTHER``); ``budget``: the per-source limits (threaded mode)."""
        self.transports = list(transports)
        self.writer = writer
        self.threaded = threaded
        self.stats = AcquisitionStats()
        self._timeout = read_timeout_s
        self._batch = batch
        self._clock = clock
        prio = {t.source: OTHER for t in self.transports}
        prio.update(priorities or {})
        self._sched = Scheduler(prio, budget, now=clock())
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._tried: set[int] = set()
        self._ready = threading.Event()
        self._lock = threading.Lock()
        self._done: set[int] = set()
        self._fatal: CompanionError | None = None
        self._started = False
        if not self.transports:
            self._ready.set()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start one reader thread per transport (threaded mode); nothing to do inline."""
        if self._started:
            return
        self._started = True
        if not self.threaded:
            self._ready.set()
            return
        for i, t in enumerate(self.transports):
            th = threading.Thread(
                target=self._reader, args=(i, t), name=f"acq-{t.source}", daemon=True
            )
            th.start()
            self._threads.append(th)

    def wait_ready(self, timeout_s: float) -> bool:
        """True once every transport has been tried once (opened, or failed and counted)."""
        return self._ready.wait(timeout_s)

    def raise_fatal(self) -> None:
        """Raise the ConfigError (or other CompanionError) that stopped a reader, if any."""
        if self._fatal is not None:
            raise self._fatal

    @property
    def finished(self) -> bool:
        """True when every transport has ended for good (the end of a recording)."""
        return len(self._done) == len(self.transports)

    def stop(self, on_record: Callable[[Received], None] | None = None) -> None:
        """Stop the readers, close the transports, log what is still queued (bounded: every
        queue is), close the log. ``on_record`` is given each of those records after it was
        logged (the service decodes them: its log holds exactly what it decoded)."""
        self._stop.set()
        for t in self.transports:
            t.close()
        with self._cond:
            self._cond.notify_all()
        deadline = time.monotonic() + 1.0  # all readers together: a stop never waits long
        for th in self._threads:
            th.join(timeout=max(0.0, deadline - time.monotonic()))
        self._deliver_queued(on_record)
        if self.writer is not None:
            self.writer.close()

    # -- records -----------------------------------------------------------------------------
    def poll(self, timeout_s: float) -> list[Received]:
        """Records that arrived within ``timeout_s`` (at most ``batch``), already logged.

        Raises the ConfigError of a transport whose settings cannot work.
        """
        return list(self.records(timeout_s))

    def records(self, timeout_s: float) -> Iterator[Received]:
        """:meth:`poll` one record at a time, each written to the log just before it is
        handed out: a consumer that decodes them calls :meth:`charge` after each, and the
        budgets decide the next one with what it cost (threaded mode)."""
        if not self._started:
            self.start()
        if self._fatal is not None:
            raise self._fatal
        w = self.writer
        st = self.stats
        it = (
            self._records_threaded(timeout_s)
            if self.threaded
            else iter(self._poll_inline(timeout_s))
        )
        for rec in it:
            if w is not None:
                w.write(rec)
            st.records[rec.source] += 1
            st.bytes[rec.source] += len(rec.data) if rec.can is None else len(rec.can.data)
            yield rec
        if w is not None:
            w.tick()  # flushes by its deadline (the oldest record not yet handed to the OS)

    def _records_threaded(self, timeout_s: float) -> Iterator[Received]:
        clock = self._clock
        sched = self._sched
        deadline = clock() + max(0.0, timeout_s)
        with self._cond:
            while True:
                now = clock()
                sched.begin_poll(now)
                rec = sched.next(now)
                if rec is not None:
                    break
                left = deadline - now
                w = self.writer
                due = None if w is None else w.flush_due_in()
                if due is not None:  # the log's flush deadline comes first: records() ticks it
                    left = min(left, due)
                if left <= 0.0 or self._stop.is_set():
                    return
                # Records waiting for their budget: look again in a few ms (a flooding queue
                # never goes empty, so its reader does not wake this loop).
                self._cond.wait(min(left, 0.005) if sched.queued() else left)
        n = 1
        while True:
            yield rec
            if n >= self._batch:
                return
            with self._cond:
                nxt = sched.next(clock())
            if nxt is None:
                return
            rec = nxt
            n += 1

    def charge(self, rec: Received, seconds: float) -> None:
        """What decoding ``rec`` cost (seconds): charged to its source's budget."""
        if self.threaded:
            with self._cond:
                self._sched.charge(rec, seconds)

    def queue_status(self) -> dict[str, Any]:
        """Per source: flood state, queued, dropped (oldest first), bytes in and decoded."""
        with self._cond:
            return self._sched.status()

    def flood_detail(self, source: str) -> str | None:
        """Why ``source`` is flooding (None when it is not)."""
        with self._cond:
            return self._sched.detail(source)

    def take_flood_events(self) -> list[tuple[str, bool, str]]:
        """Flood state changes since the last call: (source, flooding, detail)."""
        with self._cond:
            return self._sched.take_events()

    def _poll_inline(self, timeout_s: float) -> list[Received]:
        out: list[Received] = []
        for i, t in enumerate(self.transports):
            if i in self._done:
                continue
            want = self._batch - len(out)
            if want <= 0:
                break
            try:
                # One call for the whole batch: a recorded session hands it out in one go.
                got = t.read_batch(timeout_s, want)
            except TransportClosed:
                self._done.add(i)
                continue
            out += got
        return out

    def _deliver_queued(self, on_record: Callable[[Received], None] | None) -> None:
        """At stop: what the readers queued still reaches the log (never lost data)."""
        if not self.threaded:
            return
        with self._cond:
            batch = self._sched.drain()  # bounded: every queue is
        for rec in batch:
            if self.writer is not None:
                self.writer.write(rec)
            self.stats.records[rec.source] += 1
            if on_record is not None:
                on_record(rec)

    # -- reader threads ----------------------------------------------------------------------
    def _mark_tried(self, i: int) -> None:
        with self._lock:
            self._tried.add(i)
            if len(self._tried) >= len(self.transports):
                self._ready.set()

    def _reader(self, i: int, t: Transport) -> None:
        try:
            # A failure is counted by the transport; read() reopens it after the back-off.
            with contextlib.suppress(TransportError):
                t.open()
            self._mark_tried(i)
            cond, put, clock = self._cond, self._sched.put, self._clock
            while not self._stop.is_set():
                rec = t.read(self._timeout)
                if rec is None:
                    continue
                # Never waits for the consumer: a full queue drops its oldest (counted).
                with cond:
                    if put(rec, clock()):
                        cond.notify()
        except TransportClosed:
            pass
        except ConfigError as e:  # a setting that cannot work: the service must stop
            # poll() raises it, and the command says it in one line (naming the key).
            key = t.config_key
            self._fatal = ConfigError(f"{key}: {e}") if key and not str(e).startswith(key) else e
        except CompanionError as e:
            self._fatal = e
        except Exception:  # a bug in a backend: said loudly, never a silent dead reader
            log.exception("%s: reader stopped by an unexpected error", t.describe())
            self._fatal = TransportError(f"{t.describe()}: reader stopped by an unexpected error")
        finally:
            self._mark_tried(i)
            self._done.add(i)
