"""Drive an online estimator over a whole table, exactly as the service drives it.

The service's navigation core (:mod:`companion.service.nav`) builds the training table's rows
(:mod:`models.rows`, a test checks they are the same rows) and calls the estimator protocol
once per row: ``step(row, dt_s)``, then ``fix`` for each fix that arrived during the step with
its time of validity, then ``estimate``. :func:`run_online` does the same over a
:class:`~models.trajectory.Trajectory`, so ``evaluate`` and the benchmarks score the very
objects ``companion run`` holds (not a batch re-implementation of them).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from calib.blend import FixKind
from companion.fusion.protocol import EstimatorFactory
from models.base import FloatArray
from models.trajectory import Trajectory, has_fix

#: The fixes of one kind in a trajectory: (kind, positions (N, 2), variances (N,), latencies
#: (N,) or None, where one is present (N,)).
FixArrays = tuple[FixKind, FloatArray, FloatArray, FloatArray | None, np.ndarray]


def fix_arrays(traj: Trajectory) -> tuple[FixArrays, FixArrays]:
    """The USBL and the sonar fixes of ``traj``, USBL first (the order the service offers the
    fixes of one step in)."""
    return (
        (FixKind.USBL, traj.usbl_ne, traj.usbl_var_m2, traj.usbl_latency_s, has_fix(traj.usbl_ne)),
        (
            FixKind.SONAR,
            traj.sonar_ne,
            traj.sonar_var_m2,
            traj.sonar_latency_s,
            has_fix(traj.sonar_ne),
        ),
    )


def fixes_at(
    arrays: tuple[FixArrays, ...], i: int, t_s: float
) -> Iterator[tuple[FixKind, FloatArray, float, float | None]]:
    """The fixes that arrived at row ``i`` (ending at ``t_s``): kind, [north, east], per-axis
    variance and time of validity (``t_s`` minus its latency; None when unknown)."""
    for kind, ne, var, lat, present in arrays:
        if present[i]:
            latency = math.nan if lat is None else float(lat[i])
            yield kind, ne[i], float(var[i]), t_s - latency if math.isfinite(latency) else None


@dataclass(frozen=True)
class OnlineRun:
    """Per-row outputs: positions (N, 2), covariances (N, 2, 2), fix decisions counted by
    ``"<kind>_<reason>"`` and the wall time of each row (step + fixes + estimate, s)."""

    positions_ne_m: FloatArray
    covariance_ne_m2: FloatArray
    counts: dict[str, int]
    tick_s: FloatArray


def run_online(
    traj: Trajectory, make: EstimatorFactory, *, start_var_m2: float | None = None
) -> OnlineRun:
    """Run the estimator ``make`` builds over ``traj``, started at ``traj.p0_ne`` (with
    per-axis variance ``start_var_m2``; None: the estimator's own initial variance) one step
    before the first row. Fixes are offered at their arrival row, valid ``*_latency_s``
    earlier (at arrival when the latency is unknown), USBL first."""
    n = traj.n_steps
    t = traj.t_s
    t0 = float(t[0] - traj.dt_s[0]) if n else 0.0
    est = make((float(traj.p0_ne[0]), float(traj.p0_ne[1])), start_var_m2, t0)
    sources = fix_arrays(traj)
    pos = np.empty((n, 2))
    cov = np.empty((n, 2, 2))
    tick = np.empty(n)
    clock = time.perf_counter
    x, dt = traj.x, traj.dt_s
    for i in range(n):
        c0 = clock()
        est.step(x[i], float(dt[i]))
        for kind, ne, var, valid in fixes_at(sources, i, float(t[i])):
            est.fix(kind, ne, var, valid_time_s=valid)
        e = est.estimate
        tick[i] = clock() - c0
        pos[i] = (e.north_m, e.east_m)
        cov[i] = e.covariance_ne_m2
    return OnlineRun(pos, cov, est.counts, tick)
