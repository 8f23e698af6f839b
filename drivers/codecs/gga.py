"""NMEA ``$--GGA`` codec for the reference position (RTK GPS): training labels and evaluation.

``$GPGGA,hhmmss.ss,ddmm.mmmm,N,dddmm.mmmm,E,q,nn,hdop,alt,M,geoid,M,age,station*hh`` (any
two-letter talker: GP, GN, GA, GL, ...). Decoded fields:

* UTC time of day -> ``t_sensor_s`` (seconds of the day; None when the field is empty);
* latitude / longitude (degrees and decimal minutes + hemisphere) -> signed degrees;
* fix quality (1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 estimated, ...) kept as the int; 0
  (no fix) is rejected with reason ``no_fix``. Consumers pick the qualities they trust;
* satellites in use, HDOP, altitude above mean sea level (metres) -> ``altitude_m``.

Geoid separation, DGPS age and station id are not part of :class:`ReferenceFix` and are
dropped, so a receiver's line does not re-encode byte for byte. :func:`encode_gga` writes time
with 0.001 s, minutes with 7 decimals (1e-7 arc-minute: 0.19 mm north, less east), HDOP with
0.01 and altitude with 0.001 m resolution; ``encode -> decode -> encode`` is byte-exact.
The NMEA checksum is always required.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options
from drivers.codecs.framing import LineFramer
from drivers.codecs.limits import Limit, Limits
from drivers.codecs.nmea import (
    build_sentence,
    decode_lines,
    hhmmss_to_seconds,
    parse_decimal,
    seconds_to_hhmmss,
    split_sentence,
)
from drivers.errors import (
    ConfigError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Frame, ReferenceFix, Rejection
from drivers.options import opt

N_FIELDS = 14
MINUTE_DECIMALS = 7
MIN_LINE_BYTES = 82  # NMEA-0183's longest sentence, line ending included
#: What a GNSS reference can report (``drivers/codecs/limits.py``); beyond is IMPLAUSIBLE.
LIMITS = Limits(
    "gga",
    {
        "altitude_m": Limit(-1000.0, 18_000.0, "below any shore, above the GNSS export limit"),
        "hdop": Limit(0.0, 99.99, "the widest HDOP GGA prints"),
    },
)
_TALKER = re.compile(r"[A-Z]{2}")
_INT = re.compile(r"\d+")


class FixQuality(enum.IntEnum):
    """GGA fix quality indicator (field 6). ``ReferenceFix.fix_quality`` holds the int."""

    NO_FIX = 0
    GPS = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    ESTIMATED = 6
    MANUAL = 7
    SIMULATION = 8


def _parse_int(text: str, name: str, raw: bytes) -> int:
    if not _INT.fullmatch(text):
        raise ParseError(f"field {name}: not an unsigned integer: {text!r}", raw=raw)
    return int(text)


def _parse_angle(
    text: str, hemi: str, deg_digits: int, hemis: tuple[str, str], limit: float, raw: bytes
) -> float:
    """``dddmm.mmmm`` + hemisphere -> signed degrees; ParseError when malformed or out of range."""
    m = re.fullmatch(rf"(\d{{1,{deg_digits}}})(\d{{2}}(?:\.\d*)?)", text)
    if m is None:
        raise ParseError(f"position field is not d..dmm.mmmm: {text!r}", raw=raw)
    if hemi not in hemis:
        raise ParseError(f"hemisphere {hemi!r} is not one of {'/'.join(hemis)}", raw=raw)
    minutes = float(m.group(2))
    if minutes >= 60.0:
        raise ParseError(f"minutes >= 60 in {text!r}", raw=raw)
    deg = int(m.group(1)) + minutes / 60.0
    if deg > limit:
        raise ParseError(f"position {text!r} beyond {limit:g} degrees", raw=raw)
    return -deg if hemi == hemis[1] else deg


def parse_gga(line: bytes, source: str, t_host_s: float, limits: Limits = LIMITS) -> ReferenceFix:
    """Decode one ``$--GGA`` sentence (no line ending) into a :class:`ReferenceFix`.

    Raises:
        TruncatedError: no ``*hh`` checksum, or fewer than 14 fields.
        ChecksumError: checksum malformed or wrong.
        UnsupportedError: another sentence (``$GPRMC`` ...), or altitude not in metres.
        InvalidMeasurementError: fix quality 0 (reason ``no_fix``), NaN/inf (``not_finite``).
        ImplausibleError: altitude or HDOP outside ``limits``.
        ParseError: more than 14 fields, or a field that does not parse / is out of range.
    """
    address, f = split_sentence(line, require_checksum=True)
    if len(address) != 5 or not address.endswith("GGA"):
        raise UnsupportedError(f"sentence ${address} is not GGA", raw=line)
    if len(f) < N_FIELDS:
        raise TruncatedError(f"{len(f)} fields, GGA has {N_FIELDS}", raw=line)
    if len(f) > N_FIELDS:
        raise ParseError(f"{len(f)} fields, GGA has {N_FIELDS}", raw=line)
    quality = _parse_int(f[5], "fix_quality", line)
    if quality == FixQuality.NO_FIX:
        raise InvalidMeasurementError("fix quality 0: no fix", raw=line, reason="no_fix")
    if quality > max(FixQuality):
        raise ParseError(f"fix quality {quality} outside 0..{max(FixQuality)}", raw=line)
    t_sensor_s = hhmmss_to_seconds(f[0], line) if f[0] else None
    lat = _parse_angle(f[1], f[2], 2, ("N", "S"), 90.0, line)
    lon = _parse_angle(f[3], f[4], 3, ("E", "W"), 180.0, line)
    sats = _parse_int(f[6], "satellites", line) if f[6] else None
    hdop = parse_decimal(f[7], "hdop", line) if f[7] else None
    if hdop is not None and hdop < 0.0:
        raise ParseError(f"negative hdop {hdop}", raw=line)
    alt = parse_decimal(f[8], "altitude", line) if f[8] else None
    if alt is not None and f[9] != "M":
        raise UnsupportedError(f"altitude unit {f[9]!r} is not M", raw=line)
    if hdop is not None:
        limits.check("hdop", hdop, line)
    if alt is not None:
        limits.check("altitude_m", alt, line)
    return ReferenceFix(
        source=source,
        t_host_s=t_host_s,
        latitude_deg=lat,
        longitude_deg=lon,
        altitude_m=alt,
        fix_quality=quality,
        satellites=sats,
        hdop=hdop,
        t_sensor_s=t_sensor_s,
        raw=line,
    )


def _format_angle(value_deg: float, deg_digits: int, hemis: tuple[str, str]) -> tuple[str, str]:
    """Signed degrees -> (``d..dmm.mmmmmmm``, hemisphere), rounded to 1e-7 arc-minute."""
    scale = 10**MINUTE_DECIMALS
    units = round(abs(value_deg) * 60.0 * scale)
    deg, rem = divmod(units, 60 * scale)
    minutes, frac = divmod(rem, scale)
    hemi = hemis[1] if value_deg < 0 and units else hemis[0]
    return f"{deg:0{deg_digits}d}{minutes:02d}.{frac:0{MINUTE_DECIMALS}d}", hemi


def encode_gga(fix: ReferenceFix, talker: str = "GP") -> bytes:
    """Write ``fix`` as ``$<talker>GGA,...*hh\\r\\n`` (resolutions in the module docstring).

    Empty fields for what the fix lacks (time, satellites, HDOP, altitude) and for geoid
    separation, DGPS age and station id. Raises ValueError on a talker that is not two
    upper-case letters, a position out of range or non-finite, a fix quality outside 0..8, a
    negative HDOP or satellite count, or a time of day outside [0, 86401).
    """
    if not _TALKER.fullmatch(talker):
        raise ValueError(f"talker must be two upper-case letters, got {talker!r}")
    lat, lon = fix.latitude_deg, fix.longitude_deg
    if not (math.isfinite(lat) and abs(lat) <= 90.0 and math.isfinite(lon) and abs(lon) <= 180.0):
        raise ValueError(f"position out of range: {lat!r}, {lon!r}")
    if not 0 <= fix.fix_quality <= max(FixQuality):
        raise ValueError(f"fix quality {fix.fix_quality} outside 0..{max(FixQuality)}")
    if fix.satellites is not None and fix.satellites < 0:
        raise ValueError(f"negative satellite count {fix.satellites}")
    for name, value in (("hdop", fix.hdop), ("altitude_m", fix.altitude_m)):
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if fix.hdop is not None and fix.hdop < 0.0:
        raise ValueError(f"negative hdop {fix.hdop}")
    lat_text, ns = _format_angle(lat, 2, ("N", "S"))
    lon_text, ew = _format_angle(lon, 3, ("E", "W"))
    fields = [
        f"{talker}GGA",
        "" if fix.t_sensor_s is None else seconds_to_hhmmss(fix.t_sensor_s, 3),
        lat_text,
        ns,
        lon_text,
        ew,
        str(int(fix.fix_quality)),
        "" if fix.satellites is None else f"{fix.satellites:02d}",
        "" if fix.hdop is None else f"{fix.hdop + 0.0:.2f}",
        "" if fix.altitude_m is None else f"{fix.altitude_m:.3f}",
        "" if fix.altitude_m is None else "M",
        "",  # geoid separation (not kept)
        "",
        "",  # DGPS age
        "",  # DGPS station id
    ]
    return build_sentence(",".join(fields))


@dataclass(frozen=True)
class GgaOptions:
    """``codec_options`` of a ``gga`` source: ``max_line_bytes`` (every byte before LF, at
    least NMEA's longest sentence), ``limits`` (``name = [lo, hi]`` over :data:`LIMITS`)."""

    max_line_bytes: int = opt(256, lo=MIN_LINE_BYTES)
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)


class GgaCodec:
    """Byte-stream codec for an NMEA GPS sending ``$--GGA`` (implements ByteCodec).

    Other sentences on the port (``$GPRMC``, ``$GNGSA`` ...) are ``UNSUPPORTED`` rejections;
    no-fix sentences are ``NO_FIX`` rejections (so outages are counted). Each item carries the
    host time of the chunk that completed it. ``feed`` and ``flush`` never raise on bad input,
    and work eagerly: the bytes are consumed and stamped when ``feed`` is called, not when its
    iterator is read.
    """

    def __init__(self, source: str, *, max_line_bytes: int = 256, limits: Limits = LIMITS) -> None:
        """``max_line_bytes`` counts every byte before LF. ConfigError unless an int >= 82."""
        if isinstance(max_line_bytes, bool) or not isinstance(max_line_bytes, int):
            raise ConfigError(f"gga: max_line_bytes must be an int, got {max_line_bytes!r}")
        if max_line_bytes < MIN_LINE_BYTES:
            raise ConfigError(
                f"gga: max_line_bytes must be >= {MIN_LINE_BYTES}, got {max_line_bytes}"
            )
        self.source = source
        self.limits = limits
        self._framer = LineFramer(starts=(b"$",), max_line_bytes=max_line_bytes)

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[GgaOptions]] = GgaOptions

    @classmethod
    def from_config(cls, source: str, options: GgaOptions) -> GgaCodec:
        """Build from parsed options."""
        return cls(source, max_line_bytes=options.max_line_bytes, limits=options.limits)

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> GgaCodec:
        """Build from a config table (:class:`GgaOptions`). ConfigError on an unknown key or a
        bad value."""
        return cls.from_config(source, parse_options("gga", GgaOptions, options))

    def _parse(self, line: bytes, source: str, t_host_s: float) -> ReferenceFix:
        return parse_gga(line, source, t_host_s, self.limits)

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield fixes and rejections completed by them."""
        return iter(list(decode_lines(self._framer.feed(data, t_host_s), self.source, self._parse)))

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished sentence becomes a ``TRUNCATED`` rejection."""
        return iter(list(decode_lines(self._framer.flush(t_host_s), self.source, self._parse)))
