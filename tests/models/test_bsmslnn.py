"""BSsMSLNN: VB algebra (against scipy and Monte Carlo), ELBO monotonicity, behaviour on synthetic
piecewise data, semi-supervised gates, pruning, predictive variance, protocol and model files,
the training settings, and the split between the fit and the inference model."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import special, stats

from drivers.errors import EstimatorError
from models import bsmslnn as bs
from models.base import PropagationModel, Stepper
from models.bsmslnn import fit, state
from models.bsmslnn.model import ARRAY_NAMES
from models.registry import load_model

D = 12
NAMES = tuple(f"f{i}_u" for i in range(D))
N_PER = 300


def two_clusters(seed: int = 0, n: int = N_PER) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Two input clusters (x0 = +5 / -5) with different linear maps, noise std 0.05."""
    rng = np.random.default_rng(seed)
    xa = rng.normal(0.0, 1.0, (n, D))
    xa[:, 0] += 5.0
    xb = rng.normal(0.0, 1.0, (n, D))
    xb[:, 0] -= 5.0
    a = rng.normal(0.0, 1.0, (D, 2))
    b = rng.normal(0.0, 1.0, (D, 2))
    ya = 0.3 * xa @ a + 0.05 * rng.normal(size=(n, 2))
    yb = 0.3 * xb @ b + 0.05 * rng.normal(size=(n, 2))
    return [xa, xb], [ya, yb]


def rmse(model: bs.BsmslnnModel, xs: list[np.ndarray], ys: list[np.ndarray]) -> float:
    pred = model.kernel_predict(np.vstack(xs)).increment_m
    return float(np.sqrt(np.mean((pred - np.vstack(ys)) ** 2)))


@pytest.fixture(scope="module")
def data() -> tuple[list[np.ndarray], list[np.ndarray]]:
    return two_clusters()


@pytest.fixture(scope="module")
def mixture(data: tuple[list[np.ndarray], list[np.ndarray]]) -> bs.BsmslnnModel:
    return bs.train_bsmslnn(data[0], data[1], NAMES, max_iter=100, seed=0)


@pytest.fixture(scope="module")
def traced(data: tuple[list[np.ndarray], list[np.ndarray]]) -> bs.BsmslnnModel:
    """The same fit as ``mixture``, with the ELBO recorded after every sub-step."""
    settings = bs.TrainingSettings(max_iter=100, seed=0, trace_elbo_steps=True)
    return bs.train_bsmslnn(data[0], data[1], NAMES, settings=settings)


# --------------------------------------------------------------------------- algebra


def test_digamma_matches_scipy() -> None:
    v = np.concatenate([np.logspace(-7, 5, 80), [0.5, 1.0, 2.5, 9.999, 10.0, 10.001]])
    np.testing.assert_allclose(bs.digamma(v), special.digamma(v), rtol=1e-13, atol=0)
    with pytest.raises(EstimatorError):
        bs.digamma(np.array([0.0]))


def _small_state(
    seed: int = 0, k: int = 2, d: int = 3, n: int = 200, n_lab: int = 160
) -> state.VbState:
    """A VB state after one full sweep, with priors far from the defaults (so they matter) and
    the last ``n - n_lab`` rows unlabelled (weight 0.5)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    x[: n // 2, 0] += 3.0
    y = rng.normal(size=(n_lab, 2))
    r = fit.kmeans_labels(x, k, rng)
    experts = fit.init_experts(x[:n_lab], y, r[:n_lab], 5, rng)
    weight = np.where(np.arange(n) < n_lab, 1.0, 0.5)
    st = state.VbState(x, y, weight, r, experts, bs.Priors(a0=0.5, beta0=0.3, c0=2.0, d0=1.5))
    st.refresh_residuals()
    st.update_dirichlet()
    st.update_gauss_wishart()
    st.update_gamma()
    return st


def _one_expert(st: state.VbState, k: int) -> state.VbState:
    """A view of expert k's q alone (for per-expert KL checks)."""
    one = _small_state()
    for name in ("alpha", "beta", "m", "w_inv", "nu", "c", "d"):
        setattr(one, name, getattr(st, name)[[k]])
    return one


def test_kl_terms_match_monte_carlo() -> None:
    st = _small_state()
    rng = np.random.default_rng(5)
    n_mc = 40_000
    d = st.dim
    # Gauss-Wishart: Lambda ~ W(W_k, nu_k), mu | Lambda ~ N(m_k, (beta_k Lambda)^-1).
    k = 0
    w_k = np.linalg.inv(st.w_inv[k])
    lam = stats.wishart(df=st.nu[k], scale=w_k).rvs(n_mc, random_state=rng)
    chol_cov = np.linalg.cholesky(np.linalg.inv(st.beta[k] * lam))
    mu = st.m[k] + np.einsum("sij,sj->si", chol_cov, rng.normal(size=(n_mc, d)))
    _, logdet = np.linalg.slogdet(lam)

    def ln_normal(beta: float, mean: np.ndarray) -> np.ndarray:
        diff = mu - mean
        quad = np.einsum("si,sij,sj->s", diff, lam, diff)
        return 0.5 * (d * math.log(beta) + logdet - d * math.log(2 * math.pi) - beta * quad)

    def ln_wishart(scale: np.ndarray, nu: float) -> np.ndarray:
        # scipy's own logpdf loops in Python; this is its textbook form, vectorised.
        trace = np.einsum("ij,sji->s", np.linalg.inv(scale), lam)
        return (
            -nu / 2 * np.linalg.slogdet(scale)[1]
            - nu * d / 2 * math.log(2)
            - special.multigammaln(nu / 2, d)
            + (nu - d - 1) / 2 * logdet
            - trace / 2
        )

    np.testing.assert_allclose(
        ln_wishart(w_k, st.nu[k])[:3],
        stats.wishart(df=st.nu[k], scale=w_k).logpdf(np.moveaxis(lam[:3], 0, -1)),
    )
    ln_q = ln_wishart(w_k, st.nu[k]) + ln_normal(st.beta[k], st.m[k])
    ln_p = ln_wishart(np.eye(d) / st.nu0, st.nu0) + ln_normal(st.priors.beta0, np.zeros(d))
    diff = ln_q - ln_p
    assert abs(_one_expert(st, k).kl_gauss_wishart() - diff.mean()) < 5 * diff.std() / math.sqrt(
        n_mc
    )

    # E[ln N(x | mu, Lambda)] for one row, the cached lx.
    x0 = st.x[0] - mu
    lnn = 0.5 * (logdet - d * math.log(2 * math.pi) - np.einsum("si,sij,sj->s", x0, lam, x0))
    assert abs(st.lx[0, k] - lnn.mean()) < 5 * lnn.std() / math.sqrt(n_mc)

    # Gamma and Dirichlet against scipy's densities.
    c, rate = st.c[0, 0], st.d[0, 0]
    tau = stats.gamma(a=c, scale=1 / rate).rvs(n_mc, random_state=rng)
    diff = stats.gamma(a=c, scale=1 / rate).logpdf(tau) - stats.gamma(a=2.0, scale=1 / 1.5).logpdf(
        tau
    )
    one = _one_expert(st, 0)
    one.c, one.d = st.c[:1, :1], st.d[:1, :1]
    assert abs(one.kl_gamma() - diff.mean()) < 5 * diff.std() / math.sqrt(n_mc)
    pis = stats.dirichlet(st.alpha).rvs(n_mc, random_state=rng).T
    diff = stats.dirichlet(st.alpha).logpdf(pis) - stats.dirichlet([0.5, 0.5]).logpdf(pis)
    assert abs(st.kl_dirichlet() - diff.mean()) < 5 * diff.std() / math.sqrt(n_mc)


def test_vb_updates_are_maximisers() -> None:
    """After a sweep, nudging any q parameter either way lowers the ELBO (a stationary maximum)."""
    st = _small_state(seed=1)
    st.update_responsibilities()
    st.update_dirichlet()
    st.update_gauss_wishart()
    st.update_gamma()
    best = st.elbo()
    rng = np.random.default_rng(2)
    for name in ("alpha", "beta", "m", "w_inv", "nu", "c", "d"):
        base = getattr(st, name).copy()
        direction = rng.normal(size=base.shape)
        if name == "w_inv":
            direction = direction + np.transpose(direction, (0, 2, 1))
        for sign in (1.0, -1.0):
            setattr(st, name, base + sign * 1e-3 * direction * np.abs(base).max())
            st.refresh_expectations()
            assert st.elbo() < best, name
        setattr(st, name, base)
    st.refresh_expectations()
    assert st.elbo() == pytest.approx(best, rel=1e-12)


def test_expert_gradients_match_finite_differences() -> None:
    rng = np.random.default_rng(3)
    k, h, d, n = 2, 4, 3, 7
    p = {
        "w1": rng.normal(size=(k, h, d)),
        "b1": rng.normal(size=(k, h)),
        "w2": rng.normal(size=(k, 2, h)),
        "b2": rng.normal(size=(k, 2)),
    }
    x = rng.normal(size=(n, d))
    coef = rng.normal(size=(n, k * 2))  # loss = sum(coef * f)

    def loss(q: dict[str, np.ndarray]) -> float:
        _, f = state.ExpertPass(q, dtype=np.float64).forward(x)
        return float((coef * f.reshape(n, -1)).sum())

    net = state.ExpertPass(p, dtype=np.float64)
    hid, _ = net.forward(x)
    grads = net.backward(x, hid, coef)
    eps = 1e-6
    for name, value in p.items():
        numeric = np.zeros_like(value)
        for idx in np.ndindex(value.shape):
            plus = {kk: vv.copy() for kk, vv in p.items()}
            minus = {kk: vv.copy() for kk, vv in p.items()}
            plus[name][idx] += eps
            minus[name][idx] -= eps
            numeric[idx] = (loss(plus) - loss(minus)) / (2 * eps)
        np.testing.assert_allclose(grads[name], numeric, rtol=1e-6, atol=1e-8, err_msg=name)


# --------------------------------------------------------------------------- ELBO


def test_elbo_never_decreases_in_vb_steps(traced: bs.BsmslnnModel) -> None:
    mixture = traced
    steps = mixture.elbo_steps
    assert steps.shape == (mixture.n_iter, len(bs.ELBO_STEP_NAMES))
    gain = np.diff(steps[:, :5], axis=1)  # responsibilities, Dirichlet, Gauss-Wishart, Gamma
    assert np.all(gain >= -1e-8 * np.abs(steps[:, :4]))
    np.testing.assert_array_equal(mixture.elbo_history, steps[:, -1])
    assert mixture.elbo_history[-1] > mixture.elbo_history[0]
    # The closing VB sweep (after the last expert step) cannot lower it either.
    assert mixture.experts_history[-1] == mixture.experts_history[-2]
    assert mixture.elbo_final >= mixture.elbo_history[-1] - 1e-8 * abs(mixture.elbo_history[-1])
    assert mixture.gate_counts.sum() == pytest.approx(2 * N_PER, rel=1e-9)


def test_elbo_is_monotone_with_experts_held_fixed(
    data: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    """With no Adam steps every sub-step is exact VB, so the whole sequence is non-decreasing
    except across a pruning (which changes the model)."""
    model = bs.train_bsmslnn(
        data[0], data[1], NAMES, adam_steps=0, max_iter=40, tol=0.0, seed=1, trace_elbo_steps=True
    )
    seq = model.elbo_steps
    hist = model.experts_history
    started_with = np.concatenate([[3], hist[:-1]])
    for t in range(seq.shape[0]):
        assert np.all(np.diff(seq[t]) >= -1e-8 * np.abs(seq[t, :-1])), t
        if t > 0 and hist[t - 1] == started_with[t - 1]:  # no pruning at the end of t-1
            assert seq[t, 0] == pytest.approx(seq[t - 1, -1], rel=1e-12)
    assert seq[-1, -1] > seq[0, 0]


# --------------------------------------------------------------------------- behaviour


def test_mixture_beats_one_expert_and_gates_follow_clusters(
    data: tuple[list[np.ndarray], list[np.ndarray]], mixture: bs.BsmslnnModel
) -> None:
    single = bs.train_bsmslnn(data[0], data[1], NAMES, n_experts=1, max_iter=100, seed=0)
    assert rmse(mixture, *data) < 0.8 * rmse(single, *data)
    winner_a = mixture.gates(data[0][0]).argmax(axis=1)
    winner_b = mixture.gates(data[0][1]).argmax(axis=1)
    top_a = np.bincount(winner_a).argmax()
    top_b = np.bincount(winner_b).argmax()
    assert top_a != top_b
    assert np.mean(winner_a == top_a) > 0.98 and np.mean(winner_b == top_b) > 0.98
    np.testing.assert_allclose(mixture.gates(np.vstack(data[0])).sum(axis=1), 1.0, rtol=1e-12)


@pytest.mark.slow
def test_unneeded_experts_are_pruned() -> None:
    """K=3 on one Gaussian cluster with one linear map: the small Dirichlet a0 lets two die."""
    rng = np.random.default_rng(100)
    x = rng.normal(size=(600, D))
    y = 0.5 * x @ rng.normal(size=(D, 2)) + 0.05 * rng.normal(size=(600, 2))
    model = bs.train_bsmslnn([x], [y], NAMES, n_experts=3, max_iter=150, seed=0)
    hist = model.experts_history
    assert hist[0] == 3 and model.n_experts == 1 and hist[-1] == 1
    assert np.all(np.diff(hist) <= 0)
    assert model.gate_counts.sum() == pytest.approx(600, rel=1e-9)


def test_unlabelled_rows_reach_only_the_gates(
    data: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    rng = np.random.default_rng(7)
    extra = rng.normal(size=(300, D))
    extra[:, 0] += 5.0
    extra[:, 1] += 2.0  # shifts the +5 cluster's gate
    kw: dict[str, Any] = {"max_iter": 30, "seed": 0, "lambda_u": 0.5, "n_experts": 2}
    n_lab = 2 * N_PER
    plain = bs.train_bsmslnn(data[0], data[1], NAMES, **kw)
    semi = bs.train_bsmslnn(data[0], data[1], NAMES, unlabelled_x=[extra], **kw)
    assert semi.n_experts == plain.n_experts
    # Gates count labelled rows plus lambda_u per unlabelled row; q(tau) and the experts only labelled.
    assert semi.gate_counts.sum() == pytest.approx(n_lab + 0.5 * 300, rel=1e-9)
    assert semi.noise_counts.sum() == pytest.approx(n_lab, rel=1e-9)
    assert plain.gate_counts.sum() == pytest.approx(n_lab, rel=1e-9)
    assert np.abs(semi.gate_means - plain.gate_means).max() > 0.1
    # With one expert the responsibilities are all 1, so the expert and its noise cannot see
    # the unlabelled rows at all: identical experts and predictions, different gate statistics.
    kw["n_experts"] = 1
    one = bs.train_bsmslnn(data[0], data[1], NAMES, **kw)
    one_semi = bs.train_bsmslnn(data[0], data[1], NAMES, unlabelled_x=[extra], **kw)
    x = np.vstack(data[0])
    np.testing.assert_array_equal(
        one.kernel_predict(x).increment_m, one_semi.kernel_predict(x).increment_m
    )
    np.testing.assert_array_equal(one.noise_variance_m2, one_semi.noise_variance_m2)
    assert np.abs(one.gate_means - one_semi.gate_means).max() > 0.1


def test_variance_grows_where_gates_are_unsure(
    data: tuple[list[np.ndarray], list[np.ndarray]], mixture: bs.BsmslnnModel
) -> None:
    """Between the clusters (no data, gates split, experts disagree) the variance is far larger
    than at the data. Beyond a single cluster it is only that expert's noise: no weight
    uncertainty is modelled (point-estimate experts), so it does not grow there."""
    near = mixture.kernel_predict(np.vstack(data[0])).variance_m2
    assert near is not None
    rng = np.random.default_rng(11)
    gap = rng.normal(size=(200, D))
    gap[:, 0] = 0.0
    between = mixture.kernel_predict(gap).variance_m2
    assert between is not None
    assert np.median(between.sum(axis=1)) > 20 * np.median(near.sum(axis=1))
    beyond = np.zeros((1, D))
    beyond[0, 0] = 25.0
    k = int(mixture.gates(beyond).argmax())
    var_beyond = mixture.kernel_predict(beyond).variance_m2
    assert var_beyond is not None
    np.testing.assert_allclose(var_beyond[0], mixture.noise_variance_m2[k], rtol=1e-6)
    assert np.all(near > 0)


# --------------------------------------------------------------------------- protocol and files


def test_protocol_and_stepper_matches_predict(
    data: tuple[list[np.ndarray], list[np.ndarray]], mixture: bs.BsmslnnModel
) -> None:
    assert isinstance(mixture, PropagationModel)
    assert mixture.kind == "bsmslnn" and mixture.window == 1 and mixture.feature_names == NAMES
    x = data[0][0][:150]
    dt = np.full(len(x), 1.0 / mixture.rate_hz)
    pred = mixture.predict(x, dt)
    kernel = mixture.kernel_predict(x)
    np.testing.assert_allclose(pred.increment_m, kernel.increment_m, rtol=1e-12)
    assert pred.variance_m2 is not None
    stepper = mixture.stepper()
    assert isinstance(stepper, Stepper)
    rows = [stepper.step(row, d) for row, d in zip(x, dt, strict=True)]
    np.testing.assert_allclose(
        np.array([r[0] for r in rows]), pred.increment_m, rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(
        np.array([r[1] for r in rows]), pred.variance_m2, rtol=1e-12, atol=1e-18
    )


def test_single_row_kernel_equals_the_batch_kernel(
    data: tuple[list[np.ndarray], list[np.ndarray]], mixture: bs.BsmslnnModel
) -> None:
    """The stepper's one-row kernel (1-D arrays, its own buffers) against the batch kernel:
    within 1e-12 relative on rows of both clusters, between them and far outside (where the
    hidden units saturate and exp(-a) overflows), and the arrays it returns are its caller's."""
    rng = np.random.default_rng(3)
    x = np.vstack(
        [
            data[0][0][:100],
            data[0][1][:100],
            rng.normal(0.0, 3.0, (100, D)),
            rng.normal(0.0, 1.0, (50, D)) * 1e4,  # saturated hidden units
        ]
    )
    batch = mixture.kernel_predict(x)
    assert batch.variance_m2 is not None
    kernel = mixture.kernel_stepper()
    steps = [kernel.step(row) for row in x]
    inc = np.array([s[0] for s in steps])
    var = np.array([s[1] for s in steps])
    np.testing.assert_allclose(inc, batch.increment_m, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(var, batch.variance_m2, rtol=1e-12, atol=1e-300)
    assert np.all(np.isfinite(var)) and np.all(var > 0.0)
    first = kernel.step(x[0])
    kernel.step(x[-1])  # a later step must not change what an earlier one returned
    np.testing.assert_array_equal(first[0], steps[0][0])
    np.testing.assert_array_equal(first[1], steps[0][1])
    bad = x[0].copy()
    bad[3] = np.nan
    with pytest.raises(EstimatorError, match="non-finite"):
        kernel.step(bad)
    with pytest.raises(EstimatorError, match="row"):
        kernel.step(x[:2])


def test_save_and_load_round_trip(
    tmp_path: Path, data: tuple[list[np.ndarray], list[np.ndarray]], traced: bs.BsmslnnModel
) -> None:
    mixture = traced
    path = tmp_path / "m.npz"
    mixture.save(path)
    loaded = load_model(path)
    assert isinstance(loaded, bs.BsmslnnModel)
    assert loaded.kind == "bsmslnn" and loaded.feature_names == NAMES and loaded.window == 1
    assert loaded.rate_hz == mixture.rate_hz == 20.0
    x = np.vstack(data[0])
    a, b = mixture.kernel_predict(x), loaded.kernel_predict(x)
    np.testing.assert_array_equal(a.increment_m, b.increment_m)
    assert a.variance_m2 is not None and b.variance_m2 is not None
    np.testing.assert_array_equal(a.variance_m2, b.variance_m2)
    np.testing.assert_array_equal(loaded.elbo_steps, mixture.elbo_steps)
    assert loaded.settings == mixture.settings and loaded.converged == mixture.converged


def test_malformed_model_parts_raise(mixture: bs.BsmslnnModel, tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    mixture.save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
    meta = {"feature_names": list(NAMES), "settings": mixture.settings, "converged": False}
    bs.load_parts(meta, arrays)  # well formed
    with pytest.raises(EstimatorError):
        bs.load_parts(meta, {k: v for k, v in arrays.items() if k != "alpha"})
    with pytest.raises(EstimatorError):
        bs.load_parts({**meta, "feature_names": list(NAMES[:-1])}, arrays)
    with pytest.raises(EstimatorError):
        bs.load_parts({"settings": {}}, arrays)


def test_wrong_inputs_raise(
    data: tuple[list[np.ndarray], list[np.ndarray]], mixture: bs.BsmslnnModel
) -> None:
    x, y = data
    with pytest.raises(EstimatorError):
        mixture.kernel_predict(np.zeros((4, D + 1)))
    with pytest.raises(EstimatorError):
        mixture.kernel_predict(np.zeros(D))
    with pytest.raises(EstimatorError):
        mixture.stepper().step(np.zeros(D - 1), 0.05)
    bad = np.zeros((2, D))
    bad[1, 3] = np.nan
    with pytest.raises(EstimatorError):
        mixture.kernel_predict(bad)
    with pytest.raises(EstimatorError):
        bs.train_bsmslnn(x, y, NAMES[:-1], max_iter=1)
    with pytest.raises(EstimatorError):
        bs.train_bsmslnn(x, y, NAMES, unlabelled_x=[np.zeros((5, D + 1))], max_iter=1)
    with pytest.raises(EstimatorError):
        bs.train_bsmslnn(x, [y[0], y[1][:-1]], NAMES, max_iter=1)
    with pytest.raises(EstimatorError):
        bs.train_bsmslnn(x, y, NAMES, lambda_u=0.0, max_iter=1)
    with pytest.raises(EstimatorError):
        bs.train_bsmslnn([], [], NAMES)


def test_deterministic_for_a_seed(data: tuple[list[np.ndarray], list[np.ndarray]]) -> None:
    x = np.vstack(data[0])
    runs = [bs.train_bsmslnn(data[0], data[1], NAMES, max_iter=12, seed=s) for s in (4, 4, 5)]
    np.testing.assert_array_equal(runs[0].elbo_history, runs[1].elbo_history)
    np.testing.assert_array_equal(
        runs[0].kernel_predict(x).increment_m, runs[1].kernel_predict(x).increment_m
    )
    assert not np.array_equal(runs[0].elbo_history, runs[2].elbo_history)


def test_progress_bar_shows_the_elbo(
    data: tuple[list[np.ndarray], list[np.ndarray]], capsys: pytest.CaptureFixture[str]
) -> None:
    bs.train_bsmslnn(data[0], data[1], NAMES, max_iter=2, progress=True)
    assert "elbo=" in capsys.readouterr().err


# --------------------------------------------------------------------------- settings and shape


def test_tracing_the_elbo_changes_nothing_but_the_trace(
    mixture: bs.BsmslnnModel, traced: bs.BsmslnnModel
) -> None:
    """The ELBO only observes the state: the traced fit is the untraced one bit for bit."""
    plain_arrays, traced_arrays = mixture.parts()[1], traced.parts()[1]
    for name in ARRAY_NAMES:
        if name != "elbo_steps":
            assert plain_arrays[name].tobytes() == traced_arrays[name].tobytes(), name
    assert mixture.settings == traced.settings and mixture.converged == traced.converged
    assert mixture.elbo_steps.shape == (0, len(bs.ELBO_STEP_NAMES))
    np.testing.assert_array_equal(traced.elbo_steps[:, -1], mixture.elbo_history)


@pytest.mark.parametrize(("trace", "per_iteration"), [(False, 1), (True, 6)])
def test_the_elbo_is_evaluated_once_per_iteration(
    data: tuple[list[np.ndarray], list[np.ndarray]],
    monkeypatch: pytest.MonkeyPatch,
    trace: bool,
    per_iteration: int,
) -> None:
    calls = []
    elbo = state.VbState.elbo

    def counted(self: state.VbState) -> float:
        calls.append(1)
        return elbo(self)

    monkeypatch.setattr(state.VbState, "elbo", counted)
    model = bs.train_bsmslnn(
        data[0], data[1], NAMES, max_iter=4, tol=0.0, seed=0, trace_elbo_steps=trace
    )
    assert model.n_iter == 4
    assert len(calls) == 4 * per_iteration + 1  # and one after the closing VB sweep


def test_settings_object_and_keyword_overrides_are_one_path(
    data: tuple[list[np.ndarray], list[np.ndarray]],
) -> None:
    by_settings = bs.train_bsmslnn(
        data[0], data[1], NAMES, settings=bs.TrainingSettings(max_iter=6, seed=2, hidden=7)
    )
    by_keywords = bs.train_bsmslnn(data[0], data[1], NAMES, max_iter=6, seed=2, hidden=7)
    mixed = bs.train_bsmslnn(
        data[0], data[1], NAMES, settings=bs.TrainingSettings(max_iter=6, hidden=7), seed=2
    )
    for other in (by_keywords, mixed):
        for name in ARRAY_NAMES:
            np.testing.assert_array_equal(by_settings.parts()[1][name], other.parts()[1][name])
        assert other.settings == by_settings.settings
    assert by_settings.settings["hidden"] == 7 and by_settings.n_iter == 6


def test_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(EstimatorError, match="lambda_u"):
        bs.TrainingSettings(lambda_u=1.5)
    with pytest.raises(EstimatorError, match=">= 1"):
        bs.TrainingSettings(n_experts=0)
    with pytest.raises(EstimatorError, match="lr > 0"):
        bs.TrainingSettings(lr=0.0)
    with pytest.raises(EstimatorError, match=r"unknown BSsMSLNN training setting.*max_iters"):
        bs.TrainingSettings().with_overrides({"max_iters": 3})
    with pytest.raises(EstimatorError, match="max_iters"):
        bs.train_bsmslnn([np.zeros((4, D))], [np.zeros((4, 2))], NAMES, max_iters=3)
    assert bs.TrainingSettings().with_overrides({"priors": None}).priors == bs.Priors()


def test_the_inference_model_loads_without_the_training_code(
    mixture: bs.BsmslnnModel, tmp_path: Path
) -> None:
    """What the service does (read a model file, predict) imports neither the fit nor the
    variational state; the package still serves ``train_bsmslnn`` when asked for it."""
    path = tmp_path / "m.npz"
    mixture.save(path)
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from models.registry import load_model\n"
        f"m = load_model({str(path)!r})\n"
        f"m.kernel_predict(np.zeros((3, {D})))\n"
        "loaded = sorted(n for n in sys.modules if n.startswith('models.bsmslnn'))\n"
        "import models.bsmslnn\n"
        "models.bsmslnn.train_bsmslnn\n"
        "print(loaded, 'models.bsmslnn.fit' in sys.modules)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 0, r.stderr
    loaded, fit_after = r.stdout.strip().rsplit(" ", 1)
    assert "fit" not in loaded and "state" not in loaded and "models.bsmslnn.model" in loaded
    assert fit_after == "True"
