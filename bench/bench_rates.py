"""The rate matrix: one seeded dive recorded at every INS x DVL rate, each online estimator.

Run:  .venv/bin/python bench/bench_rates.py [--ins 10 20 50 100 200] [--dvl 1 5 20]
      [--estimators fusion ekf fixed_lag] [--duration 200] [--seed 4] [--scenario s1]
      [--out JSON] [--quick]

For each (INS, DVL) rate the dive (the same vehicle, track and sensor errors: the simulator
draws the slow errors on a fixed time grid, so only the output rates change; the INS on a
921600 Bd link, which carries 200 Hz) is written as a recorded session with ``companion simulate``'s own code, then replayed through the path of
``companion replay --csv`` (drivers, clock, row builder, estimator, continuous output;
:func:`companion.service.track_score.score_session`) with each estimator at its bundled
parameters. Printed per cell: the RMSE and max horizontal error of the solutions against the
session's RTK reference, the time shift of the reference that would lower the RMSE (0: none
does; a negative one is a lag), and the check of the rates issue: every cell within 10 %
(+0.05 m) of the estimator's INS 20 / DVL 20 figure on the same dive. ``--quick``: 60 s,
INS {20, 50} x DVL {5, 20}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SHIFTS_S = (-0.5, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.5)
REFERENCE = (20.0, 20.0)


def _session(tmp: Path, args: argparse.Namespace, ins_hz: float, dvl_hz: float) -> Path:
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate, with_overrides

    cfg = with_overrides(
        SimConfig(scenario=args.scenario, depth_m=0.3, duration_s=args.duration, seed=args.seed),
        # 921600 Bd: what a unit streaming 100-200 Hz is set to (115200 cannot carry it).
        {"ins.rate_hz": ins_hz, "ins.baudrate": 921600, "dvl.rate_hz": dvl_hz},
    )
    return write_session(simulate(cfg), tmp / f"ins{ins_hz:g}_dvl{dvl_hz:g}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ins", type=float, nargs="+", default=[10.0, 20.0, 50.0, 100.0, 200.0])
    ap.add_argument("--dvl", type=float, nargs="+", default=[1.0, 5.0, 20.0])
    ap.add_argument("--estimators", nargs="+", default=["fusion", "ekf", "fixed_lag"])
    ap.add_argument("--duration", type=float, default=200.0)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--scenario", default="s1")
    ap.add_argument("--out", default=None, help="write the figures as JSON")
    ap.add_argument("--quick", action="store_true", help="a smoke run (60 s, four cells)")
    args = ap.parse_args(argv)
    if args.quick:
        args.duration, args.ins, args.dvl = 60.0, [20.0, 50.0], [5.0, 20.0]
    ins = sorted(set(args.ins) | {REFERENCE[0]})
    dvl = sorted(set(args.dvl) | {REFERENCE[1]})

    import logging

    from companion.config import engine_and_mavlink_without_file
    from companion.service.track_score import score_session

    logging.getLogger("companion.config").setLevel(logging.ERROR)  # one note per replay
    load = os.getloadavg()[0]
    print(
        f"rate matrix: {args.scenario}, seed {args.seed}, {args.duration:g} s; INS {ins} Hz x "
        f"DVL {dvl} Hz; estimators {args.estimators} (bundled parameters); load {load:.2f}"
    )
    cells: dict[str, dict[str, Any]] = {}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="companion-rates-") as tmp:
        for i_hz in ins:
            for d_hz in dvl:
                session = _session(Path(tmp), args, i_hz, d_hz)
                for est in args.estimators:
                    engine, _ = engine_and_mavlink_without_file({"engine": {"estimator": est}})
                    t0 = time.perf_counter()
                    sc = score_session(session, engine_cfg=engine, shifts_s=SHIFTS_S)
                    key = f"{est}|{i_hz:g}|{d_hz:g}"
                    cells[key] = {
                        "estimator": est,
                        "ins_hz": i_hz,
                        "dvl_hz": d_hz,
                        "rmse_m": sc.rmse_m,
                        "max_m": sc.max_m,
                        "n": sc.n,
                        "best_shift_s": sc.best_shift_s,
                        "measured_ins_hz": sc.ins_rate_hz,
                        "replay_s": time.perf_counter() - t0,
                        "engine": sc.engine,
                    }
    ok_all = True
    for est in args.estimators:
        ref = cells[f"{est}|{REFERENCE[0]:g}|{REFERENCE[1]:g}"]["rmse_m"]
        tol = 0.1 * ref + 0.05
        print(f"\n{est}: RMSE m (max m) [lag shift s]; INS 20 / DVL 20 = {ref:.3f} m, "
              f"allowed {ref - tol:.3f}..{ref + tol:.3f}")  # fmt: skip
        print("INS \\ DVL | " + " | ".join(f"{d:g} Hz" for d in dvl))
        for i_hz in ins:
            parts = []
            for d_hz in dvl:
                c = cells[f"{est}|{i_hz:g}|{d_hz:g}"]
                ok = abs(c["rmse_m"] - ref) <= tol
                c["within_tolerance"] = ok
                ok_all &= ok
                shift = f" [{c['best_shift_s']:+.1f}]" if c["best_shift_s"] else ""
                parts.append(
                    f"{c['rmse_m']:.3f} ({c['max_m']:.2f}){shift}" + ("" if ok else " OUT")
                )
            print(f"{i_hz:g} Hz | " + " | ".join(parts))
    print(
        f"\nevery cell within 10 % (+0.05 m) of its estimator's INS 20 / DVL 20 figure: "
        f"{'yes' if ok_all else 'NO'}  ({time.perf_counter() - started:.0f} s)"
    )
    if args.out:
        Path(args.out).write_text(
            json.dumps(
                {"config": vars(args), "load": load, "cells": cells, "all_within": ok_all},
                indent=2,
            )
            + "\n",
            encoding="utf-8",
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
