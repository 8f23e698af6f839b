"""Physics-informed residual propagation: dead reckoning's geometry plus a learned correction.

The known geometry is not learned. Per step of ``dt_t`` seconds (each row's own duration: any
rate), with the DVL body velocity ``v`` (as :mod:`models.dead_reckoning` uses it) and the INS
heading ``psi``::

    dp_t = R(psi_t) (v_t + c_t) dt_t            R(a) = [[cos a, -sin a], [sin a, cos a]]
    c_t  = g(phi_t)                              learned body-frame correction, m/s (forward, right)

so the network only has to learn what DVL dead reckoning gets wrong, in the frame where those
errors live: a scale factor and a mounting misalignment (a fraction of ``v``), the lever arm
(``omega x r``: rates times velocity), tilt-coupled heading errors under acceleration, what the
vehicle does while a DVL sample is held. ``phi`` holds inputs that do not wrap
(:data:`RESIDUAL_FEATURES`): the DVL velocity and speed, sin/cos of the heading (never the raw
angle), pitch, roll, body rates, specific force and its low-passed horizontal part (time constant
:data:`LOW_PASS_TAU_S`: the sustained acceleration that pulls an AHRS's gravity reference), and
the depth for the depth-aware variant. Inputs are standardised on training rows only (inside
the inner model). The correction is a velocity, so a memoryless ``g`` (DNN, BSsMSLNN) serves any
rate; the stateful LSTM's recurrence runs on its training grid (:mod:`models.rates`).

The inner regressor ``g`` is one of the project's networks (:class:`~models.dnn.DnnModel`,
:class:`~models.lstm.LstmModel`, :class:`~models.bsmslnn.BsmslnnModel`) whose two outputs are
read as ``c`` in m/s. Its training is about drift, not per-step error: the torch models minimise
the error of the integrated displacement over windows of :data:`DRIFT_WINDOWS_S`
(:func:`models.train_torch.train_residual`), BSsMSLNN regresses the window-averaged residual
velocity (:func:`smoothed_targets`; ``docs/bsmslnn.md`` derives why that is the same drift
objective for slowly varying corrections).

Variance per axis (m^2): dead reckoning's (hold rule) plus the correction's predictive
variance rotated into north/east, ``dt tau_v (cos^2 psi var_x + sin^2 psi var_y)`` (north) and
``dt tau_v (sin^2 psi var_x + cos^2 psi var_y)`` (east), when the inner model gives one
(BSsMSLNN); ``tau_v`` is dead reckoning's velocity-error correlation time (linear in ``dt``,
so the same per second at every rate; equal to the former ``dt^2`` at 20 Hz).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import EstimatorError
from models.base import DEPTH_FEATURE, INS_FEATURES, FloatArray, Prediction, write_model_file
from models.bsmslnn.model import BsmslnnModel
from models.bsmslnn.settings import TrainingSettings
from models.dead_reckoning import DeadReckoning, DeadReckoningSettings, HeldInputs
from models.rates import check_step_dt
from models.trajectory import (
    Trajectory,
    normalise_weights,
    pair_weights,
    position_variances,
    weight_scale,
)

KIND = "residual"
LAYOUT_VERSION = 1
#: Inner regressors a residual model can hold.
INNER_KINDS: tuple[str, ...] = ("dnn", "lstm", "bsmslnn")
#: Time constant (s) of the low-passed specific force feature.
LOW_PASS_TAU_S = 1.0
#: Windows (s) of the drift objective.
DRIFT_WINDOWS_S: tuple[float, ...] = (5.0, 20.0, 60.0)
#: Inputs of the correction network, in order (``depth_m`` appended when depth-aware).
RESIDUAL_FEATURES: tuple[str, ...] = (
    "dvl_vx_mps",
    "dvl_vy_mps",
    "dvl_vz_mps",
    "speed_mps",
    "sin_heading",
    "cos_heading",
    "pitch_rad",
    "roll_rad",
    "rate_x_radps",
    "rate_y_radps",
    "rate_z_radps",
    "force_x_mps2",
    "force_y_mps2",
    "force_z_mps2",
    "force_x_lp_mps2",
    "force_y_lp_mps2",
)


def residual_feature_names(depth_aware: bool) -> tuple[str, ...]:
    """The correction network's input names."""
    return (*RESIDUAL_FEATURES, DEPTH_FEATURE) if depth_aware else RESIDUAL_FEATURES


def low_pass(
    x: FloatArray, dt_s: FloatArray, tau_s: float, start: FloatArray | None = None
) -> FloatArray:
    """First-order low-pass of rows ``x`` (N, k) with steps ``dt_s`` (N,), started at ``start``
    (default: the first row), the recursion the online stepper runs row by row."""
    out = np.empty_like(x)
    state = x[0].copy() if start is None else np.array(start, dtype=np.float64)
    a = np.exp(-np.asarray(dt_s, dtype=np.float64) / tau_s)
    for i in range(x.shape[0]):
        state = a[i] * state + (1.0 - a[i]) * x[i]
        out[i] = state
    return out


class _Columns:
    """Where each raw input column is in the paper's x rows."""

    def __init__(self, feature_names: Sequence[str]) -> None:
        index = {n: i for i, n in enumerate(feature_names)}
        missing = [n for n in INS_FEATURES if n not in index]
        if missing:
            raise EstimatorError(f"residual model needs input columns {missing}")
        self.pitch, self.roll = index["pitch_rad"], index["roll_rad"]
        self.rates = [index[f"rate_{a}_radps"] for a in "xyz"]
        self.force = [index[f"force_{a}_mps2"] for a in "xyz"]
        self.depth = index.get(DEPTH_FEATURE)


def _phi(
    x: FloatArray, held: HeldInputs, cols: _Columns, force_lp: FloatArray, depth_aware: bool
) -> FloatArray:
    """Feature rows (N, F) from raw rows and the held DVL velocity / heading."""
    v = np.nan_to_num(held.velocity_body_mps)  # nothing valid held yet: zero, as online
    psi = np.nan_to_num(held.heading_rad)
    parts = [
        v,
        np.hypot(v[:, 0], v[:, 1])[:, None],
        np.sin(psi)[:, None],
        np.cos(psi)[:, None],
        np.nan_to_num(x[:, [cols.pitch, cols.roll]]),
        np.nan_to_num(x[:, cols.rates]),
        np.nan_to_num(x[:, cols.force]),
        force_lp,
    ]
    if depth_aware:
        assert cols.depth is not None
        parts.append(np.nan_to_num(x[:, [cols.depth]]))
    return np.hstack(parts)


@dataclass(frozen=True)
class ResidualInputs:
    """One trajectory prepared for training or prediction (N rows).

    ``phi`` (N, F) features; ``cos``/``sin`` of the held heading; ``dt_s``; ``base_m`` (N, 2)
    dead reckoning's increments (0 where it has none); ``usable`` (N,) where dead reckoning
    has an increment; ``truth`` (N + 1, 2) the reference before step 0 (``p0``) and after each
    step (NaN where missing); ``truth_var`` (N + 1,) its per-axis variance when the labels come
    from the smoother (the windows' label weights), None for a reference.
    """

    phi: FloatArray
    cos: FloatArray
    sin: FloatArray
    dt_s: FloatArray
    base_m: FloatArray
    base_var_m2: FloatArray
    usable: np.ndarray
    truth: FloatArray
    truth_var: FloatArray | None = None


def prepare(
    x: FloatArray,
    dt_s: FloatArray,
    feature_names: Sequence[str],
    *,
    depth_aware: bool,
    dr_settings: DeadReckoningSettings | None = None,
    truth_ne: FloatArray | None = None,
    p0_ne: FloatArray | None = None,
    truth_var: FloatArray | None = None,
) -> ResidualInputs:
    """Features, rotation, dead reckoning and (optionally) the reference of one trajectory
    whose row ``i`` ends a step of ``dt_s[i]`` seconds."""
    x = np.asarray(x, dtype=np.float64)
    dr = DeadReckoning(feature_names, dr_settings)
    held = dr.held_inputs(x, dt_s)
    cols = _Columns(feature_names)
    if depth_aware and cols.depth is None:
        raise EstimatorError("depth-aware residual model needs the depth_m column")
    force = np.nan_to_num(x[:, cols.force[:2]])
    force_lp = low_pass(force, held.dt_s, LOW_PASS_TAU_S) if len(force) else force
    phi = _phi(x, held, cols, force_lp, depth_aware)
    pred = dr.predict(x, held.dt_s)
    base = np.where(held.usable[:, None], np.nan_to_num(pred.increment_m), 0.0)
    assert pred.variance_m2 is not None  # dead reckoning always gives one
    var = np.where(held.usable[:, None], pred.variance_m2, np.inf)
    n = x.shape[0]
    if truth_ne is None:
        truth = np.full((n + 1, 2), np.nan)
    else:
        start = np.full((1, 2), np.nan) if p0_ne is None else np.asarray(p0_ne)[None, :]
        truth = np.vstack([start, np.asarray(truth_ne, dtype=np.float64)])
    psi = np.nan_to_num(held.heading_rad)
    return ResidualInputs(
        phi=phi,
        cos=np.cos(psi),
        sin=np.sin(psi),
        dt_s=held.dt_s,
        base_m=base,
        base_var_m2=var,
        usable=held.usable,
        truth=truth,
        truth_var=None if truth_var is None else np.asarray(truth_var, dtype=np.float64),
    )


def prepare_trajectory(
    traj: Trajectory, *, depth_aware: bool, dr_settings: DeadReckoningSettings | None = None
) -> ResidualInputs:
    """:func:`prepare` of a table, with its reference (training and validation)."""
    return prepare(
        traj.x,
        traj.dt_s,
        traj.feature_names,
        depth_aware=depth_aware,
        dr_settings=dr_settings,
        truth_ne=traj.truth_ne,
        p0_ne=traj.p0_ne,
        truth_var=position_variances(traj),
    )


def body_residual_m(inp: ResidualInputs) -> FloatArray:
    """Per step (N, 2): the reference displacement minus dead reckoning's, rotated back into
    the body frame (forward, right), in metres; NaN where the reference is missing."""
    d = np.diff(inp.truth, axis=0) - inp.base_m
    fwd = inp.cos * d[:, 0] + inp.sin * d[:, 1]
    right = -inp.sin * d[:, 0] + inp.cos * d[:, 1]
    out = np.stack([fwd, right], axis=1)
    out[~inp.usable] = np.nan
    return out


def _window_bounds(dt_s: FloatArray, window_s: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Per row, the centred window of about ``window_s`` seconds as step indices [lo, hi)
    (cut at the ends) and its half width in rows: row t's window spans the positions
    ``lo[t]`` .. ``hi[t]``."""
    n = dt_s.shape[0]
    half = max(1, round(window_s / float(np.median(dt_s)) / 2))
    idx = np.arange(n)
    return np.clip(idx - half, 0, n), np.clip(idx + half + 1, 0, n), half


def _window_mean(values: FloatArray, dt_s: FloatArray, window_s: float) -> FloatArray:
    """Centred window means (N, k) of per-step ``values * dt`` over ``window_s`` (NaN where the
    window is not full or holds a NaN), divided by the window's duration."""
    lo, hi, half = _window_bounds(dt_s, window_s)
    ok = np.all(np.isfinite(values), axis=1)
    vz = np.where(ok[:, None], values, 0.0) * dt_s[:, None]
    c = np.vstack([np.zeros((1, values.shape[1])), np.cumsum(vz, axis=0)])
    cnt = np.concatenate([[0], np.cumsum(ok)])
    tsum = np.concatenate([[0.0], np.cumsum(dt_s)])
    width = hi - lo
    full = ((cnt[hi] - cnt[lo]) == width) & (width == 2 * half + 1)
    out = (c[hi] - c[lo]) / (tsum[hi] - tsum[lo])[:, None]
    out[~full] = np.nan
    return out


def smoothed_targets(inp: ResidualInputs, window_s: float) -> FloatArray:
    """The window-averaged body-frame residual velocity (N, 2) in m/s: the regression target
    of a per-row model trained on drift (NaN where the window is not fully known).

    For row t, the body residual displacements of the ``window_s`` centred on t are summed and
    divided by their duration. Reference noise telescopes out of the sum (it enters only at
    the window's two ends), so a 1 cm RTK noise is 2 cm / window_s m/s in the target, not
    2 cm / dt per row.
    """
    r = body_residual_m(inp)
    if r.shape[0] == 0:
        return r
    with np.errstate(invalid="ignore", divide="ignore"):
        return _window_mean(r / inp.dt_s[:, None], inp.dt_s, window_s)


def target_weights(inp: ResidualInputs, window_s: float) -> FloatArray | None:
    """Unnormalised label weights (N,) of :func:`smoothed_targets`: row t's target is the
    difference of the labelled positions at its window's two ends, so its weight is
    :func:`models.trajectory.pair_weights` of those two (None for reference labels)."""
    if inp.truth_var is None:
        return None
    if inp.dt_s.shape[0] == 0:
        return np.zeros(0)
    lo, hi, _ = _window_bounds(inp.dt_s, window_s)
    return pair_weights(inp.truth_var, lo, hi)


def effect_shift(phi: FloatArray, effect: tuple[float, float]) -> FloatArray:
    """The correction (N, 2) m/s of a heading offset ``effect[0]`` (rad) and a DVL scale error
    ``effect[1]``: ``b (v_y, -v_x) + s (v_x, v_y)`` from the feature rows' DVL velocity."""
    b, sc = effect
    vx, vy = phi[:, 0], phi[:, 1]
    return np.stack([b * vy + sc * vx, -b * vx + sc * vy], axis=1)


def effect_directions(inp: ResidualInputs, window_s: float) -> FloatArray:
    """Per row (N, 2, 2): how a dive's heading bias ``b`` (rad) and DVL scale error ``s`` move
    the window-averaged body residual, ``b (v_y, -v_x) + s (v_x, v_y)`` (small angles), with the
    window-averaged DVL velocity: the BSsMSLNN residual's per-dive random effects."""
    v = _window_mean(inp.phi[:, :2], inp.dt_s, window_s)
    heading = np.stack([v[:, 1], -v[:, 0]], axis=1)
    scale = v
    return np.stack([heading, scale], axis=2)


class ResidualModel:
    """Dead reckoning + a learned body-frame correction; a :class:`~models.base.PropagationModel`.

    ``inner`` is a DnnModel, LstmModel or BsmslnnModel over :func:`residual_feature_names`
    whose 2 outputs are the correction in m/s. ``feature_names`` are the raw input columns
    (the same rows as every other model).
    """

    kind = KIND

    def __init__(
        self,
        inner: Any,
        feature_names: Sequence[str],
        *,
        depth_aware: bool = False,
        dr_settings: DeadReckoningSettings | None = None,
        effect: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """``effect`` = (heading offset rad, DVL scale error): a fixed correction
        :func:`effect_shift` added to the inner model's (the residual BSsMSLNN's shared
        dive effect, :func:`effect_of`)."""
        if getattr(inner, "kind", None) not in INNER_KINDS:
            raise EstimatorError(f"residual model: inner kind must be one of {INNER_KINDS}")
        want = residual_feature_names(depth_aware)
        if tuple(inner.feature_names) != want:
            raise EstimatorError(
                f"residual model: inner model takes {inner.feature_names}, needs {want}"
            )
        self.inner = inner
        self.inner_kind: str = inner.kind
        self.feature_names: tuple[str, ...] = tuple(feature_names)
        self.depth_aware = depth_aware
        self.dr_settings = dr_settings if dr_settings is not None else DeadReckoningSettings()
        self.window: int = int(inner.window)
        #: The rate the correction network was trained at (its rows' rate).
        self.rate_hz: float | None = getattr(inner, "rate_hz", None)
        self.effect = (float(effect[0]), float(effect[1]))
        if not all(math.isfinite(v) for v in self.effect):
            raise EstimatorError("residual model: effect must be finite")
        self._dr = DeadReckoning(self.feature_names, self.dr_settings)
        self._cols = _Columns(self.feature_names)
        if depth_aware and self._cols.depth is None:
            raise EstimatorError("depth-aware residual model needs the depth_m column")
        self.history: Any = getattr(inner, "history", None)

    @property
    def form(self) -> str:
        """The model's form, for reports: ``residual``."""
        return "residual"

    def check_rate(self, rate_hz: float) -> None:
        """Raise EstimatorError if rows at ``rate_hz`` cannot be served: dead reckoning and a
        memoryless correction serve any rate, the stateful LSTM's the rates its grid serves."""
        self.inner.check_rate(rate_hz)

    def correction(self, phi: FloatArray, dt_s: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """The body-frame correction (N, 2) in m/s for feature rows with step durations
        ``dt_s``, and its variance or None."""
        pred = self.inner.outputs(phi, dt_s)
        c = pred.increment_m
        if self.effect != (0.0, 0.0):
            c = c + effect_shift(phi, self.effect)
        return c, pred.variance_m2

    def increments(
        self, inp: ResidualInputs, c: FloatArray, var_c: FloatArray | None
    ) -> Prediction:
        """Increments and variances from prepared inputs and a correction (N, 2)."""
        dt = inp.dt_s
        dn = (inp.cos * c[:, 0] - inp.sin * c[:, 1]) * dt
        de = (inp.sin * c[:, 0] + inp.cos * c[:, 1]) * dt
        inc = inp.base_m + np.stack([dn, de], axis=1)
        var = np.array(inp.base_var_m2, dtype=np.float64)
        if var_c is not None:
            c2, s2 = inp.cos**2, inp.sin**2
            w = dt * self.dr_settings.velocity_error_tau_s  # per step, linear in dt
            var[:, 0] += w * (c2 * var_c[:, 0] + s2 * var_c[:, 1])
            var[:, 1] += w * (s2 * var_c[:, 0] + c2 * var_c[:, 1])
        inc[~inp.usable] = np.nan
        var[~inp.usable] = np.inf
        return Prediction(inc, var)

    def predict(self, x: FloatArray, dt_s: FloatArray) -> Prediction:
        """Increments (N, 2) and per-axis variances (N, 2) for the rows of ONE trajectory, row
        ``i`` over ``dt_s[i]`` seconds."""
        inp = prepare(
            x, dt_s, self.feature_names, depth_aware=self.depth_aware, dr_settings=self.dr_settings
        )
        c, var_c = self.correction(inp.phi, inp.dt_s)
        return self.increments(inp, c, var_c)

    def stepper(self) -> ResidualStepper:
        """A fresh online stepper whose outputs equal :meth:`predict` row by row."""
        return ResidualStepper(self)

    def parts(self) -> tuple[dict[str, Any], dict[str, FloatArray]]:
        """The model file's meta and arrays (the inner model's under ``inner/``)."""
        inner_meta, inner_arrays = self.inner.parts()
        meta = {
            "layout_version": LAYOUT_VERSION,
            "feature_names": list(self.feature_names),
            "depth_aware": self.depth_aware,
            "dr_settings": {
                k: getattr(self.dr_settings, k) for k in DeadReckoningSettings.__dataclass_fields__
            },
            "low_pass_tau_s": LOW_PASS_TAU_S,
            "inner_kind": self.inner_kind,
            "inner": {**inner_meta, "kind": self.inner_kind},
            "effect": list(self.effect),
        }
        return meta, {f"inner/{k}": v for k, v in inner_arrays.items()}

    def save(self, path: str | Path) -> None:
        """Write the model file (:meth:`parts`)."""
        write_model_file(path, KIND, *self.parts())


class ResidualStepper:
    """One raw row at a time: dead reckoning's hold rule, the low-pass state, the inner
    model's own stepper (an LSTM keeps its window) on the feature row."""

    def __init__(self, model: ResidualModel) -> None:
        self._m = model
        self._dr = model._dr.stepper()
        self._inner = model.inner.stepper()
        self._lp: FloatArray | None = None
        self._t_s = 0.0
        self._vel = np.zeros(3)
        self._psi = 0.0
        self._have_vel = self._have_att = False

    def step(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray | None]:
        """Increment (2,) in m and its variance (2,) in m^2 for one raw row ending a step of
        ``dt_s`` seconds (NaN when DR has none). Raises EstimatorError on a wrong row width or
        a ``dt_s`` that is not finite and > 0."""
        m = self._m
        row = np.asarray(x, dtype=np.float64)
        if row.shape != (len(m.feature_names),):
            raise EstimatorError(
                f"residual model expects a ({len(m.feature_names)},) row, got {row.shape}"
            )
        dt = check_step_dt(dt_s)
        base, base_var = self._dr.step(row, dt)
        dr = m._dr
        vel = row[dr._vel_idx]
        if np.all(np.isfinite(vel)):
            self._vel[: vel.shape[0]] = vel
            self._have_vel = True
        psi = row[dr._att_idx[0]]
        if math.isfinite(psi):
            self._psi = float(psi)
            self._have_att = True
        cols = m._cols
        force = np.nan_to_num(row[cols.force[:2]])
        if self._lp is None:
            self._lp = force.copy()
        a = math.exp(-dt / LOW_PASS_TAU_S)
        self._lp = a * self._lp + (1.0 - a) * force
        held = HeldInputs(
            np.array([self._psi]),
            np.zeros(1),
            np.zeros(1),
            self._vel[None, :].copy(),
            np.array([dt]),
            np.zeros(1),
            np.array([True]),
        )
        phi = _phi(row[None, :], held, cols, self._lp[None, :], m.depth_aware)
        c, var_c = self._inner.outputs(phi[0], dt)
        if m.effect != (0.0, 0.0):
            c = c + effect_shift(phi, m.effect)[0]
        if not (math.isfinite(base[0]) and math.isfinite(base[1])):
            return np.full(2, np.nan), np.full(2, np.inf)
        cs, sn = math.cos(self._psi), math.sin(self._psi)
        inc = np.array(
            [base[0] + (cs * c[0] - sn * c[1]) * dt, base[1] + (sn * c[0] + cs * c[1]) * dt]
        )
        var = np.array(base_var, dtype=np.float64)
        if var_c is not None:
            w = dt * m.dr_settings.velocity_error_tau_s
            var[0] += w * (cs**2 * var_c[0] + sn**2 * var_c[1])
            var[1] += w * (sn**2 * var_c[0] + cs**2 * var_c[1])
        return inc, var


def load_parts(meta: Mapping[str, Any], arrays: Mapping[str, FloatArray]) -> ResidualModel:
    """Rebuild a ResidualModel from a model file's parts (see :mod:`models.registry`)."""
    from models.registry import LOADERS, load_parts_of

    layout = meta.get("layout_version")
    if not isinstance(layout, int) or layout > LAYOUT_VERSION:
        raise EstimatorError(f"residual model layout {layout!r} is not supported")
    inner_kind = meta.get("inner_kind")
    if inner_kind not in INNER_KINDS or inner_kind not in LOADERS:
        raise EstimatorError(f"residual model: unknown inner kind {inner_kind!r}")
    inner_meta = meta.get("inner")
    if not isinstance(inner_meta, dict):
        raise EstimatorError("residual model file lacks the inner model's meta")
    inner_arrays = {k[len("inner/") :]: v for k, v in arrays.items() if k.startswith("inner/")}
    inner = load_parts_of(str(inner_kind), inner_meta, inner_arrays)
    settings = meta.get("dr_settings", {})
    if not isinstance(settings, dict):
        raise EstimatorError("residual model file: dr_settings must be a table")
    dr = DeadReckoningSettings.from_dict(settings)
    names = meta.get("feature_names")
    if not isinstance(names, list):
        raise EstimatorError("residual model file lacks feature_names")
    effect = meta.get("effect", [0.0, 0.0])
    if not (isinstance(effect, list) and len(effect) == 2):
        raise EstimatorError("residual model file: effect must be [heading_rad, scale]")
    return ResidualModel(
        inner,
        names,
        depth_aware=bool(meta.get("depth_aware")),
        dr_settings=dr,
        effect=(float(effect[0]), float(effect[1])),
    )


#: Window (s) of the BSsMSLNN residual's regression target (:func:`smoothed_targets`).
TARGET_WINDOW_S = DRIFT_WINDOWS_S[0]


def residual_rows(
    inputs: Sequence[ResidualInputs], window_s: float = TARGET_WINDOW_S
) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray]]:
    """Labelled feature rows with their window-averaged body residual (m/s), per trajectory,
    and the rows without a target (the semi-supervised gates' unlabelled rows)."""
    xs, ys, unl, _, _ = _labelled(inputs, window_s)
    return xs, ys, unl


def _labelled(
    inputs: Sequence[ResidualInputs], window_s: float
) -> tuple[
    list[FloatArray], list[FloatArray], list[FloatArray], list[FloatArray], list[FloatArray] | None
]:
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    unl: list[FloatArray] = []
    us: list[FloatArray] = []
    ws: list[FloatArray | None] = []
    for inp in inputs:
        y = smoothed_targets(inp, window_s)
        u = effect_directions(inp, window_s)
        w = target_weights(inp, window_s)
        ok = np.all(np.isfinite(y), axis=1) & inp.usable & np.all(np.isfinite(u), axis=(1, 2))
        if w is not None:
            ok &= np.isfinite(w)
        if ok.sum() >= 2:
            xs.append(inp.phi[ok])
            ys.append(y[ok])
            us.append(u[ok])
            ws.append(None if w is None else w[ok])
        if (~ok).any():
            unl.append(inp.phi[~ok])
    return xs, ys, unl, us, normalise_weights(ws)


def correction_scale_mps(inputs: Sequence[ResidualInputs]) -> float:
    """The spread (m/s) of the window-averaged residual on training rows: the output unit of
    the correction networks (a floor of 1 mm/s keeps a perfect DVL from dividing by 0)."""
    _, ys, _ = residual_rows(inputs)
    if not ys:
        raise EstimatorError(
            "residual training: no row with a reference on both sides (sessions without a "
            "reference train with --labels smoother)"
        )
    return max(1e-3, float(np.std(np.concatenate(ys))))


def _window_terms(
    inp: ResidualInputs, c: FloatArray, windows_s: Sequence[float]
) -> list[tuple[FloatArray, FloatArray, FloatArray | None, float]]:
    """Per window length: the displacement error (M, 2) of dead reckoning + correction ``c`` over
    every window with a reference at both ends, the displacements (M, 2, 2) a unit heading offset
    and a unit scale error would add there, the windows' unnormalised label weights (M,) (None
    for a reference: all alike) and the squared window duration."""
    dt = inp.dt_s
    use = inp.usable
    rot = np.stack([np.stack([inp.cos, -inp.sin], 1), np.stack([inp.sin, inp.cos], 1)], 1)

    def to_ne(body: FloatArray) -> FloatArray:
        ne = np.einsum("nij,nj->ni", rot, body) * dt[:, None]
        return np.where(use[:, None], ne, 0.0)

    v = inp.phi[:, :2]
    d = inp.base_m + to_ne(c)
    dirs = [to_ne(np.stack([v[:, 1], -v[:, 0]], 1)), to_ne(v)]
    cum = lambda a: np.vstack([np.zeros((1, 2)), np.cumsum(a, axis=0)])  # noqa: E731
    p, ph, ps = cum(d), cum(dirs[0]), cum(dirs[1])
    ok = np.all(np.isfinite(inp.truth), axis=1)
    step = float(np.median(dt)) if len(dt) else 0.05
    out = []
    for w in windows_s:
        k = max(1, round(w / step))
        if k > len(dt):
            continue
        a = np.arange(0, len(dt) + 1 - k)
        b = a + k
        good = ok[a] & ok[b]
        lw = None if inp.truth_var is None else pair_weights(inp.truth_var, a, b)
        if lw is not None:
            good &= np.isfinite(lw)
        if not good.any():
            continue
        a, b = a[good], b[good]
        err = (p[b] - p[a]) - (inp.truth[b] - inp.truth[a])
        eff = np.stack([ph[b] - ph[a], ps[b] - ps[a]], axis=2)
        out.append((err, eff, None if lw is None else lw[good], (k * step) ** 2))
    return out


def drift_loss(
    correction: Callable[[FloatArray], FloatArray],
    inputs: Sequence[ResidualInputs],
    windows_s: Sequence[float] = DRIFT_WINDOWS_S,
    *,
    per_dive_effect: bool = False,
) -> float:
    """The drift objective on ``inputs`` for a correction function (feature rows -> (N, 2) m/s).

    Mean over trajectories and window lengths W of the mean over every window of W seconds
    (both ends with a reference) of ``|integrated displacement error|^2 / W^2``, in m^2/s^2:
    the loss the torch models train on (:func:`models.train_torch.train_residual`), here in
    numpy for model selection; with labels from the smoother every window is weighted as
    there (:func:`models.trajectory.pair_weights` of its ends, mean 1 over the set). With
    ``per_dive_effect`` each trajectory first gets the heading
    offset and DVL scale error that fit it best (least squares over its windows): what is left
    is the drift a correction could have removed without knowing that dive's own biases.
    """
    terms: list[float] = []
    every = [_window_terms(inp, correction(inp.phi), windows_s) for inp in inputs]
    # Label weights scaled to a mean of 1 over every window of the set, as the torch loss does
    # (a dive the smoother is less sure of counts less as a whole, not only within itself).
    scale = weight_scale([lw for parts in every for _, _, lw, _ in parts]) or 1.0
    for parts in every:
        if not parts:
            continue
        parts = [(e, f, None if lw is None else lw / scale, sc) for e, f, lw, sc in parts]
        if per_dive_effect:
            gram = np.zeros((2, 2))
            rhs = np.zeros(2)
            for err, eff, lw, scale in parts:
                wgt = 1.0 / (scale * err.shape[0])
                if lw is None:
                    gram += wgt * np.einsum("mie,mif->ef", eff, eff)
                    rhs += wgt * np.einsum("mie,mi->e", eff, err)
                else:
                    gram += wgt * np.einsum("m,mie,mif->ef", lw, eff, eff)
                    rhs += wgt * np.einsum("m,mie,mi->e", lw, eff, err)
            b = np.linalg.lstsq(gram, -rhs, rcond=None)[0]
            parts = [(err + eff @ b, eff, lw, sc) for err, eff, lw, sc in parts]
        per = [
            float(np.mean(np.sum(err**2, axis=1) * (1.0 if lw is None else lw))) / scale
            for err, _, lw, scale in parts
        ]
        terms.append(float(np.mean(per)))
    if not terms:
        raise EstimatorError("drift_loss: no window with a reference at both ends")
    return float(np.mean(terms))


def effect_of(inner: Any) -> tuple[float, float]:
    """The shared dive effect (heading offset rad, DVL scale error) a residual BSsMSLNN
    learnt (zero for a model trained without random effects)."""
    mean = getattr(inner, "settings", {}).get("effect_mean") or [0.0, 0.0]
    return float(mean[0]), float(mean[1])


def train_residual_bsmslnn(
    train: Sequence[ResidualInputs],
    val: Sequence[ResidualInputs],
    feature_names: tuple[str, ...],
    *,
    window_s: float = TARGET_WINDOW_S,
    random_effects: bool = True,
    settings: TrainingSettings | None = None,
    progress: bool = False,
    **overrides: Any,
) -> BsmslnnModel:
    """The BSsMSLNN correction network of a residual model (``docs/bsmslnn.md``, "residual form").

    Targets: the window-averaged body-frame residual velocities of ``train``; unlabelled rows:
    the rows without one. The experts' output layers start at zero and the targets are not
    centred (``settings``' ``zero_start`` and ``center_targets`` are set so), so the model starts
    as dead reckoning; after every VB iteration the model is scored by :func:`drift_loss` on
    ``val`` and the best iteration is kept (dead reckoning itself when none beats it; patience
    ``select_patience``). With ``random_effects`` every training dive gets its own heading bias
    and DVL scale error (:func:`effect_directions`): they differ from dive to dive, so no model
    can predict them from the inputs, and without them the experts learn each training dive's
    bias as if it were a function of its headings and manoeuvres. ``settings`` and keyword
    overrides of its fields are :func:`models.bsmslnn.fit.train_bsmslnn`'s.
    """
    from models.bsmslnn import train_bsmslnn

    base = (settings if settings is not None else TrainingSettings()).with_overrides(overrides)
    fit_settings = replace(base, zero_start=True, center_targets=False)
    xs, ys, unl, us, ws = _labelled(train, window_s)
    if not xs:
        raise EstimatorError(
            "residual BSsMSLNN: no labelled row (the reference is missing; sessions without "
            "one train with --labels smoother)"
        )
    if not val:
        raise EstimatorError("residual BSsMSLNN: model selection needs held-out trajectories")

    # The shared effect comes from every training dive (empirical Bayes); the experts are
    # judged on what they add within a dive, each validation dive's own biases removed.
    def score(model: BsmslnnModel, mean: FloatArray) -> float:
        del mean
        return drift_loss(
            lambda phi: model.kernel_predict(phi).increment_m, val, per_dive_effect=True
        )

    return train_bsmslnn(
        xs,
        ys,
        feature_names,
        unlabelled_x=unl or None,
        label_weights=ws,
        effects=us if random_effects else None,
        select=score,
        progress=progress,
        settings=fit_settings,
    )
