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
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.algorithm1 import FixSchedule
from calib.blend import FusionOptions, FusionParams
from calib.folds import Fold, kfold_trajectories
from calib.search import run_de
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction
from models.trajectory import Trajectory

CALIBRATION_FORMAT = "companion-calibration"
CALIBRATION_VERSION = 1

#: One training trajectory with the model's predictions for it.
TrajectoryData = tuple[Trajectory, Prediction | FloatArray]
#: ``increments_for_fold(fold, trajectory)``: predictions for a held-out trajectory of ``fold``.
IncrementsForFold = Callable[["Fold", Trajectory], Prediction | FloatArray]


@dataclass(frozen=True)
class CalibrationResult:
    """A fitted fusion set-up and how it scored (RMSE in metres).

    ``method`` is ``"algorithm1"`` (alpha, beta fitted) or ``"adaptive"`` (the noise scales in
    ``options`` fitted; ``alpha`` is then unused and ``beta`` only if not ``beta_from_variance``).
    ``propagation_only_val_rmse`` is the same objective at alpha = 1, on the same folds.
    """

    method: str
    alpha: float
    beta: float
    options: FusionOptions
    fold_scores: tuple[float, ...]
    mean_val_rmse: float
    propagation_only_val_rmse: float
    n_evals: int
    seconds: float
    seed: int
    folds: tuple[Fold, ...]

    @property
    def params(self) -> FusionParams:
        """The fitted weights as engine parameters."""
        return FusionParams(self.alpha, self.beta)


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


# --------------------------------------------------------------------------------------------
# File
# --------------------------------------------------------------------------------------------
_FILE_KEYS = (
    "format",
    "version",
    "method",
    "alpha",
    "beta",
    "options",
    "fold_scores_m",
    "mean_val_rmse_m",
    "propagation_only_val_rmse_m",
    "n_evals",
    "seconds",
    "seed",
    "folds",
)


def calibration_to_dict(result: CalibrationResult) -> dict[str, Any]:
    """JSON-serialisable form (versioned)."""
    return {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "method": result.method,
        "alpha": result.alpha,
        "beta": result.beta,
        "options": dataclasses.asdict(result.options),
        "fold_scores_m": list(result.fold_scores),
        "mean_val_rmse_m": result.mean_val_rmse,
        "propagation_only_val_rmse_m": result.propagation_only_val_rmse,
        "n_evals": result.n_evals,
        "seconds": result.seconds,
        "seed": result.seed,
        "folds": [{"fit": list(f.fit), "validation": list(f.validation)} for f in result.folds],
    }


def save_calibration(result: CalibrationResult, path: str | Path) -> None:
    """Write the result as a small JSON file (for ``companion calibrate --out FILE``)."""
    Path(path).write_text(json.dumps(calibration_to_dict(result), indent=2, sort_keys=True) + "\n")


def _need(d: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise ConfigError(f"{where}: missing key {key!r}")
    value = d[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ConfigError(f"{where}: key {key!r} has the wrong type ({type(value).__name__})")
    return value


def calibration_from_dict(d: dict[str, Any], where: str = "calibration") -> CalibrationResult:
    """Inverse of :func:`calibration_to_dict`; raises ConfigError naming the bad key."""
    if d.get("format") != CALIBRATION_FORMAT:
        raise ConfigError(f"{where}: not a {CALIBRATION_FORMAT} file")
    version = _need(d, "version", int, where)
    if version > CALIBRATION_VERSION:
        raise ConfigError(
            f"{where}: calibration version {version} is newer than {CALIBRATION_VERSION}"
        )
    known = set(_FILE_KEYS)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}")
    raw_opts = _need(d, "options", dict, where)
    option_fields = {f.name for f in dataclasses.fields(FusionOptions)}
    bad = sorted(set(raw_opts) - option_fields)
    if bad:
        raise ConfigError(f"{where}: unknown key(s) in options: {bad}")
    try:
        options = FusionOptions(**raw_opts)
        folds = tuple(
            Fold(i, tuple(f["fit"]), tuple(f["validation"]))
            for i, f in enumerate(_need(d, "folds", list, where))
        )
    except (TypeError, KeyError) as e:
        raise ConfigError(f"{where}: malformed options or folds ({e})") from e
    num = (int, float)
    return CalibrationResult(
        method=str(_need(d, "method", str, where)),
        alpha=float(_need(d, "alpha", num, where)),
        beta=float(_need(d, "beta", num, where)),
        options=options,
        fold_scores=tuple(float(v) for v in _need(d, "fold_scores_m", list, where)),
        mean_val_rmse=float(_need(d, "mean_val_rmse_m", num, where)),
        propagation_only_val_rmse=float(_need(d, "propagation_only_val_rmse_m", num, where)),
        n_evals=int(_need(d, "n_evals", int, where)),
        seconds=float(_need(d, "seconds", num, where)),
        seed=int(_need(d, "seed", int, where)),
        folds=folds,
    )


def load_calibration(path: str | Path) -> CalibrationResult:
    """Read a file written by :func:`save_calibration`; raises ConfigError if it is not one."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read calibration ({e})") from e
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: calibration file must hold a JSON object")
    return calibration_from_dict(d, str(path))
