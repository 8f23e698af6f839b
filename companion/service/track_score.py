"""How far what the bridge sends is from the reference: a recorded session replayed through
the very path of ``companion replay --csv`` (drivers, clock, row builder, estimator,
continuous output), scored against the session's RTK reference.

For the rate matrix (``bench/bench_rates.py``), the regression tests at other INS rates, the
soak's position error and the "no lag" check: :func:`score_session` returns the RMSE of the
solutions (what MAVLink would carry, at their time of validity) against the reference
interpolated at the same host times, and the RMSE with the reference shifted in time by each
of ``shifts_s`` (a positive shift compares the estimate at ``t`` with the reference at
``t + shift``: an estimate that trails the truth scores best at a negative shift).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import EngineConfig
from companion.service.run import replay_bridge
from drivers.errors import SessionError
from drivers.frames import ReferenceFix
from models.base import FloatArray

#: A reference gap longer than this (s) is not interpolated across.
MAX_REFERENCE_GAP_S = 0.5


@dataclass(frozen=True)
class TrackScore:
    """RMSE / max horizontal error (m) of the solutions against the reference over ``n``
    solutions; ``by_shift_s``: RMSE with the reference shifted by each shift (s);
    ``ins_rate_hz``: the INS rate the bridge measured; ``engine``: what ran."""

    rmse_m: float
    max_m: float
    n: int
    ins_rate_hz: float | None
    engine: str
    by_shift_s: dict[float, float] = field(default_factory=dict)

    @property
    def best_shift_s(self) -> float:
        """The shift with the lowest RMSE (0 when the reference is not shifted lower)."""
        best = min(self.by_shift_s.items(), key=lambda kv: kv[1], default=(0.0, self.rmse_m))
        return best[0] if best[1] < self.rmse_m else 0.0


def _errors(
    t: FloatArray, ne: FloatArray, ref_t: FloatArray, ref_ne: FloatArray, shift: float
) -> FloatArray:
    ts = t + shift
    k = np.searchsorted(ref_t, ts)
    ok = (k > 0) & (k < len(ref_t))
    kk = np.clip(k, 1, len(ref_t) - 1)
    ok &= (ref_t[kk] - ref_t[kk - 1]) <= MAX_REFERENCE_GAP_S
    rn = np.interp(ts, ref_t, ref_ne[:, 0])
    re_ = np.interp(ts, ref_t, ref_ne[:, 1])
    return np.asarray(np.hypot(ne[ok, 0] - rn[ok], ne[ok, 1] - re_[ok]))


def score_session(
    session: str | Path,
    *,
    engine_cfg: EngineConfig | None = None,
    shifts_s: Sequence[float] = (),
    skip_s: float = 0.0,
) -> TrackScore:
    """Replay ``session`` through the bridge with ``engine_cfg`` (default: the bundled
    engine) and score its solutions against the session's reference (module docstring).
    ``skip_s``: solutions in the first seconds after the first one are left out (the start).
    Raises SessionError when the session has no reference or the bridge sent nothing."""
    sol: list[tuple[float, float, float]] = []
    ref: list[tuple[float, float, float]] = []

    def on_frame(item: Any) -> None:
        if isinstance(item, ReferenceFix) and item.north_m is not None and item.east_m is not None:
            ref.append((item.t_valid_s, item.north_m, item.east_m))

    def on_solution(s: Any) -> None:
        sol.append((s.t_valid_s, s.north_m, s.east_m))

    bridge = replay_bridge(
        session, engine_cfg=engine_cfg, on_frame=on_frame, on_solution=on_solution
    )
    if len(ref) < 2:
        raise SessionError(f"{session}: no reference (RTK) track to score against")
    if not sol:
        raise SessionError(f"{session}: the bridge produced no solution")
    r = np.array(sorted(ref))
    a = np.array(sol)
    a = a[a[:, 0] >= a[0, 0] + skip_s]
    ref_t, ref_ne = r[:, 0], r[:, 1:]
    t, ne = a[:, 0], a[:, 1:]
    err = _errors(t, ne, ref_t, ref_ne, 0.0)
    if err.size == 0:
        raise SessionError(f"{session}: no solution overlaps the reference")
    by_shift = {
        float(sh): float(math.sqrt(np.mean(e**2)))
        for sh in shifts_s
        if (e := _errors(t, ne, ref_t, ref_ne, float(sh))).size
    }
    setup = bridge.engine_setup
    return TrackScore(
        rmse_m=float(math.sqrt(np.mean(err**2))),
        max_m=float(err.max()),
        n=int(err.size),
        ins_rate_hz=bridge.nav.ins_rate_hz,
        engine=setup.name if setup is not None else bridge.nav.estimator,
        by_shift_s=by_shift,
    )
