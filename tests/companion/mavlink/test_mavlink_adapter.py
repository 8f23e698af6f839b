"""The MAVLink adapter against a pymavlink peer acting as ArduSub, over UDP on 127.0.0.1.

The peer is written here with the generated dialect module on its own socket (no mavutil).
Most tests drive the adapter with a fake clock (deterministic rates and timeouts); sockets are
real, so every message below was packed, sent, received and decoded.
"""

from __future__ import annotations

import calendar
import json
import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.fusion.solution import NavSolution
from companion.mavlink import (
    Acceptance,
    EventKind,
    MavlinkAdapter,
    MavlinkConfig,
    OriginPhase,
    Output,
    StalePolicy,
    signing_timestamp,
)
from companion.mavlink.adapter import HEARTBEAT_LOG_PER_S
from companion.mavlink.geo import ardupilot_ne, ardupilot_offset
from companion.mavlink.gpstime import gps_week_time
from companion.mavlink.messages import vision_covariance
from companion.mavlink.tlog import iter_tlog_records
from companion.sim.autopilot import BenchAutopilot
from drivers.errors import ConfigError
from drivers.geodesy import GeoPoint, LocalFrame

from mavlink_support import MemoryLink

OURS = GeoPoint(45.0, 10.0, 0.0)
FRAME = LocalFrame(OURS)
THEIRS = GeoPoint(45.0002, 10.0003, 0.5)  # a different vehicle origin, ~33 m away
WALL0 = calendar.timegm((2025, 3, 2, 12, 0, 0))  # a known UTC time (a Sunday)
KEY = bytes(range(32))


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def autopilot(
    origin: GeoPoint | None = None, *, signing_unix_s: float = WALL0, **kw: Any
) -> BenchAutopilot:
    """The bench ArduSub, signing (when given a key) on the tests' wall clock."""
    if kw.get("signing_key") is not None:
        kw["signing_timestamp"] = signing_timestamp(signing_unix_s)
    return BenchAutopilot(origin, **kw)


def config(peer: BenchAutopilot | None = None, **kw: Any) -> MavlinkConfig:
    base: dict[str, Any] = {
        "connection": f"udpout:127.0.0.1:{peer.port}" if peer else "udpin:127.0.0.1:0",
        "outputs": (Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE),
        "origin_timeout_s": 0.5,
        "heartbeat_timeout_s": 2.0,
        "request_rates_hz": {},
    }
    base.update(kw)
    return MavlinkConfig(**base)


class Session:
    """An adapter, a peer and a fake clock, stepped together at the service's 20 Hz."""

    def __init__(
        self,
        peer: BenchAutopilot,
        cfg: MavlinkConfig,
        origin: GeoPoint | LocalFrame | None = FRAME,
        tlog_dir: Path | None = None,
    ) -> None:
        self.peer = peer
        self.clock = FakeClock()
        self.wall0 = WALL0
        self.adapter = MavlinkAdapter(
            cfg,
            origin,
            clock=self.clock,
            tlog_dir=tlog_dir,
            wall_clock=lambda: self.wall0 + (self.clock.t - 1000.0),
        )
        self.events: list[Any] = []
        self.peer_heartbeats = True
        self._next_hb = self.clock.t

    def run(
        self,
        seconds: float,
        solution: Callable[[float], NavSolution | None] | None = None,
        dt: float = 0.05,
        each: Callable[[float], None] | None = None,
    ) -> None:
        """Step ``seconds``; ``each(t)`` runs at every step (a peer's extra traffic)."""
        for _ in range(round(seconds / dt)):
            self.clock.t += dt
            due = self.clock.t >= self._next_hb - 1e-9
            if self.peer_heartbeats and due and self.peer.addr is not None:
                self.peer.heartbeat()
                self._next_hb = self.clock.t + 1.0
            if each is not None:
                each(self.clock.t)
            if solution is not None:
                s = solution(self.clock.t)
                if s is not None:
                    self.adapter.submit(s)
            self.events += self.adapter.poll(0.002)
            self.peer.pump(timeout_s=0.002)

    def kinds(self) -> list[EventKind]:
        return [e.kind for e in self.events]

    def close(self) -> None:
        self.adapter.close()
        self.peer.close()


def moving(t: float) -> NavSolution:
    """A solution valid at t: 0.5 m/s north-east, honest 0.8 m / 0.6 m sigmas, depth 3 m."""
    return NavSolution.from_variances(
        t,
        0.5 * (t - 1000.0),
        0.2 * (t - 1000.0),
        3.0,
        (0.64, 0.36, 0.0004),
        velocity_ned_mps=(0.5, 0.2, 0.0),
        velocity_variance_ned_m2s2=(0.0025, 0.0025, 0.0025),
        heading_rad=0.3,
        heading_variance_rad2=0.0009,
    )


@pytest.fixture
def session_factory() -> Any:
    made: list[Session] = []

    def make(peer: BenchAutopilot, cfg: MavlinkConfig | None = None, **kw: Any) -> Session:
        s = Session(peer, cfg or config(peer), **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


# ---------------------------------------------------------------- origin handshake


def test_vehicle_with_origin_is_used_and_never_overwritten(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=THEIRS))
    s.run(5.0, moving)
    st = s.adapter.status()
    assert st.link_up
    assert st.origin.phase is OriginPhase.ESTABLISHED and st.origin.source == "vehicle"
    assert st.origin.mismatch and st.origin.horizontal_offset_m == pytest.approx(33.0, abs=3.0)
    assert st.origin.vertical_offset_m == pytest.approx(0.5)
    assert s.peer.of("SET_GPS_GLOBAL_ORIGIN") == []
    assert EventKind.ORIGIN_MISMATCH in s.kinds()
    requests = [m for m in s.peer.of("COMMAND_LONG") if m.command == mav2.MAV_CMD_REQUEST_MESSAGE]
    assert requests and all(int(m.param1) == 49 for m in requests)
    # NED is relative to the VEHICLE's origin: the vehicle will show our latitude/longitude.
    vpe = s.peer.of("VISION_POSITION_ESTIMATE")[-1]
    t_valid = 1000.0 + (vpe.usec / 1e6 - WALL0)
    lat, lon = FRAME.to_geodetic(0.5 * (t_valid - 1000.0), 0.2 * (t_valid - 1000.0))
    vlat, vlon = ardupilot_offset(THEIRS, vpe.x, vpe.y)
    assert vlat == pytest.approx(lat, abs=2e-9) and vlon == pytest.approx(lon, abs=2e-9)
    assert vpe.z == pytest.approx(3.0 + 0.5, abs=1e-3)  # 0.5 m: the vehicle origin is higher


def test_vehicle_without_origin_gets_ours_and_it_is_read_back(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=None))
    s.run(1.2, moving)
    assert s.peer.of("SET_GPS_GLOBAL_ORIGIN") == []  # still asking (3 x 0.5 s)
    s.run(3.0, moving)
    sets = s.peer.of("SET_GPS_GLOBAL_ORIGIN")
    assert len(sets) == 1
    assert (sets[0].latitude, sets[0].longitude, sets[0].altitude) == (450000000, 100000000, 0)
    assert sets[0].target_system == 1
    st = s.adapter.status()
    assert st.origin.phase is OriginPhase.ESTABLISHED and st.origin.source == "ours"
    assert not st.origin.mismatch
    kinds = s.kinds()
    assert kinds.index(EventKind.ORIGIN_SET_SENT) < kinds.index(EventKind.ORIGIN_ESTABLISHED)
    assert s.peer.of("VISION_POSITION_ESTIMATE")


def test_no_readback_means_no_vision_and_no_second_origin(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=None, answer_origin=False))
    s.run(8.0, moving)
    st = s.adapter.status()
    assert st.origin.phase is OriginPhase.FAILED
    assert EventKind.ORIGIN_FAILED in s.kinds()
    sets = s.peer.of("SET_GPS_GLOBAL_ORIGIN")
    assert len({(m.latitude, m.longitude, m.altitude) for m in sets}) == 1
    assert s.peer.of("VISION_POSITION_ESTIMATE") == []
    assert st.skipped["vision_position_estimate:no_vehicle_origin"] > 0
    assert s.peer.of("GPS_INPUT")  # GPS_INPUT needs no EKF origin
    s.adapter.set_local_origin(GeoPoint(45.01, 10.0, 0.0))
    s.run(8.0, moving)
    assert {(m.latitude, m.longitude) for m in s.peer.of("SET_GPS_GLOBAL_ORIGIN")} == {
        (450000000, 100000000)
    }


# ---------------------------------------------------------------- what the peer decodes


def test_decoded_messages_match_the_solution(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    cfg = config(
        peer,
        outputs=(Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE, Output.VISION_SPEED_ESTIMATE),
    )
    s = session_factory(peer, cfg)
    s.run(1.0)  # link up, origin established
    t = s.clock.t
    cov = ((0.64, 0.05, 0.001), (0.05, 0.36, 0.002), (0.001, 0.002, 0.0004))
    sol = NavSolution(
        t,
        123.456,
        -78.9,
        4.25,
        cov,
        heading_rad=math.radians(200.0),
        heading_variance_rad2=0.0009,
        velocity_ned_mps=(0.4, -0.3, 0.05),
        velocity_variance_ned_m2s2=(0.0004, 0.0009, 0.0016),
        reset=True,
    )
    s.adapter.submit(sol)
    s.run(0.05)
    gps = s.peer.of("GPS_INPUT")[-1]
    vpe = s.peer.of("VISION_POSITION_ESTIMATE")[-1]
    vse = s.peer.of("VISION_SPEED_ESTIMATE")[-1]
    # GPS_INPUT
    lat, lon = FRAME.to_geodetic(123.456, -78.9)
    assert abs(gps.lat * 1e-7 - lat) < 1e-7 and abs(gps.lon * 1e-7 - lon) < 1e-7
    unix_valid = WALL0 + (t - 1000.0)
    assert gps.time_usec == round(unix_valid * 1e6)
    # 2025-03-02 12:00:00 UTC is a Sunday: week 2356, 12 h + 18 leap seconds into it.
    assert (gps.time_week, gps.time_week_ms) == (
        2356,
        (12 * 3600 + 18) * 1000 + round((t - 1000.0) * 1000),
    )
    assert (gps.time_week, gps.time_week_ms) == gps_week_time(unix_valid)
    assert gps.fix_type == 3 and gps.satellites_visible == 10
    sigma = math.sqrt(0.5 * (0.64 + 0.36) + math.sqrt((0.5 * (0.64 - 0.36)) ** 2 + 0.05**2))
    assert gps.horiz_accuracy == pytest.approx(sigma, rel=1e-6)
    assert gps.hdop == pytest.approx(sigma, rel=1e-6)
    assert gps.alt == pytest.approx(-4.25)
    assert (gps.vn, gps.ve, gps.vd) == pytest.approx((0.4, -0.3, 0.05))
    assert gps.ignore_flags == mav2.GPS_INPUT_IGNORE_FLAG_VDOP
    # VISION_POSITION_ESTIMATE: ArduPilot NED from the vehicle origin (= ours here).
    x, y = ardupilot_ne(OURS, lat, lon)
    assert (vpe.x, vpe.y, vpe.z) == pytest.approx((x, y, 4.25), abs=1e-3)
    assert vpe.yaw == pytest.approx(math.radians(-160.0), abs=1e-6)
    # The covariance as ArduPilot reads it (cube-root rule by default): posErr is our
    # worst-axis sigma, angErr our yaw sigma; the estimator's shape is kept.
    assert vpe.covariance == pytest.approx(vision_covariance(sol, 0.0009), rel=1e-6, abs=1e-12)
    cb = vpe.covariance
    assert (cb[0] ** 2 + cb[6] ** 2 + cb[11] ** 2) ** (1 / 3) == pytest.approx(sigma, rel=1e-6)
    assert (cb[20] ** 2) ** (1 / 3) == pytest.approx(0.03, rel=1e-6)
    assert cb[1] / cb[0] == pytest.approx(0.05 / 0.64, rel=1e-6) and cb[11] == pytest.approx(0.0004)
    assert vpe.reset_counter == 1  # the solution was a deliberate jump
    # VISION_SPEED_ESTIMATE
    assert (vse.x, vse.y, vse.z) == pytest.approx((0.4, -0.3, 0.05))
    assert vse.covariance == pytest.approx([0.0004, 0, 0, 0, 0.0009, 0, 0, 0, 0.0016], rel=1e-6)
    assert vse.reset_counter == 1
    st = s.adapter.status()
    assert st.reset_counter == 1 and st.latency_s == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("rule", ["cbrt", "sqrt"])
def test_sent_uncertainty_is_what_ardupilot_reads_for_every_solution(
    session_factory: Any, rule: str
) -> None:
    """Decoded on the peer: ArduPilot's posErr (by the configured firmware rule) and
    GPS_INPUT's horiz_accuracy equal each solution's horizontal sigma within 1 %."""
    peer = autopilot(origin=OURS)
    s = session_factory(peer, config(peer, vision_pos_err_rule=rule))
    s.run(1.0)
    sols: dict[float, NavSolution] = {}

    def growing(t: float) -> NavSolution:
        k = len(sols)
        sigma_n, sigma_e = 0.05 + 0.02 * k, 0.03 + 0.01 * k  # 5 cm .. over 1 m
        sol = NavSolution.from_variances(
            t, 0.1 * k, -0.05 * k, 2.0, (sigma_n**2, sigma_e**2, 0.0025)
        )
        sols[round(WALL0 + (t - 1000.0), 6)] = sol
        return sol

    s.run(3.0, growing)
    vpes, gpss = peer.of("VISION_POSITION_ESTIMATE"), peer.of("GPS_INPUT")
    assert len(vpes) >= 25 and len(gpss) >= 12
    for m in vpes:
        want = sols[round(m.usec / 1e6, 6)].horizontal_sigma_m
        c = m.covariance
        if rule == "cbrt":
            pos_err = (c[0] ** 2 + c[6] ** 2 + c[11] ** 2) ** (1 / 3)
        else:
            pos_err = math.sqrt(c[0] + c[6] + c[11])
        assert pos_err == pytest.approx(want, rel=0.01)
    for m in gpss:
        want = sols[round(m.time_usec / 1e6, 6)].horizontal_sigma_m
        assert m.horiz_accuracy == pytest.approx(want, rel=0.01)
        assert m.hdop == pytest.approx(want, rel=0.01)  # HDOP 1 per metre (gps_hdop_uere_m)


def test_latency_per_output_and_the_delay_parameters(session_factory: Any) -> None:
    """Solutions 30 ms old when they arrive (20 Hz): every message goes out with the
    solution that was just submitted (none later and older from a poll), so the minimum,
    median and p95 latency are 30 ms and both delay parameters are 30."""
    peer = autopilot(origin=OURS)
    cfg = config(
        peer,
        outputs=(Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE, Output.VISION_SPEED_ESTIMATE),
    )
    s = session_factory(peer, cfg)
    s.run(1.0)
    s.run(5.0, lambda t: moving(t - 0.03))
    st = s.adapter.status()
    assert set(st.latency) == {o.value for o in cfg.outputs}
    for name, lat in st.latency.items():
        assert lat.n >= 20, name
        assert lat.min_s == pytest.approx(0.03, abs=1e-6), name
        assert lat.median_s == pytest.approx(0.03, abs=1e-6), name
        assert lat.p95_s == pytest.approx(0.03, abs=1e-6), name
        assert lat.wire_s == 0.0  # UDP
    assert dict(st.recommended_params) == {"VISO_DELAY_MS": 30, "GPS1_DELAY_MS": 30}
    # Rates unchanged by sending on submit: 10 Hz and 5 Hz from the 20 Hz estimator.
    assert len(peer.of("VISION_POSITION_ESTIMATE")) == pytest.approx(50, abs=2)
    assert len(peer.of("GPS_INPUT")) == pytest.approx(25, abs=2)


def test_missing_depth_uses_the_autopilots(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    s = session_factory(peer)
    s.run(1.0)
    nan_z = ((0.25, 0.0, math.nan), (0.0, 0.25, math.nan), (math.nan, math.nan, math.nan))
    s.adapter.submit(NavSolution(s.clock.t, 1.0, 2.0, None, nan_z))
    s.run(0.05)
    assert s.peer.of("VISION_POSITION_ESTIMATE") == []
    assert s.adapter.status().skipped["vision_position_estimate:no_depth"] == 1
    # 1013.25 hPa at the surface + 1025 kg/m3 * g * 2 m.
    p = 1013.25 + 1025.0 * 9.80665 * 2.0 / 100.0
    peer.send(mav2.MAVLink_scaled_pressure2_message(11_000, p, 0.0, 1500))
    s.run(0.05)
    s.adapter.submit(NavSolution(s.clock.t, 1.0, 2.0, None, nan_z))
    s.run(0.05)
    vpe = s.peer.of("VISION_POSITION_ESTIMATE")[-1]
    assert vpe.z == pytest.approx(2.0, abs=1e-3)
    assert vpe.covariance[11] == pytest.approx(0.01)  # autopilot_depth_variance_m2
    assert s.adapter.status().autopilot.depth_from_pressure_m == pytest.approx(2.0, abs=1e-4)


# ---------------------------------------------------------------- rates


def test_rates_follow_config_with_a_fast_estimator(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    cfg = config(
        peer,
        outputs=(Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE, Output.VISION_SPEED_ESTIMATE),
        rates_hz={
            Output.GPS_INPUT: 5.0,
            Output.VISION_POSITION_ESTIMATE: 10.0,
            Output.VISION_SPEED_ESTIMATE: 8.0,
        },
    )
    s = session_factory(peer, cfg)
    s.run(1.0, moving)  # link and origin
    before = {
        k: len(peer.of(k))
        for k in ("GPS_INPUT", "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "HEARTBEAT")
    }
    s.run(4.0, moving)  # a 20 Hz estimator
    n = {k: len(peer.of(k)) - v for k, v in before.items()}
    assert n["GPS_INPUT"] == pytest.approx(20, rel=0.1)
    assert n["VISION_POSITION_ESTIMATE"] == pytest.approx(40, rel=0.1)
    assert n["VISION_SPEED_ESTIMATE"] == pytest.approx(32, rel=0.1)
    assert n["HEARTBEAT"] == pytest.approx(4, abs=1)


def test_never_faster_than_the_estimator(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    cfg = config(peer, rates_hz={Output.VISION_POSITION_ESTIMATE: 10.0, Output.GPS_INPUT: 10.0})
    s = session_factory(peer, cfg)
    s.run(1.0)
    two_hz = lambda t: moving(t) if round((t - 1000.0) * 20) % 10 == 0 else None  # noqa: E731
    s.run(5.0, two_hz)
    vpes = peer.of("VISION_POSITION_ESTIMATE")
    assert len(vpes) == pytest.approx(10, abs=1)
    assert len({m.usec for m in vpes}) == len(vpes)  # each solution sent once
    assert len(peer.of("GPS_INPUT")) == len(vpes)


@pytest.mark.slow
def test_real_time_rate(tmp_path: Path) -> None:
    """One short check on the real clock: 10 Hz from a 20 Hz loop."""
    peer = autopilot(origin=OURS)
    cfg = config(peer, outputs=(Output.VISION_POSITION_ESTIMATE,))
    adapter = MavlinkAdapter(cfg, FRAME)
    try:
        t_end = time.monotonic() + 2.2
        next_hb = 0.0
        next_sol = time.monotonic()
        while time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_hb:
                peer.heartbeat()
                next_hb = now + 0.5
            if now >= next_sol:
                adapter.submit(moving(now))
                next_sol += 0.05
            adapter.poll(max(0.0, min(0.01, next_sol - time.monotonic())))
            peer.pump(timeout_s=0.0)
        times = [
            t
            for m, t in zip(peer.received, peer.recv_times, strict=True)
            if m.get_type() == "VISION_POSITION_ESTIMATE"
        ]
        assert len(times) >= 10
        rate = (len(times) - 1) / (times[-1] - times[0])
        assert rate == pytest.approx(10.0, rel=0.1)
    finally:
        adapter.close()
        peer.close()


@pytest.mark.slow
def test_tcp_link_reopens_after_loss(session_factory: Any) -> None:
    peer = autopilot(origin=OURS, tcp=True)
    s = session_factory(peer, config(peer, connection=f"tcp:127.0.0.1:{peer.port}"))
    s.run(2.0, moving)
    assert s.adapter.status().link_up and peer.accepted == 1
    assert peer.of("VISION_POSITION_ESTIMATE")
    peer.drop()  # the autopilot closes the connection
    s.run(6.0, moving)  # EOF -> closed -> reopened after a back-off -> heartbeats again
    st = s.adapter.status()
    assert peer.accepted == 2 and st.link_opens == 2 and st.link_errors >= 1
    assert st.link_up and s.kinds().count(EventKind.LINK_UP) == 2
    # A silent (half-open) connection: the heartbeat timeout forces a reconnect.
    s.peer_heartbeats = False
    s.run(3.0, moving)
    assert EventKind.LINK_DOWN in s.kinds() and peer.accepted == 3


# ---------------------------------------------------------------- heartbeat, ids, link loss


def test_heartbeat_type_and_ids(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=OURS))
    s.run(3.0)
    hbs = s.peer.of("HEARTBEAT")
    assert len(hbs) == pytest.approx(3, abs=1)
    for m in hbs:
        assert m.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER
        assert m.autopilot == mav2.MAV_AUTOPILOT_INVALID
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)
    assert hbs[-1].system_status == mav2.MAV_STATE_STANDBY  # nothing sent yet
    s.run(1.5, moving)
    assert s.peer.of("HEARTBEAT")[-1].system_status == mav2.MAV_STATE_ACTIVE


@pytest.mark.slow
def test_link_loss_and_return(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=OURS))
    s.run(2.0, moving)
    assert s.adapter.status().link_up
    n_vpe = len(s.peer.of("VISION_POSITION_ESTIMATE"))
    s.peer_heartbeats = False  # the autopilot goes silent
    s.run(4.0, moving)
    st = s.adapter.status()
    assert not st.link_up and EventKind.LINK_DOWN in s.kinds()
    assert st.origin.phase is OriginPhase.IDLE
    assert st.skipped["vision_position_estimate:link_down"] > 0
    # nothing sent more than the heartbeat timeout (2 s) after the last heartbeat
    assert len(s.peer.of("VISION_POSITION_ESTIMATE")) - n_vpe <= 2.1 * 10 + 1
    n_lost = len(s.peer.of("VISION_POSITION_ESTIMATE"))
    s.run(1.0, moving)
    assert len(s.peer.of("VISION_POSITION_ESTIMATE")) == n_lost
    requests = len([m for m in s.peer.of("COMMAND_LONG") if m.command == 512])
    s.peer_heartbeats = True
    s.run(2.0, moving)
    st = s.adapter.status()
    assert st.link_up and s.kinds().count(EventKind.LINK_UP) == 2
    assert st.origin.phase is OriginPhase.ESTABLISHED
    assert len([m for m in s.peer.of("COMMAND_LONG") if m.command == 512]) > requests
    assert len(s.peer.of("VISION_POSITION_ESTIMATE")) > n_lost + 10
    assert s.peer.of("SET_GPS_GLOBAL_ORIGIN") == []


def test_foreign_systems_are_ignored(session_factory: Any) -> None:
    real = autopilot(origin=OURS)
    s = session_factory(real)
    # A router forwards every system over one endpoint: other senders share the peer's socket.
    intruder = mav2.MAVLink(real, srcSystem=7, srcComponent=1)
    companion = mav2.MAVLink(real, srcSystem=1, srcComponent=191)  # same system, not autopilot
    theirs = (450002000, 100003000, 500)
    s.run(0.05)  # the peer learns our address from our first heartbeat
    s.peer_heartbeats = False
    for _ in range(20):
        s.clock.t += 0.1
        for m in (intruder, companion):
            m.send(mav2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3))
            m.send(mav2.MAVLink_gps_global_origin_message(*theirs, time_usec=0))
        s.events += s.adapter.poll(0.002)
    st = s.adapter.status()
    assert not st.link_up and st.origin.phase is OriginPhase.IDLE
    assert st.origin.vehicle_origin is None
    assert st.ignored_foreign == 80 and st.received["HEARTBEAT"] == 40
    s.peer_heartbeats = True
    s.run(2.0, moving)
    st = s.adapter.status()
    assert st.link_up and st.origin.vehicle_origin == OURS and not st.origin.mismatch


def test_a_gcs_heartbeat_at_the_autopilot_ids_is_not_an_autopilot(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=OURS))
    s.peer_heartbeats = False
    for _ in range(10):
        s.clock.t += 0.1
        s.peer.heartbeat(autopilot=mav2.MAV_AUTOPILOT_INVALID)
        s.events += s.adapter.poll(0.002)
    assert not s.adapter.status().link_up


FAR = GeoPoint(45.9, 10.0, 0.0)  # a spoofed origin ~100 km away (the jump)


def test_udpin_spoofer_with_the_autopilot_ids_is_ignored_and_reported(
    session_factory: Any,
) -> None:
    """The issue's hijack: on udpin, a second sender using ids 1/1 got all the position output
    and moved the origin by ~100 km. Now the first address that heartbeats is the autopilot;
    the other one gets nothing, changes nothing, and is reported (event, STATUSTEXT, status)."""
    real = autopilot(origin=OURS)
    s = session_factory(real, config(None))  # udpin:127.0.0.1:0
    real.addr = s.adapter.link.local_address
    s.run(1.0, moving)  # the real autopilot heartbeats first: it is pinned
    spoofer = autopilot(origin=FAR)
    spoofer.addr = s.adapter.link.local_address
    vpe_before = len(real.of("VISION_POSITION_ESTIMATE"))
    for _ in range(40):
        spoofer.heartbeat()
        spoofer.send(mav2.MAVLink_gps_global_origin_message(459000000, 100000000, 0, 0))
        s.run(0.05, moving)
        spoofer.pump()
    st = s.adapter.status()
    assert st.link_up and st.origin.vehicle_origin == OURS  # the spoofed origin is not taken
    assert st.autopilot_address == f"127.0.0.1:{real.port}"
    assert st.impostors == {f"127.0.0.1:{spoofer.port}": 80}
    assert spoofer.of("VISION_POSITION_ESTIMATE") == [] and spoofer.of("GPS_INPUT") == []
    assert len(real.of("VISION_POSITION_ESTIMATE")) > vpe_before + 15  # output goes on
    impostor = [e for e in s.events if e.kind is EventKind.AUTOPILOT_IMPOSTOR]
    assert len(impostor) == 1 and f"127.0.0.1:{spoofer.port}" in impostor[0].text  # once a minute
    told = [m.text for m in real.of("STATUSTEXT")]
    assert any("impostor" in t for t in told)
    spoofer.close()


class BootClock:
    """The autopilot's ATTITUDE stream at 10 Hz of the fake clock: time_boot_ms runs from
    ``boot_ms`` at ``t0``."""

    def __init__(self, peer: BenchAutopilot, t0: float, boot_ms: int = 60_000) -> None:
        self.peer, self.t0, self.boot_ms = peer, t0, boot_ms
        self.on = True
        self._next = t0

    def ms(self, t: float) -> int:
        return self.boot_ms + round((t - self.t0) * 1000)

    def __call__(self, t: float) -> None:
        if self.on and t >= self._next - 1e-9 and self.peer.addr is not None:
            self.peer.send(mav2.MAVLink_attitude_message(self.ms(t), 0.0, 0.0, 0.1, 0, 0, 0))
            self._next = t + 0.1


def vpe_errors(s: Session, vehicle: GeoPoint = OURS, since: int = 0) -> list[float]:
    """Horizontal error (m) of each VPE received, read as the autopilot does from its origin
    ``vehicle``, against the track of :func:`moving`."""
    out = []
    for m in s.peer.of("VISION_POSITION_ESTIMATE")[since:]:
        t = 1000.0 + (m.usec / 1e6 - s.wall0)
        n, e = FRAME.to_local(*ardupilot_offset(vehicle, m.x, m.y))
        out.append(math.hypot(n - 0.5 * (t - 1000.0), e - 0.2 * (t - 1000.0)))
    return out


def test_fake_reboot_leaves_the_origin_unchanged(session_factory: Any) -> None:
    """Issue 18: from the pinned address (mavlink-router: every endpoint shares it) one
    ATTITUDE with time_boot_ms = 5, then a GPS_GLOBAL_ORIGIN 100 km away, moved every position
    by 100 km. Now: no heartbeat gap, no reboot; the origin is kept."""
    peer = autopilot(origin=OURS)
    s = session_factory(peer)
    clock = BootClock(peer, s.clock.t)
    s.run(1.0, moving, each=clock)
    assert s.adapter.status().origin.vehicle_origin == OURS
    reset = s.adapter.status().reset_counter
    peer.send(mav2.MAVLink_attitude_message(5, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0))
    peer.send(mav2.MAVLink_gps_global_origin_message(459000000, 100000000, 0, 0))
    s.run(0.5, moving, each=clock)
    # Harder: a consistent fake boot clock over many messages, then the far origin, again.
    for k in range(10):
        peer.send(mav2.MAVLink_attitude_message(5 + 100 * k, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0))
        s.run(0.05, moving, each=clock)
    peer.send(mav2.MAVLink_gps_global_origin_message(459000000, 100000000, 0, 0))
    s.run(1.0, moving, each=clock)
    st = s.adapter.status()
    assert st.origin.vehicle_origin == OURS and st.origin.phase is OriginPhase.ESTABLISHED
    assert st.origin_rejected == 2 and st.reset_counter == reset
    assert st.reboot_claims_ignored == 11 and st.autopilot.reboots == 0
    assert EventKind.AUTOPILOT_REBOOTED not in s.kinds()
    assert {EventKind.ORIGIN_REJECTED, EventKind.REBOOT_CLAIM_IGNORED} <= set(s.kinds())
    assert "only with a reboot" in "".join(m.text for m in peer.of("STATUSTEXT"))  # chunks
    errors = vpe_errors(s)
    assert len(errors) > 20 and max(errors) < 0.5  # every position still right (not 100 km)


def _first_vpe_after(s: Session, n_before: int, limit_s: float, each: Any = None) -> float:
    """Fake seconds from now until a VISION_POSITION_ESTIMATE beyond ``n_before`` arrives."""
    t0 = s.clock.t
    while s.clock.t - t0 < limit_s:
        s.run(0.05, moving, each=each)
        if len(s.peer.of("VISION_POSITION_ESTIMATE")) > n_before:
            return s.clock.t - t0
    return math.inf


def _restart(s: Session, new_origin: GeoPoint | None, gap_s: float = 4.0) -> None:
    """The autopilot goes silent for ``gap_s`` (rebooting) and comes back with a new origin."""
    s.peer_heartbeats = False
    s.run(gap_s, moving)
    assert not s.adapter.status().link_up
    s.peer.origin = (
        None
        if new_origin is None
        else (
            round(new_origin.latitude_deg * 1e7),
            round(new_origin.longitude_deg * 1e7),
            round(new_origin.altitude_m * 1000),
        )
    )
    s.peer.origin_set_by_bridge = False
    s.peer_heartbeats = True
    s._next_hb = s.clock.t


@pytest.mark.parametrize("stream", ["attitude_higher_boot_ms", "heartbeat_only"])
def test_an_autopilot_restart_with_a_new_origin_has_vpe_again_within_5_s(
    session_factory: Any, stream: str
) -> None:
    """Issue 18, point 4: a reboot the bridge did not notice stopped the output for good
    (heartbeat gap, then the vehicle back with a new origin and a higher time_boot_ms: 0 VPE
    for 30 s; an autopilot streaming HEARTBEAT only: 0 VPE for 15 s)."""
    peer = autopilot(origin=OURS)
    s = session_factory(peer, config(peer, origin_timeout_s=1.0))  # the defaults
    clock = BootClock(peer, s.clock.t, boot_ms=2_000)
    clock.on = stream != "heartbeat_only"
    s.run(2.0, moving, each=clock)
    assert s.adapter.status().origin.vehicle_origin == OURS
    _restart(s, THEIRS)
    n = len(peer.of("VISION_POSITION_ESTIMATE"))
    reset = s.adapter.status().reset_counter
    # The new boot has run longer than the old one had: time_boot_ms is *higher*.
    new_clock = BootClock(peer, s.clock.t, boot_ms=30_000)
    new_clock.on = clock.on
    took = _first_vpe_after(s, n, 30.0, each=new_clock)
    assert took <= 5.0, took
    s.run(3.0, moving, each=new_clock)
    st = s.adapter.status()
    assert st.origin.vehicle_origin == THEIRS and st.origin.phase is OriginPhase.ESTABLISHED
    assert st.reset_counter == reset + 1 and EventKind.ORIGIN_CHANGED in s.kinds()
    assert s.kinds().count(EventKind.AUTOPILOT_REBOOTED) == 1 and st.autopilot.reboots == 1
    errors = vpe_errors(s, THEIRS, n)
    assert len(errors) > 25 and max(errors) < 0.5  # relative to the new origin, and right


def test_an_autopilot_restart_without_origin_gets_ours_again_within_5_s(
    session_factory: Any,
) -> None:
    peer = autopilot(origin=None)
    s = session_factory(peer, config(peer, origin_timeout_s=1.0))
    clock = BootClock(peer, s.clock.t, boot_ms=2_000)
    s.run(5.0, moving, each=clock)
    assert peer.origin_set_by_bridge and s.adapter.status().origin.source == "ours"
    _restart(s, None)
    n = len(peer.of("VISION_POSITION_ESTIMATE"))
    sets = len(peer.of("SET_GPS_GLOBAL_ORIGIN"))
    took = _first_vpe_after(s, n, 30.0, each=BootClock(peer, s.clock.t, boot_ms=900))
    assert took <= 5.0, took
    assert peer.origin_set_by_bridge and len(peer.of("SET_GPS_GLOBAL_ORIGIN")) == sets + 1
    assert EventKind.AUTOPILOT_REBOOTED in s.kinds()


@pytest.mark.parametrize("signed", [False, True])
def test_a_far_origin_after_a_real_reboot_is_refused_unless_signed(
    tmp_path: Path, session_factory: Any, signed: bool
) -> None:
    kw: dict[str, Any] = {}
    if signed:
        (tmp_path / "key").write_bytes(KEY)
        kw = {"signing_key_file": str(tmp_path / "key")}
    peer = autopilot(origin=OURS, signing_key=KEY if signed else None)
    s = session_factory(peer, config(peer, **kw))
    clock = BootClock(peer, s.clock.t)
    s.run(2.0, moving, each=clock)
    _restart(s, FAR)
    n = len(peer.of("VISION_POSITION_ESTIMATE"))
    s.run(5.0, moving, each=BootClock(peer, s.clock.t, boot_ms=1_000))
    st = s.adapter.status()
    assert st.autopilot.reboots == 1  # a real reboot (gap + new boot clock) ...
    if signed:  # ... and the autopilot's own, signed origin: taken
        assert st.origin.vehicle_origin == FAR and st.origin_refused == 0
        assert len(peer.of("VISION_POSITION_ESTIMATE")) > n + 30
        return
    # ... but 100 km: refused, CRITICAL, and nothing is sent relative to it
    assert st.origin.vehicle_origin is None and st.origin_refused >= 1
    assert st.origin.phase is not OriginPhase.ESTABLISHED
    assert len(peer.of("VISION_POSITION_ESTIMATE")) == n
    refused = [e for e in s.events if e.kind is EventKind.ORIGIN_REFUSED]
    assert refused and refused[0].severity == 2 and "origin_max_jump_m" in refused[0].text
    crit = [m for m in peer.of("STATUSTEXT") if m.severity == mav2.MAV_SEVERITY_CRITICAL]
    assert crit and "refused" in "".join(m.text for m in crit)
    assert st.origin.phase is not OriginPhase.IDLE  # still asking, for ever


def test_statustext_flood_from_refused_origins_is_rate_limited(session_factory: Any) -> None:
    """Issue 18: 32 refused origins in 2 s became 128 STATUSTEXT packets. Now one global
    limit (2 packets/s, burst 8) and repeats summarised as "(xN)"."""
    peer = autopilot(origin=OURS)
    s = session_factory(peer)
    s.run(1.0, moving)
    before = len(peer.of("STATUSTEXT"))
    for k in range(32):
        peer.send(mav2.MAVLink_gps_global_origin_message(459000000 + k, 100000000, 0, 0))
        s.run(2.0 / 32, moving)
    sent_2s = len(peer.of("STATUSTEXT")) - before
    assert s.adapter.status().origin_rejected == 32
    assert sent_2s <= 8 + 2 * 2  # burst + rate x 2 s (packets, chunks included)
    assert s.kinds().count(EventKind.ORIGIN_REJECTED) == 1  # the service log is spared too
    s.run(12.0, moving)
    texts = peer.of("STATUSTEXT")[before:]
    joined = "".join(m.text for m in texts)
    assert "(x31)" in joined  # the 31 repeats, summarised once
    assert len(texts) <= 8 + 2 * 14
    st = s.adapter.status().statustext
    assert st.offered == 32 and st.summarised == 31 and st.dropped == 0


def test_impostor_flood_from_many_ports_is_rate_limited(session_factory: Any) -> None:
    """Issue 18: the impostor warning was limited per address, so 300 source ports gave 900
    STATUSTEXTs in 6 s. Now: one limit for all, addresses beyond 64 counted as "other"."""
    real = autopilot(origin=OURS)
    s = session_factory(real, config(None))  # udpin: anyone can send to it
    real.addr = s.adapter.link.local_address
    s.run(1.0, moving)
    before = len(real.of("STATUSTEXT"))
    hb = bytearray()
    spoof = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb += spoof.heartbeat_encode(12, 3, 0, 0, 4, 3).pack(spoof)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(300)]
    try:
        for k in range(120):  # 6 s: 300 ports, each sending 3 times
            for sock in socks[(k * 300) // 120 : ((k + 1) * 300) // 120]:
                for _ in range(3):
                    sock.sendto(bytes(hb), s.adapter.link.local_address)
            s.run(0.05, moving)
    finally:
        for sock in socks:
            sock.close()
    st = s.adapter.status()
    assert sum(st.impostors.values()) == 900 and len(st.impostors) == 65  # 64 + "other"
    texts = real.of("STATUSTEXT")[before:]
    assert len(texts) <= 8 + 2 * 6  # packets: burst + 2/s
    reports = [e for e in s.events if e.kind is EventKind.AUTOPILOT_IMPOSTOR]
    assert 1 <= len(reports) <= 2  # the service log too: at most one every 5 s
    assert st.link_up and st.origin.vehicle_origin == OURS


def heartbeat_datagrams(peer: BenchAutopilot) -> list[bytes]:
    """256 HEARTBEAT datagrams as the autopilot sends them (sequence numbers 0..255)."""
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_SUBMARINE, 3, 0, 0, 4, 3)
    return [bytes(msg.pack(mav)) for _ in range(256)]


def test_heartbeat_flood_with_the_autopilot_ids_costs_little(
    tmp_path: Path, session_factory: Any
) -> None:
    """Issue 18: 10k HEARTBEATs/s with the autopilot's ids (from its address): 31 of 80 VPE in
    8 s, handshake failed. On the fake clock: every datagram is read, the output schedule and
    the handshake are untouched, the repeats take the cheap path and are not all logged."""
    peer = autopilot(origin=OURS)
    s = session_factory(peer, tlog_dir=tmp_path)
    flood = heartbeat_datagrams(peer)
    sent = [0]

    def burst(t: float) -> None:  # 500 per 50 ms step: 10 000/s
        if peer.addr is None or peer.sock is None:
            return
        for _ in range(500):
            peer.sock.sendto(flood[sent[0] % 256], peer.addr)
            sent[0] += 1

    s.run(0.05)  # the peer learns our address
    s.run(8.0, moving, each=burst)
    st = s.adapter.status()
    assert st.link_up and st.origin.phase is OriginPhase.ESTABLISHED
    assert EventKind.ORIGIN_FAILED not in s.kinds()
    assert len(peer.of("VISION_POSITION_ESTIMATE")) == pytest.approx(80, abs=2)
    # (almost) none lost in the socket: 500 datagrams between two polls fit its buffer
    assert st.received["HEARTBEAT"] >= 0.95 * sent[0]
    assert st.heartbeats_coalesced >= st.received["HEARTBEAT"] - 8 * HEARTBEAT_LOG_PER_S - 10
    s.adapter.close()
    logged = sum(1 for p in tmp_path.glob("*.tlog") for _ in iter_tlog_records(p))
    assert logged < 8 * (HEARTBEAT_LOG_PER_S + 1) + 3 * 160  # not 40 000 records


FLOODER = r"""
import socket, sys, time
fd, host, port, rate, secs = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
pkts = [bytes.fromhex(h) for h in sys.stdin.read().split()]
sock = socket.socket(fileno=fd)
t0 = time.monotonic(); n = 0
while (now := time.monotonic()) - t0 < secs:
    while n < (now - t0) * rate:
        sock.sendto(pkts[n % len(pkts)], (host, port)); n += 1
    time.sleep(0.0005)
print(n)
"""


@pytest.mark.slow
def test_heartbeat_flood_real_time_keeps_the_output_rate(tmp_path: Path) -> None:
    """The issue's attack on the real clock: a child process sends 10 000 HEARTBEATs/s from
    the autopilot's own socket for 8 s while the adapter runs its 20 Hz loop."""
    peer = autopilot(origin=OURS)
    cfg = config(peer, outputs=(Output.VISION_POSITION_ESTIMATE,), origin_timeout_s=1.0)
    adapter = MavlinkAdapter(cfg, FRAME, tlog_dir=tmp_path)
    assert peer.sock is not None
    try:
        host, port = adapter.link.local_address
        hexes = " ".join(p.hex() for p in heartbeat_datagrams(peer))
        t_start = time.monotonic()
        child = subprocess.Popen(
            [sys.executable, "-c", FLOODER, str(peer.sock.fileno()), host, str(port), "10000", "8"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            pass_fds=(peer.sock.fileno(),),
        )
        assert child.stdin is not None
        child.stdin.write(hexes)
        child.stdin.close()
        next_hb = next_sol = time.monotonic()
        while time.monotonic() < t_start + 8.0:
            now = time.monotonic()
            if now >= next_hb:
                peer.pump(timeout_s=0.0)
                if peer.addr is None:
                    peer.addr = (host, port)
                peer.heartbeat()
                next_hb = now + 1.0
            if now >= next_sol:
                adapter.submit(moving(now))
                next_sol += 0.05
            adapter.poll(max(0.0, min(0.01, next_sol - time.monotonic())))
            peer.pump(timeout_s=0.0)
        assert child.stdout is not None and child.wait(timeout=30) == 0
        out = child.stdout.read()
        st = adapter.status()
        vpe = len(peer.of("VISION_POSITION_ESTIMATE"))
        print(f"flood {out.strip()} heartbeats, VPE {vpe} in 8 s, phase {st.origin.phase.value}")
        assert int(out) > 40_000  # at least 5k/s got out of the child on a loaded machine
        assert st.link_up and st.origin.phase is OriginPhase.ESTABLISHED
        assert vpe >= 0.95 * 80 - 2  # the first ~0.1 s goes to the handshake
    finally:
        adapter.close()
        peer.close()


# ---------------------------------------------------------------- stale input


def test_stale_input_stops(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    cfg = config(peer, stale_after_s=0.5, stale_policy=StalePolicy.STOP)
    s = session_factory(peer, cfg)
    s.run(1.0, moving)
    s.run(1.0)  # the estimator stops
    n = len(peer.of("VISION_POSITION_ESTIMATE")), len(peer.of("GPS_INPUT"))
    s.run(3.0)
    assert (len(peer.of("VISION_POSITION_ESTIMATE")), len(peer.of("GPS_INPUT"))) == n
    st = s.adapter.status()
    assert st.stale and st.solution_age_s == pytest.approx(4.0, abs=0.1)
    assert st.skipped["vision_position_estimate:stale"] > 0
    assert EventKind.STALE in s.kinds()
    assert peer.of("HEARTBEAT")[-1].system_status == mav2.MAV_STATE_CRITICAL
    s.run(0.5, moving)
    assert not s.adapter.status().stale and EventKind.FRESH in s.kinds()


def test_stale_input_inflates_honestly_then_stops(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    cfg = config(
        peer,
        outputs=(Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE, Output.VISION_SPEED_ESTIMATE),
        stale_after_s=0.5,
        stale_policy=StalePolicy.INFLATE,
        stale_growth_mps=1.0,
        stale_max_sigma_m=5.0,
    )
    s = session_factory(peer, cfg)
    s.run(1.0, moving)
    last = moving(s.clock.t)
    s.adapter.submit(last)
    s.run(0.6)  # fresh for 0.5 s, then stale
    n_vse = len(peer.of("VISION_SPEED_ESTIMATE"))
    s.run(7.4)
    assert len(peer.of("VISION_SPEED_ESTIMATE")) == n_vse  # an old velocity is never re-sent
    stale_gps = [
        m
        for m in peer.of("GPS_INPUT")
        if m.time_usec > round((WALL0 + last.t_valid_s - 1000 + 0.5) * 1e6)
    ]
    assert stale_gps, "inflate re-sends"
    for m in stale_gps:
        age = m.time_usec / 1e6 - (WALL0 + last.t_valid_s - 1000.0)
        assert m.horiz_accuracy == pytest.approx(math.sqrt(0.64 + age**2), rel=1e-4)
        assert m.ignore_flags & mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
        assert m.lat == stale_gps[0].lat  # the same position: nothing invented
    assert max(m.horiz_accuracy for m in stale_gps) <= 5.0
    assert stale_gps[-1].satellites_visible == 4  # too uncertain to pass EKF3's GPS checks
    stale_vpe = [
        m for m in peer.of("VISION_POSITION_ESTIMATE") if m.usec > stale_gps[0].time_usec - 1
    ]
    assert all(m.covariance[0] > 0.64 for m in stale_vpe)
    st = s.adapter.status()
    assert st.stale and st.skipped["gps_input:stale_too_uncertain"] > 0
    # sigma reaches 5 m about 5 s after validity: nothing afterwards
    assert stale_gps[-1].time_usec / 1e6 - (WALL0 + last.t_valid_s - 1000) <= 5.0


def test_invalid_fix_is_never_sent(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=OURS))
    s.run(1.0)
    bad = lambda t: NavSolution.from_variances(t, 1.0, 1.0, 1.0, (1.0, 1.0, 0.1), fix_valid=False)  # noqa: E731
    s.run(2.0, bad)
    assert s.peer.of("GPS_INPUT") == [] and s.peer.of("VISION_POSITION_ESTIMATE") == []
    assert s.adapter.status().skipped["gps_input:fix_invalid"] > 0


def test_no_local_origin_until_set(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=THEIRS), origin=None)
    s.run(2.0, moving)
    assert s.peer.of("GPS_INPUT") == [] and s.peer.of("VISION_POSITION_ESTIMATE") == []
    st = s.adapter.status()
    assert st.skipped["gps_input:no_local_origin"] > 0
    assert st.origin.vehicle_origin == THEIRS  # the service may adopt it
    s.adapter.set_local_origin(st.origin.vehicle_origin)
    s.run(1.0, moving)
    assert s.peer.of("GPS_INPUT") and s.peer.of("VISION_POSITION_ESTIMATE")
    assert s.adapter.status().reset_counter == 0  # first origin: not a jump
    s.adapter.set_local_origin(OURS)
    assert s.adapter.status().reset_counter == 1  # an origin change is


def test_submit_rejects_old_and_wrong_input(session_factory: Any) -> None:
    s = session_factory(autopilot(origin=OURS))
    s.adapter.submit(moving(1001.0))
    s.adapter.submit(moving(1000.5))
    assert s.adapter.status().skipped["submit:not_newer"] == 1
    with pytest.raises(TypeError):
        s.adapter.submit((1.0, 2.0))


# ---------------------------------------------------------------- autopilot state, commands


def test_message_intervals_in_microseconds(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    cfg = config(
        peer, request_rates_hz={"ATTITUDE": 10.0, "EKF_STATUS_REPORT": 2.0, "VFR_HUD": 0.0}
    )
    s = session_factory(peer, cfg)
    s.run(1.0)
    cmds = [m for m in peer.of("COMMAND_LONG") if m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [(int(m.param1), m.param2) for m in cmds] == [
        (30, 100_000.0),
        (193, 500_000.0),
        (74, -1.0),
    ]
    assert all((m.target_system, m.target_component) == (1, 1) for m in cmds)
    assert dict(s.adapter.status().message_intervals) == {
        "ATTITUDE": "accepted",
        "EKF_STATUS_REPORT": "accepted",
        "VFR_HUD": "accepted",
    }


def test_unacknowledged_commands_are_retried_with_confirmation(session_factory: Any) -> None:
    peer = autopilot(origin=OURS, ack_commands=False)
    cfg = config(peer, request_rates_hz={"ATTITUDE": 5.0}, command_timeout_s=0.3, command_retries=3)
    s = session_factory(peer, cfg)
    s.run(2.0)
    cmds = [m for m in peer.of("COMMAND_LONG") if m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [m.confirmation for m in cmds] == [0, 1, 2]
    assert s.adapter.status().message_intervals["ATTITUDE"] == "no_ack"


def test_autopilot_state_and_acceptance(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    s = session_factory(peer)
    s.run(1.0, moving)
    peer.send(mav2.MAVLink_attitude_message(12_000, 0.01, -0.02, 1.2, 0, 0, 0))
    peer.send(mav2.MAVLink_vfr_hud_message(0, 0, 69, 0, -2.5, 0))
    peer.send(
        mav2.MAVLink_global_position_int_message(
            12_000, 450000100, 100000200, -2500, -2500, 0, 0, 0, 6900
        )
    )
    flags = mav2.EKF_ATTITUDE | mav2.EKF_POS_HORIZ_REL | mav2.EKF_POS_HORIZ_ABS
    peer.send(mav2.MAVLink_ekf_status_report_message(flags, 0.1, 0.1, 0.1, 0.1, 0.0))
    s.run(0.2, moving)
    st = s.adapter.status()
    assert st.position_accepted is Acceptance.YES and EventKind.POSITION_ACCEPTED in s.kinds()
    assert st.ekf_flags == flags
    a = st.autopilot
    assert a.attitude is not None and a.attitude.yaw_rad == pytest.approx(1.2)
    assert a.depth_from_vfr_hud_m == pytest.approx(2.5) and a.depth_m == pytest.approx(2.5)
    assert a.global_position is not None and a.global_position.heading_deg == pytest.approx(69.0)
    assert a.vehicle_type == mav2.MAV_TYPE_SUBMARINE
    peer.send(
        mav2.MAVLink_ekf_status_report_message(
            mav2.EKF_ATTITUDE | mav2.EKF_CONST_POS_MODE, 0, 0, 0, 0, 0
        )
    )
    s.run(0.2, moving)
    assert s.adapter.status().position_accepted is Acceptance.NO
    assert EventKind.POSITION_NOT_ACCEPTED in s.kinds()
    # Without a heading in the solution, VISION_POSITION_ESTIMATE falls back to ATTITUDE yaw.
    s.adapter.submit(NavSolution.from_variances(s.clock.t + 0.01, 1.0, 1.0, 1.0, (1.0, 1.0, 0.01)))
    s.run(0.2)
    vpe = peer.of("VISION_POSITION_ESTIMATE")[-1]
    assert vpe.yaw == pytest.approx(1.2) and vpe.roll == pytest.approx(0.01)


def test_statustext_both_ways(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    s = session_factory(peer)
    s.run(1.0)
    s.adapter.announce(mav2.MAV_SEVERITY_WARNING, "DVL lost bottom lock")
    long = "navigation degraded: " + "x" * 90
    s.adapter.announce(mav2.MAV_SEVERITY_INFO, long)
    s.run(0.1)
    texts = peer.of("STATUSTEXT")
    assert (texts[0].severity, texts[0].text) == (4, "DVL lost bottom lock")
    assert "".join(m.text for m in texts[1:]) == long and len({m.id for m in texts[1:]}) == 1
    peer.send(
        mav2.MAVLink_statustext_message(mav2.MAV_SEVERITY_CRITICAL, b"EKF3 IMU0 stopped aiding")
    )
    s.run(0.1)
    ev = [e for e in s.events if e.kind is EventKind.STATUSTEXT]
    assert ev and ev[-1].text == "EKF3 IMU0 stopped aiding" and ev[-1].severity == 2
    st = s.adapter.status()
    assert st.last_statustext is not None and st.last_statustext.text == "EKF3 IMU0 stopped aiding"
    with pytest.raises(ValueError):
        s.adapter.announce(12, "bad")


def test_udpin_replies_to_the_autopilot(session_factory: Any) -> None:
    peer = autopilot(origin=OURS)
    s = session_factory(peer, config(None))  # udpin:127.0.0.1:0
    peer.addr = s.adapter.link.local_address
    s.run(2.0, moving)
    assert s.adapter.status().link_up
    assert peer.of("HEARTBEAT") and peer.of("VISION_POSITION_ESTIMATE")


# ---------------------------------------------------------------- tlog and signing


def test_tlog_holds_every_message_and_pymavlink_reads_it(
    tmp_path: Path, session_factory: Any
) -> None:
    s = session_factory(autopilot(origin=None), tlog_dir=tmp_path)
    s.run(4.0, moving)
    st = s.adapter.status()
    s.adapter.close()
    assert st.tlog_path is not None
    script = (
        "import json,sys,collections\nfrom pymavlink import mavutil\n"
        "m=mavutil.mavlink_connection(sys.argv[1]);c=collections.Counter()\n"
        "while True:\n  x=m.recv_match()\n  if x is None: break\n"
        "  c[x.get_type()+'@'+str(x.get_srcSystem())+'/'+str(x.get_srcComponent())]+=1\n"
        "print(json.dumps(c))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", script, st.tlog_path],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    counts = json.loads(res.stdout)
    sent = {f"{k}@1/197": v for k, v in st.sent.items()}
    received = {f"{k}@1/1": v for k, v in st.received.items()}
    assert counts == {**sent, **received}
    assert "SET_GPS_GLOBAL_ORIGIN@1/197" in counts and "GPS_GLOBAL_ORIGIN@1/1" in counts


def test_signing_with_a_signed_peer(tmp_path: Path, session_factory: Any) -> None:
    key_file = tmp_path / "key"
    key_file.write_text(KEY.hex())
    peer = autopilot(origin=OURS, signing_key=KEY)  # verifies ours, rejects unsigned
    s = session_factory(peer, config(peer, signing_key_file=str(key_file)))
    s.run(2.0, moving)
    st = s.adapter.status()
    assert st.signing and st.link_up and st.origin.phase is OriginPhase.ESTABLISHED
    assert peer.of("VISION_POSITION_ESTIMATE") and peer.bad == 0
    assert peer.mav.signing.goodsig_count > 10 and peer.mav.signing.badsig_count == 0


@pytest.mark.parametrize("peer_key, sign", [(None, False), (bytes(32), True)])
def test_signing_rejects_unsigned_and_wrongly_signed(
    tmp_path: Path, session_factory: Any, peer_key: bytes | None, sign: bool
) -> None:
    key_file = tmp_path / "key"
    key_file.write_bytes(KEY)
    peer = autopilot(origin=OURS, signing_key=peer_key, sign=sign)
    s = session_factory(peer, config(peer, signing_key_file=str(key_file)))
    s.run(2.0, moving)
    st = s.adapter.status()
    assert not st.link_up and st.signature_rejected > 0
    assert st.received == {} and peer.of("VISION_POSITION_ESTIMATE") == []


def test_signing_accept_unsigned_takes_only_what_ardupilot_takes(
    tmp_path: Path, session_factory: Any
) -> None:
    """ArduPilot's accept_unsigned_callback lets through RADIO_STATUS and RADIO (from radios
    that cannot sign) and nothing else; so does ours: an unsigned "autopilot" (a spoofer on a
    shared network) never brings the link up, whatever signing_accept_unsigned says."""
    key_file = tmp_path / "key"
    key_file.write_text("a passphrase")  # MAVProxy style: key = sha256(passphrase)
    unsigned = autopilot(origin=OURS)
    s = session_factory(
        unsigned, config(unsigned, signing_key_file=str(key_file), signing_accept_unsigned=True)
    )
    s.run(0.5, moving)
    for _ in range(3):
        unsigned.send(mav2.MAVLink_radio_status_message(200, 190, 100, 50, 40, 0, 0))
    s.run(2.0, moving)
    st = s.adapter.status()
    assert not st.link_up and st.signature_rejected > 0
    assert st.received.get("HEARTBEAT", 0) == 0 and st.received["RADIO_STATUS"] == 3
    assert unsigned.of("VISION_POSITION_ESTIMATE") == []
    wrong = autopilot(origin=OURS, signing_key=bytes(32))
    w = session_factory(
        wrong, config(wrong, signing_key_file=str(key_file), signing_accept_unsigned=True)
    )
    w.run(2.0, moving)
    assert not w.adapter.status().link_up and w.adapter.status().signature_rejected > 0


# ---------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"system_id": 255}, "system_id"),
        ({"system_id": 0}, "system_id"),
        ({"component_id": 1, "system_id": 1}, "component_id"),
        ({"rates_hz": {Output.GPS_INPUT: 0.0}}, "rates_hz.gps_input"),
        (
            {"rates_hz": {Output.VISION_POSITION_ESTIMATE: 80.0}},
            "rates_hz.vision_position_estimate",
        ),
        ({"stale_after_s": -1.0}, "stale_after_s"),
        ({"gps_satellites_ok": 5}, "gps_satellites_ok"),
        ({"gps_satellites_poor": 6}, "gps_satellites_poor"),
        ({"request_rates_hz": {"NOT_A_MESSAGE": 1.0}}, "request_rates_hz.NOT_A_MESSAGE"),
        ({"connection": "udpout:nowhere"}, "connection"),
        ({"outputs": (Output.GPS_INPUT, Output.GPS_INPUT)}, "outputs"),
    ],
)
def test_config_errors_name_the_key(kw: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        MavlinkConfig(**kw)


def test_config_from_mapping() -> None:
    cfg = MavlinkConfig.from_mapping(
        {
            "connection": "udpin:0.0.0.0:14551",
            "outputs": ["gps_input", "vision_speed_estimate"],
            "rates_hz": {"gps_input": 4},
            "stale_policy": "inflate",
        }
    )
    assert cfg.outputs == (Output.GPS_INPUT, Output.VISION_SPEED_ESTIMATE)
    assert (
        cfg.rates_hz[Output.GPS_INPUT] == 4.0
        and cfg.rates_hz[Output.VISION_POSITION_ESTIMATE] == 10.0
    )
    assert cfg.stale_policy is StalePolicy.INFLATE
    with pytest.raises(ConfigError, match=r"mavlink\.rate_hz: unknown key"):
        MavlinkConfig.from_mapping({"rate_hz": 5})
    with pytest.raises(ConfigError, match="stale_policy"):
        MavlinkConfig.from_mapping({"stale_policy": "guess"})
    with pytest.raises(ConfigError, match=r"mavlink\.outputs"):
        MavlinkConfig.from_mapping({"outputs": ["odometry"]})


def test_signing_key_file_errors(tmp_path: Path) -> None:
    cfg = config(None, signing_key_file=str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="signing_key_file"):
        MavlinkAdapter(cfg, FRAME)
    (tmp_path / "empty").write_text("  \n")
    with pytest.raises(ConfigError, match="empty"):
        MavlinkAdapter(config(None, signing_key_file=str(tmp_path / "empty")), FRAME)


# ---------------------------------------------------------------- bad input


def _autopilot_packets() -> list[bytes]:
    out: list[bytes] = []

    class Sink:
        def write(self, b: bytes) -> None:
            out.append(bytes(b))

    ap = mav2.MAVLink(Sink(), srcSystem=1, srcComponent=1)
    ap.send(mav2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3))
    ap.send(mav2.MAVLink_gps_global_origin_message(450000000, 100000000, 0, 0))
    ap.send(mav2.MAVLink_statustext_message(4, b"x" * 50, 3, 0))
    ap.send(mav2.MAVLink_ekf_status_report_message(24, 0.1, 0.1, 0.1, 0.1, 0.0))
    ap.send(mav2.MAVLink_command_ack_message(511, 0, 0, 0, 1, 197))
    ap.send(mav2.MAVLink_attitude_message(5, math.nan, 0.0, math.inf, 0, 0, 0))
    ap.send(mav2.MAVLink_gps_global_origin_message(2_000_000_000, 0, 0, 0))  # lat out of range
    return out


PACKETS = _autopilot_packets()
HEARTBEAT = PACKETS[0]


@settings(max_examples=250, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=300),
            st.tuples(
                st.sampled_from(PACKETS),
                st.integers(min_value=0, max_value=300),
                st.integers(min_value=0, max_value=255),
                st.integers(min_value=1, max_value=300),
            ).map(lambda t: t[0][: t[3]][: t[1]] + bytes([t[2]]) + t[0][t[1] + 1 :]),
            st.sampled_from(PACKETS),
        ),
        max_size=8,
    )
)
def test_garbage_never_raises_and_datagrams_resync(datagrams: list[bytes]) -> None:
    link = MemoryLink()
    clock = FakeClock()
    adapter = MavlinkAdapter(config(None), FRAME, clock=clock, wall_clock=lambda: WALL0, link=link)
    for d in datagrams:
        link.inbox.append(d)
        clock.t += 0.05
        adapter.poll(0.0)
        adapter.submit(moving(clock.t))
    link.inbox.append(HEARTBEAT)  # whatever came before, a whole datagram is understood
    clock.t += 0.05
    adapter.poll(0.0)
    st_ = adapter.status()
    assert st_.link_up and st_.received["HEARTBEAT"] >= 1
    adapter.close()
