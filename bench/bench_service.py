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
    return {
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
            f"{'engine':<20}{'p50 ms':>8}{'p99 ms':>8}{'max ms':>8}{'n':>6}{'RSS MiB':>9}"
            f"{'peak MiB':>9}{'steps':>7}{'GPS_INPUT':>10}{'VPE':>6}"
        )
        for name, model, estimator in runs:
            sub = tmp / name.replace(" ", "_").replace("(", "").replace(")", "")
            sub.mkdir()
            r = run_one(sub, session, model, args.seconds, estimator)
            print(
                f"{name:<20}{r['p50_ms']:>8.2f}{r['p99_ms']:>8.2f}{r['max_ms']:>8.2f}"
                f"{r['n']:>6}{r['rss_mib']:>9.1f}{r['peak_rss_mib']:>9.1f}{r['steps']:>7}"
                f"{r['gps_input']:>10}{r['vpe']:>6}",
                flush=True,
            )
        print(f"load average {os.getloadavg()[0]:.2f} at the end")
        print(
            "targets: p99 <= 2 ms with BSsMSLNN (50 ms sample interval), RSS <= 150 MB; "
            "fixed_lag p99 <= 5 ms on an idle machine"
        )


if __name__ == "__main__":
    main()
