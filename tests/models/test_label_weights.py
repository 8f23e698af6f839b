"""Label weights: a label the smoother is unsure of counts less, in every trainer.

Each trainer is given targets of which a share is corrupted and told (through the label
variance) which ones: with the weights it learns the clean map, without them it does not.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.errors import EstimatorError
from models import bsmslnn as bs
from models.base import feature_names
from models.residual import drift_loss, prepare_trajectory, target_weights
from models.trajectory import (
    Trajectory,
    normalise_weights,
    pair_weights,
    position_variances,
)

pytest.importorskip("torch")

NAMES = feature_names(False)
D = len(NAMES)


def test_pair_weights_and_their_normalisation() -> None:
    var = np.array([0.01, 0.01, 1.0, 0.0])
    w = pair_weights(var, [0, 1, 2], [1, 2, 3])
    assert w[0] == pytest.approx(1 / 0.02)
    assert w[1] == pytest.approx(1 / 1.01)
    assert w[2] == pytest.approx(1 / (1.0 + 1e-6))  # a zero variance is floored, not infinite
    assert np.isnan(pair_weights(np.array([np.nan, 1.0]), [0], [1])[0])
    parts = normalise_weights([np.array([1.0, 3.0]), np.array([2.0])])
    assert parts is not None
    assert float(np.mean(np.concatenate(parts))) == pytest.approx(1.0)
    assert parts[0][1] / parts[0][0] == pytest.approx(3.0)
    assert normalise_weights([None, None]) is None
    with pytest.raises(EstimatorError, match="mixes reference and smoother"):
        normalise_weights([np.ones(2), None])
    with pytest.raises(EstimatorError, match="finite and > 0"):
        normalise_weights([np.array([1.0, -1.0])])


def _corrupted(seed: int, n: int = 1500) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows, clean targets, the targets with 40 % of them corrupted, and their weights."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 1.0, (n, D))
    a = np.random.default_rng(99).normal(0.0, 1.0, (D, 2))
    y = 0.05 * x @ a
    bad = rng.random(n) < 0.4
    noisy = y + np.where(bad[:, None], rng.normal(0.0, 0.5, (n, 2)), 0.0)
    w = np.where(bad, 1e-3, 1.0)
    return x, y, noisy, w


def test_dnn_learns_the_clean_map_when_the_corrupted_labels_weigh_little() -> None:
    from models.train_torch import train_dnn

    x, _, noisy, w = _corrupted(0)
    vx, vy, _, _ = _corrupted(1)
    kw = {"max_epochs": 25, "patience": 25, "seed": 0, "hidden_units": (32,)}
    # Early stopping on clean validation rows in both runs: only the training loss differs.
    plain = train_dnn([x], [noisy], [vx], [vy], NAMES, **kw)
    weights = normalise_weights([w])
    weighted = train_dnn([x], [noisy], [vx], [vy], NAMES, train_w=weights, **kw)

    def err(m: object) -> float:
        pred = m.predict(vx, np.full(len(vx), 0.05)).increment_m  # type: ignore[attr-defined]
        return float(np.sqrt(np.mean(np.sum((pred - vy) ** 2, axis=1))))

    assert err(weighted) < 0.6 * err(plain)
    assert weighted.history.settings["label_weights"] == "smoother_variance"
    with pytest.raises(EstimatorError, match="one weight per training row"):
        train_dnn([x], [noisy], [vx], [vy], NAMES, train_w=[w[:-1]], **kw)


def test_bsmslnn_row_weights_keep_the_corrupted_labels_out_of_the_experts() -> None:
    x, _, noisy, w = _corrupted(2, 1200)
    kw = {"max_iter": 40, "seed": 0, "n_experts": 2}
    plain = bs.train_bsmslnn([x], [noisy], NAMES, **kw)
    weighted = bs.train_bsmslnn([x], [noisy], NAMES, label_weights=normalise_weights([w]), **kw)
    vx, vy, _, _ = _corrupted(3, 600)

    def err(m: bs.BsmslnnModel) -> float:
        pred = m.kernel_predict(vx).increment_m
        return float(np.sqrt(np.mean(np.sum((pred - vy) ** 2, axis=1))))

    assert err(weighted) < 0.7 * err(plain)
    with pytest.raises(EstimatorError, match="label_weights: one weight per training row"):
        bs.train_bsmslnn([x], [noisy], NAMES, label_weights=[w[:10]], **kw)


def _drive(n: int = 2400) -> Trajectory:
    """A vehicle at 1 m/s on a slow turn, with an exact reference track."""
    dt = 0.05
    t = np.arange(n) * dt
    psi = 0.02 * t
    x = np.zeros((n, D))
    ix = {name: i for i, name in enumerate(NAMES)}
    x[:, ix["heading_rad"]] = psi
    x[:, ix["force_z_mps2"]] = -9.81
    x[:, ix["dvl_vx_mps"]] = 1.0
    truth = np.cumsum(np.stack([np.cos(psi), np.sin(psi)], axis=1) * dt, axis=0)
    nan = np.full((n, 2), np.nan)
    return Trajectory(
        x, NAMES, np.full(n, dt), truth, np.zeros(2), nan, nan, np.full(n, np.nan),
        np.full(n, np.nan), "drive",
    )  # fmt: skip


def test_drift_windows_over_an_uncertain_stretch_weigh_little() -> None:
    """Dead reckoning is exact here, so every drift error comes from the labels: a stretch of
    wrong labels the smoother says it is unsure of barely moves the weighted loss."""
    base = _drive()
    n = base.n_steps
    wrong = base.truth_ne.copy()
    walk = np.cumsum(np.random.default_rng(0).normal(0.0, 0.05, (n // 2, 2)), axis=0)
    wrong[n // 2 :] += walk
    var = np.full(n, 0.01)
    var[n // 2 :] = 100.0
    smoothed = dataclasses.replace(base, truth_ne=wrong, truth_var_m2=var, labels="smoother")
    unweighted = dataclasses.replace(base, truth_ne=wrong)

    def loss(t: Trajectory) -> float:
        return drift_loss(
            lambda phi: np.zeros((len(phi), 2)), [prepare_trajectory(t, depth_aware=False)]
        )

    assert loss(base) < 1e-12
    assert loss(smoothed) < 0.05 * loss(unweighted)
    inp = prepare_trajectory(smoothed, depth_aware=False)
    w = target_weights(inp, 5.0)
    assert w is not None and w[200] > 1000 * w[-10]
    assert np.isnan(w[0])  # a window that ends at p0: no target ends at the start point
    assert (
        position_variances(base) is None
        and target_weights(prepare_trajectory(base, depth_aware=False), 5.0) is None
    )


def test_the_torch_drift_loss_weighs_the_windows_the_same_way() -> None:
    import torch

    from models.base import Standardizer
    from models.residual import residual_feature_names
    from models.train_torch import _drift_pieces

    base = _drive(1200)
    n = base.n_steps
    wrong = base.truth_ne.copy()
    wrong[n // 2 :] += np.cumsum(np.random.default_rng(1).normal(0.0, 0.05, (n - n // 2, 2)), 0)
    var = np.full(n, 0.01)
    var[n // 2 :] = 100.0
    labelled = dataclasses.replace(base, truth_ne=wrong, truth_var_m2=var, labels="smoother")
    inputs = [
        prepare_trajectory(t, depth_aware=False)
        for t in (labelled, dataclasses.replace(base, truth_ne=wrong))
    ]
    assert inputs[0].phi.shape[1] == len(residual_feature_names(False))
    scaler = Standardizer.fit(inputs[0].phi)
    steps = [100, 400]
    weighted = _drift_pieces([inputs[0]], scaler, steps, chunked=False, stateful=False)
    plain = _drift_pieces([inputs[1]], scaler, steps, chunked=False, stateful=False)
    zero = torch.zeros((n, 2))
    flat = np.concatenate([w.numpy() for p in weighted for w in (p.w or [])])
    assert float(np.mean(flat)) == pytest.approx(1.0, rel=1e-5)
    assert float(weighted[0].loss(zero, 1.0)) < 0.05 * float(plain[0].loss(zero, 1.0))
    with pytest.raises(EstimatorError, match="mixes reference and smoother"):
        _drift_pieces(inputs, scaler, steps, chunked=False, stateful=False)
    assert math.isfinite(float(plain[0].loss(zero, 1.0)))
