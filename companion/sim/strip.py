"""A copy of a recorded session without its reference: what an operator without RTK has.

Used to check that a reference-free pipeline (``--labels smoother``) never needs one: every
source marked ``extra.reference_only`` (the RTK track) is removed from the manifest with its
files, and so are a simulated session's ground-truth files (``truth.csv`` and
``usbl_pings.csv``, which hold the true positions; ``sim.json``, what the simulator drew for the
dive) and the manifest's pointers to them. Everything else is copied
byte for byte; the source session is only read.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from companion.session.format import MANIFEST
from companion.sim.dataset import MANIFEST as DATASET_MANIFEST
from companion.sim.dataset import load_dataset
from drivers.errors import ConfigError, SessionError

#: A simulated session's files that hold the truth: the true track, the true ping positions,
#: and what the simulator drew for the dive (its sensor errors, currents, hard iron).
TRUTH_FILES: tuple[str, ...] = ("truth.csv", "usbl_pings.csv", "sim.json")


def reference_sources(manifest: dict[str, Any]) -> list[str]:
    """The names of the manifest's reference-only sources."""
    sources = manifest.get("sources")
    if not isinstance(sources, dict):
        raise SessionError("manifest: 'sources' must be a table")
    return sorted(
        name
        for name, spec in sources.items()
        if isinstance(spec, dict)
        and isinstance(spec.get("extra"), dict)
        and spec["extra"].get("reference_only") is True
    )


def strip_reference(src: str | Path, dst: str | Path) -> list[str]:
    """Copy session ``src`` to ``dst`` (a new directory) without its reference; returns the
    names of the files left out. Raises SessionError for a directory that is not a session,
    ConfigError when ``dst`` exists."""
    s, d = Path(src), Path(dst)
    mpath = s / MANIFEST
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise SessionError(f"{s}: not a readable session ({e})") from e
    if not isinstance(manifest, dict):
        raise SessionError(f"{mpath}: not a session manifest")
    if d.exists():
        raise ConfigError(f"{d} exists; strip_reference writes a new directory")
    refs = reference_sources(manifest)
    for name in refs:
        del manifest["sources"][name]
    sim = manifest.get("extra", {}).get("simulator")
    if isinstance(sim, dict):
        sim.pop("truth", None)
        sim.pop("details", None)
    left_out: list[str] = []
    d.mkdir(parents=True)
    for p in sorted(s.iterdir()):
        if p.name == MANIFEST:
            continue
        if p.name.startswith((".table", ".labels")):
            continue  # caches of tables built with the reference
        if any(p.name.startswith(f"{name}.") for name in refs) or p.name in TRUTH_FILES:
            left_out.append(p.name)
            continue
        if p.is_dir():
            shutil.copytree(p, d / p.name)
        else:
            shutil.copy2(p, d / p.name)
    (d / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return left_out


def strip_dataset(
    src: str | Path, dst: str | Path, *, split: str = "train"
) -> dict[str, list[str]]:
    """Copy a data set (``dataset.json`` and its sessions) with the reference stripped from
    every session of ``split`` (``train``: what ``--labels smoother`` trains on; the test
    sessions keep theirs, for scoring); returns session -> the files left out."""
    s, d = Path(src), Path(dst)
    manifest = load_dataset(s)
    if d.exists():
        raise ConfigError(f"{d} exists; strip_dataset writes a new directory")
    d.mkdir(parents=True)
    out: dict[str, list[str]] = {}
    for t in manifest.get("trajectories", []):
        name = str(t["session"])
        if t.get("split") == split:
            out[name] = strip_reference(s / name, d / name)
        else:
            shutil.copytree(
                s / name, d / name, ignore=shutil.ignore_patterns(".table*", ".labels*")
            )
    manifest["stripped_reference"] = {"split": split, "sessions": sorted(out)}
    (d / DATASET_MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return out
