"""The live status page of ``companion run`` (``companion/service/statuspage.py``).

Fast lane: the ``[status_page]`` settings, the bounded track, the server over 127.0.0.1 (the
page and its bundled assets, ``/status`` JSON, the ``/events`` stream, a client that goes away,
one that stops reading, too many clients, a port in use), hostile clients (slow loris, one
address taking every connection, a foreign Host: issue 18), the service serving it, and
issue 19's page: the headline rule (green only when positions are sent and accepted), stale /
fresh hysteresis (of a source and of the MAVLink solution), the snapshot's depth, lat/lon, DVL
and last fix.

Slow lane (the acceptance test of issue 13, part 3): ``companion play`` streams a simulated dive
onto ptys, SLCAN and UDP, ``companion run`` reads it with the page on, and headless Chromium
(driven over its DevTools pipe, so the page's own event stream keeps updating it) takes a
screenshot and the DOM: the track and every source's health row must be there, and drawn; the
headline green once the (bench) vehicle's EKF_STATUS_REPORT says it uses the position. And the
layout at 412 px (a phone) and 800 x 1280 (a tablet): no horizontal overflow (issue 19).
"""

from __future__ import annotations

import base64
import contextlib
import http.client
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

from companion.config import StatusPageConfig, load_config
from companion.service import statuspage
from companion.service.status_model import (
    EngineStatus,
    LinkStatus,
    LoggingStatus,
    PageMessage,
    RecentCounts,
    ServiceStatus,
    SourceStatus,
    TransportStatus,
)
from companion.service.statuspage import RETRY_S, StatusPage, TrackHistory, encode_snapshot
from companion.session.benchconfig import toml_value
from drivers.errors import ConfigError

from process_check import heavy_libraries
from support import ROOT

STATIC = ROOT / "companion" / "service" / "static"


# ---------------------------------------------------------------------------------------------
# Typed statuses for the page (what the service's collector gives it)


def _source_status(state: str = "ok", **kw: Any) -> SourceStatus:
    base: dict[str, Any] = {
        "state": state,
        "age_s": None,
        "decoded": 0,
        "rejected": 0,
        "recent_reject_share": 0.0,
        "rejected_by_reason": {},
    }
    return SourceStatus(**{**base, **kw})


def _engine_status(state: str = "ok", **kw: Any) -> EngineStatus:
    base: dict[str, Any] = {
        "state": state,
        "estimator": "fusion",
        "model": "dnn",
        "ins_rate_hz": None,
        "rate_error": None,
        "dvl_hold_s": 0.0,
        "choice": None,
        "alpha": 0.5,
        "beta": 0.5,
        "steps": 0,
        "lost_steps": 0,
        "fixes": {},
        "north_m": None,
        "east_m": None,
        "sigma_m": None,
        "overrides": (),
        "output": None,
    }
    return EngineStatus(**{**base, **kw})


def _link_status(**kw: Any) -> LinkStatus:
    base: dict[str, Any] = {
        "connection": "udpout:127.0.0.1:14550",
        "link_up": True,
        "origin": "established",
        "origin_source": "vehicle",
        "position_accepted": "yes",
        "ekf_flags": None,
        "sent": {},
        "received": {},
        "skipped": {},
        "latency_s": None,
        "latency_ms": {},
        "recommended_params": {},
        "reset_counter": 0,
        "last_statustext": None,
        "autopilot_address": None,
        "impostors": {},
        "origin_rejected": 0,
        "signature_rejected": 0,
    }
    return LinkStatus(**{**base, **kw})


def _service_status(
    sources: dict[str, SourceStatus] | None = None,
    engine: EngineStatus | None = None,
    **kw: Any,
) -> ServiceStatus:
    return ServiceStatus(
        sources=sources or {}, engine=engine or _engine_status(), solutions=0, **kw
    )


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


def test_hostile_client_settings_from_file_and_environment(tmp_path: Path) -> None:
    path = _cfg_file(tmp_path, 'header_timeout_s = 2.5\nallowed_hosts = ["rov.example.org"]')
    cfg = load_config(path, env={"COMPANION_STATUS_PAGE_MAX_PER_ADDRESS": "4"}).status_page
    assert (cfg.header_timeout_s, cfg.max_per_address) == (2.5, 4)
    assert cfg.allowed_hosts == ("rov.example.org",)
    env = {"COMPANION_STATUS_PAGE_ALLOWED_HOSTS": "boat.example.org, *"}
    assert load_config(path, env=env).status_page.allowed_hosts == ("boat.example.org", "*")
    assert StatusPageConfig().header_timeout_s == 5.0  # the defaults
    assert StatusPageConfig().max_per_address == 16 and StatusPageConfig().allowed_hosts == ()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("prot = 8080", "status_page.prot: unknown key; known here: allowed_hosts, bind"),
        ("port = 70000", "status_page.port"),
        ("port = -1", "status_page.port"),
        ('port = "8080"', "status_page.port"),
        ('bind = "localhots"', "status_page.bind: must be an IP address"),
        ("enabled = 1", "status_page.enabled"),
        ("interval_s = 0", "status_page.interval_s"),
        ("header_timeout_s = 0", "status_page.header_timeout_s: must be >= 0.05"),
        ("max_per_address = 0", "status_page.max_per_address: must be >= 1"),
        ('allowed_hosts = "boat"', "status_page.allowed_hosts: must be a list"),
        ('allowed_hosts = ["boat:8090"]', "status_page.allowed_hosts[0]: must be a host name"),
        ('allowed_hosts = ["a b"]', "status_page.allowed_hosts[0]: must be a host name"),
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
    now = [50.0]
    page = StatusPage(StatusPageConfig(port=0, fix_points=10), clock=lambda: now[0])
    page.start(lambda: _service_status(mavlink=_link_status(), received_texts=tuple(texts)))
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


class _Loop:
    """A page driven like the service loop drives it, with a status that changes each time."""

    def __init__(self, cfg: StatusPageConfig, clock: Any = time.monotonic) -> None:
        self.n = 0
        self.page = StatusPage(cfg, clock=clock)
        self.page.start(self.status)

    def status(self) -> ServiceStatus:
        self.n += 1
        return _service_status(
            {"usbl": _source_status(decoded=self.n)},
            # a long override: snapshots of a few kB, as a real one
            _engine_status(sigma_m=1.5, north_m=1.0, east_m=2.0, overrides=("x" * 2000,)),
        )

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
        self.sock.sendall(
            b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n"
        )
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
    for asset in ("static/statuspage.js", "static/statuspage.css"):
        assert f'"{asset}"'.encode() in html  # relative: the page may sit behind a prefix
        code, _, body = _get(url + asset)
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
    s.sendall(b"GET /events HTTP/1.1\r\nHost: localhost\r\n\r\n")  # and never read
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
# Hostile clients (issue 18): slow loris, one address's connections, a foreign Host


def test_guard_caps_one_address_and_evicts_only_slow_requests() -> None:
    g = statuspage.ConnectionGuard(max_total=4, max_per_address=2, evict_after_s=0.25)
    a1, ev, why = g.admit("10.0.0.1", 0.0)
    a2, _, _ = g.admit("10.0.0.1", 0.1)
    assert a1 and a2 and ev == [] and why is None and g.per_address("10.0.0.1") == 2
    # Full, and neither has been slow long enough: the new one is refused.
    assert g.admit("10.0.0.1", 0.2) == (None, [], "refused_address")
    # a1 has sent its request (an event stream now): never evicted; a2 still reading at
    # 0.4 s: it gives its place.
    assert g.request_read(a1)
    a3, ev, why = g.admit("10.0.0.1", 0.4)
    assert a3 and ev == [a2] and why is None and a2 not in g
    assert not g.request_read(a2)  # the evicted one learns it must end
    assert g.request_read(a3)
    assert g.admit("10.0.0.1", 9.0) == (None, [], "refused_address")  # both serving
    # Another address is not held up by this one; the total cap evicts any slow request.
    b1, _, _ = g.admit("10.0.0.2", 9.0)
    c1, _, _ = g.admit("10.0.0.3", 9.0)
    assert b1 and c1 and len(g) == 4
    d1, ev, _ = g.admit("10.0.0.4", 9.5)
    assert d1 and ev == [b1] and len(g) == 4
    g.release(c1)
    g.release(c1)  # idempotent
    assert len(g) == 3 and g.per_address("10.0.0.3") == 0


@pytest.mark.parametrize(
    ("host", "ok"),
    [
        (None, True),  # HTTP/1.0 without Host: not a browser
        ("127.0.0.1:8090", True),
        ("192.168.2.2:8090", True),  # any IP address: what the browser was pointed at
        ("[::1]:8090", True),
        ("[fe80::1]", True),
        ("localhost:8090", True),
        ("LocalHost.", True),
        ("app.localhost", True),
        ("boat", True),  # this machine's name (as given below)
        ("boat.local:8090", True),  # and its mDNS name
        ("vehicle.example.org", True),  # configured
        ("evil.example.com", False),
        ("evil.example.com:8090", False),
        ("localhost.evil.com", False),
        ("127.0.0.1.evil.com", False),
        ("boat:http", False),
        ("[::1", False),
        ("[::1]x", False),
        ("[127.0.0.1]", False),
        ("", False),
    ],
)
def test_host_allow_list(host: str | None, ok: bool) -> None:
    cfg = StatusPageConfig(allowed_hosts=("Vehicle.Example.org",))
    names = statuspage.allowed_names(cfg, hostname="boat")
    assert statuspage.host_allowed(None if host is None else [host], names) is ok
    assert not statuspage.host_allowed(["localhost", "evil.com"], names)  # two Host headers
    assert statuspage.host_allowed(["evil.com"], statuspage.allowed_names(
        StatusPageConfig(allowed_hosts=("*",)), hostname="boat"))  # fmt: skip


def _raw(url: str, request: bytes, timeout_s: float = 5.0) -> bytes:
    """Send ``request`` as is and read the whole answer (the server closes: HTTP/1.0)."""
    host, port = url.removeprefix("http://").rstrip("/").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as s:
        s.sendall(request)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
        return out


def test_a_foreign_host_gets_421_on_every_endpoint(loop: Any) -> None:
    url = loop.page.url
    port = url.rstrip("/").rsplit(":", 1)[1]
    for path in ("/", "/status", "/events", "/static/statuspage.js", "/nope"):
        answer = _raw(url, f"GET {path} HTTP/1.1\r\nHost: evil.example.com:{port}\r\n\r\n".encode())
        assert answer.startswith(b"HTTP/1.0 421 "), answer[:80]
        assert b'"sources"' not in answer and b"event: status" not in answer
    head = _raw(url, b"HEAD /status HTTP/1.1\r\nHost: rebind.attacker.test\r\n\r\n")
    assert head.startswith(b"HTTP/1.0 421 ")
    st = loop.page.status()
    assert st["errors"]["foreign_host"] == 6 and st["streams"] == 0
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", socket.gethostname()):
        answer = _raw(url, f"GET /status HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        assert answer.startswith(b"HTTP/1.0 200 ") and b'"sources"' in answer, host
    assert _raw(url, b"GET /status HTTP/1.0\r\n\r\n").startswith(b"HTTP/1.0 200 ")


def test_a_configured_name_is_served() -> None:
    lp = _Loop(StatusPageConfig(port=0, allowed_hosts=("rov.example.org",)))
    try:
        ok = _raw(lp.page.url, b"GET /status HTTP/1.1\r\nHost: rov.example.org:8090\r\n\r\n")
        assert ok.startswith(b"HTTP/1.0 200 ")
        bad = _raw(lp.page.url, b"GET /status HTTP/1.1\r\nHost: rov.example.com\r\n\r\n")
        assert bad.startswith(b"HTTP/1.0 421 ")
    finally:
        lp.page.close()


def test_oversize_traversal_and_other_methods_still_refused(loop: Any) -> None:
    url = loop.page.url
    assert _raw(url, b"GET /" + b"a" * 70_000 + b" HTTP/1.1\r\n\r\n").startswith(b"HTTP/1.0 414")
    for path in ("/../../etc/passwd", "/static/../statuspage.py", "/static/%2e%2e/x"):
        assert _raw(url, f"GET {path} HTTP/1.1\r\n\r\n".encode()).startswith(b"HTTP/1.0 404")
    for method in ("POST", "PUT", "DELETE", "OPTIONS"):
        answer = _raw(url, f"{method} /status HTTP/1.1\r\nContent-Length: 0\r\n\r\n".encode())
        assert answer.startswith(b"HTTP/1.0 501"), method
    many = b"".join(b"X-%d: y\r\n" % i for i in range(200))
    assert _raw(url, b"GET /status HTTP/1.1\r\n" + many + b"\r\n").startswith(b"HTTP/1.0 431")


class _Loris:
    """``n`` slow-loris clients: each opens a connection and sends its request one byte every
    ``every_s`` seconds, and opens a new one when the page drops it (an attacker's loop)."""

    def __init__(self, url: str, n: int, every_s: float) -> None:
        host, port = url.removeprefix("http://").rstrip("/").split(":")
        self.address = (host, int(port))
        self.every_s = every_s
        self.request = b"GET /status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: " + b"a" * 4096
        self.stop = threading.Event()
        self.dropped = 0
        self.socks: list[socket.socket | None] = [None] * n
        self.sent = [0] * n
        for i in range(n):
            self._open(i)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _open(self, i: int) -> None:
        s = socket.create_connection(self.address, timeout=5)
        s.setblocking(False)
        s.send(self.request[:1])
        self.socks[i], self.sent[i] = s, 1

    def _run(self) -> None:
        while not self.stop.wait(self.every_s):
            for i, s in enumerate(self.socks):
                try:
                    assert s is not None
                    if s.recv(1) == b"":
                        raise ConnectionResetError
                except BlockingIOError:  # still open: one more byte
                    with contextlib.suppress(OSError):
                        s.send(self.request[self.sent[i] : self.sent[i] + 1])
                        self.sent[i] += 1
                    continue
                except OSError:
                    pass
                self.dropped += 1
                if s is not None:
                    s.close()
                with contextlib.suppress(OSError):
                    self._open(i)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for s in self.socks:
            if s is not None:
                s.close()


def test_real_requests_are_answered_under_32_slow_connections() -> None:
    """Issue 18 point 8: 32 connections sending one byte every 3 s took every connection
    slot (0 of 30 requests answered). Slow requests now give their place to new ones."""
    lp = _Loop(StatusPageConfig(port=0))  # the defaults: 32 connections, 16 per address
    loris = _Loris(lp.page.url, 32, every_s=3.0)
    try:
        time.sleep(0.2)  # each has sent its first byte
        answered, t_worst = 0, 0.0
        for _ in range(30):
            t0 = time.perf_counter()
            code, _, body = _get(lp.page.url + "status")
            t_worst = max(t_worst, time.perf_counter() - t0)
            answered += code == 200 and b'"sources"' in body
        assert answered == 30, lp.page.status()["errors"]
        errors = lp.page.status()["errors"]
        assert errors.get("refused_address", 0) + errors.get("evicted_slow", 0) > 0, errors
        print(f"30 of 30 answered under 32 slow connections, worst {1e3 * t_worst:.1f} ms")
    finally:
        loris.close()
        t0 = time.monotonic()
        lp.page.close()
        assert time.monotonic() - t0 < 2.0  # slow connections do not hold up the close


@pytest.mark.slow
def test_slow_loris_that_keeps_coming_back_for_several_deadlines() -> None:
    """The attack as it runs for real: 32 clients sending one byte every 3 s, each opening a
    new connection when dropped, for three header deadlines; real requests spread over it."""
    lp = _Loop(StatusPageConfig(port=0, header_timeout_s=2.0))
    loris = _Loris(lp.page.url, 32, every_s=3.0)
    try:
        answered = 0
        for _ in range(30):  # one every 0.25 s for 7.5 s
            time.sleep(0.25)
            code, _, body = _get(lp.page.url + "status")
            answered += code == 200 and b'"sources"' in body
        errors = lp.page.status()["errors"]
        assert answered == 30, errors
        assert errors.get("request_timeout", 0) >= 16, errors  # dropped at their deadline
        assert loris.dropped >= 16  # ... and they came back
    finally:
        loris.close()
        lp.page.close()


def test_a_trickled_request_is_dropped_at_its_deadline() -> None:
    lp = _Loop(StatusPageConfig(port=0, header_timeout_s=0.3))
    host, port = lp.page.url.removeprefix("http://").rstrip("/").split(":")
    s = socket.create_connection((host, int(port)), timeout=5)
    try:
        t0 = time.monotonic()
        closed = False
        for byte in b"GET /status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: " + b"a" * 200:
            try:  # one byte every 50 ms: each read is quick, the request is not
                s.send(bytes([byte]))
            except OSError:
                closed = True
                break
            readable, _, _ = select.select([s], [], [], 0.05)
            if readable:
                closed = True
                break
            if time.monotonic() - t0 > 5.0:
                break
        assert closed, "the trickled request was never dropped"
        assert time.monotonic() - t0 < 3.0
        with contextlib.suppress(OSError):
            assert s.recv(100) == b""  # closed without an answer
        st = lp.page.status()
        assert st["errors"].get("request_timeout") == 1, st
        assert _get(lp.page.url + "status")[0] == 200  # the rest goes on
    finally:
        s.close()
        lp.page.close()


def test_one_address_cannot_take_every_connection() -> None:
    lp = _Loop(StatusPageConfig(port=0, max_clients=4, max_per_address=2))
    streams = [_Stream(lp.page.url), _Stream(lp.page.url)]
    try:
        for st in streams:
            st.events(1)  # two event streams: their requests are in, never evicted
        with pytest.raises((urllib.error.URLError, OSError, http.client.HTTPException)):
            urllib.request.urlopen(lp.page.url + "status", timeout=5).read()
        assert lp.page.status()["errors"]["refused_address"] == 1
        streams.pop().close()
        t_end = time.monotonic() + 5
        while lp.page.status()["connections"] > 1:
            assert time.monotonic() < t_end
            lp.publish()
            time.sleep(0.02)
        assert _get(lp.page.url + "status")[0] == 200
    finally:
        for st in streams:
            st.close()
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
# The headline (issue 19): green only when positions are sent and accepted


def _green() -> dict[str, Any]:
    """A status in which positions go out and the vehicle's EKF uses them."""
    return {
        "sources": {n: {"state": "ok"} for n in ("ins", "dvl", "usbl")},
        "engine": {"state": "ok"},
        "mavlink": {
            "link_up": True,
            "origin": "established",
            "origin_source": "vehicle",
            "position_accepted": "yes",
            "ekf_flags": 0x33F,
            "sent": {"HEARTBEAT": 60, "VISION_POSITION_ESTIMATE": 600},
            "skipped": {"vision_position_estimate:no_vehicle_origin": 40, "submit:not_newer": 3},
            "recent": {
                "s": 5.0,
                "sent": {"VISION_POSITION_ESTIMATE": 50},
                "skipped": {"submit:not_newer": 1},
            },
        },
    }


def _with(**mavlink: Any) -> dict[str, Any]:
    s = _green()
    s["mavlink"].update(mavlink)
    return s


def _engine(state: str) -> dict[str, Any]:
    s = _green()
    s["engine"] = {"state": state, "rate_error": "model trained at 20 Hz"}
    return s


def _source(state: str) -> dict[str, Any]:
    s = _green()
    s["sources"]["dvl"] = {"state": state}
    return s


#: The issue's page: engine ok, MAVLink up, origin failed, 1712 VPE skipped (no_vehicle_origin).
ISSUE_19 = _with(
    origin="failed",
    position_accepted="unknown",
    ekf_flags=None,
    sent={"HEARTBEAT": 120},
    skipped={"vision_position_estimate:no_vehicle_origin": 1712},
    recent={
        "s": 5.0,
        "sent": {"HEARTBEAT": 5},
        "skipped": {"vision_position_estimate:no_vehicle_origin": 50},
    },
)


@pytest.mark.parametrize(
    ("status", "level", "words"),
    [
        (_green(), "ok", ["sent and used"]),
        (ISSUE_19, "bad", ["origin failed", "no_vehicle_origin", "no position sent"]),
        (
            _with(recent=None),
            "warn",
            ["positions skipped so far", "estimate 40 (no_vehicle_origin)"],
        ),
        (_with(recent=None, skipped={}), "ok", ["sent and used"]),  # cumulative: no loss
        (
            _with(
                recent={
                    "s": 5.0,
                    "sent": {"VISION_POSITION_ESTIMATE": 40},
                    "skipped": {"vision_position_estimate:no_depth": 9},
                }
            ),
            "warn",
            ["positions skipped", "no_depth"],
        ),
        (
            _with(
                recent={
                    "s": 5.0,
                    "sent": {"VISION_POSITION_ESTIMATE": 40},
                    "skipped": {"vision_speed_estimate:no_velocity": 9},
                }
            ),
            "warn",
            ["skipped", "no_velocity"],
        ),
        (_with(position_accepted="no", ekf_flags=0x400), "bad", ["not using", "0x0400"]),
        (_with(position_accepted="unknown", ekf_flags=None), "warn", ["EKF_STATUS_REPORT"]),
        (_with(link_up=False, position_accepted="unknown"), "bad", ["link down"]),
        (_with(origin="requesting"), "warn", ["origin requesting"]),
        (_with(origin="failed"), "bad", ["origin failed"]),
        (
            _with(recent={"s": 5.0, "sent": {"HEARTBEAT": 5}, "skipped": {}}),
            "bad",
            ["no position sent in the last 5 s"],
        ),
        (_engine("propagation_lost"), "bad", ["propagation_lost"]),
        (_engine("rate_unsupported"), "bad", ["INS rate", "20 Hz"]),
        (_engine("dvl_stale"), "warn", ["DVL stale"]),
        (_engine("no_recent_fix"), "warn", ["no recent absolute fix"]),
        (_source("stale"), "warn", ["source dvl stale"]),
        (_source("rejecting"), "warn", ["source dvl rejecting"]),
        ({**_green(), "stopped": True}, "bad", ["service stopped"]),
        ({**_green(), "mavlink": None}, "warn", ["MAVLink not configured"]),
        ({"starting": True}, "warn", ["starting"]),
        ({}, "warn", ["starting"]),
    ],
)
def test_headline_is_green_only_when_positions_are_sent_and_accepted(
    status: dict[str, Any], level: str, words: list[str]
) -> None:
    from companion.service.headline import headline

    if status.get("mavlink", {}) and status["mavlink"].get("recent") is None:
        status["mavlink"].pop("recent", None)
    h = headline(status)
    assert h.level.value == level, h
    text = " | ".join((h.reason, *h.reasons))
    for w in words:
        assert w in text, (w, h)
    assert h.as_dict()["level"] == level


def test_headline_reason_is_the_cause_when_nothing_can_be_sent() -> None:
    from companion.service.headline import headline

    s = _engine("waiting_for_fix")
    s["mavlink"].update(sent={"HEARTBEAT": 3}, skipped={}, recent=None)
    del s["mavlink"]["recent"]
    h = headline(s)
    assert h.level.value == "bad"
    assert h.reason == "no position sent so far: engine waiting for a first absolute fix", h


# ---------------------------------------------------------------------------------------------
# Hysteresis on stale / fresh (issue 19: ~12 stale/fresh announcements in 4 s)


def test_stale_hysteresis_goes_stale_at_once_and_fresh_only_after_a_steady_spell() -> None:
    from companion.service.hysteresis import StaleHysteresis

    h = StaleHysteresis(fresh_after_s=1.5)
    assert h.update(False, 0.0) is False  # fresh from the start: nothing to hold
    states = []
    for i in range(40):  # 4 s flipping every 0.1 s: raw stale / fresh 40 times
        states.append(h.update(i % 2 == 0, 0.1 * i))
    assert all(states)  # one stale, no fresh in between
    assert h.suppressed == 19
    t = 4.0
    while not_stale := h.update(False, t):
        t += 0.1
        assert t < 5.6, "never fresh again"
    assert not not_stale and t == pytest.approx(5.5)
    with pytest.raises(ValueError):
        StaleHysteresis(-1.0)


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _ins_bridge(clock: _Clock, adapter: Any = None) -> Any:
    from companion.config import EngineConfig
    from companion.service.bridge import Bridge, load_engine, nav_settings
    from companion.service.nav import NavCore
    from drivers.frontend import Frontend
    from drivers.source import SourceSpec

    frontend = Frontend({"ins": SourceSpec("bytes", "vectornav")})
    cfg = EngineConfig()
    eng = load_engine(cfg)
    nav = NavCore(eng.model, eng.params, eng.options, nav_settings(cfg))
    return Bridge(frontend, nav, clock=clock, codecs={"ins": "vectornav"}, adapter=adapter)


def test_a_source_hovering_at_its_stale_limit_is_announced_once_not_flapping() -> None:
    from drivers.frontend import Received

    from support import vnymr

    clock = _Clock()
    bridge = _ins_bridge(clock)
    changes: list[str] = []

    def run(seconds: float, gaps: list[float]) -> None:
        t_end = clock.t + seconds
        next_frame, i = clock.t, 0
        while clock.t < t_end:
            if clock.t >= next_frame:
                bridge.push(Received("ins", clock.t, vnymr()))
                next_frame = clock.t + gaps[i % len(gaps)]
                i += 1
            changes.extend(c for c in bridge.tick() if c.startswith("companion: ins"))
            clock.t = round(clock.t + 0.05, 3)

    run(2.0, [0.05])  # steady 20 Hz: ok
    assert bridge.source_health()["ins"].state.value == "ok"
    run(4.0, [0.6, 0.1, 0.1])  # gaps just past the 0.5 s limit: stale, fresh, stale, ...
    # ok at the first look is announced once ("start -> ok"), then one stale, not a flap
    assert changes == ["companion: ins start -> ok", "companion: ins ok -> stale"], changes
    run(1.0, [0.05])  # steady again, but not long enough
    assert bridge.source_health()["ins"].state.value == "stale"
    run(1.0, [0.05])  # 1.5 s (3 x the limit) of steady data: ok again, once
    assert changes[1:] == ["companion: ins ok -> stale", "companion: ins stale -> ok"], changes


def test_changes_for_the_worse_are_marked_for_the_log() -> None:
    """`run` logs a change in `bridge.worse` as a warning: `-q` and `journalctl -p warning`
    must show "ins ok -> stale", not only the transports' warnings."""
    from drivers.frontend import Received

    from support import vnymr

    clock = _Clock()
    bridge = _ins_bridge(clock)
    seen: dict[str, bool] = {}
    t0 = clock.t
    t_end, next_frame = t0 + 6.0, t0
    while clock.t < t_end:
        if clock.t < t0 + 2.0 and clock.t >= next_frame:  # 2 s of data, then silence
            bridge.push(Received("ins", clock.t, vnymr()))
            next_frame = clock.t + 0.05
        for c in bridge.tick():
            seen[c] = c in bridge.worse
        clock.t = round(clock.t + 0.05, 3)
    assert seen == {"companion: ins start -> ok": False, "companion: ins ok -> stale": True}


class _EventAdapter:
    """Enough of a MavlinkAdapter for the bridge's tick: queued events, announcements kept."""

    def __init__(self) -> None:
        self.queue: list[Any] = []
        self.announced: list[str] = []

    def poll(self, timeout_s: float) -> list[Any]:
        out, self.queue = self.queue, []
        return out

    def announce(self, severity: int, text: str) -> None:
        self.announced.append(text)

    def set_local_origin(self, origin: Any) -> None:
        pass

    def submit(self, sol: Any) -> None:
        pass


def test_mavlink_stale_fresh_flapping_is_one_stale_then_one_fresh() -> None:
    from companion.mavlink.adapter import EventKind, MavlinkEvent

    clock = _Clock()
    adapter = _EventAdapter()
    bridge = _ins_bridge(clock, adapter)
    changes: list[str] = []
    for i in range(12):  # the issue: ~12 stale/fresh events in 4 s
        kind = EventKind.STALE if i % 2 == 0 else EventKind.FRESH
        adapter.queue.append(MavlinkEvent(kind, clock.t, f"solution age {i}"))
        for _ in range(6):
            changes.extend(bridge.tick())
            clock.t += 0.055
    assert [c for c in changes if "stale" in c or "fresh" in c] == [
        "mavlink: stale: solution age 0"
    ], changes
    for _ in range(50):  # 2.5 s after the last "fresh": announced once, with the flaps
        changes.extend(bridge.tick())
        clock.t += 0.05
    fresh = [c for c in changes if c.startswith("mavlink: fresh")]
    assert len(fresh) == 1 and "solution age 11" in fresh[0], changes
    assert "5 short fresh spells not announced" in fresh[0]
    adapter.queue.append(MavlinkEvent(EventKind.LINK_DOWN, clock.t, "no heartbeat"))
    assert bridge.tick() == ["mavlink: link_down: no heartbeat"]  # the rest unchanged


# ---------------------------------------------------------------------------------------------
# The page's snapshot: headline, vehicle panel, recent MAVLink counts


def test_snapshot_has_headline_and_recent_mavlink_counts() -> None:
    clock = _Clock()
    mav = {
        "link_up": True,
        "origin": "failed",
        "position_accepted": "unknown",
        "sent": {"HEARTBEAT": 1},
        "skipped": {"vision_position_estimate:no_vehicle_origin": 10},
    }
    page = StatusPage(StatusPageConfig(port=0, interval_s=0.5), clock=clock)
    try:
        page.start(lambda: _service_status(mavlink=_link_status(**mav)))
        snap = json.loads(page.encoded()[1])
        assert snap["headline"]["level"] == "bad" and "origin failed" in snap["headline"]["reason"]
        assert "recent" not in snap["mavlink"]  # one snapshot: no window yet
        clock.t += 1.0
        mav["skipped"] = {"vision_position_estimate:no_vehicle_origin": 14}
        page.tick()
        snap = json.loads(page.encoded()[1])
    finally:
        page.close()
    recent = snap["mavlink"]["recent"]
    assert recent == {
        "s": 1.0,
        "sent": {},
        "skipped": {"vision_position_estimate:no_vehicle_origin": 4},
    }
    assert snap["headline"]["level"] == "bad"
    assert any("no position sent in the last 1 s" in r for r in snap["headline"]["reasons"])


def test_collector_gives_the_page_depth_lat_lon_dvl_and_last_fix() -> None:
    """The vehicle panel, from the bridge (the page itself reads nothing of the bridge)."""
    from companion.service.status_collect import bridge_status
    from companion.service.status_model import AutopilotView, View, to_json
    from drivers.frames import DepthFrame, DvlFrame
    from drivers.geodesy import GeoPoint, LocalFrame

    clock = _Clock()
    bridge = _ins_bridge(clock)
    v = to_json(bridge_status(bridge, page_view=True), View.PAGE)["vehicle"]
    assert v == {
        "depth_m": None,
        "latitude_deg": None,
        "longitude_deg": None,
        "dvl": None,
        "last_fix_age_s": None,
        "last_fix_kind": None,
    }
    bridge.nav.push(DepthFrame("depth", 99.0, 12.345))
    bridge.nav.push(DvlFrame("dvl", 99.5, (0.3, 0.4, 0.0), True, True, 7.25, None))
    origin = GeoPoint(43.0, 5.0)
    bridge.frontend.origin, bridge.frontend.local = origin, LocalFrame(origin)
    bridge.last_solution = types.SimpleNamespace(
        t_valid_s=99.9, north_m=111.0, east_m=0.0, heading_rad=math.pi / 2, fix_valid=True
    )
    bridge.last_fix = (100.0, "usbl")
    clock.t += 1.0
    snap = to_json(bridge_status(bridge, page_view=True), View.PAGE)
    v = snap["vehicle"]
    assert v["depth_m"] == pytest.approx(12.35, abs=0.01)
    assert v["latitude_deg"] == pytest.approx(43.001, abs=1e-4) and v["longitude_deg"] == 5.0
    assert v["dvl"]["speed_mps"] == 0.5 and v["dvl"]["bottom_lock"] is True
    assert v["dvl"]["altitude_m"] == 7.25 and v["dvl"]["age_s"] == 1.5 and v["dvl"]["used"]
    assert v["last_fix_age_s"] == 1.0 and v["last_fix_kind"] == "usbl"
    assert "autopilot" not in v  # no MAVLink
    assert snap["now"] == {
        "t_valid_s": 99.9,
        "north_m": 111.0,
        "east_m": 0.0,
        "heading_deg": 90.0,
        "fix_valid": True,
    }
    assert snap["origin"] == {"latitude_deg": 43.0, "longitude_deg": 5.0, "altitude_m": 0.0}
    assert snap["sources"]["ins"]["clock"]["samples"] == 0
    file = to_json(bridge_status(bridge), View.FILE)  # the status file has none of it
    assert not {"vehicle", "now", "origin"} & set(file) and "clock" not in file["sources"]["ins"]
    gp = types.SimpleNamespace(lat_deg=43.0001, lon_deg=5.0002)
    autopilot = types.SimpleNamespace(depth_m=12.2, global_position=gp)
    assert AutopilotView.of(autopilot) == AutopilotView(12.2, 43.0001, 5.0002)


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


def _wide_status() -> ServiceStatus:
    """The issue's page (origin failed, VPE skipped), with long names and texts to lay out."""
    sources = {
        name: _source_status(
            state,
            age_s=0.05,
            decoded=123456,
            rejected=789,
            recent_reject_share=0.012,
            rejected_by_reason={"checksum": 700, "implausible_velocity_over_limit": 89},
        )
        for name, state in (
            ("ins", "ok"),
            ("dvl_a50_port_side", "stale"),
            ("usbl_water_linked", "ok"),
            ("sonar_ping360", "ok"),
            ("rtk_reference_gga", "ok"),
        )
    }
    from companion.service.status_model import EngineChoice

    recent = ISSUE_19["mavlink"]["recent"]
    return _service_status(
        sources,
        _engine_status(
            sigma_m=1.234,
            north_m=10.0,
            east_m=-3.0,
            choice=EngineChoice("fusion-dnn-20hz", True, None, "adaptive", "adaptive"),
            overrides=("engine.alpha = 0.7 (from /etc/companion/companion.toml)",),
        ),
        mavlink=_link_status(
            **{
                **ISSUE_19["mavlink"],
                "recent": RecentCounts(recent["s"], recent["sent"], recent["skipped"]),
            },
            connection="udpout:192.168.2.1:14550",
        ),
        transports={
            "ins": TransportStatus(
                open=True,
                errors={"read": 3},
                bad_input={},
                reopens=2,
                down_s=0.0,
                last_error=None,
                queue=None,
            )
        },
        logging=LoggingStatus(
            dir="/var/lib/companion/logs/2026-12-24T01-00-00Z",
            state="ok",
            reason=None,
            paused=False,
        ),
    )


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (Debian: apt-get install chromium)")
def test_headline_and_layout_on_a_phone_and_a_tablet(tmp_path: Path) -> None:
    """At 412 px (a phone) and 800 x 1280 (a tablet): the headline red with its reasons, and
    nothing wider than the screen (the wide tables scroll in their panels), no text squeezed
    to a character per line."""
    assert CHROMIUM is not None
    status = _wide_status()
    page = StatusPage(StatusPageConfig(port=0, interval_s=0.2))
    browser: DevTools | None = None
    try:
        page.start(lambda: status)
        assert page.url is not None
        page.messages.append(
            PageMessage(
                1.8e9, "event", None, "mavlink: origin_failed: " + "no GPS_GLOBAL_ORIGIN " * 6
            )
        )
        page.tick()
        browser = DevTools(CHROMIUM, tmp_path / "chromium", 412, 915)
        for width, height in ((412, 915), (800, 1280)):
            browser.call(
                "Emulation.setDeviceMetricsOverride",
                {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": True},
            )
            browser.call("Page.navigate", {"url": page.url})
            browser.wait_for(
                "document.getElementById('headline').dataset.level === 'bad'"
                " && document.querySelectorAll('tr.source').length === 5",
                10,
            )
            text = browser.evaluate("document.getElementById('headline').textContent")
            assert "origin failed" in text and "no_vehicle_origin" in text, text
            assert "NOT OK" in text
            sizes = browser.evaluate(
                "[document.documentElement.scrollWidth, document.body.scrollWidth, innerWidth]"
            )
            assert sizes[2] == width and max(sizes[:2]) <= width, (width, sizes)
            # No cell or value squeezed to a column of single characters.
            narrow = browser.evaluate(
                "[...document.querySelectorAll('td, dd, th, .headline span, h1')]"
                ".filter(e => e.textContent.trim().length > 8"
                " && e.getBoundingClientRect().width < 48)"
                ".map(e => [e.tagName, e.textContent.slice(0, 30),"
                " e.getBoundingClientRect().width])"
            )
            assert not narrow, (width, narrow)
            png = browser.call("Page.captureScreenshot", {"format": "png"})["data"]
            (tmp_path / f"page-{width}.png").write_bytes(base64.b64decode(png))
    finally:
        if browser is not None:
            browser.close()
        page.close()


#: The PNG's track colour (``--track`` in statuspage.css).
TRACK_RGB = (0xFF, 0xD4, 0x3B)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (Debian: apt-get install chromium)")
def test_status_page_in_chromium_during_play_and_run(tmp_path: Path) -> None:
    import matplotlib.image

    from companion.session.format import SessionReader
    from companion.sim.autopilot import BenchAutopilot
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
extra = {toml_value(sonar_extra)}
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

    from pymavlink.dialects.v20 import ardupilotmega as mav2

    # The vehicle's EKF says it has a horizontal position: the headline can turn green.
    ekf_ok = mav2.EKF_ATTITUDE | mav2.EKF_VELOCITY_HORIZ | mav2.EKF_POS_HORIZ_ABS
    ekf_ok |= mav2.EKF_POS_HORIZ_REL | mav2.EKF_POS_VERT_ABS

    def autopilot() -> None:
        next_ekf = 0.0
        while not pumping.is_set():
            now = time.monotonic()
            ap.pump(now)
            if now >= next_ekf and ap.addr is not None:
                ap.send(mav2.MAVLink_ekf_status_report_message(ekf_ok, 0.1, 0.1, 0.1, 0.1, 0.0))
                next_ekf = now + 0.5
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
        # Positions sent, the vehicle's EKF using them: the headline is green.
        headline = browser.wait_for(
            "document.getElementById('headline').dataset.level === 'ok'"
            " && document.getElementById('headline').textContent",
            15,
        )
        vehicle = browser.wait_for(
            "document.getElementById('position').textContent.includes('bottom lock')"
            " && document.getElementById('position').textContent.includes('s ago (usbl)')"
            " && document.getElementById('position').textContent",
            15,
        )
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
    assert "sent and used" in headline, headline
    assert "0x" in mav  # the EKF_STATUS_REPORT flags
    for word in ("depth", "m/s", "° N", "bottom lockyes", "last fix used"):
        assert word in vehicle, (word, vehicle)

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


def test_the_page_uses_only_relative_urls() -> None:
    """Behind a proxy that serves the page under a prefix (BlueOS: /extensionv2/NAME/), an
    absolute "/status" would leave the prefix; every URL of the page is relative."""
    static = ROOT / "companion" / "service" / "static"
    text = (static / "index.html").read_text() + (static / "statuspage.js").read_text()
    absolute = re.findall(r"""(?:href|src)\s*=\s*["']/|(?:fetch|EventSource)\(\s*["'`]/""", text)
    assert absolute == []
    assert 'fetch("status")' in text and 'EventSource("events")' in text


def test_blueos_finds_the_page(loop: Any) -> None:
    """BlueOS's scanner asks every web server for /register_service (docs/blueos.md)."""
    code, headers, body = _get(loop.page.url + "register_service")
    assert code == 200 and headers["Content-Type"] == "application/json"
    meta = json.loads(body)
    assert meta["works_in_relative_paths"] is True
    assert {"name", "description", "icon", "company", "version", "webpage", "api"} <= set(meta)
