"""Run the paper's evaluation end to end on a data set and write its report (Tables 3-7).

``companion evaluate --data DIR --report DIR`` reads the data set's manifest (``companion
simulate --preset paper``), trains every model on training trajectories only, selects every
weight by K-fold cross-validation over training trajectories, scores on the test trajectories
and writes ``REPORT/report.md``, ``REPORT/report.json`` (every number) and PNG figures.

Protocol (docs/evaluation.md has the reasons):

* split: the manifest's trajectory-level train/test split; test trajectories are loaded for
  scoring only. An :class:`companion.research.pipeline.Audit` records what every step received and
  the run stops if a test name reached a training, calibration or tuning step;
* folds: ``kfold_trajectories(training names, K, seed)``; fold 0 is the early-stopping fold
  of DNN/LSTM; alpha/beta (and our adaptive weight's scales) by differential evolution on the
  mean validation RMSE over the K folds; the EKF's noise by the same K folds;
* ``--protocol holdout`` (default): each learned model is fitted on folds 1..K-1 (DNN/LSTM
  early-stop on fold 0) and its fusion weights are fitted by K-fold CV over fold 0's
  trajectories, which it never saw; dead reckoning and the EKF, which learn nothing from the
  rows, use every training trajectory. ``--protocol kfold``: one model per fold as well, every
  training trajectory scored by a model that did not see it (K times the training cost).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from calib.blend import FixKind, FusionOptions, FusionParams
from calib.calibration import CalibrationResult, calibration_to_dict
from companion.fusion.engine import FusionEngine
from companion.research.executor import Executor, LocalExecutor, make_executor
from companion.research.pipeline import (
    Audit,
    DatasetEntry,
    calibrate,
    calibration_trajectories,
    default_training_entries,
    fuse,
    fusion_setup,
    increment_rmse,
    load_tables,
    read_dataset,
    score,
    select,
    train_final,
    train_fold_models,
    warm_tables,
)
from companion.research.settings import EvalConfig, TrainSettings
from drivers.errors import ConfigError, EstimatorError, require_extra
from models.base import FloatArray, Prediction, PropagationModel, feature_names
from models.dead_reckoning import DeadReckoning, DeadReckoningSettings
from models.trajectory import Trajectory

REPORT_FORMAT = "companion-evaluation"
REPORT_VERSION = 1

#: The paper's numbers (docs/method.md), RMSE m / R^2 per scenario, times in ms.
PAPER: dict[str, Any] = {
    "table3": {
        "dnn": {"s1": (8.24, 0.859), "s2": (7.20, 0.983)},
        "lstm": {"s1": (3.80, 0.962), "s2": (4.99, 0.992)},
        "bsmslnn": {"s1": (3.18, 0.990), "s2": (1.94, 0.998)},
    },
    "table4": {
        "ekf": {"s1": (4.73, 0.969), "s2": (7.37, 0.976)},
        "svin2": {"s1": (4.05, 0.970), "s2": (6.23, 0.981)},
        "dnn": {"s1": (3.49, 0.979), "s2": (5.09, 0.986)},
        "lstm": {"s1": (1.90, 0.995), "s2": (1.46, 0.999)},
        "bsmslnn": {"s1": (1.71, 0.996), "s2": (1.16, 0.999)},
    },
    "table5_mean_ms": {"dnn": 1.12, "lstm": 1.89, "bsmslnn": 2.32},
    "table5_budget_ms": 50.0,
    "table6_rmse_m": (14.9, 10.2, 6.08, 8.15),
    "table7_rmse_m": (2.35, 2.45, 3.19, 1.71),
}

#: Model labels of the run: label -> (kind, depth-aware, training set, form).
MODEL_LABELS: dict[str, tuple[str, bool, str, str]] = {
    "dead_reckoning": ("dead_reckoning", False, "comparison", "paper"),
    "dnn": ("dnn", False, "comparison", "paper"),
    "lstm": ("lstm", False, "comparison", "paper"),
    "bsmslnn": ("bsmslnn", False, "comparison", "paper"),
    "dnn_residual": ("dnn", False, "comparison", "residual"),
    "lstm_residual": ("lstm", False, "comparison", "residual"),
    "bsmslnn_residual": ("bsmslnn", False, "comparison", "residual"),
    "bsmslnn_depth": ("bsmslnn", True, "multi_depth", "paper"),
    "bsmslnn_multi": ("bsmslnn", False, "multi_depth", "paper"),
    "bsmslnn_residual_depth": ("bsmslnn", True, "multi_depth", "residual"),
}
COMPARED: tuple[str, ...] = (
    "dead_reckoning",
    "dnn",
    "lstm",
    "bsmslnn",
    "dnn_residual",
    "lstm_residual",
    "bsmslnn_residual",
)
#: The faithful models (the paper's rows) and their physics-informed residual forms.
FAITHFUL: tuple[str, ...] = ("dnn", "lstm", "bsmslnn")
RESIDUAL: tuple[str, ...] = ("dnn_residual", "lstm_residual", "bsmslnn_residual")
#: Seconds of pure propagation (alpha = 1) after which the drift table reads the error.
DRIFT_HORIZONS_S: tuple[float, ...] = (60.0, 120.0, 300.0)
#: Our fusion variants beside the faithful one: (name, calibration method, latency comp.).
VARIANTS: tuple[tuple[str, str, bool], ...] = (
    ("algorithm1", "algorithm1", False),
    ("algorithm1+latency", "algorithm1", True),
    ("adaptive", "adaptive", False),
    ("adaptive+gating", "adaptive_gated", False),
    ("adaptive+gating+latency", "adaptive_gated", True),
)


# --------------------------------------------------------------------------------------------
# Training jobs (run in worker processes when workers > 1)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Job:
    label: str
    task: str  # "final" | "fold" | "ekf"
    kind: str
    entries: tuple[DatasetEntry, ...]
    depth_aware: bool
    settings: TrainSettings
    out_dir: str
    ekf_maxiter: int
    ekf_popsize: int
    progress: bool
    protocol: str = "holdout"
    fold: int = -1
    form: str = "paper"


def _run_job(job: _Job) -> dict[str, Any]:
    """Train (or tune) one thing on the given training entries; models go to ``out_dir``."""
    trajs = load_tables(job.entries, depth_aware=job.depth_aware)
    audit = Audit()
    t0 = time.perf_counter()
    out: dict[str, Any] = {"label": job.label, "task": job.task}
    if job.task == "final":
        tm = train_final(
            job.kind,
            trajs,
            job.settings,
            protocol=job.protocol,
            depth_aware=job.depth_aware,
            progress=job.progress,
            audit=audit,
            label=job.label,
            form=job.form,
        )
        path = Path(job.out_dir) / f"{job.label}.npz"
        tm.model.save(path)
        out["path"] = str(path)
        out["info"] = tm.info | {
            "fit": list(tm.fit_names),
            "early_stopping": list(tm.early_stopping_names),
        }
    elif job.task == "fold":
        models = train_fold_models(
            job.kind,
            trajs,
            job.settings,
            depth_aware=job.depth_aware,
            progress=job.progress,
            audit=audit,
            label=job.label,
            only=[job.fold],
            form=job.form,
        )
        path = Path(job.out_dir) / f"{job.label}.fold{job.fold}.npz"
        models[job.fold].save(path)
        out["path"] = str(path)
    elif job.task == "ekf":
        from companion.fusion.ekf import tune_ekf

        audit.record("tune:ekf", trajs)
        with threadpool_limits(1):
            res = tune_ekf(
                trajs,
                folds=job.settings.folds,
                seed=job.settings.seed,
                maxiter=job.ekf_maxiter,
                popsize=job.ekf_popsize,
            )
        out["params"] = dataclasses.asdict(res.params)
        out["info"] = {
            "fold_scores_m": list(res.fold_scores),
            "mean_val_rmse_m": res.mean_val_rmse,
            "n_evals": res.n_evals,
            "seconds": res.seconds,
            "maxiter": job.ekf_maxiter,
            "popsize": job.ekf_popsize,
        }
    else:  # pragma: no cover - internal
        raise ConfigError(f"unknown job task {job.task}")
    out["seconds"] = time.perf_counter() - t0
    out["audit"] = audit.stages
    return out


def _key(job: _Job) -> str:
    return f"{job.label}:{job.task}" + (f"{job.fold}" if job.task == "fold" else "")


def _run_jobs(
    jobs: Sequence[_Job], executor: Executor, on_done: Callable[[str], None]
) -> dict[str, dict[str, Any]]:
    keys = [_key(job) for job in jobs]
    out = executor.map(_run_job, jobs, names=keys, on_done=lambda i: on_done(keys[i]))
    return dict(zip(keys, out, strict=True))


# --------------------------------------------------------------------------------------------
# Timing (Table 5)
# --------------------------------------------------------------------------------------------
def _percentiles_ms(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e6
    return {
        "mean_ms": float(a.mean()),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def time_model(
    model: PropagationModel, traj: Trajectory, steps: int, params: FusionParams
) -> dict[str, Any]:
    """Per-step wall time of the model's online stepper and of the whole engine step.

    Stepper: one ``step(x_row, dt_s)`` per row. Engine: :class:`FusionEngine` ``step`` plus the
    ``fix`` calls of the fixes that arrived at that step (Algorithm 1 with ``params``). The
    first ``min(20, n // 4)`` steps warm up and are not counted.
    """
    n = min(steps, traj.n_steps)
    warm = min(20, n // 4)
    rows = [np.asarray(traj.x[i]) for i in range(n)]
    clock = time.perf_counter_ns
    st = model.stepper()
    ns: list[int] = []
    for i, r in enumerate(rows):
        t0 = clock()
        st.step(r, float(traj.dt_s[i]))
        ns.append(clock() - t0)
    engine = FusionEngine(model.stepper(), params, FusionOptions(), traj.p0_ne)
    hu = np.all(np.isfinite(traj.usbl_ne), axis=1)
    hs = np.all(np.isfinite(traj.sonar_ne), axis=1)
    ens: list[int] = []
    for i, r in enumerate(rows):
        t0 = clock()
        engine.step(r, float(traj.dt_s[i]))
        if hu[i]:
            engine.fix(FixKind.USBL, traj.usbl_ne[i], float(traj.usbl_var_m2[i]))
        if hs[i]:
            engine.fix(FixKind.SONAR, traj.sonar_ne[i], float(traj.sonar_var_m2[i]))
        ens.append(clock() - t0)
    return {
        "steps": n - warm,
        "trajectory": traj.name,
        "stepper": _percentiles_ms(ns[warm:]),
        "engine": _percentiles_ms(ens[warm:]),
    }


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------
class _Progress:
    """One tqdm bar per stage (stderr), or nothing."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    def bar(self, total: int, desc: str) -> Any:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="step", disable=not self.enabled, leave=True)


def _machine() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str | None] = {}
    for pkg in ("numpy", "scipy", "torch"):
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:
            versions[pkg] = None
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "packages": versions,
    }


def _loadavg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def _by_scenario(entries: Sequence[DatasetEntry]) -> dict[str, list[DatasetEntry]]:
    out: dict[str, list[DatasetEntry]] = {}
    for e in sorted(entries, key=lambda e: e.session):
        out.setdefault(e.scenario, []).append(e)
    return dict(sorted(out.items()))


def _depth_key(scenario: str, depth_m: float) -> str:
    return f"{scenario}@{depth_m:.1f}"


def _comparison_cells(entries: Sequence[DatasetEntry]) -> dict[str, str]:
    """Scenario -> its model-comparison cell, named by the manifest's depths of the scenario's
    comparison trajectories (``s1@0.3``; a range ``s1@11.6-25.0`` when they differ)."""
    depths: dict[str, set[float]] = {}
    for e in entries:
        depths.setdefault(e.scenario, set()).add(round(e.depth_m, 1))
    out = {}
    for sc, ds in sorted(depths.items()):
        lo, hi = min(ds), max(ds)
        out[sc] = _depth_key(sc, lo) if lo == hi else f"{sc}@{lo:.1f}-{hi:.1f}"
    return out


def _cal_summary(c: CalibrationResult) -> dict[str, Any]:
    d = calibration_to_dict(c)
    d.pop("format")
    d.pop("version")
    return d


def _ekf_params(d: dict[str, Any]) -> Any:
    from companion.fusion.ekf import EkfParams

    return EkfParams(**d)


@dataclass
class _Run:
    """State shared by the stages of one evaluation."""

    cfg: EvalConfig
    work: Path
    prog: _Progress
    audit: Audit
    labels: list[str]
    sets: dict[str, tuple[DatasetEntry, ...]]
    models: dict[str, PropagationModel] = field(default_factory=dict)
    fold_models: dict[str, dict[int, PropagationModel]] = field(default_factory=dict)
    training_info: dict[str, dict[str, Any]] = field(default_factory=dict)
    ekf: dict[str, Any] = field(default_factory=dict)
    calibrations: dict[str, dict[str, CalibrationResult]] = field(default_factory=dict)
    tables: dict[str, list[Trajectory]] = field(default_factory=dict)
    #: Dead reckoning with the learned outage velocity model (:mod:`models.outage`), fitted
    #: on the comparison training set's DVL (:func:`_outage_stage`).
    outage_bridge: PropagationModel | None = None
    #: Every model's prediction of a trajectory, made once for all the stages that read it.
    predictions: dict[tuple[str, str, int], Prediction] = field(default_factory=dict)
    #: Where the stages' independent jobs run (:mod:`companion.research.executor`).
    executor: Executor = field(default_factory=LocalExecutor)

    def predict(
        self, label: str, traj: Trajectory, model: PropagationModel | None = None
    ) -> Prediction:
        """``label``'s model (or ``model``, stored under ``label``) over ``traj``, cached."""
        key = (label, traj.name, len(traj.feature_names))
        if key not in self.predictions:
            m = model if model is not None else self.models[label]
            self.predictions[key] = m.predict(traj.x, traj.dt_s)
        return self.predictions[key]

    def training_set(self, label: str) -> list[Trajectory]:
        _, depth_aware, which, _ = MODEL_LABELS[label]
        if which == "comparison":
            return self.tables["comparison"]
        return self.tables["multi_depth_aware" if depth_aware else "multi_depth"]


@dataclass(frozen=True)
class _Predictor:
    """``model``'s prediction of a trajectory, in the run's cache (:meth:`_Run.predict`'s)
    under ``label``. A plain object rather than a closure over the run, so that an estimator
    job carries the model and the cache, not the whole run, to another process."""

    label: str
    model: PropagationModel
    cache: dict[tuple[str, str, int], Prediction]

    def __call__(self, traj: Trajectory) -> Prediction:
        key = (self.label, traj.name, len(traj.feature_names))
        if key not in self.cache:
            self.cache[key] = self.model.predict(traj.x, traj.dt_s)
        return self.cache[key]


def _holdout_ok(n: int, k: int) -> bool:
    """Whether the holdout protocol works on ``n`` training trajectories with ``k`` folds: fold
    0 (``ceil(n / k)`` names, :func:`calib.folds.kfold_trajectories`) must hold at least 2
    out of fitting to cross-validate the fusion weights, and leave at least 1 to fit on."""
    held = -(-n // k)
    return 2 <= k <= n and held >= 2 and n - held >= 1


def _set_text(which: str, names: Sequence[str]) -> str:
    shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
    return f"the {which} training set has {len(names)} trajectories ({shown or 'none'})"


def adapt_to_data(
    cfg: EvalConfig, sets: dict[str, tuple[DatasetEntry, ...]]
) -> tuple[EvalConfig, str | None]:
    """K and the protocol that this data set's training sets allow, and a one-line note when
    they differ from ``cfg``'s.

    Every set needs ``2 <= K <= its trajectories``; the holdout protocol needs fold 0 to hold
    out at least 2 of them and leave 1 to fit (:func:`_holdout_ok`). With ``cfg.adapt_folds``
    (no ``--folds`` given) K is lowered to the largest value that works; with
    ``cfg.adapt_protocol`` (no ``--protocol`` given) the kfold protocol replaces a holdout that
    no K allows. Otherwise a ConfigError says what the data set has and which option fixes it.
    """
    names = {w: [e.session for e in es] for w, es in sets.items()}
    smallest = min(names, key=lambda w: len(names[w]))
    n_min = len(names[smallest])
    k, protocol = cfg.train.folds, cfg.protocol
    if n_min < 2:
        raise ConfigError(
            f"{_set_text(smallest, names[smallest])}; cross-validation needs at least 2: "
            "simulate more trajectories (companion simulate --preset paper, without --small)"
        )

    def works(kk: int, proto: str) -> bool:
        return kk <= n_min and (
            proto != "holdout" or all(_holdout_ok(len(v), kk) for v in names.values())
        )

    if not works(k, protocol) and cfg.adapt_folds:
        fits = [kk for kk in range(k, 1, -1) if works(kk, protocol)]
        if fits:
            k = fits[0]
        elif protocol == "holdout" and cfg.adapt_protocol:
            protocol, k = "kfold", min(k, n_min)
    elif not works(k, protocol) and protocol == "holdout" and cfg.adapt_protocol and k <= n_min:
        protocol = "kfold"
    if not works(k, protocol):
        if k > n_min and not (
            protocol == "holdout" and not any(works(kk, protocol) for kk in range(2, n_min + 1))
        ):
            raise ConfigError(
                f"{_set_text(smallest, names[smallest])}, fewer than --folds {k}: use "
                f"--folds {n_min} or fewer, or simulate more trajectories"
            )
        bad = next(w for w, v in names.items() if not _holdout_ok(len(v), k))
        raise ConfigError(
            f"{_set_text(bad, names[bad])}: with --folds {k} the holdout protocol holds "
            f"{-(-len(names[bad]) // k)} out of fitting and needs at least 2 (and 1 left to fit) "
            "to cross-validate fusion weights: use --protocol kfold, fewer --folds, or more "
            "training trajectories"
        )
    if (k, protocol) == (cfg.train.folds, cfg.protocol):
        return cfg, None
    changes = []
    if k != cfg.train.folds:
        changes.append(f"K = {k} folds instead of {cfg.train.folds}")
    if protocol != cfg.protocol:
        changes.append(f"the {protocol} protocol instead of {cfg.protocol}")
    note = (
        f"evaluate: {_set_text(smallest, names[smallest])}: using {' and '.join(changes)} "
        "(give --folds / --protocol to insist; more trajectories for the full protocol)"
    )
    adapted = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, folds=k), protocol=protocol
    )
    return adapted, note


def _training_stage(run: _Run) -> None:
    """Train every model (and the kfold protocol's fold models) and tune the EKF."""
    from models.registry import load_model

    cfg, s = run.cfg, run.cfg.train
    inner_progress = cfg.progress and run.executor.workers <= 1 and cfg.ray is None
    jobs: list[_Job] = []
    for label in run.labels:
        kind, depth_aware, which, form = MODEL_LABELS[label]
        if kind == "dead_reckoning":
            continue
        base = _Job(
            label=label,
            task="final",
            kind=kind,
            entries=run.sets[which],
            depth_aware=depth_aware,
            settings=s,
            out_dir=str(run.work),
            ekf_maxiter=0,
            ekf_popsize=0,
            progress=inner_progress,
            protocol=cfg.protocol,
            form=form,
        )
        jobs.append(base)
        if cfg.protocol == "kfold":
            # fold 0 of the models that select on held-out data is the final model
            first = 1 if kind in ("dnn", "lstm") or form == "residual" else 0
            for fold in range(first, s.folds):
                jobs.append(dataclasses.replace(base, task="fold", fold=fold, progress=False))
    jobs.append(
        _Job(
            label="ekf",
            task="ekf",
            kind="ekf",
            entries=run.sets["comparison"],
            depth_aware=False,
            settings=s,
            out_dir=str(run.work),
            ekf_maxiter=cfg.ekf_maxiter,
            ekf_popsize=cfg.ekf_popsize,
            progress=False,
        )
    )
    # Longest first, so the two workers finish together.
    order = {"lstm": 0, "dnn": 1, "ekf": 2, "bsmslnn_depth": 3, "bsmslnn_multi": 4}
    jobs.sort(key=lambda j: (order.get(j.label, 5), j.task, j.fold))
    bar = run.prog.bar(len(jobs), "training jobs")

    def done(key: str) -> None:
        bar.update(1)
        bar.set_postfix_str(f"done {key}")

    results = _run_jobs(jobs, run.executor, done)
    bar.close()
    for r in results.values():
        for stage, names in r["audit"].items():
            run.audit.record(stage, names)
    for label in run.labels:
        kind = MODEL_LABELS[label][0]
        if kind == "dead_reckoning":
            run.models[label] = DeadReckoning(feature_names(False))
            run.training_info[label] = {"kind": kind, "trained": False}
            continue
        r = results[f"{label}:final"]
        run.models[label] = load_model(r["path"])
        run.training_info[label] = r["info"] | {"job_seconds": r["seconds"]}
        if cfg.protocol == "kfold":
            per: dict[int, PropagationModel] = {}
            for fold in range(s.folds):
                if fold == 0 and (kind in ("dnn", "lstm") or MODEL_LABELS[label][3] == "residual"):
                    per[fold] = run.models[label]
                else:
                    per[fold] = load_model(results[f"{label}:fold{fold}"]["path"])
            run.fold_models[label] = per
    run.ekf = results["ekf:ekf"]


@dataclass(frozen=True)
class _CalInputs:
    """What the calibrations of one model read (shared by its methods' jobs)."""

    model: PropagationModel
    chosen: tuple[Trajectory, ...]
    folds: int
    seed: int
    fold_models: dict[int, PropagationModel] | None
    predictions: tuple[Prediction, ...]


def _calibration_job(
    inputs: dict[str, _CalInputs], job: tuple[str, str]
) -> tuple[CalibrationResult, dict[str, list[str]]]:
    """One model's fusion weights by one method; returns them and what the job's audit
    recorded (a job may run in another process)."""
    label, method = job
    c = inputs[label]
    audit = Audit()
    cal = calibrate(
        c.model,
        list(c.chosen),
        folds=c.folds,
        seed=c.seed,
        method=method,
        fold_models=c.fold_models,
        audit=audit,
        label=label,
        predictions=list(c.predictions),
    )
    return cal, audit.stages


def _calibration_stage(run: _Run) -> dict[str, Any]:
    """Fusion weights of every model on training folds; returns the generalisation gaps."""
    s = run.cfg.train
    cal_jobs = [(lbl, m) for lbl in COMPARED for m in ("algorithm1", "adaptive", "adaptive_gated")]
    cal_jobs += [(lbl, "algorithm1") for lbl in run.labels if lbl not in COMPARED]
    bar = run.prog.bar(len(cal_jobs), "calibration")
    inputs: dict[str, _CalInputs] = {}
    for label, _ in cal_jobs:
        if label in inputs:
            continue
        chosen, k_cal = calibration_trajectories(
            MODEL_LABELS[label][0],
            run.training_set(label),
            run.training_info[label].get("fit", []),
            s,
            run.cfg.protocol,
        )
        model = run.models[label]
        inputs[label] = _CalInputs(
            model,
            tuple(chosen),
            k_cal,
            s.seed,
            run.fold_models.get(label),
            tuple(model.predict(t.x, t.dt_s) for t in chosen),
        )
    results = run.executor.map(
        _calibration_job,
        cal_jobs,
        names=[f"calibration {lbl} {m}" for lbl, m in cal_jobs],
        on_done=lambda _i: bar.update(1),
        portable=False,
        shared=inputs,
    )
    for (label, method), (cal, stages) in zip(cal_jobs, results, strict=True):
        for stage, names in stages.items():
            run.audit.record(stage, names)
        run.calibrations.setdefault(label, {})[method] = cal
    bar.close()
    gap: dict[str, Any] = {
        "dead_reckoning": {
            "fit_increment_rmse_m_per_step": None,
            "held_out_increment_rmse_m_per_step": increment_rmse(
                run.models["dead_reckoning"], run.training_set("dead_reckoning")
            ),
        }
    }
    for label in run.labels:
        fit = set(run.training_info[label].get("fit", []))
        if not fit:
            continue
        everything = run.training_set(label)
        held = [t for t in everything if t.name not in fit]
        gap[label] = {
            "fit_increment_rmse_m_per_step": increment_rmse(
                run.models[label], [t for t in everything if t.name in fit]
            ),
            "held_out_increment_rmse_m_per_step": (
                increment_rmse(run.models[label], held) if held else None
            ),
        }
    return gap


@dataclass
class _TestSets:
    by_scenario: dict[str, list[Trajectory]]
    by_scenario_aware: dict[str, list[Trajectory]]
    depth_plain: dict[str, list[Trajectory]]
    depth_aware: dict[str, list[Trajectory]]
    comparison_cells: dict[str, str]

    @property
    def scenarios(self) -> list[str]:
        return list(self.by_scenario)

    @property
    def all_test(self) -> list[Trajectory]:
        """Every test trajectory once (comparison and depth study)."""
        seen: dict[str, Trajectory] = {}
        for group in (*self.by_scenario.values(), *self.depth_plain.values()):
            for t in group:
                seen.setdefault(t.name, t)
        return list(seen.values())

    @property
    def has_outages(self) -> bool:
        """Whether any test trajectory has a DVL outage the outage study counts."""
        from companion.research.outages import find_outages

        return any(find_outages(t) for t in self.all_test)


def _load_test_sets(
    run: _Run, comp_test: Sequence[DatasetEntry], depth_test: Sequence[DatasetEntry]
) -> _TestSets:
    comp = _by_scenario(comp_test)
    cells: dict[str, list[DatasetEntry]] = {}
    for e in sorted(depth_test, key=lambda e: (e.depth_m, e.scenario, e.session)):
        cells.setdefault(_depth_key(e.scenario, e.depth_m), []).append(e)
    ts = _TestSets(
        {sc: load_tables(es, depth_aware=False) for sc, es in comp.items()},
        {sc: load_tables(es, depth_aware=True) for sc, es in comp.items()},
        {c: load_tables(es, depth_aware=False) for c, es in cells.items()},
        {c: load_tables(es, depth_aware=True) for c, es in cells.items()},
        _comparison_cells(comp_test),
    )
    for sc, group in ts.by_scenario.items():
        run.audit.record(f"test:model_comparison:{sc}", group)
    for c, group in ts.depth_plain.items():
        run.audit.record(f"test:depth_study:{c}", group)
    return ts


Positions = dict[str, dict[str, dict[str, list[FloatArray]]]]


def fix_quality(trajs: Sequence[Trajectory]) -> dict[str, Any]:
    """Error of the USBL and sonar fixes against the reference at their arrival step (m).

    Describes the data (why a fixed blend can hurt): count, median, 90th percentile, share
    beyond 3 m, and the median reported 1-sigma and latency.
    """
    out: dict[str, Any] = {}
    for kind in ("usbl", "sonar"):
        errs, sds, lats = [], [], []
        for t in trajs:
            ne = getattr(t, f"{kind}_ne")
            ok = np.all(np.isfinite(ne), axis=1) & np.all(np.isfinite(t.truth_ne), axis=1)
            errs.append(np.linalg.norm(ne[ok] - t.truth_ne[ok], axis=1))
            sds.append(np.sqrt(getattr(t, f"{kind}_var_m2")[ok]))
            lat = getattr(t, f"{kind}_latency_s")
            if lat is not None:
                lats.append(lat[ok])
        e = np.concatenate(errs) if errs else np.zeros(0)
        if e.size == 0:
            out[kind] = {"fixes": 0}
            continue
        sd = np.concatenate(sds)
        lt = np.concatenate(lats) if lats else np.zeros(0)
        out[kind] = {
            "fixes": int(e.size),
            "error_median_m": float(np.median(e)),
            "error_p90_m": float(np.percentile(e, 90)),
            "error_max_m": float(e.max()),
            "share_over_3m": float(np.mean(e > 3.0)),
            "reported_sigma_median_m": float(np.nanmedian(sd)) if np.isfinite(sd).any() else None,
            "latency_median_s": float(np.median(lt)) if lt.size else None,
        }
    return out


def _test_stage(run: _Run, ts: _TestSets) -> tuple[dict[str, Any], Positions]:
    """Tables 3, 4, 6, 7 and the improvements, on the test trajectories only."""
    from companion.fusion.ekf import run_ekf

    ekf_params = _ekf_params(run.ekf["params"])
    scen = ts.scenarios
    n_eval = len(COMPARED) * len(scen) * (1 + len(VARIANTS)) + len(scen)  # bar steps
    bar = run.prog.bar(n_eval, "test evaluation")
    predict = run.predict

    def cell(
        label: str, group: Sequence[Trajectory], params: FusionParams, options: FusionOptions
    ) -> tuple[dict[str, Any], list[FloatArray]]:
        pos = [fuse(t, predict(label, t), params, options) for t in group]
        return score(list(zip(group, pos, strict=True))), pos

    def ekf_cell(group: Sequence[Trajectory]) -> tuple[dict[str, Any], list[FloatArray]]:
        pos = [run_ekf(t, ekf_params).positions_ne_m for t in group]
        return score(list(zip(group, pos, strict=True))), pos

    alpha1 = FusionParams(1.0, 0.5)
    faithful = FusionOptions()
    table3: dict[str, dict[str, Any]] = {}
    table4: dict[str, dict[str, Any]] = {}
    improvements: dict[str, dict[str, dict[str, Any]]] = {}
    positions: Positions = {"alpha1": {}, "corrected": {}}
    everything = [t for sc in scen for t in ts.by_scenario[sc]]
    for label in COMPARED:
        table3[label], table4[label], improvements[label] = {}, {}, {}
        for name, method, latency in VARIANTS:
            params, opts = fusion_setup(
                run.calibrations[label][method], latency_compensation=latency
            )
            improvements[label][name] = {"all": cell(label, everything, params, opts)[0]}
        for sc in scen:
            group = ts.by_scenario[sc]
            table3[label][sc], positions["alpha1"].setdefault(sc, {})[label] = cell(
                label, group, alpha1, faithful
            )
            bar.update(1)
            for name, method, latency in VARIANTS:
                params, opts = fusion_setup(
                    run.calibrations[label][method], latency_compensation=latency
                )
                result, pos = cell(label, group, params, opts)
                improvements[label][name][sc] = result
                if name == "algorithm1":
                    table4[label][sc] = result
                    positions["corrected"].setdefault(sc, {})[label] = pos
                bar.update(1)
        table3[label]["all"] = cell(label, everything, alpha1, faithful)[0]
        table4[label]["all"] = improvements[label]["algorithm1"]["all"]
    table4["ekf"] = {}
    for sc in scen:
        table4["ekf"][sc], positions["corrected"][sc]["ekf"] = ekf_cell(ts.by_scenario[sc])
        bar.update(1)
    table4["ekf"]["all"] = ekf_cell(everything)[0]
    bar.close()

    depth: dict[str, dict[str, Any]] = {}
    rows = [
        ("dead_reckoning", False),
        ("bsmslnn", False),
        ("bsmslnn_residual", False),
    ]
    if "bsmslnn_depth" in run.models:
        rows.append(("bsmslnn_depth", True))
    if "bsmslnn_multi" in run.models:
        rows.append(("bsmslnn_multi", False))
    if "bsmslnn_residual_depth" in run.models:
        rows.append(("bsmslnn_residual_depth", True))
    for label, aware in rows:
        params, opts = fusion_setup(run.calibrations[label]["algorithm1"])
        groups: dict[str, list[Trajectory]] = {}
        for sc in scen:
            groups[ts.comparison_cells[sc]] = (ts.by_scenario_aware if aware else ts.by_scenario)[
                sc
            ]
        for c in ts.depth_plain:
            groups[c] = (ts.depth_aware if aware else ts.depth_plain)[c]
        depth[label] = {
            c: {
                "corrected": cell(label, group, params, opts)[0],
                "alpha1": cell(label, group, alpha1, faithful)[0],
            }
            for c, group in groups.items()
        }
    depth["ekf"] = {c: {"corrected": ekf_cell(group)[0]} for c, group in ts.depth_plain.items()}
    table6_rows = ("bsmslnn", "bsmslnn_residual", "dead_reckoning", "ekf")
    table7_rows = ("bsmslnn_depth", "bsmslnn_multi", "bsmslnn_residual_depth")
    tables = {
        "table3": table3,
        "table4": table4,
        "table6": {k: depth[k] for k in table6_rows if k in depth},
        "table7": {k: depth[k] for k in table7_rows if k in depth},
        "improvements": improvements,
        "drift": _drift_table(run, ts, predict),
    }
    return tables, positions


def _drift_table(
    run: _Run, ts: _TestSets, predict: Callable[[str, Trajectory], Prediction]
) -> dict[str, Any]:
    """Error (m) after 60/120/300 s of pure propagation (alpha = 1) from the reference start.

    Per model and scenario: the RMS over the test trajectories long enough, of the horizontal
    error at the first step at or after each horizon (and how many trajectories reached it).
    Horizons no test trajectory reaches are left out; when none is reached (a short data set
    such as ``--small``), the one horizon is the shortest test trajectory's length in whole
    seconds, and ``horizons_note`` says so.
    """
    trajs = [t for sc in ts.scenarios for t in ts.by_scenario[sc]]
    longest = max((float(t.t_s[-1]) for t in trajs if t.n_steps), default=0.0)
    horizons = [h for h in DRIFT_HORIZONS_S if h <= longest + 1e-9]
    note = None
    if not horizons and trajs:
        shortest = min(float(t.t_s[-1]) for t in trajs if t.n_steps)
        if shortest >= 1.0:
            horizons = [float(math.floor(shortest))]
            note = (
                f"no test trajectory reaches {DRIFT_HORIZONS_S[0]:g} s (the longest lasts "
                f"{longest:.0f} s): the horizon is the shortest one's length"
            )
    out: dict[str, Any] = {"horizons_s": horizons, "horizons_note": note}
    for label in COMPARED:
        per: dict[str, Any] = {}
        for sc in ts.scenarios:
            cells: dict[str, Any] = {}
            for h in horizons:
                errs = []
                for t in ts.by_scenario[sc]:
                    idx = int(np.searchsorted(t.t_s, h - 1e-9))
                    if idx >= t.n_steps or not np.all(np.isfinite(t.truth_ne[idx])):
                        continue
                    inc = np.nan_to_num(predict(label, t).increment_m[: idx + 1])
                    p = t.p0_ne + inc.sum(axis=0)
                    errs.append(float(np.linalg.norm(p - t.truth_ne[idx])))
                cells[f"{h:g}"] = {
                    "rms_error_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else None,
                    "trajectories": len(errs),
                }
            per[sc] = cells
        out[label] = per
    return out


def _fitted_on(path: str) -> list[str]:
    """The trajectories a smoother parameter file says it was fitted on (``info.fitted_on``);
    ConfigError when it does not say (the audit could not check it against the test set)."""
    try:
        info = json.loads(Path(path).read_text(encoding="utf-8")).get("info", {})
    except (OSError, ValueError, AttributeError) as e:
        raise ConfigError(f"{path}: cannot read the smoother parameter file: {e}") from None
    names = info.get("fitted_on") if isinstance(info, dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ConfigError(
            f"{path}: info.fitted_on (the training trajectories the parameters were fitted on) "
            "is missing, so the run cannot check that no test trajectory was used"
        )
    return names


#: The study row each service estimator runs as (same estimator, same parameters): the
#: fusion engine's is the bundled engine's variant.
SERVICE_TWINS: dict[str, str] = {
    "fusion": "dead_reckoning:adaptive+gating+latency",
    "ekf": "ekf",
    "fixed_lag": "gtsam_fixed_lag",
}


def service_twin(estimator: str, model: str | None) -> str:
    """The study row whose service path is scored: the estimator's row, with a propagation
    model other than dead reckoning its hybrid row (``ekf+LABEL``,
    ``gtsam_fixed_lag+LABEL``) or the fusion engine's row over that model."""
    if model is None or model == "dead_reckoning":
        return SERVICE_TWINS[estimator]
    if estimator == "fusion":
        return f"{model}:adaptive+gating+latency"
    return f"{SERVICE_TWINS[estimator]}+{model}"


#: Rows of the estimator comparison built on our fusion engine: (label, variant).
ENGINE_ROWS: tuple[tuple[str, str], ...] = (
    *(("dead_reckoning", name) for name, _, _ in VARIANTS),
    ("bsmslnn_residual", "adaptive+gating+latency"),
)


def _estimator_stage(
    run: _Run, ts: _TestSets
) -> tuple[dict[str, Any], dict[tuple[str, str], tuple[FloatArray, FloatArray]]]:
    """Every estimator beside the bound on the test cells (:mod:`companion.research.estimators`):
    the scenario cells, ``all`` (both pooled) and the depth cells."""
    from companion.research.estimators import (
        classical_estimators,
        compare,
        fusion_estimator,
        hybrid_estimators,
        service_estimator,
    )
    from companion.research.pipeline import held_out_runs

    def predictor_of(model: PropagationModel, label: str) -> Callable[[Trajectory], Prediction]:
        return _Predictor(label, model, run.predictions)

    def predictor(label: str) -> Callable[[Trajectory], Prediction]:
        return predictor_of(run.models[label], label)

    methods = {name: (method, latency) for name, method, latency in VARIANTS}
    engines = []
    for label, variant in ENGINE_ROWS:
        if label not in run.models:
            continue
        method, latency = methods[variant]
        engines.append(
            fusion_estimator(
                f"{label}:{variant}",
                run.calibrations[label][method],
                predictor(label),
                run.training_set(label),
                latency_compensation=latency,
                model=run.models[label],
            )
        )
    bound = None
    if run.cfg.smoother_params is not None:
        from companion.fusion.gtsam_smoother import load_params

        bound = load_params(run.cfg.smoother_params)
        fitted = _fitted_on(run.cfg.smoother_params)
        run.audit.record("tune:smoother_params", fitted)
    ekf_params = _ekf_params(run.ekf["params"])
    classical = classical_estimators(
        ekf_params,
        predictor("dead_reckoning"),
        run.training_set("dead_reckoning"),
        bound_params=bound,
        model=run.models["dead_reckoning"],
    )
    hybrids = []
    cal_method = methods["adaptive+gating+latency"][0]
    bridge = run.outage_bridge
    if bridge is not None and ts.has_outages:
        # The learned outage velocity under every estimator. The fusion engine's weights are
        # fitted for it as for dead reckoning (same trajectories, folds and seed): its
        # variance grows through an outage, which dead reckoning's noise scales never saw.
        bp = predictor_of(bridge, "outage_bridge")
        training = run.training_set("dead_reckoning")
        dr_cal = run.calibrations["dead_reckoning"][cal_method]
        bridge_cal = calibrate(
            bridge,
            training,
            folds=len(dr_cal.folds),
            seed=run.cfg.train.seed,
            method=cal_method,
            audit=run.audit,
            label="outage_bridge",
            predictions=[bp(t) for t in training],
        )
        run.calibrations["outage_bridge"] = {cal_method: bridge_cal}
        engines.append(
            fusion_estimator(
                "outage_bridge:adaptive+gating+latency",
                bridge_cal,
                bp,
                training,
                latency_compensation=True,
                model=bridge,
            )
        )
        hybrids += hybrid_estimators(
            "outage_bridge", bridge, ekf_params, bp, [(t, bp(t)) for t in training]
        )
    for label in RESIDUAL:
        if label not in run.models or label not in run.calibrations:
            continue
        training = run.training_set(label)
        predict = predictor(label)
        held = held_out_runs(
            run.calibrations[label][cal_method],
            training,
            [predict(t) for t in training],
            run.fold_models.get(label),
        )
        inner = getattr(run.models[label], "inner_kind", None)
        hybrids += hybrid_estimators(
            label, run.models[label], ekf_params, predict, held, learned_q=inner == "bsmslnn"
        )
    cells: dict[str, list[Trajectory]] = dict(ts.by_scenario)
    cells["all"] = [t for sc in ts.scenarios for t in ts.by_scenario[sc]]
    for sc in ts.scenarios:
        cells[ts.comparison_cells[sc]] = ts.by_scenario[sc]
    cells.update(ts.depth_plain)
    n_traj = len({t.name for g in cells.values() for t in g})
    ests = [classical[0], *engines, *classical[1:-2], *hybrids, *classical[-2:]]
    twin_name = service_twin(run.cfg.service_estimator, run.cfg.model)
    twin = next((e for e in ests if e.name == twin_name), None)
    if twin is not None:
        ests.append(service_estimator(twin))
    else:
        why = (
            "the outage rows run only when a test trajectory loses the DVL for 10 s or more"
            if "outage_bridge" in twin_name
            else "this run has no such row"
        )
        _log_note(f"evaluate: no service-path row: its study row {twin_name} is absent ({why})")
    bar = run.prog.bar(len(ests) * n_traj, "estimators and bound")
    table, runs = compare(ests, cells, on_run=lambda: bar.update(1), executor=run.executor)
    bar.close()
    if twin is not None:
        table["service"] = {"estimator": run.cfg.service_estimator, "twin": twin_name}
    table["engine_files"] = _engine_files(run, hybrids)
    return table, runs


def _engine_files(run: _Run, hybrids: Sequence[Any]) -> dict[str, dict[str, str]]:
    """Write the parameter file of every hybrid row into the work folder, so that the row
    ``companion run`` can run is a config away: ``{row: {estimator, model, ekf_params |
    smoother_params}}`` (the model file is the one training wrote there)."""
    from companion.fusion.ekf import save_ekf_params
    from companion.fusion.gtsam_smoother import save_params

    out: dict[str, dict[str, str]] = {}
    fitted = [t.name for t in run.training_set("dead_reckoning")]
    for est in hybrids:
        spec = est.spec
        if spec is None:
            continue
        label = est.name.split("+")[1]
        model = run.work / f"{label}.npz"
        if not model.exists():
            continue
        stem = est.name.replace("+", "_")
        info = {"row": est.name, "fitted_on": fitted, "model": model.name}
        if spec.name == "ekf":
            path = save_ekf_params(run.work / f"{stem}.ekf.json", spec.ekf, info)
            key = "ekf_params"
        else:
            path = save_params(run.work / f"{stem}.smoother.json", spec.smoother, info)
            key = "smoother_params"
        out[est.name] = {"estimator": spec.name, "model": str(model), key: str(path)}
    return out


def _outage_stage(run: _Run, ts: _TestSets) -> dict[str, Any]:
    """The outage study (:mod:`companion.research.outages`) on every test trajectory; fits
    the outage velocity model on the comparison training set first (its DVL only) and
    writes it, under dead reckoning, to ``WORK/outage_bridge.npz`` for ``[engine] model``."""
    from companion.research.outages import MIN_OUTAGE_S, outage_table
    from models.outage import OutageBridge, fit_outage_velocity

    training = run.tables["comparison"]
    dr = run.models["dead_reckoning"]
    try:
        velocity = fit_outage_velocity(training)
    except EstimatorError as e:
        run.audit.record("fit:outage_velocity", [])
        return {"error": str(e)}
    run.audit.record("fit:outage_velocity", [t.name for t in training])
    bridge = OutageBridge(dr, velocity)
    bridge.save(run.work / "outage_bridge.npz")
    run.outage_bridge = bridge
    if not ts.has_outages:
        return {"outages": 0, "min_outage_s": MIN_OUTAGE_S, "fit": dict(velocity.info)}
    hold_s = velocity.settings.max_age_s
    rows: dict[str, PropagationModel] = {
        "dead_reckoning": dr,
        "constant_velocity_hold": DeadReckoning(
            dr.feature_names, dataclasses.replace(DeadReckoningSettings(), hold_s=hold_s)
        ),
        "outage_bridge": bridge,
    }
    for label in RESIDUAL:
        if label in run.models:
            rows[f"outage_bridge:{label}"] = OutageBridge(run.models[label], velocity)
    table = outage_table(rows, ts.all_test)
    table["fit"] = dict(velocity.info)
    return table


#: Models whose predictive variance the variance table calibrates (those with one beyond
#: dead reckoning's hold rule, and dead reckoning itself for reference).
VARIANCE_MODELS: tuple[str, ...] = ("dead_reckoning", "bsmslnn", "bsmslnn_residual")


def _variance_stage(run: _Run, ts: _TestSets) -> dict[str, Any]:
    """Each model's predictive variance against the windowed drift
    (:mod:`companion.research.variance`): the factor that makes it honest on held-out
    training trajectories (those the model was not fitted on, each with the prediction its
    calibration scored), and the coverage at 1/2/3 sigma there and on the test trajectories."""
    from companion.research.pipeline import held_out_runs
    from companion.research.variance import coverage, fit_variance_scale

    test = [t for sc in ts.scenarios for t in ts.by_scenario[sc]]
    cal_method = "adaptive_gated"
    out: dict[str, Any] = {}
    models: dict[str, PropagationModel] = {
        k: run.models[k] for k in VARIANCE_MODELS if k in run.models
    }
    if run.outage_bridge is not None:
        models["outage_bridge"] = run.outage_bridge
    for label, model in models.items():
        training = run.training_set("dead_reckoning" if label == "outage_bridge" else label)
        preds = [run.predict(label, t, model) for t in training]
        cals = run.calibrations.get(label, {})
        if label in ("dead_reckoning", "outage_bridge") or cal_method not in cals:
            # nothing learnt from the reference rows: every training trajectory is held out
            held = list(zip(training, preds, strict=True))
        else:
            held = held_out_runs(cals[cal_method], training, preds, run.fold_models.get(label))
        k = fit_variance_scale(held)
        tests = [(t, run.predict(label, t, model)) for t in test]
        out[label] = {
            "scale": k,
            "held_out_trajectories": len(held),
            "held_out_raw": coverage(held),
            "held_out": coverage(held, k) if k is not None else None,
            "test_raw": coverage(tests),
            "test": coverage(tests, k) if k is not None else None,
        }
    return out


def _timing_stage(run: _Run, ts: _TestSets) -> dict[str, Any]:
    """Table 5: per-step inference time of every model, measured now, on one thread."""
    from companion.fusion.ekf import run_ekf

    first = ts.scenarios[0]
    plain = max(ts.by_scenario[first], key=lambda t: t.n_steps)
    aware = max(ts.by_scenario_aware[first], key=lambda t: t.n_steps)
    labels = [
        lbl for lbl in (*COMPARED, "bsmslnn_depth", "bsmslnn_residual_depth") if lbl in run.models
    ]
    out: dict[str, Any] = {}
    bar = run.prog.bar(len(labels) + 1, "timing")
    with threadpool_limits(1):
        for label in labels:
            traj = aware if MODEL_LABELS[label][1] else plain
            params = run.calibrations[label]["algorithm1"].params
            out[label] = time_model(run.models[label], traj, run.cfg.timing_steps, params)
            bar.update(1)
        t0 = time.perf_counter_ns()
        run_ekf(plain, _ekf_params(run.ekf["params"]))
        ekf_ns = time.perf_counter_ns() - t0
    bar.update(1)
    bar.close()
    out["ekf"] = {
        "steps": plain.n_steps,
        "trajectory": plain.name,
        "whole_run_mean_ms": ekf_ns / 1e6 / plain.n_steps,
    }
    return out


def run_evaluation(
    data_dir: str | Path,
    report_dir: str | Path,
    config: EvalConfig | None = None,
    *,
    work_dir: str | Path | None = None,
    on_note: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the whole protocol, write the report and return its JSON content.

    ``work_dir`` (default ``REPORT/models``) receives the trained model files. ``on_note``
    receives the one line that says K or the protocol was adapted to the data set (default:
    logged as a warning; :func:`adapt_to_data`). Raises
    ConfigError on a bad data set or settings (MissingExtraError without torch or gtsam: the
    ``research`` and ``smoother`` extras), EstimatorError if a step fails or the split leaked.
    """
    require_extra("torch", "companion evaluate (its DNN and LSTM)")
    require_extra("gtsam", "companion evaluate (its GTSAM rows)")
    cfg = config if config is not None else EvalConfig()
    started = time.perf_counter()
    started_utc = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    load_start = _loadavg()
    report = Path(report_dir)
    report.mkdir(parents=True, exist_ok=True)
    work = Path(work_dir) if work_dir is not None else report / "models"
    work.mkdir(parents=True, exist_ok=True)
    if cfg.ray is not None:
        work = work.resolve()

    # On a cluster the jobs read the sessions by absolute path (shared storage, not a shared
    # working directory).
    manifest, entries = read_dataset(data_dir if cfg.ray is None else Path(data_dir).resolve())
    comp_train = default_training_entries(entries, False)
    multi_train = default_training_entries(entries, True)
    comp_test = select(entries, split="test", purposes=("model_comparison",))
    depth_test = select(entries, split="test", purposes=("depth_study",))
    test_names = [e.session for e in select(entries, split="test")]
    if not comp_test:
        raise ConfigError(
            f"{data_dir}: no model-comparison test trajectories (the manifest has "
            f"{len(entries)} trajectories, {len(test_names)} of them test, none with purpose "
            "model_comparison): simulate one with companion simulate --preset paper"
        )
    # The multi-depth models exist for the depth study (Table 7): without its test
    # trajectories nothing would score them, so they are not trained (the report says so).
    depth_study = bool(depth_test)
    sets = {"comparison": tuple(comp_train)}
    if depth_study:
        sets["multi_depth"] = tuple(multi_train)
    cfg, note = adapt_to_data(cfg, sets)
    if note is not None:
        (on_note or _log_note)(note)
    # The stages' jobs run on this executor (local processes or Ray); it is closed however
    # the run ends.
    executor = make_executor(cfg.ray, cfg.workers)
    try:
        stages: dict[str, float] = {}
        run = _Run(
            executor=executor,
            cfg=cfg,
            work=work,
            prog=_Progress(cfg.progress),
            audit=Audit(),
            labels=[
                lbl
                for lbl in MODEL_LABELS
                if (cfg.depth_control or lbl != "bsmslnn_multi")
                and (depth_study or MODEL_LABELS[lbl][2] != "multi_depth")
            ],
            sets=sets,
        )

        def stage(name: str, t0: float) -> None:
            stages[f"{name}_s"] = time.perf_counter() - t0
            run.audit.check_disjoint(test_names)

        t0 = time.perf_counter()
        bar = run.prog.bar(len(entries), "tables")
        warm_tables(entries, executor=run.executor, on_done=lambda: bar.update(1))
        bar.close()
        stage("tables", t0)

        t0 = time.perf_counter()
        _training_stage(run)
        stage("training", t0)

        t0 = time.perf_counter()
        run.tables = {
            "comparison": load_tables(comp_train, depth_aware=False),
            "multi_depth": load_tables(multi_train, depth_aware=False) if depth_study else [],
            "multi_depth_aware": load_tables(multi_train, depth_aware=True) if depth_study else [],
        }
        gap = _calibration_stage(run)
        stage("calibration", t0)

        t0 = time.perf_counter()
        ts = _load_test_sets(run, comp_test, depth_test)
        tables, positions = _test_stage(run, ts)
        stage("test_scoring", t0)

        t0 = time.perf_counter()
        tables["outages"] = _outage_stage(run, ts)
        stage("outages", t0)

        t0 = time.perf_counter()
        tables["variance"] = _variance_stage(run, ts)
        stage("variance", t0)

        t0 = time.perf_counter()
        tables["estimators"], est_runs = _estimator_stage(run, ts)
        for name in ("raw_usbl", "ekf_on_arrival", "gtsam_fixed_lag", "smoother"):
            tables["table4"][name] = {
                sc: tables["estimators"]["rows"][name][sc] for sc in (*ts.scenarios, "all")
            }
        stage("estimators", t0)

        t0 = time.perf_counter()
        tables["table5"] = _timing_stage(run, ts)
        stage("timing", t0)

        ekf = run.ekf
        result: dict[str, Any] = {
            "format": REPORT_FORMAT,
            "version": REPORT_VERSION,
            "created_utc": started_utc,
            "machine": _machine() | {"loadavg_start": load_start},
            "command": (
                " ".join(["companion", "evaluate", *sys.argv[2:]])
                if sys.argv[1:2] == ["evaluate"]
                else None
            ),
            "dataset": {
                "path": str(data_dir),
                "preset": manifest.get("preset"),
                "small": manifest.get("small"),
                "base_seed": manifest.get("base_seed"),
                "simulator_version": manifest.get("simulator_version"),
                "simulated": manifest.get("simulator_version") is not None,
                "train_comparison_depths_m": sorted({round(e.depth_m, 1) for e in comp_train}),
                "depth_study": depth_study,
                "trajectories": len(entries),
                "train_comparison": [e.session for e in comp_train],
                "train_multi_depth": [e.session for e in multi_train] if depth_study else [],
                "test_comparison": [e.session for e in comp_test],
                "test_depth_study": [e.session for e in depth_test],
                "rows_train_comparison": sum(t.n_steps for t in run.tables["comparison"]),
                "rows_train_multi_depth": sum(t.n_steps for t in run.tables["multi_depth"]),
                "rows_test_comparison": sum(t.n_steps for v in ts.by_scenario.values() for t in v),
                "rows_test_depth_study": sum(t.n_steps for v in ts.depth_plain.values() for t in v),
            },
            "config": {
                "protocol": cfg.protocol,
                "adapted_to_data": note,
                "train": dataclasses.asdict(cfg.train),
                "workers": cfg.workers,
                "executor": executor.name,
                "ekf_maxiter": cfg.ekf_maxiter,
                "ekf_popsize": cfg.ekf_popsize,
                "timing_steps": cfg.timing_steps,
                "smoother_params": cfg.smoother_params,
                "estimator": cfg.service_estimator,
                "depth_control": cfg.depth_control,
            },
            "audit": run.audit.as_dict(),
            "training": run.training_info,
            "generalisation": gap,
            "ekf": {"params": ekf["params"], **ekf["info"], "job_seconds": ekf["seconds"]},
            "calibration": {
                lbl: {m: _cal_summary(c) for m, c in d.items()}
                for lbl, d in run.calibrations.items()
            },
            "scenarios": ts.scenarios,
            "comparison_cells": ts.comparison_cells,
            "depth_cells": [ts.comparison_cells[sc] for sc in ts.scenarios] + list(ts.depth_plain),
            "tables": tables,
            "fix_quality": {
                **{ts.comparison_cells[sc]: fix_quality(ts.by_scenario[sc]) for sc in ts.scenarios},
                **{c: fix_quality(group) for c, group in ts.depth_plain.items()},
            },
            "paper": PAPER,
        }
        from companion.research.report import orderings, write_figures, write_markdown

        result["orderings"] = orderings(result)
        t0 = time.perf_counter()
        result["figures"] = (
            write_figures(report, result, ts.by_scenario, positions) if cfg.figures else []
        )
        if cfg.figures:
            from companion.research.report_estimators import band_figures

            result["figures"] += band_figures(report, result, ts.by_scenario, est_runs)
        stages["figures_s"] = time.perf_counter() - t0
        from companion.research.gis_out import write_test_tracks

        result["gis"] = write_test_tracks(
            report, ts.by_scenario, positions["corrected"], {e.session: e.path for e in comp_test}
        )
        stages["total_s"] = time.perf_counter() - started
        result["stages"] = stages
        result["wall_time_s"] = stages["total_s"]
        result["machine"]["loadavg_end"] = _loadavg()
        (report / "report.json").write_text(
            json.dumps(_jsonable(result), indent=1, sort_keys=True) + "\n", encoding="utf-8"
        )
        write_markdown(report, result)
        return result
    finally:
        executor.close()


def _log_note(note: str) -> None:
    import logging

    logging.getLogger(__name__).warning("%s", note)


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
