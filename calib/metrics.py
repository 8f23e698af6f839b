"""Scores of a position estimate against the reference: the paper's RMSE and R^2, and the
consistency of a reported covariance (NEES, share of errors beyond 1, 2, 3 sigma)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from drivers.errors import EstimatorError
from models.base import FloatArray


def _valid_pairs(est: FloatArray, truth: FloatArray) -> tuple[FloatArray, FloatArray]:
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    if e.shape != t.shape or e.ndim != 2 or e.shape[1] != 2:
        raise EstimatorError(f"est and truth must both be (N, 2), got {e.shape} and {t.shape}")
    valid = np.all(np.isfinite(t), axis=1)
    if not valid.any():
        raise EstimatorError("no reference rows to score against")
    if not np.all(np.isfinite(e[valid])):
        raise EstimatorError("estimate is not finite where the reference exists")
    return e[valid], t[valid]


def rmse(est: FloatArray, truth: FloatArray) -> float:
    """The paper's RMSE (m): ``sqrt(mean_i(dn_i^2 + de_i^2))`` over rows with a reference.

    Raises EstimatorError on shape mismatch, no reference row, or a non-finite estimate.
    """
    e, t = _valid_pairs(est, truth)
    return float(np.sqrt(np.mean(np.sum((e - t) ** 2, axis=1))))


def rmse_pooled(pairs: Iterable[tuple[FloatArray, FloatArray]]) -> float:
    """RMSE (m) over the rows of several trajectories together (each row weighs the same)."""
    sse = 0.0
    n = 0
    for est, truth in pairs:
        e, t = _valid_pairs(est, truth)
        sse += float(np.sum((e - t) ** 2))
        n += e.shape[0]
    if n == 0:
        raise EstimatorError("rmse_pooled: no trajectories")
    return math.sqrt(sse / n)


def r2(est: FloatArray, truth: FloatArray) -> float:
    """R^2 on local metric coordinates: ``1 - SS_res / SS_tot`` over both coordinates.

    ``SS_res = sum_i |est_i - truth_i|^2`` and ``SS_tot = sum_i |truth_i - mean(truth)|^2`` with the
    per-coordinate mean, over rows with a reference. The origin (track start) does not change
    it. Raises EstimatorError as :func:`rmse`, or if the reference does not move (SS_tot = 0).
    """
    e, t = _valid_pairs(est, truth)
    ss_res = float(np.sum((e - t) ** 2))
    ss_tot = float(np.sum((t - t.mean(axis=0)) ** 2))
    if ss_tot <= 0:
        raise EstimatorError("r2: the reference does not move (SS_tot = 0)")
    return 1.0 - ss_res / ss_tot


# --------------------------------------------------------------------------------------------
# Consistency of a reported covariance
# --------------------------------------------------------------------------------------------
#: Share of a 2-D Gaussian beyond Mahalanobis radius k = 1, 2, 3: ``exp(-k^2 / 2)``.
GAUSSIAN_2D_BEYOND: tuple[float, float, float] = (math.exp(-0.5), math.exp(-2.0), math.exp(-4.5))


@dataclass(frozen=True)
class Consistency:
    """How honest a covariance is against the reference (2-D position errors).

    ``rows``: rows scored (reference present); ``mean_nees``: mean of
    ``e_i^T P_i^-1 e_i`` (2 for an honest covariance); ``nees_band_95``: the 95 % band of that
    mean for ``rows`` independent honest samples, ``chi2_{2 rows}(0.025, 0.975) / rows``;
    ``beyond_sigma``: share of rows whose Mahalanobis radius ``sqrt(NEES_i)`` exceeds 1, 2, 3
    (an honest 2-D Gaussian: :data:`GAUSSIAN_2D_BEYOND`, 60.7 / 13.5 / 1.1 %).

    Errors of a navigation filter are correlated in time, so the band (which assumes
    independent rows) is narrower than the spread of the mean over repeated dives: a mean
    outside it is a strong hint, not a proof.
    """

    rows: int
    mean_nees: float
    nees_band_95: tuple[float, float]
    beyond_sigma: tuple[float, float, float]

    @property
    def inside_band(self) -> bool:
        """True if the mean NEES lies inside its 95 % band."""
        lo, hi = self.nees_band_95
        return lo <= self.mean_nees <= hi

    def as_dict(self) -> dict[str, float | int | bool | list[float]]:
        """JSON-serialisable form."""
        return {
            "rows": self.rows,
            "mean_nees": self.mean_nees,
            "nees_band_95": list(self.nees_band_95),
            "inside_band": self.inside_band,
            "beyond_1_sigma": self.beyond_sigma[0],
            "beyond_2_sigma": self.beyond_sigma[1],
            "beyond_3_sigma": self.beyond_sigma[2],
        }


def covariance_from_variances(variance_ne_m2: FloatArray) -> FloatArray:
    """Diagonal covariances (N, 2, 2) from per-axis variances (N, 2) (the engine's form)."""
    v = np.asarray(variance_ne_m2, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        raise EstimatorError(f"per-axis variances must be (N, 2), got {v.shape}")
    out = np.zeros((v.shape[0], 2, 2))
    out[:, 0, 0] = v[:, 0]
    out[:, 1, 1] = v[:, 1]
    return out


def nees(est: FloatArray, covariance: FloatArray, truth: FloatArray) -> FloatArray:
    """Per-row NEES ``e_i^T P_i^-1 e_i`` (N,), ``e_i = est_i - truth_i``; NaN without reference.

    ``covariance`` is (N, 2, 2), or (N, 2) per-axis variances. Raises EstimatorError on a
    shape mismatch, or where a reference exists but the estimate or covariance is not finite
    or the covariance is not positive definite.
    """
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    p = np.asarray(covariance, dtype=np.float64)
    if p.ndim == 2:
        p = covariance_from_variances(p)
    if e.shape != t.shape or e.ndim != 2 or e.shape[1] != 2 or p.shape != (e.shape[0], 2, 2):
        raise EstimatorError(
            f"est, truth (N, 2) and covariance (N, 2, 2) must match, got {e.shape}, {t.shape}, "
            f"{p.shape}"
        )
    out = np.full(e.shape[0], np.nan)
    ok = np.all(np.isfinite(t), axis=1)
    if not (np.all(np.isfinite(e[ok])) and np.all(np.isfinite(p[ok]))):
        raise EstimatorError("estimate or covariance is not finite where the reference exists")
    a, b, d = p[ok, 0, 0], 0.5 * (p[ok, 0, 1] + p[ok, 1, 0]), p[ok, 1, 1]
    det = a * d - b * b
    if not np.all((a > 0) & (det > 0)):
        raise EstimatorError("covariance is not positive definite where the reference exists")
    dn, de = (e[ok] - t[ok]).T
    out[ok] = (d * dn * dn - 2.0 * b * dn * de + a * de * de) / det
    return out


def nees_band(rows: int, dof: int = 2, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` band of the mean of ``rows`` independent chi-square(dof)
    NEES values: ``chi2_{rows dof}((1 -+ p) / 2) / rows``. Raises EstimatorError if rows < 1."""
    from scipy.stats import chi2

    if rows < 1:
        raise EstimatorError("nees_band: need at least one row")
    tail = (1.0 - probability) / 2.0
    k = rows * dof
    return float(chi2.ppf(tail, k) / rows), float(chi2.ppf(1.0 - tail, k) / rows)


def consistency(est: FloatArray, covariance: FloatArray, truth: FloatArray) -> Consistency:
    """:class:`Consistency` of one trajectory's estimates (see :func:`nees`)."""
    return consistency_pooled([(est, covariance, truth)])


def consistency_pooled(
    triples: Iterable[tuple[FloatArray, FloatArray, FloatArray]],
) -> Consistency:
    """:class:`Consistency` over the rows of several trajectories ``(est, covariance, truth)``.

    Raises EstimatorError as :func:`nees`, or if no row has a reference.
    """
    parts = [nees(e, p, t) for e, p, t in triples]
    v = np.concatenate(parts) if parts else np.empty(0)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise EstimatorError("consistency: no reference rows to score against")
    beyond = (float(np.mean(v > 1.0)), float(np.mean(v > 4.0)), float(np.mean(v > 9.0)))
    return Consistency(int(v.size), float(np.mean(v)), nees_band(int(v.size)), beyond)
