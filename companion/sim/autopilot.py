"""A bench stand-in for ArduSub on a local port: enough to exercise the bridge end to end.

It is a real MAVLink 2 endpoint (pymavlink's dialect module on its own socket): it sends
heartbeats as a submarine autopilot, answers MAV_CMD_REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN) with
its origin if it has one, accepts SET_GPS_GLOBAL_ORIGIN once per "boot", acknowledges commands,
signs and verifies when given a key, and keeps every message it receives. It listens on UDP
(the bridge's ``udpout``) or, with ``tcp=True``, as a TCP server (like SITL's ``tcp:5760``).
It does not run an EKF: it tells what the bridge sent, not what ArduSub would make of it
(``docs/mavlink.md`` says that).

Used by ``companion demo``, the end-to-end tests, the adapter's tests and the benches; bound to
127.0.0.1. It is bench equipment, not part of the bridge, so it lives with the simulator.
"""

from __future__ import annotations

import itertools
import math
import socket
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.config import PosErrRule
from companion.mavlink.geo import ardupilot_offset
from companion.mavlink.messages import ardupilot_errors
from drivers.geodesy import GeoPoint, LocalFrame


@dataclass(frozen=True, slots=True)
class ReceivedPosition:
    """One position message as the autopilot reads it, back in the bridge's local frame.

    ``t_valid_s``: its time of validity on the bridge's monotonic clock (from ``usec`` /
    ``time_usec`` and the session's UTC anchor); ``sigma_m``: what ArduPilot takes as the
    standard deviation of each horizontal axis (VISION_POSITION_ESTIMATE: posErr by the
    firmware's rule, before its clamps; GPS_INPUT: ``horiz_accuracy``); ``reset_counter``:
    VISION_POSITION_ESTIMATE's (None for GPS_INPUT).
    """

    t_valid_s: float
    north_m: float
    east_m: float
    sigma_m: float
    reset_counter: int | None


@dataclass(frozen=True)
class TrackAssessment:
    """What the received positions are worth against a reference (metres).

    ``beyond_3sigma``: share of messages whose horizontal error exceeds 3 ``sigma_m`` (1.1 %
    for a consistent 2-D Gaussian); ``max_step_ratio``: the largest distance between two
    consecutive messages over the later one's ``sigma_m``, steps with a bumped reset_counter
    left out (``resets`` of them).
    """

    n: int
    rmse_m: float
    p95_m: float
    max_m: float
    beyond_3sigma: float
    median_sigma_m: float
    max_step_m: float
    max_step_ratio: float
    resets: int


def assess_track(
    received: Sequence[ReceivedPosition],
    reference: Callable[[float], tuple[float, float] | None],
) -> TrackAssessment:
    """Score ``received`` against ``reference(t) -> (north_m, east_m)`` (None: no reference at
    that time; such messages count for the steps only). Raises ValueError when nothing could
    be scored."""
    errors: list[float] = []
    beyond = 0
    for r in received:
        ref = reference(r.t_valid_s)
        if ref is None:
            continue
        err = math.hypot(r.north_m - ref[0], r.east_m - ref[1])
        errors.append(err)
        beyond += err > 3.0 * r.sigma_m
    if not errors:
        raise ValueError("assess_track: no message has a reference")
    max_step = max_ratio = 0.0
    resets = 0
    for a, b in itertools.pairwise(received):
        step = math.hypot(b.north_m - a.north_m, b.east_m - a.east_m)
        if b.reset_counter is not None and b.reset_counter != a.reset_counter:
            resets += 1
            continue
        max_step = max(max_step, step)
        max_ratio = max(max_ratio, step / b.sigma_m if b.sigma_m > 0 else math.inf)
    errors.sort()
    n = len(errors)
    sigmas = sorted(r.sigma_m for r in received)
    return TrackAssessment(
        n=n,
        rmse_m=math.sqrt(sum(e * e for e in errors) / n),
        p95_m=errors[min(n - 1, math.ceil(0.95 * n) - 1)],
        max_m=errors[-1],
        beyond_3sigma=beyond / n,
        median_sigma_m=sigmas[len(sigmas) // 2],
        max_step_m=max_step,
        max_step_ratio=max_ratio,
        resets=resets,
    )


class BenchAutopilot:
    """Listen on ``127.0.0.1:port`` (0 = any free port); call :meth:`pump` to serve.

    ``answer_origin``/``ack_commands`` switch those answers off (to test the bridge without
    them); ``signing_key`` signs what it sends (``sign``) and rejects unsigned input from then
    on; ``dest`` is where to send before anything was received (UDP).
    """

    def __init__(
        self,
        origin: GeoPoint | None = None,
        *,
        port: int = 0,
        sysid: int = 1,
        compid: int = 1,
        tcp: bool = False,
        answer_origin: bool = True,
        ack_commands: bool = True,
        signing_key: bytes | None = None,
        sign: bool = True,
        signing_timestamp: int | None = None,
        dest: Any = None,
    ) -> None:
        self.tcp = tcp
        self._sysid, self._compid = sysid, compid
        self._signing = (signing_key, sign, signing_timestamp)
        if tcp:
            self.server: socket.socket | None = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.server.bind(("127.0.0.1", port))
            self.server.listen(2)
            self.server.setblocking(False)
            self.sock: socket.socket | None = None
            self.port = int(self.server.getsockname()[1])
        else:
            self.server = None
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", port))
            self.sock.setblocking(False)
            self.port = int(self.sock.getsockname()[1])
        self.addr: Any = dest
        self.mav = self._new_mav()
        self.origin = (
            None
            if origin is None
            else (
                round(origin.latitude_deg * 1e7),
                round(origin.longitude_deg * 1e7),
                round(origin.altitude_m * 1000),
            )
        )
        self.answer_origin = answer_origin
        self.ack_commands = ack_commands
        self.origin_set_by_bridge = False
        self.received: list[Any] = []
        self.recv_times: list[float] = []
        self.counts: Counter[str] = Counter()
        self.bad = 0
        self.accepted = 0
        self._last_hb: float | None = None

    def _new_mav(self) -> Any:
        mav = mav2.MAVLink(self, srcSystem=self._sysid, srcComponent=self._compid)
        mav.robust_parsing = True
        key, sign, stamp = self._signing
        if key is not None:
            mav.signing.secret_key = key
            mav.signing.sign_outgoing = sign
            if stamp is not None:
                mav.signing.timestamp = stamp
        return mav

    def write(self, buf: bytes) -> None:  # pymavlink's "file"
        if self.tcp:
            if self.sock is not None:
                self.sock.sendall(bytes(buf))
        elif self.addr is not None and self.sock is not None:
            self.sock.sendto(bytes(buf), self.addr)

    def send(self, msg: Any) -> None:
        """Send one message (to the bridge, once its address is known)."""
        self.mav.send(msg)

    def heartbeat(self, autopilot: int = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA) -> None:
        """One heartbeat as an armed-capable submarine."""
        self.send(mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_SUBMARINE, autopilot, 0, 0, 4, 3))

    def drop(self) -> None:
        """TCP: close the bridge's connection (a link loss seen from the vehicle)."""
        if self.tcp and self.sock is not None:
            self.sock.close()
            self.sock = None
            self.addr = None

    def pump(self, now_s: float | None = None, timeout_s: float = 0.0) -> None:
        """Read what arrived (waiting at most ``timeout_s`` for the first bytes), answer it,
        and, when ``now_s`` is given, send a heartbeat each second of that clock."""
        for data in self._read(timeout_s):
            t = time.monotonic() if now_s is None else now_s
            for m in self.mav.parse_buffer(data) or []:
                kind = m.get_type()
                if kind == "BAD_DATA":
                    self.bad += 1
                    self.counts["BAD_DATA"] += 1
                    continue
                self.counts[kind] += 1
                self.received.append(m)
                self.recv_times.append(t)
                self._handle(m)
        if (
            now_s is not None
            and self.addr is not None
            and (self._last_hb is None or now_s - self._last_hb >= 1.0)
        ):
            self._last_hb = now_s
            self.heartbeat()

    def _read(self, timeout_s: float) -> list[bytes]:
        if self.tcp:
            assert self.server is not None
            try:
                conn, addr = self.server.accept()
            except BlockingIOError:
                pass
            else:
                self.drop()
                self.sock, self.addr = conn, addr
                self.accepted += 1
                self.mav = self._new_mav()
            if self.sock is None:
                if timeout_s > 0:
                    time.sleep(timeout_s)
                return []
            self.sock.settimeout(timeout_s)
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, BlockingIOError):
                return []
            return [data] if data else []
        assert self.sock is not None
        out: list[bytes] = []
        self.sock.settimeout(timeout_s if timeout_s > 0 else 0.0)
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, TimeoutError):
                return out
            self.sock.settimeout(0.0)
            if self.addr is None:  # the first sender is the bridge
                self.addr = addr
            out.append(data)

    def _handle(self, m: Any) -> None:
        kind = m.get_type()
        if kind == "COMMAND_LONG":
            wants_origin = m.command == mav2.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == 49
            if wants_origin and self.origin is not None and self.answer_origin:
                self.send(mav2.MAVLink_gps_global_origin_message(*self.origin, time_usec=0))
            if self.ack_commands:
                self.send(
                    mav2.MAVLink_command_ack_message(
                        m.command,
                        mav2.MAV_RESULT_ACCEPTED,
                        0,
                        0,
                        m.get_srcSystem(),
                        m.get_srcComponent(),
                    )
                )
        elif kind == "SET_GPS_GLOBAL_ORIGIN" and self.origin is None:
            self.origin = (m.latitude, m.longitude, m.altitude)  # accepted once per boot
            self.origin_set_by_bridge = True

    def of(self, kind: str) -> list[Any]:
        """Every message of one type received, in order."""
        return [m for m in self.received if m.get_type() == kind]

    def timed(self, kind: str) -> list[tuple[float, Any]]:
        """(receive time, message) of one type (the ``now_s`` clock given to :meth:`pump`)."""
        pairs = zip(self.recv_times, self.received, strict=True)
        return [(t, m) for t, m in pairs if m.get_type() == kind]

    def positions(
        self,
        kind: str,
        frame: LocalFrame,
        utc_anchor: tuple[float, float],
        rule: PosErrRule = PosErrRule.CBRT,
    ) -> list[ReceivedPosition]:
        """The VISION_POSITION_ESTIMATE or GPS_INPUT messages received, as the autopilot reads
        them (:class:`ReceivedPosition`), in ``frame``. ``utc_anchor``: (Unix s, monotonic s)
        of the same instant (the session's). VISION_POSITION_ESTIMATE needs the vehicle origin
        (ValueError without one); its NED is read back with ArduPilot's own spherical offset.
        """
        unix0, mono0 = utc_anchor
        out: list[ReceivedPosition] = []
        if kind == "VISION_POSITION_ESTIMATE":
            if self.origin is None:
                raise ValueError("BenchAutopilot.positions: no vehicle origin")
            vehicle = GeoPoint(self.origin[0] / 1e7, self.origin[1] / 1e7, self.origin[2] / 1e3)
            for m in self.of(kind):
                lat, lon = ardupilot_offset(vehicle, m.x, m.y)
                n, e = frame.to_local(lat, lon)
                pos_err, _ = ardupilot_errors(m.covariance, rule)
                t = mono0 + m.usec / 1e6 - unix0
                out.append(ReceivedPosition(t, n, e, pos_err, int(m.reset_counter)))
        elif kind == "GPS_INPUT":
            for m in self.of(kind):
                n, e = frame.to_local(m.lat / 1e7, m.lon / 1e7)
                t = mono0 + m.time_usec / 1e6 - unix0
                out.append(ReceivedPosition(t, n, e, float(m.horiz_accuracy), None))
        else:
            raise ValueError(f"BenchAutopilot.positions: {kind} carries no position")
        return out

    def close(self) -> None:
        self.drop()
        for s in (self.sock, self.server):
            if s is not None:
                s.close()
