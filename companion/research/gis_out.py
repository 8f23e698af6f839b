"""GeoJSON / CSV of the evaluation's test tracks, for GIS users: per test trajectory, the
corrected estimates of every compared model (Algorithm 1 with its fitted weights) and the
USBL and sonar fixes, in WGS84 through the session's own origin. ``t_s`` is seconds from the
trajectory's first step (tables keep no absolute time)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.session.format import SessionReader
from companion.session.gis import GeoPointRecord, write_csv, write_geojson
from drivers.geodesy import GeoPoint, LocalFrame
from models.trajectory import Trajectory


def write_test_tracks(
    report: Path,
    by_scenario: Mapping[str, Sequence[Trajectory]],
    corrected: Mapping[str, Mapping[str, Sequence[Any]]],
    sessions: Mapping[str, Path],
) -> list[str]:
    """``REPORT/gis/<trajectory>.geojson`` and ``.csv``; returns the files written (relative)."""
    out_dir = report / "gis"
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    for sc, trajs in by_scenario.items():
        for i, traj in enumerate(trajs):
            origin = SessionReader(sessions[traj.name]).origin
            if not origin:
                continue
            local = LocalFrame(
                GeoPoint(float(origin["latitude_deg"]), float(origin["longitude_deg"]))
            )
            t = np.concatenate([[0.0], np.cumsum(traj.dt_s)[:-1]])
            points: list[GeoPointRecord] = []
            for label, runs in corrected.get(sc, {}).items():
                pos = np.asarray(runs[i])
                for k in range(0, len(pos), 10):  # 2 Hz is plenty for a map
                    if np.all(np.isfinite(pos[k])):
                        lat, lon = local.to_geodetic(float(pos[k, 0]), float(pos[k, 1]))
                        points.append(
                            GeoPointRecord("estimate", label, float(t[k]), lat, lon, None)
                        )
            for kind in ("usbl", "sonar"):
                ne, var = getattr(traj, f"{kind}_ne"), getattr(traj, f"{kind}_var_m2")
                for j in np.flatnonzero(np.all(np.isfinite(ne), axis=1)).tolist():
                    lat, lon = local.to_geodetic(float(ne[j, 0]), float(ne[j, 1]))
                    sd = float(np.sqrt(var[j])) if np.isfinite(var[j]) else None
                    points.append(GeoPointRecord("fix", kind, float(t[j]), lat, lon, sd))
            write_geojson(
                out_dir / f"{traj.name}.geojson", points, name=traj.name, clock="trajectory"
            )
            write_csv(out_dir / f"{traj.name}.csv", points)
            written += [f"gis/{traj.name}.geojson", f"gis/{traj.name}.csv"]
    return written
