"""VectorNav ASCII ``$VNYMR`` codec: attitude, magnetic field, specific force and body rates.

``$VNYMR,yaw,pitch,roll,magX,magY,magZ,accelX,accelY,accelZ,gyroX,gyroY,gyroZ*cs`` with
yaw/pitch/roll in degrees, magnetic field in gauss, acceleration in m/s^2 and angular rate in
rad/s, all in the body frame. The checksum ``cs`` is one of (VectorNav register 30):

* ``hh``   -- 8-bit XOR of the bytes between ``$`` and ``*``;
* ``hhhh`` -- CRC-16/XMODEM over the same bytes;
* ``XX``   -- not computed by the unit (accepted unless ``checksum_required``).

Units are converted once, here: degrees to radians, yaw (-180..180 deg) to a heading in
[0, 2*pi). A value outside the unit's range (:data:`LIMITS`) is an IMPLAUSIBLE rejection, never
wrapped: yaw 540 is a corrupt line, not a heading of 180. The unit prints fixed decimals (attitude 0.001 deg, mag 0.0001 G, accel 0.001
m/s^2, gyro 1e-6 rad/s); :func:`encode_vnymr` writes the same layout, so re-encoding one of
the unit's lines gives its bytes back (yaw ``-000.000`` decodes to heading ``-0.0`` to keep
its sign). One spelling cannot survive: yaw ``-180.000`` is the same heading as ``+180.000``
and re-encodes as the latter.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options
from drivers.codecs.framing import Line, LineFramer, crc16_xmodem, nmea_xor
from drivers.codecs.limits import Limit, Limits
from drivers.codecs.nmea import decode_lines, is_hex, parse_decimal, split_body, split_checksum
from drivers.errors import (
    ChecksumError,
    ConfigError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Frame, InsFrame, Rejection
from drivers.options import opt

ADDRESS = "VNYMR"
TAU = 2.0 * math.pi

ChecksumKind = Literal["xor", "crc16", "none"]

# One table drives decode and encode: (field name, printed width, printed decimals).
# Widths are those of the unit's output, e.g. ``+100.949``, ``-00.0049``, ``-01.258``,
# ``-00.000018``; larger values simply print wider.
FIELDS: tuple[tuple[str, int, int], ...] = (
    ("yaw_deg", 8, 3),
    ("pitch_deg", 8, 3),
    ("roll_deg", 8, 3),
    ("mag_x_gauss", 8, 4),
    ("mag_y_gauss", 8, 4),
    ("mag_z_gauss", 8, 4),
    ("accel_x_mps2", 7, 3),
    ("accel_y_mps2", 7, 3),
    ("accel_z_mps2", 7, 3),
    ("gyro_x_radps", 10, 6),
    ("gyro_y_radps", 10, 6),
    ("gyro_z_radps", 10, 6),
)

MIN_LINE_BYTES = 128  # a $VNYMR line is about 120 bytes; a shorter limit rejects every line

_VN100 = "VN-100/VN-200 datasheet"
#: What a VectorNav unit can report (the ranges of its output and of its sensors); a line
#: outside them is IMPLAUSIBLE (``drivers/codecs/limits.py``). Yaw is printed in -180..180:
#: 540 is not a heading to wrap, it is a corrupt line. Per-axis limits for the vectors.
LIMITS = Limits(
    "vectornav",
    {
        "yaw_deg": Limit(-180.0, 180.0, "the unit prints yaw in -180..180 deg"),
        "pitch_deg": Limit(-90.0, 90.0, "pitch is within +-90 deg"),
        "roll_deg": Limit(-180.0, 180.0, "roll is within +-180 deg"),
        "mag_gauss": Limit(-2.5, 2.5, f"+-2.5 G magnetometer range, {_VN100}"),
        "accel_mps2": Limit(-16 * 9.80665, 16 * 9.80665, f"+-16 g accelerometer, {_VN100}"),
        "gyro_radps": Limit(-math.radians(2000.0), math.radians(2000.0), f"+-2000 deg/s, {_VN100}"),
    },
)
#: Field index -> limit name (the 12 values of a $VNYMR line, in FIELDS order).
_LIMIT_OF_FIELD = (
    ("yaw_deg", "pitch_deg", "roll_deg")
    + ("mag_gauss",) * 3
    + ("accel_mps2",) * 3
    + ("gyro_radps",) * 3
)


def _bounds(limits: Limits) -> tuple[tuple[float, ...], tuple[float, ...]]:
    lo = tuple(limits.bounds(n)[0] for n in _LIMIT_OF_FIELD)
    hi = tuple(limits.bounds(n)[1] for n in _LIMIT_OF_FIELD)
    return lo, hi


_DEFAULT_BOUNDS = _bounds(LIMITS)


def _verify_checksum(body: bytes, cs: bytes | None, line: bytes, required: bool) -> None:
    if cs is None:
        # The unit always ends a line with '*': without it the last field may be cut.
        raise TruncatedError("no '*' checksum field: line cut short", raw=line)
    if cs == b"XX":
        if required:
            raise ChecksumError("unchecked '*XX' line while a checksum is required", raw=line)
        return
    if not is_hex(cs) or len(cs) not in (2, 4):
        raise ChecksumError(f"malformed checksum field {cs!r}", raw=line)
    want = int(cs, 16)
    got = nmea_xor(body) if len(cs) == 2 else crc16_xmodem(body)
    if want != got:
        width = len(cs)
        raise ChecksumError(f"checksum {want:0{width}X} != computed {got:0{width}X}", raw=line)


# Fast path of parse_vnymr. A field made only of digits, signs and points is a plain
# decimal (what parse_decimal accepts) exactly when float() takes it: float's grammar needs
# a letter, a space or '_' for anything more. So one byte-class check over the fields plus
# float() rejects nothing that is accepted and accepts nothing that is rejected; whatever
# the fast path does not take goes through the full checks for the exact error.
_PREFIX = b"$" + ADDRESS.encode("ascii") + b","
_PREFIX_LEN = len(_PREFIX)
_FIELD_BYTES = b"0123456789+-.,"
_HEX_BYTES = b"0123456789abcdefABCDEF"


def parse_vnymr(
    line: bytes,
    source: str,
    t_host_s: float,
    *,
    checksum_required: bool = False,
    limits: Limits = LIMITS,
) -> InsFrame:
    """Decode one ``$VNYMR`` line (no line ending) into an :class:`InsFrame`.

    ``t_sensor_s`` is None: the message carries no time. ``raw`` keeps ``line``. Every value
    is checked against ``limits`` (:data:`LIMITS` by default).

    Raises:
        ChecksumError: XOR/CRC mismatch, malformed checksum, or ``*XX`` when
            ``checksum_required``.
        TruncatedError: no ``*`` (line cut short) or fewer than 12 fields.
        UnsupportedError: another VectorNav/NMEA sentence (``$VNINS``, ``$VNERR``, ...).
        InvalidMeasurementError: reason ``not_finite`` for a NaN/inf field.
        ImplausibleError: a value outside ``limits`` (yaw 540 deg, 1e6 m/s^2, ...).
        ParseError: more than 12 fields, a non-numeric field, non-ASCII bytes.
    """
    # Fast path: a well-formed line with a checksum that passes. Whatever it does not take
    # goes through every check in order (_parse_checked), which raises the exact error.
    v: tuple[float, ...] | None = None
    if type(line) is bytes and line.startswith(_PREFIX):
        star = line.find(b"*")
        text = line[_PREFIX_LEN:star]
        if star != -1 and not text.translate(None, _FIELD_BYTES):
            cs = line[star + 1 :]
            n = len(cs)
            if cs == b"XX":
                ok = not checksum_required
            elif (n == 2 or n == 4) and not cs.translate(None, _HEX_BYTES):
                body = line[1:star]
                ok = int(cs, 16) == (nmea_xor(body) if n == 2 else crc16_xmodem(body))
            else:
                ok = False
            if ok:
                try:
                    v = tuple(map(float, text.split(b",")))
                except ValueError:
                    v = None
                if v is not None and len(v) != len(FIELDS):
                    v = None
    if v is None:
        v = _parse_checked(line, checksum_required)
    lo, hi = _DEFAULT_BOUNDS if limits is LIMITS else _bounds(limits)
    for i, x in enumerate(v):
        if not lo[i] <= x <= hi[i]:
            limits.check(_LIMIT_OF_FIELD[i], x, line)
    # Yaw -> heading in [0, 2*pi); a signed zero keeps its sign (-0.0 is >= 0), and a
    # tiny negative yaw whose remainder rounds up to 2*pi becomes 0.
    yaw_rad = math.radians(v[0])
    if yaw_rad != 0.0:
        yaw_rad %= TAU
        if yaw_rad >= TAU:
            yaw_rad = 0.0
    # t_valid_s = t_host_s is what the frame's __post_init__ sets; giving it saves that step.
    return InsFrame(
        source,
        t_host_s,
        yaw_rad,
        math.radians(v[1]),
        math.radians(v[2]),
        v[9:12],  # type: ignore[arg-type]  # v holds 12 values: slices of 3
        v[6:9],  # type: ignore[arg-type]
        v[3:6],  # type: ignore[arg-type]
        t_host_s,
        None,
        line,
    )


def _parse_checked(line: bytes, checksum_required: bool) -> tuple[float, ...]:
    """The values of ``line`` after every check, in order; raises what parse_vnymr says."""
    body, cs = split_checksum(line)
    _verify_checksum(body, cs, line, checksum_required)
    address, fields = split_body(body, line)
    if address != ADDRESS:
        raise UnsupportedError(f"sentence ${address} is not ${ADDRESS}", raw=line)
    if len(fields) < len(FIELDS):
        raise TruncatedError(f"{len(fields)} fields, ${ADDRESS} has {len(FIELDS)}", raw=line)
    if len(fields) > len(FIELDS):
        raise ParseError(f"{len(fields)} fields, ${ADDRESS} has {len(FIELDS)}", raw=line)
    return tuple(
        [parse_decimal(text, name, line) for text, (name, _, _) in zip(fields, FIELDS, strict=True)]
    )


def _yaw_from_heading(heading_rad: float) -> float:
    """Heading (any value) -> yaw in (-180, 180] degrees, already rounded to the printed 0.001."""
    yaw = round(math.degrees(math.remainder(heading_rad, TAU)), 3)
    return yaw + 360.0 if yaw <= -180.0 else yaw


def encode_vnymr(frame: InsFrame, checksum: ChecksumKind = "xor") -> bytes:
    """Write ``frame`` as the unit does: ``$VNYMR,...*cs\\r\\n``.

    ``checksum``: ``"xor"`` (``*hh``), ``"crc16"`` (``*hhhh``) or ``"none"`` (``*XX``).
    Resolution of the result: 0.001 deg attitude, 1e-4 G, 1e-3 m/s^2, 1e-6 rad/s.

    Raises ValueError when the frame has no magnetic field, holds a non-finite value, or
    ``checksum`` is unknown (caller bugs: the codec never makes such frames).
    """
    if frame.magnetic_body_gauss is None:
        raise ValueError("$VNYMR needs magnetic_body_gauss; this frame has none")
    values: list[float] = [
        _yaw_from_heading(frame.heading_rad),
        math.degrees(frame.pitch_rad),
        math.degrees(frame.roll_rad),
        *frame.magnetic_body_gauss,
        *frame.specific_force_body_mps2,
        *frame.angular_rate_body_radps,
    ]
    if not all(math.isfinite(x) for x in values):
        raise ValueError(f"cannot encode non-finite values: {values}")
    texts = [f"{x:+0{w}.{d}f}" for x, (_, w, d) in zip(values, FIELDS, strict=True)]
    body = ",".join([ADDRESS, *texts]).encode("ascii")
    if checksum == "xor":
        cs = f"{nmea_xor(body):02X}"
    elif checksum == "crc16":
        cs = f"{crc16_xmodem(body):04X}"
    elif checksum == "none":
        cs = "XX"
    else:
        raise ValueError(f"checksum must be 'xor', 'crc16' or 'none', got {checksum!r}")
    return b"$" + body + b"*" + cs.encode("ascii") + b"\r\n"


@dataclass(frozen=True)
class VectorNavOptions:
    """``codec_options`` of a ``vectornav`` source: ``checksum_required`` (refuse lines whose
    checksum is ``XX``), ``max_line_bytes`` (every byte before LF), ``limits`` (``name = [lo,
    hi]`` over :data:`LIMITS`)."""

    checksum_required: bool = False
    max_line_bytes: int = opt(256, lo=MIN_LINE_BYTES)
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)


class VectorNavCodec:
    """Byte-stream codec for a VectorNav unit sending ``$VNYMR`` (implements ByteCodec).

    Resynchronises after garbage, baud-rate noise and cut lines (:class:`LineFramer`). Other
    sentences the unit may send (``$VNINS``, ``$VNERR``, command replies) come out as
    ``UNSUPPORTED`` rejections, not stream errors. Each frame or rejection carries the host
    time of the chunk that completed it. ``feed`` and ``flush`` never raise on bad input, and
    they work eagerly: the bytes are consumed and stamped when ``feed`` is called, not when
    its iterator is read.
    """

    def __init__(
        self,
        source: str,
        *,
        checksum_required: bool = False,
        max_line_bytes: int = 256,
        limits: Limits = LIMITS,
    ) -> None:
        """``max_line_bytes`` counts every byte before LF ('$' and CR included); ``limits``:
        the plausible range of each value (:data:`LIMITS`).

        Raises ConfigError when ``max_line_bytes`` is not an int >= 128.
        """
        if isinstance(max_line_bytes, bool) or not isinstance(max_line_bytes, int):
            raise ConfigError(f"vectornav: max_line_bytes must be an int, got {max_line_bytes!r}")
        if max_line_bytes < MIN_LINE_BYTES:
            raise ConfigError(
                f"vectornav: max_line_bytes must be >= {MIN_LINE_BYTES}, got {max_line_bytes}"
            )
        if not isinstance(checksum_required, bool):
            raise ConfigError(
                f"vectornav: checksum_required must be true/false, got {checksum_required!r}"
            )
        self.source = source
        self.checksum_required = checksum_required
        self.limits = limits
        self._framer = LineFramer(starts=(b"$",), max_line_bytes=max_line_bytes)

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[VectorNavOptions]] = VectorNavOptions

    @property
    def held_bytes(self) -> int:
        """Bytes held between feeds (see :attr:`LineFramer.held_bytes`)."""
        return self._framer.held_bytes

    @classmethod
    def from_config(cls, source: str, options: VectorNavOptions) -> VectorNavCodec:
        """Build from parsed options."""
        return cls(
            source,
            checksum_required=options.checksum_required,
            max_line_bytes=options.max_line_bytes,
            limits=options.limits,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> VectorNavCodec:
        """Build from a config table (:class:`VectorNavOptions`). Raises ConfigError on an
        unknown key or a value of the wrong type/range."""
        return cls.from_config(source, parse_options("vectornav", VectorNavOptions, options))

    def _parse(self, line: bytes, source: str, t_host_s: float) -> InsFrame:
        return parse_vnymr(
            line, source, t_host_s, checksum_required=self.checksum_required, limits=self.limits
        )

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield frames and rejections completed by them."""
        items = self._framer.feed(data, t_host_s)
        # Common case first: only lines, all good. Anything else (a discard, a line that does
        # not parse) goes through decode_lines, which makes the rejections; parsing is pure,
        # so parsing a good line again there gives the same frame.
        frames: list[Frame | Rejection] = []
        try:
            for item in items:
                if type(item) is not Line:
                    break
                frames.append(
                    parse_vnymr(
                        item.data,
                        self.source,
                        item.t_host_s,
                        checksum_required=self.checksum_required,
                        limits=self.limits,
                    )
                )
            else:
                return iter(frames)
        except ParseError:
            pass
        return iter(list(decode_lines(items, self.source, self._parse)))

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished line becomes a ``TRUNCATED`` rejection."""
        return iter(list(decode_lines(self._framer.flush(t_host_s), self.source, self._parse)))
