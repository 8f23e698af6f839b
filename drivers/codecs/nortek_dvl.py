"""Nortek DVL bottom track: ``$PNORBT7`` and ``$PNORBT9`` (NMEA-0183, XOR checksum required).

``$PNORBT7,time,dt1,dt2,vx,vy,vz,fom,d1,d2,d3,d4*hh``
    ping time (Unix seconds, the DVL's clock), dt1 (s, trigger to centre of the bottom echo),
    dt2 (s, centre of the echo to the start of this sentence), velocity X/Y/Z (m/s, instrument
    axes), figure of merit (m/s), vertical distance of beams 1-4 (m).
``$PNORBT9``: the same, then battery (V), speed of sound (m/s), pressure (dBar), temperature
    (deg C) and a hexadecimal status word.

Nortek's invalid markers: velocity -32.768 (the velocity is then not valid), distance 0.0
(that beam has no bottom), FOM 10.0 (no bottom lock: not valid, no figure of merit). An
invalid frame keeps the numbers as sent (it is delivered, never used). Every decoded sentence is one
:class:`DvlFrame`: body velocity through ``body_from_instrument``, altitude = mean of the valid
beam distances (None without one), ``t_sensor_s`` = ping time + dt1 (the centre of the echo:
when the velocity was valid). ``docs/nortek_pd6.md`` has the details.
"""

from __future__ import annotations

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
    rotation_field,
)
from drivers.codecs.framing import LineFramer
from drivers.codecs.limits import Limits
from drivers.codecs.nmea import build_sentence, parse_decimal, split_sentence
from drivers.errors import ParseError, TruncatedError, UnsupportedError
from drivers.frames import DvlFrame, Frame, Rejection
from drivers.options import opt

INVALID_VELOCITY_MPS = -32.768
INVALID_FOM_MPS = 10.0
MAX_LINE_BYTES = 256
BT7_FIELDS = ("time", "dt1", "dt2", "vx", "vy", "vz", "fom", "d1", "d2", "d3", "d4")
BT9_FIELDS = (
    *BT7_FIELDS,
    "battery_v",
    "sound_speed_mps",
    "pressure_dbar",
    "temperature_c",
    "status",
)
_FORMATS = {
    "time": ".4f",
    "dt1": ".3f",
    "dt2": ".3f",
    "vx": ".4f",
    "vy": ".4f",
    "vz": ".4f",
    "fom": ".2f",
    "d1": ".2f",
    "d2": ".2f",
    "d3": ".2f",
    "d4": ".2f",
    "battery_v": ".1f",
    "sound_speed_mps": ".1f",
    "pressure_dbar": ".1f",
    "temperature_c": ".1f",
}
#: What the DVL can report (``drivers/codecs/limits.py``): the common DVL ranges. Checked
#: after the invalid markers: a -32.768 velocity or a 10.0 FOM is a marker, not a value.
LIMITS = Limits("nortek_dvl", DVL_LIMITS)


def decode_pnorbt(
    line: bytes,
    source: str,
    t_host_s: float,
    mounting: Matrix3 = IDENTITY,
    limits: Limits = LIMITS,
) -> DvlFrame:
    """One ``$PNORBT7`` / ``$PNORBT9`` line (no line ending) -> :class:`DvlFrame`.

    Raises TruncatedError (too few fields / no checksum), ChecksumError, UnsupportedError
    (another sentence), InvalidMeasurementError (``not_finite``), ImplausibleError (a value
    outside ``limits``: -34,500 m/s), ParseError (bad field).
    """
    address, fields = split_sentence(line, require_checksum=True)
    names = {"PNORBT7": BT7_FIELDS, "PNORBT9": BT9_FIELDS}.get(address)
    if names is None:
        raise UnsupportedError(f"sentence ${address} is not PNORBT7 / PNORBT9", raw=line)
    if len(fields) < len(names):
        raise TruncatedError(f"${address}: {len(fields)} fields, needs {len(names)}", raw=line)
    if len(fields) > len(names):
        raise ParseError(f"${address}: {len(fields)} fields, has {len(names)}", raw=line)
    f = dict(zip(names, fields, strict=True))
    num = {k: parse_decimal(f[k], k, line) for k in names if k != "status"}
    if "status" in f:
        text = f["status"]
        body = text[2:] if text.lower().startswith("0x") else ""
        try:
            int(body, 16)
        except ValueError:
            raise ParseError(f"${address}: status {text!r} is not 0x-hex", raw=line) from None
    v = (num["vx"], num["vy"], num["vz"])
    no_lock = abs(num["fom"] - INVALID_FOM_MPS) < 5e-3
    valid = all(abs(c - INVALID_VELOCITY_MPS) > 5e-4 for c in v) and not no_lock
    dists = [num[k] for k in ("d1", "d2", "d3", "d4") if num[k] > 0.0]
    if num["fom"] < 0 or any(num[k] < 0 for k in ("d1", "d2", "d3", "d4")):
        raise ParseError(f"${address}: negative figure of merit or distance", raw=line)
    altitude = sum(dists) / len(dists) if dists else None
    check_dvl(limits, line, v, valid, altitude, None if no_lock else num["fom"])
    return DvlFrame(
        source,
        t_host_s,
        rotate(mounting, v),
        valid,
        bool(dists) and not no_lock,
        altitude,
        None if no_lock else num["fom"],
        t_sensor_s=num["time"] + num["dt1"],
        raw=line,
    )


def encode_pnorbt(values: Mapping[str, Any], sentence: str = "PNORBT7") -> bytes:
    """A ``$PNORBT7`` / ``$PNORBT9`` line from its field values by name (the formats of
    Nortek's examples: time 0.1 ms, velocity 0.1 mm/s, FOM and distances 1 cm)."""
    names = {"PNORBT7": BT7_FIELDS, "PNORBT9": BT9_FIELDS}[sentence]
    out = [sentence]
    for n in names:
        v = values[n]
        if n == "status":
            out.append(str(v))
            continue
        text = format(float(v), _FORMATS[n])
        out.append(text[1:] if text.startswith("-") and float(text) == 0.0 else text)
    return build_sentence(",".join(out))


def encode_frame(frame: DvlFrame, sentence: str = "PNORBT7", dt1_s: float = 0.0) -> bytes:
    """``frame`` as a bottom-track sentence (identity mounting; invalid -> Nortek's markers)."""
    if frame.t_sensor_s is None:
        raise ValueError("PNORBT needs t_sensor_s")
    v = frame.velocity_body_mps if frame.velocity_valid else (INVALID_VELOCITY_MPS,) * 3
    d = frame.altitude_m if frame.altitude_m is not None else 0.0
    values: dict[str, Any] = {
        "time": frame.t_sensor_s - dt1_s,
        "dt1": dt1_s,
        "dt2": 0.0,
        "vx": v[0],
        "vy": v[1],
        "vz": v[2],
        "fom": frame.figure_of_merit_mps
        if frame.figure_of_merit_mps is not None
        else INVALID_FOM_MPS,
        "d1": d,
        "d2": d,
        "d3": d,
        "d4": d,
        "battery_v": 23.9,
        "sound_speed_mps": 1500.0,
        "pressure_dbar": 0.0,
        "temperature_c": 10.0,
        "status": "0x00000000",
    }
    return encode_pnorbt(values, sentence)


@dataclass(frozen=True)
class NortekDvlOptions:
    """``codec_options`` of a ``nortek_dvl`` source: ``body_from_instrument`` (3x3 rotation
    from the DVL's XYZ to body axes), ``limits`` (``name = [lo, hi]`` over :data:`LIMITS`)."""

    body_from_instrument: Matrix3 = opt(IDENTITY, parse=rotation_field)  # noqa: RUF009 (a field)
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)


class NortekDvlCodec:
    """Byte-stream codec of a Nortek DVL's ``$PNORBT7`` / ``$PNORBT9`` (implements ByteCodec);
    other Nortek sentences are counted ``unsupported`` rejections."""

    def __init__(
        self, source: str, *, mounting: Matrix3 = IDENTITY, limits: Limits = LIMITS
    ) -> None:
        self.source = source
        self.mounting = mounting
        self.limits = limits
        self._framer = LineFramer(starts=(b"$",), max_line_bytes=MAX_LINE_BYTES)

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[NortekDvlOptions]] = NortekDvlOptions

    @classmethod
    def from_config(cls, source: str, options: NortekDvlOptions) -> NortekDvlCodec:
        """Build from parsed options."""
        return cls(source, mounting=options.body_from_instrument, limits=options.limits)

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> NortekDvlCodec:
        """Build from a config table (:class:`NortekDvlOptions`); ConfigError on a bad one."""
        return cls.from_config(source, parse_options("nortek_dvl", NortekDvlOptions, options))

    def _parse(self, line: bytes, t_host_s: float) -> Sequence[Frame]:
        return [decode_pnorbt(line, self.source, t_host_s, self.mounting, self.limits)]

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield the frames and rejections they complete."""
        yield from decode_many(self._framer.feed(data, t_host_s), self.source, self._parse)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished sentence becomes a ``truncated`` rejection."""
        yield from decode_many(self._framer.flush(t_host_s), self.source, self._parse)
