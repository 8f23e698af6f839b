"""The sensor-clock estimator against each time fault it must survive."""

from __future__ import annotations

import random

import pytest

from drivers.clock import ClockConfig, ClockEvent, ClockSync

PERIOD = 0.05


def _stream(
    n: int,
    *,
    skew_ppm: float = 0.0,
    jitter_s: float = 0.004,
    seed: int = 1,
    latency_s: float = 0.002,
) -> list[tuple[float, float, float]]:
    """(sensor time, host receive time, true host time of validity)."""
    rng = random.Random(seed)
    out = []
    for i in range(n):
        u = 500.0 + i * PERIOD
        true_h = 10.0 + (u - 500.0) * (1 + skew_ppm * 1e-6)
        out.append((u, true_h + latency_s + rng.expovariate(1 / jitter_s), true_h))
    return out


def test_jitter_and_skew_are_tracked_to_the_latency_floor() -> None:
    c = ClockSync(ClockConfig(latency_floor_s=0.002))
    errs = []
    for i, (u, h, true_h) in enumerate(_stream(20 * 300, skew_ppm=80.0)):
        m = c.map(u, h)
        if i > 20 * 30:
            errs.append(m.t_valid_s - true_h)
    st = c.stats()
    assert st.skew_ppm is not None and abs(st.skew_ppm - 80.0) < 10.0
    assert max(abs(e) for e in errs) < 0.003  # far below the 4 ms mean jitter + latency
    assert st.jitter_s is not None and 0.002 < st.jitter_s < 0.006


def test_dropped_frames_are_counted() -> None:
    c = ClockSync()
    events = []
    for i, (u, h, _) in enumerate(_stream(200)):
        if i in (50, 51, 52, 120):
            continue
        events.append(c.map(u, h))
    assert c.stats().dropped == 4
    assert sum(m.dropped_before for m in events) == 4


def test_duplicates_are_flagged_not_fatal() -> None:
    c = ClockSync()
    data = _stream(100)
    for u, h, _ in data[:50]:
        c.map(u, h)
    m = c.map(data[49][0], data[49][1] + 0.01)
    assert m.event is ClockEvent.DUPLICATE
    for u, h, _ in data[50:]:
        assert c.map(u, h).event is ClockEvent.OK
    assert c.stats().duplicates == 1


def test_out_of_order_sample_keeps_its_own_earlier_time() -> None:
    c = ClockSync()
    data = _stream(100, jitter_s=0.0005)
    for u, h, _ in data[:60]:
        c.map(u, h)
    late_u, _, late_true = data[55]
    m = c.map(late_u - 0.01, data[60][1])  # a sample that was held back in a buffer
    assert m.event is ClockEvent.OUT_OF_ORDER
    assert m.t_valid_s == pytest.approx(late_true - 0.01, abs=0.003)
    assert c.stats().out_of_order == 1


def test_clock_jump_restarts_the_estimate() -> None:
    c = ClockSync()
    data = _stream(400, jitter_s=0.001)
    for u, h, _ in data[:200]:
        c.map(u, h)
    events = []
    for u, h, true_h in data[200:]:
        events.append((c.map(u + 3600.0, h), true_h))  # the sensor re-synced its clock by 1 h
    assert events[0][0].event is ClockEvent.JUMP
    assert c.stats().jumps == 1
    assert all(e.event is ClockEvent.OK for e, _ in events[1:])
    assert abs(events[-1][0].t_valid_s - events[-1][1]) < 0.003


def test_counter_wrap_is_unwrapped() -> None:
    wrap = 10.0
    c = ClockSync(ClockConfig(wrap_s=wrap))
    errs = []
    for i, (u, h, true_h) in enumerate(_stream(20 * 60, jitter_s=0.001)):
        m = c.map(u % wrap, h)
        if i > 100:
            assert m.event is ClockEvent.OK
            errs.append(abs(m.t_valid_s - true_h))
    assert c.stats().wraps >= 5 and c.stats().jumps == 0
    assert max(errs) < 0.003


def test_bad_settings_and_input_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="window_s"):
        ClockConfig(window_s=1.0, block_s=2.0)
    with pytest.raises(ValueError, match="finite"):
        ClockSync().map(float("nan"), 1.0)


def test_utc_time_of_day_recovers_the_full_latency_across_midnight() -> None:
    from drivers.clock import UtcDayMapper

    day = 20_000 * 86400.0
    m = UtcDayMapper(anchor_utc_s=day + 86399.0, anchor_mono_s=1000.0)  # 23:59:59 UTC
    # A fix valid at 23:59:59.5 arriving 0.8 s later (after midnight), and one of 00:00:02.
    assert m.map(86399.5, 1001.3) == pytest.approx(1000.5)
    assert m.map(2.0, 1003.9) == pytest.approx(1003.0)
    with pytest.raises(ValueError, match="reference"):
        ClockConfig(reference="gps")
