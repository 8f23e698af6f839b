"""The live status page of ``companion run`` (``companion/service/statuspage.py``).

Fast lane: the ``[status_page]`` settings, the bounded track, the server over 127.0.0.1 (the
page and its bundled assets, ``/status`` JSON, the ``/events`` stream, a client that goes away,
one that stops reading, too many clients, a port in use) and the service serving it.

Slow lane (the acceptance test of issue 13, part 3): ``companion play`` streams a simulated dive
onto ptys, SLCAN and UDP, ``companion run`` reads it with the page on, and headless Chromium
(driven over its DevTools pipe, so the page's own event stream keeps updating it) takes a
screenshot and the DOM: the track and every source's health row must be there, and drawn.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import math
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import types
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from process_check import heavy_libraries

from companion.config import StatusPageConfig, load_config
from companion.service import statuspage
from companion.service.statuspage import RETRY_S, StatusPage, TrackHistory, encode_snapshot
from drivers.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
STATIC = ROOT / "companion" / "service" / "static"


# ---------------------------------------------------------------------------------------------
# Settings


def _cfg_file(tmp_path: Path, page: str) -> Path:
    p = tmp_path / "bridge.toml"
    p.write_text(
        'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        'transport = { type = "udp", host = "127.0.0.1", port = 10110 }\n'
        f"[status_page]\n{page}\n"
    )
    return p


def test_defaults_are_this_host_only(tmp_path: Path) -> None:
    cfg = load_config(_cfg_file(tmp_path, ""), env={})
    assert cfg.status_page == StatusPageConfig()
    assert cfg.status_page.enabled and cfg.status_page.bind == "127.0.0.1"


def test_settings_file_environment_and_port_zero(tmp_path: Path) -> None:
    path = _cfg_file(tmp_path, 'bind = "0.0.0.0"\nport = 0\ninterval_s = 0.2')
    cfg = load_config(path, env={"COMPANION_STATUS_PAGE_TRACK_POINTS": "50"})
    assert (cfg.status_page.bind, cfg.status_page.port) == ("0.0.0.0", 0)
    assert cfg.status_page.interval_s == 0.2 and cfg.status_page.track_points == 50
    off = load_config(path, env={"COMPANION_STATUS_PAGE_ENABLED": "false"})
    assert off.status_page.enabled is False


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("prot = 8080", "status_page.prot: unknown key; known here: bind, enabled"),
        ("port = 70000", "status_page.port"),
        ("port = -1", "status_page.port"),
        ('port = "8080"', "status_page.port"),
        ('bind = "localhots"', "status_page.bind: must be an IP address"),
        ("enabled = 1", "status_page.enabled"),
        ("interval_s = 0", "status_page.interval_s"),
    ],
)
def test_typos_and_bad_values_name_the_key_and_line(
    tmp_path: Path, text: str, message: str
) -> None:
    path = _cfg_file(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(path, env={})
    assert message in str(e.value)
    assert str(e.value).startswith(f"{path}:6: "), str(e.value)  # the line of the key


def test_a_misspelt_section_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "bridge.toml"
    p.write_text(
        'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        'transport = { type = "udp", host = "127.0.0.1", port = 10110 }\n[status_pages]\n'
    )
    with pytest.raises(ConfigError, match=r"status_pages: unknown key; known here: .*status_page"):
        load_config(p, env={})


# ---------------------------------------------------------------------------------------------
# The bounded track


def test_track_stays_bounded_and_covers_the_whole_run() -> None:
    track = TrackHistory(100, spacing_s=0.05)
    for i in range(20 * 3600):  # an hour at 20 Hz
        t = i * 0.05
        track.add(t, math.sin(t / 100), math.cos(t / 100), 1.0)
    assert len(track.points) <= 100
    assert track.points[0][0] == 0.0  # the start of the dive is still there ...
    assert track.points[-1][0] > 3600 - 2 * track.spacing_s  # ... and the latest
    gaps = [b[0] - a[0] for a, b in zip(track.points, track.points[1:], strict=False)]
    assert max(gaps) <= 2 * min(gaps) + 1e-9  # evenly thinned


def test_fixes_are_kept_per_source_and_statustexts_both_ways() -> None:
    from companion.mavlink.autopilot import StatusText
    from drivers.frames import ReferenceFix, UsblFix

    texts: list[StatusText] = []
    adapter = types.SimpleNamespace(
        status=lambda: types.SimpleNamespace(
            autopilot=types.SimpleNamespace(statustexts=tuple(texts))
        )
    )
    bridge = _FakeBridge()
    bridge.adapter = adapter
    now = [50.0]
    page = StatusPage(StatusPageConfig(port=0, fix_points=10), clock=lambda: now[0])
    page.start(bridge, lambda: {"sources": {}})
    try:
        for i in range(2000):  # a 20 Hz reference for 100 s, a 1 Hz USBL
            t = i * 0.05
            page.on_frame(ReferenceFix("rtk", t, 30.0, 114.0, None, 4, 12, 0.8, 1.0, 2.0, t))
            if i % 20 == 0:
                page.on_frame(UsblFix("usbl", t, 30.0, 114.0, 5.0, 2.5, "1", 3.0, 4.0, t))
        texts.append(StatusText(4, "EKF3 IMU0 is using GPS", 49.0))
        page.tick(["companion: usbl waiting -> ok"])
        now[0] += 1.0
        page.tick()
        snap = json.loads(page.encoded()[1])
    finally:
        page.close()
    by_src = {s: [f for f in snap["fixes"] if f[1] == s] for s in ("rtk", "usbl")}
    assert 5 <= len(by_src["rtk"]) <= 10 and 5 <= len(by_src["usbl"]) <= 10
    assert by_src["usbl"][-1][5] == "usbl" and by_src["rtk"][0][5] == "reference"
    assert by_src["usbl"][0][4] == 2.5 and by_src["rtk"][0][4] is None
    assert by_src["usbl"][-1][0] >= 95.0  # the latest fixes are there
    kinds = [(m["kind"], m["text"]) for m in snap["messages"]]
    assert ("sent", "companion: usbl waiting -> ok") in kinds
    assert ("received", "EKF3 IMU0 is using GPS") in kinds
    assert [m["severity"] for m in snap["messages"] if m["kind"] == "received"] == [4]


def test_snapshot_json_has_no_nan() -> None:
    body = json.loads(encode_snapshot({"a": math.nan, "b": [1.0, math.inf], "c": {"d": 2}}))
    assert body == {"a": None, "b": [1.0, None], "c": {"d": 2}}


# ---------------------------------------------------------------------------------------------
# The server, over 127.0.0.1


class _FakeBridge:
    """Enough of a Bridge for the page's own reads (no frontend pipelines, no adapter)."""

    last_solution = None

    def __init__(self) -> None:
        self.adapter: Any = None
        self.frontend = types.SimpleNamespace(pipelines={}, origin=None)


class _Loop:
    """A page driven like the service loop drives it, with a status that changes each time."""

    def __init__(self, cfg: StatusPageConfig, clock: Any = time.monotonic) -> None:
        self.n = 0
        self.page = StatusPage(cfg, clock=clock)
        self.page.start(_FakeBridge(), self.status)

    def status(self) -> dict[str, Any]:
        self.n += 1
        return {
            "sources": {"usbl": {"state": "ok", "decoded": self.n, "rejected": 0}},
            "engine": {"state": "ok", "sigma_m": 1.5, "north_m": 1.0, "east_m": 2.0},
            "pad": "x" * 2000,
        }

    def publish(self) -> None:
        self.page._next_publish = -math.inf
        self.page.tick()


@pytest.fixture
def loop() -> Any:
    lp = _Loop(StatusPageConfig(port=0, interval_s=0.05, max_clients=2))
    try:
        yield lp
    finally:
        lp.page.close()


def _get(url: str) -> tuple[int, dict[str, str], bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


class _Stream:
    """A raw ``/events`` client that keeps what it read."""

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("http://").rstrip("/").split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=5)
        self.sock.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n\r\n")
        self.buf = b""

    def events(self, n: int, timeout_s: float = 5.0) -> tuple[bytes, list[Any]]:
        """Read until ``n`` status events arrived in all; (headers, every event's data)."""
        t_end = time.monotonic() + timeout_s
        while True:
            head, _, body = self.buf.partition(b"\r\n\r\n")
            got = [
                json.loads(part.split(b"data: ", 1)[1])
                for part in body.split(b"\n\n")[:-1]
                if b"event: status" in part
            ]
            if len(got) >= n:
                return head, got
            if time.monotonic() > t_end:
                raise AssertionError(f"fewer than {n} events: {self.buf[-300:]!r}")
            self.buf += self.sock.recv(65536)

    def close(self) -> None:
        self.sock.close()


def test_page_and_bundled_assets_need_no_internet(loop: Any) -> None:
    url = loop.page.url
    assert url.startswith("http://127.0.0.1:") and not url.endswith(":0/")
    code, headers, html = _get(url)
    assert code == 200 and headers["Content-Type"].startswith("text/html")
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    for asset in ("/static/statuspage.js", "/static/statuspage.css"):
        assert asset.encode() in html
        code, _, body = _get(url.rstrip("/") + asset)
        assert code == 200 and body == (STATIC / asset.rsplit("/", 1)[1]).read_bytes()
    for f in STATIC.iterdir():  # nothing fetched from elsewhere: no CDN, no web font
        text = f.read_text()
        for bad in ("https://", 'src="http', 'href="http', "url(http", "@import", "cdn"):
            assert bad not in text, (f.name, bad)
    assert _get(url + "nope")[0] == 404


def test_status_json_is_the_latest_snapshot(loop: Any) -> None:
    loop.publish()
    code, headers, body = _get(loop.page.url + "status")
    assert code == 200 and headers["Content-Type"] == "application/json"
    snap = json.loads(body)
    assert snap["sources"]["usbl"]["decoded"] == loop.n
    assert snap["track"] == [] and snap["fixes"] == [] and snap["messages"] == []
    assert snap["status_page"]["listening"] is True and snap["status_page"]["errors"] == {}


def test_event_stream_sends_the_latest_snapshot(loop: Any) -> None:
    s = _Stream(loop.page.url)
    try:
        head, first = s.events(1)
        assert b"200" in head.split(b"\r\n")[0] and b"text/event-stream" in head
        before = first[0]["sources"]["usbl"]["decoded"]
        loop.publish()
        assert s.events(2)[1][-1]["sources"]["usbl"]["decoded"] == before + 1
        loop.publish()
        loop.publish()
        t_end = time.monotonic() + 5
        while s.events(3)[1][-1]["sources"]["usbl"]["decoded"] != before + 3:
            assert time.monotonic() < t_end
            s.events(len(s.events(3)[1]) + 1)
        seen = [g["sources"]["usbl"]["decoded"] for g in s.events(3)[1]]
        assert seen == sorted(set(seen))  # each snapshot once, in order
        assert loop.page.status()["streams"] == 1
    finally:
        s.close()


def test_a_client_that_goes_away_is_counted_and_the_rest_goes_on(loop: Any) -> None:
    s = _Stream(loop.page.url)
    s.events(1)
    s.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    s.close()  # a reset, as a browser tab killed
    t_end = time.monotonic() + 5
    while loop.page.status()["streams"] and time.monotonic() < t_end:
        loop.publish()
        time.sleep(0.02)
    st = loop.page.status()
    assert st["streams"] == 0 and st["errors"].get("client_gone", 0) >= 1
    assert _get(loop.page.url + "status")[0] == 200  # still serving
    s2 = _Stream(loop.page.url)
    try:
        assert s2.events(1)[1]
    finally:
        s2.close()


def test_a_client_that_stops_reading_never_holds_up_the_loop(
    loop: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(statuspage._Handler, "timeout", 0.5)
    host, port = loop.page.url.removeprefix("http://").rstrip("/").split(":")
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((host, int(port)))
    s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")  # and never read
    try:
        worst = 0.0
        t_end = time.monotonic() + 10
        while not loop.page.status()["errors"].get("client_timeout") and time.monotonic() < t_end:
            t0 = time.perf_counter()
            loop.publish()
            worst = max(worst, time.perf_counter() - t0)
            time.sleep(0.005)
        st = loop.page.status()
        assert st["errors"].get("client_timeout") == 1, st
        assert worst < 0.05  # the loop never waited for the stuck client
        assert st["streams"] == 0 and _get(loop.page.url + "status")[0] == 200
    finally:
        s.close()


def test_too_many_streams_get_503(loop: Any) -> None:
    a, b = _Stream(loop.page.url), _Stream(loop.page.url)
    try:
        a.events(1)
        b.events(1)
        code, _, body = _get(loop.page.url + "events")
        assert code == 503 and b"too many" in body
        assert loop.page.status()["errors"]["refused_busy"] == 1
    finally:
        a.close()
        b.close()


def test_port_in_use_is_counted_retried_and_navigation_goes_on(
    caplog: pytest.LogCaptureFixture,
) -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    now = [100.0]
    with caplog.at_level(logging.WARNING, logger="companion.service.statuspage"):
        lp = _Loop(StatusPageConfig(port=port), clock=lambda: now[0])
    try:
        st = lp.page.status()
        assert st["listening"] is False and st["url"] is None and st["errors"] == {"listen": 1}
        assert f"cannot listen on 127.0.0.1:{port}" in caplog.text
        assert "navigation goes on" in caplog.text
        lp.page.tick()  # before the retry time: no new try
        assert lp.page.status()["errors"] == {"listen": 1}
        now[0] += RETRY_S
        lp.page.tick()  # still taken: counted again (quietly)
        assert lp.page.status()["errors"] == {"listen": 2}
        taken.close()
        now[0] += RETRY_S
        lp.page.tick()
        assert lp.page.status()["listening"] is True
        assert _get(f"http://127.0.0.1:{port}/status")[0] == 200
    finally:
        taken.close()
        lp.page.close()


# ---------------------------------------------------------------------------------------------
# The service serves it


_USBL = (
    b"$PSONLLD,170004.53,ALVIN 914,A,28.8114807,-87.80925696,1951.156,13.96,"
    b"13.96,0.00,2.62,,,,*6F\r\n"
)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _service_cfg(tmp_path: Path, usbl_port: int, page_port: int) -> Path:
    p = tmp_path / "bridge.toml"
    p.write_text(f"""
version = 1
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
[service]
status_file = "{tmp_path / "status.json"}"
status_interval_s = 0.1
[logging]
dir = "{tmp_path / "logs"}"
[status_page]
port = {page_port}
interval_s = 0.1
""")
    return p


def _wait_status(path: Path, ok: Any, timeout_s: float = 10.0) -> dict[str, Any]:
    t_end = time.monotonic() + timeout_s
    st: dict[str, Any] = {}
    while time.monotonic() < t_end:
        with contextlib.suppress(OSError, json.JSONDecodeError):
            st = json.loads(path.read_text())
            if ok(st):
                return st
        time.sleep(0.05)
    raise AssertionError(f"status never matched: {st}")


@pytest.mark.parametrize("port_taken", [False, True])
def test_run_serves_the_page_or_navigates_without_it(tmp_path: Path, port_taken: bool) -> None:
    from companion.service.run import run_service

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    page_port = taken.getsockname()[1] if port_taken else 0
    if not port_taken:
        taken.close()
    usbl_port = _free_udp_port()
    cfg = load_config(_service_cfg(tmp_path, usbl_port, page_port), env={})
    stop = threading.Event()
    box: dict[str, Any] = {}
    runner = threading.Thread(
        target=lambda: box.setdefault("rc", run_service(cfg, stop=stop)), daemon=True
    )
    runner.start()
    status_file = tmp_path / "status.json"
    try:
        st = _wait_status(status_file, lambda s: "status_page" in s)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(_USBL, ("127.0.0.1", usbl_port))
        st = _wait_status(status_file, lambda s: s["sources"]["usbl"]["decoded"] == 1)
        page = st["status_page"]
        if port_taken:  # navigation goes on without the page
            assert page["listening"] is False and page["errors"] == {"listen": 1}
        else:
            assert page["listening"] is True and page["url"].startswith("http://127.0.0.1:")
            t_end = time.monotonic() + 5
            while time.monotonic() < t_end:
                snap = json.loads(_get(page["url"] + "status")[2])
                if snap["sources"]["usbl"]["decoded"] == 1 and snap["fixes"]:
                    break
                time.sleep(0.05)
            assert snap["sources"]["usbl"]["state"] in ("ok", "stale")
            assert snap["sources"]["usbl"]["clock"]["samples"] == 1
            assert snap["fixes"][0][1] == "usbl" and snap["origin"]["latitude_deg"] == 28.8114807
            assert snap["engine"]["state"] in ("ok", "waiting_for_fix")
            assert "logging" in snap and "usbl" in snap["transports"]
    finally:
        stop.set()
        runner.join(10)
        taken.close()
    assert box["rc"] == 0
    if not port_taken:  # the socket is closed with the service
        with pytest.raises(OSError):
            urllib.request.urlopen(page["url"] + "status", timeout=1)


# ---------------------------------------------------------------------------------------------
# Acceptance: companion play + companion run, seen by headless Chromium


CHROMIUM = next(
    (p for p in (shutil.which("chromium"), shutil.which("chromium-browser")) if p), None
)


class DevTools:
    """Headless Chromium driven over ``--remote-debugging-pipe`` (the DevTools protocol:
    JSON messages ending in NUL on fds 3 and 4), so a page that keeps its event stream open
    can be watched until it shows what it should, then screenshotted."""

    def __init__(self, exe: str, profile: Path, width: int, height: int) -> None:
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def fds() -> None:  # in the child: its command pipe on 3, its answers on 4
            os.dup2(to_chrome_r, 3)
            os.dup2(from_chrome_w, 4)

        self.proc = subprocess.Popen(
            [
                exe,
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--remote-debugging-pipe",
                f"--user-data-dir={profile}",
                f"--window-size={width},{height}",
                "--no-first-run",
                "--hide-scrollbars",
                "about:blank",
            ],
            pass_fds=(3, 4),
            preexec_fn=fds,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0
        self._session: str | None = None
        targets = self.call("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self._session = self.call(
            "Target.attachToTarget", {"targetId": page["targetId"], "flatten": True}
        )["sessionId"]
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
        )

    def call(
        self, method: str, params: dict[str, Any] | None = None, timeout_s: float = 20.0
    ) -> Any:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if self._session is not None and not method.startswith(("Target.", "Browser.")):
            msg["sessionId"] = self._session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        t_end = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                answer = json.loads(raw)
                if answer.get("id") == self._id:
                    if "error" in answer:
                        raise RuntimeError(f"{method}: {answer['error']}")
                    return answer["result"]
            left = t_end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"chromium: no answer to {method} in {timeout_s} s")
            if select.select([self._r], [], [], left)[0]:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self._buf += chunk

    def evaluate(self, expression: str) -> Any:
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float) -> Any:
        t_end = time.monotonic() + timeout_s
        value = None
        while time.monotonic() < t_end:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.2)
        raise AssertionError(f"the page never showed {expression!r} (last: {value!r})")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.call("Browser.close", timeout_s=5)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"


#: The PNG's track colour (``--track`` in statuspage.css).
TRACK_RGB = (0xFF, 0xD4, 0x3B)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (Debian: apt-get install chromium)")
def test_status_page_in_chromium_during_play_and_run(tmp_path: Path) -> None:
    import matplotlib.image

    from companion.mavlink.bench_autopilot import BenchAutopilot
    from companion.session.format import SessionReader
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    assert CHROMIUM is not None
    session = tmp_path / "dive"
    write_session(simulate(SimConfig(scenario="s1", duration_s=60.0, seed=11)), session)
    reader = SessionReader(session)
    assert set(reader.sources) == {"ins", "dvl", "usbl", "sonar", "rtk"}
    origin = reader.origin
    assert origin is not None
    links = {n: tmp_path / f"{n}-pty" for n in ("ins", "dvl", "rtk")}
    udp = {n: _free_udp_port() for n in ("usbl", "sonar")}
    sonar_extra = dict(reader.sources["sonar"].extra)
    ap = BenchAutopilot()
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(f"""
version = 1
[origin]
latitude_deg = {origin["latitude_deg"]}
longitude_deg = {origin["longitude_deg"]}
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{links["ins"]}", baudrate = 115200 }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "slcan", channel = "{links["dvl"]}", sleep_after_open = 0 }}
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {udp["usbl"]} }}
[sources.sonar]
codec = "ping360"
transport = {{ type = "udp", host = "127.0.0.1", port = {udp["sonar"]} }}
extra = {_toml(sonar_extra)}
[sources.rtk]
codec = "gga"
transport = {{ type = "serial", port = "{links["rtk"]}", baudrate = 115200 }}
extra = {{ reference_only = true }}
[mavlink]
connection = "udpout:127.0.0.1:{ap.port}"
outputs = ["vision_position_estimate"]
[service]
status_file = "{tmp_path / "status.json"}"
status_interval_s = 0.2
[logging]
dir = "{tmp_path / "logs"}"
[status_page]
port = 0
interval_s = 0.25
""")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "companion"]
    play = subprocess.Popen(
        [
            *cmd,
            "play",
            str(session),
            "--map",
            f"ins=pty:{links['ins']}",
            "--map",
            f"dvl=slcan-pty:{links['dvl']}",
            "--map",
            f"rtk=pty:{links['rtk']}",
            "--map",
            f"usbl=udp:127.0.0.1:{udp['usbl']}",
            "--map",
            f"sonar=udp:127.0.0.1:{udp['sonar']}",
            "--wait-ready",
            "3",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    run: subprocess.Popen[str] | None = None
    pumping = threading.Event()

    def autopilot() -> None:
        while not pumping.is_set():
            ap.pump(time.monotonic())
            time.sleep(0.01)

    pump = threading.Thread(target=autopilot, daemon=True)
    pump.start()
    browser: DevTools | None = None
    try:
        t_end = time.monotonic() + 20
        while not all(p.exists() for p in links.values()) and time.monotonic() < t_end:
            time.sleep(0.05)
        assert all(p.exists() for p in links.values()), play.stderr.read() if play.stderr else ""
        run = subprocess.Popen(
            [*cmd, "run", "--config", str(cfg)],
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        # The page's address (port 0: a free one) is in the status file.
        st = _wait_status(
            tmp_path / "status.json",
            lambda s: (
                bool(s.get("status_page", {}).get("url"))
                and s["engine"]["steps"] > 100
                and all(v["decoded"] > 0 for v in s["sources"].values())
            ),
            timeout_s=60,
        )
        url = st["status_page"]["url"]
        assert url.startswith("http://127.0.0.1:")
        # Every source decoding, the engine stepping and sending: still no heavy package.
        loaded = heavy_libraries(run.pid)
        assert not loaded, f"companion run loaded {sorted(loaded)}"
        names = sorted(st["sources"])
        browser = DevTools(CHROMIUM, tmp_path / "chromium", 1200, 900)
        browser.call("Page.navigate", {"url": url})
        # Live: the page (its event stream) shows a growing track, fixes, every source.
        ready = (
            "document.getElementById('conn').dataset.state === 'live'"
            " && +document.getElementById('track').dataset.n >= 20"
            " && document.querySelectorAll('#fixes circle[data-kind=usbl]').length >= 3"
            " && document.querySelectorAll('#messages tr.msg.sent').length >= 3"
            f" && document.querySelectorAll('tr.source').length === {len(names)}"
            " && document.body.dataset.updated"
        )
        first = browser.wait_for(f"({ready}) && document.body.dataset.updated", 30)
        n_first = browser.evaluate("+document.getElementById('track').dataset.n")
        browser.wait_for(
            f"document.body.dataset.updated !== {json.dumps(first)}"
            f" && +document.getElementById('track').dataset.n > {n_first}",
            15,
        )
        png = base64.b64decode(browser.call("Page.captureScreenshot", {"format": "png"})["data"])
        dom = browser.evaluate("document.documentElement.outerHTML")
        rows = browser.evaluate(
            "[...document.querySelectorAll('tr.source')].map(r => [r.dataset.source,"
            " r.querySelector('.state').textContent, +r.querySelector('.rate').textContent])"
        )
        points = browser.evaluate("document.getElementById('track').getAttribute('points')")
        # In the screenshot (900 px high): the plot and every source's row.
        bottoms = browser.evaluate(
            "[...document.querySelectorAll('tr.source'), document.getElementById('plot')]"
            ".map(e => e.getBoundingClientRect().bottom)"
        )
        mav = browser.evaluate("document.getElementById('mavlink').textContent")
        sigma = browser.evaluate("document.getElementById('engine').textContent")
    finally:
        if browser is not None:
            browser.close()
        if run is not None:
            run.send_signal(signal.SIGTERM)
        play.send_signal(signal.SIGTERM)
        run_rc = run.wait(20) if run is not None else None
        play.wait(20)
        pumping.set()
        pump.join(5)
        ap.close()
    (tmp_path / "status-page.png").write_bytes(png)
    (tmp_path / "status-page.html").write_text(dom)

    # The DOM: every configured source has its health row, the track its points.
    assert sorted(r[0] for r in rows) == names
    for name, state, _rate in rows:
        assert state in ("ok", "stale", "degraded", "rejecting", "waiting"), (name, state)
        assert f'data-source="{name}"' in dom
    assert max(bottoms) <= 900, bottoms
    by_name = {r[0]: r for r in rows}
    assert by_name["ins"][1] == "ok" and by_name["ins"][2] > 5  # the INS at ~20 Hz
    pairs = [tuple(map(float, p.split(","))) for p in points.split()]
    assert len(pairs) >= 20 and len(set(pairs)) > 10  # a track that moves
    assert all(0 <= x <= 640 and 0 <= y <= 640 for x, y in pairs)
    assert 'data-kind="sonar"' in dom and 'data-kind="reference"' in dom
    assert re.search(r"companion: \w+ \w+ -&gt; \w+", dom)  # STATUSTEXTs the bridge sent
    assert "up" in mav and "σ" in sigma and " m" in sigma

    # The screenshot: a real rendering, with the track's colour drawn on it.
    img = matplotlib.image.imread(str(tmp_path / "status-page.png"))
    assert img.shape[:2] == (900, 1200)
    rgb = (img[..., :3] * 255).round().astype(int)
    background = rgb[5, 600]  # the header bar's colour
    differs = (abs(rgb - background).sum(axis=2) > 30).mean()
    assert differs > 0.2, differs  # panels, text, plot: not a blank page
    near_track = (abs(rgb - TRACK_RGB).sum(axis=2) < 40).sum()
    assert near_track > 200, near_track  # the yellow track is drawn
    assert len({tuple(p) for p in rgb[::7, ::7].reshape(-1, 3)}) > 50

    assert run_rc == 0, run.stderr.read() if run is not None and run.stderr else ""
    assert run is not None and run.stderr is not None
    err = run.stderr.read()
    assert "Traceback" not in err, err
