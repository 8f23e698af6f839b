"""What existing bridges do: forward each USBL fix as the position, hold it until the next.

The report's floor for any estimator: no propagation, no blend, no gating; the reported
covariance is the fix's own variance (what such a bridge would send as its accuracy). Before
the first fix the start position is held with ``initial_var_m2`` (the estimators are given the
same start).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.base import FloatArray
from models.trajectory import Trajectory, has_fix


@dataclass(frozen=True)
class HeldFixRun:
    """Per step: the held position (N, 2) and its per-axis variance (N, 2); ``fixes`` used."""

    positions_ne_m: FloatArray
    variance_ne_m2: FloatArray
    fixes: int


def forward_usbl(
    traj: Trajectory, *, default_var_m2: float = 1.0, initial_var_m2: float = 0.01
) -> HeldFixRun:
    """Hold the latest USBL fix (at its arrival step) as the position of every step.

    A fix without a usable variance reports ``default_var_m2``.
    """
    n = traj.n_steps
    at = has_fix(traj.usbl_ne)
    idx = np.where(at, np.arange(n), -1)
    last = np.maximum.accumulate(idx) if n else idx
    var_fix = np.where(
        np.isfinite(traj.usbl_var_m2) & (traj.usbl_var_m2 > 0), traj.usbl_var_m2, default_var_m2
    )
    pos = np.empty((n, 2))
    var = np.empty((n, 2))
    before = last < 0
    pos[before] = traj.p0_ne
    var[before] = initial_var_m2
    held = ~before
    pos[held] = traj.usbl_ne[last[held]]
    var[held] = var_fix[last[held], None]
    return HeldFixRun(pos, var, int(at.sum()))
