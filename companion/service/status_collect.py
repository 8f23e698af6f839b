"""The one collector of the service status: the bridge, the field log, the transports, the page.

:func:`bridge_status` reads a :class:`~companion.service.bridge.Bridge` (health, engine,
latency, MAVLink and, for the page, clocks, origin, last solution, vehicle) into a
:class:`~companion.service.status_model.ServiceStatus`; :class:`StatusCollector` adds what the
running service has around it, once per service tick, for the status file, the page and
systemd alike. Nothing else reads the bridge for the status.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import logging
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from companion.service.status_model import (
    AutopilotView,
    ClockStatus,
    DvlStatus,
    EngineStatus,
    LatencyStatus,
    LinkStatus,
    LocalOrigin,
    PageOff,
    ServiceStatus,
    SolutionNow,
    SourceStatus,
    StatusFileStats,
    TransportStatus,
    VehicleStatus,
    finite_round,
)

if TYPE_CHECKING:
    from companion.mavlink.adapter import MavlinkStatus
    from companion.service.bridge import Bridge
    from companion.service.fieldlog import FieldLog
    from companion.service.statusfile import StatusFileWriter
    from companion.service.statuspage import StatusPage
    from companion.session.acquire import Acquisition

log = logging.getLogger(__name__)

#: ``latency_ms.recent`` covers the INS ticks of this many last seconds.
LATENCY_RECENT_S = 10.0


def bridge_status(
    bridge: Bridge,
    *,
    page_view: bool = False,
    on_error: Callable[[str, str], None] | None = None,
) -> ServiceStatus:
    """The bridge's part of the status (``sources``, ``engine``, ``solutions``,
    ``latency_ms``, ``mavlink``); with ``page_view`` also what the page shows of it (each
    source's clock, the origin, the last solution, the vehicle panel, the vehicle's
    STATUSTEXTs). A failure in the page's part is reported to ``on_error(kind, text)`` (the
    page counts it) and leaves that part out: the status itself always goes out."""
    pipes = bridge.frontend.pipelines
    health = bridge.source_health()
    nav = bridge.nav
    link = None if bridge.adapter is None else bridge.adapter.status()
    status = ServiceStatus(
        sources={
            n: SourceStatus.of(
                h.state.value,
                h.age_s,
                h.decoded,
                h.rejected,
                h.recent_reject_share,
                pipes[n].stats.rejected,
                clock=ClockStatus.of(pipes[n].clock_stats()) if page_view else None,
            )
            for n, h in health.items()
        },
        engine=EngineStatus.of(
            nav, bridge.engine_state(), bridge.engine_notes, bridge.engine_setup
        ),
        solutions=bridge.solutions,
        latency_ms=LatencyStatus.of(
            bridge.latency_s,
            bridge.latency_at_s,
            bridge.clock(),
            LATENCY_RECENT_S,
            bridge.latency_wrote,
        ),
        mavlink=None if link is None else LinkStatus.of(link),
    )
    if not page_view:
        return status
    try:
        return dataclasses.replace(
            status,
            origin=LocalOrigin.of(bridge.frontend.origin),
            now=SolutionNow.of(bridge.last_solution),
            vehicle=_vehicle(bridge, link),
            received_texts=() if link is None else link.autopilot.statustexts,
        )
    except Exception as e:  # the page's extras never stop the status
        (on_error or _log_error)("snapshot", f"the vehicle panel's data failed: {e!r}")
        return status


def _log_error(kind: str, text: str) -> None:
    log.warning("status: %s: %s", kind, text)


def _vehicle(bridge: Bridge, link: MavlinkStatus | None) -> VehicleStatus:
    """Depth, latitude/longitude of the last solution, the DVL, the last fix the engine used
    and, with MAVLink, what the autopilot says of its own depth and position."""
    now = bridge.clock()
    builder = bridge.nav.builder
    lat = lon = None
    local, sol = bridge.frontend.local, bridge.last_solution
    if sol is not None and local is not None:
        with contextlib.suppress(ValueError):
            lat, lon = local.to_geodetic(sol.north_m, sol.east_m)
    fix = bridge.last_fix
    depth = builder.depth
    return VehicleStatus(
        depth_m=None if depth is None else finite_round(depth.depth_m, 2),
        latitude_deg=None if lat is None else finite_round(lat, 7),
        longitude_deg=None if lon is None else finite_round(lon, 7),
        dvl=DvlStatus.of(builder.dvl, now, not bridge.nav.dvl_stale),
        last_fix_age_s=None if fix is None else round(now - fix[0], 1),
        last_fix_kind=None if fix is None else fix[1],
        autopilot=None if link is None else AutopilotView.of(link.autopilot),
    )


def transports_status(
    acq: Acquisition, queues: Mapping[str, Any] | None = None
) -> dict[str, TransportStatus]:
    """Per source: what its reader went through and its queue (``queues``: the acquisition's
    :meth:`~companion.session.acquire.Acquisition.queue_status`, read now when None)."""
    now = time.monotonic()
    if queues is None:
        queues = acq.queue_status()
    return {t.source: TransportStatus.of(t, queues.get(t.source), now) for t in acq.transports}


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat()


class StatusCollector:
    """Builds the running service's :class:`ServiceStatus` at most once per tick.

    The service loop calls :meth:`begin_tick` every loop; :meth:`current` builds the status on
    its first call in that tick (the page's snapshot, the status file and systemd's line share
    it) and returns the same object after. ``page``: the status page, whose own state the
    status reports and for which the page's extras are collected (None: no page).
    """

    def __init__(
        self,
        bridge: Bridge,
        *,
        field_log: FieldLog | None = None,
        acquisition: Acquisition | None = None,
        page: StatusPage | None = None,
        status_writer: StatusFileWriter | None = None,
        status_interval_s: float | None = None,
        pid: int | None = None,
        utc_now: Callable[[], str] = _utc_now,
    ) -> None:
        self.bridge = bridge
        self._field_log = field_log
        self._acq = acquisition
        self._page = page
        self._writer = status_writer
        self._interval_s = status_interval_s
        self._pid = pid
        self._utc_now = utc_now
        self._t_s: float | None = None
        self._queues: Mapping[str, Any] | None = None
        self._current: ServiceStatus | None = None

    def begin_tick(self, t_monotonic_s: float, queues: Mapping[str, Any] | None = None) -> None:
        """A new service tick at ``t_monotonic_s`` (the service clock); ``queues``: the
        acquisition's queue status if it was read this tick (it is read once per status)."""
        self._t_s = t_monotonic_s
        self._queues = queues
        self._current = None

    def current(self) -> ServiceStatus:
        """This tick's status (built now on the first call of the tick)."""
        if self._current is None:
            page = self._page
            base = bridge_status(
                self.bridge,
                page_view=page is not None,
                on_error=None if page is None else page.count,
            )
            self._current = dataclasses.replace(
                base,
                logging=None if self._field_log is None else self._field_log.logging_status(),
                transports=None
                if self._acq is None
                else transports_status(self._acq, self._queues),
                status_page=PageOff() if page is None else page.server_status(),
                t_monotonic_s=self.bridge.clock() if self._t_s is None else self._t_s,
                updated_utc=self._utc_now(),
                pid=self._pid,
                status_interval_s=self._interval_s,
                status_file=None
                if self._writer is None
                else StatusFileStats(**self._writer.stats()),
            )
        return self._current

    def final(self) -> ServiceStatus:
        """The last status, after the service stopped (``stopped``: its readers know that it
        is not live)."""
        return dataclasses.replace(
            bridge_status(self.bridge),
            logging=None if self._field_log is None else self._field_log.logging_status(),
            transports=None if self._acq is None else transports_status(self._acq),
            stopped=True,
            updated_utc=self._utc_now(),
            pid=self._pid,
        )
