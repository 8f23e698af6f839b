"""Fit the bundled smoother parameters (``companion/data/default_smoother.json``).

Run:  .venv/bin/python bench/fit_default_smoother.py --out FILE [--per-scenario 2]
      [--folds 2] [--maxiter 4] [--popsize 3] [--data DIR]

Simulates the first ``--per-scenario`` *training* trajectories of each scenario (s1, s2) of the
``paper`` preset at 0.3 m (:func:`companion.sim.dataset.paper_specs`; the test trajectories
are never simulated, so they cannot leak in), decodes them through the drivers, and tunes the
post-mission smoother's noise on them with :func:`companion.fusion.gtsam_smoother.tune_fixed_lag`
and the batch runner (trajectory-level folds, seed 0): log10 of the position random walk, the
calibration drift, and the USBL / sonar variance scales. The fixed-lag window and the other
settings stay at the :class:`~companion.fusion.gtsam_smoother.SmootherParams` defaults. Then
the reported covariance's scale (``output_cov_scale``, what ``companion smooth`` multiplies the
marginals by): the mean NEES / 2 of the tuned smoother on the same trajectories (in-sample: the
noise was tuned on them too). The file records what it was fitted on, the fold scores, the
training NEES and the time taken.

Sized for a 2-core machine: every evaluation is a whole batch solve of every trajectory, so the
budget (trajectories x DE evaluations) is kept small; raise it where there is time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="parameter file to write")
    ap.add_argument("--per-scenario", type=int, default=2, help="training trajectories each")
    ap.add_argument("--folds", type=int, default=2)
    ap.add_argument("--maxiter", type=int, default=4)
    ap.add_argument("--popsize", type=int, default=3)
    ap.add_argument("--data", default=None, help="where the sessions go (default: temporary)")
    args = ap.parse_args()

    import dataclasses

    from companion.fusion.gtsam_batch import batch_positions, smooth_batch
    from companion.fusion.gtsam_smoother import default_prediction, save_params, tune_fixed_lag
    from companion.research.estimators import honest_scale
    from companion.research.table import build_table
    from companion.sim.dataset import build_dataset, paper_specs

    specs = []
    for scenario in ("s1", "s2"):
        group = [
            s
            for s in paper_specs()
            if s.scenario == scenario and s.depth_m == 0.3 and s.split == "train"
        ]
        specs += group[: args.per_scenario]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.data) if args.data else Path(tmp) / "data"
        t0 = time.perf_counter()
        if not (root / "dataset.json").exists():
            build_dataset(root, specs, preset="paper-subset", workers=2)
        trajs = [build_table(root / s.session)[0] for s in specs]
        rows = sum(t.n_steps for t in trajs)
        print(
            f"{len(trajs)} training trajectories ({rows} rows) in {time.perf_counter() - t0:.0f} s: "
            + ", ".join(s.session for s in specs),
            flush=True,
        )
        res = tune_fixed_lag(
            trajs,
            args.folds,
            0,
            maxiter=args.maxiter,
            popsize=args.popsize,
            runner=batch_positions,
        )
        t1 = time.perf_counter()
        runs = []
        for traj in trajs:
            run = smooth_batch(traj, res.params, default_prediction(traj))
            runs.append((traj, run.positions_ne_m, run.covariance_ne_m2))
        scale = honest_scale(runs)
        scale_seconds = time.perf_counter() - t1
    print(
        f"CV RMSE {res.mean_val_rmse:.3f} m (folds {[round(v, 3) for v in res.fold_scores]}), "
        f"{res.n_evals} evaluations in {res.seconds:.0f} s"
    )
    p = dataclasses.replace(res.params, output_cov_scale=scale)
    print(
        f"output_cov_scale {scale:.3g} (training mean NEES {2 * scale:.2f}, {scale_seconds:.0f} s)"
    )
    print(
        f"q_position_m2ps {p.q_position_m2ps:.3g}, q_scale_1ps = q_bias_rad2ps {p.q_scale_1ps:.3g}, "
        f"usbl_var_scale {p.usbl_var_scale:.3g}, sonar_var_scale {p.sonar_var_scale:.3g}"
    )
    info = {
        "fitted_on": [s.session for s in specs],
        "preset": "paper (training trajectories at 0.3 m; test never simulated)",
        "runner": "batch (post-mission smoother)",
        "folds": args.folds,
        "seed": 0,
        "maxiter": args.maxiter,
        "popsize": args.popsize,
        "cv_rmse_m": res.mean_val_rmse,
        "fold_scores_m": list(res.fold_scores),
        "n_evals": res.n_evals,
        "seconds": round(res.seconds, 1),
        "training_mean_nees": 2.0 * scale,
        "scale_seconds": round(scale_seconds, 1),
        "rows": rows,
    }
    path = save_params(args.out, p, info)
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
