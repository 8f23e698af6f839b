"""The EKF-origin handshake state machine, driven with explicit times."""

from __future__ import annotations

import pytest

from companion.mavlink.origin import (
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


def test_no_readback_fails_and_keeps_asking_without_setting_again() -> None:
    h = machine()
    h.start(0.0)
    actions = run(h, 0.0, 20.0)
    sets = [t for t, a in actions if a is S]
    assert sets == [3.0, 4.0, 5.0]  # the same origin, retried until the retries run out
    assert h.phase is OriginPhase.FAILED
    later = [t for t, a in actions if t > 5.0]
    assert later and all(a is R for _, a in actions if _ > 5.0)
    assert later[0] == pytest.approx(11.0)  # slow re-asking: 5 x timeout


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


def test_a_different_origin_is_taken_only_after_a_reboot() -> None:
    h = machine()
    h.start(0.0)
    assert h.on_origin(0.1, OURS) is OriginUpdate.NEW
    assert h.on_origin(0.2, OURS) is OriginUpdate.SAME
    assert h.on_origin(0.3, THEIRS) is OriginUpdate.REJECTED  # once per boot: a spoof
    assert h.vehicle_origin == OURS and h.rejected == 1
    h.link_lost()
    assert h.vehicle_origin is None  # not to be relied on until the vehicle answers again
    h.start(1.0)
    assert h.on_origin(1.1, THEIRS) is OriginUpdate.REJECTED  # link loss is no reboot
    assert h.on_origin(1.2, OURS) is OriginUpdate.SAME and h.vehicle_origin == OURS
    h.vehicle_rebooted()
    h.start(2.0)
    assert h.on_origin(2.1, THEIRS) is OriginUpdate.CHANGED  # a new boot, a new origin
    assert h.vehicle_origin == THEIRS


def test_same_origin_tolerance() -> None:
    assert same_origin(OURS, GeoPoint(45.0, 10.0, 0.0), 0.0)
    assert same_origin(OURS, GeoPoint(45.0 + 3e-8, 10.0, 0.0), 0.0)  # same degE7
    assert same_origin(OURS, GeoPoint(45.0000003, 10.0, 0.0), 0.05)  # 3 cm
    assert not same_origin(OURS, GeoPoint(45.000001, 10.0, 0.0), 0.05)  # 11 cm
    assert not same_origin(OURS, GeoPoint(45.0, 10.0, 0.2), 0.05)
