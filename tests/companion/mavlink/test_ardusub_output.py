"""What ArduSub receives, end to end: a simulated dive replayed with the defaults of
``companion replay --mavlink`` into the bench autopilot over UDP on 127.0.0.1, every message
decoded there and read as ArduPilot reads it (issue 14's acceptance, on a 120-s dive; the
300-s figures are in ``bench/bench_ardusub_output.py``)."""

from __future__ import annotations

import itertools
import math
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli.main import main as companion_main
from companion.config import EngineConfig
from companion.service.run import replay_to_mavlink, replay_track
from companion.session.format import SessionReader
from companion.sim.autopilot import BenchAutopilot, ReceivedPosition, assess_track
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate
from drivers.geodesy import LocalFrame

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ardusub") / "s1_seed3"
    write_session(simulate(SimConfig(scenario="s1", depth_m=0.3, duration_s=120.0, seed=3)), out)
    return out


def _reference(session: Path) -> Any:
    truth = np.genfromtxt(session / "truth.csv", delimiter=",", names=True)

    def at(t: float) -> tuple[float, float] | None:
        if not truth["t_host_s"][0] <= t <= truth["t_host_s"][-1]:
            return None
        return (
            float(np.interp(t, truth["t_host_s"], truth["north_m"])),
            float(np.interp(t, truth["t_host_s"], truth["east_m"])),
        )

    return at


def test_defaults_send_the_bundled_engine_continuously_with_the_sigma_ardupilot_reads(
    dive: Path,
) -> None:
    sols: dict[int, Any] = {}
    reader = SessionReader(dive)
    anchor = reader.utc_anchor
    assert anchor is not None

    def on_solution(sol: Any) -> None:
        sols[round((sol.t_valid_s - anchor[1] + anchor[0]) * 1e6)] = sol

    peer = BenchAutopilot()
    try:
        bridge = replay_to_mavlink(
            dive,
            f"udpout:127.0.0.1:{peer.port}",
            mavlink_overrides={"outputs": ["vision_position_estimate", "gps_input"]},
            on_record=peer.pump,
            on_solution=on_solution,
        )
    finally:
        peer.close()
    st = bridge.status()
    # The bundled engine, said to be the default; fixes are used (not dead reckoning).
    assert st["engine"]["default"] is True and st["engine"]["weight"] == "adaptive"
    assert st["engine"]["fixes"].get("usbl_accepted", 0) > 50
    assert bridge.frontend.origin is not None
    frame = LocalFrame(bridge.frontend.origin)
    vpe = peer.positions("VISION_POSITION_ESTIMATE", frame, anchor)
    gps = peer.positions("GPS_INPUT", frame, anchor)
    assert len(vpe) > 1000 and len(gps) > 500

    # ArduPilot's posErr (cube root of the squared diagonal) and GPS_INPUT's horiz_accuracy
    # equal the sigma of the solution each message carries, within 1 %.
    for m in peer.of("VISION_POSITION_ESTIMATE"):
        c = m.covariance
        pos_err = (c[0] ** 2 + c[6] ** 2 + c[11] ** 2) ** (1 / 3)
        assert pos_err == pytest.approx(sols[m.usec].horizontal_sigma_m, rel=0.01)
    for m in peer.of("GPS_INPUT"):
        assert m.horiz_accuracy == pytest.approx(sols[m.time_usec].horizontal_sigma_m, rel=0.01)

    reference = _reference(dive)
    a = assess_track(vpe, reference)
    g = assess_track(gps, reference)
    # Continuous: no step between consecutive messages beyond 3 sent sigmas, except where the
    # reset_counter was bumped (none on this dive).
    assert a.max_step_ratio <= 3.0 and g.max_step_ratio <= 3.0
    # Consistent: at most 2 % of the messages beyond 3 sigma of their own uncertainty.
    assert a.beyond_3sigma <= 0.02 and g.beyond_3sigma <= 0.02
    # The bundled engine's accuracy, not dead reckoning's.
    estimates, _ = replay_track(dive, engine_cfg=EngineConfig(fusion="none"))
    t_est = [anchor[1] + p.t_s - anchor[0] for p in estimates]
    dr = [
        ReceivedPosition(t, *frame.to_local(p.latitude_deg, p.longitude_deg), p.sigma_m, None)
        for t, p in zip(t_est, estimates, strict=True)
    ]
    dead_reckoning = assess_track(dr, reference)
    assert a.rmse_m < 0.5 * dead_reckoning.rmse_m and a.rmse_m < 0.6
    # Latency per output, and the delay parameters from its minimum.
    lat = st["mavlink"]["latency_ms"]
    assert set(lat) == {"vision_position_estimate", "gps_input"}
    for v in lat.values():
        assert 0 < v["min"] <= v["median"] <= v["p95"] <= v["max"]
    rec = st["mavlink"]["recommended_params"]
    assert rec["VISO_DELAY_MS"] == math.ceil(lat["vision_position_estimate"]["min"] - 1e-6)
    assert rec["GPS1_DELAY_MS"] == math.ceil(lat["gps_input"]["min"] - 1e-6)


def test_a_jump_that_is_the_truth_bumps_the_reset_counter(dive: Path, tmp_path: Path) -> None:
    """No fixes for 40 s and, inside that, no DVL for 10 s (cut from a copy of the dive): the
    estimate stands still while the DVL is gone (honest growing sigma, nothing sent) and is
    10 m behind when fixes return; the first fix after the outage moves the output at once
    with reset_counter bumped, and every other step stays within 3 sigma. (A fix outage
    alone is no jump on this dive: dead reckoning drifts under a metre in 40 s, within 3
    sigma, and is spread like any correction.)"""
    import shutil

    from companion.session.format import SessionWriter

    reader = SessionReader(dive)
    cut = tmp_path / "outage"
    t0 = min(r.t_host_s for r in reader.iter_merged())
    extra = {k: v for k, v in reader.manifest.items() if k == "extra"}
    with SessionWriter(
        cut,
        reader.sources,
        created_utc=reader.manifest["created_utc"],
        monotonic_anchor_s=reader.manifest["monotonic_anchor_s"],
        origin=reader.origin,
        extra=extra.get("extra"),
        dbc_files={"dvl": dive / "dvl.dbc"},
    ) as w:
        for r in reader.iter_merged():
            if r.source in ("usbl", "sonar") and 40.0 <= r.t_host_s - t0 <= 80.0:
                continue
            if r.source == "dvl" and 50.0 <= r.t_host_s - t0 <= 60.0:
                continue
            w.write(r)
    shutil.copy(dive / "truth.csv", cut / "truth.csv")
    peer = BenchAutopilot()
    try:
        bridge = replay_to_mavlink(cut, f"udpout:127.0.0.1:{peer.port}", on_record=peer.pump)
    finally:
        peer.close()
    anchor = reader.utc_anchor
    assert anchor is not None and bridge.frontend.origin is not None
    vpe = peer.positions("VISION_POSITION_ESTIMATE", LocalFrame(bridge.frontend.origin), anchor)
    resets = bridge.status()["engine"]["output"]["resets"]
    assert set(resets) - {"start"} <= {"outage", "large_correction", "reacquired"}
    assert sum(resets.values()) >= 2, resets
    a = assess_track(vpe, _reference(cut))
    assert a.resets >= 1 and a.max_step_ratio <= 3.0
    bumped = [
        math.hypot(b.north_m - p.north_m, b.east_m - p.east_m)
        for p, b in itertools.pairwise(vpe)
        if b.reset_counter != p.reset_counter
    ]
    assert max(bumped) > 3 * a.median_sigma_m  # the jump was real, and announced


def _pump_until(peer: BenchAutopilot, stop: threading.Event) -> None:
    last = 0.0
    while not stop.is_set():
        now = time.monotonic()
        if peer.addr is not None and now - last >= 0.1:
            peer.heartbeat()
            last = now
        peer.pump(timeout_s=0.01)


def test_replay_command_takes_outputs_and_a_service_config(
    dive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(
        "version = 1\n"
        '[sources.ins]\ncodec = "vectornav"\n'
        'transport = { type = "serial", port = "/dev/ttyUSB0", baudrate = 115200 }\n'
        "[engine]\ngating = false\ncorrection_tau_s = 0.5\n"
        '[mavlink]\noutputs = ["vision_position_estimate"]\n'
        "rates_hz = { gps_input = 2.0, vision_speed_estimate = 4.0 }\n"
    )
    peer = BenchAutopilot()
    stop = threading.Event()
    th = threading.Thread(target=_pump_until, args=(peer, stop), daemon=True)
    th.start()
    try:
        rc = companion_main(
            [
                "replay",
                str(dive),
                "--mavlink",
                f"udpout:127.0.0.1:{peer.port}",
                "--outputs",
                "gps_input,vision_speed_estimate",
                "--config",
                str(cfg),
                "--realtime",
                "--speed",
                "8",
            ]
        )
    finally:
        stop.set()
        th.join(5.0)
        peer.close()
    assert rc == 0
    out = capsys.readouterr().out
    # --outputs replaced the config's outputs; the config's rates and [engine] were used.
    assert peer.counts["GPS_INPUT"] > 0 and peer.counts["VISION_SPEED_ESTIMATE"] > 0
    assert peer.counts["VISION_POSITION_ESTIMATE"] == 0
    ratio = peer.counts["VISION_SPEED_ESTIMATE"] / peer.counts["GPS_INPUT"]
    assert ratio == pytest.approx(2.0, rel=0.15)
    assert "NOT the bundled default" in out and "engine.gating = False overrides True" in out
    assert "latency gps_input: min" in out and "set GPS1_DELAY_MS = " in out


def test_a_bad_output_name_is_one_line(dive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = companion_main(
        ["replay", str(dive), "--mavlink", f"udpout:127.0.0.1:{port}", "--outputs", "gps"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "mavlink.outputs" in err and len(err.strip().splitlines()) == 1
