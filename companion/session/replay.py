"""Replay a recorded session through the very drivers and clock the bridge runs live.

``decode_session`` is the one path from a session directory to frames: ``replay``, ``inspect``,
the training-table builder and the simulator's tests all use it, so what they see is what the
service would have seen in the water.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from companion.session.format import ByteRecord, Record, SessionReader
from drivers.frames import Frame, Rejection, RejectReason, to_record
from drivers.frontend import Frontend, Received
from drivers.geodesy import GeoPoint


def to_received(rec: Record) -> Received:
    """A session record as the frontend receives it live."""
    if isinstance(rec, ByteRecord):
        return Received(rec.source, rec.t_host_s, rec.data)
    import can

    msg = can.Message(
        timestamp=rec.t_host_s,
        arbitration_id=rec.arbitration_id,
        is_extended_id=rec.is_extended_id,
        is_error_frame=rec.is_error_frame,
        is_remote_frame=rec.is_remote_frame,
        dlc=rec.dlc,
        data=rec.data,
        channel=rec.channel,
        check=False,
    )
    from drivers.codecs.dvl_can import frame_bytes

    return Received(rec.source, rec.t_host_s, frame_bytes(msg), can=msg)


def frontend_for(reader: SessionReader) -> Frontend:
    """The frontend a session's manifest describes (DBC paths resolved inside the session)."""
    sources: dict[str, dict[str, Any]] = {}
    for name, spec in reader.sources.items():
        d = spec.to_json()
        dbc = reader.dbc_path(name)
        if dbc is not None:
            d["codec_options"] = {**d["codec_options"], "dbc": str(dbc)}
        sources[name] = d
    o = reader.origin
    origin = (
        GeoPoint(
            float(o["latitude_deg"]), float(o["longitude_deg"]), float(o.get("altitude_m", 0.0))
        )
        if o
        else None
    )
    return Frontend(sources, origin, utc_anchor=reader.utc_anchor)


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
        self.realtime = realtime
        self.speed = speed
        self._sleep = sleep
        self._clock = clock
        self.last_t_host_s: float | None = None

    def __iter__(self) -> Iterator[Frame | Rejection]:
        t0_rec: float | None = None
        t0_wall = 0.0
        torn_seen = 0
        for rec in self.reader.iter_merged():
            if self.realtime:
                if t0_rec is None:
                    t0_rec, t0_wall = rec.t_host_s, self._clock()
                due = t0_wall + (rec.t_host_s - t0_rec) / self.speed
                wait = due - self._clock()
                if wait > 0:
                    self._sleep(wait)
            self.last_t_host_s = rec.t_host_s
            while torn_seen < len(self.reader.torn):
                t = self.reader.torn[torn_seen]
                torn_seen += 1
                rej = Rejection(
                    t.source,
                    rec.t_host_s,
                    RejectReason.TORN_LINE,
                    f"{t.file}:{t.line_no}: unreadable line",
                    t.text.encode(),
                )
                self.frontend.pipelines[t.source].stats.count(rej)
                yield rej
            yield from self.frontend.push(to_received(rec))
        end = self.last_t_host_s if self.last_t_host_s is not None else 0.0
        for t in self.reader.torn[torn_seen:]:
            rej = Rejection(
                t.source,
                end,
                RejectReason.TORN_LINE,
                f"{t.file}:{t.line_no}: unreadable line",
                t.text.encode(),
            )
            self.frontend.pipelines[t.source].stats.count(rej)
            yield rej
        yield from self.frontend.finish(end)


def decode_session(path: str | Path) -> Iterator[Frame | Rejection]:
    """Every frame and rejection of a session, as fast as possible."""
    yield from SessionDecoder(path)


def write_dump_line(fh: IO[str], item: Frame | Rejection) -> None:
    """One JSON line per frame or rejection (stable key order: byte-identical across runs)."""
    fh.write(json.dumps(to_record(item), separators=(",", ":")) + "\n")
