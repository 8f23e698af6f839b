"""Fit the factor on the bundled engine's covariance that makes what the bridge sends consistent.

Run:  .venv/bin/python bench/fit_output_scale.py --data DIR [--tau 1.0]

``DIR`` is a data set from ``companion simulate --preset paper --out DIR`` (its ``dataset.json``
names the trajectories): the *training* trajectories at 0.3 m are used, the ones the bundled
calibration was fitted on (``companion/data/README.md``); test trajectories and the dive an
acceptance is measured on are never used. Session directories may be given instead
(``--sessions A B ...``, each with the simulator's ``truth.csv``).

Each session goes through the whole bridge (drivers, clock, navigation core, continuous output;
no MAVLink) with the bundled engine at factor 1 and the given correction time constant. Per
solution: the output's error against the simulator's truth, the estimator's covariance P and the
pending correction r. The factor s solves mean NEES = 2 for the sent covariance s P + r r^T
(:func:`companion.service.continuity.fit_var_scale`). Printed: s, and before/after the mean
NEES, the share of outputs beyond 3 sigma (worst axis) and the RMSE.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np


def collect(session: Path, tau_s: float) -> dict[str, list[Any]]:
    """Errors, covariances and pending corrections of every solution of ``session``."""
    from companion.config import EngineConfig
    from companion.service.bridge import Bridge, load_engine, nav_settings
    from companion.service.nav import NavCore
    from companion.session.acquire import Acquisition
    from companion.session.format import SessionReader
    from companion.session.replay import SessionTransport, frontend_for

    reader = SessionReader(session)
    frontend = frontend_for(reader)
    ecfg = EngineConfig(output_var_scale=1.0, correction_tau_s=tau_s)
    engine = load_engine(ecfg)
    nav = NavCore(engine.model, engine.params, engine.options, nav_settings(ecfg, engine.setup))
    rows: list[tuple[float, float, float, float, float, float, float]] = []

    def on_solution(sol: Any) -> None:
        est, out = nav.estimate, nav.output
        assert est is not None and out is not None
        rn, re = out.pending_ne_m
        vn, ve = est.variance_ne_m2
        rows.append((sol.t_valid_s, sol.north_m, sol.east_m, vn, ve, rn, re))

    t_now = [0.0]
    bridge = Bridge(
        frontend,
        nav,
        codecs={n: s.codec for n, s in reader.sources.items()},
        clock=lambda: t_now[0],
        on_solution=on_solution,
    )
    acq = Acquisition([SessionTransport(reader)], threaded=False)
    while not acq.finished:
        for rec in acq.poll(0.02):
            t_now[0] = rec.t_host_s
            bridge.push(rec)
    truth = np.genfromtxt(session / "truth.csv", delimiter=",", names=True)
    a = np.array(rows)
    tn = np.interp(a[:, 0], truth["t_host_s"], truth["north_m"])
    te = np.interp(a[:, 0], truth["t_host_s"], truth["east_m"])
    return {
        "errors": [(float(n), float(e)) for n, e in zip(a[:, 1] - tn, a[:, 2] - te, strict=True)],
        "covs": [((float(vn), 0.0), (0.0, float(ve))) for vn, ve in a[:, 3:5]],
        "pendings": [(float(rn), float(re)) for rn, re in a[:, 5:7]],
    }


def summary(data: dict[str, list[Any]], scale: float) -> str:
    from companion.service.continuity import output_nees, worst_axis_sigma

    nees, beyond, sq = [], 0, 0.0
    for e, c, r in zip(data["errors"], data["covs"], data["pendings"], strict=True):
        nees.append(output_nees(e, c, r, scale))
        sent = (
            (scale * c[0][0] + r[0] * r[0], scale * c[0][1] + r[0] * r[1]),
            (scale * c[1][0] + r[0] * r[1], scale * c[1][1] + r[1] * r[1]),
        )
        err = math.hypot(*e)
        beyond += err > 3.0 * worst_axis_sigma(sent)
        sq += err * err
    n = len(nees)
    return (
        f"mean NEES/2 {sum(nees) / n / 2:.3f}, beyond 3 sigma {100.0 * beyond / n:.2f} %, "
        f"RMSE {math.sqrt(sq / n):.3f} m over {n} outputs"
    )


def main() -> None:
    from companion.service.continuity import fit_var_scale

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, help="a paper-preset data set (dataset.json)")
    ap.add_argument("--sessions", type=Path, nargs="*", default=[], help="or session directories")
    ap.add_argument("--depth", type=float, default=0.3)
    ap.add_argument("--tau", type=float, default=1.0, help="engine.correction_tau_s")
    args = ap.parse_args()
    sessions = list(args.sessions)
    if args.data is not None:
        manifest = json.loads((args.data / "dataset.json").read_text())
        sessions += [
            args.data / t["session"]
            for t in manifest["trajectories"]
            if t["split"] == "train" and abs(t["depth_m"] - args.depth) < 1e-9
        ]
    if not sessions:
        ap.error("give --data or --sessions")
    pooled: dict[str, list[Any]] = {"errors": [], "covs": [], "pendings": []}
    for s in sessions:
        t0 = time.perf_counter()
        d = collect(s, args.tau)
        for k in pooled:
            pooled[k] += d[k]
        print(
            f"{s.name}: {len(d['errors'])} outputs in {time.perf_counter() - t0:.1f} s", flush=True
        )
    scale = fit_var_scale(pooled["errors"], pooled["covs"], pooled["pendings"])
    print(f"\n{len(sessions)} training sessions, correction_tau_s = {args.tau:g}")
    print(f"factor 1      : {summary(pooled, 1.0)}")
    print(f"factor {scale:.3f} : {summary(pooled, scale)}")
    print(f"\noutput_var_scale = {scale:.2f}")


if __name__ == "__main__":
    main()
