"""Correct at every sensor rate, end to end on recorded sessions.

* the service builds exactly the training table's rows (one row builder, one DVL hold), row
  by row, NaNs included, on a session whose INS, DVL and reference run at different rates and
  whose DVL loses bottom lock;
* the regression of INS rates: a seeded dive recorded at INS 50 Hz gives every online
  estimator the RMSE it gives at 20 Hz (the bug: every INS frame moved the vehicle 50 ms worth
  of DVL velocity), with no lag;
* a model that cannot serve the measured INS rate is a clear error, never a scaled position.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.config import engine_and_mavlink_without_file
from companion.research.table import build_table
from companion.service.run import replay_bridge
from companion.service.track_score import score_session
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate, with_overrides

ESTIMATORS = ("fusion", "ekf", "fixed_lag")


def _session(tmp: Path, name: str, seconds: float, overrides: dict[str, object]) -> Path:
    cfg = with_overrides(
        SimConfig(scenario="s2", depth_m=0.3, duration_s=seconds, seed=5), overrides
    )
    return write_session(simulate(cfg), tmp / name)


@pytest.fixture(scope="module")
def mixed_rates(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """INS 50 Hz, DVL 5 Hz with frequent bottom-lock losses (stale rows), RTK 10 Hz."""
    return _session(
        tmp_path_factory.mktemp("rows"),
        "mixed",
        40.0,
        {
            "ins.rate_hz": 50.0,
            "dvl.rate_hz": 5.0,
            "dvl.gap_rate_per_s": 0.15,
            "dvl.gap_mean_s": 2.5,
            "rtk.rate_hz": 10.0,
        },
    )


def test_the_service_runs_exactly_the_training_rows(mixed_rates: Path) -> None:
    traj, stats = build_table(mixed_rates)
    rows: list = []
    bridge = replay_bridge(mixed_rates, rows=rows)
    assert bridge.solutions > 0
    assert stats.dvl_stale_rows > 0  # the hold was exercised: some rows carry NaN DVL columns
    # The table starts at its first row with a DVL sample and a reference; the service builds
    # every row from the first INS frame on. The table's rows are the service's last n rows.
    n = traj.n_steps
    service = rows[len(rows) - n :]
    x = np.array([r.x for r in service])
    np.testing.assert_array_equal(x, traj.x)  # NaN == NaN here: the lost steps match too
    dt = np.array([r.dt_s for r in service])
    np.testing.assert_allclose(dt, traj.dt_s, rtol=0, atol=1e-12)
    assert sum(r.dvl_stale for r in service) == stats.dvl_stale_rows
    assert np.isnan(traj.x).any() and np.isnan(x).any()
    # The hold itself is the measured-rate rule: 2.5 intervals of the 5 Hz DVL, at least 1 s.
    assert bridge.nav.dvl_hold_s == pytest.approx(1.0)
    assert bridge.nav.ins_rate_hz == pytest.approx(50.0, rel=0.01)


@pytest.fixture(scope="module")
def dive_at(tmp_path_factory: pytest.TempPathFactory) -> dict[float, Path]:
    """One seeded 60 s dive recorded at INS 20 and 50 Hz (the same vehicle, the same sensor
    errors: only the INS output rate differs)."""
    tmp = tmp_path_factory.mktemp("dive")
    return {r: _session(tmp, f"ins{r:g}", 60.0, {"ins.rate_hz": r}) for r in (20.0, 50.0)}


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_ins_at_50hz_scores_as_at_20hz(dive_at: dict[float, Path], estimator: str) -> None:
    engine, _ = engine_and_mavlink_without_file({"engine": {"estimator": estimator}})
    shifts = (-0.2, 0.2)
    s20 = score_session(dive_at[20.0], engine_cfg=engine, shifts_s=shifts, skip_s=5.0)
    s50 = score_session(dive_at[50.0], engine_cfg=engine, shifts_s=shifts, skip_s=5.0)
    assert s20.ins_rate_hz == pytest.approx(20.0, rel=0.01)
    assert s50.ins_rate_hz == pytest.approx(50.0, rel=0.01)
    assert s20.rmse_m < 1.5  # sanity: the dive is navigated at all
    assert abs(s50.rmse_m - s20.rmse_m) <= 0.1 * s20.rmse_m + 0.05, (s20, s50)


def test_the_default_sends_without_lag(tmp_path: Path) -> None:
    """The issue's dive (s1, 0.3 m, 200 s, seed 4) at INS 20 Hz through what run / replay /
    demo send by default: shifting the reference by more than 0.1 s either way never lowers
    the RMSE (a default that blended late fixes into the present trailed by ~0.5 s)."""
    cfg = SimConfig(scenario="s1", depth_m=0.3, duration_s=200.0, seed=4)
    session = write_session(simulate(cfg), tmp_path / "dive")
    shifts = (-0.5, -0.4, -0.3, -0.2, 0.2, 0.3, 0.4, 0.5)
    s = score_session(session, shifts_s=shifts)
    assert all(v >= s.rmse_m for v in s.by_shift_s.values()), s


def test_a_model_that_cannot_serve_the_rate_is_an_error_not_a_position(
    tmp_path: Path,
) -> None:
    from companion.service.bridge import LoadedEngine
    from companion.service.nav import NavCore, NavSettings
    from companion.session.format import SessionReader
    from companion.session.replay import frontend_for
    from models.base import Standardizer, feature_names
    from models.lstm import LstmModel

    names = feature_names(False)
    rng = np.random.default_rng(0)
    d, h = len(names), 4
    lstm = LstmModel(
        names,
        Standardizer(np.zeros(d), np.ones(d)),
        Standardizer(np.zeros(2), np.ones(2)),
        rng.normal(size=(4 * h, d)) * 0.1,
        rng.normal(size=(4 * h, h)) * 0.1,
        np.zeros(4 * h),
        np.zeros(4 * h),
        rng.normal(size=(2, h)) * 0.01,
        np.zeros(2),
        window=10,
        rate_hz=20.0,
    )
    session = _session(tmp_path, "slow", 20.0, {"ins.rate_hz": 5.0})
    reader = SessionReader(session)
    fe = frontend_for(reader)
    eng = LoadedEngine(lstm, NavCore(lstm).params, NavCore(lstm).options, ())
    nav = eng.nav(NavSettings())
    from companion.service.bridge import Bridge

    bridge = Bridge(fe, nav, clock=lambda: 0.0)
    from companion.session.acquire import Acquisition
    from companion.session.replay import SessionTransport

    acq = Acquisition([SessionTransport(reader)], threaded=False)
    while not acq.finished:
        for rec in acq.poll(0.05):
            bridge.push(rec)
    acq.stop()
    assert bridge.solutions == 0
    assert nav.rate_error is not None and "20 Hz" in nav.rate_error and "5" in nav.rate_error
    assert bridge.engine_state() == "rate_unsupported"
    assert bridge.status()["engine"]["rate_error"] == nav.rate_error
