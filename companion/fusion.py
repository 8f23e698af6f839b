"""Fusion of propagated increments with low-rate absolute fixes (the paper's Algorithm 1).

Faithful form (method.md, Algorithm 1), for steps ``i = 0..N-1`` starting from ``p0``::

    pred_i = p_{i-1} + dp_i                       (p_{-1} = p0; dp_i from the model)
    obs_i  = beta U_i + (1 - beta) S_i            (or the one fix that exists at step i)
    p_i    = alpha pred_i + (1 - alpha) obs_i     if a fix exists at step i, else pred_i

``p_i`` is both the output of step i (compared with ``truth_ne[i]``) and the base of step i+1.
A step whose increment is not finite (a model that does not know, e.g. dead reckoning with the
DVL out for too long) propagates by zero; the engine flags it (``Health.PROPAGATION_LOST``).

Between fixes the recursion is a cumulative sum, and at a fix it is an affine map, so with
``C_i = sum_{j<=i} dp_j`` the output is ``p_i = C_i + b_{k(i)}`` where ``k(i)`` counts the fixes at
or before step i, ``b_0 = p0`` and ``b_k = alpha b_{k-1} + (1 - alpha)(obs_{f_k} - C_{f_k})``: a
first-order linear filter over the M fixes (:func:`algorithm1_vectorized`). The squared error
then splits into per-segment sufficient statistics, so one calibration evaluation costs O(M),
not O(N) (:class:`FixSchedule`).

What we add, each off by default (:class:`FusionOptions`; all off = the paper):

(a) ``adaptive_alpha``: a per-axis Kalman-like weight. The variance accumulated since the last
    fix ``P`` (model increment variances, times ``process_noise_scale``) against the fix's
    variance ``R`` gives ``alpha_t = R / (P + R)``. With ``beta_from_variance`` the two fixes of a
    step are combined by inverse variance instead of by a fixed beta.
(b) ``gating``: a fix whose innovation ``z - pred`` has ``d2 = sum (z - pred)^2 / (P + R)`` above
    the chi-square quantile (2 dof) of ``gate_probability`` is rejected, counted and never blended.
    After ``gate_max_rejections`` gated fixes in a row the prediction, not the fixes, is the
    likely culprit: the next fix is taken anyway (``FixReason.REACQUIRED``) and the prediction's
    variance at that step is widened by the squared innovation, so a drifted engine recovers
    instead of refusing every fix forever (0 disables this).
(c) ``latency_compensation``: a fix valid at an earlier step is blended into that step's state
    and the stored increments since then are re-propagated (history of ``history_steps`` steps).

The variance carried by every estimate is honest for whichever weight is used, assuming the
increment errors and fix errors are independent::

    P_pre = P_prev + q_i                      q_i: model variance (or a default rate x dt)
    P     = alpha_t^2 P_pre + (1 - alpha_t)^2 R_obs        at a fix (alpha_t = alpha if faithful)

Variances are per axis (north, east) in m^2; fix variances ``var_m2`` are per-axis variances of
an isotropic horizontal fix.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction, Stepper

BoolArray = npt.NDArray[np.bool_]


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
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
    """One run at the 20 Hz base rate, N steps, in the local metric frame [north, east] (m).

    ``x`` (N, d): model inputs, columns ``feature_names``. ``dt_s`` (N,): step durations.
    ``truth_ne`` (N, 2): reference (RTK) position after step i, NaN where missing; evaluation
    only. ``p0_ne`` (2,): position before step 0. ``usbl_ne``/``sonar_ne`` (N, 2): fix available
    at step i (NaN where none); ``usbl_var_m2``/``sonar_var_m2`` (N,): its per-axis variance (NaN
    where none or unknown). ``usbl_latency_s``/``sonar_latency_s`` (N,) or None: how long before
    its arrival the fix was valid (for latency compensation; None = no latency information).
    ``depth_m``: the run's nominal immersion depth (the per-row depth is the ``depth_m`` column
    of ``x`` when present). Arrays are stored as read-only float64 copies.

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
        for name in ("usbl_latency_s", "sonar_latency_s"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _frozen_array(getattr(self, name), (n,), name))
        if not np.all(np.isfinite(self.dt_s) & (self.dt_s > 0)):
            raise EstimatorError(f"Trajectory {self.name}: dt_s must be finite and > 0")
        if not np.all(np.isfinite(self.p0_ne)):
            raise EstimatorError(f"Trajectory {self.name}: p0_ne must be finite")
        object.__setattr__(self, "depth_m", float(self.depth_m))

    @property
    def n_steps(self) -> int:
        """Number of 20 Hz steps N."""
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


def _check_inputs(
    increments: FloatArray, p0: FloatArray, usbl_ne: FloatArray, sonar_ne: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    inc = np.asarray(increments, dtype=np.float64)
    if inc.ndim != 2 or inc.shape[1] != 2:
        raise EstimatorError(f"increments must be (N, 2), got {inc.shape}")
    n = inc.shape[0]
    u = np.asarray(usbl_ne, dtype=np.float64)
    s = np.asarray(sonar_ne, dtype=np.float64)
    if u.shape != (n, 2) or s.shape != (n, 2):
        raise EstimatorError(f"fixes must be ({n}, 2), got {u.shape} and {s.shape}")
    p = np.asarray(p0, dtype=np.float64)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise EstimatorError("p0 must be a finite (2,) position")
    return inc, p, u, s


def _check_weight(name: str, value: float) -> float:
    v = float(value)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{name} must be in [0, 1], got {value}")
    return v


# --------------------------------------------------------------------------------------------
# Algorithm 1: step by step and vectorised
# --------------------------------------------------------------------------------------------
def algorithm1(
    increments: FloatArray,
    p0: FloatArray,
    usbl_ne: FloatArray,
    sonar_ne: FloatArray,
    alpha: float,
    beta: float,
) -> FloatArray:
    """The paper's Algorithm 1, literally, one step at a time (see the module docstring).

    Returns the fused positions (N, 2). A non-finite increment propagates by zero. Raises
    EstimatorError on bad shapes and ConfigError if alpha or beta is outside [0, 1].
    """
    inc, p, u, s = _check_inputs(increments, p0, usbl_ne, sonar_ne)
    alpha = _check_weight("alpha", alpha)
    beta = _check_weight("beta", beta)
    hu, hs = has_fix(u), has_fix(s)
    out = np.empty_like(inc)
    for i in range(inc.shape[0]):
        dp = inc[i] if np.all(np.isfinite(inc[i])) else np.zeros(2)
        pred = p + dp
        if hu[i] and hs[i]:
            obs = beta * u[i] + (1.0 - beta) * s[i]
        elif hu[i]:
            obs = u[i]
        elif hs[i]:
            obs = s[i]
        else:
            obs = None
        p = pred if obs is None else alpha * pred + (1.0 - alpha) * obs
        out[i] = p
    return out


def _combined_fixes(u: FloatArray, s: FloatArray, beta: float) -> tuple[BoolArray, FloatArray]:
    hu, hs = has_fix(u), has_fix(s)
    obs = np.where(hu[:, None], u, s)
    both = hu & hs
    obs[both] = beta * u[both] + (1.0 - beta) * s[both]
    return hu | hs, obs


def _clean_increments(inc: FloatArray) -> tuple[FloatArray, BoolArray]:
    lost = ~np.all(np.isfinite(inc), axis=1)
    return np.where(lost[:, None], 0.0, inc), lost


def algorithm1_vectorized(
    increments: FloatArray,
    p0: FloatArray,
    usbl_ne: FloatArray,
    sonar_ne: FloatArray,
    alpha: float,
    beta: float,
) -> FloatArray:
    """Algorithm 1 as a cumulative sum plus a first-order filter over the fixes, O(N).

    Equal to :func:`algorithm1` up to rounding (1e-9 m in the tests). Same errors.
    """
    inc, p, u, s = _check_inputs(increments, p0, usbl_ne, sonar_ne)
    alpha = _check_weight("alpha", alpha)
    beta = _check_weight("beta", beta)
    inc, _ = _clean_increments(inc)
    c = np.cumsum(inc, axis=0)
    fix, obs = _combined_fixes(u, s, beta)
    f = np.flatnonzero(fix)
    offsets = np.empty((f.size + 1, 2))
    offsets[0] = p
    if f.size:
        drive = obs[f] - c[f]
        offsets[1:] = lfilter([1.0 - alpha], [1.0, -alpha], drive, axis=0, zi=alpha * p[None, :])[0]
    return np.asarray(c + offsets[np.cumsum(fix)])


# --------------------------------------------------------------------------------------------
# The online engine
# --------------------------------------------------------------------------------------------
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


@dataclass(frozen=True)
class FusionParams:
    """Algorithm 1's fitted weights: ``alpha`` on the prediction, ``beta`` on USBL vs sonar."""

    alpha: float = 1.0
    beta: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", _check_weight("alpha", self.alpha))
        object.__setattr__(self, "beta", _check_weight("beta", self.beta))


@dataclass(frozen=True)
class FusionOptions:
    """Our improvements (all off by default = the paper's Algorithm 1) and the noise settings.

    Variances are per axis: ``default_process_var_m2ps`` (m^2/s) is used when the model gives
    no increment variance, ``lost_process_var_m2ps`` while the model gives no increment at all,
    ``default_fix_var_m2`` for a fix without a usable variance. ``process_noise_scale`` scales
    the model's variances, ``usbl_var_scale``/``sonar_var_scale`` the fixes' variances.
    ``gate_max_rejections``: gated fixes in a row before the next one is taken anyway (0: never).
    ``history_steps`` bounds how far back latency compensation reaches. ``fix_timeout_s``: no
    accepted fix for longer -> ``Health.NO_RECENT_FIX``. Raises ConfigError on a bad value.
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
    history_steps: int = 200
    fix_timeout_s: float = 30.0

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
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.initial_var_m2) and self.initial_var_m2 >= 0):
            raise ConfigError(f"initial_var_m2 must be >= 0, got {self.initial_var_m2}")
        if self.gate_max_rejections < 0:
            raise ConfigError(f"gate_max_rejections must be >= 0, got {self.gate_max_rejections}")
        if self.history_steps < 1:
            raise ConfigError(f"history_steps must be >= 1, got {self.history_steps}")
        if not self.fix_timeout_s > 0:
            raise ConfigError(f"fix_timeout_s must be > 0, got {self.fix_timeout_s}")

    @property
    def gate_d2(self) -> float:
        """Chi-square quantile (2 dof) of ``gate_probability``: ``-2 ln(1 - p)``."""
        return -2.0 * math.log1p(-self.gate_probability)

    @property
    def faithful(self) -> bool:
        """True when no improvement is switched on (the paper's algorithm)."""
        return not (
            self.adaptive_alpha
            or self.gating
            or self.latency_compensation
            or self.beta_from_variance
        )

    def var_scale(self, kind: FixKind) -> float:
        """Variance scale of one fix kind."""
        return self.usbl_var_scale if kind is FixKind.USBL else self.sonar_var_scale


@dataclass(frozen=True)
class Estimate:
    """The fused position after one step (and the fixes blended into it).

    ``variance_ne_m2``: per-axis variance (north, east) in m^2; ``alpha_ne``: the weight kept on
    the prediction at this step (1 where nothing was blended).
    """

    step: int
    t_s: float
    north_m: float
    east_m: float
    variance_ne_m2: tuple[float, float]
    alpha_ne: tuple[float, float]
    source: EstimateSource
    health: Health


@dataclass(frozen=True)
class FixDecision:
    """What :meth:`FusionEngine.fix` did with one fix.

    ``mahalanobis_d2`` is NaN when no innovation was formed; ``var_assumed`` says the fix came
    without a usable variance and ``FusionOptions.default_fix_var_m2`` was used.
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


_ZEROS = np.zeros(2)
_ZEROS.setflags(write=False)
_ONES = np.ones(2)
_ONES.setflags(write=False)


class _Record:
    """Mutable per-step state inside the engine's history (never handed out)."""

    __slots__ = (
        "alpha",
        "dp",
        "dt_s",
        "fixes",
        "lost",
        "p",
        "p_act",
        "p_pre",
        "p_var",
        "q",
        "step",
        "t_s",
    )

    def __init__(
        self, step: int, t_s: float, dt_s: float, dp: FloatArray, q: FloatArray, lost: bool
    ) -> None:
        self.step = step
        self.t_s = t_s
        self.dt_s = dt_s
        self.dp = dp
        self.q = q
        self.lost = lost
        self.fixes: dict[FixKind, tuple[FloatArray, float]] = {}
        self.p_act = self.p_pre = self.p = self.p_var = _ZEROS
        self.alpha = _ONES


class FusionEngine:
    """The online 20 Hz engine: one propagation stepper, Algorithm 1 and our options.

    Call :meth:`step` once per base-rate row, then :meth:`fix` for each fix that arrived during
    that step; the blend of a step follows Algorithm 1 (both fixes of a step are combined with
    ``beta`` before blending; a second fix of the same kind replaces the first). The current
    output is :attr:`estimate`.
    """

    def __init__(
        self,
        stepper: Stepper,
        params: FusionParams | None = None,
        options: FusionOptions | None = None,
        p0_ne: Sequence[float] | FloatArray = (0.0, 0.0),
        t0_s: float = 0.0,
    ) -> None:
        """Start at ``p0_ne`` (m) at time ``t0_s`` (s). Raises EstimatorError if p0 is not finite."""
        self._stepper = stepper
        self.params = params if params is not None else FusionParams()
        self.options = options if options is not None else FusionOptions()
        p0 = np.asarray(p0_ne, dtype=np.float64)
        if p0.shape != (2,) or not np.all(np.isfinite(p0)):
            raise EstimatorError("FusionEngine: p0_ne must be a finite (2,) position")
        self._start = _Record(-1, float(t0_s), 0.0, _ZEROS, _ZEROS, False)
        self._start.p = p0.copy()
        self._start.p_var = np.full(2, self.options.initial_var_m2)
        depth = self.options.history_steps if self.options.latency_compensation else 1
        self._history: deque[_Record] = deque(maxlen=depth)
        self._t_last_fix_s = float(t0_s)
        self._counts: Counter[str] = Counter()
        self._gated_in_row = 0

    # -- public state ------------------------------------------------------------------------
    @property
    def _current(self) -> _Record:
        return self._history[-1] if self._history else self._start

    @property
    def estimate(self) -> Estimate:
        """The current output (after the fixes blended at the latest step)."""
        return self._estimate(self._current)

    @property
    def counts(self) -> dict[str, int]:
        """Fix decisions so far, keyed ``"<kind>_<reason>"`` (e.g. ``"usbl_gated"``)."""
        return dict(self._counts)

    # -- stepping ----------------------------------------------------------------------------
    def step(self, x_row: FloatArray, dt_s: float) -> Estimate:
        """Propagate one base-rate step with the model's increment for row ``x_row``.

        Raises EstimatorError if ``dt_s`` is not finite and > 0 (and whatever the stepper
        raises on a malformed row).
        """
        return self._estimate(self._advance(x_row, dt_s))

    def _advance(self, x_row: FloatArray, dt_s: float) -> _Record:
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt > 0):
            raise EstimatorError(f"FusionEngine.step: dt_s must be finite and > 0, got {dt_s}")
        inc, var = self._stepper.step(np.asarray(x_row, dtype=np.float64))
        o = self.options
        dp = np.asarray(inc, dtype=np.float64).reshape(2)
        lost = not (math.isfinite(dp[0]) and math.isfinite(dp[1]))
        if lost:
            dp = _ZEROS
            q = np.full(2, o.lost_process_var_m2ps * dt)
        elif var is not None and math.isfinite(var[0]) and math.isfinite(var[1]):
            q = o.process_noise_scale * np.asarray(var, dtype=np.float64).reshape(2)
        else:
            q = np.full(2, o.process_noise_scale * (o.default_process_var_m2ps * dt))
        prev = self._current
        rec = _Record(prev.step + 1, prev.t_s + dt, dt, dp, q, lost)
        self._propagate(prev, rec)
        self._history.append(rec)
        return rec

    def fix(
        self,
        kind: FixKind | str,
        ne: Sequence[float] | FloatArray,
        var_m2: float,
        *,
        valid_step: int | None = None,
        valid_time_s: float | None = None,
    ) -> FixDecision:
        """Offer one absolute fix ``ne`` = [north_m, east_m] with per-axis variance ``var_m2``.

        Without latency compensation the fix is blended at the latest step whatever its
        validity; with it, at ``valid_step`` (engine step index) or the step nearest to
        ``valid_time_s``, followed by re-propagation to the present. Bad fixes never raise:
        they are rejected and counted. Raises ValueError only for an unknown ``kind``.
        """
        kind = FixKind(kind)
        z = np.array(ne, dtype=np.float64).reshape(-1)  # a copy: the history keeps it
        scale = self.options.var_scale(kind)
        var_ok = math.isfinite(var_m2) and var_m2 > 0
        r = (float(var_m2) if var_ok else self.options.default_fix_var_m2) * scale
        cur = self._current
        if cur.step < 0:
            return self._decide(kind, FixReason.NO_STEP, cur, math.nan, r, not var_ok)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            return self._decide(kind, FixReason.INVALID, cur, math.nan, r, not var_ok)
        target = cur
        if self.options.latency_compensation and (
            valid_step is not None or valid_time_s is not None
        ):
            found = self._find(valid_step, valid_time_s)
            if isinstance(found, FixReason):
                return self._decide(kind, found, cur, math.nan, r, not var_ok)
            target = found
        innovation = z - target.p_act
        d2 = float(np.sum(innovation**2 / (target.p_pre + r)))
        reason = FixReason.ACCEPTED
        o = self.options
        if o.gating and not d2 <= o.gate_d2:
            if not (o.gate_max_rejections and self._gated_in_row >= o.gate_max_rejections):
                self._gated_in_row += 1
                return self._decide(kind, FixReason.GATED, target, d2, r, not var_ok)
            # the gate has refused too many fixes in a row: the prediction, not the fixes, is
            # probably wrong. Take this one and widen the prediction's variance by what it missed.
            reason = FixReason.REACQUIRED
            target.q = target.q + innovation**2
            target.p_pre = target.p_pre + innovation**2
        self._gated_in_row = 0
        target.fixes[kind] = (z, r)
        self._settle(target)
        self._repropagate_after(target)
        self._t_last_fix_s = max(self._t_last_fix_s, target.t_s)
        return self._decide(kind, reason, target, d2, r, not var_ok)

    # -- internals ---------------------------------------------------------------------------
    def _find(self, valid_step: int | None, valid_time_s: float | None) -> _Record | FixReason:
        """The history record a fix belongs to, or why there is none."""
        hist = self._history
        if valid_step is not None:
            j = int(valid_step) - hist[0].step
        else:
            assert valid_time_s is not None
            tau = float(valid_time_s)
            if not math.isfinite(tau) or tau > hist[-1].t_s + 0.5 * hist[-1].dt_s:
                return FixReason.FUTURE
            if tau < hist[0].t_s - 0.5 * hist[0].dt_s:
                return FixReason.TOO_OLD
            times = [r.t_s for r in hist]
            k = bisect.bisect_left(times, tau)
            if k == len(times):
                j = k - 1
            elif k == 0:
                j = 0
            else:
                j = k if times[k] - tau <= tau - times[k - 1] else k - 1
        if j < 0:
            return FixReason.TOO_OLD
        if j >= len(hist):
            return FixReason.FUTURE
        return hist[j]

    def _propagate(self, prev: _Record, rec: _Record) -> None:
        rec.p_act = prev.p + rec.dp
        rec.p_pre = prev.p_var + rec.q
        self._settle(rec)

    def _repropagate_after(self, rec: _Record) -> None:
        hist = self._history
        j = rec.step - hist[0].step
        for k in range(j + 1, len(hist)):
            self._propagate(hist[k - 1], hist[k])

    def _settle(self, rec: _Record) -> None:
        """The blend of one step from its prediction and its accepted fixes."""
        fx = rec.fixes
        if not fx:
            rec.p, rec.p_var, rec.alpha = rec.p_act, rec.p_pre, _ONES
            return
        o = self.options
        u = fx.get(FixKind.USBL)
        s = fx.get(FixKind.SONAR)
        if u is not None and s is not None:
            if o.beta_from_variance:
                w = s[1] / (u[1] + s[1])
                obs = w * u[0] + (1.0 - w) * s[0]
                r_obs = u[1] * s[1] / (u[1] + s[1])
            else:
                beta = self.params.beta
                obs = beta * u[0] + (1.0 - beta) * s[0]
                r_obs = beta**2 * u[1] + (1.0 - beta) ** 2 * s[1]
        else:
            obs, r_obs = u if u is not None else s  # type: ignore[misc]
        if o.adaptive_alpha:
            alpha = r_obs / (rec.p_pre + r_obs)
            rec.p = alpha * rec.p_act + (1.0 - alpha) * obs
        else:
            a = self.params.alpha
            rec.p = a * rec.p_act + (1.0 - a) * obs
            alpha = np.full(2, a)
        rec.p_var = alpha**2 * rec.p_pre + (1.0 - alpha) ** 2 * r_obs
        rec.alpha = alpha

    def _health(self, rec: _Record) -> Health:
        if rec.lost:
            return Health.PROPAGATION_LOST
        if rec.t_s - self._t_last_fix_s > self.options.fix_timeout_s:
            return Health.NO_RECENT_FIX
        return Health.OK

    def _estimate(self, rec: _Record) -> Estimate:
        source = (
            EstimateSource.HELD
            if rec.lost
            else EstimateSource.FIXED
            if rec.fixes
            else EstimateSource.PROPAGATED
        )
        return Estimate(
            step=rec.step,
            t_s=rec.t_s,
            north_m=float(rec.p[0]),
            east_m=float(rec.p[1]),
            variance_ne_m2=(float(rec.p_var[0]), float(rec.p_var[1])),
            alpha_ne=(float(rec.alpha[0]), float(rec.alpha[1])),
            source=source,
            health=self._health(rec),
        )

    def _decide(
        self, kind: FixKind, reason: FixReason, rec: _Record, d2: float, r: float, assumed: bool
    ) -> FixDecision:
        self._counts[f"{kind.value}_{reason.value}"] += 1
        return FixDecision(
            kind=kind,
            accepted=reason in (FixReason.ACCEPTED, FixReason.REACQUIRED),
            reason=reason,
            valid_step=rec.step,
            mahalanobis_d2=d2,
            gate_d2=self.options.gate_d2 if self.options.gating else math.inf,
            var_m2=r,
            var_assumed=assumed,
            estimate=self.estimate,
        )


class ReplayStepper:
    """A :class:`~models.base.Stepper` that hands out precomputed predictions in order."""

    def __init__(self, prediction: Prediction) -> None:
        self._inc = np.asarray(prediction.increment_m, dtype=np.float64)
        self._var = (
            None
            if prediction.variance_m2 is None
            else np.asarray(prediction.variance_m2, dtype=np.float64)
        )
        self._i = 0

    def step(self, x: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """Return the next stored increment; raises EstimatorError when they run out."""
        del x
        if self._i >= self._inc.shape[0]:
            raise EstimatorError("ReplayStepper: no more stored increments")
        i = self._i
        self._i += 1
        return self._inc[i], None if self._var is None else self._var[i]


def as_prediction(predictions: Prediction | FloatArray, n: int) -> Prediction:
    """Accept a Prediction or bare increments (N, 2); raise EstimatorError on a wrong length."""
    p = (
        predictions
        if isinstance(predictions, Prediction)
        else Prediction(np.asarray(predictions, dtype=np.float64), None)
    )
    if p.increment_m.shape != (n, 2):
        raise EstimatorError(
            f"predictions have shape {p.increment_m.shape}, trajectory needs ({n}, 2)"
        )
    if p.variance_m2 is not None and np.shape(p.variance_m2) != (n, 2):
        raise EstimatorError(
            f"prediction variances have shape {np.shape(p.variance_m2)}, need ({n}, 2)"
        )
    return p


@dataclass(frozen=True)
class FusionRun:
    """The engine's real-time outputs over one trajectory (what the bridge would have sent)."""

    positions_ne_m: FloatArray
    variance_ne_m2: FloatArray
    alpha_ne: FloatArray
    counts: dict[str, int]


def replay_trajectory(
    traj: Trajectory,
    predictions: Prediction | FloatArray,
    params: FusionParams | None = None,
    options: FusionOptions | None = None,
) -> FusionRun:
    """Drive a :class:`FusionEngine` over a whole trajectory, fixes at their arrival steps.

    With latency compensation and ``traj.*_latency_s`` given, each fix is offered as valid at
    its arrival time minus its latency. Row i of the outputs is the estimate emitted at step i
    (corrections of the past made later do not rewrite it). Raises EstimatorError on a shape
    mismatch.
    """
    n = traj.n_steps
    pred = as_prediction(predictions, n)
    engine = FusionEngine(ReplayStepper(pred), params, options, traj.p0_ne)
    t = traj.t_s
    pos = np.empty((n, 2))
    var = np.empty((n, 2))
    alpha = np.empty((n, 2))
    sources = (
        (FixKind.USBL, traj.usbl_ne, traj.usbl_var_m2, traj.usbl_latency_s, has_fix(traj.usbl_ne)),
        (
            FixKind.SONAR,
            traj.sonar_ne,
            traj.sonar_var_m2,
            traj.sonar_latency_s,
            has_fix(traj.sonar_ne),
        ),
    )
    for i in range(n):
        engine._advance(traj.x[i], traj.dt_s[i])
        for kind, ne, fvar, lat, present in sources:
            if present[i]:
                valid = None if lat is None or not math.isfinite(lat[i]) else float(t[i] - lat[i])
                engine.fix(kind, ne[i], float(fvar[i]), valid_time_s=valid)
        rec = engine._current
        pos[i], var[i], alpha[i] = rec.p, rec.p_var, rec.alpha
    return FusionRun(pos, var, alpha, engine.counts)


def run_trajectory(
    traj: Trajectory,
    predictions: Prediction | FloatArray,
    params: FusionParams | None = None,
    options: FusionOptions | None = None,
) -> FloatArray:
    """Fused positions (N, 2) of the online engine over one trajectory (see :func:`replay_trajectory`)."""
    return replay_trajectory(traj, predictions, params, options).positions_ne_m


# --------------------------------------------------------------------------------------------
# Fast repeated evaluation (calibration)
# --------------------------------------------------------------------------------------------
class FixSchedule:
    """One trajectory + one model's predictions, reduced to what fusion needs per fix.

    Precomputes the cumulative increments at the fixes and, per inter-fix segment, the count,
    mean and centred sum of squares of ``C_i - truth_i``, so that the squared error of a whole
    run is ``sum_k V_k + n_k |m_k + b_k|^2`` with ``b_k`` the offsets of the fix filter. Fixes
    are taken at their arrival steps (no latency compensation). Raises EstimatorError on shape
    mismatches.
    """

    def __init__(
        self,
        traj: Trajectory,
        predictions: Prediction | FloatArray,
        options: FusionOptions | None = None,
    ) -> None:
        o = options if options is not None else FusionOptions()
        self.options = o
        self.name = traj.name
        pred = as_prediction(predictions, traj.n_steps)
        inc, lost = _clean_increments(np.asarray(pred.increment_m, dtype=np.float64))
        dt = traj.dt_s
        if pred.variance_m2 is None:
            base = np.repeat((o.default_process_var_m2ps * dt)[:, None], 2, axis=1)
        else:
            v = np.asarray(pred.variance_m2, dtype=np.float64)
            ok = np.all(np.isfinite(v), axis=1)
            base = np.where(ok[:, None], v, (o.default_process_var_m2ps * dt)[:, None])
        base = np.where(lost[:, None], 0.0, base)
        lost_q = np.where(lost, o.lost_process_var_m2ps * dt, 0.0)[:, None] * np.ones(2)
        self.p0 = traj.p0_ne.copy()
        c = np.cumsum(inc, axis=0)
        u, s = traj.usbl_ne, traj.sonar_ne
        hu, hs = has_fix(u), has_fix(s)
        fix = hu | hs
        f = np.flatnonzero(fix)
        self.n_fixes = int(f.size)
        self.c_f = c[f]
        self.hu, self.hs = hu[f], hs[f]
        self.u, self.s = u[f], s[f]
        self.var_u = np.where(
            np.isfinite(traj.usbl_var_m2[f]) & (traj.usbl_var_m2[f] > 0),
            traj.usbl_var_m2[f],
            o.default_fix_var_m2,
        )
        self.var_s = np.where(
            np.isfinite(traj.sonar_var_m2[f]) & (traj.sonar_var_m2[f] > 0),
            traj.sonar_var_m2[f],
            o.default_fix_var_m2,
        )
        # algorithm 1: drive_k = obs_k - C_{f_k} = drive0_k + beta * drive1_k
        both = self.hu & self.hs
        self._drive0 = np.where(self.hs[:, None], self.s, self.u) - self.c_f
        self._drive1 = np.where(both[:, None], self.u - self.s, 0.0)
        # process variance accumulated in each segment up to and including its fix
        edges = np.concatenate([[0], f + 1])
        qm = np.vstack([np.zeros((1, 2)), np.cumsum(base, axis=0)])
        ql = np.vstack([np.zeros((1, 2)), np.cumsum(lost_q, axis=0)])
        self.dq_model = np.diff(qm[edges], axis=0)
        self.dq_lost = np.diff(ql[edges], axis=0)
        # segment statistics of r_i = C_i - truth_i over rows with a reference
        seg = np.cumsum(fix)
        valid = np.all(np.isfinite(traj.truth_ne), axis=1)
        r = (c - traj.truth_ne)[valid]
        sv = seg[valid]
        k = self.n_fixes + 1
        self.n_seg = np.bincount(sv, minlength=k).astype(np.float64)
        sums = np.stack([np.bincount(sv, weights=r[:, j], minlength=k) for j in range(2)], axis=1)
        self.m_seg = np.divide(
            sums, self.n_seg[:, None], out=np.zeros_like(sums), where=self.n_seg[:, None] > 0
        )
        centred = r - self.m_seg[sv]
        self.v_seg = np.bincount(sv, weights=np.sum(centred**2, axis=1), minlength=k)
        self.n_valid = int(valid.sum())
        self._c = c
        self._seg = seg

    def offsets_algorithm1(self, alpha: float, beta: float) -> FloatArray:
        """Offsets ``b_0..b_M`` (M+1, 2) of Algorithm 1 with these weights."""
        out = np.empty((self.n_fixes + 1, 2))
        out[0] = self.p0
        if self.n_fixes:
            drive = self._drive0 + beta * self._drive1
            out[1:] = lfilter(
                [1.0 - alpha], [1.0, -alpha], drive, axis=0, zi=alpha * self.p0[None, :]
            )[0]
        return out

    def offsets_engine(
        self, params: FusionParams, options: FusionOptions | None = None
    ) -> tuple[FloatArray, int]:
        """Offsets (M+1, 2) of the engine with ``options`` (adaptive and/or gating, no latency).

        Returns the offsets and the number of rejected fixes. Raises ConfigError if the
        options ask for latency compensation (not representable here) or change the fill-in
        variances the schedule was built with.
        """
        o = options if options is not None else self.options
        if o.latency_compensation:
            raise ConfigError(
                "FixSchedule cannot evaluate latency compensation; use replay_trajectory"
            )
        for name in ("default_process_var_m2ps", "lost_process_var_m2ps", "default_fix_var_m2"):
            if getattr(o, name) != getattr(self.options, name):
                raise ConfigError(f"FixSchedule was built with another {name}; build a new one")
        gate = o.gate_d2 if o.gating else math.inf
        alpha_fixed = params.alpha
        beta = params.beta
        scale = o.process_noise_scale
        su, ss = o.usbl_var_scale, o.sonar_var_scale
        bn, be = float(self.p0[0]), float(self.p0[1])
        pn = pe = o.initial_var_m2
        out = [(bn, be)]
        rejected = 0
        in_row = 0
        max_rej = o.gate_max_rejections
        rows = zip(
            self.c_f.tolist(),
            self.dq_model.tolist(),
            self.dq_lost.tolist(),
            self.hu.tolist(),
            self.hs.tolist(),
            self.u.tolist(),
            self.s.tolist(),
            self.var_u.tolist(),
            self.var_s.tolist(),
            strict=True,
        )
        for (cn, ce), (qmn, qme), (qln, qle), hu, hs, (un, ue), (sn, se), vu, vs in rows:
            ppn = pn + (scale * qmn + qln)
            ppe = pe + (scale * qme + qle)
            xn, xe = cn + bn, ce + be
            ru, rs = vu * su, vs * ss
            if hu:
                dn, de = un - xn, ue - xe
                if not dn**2 / (ppn + ru) + de**2 / (ppe + ru) <= gate:
                    if max_rej and in_row >= max_rej:
                        ppn, ppe = ppn + dn**2, ppe + de**2
                        in_row = 0
                    else:
                        hu = False
                        rejected += 1
                        in_row += 1
                else:
                    in_row = 0
            if hs:
                dn, de = sn - xn, se - xe
                if not dn**2 / (ppn + rs) + de**2 / (ppe + rs) <= gate:
                    if max_rej and in_row >= max_rej:
                        ppn, ppe = ppn + dn**2, ppe + de**2
                        in_row = 0
                    else:
                        hs = False
                        rejected += 1
                        in_row += 1
                else:
                    in_row = 0
            if hu and hs:
                if o.beta_from_variance:
                    w = rs / (ru + rs)
                    on, oe = w * un + (1.0 - w) * sn, w * ue + (1.0 - w) * se
                    r = ru * rs / (ru + rs)
                else:
                    on, oe = beta * un + (1.0 - beta) * sn, beta * ue + (1.0 - beta) * se
                    r = beta**2 * ru + (1.0 - beta) ** 2 * rs
            elif hu:
                on, oe, r = un, ue, ru
            elif hs:
                on, oe, r = sn, se, rs
            else:
                pn, pe = ppn, ppe
                out.append((bn, be))
                continue
            if o.adaptive_alpha:
                an, ae = r / (ppn + r), r / (ppe + r)
            else:
                an = ae = alpha_fixed
            xn = an * xn + (1.0 - an) * on
            xe = ae * xe + (1.0 - ae) * oe
            pn = an**2 * ppn + (1.0 - an) ** 2 * r
            pe = ae**2 * ppe + (1.0 - ae) ** 2 * r
            bn, be = xn - cn, xe - ce
            out.append((bn, be))
        return np.asarray(out, dtype=np.float64).reshape(-1, 2), rejected

    def sse(self, offsets: FloatArray) -> float:
        """Sum over reference rows of the squared 2-D error for these offsets (m^2)."""
        d = self.m_seg + offsets
        return float(np.sum(self.v_seg) + np.sum(self.n_seg * np.sum(d**2, axis=1)))

    def positions(self, offsets: FloatArray) -> FloatArray:
        """The fused positions (N, 2) for these offsets."""
        return np.asarray(self._c + offsets[self._seg])


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------
def _valid_pairs(est: FloatArray, truth: FloatArray) -> tuple[FloatArray, FloatArray]:
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if e.shape != t.shape or e.ndim != 2 or e.shape[1] != 2:
        raise EstimatorError(f"est and truth must both be (N, 2), got {e.shape} and {t.shape}")
    valid = np.all(np.isfinite(t), axis=1)
    if not valid.any():
        raise EstimatorError("no reference rows to score against")
    if not np.all(np.isfinite(e[valid])):
        raise EstimatorError("estimate is not finite where the reference exists")
    return e[valid], t[valid]


def rmse(est: FloatArray, truth: FloatArray) -> float:
    """The paper's RMSE (m): ``sqrt(mean_i(dn_i^2 + de_i^2))`` over rows with a reference.

    Raises EstimatorError on shape mismatch, no reference row, or a non-finite estimate.
    """
    e, t = _valid_pairs(est, truth)
    return float(np.sqrt(np.mean(np.sum((e - t) ** 2, axis=1))))


def rmse_pooled(pairs: Iterable[tuple[FloatArray, FloatArray]]) -> float:
    """RMSE (m) over the rows of several trajectories together (each row weighs the same)."""
    sse = 0.0
    n = 0
    for est, truth in pairs:
        e, t = _valid_pairs(est, truth)
        sse += float(np.sum((e - t) ** 2))
        n += e.shape[0]
    if n == 0:
        raise EstimatorError("rmse_pooled: no trajectories")
    return math.sqrt(sse / n)


def r2(est: FloatArray, truth: FloatArray) -> float:
    """R^2 on local metric coordinates: ``1 - SS_res / SS_tot`` over both coordinates.

    ``SS_res = sum_i |est_i - truth_i|^2`` and ``SS_tot = sum_i |truth_i - mean(truth)|^2`` with the
    per-coordinate mean, over rows with a reference. The origin (track start) does not change
    it. Raises EstimatorError as :func:`rmse`, or if the reference does not move (SS_tot = 0).
    """
    e, t = _valid_pairs(est, truth)
    ss_res = float(np.sum((e - t) ** 2))
    ss_tot = float(np.sum((t - t.mean(axis=0)) ** 2))
    if ss_tot <= 0:
        raise EstimatorError("r2: the reference does not move (SS_tot = 0)")
    return 1.0 - ss_res / ss_tot
