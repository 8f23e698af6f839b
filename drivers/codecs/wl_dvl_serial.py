"""Water Linked DVL A50 / A125 serial protocol: ``wrz`` velocity, ``wrp`` dead reckoning,
``wru`` transducer reports and ``wra`` / ``wrn`` answers to commands.

Every sentence is ``<name>,<fields>*<cs>`` ended by LF (CR LF accepted), with ``cs`` the vendor's
checksum: CRC-8, polynomial 0x07, initial value 0, no reflection, over every byte before ``*``,
written as two lowercase hex digits (upper case is accepted on input). Fields (``docs/wl_dvl.md``):

``wrz,vx,vy,vz,valid,altitude,fom,covariance,time_of_validity,time_of_transmission,time,status``
    m/s (x forward, y right, z down), ``y``/``n``, m, m/s, 9 values joined by ``;`` (row-major,
    m^2/s^2), microseconds (Unix epoch, the DVL's clock), microseconds, milliseconds since the
    last report, 0 ok / 1 a problem -> :class:`DvlFrame` (``t_sensor_s`` = time of validity).
``wrp,time_stamp,x,y,z,pos_std,roll,pitch,yaw,status``
    s, m, m, m, m, deg, deg, deg, 0 ok -> :class:`DvlDeadReckoning`.
``wru,id,velocity,distance,rssi,nsd``
    one transducer: m/s, m, dBm, dBm -> :class:`DvlBeams` with one beam (valid when its
    distance is positive).
``wra`` / ``wrn``
    acknowledgement -> :class:`DeviceResponse`; negative acknowledgement -> ``refused``.

The driver writes ``wcr`` (reset dead reckoning) at every (re)connect when
``reset_dead_reckoning_on_connect`` is set (:meth:`WlDvlSerialCodec.startup_commands`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options
from drivers.codecs.dvl_common import (
    DVL_LIMITS,
    IDENTITY,
    Matrix3,
    check_dvl,
    decode_many,
    rotate,
    rotate_covariance,
    rotation_field,
)
from drivers.codecs.framing import LineFramer
from drivers.codecs.limits import Limit, Limits
from drivers.codecs.nmea import parse_decimal
from drivers.codecs.numbers import finite_int, finite_text, show
from drivers.errors import (
    ChecksumError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import (
    DeviceResponse,
    DvlBeam,
    DvlBeams,
    DvlDeadReckoning,
    DvlFrame,
    Frame,
    Rejection,
)
from drivers.options import opt

MAX_LINE_BYTES = 512
_NON_PRINTABLE = re.compile(rb"[^\x20-\x7e]")
_INT = re.compile(r"[+-]?\d+")
_FLOAT = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
#: What the DVL can report (``drivers/codecs/limits.py``): the common DVL ranges, plus the
#: dead-reckoning attitude of ``wrp`` (logged, never fused).
LIMITS = Limits(
    "wl_dvl_serial",
    {
        **DVL_LIMITS,
        "attitude_deg": Limit(-360.0, 360.0, "roll, pitch, yaw in either sign convention"),
    },
)

#: Field layouts after the sentence name: (field name, encoder format).
WRZ_LAYOUT: tuple[tuple[str, str], ...] = (
    ("vx", ".3f"),
    ("vy", ".3f"),
    ("vz", ".3f"),
    ("valid", "s"),
    ("altitude", ".2f"),
    ("fom", ".3f"),
    ("covariance", "cov"),
    ("time_of_validity", "d"),
    ("time_of_transmission", "d"),
    ("time", ".2f"),
    ("status", "d"),
)
WRP_LAYOUT: tuple[tuple[str, str], ...] = (
    ("time_stamp", ".3f"),
    ("x", ".3f"),
    ("y", ".3f"),
    ("z", ".3f"),
    ("pos_std", ".3f"),
    ("roll", ".1f"),
    ("pitch", ".1f"),
    ("yaw", ".1f"),
    ("status", "d"),
)
WRU_LAYOUT: tuple[tuple[str, str], ...] = (
    ("id", "d"),
    ("velocity", ".3f"),
    ("distance", ".3f"),
    ("rssi", ".1f"),
    ("nsd", ".1f"),
)
LAYOUTS = {"wrz": WRZ_LAYOUT, "wrp": WRP_LAYOUT, "wru": WRU_LAYOUT}


def crc8_07(data: bytes) -> int:
    """CRC-8 (poly 0x07, init 0, no reflection, no final XOR): the Water Linked checksum."""
    crc = 0
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def build(body: str) -> bytes:
    """``"wrz,..."`` -> ``b"wrz,...*hh\\r\\n"`` with the lowercase CRC-8 checksum."""
    data = body.encode("ascii")
    if _NON_PRINTABLE.search(data) or b"*" in data:
        raise ValueError(f"sentence body must be printable ASCII without '*': {body!r}")
    return data + b"*" + f"{crc8_07(data):02x}".encode() + b"\r\n"


def split(line: bytes) -> tuple[str, list[str]]:
    """Check a sentence's checksum and split it into (name, fields). ParseError subclasses."""
    body, star, cs = line.rpartition(b"*")
    if not star:
        raise TruncatedError("no '*hh' checksum: cut short", raw=line)
    if len(cs) != 2 or not re.fullmatch(rb"[0-9a-fA-F]{2}", cs):
        raise ChecksumError(f"malformed checksum field {cs!r}", raw=line)
    want, got = int(cs, 16), crc8_07(body)
    if want != got:
        raise ChecksumError(f"checksum {want:02x} != computed CRC-8 {got:02x}", raw=line)
    if _NON_PRINTABLE.search(body):
        raise ParseError("byte outside printable ASCII in sentence", raw=line)
    parts = body.decode("ascii").split(",")
    return parts[0], parts[1:]


def _float(text: str, name: str, raw: bytes) -> float:
    if _FLOAT.fullmatch(text):
        return finite_text(text, name, raw)  # a digit run or exponent too big: not_finite
    if _NON_FINITE.fullmatch(text):
        raise InvalidMeasurementError(
            f"{name}: not finite: {show(text)}", raw=raw, reason="not_finite"
        )
    return parse_decimal(text, name, raw)  # raises the right error for anything else


def _int(text: str, name: str, raw: bytes) -> int:
    """An integer field whose float image is finite (a 310-digit time of validity is not)."""
    if not _INT.fullmatch(text):
        raise ParseError(f"{name}: not an integer: {show(text)}", raw=raw)
    try:
        value = int(text)
    except ValueError:  # more digits than sys.int_max_str_digits
        raise InvalidMeasurementError(
            f"{name}: {len(text)}-digit integer", raw=raw, reason="not_finite"
        ) from None
    return finite_int(value, name, raw)


def _fields(name: str, fields: list[str], raw: bytes) -> dict[str, str]:
    layout = LAYOUTS[name]
    if len(fields) < len(layout):
        raise TruncatedError(f"{name}: {len(fields)} fields, needs {len(layout)}", raw=raw)
    if len(fields) > len(layout):
        raise ParseError(f"{name}: {len(fields)} fields, has {len(layout)}", raw=raw)
    return dict(zip((n for n, _ in layout), fields, strict=True))


def decode_sentence(
    line: bytes,
    source: str,
    t_host_s: float,
    mounting: Matrix3 = IDENTITY,
    limits: Limits = LIMITS,
) -> list[Frame]:
    """Frames of one sentence without its line ending (see the module docstring). ParseError
    subclasses on bad input; ImplausibleError for a value outside ``limits``."""
    name, fields = split(line)
    if name == "wrz":
        f = _fields(name, fields, line)
        v = tuple(_float(f[k], k, line) for k in ("vx", "vy", "vz"))
        if f["valid"] not in ("y", "n"):
            raise ParseError(f"wrz: valid must be y or n, got {f['valid']!r}", raw=line)
        cov_text = f["covariance"].split(";")
        if len(cov_text) != 9:
            raise ParseError(f"wrz: covariance has {len(cov_text)} values, needs 9", raw=line)
        cov = tuple(_float(c, "covariance", line) for c in cov_text)
        altitude = _float(f["altitude"], "altitude", line)
        fom = _float(f["fom"], "fom", line)
        if fom < 0:
            raise ParseError(f"wrz: negative figure of merit {fom!r}", raw=line)
        tov = _int(f["time_of_validity"], "time_of_validity", line)
        _int(f["time_of_transmission"], "time_of_transmission", line)
        _float(f["time"], "time", line)
        _int(f["status"], "status", line)
        valid = f["valid"] == "y"
        check_dvl(limits, line, v, valid, altitude if altitude >= 0 else None, fom)
        return [
            DvlFrame(
                source,
                t_host_s,
                rotate(mounting, (v[0], v[1], v[2])),
                valid,
                valid,
                altitude if altitude >= 0 else None,
                fom,
                velocity_covariance_body_m2ps2=rotate_covariance(mounting, cov),
                t_sensor_s=tov / 1e6,
                raw=line,
            )
        ]
    if name == "wrp":
        f = _fields(name, fields, line)
        _float(f["time_stamp"], "time_stamp", line)
        pos = tuple(_float(f[k], k, line) for k in ("x", "y", "z"))
        std = _float(f["pos_std"], "pos_std", line)
        att = tuple(_float(f[k], k, line) for k in ("roll", "pitch", "yaw"))
        limits.check_all("attitude_deg", att, line)
        return [
            DvlDeadReckoning(
                source,
                t_host_s,
                (pos[0], pos[1], pos[2]),
                std if std >= 0 else None,
                math.radians(att[0]),
                math.radians(att[1]),
                math.radians(att[2]),
                _int(f["status"], "status", line) == 0,
                raw=line,
            )
        ]
    if name == "wru":
        f = _fields(name, fields, line)
        distance = _float(f["distance"], "distance", line)
        beam = DvlBeam(
            _int(f["id"], "id", line),
            _float(f["velocity"], "velocity", line),
            distance,
            _float(f["rssi"], "rssi", line),
            _float(f["nsd"], "nsd", line),
            distance > 0,
        )
        return [DvlBeams(source, t_host_s, (beam,), raw=line)]
    if name == "wra":
        return [DeviceResponse(source, t_host_s, "command", ",".join(fields), raw=line)]
    if name == "wrn":
        raise InvalidMeasurementError(
            f"the DVL refused a command (wrn{',' + ','.join(fields) if fields else ''})",
            raw=line,
            reason="refused",
        )
    raise UnsupportedError(f"sentence {name!r} is not decoded", raw=line)


def _fmt(value: Any, fmt: str) -> str:
    if fmt == "s":
        return str(value)
    if fmt == "d":
        return str(int(value))
    if fmt == "cov":
        return ";".join(format(float(c), "g") for c in value)
    text = format(float(value), fmt)
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def encode(name: str, values: Mapping[str, Any]) -> bytes:
    """One sentence from its field values by name, in the layout's formats (the simulator's
    and the tests' writer; the formats reproduce the vendor's examples byte for byte)."""
    layout = LAYOUTS[name]
    return build(",".join([name, *(_fmt(values[n], f) for n, f in layout)]))


def encode_wrz(
    frame: DvlFrame,
    *,
    time_of_transmission_us: int | None = None,
    time_ms: float = 0.0,
    status: int = 0,
) -> bytes:
    """A ``wrz`` sentence of ``frame`` (identity mounting). ValueError without t_sensor_s."""
    if frame.t_sensor_s is None or frame.figure_of_merit_mps is None:
        raise ValueError("wrz needs t_sensor_s and figure_of_merit_mps")
    tov = round(frame.t_sensor_s * 1e6)
    return encode(
        "wrz",
        {
            "vx": frame.velocity_body_mps[0],
            "vy": frame.velocity_body_mps[1],
            "vz": frame.velocity_body_mps[2],
            "valid": "y" if frame.velocity_valid else "n",
            "altitude": -1.0 if frame.altitude_m is None else frame.altitude_m,
            "fom": frame.figure_of_merit_mps,
            "covariance": frame.velocity_covariance_body_m2ps2 or (0.0,) * 9,
            "time_of_validity": tov,
            "time_of_transmission": tov
            if time_of_transmission_us is None
            else time_of_transmission_us,
            "time": time_ms,
            "status": status,
        },
    )


def encode_command(command: str) -> bytes:
    """A serial command line (``wcr``: reset dead reckoning, ``wcv``: version), checksummed."""
    if not re.fullmatch(r"wc[a-z]", command):
        raise ValueError(f"not a Water Linked serial command: {command!r}")
    return build(command).replace(b"\r\n", b"\n")


@dataclass(frozen=True)
class WlDvlSerialOptions:
    """``codec_options`` of a ``wl_dvl_serial`` source: ``body_from_instrument`` (3x3
    rotation), ``reset_dead_reckoning_on_connect``, ``limits`` (``name = [lo, hi]`` over
    :data:`LIMITS`)."""

    body_from_instrument: Matrix3 = opt(IDENTITY, parse=rotation_field)  # noqa: RUF009 (a field)
    reset_dead_reckoning_on_connect: bool = False
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)

    def startup_commands(self) -> bytes:
        """What the transport writes after every (re)open: a reset, if asked for."""
        return encode_command("wcr") if self.reset_dead_reckoning_on_connect else b""


class WlDvlSerialCodec:
    """Byte-stream codec of the Water Linked serial sentences (implements ByteCodec)."""

    def __init__(
        self,
        source: str,
        *,
        mounting: Matrix3 = IDENTITY,
        reset_dead_reckoning_on_connect: bool = False,
        limits: Limits = LIMITS,
    ) -> None:
        self.source = source
        self.mounting = mounting
        self.limits = limits
        self.reset_on_connect = reset_dead_reckoning_on_connect
        self._framer = LineFramer(starts=(b"wr",), max_line_bytes=MAX_LINE_BYTES)

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[WlDvlSerialOptions]] = WlDvlSerialOptions

    @classmethod
    def from_config(cls, source: str, options: WlDvlSerialOptions) -> WlDvlSerialCodec:
        """Build from parsed options."""
        return cls(
            source,
            mounting=options.body_from_instrument,
            reset_dead_reckoning_on_connect=options.reset_dead_reckoning_on_connect,
            limits=options.limits,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> WlDvlSerialCodec:
        """Build from a config table (:class:`WlDvlSerialOptions`); ConfigError on a bad one."""
        return cls.from_config(source, parse_options("wl_dvl_serial", WlDvlSerialOptions, options))

    def startup_commands(self) -> bytes:
        """Written by the transport after every (re)open (as :class:`WlDvlSerialOptions`)."""
        return encode_command("wcr") if self.reset_on_connect else b""

    def _parse(self, line: bytes, t_host_s: float) -> Sequence[Frame]:
        return decode_sentence(line, self.source, t_host_s, self.mounting, self.limits)

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield the frames and rejections they complete."""
        yield from decode_many(self._framer.feed(data, t_host_s), self.source, self._parse)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished sentence becomes a ``truncated`` rejection."""
        yield from decode_many(self._framer.flush(t_host_s), self.source, self._parse)
