"""One run as arrays, one row per INS frame (any rate): model inputs, reference track, fixes.

The table every offline step works on (training labels, calibration, evaluation): built from a
recorded session by :mod:`companion.research.table`, consumed by the models' training, by
:mod:`calib` and by the estimators' whole-run entry points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError
from models.base import FloatArray
from models.label_sources import LABEL_SOURCES

BoolArray = npt.NDArray[np.bool_]

#: The smallest label variance a weight is computed from (m^2): a marginal of 0 is round-off.
MIN_LABEL_VAR_M2 = 1e-6


def _frozen_array(a: object, shape: tuple[int | None, ...], what: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64)  # a copy, so the caller's array may change freely
    if arr.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, arr.shape, strict=True)
    ):
        raise EstimatorError(f"Trajectory.{what} has shape {arr.shape}, expected {shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One run of N steps (one per INS frame), in the local metric frame [north, east] (m).

    ``x`` (N, d): model inputs, columns ``feature_names``. ``dt_s`` (N,): step durations.
    ``truth_ne`` (N, 2): reference (RTK) position after step i, NaN where missing; evaluation
    only. ``p0_ne`` (2,): position before step 0. ``usbl_ne``/``sonar_ne`` (N, 2): fix available
    at step i (NaN where none); ``usbl_var_m2``/``sonar_var_m2`` (N,): its per-axis variance (NaN
    where none or unknown). ``usbl_latency_s``/``sonar_latency_s`` (N,) or None: how long before
    the row that blends it the fix was valid (``t_s[i] - latency`` is its time of validity;
    None = no latency information).
    ``depth_m``: the run's nominal immersion depth (the per-row depth is the ``depth_m`` column
    of ``x`` when present). Arrays are stored as read-only float64 copies.

    ``labels`` says where ``truth_ne`` comes from: ``reference`` (an RTK track, exact enough
    to weigh every row alike; ``truth_var_m2`` None) or ``smoother`` (the post-mission
    smoother's track of this run alone, :mod:`companion.research.smoother_labels`, with its
    per-axis marginal variance ``truth_var_m2`` (N,): the label weight, see
    :func:`pair_weights`).

    Raises EstimatorError if a shape does not match.
    """

    x: FloatArray
    feature_names: tuple[str, ...]
    dt_s: FloatArray
    truth_ne: FloatArray
    p0_ne: FloatArray
    usbl_ne: FloatArray
    sonar_ne: FloatArray
    usbl_var_m2: FloatArray
    sonar_var_m2: FloatArray
    name: str
    depth_m: float = math.nan
    usbl_latency_s: FloatArray | None = None
    sonar_latency_s: FloatArray | None = None
    truth_var_m2: FloatArray | None = None
    labels: str = "reference"

    def __post_init__(self) -> None:
        x = _frozen_array(self.x, (None, None), "x")
        n = x.shape[0]
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "feature_names", tuple(self.feature_names))
        if len(self.feature_names) != x.shape[1]:
            raise EstimatorError(
                f"Trajectory {self.name}: {len(self.feature_names)} feature names for {x.shape[1]} columns"
            )
        for name, shape in (
            ("dt_s", (n,)),
            ("truth_ne", (n, 2)),
            ("p0_ne", (2,)),
            ("usbl_ne", (n, 2)),
            ("sonar_ne", (n, 2)),
            ("usbl_var_m2", (n,)),
            ("sonar_var_m2", (n,)),
        ):
            object.__setattr__(self, name, _frozen_array(getattr(self, name), shape, name))
        if self.labels not in LABEL_SOURCES:
            raise EstimatorError(
                f"Trajectory {self.name}: labels must be one of {LABEL_SOURCES}, got {self.labels!r}"
            )
        for name in ("usbl_latency_s", "sonar_latency_s", "truth_var_m2"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _frozen_array(getattr(self, name), (n,), name))
        if not np.all(np.isfinite(self.dt_s) & (self.dt_s > 0)):
            raise EstimatorError(f"Trajectory {self.name}: dt_s must be finite and > 0")
        if not np.all(np.isfinite(self.p0_ne)):
            raise EstimatorError(f"Trajectory {self.name}: p0_ne must be finite")
        object.__setattr__(self, "depth_m", float(self.depth_m))

    @property
    def n_steps(self) -> int:
        """Number of steps N."""
        return int(self.x.shape[0])

    @property
    def t_s(self) -> FloatArray:
        """Time at the end of each step (s), from 0 before step 0."""
        return np.cumsum(self.dt_s)


def has_fix(ne: FloatArray) -> BoolArray:
    """True at the rows (N, 2) where a fix exists (both coordinates finite)."""
    return np.asarray(np.all(np.isfinite(ne), axis=-1))


def reference_increments(truth_ne: FloatArray, p0_ne: FloatArray) -> FloatArray:
    """Increments (N, 2) that reproduce ``truth_ne`` from ``p0_ne`` (the oracle model)."""
    truth = np.asarray(truth_ne, dtype=np.float64)
    prev = np.vstack([np.asarray(p0_ne, dtype=np.float64)[None, :], truth[:-1]])
    return truth - prev


def position_variances(traj: Trajectory) -> FloatArray | None:
    """(N + 1,) the per-axis label variance of ``[p0, truth_ne...]`` (the positions whose
    differences are the training targets), or None for a reference (every row weighs alike).
    ``p0`` has none (NaN): with labels from a smoother it is a start for propagation, not a
    label, so no target ends at it."""
    if traj.truth_var_m2 is None:
        return None
    v = np.asarray(traj.truth_var_m2, dtype=np.float64)
    return np.concatenate([[np.nan], v])


def pair_weights(var_m2: FloatArray, a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Unnormalised weights ``1 / (var[a] + var[b])`` of targets made from the difference of
    labelled positions ``a`` and ``b``: the inverse variance of that difference when the two
    ends' errors are independent (the smoother gives marginals only, so this is the weight
    that can be computed; it errs towards trusting a short difference too little). NaN where
    either end's variance is."""
    v = np.maximum(np.asarray(var_m2, dtype=np.float64), MIN_LABEL_VAR_M2)
    with np.errstate(invalid="ignore"):
        return np.asarray(1.0 / (v[np.asarray(a)] + v[np.asarray(b)]))


def weight_scale(weights: Sequence[FloatArray | None]) -> float | None:
    """The mean label weight over every row of a training set's parts (what scales them to a
    mean of 1: the losses and the BSsMSLNN priors keep the meaning they have with unweighted
    rows), or None when every part is None (reference labels). Raises EstimatorError when
    only some parts have weights (one training set takes its labels from one source) or a
    weight is not finite and > 0."""
    if all(w is None for w in weights):
        return None
    if any(w is None for w in weights):
        raise EstimatorError(
            "a training set mixes reference and smoother labels; train on one label source"
        )
    flat = np.concatenate(
        [np.asarray(w, dtype=np.float64).ravel() for w in weights if w is not None]
    )
    if flat.size == 0:
        return 1.0
    if not np.all(np.isfinite(flat) & (flat > 0)):
        raise EstimatorError("label weights must be finite and > 0")
    return float(np.mean(flat))


def normalise_weights(weights: list[FloatArray | None]) -> list[FloatArray] | None:
    """The weights of one training set scaled to a mean of 1 over all its rows
    (:func:`weight_scale`), or None for reference labels."""
    scale = weight_scale(weights)
    if scale is None:
        return None
    return [np.asarray(w, dtype=np.float64) / scale for w in weights if w is not None]


def check_row_weights(
    weights: Sequence[npt.ArrayLike], lengths: Sequence[int], what: str
) -> FloatArray:
    """The per-row weights of a training set as one array, checked: one per row of each part
    (``lengths``), finite, >= 0 and not all 0. Raises EstimatorError naming ``what``."""
    if [len(np.asarray(w)) for w in weights] != list(lengths):
        raise EstimatorError(f"{what}: one weight per training row is needed")
    w = (
        np.concatenate([np.asarray(v, dtype=np.float64) for v in weights])
        if len(weights)
        else np.zeros(0)
    )
    if not np.all(np.isfinite(w) & (w >= 0)) or not w.sum() > 0:
        raise EstimatorError(f"{what}: weights must be finite, >= 0 and not all 0")
    return np.asarray(w)
