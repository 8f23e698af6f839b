"""``companion smooth`` of a long dive: seconds per hour of dive, the split per stage, the floor.

Run:  .venv/bin/python bench/bench_smooth.py [--session DIR] [--duration 3600] [--no-floor]

Without ``--session`` a lawnmower dive of ``--duration`` seconds (0.3 m, seed 7, the 20 Hz INS
of ``companion simulate``) is simulated into a temporary directory. The user's command,
``companion smooth SESSION --out DIR``, runs as a subprocess (the entry point a user runs);
its wall time, CPU time and peak RSS are measured here and its split per stage is read from
the ``stage_seconds`` / ``smoother_stage_seconds`` it writes into ``summary.json``. Figures
are scaled to one hour of dive (every stage is linear in the dive's length).

The floor, measured in this process after the command: the session decoded through the
drivers alone (:class:`~companion.session.replay.SessionDecoder`, what the table stage and
the second pass for absolute times each cost at least), and one bare GTSAM
Levenberg-Marquardt optimisation of the whole dive's graph (every state, every fix, the
configured kernel: :func:`~companion.fusion.gtsam_batch.whole_problem`), which is what each
of the smoother's rounds cost before the reduction to the fixes' states. The load average is
printed before and after: the machine is shared, compare figures only within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: The stages of ``companion smooth`` and of its smoother, in the order they run.
ORDER = ("table", "prediction", "smoother", "times_and_origin", "csv", "geojson", "plot")
INNER = ("graph", "reduce", "solve", "expand", "marginals", "verdicts")


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _simulate(out: Path, duration_s: float) -> Path:
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    cfg = SimConfig(scenario="lawnmower", depth_m=0.3, duration_s=duration_s, seed=7)
    write_session(simulate(cfg), out)
    return out


def _command(session: Path, out: Path) -> tuple[float, float, float, dict]:
    """Wall s, CPU s and peak RSS (MiB) of ``companion smooth`` as a user runs it, and its
    summary."""
    exe = Path(sys.executable).parent / "companion"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(
        [str(exe), "smooth", str(session), "--out", str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = json.loads((out / "summary.json").read_text())
    return wall, cpu, after.ru_maxrss / 1024.0, summary


def _floor(session: Path) -> tuple[float, float]:
    """Seconds to decode the session through the drivers, and of one bare LM optimisation of
    the whole dive's graph."""
    import gtsam

    from companion.fusion.gtsam_batch import whole_problem
    from companion.fusion.gtsam_smoother import default_prediction, load_params
    from companion.research.smooth import BUNDLED_SMOOTHER
    from companion.research.table import build_table
    from companion.session.replay import SessionDecoder

    t0 = time.perf_counter()
    for _ in SessionDecoder(session):
        pass
    decode_s = time.perf_counter() - t0
    traj, _ = build_table(session)
    graph, init = whole_problem(traj, load_params(BUNDLED_SMOOTHER), default_prediction(traj))
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    p.setRelativeErrorTol(1e-9)
    p.setAbsoluteErrorTol(1e-12)
    t0 = time.perf_counter()
    gtsam.LevenbergMarquardtOptimizer(graph, init, p).optimize()
    return decode_s, time.perf_counter() - t0


def run(session: Path, floor: bool) -> int:
    print(f"load before: {_load()}")
    with tempfile.TemporaryDirectory(prefix="bench-smooth-out-") as tmp:
        wall, cpu, rss, s = _command(session, Path(tmp) / "out")
    hours = float(s["duration_s"]) / 3600.0
    print(f"load after the command: {_load()}")
    print(
        f"companion smooth {session.name}: {s['steps']} epochs over {s['duration_s']:.0f} s: "
        f"wall {wall:.1f} s = {wall / hours:.1f} s per hour of dive, CPU {cpu:.1f} s, "
        f"peak RSS {rss:.0f} MiB"
    )
    print("  stage                     s    s/h of dive")
    stages = s["stage_seconds"]  # summary.json sorts its keys: print them in pipeline order
    for name in sorted(stages, key=lambda k: ORDER.index(k) if k in ORDER else len(ORDER)):
        sec = stages[name]
        print(f"  {name:22s} {sec:7.2f} {sec / hours:9.2f}")
        if name == "smoother":
            inner = s["smoother_stage_seconds"]
            for sub in sorted(inner, key=lambda k: INNER.index(k) if k in INNER else len(INNER)):
                ssec = inner[sub]
                print(f"    {sub:20s} {ssec:7.2f} {ssec / hours:9.2f}")
    rest = wall - sum(s["stage_seconds"].values())
    print(f"  {'start-up, summary':22s} {rest:7.2f} {rest / hours:9.2f}")
    print(f"  rounds of rejection: {s['rejection_rounds']}")
    if floor:
        decode_s, solve_s = _floor(session)
        print(f"load after the floor: {_load()}")
        print(
            f"floor: decode through the drivers alone {decode_s:.1f} s "
            f"({decode_s / hours:.1f} s/h; the command decodes twice: table, then times); "
            f"one bare LM solve of the whole dive's graph {solve_s:.1f} s "
            f"({solve_s / hours:.1f} s/h; the smoother solves {s['rejection_rounds'] + 1} times "
            f"in {s['smoother_stage_seconds']['solve']:.1f} s)"
        )
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", default=None, metavar="DIR", help="a recorded session")
    ap.add_argument(
        "--duration",
        type=float,
        default=3600.0,
        metavar="S",
        help="seconds of the simulated dive without --session (default 3600)",
    )
    ap.add_argument("--no-floor", action="store_true", help="skip the floor measurements")
    a = ap.parse_args()
    if a.session is not None:
        return run(Path(a.session), not a.no_floor)
    with tempfile.TemporaryDirectory(prefix="bench-smooth-") as tmp:
        t0 = time.perf_counter()
        session = _simulate(Path(tmp) / "session", a.duration)
        print(f"simulated a {a.duration:.0f} s lawnmower dive in {time.perf_counter() - t0:.1f} s")
        return run(session, not a.no_floor)


if __name__ == "__main__":
    sys.exit(main())
