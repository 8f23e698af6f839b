"""Water Linked Underwater GPS as an acoustic fix source, from its HTTP API.

Input: the envelope lines of the ``http_poll`` transport (one per poll, see
:mod:`drivers.transports.http_poll`), holding the answers of

``GET /api/v1/position/acoustic/filtered``
    ``{"x", "y", "z", "std", "position_valid", "receiver_distance", ...}``: the locator relative
    to the antenna/master, metres; ``x`` along the master's heading, ``y`` to its right
    (starboard), ``z`` depth; ``std`` the system's 1-sigma position figure (m).
``GET /api/v1/position/master``
    ``{"lat", "lon", "orientation", "numsats", "hdop", "fix_quality", ...}``: where the
    master (topside GPS) is, degrees, and its heading (degrees clockwise from north).

Each *new* acoustic solution becomes one :class:`UsblFix`: north/east = the acoustic offset
rotated by the master's heading, added to the master's position (a local tangent plane around
the master; errors below a millimetre at acoustic ranges); ``depth_m`` = ``z``;
``horizontal_accuracy_m`` = ``std`` (the system's own 1-sigma figure, used unscaled: the API
does not say more). The API gives no time stamp: the same solution answers polls until the
next ping is processed, so a repeat of the previous solution is no new fix (counted in
:attr:`WlUgpsCodec.repeats`, not delivered), and the time of validity of a new one is the
midpoint between the previous poll and this one (it appeared in between), from the
envelope's request times. ``docs/wl_ugps.md`` has the details and limits.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options
from drivers.codecs.dvl_common import NewlineFramer, decode_many
from drivers.codecs.limits import Limit, Limits
from drivers.codecs.numbers import finite_number, show
from drivers.codecs.wl_dvl_json import loads_strict
from drivers.errors import InvalidMeasurementError, ParseError, TruncatedError
from drivers.frames import Frame, Rejection, UsblFix
from drivers.geodesy import GeoPoint, LocalFrame
from drivers.options import opt

ACOUSTIC_PATH = "/api/v1/position/acoustic/filtered"
MASTER_PATH = "/api/v1/position/master"
MAX_LINE_BYTES = 65536
#: Farthest a locator may be from the master (the UGPS G2 reaches a few hundred metres).
MAX_RANGE_M = 5000.0
#: What the UGPS can report (``drivers/codecs/limits.py``); beyond is IMPLAUSIBLE.
LIMITS = Limits(
    "wl_ugps",
    {
        "depth_m": Limit(-20.0, 11_000.0, "surface (with its noise) to the deepest ocean"),
        "range_m": Limit(0.0, MAX_RANGE_M, "the UGPS G2 reaches a few hundred metres"),
        "std_m": Limit(0.001, 1000.0, "a 1-sigma figure: > 0 (0 claims a perfect fix)"),
        "heading_deg": Limit(-360.0, 360.0, "the master's heading, either sign convention"),
    },
)


def _num(obj: Mapping[str, Any], key: str, what: str, raw: bytes) -> float:
    return finite_number(obj.get(key), f"{what}: {key!r}", raw)


def _answer(responses: Mapping[str, Any], path: str, raw: bytes) -> dict[str, Any]:
    r = responses.get(path)
    if not isinstance(r, dict):
        raise TruncatedError(f"the poll has no answer for {path}", raw=raw)
    status = r.get("status")
    if status != 200:
        body = r.get("body", "")
        body = body[:80] if isinstance(body, str) else show(body)
        raise InvalidMeasurementError(f"{path}: HTTP {show(status)} {body!r}", raw=raw)
    text = r.get("body")
    if text is None and "body_omitted" in r:  # the poller refused a body over its cap
        why = r["body_omitted"]
        why = why[:120] if isinstance(why, str) else show(why)
        raise InvalidMeasurementError(f"{path}: body not read: {why}", raw=raw)
    if not isinstance(text, str):
        raise ParseError(f"{path}: the body is not UTF-8 text", raw=raw)
    # surrogatepass: a body of "\ud800" (a lone surrogate, legal JSON) is bytes that are not
    # UTF-8 for loads_strict to reject, not a UnicodeEncodeError out of the codec
    return loads_strict(text.encode("utf-8", "surrogatepass"))


def encode_poll(
    t_request_s: float,
    acoustic: Mapping[str, Any] | None,
    master: Mapping[str, Any] | None,
    *,
    status: int = 200,
) -> bytes:
    """The envelope line the poller writes for these answers (a test's and the simulator's
    writer; ``None`` answers with HTTP 500)."""
    responses: dict[str, Any] = {}
    for path, ans in ((ACOUSTIC_PATH, acoustic), (MASTER_PATH, master)):
        if ans is None:
            responses[path] = {"status": 500, "body": '{"error": "no position"}'}
        else:
            responses[path] = {"status": status, "body": json.dumps(dict(ans))}
    line = json.dumps(
        {"t_request_s": round(t_request_s, 6), "responses": responses}, separators=(",", ":")
    )
    return line.encode() + b"\n"


def acoustic_for(fix: UsblFix, master: GeoPoint, heading_deg: float) -> dict[str, Any]:
    """The acoustic answer that puts the locator at ``fix`` (inverse of the decoder)."""
    north, east = LocalFrame(master).to_local(fix.latitude_deg, fix.longitude_deg)
    h = math.radians(heading_deg)
    x = north * math.cos(h) + east * math.sin(h)
    y = -north * math.sin(h) + east * math.cos(h)
    return {
        "x": round(x, 4),
        "y": round(y, 4),
        "z": round(fix.depth_m or 0.0, 3),
        "std": round(fix.horizontal_accuracy_m or 0.0, 3),
        "position_valid": True,
        "receiver_distance": [],
        "receiver_nsd": [],
        "receiver_rssi": [],
        "receiver_valid": [],
    }


@dataclass(frozen=True)
class WlUgpsOptions:
    """``codec_options`` of a ``wl_ugps`` source: the API paths ``acoustic_path`` and
    ``master_path`` (the defaults above), the ``beacon`` name, ``limits`` (``name = [lo, hi]``
    over :data:`LIMITS`)."""

    acoustic_path: str = ACOUSTIC_PATH
    master_path: str = MASTER_PATH
    beacon: str = "locator"
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)


class WlUgpsCodec:
    """Codec of ``http_poll`` envelopes from a Water Linked Underwater GPS (implements
    ByteCodec). ``feed`` / ``flush`` never raise."""

    def __init__(
        self,
        source: str,
        *,
        acoustic_path: str = ACOUSTIC_PATH,
        master_path: str = MASTER_PATH,
        beacon: str = "locator",
        limits: Limits = LIMITS,
    ) -> None:
        self.source = source
        self.limits = limits
        self.acoustic_path = acoustic_path
        self.master_path = master_path
        self.beacon = beacon
        self.repeats = 0
        self._framer = NewlineFramer(MAX_LINE_BYTES)
        self._last_solution: tuple[float, ...] | None = None
        self._last_request_s: float | None = None
        self._frame: LocalFrame | None = None

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[WlUgpsOptions]] = WlUgpsOptions

    @classmethod
    def from_config(cls, source: str, options: WlUgpsOptions) -> WlUgpsCodec:
        """Build from parsed options."""
        return cls(
            source,
            acoustic_path=options.acoustic_path,
            master_path=options.master_path,
            beacon=options.beacon,
            limits=options.limits,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> WlUgpsCodec:
        """Build from a config table (:class:`WlUgpsOptions`); ConfigError on a bad one."""
        return cls.from_config(source, parse_options("wl_ugps", WlUgpsOptions, options))

    def _local(self, master: GeoPoint) -> LocalFrame:
        f = self._frame
        # A LocalFrame is costly to build: keep it while the master stays within 100 m.
        if f is None or math.hypot(*f.to_local(master.latitude_deg, master.longitude_deg)) > 100.0:
            f = self._frame = LocalFrame(master)
        return f

    def _parse(self, line: bytes, t_host_s: float) -> Sequence[Frame]:
        env = loads_strict(line)
        t_req = env.get("t_request_s")
        responses = env.get("responses")
        if (
            isinstance(t_req, bool)
            or not isinstance(t_req, int | float)
            or not isinstance(responses, dict)
        ):
            raise ParseError("not an http_poll envelope (t_request_s, responses)", raw=line)
        t_req = finite_number(t_req, "t_request_s", line)
        previous, self._last_request_s = self._last_request_s, t_req
        acoustic = _answer(responses, self.acoustic_path, line)
        master = _answer(responses, self.master_path, line)
        if acoustic.get("position_valid") is not True:
            raise InvalidMeasurementError(
                "acoustic position_valid is false: no acoustic fix", raw=line, reason="no_fix"
            )
        x, y, z = (_num(acoustic, k, "acoustic", line) for k in ("x", "y", "z"))
        std = _num(acoustic, "std", "acoustic", line)
        lat, lon = _num(master, "lat", "master", line), _num(master, "lon", "master", line)
        heading = _num(master, "orientation", "master", line)
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0) or (lat == 0.0 and lon == 0.0):
            raise InvalidMeasurementError(
                f"master position ({lat}, {lon}) is not a GPS fix", raw=line, reason="no_fix"
            )
        if std < 0:
            raise InvalidMeasurementError(f"acoustic std {std} m is negative", raw=line)
        self.limits.check("std_m", std, line)
        self.limits.check("range_m", math.hypot(x, y), line)
        self.limits.check("depth_m", z, line)
        self.limits.check("heading_deg", heading, line)
        solution = (x, y, z, std)
        if solution == self._last_solution:
            self.repeats += 1
            return []
        self._last_solution = solution
        h = math.radians(heading)
        north = x * math.cos(h) - y * math.sin(h)
        east = x * math.sin(h) + y * math.cos(h)
        f_lat, f_lon = self._local(GeoPoint(lat, lon)).to_geodetic(north, east)
        t_valid = t_req if previous is None or previous >= t_req else 0.5 * (previous + t_req)
        # t_request_s is host monotonic time (the poller's clock): the time of validity itself.
        return [
            UsblFix(
                self.source,
                t_host_s,
                f_lat,
                f_lon,
                z,
                std,
                self.beacon,
                t_valid_s=min(float(t_valid), t_host_s),
                raw=line,
            )
        ]

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield fixes and rejections they complete."""
        yield from decode_many(self._framer.feed(data, t_host_s), self.source, self._parse)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished envelope becomes a ``truncated`` rejection."""
        yield from decode_many(self._framer.flush(t_host_s), self.source, self._parse)
