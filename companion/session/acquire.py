"""Acquisition: every source of a vehicle as one stream of host-stamped records, logged first.

The one loop through which every record reaches the frontend, in the water and on the bench:

* ``companion record`` and ``companion run`` give it live transports (serial, UDP, python-can):
  one reader thread per transport blocks on :meth:`Transport.read` (the base class supervises
  and reopens it) and queues what it returns, stamped at the moment the read returned;
* ``replay``, ``inspect``, the training table and ``replay --mavlink`` give it one recorded
  session as a transport (:class:`~companion.session.replay.SessionTransport`), read in the
  caller's thread (``threaded=False``) so the order of records is the recording's, exactly.

:meth:`Acquisition.poll` hands out what arrived, after writing it to the field log (when there
is one), so the service decodes exactly what the log holds.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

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
        queue_size: int = 100_000,
    ) -> None:
        self.transports = list(transports)
        self.writer = writer
        self.threaded = threaded
        self.stats = AcquisitionStats()
        self._timeout = read_timeout_s
        self._batch = batch
        self._queue: queue.Queue[Received] = queue.Queue(maxsize=queue_size)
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

    def stop(self) -> None:
        """Stop the readers, close the transports, log what is still queued, close the log."""
        self._stop.set()
        for t in self.transports:
            t.close()
        for th in self._threads:
            th.join(timeout=2.0)
        self._deliver_queued()
        if self.writer is not None:
            self.writer.close()

    # -- records -----------------------------------------------------------------------------
    def poll(self, timeout_s: float) -> list[Received]:
        """Records that arrived within ``timeout_s`` (at most ``batch``), already logged.

        Raises the ConfigError of a transport whose settings cannot work.
        """
        if not self._started:
            self.start()
        if self._fatal is not None:
            raise self._fatal
        out = self._poll_threaded(timeout_s) if self.threaded else self._poll_inline(timeout_s)
        w = self.writer
        st = self.stats
        for rec in out:
            if w is not None:
                w.write(rec)
            st.records[rec.source] += 1
            st.bytes[rec.source] += len(rec.data) if rec.can is None else len(rec.can.data)
        if not out and w is not None:
            w.tick()
        return out

    def _poll_threaded(self, timeout_s: float) -> list[Received]:
        try:
            first = self._queue.get(timeout=max(0.0, timeout_s)) if timeout_s > 0 else None
        except queue.Empty:
            return []
        out = [first] if first is not None else []
        get = self._queue.get_nowait
        while len(out) < self._batch:
            try:
                out.append(get())
            except queue.Empty:
                break
        return out

    def _poll_inline(self, timeout_s: float) -> list[Received]:
        out: list[Received] = []
        for i, t in enumerate(self.transports):
            if i in self._done:
                continue
            wait = timeout_s
            while len(out) < self._batch:
                try:
                    rec = t.read(wait)
                except TransportClosed:
                    self._done.add(i)
                    break
                if rec is None:
                    break
                out.append(rec)
                wait = 0.0
        return out

    def _deliver_queued(self) -> None:
        """At stop: what the readers queued still reaches the log (never lost data)."""
        if not self.threaded:
            return
        while True:
            batch = self._poll_threaded(0.0)
            if not batch:
                return
            for rec in batch:
                if self.writer is not None:
                    self.writer.write(rec)
                self.stats.records[rec.source] += 1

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
            put = self._queue.put
            while not self._stop.is_set():
                rec = t.read(self._timeout)
                if rec is None:
                    continue
                while not self._stop.is_set():
                    try:
                        put(rec, timeout=0.1)
                        break
                    except queue.Full:
                        continue  # the consumer is behind: wait, never drop a record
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
