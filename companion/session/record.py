"""Field recording: every raw chunk / CAN frame exactly as received, with host time.

``companion record`` and the service's field log are the same thing: the configured sources'
transports (:mod:`drivers.transports.registry`) read by one
:class:`~companion.session.acquire.Acquisition` into a
:class:`~companion.session.format.SessionWriter`. A transport that fails is counted and reopened
after a back-off by the transport base, so an unplugged sensor never ends the recording.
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
from companion.session.format import SessionWriter
from drivers.codecs.dvl_can import default_dbc_path
from drivers.codecs.registry import codec_greeting
from drivers.transports.base import Transport
from drivers.transports.registry import open_transport


@dataclass
class RecordStats:
    """What the recorder saw, per source."""

    records: Counter[str] = field(default_factory=Counter)
    bytes: Counter[str] = field(default_factory=Counter)
    transport_errors: Counter[str] = field(default_factory=Counter)
    reconnects: Counter[str] = field(default_factory=Counter)


def open_transports(config: Config, clock: Callable[[], float] | None = None) -> list[Transport]:
    """One (not yet opened) transport per configured source, each with its codec's start-up
    commands to write after every (re)connect (a DVL's configuration and reset)."""
    out = []
    for name, spec in config.sources.items():
        t = open_transport(name, spec.kind, spec.transport, clock=clock, prefix=f"sources.{name}")
        t.greeting = codec_greeting(spec.codec, name, spec.codec_options)
        out.append(t)
    return out


def session_writer(
    config: Config,
    out_dir: str | Path,
    *,
    monotonic_anchor_s: float,
    max_file_mib: float | None = None,
) -> SessionWriter:
    """A session directory for ``config``'s sources (every CAN source's DBC copied into it)."""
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
    )


def stats_of(acq: Acquisition) -> RecordStats:
    """The per-source counts of an acquisition and its transports."""
    st = RecordStats(records=Counter(acq.stats.records), bytes=Counter(acq.stats.bytes))
    for t in acq.transports:
        st.transport_errors[t.source] = sum(t.stats.errors.values())
        st.reconnects[t.source] = t.stats.reconnects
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
    """Record until ``duration_s`` passed or ``stop_event`` is set (SIGINT/SIGTERM in the CLI)."""
    writer = session_writer(config, out_dir, monotonic_anchor_s=clock())
    acq = Acquisition(open_transports(config, clock), writer=writer)
    t_end = None if duration_s is None else time.monotonic() + duration_s
    last_report = time.monotonic()
    try:
        acq.start()
        while not (stop_event is not None and stop_event.is_set()):
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            acq.poll(0.2 if t_end is None else max(0.0, min(0.2, t_end - now)))
            if on_progress is not None and now - last_report >= 1.0:
                on_progress(stats_of(acq))
                last_report = now
    finally:
        acq.stop()
    return stats_of(acq)
