"""The typed result of one evaluation: built once by :mod:`companion.research.evaluate` from
what its stages returned, read by the report's renderers, serialised once to ``report.json``.

The leaves whose shape another module owns stay that module's mappings: a score cell is
:func:`companion.research.pipeline.score`'s dict, the estimator table
:func:`companion.research.estimators.compare`'s, the outage and variance tables those of
:mod:`~companion.research.outages` and :mod:`~companion.research.variance`, a model's training
info its trainer's. :meth:`EvaluationResult.to_json` writes the layout ``report.json`` has always
had (sections named by the paper's table numbers), so readers of old reports keep working.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.calibration import CalibrationResult, calibration_to_dict
from companion.fusion.ekf import EkfParams
from companion.research.settings import TrainSettings

REPORT_FORMAT = "companion-evaluation"
REPORT_VERSION = 1

#: A score cell (:func:`companion.research.pipeline.score`): ``rmse_m``, ``r2``, ...
Score = Mapping[str, Any]
#: model label -> cell name -> score.
ScoreTable = Mapping[str, Mapping[str, Score]]


@dataclass(frozen=True, slots=True)
class MachineInfo:
    """Where the run ran; load averages (1, 5, 15 min) at its start and end, None if unknown."""

    platform: str
    cpu: str
    cpu_count: int | None
    python: str
    packages: Mapping[str, str | None]
    loadavg_start: tuple[float, ...] | None
    loadavg_end: tuple[float, ...] | None


@dataclass(frozen=True, slots=True)
class DatasetSummary:
    """The data set as the run split it: trajectory names and row counts per set."""

    path: str
    preset: str | None
    small: bool | None
    base_seed: int | None
    simulator_version: Any
    simulated: bool
    train_comparison_depths_m: tuple[float, ...]
    depth_study: bool
    trajectories: int
    train_comparison: tuple[str, ...]
    train_multi_depth: tuple[str, ...]
    test_comparison: tuple[str, ...]
    test_depth_study: tuple[str, ...]
    rows_train_comparison: int
    rows_train_multi_depth: int
    rows_test_comparison: int
    rows_test_depth_study: int


@dataclass(frozen=True, slots=True)
class RunConfig:
    """The settings the run used (after :func:`~companion.research.evaluate.adapt_to_data`)."""

    protocol: str
    adapted_to_data: str | None
    train: TrainSettings
    workers: int
    executor: str
    ekf_maxiter: int
    ekf_popsize: int
    timing_steps: int
    smoother_params: str | None
    estimator: str
    depth_control: bool
    #: Where the training sessions' labels came from (``--labels``).
    labels: str = "reference"


@dataclass(frozen=True, slots=True)
class EkfTuning:
    """The EKF's noise, tuned by differential evolution on the training folds."""

    params: EkfParams
    fold_scores_m: tuple[float, ...]
    mean_val_rmse_m: float
    n_evals: int
    seconds: float
    maxiter: int
    popsize: int
    job_seconds: float


@dataclass(frozen=True, slots=True)
class IncrementGap:
    """A model's increment RMSE (m/step) on the rows it was fitted on and on held-out training
    rows (None where there are none)."""

    fit_increment_rmse_m_per_step: float | None
    held_out_increment_rmse_m_per_step: float | None


@dataclass(frozen=True, slots=True)
class Claim:
    """One qualitative claim (an ordering of the paper's, or ours: ``paper`` None), checked."""

    id: str
    claim: str
    paper: bool | None
    ours: bool | None
    detail: str


@dataclass(frozen=True, slots=True)
class Tables:
    """Every table the test trajectories filled (JSON names in brackets)."""

    #: Propagation only, alpha = 1 (``table3``).
    propagation: ScoreTable
    #: Algorithm 1 with the fitted weights, and the estimator rows beside them (``table4``).
    corrected: ScoreTable
    #: Per-step inference time (``table5``): label -> stepper/engine percentiles.
    timing: Mapping[str, Mapping[str, Any]]
    #: Models trained at the comparison depth, at every depth cell (``table6``):
    #: label -> cell -> {"corrected" | "alpha1": score}.
    depth_single: Mapping[str, Mapping[str, Mapping[str, Score]]]
    #: Multi-depth training (``table7``), as ``depth_single``.
    depth_multi: Mapping[str, Mapping[str, Mapping[str, Score]]]
    #: Our fusion variants: label -> variant -> cell -> score.
    improvements: Mapping[str, Mapping[str, Mapping[str, Score]]]
    #: Error after pure propagation (``drift``): horizons and label -> scenario -> horizon.
    drift: Mapping[str, Any]
    #: The outage study (:func:`companion.research.outages.outage_table`).
    outages: Mapping[str, Any]
    #: Predictive variance against the windowed drift, per model.
    variance: Mapping[str, Mapping[str, Any]]
    #: Every estimator beside the bound (:func:`companion.research.estimators.compare`).
    estimators: Mapping[str, Any]

    def to_json(self) -> dict[str, Any]:
        """The ``tables`` section of ``report.json`` (keyed by the paper's table numbers)."""
        return {
            "table3": self.propagation,
            "table4": self.corrected,
            "table6": self.depth_single,
            "table7": self.depth_multi,
            "improvements": self.improvements,
            "drift": self.drift,
            "outages": self.outages,
            "variance": self.variance,
            "estimators": self.estimators,
            "table5": self.timing,
        }


@dataclass(frozen=True, slots=True)
class EvaluationResult:
    """Everything one evaluation measured and wrote; :meth:`to_json` is ``report.json``."""

    created_utc: str
    machine: MachineInfo
    command: str | None
    dataset: DatasetSummary
    config: RunConfig
    #: Stage -> the trajectory names it received (sorted; checked against the test split).
    audit: Mapping[str, Sequence[str]]
    #: Label -> its trainer's info (and ``job_seconds``).
    training: Mapping[str, Mapping[str, Any]]
    generalisation: Mapping[str, IncrementGap]
    ekf: EkfTuning
    #: Label -> method -> fitted fusion weights.
    calibration: Mapping[str, Mapping[str, CalibrationResult]]
    scenarios: tuple[str, ...]
    #: Scenario -> its model-comparison cell (``s1@0.3``).
    comparison_cells: Mapping[str, str]
    #: The comparison cells, then the depth-study cells.
    depth_cells: tuple[str, ...]
    tables: Tables
    #: Cell -> fix kind -> error statistics of the fixes.
    fix_quality: Mapping[str, Mapping[str, Any]]
    paper: Mapping[str, Any]
    orderings: tuple[Claim, ...]
    figures: tuple[str, ...]
    gis: Sequence[str]
    #: ``<stage>_s`` -> wall seconds, and ``total_s``.
    stage_seconds: Mapping[str, float]
    wall_time_s: float
    #: What the run took from the job cache (:mod:`companion.research.job_cache`).
    reuse: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    #: The labels every step used: ``source`` (``--labels``), ``stages`` (stage -> the label
    #: sources of the trajectories it received: ``reference`` for every ``test:`` stage, where
    #: they are scored), ``sessions`` (what the smoother made of each smoother-labelled one).
    labels: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The content of ``report.json``: plain JSON values, NaN and infinity as None."""
        d = {
            "format": REPORT_FORMAT,
            "version": REPORT_VERSION,
            "created_utc": self.created_utc,
            "machine": dataclasses.asdict(self.machine),
            "command": self.command,
            "dataset": dataclasses.asdict(self.dataset),
            "config": dataclasses.asdict(self.config),
            "audit": self.audit,
            "labels": self.labels,
            "training": self.training,
            "generalisation": {k: dataclasses.asdict(g) for k, g in self.generalisation.items()},
            "ekf": dataclasses.asdict(self.ekf),
            "calibration": {
                lbl: {m: _cal_summary(c) for m, c in d.items()}
                for lbl, d in self.calibration.items()
            },
            "scenarios": self.scenarios,
            "comparison_cells": self.comparison_cells,
            "depth_cells": self.depth_cells,
            "tables": self.tables.to_json(),
            "fix_quality": self.fix_quality,
            "paper": self.paper,
            "orderings": [dataclasses.asdict(c) for c in self.orderings],
            "figures": self.figures,
            "gis": self.gis,
            "stages": self.stage_seconds,
            "wall_time_s": self.wall_time_s,
            "reuse": self.reuse,
        }
        out = jsonable(d)
        assert isinstance(out, dict)
        return out


def _cal_summary(c: CalibrationResult) -> dict[str, Any]:
    d = calibration_to_dict(c)
    d.pop("format")
    d.pop("version")
    return d


def jsonable(o: Any) -> Any:
    """``o`` with mappings as dicts of string keys, sequences as lists, numpy scalars as Python
    ones and non-finite floats as None (JSON has no NaN)."""
    if isinstance(o, Mapping):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
