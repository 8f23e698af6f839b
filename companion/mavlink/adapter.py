"""The MAVLink adapter: navigation solutions in, MAVLink 2 to ArduSub out, autopilot state back.

One :class:`MavlinkAdapter` owns one link, one pymavlink ``MAVLink`` object (its own sequence
numbers and signing state; no mavutil, no module-level state) and one tlog. It is driven from
the service loop and never blocks longer than asked:

* :meth:`poll` reads what arrived (waiting at most ``timeout_s``), handles the autopilot's
  messages, runs timers (heartbeat, handshake, command retries, link-loss detection) and sends
  what is due;
* :meth:`submit` hands over the newest :class:`NavSolution` and sends what is due;
* :meth:`announce` sends a STATUSTEXT; :meth:`status` returns a frozen snapshot.

The adapter is a thin shell: it does the I/O (link, parser, tlog) and wires pure policy
objects, each testable without a socket (``tests/companion/mavlink/test_mavlink_policy.py``):

* :class:`~companion.mavlink.schedule.OutputScheduler`: which output is due and what it says
  (rates, the early-send window, the stale policy, latency);
* :class:`~companion.mavlink.peer.PeerGuard`: whose messages count (ids, pinning, impostors,
  signatures, the heartbeat cheap path);
* :class:`~companion.mavlink.liveness.LinkWatch`: heartbeats both ways and link loss;
* :class:`~companion.mavlink.commands.CommandQueue`: commands with retries;
* :class:`~companion.mavlink.origin.OriginHandshake` and
  :class:`~companion.mavlink.autopilot.BootWatch`: the vehicle's origin and its reboots;
* :class:`~companion.mavlink.statustext.StatusTextLimiter`: every STATUSTEXT we send.

Sending rules are :mod:`companion.mavlink.schedule`'s (``docs/mavlink.md``); the adapter never
fabricates a fix. Only the configured autopilot (system *and* component id, and on UDP its
pinned address) can change our state (:mod:`companion.mavlink.peer`): an impostor raises an
``AUTOPILOT_IMPOSTOR`` event and the vehicle is told by STATUSTEXT. A different
GPS_GLOBAL_ORIGIN is believed only after a heartbeat gap, and not when it would move positions
by more than ``origin_max_jump_m`` (:mod:`companion.mavlink.origin`); a reboot needs a gap and
a new boot clock (:class:`~companion.mavlink.autopilot.BootWatch`). MAVLink 2 signing
(``signing_key_file``) is what makes a shared network safe.

What a peer can make the adapter do is bounded: every STATUSTEXT goes through the one limiter
(rate limit, repeats summarised); one poll reads for at most :data:`RECEIVE_BUDGET_S` (what is
left waits in the socket or is dropped by the kernel, never the output schedule); a repeated
autopilot heartbeat is recognised from its bytes without a full parse, and repeats beyond
:data:`HEARTBEAT_LOG_PER_S` a second are counted, not logged, so a heartbeat flood costs
little more than the reads.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.autopilot import (
    Acceptance,
    AutopilotTracker,
    BootVerdict,
    BootWatch,
)
from companion.mavlink.commands import CommandQueue
from companion.mavlink.config import MavlinkConfig, Output, load_signing_key
from companion.mavlink.events import EventKind, EventThrottle, MavlinkEvent
from companion.mavlink.geo import VehicleFrame
from companion.mavlink.link import Link, LinkKind, open_link
from companion.mavlink.liveness import LinkWatch
from companion.mavlink.messages import (
    NavSolution,
    build_heartbeat,
    build_request_message,
    build_set_gps_global_origin,
    build_statustext,
    origin_from_message,
)
from companion.mavlink.origin import (
    OriginAction,
    OriginHandshake,
    OriginPhase,
    OriginUpdate,
    same_origin,
)
from companion.mavlink.packer import Packed, frame_v2
from companion.mavlink.peer import PeerGuard, Verdict, address
from companion.mavlink.schedule import OutputContext, OutputScheduler
from companion.mavlink.status import MavlinkStatus
from companion.mavlink.statustext import StatusTextLimiter
from companion.mavlink.tlog import TlogWriter
from companion.mavlink.wire import (
    UNSIGNED_ACCEPTED,
    drop_partial_packet,
    new_mavlink,
    signing_timestamp,
)
from drivers.geodesy import GeoPoint, LocalFrame

__all__ = [
    "HEARTBEAT_LOG_PER_S",
    "RECEIVE_BUDGET_S",
    "UNSIGNED_ACCEPTED",
    "EventKind",
    "MavlinkAdapter",
    "MavlinkEvent",
    "MavlinkStatus",
    "signing_timestamp",
]

#: Datagrams / chunks read without waiting after the first one in a poll ...
_MAX_DRAIN = 4096
#: ... and for at most this long (s, process time spent reading and handling).
RECEIVE_BUDGET_S = 0.01
#: Repeated autopilot heartbeats (the cheap path) written to the tlog, at most, per second.
HEARTBEAT_LOG_PER_S = 5.0


class _Sink:
    """The file object pymavlink's ``MAVLink.send`` writes packed packets to."""

    def __init__(self, link: Link) -> None:
        self.link = link
        self.last_buf = b""
        self.last_ok = False

    def write(self, buf: bytes | bytearray) -> None:
        self.last_buf = bytes(buf)
        self.last_ok = self.link.write(self.last_buf)


class MavlinkAdapter:
    """See the module doc.

    ``origin``: the bridge's local origin (a GeoPoint, or the service's LocalFrame to share it),
    or None until :meth:`set_local_origin`. ``clock``: host monotonic seconds (the same clock as
    :attr:`NavSolution.t_valid_s`); ``wall_clock``: Unix seconds (message and tlog times).
    ``tlog_dir``: where to write the .tlog (None: no log). ``link``: an already opened link
    (default: opened from ``config.connection``). ``struct_packer``: frame GPS_INPUT and
    VISION_POSITION_ESTIMATE with :mod:`companion.mavlink.packer` (False: through pymavlink's
    message objects, the reference it is tested and profiled against; signing always is).

    Raises ConfigError for a bad connection string or signing key file (or a pymavlink whose
    parser is not the one :mod:`companion.mavlink.wire` resets), TransportError when the tlog
    directory cannot be created.
    """

    def __init__(
        self,
        config: MavlinkConfig,
        origin: GeoPoint | LocalFrame | None,
        clock: Callable[[], float] = time.monotonic,
        tlog_dir: str | Path | None = None,
        *,
        wall_clock: Callable[[], float] = time.time,
        link: Link | None = None,
        struct_packer: bool = True,
    ) -> None:
        self._cfg = config
        self._clock = clock
        self._wall = wall_clock
        signing_key = load_signing_key(config.signing_key_file) if config.signing_key_file else None
        self._tlog = (
            TlogWriter(tlog_dir, max_bytes=config.tlog_max_bytes, wall_clock=wall_clock)
            if tlog_dir is not None
            else None
        )
        self._link = link if link is not None else open_link(config.connection)
        self._sink = _Sink(self._link)
        self._datagrams = self._link.endpoint.kind in (LinkKind.UDP_IN, LinkKind.UDP_OUT)
        self._signing = signing_key is not None
        # GPS_INPUT / VISION_POSITION_ESTIMATE framed by companion.mavlink.packer (byte-equal
        # to pymavlink, without its message objects); signed packets always go through pymavlink
        self._struct_pack = struct_packer and not self._signing
        self._mav = new_mavlink(
            self._sink,
            config.system_id,
            config.component_id,
            signing_key=signing_key,
            signing_link_id=config.signing_link_id,
            accept_unsigned=config.signing_accept_unsigned,
            wall_clock=wall_clock,
        )
        frame: LocalFrame | None
        if isinstance(origin, LocalFrame):
            frame = origin
        else:
            frame = None if origin is None else LocalFrame(origin)
        self._frame = frame
        self._vframe: VehicleFrame | None = None
        self._handshake = OriginHandshake(
            frame.origin if frame is not None else None,
            timeout_s=config.origin_timeout_s,
            retries=config.origin_retries,
            may_set=config.set_origin and Output.VISION_POSITION_ESTIMATE in config.outputs,
            tolerance_m=config.origin_tolerance_m,
            max_jump_m=config.origin_max_jump_m,
            trust_changes=self._signing,  # signed: a change is the autopilot's own
        )
        self._boot = BootWatch()
        self._texts = StatusTextLimiter(
            rate_hz=config.statustext_rate_hz,
            burst=config.statustext_burst,
            repeat_s=config.statustext_repeat_s,
            cost=lambda text: len(build_statustext(6, text, 1)),
        )
        self._origin_phase = self._handshake.phase
        self._tracker = AutopilotTracker(
            water_density_kg_m3=config.water_density_kg_m3,
            surface_pressure_hpa=config.surface_pressure_hpa,
        )
        endpoint = self._link.endpoint
        self._schedule = OutputScheduler(
            config,
            wall_clock=wall_clock,
            baud=endpoint.baudrate if endpoint.kind is LinkKind.SERIAL else None,
        )
        self._watch = LinkWatch(
            config.heartbeat_timeout_s, config.heartbeat_rate_hz, HEARTBEAT_LOG_PER_S
        )
        self._guard = PeerGuard(
            (config.system_id, config.component_id),
            (config.autopilot_system_id, config.autopilot_component_id),
            datagrams=self._datagrams,
            signing=self._signing,
        )
        self._commands = CommandQueue(
            retries=config.command_retries,
            timeout_s=config.command_timeout_s,
            system_id=config.system_id,
        )
        self._throttle = EventThrottle(config.statustext_repeat_s)
        self._events: list[MavlinkEvent] = []
        self._reset_counter = 0
        self._acceptance = Acceptance.UNKNOWN
        self._statustext_id = 0
        self._sent: Counter[str] = Counter()
        self._received: Counter[str] = Counter()
        self._budget_hits = 0
        self._send_failures = 0
        self._closed = False

    # ------------------------------------------------------------------ public API

    @property
    def link(self) -> Link:
        """The transport (for its address in tests and diagnostics)."""
        return self._link

    def poll(self, timeout_s: float) -> list[MavlinkEvent]:
        """Read (waiting at most ``timeout_s``), handle, run timers, send what is due.

        Returns the events since the last poll (including those raised by submit/announce).
        """
        if self._closed:
            return []
        data = self._link.read(max(0.0, timeout_s))
        if data:
            stop = time.perf_counter() + RECEIVE_BUDGET_S
            self._receive(data)
            for _ in range(_MAX_DRAIN):
                if time.perf_counter() >= stop:
                    self._budget_hits += 1  # the rest waits: the output schedule comes first
                    break
                more = self._link.read(0.0)
                if not more:
                    break
                self._receive(more)
        now = self._clock()
        self._tick(now)
        self._send_due(now)
        if self._tlog is not None:
            self._tlog.flush()
        events, self._events = self._events, []
        return events

    #: Packets written so far (cheap to read every tick, unlike :meth:`status`).
    sent_total: int = 0

    def submit(self, solution: NavSolution) -> None:
        """Hand over the newest solution; sends what is due now.

        A solution not newer than the last one (same or earlier ``t_valid_s``) is ignored and
        counted (``skipped["submit:not_newer"]``). ``solution.reset`` bumps reset_counter.
        Raises TypeError for anything but a NavSolution.
        """
        if not isinstance(solution, NavSolution):
            raise TypeError(f"submit() takes a NavSolution, got {type(solution).__name__}")
        if self._closed:
            return
        if not self._schedule.submit(solution):
            return
        if solution.reset:
            self._reset_counter += 1
        self._send_due(self._clock(), submitted=True)

    def announce(self, severity: int, text: str, key: str | None = None) -> None:
        """Send a STATUSTEXT (severity 0..7, MAV_SEVERITY_*) to the vehicle, through the one
        rate limit (``statustext_rate_hz`` / ``statustext_burst``): repeats of the same text
        (or ``key``) within ``statustext_repeat_s`` are counted and go out later as one
        "text (xN)" (:mod:`companion.mavlink.statustext`).

        Text over 50 bytes goes out in chunks (MAVLink 2 ``id``/``chunk_seq``). Raises
        ValueError for a bad severity.
        """
        build_statustext(int(severity), "", 0)  # ValueError now, not when it is due
        for a in self._texts.offer(self._clock(), int(severity), str(text), key):
            self._send_statustext(a.severity, a.text)

    def _send_statustext(self, severity: int, text: str) -> None:
        self._statustext_id = self._statustext_id % 65535 + 1
        for msg in build_statustext(severity, text, self._statustext_id):
            self._send(msg)

    def set_local_origin(self, origin: GeoPoint | LocalFrame) -> None:
        """Set or change the bridge's local origin. A change is a deliberate jump of every
        position we send: reset_counter is incremented."""
        frame = origin if isinstance(origin, LocalFrame) else LocalFrame(origin)
        old = self._frame
        if old is not None and same_origin(old.origin, frame.origin, 0.0):
            return
        self._frame = frame
        self._handshake.set_local_origin(frame.origin)
        self._rebuild_vehicle_frame()
        if old is not None:
            self._reset_counter += 1

    def status(self) -> MavlinkStatus:
        """A frozen snapshot of everything the adapter knows."""
        now = self._clock()
        sched = self._schedule
        guard = self._guard
        latest = sched.latest
        last_text = self._tracker.state().statustexts
        latency, min_latency, max_latency = sched.latency_s
        return MavlinkStatus(
            connection=str(self._link.endpoint),
            local_address=str(self._link.local_address),
            link_open=self._link.is_open,
            link_up=self._watch.up,
            link_errors=self._link.errors,
            link_opens=self._link.opens,
            system_id=self._cfg.system_id,
            component_id=self._cfg.component_id,
            autopilot_system_id=self._cfg.autopilot_system_id,
            autopilot_component_id=self._cfg.autopilot_component_id,
            heartbeat_age_s=self._watch.age_s(now),
            origin=self._handshake.status(),
            position_accepted=self._acceptance,
            ekf_flags=self._tracker.state().ekf_flags,
            outputs=self._cfg.outputs,
            sent=MappingProxyType(dict(self._sent)),
            received=MappingProxyType(dict(self._received)),
            skipped=MappingProxyType(dict(sched.skipped)),
            message_intervals=MappingProxyType(dict(self._commands.results)),
            ignored_foreign=guard.ignored_foreign,
            autopilot_address=None if guard.pinned is None else address(guard.pinned),
            impostors=MappingProxyType(dict(guard.impostors)),
            origin_rejected=self._handshake.rejected,
            origin_refused=self._handshake.refused,
            reboot_claims_ignored=self._boot.ignored,
            heartbeats_coalesced=self._watch.coalesced,
            receive_budget_hits=self._budget_hits,
            statustext=self._texts.stats(),
            own_echoes=guard.own_echoes,
            bad_data=guard.bad_data,
            signature_rejected=guard.signature_rejected,
            send_failures=self._send_failures,
            stale=sched.stale,
            solution_age_s=None if latest is None else now - latest.t_valid_s,
            reset_counter=self._reset_counter,
            latency_s=latency,
            min_latency_s=min_latency,
            max_latency_s=max_latency,
            latency=MappingProxyType(sched.latency_stats()),
            recommended_params=MappingProxyType(sched.recommended_params()),
            last_statustext=last_text[-1] if last_text else None,
            autopilot=self._tracker.state(),
            signing=self._signing,
            tlog_path=str(self._tlog.path) if self._tlog and self._tlog.path else None,
            tlog_dropped=0 if self._tlog is None else self._tlog.dropped,
            tlog_error=None if self._tlog is None else self._tlog.error,
        )

    def close(self) -> None:
        """Close the link and the tlog. Further calls do nothing."""
        if self._closed:
            return
        self._closed = True
        self._link.close()
        if self._tlog is not None:
            self._tlog.close()

    def __enter__(self) -> MavlinkAdapter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sending

    def _send(self, msg: Any) -> bool:
        if isinstance(msg, Packed):
            if self._struct_pack:
                return self._send_packed(msg)
            msg = msg.to_message()
        if self._signing:
            s = self._mav.signing
            s.timestamp = max(s.timestamp, signing_timestamp(self._wall()))
        self._mav.send(msg)
        if not self._sink.last_ok:
            self._send_failures += 1
            return False
        self._sent[msg.get_type()] += 1
        self.sent_total += 1
        if self._tlog is not None:
            self._tlog.write(self._sink.last_buf, self._wall())
        return True

    def _send_packed(self, msg: Packed) -> bool:
        """:meth:`_send` without pymavlink's message objects: the same packet, the same
        sequence number and counters on the shared ``MAVLink`` object (unsigned only)."""
        mav = self._mav
        buf = frame_v2(msg, mav.seq, mav.srcSystem, mav.srcComponent)
        sink = self._sink
        sink.write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        if not sink.last_ok:
            self._send_failures += 1
            return False
        self._sent[msg.layout.name] += 1
        self.sent_total += 1
        if self._tlog is not None:
            self._tlog.write(sink.last_buf, self._wall())
        return True

    def _emit(
        self, kind: EventKind, now: float, text: str = "", severity: int | None = None
    ) -> None:
        self._events.append(MavlinkEvent(kind, now, text, severity))

    def _emit_throttled(
        self, kind: EventKind, now: float, text: str, severity: int | None = None
    ) -> None:
        event = self._throttle.offer(kind, now, text, severity)
        if event is not None:
            self._events.append(event)

    def _send_due(self, now: float, submitted: bool = False) -> None:
        sched = self._schedule
        if sched.latest is None:
            return
        change = sched.update(now)
        if change is not None:
            self._events.append(change)
        due = sched.due(now, submitted=submitted)
        if not due:
            return
        ap = self._tracker.state()
        ctx = OutputContext(
            link_up=self._watch.up,
            frame=self._frame,
            vehicle_frame=self._vframe,
            autopilot_depth_m=ap.depth_m,
            attitude=ap.attitude,
            reset_counter=self._reset_counter,
        )
        for out in due:
            composed = sched.compose(out, now, ctx)
            if isinstance(composed, str):
                sched.not_sent(out, composed)
            elif self._send(composed.message):
                sched.sent(composed, now, len(self._sink.last_buf))
            else:
                sched.not_sent(out, "send_failed")

    # ------------------------------------------------------------------ timers

    def _tick(self, now: float) -> None:
        watch = self._watch
        silent = watch.check(now)
        if silent is not None:
            self._lose_link(now, silent)
        if watch.heartbeat_due(now):
            self._send(build_heartbeat(self._schedule.heartbeat_state(now)))
        self._do_origin(now, self._handshake.tick(now))
        self._check_origin_phase(now)
        self._run_commands(now)
        for a in self._texts.due(now):
            self._send_statustext(a.severity, a.text)
        acceptance = self._tracker.acceptance(now, self._schedule.sending_positions(now))
        if acceptance is not self._acceptance:
            self._acceptance = acceptance
            if acceptance is Acceptance.YES:
                self._emit(EventKind.POSITION_ACCEPTED, now, "EKF uses a horizontal position")
            elif acceptance is Acceptance.NO:
                flags = self._tracker.state().ekf_flags
                self._emit(
                    EventKind.POSITION_NOT_ACCEPTED,
                    now,
                    f"EKF has no horizontal position (EKF_STATUS_REPORT flags 0x{flags or 0:04x})",
                )

    def _lose_link(self, now: float, silent_s: float) -> None:
        self._guard.link_lost()
        self._handshake.link_lost()
        self._boot.link_lost(now)
        self._vframe = None
        self._commands.clear()
        self._emit(EventKind.LINK_DOWN, now, f"no autopilot heartbeat for {silent_s:.1f} s")
        self._link.reconnect()  # TCP / serial: reopen; UDP: nothing to do

    def _link_came_up(self, now: float) -> None:
        self._emit(
            EventKind.LINK_UP,
            now,
            f"autopilot {self._cfg.autopilot_system_id}/{self._cfg.autopilot_component_id} "
            f"on {self._link.endpoint}",
        )
        self._do_origin(now, self._handshake.start(now))
        self._commands.request_intervals(
            (self._cfg.autopilot_system_id, self._cfg.autopilot_component_id),
            self._cfg.request_rates_hz,
        )

    def _run_commands(self, now: float) -> None:
        """Commands go out only while the autopilot's heartbeat is there."""
        if not self._watch.up:
            return
        for msg in self._commands.due(now):
            self._send(msg)

    def _do_origin(self, now: float, actions: list[OriginAction]) -> None:
        cfg = self._cfg
        for action in actions:
            if action is OriginAction.REQUEST:
                self._send(
                    build_request_message(
                        cfg.autopilot_system_id,
                        cfg.autopilot_component_id,
                        mav2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                    )
                )
            else:
                origin = self._handshake.local_origin
                assert origin is not None
                self._send(
                    build_set_gps_global_origin(cfg.autopilot_system_id, origin, self._wall())
                )
                self._emit(
                    EventKind.ORIGIN_SET_SENT,
                    now,
                    f"vehicle has no EKF origin: sent ours {origin.latitude_deg:.7f}, "
                    f"{origin.longitude_deg:.7f}, {origin.altitude_m:.3f} m",
                )

    def _check_origin_phase(self, now: float) -> None:
        phase = self._handshake.phase
        if phase is self._origin_phase:
            return
        self._origin_phase = phase
        if phase is OriginPhase.FAILED:
            self._emit(
                EventKind.ORIGIN_FAILED,
                now,
                "no GPS_GLOBAL_ORIGIN from the vehicle; VISION_POSITION_ESTIMATE waits for one",
            )

    def _rebuild_vehicle_frame(self) -> None:
        vehicle = self._handshake.vehicle_origin
        if vehicle is None or self._frame is None:
            self._vframe = None
        else:
            self._vframe = VehicleFrame(self._frame, vehicle)

    # ------------------------------------------------------------------ receiving

    def _repeated_heartbeat(self, data: bytes, source: Any) -> bool:
        """The cheap path (:meth:`PeerGuard.repeated_heartbeat`): the autopilot's last
        heartbeat again, handled here without pymavlink's parser; the first one, and any that
        differs, takes the full path."""
        if not self._guard.repeated_heartbeat(data, source):
            return False
        now = self._clock()
        self._received["HEARTBEAT"] += 1
        self._watch.heard(now)
        self._tracker.heartbeat_again(now)
        if self._watch.log_repeat(now, logging=self._tlog is not None):
            assert self._tlog is not None
            self._tlog.write(data, self._wall())
        return True

    def _receive(self, data: bytes) -> None:
        source = self._link.last_source
        if self._repeated_heartbeat(data, source):
            return
        msgs = self._mav.parse_buffer(data) or []
        guard = self._guard
        if self._datagrams and self._mav.buf_len() > 0:
            # A datagram ended inside a packet: drop the rest, so that the torn packet cannot
            # swallow the start of the next datagram (streams keep it: the rest may follow).
            guard.count_bad_data()
            drop_partial_packet(self._mav)
        now = self._clock()
        wall = self._wall()
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                guard.unreadable(str(getattr(m, "reason", "")))
                continue
            header = m.get_header()
            if not guard.signature_ok(
                bool(header.incompat_flags & mav2.MAVLINK_IFLAG_SIGNED), bool(m.get_signed())
            ):
                continue  # a bad signature let through only by signing_accept_unsigned
            if self._tlog is not None:
                self._tlog.write(m.get_msgbuf(), wall)
            self._received[kind] += 1
            admission = guard.admit(
                kind,
                (m.get_srcSystem(), m.get_srcComponent()),
                source,
                now,
                autopilot_type=m.autopilot if kind == "HEARTBEAT" else None,
            )
            verdict = admission.verdict
            if verdict is Verdict.PIN:
                self._link.pin_peer(source)
            elif verdict is Verdict.IMPOSTOR:
                if admission.report is not None:
                    self._emit(EventKind.AUTOPILOT_IMPOSTOR, now, admission.report, 2)
                    self.announce(2, f"companion: {admission.report}", key="impostor")
                continue
            elif verdict is not Verdict.ACCEPT:
                continue
            self._from_autopilot(m, kind, now)
            if kind == "HEARTBEAT":
                guard.remember_heartbeat(data, len(msgs), self._watch.up)

    def _from_autopilot(self, m: Any, kind: str, now: float) -> None:
        text = self._tracker.handle(m, now)
        boot_ms = getattr(m, "time_boot_ms", None)
        if isinstance(boot_ms, int):
            verdict = self._boot.observe(boot_ms, now)
            if verdict is BootVerdict.REBOOTED:
                self._vehicle_rebooted(
                    now, f"autopilot rebooted: a new boot clock ({boot_ms} ms) after the gap"
                )
            elif verdict is BootVerdict.IGNORED:
                self._reboot_claim_ignored(now, kind, boot_ms)
        if kind == "HEARTBEAT":
            if self._watch.heard(now):
                self._link_came_up(now)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self._on_origin(m, now)
        elif kind == "COMMAND_ACK":
            event = self._commands.on_ack(getattr(m, "target_system", 0), m.command, m.result, now)
            if event is not None:
                self._events.append(event)
                self._run_commands(now)
        elif kind == "STATUSTEXT" and text is not None:
            self._emit(EventKind.STATUSTEXT, now, text.text, text.severity)

    def _vehicle_rebooted(self, now: float, why: str) -> None:
        self._tracker.count_reboot()
        self._handshake.vehicle_rebooted()
        self._rebuild_vehicle_frame()
        self._emit(EventKind.AUTOPILOT_REBOOTED, now, why)
        if self._watch.up and self._handshake.phase in (OriginPhase.IDLE, OriginPhase.FAILED):
            self._do_origin(now, self._handshake.start(now))  # ask at once, back-off reset

    def _reboot_claim_ignored(self, now: float, kind: str, boot_ms: int) -> None:
        """time_boot_ms went back (or ahead) with no heartbeat gap: reported at the 1st,
        10th, 100th ... time."""
        n = self._boot.ignored
        if str(n).rstrip("0") != "1":
            return
        text = (
            f"{kind} time_boot_ms {boot_ms} is not the autopilot's boot clock and no heartbeat "
            f"gap came before it: not a reboot ({n} so far; another sender at its address?)"
        )
        self._emit(EventKind.REBOOT_CLAIM_IGNORED, now, text, 4)
        self.announce(4, f"companion: {text}", key="reboot_claim")

    def _on_origin(self, m: Any, now: float) -> None:
        try:
            origin = origin_from_message(m)
        except ValueError:
            self._guard.count_bad_data()
            return
        was = self._handshake.phase
        update = self._handshake.on_origin(now, origin)
        where = f"{origin.latitude_deg:.7f}, {origin.longitude_deg:.7f}, {origin.altitude_m:.3f} m"
        if update is OriginUpdate.REJECTED:
            text = (
                f"GPS_GLOBAL_ORIGIN {where} differs from the vehicle's origin of this boot; "
                "ignored (an origin changes only with a reboot)"
            )
            self._emit_throttled(EventKind.ORIGIN_REJECTED, now, text, 4)
            self.announce(4, f"companion: {text}", key="origin_rejected")
            return
        if update is OriginUpdate.REFUSED:
            jump = self._handshake.jump_m(origin) or 0.0
            text = (
                f"GPS_GLOBAL_ORIGIN {where} would move the vehicle by {jump:.0f} m "
                f"(origin_max_jump_m {self._cfg.origin_max_jump_m:g}); refused, "
                "VISION_POSITION_ESTIMATE waits for the vehicle's origin"
            )
            self._emit_throttled(EventKind.ORIGIN_REFUSED, now, text, 2)
            self.announce(2, f"companion: {text}", key="origin_refused")  # CRITICAL
            return
        if update is OriginUpdate.CHANGED and self._boot.after_gap:
            # After a heartbeat gap the vehicle's own origin reset: that is a reboot.
            self._boot.reboot_confirmed()
            self._tracker.count_reboot()
            self._handshake.vehicle_rebooted()
            self._emit(
                EventKind.AUTOPILOT_REBOOTED,
                now,
                "autopilot rebooted: its origin reset after the gap",
            )
        self._origin_phase = self._handshake.phase
        self._rebuild_vehicle_frame()
        st = self._handshake.status()
        changed = update is OriginUpdate.CHANGED
        if changed:
            self._reset_counter += 1
            self._emit(EventKind.ORIGIN_CHANGED, now, f"vehicle EKF origin changed to {where}")
        if was is not OriginPhase.ESTABLISHED or changed:
            self._emit(EventKind.ORIGIN_ESTABLISHED, now, f"{st.source} origin {where}")
            if st.mismatch:
                self._emit(
                    EventKind.ORIGIN_MISMATCH,
                    now,
                    f"vehicle origin differs from ours by {st.horizontal_offset_m:.2f} m "
                    f"horizontally, {st.vertical_offset_m:.2f} m vertically; "
                    "positions are sent relative to the vehicle's",
                )
