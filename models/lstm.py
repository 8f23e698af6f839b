"""The paper's LSTM propagation model (Table 1): numpy inference, no torch.

(``window = STATEFUL`` (0) is the stateful form the residual models use: the same cell run once
over all rows of a trajectory, ``h`` and ``c`` carried from row to row, output at every row.)

Input: the window of the last ``L`` (default 10) rows ``x_h`` ending at the current step, on the
grid of the rate the model was trained at (``rate_hz``; rows at another rate are resampled onto
it, :mod:`models.rates`); at a trajectory's start the missing predecessors repeat row 0. Network: one LSTM layer with
``H`` (64) units run over the window from a zero state, then a linear layer from the last
hidden state to the standardised increment. Per window step t, with torch's gate order
(i, f, g, o) and both of its bias vectors::

    z_t = (x_t - x_mean) / x_std
    a_t = W_ih z_t + b_ih + W_hh h_{t-1} + b_hh          (4H,)  = [a_i, a_f, a_g, a_o]
    i, f, o = sigmoid(a_i), sigmoid(a_f), sigmoid(a_o);  g = tanh(a_g)
    c_t = f * c_{t-1} + i * g;   h_t = o * tanh(c_t)      h_0 = c_0 = 0
    dp  = (W_fc h_L + b_fc) * y_std + y_mean              metres per training step

Targets are standardised in training exactly as for :mod:`models.dnn` (``y_mean``/``y_std``
in the file, undone at prediction). The file keeps torch's layout and gate order. Internally
the gate rows are reordered to (i, f, o, g) and scaled by -1 (i, f, o) and -2 (g), both exact
in floating point, so that one logistic pass ``1 / (1 + exp(a'))`` over all 4H pre-activations
gives sigmoid(a_i), sigmoid(a_f), sigmoid(a_o) and sigmoid(2 a_g), with
``tanh(a_g) = 2 sigmoid(2 a_g) - 1``. The reason is speed: ``np.tanh`` on float64 is several
times slower than ``np.exp`` in common numpy builds. Arguments of ``exp`` are clipped at
:data:`_EXP_MAX` (no overflow warning; the logistic is already 0 there). This module never
imports torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, Standardizer, write_model_file
from models.dnn import (
    AnyTrainingHistory,
    check_layout,
    check_row,
    check_rows,
    check_scalers,
    history_from_meta,
    need,
    parse_feature_names,
    scalers_from_arrays,
    scalers_to_arrays,
)
from models.rates import LEGACY_RATE_HZ, TrainedRateModel, parse_rate

KIND = "lstm"
#: Layout of this kind's arrays and meta inside the model file; bump on incompatible change.
LAYOUT_VERSION = 1
#: Window length and hidden units of the paper's LSTM (Table 1).
PAPER_WINDOW = 10
#: ``window`` of the stateful form (the residual models' LSTM): one recurrence over the whole
#: trajectory, its state carried from row to row, instead of a fresh window per row.
STATEFUL = 0
PAPER_HIDDEN_UNITS = 64
#: Rows per chunk in batch prediction (bounds the temporary (chunk, 4H) arrays).
_CHUNK_ROWS = 4096
#: Largest argument passed to exp (exp(700) ~ 1e304 is finite; 1 / (1 + it) is ~0).
_EXP_MAX = 700.0


def _logistic_inplace(a: FloatArray) -> None:
    """``a <- 1 / (1 + exp(a))``, i.e. sigmoid(-a), without overflow."""
    np.minimum(a, _EXP_MAX, out=a)
    np.exp(a, out=a)
    np.add(a, 1.0, out=a)
    np.reciprocal(a, out=a)


def window_indices(n_rows: int, window: int) -> np.ndarray:
    """Row indices (n_rows, window) of the window ending at each row, padded with row 0.

    Row t's window is rows ``t - window + 1 .. t`` with negative indices clipped to 0, i.e.
    the first rows of a trajectory repeat row 0 (as :class:`models.base.PropagationModel`
    specifies). Training uses the same function, so windows never cross trajectories.
    """
    if window < 1:
        raise EstimatorError(f"window must be >= 1, got {window}")
    offsets = np.arange(window) - (window - 1)
    return np.maximum(np.arange(n_rows)[:, None] + offsets[None, :], 0)


class LstmModel(TrainedRateModel):
    """One-layer LSTM over a window of rows plus a linear head; implements PropagationModel.

    Arrays are in torch's layout: ``w_ih`` (4H, d), ``w_hh`` (4H, H), ``b_ih``/``b_hh`` (4H,),
    ``w_fc`` (2, H), ``b_fc`` (2,). Raises EstimatorError at construction on inconsistent
    shapes, and at prediction on a wrong input width or non-finite input.
    """

    __slots__ = (
        "_b",
        "_w_fc_t",
        "_w_hh_t",
        "_w_ih_t",
        "b_fc",
        "b_hh",
        "b_ih",
        "feature_names",
        "hidden_units",
        "history",
        "kind",
        "rate_hz",
        "w_fc",
        "w_hh",
        "w_ih",
        "window",
        "x_scaler",
        "y_scaler",
    )

    def __init__(
        self,
        feature_names: Sequence[str],
        x_scaler: Standardizer,
        y_scaler: Standardizer,
        w_ih: FloatArray,
        w_hh: FloatArray,
        b_ih: FloatArray,
        b_hh: FloatArray,
        w_fc: FloatArray,
        b_fc: FloatArray,
        window: int = PAPER_WINDOW,
        history: AnyTrainingHistory | None = None,
        rate_hz: float = LEGACY_RATE_HZ,
    ) -> None:
        self.kind = KIND
        self.rate_hz = parse_rate({"rate_hz": rate_hz})
        self.feature_names = tuple(feature_names)
        d = len(self.feature_names)
        check_scalers(x_scaler, y_scaler, d)
        if not isinstance(window, int) or window < 0:
            raise EstimatorError(f"window must be an integer >= 0 (0: stateful), got {window!r}")
        w_hh = np.asarray(w_hh, dtype=np.float64)
        if w_hh.ndim != 2 or w_hh.shape[0] != 4 * w_hh.shape[1] or w_hh.shape[1] < 1:
            raise EstimatorError(f"w_hh must be (4H, H), got {w_hh.shape}")
        h = int(w_hh.shape[1])
        arrays = {"w_ih": w_ih, "w_hh": w_hh, "b_ih": b_ih, "b_hh": b_hh}
        arrays |= {"w_fc": w_fc, "b_fc": b_fc}
        shapes = {
            "w_ih": (4 * h, d),
            "w_hh": (4 * h, h),
            "b_ih": (4 * h,),
            "b_hh": (4 * h,),
            "w_fc": (2, h),
            "b_fc": (2,),
        }
        checked = {name: need(arrays, name, shape) for name, shape in shapes.items()}
        self.w_ih, self.w_hh = checked["w_ih"], checked["w_hh"]
        self.b_ih, self.b_hh = checked["b_ih"], checked["b_hh"]
        self.w_fc, self.b_fc = checked["w_fc"], checked["b_fc"]
        self.x_scaler, self.y_scaler = x_scaler, y_scaler
        self.window = window
        self.hidden_units = h
        self.history = history
        # Internal gate order (i, f, o, g), rows scaled by -1 / -2 (see module docstring).
        order = np.concatenate(
            [np.arange(0, 2 * h), np.arange(3 * h, 4 * h), np.arange(2 * h, 3 * h)]
        )
        scale = np.concatenate([np.full(3 * h, -1.0), np.full(h, -2.0)])[:, None]
        self._w_ih_t = np.ascontiguousarray((self.w_ih[order] * scale).T)  # (d, 4H)
        self._w_hh_t = np.ascontiguousarray((self.w_hh[order] * scale).T)  # (H, 4H)
        self._b = np.ascontiguousarray((self.b_ih[order] + self.b_hh[order]) * scale[:, 0])
        self._w_fc_t = np.ascontiguousarray(self.w_fc.T)  # (H, 2)

    def kernel_predict(self, x: FloatArray) -> Prediction:
        """Training-step increments (N, 2) in metres for consecutive finite rows ``x`` (N, d)
        of one trajectory on the training grid.

        Each row's window ends at that row and is padded with row 0 at the start; variance is
        None. Raises EstimatorError if ``x`` is not (N, d) or holds NaN/inf.
        """
        rows = check_rows(x, len(self.feature_names))
        proj = self.x_scaler.apply(rows) @ self._w_ih_t + self._b  # (N, 4H)
        if self.window == STATEFUL:
            out = self._run_sequence(proj)
            return Prediction(out * self.y_scaler.std + self.y_scaler.mean, None)
        idx = window_indices(rows.shape[0], self.window)
        out = np.empty((rows.shape[0], 2))
        for start in range(0, rows.shape[0], _CHUNK_ROWS):
            sl = slice(start, start + _CHUNK_ROWS)
            out[sl] = self._run_windows(proj, idx[sl])
        return Prediction(out * self.y_scaler.std + self.y_scaler.mean, None)

    def _run_sequence(self, proj: FloatArray) -> FloatArray:
        """Standardised outputs (N, 2) of the stateful form: one recurrence over every row."""
        hh = self.hidden_units
        n = proj.shape[0]
        hs = np.empty((n, hh))
        h = np.zeros(hh)
        c = np.zeros(hh)
        a = np.empty(4 * hh)
        for t in range(n):
            np.matmul(h, self._w_hh_t, out=a)
            a += proj[t]
            _logistic_inplace(a)
            g = a[3 * hh :]
            g *= 2.0
            g -= 1.0
            c *= a[hh : 2 * hh]
            c += a[:hh] * g
            h = a[2 * hh : 3 * hh] * np.tanh(c)
            hs[t] = h
        return np.asarray(hs @ self._w_fc_t + self.b_fc, dtype=np.float64)

    def _run_windows(self, proj: FloatArray, idx: np.ndarray) -> FloatArray:
        """Standardised outputs (n, 2) for the windows ``proj[idx]`` (n windows of projections)."""
        hh = self.hidden_units
        n = idx.shape[0]
        h = np.zeros((n, hh))
        c = np.zeros((n, hh))
        for k in range(self.window):
            a = proj[idx[:, k]]  # a gathered copy, safe to overwrite
            if k:  # h_0 = 0: no recurrent term at the first step
                a += h @ self._w_hh_t
            _logistic_inplace(a)  # i, f, o, sigmoid(2 a_g)
            g = a[:, 3 * hh :]
            g *= 2.0
            g -= 1.0
            c *= a[:, hh : 2 * hh]
            c += a[:, :hh] * g
            tanh_c = c * -2.0  # tanh(c) = 2 / (1 + exp(-2c)) - 1
            _logistic_inplace(tanh_c)
            tanh_c *= 2.0
            tanh_c -= 1.0
            h = a[:, 2 * hh : 3 * hh] * tanh_c
        return np.asarray(h @ self._w_fc_t + self.b_fc, dtype=np.float64)

    def kernel_stepper(self) -> LstmStepper:
        """The kernel's online form, with an empty window (its first row fills the padding)."""
        return LstmStepper(self)

    def parts(self) -> tuple[dict[str, Any], dict[str, FloatArray]]:
        """The model file's meta and arrays (scalers, torch-layout LSTM and head arrays, history in meta)."""
        arrays = scalers_to_arrays(self.x_scaler, self.y_scaler)
        arrays |= {"w_ih": self.w_ih, "w_hh": self.w_hh, "b_ih": self.b_ih, "b_hh": self.b_hh}
        arrays |= {"w_fc": self.w_fc, "b_fc": self.b_fc}
        meta: dict[str, Any] = {
            "layout": LAYOUT_VERSION,
            "feature_names": list(self.feature_names),
            "window": self.window,
            "rate_hz": self.rate_hz,
            "hidden_units": self.hidden_units,
            "gate_order": "ifgo",
            "target_standardised": True,
        }
        if self.history is not None:
            meta["training"] = self.history.to_meta()
        return meta, arrays

    def save(self, path: str | Path) -> None:
        """Write the model file (:meth:`parts`)."""
        write_model_file(path, KIND, *self.parts())


class LstmStepper:
    """Online LSTM kernel (one row per training-grid instant) with a ring buffer of the window's input projections.

    Each pushed row is standardised and projected (``W_ih z + b``) once, into a buffer of
    length 2L where slot j and j+L hold the same row, so the current window is always one
    contiguous slice. The recurrence then runs over the window with preallocated buffers.
    """

    __slots__ = ("_a", "_c", "_count", "_h", "_model", "_p", "_proj", "_tmp", "_z")

    def __init__(self, model: LstmModel) -> None:
        self._model = model
        hh = model.hidden_units
        self._z = np.empty(len(model.feature_names))
        self._p = np.empty(4 * hh)
        self._proj = np.empty((2 * max(1, model.window), 4 * hh))
        self._a = np.empty(4 * hh)
        self._h = np.empty(hh)
        self._c = np.empty(hh)
        self._tmp = np.empty(hh)
        self._count = 0

    def step(self, x: FloatArray) -> tuple[FloatArray, None]:
        """Push one row ``x`` (d,); return its increment (2,) in metres.

        Raises EstimatorError on a wrong shape or non-finite row; the window is then unchanged.
        """
        m = self._model
        row = check_row(x, len(m.feature_names))
        if m.window == STATEFUL:
            return self._step_stateful(row)
        length, hh = m.window, m.hidden_units
        np.subtract(row, m.x_scaler.mean, out=self._z)
        np.divide(self._z, m.x_scaler.std, out=self._z)
        np.matmul(self._z, m._w_ih_t, out=self._p)
        np.add(self._p, m._b, out=self._p)
        if self._count == 0:
            self._proj[:] = self._p  # padding: the whole window is row 0
            slot = length - 1
        else:
            slot = self._count % length
            self._proj[slot] = self._p
            self._proj[slot + length] = self._p
        self._count += 1
        start = slot + 1  # window = slots slot+1 .. slot+L of the doubled buffer
        a, h, c, tmp = self._a, self._h, self._c, self._tmp
        i_gate, f_gate = a[:hh], a[hh : 2 * hh]
        o_gate, g_gate = a[2 * hh : 3 * hh], a[3 * hh :]
        c.fill(0.0)
        for k in range(length):
            if k == 0:
                a[:] = self._proj[start]  # h_0 = 0: no recurrent term
            else:
                np.matmul(h, m._w_hh_t, out=a)
                np.add(a, self._proj[start + k], out=a)
            _logistic_inplace(a)  # i, f, o, sigmoid(2 a_g)
            np.multiply(g_gate, 2.0, out=g_gate)
            np.subtract(g_gate, 1.0, out=g_gate)
            np.multiply(c, f_gate, out=c)
            np.multiply(i_gate, g_gate, out=tmp)
            np.add(c, tmp, out=c)
            np.tanh(c, out=h)  # np.tanh is fine on H values; the batch path avoids it
            np.multiply(h, o_gate, out=h)
        out = h @ m._w_fc_t + m.b_fc
        return out * m.y_scaler.std + m.y_scaler.mean, None

    def _step_stateful(self, row: FloatArray) -> tuple[FloatArray, None]:
        m = self._model
        hh = m.hidden_units
        if self._count == 0:
            self._h.fill(0.0)
            self._c.fill(0.0)
        self._count += 1
        np.subtract(row, m.x_scaler.mean, out=self._z)
        np.divide(self._z, m.x_scaler.std, out=self._z)
        a, h, c, tmp = self._a, self._h, self._c, self._tmp
        np.matmul(self._z, m._w_ih_t, out=self._p)
        np.matmul(h, m._w_hh_t, out=a)
        a += self._p
        a += m._b
        _logistic_inplace(a)
        g_gate = a[3 * hh :]
        np.multiply(g_gate, 2.0, out=g_gate)
        np.subtract(g_gate, 1.0, out=g_gate)
        np.multiply(c, a[hh : 2 * hh], out=c)
        np.multiply(a[:hh], g_gate, out=tmp)
        np.add(c, tmp, out=c)
        np.tanh(c, out=h)
        np.multiply(h, a[2 * hh : 3 * hh], out=h)
        out = h @ m._w_fc_t + m.b_fc
        return out * m.y_scaler.std + m.y_scaler.mean, None


def load_parts(meta: dict[str, Any], arrays: dict[str, FloatArray]) -> LstmModel:
    """Rebuild an LstmModel from a model file's parts (see :mod:`models.registry`).

    Raises EstimatorError if the meta or the arrays are missing, malformed or inconsistent.
    """
    check_layout(meta, KIND, LAYOUT_VERSION)
    if meta.get("gate_order", "ifgo") != "ifgo":
        raise EstimatorError(f"unsupported LSTM gate order {meta.get('gate_order')!r}")
    names = parse_feature_names(meta)
    window = meta.get("window")
    if not isinstance(window, int) or window < 0:
        raise EstimatorError("lstm model file meta lacks an integer window >= 0")
    x_scaler, y_scaler = scalers_from_arrays(arrays, len(names))
    missing = [k for k in ("w_ih", "w_hh", "b_ih", "b_hh", "w_fc", "b_fc") if k not in arrays]
    if missing:
        raise EstimatorError(f"lstm model file lacks arrays {missing}")
    history = history_from_meta(meta["training"]) if "training" in meta else None
    return LstmModel(
        names,
        x_scaler,
        y_scaler,
        arrays["w_ih"],
        arrays["w_hh"],
        arrays["b_ih"],
        arrays["b_hh"],
        arrays["w_fc"],
        arrays["b_fc"],
        window=window,
        history=history,
        rate_hz=parse_rate(meta),
    )
