"""The EKF baseline: error-state DVL dead reckoning with calibration states and delayed fixes.

The strongest classical filter a navigation engineer would build on these sensors, so that the
learned models are compared against something fair.

Nominal state ``x = [north_m, east_m, dvl_scale, heading_bias_rad, dvl_yaw_misalignment_rad]``;
the filter's covariance is that of the error ``dx`` of the nominal state. Per INS step, with
the INS heading ``psi``, the DVL body velocity ``v = [vx, vy]`` (forward, starboard) and ``dt``::

    nominal:  p' = p + s * R(b + m) d,   d = R(psi) v dt     R(a) = [[cos a, -sin a], [sin a, cos a]]
              s' = s,  b' = b,  m' = m
    error:    F  = I + [rows 0-1: [0, 0, R d,  s R' d,  s R' d]]          R'(a) = dR/da
              P' = F P F^T + Q,   Q = diag(qp_n, qp_e, q_s dt, q_b dt, q_m dt),
              qp_k = q_p dt + (dt s sigma_v)^2 + h + q_model * var_k
    fix:      z = p + noise,  R = var_m2 * scale_kind * I_2,  y = z - p,  S = P_pp + R,
              d2 = y^T S^-1 y (chi-square gate, 2 dof),  K = P H^T S^-1,
              dx = K y,  x <- x + dx (injection; every error is additive, so the reset
              Jacobian is I),  P <- (I - K H) P (I - K H)^T + K R K^T   (Joseph)

``b`` is the INS heading error (a random walk: an AHRS's heading wanders), ``m`` the DVL's yaw
mounting misalignment (constant unless ``q_misalignment_rad2ps`` > 0). Both rotate the DVL
velocity the same way, so position fixes observe only ``b + m``; what separates them is their
dynamics: the constant part of the heading error is remembered in ``m`` while ``b`` may wander
(and be re-learnt after a dropout without forgetting the mount). ``s`` is the DVL scale factor.

**Delayed fixes.** A USBL fix arrives 0.3-1 s after the ping it measured. With
``latency_compensation`` (default) each fix is applied at the step of its time of validity
(arrival minus its latency, :class:`EkfInputs`): the filter keeps the posterior of the last
``history_s`` seconds, goes back to that step, applies the fix there and re-propagates to the
present, re-applying the fixes it already took in between with the decisions made then (the
same rule as the fusion estimator's latency compensation). A fix older than the history is
rejected ``TOO_OLD``; one valid after its arrival ``FUTURE``. Without it, fixes are applied on
arrival (the textbook EKF that the report keeps beside it).

**Hybrid propagation.** ``d`` is the step's north/east increment before the filter's own
calibration states. Without a model it is the DVL's, ``R(psi) v dt`` (the classical EKF: the
same equations as rotating by ``psi + b + m`` at once). With a propagation model
(:func:`model_increments`, ``EkfEstimator(model=...)``) ``d`` is the model's increment: a
residual model's learned body-frame correction is inside ``d``, and the scale, heading-bias
and misalignment states still adapt to each dive on top of it. ``var_k`` is the model's
predictive variance of that increment (per axis; 0 without a model): with ``q_model_scale``
> 0 it enters ``Q`` as an input-dependent process noise beside the tuned constant one (the
"learned Q"); with 0 (the default) the model moves the filter and the noise stays constant.

``h`` is the extra position variance of a held DVL sample (the hold rule of
:mod:`models.dead_reckoning`); past the hold a step does not move and the position variance
grows by ``lost_process_var_m2ps * dt``. The rotation uses the heading only (horizontal DVL
velocity). ``output_cov_scale`` multiplies the *reported* position covariance only (the
filter itself is unchanged): :func:`tune_ekf` fits it on the training folds so that the mean
NEES there is 2 (honest for 2-D errors; a filter tuned for RMSE is as often over-cautious as
over-confident, so the scale may be below 1), never on test data.

Not included, on purpose: a north/east velocity-bias (current) state. Bottom-track DVL measures
velocity over the ground, so current does not enter the measurement, and a constant body-frame
DVL bias is mostly absorbed by the scale and angle states; an extra state would be weakly
observable between ~1 Hz fixes. The lever arm of the USBL transponder is applied upstream.

Style (Stone Soup): :func:`predict` and :func:`update` take frozen states and return new ones;
:func:`run_ekf_reference` runs a trajectory with them (slow, clear). :func:`run_ekf_batch` runs
the same equations for many parameter sets at once, vectorised over the set (what tuning
needs); :func:`run_ekf` is that with one set. A test checks the two against each other.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.blend import FixGateSettings, FixKind, FixReason
from calib.folds import Fold, kfold_trajectories
from companion.fusion.delayed import nearest_step
from companion.fusion.paramfile import load_params_file, save_params_file
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction, PropagationModel, as_prediction
from models.dead_reckoning import DeadReckoning, DeadReckoningSettings
from models.trajectory import Trajectory, has_fix

STATE_NAMES: tuple[str, ...] = (
    "north_m",
    "east_m",
    "dvl_scale",
    "heading_bias_rad",
    "dvl_yaw_misalignment_rad",
)
N_STATES = len(STATE_NAMES)
_H = np.hstack([np.eye(2), np.zeros((2, N_STATES - 2))])
_H.setflags(write=False)
_ANGLES = (3, 4)

Residual = Callable[[FloatArray, FloatArray], FloatArray]


def _frozen(a: FloatArray) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


def wrap_angle(a: FloatArray | float) -> FloatArray:
    """Angles wrapped into [-pi, pi)."""
    return np.asarray((np.asarray(a, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi)


def angle_residual(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a - b`` wrapped into [-pi, pi): the residual for heading-like measurements."""
    return wrap_angle(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))


#: Fields that may differ between the parameter sets of one batch run (the rest must agree).
_PER_MEMBER = (
    "q_position_m2ps",
    "dvl_sigma_mps",
    "q_scale_1ps",
    "q_bias_rad2ps",
    "q_misalignment_rad2ps",
    "usbl_var_scale",
    "sonar_var_scale",
    "default_fix_var_m2",
    "lost_process_var_m2ps",
    "init_position_var_m2",
    "init_scale_sigma",
    "init_bias_sigma_rad",
    "init_misalignment_sigma_rad",
    "output_cov_scale",
    "model_q_scale",
)


@dataclass(frozen=True)
class EkfParams(FixGateSettings):
    """Noise, gating and latency settings of the EKF (per axis; units in the names).

    ``q_position_m2ps``: position random walk (unmodelled motion); ``dvl_sigma_mps``: DVL noise;
    ``q_scale_1ps`` / ``q_bias_rad2ps`` / ``q_misalignment_rad2ps``: random walks of the scale,
    the heading bias and the mounting misalignment; ``usbl_var_scale`` / ``sonar_var_scale``:
    multipliers on the fixes' own variances. The ``init_*`` values set the initial covariance.
    ``latency_compensation`` / ``history_s``: delayed fixes (module docstring).
    ``output_cov_scale``: multiplier of the reported position covariance.
    ``model_q_scale``: weight of a propagation model's predictive variance in the position
    process noise (0: constant Q; module docstring, "Hybrid propagation"). Raises
    ConfigError on a bad value.
    """

    q_position_m2ps: float = 1e-3
    dvl_sigma_mps: float = 0.02
    q_scale_1ps: float = 1e-6
    q_bias_rad2ps: float = 1e-6
    q_misalignment_rad2ps: float = 0.0
    usbl_var_scale: float = 1.0
    sonar_var_scale: float = 1.0
    default_fix_var_m2: float = 1.0
    lost_process_var_m2ps: float = 1.0
    gating: bool = True
    gate_probability: float = 0.999
    gate_max_rejections: int = 5
    init_position_var_m2: float = 0.01
    init_scale_sigma: float = 0.05
    init_bias_sigma_rad: float = math.radians(5.0)
    init_misalignment_sigma_rad: float = math.radians(3.0)
    latency_compensation: bool = True
    history_s: float = 5.0
    output_cov_scale: float = 1.0
    model_q_scale: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("gating", "gate_max_rejections", "latency_compensation"):
                continue
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"EkfParams.{f.name} must be finite and >= 0, got {v}")
        for name in (
            "usbl_var_scale",
            "sonar_var_scale",
            "default_fix_var_m2",
            "lost_process_var_m2ps",
            "history_s",
            "output_cov_scale",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"EkfParams.{name} must be > 0")
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError(
                f"EkfParams.gate_probability must be in (0, 1), got {self.gate_probability}"
            )
        if self.gate_max_rejections < 0:
            raise ConfigError("EkfParams.gate_max_rejections must be >= 0")


@dataclass(frozen=True)
class EkfState:
    """Mean (5,) and covariance (5, 5) after ``step`` (read-only copies), at ``t_s``."""

    mean: FloatArray
    covariance: FloatArray
    step: int = -1
    t_s: float = 0.0

    def __post_init__(self) -> None:
        mean = _frozen(self.mean)
        cov = _frozen(self.covariance)
        if mean.shape != (N_STATES,) or cov.shape != (N_STATES, N_STATES):
            raise EstimatorError(
                f"EkfState needs mean ({N_STATES},) and covariance ({N_STATES}, {N_STATES}), "
                f"got {mean.shape}, {cov.shape}"
            )
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "covariance", cov)


def _initial(p0_ne: FloatArray, params: EkfParams) -> tuple[FloatArray, FloatArray]:
    mean = np.array([p0_ne[0], p0_ne[1], 1.0, 0.0, 0.0], dtype=np.float64)
    cov = np.diag(
        [
            params.init_position_var_m2,
            params.init_position_var_m2,
            params.init_scale_sigma**2,
            params.init_bias_sigma_rad**2,
            params.init_misalignment_sigma_rad**2,
        ]
    )
    return mean, cov


def initial_state(p0_ne: FloatArray, params: EkfParams, t0_s: float = 0.0) -> EkfState:
    """Start at ``p0_ne`` with scale 1, angles 0 and the ``init_*`` covariance."""
    mean, cov = _initial(p0_ne, params)
    return EkfState(mean, cov, -1, t0_s)


@dataclass(frozen=True)
class DvlStep:
    """One step's propagation input: INS heading, DVL body [vx, vy], dt, hold variance.

    ``usable`` False = no valid (or held) DVL: the step does not move. ``increment_ne_m``: a
    propagation model's north/east increment of the step, used instead of the DVL's
    ``R(psi) v dt`` (heading and velocity are then ignored); ``model_var_ne_m2`` its
    predictive variance per axis (module docstring, "Hybrid propagation").
    """

    heading_rad: float
    velocity_xy_mps: tuple[float, float]
    dt_s: float
    hold_var_m2: float = 0.0
    usable: bool = True
    increment_ne_m: tuple[float, float] | None = None
    model_var_ne_m2: tuple[float, float] = (0.0, 0.0)

    @property
    def displacement_ne_m(self) -> tuple[float, float]:
        """``d``: the step's increment before the calibration states."""
        if self.increment_ne_m is not None:
            return self.increment_ne_m
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        vx, vy = self.velocity_xy_mps
        return (self.dt_s * (c * vx - s * vy), self.dt_s * (s * vx + c * vy))


@dataclass(frozen=True)
class PositionFix:
    """A USBL or sonar fix [north_m, east_m] with its per-axis variance (m^2)."""

    kind: FixKind
    ne: tuple[float, float]
    var_m2: float


@dataclass(frozen=True)
class EkfUpdate:
    """What :func:`update` did: the new state (the old one if rejected) and the test."""

    state: EkfState
    accepted: bool
    reason: FixReason
    mahalanobis_d2: float
    innovation: FloatArray


# --------------------------------------------------------------------------------------------
# Models and Jacobians
# --------------------------------------------------------------------------------------------
def transition(mean: FloatArray, u: DvlStep) -> FloatArray:
    """The nominal state after one step (5,); see the module docstring."""
    x = np.array(mean, dtype=np.float64)
    if not u.usable:
        return x
    a = x[3] + x[4]
    c, s = math.cos(a), math.sin(a)
    dn, de = u.displacement_ne_m
    x[0] += x[2] * (c * dn - s * de)
    x[1] += x[2] * (s * dn + c * de)
    return x


def transition_jacobian(mean: FloatArray, u: DvlStep) -> FloatArray:
    """Analytic d transition / d state (5, 5) at ``mean``: the error-state ``F``."""
    f = np.eye(N_STATES)
    if not u.usable:
        return f
    a = float(mean[3]) + float(mean[4])
    c, s = math.cos(a), math.sin(a)
    dn, de = u.displacement_ne_m
    rn, re = c * dn - s * de, s * dn + c * de  # R d
    f[0, 2], f[1, 2] = rn, re
    for j in _ANGLES:  # s R' d = s J R d
        f[0, j], f[1, j] = -mean[2] * re, mean[2] * rn
    return f


def process_noise(mean: FloatArray, u: DvlStep, params: EkfParams) -> FloatArray:
    """Q (5, 5) of one step."""
    if u.usable:
        qp = (
            params.q_position_m2ps * u.dt_s
            + (u.dt_s * float(mean[2]) * params.dvl_sigma_mps) ** 2
            + u.hold_var_m2
        )
        qn = qp + params.model_q_scale * u.model_var_ne_m2[0]
        qe = qp + params.model_q_scale * u.model_var_ne_m2[1]
    else:
        qn = qe = params.lost_process_var_m2ps * u.dt_s
    return np.diag(
        [
            qn,
            qe,
            params.q_scale_1ps * u.dt_s,
            params.q_bias_rad2ps * u.dt_s,
            params.q_misalignment_rad2ps * u.dt_s,
        ]
    )


# --------------------------------------------------------------------------------------------
# Predict / update (new states, inputs untouched)
# --------------------------------------------------------------------------------------------
def predict(state: EkfState, u: DvlStep, params: EkfParams) -> EkfState:
    """Propagate one step; returns a new state (``state`` is not modified)."""
    f = transition_jacobian(state.mean, u)
    cov = f @ state.covariance @ f.T + process_noise(state.mean, u, params)
    return EkfState(
        transition(state.mean, u), 0.5 * (cov + cov.T), state.step + 1, state.t_s + u.dt_s
    )


def _joseph(
    mean: FloatArray, cov: FloatArray, y: FloatArray, r: float
) -> tuple[FloatArray, FloatArray]:
    s = cov[:2, :2] + r * np.eye(2)
    k = np.linalg.solve(s, cov[:2, :]).T  # P H^T S^-1 (S symmetric)
    ikh = np.eye(N_STATES) - k @ _H
    new_cov = ikh @ cov @ ikh.T + r * (k @ k.T)
    new_mean = mean + k @ y  # injection of the error estimate
    for j in _ANGLES:
        new_mean[j] = float(wrap_angle(new_mean[j]))
    return new_mean, 0.5 * (new_cov + new_cov.T)


def fix_noise(fix: PositionFix, params: EkfParams) -> float:
    """The per-axis variance R (m^2) a fix is blended with (its own, or the default, scaled)."""
    var_ok = math.isfinite(fix.var_m2) and fix.var_m2 > 0
    return (fix.var_m2 if var_ok else params.default_fix_var_m2) * params.var_scale(fix.kind)


def update(
    state: EkfState,
    fix: PositionFix,
    params: EkfParams,
    *,
    residual: Residual = np.subtract,
    force: bool = False,
    gate: bool = True,
) -> EkfUpdate:
    """Blend one position fix (Joseph form); returns a new state, never mutates ``state``.

    A fix with a non-finite position is rejected (``INVALID``); with gating on (and ``gate``),
    one whose ``d2`` exceeds the gate is rejected (``GATED``) unless ``force``: then it is
    taken and the position covariance is first widened by the squared innovation
    (``REACQUIRED``). ``gate`` False re-applies a fix already decided (re-propagation).
    """
    z = np.asarray(fix.ne, dtype=np.float64)
    if not np.all(np.isfinite(z)):
        return EkfUpdate(state, False, FixReason.INVALID, math.nan, np.full(2, np.nan))
    r = fix_noise(fix, params)
    y = np.asarray(residual(z, _H @ state.mean), dtype=np.float64)
    cov = np.array(state.covariance)
    s = cov[:2, :2] + r * np.eye(2)
    d2 = float(y @ np.linalg.solve(s, y))
    reason = FixReason.ACCEPTED
    if gate and params.gating and not d2 <= params.gate_d2:
        if not force:
            return EkfUpdate(state, False, FixReason.GATED, d2, y)
        reason = FixReason.REACQUIRED
    elif not gate and force:  # re-applying a fix that was taken despite the gate
        reason = FixReason.REACQUIRED
    if reason is FixReason.REACQUIRED:
        cov[0, 0] += y[0] ** 2
        cov[1, 1] += y[1] ** 2
    mean, new_cov = _joseph(np.array(state.mean), cov, y, r)
    return EkfUpdate(EkfState(mean, new_cov, state.step, state.t_s), True, reason, d2, y)


# --------------------------------------------------------------------------------------------
# Whole trajectories
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EkfRun:
    """Per-step outputs over one trajectory: positions (N, 2), per-axis variance (N, 2) and
    the full position covariance (N, 2, 2) (both scaled by ``output_cov_scale``), states (N, 5),
    and fix decisions counted ``"<kind>_<reason>"``."""

    positions_ne_m: FloatArray
    variance_ne_m2: FloatArray
    covariance_ne_m2: FloatArray
    states: FloatArray
    counts: dict[str, int]


def _pair(a: FloatArray) -> tuple[float, float]:
    return float(a[0]), float(a[1])


@dataclass(frozen=True)
class Arrival:
    """A fix arriving at some step, with the step of its time of validity (``valid_step``;
    None: rejected for ``reason``)."""

    fix: PositionFix
    valid_step: int | None
    reason: FixReason = FixReason.ACCEPTED


class EkfInputs:
    """One trajectory's propagation inputs and fixes, prepared once (reused while tuning).

    The fixes of step ``i`` are those that *arrived* there; with latency information and
    ``latency_compensation``, each one's ``valid_step`` is the step whose end time is nearest
    to its arrival time minus its latency, within ``history_s``.

    ``prediction``: a propagation model's increments and variances over the trajectory (see
    :func:`model_prediction`); the filter then propagates with them instead of the DVL's
    (module docstring, "Hybrid propagation"), and a step the model has no increment for
    (NaN) is a lost step.
    """

    def __init__(
        self,
        traj: Trajectory,
        dr_settings: DeadReckoningSettings | None = None,
        *,
        latency_compensation: bool = True,
        history_s: float = 5.0,
        prediction: Prediction | None = None,
    ) -> None:
        settings = dr_settings if dr_settings is not None else DeadReckoningSettings()
        settings = dataclasses.replace(settings, full_rotation=False)
        dr = DeadReckoning(traj.feature_names, settings)
        held = dr.held_inputs(traj.x, traj.dt_s)
        self.traj = traj
        dt = traj.dt_s  # the trajectory's own step durations
        with np.errstate(invalid="ignore"):
            hold = dt**2 * (settings.hold_accel_sigma_mps2 * held.age_s) ** 2
        self.dt = dt
        self.hold_var = np.where(held.usable, hold, 0.0)
        if prediction is None:
            psi = held.heading_rad
            vx, vy = held.velocity_body_mps[:, 0], held.velocity_body_mps[:, 1]
            c, s = np.cos(psi), np.sin(psi)
            #: ``d`` per step (N, 2): the increment before the calibration states.
            self.increment_ne = np.stack([dt * (c * vx - s * vy), dt * (s * vx + c * vy)], axis=1)
            self.usable = held.usable
            #: The model's predictive variance per step and axis (N, 2); 0 without a model.
            self.model_var = np.zeros((traj.n_steps, 2))
        else:
            pred = as_prediction(prediction, traj.n_steps)
            inc = np.asarray(pred.increment_m, dtype=np.float64)
            self.usable = np.all(np.isfinite(inc), axis=1)
            self.increment_ne = np.where(self.usable[:, None], inc, 0.0)
            var = (
                np.zeros_like(inc)
                if pred.variance_m2 is None
                else np.asarray(pred.variance_m2, dtype=np.float64)
            )
            ok = self.usable[:, None] & np.isfinite(var)
            self.model_var = np.where(ok, np.maximum(var, 0.0), 0.0)
            # The model's own variance (weighted by model_q_scale) carries its hold rule,
            # as in the online filter.
            self.hold_var = np.zeros(traj.n_steps)
        self.latency_compensation = latency_compensation
        t = traj.t_s
        #: Per step: the oldest step still in the history (end time within ``history_s``).
        self.history_start = np.minimum(
            np.searchsorted(t, t - history_s, side="right"), np.arange(len(t))
        ).astype(np.int64)
        #: Most steps the history ever holds (the ring buffers' depth).
        self.history_steps = (
            int(np.max(np.arange(len(t)) - self.history_start)) + 1 if len(t) else 1
        )
        self.has_usbl = has_fix(traj.usbl_ne)
        self.has_sonar = has_fix(traj.sonar_ne)
        self._fixes: dict[int, list[Arrival]] = {}
        sources = (
            (FixKind.USBL, traj.usbl_ne, traj.usbl_var_m2, traj.usbl_latency_s, self.has_usbl),
            (FixKind.SONAR, traj.sonar_ne, traj.sonar_var_m2, traj.sonar_latency_s, self.has_sonar),
        )
        for i in np.flatnonzero(self.has_usbl | self.has_sonar).tolist():
            row = []
            for kind, ne, var, lat, present in sources:  # USBL first, as in the fusion estimator
                if not present[i]:
                    continue
                fix = PositionFix(kind, _pair(ne[i]), float(var[i]))
                row.append(self._arrival(fix, i, t, None if lat is None else float(lat[i])))
            self._fixes[i] = row

    def _arrival(self, fix: PositionFix, i: int, t: FloatArray, latency_s: float | None) -> Arrival:
        if not self.latency_compensation or latency_s is None or not math.isfinite(latency_s):
            return Arrival(fix, i)
        lo = int(self.history_start[i])
        k = nearest_step(
            t[lo : i + 1].tolist(),
            float(t[i]) - latency_s,
            0.5 * float(self.dt[lo]),
            0.5 * float(self.dt[i]),
        )
        if isinstance(k, FixReason):
            return Arrival(fix, None, k)
        return Arrival(fix, lo + k)

    def dvl_step(self, i: int) -> DvlStep:
        """Propagation input of step ``i`` (as an increment)."""
        return DvlStep(
            0.0,
            (0.0, 0.0),
            float(self.dt[i]),
            float(self.hold_var[i]),
            bool(self.usable[i]),
            (float(self.increment_ne[i, 0]), float(self.increment_ne[i, 1])),
            (float(self.model_var[i, 0]), float(self.model_var[i, 1])),
        )

    def arrivals(self, i: int) -> list[Arrival]:
        """Fixes arriving at step ``i`` (USBL first), with their validity steps."""
        return self._fixes.get(i, [])

    def fixes(self, i: int) -> list[PositionFix]:
        """Fixes arriving at step ``i`` (USBL first, as in the fusion estimator)."""
        return [a.fix for a in self.arrivals(i)]


def _inputs(traj: Trajectory | EkfInputs, params: EkfParams) -> EkfInputs:
    if isinstance(traj, EkfInputs):
        if traj.latency_compensation != params.latency_compensation:
            raise ConfigError(
                "EkfInputs were prepared with latency_compensation="
                f"{traj.latency_compensation}, the parameters say {params.latency_compensation}"
            )
        return traj
    return EkfInputs(
        traj, latency_compensation=params.latency_compensation, history_s=params.history_s
    )


def run_ekf_reference(
    traj: Trajectory | EkfInputs,
    params: EkfParams | None = None,
    model: PropagationModel | None = None,
) -> EkfRun:
    """Run the EKF through the online estimator
    (:class:`companion.fusion.ekf_online.EkfEstimator`, :func:`predict` / :func:`update` with an
    explicit history): slow, clear, and the reference for :func:`run_ekf_batch`. Fixes are
    offered at their arrival step with their time of validity, USBL first. ``model``: the
    hybrid filter's propagation model, stepped row by row (the batch run's ``EkfInputs``
    then take its ``predict`` of the same trajectory)."""
    from companion.fusion.drive import fix_arrays, fixes_at
    from companion.fusion.ekf_online import EkfEstimator

    prm = params if params is not None else EkfParams()
    inp = _inputs(traj, prm)
    tr = inp.traj
    n = tr.n_steps
    states = np.empty((n, N_STATES))
    cov_out = np.empty((n, 2, 2))
    t = tr.t_s
    t0 = float(t[0] - tr.dt_s[0]) if n else 0.0
    ekf = EkfEstimator(prm, tr.p0_ne, t0, tr.feature_names, model=model)
    sources = fix_arrays(tr)
    for i in range(n):
        ekf.step(tr.x[i], float(tr.dt_s[i]))
        for kind, ne, var, valid in fixes_at(sources, i, float(t[i])):
            ekf.fix(kind, ne, var, valid_time_s=valid)  # used only with latency compensation
        st = ekf.state
        states[i] = st.mean
        cov_out[i] = st.covariance[:2, :2]
    cov_out *= prm.output_cov_scale
    var_out = np.stack([cov_out[:, 0, 0], cov_out[:, 1, 1]], axis=1)
    return EkfRun(states[:, :2].copy(), var_out, cov_out, states, ekf.counts)


@dataclass(frozen=True)
class EkfBatchRun:
    """:func:`run_ekf_batch`'s outputs for M parameter sets: positions (M, N, 2), position
    covariances (M, N, 2, 2) (scaled by ``output_cov_scale``), states (M, N, 5), counts per set."""

    positions_ne_m: FloatArray
    covariance_ne_m2: FloatArray
    states: FloatArray
    counts: list[dict[str, int]]

    def member(self, m: int) -> EkfRun:
        """The run of parameter set ``m``."""
        cov = self.covariance_ne_m2[m]
        var = np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1)
        return EkfRun(
            self.positions_ne_m[m].copy(), var, cov.copy(), self.states[m].copy(), self.counts[m]
        )


class _Members:
    """Per-set parameter arrays (M,) of a batch (the :data:`_PER_MEMBER` fields), and the
    settings all sets share."""

    q_position_m2ps: FloatArray
    dvl_sigma_mps: FloatArray
    q_scale_1ps: FloatArray
    q_bias_rad2ps: FloatArray
    q_misalignment_rad2ps: FloatArray
    usbl_var_scale: FloatArray
    sonar_var_scale: FloatArray
    default_fix_var_m2: FloatArray
    lost_process_var_m2ps: FloatArray
    init_position_var_m2: FloatArray
    init_scale_sigma: FloatArray
    init_bias_sigma_rad: FloatArray
    init_misalignment_sigma_rad: FloatArray
    output_cov_scale: FloatArray
    model_q_scale: FloatArray

    def __init__(self, params: Sequence[EkfParams]) -> None:
        if not params:
            raise ConfigError("run_ekf_batch: no parameter sets")
        first = params[0]
        for f in dataclasses.fields(first):
            if f.name in _PER_MEMBER:
                continue
            if any(getattr(p, f.name) != getattr(first, f.name) for p in params[1:]):
                raise ConfigError(f"run_ekf_batch: every parameter set must share {f.name}")
        self.shared = first
        for name in _PER_MEMBER:
            setattr(self, name, np.array([getattr(p, name) for p in params], dtype=np.float64))
        self.m = len(params)


def run_ekf_batch(traj: Trajectory | EkfInputs, params: Sequence[EkfParams]) -> EkfBatchRun:
    """Run the EKF over a trajectory for M parameter sets at once (vectorised over the sets).

    The sets may differ in their noise, scales, initial covariances and output scale; gating,
    latency handling and history must agree (ConfigError otherwise), so every set rewinds at
    the same steps. Same result as :func:`run_ekf_reference` per set, up to rounding.

    Arrays keep the set index last (mean (5, M), covariance (5, 5, M)), so every term of the
    module docstring's equations is one elementwise operation over the sets: ``F`` touches
    rows 0-1 only, and ``H = [I 0]``, so neither needs a matrix product.
    """
    pm = _Members(params)
    prm = pm.shared
    inp = _inputs(traj, prm)
    n, m = inp.traj.n_steps, pm.m
    ns = N_STATES
    mean = np.zeros((ns, m))
    cov = np.zeros((ns, ns, m))
    for k, p in enumerate(params):
        mk, ck = _initial(inp.traj.p0_ne, p)
        mean[:, k], cov[:, :, k] = mk, ck
    depth = inp.history_steps + 1
    h_mean = np.empty((depth, ns, m))
    h_cov = np.empty((depth, ns, ns, m))
    taken: dict[int, list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]]] = {}
    out_state = np.empty((n, ns, m))
    out_cov = np.empty((n, 2, 2, m))
    counts: list[Counter[str]] = [Counter() for _ in range(m)]
    in_row = np.zeros(m, dtype=np.int64)
    gate_d2 = prm.gate_d2 if prm.gating else math.inf
    max_rej = prm.gate_max_rejections
    sig2 = pm.dvl_sigma_mps**2
    rows = list(
        zip(
            inp.increment_ne[:, 0].tolist(), inp.increment_ne[:, 1].tolist(), inp.dt.tolist(),
            inp.hold_var.tolist(), inp.usable.tolist(), inp.model_var[:, 0].tolist(),
            inp.model_var[:, 1].tolist(), strict=True,
        )
    )  # fmt: skip
    qm = pm.model_q_scale

    def step(j: int) -> None:
        """Predict one step: nominal state and error covariance ``F P F' + Q``."""
        dn, de, dt, hv, ok, mvn, mve = rows[j]
        if ok:
            ang = mean[3] + mean[4]
            c, s = np.cos(ang), np.sin(ang)
            rn, re = c * dn - s * de, s * dn + c * de
            sc = mean[2]
            a0, a1 = rn, re  # d p / d scale
            b0, b1 = -sc * re, sc * rn  # d p / d angle (heading bias and mount)
            p2, p34 = cov[2], cov[3] + cov[4]  # (ns, m)
            w0 = a0 * p2 + b0 * p34  # rows of G P
            w1 = a1 * p2 + b1 * p34
            wg00 = w0[2] * a0 + (w0[3] + w0[4]) * b0
            wg01 = w0[2] * a1 + (w0[3] + w0[4]) * b1
            wg11 = w1[2] * a1 + (w1[3] + w1[4]) * b1
            cov[0] += w0
            cov[1] += w1
            cov[:, 0] += w0
            cov[:, 1] += w1
            qp = pm.q_position_m2ps * dt + (dt * sc) ** 2 * sig2 + hv
            cov[0, 0] += wg00 + qp + qm * mvn
            cov[0, 1] += wg01
            cov[1, 0] += wg01
            cov[1, 1] += wg11 + qp + qm * mve
            mean[0] += sc * a0
            mean[1] += sc * a1
        else:
            ql = pm.lost_process_var_m2ps * dt
            cov[0, 0] += ql
            cov[1, 1] += ql
        cov[2, 2] += pm.q_scale_1ps * dt
        cov[3, 3] += pm.q_bias_rad2ps * dt
        cov[4, 4] += pm.q_misalignment_rad2ps * dt

    def blend(z: FloatArray, r: FloatArray, apply: FloatArray, force: FloatArray) -> None:
        """Joseph update of the sets in ``apply``, widening those in ``force`` first:
        ``P - K A' - A K' + K S K'`` with ``A = P H'``, ``K = A S^-1``."""
        nonlocal mean, cov
        y0, y1 = z[0] - mean[0], z[1] - mean[1]
        c2 = cov.copy()
        if force.any():
            c2[0, 0] += np.where(force, y0**2, 0.0)
            c2[1, 1] += np.where(force, y1**2, 0.0)
        s00, s01, s11 = c2[0, 0] + r, c2[0, 1], c2[1, 1] + r
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        a0, a1 = c2[:, 0], c2[:, 1]  # (ns, m): columns of P H'
        k0 = a0 * i00 + a1 * i01
        k1 = a0 * i01 + a1 * i11
        ka = k0[:, None] * a0[None, :] + k1[:, None] * a1[None, :]  # K A'
        ks0 = k0 * s00 + k1 * s01  # K S
        ks1 = k0 * s01 + k1 * s11
        ksk = ks0[:, None] * k0[None, :] + ks1[:, None] * k1[None, :]
        nc = c2 - ka - ka.transpose(1, 0, 2) + ksk
        nc = 0.5 * (nc + nc.transpose(1, 0, 2))
        nm = mean + k0 * y0 + k1 * y1
        for ax in _ANGLES:
            nm[ax] = wrap_angle(nm[ax])
        if apply.all():
            mean, cov = nm, nc
        else:
            mean = np.where(apply, nm, mean)
            cov = np.where(apply, nc, cov)

    def decide(z: FloatArray, r: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Gate one new fix for every set: (apply, force, reason codes 0/1/2)."""
        y0, y1 = z[0] - mean[0], z[1] - mean[1]
        s00, s01, s11 = cov[0, 0] + r, cov[0, 1], cov[1, 1] + r
        det = s00 * s11 - s01 * s01
        d2 = (s11 * y0**2 - 2.0 * s01 * y0 * y1 + s00 * y1**2) / det
        reject = ~(d2 <= gate_d2)
        force = reject & (max_rej > 0) & (in_row >= max_rej)
        gated = reject & ~force
        in_row[:] = np.where(gated, in_row + 1, 0)
        return ~gated, force, np.where(gated, 2, np.where(force, 1, 0))

    names = (FixReason.ACCEPTED.value, FixReason.REACQUIRED.value, FixReason.GATED.value)
    for i in range(n):
        step(i)
        h_mean[i % depth], h_cov[i % depth] = mean, cov
        for a in inp.arrivals(i):
            if a.valid_step is None:
                for cnt in counts:
                    cnt[f"{a.fix.kind.value}_{a.reason.value}"] += 1
                continue
            # One fix at a time, each with its own walk back (as the online EKF does).
            k0 = int(a.valid_step)
            if k0 < i:
                mean, cov = h_mean[k0 % depth].copy(), h_cov[k0 % depth].copy()
            z = np.asarray(a.fix.ne, dtype=np.float64)
            var_ok = math.isfinite(a.fix.var_m2) and a.fix.var_m2 > 0
            base = np.full(m, a.fix.var_m2) if var_ok else pm.default_fix_var_m2
            scale = pm.usbl_var_scale if a.fix.kind is FixKind.USBL else pm.sonar_var_scale
            r = base * scale
            apply, force, code = decide(z, r)
            tag = a.fix.kind.value
            for k, c in enumerate(code.tolist()):
                counts[k][f"{tag}_{names[c]}"] += 1
            blend(z, r, apply, force)
            taken.setdefault(k0, []).append((z, r, apply, force))
            h_mean[k0 % depth], h_cov[k0 % depth] = mean, cov
            for j in range(k0 + 1, i + 1):
                step(j)
                for zj, rj, applyj, forcej in taken.get(j, []):
                    blend(zj, rj, applyj, forcej)
                h_mean[j % depth], h_cov[j % depth] = mean, cov
        taken.pop(i - depth, None)
        out_state[i] = mean
        out_cov[i] = cov[:2, :2]
    states = np.ascontiguousarray(out_state.transpose(2, 0, 1))  # (m, n, ns)
    covs = np.ascontiguousarray(out_cov.transpose(3, 0, 1, 2))  # (m, n, 2, 2)
    covs *= pm.output_cov_scale[:, None, None, None]
    return EkfBatchRun(states[:, :, :2].copy(), covs, states, [dict(c) for c in counts])


def run_ekf(traj: Trajectory | EkfInputs, params: EkfParams | None = None) -> EkfRun:
    """Run the EKF over a trajectory (:func:`run_ekf_batch` with one parameter set)."""
    prm = params if params is not None else EkfParams()
    return run_ekf_batch(traj, [prm]).member(0)


# --------------------------------------------------------------------------------------------
# Tuning on training folds
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EkfTuneResult:
    """Tuned EKF parameters and their cross-validation scores (RMSE, m); ``mean_val_nees``:
    the mean NEES of the tuned filter on the validation folds before scaling (2 = honest),
    from which ``params.output_cov_scale`` was set."""

    params: EkfParams
    fold_scores: tuple[float, ...]
    mean_val_rmse: float
    n_evals: int
    seconds: float
    seed: int
    folds: tuple[Fold, ...]
    mean_val_nees: float = math.nan


#: Tuned quantities (log10) and their default bounds.
TUNED: tuple[tuple[str, tuple[float, float]], ...] = (
    ("q_position_m2ps", (-5.0, 0.0)),
    ("q_drift_1ps", (-10.0, -3.0)),  # q_scale_1ps and q_bias_rad2ps together
    ("usbl_var_scale", (-1.0, 1.5)),
    ("sonar_var_scale", (-1.0, 1.5)),
)


def params_from(theta: FloatArray, base: EkfParams) -> EkfParams:
    """``base`` with the :data:`TUNED` quantities set to ``10 ** theta`` (one drift for the
    scale and the heading bias)."""
    q_pos, q_drift, su, ss = (10.0 ** float(v) for v in theta)
    return dataclasses.replace(
        base,
        q_position_m2ps=q_pos,
        q_scale_1ps=q_drift,
        q_bias_rad2ps=q_drift,
        usbl_var_scale=su,
        sonar_var_scale=ss,
    )


def _nees_sum(run: EkfRun, truth: FloatArray) -> tuple[float, int]:
    ok = np.all(np.isfinite(truth), axis=1)
    e = run.positions_ne_m[ok] - truth[ok]
    p = run.covariance_ne_m2[ok]
    det = p[:, 0, 0] * p[:, 1, 1] - p[:, 0, 1] ** 2
    v = p[:, 1, 1] * e[:, 0] ** 2 - 2 * p[:, 0, 1] * e[:, 0] * e[:, 1] + p[:, 0, 0] * e[:, 1] ** 2
    return float(np.sum(v / det)), int(ok.sum())


class _EkfObjective:
    """Mean over folds of the pooled validation RMSE, for a population of parameter vectors
    at once (DE's ``vectorized``: ``theta`` is (P, S), the result (S,))."""

    def __init__(self, folds: Sequence[Sequence[EkfInputs]], base: EkfParams) -> None:
        self.folds = folds
        self.base = base

    def fold_scores_batch(self, thetas: FloatArray) -> FloatArray:
        """(folds, S) pooled validation RMSE per fold and parameter vector."""
        sets = [params_from(th, self.base) for th in np.atleast_2d(thetas)]
        out = np.empty((len(self.folds), len(sets)))
        for f, fold in enumerate(self.folds):
            sse = np.zeros(len(sets))
            n = 0
            for inp in fold:
                est = run_ekf_batch(inp, sets).positions_ne_m
                truth = inp.traj.truth_ne
                ok = np.all(np.isfinite(truth), axis=1)
                err = est[:, ok] - truth[None, ok]
                with np.errstate(invalid="ignore", over="ignore"):
                    part = np.sum(err**2, axis=(1, 2))
                sse += np.where(np.isfinite(part), part, np.inf)
                n += int(ok.sum())
            out[f] = np.sqrt(sse / n)
        return out

    def fold_scores(self, theta: FloatArray) -> list[float]:
        return [float(v) for v in self.fold_scores_batch(np.asarray(theta)[None, :])[:, 0]]

    def __call__(self, thetas: FloatArray) -> FloatArray:
        th = np.asarray(thetas, dtype=np.float64)
        if th.ndim == 1:
            return np.asarray(np.mean(self.fold_scores_batch(th[None, :]), axis=0)[0])
        return np.asarray(np.mean(self.fold_scores_batch(th.T), axis=0))


def tune_ekf(
    trajectories: Sequence[Trajectory],
    folds: int = 5,
    seed: int = 0,
    *,
    base: EkfParams | None = None,
    dr_settings: DeadReckoningSettings | None = None,
    bounds: Sequence[tuple[float, float]] | None = None,
    maxiter: int = 15,
    popsize: int = 5,
    workers: int = 1,
) -> EkfTuneResult:
    """Tune the EKF noise (log10 of :data:`TUNED`) by differential evolution on K folds, then
    the scale of its reported covariance.

    Like :func:`calib.alpha_beta.fit_alpha_beta`: the objective is the mean over folds of the
    pooled RMSE on each fold's held-out training trajectories (the EKF has no other trained
    part); the whole population of a generation runs as one batch. The output covariance
    scale is the mean NEES / 2 of the tuned filter on those same held-out trajectories. Only
    the trajectories given are used. Raises
    ConfigError on a bad split or bounds, EstimatorError if a fold has no reference rows.
    """
    del workers  # the population is vectorised; kept for callers that pass it
    started = time.perf_counter()
    prm = base if base is not None else EkfParams()
    by_name = {t.name: t for t in trajectories}
    if len(by_name) != len(trajectories):
        raise ConfigError("tune_ekf: trajectory names must be unique")
    split = kfold_trajectories([t.name for t in trajectories], folds, seed)
    fold_inputs = [
        [
            EkfInputs(
                by_name[name],
                dr_settings,
                latency_compensation=prm.latency_compensation,
                history_s=prm.history_s,
            )
            for name in f.validation
        ]
        for f in split
    ]
    for f, fold in zip(split, fold_inputs, strict=True):
        if not any(np.all(np.isfinite(inp.traj.truth_ne), axis=1).any() for inp in fold):
            raise EstimatorError(f"tune_ekf: fold {f.index} has no reference rows")
    b = list(bounds) if bounds is not None else [bnd for _, bnd in TUNED]
    if len(b) != len(TUNED):
        raise ConfigError(f"tune_ekf: need {len(TUNED)} bounds ({', '.join(n for n, _ in TUNED)})")
    from calib.search import run_de  # SciPy: only where tuning happens

    objective = _EkfObjective(fold_inputs, dataclasses.replace(prm, output_cov_scale=1.0))
    found = run_de(
        objective, b, seed=seed, maxiter=maxiter, popsize=popsize, tol=1e-3, polish=False,
        vectorized=True,
    )  # fmt: skip
    best = found.x
    scores = objective.fold_scores(best)
    tuned = params_from(best, objective.base)
    total, rows = 0.0, 0
    for fold in fold_inputs:
        for inp in fold:
            s, k = _nees_sum(run_ekf(inp, tuned), inp.traj.truth_ne)
            total, rows = total + s, rows + k
    mean_nees = total / rows if rows else math.nan
    scale = mean_nees / 2.0 if math.isfinite(mean_nees) and mean_nees > 0 else 1.0
    return EkfTuneResult(
        params=dataclasses.replace(tuned, output_cov_scale=scale),
        fold_scores=tuple(scores),
        mean_val_rmse=float(np.mean(scores)),
        n_evals=found.n_evals,
        seconds=time.perf_counter() - started,
        seed=seed,
        folds=split,
        mean_val_nees=mean_nees,
    )


# --------------------------------------------------------------------------------------------
# Parameter files
# --------------------------------------------------------------------------------------------
PARAMS_FORMAT = "companion-ekf-params"
PARAMS_VERSION = 1


def save_ekf_params(
    path: str | Path, params: EkfParams, info: Mapping[str, object] | None = None
) -> Path:
    """Write ``params`` (and what they were fitted on, ``info``) as JSON; returns the path."""
    return save_params_file(path, PARAMS_FORMAT, PARAMS_VERSION, params, info)


def load_ekf_params(path: str | Path) -> EkfParams:
    """Read a file of :func:`save_ekf_params`; ConfigError naming the file on any fault."""
    return load_params_file(path, PARAMS_FORMAT, PARAMS_VERSION, EkfParams)
