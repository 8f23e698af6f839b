"""The one time-of-validity lookup (companion.fusion.delayed): nearest step, tie to the later."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.blend import FixReason
from companion.fusion.delayed import DelayedFixBuffer, nearest_step

#: Step times and durations are multiples of this (a power of two), so sums, differences and
#: halves below are exact in floating point and exact ties really happen.
TICK = 1.0 / 64.0


def brute_force(
    times: list[float], tau: float, half_first: float, half_last: float
) -> int | FixReason:
    """The documented rule, written out the slow way."""
    if not math.isfinite(tau):
        return FixReason.INVALID
    if not times:
        return FixReason.NO_STEP
    if tau > times[-1] + half_last:
        return FixReason.FUTURE
    if tau < times[0] - half_first:
        return FixReason.TOO_OLD
    best = 0
    for i, t in enumerate(times):
        if abs(t - tau) <= abs(times[best] - tau):  # <=: a tie goes to the later index
            best = i
    return best


@st.composite
def steps(draw: st.DrawFn) -> tuple[list[float], list[float]]:
    """Strictly increasing step end times and each step's duration (first: any > 0)."""
    start = draw(st.integers(-50_000, 50_000)) * TICK
    first_dt = draw(st.integers(1, 2_000)) * TICK
    gaps = draw(st.lists(st.integers(1, 2_000), min_size=0, max_size=30))
    times = [start]
    for g in gaps:
        times.append(times[-1] + g * TICK)
    durations = [first_dt] + [b - a for a, b in itertools.pairwise(times)]
    return times, durations


def _tau(times: list[float], durations: list[float]) -> st.SearchStrategy[float]:
    lo = times[0] - durations[0]
    hi = times[-1] + durations[-1]
    midpoints = [0.5 * (a + b) for a, b in itertools.pairwise(times)]
    edges = [times[0] - 0.5 * durations[0], times[-1] + 0.5 * durations[-1]]
    return st.one_of(
        st.sampled_from(times + midpoints + edges),  # exact hits, exact ties, exact edges
        st.floats(lo, hi, allow_nan=False),
        st.integers(round(lo / TICK) * 2, round(hi / TICK) * 2).map(lambda k: k * TICK / 2),
        st.sampled_from([math.nan, math.inf, -math.inf]),
        st.floats(allow_nan=True, allow_infinity=True),
    )


@settings(max_examples=200, deadline=None)
@given(data=st.data(), case=steps())
def test_nearest_step_equals_the_brute_force_rule(
    data: st.DataObject, case: tuple[list[float], list[float]]
) -> None:
    times, durations = case
    tau = data.draw(_tau(times, durations), label="tau")
    half_first, half_last = 0.5 * durations[0], 0.5 * durations[-1]
    want = brute_force(times, tau, half_first, half_last)
    assert nearest_step(times, tau, half_first, half_last) == want
    # The buffer applies the same rule with the durations it was given.
    buf: DelayedFixBuffer[int] = DelayedFixBuffer()
    for i, (t, dt) in enumerate(zip(times, durations, strict=True)):
        buf.push(t, dt, i)
    got = buf.find(tau)
    assert got == (want if isinstance(want, FixReason) else (want, want))


# --- nearest_step: the rule on hand-picked cases ---------------------------------------------


T = [1.0, 2.0, 3.0, 5.0]


@pytest.mark.parametrize(
    ("tau", "want"),
    [
        (1.0, 0),
        (1.4, 0),
        (1.5, 1),  # exact tie: the later step
        (1.6, 1),
        (2.5, 2),  # exact tie
        (4.0, 3),  # tie across the long step
        (3.999, 2),
        (5.0, 3),
        (6.0, 3),  # exactly half of the last step (2 s) past it: still the last step
        (6.0001, FixReason.FUTURE),
        (0.75, 0),  # exactly half of the first step (0.5 s) before it: still the first step
        (0.7499, FixReason.TOO_OLD),
        (math.nan, FixReason.INVALID),
        (math.inf, FixReason.INVALID),
        (-math.inf, FixReason.INVALID),
    ],
)
def test_nearest_step_cases(tau: float, want: int | FixReason) -> None:
    assert nearest_step(T, tau, 0.25, 1.0) == want


def test_nearest_step_single_step_and_empty() -> None:
    assert nearest_step([10.0], 10.0, 0.05, 0.05) == 0
    assert nearest_step([10.0], 9.95, 0.05, 0.05) == 0
    assert nearest_step([10.0], 10.05, 0.05, 0.05) == 0
    assert nearest_step([10.0], 10.2, 0.05, 0.05) is FixReason.FUTURE
    assert nearest_step([10.0], 9.8, 0.05, 0.05) is FixReason.TOO_OLD
    assert nearest_step([], 1.0, 0.05, 0.05) is FixReason.NO_STEP
    assert nearest_step([], math.nan, 0.05, 0.05) is FixReason.INVALID  # tau is checked first


def test_nearest_step_takes_any_sequence_and_numpy_scalars() -> None:
    times = np.array([0.0, 0.25, 0.5])
    assert nearest_step(times, np.float64(0.37), 0.125, 0.125) == 1
    assert nearest_step(tuple(times), 0.375, 0.125, 0.125) == 2  # exact tie: the later
    assert nearest_step(times[1:], 0.0, 0.125, 0.125) is FixReason.TOO_OLD  # a slice
    assert nearest_step(times, np.float64(np.nan), 0.125, 0.125) is FixReason.INVALID


# --- DelayedFixBuffer --------------------------------------------------------------------------


def filled(n: int, maxlen: int | None = None, first_step: int = 0) -> DelayedFixBuffer[str]:
    """Steps ending at 0.1, 0.2, ... (0.1 s each), payloads 'p0', 'p1', ..."""
    buf: DelayedFixBuffer[str] = DelayedFixBuffer(maxlen=maxlen, first_step=first_step)
    for i in range(n):
        buf.push(0.1 * (i + 1), 0.1, f"p{i}")
    return buf


def test_empty_buffer_has_no_step() -> None:
    buf: DelayedFixBuffer[str] = DelayedFixBuffer()
    assert len(buf) == 0
    assert buf.find(1.0) is FixReason.NO_STEP
    assert buf.find(math.nan) is FixReason.INVALID  # a bad time is bad before anything else
    assert buf.times_s == ()
    assert list(buf) == []
    assert buf.first_step == 0
    assert buf.position_of(0) is FixReason.FUTURE
    with pytest.raises(IndexError):
        _ = buf.newest


def test_push_numbers_steps_from_first_step() -> None:
    buf: DelayedFixBuffer[str] = DelayedFixBuffer(first_step=100)
    assert buf.push(1.0, 0.5, "a") == 100
    assert buf.push(1.5, 0.5, "b") == 101
    assert buf.first_step == 100
    assert (len(buf), buf[0], buf[1], buf.newest, list(buf)) == (2, "a", "b", "b", ["a", "b"])
    assert buf.times_s == (1.0, 1.5)


@pytest.mark.parametrize("t", [0.3, 0.2, -1.0])
def test_push_with_time_that_does_not_advance_raises(t: float) -> None:
    buf = filled(3)
    before = (buf.times_s, list(buf), buf.first_step)
    with pytest.raises(ValueError, match="does not advance"):
        buf.push(t, 0.1, "late")
    assert (buf.times_s, list(buf), buf.first_step) == before  # unchanged


@pytest.mark.parametrize(
    ("t", "dt"), [(math.nan, 0.1), (math.inf, 0.1), (1.0, math.nan), (1.0, -0.1)]
)
def test_push_of_a_non_finite_step_raises(t: float, dt: float) -> None:
    for buf in (DelayedFixBuffer[str](), filled(3)):
        before = (buf.times_s, list(buf))
        with pytest.raises(ValueError, match="not finite"):
            buf.push(t, dt, "bad")
        assert (buf.times_s, list(buf)) == before


def test_find_returns_position_and_payload() -> None:
    buf = filled(5)  # ends 0.1 .. 0.5
    assert buf.find(0.1) == (0, "p0")
    assert buf.find(0.31) == (2, "p2")
    assert buf.find(0.5) == (4, "p4")
    assert buf.find(0.55) == (4, "p4")  # half of the last step
    assert buf.find(0.56) is FixReason.FUTURE
    assert buf.find(0.05) == (0, "p0")
    assert buf.find(0.04) is FixReason.TOO_OLD
    assert buf.find(math.nan) is FixReason.INVALID


def test_find_uses_each_end_steps_own_duration() -> None:
    buf: DelayedFixBuffer[str] = DelayedFixBuffer()
    buf.push(10.0, 4.0, "long first")  # began at 6: valid back to 8
    buf.push(10.5, 0.5, "short")
    buf.push(10.6, 0.1, "shorter last")  # valid up to 10.65
    assert buf.find(8.0) == (0, "long first")
    assert buf.find(7.99) is FixReason.TOO_OLD
    assert buf.find(10.65) == (2, "shorter last")
    assert buf.find(10.66) is FixReason.FUTURE


def test_maxlen_forgets_the_oldest() -> None:
    buf = filled(7, maxlen=3)
    assert len(buf) == 3
    assert list(buf) == ["p4", "p5", "p6"]
    assert buf.first_step == 4
    assert buf.times_s == pytest.approx((0.5, 0.6, 0.7))
    assert buf.find(0.2) is FixReason.TOO_OLD  # forgotten
    assert buf.find(0.46) == (0, "p4")
    assert buf.position_of(3) is FixReason.TOO_OLD
    assert buf.position_of(4) == 0
    assert buf.position_of(6) == 2
    assert buf.position_of(7) is FixReason.FUTURE
    assert buf.push(0.8, 0.1, "p7") == 7
    assert buf.first_step == 5


@pytest.mark.parametrize("maxlen", [0, -1])
def test_maxlen_below_one_raises(maxlen: int) -> None:
    with pytest.raises(ValueError, match="maxlen"):
        DelayedFixBuffer(maxlen=maxlen)


def test_maxlen_one_keeps_only_the_newest() -> None:
    buf = filled(4, maxlen=1)
    assert (list(buf), buf.first_step, buf.find(0.4)) == (["p3"], 3, (0, "p3"))


def test_position_of_absolute_step_numbers() -> None:
    buf = filled(4, first_step=10)  # steps 10..13
    assert [buf.position_of(s) for s in (9, 10, 11, 13, 14)] == [
        FixReason.TOO_OLD,
        0,
        1,
        3,
        FixReason.FUTURE,
    ]


def test_drop_through_forgets_steps_at_or_before_and_keeps_the_newest() -> None:
    buf = filled(6, first_step=1)  # ends 0.1..0.6, steps 1..6
    assert buf.drop_through(0.05) == 0
    assert buf.drop_through(0.2) == 2  # 0.1 and 0.2 (at or before)
    assert list(buf) == ["p2", "p3", "p4", "p5"]
    assert buf.first_step == 3
    assert buf.position_of(2) is FixReason.TOO_OLD
    assert buf.position_of(3) == 0
    assert buf.find(0.15) is FixReason.TOO_OLD
    assert buf.find(0.26) == (0, "p2")  # oldest now ends at 0.3 after 0.1 s
    assert buf.drop_through(100.0) == 3  # all but the newest
    assert list(buf) == ["p5"]
    assert buf.first_step == 6
    assert buf.drop_through(100.0) == 0
    assert buf.push(0.7, 0.1, "p6") == 7  # numbering goes on


def test_replace_changes_one_payload() -> None:
    buf = filled(3)
    buf.replace(1, "new")
    assert list(buf) == ["p0", "new", "p2"]
    assert buf.find(0.2) == (1, "new")
    with pytest.raises(IndexError):
        buf.replace(3, "x")
