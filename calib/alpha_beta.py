"""Fit Algorithm 1's alpha and beta by differential evolution over K trajectory folds.

The paper fits ``alpha, beta in [0, 1]`` once, minimising the mean validation RMSE over K folds
of the *training* trajectories. Alpha and beta are the only free parameters and the propagation
model is fixed, so we read "validation RMSE of fold k" as: the RMSE of Algorithm 1 run with
these alpha, beta over fold k's held-out trajectories, using the model's increments for them::

    score_k(alpha, beta) = sqrt( sum_{j in val_k} sum_i |p_ij - truth_ij|^2 / #rows of val_k )
    objective            = mean_k score_k

(rows pooled within a fold, so a long trajectory weighs more than a short one; rows without a
reference are left out). Which increments: by default the ones given with each trajectory
(the model trained once on all training trajectories). A caller who trains one model per fold,
on that fold's ``fit`` trajectories, passes ``increments_for_fold(fold, trajectory)`` and the
held-out trajectories of each fold are then scored with the predictions of the model that did
not see them. Test trajectories are never passed in: this module only ever sees what it is given.

:func:`fit_adaptive` fits the adaptive mode's noise scales the same way, on the same split
(same names, K and seed give the same folds), so the two are compared like for like.

One evaluation costs O(number of fixes), not O(rows), thanks to
:class:`calib.algorithm1.FixSchedule`; see docs/fusion.md for the measured times.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from calib.algorithm1 import FixSchedule
from calib.blend import FusionOptions, FusionParams
from calib.calibration import CalibrationResult
from calib.folds import Fold, kfold_trajectories
from calib.search import run_de
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction
from models.trajectory import Trajectory

#: One training trajectory with the model's predictions for it.
TrajectoryData = tuple[Trajectory, Prediction | FloatArray]
#: ``increments_for_fold(fold, trajectory)``: predictions for a held-out trajectory of ``fold``.
IncrementsForFold = Callable[["Fold", Trajectory], Prediction | FloatArray]


# --------------------------------------------------------------------------------------------
# The objective
# --------------------------------------------------------------------------------------------
class _FoldSchedules:
    """The held-out trajectories of every fold, reduced to fix schedules."""

    def __init__(
        self,
        data: Sequence[TrajectoryData],
        folds: int,
        seed: int,
        increments_for_fold: IncrementsForFold | None,
        options: FusionOptions,
    ) -> None:
        by_name = {traj.name: (traj, pred) for traj, pred in data}
        if len(by_name) != len(data):
            raise ConfigError("calibration: trajectory names must be unique")
        self.folds = kfold_trajectories([traj.name for traj, _ in data], folds, seed)
        self.schedules: list[list[FixSchedule]] = []
        for fold in self.folds:
            fold_sched = []
            for name in fold.validation:
                traj, pred = by_name[name]
                if increments_for_fold is not None:
                    pred = increments_for_fold(fold, traj)
                fold_sched.append(FixSchedule(traj, pred, options))
            if sum(s.n_valid for s in fold_sched) == 0:
                raise EstimatorError(f"calibration: fold {fold.index} has no reference rows")
            self.schedules.append(fold_sched)

    def scores(self, offsets_of: Callable[[FixSchedule], FloatArray]) -> list[float]:
        """Pooled validation RMSE (m) of each fold for one parameter set."""
        out = []
        for fold_sched in self.schedules:
            sse = 0.0
            n = 0
            for sched in fold_sched:
                if sched.n_valid:
                    sse += sched.sse(offsets_of(sched))
                    n += sched.n_valid
            out.append(math.sqrt(sse / n))
        return out


def fit_alpha_beta(
    trajectories_increments: Sequence[TrajectoryData],
    folds: int = 5,
    seed: int = 0,
    *,
    increments_for_fold: IncrementsForFold | None = None,
    options: FusionOptions | None = None,
    maxiter: int = 100,
    popsize: int = 15,
    tol: float = 1e-4,
) -> CalibrationResult:
    """Fit Algorithm 1's (alpha, beta) in [0, 1]^2 by differential evolution (see module doc).

    ``options`` only matter for how missing variances are filled; the blend is the paper's.
    Raises ConfigError on a bad split request, EstimatorError on malformed data.
    """
    started = time.perf_counter()
    opts = options if options is not None else FusionOptions()
    fs = _FoldSchedules(trajectories_increments, folds, seed, increments_for_fold, opts)

    def fold_scores(theta: FloatArray) -> list[float]:
        a, b = float(theta[0]), float(theta[1])
        return fs.scores(lambda s: s.offsets_algorithm1(a, b))

    def objective(theta: FloatArray) -> float:
        return float(np.mean(fold_scores(theta)))

    found = run_de(
        objective, [(0.0, 1.0), (0.0, 1.0)], seed=seed, maxiter=maxiter, popsize=popsize, tol=tol
    )
    best, n_evals = found.x, found.n_evals
    best = np.clip(best, 0.0, 1.0)
    scores = fold_scores(best)
    baseline = float(np.mean(fold_scores(np.array([1.0, 0.5]))))
    return CalibrationResult(
        method="algorithm1",
        alpha=float(best[0]),
        beta=float(best[1]),
        options=opts,
        fold_scores=tuple(scores),
        mean_val_rmse=float(np.mean(scores)),
        propagation_only_val_rmse=baseline,
        n_evals=n_evals,
        seconds=time.perf_counter() - started,
        seed=seed,
        folds=fs.folds,
    )


def fit_adaptive(
    trajectories_increments: Sequence[TrajectoryData],
    folds: int = 5,
    seed: int = 0,
    *,
    increments_for_fold: IncrementsForFold | None = None,
    options: FusionOptions | None = None,
    log10_process_scale_bounds: tuple[float, float] = (-4.0, 6.0),
    log10_sonar_scale_bounds: tuple[float, float] = (-2.0, 2.0),
    maxiter: int = 100,
    popsize: int = 15,
    tol: float = 1e-4,
) -> CalibrationResult:
    """Fit the adaptive mode's noise scales the same way as :func:`fit_alpha_beta`.

    Fitted: ``process_noise_scale`` and ``sonar_var_scale`` (log10, USBL's scale is the unit;
    without gating only their ratio to the fix variances matters), plus ``beta`` when
    ``options.beta_from_variance`` is off. ``options`` (default: adaptive alpha with
    inverse-variance beta) may add gating; latency compensation cannot be fitted here.
    Raises ConfigError for options without ``adaptive_alpha`` or with latency compensation.
    """
    started = time.perf_counter()
    base = (
        options
        if options is not None
        else FusionOptions(adaptive_alpha=True, beta_from_variance=True)
    )
    if not base.adaptive_alpha:
        raise ConfigError("fit_adaptive: options.adaptive_alpha must be on")
    if base.latency_compensation:
        raise ConfigError(
            "fit_adaptive: latency compensation cannot be calibrated here; fit without it"
        )
    fs = _FoldSchedules(trajectories_increments, folds, seed, increments_for_fold, base)
    fit_beta = not base.beta_from_variance

    def unpack(theta: FloatArray) -> tuple[FusionParams, FusionOptions]:
        opts = dataclasses.replace(
            base,
            process_noise_scale=10.0 ** float(theta[0]),
            sonar_var_scale=10.0 ** float(theta[1]),
        )
        beta = float(np.clip(theta[2], 0.0, 1.0)) if fit_beta else 0.5
        return FusionParams(1.0, beta), opts

    def fold_scores(theta: FloatArray) -> list[float]:
        params, opts = unpack(theta)
        return fs.scores(lambda s: s.offsets_engine(params, opts)[0])

    def objective(theta: FloatArray) -> float:
        return float(np.mean(fold_scores(theta)))

    bounds = [log10_process_scale_bounds, log10_sonar_scale_bounds]
    if fit_beta:
        bounds.append((0.0, 1.0))
    found = run_de(objective, bounds, seed=seed, maxiter=maxiter, popsize=popsize, tol=tol)
    best, n_evals = found.x, found.n_evals
    params, opts = unpack(best)
    scores = fold_scores(best)
    baseline = float(np.mean(fs.scores(lambda s: s.offsets_algorithm1(1.0, 0.5))))
    return CalibrationResult(
        method="adaptive",
        alpha=params.alpha,
        beta=params.beta,
        options=opts,
        fold_scores=tuple(scores),
        mean_val_rmse=float(np.mean(scores)),
        propagation_only_val_rmse=baseline,
        n_evals=n_evals,
        seconds=time.perf_counter() - started,
        seed=seed,
        folds=fs.folds,
    )
