"""Fleet post-processing: the post-mission smoother over many recorded dives, one job each.

``companion smooth DIR_OR_SESSIONS... --out DIR`` finds the sessions (a session directory is
one with a ``manifest.json``; any other directory stands for the sessions directly inside it,
as a data set or a day's recordings are laid out), smooths each in its own job of an
:mod:`~companion.research.executor` (local processes or Ray tasks: the same function, so the
same files either way), and writes:

* ``DIR/<session>/``: what :func:`companion.research.smooth.smooth_session` writes for one
  session (``smoothed.csv``, ``fixes.csv``, ``smoothed.geojson``, ``smoothed.png``,
  ``summary.json``);
* ``DIR/index.csv``: one row per session (:data:`INDEX_COLUMNS`): its status, size, fixes,
  start and end position, and its RMSE against the reference where it has one (the index is
  the run's record: folders of dives not in this run are left as they are);
* ``DIR/index.geojson``: every dive's smoothed track as one LineString feature (decimated to
  at most :data:`TRACK_POINTS` vertices) with the index row as its properties.

A session that cannot be smoothed (unreadable, no fixes, a model that does not fit it) is a
row with ``status = failed`` and its one-line error, and the others are still written: one
bad dive never costs a fleet run.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.research.executor import Executor
from drivers.errors import CompanionError, ConfigError

#: The columns of ``index.csv``.
INDEX_COLUMNS: tuple[str, ...] = (
    "session",
    "status",
    "error",
    "folder",
    "epochs",
    "duration_s",
    "fixes_used",
    "fixes_rejected",
    "start_latitude_deg",
    "start_longitude_deg",
    "end_latitude_deg",
    "end_longitude_deg",
    "rmse_m",
    "propagation_rmse_m",
    "mean_nees",
    "smoother_seconds",
)

#: At most this many vertices per dive in ``index.geojson`` (the per-session GeoJSON has all).
TRACK_POINTS = 2000


def find_sessions(paths: Sequence[str | Path]) -> list[Path]:
    """The session directories ``paths`` name (module docstring), in the order given, each
    directory's sessions sorted by name. Raises ConfigError for a path that does not exist,
    a directory without sessions, or two sessions of the same name (their output folders
    would collide)."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise ConfigError(f"{p}: not a session (no such file or directory)")
        if (p / "manifest.json").is_file():
            found.append(p)
            continue
        if not p.is_dir():
            raise ConfigError(f"{p}: not a session directory (no manifest.json)")
        inner = sorted(d for d in p.iterdir() if (d / "manifest.json").is_file())
        if not inner:
            raise ConfigError(f"{p}: neither a session (manifest.json) nor a folder of sessions")
        found += inner
    unique: dict[Path, Path] = {}  # the same session named twice is smoothed once
    for s in found:
        unique.setdefault(s.resolve(), s)
    names: dict[str, Path] = {}
    for s in unique.values():
        if s.name in names:
            raise ConfigError(
                f"two sessions named {s.name} ({names[s.name]} and {s}): their output folders "
                "would collide; smooth them in separate runs"
            )
        names[s.name] = s
    return list(unique.values())


@dataclass(frozen=True)
class SmoothJob:
    """One session of a fleet run: where it is, where its files go, and how to smooth it."""

    session: str
    out_dir: str
    model_path: str | None
    params_path: str | None
    plot: bool


def smooth_job(job: SmoothJob) -> dict[str, Any]:
    """Smooth one session (an executor job): its summary, or ``{"session", "error"}`` when
    the session cannot be smoothed (the error a single ``companion smooth`` would print)."""
    from companion.research.smooth import OUTPUT_FILES, smooth_session

    # A dive smoothed again starts clean: a failure must not leave the last run's track
    # beside its failed row.
    for name in OUTPUT_FILES:
        Path(job.out_dir, name).unlink(missing_ok=True)
    try:
        summary = smooth_session(
            job.session,
            job.out_dir,
            model_path=job.model_path,
            params_path=job.params_path,
            plot=job.plot,
        )
    except CompanionError as e:
        return {"session": job.session, "error": str(e).splitlines()[0]}
    return summary


def check_out(sessions: Sequence[Path], out_dir: str | Path) -> None:
    """Refuse an ``out_dir`` that is a recorded session or holds one of ``sessions`` (the
    index and the dives' folders would be written into the recordings): ConfigError."""
    out = Path(out_dir).resolve()
    if (out / "manifest.json").is_file():
        raise ConfigError(f"--out {out_dir} is a recorded session; a session is never written to")
    for s in sessions:
        if s.resolve().is_relative_to(out):
            raise ConfigError(
                f"--out {out_dir} holds the session {s.name} itself; write the outputs elsewhere"
            )


def smooth_fleet(
    sessions: Sequence[Path],
    out_dir: str | Path,
    executor: Executor,
    *,
    model_path: str | None = None,
    params_path: str | None = None,
    plot: bool = True,
    on_done: Callable[[str], None] | None = None,
) -> list[dict[str, str]]:
    """Smooth every session into ``out_dir/<session>/`` on ``executor`` and write the index
    (module docstring). Returns the index rows, in the order of ``sessions``; ``on_done``
    receives each session's name as it finishes."""
    check_out(sessions, out_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # Absolute paths: a cluster's workers share the storage, not the working directory.
    model = str(Path(model_path).resolve()) if model_path is not None else None
    params = str(Path(params_path).resolve()) if params_path is not None else None
    jobs = [
        SmoothJob(str(s.resolve()), str((out / s.name).resolve()), model, params, plot)
        for s in sessions
    ]
    summaries = executor.map(
        smooth_job,
        jobs,
        names=[f"smooth {s.name}" for s in sessions],
        on_done=None if on_done is None else (lambda i: on_done(sessions[i].name)),
    )
    tracks = [_track(Path(j.out_dir)) for j in jobs]  # each smoothed.csv read once
    rows = [
        index_row(s, Path(j.out_dir), out, t)
        for s, j, t in zip(summaries, jobs, tracks, strict=True)
    ]
    write_index(out, rows, tracks)
    return rows


def _num(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return f"{v:.10g}" if isinstance(v, float) else str(v)


def _deg(v: float) -> str:
    return f"{v:.8f}"  # 1 mm of latitude


def index_row(
    summary: dict[str, Any], folder: Path, root: Path, track: Sequence[tuple[float, float]]
) -> dict[str, str]:
    """The ``index.csv`` row of one session's summary (or error); ``folder`` its output
    folder inside ``root``, ``track`` its smoothed (lat, lon) (:func:`_track`)."""
    root = root.resolve()
    name = Path(summary["session"]).name
    if "error" in summary:
        return {c: "" for c in INDEX_COLUMNS} | {
            "session": name,
            "status": "failed",
            "error": summary["error"],
        }
    counts = summary.get("fix_counts", {})
    first, last = (track[0], track[-1]) if track else ((), ())
    con = summary.get("consistency") or {}
    return {
        "session": name,
        "status": "ok",
        "error": "",
        "folder": str(folder.relative_to(root)),
        "epochs": _num(summary["steps"]),
        "duration_s": _num(summary["duration_s"]),
        "fixes_used": _num(sum(v for k, v in counts.items() if k.endswith("_used"))),
        "fixes_rejected": _num(sum(v for k, v in counts.items() if k.endswith("_rejected"))),
        "start_latitude_deg": _deg(first[0]) if first else "",
        "start_longitude_deg": _deg(first[1]) if first else "",
        "end_latitude_deg": _deg(last[0]) if last else "",
        "end_longitude_deg": _deg(last[1]) if last else "",
        "rmse_m": _num(summary.get("rmse_m")),
        "propagation_rmse_m": _num(summary.get("propagation_rmse_m")),
        "mean_nees": _num(con.get("mean_nees")),
        "smoother_seconds": _num(summary.get("smoother_seconds")),
    }


def _track(folder: Path) -> list[tuple[float, float]]:
    """Every finite (lat, lon) of a session's ``smoothed.csv`` (empty without one)."""
    pts: list[tuple[float, float]] = []
    path = folder / "smoothed.csv"
    if not path.is_file():
        return pts
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            try:
                lat, lon = float(row["latitude_deg"]), float(row["longitude_deg"])
            except (KeyError, ValueError):
                continue
            if math.isfinite(lat) and math.isfinite(lon):
                pts.append((lat, lon))
    return pts


def _line(track: Sequence[tuple[float, float]]) -> list[list[float]]:
    """A track as GeoJSON ``[lon, lat]`` vertices, decimated to :data:`TRACK_POINTS`."""
    pts = [[round(lon, 8), round(lat, 8)] for lat, lon in track]
    if len(pts) > TRACK_POINTS:
        step = math.ceil(len(pts) / TRACK_POINTS)
        pts = pts[::step] + ([pts[-1]] if (len(pts) - 1) % step else [])
    return pts


def write_index(
    out: Path, rows: Sequence[dict[str, str]], tracks: Sequence[Sequence[tuple[float, float]]]
) -> None:
    """``index.csv`` and ``index.geojson`` of a fleet run (module docstring)."""
    with (out / "index.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=INDEX_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    features = []
    for row, points in zip(rows, tracks, strict=True):
        track = _line(points) if row["status"] == "ok" else []
        text = ("session", "status", "error", "folder")
        counts = ("epochs", "fixes_used", "fixes_rejected")
        props: dict[str, Any] = {
            k: (v if k in text else int(v) if k in counts else float(v))
            for k, v in row.items()
            if v != ""
        }
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": track}
                if len(track) >= 2
                else None,
                "properties": props,
            }
        )
    doc = {"type": "FeatureCollection", "features": features}
    (out / "index.geojson").write_text(json.dumps(doc, indent=1) + "\n")
