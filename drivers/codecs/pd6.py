"""Teledyne RDI PD6 output (and DVLs that emulate it): ``:TS``, ``:BI``, ``:BS``, ``:BE``, ``:BD``.

PD6 is ASCII, one record per line starting with ``:``, no checksum. Velocities are integer
mm/s, -32768 when not measured; each velocity record ends with its status ``A`` (good) or ``V``.

``:TS,YYMMDDHHmmsshh,salinity,temperature,depth,speed of sound,BIT``  time of the ensemble (UTC,
    hundredths of a second) -> the sensor time of the frames that follow.
``:BI,x,y,z,error,status``  bottom track, instrument axes (mm/s); error velocity (mm/s).
``:BS,transverse,longitudinal,normal,status``  bottom track, ship axes (mm/s): starboard,
    forward, up.
``:BE,east,north,up,status``  bottom track, earth axes (mm/s). Checked, not kept.
``:BD,east,north,up,range,time``  distance made good (m), range to bottom (m), time since the
    last good bottom velocity (s).

One :class:`DvlFrame` per ensemble, written when its ``:BD`` arrives (or when the next ensemble
starts without one): velocity from ``:BS`` mapped to body axes (forward = longitudinal, right =
transverse, down = -normal) or, with ``velocity_from = "instrument"``, from ``:BI`` through
``body_from_instrument``; figure of merit = |error velocity| of ``:BI`` when present (both are
quality measures in m/s; see ``docs/nortek_pd6.md``); altitude = the ``:BD`` range.
``t_sensor_s`` = the ``:TS`` time as seconds of the UTC day.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options
from drivers.codecs.dvl_common import (
    DVL_LIMITS,
    IDENTITY,
    Matrix3,
    decode_many,
    rotate,
    rotation_field,
)
from drivers.codecs.framing import LineFramer
from drivers.codecs.limits import Limits
from drivers.codecs.numbers import finite_text
from drivers.errors import ConfigError, ParseError, TruncatedError, UnsupportedError
from drivers.frames import DvlFrame, Frame, Rejection
from drivers.options import opt

INVALID_MMPS = -32768
MAX_LINE_BYTES = 128
RECORDS = ("TS", "BI", "BS", "BE", "BD")
_INT = re.compile(r"[+-]?\d{1,6}")
_DEC = re.compile(r"[+-]?\d+(?:\.\d*)?")
_TS = re.compile(r"(\d{2})(\d{2})(\d{2})(\d{2})(\d{2})(\d{2})(\d{2})")
_FIELDS = {"TS": 6, "BI": 5, "BS": 4, "BE": 4, "BD": 5}
#: What the DVL can report (``drivers/codecs/limits.py``): the common DVL ranges. Velocities
#: are checked when their record says ``A`` and are not -32768 (PD6's only invalid marker, so
#: +99999 mm/s with ``A`` is a value, and an implausible one); the range when not 0 (none).
LIMITS = Limits("pd6", DVL_LIMITS)


@dataclass(frozen=True)
class Pd6Options:
    """``codec_options`` of a ``pd6`` source: ``velocity_from`` (``"ship"``: :BS, default;
    ``"instrument"``: :BI through ``body_from_instrument``), ``body_from_instrument`` (3x3
    rotation), ``limits`` (``name = [lo, hi]`` over :data:`LIMITS`)."""

    body_from_instrument: Matrix3 = opt(IDENTITY, parse=rotation_field)  # noqa: RUF009 (a field)
    velocity_from: str = opt("ship", choices=("ship", "instrument"))
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)


@dataclass
class _Ensemble:
    t_sensor_s: float | None = None
    bi: tuple[tuple[int, int, int, int], bool] | None = None
    bs: tuple[tuple[int, int, int], bool] | None = None
    range_m: float | None = None
    raw: list[bytes] = field(default_factory=list)

    @property
    def has_velocity(self) -> bool:
        return self.bi is not None or self.bs is not None


def _int(text: str, name: str, raw: bytes) -> int:
    if not _INT.fullmatch(text):
        raise ParseError(f"{name}: not an integer: {text!r}", raw=raw)
    return int(text)


def _dec(text: str, name: str, raw: bytes) -> float:
    if not _DEC.fullmatch(text):
        raise ParseError(f"{name}: not a number: {text!r}", raw=raw)
    return finite_text(text, name, raw)


def _check_velocity(limits: Limits, values: Sequence[int], ok: bool, raw: bytes) -> None:
    """ImplausibleError for a measured (``A``, not -32768) velocity outside ``limits``."""
    if ok:
        limits.check_all("velocity_mps", [v / 1000.0 for v in values if v != INVALID_MMPS], raw)


def _status(text: str, raw: bytes) -> bool:
    if text not in ("A", "V"):
        raise ParseError(f"status must be A or V, got {text!r}", raw=raw)
    return text == "A"


def split_record(line: bytes) -> tuple[str, list[str]]:
    """``b":BS,+00100,..."`` -> ``("BS", ["+00100", ...])`` with the field count checked."""
    if not line.startswith(b":") or re.search(rb"[^\x20-\x7e]", line):
        raise ParseError("not a PD6 record (':' and printable ASCII)", raw=line)
    parts = line[1:].decode("ascii").split(",")
    name, fields = parts[0], [p.strip() for p in parts[1:]]
    if name not in _FIELDS:
        raise UnsupportedError(f"PD6 record :{name} is not decoded", raw=line)
    if len(fields) < _FIELDS[name]:
        raise TruncatedError(f":{name}: {len(fields)} fields, needs {_FIELDS[name]}", raw=line)
    if len(fields) > _FIELDS[name]:
        raise ParseError(f":{name}: {len(fields)} fields, has {_FIELDS[name]}", raw=line)
    return name, fields


def ts_seconds(text: str, raw: bytes = b"") -> float:
    """``YYMMDDHHmmsshh`` -> seconds of the UTC day (hundredths kept)."""
    m = _TS.fullmatch(text)
    if m is None:
        raise ParseError(f":TS time {text!r} is not YYMMDDHHmmsshh", raw=raw)
    _yy, mo, dd, hh, mi, ss, cc = (int(g) for g in m.groups())
    if not (1 <= mo <= 12 and 1 <= dd <= 31 and hh < 24 and mi < 60 and ss < 61):
        raise ParseError(f":TS time {text!r} out of range", raw=raw)
    return hh * 3600.0 + mi * 60.0 + ss + cc / 100.0


def _line(name: str, fields: Sequence[str]) -> bytes:
    return (":" + ",".join([name, *fields]) + "\r\n").encode("ascii")


def _mm(v: float) -> str:
    return f"{round(v * 1000.0):+06d}" if v == v else f"{INVALID_MMPS:+06d}"


def encode_ensemble(
    frame: DvlFrame, *, date: str = "260601", error_mps: float | None = None
) -> bytes:
    """``:TS``, ``:BI``, ``:BS``, ``:BE``, ``:BD`` of one ensemble (identity mounting; ship =
    body axes). ``frame.t_sensor_s`` is the UTC second of the day (hundredths). ValueError on
    a time outside the day."""
    t = frame.t_sensor_s
    if t is None or not 0 <= t < 86400:
        raise ValueError("PD6 needs t_sensor_s in [0, 86400)")
    cs = round(t * 100)
    hh, rem = divmod(cs, 360000)
    mi, rem = divmod(rem, 6000)
    ss, cc = divmod(rem, 100)
    status = "A" if frame.velocity_valid else "V"
    vx, vy, vz = frame.velocity_body_mps if frame.velocity_valid else (float("nan"),) * 3
    err = error_mps if error_mps is not None else (frame.figure_of_merit_mps or 0.0)
    rng = frame.altitude_m if frame.altitude_m is not None else 0.0
    return b"".join(
        [
            _line(
                "TS",
                [
                    f"{date}{hh:02d}{mi:02d}{ss:02d}{cc:02d}",
                    "35.0",
                    "+10.0",
                    "0000.0",
                    "1500.0",
                    "000",
                ],
            ),
            _line("BI", [_mm(vx), _mm(vy), _mm(vz), _mm(err), status]),
            _line("BS", [_mm(vy), _mm(vx), _mm(-vz), status]),
            _line("BE", [_mm(0.0), _mm(0.0), _mm(0.0), "V"]),
            _line("BD", ["+00000000.00", "+00000000.00", "+00000000.00", f"{rng:07.2f}", "000.00"]),
        ]
    )


class Pd6Codec:
    """Byte-stream codec of PD6 bottom-track output (implements ByteCodec).

    Records of one ensemble are collected and one :class:`DvlFrame` is yielded per ensemble;
    a bad record is a counted rejection and the ensemble goes on without it.
    """

    def __init__(
        self,
        source: str,
        *,
        mounting: Matrix3 = IDENTITY,
        velocity_from: str = "ship",
        limits: Limits = LIMITS,
    ) -> None:
        if velocity_from not in ("ship", "instrument"):
            raise ConfigError(
                f"pd6: velocity_from must be 'ship' or 'instrument', got {velocity_from!r}"
            )
        self.source = source
        self.mounting = mounting
        self.velocity_from = velocity_from
        self.limits = limits
        self._framer = LineFramer(starts=(b":",), max_line_bytes=MAX_LINE_BYTES)
        self._ens = _Ensemble()
        self._last_t = 0.0

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[Pd6Options]] = Pd6Options

    @classmethod
    def from_config(cls, source: str, options: Pd6Options) -> Pd6Codec:
        """Build from parsed options."""
        return cls(
            source,
            mounting=options.body_from_instrument,
            velocity_from=options.velocity_from,
            limits=options.limits,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> Pd6Codec:
        """Build from a config table (:class:`Pd6Options`); ConfigError on a bad one."""
        return cls.from_config(source, parse_options("pd6", Pd6Options, options))

    def _emit(self, t_host_s: float) -> list[Frame]:
        e, self._ens = self._ens, _Ensemble()
        if not e.has_velocity:
            return []
        fom = None
        if e.bi is not None and e.bi[0][3] != INVALID_MMPS:
            fom = abs(e.bi[0][3]) / 1000.0
        use_bi = self.velocity_from == "instrument" or e.bs is None
        if use_bi and e.bi is not None:
            (x, y, z, _err), ok = e.bi
            ok = ok and INVALID_MMPS not in (x, y, z)
            v = rotate(self.mounting, (x / 1000.0, y / 1000.0, z / 1000.0))
        else:
            assert e.bs is not None
            (tr, lo, no), ok = e.bs
            ok = ok and INVALID_MMPS not in (tr, lo, no)
            v = (lo / 1000.0, tr / 1000.0, -no / 1000.0)
        return [
            DvlFrame(
                self.source,
                t_host_s,
                v,
                ok,
                ok,
                e.range_m if e.range_m else None,
                fom,
                t_sensor_s=e.t_sensor_s,
                raw=b"\r\n".join(e.raw),
            )
        ]

    def _parse(self, line: bytes, t_host_s: float) -> Sequence[Frame]:
        self._last_t = t_host_s
        name, f = split_record(line)
        out: list[Frame] = []
        e = self._ens
        if name == "TS":
            t = ts_seconds(f[0], line)
            for i, k in enumerate(("salinity", "temperature", "depth", "sound speed"), start=1):
                _dec(f[i], k, line)
            out = self._emit(t_host_s)
            self._ens.t_sensor_s = t
        elif name == "BI":
            vals = tuple(_int(f[i], "velocity", line) for i in range(4))
            ok = _status(f[4], line)
            _check_velocity(self.limits, vals[:3], ok, line)
            if e.bi is not None:
                out = self._emit(t_host_s)
            self._ens.bi = ((vals[0], vals[1], vals[2], vals[3]), ok)
        elif name == "BS":
            vals = tuple(_int(f[i], "velocity", line) for i in range(3))
            ok = _status(f[3], line)
            _check_velocity(self.limits, vals, ok, line)
            if e.bs is not None:
                out = self._emit(t_host_s)
            self._ens.bs = ((vals[0], vals[1], vals[2]), ok)
        elif name == "BE":
            for i in range(3):
                _int(f[i], "velocity", line)
            _status(f[3], line)
        else:  # BD
            for i in range(3):
                _dec(f[i], "distance", line)
            rng = _dec(f[3], "range", line)
            _dec(f[4], "time since good", line)
            if rng:
                self.limits.check("altitude_m", rng, line)
            self._ens.range_m = rng
            self._ens.raw.append(line)
            return [*out, *self._emit(t_host_s)]
        self._ens.raw.append(line)
        return out

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield the frames and rejections they complete."""
        yield from decode_many(self._framer.feed(data, t_host_s), self.source, self._parse)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: the pending ensemble (if it has a velocity) and any cut record."""
        yield from decode_many(self._framer.flush(t_host_s), self.source, self._parse)
        yield from self._emit(t_host_s)
