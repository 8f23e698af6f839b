"""The running service: per-tick latency and resident memory, against the issues' targets.

Run:  .venv/bin/python bench/bench_service.py [--seconds 30] [--estimators fusion ekf fixed_lag]

For each online estimator (``[engine] estimator``: the fusion estimator, the EKF, the GTSAM
fixed-lag smoother, each at its bundled parameters over dead reckoning) and for the fusion
engine over a BSsMSLNN trained here on a separate simulated session: start ``companion run``
as its own process, exactly as systemd would; play a simulated
session into it in real time with ``companion play`` machinery (INS on a pty, DVL as SLCAN
over a pty, USBL over UDP on 127.0.0.1); a bench autopilot listens for its MAVLink. Then read
the service's own status file (latency from the reception of the record that produced a
solution to the MAVLink bytes written: p50 / p99) and its memory from /proc (VmHWM = peak RSS).

Targets: p99 <= 2 ms with BSsMSLNN, RSS <= 150 MB (the sample interval is 50 ms and the
paper's inference times are 1.1 - 2.3 ms); the fixed-lag smoother p99 <= 5 ms on an idle
machine (the rates issue). The load average is printed: on a loaded machine the figures mean
little.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _proc_mem_mib(pid: int) -> tuple[float, float]:
    vals = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            vals[k] = float(v.split()[0]) / 1024.0
    return vals.get("VmRSS", float("nan")), vals.get("VmHWM", float("nan"))


def _train_bsmslnn(tmp: Path) -> Path:
    from threadpoolctl import threadpool_limits

    from companion.research.table import build_table
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate
    from models.bsmslnn import train_bsmslnn
    from models.trajectory import reference_increments

    s = tmp / "train_session"
    write_session(simulate(SimConfig(scenario="s2", duration_s=180.0, seed=99)), s)
    traj, _ = build_table(s)
    y = reference_increments(traj.truth_ne, traj.p0_ne)
    import numpy as np

    ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(traj.x), axis=1)
    with threadpool_limits(1):
        model = train_bsmslnn([traj.x[ok]], [y[ok]], traj.feature_names, max_iter=60)
    path = tmp / "bsmslnn.npz"
    model.save(path)
    return path


def floor_ms(session: Path, model: str, estimator: str, seconds: float) -> dict[str, float]:
    """The floor of one tick, measured here in one process: the same steps as the service's
    tick (decode, clock, row, model, estimator, continuity, solution, then compose and frame
    VISION_POSITION_ESTIMATE and GPS_INPUT as the adapter does) over the session's first
    ``seconds``, without threads, queues, field log, sockets or waiting (p50 / p99 per INS
    tick that produced a solution, with both messages built on every one of them)."""
    from companion.config import EngineConfig
    from companion.fusion.solution import NavSolution
    from companion.mavlink.geo import VehicleFrame
    from companion.mavlink.gpstime import gps_week_time
    from companion.mavlink.messages import (
        GpsQualityMap,
        pack_gps_input,
        pack_vision_position_estimate,
    )
    from companion.mavlink.packer import frame_v2
    from companion.service.bridge import Bridge, load_engine, nav_settings
    from companion.session.format import SessionReader
    from companion.session.replay import frontend_for

    reader = SessionReader(session)
    cfg = EngineConfig(model=model, estimator=estimator)
    eng = load_engine(cfg)
    frontend = frontend_for(reader)
    clock = [0.0]
    bridge = Bridge(
        frontend,
        eng.nav(nav_settings(cfg)),
        clock=lambda: clock[0],
        codecs={n: s.codec for n, s in reader.sources.items()},
    )
    quality = GpsQualityMap()
    ticks: list[float] = []
    seq = 0
    t_end: float | None = None
    for rec in reader.iter_merged():
        t_end = rec.t_host_s + seconds if t_end is None else t_end
        if rec.t_host_s > t_end:
            break
        clock[0] = rec.t_host_s
        before = bridge.solutions
        t0 = time.perf_counter()
        bridge.push(rec)
        if bridge.solutions != before and frontend.local is not None:
            sol: NavSolution = bridge.last_solution
            if sol.down_m is None:
                sol = NavSolution.from_variances(
                    sol.t_valid_s, sol.north_m, sol.east_m, 0.0, (1.0, 1.0, 1.0)
                )
            unix = 1.7e9 + sol.t_valid_s
            week, week_ms = gps_week_time(unix)
            vf = VehicleFrame(frontend.local, frontend.local.origin)
            for msg in (
                pack_vision_position_estimate(sol, vf, unix_valid_s=unix, reset_counter=0),
                pack_gps_input(
                    sol,
                    frontend.local,
                    unix_valid_s=unix,
                    gps_week=week,
                    gps_week_ms=week_ms,
                    quality=quality,
                ),
            ):
                frame_v2(msg, seq, 1, 197)
                seq = (seq + 1) % 256
            ticks.append(time.perf_counter() - t0)
    ticks.sort()
    if not ticks:
        return {"p50_ms": float("nan"), "p99_ms": float("nan"), "n": 0}
    return {
        "p50_ms": 1e3 * ticks[len(ticks) // 2],
        "p99_ms": 1e3 * ticks[min(len(ticks) - 1, int(0.99 * len(ticks)))],
        "n": len(ticks),
    }


#: Longest wait for the service to start stepping (s).
STARTUP_S = 30.0


def run_one(
    tmp: Path, session: Path, model: str, seconds: float, estimator: str = "fusion"
) -> dict[str, float]:
    import socket

    from companion.session.play import play_session
    from companion.sim.autopilot import BenchAutopilot

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        usbl_port = s.getsockname()[1]
    ins_link, dvl_link = tmp / f"ins-{model[-8:]}", tmp / f"dvl-{model[-8:]}"
    ap = BenchAutopilot()
    status = tmp / "status.json"
    cfg = tmp / "bridge.toml"
    cfg.write_text(f"""
version = 1
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{ins_link}", baudrate = 115200 }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "slcan", channel = "{dvl_link}" }}
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
[engine]
estimator = "{estimator}"
model = "{model}"
[mavlink]
connection = "udpout:127.0.0.1:{ap.port}"
outputs = ["gps_input", "vision_position_estimate"]
rates_hz = {{ gps_input = 10.0, vision_position_estimate = 20.0 }}
[service]
status_file = "{status}"
status_interval_s = 0.5
[logging]
dir = "{tmp / "logs"}"
""")
    stop = threading.Event()
    opened = threading.Event()
    player = threading.Thread(
        target=play_session,
        args=(
            session,
            {
                "ins": f"pty:{ins_link}",
                "dvl": f"slcan-pty:{dvl_link}",
                "usbl": f"udp:127.0.0.1:{usbl_port}",
            },
        ),
        kwargs={
            "wait_ready_s": 3.0,
            "stop_event": stop,
            "on_open": lambda _d: opened.set(),
            "end_s": seconds + STARTUP_S + 5.0,
        },
    )
    player.start()
    opened.wait(20)
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)])
    # The window starts once the service is up and stepping (start-up takes seconds on a
    # loaded machine; a window that began at the launch measured nothing).
    t_up = time.monotonic() + STARTUP_S
    while time.monotonic() < t_up and proc.poll() is None:
        ap.pump(time.monotonic())
        try:
            if json.loads(status.read_text()).get("engine", {}).get("steps", 0) > 0:
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.005)
    else:
        proc.terminate()
        proc.wait(15)
        stop.set()
        player.join(15)
        ap.close()
        raise SystemExit(f"companion run did not start stepping within {STARTUP_S:.0f} s")
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        ap.pump(time.monotonic())
        time.sleep(0.005)
    rss, hwm = _proc_mem_mib(proc.pid)
    st = json.loads(status.read_text())
    proc.terminate()
    proc.wait(15)
    stop.set()
    player.join(15)
    ap.close()
    lat = st.get("latency_ms", {})
    sent = lat.get("wrote_bytes") or {}
    none = lat.get("no_bytes") or {}
    nan = float("nan")
    return {
        "sent_p50_ms": sent.get("p50", nan),
        "sent_p99_ms": sent.get("p99", nan),
        "sent_n": sent.get("n", 0),
        "none_p50_ms": none.get("p50", nan),
        "none_p99_ms": none.get("p99", nan),
        "p50_ms": lat.get("p50", float("nan")),
        "p99_ms": lat.get("p99", float("nan")),
        "max_ms": lat.get("max", float("nan")),
        "n": lat.get("n", 0),
        "rss_mib": rss,
        "peak_rss_mib": hwm,
        "steps": st["engine"]["steps"],
        "gps_input": ap.counts["GPS_INPUT"],
        "vpe": ap.counts["VISION_POSITION_ESTIMATE"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="real-time seconds per engine")
    ap.add_argument(
        "--estimators",
        nargs="+",
        default=["fusion", "ekf", "fixed_lag"],
        help="online estimators over dead reckoning (the BSsMSLNN row is the fusion estimator's)",
    )
    ap.add_argument("--no-bsmslnn", action="store_true", help="skip the BSsMSLNN row")
    args = ap.parse_args()
    import os

    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        session = tmp / "session"
        write_session(
            simulate(SimConfig(scenario="s1", duration_s=args.seconds + STARTUP_S + 20, seed=5)),
            session,
        )
        runs = [(f"{e} (DR)", "dead_reckoning", e) for e in args.estimators]
        if not args.no_bsmslnn:
            print("training a BSsMSLNN for the benchmark (60 iterations)...", flush=True)
            runs.append(("fusion (BSsMSLNN)", str(_train_bsmslnn(tmp)), "fusion"))
        print(f"load average {os.getloadavg()[0]:.2f} at the start")
        print(
            "tick latency (ms) of the service, over all ticks / the ticks that wrote MAVLink "
            "bytes / those that wrote none; floor: the same steps in this process "
            "(floor_ms), measured just before each service run"
        )
        print(
            f"{'engine':<20}{'p50 ms':>8}{'p99 ms':>8}{'max ms':>8}{'n':>6}"
            f"{'sent p50':>9}{'sent p99':>9}{'n':>6}{'none p50':>9}{'none p99':>9}"
            f"{'floor p50':>10}{'floor p99':>10}{'RSS MiB':>9}"
            f"{'peak MiB':>9}{'steps':>7}{'GPS_INPUT':>10}{'VPE':>6}{'load':>6}"
        )
        for name, model, estimator in runs:
            sub = tmp / name.replace(" ", "_").replace("(", "").replace(")", "")
            sub.mkdir()
            fl = floor_ms(session, model, estimator, min(args.seconds, 20.0))
            r = run_one(sub, session, model, args.seconds, estimator)
            print(
                f"{name:<20}{r['p50_ms']:>8.2f}{r['p99_ms']:>8.2f}{r['max_ms']:>8.2f}"
                f"{r['n']:>6}{r['sent_p50_ms']:>9.2f}{r['sent_p99_ms']:>9.2f}{r['sent_n']:>6}"
                f"{r['none_p50_ms']:>9.2f}{r['none_p99_ms']:>9.2f}"
                f"{fl['p50_ms']:>10.3f}{fl['p99_ms']:>10.3f}{r['rss_mib']:>9.1f}"
                f"{r['peak_rss_mib']:>9.1f}{r['steps']:>7}"
                f"{r['gps_input']:>10}{r['vpe']:>6}{os.getloadavg()[0]:>6.2f}",
                flush=True,
            )
        print(f"load average {os.getloadavg()[0]:.2f} at the end")
        print(
            "targets: p99 <= 2 ms with BSsMSLNN (50 ms sample interval), RSS <= 150 MB; "
            "fixed_lag p99 <= 5 ms on an idle machine; issue 24: p50 <= 0.3 ms, p99 <= 1 ms "
            "for ticks that wrote bytes, RSS <= 100 MB"
        )


if __name__ == "__main__":
    main()
