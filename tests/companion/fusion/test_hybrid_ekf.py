"""The hybrid EKF: any propagation model's increment and variance under the filter's own
calibration states, batch and online alike; the learned process noise."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest

from calib.blend import FusionOptions, FusionParams
from companion.fusion.ekf import EkfInputs, EkfParams, run_ekf, run_ekf_reference
from companion.fusion.ekf_online import EkfEstimator
from companion.fusion.select import EstimatorSpec, make_factory
from companion.research.estimators import MODEL_Q_GRID, fit_model_q, hybrid_estimators
from models.base import Prediction, feature_names
from models.dead_reckoning import DeadReckoning
from models.residual import (
    ResidualModel,
    effect_of,
    prepare_trajectory,
    residual_feature_names,
    train_residual_bsmslnn,
)
from models.trajectory import Trajectory

NAMES = feature_names(False)
IX = {n: i for i, n in enumerate(NAMES)}
DT = 0.05
#: A heading-dependent heading error (residual hard iron): the classical EKF's constant
#: bias state cannot follow it through turns; a correction that sees sin/cos heading can.
DEVIATION_RAD = math.radians(4.0)
DEVIATION_PHASE_RAD = math.radians(30.0)


def _vehicle(seed: int, n: int = 3000, fixes: bool = True) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    psi = (0.7 * seed + 0.05 * t + 1.5 * np.sin(0.011 * t)) % (2 * math.pi)
    v = np.stack([1.0 + 0.2 * np.sin(0.05 * t), 0.05 * np.cos(0.03 * t)], axis=1)
    cp, sp = np.cos(psi), np.sin(psi)
    inc = np.stack([cp * v[:, 0] - sp * v[:, 1], sp * v[:, 0] + cp * v[:, 1]], 1) * DT
    truth = np.cumsum(inc, axis=0)
    x = np.zeros((n, len(NAMES)))
    x[:, IX["heading_rad"]] = (psi + DEVIATION_RAD * np.sin(psi + DEVIATION_PHASE_RAD)) % (
        2 * math.pi
    )
    x[:, IX["rate_z_radps"]] = 0.05
    x[:, IX["force_z_mps2"]] = -9.81
    x[:, IX["dvl_vx_mps"]] = v[:, 0] + rng.normal(0.0, 0.003, n)
    x[:, IX["dvl_vy_mps"]] = v[:, 1] + rng.normal(0.0, 0.003, n)
    at = (np.arange(n) % 20 == 19) & fixes
    usbl = np.where(at[:, None], truth + rng.normal(0.0, 1.0, (n, 2)), np.nan)
    nan = np.full((n, 2), np.nan)
    return Trajectory(
        x, NAMES, np.full(n, DT), truth, np.zeros(2), usbl, nan,
        np.where(at, 1.0, np.nan), np.full(n, np.nan), f"v{seed}",
    )  # fmt: skip


@cache
def _model(max_iter: int = 40) -> ResidualModel:
    train = [prepare_trajectory(_vehicle(s), depth_aware=False) for s in range(4)]
    val = [prepare_trajectory(_vehicle(10), depth_aware=False)]
    inner = train_residual_bsmslnn(
        train, val, residual_feature_names(False), max_iter=max_iter, n_experts=2, seed=0
    )
    return ResidualModel(inner, NAMES, effect=effect_of(inner))


def _rmse(traj: Trajectory, pos: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((pos - traj.truth_ne) ** 2, axis=1))))


def test_dead_reckoning_increments_are_the_classical_filter() -> None:
    traj = _vehicle(3, 1200)
    dr = DeadReckoning(NAMES).predict(traj.x, traj.dt_s)
    classical = run_ekf(traj, EkfParams())
    hybrid = run_ekf(EkfInputs(traj, prediction=dr), EkfParams())
    np.testing.assert_allclose(hybrid.positions_ne_m, classical.positions_ne_m, atol=1e-9)
    np.testing.assert_allclose(hybrid.covariance_ne_m2, classical.covariance_ne_m2, rtol=1e-9)


def test_the_batch_hybrid_equals_the_online_filter_with_the_model_s_stepper() -> None:
    model = _model()
    traj = _vehicle(5, 900)
    x = traj.x.copy()
    x[300:330, IX["dvl_vx_mps"]] = np.nan  # the DVL lost: lost steps in both
    traj = dataclasses.replace(traj, x=x)
    prm = EkfParams(model_q_scale=3.0)
    batch = run_ekf(EkfInputs(traj, prediction=model.predict(traj.x, traj.dt_s)), prm)
    online = run_ekf_reference(traj, prm, model=model)
    np.testing.assert_allclose(batch.positions_ne_m, online.positions_ne_m, atol=1e-8)
    np.testing.assert_allclose(batch.covariance_ne_m2, online.covariance_ne_m2, rtol=1e-7)
    assert batch.counts == online.counts
    # The lost steps do not move (a fix arrives at step 319).
    np.testing.assert_array_equal(batch.states[301:319, :2], batch.states[300:318, :2])


def test_the_learned_correction_inside_the_ekf_beats_the_classical_filter() -> None:
    model = _model()
    prm = EkfParams(q_bias_rad2ps=1e-6)
    classical, hybrid = [], []
    for seed in (20, 21):
        traj = _vehicle(seed)
        classical.append(_rmse(traj, run_ekf(traj, prm).positions_ne_m))
        pred = model.predict(traj.x, traj.dt_s)
        hybrid.append(_rmse(traj, run_ekf(EkfInputs(traj, prediction=pred), prm).positions_ne_m))
    assert np.mean(hybrid) < 0.85 * np.mean(classical), (hybrid, classical)


def test_the_model_s_variance_widens_q_only_with_its_weight() -> None:
    model = _model()
    traj = _vehicle(6, 600, fixes=False)
    pred = model.predict(traj.x, traj.dt_s)
    assert pred.variance_m2 is not None
    inp = EkfInputs(traj, prediction=pred)
    p0 = run_ekf(inp, EkfParams()).covariance_ne_m2
    p1 = run_ekf(inp, EkfParams(model_q_scale=10.0)).covariance_ne_m2
    assert np.all(p1[:, 0, 0] >= p0[:, 0, 0]) and p1[-1, 0, 0] > p0[-1, 0, 0]
    no_var = EkfInputs(traj, prediction=Prediction(pred.increment_m, None))
    same = run_ekf(no_var, EkfParams(model_q_scale=10.0)).covariance_ne_m2
    np.testing.assert_allclose(same, p0, rtol=1e-12)


def test_fit_model_q_scores_every_candidate_on_held_out_runs() -> None:
    model = _model()
    held = [(t, model.predict(t.x, t.dt_s)) for t in (_vehicle(30, 1200), _vehicle(31, 1200))]
    q, scores = fit_model_q(EkfParams(), held)
    assert set(scores) == {0.0, *MODEL_Q_GRID}
    assert all(math.isfinite(v) for v in scores.values())
    assert scores[q] == min(scores.values())


def test_hybrid_rows_and_their_service_path_agree() -> None:
    model = _model()
    held = [(t, model.predict(t.x, t.dt_s)) for t in (_vehicle(40, 900), _vehicle(41, 900))]
    rows = hybrid_estimators(
        "bsmslnn_residual",
        model,
        EkfParams(),
        lambda t: model.predict(t.x, t.dt_s),
        held,
        learned_q=True,
    )
    names = [r.name for r in rows]
    assert names == [
        "ekf+bsmslnn_residual",
        "ekf+bsmslnn_residual+learned_q",
        "gtsam_fixed_lag+bsmslnn_residual",
    ]
    test = _vehicle(42, 900)
    pos, _cov = rows[0].run(test)
    assert rows[0].spec is not None and rows[0].spec.ekf.output_cov_scale == rows[0].output_scale
    from companion.fusion.drive import run_online

    online = run_online(test, make_factory(rows[0].spec))
    np.testing.assert_allclose(online.positions_ne_m, pos, atol=1e-6)


def test_the_service_factory_builds_a_hybrid_ekf_for_a_learned_model() -> None:
    opts = FusionOptions()
    hybrid = make_factory(EstimatorSpec("ekf", _model(), FusionParams(), opts, ekf=EkfParams()))
    est = hybrid((0.0, 0.0), None, 0.0)
    assert isinstance(est, EkfEstimator) and est.hybrid
    dr = DeadReckoning(NAMES)
    classical = make_factory(EstimatorSpec("ekf", dr, FusionParams(), opts, ekf=EkfParams()))
    est = classical((0.0, 0.0), 1.0, 0.0)
    assert isinstance(est, EkfEstimator) and not est.hybrid


@pytest.mark.parametrize("bad", [math.nan, -1.0, math.inf])
def test_model_q_scale_is_checked(bad: float) -> None:
    with pytest.raises(Exception, match="model_q_scale"):
        EkfParams(model_q_scale=bad)


def test_evaluate_names_the_service_twin_of_a_hybrid_and_checks_the_model() -> None:
    from companion.research.evaluate import service_twin
    from companion.research.settings import EvalConfig
    from drivers.errors import ConfigError

    assert service_twin("ekf", None) == "ekf"
    assert service_twin("ekf", "bsmslnn_residual") == "ekf+bsmslnn_residual"
    assert service_twin("fixed_lag", "dnn_residual") == "gtsam_fixed_lag+dnn_residual"
    assert service_twin("fusion", "bsmslnn_residual") == "bsmslnn_residual:adaptive+gating+latency"
    assert service_twin("fusion", "dead_reckoning") == "dead_reckoning:adaptive+gating+latency"
    with pytest.raises(ConfigError, match="model must be one of"):
        EvalConfig(estimator="ekf", model="dnn")
    with pytest.raises(ConfigError, match="give --estimator ekf or fixed_lag"):
        EvalConfig(estimator="fusion", model="lstm_residual")
    EvalConfig(estimator="fixed_lag", model="lstm_residual")


def test_hybrid_rows_read_in_words() -> None:
    from companion.research.report import NAMES
    from companion.research.report_estimators import estimator_name

    assert estimator_name("ekf+bsmslnn_residual+learned_q", NAMES) == (
        "EKF, fixes at their time of validity over BSsMSLNN (residual), learned Q"
    )
    assert estimator_name("gtsam_fixed_lag+outage_bridge", NAMES).endswith(
        "over Dead reckoning + learned outage velocity"
    )


def test_the_rts_smoother_beats_its_own_filter_offline() -> None:
    from companion.fusion.rts import run_rts

    prm = EkfParams(q_bias_rad2ps=1e-6)
    filt, smooth = [], []
    for seed in (50, 51):
        traj = _vehicle(seed, 2400)
        filt.append(_rmse(traj, run_ekf(traj, prm).positions_ne_m))
        r = run_rts(traj, prm)
        smooth.append(_rmse(traj, r.positions_ne_m))
        # the last step has seen everything already: smoothing leaves it as the filter had it
        np.testing.assert_allclose(r.positions_ne_m[-1], run_ekf(traj, prm).positions_ne_m[-1])
        assert np.all(np.linalg.eigvalsh(r.covariance_ne_m2[::100]) > 0)
    assert np.mean(smooth) < 0.8 * np.mean(filt), (smooth, filt)
