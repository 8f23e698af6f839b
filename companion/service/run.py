"""``companion run``: the bridge as a service, and ``replay --mavlink`` through the same code.

Live: the acquisition loop (:class:`~companion.session.acquire.Acquisition`, one reader thread
per source) stamps every read with host monotonic time and queues it, one bounded queue per
source; the main thread takes records by the per-source budgets (INS first, then DVL, a
flooding source at a trickle: :mod:`companion.session.budget`), writes each to the field log,
decodes it (:class:`~companion.service.bridge.Bridge`) and charges its decode time to its
source, sends MAVLink, pings the systemd watchdog every loop and writes the status. Nothing
blocks longer than ``POLL_S`` (20 ms) without data, and no flood makes a loop longer than a few
milliseconds of its decoding (so SIGTERM is honoured at once). ``replay --mavlink`` is the same
loop over a recorded session.

Field log per run: ``<logging.dir>/<UTC start>/`` holds the raw session (as ``record``),
``mavlink.tlog`` (every message sent and received) and ``estimates.csv``. A full or failing disk
never stops navigation: each log degrades (closed, what it could not write counted, retried
with back-off), and below ``logging.min_free_mib`` of free space the raw log is paused; the
status says ``logging: degraded`` and the vehicle gets a STATUSTEXT
(:mod:`companion.service.fieldlog`).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import errno
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config import Config, EngineConfig, engine_file_error
from companion.mavlink.config import MavlinkConfig
from companion.service.bridge import (
    ESTIMATES_HEADER,
    Bridge,
    load_engine,
    nav_settings,
    write_status_file,
)
from companion.service.fieldlog import DISK_ERRNOS, FieldLog
from companion.service.sdnotify import Notifier, WatchdogPinger
from companion.service.status_collect import StatusCollector
from companion.service.status_model import StartingStatus, View, as_dict, status_line
from companion.service.statusfile import StatusFileWriter
from companion.service.statuspage import open_status_page
from companion.session.acquire import Acquisition
from companion.session.budget import priorities_of
from companion.session.format import SessionReader, SessionWriter
from companion.session.record import open_transports, session_writer
from companion.session.replay import SessionTransport, frontend_for
from drivers.errors import ConfigError, EstimatorError
from drivers.frontend import Frontend

log = logging.getLogger(__name__)

#: How long the service loop waits for records before it does its idle work (watchdog,
#: health, status): nothing blocks longer than this without data.
POLL_S = 0.02


def _log_base(cfg: Config) -> Path:
    """``logging.dir``, made if missing. A path that cannot work (under /proc, a file, no
    permission, a read-only file system) is a ConfigError naming the key; a full or failing
    disk is not (the service starts and its field log degrades)."""
    base = Path(cfg.logging.dir)
    try:
        base.mkdir(parents=True, exist_ok=True)
        if not os.access(base, os.W_OK | os.X_OK):
            raise PermissionError(errno.EACCES, "not writable", str(base))
    except OSError as e:
        if e.errno in DISK_ERRNOS:
            log.warning("logging.dir %s: %s; the field log waits for the disk", base, e)
            return base
        raise cfg.error(
            f"logging.dir: cannot use {base} for the field log: {e.strerror or e}"
        ) from None
    return base


def _check_status_file(cfg: Config) -> None:
    """Write the status file once at start: a path that can never be written is a ConfigError
    (it would otherwise fail silently for the whole run)."""
    path = cfg.service.status_file
    if not path:
        return
    try:
        # With the pid and time, `companion status` tells a start in progress from a failed one.
        starting = StartingStatus(
            pid=os.getpid(),
            updated_utc=_dt.datetime.now(_dt.UTC).isoformat(),
            status_interval_s=cfg.service.status_interval_s,
        )
        write_status_file(path, as_dict(starting))
    except OSError as e:
        if e.errno in DISK_ERRNOS:
            return
        raise cfg.error(f"service.status_file: cannot write {path}: {e.strerror or e}") from None


def run_service(
    cfg: Config,
    *,
    stop: threading.Event | None = None,
    notifier: Notifier | None = None,
    clock: Callable[[], float] = time.monotonic,
    on_ready: Callable[[Bridge], None] | None = None,
) -> int:
    """Run until ``stop`` is set (SIGTERM/SIGINT in the CLI). Returns the exit code.

    Raises ConfigError (one line naming the key and its line) for a setting found unusable
    at start: the log directory, the status file, a transport that can never open.
    """
    stop = stop or threading.Event()
    notifier = notifier or Notifier.from_env()
    pinger = WatchdogPinger(notifier, clock=clock)
    try:
        engine = load_engine(cfg.engine)
    except (ConfigError, EstimatorError) as e:  # a missing or bad file: located in the config
        raise cfg.error(engine_file_error(cfg.engine, e)) from None
    anchor = (time.time(), clock())
    _check_status_file(cfg)
    status_writer = StatusFileWriter(cfg.service.status_file) if cfg.service.status_file else None

    run_dir: Path | None = None
    if cfg.logging.enabled:
        base = _log_base(cfg)
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        run_dir = base / stamp

    adapter = None
    if cfg.mavlink is not None:
        from companion.mavlink import MavlinkAdapter

        tlog_dir = None
        if run_dir is not None:
            try:
                run_dir.mkdir(parents=True, exist_ok=True)
                tlog_dir = run_dir
            except OSError as e:  # a full disk: no tlog this run, the field log retries
                log.warning("tlog: %s: %s; no tlog this run", run_dir, e.strerror or e)
        try:  # an endpoint that cannot be opened, a signing key that cannot be read
            adapter = MavlinkAdapter(cfg.mavlink, cfg.origin, clock=clock, tlog_dir=tlog_dir)
        except ConfigError as e:
            raise cfg.error(e) from None
    frontend = Frontend(cfg.sources, cfg.origin, utc_anchor=anchor)
    nav = engine.nav(nav_settings(cfg.engine))

    def make_writer(directory: Path) -> SessionWriter:
        # The field log rotates at logging.max_file_mib (record's own setting is for `record`).
        return session_writer(
            cfg,
            directory,
            monotonic_anchor_s=clock(),
            max_file_mib=cfg.logging.max_file_mib,
            clock=clock,
        )

    def tlog_state() -> tuple[int, str | None]:
        assert adapter is not None
        st = adapter.status()
        return st.tlog_dropped, st.tlog_error

    field_log = FieldLog(
        run_dir,
        make_writer,
        min_free_mib=cfg.logging.min_free_mib,
        clock=clock,
        tlog=tlog_state if adapter is not None else None,
        estimates_header=ESTIMATES_HEADER,
    )
    codecs = {n: s.codec for n, s in cfg.sources.items()}
    acq = Acquisition(
        open_transports(cfg, clock),
        writer=field_log.writer,
        priorities=priorities_of(codecs),
        clock=clock,
    )
    page = open_status_page(cfg.status_page, clock=clock)  # served from its own threads
    bridge = Bridge(
        frontend,
        nav,
        adapter=adapter,
        stale_after_s=cfg.service.stale_after_s,
        codecs=codecs,
        clock=clock,
        estimates=field_log.estimates,
        overload=acq.flood_detail,
        engine_notes=engine.notes,
        engine_setup=engine.setup,
        degraded_share=cfg.service.degraded_reject_share,
        write_header=False,
        on_frame=None if page is None else page.on_frame,
        on_solution=None if page is None else page.on_solution,
    )
    bridge.extra_health["logging"] = field_log.state
    # The one status of each tick: for the page, the status file and systemd alike.
    collector = StatusCollector(
        bridge,
        field_log=field_log,
        acquisition=acq,
        page=page,
        status_writer=status_writer,
        status_interval_s=cfg.service.status_interval_s,
        pid=os.getpid(),
    )
    acq.start()
    acq.wait_ready(5.0)
    try:
        acq.raise_fatal()
    except ConfigError as e:
        acq.stop()
        field_log.close()
        if adapter is not None:
            adapter.close()
        raise cfg.error(e) from None
    notifier.ready(
        f"running: {', '.join(cfg.sources)}" + (f", log {run_dir}" if run_dir is not None else "")
    )
    log.info("%s", startup_line(cfg, engine.setup, run_dir))
    if page is not None:
        page.start(collector.current)
    if on_ready is not None:
        on_ready(bridge)
    next_status = clock()

    def on_idle() -> None:
        nonlocal next_status
        pinger.tick()
        for source, flooding, detail in acq.take_flood_events():
            if flooding:
                log.warning("%s: %s", source, detail)
            else:
                log.info("%s: %s", source, detail)
        changes = bridge.tick(0.0)
        for change in changes:  # for the worse: a warning (`-q` and `journalctl -p warning`)
            log.log(logging.WARNING if change in bridge.worse else logging.INFO, "%s", change)
        now = clock()
        due = now >= next_status
        queues = None
        if due:
            next_status = now + cfg.service.status_interval_s
            for change in field_log.check():
                log.warning("%s", change)
            queues = acq.queue_status()  # once per status: the drop file and the status
            field_log.note_drops(queues)
            if acq.writer is None and field_log.writer is not None:
                acq.writer = field_log.writer  # created late (the disk refused it at start)
        collector.begin_tick(now, queues)  # built below on first use, at most once
        if page is not None:
            page.tick(changes)
        if due:
            status = collector.current()
            notifier.status(status_line(status))
            if status_writer is not None:
                status_writer.submit(as_dict(status, View.FILE))  # written by its own thread

    perf = time.perf_counter
    stopped_cleanly = False
    try:
        while not stop.is_set():
            try:
                for rec in acq.records(POLL_S):
                    t0 = perf()
                    bridge.push(rec)
                    acq.charge(rec, perf() - t0)
            except ConfigError as e:
                raise cfg.error(e) from None
            on_idle()
        stopped_cleanly = True
    finally:
        notifier.stopping("stopping")
        if page is not None:
            page.close()
        # What is still queued is logged and, after a clean stop, decoded: the field log holds
        # exactly what the service decoded, so its replay gives the same counts.
        acq.stop(on_record=bridge.push if stopped_cleanly else None)
        if stopped_cleanly:  # the end of every stream, as a replay of the log ends it
            bridge.finish(clock())
        field_log.close()
        if adapter is not None:
            adapter.close()
        if status_writer is not None:
            status_writer.close(final=as_dict(collector.final(), View.FILE))
    return 0


def startup_line(cfg: Config, setup: Any, run_dir: Path | None) -> str:
    """What the journal says once the service runs: sources, estimator, output, origin, log."""
    if setup is None:
        engine = "the bundled engine"
    else:
        engine = f"{setup.name} ({'bundled default' if setup.default else 'NOT the default'})"
    if cfg.mavlink is None:
        out = "no MAVLink output"
    else:
        outputs = ", ".join(o.value for o in cfg.mavlink.outputs)
        out = f"MAVLink {cfg.mavlink.connection} ({outputs})"
    o = cfg.origin
    origin = (
        f"origin {o.latitude_deg:.6f}, {o.longitude_deg:.6f} (config)"
        if o is not None
        else "origin from the vehicle or the first geodetic fix"
    )
    return f"running: sources {', '.join(cfg.sources)}; estimator {engine}; {out}; {origin}; " + (
        f"field log {run_dir}" if run_dir is not None else "no field log"
    )


def replay_to_mavlink(
    session: str | Path,
    connection: str,
    *,
    realtime: bool = False,
    speed: float = 1.0,
    engine_cfg: EngineConfig | None = None,
    mavlink_overrides: dict[str, Any] | None = None,
    mavlink_config: MavlinkConfig | None = None,
    tlog_dir: str | Path | None = None,
    stop: threading.Event | None = None,
    on_record: Callable[[float], None] | None = None,
    on_frame: Callable[[Any], None] | None = None,
    on_solution: Callable[[Any], None] | None = None,
    on_ready: Callable[[Bridge], None] | None = None,
) -> Bridge:
    """Drive a recorded session through the whole bridge into a MAVLink endpoint.

    The session is read by the acquisition loop of ``run`` (as a
    :class:`~companion.session.replay.SessionTransport`) and decoded by the same bridge. With
    ``realtime`` the records are paced as recorded; otherwise as fast as possible, on a
    virtual clock that follows the recording, so output rates are the configured ones in
    session time, and message times (``time_usec``) are the session's UTC. ``on_record`` is
    called with the session time after each record (a bench peer pumps its socket there),
    ``on_ready`` with the bridge before the first record. The engine is ``engine_cfg``'s (default: the bundled engine); the MAVLink settings are
    ``mavlink_config`` (its connection replaced by ``connection``), or the defaults with
    ``mavlink_overrides`` (a ``[mavlink]``-like table) over them.
    """
    from companion.mavlink import MavlinkAdapter

    reader = SessionReader(session)
    frontend = frontend_for(reader)
    ecfg = engine_cfg or EngineConfig()
    engine = load_engine(ecfg)
    if mavlink_config is not None and mavlink_overrides:
        raise ValueError("replay_to_mavlink: give mavlink_config or mavlink_overrides, not both")
    if mavlink_config is None:
        mcfg = MavlinkConfig.from_mapping({"connection": connection, **(mavlink_overrides or {})})
    else:
        mcfg = dataclasses.replace(mavlink_config, connection=connection)
    t_rec = [0.0]
    wall0 = time.monotonic()
    first: list[float] = []

    def session_clock() -> float:
        if realtime and first:
            return first[0] + (time.monotonic() - wall0) * speed
        return t_rec[0]

    anchor = reader.utc_anchor or (time.time(), 0.0)

    def session_wall() -> float:
        return anchor[0] + (session_clock() - anchor[1])

    adapter = MavlinkAdapter(
        mcfg, frontend.origin, clock=session_clock, tlog_dir=tlog_dir, wall_clock=session_wall
    )
    nav = engine.nav(nav_settings(ecfg))
    bridge = Bridge(
        frontend,
        nav,
        adapter=adapter,
        codecs={n: s.codec for n, s in reader.sources.items()},
        clock=session_clock,
        on_frame=on_frame,
        on_solution=on_solution,
        engine_notes=engine.notes,
        engine_setup=engine.setup,
    )
    acq = Acquisition([SessionTransport(reader, realtime=realtime, speed=speed)], threaded=False)
    if on_ready is not None:
        on_ready(bridge)
    try:
        while (
            not acq.finished
            and not (stop is not None and stop.is_set())
            and bridge.nav.rate_error is None
        ):
            recs = acq.poll(POLL_S)
            if not recs:
                adapter.poll(0.0)  # a paced replay waits for its next record: serve the link
                continue
            for rec in recs:
                if not first:
                    first.append(rec.t_host_s)
                    wall0 = time.monotonic()
                t_rec[0] = rec.t_host_s
                bridge.push(rec)
                bridge.tick(0.0)
                if on_record is not None:
                    on_record(t_rec[0])
        bridge.finish(t_rec[0])
        for _ in range(3):
            bridge.tick(0.01)
            if on_record is not None:
                on_record(t_rec[0])
    finally:
        acq.stop()
        adapter.close()
    _raise_rate_error(bridge, session)
    return bridge


def read_status(path: str | Path, max_age_s: float | None = None) -> dict[str, Any]:
    """Read the status file ``run`` writes; ConfigError if missing or unreadable."""
    p = Path(path)
    try:
        status: dict[str, Any] = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(
            f"{p}: no readable status ({e}); is `companion run` running "
            f"with service.status_file set?"
        ) from None
    return status


def replay_bridge(
    session: str | Path,
    *,
    engine_cfg: EngineConfig | None = None,
    on_ready: Callable[[Bridge], None] | None = None,
    on_frame: Callable[[Any], None] | None = None,
    on_solution: Callable[[Any], None] | None = None,
    rows: list[Any] | None = None,
) -> Bridge:
    """Run a recorded session through the bridge (drivers, clock, navigation core; no
    MAVLink) as fast as possible. ``on_ready`` gets the bridge before the first record;
    ``on_frame`` / ``on_solution`` see every frame and every solution; ``rows`` receives every
    model input row the navigation core builds (:class:`models.rows.Row`). The engine is
    ``engine_cfg``'s (default: the bundled engine). Returns the bridge (status, counters,
    its navigation core)."""
    reader = SessionReader(session)
    frontend = frontend_for(reader)
    ecfg = engine_cfg or EngineConfig()
    engine = load_engine(ecfg)
    t_now = [0.0]
    bridge = Bridge(
        frontend,
        engine.nav(nav_settings(ecfg), rows),
        codecs={n: s.codec for n, s in reader.sources.items()},
        clock=lambda: t_now[0],
        on_frame=on_frame,
        on_solution=on_solution,
        engine_notes=engine.notes,
        engine_setup=engine.setup,
    )
    if on_ready is not None:
        on_ready(bridge)
    acq = Acquisition([SessionTransport(reader)], threaded=False)
    try:
        while not acq.finished and bridge.nav.rate_error is None:
            for rec in acq.poll(POLL_S):
                t_now[0] = rec.t_host_s
                bridge.push(rec)
        bridge.finish(t_now[0])
    finally:
        acq.stop()
    _raise_rate_error(bridge, session)
    return bridge


def _raise_rate_error(bridge: Bridge, session: str | Path) -> None:
    """A replay whose model cannot serve the session's INS rate is an error (exit 2), not a
    replay that quietly produced nothing."""
    if bridge.nav.rate_error is not None:
        raise EstimatorError(f"{session}: {bridge.nav.rate_error}")


def replay_track(
    session: str | Path, *, engine_cfg: EngineConfig | None = None
) -> tuple[list[Any], list[Any]]:
    """The estimates and fixes of a session run through the bridge (no MAVLink), as geodetic
    points (:class:`companion.session.gis.GeoPointRecord`) for GeoJSON / CSV / MCAP export.

    Times are UTC Unix seconds when the session has its UTC anchor. The engine is
    ``engine_cfg``'s (default: the bundled engine).
    """
    from companion.session.export import fix_point
    from companion.session.gis import GeoPointRecord

    anchor = SessionReader(session).utc_anchor
    held: list[Bridge] = []

    def unix(t: float) -> float:
        return anchor[0] + (t - anchor[1]) if anchor is not None else t

    estimates: list[GeoPointRecord] = []
    fixes: list[GeoPointRecord] = []

    def on_frame(item: Any) -> None:
        p = fix_point(item, held[0].frontend.local) if not hasattr(item, "reason") else None
        if p is not None:
            fixes.append(dataclasses.replace(p, t_s=unix(p.t_s)))

    def on_solution(sol: Any) -> None:
        frame = held[0].frontend.local
        if frame is None:
            return
        lat, lon = frame.to_geodetic(sol.north_m, sol.east_m)
        vn, ve = sol.covariance_ned_m2[0][0], sol.covariance_ned_m2[1][1]
        estimates.append(
            GeoPointRecord(
                "estimate", "estimate", unix(sol.t_valid_s), lat, lon, math.sqrt(max(vn, ve))
            )
        )

    replay_bridge(
        session,
        engine_cfg=engine_cfg,
        on_ready=held.append,
        on_frame=on_frame,
        on_solution=on_solution,
    )
    return estimates, fixes
