"""Is a model's predictive variance honest? Calibration against the windowed drift.

A propagation model's per-step variance is what the estimators weigh its increments with (the
fusion estimator's adaptive weight, the hybrid EKF's learned Q, the smoothers' motion noise). Over
a window of ``W`` seconds of pure propagation the position error per axis is
``e = sum(increments) - (truth_end - truth_start)`` and the model claims ``v = sum(variances)``;
with an honest variance ``z = e / sqrt(v)`` is standard normal: 68.3 / 95.4 / 99.7 % of the
windows within 1 / 2 / 3 sigma. :func:`fit_variance_scale` finds the factor ``k`` on the
variance that makes the mean of ``z^2`` equal 1 on held-out trajectories (the model did not
train on them); :func:`coverage` measures the shares, before or after ``k``, on any set.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from models.base import FloatArray, Prediction
from models.trajectory import Trajectory

#: Window lengths (s) of the calibration and the coverage.
WINDOWS_S: tuple[float, ...] = (5.0, 20.0, 60.0)
#: Shares within 1, 2, 3 sigma of a standard normal (one axis).
HONEST_WITHIN: tuple[float, float, float] = (0.6827, 0.9545, 0.9973)


def window_z(
    runs: Sequence[tuple[Trajectory, Prediction]], window_s: float
) -> tuple[FloatArray, FloatArray]:
    """Per-axis errors ``e`` and claimed variances ``v`` (M, 2) of non-overlapping windows of
    ``window_s`` seconds whose every increment and variance is finite and whose ends have a
    reference."""
    errs, vars_ = [], []
    for traj, pred in runs:
        if pred.variance_m2 is None or traj.n_steps < 2:
            continue
        inc = np.asarray(pred.increment_m, dtype=np.float64)
        var = np.asarray(pred.variance_m2, dtype=np.float64)
        ok_step = np.all(np.isfinite(inc), axis=1) & np.all(np.isfinite(var), axis=1)
        t = traj.t_s
        edges = np.searchsorted(t, np.arange(t[0], t[-1], window_s), side="left")
        for a, b in itertools.pairwise(edges):
            if b - a < 2 or not ok_step[a + 1 : b + 1].all():
                continue
            if not (
                np.all(np.isfinite(traj.truth_ne[a])) and np.all(np.isfinite(traj.truth_ne[b]))
            ):
                continue
            errs.append(inc[a + 1 : b + 1].sum(axis=0) - (traj.truth_ne[b] - traj.truth_ne[a]))
            vars_.append(var[a + 1 : b + 1].sum(axis=0))
    if not errs:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.array(errs), np.array(vars_)


def fit_variance_scale(
    runs: Sequence[tuple[Trajectory, Prediction]], windows_s: Sequence[float] = WINDOWS_S
) -> float | None:
    """The factor on the variance that makes the mean ``z^2`` over every window (every length,
    both axes) equal 1; None without a window to read."""
    ratios = []
    for w in windows_s:
        e, v = window_z(runs, w)
        ok = v > 0
        if ok.any():
            ratios.append(float(np.mean(e[ok] ** 2 / v[ok])))
    if not ratios:
        return None
    k = float(np.mean(ratios))  # each window length weighs the same
    return k if math.isfinite(k) and k > 0 else None


def coverage(
    runs: Sequence[tuple[Trajectory, Prediction]],
    scale: float = 1.0,
    windows_s: Sequence[float] = WINDOWS_S,
) -> dict[str, Any]:
    """Per window length: windows, the shares of ``|z|`` within 1/2/3 sigma (both axes pooled)
    with the variance times ``scale``, and the mean ``z^2`` (1 when honest)."""
    out: dict[str, Any] = {}
    for w in windows_s:
        e, v = window_z(runs, w)
        ok = v > 0
        if not ok.any():
            out[f"{w:g}"] = {"windows": 0}
            continue
        z = np.abs(e[ok]) / np.sqrt(v[ok] * scale)
        out[f"{w:g}"] = {
            "windows": int(e.shape[0]),
            "within": [float(np.mean(z <= s)) for s in (1.0, 2.0, 3.0)],
            "mean_z2": float(np.mean(z**2)),
        }
    return out
