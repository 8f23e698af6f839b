"""The physics-informed residual form: dead reckoning's geometry plus a learned correction."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.base import feature_names
from models.dead_reckoning import DeadReckoning
from models.dnn import DriftTrainingHistory
from models.registry import load_model
from models.residual import (
    ResidualModel,
    drift_loss,
    effect_of,
    prepare,
    prepare_trajectory,
    residual_feature_names,
    smoothed_targets,
    train_residual_bsmslnn,
)
from models.trajectory import Trajectory

NAMES = feature_names(False)
IX = {n: i for i, n in enumerate(NAMES)}
DT = 0.05


def dts(n: int, dt: float = DT) -> np.ndarray:
    return np.full(n, dt)


def _trajectory(seed: int, n: int = 2400, misalign_rad: float = 0.02) -> Trajectory:
    """A vehicle turning slowly at 1 m/s whose DVL is mounted ``misalign_rad`` off the bow."""
    rng = np.random.default_rng(seed)
    dt = 0.05
    t = np.arange(n) * dt
    psi = (0.3 * seed + 0.02 * t + 0.4 * np.sin(0.01 * t)) % (2 * math.pi)
    v_true = np.stack([1.0 + 0.2 * np.sin(0.05 * t), 0.05 * np.cos(0.03 * t)], axis=1)
    c, s = math.cos(-misalign_rad), math.sin(-misalign_rad)
    v_dvl = np.stack([c * v_true[:, 0] - s * v_true[:, 1], s * v_true[:, 0] + c * v_true[:, 1]], 1)
    v_dvl = v_dvl + rng.normal(0.0, 0.003, v_dvl.shape)
    x = np.zeros((n, len(NAMES)))
    x[:, IX["heading_rad"]] = psi
    x[:, IX["rate_z_radps"]] = 0.02
    x[:, IX["force_z_mps2"]] = -9.81
    x[:, IX["dvl_vx_mps"]] = v_dvl[:, 0]
    x[:, IX["dvl_vy_mps"]] = v_dvl[:, 1]
    cp, sp = np.cos(psi), np.sin(psi)
    inc = np.stack(
        [cp * v_true[:, 0] - sp * v_true[:, 1], sp * v_true[:, 0] + cp * v_true[:, 1]], 1
    )
    truth = np.cumsum(inc * dt, axis=0) + rng.normal(0.0, 0.01, (n, 2))
    nan = np.full((n, 2), np.nan)
    return Trajectory(
        x, NAMES, np.full(n, dt), truth, np.zeros(2), nan, nan, np.full(n, np.nan),
        np.full(n, np.nan), f"t{seed}",
    )  # fmt: skip


def test_smoothed_targets_see_the_misalignment_through_rtk_noise() -> None:
    inp = prepare_trajectory(_trajectory(0), depth_aware=False)
    y = smoothed_targets(inp, 5.0)
    ok = np.all(np.isfinite(y), axis=1)
    # A 0.02 rad misalignment at ~1 m/s: the lateral residual is about +0.02 m/s.
    assert np.median(y[ok, 1]) == pytest.approx(0.02, abs=0.004)
    assert np.std(y[ok, 1]) < 0.01  # RTK noise telescopes out of the window sums


def test_residual_bsmslnn_learns_the_misalignment_and_beats_dead_reckoning() -> None:
    train = [prepare_trajectory(_trajectory(s), depth_aware=False) for s in range(4)]
    val = [prepare_trajectory(_trajectory(10), depth_aware=False)]
    inner = train_residual_bsmslnn(
        train, val, residual_feature_names(False), max_iter=40, n_experts=2, seed=0
    )
    model = ResidualModel(inner, NAMES, effect=effect_of(inner))
    # The DVL is turned +0.02 rad: the correction turns its velocity back by the same angle.
    assert model.effect[0] == pytest.approx(-0.02, abs=0.005)
    test = _trajectory(20)
    dr = DeadReckoning(NAMES).predict(test.x, test.dt_s).increment_m
    res = model.predict(test.x, test.dt_s).increment_m
    err_dr = np.linalg.norm(np.cumsum(dr, 0)[-1] - test.truth_ne[-1])
    err_res = np.linalg.norm(np.cumsum(res, 0)[-1] - test.truth_ne[-1])
    assert err_res < 0.5 * err_dr
    inp = prepare_trajectory(test, depth_aware=False)
    assert drift_loss(lambda phi: model.correction(phi, inp.dt_s)[0], [inp]) < drift_loss(
        lambda phi: np.zeros((len(phi), 2)), [inp]
    )


def test_stepper_equals_predict_and_file_round_trip(tmp_path: Path) -> None:
    train = [prepare_trajectory(_trajectory(s, 800), depth_aware=False) for s in range(2)]
    val = [prepare_trajectory(_trajectory(9, 800), depth_aware=False)]
    inner = train_residual_bsmslnn(
        train, val, residual_feature_names(False), max_iter=5, n_experts=2, seed=0
    )
    model = ResidualModel(inner, NAMES, effect=(0.01, -0.002))
    x = _trajectory(3, 300).x.copy()
    x[100:110, IX["dvl_vx_mps"]] = np.nan  # a DVL dropout: lost steps
    batch = model.predict(x, dts(300))
    assert np.all(np.isnan(batch.increment_m[100:110]))
    st = model.stepper()
    rows = [st.step(r, DT) for r in x]
    np.testing.assert_allclose(np.array([r[0] for r in rows]), batch.increment_m, atol=1e-12)
    assert batch.variance_m2 is not None
    np.testing.assert_allclose(np.array([r[1] for r in rows]), batch.variance_m2, rtol=1e-9)
    model.save(tmp_path / "m.npz")
    back = load_model(tmp_path / "m.npz")
    assert back.kind == "residual"
    np.testing.assert_array_equal(back.predict(x, dts(300)).increment_m, batch.increment_m)
    # Any rate: the correction is a velocity, each row integrated over its own step.
    fast = model.predict(x, dts(300, 0.01)).increment_m
    ok = np.all(np.isfinite(fast), axis=1)
    np.testing.assert_allclose(fast[ok], batch.increment_m[ok] * 0.2, rtol=1e-6, atol=1e-12)
    model.check_rate(200.0)
    model.check_rate(1.0)


def test_prepare_rows_without_any_valid_dvl_are_not_usable() -> None:
    x = _trajectory(1, 50).x.copy()
    x[:5, IX["dvl_vx_mps"]] = np.nan
    inp = prepare(x, dts(50), NAMES, depth_aware=False)
    assert not inp.usable[:5].any() and inp.usable[5:].all()
    assert np.all(np.isfinite(inp.phi))


@pytest.mark.parametrize("kind", ["dnn", "lstm"])
def test_torch_residuals_start_at_dead_reckoning_and_round_trip(kind: str, tmp_path: Path) -> None:
    from models.residual import correction_scale_mps
    from models.train_torch import train_residual

    train = [prepare_trajectory(_trajectory(s, 1600), depth_aware=False) for s in range(3)]
    val = [prepare_trajectory(_trajectory(9, 1600), depth_aware=False)]
    inner = train_residual(
        kind, train, val, residual_feature_names(False),
        out_std_mps=correction_scale_mps(train), max_epochs=6, patience=6,
    )  # fmt: skip
    h = inner.history
    assert isinstance(h, DriftTrainingHistory)  # drift RMS in m/s, not a per-step RMSE
    assert h.val_drift_rms_mps[0] == h.dead_reckoning_val_drift_rms_mps  # epoch 0: DR itself
    assert h.best_val_drift_rms_mps < h.dead_reckoning_val_drift_rms_mps  # misalignment learnt
    model = ResidualModel(inner, NAMES)
    assert model.rate_hz == pytest.approx(20.0)
    x = _trajectory(4, 200).x
    dt = dts(200)
    model.save(tmp_path / "m.npz")
    back = load_model(tmp_path / "m.npz")
    assert back.rate_hz == model.rate_hz
    assert isinstance(back, ResidualModel) and back.history == h  # the kind survives the file
    np.testing.assert_allclose(back.predict(x, dt).increment_m, model.predict(x, dt).increment_m)
    st = back.stepper()
    np.testing.assert_allclose(
        [st.step(r, DT)[0] for r in x], model.predict(x, dt).increment_m, atol=1e-10
    )
