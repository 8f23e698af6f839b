"""Differential evolution over a bounded parameter vector: the one search every fit uses.

A thin wrapper of :func:`scipy.optimize.differential_evolution` so that alpha/beta, the adaptive
weight's noise scales and the EKF's noise are searched the same way (seeded, bounded, the same
stopping rule), and the choice of ``updating`` follows the number of workers in one place.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import differential_evolution

from models.base import FloatArray


@dataclass(frozen=True)
class SearchResult:
    """The best parameter vector found and how many objective evaluations it took."""

    x: FloatArray
    n_evals: int


def run_de(
    objective: Callable[[FloatArray], float | FloatArray],
    bounds: Sequence[tuple[float, float]],
    *,
    seed: int,
    maxiter: int,
    popsize: int,
    tol: float,
    polish: bool = True,
    workers: int = 1,
    vectorized: bool = False,
) -> SearchResult:
    """Minimise ``objective`` over ``bounds`` (seeded; picklable objective when workers > 1).

    ``vectorized``: the objective takes a whole generation, (parameters, S) -> (S,), and is
    evaluated once per generation (SciPy's ``vectorized``; updating is then deferred).
    """
    if vectorized:
        workers = 1
    res = differential_evolution(
        objective,
        list(bounds),
        rng=seed,
        maxiter=maxiter,
        popsize=popsize,
        tol=tol,
        polish=polish,
        workers=workers,
        updating="deferred" if workers != 1 or vectorized else "immediate",
        vectorized=vectorized,
    )
    return SearchResult(np.asarray(res.x, dtype=np.float64), int(res.nfev))
