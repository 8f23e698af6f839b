"""The one online-estimator protocol: what the service, replay and the evaluation drive.

Three estimators implement it (``[engine] estimator``):

* ``fusion`` — :class:`companion.fusion.fusion_estimator.FusionEstimator`: a propagation model's increments
  accumulated and blended with the fixes (the paper's Algorithm 1 and our options);
* ``ekf`` — :class:`companion.fusion.ekf_online.EkfEstimator`: the error-state EKF with DVL scale
  and heading states, fixes at their time of validity;
* ``fixed_lag`` — :class:`companion.fusion.fixed_lag.FixedLagEstimator`: the GTSAM fixed-lag
  smoother (iSAM2) over a propagation model's increments.

Per INS row: :meth:`OnlineEstimator.step` once with the model input row and the step's
duration ``dt_s``, then :meth:`OnlineEstimator.fix` for each fix that arrived during the step
(with its time of validity: the estimator attaches it to that past step when it can,
:mod:`companion.fusion.delayed`), then :attr:`OnlineEstimator.estimate`: the position, its
covariance and a health. A row with a NaN the propagation needs is a lost step (the position
is held and its variance grows), never an exception; bad fixes are rejected and counted.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from calib.blend import FixKind, FixReason
from companion.fusion.names import ESTIMATORS
from models.base import FloatArray

__all__ = [
    "ESTIMATORS",
    "Estimate",
    "EstimateSource",
    "EstimatorFactory",
    "FixDecision",
    "Health",
    "OnlineEstimator",
    "check_estimator_name",
    "finite_pair",
    "health_of",
]


class EstimateSource(enum.Enum):
    """What produced the current position."""

    PROPAGATED = "propagated"
    FIXED = "fixed"  # at least one fix was blended at this step
    HELD = "held"  # the model gave no increment; position held


class Health(enum.Enum):
    """Navigation health for the bridge (worst condition wins)."""

    OK = "ok"
    NO_RECENT_FIX = "no_recent_fix"
    PROPAGATION_LOST = "propagation_lost"


def health_of(lost: bool, t_s: float, t_last_fix_s: float, fix_timeout_s: float) -> Health:
    """The health rule every estimator shares: a lost step, then a fix older than the timeout."""
    if lost:
        return Health.PROPAGATION_LOST
    if t_s - t_last_fix_s > fix_timeout_s:
        return Health.NO_RECENT_FIX
    return Health.OK


@dataclass(frozen=True)
class Estimate:
    """The estimate after one step (and the fixes blended into it).

    ``variance_ne_m2``: per-axis variance (north, east) in m^2 and ``cov_ne_m2`` the
    north/east covariance (0 for the fusion estimator, whose axes are independent): what the
    estimator reports, already times its output scale. ``alpha_ne``: the weight kept on the
    prediction at this step (1 where nothing was blended; the fusion estimator's, 1 for the
    others).
    """

    step: int
    t_s: float
    north_m: float
    east_m: float
    variance_ne_m2: tuple[float, float]
    alpha_ne: tuple[float, float]
    source: EstimateSource
    health: Health
    cov_ne_m2: float = 0.0

    @property
    def covariance_ne_m2(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The 2x2 north/east covariance (m^2)."""
        vn, ve = self.variance_ne_m2
        c = self.cov_ne_m2
        return ((vn, c), (c, ve))


@dataclass(frozen=True)
class FixDecision:
    """What an estimator's ``fix`` did with one fix.

    ``valid_step``: the step it was attached to (the newest when it was not); ``mahalanobis_d2``
    NaN when no innovation was formed; ``gate_d2`` inf without gating; ``var_m2`` the per-axis
    variance used; ``var_assumed``: the fix had no usable variance and the default was used.
    """

    kind: FixKind
    accepted: bool
    reason: FixReason
    valid_step: int
    mahalanobis_d2: float
    gate_d2: float
    var_m2: float
    var_assumed: bool
    estimate: Estimate


@runtime_checkable
class OnlineEstimator(Protocol):
    """An online navigation estimator (module docstring)."""

    #: One of :data:`ESTIMATORS`.
    name: str

    def step(self, x_row: FloatArray, dt_s: float) -> Estimate:
        """Propagate one step of ``dt_s`` seconds with the model input row ``x_row``; the
        estimate after it. Raises EstimatorError if ``dt_s`` is not finite and > 0."""
        ...

    def fix(
        self,
        kind: FixKind | str,
        ne: Sequence[float] | FloatArray,
        var_m2: float,
        *,
        valid_time_s: float | None = None,
    ) -> FixDecision:
        """Offer one absolute fix [north_m, east_m] with per-axis variance ``var_m2`` (m^2),
        valid at ``valid_time_s`` (None: now). Never raises on a bad fix."""
        ...

    @property
    def estimate(self) -> Estimate:
        """The current estimate (after the latest step and its fixes)."""
        ...

    @property
    def counts(self) -> dict[str, int]:
        """Fix decisions so far, keyed ``"<kind>_<reason>"``."""
        ...


#: Builds an estimator: (start position [north_m, east_m], its per-axis variance m^2 -- None:
#: the estimator's own initial variance, NaN: a fix without an accuracy --, start time s)
#: -> estimator (:func:`companion.fusion.select.make_factory`).
EstimatorFactory = Callable[[tuple[float, float], float | None, float], OnlineEstimator]


def check_estimator_name(name: str) -> str:
    """``name`` if it is one of :data:`ESTIMATORS`; ValueError naming the choices otherwise."""
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")
    return name


def finite_pair(ne: Sequence[float] | FloatArray) -> tuple[float, float] | None:
    """``(north, east)`` as floats if ``ne`` is two finite numbers, else None."""
    try:
        values = [float(v) for v in ne]
    except (TypeError, ValueError, OverflowError):
        return None
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        return None
    return values[0], values[1]
