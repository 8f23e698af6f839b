"""The new sensors end to end: recorded from real transports (TCP and HTTP on 127.0.0.1, a
pty), replayed through the drivers, and a dive with each one driven through the whole bridge
into the bench autopilot, whose positions must match the same dive with the original DVL/USBL."""

from __future__ import annotations

import http.server
import json
import os
import socket
import threading
import time
import tty
from pathlib import Path
from typing import Any, ClassVar

import pytest

from companion.config import EngineConfig, load_config
from companion.service.run import replay_to_mavlink
from companion.session.format import SessionReader, SessionWriter
from companion.session.record import record
from companion.session.replay import decode_session
from companion.sim.autopilot import BenchAutopilot
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate
from drivers.codecs import nortek_dvl, pd6, wl_dvl_json, wl_dvl_serial, wl_ugps
from drivers.frames import DvlFrame, Received, Rejection, UsblFix
from drivers.geodesy import GeoPoint
from drivers.source import SourceSpec

from support import DATA

pytestmark = pytest.mark.slow

UNIX = 1.7e9  # the simulated DVL clock starts near 0: put it on the Unix epoch


def _config(tmp: Path, name: str, codec: str, transport: str, opts: str = "") -> Path:
    p = tmp / "rec.toml"
    p.write_text(
        f'version = 1\n[sources.{name}]\ncodec = "{codec}"\ntransport = {transport}\n{opts}\n'
    )
    return p


def test_tcp_dvl_records_reconnects_and_gets_its_commands_each_time(tmp_path: Path) -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]
    lines = (DATA / "wl_dvl/tcp_good.jsonl").read_bytes()
    greetings: list[bytes] = []

    def serve() -> None:
        for k in range(2):  # the DVL "reboots" once: the bridge must reconnect
            conn, _ = srv.accept()
            conn.settimeout(2.0)
            got = b""
            while got.count(b"\n") < 2:
                got += conn.recv(4096)
            greetings.append(got)
            # after the reboot: later pings (10 s on), not the same ones again
            conn.sendall(
                lines
                if k == 0
                else lines.replace(b'"time_of_validity": 1765990', b'"time_of_validity": 1766000')
            )
            time.sleep(0.2)
            conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    cfg = load_config(
        _config(
            tmp_path,
            "dvl",
            "wl_dvl_json",
            f'{{ type = "tcp", host = "127.0.0.1", port = {port} }}',
            "codec_options = { reset_dead_reckoning_on_connect = true, "
            "set_config = { speed_of_sound = 1480.0 } }",
        )
    )
    stats = record(cfg, tmp_path / "s", duration_s=2.5)
    th.join(5)
    srv.close()
    assert len(greetings) == 2
    for g in greetings:
        assert b'"set_config"' in g and b'"reset_dead_reckoning"' in g
    assert stats.reconnects["dvl"] >= 1
    items = list(decode_session(tmp_path / "s"))
    vel = [i for i in items if isinstance(i, DvlFrame)]
    assert len(vel) == 6 and all(v.velocity_valid for v in vel)
    assert not [i for i in items if isinstance(i, Rejection)]


class _Ugps(http.server.BaseHTTPRequestHandler):
    answers: ClassVar[dict[str, tuple[int, bytes]]] = {}

    def do_GET(self) -> None:
        status, body = self.answers.get(self.path, (404, b'{"error": "not found"}'))
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


def test_ugps_http_api_is_polled_at_its_rate_and_recorded(tmp_path: Path) -> None:
    master = GeoPoint(59.9101, 10.7301)
    fix = UsblFix("u", 0.0, 59.9103, 10.7304, 11.5, 0.65, "locator")
    ms = {"lat": 59.9101, "lon": 10.7301, "orientation": 30.0, "numsats": 11, "hdop": 0.8}
    _Ugps.answers = {
        wl_ugps.ACOUSTIC_PATH: (200, json.dumps(wl_ugps.acoustic_for(fix, master, 30.0)).encode()),
        wl_ugps.MASTER_PATH: (200, json.dumps(ms).encode()),
    }
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Ugps)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    cfg = load_config(
        _config(
            tmp_path,
            "ugps",
            "wl_ugps",
            f'{{ type = "http_poll", host = "127.0.0.1", port = {port}, rate_hz = 10.0 }}',
        )
    )
    try:
        stats = record(cfg, tmp_path / "s", duration_s=1.5)
    finally:
        server.shutdown()
    assert 10 <= stats.records["ugps"] <= 17  # 10 Hz for 1.5 s
    items = list(decode_session(tmp_path / "s"))
    fixes = [i for i in items if isinstance(i, UsblFix)]
    assert len(fixes) == 1  # the same solution on every poll is one fix
    assert fixes[0].latitude_deg == pytest.approx(59.9103, abs=1e-7)
    assert fixes[0].t_valid_s <= fixes[0].t_host_s


@pytest.mark.parametrize(
    ("codec", "capture"),
    [
        ("wl_dvl_serial", "wl_dvl/serial_good.txt"),
        ("nortek_dvl", "nortek_dvl/good.txt"),
        ("pd6", "pd6/good.txt"),
    ],
)
def test_serial_dvls_record_from_a_pty(tmp_path: Path, codec: str, capture: str) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    cfg = load_config(
        _config(tmp_path, "dvl", codec, f'{{ type = "serial", port = "{os.ttyname(slave)}" }}')
    )
    data = (DATA / capture).read_bytes()

    def write() -> None:
        time.sleep(0.5)
        os.write(master, data)

    threading.Thread(target=write, daemon=True).start()
    try:
        record(cfg, tmp_path / "s", duration_s=1.5)
    finally:
        os.close(master)
        os.close(slave)
    got = b"".join(r.data for r in SessionReader(tmp_path / "s").iter_source("dvl"))
    assert got == data
    frames = [i for i in decode_session(tmp_path / "s") if isinstance(i, DvlFrame)]
    assert len(frames) == 3 or (codec == "wl_dvl_serial" and len(frames) == 4)


# --- a dive with each new sensor reaches the bench autopilot ---------------------------------
@pytest.fixture(scope="module")
def dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dive") / "s1"
    write_session(simulate(SimConfig(scenario="s1", duration_s=40.0, seed=5)), out)
    return out


def _dvl_bytes(codec: str, f: DvlFrame) -> bytes:
    assert f.t_sensor_s is not None
    if codec == "wl_dvl_json":
        g = DvlFrame(f.source, f.t_host_s, f.velocity_body_mps, f.velocity_valid, f.bottom_lock,
                     f.altitude_m, f.figure_of_merit_mps or 0.0, t_sensor_s=f.t_sensor_s + UNIX)  # fmt: skip
        return wl_dvl_json.encode_velocity(g)
    if codec == "wl_dvl_serial":
        g = DvlFrame(f.source, f.t_host_s, f.velocity_body_mps, f.velocity_valid, f.bottom_lock,
                     f.altitude_m, f.figure_of_merit_mps or 0.0, t_sensor_s=f.t_sensor_s + UNIX)  # fmt: skip
        return wl_dvl_serial.encode_wrz(g)
    if codec == "nortek_dvl":
        g = DvlFrame(f.source, f.t_host_s, f.velocity_body_mps, f.velocity_valid, f.bottom_lock,
                     f.altitude_m, f.figure_of_merit_mps, t_sensor_s=f.t_sensor_s + UNIX)  # fmt: skip
        return nortek_dvl.encode_frame(g, "PNORBT9")
    g = DvlFrame(f.source, f.t_host_s, f.velocity_body_mps, f.velocity_valid, f.bottom_lock,
                 f.altitude_m, f.figure_of_merit_mps, t_sensor_s=(f.t_sensor_s + 3600.0) % 86400)  # fmt: skip
    return pd6.encode_ensemble(g)


def _converted(
    dive: Path, out: Path, *, dvl: str | None = None, ugps: bool = False, sonar: bool = True
) -> Path:
    """The same dive with its DVL (CAN) or USBL written in another sensor's format (and
    without its sonar when ``sonar`` is False)."""
    reader = SessionReader(dive)
    frames = list(decode_session(dive))
    sources = {n: s for n, s in reader.sources.items() if sonar or n != "sonar"}
    if dvl is not None:  # the same clock settings as the original DVL's, less its counter wrap
        orig = sources["dvl"]
        clock = {k: v for k, v in orig.clock.items() if k != "wrap_s"}
        sources["dvl"] = SourceSpec(kind="bytes", codec=dvl, transport={"type": "tcp", "host": "127.0.0.1", "port": 1}, clock=clock, latency_s=orig.latency_s)  # fmt: skip
    master = GeoPoint(30.5, 114.35)
    if ugps:
        sources["usbl"] = SourceSpec(
            kind="bytes", codec="wl_ugps", transport={"type": "http_poll", "host": "127.0.0.1"}
        )
    anchor = reader.manifest["monotonic_anchor_s"]
    dbc = {n: str(reader.dbc_path(n)) for n, s in sources.items() if s.kind == "can"}
    w = SessionWriter(out, sources, created_utc=reader.manifest["created_utc"], monotonic_anchor_s=anchor, origin=reader.origin, dbc_files=dbc)  # fmt: skip
    by_source: dict[str, list[Received]] = {}
    for rec in reader.iter_merged():
        if (dvl is not None and rec.source == "dvl") or (ugps and rec.source == "usbl"):
            continue
        if rec.source not in sources:
            continue
        by_source.setdefault(rec.source, []).append(rec)
    extra: list[Received] = []
    ms = {"lat": master.latitude_deg, "lon": master.longitude_deg, "orientation": 40.0}
    previous = None
    for f in frames:
        if dvl is not None and isinstance(f, DvlFrame):
            extra.append(Received("dvl", f.t_host_s, _dvl_bytes(dvl, f)))
        if ugps and isinstance(f, UsblFix):
            # Polls just before and just after the ping: the new solution is valid in between.
            if previous is not None:
                env = wl_ugps.encode_poll(f.t_valid_s - 0.02, previous, ms)
                extra.append(Received("usbl", f.t_valid_s - 0.01, env))
            previous = wl_ugps.acoustic_for(f, master, 40.0)
            env = wl_ugps.encode_poll(f.t_valid_s + 0.02, previous, ms)
            extra.append(Received("usbl", max(f.t_host_s, f.t_valid_s + 0.03), env))
    merged = sorted([r for rs in by_source.values() for r in rs] + extra, key=lambda r: r.t_host_s)
    for rec in merged:
        w.write(rec)
    w.close()
    return out


def _to_bench(session: Path) -> tuple[BenchAutopilot, list[Any]]:
    ap = BenchAutopilot(origin=None)
    sols: list[Any] = []
    try:
        replay_to_mavlink(
            session,
            f"udpout:127.0.0.1:{ap.port}",
            engine_cfg=EngineConfig(alpha=0.8, beta=0.5),
            on_record=ap.pump,
            on_solution=sols.append,
            mavlink_overrides={"outputs": ["gps_input"], "rates_hz": {"gps_input": 5.0}},
        )
    finally:
        ap.close()
    return ap, sols


@pytest.fixture(scope="module")
def baseline(dive: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[bool, list[Any]]:
    """The original dive's solutions, with and without its sonar (the new DVLs carry no
    depth, and sonar fixes need one: they are compared with the dive without sonar)."""
    plain = _converted(dive, tmp_path_factory.mktemp("nosonar") / "s", sonar=False)
    return {True: _to_bench(dive)[1], False: _to_bench(plain)[1]}


@pytest.mark.parametrize(
    ("dvl", "ugps"),
    [
        ("wl_dvl_json", False),
        ("wl_dvl_serial", False),
        ("nortek_dvl", False),
        ("pd6", False),
        (None, True),
    ],
)
def test_a_dive_with_each_sensor_reaches_the_bench_autopilot(
    dive: Path, baseline: dict[bool, list[Any]], tmp_path: Path, dvl: str | None, ugps: bool
) -> None:
    session = _converted(dive, tmp_path / "conv", dvl=dvl, ugps=ugps, sonar=dvl is None)
    ap, sols = _to_bench(session)
    base_sols = baseline[dvl is None]
    assert ap.counts["GPS_INPUT"] > 100
    assert len(sols) > 0.9 * len(base_sols)
    # Same dive, same engine: the track follows the original within the encodings' rounding.
    base = {round(s.t_valid_s, 3): s for s in base_sols}
    diffs = [
        ((s.north_m - base[k].north_m) ** 2 + (s.east_m - base[k].east_m) ** 2) ** 0.5
        for s in sols
        if (k := round(s.t_valid_s, 3)) in base
    ]
    assert len(diffs) > 0.8 * len(base_sols)
    assert max(diffs) < 0.1
