"""Field recording: every raw chunk / CAN frame exactly as received, with host time.

One reader thread per source blocks on its transport (with a timeout, no busy polling) and
stamps each read with ``time.monotonic()`` the moment it returns; a single writer thread owns
the :class:`~companion.session.format.SessionWriter`. A transport that fails is closed, counted and
reopened after a back-off, so an unplugged sensor never ends the recording.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.config import Config, SourceConfig
from companion.session.format import SessionWriter
from drivers.codecs.dvl_can import default_dbc_path, frame_bytes
from drivers.errors import CompanionError, TransportError
from drivers.frontend import Received
from drivers.transports import open_byte_transport, open_can_transport

log = logging.getLogger(__name__)


@dataclass
class RecordStats:
    """What the recorder saw, per source."""

    records: Counter[str] = field(default_factory=Counter)
    bytes: Counter[str] = field(default_factory=Counter)
    transport_errors: Counter[str] = field(default_factory=Counter)
    reconnects: Counter[str] = field(default_factory=Counter)


class Recorder:
    """Record every configured source into a session directory until :meth:`stop`."""

    def __init__(
        self,
        config: Config,
        out_dir: str | Path | None,
        *,
        clock: Callable[[], float] = time.monotonic,
        reconnect_s: float = 1.0,
        read_timeout_s: float = 0.2,
        on_record: Callable[[Received], None] | None = None,
        drain_timeout_s: float = 0.2,
    ) -> None:
        """Record into ``out_dir`` (None: do not record) and hand each record to ``on_record``.

        ``on_record`` runs in the writer thread (the one calling :meth:`run_until`), after the
        record was written, so the service decodes exactly what the field log holds.
        """
        self.config = config
        self.clock = clock
        self._reconnect_s = reconnect_s
        self._timeout = read_timeout_s
        # Every CAN source's DBC (its own, else the default) is copied into the session.
        dbc_files = {
            n: str(s.codec_options.get("dbc") or default_dbc_path())
            for n, s in config.sources.items()
            if s.kind == "can"
        }
        specs = {n: s.spec() for n, s in config.sources.items()}
        origin = None
        if config.origin is not None:
            o = config.origin
            origin = {
                "latitude_deg": o.latitude_deg,
                "longitude_deg": o.longitude_deg,
                "altitude_m": o.altitude_m,
            }
        self._on_record = on_record
        self._drain_timeout = drain_timeout_s
        self.writer: SessionWriter | None = None
        if out_dir is None:
            self.stats = RecordStats()
            self._init_threads()
            return
        self.writer = SessionWriter(
            out_dir,
            specs,
            monotonic_anchor_s=clock(),
            origin=origin,
            max_file_bytes=int(config.record.max_file_mib * (1 << 20)),
            flush_interval_s=config.record.flush_interval_s,
            dbc_files=dbc_files,
            extra={"config_file": config.path},
        )
        self.stats = RecordStats()
        self._init_threads()

    def _init_threads(self) -> None:
        self._queue: queue.Queue[tuple[str, str, float, Any]] = queue.Queue(maxsize=100_000)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ready = threading.Event()
        self._opened: set[str] = set()
        self._lock = threading.Lock()

    @property
    def path(self) -> Path | None:
        return None if self.writer is None else self.writer.path

    def stop_logging(self) -> None:
        """Stop writing the field log (disk guard); reading and decoding go on."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def _reader(self, src: SourceConfig) -> None:
        name = src.name
        while not self._stop.is_set():
            try:
                if src.kind == "can":
                    bus = open_can_transport(src.transport, self.clock)
                    self._mark_open(name)
                    try:
                        while not self._stop.is_set():
                            msg = bus.recv(self._timeout)
                            if msg is not None:
                                self._queue.put(("can", name, float(msg.timestamp), msg))
                    finally:
                        bus.close()
                else:
                    port = open_byte_transport(src.transport)
                    self._mark_open(name)
                    try:
                        while not self._stop.is_set():
                            data = port.read(self._timeout)
                            if data:
                                self._queue.put(("bytes", name, self.clock(), data))
                    finally:
                        port.close()
            except TransportError as e:
                self.stats.transport_errors[name] += 1
                log.warning("source %s: %s; retrying in %.1f s", name, e, self._reconnect_s)
                self._mark_open(name)
                if self._stop.wait(self._reconnect_s):
                    return
                self.stats.reconnects[name] += 1

    def _mark_open(self, name: str) -> None:
        with self._lock:
            self._opened.add(name)
            if self._opened >= set(self.config.sources):
                self._ready.set()

    def _drain(self, block: bool) -> None:
        while True:
            try:
                kind, name, t, payload = self._queue.get(block=block, timeout=self._drain_timeout)
            except queue.Empty:
                if self.writer is not None:
                    self.writer.tick()
                return
            w = self.writer
            if kind == "can":
                if w is not None:
                    w.write_can(name, payload)
                self.stats.bytes[name] += len(payload.data)
                rec = Received(name, t, frame_bytes(payload), can=payload)
            else:
                if w is not None:
                    w.write_bytes(name, t, payload)
                self.stats.bytes[name] += len(payload)
                rec = Received(name, t, payload)
            self.stats.records[name] += 1
            if self._on_record is not None:
                self._on_record(rec)
            block = False

    def start(self) -> None:
        """Open every transport (in its own thread) and start recording."""
        for src in self.config.sources.values():
            t = threading.Thread(
                target=self._reader, args=(src,), name=f"rec-{src.name}", daemon=True
            )
            t.start()
            self._threads.append(t)

    def wait_ready(self, timeout_s: float) -> bool:
        """True once every source's transport has been tried (opened or failed once)."""
        return self._ready.wait(timeout_s)

    def run_until(
        self, should_stop: Callable[[], bool], on_idle: Callable[[], None] | None = None
    ) -> None:
        """Write what the readers deliver until ``should_stop()`` or :meth:`stop`.

        ``on_idle`` runs after every drain (at least every ``drain_timeout_s``).
        """
        while not self._stop.is_set() and not should_stop():
            self._drain(block=True)
            if on_idle is not None:
                on_idle()
        self.stop()

    def stop(self) -> None:
        """Stop the readers, write what is queued, close the session files."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._drain(block=False)
        if self.writer is not None:
            self.writer.close()


def record(
    config: Config,
    out_dir: str | Path,
    *,
    duration_s: float | None = None,
    stop_event: threading.Event | None = None,
    on_progress: Callable[[RecordStats], None] | None = None,
) -> RecordStats:
    """Record until ``duration_s`` passed, ``stop_event`` is set, or SIGINT/SIGTERM."""
    rec = Recorder(config, out_dir)
    rec.start()
    t_end = None if duration_s is None else time.monotonic() + duration_s
    last_report = time.monotonic()

    def should_stop() -> bool:
        nonlocal last_report
        now = time.monotonic()
        if on_progress is not None and now - last_report >= 1.0:
            on_progress(rec.stats)
            last_report = now
        return (t_end is not None and now >= t_end) or (
            stop_event is not None and stop_event.is_set()
        )

    try:
        rec.run_until(should_stop)
    except CompanionError:
        rec.stop()
        raise
    return rec.stats
