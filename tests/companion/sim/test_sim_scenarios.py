"""Scenarios have the described shape and the vehicle stays within its dynamic limits."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from companion.sim.scenarios import SCENARIOS, make_plan
from companion.sim.simulator import SimConfig, SimResult, simulate, with_overrides


@cache
def _run(scenario: str, seed: int, depth: float = 0.9, duration: float = 180.0) -> SimResult:
    return simulate(SimConfig(scenario=scenario, depth_m=depth, duration_s=duration, seed=seed))


def _course_deg(res: SimResult, window_s: float = 4.0) -> np.ndarray:
    """Course over ground, smoothed over ``window_s`` (unwrapped, degrees)."""
    tr = res.trajectory
    k = max(1, round(window_s / tr.dt_s))
    v = tr.vel_ned_mps[:, :2]
    kernel = np.ones(k) / k
    vn = np.convolve(v[:, 0], kernel, mode="valid")
    ve = np.convolve(v[:, 1], kernel, mode="valid")
    return np.degrees(np.unwrap(np.arctan2(ve, vn)))


def _turn_angles(wps: np.ndarray) -> np.ndarray:
    d = np.diff(wps, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.degrees(np.abs(np.remainder(np.diff(h) + math.pi, 2 * math.pi) - math.pi))


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_s1_is_two_near_straight_legs_and_one_small_angle_turn(seed: int) -> None:
    res = _run("s1", seed)
    c = _course_deg(res)
    n = c.size
    first, last = c[: n // 4].mean(), c[-n // 4 :].mean()
    assert 8.0 <= abs(last - first) <= 35.0
    # Near-straight legs: the course wanders little on each leg...
    assert c[: n // 3].std() < 4.0 and c[-n // 3 :].std() < 4.0
    # ...and the course changes in one place: the 20-s changes above half the turn form one
    # episode (true samples less than 10 s apart belong together).
    dt = res.trajectory.dt_s
    step = round(20.0 / dt)
    big = np.flatnonzero(np.abs(c[step:] - c[:-step]) > 0.5 * abs(last - first))
    episodes = 1 + int(np.sum(np.diff(big) > round(10.0 / dt)))
    assert episodes == 1


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_s2_has_large_angle_turns_and_local_bends(seed: int) -> None:
    res = _run("s2", seed)
    plan = res.plan
    # Turns met within the run (the plan continues beyond it).
    dist = np.cumsum(np.hypot(*np.diff(plan.waypoints_m, axis=0).T))
    reached = dist[:-1] < res.config.speed_mps * res.config.duration_s * 0.95
    turns = _turn_angles(plan.waypoints_m)[reached]
    assert np.sum(turns >= 60.0) >= 2
    assert np.sum((turns >= 15.0) & (turns <= 40.0)) >= 3
    # The vehicle flies them: the total course change is at least that of the large turns.
    c = _course_deg(res)
    assert np.sum(np.abs(np.diff(c))) >= 0.8 * turns[turns >= 60.0].sum()


def test_lawnmower_runs_parallel_lines_and_random_stays_in_its_box() -> None:
    res = _run("lawnmower", 4)
    c = np.remainder(_course_deg(res), 360.0)
    h = np.histogram(c, bins=36, range=(0, 360))[0]
    top = np.sort(np.argsort(h)[-2:])
    assert abs((top[1] - top[0]) * 10 - 180) <= 20  # two opposite directions dominate
    rnd = _run("random", 4)
    box = float(np.clip(0.35 * 180.0, 30.0, 120.0))
    assert np.abs(rnd.trajectory.pos_ned_m[:, :2]).max() < box / 2 + 15.0


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_speed_acceleration_and_turn_rate_stay_bounded(scenario: str) -> None:
    res = _run(scenario, 5)
    tr, vc = res.trajectory, res.config.vehicle
    assert tr.water_speed_mps.min() >= 0.3 * 0.8  # turn speed loss from the 0.3 m/s floor
    assert tr.water_speed_mps.max() <= 2.0
    du = np.diff(tr.water_speed_mps) / tr.dt_s
    assert np.abs(du).max() <= vc.max_accel_mps2 + 1e-9
    yaw_rate = np.diff(np.unwrap(tr.att_rad[:, 0])) / tr.dt_s
    assert np.degrees(np.abs(yaw_rate)).max() < vc.max_turn_rate_dps + 5.0
    assert np.linalg.norm(tr.acc_ned_mps2[:, :2], axis=1).max() < 1.5


def test_turns_couple_into_roll_and_current_moves_the_vehicle_over_ground() -> None:
    res = simulate(
        with_overrides(
            SimConfig(scenario="s2", depth_m=0.9, duration_s=180.0, seed=6),
            {"waves.significant_height_m": 0.0},
        )
    )
    tr = res.trajectory
    r = np.gradient(np.unwrap(tr.att_rad[:, 0]), tr.dt_s)
    corr = np.corrcoef(tr.water_speed_mps * r, tr.att_rad[:, 2])[0, 1]
    assert corr > 0.7
    # Ground velocity minus velocity through the water is the current.
    psi = tr.att_rad[:, 0]
    through_water = tr.water_speed_mps[:, None] * np.stack([np.cos(psi), np.sin(psi)], axis=1)
    drift = (tr.vel_ned_mps[:, :2] - through_water)[50:-50].mean(axis=0)
    cur = tr.current_ne_mps.mean(axis=0)
    assert np.hypot(*(drift - cur)) < 0.03
    assert np.hypot(*cur) == pytest.approx(res.config.current.mean_speed_mps, abs=0.02)


def test_plans_reject_bad_input() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_plan("zigzag", rng, 1.0, 60.0)
    with pytest.raises(ValueError, match="speed"):
        make_plan("s1", rng, 2.5, 60.0)
