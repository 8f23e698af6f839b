"""Numerics shared by the BSsMSLNN fit and the inference model (numpy and :mod:`math` only).

``psi`` is computed here (numpy has none and scipy is not a service dependency); the short-axis
reductions are matmuls because numpy reduces a short trailing axis slowly.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError
from models.base import FloatArray

#: An array of any float dtype (the float32 training passes).
AnyArray = npt.NDArray[np.floating[Any]]
ArrayT = TypeVar("ArrayT", bound=AnyArray)
LN_2PI = math.log(2.0 * math.pi)


def digamma(x: FloatArray) -> FloatArray:
    """psi(x) = d ln Gamma(x) / dx for x > 0, elementwise, to about 1e-15 relative.

    Recurrence psi(x) = psi(x + 1) - 1/x up to x >= 10, then the asymptotic series.
    """
    v = np.array(x, dtype=np.float64, copy=True)
    if not np.all(v > 0.0):
        raise EstimatorError("digamma needs x > 0")
    out = np.zeros_like(v)
    small = v < 10.0
    while np.any(small):
        out[small] -= 1.0 / v[small]
        v[small] += 1.0
        small = v < 10.0
    inv2 = 1.0 / (v * v)
    series = inv2 * (
        1 / 12
        - inv2
        * (
            1 / 120
            - inv2
            * (1 / 252 - inv2 * (1 / 240 - inv2 * (1 / 132 - inv2 * (691 / 32760 - inv2 / 12))))
        )
    )
    out += np.log(v) - 0.5 / v - series
    return out


def lgamma(x: FloatArray) -> FloatArray:
    """ln Gamma(x) elementwise (small arrays only: one :func:`math.lgamma` call per entry)."""
    flat = np.asarray(x, dtype=np.float64).ravel()
    return np.array([math.lgamma(float(v)) for v in flat], dtype=np.float64).reshape(np.shape(x))


def ln_mvgamma(a: FloatArray, dim: int) -> FloatArray:
    """ln Gamma_D(a), the multivariate gamma function, for each entry of ``a``."""
    i = np.arange(1, dim + 1, dtype=np.float64)
    terms = lgamma(np.asarray(a, dtype=np.float64)[..., None] + (1.0 - i) / 2.0)
    return np.asarray(dim * (dim - 1) / 4.0 * math.log(math.pi) + terms.sum(axis=-1))


def logsumexp(a: FloatArray) -> FloatArray:
    """ln sum_k exp(a_nk) over the columns of (N, K) ``a``, stable for any magnitude."""
    top = a[:, 0].copy()
    for col in range(1, a.shape[1]):  # K column passes: far faster than a short-axis max
        np.maximum(top, a[:, col], out=top)
    e = np.exp(a - top[:, None])
    return np.asarray(top + np.log(e @ np.ones(a.shape[1])))


def group_matrix(groups: int, size: int) -> FloatArray:
    """(G*M, G) 0/1 matrix: ``a @ it`` sums each block of M consecutive columns of ``a``.

    A matmul is much faster than numpy's reduction over a short trailing axis.
    """
    return np.asarray(np.kron(np.eye(groups), np.ones((size, 1))), dtype=np.float64)


def sigmoid(a: ArrayT) -> ArrayT:
    """1 / (1 + exp(-a)), computed in place on ``a`` (exp overflow gives the exact limit 0)."""
    with np.errstate(over="ignore"):
        np.negative(a, out=a)
        np.exp(a, out=a)
    np.add(a, 1.0, out=a)
    np.reciprocal(a, out=a)
    return a


def block_diag_w2(w2: FloatArray) -> FloatArray:
    """(K, J, H) output weights -> (K*H, K*J) block-diagonal matrix, so all experts share a matmul."""
    k, j, h = w2.shape
    out = np.zeros((k * h, k * j))
    for i in range(k):
        out[i * h : (i + 1) * h, i * j : (i + 1) * j] = w2[i].T
    return out
