"""The service status as one typed model: built once per tick, serialised once.

Everything that reports on a running bridge reads one :class:`ServiceStatus`: the status file
(``companion status``, health checks, users' scripts), the live page (``statuspage.js``) and
systemd's ``STATUS=`` line. :mod:`companion.service.status_collect` builds it from the bridge,
the field log, the transports and the page once per service tick; :func:`to_json` is the one
serialiser, and :func:`schema` lists every key path it can produce (a test checks the page's
script against it, so the script cannot read a key the model does not have).

Each class carries its fields *and* the constructor that fills them from the object it reports
on (``of``), so adding a field is one edit here (plus its use in the page or the CLI).

Where a field goes is part of the model (:func:`meta`, each field's ``metadata``): ``view``
says which JSON it is in (:attr:`View.FILE`: the status file and
:meth:`~companion.service.bridge.Bridge.status`; :attr:`View.PAGE`: the page's snapshot; no
view: kept for the page's own use, never written), ``omit`` that the key is left out while the
value is None or False (a section the service does not have, such as ``mavlink`` without
MAVLink), ``key`` a JSON name other than the field's (``p50_ms`` is written ``p50``: the
section's name carries the unit), ``flatten`` that a nested part's keys are written into its
parent's. Values keep the rounding the status always had.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, Union

from companion.service.headline import Headline

if TYPE_CHECKING:
    from companion.config import ResolvedEngine
    from companion.mavlink.adapter import MavlinkStatus
    from companion.service.nav import NavCore
    from drivers.clock import ClockStats
    from drivers.frames import DvlFrame
    from drivers.geodesy import GeoPoint
    from drivers.transports.base import Transport


class View(enum.Flag):
    """Which serialisation a field is written to."""

    NONE = 0
    FILE = enum.auto()  # the status file, Bridge.status(), `companion status --json`
    PAGE = enum.auto()  # the page's snapshot (/status, /events)
    BOTH = FILE | PAGE


_META = "status_model"


@dataclass(frozen=True, slots=True)
class _Meta:
    key: str | None
    view: View
    omit: bool
    flatten: bool


def meta(
    *, key: str | None = None, view: View = View.BOTH, omit: bool = False, flatten: bool = False
) -> Mapping[str, Any]:
    """A model field's serialisation, as its ``dataclasses.field(metadata=...)``."""
    return types.MappingProxyType({_META: _Meta(key, view, omit, flatten)})


#: Left out while None or False (a section the service does not have).
OMIT = meta(omit=True)
#: Only in the page's snapshot (what the page alone keeps or shows), null included.
PAGE = meta(view=View.PAGE)
#: Only in the page's snapshot, and left out there while None.
PAGE_OMIT = meta(view=View.PAGE, omit=True)
#: Only in the status file, left out while None.
FILE_OMIT = meta(view=View.FILE, omit=True)
#: A nested part whose keys are written into its parent's (nothing while None).
FLAT = meta(omit=True, flatten=True)


def finite_round(x: float | None, nd: int) -> float | None:
    """Rounded, or None for None and non-finite values (JSON has no NaN)."""
    return None if x is None or not math.isfinite(x) else round(x, nd)


# -- the sources ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ClockStatus:
    """One source's sensor clock (:class:`drivers.clock.ClockStats`), for the page."""

    samples: int
    skew_ppm: float | None
    jitter_ms: float | None
    offset_s: float | None
    max_delay_ms: float | None
    dropped: int
    duplicates: int
    out_of_order: int
    wraps: int
    jumps: int

    @classmethod
    def of(cls, c: ClockStats) -> ClockStatus:
        return cls(
            samples=c.samples,
            skew_ppm=finite_round(c.skew_ppm, 2),
            jitter_ms=None if c.jitter_s is None else finite_round(1e3 * c.jitter_s, 3),
            offset_s=finite_round(c.offset_s, 6),
            max_delay_ms=None if c.max_delay_s is None else finite_round(1e3 * c.max_delay_s, 3),
            dropped=c.dropped,
            duplicates=c.duplicates,
            out_of_order=c.out_of_order,
            wraps=c.wraps,
            jumps=c.jumps,
        )


@dataclass(frozen=True, slots=True)
class SourceStatus:
    """One source's health (``state``: :class:`companion.service.bridge.SourceState`)."""

    state: str
    age_s: float | None
    decoded: int
    rejected: int
    recent_reject_share: float
    rejected_by_reason: Mapping[str, int]
    #: Decoded and rejected inputs per second over the page's rate window.
    rate_hz: float | None = field(default=None, metadata=PAGE)
    rejected_rate_hz: float | None = field(default=None, metadata=PAGE)
    clock: ClockStatus | None = field(default=None, metadata=PAGE)

    @classmethod
    def of(
        cls,
        state: str,
        age_s: float | None,
        decoded: int,
        rejected: int,
        recent_reject_share: float,
        rejected_by_reason: Mapping[str, int],
        clock: ClockStatus | None = None,
    ) -> SourceStatus:
        return cls(
            state=state,
            age_s=None if age_s is None else round(age_s, 3),
            decoded=decoded,
            rejected=rejected,
            recent_reject_share=round(recent_reject_share, 4),
            rejected_by_reason=dict(rejected_by_reason),
            clock=clock,
        )


# -- the engine -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class EngineChoice:
    """Which engine runs and whether it is the bundled default (written into ``engine``)."""

    engine: str
    default: bool
    calibration: str | None
    method: str
    weight: str

    @classmethod
    def of(cls, st: ResolvedEngine) -> EngineChoice:
        return cls(
            engine=st.name,
            default=st.default,
            calibration=None if st.calibration is None else Path(st.calibration).name,
            method=st.method,
            weight=st.weight,
        )


@dataclass(frozen=True, slots=True)
class OutputStatus:
    """What is sent: the continuous output and the part of a correction still pending."""

    north_m: float
    east_m: float
    sigma_m: float
    pending_m: float
    correction_tau_s: float
    var_scale: float
    resets: Mapping[str, int]

    @classmethod
    def of(cls, nav: NavCore) -> OutputStatus | None:
        """None before the first output."""
        out = nav.output
        if out is None:
            return None
        return cls(
            north_m=round(out.north_m, 3),
            east_m=round(out.east_m, 3),
            sigma_m=round(out.sigma_m, 3),
            pending_m=round(math.hypot(*out.pending_ne_m), 3),
            correction_tau_s=nav.spreader.settings.tau_s,
            var_scale=nav.options.output_var_scale,
            resets=dict(nav.spreader.resets),
        )


@dataclass(frozen=True, slots=True)
class EngineStatus:
    """The navigation core: its state, estimator, counters, estimate and output."""

    state: str
    estimator: str
    model: str
    ins_rate_hz: float | None
    rate_error: str | None
    dvl_hold_s: float
    choice: EngineChoice | None = field(metadata=FLAT)
    alpha: float
    beta: float
    steps: int
    lost_steps: int
    fixes: Mapping[str, int]
    north_m: float | None
    east_m: float | None
    sigma_m: float | None
    overrides: tuple[str, ...]
    output: OutputStatus | None

    @classmethod
    def of(
        cls, nav: NavCore, state: str, notes: Sequence[str], setup: ResolvedEngine | None
    ) -> EngineStatus:
        """``state``: :meth:`companion.service.bridge.Bridge.engine_state`; ``notes``: what
        overrode the bundled engine; ``setup``: the engine resolved (None: not known)."""
        est = nav.estimate
        return cls(
            state=state,
            estimator=nav.estimator,
            model=nav.model.kind,
            ins_rate_hz=None if nav.ins_rate_hz is None else round(nav.ins_rate_hz, 3),
            rate_error=nav.rate_error,
            dvl_hold_s=round(nav.dvl_hold_s, 3),
            choice=None if setup is None else EngineChoice.of(setup),
            alpha=nav.params.alpha,
            beta=nav.params.beta,
            steps=nav.counters.steps,
            lost_steps=nav.counters.lost_steps,
            fixes=dict(nav.counters.fixes),
            north_m=None if est is None else round(est.north_m, 3),
            east_m=None if est is None else round(est.east_m, 3),
            sigma_m=None if est is None else round(math.sqrt(max(est.variance_ne_m2)), 3),
            overrides=tuple(notes),
            output=OutputStatus.of(nav),
        )


# -- latency and MAVLink ----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class LatencyWindow:
    """Reception to MAVLink hand-over over the last ``window_s`` (what a flood does now)."""

    window_s: float = field(metadata=meta(key="s"))
    n: int
    p50_ms: float = field(metadata=meta(key="p50"))
    p99_ms: float = field(metadata=meta(key="p99"))
    max_ms: float = field(metadata=meta(key="max"))


@dataclass(frozen=True, slots=True)
class LatencyTicks:
    """The same latency over one kind of tick (those that wrote MAVLink bytes, or not)."""

    n: int
    p50_ms: float = field(metadata=meta(key="p50"))
    p99_ms: float = field(metadata=meta(key="p99"))
    max_ms: float = field(metadata=meta(key="max"))

    @classmethod
    def of(cls, samples_s: Sequence[float]) -> LatencyTicks | None:
        """None without samples."""
        if not samples_s:
            return None
        lat = sorted(samples_s)
        return cls(
            len(lat), _quantile_ms(lat, 0.5), _quantile_ms(lat, 0.99), round(1e3 * lat[-1], 3)
        )


@dataclass(frozen=True, slots=True)
class LatencyStatus:
    """Per INS tick: reception (``t_host_s``) to the solution handed to MAVLink.

    ``wrote_bytes`` / ``no_bytes``: the same samples split by whether the tick wrote MAVLink
    bytes (an output was due: compose, pack, send and tlog inside the tick) or not (the
    target of issue 24 is for the first kind).
    """

    n: int
    p50_ms: float = field(metadata=meta(key="p50"))
    p99_ms: float = field(metadata=meta(key="p99"))
    max_ms: float = field(metadata=meta(key="max"))
    recent: LatencyWindow | None = field(default=None, metadata=OMIT)
    wrote_bytes: LatencyTicks | None = field(default=None, metadata=OMIT)
    no_bytes: LatencyTicks | None = field(default=None, metadata=OMIT)

    @classmethod
    def of(
        cls,
        samples_s: Sequence[float],
        taken_at_s: Sequence[float],
        now_s: float,
        window_s: float,
        wrote: Sequence[bool] | None = None,
    ) -> LatencyStatus | None:
        """None without samples; ``recent``: the samples taken in the last ``window_s``;
        ``wrote``: per sample, whether its tick wrote MAVLink bytes (None: no split)."""
        if not samples_s:
            return None
        split = wrote is not None and len(wrote) == len(samples_s)
        by_kind: tuple[list[float], list[float]] = ([], [])
        if split:
            assert wrote is not None
            for v, w in zip(samples_s, wrote, strict=True):
                by_kind[0 if w else 1].append(v)
        lat = sorted(samples_s)
        cut = now_s - window_s
        recent = sorted(v for v, t in zip(samples_s, taken_at_s, strict=True) if t >= cut)
        return cls(
            n=len(lat),
            p50_ms=_quantile_ms(lat, 0.5),
            p99_ms=_quantile_ms(lat, 0.99),
            max_ms=round(1e3 * lat[-1], 3),
            recent=None
            if not recent
            else LatencyWindow(
                window_s=window_s,
                n=len(recent),
                p50_ms=_quantile_ms(recent, 0.5),
                p99_ms=_quantile_ms(recent, 0.99),
                max_ms=round(1e3 * recent[-1], 3),
            ),
            wrote_bytes=LatencyTicks.of(by_kind[0]),
            no_bytes=LatencyTicks.of(by_kind[1]),
        )


def _quantile_ms(ordered: Sequence[float], q: float) -> float:
    i = len(ordered) // 2 if q == 0.5 else min(len(ordered) - 1, int(q * len(ordered)))
    return round(1e3 * ordered[i], 3)


@dataclass(frozen=True, slots=True)
class OutputLatency:
    """One MAVLink output: validity time to sent, over its recent sends."""

    n: int
    min_ms: float = field(metadata=meta(key="min"))
    median_ms: float = field(metadata=meta(key="median"))
    p95_ms: float = field(metadata=meta(key="p95"))
    max_ms: float = field(metadata=meta(key="max"))
    wire_ms: float = field(metadata=meta(key="wire"))


@dataclass(frozen=True, slots=True)
class RecentCounts:
    """How much ``sent`` and ``skipped`` grew over the last ``window_s`` (the page's)."""

    window_s: float = field(metadata=meta(key="s"))
    sent: Mapping[str, int]
    skipped: Mapping[str, int]


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """The MAVLink adapter (:class:`companion.mavlink.adapter.MavlinkStatus`), as reported."""

    connection: str
    link_up: bool
    origin: str
    origin_source: str | None
    position_accepted: str
    ekf_flags: int | None
    sent: Mapping[str, int]
    received: Mapping[str, int]
    skipped: Mapping[str, int]
    latency_s: float | None
    latency_ms: Mapping[str, OutputLatency]
    recommended_params: Mapping[str, int]
    reset_counter: int
    last_statustext: str | None
    autopilot_address: str | None
    impostors: Mapping[str, int]
    origin_rejected: int
    signature_rejected: int
    recent: RecentCounts | None = field(default=None, metadata=PAGE_OMIT)

    @classmethod
    def of(cls, s: MavlinkStatus) -> LinkStatus:
        return cls(
            connection=s.connection,
            link_up=s.link_up,
            origin=s.origin.phase.value,
            origin_source=s.origin.source,
            position_accepted=s.position_accepted.value,
            ekf_flags=s.ekf_flags,
            sent=dict(s.sent),
            received=dict(s.received),
            skipped=dict(s.skipped),
            latency_s=s.latency_s,
            latency_ms={
                name: OutputLatency(
                    n=st.n,
                    min_ms=round(1e3 * st.min_s, 3),
                    median_ms=round(1e3 * st.median_s, 3),
                    p95_ms=round(1e3 * st.p95_s, 3),
                    max_ms=round(1e3 * st.max_s, 3),
                    wire_ms=round(1e3 * st.wire_s, 3),
                )
                for name, st in s.latency.items()
            },
            recommended_params=dict(s.recommended_params),
            reset_counter=s.reset_counter,
            last_statustext=None if s.last_statustext is None else str(s.last_statustext.text),
            autopilot_address=s.autopilot_address,
            impostors=dict(s.impostors),
            origin_rejected=s.origin_rejected,
            signature_rejected=s.signature_rejected,
        )


# -- what the service adds: field log, transports, the page server, the status file ----------
@dataclass(frozen=True, slots=True)
class WriterCounts:
    """The raw log's writer (written into ``logging`` once it exists)."""

    written: Mapping[str, int]
    dropped_records: Mapping[str, int]
    dropped_bytes: Mapping[str, int]
    failures: int
    first_error: str | None


@dataclass(frozen=True, slots=True)
class LoggingStatus:
    """The field log (:class:`companion.service.fieldlog.FieldLog`): ``state`` ok / degraded /
    off, the reason when degraded, what could not be written."""

    dir: str | None
    state: str
    reason: str | None
    paused: bool
    writer: WriterCounts | None = field(default=None, metadata=FLAT)
    tlog_dropped: int | None = field(default=None, metadata=OMIT)
    estimates_dropped: int | None = field(default=None, metadata=OMIT)


@dataclass(frozen=True, slots=True)
class TransportStatus:
    """One source's reader: errors by type, unreadable inputs, reopens, seconds it could not
    read, and its queue and budget (:meth:`companion.session.budget.Scheduler.status`)."""

    open: bool
    errors: Mapping[str, int]
    bad_input: Mapping[str, int]
    reopens: int
    down_s: float
    last_error: str | None
    queue: Mapping[str, Any] | None

    @classmethod
    def of(cls, t: Transport, queue: Mapping[str, Any] | None, now_s: float) -> TransportStatus:
        """``now_s``: ``time.monotonic()`` (a transport counts its down time on it)."""
        st = t.stats
        return cls(
            open=t.is_open,
            errors=dict(st.errors),
            bad_input=dict(st.bad_input),
            reopens=st.reconnects,
            down_s=round(st.lost_s(now_s), 3),
            last_error=st.last_error,
            queue=queue,
        )


@dataclass(frozen=True, slots=True)
class PageServerStatus:
    """The status page's server: URL, clients, errors (``enabled`` is always true here)."""

    enabled: bool
    url: str | None
    listening: bool
    interval_s: float
    connections: int
    streams: int
    snapshots_sent: int
    errors: Mapping[str, int]
    last_error: str | None


@dataclass(frozen=True, slots=True)
class PageOff:
    """``status_page.enabled = false``."""

    enabled: bool = False


@dataclass(frozen=True, slots=True)
class StatusFileStats:
    """The status file's writer (:meth:`companion.service.statusfile.StatusFileWriter.stats`)."""

    submitted: int
    written: int
    superseded: int
    errors: int
    last_error: str | None


# -- what only the page shows -----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class LocalOrigin:
    """The local frame's origin."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float

    @classmethod
    def of(cls, origin: GeoPoint | None) -> LocalOrigin | None:
        if origin is None:
            return None
        return cls(origin.latitude_deg, origin.longitude_deg, origin.altitude_m)


@dataclass(frozen=True, slots=True)
class SolutionNow:
    """The last navigation solution (``heading_deg``: 0-360, None when unknown)."""

    t_valid_s: float
    north_m: float
    east_m: float
    heading_deg: float | None
    fix_valid: bool

    @classmethod
    def of(cls, sol: Any) -> SolutionNow | None:
        """``sol``: a :class:`companion.fusion.solution.NavSolution` (None: none yet)."""
        if sol is None:
            return None
        return cls(
            t_valid_s=round(sol.t_valid_s, 3),
            north_m=round(sol.north_m, 3),
            east_m=round(sol.east_m, 3),
            heading_deg=None
            if sol.heading_rad is None
            else round(math.degrees(sol.heading_rad) % 360.0, 1),
            fix_valid=sol.fix_valid,
        )


@dataclass(frozen=True, slots=True)
class DvlStatus:
    """The DVL's last velocity, its bottom lock, and whether the engine uses it (not stale)."""

    velocity_body_mps: tuple[float | None, ...]
    speed_mps: float | None
    valid: bool
    bottom_lock: bool
    altitude_m: float | None
    age_s: float | None
    used: bool

    @classmethod
    def of(cls, dvl: DvlFrame | None, now_s: float, used: bool) -> DvlStatus | None:
        """The last DVL frame at ``now_s`` (service clock); None before the first."""
        if dvl is None:
            return None
        return cls(
            velocity_body_mps=tuple(finite_round(v, 3) for v in dvl.velocity_body_mps),
            speed_mps=finite_round(math.hypot(*dvl.velocity_body_mps[:2]), 3),
            valid=dvl.velocity_valid,
            bottom_lock=dvl.bottom_lock,
            altitude_m=finite_round(dvl.altitude_m, 2),
            age_s=finite_round(now_s - dvl.t_host_s, 2),
            used=used,
        )


@dataclass(frozen=True, slots=True)
class AutopilotView:
    """What the autopilot says of its own depth and position (GLOBAL_POSITION_INT)."""

    depth_m: float | None
    latitude_deg: float | None
    longitude_deg: float | None

    @classmethod
    def of(cls, autopilot: Any) -> AutopilotView:
        """``autopilot``: :class:`companion.mavlink.autopilot.AutopilotState`."""
        gp = autopilot.global_position
        return cls(
            depth_m=finite_round(autopilot.depth_m, 2),
            latitude_deg=None if gp is None else finite_round(gp.lat_deg, 7),
            longitude_deg=None if gp is None else finite_round(gp.lon_deg, 7),
        )


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """Depth, latitude/longitude, DVL, the last fix the engine used (``last_fix_age_s`` on the
    service clock) and, with MAVLink, the autopilot's view. None where unknown."""

    depth_m: float | None
    latitude_deg: float | None
    longitude_deg: float | None
    dvl: DvlStatus | None
    last_fix_age_s: float | None
    last_fix_kind: str | None
    autopilot: AutopilotView | None = field(default=None, metadata=OMIT)


@dataclass(frozen=True, slots=True)
class PageMessage:
    """One line of the page's message list: a STATUSTEXT sent or received, or a link event."""

    utc_s: float = field(metadata=meta(key="utc"))
    kind: str  # "sent" | "received" | "event"
    severity: int | None
    text: str


class VehicleText(Protocol):
    """A STATUSTEXT the vehicle sent (:class:`companion.mavlink.autopilot.StatusText`)."""

    @property
    def severity(self) -> int: ...
    @property
    def text(self) -> str: ...
    @property
    def t_s(self) -> float: ...


#: One point of the estimated track: (t_valid_s, north_m, east_m, sigma_m).
TrackPoint = tuple[float, float, float, float]
#: One absolute fix: (t_valid_s, source, north_m, east_m, accuracy_m or None, kind).
FixPoint = tuple[float, str, float, float, float | None, str]


# -- the whole status -------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ServiceStatus:
    """The service status: what the bridge, the field log, the transports and the page say.

    The bridge's own parts (``sources`` to ``mavlink``) are always built; the service fills
    the rest; the page adds what only it keeps (rates, recent counts, track, fixes, messages,
    its verdict).
    """

    sources: Mapping[str, SourceStatus]
    engine: EngineStatus
    solutions: int
    latency_ms: LatencyStatus | None = field(default=None, metadata=OMIT)
    mavlink: LinkStatus | None = field(default=None, metadata=OMIT)
    logging: LoggingStatus | None = field(default=None, metadata=OMIT)
    transports: Mapping[str, TransportStatus] | None = field(default=None, metadata=OMIT)
    status_page: PageServerStatus | PageOff | None = field(default=None, metadata=OMIT)
    t_monotonic_s: float | None = field(default=None, metadata=OMIT)
    updated_utc: str | None = field(default=None, metadata=OMIT)
    stopped: bool = field(default=False, metadata=OMIT)
    #: For ``companion status``: is the writer alive, how old may the file be, its writer.
    pid: int | None = field(default=None, metadata=FILE_OMIT)
    status_interval_s: float | None = field(default=None, metadata=FILE_OMIT)
    status_file: StatusFileStats | None = field(default=None, metadata=FILE_OMIT)
    origin: LocalOrigin | None = field(default=None, metadata=PAGE)
    now: SolutionNow | None = field(default=None, metadata=PAGE)
    vehicle: VehicleStatus | None = field(default=None, metadata=PAGE)
    headline: Headline | None = field(default=None, metadata=PAGE)
    track: tuple[TrackPoint, ...] = field(default=(), metadata=PAGE)
    track_spacing_s: float | None = field(default=None, metadata=PAGE)
    fixes: tuple[FixPoint, ...] = field(default=(), metadata=PAGE)
    messages: tuple[PageMessage, ...] = field(default=(), metadata=PAGE)
    #: The vehicle's STATUSTEXTs (newest last): the page lists the new ones; never written.
    received_texts: tuple[VehicleText, ...] = field(default=(), metadata=meta(view=View.NONE))


@dataclass(frozen=True, slots=True)
class StartingStatus:
    """Before the first status: the file written at start (with the pid, so that ``companion
    status`` tells a start in progress from a failed one) and the page's first snapshot."""

    starting: bool = True
    pid: int | None = field(default=None, metadata=OMIT)
    updated_utc: str | None = field(default=None, metadata=OMIT)
    status_interval_s: float | None = field(default=None, metadata=OMIT)


#: What the page's script is given: a snapshot, or the one before the first.
PageJson = ServiceStatus | StartingStatus


# -- serialising ------------------------------------------------------------------------------
@functools.cache
def _fields(cls: type) -> tuple[tuple[str, str, _Meta], ...]:
    """(attribute, JSON key, metadata) of a model class, in order."""
    out = []
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_META) or _Meta(None, View.BOTH, False, False)
        out.append((f.name, meta.key or f.name, meta))
    return tuple(out)


def to_json(obj: Any, view: View = View.FILE) -> Any:
    """The JSON value of a model object (dicts, lists, numbers, strings, None) for ``view``:
    the one serialiser of the status. Enums are written as their value."""
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    if isinstance(obj, enum.Enum):
        return obj.value
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for name, key, meta in _fields(type(obj)):
            if not meta.view & view:
                continue
            value = getattr(obj, name)
            if meta.omit and (value is None or value is False):
                continue
            if meta.flatten:
                out.update(to_json(value, view))
            else:
                out[key] = to_json(value, view)
        return out
    if isinstance(obj, Mapping):
        return {str(k): to_json(v, view) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_json(v, view) for v in obj]
    raise TypeError(f"status: cannot write {type(obj).__name__} as JSON")


def as_dict(obj: Any, view: View = View.FILE) -> dict[str, Any]:
    """:func:`to_json` of a model object (a dict: what the status file and page hold)."""
    out = to_json(obj, view)
    if not isinstance(out, dict):
        raise TypeError(f"status: {type(obj).__name__} is not a section")
    return out


def status_line(status: ServiceStatus) -> str:
    """One line for systemd's ``STATUS=``: every source's state, the engine's, its sigma,
    MAVLink's link and acceptance, the field log's state."""
    src = " ".join(f"{n}={s.state}" for n, s in status.sources.items())
    eng = status.engine
    pos = f" sigma={eng.sigma_m}m" if eng.sigma_m is not None else ""
    mav = ""
    if status.mavlink is not None:
        m = status.mavlink
        mav = f" mavlink={'up' if m.link_up else 'down'} accepted={m.position_accepted}"
    log = "" if status.logging is None else f" logging={status.logging.state}"
    return f"{src} engine={eng.state}{pos}{mav}{log}"


# -- the schema -------------------------------------------------------------------------------
def schema(root: Any = PageJson, view: View = View.PAGE) -> dict[str, str]:
    """Every key path :func:`to_json` can write for ``root`` in ``view``, with its type.

    Paths: ``.key`` a key, ``.*`` any key of a mapping, ``[]`` any item of a list, ``[i]``
    the ``i``-th item of a fixed tuple (``fixes[][5]``); the root is ``""``. Types: ``int``,
    ``float``, ``str``, ``bool``, ``null``, ``object``, ``list``, ``json`` (anything below:
    an open mapping), joined with ``|``.
    """
    out: dict[str, set[str]] = {}
    _walk(root, "", view, out)
    return {path.lstrip("."): "|".join(sorted(kinds)) for path, kinds in sorted(out.items())}


_SCALARS = {bool: "bool", int: "int", float: "float", str: "str", type(None): "null"}


def _walk(tp: Any, path: str, view: View, out: dict[str, set[str]]) -> None:
    kinds = out.setdefault(path, set())
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        for arg in args:
            _walk(arg, path, view, out)
    elif tp in _SCALARS:
        kinds.add(_SCALARS[tp])
    elif tp is Any:
        kinds.add("json")
    elif isinstance(tp, type) and issubclass(tp, enum.Enum):
        kinds.add("str")
    elif isinstance(tp, type) and dataclasses.is_dataclass(tp):
        kinds.add("object")
        _walk_fields(tp, path, view, out)
    elif origin is Mapping or tp is Mapping:
        kinds.add("object")
        _walk(args[1] if args else Any, f"{path}.*", view, out)
    elif origin is tuple and args and args[-1] is not Ellipsis:
        kinds.add("list")
        for i, arg in enumerate(args):
            _walk(arg, f"{path}[{i}]", view, out)
    elif origin is tuple:
        kinds.add("list")
        _walk(args[0] if args else Any, f"{path}[]", view, out)
    else:
        raise TypeError(f"status schema: no rule for {tp!r} at {path or 'the root'}")


def _walk_fields(cls: type, path: str, view: View, out: dict[str, set[str]]) -> None:
    hints = typing.get_type_hints(cls)
    for name, key, meta in _fields(cls):
        if not meta.view & view:
            continue
        if meta.flatten:  # its keys are its parent's
            for arg in typing.get_args(hints[name]) or (hints[name],):
                if arg is not type(None):
                    _walk_fields(arg, path, view, out)
        else:
            _walk(hints[name], f"{path}.{key}", view, out)
