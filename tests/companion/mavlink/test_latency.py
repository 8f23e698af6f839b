"""Latency statistics and the delay parameters they give (companion.mavlink.latency)."""

from __future__ import annotations

import pytest

from companion.mavlink.latency import DELAY_PARAM_MAX_MS, LatencyTracker


def test_min_median_p95_over_the_window() -> None:
    t = LatencyTracker(window=100)
    assert t.stats() is None
    for k in range(200):  # 0 .. 199 ms; the window keeps the last 100: 100 .. 199 ms
        t.add(k / 1000.0, 60)
    st = t.stats()
    assert st is not None and st.n == 100
    assert st.min_s == pytest.approx(0.100) and st.max_s == pytest.approx(0.199)
    assert st.median_s == pytest.approx(0.1495) and st.p95_s == pytest.approx(0.19405)
    assert st.all_time_min_s == 0.0
    # The parameter is the (recent) minimum, not the mean: ArduPilot removes the jitter.
    assert st.recommended_delay_ms == 100


def test_serial_wire_time_is_added_and_the_parameter_range_is_kept() -> None:
    t = LatencyTracker(baud=57600)
    t.add(0.0121, 118)  # a VISION_POSITION_ESTIMATE with its covariance: 118 bytes
    st = t.stats()
    assert st is not None
    assert st.wire_s == pytest.approx(118 * 10 / 57600)  # 20.5 ms at 57600 8N1
    assert st.recommended_delay_ms == 33  # ceil(12.1 + 20.49)
    fast = LatencyTracker()
    fast.add(0.0, 60)
    assert fast.stats().recommended_delay_ms == 1  # type: ignore[union-attr]  # 0 = "default 200 ms"
    slow = LatencyTracker()
    slow.add(0.9, 60)
    assert slow.stats().recommended_delay_ms == DELAY_PARAM_MAX_MS  # type: ignore[union-attr]
