"""Algorithm 1 (literal and vectorised), the online engine and its options, the metrics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.algorithm1 import FixSchedule, algorithm1, algorithm1_vectorized
from calib.blend import FixKind, FixReason, FusionOptions, FusionParams
from calib.metrics import r2, rmse
from companion.fusion.fusion_estimator import (
    EstimateSource,
    FusionEstimator,
    Health,
    ReplayStepper,
    replay_trajectory,
    run_trajectory,
)
from drivers.errors import ConfigError, EstimatorError
from models.base import Prediction
from models.trajectory import Trajectory, reference_increments

NAN2 = (math.nan, math.nan)


def make_traj(
    rng: np.random.Generator,
    n: int,
    *,
    fix_every: int = 20,
    p_usbl: float = 0.7,
    p_sonar: float = 0.5,
    usbl_sigma: float = 0.5,
    sonar_sigma: float = 1.5,
    bias: tuple[float, float] = (0.004, -0.003),
    name: str = "t",
) -> tuple[Trajectory, np.ndarray]:
    """A wandering 1 m/s track, fixes near 1 Hz, and a biased, noisy model increment."""
    heading = np.cumsum(rng.normal(0, 0.01, n)) + rng.uniform(0, 2 * math.pi)
    inc_true = 0.05 * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    p0 = rng.normal(0, 5, 2)
    truth = p0 + np.cumsum(inc_true, axis=0)
    k = np.arange(n)
    mu = (k % fix_every == fix_every - 1) & (rng.random(n) < p_usbl)
    ms = (k % fix_every == fix_every - 1) & (rng.random(n) < p_sonar)
    usbl = np.full((n, 2), np.nan)
    sonar = np.full((n, 2), np.nan)
    usbl[mu] = truth[mu] + rng.normal(0, usbl_sigma, (int(mu.sum()), 2))
    sonar[ms] = truth[ms] + rng.normal(0, sonar_sigma, (int(ms.sum()), 2))
    traj = Trajectory(
        x=np.zeros((n, 1)),
        feature_names=("unused",),
        dt_s=np.full(n, 0.05),
        truth_ne=truth,
        p0_ne=p0,
        usbl_ne=usbl,
        sonar_ne=sonar,
        usbl_var_m2=np.where(mu, usbl_sigma**2, np.nan),
        sonar_var_m2=np.where(ms, sonar_sigma**2, np.nan),
        name=name,
    )
    model_inc = inc_true + np.array(bias) + rng.normal(0, 0.005, (n, 2))
    return traj, model_inc


# --------------------------------------------------------------------------------------------
# Algorithm 1
# --------------------------------------------------------------------------------------------
def test_algorithm1_by_hand() -> None:
    inc = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    usbl = np.array([NAN2, (3.0, 1.0), (4.0, 0.0)])
    sonar = np.array([NAN2, NAN2, (2.0, 2.0)])
    out = algorithm1(inc, np.zeros(2), usbl, sonar, alpha=0.5, beta=0.25)
    # step 0: no fix -> [1, 0]
    # step 1: pred [2, 0], obs U = [3, 1] -> 0.5 [2, 0] + 0.5 [3, 1] = [2.5, 0.5]
    # step 2: pred [3.5, 0.5], obs 0.25 [4, 0] + 0.75 [2, 2] = [2.5, 1.5] -> [3.0, 1.0]
    np.testing.assert_allclose(out, [[1.0, 0.0], [2.5, 0.5], [3.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(
        algorithm1_vectorized(inc, np.zeros(2), usbl, sonar, 0.5, 0.25), out, atol=1e-15
    )


def test_sonar_only_fix_and_half_nan_fix() -> None:
    inc = np.zeros((2, 2))
    usbl = np.array([(5.0, math.nan), NAN2])  # half a fix is no fix
    sonar = np.array([NAN2, (4.0, 4.0)])
    out = algorithm1(inc, np.zeros(2), usbl, sonar, alpha=0.75, beta=1.0)
    np.testing.assert_allclose(out, [[0.0, 0.0], [1.0, 1.0]])


fix_patterns = st.lists(
    st.tuples(st.booleans(), st.booleans(), st.booleans()), min_size=1, max_size=150
)


@given(
    fix_patterns,
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.integers(0, 2**32 - 1),
)
@settings(max_examples=250, deadline=None)
def test_vectorized_equals_step_by_step(
    pattern: list[tuple[bool, bool, bool]], alpha: float, beta: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    n = len(pattern)
    has_u, has_s, lost = (np.array(c) for c in zip(*pattern, strict=True))
    inc = rng.normal(0, 1, (n, 2))
    inc[lost & (rng.random(n) < 0.2)] = np.nan
    usbl = np.where(has_u[:, None], rng.normal(0, 30, (n, 2)), np.nan)
    sonar = np.where(has_s[:, None], rng.normal(0, 30, (n, 2)), np.nan)
    p0 = rng.normal(0, 100, 2)
    a = algorithm1(inc, p0, usbl, sonar, alpha, beta)
    b = algorithm1_vectorized(inc, p0, usbl, sonar, alpha, beta)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)


def test_alpha_one_is_pure_propagation() -> None:
    traj, inc = make_traj(np.random.default_rng(1), 600)
    expected = traj.p0_ne + np.cumsum(inc, axis=0)
    for f in (algorithm1, algorithm1_vectorized):
        out = f(inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, 1.0, 0.3)
        np.testing.assert_allclose(out, expected, atol=1e-9)


def test_alpha_zero_snaps_to_fixes() -> None:
    traj, inc = make_traj(np.random.default_rng(2), 200, p_sonar=0.0)
    out = algorithm1(inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, 0.0, 0.5)
    m = np.all(np.isfinite(traj.usbl_ne), axis=1)
    assert m.sum() > 3
    np.testing.assert_array_equal(out[m], traj.usbl_ne[m])


def test_weights_outside_unit_interval_rejected() -> None:
    z = np.zeros((1, 2))
    with pytest.raises(ConfigError):
        algorithm1(z, np.zeros(2), z, z, 1.5, 0.5)
    with pytest.raises(ConfigError):
        FusionParams(alpha=0.5, beta=-0.1)
    with pytest.raises(EstimatorError):
        algorithm1(np.zeros((3, 2)), np.zeros(2), z, z, 0.5, 0.5)


def test_reference_increments_reproduce_truth() -> None:
    traj, _ = make_traj(np.random.default_rng(3), 100)
    inc = reference_increments(traj.truth_ne, traj.p0_ne)
    np.testing.assert_allclose(traj.p0_ne + np.cumsum(inc, axis=0), traj.truth_ne, atol=1e-9)


# --------------------------------------------------------------------------------------------
# The online engine
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_engine_faithful_equals_algorithm1_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    traj, inc = make_traj(rng, 1500, fix_every=7)
    inc[rng.random(inc.shape[0]) < 0.02] = np.nan
    alpha, beta = float(rng.uniform(0.3, 1.0)), float(rng.uniform(0, 1))
    expected = algorithm1(inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, alpha, beta)
    got = run_trajectory(traj, inc, FusionParams(alpha, beta))
    np.testing.assert_array_equal(got, expected)


def test_engine_step_and_fix_api() -> None:
    inc = np.array([[1.0, 0.0], [1.0, 0.0], [math.nan, math.nan]])
    eng = FusionEstimator(
        ReplayStepper(Prediction(inc, None)), FusionParams(0.5, 0.25), p0_ne=(0.0, 0.0)
    )
    assert eng.fix("usbl", (0.0, 0.0), 1.0).reason is FixReason.NO_STEP
    e = eng.step(np.zeros(1), 0.05)
    assert (e.north_m, e.east_m, e.source) == (1.0, 0.0, EstimateSource.PROPAGATED)
    e = eng.step(np.zeros(1), 0.05)
    d = eng.fix(FixKind.USBL, (4.0, 0.0), 1.0)
    assert d.accepted and d.estimate.north_m == 3.0 and d.estimate.source is EstimateSource.FIXED
    d = eng.fix("sonar", (2.0, 2.0), 1.0)  # same step: beta-blended with the USBL fix
    assert (d.estimate.north_m, d.estimate.east_m) == (2.25, 0.75)
    assert eng.fix("usbl", (math.nan, 0.0), 1.0).reason is FixReason.INVALID
    d = eng.fix("usbl", (4.0, 0.0), math.nan)
    assert d.accepted and d.var_assumed
    e = eng.step(np.zeros(1), 0.05)
    assert e.source is EstimateSource.HELD and e.health is Health.PROPAGATION_LOST
    assert (e.north_m, e.east_m) == (eng.estimate.north_m, eng.estimate.east_m)
    assert eng.counts == {
        "usbl_no_step": 1,
        "usbl_accepted": 2,
        "sonar_accepted": 1,
        "usbl_invalid": 1,
    }
    with pytest.raises(ValueError):
        eng.fix("gps", (0.0, 0.0), 1.0)
    with pytest.raises(EstimatorError):
        eng.step(np.zeros(1), 0.0)


def test_honest_variance() -> None:
    """P grows by q per step; at a fix P = alpha^2 P_pre + (1 - alpha)^2 R_obs."""
    q = 1e-3
    traj, inc = make_traj(np.random.default_rng(4), 400)
    alpha, beta = 0.8, 0.3
    run = replay_trajectory(traj, Prediction(inc, np.full_like(inc, q)), FusionParams(alpha, beta))
    hu = np.all(np.isfinite(traj.usbl_ne), axis=1)
    hs = np.all(np.isfinite(traj.sonar_ne), axis=1)
    r_obs = np.where(
        hu & hs,
        beta**2 * traj.usbl_var_m2 + (1 - beta) ** 2 * traj.sonar_var_m2,
        np.where(hu, traj.usbl_var_m2, traj.sonar_var_m2),
    )
    p = np.zeros(2)
    for i in range(400):
        p = p + q
        if hu[i] or hs[i]:
            p = alpha**2 * p + (1 - alpha) ** 2 * r_obs[i]
        np.testing.assert_allclose(run.variance_ne_m2[i], p, rtol=1e-12)
    assert np.all(np.diff(run.variance_ne_m2[:, 0])[~(hu | hs)[1:]] > 0)


def test_no_recent_fix_health() -> None:
    inc = np.zeros((30, 2))
    eng = FusionEstimator(
        ReplayStepper(Prediction(inc, None)), options=FusionOptions(fix_timeout_s=1.0)
    )
    healths = [eng.step(np.zeros(1), 0.05).health for _ in range(30)]
    assert healths[18] is Health.OK and healths[20] is Health.NO_RECENT_FIX


# --------------------------------------------------------------------------------------------
# Gating
# --------------------------------------------------------------------------------------------
def test_gating_rejects_50m_outlier_and_never_blends_it() -> None:
    traj, inc = make_traj(np.random.default_rng(5), 800, p_sonar=0.0, bias=(0.0, 0.0))
    fix_rows = np.flatnonzero(np.all(np.isfinite(traj.usbl_ne), axis=1))
    bad = int(fix_rows[len(fix_rows) // 2])
    usbl = np.array(traj.usbl_ne)
    usbl[bad] += (50.0, 0.0)
    with_outlier = Trajectory(**{**traj.__dict__, "usbl_ne": usbl})
    without = Trajectory(
        **{**traj.__dict__, "usbl_ne": np.where(np.arange(800)[:, None] == bad, np.nan, usbl)}
    )
    opts = FusionOptions(gating=True, default_process_var_m2ps=0.05)
    pred = Prediction(inc, None)
    params = FusionParams(0.7, 0.5)
    run = replay_trajectory(with_outlier, pred, params, opts)
    assert run.counts.get("usbl_gated") == 1
    # the rejected fix left no trace: identical to the run that never saw it
    np.testing.assert_array_equal(run.positions_ne_m, run_trajectory(without, pred, params, opts))
    # and without gating it does do damage
    ungated = run_trajectory(with_outlier, pred, params)
    assert np.max(np.abs(ungated[bad] - traj.truth_ne[bad])) > 10.0
    assert np.max(np.abs(run.positions_ne_m[bad] - traj.truth_ne[bad])) < 3.0


def test_gate_reacquires_after_too_many_rejections() -> None:
    """A prediction that is off by 100 m must not refuse every fix forever."""
    n = 200
    inc = np.zeros((n, 2))
    eng = FusionEstimator(
        ReplayStepper(Prediction(inc, None)),
        options=FusionOptions(gating=True, adaptive_alpha=True, gate_max_rejections=3),
    )
    reasons = []
    for _ in range(8):
        for _ in range(20):
            eng.step(np.zeros(1), 0.05)
        reasons.append(eng.fix("usbl", (100.0, 0.0), 1.0).reason)
    assert reasons[:4] == [FixReason.GATED] * 3 + [FixReason.REACQUIRED]
    assert all(r is FixReason.ACCEPTED for r in reasons[4:])
    assert abs(eng.estimate.north_m - 100.0) < 2.0


# --------------------------------------------------------------------------------------------
# Latency compensation
# --------------------------------------------------------------------------------------------
def delayed_case(delay_steps: int) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """Straight north at 1 m/s, a model drifting east, exact fixes that arrive late."""
    n = 600
    rng = np.random.default_rng(6)
    truth = np.stack([0.05 * np.arange(1, n + 1), np.zeros(n)], axis=1)
    inc = reference_increments(truth, np.zeros(2)) + (0.0, 0.01) + rng.normal(0, 0.002, (n, 2))
    valid = np.arange(10, n - delay_steps, 20)
    arrive = valid + delay_steps
    usbl = np.full((n, 2), np.nan)
    usbl[arrive] = truth[valid] + rng.normal(0, 0.05, (valid.size, 2))
    lat = np.full(n, np.nan)
    lat[arrive] = delay_steps * 0.05
    traj = Trajectory(
        x=np.zeros((n, 1)), feature_names=("unused",), dt_s=np.full(n, 0.05), truth_ne=truth,
        p0_ne=np.zeros(2), usbl_ne=usbl, sonar_ne=np.full((n, 2), np.nan),
        usbl_var_m2=np.where(np.isfinite(lat), 0.05**2, np.nan), sonar_var_m2=np.full(n, np.nan),
        name="delayed", usbl_latency_s=lat,
    )  # fmt: skip
    return traj, inc, valid


def test_latency_compensation_corrects_the_past_and_beats_uncompensated() -> None:
    traj, inc, valid = delayed_case(delay_steps=30)
    params = FusionParams(0.3, 0.5)
    plain = run_trajectory(traj, inc, params)
    comp_opts = FusionOptions(latency_compensation=True, history_s=5.0)
    comp = run_trajectory(traj, inc, params, comp_opts)
    assert rmse(comp, traj.truth_ne) < 0.5 * rmse(plain, traj.truth_ne)
    # correcting the past: when fix k arrives, the present equals Algorithm 1 run with fixes
    # 0..k placed at their valid steps (fix k+1 is valid before fix k arrives, but not yet known)
    for k, v in enumerate(valid):
        at_valid = np.full_like(traj.usbl_ne, np.nan)
        at_valid[valid[: k + 1]] = traj.usbl_ne[valid[: k + 1] + 30]
        oracle = algorithm1_vectorized(
            inc, traj.p0_ne, at_valid, traj.sonar_ne, params.alpha, params.beta
        )
        np.testing.assert_allclose(comp[v + 30], oracle[v + 30], atol=1e-9)


def test_latency_lookup_by_step_and_rejections() -> None:
    inc = np.full((50, 2), 0.1)
    opts = FusionOptions(latency_compensation=True, history_s=0.5)
    eng = FusionEstimator(ReplayStepper(Prediction(inc, None)), FusionParams(0.0, 0.5), opts)
    for _ in range(20):
        eng.step(np.zeros(1), 0.05)
    assert eng.fix("usbl", (0.0, 0.0), 1.0, valid_step=5).reason is FixReason.TOO_OLD
    assert eng.fix("usbl", (0.0, 0.0), 1.0, valid_time_s=5.0).reason is FixReason.FUTURE
    d = eng.fix("usbl", (0.0, 0.0), 1.0, valid_step=15)
    assert d.accepted and d.valid_step == 15
    # alpha = 0 snaps step 15 to the fix; steps 16..19 then add 0.1 each
    np.testing.assert_allclose((eng.estimate.north_m, eng.estimate.east_m), (0.4, 0.4), atol=1e-12)
    d = eng.fix("usbl", (1.0, 1.0), 1.0, valid_time_s=0.05 * 18 + 0.01)  # nearest step: 17
    assert d.valid_step == 17
    np.testing.assert_allclose((eng.estimate.north_m, eng.estimate.east_m), (1.2, 1.2), atol=1e-12)


# --------------------------------------------------------------------------------------------
# Adaptive alpha and the fast evaluator
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "opts",
    [
        FusionOptions(),
        FusionOptions(gating=True, gate_probability=0.99),
        FusionOptions(adaptive_alpha=True, beta_from_variance=True),
        FusionOptions(
            adaptive_alpha=True, gating=True, process_noise_scale=3.0, sonar_var_scale=0.5
        ),
    ],
)
def test_fix_schedule_equals_engine(opts: FusionOptions) -> None:
    rng = np.random.default_rng(7)
    traj, inc = make_traj(rng, 2000, fix_every=9)
    inc[rng.random(2000) < 0.01] = np.nan
    usbl = np.array(traj.usbl_ne)
    rows = np.flatnonzero(np.all(np.isfinite(usbl), axis=1))[::15]
    usbl[rows] += 40.0  # outliers for the gate
    traj = Trajectory(**{**traj.__dict__, "usbl_ne": usbl})
    pred = Prediction(inc, rng.uniform(1e-4, 1e-3, inc.shape))
    params = FusionParams(0.85, 0.35)
    run = replay_trajectory(traj, pred, params, opts)
    sched = FixSchedule(traj, pred, opts)
    offsets, rejected = sched.offsets_engine(params, opts)
    np.testing.assert_allclose(sched.positions(offsets), run.positions_ne_m, atol=1e-9)
    assert rejected == sum(v for k, v in run.counts.items() if k.endswith("_gated"))
    ok = np.all(np.isfinite(traj.truth_ne), axis=1)
    sse = float(np.sum((run.positions_ne_m[ok] - traj.truth_ne[ok]) ** 2))
    assert sched.sse(offsets) == pytest.approx(sse, rel=1e-9)
    if opts.faithful:
        np.testing.assert_allclose(sched.offsets_algorithm1(0.85, 0.35), offsets, atol=1e-9)


def test_adaptive_alpha_beats_fixed_alpha_on_mixed_fix_quality() -> None:
    """Good USBL and poor sonar fixes: one fixed alpha cannot suit both; alpha_t can.

    Both sides get the same small grid search (on this one trajectory, in-sample).
    """
    rng = np.random.default_rng(8)
    traj, inc = make_traj(rng, 4000, usbl_sigma=0.3, sonar_sigma=3.0, p_usbl=0.5, p_sonar=0.9)
    pred = Prediction(inc, np.full_like(inc, 0.005**2))
    sched = FixSchedule(traj, pred)
    n = sched.n_valid
    grid = np.linspace(0.0, 1.0, 41)
    best_fixed = min(
        sched.sse(sched.offsets_algorithm1(a, b)) for a in grid for b in (0.0, 0.5, 0.9, 1.0)
    )
    opts = FusionOptions(adaptive_alpha=True, beta_from_variance=True)
    best_adaptive = min(
        sched.sse(
            sched.offsets_engine(
                FusionParams(), dataclasses.replace(opts, process_noise_scale=float(s))
            )[0]
        )
        for s in np.logspace(-1, 3, 41)
    )
    assert math.sqrt(best_adaptive / n) < 0.8 * math.sqrt(best_fixed / n)


def test_schedule_rejects_latency_options() -> None:
    traj, inc = make_traj(np.random.default_rng(9), 50)
    with pytest.raises(ConfigError):
        FixSchedule(traj, inc).offsets_engine(
            FusionParams(), FusionOptions(latency_compensation=True)
        )


# --------------------------------------------------------------------------------------------
# Metrics and data
# --------------------------------------------------------------------------------------------
def test_rmse_and_r2_by_hand() -> None:
    truth = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [math.nan, 1.0]])
    est = np.array([[0.0, 0.0], [2.0, 3.0], [0.0, 0.0], [9.0, 9.0]])
    # errors^2 on the 3 reference rows: 0, 9, 16 -> RMSE sqrt(25/3)
    assert rmse(est, truth) == pytest.approx(math.sqrt(25.0 / 3.0))
    # SS_tot: north about mean 2 -> 4 + 0 + 4 = 8; east 0 -> 1 - 25/8
    assert r2(est, truth) == pytest.approx(1.0 - 25.0 / 8.0)
    assert r2(truth[:3], truth[:3]) == 1.0
    with pytest.raises(EstimatorError):
        rmse(np.full((2, 2), np.nan), np.zeros((2, 2)))
    with pytest.raises(EstimatorError):
        rmse(np.zeros((2, 2)), np.full((2, 2), np.nan))
    with pytest.raises(EstimatorError):
        r2(np.zeros((2, 2)), np.zeros((2, 2)))


def test_trajectory_validates_and_copies() -> None:
    traj, _ = make_traj(np.random.default_rng(10), 20)
    with pytest.raises(EstimatorError, match="usbl_ne"):
        Trajectory(**{**traj.__dict__, "usbl_ne": np.zeros((19, 2))})
    with pytest.raises(EstimatorError, match="dt_s"):
        Trajectory(**{**traj.__dict__, "dt_s": np.zeros(20)})
    src = np.zeros((20, 2))
    t2 = Trajectory(**{**traj.__dict__, "truth_ne": src})
    src[0, 0] = 99.0
    assert t2.truth_ne[0, 0] == 0.0
    with pytest.raises(ValueError):
        t2.truth_ne[0, 0] = 1.0
    np.testing.assert_allclose(t2.t_s[[0, -1]], [0.05, 1.0])
