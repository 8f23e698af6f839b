"""From received records to frames on one clock: the path shared by run, record and replay.

Per source, a :class:`SourcePipeline` pushes each received record through its codec, maps the
sensor's own time onto the host clock (:mod:`drivers.clock`) and counts everything. The
:class:`Frontend` holds all pipelines plus the steps that need more than one source: the local
metric frame (origin from the configuration, else the first geodetic fix), the lever arm of a
position source (a USBL transponder or an RTK antenna is not at the vehicle's reference point:
``extra.lever_arm_body_m = [forward, right, down]`` moves each fix there with the INS heading
at the fix's time of validity) and the sonar-fix extraction, which needs the vehicle's heading
and depth at each ping.

Live transports and recorded sessions deliver the same records, so replay runs exactly the
code that runs in the water.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any

from drivers.clock import ClockConfig, ClockEvent, ClockStats, ClockSync, UtcDayMapper
from drivers.codecs.base import ByteCodec, CanCodec
from drivers.codecs.registry import build_codec, codec_info
from drivers.errors import ConfigError
from drivers.frames import (
    FRAME_KINDS,
    DepthFrame,
    Frame,
    InsFrame,
    Received,
    ReferenceFix,
    Rejection,
    RejectReason,
    SonarPing,
    UsblFix,
    frame_bytes,
)
from drivers.geodesy import GeoPoint, LocalFrame
from drivers.source import SourceSpec

log = logging.getLogger(__name__)

#: A codec that raises is logged at most once per this many seconds (host time) per source.
CODEC_ERROR_LOG_S = 10.0


class _Rebuild:
    """``dataclasses.replace(item, <fields>=...)`` for one frame class, without its per-call walk
    over the fields: the current values are read with one ``attrgetter`` and the class is
    called with them positionally, the changed ones swapped in. That is exactly what
    ``replace`` does for these classes (every field in ``__init__``, none keyword-only, no
    InitVar), ``__post_init__`` included; any other class goes through ``replace`` itself.
    """

    __slots__ = ("_cls", "_get", "_index", "_names")

    def __init__(self, cls: type, names: tuple[str, ...]) -> None:
        self._cls = cls
        self._names = names
        fields = dataclasses.fields(cls)
        init = [f.name for f in fields]
        plain = (
            len(fields) == len(getattr(cls, "__dataclass_fields__", ()))  # no pseudo-fields
            and all(f.init and not f.kw_only for f in fields)
            and all(n in init for n in names)
        )
        self._get = attrgetter(*init) if plain and len(init) > 1 else None
        self._index = tuple(init.index(n) for n in names) if self._get else ()

    def one(self, item: Any, value: Any) -> Any:
        """``replace`` of the one field this was made for."""
        get = self._get
        if get is None or type(item) is not self._cls:
            return dataclasses.replace(item, **{self._names[0]: value})
        current = list(get(item))
        current[self._index[0]] = value
        return self._cls(*current)

    def two(self, item: Any, first: Any, second: Any) -> Any:
        """``replace`` of the two fields this was made for."""
        get = self._get
        if get is None or type(item) is not self._cls:
            return dataclasses.replace(item, **{self._names[0]: first, self._names[1]: second})
        current = list(get(item))
        i, j = self._index
        current[i] = first
        current[j] = second
        return self._cls(*current)


_WITH_T_VALID = {cls: _Rebuild(cls, ("t_valid_s",)) for cls in FRAME_KINDS}
_WITH_LOCAL = {cls: _Rebuild(cls, ("north_m", "east_m")) for cls in (UsblFix, ReferenceFix)}
_GEODETIC = (UsblFix, ReferenceFix)
#: ``extra`` keys of a position source's lever arm (body frame: forward, right, down, metres);
#: the second is the name older simulated sessions wrote for an RTK antenna.
LEVER_ARM_KEYS = ("lever_arm_body_m", "antenna_lever_arm_body_m")
#: A lever arm longer than this (m, any axis) is a unit or sign mistake, not a vehicle.
MAX_LEVER_ARM_M = 100.0
#: INS headings kept for the lever arm of late fixes (their time of validity), in seconds.
HEADING_HISTORY_S = 10.0


def lever_arm_of(name: str, extra: Mapping[str, Any]) -> tuple[float, float] | None:
    """The horizontal (forward, right) lever arm of a source's ``extra``, or None when it has
    none (or it is zero). Raises ConfigError on a value that is not three finite numbers."""
    key = next((k for k in LEVER_ARM_KEYS if k in extra), None)
    if key is None:
        return None
    value = extra[key]
    arm: list[float] = []
    if isinstance(value, list | tuple) and not any(isinstance(v, bool | str) for v in value):
        try:
            arm = [float(v) for v in value]
        except (TypeError, ValueError, OverflowError):
            arm = []
    if len(arm) != 3 or not all(math.isfinite(v) for v in arm):
        raise ConfigError(
            f"source {name!r}: extra.{key} must be [forward_m, right_m, down_m], got {value!r}"
        )
    if any(abs(v) > MAX_LEVER_ARM_M for v in arm):
        raise ConfigError(
            f"source {name!r}: extra.{key} {arm} is beyond {MAX_LEVER_ARM_M:g} m of the vehicle: "
            "give the arm in metres, forward/right/down of the reference point"
        )
    if arm[0] == 0.0 and arm[1] == 0.0:
        return None
    return arm[0], arm[1]


def _with_t_valid(item: Frame, t_valid_s: float) -> Frame:
    rebuild = _WITH_T_VALID.get(type(item))
    if rebuild is None:
        return dataclasses.replace(item, t_valid_s=t_valid_s)
    frame: Frame = rebuild.one(item, t_valid_s)
    return frame


@dataclass
class SourceStats:
    """Running counters of one source (for inspect, replay and the service status)."""

    records: int = 0
    decoded: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    first_t_host_s: float | None = None
    last_t_host_s: float | None = None
    last_frame_t_host_s: float | None = None

    def count(self, item: Frame | Rejection) -> None:
        if isinstance(item, Rejection):
            self.rejected[item.reason.value] += 1
        else:
            self.decoded[FRAME_KINDS[type(item)]] += 1  # frame_kind(item), inlined
            self.last_frame_t_host_s = item.t_host_s


class SourcePipeline:
    """Codec + clock for one source: the one place a source's codec is built."""

    def __init__(
        self,
        name: str,
        codec_name: str,
        codec_options: Any,
        clock: Mapping[str, Any] | None = None,
        latency_s: float = 0.0,
        utc_anchor: tuple[float, float] | None = None,
    ) -> None:
        """``codec_options``: the codec's parsed options (:attr:`SourceSpec.options`), or a
        table to parse."""
        info = codec_info(codec_name)
        self.name = name
        self.kind = info.kind
        self.codec: ByteCodec | CanCodec = build_codec(codec_name, name, codec_options)
        #: How many times the codec raised (each one a ``codec_error`` rejection).
        self.codec_errors = 0
        self._codec_error_logged_s: float | None = None
        # Decided once here: a runtime Protocol isinstance check costs ~70 us per record.
        self._is_can = info.kind == "can"
        clock_opts = dict(clock or {})
        # A codec whose sensor clock depends on its options (a user DBC's time signal) says
        # how it wraps; otherwise the registry knows (time of day, fixed counters).
        wrap = getattr(self.codec, "sensor_clock_wrap_s", info.clock_wrap_s)
        if wrap is not None:
            clock_opts.setdefault("wrap_s", wrap)
        try:
            self.clock = ClockSync(ClockConfig(**clock_opts))
        except TypeError as e:
            raise ConfigError(f"source {name!r}: clock: {e}") from None
        except ValueError as e:
            raise ConfigError(f"source {name!r}: {e}") from None
        self._utc: UtcDayMapper | None = None
        if self.clock.cfg.reference == "utc":
            if utc_anchor is None:
                raise ConfigError(
                    f"source {name!r}: clock.reference = 'utc' needs the host's UTC anchor"
                )
            self._utc = UtcDayMapper(*utc_anchor)
        if latency_s < 0:
            raise ConfigError(f"source {name!r}: latency_s must be >= 0")
        self.latency_s = latency_s
        self.stats = SourceStats()

    def _on_clock(self, item: Frame | Rejection) -> Frame | Rejection:
        if isinstance(item, Rejection):
            return item
        t_sensor_s = item.t_sensor_s
        if t_sensor_s is None:
            if self.latency_s:
                return _with_t_valid(item, item.t_host_s - self.latency_s)
            return item
        mapped = self.clock.map(t_sensor_s, item.t_host_s)
        if mapped.event is ClockEvent.DUPLICATE:
            return Rejection(
                self.name,
                item.t_host_s,
                RejectReason.DUPLICATE,
                f"sensor time {item.t_sensor_s:.6f} s seen already",
                item.raw,
            )
        if self._utc is not None:
            # The estimator above still counts the faults; the time comes from UTC.
            t_valid = self._utc.map(t_sensor_s, item.t_host_s)
            return _with_t_valid(item, t_valid)
        return _with_t_valid(item, mapped.t_valid_s)

    def push(self, rec: Received) -> list[Frame | Rejection]:
        """Decode one received record."""
        st = self.stats
        st.records += 1
        if st.first_t_host_s is None:
            st.first_t_host_s = rec.t_host_s
        st.last_t_host_s = rec.t_host_s
        if self._is_can:
            if rec.can is None:
                items: list[Frame | Rejection] = [
                    Rejection(
                        self.name,
                        rec.t_host_s,
                        RejectReason.UNSUPPORTED,
                        "bytes given to a CAN codec",
                        rec.data,
                    )
                ]
            else:
                try:
                    items = list(self.codec.feed_message(rec.can))  # type: ignore[union-attr]
                except Exception as e:  # a codec's bug (a plugin's): never the service's end
                    items = [self._codec_error(e, rec.t_host_s, frame_bytes(rec.can))]
        else:
            try:
                items = list(self.codec.feed(rec.data, rec.t_host_s))  # type: ignore[union-attr]
            except Exception as e:
                items = [self._codec_error(e, rec.t_host_s, rec.data)]
        if len(items) <= 1:  # the usual cases, without a comprehension
            return [self._on_clock(items[0])] if items else items
        on_clock = self._on_clock
        return [on_clock(i) for i in items]

    def finish(self, t_host_s: float) -> list[Frame | Rejection]:
        """End of stream: what the codec still holds."""
        try:
            items = list(self.codec.flush(t_host_s))
        except Exception as e:
            items = [self._codec_error(e, t_host_s, b"")]
        return [self._on_clock(i) for i in items]

    def _codec_error(self, e: Exception, t_host_s: float, raw: bytes) -> Rejection:
        """A codec raised instead of returning frames and rejections: the input becomes one
        counted ``codec_error`` rejection (its bytes kept), logged once per burst."""
        self.codec_errors += 1
        if self._codec_error_logged_s is None or t_host_s - self._codec_error_logged_s >= (
            CODEC_ERROR_LOG_S
        ):
            self._codec_error_logged_s = t_host_s
            log.error(
                "%s: codec %s raised %s: %s (%d so far; its input is counted as rejected)",
                self.name, type(self.codec).__name__, type(e).__name__, e, self.codec_errors,
            )  # fmt: skip
        detail = f"codec raised {type(e).__name__}: {e}"
        return Rejection(self.name, t_host_s, RejectReason.CODEC_ERROR, detail[:200], bytes(raw))

    def clock_stats(self) -> ClockStats:
        return self.clock.stats()


class Frontend:
    """All sources of one vehicle, their local frame and the sonar-fix step."""

    def __init__(
        self,
        sources: Mapping[str, SourceSpec],
        origin: GeoPoint | None = None,
        utc_anchor: tuple[float, float] | None = None,
    ) -> None:
        """``sources``: name -> how it is read (from the config or a session's manifest).

        ``utc_anchor`` = (Unix UTC seconds, host monotonic seconds) read together, for sources
        whose clock reference is UTC.
        """
        self.pipelines: dict[str, SourcePipeline] = {}
        self._fixers: dict[str, Any] = {}
        self._levers: dict[str, tuple[float, float]] = {}
        for name, spec in sources.items():
            self.pipelines[name] = SourcePipeline(
                name, spec.codec, spec.options, spec.clock, spec.latency_s, utc_anchor
            )
            extra = spec.extra or {}
            arm = lever_arm_of(name, extra)
            if arm is not None:
                self._levers[name] = arm
            if "sonar_fix" in extra:
                from drivers.sonar import SonarFixConfig, SonarFixer

                try:
                    self._fixers[name] = SonarFixer(SonarFixConfig(**extra["sonar_fix"]))
                except TypeError as e:
                    raise ConfigError(f"source {name!r}: sonar_fix: {e}") from None
        self.local = LocalFrame(origin) if origin is not None else None
        self.origin = origin
        self._heading_rad: float | None = None
        self._headings: deque[tuple[float, float]] = deque()  # (t_valid_s, heading_rad)
        self._depth_m: float | None = None
        self.derived: Counter[str] = Counter()

    def _localise(self, item: Frame) -> Frame:
        if isinstance(item, _GEODETIC):
            if self.local is None:
                self.origin = GeoPoint(item.latitude_deg, item.longitude_deg)
                self.local = LocalFrame(self.origin)
            n, e = self.local.to_local(item.latitude_deg, item.longitude_deg)
            rebuild = _WITH_LOCAL.get(type(item))
            if rebuild is None:
                return dataclasses.replace(item, north_m=n, east_m=e)
            frame: Frame = rebuild.two(item, n, e)
            return frame
        return item

    def _after(self, name: str, items: list[Frame | Rejection]) -> list[Frame | Rejection]:
        return self._after_stats(name, self.pipelines[name].stats, items)

    def _after_stats(
        self, name: str, stats: SourceStats, items: list[Frame | Rejection]
    ) -> list[Frame | Rejection]:
        if not items:
            return []
        out: list[Frame | Rejection] = []
        for item in items:
            if not isinstance(item, Rejection):
                if isinstance(item, InsFrame):
                    self._heading_rad = item.heading_rad
                    if self._levers:
                        self._keep_heading(item)
                elif isinstance(item, _GEODETIC):
                    item = self._localise(item)
                    if name in self._levers:
                        item = self._lever(name, item)
                elif isinstance(item, DepthFrame):
                    self._depth_m = item.depth_m
            stats.count(item)
            out.append(item)
            if name in self._fixers and isinstance(item, SonarPing):
                derived = self._sonar(name, item)
                if derived is not None:
                    stats.count(derived)
                    out.append(derived)
        return out

    def _keep_heading(self, f: InsFrame) -> None:
        h = self._headings
        if h and not f.t_valid_s > h[-1][0]:
            return  # not newer: the history stays sorted
        h.append((f.t_valid_s, f.heading_rad))
        while h[0][0] < f.t_valid_s - HEADING_HISTORY_S:
            h.popleft()

    def heading_at(self, t_s: float) -> float | None:
        """The INS heading (rad) at host time ``t_s``: the last INS frame at or before it (the
        first one kept if ``t_s`` is older), None before any INS frame."""
        h = self._headings
        if not h:
            return None
        k = bisect.bisect_right(h, (t_s, math.inf)) - 1
        return h[max(k, 0)][1]

    def _lever(self, name: str, item: Frame) -> Frame | Rejection:
        """Move a fix from its antenna or transponder to the vehicle's reference point."""
        assert isinstance(item, UsblFix | ReferenceFix) and self.local is not None
        psi = self.heading_at(item.t_valid_s)
        if psi is None:
            return Rejection(
                name,
                item.t_host_s,
                RejectReason.NO_FIX,
                "lever arm: no INS heading yet to move the fix to the vehicle",
                item.raw,
            )
        fwd, right = self._levers[name]
        assert item.north_m is not None and item.east_m is not None
        c, s = math.cos(psi), math.sin(psi)
        n = item.north_m - (c * fwd - s * right)
        e = item.east_m - (s * fwd + c * right)
        lat, lon = self.local.to_geodetic(n, e)
        return dataclasses.replace(item, latitude_deg=lat, longitude_deg=lon, north_m=n, east_m=e)

    def _sonar(self, name: str, ping: SonarPing) -> Frame | Rejection | None:
        if self._heading_rad is None or self._depth_m is None:
            missing = "heading" if self._heading_rad is None else "depth"
            return Rejection(
                name,
                ping.t_host_s,
                RejectReason.NO_FIX,
                f"sonar ping before any {missing} frame",
                b"",
            )
        result: Frame | Rejection | None = self._fixers[name].push_ping(
            ping, self._heading_rad, self._depth_m
        )
        return result

    def push(self, rec: Received) -> list[Frame | Rejection]:
        """Decode one record of any source; frames come out localised and on the host clock."""
        pipe = self.pipelines.get(rec.source)
        if pipe is None:
            raise ConfigError(f"record of unknown source {rec.source!r}")
        return self._after_stats(rec.source, pipe.stats, pipe.push(rec))

    def finish(self, t_host_s: float) -> list[Frame | Rejection]:
        """End of all streams."""
        out: list[Frame | Rejection] = []
        for name, pipe in self.pipelines.items():
            out += self._after(name, pipe.finish(t_host_s))
        return out
