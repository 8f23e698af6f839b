"""GTSAM smoothers: the fixed-lag online estimator and the post-mission batch smoother.

A synthetic dive with a known DVL scale error, heading offset, fix noise, latency and outliers
(the model the smoothers assume), so every claim has a known answer.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import C, X

from calib.blend import FixKind, FixReason
from calib.metrics import consistency, rmse
from companion.fusion.gtsam_batch import REJECTED, USED, smooth_batch, whole_problem
from companion.fusion.gtsam_smoother import (
    FixedLagSmoother,
    SmootherParams,
    calibration_of,
    default_prediction,
    increment_matrix,
    motion_factor,
    run_fixed_lag,
)
from drivers.errors import ConfigError, EstimatorError
from models.base import BASE_FEATURES
from models.trajectory import Trajectory

DT = 0.05


def synth(
    n: int = 1200,
    *,
    scale: float = 1.02,
    offset_deg: float = 2.0,
    fix_sigma_m: float = 0.3,
    fix_every: int = 20,
    latency_steps: int = 0,
    outliers: int = 0,
    seed: int = 0,
    dvl_sigma_mps: float = 0.01,
) -> tuple[Trajectory, np.ndarray]:
    """A dive whose true increment is ``s R(psi + b) v_dvl dt``; returns it and the outlier rows."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, n + 1) * DT
    heading = 0.3 + 0.8 * np.sin(2 * np.pi * t / 40.0)  # INS heading (rad)
    v_true = np.stack([np.full(n, 1.0), 0.1 * np.sin(2 * np.pi * t / 13.0)], axis=1)
    b = math.radians(offset_deg)
    ang = heading + b
    c, s = np.cos(ang), np.sin(ang)
    inc = np.stack([c * v_true[:, 0] - s * v_true[:, 1], s * v_true[:, 0] + c * v_true[:, 1]], 1)
    p0 = np.array([10.0, -5.0])
    truth = p0 + np.cumsum(inc * DT, axis=0)
    v_dvl = v_true / scale + rng.normal(0.0, dvl_sigma_mps, (n, 2))
    x = np.zeros((n, len(BASE_FEATURES)))
    x[:, BASE_FEATURES.index("heading_rad")] = heading
    x[:, BASE_FEATURES.index("dvl_vx_mps")] = v_dvl[:, 0]
    x[:, BASE_FEATURES.index("dvl_vy_mps")] = v_dvl[:, 1]
    usbl = np.full((n, 2), np.nan)
    var = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    for j in range(fix_every - 1, n - latency_steps, fix_every):
        i = j + latency_steps
        usbl[i] = truth[j] + rng.normal(0.0, fix_sigma_m, 2)
        var[i] = fix_sigma_m**2
        lat[i] = latency_steps * DT
    rows = np.flatnonzero(np.isfinite(var))
    bad = rng.choice(rows[5:], size=outliers, replace=False) if outliers else np.array([], int)
    for i in bad:
        ang_o = rng.uniform(0, 2 * np.pi)
        usbl[i] += rng.uniform(20.0, 50.0) * np.array([np.cos(ang_o), np.sin(ang_o)])
    traj = Trajectory(
        x=x,
        feature_names=BASE_FEATURES,
        dt_s=np.full(n, DT),
        truth_ne=truth,
        p0_ne=p0,
        usbl_ne=usbl,
        sonar_ne=np.full((n, 2), np.nan),
        usbl_var_m2=var,
        sonar_var_m2=np.full(n, np.nan),
        name=f"synth{seed}",
        usbl_latency_s=lat,
        sonar_latency_s=np.full(n, np.nan),
    )
    return traj, np.sort(bad)


#: The noise the synthetic dive really has (DVL 0.01 m/s -> dead reckoning's own variance).
TRUE = SmootherParams(
    q_position_m2ps=1e-5,
    q_scale_1ps=1e-9,
    q_bias_rad2ps=1e-9,
    init_position_var_m2=1e-4,
    init_scale_sigma=0.05,
    init_bias_sigma_rad=math.radians(5.0),
)


# --------------------------------------------------------------------------------------------
# Factors
# --------------------------------------------------------------------------------------------
def test_increment_matrix_is_scale_and_rotation() -> None:
    d = np.array([0.3, -0.7])
    s, b = 1.07, math.radians(-4.0)
    rot = np.array([[math.cos(b), -math.sin(b)], [math.sin(b), math.cos(b)]])
    c = s * np.array([math.cos(b), math.sin(b)])
    assert np.allclose(increment_matrix(d) @ c, s * rot @ d, atol=1e-15)
    assert calibration_of(c) == pytest.approx((s, b))


def test_motion_factor_is_exact_away_from_its_linearisation_point() -> None:
    """The linear container factor's error equals 0.5 |W (x_i - x_{i-1} - D c)|^2 anywhere;
    its Jacobian (the whitened [-I, I, -D]) matches finite differences of the residual."""
    rng = np.random.default_rng(1)
    d = np.array([0.04, 0.02])
    cov = np.array([[4e-4, 1e-4], [1e-4, 2e-4]])
    f = motion_factor(5, 2, d, cov, np.zeros(2), d, np.array([1.0, 0.0]))
    w = np.linalg.inv(np.linalg.cholesky(cov))
    for _ in range(5):
        xp, xc, c = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
        v = gtsam.Values()
        v.insert(X(4), xp)
        v.insert(X(5), xc)
        v.insert(C(2), c)
        r = xc - xp - increment_matrix(d) @ c
        assert f.error(v) == pytest.approx(0.5 * float(np.sum((w @ r) ** 2)), rel=1e-10)
        jac = f.linearize(v)
        a, _ = jac.jacobian()
        numeric = np.zeros((2, 6))
        h = 1e-6
        base = np.concatenate([xp, xc, c])
        for k in range(6):
            z = base.copy()
            z[k] += h
            rk = z[2:4] - z[0:2] - increment_matrix(d) @ z[4:6]
            numeric[:, k] = w @ (rk - r) / h
        cols = {key: i for i, key in enumerate(jac.keys())}
        got = np.hstack([a[:, 2 * cols[k] : 2 * cols[k] + 2] for k in (X(4), X(5), C(2))])
        assert np.allclose(got, numeric, atol=1e-5)


def test_lost_increment_holds_position_with_growing_covariance() -> None:
    sm = FixedLagSmoother(TRUE, (1.0, 2.0))
    sm.step((0.05, 0.0), (1e-6, 1e-6), 0.05)
    before = sm.estimate()
    sm.step((math.nan, math.nan), None, 0.10)
    after = sm.estimate()
    assert (after.north_m, after.east_m) == pytest.approx((before.north_m, before.east_m))
    grown = np.diag(after.covariance_ne_m2) - np.diag(before.covariance_ne_m2)
    assert np.allclose(grown, TRUE.lost_process_var_m2ps * 0.05, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# Online smoother
# --------------------------------------------------------------------------------------------
def test_without_fixes_it_is_dead_reckoning() -> None:
    traj, _ = synth(300, scale=1.0, offset_deg=0.0)
    bare = dataclasses.replace(traj, usbl_ne=np.full((300, 2), np.nan))
    run = run_fixed_lag(bare, TRUE)
    dr = traj.p0_ne + np.cumsum(default_prediction(traj).increment_m, axis=0)
    assert np.allclose(run.positions_ne_m, dr, atol=1e-9)
    tr = np.trace(run.covariance_ne_m2, axis1=1, axis2=2)
    assert np.all(np.diff(tr) > 0)
    assert run.counts == {}
    assert np.allclose(run.calibration[-1], (1.0, 0.0))


@pytest.mark.slow
def test_calibration_is_recovered_and_beats_dead_reckoning() -> None:
    traj, _ = synth(1600, scale=1.03, offset_deg=3.0)
    run = run_fixed_lag(traj, TRUE)
    s, b = run.calibration[-1]
    assert s == pytest.approx(1.03, abs=0.01)
    assert math.degrees(b) == pytest.approx(3.0, abs=0.5)
    dr = traj.p0_ne + np.cumsum(default_prediction(traj).increment_m, axis=0)
    assert rmse(run.positions_ne_m, traj.truth_ne) < 0.25 * rmse(dr, traj.truth_ne)
    # k = 3: an honest 2-D fix is beyond it with probability exp(-4.5) = 1.1 %
    assert run.counts["usbl_accepted"] + run.counts.get("usbl_downweighted", 0) == 80
    assert run.counts.get("usbl_downweighted", 0) <= 3
    c = consistency(run.positions_ne_m[200:], run.covariance_ne_m2[200:], traj.truth_ne[200:])
    assert 0.8 < c.mean_nees < 4.0  # correct model: honest covariance (errors correlated)
    assert c.beyond_sigma[2] < 0.05


def test_fixes_at_their_time_of_validity_beat_fixes_at_arrival() -> None:
    traj, _ = synth(1200, latency_steps=20)  # 1 s acoustic delay
    good = run_fixed_lag(traj, TRUE)
    late = dataclasses.replace(traj, usbl_latency_s=None)
    naive = run_fixed_lag(late, TRUE, covariance=False)
    assert rmse(good.positions_ne_m, traj.truth_ne) < 0.7 * rmse(
        naive.positions_ne_m, traj.truth_ne
    )


@pytest.mark.slow
def test_robust_kernel_downweights_outliers() -> None:
    traj, bad = synth(1200, outliers=6, seed=3)
    robust = run_fixed_lag(traj, TRUE, covariance=False)
    plain = run_fixed_lag(traj, dataclasses.replace(TRUE, robust_kernel="none"), covariance=False)
    e_rob = rmse(robust.positions_ne_m, traj.truth_ne)
    assert e_rob < 0.5 * rmse(plain.positions_ne_m, traj.truth_ne)
    assert robust.counts.get("usbl_downweighted", 0) >= len(bad)
    assert "usbl_downweighted" not in plain.counts
    used = robust.counts["usbl_accepted"] + robust.counts["usbl_downweighted"]
    assert used == 60


def test_online_end_equals_batch_end_when_linear() -> None:
    """Without a robust kernel every factor is linear, so marginalising the old states is exact:
    the fixed-lag smoother's last output equals the full batch solution's last state."""
    prm = dataclasses.replace(TRUE, robust_kernel="none", lag_s=2.0, gate_probability=1 - 1e-15)
    traj, _ = synth(800, latency_steps=10)
    online = run_fixed_lag(traj, prm)
    batch = smooth_batch(traj, prm)
    assert batch.counts == {"usbl_used": 39}
    assert np.allclose(online.positions_ne_m[-1], batch.positions_ne_m[-1], atol=1e-6)
    assert np.allclose(online.covariance_ne_m2[-1], batch.covariance_ne_m2[-1], rtol=1e-5)


def test_bad_fixes_are_counted_never_raised() -> None:
    prm = dataclasses.replace(TRUE, lag_s=1.0)
    sm = FixedLagSmoother(prm, (0.0, 0.0))
    assert sm.fix("usbl", (0.0, 0.0), 0.1).reason is FixReason.NO_STEP
    for i in range(1, 61):
        sm.step((0.05, 0.0), (1e-6, 1e-6), i * DT)
        sm.estimate(covariance=False)
    t = 60 * DT
    assert sm.fix(FixKind.USBL, (math.nan, 0.0), 0.1, t).reason is FixReason.INVALID
    assert sm.fix("usbl", (1.0, 0.0), 0.1, t - 2.0).reason is FixReason.TOO_OLD
    assert sm.fix("sonar", (1.0, 0.0), 0.1, t + 1.0).reason is FixReason.FUTURE
    ok = sm.fix("sonar", (2.9, 0.0), math.nan, t - 0.5)
    assert ok.attached and ok.valid_step == 50 and ok.var_assumed
    assert ok.var_m2 == prm.default_fix_var_m2 * prm.sonar_var_scale
    oldest = sm.fix("usbl", (2.0, 0.0), 0.1, t - 0.95)  # the oldest state still in the window
    assert oldest.attached
    sm.estimate()
    assert sm.counts == {
        "usbl_no_step": 1,
        "usbl_invalid": 1,
        "usbl_too_old": 1,
        "sonar_future": 1,
        "sonar_accepted": 1,
        "usbl_accepted": 1,
    }
    with pytest.raises(ValueError):
        sm.fix("gps", (0.0, 0.0), 1.0)


def test_step_rejects_bad_time_and_covariance() -> None:
    sm = FixedLagSmoother(TRUE)
    sm.step((0.0, 0.0), None, 0.05)
    with pytest.raises(EstimatorError, match="advance"):
        sm.step((0.0, 0.0), None, 0.05)
    with pytest.raises(EstimatorError, match=r"\(2,\) or \(2, 2\)"):
        sm.step((0.0, 0.0), np.ones(3), 0.10)
    with pytest.raises(EstimatorError, match="positive definite"):
        sm.step((0.0, 0.0), np.array([[1.0, 2.0], [2.0, 1.0]]), 0.15)
    with pytest.raises(EstimatorError, match="p0_ne"):
        FixedLagSmoother(TRUE, (math.nan, 0.0))


def test_params_validate_and_round_trip() -> None:
    with pytest.raises(ConfigError, match="robust_kernel"):
        SmootherParams(robust_kernel="tukey")
    with pytest.raises(ConfigError, match="lag_s"):
        SmootherParams(lag_s=0.0)
    with pytest.raises(ConfigError, match="unknown keys"):
        SmootherParams.from_dict({"lag": 3.0})
    p = dataclasses.replace(TRUE, robust_kernel="huber", robust_k=1.345)
    assert SmootherParams.from_dict(p.to_dict()) == p


# --------------------------------------------------------------------------------------------
# Post-mission batch smoother
# --------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_batch_beats_online_and_rejects_outliers() -> None:
    traj, bad = synth(1200, outliers=6, seed=4, latency_steps=8)
    online = run_fixed_lag(traj, TRUE, covariance=False)
    batch = smooth_batch(traj, TRUE)
    assert rmse(batch.positions_ne_m, traj.truth_ne) < 0.8 * rmse(
        online.positions_ne_m, traj.truth_ne
    )
    rejected = sorted(f.arrival_step for f in batch.fixes if f.status == REJECTED)
    assert rejected == bad.tolist()
    assert batch.counts["usbl_rejected"] == len(bad)
    assert batch.counts["usbl_used"] == 59 - len(bad)
    assert batch.rounds >= 1
    assert all(f.valid_step == f.arrival_step + 1 - 8 for f in batch.fixes)
    assert all(f.d2 < 13.9 for f in batch.fixes if f.status == USED)
    eig = np.linalg.eigvalsh(batch.covariance_ne_m2)
    assert np.all(eig > 0)
    c = consistency(batch.positions_ne_m, batch.covariance_ne_m2, traj.truth_ne)
    assert 0.5 < c.mean_nees < 4.0
    with pytest.raises(ConfigError, match="max_rounds"):
        smooth_batch(traj, TRUE, max_rounds=0)


def test_batch_reduction_gives_the_whole_graphs_solution() -> None:
    """The batch smoother optimises over the fixes' states only (every other state eliminated
    exactly, then recovered): each state, its marginal and the calibration must be the whole
    graph's, across a lost stretch (NaN increments) too."""
    prm = dataclasses.replace(TRUE, robust_kernel="none", gate_probability=1 - 1e-15)
    traj, _ = synth(700, latency_steps=3, seed=5, fix_every=19)
    pred = default_prediction(traj)
    inc = pred.increment_m.copy()
    inc[200:260] = np.nan
    pred = dataclasses.replace(pred, increment_m=inc)
    batch = smooth_batch(traj, prm, pred)
    graph, init = whole_problem(traj, prm, pred)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-14)
    lm.setAbsoluteErrorTol(0.0)
    whole = gtsam.LevenbergMarquardtOptimizer(graph, init, lm).optimize()
    ref = np.array([whole.atPoint2(X(i)) for i in range(1, traj.n_steps + 1)])
    assert batch.counts == {"usbl_used": 36}
    assert np.abs(batch.positions_ne_m - ref).max() < 1e-7
    marg = gtsam.Marginals(graph, whole)
    for i in (1, 150, 230, 400, traj.n_steps):
        assert np.allclose(batch.covariance_ne_m2[i - 1], marg.marginalCovariance(X(i)), rtol=1e-6)
    keys = whole.keys()  # gtsam.Values: its keys, not a mapping
    k_last = max(gtsam.Symbol(k).index() for k in keys if gtsam.Symbol(k).chr() == ord("c"))
    c_last = np.asarray(whole.atPoint2(C(k_last)))
    assert batch.calibration[-1, 0] == pytest.approx(math.hypot(*c_last), abs=1e-9)
    assert batch.calibration[-1, 1] == pytest.approx(math.atan2(c_last[1], c_last[0]), abs=1e-9)
    assert set(batch.stage_seconds) == {
        "graph",
        "reduce",
        "solve",
        "expand",
        "marginals",
        "verdicts",
    }


def _eager(traj: Trajectory, prm: SmootherParams) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Positions and covariances with an iSAM2 update and a marginal at every step."""
    from companion.fusion.gtsam_smoother import fix_events

    pred = default_prediction(traj)
    sm = FixedLagSmoother(prm, traj.p0_ne)
    events = fix_events(traj)
    pos, cov = np.empty((traj.n_steps, 2)), np.empty((traj.n_steps, 2, 2))
    for i, t in enumerate(traj.t_s):
        sm.step(pred.increment_m[i], pred.variance_m2[i], float(t))
        for kind, ne, var, lat in events.get(i, ()):
            sm.fix(kind, ne, var, float(t) - lat)
        est = sm.estimate(update=True)
        pos[i] = (est.north_m, est.east_m)
        cov[i] = sm.marginal_covariance_m2(est.step)
    return pos, cov, sm.counts


def test_deferred_updates_give_the_same_online_output() -> None:
    """Between fixes the smoother answers with the prediction from its last update (mean and
    covariance); that is exact when every factor is linear, and within the relinearisation
    threshold with the robust kernel. It crosses calibration epochs and a lost increment."""
    traj, _ = synth(400, outliers=2, seed=8, latency_steps=5)
    x = np.array(traj.x)
    x[200:205, BASE_FEATURES.index("dvl_vx_mps")] = np.nan  # a short DVL gap: lost steps
    x[270:290, BASE_FEATURES.index("dvl_vx_mps")] = np.nan  # 1 s of lost propagation
    traj = dataclasses.replace(traj, x=x)
    for kernel, tol in (("none", 1e-7), ("cauchy", TRUE.relinearize_threshold_m)):
        prm = dataclasses.replace(TRUE, robust_kernel=kernel, calib_period_s=0.3)
        pos, cov, counts = _eager(traj, prm)
        lazy = run_fixed_lag(traj, prm)
        assert np.abs(pos - lazy.positions_ne_m).max() <= tol
        assert lazy.counts == counts
        if kernel == "none":
            scale = np.trace(cov, axis1=1, axis2=2)[:, None, None]
            assert np.all(np.abs(lazy.covariance_ne_m2 - cov) <= 1e-6 * scale)
        mean_only = run_fixed_lag(traj, prm, covariance=False)
        assert np.array_equal(mean_only.positions_ne_m, lazy.positions_ne_m)
        assert np.all(np.isnan(mean_only.covariance_ne_m2))


def test_parameter_files_round_trip_and_fail_clearly(tmp_path: Path) -> None:
    from companion.fusion.gtsam_smoother import load_params, save_params

    p = dataclasses.replace(TRUE, usbl_var_scale=2.5)
    path = save_params(tmp_path / "p.json", p, {"fitted_on": ["a", "b"]})
    assert load_params(path) == p
    doc = json.loads(path.read_text())
    assert doc["info"] == {"fitted_on": ["a", "b"]}
    for text, message in (
        ("{", "not JSON"),
        ('{"format": "other"}', "not a companion-smoother-params file"),
        ('{"format": "companion-smoother-params", "version": 9, "params": {}}', "version 9"),
        ('{"format": "companion-smoother-params", "version": 1, "params": {"lag_s": -1}}', "lag_s"),
    ):
        path.write_text(text)
        with pytest.raises(ConfigError, match=message):
            load_params(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_params(tmp_path / "missing.json")
