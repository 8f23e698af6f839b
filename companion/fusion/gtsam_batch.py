"""Post-mission smoother: every state of a dive at once (GTSAM Levenberg-Marquardt, robust loss).

Same states and factors as the fixed-lag smoother (:mod:`companion.fusion.gtsam_smoother`:
positions ``x_i`` at every 20 Hz step, calibration ``c_k = s [cos b, sin b]`` per epoch, linear
motion factors ``x_i - x_{i-1} - D_i c_k ~ N(0, Q_i)``, calibration random walk, robust fix
factors at each fix's time of validity), but over the whole trajectory, so every state uses the
fixes before *and after* it: the best track of the dive and the accuracy bound of the online
estimators. The solve:

0. every factor but the fixes' is linear, so the states no fix is attached to are eliminated
   once, exactly (:class:`_Reduced`): the optimiser works on about an eighth of the states,
   with the same steps (the eliminated part is quadratic), and the whole track is recovered
   by back-substitution at the end;
1. Levenberg-Marquardt from dead reckoning (``c = [1, 0]``) with a Huber kernel (convex: the
   start does not matter), then with the configured kernel (``robust_kernel``, ``robust_k``)
   from there;
2. outlier rejection, repeated until nothing changes (at most ``max_rounds``): every fix whose
   whitened squared residual ``d2 = |x_j - z|^2 / r`` exceeds the 2-dof chi-square quantile of
   ``gate_probability`` is removed (counted ``<kind>_rejected``) and the problem re-solved;
3. per-epoch covariance: the 2x2 marginal of every ``x_i`` (:class:`gtsam.Marginals` of the
   whole problem linearised at the solution, at the final robust weights).

``d2`` uses the fix's variance only (not the residual's, which the smoothing shrinks), so the
test is conservative: it removes only fixes the smoothed track cannot explain.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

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
    rejection; wall time (s) and its split (``graph``, ``reduce``, ``solve``, ``expand``,
    ``marginals``, ``verdicts``)."""

    positions_ne_m: FloatArray
    covariance_ne_m2: FloatArray
    calibration: FloatArray
    fixes: tuple[BatchFix, ...]
    counts: dict[str, int]
    rounds: int
    seconds: float
    stage_seconds: dict[str, float] = field(default_factory=dict)


def _solve(graph: gtsam.NonlinearFactorGraph, init: gtsam.Values) -> gtsam.Values:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    p.setRelativeErrorTol(1e-9)
    p.setAbsoluteErrorTol(1e-12)
    return gtsam.LevenbergMarquardtOptimizer(graph, init, p).optimize()


def _chain(
    traj: Trajectory, prm: SmootherParams, pred: Prediction
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, np.ndarray]:
    """The linear part of the problem: priors, motion and drift factors, the dead-reckoning
    start (``c = [1, 0]``) and the calibration epoch of every state ``x_0 .. x_N``."""
    n = traj.n_steps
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
    return base, init, epoch


def _offered(traj: Trajectory, prm: SmootherParams) -> list[BatchFix]:
    """Every fix, attached to the state nearest its time of validity (or why not)."""
    t = np.concatenate([[0.0], traj.t_s])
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
    return offered


class _Reduced:
    """The dive's problem over the states a fix touches, every other state eliminated exactly.

    Every factor but the fixes' is linear, so the states no fix is attached to can be
    eliminated once (a partial Cholesky elimination of the linearised chain, in time order):
    what is left is a Gaussian factor over the kept states (:class:`gtsam.HessianFactor`,
    whose constant term keeps the error equal to the whole problem's) plus a Bayes net that
    gives the eliminated states from the kept ones. Levenberg-Marquardt then iterates over
    about an eighth of the states (the fixes' states, the last state of each calibration
    epoch, which bounds the fill-in to one ``c_k`` per factor, and every ``c_k``) with the
    same steps as over all of them (the eliminated part is quadratic, so each step's
    Schur complement is exact), and :meth:`expand` recovers the whole track by
    back-substitution.
    """

    def __init__(
        self,
        base: gtsam.NonlinearFactorGraph,
        init: gtsam.Values,
        epoch: np.ndarray,
        fix_x: set[int],
    ) -> None:
        n = epoch.size - 1
        last_of_epoch = np.flatnonzero(np.diff(epoch) != 0)  # x_i before the epoch changes
        kept = fix_x | set(last_of_epoch.tolist())
        self.linear = base.linearize(init)  # every factor linear: its Jacobian holds anywhere
        hessian = gtsam.GaussianFactorGraph()
        for i in range(self.linear.size()):
            hessian.push_back(gtsam.HessianFactor(self.linear.at(i)))
        order = gtsam.Ordering()
        for i in range(n + 1):
            if i not in kept:
                order.push_back(X(i))
        self.conditionals, rest = hessian.eliminatePartialSequential(order)
        self.graph = gtsam.NonlinearFactorGraph()
        for i in range(rest.size()):
            f = rest.at(i)
            lin = gtsam.Values()
            keys = f.keys()  # a GTSAM factor: its keys, not a mapping
            for key in keys:
                lin.insert(key, init.atPoint2(key))
            self.graph.add(gtsam.LinearContainerFactor(f, lin))
        self.init = gtsam.Values()
        for i in sorted(kept):
            self.init.insert(X(i), init.atPoint2(X(i)))
        n_epochs = int(epoch[-1]) + 1
        for k in range(n_epochs):
            self.init.insert(C(k), init.atPoint2(C(k)))
        self._start = init
        self._kept = sorted(kept)
        self._n = n
        self._n_epochs = n_epochs

    def expand(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        """Every state ``x_0 .. x_N`` (N + 1, 2) and calibration ``c_k`` (K, 2) given the kept
        states' solution ``values`` (theirs as solved, the others by back-substitution)."""
        given = gtsam.VectorValues()
        keys = [X(i) for i in self._kept] + [C(k) for k in range(self._n_epochs)]
        for key in keys:
            given.insert(key, values.atPoint2(key) - self._start.atPoint2(key))
        delta = self.conditionals.optimize(given)
        kept = set(self._kept)
        pos = np.empty((self._n + 1, 2))
        for i in range(self._n + 1):
            pos[i] = (
                values.atPoint2(X(i)) if i in kept else self._start.atPoint2(X(i)) + delta.at(X(i))
            )
        cal = np.array([values.atPoint2(C(k)) for k in range(self._n_epochs)])
        return pos, cal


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
    marks = [started]

    def mark() -> None:
        marks.append(time.perf_counter())

    base, init, epoch = _chain(traj, prm, pred)
    offered = _offered(traj, prm)
    active = [f.status == USED for f in offered]
    rejected_in = [0] * len(offered)
    mark()
    reduced = _Reduced(base, init, epoch, {f.valid_step for f in offered if f.status == USED})
    mark()

    def fixes_with(kernel: str) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for f, on in zip(offered, active, strict=True):
            if on:
                noise = robust(
                    gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(f.var_m2)), kernel, prm.robust_k
                )
                g.add(
                    gtsam.PriorFactorPoint2(X(f.valid_step), np.array([f.north_m, f.east_m]), noise)
                )
        return g

    def graph_with(kernel: str) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.push_back(reduced.graph)
        g.push_back(fixes_with(kernel))
        return g

    def d2_of(values: gtsam.Values, f: BatchFix) -> float:
        xj = np.asarray(values.atPoint2(X(f.valid_step)))
        return float(np.sum((xj - np.array([f.north_m, f.east_m])) ** 2) / f.var_m2)

    values = _solve(graph_with("huber" if prm.robust_kernel != "none" else "none"), reduced.init)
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
    mark()

    states, calib = reduced.expand(values)
    pos = states[1:].copy()
    cal = np.array([calibration_of(calib[int(k)]) for k in epoch[1:]]).reshape(n, 2)
    mark()
    cov = np.full((n, 2, 2), np.nan)
    if covariance:
        # The whole problem linearised at the solution (the chain's Jacobians hold anywhere;
        # the fixes' carry their final robust weights), in the same factor order as a
        # nonlinear graph of the whole dive would give, so the same elimination.
        whole = gtsam.GaussianFactorGraph()
        whole.push_back(reduced.linear)
        whole.push_back(fixes_with(prm.robust_kernel).linearize(values))
        try:
            marg = gtsam.Marginals(whole, values)
            for i in range(1, n + 1):
                cov[i - 1] = marg.marginalCovariance(X(i))
        except RuntimeError as e:
            raise EstimatorError(f"smooth_batch: marginals failed ({e})") from e
    mark()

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
    mark()
    stages = ("graph", "reduce", "solve", "expand", "marginals", "verdicts")
    split = {k: b - a for k, a, b in zip(stages, marks[:-1], marks[1:], strict=True)}
    return BatchRun(
        pos, cov, cal, tuple(verdicts), dict(counts), rounds, marks[-1] - started, split
    )


def whole_problem(
    traj: Trajectory,
    params: SmootherParams | None = None,
    prediction: Prediction | FloatArray | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The dive as one graph over every state (the chain and every attachable fix under the
    configured kernel) and its dead-reckoning start: the problem :func:`smooth_batch` reduces
    before solving it (the benchmark's floor is one optimisation of this graph; the tests
    compare the two solutions)."""
    prm = params if params is not None else SmootherParams()
    pred = as_prediction(
        prediction if prediction is not None else default_prediction(traj), traj.n_steps
    )
    graph, init, _ = _chain(traj, prm, pred)
    for f in _offered(traj, prm):
        if f.status == USED:
            noise = gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(f.var_m2))
            graph.add(
                gtsam.PriorFactorPoint2(
                    X(f.valid_step),
                    np.array([f.north_m, f.east_m]),
                    robust(noise, prm.robust_kernel, prm.robust_k),
                )
            )
    return graph, init


def batch_positions(traj: Trajectory, params: SmootherParams, pred: Prediction) -> FloatArray:
    """The batch smoother's track (the tuning runner for post-mission parameters:
    ``tune_fixed_lag(..., runner=batch_positions)``)."""
    return smooth_batch(traj, params, pred, covariance=False).positions_ne_m
