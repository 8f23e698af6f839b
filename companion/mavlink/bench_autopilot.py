"""A bench stand-in for ArduSub on a local port: enough to exercise the bridge end to end.

It is a real MAVLink 2 endpoint (pymavlink's dialect module on its own socket): it sends
heartbeats as a submarine autopilot, answers MAV_CMD_REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN) with
its origin if it has one, accepts SET_GPS_GLOBAL_ORIGIN once per "boot", acknowledges commands,
signs and verifies when given a key, and keeps every message it receives. It listens on UDP
(the bridge's ``udpout``) or, with ``tcp=True``, as a TCP server (like SITL's ``tcp:5760``).
It does not run an EKF: it tells what the bridge sent, not what ArduSub would make of it
(``../shared/ardusub.md`` and ``docs/mavlink.md`` say that).

Used by ``companion demo``, the end-to-end tests and the adapter's tests; bound to 127.0.0.1.
"""

from __future__ import annotations

import socket
import time
from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from drivers.geodesy import GeoPoint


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

    def close(self) -> None:
        self.drop()
        for s in (self.sock, self.server):
            if s is not None:
                s.close()
