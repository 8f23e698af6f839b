"""``companion run`` live with each online estimator, at an INS rate that is not 20 Hz.

A simulated dive at INS 50 Hz is played in real time onto a pty (INS), python-can's virtual
bus (DVL) and UDP on 127.0.0.1 (USBL); the service reads them with ``[engine] estimator`` set,
and a bench autopilot takes its MAVLink. Checked: it steps at the measured 50 Hz, sends, and
what it sends is near the reference (the status's estimate against the session's truth).
"""

from __future__ import annotations

import json
import socket
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_config
from companion.service.run import run_service
from companion.sim.autopilot import BenchAutopilot
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate, with_overrides
from drivers.geodesy import GeoPoint, LocalFrame

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("live") / "s1_50hz"
    cfg = with_overrides(SimConfig(scenario="s1", duration_s=40.0, seed=21), {"ins.rate_hz": 50.0})
    write_session(simulate(cfg), out)
    return out


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("estimator", ["fusion", "ekf", "fixed_lag"])
def test_run_live_with_each_estimator(session: Path, tmp_path: Path, estimator: str) -> None:
    from companion.session.play import play_session

    sim = json.loads((session / "sim.json").read_text())["config"]
    link = tmp_path / "ins-pty"
    channel = f"live-{uuid.uuid4().hex}"
    usbl_port = _free_udp_port()
    ap = BenchAutopilot()
    lever = sim["usbl"]["transponder_lever_arm_m"]
    cfg_path = tmp_path / "bridge.toml"
    cfg_path.write_text(f"""
version = 1
[origin]
latitude_deg = {sim["origin_latitude_deg"]}
longitude_deg = {sim["origin_longitude_deg"]}
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{link}", baudrate = 115200 }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "virtual", channel = "{channel}" }}
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
extra = {{ lever_arm_body_m = {json.dumps(lever)} }}
[engine]
estimator = "{estimator}"
[mavlink]
connection = "udpout:127.0.0.1:{ap.port}"
outputs = ["vision_position_estimate"]
[service]
status_file = "{tmp_path / "status.json"}"
status_interval_s = 0.2
[logging]
enabled = false
[status_page]
enabled = false
""")
    cfg = load_config(cfg_path, env={})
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
        kwargs={"wait_ready_s": 1.5, "stop_event": stop_play, "on_open": lambda _d: opened.set()},
    )
    player.start()
    assert opened.wait(10)
    runner = threading.Thread(target=run_service, args=(cfg,), kwargs={"stop": stop_run})
    runner.start()
    t_end = time.monotonic() + 14.0
    samples = []
    try:
        while time.monotonic() < t_end:
            ap.pump(time.monotonic())
            time.sleep(0.01)
            try:
                st = json.loads((tmp_path / "status.json").read_text())
            except (OSError, ValueError):
                continue
            e = st.get("engine", {})
            if e.get("north_m") is not None:
                samples.append((time.monotonic(), e["north_m"], e["east_m"]))
    finally:
        stop_play.set()
        stop_run.set()
        player.join(10)
        runner.join(10)
        ap.close()
    e = st["engine"]
    assert e["estimator"] == estimator and e["rate_error"] is None
    assert e["ins_rate_hz"] == pytest.approx(50.0, rel=0.05)
    assert e["steps"] > 200 and e["state"] in ("ok", "no_recent_fix")
    assert ap.counts["VISION_POSITION_ESTIMATE"] > 30
    # What it estimates stays near the dive (the vehicle moves ~1 m/s; a 20 Hz-assuming
    # engine at 50 Hz ran 2.5x too fast: metres off within seconds).
    assert samples
    truth = np.genfromtxt(session / "truth.csv", delimiter=",", names=True)
    frame = LocalFrame(GeoPoint(sim["origin_latitude_deg"], sim["origin_longitude_deg"]))
    tn = np.array(
        [frame.to_local(a, b) for a, b in zip(truth["latitude_deg"], truth["longitude_deg"], strict=True)]
    )  # fmt: skip
    _, n, east = samples[-1]
    nearest = float(np.min(np.hypot(tn[:, 0] - n, tn[:, 1] - east)))
    assert nearest < 2.0, (estimator, nearest)
