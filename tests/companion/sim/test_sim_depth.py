"""Near-surface wave effects decay with immersion depth (the paper's 0.3 / 0.6 / 0.9 m study)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from companion.sim.simulator import SimConfig, SimResult, simulate, with_overrides
from companion.sim.waves import WaveConfig, WaveField

DEPTHS = (0.3, 0.6, 0.9)


@cache
def _run(depth: float) -> SimResult:
    # Same seed: same track, same sea; only the immersion differs.
    return simulate(SimConfig(scenario="s1", depth_m=depth, duration_s=120.0, seed=12))


def _wave_part(res: SimResult) -> dict[str, float]:
    """Spread of the fast (wave-band) motion: the signal minus its 3-s moving average."""
    tr = res.trajectory
    k = round(3.0 / tr.dt_s)
    kernel = np.ones(k) / k

    def hp(x: np.ndarray) -> float:
        return float(np.std(x - np.convolve(x, kernel, mode="same"))[()]) if x.size else 0.0

    d = res.dvl
    ok = d.valid
    return {
        "pitch_rate": hp(tr.rate_body_radps[:, 1]),
        "roll_rate": hp(tr.rate_body_radps[:, 0]),
        "accel_down": hp(tr.acc_ned_mps2[:, 2]),
        "accel_forward": hp(tr.force_body_mps2[:, 0]),
        "pitch": hp(tr.att_rad[:, 1]),
        "dvl_forward": hp(d.velocity_mps[ok, 0]),
        "dvl_down": hp(d.velocity_mps[ok, 2]),
    }


def test_wave_disturbance_decays_with_depth() -> None:
    stats = [_wave_part(_run(d)) for d in DEPTHS]
    for key in stats[0]:
        a, b, c = (s[key] for s in stats)
        assert a > b > c, key
    # Measurably different: at 0.9 m most of the 0.3 m disturbance is gone.
    assert stats[2]["pitch_rate"] < 0.6 * stats[0]["pitch_rate"]
    assert stats[2]["accel_down"] < 0.6 * stats[0]["accel_down"]


def test_attenuation_follows_exp_minus_kz() -> None:
    wf = WaveField(
        WaveConfig(components=1, min_freq_ratio=0.999, max_freq_ratio=1.001),
        np.random.default_rng(0),
    )
    k = float(wf.k_radpm[0])
    for z in DEPTHS:
        assert wf.attenuation(z) == pytest.approx(math.exp(-k * z), rel=1e-9)
    full = WaveField(WaveConfig(), np.random.default_rng(0))
    att = [full.attenuation(z) for z in DEPTHS]
    assert att[0] > att[1] > att[2]
    assert 4.0 * full.surface_rms_m() == pytest.approx(WaveConfig().significant_height_m, rel=1e-9)


def test_dvl_noise_and_gaps_are_worse_near_the_surface() -> None:
    sig = [float(np.median(_run(d).dvl.noise_sigma_mps)) for d in DEPTHS]
    assert sig[0] > sig[1] > sig[2]
    cfg = SimConfig().dvl
    assert sig[0] / sig[2] == pytest.approx(
        (1 + math.exp(-0.3 / cfg.surface_decay_m)) / (1 + math.exp(-0.9 / cfg.surface_decay_m)),
        rel=0.1,
    )


def test_pressure_depth_reads_the_mean_depth_through_the_heave() -> None:
    res = simulate(
        with_overrides(
            SimConfig(scenario="s1", depth_m=0.3, duration_s=60.0, seed=12),
            {"vehicle.depth_error_m": 0.0, "pressure.noise_m": 0.0},
        )
    )
    p = res.pressure
    heave = float(np.std(p.true_depth_m))
    reading = float(np.std(p.depth_m))
    assert heave > 0.005
    # The dynamic pressure head cancels the part of the heave that follows the water: what is
    # left is the 20 % of the particle motion the vehicle does not follow (heave_response 0.8).
    assert reading == pytest.approx(heave * 0.2 / 0.8, rel=0.1)
    assert p.depth_m.mean() == pytest.approx(0.3 + p.offset_m, abs=0.005)
