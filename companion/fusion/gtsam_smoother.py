"""The optimisation row: an online fixed-lag smoother with GTSAM (iSAM2), 2-D, with calibration.

States (local metric frame [north, east], metres; GTSAM keys ``X(i)``, ``C(k)``)::

    x_i = [north_m, east_m] after 20 Hz step i        (x_0 = p0, before the first step)
    c_k = [s cos b, s sin b]                          calibration of epoch k (calib_period_s long)

``s`` is the DVL scale factor and ``b`` the heading/misalignment offset (rad): ``s = |c|``,
``b = atan2(c_1, c_0)``. Factors, with ``d_i = [dn, de]`` the propagation model's increment of
step i (dead reckoning: ``dt R(psi) v``, :mod:`models.dead_reckoning`)::

    prior    x_0 ~ N(p0, init_position_var_m2 I)
             c_0 ~ N([1, 0], diag(init_scale_sigma^2, init_bias_sigma_rad^2))
    motion   x_i - x_{i-1} - D_i c_k ~ N(0, Q_i),   D_i = [[dn, -de], [de, dn]]
             (D_i c = s R(b) d_i exactly),  Q_i = Var(d_i) + q_position_m2ps dt_i I
             a lost increment (NaN): x_i - x_{i-1} ~ N(0, lost_process_var_m2ps dt_i I)
    drift    c_{k+1} - c_k ~ N(0, diag(q_scale_1ps, q_bias_rad2ps) T_k)   (random walk)
    fix      x_j - z ~ rho(N(0, r I)),  r = var_m2 * <kind>_var_scale
             j = the state nearest the fix's time of validity (it arrives late: latency),
             rho = Huber or Cauchy of width robust_k on the whitened residual |x_j - z| / sqrt(r)

The motion factor is linear in (x_{i-1}, x_i, c_k) thanks to the ``c`` parametrisation; it is
handed to GTSAM as a :class:`gtsam.LinearContainerFactor` (exact for a linear factor, and no
Python in the optimiser's inner loop). The only nonlinearity is the robust kernel's reweighting,
refreshed whenever iSAM2 relinearises (``relinearize_threshold_m``). The smoother keeps the last
``lag_s`` seconds of states (:class:`gtsam.IncrementalFixedLagSmoother`); older ones are
marginalised into a Gaussian prior. A fix valid before the window is rejected (``too_old``).

Online estimate after step i: the smoother's mean of ``x_i`` given every step and fix so far,
with its 2x2 marginal covariance from iSAM2 (at the current robust weights). Outputs already
sent are never rewritten; the window only improves the past, and through the chain and ``c``,
the present. A fix is *down-weighted* when its whitened residual at the estimate right after the
update that added it exceeds ``robust_k`` (Cauchy weight < 1/2, Huber in its linear part);
``fixes used = accepted + downweighted``.

:class:`FixedLagSmoother` is the per-step API (``step`` / ``fix`` / ``estimate``, for the
service); :func:`run_fixed_lag` runs a whole :class:`~models.trajectory.Trajectory`;
:func:`tune_fixed_lag` tunes the noise on training folds (like :func:`companion.fusion.ekf.tune_ekf`).
The post-mission (batch) smoother over the same factors is :mod:`companion.fusion.gtsam_batch`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import MissingExtraError

try:
    import gtsam
    from gtsam.symbol_shorthand import C, X
except ImportError as e:  # the service installs without the [smoother] extra
    raise MissingExtraError("the GTSAM fixed-lag smoother", "gtsam") from e

from calib.blend import FixGateSettings, FixKind, FixReason
from calib.folds import Fold, kfold_trajectories
from companion.fusion.delayed import DelayedFixBuffer
from companion.fusion.paramfile import load_params_file, save_params_file
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction, as_prediction
from models.dead_reckoning import DeadReckoning
from models.trajectory import Trajectory, has_fix

#: Robust kernels of the fix factors.
ROBUST_KERNELS: tuple[str, ...] = ("huber", "cauchy", "none")
#: Count key suffix of a fix used with a robust weight (whitened residual > robust_k).
DOWNWEIGHTED = "downweighted"
#: Most steps answered from the prediction before the queued ones are sent to iSAM2.
MAX_DEFERRED_STEPS = 20

_I2 = np.eye(2)
_I2.setflags(write=False)
_UNIT2 = gtsam.noiseModel.Unit.Create(2)


@dataclass(frozen=True)
class SmootherParams(FixGateSettings):
    """Noise, robust loss and window of the GTSAM smoothers (per axis; units in the names).

    ``q_position_m2ps``: position random walk added to the model's increment variance;
    ``default_process_var_m2ps`` replaces the model's variance when it gives none;
    ``q_scale_1ps`` / ``q_bias_rad2ps``: random walks of the scale and heading offset;
    ``usbl_var_scale`` / ``sonar_var_scale``: multipliers on the fixes' own variances
    (``default_fix_var_m2`` when a fix has none); ``robust_kernel`` in :data:`ROBUST_KERNELS`
    with width ``robust_k`` (whitened units); ``lag_s``: the fixed-lag window;
    ``calib_period_s``: length of one calibration epoch; ``gate_probability``: chi-square
    level of the post-mission outlier rejection (2 dof); ``output_cov_scale``: the factor on
    the covariance the online estimator and ``companion smooth`` report (fitted so that the
    mean NEES on training trajectories is 2; the solves themselves, and the evaluation's
    bound, ignore it). Raises ConfigError on a bad value.
    """

    lag_s: float = 2.0
    calib_period_s: float = 1.0
    q_position_m2ps: float = 1e-3
    default_process_var_m2ps: float = 1e-3
    q_scale_1ps: float = 1e-6
    q_bias_rad2ps: float = 1e-6
    usbl_var_scale: float = 1.0
    sonar_var_scale: float = 1.0
    default_fix_var_m2: float = 1.0
    lost_process_var_m2ps: float = 1.0
    robust_kernel: str = "cauchy"
    robust_k: float = 3.0
    init_position_var_m2: float = 0.01
    init_scale_sigma: float = 0.05
    init_bias_sigma_rad: float = math.radians(5.0)
    relinearize_threshold_m: float = 0.1
    gate_probability: float = 0.999
    output_cov_scale: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "robust_kernel":
                continue
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"SmootherParams.{f.name} must be finite and > 0, got {v!r}")
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ConfigError(
                f"SmootherParams.robust_kernel must be one of {ROBUST_KERNELS}, "
                f"got {self.robust_kernel!r}"
            )
        if not self.gate_probability < 1.0:
            raise ConfigError(
                f"SmootherParams.gate_probability must be in (0, 1), got {self.gate_probability}"
            )

    def to_dict(self) -> dict[str, float | str]:
        """JSON-serialisable fields."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> SmootherParams:
        """Parameters from :meth:`to_dict`'s form; ConfigError naming an unknown key."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"smoother parameters: unknown keys {unknown}")
        try:
            return cls(**data)  # type: ignore[arg-type]
        except TypeError as e:
            raise ConfigError(f"smoother parameters: {e}") from e


# --------------------------------------------------------------------------------------------
# Factors (shared with the batch smoother)
# --------------------------------------------------------------------------------------------
def increment_matrix(d_ne: FloatArray) -> FloatArray:
    """``D = [[dn, -de], [de, dn]]`` so that ``D c = s R(b) d`` for ``c = s [cos b, sin b]``."""
    dn, de = float(d_ne[0]), float(d_ne[1])
    return np.array([[dn, -de], [de, dn]])


def calibration_of(c: FloatArray) -> tuple[float, float]:
    """``(dvl_scale, heading_offset_rad)`` of a calibration state ``c``."""
    return math.hypot(float(c[0]), float(c[1])), math.atan2(float(c[1]), float(c[0]))


def motion_covariance(
    variance: FloatArray | None, dt_s: float, params: SmootherParams
) -> FloatArray:
    """``Q_i`` (2, 2) of one step: the model's variance (per axis (2,) or (2, 2); the default
    rate x dt when None or not finite) plus ``q_position_m2ps dt``."""
    qp = params.q_position_m2ps * dt_s
    if variance is not None:
        v = np.asarray(variance, dtype=np.float64)
        if v.shape == (2,):
            if math.isfinite(v[0]) and math.isfinite(v[1]):
                return np.array([[v[0] + qp, 0.0], [0.0, v[1] + qp]])
        elif v.shape == (2, 2):
            if np.all(np.isfinite(v)):
                return np.asarray(v + qp * _I2, dtype=np.float64)
        else:
            raise EstimatorError(f"increment covariance must be (2,) or (2, 2), got {v.shape}")
    q = params.default_process_var_m2ps * dt_s + qp
    return np.array([[q, 0.0], [0.0, q]])


def _whitener(cov: FloatArray) -> FloatArray:
    """``W`` with ``W cov W^T = I``: the inverse of the 2x2 Cholesky factor ``L`` (closed form,
    this runs at 20 Hz). Raises EstimatorError if ``cov`` is not positive definite."""
    a, b, d = float(cov[0, 0]), 0.5 * float(cov[0, 1] + cov[1, 0]), float(cov[1, 1])
    if not (a > 0 and a * d - b * b > 0 and math.isfinite(a * d)):
        raise EstimatorError(f"covariance is not positive definite: {np.asarray(cov).tolist()}")
    l11 = math.sqrt(a)
    l21 = b / l11
    l22 = math.sqrt(d - l21 * l21)
    return np.array([[1.0 / l11, 0.0], [-l21 / (l11 * l22), 1.0 / l22]])


def motion_factor(
    i: int,
    k: int,
    d_ne: FloatArray,
    cov: FloatArray,
    lin_prev: FloatArray,
    lin_cur: FloatArray,
    lin_c: FloatArray,
) -> gtsam.NonlinearFactor:
    """The linear motion factor ``x_i - x_{i-1} - D_i c_k ~ N(0, cov)`` as a GTSAM factor.

    Built as a whitened :class:`gtsam.JacobianFactor` on the deltas from the linearisation
    point (``lin_*``) wrapped in a :class:`gtsam.LinearContainerFactor` (exact: the factor is
    linear). A non-finite ``d_ne`` (lost propagation) gives ``x_i - x_{i-1} ~ N(0, cov)``.
    """
    w = _whitener(cov)
    unit = _UNIT2
    lin = gtsam.Values()
    lin.insert(X(i - 1), lin_prev)
    lin.insert(X(i), lin_cur)
    if not np.all(np.isfinite(d_ne)):
        r0 = lin_cur - lin_prev
        jf = gtsam.JacobianFactor(X(i - 1), -w, X(i), w, -(w @ r0), unit)
        return gtsam.LinearContainerFactor(jf, lin)
    dmat = increment_matrix(d_ne)
    lin.insert(C(k), lin_c)
    r0 = lin_cur - lin_prev - dmat @ lin_c
    jf = gtsam.JacobianFactor(X(i - 1), -w, X(i), w, C(k), -(w @ dmat), -(w @ r0), unit)
    return gtsam.LinearContainerFactor(jf, lin)


def fix_noise(var_m2: float, params: SmootherParams) -> gtsam.noiseModel.Base:
    """Isotropic ``N(0, var_m2 I)`` wrapped in the robust kernel of ``params``."""
    base = gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(var_m2))
    return robust(base, params.robust_kernel, params.robust_k)


def robust(base: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    """``base`` under a Huber or Cauchy kernel of width ``k`` (``none``: ``base`` itself)."""
    if kernel == "none":
        return base
    est = gtsam.noiseModel.mEstimator
    m = est.Huber.Create(k) if kernel == "huber" else est.Cauchy.Create(k)
    return gtsam.noiseModel.Robust.Create(m, base)


def fix_variance(kind: FixKind, var_m2: float, params: SmootherParams) -> tuple[float, bool]:
    """The scaled per-axis variance of a fix and whether the default had to be assumed."""
    ok = math.isfinite(var_m2) and var_m2 > 0
    return (float(var_m2) if ok else params.default_fix_var_m2) * params.var_scale(kind), not ok


def calibration_prior(params: SmootherParams) -> gtsam.NonlinearFactor:
    """``c_0 ~ N([1, 0], diag(init_scale_sigma^2, init_bias_sigma_rad^2))``."""
    sig = np.array([params.init_scale_sigma, params.init_bias_sigma_rad])
    return gtsam.PriorFactorPoint2(
        C(0), np.array([1.0, 0.0]), gtsam.noiseModel.Diagonal.Sigmas(sig)
    )


def calibration_drift(k: int, period_s: float, params: SmootherParams) -> gtsam.NonlinearFactor:
    """``c_{k+1} - c_k ~ N(0, diag(q_scale_1ps, q_bias_rad2ps) period_s)``."""
    sig = np.sqrt(np.array([params.q_scale_1ps, params.q_bias_rad2ps]) * period_s)
    return gtsam.BetweenFactorPoint2(
        C(k), C(k + 1), np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas(sig)
    )


# --------------------------------------------------------------------------------------------
# Online API
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SmootherEstimate:
    """The smoother's current output: position (m), 2x2 covariance (m^2), calibration."""

    step: int
    t_s: float
    north_m: float
    east_m: float
    covariance_ne_m2: FloatArray
    dvl_scale: float
    heading_offset_rad: float


@dataclass(frozen=True)
class SmootherFix:
    """What :meth:`FixedLagSmoother.fix` did with a fix: attached (``ACCEPTED``, pending the
    down-weighting verdict of the next update) or rejected (INVALID, NO_STEP, TOO_OLD, FUTURE).
    ``valid_step`` is the state it was attached to (-1 if none); ``var_m2`` the variance used."""

    kind: FixKind
    reason: FixReason
    valid_step: int
    var_m2: float
    var_assumed: bool

    @property
    def attached(self) -> bool:
        """True if the fix became a factor."""
        return self.reason is FixReason.ACCEPTED


@dataclass
class _PendingFix:
    kind: FixKind
    step: int
    z: FloatArray
    var_m2: float


class FixedLagSmoother:
    """Online 2-D fixed-lag smoother (iSAM2); see the module docstring for the model.

    Per INS step: :meth:`step` once, :meth:`fix` for each fix that arrived during it, then
    :meth:`estimate` (at most one iSAM2 update for the whole tick; between fixes the exact
    prediction, see :meth:`estimate`). Bad fixes never raise; they are rejected and counted
    in :attr:`counts` as ``"<kind>_<reason>"``.
    """

    def __init__(
        self, params: SmootherParams | None = None, p0_ne: Sequence[float] | FloatArray = (0.0, 0.0),
        t0_s: float = 0.0,
    ) -> None:  # fmt: skip
        """Start at ``p0_ne`` (m) at ``t0_s`` (s). Raises EstimatorError if p0 is not finite."""
        self.params = params if params is not None else SmootherParams()
        p0 = np.asarray(p0_ne, dtype=np.float64)
        if p0.shape != (2,) or not np.all(np.isfinite(p0)):
            raise EstimatorError("FixedLagSmoother: p0_ne must be a finite (2,) position")
        if not math.isfinite(t0_s):
            raise EstimatorError("FixedLagSmoother: t0_s must be finite")
        prm = self.params
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(prm.relinearize_threshold_m)
        isam.relinearizeSkip = 1
        self._smoother = gtsam.IncrementalFixedLagSmoother(prm.lag_s, isam)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps: dict[Any, float] = {}  # key -> time (s); Any: GTSAM's Key protocol
        self._fixes: list[_PendingFix] = []
        self._counts: Counter[str] = Counter()
        # Steps queued since the last update, for the predicted covariance (see estimate):
        self._flushed = (0, 0)  # (step, epoch) of the newest state at the last update
        self._joint: FloatArray | None = None  # cov of [x, c] there (4, 4), when asked for
        self._acc_d = np.zeros((2, 2))  # sum of D_j since the update
        self._acc_q = np.zeros((2, 2))  # sum of Q_j
        self._acc_epochs: list[list[FloatArray]] = []  # [sum of D_j since epoch e, Qc_e]
        self._step = 0
        self._t_s = float(t0_s)
        self._k = 0
        self._t_epoch_s = float(t0_s)
        self._x = p0.copy()  # current value of the newest state (estimate or initial guess)
        self._c = np.array([1.0, 0.0])
        # The states X(first..step) still in the smoother: (step, time), for delayed fixes.
        self._states: DelayedFixBuffer[tuple[int, float]] = DelayedFixBuffer()
        self._states.push(float(t0_s), 0.0, (0, float(t0_s)))
        self._cutoff_s = -math.inf  # states before this were marginalised
        self._cov = np.diag([prm.init_position_var_m2] * 2)
        self._graph.add(
            gtsam.PriorFactorPoint2(
                X(0), p0, gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(prm.init_position_var_m2))
            )
        )
        self._graph.add(calibration_prior(prm))
        self._values.insert(X(0), p0)
        self._values.insert(C(0), self._c)
        self._stamps[X(0)] = self._t_s
        self._stamps[C(0)] = self._t_s
        self._flush()

    # -- public state ------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Fix decisions so far, ``"<kind>_<reason>"`` (accepted, downweighted, too_old, ...)."""
        return dict(self._counts)

    @property
    def n_steps(self) -> int:
        """Steps taken so far."""
        return self._step

    # -- stepping ----------------------------------------------------------------------------
    def step(
        self,
        increment_ne_m: Sequence[float] | FloatArray,
        covariance_ne_m2: Sequence[float] | FloatArray | None,
        t_s: float,
    ) -> None:
        """Add step i ending at ``t_s`` (s) with the model's increment (2,) in m and its
        covariance ((2,) per axis or (2, 2), m^2; None = the default rate x dt). A non-finite
        increment is lost propagation. Raises EstimatorError if ``t_s`` does not advance or a
        covariance is malformed."""
        t = float(t_s)
        dt = t - self._t_s
        if not (math.isfinite(t) and dt > 0):
            raise EstimatorError(
                f"FixedLagSmoother.step: t_s must advance, got {t_s} after {self._t_s}"
            )
        prm = self.params
        d = np.asarray(increment_ne_m, dtype=np.float64).reshape(2)
        lost = not np.all(np.isfinite(d))
        cov = (
            prm.lost_process_var_m2ps * dt * _I2
            if lost
            else motion_covariance(
                None
                if covariance_ne_m2 is None
                else np.asarray(covariance_ne_m2, dtype=np.float64),
                dt,
                prm,
            )
        )
        if t - self._t_epoch_s >= prm.calib_period_s - 1e-9:
            period = t - self._t_epoch_s
            self._graph.add(calibration_drift(self._k, period, prm))
            self._k += 1
            self._values.insert(C(self._k), self._c)
            self._t_epoch_s = t
            qc = np.diag([prm.q_scale_1ps * period, prm.q_bias_rad2ps * period])
            self._acc_epochs.append([np.zeros((2, 2)), qc])
        i = self._step + 1
        if lost:
            x_new = self._x
        else:
            dmat = increment_matrix(d)
            x_new = self._x + dmat @ self._c
            self._acc_d += dmat
            for acc in self._acc_epochs:
                acc[0] += dmat
        self._acc_q += cov
        self._graph.add(motion_factor(i, self._k, d, cov, self._x, x_new, self._c))
        self._values.insert(X(i), x_new)
        self._stamps[X(i)] = t
        self._stamps[C(self._k)] = t  # the current epoch stays in the window while in use
        self._step, self._t_s, self._x = i, t, x_new
        self._states.push(t, dt, (i, t))

    def fix(
        self,
        kind: FixKind | str,
        ne: Sequence[float] | FloatArray,
        var_m2: float,
        t_valid_s: float | None = None,
    ) -> SmootherFix:
        """Offer one fix ``ne`` = [north_m, east_m] (per-axis variance ``var_m2``, m^2) valid at
        ``t_valid_s`` (s; None = now). It is attached to the state nearest its time of
        validity; never raises on a bad fix (counted rejection). ValueError on an unknown kind."""
        kind = FixKind(kind)
        r, assumed = fix_variance(kind, float(var_m2), self.params)
        z = np.asarray(ne, dtype=np.float64).reshape(-1)
        if self._step == 0:
            return self._reject(kind, FixReason.NO_STEP, r, assumed)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            return self._reject(kind, FixReason.INVALID, r, assumed)
        tau = self._t_s if t_valid_s is None else float(t_valid_s)
        j = self._nearest(tau)
        if isinstance(j, FixReason):
            return self._reject(kind, j, r, assumed)
        self._graph.add(gtsam.PriorFactorPoint2(X(j), z, fix_noise(r, self.params)))
        self._fixes.append(_PendingFix(kind, j, z, r))
        return SmootherFix(kind, FixReason.ACCEPTED, j, r, assumed)

    def estimate(self, *, covariance: bool = True, update: bool = False) -> SmootherEstimate:
        """The current state, after an iSAM2 update when one is due.

        The queued steps and fixes go to iSAM2 (one update) when a fix is queued, when
        :data:`MAX_DEFERRED_STEPS` steps are queued, or when ``update`` is set. In between, the
        answer is the prediction from the last update, which for these linear motion factors
        is exactly what the update would give (a new state whose only factor is its motion
        factor moves no other state)::

            x_m = x_n + A c_k,             A = sum_j D_j               (j = n+1..m)
            P_m = [I A] J [I A]^T + sum_e B_e Qc_e B_e^T + sum_j Q_j

        with ``J`` the joint covariance of ``(x_n, c_k)`` at the update, ``B_e`` the sum of the
        ``D_j`` from calibration epoch ``e`` on (each new epoch adds its drift ``Qc_e``).
        ``covariance=False`` skips ``P`` (the last one computed is returned).
        """
        pending = self._graph.size() > 0 or self._values.size() > 0
        due = bool(self._fixes) or self._step - self._flushed[0] >= MAX_DEFERRED_STEPS
        if pending and (due or update):
            self._flush()
        if covariance:
            self._cov = self._predicted_covariance()
        s, b = calibration_of(self._c)
        return SmootherEstimate(
            self._step, self._t_s, float(self._x[0]), float(self._x[1]), self._cov.copy(), s, b
        )

    # -- internals ---------------------------------------------------------------------------
    def marginal_covariance_m2(self, step: int) -> FloatArray:
        """The smoother's own 2x2 marginal covariance of the position at ``step`` (after the last
        update; the step must still be inside the lag window): what the online covariance of
        :meth:`estimate` is checked against."""
        return np.asarray(self._smoother.marginalCovariance(X(step)), dtype=np.float64)

    def _reject(self, kind: FixKind, reason: FixReason, r: float, assumed: bool) -> SmootherFix:
        self._counts[f"{kind.value}_{reason.value}"] += 1
        return SmootherFix(kind, reason, -1, r, assumed)

    def _nearest(self, tau: float) -> int | FixReason:
        """The step of the state nearest ``tau`` still in the window
        (:mod:`companion.fusion.delayed`'s rule), or why there is none."""
        found = self._states.find(tau)
        if isinstance(found, FixReason):
            return found
        step, t = found[1]
        if t <= self._cutoff_s:
            return FixReason.TOO_OLD
        return step

    def _predicted_covariance(self) -> FloatArray:
        if self._joint is None:
            xk, ck = X(self._flushed[0]), C(self._flushed[1])
            jm = self._smoother.getISAM2().jointMarginalCovariance([xk, ck])
            self._joint = np.block([[jm.at(xk, xk), jm.at(xk, ck)], [jm.at(ck, xk), jm.at(ck, ck)]])
        j = self._joint
        a = self._acc_d
        p = j[:2, :2] + a @ j[2:, :2] + j[:2, 2:] @ a.T + a @ j[2:, 2:] @ a.T + self._acc_q
        for b, qc in self._acc_epochs:
            p = p + b @ qc @ b.T
        return np.asarray(0.5 * (p + p.T), dtype=np.float64)

    def _flush(self) -> None:
        self._smoother.update(self._graph, self._values, self._stamps)
        self._flushed = (self._step, self._k)
        self._joint = None
        self._acc_d = np.zeros((2, 2))
        self._acc_q = np.zeros((2, 2))
        self._acc_epochs = []
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = {}
        self._x = np.asarray(self._smoother.calculateEstimatePoint2(X(self._step)))
        self._c = np.asarray(self._smoother.calculateEstimatePoint2(C(self._k)))
        # States older than (newest - lag) are marginalised by this update (GTSAM: strictly
        # before the cutoff); keep only the times of those that remain attachable.
        self._cutoff_s = self._t_s - self.params.lag_s
        self._states.drop_through(self._cutoff_s)
        k = self.params.robust_k
        for f in self._fixes:
            x = np.asarray(self._smoother.calculateEstimatePoint2(X(f.step)))
            white = float(np.linalg.norm(x - f.z)) / math.sqrt(f.var_m2)
            down = self.params.robust_kernel != "none" and white > k
            self._counts[
                f"{f.kind.value}_{DOWNWEIGHTED if down else FixReason.ACCEPTED.value}"
            ] += 1
        self._fixes.clear()


# --------------------------------------------------------------------------------------------
# Whole trajectories
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SmootherRun:
    """Per-step online outputs over one trajectory (what would have been sent at each step).

    ``positions_ne_m`` (N, 2), ``covariance_ne_m2`` (N, 2, 2) (NaN when not computed),
    ``calibration`` (N, 2): DVL scale and heading offset (rad); ``counts`` of fix decisions;
    ``tick_s`` (N,): wall time of each step (step + fixes + estimate).
    """

    positions_ne_m: FloatArray
    covariance_ne_m2: FloatArray
    calibration: FloatArray
    counts: dict[str, int]
    tick_s: FloatArray


def default_prediction(traj: Trajectory) -> Prediction:
    """Dead reckoning's increments and variances for ``traj`` (heading-only rotation)."""
    return DeadReckoning(traj.feature_names).predict(traj.x, traj.dt_s)


def fix_events(traj: Trajectory) -> dict[int, list[tuple[FixKind, FloatArray, float, float]]]:
    """Fixes by arrival step: ``(kind, ne, var_m2, latency_s)`` (latency 0 when unknown)."""
    out: dict[int, list[tuple[FixKind, FloatArray, float, float]]] = {}
    for kind, ne, var, lat in (
        (FixKind.USBL, traj.usbl_ne, traj.usbl_var_m2, traj.usbl_latency_s),
        (FixKind.SONAR, traj.sonar_ne, traj.sonar_var_m2, traj.sonar_latency_s),
    ):
        for i in np.flatnonzero(has_fix(ne)).tolist():
            latency = 0.0 if lat is None or not math.isfinite(lat[i]) else float(lat[i])
            out.setdefault(i, []).append((kind, np.array(ne[i]), float(var[i]), latency))
    return out


def run_fixed_lag(
    traj: Trajectory,
    params: SmootherParams | None = None,
    prediction: Prediction | FloatArray | None = None,
    *,
    covariance: bool = True,
) -> SmootherRun:
    """Drive a :class:`FixedLagSmoother` over ``traj``: fixes offered at their arrival step,
    valid ``*_latency_s`` earlier. ``prediction``: the propagation model's increments
    (default: dead reckoning, :func:`default_prediction`). Row i is the estimate right after
    step i (the online output). Raises EstimatorError on a shape mismatch."""
    n = traj.n_steps
    pred = as_prediction(prediction if prediction is not None else default_prediction(traj), n)
    var = pred.variance_m2
    sm = FixedLagSmoother(params, traj.p0_ne)
    events = fix_events(traj)
    t = traj.t_s
    pos = np.empty((n, 2))
    cov = np.full((n, 2, 2), np.nan)
    cal = np.empty((n, 2))
    tick = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        sm.step(pred.increment_m[i], None if var is None else var[i], float(t[i]))
        for kind, ne, fvar, lat in events.get(i, ()):
            sm.fix(kind, ne, fvar, float(t[i]) - lat)
        est = sm.estimate(covariance=covariance)
        tick[i] = clock() - t0
        pos[i] = (est.north_m, est.east_m)
        if covariance:
            cov[i] = est.covariance_ne_m2
        cal[i] = (est.dvl_scale, est.heading_offset_rad)
    return SmootherRun(pos, cov, cal, sm.counts, tick)


# --------------------------------------------------------------------------------------------
# Tuning on training folds
# --------------------------------------------------------------------------------------------
#: Tuned quantities (log10) and their default bounds.
TUNED: tuple[tuple[str, tuple[float, float]], ...] = (
    ("q_position_m2ps", (-5.0, 0.0)),
    ("q_drift_1ps", (-10.0, -3.0)),  # q_scale_1ps and q_bias_rad2ps together
    ("usbl_var_scale", (-1.0, 1.5)),
    ("sonar_var_scale", (-1.0, 3.0)),
)


@dataclass(frozen=True)
class SmootherTuneResult:
    """Tuned parameters and their cross-validation scores (RMSE, m)."""

    params: SmootherParams
    fold_scores: tuple[float, ...]
    mean_val_rmse: float
    n_evals: int
    seconds: float
    seed: int
    folds: tuple[Fold, ...]


def params_from(theta: FloatArray, base: SmootherParams) -> SmootherParams:
    """``base`` with the :data:`TUNED` quantities set to ``10 ** theta``."""
    q_pos, q_drift, su, ss = (10.0 ** float(v) for v in theta)
    return dataclasses.replace(
        base, q_position_m2ps=q_pos, q_scale_1ps=q_drift, q_bias_rad2ps=q_drift,
        usbl_var_scale=su, sonar_var_scale=ss,
    )  # fmt: skip


#: A smoother run for tuning: (trajectory, parameters, prediction) -> positions (N, 2).
Runner = Callable[[Trajectory, SmootherParams, Prediction], FloatArray]


def online_positions(traj: Trajectory, params: SmootherParams, pred: Prediction) -> FloatArray:
    """The fixed-lag smoother's online output (the tuning runner of :func:`tune_fixed_lag`)."""
    return run_fixed_lag(traj, params, pred, covariance=False).positions_ne_m


class _Objective:
    """Mean over folds of the pooled validation RMSE of ``runner``'s positions."""

    def __init__(
        self,
        folds: Sequence[Sequence[tuple[Trajectory, Prediction]]],
        base: SmootherParams,
        runner: Runner,
    ) -> None:
        self.folds = folds
        self.base = base
        self.runner = runner

    def fold_scores(self, theta: FloatArray) -> list[float]:
        params = params_from(theta, self.base)
        out = []
        for fold in self.folds:
            sse, n = 0.0, 0
            for traj, pred in fold:
                est = self.runner(traj, params, pred)
                ok = np.all(np.isfinite(traj.truth_ne), axis=1)
                err = est[ok] - traj.truth_ne[ok]
                sse += float(np.sum(err**2)) if np.all(np.isfinite(err)) else math.inf
                n += int(ok.sum())
            out.append(math.sqrt(sse / n))
        return out

    def __call__(self, theta: FloatArray) -> float:
        return float(np.mean(self.fold_scores(theta)))


def tune_fixed_lag(
    trajectories: Sequence[Trajectory],
    folds: int = 5,
    seed: int = 0,
    *,
    base: SmootherParams | None = None,
    predictions: Sequence[Prediction] | None = None,
    bounds: Sequence[tuple[float, float]] | None = None,
    maxiter: int = 6,
    popsize: int = 3,
    runner: Runner = online_positions,
) -> SmootherTuneResult:
    """Tune the smoother's noise (log10 of :data:`TUNED`) by differential evolution on K folds.

    As :func:`companion.fusion.ekf.tune_ekf`: the objective is the mean over folds of the pooled
    RMSE of ``runner``'s positions (default: the online output; the batch smoother passes its
    own) on each fold's held-out trajectories. Only the trajectories given are used (pass
    training trajectories only). ``predictions``: one per trajectory (default dead reckoning).
    Raises ConfigError on a bad split or bounds, EstimatorError if a fold has no reference rows.
    """
    started = time.perf_counter()
    prm = base if base is not None else SmootherParams()
    by_name = {t.name: t for t in trajectories}
    if len(by_name) != len(trajectories):
        raise ConfigError("tune_fixed_lag: trajectory names must be unique")
    preds = (
        list(predictions)
        if predictions is not None
        else [default_prediction(t) for t in trajectories]
    )
    if len(preds) != len(trajectories):
        raise EstimatorError("tune_fixed_lag: one prediction per trajectory is needed")
    pred_of = {t.name: p for t, p in zip(trajectories, preds, strict=True)}
    split = kfold_trajectories([t.name for t in trajectories], folds, seed)
    fold_data = [[(by_name[n], pred_of[n]) for n in f.validation] for f in split]
    for f, fold in zip(split, fold_data, strict=True):
        if not any(np.all(np.isfinite(t.truth_ne), axis=1).any() for t, _ in fold):
            raise EstimatorError(f"tune_fixed_lag: fold {f.index} has no reference rows")
    b = list(bounds) if bounds is not None else [bnd for _, bnd in TUNED]
    if len(b) != len(TUNED):
        raise ConfigError(
            f"tune_fixed_lag: need {len(TUNED)} bounds ({', '.join(n for n, _ in TUNED)})"
        )
    from calib.search import run_de  # SciPy: only where tuning happens

    objective = _Objective(fold_data, prm, runner)
    found = run_de(
        objective, b, seed=seed, maxiter=maxiter, popsize=popsize, tol=1e-3, polish=False
    )
    scores = objective.fold_scores(found.x)
    return SmootherTuneResult(
        params=params_from(found.x, prm),
        fold_scores=tuple(scores),
        mean_val_rmse=float(np.mean(scores)),
        n_evals=found.n_evals,
        seconds=time.perf_counter() - started,
        seed=seed,
        folds=split,
    )


# --------------------------------------------------------------------------------------------
# Parameter files
# --------------------------------------------------------------------------------------------
PARAMS_FORMAT = "companion-smoother-params"
PARAMS_VERSION = 1


def save_params(
    path: str | Path, params: SmootherParams, info: Mapping[str, object] | None = None
) -> Path:
    """Write ``params`` (and what they were fitted on, ``info``) as JSON; returns the path."""
    return save_params_file(path, PARAMS_FORMAT, PARAMS_VERSION, params, info)


def load_params(path: str | Path) -> SmootherParams:
    """Read a file of :func:`save_params`. Raises ConfigError naming the file if it is
    missing, not JSON, of another format or a newer version, or has a bad parameter."""
    return load_params_file(path, PARAMS_FORMAT, PARAMS_VERSION, SmootherParams)
