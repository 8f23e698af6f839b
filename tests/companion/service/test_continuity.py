"""Continuous output (companion.service.continuity): corrections spread, sigma covers them."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.service.continuity import (
    ContinuitySettings,
    CorrectionSpreader,
    ResetReason,
    worst_axis_sigma,
)

P = ((0.04, 0.0), (0.0, 0.09))  # 0.2 m / 0.3 m


def test_a_correction_reaches_the_output_with_the_time_constant() -> None:
    sp = CorrectionSpreader(ContinuitySettings(tau_s=1.0))
    sp.start(0.0, 0.0, P)
    out = sp.step(0.05, (0.0, 0.0), (2.0, 0.0), P)  # a fix moves the estimate 2 m north
    a = math.exp(-0.05)
    assert not out.reset and out.reason is None
    assert out.north_m == pytest.approx(2.0 * (1 - a))
    assert out.pending_ne_m == pytest.approx((2.0 * a, 0.0))
    for _ in range(19):  # 1 s later: 63 % applied
        out = sp.step(0.05, (2.0, 0.0), (2.0, 0.0), P)
    assert out.north_m == pytest.approx(2.0 * (1 - math.exp(-1.0)))
    # The pending part is inside the sent covariance: P + r r^T.
    r = 2.0 * math.exp(-1.0)
    assert out.covariance_ne_m2[0][0] == pytest.approx(0.04 + r * r)
    assert out.covariance_ne_m2[1][1] == pytest.approx(0.09)
    assert out.sigma_m >= math.hypot(*out.pending_ne_m)


def test_tau_zero_sends_a_correction_at_once_without_a_reset() -> None:
    sp = CorrectionSpreader(ContinuitySettings(tau_s=0.0))
    sp.start(0.0, 0.0, P)
    out = sp.step(0.05, (0.0, 0.0), (2.0, 1.0), P)
    assert (out.north_m, out.east_m) == (2.0, 1.0) and not out.reset
    assert out.covariance_ne_m2 == P


def test_a_jump_that_is_the_truth_is_a_reset_only_when_it_is_a_jump() -> None:
    sp = CorrectionSpreader(ContinuitySettings(tau_s=1.0))
    assert sp.start(5.0, 5.0, P).reason is ResetReason.START
    big = sp.step(0.05, (5.0, 5.0), (9.0, 5.0), P, truth=ResetReason.OUTAGE)  # 4 m >> 3 sigma
    assert big.reset and big.reason is ResetReason.OUTAGE
    assert (big.north_m, big.east_m) == (9.0, 5.0) and big.pending_ne_m == (0.0, 0.0)
    small = sp.step(0.05, (9.0, 5.0), (9.5, 5.0), P, truth=ResetReason.REACQUIRED)  # < 3 sigma
    assert not small.reset and small.north_m < 9.5
    assert sp.resets == {"start": 1, "outage": 1}


def test_a_pending_correction_beyond_reset_jump_m_is_sent_at_once() -> None:
    sp = CorrectionSpreader(ContinuitySettings(tau_s=2.0, reset_jump_m=5.0))
    sp.start(0.0, 0.0, P)
    out = sp.step(0.05, (0.0, 0.0), (4.0, 0.0), P)
    assert not out.reset  # 3.9 m pending
    out = sp.step(0.05, (4.0, 0.0), (6.0, 0.0), P)
    assert out.reset and out.reason is ResetReason.LARGE_CORRECTION and out.north_m == 6.0


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="tau_s"):
        ContinuitySettings(tau_s=-1.0)
    with pytest.raises(ValueError, match="reset_jump_m"):
        ContinuitySettings(reset_jump_m=0.0)
    with pytest.raises(ValueError, match="dt_s"):
        CorrectionSpreader().step(math.nan, (0.0, 0.0), (0.0, 0.0), P)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(min_value=0.15, max_value=10.0),
    st.integers(min_value=0, max_value=10_000),
)
def test_steps_stay_within_the_sent_sigma(tau_s: float, seed: int) -> None:
    """Random motion, random fixes (up to 5 sigma): the correction's part of each step is
    below the sent sigma (tau >= 1.44 dt), and the output never leaves its own sigma of the
    estimate it lags."""
    rng = random.Random(seed)
    sp = CorrectionSpreader(ContinuitySettings(tau_s=tau_s, reset_jump_m=1e9))
    x = (0.0, 0.0)
    prev = sp.start(*x, P)
    for _ in range(400):
        inc = (rng.gauss(0.05, 0.01), rng.gauss(-0.02, 0.01))
        before = (x[0] + inc[0], x[1] + inc[1])
        s = math.sqrt(rng.uniform(0.01, 1.0))
        cov = ((s * s, 0.0), (0.0, 0.5 * s * s))
        fix = rng.random() < 0.1
        d = (rng.uniform(-5, 5) * s, rng.uniform(-5, 5) * s) if fix else (0.0, 0.0)
        x = (before[0] + d[0], before[1] + d[1])
        out = sp.step(0.1, before, x, cov)
        correction_step = math.hypot(
            out.north_m - prev.north_m - inc[0], out.east_m - prev.east_m - inc[1]
        )
        assert correction_step <= out.sigma_m + 1e-12
        assert math.hypot(x[0] - out.north_m, x[1] - out.east_m) <= out.sigma_m + 1e-12
        prev = out


def test_worst_axis_sigma() -> None:
    assert worst_axis_sigma(((4.0, 0.0), (0.0, 1.0))) == pytest.approx(2.0)
    assert worst_axis_sigma(((1.0, 1.0), (1.0, 1.0))) == pytest.approx(math.sqrt(2.0))
