"""Mission plans: the waypoint tracks the simulated vehicle follows.

A plan is a polyline of waypoints (north, east in metres from the start) and one commanded
water speed per leg. Plans are sized from the expected run length ``D = speed * duration`` and
made longer than that, so the vehicle never runs out of track before the end of the session.

* ``s1`` (paper's Scenario 1): two near-straight legs joined by **one small-angle turn**
  (10 to 30 degrees, either side) between 40 % and 60 % of the run; the legs meander gently
  (waypoints every ~25 m with +-0.6 m lateral offsets).
* ``s2`` (paper's Scenario 2): **large-angle turns** (60 to 150 degrees, at least two) and
  **several local bends** (15 to 40 degrees, at least three) on legs of ~D/7, turning back
  towards the start when far from it so that acoustic ranges stay moderate.
* ``lawnmower``: survey lines of ``clip(D/6, 20, 60)`` m spaced 8 m apart, joined by U-turns.
* ``random``: waypoint wander inside a box of side ``clip(0.35 D, 30, 120)`` m.

Leg speeds vary by +-15 % around the nominal speed (within the vehicle's 0.3 to 2 m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from companion.sim.catalog import MAX_SPEED_MPS, MIN_SPEED_MPS, SCENARIOS

FloatArray = npt.NDArray[np.floating[Any]]

__all__ = ["MAX_SPEED_MPS", "MIN_SPEED_MPS", "SCENARIOS", "Plan", "make_plan"]


@dataclass(frozen=True)
class Plan:
    """Waypoints ``(K, 2)`` north/east m and commanded water speed per leg ``(K-1,)`` m/s."""

    scenario: str
    waypoints_m: FloatArray
    leg_speeds_mps: FloatArray
    initial_heading_rad: float


def _walk(
    start: FloatArray, heading: float, turns: list[float], lengths: list[float]
) -> FloatArray:
    pts = [start.copy()]
    h = heading
    for i, length in enumerate(lengths):
        if i > 0:
            h += turns[i - 1]
        pts.append(pts[-1] + length * np.array([math.cos(h), math.sin(h)]))
    return np.array(pts)


def _meander(
    a: FloatArray, b: FloatArray, rng: np.random.Generator, every_m: float, lat_m: float
) -> list[FloatArray]:
    """Intermediate points from a to b (b excluded) with small lateral offsets."""
    d = b - a
    length = float(np.hypot(*d))
    k = max(1, round(length / every_m))
    u = d / max(length, 1e-9)
    perp = np.array([-u[1], u[0]])
    out = [a]
    for i in range(1, k):
        out.append(a + d * (i / k) + perp * rng.uniform(-lat_m, lat_m))
    return out


def _s1(rng: np.random.Generator, dist: float) -> FloatArray:
    h0 = rng.uniform(0.0, 2.0 * math.pi)
    turn = math.radians(rng.uniform(10.0, 30.0)) * rng.choice([-1.0, 1.0])
    leg1 = dist * rng.uniform(0.4, 0.6)
    leg2 = dist - leg1 + 0.6 * dist + 20.0
    corners = _walk(np.zeros(2), h0, [turn], [leg1, leg2])
    pts: list[FloatArray] = []
    pts += _meander(corners[0], corners[1], rng, 25.0, 0.6)
    pts += _meander(corners[1], corners[2], rng, 25.0, 0.6)
    pts.append(corners[2])
    return np.array(pts)


def _s2(rng: np.random.Generator, dist: float) -> FloatArray:
    n_junctions = 6
    leg = max(10.0, dist / (n_junctions + 1))
    kinds = ["large", "large", "bend", "bend", "bend", str(rng.choice(["large", "bend"]))]
    rng.shuffle(kinds)
    # A few more junctions beyond the run, so the track never ends early.
    kinds += ["bend", "large", "bend", "large"]
    h = rng.uniform(0.0, 2.0 * math.pi)
    pts = [np.zeros(2)]
    for kind in [*kinds, "end"]:
        length = leg * rng.uniform(0.8, 1.2)
        pts.append(pts[-1] + length * np.array([math.cos(h), math.sin(h)]))
        if kind == "end":
            break
        p = pts[-1]
        if kind == "large":
            mag = math.radians(rng.uniform(60.0, 150.0))
            # Turn towards the start when far from it (keeps acoustic ranges moderate).
            to_start = math.atan2(-p[1], -p[0])
            side = math.remainder(to_start - h, 2.0 * math.pi)
            sign = (
                (1.0 if side > 0 else -1.0)
                if np.hypot(*p) > leg
                else float(rng.choice([-1.0, 1.0]))
            )
        else:
            mag = math.radians(rng.uniform(15.0, 40.0))
            sign = float(rng.choice([-1.0, 1.0]))
        h += sign * mag
    return np.array(pts)


def _lawnmower(rng: np.random.Generator, dist: float) -> FloatArray:
    line = float(np.clip(dist / 6.0, 20.0, 60.0))
    spacing = 8.0
    h = rng.uniform(0.0, 2.0 * math.pi)
    fwd = np.array([math.cos(h), math.sin(h)])
    side = np.array([-fwd[1], fwd[0]]) * rng.choice([-1.0, 1.0])
    pts = [np.zeros(2)]
    total = 0.0
    k = 0
    while total < 1.6 * dist + 2 * line:
        direction = fwd if k % 2 == 0 else -fwd
        pts.append(pts[-1] + line * direction)
        pts.append(pts[-1] + spacing * side)
        total += line + spacing
        k += 1
    return np.array(pts)


def _random(rng: np.random.Generator, dist: float) -> FloatArray:
    box = float(np.clip(0.35 * dist, 30.0, 120.0))
    pts = [np.zeros(2)]
    total = 0.0
    while total < 1.6 * dist + box:
        while True:
            cand = rng.uniform(-box / 2, box / 2, 2)
            step = float(np.hypot(*(cand - pts[-1])))
            if step >= min(10.0, box / 3):
                break
        pts.append(cand)
        total += step
    return np.array(pts)


def make_plan(scenario: str, rng: np.random.Generator, speed_mps: float, duration_s: float) -> Plan:
    """The waypoint plan of ``scenario`` for a run of ``duration_s`` at ``speed_mps``.

    Raises ValueError for an unknown scenario or a speed outside 0.3..2 m/s.
    """
    if not MIN_SPEED_MPS <= speed_mps <= MAX_SPEED_MPS:
        raise ValueError(f"speed {speed_mps} m/s outside {MIN_SPEED_MPS}..{MAX_SPEED_MPS} m/s")
    if duration_s <= 0:
        raise ValueError("duration must be > 0")
    dist = speed_mps * duration_s
    makers = {"s1": _s1, "s2": _s2, "lawnmower": _lawnmower, "random": _random}
    if scenario not in makers:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    wps = makers[scenario](rng, dist)
    # Drop degenerate legs (two waypoints closer than 1 m).
    keep = [0]
    for i in range(1, len(wps)):
        if np.hypot(*(wps[i] - wps[keep[-1]])) >= 1.0:
            keep.append(i)
    wps = wps[keep]
    legs = len(wps) - 1
    speeds = np.clip(speed_mps * rng.uniform(0.85, 1.15, legs), MIN_SPEED_MPS, MAX_SPEED_MPS)
    d0 = wps[1] - wps[0]
    return Plan(scenario, wps, speeds, float(math.atan2(d0[1], d0[0])))
