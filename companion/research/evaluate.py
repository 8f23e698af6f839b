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
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from companion.research.executor import make_executor
from companion.research.figures import band_figures, write_figures
from companion.research.gis_out import write_test_tracks
from companion.research.job_cache import JobCache
from companion.research.labels import (
    COMPARED,
    DRIFT_HORIZONS_S,
    ENGINE_ROWS,
    FAITHFUL,
    MODEL_LABELS,
    PAPER,
    RESIDUAL,
    SERVICE_TWINS,
    VARIANCE_MODELS,
    VARIANTS,
    service_twin,
)
from companion.research.orderings import orderings
from companion.research.pipeline import (
    Audit,
    DatasetEntry,
    default_training_entries,
    read_dataset,
    select,
    warm_tables,
    with_labels,
)
from companion.research.report import write_markdown
from companion.research.report_text import training_depths
from companion.research.result import (
    REPORT_FORMAT,
    REPORT_VERSION,
    DatasetSummary,
    EvaluationResult,
    MachineInfo,
    RunConfig,
    Tables,
)
from companion.research.settings import EvalConfig, TrainSettings
from companion.research.stages import (
    PARAMS_FILE_STAGE,
    AuditStages,
    Calibrated,
    Positions,
    Predictions,
    Progress,
    TrainedModels,
    TrainingSets,
    calibration_stage,
    estimator_stage,
    fitted_on,
    fix_quality,
    fix_quality_of,
    load_test_sets,
    load_training_sets,
    log_note,
    outage_stage,
    scoring_stage,
    time_model,
    timing_stage,
    training_stage,
    variance_stage,
)
from drivers.errors import ConfigError, EstimatorError, require_extra

#: Names other modules, tests and benches import from here (the stages and the vocabulary
#: moved to :mod:`~companion.research.stages` and :mod:`~companion.research.labels`).
__all__ = [
    "COMPARED",
    "DRIFT_HORIZONS_S",
    "ENGINE_ROWS",
    "FAITHFUL",
    "MODEL_LABELS",
    "PAPER",
    "REPORT_FORMAT",
    "REPORT_VERSION",
    "RESIDUAL",
    "SERVICE_TWINS",
    "VARIANCE_MODELS",
    "VARIANTS",
    "EvalConfig",
    "EvaluationResult",
    "Positions",
    "TrainSettings",
    "adapt_to_data",
    "fitted_on",
    "fix_quality",
    "run_evaluation",
    "service_twin",
    "time_model",
]


def _machine(load_start: list[float] | None, load_end: list[float] | None) -> MachineInfo:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions: dict[str, str | None] = {}
    for pkg in ("numpy", "scipy", "torch"):
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:
            versions[pkg] = None
    return MachineInfo(
        platform=platform.platform(),
        cpu=cpu,
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        packages=versions,
        loadavg_start=None if load_start is None else tuple(load_start),
        loadavg_end=None if load_end is None else tuple(load_end),
    )


def _loadavg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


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


class _Clock:
    """Wall seconds per stage (``<name>_s``), in the order the stages ran."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[f"{name}_s"] = now - self._t0
        self._t0 = now


def _reuse_summary(
    cache: JobCache, trained: TrainedModels, cal: Calibrated, n_entries: int
) -> dict[str, Any]:
    """What the run took from the cache, for the log and the report's Run section."""
    jobs = trained.jobs
    cals = cal.jobs
    line = (
        f"evaluate: reused from {cache.root} (same data, settings and code): "
        f"{len(trained.reused)} of {len(jobs)} training/tuning jobs, "
        f"{len(cal.reused)} of {len(cals)} calibrations"
        + ("" if cache.enabled else " (--no-cache: nothing read, the cache refreshed)")
    )
    return {
        "enabled": cache.enabled,
        "dir": str(cache.root),
        "key": "sha256 of session file contents, job settings, package version and source",
        "sessions_hashed": len(cache.sessions),
        "trajectories": n_entries,
        "jobs": len(jobs),
        "jobs_reused": list(trained.reused),
        "calibrations": len(cals),
        "calibrations_reused": list(cal.reused),
        "line": line,
    }


def audit_labels(source: str, audit: Audit, training: TrainingSets) -> dict[str, Any]:
    """Which labels each step used (``report.json``'s ``labels``), read from the trajectories
    the run loaded; EstimatorError when a training step received labels other than
    ``source`` (a reference reaching a run asked to train without one)."""
    of = {t.name: t.labels for t in (*training.comparison, *training.multi_depth)}
    stages: dict[str, list[str]] = {}
    for stage, names in audit.as_dict().items():
        if stage.startswith("test:"):
            stages[stage] = ["reference"]
            continue
        if stage == PARAMS_FILE_STAGE:
            # --smoother-params: fitted before this run, on what its file names; not trained
            # here on any label.
            stages[stage] = ["parameter file"]
            continue
        unknown = sorted(n for n in names if n not in of)
        if unknown:
            raise EstimatorError(f"labels: {stage} received {unknown}, not training sessions")
        used = sorted({of[n] for n in names})
        if used and used != [source]:
            raise EstimatorError(f"labels: {stage} received {used} labels, the run asked {source}")
        stages[stage] = used
    return {
        "source": source,
        "stages": stages,
        "sessions": dict(training.label_infos) if source == "smoother" else {},
    }


def run_evaluation(
    data_dir: str | Path,
    report_dir: str | Path,
    config: EvalConfig | None = None,
    *,
    work_dir: str | Path | None = None,
    on_note: Callable[[str], None] | None = None,
) -> EvaluationResult:
    """Run the whole protocol, write the report and return its typed result
    (:meth:`EvaluationResult.to_json` is ``report.json``).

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
    if manifest.get("recorded"):
        raise ConfigError(
            f"{data_dir}: a folder of recorded sessions has no test split; evaluate needs a data "
            "set (dataset.json, e.g. companion simulate --preset paper). Train and calibrate on "
            "the folder with companion train / calibrate --labels smoother (docs/field.md)"
        )
    comp_train = with_labels(default_training_entries(entries, False), cfg.labels)
    multi_train = with_labels(default_training_entries(entries, True), cfg.labels)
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
        (on_note or log_note)(note)
    labels = [
        lbl
        for lbl in MODEL_LABELS
        if (cfg.depth_control or lbl != "bsmslnn_multi")
        and (depth_study or MODEL_LABELS[lbl][2] != "multi_depth")
    ]
    progress = Progress(cfg.progress)
    audit = Audit()
    predictions = Predictions()

    def audited(stages: AuditStages) -> None:
        """Record what a stage handed to a selection step; stop if a test name is there."""
        for stage, names in stages.items():
            audit.record(stage, names)
        audit.check_disjoint(test_names)

    # The stages' jobs run on this executor (local processes or Ray); it is closed however
    # the run ends.
    executor = make_executor(cfg.ray, cfg.workers)
    try:
        clock = _Clock()
        # Training sessions with their labels (the smoother's, made here in parallel), test
        # sessions with their reference.
        warm = {e.session: e for e in entries}
        warm |= {e.session: e for e in multi_train}
        bar = progress.bar(len(warm), "tables" if cfg.labels == "reference" else "tables, labels")
        warm_tables(list(warm.values()), executor=executor, on_done=lambda: bar.update(1))
        bar.close()
        audited({})
        clock.lap("tables")

        cache = JobCache(work / "cache", enabled=cfg.cache)
        trained = training_stage(cfg, labels, sets, work, executor, progress, cache)
        audited(trained.audit)
        clock.lap("training")

        training = load_training_sets(comp_train, multi_train, depth_study)
        cal = calibration_stage(cfg, labels, trained, training, executor, progress, cache)
        reuse = _reuse_summary(cache, trained, cal, len(entries))
        if reuse["jobs_reused"] or reuse["calibrations_reused"]:
            (on_note or log_note)(reuse["line"])
        audited(cal.audit)
        clock.lap("calibration")

        ts = load_test_sets(comp_test, depth_test)
        scores = scoring_stage(trained, cal.calibrations, ts, predictions, progress, cache)
        audited(ts.audit())
        clock.lap("test_scoring")

        outages = outage_stage(trained, training, ts, work)
        audited(outages.audit)
        clock.lap("outages")

        variance = variance_stage(
            trained, training, cal.calibrations, outages.bridge, ts, predictions
        )
        audited({})
        clock.lap("variance")

        est = estimator_stage(
            cfg,
            trained,
            training,
            cal.calibrations,
            outages.bridge,
            ts,
            predictions,
            work,
            executor,
            progress,
            cache,
        )
        reuse["scoring_reused"] = scores.reused
        reuse["estimators_reused"] = est.reused
        if est.reused or scores.reused:
            what = " and ".join(
                w for w, hit in (("test scoring", scores.reused), ("estimator rows", est.reused))
                if hit
            )  # fmt: skip
            (on_note or log_note)(
                f"evaluate: reused the {what} from {cache.root} "
                "(same models, calibrations, test data and code)"
            )
        corrected = dict(scores.corrected)
        for name in ("raw_usbl", "ekf_on_arrival", "gtsam_fixed_lag", "smoother"):
            corrected[name] = {sc: est.table["rows"][name][sc] for sc in (*ts.scenarios, "all")}
        audited(est.audit)
        clock.lap("estimators")

        timing = timing_stage(cfg, trained, cal.calibrations, ts, progress)
        audited({})
        clock.lap("timing")
        label_audit = audit_labels(cfg.labels, audit, training)

        tables = Tables(
            propagation=scores.propagation,
            corrected=corrected,
            timing=timing,
            depth_single=scores.depth_single,
            depth_multi=scores.depth_multi,
            improvements=scores.improvements,
            drift=scores.drift,
            outages=outages.table,
            variance=variance,
            estimators=est.table,
        )
        scenarios = tuple(ts.scenarios)
        depth_cells = (*(ts.comparison_cells[sc] for sc in scenarios), *ts.depth_plain)
        trained_at = training_depths(
            sorted({round(e.depth_m, 1) for e in comp_train}), ts.comparison_cells
        )
        claims = orderings(
            tables,
            scenarios,
            depth_cells,
            ts.comparison_cells,
            trained_at,
            PAPER["table5_budget_ms"],
        )
        figures: list[str] = []
        if cfg.figures:
            figures = write_figures(
                report, scenarios, depth_cells, tables, trained_at, ts.by_scenario, scores.positions
            )
            figures += band_figures(report, scenarios, est.table, ts.by_scenario, est.runs)
        clock.lap("figures")
        gis = write_test_tracks(
            report,
            ts.by_scenario,
            scores.positions["corrected"],
            {e.session: e.path for e in comp_test},
        )
        stage_seconds = dict(clock.seconds)
        stage_seconds["total_s"] = time.perf_counter() - started
        result = EvaluationResult(
            created_utc=started_utc,
            machine=_machine(load_start, _loadavg()),
            command=(
                " ".join(["companion", "evaluate", *sys.argv[2:]])
                if sys.argv[1:2] == ["evaluate"]
                else None
            ),
            dataset=DatasetSummary(
                path=str(data_dir),
                preset=manifest.get("preset"),
                small=manifest.get("small"),
                base_seed=manifest.get("base_seed"),
                simulator_version=manifest.get("simulator_version"),
                simulated=manifest.get("simulator_version") is not None,
                train_comparison_depths_m=tuple(sorted({round(e.depth_m, 1) for e in comp_train})),
                depth_study=depth_study,
                trajectories=len(entries),
                train_comparison=tuple(e.session for e in comp_train),
                train_multi_depth=tuple(e.session for e in multi_train) if depth_study else (),
                test_comparison=tuple(e.session for e in comp_test),
                test_depth_study=tuple(e.session for e in depth_test),
                rows_train_comparison=sum(t.n_steps for t in training.comparison),
                rows_train_multi_depth=sum(t.n_steps for t in training.multi_depth),
                rows_test_comparison=sum(t.n_steps for t in ts.comparison),
                rows_test_depth_study=sum(t.n_steps for v in ts.depth_plain.values() for t in v),
            ),
            config=RunConfig(
                protocol=cfg.protocol,
                adapted_to_data=note,
                train=cfg.train,
                workers=cfg.workers,
                executor=executor.name,
                ekf_maxiter=cfg.ekf_maxiter,
                ekf_popsize=cfg.ekf_popsize,
                timing_steps=cfg.timing_steps,
                smoother_params=cfg.smoother_params,
                estimator=cfg.service_estimator,
                depth_control=cfg.depth_control,
                labels=cfg.labels,
            ),
            audit=audit.as_dict(),
            training=trained.info,
            generalisation=cal.generalisation,
            ekf=trained.ekf,
            calibration={**cal.calibrations, **est.calibrations},
            scenarios=scenarios,
            comparison_cells=ts.comparison_cells,
            depth_cells=depth_cells,
            tables=tables,
            fix_quality=fix_quality_of(ts),
            paper=PAPER,
            orderings=claims,
            figures=tuple(figures),
            gis=gis,
            stage_seconds=stage_seconds,
            wall_time_s=stage_seconds["total_s"],
            reuse=reuse,
            labels=label_audit,
        )
        (report / "report.json").write_text(
            json.dumps(result.to_json(), indent=1, sort_keys=True) + "\n", encoding="utf-8"
        )
        write_markdown(report, result)
        return result
    finally:
        executor.close()
