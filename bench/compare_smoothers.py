"""Accuracy and consistency of the GTSAM smoothers beside the project's online estimators.

Run:  .venv/bin/python bench/compare_smoothers.py --data DIR [--fixed-lag-params F]
      [--batch-params F] [--out JSON]

On a data set of ``companion simulate --preset paper``: everything that is fitted or tuned
sees the 0.3 m *training* trajectories only (5 trajectory-level folds, seed 0, as
``companion evaluate``): Algorithm 1's alpha/beta for dead reckoning, the adaptive gated weight
(the bundled ``default_fusion.json`` is that fit; it is refitted here), the EKF noise
(``tune_ekf``, evaluate's budget: popsize 4, 8 generations) and, unless parameter files are
given, the fixed-lag and batch smoothers' noise (``tune_fixed_lag``). Then every estimator runs
on the test trajectories of each (scenario, depth) cell: pooled RMSE (m) per cell, and the
consistency of the reported covariance (mean NEES with its 95 % band, share beyond 3 sigma).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="data set directory (dataset.json)")
    ap.add_argument("--fixed-lag-params", default=None, help="tuned fixed-lag parameter file")
    ap.add_argument("--batch-params", default=None, help="tuned batch parameter file")
    ap.add_argument("--out", default=None, help="write every number as JSON here")
    ap.add_argument("--folds", type=int, default=5, help="K trajectory-level folds (default 5)")
    ap.add_argument(
        "--generations", type=int, default=None, help="DE generations of every tuning (smoke)"
    )
    args = ap.parse_args()

    from threadpoolctl import threadpool_limits

    from calib.alpha_beta import fit_adaptive, fit_alpha_beta
    from calib.metrics import consistency_pooled, covariance_from_variances, rmse_pooled
    from companion.fusion.ekf import run_ekf, tune_ekf
    from companion.fusion.fusion_estimator import replay_trajectory
    from companion.fusion.gtsam_batch import batch_positions, smooth_batch
    from companion.fusion.gtsam_smoother import (
        default_prediction,
        load_params,
        run_fixed_lag,
        tune_fixed_lag,
    )
    from companion.research.pipeline import (
        SONAR_SCALE_BOUNDS,
        fuse,
        load_tables,
        method_options,
        read_dataset,
        select,
    )

    _, entries = read_dataset(args.data)
    train_e = select(entries, split="train", depths_m=[0.3])
    train = load_tables(train_e, depth_aware=False)
    names = [t.name for t in train]
    print(f"training (0.3 m): {len(train)} trajectories: {', '.join(names)}", flush=True)
    preds = [default_prediction(t) for t in train]
    data = list(zip(train, preds, strict=True))
    out: dict[str, Any] = {"training": names, "tuning": {}, "cells": {}}
    with threadpool_limits(1):
        t0 = time.perf_counter()
        k = args.folds
        gen = {} if args.generations is None else {"maxiter": args.generations}
        a1 = fit_alpha_beta(data, k, 0, **gen)
        ad = fit_adaptive(
            data, k, 0, options=method_options("adaptive_gated"), **gen,
            log10_sonar_scale_bounds=SONAR_SCALE_BOUNDS,
        )  # fmt: skip
        ekf = tune_ekf(train, folds=k, seed=0, **({"maxiter": 8} | gen), popsize=4)
        out["tuning"]["algorithm1"] = {
            "alpha": a1.alpha,
            "beta": a1.beta,
            "cv_rmse_m": a1.mean_val_rmse,
        }
        out["tuning"]["adaptive_gated"] = {"cv_rmse_m": ad.mean_val_rmse}
        out["tuning"]["ekf"] = {
            "cv_rmse_m": ekf.mean_val_rmse,
            "params": dataclasses.asdict(ekf.params),
        }
        print(
            f"fitted Algorithm 1, adaptive gated, EKF in {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
        if args.fixed_lag_params:
            fl = load_params(args.fixed_lag_params)
        else:
            fl = tune_fixed_lag(train, k, 0, **gen).params
        if args.batch_params:
            bp = load_params(args.batch_params)
        else:
            bp = tune_fixed_lag(train, k, 0, runner=batch_positions, **gen).params
    out["tuning"]["fixed_lag"] = fl.to_dict()
    out["tuning"]["batch"] = bp.to_dict()
    lat_opts = dataclasses.replace(ad.options, latency_compensation=True)

    cells = sorted({(e.scenario, e.depth_m) for e in entries if e.split == "test"})
    header = f"{'cell':<10}" + "".join(
        f"{c:>16}" for c in ("DR+Alg1", "DR+adapt+gate+lat", "EKF", "fixed-lag", "batch")
    )
    print(header)
    for sc, depth in cells:
        test = load_tables(
            select(entries, split="test", scenario=sc, depths_m=[depth]), depth_aware=False
        )
        runs: dict[str, list[tuple[np.ndarray, np.ndarray | None, np.ndarray]]] = {}
        ticks = []
        for traj in test:
            pred = default_prediction(traj)
            alg1 = fuse(traj, pred, a1.params)
            eng = replay_trajectory(traj, pred, ad.params, lat_opts)
            e = run_ekf(traj, ekf.params)
            f = run_fixed_lag(traj, fl, pred)
            b = smooth_batch(traj, bp, pred)
            ticks.append(f.tick_s[100:])
            for key, pos, cov in (
                ("DR+Alg1", alg1, None),
                (
                    "DR+adapt+gate+lat",
                    eng.positions_ne_m,
                    covariance_from_variances(eng.variance_ne_m2),
                ),
                ("EKF", e.positions_ne_m, covariance_from_variances(e.variance_ne_m2)),
                ("fixed-lag", f.positions_ne_m, f.covariance_ne_m2),
                ("batch", b.positions_ne_m, b.covariance_ne_m2),
            ):
                runs.setdefault(key, []).append((pos, cov, traj.truth_ne))
        cell: dict[str, Any] = {"trajectories": [t.name for t in test]}
        line = f"{sc}@{depth:.1f}m".ljust(10)
        for key, rs in runs.items():
            r = rmse_pooled([(p, t) for p, _, t in rs])
            entry: dict[str, Any] = {"rmse_m": r}
            if rs[0][1] is not None:
                entry["consistency"] = consistency_pooled(
                    [(p, c, t) for p, c, t in rs if c is not None]
                ).as_dict()
            cell[key] = entry
            line += f"{r:16.3f}"
        tick = np.concatenate(ticks) * 1e3
        cell["fixed_lag_tick_ms"] = {
            "p50": float(np.percentile(tick, 50)),
            "p99": float(np.percentile(tick, 99)),
        }
        out["cells"][f"{sc}@{depth:.1f}"] = cell
        print(line, flush=True)
    print("\nconsistency (mean NEES [95 % band], share beyond 3 sigma; honest: 2, 1.1 %):")
    for name, cell in out["cells"].items():
        parts = []
        for key in ("DR+adapt+gate+lat", "EKF", "fixed-lag", "batch"):
            c = cell[key]["consistency"]
            lo, hi = c["nees_band_95"]
            parts.append(
                f"{key} {c['mean_nees']:.2f} [{lo:.2f},{hi:.2f}] {100 * c['beyond_3_sigma']:.1f}%"
            )
        print(f"  {name}: " + "; ".join(parts))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
        print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
