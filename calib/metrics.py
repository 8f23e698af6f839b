"""Scores of a position estimate against the reference: the paper's RMSE and R^2."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from drivers.errors import EstimatorError
from models.base import FloatArray


def _valid_pairs(est: FloatArray, truth: FloatArray) -> tuple[FloatArray, FloatArray]:
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if e.shape != t.shape or e.ndim != 2 or e.shape[1] != 2:
        raise EstimatorError(f"est and truth must both be (N, 2), got {e.shape} and {t.shape}")
    valid = np.all(np.isfinite(t), axis=1)
    if not valid.any():
        raise EstimatorError("no reference rows to score against")
    if not np.all(np.isfinite(e[valid])):
        raise EstimatorError("estimate is not finite where the reference exists")
    return e[valid], t[valid]


def rmse(est: FloatArray, truth: FloatArray) -> float:
    """The paper's RMSE (m): ``sqrt(mean_i(dn_i^2 + de_i^2))`` over rows with a reference.

    Raises EstimatorError on shape mismatch, no reference row, or a non-finite estimate.
    """
    e, t = _valid_pairs(est, truth)
    return float(np.sqrt(np.mean(np.sum((e - t) ** 2, axis=1))))


def rmse_pooled(pairs: Iterable[tuple[FloatArray, FloatArray]]) -> float:
    """RMSE (m) over the rows of several trajectories together (each row weighs the same)."""
    sse = 0.0
    n = 0
    for est, truth in pairs:
        e, t = _valid_pairs(est, truth)
        sse += float(np.sum((e - t) ** 2))
        n += e.shape[0]
    if n == 0:
        raise EstimatorError("rmse_pooled: no trajectories")
    return math.sqrt(sse / n)


def r2(est: FloatArray, truth: FloatArray) -> float:
    """R^2 on local metric coordinates: ``1 - SS_res / SS_tot`` over both coordinates.

    ``SS_res = sum_i |est_i - truth_i|^2`` and ``SS_tot = sum_i |truth_i - mean(truth)|^2`` with the
    per-coordinate mean, over rows with a reference. The origin (track start) does not change
    it. Raises EstimatorError as :func:`rmse`, or if the reference does not move (SS_tot = 0).
    """
    e, t = _valid_pairs(est, truth)
    ss_res = float(np.sum((e - t) ** 2))
    ss_tot = float(np.sum((t - t.mean(axis=0)) ** 2))
    if ss_tot <= 0:
        raise EstimatorError("r2: the reference does not move (SS_tot = 0)")
    return 1.0 - ss_res / ss_tot
