"""Per-record cost through ``Frontend.push`` (codec + clock + local frame + stats).

Run:  .venv/bin/python bench/bench_frontend.py [--records 2000] [--repeat 7]

For each codec, a fresh :class:`drivers.frontend.Frontend` is pushed a realistic stream (one
``Received`` per line / CAN frame, as a recorded session delivers them) and the best of
``--repeat`` runs is kept (least disturbed by other processes; nothing is pinned). Printed:
microseconds per sensor sample (a $VNYMR line, a DVL sample of 3 CAN frames, a $PSONLLD
sentence) and the implied replay speed for the target session mix:

    20 Hz INS ($VNYMR) + 20 Hz DVL (3 CAN frames each) + 1 Hz USBL ($PSONLLD)

as a multiple of real time on one core (target >= 1000x: about 1 ms of CPU per session second).
The 1 Hz sonar fix of the target mix is not part of this frontend (no ping360 source here);
its budget is what the printed mix leaves of the 1 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections.abc import Callable

from drivers.codecs.dvl_can import DvlCanEncoder
from drivers.codecs.usbl import encode_psonlld
from drivers.codecs.vectornav import encode_vnymr
from drivers.frames import DvlFrame, InsFrame, Received, Rejection, UsblFix
from drivers.frontend import Frontend
from drivers.source import SourceSpec

SOURCES = {
    "ins": SourceSpec("bytes", "vectornav"),
    "dvl": SourceSpec("can", "dvl_can"),
    "usbl": SourceSpec("bytes", "usbl"),
}
MIX_HZ = {"ins": 20.0, "dvl": 20.0, "usbl": 1.0}  # samples per second of session


def ins_records(n: int) -> list[Received]:
    """``n`` $VNYMR lines at 20 Hz, one record each (CR LF included, as on the wire)."""
    out = []
    for i in range(n):
        t = 100.0 + i * 0.05
        frame = InsFrame(
            "ins",
            t,
            (i * 0.01) % math.tau,
            0.01 * math.sin(i * 0.1),
            -0.02 * math.cos(i * 0.1),
            (0.001, -0.002 * (i % 7), 0.01),
            (0.1, -0.05, -9.79 + 0.001 * (i % 13)),
            (0.2, 0.01 * (i % 5), 0.4),
        )
        out.append(Received("ins", t, encode_vnymr(frame)))
    return out


def dvl_records(n: int) -> list[Received]:
    """``n`` DVL samples at 20 Hz: 3 CAN frames each (velocity, status, time)."""
    enc = DvlCanEncoder()
    out = []
    for i in range(n):
        t = 100.0 + i * 0.05
        frame = DvlFrame(
            "dvl",
            t,
            (0.5 + 0.001 * (i % 17), 0.01, -0.02),
            True,
            True,
            3.0 + 0.01 * (i % 11),
            0.004,
            t_sensor_s=50.0 + i * 0.05,
        )
        for m in enc.encode_dvl(frame, counter=i):
            m = dataclasses.replace(m, timestamp=t + 0.0005)  # a little after its validity
            out.append(Received("dvl", m.timestamp, b"", can=m))
    return out


def usbl_records(n: int) -> list[Received]:
    """``n`` $PSONLLD fixes at 1 Hz near one position."""
    out = []
    for i in range(n):
        t = 100.0 + i
        fix = UsblFix(
            "usbl",
            t,
            28.8 + i * 1e-6,
            -87.8 - i * 1e-6,
            12.0 + 0.01 * (i % 9),
            0.8,
            "1",
            t_sensor_s=36000.0 + i,
        )
        out.append(Received("usbl", t + 1.2, encode_psonlld(fix)))
    return out


def best_time(records: list[Received], warm: int, repeat: int) -> tuple[float, float, int, int]:
    """Best of ``repeat`` runs through a fresh Frontend: (wall s, CPU s, frames, rejections).

    The first ``warm`` records (one sample) are pushed before the clock starts: they pay the
    once-per-session costs (the local frame is built at the first geodetic fix, the sensor
    clock starts), which are not a per-frame cost. Wall time is ``time.perf_counter``; the
    thread's CPU time (``time.thread_time``) is also kept, as it is less disturbed by other
    processes on a shared machine.
    """
    best_wall = best_cpu = math.inf
    frames = rejects = 0
    timed = records[warm:]
    for _ in range(repeat):
        fe = Frontend(SOURCES)
        push = fe.push
        for r in records[:warm]:
            push(r)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        outs = [push(r) for r in timed]
        t1 = time.perf_counter()
        c1 = time.thread_time()
        best_wall = min(best_wall, t1 - t0)
        best_cpu = min(best_cpu, c1 - c0)
        items = [i for out in outs for i in out]
        rejects = sum(isinstance(i, Rejection) for i in items)
        frames = len(items) - rejects
    return best_wall, best_cpu, frames, rejects


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=2000, help="samples per codec and run")
    ap.add_argument("--repeat", type=int, default=7, help="runs per codec (best is kept)")
    args = ap.parse_args()

    builders: dict[str, Callable[[int], list[Received]]] = {
        "ins": ins_records,
        "dvl": dvl_records,
        "usbl": usbl_records,
    }
    labels = {"ins": "$VNYMR line", "dvl": "DVL sample (3 CAN)", "usbl": "$PSONLLD fix"}
    per_sample_us: dict[str, float] = {}
    per_sample_cpu_us: dict[str, float] = {}
    print(f"per sample through Frontend.push (best of {args.repeat} runs; wall, thread CPU):")
    for name, build in builders.items():
        records = build(args.records + 1)
        warm = len(records) // (args.records + 1)  # Received per sample
        wall, cpu, frames, rejects = best_time(records, warm, args.repeat)
        if rejects or frames != args.records:
            raise SystemExit(f"{name}: {frames} frames, {rejects} rejections: bench input is bad")
        per_sample_us[name] = wall / args.records * 1e6
        per_sample_cpu_us[name] = cpu / args.records * 1e6
        print(
            f"  {name:<5} {labels[name]:<20} {per_sample_us[name]:8.2f} us/sample wall  "
            f"{per_sample_cpu_us[name]:8.2f} us CPU  ({warm} Received each)"
        )
    mix = " + ".join(f"{MIX_HZ[n]:g} Hz {n}" for n in MIX_HZ)
    print(f"\nsession mix {mix}:")
    for label, us in (("wall", per_sample_us), ("CPU ", per_sample_cpu_us)):
        cost_s = sum(MIX_HZ[n] * us[n] for n in MIX_HZ) * 1e-6
        print(
            f"  {label} {cost_s * 1e3:6.3f} ms per session second = "
            f"{1.0 / cost_s:7,.0f}x real time on one core (target >= 1000x)"
        )


if __name__ == "__main__":
    main()
