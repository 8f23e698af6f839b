"""Replay a recorded session through the very acquisition loop, drivers and clock of a dive.

A session is read as a transport (:class:`SessionTransport`: every source's records merged by
host time, optionally paced at the recording's own speed) by the same
:class:`~companion.session.acquire.Acquisition` that reads live ports, and decoded by the same
:class:`~drivers.frontend.Frontend`. ``decode_session`` is the one path from a session
directory to frames: ``replay``, ``inspect``, the training table and the simulator's tests all
use it, so what they see is what the service would have seen in the water.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Iterator
from itertools import islice
from pathlib import Path
from typing import IO

from companion.session.acquire import Acquisition
from companion.session.format import MANIFEST, SessionReader
from drivers.errors import ConfigError, SessionError, TransportClosed
from drivers.frames import Frame, Received, Rejection, RejectReason, to_record
from drivers.frontend import Frontend
from drivers.geodesy import GeoPoint
from drivers.source import SourceSpec
from drivers.transports.base import Transport

#: Records per poll of a replay: enough that the acquisition loop's own cost per record is
#: small beside the decoding, few enough that a paced replay is not held up.
POLL_BATCH = 256


class SessionTransport(Transport):
    """A recorded session as one transport: all its sources, merged by host time.

    ``realtime`` paces the records at the recording's own speed (``speed`` times faster),
    relative to the first record read; otherwise they come as fast as they are asked for.
    Every error is fatal (a reopen would replay the stream from its start); the end of the
    files is :class:`~drivers.errors.TransportClosed`.
    """

    kind = "bytes"
    FATAL = (Exception,)

    def __init__(
        self,
        reader: SessionReader,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(reader.path.name, clock=clock)
        self.reader = reader
        self.realtime = realtime
        self.speed = speed
        self._sleep = sleep
        self._it: Iterator[Received] | None = None
        self._next: Received | None = None
        self._t0: tuple[float, float] | None = None  # (first record's t_host_s, wall clock)

    def describe(self) -> str:
        return f"session {self.reader.path}"

    def _open(self) -> None:
        self._it = self.reader.iter_merged()

    def _read(self, timeout_s: float) -> Received | None:
        assert self._it is not None
        rec = self._next
        if rec is None:
            rec = next(self._it, None)
            if rec is None:
                raise TransportClosed(f"{self.describe()}: end of the recording")
        if self.realtime:
            if self._t0 is None:
                self._t0 = (rec.t_host_s, self.clock())
            due = self._t0[1] + (rec.t_host_s - self._t0[0]) / self.speed
            wait = due - self.clock()
            if wait > timeout_s:
                self._next = rec
                if timeout_s > 0:
                    self._sleep(timeout_s)
                return None
            if wait > 0:
                self._sleep(wait)
        self._next = None
        return rec

    def read_batch(self, timeout_s: float, limit: int) -> list[Received]:
        """As fast as possible (not ``realtime``): the next ``limit`` records of the merge in
        one call, counted as :meth:`read` counts them; TransportClosed once none is left.
        Paced, one record at a time through :meth:`read` (each waits for its due time)."""
        if self.realtime:
            return super().read_batch(timeout_s, limit)
        if self._closed:
            raise TransportClosed(f"{self.describe()}: closed")
        if self._it is None:
            self.open()
        assert self._it is not None
        recs = list(islice(self._it, limit))
        if not recs:
            self.close()
            raise TransportClosed(f"{self.describe()}: end of the recording")
        st = self.stats
        st.records += len(recs)
        st.bytes += sum(len(r.data) if r.can is None else len(r.can.data) for r in recs)
        return recs

    def _close(self) -> None:
        self._it = None


def frontend_for(reader: SessionReader) -> Frontend:
    """The frontend a session's manifest describes (DBC paths resolved inside the session)."""
    sources: dict[str, SourceSpec] = {}
    for name, spec in reader.sources.items():
        dbc = reader.dbc_path(name)
        if dbc is not None:
            spec = dataclasses.replace(spec, codec_options={**spec.codec_options, "dbc": str(dbc)})
        sources[name] = spec
    o = reader.origin
    origin = (
        GeoPoint(
            float(o["latitude_deg"]), float(o["longitude_deg"]), float(o.get("altitude_m", 0.0))
        )
        if o
        else None
    )
    try:
        return Frontend(sources, origin, utc_anchor=reader.utc_anchor)
    except ConfigError as e:  # a codec option in the manifest that the codec refuses
        raise SessionError(f"{reader.path / MANIFEST}: {e}") from None


class SessionDecoder:
    """Iterate a session's frames and rejections in host-time order.

    ``realtime`` paces the output at the recording's own speed (``speed`` times faster);
    otherwise as fast as possible. Torn lines of the files become ``torn_line`` rejections so
    nothing is lost without a trace.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.reader = SessionReader(path)
        self.frontend = frontend_for(self.reader)
        self.transport = SessionTransport(
            self.reader, realtime=realtime, speed=speed, clock=clock, sleep=sleep
        )
        self.acquisition = Acquisition([self.transport], threaded=False, batch=POLL_BATCH)
        self.last_t_host_s: float | None = None
        self._torn_seen = 0
        self._delivered = 0  # records handed to the frontend so far

    def _torn(self, t_host_s: float, upto: int | None = None) -> Iterator[Rejection]:
        """The torn lines met before record ``upto`` of the merged stream (all: None)."""
        torn = self.reader.torn
        before = self.reader.torn_before
        while self._torn_seen < len(torn):
            if upto is not None and (
                self._torn_seen >= len(before) or before[self._torn_seen] > upto
            ):
                return
            t = torn[self._torn_seen]
            self._torn_seen += 1
            rej = Rejection(
                t.source,
                t_host_s,
                RejectReason.TORN_LINE,
                f"{t.file}:{t.line_no}: unreadable line",
                t.text.encode(),
            )
            self.frontend.pipelines[t.source].stats.count(rej)
            yield rej

    def __iter__(self) -> Iterator[Frame | Rejection]:
        # A torn line is reported just before the first record read after it, exactly where
        # the reader met it (``SessionReader.torn_before``), however many records a poll holds.
        acq = self.acquisition
        push = self.frontend.push
        before = self.reader.torn_before
        while not acq.finished:
            recs = acq.poll(0.05)
            if not recs:
                continue
            k = self._delivered
            for rec in recs:
                self.last_t_host_s = rec.t_host_s
                if self._torn_seen < len(before) and before[self._torn_seen] <= k:
                    yield from self._torn(rec.t_host_s, k)
                k += 1
                self._delivered = k
                yield from push(rec)
        acq.stop()
        end = self.last_t_host_s if self.last_t_host_s is not None else 0.0
        yield from self._torn(end)
        yield from self.frontend.finish(end)


def decode_session(path: str | Path) -> Iterator[Frame | Rejection]:
    """Every frame and rejection of a session, as fast as possible."""
    yield from SessionDecoder(path)


def write_dump_line(fh: IO[str], item: Frame | Rejection) -> None:
    """One JSON line per frame or rejection (stable key order: byte-identical across runs)."""
    fh.write(json.dumps(to_record(item), separators=(",", ":")) + "\n")
