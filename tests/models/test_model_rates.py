"""Sensor rates as data (models.rates): the training grid, rate checks, rate_hz in model files,
and how DNN and LSTM models serve rows at rates other than the one they were trained at.

Every model here is built by hand (numpy arrays, no torch, no training) so the file stays fast.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import EstimatorError
from models.base import Prediction, Standardizer, feature_names, read_model_file, write_model_file
from models.dnn import DnnModel
from models.lstm import LstmModel
from models.rates import (
    GAP_PERIODS,
    LEGACY_RATE_HZ,
    MIN_RATE_RATIO,
    GridClock,
    TrainedRateModel,
    check_rate,
    grid_feeds,
    parse_rate,
    rate_of,
)
from models.registry import load_model

FEATURES = feature_names(depth_aware=False)
D = len(FEATURES)
VX = FEATURES.index("dvl_vx_mps")
VY = FEATURES.index("dvl_vy_mps")
L = 10  # the LSTM's window


# --- hand-built models -----------------------------------------------------------------------


def _scalers(rng: np.random.Generator) -> tuple[Standardizer, Standardizer]:
    x = Standardizer(rng.normal(size=D), rng.uniform(0.5, 2.0, D))
    y = Standardizer(rng.normal(size=2) * 0.1, rng.uniform(0.5, 2.0, 2))
    return x, y


def make_dnn(rate_hz: float = 20.0, seed: int = 1) -> DnnModel:
    """A random D -> 16 -> 8 -> 2 ReLU net with non-trivial scalers."""
    rng = np.random.default_rng(seed)
    sizes = [D, 16, 8, 2]
    ws = [rng.normal(size=(o, i)) / np.sqrt(i) * 2.0 for i, o in itertools.pairwise(sizes)]
    bs = [rng.normal(size=o) * 0.5 for o in sizes[1:]]
    xs, ys = _scalers(rng)
    return DnnModel(FEATURES, xs, ys, ws, bs, rate_hz=rate_hz)


def make_lstm(rate_hz: float = 20.0, seed: int = 2, window: int = L, hidden: int = 8) -> LstmModel:
    """A random one-layer LSTM (H = 8) with weights large enough that the gates vary."""
    rng = np.random.default_rng(seed)
    h4 = 4 * hidden
    xs, ys = _scalers(rng)
    return LstmModel(
        FEATURES,
        xs,
        ys,
        rng.normal(size=(h4, D)),
        rng.normal(size=(h4, hidden)),
        rng.normal(size=h4) * 0.5,
        rng.normal(size=h4) * 0.5,
        rng.normal(size=(2, hidden)),
        rng.normal(size=2) * 0.1,
        window=window,
        rate_hz=rate_hz,
    )


def velocity_dnn(rate_hz: float) -> DnnModel:
    """A DNN whose kernel outputs the DVL velocity times its training step: (vx T, vy T).

    One ReLU layer splits each velocity into its positive and negative parts, the output layer
    recombines them scaled by T, so the hidden layer is exercised too.
    """
    period = 1.0 / rate_hz
    w0 = np.zeros((4, D))
    w0[0, VX], w0[1, VX], w0[2, VY], w0[3, VY] = 1.0, -1.0, 1.0, -1.0
    w1 = np.array([[period, -period, 0.0, 0.0], [0.0, 0.0, period, -period]])
    ident_x = Standardizer(np.zeros(D), np.ones(D))
    ident_y = Standardizer(np.zeros(2), np.ones(2))
    return DnnModel(
        FEATURES, ident_x, ident_y, [w0, w1], [np.zeros(4), np.zeros(2)], rate_hz=rate_hz
    )


def rows(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.normal(size=(n, D)) * 2.0


def jittered_dt(rng: np.random.Generator, n: int, period: float, jitter: float = 0.2) -> np.ndarray:
    """Step durations of a sensor at ``1 / period`` whose time stamps jitter by up to
    ``jitter`` x period around the ideal instants (the first step: one period)."""
    t = np.arange(n + 1) * period + rng.uniform(-jitter, jitter, n + 1) * period
    dt = np.diff(t)
    dt[0] = period
    return dt


def stepper_rows(model: DnnModel | LstmModel, x: np.ndarray, dt: np.ndarray) -> np.ndarray:
    st = model.stepper()
    return np.array([st.step(r, float(d))[0] for r, d in zip(x, dt, strict=True)])


# --- GridClock ---------------------------------------------------------------------------------


@pytest.mark.parametrize("dt_factor", [1e-6, 0.4, 1.0, 3.0, 100.0])
def test_first_row_feeds_one_whatever_its_duration(dt_factor: float) -> None:
    period = 0.05
    assert GridClock(period).advance(dt_factor * period) == 1


@pytest.mark.parametrize("rate_hz", [10.0, 20.0, 200.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_training_rate_with_jitter_feeds_one_instant_per_row(rate_hz: float, seed: int) -> None:
    period = 1.0 / rate_hz
    dt = jittered_dt(np.random.default_rng(seed), 3000, period, jitter=0.2)
    assert dt.min() < 0.7 * period and dt.max() > 1.3 * period  # the jitter is really there
    feeds = grid_feeds(dt, period)
    assert feeds.tolist() == [1] * len(dt)


def test_worst_case_jitter_alternating_still_one_per_row() -> None:
    period = 0.05
    dt = np.tile([1.4 * period, 0.6 * period], 500)  # stamps +-20 % around the ideal instants
    dt[0] = period
    assert np.all(grid_feeds(dt, period) == 1)


def test_two_and_a_half_times_the_rate_feeds_zero_or_one() -> None:
    period = 0.05
    n = 2000
    feeds = grid_feeds(np.full(n, period / 2.5), period)
    assert set(feeds.tolist()) == {0, 1}
    assert feeds.mean() == pytest.approx(1 / 2.5, abs=0.01)
    # With jitter the same holds on average.
    dt = jittered_dt(np.random.default_rng(3), n, period / 2.5, jitter=0.2)
    feeds = grid_feeds(dt, period)
    assert set(feeds.tolist()) <= {0, 1}
    assert feeds.mean() == pytest.approx(1 / 2.5, abs=0.01)


def test_half_the_rate_feeds_two_per_row() -> None:
    period = 0.05
    feeds = grid_feeds(np.full(200, 2 * period), period)
    assert feeds[0] == 1
    assert feeds[1:].tolist() == [2] * 199


@pytest.mark.parametrize("ratio", [0.5, 0.7, 1.0, 1.3, 2.5, 4.0, 10.0])
def test_grid_instants_follow_elapsed_time(ratio: float) -> None:
    """Whatever the row rate, the grid is fed once per training period of elapsed time."""
    period = 0.05
    dt = np.full(int(400 * ratio), period / ratio)
    total = grid_feeds(dt, period).sum()
    assert abs(total - (dt.sum() / period)) <= 1.0


def test_gap_longer_than_gap_periods_restarts_the_grid() -> None:
    period = 0.05
    clock = GridClock(period)
    assert [clock.advance(period) for _ in range(5)] == [1] * 5
    assert clock.advance((GAP_PERIODS + 0.5) * period) == 1  # a gap: restart, one instant
    assert [clock.advance(period) for _ in range(5)] == [1] * 5  # on the new grid
    # A long step that is not a gap feeds every instant it spans.
    assert clock.advance(GAP_PERIODS * period) == int(GAP_PERIODS)
    assert clock.advance(period) == 1


def test_gap_restart_realigns_a_shifted_grid() -> None:
    """After a gap the grid starts from the new row, so rows at the training rate that are
    shifted by half a period against the old grid still feed one instant each."""
    period = 0.05
    dt = np.r_[np.full(10, period), (GAP_PERIODS + 1.5) * period, np.full(20, period)]
    assert np.all(grid_feeds(dt, period) == 1)


@pytest.mark.parametrize("bad", [0.0, -0.05, np.nan, np.inf])
def test_grid_clock_refuses_a_bad_period(bad: float) -> None:
    with pytest.raises(EstimatorError, match="period"):
        GridClock(bad)


def test_grid_feeds_matches_the_clock_row_by_row() -> None:
    period = 0.05
    dt = np.random.default_rng(4).uniform(0.2, 3.0, 300) * period
    clock = GridClock(period)
    want = [clock.advance(float(d)) for d in dt]
    got = grid_feeds(dt, period)
    assert got.dtype == np.int64 and got.shape == (300,)
    assert got.tolist() == want
    assert grid_feeds(np.array([]), period).shape == (0,)


# --- rate_of, check_rate, parse_rate ------------------------------------------------------------


def test_rate_of_is_one_over_the_median_positive_step() -> None:
    assert rate_of(np.full(50, 0.02)) == pytest.approx(50.0)
    assert rate_of(np.array([0.05, np.nan, -1.0, 0.0, 0.05, np.inf, 0.05])) == pytest.approx(20.0)
    assert rate_of(np.r_[np.full(9, 0.01), 5.0]) == pytest.approx(100.0)  # a gap is not a rate


@pytest.mark.parametrize("bad", [[], [np.nan, 0.0, -1.0, np.inf]], ids=["empty", "none_usable"])
def test_rate_of_without_a_usable_step_raises(bad: list[float]) -> None:
    with pytest.raises(EstimatorError):
        rate_of(np.array(bad))


@pytest.mark.parametrize("rate", [0.1, 1.0, 9.99, 20.0, 400.0])
def test_memoryless_kernels_serve_any_rate(rate: float) -> None:
    check_rate("dnn", 20.0, False, rate)
    check_rate("dead_reckoning", None, True, rate)  # no training rate: any rate
    make_dnn(20.0).check_rate(rate)


@pytest.mark.parametrize("rate", [MIN_RATE_RATIO * 20.0, 10.0, 20.0, 50.0, 400.0])
def test_kernels_with_memory_serve_rates_down_to_the_ratio(rate: float) -> None:
    check_rate("lstm", 20.0, True, rate)
    make_lstm(20.0).check_rate(rate)


@pytest.mark.parametrize(
    ("trained", "rate", "names"),
    [
        (20.0, 9.0, ("20 Hz", "9 Hz")),
        (20.0, 5.0, ("20 Hz", "5 Hz")),
        (50.0, 20.0, ("50 Hz", "20 Hz")),
    ],
)
def test_kernels_with_memory_refuse_lower_rates_naming_both(
    trained: float, rate: float, names: tuple[str, str]
) -> None:
    with pytest.raises(EstimatorError) as err:
        check_rate("lstm", trained, True, rate)
    for name in names:
        assert name in str(err.value)
    with pytest.raises(EstimatorError) as err:
        make_lstm(trained).check_rate(rate)
    msg = str(err.value)
    assert msg.startswith("lstm") and all(name in msg for name in names)


@pytest.mark.parametrize("bad", [0.0, -20.0, np.nan, np.inf])
def test_check_rate_refuses_a_bad_input_rate(bad: float) -> None:
    with pytest.raises(EstimatorError, match="input rate"):
        check_rate("dnn", 20.0, False, bad)
    with pytest.raises(EstimatorError, match="input rate"):
        check_rate("lstm", None, True, bad)


def test_parse_rate_reads_rate_hz_or_the_legacy_rate() -> None:
    assert LEGACY_RATE_HZ == 20.0
    assert parse_rate({}) == 20.0
    assert parse_rate({"kind": "dnn"}) == 20.0
    got = parse_rate({"rate_hz": 50})
    assert got == 50.0 and type(got) is float
    assert parse_rate({"rate_hz": 12.5}) == 12.5


@pytest.mark.parametrize("bad", [0, -1.0, "20", True, False, None, [20.0], np.nan, np.inf, -np.inf])
def test_parse_rate_refuses_bad_values(bad: object) -> None:
    with pytest.raises(EstimatorError, match="rate_hz"):
        parse_rate({"rate_hz": bad})


@pytest.mark.parametrize("bad", [0.0, -5.0, np.nan, "fast"])
def test_models_refuse_a_bad_training_rate(bad: object) -> None:
    with pytest.raises(EstimatorError, match="rate_hz"):
        make_dnn(bad)  # type: ignore[arg-type]
    with pytest.raises(EstimatorError, match="rate_hz"):
        make_lstm(bad)  # type: ignore[arg-type]


# --- DNN (memoryless, window 1) ------------------------------------------------------------------


def test_dnn_is_memoryless_and_knows_its_period() -> None:
    m = make_dnn(50.0)
    assert (m.window, m.has_memory, m.rate_hz) == (1, False, 50.0)
    assert m.period_s == pytest.approx(0.02)


@pytest.mark.parametrize("rate_hz", [20.0, 50.0, 10.0])
def test_dnn_at_its_training_rate_is_the_kernel(rate_hz: float) -> None:
    m = make_dnn(rate_hz)
    x = rows(np.random.default_rng(5), 40)
    dt = np.full(40, 1.0 / rate_hz)
    kernel = m.kernel_predict(x).increment_m
    assert np.std(kernel) > 0.1
    np.testing.assert_allclose(m.predict(x, dt).increment_m, kernel, rtol=1e-15, atol=0)
    np.testing.assert_allclose(stepper_rows(m, x, dt), kernel, rtol=1e-12, atol=1e-12)


def test_dnn_trained_at_20hz_on_50hz_rows_scales_by_dt_over_t() -> None:
    m = make_dnn(20.0)
    x = rows(np.random.default_rng(6), 50)
    dt = np.full(50, 0.02)
    got = m.predict(x, dt).increment_m
    np.testing.assert_allclose(got, m.kernel_predict(x).increment_m * 0.4, rtol=1e-12)
    np.testing.assert_allclose(stepper_rows(m, x, dt), got, rtol=1e-12, atol=1e-14)


def test_dnn_with_jittered_steps_scales_each_row_by_its_own_dt() -> None:
    m = make_dnn(20.0)
    rng = np.random.default_rng(7)
    x = rows(rng, 60)
    dt = rng.uniform(0.005, 0.2, 60)
    x[[3, 40]] = np.nan
    got = m.predict(x, dt).increment_m
    ok = np.isfinite(x).all(axis=1)
    assert np.all(np.isnan(got[~ok]))
    want = m.kernel_predict(x[ok]).increment_m * (dt[ok] / 0.05)[:, None]
    np.testing.assert_allclose(got[ok], want, rtol=1e-12)
    np.testing.assert_allclose(stepper_rows(m, x, dt), got, rtol=1e-12, atol=1e-14)


def _distance(
    model: DnnModel | LstmModel, rate_hz: float, duration_s: float, jitter: float
) -> np.ndarray:
    """North/east distance the model integrates for 1.5 m/s forward, 0.4 m/s right (a slowly
    varying surge for the LSTM) sampled at ``rate_hz`` for ``duration_s``."""
    rng = np.random.default_rng(int(rate_hz))
    n = round(duration_s * rate_hz)
    dt = jittered_dt(rng, n, 1.0 / rate_hz, jitter)
    t = np.cumsum(dt)
    x = np.zeros((n, D))
    x[:, VX] = 1.5 + 0.3 * np.sin(0.5 * t)
    x[:, VY] = 0.4
    return model.predict(x, dt).increment_m.sum(axis=0)


@pytest.mark.parametrize("trained_hz", [20.0, 50.0])
def test_dnn_distance_does_not_depend_on_the_row_rate(trained_hz: float) -> None:
    m = velocity_dnn(trained_hz)
    truth = np.array([1.5 * 10.0 + 0.3 * (1 - np.cos(5.0)) / 0.5, 0.4 * 10.0])
    for rate, jitter in [(20.0, 0.0), (50.0, 0.0), (100.0, 0.0), (50.0, 0.2), (10.0, 0.1)]:
        got = _distance(m, rate, 10.0, jitter)
        np.testing.assert_allclose(got, truth, rtol=0.03, err_msg=f"{rate} Hz, jitter {jitter}")


# --- the mixin's variance rule and grid rule, on kernels whose outputs are known -----------------


class _EchoKernel(TrainedRateModel):
    """Memoryless: increment = x[:, :2], variance = x[:, 2:4] ** 2 (per training step)."""

    def __init__(self, rate_hz: float) -> None:
        self.kind, self.window, self.rate_hz = "echo", 1, rate_hz
        self.feature_names = ("a", "b", "c", "d")

    def kernel_predict(self, x: np.ndarray) -> Prediction:
        return Prediction(x[:, :2].copy(), x[:, 2:4] ** 2)

    def kernel_stepper(self) -> _EchoStepper:
        return _EchoStepper()


class _EchoStepper:
    def step(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:2].copy(), x[2:4] ** 2


class _CountKernel(TrainedRateModel):
    """With memory (stateful): output = [number of rows fed so far, the row's first value]."""

    def __init__(self, rate_hz: float) -> None:
        self.kind, self.window, self.rate_hz = "count", 0, rate_hz
        self.feature_names = ("a",)

    def kernel_predict(self, x: np.ndarray) -> Prediction:
        return Prediction(np.stack([np.arange(1.0, len(x) + 1), x[:, 0]], axis=1), None)

    def kernel_stepper(self) -> _CountStepper:
        return _CountStepper()


class _CountStepper:
    def __init__(self) -> None:
        self.n = 0

    def step(self, x: np.ndarray) -> tuple[np.ndarray, None]:
        self.n += 1
        return np.array([float(self.n), float(x[0])]), None


def test_variance_scales_with_dt_over_t_and_lost_rows_have_infinite_variance() -> None:
    m = _EchoKernel(20.0)
    x = np.array([[1.0, 2.0, 0.5, 1.0], [np.nan, 0.0, 0.0, 0.0], [3.0, -1.0, 2.0, 0.1]])
    dt = np.array([0.05, 0.05, 0.1])
    p = m.predict(x, dt)
    np.testing.assert_allclose(p.increment_m[[0, 2]], [[1.0, 2.0], [6.0, -2.0]])
    assert np.all(np.isnan(p.increment_m[1]))
    assert p.variance_m2 is not None
    np.testing.assert_allclose(p.variance_m2[[0, 2]], [[0.25, 1.0], [8.0, 0.02]])
    assert np.all(np.isinf(p.variance_m2[1]))
    st = m.stepper()
    for row, d, inc, var in zip(
        x[[0, 2]], dt[[0, 2]], p.increment_m[[0, 2]], p.variance_m2[[0, 2]], strict=True
    ):
        got_inc, got_var = st.step(row, float(d))
        np.testing.assert_allclose(got_inc, inc)
        np.testing.assert_allclose(got_var, var)


def test_grid_holds_between_instants_and_averages_spanned_instants() -> None:
    m = _CountKernel(20.0)
    assert m.has_memory
    x = np.arange(10.0)[:, None]
    # 2.5x the rate: rows feed 1, 0, 1, 0, 0, 1, ...; a row that feeds nothing holds.
    dt = np.full(10, 0.02)
    feeds = grid_feeds(dt, 0.05)
    out = m.outputs(x, dt).increment_m
    fed_rows = np.flatnonzero(feeds)
    last_fed = np.maximum.accumulate(np.where(feeds > 0, np.arange(10), 0))
    np.testing.assert_array_equal(out[:, 0], np.cumsum(feeds))  # instants fed so far
    np.testing.assert_array_equal(out[:, 1], x[last_fed, 0])  # the last fed row, held
    assert len(fed_rows) < 10
    np.testing.assert_allclose(m.predict(x, dt).increment_m, out * 0.4)
    # Half the rate: every row after the first spans two instants, fed the same row twice;
    # the output is the mean of the two.
    dt = np.full(5, 0.1)
    out = m.outputs(x[:5], dt).increment_m
    np.testing.assert_array_equal(out[:, 0], [1.0, 2.5, 4.5, 6.5, 8.5])
    np.testing.assert_array_equal(out[:, 1], x[:5, 0])
    np.testing.assert_allclose(m.predict(x[:5], dt).increment_m, out * 2.0)


def test_lost_row_on_the_grid_advances_the_clock_but_is_not_fed() -> None:
    m = _CountKernel(20.0)
    x = np.array([[1.0], [np.nan], [3.0], [4.0]])
    dt = np.full(4, 0.05)
    out = m.outputs(x, dt).increment_m
    np.testing.assert_array_equal(out[[0, 2, 3]], [[1.0, 1.0], [2.0, 3.0], [3.0, 4.0]])
    assert np.all(np.isnan(out[1]))
    st = m.stepper()
    np.testing.assert_array_equal(np.array([st.outputs(r, 0.05)[0] for r in x]), out)


# --- LSTM (window 10) --------------------------------------------------------------------------


def test_lstm_has_memory() -> None:
    m = make_lstm(20.0)
    assert (m.window, m.has_memory) == (L, True)


@pytest.mark.parametrize("rate_hz", [20.0, 50.0])
def test_lstm_at_its_training_rate_is_the_kernel(rate_hz: float) -> None:
    m = make_lstm(rate_hz)
    x = rows(np.random.default_rng(8), 30)
    dt = np.full(30, 1.0 / rate_hz)
    kernel = m.kernel_predict(x).increment_m
    assert np.std(kernel) > 0.1
    np.testing.assert_allclose(m.predict(x, dt).increment_m, kernel, rtol=1e-15, atol=0)
    np.testing.assert_allclose(stepper_rows(m, x, dt), kernel, rtol=1e-10, atol=1e-12)


def test_lstm_at_its_training_rate_with_jitter_is_the_kernel_scaled_per_row() -> None:
    m = make_lstm(20.0)
    rng = np.random.default_rng(9)
    x = rows(rng, 40)
    dt = jittered_dt(rng, 40, 0.05, 0.2)
    want = m.kernel_predict(x).increment_m * (dt / 0.05)[:, None]
    got = m.predict(x, dt).increment_m
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_allclose(stepper_rows(m, x, dt), got, rtol=1e-10, atol=1e-12)


def _dt_case(name: str, rng: np.random.Generator, n: int) -> np.ndarray:
    return {
        "50hz": np.full(n, 0.02),
        "100hz": np.full(n, 0.01),
        "10hz": np.full(n, 0.1),
        "50hz_jitter": jittered_dt(rng, n, 0.02, 0.2),
        "13hz_jitter": jittered_dt(rng, n, 1 / 13, 0.2),
        "random": rng.uniform(0.005, 0.1, n),
    }[name]


@pytest.mark.parametrize("case", ["50hz", "100hz", "10hz", "50hz_jitter", "13hz_jitter", "random"])
@pytest.mark.parametrize(
    "nan_rows", [(), (0,), (4, 5, 17)], ids=["no_nan", "nan_first", "nan_rows"]
)
def test_lstm_at_other_rates_equals_the_stepper_row_by_row(
    case: str, nan_rows: tuple[int, ...]
) -> None:
    m = make_lstm(20.0)
    rng = np.random.default_rng(10)
    n = 30
    x = rows(rng, n)
    x[list(nan_rows), 2] = np.nan
    dt = _dt_case(case, rng, n)
    got = m.predict(x, dt).increment_m
    ok = np.isfinite(x).all(axis=1)
    assert np.all(np.isnan(got[~ok])) and np.all(np.isfinite(got[ok]))
    np.testing.assert_allclose(stepper_rows(m, x, dt), got, rtol=1e-10, atol=1e-12, equal_nan=True)


def test_lstm_at_2_5x_the_rate_feeds_its_window_the_grid_rows_only() -> None:
    """An independent reference: the kernel over the rows that fall on the grid, held."""
    m = make_lstm(20.0)
    x = rows(np.random.default_rng(11), 50)
    dt = np.full(50, 0.02)
    feeds = grid_feeds(dt, 0.05)
    assert set(feeds.tolist()) == {0, 1}
    fed = m.kernel_predict(x[feeds == 1]).increment_m
    want = fed[np.cumsum(feeds) - 1] * 0.4
    np.testing.assert_allclose(m.predict(x, dt).increment_m, want, rtol=1e-10, atol=1e-12)


def test_lstm_at_half_the_rate_averages_the_two_instants_each_row_spans() -> None:
    m = make_lstm(20.0)
    x = rows(np.random.default_rng(12), 20)
    dt = np.full(20, 0.1)
    m.check_rate(10.0)  # the lowest rate it serves
    repeated = np.vstack([x[:1], np.repeat(x[1:], 2, axis=0)])  # row 0 once, then each twice
    k = m.kernel_predict(repeated).increment_m
    want = np.vstack([k[:1], 0.5 * (k[1::2] + k[2::2])]) * 2.0
    np.testing.assert_allclose(m.predict(x, dt).increment_m, want, rtol=1e-10, atol=1e-12)


def test_lstm_distance_does_not_depend_on_the_row_rate() -> None:
    m = make_lstm(20.0, seed=3)
    ref = _distance(m, 20.0, 10.0, 0.0)
    assert np.linalg.norm(ref) > 1.0
    for rate, jitter in [(50.0, 0.0), (100.0, 0.0), (50.0, 0.2), (13.0, 0.1)]:
        got = _distance(m, rate, 10.0, jitter)
        np.testing.assert_allclose(got, ref, rtol=0.03, err_msg=f"{rate} Hz, jitter {jitter}")


# --- model files keep rate_hz ----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["dnn", "lstm"])
def test_model_files_keep_rate_hz(kind: str, tmp_path: Path) -> None:
    m = make_dnn(50.0) if kind == "dnn" else make_lstm(100.0)
    path = tmp_path / f"{kind}.npz"
    m.save(path)
    meta, _ = read_model_file(path)
    assert meta["rate_hz"] == m.rate_hz
    loaded = load_model(path)
    assert type(loaded) is type(m)
    assert loaded.rate_hz == m.rate_hz
    x = rows(np.random.default_rng(13), 25)
    dt = np.full(25, 0.02)  # another rate than the LSTM's: the grid must match too
    np.testing.assert_array_equal(loaded.predict(x, dt).increment_m, m.predict(x, dt).increment_m)


@pytest.mark.parametrize("kind", ["dnn", "lstm"])
def test_legacy_file_without_rate_hz_loads_as_20hz(kind: str, tmp_path: Path) -> None:
    m = make_dnn(50.0) if kind == "dnn" else make_lstm(50.0)
    meta, arrays = m.parts()
    del meta["rate_hz"]
    path = tmp_path / "legacy.npz"
    write_model_file(path, kind, meta, arrays)
    assert "rate_hz" not in read_model_file(path)[0]
    loaded = load_model(path)
    assert loaded.rate_hz == LEGACY_RATE_HZ == 20.0
    x = rows(np.random.default_rng(14), 12)
    np.testing.assert_allclose(
        loaded.predict(x, np.full(12, 0.05)).increment_m,
        m.kernel_predict(x).increment_m,
        rtol=1e-15,
    )


@pytest.mark.parametrize("bad", [0, -20.0, "20", None, True])
def test_model_file_with_a_bad_rate_hz_is_refused(bad: object, tmp_path: Path) -> None:
    meta, arrays = make_dnn().parts()
    meta["rate_hz"] = bad
    path = tmp_path / "bad.npz"
    write_model_file(path, "dnn", meta, arrays)
    with pytest.raises(EstimatorError, match="rate_hz"):
        load_model(path)
