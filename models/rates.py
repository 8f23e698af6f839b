"""Sensor rates as data: what a model was trained at, and how it serves another rate.

A learned model's kernel maps one input row (or a window of rows) to the position increment of
*one step at the rate it was trained at* (``rate_hz``, written in its model file). Real INS
units stream at 10-400 Hz, so every model takes the actual step duration ``dt_s`` of each row
and serves other rates in one of two honest ways, never by a silent scaling:

* **memoryless kernels** (DNN, BSsMSLNN, the residual form's per-row corrections): the kernel's
  output is the mean velocity over a training step times its duration ``T = 1 / rate_hz``,
  and the inputs (attitude, rates, specific force, DVL velocity) do not depend on the rate, so
  the increment of a step of ``dt_s`` is ``f(x) dt_s / T`` (its variance ``v dt_s / T``: errors
  accumulate per unit of time, as a random walk). Any rate is served.
* **kernels with memory** (the LSTM's window of L rows, the stateful LSTM of the residual form):
  what the kernel has learnt depends on the time between its rows, so its inputs are resampled
  onto its own training grid (:class:`GridClock`: a grid instant every ``T`` seconds, fed the
  latest row, zero-order hold). Between grid instants the last output is held; a step that
  spans several instants takes their mean. At the training rate every row feeds exactly one
  instant, so the results are the kernel's own. Upsampling more than 2x would show the kernel
  windows of repeated rows it never saw, so a rate below :data:`MIN_RATE_RATIO` x
  ``rate_hz`` is refused (:func:`check_rate`, EstimatorError), not scaled.

Rows with a NaN the model needs are *lost* steps (NaN increment, infinite variance): the one
hold rule of the DVL lives in :mod:`models.rows`, so no model holds a value a second time.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction

IntArray = npt.NDArray[np.int64]

#: Kernels with memory serve rates down to this fraction of their training rate...
MIN_RATE_RATIO = 0.5
#: ... less this share (a measured rate wanders by oscillator ppm and jitter: 10 Hz for a 20 Hz
#: model is half, even when it measures 9.998 Hz).
RATE_TOLERANCE = 0.02
#: A step longer than this many grid periods restarts the grid (a gap, not a rate).
GAP_PERIODS = 10.0
#: The training rate assumed for model files written before the rate was recorded (every
#: model of those releases was trained on the simulator's 20 Hz tables).
LEGACY_RATE_HZ = 20.0


def rate_of(dt_s: FloatArray) -> float:
    """The rate (Hz) of rows with step durations ``dt_s``: 1 / the median positive step.

    Raises EstimatorError when no step is positive and finite.
    """
    dt = np.asarray(dt_s, dtype=np.float64)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if dt.size == 0:
        raise EstimatorError("rate_of: no finite, positive step duration")
    return 1.0 / float(np.median(dt))


def check_dt(dt_s: FloatArray, n: int) -> FloatArray:
    """``dt_s`` as a float64 (n,) array of finite, positive durations; EstimatorError otherwise."""
    dt = np.asarray(dt_s, dtype=np.float64).reshape(-1)
    if dt.shape != (n,):
        raise EstimatorError(f"dt_s has shape {dt.shape}, the rows need ({n},)")
    if not np.all(np.isfinite(dt) & (dt > 0)):
        raise EstimatorError("dt_s must be finite and > 0 for every row")
    return dt


def check_step_dt(dt_s: float) -> float:
    """One step's duration as a float; EstimatorError unless finite and > 0."""
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0):
        raise EstimatorError(f"dt_s must be finite and > 0, got {dt_s!r}")
    return dt


def parse_rate(meta: Mapping[str, Any]) -> float:
    """The training rate of a model file's meta (``rate_hz``), :data:`LEGACY_RATE_HZ` when the
    file predates it. Raises EstimatorError on a value that is not a positive number."""
    value = meta.get("rate_hz", LEGACY_RATE_HZ)
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise EstimatorError(f"model file: rate_hz must be a positive number, got {value!r}")
    rate = float(value)
    if not (math.isfinite(rate) and rate > 0):
        raise EstimatorError(f"model file: rate_hz must be a positive number, got {value!r}")
    return rate


def check_rate(kind: str, trained_hz: float | None, has_memory: bool, rate_hz: float) -> None:
    """Raise EstimatorError if a model of ``kind`` trained at ``trained_hz`` (None: any rate)
    cannot serve rows at ``rate_hz`` (see the module docstring)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise EstimatorError(f"{kind}: the input rate must be a positive number, got {rate_hz!r}")
    if trained_hz is None or not has_memory:
        return
    lowest = MIN_RATE_RATIO * trained_hz
    if rate_hz < lowest * (1.0 - RATE_TOLERANCE):
        raise EstimatorError(
            f"{kind} model was trained at {trained_hz:.4g} Hz and keeps a memory of its rows; "
            f"inputs at {rate_hz:.4g} Hz are below the lowest rate it serves "
            f"({lowest:.4g} Hz): train it on sessions recorded at this rate"
        )


class GridClock:
    """The training-rate grid of a kernel with memory, advanced by each row's ``dt_s``.

    :meth:`advance` says how many grid instants the step that just ended covers: the first
    row always feeds one and starts the grid; after it, every instant ``g`` with
    ``t >= g - T/2`` is due (so the jitter of a sensor at the training rate never skips or
    doubles a row). A step longer than :data:`GAP_PERIODS` periods restarts the grid.
    """

    __slots__ = ("_next", "_period", "_t")

    def __init__(self, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise EstimatorError(f"GridClock: period must be > 0, got {period_s!r}")
        self._period = float(period_s)
        self._t = 0.0
        self._next: float | None = None

    def advance(self, dt_s: float) -> int:
        """Move on by ``dt_s`` (s); return how many grid instants are due."""
        t = self._t = self._t + dt_s
        p = self._period
        if self._next is None or dt_s > GAP_PERIODS * p:
            self._next = t + p
            return 1
        n = 0
        while t >= self._next - 0.5 * p:
            n += 1
            self._next += p
        return n


def grid_feeds(dt_s: FloatArray, period_s: float) -> IntArray:
    """Grid instants due at each row (:class:`GridClock` over every row), as an (N,) array."""
    clock = GridClock(period_s)
    return np.array([clock.advance(float(d)) for d in dt_s], dtype=np.int64)


class RowStepper(Protocol):
    """A kernel's own online form: one finite row in, its training-step output out."""

    def step(self, x: FloatArray) -> tuple[FloatArray, FloatArray | None]: ...


class TrainedRateModel:
    """Mixin of the learned kernels (DNN, LSTM, BSsMSLNN): ``predict(x, dt_s)`` and
    ``stepper()`` from the kernel's per-training-step ``kernel_predict`` / ``kernel_stepper``.

    The class sets ``kind``, ``window`` (1: memoryless; L > 1: a window; 0: stateful) and
    ``rate_hz`` (its training rate). :meth:`outputs` are the kernel's outputs at each row
    (resampled for kernels with memory); :meth:`predict` turns them into increments of
    ``dt_s`` (see the module docstring).
    """

    __slots__ = ()
    kind: str
    window: int
    rate_hz: float

    def kernel_predict(self, x: FloatArray) -> Prediction:  # pragma: no cover - protocol
        raise NotImplementedError

    def kernel_stepper(self) -> RowStepper:  # pragma: no cover - protocol
        raise NotImplementedError

    @property
    def has_memory(self) -> bool:
        """True for kernels that keep a window or a state (resampled to the training grid)."""
        return self.window != 1

    @property
    def period_s(self) -> float:
        """The training step ``T = 1 / rate_hz`` (s)."""
        return 1.0 / self.rate_hz

    def check_rate(self, rate_hz: float) -> None:
        """Raise EstimatorError if rows at ``rate_hz`` cannot be served (module docstring)."""
        check_rate(self.kind, self.rate_hz, self.has_memory, rate_hz)

    def outputs(self, x: FloatArray, dt_s: FloatArray) -> Prediction:
        """The kernel's training-step outputs (N, 2) at each row of ONE trajectory with step
        durations ``dt_s``; NaN (variance inf) on rows with a NaN input. Equal to
        :meth:`stepper`'s ``outputs`` row by row."""
        a = np.asarray(x, dtype=np.float64)
        if a.ndim != 2:
            raise EstimatorError(f"input must be (N, d), got shape {a.shape}")
        dt = check_dt(dt_s, a.shape[0])
        ok = np.all(np.isfinite(a), axis=1)
        n = a.shape[0]
        if self.has_memory and not np.all(grid_feeds(dt, self.period_s)[ok] == 1):
            return self._outputs_by_steps(a, dt)
        out = np.full((n, 2), np.nan)
        var: FloatArray | None = None
        if ok.any():
            p = self.kernel_predict(a[ok])
            out[ok] = p.increment_m
            if p.variance_m2 is not None:
                var = np.full((n, 2), np.inf)
                var[ok] = p.variance_m2
        return Prediction(out, var)

    def _outputs_by_steps(self, x: FloatArray, dt: FloatArray) -> Prediction:
        st = self.stepper()
        out = np.empty((x.shape[0], 2))
        var = np.full((x.shape[0], 2), np.inf)
        have_var = False
        for i in range(x.shape[0]):
            o, v = st.outputs(x[i], float(dt[i]))
            out[i] = o
            if v is not None:
                var[i] = v
                have_var = True
        return Prediction(out, var if have_var else None)

    def predict(self, x: FloatArray, dt_s: FloatArray) -> Prediction:
        """Increments (N, 2) in metres of the rows ``x`` (N, d) of ONE trajectory, each over
        its own ``dt_s`` (s); per-axis variances when the kernel gives them. NaN where a row
        has a NaN input. Raises EstimatorError on a bad shape or duration."""
        a = np.asarray(x, dtype=np.float64)
        dt = check_dt(dt_s, a.shape[0] if a.ndim == 2 else -1)
        p = self.outputs(a, dt)
        ratio = dt / self.period_s
        inc = p.increment_m * ratio[:, None]
        var = None if p.variance_m2 is None else p.variance_m2 * ratio[:, None]
        return Prediction(inc, var)

    def stepper(self) -> TrainedRateStepper:
        """A fresh online stepper whose outputs equal :meth:`predict` row by row."""
        return TrainedRateStepper(self)


class TrainedRateStepper:
    """Online form of :class:`TrainedRateModel`: ``step(x, dt_s)`` per row."""

    __slots__ = ("_clock", "_inner", "_last", "_last_var", "_model", "_ratio_of")

    def __init__(self, model: TrainedRateModel) -> None:
        self._model = model
        self._inner = model.kernel_stepper()
        self._clock = GridClock(model.period_s) if model.has_memory else None
        self._last: FloatArray | None = None
        self._last_var: FloatArray | None = None

    def outputs(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray | None]:
        """The kernel's training-step output (2,) for the row that ends a step of ``dt_s``
        (NaN on a row with a NaN input: it is not fed, the grid still advances)."""
        dt = check_step_dt(dt_s)
        row = np.asarray(x, dtype=np.float64)
        feeds = 1 if self._clock is None else self._clock.advance(dt)
        if not np.all(np.isfinite(row)):
            return np.full(2, np.nan), None
        if feeds == 0 and self._last is not None:
            return self._last, self._last_var
        outs = []
        vars_ = []
        for _ in range(max(1, feeds)):
            o, v = self._inner.step(row)
            outs.append(o)
            vars_.append(v)
        o = outs[0] if len(outs) == 1 else np.mean(outs, axis=0)
        given = [v for v in vars_ if v is not None]
        v = (
            None
            if len(given) < len(vars_)
            else given[0]
            if len(given) == 1
            else np.mean(given, axis=0)
        )
        if self._clock is not None:
            self._last, self._last_var = o, v
        return o, v

    def step(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray | None]:
        """Increment (2,) in metres over ``dt_s`` and its per-axis variance (or None)."""
        o, v = self.outputs(x, dt_s)
        ratio = float(dt_s) / self._model.period_s
        return o * ratio, None if v is None else v * ratio
