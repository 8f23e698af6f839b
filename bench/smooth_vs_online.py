"""``companion smooth`` on one session beside every online estimator on the same session.

Run:  .venv/bin/python bench/smooth_vs_online.py [--session DIR] [--params FILE]
      [--train-data DIR] [--out JSON]

Without ``--session`` the demo's dive (``companion demo``: scenario s1, 0.3 m, 120 s, seed 1)
is simulated into a temporary directory. The post-mission smoother runs exactly as
``companion smooth`` does (:func:`companion.research.smooth.smooth_session`, every file
written); the online estimators run on the table of the same session, with dead
reckoning's increments:

* dead reckoning + Algorithm 1: alpha/beta that minimise the RMSE *on this session*
  (Nelder-Mead from the paper preset fit 0.945 / 1.0): an oracle, in the online method's favour;
* dead reckoning + adaptive weight + gating + latency compensation: the bundled
  ``default_fusion.json`` (fitted on the paper preset's training trajectories);
* the EKF (:func:`companion.fusion.ekf.run_ekf`: error-state, calibration states, fixes at
  their time of validity) with its default noise, and with its noise tuned by differential
  evolution *on this session* (an oracle again);
* the GTSAM fixed-lag smoother's online output, with the same parameter file as the batch;
* with ``--train-data DIR`` (sessions in subdirectories, e.g. those the bundled smoother file
  was fitted on, ``bench/fit_default_smoother.py --data DIR``): Algorithm 1's alpha/beta
  (``fit_alpha_beta``) and the EKF noise (``tune_ekf``, with its output covariance scale)
  fitted on those trajectories (2 folds, seed 0): the fair rows, same training as the smoother.

Printed: RMSE (m) against the session's RTK reference, each estimator's ratio to the
smoother's, and the mean NEES / share beyond 3 sigma where an estimator reports a covariance.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _demo_session(tmp: Path) -> Path:
    from companion.cli.demo import write_demo_session

    return write_demo_session(tmp / "session")


def compare(
    session: Path, params_path: str | None, out_dir: Path, train_dir: Path | None = None
) -> dict[str, Any]:
    """Every number of the module docstring, as a dict."""
    from scipy.optimize import minimize

    from calib.algorithm1 import algorithm1_vectorized
    from calib.alpha_beta import fit_alpha_beta
    from calib.calibration import load_calibration
    from calib.metrics import consistency, covariance_from_variances, rmse
    from calib.search import run_de
    from companion.config import BUNDLED_CALIBRATION
    from companion.fusion.ekf import (
        TUNED,
        EkfInputs,
        EkfParams,
        params_from,
        run_ekf,
        run_ekf_batch,
        tune_ekf,
    )
    from companion.fusion.fusion_estimator import replay_trajectory
    from companion.fusion.gtsam_smoother import default_prediction, load_params, run_fixed_lag
    from companion.research.smooth import BUNDLED_SMOOTHER, smooth_session
    from companion.research.table import build_table

    t0 = time.perf_counter()
    summary = smooth_session(session, out_dir, params_path=params_path)
    smooth_s = time.perf_counter() - t0
    traj, _ = build_table(session)
    truth = traj.truth_ne
    pred = default_prediction(traj)
    inc = pred.increment_m
    rows: dict[str, dict[str, Any]] = {}

    def entry(name: str, pos: np.ndarray, cov: np.ndarray | None, note: str) -> None:
        e: dict[str, Any] = {"rmse_m": rmse(pos, truth), "note": note}
        if cov is not None:
            c = consistency(pos, cov, truth)
            e["mean_nees"] = c.mean_nees
            e["beyond_3_sigma"] = c.beyond_sigma[2]
        rows[name] = e

    def alg1_rmse(ab: np.ndarray) -> float:
        a, b = (float(np.clip(v, 0.0, 1.0)) for v in ab)
        pos = algorithm1_vectorized(inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, a, b)
        return rmse(pos, truth)

    best = minimize(alg1_rmse, np.array([0.945, 1.0]), method="Nelder-Mead")
    a, b = (float(np.clip(v, 0.0, 1.0)) for v in best.x)
    entry(
        "DR + Algorithm 1 (alpha/beta best on this session)",
        algorithm1_vectorized(inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, a, b),
        None,
        f"alpha {a:.3f}, beta {b:.3f}",
    )
    cal = load_calibration(BUNDLED_CALIBRATION)
    opts = dataclasses.replace(cal.options, latency_compensation=True)
    eng = replay_trajectory(traj, pred, cal.params, opts)
    entry(
        "DR + adaptive + gating + latency",
        eng.positions_ne_m,
        covariance_from_variances(eng.variance_ne_m2),
        "bundled default_fusion.json",
    )
    e0 = run_ekf(traj)
    entry("EKF (default noise)", e0.positions_ne_m, e0.covariance_ne_m2, "EkfParams()")

    inputs = EkfInputs(traj)
    base = EkfParams()

    def sets(theta: np.ndarray) -> list[EkfParams]:
        return [params_from(th, base) for th in np.atleast_2d(theta)]

    ok = np.all(np.isfinite(truth), axis=1)

    def ekf_objective(thetas: np.ndarray) -> np.ndarray:
        th = np.asarray(thetas, dtype=np.float64)
        th = th[None, :] if th.ndim == 1 else th.T
        est = run_ekf_batch(inputs, sets(th)).positions_ne_m
        with np.errstate(invalid="ignore", over="ignore"):
            r = np.sqrt(np.mean(np.sum((est[:, ok] - truth[None, ok]) ** 2, axis=2), axis=1))
        r = np.where(np.isfinite(r), r, np.inf)
        return r if np.asarray(thetas).ndim > 1 else r[:1]

    t0 = time.perf_counter()
    found = run_de(
        ekf_objective, [bnd for _, bnd in TUNED], seed=0, maxiter=15, popsize=6, tol=1e-4,
        polish=False, vectorized=True,
    )  # fmt: skip
    tuned = sets(found.x)[0]
    e1 = run_ekf(traj, tuned)
    entry(
        "EKF (noise tuned on this session)",
        e1.positions_ne_m,
        e1.covariance_ne_m2,
        f"{found.n_evals} evaluations in {time.perf_counter() - t0:.0f} s; "
        + ", ".join(f"{n} 10^{v:.2f}" for (n, _), v in zip(TUNED, found.x, strict=True)),
    )
    if train_dir is not None:
        sessions = sorted(p.parent for p in train_dir.glob("*/manifest.json"))
        train = [build_table(p)[0] for p in sessions]
        names = ", ".join(p.name for p in sessions)
        a1 = fit_alpha_beta([(t, default_prediction(t)) for t in train], 2, 0)
        entry(
            "DR + Algorithm 1 (alpha/beta fitted on training)",
            algorithm1_vectorized(inc, traj.p0_ne, traj.usbl_ne, traj.sonar_ne, a1.alpha, a1.beta),
            None,
            f"alpha {a1.alpha:.3f}, beta {a1.beta:.3f}; {names}",
        )
        ekf = tune_ekf(train, folds=2, seed=0)
        e2 = run_ekf(traj, ekf.params)
        entry(
            "EKF (noise tuned on training)",
            e2.positions_ne_m,
            e2.covariance_ne_m2,
            f"CV RMSE {ekf.mean_val_rmse:.3f} m; output_cov_scale "
            f"{ekf.params.output_cov_scale:.2f}; {names}",
        )
    fl_params = load_params(params_path if params_path is not None else BUNDLED_SMOOTHER)
    fl = run_fixed_lag(traj, fl_params, pred)
    entry(
        "GTSAM fixed-lag (online output)",
        fl.positions_ne_m,
        fl.covariance_ne_m2,
        f"lag {fl_params.lag_s:g} s",
    )
    smooth_rmse = float(summary["rmse_m"])
    for e in rows.values():
        e["ratio_to_smoother"] = e["rmse_m"] / smooth_rmse
    return {
        "session": str(session),
        "smoother": {
            "rmse_m": smooth_rmse,
            "propagation_rmse_m": summary["propagation_rmse_m"],
            "mean_nees": summary["consistency"]["mean_nees"],
            "beyond_3_sigma": summary["consistency"]["beyond_3_sigma"],
            "fix_counts": summary["fix_counts"],
            "seconds": smooth_s,
            "files": summary["files"],
        },
        "online": rows,
        "smoother_below_every_online": all(smooth_rmse < e["rmse_m"] for e in rows.values()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", default=None, help="recorded session (default: the demo dive)")
    ap.add_argument("--params", default=None, help="smoother parameter file (default: bundled)")
    ap.add_argument("--train-data", default=None, help="training sessions (subdirectories)")
    ap.add_argument("--out", default=None, help="write every number as JSON here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        session = Path(args.session) if args.session else _demo_session(Path(tmp))
        train = Path(args.train_data) if args.train_data else None
        res = compare(session, args.params, Path(tmp) / "smoothed", train)
    s = res["smoother"]
    print(f"session {res['session']}")
    print(
        f"{'post-mission smoother (companion smooth)':<52} RMSE {s['rmse_m']:.3f} m  "
        f"mean NEES {s['mean_nees']:6.2f}  beyond 3 sigma {100 * s['beyond_3_sigma']:5.1f} %  "
        f"(propagation alone {s['propagation_rmse_m']:.3f} m, {s['seconds']:.1f} s)"
    )
    for name, e in res["online"].items():
        con = (
            f"mean NEES {e['mean_nees']:6.2f}  beyond 3 sigma {100 * e['beyond_3_sigma']:5.1f} %"
            if "mean_nees" in e
            else "(no covariance)"
        )
        print(
            f"{name:<52} RMSE {e['rmse_m']:.3f} m  x{e['ratio_to_smoother']:.2f}  {con}  "
            f"[{e['note']}]"
        )
    print(f"smoother below every online estimator: {res['smoother_below_every_online']}")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2, sort_keys=True, default=str) + "\n")
        print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
