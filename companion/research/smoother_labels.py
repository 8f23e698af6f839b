"""Training labels from the post-mission smoother: a dive's own best track, no reference needed.

An operator has logged dives, not an RTK track underwater. ``--labels smoother`` (``companion
train``, ``calibrate``, ``evaluate``) labels each training session with what ``companion smooth``
makes of that session alone (:func:`companion.research.smooth.smooth_session`'s computation:
the same table, dead reckoning's increments, the same parameter file and covariance scale):

* the table is built as if the session had no reference (``build_table(reference=False)``):
  a reference the session may hold is not read, so the labels of a session with one and of
  the same session with it removed are the same numbers;
* nothing says where the dive started (the local frame's origin is the session's, not the
  vehicle's first position): the start is placed by the first minute of fixes, under a wide
  prior (:func:`free_start`), so the labels do not depend on where the origin is;
* ``truth_ne`` is the smoothed track, ``truth_var_m2`` its per-axis marginal variance (the
  mean of the north and east variances, times the file's ``output_cov_scale``): the label
  weight of every training step (:func:`models.trajectory.pair_weights`);
* the smoother's state before row 0 is not kept: ``p0_ne`` is the smoothed row 0 less dead
  reckoning's first increment, a start for propagation that no target ends at (it has no label
  variance, :func:`models.trajectory.position_variances`).

Test sessions are never smoothed for training: :func:`label_session` refuses nothing itself
(it sees a path), :func:`companion.research.pipeline.load_tables` refuses a test entry.

Labelled tables of a data set are cached beside its tables (``.labels-<key>.npz`` in the
session directory; the key covers the session files, the table and software versions, the
parameter file's content, the smoother's code and the gtsam version). A recorded session (a folder of sessions without ``dataset.json``) is
never written to: its labels are computed each time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.research.table import read_npz_cache, session_files_key, write_npz_cache
from drivers.errors import EstimatorError, SessionError
from models.base import Prediction
from models.trajectory import Trajectory, has_fix

if TYPE_CHECKING:
    from companion.fusion.gtsam_smoother import SmootherParams

#: The bundled smoother parameters (tuned on the paper preset's training trajectories, see
#: data/README.md): ``companion smooth``'s default, and the labels'.
BUNDLED_SMOOTHER = Path(__file__).resolve().parent.parent / "data" / "default_smoother.json"
#: Bumped when the labels of the same session and parameters change.
LABELS_VERSION = 1

_ARRAYS = (
    "x",
    "dt_s",
    "truth_ne",
    "truth_var_m2",
    "p0_ne",
    "usbl_ne",
    "sonar_ne",
    "usbl_var_m2",
    "sonar_var_m2",
    "usbl_latency_s",
    "sonar_latency_s",
)


@dataclass(frozen=True)
class LabelInfo:
    """What the smoother made of one session (the training record's and report's audit)."""

    session: str
    rows: int
    labelled_rows: int
    fixes_used: int
    fixes_rejected: int
    rounds: int
    median_sigma_m: float
    max_sigma_m: float
    smoother_seconds: float
    params_file: str
    cached: bool = False

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return asdict(self)


def _params_file(params_path: str | Path | None) -> Path:
    return Path(params_path) if params_path is not None else BUNDLED_SMOOTHER


#: The start prior (m^2 per axis) of a dive whose start no reference measured: wide, so that
#: the fixes place the track. The local frame's origin is wherever the session's origin is
#: (a manifest's, or the first geodetic fix), not where the vehicle was at the first row.
UNKNOWN_START_VAR_M2 = 1.0e4
#: Fixes within this many seconds of the start place it (the median of what each implies).
START_FIXES_S = 60.0


def free_start(
    traj: Trajectory, params: SmootherParams, prediction: Prediction
) -> tuple[Trajectory, SmootherParams]:
    """The table and smoother parameters for a dive whose start is not known: ``p0`` where
    its first minute of fixes puts it (each fix less dead reckoning's way from the start to
    it; the median over the USBL fixes, else the sonar fixes), with a wide start prior
    (:data:`UNKNOWN_START_VAR_M2`). Unchanged when the dive has no fix at all."""
    inc = np.nan_to_num(np.asarray(prediction.increment_m, dtype=np.float64))
    way = np.cumsum(inc, axis=0)  # dead reckoning's displacement from p0 after each row
    early = traj.t_s <= traj.t_s[0] + START_FIXES_S if traj.n_steps else np.zeros(0, bool)
    for ne in (traj.usbl_ne, traj.sonar_ne):
        rows = np.flatnonzero(has_fix(ne) & early)
        if rows.size:
            p0 = np.median(ne[rows] - way[rows], axis=0)
            wide = max(params.init_position_var_m2, UNKNOWN_START_VAR_M2)
            return (
                dataclasses.replace(traj, p0_ne=p0),
                dataclasses.replace(params, init_position_var_m2=wide),
            )
    return traj, params


def label_session(
    path: str | Path,
    *,
    depth_aware: bool = False,
    name: str | None = None,
    nominal_depth_m: float = math.nan,
    params_path: str | Path | None = None,
) -> tuple[Trajectory, LabelInfo]:
    """The session's table with the smoother's track as its labels (module docstring).

    Raises SessionError for a session that cannot make a table, EstimatorError when the
    smoother has no fix to anchor the track to (labels would be dead reckoning's own track),
    ConfigError for a bad parameter file.
    """
    from companion.fusion.gtsam_batch import smooth_batch
    from companion.fusion.gtsam_smoother import default_prediction, load_params
    from companion.research.table import build_table

    params_file = _params_file(params_path)
    params = load_params(params_file)
    traj, stats = build_table(
        path, depth_aware=depth_aware, name=name, nominal_depth_m=nominal_depth_m, reference=False
    )
    t0 = time.perf_counter()
    pred = default_prediction(traj)
    traj, params = free_start(traj, params, pred)
    run = smooth_batch(traj, params, pred)
    used = sum(v for k, v in run.counts.items() if k.endswith("_used"))
    if used == 0:
        raise EstimatorError(
            f"{path}: the smoother used no USBL or sonar fix, so its track is dead reckoning's "
            "own and cannot label a model (a session needs position fixes for --labels smoother)"
        )
    rejected = sum(v for k, v in run.counts.items() if k.endswith("_rejected"))
    cov = run.covariance_ne_m2 * params.output_cov_scale
    var = 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])
    truth = np.array(run.positions_ne_m, dtype=np.float64)
    ok = np.all(np.isfinite(truth), axis=1) & np.isfinite(var) & (var > 0)
    truth[~ok] = np.nan
    var = np.where(ok, var, np.nan)
    # The state before row 0 is not kept: the start of propagation is row 0 less dead
    # reckoning's first step, and no target ends at it (it has no label variance).
    first_inc = np.nan_to_num(pred.increment_m[0]) if traj.n_steps else np.zeros(2)
    p0 = truth[0] - first_inc if ok[0] else np.zeros(2)
    labelled = dataclasses.replace(
        traj, truth_ne=truth, p0_ne=p0, truth_var_m2=var, labels="smoother"
    )
    sigma = np.sqrt(var[np.isfinite(var)])
    info = LabelInfo(
        session=traj.name,
        rows=stats.rows,
        labelled_rows=int(np.sum(np.all(np.isfinite(truth), axis=1))),
        fixes_used=int(used),
        fixes_rejected=int(rejected),
        rounds=int(run.rounds),
        median_sigma_m=float(np.median(sigma)) if sigma.size else math.nan,
        max_sigma_m=float(np.max(sigma)) if sigma.size else math.nan,
        smoother_seconds=time.perf_counter() - t0,
        params_file=str(params_file),
    )
    return labelled, info


#: The code the labels come from, beyond the table: its digest is part of the cache key.
_SMOOTHER_CODE = (
    "fusion/gtsam_batch.py",
    "fusion/gtsam_smoother.py",
    "research/smoother_labels.py",
)


def _cache_key(path: Path, depth_aware: bool, params_file: Path) -> str:
    """The session files and table version (:func:`session_files_key`), the parameter file's
    content, the smoother's code and the gtsam version."""
    import gtsam

    h = hashlib.sha256(session_files_key(path, f"labels|{LABELS_VERSION}|{depth_aware}").encode())
    h.update(hashlib.sha256(params_file.read_bytes()).digest())
    root = Path(__file__).resolve().parent.parent
    for rel in _SMOOTHER_CODE:
        h.update(hashlib.sha256((root / rel).read_bytes()).digest())
    h.update(str(getattr(gtsam, "__version__", "")).encode())
    return h.hexdigest()[:16]


def _load(
    cache: Path, name: str | None, nominal_depth_m: float
) -> tuple[Trajectory, LabelInfo] | None:
    hit = read_npz_cache(cache)
    if hit is None:
        return None
    meta, found = hit
    try:
        arrays: dict[str, Any] = {k: found[k] for k in _ARRAYS}
        traj = Trajectory(
            feature_names=tuple(meta["feature_names"]),
            name=name or meta["name"],
            depth_m=nominal_depth_m,
            labels="smoother",
            **arrays,
        )
        return traj, LabelInfo(**(meta["info"] | {"cached": True}))
    except (ValueError, KeyError, TypeError, EstimatorError):
        cache.unlink(missing_ok=True)
        return None


def cached_label_session(
    path: str | Path,
    *,
    depth_aware: bool = False,
    name: str | None = None,
    nominal_depth_m: float = math.nan,
    params_path: str | Path | None = None,
    cache: bool = True,
) -> tuple[Trajectory, LabelInfo]:
    """:func:`label_session`, cached as ``.labels-<key>.npz`` in the session directory when
    ``cache`` (a data set's session; a recorded session is passed ``cache=False``)."""
    p = Path(path)
    params_file = _params_file(params_path)
    if not cache:
        return label_session(
            p,
            depth_aware=depth_aware,
            name=name,
            nominal_depth_m=nominal_depth_m,
            params_path=params_file,
        )
    if not p.is_dir():
        raise SessionError(f"{p}: not a session directory")
    target = p / f".labels-{_cache_key(p, depth_aware, params_file)}.npz"
    found = _load(target, name, nominal_depth_m)
    if found is not None:
        return found
    traj, info = label_session(
        p,
        depth_aware=depth_aware,
        name=name,
        nominal_depth_m=nominal_depth_m,
        params_path=params_file,
    )
    meta = {"feature_names": list(traj.feature_names), "name": traj.name, "info": info.as_dict()}
    write_npz_cache(target, meta, {k: getattr(traj, k) for k in _ARRAYS})
    return traj, info
