"""The EKF baseline: Jacobians, immutability, Joseph form, gating, delayed fixes, batches,
accuracy, tuning."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.blend import FixKind, FixReason, FusionParams
from calib.metrics import rmse
from companion.fusion.ekf import (
    N_STATES,
    DvlStep,
    EkfInputs,
    EkfParams,
    EkfState,
    PositionFix,
    angle_residual,
    initial_state,
    predict,
    run_ekf,
    run_ekf_batch,
    run_ekf_reference,
    transition,
    transition_jacobian,
    tune_ekf,
    update,
)
from companion.fusion.fusion_estimator import run_trajectory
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
        st.floats(-100, 100),
        st.floats(-100, 100),
        st.floats(0.7, 1.3),
        st.floats(-0.5, 0.5),
        st.floats(-0.2, 0.2),
    ),
    st.floats(-math.pi, math.pi),
    finite,
    finite,
    st.floats(0.01, 0.5),
)
@settings(max_examples=200, deadline=None)
def test_transition_jacobian_matches_finite_differences(
    mean: tuple[float, float, float, float, float], psi: float, vx: float, vy: float, dt: float
) -> None:
    x = np.array(mean)
    u = DvlStep(psi, (vx, vy), dt)
    jac = transition_jacobian(x, u)
    eps = 1e-6
    num = np.empty((N_STATES, N_STATES))
    for j in range(N_STATES):
        d = np.zeros(N_STATES)
        d[j] = eps
        num[:, j] = (transition(x + d, u) - transition(x - d, u)) / (2 * eps)
    np.testing.assert_allclose(jac, num, atol=1e-7)


def test_unusable_step_does_not_move() -> None:
    x = np.array([1.0, 2.0, 1.0, 0.1, 0.02])
    u = DvlStep(0.3, (1.0, 0.0), 0.05, usable=False)
    np.testing.assert_array_equal(transition(x, u), x)
    np.testing.assert_array_equal(transition_jacobian(x, u), np.eye(N_STATES))


def spd(rng: np.random.Generator, scale: float) -> np.ndarray:
    a = rng.normal(0, scale, (N_STATES, N_STATES))
    return a @ a.T + 1e-6 * np.eye(N_STATES)


def test_predict_and_update_do_not_mutate_inputs() -> None:
    rng = np.random.default_rng(0)
    st0 = EkfState(np.array([1.0, 2.0, 1.0, 0.01, 0.0]), spd(rng, 0.3), 4, 0.2)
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
    src = np.zeros(N_STATES)
    st2 = EkfState(src, np.eye(N_STATES))
    src[0] = 5.0
    assert st2.mean[0] == 0.0
    with pytest.raises(EstimatorError):
        EkfState(np.zeros(3), np.eye(N_STATES))


@given(st.integers(0, 2**32 - 1), st.floats(-8, 3), st.floats(-3, 1))
@settings(max_examples=150, deadline=None)
def test_joseph_update_keeps_covariance_spd(seed: int, log_r: float, log_p: float) -> None:
    rng = np.random.default_rng(seed)
    params = EkfParams(gating=False)
    state = EkfState(rng.normal(0, 1, N_STATES), spd(rng, 10.0**log_p))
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


def delayed(traj: Trajectory, rng: np.random.Generator, lag_steps: int = 12) -> Trajectory:
    """The same vehicle with every USBL fix arriving ``lag_steps`` after its ping (latency
    given), plus 2 m sonar fixes every 2 s that arrive at once (latency 0)."""
    n = traj.n_steps
    usbl = np.full((n, 2), np.nan)
    var = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    for i in np.flatnonzero(np.isfinite(traj.usbl_ne[:, 0])):
        if i + lag_steps < n:
            usbl[i + lag_steps], var[i + lag_steps] = traj.usbl_ne[i], traj.usbl_var_m2[i]
            lat[i + lag_steps] = lag_steps * 0.05
    at = np.arange(n) % 40 == 19
    sonar = np.where(at[:, None], traj.truth_ne + rng.normal(0, 2, (n, 2)), np.nan)
    return Trajectory(
        **{
            **traj.__dict__,
            "usbl_ne": usbl,
            "usbl_var_m2": var,
            "usbl_latency_s": lat,
            "sonar_ne": sonar,
            "sonar_var_m2": np.where(at, 4.0, np.nan),
            "sonar_latency_s": np.where(at, 0.0, np.nan),
        }
    )


def test_fast_run_equals_reference() -> None:
    rng = np.random.default_rng(2)
    traj = delayed(make_vehicle(rng, 1500), rng)
    x = np.array(traj.x)
    x[300:340, COL["dvl_vx_mps"]] = np.nan  # 2 s gap: lost steps (the rows hold, not the EKF)
    x[700:705, COL["heading_rad"]] = np.nan
    usbl = np.array(traj.usbl_ne)
    usbl[[431, 831, 851, 871]] += 60.0  # outliers, three in a row
    traj = Trajectory(**{**traj.__dict__, "x": x, "usbl_ne": usbl})
    for latency in (True, False):
        params = EkfParams(gate_max_rejections=2, latency_compensation=latency)
        inp = EkfInputs(traj, latency_compensation=latency)
        assert not inp.usable[330] and not inp.usable[310] and inp.usable[299]
        fast, ref = run_ekf(inp, params), run_ekf_reference(inp, params)
        np.testing.assert_allclose(fast.states, ref.states, atol=1e-9)
        np.testing.assert_allclose(fast.covariance_ne_m2, ref.covariance_ne_m2, rtol=1e-9)
        np.testing.assert_allclose(fast.variance_ne_m2, ref.variance_ne_m2, rtol=1e-9)
        assert fast.counts == ref.counts and ref.counts["usbl_gated"] >= 3
        # a delayed fix is applied at the step of its ping: 12 steps back
        assert {a.valid_step for a in inp.arrivals(31)} == ({19} if latency else {31})


def test_batch_equals_one_run_per_parameter_set() -> None:
    rng = np.random.default_rng(5)
    traj = delayed(make_vehicle(rng, 900), rng)
    sets = [
        EkfParams(q_position_m2ps=q, usbl_var_scale=u, output_cov_scale=k)
        for q, u, k in ((1e-4, 0.5, 1.0), (1e-2, 2.0, 1.5), (1e-3, 1.0, 3.0))
    ]
    batch = run_ekf_batch(traj, sets)
    for k, prm in enumerate(sets):
        one = run_ekf_reference(traj, prm)
        np.testing.assert_allclose(batch.states[k], one.states, atol=1e-9)
        np.testing.assert_allclose(batch.covariance_ne_m2[k], one.covariance_ne_m2, rtol=1e-9)
        assert batch.counts[k] == one.counts
    with pytest.raises(ConfigError, match="share gating"):
        run_ekf_batch(traj, [EkfParams(), EkfParams(gating=False)])
    with pytest.raises(ConfigError, match="latency_compensation"):
        run_ekf(EkfInputs(traj, latency_compensation=False), EkfParams())


def test_delayed_fixes_at_their_validity_beat_fixes_on_arrival() -> None:
    rng = np.random.default_rng(6)
    traj = delayed(make_vehicle(rng, 4000, usbl_sigma=0.3), rng, lag_steps=16)
    on_time = run_ekf(traj, EkfParams())
    late = run_ekf(traj, EkfParams(latency_compensation=False))
    e_on, e_late = (
        rmse(on_time.positions_ne_m, traj.truth_ne),
        rmse(late.positions_ne_m, traj.truth_ne),
    )
    assert e_on < 0.7 * e_late
    # a fix older than the history is refused and counted, never applied
    short = run_ekf(traj, EkfParams(history_s=0.5))
    assert short.counts["usbl_too_old"] == int(np.isfinite(traj.usbl_ne[:, 0]).sum())
    assert "usbl_accepted" not in short.counts


def test_ekf_beats_dead_reckoning_and_learns_scale_and_heading_error() -> None:
    traj = make_vehicle(np.random.default_rng(3), 6000)
    dr = run_trajectory(traj, DeadReckoning().predict(traj.x, traj.dt_s), FusionParams(alpha=1.0))
    run = run_ekf(traj, EkfParams(q_position_m2ps=1e-3))
    e_ekf, e_dr = rmse(run.positions_ne_m, traj.truth_ne), rmse(dr, traj.truth_ne)
    assert e_ekf < 1.0 and e_ekf < 0.1 * e_dr
    assert run.states[-1, 2] == pytest.approx(1.03, abs=0.01)
    heading_error = run.states[-1, 3] + run.states[-1, 4]  # bias + mount: observed together
    assert heading_error == pytest.approx(math.radians(3.0), abs=math.radians(1.0))


@pytest.mark.slow
def test_tune_ekf_on_folds() -> None:
    rng = np.random.default_rng(4)
    trajs = [make_vehicle(rng, 800, name=f"v{i}") for i in range(3)]
    res = tune_ekf(trajs, folds=3, seed=0, maxiter=2, popsize=2)
    assert {n for f in res.folds for n in f.validation} == {t.name for t in trajs}
    assert 1e-5 <= res.params.q_position_m2ps <= 1.0
    assert res.params.q_scale_1ps == res.params.q_bias_rad2ps
    assert res.params.output_cov_scale == pytest.approx(res.mean_val_nees / 2)
    by_name = {t.name: t for t in trajs}
    for f, score in zip(res.folds, res.fold_scores, strict=True):
        (name,) = f.validation
        t = by_name[name]
        assert rmse(run_ekf(t, res.params).positions_ne_m, t.truth_ne) == pytest.approx(
            score, rel=1e-9
        )
        dr = run_trajectory(t, DeadReckoning().predict(t.x, t.dt_s), FusionParams(alpha=1.0))
        assert score < rmse(dr, t.truth_ne)
    assert res.n_evals > 0
    with pytest.raises(ConfigError):
        tune_ekf(trajs, folds=3, bounds=[(0.0, 1.0)])


def test_params_validation() -> None:
    with pytest.raises(ConfigError):
        EkfParams(q_position_m2ps=-1.0)
    with pytest.raises(ConfigError):
        EkfParams(gate_probability=1.0)
    with pytest.raises(ConfigError):
        EkfParams(history_s=0.0)
    with pytest.raises(ConfigError):
        EkfParams(output_cov_scale=0.0)


def test_output_scale_fitted_on_held_out_runs_makes_the_engine_honest() -> None:
    from calib.blend import FusionOptions
    from companion.research.pipeline import engine_nees, fit_output_scale

    # Dead reckoning with a 3 % scale and 3 deg heading error: the engine's variance assumes
    # independent increments and is far too small; the fitted scale corrects what is reported.
    rng = np.random.default_rng(8)
    fit = [make_vehicle(rng, 2400, name=f"f{i}", usbl_sigma=0.5) for i in range(3)]
    new = [make_vehicle(rng, 2400, name=f"n{i}", usbl_sigma=0.5) for i in range(2)]
    dr = DeadReckoning()
    params = FusionParams()
    opts = FusionOptions(adaptive_alpha=True, beta_from_variance=True)
    runs = [(t, dr.predict(t.x, t.dt_s)) for t in fit]
    before, _ = engine_nees([(t, dr.predict(t.x, t.dt_s)) for t in new], params, opts)
    fitted = fit_output_scale(runs, params, opts)
    assert fitted.output_var_scale > 2.0
    on_fit, rows = engine_nees(runs, params, fitted)
    assert on_fit == pytest.approx(2.0, rel=1e-9) and rows > 0
    after, _ = engine_nees([(t, dr.predict(t.x, t.dt_s)) for t in new], params, fitted)
    assert before > 4.0 and abs(math.log(after / 2.0)) < abs(math.log(before / 2.0))
    # positions are untouched: only the reported variance changes
    a = run_trajectory(new[0], dr.predict(new[0].x, new[0].dt_s), params, opts)
    b = run_trajectory(new[0], dr.predict(new[0].x, new[0].dt_s), params, fitted)
    np.testing.assert_array_equal(a, b)


def test_raw_usbl_forwarding_holds_each_fix_until_the_next() -> None:
    from companion.fusion.raw_fixes import forward_usbl

    traj = make_vehicle(np.random.default_rng(9), 100, usbl_sigma=1.0)
    run = forward_usbl(traj)
    assert run.fixes == 5  # every 20th step from step 19
    np.testing.assert_array_equal(run.positions_ne_m[:19], np.tile(traj.p0_ne, (19, 1)))
    np.testing.assert_array_equal(run.positions_ne_m[19:39], np.tile(traj.usbl_ne[19], (20, 1)))
    np.testing.assert_array_equal(run.variance_ne_m2[19:39], np.ones((20, 2)))
    assert run.variance_ne_m2[0, 0] == 0.01
