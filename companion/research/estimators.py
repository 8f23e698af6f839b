"""Every estimator beside the bound, on the test cells: accuracy and honesty of the covariance.

Rows: what existing bridges do (forward each USBL fix, :mod:`companion.fusion.raw_fixes`); dead
reckoning with each of our fusion variants; the EKF with fixes applied on arrival and at their
time of validity; the GTSAM fixed-lag smoother (the optimisation row); and the post-mission
batch smoother, the bound (it sees the fixes after each state too). For each: the pooled RMSE
per cell, the ratio to the bound's RMSE, and the consistency of what it would report
(:class:`calib.metrics.Consistency`: mean NEES and its band, shares beyond 1/2/3 sigma).

Nothing here sees a test trajectory before scoring. The smoothers take the EKF's noise tuned on
the training folds (the same four tuned quantities: position random walk, calibration drift,
USBL and sonar variance scales): one noise model for the three classical estimators, and no
second tuning. Each online estimator's reported covariance is scaled so that its mean NEES on
training trajectories is 2 (an honest 2-D covariance): the fusion estimator's on the held-out
trajectories of its calibration folds (:func:`companion.research.pipeline.fit_output_scale`),
the tuned EKF's by its tuning (``output_cov_scale``), the others' on the training
trajectories. Raw USBL forwarding reports the fixes' own variance, unscaled: what such a bridge
sends. The bound is not scaled either (it is offline).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.blend import FusionOptions, FusionParams
from calib.calibration import CalibrationResult
from calib.metrics import consistency_pooled
from companion.fusion.drive import run_online
from companion.fusion.ekf import EkfInputs, EkfParams, run_ekf, run_ekf_batch
from companion.fusion.fixed_lag import smoother_params_from_ekf
from companion.fusion.fusion_estimator import replay_trajectory
from companion.fusion.gtsam_batch import smooth_batch
from companion.fusion.gtsam_smoother import SmootherParams, run_fixed_lag
from companion.fusion.raw_fixes import forward_usbl
from companion.fusion.select import EstimatorSpec, make_factory
from companion.research.executor import Executor, LocalExecutor
from companion.research.pipeline import fit_output_scale, fusion_setup, held_out_runs, score
from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, PropagationModel
from models.trajectory import Trajectory

#: Name of the bound row.
BOUND = "smoother"
#: The RTS smoother over the tuned EKF (offline, :mod:`companion.fusion.rts`): how tight the
#: bound is against a smoother whose noise was tuned on the same training dives.
RTS = "rts_smoother"

#: One estimator over one trajectory: positions (N, 2) and covariances (N, 2, 2).
Runner = Callable[[Trajectory], tuple[FloatArray, FloatArray]]


@dataclass(frozen=True)
class Estimator:
    """A row: ``name``, whether it runs online (what a bridge could send), how it is run,
    and the factor its covariance was scaled by (``None``: reported as it comes). ``spec``:
    for the rows ``companion run`` can run, the :class:`~companion.fusion.select.EstimatorSpec`
    that runs them online (the service row is built from it)."""

    name: str
    online: bool
    run: Runner
    output_scale: float | None = None
    spec: EstimatorSpec | None = None


#: The name of the service-path row (:func:`service_estimator`).
SERVICE = "service"


def diagonal(variance_ne_m2: FloatArray) -> FloatArray:
    """Covariances (N, 2, 2) from per-axis variances (N, 2)."""
    v = np.asarray(variance_ne_m2, dtype=np.float64)
    out = np.zeros((v.shape[0], 2, 2))
    out[:, 0, 0] = v[:, 0]
    out[:, 1, 1] = v[:, 1]
    return out


def honest_scale(runs: Sequence[tuple[Trajectory, FloatArray, FloatArray]]) -> float:
    """Covariance factor that makes the mean NEES of ``(trajectory, positions, covariances)``
    equal 2 (1.0 when nothing can be scored)."""
    try:
        c = consistency_pooled((pos, cov, t.truth_ne) for t, pos, cov in runs)
    except EstimatorError:
        return 1.0
    return c.mean_nees / 2.0 if math.isfinite(c.mean_nees) and c.mean_nees > 0 else 1.0


def _scaled(runner: Runner, factor: float) -> Runner:
    def run(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        pos, cov = runner(traj)
        return pos, cov * factor

    return run


def fusion_estimator(
    name: str,
    calibration: CalibrationResult,
    predict: Callable[[Trajectory], Prediction],
    training: Sequence[Trajectory],
    *,
    latency_compensation: bool = False,
    model: PropagationModel | None = None,
) -> Estimator:
    """The online fusion estimator with ``calibration``'s weights over ``predict``'s increments,
    its reported variance scaled on the calibration's held-out folds. ``model``: the model
    ``predict`` runs (for the row's online spec)."""
    params, opts = fusion_setup(calibration, latency_compensation=latency_compensation)
    runs = held_out_runs(calibration, training, [predict(t) for t in training])
    opts = fit_output_scale(runs, params, opts)

    def run(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        fr = replay_trajectory(traj, predict(traj), params, opts)
        return fr.positions_ne_m, diagonal(fr.variance_ne_m2)

    spec = None if model is None else EstimatorSpec("fusion", model, params, opts)
    return Estimator(name, True, run, opts.output_var_scale, spec)


def service_estimator(twin: Estimator) -> Estimator:
    """The service path of ``twin``'s estimator: the object ``companion run`` holds
    (:func:`companion.fusion.select.make_factory` of its spec), driven row by row through the
    online protocol (:func:`companion.fusion.drive.run_online`) with the same parameters and
    output scale. It must score what its twin scores (the batch and whole-run code paths are
    the same estimator); the report shows both. Raises EstimatorError without a spec."""
    if twin.spec is None:
        raise EstimatorError(f"{twin.name}: no online spec to run as the service does")
    make = make_factory(twin.spec)

    def run(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        r = run_online(traj, make)
        return r.positions_ne_m, r.covariance_ne_m2

    return Estimator(SERVICE, True, run, twin.output_scale, twin.spec)


def trained_scale(name: str, runner: Runner, training: Sequence[Trajectory]) -> Estimator:
    """An online estimator whose covariance is scaled to mean NEES 2 on ``training``."""
    factor = honest_scale([(t, *runner(t)) for t in training])
    return Estimator(name, True, _scaled(runner, factor), factor)


def classical_estimators(
    ekf: EkfParams,
    predict: Callable[[Trajectory], Prediction],
    training: Sequence[Trajectory],
    smoother_base: SmootherParams | None = None,
    bound_params: SmootherParams | None = None,
    model: PropagationModel | None = None,
) -> list[Estimator]:
    """Raw USBL forwarding, the EKF on arrival and at validity time, the GTSAM fixed-lag
    smoother, the RTS smoother over the tuned EKF (offline) and the batch smoother (the
    bound). ``predict``: the smoothers' propagation
    model (dead reckoning, as the EKF's). The smoothers take the EKF's noise
    (:func:`smoother_params_from_ekf`), the bound ``bound_params`` instead when given
    (parameters fitted for the batch objective on training trajectories)."""
    sp = smoother_params_from_ekf(ekf, smoother_base)
    bp = bound_params if bound_params is not None else sp

    def raw(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        r = forward_usbl(traj, default_var_m2=ekf.default_fix_var_m2)
        return r.positions_ne_m, diagonal(r.variance_ne_m2)

    def ekf_run(params: EkfParams) -> Runner:
        def run(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
            r = run_ekf(traj, params)
            return r.positions_ne_m, r.covariance_ne_m2

        return run

    def fixed_lag(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        r = run_fixed_lag(traj, sp, predict(traj))
        return r.positions_ne_m, r.covariance_ne_m2

    def batch(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        r = smooth_batch(traj, bp, predict(traj))
        return r.positions_ne_m, r.covariance_ne_m2

    def rts(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
        from companion.fusion.rts import run_rts

        r = run_rts(traj, ekf)
        return r.positions_ne_m, r.covariance_ne_m2

    on_arrival = dataclasses.replace(ekf, latency_compensation=False, output_cov_scale=1.0)
    fl = trained_scale("gtsam_fixed_lag", fixed_lag, training)
    ekf_spec = fl_spec = None
    if model is not None:
        ekf_spec = EstimatorSpec("ekf", model, FusionParams(), FusionOptions(), ekf=ekf)
        assert fl.output_scale is not None
        sp_scaled = dataclasses.replace(sp, output_cov_scale=fl.output_scale)
        fl_spec = EstimatorSpec(
            "fixed_lag", model, FusionParams(), FusionOptions(), smoother=sp_scaled
        )
    return [
        Estimator("raw_usbl", True, raw),
        trained_scale("ekf_on_arrival", ekf_run(on_arrival), training),
        Estimator("ekf", True, ekf_run(ekf), ekf.output_cov_scale, ekf_spec),
        dataclasses.replace(fl, spec=fl_spec),
        Estimator(RTS, False, rts),
        Estimator(BOUND, False, batch),
    ]


#: Candidate weights of a model's predictive variance in the hybrid EKF's process noise
#: (``EkfParams.model_q_scale``), chosen on held-out training trajectories.
MODEL_Q_GRID: tuple[float, ...] = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)

#: One run of an estimator over a trajectory with the increments it propagates with.
PredRunner = Callable[[Trajectory, Prediction], tuple[FloatArray, FloatArray]]


def fit_model_q(
    ekf: EkfParams,
    held_out: Sequence[tuple[Trajectory, Prediction]],
    grid: Sequence[float] = MODEL_Q_GRID,
) -> tuple[float, dict[float, float]]:
    """The weight of the model's predictive variance in the hybrid EKF's Q (the learned
    process noise) with the lowest pooled RMSE on ``held_out`` (trajectories the model did
    not train on, each with its fold model's prediction); 0 (constant Q) is a candidate too,
    so the learned Q is used only where the held-out folds show it helps. Returns the weight
    and the RMSE of every candidate. All candidates run as one vectorised batch."""
    cands = (0.0, *grid)
    sets = [dataclasses.replace(ekf, model_q_scale=q, output_cov_scale=1.0) for q in cands]
    sse = np.zeros(len(cands))
    n = 0
    for t, pred in held_out:
        inp = EkfInputs(
            t,
            latency_compensation=ekf.latency_compensation,
            history_s=ekf.history_s,
            prediction=pred,
        )
        pos = run_ekf_batch(inp, sets).positions_ne_m
        ok = np.all(np.isfinite(t.truth_ne), axis=1)
        err = pos[:, ok] - t.truth_ne[None, ok]
        with np.errstate(invalid="ignore", over="ignore"):
            part = np.sum(err**2, axis=(1, 2))
        sse += np.where(np.isfinite(part), part, np.inf)
        n += int(ok.sum())
    rmse = np.sqrt(sse / max(n, 1))
    scores = {float(q): float(r) for q, r in zip(cands, rmse, strict=True)}
    best = float(cands[int(np.argmin(rmse))])
    return best, scores


def hybrid_estimators(
    label: str,
    model: PropagationModel,
    ekf: EkfParams,
    predict: Callable[[Trajectory], Prediction],
    held_out: Sequence[tuple[Trajectory, Prediction]],
    smoother_base: SmootherParams | None = None,
    *,
    learned_q: bool = True,
) -> list[Estimator]:
    """The EKF and the GTSAM fixed-lag smoother propagating with ``model``'s increments (the
    hybrid estimators: the learned correction under the filters' own scale, heading-bias and
    misalignment states), with the dead-reckoning EKF's tuned noise (no second tuning).

    Rows: ``ekf+LABEL`` (constant Q), ``ekf+LABEL+learned_q`` (when ``learned_q`` and the
    model gives a predictive variance: its weight in Q by :func:`fit_model_q`), and
    ``gtsam_fixed_lag+LABEL`` (the smoother takes the model's variance as its motion noise).
    Each covariance is scaled to mean NEES 2 on ``held_out`` (trajectories the model did not
    train on, each with its fold model's prediction); the weight too is chosen there."""
    base = dataclasses.replace(ekf, model_q_scale=0.0, output_cov_scale=1.0)

    def ekf_with(params: EkfParams) -> PredRunner:
        def run(traj: Trajectory, pred: Prediction) -> tuple[FloatArray, FloatArray]:
            inp = EkfInputs(
                traj,
                latency_compensation=params.latency_compensation,
                history_s=params.history_s,
                prediction=pred,
            )
            r = run_ekf(inp, params)
            return r.positions_ne_m, r.covariance_ne_m2

        return run

    sp = smoother_params_from_ekf(ekf, smoother_base)

    def fixed_lag(traj: Trajectory, pred: Prediction) -> tuple[FloatArray, FloatArray]:
        r = run_fixed_lag(traj, sp, pred)
        return r.positions_ne_m, r.covariance_ne_m2

    def row(name: str, runner: PredRunner, spec_of: Callable[[float], EstimatorSpec]) -> Estimator:
        factor = honest_scale([(t, *runner(t, p)) for t, p in held_out])

        def run(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
            pos, cov = runner(traj, predict(traj))
            return pos, cov * factor

        return Estimator(name, True, run, factor, spec_of(factor))

    def ekf_spec(params: EkfParams) -> Callable[[float], EstimatorSpec]:
        return lambda f: EstimatorSpec(
            "ekf", model, FusionParams(), FusionOptions(),
            ekf=dataclasses.replace(params, output_cov_scale=f),
        )  # fmt: skip

    out = [row(f"ekf+{label}", ekf_with(base), ekf_spec(base))]
    has_var = any(
        p.variance_m2 is not None and bool(np.any(np.isfinite(p.variance_m2))) for _, p in held_out
    )
    if learned_q and has_var:
        q, _ = fit_model_q(base, held_out)
        lq = dataclasses.replace(base, model_q_scale=q)
        out.append(row(f"ekf+{label}+learned_q", ekf_with(lq), ekf_spec(lq)))
    out.append(
        row(
            f"gtsam_fixed_lag+{label}",
            fixed_lag,
            lambda f: EstimatorSpec(
                "fixed_lag",
                model,
                FusionParams(),
                FusionOptions(),
                smoother=dataclasses.replace(sp, output_cov_scale=f),
            ),
        )
    )
    return out


#: The mean NEES (2-D, honest: 2) an estimator must show to be called the best: within a factor
#: of 3 of honest either way. A lower RMSE with a covariance off by more than that is not an
#: estimate a vehicle's EKF can weigh.
SANE_NEES: tuple[float, float] = (2.0 / 3.0, 6.0)


def sane_consistency(consistency: Mapping[str, Any]) -> bool:
    """Whether a cell's consistency dict has a finite mean NEES inside :data:`SANE_NEES`."""
    v = consistency.get("mean_nees")
    return isinstance(v, int | float) and SANE_NEES[0] <= float(v) <= SANE_NEES[1]


def _run_one(
    shared: tuple[tuple[Runner, ...], tuple[Trajectory, ...]], job: tuple[int, int]
) -> tuple[FloatArray, FloatArray]:
    runners, trajs = shared
    return runners[job[0]](trajs[job[1]])


def compare(
    estimators: Sequence[Estimator],
    cells: Mapping[str, Sequence[Trajectory]],
    *,
    on_run: Callable[[], None] | None = None,
    executor: Executor | None = None,
) -> tuple[dict[str, Any], dict[tuple[str, str], tuple[FloatArray, FloatArray]]]:
    """Score every estimator in every cell (each trajectory run once per estimator, as one
    job of ``executor``: default inline).

    Returns the table ``{"rows": {name: {cell: {rmse_m, r2, rows, bound_ratio,
    consistency}}}, "online": [...], "output_scales": {...}, "best_online": name,
    "best_cell": cell}`` and every run by ``(estimator, trajectory)``. ``bound_ratio`` is the
    row's RMSE over :data:`BOUND`'s in that cell (absent without a bound row). The best online
    estimator is the one with the lowest RMSE in the cell ``"all"`` (else the first cell) among
    those whose mean NEES there is sane (:func:`sane_consistency`; ``best_rule``
    ``"rmse_with_sane_nees"``); when none is, the lowest RMSE alone (``"rmse_only"``).
    ``best_by_rmse`` is the lowest RMSE whatever its consistency.
    """
    trajs: dict[str, Trajectory] = {t.name: t for group in cells.values() for t in group}
    names = list(trajs)
    todo = [(i, j) for i in range(len(estimators)) for j in range(len(names))]
    ex = executor if executor is not None else LocalExecutor()
    done = ex.map(
        _run_one,
        todo,
        names=[f"{estimators[i].name} on {names[j]}" for i, j in todo],
        on_done=None if on_run is None else (lambda _k: on_run()),
        portable=False,
        shared=(tuple(e.run for e in estimators), tuple(trajs.values())),
    )
    runs: dict[tuple[str, str], tuple[FloatArray, FloatArray]] = {
        (estimators[i].name, names[j]): r for (i, j), r in zip(todo, done, strict=True)
    }
    rows: dict[str, dict[str, Any]] = {}
    for est in estimators:
        rows[est.name] = {}
        for cell, group in cells.items():
            pos = [runs[(est.name, t.name)] for t in group]
            s = score([(t, p) for t, (p, _) in zip(group, pos, strict=True)])
            s.pop("per_trajectory")
            c: dict[str, Any]
            try:
                c = consistency_pooled(
                    (p, cov, t.truth_ne) for t, (p, cov) in zip(group, pos, strict=True)
                ).as_dict()  # fmt: skip
            except EstimatorError as e:
                c = {"error": str(e)}
            rows[est.name][cell] = s | {"consistency": c}
    if BOUND in rows:
        for per in rows.values():
            for cell, s in per.items():
                s["bound_ratio"] = s["rmse_m"] / rows[BOUND][cell]["rmse_m"]
    online = [e.name for e in estimators if e.online]
    key = "all" if "all" in cells else next(iter(cells))
    # The service row is another code path of one of the others, not a contender of its own.
    contenders = [n for n in online if n != SERVICE]
    by_rmse = min(contenders, key=lambda n: rows[n][key]["rmse_m"]) if contenders else None
    sane = [n for n in contenders if sane_consistency(rows[n][key]["consistency"])]
    best = min(sane, key=lambda n: rows[n][key]["rmse_m"]) if sane else by_rmse
    table = {
        "rows": rows,
        "online": online,
        "output_scales": {e.name: e.output_scale for e in estimators},
        "best_online": best,
        "best_rule": "rmse_with_sane_nees" if sane else "rmse_only",
        "best_by_rmse": by_rmse,
        "best_cell": key,
        "sane_nees": list(SANE_NEES),
    }
    return table, runs
