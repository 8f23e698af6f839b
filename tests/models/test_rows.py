"""The one row builder (models.rows): DVL hold by the measured rate, the INS-aided carry of the
velocity between DVL samples, stale rows, repeated or out-of-order samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.frames import DepthFrame, DvlFrame, InsFrame
from models.base import feature_names
from models.rows import GRAVITY_MPS2, RowBuilder

NAMES = feature_names(False)
VX = NAMES.index("dvl_vx_mps")


def ins(t: float, ax: float = 0.0, pitch: float = 0.0, rate_z: float = 0.0) -> InsFrame:
    """An INS frame of a level-rolled vehicle accelerating forward at ``ax``, pitched by
    ``pitch``: the specific force is ``a - g`` in the body frame (FRD)."""
    g = GRAVITY_MPS2
    force = (ax + g * math.sin(pitch), 0.0, -g * math.cos(pitch))
    return InsFrame("ins", t, 0.0, pitch, 0.0, (0.0, 0.0, rate_z), force, t_valid_s=t)


def dvl(t: float, vx: float, valid: bool = True) -> DvlFrame:
    return DvlFrame("dvl", t, (vx, 0.0, 0.0), valid, True, 5.0, 0.01, t_valid_s=t)


def test_a_dvl_at_the_ins_rate_gives_every_row_its_own_sample() -> None:
    b = RowBuilder()
    rows = []
    for k in range(10):
        b.push(dvl(0.05 * k, 1.0 + 0.1 * k))
        rows.append(b.push(ins(0.05 * k + 0.01, ax=0.7)))
    x = np.array([r.x for r in rows])
    np.testing.assert_allclose(x[:, VX], 1.0 + 0.1 * np.arange(10))  # never carried


def test_between_samples_the_velocity_follows_the_ins() -> None:
    """A 1 Hz DVL, the vehicle accelerating at 0.2 m/s^2: the rows between samples carry the
    velocity with the accelerometer, not a frozen value."""
    b = RowBuilder()
    b.push(dvl(0.0, 1.0))
    xs = []
    for k in range(1, 20):
        r = b.push(ins(0.05 * k, ax=0.2))
        assert r is not None
        xs.append(r.x[VX])
    np.testing.assert_allclose(xs[1:], 1.0 + 0.2 * 0.05 * np.arange(1, 19), atol=1e-9)
    assert xs[0] == pytest.approx(1.0)  # the first row after a sample is the sample


def test_a_tilted_unit_does_not_accelerate_by_gravity() -> None:
    b = RowBuilder()
    b.push(dvl(0.0, 0.5))
    for k in range(1, 20):
        r = b.push(ins(0.05 * k, pitch=math.radians(10.0)))
    assert r is not None and r.x[VX] == pytest.approx(0.5, abs=1e-9)


def test_the_bias_is_learnt_from_each_sample() -> None:
    """An accelerometer that reads 0.1 m/s^2 too much: the carry drifts at first, and less
    once the bias is learnt from the samples (the vehicle's velocity is constant)."""
    b = RowBuilder()
    b.push(dvl(0.0, 1.0))
    drift = []
    t = 0.0
    for _sample in range(1, 12):
        peak = 0.0
        for _ in range(20):
            t += 0.05
            r = b.push(ins(t, ax=0.1))
            assert r is not None
            peak = max(peak, abs(r.x[VX] - 1.0))
        drift.append(peak)
        b.push(dvl(t + 0.001, 1.0))
    assert drift[0] == pytest.approx(0.1 * 0.05 * 18, rel=0.05)  # 18 carried steps
    assert drift[-1] < 0.2 * drift[0]


def test_stale_rows_are_nan_and_nothing_is_carried_across_them() -> None:
    b = RowBuilder(dvl_hold_s=0.5)
    b.push(dvl(0.0, 1.0))
    r = b.push(ins(0.4, ax=1.0))
    assert r is not None and not r.dvl_stale and np.isfinite(r.x[VX])
    r = b.push(ins(0.6, ax=1.0))
    assert r is not None and r.dvl_stale and np.isnan(r.x[VX])
    b.push(dvl(1.0, 2.0))
    r = b.push(ins(1.05, ax=1.0))
    assert r is not None and r.x[VX] == pytest.approx(2.0)  # the new sample, no old carry
    assert b.counts.stale_rows == 1


def test_repeated_old_and_invalid_samples_are_counted_not_used() -> None:
    b = RowBuilder()
    b.push(dvl(1.0, 1.0))
    b.push(dvl(1.0, 5.0))  # same time: not newer
    b.push(dvl(0.5, 5.0))  # older
    b.push(dvl(1.1, 5.0, valid=False))
    b.push(DepthFrame("d", 1.0, 2.0, t_valid_s=1.0))
    r = b.push(ins(1.2))
    assert r is not None and r.x[VX] == pytest.approx(1.0, abs=1e-9)
    assert (b.counts.dvl_not_newer, b.counts.dvl_invalid) == (2, 1)
    assert b.push(ins(1.2)) is None and b.counts.ins_not_advancing == 1
