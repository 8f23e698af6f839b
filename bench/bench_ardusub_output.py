"""What ArduSub receives from ``companion replay SESSION --mavlink``, scored against the truth.

Run:  .venv/bin/python bench/bench_ardusub_output.py --seed 1 [--duration 300] [--out DIR]
      .venv/bin/python bench/bench_ardusub_output.py --session DIR

Simulates an s1 dive at 0.3 m (``companion simulate --scenario s1 --depth 0.3 --duration D
--seed N``; seeds of the paper preset's training set are 2026000 and up, so small seeds are
dives the engine and its covariance factor never saw), replays it with the defaults of
``replay --mavlink`` (the bundled engine) and ``--outputs vision_position_estimate,gps_input``
into the bench autopilot over UDP on 127.0.0.1, and reads back every message as ArduPilot would
(VISION_POSITION_ESTIMATE's posErr by the firmware's rule, GPS_INPUT's horiz_accuracy). Against
the simulator's ``truth.csv``: RMSE, share beyond 3 sigma, largest step between consecutive
messages over the sent sigma (bumped reset_counter left out); the engine's own estimate (before
the continuous output) for comparison; latency per output and the delay parameters.

Issue 14's acceptance: the bundled engine's RMSE (not dead reckoning's), <= 2 % beyond 3 sigma,
largest step <= 3 sigma except on a bumped reset_counter.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np


def offline(session: Path) -> None:
    """The same engine run offline on the same session, scored as ``companion evaluate``
    scores the online estimators (its rows against the session's RTK reference), and
    dead reckoning alone (alpha = 1) beside it."""
    import dataclasses

    from calib.blend import FusionParams
    from calib.calibration import load_calibration
    from companion.config import BUNDLED
    from companion.fusion.fusion_estimator import replay_trajectory
    from companion.research.table import build_table
    from models.dead_reckoning import DeadReckoning

    traj, _ = build_table(session, name=session.name)
    cal = load_calibration(BUNDLED.calibration)
    pred = DeadReckoning().predict(traj.x, traj.dt_s)
    ok = np.all(np.isfinite(traj.truth_ne), axis=1)
    for label, params, opts in (
        ("bundled engine offline", cal.params, cal.options),
        (
            "dead reckoning offline",
            FusionParams(1.0, cal.params.beta),
            dataclasses.replace(cal.options, adaptive_alpha=False),
        ),
    ):
        fr = replay_trajectory(traj, pred, params, opts)
        e = fr.positions_ne_m[ok] - traj.truth_ne[ok]
        rmse = math.sqrt(float(np.mean(np.sum(e**2, axis=1))))
        print(f"  {label:<24} RMSE {rmse:.3f} m vs the RTK reference ({int(ok.sum())} rows)")


def main() -> None:
    from companion.config import EngineConfig
    from companion.service.run import replay_to_mavlink
    from companion.session.format import SessionReader
    from companion.sim.autopilot import BenchAutopilot, assess_track
    from drivers.geodesy import LocalFrame

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--session", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--out", type=Path, default=None, help="where the simulated dive goes")
    args = ap.parse_args()
    session = args.session
    if session is None:
        from companion.sim.session_out import write_session
        from companion.sim.simulator import SimConfig, simulate

        session = args.out or Path(f"out/bench_ardusub_s1_seed{args.seed}")
        if not (session / "truth.csv").is_file():
            cfg = SimConfig(scenario="s1", depth_m=0.3, duration_s=args.duration, seed=args.seed)
            write_session(simulate(cfg), session)
    truth = np.genfromtxt(session / "truth.csv", delimiter=",", names=True)

    def reference(t: float) -> tuple[float, float] | None:
        if not truth["t_host_s"][0] <= t <= truth["t_host_s"][-1]:
            return None
        return (
            float(np.interp(t, truth["t_host_s"], truth["north_m"])),
            float(np.interp(t, truth["t_host_s"], truth["east_m"])),
        )

    holder: list[Any] = []
    raw: list[tuple[float, float, float, float]] = []

    def on_solution(sol: Any) -> None:
        est = holder[0].nav.estimate
        raw.append((sol.t_valid_s, est.north_m, est.east_m, math.sqrt(max(est.variance_ne_m2))))

    peer = BenchAutopilot()
    t0 = time.perf_counter()
    try:
        bridge = replay_to_mavlink(
            session,
            f"udpout:127.0.0.1:{peer.port}",
            engine_cfg=EngineConfig(),
            mavlink_overrides={"outputs": ["vision_position_estimate", "gps_input"]},
            on_record=peer.pump,
            on_solution=on_solution,
            on_ready=holder.append,
        )
    finally:
        peer.close()
    wall = time.perf_counter() - t0
    reader = SessionReader(session)
    assert reader.utc_anchor is not None and bridge.frontend.origin is not None
    frame = LocalFrame(bridge.frontend.origin)
    st = bridge.status()
    print(
        f"{session}: replayed in {wall:.1f} s; engine {st['engine'].get('engine')}, "
        f"default {st['engine'].get('default')}, weight {st['engine'].get('weight')}"
    )
    for kind in ("VISION_POSITION_ESTIMATE", "GPS_INPUT"):
        a = assess_track(peer.positions(kind, frame, reader.utc_anchor), reference)
        print(
            f"  {kind:<25} {a.n} msgs  RMSE {a.rmse_m:.3f} m  p95 {a.p95_m:.3f}  max {a.max_m:.3f}  "
            f"beyond 3 sigma {100 * a.beyond_3sigma:.2f} %  median sigma {a.median_sigma_m:.3f} m  "
            f"largest step {a.max_step_m:.3f} m = {a.max_step_ratio:.2f} sigma  resets {a.resets}"
        )
    r = np.array(raw)
    ok = [reference(t) for t in r[:, 0]]
    e = np.array(
        [math.hypot(n - q[0], ee - q[1]) for (n, ee), q in zip(r[:, 1:3], ok, strict=True) if q]
    )
    s = np.array([sg for sg, q in zip(r[:, 3], ok, strict=True) if q])
    print(
        f"  engine estimate (before the output) RMSE {math.sqrt(float(np.mean(e**2))):.3f} m, "
        f"beyond 3 sigma of its own covariance {100 * float(np.mean(e > 3 * s)):.2f} %"
    )
    offline(session)
    m = st["mavlink"]
    for name, lat in m["latency_ms"].items():
        print(
            f"  latency {name}: min {lat['min']:.1f}  median {lat['median']:.1f}  p95 {lat['p95']:.1f} ms"
        )
    print(f"  recommended {m['recommended_params']}; output {st['engine']['output']}")


if __name__ == "__main__":
    main()
