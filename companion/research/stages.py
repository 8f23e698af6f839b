"""The stages of one evaluation, as functions: each takes what it reads and returns what it
made (frozen records), so the order and the data flow of a run are the calls in
:func:`companion.research.evaluate.run_evaluation`, not a shared bag.

Each stage that hands trajectories to a training, calibration or tuning step returns the names it
handed (``audit``: stage -> names) for the run's :class:`~companion.research.pipeline.Audit`,
which the run checks against the test split after every stage. The one memo shared across
stages is :class:`Predictions` (every model's prediction of a trajectory, made once).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from calib.blend import FixKind, FusionOptions, FusionParams
from calib.calibration import CalibrationResult, calibration_from_dict, calibration_to_dict
from companion.fusion.ekf import EkfParams, run_ekf, save_ekf_params, tune_ekf
from companion.fusion.fusion_estimator import FusionEstimator
from companion.fusion.gtsam_smoother import load_params, save_params
from companion.research import job_cache
from companion.research.estimators import (
    Estimator,
    classical_estimators,
    compare,
    fusion_estimator,
    hybrid_estimators,
    service_estimator,
)
from companion.research.executor import Executor
from companion.research.job_cache import JobCache, file_digest, key_of, trajectory_digest
from companion.research.labels import (
    COMPARED,
    DRIFT_HORIZONS_S,
    ENGINE_ROWS,
    MODEL_LABELS,
    RESIDUAL,
    VARIANCE_MODELS,
    VARIANTS,
    service_twin,
)
from companion.research.outages import MIN_OUTAGE_S, find_outages, outage_table
from companion.research.pipeline import (
    Audit,
    DatasetEntry,
    calibrate,
    calibration_trajectories,
    fuse,
    fusion_setup,
    held_out_runs,
    increment_rmse,
    load_labelled,
    load_tables,
    score,
    train_final,
    train_fold_models,
)
from companion.research.result import EkfTuning, IncrementGap
from companion.research.settings import EvalConfig, TrainSettings
from companion.research.smoother_labels import BUNDLED_SMOOTHER
from companion.research.variance import coverage, fit_variance_scale
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction, PropagationModel, feature_names
from models.dead_reckoning import DeadReckoning, DeadReckoningSettings
from models.outage import OutageBridge, fit_outage_velocity
from models.registry import load_model
from models.trajectory import Trajectory

#: Stage -> the trajectory names it received (what a stage hands the run's audit).
AuditStages = Mapping[str, Sequence[str]]
#: Positions per kind ("alpha1" | "corrected") -> scenario -> label -> one array per trajectory.
Positions = dict[str, dict[str, dict[str, list[FloatArray]]]]
#: The estimator runs of :func:`companion.research.estimators.compare`: (row, trajectory) ->
#: (positions, covariances).
EstimatorRuns = dict[tuple[str, str], tuple[FloatArray, FloatArray]]
Calibrations = Mapping[str, Mapping[str, CalibrationResult]]


class Progress:
    """One tqdm bar per stage (stderr), or nothing."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    def bar(self, total: int, desc: str) -> Any:
        return tqdm(total=total, desc=desc, unit="step", disable=not self.enabled, leave=True)


#: The run's notes go to the logger of the command's module, as before the stages moved here.
_LOG = logging.getLogger("companion.research.evaluate")


def log_note(note: str) -> None:
    """A one-line note of the run (the default ``on_note``), as a warning."""
    _LOG.warning("%s", note)


# --------------------------------------------------------------------------------------------
# Training jobs (run in worker processes when workers > 1)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One training (``final`` / ``fold``) or tuning (``ekf``) job on training entries."""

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


def run_job(job: Job) -> dict[str, Any]:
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


def job_key(job: Job) -> str:
    """``label:task`` (``label:foldN`` for a fold model): the job's name and result key."""
    return f"{job.label}:{job.task}" + (f"{job.fold}" if job.task == "fold" else "")


def run_jobs(
    jobs: Sequence[Job], executor: Executor, on_done: Callable[[str], None]
) -> dict[str, dict[str, Any]]:
    """Every job on ``executor``; key -> its result."""
    keys = [job_key(job) for job in jobs]
    out = executor.map(run_job, jobs, names=keys, on_done=lambda i: on_done(keys[i]))
    return dict(zip(keys, out, strict=True))


def _job_path(job: Job) -> Path | None:
    """The model file a job writes (None for the EKF's tuning, which writes none)."""
    if job.task == "final":
        return Path(job.out_dir) / f"{job.label}.npz"
    if job.task == "fold":
        return Path(job.out_dir) / f"{job.label}.fold{job.fold}.npz"
    return None


def _job_parts(job: Job, cache: JobCache) -> dict[str, Any]:
    """What a job's result depends on (not where it writes, nor whether it shows a bar); with
    smoother labels, the smoother's parameter file too (data, not code: the code digest
    does not cover it)."""
    smoothed = any(e.labels == "smoother" for e in job.entries)
    return {
        "label_params": file_digest(BUNDLED_SMOOTHER) if smoothed else None,
        "what": "job",
        "label": job.label,
        "task": job.task,
        "kind": job.kind,
        "form": job.form,
        "fold": job.fold,
        "protocol": job.protocol,
        "depth_aware": job.depth_aware,
        "settings": dataclasses.asdict(job.settings),
        "ekf": [job.ekf_maxiter, job.ekf_popsize] if job.task == "ekf" else None,
        "entries": [
            [e.session, e.scenario, e.depth_m, e.split, e.purpose, d, e.labels]
            for e, d in zip(job.entries, cache.digest_of(e.path for e in job.entries), strict=True)
        ],
    }


def _plain(o: Any) -> Any:
    """JSON's ``default`` for a job result: numpy scalars as Python numbers."""
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def run_cached_jobs(
    jobs: Sequence[Job], executor: Executor, cache: JobCache, on_done: Callable[[str], None]
) -> tuple[dict[str, dict[str, Any]], dict[str, str], list[str]]:
    """:func:`run_jobs` through ``cache``: a job whose key is there is not run, its model file
    is copied to where the job would write it. Returns (results, job key -> cache key, the
    job keys reused)."""
    cache_keys = {job_key(j): cache.key(_job_parts(j, cache)) for j in jobs}
    results: dict[str, dict[str, Any]] = {}
    reused: list[str] = []
    todo: list[Job] = []
    for job in jobs:
        k = job_key(job)
        hit = cache.get(cache_keys[k])
        path = _job_path(job)
        if hit is None or (path is not None) != (hit[1] is not None):
            todo.append(job)
            continue
        result, model = hit
        if path is not None and model is not None:
            shutil.copyfile(model, path)
            result["path"] = str(path)
        result.pop("has_model", None)
        results[k] = result
        reused.append(k)
        on_done(k)
    fresh = run_jobs(todo, executor, on_done) if todo else {}
    for job in todo:
        k = job_key(job)
        r = fresh[k]
        path = _job_path(job)
        try:
            stored = json.loads(json.dumps(r, default=_plain, allow_nan=True))
        except TypeError:
            continue  # a result that JSON cannot hold is simply not cached
        cache.put(cache_keys[k], stored, path)
        results[k] = stored
    for k, r in fresh.items():
        results.setdefault(k, r)
    return results, cache_keys, reused


# --------------------------------------------------------------------------------------------
# What the stages share
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Predictor:
    """``model``'s prediction of a trajectory, in a :class:`Predictions` cache under ``label``.
    A plain object rather than a closure over the run, so that an estimator job carries the
    model and the cache, not the whole run, to another process."""

    label: str
    model: PropagationModel
    cache: dict[tuple[str, str, int], Prediction]

    def __call__(self, traj: Trajectory) -> Prediction:
        key = (self.label, traj.name, len(traj.feature_names))
        if key not in self.cache:
            self.cache[key] = self.model.predict(traj.x, traj.dt_s)
        return self.cache[key]


@dataclass
class Predictions:
    """Every model's prediction of a trajectory, made once for all the stages that read it (a
    memo: a prediction depends on the model and the trajectory only)."""

    cache: dict[tuple[str, str, int], Prediction] = field(default_factory=dict)

    def predictor(self, label: str, model: PropagationModel) -> Predictor:
        """``model``'s predictions, stored under ``label``."""
        return Predictor(label, model, self.cache)

    def of(self, label: str, model: PropagationModel, traj: Trajectory) -> Prediction:
        """``model``'s prediction of ``traj``, stored under ``label``."""
        return self.predictor(label, model)(traj)


@dataclass(frozen=True)
class TrainingSets:
    """The training trajectories of the run, per training set (loaded once after training)."""

    comparison: list[Trajectory]
    multi_depth: list[Trajectory]
    multi_depth_aware: list[Trajectory]
    #: Session -> what the smoother made of it, for every smoother-labelled session loaded.
    label_infos: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def of(self, label: str) -> list[Trajectory]:
        """The training set of model ``label`` (:data:`MODEL_LABELS`)."""
        _, depth_aware, which, _ = MODEL_LABELS[label]
        if which == "comparison":
            return self.comparison
        return self.multi_depth_aware if depth_aware else self.multi_depth


def load_training_sets(
    comparison: Sequence[DatasetEntry], multi_depth: Sequence[DatasetEntry], depth_study: bool
) -> TrainingSets:
    """The training tables (with what the smoother made of each smoother-labelled one); the
    multi-depth ones only with a depth study."""
    comp, infos = load_labelled(comparison, depth_aware=False)
    multi: list[Trajectory] = []
    multi_aware: list[Trajectory] = []
    if depth_study:
        multi, more = load_labelled(multi_depth, depth_aware=False)
        multi_aware, _ = load_labelled(multi_depth, depth_aware=True)
        infos = infos | more
    return TrainingSets(comp, multi, multi_aware, infos)


@dataclass(frozen=True)
class TrainedModels:
    """What the training stage made: every model, the kfold protocol's fold models, each
    model's training info and the tuned EKF."""

    models: Mapping[str, PropagationModel]
    fold_models: Mapping[str, Mapping[int, PropagationModel]]
    info: Mapping[str, Mapping[str, Any]]
    ekf: EkfTuning
    audit: AuditStages
    #: Label -> a digest of everything its model (and fold models) came from (cache keys).
    keys: Mapping[str, str] = field(default_factory=dict)
    #: Every job (``label:task``) and those taken from the cache rather than run.
    jobs: tuple[str, ...] = ()
    reused: tuple[str, ...] = ()


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def _selects_on_fold0(kind: str, form: str) -> bool:
    """Whether the model selects on held-out data (fold 0 of the kfold protocol is its final
    model)."""
    return kind in ("dnn", "lstm") or form == "residual"


def training_stage(
    cfg: EvalConfig,
    labels: Sequence[str],
    sets: Mapping[str, tuple[DatasetEntry, ...]],
    work: Path,
    executor: Executor,
    progress: Progress,
    cache: JobCache,
) -> TrainedModels:
    """Train every model of ``labels`` (and the kfold protocol's fold models) on its training
    entries of ``sets`` into ``work``, and tune the EKF on the comparison set; a job found in
    ``cache`` (same data, settings and code) is reused, not run."""
    s = cfg.train
    inner_progress = cfg.progress and executor.workers <= 1 and cfg.ray is None
    jobs: list[Job] = []
    for label in labels:
        kind, depth_aware, which, form = MODEL_LABELS[label]
        if kind == "dead_reckoning":
            continue
        base = Job(
            label=label,
            task="final",
            kind=kind,
            entries=sets[which],
            depth_aware=depth_aware,
            settings=s,
            out_dir=str(work),
            ekf_maxiter=0,
            ekf_popsize=0,
            progress=inner_progress,
            protocol=cfg.protocol,
            form=form,
        )
        jobs.append(base)
        if cfg.protocol == "kfold":
            first = 1 if _selects_on_fold0(kind, form) else 0
            for fold in range(first, s.folds):
                jobs.append(dataclasses.replace(base, task="fold", fold=fold, progress=False))
    jobs.append(
        Job(
            label="ekf",
            task="ekf",
            kind="ekf",
            entries=sets["comparison"],
            depth_aware=False,
            settings=s,
            out_dir=str(work),
            ekf_maxiter=cfg.ekf_maxiter,
            ekf_popsize=cfg.ekf_popsize,
            progress=False,
        )
    )
    # Longest first, so the two workers finish together.
    order = {"lstm": 0, "dnn": 1, "ekf": 2, "bsmslnn_depth": 3, "bsmslnn_multi": 4}
    jobs.sort(key=lambda j: (order.get(j.label, 5), j.task, j.fold))
    bar = progress.bar(len(jobs), "training jobs")

    def done(key: str) -> None:
        bar.update(1)
        bar.set_postfix_str(f"done {key}")

    results, cache_keys, reused = run_cached_jobs(jobs, executor, cache, done)
    bar.close()
    audit = Audit()
    for r in results.values():
        for stage, names in r["audit"].items():
            audit.record(stage, names)
    models: dict[str, PropagationModel] = {}
    fold_models: dict[str, dict[int, PropagationModel]] = {}
    info: dict[str, dict[str, Any]] = {}
    for label in labels:
        kind, _, _, form = MODEL_LABELS[label]
        if kind == "dead_reckoning":
            models[label] = DeadReckoning(feature_names(False))
            info[label] = {"kind": kind, "trained": False}
            continue
        r = results[f"{label}:final"]
        models[label] = load_model(r["path"])
        info[label] = r["info"] | {"job_seconds": r["seconds"]}
        if cfg.protocol == "kfold":
            per: dict[int, PropagationModel] = {}
            for fold in range(s.folds):
                if fold == 0 and _selects_on_fold0(kind, form):
                    per[fold] = models[label]
                else:
                    per[fold] = load_model(results[f"{label}:fold{fold}"]["path"])
            fold_models[label] = per
    e = results["ekf:ekf"]
    ekf = EkfTuning(
        params=EkfParams(**e["params"]),
        fold_scores_m=tuple(e["info"]["fold_scores_m"]),
        mean_val_rmse_m=e["info"]["mean_val_rmse_m"],
        n_evals=e["info"]["n_evals"],
        seconds=e["info"]["seconds"],
        maxiter=e["info"]["maxiter"],
        popsize=e["info"]["popsize"],
        job_seconds=e["seconds"],
    )
    # A model's key: its final job's and its fold jobs' (what a calibration of it depends on).
    model_keys = {
        label: key_of({k: v for k, v in sorted(cache_keys.items()) if k.split(":")[0] == label})
        for label in labels
    }
    return TrainedModels(
        models,
        fold_models,
        info,
        ekf,
        audit.stages,
        model_keys,
        tuple(sorted(cache_keys)),
        tuple(sorted(reused)),
    )


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _CalInputs:
    """What the calibrations of one model read (shared by its methods' jobs)."""

    model: PropagationModel
    chosen: tuple[Trajectory, ...]
    folds: int
    seed: int
    fold_models: Mapping[int, PropagationModel] | None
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
        fold_models=None if c.fold_models is None else dict(c.fold_models),
        audit=audit,
        label=label,
        predictions=list(c.predictions),
    )
    return cal, audit.stages


@dataclass(frozen=True)
class Calibrated:
    """Every model's fusion weights per method, and each model's generalisation gap."""

    calibrations: Calibrations
    generalisation: Mapping[str, IncrementGap]
    audit: AuditStages
    #: Every calibration (``label:method``) and those taken from the cache rather than run.
    jobs: tuple[str, ...] = ()
    reused: tuple[str, ...] = ()


def calibration_stage(
    cfg: EvalConfig,
    labels: Sequence[str],
    trained: TrainedModels,
    training: TrainingSets,
    executor: Executor,
    progress: Progress,
    cache: JobCache,
) -> Calibrated:
    """Fusion weights of every model on training folds, and the generalisation gaps; a
    calibration whose model, trajectories and settings ``cache`` holds is reused, not run."""
    s = cfg.train
    cal_jobs = [(lbl, m) for lbl in COMPARED for m in ("algorithm1", "adaptive", "adaptive_gated")]
    cal_jobs += [(lbl, "algorithm1") for lbl in labels if lbl not in COMPARED]
    bar = progress.bar(len(cal_jobs), "calibration")
    chosen_of: dict[str, tuple[list[Trajectory], int]] = {}
    for label, _ in cal_jobs:
        if label not in chosen_of:
            chosen_of[label] = calibration_trajectories(
                MODEL_LABELS[label][0],
                training.of(label),
                trained.info[label].get("fit", []),
                s,
                cfg.protocol,
            )
    keys = {
        (label, method): cache.key(
            {
                "what": "calibration",
                "model": trained.keys.get(label),
                "method": method,
                "chosen": [[t.name, trajectory_digest(t)] for t in chosen_of[label][0]],
                "folds": chosen_of[label][1],
                "seed": s.seed,
                "protocol": cfg.protocol,
            }
        )
        for label, method in cal_jobs
    }
    done: dict[tuple[str, str], tuple[CalibrationResult, AuditStages]] = {}
    for job in cal_jobs:
        hit = cache.get(keys[job])
        if hit is not None:
            try:
                done[job] = (calibration_from_dict(hit[0]["calibration"]), hit[0]["audit"])
            except (ConfigError, KeyError, TypeError):
                continue
            bar.update(1)
    todo = [job for job in cal_jobs if job not in done]
    inputs: dict[str, _CalInputs] = {}
    for label, _ in todo:
        if label in inputs:
            continue
        chosen, k_cal = chosen_of[label]
        model = trained.models[label]
        inputs[label] = _CalInputs(
            model,
            tuple(chosen),
            k_cal,
            s.seed,
            trained.fold_models.get(label),
            tuple(model.predict(t.x, t.dt_s) for t in chosen),
        )
    results = (
        executor.map(
            _calibration_job,
            todo,
            names=[f"calibration {lbl} {m}" for lbl, m in todo],
            on_done=lambda _i: bar.update(1),
            portable=False,
            shared=inputs,
        )
        if todo
        else []
    )
    for job, (cal, seen) in zip(todo, results, strict=True):
        d = calibration_to_dict(cal)
        cache.put(keys[job], {"calibration": d, "audit": {k: list(v) for k, v in seen.items()}})
        done[job] = (calibration_from_dict(d), seen)
    audit = Audit()
    calibrations: dict[str, dict[str, CalibrationResult]] = {}
    for label, method in cal_jobs:
        cal, stages = done[(label, method)]
        for stage, names in stages.items():
            audit.record(stage, names)
        calibrations.setdefault(label, {})[method] = cal
    reused = tuple(f"{lbl}:{m}" for lbl, m in cal_jobs if (lbl, m) not in todo)
    bar.close()
    gap = {"dead_reckoning": _gap(cache, trained, "dead_reckoning", training, None)}
    for label in labels:
        fit = set(trained.info[label].get("fit", []))
        if fit:
            gap[label] = _gap(cache, trained, label, training, fit)
    jobs = tuple(f"{lbl}:{m}" for lbl, m in cal_jobs)
    return Calibrated(calibrations, gap, audit.stages, jobs, reused)


def _gap(
    cache: JobCache,
    trained: TrainedModels,
    label: str,
    training: TrainingSets,
    fit: set[str] | None,
) -> IncrementGap:
    """Model ``label``'s increment RMSE on its fitted and held-out training rows (``fit``
    None: every row, as held out); from ``cache`` when its model and trajectories are there
    (each is a prediction of every training row: seconds for an LSTM)."""
    everything = training.of(label)
    key = cache.key(
        {
            "what": "gap",
            "model": trained.keys.get(label),
            "label": label,
            "fit": None if fit is None else sorted(fit),
            "trajectories": [[t.name, trajectory_digest(t)] for t in everything],
        }
    )
    hit = cache.get(key)
    if hit is not None:
        try:
            return IncrementGap(**hit[0]["gap"])
        except (KeyError, TypeError):
            pass
    model = trained.models[label]
    if fit is None:
        gap = IncrementGap(None, increment_rmse(model, everything))
    else:
        held = [t for t in everything if t.name not in fit]
        gap = IncrementGap(
            increment_rmse(model, [t for t in everything if t.name in fit]),
            increment_rmse(model, held) if held else None,
        )
    cache.put(key, {"gap": dataclasses.asdict(gap)})
    return gap


# --------------------------------------------------------------------------------------------
# Test sets
# --------------------------------------------------------------------------------------------
def by_scenario(entries: Sequence[DatasetEntry]) -> dict[str, list[DatasetEntry]]:
    """Entries per scenario (scenarios and sessions sorted)."""
    out: dict[str, list[DatasetEntry]] = {}
    for e in sorted(entries, key=lambda e: e.session):
        out.setdefault(e.scenario, []).append(e)
    return dict(sorted(out.items()))


def depth_key(scenario: str, depth_m: float) -> str:
    """The name of a depth cell: ``s1@0.6``."""
    return f"{scenario}@{depth_m:.1f}"


def comparison_cells(entries: Sequence[DatasetEntry]) -> dict[str, str]:
    """Scenario -> its model-comparison cell, named by the manifest's depths of the scenario's
    comparison trajectories (``s1@0.3``; a range ``s1@11.6-25.0`` when they differ)."""
    depths: dict[str, set[float]] = {}
    for e in entries:
        depths.setdefault(e.scenario, set()).add(round(e.depth_m, 1))
    out = {}
    for sc, ds in sorted(depths.items()):
        lo, hi = min(ds), max(ds)
        out[sc] = depth_key(sc, lo) if lo == hi else f"{sc}@{lo:.1f}-{hi:.1f}"
    return out


@dataclass(frozen=True)
class ScoringSets:
    """The test trajectories, per model-comparison scenario and per depth-study cell, each as
    plain and depth-aware tables."""

    by_scenario: dict[str, list[Trajectory]]
    by_scenario_aware: dict[str, list[Trajectory]]
    depth_plain: dict[str, list[Trajectory]]
    depth_aware: dict[str, list[Trajectory]]
    comparison_cells: dict[str, str]

    @property
    def scenarios(self) -> list[str]:
        return list(self.by_scenario)

    @property
    def comparison(self) -> list[Trajectory]:
        """The model-comparison test trajectories, scenario by scenario."""
        return [t for sc in self.scenarios for t in self.by_scenario[sc]]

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
        return any(find_outages(t) for t in self.all_test)

    def audit(self) -> dict[str, list[str]]:
        """The scoring stages (``test:...``) and the names each scores."""
        out = {
            f"test:model_comparison:{sc}": [t.name for t in g] for sc, g in self.by_scenario.items()
        }
        out |= {f"test:depth_study:{c}": [t.name for t in g] for c, g in self.depth_plain.items()}
        return out


def load_test_sets(
    comp_test: Sequence[DatasetEntry], depth_test: Sequence[DatasetEntry]
) -> ScoringSets:
    """The test tables: model comparison per scenario, the depth study per depth cell."""
    comp = by_scenario(comp_test)
    cells: dict[str, list[DatasetEntry]] = {}
    for e in sorted(depth_test, key=lambda e: (e.depth_m, e.scenario, e.session)):
        cells.setdefault(depth_key(e.scenario, e.depth_m), []).append(e)
    return ScoringSets(
        {sc: load_tables(es, depth_aware=False) for sc, es in comp.items()},
        {sc: load_tables(es, depth_aware=True) for sc, es in comp.items()},
        {c: load_tables(es, depth_aware=False) for c, es in cells.items()},
        {c: load_tables(es, depth_aware=True) for c, es in cells.items()},
        comparison_cells(comp_test),
    )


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


def fix_quality_of(ts: ScoringSets) -> dict[str, dict[str, Any]]:
    """:func:`fix_quality` of every test cell (comparison cells, then depth cells)."""
    return {
        **{ts.comparison_cells[sc]: fix_quality(ts.by_scenario[sc]) for sc in ts.scenarios},
        **{c: fix_quality(group) for c, group in ts.depth_plain.items()},
    }


# --------------------------------------------------------------------------------------------
# Scoring on the test trajectories (Tables 3, 4, 6, 7, improvements, drift)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scores:
    """Tables 3, 4 (before the estimator rows join it), 6, 7, the improvements and the drift,
    and the fused positions the figures draw."""

    propagation: dict[str, dict[str, Any]]
    corrected: dict[str, dict[str, Any]]
    depth_single: dict[str, dict[str, Any]]
    depth_multi: dict[str, dict[str, Any]]
    improvements: dict[str, dict[str, dict[str, Any]]]
    drift: dict[str, Any]
    positions: Positions
    #: Whether the stage was taken from the cache.
    reused: bool = False


def scoring_stage(
    trained: TrainedModels,
    calibrations: Calibrations,
    ts: ScoringSets,
    predictions: Predictions,
    progress: Progress,
    cache: JobCache | None = None,
) -> Scores:
    """Tables 3, 4, 6, 7 and the improvements, on the test trajectories only; with ``cache``,
    taken from an entry with the same models, calibrations, test data and code
    (:mod:`companion.research.job_cache`)."""
    key = None
    if cache is not None:
        key = job_cache.stage_key(
            cache,
            what="scoring",
            model_keys=trained.keys,
            ekf_params=trained.ekf.params,
            calibrations=calibrations,
            training={},
            cells={
                f"{name}:{cell}": group
                for name, sets in (
                    ("plain", ts.by_scenario),
                    ("aware", ts.by_scenario_aware),
                    ("depth_plain", ts.depth_plain),
                    ("depth_aware", ts.depth_aware),
                )
                for cell, group in sets.items()
            },
            settings={"labels": sorted(trained.models), "cells": ts.comparison_cells},
            smoother_params=None,
        )
        got = job_cache.get_stage(cache, key)
        if got is not None:
            try:
                return _scores_from(*got)
            except (KeyError, TypeError, ValueError):
                pass  # an entry of another layout: score afresh
    scores = _score(trained, calibrations, ts, predictions, progress)
    if cache is not None and key is not None:
        job_cache.put_stage(cache, key, *_scores_to(scores))
    return scores


def _scores_to(s: Scores) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    """A :class:`Scores` as a JSON body and arrays (the positions, by index)."""
    arrays: dict[str, FloatArray] = {}
    index = []
    for kind, per in s.positions.items():
        for sc, by_label in per.items():
            for label, pos in by_label.items():
                index.append([kind, sc, label, len(arrays), len(pos)])
                for p in pos:
                    arrays[f"x{len(arrays)}"] = p
    skip = ("positions", "reused")
    body = {f.name: getattr(s, f.name) for f in dataclasses.fields(s) if f.name not in skip}
    return body | {"positions": index, "position_kinds": list(s.positions)}, arrays


def _scores_from(body: dict[str, Any], arrays: dict[str, FloatArray]) -> Scores:
    positions: Positions = {kind: {} for kind in body.pop("position_kinds")}
    for kind, sc, label, first, n in body.pop("positions"):
        pos = [arrays[f"x{first + i}"] for i in range(n)]
        positions.setdefault(kind, {}).setdefault(sc, {})[label] = pos
    return Scores(**body, positions=positions, reused=True)


def _score(
    trained: TrainedModels,
    calibrations: Calibrations,
    ts: ScoringSets,
    predictions: Predictions,
    progress: Progress,
) -> Scores:
    """:func:`scoring_stage`'s work."""
    ekf_params = trained.ekf.params
    scen = ts.scenarios
    n_eval = len(COMPARED) * len(scen) * (1 + len(VARIANTS)) + len(scen)  # bar steps
    bar = progress.bar(n_eval, "test evaluation")

    def predict(label: str, traj: Trajectory) -> Prediction:
        return predictions.of(label, trained.models[label], traj)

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
    everything = ts.comparison
    for label in COMPARED:
        table3[label], table4[label], improvements[label] = {}, {}, {}
        for name, method, latency in VARIANTS:
            params, opts = fusion_setup(calibrations[label][method], latency_compensation=latency)
            improvements[label][name] = {"all": cell(label, everything, params, opts)[0]}
        for sc in scen:
            group = ts.by_scenario[sc]
            table3[label][sc], positions["alpha1"].setdefault(sc, {})[label] = cell(
                label, group, alpha1, faithful
            )
            bar.update(1)
            for name, method, latency in VARIANTS:
                params, opts = fusion_setup(
                    calibrations[label][method], latency_compensation=latency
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
    for label, aware in (
        ("bsmslnn_depth", True),
        ("bsmslnn_multi", False),
        ("bsmslnn_residual_depth", True),
    ):
        if label in trained.models:
            rows.append((label, aware))
    for label, aware in rows:
        params, opts = fusion_setup(calibrations[label]["algorithm1"])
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
    return Scores(
        propagation=table3,
        corrected=table4,
        depth_single={k: depth[k] for k in table6_rows if k in depth},
        depth_multi={k: depth[k] for k in table7_rows if k in depth},
        improvements=improvements,
        drift=drift_table(ts, predict),
        positions=positions,
    )


def drift_table(
    ts: ScoringSets, predict: Callable[[str, Trajectory], Prediction]
) -> dict[str, Any]:
    """Error (m) after 60/120/300 s of pure propagation (alpha = 1) from the reference start.

    Per model and scenario: the RMS over the test trajectories long enough, of the horizontal
    error at the first step at or after each horizon (and how many trajectories reached it).
    Horizons no test trajectory reaches are left out; when none is reached (a short data set
    such as ``--small``), the one horizon is the shortest test trajectory's length in whole
    seconds, and ``horizons_note`` says so.
    """
    trajs = ts.comparison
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


# --------------------------------------------------------------------------------------------
# The outage study and the predictive variance
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OutageStudy:
    """The outage table, and the outage bridge fitted for it (None if the fit failed)."""

    table: dict[str, Any]
    bridge: OutageBridge | None
    audit: AuditStages


def outage_stage(
    trained: TrainedModels, training: TrainingSets, ts: ScoringSets, work: Path
) -> OutageStudy:
    """The outage study (:mod:`companion.research.outages`) on every test trajectory; fits
    the outage velocity model on the comparison training set first (its DVL only) and
    writes it, under dead reckoning, to ``WORK/outage_bridge.npz`` for ``[engine] model``."""
    fitted = training.comparison
    dr = trained.models["dead_reckoning"]
    try:
        velocity = fit_outage_velocity(fitted)
    except EstimatorError as e:
        return OutageStudy({"error": str(e)}, None, {"fit:outage_velocity": []})
    audit = {"fit:outage_velocity": [t.name for t in fitted]}
    bridge = OutageBridge(dr, velocity)
    bridge.save(work / "outage_bridge.npz")
    if not ts.has_outages:
        table = {"outages": 0, "min_outage_s": MIN_OUTAGE_S, "fit": dict(velocity.info)}
        return OutageStudy(table, bridge, audit)
    hold_s = velocity.settings.max_age_s
    rows: dict[str, PropagationModel] = {
        "dead_reckoning": dr,
        "constant_velocity_hold": DeadReckoning(
            dr.feature_names, dataclasses.replace(DeadReckoningSettings(), hold_s=hold_s)
        ),
        "outage_bridge": bridge,
    }
    for label in RESIDUAL:
        if label in trained.models:
            rows[f"outage_bridge:{label}"] = OutageBridge(trained.models[label], velocity)
    table = outage_table(rows, ts.all_test)
    table["fit"] = dict(velocity.info)
    return OutageStudy(table, bridge, audit)


def variance_stage(
    trained: TrainedModels,
    training: TrainingSets,
    calibrations: Calibrations,
    bridge: PropagationModel | None,
    ts: ScoringSets,
    predictions: Predictions,
) -> dict[str, Any]:
    """Each model's predictive variance against the windowed drift
    (:mod:`companion.research.variance`): the factor that makes it honest on held-out
    training trajectories (those the model was not fitted on, each with the prediction its
    calibration scored), and the coverage at 1/2/3 sigma there and on the test trajectories."""
    test = ts.comparison
    cal_method = "adaptive_gated"
    out: dict[str, Any] = {}
    models: dict[str, PropagationModel] = {
        k: trained.models[k] for k in VARIANCE_MODELS if k in trained.models
    }
    if bridge is not None:
        models["outage_bridge"] = bridge
    for label, model in models.items():
        fitted = training.of("dead_reckoning" if label == "outage_bridge" else label)
        preds = [predictions.of(label, model, t) for t in fitted]
        cals = calibrations.get(label, {})
        if label in ("dead_reckoning", "outage_bridge") or cal_method not in cals:
            # nothing learnt from the reference rows: every training trajectory is held out
            held = list(zip(fitted, preds, strict=True))
        else:
            fm = trained.fold_models.get(label)
            held = held_out_runs(cals[cal_method], fitted, preds, None if fm is None else dict(fm))
        k = fit_variance_scale(held)
        tests = [(t, predictions.of(label, model, t)) for t in test]
        out[label] = {
            "scale": k,
            "held_out_trajectories": len(held),
            "held_out_raw": coverage(held),
            "held_out": coverage(held, k) if k is not None else None,
            "test_raw": coverage(tests),
            "test": coverage(tests, k) if k is not None else None,
        }
    return out


# --------------------------------------------------------------------------------------------
# Every estimator beside the bound
# --------------------------------------------------------------------------------------------
#: The audit stage of the bound's parameter file (``--smoother-params``): the training
#: trajectories its file says it was fitted on, before this run.
PARAMS_FILE_STAGE = "tune:smoother_params"


def fitted_on(path: str) -> list[str]:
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


@dataclass(frozen=True)
class EstimatorStudy:
    """The estimator table, the runs the figures draw, and the calibrations the stage fitted
    beyond the calibration stage's (the outage bridge's)."""

    table: dict[str, Any]
    runs: EstimatorRuns
    calibrations: Calibrations
    audit: AuditStages
    #: Whether the stage was taken from the cache (its runs then only the figures' rows).
    reused: bool = False


def estimator_stage(
    cfg: EvalConfig,
    trained: TrainedModels,
    training: TrainingSets,
    calibrations: Calibrations,
    bridge: PropagationModel | None,
    ts: ScoringSets,
    predictions: Predictions,
    work: Path,
    executor: Executor,
    progress: Progress,
    cache: JobCache | None = None,
) -> EstimatorStudy:
    """Every estimator beside the bound on the test cells (:mod:`companion.research.estimators`):
    the scenario cells, ``all`` (both pooled) and the depth cells. With ``cache``, a stage
    whose inputs an entry holds is reused, not run (:mod:`companion.research.job_cache`)."""
    models = trained.models
    audit = Audit()
    added: dict[str, dict[str, CalibrationResult]] = {}
    cells: dict[str, list[Trajectory]] = dict(ts.by_scenario)
    cells["all"] = ts.comparison
    for sc in ts.scenarios:
        cells[ts.comparison_cells[sc]] = ts.by_scenario[sc]
    cells.update(ts.depth_plain)
    key = None
    if cache is not None:
        key = job_cache.stage_key(
            cache,
            model_keys=trained.keys,
            ekf_params=trained.ekf.params,
            calibrations=calibrations,
            training={
                "comparison": training.comparison,
                "multi_depth": training.multi_depth,
                "multi_depth_aware": training.multi_depth_aware,
            },
            cells=cells,
            settings={
                "labels": sorted(models),
                "service_estimator": cfg.service_estimator,
                "model": cfg.model,
                "seed": cfg.train.seed,
                "bridge": bridge is not None,
                "outages": ts.has_outages,
            },
            smoother_params=cfg.smoother_params,
        )
        hit = job_cache.load(cache, key, work)
        if hit is not None:
            return EstimatorStudy(hit.table, hit.runs, hit.added, hit.audit, reused=True)

    def predictor(label: str) -> Callable[[Trajectory], Prediction]:
        return predictions.predictor(label, models[label])

    methods = {name: (method, latency) for name, method, latency in VARIANTS}
    engines = []
    for label, variant in ENGINE_ROWS:
        if label not in models:
            continue
        method, latency = methods[variant]
        engines.append(
            fusion_estimator(
                f"{label}:{variant}",
                calibrations[label][method],
                predictor(label),
                training.of(label),
                latency_compensation=latency,
                model=models[label],
            )
        )
    bound = None
    if cfg.smoother_params is not None:
        bound = load_params(cfg.smoother_params)
        audit.record(PARAMS_FILE_STAGE, fitted_on(cfg.smoother_params))
    ekf_params = trained.ekf.params
    classical = classical_estimators(
        ekf_params,
        predictor("dead_reckoning"),
        training.of("dead_reckoning"),
        bound_params=bound,
        model=models["dead_reckoning"],
    )
    hybrids: list[Estimator] = []
    cal_method = methods["adaptive+gating+latency"][0]
    if bridge is not None and ts.has_outages:
        # The learned outage velocity under every estimator. The fusion estimator's weights are
        # fitted for it as for dead reckoning (same trajectories, folds and seed): its
        # variance grows through an outage, which dead reckoning's noise scales never saw.
        bp = predictions.predictor("outage_bridge", bridge)
        dr_training = training.of("dead_reckoning")
        dr_cal = calibrations["dead_reckoning"][cal_method]
        bridge_cal = calibrate(
            bridge,
            dr_training,
            folds=len(dr_cal.folds),
            seed=cfg.train.seed,
            method=cal_method,
            audit=audit,
            label="outage_bridge",
            predictions=[bp(t) for t in dr_training],
        )
        added["outage_bridge"] = {cal_method: bridge_cal}
        engines.append(
            fusion_estimator(
                "outage_bridge:adaptive+gating+latency",
                bridge_cal,
                bp,
                dr_training,
                latency_compensation=True,
                model=bridge,
            )
        )
        hybrids += hybrid_estimators(
            "outage_bridge", bridge, ekf_params, bp, [(t, bp(t)) for t in dr_training]
        )
    for label in RESIDUAL:
        if label not in models or label not in calibrations:
            continue
        fitted = training.of(label)
        predict = predictor(label)
        fm = trained.fold_models.get(label)
        held = held_out_runs(
            calibrations[label][cal_method],
            fitted,
            [predict(t) for t in fitted],
            None if fm is None else dict(fm),
        )
        inner = getattr(models[label], "inner_kind", None)
        hybrids += hybrid_estimators(
            label, models[label], ekf_params, predict, held, learned_q=inner == "bsmslnn"
        )
    n_traj = len({t.name for g in cells.values() for t in g})
    ests = [classical[0], *engines, *classical[1:-2], *hybrids, *classical[-2:]]
    twin_name = service_twin(cfg.service_estimator, cfg.model)
    twin = next((e for e in ests if e.name == twin_name), None)
    if twin is not None:
        ests.append(service_estimator(twin))
    else:
        why = (
            "the outage rows run only when a test trajectory loses the DVL for 10 s or more"
            if "outage_bridge" in twin_name
            else "this run has no such row"
        )
        log_note(f"evaluate: no service-path row: its study row {twin_name} is absent ({why})")
    bar = progress.bar(len(ests) * n_traj, "estimators and bound")
    table, runs = compare(ests, cells, on_run=lambda: bar.update(1), executor=executor)
    bar.close()
    if twin is not None:
        table["service"] = {"estimator": cfg.service_estimator, "twin": twin_name}
    table["engine_files"] = _engine_files(work, training.of("dead_reckoning"), hybrids)
    if cache is not None and key is not None:
        job_cache.store(cache, key, work, table, runs, added, audit.stages)
    return EstimatorStudy(table, runs, added, audit.stages)


def _engine_files(
    work: Path, fitted: Sequence[Trajectory], hybrids: Sequence[Estimator]
) -> dict[str, dict[str, str]]:
    """Write the parameter file of every hybrid row into the work folder, so that the row
    ``companion run`` can run is a config away: ``{row: {estimator, model, ekf_params |
    smoother_params}}`` (the model file is the one training wrote there)."""
    out: dict[str, dict[str, str]] = {}
    names = [t.name for t in fitted]
    for est in hybrids:
        spec = est.spec
        if spec is None:
            continue
        label = est.name.split("+")[1]
        model = work / f"{label}.npz"
        if not model.exists():
            continue
        stem = est.name.replace("+", "_")
        info = {"row": est.name, "fitted_on": names, "model": model.name}
        if spec.name == "ekf":
            path = save_ekf_params(work / f"{stem}.ekf.json", spec.ekf, info)
            key = "ekf_params"
        else:
            path = save_params(work / f"{stem}.smoother.json", spec.smoother, info)
            key = "smoother_params"
        out[est.name] = {"estimator": spec.name, "model": str(model), key: str(path)}
    return out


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

    Stepper: one ``step(x_row, dt_s)`` per row. Engine: :class:`FusionEstimator` ``step`` plus the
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
    engine = FusionEstimator(model.stepper(), params, FusionOptions(), traj.p0_ne)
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


def timing_stage(
    cfg: EvalConfig,
    trained: TrainedModels,
    calibrations: Calibrations,
    ts: ScoringSets,
    progress: Progress,
) -> dict[str, Any]:
    """Table 5: per-step inference time of every model, measured now, on one thread."""
    first = ts.scenarios[0]
    plain = max(ts.by_scenario[first], key=lambda t: t.n_steps)
    aware = max(ts.by_scenario_aware[first], key=lambda t: t.n_steps)
    labels = [
        lbl
        for lbl in (*COMPARED, "bsmslnn_depth", "bsmslnn_residual_depth")
        if lbl in trained.models
    ]
    out: dict[str, Any] = {}
    bar = progress.bar(len(labels) + 1, "timing")
    with threadpool_limits(1):
        for label in labels:
            traj = aware if MODEL_LABELS[label][1] else plain
            params = calibrations[label]["algorithm1"].params
            out[label] = time_model(trained.models[label], traj, cfg.timing_steps, params)
            bar.update(1)
        t0 = time.perf_counter_ns()
        run_ekf(plain, trained.ekf.params)
        ekf_ns = time.perf_counter_ns() - t0
    bar.update(1)
    bar.close()
    out["ekf"] = {
        "steps": plain.n_steps,
        "trajectory": plain.name,
        "whole_run_mean_ms": ekf_ns / 1e6 / plain.n_steps,
    }
    return out
