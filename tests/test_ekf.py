"""The EKF baseline: Jacobians, immutability, Joseph form, gating, accuracy, tuning."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.blend import FixKind, FixReason, FusionParams
from calib.metrics import rmse
from companion.fusion.ekf import (
    DvlStep,
    EkfInputs,
    EkfParams,
    EkfState,
    PositionFix,
    angle_residual,
    initial_state,
    predict,
    run_ekf,
    run_ekf_reference,
    transition,
    transition_jacobian,
    tune_ekf,
    update,
)
from companion.fusion.engine import run_trajectory
from drivers.errors import ConfigError, EstimatorError
from models.base import BASE_FEATURES
from models.dead_reckoning import DeadReckoning
from models.trajectory import Trajectory

COL = {n: i for i, n in enumerate(BASE_FEATURES)}


def make_vehicle(
    rng: np.random.Generator,
    n: int,
    name: str = "veh",
    scale: float = 1.03,
    heading_bias_rad: float = math.radians(3.0),
    usbl_sigma: float = 1.0,
) -> Trajectory:
    """A vehicle with turns; its DVL reads 1/scale of the speed and its INS heading is
    ``heading_bias_rad`` short of the truth; USBL every second (sigma ``usbl_sigma``)."""
    dt = 0.05
    t = np.arange(n) * dt
    yaw_rate = 0.15 * np.sin(2 * math.pi * t / 60.0) * (np.sin(2 * math.pi * t / 25.0) > 0.3)
    heading = rng.uniform(0, 2 * math.pi) + np.cumsum(yaw_rate * dt)
    u = 1.0 + 0.2 * np.sin(2 * math.pi * t / 40.0)
    v = 0.05 * np.cos(2 * math.pi * t / 30.0)
    vn = u * np.cos(heading) - v * np.sin(heading)
    ve = u * np.sin(heading) + v * np.cos(heading)
    p0 = rng.normal(0, 3, 2)
    truth = p0 + np.cumsum(np.stack([vn, ve], axis=1) * dt, axis=0)
    x = np.zeros((n, len(BASE_FEATURES)))
    x[:, COL["heading_rad"]] = (heading - heading_bias_rad + rng.normal(0, 0.002, n)) % (
        2 * math.pi
    )
    x[:, COL["dvl_vx_mps"]] = u / scale + rng.normal(0, 0.01, n)
    x[:, COL["dvl_vy_mps"]] = v / scale + rng.normal(0, 0.01, n)
    at = np.arange(n) % 20 == 19
    usbl = np.where(at[:, None], truth + rng.normal(0, usbl_sigma, (n, 2)), np.nan)
    return Trajectory(
        x=x, feature_names=BASE_FEATURES, dt_s=np.full(n, dt), truth_ne=truth, p0_ne=p0,
        usbl_ne=usbl, sonar_ne=np.full((n, 2), np.nan), usbl_var_m2=np.where(at, usbl_sigma**2, np.nan),
        sonar_var_m2=np.full(n, np.nan), name=name,
    )  # fmt: skip


finite = st.floats(-3, 3, allow_nan=False)


@given(
    st.tuples(
        st.floats(-100, 100), st.floats(-100, 100), st.floats(0.7, 1.3), st.floats(-0.5, 0.5)
    ),
    st.floats(-math.pi, math.pi),
    finite,
    finite,
    st.floats(0.01, 0.5),
)
@settings(max_examples=200, deadline=None)
def test_transition_jacobian_matches_finite_differences(
    mean: tuple[float, float, float, float], psi: float, vx: float, vy: float, dt: float
) -> None:
    x = np.array(mean)
    u = DvlStep(psi, (vx, vy), dt)
    jac = transition_jacobian(x, u)
    eps = 1e-6
    num = np.empty((4, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        num[:, j] = (transition(x + d, u) - transition(x - d, u)) / (2 * eps)
    np.testing.assert_allclose(jac, num, atol=1e-7)


def test_unusable_step_does_not_move() -> None:
    x = np.array([1.0, 2.0, 1.0, 0.1])
    u = DvlStep(0.3, (1.0, 0.0), 0.05, usable=False)
    np.testing.assert_array_equal(transition(x, u), x)
    np.testing.assert_array_equal(transition_jacobian(x, u), np.eye(4))


def spd(rng: np.random.Generator, scale: float) -> np.ndarray:
    a = rng.normal(0, scale, (4, 4))
    return a @ a.T + 1e-6 * np.eye(4)


def test_predict_and_update_do_not_mutate_inputs() -> None:
    rng = np.random.default_rng(0)
    st0 = EkfState(np.array([1.0, 2.0, 1.0, 0.01]), spd(rng, 0.3), 4, 0.2)
    mean0, cov0 = st0.mean.copy(), st0.covariance.copy()
    u = DvlStep(0.5, (1.0, 0.1), 0.05)
    params = EkfParams()
    st1 = predict(st0, u, params)
    res = update(st1, PositionFix(FixKind.USBL, (1.2, 2.1), 0.5), params)
    np.testing.assert_array_equal(st0.mean, mean0)
    np.testing.assert_array_equal(st0.covariance, cov0)
    assert st1 is not st0 and res.state is not st1 and res.accepted
    assert (st1.step, st1.t_s) == (5, pytest.approx(0.25))
    for arr in (st0.mean, st1.covariance, res.state.mean):
        with pytest.raises(ValueError):
            arr[0] = 0.0
    src = np.zeros(4)
    st2 = EkfState(src, np.eye(4))
    src[0] = 5.0
    assert st2.mean[0] == 0.0
    with pytest.raises(EstimatorError):
        EkfState(np.zeros(3), np.eye(4))


@given(st.integers(0, 2**32 - 1), st.floats(-8, 3), st.floats(-3, 1))
@settings(max_examples=150, deadline=None)
def test_joseph_update_keeps_covariance_spd(seed: int, log_r: float, log_p: float) -> None:
    rng = np.random.default_rng(seed)
    params = EkfParams(gating=False)
    state = EkfState(rng.normal(0, 1, 4), spd(rng, 10.0**log_p))
    for _ in range(5):
        z = state.mean[:2] + rng.normal(0, 1, 2)
        new = update(
            state, PositionFix(FixKind.SONAR, (float(z[0]), float(z[1])), 10.0**log_r), params
        ).state
        cov = new.covariance
        np.testing.assert_array_equal(cov, cov.T)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert np.trace(cov[:2, :2]) <= np.trace(state.covariance[:2, :2]) * (1 + 1e-9)
        state = new


def test_gating_rejects_outlier_and_reacquires() -> None:
    params = EkfParams(gate_max_rejections=2)
    st0 = initial_state(np.zeros(2), params)
    far = PositionFix(FixKind.USBL, (50.0, 0.0), 1.0)
    res = update(st0, far, params)
    assert res.reason is FixReason.GATED and not res.accepted and res.state is st0
    assert res.mahalanobis_d2 > params.gate_d2
    forced = update(st0, far, params, force=True)
    assert forced.reason is FixReason.REACQUIRED and forced.state.mean[0] > 40.0
    assert (
        update(st0, PositionFix(FixKind.USBL, (math.nan, 0.0), 1.0), params).reason
        is FixReason.INVALID
    )
    # in a whole run, a single 50 m outlier is counted and left out
    traj = make_vehicle(np.random.default_rng(1), 1200)
    usbl = np.array(traj.usbl_ne)
    usbl[599] += (50.0, 0.0)
    run = run_ekf(Trajectory(**{**traj.__dict__, "usbl_ne": usbl}), params)
    assert run.counts["usbl_gated"] == 1
    assert np.linalg.norm(run.positions_ne_m[599] - traj.truth_ne[599]) < 3.0


def test_angle_residual_wraps() -> None:
    assert float(
        angle_residual(np.array(math.pi - 0.1), np.array(-math.pi + 0.1))
    ) == pytest.approx(-0.2)
    assert float(angle_residual(np.array(0.3), np.array(0.1))) == pytest.approx(0.2)


def test_fast_run_equals_reference() -> None:
    rng = np.random.default_rng(2)
    traj = make_vehicle(rng, 1500)
    x = np.array(traj.x)
    x[300:340, COL["dvl_vx_mps"]] = np.nan  # 2 s gap: held for 1 s, then lost
    x[700:705, COL["heading_rad"]] = np.nan
    usbl = np.array(traj.usbl_ne)
    usbl[[419, 819, 839, 859]] += 60.0  # outliers, three in a row
    sonar = np.where(
        (np.arange(1500) % 40 == 19)[:, None], traj.truth_ne + rng.normal(0, 2, (1500, 2)), np.nan
    )
    traj = Trajectory(
        **{
            **traj.__dict__,
            "x": x,
            "usbl_ne": usbl,
            "sonar_ne": sonar,
            "sonar_var_m2": np.where(np.isfinite(sonar[:, 0]), 4.0, np.nan),
        }
    )
    params = EkfParams(gate_max_rejections=2)
    inp = EkfInputs(traj)
    assert not inp.usable[330] and inp.usable[310] and inp.hold_var[310] > 0
    fast, ref = run_ekf(inp, params), run_ekf_reference(inp, params)
    np.testing.assert_allclose(fast.states, ref.states, atol=1e-9)
    np.testing.assert_allclose(fast.variance_ne_m2, ref.variance_ne_m2, rtol=1e-9)
    assert fast.counts == ref.counts and ref.counts["usbl_gated"] >= 3


def test_ekf_beats_dead_reckoning_and_learns_scale_and_bias() -> None:
    traj = make_vehicle(np.random.default_rng(3), 6000)
    dr = run_trajectory(traj, DeadReckoning().predict(traj.x), FusionParams(alpha=1.0))
    run = run_ekf(traj, EkfParams(q_position_m2ps=1e-3))
    e_ekf, e_dr = rmse(run.positions_ne_m, traj.truth_ne), rmse(dr, traj.truth_ne)
    assert e_ekf < 1.0 and e_ekf < 0.1 * e_dr
    assert run.states[-1, 2] == pytest.approx(1.03, abs=0.01)
    assert run.states[-1, 3] == pytest.approx(math.radians(3.0), abs=math.radians(1.0))


@pytest.mark.slow
def test_tune_ekf_on_folds() -> None:
    rng = np.random.default_rng(4)
    trajs = [make_vehicle(rng, 800, name=f"v{i}") for i in range(3)]
    res = tune_ekf(trajs, folds=3, seed=0, maxiter=2, popsize=2)
    assert {n for f in res.folds for n in f.validation} == {t.name for t in trajs}
    assert 1e-5 <= res.params.q_position_m2ps <= 1.0
    assert res.params.q_scale_1ps == res.params.q_bias_rad2ps
    by_name = {t.name: t for t in trajs}
    for f, score in zip(res.folds, res.fold_scores, strict=True):
        (name,) = f.validation
        t = by_name[name]
        assert rmse(run_ekf(t, res.params).positions_ne_m, t.truth_ne) == pytest.approx(
            score, rel=1e-9
        )
        dr = run_trajectory(t, DeadReckoning().predict(t.x), FusionParams(alpha=1.0))
        assert score < rmse(dr, t.truth_ne)
    assert res.n_evals > 0
    with pytest.raises(ConfigError):
        tune_ekf(trajs, folds=3, bounds=[(0.0, 1.0)])


def test_params_validation() -> None:
    with pytest.raises(ConfigError):
        EkfParams(q_position_m2ps=-1.0)
    with pytest.raises(ConfigError):
        EkfParams(gate_probability=1.0)
