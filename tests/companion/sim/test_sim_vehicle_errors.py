"""The vehicle's own errors: residual hard iron fixed per vehicle, long DVL outages."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from companion.sim.sensors import outage_intervals
from companion.sim.simulator import SimConfig, SimResult, simulate, with_overrides

QUIET_INS = {
    "ins.heading_turn_on_deg": 0.0,
    "ins.heading_drift_deg": 0.0,
    "ins.heading_noise_deg": 0.0,
    "ins.dynamic_tilt_gain": 0.0,
}


def _run(seed: int, extra: dict[str, object] | None = None, duration_s: float = 240.0) -> SimResult:
    cfg = with_overrides(
        SimConfig(scenario="random", depth_m=0.6, duration_s=duration_s, seed=seed),
        {**QUIET_INS, **(extra or {})},
    )
    return simulate(cfg)


def _deviation_phase_deg(res: SimResult) -> tuple[float, float]:
    """Amplitude (deg) and phase (deg) of the heading error as ``A sin(psi + phase)``."""
    ins = res.ins
    t = ins.t_valid_s - res.timebase.host_start_s
    psi = res.trajectory.sample("att_rad", t)[:, 0]
    a = np.stack([np.sin(psi), np.cos(psi)], axis=1)
    (c_sin, c_cos), *_ = np.linalg.lstsq(a, ins.heading_error_rad, rcond=None)
    # A sin(psi + p) = A cos p sin psi + A sin p cos psi
    return math.degrees(math.hypot(c_sin, c_cos)), math.degrees(math.atan2(c_cos, c_sin))


def test_the_hard_iron_is_the_vehicle_s_with_a_small_per_session_jitter() -> None:
    cfg = SimConfig().ins
    phases = []
    for seed in (1, 2, 3):
        amp, phase = _deviation_phase_deg(_run(seed))
        assert amp == pytest.approx(cfg.heading_deviation_deg, rel=0.02)
        assert (
            abs(phase - cfg.heading_deviation_phase_deg) <= cfg.heading_deviation_jitter_deg + 0.5
        )
        phases.append(phase)
    assert np.ptp(phases) > 0.1  # each session perturbs it
    # Without the jitter every session is the same vehicle; --set changes the vehicle.
    fixed = [
        _deviation_phase_deg(_run(s, {"ins.heading_deviation_jitter_deg": 0.0}))[1] for s in (1, 2)
    ]
    assert fixed == pytest.approx([cfg.heading_deviation_phase_deg] * 2, abs=0.05)
    other = _run(
        1, {"ins.heading_deviation_jitter_deg": 0.0, "ins.heading_deviation_phase_deg": -120.0}
    )
    assert _deviation_phase_deg(other)[1] == pytest.approx(-120.0, abs=0.05)


def test_outage_intervals_follow_their_settings() -> None:
    rng = np.random.default_rng(5)
    iv = outage_intervals(rng, 200 * 3600.0, 6.0, 40.0)
    lengths = np.array([b - a for a, b in iv])
    assert lengths.min() >= 20.0 and lengths.max() <= 60.0
    assert all(b1 <= a2 for (_, b1), (a2, _) in itertools.pairwise(iv))  # never overlap
    assert len(iv) / 200.0 == pytest.approx(6.0, rel=0.1)
    assert outage_intervals(rng, 3600.0, 0.0, 40.0) == []


def _invalid_runs_s(res: SimResult) -> list[tuple[float, float]]:
    d = res.dvl
    t = d.t_valid_s - res.timebase.host_start_s
    bad = ~d.valid
    runs, start = [], None
    for ti, b in zip(t, bad, strict=True):
        if b and start is None:
            start = ti
        elif not b and start is not None:
            runs.append((start, ti))
            start = None
    return [(a, b) for a, b in runs if b - a >= 10.0]


def test_long_dvl_outages_are_the_same_at_every_dvl_rate() -> None:
    extra = {"dvl.outage_per_h": 40.0, "dvl.outage_mean_s": 30.0}
    at20 = _invalid_runs_s(_run(4, extra, 600.0))
    at5 = _invalid_runs_s(_run(4, {**extra, "dvl.rate_hz": 5.0}, 600.0))
    assert at20, "600 s at 40 outages per hour must lose the bottom for long at least once"
    assert len(at20) == len(at5)
    for (a20, b20), (a5, b5) in zip(at20, at5, strict=True):
        assert a20 == pytest.approx(a5, abs=0.3) and b20 == pytest.approx(b5, abs=0.3)
        assert 15.0 - 0.3 <= b20 - a20 <= 45.0 + 2.0  # merged with a short gap at most
    assert _invalid_runs_s(_run(4, None, 600.0)) == []  # the default: no long outages
    drawn = _run(4, extra, 600.0).dvl.outages_s  # what sim.json writes as drawn
    assert len(drawn) >= len(at20) and all(15.0 <= b - a <= 45.0 for a, b in drawn[:-1])


def test_outage_settings_are_checked() -> None:
    for bad in ({"dvl.outage_per_h": -1.0}, {"dvl.outage_mean_s": 0.0}):
        with pytest.raises(Exception, match="outage"):
            with_overrides(SimConfig(), bad)


def test_a_bad_outage_setting_is_one_line_naming_it_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli.main import main

    out = str(tmp_path / "s")
    assert main(["simulate", "--scenario", "s1", "--out", out, "--set", "dvl.outage_per_h=-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "outage_per_h" in err[0]
    assert err[0].startswith("companion simulate: error: ") and "simulate: simulate:" not in err[0]
    assert "error: simulate:" not in err[0]


def test_inspect_and_sim_json_show_the_outages(tmp_path: Path) -> None:
    import json

    from companion.session.inspect import format_report, inspect_session
    from companion.sim.session_out import write_session

    cfg = with_overrides(
        SimConfig(scenario="s1", depth_m=0.6, duration_s=150.0, seed=4),
        {"dvl.outage_per_h": 60.0, "dvl.outage_mean_s": 20.0, "dvl.gap_rate_per_s": 0.0},
    )
    res = simulate(cfg)
    assert res.dvl.outages_s, "150 s at 60 outages an hour: at least one"
    write_session(res, tmp_path / "s")
    drawn = json.loads((tmp_path / "s" / "sim.json").read_text())["drawn"]["dvl_outages_s"]
    assert drawn == [
        [pytest.approx(a, abs=1e-3), pytest.approx(b, abs=1e-3)] for a, b in res.dvl.outages_s
    ]
    rep = inspect_session(tmp_path / "s")
    lost = rep["sources"]["dvl"]["kinds"]["dvl"]["lock_lost"]
    longest = max(b - a for a, b in res.dvl.outages_s)
    assert lost["count"] >= len(res.dvl.outages_s)
    assert lost["longest_s"] == pytest.approx(longest, abs=0.2)
    assert "no bottom-locked velocity" in format_report(rep)
