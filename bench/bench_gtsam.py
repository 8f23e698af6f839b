"""The GTSAM fixed-lag smoother's cost per 20 Hz tick, against the issue's 5 ms p99 budget.

Run:  .venv/bin/python bench/bench_gtsam.py [--session DIR] [--params FILE] [--repeat 2]

Without ``--session`` a 120 s dive (the demo's: scenario s1, 0.3 m, seed 1; USBL ~1 Hz, sonar
~0.7 Hz) is simulated into a temporary directory and decoded through the drivers. Each 20 Hz
tick is what the service would do: ``step`` (one motion factor, a calibration epoch every
second), ``fix`` for each fix that arrived during the tick, ``estimate`` (the current state
and its 2x2 covariance). The smoother sends its queued factors to iSAM2 in one update when a
fix is queued (or 20 steps are), and answers the other ticks with the exact prediction from
its last update (see ``FixedLagSmoother.estimate``), so the "fix tick" lines carry the update.

The floor is measured in the same run, interleaved tick by tick so that both see the same
load: a bare :class:`gtsam.IncrementalFixedLagSmoother` with the same lag and iSAM2 settings,
one Point2 state and one ``BetweenFactorPoint2`` per tick, then the new state's estimate.
Printed per variant: wall time (``perf_counter``) and this thread's CPU time
(``thread_time``, less sensitive to other processes on a shared machine), p50 / p99 / max,
over all ticks and over the ticks with a fix. The first 100 ticks are dropped (warm-up).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BUDGET_P99_MS = 5.0
WARMUP_TICKS = 100


def _demo_session(tmp: Path) -> Path:
    from companion.cli.demo import write_demo_session

    return write_demo_session(tmp / "session")


def _stats(a_s: np.ndarray) -> str:
    ms = np.asarray(a_s) * 1e3
    return (
        f"p50 {np.percentile(ms, 50):6.3f}  p99 {np.percentile(ms, 99):6.3f}  "
        f"max {ms.max():6.2f} ms"
    )


def run(session: Path, params_path: str | None, repeat: int) -> int:
    import gtsam
    from gtsam.symbol_shorthand import X

    from companion.fusion.gtsam_smoother import (
        FixedLagSmoother,
        SmootherParams,
        default_prediction,
        fix_events,
        load_params,
    )
    from companion.research.table import build_table

    params = load_params(params_path) if params_path else SmootherParams()
    traj, stats = build_table(session)
    pred = default_prediction(traj)
    events = fix_events(traj)
    t = traj.t_s
    n = traj.n_steps
    print(
        f"session {session}: {n} ticks at 20 Hz ({t[-1]:.0f} s), {stats.usbl_fixes} USBL + "
        f"{stats.sonar_fixes} sonar fixes ({(stats.usbl_fixes + stats.sonar_fixes) / t[-1]:.2f} /s)"
    )
    print(
        f"smoother: lag {params.lag_s:g} s, calibration epoch {params.calib_period_s:g} s, "
        f"kernel {params.robust_kernel} k={params.robust_k:g}, relinearise at "
        f"{params.relinearize_threshold_m:g} m; machine: {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.2f} at start"
    )
    for rep in range(repeat):
        for covariance in (True, False):
            sm = FixedLagSmoother(params, traj.p0_ne)
            isam = gtsam.ISAM2Params()
            isam.setRelinearizeThreshold(params.relinearize_threshold_m)
            isam.relinearizeSkip = 1
            floor = gtsam.IncrementalFixedLagSmoother(params.lag_s, isam)
            g0 = gtsam.NonlinearFactorGraph()
            g0.add(
                gtsam.PriorFactorPoint2(X(0), traj.p0_ne, gtsam.noiseModel.Isotropic.Sigma(2, 0.1))
            )
            v0 = gtsam.Values()
            v0.insert(X(0), np.asarray(traj.p0_ne))
            floor.update(g0, v0, {X(0): 0.0})
            noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.01)
            x_floor = np.asarray(traj.p0_ne)
            wall, cpu, f_wall, f_cpu = (np.empty(n) for _ in range(4))
            with_fix = np.zeros(n, dtype=bool)
            for i in range(n):
                d = pred.increment_m[i]
                d = d if np.all(np.isfinite(d)) else np.zeros(2)
                # floor: one iSAM2 update with one between-factor
                w0, c0 = time.perf_counter(), time.thread_time()
                g = gtsam.NonlinearFactorGraph()
                g.add(gtsam.BetweenFactorPoint2(X(i), X(i + 1), d, noise))
                v = gtsam.Values()
                v.insert(X(i + 1), x_floor + d)
                floor.update(g, v, {X(i + 1): float(t[i])})
                x_floor = np.asarray(floor.calculateEstimatePoint2(X(i + 1)))
                f_wall[i], f_cpu[i] = time.perf_counter() - w0, time.thread_time() - c0
                # the smoother's tick
                w0, c0 = time.perf_counter(), time.thread_time()
                var = None if pred.variance_m2 is None else pred.variance_m2[i]
                sm.step(pred.increment_m[i], var, float(t[i]))
                for kind, ne, fvar, lat in events.get(i, ()):
                    sm.fix(kind, ne, fvar, float(t[i]) - lat)
                    with_fix[i] = True
                sm.estimate(covariance=covariance)
                wall[i], cpu[i] = time.perf_counter() - w0, time.thread_time() - c0
            keep = np.arange(n) >= WARMUP_TICKS
            fx = keep & with_fix
            label = "with marginal covariance" if covariance else "mean only (no covariance)"
            print(f"\nrun {rep + 1}/{repeat}, smoother tick {label}:")
            print(f"  smoother  wall  all      {_stats(wall[keep])}")
            print(f"  smoother  wall  fix tick {_stats(wall[fx])}   ({int(fx.sum())} ticks)")
            print(f"  smoother  cpu   all      {_stats(cpu[keep])}")
            print(f"  smoother  cpu   fix tick {_stats(cpu[fx])}")
            print(f"  floor     wall  all      {_stats(f_wall[keep])}")
            print(f"  floor     cpu   all      {_stats(f_cpu[keep])}")
            p99 = float(np.percentile(wall[keep], 99) * 1e3)
            verdict = "fits" if p99 <= BUDGET_P99_MS else "does not fit"
            print(
                f"  p99 wall {p99:.2f} ms {verdict} the {BUDGET_P99_MS:g} ms budget "
                f"(floor p99 {np.percentile(f_wall[keep], 99) * 1e3:.2f} ms); counts {sm.counts}"
            )
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", default=None, help="a recorded session (default: simulate)")
    ap.add_argument(
        "--params", default=None, help="smoother parameter file (default: class defaults)"
    )
    ap.add_argument("--repeat", type=int, default=2, help="runs of each variant (default 2)")
    args = ap.parse_args()
    if args.session:
        return run(Path(args.session), args.params, args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        return run(_demo_session(Path(tmp)), args.params, args.repeat)


if __name__ == "__main__":
    raise SystemExit(main())
