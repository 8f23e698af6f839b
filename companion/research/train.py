"""Train one propagation model on a data set's training trajectories (``companion train``).

``companion train --data DIR --model {dnn,lstm,bsmslnn} [--depth-aware] --out FILE`` reads the
data set's manifest (``companion simulate --preset paper``), takes its training trajectories
(the model-comparison ones; with ``--depth-aware`` every depth, as in the paper's Table 7;
``--depths`` chooses), holds fold 0 of a K-fold split of their names out of fitting (DNN/LSTM
early-stop on it; ``companion calibrate`` fits the fusion weights on it), trains, and writes the
model file ``FILE`` plus ``FILE.train.json`` saying which trajectories were fitted, used for
early stopping and held out. Test trajectories are never read. ``--labels smoother`` takes
every training session's labels from the post-mission smoother of that session alone
(:mod:`companion.research.smoother_labels`): sessions without any reference train a model.
``--data`` may also be a folder of recorded sessions (no ``dataset.json``): every session in
it is a training session.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.research.pipeline import (
    TrainedModel,
    default_training_entries,
    load_labelled,
    read_dataset,
    train_final,
    with_labels,
)
from companion.research.settings import TrainSettings
from drivers.errors import ConfigError, require_extra

TRAINING_FORMAT = "companion-training"
TRAINING_VERSION = 1


def sidecar_path(model_path: str | Path) -> Path:
    """Where the training record of a model file goes: ``FILE.train.json``."""
    p = Path(model_path)
    return p.with_name(p.name + ".train.json")


def parse_depths(text: str | None) -> list[float] | None:
    """``"0.3,0.6"`` -> [0.3, 0.6]; ConfigError on a bad number."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError as e:
        raise ConfigError(f"--depths must be comma-separated metres, got {text!r}") from e


def training_record(
    data: str | Path,
    trained: TrainedModel,
    training_names: list[str],
    settings: TrainSettings,
    depth_aware: bool,
    labels: str = "reference",
    label_sessions: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The ``FILE.train.json`` content (``labels``: the label source; ``label_sessions``: what
    the smoother made of each training session, with smoother labels)."""
    fit = set(trained.fit_names)
    return {
        "format": TRAINING_FORMAT,
        "version": TRAINING_VERSION,
        "data": str(data),
        "kind": trained.model.kind,
        "depth_aware": depth_aware,
        "protocol": "holdout",
        "training": training_names,
        "fit": list(trained.fit_names),
        "early_stopping": list(trained.early_stopping_names),
        "held_out": [n for n in training_names if n not in fit],
        "settings": dataclasses.asdict(settings),
        "info": trained.info,
        "labels": labels,
        "label_sessions": label_sessions or {},
    }


def read_training_record(model_path: str | Path) -> dict[str, Any] | None:
    """The training record beside a model file, or None if there is none.

    Raises ConfigError if it exists but is not one.
    """
    p = sidecar_path(model_path)
    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: unreadable training record ({e})") from e
    if not isinstance(d, dict) or d.get("format") != TRAINING_FORMAT:
        raise ConfigError(f"{p}: not a {TRAINING_FORMAT} file")
    for key in ("training", "fit"):
        if not isinstance(d.get(key), list):
            raise ConfigError(f"{p}: key {key!r} must be a list of trajectory names")
    return d


@dataclass(frozen=True)
class TrainOutcome:
    """What :func:`train_to_file` did: the trained model, its record, and the time it took."""

    trained: TrainedModel
    record: dict[str, Any]
    seconds: float
    #: ``--data`` was a folder of recorded sessions (every one a training session).
    recorded: bool = False


def train_to_file(
    data: str | Path,
    kind: str,
    out: str | Path,
    settings: TrainSettings,
    *,
    depth_aware: bool = False,
    depths: list[float] | None = None,
    progress: bool = False,
    form: str = "paper",
    outage: bool = False,
    labels: str = "reference",
) -> TrainOutcome:
    """``companion train``: fit on the data set's training trajectories, write the model file
    and its training record. Raises ConfigError for a data set that cannot make the folds,
    MissingExtraError for a DNN or LSTM without torch (the ``research`` extra). ``outage``:
    wrap the model with the outage velocity model (:mod:`models.outage`) fitted on the same
    trajectories' DVL; EstimatorError when they hold too few stretches of valid DVL.
    ``labels`` ``smoother``: each training session is labelled by the post-mission smoother
    of that session alone (:mod:`companion.research.smoother_labels`), weighted by its
    variance; the sessions need no reference."""
    if kind in ("dnn", "lstm"):
        require_extra("torch", f"companion train --model {kind}")
    manifest, entries = read_dataset(data)
    chosen = with_labels(default_training_entries(entries, depth_aware, depths), labels)
    if len(chosen) < settings.folds:
        raise ConfigError(
            f"{len(chosen)} training trajectories cannot make {settings.folds} folds; "
            "use fewer --folds"
        )
    t0 = time.perf_counter()
    trajs, label_sessions = load_labelled(chosen, depth_aware=depth_aware, progress=progress)
    trained = train_final(
        kind,
        trajs,
        settings,
        protocol="holdout",
        depth_aware=depth_aware,
        progress=progress,
        form=form,
    )
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if outage:
        from models.outage import OutageBridge, fit_outage_velocity

        bridge = OutageBridge(trained.model, fit_outage_velocity(trajs))
        trained = dataclasses.replace(trained, model=bridge)
    trained.model.save(path)
    record = training_record(
        data,
        trained,
        [e.session for e in chosen],
        settings,
        depth_aware,
        labels=labels,
        label_sessions=label_sessions,
    )
    sidecar_path(path).write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return TrainOutcome(
        trained, record, time.perf_counter() - t0, bool(manifest.get("recorded", False))
    )
