"""Training of the DNN and LSTM propagation models with torch (the only module importing it).

Both follow the paper's Table 1: MSE on standardised targets, Adam (lr 1e-3), batch 64, at most
300 epochs, early stopping on the validation RMSE with the best epoch's weights kept. Inputs
and targets are standardised with statistics of the training rows only; the returned numpy
models (:class:`models.dnn.DnnModel`, :class:`models.lstm.LstmModel`) carry both scalers and
undo the target standardisation, so they predict metres. Their ``history`` attribute is the
run's :class:`models.dnn.TrainingHistory` (per-epoch train loss and validation RMSE in m per
step, best epoch); the residual form's drift training records a
:class:`models.dnn.DriftTrainingHistory` (validation drift RMS in m/s) instead.

Data come as lists of trajectories: ``train_x[i]`` (N_i, d) rows at 20 Hz and ``train_y[i]``
(N_i, 2) reference increments ``[d_north_m, d_east_m]``. LSTM windows are built per trajectory
(:func:`models.lstm.window_indices`), so they never cross trajectories and the first rows
repeat row 0, exactly as the numpy model does online.

Training runs in float32 (fast on CPU); the exported models are float64. A run is
deterministic for a given seed and thread count: the seed drives initialisation and batch
order inside a forked RNG, so the caller's torch RNG state is left untouched.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from tqdm import tqdm

from drivers.errors import EstimatorError, MissingExtraError
from models.base import FloatArray, Standardizer
from models.dnn import (
    PAPER_HIDDEN_UNITS,
    AnyTrainingHistory,
    DnnModel,
    DriftTrainingHistory,
    TrainingHistory,
)
from models.lstm import PAPER_HIDDEN_UNITS as LSTM_HIDDEN_UNITS
from models.lstm import PAPER_WINDOW, STATEFUL, LstmModel, window_indices
from models.rates import LEGACY_RATE_HZ
from models.residual import ResidualInputs
from models.trajectory import check_row_weights, pair_weights, weight_scale

try:
    import torch
    from torch import nn
except ImportError as e:  # the service installs without the [research] extra
    raise MissingExtraError("training a DNN or LSTM model", "torch") from e

NetT = TypeVar("NetT", bound=nn.Module)

#: Rows per forward pass when evaluating the validation set.
_EVAL_CHUNK = 8192
#: Default intra-op threads: these nets are small, so more threads mostly add overhead.
DEFAULT_THREADS = 1


class DnnNet(nn.Module):
    """``d -> hidden... -> 2`` fully connected network with ReLU between layers."""

    def __init__(self, n_inputs: int, hidden_units: Sequence[int] = PAPER_HIDDEN_UNITS) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        n_in = n_inputs
        for n_out in hidden_units:
            layers += [nn.Linear(n_in, n_out), nn.ReLU()]
            n_in = n_out
        layers.append(nn.Linear(n_in, 2))
        self.body = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, d) standardised rows -> (B, 2) standardised increments."""
        out: torch.Tensor = self.body(x)
        return out


class LstmNet(nn.Module):
    """One LSTM layer over a (B, L, d) window, linear head on the last hidden state."""

    def __init__(self, n_inputs: int, hidden_units: int = LSTM_HIDDEN_UNITS) -> None:
        super().__init__()
        self.lstm = nn.LSTM(n_inputs, hidden_units, num_layers=1, batch_first=True)
        self.fc = nn.Linear(hidden_units, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, d) standardised windows -> (B, 2) standardised increments."""
        seq, _ = self.lstm(x)
        out: torch.Tensor = self.fc(seq[:, -1, :])
        return out


def _np(t: torch.Tensor) -> FloatArray:
    return np.asarray(t.detach().cpu().numpy(), dtype=np.float64)


def dnn_from_torch(
    net: DnnNet,
    feature_names: Sequence[str],
    x_scaler: Standardizer,
    y_scaler: Standardizer,
    history: AnyTrainingHistory | None = None,
    rate_hz: float = LEGACY_RATE_HZ,
) -> DnnModel:
    """Export a trained :class:`DnnNet` to the numpy :class:`DnnModel` (float64), trained on
    rows at ``rate_hz``."""
    linears = [m for m in net.body if isinstance(m, nn.Linear)]
    return DnnModel(
        feature_names,
        x_scaler,
        y_scaler,
        [_np(m.weight) for m in linears],
        [_np(m.bias) for m in linears],
        history,
        rate_hz,
    )


def lstm_from_torch(
    net: LstmNet | StatefulLstmNet,
    feature_names: Sequence[str],
    x_scaler: Standardizer,
    y_scaler: Standardizer,
    window: int,
    history: AnyTrainingHistory | None = None,
    rate_hz: float = LEGACY_RATE_HZ,
) -> LstmModel:
    """Export a trained :class:`LstmNet` to the numpy :class:`LstmModel` (float64), trained on
    rows at ``rate_hz``."""
    lstm = net.lstm
    return LstmModel(
        feature_names,
        x_scaler,
        y_scaler,
        _np(lstm.get_parameter("weight_ih_l0")),
        _np(lstm.get_parameter("weight_hh_l0")),
        _np(lstm.get_parameter("bias_ih_l0")),
        _np(lstm.get_parameter("bias_hh_l0")),
        _np(net.fc.weight),
        _np(net.fc.bias),
        window=window,
        history=history,
        rate_hz=rate_hz,
    )


def _check_set(
    xs: Sequence[FloatArray], ys: Sequence[FloatArray], width: int, what: str
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Validated float64 copies of one data set; raise EstimatorError on any mismatch."""
    if len(xs) != len(ys):
        raise EstimatorError(f"{what}: {len(xs)} input trajectories but {len(ys)} target ones")
    if not xs:
        raise EstimatorError(f"{what}: no trajectories")
    out_x, out_y = [], []
    for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
        a, b = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != width:
            raise EstimatorError(f"{what}[{i}]: inputs must be (N, {width}), got {a.shape}")
        if b.shape != (a.shape[0], 2):
            raise EstimatorError(f"{what}[{i}]: targets must be ({a.shape[0]}, 2), got {b.shape}")
        if a.shape[0] == 0:
            raise EstimatorError(f"{what}[{i}]: empty trajectory")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise EstimatorError(f"{what}[{i}]: NaN or infinity in inputs or targets")
        out_x.append(a)
        out_y.append(b)
    return out_x, out_y


def _check_settings(
    max_epochs: int,
    patience: int,
    batch_size: int,
    lr: float,
    threads: int | None,
    min_improvement: float = 0.0,
) -> None:
    if max_epochs < 1 or patience < 1 or batch_size < 1:
        raise EstimatorError("max_epochs, patience and batch_size must be >= 1")
    if not 0.0 <= min_improvement < 1.0:
        raise EstimatorError(f"min_improvement must be in [0, 1), got {min_improvement}")
    if not lr > 0:
        raise EstimatorError(f"learning rate must be > 0, got {lr}")
    if threads is not None and threads < 1:
        raise EstimatorError(f"threads must be >= 1 or None, got {threads}")


def _rmse_m(pred_std: torch.Tensor, target_std: torch.Tensor, y_std: torch.Tensor) -> float:
    """RMS of the 2-D increment error in metres, from standardised predictions and targets."""
    err_m = (pred_std - target_std) * y_std
    return math.sqrt(float(torch.mean(torch.sum(err_m.double() ** 2, dim=1))))


def _fit(
    net: nn.Module,
    batch_inputs: Callable[[torch.Tensor, bool], torch.Tensor],
    y_train: torch.Tensor,
    y_val: torch.Tensor,
    y_std: torch.Tensor,
    *,
    name: str,
    max_epochs: int,
    patience: int,
    batch_size: int,
    lr: float,
    generator: torch.Generator,
    progress: bool,
    min_improvement: float = 0.0,
    w_train: torch.Tensor | None = None,
) -> tuple[list[float], list[float], int, bool]:
    """Adam on MSE with early stopping; loads the best epoch's weights into ``net``.

    ``w_train`` (N,): per-row label weights (mean 1) multiplying each row's squared error
    (labels from the smoother, whose variance differs along a dive); None is the plain MSE.

    ``batch_inputs(idx, train)`` returns the network input for rows ``idx`` of the training
    (``train=True``) or validation set. Training stops ``patience`` epochs after the last
    epoch that lowered the validation RMSE by more than the fraction ``min_improvement``
    (0: any improvement counts); the weights kept are the lowest RMSE's whatever its margin.
    Why: on the paper preset the curve creeps down by < 0.1 % per improvement for tens of
    epochs after it has flattened, each such step restarting the patience.
    Returns (train_loss, val_rmse_m, best_epoch, stopped).
    """
    optimiser = torch.optim.Adam(net.parameters(), lr=lr, fused=True)
    loss_fn = nn.MSELoss()
    n_train, n_val = y_train.shape[0], y_val.shape[0]
    train_loss: list[float] = []
    val_rmse: list[float] = []
    best_epoch, best_rmse, stopped = -1, math.inf, False
    mark_epoch, mark_rmse = -1, math.inf  # the last improvement by more than min_improvement
    best_state: dict[str, torch.Tensor] = {}
    bar = tqdm(range(max_epochs), desc=f"train {name}", unit="epoch", disable=not progress)
    for epoch in bar:
        net.train()
        total = 0.0
        perm = torch.randperm(n_train, generator=generator)
        for start in range(0, n_train, batch_size):
            idx = perm[start : start + batch_size]
            optimiser.zero_grad(set_to_none=True)
            out = net(batch_inputs(idx, True))
            if w_train is None:
                loss = loss_fn(out, y_train[idx])
            else:
                loss = torch.mean(w_train[idx, None] * (out - y_train[idx]) ** 2)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * idx.shape[0]
        train_loss.append(total / n_train)
        net.eval()
        with torch.no_grad():
            chunks = [
                net(batch_inputs(torch.arange(s, min(s + _EVAL_CHUNK, n_val)), False))
                for s in range(0, n_val, _EVAL_CHUNK)
            ]
            rmse = _rmse_m(torch.cat(chunks), y_val, y_std)
        val_rmse.append(rmse)
        if rmse < best_rmse:
            best_epoch, best_rmse = epoch, rmse
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        if rmse < mark_rmse * (1.0 - min_improvement):
            mark_epoch, mark_rmse = epoch, rmse
        bar.set_postfix(loss=f"{train_loss[-1]:.4g}", val_rmse_m=f"{rmse:.4g}", best=best_epoch)
        if epoch - mark_epoch >= patience:
            stopped = True
            break
    bar.close()
    if not math.isfinite(best_rmse):
        raise EstimatorError(f"{name} training diverged: validation RMSE never finite")
    net.load_state_dict(best_state)
    return train_loss, val_rmse, best_epoch, stopped


class _Prepared:
    """Standardised, concatenated training and validation data as float32 tensors."""

    def __init__(
        self,
        train_x: Sequence[FloatArray],
        train_y: Sequence[FloatArray],
        val_x: Sequence[FloatArray],
        val_y: Sequence[FloatArray],
        width: int,
        train_w: Sequence[FloatArray] | None = None,
    ) -> None:
        tx, ty = _check_set(train_x, train_y, width, "train")
        self.w_train: torch.Tensor | None = None
        if train_w is not None:
            self.w_train = _f32(check_row_weights(train_w, [a.shape[0] for a in tx], "train_w"))
        vx, vy = _check_set(val_x, val_y, width, "val")
        x_all, y_all = np.concatenate(tx), np.concatenate(ty)
        if x_all.shape[0] < 2:
            raise EstimatorError("need at least 2 training rows")
        self.x_scaler = Standardizer.fit(x_all)
        self.y_scaler = Standardizer.fit(y_all)
        self.train_lengths = [a.shape[0] for a in tx]
        self.val_lengths = [a.shape[0] for a in vx]
        self.x_train = _f32(self.x_scaler.apply(x_all))
        self.y_train = _f32(self.y_scaler.apply(y_all))
        self.x_val = _f32(self.x_scaler.apply(np.concatenate(vx)))
        self.y_val = _f32(self.y_scaler.apply(np.concatenate(vy)))
        self.y_std = _f32(self.y_scaler.std)
        y_val_m = np.concatenate(vy)
        self.baseline_rmse_m = float(
            np.sqrt(np.mean(np.sum((y_val_m - self.y_scaler.mean) ** 2, axis=1)))
        )

    def settings(self) -> dict[str, Any]:
        return {
            "n_train_rows": int(self.x_train.shape[0]),
            "n_val_rows": int(self.x_val.shape[0]),
            "n_train_trajectories": len(self.train_lengths),
            "n_val_trajectories": len(self.val_lengths),
        }


def _f32(a: FloatArray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _global_windows(lengths: Sequence[int], window: int) -> torch.Tensor:
    """(sum N_i, L) indices into the concatenated rows; each trajectory padded with its row 0."""
    parts, offset = [], 0
    for n in lengths:
        parts.append(window_indices(n, window) + offset)
        offset += n
    return torch.from_numpy(np.concatenate(parts).astype(np.int64))


def _run(
    build: Callable[[], NetT],
    train: Callable[[NetT, torch.Generator], tuple[list[float], list[float], int, bool]],
    seed: int,
    threads: int | None,
) -> tuple[NetT, tuple[list[float], list[float], int, bool]]:
    """Build and train under a forked, seeded RNG and a temporary torch thread count."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(DEFAULT_THREADS if threads is None else threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            generator = torch.Generator().manual_seed(seed)
            net = build()
            result = train(net, generator)
    finally:
        torch.set_num_threads(previous_threads)
    return net, result


@dataclass(frozen=True)
class _Schedule:
    """How one network is trained (the same for DNN and LSTM)."""

    max_epochs: int
    patience: int
    batch_size: int
    lr: float
    seed: int
    threads: int | None
    progress: bool
    min_improvement: float = 0.0


def _train(
    name: str,
    build: Callable[[], NetT],
    batch_inputs: Callable[[torch.Tensor, bool], torch.Tensor],
    data: _Prepared,
    schedule: _Schedule,
    extra_settings: dict[str, Any],
    t0: float,
) -> tuple[NetT, TrainingHistory]:
    """Build and fit one network with early stopping; its training history."""
    sc = schedule

    def fit(net: nn.Module, gen: torch.Generator) -> tuple[list[float], list[float], int, bool]:
        return _fit(
            net,
            batch_inputs,
            data.y_train,
            data.y_val,
            data.y_std,
            name=name,
            max_epochs=sc.max_epochs,
            patience=sc.patience,
            batch_size=sc.batch_size,
            lr=sc.lr,
            generator=gen,
            progress=sc.progress,
            min_improvement=sc.min_improvement,
            w_train=data.w_train,
        )

    net, (loss, rmse, best, stopped) = _run(build, fit, sc.seed, sc.threads)
    settings = data.settings() | _settings(
        sc.max_epochs, sc.patience, sc.batch_size, sc.lr, sc.seed, sc.threads
    )
    settings["min_improvement"] = sc.min_improvement
    if data.w_train is not None:
        settings["label_weights"] = "smoother_variance"
    settings |= {**extra_settings, "wall_time_s": time.perf_counter() - t0}
    history = TrainingHistory(
        tuple(loss), tuple(rmse), best, stopped, data.baseline_rmse_m, settings
    )
    return net, history


def train_dnn(
    train_x: list[FloatArray],
    train_y: list[FloatArray],
    val_x: list[FloatArray],
    val_y: list[FloatArray],
    feature_names: tuple[str, ...],
    *,
    max_epochs: int = 300,
    patience: int = 20,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = False,
    threads: int | None = None,
    hidden_units: Sequence[int] = PAPER_HIDDEN_UNITS,
    rate_hz: float = LEGACY_RATE_HZ,
    min_improvement: float = 0.0,
    train_w: list[FloatArray] | None = None,
) -> DnnModel:
    """Train the paper's DNN on trajectories; return the numpy model with ``history`` set.

    ``rate_hz``: the rate of the rows (the targets are increments of one step at that rate).
    ``min_improvement``: the relative drop in validation RMSE that restarts the patience
    (see :func:`_fit`; the kept weights are always the best epoch's). ``train_w``: per-row
    label weights of the training rows (one array per trajectory run), None for equal ones.

    ``threads``: torch intra-op threads during training (None: :data:`DEFAULT_THREADS`); the
    previous setting is restored afterwards. Raises EstimatorError on inconsistent data or
    settings, or if training diverges.
    """
    _check_settings(max_epochs, patience, batch_size, lr, threads, min_improvement)
    data = _Prepared(train_x, train_y, val_x, val_y, len(feature_names), train_w)
    t0 = time.perf_counter()

    def batch_inputs(idx: torch.Tensor, train: bool) -> torch.Tensor:
        return (data.x_train if train else data.x_val)[idx]

    schedule = _Schedule(
        max_epochs, patience, batch_size, lr, seed, threads, progress, min_improvement
    )
    net, history = _train(
        "dnn",
        lambda: DnnNet(len(feature_names), hidden_units),
        batch_inputs,
        data,
        schedule,
        {"hidden_units": list(hidden_units)},
        t0,
    )
    return dnn_from_torch(net, feature_names, data.x_scaler, data.y_scaler, history, rate_hz)


def train_lstm(
    train_x: list[FloatArray],
    train_y: list[FloatArray],
    val_x: list[FloatArray],
    val_y: list[FloatArray],
    feature_names: tuple[str, ...],
    *,
    max_epochs: int = 300,
    patience: int = 20,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = False,
    threads: int | None = None,
    window: int = PAPER_WINDOW,
    hidden_units: int = LSTM_HIDDEN_UNITS,
    rate_hz: float = LEGACY_RATE_HZ,
    min_improvement: float = 0.0,
    train_w: list[FloatArray] | None = None,
) -> LstmModel:
    """Train the paper's LSTM on windows of ``window`` rows; return the numpy model.

    Windows are precomputed as row indices per trajectory (never crossing one, start padded
    with row 0) and gathered per batch into (B, L, d) for one batched ``nn.LSTM`` call.
    Same settings, ``history``, ``rate_hz`` and errors as :func:`train_dnn`.
    """
    _check_settings(max_epochs, patience, batch_size, lr, threads, min_improvement)
    if window < 1 or hidden_units < 1:
        raise EstimatorError("window and hidden_units must be >= 1")
    data = _Prepared(train_x, train_y, val_x, val_y, len(feature_names), train_w)
    train_windows = _global_windows(data.train_lengths, window)
    val_windows = _global_windows(data.val_lengths, window)
    t0 = time.perf_counter()

    def batch_inputs(idx: torch.Tensor, train: bool) -> torch.Tensor:
        if train:
            return data.x_train[train_windows[idx]]
        return data.x_val[val_windows[idx]]

    schedule = _Schedule(
        max_epochs, patience, batch_size, lr, seed, threads, progress, min_improvement
    )
    net, history = _train(
        "lstm",
        lambda: LstmNet(len(feature_names), hidden_units),
        batch_inputs,
        data,
        schedule,
        {"window": window, "hidden_units": hidden_units},
        t0,
    )
    return lstm_from_torch(
        net, feature_names, data.x_scaler, data.y_scaler, window, history, rate_hz
    )


def _settings(
    max_epochs: int, patience: int, batch_size: int, lr: float, seed: int, threads: int | None
) -> dict[str, Any]:
    return {
        "optimiser": "adam",
        "loss": "mse_standardised_targets",
        "lr": lr,
        "batch_size": batch_size,
        "max_epochs": max_epochs,
        "patience": patience,
        "seed": seed,
        "threads": DEFAULT_THREADS if threads is None else threads,
        "train_dtype": "float32",
    }


# --------------------------------------------------------------------------------------------
# Physics-informed residual form: trained on drift
# --------------------------------------------------------------------------------------------
#: Duration (s) of a training chunk of a trajectory (windows live inside a chunk) and its stride;
#: in seconds, not rows, so the objective is the same at every rate.
_CHUNK_S = 120.0
_CHUNK_STRIDE_S = 60.0


#: Seconds at the start of a mid-trajectory chunk left out of the stateful LSTM's loss: its
#: state starts from zero there, unlike online, and needs a few seconds to forget that.
_BURN_IN_S = 10.0


class _DriftPiece:
    """One stretch of a trajectory as tensors, with the valid window pairs of each length."""

    def __init__(
        self,
        inp: ResidualInputs,
        rows: slice,
        phi_std: torch.Tensor,
        windows_steps: Sequence[int],
        burn_in: int,
    ) -> None:
        start, stop = rows.start, rows.stop
        n = stop - start
        self.n = n
        self.cos = torch.from_numpy(inp.cos[start:stop].astype(np.float32))
        self.sin = torch.from_numpy(inp.sin[start:stop].astype(np.float32))
        self.dt = torch.from_numpy(inp.dt_s[start:stop].astype(np.float32))
        self.use = torch.from_numpy(inp.usable[start:stop].astype(np.float32))
        self.base = torch.from_numpy(inp.base_m[start:stop].astype(np.float32))
        truth = inp.truth[start : stop + 1] - np.nan_to_num(inp.truth[start])
        ok = np.all(np.isfinite(truth), axis=1)
        self.truth = torch.from_numpy(np.nan_to_num(truth).astype(np.float32))
        var = None if inp.truth_var is None else inp.truth_var[start : stop + 1]
        dt = float(np.median(inp.dt_s[start:stop])) if n else 1.0
        self.pairs: list[tuple[torch.Tensor, torch.Tensor, float]] = []
        #: Per pair set, the windows' label weights (None: reference labels, all alike);
        #: unnormalised until :func:`_drift_pieces` scales them over the whole set.
        self.weights: list[FloatArray] | None = None if var is None else []
        for steps in windows_steps:
            if steps + burn_in > n:
                continue
            a = np.arange(burn_in, n + 1 - steps)
            b = a + steps
            good = ok[a] & ok[b]
            if var is not None:
                w = pair_weights(var, a, b)
                good &= np.isfinite(w)
            if good.sum() == 0:
                continue
            self.pairs.append(
                (torch.from_numpy(a[good]), torch.from_numpy(b[good]), (steps * dt) ** 2)
            )
            if self.weights is not None:
                self.weights.append(w[good])
        self.inputs = phi_std[start:stop]
        self.w: list[torch.Tensor] | None = None

    def set_weights(self, scale: float) -> None:
        """Fix the windows' label weights, divided by ``scale`` (their mean over the set)."""
        if self.weights is not None:
            self.w = [_f32(w / scale) for w in self.weights]

    def loss(self, c_std: torch.Tensor, out_std: float) -> torch.Tensor:
        """Mean over window lengths of the squared displacement error per window duration^2."""
        c = c_std * out_std
        dn = (self.cos * c[:, 0] - self.sin * c[:, 1]) * self.dt * self.use
        de = (self.sin * c[:, 0] + self.cos * c[:, 1]) * self.dt * self.use
        d = self.base + torch.stack([dn, de], dim=1)
        p = torch.cat([torch.zeros(1, 2), torch.cumsum(d, dim=0)])
        total = torch.zeros(())
        for k, (a, b, scale) in enumerate(self.pairs):
            err = (p[b] - p[a]) - (self.truth[b] - self.truth[a])
            sq = torch.sum(err**2, dim=1)
            if self.w is not None:
                sq = self.w[k] * sq
            total = total + torch.mean(sq) / scale
        return total / max(1, len(self.pairs))


def _drift_pieces(
    inputs: Sequence[ResidualInputs],
    x_scaler: Standardizer,
    windows_steps: Sequence[int],
    *,
    chunked: bool,
    stateful: bool,
) -> list[_DriftPiece]:
    out = []
    for inp in inputs:
        phi_std = _f32(x_scaler.apply(inp.phi))
        n = inp.phi.shape[0]
        dt = float(np.median(inp.dt_s)) if n else 1.0
        chunk = max(1, round(_CHUNK_S / dt))
        stride = max(1, round(_CHUNK_STRIDE_S / dt))
        if chunked and n > chunk:
            starts = list(range(0, n - chunk + 1, stride))
            if starts[-1] + chunk < n:
                starts.append(n - chunk)
            spans = [slice(s, s + chunk) for s in starts]
        else:
            spans = [slice(0, n)]
        for sp in spans:
            burn = round(_BURN_IN_S / dt) if stateful and sp.start > 0 else 0
            piece = _DriftPiece(inp, sp, phi_std, windows_steps, burn)
            if piece.pairs:
                out.append(piece)
    scale = weight_scale([w for p in out for w in (p.weights if p.weights is not None else [None])])
    if scale is not None:
        for p in out:
            p.set_weights(scale)
    return out


class StatefulLstmNet(LstmNet):
    """:class:`LstmNet`'s layers run over a whole (B, T, d) stretch, the head at every step."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, d) standardised rows -> (B, T, 2) standardised corrections."""
        seq, _ = self.lstm(x)
        out: torch.Tensor = self.fc(seq)
        return out


def _corrections(
    net: nn.Module, pieces: Sequence[_DriftPiece], stateful: bool
) -> list[torch.Tensor]:
    """The network's standardised correction (n, 2) for each piece, batched where it can be."""
    if not stateful:
        c_all = net(torch.cat([p.inputs for p in pieces]))
        return list(torch.split(c_all, [p.n for p in pieces]))
    out: list[torch.Tensor | None] = [None] * len(pieces)
    by_len: dict[int, list[int]] = {}
    for i, p in enumerate(pieces):
        by_len.setdefault(p.n, []).append(i)
    for idx in by_len.values():
        c = net(torch.stack([pieces[i].inputs for i in idx]))
        for k, i in enumerate(idx):
            out[i] = c[k]
    return [c for c in out if c is not None]


def _dnn_units(hidden_units: Sequence[int] | int | None) -> tuple[int, ...]:
    if hidden_units is None:
        return tuple(PAPER_HIDDEN_UNITS)
    if isinstance(hidden_units, int):
        return (hidden_units,)
    return tuple(int(h) for h in hidden_units)


def _lstm_units(hidden_units: Sequence[int] | int | None) -> int:
    if hidden_units is None:
        return int(LSTM_HIDDEN_UNITS)
    if isinstance(hidden_units, int):
        return hidden_units
    return int(hidden_units[0])


def train_residual(
    kind: str,
    train: Sequence[ResidualInputs],
    val: Sequence[ResidualInputs],
    feature_names: tuple[str, ...],
    *,
    out_std_mps: float,
    windows_s: Sequence[float] = (5.0, 20.0, 60.0),
    max_epochs: int = 300,
    patience: int = 20,
    batch_pieces: int = 8,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = False,
    threads: int | None = None,
    hidden_units: Sequence[int] | int | None = None,
) -> DnnModel | LstmModel:
    """Train the correction network of a residual model on drift; return the numpy net.

    ``kind`` is ``dnn`` (one row in) or ``lstm`` (the stateful LSTM: one recurrence over the
    trajectory, :data:`models.lstm.STATEFUL`; training runs it over stretches of
    ``_CHUNK_S`` seconds and leaves each mid-trajectory stretch's first ``_BURN_IN_S`` out
    of the loss, since its state starts from zero there). The loss of a batch is, per stretch of trajectory and per
    window length ``W`` in ``windows_s``, the mean over every window of ``W`` seconds of
    ``|integrated displacement error|^2 / W^2``, where the integrated displacement is dead
    reckoning's plus the rotated correction (:mod:`models.residual`). The output layer starts at
    zero, so epoch 0 *is* dead reckoning; early stopping keeps the epoch with the lowest loss on
    ``val`` (dead reckoning itself when nothing beats it). Outputs are in units of
    ``out_std_mps``. Raises EstimatorError on empty sets or bad settings.
    """
    if kind not in ("dnn", "lstm"):
        raise EstimatorError(f"train_residual: kind must be dnn or lstm, got {kind!r}")
    _check_settings(max_epochs, patience, batch_pieces, lr, threads)
    if not train or not val:
        raise EstimatorError("train_residual: need training and validation trajectories")
    if not (math.isfinite(out_std_mps) and out_std_mps > 0):
        raise EstimatorError(f"train_residual: out_std_mps must be > 0, got {out_std_mps}")
    width = len(feature_names)
    for inp in (*train, *val):
        if inp.phi.ndim != 2 or inp.phi.shape[1] != width:
            raise EstimatorError(f"residual inputs must have {width} columns")
    t0 = time.perf_counter()
    x_scaler = Standardizer.fit(np.concatenate([inp.phi for inp in train]))
    y_scaler = Standardizer(np.zeros(2), np.full(2, float(out_std_mps)))
    dt = float(np.median(np.concatenate([inp.dt_s for inp in train])))
    rate_hz = 1.0 / dt  # the stateful LSTM's recurrence runs once per row at this rate
    steps = [max(1, round(w / dt)) for w in windows_s]
    stateful = kind == "lstm"
    tr = _drift_pieces(train, x_scaler, steps, chunked=True, stateful=stateful)
    va = _drift_pieces(val, x_scaler, steps, chunked=False, stateful=stateful)
    if not tr or not va:
        raise EstimatorError("train_residual: no window with a reference at both ends")

    def build() -> nn.Module:
        net: nn.Module
        last: nn.Linear
        if kind == "dnn":
            dnn = DnnNet(width, _dnn_units(hidden_units))
            last = [m for m in dnn.body if isinstance(m, nn.Linear)][-1]
            net = dnn
        else:
            lstm = StatefulLstmNet(width, _lstm_units(hidden_units))
            last = lstm.fc
            net = lstm
        with torch.no_grad():  # epoch 0 is dead reckoning
            last.weight.zero_()
            last.bias.zero_()
        return net

    def val_loss(net: nn.Module) -> float:
        net.eval()
        with torch.no_grad():
            cs = _corrections(net, va, stateful)
            vals = [p.loss(c, out_std_mps) for p, c in zip(va, cs, strict=True)]
        return float(torch.mean(torch.stack(vals)))

    def fit(net: nn.Module, gen: torch.Generator) -> tuple[list[float], list[float], int, bool]:
        optimiser = torch.optim.Adam(net.parameters(), lr=lr)
        train_loss: list[float] = []
        val_hist: list[float] = [val_loss(net)]  # epoch 0: dead reckoning
        best_epoch, best = 0, val_hist[0]
        best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        stopped = False
        bar = tqdm(range(1, max_epochs + 1), desc=f"train {kind} residual", disable=not progress)
        for epoch in bar:
            net.train()
            order = torch.randperm(len(tr), generator=gen).tolist()
            total = 0.0
            for k in range(0, len(order), batch_pieces):
                batch = [tr[i] for i in order[k : k + batch_pieces]]
                optimiser.zero_grad(set_to_none=True)
                cs = _corrections(net, batch, stateful)
                losses = [p.loss(c, out_std_mps) for p, c in zip(batch, cs, strict=True)]
                loss = torch.mean(torch.stack(losses))
                loss.backward()
                optimiser.step()
                total += float(loss.detach()) * len(batch)
            train_loss.append(total / len(tr))
            v = val_loss(net)
            val_hist.append(v)
            if v < best:
                best_epoch, best = epoch, v
                best_state = {k2: t.detach().clone() for k2, t in net.state_dict().items()}
            bar.set_postfix(loss=f"{train_loss[-1]:.3g}", val=f"{v:.3g}", best=best_epoch)
            if epoch - best_epoch >= patience:
                stopped = True
                break
        bar.close()
        if not math.isfinite(best):
            raise EstimatorError(f"{kind} residual training diverged")
        net.load_state_dict(best_state)
        return train_loss, val_hist, best_epoch, stopped

    net, (loss, vhist, best, stopped) = _run(build, fit, seed, threads)
    # The drift loss is a mean squared velocity error (m^2/s^2); the history keeps its root.
    val_drift_rms_mps = tuple(math.sqrt(v) for v in vhist)
    settings = {
        "form": "residual",
        "loss": "drift_windows",
        "windows_s": list(windows_s),
        "out_std_mps": out_std_mps,
        "optimiser": "adam",
        "lr": lr,
        "batch_pieces": batch_pieces,
        "max_epochs": max_epochs,
        "patience": patience,
        "seed": seed,
        "threads": DEFAULT_THREADS if threads is None else threads,
        "train_pieces": len(tr),
        "val_trajectories": len(va),
        "wall_time_s": time.perf_counter() - t0,
    }
    history = DriftTrainingHistory(
        tuple(loss), val_drift_rms_mps, best, stopped, val_drift_rms_mps[0], settings
    )
    if kind == "dnn":
        assert isinstance(net, DnnNet)
        return dnn_from_torch(net, feature_names, x_scaler, y_scaler, history, rate_hz)
    assert isinstance(net, StatefulLstmNet)
    return lstm_from_torch(net, feature_names, x_scaler, y_scaler, STATEFUL, history, rate_hz)
