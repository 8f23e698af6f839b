"""Learning through DVL outages: a body-velocity model for the seconds the DVL has lost the bottom.

While the DVL tracks the bottom every estimator propagates with it. Past the row builder's
hold (:mod:`models.rows`) its columns are NaN, and dead reckoning (every model built on it)
stops: a lost step, the position does not move. Over soft mud, a steep slope or a turn too
high above the bottom the DVL can be out for tens of seconds, and the vehicle travels tens of
metres meanwhile.

:class:`OutageVelocity` predicts the body velocity during an outage from the last seconds of
DVL before it and what the INS measures since. Per outage row, at age ``a`` (s) since the last
valid sample ``v0`` (body, forward-right-down; ``u0`` its forward part) with heading ``psi0``,
``R(psi)`` rotating body to north/east, ``r`` the yaw rate and ``dpsi = psi - psi0``::

    vbar  = mean body velocity over the DVL's last ``bias_window_s``        (waves averaged out)
    A     = integral of R(psi) [f_x - g sin(theta), f_y + g cos(theta) sin(phi)] dt   (N/E)
    b     = ((R(psi0) v0 - R(psi_w) v_w) - (A_0 - A_w)) / (t_0 - t_w)     (INS acceleration
            offset seen over that window, N/E: first sample v_w at t_w; 0 with < 2 s)
    phi   = [a R(-psi) b,  R(-dpsi) v0 - v0,  r u0, |r| u0,  a u0, a,  r, |r|,  vbar - v0]
    v     = v0[:2] + W^T phi,   v_z = v0_z

The second pair is the change of a constant *ground* velocity seen from the turning body
(the regression weighs the body-frame hold against the ground-frame one, i.e. the vehicle's
own speed against a current), the yaw-rate terms the side slip and speed loss of a turn, the
last pair the wave orbital velocity in the single sample a plain hold keeps for the whole
outage (at 0.3 m, +-6 cm/s: 2.4 m over 40 s). The strapdown velocity change itself is not a
feature: a MEMS unit's tilt errors leak gravity into it (0.3 deg: 5 cm/s^2) and the fit on
held-out dives was worse with it. ``W`` (12 x 2) is a ridge regression
(:func:`fit_outage_velocity`) that minimises the position error at the end of synthetic
outages cut into stretches where the DVL was valid: the target is the DVL's own track, so no
reference is needed. With every weight 0 it is the constant-body-velocity hold.

The velocity error variance per axis grows with the age, ``s0 + s2 a^2``, fitted so that the
position variance ``s0 T^2 + s2 T^4 / 2`` matches the synthetic outages' squared end errors;
an increment over ``dt`` at age ``a`` adds ``2 a dt (s0 + s2 a^2)`` to its variance (a fully
correlated velocity error), so the estimators weigh the fixes more as the outage grows. Past
``max_age_s`` the model does not know: the row stays NaN (a lost step), as before.

:class:`OutageBridge` puts the velocity model under any propagation model: rows are filled
(the DVL columns of an outage row replaced by the predicted velocity) before the inner model
sees them, online (:class:`OutageBridgeStepper`) and in batch alike (both run
:class:`OutageFiller`), so the fusion estimator, the hybrid EKF and the fixed-lag smoother use it
through ``[engine] model`` like any other model file (kind ``outage_bridge``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, PropagationModel, write_model_file
from models.rows import GRAVITY_MPS2
from models.trajectory import Trajectory

KIND = "outage_bridge"
LAYOUT_VERSION = 1
#: Names of the regression's features (module docstring), in order.
FEATURES: tuple[str, ...] = (
    "age_bias_x",
    "age_bias_y",
    "ground_hold_dv_x",
    "ground_hold_dv_y",
    "r_u0",
    "absr_u0",
    "age_u0",
    "age",
    "r",
    "absr",
    "window_mean_dv_x",
    "window_mean_dv_y",
)
_DVL = ("dvl_vx_mps", "dvl_vy_mps", "dvl_vz_mps")
_INS = ("heading_rad", "pitch_rad", "roll_rad", "rate_z_radps", "force_x_mps2", "force_y_mps2")


@dataclass(frozen=True)
class OutageSettings:
    """Settings of the outage velocity model (units in the names). ``max_age_s``: the longest
    outage bridged; ``bias_window_s``: the DVL seconds before an outage that calibrate the
    INS bias; ``train_max_age_s`` / ``train_stride_s`` / ``train_step_s``: the synthetic
    outages of the fit (their longest age, the spacing of their starts and of their targets);
    ``ridge``: the regression's regularisation (relative to the features' scale)."""

    max_age_s: float = 120.0
    bias_window_s: float = 5.0
    train_max_age_s: float = 60.0
    train_stride_s: float = 2.0
    train_step_s: float = 2.0
    ridge: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("max_age_s", "bias_window_s", "train_max_age_s", "train_stride_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise EstimatorError(f"outage settings: {name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.train_step_s) and self.train_step_s > 0):
            raise EstimatorError("outage settings: train_step_s must be finite and > 0")
        if not (math.isfinite(self.ridge) and self.ridge >= 0):
            raise EstimatorError("outage settings: ridge must be finite and >= 0")


def _columns(names: Sequence[str]) -> tuple[list[int], list[int]]:
    idx = {n: i for i, n in enumerate(names)}
    missing = [c for c in (*_DVL, *_INS) if c not in idx]
    if missing:
        raise EstimatorError(f"outage velocity model needs input columns {missing}")
    return [idx[c] for c in _DVL], [idx[c] for c in _INS]


def _to_body(psi: Any, n: Any, e: Any) -> tuple[Any, Any]:
    """``R(-psi) [n, e]``: a north/east vector in the body frame (forward, starboard)."""
    c, s = np.cos(psi), np.sin(psi)
    return c * n + s * e, -s * n + c * e


def _to_ne(psi: Any, x: Any, y: Any) -> tuple[Any, Any]:
    """``R(psi) [x, y]``: a body vector in north/east."""
    c, s = np.cos(psi), np.sin(psi)
    return c * x - s * y, s * x + c * y


def features(
    age_s: Any,
    psi: Any,
    psi0: float,
    v0: FloatArray,
    bias_ne: FloatArray,
    r: Any,
    mean_dv: FloatArray,
) -> FloatArray:
    """The regression's features (N, 12) of outage rows (module docstring): ages (N,),
    headings (N,), the start's heading and velocity, the bias (2,), yaw rates (N,) and the
    window's mean body velocity minus ``v0`` (2,). Vectorised; the online filler calls it
    with one row."""
    age = np.atleast_1d(np.asarray(age_s, dtype=np.float64))
    psi = np.atleast_1d(np.asarray(psi, dtype=np.float64))
    r = np.atleast_1d(np.asarray(r, dtype=np.float64))
    u0, w0 = float(v0[0]), float(v0[1])
    g_n, g_e = _to_ne(psi0, u0, w0)
    hx, hy = _to_body(psi, g_n, g_e)
    cx, cy = _to_body(psi, bias_ne[0] * age, bias_ne[1] * age)
    one = np.ones_like(age)
    return np.stack(
        [
            cx, cy, hx - u0, hy - w0, r * u0, np.abs(r) * u0, age * u0,
            age, r, np.abs(r), one * float(mean_dv[0]), one * float(mean_dv[1]),
        ],
        axis=1,
    )  # fmt: skip


class OutageFiller:
    """Row by row: remembers the last valid DVL sample and the INS since, and fills the DVL
    columns of an outage row with the predicted velocity. The one implementation of the
    rule: the batch path (:meth:`OutageVelocity.fill_rows`) runs it too."""

    def __init__(self, velocity: OutageVelocity, feature_names: Sequence[str]) -> None:
        self._v = velocity
        self._dvl, self._ins = _columns(feature_names)
        self._t = 0.0
        self._acc_int = np.zeros(2)
        self._psi = math.nan
        #: Valid samples of the last ``bias_window_s``: (t, ground velocity N/E, A, body v).
        self._ring: deque[tuple[float, FloatArray, FloatArray, FloatArray]] = deque()
        #: The last valid sample: (t, v, psi).
        self._last: tuple[float, FloatArray, float] | None = None
        #: The window's bias and mean velocity change, read once when an outage begins.
        self._window: tuple[FloatArray, FloatArray] | None = None

    def fill(self, row: FloatArray, dt_s: float) -> tuple[FloatArray, float]:
        """The row to propagate with, and its outage age (s; NaN when the row is not filled:
        valid DVL, or no valid sample yet, or older than ``max_age_s``)."""
        self._t += dt_s
        psi, theta, phi, r, fx, fy = (float(row[i]) for i in self._ins)
        if math.isfinite(psi):
            self._psi = psi
        if math.isfinite(self._psi) and all(math.isfinite(v) for v in (theta, phi, fx, fy)):
            ax = fx - GRAVITY_MPS2 * math.sin(theta)
            ay = fy + GRAVITY_MPS2 * math.cos(theta) * math.sin(phi)
            an, ae = _to_ne(self._psi, ax, ay)
            self._acc_int = self._acc_int + np.array([an, ae]) * dt_s
        vel = row[self._dvl]
        settings = self._v.settings
        if bool(np.all(np.isfinite(vel))) and math.isfinite(self._psi):
            v = np.array(vel, dtype=np.float64)
            g = np.array(_to_ne(self._psi, v[0], v[1]))  # ground velocity, N/E
            ring = self._ring
            ring.append((self._t, g, self._acc_int.copy(), v[:2].copy()))
            while ring and ring[0][0] < self._t - settings.bias_window_s - 1e-9:
                ring.popleft()
            self._last = (self._t, v, self._psi)
            self._window = None
            return row, math.nan
        last = self._last
        if last is None:
            return row, math.nan
        t0, v0, psi0 = last
        age = self._t - t0
        if age > settings.max_age_s:
            return row, math.nan
        if self._window is None:
            self._window = self._window_stats()
        bias, mean_dv = self._window
        rr = r if math.isfinite(r) else 0.0
        f = features(age, self._psi, psi0, v0, bias, rr, mean_dv)[0]
        pred = v0[:2] + f @ self._v.weights
        out = np.array(row, dtype=np.float64)
        out[self._dvl[0]], out[self._dvl[1]], out[self._dvl[2]] = pred[0], pred[1], v0[2]
        return out, age

    def _window_stats(self) -> tuple[FloatArray, FloatArray]:
        """The INS offset (N/E) over the ring and its mean body velocity minus the last
        sample's: computed when an outage begins, not on every row with a DVL."""
        ring = self._ring
        t_s, g_s, a_s, v_s = ring[-1]
        t_w, g_w, a_w, _ = ring[0]
        span = t_s - t_w
        bias = ((g_s - g_w) - (a_s - a_w)) / span if span >= 2.0 else np.zeros(2)
        mean_dv = np.mean([e[3] for e in ring], axis=0) - v_s
        return bias, mean_dv


@dataclass(frozen=True)
class OutageVelocity:
    """The fitted outage velocity model: ``weights`` (12, 2), the error variance
    ``s0 + s2 a^2`` per axis (``var_coef`` (2, 2): rows s0, s2), its settings, and the
    fit's diagnostics (``info``)."""

    weights: FloatArray
    var_coef: FloatArray
    settings: OutageSettings
    info: Mapping[str, Any]

    def variance_mps2(self, age_s: FloatArray) -> FloatArray:
        """Velocity error variance (N, 2) in (m/s)^2 at outage ages (N,)."""
        a2 = np.asarray(age_s, dtype=np.float64)[:, None] ** 2
        return np.maximum(self.var_coef[0][None, :] + self.var_coef[1][None, :] * a2, 0.0)

    def fill_rows(
        self, x: FloatArray, dt_s: FloatArray, feature_names: Sequence[str]
    ) -> tuple[FloatArray, FloatArray]:
        """Rows with every bridged outage row's DVL filled, and each row's age (NaN: not
        filled)."""
        filler = OutageFiller(self, feature_names)
        out = np.array(x, dtype=np.float64)
        ages = np.full(out.shape[0], np.nan)
        for i in range(out.shape[0]):
            out[i], ages[i] = filler.fill(out[i], float(dt_s[i]))
        return out, ages


class _Prepared:
    """One trajectory's per-row quantities for synthetic outages (as the filler keeps them)."""

    def __init__(self, traj: Trajectory) -> None:
        dvl, ins = _columns(traj.feature_names)
        x = traj.x
        n = x.shape[0]
        self.t = np.cumsum(traj.dt_s)
        self.dt = np.asarray(traj.dt_s, dtype=np.float64)
        psi = x[:, ins[0]].copy()
        good_psi = np.isfinite(psi)
        idx = np.where(good_psi, np.arange(n), 0)
        np.maximum.accumulate(idx, out=idx)
        self.psi = psi[idx]  # forward-filled (the filler holds the last finite heading)
        seen = np.maximum.accumulate(good_psi) if n else good_psi
        theta, phi, r, fx, fy = (x[:, i] for i in ins[1:])
        ok = np.isfinite(theta) & np.isfinite(phi) & np.isfinite(fx) & np.isfinite(fy) & seen
        with np.errstate(invalid="ignore"):
            ax = np.where(ok, fx - GRAVITY_MPS2 * np.sin(theta), 0.0)
            ay = np.where(ok, fy + GRAVITY_MPS2 * np.cos(theta) * np.sin(phi), 0.0)
        an, ae = _to_ne(np.where(seen, self.psi, 0.0), ax, ay)
        self.acc = np.cumsum(np.stack([an, ae], axis=1) * self.dt[:, None], axis=0)
        self.r = np.where(np.isfinite(r), r, 0.0)
        self.vel = x[:, dvl]
        self.valid = np.all(np.isfinite(self.vel), axis=1) & good_psi
        self.vidx = np.flatnonzero(self.valid)

    def window(self, s: int, window_s: float) -> tuple[FloatArray, FloatArray]:
        """The INS bias (N/E) seen over the DVL's last ``window_s`` before row ``s`` (valid
        rows only, as the filler's ring holds them), and the window's mean body velocity
        minus row ``s``'s."""
        t, vel, psi = self.t, self.vel, self.psi
        lo = int(np.searchsorted(t[self.vidx], t[s] - window_s - 1e-9, side="left"))
        hi = int(np.searchsorted(self.vidx, s, side="right"))
        ring = self.vidx[lo:hi]
        mean_dv = np.mean(vel[ring, :2], axis=0) - vel[s, :2]
        w = int(ring[0])
        span = t[s] - t[w]
        if span < 2.0:
            return np.zeros(2), mean_dv
        g_s = np.array(_to_ne(psi[s], vel[s, 0], vel[s, 1]))
        g_w = np.array(_to_ne(psi[w], vel[w, 0], vel[w, 1]))
        return np.asarray(((g_s - g_w) - (self.acc[s] - self.acc[w])) / span), mean_dv

    def features_after(self, s: int, rows: npt.NDArray[np.int64], window_s: float) -> FloatArray:
        """Features (len(rows), 12) of ``rows`` as if the DVL had been lost after row ``s``."""
        age = self.t[rows] - self.t[s]
        bias, mean_dv = self.window(s, window_s)
        return features(
            age, self.psi[rows], float(self.psi[s]), self.vel[s], bias, self.r[rows], mean_dv
        )


def synthetic_outages(
    traj: Trajectory, settings: OutageSettings
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Synthetic outages cut into ``traj`` where its DVL is valid: for each cut (every
    ``train_stride_s``) and each age ``T`` (every ``train_step_s`` up to ``train_max_age_s``,
    while the DVL stays valid), the design (M, 2, 24) of the position error at ``T`` as a
    linear function of ``vec(W)`` (north and east rows), the target (M, 2): the position
    the DVL's own velocity gave minus the constant-body-velocity hold's, and ``T`` (M,).
    The features are the filler's (a test checks the two agree)."""
    pr = _Prepared(traj)
    t, vel, psi = pr.t, pr.vel, pr.psi
    n = t.size
    designs, targets, ages = [], [], []
    next_start = -math.inf
    valid = pr.valid
    # end of the valid run each row belongs to (exclusive)
    run_end = np.empty(n, dtype=np.int64)
    nxt = n
    for i in range(n - 1, -1, -1):
        if not valid[i]:
            nxt = i
        run_end[i] = nxt
    for s in pr.vidx.tolist():
        if t[s] < next_start:
            continue
        next_start = t[s] + settings.train_stride_s
        hi = min(
            int(np.searchsorted(t, t[s] + settings.train_max_age_s, side="right")),
            int(run_end[s]),
        )
        rows = np.arange(s + 1, hi)
        if rows.size < 2:
            continue
        f = pr.features_after(s, rows, settings.bias_window_s)
        c, sn = np.cos(psi[rows]), np.sin(psi[rows])
        dt = pr.dt[rows][:, None]
        xn = np.concatenate(
            [np.cumsum(c[:, None] * f * dt, 0), np.cumsum(-sn[:, None] * f * dt, 0)], 1
        )
        xe = np.concatenate(
            [np.cumsum(sn[:, None] * f * dt, 0), np.cumsum(c[:, None] * f * dt, 0)], 1
        )
        dvx, dvy = vel[rows, 0] - vel[s, 0], vel[rows, 1] - vel[s, 1]
        dn, de = _to_ne(psi[rows], dvx, dvy)
        y = np.cumsum(np.stack([dn, de], axis=1) * dt, axis=0)
        age = t[rows] - t[s]
        keep = np.unique(np.floor(age / settings.train_step_s), return_index=True)[1][1:]
        if keep.size == 0:
            continue
        designs.append(np.stack([xn[keep], xe[keep]], axis=1))
        targets.append(y[keep])
        ages.append(age[keep])
    if not designs:
        return np.zeros((0, 2, 2 * len(FEATURES))), np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(designs), np.concatenate(targets), np.concatenate(ages)


def _variance_fit(age: FloatArray, err: FloatArray) -> FloatArray:
    """``s0, s2`` per axis (2, 2) of the velocity error variance ``s0 + s2 a^2`` whose
    position variance ``s0 T^2 + s2 T^4 / 2`` fits the squared position errors ``err`` (M, 2)
    at ages ``T`` by least squares on 5 s bins (every bin weighs the same), clipped at 0."""
    edges = np.arange(0.0, float(age.max()) + 5.0, 5.0)
    which = np.digitize(age, edges) - 1
    rows, vals = [], []
    for k in np.unique(which):
        m = which == k
        if m.sum() < 5:
            continue
        rows.append([float(np.mean(age[m] ** 2)), float(np.mean(age[m] ** 4)) / 2.0])
        vals.append(np.mean(err[m] ** 2, axis=0))
    if len(rows) < 2:
        return np.zeros((2, 2))
    a, y = np.array(rows), np.array(vals)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    if np.any(coef < 0):  # one term only: the better of the two
        c0 = np.array([np.linalg.lstsq(a[:, :1], y[:, j], rcond=None)[0][0] for j in range(2)])
        coef = np.stack([np.maximum(c0, 0.0), np.zeros(2)])
    return np.asarray(coef)


def fit_outage_velocity(
    trajectories: Sequence[Trajectory], settings: OutageSettings | None = None
) -> OutageVelocity:
    """Fit :class:`OutageVelocity` on ``trajectories``: ``W`` minimises the position error of
    the synthetic outages at their ends (each weighted by 1 / T, so that every age counts
    alike), the DVL's own velocity the target (no reference needed). Deterministic. Raises
    EstimatorError when they hold too few synthetic outages."""
    s = settings if settings is not None else OutageSettings()
    parts = [synthetic_outages(t, s) for t in trajectories]
    x = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 2, 2 * len(FEATURES)))
    y = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 2))
    age = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0)
    if x.shape[0] < 2 * len(FEATURES):
        raise EstimatorError(
            f"outage velocity model: {x.shape[0]} synthetic outage ends; need at least "
            f"{2 * len(FEATURES)} (longer stretches of valid DVL)"
        )
    w = 1.0 / np.maximum(age, 1.0)
    a = (x * w[:, None, None]).reshape(-1, x.shape[2])
    b = (y * w[:, None]).reshape(-1)
    scale = np.sqrt(np.mean(a**2, axis=0))
    scale[scale == 0] = 1.0
    g = a / scale
    lam = s.ridge * g.shape[0]
    sol = np.linalg.solve(g.T @ g + lam * np.eye(g.shape[1]), g.T @ b) / scale
    k = len(FEATURES)
    weights = np.stack([sol[:k], sol[k:]], axis=1)
    err = y - np.einsum("maj,j->ma", x, sol)
    var_coef = _variance_fit(age, err)
    long = age >= 30.0
    info = {
        "outage_ends": int(x.shape[0]),
        "trajectories": len(trajectories),
        "rms_end_error_30s_plus_m": float(np.sqrt(np.mean(np.sum(err[long] ** 2, 1))))
        if long.any()
        else None,
        "hold_rms_end_error_30s_plus_m": float(np.sqrt(np.mean(np.sum(y[long] ** 2, 1))))
        if long.any()
        else None,
    }
    return OutageVelocity(weights, var_coef, s, info)


class OutageBridge:
    """Any propagation model with the outage velocity model filling its DVL outages; a
    :class:`~models.base.PropagationModel` (module docstring)."""

    kind = KIND

    def __init__(self, inner: PropagationModel, velocity: OutageVelocity) -> None:
        _columns(inner.feature_names)
        self.inner = inner
        self.velocity = velocity
        self.feature_names: tuple[str, ...] = tuple(inner.feature_names)
        self.window: int = int(getattr(inner, "window", 1))
        self.inner_kind: str = str(getattr(inner, "inner_kind", inner.kind))

    @property
    def rate_hz(self) -> float | None:
        """The inner model's training rate."""
        return self.inner.rate_hz

    @property
    def form(self) -> str:
        """The inner model's form, for reports."""
        return str(getattr(self.inner, "form", self.inner.kind))

    def check_rate(self, rate_hz: float) -> None:
        """The inner model's rule."""
        self.inner.check_rate(rate_hz)

    def _widen(self, pred: Prediction, ages: FloatArray, dt_s: FloatArray) -> Prediction:
        bridged = np.isfinite(ages) & np.all(np.isfinite(pred.increment_m), axis=1)
        if not bridged.any():
            return pred
        var = (
            np.zeros_like(pred.increment_m)
            if pred.variance_m2 is None
            else np.array(pred.variance_m2, dtype=np.float64)
        )
        a = np.where(bridged, ages, 0.0)
        extra = 2.0 * a[:, None] * np.asarray(dt_s)[:, None] * self.velocity.variance_mps2(a)
        var[bridged] += extra[bridged]
        return Prediction(pred.increment_m, var)

    def predict(self, x: FloatArray, dt_s: FloatArray) -> Prediction:
        """The inner model's increments over the filled rows, the outage variance added."""
        filled, ages = self.velocity.fill_rows(x, dt_s, self.feature_names)
        return self._widen(self.inner.predict(filled, dt_s), ages, np.asarray(dt_s))

    def stepper(self) -> OutageBridgeStepper:
        """A fresh online stepper whose outputs equal :meth:`predict` row by row."""
        return OutageBridgeStepper(self)

    def parts(self) -> tuple[dict[str, Any], dict[str, FloatArray]]:
        """The model file's meta and arrays (the inner model's under ``inner/``)."""
        from dataclasses import asdict

        inner_meta, inner_arrays = _parts_of(self.inner)
        meta = {
            "layout_version": LAYOUT_VERSION,
            "feature_names": list(self.feature_names),
            "inner": {**inner_meta, "kind": self.inner.kind},
            "settings": asdict(self.velocity.settings),
            "info": dict(self.velocity.info),
        }
        if self.inner.rate_hz is not None:
            meta["rate_hz"] = self.inner.rate_hz
        arrays = {f"inner/{k}": v for k, v in inner_arrays.items()}
        arrays["weights"] = self.velocity.weights
        arrays["var_coef"] = self.velocity.var_coef
        return meta, arrays

    def save(self, path: str | Path) -> None:
        """Write the model file (:meth:`parts`)."""
        write_model_file(path, KIND, *self.parts())


def _parts_of(model: Any) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    """A model's file meta and arrays (dead reckoning has settings only)."""
    if hasattr(model, "parts"):
        meta, arrays = model.parts()
        return dict(meta), dict(arrays)
    if hasattr(model, "to_meta"):
        return dict(model.to_meta()), {}
    raise EstimatorError(f"outage bridge: cannot store a {model.kind!r} model inside")


class OutageBridgeStepper:
    """One row at a time: :class:`OutageFiller`, then the inner model's stepper."""

    def __init__(self, model: OutageBridge) -> None:
        self._m = model
        self._fill = OutageFiller(model.velocity, model.feature_names)
        self._inner = model.inner.stepper()

    def step(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray | None]:
        """Increment (2,) and variance (2,) of one raw row (see :class:`~models.base.Stepper`)."""
        row = np.asarray(x, dtype=np.float64)
        if row.shape != (len(self._m.feature_names),):
            raise EstimatorError(
                f"outage bridge expects a ({len(self._m.feature_names)},) row, got {row.shape}"
            )
        filled, age = self._fill.fill(row, float(dt_s))
        inc, var = self._inner.step(filled, dt_s)
        if math.isfinite(age) and bool(np.all(np.isfinite(inc))):
            v = np.zeros(2) if var is None else np.array(var, dtype=np.float64)
            v += 2.0 * age * float(dt_s) * self._m.velocity.variance_mps2(np.array([age]))[0]
            return inc, v
        return inc, var


def load_parts(meta: Mapping[str, Any], arrays: Mapping[str, FloatArray]) -> OutageBridge:
    """Rebuild an OutageBridge from a model file's parts (see :mod:`models.registry`)."""
    from models.registry import load_parts_of

    if int(meta.get("layout_version", 0)) != LAYOUT_VERSION:
        raise EstimatorError(f"outage bridge layout {meta.get('layout_version')} not supported")
    inner_meta = dict(meta["inner"])
    prefix = "inner/"
    inner_arrays = {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
    inner = load_parts_of(str(inner_meta["kind"]), inner_meta, inner_arrays)
    settings = OutageSettings(**dict(meta.get("settings", {})))
    w = np.asarray(arrays["weights"], dtype=np.float64)
    vc = np.asarray(arrays["var_coef"], dtype=np.float64)
    if w.shape != (len(FEATURES), 2) or vc.shape != (2, 2):
        raise EstimatorError("outage bridge: weights must be (12, 2) and var_coef (2, 2)")
    velocity = OutageVelocity(w, vc, settings, dict(meta.get("info", {})))
    return OutageBridge(inner, velocity)
