"""The aligned table of a session: model inputs, reference increments and fixes, one row per
INS frame (at whatever rate the INS streams).

Built through :class:`companion.session.replay.SessionDecoder`, i.e. the very drivers, clock and
local frame the bridge runs, and through the service's own row builder
(:class:`models.rows.RowBuilder`, fed the frames in the order they were received), so a model
is trained on exactly the rows it will see in the water.

Alignment (all times are times of *validity* on the host clock, ``t_valid_s``):

* the base clock is the INS: step ``i`` ends at INS frame ``i``; ``dt_s[i]`` is the interval
  since the previous INS frame (any rate: nothing assumes 20 Hz);
* DVL velocity and depth: :mod:`models.rows`' rules (the newest valid sample received, held
  for ``dvl_hold_s``, by default 2.5 of the DVL's own median intervals and at least 1 s; past
  the hold the row's DVL columns are NaN, counted in ``dvl_stale_rows``: a lost step, exactly
  as the service treats it). Rows before the first valid DVL sample are dropped;
* reference: the RTK track interpolated linearly at each step time (NaN across gaps longer
  than ``ref_gap_s``, by default 2.5 of its median intervals and at least 0.5 s,
  :func:`hold_for`); its differences are the training targets. The first row is the first
  INS step after a DVL sample at whose *previous* INS time the reference can be interpolated:
  that interpolated position is ``p0``, the start of every propagation;
* fixes: a USBL or sonar fix is placed at the first row built after it *arrived* (the step at
  which the service first blends it), with ``*_latency_s`` = that row's time - the fix's
  validity (its arrival latency plus the wait for the row), so that latency compensation
  moves it back to exactly its time of validity; its per-axis variance is
  ``horizontal_accuracy_m**2 / 2`` (the drivers report a 1-sigma radial DRMS figure).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion import __version__
from companion.session.replay import SessionDecoder
from drivers.errors import EstimatorError, SessionError
from drivers.frames import (
    DepthFrame,
    DvlFrame,
    Frame,
    InsFrame,
    ReferenceFix,
    Rejection,
    SonarFix,
    UsblFix,
)
from models.base import FloatArray
from models.features import fix_variance_m2
from models.rows import Row, RowBuilder
from models.trajectory import Trajectory

TABLE_VERSION = 6
#: A gap longer than this many median sample intervals is a gap (one lost sample is not).
GAP_INTERVALS = 2.5


@dataclass(frozen=True)
class TableStats:
    """What went into a table (reported by train/evaluate). ``dropped_before_dvl``: rows before
    the first with a DVL sample and a reference to start from; ``dvl_hold_s``/``ref_gap_s``:
    the hold and gap limits used (measured from the session unless given)."""

    ins_frames: int
    rows: int
    dropped_before_dvl: int
    dvl_stale_rows: int
    rows_without_reference: int
    usbl_fixes: int
    sonar_fixes: int
    dvl_hold_s: float = math.nan
    ref_gap_s: float = math.nan


def hold_for(times_s: FloatArray, floor_s: float) -> float:
    """How long a sample may be held (or a gap bridged): :data:`GAP_INTERVALS` median sample
    intervals of ``times_s``, at least ``floor_s`` (a fast sensor keeps the usual limit)."""
    if len(times_s) < 2:
        return floor_s
    dt = np.diff(np.sort(np.asarray(times_s, dtype=np.float64)))
    dt = dt[dt > 0]
    if dt.size == 0:
        return floor_s
    return max(floor_s, GAP_INTERVALS * float(np.median(dt)))


def _interp(t: FloatArray, ts: FloatArray, vs: FloatArray, gap_s: float) -> FloatArray:
    out = np.full((len(t), vs.shape[1]), np.nan)
    if len(ts) < 2:
        return out
    for k in range(vs.shape[1]):
        out[:, k] = np.interp(t, ts, vs[:, k], left=np.nan, right=np.nan)
    idx = np.searchsorted(ts, t)
    lo = np.clip(idx - 1, 0, len(ts) - 1)
    hi = np.clip(idx, 0, len(ts) - 1)
    bad = (ts[hi] - ts[lo]) > gap_s
    out[bad] = np.nan
    return out


def build_table(
    path: str | Path,
    *,
    depth_aware: bool = False,
    name: str | None = None,
    nominal_depth_m: float = math.nan,
    dvl_hold_s: float | None = None,
    ref_gap_s: float | None = None,
    frames: Iterable[Frame | Rejection] | None = None,
    reference: bool = True,
) -> tuple[Trajectory, TableStats]:
    """Decode a session and build its aligned table (see the module docstring).

    ``reference`` False builds the table as if the session had no reference source (its
    frames are not read: the rows start at the first DVL sample, ``truth_ne`` is NaN), the
    table a reference-free label source starts from.

    ``dvl_hold_s`` None follows the DVL's measured rate (:class:`models.rows.RowBuilder`, the
    service's rule); ``ref_gap_s`` None follows the reference's measured rate. ``frames``: the
    session's decoded stream when the caller decodes it itself (to see its frames too, so it
    is decoded once); None decodes ``path``.
    """
    builder = RowBuilder(depth_aware=depth_aware, dvl_hold_s=dvl_hold_s)
    rows: list[Row] = []
    ref: list[ReferenceFix] = []
    # Each fix with the number of rows built before it arrived: it is blended at the next row.
    fixes: dict[str, list[tuple[int, UsblFix | SonarFix]]] = {"usbl": [], "sonar": []}
    ins_frames = 0
    for item in SessionDecoder(path) if frames is None else frames:
        if isinstance(item, InsFrame):
            ins_frames += 1
            row = builder.push(item)
            if row is not None:
                rows.append(row)
        elif isinstance(item, DvlFrame | DepthFrame):
            builder.push(item)
        elif isinstance(item, ReferenceFix | UsblFix | SonarFix):
            if item.north_m is None or item.east_m is None:
                continue
            if isinstance(item, ReferenceFix):
                if reference:
                    ref.append(item)
            else:
                kind = "usbl" if isinstance(item, UsblFix) else "sonar"
                fixes[kind].append((len(rows), item))
    if len(rows) < 3:
        raise SessionError(f"{path}: {len(rows)} INS rows; a table needs at least 3")
    if builder.dvl is None:
        raise SessionError(f"{path}: no valid DVL sample; a table needs DVL velocity")

    t_all = np.array([r.t_s for r in rows])
    ages = np.array([r.dvl_age_s for r in rows])
    first = int(np.argmax(np.isfinite(ages)))  # first row with any valid DVL sample before it
    first = max(first, 1)  # row 0 is the start point p0, the table starts at row 1
    truth_all: FloatArray | None = None
    gap = 0.5 if ref_gap_s is None else ref_gap_s
    if ref:
        ref.sort(key=lambda f: f.t_valid_s)
        r_t = np.array([f.t_valid_s for f in ref])
        r_ne = np.array([(f.north_m, f.east_m) for f in ref], dtype=np.float64)
        gap = hold_for(r_t, 0.5) if ref_gap_s is None else ref_gap_s
        truth_all = _interp(t_all, r_t, r_ne, gap)
        known = np.flatnonzero(np.all(np.isfinite(truth_all[first - 1 :]), axis=1))
        if len(known):  # p0 is the reference at the row before the first step
            first += int(known[0])
        if first >= len(t_all):
            raise SessionError(f"{path}: the reference never overlaps the INS and DVL rows")
    x = np.array([r.x for r in rows[first:]])
    t = t_all[first:]
    no_ref = np.full((len(t) + 1, 2), np.nan)
    truth = truth_all[first - 1 :] if truth_all is not None else no_ref
    p0 = truth[0] if np.all(np.isfinite(truth[0])) else np.zeros(2)
    truth = truth[1:]
    dt = np.diff(t_all[first - 1 :])

    n = len(t)
    fix_ne = {k: np.full((n, 2), np.nan) for k in fixes}
    fix_var = {k: np.full(n, np.nan) for k in fixes}
    fix_lat = {k: np.full(n, np.nan) for k in fixes}
    counts = {}
    for kind, lst in fixes.items():
        placed = 0
        for before, f in lst:
            i = before - first  # the row after its arrival, in the table's numbering
            if i < 0 or i >= n or f.t_valid_s < t_all[first - 1]:
                continue
            # Two fixes of one kind arriving within one step: keep the later one.
            fix_ne[kind][i] = (f.north_m, f.east_m)
            fix_var[kind][i] = fix_variance_m2(f)
            # From the row that blends it back to its validity (arrival latency + the wait
            # for that row), so that row's time minus it is the fix's own time of validity.
            fix_lat[kind][i] = max(0.0, float(t[i]) - f.t_valid_s)
            placed += 1
        counts[kind] = placed
    traj = Trajectory(
        x=x,
        feature_names=builder.feature_names,
        dt_s=dt,
        truth_ne=truth,
        p0_ne=p0,
        usbl_ne=fix_ne["usbl"],
        sonar_ne=fix_ne["sonar"],
        usbl_var_m2=fix_var["usbl"],
        sonar_var_m2=fix_var["sonar"],
        name=name or Path(path).name,
        depth_m=nominal_depth_m,
        usbl_latency_s=fix_lat["usbl"],
        sonar_latency_s=fix_lat["sonar"],
    )
    stats = TableStats(
        ins_frames=ins_frames,
        rows=n,
        dropped_before_dvl=first - 1,
        dvl_stale_rows=int(sum(r.dvl_stale for r in rows[first:])),
        rows_without_reference=int(np.sum(~np.all(np.isfinite(truth), axis=1))),
        usbl_fixes=counts["usbl"],
        sonar_fixes=counts["sonar"],
        dvl_hold_s=builder.dvl_hold_s,
        ref_gap_s=gap,
    )
    return traj, stats


_ARRAYS = (
    "x",
    "dt_s",
    "truth_ne",
    "p0_ne",
    "usbl_ne",
    "sonar_ne",
    "usbl_var_m2",
    "sonar_var_m2",
    "usbl_latency_s",
    "sonar_latency_s",
)


def session_files_key(path: Path, prefix: str) -> str:
    """A key over ``prefix``, the table and software versions and every session file's name,
    size and modification time (the derived ``.npz`` caches left out): what a cache of
    something derived from the session is keyed by."""
    h = hashlib.sha256()
    h.update(f"{prefix}|{TABLE_VERSION}|{__version__}".encode())
    for p in sorted(path.iterdir()):
        if p.name.startswith((".table", ".labels")) or p.suffix == ".npz":
            continue
        st = p.stat()
        h.update(f"{p.name}|{st.st_size}|{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def _cache_key(path: Path, depth_aware: bool) -> str:
    return session_files_key(path, f"table|{depth_aware}")


def read_npz_cache(path: Path) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """(meta, arrays) of a cache file written by :func:`write_npz_cache`, or None when it is
    missing or unreadable (a damaged one is removed: it is rebuilt)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: np.asarray(z[k]) for k in z.files if k != "meta"}
        return meta, arrays
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        path.unlink(missing_ok=True)  # an empty file is EOFError, a cut one BadZipFile
        return None


def write_npz_cache(path: Path, meta: dict[str, Any], arrays: dict[str, Any]) -> None:
    """Write a cache file atomically: a temporary file of this process's own, then a rename,
    so two processes making the same entry never mix their bytes. A read-only directory
    just leaves it uncached."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
    except OSError:
        Path(tmp).unlink(missing_ok=True)


def cached_table(
    path: str | Path,
    *,
    depth_aware: bool = False,
    name: str | None = None,
    nominal_depth_m: float = math.nan,
) -> tuple[Trajectory, TableStats]:
    """:func:`build_table`, cached as ``.table-<key>.npz`` inside the session directory.

    The key covers the table and software versions and every session file's size and
    modification time, so a changed session or a new release rebuilds the table.
    """
    p = Path(path)
    cache = p / f".table-{_cache_key(p, depth_aware)}.npz"
    hit = read_npz_cache(cache)
    if hit is not None:
        meta, found = hit
        try:
            arrays: dict[str, Any] = {k: found[k] for k in _ARRAYS}
            traj = Trajectory(
                feature_names=tuple(meta["feature_names"]),
                name=name or meta["name"],
                depth_m=nominal_depth_m,
                **arrays,
            )
            return traj, TableStats(**meta["stats"])
        except (ValueError, KeyError, TypeError, EstimatorError):
            cache.unlink(missing_ok=True)
    traj, stats = build_table(
        p, depth_aware=depth_aware, name=name, nominal_depth_m=nominal_depth_m
    )
    out_meta: dict[str, Any] = {
        "feature_names": list(traj.feature_names),
        "name": traj.name,
        "stats": asdict(stats),
    }
    write_npz_cache(cache, out_meta, {k: getattr(traj, k) for k in _ARRAYS})
    return traj, stats
