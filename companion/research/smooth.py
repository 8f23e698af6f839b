"""``companion smooth``: the best track of a whole dive, for surveys and as the accuracy bound.

A recorded session is decoded through the drivers into its table, one row per INS sample
(:func:`companion.research.table.build_table`, not cached: a recorded session is never written
to), smoothed over the whole dive by :func:`companion.fusion.gtsam_batch.smooth_batch` (GTSAM
Levenberg-Marquardt, robust loss, iterative chi-square outlier rejection, marginals), and
written to ``OUT``:

* ``smoothed.csv``: one row per INS epoch: ``t_valid_s`` (host clock, time of validity),
  ``north_m``, ``east_m`` (the session's local frame), ``latitude_deg``, ``longitude_deg``
  (WGS84, from the local frame's origin), the covariance ``cov_nn_m2``, ``cov_ne_m2``,
  ``cov_ee_m2`` (the marginal times the parameter file's ``output_cov_scale``),
  ``sigma_north_m``, ``sigma_east_m``, ``drms_m = sqrt(cov_nn + cov_ee)``, and the calibration
  ``dvl_scale``, ``heading_offset_deg``;
* ``fixes.csv``: every USBL/sonar fix with its verdict (used / rejected / too_old ...) and
  its whitened squared residual ``d2``;
* ``smoothed.geojson``: the schema of ``replay --geojson`` (:mod:`companion.session.gis`):
  the track as a LineString, every epoch as an ``estimate`` Point of source ``smoothed`` with
  the CSV's columns as extra properties, every fix as a ``fix`` Point of its sensor with its
  verdict; ``t_s`` in UTC Unix seconds when the session has its UTC anchor (omitted when the
  session has no geodetic origin);
* ``smoothed.png``: track, reference, fixes (used and rejected) with 2-sigma ellipses, and
  the error against the reference over time with its 2-sigma band (or the 2-sigma figure alone);
* ``summary.json``: counts, rounds, timing, and when the session has an RTK reference the
  RMSE of the smoothed track and of propagation alone, and the covariance's consistency.

``--model M`` replaces dead reckoning's increments by those of a propagation model file.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from calib.metrics import consistency, rmse
from companion.fusion.gtsam_batch import BatchRun, smooth_batch
from companion.fusion.gtsam_smoother import SmootherParams, default_prediction, load_params
from companion.research.smoother_labels import BUNDLED_SMOOTHER, free_start
from drivers.errors import ConfigError, EstimatorError
from drivers.geodesy import GeoPoint, LocalFrame
from models.base import DEPTH_FEATURE, FloatArray, Prediction
from models.rates import rate_of
from models.trajectory import Trajectory

#: What :func:`smooth_session` may write into its output folder.
OUTPUT_FILES: tuple[str, ...] = (
    "smoothed.csv",
    "fixes.csv",
    "smoothed.geojson",
    "smoothed.png",
    "summary.json",
)

CSV_COLUMNS: tuple[str, ...] = (
    "t_valid_s",
    "north_m",
    "east_m",
    "latitude_deg",
    "longitude_deg",
    "cov_nn_m2",
    "cov_ne_m2",
    "cov_ee_m2",
    "sigma_north_m",
    "sigma_east_m",
    "drms_m",
    "dvl_scale",
    "heading_offset_deg",
)
FIX_COLUMNS: tuple[str, ...] = (
    "kind",
    "t_arrival_s",
    "t_valid_s",
    "north_m",
    "east_m",
    "var_m2",
    "status",
    "round",
    "d2",
)


class _InsTimes:
    """The decoded stream of a session, passed through while the INS frames' times of validity
    are kept: :func:`build_table` keeps only relative times, and the session is decoded once."""

    def __init__(self, session: Path) -> None:
        from companion.session.replay import SessionDecoder

        self.decoder = SessionDecoder(session)
        self.t_ins_s: list[float] = []

    def __iter__(self) -> Iterator[Any]:
        from drivers.frames import InsFrame

        for item in self.decoder:
            if isinstance(item, InsFrame):
                self.t_ins_s.append(item.t_valid_s)
            yield item

    def times_and_origin(
        self, session: Path, dropped: int, traj: Trajectory
    ) -> tuple[FloatArray, GeoPoint | None]:
        """Host time of validity of every row and the local frame's origin. Row i is INS
        frame ``dropped + 1 + i``."""
        t_ins = np.sort(np.array(self.t_ins_s))
        if t_ins.size < dropped + 1 + traj.n_steps:
            raise EstimatorError(f"{session}: fewer INS frames than the table's rows")
        return t_ins[dropped] + traj.t_s, self.decoder.frontend.origin


def _geodetic(frame: LocalFrame, north_m: float, east_m: float) -> tuple[float, float]:
    """(lat, lon) of a local position; NaN for one the projection refuses (a wild outlier)."""
    try:
        return frame.to_geodetic(north_m, east_m)
    except ValueError:
        return math.nan, math.nan


def _fmt(v: float, nd: int) -> str:
    return "" if not math.isfinite(v) else f"{v:.{nd}f}"


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: tuple[str, ...]) -> None:
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _epoch_rows(
    t: FloatArray, run: BatchRun, lat: FloatArray, lon: FloatArray
) -> list[dict[str, Any]]:
    cov = run.covariance_ne_m2
    rows = []
    for i in range(t.size):
        nn, ne, ee = float(cov[i, 0, 0]), float(cov[i, 0, 1]), float(cov[i, 1, 1])
        rows.append(
            {
                "t_valid_s": _fmt(float(t[i]), 6),
                "north_m": _fmt(float(run.positions_ne_m[i, 0]), 4),
                "east_m": _fmt(float(run.positions_ne_m[i, 1]), 4),
                "latitude_deg": _fmt(float(lat[i]), 9),
                "longitude_deg": _fmt(float(lon[i]), 9),
                "cov_nn_m2": f"{nn:.6g}",
                "cov_ne_m2": f"{ne:.6g}",
                "cov_ee_m2": f"{ee:.6g}",
                "sigma_north_m": _fmt(math.sqrt(nn), 4),
                "sigma_east_m": _fmt(math.sqrt(ee), 4),
                "drms_m": _fmt(math.sqrt(nn + ee), 4),
                "dvl_scale": _fmt(float(run.calibration[i, 0]), 6),
                "heading_offset_deg": _fmt(math.degrees(float(run.calibration[i, 1])), 4),
            }
        )
    return rows


def _fix_rows(t_state: FloatArray, t_row: FloatArray, run: BatchRun) -> list[dict[str, Any]]:
    rows = []
    for f in run.fixes:
        rows.append(
            {
                "kind": f.kind.value,
                "t_arrival_s": _fmt(float(t_row[f.arrival_step]), 6),
                "t_valid_s": _fmt(float(t_state[f.valid_step]), 6) if f.valid_step >= 0 else "",
                "north_m": _fmt(f.north_m, 4),
                "east_m": _fmt(f.east_m, 4),
                "var_m2": f"{f.var_m2:.6g}",
                "status": f.status,
                "round": f.round,
                "d2": _fmt(f.d2, 4),
            }
        )
    return rows


def _write_geojson(
    path: Path,
    name: str,
    epochs: list[dict[str, Any]],
    fixes: list[dict[str, Any]],
    fix_ll: list[tuple[float, float]],
    utc_anchor: tuple[float, float] | None,
) -> None:
    """``smoothed.geojson`` in the one GeoJSON schema (:mod:`companion.session.gis`, the same
    as ``replay --geojson``): epochs are ``estimate`` points of source ``smoothed``, fixes are
    ``fix`` points named by their sensor; ``t_s`` the time of validity in UTC Unix seconds
    when the session has its UTC anchor, else on its host clock; the CSVs' columns follow as
    extra properties."""
    from companion.session.gis import GeoPointRecord, write_geojson

    def num(v: str) -> float | str | None:
        if v == "":
            return None
        try:
            return float(v)
        except ValueError:
            return v

    def clock(t: float) -> float:
        return t if utc_anchor is None else utc_anchor[0] + (t - utc_anchor[1])

    points: list[GeoPointRecord] = []
    for row in epochs:
        lat, lon = num(row["latitude_deg"]), num(row["longitude_deg"])
        if not isinstance(lat, float) or not isinstance(lon, float):
            continue
        nn, ee = float(row["cov_nn_m2"]), float(row["cov_ee_m2"])
        extra = tuple((k, num(str(v))) for k, v in row.items() if k not in _GEO_CORE)
        t = float(row["t_valid_s"])
        sigma = math.sqrt(max(nn, ee, 0.0))
        points.append(GeoPointRecord("estimate", "smoothed", clock(t), lat, lon, sigma, extra))
    for row, (la, lo) in zip(fixes, fix_ll, strict=True):
        if not (math.isfinite(la) and math.isfinite(lo)):
            continue
        t_text = row["t_valid_s"] or row["t_arrival_s"]
        var = float(row["var_m2"])
        extra = tuple((k, num(str(v))) for k, v in row.items() if k not in ("kind", "t_valid_s"))
        points.append(
            GeoPointRecord(
                "fix",
                str(row["kind"]),
                clock(float(t_text)),
                la,
                lo,
                math.sqrt(var) if math.isfinite(var) and var >= 0 else None,
                extra,
            )
        )
    write_geojson(path, points, name=name, clock="host" if utc_anchor is None else "utc")


#: The epoch columns the GeoJSON schema carries itself (position, time, sigma).
_GEO_CORE = ("t_valid_s", "latitude_deg", "longitude_deg")


def _ellipse(cov: FloatArray, k: float, n: int = 40) -> FloatArray:
    """Points (n, 2) [north, east] of the k-sigma ellipse of a 2x2 covariance."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    a = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.asarray(k * circle * np.sqrt(np.maximum(w, 0.0)) @ v.T)


def _plot(
    path: Path, title: str, traj: Trajectory, t_rel: FloatArray, run: BatchRun, step_s: float
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos, cov = run.positions_ne_m, run.covariance_ne_m2
    has_ref = np.all(np.isfinite(traj.truth_ne), axis=1)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(15.0, 7.0))
    if has_ref.any():
        ref = np.where(has_ref[:, None], traj.truth_ne, np.nan)
        ax.plot(ref[:, 1], ref[:, 0], "-", color="black", lw=1.0, label="RTK reference")
    for kind, colour, marker in (("usbl", "tab:blue", "x"), ("sonar", "tab:red", "+")):
        used = [f for f in run.fixes if f.kind.value == kind and f.status == "used"]
        other = [f for f in run.fixes if f.kind.value == kind and f.status != "used"]
        if used:
            ax.plot(
                [f.east_m for f in used],
                [f.north_m for f in used],
                marker,
                color=colour,
                ms=4,
                label=f"{kind} fixes used ({len(used)})",
            )
        if other:
            ax.plot(
                [f.east_m for f in other],
                [f.north_m for f in other],
                "o",
                mfc="none",
                color=colour,
                ms=6,
                label=f"{kind} fixes rejected ({len(other)})",
            )
    ax.plot(pos[:, 1], pos[:, 0], "-", color="tab:green", lw=1.4, label="smoothed")
    every = max(1, round(step_s / float(np.median(traj.dt_s))))
    for i in range(0, pos.shape[0], every):
        e = _ellipse(cov[i], 2.0) + pos[i]
        ax.plot(e[:, 1], e[:, 0], "-", color="tab:green", lw=0.5, alpha=0.7)
    ax.plot([], [], "-", color="tab:green", lw=0.5, label=f"2-sigma ellipses (every {step_s:g} s)")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    sig_n = np.sqrt(cov[:, 0, 0])
    sig_e = np.sqrt(cov[:, 1, 1])
    if has_ref.any():
        err = pos - traj.truth_ne
        ax2.fill_between(
            t_rel, -2 * sig_n, 2 * sig_n, color="tab:blue", alpha=0.2, label="north +-2 sigma"
        )
        ax2.fill_between(
            t_rel, -2 * sig_e, 2 * sig_e, color="tab:orange", alpha=0.2, label="east +-2 sigma"
        )
        ax2.plot(t_rel, err[:, 0], "-", color="tab:blue", lw=0.8, label="north error")
        ax2.plot(t_rel, err[:, 1], "-", color="tab:orange", lw=0.8, label="east error")
        ax2.set_ylabel("smoothed - reference (m)")
        ax2.set_title("error against the RTK reference, with the smoother's 2-sigma band")
    else:
        ax2.plot(t_rel, 2 * sig_n, "-", color="tab:blue", label="2 sigma north")
        ax2.plot(t_rel, 2 * sig_e, "-", color="tab:orange", label="2 sigma east")
        ax2.set_ylabel("2-sigma (m)")
        ax2.set_title("the smoother's 2-sigma figure (no reference in the session)")
    ax2.set_xlabel("time since start (s)")
    ax2.grid(True, lw=0.3)
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


class _Stages:
    """Wall time per stage of :func:`smooth_session` (``summary.json``'s ``stage_seconds``:
    where an hour of dive goes, for ``bench/bench_smooth.py``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def done(self, stage: str) -> None:
        now = time.perf_counter()
        self.seconds[stage] = now - self._last
        self._last = now


def smooth_session(
    session: str | Path,
    out_dir: str | Path,
    *,
    model_path: str | Path | None = None,
    params_path: str | Path | None = None,
    plot: bool = True,
) -> dict[str, Any]:
    """Smooth a recorded session and write the files of the module docstring to ``out_dir``.

    ``params_path``: a smoother parameter file (default: the bundled one). Returns the summary
    (also written as ``summary.json``). Raises SessionError, EstimatorError or ConfigError
    from the pieces (unreadable session, model or parameter file), ConfigError if ``out_dir``
    is the session itself.
    """
    from companion.research.table import build_table

    sdir = Path(session)
    out = Path(out_dir)
    if out.exists() and sdir.exists() and out.resolve() == sdir.resolve():
        raise ConfigError(
            f"--out {out} is the session itself; a recorded session is never written to"
        )
    if (out / "manifest.json").is_file():
        raise ConfigError(f"--out {out} is a recorded session; a session is never written to")
    params_file = Path(params_path) if params_path is not None else BUNDLED_SMOOTHER
    params: SmootherParams = load_params(params_file)
    model_kind = "dead_reckoning"
    prediction: Prediction | None = None
    depth_aware = False
    model = None
    if model_path is not None:
        from models.registry import load_model

        model = load_model(model_path)
        model_kind = model.kind
        depth_aware = DEPTH_FEATURE in model.feature_names
    clock = _Stages()
    stream = _InsTimes(sdir)
    traj, stats = build_table(sdir, depth_aware=depth_aware, frames=stream)
    clock.done("table")
    if model is not None:
        if tuple(traj.feature_names) != tuple(model.feature_names):
            raise EstimatorError(
                f"model {model_path} takes {model.feature_names}, session gives {traj.feature_names}"
            )
        model.check_rate(rate_of(traj.dt_s))
        prediction = model.predict(traj.x, traj.dt_s)
    else:
        prediction = default_prediction(traj)
    start = "reference"
    if not np.all(np.isfinite(traj.truth_ne[0])):
        # No reference at the start: the fixes place it (as --labels smoother does).
        traj, params = free_start(traj, params, prediction)
        start = "fixes"
    clock.done("prediction")
    run = smooth_batch(traj, params, prediction)
    clock.done("smoother")
    # What is written is the solve's marginal covariance times the file's output_cov_scale,
    # fitted so that the mean NEES on its training dives is 2 (bench/fit_default_smoother.py).
    run = dataclasses.replace(run, covariance_ne_m2=run.covariance_ne_m2 * params.output_cov_scale)
    t_valid, origin = stream.times_and_origin(sdir, stats.dropped_before_dvl, traj)
    t_state = np.concatenate([[t_valid[0] - traj.dt_s[0]], t_valid])  # x_0 .. x_N
    clock.done("times_and_origin")

    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    if origin is not None:
        frame = LocalFrame(origin)
        lat, lon = frame.to_geodetic_many(run.positions_ne_m[:, 0], run.positions_ne_m[:, 1])
        fix_ll = [_geodetic(frame, f.north_m, f.east_m) for f in run.fixes]
    else:
        lat = lon = np.full(traj.n_steps, np.nan)
        fix_ll = []
    epochs = _epoch_rows(t_valid, run, lat, lon)
    fixes = _fix_rows(t_state, t_valid, run)
    _write_csv(out / "smoothed.csv", epochs, CSV_COLUMNS)
    files["csv"] = str(out / "smoothed.csv")
    _write_csv(out / "fixes.csv", fixes, FIX_COLUMNS)
    files["fixes_csv"] = str(out / "fixes.csv")
    clock.done("csv")
    if origin is not None:
        from companion.session.format import SessionReader

        anchor = SessionReader(sdir).utc_anchor
        _write_geojson(out / "smoothed.geojson", sdir.name, epochs, fixes, fix_ll, anchor)
        files["geojson"] = str(out / "smoothed.geojson")
    clock.done("geojson")
    if plot:
        _plot(
            out / "smoothed.png",
            f"{sdir.name}: post-mission smoother ({model_kind})",
            traj,
            traj.t_s,
            run,
            5.0,
        )
        files["png"] = str(out / "smoothed.png")
    clock.done("plot")

    ok = np.all(np.isfinite(traj.truth_ne), axis=1)
    has_ref = bool(ok.sum() >= 2)
    summary: dict[str, Any] = {
        "session": str(sdir),
        "model": str(model_path) if model_path is not None else None,
        "model_kind": model_kind,
        "params_file": str(params_file),
        "params": params.to_dict(),
        "start": start,
        "steps": traj.n_steps,
        "duration_s": float(traj.t_s[-1]),
        "usbl_fixes": stats.usbl_fixes,
        "sonar_fixes": stats.sonar_fixes,
        "fix_counts": run.counts,
        "rejection_rounds": run.rounds,
        "smoother_seconds": run.seconds,
        "smoother_stage_seconds": run.stage_seconds,
        "stage_seconds": clock.seconds,
        "origin": None
        if origin is None
        else {"latitude_deg": origin.latitude_deg, "longitude_deg": origin.longitude_deg},
        "has_reference": has_ref,
        "reference_rows": int(ok.sum()),
        "rmse_m": None,
        "propagation_rmse_m": None,
        "consistency": None,
        "files": files,
    }
    if has_ref:
        inc = np.where(np.isfinite(prediction.increment_m), prediction.increment_m, 0.0)
        alone = traj.p0_ne + np.cumsum(inc, axis=0)
        summary["rmse_m"] = rmse(run.positions_ne_m, traj.truth_ne)
        summary["propagation_rmse_m"] = rmse(alone, traj.truth_ne)
        summary["consistency"] = consistency(
            run.positions_ne_m, run.covariance_ne_m2, traj.truth_ne
        ).as_dict()
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    files["summary"] = str(out / "summary.json")
    return summary


def format_summary(s: dict[str, Any]) -> str:
    """The command's report lines from :func:`smooth_session`'s summary."""
    c = s["fix_counts"]
    used = sum(v for k, v in c.items() if k.endswith("_used"))
    rejected = sum(v for k, v in c.items() if k.endswith("_rejected"))
    down = sum(v for k, v in c.items() if k.endswith("_downweighted"))
    lines = [
        f"smoothed {s['session']} ({s['model_kind']}): {s['steps']} epochs over "
        f"{s['duration_s']:.0f} s, {used} fixes used ({down} down-weighted), {rejected} rejected "
        f"as outliers in {s['rejection_rounds']} round(s), {s['smoother_seconds']:.1f} s"
    ]
    if s["has_reference"]:
        con = s["consistency"]
        lines.append(
            f"RMSE vs RTK reference {s['rmse_m']:.3f} m (propagation alone "
            f"{s['propagation_rmse_m']:.3f} m); mean NEES {con['mean_nees']:.2f} "
            f"(honest: 2), {100 * con['beyond_3_sigma']:.1f} % beyond 3 sigma"
        )
    else:
        lines.append("no RTK reference in the session: nothing to score")
    lines.append("wrote " + ", ".join(s["files"].values()))
    return "\n".join(lines)
