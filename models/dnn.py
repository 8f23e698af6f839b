"""The paper's DNN propagation model (Table 1): numpy inference, no torch.

Network: ``d_h -> 128 -> 64 -> 32 -> 2`` fully connected, ReLU on the hidden layers, linear
output. One input row ``x_h`` (INS + DVL [+ depth]) maps to the position increment
``[d_north_m, d_east_m]`` of one step at the rate the model was trained at (``rate_hz``; a step
of another duration scales it, :mod:`models.rates`)::

    z_0 = (x - x_mean) / x_std                      input standardisation (training rows)
    z_k = relu(W_k z_{k-1} + b_k)                   hidden layers
    u   = W_out z_K + b_out                         standardised increment
    dp  = u * y_std + y_mean                        undo the target standardisation, metres

Targets are standardised during training (mean/std of the training increments, per component)
so both components weigh the same in the MSE whatever their scale; the file stores
``y_mean``/``y_std`` and every prediction undoes it, so callers only ever see metres.

Weights are kept in torch's ``nn.Linear`` layout, ``W_k`` of shape (out, in). Training lives in
:mod:`models.train_torch`; this module (and everything it imports) never imports torch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, Standardizer, write_model_file
from models.rates import LEGACY_RATE_HZ, TrainedRateModel, parse_rate

KIND = "dnn"
#: Layout of this kind's arrays and meta inside the model file; bump on incompatible change.
LAYOUT_VERSION = 1
#: Hidden widths of the paper's DNN (Table 1).
PAPER_HIDDEN_UNITS: tuple[int, ...] = (128, 64, 32)


#: The ``loss`` a drift-trained (residual form) history's settings record.
DRIFT_LOSS = "drift_windows"


@dataclass(frozen=True)
class TrainingHistory:
    """What one training run of the paper's form did, epoch by epoch (index 0: the first epoch).

    ``train_loss``: mean MSE over the epoch's batches, on standardised targets (unitless).
    ``val_rmse_m_per_step``: validation RMSE after the epoch, in metres per step, defined as
    ``sqrt(mean_n(e_north_n**2 + e_east_n**2))`` (RMS of the 2-D increment error).
    ``best_epoch``: the epoch whose weights the model keeps (lowest validation RMSE).
    ``baseline_val_rmse_m_per_step``: the same RMSE for the trivial predictor that always
    answers the mean training increment, the bar any useful model must clear.
    ``settings``: the training hyper-parameters and data sizes, for provenance.
    """

    train_loss: tuple[float, ...]
    val_rmse_m_per_step: tuple[float, ...]
    best_epoch: int
    stopped_early: bool
    baseline_val_rmse_m_per_step: float
    settings: Mapping[str, Any] = field(default_factory=dict, hash=False)

    @property
    def epochs_run(self) -> int:
        """Number of epochs trained before stopping."""
        return len(self.train_loss)

    @property
    def best_val_rmse_m_per_step(self) -> float:
        """Validation RMSE (m per step) of the kept weights."""
        return self.val_rmse_m_per_step[self.best_epoch]

    def to_meta(self) -> dict[str, Any]:
        """JSON-serialisable form for the model file's meta (the file's keys, layout 1)."""
        return _history_meta(
            self.train_loss,
            self.val_rmse_m_per_step,
            self.best_epoch,
            self.stopped_early,
            self.baseline_val_rmse_m_per_step,
            self.settings,
        )

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> TrainingHistory:
        """Inverse of :meth:`to_meta`; raise EstimatorError if a field is missing or malformed."""
        return cls(*_history_fields(meta))


@dataclass(frozen=True)
class DriftTrainingHistory:
    """What one drift-trained run (the residual form, :func:`models.train_torch.train_residual`)
    did, epoch by epoch; index 0 is the untrained start, which is dead reckoning.

    ``train_loss_m2ps2``: mean drift loss over the epoch's batches (m^2/s^2: squared
    integrated-displacement error per squared window duration). ``val_drift_rms_mps``: the
    root of the same loss on the validation trajectories after each epoch (m/s).
    ``best_epoch``: the epoch whose weights the model keeps (lowest ``val_drift_rms_mps``).
    ``dead_reckoning_val_drift_rms_mps``: the figure for epoch 0, dead reckoning itself.
    ``settings``: the training hyper-parameters and data sizes (``loss`` is :data:`DRIFT_LOSS`).
    """

    train_loss_m2ps2: tuple[float, ...]
    val_drift_rms_mps: tuple[float, ...]
    best_epoch: int
    stopped_early: bool
    dead_reckoning_val_drift_rms_mps: float
    settings: Mapping[str, Any] = field(default_factory=dict, hash=False)

    @property
    def epochs_run(self) -> int:
        """Number of epochs trained before stopping (epoch 0, the start, not counted)."""
        return len(self.train_loss_m2ps2)

    @property
    def best_val_drift_rms_mps(self) -> float:
        """Validation drift RMS (m/s) of the kept weights."""
        return self.val_drift_rms_mps[self.best_epoch]

    def to_meta(self) -> dict[str, Any]:
        """JSON-serialisable form for the model file's meta (the same keys as
        :meth:`TrainingHistory.to_meta`: the file layout predates the two kinds)."""
        return _history_meta(
            self.train_loss_m2ps2,
            self.val_drift_rms_mps,
            self.best_epoch,
            self.stopped_early,
            self.dead_reckoning_val_drift_rms_mps,
            self.settings,
        )

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> DriftTrainingHistory:
        """Inverse of :meth:`to_meta`; raise EstimatorError if a field is missing or malformed."""
        return cls(*_history_fields(meta))


#: Either kind of training history a DNN or LSTM model carries.
AnyTrainingHistory = TrainingHistory | DriftTrainingHistory


def history_from_meta(meta: Mapping[str, Any]) -> AnyTrainingHistory:
    """The history a model file's ``training`` meta holds, of the kind its ``settings`` say."""
    settings = meta.get("settings") if isinstance(meta, Mapping) else None
    drift = isinstance(settings, Mapping) and settings.get("loss") == DRIFT_LOSS
    return DriftTrainingHistory.from_meta(meta) if drift else TrainingHistory.from_meta(meta)


def _history_meta(
    train_loss: Sequence[float],
    val: Sequence[float],
    best_epoch: int,
    stopped_early: bool,
    baseline: float,
    settings: Mapping[str, Any],
) -> dict[str, Any]:
    """The file's ``training`` meta (its keys are the model file layout's, version 1)."""
    return {
        "train_loss": list(train_loss),
        "val_rmse_m": list(val),
        "best_epoch": best_epoch,
        "stopped_early": stopped_early,
        "baseline_val_rmse_m": baseline,
        "settings": dict(settings),
    }


def _history_fields(
    meta: Mapping[str, Any],
) -> tuple[tuple[float, ...], tuple[float, ...], int, bool, float, dict[str, Any]]:
    """Inverse of :func:`_history_meta`; EstimatorError if a field is missing or malformed."""
    try:
        return (
            tuple(float(v) for v in meta["train_loss"]),
            tuple(float(v) for v in meta["val_rmse_m"]),
            int(meta["best_epoch"]),
            bool(meta["stopped_early"]),
            float(meta["baseline_val_rmse_m"]),
            dict(meta.get("settings", {})),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise EstimatorError(f"malformed training history in model file ({e})") from e


def check_rows(x: FloatArray, width: int) -> FloatArray:
    """Return ``x`` as a float64 (N, width) array; raise EstimatorError on shape or non-finite.

    Non-finite inputs are refused rather than propagated: one NaN would poison the integrated
    position for the rest of the run without any visible error.
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != width:
        raise EstimatorError(f"input must be (N, {width}), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise EstimatorError("input contains NaN or infinity")
    return a


def check_row(x: FloatArray, width: int) -> FloatArray:
    """Return one input row as float64 (width,); raise EstimatorError on shape or non-finite."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (width,):
        raise EstimatorError(f"input row must have shape ({width},), got {a.shape}")
    if not np.isfinite(a).all():
        raise EstimatorError("input row contains NaN or infinity")
    return a


def scalers_to_arrays(x_scaler: Standardizer, y_scaler: Standardizer) -> dict[str, FloatArray]:
    """The four standardisation arrays under their file names."""
    return {
        "x_mean": x_scaler.mean,
        "x_std": x_scaler.std,
        "y_mean": y_scaler.mean,
        "y_std": y_scaler.std,
    }


def scalers_from_arrays(
    arrays: Mapping[str, FloatArray], width: int
) -> tuple[Standardizer, Standardizer]:
    """Rebuild the input and target standardisers; raise EstimatorError on missing/bad shapes."""
    x_mean, x_std = need(arrays, "x_mean", (width,)), need(arrays, "x_std", (width,))
    y_mean, y_std = need(arrays, "y_mean", (2,)), need(arrays, "y_std", (2,))
    return Standardizer(x_mean, x_std), Standardizer(y_mean, y_std)


def need(arrays: Mapping[str, FloatArray], name: str, shape: tuple[int, ...]) -> FloatArray:
    """Array ``name`` as float64 with exactly ``shape``; raise EstimatorError otherwise."""
    if name not in arrays:
        raise EstimatorError(f"model file lacks array {name!r}")
    a = np.asarray(arrays[name], dtype=np.float64)
    if a.shape != shape:
        raise EstimatorError(f"model array {name!r} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise EstimatorError(f"model array {name!r} contains NaN or infinity")
    return np.ascontiguousarray(a)


def check_scalers(x_scaler: Standardizer, y_scaler: Standardizer, width: int) -> None:
    """Raise EstimatorError unless the standardisers fit ``width`` inputs and 2 outputs."""
    if x_scaler.mean.shape != (width,) or x_scaler.std.shape != (width,):
        raise EstimatorError(f"input standardiser must have {width} columns")
    if y_scaler.mean.shape != (2,) or y_scaler.std.shape != (2,):
        raise EstimatorError("target standardiser must have 2 columns")
    if np.any(x_scaler.std <= 0) or np.any(y_scaler.std <= 0):
        raise EstimatorError("standardiser std must be positive")


def parse_feature_names(meta: Mapping[str, Any]) -> tuple[str, ...]:
    """``feature_names`` from a model file's meta; raise EstimatorError if absent or not strings."""
    names = meta.get("feature_names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise EstimatorError("model file meta lacks a list of feature_names")
    return tuple(names)


def check_layout(meta: Mapping[str, Any], kind: str, layout_version: int) -> None:
    """Raise EstimatorError if the meta is of another kind or of a newer layout."""
    if meta.get("kind") != kind:
        raise EstimatorError(f"model file kind {meta.get('kind')!r} is not {kind!r}")
    layout = meta.get("layout", 0)
    if not isinstance(layout, int) or layout > layout_version:
        raise EstimatorError(
            f"{kind} model layout {layout!r} is newer than supported {layout_version}"
        )


class DnnModel(TrainedRateModel):
    """Fully connected ReLU network on one input row; implements PropagationModel.

    Raises EstimatorError at construction if the layer shapes do not chain from
    ``len(feature_names)`` inputs to 2 outputs, and at prediction on a wrong input width.
    ``history`` is the training history of the run that made it (:class:`TrainingHistory`, or
    :class:`DriftTrainingHistory` for the residual form's correction network), or None.
    """

    __slots__ = (
        "_weights_t",
        "biases",
        "feature_names",
        "history",
        "kind",
        "rate_hz",
        "weights",
        "window",
        "x_scaler",
        "y_scaler",
    )

    def __init__(
        self,
        feature_names: Sequence[str],
        x_scaler: Standardizer,
        y_scaler: Standardizer,
        weights: Sequence[FloatArray],
        biases: Sequence[FloatArray],
        history: AnyTrainingHistory | None = None,
        rate_hz: float = LEGACY_RATE_HZ,
    ) -> None:
        self.kind = KIND
        self.window = 1
        self.rate_hz = parse_rate({"rate_hz": rate_hz})
        self.feature_names = tuple(feature_names)
        width = len(self.feature_names)
        check_scalers(x_scaler, y_scaler, width)
        if len(weights) != len(biases) or not weights:
            raise EstimatorError("need as many bias vectors as weight matrices (at least one)")
        ws = [np.ascontiguousarray(w, dtype=np.float64) for w in weights]
        bs = [np.ascontiguousarray(b, dtype=np.float64) for b in biases]
        n_in = width
        for k, (w, b) in enumerate(zip(ws, bs, strict=True)):
            if w.ndim != 2 or w.shape[1] != n_in or b.shape != (w.shape[0],):
                raise EstimatorError(
                    f"layer {k}: weight {w.shape} / bias {b.shape} do not take {n_in} inputs"
                )
            n_in = w.shape[0]
        if n_in != 2:
            raise EstimatorError(f"last layer must have 2 outputs, has {n_in}")
        self.x_scaler = x_scaler
        self.y_scaler = y_scaler
        self.weights: tuple[FloatArray, ...] = tuple(ws)
        self.biases: tuple[FloatArray, ...] = tuple(bs)
        self.history = history
        # (in, out) copies so both the batch and the single-row product are x @ W^T.
        self._weights_t = tuple(np.ascontiguousarray(w.T) for w in ws)

    @property
    def hidden_units(self) -> tuple[int, ...]:
        """Widths of the hidden layers."""
        return tuple(int(w.shape[0]) for w in self.weights[:-1])

    def kernel_predict(self, x: FloatArray) -> Prediction:
        """Training-step increments (N, 2) in metres for finite rows ``x`` (N, d); variance
        None. Raises EstimatorError if ``x`` is not (N, d) or holds NaN/inf."""
        z = self.x_scaler.apply(check_rows(x, len(self.feature_names)))
        last = len(self._weights_t) - 1
        for k, (wt, b) in enumerate(zip(self._weights_t, self.biases, strict=True)):
            z = z @ wt + b
            if k < last:
                np.maximum(z, 0.0, out=z)
        return Prediction(z * self.y_scaler.std + self.y_scaler.mean, None)

    def kernel_stepper(self) -> DnnStepper:
        """The kernel's online form (the DNN is memoryless, so only its buffers are new)."""
        return DnnStepper(self)

    def parts(self) -> tuple[dict[str, Any], dict[str, FloatArray]]:
        """The model file's meta and arrays (scalers, ``w{k}``/``b{k}`` per layer, history in meta)."""
        arrays = scalers_to_arrays(self.x_scaler, self.y_scaler)
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"w{k}"] = w
            arrays[f"b{k}"] = b
        meta: dict[str, Any] = {
            "layout": LAYOUT_VERSION,
            "feature_names": list(self.feature_names),
            "window": self.window,
            "rate_hz": self.rate_hz,
            "n_layers": len(self.weights),
            "hidden_units": list(self.hidden_units),
            "activation": "relu",
            "target_standardised": True,
        }
        if self.history is not None:
            meta["training"] = self.history.to_meta()
        return meta, arrays

    def save(self, path: str | Path) -> None:
        """Write the model file (:meth:`parts`)."""
        write_model_file(path, KIND, *self.parts())


class DnnStepper:
    """Online DNN: one row in, one increment out, reusing preallocated layer buffers."""

    __slots__ = ("_bufs", "_model", "_z0")

    def __init__(self, model: DnnModel) -> None:
        self._model = model
        self._z0 = np.empty(len(model.feature_names))
        self._bufs = tuple(np.empty(w.shape[1]) for w in model._weights_t)

    def step(self, x: FloatArray) -> tuple[FloatArray, None]:
        """Increment (2,) in metres for one row ``x`` (d,); raise EstimatorError on bad input."""
        m = self._model
        row = check_row(x, len(m.feature_names))
        z = self._z0
        np.subtract(row, m.x_scaler.mean, out=z)
        np.divide(z, m.x_scaler.std, out=z)
        last = len(self._bufs) - 1
        for k, (wt, b, out) in enumerate(zip(m._weights_t, m.biases, self._bufs, strict=True)):
            np.matmul(z, wt, out=out)
            np.add(out, b, out=out)
            if k < last:
                np.maximum(out, 0.0, out=out)
            z = out
        # A fresh (2,) result: the caller may keep it while the buffers are reused.
        return z * m.y_scaler.std + m.y_scaler.mean, None


def load_parts(meta: dict[str, Any], arrays: dict[str, FloatArray]) -> DnnModel:
    """Rebuild a DnnModel from a model file's parts (see :mod:`models.registry`).

    Raises EstimatorError if the meta or the arrays are missing, malformed or inconsistent.
    """
    check_layout(meta, KIND, LAYOUT_VERSION)
    names = parse_feature_names(meta)
    n_layers = meta.get("n_layers")
    if not isinstance(n_layers, int) or n_layers < 1:
        raise EstimatorError("dnn model file meta lacks n_layers")
    x_scaler, y_scaler = scalers_from_arrays(arrays, len(names))
    weights, biases = [], []
    for k in range(n_layers):
        if f"w{k}" not in arrays or f"b{k}" not in arrays:
            raise EstimatorError(f"dnn model file lacks layer {k}")
        weights.append(np.asarray(arrays[f"w{k}"], dtype=np.float64))
        biases.append(np.asarray(arrays[f"b{k}"], dtype=np.float64))
    history = history_from_meta(meta["training"]) if "training" in meta else None
    return DnnModel(names, x_scaler, y_scaler, weights, biases, history, parse_rate(meta))
