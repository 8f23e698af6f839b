"""Data-set presets: many simulated sessions plus a manifest with a trajectory-level split.

``paper`` (the source paper's experiments, sized for a 2-core machine):

* model comparison at 0.3 m: scenarios ``s1`` and ``s2``, 12 trajectories each, 4 of them
  test (with 2 test trajectories per cell the orderings of close models were a coin toss);
* depth study at 0.6 m and 0.9 m: ``s1`` and ``s2``, 6 trajectories each per depth, 2 test;
* durations drawn uniformly in 120..220 s, speeds in 0.7..1.3 m/s, seeds consecutive from
  ``base_seed``: about 4180 s (84 000 rows at 20 Hz) at 0.3 m and 4300 s more at 0.6 + 0.9 m.
  The training sets are as large as with the former 10/5 trajectories (8 and 4 per group);
  only the test sets grew.

``--small`` keeps the same structure with 2 trajectories per group of 15 s, 1 test (for tests).

Each (scenario, depth) group is split at trajectory level, its test trajectories chosen by a
generator of ``base_seed``. The manifest ``DIR/dataset.json`` is documented in
``docs/simulator.md``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.sim.simulator import SIMULATOR_VERSION, SimConfig, simulate, with_overrides
from drivers.errors import ConfigError

DATASET_FORMAT = "companion-dataset"
DATASET_VERSION = 1
MANIFEST = "dataset.json"
DEFAULT_BASE_SEED = 2026


@dataclass(frozen=True)
class TrajectorySpec:
    """One trajectory of a data set: its session directory (relative) and its settings."""

    session: str
    scenario: str
    depth_m: float
    seed: int
    duration_s: float
    speed_mps: float
    split: str
    purpose: str


#: The data-set presets and the simulator settings each adds to the paper's sessions (the
#: command line's ``--set`` wins over them): ``paper-outages`` is the paper preset whose DVL
#: loses the bottom for 20-60 s about 20 times an hour (the outage study of the report).
PRESETS: dict[str, dict[str, float]] = {
    "paper": {},
    "paper-outages": {"dvl.outage_per_h": 20.0, "dvl.outage_mean_s": 40.0},
}


def paper_specs(small: bool = False, base_seed: int = DEFAULT_BASE_SEED) -> list[TrajectorySpec]:
    """The trajectories of the ``paper`` preset (see the module docstring)."""
    rng = np.random.default_rng(np.random.SeedSequence([base_seed, 1]))
    groups: list[tuple[str, float, int, int, str]] = []  # scenario, depth, count, test, purpose
    (per_03, test_03), (per_depth, test_depth) = ((2, 1), (2, 1)) if small else ((12, 4), (6, 2))
    for scenario in ("s1", "s2"):
        groups.append((scenario, 0.3, per_03, test_03, "model_comparison"))
    for depth in (0.6, 0.9):
        for scenario in ("s1", "s2"):
            groups.append((scenario, depth, per_depth, test_depth, "depth_study"))
    specs: list[TrajectorySpec] = []
    seed = base_seed * 1000
    for scenario, depth, count, n_test, purpose in groups:
        test = set(rng.permutation(count)[:n_test].tolist())
        for k in range(count):
            duration = 15.0 if small else float(round(rng.uniform(120.0, 220.0)))
            speed = float(round(rng.uniform(0.7, 1.3), 2))
            specs.append(
                TrajectorySpec(
                    session=f"{scenario}_d{round(depth * 10):02d}_{k:02d}",
                    scenario=scenario,
                    depth_m=depth,
                    seed=seed,
                    duration_s=duration,
                    speed_mps=speed,
                    split="test" if k in test else "train",
                    purpose=purpose,
                )
            )
            seed += 1
    return specs


def _build_one(
    spec: TrajectorySpec, root: str, overrides: dict[str, Any], created_utc: str
) -> dict[str, Any]:
    from companion.sim.session_out import write_session

    cfg = with_overrides(
        SimConfig(
            scenario=spec.scenario,
            depth_m=spec.depth_m,
            duration_s=spec.duration_s,
            speed_mps=spec.speed_mps,
            seed=spec.seed,
            created_utc=created_utc,
        ),
        overrides,
    )
    res = simulate(cfg)
    path = write_session(res, Path(root) / spec.session)
    with open(path / "sim.json", encoding="utf-8") as fh:
        details = json.load(fh)
    return {
        "session": spec.session,
        "truth_rows": details["truth"]["rows"],
        "counts": details["counts"],
    }


def _created_utc(index: int) -> str:
    """A distinct, deterministic recording time per trajectory (10 minutes apart, from 08:00)."""
    minutes = 8 * 60 + 10 * index
    day = 1 + minutes // (24 * 60)
    minutes %= 24 * 60
    return f"2026-06-{day:02d}T{minutes // 60:02d}:{minutes % 60:02d}:00Z"


def build_dataset(
    out_dir: str | Path,
    specs: Iterable[TrajectorySpec],
    *,
    preset: str = "custom",
    small: bool = False,
    base_seed: int = DEFAULT_BASE_SEED,
    overrides: dict[str, Any] | None = None,
    workers: int | None = None,
    on_done: Callable[[str], None] | None = None,
) -> Path:
    """Simulate every trajectory into ``out_dir/<session>`` and write ``out_dir/dataset.json``.

    ``workers`` processes (default: the CPU count, at most 4) build the sessions in parallel; the result does not depend on their number or order. ``on_done`` is
    called with each finished session name (for a progress bar). Raises ConfigError when
    ``out_dir`` already holds a data set, and SessionError when a session exists already.
    """
    root = Path(out_dir)
    if (root / MANIFEST).exists():
        raise ConfigError(f"{root}: a data set exists here already ({MANIFEST})")
    root.mkdir(parents=True, exist_ok=True)
    specs = list(specs)
    names = [s.session for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError("data set: session names must be unique")
    ov = dict(overrides or {})
    with_overrides(SimConfig(), ov)  # fail early on a bad key
    n_workers = workers if workers is not None else min(4, os.cpu_count() or 1)
    results: dict[str, dict[str, Any]] = {}
    if n_workers <= 1 or len(specs) <= 1:
        for i, spec in enumerate(specs):
            results[spec.session] = _build_one(spec, str(root), ov, _created_utc(i))
            if on_done is not None:
                on_done(spec.session)
    else:
        with ProcessPoolExecutor(max_workers=n_workers) as pool:
            futures = {
                pool.submit(_build_one, spec, str(root), ov, _created_utc(i)): spec.session
                for i, spec in enumerate(specs)
            }
            for fut in as_completed(futures):
                out = fut.result()
                results[out["session"]] = out
                if on_done is not None:
                    on_done(out["session"])
    manifest = dataset_manifest(
        specs, results, preset=preset, small=small, base_seed=base_seed, overrides=ov
    )
    tmp = root / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, root / MANIFEST)
    return root / MANIFEST


def dataset_manifest(
    specs: list[TrajectorySpec],
    results: dict[str, dict[str, Any]],
    *,
    preset: str,
    small: bool,
    base_seed: int,
    overrides: dict[str, Any],
) -> dict[str, Any]:
    """The ``dataset.json`` content (see docs/simulator.md)."""
    trajectories = []
    rows: dict[str, dict[str, int]] = {}
    for spec in specs:
        r = results[spec.session]
        entry = {**spec.__dict__, "truth_rows": r["truth_rows"]}
        trajectories.append(entry)
        key = f"{spec.depth_m:.1f}"
        rows.setdefault(key, {"train": 0, "test": 0})
        rows[key][spec.split] += int(r["truth_rows"])
    return {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "simulator_version": SIMULATOR_VERSION,
        "preset": preset,
        "small": small,
        "base_seed": base_seed,
        "overrides": overrides,
        "split": "trajectory-level, 8/4 (0.3 m) and 4/2 (0.6, 0.9 m) per scenario",
        "trajectories": trajectories,
        "rows_20hz_by_depth": rows,
    }


def load_dataset(path: str | Path) -> dict[str, Any]:
    """Read ``dataset.json`` (a directory or the file itself); ConfigError if not one."""
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: not a readable data-set manifest: {e}") from e
    if not isinstance(data, dict) or data.get("format") != DATASET_FORMAT:
        raise ConfigError(f"{p}: 'format' must be {DATASET_FORMAT!r}")
    return data
