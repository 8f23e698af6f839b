"""Sensor rates are measured, not assumed: a 1 Hz DVL is held between its samples."""

from __future__ import annotations

import numpy as np

from companion.research.table import hold_for
from companion.service.nav import NavCore, NavSettings
from drivers.frames import DvlFrame, InsFrame
from models.dead_reckoning import DeadReckoning


def _ins(t: float) -> InsFrame:
    return InsFrame("ins", t, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81), t_valid_s=t)


def _dvl(t: float) -> DvlFrame:
    return DvlFrame("dvl", t, (0.5, 0.0, 0.0), True, True, 10.0, 0.01, t_valid_s=t)


def test_hold_follows_the_median_interval_with_a_floor() -> None:
    assert hold_for(np.arange(0.0, 10.0, 0.05), 1.0) == 1.0  # 20 Hz keeps the floor
    assert abs(hold_for(np.arange(0.0, 30.0, 1.0), 1.0) - 2.5) < 1e-9  # 1 Hz: 2.5 s
    t = np.r_[np.arange(0.0, 10.0, 1.0), 30.0]  # one long gap does not move the median
    assert abs(hold_for(t, 1.0) - 2.5) < 1e-9
    assert hold_for(np.array([3.0]), 0.5) == 0.5


def test_nav_core_holds_a_1hz_dvl_between_samples() -> None:
    auto = NavCore(DeadReckoning())
    fixed = NavCore(DeadReckoning(), settings=NavSettings(dvl_hold_s=0.5))
    for core in (auto, fixed):
        for k in range(6):
            core.push(_dvl(float(k)))
    assert abs(auto.dvl_hold_s - 2.5) < 1e-9
    assert fixed.dvl_hold_s == 0.5
    for core in (auto, fixed):
        core.push(_ins(5.8))
        core.push(_ins(5.9))
    assert auto.dvl_stale is False
    assert fixed.dvl_stale is True
