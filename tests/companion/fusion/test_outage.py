"""Learning through DVL outages: the outage velocity model, its bridge under any model, the
outage study."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from companion.research.outages import end_errors, find_outages, outage_table
from drivers.errors import EstimatorError
from models.base import BASE_FEATURES
from models.dead_reckoning import DeadReckoning, DeadReckoningSettings
from models.outage import (
    OutageBridge,
    OutageFiller,
    OutageSettings,
    _Prepared,
    fit_outage_velocity,
)
from models.registry import load_model
from models.trajectory import Trajectory

IX = {n: i for i, n in enumerate(BASE_FEATURES)}
DVL = [IX["dvl_vx_mps"], IX["dvl_vy_mps"], IX["dvl_vz_mps"]]
DT = 0.05


def _vehicle(seed: int, n: int = 8000, outages: tuple[tuple[float, float], ...] = ()) -> Trajectory:
    """A vehicle near the surface: waves add a 6 s orbital velocity to the DVL's reading, and
    it slows down and slips sideways in its turns; ``outages``: (start s, length s) where
    the DVL reads NaN."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    r = 0.12 * np.sin(2 * math.pi * t / 90.0 + seed) * (np.sin(2 * math.pi * t / 45.0) > 0.2)
    psi = (seed + np.cumsum(r) * DT) % (2 * math.pi)
    wave = 0.07 * np.sin(2 * math.pi * t / 6.0 + 0.3 * seed)
    u = 1.0 - 1.5 * np.abs(r) + wave
    v = 0.4 * r + 0.5 * wave
    cp, sp = np.cos(psi), np.sin(psi)
    inc = np.stack([cp * u - sp * v, sp * u + cp * v], 1) * DT
    truth = np.cumsum(inc, axis=0)
    x = np.zeros((n, len(BASE_FEATURES)))
    x[:, IX["heading_rad"]] = psi
    x[:, IX["rate_z_radps"]] = r
    x[:, IX["force_z_mps2"]] = -9.81
    x[:, IX["dvl_vx_mps"]] = u + rng.normal(0, 0.005, n)
    x[:, IX["dvl_vy_mps"]] = v + rng.normal(0, 0.005, n)
    for a, d in outages:
        x[(t >= a) & (t < a + d), DVL[0] : DVL[2] + 1] = np.nan
    nan = np.full((n, 2), np.nan)
    return Trajectory(
        x, BASE_FEATURES, np.full(n, DT), truth, np.zeros(2), nan, nan,
        np.full(n, np.nan), np.full(n, np.nan), f"o{seed}",
    )  # fmt: skip


def _velocity() -> object:
    return fit_outage_velocity([_vehicle(s) for s in range(4)])


def test_the_filler_computes_the_features_the_fit_used() -> None:
    vel = fit_outage_velocity([_vehicle(s) for s in range(2)])
    traj = _vehicle(7, 3000)
    s = 1500
    rows = np.arange(s + 1, s + 600)
    pr = _Prepared(traj)
    expected = (
        traj.x[s, DVL[:2]] + pr.features_after(s, rows, vel.settings.bias_window_s) @ vel.weights
    )
    x = traj.x.copy()
    x[s + 1 :, DVL[0] : DVL[2] + 1] = np.nan
    filler = OutageFiller(vel, BASE_FEATURES)
    out = [filler.fill(row, DT) for row in x]
    got = np.array([o[0][DVL[:2]] for o in out])[rows]
    np.testing.assert_allclose(got, expected, atol=1e-9)
    ages = np.array([o[1] for o in out])
    assert np.all(np.isnan(ages[: s + 1]))
    np.testing.assert_allclose(ages[rows], (rows - s) * DT, atol=1e-6)


def test_the_bridge_beats_the_hold_and_dead_reckoning_through_outages() -> None:
    vel = _velocity()
    dr = DeadReckoning(BASE_FEATURES)
    hold = DeadReckoning(BASE_FEATURES, DeadReckoningSettings(hold_s=120.0))
    bridge = OutageBridge(dr, vel)
    test = [_vehicle(s, outages=((80.0, 40.0), (250.0, 55.0))) for s in (11, 12, 13)]
    errs = {
        n: [e for _, e in end_errors(m, test)]
        for n, m in (("dr", dr), ("hold", hold), ("bridge", bridge))
    }
    assert len(errs["dr"]) == 6
    assert np.mean(errs["bridge"]) <= 0.5 * np.mean(errs["dr"])
    assert np.mean(errs["bridge"]) < 0.8 * np.mean(errs["hold"]), errs


def test_the_stepper_equals_predict_and_the_file_round_trips(tmp_path: Path) -> None:
    bridge = OutageBridge(DeadReckoning(BASE_FEATURES), _velocity())
    traj = _vehicle(20, 4000, outages=((5.0, 10.0), (60.0, 30.0)))
    x = traj.x.copy()
    x[:40, DVL[0]] = np.nan  # no valid DVL yet: nothing to hold
    batch = bridge.predict(x, traj.dt_s)
    st = bridge.stepper()
    rows = [st.step(r, DT) for r in x]
    np.testing.assert_allclose(np.array([r[0] for r in rows]), batch.increment_m, atol=1e-12)
    assert batch.variance_m2 is not None
    np.testing.assert_allclose(np.array([r[1] for r in rows]), batch.variance_m2, rtol=1e-9)
    assert np.all(np.isnan(batch.increment_m[:40]))
    lost = np.arange(1200, 1800)  # the 30 s outage: bridged, its variance growing
    assert np.all(np.isfinite(batch.increment_m[lost]))
    assert np.all(np.diff(batch.variance_m2[lost, 0]) >= 0) and batch.variance_m2[lost[-1], 0] > 0
    bridge.save(tmp_path / "b.npz")
    back = load_model(tmp_path / "b.npz")
    assert back.kind == "outage_bridge"
    np.testing.assert_array_equal(back.predict(x, traj.dt_s).increment_m, batch.increment_m)


def test_an_outage_longer_than_max_age_is_lost_again() -> None:
    vel = dataclasses.replace(_velocity(), settings=OutageSettings(max_age_s=10.0))
    bridge = OutageBridge(DeadReckoning(BASE_FEATURES), vel)
    traj = _vehicle(21, 2000, outages=((20.0, 30.0),))
    inc = bridge.predict(traj.x, traj.dt_s).increment_m
    t = traj.t_s
    assert np.all(np.isfinite(inc[(t > 20.2) & (t < 29.8)]))
    assert np.all(np.isnan(inc[(t > 30.2) & (t < 49.8)]))


def test_the_outage_study_finds_each_outage_and_scores_it() -> None:
    traj = _vehicle(30, 6000, outages=((50.0, 20.0), (150.0, 5.0), (200.0, 45.0)))
    spans = find_outages(traj)
    assert len(spans) == 2  # the 5 s loss is not an outage
    (s, e), _ = spans
    assert traj.t_s[e] - traj.t_s[s] == pytest.approx(20.0, abs=0.11)
    dr = DeadReckoning(BASE_FEATURES)
    errs = end_errors(dr, [traj])
    moved = np.linalg.norm(traj.truth_ne[e] - traj.truth_ne[s])
    assert errs[0][1] == pytest.approx(moved)  # today's dead reckoning stands still
    table = outage_table(
        {"dead_reckoning": dr, "outage_bridge": OutageBridge(dr, _velocity())}, [traj]
    )
    cells = table["rows"]["outage_bridge"]
    assert cells["all"]["outages"] == 2 and cells["10-30"]["outages"] == 1
    assert cells["30-60"]["outages"] == 1
    assert cells["all"]["vs_dead_reckoning"] < 0.2


def test_bad_settings_and_too_little_data_are_clear_errors() -> None:
    with pytest.raises(EstimatorError, match="max_age_s"):
        OutageSettings(max_age_s=0.0)
    with pytest.raises(EstimatorError, match="synthetic outage"):
        fit_outage_velocity([_vehicle(1, 100)])


def test_a_damaged_model_file_is_one_clear_error(tmp_path: Path) -> None:
    good = tmp_path / "b.npz"
    OutageBridge(DeadReckoning(BASE_FEATURES), _velocity()).save(good)
    data = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[:2000])
    flipped = bytearray(data)
    for i in range(500, len(flipped), 997):
        flipped[i] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    (tmp_path / "text.npz").write_text("hello\n")
    for name, words in (
        ("trunc.npz", "damaged archive"),
        ("flip.npz", "not a"),
        ("text.npz", "not an .npz archive"),
    ):
        with pytest.raises(EstimatorError, match=words) as err:
            load_model(tmp_path / name)
        assert name in str(err.value) and "pickle" not in str(err.value)
