"""Building blocks of the paper pipeline: split, tables, training, calibration, scoring, replay.

Used by ``companion train`` / ``calibrate`` / ``evaluate`` (:mod:`companion.research.train`,
:mod:`companion.research.calibrate`, :mod:`companion.research.evaluate`) and by the replay command
(:func:`replay_with_model`). docs/evaluation.md describes the protocol.

The split is the data set's (``dataset.json``, trajectory level). Every function here that
trains, early-stops, calibrates or tunes receives a list of trajectories and nothing else, so
the test trajectories can only reach it if a caller passes them; :class:`Audit` records which
trajectory names each step received, and :meth:`Audit.check_disjoint` refuses a run where a
test name reached one of them.

Training data of a trajectory: inputs ``x`` and targets ``reference_increments(truth, p0)``.
Rows whose target is not finite (reference gap) are not labelled: they split the trajectory
into labelled runs (LSTM windows never cross a gap; a run restarts the window padding) and,
for BSsMSLNN, enter as the unlabelled rows of its semi-supervised gate.

Selection (docs/evaluation.md): fold 0 of :func:`calib.alpha_beta.kfold_trajectories` over the
training names is the selection fold. DNN/LSTM are fitted on the other folds and early-stop on
it; their input/target standardisation comes from the fitted rows only (inside the training
functions). In the ``holdout`` protocol BSsMSLNN is fitted on the other folds too, and the
fusion weights of every learned model are cross-validated over the selection fold's
trajectories, which it never saw; in the ``kfold`` protocol one model per fold scores that
fold (:func:`train_fold_models`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from threadpoolctl import threadpool_limits

from calib.algorithm1 import algorithm1_vectorized
from calib.alpha_beta import fit_adaptive, fit_alpha_beta
from calib.blend import FusionOptions, FusionParams
from calib.calibration import CalibrationResult, load_calibration
from calib.folds import Fold, kfold_trajectories
from calib.metrics import r2, rmse
from companion.fusion.fusion_estimator import replay_trajectory
from companion.research.executor import Executor, LocalExecutor
from companion.research.settings import (
    CALIBRATION_METHODS,
    FITTED_KINDS,
    FORMS,
    LABEL_SOURCES,
    LEARNED_KINDS,
    PROPAGATION_KINDS,
    PROTOCOLS,
    TrainSettings,
)
from companion.sim.dataset import load_dataset
from drivers.errors import ConfigError, EstimatorError
from models.base import DEPTH_FEATURE, FloatArray, Prediction, PropagationModel, feature_names
from models.dead_reckoning import DeadReckoning
from models.dnn import DnnModel, DriftTrainingHistory, TrainingHistory
from models.lstm import LstmModel
from models.rates import rate_of
from models.trajectory import (
    Trajectory,
    normalise_weights,
    pair_weights,
    position_variances,
    reference_increments,
)

#: log10 bounds of the sonar variance scale fitted by the adaptive methods. Wider than
#: calib's default (-2, 2): the simulated sonar fixes report ~0.2 m but are ~1 m off (0.8 s
#: latency), and the fit sat at the default upper bound.
SONAR_SCALE_BOUNDS: tuple[float, float] = (-2.0, 4.0)

T = TypeVar("T")


# --------------------------------------------------------------------------------------------
# Data set and split
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetEntry:
    """One trajectory of a data set manifest (``path`` is its session directory).

    ``labels``: where its training labels come from (``reference``: its RTK track;
    ``smoother``: :mod:`companion.research.smoother_labels`). ``recorded``: a session of a
    folder of recorded sessions (no ``dataset.json``), which is never written to (no table
    cache in it).
    """

    session: str
    path: Path
    scenario: str
    depth_m: float
    split: str
    purpose: str
    labels: str = "reference"
    recorded: bool = False


def with_labels(entries: Iterable[DatasetEntry], labels: str) -> list[DatasetEntry]:
    """Training ``entries`` labelled from ``labels``. Raises ConfigError on an unknown source,
    and refuses to label a test entry from the smoother (test sessions are never smoothed
    for training)."""
    if labels not in LABEL_SOURCES:
        raise ConfigError(f"--labels must be one of {', '.join(LABEL_SOURCES)}, got {labels!r}")
    out = []
    for e in entries:
        if labels == "smoother" and e.split != "train":
            raise ConfigError(
                f"{e.session} is a test trajectory: test sessions are never smoothed for training"
            )
        out.append(dataclasses.replace(e, labels=labels))
    return out


def recorded_sessions(root: Path) -> list[DatasetEntry]:
    """A folder of recorded sessions as training entries (split ``train``, purpose
    ``model_comparison``, scenario ``field``, depth unknown): ``companion train --data
    sessions/`` on one's own dives. Each subdirectory with a ``manifest.json`` is a session."""
    entries = [
        DatasetEntry(
            session=d.name,
            path=d,
            scenario="field",
            depth_m=math.nan,
            split="train",
            purpose="model_comparison",
            recorded=True,
        )
        for d in sorted(root.iterdir())
        if d.is_dir() and (d / "manifest.json").is_file()
    ]
    return entries


def read_dataset(data_dir: str | Path) -> tuple[dict[str, Any], list[DatasetEntry]]:
    """The manifest and its trajectories; ConfigError on a malformed or incomplete data set.

    A directory without ``dataset.json`` whose subdirectories are recorded sessions is read
    as a data set of training sessions (:func:`recorded_sessions`; the manifest returned is
    ``{"recorded": true}``)."""
    root = Path(data_dir)
    if root.is_dir() and not (root / "dataset.json").exists():
        found = recorded_sessions(root)
        if found:
            return {"format": "recorded-sessions", "recorded": True}, found
        if (root / "manifest.json").is_file():
            raise ConfigError(
                f"{root} is one recorded session; --data takes the folder that holds the "
                "sessions (or a data set with dataset.json)"
            )
        raise ConfigError(
            f"{root}: neither a data set (no dataset.json) nor a folder of recorded sessions "
            "(no subfolder with a manifest.json)"
        )
    manifest = load_dataset(root)
    base = root if root.is_dir() else root.parent
    raw = manifest.get("trajectories")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{root}: the manifest lists no trajectories")
    entries: list[DatasetEntry] = []
    for i, t in enumerate(raw):
        try:
            entry = DatasetEntry(
                session=str(t["session"]),
                path=base / str(t["session"]),
                scenario=str(t["scenario"]),
                depth_m=float(t["depth_m"]),
                split=str(t["split"]),
                purpose=str(t["purpose"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"{root}: trajectory {i} of the manifest is malformed ({e})") from e
        if entry.split not in ("train", "test"):
            raise ConfigError(f"{root}: trajectory {entry.session} has split {entry.split!r}")
        if not entry.path.is_dir():
            raise ConfigError(f"{root}: session directory {entry.path} is missing")
        entries.append(entry)
    names = [e.session for e in entries]
    if len(set(names)) != len(names):
        raise ConfigError(f"{root}: session names in the manifest repeat")
    return manifest, entries


def select(
    entries: Iterable[DatasetEntry],
    *,
    split: str,
    purposes: Sequence[str] | None = None,
    depths_m: Sequence[float] | None = None,
    scenario: str | None = None,
) -> list[DatasetEntry]:
    """Entries of one split, optionally restricted to purposes, depths (to 1 mm) and a scenario."""
    out = []
    for e in entries:
        if e.split != split:
            continue
        if purposes is not None and e.purpose not in purposes:
            continue
        if depths_m is not None and not any(abs(e.depth_m - d) < 1e-3 for d in depths_m):
            continue
        if scenario is not None and e.scenario != scenario:
            continue
        out.append(e)
    return out


def default_training_entries(
    entries: Sequence[DatasetEntry], depth_aware: bool, depths_m: Sequence[float] | None = None
) -> list[DatasetEntry]:
    """Training trajectories of a model: the model-comparison ones (0.3 m in the paper preset),
    or, for the depth-aware model, every training trajectory (multi-depth training, Table 7).
    ``depths_m`` overrides both. Raises ConfigError if none is left."""
    if depths_m is not None:
        chosen = select(entries, split="train", depths_m=depths_m)
    elif depth_aware:
        chosen = select(entries, split="train")
    else:
        chosen = select(entries, split="train", purposes=("model_comparison",))
    if not chosen:
        train = [e for e in entries if e.split == "train"]
        have = sorted(
            {
                f"{e.purpose}@{e.depth_m:.1f}" if math.isfinite(e.depth_m) else "recorded sessions"
                for e in train
            }
        )
        want = (
            f"depths {', '.join(f'{d:g}' for d in depths_m)} m"
            if depths_m is not None
            else ("any" if depth_aware else "purpose model_comparison")
        )
        raise ConfigError(
            f"the data set has no training trajectories for {want}: it has {len(train)} "
            f"training trajectories ({', '.join(have) or 'none'}); choose --depths among "
            "those, or simulate a data set with them (companion simulate --preset paper)"
        )
    return chosen


def without_depth(traj: Trajectory) -> Trajectory:
    """The plain table from a depth-aware one (the depth column is the last; rows are the same:
    :func:`companion.research.table.build_table` appends it after choosing the rows)."""
    if tuple(traj.feature_names) != feature_names(True):
        raise EstimatorError(f"{traj.name}: not a depth-aware table")
    return dataclasses.replace(traj, x=traj.x[:, :-1], feature_names=feature_names(False))


def _depth_aware_first(
    load: Callable[[bool], tuple[Trajectory, T]], depth_aware: bool
) -> tuple[Trajectory, T]:
    """One table, decoded once: ``load(True)``'s depth-aware table, the plain one derived from
    it; a session without depth frames (SessionError) falls back to ``load(False)`` unless a
    depth-aware table was asked for."""
    from drivers.errors import SessionError

    try:
        traj, extra = load(True)
    except SessionError:
        if depth_aware:
            raise
        return load(False)
    return (traj if depth_aware else without_depth(traj)), extra


def _load_one(entry: DatasetEntry, depth_aware: bool) -> Trajectory:
    """One table (:func:`_depth_aware_first`, cached in the session directory). Labels from
    the entry's source: its reference, or the smoother's track of it (training entries only);
    a recorded session is decoded each time, never written to."""
    from companion.research.table import build_table, cached_table

    if entry.labels == "smoother":
        return _smoother_one(entry, depth_aware)[0]
    if entry.recorded:
        return build_table(
            entry.path, depth_aware=depth_aware, name=entry.session, nominal_depth_m=entry.depth_m
        )[0]
    return _depth_aware_first(
        lambda d: cached_table(
            entry.path, depth_aware=d, name=entry.session, nominal_depth_m=entry.depth_m
        ),
        depth_aware,
    )[0]


def _smoother_one(entry: DatasetEntry, depth_aware: bool) -> tuple[Trajectory, dict[str, Any]]:
    """The smoother-labelled table of a training entry (:func:`_depth_aware_first`) and what
    the smoother made of it."""
    from companion.research.smoother_labels import cached_label_session
    from drivers.errors import SessionError

    if entry.split != "train":
        raise EstimatorError(
            f"{entry.session} is a test trajectory: test sessions are never smoothed for training"
        )
    try:
        traj, info = _depth_aware_first(
            lambda d: cached_label_session(
                entry.path,
                depth_aware=d,
                name=entry.session,
                nominal_depth_m=entry.depth_m,
                cache=not entry.recorded,
            ),
            depth_aware,
        )
    except (SessionError, EstimatorError) as e:
        if not entry.recorded:
            raise
        raise type(e)(
            f"{e} (session {entry.session} of the folder cannot be labelled: move it out of "
            "the folder to train on the others)"
        ) from e
    return traj, info.as_dict()


def load_labelled(
    entries: Sequence[DatasetEntry], *, depth_aware: bool, progress: bool = False
) -> tuple[list[Trajectory], dict[str, dict[str, Any]]]:
    """:func:`load_tables`, with what the smoother made of each smoother-labelled entry
    (session -> :class:`companion.research.smoother_labels.LabelInfo` as a dict).
    ``progress``: a bar over the sessions (decoding and smoothing a recorded dive takes
    seconds per minute of dive)."""
    from tqdm import tqdm

    trajs: list[Trajectory] = []
    infos: dict[str, dict[str, Any]] = {}
    smoothing = any(e.labels == "smoother" for e in entries)
    bar = tqdm(
        entries,
        desc="tables, smoother labels" if smoothing else "tables",
        unit="session",
        disable=not progress,
    )
    for e in bar:
        if e.labels == "smoother":
            t, info = _smoother_one(e, depth_aware)
            infos[e.session] = info
        else:
            t = _load_one(e, depth_aware)
        trajs.append(t)
    return trajs, infos


def _load_job(entry: DatasetEntry) -> str:
    _load_one(entry, True)
    return entry.session


def warm_tables(
    entries: Sequence[DatasetEntry],
    workers: int = 1,
    on_done: Callable[[], None] | None = None,
    *,
    executor: Executor | None = None,
) -> None:
    """Build (or find) the cached tables of ``entries`` (in the session directories: a
    shared path for a cluster), on ``executor`` (default: ``workers`` local processes)."""
    ex = executor if executor is not None else LocalExecutor(workers)
    ex.map(
        _load_job,
        list(entries),
        names=[f"table {e.session}" for e in entries],
        on_done=None if on_done is None else (lambda _i: on_done()),
    )


def load_tables(entries: Sequence[DatasetEntry], *, depth_aware: bool) -> list[Trajectory]:
    """The aligned tables (one row per INS sample) of these entries (cached in the session directories)."""
    return [_load_one(e, depth_aware) for e in entries]


# --------------------------------------------------------------------------------------------
# Audit of what each step received
# --------------------------------------------------------------------------------------------
@dataclass
class Audit:
    """Which trajectory names every selection step received (stage -> names).

    Stages starting with ``test:`` are evaluations on the test split; every other stage is a
    training, early-stopping, calibration or tuning step and must never see a test name.
    """

    stages: dict[str, list[str]] = field(default_factory=dict)

    def record(self, stage: str, trajectories: Iterable[Trajectory | str]) -> None:
        """Add the names of ``trajectories`` to ``stage``."""
        names = [t if isinstance(t, str) else t.name for t in trajectories]
        self.stages.setdefault(stage, [])
        self.stages[stage].extend(n for n in names if n not in self.stages[stage])

    def check_disjoint(self, test_names: Iterable[str]) -> None:
        """Raise EstimatorError if a test name reached a non-test stage."""
        test = set(test_names)
        for stage, names in self.stages.items():
            if stage.startswith("test:"):
                continue
            leaked = sorted(test.intersection(names))
            if leaked:
                raise EstimatorError(f"split leak: test trajectories {leaked} reached {stage}")

    def as_dict(self) -> dict[str, list[str]]:
        """JSON form (sorted names per stage)."""
        return {k: sorted(v) for k, v in sorted(self.stages.items())}


def _audit(audit: Audit | None, stage: str, trajectories: Iterable[Trajectory | str]) -> None:
    if audit is not None:
        audit.record(stage, trajectories)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def labelled_runs(
    traj: Trajectory, period_s: float | None = None
) -> tuple[list[FloatArray], list[FloatArray], FloatArray]:
    """Contiguous runs of labelled rows (inputs, reference increments) and the unlabelled rows.

    A row is labelled when its target ``reference_increments(truth, p0)`` and its inputs are
    finite. Runs of a single row are dropped (no LSTM context; negligible for the others).
    ``period_s``: the training step ``T`` the model's increments are per (default: this
    trajectory's median step); each target is the reference increment over its own step times
    ``T / dt_s``, so a step that was longer or shorter than ``T`` (jitter, another rate) teaches
    the per-``T`` increment, as :mod:`models.rates` serves it.
    """
    xs, ys, _, unl = labelled_runs_weighted(traj, period_s)
    return xs, ys, unl


def labelled_runs_weighted(
    traj: Trajectory, period_s: float | None = None
) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray] | None, FloatArray]:
    """:func:`labelled_runs` with each run's unnormalised label weights (None for reference
    labels): ``1 / (var[i - 1] + var[i])`` of the two labelled positions an increment is the
    difference of (:func:`models.trajectory.pair_weights`)."""
    period = float(np.median(traj.dt_s)) if period_s is None else float(period_s)
    y = reference_increments(traj.truth_ne, traj.p0_ne) * (period / traj.dt_s)[:, None]
    ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(traj.x), axis=1)
    var = position_variances(traj)
    w_all = None
    if var is not None:
        idx = np.arange(traj.n_steps)
        w_all = pair_weights(var, idx, idx + 1)
        ok &= np.isfinite(w_all)
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    ws: list[FloatArray] = []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if stop - start >= 2:
            xs.append(np.asarray(traj.x[start:stop]))
            ys.append(np.asarray(y[start:stop]))
            if w_all is not None:
                ws.append(np.asarray(w_all[start:stop]))
    unl = traj.x[~ok & np.all(np.isfinite(traj.x), axis=1)]
    return xs, ys, (ws if w_all is not None else None), np.asarray(unl)


def _stack_runs(
    trajectories: Sequence[Trajectory], period_s: float
) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray], list[FloatArray] | None]:
    """Every trajectory's labelled runs, unlabelled rows and label weights (normalised over
    the whole set; None with reference labels)."""
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    unl: list[FloatArray] = []
    ws: list[FloatArray | None] = []
    for t in trajectories:
        a, b, w, u = labelled_runs_weighted(t, period_s)
        xs.extend(a)
        ys.extend(b)
        ws.extend(w if w is not None else [None] * len(a))
        if len(u):
            unl.append(u)
    if not xs:
        raise EstimatorError(
            "no labelled training rows (the trajectories have no reference: train with "
            "--labels smoother to label them from their own smoother track)"
        )
    return xs, ys, unl, normalise_weights(ws)


#: A window model's training trajectories may differ from their pooled rate by this share.
RATE_TOLERANCE = 0.1


def training_rate(trajectories: Sequence[Trajectory], *, one_rate: bool) -> float:
    """The rate (Hz) of training rows: 1 / the median step over every trajectory. With
    ``one_rate`` (a model whose window or state spans rows), every trajectory must be within
    :data:`RATE_TOLERANCE` of it: EstimatorError naming the ones that are not."""
    rate = rate_of(np.concatenate([t.dt_s for t in trajectories]))
    if one_rate:
        off = [
            f"{t.name} {rate_of(t.dt_s):.3g} Hz"
            for t in trajectories
            if abs(rate_of(t.dt_s) / rate - 1.0) > RATE_TOLERANCE
        ]
        if off:
            raise EstimatorError(
                f"training rows at {rate:.3g} Hz, but {', '.join(off)}: a model with memory "
                "is trained on one rate (train on sessions recorded at the same INS rate)"
            )
    return rate


def _check_features(trajectories: Sequence[Trajectory], depth_aware: bool) -> tuple[str, ...]:
    names = feature_names(depth_aware)
    for t in trajectories:
        if tuple(t.feature_names) != names:
            raise EstimatorError(
                f"trajectory {t.name} has columns {t.feature_names}, the model needs {names}"
            )
    return names


def selection_fold(names: Sequence[str], settings: TrainSettings) -> Fold:
    """Fold 0 of the training names: ``fit`` trains, ``validation`` is the selection fold
    (early stopping; and, in the holdout protocol, the fusion weights of learned models)."""
    return kfold_trajectories(names, settings.folds, settings.seed)[0]


@dataclass(frozen=True)
class TrainedModel:
    """A fitted model, what it was fitted and early-stopped on, and a summary of the run."""

    model: PropagationModel
    fit_names: tuple[str, ...]
    early_stopping_names: tuple[str, ...]
    seconds: float
    info: dict[str, Any]


def train_model(
    kind: str,
    trajectories: Sequence[Trajectory],
    settings: TrainSettings,
    *,
    depth_aware: bool = False,
    early_stopping: Sequence[Trajectory] | None = None,
    progress: bool = False,
    audit: Audit | None = None,
    label: str | None = None,
    form: str = "paper",
) -> TrainedModel:
    """Train one propagation model on ``trajectories`` (all of them are fitted on).

    ``form`` ``paper``: the paper's models. DNN/LSTM early-stop on ``early_stopping``
    (required for them); BSsMSLNN stops on its ELBO and uses the rows without a reference as
    unlabelled rows; dead reckoning has nothing to fit. ``form`` ``residual``: the
    physics-informed form (:mod:`models.residual`), every learned kind selecting on
    ``early_stopping`` (required). Runs with one BLAS thread (threadpoolctl). Raises
    ConfigError for an unknown kind or form, EstimatorError on unusable data.
    """
    if kind not in PROPAGATION_KINDS:
        raise ConfigError(f"unknown model kind {kind!r}; known: {', '.join(PROPAGATION_KINDS)}")
    if form not in FORMS:
        raise ConfigError(f"unknown model form {form!r}; known: {', '.join(FORMS)}")
    names = _check_features(trajectories, depth_aware)
    tag = label or kind
    _audit(audit, f"train:{tag}", trajectories)
    t0 = time.perf_counter()
    info: dict[str, Any] = {"kind": kind, "depth_aware": depth_aware, "form": form}
    es_names: tuple[str, ...] = ()
    model: PropagationModel
    if form == "residual" and kind in LEARNED_KINDS:
        if not early_stopping:
            raise ConfigError(f"{kind} residual: model selection needs held-out trajectories")
        _check_features(early_stopping, depth_aware)
        _audit(audit, f"early_stopping:{tag}", early_stopping)
        with threadpool_limits(1):
            model, extra = _train_residual(
                kind, trajectories, early_stopping, names, settings, depth_aware, progress
            )
        info |= extra
        seconds = time.perf_counter() - t0
        info["seconds"] = seconds
        info["fit_trajectories"] = len(trajectories)
        info["fit_rows"] = int(sum(t.n_steps for t in trajectories))
        es = tuple(t.name for t in early_stopping)
        return TrainedModel(model, tuple(t.name for t in trajectories), es, seconds, info)
    rate = training_rate(trajectories, one_rate=kind == "lstm")
    info["rate_hz"] = rate
    period = 1.0 / rate
    with threadpool_limits(1):
        if kind == "dead_reckoning":
            model = DeadReckoning(names)
        elif kind in ("dnn", "lstm"):
            if not early_stopping:
                raise ConfigError(f"{kind}: early stopping needs held-out training trajectories")
            _check_features(early_stopping, depth_aware)
            _audit(audit, f"early_stopping:{tag}", early_stopping)
            es_names = tuple(t.name for t in early_stopping)
            xs, ys, _, ws = _stack_runs(trajectories, period)
            vx, vy, _, _ = _stack_runs(early_stopping, period)
            from models.train_torch import train_dnn, train_lstm

            fn = train_dnn if kind == "dnn" else train_lstm
            m = fn(
                xs,
                ys,
                vx,
                vy,
                names,
                max_epochs=settings.max_epochs,
                patience=settings.patience,
                batch_size=settings.batch_size,
                lr=settings.lr,
                seed=settings.seed,
                progress=progress,
                rate_hz=rate,
                min_improvement=settings.min_improvement,
                train_w=ws,
            )
            h = m.history
            if isinstance(h, TrainingHistory):
                info |= {
                    "epochs_run": h.epochs_run,
                    "best_epoch": h.best_epoch,
                    "stopped_early": h.stopped_early,
                    "best_val_rmse_m_per_step": h.best_val_rmse_m_per_step,
                    "baseline_val_rmse_m_per_step": h.baseline_val_rmse_m_per_step,
                }
            model = m
        else:
            from models.bsmslnn import TrainingSettings, train_bsmslnn

            xs, ys, unl, ws = _stack_runs(trajectories, period)
            b = train_bsmslnn(
                xs,
                ys,
                names,
                unlabelled_x=unl or None,
                label_weights=ws,
                progress=progress,
                settings=TrainingSettings(
                    max_iter=settings.bsmslnn_max_iter,
                    tol=settings.bsmslnn_tol,
                    lambda_u=settings.lambda_u,
                    seed=settings.seed,
                    rate_hz=rate,
                ),
            )
            info |= {
                "iterations": b.n_iter,
                "converged": b.converged,
                "experts": b.n_experts,
                "elbo_final": b.elbo_final,
                "unlabelled_rows": int(sum(len(u) for u in unl)),
            }
            model = b
    seconds = time.perf_counter() - t0
    info["seconds"] = seconds
    info["fit_trajectories"] = len(trajectories)
    info["fit_rows"] = int(sum(t.n_steps for t in trajectories))
    return TrainedModel(model, tuple(t.name for t in trajectories), es_names, seconds, info)


def _train_residual(
    kind: str,
    fit: Sequence[Trajectory],
    held: Sequence[Trajectory],
    names: tuple[str, ...],
    settings: TrainSettings,
    depth_aware: bool,
    progress: bool,
) -> tuple[PropagationModel, dict[str, Any]]:
    """One residual model (docs/bsmslnn.md "residual form", models/residual.py)."""
    from models.bsmslnn import BsmslnnModel, TrainingSettings
    from models.residual import (
        ResidualModel,
        correction_scale_mps,
        effect_of,
        prepare_trajectory,
        residual_feature_names,
        train_residual_bsmslnn,
    )

    fit_in = [prepare_trajectory(t, depth_aware=depth_aware) for t in fit]
    held_in = [prepare_trajectory(t, depth_aware=depth_aware) for t in held]
    rf = residual_feature_names(depth_aware)
    rate = training_rate(fit, one_rate=kind == "lstm")
    info: dict[str, Any] = {"rate_hz": rate}
    inner: BsmslnnModel | DnnModel | LstmModel
    if kind == "bsmslnn":
        mixture = train_residual_bsmslnn(
            fit_in,
            held_in,
            rf,
            progress=progress,
            settings=TrainingSettings(
                max_iter=settings.residual_bsmslnn_max_iter,
                lr=settings.residual_bsmslnn_lr,
                hidden=settings.residual_bsmslnn_hidden,
                lambda_u=settings.lambda_u,
                seed=settings.seed,
                rate_hz=rate,
            ),
        )
        effect = effect_of(mixture)
        info |= {
            "iterations": mixture.n_iter,
            "experts": mixture.n_experts,
            "selected_iteration": mixture.settings.get("selected_iteration"),
            "dive_effect_mean": list(effect),
            "dive_effect_std": mixture.settings.get("effect_std"),
        }
        inner = mixture
    else:
        from models.train_torch import train_residual

        effect = (0.0, 0.0)
        net = train_residual(
            kind,
            fit_in,
            held_in,
            rf,
            out_std_mps=correction_scale_mps(fit_in),
            max_epochs=settings.max_epochs,
            patience=settings.residual_patience,
            lr=settings.lr,
            seed=settings.seed,
            progress=progress,
        )
        h = net.history
        if isinstance(h, DriftTrainingHistory):
            info |= {
                "epochs_run": h.epochs_run,
                "best_epoch": h.best_epoch,
                "stopped_early": h.stopped_early,
                "best_val_drift_rms_mps": h.best_val_drift_rms_mps,
                "dead_reckoning_val_drift_rms_mps": h.dead_reckoning_val_drift_rms_mps,
            }
        inner = net
    model = ResidualModel(inner, names, depth_aware=depth_aware, effect=effect)
    return model, info


def train_final(
    kind: str,
    training: Sequence[Trajectory],
    settings: TrainSettings,
    *,
    protocol: str = "holdout",
    depth_aware: bool = False,
    progress: bool = False,
    audit: Audit | None = None,
    label: str | None = None,
    form: str = "paper",
) -> TrainedModel:
    """The model used on the test set.

    DNN/LSTM: fitted on ``fit`` of :func:`selection_fold` and early-stopped on its
    ``validation`` (in both protocols; this is also fold model 0 of :func:`train_fold_models`).
    BSsMSLNN: on ``fit`` too in the holdout protocol (its selection fold stays out-of-sample
    for the fusion weights), on every training trajectory in the kfold protocol. Dead
    reckoning has nothing to fit. Raises ConfigError on an unknown protocol.
    """
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    selects = kind != "bsmslnn" or form == "residual"  # needs held-out trajectories
    if kind in LEARNED_KINDS and (selects or protocol == "holdout"):
        fold = selection_fold([t.name for t in training], settings)
        by = {t.name: t for t in training}
        return train_model(
            kind,
            [by[n] for n in fold.fit],
            settings,
            depth_aware=depth_aware,
            early_stopping=[by[n] for n in fold.validation] if selects else None,
            progress=progress,
            audit=audit,
            label=label,
            form=form,
        )
    return train_model(
        kind,
        training,
        settings,
        depth_aware=depth_aware,
        progress=progress,
        audit=audit,
        label=label,
    )


def train_fold_models(
    kind: str,
    training: Sequence[Trajectory],
    settings: TrainSettings,
    *,
    depth_aware: bool = False,
    progress: bool = False,
    audit: Audit | None = None,
    label: str | None = None,
    only: Iterable[int] | None = None,
    form: str = "paper",
) -> dict[int, PropagationModel]:
    """One model per K-fold fold of ``training`` (the kfold protocol's out-of-fold models).

    Model k is fitted on fold k's ``fit`` trajectories; DNN/LSTM early-stop on fold k's held-out
    trajectories (training data; the epoch choice sees the fold its alpha score comes from).
    ``only``: train just these folds (e.g. not fold 0 of DNN/LSTM: that is the final model).
    """
    by = {t.name: t for t in training}
    folds = kfold_trajectories(list(by), settings.folds, settings.seed)
    wanted = set(only) if only is not None else {f.index for f in folds}
    out: dict[int, PropagationModel] = {}
    tag = label or kind
    for f in folds:
        if f.index not in wanted:
            continue
        held = [by[n] for n in f.validation]
        tm = train_model(
            kind,
            [by[n] for n in f.fit],
            settings,
            depth_aware=depth_aware,
            early_stopping=held if kind in ("dnn", "lstm") or form == "residual" else None,
            progress=progress,
            audit=audit,
            label=f"{tag}:fold{f.index}",
            form=form,
        )
        out[f.index] = tm.model
    return out


def calibration_trajectories(
    kind: str,
    training: Sequence[Trajectory],
    fit_names: Iterable[str],
    settings: TrainSettings,
    protocol: str,
) -> tuple[list[Trajectory], int]:
    """The trajectories the fusion weights of a model are fitted on, and the number of folds.

    Holdout protocol, learned model: the training trajectories the model was not fitted on
    (its selection fold), ``min(K, their number)`` folds; ConfigError if fewer than 2 (use
    more training trajectories, fewer folds or the kfold protocol). Otherwise (dead reckoning,
    or the kfold protocol with per-fold models): every training trajectory, K folds.
    """
    if protocol == "holdout" and kind in FITTED_KINDS:
        seen = set(fit_names)
        held = [t for t in training if t.name not in seen]
        if len(held) < 2:
            raise ConfigError(
                f"{kind}: {len(held)} training trajectory(ies) held out of fitting; the holdout "
                "protocol needs at least 2 to cross-validate the fusion weights (use more "
                "training trajectories or fewer --folds; evaluate also takes --protocol kfold)"
            )
        return held, min(settings.folds, len(held))
    return list(training), settings.folds


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------
def method_options(method: str) -> FusionOptions:
    """The fusion options a calibration method fits (all off for ``algorithm1``)."""
    if method == "algorithm1":
        return FusionOptions()
    if method == "adaptive":
        return FusionOptions(adaptive_alpha=True, beta_from_variance=True)
    if method == "adaptive_gated":
        return FusionOptions(adaptive_alpha=True, beta_from_variance=True, gating=True)
    raise ConfigError(f"unknown calibration method {method!r}; known: {CALIBRATION_METHODS}")


def calibrate(
    model: PropagationModel,
    training: Sequence[Trajectory],
    *,
    folds: int,
    seed: int,
    method: str = "algorithm1",
    fold_models: dict[int, PropagationModel] | None = None,
    audit: Audit | None = None,
    label: str | None = None,
    predictions: Sequence[Prediction] | None = None,
) -> CalibrationResult:
    """Fit the fusion weights of ``model`` by K-fold CV over the training trajectories.

    ``method``: ``algorithm1`` (alpha, beta: the paper), ``adaptive`` or ``adaptive_gated``
    (the noise scales of our adaptive weight); then the reported covariance's scale
    (``options.output_var_scale``, :func:`fit_output_scale` on the folds' held-out
    trajectories: the weights do not change). Each fold's held-out trajectories are scored
    with ``model``'s increments, or with ``fold_models[fold]``'s when given (strict protocol).
    ``predictions`` (one per trajectory) saves recomputing ``model``'s. The adaptive methods
    search the sonar variance scale in :data:`SONAR_SCALE_BOUNDS`. Raises ConfigError on a bad
    method or split.
    """
    opts = method_options(method)
    if not any(np.any(np.all(np.isfinite(t.truth_ne), axis=1)) for t in training):
        raise ConfigError(
            f"calibrate: none of the {len(training)} calibration trajectories has a labelled "
            "row to score the folds against (no reference in them: use --labels smoother)"
        )
    _audit(audit, f"calibrate:{label or model.kind}:{method}", training)
    preds = (
        list(predictions)
        if predictions is not None
        else [model.predict(t.x, t.dt_s) for t in training]
    )
    if len(preds) != len(training):
        raise EstimatorError("calibrate: one prediction per trajectory is needed")
    data = list(zip(training, preds, strict=True))
    per_fold: Callable[[Fold, Trajectory], Prediction] | None = None
    if fold_models is not None:
        cache: dict[tuple[int, str], Prediction] = {}

        def per_fold(fold: Fold, traj: Trajectory) -> Prediction:
            key = (fold.index, traj.name)
            if key not in cache:
                cache[key] = fold_models[fold.index].predict(traj.x, traj.dt_s)
            return cache[key]

    with threadpool_limits(1):
        if method == "algorithm1":
            cal = fit_alpha_beta(data, folds, seed, increments_for_fold=per_fold, options=opts)
        else:
            cal = fit_adaptive(
                data,
                folds,
                seed,
                increments_for_fold=per_fold,
                options=opts,
                log10_sonar_scale_bounds=SONAR_SCALE_BOUNDS,
            )
    # What the engine reports must be honest on data the weights were not fitted on: the
    # covariance scale comes from the folds' held-out trajectories (fit_output_scale).
    runs = held_out_runs(cal, training, preds, fold_models)
    return dataclasses.replace(cal, options=fit_output_scale(runs, cal.params, cal.options))


def held_out_runs(
    calibration: CalibrationResult,
    training: Sequence[Trajectory],
    predictions: Sequence[Prediction],
    fold_models: dict[int, PropagationModel] | None = None,
) -> list[tuple[Trajectory, Prediction]]:
    """Every held-out trajectory of a calibration's folds with the predictions it was scored
    with there (its fold model's when ``fold_models`` is given): out-of-sample runs for
    anything fitted after the weights."""
    by_name = {t.name: (t, p) for t, p in zip(training, predictions, strict=True)}
    out = []
    for fold in calibration.folds:
        for name in fold.validation:
            traj, pred = by_name[name]
            if fold_models is not None:
                pred = fold_models[fold.index].predict(traj.x, traj.dt_s)
            out.append((traj, pred))
    return out


def engine_nees(
    runs: Sequence[tuple[Trajectory, Prediction | FloatArray]],
    params: FusionParams,
    options: FusionOptions,
) -> tuple[float, int]:
    """Mean NEES (2-D, per-axis variances) of the online engine's reported covariance on
    ``runs``, and the number of reference rows it is over (NaN, 0 without any)."""
    total, rows = 0.0, 0
    for traj, pred in runs:
        fr = replay_trajectory(traj, pred, params, options)
        ok = np.all(np.isfinite(traj.truth_ne), axis=1)
        ok &= np.all(np.isfinite(fr.variance_ne_m2) & (fr.variance_ne_m2 > 0), axis=1)
        e2 = (fr.positions_ne_m[ok] - traj.truth_ne[ok]) ** 2
        total += float(np.sum(e2 / fr.variance_ne_m2[ok]))
        rows += int(ok.sum())
    return (total / rows if rows else math.nan), rows


def fit_output_scale(
    runs: Sequence[tuple[Trajectory, Prediction | FloatArray]],
    params: FusionParams,
    options: FusionOptions,
) -> FusionOptions:
    """``options`` with ``output_var_scale`` set so that the engine's mean NEES on ``runs``
    (training trajectories it was not fitted on: :func:`held_out_runs`) is 2, the value of an
    honest 2-D covariance. The blend itself does not change, only what is reported."""
    base = dataclasses.replace(options, output_var_scale=1.0)
    mean, rows = engine_nees(runs, params, base)
    if not rows or not math.isfinite(mean) or mean <= 0:
        return base
    return dataclasses.replace(base, output_var_scale=mean / 2.0)


def fusion_setup(
    calibration: CalibrationResult, *, latency_compensation: bool = False
) -> tuple[FusionParams, FusionOptions]:
    """Engine parameters and options of a calibration (optionally with latency compensation)."""
    opts = calibration.options
    if latency_compensation:
        opts = dataclasses.replace(opts, latency_compensation=True)
    return calibration.params, opts


def fuse(
    traj: Trajectory,
    prediction: Prediction | FloatArray,
    params: FusionParams,
    options: FusionOptions | None = None,
) -> FloatArray:
    """Fused positions (N, 2): Algorithm 1 (vectorised) when faithful, else the online engine."""
    o = options if options is not None else FusionOptions()
    inc = prediction.increment_m if isinstance(prediction, Prediction) else prediction
    if o.faithful:
        return algorithm1_vectorized(
            inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, params.alpha, params.beta
        )
    return replay_trajectory(traj, prediction, params, o).positions_ne_m


# --------------------------------------------------------------------------------------------
# Scores
# --------------------------------------------------------------------------------------------
def score(runs: Sequence[tuple[Trajectory, FloatArray]]) -> dict[str, Any]:
    """RMSE (m) and R^2 of estimates against the reference, pooled over trajectories.

    Pooled RMSE: ``sqrt(sum of squared 2-D errors / rows)`` over all reference rows. Pooled
    R^2: ``1 - sum SS_res / sum SS_tot``, each trajectory's ``SS_tot`` about its own mean (so
    trajectories far apart do not inflate it); per trajectory it is :func:`calib.metrics.r2`.
    Raises EstimatorError as :func:`calib.metrics.rmse` does.
    """
    if not runs:
        raise EstimatorError("score: no trajectories")
    sse = sst = 0.0
    n = 0
    per: list[dict[str, Any]] = []
    for traj, est in runs:
        ok = np.all(np.isfinite(traj.truth_ne), axis=1)
        e_rmse = rmse(est, traj.truth_ne)
        t = traj.truth_ne[ok]
        res = float(np.sum((np.asarray(est)[ok] - t) ** 2))
        tot = float(np.sum((t - t.mean(axis=0)) ** 2))
        sse += res
        sst += tot
        n += int(ok.sum())
        per.append(
            {
                "trajectory": traj.name,
                "rows": int(ok.sum()),
                "rmse_m": e_rmse,
                "r2": r2(est, traj.truth_ne) if tot > 0 else math.nan,
                "final_error_m": float(np.linalg.norm(np.asarray(est)[ok][-1] - t[-1])),
            }
        )
    return {
        "rmse_m": math.sqrt(sse / n),
        "r2": 1.0 - sse / sst if sst > 0 else math.nan,
        "rows": n,
        "per_trajectory": per,
    }


def increment_rmse(model: PropagationModel, trajectories: Sequence[Trajectory]) -> float:
    """RMS of the 2-D increment error (m per step) over the labelled rows of ``trajectories``."""
    sse = 0.0
    n = 0
    for t in trajectories:
        y = reference_increments(t.truth_ne, t.p0_ne)
        inc = model.predict(t.x, t.dt_s).increment_m
        ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(inc), axis=1)
        sse += float(np.sum((inc[ok] - y[ok]) ** 2))
        n += int(ok.sum())
    return math.sqrt(sse / n) if n else math.nan


# --------------------------------------------------------------------------------------------
# Replay of one session with a model and a fusion file
# --------------------------------------------------------------------------------------------
def replay_with_model(
    session: str | Path, model_path: str | Path, fusion_path: str | Path
) -> dict[str, Any]:
    """Run a recorded session through a model and the fusion estimator; score it if it can be.

    The session is decoded through the drivers (:func:`companion.research.table.build_table`, not
    cached: a recorded session is never written to), the model's increments are fused with the
    calibration file's weights and options (what the bridge would have sent, fixes at their
    arrival), and, when the session has an RTK reference, RMSE (m) and R^2 are returned for the
    fused track and for propagation alone (alpha = 1). Returns a JSON-serialisable dict with
    ``has_reference``; ``rmse_m``/``r2`` are None without one. Raises SessionError,
    EstimatorError or ConfigError from the pieces (unreadable session, model or fusion file).
    """
    from companion.research.table import build_table
    from models.registry import load_model

    model = load_model(model_path)
    cal = load_calibration(fusion_path)
    depth_aware = DEPTH_FEATURE in model.feature_names
    traj, stats = build_table(session, depth_aware=depth_aware)
    if tuple(traj.feature_names) != tuple(model.feature_names):
        raise EstimatorError(
            f"model {model_path} takes {model.feature_names}, session gives {traj.feature_names}"
        )
    model.check_rate(rate_of(traj.dt_s))
    pred = model.predict(traj.x, traj.dt_s)
    params, options = fusion_setup(cal)
    run = replay_trajectory(traj, pred, params, options)
    ok = np.all(np.isfinite(traj.truth_ne), axis=1)
    out: dict[str, Any] = {
        "session": str(session),
        "model": str(model_path),
        "model_kind": model.kind,
        "fusion": str(fusion_path),
        "method": cal.method,
        "alpha": cal.alpha,
        "beta": cal.beta,
        "steps": traj.n_steps,
        "usbl_fixes": stats.usbl_fixes,
        "sonar_fixes": stats.sonar_fixes,
        "fix_decisions": run.counts,
        "has_reference": bool(ok.sum() >= 2),
        "reference_rows": int(ok.sum()),
        "rmse_m": None,
        "r2": None,
        "rmse_alpha1_m": None,
        "r2_alpha1": None,
    }
    if out["has_reference"]:
        prop = fuse(traj, pred, FusionParams(1.0, 0.5))
        fused = score([(traj, run.positions_ne_m)])
        alone = score([(traj, prop)])
        out |= {
            "rmse_m": fused["rmse_m"],
            "r2": fused["r2"],
            "rmse_alpha1_m": alone["rmse_m"],
            "r2_alpha1": alone["r2"],
        }
    return out


def format_replay(result: dict[str, Any]) -> str:
    """One line for the replay command from :func:`replay_with_model`'s dict."""
    head = (
        f"{result['session']}: {result['model_kind']} + {result['method']} fusion, "
        f"{result['steps']} steps, {result['usbl_fixes']} USBL / {result['sonar_fixes']} sonar fixes"
    )
    if not result["has_reference"]:
        return head + "; no reference in the session, nothing to score"
    return (
        head
        + f"; RMSE {result['rmse_m']:.3f} m, R^2 {result['r2']:.4f} "
        + f"(alpha = 1: RMSE {result['rmse_alpha1_m']:.3f} m, R^2 {result['r2_alpha1']:.4f})"
    )
