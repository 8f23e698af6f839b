"""GeoJSON and CSV of estimates and fixes, for GIS users (QGIS, ArcGIS, geojson.io).

One schema for every writer (``replay --geojson/--csv``, ``smooth``'s ``smoothed.geojson``,
``evaluate``'s ``gis/``; docs/session-format.md, "GeoJSON and CSV"). Both writers take the same
points: the estimated track (one GeoJSON ``LineString`` per estimator, named by the points'
``source``, plus one ``Point`` per estimate; CSV rows of kind ``estimate``) and the fixes
(``Point`` features / rows of kind ``fix``, ``source`` the sensor), WGS84 degrees (GeoJSON's
order: longitude, latitude). ``t_s`` is the time of validity on the clock the collection's
``clock`` names (:data:`CLOCKS`): UTC Unix seconds when the session knows its UTC anchor, else
the session's host clock (or, for an evaluation's tables, seconds from the trajectory's
start); ``sigma_m`` the 1-sigma horizontal figure, ``sqrt`` of the larger axis variance
(estimate: the estimator's, fix: the sensor's own accuracy). A writer may add properties of its
own after these (``extra``: the smoother's covariance, a fix's verdict), never rename them.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, slots=True)
class GeoPointRecord:
    """One estimate or fix in geodetic coordinates."""

    kind: str  # "estimate" | "fix"
    source: str
    t_s: float
    latitude_deg: float
    longitude_deg: float
    sigma_m: float | None
    extra: tuple[tuple[str, float | str | None], ...] = ()


#: What ``t_s`` counts, by the collection's ``clock``.
CLOCKS: dict[str, str] = {
    "utc": "UTC Unix seconds (the session's UTC anchor)",
    "host": "seconds on the session's host (monotonic) clock: the session has no UTC anchor",
    "trajectory": "seconds from the trajectory's first step (an evaluation's tables)",
}


def _num(v: float | None, nd: int) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, nd)


def write_geojson(
    path: str | Path,
    points: Sequence[GeoPointRecord],
    *,
    name: str = "track",
    clock: str = "utc",
) -> Path:
    """A FeatureCollection: each estimator's track as a LineString, every point as a Point.
    ``clock`` (a key of :data:`CLOCKS`) says what every ``t_s`` counts; ValueError otherwise."""
    if clock not in CLOCKS:
        raise ValueError(f"clock {clock!r}: one of {', '.join(CLOCKS)}")
    features: list[dict[str, object]] = []
    tracks: dict[str, list[GeoPointRecord]] = {}
    for p in points:
        if p.kind == "estimate":
            tracks.setdefault(p.source, []).append(p)
    for source, track in tracks.items():  # one LineString per estimator
        if len(track) < 2:
            continue
        features.append(
            {
                "type": "Feature",
                "geometry": {
                    "type": "LineString",
                    "coordinates": [
                        [round(p.longitude_deg, 9), round(p.latitude_deg, 9)] for p in track
                    ],
                },
                "properties": {
                    "kind": "track",
                    "source": source,
                    "name": name,
                    "points": len(track),
                },
            }
        )
    for p in points:
        features.append(
            {
                "type": "Feature",
                "geometry": {
                    "type": "Point",
                    "coordinates": [round(p.longitude_deg, 9), round(p.latitude_deg, 9)],
                },
                "properties": {
                    "kind": p.kind,
                    "source": p.source,
                    "t_s": _num(p.t_s, 6),
                    "sigma_m": _num(p.sigma_m, 4),
                    **dict(p.extra),
                },
            }
        )
    out = Path(path)
    out.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "name": name,
                "clock": clock,
                "clock_text": CLOCKS[clock],
                "features": features,
            }
        )
        + "\n",
        encoding="utf-8",
    )
    return out


CSV_COLUMNS = ("kind", "source", "t_s", "latitude_deg", "longitude_deg", "sigma_m")


def write_csv(path: str | Path, points: Sequence[GeoPointRecord]) -> Path:
    """One row per point, columns :data:`CSV_COLUMNS` (empty ``sigma_m`` when unknown)."""
    out = Path(path)
    with out.open("w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for p in points:
            w.writerow(
                [
                    p.kind,
                    p.source,
                    f"{p.t_s:.6f}",
                    f"{p.latitude_deg:.9f}",
                    f"{p.longitude_deg:.9f}",
                    "" if p.sigma_m is None or not math.isfinite(p.sigma_m) else f"{p.sigma_m:.4f}",
                ]
            )
    return out
