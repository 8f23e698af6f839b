"""The MAVLink adapter's policy objects, driven with explicit times and no socket.

Each object is what :class:`~companion.mavlink.adapter.MavlinkAdapter` wires to its link: the
output scheduler (rates, early-send window, stale policy), the link watch (heartbeats, link
loss), the command queue (retries), the peer guard (ids, pinning, impostors, signatures) and
the parser reset. The origin handshake has its own file (``test_mavlink_origin.py``); here it
is driven through a link loss as the adapter drives it.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.autopilot import Attitude
from companion.mavlink.commands import CommandQueue
from companion.mavlink.config import MavlinkConfig, Output, PosErrRule, StalePolicy
from companion.mavlink.events import EventKind, EventThrottle
from companion.mavlink.geo import VehicleFrame
from companion.mavlink.liveness import LinkWatch
from companion.mavlink.messages import NavSolution, ardupilot_errors
from companion.mavlink.origin import OriginAction, OriginHandshake, OriginPhase
from companion.mavlink.peer import (
    MAX_IMPOSTOR_ADDRESSES,
    PeerGuard,
    Verdict,
)
from companion.mavlink.schedule import Composed, OutputContext, OutputScheduler
from companion.mavlink.wire import (
    PARSER_FIELDS,
    check_parser,
    drop_partial_packet,
    new_mavlink,
)
from drivers.errors import ConfigError
from drivers.geodesy import GeoPoint, LocalFrame

ORIGIN = GeoPoint(45.0, 10.0, 0.0)
FRAME = LocalFrame(ORIGIN)
COV = ((0.25, 0.0, 0.0), (0.0, 0.25, 0.0), (0.0, 0.0, 0.01))
VPE, GPS, VSE = (
    Output.VISION_POSITION_ESTIMATE,
    Output.GPS_INPUT,
    Output.VISION_SPEED_ESTIMATE,
)
UNIX0 = 1_700_000_000.0


def sol(t: float, *, down: float | None = 2.0, **kw: Any) -> NavSolution:
    return NavSolution(t, 1.0, 2.0, down, COV, **kw)


def ctx(**kw: Any) -> OutputContext:
    base: dict[str, Any] = {
        "link_up": True,
        "frame": FRAME,
        "vehicle_frame": VehicleFrame(FRAME, ORIGIN),
        "autopilot_depth_m": None,
        "attitude": None,
        "reset_counter": 0,
    }
    return OutputContext(**{**base, **kw})


def scheduler(clock: list[float] | None = None, **cfg: Any) -> OutputScheduler:
    wall = clock if clock is not None else [UNIX0]
    return OutputScheduler(MavlinkConfig(**cfg), wall_clock=lambda: wall[0])


def send_due(s: OutputScheduler, now: float, submitted: bool = False) -> list[Output | str]:
    """What the adapter's shell does: compose each due output and report it sent."""
    s.update(now)
    done: list[Output | str] = []
    for out in s.due(now, submitted=submitted):
        c = s.compose(out, now, ctx())
        if isinstance(c, Composed):
            s.sent(c, now, 60)
            done.append(out)
        else:
            s.not_sent(out, c)
            done.append(f"{out.value}:{c}")
    return done


# ---------------------------------------------------------------------- output scheduler


def test_each_output_at_its_rate_and_never_the_same_solution_twice() -> None:
    s = scheduler(outputs=(VPE, GPS), rates_hz={VPE: 8.0, GPS: 4.0})  # times exact in binary
    assert s.due(0.0) == []  # nothing before a solution
    assert s.submit(sol(0.0))
    assert send_due(s, 0.0, submitted=True) == [VPE, GPS]
    # From poll, an output goes out only once it is due, and only a new solution.
    assert s.due(0.0625) == []
    assert send_due(s, 0.125) == ["vision_position_estimate:not_new"]
    assert s.skipped == {}  # not_new is not a skip
    # GPS_INPUT (due at 0.25) goes early by one solution interval (half its period) ...
    assert s.submit(sol(0.125))
    assert send_due(s, 0.125, submitted=True) == [VPE, GPS]
    # ... and is next due at 0.5, so not with the solution of 0.25.
    assert s.submit(sol(0.25))
    assert send_due(s, 0.25, submitted=True) == [VPE]
    assert s.submit(sol(0.375))
    assert send_due(s, 0.375, submitted=True) == [VPE, GPS]


def test_early_send_window_for_a_submitted_solution() -> None:
    s = scheduler(outputs=(VPE,))  # period 0.1 s
    s.submit(sol(0.0))
    send_due(s, 0.0, submitted=True)  # next due at 0.1
    s.submit(sol(0.01))
    # One interval (0.01 s) is below 20 % of a period: 0.02 s early at most.
    assert s.due(0.079, submitted=True) == []
    assert s.due(0.08, submitted=True) == [VPE]
    assert s.due(0.08) == []  # from poll: never early
    # Solutions 0.08 s apart: the window grows to 50 % of a period, no more.
    s2 = scheduler(outputs=(VPE,))
    for k in range(4):
        s2.submit(sol(0.08 * k))
    send_due(s2, 0.24, submitted=True)  # next due at 0.34
    s2.submit(sol(0.32))
    assert s2.due(0.26, submitted=True) == []
    assert s2.due(0.29, submitted=True) == [VPE]


def test_next_send_never_closer_than_half_a_period_after_a_late_one() -> None:
    s = scheduler(outputs=(VPE,))
    s.submit(sol(0.0))
    send_due(s, 0.0)
    s.submit(sol(0.3))
    send_due(s, 0.3)  # late: due was 0.1; the next is max(0.2, 0.35)
    s.submit(sol(0.34))
    assert s.due(0.34) == []
    assert s.due(0.35) == [VPE]


def test_older_solutions_are_refused_and_counted() -> None:
    s = scheduler()
    assert s.submit(sol(1.0))
    assert not s.submit(sol(1.0)) and not s.submit(sol(0.5))
    assert s.skipped["submit:not_newer"] == 2 and s.latest is not None
    assert s.latest.t_valid_s == 1.0


def test_invalid_fix_and_link_down_are_counted_once_per_solution() -> None:
    s = scheduler(outputs=(VPE,))
    s.submit(sol(0.0, fix_valid=False))
    s.update(0.0)
    for now in (0.0, 0.1, 0.2):
        for out in s.due(now):
            reason = s.compose(out, now, ctx())
            assert reason == "fix_invalid"
            s.not_sent(out, reason)
    assert s.skipped == {"vision_position_estimate:fix_invalid": 1}
    s.submit(sol(0.3))
    assert s.compose(VPE, 0.3, ctx(link_up=False)) == "link_down"


def test_stale_stop_sends_nothing_and_reports_both_ways() -> None:
    s = scheduler(outputs=(VPE,), stale_after_s=0.5)
    s.submit(sol(0.0))
    assert s.update(0.4) is None and send_due(s, 0.4) == [VPE]
    ev = s.update(0.6)
    assert ev is not None and ev.kind is EventKind.STALE and "policy stop" in ev.text
    assert s.stale and s.compose(VPE, 0.6, ctx()) == "stale"
    assert s.update(0.7) is None  # reported once
    s.submit(sol(0.8))
    ev = s.update(0.8)
    assert ev is not None and ev.kind is EventKind.FRESH and not s.stale


def test_stale_inflate_is_a_statement_about_now_until_too_uncertain() -> None:
    wall = [UNIX0]
    s = scheduler(
        wall,
        outputs=(VPE, VSE),
        stale_after_s=0.5,
        stale_policy=StalePolicy.INFLATE,
        stale_growth_mps=1.0,
        stale_max_sigma_m=3.0,
    )
    s.submit(sol(0.0, velocity_ned_mps=(0.1, 0.0, 0.0), velocity_variance_ned_m2s2=(0.01,) * 3))
    s.update(2.0)
    c = s.compose(VPE, 2.0, ctx())
    assert isinstance(c, Composed) and not c.fresh
    assert c.message.usec == int(UNIX0 * 1e6)  # now, not the solution's time
    # sigma grows to sqrt(0.25 + (1.0 * 2.0)**2) m, and that is what ArduPilot reads.
    pos_err, _ = ardupilot_errors(c.message.covariance, PosErrRule.CBRT)
    assert pos_err == pytest.approx(math.sqrt(4.25), rel=1e-3)
    assert s.compose(VSE, 2.0, ctx()) == "stale"  # an old velocity is not sent
    s.sent(c, 2.0, 60)
    assert s.latency_s == (None, None, None)  # an inflated re-send has no latency
    s.update(4.0)
    assert s.compose(VPE, 4.0, ctx()) == "stale_too_uncertain"


def test_fresh_sends_record_latency_and_the_delay_parameters() -> None:
    wall = [UNIX0]
    s = scheduler(wall, outputs=(VPE, GPS))
    for k in range(5):
        t = 0.2 * k
        s.submit(sol(t))
        wall[0] = UNIX0 + t + 0.05
        for out in s.due(t + 0.05, submitted=True):
            c = s.compose(out, t + 0.05, ctx())
            assert isinstance(c, Composed) and c.fresh
            assert c.age_s == pytest.approx(0.05)
            s.sent(c, t + 0.05, 60)
    last, lo, hi = s.latency_s
    assert last == pytest.approx(0.05) and lo == pytest.approx(0.05) and hi == pytest.approx(0.05)
    stats = s.latency_stats()
    assert set(stats) == {"vision_position_estimate", "gps_input"}
    assert stats["gps_input"].n == 5
    assert set(s.recommended_params()) == {"VISO_DELAY_MS", "GPS1_DELAY_MS"}


def test_vision_position_needs_the_vehicle_origin_and_a_depth() -> None:
    s = scheduler(outputs=(VPE, VSE, GPS))
    s.submit(sol(0.0, down=None))
    s.update(0.0)
    assert s.compose(VPE, 0.0, ctx(vehicle_frame=None)) == "no_vehicle_origin"
    assert s.compose(VPE, 0.0, ctx()) == "no_depth"
    assert s.compose(VSE, 0.0, ctx()) == "no_velocity"
    assert s.compose(GPS, 0.0, ctx(frame=None)) == "no_local_origin"
    att = Attitude(0.1, -0.2, 1.0, 5000, 0.0)
    c = s.compose(VPE, 0.5, ctx(autopilot_depth_m=7.5, attitude=att))
    assert isinstance(c, Composed)
    assert c.message.z == pytest.approx(7.5)  # the autopilot's depth
    assert (c.message.roll, c.message.pitch) == pytest.approx((0.1, -0.2))
    old = s.compose(VPE, 1.5, ctx(autopilot_depth_m=7.5, attitude=att))
    assert isinstance(old, Composed) and (old.message.roll, old.message.pitch) == (0.0, 0.0)


def test_heartbeat_state_follows_what_goes_out() -> None:
    s = scheduler(outputs=(VPE,))
    assert s.heartbeat_state(0.0) == mav2.MAV_STATE_STANDBY
    s.submit(sol(0.0))
    send_due(s, 0.0)
    assert s.sending_positions(1.9) and s.heartbeat_state(0.1) == mav2.MAV_STATE_ACTIVE
    assert not s.sending_positions(2.0)
    s.submit(sol(0.2, fix_valid=False))
    assert s.heartbeat_state(0.2) == mav2.MAV_STATE_CRITICAL


# ---------------------------------------------------------------------- link watch


def test_link_comes_up_with_a_heartbeat_and_is_lost_after_the_timeout() -> None:
    w = LinkWatch(heartbeat_timeout_s=3.0, heartbeat_rate_hz=1.0, log_per_s=5.0)
    assert not w.up and w.age_s(1.0) is None and w.check(100.0) is None
    assert w.heard(1.0) and w.up
    assert not w.heard(2.0)  # already up
    assert w.check(5.0) is None  # 3.0 s of silence: not more than the timeout
    assert w.check(5.5) == pytest.approx(3.5) and not w.up
    assert w.check(9.0) is None  # lost once
    assert w.heard(9.0) and w.age_s(9.5) == pytest.approx(0.5)


def test_our_heartbeat_cadence_does_not_burst_after_a_late_poll() -> None:
    w = LinkWatch(heartbeat_timeout_s=3.0, heartbeat_rate_hz=1.0, log_per_s=5.0)
    assert w.heartbeat_due(0.0)
    assert not w.heartbeat_due(0.99) and w.heartbeat_due(1.0)
    assert w.heartbeat_due(4.2)  # late: the next is at max(3.0, 4.7), not at once
    assert not w.heartbeat_due(4.6) and w.heartbeat_due(4.7)


def test_repeated_heartbeats_are_logged_at_most_log_per_s() -> None:
    w = LinkWatch(heartbeat_timeout_s=3.0, heartbeat_rate_hz=1.0, log_per_s=5.0)
    logged = [w.log_repeat(k * 0.01) for k in range(100)]  # 100 in 1 s
    assert sum(logged) == 5 and w.coalesced == 95
    assert not w.log_repeat(2.0, logging=False) and w.coalesced == 96


def test_a_link_loss_restarts_the_origin_handshake() -> None:
    w = LinkWatch(heartbeat_timeout_s=3.0, heartbeat_rate_hz=1.0, log_per_s=5.0)
    h = OriginHandshake(ORIGIN, timeout_s=1.0, retries=3, may_set=True, tolerance_m=0.05)
    assert w.heard(0.0)
    assert h.start(0.0) == [OriginAction.REQUEST]
    h.on_origin(0.2, ORIGIN)
    assert h.phase is OriginPhase.ESTABLISHED
    silent = w.check(4.0)
    assert silent is not None
    h.link_lost()
    assert h.phase is OriginPhase.IDLE and h.tick(5.0) == []
    assert w.heard(6.0)
    assert h.start(6.0) == [OriginAction.REQUEST]  # the vehicle may have rebooted unseen


# ---------------------------------------------------------------------- command queue


def _queue() -> CommandQueue:
    q = CommandQueue(retries=3, timeout_s=1.0, system_id=1)
    q.request_intervals((1, 1), {"ATTITUDE": 10.0, "EKF_STATUS_REPORT": 2.0})
    return q


def test_commands_are_retried_with_confirmation_then_given_up() -> None:
    q = _queue()
    assert q.results == {"ATTITUDE": "pending", "EKF_STATUS_REPORT": "pending"}
    sent = [(t, m) for t in (0.0, 0.5, 1.0, 2.0, 3.0) for m in q.due(t)]
    assert [t for t, _ in sent] == [0.0, 1.0, 2.0, 3.0]
    first = [m for t, m in sent if t < 3.0]
    assert [m.confirmation for m in first] == [0, 1, 2]
    assert {m.param1 for m in first} == {mav2.MAVLINK_MSG_ID_ATTITUDE}
    assert q.results["ATTITUDE"] == "no_ack"  # three tries, no answer
    assert sent[-1][1].param1 == mav2.MAVLINK_MSG_ID_EKF_STATUS_REPORT
    assert sent[-1][1].confirmation == 0


def test_an_ack_settles_the_command_and_lets_the_next_go() -> None:
    q = _queue()
    (first,) = q.due(0.0)
    assert first.param1 == mav2.MAVLINK_MSG_ID_ATTITUDE
    cmd = mav2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert q.on_ack(7, cmd, mav2.MAV_RESULT_ACCEPTED, 0.1) is None  # for another system
    assert q.on_ack(1, cmd + 1, mav2.MAV_RESULT_ACCEPTED, 0.1) is None  # another command
    ev = q.on_ack(1, cmd, mav2.MAV_RESULT_DENIED, 0.2)
    assert ev is not None and ev.kind is EventKind.COMMAND_RESULT
    assert ev.text == "SET_MESSAGE_INTERVAL ATTITUDE: MAV_RESULT_DENIED"
    assert q.results["ATTITUDE"] == "denied"
    (nxt,) = q.due(0.2)
    assert nxt.param1 == mav2.MAVLINK_MSG_ID_EKF_STATUS_REPORT
    q.clear()
    assert q.due(5.0) == [] and q.results["EKF_STATUS_REPORT"] == "pending"


# ---------------------------------------------------------------------- peer guard

OWN, AP = (1, 197), (1, 1)
HERE, THERE = ("127.0.0.1", 14550), ("127.0.0.1", 40000)


def _guard(datagrams: bool = True, signing: bool = False) -> PeerGuard:
    return PeerGuard(OWN, AP, datagrams=datagrams, signing=signing)


def test_only_the_autopilot_ids_count() -> None:
    g = _guard(datagrams=False)
    assert g.admit("HEARTBEAT", OWN, None, 0.0).verdict is Verdict.OWN_ECHO
    assert g.admit("HEARTBEAT", (255, 190), None, 0.0).verdict is Verdict.FOREIGN
    gcs = g.admit("HEARTBEAT", AP, None, 0.0, autopilot_type=mav2.MAV_AUTOPILOT_INVALID)
    assert gcs.verdict is Verdict.FOREIGN
    ap = g.admit("HEARTBEAT", AP, None, 0.0, autopilot_type=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert ap.verdict is Verdict.ACCEPT
    assert g.admit("ATTITUDE", AP, None, 0.0).verdict is Verdict.ACCEPT  # streams: no pin
    assert (g.own_echoes, g.ignored_foreign, g.pinned) == (1, 2, None)


def test_the_first_heartbeat_pins_the_autopilot_and_others_are_impostors() -> None:
    g = _guard()
    assert g.admit("ATTITUDE", AP, HERE, 0.0).verdict is Verdict.FOREIGN  # before a heartbeat
    assert g.admit("HEARTBEAT", AP, HERE, 0.1).verdict is Verdict.PIN
    assert g.pinned == HERE
    assert g.admit("ATTITUDE", AP, HERE, 0.2).verdict is Verdict.ACCEPT
    first = g.admit("HEARTBEAT", AP, THERE, 0.3)
    assert first.verdict is Verdict.IMPOSTOR and first.report is not None
    assert first.report == (
        "MAVLink impostor: 127.0.0.1:40000 claims autopilot 1/1 (1 packets, last HEARTBEAT); "
        "ignored, the autopilot is 127.0.0.1:14550"
    )
    again = g.admit("ATTITUDE", AP, THERE, 30.0)
    assert again.verdict is Verdict.IMPOSTOR and again.report is None  # once a minute
    assert g.admit("ATTITUDE", AP, THERE, 60.3).report is not None
    assert g.impostors == {"127.0.0.1:40000": 3}
    g.link_lost()  # silent autopilot: the pin goes; it may come back from another port
    assert g.pinned is None
    assert g.admit("HEARTBEAT", AP, THERE, 70.0).verdict is Verdict.PIN


def test_impostor_reports_are_rate_limited_in_all_and_addresses_capped() -> None:
    g = _guard()
    g.admit("HEARTBEAT", AP, HERE, 0.0)
    reports = [
        g.admit("HEARTBEAT", AP, ("10.0.0.9", 1000 + k), 1.0 + k * 0.01).report
        for k in range(MAX_IMPOSTOR_ADDRESSES + 10)
    ]
    assert sum(r is not None for r in reports) == 1  # at most one per 5 s, whoever sends
    assert len(g.impostors) == MAX_IMPOSTOR_ADDRESSES + 1 and g.impostors["other"] == 10
    late = g.admit("HEARTBEAT", AP, ("10.0.0.9", 5000), 7.0).report
    assert late is not None and f"{MAX_IMPOSTOR_ADDRESSES} other addresses" in late


def test_signature_decisions() -> None:
    signed = _guard(signing=True)
    assert not signed.signature_ok(marked_signed=True, verified=False)
    assert signed.signature_ok(marked_signed=True, verified=True)
    assert signed.signature_ok(marked_signed=False, verified=False)  # pymavlink's own check
    assert _guard().signature_ok(marked_signed=True, verified=False)  # not a signed link
    signed.unreadable("Signature check failed")
    signed.unreadable("Bad prefix")
    assert (signed.signature_rejected, signed.bad_data) == (2, 1)


class _Buffer:
    def __init__(self) -> None:
        self.data = b""

    def write(self, buf: bytes) -> None:
        self.data = bytes(buf)


def _heartbeat_bytes(seq: int, system_status: int = 4) -> bytes:
    out = _Buffer()
    mav = mav2.MAVLink(out, srcSystem=AP[0], srcComponent=AP[1])
    mav.seq = seq
    mav.send(
        mav2.MAVLink_heartbeat_message(
            mav2.MAV_TYPE_SUBMARINE, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, system_status, 3
        )
    )
    return out.data


def test_the_cheap_path_takes_only_the_same_heartbeat_from_the_pin() -> None:
    g = _guard()
    first = _heartbeat_bytes(0)
    assert not g.repeated_heartbeat(first, HERE)  # nothing remembered yet
    g.admit("HEARTBEAT", AP, HERE, 0.0)
    g.remember_heartbeat(first, messages=1, link_up=True)
    assert g.repeated_heartbeat(_heartbeat_bytes(1), HERE)  # another sequence number
    assert not g.repeated_heartbeat(_heartbeat_bytes(2), THERE)  # not from the pin
    assert not g.repeated_heartbeat(_heartbeat_bytes(3, system_status=5), HERE)  # differs
    torn = bytearray(_heartbeat_bytes(4))
    torn[-1] ^= 0xFF
    assert not g.repeated_heartbeat(bytes(torn), HERE)  # bad CRC: the full path says so
    g.link_lost()
    assert not g.repeated_heartbeat(_heartbeat_bytes(5), HERE)
    signed = _guard(signing=True)
    signed.remember_heartbeat(first, messages=1, link_up=True)
    assert not signed.repeated_heartbeat(_heartbeat_bytes(6), None)


# ---------------------------------------------------------------------- events, parser


def test_a_repeatable_event_is_throttled_and_says_how_many_were_held() -> None:
    t = EventThrottle(repeat_s=10.0)
    assert t.offer(EventKind.ORIGIN_REFUSED, 0.0, "far") is not None
    assert t.offer(EventKind.ORIGIN_REFUSED, 5.0, "far") is None
    assert t.offer(EventKind.ORIGIN_REJECTED, 5.0, "other kind") is not None
    ev = t.offer(EventKind.ORIGIN_REFUSED, 10.0, "far", 2)
    assert ev is not None and ev.text == "far (1 more since the last report)"
    assert ev.severity == 2


def test_the_parser_reset_drops_a_torn_packet() -> None:
    mav = new_mavlink(_Buffer(), 1, 197)
    whole = _heartbeat_bytes(0)
    assert mav.parse_buffer(whole[:10]) is None and mav.buf_len() == 10
    drop_partial_packet(mav)
    assert mav.buf_len() == 0
    (m,) = mav.parse_buffer(whole) or []
    assert m.get_type() == "HEARTBEAT"


@pytest.mark.parametrize("field", sorted(PARSER_FIELDS))
def test_a_pymavlink_without_the_parser_fields_is_a_clear_error(field: str) -> None:
    mav = mav2.MAVLink(_Buffer(), srcSystem=1, srcComponent=197)
    delattr(mav, field)
    with pytest.raises(ConfigError, match=f"pymavlink .*{field}.*checked with pymavlink"):
        check_parser(mav)


def test_signing_setup() -> None:
    mav = new_mavlink(
        _Buffer(), 1, 197, signing_key=b"k" * 32, signing_link_id=3, wall_clock=lambda: 1.5e9
    )
    s = mav.signing
    assert s.sign_outgoing and s.link_id == 3 and s.secret_key == b"k" * 32
    assert s.timestamp == math.floor((1.5e9 - 1420070400) * 100_000)
    assert s.allow_unsigned_callback is None
