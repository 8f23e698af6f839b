"""The MAVLink adapter: navigation solutions in, MAVLink 2 to ArduSub out, autopilot state back.

One :class:`MavlinkAdapter` owns one link, one pymavlink ``MAVLink`` object (its own sequence
numbers and signing state; no mavutil, no module-level state), one origin handshake and one
tlog. It is driven from the service loop and never blocks longer than asked:

* :meth:`poll` reads what arrived (waiting at most ``timeout_s``), handles the autopilot's
  messages, runs timers (heartbeat, handshake, command retries, link-loss detection) and sends
  what is due;
* :meth:`submit` hands over the newest :class:`NavSolution` and sends what is due;
* :meth:`announce` sends a STATUSTEXT; :meth:`status` returns a frozen snapshot.

Sending rules (``docs/mavlink.md``): each output at most at its configured rate and never the
same solution twice as if it were new; nothing while the autopilot's heartbeat is missing or
the fix is invalid; VISION_POSITION_ESTIMATE only once the vehicle's origin is established; a
stale solution is either not sent (``stop``) or sent as a statement about *now* with a grown
uncertainty (``inflate``). The adapter never fabricates a fix.

Only the configured autopilot (system *and* component id) can change our state; other
senders are counted and ignored (their packets are still logged in the tlog). On UDP the
autopilot is also *pinned* to an address: the first one whose HEARTBEAT carries its ids. Any
other address claiming those ids is an impostor: its packets are ignored and counted
(``status().impostors``), an ``AUTOPILOT_IMPOSTOR`` event is raised and the vehicle told by
STATUSTEXT (once per address and minute). The pin is released only when the pinned autopilot
has been silent for ``heartbeat_timeout_s`` (it may come back from another port). Messages
with the autopilot's ids arriving before any heartbeat are ignored. A different
GPS_GLOBAL_ORIGIN is believed only after a heartbeat gap, and not when it would move positions
by more than ``origin_max_jump_m`` (:mod:`companion.mavlink.origin`); a reboot needs a gap and
a new boot clock (:class:`~companion.mavlink.autopilot.BootWatch`). MAVLink 2 signing
(``signing_key_file``) is what makes a shared network safe: pinning only keeps a second sender
out while the real autopilot talks.

What a peer can make the adapter do is bounded: every STATUSTEXT goes through one
:class:`~companion.mavlink.statustext.StatusTextLimiter` (rate limit, repeats summarised);
one poll reads for at most :data:`RECEIVE_BUDGET_S` (what is left waits in the socket or is
dropped by the kernel, never the output schedule); on datagram links a HEARTBEAT identical to
the autopilot's last one is recognised from its bytes without a full parse, and repeats
beyond :data:`HEARTBEAT_LOG_PER_S` a second are counted, not logged, so a heartbeat flood
costs little more than the reads.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.autopilot import (
    Acceptance,
    AutopilotState,
    AutopilotTracker,
    BootVerdict,
    BootWatch,
    StatusText,
)
from companion.mavlink.config import (
    MavlinkConfig,
    Output,
    StalePolicy,
    load_signing_key,
    message_id,
)
from companion.mavlink.geo import VehicleFrame
from companion.mavlink.gpstime import gps_week_time
from companion.mavlink.latency import LatencyStats, LatencyTracker
from companion.mavlink.link import Link, LinkKind, open_link
from companion.mavlink.messages import (
    GpsQualityMap,
    NavSolution,
    build_gps_input,
    build_heartbeat,
    build_request_message,
    build_set_gps_global_origin,
    build_set_message_interval,
    build_statustext,
    build_vision_position_estimate,
    build_vision_speed_estimate,
    inflate,
    origin_from_message,
)
from companion.mavlink.origin import (
    OriginAction,
    OriginHandshake,
    OriginPhase,
    OriginStatus,
    OriginUpdate,
    same_origin,
)
from companion.mavlink.statustext import StatusTextLimiter, StatusTextStats
from companion.mavlink.tlog import TlogWriter
from drivers.geodesy import GeoPoint, LocalFrame

#: Datagrams / chunks read without waiting after the first one in a poll ...
_MAX_DRAIN = 4096
#: ... and for at most this long (s, process time spent reading and handling).
RECEIVE_BUDGET_S = 0.01
#: Repeated autopilot heartbeats (the cheap path) written to the tlog, at most, per second.
HEARTBEAT_LOG_PER_S = 5.0
#: Distinct impostor addresses counted one by one; more are counted under "other".
_MAX_IMPOSTOR_ADDRESSES = 64
#: Impostor events (and STATUSTEXT offers) at most this often in all, new addresses included.
_IMPOSTOR_REPORT_ANY_S = 5.0
#: A MAVLink 2 HEARTBEAT datagram, unsigned: 10 header + 9 payload + 2 CRC bytes.
_HB_LEN = 21
_HB_CRC_EXTRA = bytes([mav2.MAVLink_heartbeat_message.crc_extra])
#: A solution handed over by :meth:`MavlinkAdapter.submit` is sent up to this fraction of a
#: period early ...
_EARLY_FRACTION = 0.2
#: ... or up to one solution interval early, at most this fraction of a period: a fresh
#: solution goes out when it arrives if the output falls due before the next one is expected.
#: From :meth:`MavlinkAdapter.poll` an output goes out only once it is due (an estimator slower
#: than the output rate, a stale re-send): the newest solution then, never an older one early.
#: So the latency is the solution's own age, not that plus a wait for the next poll.
_EARLY_MAX_FRACTION = 0.5
#: An ATTITUDE older than this (s) is not used as the fallback yaw.
_ATTITUDE_MAX_AGE_S = 1.0
#: Unix time of the MAVLink signing epoch (2015-01-01), and its tick (10 us).
_SIGNING_EPOCH_UNIX_S = 1420070400
_POSITION_OUTPUTS = (Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE)
#: "We are sending positions" means: one went out within this many seconds.
_SENDING_WINDOW_S = 2.0
#: An impostor address is reported (event, STATUSTEXT) at most this often.
_IMPOSTOR_REPORT_S = 60.0
#: What ``signing_accept_unsigned`` lets through unsigned: exactly ArduPilot's own list
#: (GCS_Signing.cpp, accept_unsigned_callback): RADIO_STATUS and RADIO, which SiK telemetry
#: radios inject and cannot sign. The adapter uses neither; every other message must be signed.
UNSIGNED_ACCEPTED = frozenset({mav2.MAVLINK_MSG_ID_RADIO_STATUS, mav2.MAVLINK_MSG_ID_RADIO})


class EventKind(enum.Enum):
    """What :meth:`MavlinkAdapter.poll` reports."""

    LINK_UP = "link_up"
    LINK_DOWN = "link_down"
    AUTOPILOT_REBOOTED = "autopilot_rebooted"
    ORIGIN_SET_SENT = "origin_set_sent"
    ORIGIN_ESTABLISHED = "origin_established"
    ORIGIN_MISMATCH = "origin_mismatch"
    ORIGIN_CHANGED = "origin_changed"
    ORIGIN_FAILED = "origin_failed"
    STATUSTEXT = "statustext"
    POSITION_ACCEPTED = "position_accepted"
    POSITION_NOT_ACCEPTED = "position_not_accepted"
    STALE = "stale"
    FRESH = "fresh"
    COMMAND_RESULT = "command_result"
    AUTOPILOT_IMPOSTOR = "autopilot_impostor"
    ORIGIN_REJECTED = "origin_rejected"
    ORIGIN_REFUSED = "origin_refused"
    REBOOT_CLAIM_IGNORED = "reboot_claim_ignored"


@dataclass(frozen=True, slots=True)
class MavlinkEvent:
    """One thing that happened, at ``t_s`` (adapter clock); ``severity`` for STATUSTEXT."""

    kind: EventKind
    t_s: float
    text: str = ""
    severity: int | None = None


@dataclass(frozen=True)
class MavlinkStatus:
    """A frozen snapshot of the adapter (see ``docs/mavlink.md``).

    ``link_up``: the autopilot's heartbeat arrived within ``heartbeat_timeout_s``.
    ``sent``/``received``: packets per message name. ``skipped``: ``"<output>:<reason>"`` ->
    number of solutions not sent for that reason (``stale``, ``fix_invalid``, ``link_down``,
    ``no_vehicle_origin``, ``no_depth``, ...; each solution counted once per reason).
    ``latency_s`` (last, min, max): age of a fresh solution when it was sent, any output;
    ``latency``: per output, min / median / p95 / max over the recent sends
    (:class:`~companion.mavlink.latency.LatencyStats`); ``recommended_params``: the ArduPilot
    delay parameters that follow (``VISO_DELAY_MS``, ``GPS1_DELAY_MS``: the minimum latency,
    see :mod:`companion.mavlink.latency`).
    ``origin_refused``: new origins beyond ``origin_max_jump_m``; ``reboot_claims_ignored``:
    boot clocks that went back (or ahead) with no heartbeat gap; ``heartbeats_coalesced``:
    repeated heartbeats handled on the cheap path and not written to the tlog;
    ``receive_budget_hits``: polls that stopped reading at :data:`RECEIVE_BUDGET_S`;
    ``statustext``: the STATUSTEXT limit's counters.
    """

    connection: str
    local_address: str
    link_open: bool
    link_up: bool
    link_errors: int
    link_opens: int
    system_id: int
    component_id: int
    autopilot_system_id: int
    autopilot_component_id: int
    heartbeat_age_s: float | None
    origin: OriginStatus
    position_accepted: Acceptance
    ekf_flags: int | None
    outputs: tuple[Output, ...]
    sent: Mapping[str, int]
    received: Mapping[str, int]
    skipped: Mapping[str, int]
    message_intervals: Mapping[str, str]
    ignored_foreign: int
    autopilot_address: str | None
    impostors: Mapping[str, int]
    origin_rejected: int
    origin_refused: int
    reboot_claims_ignored: int
    heartbeats_coalesced: int
    receive_budget_hits: int
    statustext: StatusTextStats
    own_echoes: int
    bad_data: int
    signature_rejected: int
    send_failures: int
    stale: bool
    solution_age_s: float | None
    reset_counter: int
    latency_s: float | None
    min_latency_s: float | None
    max_latency_s: float | None
    latency: Mapping[str, LatencyStats]
    recommended_params: Mapping[str, int]
    last_statustext: StatusText | None
    autopilot: AutopilotState
    signing: bool
    tlog_path: str | None
    tlog_dropped: int
    tlog_error: str | None


class _Sink:
    """The file object pymavlink's ``MAVLink.send`` writes packed packets to."""

    def __init__(self, link: Link) -> None:
        self.link = link
        self.last_buf = b""
        self.last_ok = False

    def write(self, buf: bytes | bytearray) -> None:
        self.last_buf = bytes(buf)
        self.last_ok = self.link.write(self.last_buf)


@dataclass
class _Command:
    name: str
    command: int
    build: Callable[[int], Any]  # confirmation -> message
    tries: int = 0
    deadline: float = 0.0


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp: 10-microsecond ticks since 2015-01-01 00:00:00 UTC."""
    return max(0, int((unix_s - _SIGNING_EPOCH_UNIX_S) * 100_000))


class MavlinkAdapter:
    """See the module doc.

    ``origin``: the bridge's local origin (a GeoPoint, or the service's LocalFrame to share it),
    or None until :meth:`set_local_origin`. ``clock``: host monotonic seconds (the same clock as
    :attr:`NavSolution.t_valid_s`); ``wall_clock``: Unix seconds (message and tlog times).
    ``tlog_dir``: where to write the .tlog (None: no log). ``link``: an already opened link
    (default: opened from ``config.connection``).

    Raises ConfigError for a bad connection string or signing key file, TransportError when the
    tlog directory cannot be created.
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
        self._mav = mav2.MAVLink(
            self._sink, srcSystem=config.system_id, srcComponent=config.component_id
        )
        self._mav.robust_parsing = True
        self._signing = signing_key is not None
        if signing_key is not None:
            s = self._mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = config.signing_link_id
            s.timestamp = signing_timestamp(wall_clock())
            if config.signing_accept_unsigned:
                s.allow_unsigned_callback = _accept_unsigned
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
        self._quality = GpsQualityMap(
            accuracy_ok_m=config.gps_accuracy_ok_m,
            hdop_uere_m=config.gps_hdop_uere_m,
            satellites_ok=config.gps_satellites_ok,
            satellites_poor=config.gps_satellites_poor,
        )
        self._events: list[MavlinkEvent] = []
        self._latest: NavSolution | None = None
        self._intervals_s: deque[float] = deque(maxlen=16)
        self._next_due: dict[Output, float | None] = dict.fromkeys(config.outputs)
        self._last_sent_t: dict[Output, float | None] = dict.fromkeys(config.outputs)
        self._last_skip: dict[Output, tuple[float, str]] = {}
        self._next_heartbeat: float | None = None
        self._last_hb: float | None = None
        self._link_up = False
        self._stale = False
        self._reset_counter = 0
        self._last_position_sent: float | None = None
        self._acceptance = Acceptance.UNKNOWN
        self._latency: float | None = None
        self._min_latency: float | None = None
        self._max_latency: float | None = None
        baud = self._link.endpoint.baudrate if self._link.endpoint.kind is LinkKind.SERIAL else None
        self._latencies = {out: LatencyTracker(baud) for out in config.outputs}
        self._statustext_id = 0
        self._commands: deque[_Command] = deque()
        self._inflight: _Command | None = None
        self._intervals: dict[str, str] = {}
        self._sent: Counter[str] = Counter()
        self._received: Counter[str] = Counter()
        self._skipped: Counter[str] = Counter()
        self._ignored_foreign = 0
        self._pin: Any = None  # the autopilot's address (UDP), once it heartbeats
        self._impostors: Counter[str] = Counter()
        self._impostor_told: dict[str, float] = {}
        self._impostor_any_at: float | None = None
        self._throttled: dict[EventKind, tuple[float | None, int]] = {}
        self._hb_bytes: bytes | None = None  # payload of the last fully parsed heartbeat
        self._hb_logged_at: float | None = None
        self._hb_coalesced = 0
        self._budget_hits = 0
        self._own_echoes = 0
        self._bad_data = 0
        self._sig_rejected = 0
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
        if self._latest is not None and solution.t_valid_s <= self._latest.t_valid_s:
            self._skipped["submit:not_newer"] += 1
            return
        if self._latest is not None:
            self._intervals_s.append(solution.t_valid_s - self._latest.t_valid_s)
        self._latest = solution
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
        latest = self._latest
        last_text = self._tracker.state().statustexts
        return MavlinkStatus(
            connection=str(self._link.endpoint),
            local_address=str(self._link.local_address),
            link_open=self._link.is_open,
            link_up=self._link_up,
            link_errors=self._link.errors,
            link_opens=self._link.opens,
            system_id=self._cfg.system_id,
            component_id=self._cfg.component_id,
            autopilot_system_id=self._cfg.autopilot_system_id,
            autopilot_component_id=self._cfg.autopilot_component_id,
            heartbeat_age_s=None if self._last_hb is None else now - self._last_hb,
            origin=self._handshake.status(),
            position_accepted=self._acceptance,
            ekf_flags=self._tracker.state().ekf_flags,
            outputs=self._cfg.outputs,
            sent=MappingProxyType(dict(self._sent)),
            received=MappingProxyType(dict(self._received)),
            skipped=MappingProxyType(dict(self._skipped)),
            message_intervals=MappingProxyType(dict(self._intervals)),
            ignored_foreign=self._ignored_foreign,
            autopilot_address=None if self._pin is None else _address(self._pin),
            impostors=MappingProxyType(dict(self._impostors)),
            origin_rejected=self._handshake.rejected,
            origin_refused=self._handshake.refused,
            reboot_claims_ignored=self._boot.ignored,
            heartbeats_coalesced=self._hb_coalesced,
            receive_budget_hits=self._budget_hits,
            statustext=self._texts.stats(),
            own_echoes=self._own_echoes,
            bad_data=self._bad_data,
            signature_rejected=self._sig_rejected,
            send_failures=self._send_failures,
            stale=self._stale,
            solution_age_s=None if latest is None else now - latest.t_valid_s,
            reset_counter=self._reset_counter,
            latency_s=self._latency,
            min_latency_s=self._min_latency,
            max_latency_s=self._max_latency,
            latency=MappingProxyType(self._latency_stats()),
            recommended_params=MappingProxyType(self._recommended_params()),
            last_statustext=last_text[-1] if last_text else None,
            autopilot=self._tracker.state(),
            signing=self._signing,
            tlog_path=str(self._tlog.path) if self._tlog and self._tlog.path else None,
            tlog_dropped=0 if self._tlog is None else self._tlog.dropped,
            tlog_error=None if self._tlog is None else self._tlog.error,
        )

    def _latency_stats(self) -> dict[str, LatencyStats]:
        out: dict[str, LatencyStats] = {}
        for o, tracker in self._latencies.items():
            st = tracker.stats()
            if st is not None:
                out[o.value] = st
        return out

    def _recommended_params(self) -> dict[str, int]:
        """ArduPilot's delay parameters from the minimum latency of the outputs they apply to
        (VISO_DELAY_MS: VISION_POSITION_ESTIMATE, else VISION_SPEED_ESTIMATE)."""
        stats = self._latency_stats()
        out: dict[str, int] = {}
        for param, outputs in (
            ("VISO_DELAY_MS", (Output.VISION_POSITION_ESTIMATE, Output.VISION_SPEED_ESTIMATE)),
            ("GPS1_DELAY_MS", (Output.GPS_INPUT,)),
        ):
            for o in outputs:
                if o.value in stats:
                    out[param] = stats[o.value].recommended_delay_ms
                    break
        return out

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

    def _emit(
        self, kind: EventKind, now: float, text: str = "", severity: int | None = None
    ) -> None:
        self._events.append(MavlinkEvent(kind, now, text, severity))

    def _emit_throttled(
        self, kind: EventKind, now: float, text: str, severity: int | None = None
    ) -> None:
        """An event a peer can repeat at will (a refused origin per packet): at most one per
        ``statustext_repeat_s`` per kind, the next one saying how many were not reported."""
        last, quiet = self._throttled.get(kind, (None, 0))
        if last is not None and now - last < self._cfg.statustext_repeat_s:
            self._throttled[kind] = (last, quiet + 1)
            return
        self._throttled[kind] = (now, 0)
        more = f" ({quiet} more since the last report)" if quiet else ""
        self._emit(kind, now, text + more, severity)

    def _send_due(self, now: float, submitted: bool = False) -> None:
        sol = self._latest
        if sol is None:
            return
        age = now - sol.t_valid_s
        stale = age > self._cfg.stale_after_s
        if stale != self._stale:
            self._stale = stale
            self._emit(
                EventKind.STALE if stale else EventKind.FRESH,
                now,
                f"solution age {age:.2f} s (stale after {self._cfg.stale_after_s:g} s, "
                f"policy {self._cfg.stale_policy.value})",
            )
        interval = (
            sorted(self._intervals_s)[len(self._intervals_s) // 2] if self._intervals_s else 0.0
        )
        for out in self._cfg.outputs:
            period = self._cfg.period_s(out)
            due = self._next_due[out]
            early = (
                min(_EARLY_MAX_FRACTION * period, max(_EARLY_FRACTION * period, interval))
                if submitted
                else 0.0
            )
            if due is not None and now < due - early:
                continue
            reason = self._try_send(out, sol, now, age, stale)
            if reason is None:
                base = now if due is None else due
                self._next_due[out] = max(base + period, now + 0.5 * period)
                if out in _POSITION_OUTPUTS:
                    self._last_position_sent = now
            elif reason != "not_new" and self._last_skip.get(out) != (sol.t_valid_s, reason):
                # counted once per solution and reason, not once per loop tick
                self._last_skip[out] = (sol.t_valid_s, reason)
                self._skipped[f"{out.value}:{reason}"] += 1

    def _try_send(
        self, out: Output, sol: NavSolution, now: float, age: float, stale: bool
    ) -> str | None:
        """Send ``out`` for ``sol`` if allowed; None when sent, else the reason it was not."""
        if not sol.fix_valid:
            return "fix_invalid"
        if not self._link_up:
            return "link_down"
        if stale:
            if self._cfg.stale_policy is StalePolicy.STOP or out is Output.VISION_SPEED_ESTIMATE:
                return "stale"
            s = inflate(sol, age, self._cfg.stale_growth_mps)
            if s.horizontal_sigma_m > self._cfg.stale_max_sigma_m:
                return "stale_too_uncertain"
            unix_valid = self._wall()  # an inflated solution is a statement about now
        else:
            if self._last_sent_t[out] == sol.t_valid_s:
                return "not_new"
            s = sol
            unix_valid = self._wall() - max(0.0, age)
        if self._frame is None and out is not Output.VISION_SPEED_ESTIMATE:
            return "no_local_origin"
        try:
            if out is Output.GPS_INPUT:
                assert self._frame is not None
                week, week_ms = gps_week_time(unix_valid)
                msg: Any = build_gps_input(
                    s,
                    self._frame,
                    unix_valid_s=unix_valid,
                    gps_week=week,
                    gps_week_ms=week_ms,
                    quality=self._quality,
                    gps_id=self._cfg.gps_id,
                    send_yaw=self._cfg.gps_send_yaw,
                )
            elif out is Output.VISION_POSITION_ESTIMATE:
                if self._vframe is None:
                    return "no_vehicle_origin"
                if s.down_m is None:
                    filled = self._with_autopilot_depth(s)
                    if filled is None:
                        return "no_depth"
                    s = filled
                msg = build_vision_position_estimate(
                    s,
                    self._vframe,
                    unix_valid_s=unix_valid,
                    reset_counter=self._reset_counter,
                    attitude_rad=self._fallback_attitude(now),
                    attitude_yaw_variance_rad2=self._cfg.attitude_yaw_variance_rad2,
                    rule=self._cfg.vision_pos_err_rule,
                )
            else:  # velocity is the same in every NED frame: no origin needed
                if s.velocity_ned_mps is None:
                    return "no_velocity"
                msg = build_vision_speed_estimate(
                    s, unix_valid_s=unix_valid, reset_counter=self._reset_counter
                )
        except ValueError:
            return "unconvertible"
        if not self._send(msg):
            return "send_failed"
        if not stale:
            self._last_sent_t[out] = sol.t_valid_s
            self._latency = max(0.0, age)
            self._max_latency = max(self._max_latency or 0.0, self._latency)
            self._min_latency = min(
                self._latency if self._min_latency is None else self._min_latency, self._latency
            )
            self._latencies[out].add(self._latency, len(self._sink.last_buf))
        return None

    def _with_autopilot_depth(self, s: NavSolution) -> NavSolution | None:
        """``s`` with the autopilot's own depth as down_m (our origin's altitude taken as the
        water surface), or None when the autopilot has not told us its depth."""
        depth = self._tracker.state().depth_m
        if depth is None or self._frame is None:
            return None
        c = s.covariance_ned_m2
        var = self._cfg.autopilot_depth_variance_m2
        cov = ((c[0][0], c[0][1], 0.0), (c[1][0], c[1][1], 0.0), (0.0, 0.0, var))
        return dataclasses.replace(
            s, down_m=depth + self._frame.origin.altitude_m, covariance_ned_m2=cov
        )

    def _fallback_attitude(self, now: float) -> tuple[float, float, float] | None:
        att = self._tracker.state().attitude
        if att is None or now - att.t_s > _ATTITUDE_MAX_AGE_S:
            return None
        return att.roll_rad, att.pitch_rad, att.yaw_rad

    def _sending_positions(self, now: float) -> bool:
        last = self._last_position_sent
        return last is not None and now - last < _SENDING_WINDOW_S

    def _heartbeat_status(self, now: float) -> int:
        if self._latest is not None and (self._stale or not self._latest.fix_valid):
            return int(mav2.MAV_STATE_CRITICAL)
        if self._sending_positions(now):
            return int(mav2.MAV_STATE_ACTIVE)
        return int(mav2.MAV_STATE_STANDBY)

    # ------------------------------------------------------------------ timers

    def _tick(self, now: float) -> None:
        cfg = self._cfg
        if self._link_up and self._last_hb is not None:
            silent = now - self._last_hb
            if silent > cfg.heartbeat_timeout_s:
                self._lose_link(now, silent)
        period = 1.0 / cfg.heartbeat_rate_hz
        if self._next_heartbeat is None or now >= self._next_heartbeat:
            self._send(build_heartbeat(self._heartbeat_status(now)))
            base = now if self._next_heartbeat is None else self._next_heartbeat
            self._next_heartbeat = max(base + period, now + 0.5 * period)
        self._do_origin(now, self._handshake.tick(now))
        self._check_origin_phase(now)
        self._run_commands(now)
        for a in self._texts.due(now):
            self._send_statustext(a.severity, a.text)
        acceptance = self._tracker.acceptance(now, self._sending_positions(now))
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
        self._link_up = False
        self._pin = None  # it may come back from another address (a router restarted)
        self._hb_bytes = None
        self._handshake.link_lost()
        self._boot.link_lost(now)
        self._vframe = None
        self._commands.clear()
        self._inflight = None
        self._emit(EventKind.LINK_DOWN, now, f"no autopilot heartbeat for {silent_s:.1f} s")
        self._link.reconnect()  # TCP / serial: reopen; UDP: nothing to do

    def _link_came_up(self, now: float) -> None:
        self._link_up = True
        self._emit(
            EventKind.LINK_UP,
            now,
            f"autopilot {self._cfg.autopilot_system_id}/{self._cfg.autopilot_component_id} "
            f"on {self._link.endpoint}",
        )
        self._do_origin(now, self._handshake.start(now))
        self._queue_intervals()

    def _queue_intervals(self) -> None:
        cfg = self._cfg
        self._commands.clear()
        self._inflight = None
        for name, rate in cfg.request_rates_hz.items():
            msg_id = message_id(name)

            def build(conf: int, msg_id: int = msg_id, rate: float = rate) -> Any:
                return build_set_message_interval(
                    cfg.autopilot_system_id, cfg.autopilot_component_id, msg_id, rate, conf
                )

            self._commands.append(_Command(name, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, build))
            self._intervals[name] = "pending"

    def _run_commands(self, now: float) -> None:
        """One command of a kind in flight at a time (the MAVLink command protocol), retried
        with an incremented ``confirmation`` until COMMAND_ACK or ``command_retries``."""
        if not self._link_up:
            return
        cmd = self._inflight
        if cmd is not None and now >= cmd.deadline:
            if cmd.tries >= self._cfg.command_retries:
                self._intervals[cmd.name] = "no_ack"
                cmd = self._inflight = None
            else:
                self._send_command(cmd, now)
        if cmd is None and self._commands:
            self._inflight = self._commands.popleft()
            self._send_command(self._inflight, now)

    def _send_command(self, cmd: _Command, now: float) -> None:
        self._send(cmd.build(cmd.tries))
        cmd.tries += 1
        cmd.deadline = now + self._cfg.command_timeout_s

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
        """The cheap path: ``data`` is one unsigned HEARTBEAT datagram from the pinned
        autopilot, byte for byte the last one handled (sequence number and CRC aside), with a
        valid CRC. Handled here without pymavlink's parser (a 10k/s flood of them costs the
        reads and little more); the first one, and any that differs, takes the full path."""
        sig = self._hb_bytes
        if (
            sig is None
            or len(data) != _HB_LEN
            or data[1:3] + data[5:19] != sig
            or data[0] != mav2.PROTOCOL_MARKER_V2
            or source != self._pin
        ):
            return False
        crc = mav2.x25crc(data[1:19])
        crc.accumulate(_HB_CRC_EXTRA)
        if crc.crc != data[19] | data[20] << 8:
            return False
        now = self._clock()
        self._received["HEARTBEAT"] += 1
        self._last_hb = now
        self._tracker.heartbeat_again(now)
        logged = self._hb_logged_at
        if self._tlog is not None and (logged is None or now - logged >= 1 / HEARTBEAT_LOG_PER_S):
            self._hb_logged_at = now
            self._tlog.write(data, self._wall())
        else:
            self._hb_coalesced += 1
        return True

    def _receive(self, data: bytes) -> None:
        source = self._link.last_source
        if self._hb_bytes is not None and self._repeated_heartbeat(data, source):
            return
        msgs = self._mav.parse_buffer(data) or []
        if self._datagrams and self._mav.buf_len() > 0:
            # A datagram ended inside a packet: drop the rest, so that the torn packet cannot
            # swallow the start of the next datagram (streams keep it: the rest may follow).
            self._bad_data += 1
            self._mav.buf = bytearray()
            self._mav.buf_index = 0
            self._mav.expected_length = mav2.HEADER_LEN_V1 + 2
        now = self._clock()
        wall = self._wall()
        cfg = self._cfg
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self._sig_rejected += 1
                else:
                    self._bad_data += 1
                continue
            header = m.get_header()
            if (
                self._signing
                and header.incompat_flags & mav2.MAVLINK_IFLAG_SIGNED
                and not m.get_signed()
            ):
                # A bad signature let through only by signing_accept_unsigned: still reject.
                self._sig_rejected += 1
                continue
            if self._tlog is not None:
                self._tlog.write(m.get_msgbuf(), wall)
            self._received[kind] += 1
            src = (m.get_srcSystem(), m.get_srcComponent())
            if src == (cfg.system_id, cfg.component_id):
                self._own_echoes += 1
                continue
            if src != (cfg.autopilot_system_id, cfg.autopilot_component_id):
                self._ignored_foreign += 1
                continue
            if kind == "HEARTBEAT" and m.autopilot == mav2.MAV_AUTOPILOT_INVALID:
                self._ignored_foreign += 1  # not an autopilot, whatever its ids say
                continue
            if self._datagrams and source is not None:
                if self._pin is None:
                    if kind != "HEARTBEAT":
                        self._ignored_foreign += 1  # the autopilot is known by its heartbeat
                        continue
                    self._pin = source
                    self._link.pin_peer(source)
                elif source != self._pin:
                    self._impostor(source, kind, now)
                    continue
            self._from_autopilot(m, kind, now)
            if (
                kind == "HEARTBEAT"
                and self._datagrams
                and not self._signing
                and len(msgs) == 1
                and len(data) == _HB_LEN
                and self._link_up
            ):
                self._hb_bytes = bytes(data[1:3] + data[5:19])  # the cheap path's reference

    def _impostor(self, source: Any, kind: str, now: float) -> None:
        """A second address claiming the autopilot's ids: ignored, counted, reported."""
        addr = _address(source)
        if addr not in self._impostors and len(self._impostors) >= _MAX_IMPOSTOR_ADDRESSES:
            addr = "other"  # a spoofer cycling source ports cannot grow this without bound
        self._impostors[addr] += 1
        told = self._impostor_told.get(addr)
        if told is not None and now - told < _IMPOSTOR_REPORT_S:
            return
        any_at = self._impostor_any_at
        if any_at is not None and now - any_at < _IMPOSTOR_REPORT_ANY_S:
            return  # reported later: its next packet after the pause
        self._impostor_told[addr] = self._impostor_any_at = now
        cfg = self._cfg
        others = len(self._impostors) - 1
        text = (
            f"MAVLink impostor: {addr} claims autopilot {cfg.autopilot_system_id}/"
            f"{cfg.autopilot_component_id} ({self._impostors[addr]} packets, last {kind}"
            + (f"; {others} other addresses" if others else "")
            + f"); ignored, the autopilot is {_address(self._pin)}"
        )
        self._emit(EventKind.AUTOPILOT_IMPOSTOR, now, text, 2)
        self.announce(2, f"companion: {text}", key="impostor")  # MAV_SEVERITY_CRITICAL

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
            self._last_hb = now
            if not self._link_up:
                self._link_came_up(now)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self._on_origin(m, now)
        elif kind == "COMMAND_ACK":
            self._on_ack(m, now)
        elif kind == "STATUSTEXT" and text is not None:
            self._emit(EventKind.STATUSTEXT, now, text.text, text.severity)

    def _vehicle_rebooted(self, now: float, why: str) -> None:
        self._tracker.count_reboot()
        self._handshake.vehicle_rebooted()
        self._rebuild_vehicle_frame()
        self._emit(EventKind.AUTOPILOT_REBOOTED, now, why)
        if self._link_up and self._handshake.phase in (OriginPhase.IDLE, OriginPhase.FAILED):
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
            self._bad_data += 1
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

    def _on_ack(self, m: Any, now: float) -> None:
        target = getattr(m, "target_system", 0)
        if target not in (0, self._cfg.system_id):
            return
        cmd = self._inflight
        if cmd is not None and m.command == cmd.command:
            result = mav2.enums["MAV_RESULT"].get(m.result)
            name = result.name if result is not None else str(m.result)
            self._intervals[cmd.name] = name.removeprefix("MAV_RESULT_").lower()
            self._emit(EventKind.COMMAND_RESULT, now, f"SET_MESSAGE_INTERVAL {cmd.name}: {name}")
            self._inflight = None
            self._run_commands(now)


def _accept_unsigned(mav: Any, msg_id: int) -> bool:
    """pymavlink's allow_unsigned_callback: only the messages ArduPilot itself accepts."""
    return msg_id in UNSIGNED_ACCEPTED


def _address(source: Any) -> str:
    """A datagram sender as ``host:port``."""
    if isinstance(source, tuple) and len(source) >= 2:
        host, port = source[0], source[1]
        return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"
    return str(source)
