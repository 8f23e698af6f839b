"""DVL dead reckoning as a :class:`~models.base.PropagationModel` (kind ``"dead_reckoning"``).

The classical propagation the learned models must beat: the DVL's bottom-track velocity, in
the body frame (forward-right-down: ``dvl_vx_mps`` forward, ``dvl_vy_mps`` starboard,
``dvl_vz_mps`` down), rotated into north/east by the INS attitude and multiplied by the step
duration::

    heading only (default):   d_north = (vx cos(psi) - vy sin(psi)) dt
                              d_east  = (vx sin(psi) + vy cos(psi)) dt
    full rotation:            [d_north, d_east] = first two rows of R_z(psi) R_y(theta) R_x(phi) v dt

with ``psi`` the heading (clockwise from north), ``theta`` pitch and ``phi`` roll (ZYX Euler
angles, the INS convention of :class:`drivers.frames.InsFrame`). The heading-only form treats
the DVL velocity as horizontal; the full rotation also uses ``dvl_vz_mps`` and is worth it when
the vehicle pitches or rolls by more than a few degrees.

``dt`` is each row's own step duration (``dt_s``, given with the rows): dead reckoning
integrates any rate, so it has no training rate (``rate_hz`` None).

Invalid input rows (a NaN in a velocity or attitude column the rotation needs) are not turned
into a silent zero. The DVL hold of the service and the training table is
:mod:`models.rows`' (one rule): a row whose DVL is too old arrives here as NaN, and by default
(``hold_s`` 0) such a row is a lost step. A positive ``hold_s`` holds the last valid body
velocity (and, separately, the last valid attitude) for at most that long, and the reported
per-axis increment variance grows with the age ``a`` of the oldest held value::

    var = dt tau_v (sigma_v^2 + (accel_sigma * a)^2)    (m^2, same on north and east)

``sigma_v`` is the DVL velocity noise, ``accel_sigma`` how fast the true velocity may drift
away from the held one, and ``tau_v`` (``velocity_error_tau_s``) the correlation time of the
velocity error: the variance grows linearly with each step's duration, so what accumulates
over a second is the same at every INS rate (a ``dt^2`` per step would shrink it tenfold
between 20 and 200 Hz and silently reweight the fixes). The default 0.05 s equals the former
``dt^2`` form at 20 Hz. Past ``hold_s`` (and before the first valid row) the model does not
know: the increment is NaN and its variance +inf. The fusion estimator treats such a step as "no
propagation" and flags it (see :mod:`companion.fusion.fusion_estimator`).

The model has no trained weights; its file stores only the settings and feature names.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError
from models.base import BASE_FEATURES, FloatArray, Prediction, write_model_file
from models.rates import check_dt, check_rate, check_step_dt

KIND = "dead_reckoning"
#: Layout of this kind's meta inside the model file; bump on incompatible change.
LAYOUT_VERSION = 1
#: Settings of older files that no longer exist (the step now comes with every row).
_RETIRED_SETTINGS = ("dt_s",)

IntArray = npt.NDArray[np.int64]
#: Tolerance on the hold limit, so that N steps of dt summed in floating point still count as N*dt.
_HOLD_EPS_S = 1e-9


@dataclass(frozen=True)
class DeadReckoningSettings:
    """Settings of the dead-reckoning model (units in the names)."""

    full_rotation: bool = False
    hold_s: float = 0.0
    velocity_sigma_mps: float = 0.02
    hold_accel_sigma_mps2: float = 0.2
    velocity_error_tau_s: float = 0.05

    def __post_init__(self) -> None:
        if not self.hold_s >= 0:
            raise EstimatorError(f"dead reckoning hold_s must be >= 0, got {self.hold_s}")
        if not (self.velocity_sigma_mps >= 0 and self.hold_accel_sigma_mps2 >= 0):
            raise EstimatorError("dead reckoning noise sigmas must be >= 0")
        if not (math.isfinite(self.velocity_error_tau_s) and self.velocity_error_tau_s > 0):
            raise EstimatorError(
                f"dead reckoning velocity_error_tau_s must be > 0, got {self.velocity_error_tau_s}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DeadReckoningSettings:
        """Settings from a model file's table; the retired ``dt_s`` of older files is dropped
        (the step comes with every row now). EstimatorError naming an unknown key."""
        known = set(cls.__dataclass_fields__)
        given = {k: v for k, v in data.items() if k not in _RETIRED_SETTINGS}
        unknown = sorted(set(given) - known)
        if unknown:
            raise EstimatorError(f"dead reckoning settings: unknown keys {unknown}")
        try:
            return cls(**given)
        except TypeError as e:
            raise EstimatorError(f"dead reckoning settings: {e}") from e


@dataclass(frozen=True)
class HeldInputs:
    """The inputs dead reckoning actually uses, after the hold rule (N rows).

    ``velocity_body_mps`` (N, 3) and the attitude angles are the held values; ``age_s`` is the
    age of the oldest held value (0 on a fully valid row, +inf before any valid row);
    ``usable`` is False where nothing valid is held (NaN increment).
    """

    heading_rad: FloatArray
    pitch_rad: FloatArray
    roll_rad: FloatArray
    velocity_body_mps: FloatArray
    dt_s: FloatArray
    age_s: FloatArray
    usable: npt.NDArray[np.bool_]


def rotate_body_to_ne(
    heading_rad: FloatArray,
    pitch_rad: FloatArray,
    roll_rad: FloatArray,
    velocity_body_mps: FloatArray,
    full_rotation: bool,
) -> FloatArray:
    """North/east components (..., 2) of body-frame (FRD) velocities (..., 3), in m/s."""
    vx = velocity_body_mps[..., 0]
    vy = velocity_body_mps[..., 1]
    cpsi, spsi = np.cos(heading_rad), np.sin(heading_rad)
    if not full_rotation:
        return np.stack([vx * cpsi - vy * spsi, vx * spsi + vy * cpsi], axis=-1)
    vz = velocity_body_mps[..., 2]
    cth, sth = np.cos(pitch_rad), np.sin(pitch_rad)
    cph, sph = np.cos(roll_rad), np.sin(roll_rad)
    north = (
        cpsi * cth * vx
        + (cpsi * sth * sph - spsi * cph) * vy
        + (cpsi * sth * cph + spsi * sph) * vz
    )
    east = (
        spsi * cth * vx
        + (spsi * sth * sph + cpsi * cph) * vy
        + (spsi * sth * cph - cpsi * sph) * vz
    )
    return np.stack([north, east], axis=-1)


def _last_valid_index(ok: npt.NDArray[np.bool_]) -> IntArray:
    """Index of the last True at or before each row (-1 before the first True)."""
    idx = np.where(ok, np.arange(ok.shape[0]), -1)
    return np.maximum.accumulate(idx) if idx.size else idx.astype(np.int64)


class DeadReckoning:
    """DVL velocity x attitude rotation x dt; implements :class:`~models.base.PropagationModel`."""

    kind = KIND
    window = 1
    rate_hz: float | None = None

    def __init__(
        self,
        feature_names: Sequence[str] = BASE_FEATURES,
        settings: DeadReckoningSettings | None = None,
    ) -> None:
        """Locate the needed columns by name; raise EstimatorError if one is missing."""
        self.feature_names: tuple[str, ...] = tuple(feature_names)
        self.settings = settings if settings is not None else DeadReckoningSettings()
        full = self.settings.full_rotation
        self._vel_names = (
            ("dvl_vx_mps", "dvl_vy_mps", "dvl_vz_mps") if full else ("dvl_vx_mps", "dvl_vy_mps")
        )
        self._att_names = ("heading_rad", "pitch_rad", "roll_rad") if full else ("heading_rad",)
        index = {name: i for i, name in enumerate(self.feature_names)}
        missing = [n for n in (*self._vel_names, *self._att_names) if n not in index]
        if missing:
            raise EstimatorError(f"dead reckoning needs input columns {missing}")
        self._vel_idx = [index[n] for n in self._vel_names]
        self._att_idx = [index[n] for n in self._att_names]

    def check_rate(self, rate_hz: float) -> None:
        """Any rate is served (dead reckoning integrates each step); EstimatorError only for a
        rate that is not a positive number."""
        check_rate(KIND, None, False, rate_hz)

    # -- batch -------------------------------------------------------------------------------
    def held_inputs(self, x: FloatArray, dt_s: FloatArray) -> HeldInputs:
        """Apply the hold rule to the rows ``x`` (N, d) of one trajectory with step durations
        ``dt_s`` (N,).

        Raises EstimatorError on a wrong shape or a duration that is not finite and > 0.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(self.feature_names):
            raise EstimatorError(
                f"dead reckoning expects (N, {len(self.feature_names)}) rows, got {x.shape}"
            )
        n = x.shape[0]
        dt = check_dt(dt_s, n)
        t = np.cumsum(dt)
        vel_ok = np.all(np.isfinite(x[:, self._vel_idx]), axis=1)
        att_ok = np.all(np.isfinite(x[:, self._att_idx]), axis=1)
        last_v = _last_valid_index(vel_ok)
        last_a = _last_valid_index(att_ok)
        have = (last_v >= 0) & (last_a >= 0)
        lv = np.maximum(last_v, 0)
        la = np.maximum(last_a, 0)
        age = np.where(have, np.maximum(t - t[lv], t - t[la]), np.inf)
        vel = np.zeros((n, 3))
        vel[:, : len(self._vel_idx)] = x[lv][:, self._vel_idx]
        att = np.zeros((n, 3))
        att[:, : len(self._att_idx)] = x[la][:, self._att_idx]
        usable = have & (age <= self.settings.hold_s + _HOLD_EPS_S)
        return HeldInputs(att[:, 0], att[:, 1], att[:, 2], vel, dt, age, usable)

    def _increments(self, held: HeldInputs) -> tuple[FloatArray, FloatArray]:
        s = self.settings
        v_ne = rotate_body_to_ne(
            held.heading_rad, held.pitch_rad, held.roll_rad, held.velocity_body_mps, s.full_rotation
        )
        inc = v_ne * held.dt_s[:, None]
        with np.errstate(invalid="ignore"):
            var1 = (held.dt_s * s.velocity_error_tau_s) * (
                s.velocity_sigma_mps**2 + (s.hold_accel_sigma_mps2 * held.age_s) ** 2
            )
        inc[~held.usable] = np.nan
        var1 = np.where(held.usable, var1, np.inf)
        return inc, np.repeat(var1[:, None], 2, axis=1)

    def predict(self, x: FloatArray, dt_s: FloatArray) -> Prediction:
        """Increments [d_north_m, d_east_m] (N, 2) and per-axis variances (N, 2) in m^2, row
        ``i`` over ``dt_s[i]`` seconds.

        NaN increment / +inf variance where no valid input is held (see the module docstring).
        """
        inc, var = self._increments(self.held_inputs(x, dt_s))
        return Prediction(inc, var)

    # -- online ------------------------------------------------------------------------------
    def stepper(self) -> DeadReckoningStepper:
        """A fresh online stepper whose outputs equal :meth:`predict` row by row."""
        return DeadReckoningStepper(self)

    # -- file --------------------------------------------------------------------------------
    def to_meta(self) -> dict[str, Any]:
        """JSON-serialisable meta for the model file."""
        return {
            "layout_version": LAYOUT_VERSION,
            "feature_names": list(self.feature_names),
            "settings": asdict(self.settings),
        }

    def save(self, path: str | Path) -> None:
        """Write the model file (settings only; there are no weights)."""
        write_model_file(path, KIND, self.to_meta(), {})


class DeadReckoningStepper:
    """One row at a time; keeps the held velocity/attitude and the running time.

    The service calls it once per INS tick, so it works on Python floats: the same operations
    in the same order as :meth:`DeadReckoning.predict` (``rotate_body_to_ne`` and
    ``_increments``), hence the same numbers, without the ~20 numpy calls on 1-row arrays that
    made it the largest stage of a tick (``bench/profile_tick.py``)."""

    def __init__(self, model: DeadReckoning) -> None:
        self._model = model
        self._t_s = 0.0
        self._vel = [0.0, 0.0, 0.0]
        self._att = [0.0, 0.0, 0.0]
        self._t_vel_s: float | None = None
        self._t_att_s: float | None = None
        self._width = len(model.feature_names)
        self._vel_idx = tuple(model._vel_idx)
        self._att_idx = tuple(model._att_idx)

    def step(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Push one row ``x`` (d,) ending a step of ``dt_s`` seconds; return the increment (2,)
        in m and its variance (2,) in m^2.

        Raises EstimatorError on a wrong row width or a ``dt_s`` that is not finite and > 0.
        """
        m = self._model
        row = np.asarray(x, dtype=np.float64)
        if row.shape != (self._width,):
            raise EstimatorError(f"dead reckoning expects a ({self._width},) row, got {row.shape}")
        dt = check_step_dt(dt_s)
        self._t_s += dt
        values = row.tolist()
        vel = [values[i] for i in self._vel_idx]
        if all(map(math.isfinite, vel)):
            self._vel[: len(vel)] = vel
            self._t_vel_s = self._t_s
        att = [values[i] for i in self._att_idx]
        if all(map(math.isfinite, att)):
            self._att[: len(att)] = att
            self._t_att_s = self._t_s
        if self._t_vel_s is None or self._t_att_s is None:
            age = math.inf
        else:
            age = max(self._t_s - self._t_vel_s, self._t_s - self._t_att_s)
        s = m.settings
        if not age <= s.hold_s + _HOLD_EPS_S:
            return np.array([math.nan, math.nan]), np.array([math.inf, math.inf])
        vx, vy, vz = self._vel
        psi, theta, phi = self._att
        cpsi, spsi = math.cos(psi), math.sin(psi)
        if not s.full_rotation:
            north = vx * cpsi - vy * spsi
            east = vx * spsi + vy * cpsi
        else:
            cth, sth = math.cos(theta), math.sin(theta)
            cph, sph = math.cos(phi), math.sin(phi)
            north = (
                cpsi * cth * vx
                + (cpsi * sth * sph - spsi * cph) * vy
                + (cpsi * sth * cph + spsi * sph) * vz
            )
            east = (
                spsi * cth * vx
                + (spsi * sth * sph + cpsi * cph) * vy
                + (spsi * sth * cph - cpsi * sph) * vz
            )
        grow = s.hold_accel_sigma_mps2 * age
        var1 = (dt * s.velocity_error_tau_s) * (s.velocity_sigma_mps**2 + grow * grow)
        return np.array([north * dt, east * dt]), np.array([var1, var1])


def load_parts(meta: Mapping[str, Any], arrays: Mapping[str, FloatArray]) -> DeadReckoning:
    """Rebuild a DeadReckoning from a model file's parts (see :mod:`models.registry`).

    Raises EstimatorError if the meta is missing, malformed or of a newer layout.
    """
    del arrays  # no weights
    layout = meta.get("layout_version")
    if not isinstance(layout, int) or layout > LAYOUT_VERSION:
        raise EstimatorError(
            f"dead reckoning layout version {layout!r} is not supported (<= {LAYOUT_VERSION})"
        )
    names = meta.get("feature_names")
    settings = meta.get("settings")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise EstimatorError("dead reckoning model file meta lacks feature_names")
    if not isinstance(settings, dict):
        raise EstimatorError("dead reckoning model file meta lacks settings")
    return DeadReckoning(names, DeadReckoningSettings.from_dict(settings))
