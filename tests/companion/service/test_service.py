"""The bridge end to end: sessions and live transports in, MAVLink out to a pymavlink peer.

Everything is real: the simulator writes a wire-level session, the drivers decode it, the
engine fuses it, the adapter sends MAVLink 2 over UDP on 127.0.0.1 to a pymavlink endpoint
acting as the autopilot (:class:`BenchAutopilot`).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import EngineConfig, load_config
from companion.mavlink.config import PosErrRule
from companion.mavlink.geo import ardupilot_ne
from companion.mavlink.messages import ardupilot_errors
from companion.service.run import replay_to_mavlink, run_service
from companion.session.format import SessionReader
from companion.sim.autopilot import BenchAutopilot
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate
from drivers.geodesy import GeoPoint, LocalFrame

from process_check import heavy_libraries
from support import poll, read_json

#: End to end: the service as a process over ptys, SLCAN and UDP (slow lane).
pytestmark = pytest.mark.slow

DURATION_S = 40.0
OUTPUTS = {
    "outputs": ["gps_input", "vision_position_estimate"],
    "rates_hz": {"gps_input": 5.0, "vision_position_estimate": 10.0},
}


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("svc") / "s1"
    write_session(simulate(SimConfig(scenario="s1", duration_s=DURATION_S, seed=11)), out)
    return out


def _replay(
    session: Path, ap: BenchAutopilot, engine: EngineConfig | None = None, **kw: Any
) -> tuple[Any, list[Any]]:
    sols: list[Any] = []
    bridge = replay_to_mavlink(
        session,
        f"udpout:127.0.0.1:{ap.port}",
        engine_cfg=engine or EngineConfig(alpha=0.8, beta=0.5),
        on_record=ap.pump,
        on_solution=sols.append,
        mavlink_overrides=OUTPUTS,
        **kw,
    )
    return bridge, sols


def _by_time(sols: list[Any], anchor: tuple[float, float]) -> dict[int, Any]:
    """Solutions keyed by the UTC microseconds the adapter stamps on their messages."""
    return {round((s.t_valid_s - anchor[1] + anchor[0]) * 1e6): s for s in sols}


def test_origin_not_set_we_send_ours_and_messages_match_the_estimate(session: Path) -> None:
    ap = BenchAutopilot(origin=None)
    try:
        bridge, sols = _replay(session, ap)
    finally:
        ap.close()
    reader = SessionReader(session)
    origin = bridge.frontend.origin
    assert origin is not None and ap.origin_set_by_bridge
    assert ap.counts["SET_GPS_GLOBAL_ORIGIN"] == 1
    assert ap.origin == (
        round(origin.latitude_deg * 1e7),
        round(origin.longitude_deg * 1e7),
        round(origin.altitude_m * 1000),
    )
    anchor = reader.utc_anchor
    assert anchor is not None
    by_t = _by_time(sols, anchor)
    frame = LocalFrame(origin)
    gps = ap.timed("GPS_INPUT")
    assert len(gps) > 100
    for _, m in gps:
        s = min(by_t.items(), key=lambda kv: abs(kv[0] - m.time_usec))[1]
        lat, lon = frame.to_geodetic(s.north_m, s.east_m)
        assert abs(m.lat / 1e7 - lat) <= 1e-7 and abs(m.lon / 1e7 - lon) <= 1e-7
    vehicle = GeoPoint(ap.origin[0] / 1e7, ap.origin[1] / 1e7, ap.origin[2] / 1e3)
    vpe = ap.timed("VISION_POSITION_ESTIMATE")
    for _, m in vpe:
        s = by_t[m.usec]
        n, e = ardupilot_ne(vehicle, *frame.to_geodetic(s.north_m, s.east_m))
        assert abs(m.x - n) < 1e-3 and abs(m.y - e) < 1e-3
        # ArduPilot's posErr (cbrt(c0^2 + c6^2 + c11^2)) is the solution's horizontal sigma.
        pos_err, _ = ardupilot_errors(m.covariance, PosErrRule.CBRT)
        assert pos_err == pytest.approx(s.horizontal_sigma_m, rel=1e-5)
    # Rates in session time, within 10 % of the configured ones.
    t_first = min(s.t_valid_s for s in sols)
    span = max(s.t_valid_s for s in sols) - t_first
    assert len(gps) / span == pytest.approx(5.0, rel=0.1)
    assert len(vpe) / span == pytest.approx(10.0, rel=0.1)


def test_vehicle_origin_already_set_is_used_never_overwritten(session: Path) -> None:
    theirs = GeoPoint(30.5002, 114.3497, 20.0)  # ~30 m from the session's own origin
    ap = BenchAutopilot(origin=theirs)
    try:
        _bridge, sols = _replay(session, ap)
    finally:
        ap.close()
    assert ap.counts["SET_GPS_GLOBAL_ORIGIN"] == 0 and not ap.origin_set_by_bridge
    anchor = SessionReader(session).utc_anchor
    assert anchor is not None
    by_t = _by_time(sols, anchor)
    frame = LocalFrame(_bridge.frontend.origin)
    vehicle = GeoPoint(ap.origin[0] / 1e7, ap.origin[1] / 1e7, ap.origin[2] / 1e3)
    vpe = ap.timed("VISION_POSITION_ESTIMATE")
    assert vpe
    for _, m in vpe:
        s = by_t[m.usec]
        n, e = ardupilot_ne(vehicle, *frame.to_geodetic(s.north_m, s.east_m))
        assert abs(m.x - n) < 1e-3 and abs(m.y - e) < 1e-3  # NED from the VEHICLE's origin


def test_stale_dvl_turns_into_growing_uncertainty_not_zero_deltas(
    session: Path, tmp_path: Path
) -> None:
    cut = tmp_path / "dvl_gap"
    shutil.copytree(session, cut, ignore=shutil.ignore_patterns(".table-*"))
    log = cut / "dvl.000.log"
    lines = log.read_text().splitlines(keepends=True)
    t0 = float(lines[0][1 : lines[0].index(")")])
    gap = (t0 + 15.0, t0 + 25.0)
    keep = [ln for ln in lines if not gap[0] <= float(ln[1 : ln.index(")")]) < gap[1]]
    assert len(keep) < len(lines)
    log.write_text("".join(keep))
    # correction_tau_s = 0: what is sent is the estimate itself (no correction being spread),
    # so a position that holds is visible as zero steps.
    engine = EngineConfig(alpha=0.8, beta=0.5, correction_tau_s=0.0)
    ap = BenchAutopilot()
    try:
        _bridge, sols = _replay(cut, ap, engine)
    finally:
        ap.close()
    ap0 = BenchAutopilot()
    try:
        _b0, sols0 = _replay(session, ap0, engine)
    finally:
        ap0.close()

    def window(ss: list[Any]) -> list[Any]:
        return [s for s in ss if gap[0] + 1.5 < s.t_valid_s < gap[1]]

    inside, normal = window(sols), window(sols0)
    assert inside and normal
    sig = np.array([math.sqrt(s.covariance_ned_m2[0][0]) for s in inside])
    sig0 = np.array([math.sqrt(s.covariance_ned_m2[0][0]) for s in normal])
    assert sig.mean() > 2.0 * sig0.mean()  # honest: far less certain without the DVL
    # No invented motion: between fixes the position holds (zero increments are NOT sent as
    # velocity; velocity is withheld while the DVL is stale).
    steps = [
        math.hypot(b.north_m - a.north_m, b.east_m - a.east_m)
        for a, b in itertools.pairwise(inside)
    ]
    assert sum(d == 0.0 for d in steps) > 0.8 * len(steps)
    assert all(s.velocity_ned_mps is None for s in inside)
    after = [s for s in sols if s.t_valid_s > gap[1] + 5.0]
    assert math.sqrt(after[-1].covariance_ned_m2[0][0]) < sig.max()  # recovers with the DVL
    texts = [m.text for _, m in ap.timed("STATUSTEXT")]
    assert any("dvl_stale" in t for t in texts), texts


def test_bad_config_exits_nonzero_naming_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bridge.toml"
    bad.write_text(
        'version = 1\n[sources.ins]\ncodec = "vectornav"\n'
        'transport = { type = "serial", port = "/dev/null" }\n'
        "[engine]\nalpah = 0.5\n"
    )
    r = subprocess.run(
        [sys.executable, "-m", "companion", "run", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "bridge.toml:6: engine.alpah: unknown key" in r.stderr
    assert "Traceback" not in r.stderr


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_play_feeds_pty_virtual_can_and_udp_and_run_reads_them(
    session: Path, tmp_path: Path
) -> None:
    from companion.session.play import play_session

    link = tmp_path / "ins-pty"
    channel = f"bench-{uuid.uuid4().hex}"
    usbl_port = _free_udp_port()
    ap = BenchAutopilot()
    cfg_path = tmp_path / "bridge.toml"
    cfg_path.write_text(f"""
version = 1
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{link}", baudrate = 115200 }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "virtual", channel = "{channel}" }}
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
[engine]
alpha = 0.8
[mavlink]
connection = "udpout:127.0.0.1:{ap.port}"
outputs = ["gps_input", "vision_position_estimate"]
heartbeat_timeout_s = 1.5
[service]
status_file = "{tmp_path / "status.json"}"
status_interval_s = 0.2
[logging]
dir = "{tmp_path / "logs"}"
""")
    cfg = load_config(cfg_path)
    stop_play, stop_run = threading.Event(), threading.Event()
    opened = threading.Event()
    player = threading.Thread(
        target=play_session,
        args=(
            session,
            {
                "ins": f"pty:{link}",
                "dvl": f"can:virtual:{channel}",
                "usbl": f"udp:127.0.0.1:{usbl_port}",
            },
        ),
        kwargs={
            "speed": 2.0,
            "wait_ready_s": 1.5,
            "stop_event": stop_play,
            "on_open": lambda _d: opened.set(),
        },
    )
    player.start()
    assert opened.wait(10)
    runner = threading.Thread(target=run_service, args=(cfg,), kwargs={"stop": stop_run})
    runner.start()
    pausing = {"paused": False}

    def autopilot() -> None:
        while not stop_run.is_set():
            if not pausing["paused"]:
                ap.pump(time.monotonic())
            time.sleep(0.01)

    pump = threading.Thread(target=autopilot)
    pump.start()
    status_file = tmp_path / "status.json"

    def read_status() -> dict[str, Any]:
        return read_json(status_file)

    def link_up(st: dict[str, Any]) -> bool | None:
        return st.get("mavlink", {}).get("link_up")

    def decoded(st: dict[str, Any], source: str) -> int:
        return int(st.get("sources", {}).get(source, {}).get("decoded", 0))

    try:
        status = poll(
            read_status,
            lambda st: link_up(st) is True and decoded(st, "ins") > 100 and decoded(st, "dvl") > 100,
            30.0,
        )
        pausing["paused"] = True  # the autopilot goes silent: link loss
        poll(read_status, lambda st: link_up(st) is False, 15.0)
        pausing["paused"] = False  # and comes back
        status = poll(
            read_status,
            lambda st: link_up(st) is True
            and decoded(st, "usbl") > 3
            and st.get("engine", {}).get("steps", 0) > 100
            and ap.counts.get("GPS_INPUT", 0) > 20
            and ap.counts.get("VISION_POSITION_ESTIMATE", 0) > 20,
            20.0,
        )
    finally:
        stop_play.set()
        stop_run.set()
        player.join(10)
        runner.join(10)
        pump.join(5)
        ap.close()
    assert status["sources"]["ins"]["decoded"] > 100
    assert status["sources"]["dvl"]["decoded"] > 100
    assert status["sources"]["usbl"]["decoded"] > 3
    assert status["engine"]["steps"] > 100
    assert ap.counts["GPS_INPUT"] > 20 and ap.counts["VISION_POSITION_ESTIMATE"] > 20
    # The field log is a valid session with the raw bytes, a tlog and the estimates.
    runs = list((tmp_path / "logs").iterdir())
    assert len(runs) == 1
    reader = SessionReader(runs[0])
    assert sum(1 for _ in reader.iter_source("ins")) > 0
    assert any(p.suffix == ".tlog" for p in runs[0].iterdir())
    assert (runs[0] / "estimates.csv").read_text().count("\n") > 100


def test_sigterm_and_sd_notify_against_a_real_socket(tmp_path: Path) -> None:
    sock_path = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(sock_path))
    ns.settimeout(0.2)
    usbl_port = _free_udp_port()
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(f"""
version = 1
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
[service]
status_file = "{tmp_path / "status.json"}"
status_interval_s = 0.2
[logging]
dir = "{tmp_path / "logs"}"
""")
    env = {**os.environ, "NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "1000000"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--config", str(cfg)],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    got: list[str] = []
    try:
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and not (
            any("READY=1" in g for g in got)
            and sum("WATCHDOG=1" in g for g in got) >= 2
            and any("STATUS=" in g for g in got)
        ):
            with contextlib.suppress(TimeoutError):
                got.append(ns.recv(4096).decode())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(
                b"$PSONLLD,170004.53,ALVIN 914,A,28.8114807,-87.80925696,1951.156,13.96,"
                b"13.96,0.00,2.62,,,,*6F\r\n",
                ("127.0.0.1", usbl_port),
            )
        time.sleep(0.6)
        # The live service stays lean: none of the study's or the smoothers' packages loaded.
        loaded = heavy_libraries(proc.pid)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(15)
        while True:
            try:
                got.append(ns.recv(4096).decode())
            except TimeoutError:
                break
    finally:
        if proc.poll() is None:
            proc.kill()
        ns.close()
    assert rc == 0, proc.stderr.read() if proc.stderr else ""
    assert not loaded, f"companion run loaded {sorted(loaded)}"
    assert any(g.startswith("READY=1") for g in got)
    assert sum(g == "WATCHDOG=1" for g in got) >= 2
    assert any(g.startswith("STATUS=") and "usbl=" in g for g in got)
    assert any(g.startswith("STOPPING=1") for g in got)
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["stopped"] is True and status["sources"]["usbl"]["decoded"] == 1
    run_dir = next((tmp_path / "logs").iterdir())
    assert [r.data[:8] for r in SessionReader(run_dir).iter_source("usbl")] == [b"$PSONLLD"]
    r = subprocess.run(
        [sys.executable, "-m", "companion", "status", "--file", str(tmp_path / "status.json")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    # A stopped service is not shown as live: exit 3, said first, sources in brackets.
    assert r.returncode == 3, r.stderr
    assert r.stdout.startswith("stopped") and "usbl" in r.stdout and "(ok)" in r.stdout


def test_disk_guard_disables_the_field_log_but_navigation_goes_on(tmp_path: Path) -> None:
    port = _free_udp_port()
    cfg_path = tmp_path / "bridge.toml"
    cfg_path.write_text(f"""
version = 1
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {port} }}
[service]
status_file = "{tmp_path / "status.json"}"
status_interval_s = 0.1
[logging]
dir = "{tmp_path / "logs"}"
min_free_mib = 1e12
""")
    stop = threading.Event()
    runner = threading.Thread(
        target=run_service, args=(load_config(cfg_path),), kwargs={"stop": stop}
    )
    runner.start()
    status_file = tmp_path / "status.json"

    def read_status() -> dict[str, Any]:
        return read_json(status_file)

    try:
        poll(read_status, lambda st: "usbl" in st.get("sources", {}), 10.0)  # its port is open
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(
                b"$PSONLLD,170004.53,ALVIN 914,A,28.8114807,-87.80925696,1951.156,13.96,"
                b"13.96,0.00,2.62,,,,*6F\r\n",
                ("127.0.0.1", port),
            )
        poll(read_status, lambda st: st["sources"]["usbl"]["decoded"] == 1, 10.0)
    finally:
        stop.set()
        runner.join(10)
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["sources"]["usbl"]["decoded"] == 1  # still decoding
    log = status["logging"]
    assert log["state"] == "degraded" and "paused" in log["reason"]  # and says why
    assert log["dropped_records"] == {"usbl": 1}  # what the raw log did not take is counted
    (run_dir,) = list((tmp_path / "logs").iterdir())
    assert list(SessionReader(run_dir).iter_source("usbl")) == []  # nothing written
