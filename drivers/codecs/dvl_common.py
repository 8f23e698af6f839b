"""What the serial/TCP DVL codecs share: the mounting rotation, option checks, LF framing.

Every DVL codec reports velocity in its *instrument* axes; the navigation core wants the
vehicle's body axes (forward-right-down). ``body_from_instrument`` (a 3x3 rotation, rows are
body axes) maps one onto the other once, inside the codec, so a frame always carries body
velocities. The default is the identity: the instrument's x forward, y right, z down.

:class:`NewlineFramer` cuts a stream at LF only: JSON reports contain ``{`` and ``[`` anywhere,
so the start-marker framer of the NMEA codecs does not fit them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from drivers.codecs.base import rejection_from
from drivers.codecs.framing import Discard, Line
from drivers.codecs.limits import Limit, Limits
from drivers.errors import ConfigError, ParseError
from drivers.frames import Frame, Rejection, RejectReason, Vec3

Matrix3 = tuple[Vec3, Vec3, Vec3]
IDENTITY: Matrix3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

#: What a bottom-tracking DVL can report (``drivers/codecs/limits.py``), shared by the serial
#: and TCP DVL codecs (each declares its table from these and adds its own). Velocity, figure
#: of merit are checked when the DVL says the velocity is valid (an invalid frame keeps its
#: markers, e.g. Nortek's -32.768, and is never used); altitude when present. Covariances are
#: only required finite: Water Linked's own example carries a variance of 1e9.
DVL_LIMITS: dict[str, Limit] = {
    "velocity_mps": Limit(-10.0, 10.0, "per axis; +-10 m/s is the range of common DVLs"),
    "altitude_m": Limit(0.0, 1000.0, "no DVL tracks the bottom from farther"),
    "fom_mps": Limit(0.0, 10.0, "a figure of merit above 10 m/s says nothing of a velocity"),
}


def check_dvl(
    limits: Limits,
    raw: bytes,
    velocity: Sequence[float],
    valid: bool,
    altitude_m: float | None,
    fom_mps: float | None = None,
) -> None:
    """ImplausibleError when a DVL frame's values are outside ``limits`` (see DVL_LIMITS)."""
    if valid:
        limits.check_all("velocity_mps", velocity, raw)
        if fom_mps is not None:
            limits.check("fom_mps", fom_mps, raw)
    if altitude_m is not None:
        limits.check("altitude_m", altitude_m, raw)


def rotation_option(codec: str, value: Any) -> Matrix3:
    """``body_from_instrument`` from a config value: a proper rotation (orthonormal, det +1)
    given as 3 rows of 3 numbers; ConfigError naming the codec otherwise."""
    return rotation_field(f"{codec}: body_from_instrument", value)


def rotation_field(key: str, value: Any) -> Matrix3:
    """The reader of an ``Options`` field ``body_from_instrument`` (``None``: identity):
    :func:`rotation_option` with errors naming ``key``, the option's place in its file."""
    if value is None:
        return IDENTITY
    if (
        not isinstance(value, Sequence)
        or isinstance(value, str)
        or len(value) != 3
        or not all(
            isinstance(r, Sequence) and not isinstance(r, str) and len(r) == 3 for r in value
        )
    ):
        raise ConfigError(f"{key}: must be 3 rows of 3 numbers")
    rows: list[Vec3] = []
    for r in value:
        vals = []
        for v in r:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{key}: {v!r} is not a finite number")
            vals.append(float(v))
        rows.append((vals[0], vals[1], vals[2]))
    m: Matrix3 = (rows[0], rows[1], rows[2])
    for i in range(3):
        for j in range(3):
            dot = sum(m[i][k] * m[j][k] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-6:
                raise ConfigError(f"{key}: is not a rotation (rows not orthonormal)")
    det = (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )
    if det < 0:
        raise ConfigError(f"{key}: is a reflection (determinant -1), not a rotation")
    return m


def rotate(m: Matrix3, v: Vec3) -> Vec3:
    """``m @ v``; the identity returns ``v`` itself (bit-exact round trips)."""
    if m is IDENTITY or m == IDENTITY:
        return v
    return (
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    )


def rotate_covariance(m: Matrix3, cov: tuple[float, ...]) -> tuple[float, ...]:
    """``m C m^T`` of a row-major 3x3 covariance (9 values)."""
    if m is IDENTITY or m == IDENTITY:
        return cov
    c = [cov[0:3], cov[3:6], cov[6:9]]
    mc = [[sum(m[i][k] * c[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    return tuple(sum(mc[i][k] * m[j][k] for k in range(3)) for i in range(3) for j in range(3))


class NewlineFramer:
    """Split a byte stream into LF-terminated lines (CR stripped, blank lines skipped).

    A line longer than ``max_line_bytes`` is discarded as OVERSIZE up to its LF; what is left
    at :meth:`flush` is TRUNCATED. Every byte pushed is consumed.
    """

    def __init__(self, max_line_bytes: int = 65536) -> None:
        self._max = max_line_bytes
        self._buf = bytearray()
        self._skipping = False

    def feed(self, data: bytes, t_host_s: float) -> list[Line | Discard]:
        out: list[Line | Discard] = []
        buf = self._buf
        buf += data
        while True:
            lf = buf.find(b"\n")
            if lf == -1:
                if len(buf) > self._max:
                    if not self._skipping:
                        out.append(Discard(bytes(buf), t_host_s, RejectReason.OVERSIZE))
                    else:
                        pass  # the rest of a line already reported as oversize
                    self._skipping = True
                    buf.clear()
                return out
            line = bytes(buf[:lf])
            del buf[: lf + 1]
            if self._skipping:
                self._skipping = False
                continue
            if len(line) > self._max:
                out.append(Discard(line, t_host_s, RejectReason.OVERSIZE))
                continue
            if line.endswith(b"\r"):
                line = line[:-1]
            if line.strip(b" \t\r\x00"):
                out.append(Line(line, t_host_s))

    def flush(self, t_host_s: float) -> list[Discard]:
        rest = bytes(self._buf)
        self._buf.clear()
        skipping, self._skipping = self._skipping, False
        if skipping or not rest.strip(b" \t\r\n\x00"):
            return []
        return [Discard(rest, t_host_s, RejectReason.TRUNCATED)]


def decode_many(
    items: Iterable[Line | Discard],
    source: str,
    parse: Callable[[bytes, float], Sequence[Frame]],
) -> Iterator[Frame | Rejection]:
    """Framer output to frames and rejections: each line through ``parse(line, t_host_s)``
    (frames, possibly none), each discard and each ParseError into a counted rejection with
    the exact bytes. Nothing else leaves: ``parse`` raises only ParseError by contract."""
    for item in items:
        if isinstance(item, Discard):
            what = {
                RejectReason.OVERSIZE: "line longer than the maximum line length",
                RejectReason.TRUNCATED: "line cut short (end of stream or a new start)",
            }.get(item.reason, "bytes outside any line")
            yield Rejection(
                source, item.t_host_s, item.reason, f"{len(item.data)} bytes: {what}", item.data
            )
            continue
        try:
            frames = parse(item.data, item.t_host_s)
        except ParseError as err:
            if not err.raw:
                err.raw = item.data
            yield rejection_from(err, source, item.t_host_s)
            continue
        yield from frames
