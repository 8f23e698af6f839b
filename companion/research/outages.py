"""Through DVL outages: the error of pure propagation at the end of each long bottom-lock loss.

An outage is a run of rows whose DVL columns are NaN (past the row builder's hold) lasting at
least :data:`MIN_OUTAGE_S`, found in the rows themselves, so recorded data sets count as well
as simulated ones. For each, every row of the study starts at the reference position of the
last row before the outage and propagates with its model's increments alone (alpha = 1)
through it; the error is the horizontal distance to the reference at the outage's last row.
Rows: dead reckoning as it is (a lost step does not move), the constant-body-velocity hold
(dead reckoning holding the last DVL sample for the whole outage), and the learned outage
velocity model (:mod:`models.outage`) under dead reckoning and under each residual model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from models.base import PropagationModel
from models.trajectory import Trajectory

#: Shortest DVL loss (s) the study counts as an outage.
MIN_OUTAGE_S = 10.0
#: Length bins (s) of the table: [lo, hi).
BINS_S: tuple[tuple[float, float], ...] = ((10.0, 30.0), (30.0, 60.0), (60.0, math.inf))
_DVL = ("dvl_vx_mps", "dvl_vy_mps", "dvl_vz_mps")


def find_outages(traj: Trajectory, min_s: float = MIN_OUTAGE_S) -> list[tuple[int, int]]:
    """``(s, e)`` per outage of ``traj``: ``s`` the last row with DVL before it, ``e`` its
    last row (both with a reference), for runs of NaN DVL rows lasting at least ``min_s``."""
    idx = [traj.feature_names.index(c) for c in _DVL if c in traj.feature_names]
    if not idx or traj.n_steps == 0:
        return []
    lost = ~np.all(np.isfinite(traj.x[:, idx]), axis=1)
    t = traj.t_s
    out = []
    i, n = 0, traj.n_steps
    while i < n:
        if not lost[i]:
            i += 1
            continue
        j = i
        while j < n and lost[j]:
            j += 1
        s, e = i - 1, j - 1
        if s >= 0 and t[e] - t[s] >= min_s and np.all(np.isfinite(traj.truth_ne[[s, e]])):
            out.append((s, e))
        i = j
    return out


def end_errors(model: PropagationModel, trajs: Sequence[Trajectory]) -> list[tuple[float, float]]:
    """``(length_s, error_m)`` per outage of ``trajs`` for ``model`` (module docstring)."""
    out = []
    for t in trajs:
        spans = find_outages(t)
        if not spans:
            continue
        inc = np.nan_to_num(model.predict(t.x, t.dt_s).increment_m)
        for s, e in spans:
            moved = inc[s + 1 : e + 1].sum(axis=0)
            truth = t.truth_ne[e] - t.truth_ne[s]
            out.append((float(t.t_s[e] - t.t_s[s]), float(np.linalg.norm(moved - truth))))
    return out


def outage_table(
    rows: Mapping[str, PropagationModel], trajs: Sequence[Trajectory]
) -> dict[str, Any]:
    """Per row and length bin: outages, mean length, mean / median / max end error, and the
    ratio of the mean to dead reckoning's (``vs_dead_reckoning``, when that row is given)."""
    table: dict[str, Any] = {"min_outage_s": MIN_OUTAGE_S, "bins_s": [list(b) for b in BINS_S]}
    per: dict[str, dict[str, Any]] = {}
    for name, model in rows.items():
        errs = end_errors(model, trajs)
        cells: dict[str, Any] = {}
        for lo, hi in (*BINS_S, (MIN_OUTAGE_S, math.inf)):
            sel = [e for d, e in errs if lo <= d < hi]
            lens = [d for d, _ in errs if lo <= d < hi]
            key = "all" if (lo, hi) == (MIN_OUTAGE_S, math.inf) else f"{lo:g}-{hi:g}"
            cells[key] = {
                "outages": len(sel),
                "mean_length_s": float(np.mean(lens)) if lens else None,
                "mean_error_m": float(np.mean(sel)) if sel else None,
                "median_error_m": float(np.median(sel)) if sel else None,
                "max_error_m": float(np.max(sel)) if sel else None,
            }
        per[name] = cells
    base = per.get("dead_reckoning")
    if base is not None:
        for cells in per.values():
            for key, c in cells.items():
                ref = base[key]["mean_error_m"]
                c["vs_dead_reckoning"] = (
                    c["mean_error_m"] / ref if c["mean_error_m"] is not None and ref else None
                )
    table["rows"] = per
    table["trajectories"] = len(trajs)
    return table
