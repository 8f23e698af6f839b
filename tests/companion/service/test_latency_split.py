"""The tick latency split by whether the tick wrote MAVLink bytes (issue 24's target)."""

from __future__ import annotations

from companion.service.status_model import LatencyStatus, LatencyTicks


def test_ticks_that_wrote_bytes_are_reported_apart() -> None:
    samples = [0.001, 0.0002, 0.003, 0.0004, 0.0005]
    wrote = [True, False, True, False, True]
    st = LatencyStatus.of(samples, [1.0] * 5, 1.0, 10.0, wrote)
    assert st is not None and st.n == 5
    assert st.wrote_bytes == LatencyTicks(3, 1.0, 3.0, 3.0)
    assert st.no_bytes == LatencyTicks(2, 0.4, 0.4, 0.4)


def test_no_split_without_flags_or_when_they_do_not_match() -> None:
    for wrote in (None, [True]):
        st = LatencyStatus.of([0.001, 0.002], [0.0, 0.0], 0.0, 10.0, wrote)
        assert st is not None and st.wrote_bytes is None and st.no_bytes is None
    only_sent = LatencyStatus.of([0.001], [0.0], 0.0, 10.0, [True])
    assert only_sent is not None and only_sent.no_bytes is None
    assert only_sent.wrote_bytes == LatencyTicks(1, 1.0, 1.0, 1.0)
