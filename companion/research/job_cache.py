"""A cache of evaluate's training, tuning and calibration results, keyed by their inputs' content.

A second ``companion evaluate`` on the same data, settings and code reuses what the first one
trained instead of training it again. Each entry lives in ``WORK/cache/<key>/`` (a
``result.json`` and, for a trained model, its ``model.npz``); the key is a SHA-256 over:

* the **content** of every session file the job reads (every file of its session directories
  except the derived ``.table-*`` caches), hashed in full: no size/mtime shortcut, so a copied
  or touched data set still hits and an edited one never does;
* the job's settings (model, form, fold, protocol, :class:`TrainSettings`, EKF budget);
* the code: this package's version and a digest of the source of the packages evaluate runs
  (``companion``, ``models``, ``calib``, ``drivers``), and the numeric libraries' versions, so
  an edited trainer or a new torch never serves a stale model.

Results are written atomically (a temporary directory renamed into place): a run killed
mid-write leaves no half entry. Nothing here is global: a :class:`JobCache` is made per run.

Whole stages (the second half of this module): :func:`put_stage`/:func:`get_stage` store one
stage's outputs as a JSON body (kept in its key order: the report's row order) and named
arrays. The estimator stage (every estimator row on
the test cells) is a pure function of what it reads: the trained models (their job cache
keys, :attr:`~companion.research.stages.TrainedModels.keys`, which cover the training data's
content, the settings and the code), the tuned EKF, the calibrations, the training and test
trajectories' arrays, the bound's parameter file and the run's estimator settings. The key is
a digest of all of them under :class:`JobCache`'s code digest,
so an edited estimator, data set or setting never serves a stale row.

An entry holds the finished table (JSON), the calibrations the stage fitted beyond the
calibration stage's, its audit record, the text of the engine parameter files it wrote into
the work folder (written again on reuse, so ``companion run`` finds them), and the runs the
figures draw (the best online row and the bound, in the entry's arrays): not every row's run, which on
the paper preset would be hundreds of MB for nothing. The scoring stage's key is built the
same way (``what="scoring"``, the four test sets as its cells); its entry holds the tables and
the fused test positions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from calib.calibration import CalibrationResult, calibration_from_dict, calibration_to_dict
from companion import __version__
from drivers.errors import ConfigError
from models.base import FloatArray
from models.trajectory import Trajectory

#: Bump when the layout of an entry or the meaning of a key changes.
CACHE_FORMAT = 1
#: The packages whose source is part of every key.
_CODE_PACKAGES = ("companion", "models", "calib", "drivers")
_LIBRARIES = ("numpy", "scipy", "torch", "gtsam", "scikit-learn")


def file_digest(path: Path) -> str:
    """SHA-256 of one file's bytes."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def session_digest(path: Path) -> str:
    """SHA-256 over a session directory's files (names and bytes), derived caches excluded."""
    h = hashlib.sha256()
    for p in sorted(Path(path).iterdir()):
        if p.name.startswith(".") or not p.is_file():
            continue
        h.update(f"{p.name}\0{file_digest(p)}\0".encode())
    return h.hexdigest()


def code_digest() -> str:
    """SHA-256 over the source files of :data:`_CODE_PACKAGES`, the package and library
    versions and the Python version: what makes the same inputs give the same outputs."""
    h = hashlib.sha256(f"{CACHE_FORMAT}|{__version__}|{sys.version}".encode())
    for lib in _LIBRARIES:
        try:
            h.update(f"{lib}={version(lib)}|".encode())
        except PackageNotFoundError:
            h.update(f"{lib}=none|".encode())
    root = Path(__file__).resolve().parents[2]
    for pkg in _CODE_PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            h.update(f"{p.relative_to(root).as_posix()}\0{file_digest(p)}\0".encode())
    return h.hexdigest()


def trajectory_digest(traj: Trajectory) -> str:
    """SHA-256 over a loaded trajectory's name, feature names and arrays (what a calibration
    reads; cheap: the table is in memory)."""
    h = hashlib.sha256(f"{traj.name}|{','.join(traj.feature_names)}".encode())
    for f in dataclasses.fields(traj):
        v = getattr(traj, f.name)
        if isinstance(v, np.ndarray):
            h.update(f"{f.name}|{v.dtype.str}|{v.shape}".encode())
            h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()


def key_of(parts: Mapping[str, Any]) -> str:
    """The key of a JSON-able description of a job (sorted keys: order does not matter)."""
    text = json.dumps(parts, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@dataclass
class JobCache:
    """The entries under ``root`` (``WORK/cache``); ``enabled=False`` reads nothing (but still
    writes, so the next run can reuse: ``--no-cache`` forces a fresh run, not a cold cache).

    ``sessions``: session directory -> content digest, filled on first use in this run."""

    root: Path
    enabled: bool = True
    code: str = field(default_factory=code_digest)
    sessions: dict[str, str] = field(default_factory=dict)

    def digest_of(self, paths: Iterable[Path]) -> list[str]:
        """The content digests of these session directories (each hashed once per run)."""
        out = []
        for p in paths:
            k = str(Path(p).resolve())
            if k not in self.sessions:
                self.sessions[k] = session_digest(Path(p))
            out.append(self.sessions[k])
        return out

    def key(self, parts: Mapping[str, Any]) -> str:
        """The key of a job described by ``parts`` under this run's code."""
        return key_of({"code": self.code, **parts})

    def get(self, key: str) -> tuple[dict[str, Any], Path | None] | None:
        """``(result, model file or None)`` of entry ``key``, or None (a miss, or disabled)."""
        if not self.enabled:
            return None
        entry = self.root / key
        try:
            result = json.loads((entry / "result.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        model = entry / "model.npz"
        if result.get("has_model") and not model.is_file():
            return None
        return result, (model if result.get("has_model") else None)

    def put(self, key: str, result: Mapping[str, Any], model: Path | None = None) -> None:
        """Store ``result`` (JSON-able) and a copy of ``model`` as entry ``key``; an entry that
        cannot be written (read-only work directory) is skipped: the run goes on uncached."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(dir=self.root, prefix=".tmp-"))
        except OSError:
            return
        try:
            payload = {**result, "has_model": model is not None}
            (tmp / "result.json").write_text(
                json.dumps(payload, sort_keys=True, allow_nan=True), encoding="utf-8"
            )
            if model is not None:
                shutil.copyfile(model, tmp / "model.npz")
            dest = self.root / key
            if dest.exists():
                shutil.rmtree(dest, ignore_errors=True)
            os.replace(tmp, dest)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------------------------------------------------
# Whole stages: the test scoring and the estimator rows
# ------------------------------------------------------------------------------------------
#: The runs of one estimator stage, by ``(row, trajectory)``: positions and covariances.
Runs = Mapping[tuple[str, str], tuple[FloatArray, FloatArray]]
#: Calibrations per label and method.
Added = Mapping[str, Mapping[str, CalibrationResult]]


def _digests(trajs: Sequence[Trajectory]) -> list[list[str]]:
    return [[t.name, trajectory_digest(t)] for t in trajs]


def stage_key(
    cache: JobCache,
    *,
    what: str = "estimators",
    model_keys: Mapping[str, str],
    ekf_params: Any,
    calibrations: Mapping[str, Mapping[str, CalibrationResult]],
    training: Mapping[str, Sequence[Trajectory]],
    cells: Mapping[str, Sequence[Trajectory]],
    settings: Mapping[str, Any],
    smoother_params: str | None,
) -> str:
    """The key of one estimator stage (see the module docstring for what it covers)."""
    return cache.key(
        {
            "what": what,
            "models": dict(sorted(model_keys.items())),
            "ekf": dataclasses.asdict(ekf_params),
            "calibrations": {
                lbl: {m: calibration_to_dict(c) for m, c in sorted(per.items())}
                for lbl, per in sorted(calibrations.items())
            },
            "training": {k: _digests(v) for k, v in sorted(training.items())},
            "cells": {k: _digests(v) for k, v in cells.items()},
            "settings": dict(settings),
            "smoother_params": (
                None if smoother_params is None else file_digest(Path(smoother_params))
            ),
        }
    )


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def put_stage(
    cache: JobCache, key: str, body: Mapping[str, Any], arrays: Mapping[str, FloatArray]
) -> None:
    """Store a stage's JSON-able ``body`` and ``arrays`` under ``key``; a body JSON cannot
    hold is not cached (the run goes on)."""
    try:
        # One JSON string: the cache sorts a result's keys, and a table's row order is the
        # report's.
        text = json.dumps(body, default=_plain, allow_nan=True)
    except TypeError:
        return
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "arrays.npz"
        np.savez(npz, **arrays)  # type: ignore[arg-type]
        cache.put(key, {"body": text}, npz)


def get_stage(cache: JobCache, key: str) -> tuple[Any, dict[str, FloatArray]] | None:
    """``(body, arrays)`` of a stage stored under ``key``, or None (a miss, disabled, or an
    unreadable entry)."""
    hit = cache.get(key)
    if hit is None or hit[1] is None:
        return None
    try:
        body = json.loads(hit[0]["body"])
        with np.load(hit[1]) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile):
        return None
    return body, arrays


def _figure_runs(table: Mapping[str, Any], runs: Runs) -> dict[tuple[str, str], Any]:
    """The runs :func:`companion.research.figures.band_figures` draws."""
    keep = {table.get("best_online"), "smoother"}
    return {k: v for k, v in runs.items() if k[0] in keep}


def store(
    cache: JobCache,
    key: str,
    work: Path,
    table: Mapping[str, Any],
    runs: Runs,
    added: Added,
    audit: Mapping[str, Sequence[str]],
) -> None:
    """Put one stage's outputs under ``key``; a result JSON cannot hold is not cached."""
    engine = table.get("engine_files", {})
    files: dict[str, str] = {}
    for entry in engine.values():
        for name, path in entry.items():
            if name.endswith("_params"):
                p = Path(path)
                files[p.name] = p.read_text(encoding="utf-8")
    kept = _figure_runs(table, runs)
    arrays: dict[str, FloatArray] = {}
    for i, (pos, cov) in enumerate(kept.values()):
        arrays[f"p{i}"] = pos
        arrays[f"c{i}"] = cov
    body = {
        "table": table,
        "added": {
            lbl: {m: calibration_to_dict(c) for m, c in per.items()} for lbl, per in added.items()
        },
        "audit": {k: list(v) for k, v in audit.items()},
        "files": files,
        "runs": [list(k) for k in kept],
    }
    put_stage(cache, key, body, arrays)


@dataclasses.dataclass(frozen=True)
class Reused:
    """One stage's outputs as a cache entry held them (the engine files written again)."""

    table: dict[str, Any]
    runs: dict[tuple[str, str], tuple[FloatArray, FloatArray]]
    added: dict[str, dict[str, CalibrationResult]]
    audit: dict[str, list[str]]


def load(cache: JobCache, key: str, work: Path) -> Reused | None:
    """The stage's outputs under ``key``, or None (a miss, disabled, or an unreadable
    entry). Writes the entry's engine parameter files into ``work`` and points the table's
    ``engine_files`` there."""
    got = get_stage(cache, key)
    if got is None:
        return None
    result, z = got
    try:
        runs = {
            (row, traj): (z[f"p{i}"], z[f"c{i}"]) for i, (row, traj) in enumerate(result["runs"])
        }
        added = {
            lbl: {m: calibration_from_dict(d) for m, d in per.items()}
            for lbl, per in result["added"].items()
        }
        table = result["table"]
        for name, text in result["files"].items():
            (work / name).write_text(text, encoding="utf-8")
        for entry in table.get("engine_files", {}).values():
            for name, path in entry.items():
                if name == "model" or name.endswith("_params"):
                    entry[name] = str(work / Path(path).name)
    except (OSError, ValueError, KeyError, TypeError, ConfigError):
        return None
    return Reused(table, runs, added, result["audit"])
