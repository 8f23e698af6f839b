"""DNN and LSTM propagation models: numpy inference against torch, files, online use, training."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from drivers.errors import EstimatorError
from models import dnn, lstm
from models.base import PropagationModel, Standardizer, Stepper, feature_names, read_model_file
from models.dnn import DnnModel, TrainingHistory
from models.lstm import LstmModel
from models.registry import load_model
from models.train_torch import (
    DnnNet,
    LstmNet,
    dnn_from_torch,
    lstm_from_torch,
    train_dnn,
    train_lstm,
)

from support import ROOT

FEATURES = feature_names(depth_aware=False)
D = len(FEATURES)
L = 10
#: The models here are built at the default (legacy) training rate, 20 Hz: rows at that rate.
DT = 0.05


def dts(n: int) -> np.ndarray:
    return np.full(n, DT)


REPO = ROOT


def _scalers(rng: np.random.Generator) -> tuple[Standardizer, Standardizer]:
    """Non-trivial scalers; target std ~1 so the 1e-6 comparison is not scaled away."""
    x = Standardizer(rng.normal(size=D), rng.uniform(0.5, 2.0, D))
    y = Standardizer(rng.normal(size=2) * 0.1, rng.uniform(0.5, 2.0, 2))
    return x, y


def _rows(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.normal(size=(n, D)) * 2.0


def _dnn_pair(seed: int = 1) -> tuple[DnnNet, DnnModel]:
    rng = np.random.default_rng(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = DnnNet(D).double().eval()
        with torch.no_grad():  # larger weights than the default init: outputs vary clearly
            for p in net.parameters():
                p.mul_(2.0)
    xs, ys = _scalers(rng)
    return net, dnn_from_torch(net, FEATURES, xs, ys)


def _lstm_pair(seed: int = 2) -> tuple[LstmNet, LstmModel]:
    rng = np.random.default_rng(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = LstmNet(D).double().eval()
        with torch.no_grad():  # larger weights than the default init: gates not all near 0.5
            for p in net.parameters():
                p.mul_(3.0)
    xs, ys = _scalers(rng)
    return net, lstm_from_torch(net, FEATURES, xs, ys, window=L)


@pytest.fixture(params=["dnn", "lstm"])
def model(request: pytest.FixtureRequest) -> DnnModel | LstmModel:
    return _dnn_pair()[1] if request.param == "dnn" else _lstm_pair()[1]


# --- numpy forward equals torch forward -------------------------------------------------


def test_dnn_numpy_equals_torch() -> None:
    net, m = _dnn_pair()
    x = _rows(np.random.default_rng(5), 300)
    with torch.no_grad():
        z = torch.from_numpy(m.x_scaler.apply(x))
        ref = net(z).numpy() * m.y_scaler.std + m.y_scaler.mean
    got = m.kernel_predict(x).increment_m
    assert got.shape == (300, 2)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    assert np.std(ref) > 0.1  # the comparison is not between two near-constant outputs


def _padded_windows(x: np.ndarray, window: int) -> np.ndarray:
    """Reference windows: prepend window-1 copies of row 0, then slide."""
    padded = np.vstack([np.repeat(x[:1], window - 1, axis=0), x])
    return np.stack([padded[t : t + window] for t in range(x.shape[0])])


@pytest.mark.parametrize("n_rows", [1, 3, 10, 11, 57])
def test_lstm_numpy_equals_torch_with_start_padding(n_rows: int) -> None:
    net, m = _lstm_pair()
    x = _rows(np.random.default_rng(n_rows), n_rows)
    windows = _padded_windows(m.x_scaler.apply(x), L)
    with torch.no_grad():
        ref = net(torch.from_numpy(windows)).numpy() * m.y_scaler.std + m.y_scaler.mean
    got = m.kernel_predict(x).increment_m
    assert got.shape == (n_rows, 2)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)


def test_lstm_padding_matters_and_window_is_bounded() -> None:
    _, m = _lstm_pair()
    x = _rows(np.random.default_rng(7), 30)
    full = m.kernel_predict(x).increment_m
    # Rows after the first window do not depend on rows older than the window...
    np.testing.assert_allclose(m.kernel_predict(x[5:]).increment_m[L:], full[5 + L :], atol=1e-12)
    # ...but the first rows of a trajectory do see the padding (row 0 repeated).
    assert not np.allclose(m.kernel_predict(x[5:]).increment_m[: L - 1], full[5 : 5 + L - 1])


def test_lstm_chunked_prediction_matches_short_calls() -> None:
    _, m = _lstm_pair()
    x = _rows(np.random.default_rng(8), lstm._CHUNK_ROWS + 37)
    full = m.kernel_predict(x).increment_m
    tail_start = lstm._CHUNK_ROWS - 20
    tail = m.kernel_predict(x[tail_start - L + 1 :]).increment_m[L - 1 :]
    np.testing.assert_allclose(full[tail_start:], tail, atol=1e-12)


def test_window_indices_pad_with_row_zero() -> None:
    idx = lstm.window_indices(4, 3)
    assert idx.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3]]


# --- protocol, online stepper, files -----------------------------------------------------


def test_models_implement_the_protocol(model: DnnModel | LstmModel) -> None:
    assert isinstance(model, PropagationModel)
    assert isinstance(model.stepper(), Stepper)
    assert model.kind in {"dnn", "lstm"}
    assert model.feature_names == FEATURES
    assert model.window == (1 if model.kind == "dnn" else L)
    assert model.rate_hz == 20.0
    assert model.predict(_rows(np.random.default_rng(0), 4), dts(4)).variance_m2 is None


@pytest.mark.parametrize("n_rows", [1, 9, 25])
def test_stepper_equals_predict_row_by_row(model: DnnModel | LstmModel, n_rows: int) -> None:
    x = _rows(np.random.default_rng(11), n_rows)
    batch = model.predict(x, dts(n_rows)).increment_m
    np.testing.assert_allclose(batch, model.kernel_predict(x).increment_m, atol=1e-15)
    stepper = model.stepper()
    outputs = []
    for row in x:
        inc, var = stepper.step(row, DT)
        assert inc.shape == (2,)
        assert var is None
        outputs.append(inc)
    first = outputs[0].copy()
    np.testing.assert_allclose(np.array(outputs), batch, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(outputs[0], first)  # results are not reused buffers
    # A new stepper starts from an empty window again.
    np.testing.assert_allclose(
        model.stepper().step(x[-1], DT)[0],
        model.predict(x[-1:], dts(1)).increment_m[0],
        atol=1e-12,
    )


def test_nan_row_is_a_lost_step_and_leaves_the_window_unchanged() -> None:
    """A row with a NaN (the DVL past its hold) is a lost step: NaN out, not an exception, and
    the window holds the rows around it as if it had not been there."""
    _, m = _lstm_pair()
    x = _rows(np.random.default_rng(12), 15)
    stepper = m.stepper()
    for k, row in enumerate(x):
        if k == 6:
            inc, _ = stepper.step(np.full(D, np.nan), DT)
            assert np.all(np.isnan(inc))
        out, _ = stepper.step(row, DT)
    np.testing.assert_allclose(out, m.kernel_predict(x).increment_m[-1], atol=1e-12)
    with_gap = np.vstack([x[:6], np.full((1, D), np.nan), x[6:]])
    batch = m.predict(with_gap, dts(16)).increment_m
    assert np.all(np.isnan(batch[6]))
    np.testing.assert_allclose(batch[-1], out, atol=1e-12)


def test_save_load_round_trip(model: DnnModel | LstmModel, tmp_path: Path) -> None:
    path = tmp_path / f"{model.kind}.npz"
    model.save(path)
    loaded = load_model(path)
    assert type(loaded) is type(model)
    assert (loaded.kind, loaded.feature_names, loaded.window) == (
        model.kind,
        model.feature_names,
        model.window,
    )
    assert loaded.rate_hz == model.rate_hz
    x = _rows(np.random.default_rng(13), 40)
    np.testing.assert_array_equal(
        loaded.predict(x, dts(40)).increment_m, model.predict(x, dts(40)).increment_m
    )
    assert path.stat().st_size < 200_000  # small files: the paper's nets are tiny


def test_inference_modules_do_not_import_torch(tmp_path: Path) -> None:
    _dnn_pair()[1].save(tmp_path / "d.npz")
    _lstm_pair()[1].save(tmp_path / "l.npz")
    code = (
        "import sys, numpy as np\n"
        "import models.dnn, models.lstm\n"
        "from models.registry import load_model\n"
        f"for name in ('d.npz', 'l.npz'):\n"
        f"    m = load_model({str(tmp_path)!r} + '/' + name)\n"
        f"    m.predict(np.zeros((3, {D})), np.full(3, 0.05)); m.stepper().step(np.zeros({D}), 0.05)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('ok')\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


# --- wrong inputs -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [np.zeros((5, D + 1)), np.zeros((5, D - 1)), np.zeros(D)],
    ids=["too_wide", "too_narrow", "one_dim"],
)
def test_bad_predict_input_raises(model: DnnModel | LstmModel, bad: np.ndarray) -> None:
    with pytest.raises(EstimatorError):
        model.predict(bad, dts(5))


def test_non_finite_rows_are_lost_steps(model: DnnModel | LstmModel) -> None:
    x = _rows(np.random.default_rng(3), 5)
    x[2, 4] = np.inf
    p = model.predict(x, dts(5))
    assert np.all(np.isnan(p.increment_m[2])) and np.all(np.isfinite(p.increment_m[[0, 1, 3, 4]]))
    with pytest.raises(EstimatorError):
        model.kernel_predict(x)  # the kernel itself refuses them


@pytest.mark.parametrize("bad", [np.zeros(D + 1), np.zeros((1, D))], ids=["wide", "2d"])
def test_bad_step_input_raises(model: DnnModel | LstmModel, bad: np.ndarray) -> None:
    with pytest.raises(EstimatorError):
        model.stepper().step(bad, DT)


@pytest.mark.parametrize("bad_dt", [0.0, -0.05, np.nan, np.inf])
def test_bad_step_duration_raises(model: DnnModel | LstmModel, bad_dt: float) -> None:
    with pytest.raises(EstimatorError, match="dt_s"):
        model.stepper().step(np.zeros(D), bad_dt)
    with pytest.raises(EstimatorError, match="dt_s"):
        model.predict(np.zeros((2, D)), np.array([DT, bad_dt]))


def test_inconsistent_model_parts_raise(tmp_path: Path) -> None:
    _, d = _dnn_pair()
    with pytest.raises(EstimatorError):
        DnnModel(FEATURES[:-1], d.x_scaler, d.y_scaler, d.weights, d.biases)
    with pytest.raises(EstimatorError):
        DnnModel(FEATURES, d.x_scaler, d.y_scaler, d.weights[:-1], d.biases[:-1])
    _, m = _lstm_pair()
    with pytest.raises(EstimatorError):
        LstmModel(
            FEATURES, m.x_scaler, m.y_scaler, m.w_ih[:, :-1], m.w_hh, m.b_ih, m.b_hh, m.w_fc, m.b_fc
        )
    path = tmp_path / "l.npz"
    m.save(path)
    meta, arrays = read_model_file(path)
    with pytest.raises(EstimatorError):
        lstm.load_parts(meta, {k: v for k, v in arrays.items() if k != "b_hh"})
    with pytest.raises(EstimatorError):
        lstm.load_parts(meta | {"window": -1}, arrays)
    with pytest.raises(EstimatorError):
        lstm.load_parts(meta | {"layout": lstm.LAYOUT_VERSION + 1}, arrays)
    with pytest.raises(EstimatorError):
        dnn.load_parts(meta, arrays)  # an LSTM file is not a DNN file


# --- training ---------------------------------------------------------------------------


def _synthetic(n_traj: int, n_rows: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Increments = DVL velocity rotated by heading, times dt = 0.05 s; other inputs noise."""
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(n_traj):
        x = rng.normal(size=(n_rows, D)) * 0.1
        heading = np.cumsum(rng.normal(0.0, 0.05, n_rows)) + rng.uniform(-np.pi, np.pi)
        x[:, 0] = np.angle(np.exp(1j * heading))
        x[:, 9] = 1.0 + 0.3 * np.sin(np.arange(n_rows) / 40.0) + rng.normal(0.0, 0.05, n_rows)
        x[:, 10] = rng.normal(0.0, 0.1, n_rows)
        vx, vy = x[:, 9], x[:, 10]
        north = vx * np.cos(heading) - vy * np.sin(heading)
        east = vx * np.sin(heading) + vy * np.cos(heading)
        xs.append(x)
        ys.append(np.stack([north, east], axis=1) * 0.05)
    return xs, ys


def _rmse_m(m: PropagationModel, xs: list[np.ndarray], ys: list[np.ndarray]) -> float:
    err = np.concatenate(
        [m.predict(x, dts(len(x))).increment_m - y for x, y in zip(xs, ys, strict=True)]
    )
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


@pytest.fixture(scope="module")
def synthetic() -> tuple[list[np.ndarray], ...]:
    tx, ty = _synthetic(4, 300, seed=1)
    vx, vy = _synthetic(2, 150, seed=2)
    return tx, ty, vx, vy


@pytest.mark.parametrize(("trainer", "epochs"), [(train_dnn, 20), (train_lstm, 10)])
@pytest.mark.slow
def test_training_beats_the_trivial_predictor(
    trainer: Callable[..., DnnModel | LstmModel],
    epochs: int,
    synthetic: tuple[list[np.ndarray], ...],
    tmp_path: Path,
) -> None:
    tx, ty, vx, vy = synthetic
    threads_before = torch.get_num_threads()
    rng_before = torch.get_rng_state()
    m = trainer(tx, ty, vx, vy, FEATURES, max_epochs=epochs, patience=epochs)
    assert torch.get_num_threads() == threads_before
    assert torch.equal(torch.get_rng_state(), rng_before)
    h = m.history
    assert isinstance(h, TrainingHistory)  # the paper's form: metres per step
    assert h.epochs_run == epochs and not h.stopped_early
    rmse = _rmse_m(m, vx, vy)
    assert rmse < 0.5 * h.baseline_val_rmse_m_per_step
    # The numpy model is the kept (best) epoch: its RMSE is the one the history reports.
    assert rmse == pytest.approx(h.best_val_rmse_m_per_step, rel=1e-4)
    assert h.best_epoch == int(np.argmin(h.val_rmse_m_per_step))
    m.save(tmp_path / "m.npz")
    loaded = load_model(tmp_path / "m.npz")
    assert isinstance(loaded, type(m))
    assert loaded.history == h


@pytest.mark.slow
def test_early_stopping_keeps_the_best_epoch(synthetic: tuple[list[np.ndarray], ...]) -> None:
    tx, ty, vx, _ = synthetic
    rng = np.random.default_rng(3)
    noise_y = [rng.normal(0.0, 0.05, (x.shape[0], 2)) for x in vx]  # unlearnable validation
    m = train_dnn(tx, ty, vx, noise_y, FEATURES, max_epochs=150, patience=3)
    h = m.history
    assert isinstance(h, TrainingHistory) and h.stopped_early
    assert h.epochs_run == h.best_epoch + 3 + 1 < 150
    assert h.best_epoch == int(np.argmin(h.val_rmse_m_per_step))
    assert h.val_rmse_m_per_step[-1] > h.best_val_rmse_m_per_step
    assert _rmse_m(m, vx, noise_y) == pytest.approx(h.best_val_rmse_m_per_step, rel=1e-4)


def test_min_improvement_stops_sooner_on_the_same_run_and_keeps_its_best_epoch(
    synthetic: tuple[list[np.ndarray], ...],
) -> None:
    """A margin shortens the run, never changes it: the epochs it ran are the plain run's
    first epochs (training is deterministic), and the weights kept are the lowest RMSE's."""
    tx, ty, vx, vy = synthetic
    plain = train_dnn(tx, ty, vx, vy, FEATURES, max_epochs=40, patience=4, seed=3)
    short = train_dnn(
        tx, ty, vx, vy, FEATURES, max_epochs=40, patience=4, seed=3, min_improvement=0.2
    )
    hp, hs = plain.history, short.history
    assert isinstance(hp, TrainingHistory) and isinstance(hs, TrainingHistory)
    assert hs.epochs_run < hp.epochs_run
    assert hs.val_rmse_m_per_step == hp.val_rmse_m_per_step[: hs.epochs_run]
    assert hs.best_epoch == int(np.argmin(hs.val_rmse_m_per_step))
    assert _rmse_m(short, vx, vy) == pytest.approx(hs.best_val_rmse_m_per_step, rel=1e-4)
    assert hs.settings["min_improvement"] == 0.2 and hp.settings["min_improvement"] == 0.0
    with pytest.raises(EstimatorError):
        train_dnn(tx, ty, vx, vy, FEATURES, max_epochs=1, min_improvement=1.0)


def test_training_is_deterministic_for_a_seed(synthetic: tuple[list[np.ndarray], ...]) -> None:
    tx, ty, vx, vy = synthetic
    a, b, c = (train_dnn(tx, ty, vx, vy, FEATURES, max_epochs=2, seed=s) for s in (7, 7, 8))
    for wa, wb, wc in zip(a.weights, b.weights, c.weights, strict=True):
        np.testing.assert_array_equal(wa, wb)
        assert not np.array_equal(wa, wc)
    x = np.concatenate(vx)
    np.testing.assert_array_equal(a.kernel_predict(x).increment_m, b.kernel_predict(x).increment_m)


def test_training_stores_training_set_scalers(synthetic: tuple[list[np.ndarray], ...]) -> None:
    tx, ty, vx, vy = synthetic
    m = train_lstm(tx, ty, vx, vy, FEATURES, max_epochs=1, window=4)
    assert m.window == 4
    np.testing.assert_allclose(m.x_scaler.mean, np.concatenate(tx).mean(axis=0))
    np.testing.assert_allclose(m.y_scaler.std, np.concatenate(ty).std(axis=0))


def test_training_rejects_bad_data(synthetic: tuple[list[np.ndarray], ...]) -> None:
    tx, ty, vx, vy = synthetic
    wide = [np.hstack([x, x[:, :1]]) for x in tx]
    with pytest.raises(EstimatorError):
        train_dnn(wide, ty, vx, vy, FEATURES, max_epochs=1)
    with pytest.raises(EstimatorError):
        train_lstm(tx, ty[:-1], vx, vy, FEATURES, max_epochs=1)
    with pytest.raises(EstimatorError):
        train_dnn(tx, [y[:-1] for y in ty], vx, vy, FEATURES, max_epochs=1)
    with pytest.raises(EstimatorError):
        train_dnn(tx, ty, [], [], FEATURES, max_epochs=1)
    with pytest.raises(EstimatorError):
        train_dnn(tx, ty, vx, vy, FEATURES, max_epochs=0)


def test_stateful_lstm_stepper_equals_predict_and_carries_its_state() -> None:
    _, m = _lstm_pair()
    sf = LstmModel(
        FEATURES, m.x_scaler, m.y_scaler, m.w_ih, m.w_hh, m.b_ih, m.b_hh, m.w_fc, m.b_fc,
        window=lstm.STATEFUL,
    )  # fmt: skip
    x = np.random.default_rng(4).normal(size=(60, D))
    batch = sf.predict(x, dts(60)).increment_m
    st = sf.stepper()
    np.testing.assert_allclose([st.step(r, DT)[0] for r in x], batch, atol=1e-10)
    # The state is carried: the same row later gives another output than at the start.
    again = sf.kernel_predict(np.vstack([x[:1], x[:1]])).increment_m
    assert not np.allclose(again[0], again[1])


def _train_in_worker(kind: str, data: tuple[list[np.ndarray], ...]) -> list[np.ndarray]:
    """Train one small model as evaluate's worker processes do; its float64 weights."""
    tx, ty, vx, vy = data
    if kind == "dnn":
        return list(train_dnn(tx, ty, vx, vy, FEATURES, max_epochs=3, seed=5).weights)
    m = train_lstm(tx, ty, vx, vy, FEATURES, max_epochs=2, seed=5, window=4)
    return [m.w_ih, m.w_hh, m.b_ih, m.b_hh, m.w_fc, m.b_fc]


@pytest.mark.parametrize("kind", ["dnn", "lstm"])
def test_training_is_bit_identical_in_worker_processes(
    kind: str, synthetic: tuple[list[np.ndarray], ...]
) -> None:
    """The same seed gives the same bits here and in two fresh (spawned) worker processes:
    what makes ``companion evaluate`` reproducible whatever its ``--workers``."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    here = _train_in_worker(kind, synthetic)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=ctx) as pool:
        there = list(pool.map(_train_in_worker, [kind, kind], [synthetic, synthetic]))
    for other in there:
        assert len(other) == len(here)
        for a, b in zip(here, other, strict=True):
            assert a.tobytes() == b.tobytes()
