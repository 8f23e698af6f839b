"""Consistency metrics (calib.metrics): NEES, its 95 % band, shares beyond 1, 2, 3 sigma."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.metrics import (
    GAUSSIAN_2D_BEYOND,
    consistency,
    consistency_pooled,
    covariance_from_variances,
    nees,
    nees_band,
)
from drivers.errors import EstimatorError


def _random_covariances(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random SPD 2x2 covariances: rotated diagonal with sigmas 0.05..3 m."""
    sig = rng.uniform(0.05, 3.0, (n, 2))
    ang = rng.uniform(0, math.pi, n)
    c, s = np.cos(ang), np.sin(ang)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return np.einsum("nij,nj,nkj->nik", rot, sig**2, rot)


def _draw(rng: np.random.Generator, cov: np.ndarray) -> np.ndarray:
    chol = np.linalg.cholesky(cov)
    return np.einsum("nij,nj->ni", chol, rng.standard_normal((cov.shape[0], 2)))


def test_honest_gaussian_is_consistent() -> None:
    rng = np.random.default_rng(11)
    n = 40_000
    cov = _random_covariances(rng, n)
    truth = rng.uniform(-100, 100, (n, 2))
    est = truth + _draw(rng, cov)
    c = consistency(est, cov, truth)
    assert c.rows == n
    assert c.inside_band
    assert c.mean_nees == pytest.approx(2.0, abs=0.05)
    for got, want in zip(c.beyond_sigma, GAUSSIAN_2D_BEYOND, strict=True):
        # binomial standard error sqrt(p (1 - p) / n) <= 0.0025; allow 4 of them
        assert got == pytest.approx(want, abs=0.01)
    assert GAUSSIAN_2D_BEYOND[2] == pytest.approx(0.0111, abs=1e-4)


def test_overconfident_and_underconfident_covariances_fail() -> None:
    rng = np.random.default_rng(12)
    n = 20_000
    cov = _random_covariances(rng, n)
    truth = np.zeros((n, 2))
    est = _draw(rng, cov)
    over = consistency(est, cov / 4.0, truth)  # claims half the true sigma
    assert over.mean_nees == pytest.approx(8.0, rel=0.05)
    assert not over.inside_band
    assert over.beyond_sigma[2] > 0.2
    under = consistency(est, cov * 4.0, truth)
    assert under.mean_nees == pytest.approx(0.5, rel=0.05)
    assert not under.inside_band
    assert under.beyond_sigma[2] < 1e-3


def test_nees_matches_definition_and_skips_rows_without_reference() -> None:
    rng = np.random.default_rng(3)
    cov = _random_covariances(rng, 50)
    est = rng.normal(size=(50, 2))
    truth = rng.normal(size=(50, 2))
    truth[[4, 9]] = np.nan
    got = nees(est, cov, truth)
    assert np.isnan(got[4]) and np.isnan(got[9])
    for i in (0, 7, 49):
        e = est[i] - truth[i]
        assert got[i] == pytest.approx(float(e @ np.linalg.solve(cov[i], e)), rel=1e-12)
    # NaN estimates where there is no reference are fine; per-axis variances are accepted
    est[4] = np.nan
    var = np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1)
    diag = nees(est, var, truth)
    assert np.allclose(
        diag[~np.isnan(diag)], nees(est, covariance_from_variances(var), truth)[~np.isnan(diag)]
    )


def test_band_is_the_chi_square_band_of_the_mean() -> None:
    lo, hi = nees_band(1)
    assert lo == pytest.approx(0.0506, abs=1e-3) and hi == pytest.approx(7.378, abs=1e-3)
    lo, hi = nees_band(10_000)
    assert lo < 2.0 < hi and hi - lo == pytest.approx(2 * 1.96 * math.sqrt(4 / 10_000), rel=0.02)


def test_pooled_equals_concatenated() -> None:
    rng = np.random.default_rng(5)
    cov = _random_covariances(rng, 300)
    truth = np.zeros((300, 2))
    est = _draw(rng, cov)
    whole = consistency(est, cov, truth)
    parts = consistency_pooled(
        [(est[:100], cov[:100], truth[:100]), (est[100:], cov[100:], truth[100:])]
    )
    assert parts == whole


@pytest.mark.parametrize(
    "case",
    ["shape", "nan_est", "not_pd", "no_rows"],
)
def test_bad_input_raises(case: str) -> None:
    est = np.zeros((5, 2))
    truth = np.zeros((5, 2))
    cov = np.repeat(np.eye(2)[None], 5, axis=0)
    if case == "shape":
        with pytest.raises(EstimatorError, match="must match"):
            nees(est, cov[:4], truth)
    elif case == "nan_est":
        est[2, 0] = np.nan
        with pytest.raises(EstimatorError, match="not finite"):
            nees(est, cov, truth)
    elif case == "not_pd":
        cov[1] = [[1.0, 2.0], [2.0, 1.0]]
        with pytest.raises(EstimatorError, match="positive definite"):
            nees(est, cov, truth)
    else:
        with pytest.raises(EstimatorError, match="no reference"):
            consistency(est, cov, np.full((5, 2), np.nan))
