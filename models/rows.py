"""The one row builder: frames in arrival order -> model input rows, for training and service.

The training table (:mod:`companion.research.table`) and the live navigation core
(:mod:`companion.service.nav`) both feed the frames of a session to a :class:`RowBuilder` in
the order they were received, so the service runs exactly the rows a model was trained on
(a test replays a recorded session through the service path and compares them row by row).

The rules, all causal (nothing looks ahead, as online):

* one row per INS frame, at its time of validity ``t_s``; ``dt_s`` is the interval since the
  previous row's INS frame (an INS frame whose time does not advance makes no row: it is
  counted in :attr:`RowCounts.ins_not_advancing`);
* DVL velocity: the newest valid sample received so far, **carried forward with the INS**
  until the next one (an INS-aided hold): between samples the body velocity follows the
  measured specific force, gravity from the INS pitch and roll, and the body rates,
  ``dv/dt = f + g_b(pitch, roll) - b - omega x v``, where ``b`` (the accelerometer bias and
  the gravity a tilt error leaks) is learnt from how far the carried velocity was from each
  new sample, ``b += min(1 / tau_b, K / T_held) (v_carried - v_new)`` (:data:`AID_BIAS_TAU_S`
  0.2 s, :data:`AID_MAX_GAIN` ``K`` 0.5: a slow DVL's carries teach half of their drift rate
  each, a fast DVL's short carries, whose drift is mostly the DVL's own noise, at most
  ``1 / tau_b`` per second; what is learnt is mostly the gravity a tilt error leaks, which
  changes with the vehicle's accelerations within seconds). A DVL at the INS
  rate gives every row its own sample and is unchanged; a 1 Hz DVL in waves gets the motion
  between its samples that a plain hold loses (on a simulated 1 Hz dive the pooled error of
  the fusion estimator fell from 0.50 to 0.44 m). The **DVL hold**: a sample older than
  ``dvl_hold_s`` at the row's time is stale, and the row's DVL columns are NaN (a lost step: a
  DVL that lost bottom lock is honest, growing uncertainty, never a stale velocity integrated
  on). ``dvl_hold_s`` None follows the DVL's own measured rate: :data:`DVL_HOLD_INTERVALS`
  median intervals of the last :data:`DVL_RATE_WINDOW` valid samples, at least
  :data:`DVL_HOLD_FLOOR_S` (so a 1 Hz DVL is not stale between its samples);
* depth (depth-aware rows): the newest depth frame; NaN before the first;
* a DVL sample or depth frame whose time of validity is not newer than the one held is counted
  and ignored (a repeated or out-of-order sample must not move the hold backwards).
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.frames import DepthFrame, DvlFrame, Frame, InsFrame
from models.base import FloatArray, feature_names
from models.features import ins_features

#: The measured-rate rule of the DVL hold: this many median intervals, at least the floor.
DVL_HOLD_INTERVALS = 2.5
DVL_HOLD_FLOOR_S = 1.0
#: How many of the latest valid DVL intervals the measured rate is taken over.
DVL_RATE_WINDOW = 32
#: Time constant (s) of the aided hold's acceleration-bias estimate, and the largest share of
#: one carry's drift rate it takes in at a time.
AID_BIAS_TAU_S = 0.2
AID_MAX_GAIN = 0.5
#: The aided hold's bias estimate never exceeds this (m/s^2, per axis): a bias that large is a
#: fault (a wrong mounting, a saturated sensor), not one to carry.
AID_MAX_BIAS_MPS2 = 0.5
GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class Row:
    """One model input row.

    ``t_s``: the INS frame's time of validity (host clock, s), the end of the step; ``dt_s``:
    the step's duration (None for the first row, which has no previous INS frame); ``x``: the
    feature row (:func:`models.base.feature_names`); ``dvl_stale``: no valid DVL sample within
    the hold (the DVL columns are NaN); ``dvl_age_s``: age of the newest DVL sample at ``t_s``
    (inf before any).
    """

    t_s: float
    dt_s: float | None
    x: FloatArray
    dvl_stale: bool
    dvl_age_s: float


@dataclass
class RowCounts:
    """What the builder did, for the status and the table's statistics."""

    rows: int = 0
    stale_rows: int = 0
    ins_not_advancing: int = 0
    dvl_invalid: int = 0
    dvl_not_newer: int = 0
    depth_not_newer: int = 0


def dvl_valid(frame: DvlFrame) -> bool:
    """A DVL sample the hold may use: flagged valid, with a finite body velocity."""
    return frame.velocity_valid and all(math.isfinite(v) for v in frame.velocity_body_mps)


class RowBuilder:
    """Frames pushed in arrival order; :meth:`push` returns a :class:`Row` for each INS frame."""

    def __init__(self, *, depth_aware: bool = False, dvl_hold_s: float | None = None) -> None:
        if dvl_hold_s is not None and not (math.isfinite(dvl_hold_s) and dvl_hold_s > 0):
            raise ValueError(f"RowBuilder: dvl_hold_s must be > 0 or None, got {dvl_hold_s!r}")
        self.depth_aware = depth_aware
        self.feature_names = feature_names(depth_aware)
        self._hold = dvl_hold_s
        self._dvl: DvlFrame | None = None
        self._dvl_dt: deque[float] = deque(maxlen=DVL_RATE_WINDOW)
        # The aided hold: the carried body velocity, the bias estimate, how long carried.
        self._aid_v: FloatArray | None = None
        self._aid_b = np.zeros(3)
        self._aid_held_s = 0.0
        self._new_sample = False
        self._depth: DepthFrame | None = None
        self._ins_t: float | None = None
        self.counts = RowCounts()

    @property
    def dvl(self) -> DvlFrame | None:
        """The DVL sample held (the newest valid one), or None before any."""
        return self._dvl

    @property
    def depth(self) -> DepthFrame | None:
        """The newest depth frame, or None before any."""
        return self._depth

    @property
    def last_ins_t_s(self) -> float | None:
        """Time of validity of the last INS frame that made a row."""
        return self._ins_t

    @property
    def dvl_hold_s(self) -> float:
        """How long a DVL sample is held: the configured value, else the measured-rate rule."""
        if self._hold is not None:
            return self._hold
        if len(self._dvl_dt) < 3:
            return DVL_HOLD_FLOOR_S
        return max(DVL_HOLD_FLOOR_S, DVL_HOLD_INTERVALS * statistics.median(self._dvl_dt))

    def push(self, frame: Frame) -> Row | None:
        """Take one frame; return the row an INS frame makes (None for any other frame and
        for an INS frame whose time does not advance)."""
        if isinstance(frame, InsFrame):
            return self._row(frame)
        if isinstance(frame, DvlFrame):
            self._take_dvl(frame)
        elif isinstance(frame, DepthFrame):
            if self._depth is not None and frame.t_valid_s <= self._depth.t_valid_s:
                self.counts.depth_not_newer += 1
            else:
                self._depth = frame
        return None

    def _take_dvl(self, frame: DvlFrame) -> None:
        if not dvl_valid(frame):
            self.counts.dvl_invalid += 1
            return
        held = self._dvl
        if held is not None:
            if frame.t_valid_s <= held.t_valid_s:
                self.counts.dvl_not_newer += 1
                return
            self._dvl_dt.append(frame.t_valid_s - held.t_valid_s)
        v = np.array(frame.velocity_body_mps, dtype=np.float64)
        if self._aid_v is not None and self._aid_held_s > 0:  # how far the carry drifted
            gain = min(1.0 / AID_BIAS_TAU_S, AID_MAX_GAIN / self._aid_held_s)
            self._aid_b = np.clip(
                self._aid_b + gain * (self._aid_v - v),
                -AID_MAX_BIAS_MPS2,
                AID_MAX_BIAS_MPS2,
            )
        self._aid_v = v
        self._aid_held_s = 0.0
        self._new_sample = True
        self._dvl = frame

    def _row(self, f: InsFrame) -> Row | None:
        prev = self._ins_t
        if prev is not None and not f.t_valid_s > prev:
            self.counts.ins_not_advancing += 1
            return None
        self._ins_t = f.t_valid_s
        dvl = self._dvl
        age = math.inf if dvl is None else f.t_valid_s - dvl.t_valid_s
        fresh = dvl is not None and age <= self.dvl_hold_s
        v: tuple[float, ...] = (math.nan,) * 3
        if not fresh:
            self._aid_v = None  # nothing carried across a stale stretch (nor learnt from it)
        elif self._aid_v is not None:
            if not self._new_sample and prev is not None:
                self._carry(f, f.t_valid_s - prev)
            self._new_sample = False
            v = tuple(float(c) for c in self._aid_v)
        cols = [*ins_features(f), *v]
        if self.depth_aware:
            cols.append(self._depth.depth_m if self._depth is not None else math.nan)
        self.counts.rows += 1
        if not fresh:
            self.counts.stale_rows += 1
        return Row(
            f.t_valid_s,
            None if prev is None else f.t_valid_s - prev,
            np.array(cols, dtype=np.float64),
            not fresh,
            age,
        )

    def _carry(self, f: InsFrame, dt_s: float) -> None:
        """Carry the held body velocity over ``dt_s`` with this INS frame's measurements."""
        assert self._aid_v is not None
        th, ph = f.pitch_rad, f.roll_rad
        g = GRAVITY_MPS2
        gravity = np.array(
            [-g * math.sin(th), g * math.cos(th) * math.sin(ph), g * math.cos(th) * math.cos(ph)]
        )
        a = np.asarray(f.specific_force_body_mps2, dtype=np.float64) + gravity - self._aid_b
        w = np.asarray(f.angular_rate_body_radps, dtype=np.float64)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
            return  # an INS frame without usable inertial data: plain hold for this step
        self._aid_v = self._aid_v + (a - np.cross(w, self._aid_v)) * dt_s
        self._aid_held_s += dt_s
