"""Field recording: every raw chunk / CAN frame exactly as received, with host time.

``companion record`` and the service's field log are the same thing: the configured sources'
transports (:mod:`drivers.transports.registry`) read by one
:class:`~companion.session.acquire.Acquisition` into a
:class:`~companion.session.format.SessionWriter`. A transport that fails is counted and reopened
after a back-off by the transport base, so an unplugged sensor never ends the recording; the
final :class:`RecordStats` says what that cost (errors by type, inputs the backend could not
read, seconds without a reader). A disk that refuses the session's writes ends the recording
cleanly (what was written stays a readable session) with :attr:`RecordStats.log_error` set.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from companion.config import Config
from companion.session.acquire import Acquisition
from companion.session.budget import priorities_of, write_drops
from companion.session.format import SessionWriter
from drivers.codecs.dvl_can import default_dbc_path
from drivers.codecs.registry import codec_greeting
from drivers.errors import ConfigError
from drivers.transports.base import Transport
from drivers.transports.registry import open_transport


@dataclass
class RecordStats:
    """What the recorder saw, per source: records and bytes delivered, transport errors (each
    followed by a reopen) and their types, inputs the backend could not read (``bad_input``,
    by type), reopen attempts, seconds the source could not be read (``down_s``), records not
    written to disk (``dropped``), why the disk refused them (``log_error``), and the sources that
    never opened or opened but never delivered a record (``never_delivered``: a UDP socket
    opens whether or not anything sends to it)."""

    records: Counter[str] = field(default_factory=Counter)
    bytes: Counter[str] = field(default_factory=Counter)
    transport_errors: Counter[str] = field(default_factory=Counter)
    reconnects: Counter[str] = field(default_factory=Counter)
    error_types: dict[str, Counter[str]] = field(default_factory=dict)
    bad_input: dict[str, Counter[str]] = field(default_factory=dict)
    down_s: dict[str, float] = field(default_factory=dict)
    never_opened: list[str] = field(default_factory=list)
    never_delivered: list[str] = field(default_factory=list)
    dropped: Counter[str] = field(default_factory=Counter)
    log_error: str | None = None

    @property
    def lost(self) -> bool:
        """True when anything may be missing from the session."""
        return bool(
            sum(self.transport_errors.values())
            or any(sum(c.values()) for c in self.bad_input.values())
            or self.never_opened
            or self.never_delivered
            or sum(self.dropped.values())
            or self.log_error
        )

    def loss_lines(self) -> list[str]:
        """One line per source that lost something, in words (empty when nothing was lost)."""
        out = []
        for name in sorted(set(self.records) | set(self.error_types) | set(self.dropped)):
            parts = []
            if name in self.never_opened:
                parts.append("never opened")
            if name in self.never_delivered:
                parts.append("opened but never delivered a record (nothing arrived)")
            errs = self.error_types.get(name)
            if errs and sum(errs.values()):
                kinds = ", ".join(f"{k} {v}" for k, v in errs.most_common())
                parts.append(f"{sum(errs.values())} transport errors ({kinds})")
            if self.reconnects.get(name):
                parts.append(f"{self.reconnects[name]} reopen attempts")
            if self.down_s.get(name, 0.0) > 0.0:
                parts.append(f"{self.down_s[name]:.2f} s without a reader")
            bad = self.bad_input.get(name)
            if bad and sum(bad.values()):
                kinds = ", ".join(f"{k} {v}" for k, v in bad.most_common())
                parts.append(f"{sum(bad.values())} inputs the backend could not read ({kinds})")
            if self.dropped.get(name):
                parts.append(f"{self.dropped[name]} records not written to disk")
            if parts:
                out.append(f"{name}: " + ", ".join(parts))
        return out


def open_transports(config: Config, clock: Callable[[], float] | None = None) -> list[Transport]:
    """One (not yet opened) transport per configured source, each with its codec's start-up
    commands to write after every (re)connect (a DVL's configuration and reset)."""
    out = []
    for name, spec in config.sources.items():
        t = open_transport(
            name, spec.kind, spec.transport, clock=clock, prefix=f"sources.{name}.transport"
        )
        t.greeting = codec_greeting(spec.codec, name, spec.options)
        out.append(t)
    return out


def session_writer(
    config: Config,
    out_dir: str | Path,
    *,
    monotonic_anchor_s: float,
    max_file_mib: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> SessionWriter:
    """A session directory for ``config``'s sources (every CAN source's DBC copied into it).

    ``clock`` is the one that stamps the records (the transports'): the writer flushes each
    record within ``record.flush_interval_s`` of its reception (``flush_by_receive``)."""
    dbc_files = {
        n: str(s.codec_options.get("dbc") or default_dbc_path())
        for n, s in config.sources.items()
        if s.kind == "can"
    }
    origin = None
    if config.origin is not None:
        o = config.origin
        origin = {
            "latitude_deg": o.latitude_deg,
            "longitude_deg": o.longitude_deg,
            "altitude_m": o.altitude_m,
        }
    mib = config.record.max_file_mib if max_file_mib is None else max_file_mib
    return SessionWriter(
        out_dir,
        dict(config.sources),
        monotonic_anchor_s=monotonic_anchor_s,
        origin=origin,
        max_file_bytes=int(mib * (1 << 20)),
        flush_interval_s=config.record.flush_interval_s,
        dbc_files=dbc_files,
        extra={"config_file": config.path},
        clock=clock,
        flush_by_receive=True,
    )


def stats_of(acq: Acquisition) -> RecordStats:
    """The per-source counts of an acquisition, its transports and its writer."""
    st = RecordStats(records=Counter(acq.stats.records), bytes=Counter(acq.stats.bytes))
    now = time.monotonic()
    for t in acq.transports:
        ts = t.stats
        st.transport_errors[t.source] = sum(ts.errors.values())
        st.reconnects[t.source] = ts.reconnects
        st.error_types[t.source] = Counter(ts.errors)
        st.bad_input[t.source] = Counter(ts.bad_input)
        st.down_s[t.source] = ts.lost_s(now)
        if ts.opens == 0:
            st.never_opened.append(t.source)
        elif not st.records.get(t.source):
            # Open is no proof of a sensor (a UDP socket opens with nothing sending to it).
            st.never_delivered.append(t.source)
    w = acq.writer
    queues = acq.queue_status()
    if w is not None:
        st.dropped = Counter({n: c for n, c in w.dropped_records.items() if c})
        st.log_error = w.first_error
    for name, q in queues.items():  # dropped by a full queue (a flood): never written either
        if q["dropped_records"]:
            st.dropped[name] += q["dropped_records"]
    return st


def record(
    config: Config,
    out_dir: str | Path,
    *,
    duration_s: float | None = None,
    stop_event: threading.Event | None = None,
    on_progress: Callable[[RecordStats], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> RecordStats:
    """Record until ``duration_s`` passed, ``stop_event`` is set (SIGINT/SIGTERM in the CLI) or
    the disk refuses the session's writes (then :attr:`RecordStats.log_error` says why).

    Raises SessionError when the session directory cannot be created, ConfigError (located in
    the config file) when a transport's settings can never work (a UDP port in use).
    """
    writer = session_writer(config, out_dir, monotonic_anchor_s=clock(), clock=clock)
    acq = Acquisition(
        open_transports(config, clock),
        writer=writer,
        priorities=priorities_of({n: s.codec for n, s in config.sources.items()}),
        clock=clock,
    )
    t_end = None if duration_s is None else time.monotonic() + duration_s
    last_report = time.monotonic()
    try:
        acq.start()
        while not (stop_event is not None and stop_event.is_set()):
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            try:
                acq.poll(0.2 if t_end is None else max(0.0, min(0.2, t_end - now)))
            except ConfigError as e:
                raise config.error(e) from None
            if writer.error is not None:  # the disk refused: end cleanly, say it
                break
            if on_progress is not None and now - last_report >= 1.0:
                on_progress(stats_of(acq))
                last_report = now
    finally:
        acq.stop()
        write_drops(writer.path, acq.queue_status())  # a flood: what was never written
    return stats_of(acq)
