"""The EKF-origin handshake state machine, driven with explicit times."""

from __future__ import annotations

import itertools

import pytest

from companion.mavlink.origin import (
    RETRY_MAX_S,
    OriginAction,
    OriginHandshake,
    OriginPhase,
    OriginUpdate,
    same_origin,
)
from drivers.geodesy import GeoPoint

OURS = GeoPoint(45.0, 10.0, 0.0)
THEIRS = GeoPoint(45.0003, 10.0, 0.0)  # ~33 m north of ours
R, S = OriginAction.REQUEST, OriginAction.SET


def machine(local: GeoPoint | None = OURS, may_set: bool = True) -> OriginHandshake:
    return OriginHandshake(local, timeout_s=1.0, retries=3, may_set=may_set, tolerance_m=0.05)


def run(
    h: OriginHandshake, start: float, end: float, dt: float = 0.1
) -> list[tuple[float, OriginAction]]:
    out = []
    steps = round((end - start) / dt)
    for k in range(1, steps + 1):
        t = start + k * dt
        out += [(round(t, 6), a) for a in h.tick(t)]
    return out


def test_vehicle_with_origin_is_used_and_never_set() -> None:
    h = machine()
    assert h.phase is OriginPhase.IDLE and h.tick(5.0) == []
    assert h.start(0.0) == [R]
    assert run(h, 0.0, 0.5) == []
    assert h.on_origin(0.5, THEIRS) is OriginUpdate.NEW
    assert h.phase is OriginPhase.ESTABLISHED and h.vehicle_origin == THEIRS
    assert run(h, 0.5, 30.0) == []  # established: nothing more, and never a SET
    st = h.status()
    assert st.source == "vehicle" and st.mismatch
    assert st.horizontal_offset_m == pytest.approx(33.3, abs=0.2)
    assert st.sets_sent == 0


def test_vehicle_without_origin_gets_ours_after_retries() -> None:
    h = machine()
    h.start(0.0)
    actions = run(h, 0.0, 3.05)
    # Two more requests 1 s apart, then (after the third timeout) SET + read-back request.
    assert actions == [(1.0, R), (2.0, R), (3.0, S), (3.0, R)]
    assert h.phase is OriginPhase.SETTING
    assert h.on_origin(3.2, GeoPoint(45.0, 10.0, 0.0)) is OriginUpdate.NEW
    st = h.status()
    assert st.phase is OriginPhase.ESTABLISHED and st.source == "ours" and not st.mismatch
    assert (st.requests_sent, st.sets_sent) == (4, 1)


def test_no_readback_fails_and_keeps_trying_with_backoff_for_ever() -> None:
    """FAILED is not terminal (issue 18): the same origin and a request go out again after
    2, 4, 8 ... s, at most RETRY_MAX_S apart, for as long as nothing comes back."""
    h = machine()
    h.start(0.0)
    actions = run(h, 0.0, 600.0)
    sets = [t for t, a in actions if a is S]
    assert sets[:3] == [3.0, 4.0, 5.0]  # the first round
    assert h.phase is OriginPhase.FAILED
    assert sets[3:7] == [8.0, 12.0, 20.0, 36.0]  # back-off from 2 x timeout, doubling
    gaps = [b - a for a, b in itertools.pairwise(sets[6:])]
    assert gaps and all(g == pytest.approx(RETRY_MAX_S) for g in gaps)  # capped, never ending
    assert sets[-1] > 600.0 - RETRY_MAX_S - 0.5
    assert all((t, R) in actions for t in sets)  # each SET is read back
    assert h.on_origin(601.0, OURS) is OriginUpdate.NEW and h.phase is OriginPhase.ESTABLISHED


def test_never_a_second_different_origin_in_one_boot() -> None:
    h = machine()
    h.start(0.0)
    run(h, 0.0, 3.05)  # sent OURS
    h.link_lost()
    h.set_local_origin(GeoPoint(46.0, 11.0, 0.0))  # our origin changed meanwhile
    h.start(10.0)
    actions = run(h, 10.0, 40.0)
    assert S not in [a for _, a in actions]
    assert h.phase is OriginPhase.FAILED
    # A reboot of the vehicle allows setting (the new) one.
    h.vehicle_rebooted()
    h.start(50.0)
    assert (53.0, S) in run(h, 50.0, 53.05)


def test_cannot_set_without_local_origin_or_when_not_allowed() -> None:
    for h in (machine(local=None), machine(may_set=False)):
        h.start(0.0)
        assert S not in [a for _, a in run(h, 0.0, 10.0)]
        assert h.phase is OriginPhase.FAILED
        h.on_origin(12.0, THEIRS)  # a late answer is still taken
        assert h.phase is OriginPhase.ESTABLISHED


def test_a_different_origin_is_taken_only_after_a_heartbeat_gap() -> None:
    h = machine()
    h.start(0.0)
    assert h.on_origin(0.1, OURS) is OriginUpdate.NEW
    assert h.on_origin(0.2, OURS) is OriginUpdate.SAME
    assert h.on_origin(0.3, THEIRS) is OriginUpdate.REJECTED  # once per boot: a spoof
    h.vehicle_rebooted()  # a reboot claimed with no gap changes nothing here either
    assert h.on_origin(0.4, THEIRS) is OriginUpdate.REJECTED
    assert h.vehicle_origin == OURS and h.rejected == 2
    h.link_lost()
    assert h.vehicle_origin is None  # not to be relied on until the vehicle answers again
    h.start(1.0)
    assert h.on_origin(1.1, OURS) is OriginUpdate.SAME and h.vehicle_origin == OURS
    assert h.on_origin(1.2, THEIRS) is OriginUpdate.REJECTED  # answered since the gap: fixed
    # A gap, then the vehicle's own origin reset (issue 18: a reboot with a new origin and a
    # higher time_boot_ms, or an autopilot that streams HEARTBEAT only): taken.
    h.link_lost()
    h.start(2.0)
    assert h.on_origin(2.1, THEIRS) is OriginUpdate.CHANGED
    assert h.vehicle_origin == THEIRS and h.phase is OriginPhase.ESTABLISHED
    # A confirmed reboot without a gap-time answer: the next answer is judged against the last.
    h.link_lost()
    h.vehicle_rebooted()
    h.start(3.0)
    assert h.vehicle_origin is None
    assert h.on_origin(3.1, OURS) is OriginUpdate.CHANGED and h.vehicle_origin == OURS


FAR = GeoPoint(45.9, 10.0, 0.0)  # ~100 km north: the spoofed origin


def test_an_origin_that_would_move_the_vehicle_too_far_is_refused() -> None:
    h = OriginHandshake(
        OURS, timeout_s=1.0, retries=3, may_set=True, tolerance_m=0.05, max_jump_m=1000.0
    )
    h.start(0.0)
    assert h.on_origin(0.1, THEIRS) is OriginUpdate.NEW
    h.link_lost()  # even after a gap and a (claimed) reboot ...
    h.vehicle_rebooted()
    h.start(1.0)
    assert h.on_origin(1.1, FAR) is OriginUpdate.REFUSED  # ... 100 km is not taken
    assert h.refused == 1 and h.vehicle_origin is None and h.phase is OriginPhase.REQUESTING
    assert h.jump_m(FAR) == pytest.approx(100_000, rel=0.01)
    # The vehicle's next answer within the limit is (the real one, or one 33 m off).
    assert h.on_origin(1.2, OURS) is OriginUpdate.CHANGED and h.vehicle_origin == OURS
    # Without a gap nothing changes; after one, far is refused again.
    assert h.on_origin(1.3, FAR) is OriginUpdate.REJECTED
    h.link_lost()
    h.start(2.0)
    assert h.on_origin(2.1, FAR) is OriginUpdate.REFUSED and h.refused == 2


def test_a_far_origin_is_taken_on_a_signed_link_or_when_it_is_ours() -> None:
    signed = OriginHandshake(
        OURS, timeout_s=1.0, retries=3, may_set=True, tolerance_m=0.05, max_jump_m=1000.0,
        trust_changes=True,
    )  # fmt: skip
    signed.start(0.0)
    signed.on_origin(0.1, FAR)
    signed.link_lost()
    signed.start(1.0)
    assert signed.on_origin(1.1, OURS) is OriginUpdate.CHANGED  # signed: the autopilot's own
    # Unsigned: the vehicle had a far origin of its own, rebooted, and took the one we set.
    h = OriginHandshake(
        OURS, timeout_s=1.0, retries=3, may_set=True, tolerance_m=0.05, max_jump_m=1000.0
    )
    h.start(0.0)
    assert h.on_origin(0.1, FAR) is OriginUpdate.NEW
    h.link_lost()
    h.vehicle_rebooted()
    h.start(10.0)
    assert (13.0, S) in run(h, 10.0, 13.05)  # no answer: ours is sent
    assert h.on_origin(13.1, OURS) is OriginUpdate.CHANGED and h.status().source == "ours"


def test_same_origin_tolerance() -> None:
    assert same_origin(OURS, GeoPoint(45.0, 10.0, 0.0), 0.0)
    assert same_origin(OURS, GeoPoint(45.0 + 3e-8, 10.0, 0.0), 0.0)  # same degE7
    assert same_origin(OURS, GeoPoint(45.0000003, 10.0, 0.0), 0.05)  # 3 cm
    assert not same_origin(OURS, GeoPoint(45.000001, 10.0, 0.0), 0.05)  # 11 cm
    assert not same_origin(OURS, GeoPoint(45.0, 10.0, 0.2), 0.05)
