"""K-fold split, differential-evolution calibration of alpha/beta and of the adaptive mode."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.algorithm1 import algorithm1
from calib.alpha_beta import fit_adaptive, fit_alpha_beta
from calib.blend import FusionOptions
from calib.calibration import (
    CALIBRATION_VERSION,
    calibration_to_dict,
    load_calibration,
    save_calibration,
)
from calib.folds import Fold, kfold_trajectories
from calib.metrics import rmse_pooled
from companion.fusion.fusion_estimator import run_trajectory
from drivers.errors import ConfigError
from models.base import Prediction
from models.trajectory import Trajectory


def make_traj(
    rng: np.random.Generator, n: int, name: str, bias: tuple[float, float]
) -> tuple[Trajectory, np.ndarray]:
    """A wandering 1 m/s track; USBL (sigma 0.3 m) and sonar (sigma 3 m) fixes at the same
    1 Hz steps, each missing 30 % of the time; model increments with a constant bias."""
    heading = np.cumsum(rng.normal(0, 0.01, n)) + rng.uniform(0, 2 * math.pi)
    inc_true = 0.05 * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    p0 = rng.normal(0, 5, 2)
    truth = p0 + np.cumsum(inc_true, axis=0)
    at = np.arange(n) % 20 == 19
    mu = at & (rng.random(n) < 0.7)
    ms = at & (rng.random(n) < 0.7)
    usbl = np.where(mu[:, None], truth + rng.normal(0, 0.3, (n, 2)), np.nan)
    sonar = np.where(ms[:, None], truth + rng.normal(0, 3.0, (n, 2)), np.nan)
    traj = Trajectory(
        x=np.zeros((n, 1)), feature_names=("unused",), dt_s=np.full(n, 0.05), truth_ne=truth,
        p0_ne=p0, usbl_ne=usbl, sonar_ne=sonar, usbl_var_m2=np.where(mu, 0.09, np.nan),
        sonar_var_m2=np.where(ms, 9.0, np.nan), name=name,
    )  # fmt: skip
    return traj, inc_true + np.asarray(bias) + rng.normal(0, 0.003, (n, 2))


@pytest.fixture(scope="module")
def data() -> list[tuple[Trajectory, np.ndarray]]:
    rng = np.random.default_rng(11)
    return [make_traj(rng, 1200, f"run{i:02d}", (0.006, -0.004)) for i in range(8)]


# --------------------------------------------------------------------------------------------
# The split
# --------------------------------------------------------------------------------------------
@given(st.integers(2, 30), st.integers(2, 10), st.integers(0, 2**31 - 1))
@settings(max_examples=200, deadline=None)
def test_kfold_never_leaks(n: int, k: int, seed: int) -> None:
    names = [f"traj{i}" for i in range(n)]
    if k > n:
        with pytest.raises(ConfigError):
            kfold_trajectories(names, k, seed)
        return
    folds = kfold_trajectories(names, k, seed)
    assert len(folds) == k
    held = [name for f in folds for name in f.validation]
    assert sorted(held) == sorted(names)  # each trajectory in exactly one validation fold
    for f in folds:
        assert f.validation, "empty validation fold"
        assert not set(f.fit) & set(f.validation)  # never in that fold's fit
        assert set(f.fit) | set(f.validation) == set(names)  # nothing it was not given
    assert folds == kfold_trajectories(names, k, seed)


def test_kfold_rejects_duplicates() -> None:
    with pytest.raises(ConfigError, match="unique"):
        kfold_trajectories(["a", "b", "a"], 2, 0)


# --------------------------------------------------------------------------------------------
# Alpha / beta
# --------------------------------------------------------------------------------------------
def test_fit_alpha_beta_recovers_correction_and_beta(
    data: list[tuple[Trajectory, np.ndarray]],
) -> None:
    res = fit_alpha_beta(data, folds=4, seed=3)
    assert 0.0 <= res.alpha < 0.95  # a biased propagation needs correcting
    assert res.mean_val_rmse < 0.5 * res.propagation_only_val_rmse
    assert res.beta > 0.8  # USBL (0.3 m) is far better than sonar (3 m)
    assert res.n_evals > 0 and res.seconds > 0
    # the fold scores are what Algorithm 1 scores on each fold's held-out trajectories
    by_name = {t.name: (t, inc) for t, inc in data}
    for f, score in zip(res.folds, res.fold_scores, strict=True):
        pairs = []
        for name in f.validation:
            t, inc = by_name[name]
            pairs.append(
                (algorithm1(inc, t.p0_ne, t.usbl_ne, t.sonar_ne, res.alpha, res.beta), t.truth_ne)
            )
        assert rmse_pooled(pairs) == pytest.approx(score, rel=1e-9)
    # and the optimum beats its neighbours
    for da in (-0.05, 0.05):
        a = min(max(res.alpha + da, 0.0), 1.0)
        worse = np.mean(
            [
                rmse_pooled(
                    [
                        (
                            algorithm1(
                                by_name[n][1],
                                by_name[n][0].p0_ne,
                                by_name[n][0].usbl_ne,
                                by_name[n][0].sonar_ne,
                                a,
                                res.beta,
                            ),
                            by_name[n][0].truth_ne,
                        )
                        for n in f.validation
                    ]
                )
                for f in res.folds
            ]
        )
        assert worse >= res.mean_val_rmse - 1e-9


def test_unbiased_exact_propagation_keeps_alpha_one() -> None:
    rng = np.random.default_rng(12)
    data = []
    for i in range(4):
        t, _ = make_traj(rng, 600, f"exact{i}", (0.0, 0.0))
        exact = np.diff(np.vstack([t.p0_ne, t.truth_ne]), axis=0)
        data.append((t, exact))
    res = fit_alpha_beta(data, folds=2, seed=0, maxiter=30)
    assert res.alpha > 0.999 and res.mean_val_rmse < 1e-4


def test_increments_hook_sees_each_trajectory_once_in_its_validation_fold(
    data: list[tuple[Trajectory, np.ndarray]],
) -> None:
    given_names = {t.name for t, _ in data}
    by_name = {t.name: inc for t, inc in data}
    calls: list[tuple[Fold, str]] = []

    def hook(fold: Fold, traj: Trajectory) -> Prediction:
        calls.append((fold, traj.name))
        assert traj.name in fold.validation and traj.name not in fold.fit
        return Prediction(by_name[traj.name], None)

    res = fit_alpha_beta(data, folds=4, seed=3, increments_for_fold=hook, maxiter=20)
    assert sorted(name for _, name in calls) == sorted(given_names)
    assert {name for f in res.folds for name in (*f.fit, *f.validation)} == given_names
    # same increments as the default path -> same objective at the optimum
    plain = fit_alpha_beta(data, folds=4, seed=3, maxiter=20)
    assert res.mean_val_rmse == pytest.approx(plain.mean_val_rmse, rel=1e-9)


def test_calibration_file_round_trip(
    tmp_path: Path, data: list[tuple[Trajectory, np.ndarray]]
) -> None:
    res = fit_alpha_beta(data[:4], folds=2, seed=1, maxiter=10)
    path = tmp_path / "calib.json"
    save_calibration(res, path)
    back = load_calibration(path)
    assert back == res
    d = json.loads(path.read_text())
    assert d["format"] == "companion-calibration" and d["version"] == CALIBRATION_VERSION
    for bad, match in (
        ({**d, "version": CALIBRATION_VERSION + 1}, "newer"),
        ({**d, "colour": "red"}, "colour"),
        ({**d, "options": {**d["options"], "gating_please": True}}, "gating_please"),
        ({k: v for k, v in d.items() if k != "alpha"}, "alpha"),
        ({**d, "alpha": "0.5"}, "alpha"),
        ({**d, "format": "something-else"}, "not a"),
    ):
        path.write_text(json.dumps(bad))
        with pytest.raises(ConfigError, match=match):
            load_calibration(path)
    path.write_text("{not json")
    with pytest.raises(ConfigError):
        load_calibration(path)


# --------------------------------------------------------------------------------------------
# Adaptive mode, same split
# --------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_fit_adaptive_same_split_and_beats_fixed_alpha(
    data: list[tuple[Trajectory, np.ndarray]],
) -> None:
    preds = [(t, Prediction(inc, np.full_like(inc, 1e-5))) for t, inc in data]
    fixed = fit_alpha_beta(preds, folds=4, seed=3, maxiter=30)
    adaptive = fit_adaptive(preds, folds=4, seed=3, maxiter=15, popsize=8)
    assert adaptive.folds == fixed.folds
    assert adaptive.method == "adaptive" and adaptive.options.adaptive_alpha
    assert adaptive.mean_val_rmse < fixed.mean_val_rmse
    # the fold scores are the online engine's, with the fitted options
    by_name = {t.name: p for t, p in preds}
    tr = {t.name: t for t, _ in preds}
    f = adaptive.folds[0]
    pooled = rmse_pooled(
        [
            (run_trajectory(tr[n], by_name[n], adaptive.params, adaptive.options), tr[n].truth_ne)
            for n in f.validation
        ]
    )
    assert pooled == pytest.approx(adaptive.fold_scores[0], rel=1e-9)
    d = calibration_to_dict(adaptive)
    assert d["options"]["process_noise_scale"] == adaptive.options.process_noise_scale


def test_fit_adaptive_rejects_unfittable_options(data: list[tuple[Trajectory, np.ndarray]]) -> None:
    with pytest.raises(ConfigError):
        fit_adaptive(data, options=FusionOptions())
    with pytest.raises(ConfigError):
        fit_adaptive(data, options=FusionOptions(adaptive_alpha=True, latency_compensation=True))
