"""Fit the fusion weights of a trained model by K-fold cross-validation over training trajectories.

``companion calibrate --data DIR --model FILE --folds K --out FILE`` fits Algorithm 1's alpha and
beta (``--method algorithm1``, the paper) or our adaptive weight's noise scales (``adaptive``,
``adaptive_gated``) by differential evolution, minimising the mean validation RMSE over K folds.
For a learned model the folds are made of the training trajectories it was *not* fitted on
(read from ``FILE.train.json`` written by ``companion train``), so every score comes from
increments the model predicts out of sample; dead reckoning uses every training trajectory.
Test trajectories are never read. The output is the fusion file of ``companion replay``.
``--labels smoother`` scores the folds against each session's own smoother track (the default
for a model trained with ``--labels smoother``), so no reference is needed.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from calib.calibration import CalibrationResult, save_calibration
from companion.research.pipeline import (
    calibrate,
    calibration_trajectories,
    default_training_entries,
    load_labelled,
    read_dataset,
    with_labels,
)
from companion.research.settings import FITTED_KINDS, TrainSettings
from companion.research.train import read_training_record
from drivers.errors import ConfigError
from models.base import DEPTH_FEATURE


@dataclass(frozen=True)
class CalibrateOutcome:
    """What :func:`calibrate_to_file` fitted, on how many trajectories and folds."""

    result: CalibrationResult
    trajectories: int
    folds: int
    labels: str = "reference"


def calibrate_to_file(
    data: str | Path,
    model_path: str | Path,
    out: str | Path,
    *,
    folds: int = 5,
    seed: int = 0,
    method: str = "algorithm1",
    depths: list[float] | None = None,
    labels: str | None = None,
    progress: bool = False,
) -> CalibrateOutcome:
    """``companion calibrate``: fit, write the fusion file (warnings on stderr).

    ``labels``: what the validation folds are scored against, ``reference`` or ``smoother``
    (each session's own smoother track); None: the model's training record's, else
    ``reference``. ``progress``: a bar over the sessions' tables (and labels).

    Raises ConfigError when the model's training record names trajectories the data set does
    not have, or the chosen trajectories include test ones.
    """
    from models.registry import load_model

    model = load_model(model_path)
    depth_aware = DEPTH_FEATURE in model.feature_names
    _, entries = read_dataset(data)
    record = read_training_record(model_path)
    if record is not None:
        by = {e.session: e for e in entries}
        missing = [n for n in record["training"] if n not in by]
        if missing:
            raise ConfigError(f"{model_path}: trained on trajectories not in {data}: {missing}")
        chosen = [by[n] for n in record["training"]]
        fit_names = list(record["fit"])
    else:
        chosen = default_training_entries(entries, depth_aware, depths)
        fit_names = []
        if model.kind in FITTED_KINDS:
            print(
                f"warning: no {model_path}.train.json; calibrating on every training trajectory, "
                "some of which the model was probably fitted on (alpha will come out too high)",
                file=sys.stderr,
            )
    test = [e.session for e in chosen if e.split != "train"]
    if test:
        raise ConfigError(f"refusing to calibrate on test trajectories {test}")
    if labels is None:
        labels = str(record.get("labels", "reference")) if record is not None else "reference"
    if model.kind in FITTED_KINDS and fit_names:
        # Only the trajectories the model was not fitted on are scored (and, with smoother
        # labels, smoothed): the others are not even decoded.
        fitted = set(fit_names)
        chosen = [e for e in chosen if e.session not in fitted]
    chosen = with_labels(chosen, labels)
    settings = TrainSettings(folds=folds, seed=seed)
    trajs, _ = load_labelled(chosen, depth_aware=depth_aware, progress=progress)
    cal_set, k = calibration_trajectories(model.kind, trajs, fit_names, settings, "holdout")
    if k < folds:
        print(f"note: {len(cal_set)} calibration trajectories, so {k} folds", file=sys.stderr)
    result = calibrate(model, cal_set, folds=k, seed=seed, method=method)
    save_calibration(result, out)
    return CalibrateOutcome(result, len(cal_set), k, labels)
