"""Foxglove-compatible logs: a session (and what a replay made of it) as one MCAP file.

Channels (JSON encoding, each with a JSON schema; log times are UTC from the session's anchor):

* ``/<source>/fix`` -- ``foxglove.LocationFix`` of every USBL, reference and sonar fix (a
  sonar fix is converted from the local frame), at its time of validity, covariance diagonal
  from the fix's accuracy;
* ``/estimate`` -- ``foxglove.LocationFix`` of the navigation solutions: a field log's
  ``estimates.csv`` (``companion run``) or the solutions of a replay;
* ``/<source>/<kind>`` -- every decoded frame as JSON (``drivers.frames.to_record``), and
  ``/<source>/rejection`` every rejection with its reason;
* ``/health`` -- once a second of session time: per source decoded / rejected counts,
  rejections by reason, and the clock's skew and jitter;
* ``/mavlink/<MESSAGE>`` -- every MAVLink message of the session's ``.tlog`` files, decoded.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import IO, Any

from companion.session.gis import GeoPointRecord
from companion.session.replay import SessionDecoder
from drivers.errors import SessionError
from drivers.frames import Frame, ReferenceFix, Rejection, SonarFix, UsblFix, frame_kind, to_record
from drivers.geodesy import LocalFrame

#: foxglove.LocationFix, as a JSON schema (the fields Foxglove's Map panel reads).
LOCATION_FIX_SCHEMA: dict[str, Any] = {
    "title": "foxglove.LocationFix",
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "frame_id": {"type": "string"},
        "latitude": {"type": "number"},
        "longitude": {"type": "number"},
        "altitude": {"type": "number"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
        },
        "position_covariance_type": {"type": "integer", "enum": [0, 1, 2, 3]},
    },
}
COVARIANCE_UNKNOWN = 0
COVARIANCE_DIAGONAL_KNOWN = 2
_OBJECT_SCHEMA = {"type": "object"}


#: MCAP times are unsigned 64-bit nanoseconds: a time outside (a manifest created in the year
#: 9999, a tlog stamp of 2**64 us, a non-finite one) is written at the nearest end, never raised.
_MAX_NS = 2**64 - 1


def _ns(unix_s: float) -> int:
    """Unix seconds as MCAP nanoseconds, clamped to [0, 2**64 - 1] (NaN -> 0)."""
    if not unix_s > 0.0:
        return 0
    if unix_s >= _MAX_NS / 1e9:
        return _MAX_NS
    return min(_MAX_NS, round(unix_s * 1e9))


def _stamp(unix_s: float) -> dict[str, int]:
    ns = _ns(unix_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


class McapLog:
    """An MCAP file being written: one channel per topic, registered on first use."""

    def __init__(self, fh: IO[bytes]) -> None:
        from mcap.writer import Writer

        self._w = Writer(fh)
        self._w.start(profile="", library="companion-nav")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: Counter[str] = Counter()

    def _channel(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._w.register_schema(
                    name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()
                )
                self._schemas[schema_name] = sid
            ch = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = ch
        return ch

    def message(
        self,
        topic: str,
        schema_name: str,
        obj: Mapping[str, Any],
        unix_s: float,
        schema: Mapping[str, Any] = _OBJECT_SCHEMA,
    ) -> None:
        ch = self._channel(topic, schema_name, schema)
        t = _ns(unix_s)
        data = json.dumps(obj, separators=(",", ":"), default=str, allow_nan=False).encode()
        self._w.add_message(channel_id=ch, log_time=t, publish_time=t, data=data)
        self.counts[topic] += 1

    def location(
        self,
        topic: str,
        unix_s: float,
        lat: float,
        lon: float,
        alt: float,
        sigma_m: float | None,
        frame_id: str,
    ) -> None:
        var = sigma_m * sigma_m if sigma_m is not None and math.isfinite(sigma_m) else None
        self.message(
            topic,
            "foxglove.LocationFix",
            {
                "timestamp": _stamp(unix_s),
                "frame_id": frame_id,
                "latitude": lat,
                "longitude": lon,
                "altitude": alt,
                "position_covariance": [var or 0.0, 0.0, 0.0, 0.0, var or 0.0, 0.0, 0.0, 0.0, 0.0],
                "position_covariance_type": COVARIANCE_UNKNOWN
                if var is None
                else COVARIANCE_DIAGONAL_KNOWN,
            },
            unix_s,
            LOCATION_FIX_SCHEMA,
        )

    def finish(self) -> None:
        self._w.finish()


def _clean(obj: Any) -> Any:
    """JSON without NaN/inf (MCAP JSON must be strict): non-finite floats become null."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, str) and obj in ("nan", "inf", "-inf"):
        return None
    return obj


def fix_point(item: Frame, local: LocalFrame | None) -> GeoPointRecord | None:
    """A fix as a geodetic point (sonar fixes through the local frame), or None."""
    if isinstance(item, UsblFix):
        return GeoPointRecord(
            "fix",
            item.source,
            item.t_valid_s,
            item.latitude_deg,
            item.longitude_deg,
            item.horizontal_accuracy_m,
        )
    if isinstance(item, ReferenceFix):
        return GeoPointRecord(
            "fix", item.source, item.t_valid_s, item.latitude_deg, item.longitude_deg, None
        )
    if isinstance(item, SonarFix) and local is not None:
        lat, lon = local.to_geodetic(item.north_m, item.east_m)
        return GeoPointRecord(
            "fix", item.source, item.t_valid_s, lat, lon, item.horizontal_accuracy_m
        )
    return None


def read_estimates_csv(path: str | Path, local: LocalFrame) -> list[GeoPointRecord]:
    """The ``estimates.csv`` of a field log (``companion run``) as geodetic points."""
    out = []
    # errors="replace" and NULs dropped: a binary or NUL-filled file (a torn write, a disk that
    # filled up) reads as rows to skip, as does a field longer than csv's limit
    with open(path, encoding="utf-8", errors="replace", newline="") as fh:
        rows = csv.DictReader(line.replace("\0", "") for line in fh)
        while True:
            try:
                row = next(rows)
            except StopIteration:
                break
            except csv.Error:
                continue
            point = _estimate_point(row, local)
            if point is not None:
                out.append(point)
    return out


def _estimate_point(row: Mapping[str, Any], local: LocalFrame) -> GeoPointRecord | None:
    """One ``estimates.csv`` row as a point; None for a row that does not read as one."""
    try:
        t = float(row["t_valid_s"])
        n, e = float(row["north_m"]), float(row["east_m"])
        sigma = math.sqrt(max(float(row["var_north_m2"]), float(row["var_east_m2"])))
        if not all(math.isfinite(v) for v in (t, n, e, sigma)):
            raise ValueError("not finite")
        lat, lon = local.to_geodetic(n, e)
    except (KeyError, TypeError, ValueError, OverflowError):
        return None  # a torn last line of a killed run, or a value no map can show
    return GeoPointRecord("estimate", "estimate", t, lat, lon, sigma)


def tlog_messages(path: Path) -> Iterable[tuple[float, str, dict[str, Any]]]:
    """(unix time, message type, fields) of every packet of a .tlog that decodes."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    from companion.mavlink.tlog import iter_tlog_records

    mav = mav2.MAVLink(None)
    mav.robust_parsing = True
    for t, packet in iter_tlog_records(path):
        try:
            msgs = mav.parse_buffer(packet) or []
        except Exception:  # a torn or foreign packet: skipped, never fatal for an export
            continue
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            d = m.to_dict()
            d.pop("mavpackettype", None)
            yield (
                t,
                m.get_type(),
                _clean(
                    {
                        k: (list(v) if isinstance(v, tuple | bytes | bytearray) else v)
                        for k, v in d.items()
                    }
                ),
            )


def export_mcap(
    session: str | Path,
    out: str | Path,
    *,
    estimates: Iterable[GeoPointRecord] | None = None,
    tlogs: Iterable[Path] | None = None,
) -> Counter[str]:
    """Write ``session`` (and ``estimates``, else its own ``estimates.csv``; ``tlogs``, else its
    own ``*.tlog``) as an MCAP file; returns messages per topic. SessionError on a bad session."""
    dec = SessionDecoder(session)
    reader = dec.reader
    anchor = reader.utc_anchor

    def unix(t: float) -> float:
        return anchor[0] + (t - anchor[1]) if anchor is not None else t

    root = Path(session)
    with open(out, "wb") as fh:
        log = McapLog(fh)
        next_health: float | None = None
        for item in dec:
            t_host = item.t_host_s
            if isinstance(item, Rejection):
                log.message(
                    f"/{item.source}/rejection",
                    "companion.rejection",
                    _clean(to_record(item)),
                    unix(t_host),
                )
            else:
                kind = frame_kind(item)
                log.message(
                    f"/{item.source}/{kind}",
                    f"companion.{kind}",
                    _clean(to_record(item)),
                    unix(t_host),
                )
                p = fix_point(item, dec.frontend.local)
                if p is not None:
                    log.location(
                        f"/{item.source}/fix",
                        unix(p.t_s),
                        p.latitude_deg,
                        p.longitude_deg,
                        0.0,
                        p.sigma_m,
                        item.source,
                    )
            if next_health is None or t_host >= next_health:
                next_health = t_host + 1.0
                log.message("/health", "companion.health", _health(dec), unix(t_host))
        local = dec.frontend.local
        if estimates is None and (root / "estimates.csv").is_file() and local is not None:
            estimates = read_estimates_csv(root / "estimates.csv", local)
        for p in estimates or ():
            log.location(
                "/estimate",
                unix(p.t_s),
                p.latitude_deg,
                p.longitude_deg,
                0.0,
                p.sigma_m,
                "estimate",
            )
        found = tlogs if tlogs is not None else (p for p in root.glob("*.tlog") if p.is_file())
        for path in sorted(found):
            try:
                for t, kind, fields in tlog_messages(Path(path)):
                    log.message(f"/mavlink/{kind}", f"mavlink.{kind}", fields, t)
            except OSError as e:
                raise SessionError(f"{path}: cannot read the tlog: {e.strerror or e}") from None
        log.finish()
    return log.counts


def _health(dec: SessionDecoder) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, pipe in dec.frontend.pipelines.items():
        st = pipe.stats
        cs = pipe.clock_stats()
        out[name] = {
            "records": st.records,
            "decoded": dict(st.decoded),
            "rejected": dict(st.rejected),
            "clock_skew_ppm": cs.skew_ppm,
            "clock_jitter_s": cs.jitter_s,
        }
    return _clean(out)
