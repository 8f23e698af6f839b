"""USBL acoustic fixes: Sonardyne ``$PSONLLD`` and Kongsberg ``$PSIMSSB``, over serial or UDP.

Both are NMEA-0183 proprietary sentences; the checksum is always required. Each decoded
sentence becomes one :class:`~drivers.frames.UsblFix` (geodetic, WGS84) or one counted
rejection. Field meanings, sources and limits are in ``docs/usbl.md``; in short:

``$PSONLLD,time,beacon,A|V,lat_deg,lon_deg,depth_m,major_m,minor_m,direction_deg,depth_sigma_m,,,,``
    The error-ellipse semi-axes are read as 1-sigma metres, so the 1-sigma horizontal radial
    accuracy is the DRMS radius ``sqrt(major**2 + minor**2)`` (the RMS of the radial error; the
    same sum of north and east variances that ArduPilot adds up). Empty axes give ``None``.
    The direction and depth sigma are checked but not kept (UsblFix has no field for them).

``$PSIMSSB,time,tp_code,A|V,error_code,C|P|U|R,H|N|E,M|F|P,X,Y,depth_m,accuracy_m,info,v1,v2``
    Supported: cartesian north-up (``C,N``: X east, Y north, metres from the configured
    transceiver), UTM (``U``: X easting, Y northing in the configured zone) and geographic
    radians (``R``; the X/Y order is not documented, see :func:`parse_psimssb`). Head-up
    (``C,H``: needs the ship's heading), ``C,E`` (undocumented axes) and polar (``P``) are
    rejected as UNSUPPORTED. The expected accuracy is passed through unscaled: the sources do
    not say which confidence level it is.

Time of validity: the sentence's ``hhmmss.ss`` (UTC, when the reply was heard) becomes
``t_sensor_s`` in seconds of the day; the date is not guessed, the clock stage maps it.
One layout table per sentence drives both the decoder and the encoder (the simulator's).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping, Sequence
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
    ImplausibleError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Frame, Rejection, UsblFix
from drivers.geodesy import GeoPoint, LocalFrame, UtmZone
from drivers.options import opt

SENTENCES = ("PSONLLD", "PSIMSSB")

#: Farthest a fix may lie from the transceiver (cartesian offsets, radians disambiguation).
#: Long-range USBL systems reach about 10 km; anything far beyond is not an acoustic fix.
MAX_RANGE_M = 50_000.0
MAX_LINE_BYTES = 256
#: What a USBL fix can be (``drivers/codecs/limits.py``): a depth outside, or an offset from
#: the transceiver (cartesian and radians $PSIMSSB) beyond the range, is IMPLAUSIBLE. A
#: geodetic fix ($PSONLLD, UTM) is the USBL's own position solution from a moving ship: its
#: range is not checked against the configured transceiver point.
LIMITS = Limits(
    "usbl",
    {
        "depth_m": Limit(-20.0, 11_000.0, "surface (with its noise) to the deepest ocean"),
        "range_m": Limit(0.0, MAX_RANGE_M, "long-range USBL systems reach about 10 km"),
    },
)

# Layout tables: (field name, encoder format) in wire order, after the sentence address.
# Formats: "tN" time of day with N decimals, "s" text as given, else a float format spec.
# The decimals reproduce the checked example sentences of docs/usbl.md byte for byte.
PSONLLD_LAYOUT: tuple[tuple[str, str], ...] = (
    ("time", "t2"),
    ("beacon", "s"),
    ("status", "s"),
    ("latitude_deg", ".7f"),
    ("longitude_deg", ".8f"),
    ("depth_m", ".3f"),
    ("ellipse_major_m", ".2f"),
    ("ellipse_minor_m", ".2f"),
    ("ellipse_direction_deg", ".2f"),
    ("depth_sigma_m", ".2f"),
    ("spare_1", "s"),
    ("spare_2", "s"),
    ("spare_3", "s"),
    ("spare_4", "s"),
)
PSONLLD_MIN_FIELDS = 10  # through depth sigma; the four trailing fields are undocumented

PSIMSSB_LAYOUT: tuple[tuple[str, str], ...] = (
    ("time", "t3"),
    ("transponder", "s"),
    ("status", "s"),
    ("error_code", "s"),
    ("coordinate_system", "s"),
    ("orientation", "s"),
    ("filter", "s"),
    ("x", "s"),  # formatted per coordinate system, see _XY_FORMAT
    ("y", "s"),
    ("depth_m", ".3f"),
    ("expected_accuracy_m", ".3f"),
    ("additional_info", "s"),
    ("first_additional_value", ".6f"),
    ("second_additional_value", ".6f"),
)
PSIMSSB_MIN_FIELDS = 10  # through depth

# Field names of each sentence's layout, in wire order.
_NAMES = {
    "PSONLLD": tuple(name for name, _ in PSONLLD_LAYOUT),
    "PSIMSSB": tuple(name for name, _ in PSIMSSB_LAYOUT),
}

_XY_FORMAT = {"C": ".3f", "U": ".3f", "R": ".10f"}  # mm, mm, 1e-10 rad (0.6 mm)
_ORIENTATIONS = ("H", "N", "E")

# Kongsberg error codes, meaning as given by third-party decoders (see docs/usbl.md).
_SSB_ERROR_CODES = {
    "NRy": "no reply received",
    "AmX": "ambiguous angle in X",
    "AmY": "ambiguous angle in Y",
    "Rej": "measured, then rejected by the position filter",
    "Mi2": "second reply pulse missing",
    "Mi3": "third reply pulse missing",
    "Pre": "not measured, predicted by the filter",
}

_COMPLETE_TAIL = re.compile(rb"\*[0-9A-Fa-f]{2}\r?\Z")


# --- layout helpers -------------------------------------------------------------------------


def _named(
    address: str,
    layout: tuple[tuple[str, str], ...],
    min_fields: int,
    fields: list[str],
    raw: bytes,
) -> dict[str, str]:
    """Field texts by name; missing trailing fields are empty. Truncated / Parse errors."""
    if len(fields) < min_fields:
        raise TruncatedError(
            f"{len(fields)} fields, ${address} needs at least {min_fields}", raw=raw
        )
    if len(fields) > len(layout):
        raise ParseError(f"{len(fields)} fields, ${address} has at most {len(layout)}", raw=raw)
    padded = fields + [""] * (len(layout) - len(fields))
    names = _NAMES.get(address) or tuple(name for name, _ in layout)
    return dict(zip(names, padded, strict=True))


def _encode(address: str, layout: tuple[tuple[str, str], ...], values: Mapping[str, Any]) -> bytes:
    """Format ``values`` (by field name; absent or None -> empty) in layout order."""
    out = [address]
    for name, fmt in layout:
        value = values.get(name)
        if value is None:
            out.append("")
        elif fmt.startswith("t"):
            out.append(seconds_to_hhmmss(float(value), int(fmt[1:])))
        elif fmt == "s":
            text = str(value)
            if "," in text:
                raise ValueError(f"field {name} must not contain ',': {text!r}")
            out.append(text)
        else:
            out.append(_format_number(value, fmt, name))
    return build_sentence(",".join(out))


def _format_number(value: float, fmt: str, name: str) -> str:
    """``format(value, fmt)``, without the sign of a value that rounds to zero ("-0.000")."""
    if not math.isfinite(value):
        raise ValueError(f"field {name} must be finite, got {value!r}")
    text = format(float(value), fmt)
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def _optional(text: str, name: str, raw: bytes, *, non_negative: bool = False) -> float | None:
    if text == "":
        return None
    value = parse_decimal(text, name, raw)
    if non_negative and value < 0.0:
        raise ParseError(f"field {name}: negative: {text!r}", raw=raw)
    return value


def _time(text: str, raw: bytes) -> float | None:
    return hhmmss_to_seconds(text, raw) if text else None


def _check_position(lat: float, lon: float, raw: bytes) -> tuple[float, float]:
    if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
        raise ParseError(f"position ({lat}, {lon}) deg out of range", raw=raw)
    return lat, lon


# --- $PSONLLD -------------------------------------------------------------------------------


def parse_psonlld(line: bytes, source: str, t_host_s: float) -> UsblFix:
    """Decode one Sonardyne ``$PSONLLD`` sentence (no line ending) into a :class:`UsblFix`.

    ``horizontal_accuracy_m = sqrt(major**2 + minor**2)`` (DRMS of 1-sigma semi-axes); None
    when either axis is empty.

    Raises:
        TruncatedError: no ``*hh`` checksum, or fewer than 10 fields.
        ChecksumError: checksum malformed or wrong.
        UnsupportedError: another sentence.
        InvalidMeasurementError: status V (reason ``invalid``), NaN/inf (``not_finite``).
        ParseError: more than 14 fields, or a field that does not parse / is out of range.
    """
    address, fields = split_sentence(line, require_checksum=True)
    if address != "PSONLLD":
        raise UnsupportedError(f"sentence ${address} is not PSONLLD", raw=line)
    return _decode_psonlld(fields, line, source, t_host_s)


def _decode_psonlld(
    fields: list[str], raw: bytes, source: str, t_host_s: float, limits: Limits = LIMITS
) -> UsblFix:
    f = _named("PSONLLD", PSONLLD_LAYOUT, PSONLLD_MIN_FIELDS, fields, raw)
    if f["status"] == "V":
        spare = [f[f"spare_{i}"] for i in range(1, 5) if f[f"spare_{i}"]]
        more = f" (trailing fields: {', '.join(spare)})" if spare else ""
        raise InvalidMeasurementError(
            f"$PSONLLD status V: the USBL marks the fix invalid{more}", raw=raw
        )
    if f["status"] != "A":
        raise ParseError(f"$PSONLLD status {f['status']!r} is neither A nor V", raw=raw)
    t_sensor_s = _time(f["time"], raw)
    lat, lon = _check_position(
        parse_decimal(f["latitude_deg"], "latitude", raw),
        parse_decimal(f["longitude_deg"], "longitude", raw),
        raw,
    )
    depth = _optional(f["depth_m"], "depth", raw)
    if depth is not None:
        limits.check("depth_m", depth, raw)
    major = _optional(f["ellipse_major_m"], "ellipse_major", raw, non_negative=True)
    minor = _optional(f["ellipse_minor_m"], "ellipse_minor", raw, non_negative=True)
    _optional(f["ellipse_direction_deg"], "ellipse_direction", raw)
    _optional(f["depth_sigma_m"], "depth_sigma", raw, non_negative=True)
    accuracy = math.hypot(major, minor) if major is not None and minor is not None else None
    return UsblFix(
        source=source,
        t_host_s=t_host_s,
        latitude_deg=lat,
        longitude_deg=lon,
        depth_m=depth,
        horizontal_accuracy_m=accuracy,
        beacon=f["beacon"],
        t_sensor_s=t_sensor_s,
        raw=raw,
    )


def encode_psonlld(
    fix: UsblFix,
    ellipse_major_m: float | None = None,
    ellipse_minor_m: float | None = None,
    ellipse_direction_deg: float | None = None,
    depth_sigma_m: float | None = None,
) -> bytes:
    """Write ``fix`` as ``$PSONLLD,...*hh\\r\\n`` (status A, time from ``fix.t_sensor_s``).

    Without an explicit ellipse, a circle with the fix's DRMS accuracy is written
    (``major = minor = accuracy / sqrt(2)``, direction 0); an explicit ellipse is written as
    given, and the decoded accuracy then follows from it. Resolutions: time 0.01 s, latitude
    1e-7 deg, longitude 1e-8 deg, depth 1 mm, ellipse and sigma 0.01. Raises ValueError on a
    position out of range, one ellipse axis without the other, non-finite values, a beacon
    holding ``,`` / ``*`` / ``$``, or a time of day outside [0, 86401).
    """
    _check_encodable(fix)
    if (ellipse_major_m is None) != (ellipse_minor_m is None):
        raise ValueError("give both ellipse axes or neither")
    if ellipse_major_m is None and fix.horizontal_accuracy_m is not None:
        ellipse_major_m = ellipse_minor_m = fix.horizontal_accuracy_m / math.sqrt(2.0)
        if ellipse_direction_deg is None:
            ellipse_direction_deg = 0.0
    values = {
        "time": fix.t_sensor_s,
        "beacon": fix.beacon,
        "status": "A",
        "latitude_deg": fix.latitude_deg,
        "longitude_deg": fix.longitude_deg,
        "depth_m": fix.depth_m,
        "ellipse_major_m": ellipse_major_m,
        "ellipse_minor_m": ellipse_minor_m,
        "ellipse_direction_deg": ellipse_direction_deg,
        "depth_sigma_m": depth_sigma_m,
    }
    return _encode("PSONLLD", PSONLLD_LAYOUT, values)


def _check_encodable(fix: UsblFix) -> None:
    lat, lon = fix.latitude_deg, fix.longitude_deg
    if not (math.isfinite(lat) and abs(lat) <= 90.0 and math.isfinite(lon) and abs(lon) <= 180.0):
        raise ValueError(f"position out of range: {lat!r}, {lon!r}")
    if fix.horizontal_accuracy_m is not None and not fix.horizontal_accuracy_m >= 0.0:
        raise ValueError(f"horizontal accuracy must be >= 0, got {fix.horizontal_accuracy_m!r}")


# --- $PSIMSSB -------------------------------------------------------------------------------


def parse_psimssb(
    line: bytes,
    source: str,
    t_host_s: float,
    *,
    transceiver: GeoPoint | LocalFrame | None,
    utm_zone: str | UtmZone | None = None,
) -> UsblFix:
    """Decode one Kongsberg ``$PSIMSSB`` sentence (no line ending) into a :class:`UsblFix`.

    ``transceiver`` is where cartesian offsets start (a prebuilt :class:`LocalFrame` around it
    saves ~15 ms per call); ``utm_zone`` (``"32N"`` or a :class:`UtmZone`) is needed for ``U``.
    ``R`` (radians): no source found says which of X/Y is the latitude, so both orders are
    tried and the one within :data:`MAX_RANGE_M` of the transceiver is kept; without a
    transceiver only a value beyond +-pi/2 (necessarily the longitude) settles it.
    ``horizontal_accuracy_m`` is the sentence's expected accuracy, unscaled.

    Raises:
        TruncatedError: no ``*hh`` checksum, or fewer than 10 fields.
        ChecksumError: checksum malformed or wrong.
        UnsupportedError: another sentence; head-up, ``C,E`` or polar coordinates; cartesian
            without a transceiver; UTM without a zone; radians whose axis order stays open.
        InvalidMeasurementError: status V, a non-empty error code, filter P (predicted, not
            measured), a fix beyond :data:`MAX_RANGE_M` (reason ``invalid``); NaN/inf
            (``not_finite``).
        ParseError: more than 14 fields, or a field that does not parse / is out of range.
        ValueError: ``utm_zone`` text that is not a zone (a configuration error, not input).
    """
    address, fields = split_sentence(line, require_checksum=True)
    if address != "PSIMSSB":
        raise UnsupportedError(f"sentence ${address} is not PSIMSSB", raw=line)
    frame = LocalFrame(transceiver) if isinstance(transceiver, GeoPoint) else transceiver
    utm = UtmZone(utm_zone) if isinstance(utm_zone, str) else utm_zone
    return _decode_psimssb(fields, line, source, t_host_s, frame, utm)


def _error_code_text(code: str) -> str:
    meaning = _SSB_ERROR_CODES.get(code)
    return f"error code {code!r}" + (f" ({meaning})" if meaning else "")


def _decode_psimssb(
    fields: list[str],
    raw: bytes,
    source: str,
    t_host_s: float,
    frame: LocalFrame | None,
    utm: UtmZone | None,
    limits: Limits = LIMITS,
) -> UsblFix:
    f = _named("PSIMSSB", PSIMSSB_LAYOUT, PSIMSSB_MIN_FIELDS, fields, raw)
    status, code = f["status"], f["error_code"]
    if status == "V":
        why = f", {_error_code_text(code)}" if code else ""
        raise InvalidMeasurementError(
            f"$PSIMSSB status V: the USBL marks the fix invalid{why}", raw=raw
        )
    if status != "A":
        raise ParseError(f"$PSIMSSB status {status!r} is neither A nor V", raw=raw)
    if code:
        raise InvalidMeasurementError(f"$PSIMSSB status A with {_error_code_text(code)}", raw=raw)
    if f["filter"] == "P":
        raise InvalidMeasurementError(
            "$PSIMSSB filter P: predicted by the USBL, not measured", raw=raw
        )
    if f["filter"] not in ("M", "F"):
        raise ParseError(f"$PSIMSSB filter {f['filter']!r} is not M, F or P", raw=raw)
    system, orientation = f["coordinate_system"], f["orientation"]
    if orientation not in _ORIENTATIONS:
        raise ParseError(f"$PSIMSSB orientation {orientation!r} is not H, N or E", raw=raw)
    _check_supported(system, orientation, frame, utm, raw)
    t_sensor_s = _time(f["time"], raw)
    x = parse_decimal(f["x"], "x", raw)
    y = parse_decimal(f["y"], "y", raw)
    depth = _optional(f["depth_m"], "depth", raw)
    if depth is not None:
        limits.check("depth_m", depth, raw)
    accuracy = _optional(f["expected_accuracy_m"], "expected_accuracy", raw, non_negative=True)
    max_range_m = limits.bounds("range_m")[1]
    if system == "C":
        assert frame is not None  # _check_supported
        limits.check("range_m", math.hypot(x, y), raw)
        lat, lon = frame.to_geodetic(y, x)
    elif system == "U":
        assert utm is not None  # _check_supported
        lat, lon = _from_utm(utm, easting_m=x, northing_m=y, raw=raw)
    else:
        lat, lon = _from_radians(x, y, frame, raw, max_range_m)
    return UsblFix(
        source=source,
        t_host_s=t_host_s,
        latitude_deg=lat,
        longitude_deg=lon,
        depth_m=depth,
        horizontal_accuracy_m=accuracy,
        beacon=f["transponder"],
        t_sensor_s=t_sensor_s,
        raw=raw,
    )


def _check_supported(
    system: str, orientation: str, frame: LocalFrame | None, utm: UtmZone | None, raw: bytes
) -> None:
    """UnsupportedError for the variants this codec cannot convert honestly."""
    if system == "C":
        if orientation == "H":
            raise UnsupportedError(
                "$PSIMSSB cartesian head-up (C,H): converting needs the ship's heading at the "
                "fix time, which this codec does not have; set the USBL to north-up (C,N)",
                raw=raw,
            )
        if orientation == "E":
            raise UnsupportedError(
                "$PSIMSSB cartesian orientation E: axis convention not documented; use C,N", raw=raw
            )
        if frame is None:
            raise UnsupportedError(
                "$PSIMSSB cartesian fix is relative to the transceiver, but no transceiver "
                "position is configured (transceiver_latitude_deg / transceiver_longitude_deg)",
                raw=raw,
            )
    elif system == "P":
        raise UnsupportedError(
            "$PSIMSSB polar coordinates (P): range/bearing layout not documented; use C,N", raw=raw
        )
    elif system == "U":
        if utm is None:
            raise UnsupportedError("$PSIMSSB UTM fix (U) needs the utm_zone option", raw=raw)
    elif system != "R":
        raise ParseError(f"$PSIMSSB coordinate system {system!r} is not C, P, U or R", raw=raw)


def _from_utm(
    utm: UtmZone, *, easting_m: float, northing_m: float, raw: bytes
) -> tuple[float, float]:
    try:
        return utm.to_geodetic(easting_m, northing_m)
    except ValueError as e:
        raise ParseError(f"$PSIMSSB UTM zone {utm.zone}: {e}", raw=raw) from None


def _from_radians(
    x: float, y: float, frame: LocalFrame | None, raw: bytes, max_range_m: float = MAX_RANGE_M
) -> tuple[float, float]:
    """Latitude/longitude (deg) from X/Y radians, trying both axis orders (see parse_psimssb);
    IMPLAUSIBLE when neither order is within ``max_range_m`` of the transceiver."""
    candidates = []
    for lat_rad, lon_rad in ((x, y), (y, x)):
        if abs(lat_rad) <= math.pi / 2 and abs(lon_rad) <= math.pi:
            candidates.append((math.degrees(lat_rad), math.degrees(lon_rad)))
    if not candidates:
        raise ParseError(f"$PSIMSSB radians ({x}, {y}) are not a latitude and a longitude", raw=raw)
    if frame is not None:
        near = [c for c in candidates if math.hypot(*frame.to_local(*c)) <= max_range_m]
        if not near:
            raise ImplausibleError(
                f"$PSIMSSB radians ({x}, {y}): range_m beyond {max_range_m:.0f} m of the "
                "transceiver in either axis order",
                raw=raw,
            )
        candidates = near
    if len(candidates) == 2 and math.dist(*candidates) * 111_000.0 > 1.0:
        why = "both orders lie near the transceiver" if frame else "no transceiver configured"
        raise UnsupportedError(
            f"$PSIMSSB radians ({x}, {y}): X/Y order undocumented and {why}", raw=raw
        )
    return candidates[0]


def encode_psimssb(
    fix: UsblFix,
    *,
    transceiver: GeoPoint | LocalFrame,
    coordinate_system: str = "C",
    utm_zone: str | UtmZone | None = None,
    sw_filter: str = "M",
    additional_info: str = "N",
    first_additional_value: float | None = None,
    second_additional_value: float | None = None,
) -> bytes:
    """Write ``fix`` as ``$PSIMSSB,...*hh\\r\\n`` (status A, no error code).

    ``coordinate_system``: ``"C"`` north-up metres from ``transceiver`` (X east, Y north, 1 mm),
    ``"U"`` UTM in ``utm_zone`` (1 mm), ``"R"`` radians (X latitude, Y longitude, 1e-10 rad).
    Time 0.001 s, depth and accuracy 1 mm. Raises ValueError on another system, a missing
    zone, a cartesian offset beyond :data:`MAX_RANGE_M`, non-finite values, text fields holding
    ``,`` / ``*`` / ``$``, or a time of day outside [0, 86401).
    """
    _check_encodable(fix)
    frame = LocalFrame(transceiver) if isinstance(transceiver, GeoPoint) else transceiver
    if coordinate_system == "C":
        north, east = frame.to_local(fix.latitude_deg, fix.longitude_deg)
        if math.hypot(north, east) > MAX_RANGE_M:
            raise ValueError(f"fix is {math.hypot(north, east):.0f} m from the transceiver")
        x, y, orientation = east, north, "N"
    elif coordinate_system == "U":
        if utm_zone is None:
            raise ValueError("coordinate system U needs utm_zone")
        utm = UtmZone(utm_zone) if isinstance(utm_zone, str) else utm_zone
        x, y = utm.to_grid(fix.latitude_deg, fix.longitude_deg)
        orientation = "E"
    elif coordinate_system == "R":
        x, y, orientation = math.radians(fix.latitude_deg), math.radians(fix.longitude_deg), "N"
    else:
        raise ValueError(f"coordinate system must be C, U or R, got {coordinate_system!r}")
    xy_format = _XY_FORMAT[coordinate_system]
    values = {
        "time": fix.t_sensor_s,
        "transponder": fix.beacon,
        "status": "A",
        "coordinate_system": coordinate_system,
        "orientation": orientation,
        "filter": sw_filter,
        "x": _format_number(x, xy_format, "x"),
        "y": _format_number(y, xy_format, "y"),
        "depth_m": fix.depth_m,
        "expected_accuracy_m": fix.horizontal_accuracy_m,
        "additional_info": additional_info,
        "first_additional_value": first_additional_value,
        "second_additional_value": second_additional_value,
    }
    return _encode("PSIMSSB", PSIMSSB_LAYOUT, values)


# --- codec ----------------------------------------------------------------------------------


def _terminate_complete_sentence(data: bytes) -> bytes:
    """Append LF when ``data`` ends with a complete ``*hh`` checksum (optionally CR).

    A UDP datagram often holds sentences without a final line ending; the sentence is complete
    at its checksum, and waiting for an LF that never comes would lose it when the next
    datagram's ``$`` arrives. On serial the real CR LF then follows as idle-line noise.
    """
    # The tail is at most 4 bytes long: search only there (same answer, no scan of the rest).
    return data + b"\n" if _COMPLETE_TAIL.search(data, max(0, len(data) - 4)) else data


@dataclass(frozen=True)
class UsblOptions:
    """``codec_options`` of a ``usbl`` source (docs/usbl.md): the transceiver's position
    (``transceiver_latitude_deg`` and ``_longitude_deg`` together, ``transceiver_altitude_m``
    with them) and ``utm_zone`` (``"32N"``) for ``$PSIMSSB`` fixes given in local or UTM
    coordinates, the ``sentences`` to accept, ``limits`` (``name = [lo, hi]`` over
    :data:`LIMITS`)."""

    transceiver_latitude_deg: float | None = None
    transceiver_longitude_deg: float | None = None
    transceiver_altitude_m: float | None = None
    utm_zone: str | None = None
    sentences: tuple[str, ...] = opt(SENTENCES)
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)

    def __post_init__(self) -> None:
        lat, lon = self.transceiver_latitude_deg, self.transceiver_longitude_deg
        if (lat is None) != (lon is None):
            raise ConfigError("give both transceiver_latitude_deg and _longitude_deg")
        if lat is None and self.transceiver_altitude_m is not None:
            raise ConfigError("transceiver_altitude_m given without a transceiver position")
        self.transceiver()  # its range
        unknown = sorted(set(self.sentences) - set(SENTENCES))
        if unknown or not self.sentences:
            raise ConfigError(
                f"sentences: must be a non-empty subset of {', '.join(SENTENCES)}, "
                f"got {list(self.sentences)!r}"
            )
        if self.utm_zone is not None:
            try:
                UtmZone(self.utm_zone)
            except ValueError as e:
                raise ConfigError(f"utm_zone: {e}") from None

    def transceiver(self) -> GeoPoint | None:
        """The transceiver's position, if given (ConfigError when it is out of range)."""
        lat, lon = self.transceiver_latitude_deg, self.transceiver_longitude_deg
        if lat is None or lon is None:
            return None
        alt = self.transceiver_altitude_m
        try:
            return GeoPoint(lat, lon, 0.0 if alt is None else alt)
        except ValueError as e:
            raise ConfigError(f"transceiver position: {e}") from None


class UsblCodec:
    """Byte-stream codec for a USBL sending ``$PSONLLD`` / ``$PSIMSSB`` (implements ByteCodec).

    Serial chunks and UDP datagrams (one or several sentences each) go through the same
    :class:`LineFramer`. Sentences not in ``sentences`` and other sentences are UNSUPPORTED
    rejections; every bad input is a counted rejection, ``feed`` and ``flush`` never raise.
    """

    def __init__(
        self,
        source: str,
        *,
        transceiver: GeoPoint | None = None,
        utm_zone: str | None = None,
        sentences: Sequence[str] = SENTENCES,
        limits: Limits = LIMITS,
    ) -> None:
        """ConfigError on a transceiver that is not a GeoPoint, a bad UTM zone or an unknown
        or empty sentence list."""
        if transceiver is not None and not isinstance(transceiver, GeoPoint):
            raise ConfigError(f"usbl: transceiver must be a GeoPoint, got {transceiver!r}")
        if isinstance(sentences, str) or not all(isinstance(s, str) for s in sentences):
            raise ConfigError(f"usbl: sentences must be a list of names, got {sentences!r}")
        unknown = sorted(set(sentences) - set(SENTENCES))
        if unknown or not sentences:
            raise ConfigError(
                f"usbl: sentences must be a non-empty subset of {', '.join(SENTENCES)}, "
                f"got {list(sentences)!r}"
            )
        try:
            self._utm = UtmZone(utm_zone) if utm_zone is not None else None
        except ValueError as e:
            raise ConfigError(f"usbl: utm_zone: {e}") from None
        self.source = source
        self.transceiver = transceiver
        self.limits = limits
        self._frame = LocalFrame(transceiver) if transceiver is not None else None
        self._sentences = frozenset(sentences)
        self._framer = LineFramer(starts=(b"$",), max_line_bytes=MAX_LINE_BYTES)

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[UsblOptions]] = UsblOptions

    @classmethod
    def from_config(cls, source: str, options: UsblOptions) -> UsblCodec:
        """Build from parsed options."""
        return cls(
            source,
            transceiver=options.transceiver(),
            utm_zone=options.utm_zone,
            sentences=options.sentences,
            limits=options.limits,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> UsblCodec:
        """Build from a config table (:class:`UsblOptions`). ConfigError on an unknown key, a
        transceiver latitude without longitude (or the reverse) or a bad value."""
        return cls.from_config(source, parse_options("usbl", UsblOptions, options))

    def _parse(self, line: bytes, source: str, t_host_s: float) -> UsblFix:
        address, fields = split_sentence(line, require_checksum=True)
        if address not in self._sentences:
            known = "not enabled for this source" if address in SENTENCES else "not a USBL fix"
            raise UnsupportedError(f"sentence ${address}: {known}", raw=line)
        if address == "PSONLLD":
            return _decode_psonlld(fields, line, source, t_host_s, self.limits)
        return _decode_psimssb(fields, line, source, t_host_s, self._frame, self._utm, self.limits)

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield fixes and rejections completed by them."""
        chunks = self._framer.feed(_terminate_complete_sentence(data), t_host_s)
        yield from decode_lines(chunks, self.source, self._parse)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished sentence becomes a ``TRUNCATED`` rejection."""
        yield from decode_lines(self._framer.flush(t_host_s), self.source, self._parse)
