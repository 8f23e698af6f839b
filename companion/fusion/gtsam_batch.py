"""Post-mission smoother: every state of a dive at once (GTSAM Levenberg-Marquardt, robust loss).

Same states and factors as the fixed-lag smoother (:mod:`companion.fusion.gtsam_smoother`:
positions ``x_i`` at every 20 Hz step, calibration ``c_k = s [cos b, sin b]`` per epoch, linear
motion factors ``x_i - x_{i-1} - D_i c_k ~ N(0, Q_i)``, calibration random walk, robust fix
factors at each fix's time of validity), but over the whole trajectory, so every state uses the
fixes before *and after* it: the best track of the dive and the accuracy bound of the online
estimators. The solve:

1. Levenberg-Marquardt from dead reckoning (``c = [1, 0]``) with a Huber kernel (convex: the
   start does not matter), then with the configured kernel (``robust_kernel``, ``robust_k``)
   from there;
2. outlier rejection, repeated until nothing changes (at most ``max_rounds``): every fix whose
   whitened squared residual ``d2 = |x_j - z|^2 / r`` exceeds the 2-dof chi-square quantile of
   ``gate_probability`` is removed (counted ``<kind>_rejected``) and the problem re-solved;
3. per-epoch covariance: the 2x2 marginal of every ``x_i`` (:class:`gtsam.Marginals`, at the
   final robust weights).

``d2`` uses the fix's variance only (not the residual's, which the smoothing shrinks), so the
test is conservative: it removes only fixes the smoothed track cannot explain.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from drivers.errors import MissingExtraError

try:
    import gtsam
    from gtsam.symbol_shorthand import C, X
except ImportError as e:  # the service installs without the [smoother] extra
    raise MissingExtraError("the GTSAM post-mission smoother", "gtsam") from e

from calib.blend import FixKind, FixReason, chi2_quantile_2dof
from companion.fusion.delayed import nearest_step
from companion.fusion.gtsam_smoother import (
    DOWNWEIGHTED,
    SmootherParams,
    calibration_drift,
    calibration_of,
    calibration_prior,
    default_prediction,
    fix_events,
    fix_variance,
    increment_matrix,
    motion_covariance,
    motion_factor,
    robust,
)
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction, as_prediction
from models.trajectory import Trajectory

#: Count key suffixes of the batch smoother's fix verdicts.
USED = "used"
REJECTED = "rejected"


@dataclass(frozen=True)
class BatchFix:
    """One fix offered to the batch smoother and its verdict.

    ``arrival_step``: the step it arrived at; ``valid_step``: the state it was attached to
    (-1 if none); ``status``: ``used`` or ``rejected`` (outlier round ``round``) or a
    :class:`~calib.blend.FixReason` value (``invalid``, ``too_old``, ``future``); ``d2``: its
    whitened squared residual at the final solution (NaN if not attached).
    """

    kind: FixKind
    arrival_step: int
    valid_step: int
    north_m: float
    east_m: float
    var_m2: float
    status: str
    round: int
    d2: float


@dataclass(frozen=True)
class BatchRun:
    """The smoothed track (row i = after step i): positions (N, 2), covariances (N, 2, 2),
    calibration (N, 2) (DVL scale, heading offset rad); every fix's verdict; counts
    ``"<kind>_<status>"`` (plus ``<kind>_downweighted`` among the used ones); rounds of
    rejection; wall time (s)."""

    positions_ne_m: FloatArray
    covariance_ne_m2: FloatArray
    calibration: FloatArray
    fixes: tuple[BatchFix, ...]
    counts: dict[str, int]
    rounds: int
    seconds: float


def _solve(graph: gtsam.NonlinearFactorGraph, init: gtsam.Values) -> gtsam.Values:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    p.setRelativeErrorTol(1e-9)
    p.setAbsoluteErrorTol(1e-12)
    return gtsam.LevenbergMarquardtOptimizer(graph, init, p).optimize()


def smooth_batch(
    traj: Trajectory,
    params: SmootherParams | None = None,
    prediction: Prediction | FloatArray | None = None,
    *,
    max_rounds: int = 10,
    covariance: bool = True,
) -> BatchRun:
    """Smooth a whole trajectory (see the module docstring).

    ``prediction``: the propagation model's increments (default dead reckoning). Fixes are
    attached at arrival time minus ``*_latency_s``. ``covariance=False`` skips the marginals
    (NaN covariances; for tuning). Raises EstimatorError on a shape mismatch, ConfigError if
    ``max_rounds < 1``.
    """
    if max_rounds < 1:
        raise ConfigError(f"smooth_batch: max_rounds must be >= 1, got {max_rounds}")
    started = time.perf_counter()
    prm = params if params is not None else SmootherParams()
    n = traj.n_steps
    pred = as_prediction(prediction if prediction is not None else default_prediction(traj), n)
    var = pred.variance_m2
    t = np.concatenate([[0.0], traj.t_s])  # time of x_0 .. x_N

    base = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    p0 = np.asarray(traj.p0_ne, dtype=np.float64)
    base.add(
        gtsam.PriorFactorPoint2(
            X(0), p0, gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(prm.init_position_var_m2))
        )
    )
    base.add(calibration_prior(prm))
    c0 = np.array([1.0, 0.0])
    init.insert(X(0), p0)
    init.insert(C(0), c0)
    epoch = np.zeros(n + 1, dtype=np.int64)  # calibration epoch of each state
    k, t_epoch, x = 0, 0.0, p0
    for i in range(1, n + 1):
        dt = float(t[i] - t[i - 1])
        if t[i] - t_epoch >= prm.calib_period_s - 1e-9:
            base.add(calibration_drift(k, float(t[i] - t_epoch), prm))
            k += 1
            init.insert(C(k), c0)
            t_epoch = float(t[i])
        d = np.asarray(pred.increment_m[i - 1], dtype=np.float64)
        lost = not np.all(np.isfinite(d))
        cov = (
            prm.lost_process_var_m2ps * dt * np.eye(2)
            if lost
            else motion_covariance(None if var is None else var[i - 1], dt, prm)
        )
        x_new = x if lost else x + increment_matrix(d) @ c0
        base.add(motion_factor(i, k, d, cov, x, x_new, c0))
        init.insert(X(i), x_new)
        epoch[i] = k
        x = x_new

    # Fixes: attach each to the state nearest its time of validity.
    offered: list[BatchFix] = []
    times = t.tolist()
    half_first = 0.5 * float(t[1] - t[0])
    half_last = 0.5 * float(t[-1] - t[-2])
    for i_arr, evs in sorted(fix_events(traj).items()):
        for kind, ne, fvar, lat in evs:
            r, _ = fix_variance(kind, fvar, prm)
            tau = float(t[i_arr + 1]) - lat
            status, j = USED, -1
            found = nearest_step(times, tau, half_first, half_last)
            if isinstance(found, FixReason):
                status = found.value
            else:
                j = found
            offered.append(
                BatchFix(kind, i_arr, j, float(ne[0]), float(ne[1]), r, status, 0, math.nan)
            )
    active = [f.status == USED for f in offered]
    rejected_in = [0] * len(offered)

    def graph_with(kernel: str) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.push_back(base)
        for f, on in zip(offered, active, strict=True):
            if on:
                noise = robust(
                    gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(f.var_m2)), kernel, prm.robust_k
                )
                g.add(
                    gtsam.PriorFactorPoint2(X(f.valid_step), np.array([f.north_m, f.east_m]), noise)
                )
        return g

    def d2_of(values: gtsam.Values, f: BatchFix) -> float:
        xj = np.asarray(values.atPoint2(X(f.valid_step)))
        return float(np.sum((xj - np.array([f.north_m, f.east_m])) ** 2) / f.var_m2)

    values = _solve(graph_with("huber" if prm.robust_kernel != "none" else "none"), init)
    d2_max = chi2_quantile_2dof(prm.gate_probability)
    rounds = 0
    for rnd in range(1, max_rounds + 1):
        rounds = rnd
        values = _solve(graph_with(prm.robust_kernel), values)
        out = [
            idx for idx, f in enumerate(offered) if active[idx] and not d2_of(values, f) <= d2_max
        ]
        if not out:
            break
        for idx in out:
            active[idx] = False
            rejected_in[idx] = rnd
    else:
        values = _solve(graph_with(prm.robust_kernel), values)

    marg = None
    if covariance:
        try:
            marg = gtsam.Marginals(graph_with(prm.robust_kernel), values)
        except RuntimeError as e:
            raise EstimatorError(f"smooth_batch: marginals failed ({e})") from e
    pos = np.empty((n, 2))
    cov = np.full((n, 2, 2), np.nan)
    cal = np.empty((n, 2))
    for i in range(1, n + 1):
        pos[i - 1] = values.atPoint2(X(i))
        if marg is not None:
            cov[i - 1] = marg.marginalCovariance(X(i))
        cal[i - 1] = calibration_of(np.asarray(values.atPoint2(C(int(epoch[i])))))

    counts: Counter[str] = Counter()
    verdicts = []
    for idx, f in enumerate(offered):
        status = f.status
        d2 = math.nan
        if f.valid_step >= 0:
            d2 = d2_of(values, f)
            status = USED if active[idx] else REJECTED
            if active[idx] and prm.robust_kernel != "none" and math.sqrt(d2) > prm.robust_k:
                counts[f"{f.kind.value}_{DOWNWEIGHTED}"] += 1
        counts[f"{f.kind.value}_{status}"] += 1
        verdicts.append(
            BatchFix(
                f.kind,
                f.arrival_step,
                f.valid_step,
                f.north_m,
                f.east_m,
                f.var_m2,
                status,
                rejected_in[idx],
                d2,
            )
        )
    return BatchRun(
        pos, cov, cal, tuple(verdicts), dict(counts), rounds, time.perf_counter() - started
    )


def batch_positions(traj: Trajectory, params: SmootherParams, pred: Prediction) -> FloatArray:
    """The batch smoother's track (the tuning runner for post-mission parameters:
    ``tune_fixed_lag(..., runner=batch_positions)``)."""
    return smooth_batch(traj, params, pred, covariance=False).positions_ne_m
