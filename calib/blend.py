"""The blend rule: Algorithm 1's weights, our options, and the per-step arithmetic they drive.

Faithful form (method.md, Algorithm 1), at a step with a fix::

    obs = beta U + (1 - beta) S          (or the one fix that exists)
    p   = alpha pred + (1 - alpha) obs

What we add (each off by default in :class:`FusionOptions`; all off = the paper):

(a) ``adaptive_alpha``: per axis, ``alpha_t = R / (P + R)`` from the prediction's variance ``P``
    accumulated since the last fix and the fix's variance ``R`` (a Kalman-like gain); with
    ``beta_from_variance`` the two fixes of a step are combined by inverse variance.
(b) ``gating``: a fix whose innovation has ``d2 = sum (z - pred)^2 / (P + R)`` above the
    chi-square quantile (2 dof) of ``gate_probability`` is rejected and counted. After
    ``gate_max_rejections`` gated fixes in a row the next one is taken anyway (reacquired) and
    the prediction's variance is first widened by the squared innovation (:class:`Gate`).
(c) ``latency_compensation``: handled by the online engine (it keeps a state history).

The variance kept with the blended position, for whichever weight is used, assuming increment
and fix errors independent: ``P = alpha^2 P_pre + (1 - alpha)^2 R_obs``.

Why here, below the estimators: calibration (:class:`calib.algorithm1.FixSchedule`) and the
online engine (:class:`companion.fusion.fusion_estimator.FusionEstimator`) must apply the same rule to the
same parameters, so both call these functions; there is no second copy to drift.
Variances are per axis (north, east) in m^2.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from drivers.errors import ConfigError

#: One fix offered to a blend: (north_m, east_m, per-axis variance m^2), variance already scaled.
FixValue = tuple[float, float, float]


class FixKind(enum.Enum):
    """Which low-rate sensor a fix comes from."""

    USBL = "usbl"
    SONAR = "sonar"


class FixReason(enum.Enum):
    """Why a fix was or was not blended."""

    ACCEPTED = "accepted"
    REACQUIRED = "reacquired"  # accepted despite the gate, after too many rejections in a row
    GATED = "gated"  # innovation test failed
    INVALID = "invalid"  # non-finite position
    TOO_OLD = "too_old"  # valid before the history buffer starts
    FUTURE = "future"  # valid after the current step (clock problem)
    NO_STEP = "no_step"  # arrived before the first propagation step


def check_weight(name: str, value: float) -> float:
    """``value`` as a float in [0, 1]; ConfigError naming ``name`` otherwise."""
    v = float(value)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{name} must be in [0, 1], got {value}")
    return v


def chi2_quantile_2dof(probability: float) -> float:
    """The chi-square quantile with 2 degrees of freedom: ``-2 ln(1 - p)`` (exact for 2 dof)."""
    return -2.0 * math.log1p(-probability)


class FixGateSettings:
    """What every estimator's settings share about fixes: the gate and the per-kind scales.

    A mixin of frozen dataclasses that define ``gate_probability``, ``usbl_var_scale`` and
    ``sonar_var_scale`` (:class:`FusionOptions`, the EKF's and the smoothers' parameters).
    """

    __slots__ = ()
    gate_probability: float
    usbl_var_scale: float
    sonar_var_scale: float

    @property
    def gate_d2(self) -> float:
        """Chi-square quantile (2 dof) of ``gate_probability``."""
        return chi2_quantile_2dof(self.gate_probability)

    def var_scale(self, kind: FixKind) -> float:
        """Variance multiplier of one fix kind."""
        return self.usbl_var_scale if kind is FixKind.USBL else self.sonar_var_scale


@dataclass(frozen=True)
class FusionParams:
    """Algorithm 1's fitted weights: ``alpha`` on the prediction, ``beta`` on USBL vs sonar."""

    alpha: float = 1.0
    beta: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", check_weight("alpha", self.alpha))
        object.__setattr__(self, "beta", check_weight("beta", self.beta))


@dataclass(frozen=True)
class FusionOptions(FixGateSettings):
    """Our improvements (all off by default = the paper's Algorithm 1) and the noise settings.

    Variances are per axis: ``default_process_var_m2ps`` (m^2/s) is used when the model gives
    no increment variance, ``lost_process_var_m2ps`` while the model gives no increment at all,
    ``default_fix_var_m2`` for a fix without a usable variance. ``process_noise_scale`` scales
    the model's variances, ``usbl_var_scale``/``sonar_var_scale`` the fixes' variances.
    ``gate_max_rejections``: gated fixes in a row before the next one is taken anyway (0: never).
    ``history_s`` bounds how far back latency compensation reaches (seconds, so it means the
    same at every sensor rate). ``fix_timeout_s``: no
    accepted fix for longer -> the engine's health is ``no_recent_fix``. ``output_var_scale``
    multiplies the *reported* variance only (the blend is unchanged): the consistency
    correction fitted on training folds (mean NEES / 2), 1 when none was fitted. Raises
    ConfigError on a bad value.
    """

    adaptive_alpha: bool = False
    beta_from_variance: bool = False
    gating: bool = False
    latency_compensation: bool = False
    gate_probability: float = 0.999
    gate_max_rejections: int = 5
    process_noise_scale: float = 1.0
    usbl_var_scale: float = 1.0
    sonar_var_scale: float = 1.0
    default_process_var_m2ps: float = 0.01
    lost_process_var_m2ps: float = 1.0
    default_fix_var_m2: float = 1.0
    initial_var_m2: float = 0.0
    history_s: float = 10.0
    fix_timeout_s: float = 30.0
    output_var_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        for name in (
            "process_noise_scale",
            "usbl_var_scale",
            "sonar_var_scale",
            "default_process_var_m2ps",
            "lost_process_var_m2ps",
            "default_fix_var_m2",
            "output_var_scale",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.initial_var_m2) and self.initial_var_m2 >= 0):
            raise ConfigError(f"initial_var_m2 must be >= 0, got {self.initial_var_m2}")
        if self.gate_max_rejections < 0:
            raise ConfigError(f"gate_max_rejections must be >= 0, got {self.gate_max_rejections}")
        if not (math.isfinite(self.history_s) and self.history_s > 0):
            raise ConfigError(f"history_s must be finite and > 0, got {self.history_s}")
        if not (math.isfinite(self.fix_timeout_s) and self.fix_timeout_s > 0):
            raise ConfigError(f"fix_timeout_s must be finite and > 0, got {self.fix_timeout_s}")

    @property
    def faithful(self) -> bool:
        """True when no improvement is switched on (the paper's algorithm)."""
        return not (
            self.adaptive_alpha
            or self.gating
            or self.latency_compensation
            or self.beta_from_variance
        )


class Gate:
    """The innovation gate of one estimator run, with reacquisition after a run of rejections.

    ``enabled`` False accepts everything. :meth:`decide` returns ACCEPTED, GATED (counted in a
    row) or REACQUIRED (the gate refused ``max_rejections`` fixes in a row: the prediction, not
    the fixes, is probably wrong, so this one is taken; the caller widens the prediction's
    variance by the squared innovation before blending).
    """

    __slots__ = ("d2_max", "in_row", "max_rejections")

    def __init__(self, enabled: bool, d2_max: float, max_rejections: int) -> None:
        self.d2_max = d2_max if enabled else math.inf
        self.max_rejections = max_rejections
        self.in_row = 0

    def decide(self, d2: float) -> FixReason:
        """The verdict on a fix with Mahalanobis distance ``d2`` (NaN fails the test)."""
        if not d2 <= self.d2_max:
            if not (self.max_rejections and self.in_row >= self.max_rejections):
                self.in_row += 1
                return FixReason.GATED
            self.in_row = 0
            return FixReason.REACQUIRED
        self.in_row = 0
        return FixReason.ACCEPTED


def innovation_d2(dn: float, de: float, pn: float, pe: float, r: float) -> float:
    """Mahalanobis distance of an innovation (dn, de) with per-axis variances P + R."""
    return dn**2 / (pn + r) + de**2 / (pe + r)


def combine_fixes(
    u: FixValue | None, s: FixValue | None, beta: float, from_variance: bool
) -> FixValue | None:
    """The observation of a step from its USBL and sonar fixes (None when neither exists).

    Both: ``beta`` weighting (the paper), or inverse variance with ``from_variance``; the
    variance of the combination follows from independence.
    """
    if u is None:
        return s
    if s is None:
        return u
    un, ue, ru = u
    sn, se, rs = s
    if from_variance:
        w = rs / (ru + rs)
        return w * un + (1.0 - w) * sn, w * ue + (1.0 - w) * se, ru * rs / (ru + rs)
    return (
        beta * un + (1.0 - beta) * sn,
        beta * ue + (1.0 - beta) * se,
        beta**2 * ru + (1.0 - beta) ** 2 * rs,
    )


def blend(
    xn: float,
    xe: float,
    pn: float,
    pe: float,
    obs: FixValue,
    alpha: float | None,
) -> tuple[float, float, float, float, float, float]:
    """Blend prediction (xn, xe) with variances (pn, pe) and an observation.

    ``alpha`` None: the adaptive per-axis weight ``R / (P + R)``; else the fixed weight.
    Returns (north, east, var_north, var_east, alpha_north, alpha_east).
    """
    on, oe, r = obs
    if alpha is None:
        an, ae = r / (pn + r), r / (pe + r)
    else:
        an = ae = alpha
    return (
        an * xn + (1.0 - an) * on,
        ae * xe + (1.0 - ae) * oe,
        an**2 * pn + (1.0 - an) ** 2 * r,
        ae**2 * pe + (1.0 - ae) ** 2 * r,
        an,
        ae,
    )
