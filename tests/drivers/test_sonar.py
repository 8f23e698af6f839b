"""SonarFixer on deterministic synthetic Ping360 sweeps: position, rotation, gating, depth."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from drivers.codecs.ping360 import Ping360Codec, encode_device_data
from drivers.errors import ConfigError
from drivers.frames import Rejection, RejectReason, SonarFix, SonarPing
from drivers.sonar import SonarFixConfig, SonarFixer

C_MPS = 1500.0
GRAD = 2 * math.pi / 400


# -- synthetic scan generator --------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """A point reflector at (north, east, depth) with a peak echo amplitude (0..255)."""

    north_m: float
    east_m: float
    depth_m: float
    amplitude: float = 200.0


@dataclass(frozen=True)
class Scan:
    """How a Ping360 sweeps: head angles (gradians), ping interval, range settings, mounting."""

    angles_grad: tuple[int, ...] = tuple(range(400))
    t0_s: float = 100.0
    dt_s: float = 0.025
    sample_period_s: float = 1200 * 25e-9  # 30 us: 2.25 cm cells
    n_samples: int = 1200  # 27 m window
    transmit_duration_s: float = 240e-6  # 8 sample periods (Ping Viewer's rule): 18 cm pulse
    beam_width_rad: float = math.radians(2.0)
    lever_fr_m: tuple[float, float] = (0.0, 0.0)
    reversed_head: bool = False
    noise: float = 12.0
    ringdown_m: float = 0.5


Pose = Callable[[float], tuple[float, float, float]]  # t -> (north, east, heading)


def static(north: float, east: float, heading: float) -> Pose:
    return lambda t: (north, east, heading)


def synth_sweep(
    pose: Pose,
    depth_m: float,
    targets: Iterable[Target],
    scan: Scan = Scan(),
    seed: int = 0,
) -> list[tuple[SonarPing, float, float]]:
    """Pings of ``targets`` seen from a vehicle following ``pose``: (ping, heading, depth) each.

    Each target gives a Gaussian echo in range (sigma = half the pulse or cell length) and in
    bearing (FWHM = the beam width), on top of uniform background noise and transducer ringdown.
    """
    rng = np.random.default_rng(seed)
    targets = list(targets)
    cell = scan.sample_period_s * C_MPS / 2
    ranges = (np.arange(scan.n_samples) + 0.5) * cell
    sigma_r = max(cell, scan.transmit_duration_s * C_MPS / 2) / 2
    sigma_a = scan.beam_width_rad / 2.355
    out = []
    for k, grad in enumerate(scan.angles_grad):
        t = scan.t0_s + k * scan.dt_s
        north, east, heading = pose(t)
        f, r = scan.lever_fr_m
        sn = north + f * math.cos(heading) - r * math.sin(heading)
        se = east + f * math.sin(heading) + r * math.cos(heading)
        body = grad * GRAD
        beam = heading + body
        v = rng.uniform(0, scan.noise, scan.n_samples)
        v[ranges < scan.ringdown_m] += 230.0
        for tg in targets:
            dn, de = tg.north_m - sn, tg.east_m - se
            slant = math.sqrt(dn * dn + de * de + (tg.depth_m - depth_m) ** 2)
            off = (beam - math.atan2(de, dn) + math.pi) % (2 * math.pi) - math.pi
            gain = tg.amplitude * math.exp(-0.5 * (off / sigma_a) ** 2)
            v += gain * np.exp(-0.5 * ((ranges - slant) / sigma_r) ** 2)
        head = (-grad) % 400 if scan.reversed_head else grad
        ping = SonarPing(
            source="ping360",
            t_host_s=t,
            angle_rad=head * GRAD,
            gain_setting=1,
            mode=1,
            transmit_duration_s=scan.transmit_duration_s,
            sample_period_s=scan.sample_period_s,
            transmit_frequency_hz=750e3,
            intensities=np.clip(v, 0, 255).astype(np.uint8).tobytes(),
        )
        out.append((ping, heading, depth_m))
    return out


LANDMARK = Target(north_m=20.0, east_m=10.0, depth_m=5.0)
CFG = SonarFixConfig(
    landmark="pole",
    landmark_north_m=LANDMARK.north_m,
    landmark_east_m=LANDMARK.east_m,
    landmark_depth_m=LANDMARK.depth_m,
)


def push_all(
    fixer: SonarFixer,
    pings: list[tuple[SonarPing, float, float]],
    predicted: tuple[float, float] | None = None,
) -> list[tuple[int, SonarFix | Rejection]]:
    """Push every ping; return (index of the ping that returned it, result) for each result."""
    out = []
    for k, (ping, heading, depth) in enumerate(pings):
        res = fixer.push_ping(ping, heading, depth, predicted)
        if res is not None:
            out.append((k, res))
    return out


def one_sweep(
    cfg: SonarFixConfig,
    pose: Pose,
    depth_m: float = 3.0,
    targets: Iterable[Target] = (LANDMARK,),
    scan: Scan = Scan(),
    predicted: tuple[float, float] | None = None,
    seed: int = 0,
) -> SonarFix | Rejection:
    """One full turn plus the first ping of the next (which closes the sweep)."""
    scan = replace(scan, angles_grad=(*scan.angles_grad, scan.angles_grad[0]))
    results = push_all(SonarFixer(cfg), synth_sweep(pose, depth_m, targets, scan, seed), predicted)
    assert [k for k, _ in results] == [len(scan.angles_grad) - 1]
    return results[0][1]


def err_m(fix: SonarFix | Rejection, north: float, east: float) -> float:
    assert isinstance(fix, SonarFix), fix
    return math.hypot(fix.north_m - north, fix.east_m - east)


# -- position recovery ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("north", "east", "heading_deg"),
    [(5.0, 3.0, 0.0), (12.0, 22.0, 137.0), (28.0, 2.0, 359.5), (20.0, -2.0, 270.0)],
)
def test_static_sweep_recovers_vehicle_position(
    north: float, east: float, heading_deg: float
) -> None:
    fix = one_sweep(CFG, static(north, east, math.radians(heading_deg)))
    assert isinstance(fix, SonarFix)
    e = err_m(fix, north, east)
    assert e < 0.15
    # The reported accuracy covers the error and is of the expected size (about r * 1 deg).
    rh = math.hypot(LANDMARK.north_m - north, LANDMARK.east_m - east)
    assert e < fix.horizontal_accuracy_m
    assert 0.01 * rh < fix.horizontal_accuracy_m < 0.03 * rh + 0.1
    assert fix.landmark == "pole"
    assert fix.slant_range_m == pytest.approx(math.hypot(rh, LANDMARK.depth_m - 3.0), abs=0.05)
    true_bearing = math.atan2(LANDMARK.east_m - east, LANDMARK.north_m - north)
    body = (true_bearing - math.radians(heading_deg)) % (2 * math.pi)
    assert abs((fix.bearing_body_rad - body + math.pi) % (2 * math.pi) - math.pi) < math.radians(
        0.3
    )


def test_fix_times_are_the_echo_ping_and_the_closing_ping() -> None:
    scan = Scan()
    pings = synth_sweep(static(5.0, 3.0, 0.0), 3.0, [LANDMARK], scan)
    pings.append(synth_sweep(static(5.0, 3.0, 0.0), 3.0, [], replace(scan, t0_s=999.0))[0])
    [(k, fix)] = push_all(SonarFixer(CFG), pings)
    assert isinstance(fix, SonarFix) and k == 400
    assert fix.t_host_s == 999.0  # when the sweep ended (the next sweep's first ping arrived)
    body_grad = math.degrees(math.atan2(7.0, 15.0)) / 0.9  # landmark seen at about 28.3 grad
    assert fix.t_valid_s == pytest.approx(scan.t0_s + round(body_grad) * scan.dt_s, abs=0.03)


@pytest.mark.parametrize("east", [10.0, 10.1])
def test_landmark_dead_ahead_across_the_sweep_start(east: float) -> None:
    # Bearing about 0: part of the echo is in the sweep's first pings, part in its last; the
    # two halves must be joined (alone, each is biased by half a beam, or too short to count).
    fix = one_sweep(CFG, static(5.0, east, 0.0))
    assert err_m(fix, 5.0, east) < 0.06


def test_rotating_heading_is_applied_per_ping() -> None:
    turn = math.radians(30.0)  # deg/s while scanning: 10 s sweep -> 300 degrees of yaw
    pose: Pose = lambda t: (8.0, 4.0, 0.4 + turn * (t - 100.0))  # noqa: E731
    fix = one_sweep(CFG, pose)
    assert err_m(fix, 8.0, 4.0) < 0.2
    # The same pings with one heading for the whole sweep land metres away.
    pings = synth_sweep(pose, 3.0, [LANDMARK])
    frozen = [(p, pings[0][1], d) for p, _, d in pings]
    frozen.append(frozen[0])
    [(_, wrong)] = push_all(SonarFixer(CFG), frozen)
    assert err_m(wrong, 8.0, 4.0) > 3.0


def test_lever_arm_is_removed_in_the_navigation_frame() -> None:
    scan = Scan(lever_fr_m=(0.6, -0.3))
    pose = static(9.0, 1.0, math.radians(60.0))
    with_arm = replace(CFG, lever_arm_forward_m=0.6, lever_arm_right_m=-0.3)
    assert err_m(one_sweep(with_arm, pose, scan=scan), 9.0, 1.0) < 0.15
    assert err_m(one_sweep(CFG, pose, scan=scan), 9.0, 1.0) > 0.5


def test_upside_down_head_with_offset() -> None:
    scan = Scan(reversed_head=True)
    cfg = replace(CFG, angle_reversed=True)
    assert err_m(one_sweep(cfg, static(4.0, 15.0, 1.0), scan=scan), 4.0, 15.0) < 0.15
    assert err_m(one_sweep(CFG, static(4.0, 15.0, 1.0), scan=scan), 4.0, 15.0) > 3.0


# -- rejection and gating ------------------------------------------------------------------------
def test_sweep_without_echo_is_no_fix() -> None:
    res = one_sweep(CFG, static(5.0, 3.0, 0.0), targets=[])
    assert isinstance(res, Rejection)
    assert res.reason is RejectReason.NO_FIX
    assert "pole" in res.detail and "no echo" in res.detail


def test_ringdown_is_skipped_by_min_range() -> None:
    assert isinstance(one_sweep(CFG, static(5.0, 3.0, 0.0), targets=[]), Rejection)
    # Without min_range the ringdown, seen in every beam, would be taken for the landmark.
    no_min = replace(CFG, min_range_m=0.0, landmark_depth_m=3.0)
    assert isinstance(one_sweep(no_min, static(5.0, 3.0, 0.0), targets=[]), SonarFix)


def test_single_beam_spike_is_not_a_landmark() -> None:
    pings = synth_sweep(static(5.0, 3.0, 0.0), 3.0, [])
    spiky = bytearray(pings[50][0].intensities)
    spiky[700] = 255
    pings[50] = (replace(pings[50][0], intensities=bytes(spiky)), 0.0, 3.0)
    pings.append(pings[0])
    [(_, res)] = push_all(SonarFixer(CFG), pings)
    assert isinstance(res, Rejection) and "adjacent" in res.detail
    [(_, res1)] = push_all(SonarFixer(replace(CFG, min_beams=1, landmark_depth_m=3.0)), pings)
    assert isinstance(res1, SonarFix)


CLUTTER = Target(north_m=2.0, east_m=-6.0, depth_m=3.0, amplitude=250.0)  # a stronger buoy


def test_gate_rejects_stronger_clutter() -> None:
    pose = static(6.0, 2.0, 0.3)
    cfg = replace(CFG, gate_m=3.0)
    # Without a prediction the strongest consistent echo (the clutter) wins: wrong position.
    assert err_m(one_sweep(cfg, pose, targets=[LANDMARK, CLUTTER]), 6.0, 2.0) > 5.0
    # With a prediction 1.4 m off, only echoes implying a position within 3 m are kept.
    fix = one_sweep(cfg, pose, targets=[LANDMARK, CLUTTER], predicted=(7.0, 1.0))
    assert err_m(fix, 6.0, 2.0) < 0.15


def test_gate_with_bad_prediction_is_no_fix() -> None:
    cfg = replace(CFG, gate_m=2.0)
    res = one_sweep(cfg, static(6.0, 2.0, 0.3), predicted=(0.0, 12.0))
    assert isinstance(res, Rejection) and "within the gate" in res.detail


# -- depth ---------------------------------------------------------------------------------------
def test_slant_range_is_projected_with_the_depth_difference() -> None:
    deep = Target(north_m=20.0, east_m=10.0, depth_m=12.0)
    cfg = replace(CFG, landmark_depth_m=12.0)
    pose = static(8.0, 1.0, 0.0)  # rh = 15 m, dz = 10 m, slant 18 m
    fix = one_sweep(cfg, pose, depth_m=2.0, targets=[deep])
    assert isinstance(fix, SonarFix) and fix.slant_range_m == pytest.approx(18.03, abs=0.05)
    assert err_m(fix, 8.0, 1.0) < 0.2
    # Treating the slant range as horizontal (dz = 0) puts the vehicle about 3 m too far away.
    flat = replace(CFG, landmark_depth_m=2.0)
    assert err_m(one_sweep(flat, pose, depth_m=2.0, targets=[deep]), 8.0, 1.0) > 2.5


def test_echo_shorter_than_the_depth_difference_is_no_fix() -> None:
    # Surveyed 30 m deeper than the vehicle: an 18 m echo cannot be that landmark.
    cfg = replace(CFG, landmark_depth_m=32.0)
    res = one_sweep(cfg, static(8.0, 1.0, 0.0), depth_m=2.0)
    assert isinstance(res, Rejection) and res.reason is RejectReason.NO_FIX


# -- sweep rules ---------------------------------------------------------------------------------
def test_sector_scan_ends_at_reversal() -> None:
    forth = tuple(range(0, 101))
    back = tuple(range(99, -1, -1))
    scan = Scan(angles_grad=forth + back + forth[1:3])
    pings = synth_sweep(static(5.0, 3.0, 0.0), 3.0, [LANDMARK], scan)
    results = push_all(SonarFixer(CFG), pings)
    # A sweep ends at the first ping of the way back and again at the first ping forward.
    assert [k for k, _ in results] == [101, 201]
    for _, fix in results:
        assert err_m(fix, 5.0, 3.0) < 0.15


def test_sweep_span_closes_a_sector_at_its_last_ping() -> None:
    scan = Scan(angles_grad=tuple(range(0, 101)))
    pings = synth_sweep(static(5.0, 3.0, 0.0), 3.0, [LANDMARK], scan)
    results = push_all(SonarFixer(replace(CFG, sweep_span_rad=100 * GRAD)), pings)
    assert [k for k, _ in results] == [100]
    assert err_m(results[0][1], 5.0, 3.0) < 0.15


def test_head_jump_ends_the_sweep_and_reset_drops_it() -> None:
    scan = Scan(angles_grad=(*range(0, 60), *range(200, 202)))
    pings = synth_sweep(static(5.0, 3.0, 0.0), 3.0, [LANDMARK], scan)
    assert [k for k, _ in push_all(SonarFixer(CFG), pings)] == [60]
    fixer = SonarFixer(CFG)
    push_all(fixer, pings[:60])
    fixer.reset()
    assert push_all(fixer, pings[60:]) == []


def test_pings_without_navigation_are_counted_not_used() -> None:
    pings = synth_sweep(static(5.0, 3.0, 0.0), 3.0, [LANDMARK])
    pings = [(p, math.nan if 20 <= k < 40 else h, d) for k, (p, h, d) in enumerate(pings)]
    pings.append(pings[0])
    fixer = SonarFixer(CFG)
    [(_, res)] = push_all(fixer, pings)
    assert isinstance(res, Rejection)  # the landmark's beams (about 28 grad) had no heading
    assert fixer.stats() == {
        "pings": 401,
        "no_navigation": 20,
        "sweeps": 1,
        "fixes": 0,
        "no_fix": 1,
    }


def test_through_the_wire_codec() -> None:
    """Encode, stream through Ping360Codec in odd chunks, fix: same answer as direct."""
    pings = synth_sweep(static(12.0, 22.0, 2.0), 3.0, [LANDMARK])
    pings.append(pings[0])
    stream = b"".join(encode_device_data(p) for p, _, _ in pings)
    codec = Ping360Codec("ping360")
    decoded = [
        f
        for i in range(0, len(stream), 997)
        for f in codec.feed(stream[i : i + 997], 0.0)
        if isinstance(f, SonarPing)
    ]
    assert len(decoded) == len(pings)
    fixer = SonarFixer(CFG)
    results = [fixer.push_ping(p, h, d) for p, (_, h, d) in zip(decoded, pings, strict=True)]
    fix = results[-1]
    assert fix is not None and err_m(fix, 12.0, 22.0) < 0.15
    direct = one_sweep(CFG, static(12.0, 22.0, 2.0))
    assert isinstance(fix, SonarFix) and isinstance(direct, SonarFix)
    assert (fix.north_m, fix.east_m) == pytest.approx((direct.north_m, direct.east_m), abs=1e-6)


@pytest.mark.parametrize(
    "bad",
    [
        {"speed_of_sound_mps": 0.0},
        {"min_range_m": -1.0},
        {"max_range_m": 0.5},
        {"min_beams": 0},
        {"gate_m": 0.0},
        {"sweep_span_rad": 7.0},
        {"landmark_north_m": math.nan},
        {"heading_sigma_rad": -0.1},
    ],
)
def test_config_rejects_bad_values(bad: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        replace(CFG, **bad)


def test_histogram_median_equals_numpy_median() -> None:
    from drivers.sonar import median_u8

    rng = np.random.default_rng(7)
    assert median_u8(np.zeros(0, dtype=np.uint8)) == 0.0
    for n in (1, 2, 3, 4, 255, 256, 1024, 1201):
        for hi in (2, 256):
            a = rng.integers(0, hi, n).astype(np.uint8)
            assert median_u8(a) == float(np.median(a))
