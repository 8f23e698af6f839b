"""The injected errors match their configuration over a long run (statistics within tolerance)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from companion.sim.sensors import dvl_true_velocity
from companion.sim.simulator import SimConfig, SimResult, simulate, with_overrides
from companion.sim.sonar import GRAD, SAMPLE_TICK_S
from drivers.frames import SonarFix, SonarPing
from drivers.sonar import SonarFixConfig, SonarFixer


@cache
def _long_run() -> SimResult:
    """10 minutes, with rates raised where a statistic needs many events."""
    cfg = with_overrides(
        SimConfig(scenario="random", depth_m=0.6, duration_s=600.0, seed=77),
        {
            "usbl.interval_s": 0.2,
            "usbl.interval_jitter_s": 0.005,
            "usbl.bearing_bias_deg": 0.0,
            "dvl.spike_prob": 0.01,
            "dvl.gap_rate_per_s": 0.05,
        },
    )
    return simulate(cfg)


def test_gyro_and_accelerometer_white_noise_match_the_noise_densities() -> None:
    res = _long_run()
    ins, cfg, tr = res.ins, res.config.ins, res.trajectory
    t = ins.t_valid_s - res.timebase.host_start_s
    gyro_err = ins.rate_radps - tr.sample("rate_body_radps", t) - ins.gyro_bias_radps
    assert gyro_err.std(axis=0) == pytest.approx([cfg.gyro_white_sigma_radps()] * 3, rel=0.04)
    # 0.0035 deg/s/sqrt(Hz) at 20 Hz -> 2.73e-4 rad/s per sample.
    assert cfg.gyro_white_sigma_radps() == pytest.approx(2.73e-4, rel=0.01)
    acc_err = ins.force_mps2 - tr.sample("force_body_mps2", t) - ins.accel_bias_mps2
    assert acc_err.std(axis=0) == pytest.approx([cfg.accel_white_sigma_mps2()] * 3, rel=0.04)
    # The bias stays within a few sigma of turn-on + instability over the run.
    lim = (
        math.radians(cfg.gyro_turn_on_bias_dps) * 5
        + math.radians(cfg.gyro_bias_instability_dph / 3600) * 5
    )
    assert np.abs(ins.gyro_bias_radps).max() < lim


def test_ahrs_heading_error_is_degrees_and_slowly_varying() -> None:
    ins = _long_run().ins
    err = np.degrees(ins.heading_error_rad)
    assert 0.5 < err.std() < 3.0
    assert np.abs(err).max() < 10.0
    # Slowly varying: step-to-step changes are far smaller than the error itself.
    assert np.abs(np.diff(err)).mean() < 0.15


def test_dvl_white_noise_matches_percent_of_speed_plus_floor() -> None:
    res = _long_run()
    d, cfg = res.dvl, res.config.dvl
    ok = d.valid & ~d.spike
    z = (d.velocity_mps[ok] - d.true_velocity_mps[ok]) / d.noise_sigma_mps[ok, None]
    assert z.std(axis=0) == pytest.approx([1.0, 1.0, 1.0], rel=0.04)
    speed = np.linalg.norm(d.true_velocity_mps, axis=1)
    near = 1.0 + cfg.surface_noise_gain * math.exp(-0.6 / cfg.surface_decay_m)
    np.testing.assert_allclose(d.noise_sigma_mps, (0.004 * speed + 0.003) * near)


def test_dvl_scale_factor_misalignment_and_lever_arm() -> None:
    cfg = SimConfig().dvl
    v = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    out = dvl_true_velocity(cfg, v, np.zeros_like(v))
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), [1.003, 0.5015], rtol=1e-12)
    # 0.8 deg yaw misalignment: forward motion shows up on the DVL's y axis.
    assert out[0, 1] == pytest.approx(-math.sin(math.radians(0.8)) * 1.003, rel=0.01)
    # A pure yaw rate moves the (forward-mounted) head sideways: omega x lever arm.
    rot = dvl_true_velocity(cfg, np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
    assert rot[0, 1] == pytest.approx(cfg.lever_arm_m[0] * 1.003, rel=0.01)


def test_dvl_spikes_gaps_and_lock_loss() -> None:
    res = _long_run()
    d, cfg = res.dvl, res.config.dvl
    n_lock = int(d.bottom_lock.sum())
    p = 0.01
    assert d.spike.sum() == pytest.approx(p * n_lock, abs=4 * math.sqrt(p * n_lock))
    starts = int(np.sum(d.gap[1:] & ~d.gap[:-1]))
    near = 1.0 + cfg.surface_gap_gain * math.exp(-0.6 / cfg.surface_decay_m)
    expect = 0.05 * near * 600.0
    assert starts == pytest.approx(expect, abs=4 * math.sqrt(expect) + 2)
    assert np.all(np.isnan(d.velocity_mps[~d.valid]))
    assert np.all(np.isnan(d.altitude_m[~d.bottom_lock]))
    # Above the maximum altitude the DVL loses the bottom, and only there (besides gaps).
    shallow = simulate(
        with_overrides(
            SimConfig(duration_s=120.0, seed=3),
            {"dvl.max_altitude_m": 4.6, "dvl.gap_rate_per_s": 0.0},
        )
    )
    sd = shallow.dvl
    assert 0 < sd.above_max_altitude.sum() < sd.valid.size
    np.testing.assert_array_equal(sd.bottom_lock, sd.true_altitude_m <= 4.6)


def test_usbl_latency_is_range_over_sound_speed_plus_processing() -> None:
    res = _long_run()
    u, cfg = res.usbl, res.config.usbl
    extra = (
        u.t_ready_s - u.t_valid_s - u.slant_range_m / cfg.sound_speed_mps - cfg.processing_latency_s
    )
    assert extra.min() >= 0.0
    # Half-normal jitter: mean sigma * sqrt(2 / pi).
    assert extra.mean() == pytest.approx(cfg.processing_jitter_s * math.sqrt(2 / math.pi), rel=0.1)
    assert np.all(u.t_ready_s > u.t_valid_s + u.slant_range_m / 1500.0)


def test_usbl_outliers_dropouts_and_noise_growth() -> None:
    res = _long_run()
    u, cfg = res.usbl, res.config.usbl
    n_sent = int(u.sent.sum())
    assert n_sent > 2000
    frac = u.outlier.sum() / n_sent
    assert frac == pytest.approx(cfg.outlier_prob, abs=4 * math.sqrt(0.03 * 0.97 / n_sent))
    p_drop = cfg.dropout_probability(u.slant_range_m)
    sd = math.sqrt(float(np.sum(p_drop * (1 - p_drop))))
    assert (~u.sent).sum() == pytest.approx(p_drop.sum(), abs=4 * sd)
    err = np.hypot(*(u.meas_ned_m[:, :2] - u.true_ned_m[:, :2]).T)
    inl = u.sent & ~u.outlier
    # The error scales with the configured 1-sigma figure (range error + bearing x range).
    ratio = np.sqrt(np.mean((err[inl] / u.accuracy_m[inl]) ** 2))
    assert ratio == pytest.approx(1.0, abs=0.12)
    assert np.median(err[u.outlier]) > 5.0
    assert err[u.outlier].max() < cfg.outlier_max_m + 5 * u.accuracy_m.max()
    assert cfg.dropout_probability(np.array([0.0, 200.0, 2000.0])).tolist() == pytest.approx(
        [0.05, 0.30, 1.0]
    )


def test_sonar_scans_yield_fixes_only_when_the_landmark_is_visible() -> None:
    res = simulate(SimConfig(scenario="s1", duration_s=90.0, seed=8))
    s, cfg, tr = res.sonar, res.config.sonar, res.trajectory
    hs = res.timebase.host_start_s
    fixer = SonarFixer(
        SonarFixConfig(
            landmark=s.landmark.name,
            landmark_north_m=s.landmark.north_m,
            landmark_east_m=s.landmark.east_m,
            landmark_depth_m=s.landmark.depth_m,
            lever_arm_forward_m=cfg.lever_arm_m[0],
            max_range_m=cfg.range_m - 0.5,
        )
    )
    heading = tr.sample("att_rad", s.t_tx_s - hs)[:, 0]
    depth = tr.sample("pos_ned_m", s.t_tx_s - hs)[:, 2]
    errors = []
    for i in range(s.t_tx_s.size):
        ping = SonarPing(
            "sonar",
            float(s.t_ready_s[i]),
            float(s.angle_grad[i]) * GRAD,
            cfg.gain_setting,
            1,
            cfg.transmit_duration_s,
            s.sample_ticks * SAMPLE_TICK_S,
            cfg.transmit_frequency_hz,
            s.intensities[i].tobytes(),
            t_valid_s=float(s.t_tx_s[i]),
        )
        out = fixer.push_ping(ping, float(heading[i]), float(depth[i]))
        if isinstance(out, SonarFix):
            j = int(np.argmin(np.abs(s.t_tx_s - out.t_valid_s)))
            assert s.landmark_visible[j], "a fix from a ping that cannot see the landmark"
            p = tr.sample("pos_ned_m", np.array([out.t_valid_s - hs]))[0]
            errors.append(math.hypot(out.north_m - p[0], out.east_m - p[1]))
    assert len(errors) >= 10
    assert np.median(errors) < 0.6
    assert s.landmark_visible.any() and not s.landmark_visible.all()
