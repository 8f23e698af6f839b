"""Continuous output: a fix's correction reaches the autopilot over the following ticks.

The engine's estimate ``x`` jumps at every blended fix by its correction ``d`` (the estimate
after the step's fixes minus the estimate before them). Sent as it is, every USBL fix would be a
step of the vehicle's external position, which ArduPilot's EKF follows and the position
controller fights. What is sent instead is::

    y_k = x_k - r_k            r_k = a_k (r_{k-1} + d_k)        a_k = exp(-dt_k / tau)

``r`` is the part of the corrections not applied yet: a correction reaches the output as a
first-order lag of time constant ``tau`` (``engine.correction_tau_s``, default 1 s: 63 % after
1 s, 95 % after 3 s; 0 sends it at once). The error of ``y`` is the estimator's error minus
``r``; ``r`` is known exactly, so with the estimator's covariance ``P`` the mean squared error
matrix of what is sent is::

    P_y = P + r r^T

and that is the covariance sent: the sigma always covers the not yet applied correction. Over
an interval ``dt`` the output moves by the vehicle's motion plus ``(1 - a) |r + d|`` while the
sent sigma is at least ``|r_k| = a |r + d|``: the correction's share of a step is below the sent
sigma whenever ``a >= 1/2``, i.e. ``tau >= 1.44 dt`` (0.14 s for outputs at 10 Hz).

When the jump is the truth the correction is sent at once as a deliberate reset
(``NavSolution.reset``: VISION_POSITION_ESTIMATE's reset_counter is bumped and ArduPilot
resets its position to ours): at the start, at the first fix after an outage (no fix for the
engine's ``fix_timeout_s``), at a fix the gate re-acquired after rejecting a run of them (the
engine's own statement that its prediction had gone wrong), each only when the correction is
larger than 3 sigma of the corrected estimate (else it is spread as usual); and whenever the
pending correction grows beyond ``reset_jump_m`` (default 5 m).

No I/O and no clock: the navigation core (:mod:`companion.service.nav`) calls :meth:`step`
once per engine step with the estimate before and after that step's fixes.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

#: A "truth" jump smaller than this many sigmas of the corrected estimate is spread anyway.
RESET_MIN_SIGMAS = 3.0

Matrix2 = tuple[tuple[float, float], tuple[float, float]]


class ResetReason(enum.Enum):
    """Why the output jumped at once (reset_counter bumped)."""

    START = "start"
    OUTAGE = "outage"  # first fix after no fix for the engine's fix_timeout_s
    REACQUIRED = "reacquired"  # the gate took a fix after rejecting a run of them
    LARGE_CORRECTION = "large_correction"  # pending correction > reset_jump_m


@dataclass(frozen=True)
class ContinuitySettings:
    """``tau_s``: time constant (s) of the spread (0: corrections at once, never a reset for
    size); ``reset_jump_m``: a pending correction beyond this (m) is sent as a reset."""

    tau_s: float = 1.0
    reset_jump_m: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau_s) and self.tau_s >= 0.0):
            raise ValueError(f"ContinuitySettings.tau_s: must be finite and >= 0, got {self.tau_s}")
        if not (self.reset_jump_m > 0.0):
            raise ValueError(
                f"ContinuitySettings.reset_jump_m: must be > 0, got {self.reset_jump_m}"
            )


@dataclass(frozen=True, slots=True)
class SmoothedOutput:
    """What to send for one engine step.

    ``north_m``/``east_m``: the output position; ``covariance_ne_m2``: its 2x2 north/east
    covariance (the estimator's plus ``pending`` pending^T); ``pending_ne_m``: the correction not
    applied yet (estimate - output); ``reset``: the output jumped on purpose (``reason`` says
    why, else None).
    """

    north_m: float
    east_m: float
    covariance_ne_m2: Matrix2
    pending_ne_m: tuple[float, float]
    reset: bool
    reason: ResetReason | None

    @property
    def sigma_m(self) -> float:
        """Standard deviation along the worst horizontal axis (sqrt of the larger eigenvalue)."""
        return worst_axis_sigma(self.covariance_ne_m2)


def worst_axis_sigma(cov: Matrix2) -> float:
    """sqrt of the larger eigenvalue of a symmetric 2x2 covariance (m)."""
    a, b, d = cov[0][0], cov[0][1], cov[1][1]
    root = math.sqrt(max(0.0, ((a - d) / 2.0) ** 2 + b * b))
    return math.sqrt(max(0.0, (a + d) / 2.0 + root))


class CorrectionSpreader:
    """The output filter of the module docstring. Call :meth:`start` once when the engine
    starts, then :meth:`step` after every engine step."""

    def __init__(self, settings: ContinuitySettings | None = None) -> None:
        self.settings = settings or ContinuitySettings()
        self._rn = 0.0
        self._re = 0.0
        self.resets: dict[str, int] = {}

    @property
    def pending_ne_m(self) -> tuple[float, float]:
        """The correction not applied yet (m)."""
        return (self._rn, self._re)

    def start(self, north_m: float, east_m: float, cov_ne_m2: Matrix2) -> SmoothedOutput:
        """The first output: the estimate itself, as a reset."""
        self._rn = self._re = 0.0
        return self._out(north_m, east_m, cov_ne_m2, ResetReason.START)

    def step(
        self,
        dt_s: float,
        before_ne_m: tuple[float, float],
        after_ne_m: tuple[float, float],
        cov_ne_m2: Matrix2,
        *,
        truth: ResetReason | None = None,
    ) -> SmoothedOutput:
        """One engine step of ``dt_s`` seconds.

        ``before_ne_m``: the estimate after propagation, before this step's fixes;
        ``after_ne_m``: after them (the engine's output), with covariance ``cov_ne_m2``;
        ``truth``: this step's correction is a jump that is the truth (:class:`ResetReason`
        ``OUTAGE`` or ``REACQUIRED``). Raises ValueError for a non-finite or negative ``dt_s``.
        """
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"CorrectionSpreader.step: dt_s must be finite and >= 0, got {dt_s}")
        n, e = after_ne_m
        dn, de = n - before_ne_m[0], e - before_ne_m[1]
        tau = self.settings.tau_s
        a = math.exp(-dt_s / tau) if tau > 0.0 else 0.0
        rn, re = a * (self._rn + dn), a * (self._re + de)
        whole = math.hypot(self._rn + dn, self._re + de)
        reason: ResetReason | None = None
        if truth is not None and whole > RESET_MIN_SIGMAS * worst_axis_sigma(cov_ne_m2):
            reason = truth
        elif math.hypot(rn, re) > self.settings.reset_jump_m:
            reason = ResetReason.LARGE_CORRECTION
        if reason is not None:
            rn = re = 0.0
        self._rn, self._re = rn, re
        return self._out(n, e, cov_ne_m2, reason)

    def _out(self, n: float, e: float, cov: Matrix2, reason: ResetReason | None) -> SmoothedOutput:
        rn, re = self._rn, self._re
        c = (
            (cov[0][0] + rn * rn, cov[0][1] + rn * re),
            (cov[1][0] + rn * re, cov[1][1] + re * re),
        )
        if reason is not None:
            self.resets[reason.value] = self.resets.get(reason.value, 0) + 1
        return SmoothedOutput(n - rn, e - re, c, (rn, re), reason is not None, reason)
