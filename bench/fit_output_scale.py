"""Fit the bundled engine's reported-variance scale (``FusionOptions.output_var_scale``).

Run:  .venv/bin/python bench/fit_output_scale.py --data DIR [--calibration FILE] [--write]

``DIR`` is the data set the calibration was fitted on (``companion simulate --preset paper``;
its ``dataset.json`` names the trajectories). The calibration's own folds (stored in the file)
say which trajectories were held out of which fold; every held-out trajectory is replayed
through the online engine with the calibration's weights
(:func:`companion.research.pipeline.held_out_runs`), and the scale is set so that the mean
2-D NEES of the reported covariance is 2 (:func:`companion.research.pipeline.fit_output_scale`,
the same mechanism ``evaluate`` uses). Test trajectories and the dives an acceptance is measured
on are never used.

Printed: the scale, and with scale 1 and with the fitted scale the mean NEES / 2 and the share
of estimates whose horizontal error is beyond 3 sigma of the worst axis. ``--write`` stores the
scale in the calibration file's ``options`` (the bundled engine's by default), which is where
the engine reads it from; an ``[engine] output_var_scale`` in a config overrides it (and says so).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calib.blend import FusionOptions, FusionParams
from models.trajectory import Trajectory


def beyond_3sigma(
    runs: Sequence[tuple[Trajectory, Any]], params: FusionParams, options: FusionOptions
) -> float:
    """Share of rows whose horizontal error exceeds 3 sigma of the worst reported axis."""
    from companion.fusion.fusion_estimator import replay_trajectory

    beyond, rows = 0, 0
    for traj, pred in runs:
        fr = replay_trajectory(traj, pred, params, options)
        ok = np.all(np.isfinite(traj.truth_ne), axis=1) & np.all(
            np.isfinite(fr.variance_ne_m2), axis=1
        )
        err = np.hypot(*(fr.positions_ne_m[ok] - traj.truth_ne[ok]).T)
        sigma = np.sqrt(np.max(fr.variance_ne_m2[ok], axis=1))
        beyond += int(np.sum(err > 3.0 * sigma))
        rows += int(ok.sum())
    return beyond / rows if rows else math.nan


def main() -> None:
    from calib.calibration import load_calibration
    from companion.config import BUNDLED_CALIBRATION
    from companion.research.pipeline import (
        engine_nees,
        fit_output_scale,
        held_out_runs,
        load_tables,
        read_dataset,
    )
    from models.dead_reckoning import DeadReckoning

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="the calibration's data set")
    ap.add_argument("--calibration", type=Path, default=BUNDLED_CALIBRATION)
    ap.add_argument("--write", action="store_true", help="store the scale in the calibration")
    args = ap.parse_args()
    t0 = time.perf_counter()
    cal = load_calibration(args.calibration)
    names = {n for f in cal.folds for n in (*f.fit, *f.validation)}
    _, entries = read_dataset(args.data)
    chosen = [e for e in entries if e.session in names]
    missing = names - {e.session for e in chosen}
    if missing:
        ap.error(f"{args.data} lacks the calibration's trajectories {sorted(missing)}")
    training = load_tables(chosen, depth_aware=False)
    model = DeadReckoning()
    preds = [model.predict(t.x, t.dt_s) for t in training]
    runs = held_out_runs(cal, training, preds)
    base = dataclasses.replace(cal.options, output_var_scale=1.0)
    fitted = fit_output_scale(runs, cal.params, base)
    for label, opts in (("scale 1", base), (f"scale {fitted.output_var_scale:.3f}", fitted)):
        nees, rows = engine_nees(runs, cal.params, opts)
        share = beyond_3sigma(runs, cal.params, opts)
        print(
            f"{label:<12}: mean NEES/2 {nees / 2:.3f}, beyond 3 sigma {100 * share:.2f} % "
            f"over {rows} rows of {len(runs)} held-out runs"
        )
    scale = round(fitted.output_var_scale, 3)
    print(f"\noutput_var_scale = {scale}  ({time.perf_counter() - t0:.1f} s)")
    if args.write:
        d = json.loads(args.calibration.read_text())
        d["options"]["output_var_scale"] = scale
        args.calibration.write_text(json.dumps(d, indent=2, sort_keys=True) + "\n")
        print(f"written into {args.calibration}")


if __name__ == "__main__":
    main()
