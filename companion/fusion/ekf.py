"""The EKF baseline: DVL dead reckoning with scale and heading-bias states, USBL/sonar updates.

State ``x = [north_m, east_m, dvl_scale, heading_bias_rad]``. Per 20 Hz step, with the INS
heading ``psi``, the DVL body velocity ``v = [vx, vy]`` (forward, starboard) and ``dt``::

    predict:  p' = p + dt * s * R(psi + b) v          R(a) = [[cos a, -sin a], [sin a, cos a]]
              s' = s,  b' = b                         (random walks)
              F  = I + [[0, 0, dt R v,  dt s R' v], ...]   R'(a) = dR/da
              P' = F P F^T + Q,  Q = diag(q_p dt + (dt s sigma_v)^2 + h, same, q_s dt, q_b dt)
    update:   z = H x + noise, H = [I_2 0],  R = var_m2 * scale_kind * I_2
              y = residual(z, H x),  S = H P H^T + R,  d2 = y^T S^-1 y  (gate: chi-square, 2 dof)
              K = P H^T S^-1,  x' = x + K y,  P' = (I - K H) P (I - K H)^T + K R K^T   (Joseph)

``h`` is the extra position variance of a held DVL sample (the dead-reckoning hold rule of
:mod:`models.dead_reckoning`: the last valid velocity/heading is held for ``hold_s``, with a
variance growing with its age); past the hold the step does not move and the position variance
grows by ``lost_process_var_m2ps * dt``. The rotation uses the heading only (horizontal DVL
velocity); pitch/roll are left to the dead-reckoning model's full-rotation option.

Not included, on purpose: a north/east velocity-bias (current) state. Bottom-track DVL measures
velocity over the ground, so current does not enter the measurement, and a constant body-frame
DVL bias is mostly absorbed by the scale and heading-bias states; an extra state would be weakly
observable between ~1 Hz fixes. The lever arm of the USBL transponder is applied upstream, where
the fix is formed.

Style (Stone Soup): :func:`predict` and :func:`update` take frozen states and return new ones,
never mutating their inputs; ``residual=`` is the hook for measurements with angles (see
:func:`angle_residual`). :func:`run_ekf` runs a whole trajectory with the same equations written
out in scalars (fast enough for tuning; a test checks it against predict/update).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from calib.blend import FixGateSettings, FixKind, FixReason, Gate
from calib.folds import Fold, kfold_trajectories
from calib.search import run_de
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray
from models.dead_reckoning import DeadReckoning, DeadReckoningSettings
from models.trajectory import Trajectory, has_fix

STATE_NAMES: tuple[str, ...] = ("north_m", "east_m", "dvl_scale", "heading_bias_rad")
_H = np.hstack([np.eye(2), np.zeros((2, 2))])
_H.setflags(write=False)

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


@dataclass(frozen=True)
class EkfParams(FixGateSettings):
    """Noise and gating settings of the EKF (per axis; units in the names).

    ``q_position_m2ps``: position random walk (unmodelled motion); ``dvl_sigma_mps``: DVL noise;
    ``q_scale_1ps`` / ``q_bias_rad2ps``: random walks of the scale and heading bias;
    ``usbl_var_scale`` / ``sonar_var_scale``: multipliers on the fixes' own variances. The
    ``init_*`` values set the initial covariance. Raises ConfigError on a bad value.
    """

    q_position_m2ps: float = 1e-3
    dvl_sigma_mps: float = 0.02
    q_scale_1ps: float = 1e-6
    q_bias_rad2ps: float = 1e-6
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

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("gating", "gate_max_rejections"):
                continue
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"EkfParams.{f.name} must be finite and >= 0, got {v}")
        for name in (
            "usbl_var_scale",
            "sonar_var_scale",
            "default_fix_var_m2",
            "lost_process_var_m2ps",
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
    """Mean (4,) and covariance (4, 4) after ``step`` (read-only copies), at ``t_s``."""

    mean: FloatArray
    covariance: FloatArray
    step: int = -1
    t_s: float = 0.0

    def __post_init__(self) -> None:
        mean = _frozen(self.mean)
        cov = _frozen(self.covariance)
        if mean.shape != (4,) or cov.shape != (4, 4):
            raise EstimatorError(
                f"EkfState needs mean (4,) and covariance (4, 4), got {mean.shape}, {cov.shape}"
            )
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "covariance", cov)


def initial_state(p0_ne: FloatArray, params: EkfParams, t0_s: float = 0.0) -> EkfState:
    """Start at ``p0_ne`` with scale 1, bias 0 and the ``init_*`` covariance."""
    mean = np.array([p0_ne[0], p0_ne[1], 1.0, 0.0], dtype=np.float64)
    cov = np.diag(
        [
            params.init_position_var_m2,
            params.init_position_var_m2,
            params.init_scale_sigma**2,
            params.init_bias_sigma_rad**2,
        ]
    )
    return EkfState(mean, cov, -1, t0_s)


@dataclass(frozen=True)
class DvlStep:
    """One step's propagation input: INS heading, DVL body [vx, vy], dt, hold variance.

    ``usable`` False = no valid (or held) DVL: the step does not move.
    """

    heading_rad: float
    velocity_xy_mps: tuple[float, float]
    dt_s: float
    hold_var_m2: float = 0.0
    usable: bool = True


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
    """The state after one step (4,); see the module docstring."""
    x = np.array(mean, dtype=np.float64)
    if not u.usable:
        return x
    a = u.heading_rad + x[3]
    c, s = math.cos(a), math.sin(a)
    vx, vy = u.velocity_xy_mps
    x[0] += u.dt_s * x[2] * (c * vx - s * vy)
    x[1] += u.dt_s * x[2] * (s * vx + c * vy)
    return x


def transition_jacobian(mean: FloatArray, u: DvlStep) -> FloatArray:
    """Analytic d transition / d state (4, 4) at ``mean``."""
    f = np.eye(4)
    if not u.usable:
        return f
    a = u.heading_rad + float(mean[3])
    c, s = math.cos(a), math.sin(a)
    vx, vy = u.velocity_xy_mps
    rn, re = c * vx - s * vy, s * vx + c * vy  # R v
    f[0, 2], f[1, 2] = u.dt_s * rn, u.dt_s * re
    f[0, 3], f[1, 3] = -u.dt_s * mean[2] * re, u.dt_s * mean[2] * rn  # s R' v = s J R v
    return f


def process_noise(mean: FloatArray, u: DvlStep, params: EkfParams) -> FloatArray:
    """Q (4, 4) of one step."""
    if u.usable:
        qp = (
            params.q_position_m2ps * u.dt_s
            + (u.dt_s * float(mean[2]) * params.dvl_sigma_mps) ** 2
            + u.hold_var_m2
        )
    else:
        qp = params.lost_process_var_m2ps * u.dt_s
    return np.diag([qp, qp, params.q_scale_1ps * u.dt_s, params.q_bias_rad2ps * u.dt_s])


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
    ikh = np.eye(4) - k @ _H
    new_cov = ikh @ cov @ ikh.T + r * (k @ k.T)
    new_mean = mean + k @ y
    new_mean[3] = float(wrap_angle(new_mean[3]))
    return new_mean, 0.5 * (new_cov + new_cov.T)


def update(
    state: EkfState,
    fix: PositionFix,
    params: EkfParams,
    *,
    residual: Residual = np.subtract,
    force: bool = False,
) -> EkfUpdate:
    """Blend one position fix (Joseph form); returns a new state, never mutates ``state``.

    A fix with a non-finite position is rejected (``INVALID``); with gating on, one whose
    ``d2`` exceeds the gate is rejected (``GATED``) unless ``force``: then it is taken and the
    position covariance is first widened by the squared innovation (``REACQUIRED``).
    """
    z = np.asarray(fix.ne, dtype=np.float64)
    if not np.all(np.isfinite(z)):
        return EkfUpdate(state, False, FixReason.INVALID, math.nan, np.full(2, np.nan))
    var_ok = math.isfinite(fix.var_m2) and fix.var_m2 > 0
    r = (fix.var_m2 if var_ok else params.default_fix_var_m2) * params.var_scale(fix.kind)
    y = np.asarray(residual(z, _H @ state.mean), dtype=np.float64)
    cov = np.array(state.covariance)
    s = cov[:2, :2] + r * np.eye(2)
    d2 = float(y @ np.linalg.solve(s, y))
    reason = FixReason.ACCEPTED
    if params.gating and not d2 <= params.gate_d2:
        if not force:
            return EkfUpdate(state, False, FixReason.GATED, d2, y)
        reason = FixReason.REACQUIRED
        cov[0, 0] += y[0] ** 2
        cov[1, 1] += y[1] ** 2
    mean, new_cov = _joseph(np.array(state.mean), cov, y, r)
    return EkfUpdate(EkfState(mean, new_cov, state.step, state.t_s), True, reason, d2, y)


# --------------------------------------------------------------------------------------------
# Whole trajectories
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EkfRun:
    """Per-step outputs over one trajectory: positions (N, 2), per-axis variance (N, 2),
    states (N, 4), and fix decisions counted ``"<kind>_<reason>"``."""

    positions_ne_m: FloatArray
    variance_ne_m2: FloatArray
    states: FloatArray
    counts: dict[str, int]


def _pair(a: FloatArray) -> tuple[float, float]:
    return float(a[0]), float(a[1])


class EkfInputs:
    """One trajectory's propagation inputs and fixes, prepared once (reused while tuning)."""

    def __init__(self, traj: Trajectory, dr_settings: DeadReckoningSettings | None = None) -> None:
        settings = dr_settings if dr_settings is not None else DeadReckoningSettings()
        settings = dataclasses.replace(settings, full_rotation=False)
        dr = DeadReckoning(traj.feature_names, settings)
        held = dr.held_inputs(traj.x)
        self.traj = traj
        dt = traj.dt_s  # the trajectory's own step durations
        with np.errstate(invalid="ignore"):
            hold = dt**2 * (settings.hold_accel_sigma_mps2 * held.age_s) ** 2
        self.heading = held.heading_rad
        self.vx = held.velocity_body_mps[:, 0]
        self.vy = held.velocity_body_mps[:, 1]
        self.dt = dt
        self.hold_var = np.where(held.usable, hold, 0.0)
        self.usable = held.usable
        self.has_usbl = has_fix(traj.usbl_ne)
        self.has_sonar = has_fix(traj.sonar_ne)
        self._fixes: dict[int, list[PositionFix]] = {}
        for i in np.flatnonzero(self.has_usbl | self.has_sonar).tolist():
            row = []
            if self.has_usbl[i]:
                row.append(
                    PositionFix(FixKind.USBL, _pair(traj.usbl_ne[i]), float(traj.usbl_var_m2[i]))
                )
            if self.has_sonar[i]:
                row.append(
                    PositionFix(FixKind.SONAR, _pair(traj.sonar_ne[i]), float(traj.sonar_var_m2[i]))
                )
            self._fixes[i] = row

    def dvl_step(self, i: int) -> DvlStep:
        """Propagation input of step ``i``."""
        return DvlStep(
            float(self.heading[i]),
            (float(self.vx[i]), float(self.vy[i])),
            float(self.dt[i]),
            float(self.hold_var[i]),
            bool(self.usable[i]),
        )

    def fixes(self, i: int) -> list[PositionFix]:
        """Fixes available at step ``i`` (USBL first, as in the fusion engine)."""
        return self._fixes.get(i, [])


def run_ekf_reference(traj: Trajectory | EkfInputs, params: EkfParams | None = None) -> EkfRun:
    """Run the EKF with :func:`predict` / :func:`update` (slow, the reference)."""
    prm = params if params is not None else EkfParams()
    inp = traj if isinstance(traj, EkfInputs) else EkfInputs(traj)
    n = inp.traj.n_steps
    states = np.empty((n, 4))
    var = np.empty((n, 2))
    counts: Counter[str] = Counter()
    st = initial_state(inp.traj.p0_ne, prm)
    in_row = 0
    for i in range(n):
        st = predict(st, inp.dvl_step(i), prm)
        for fx in inp.fixes(i):
            force = bool(prm.gate_max_rejections) and in_row >= prm.gate_max_rejections
            res = update(st, fx, prm, force=force)
            counts[f"{fx.kind.value}_{res.reason.value}"] += 1
            if res.reason is FixReason.GATED:
                in_row += 1
            elif res.accepted:
                in_row = 0
            st = res.state
        states[i] = st.mean
        var[i] = np.diag(st.covariance)[:2]
    return EkfRun(states[:, :2].copy(), var, states, dict(counts))


def run_ekf(traj: Trajectory | EkfInputs, params: EkfParams | None = None) -> EkfRun:
    """Run the EKF over a trajectory (scalar predictions, Joseph updates); same result as
    :func:`run_ekf_reference` up to rounding, several times faster."""
    prm = params if params is not None else EkfParams()
    inp = traj if isinstance(traj, EkfInputs) else EkfInputs(traj)
    t = inp.traj
    n = t.n_steps
    out: list[tuple[float, float, float, float, float, float]] = []
    counts: Counter[str] = Counter()
    x0 = initial_state(t.p0_ne, prm)
    pn, pe, sc, bi = (float(v) for v in x0.mean)
    c0 = x0.covariance
    p00, p01, p02, p03 = (float(v) for v in c0[0])
    p11, p12, p13 = (float(v) for v in c0[1, 1:])
    p22, p23 = float(c0[2, 2]), float(c0[2, 3])
    p33 = float(c0[3, 3])
    qpos, sig2 = prm.q_position_m2ps, prm.dvl_sigma_mps**2
    qs, qb, qlost = prm.q_scale_1ps, prm.q_bias_rad2ps, prm.lost_process_var_m2ps
    gate = Gate(prm.gating, prm.gate_d2, prm.gate_max_rejections)
    fix_rows = inp.has_usbl | inp.has_sonar
    cos, sin = math.cos, math.sin
    rows = zip(
        inp.heading.tolist(), inp.vx.tolist(), inp.vy.tolist(), inp.dt.tolist(),
        inp.hold_var.tolist(), inp.usable.tolist(), fix_rows.tolist(), strict=True,
    )  # fmt: skip
    for i, (psi, vx, vy, dt, hv, ok, any_fix) in enumerate(rows):
        if ok:
            ang = psi + bi
            c, s = cos(ang), sin(ang)
            rn, re = c * vx - s * vy, s * vx + c * vy
            a0, a1 = dt * rn, dt * re
            c0_, c1_ = -dt * sc * re, dt * sc * rn
            qp = qpos * dt + (dt * sc) ** 2 * sig2 + hv
            pn += sc * a0
            pe += sc * a1
            g00 = a0 * p02 + c0_ * p03
            g01 = a0 * p12 + c0_ * p13
            g10 = a1 * p02 + c1_ * p03
            g11 = a1 * p12 + c1_ * p13
            m00 = a0 * a0 * p22 + 2.0 * a0 * c0_ * p23 + c0_ * c0_ * p33
            m01 = a0 * a1 * p22 + (a0 * c1_ + c0_ * a1) * p23 + c0_ * c1_ * p33
            m11 = a1 * a1 * p22 + 2.0 * a1 * c1_ * p23 + c1_ * c1_ * p33
            p00, p01, p11 = (
                p00 + 2.0 * g00 + m00 + qp,
                p01 + g01 + g10 + m01,
                p11 + 2.0 * g11 + m11 + qp,
            )
            p02, p03 = p02 + a0 * p22 + c0_ * p23, p03 + a0 * p23 + c0_ * p33
            p12, p13 = p12 + a1 * p22 + c1_ * p23, p13 + a1 * p23 + c1_ * p33
        else:
            ql = qlost * dt
            p00, p11 = p00 + ql, p11 + ql
        p22 += qs * dt
        p33 += qb * dt
        if any_fix:
            mean = np.array([pn, pe, sc, bi])
            cov = np.array(
                [
                    [p00, p01, p02, p03],
                    [p01, p11, p12, p13],
                    [p02, p12, p22, p23],
                    [p03, p13, p23, p33],
                ]
            )
            for fx in inp.fixes(i):
                var_ok = math.isfinite(fx.var_m2) and fx.var_m2 > 0
                r = (fx.var_m2 if var_ok else prm.default_fix_var_m2) * prm.var_scale(fx.kind)
                y = np.array(fx.ne) - mean[:2]
                sm = cov[:2, :2] + r * np.eye(2)
                d2 = float(y @ np.linalg.solve(sm, y))
                reason = gate.decide(d2)
                if reason is FixReason.GATED:
                    counts[f"{fx.kind.value}_{reason.value}"] += 1
                    continue
                if reason is FixReason.REACQUIRED:
                    cov[0, 0] += y[0] ** 2
                    cov[1, 1] += y[1] ** 2
                counts[f"{fx.kind.value}_{reason.value}"] += 1
                mean, cov = _joseph(mean, cov, y, r)
            pn, pe, sc, bi = (float(v) for v in mean)
            p00, p01, p02, p03 = (float(v) for v in cov[0])
            p11, p12, p13 = (float(v) for v in cov[1, 1:])
            p22, p23 = float(cov[2, 2]), float(cov[2, 3])
            p33 = float(cov[3, 3])
        out.append((pn, pe, sc, bi, p00, p11))
    arr = np.array(out, dtype=np.float64).reshape(n, 6)
    return EkfRun(arr[:, :2].copy(), arr[:, 4:].copy(), arr[:, :4].copy(), dict(counts))


# --------------------------------------------------------------------------------------------
# Tuning on training folds
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EkfTuneResult:
    """Tuned EKF parameters and their cross-validation scores (RMSE, m)."""

    params: EkfParams
    fold_scores: tuple[float, ...]
    mean_val_rmse: float
    n_evals: int
    seconds: float
    seed: int
    folds: tuple[Fold, ...]


#: Tuned quantities (log10) and their default bounds.
TUNED: tuple[tuple[str, tuple[float, float]], ...] = (
    ("q_position_m2ps", (-5.0, 0.0)),
    ("q_drift_1ps", (-10.0, -3.0)),  # q_scale_1ps and q_bias_rad2ps together
    ("usbl_var_scale", (-1.0, 1.5)),
    ("sonar_var_scale", (-1.0, 1.5)),
)


def _params_from(theta: FloatArray, base: EkfParams) -> EkfParams:
    q_pos, q_drift, su, ss = (10.0 ** float(v) for v in theta)
    return dataclasses.replace(
        base,
        q_position_m2ps=q_pos,
        q_scale_1ps=q_drift,
        q_bias_rad2ps=q_drift,
        usbl_var_scale=su,
        sonar_var_scale=ss,
    )


class _EkfObjective:
    """Mean over folds of the pooled validation RMSE (picklable, for DE's ``workers``)."""

    def __init__(self, folds: Sequence[Sequence[EkfInputs]], base: EkfParams) -> None:
        self.folds = folds
        self.base = base

    def fold_scores(self, theta: FloatArray) -> list[float]:
        params = _params_from(theta, self.base)
        out = []
        for fold in self.folds:
            sse, n = 0.0, 0
            for inp in fold:
                est = run_ekf(inp, params).positions_ne_m
                truth = inp.traj.truth_ne
                ok = np.all(np.isfinite(truth), axis=1)
                err = est[ok] - truth[ok]
                sse += float(np.sum(err**2)) if np.all(np.isfinite(err)) else math.inf
                n += int(ok.sum())
            out.append(math.sqrt(sse / n))
        return out

    def __call__(self, theta: FloatArray) -> float:
        return float(np.mean(self.fold_scores(theta)))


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
    """Tune the EKF noise (log10 of :data:`TUNED`) by differential evolution on K folds.

    Like :func:`calib.alpha_beta.fit_alpha_beta`: the objective is the mean over folds of the
    pooled RMSE on each fold's held-out training trajectories (the EKF has no other trained
    part). Only the trajectories given are used. Raises ConfigError on a bad split or bounds,
    EstimatorError if a fold has no reference rows.
    """
    started = time.perf_counter()
    prm = base if base is not None else EkfParams()
    by_name = {t.name: t for t in trajectories}
    if len(by_name) != len(trajectories):
        raise ConfigError("tune_ekf: trajectory names must be unique")
    split = kfold_trajectories([t.name for t in trajectories], folds, seed)
    fold_inputs = [[EkfInputs(by_name[name], dr_settings) for name in f.validation] for f in split]
    for f, fold in zip(split, fold_inputs, strict=True):
        if not any(np.all(np.isfinite(inp.traj.truth_ne), axis=1).any() for inp in fold):
            raise EstimatorError(f"tune_ekf: fold {f.index} has no reference rows")
    b = list(bounds) if bounds is not None else [bnd for _, bnd in TUNED]
    if len(b) != len(TUNED):
        raise ConfigError(f"tune_ekf: need {len(TUNED)} bounds ({', '.join(n for n, _ in TUNED)})")
    objective = _EkfObjective(fold_inputs, prm)
    found = run_de(
        objective, b, seed=seed, maxiter=maxiter, popsize=popsize, tol=1e-3, polish=False,
        workers=workers,
    )  # fmt: skip
    best = found.x
    scores = objective.fold_scores(best)
    return EkfTuneResult(
        params=_params_from(best, prm),
        fold_scores=tuple(scores),
        mean_val_rmse=float(np.mean(scores)),
        n_evals=found.n_evals,
        seconds=time.perf_counter() - started,
        seed=seed,
        folds=split,
    )
