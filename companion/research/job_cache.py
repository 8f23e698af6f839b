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
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from companion import __version__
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
