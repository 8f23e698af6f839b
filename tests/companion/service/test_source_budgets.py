"""Per-source budgets (issue 18): a flood on one source cannot starve the others.

The policy (:class:`companion.session.budget.Scheduler`) is tested without sockets; the
acquisition and the HTTP poller over real sockets on 127.0.0.1; ``companion run`` itself, as a
process, under 1 MB/s floods on its UDP, TCP and HTTP sources, a 100 MB line and 50 MB bodies
(the bench's rig, ``bench/bench_reliability.py``: the same cases with longer windows); and
``kill -9`` of ``record`` and ``run`` with ``flush_interval_s = 0.2``.
"""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from companion.session.acquire import Acquisition
from companion.session.budget import DVL, INS, OTHER, BudgetSettings, Scheduler, slices
from companion.session.format import SessionReader, SessionWriter
from drivers.codecs.usbl import UsblCodec
from drivers.frames import Received
from drivers.source import SourceSpec
from drivers.transports.http_poll import HttpPollOptions, HttpPollTransport
from drivers.transports.udp import UdpOptions, UdpTransport

from support import DATA, ROOT

GOOD_USBL = (DATA / "usbl/psonlld_good.txt").read_bytes().splitlines(keepends=True)[0]


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


# -- the policy, without sockets ---------------------------------------------------------------
def test_a_full_queue_drops_its_oldest_and_counts_them() -> None:
    s = BudgetSettings(queue_bytes=4096, slice_bytes=1024)
    sch = Scheduler({"usbl": OTHER}, s)
    for i in range(10):
        sch.put(Received("usbl", float(i), bytes([i]) * 1024), float(i))
    st = sch.status()["usbl"]
    assert st["dropped_records"] >= 6 and st["dropped_bytes"] == 1024 * st["dropped_records"]
    assert st["queued_bytes"] <= s.queue_bytes and st["state"] == "flooding"
    # the newest survive: what is left ends with the last record put
    assert sch.drain()[-1].data == bytes([9]) * 1024


def test_long_reads_are_queued_in_pieces_that_decode_exactly_as_the_whole() -> None:
    data = (GOOD_USBL + b"$\n" * 300) * 40  # 40 fixes in ~25 KiB, garbage between
    whole = [type(i).__name__ for i in UsblCodec("u").feed(data, 1.0)]
    codec = UsblCodec("u")
    pieces = list(slices(Received("u", 1.0, data), 1024))
    assert len(pieces) == -(-len(data) // 1024) and all(len(p.data) <= 1024 for p in pieces)
    assert b"".join(p.data for p in pieces) == data and {p.t_host_s for p in pieces} == {1.0}
    split = [type(i).__name__ for p in pieces for i in codec.feed(p.data, p.t_host_s)]
    assert split.count("UsblFix") == whole.count("UsblFix") == 40


def test_records_come_in_reception_order_across_sources_when_nothing_floods() -> None:
    sch = Scheduler({"ins": INS, "dvl": DVL, "usbl": OTHER})
    for k, (src, t) in enumerate([("usbl", 1.0), ("ins", 1.1), ("dvl", 1.05), ("ins", 1.2)]):
        sch.put(Received(src, t, b"x" * (10 + k)), t)
    sch.begin_poll(2.0)
    got = []
    while (r := sch.next(2.0)) is not None:
        got.append((r.source, r.t_host_s))
        sch.charge(r, 1e-5)
    assert got == [("usbl", 1.0), ("dvl", 1.05), ("ins", 1.1), ("ins", 1.2)]


def test_a_flooding_source_gets_a_trickle_after_the_ins_and_calms_down() -> None:
    s = BudgetSettings()
    sch = Scheduler({"ins": INS, "usbl": OTHER}, s)
    now = 0.0
    for _ in range(400):  # 400 KiB at once: the queue overflows
        sch.put(Received("usbl", now, b"$\n" * 512), now)
    assert sch.status()["usbl"]["state"] == "flooding"
    events = sch.take_events()
    assert events and events[0][:2] == ("usbl", True) and "flood: " in events[0][2]
    assert sch.status()["usbl"]["queued_bytes"] <= s.flood_queue_bytes
    decoded = 0
    ins_taken = 0
    for tick in range(200):  # 2 s of a 100 Hz INS, the flood going on
        now = 0.01 * (tick + 1)
        sch.put(Received("ins", now, b"$VNYMR"), now)
        sch.put(Received("usbl", now, b"$\n" * 5000), now)
        sch.begin_poll(now)
        per_poll = 0
        while (r := sch.next(now)) is not None:
            if r.source == "ins":
                ins_taken += 1
            else:
                decoded += len(r.data)
                per_poll += 1
            sch.charge(r, 3e-3 if r.source == "usbl" else 1e-4)  # garbage is expensive
        assert per_poll <= 1  # one piece per poll, never a backlog in one go
    assert ins_taken == 200  # every INS record, on time
    assert decoded <= s.flood_bytes_per_s * 3.0 + 1024  # the trickle (and its bucket)
    assert sch.status()["usbl"]["decode_s"] <= s.flood_cpu_share * 3.0 + 0.004
    # The flood ends: calm for calm_s, then back to normal.
    sch.begin_poll(now + s.calm_s + 0.01)
    assert sch.status()["usbl"]["state"] == "ok"
    assert ("usbl", False, "the flood is over") in sch.take_events()


def test_only_the_ins_is_exempt_from_the_poll_budget() -> None:
    s = BudgetSettings(poll_cpu_s=0.003)
    sch = Scheduler({"ins": INS, "dvl": DVL, "usbl": OTHER}, s)
    for i in range(20):
        sch.put(Received("dvl", 1.0 + i * 1e-3, b"d" * 100), 1.0)
        sch.put(Received("ins", 1.0 + i * 1e-3, b"i" * 100), 1.0)
    sch.begin_poll(1.1)
    taken = {"ins": 0, "dvl": 0}
    while (r := sch.next(1.1)) is not None:
        taken[r.source] += 1
        sch.charge(r, 1e-3)
    assert taken == {"ins": 20, "dvl": 3}  # 3 ms of DVL this poll; the rest waits its turn


# -- the acquisition and the HTTP poller over real sockets -------------------------------------
def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_a_udp_flood_is_dropped_oldest_first_and_the_other_source_loses_nothing(
    tmp_path: Path,
) -> None:
    p_ins, p_usbl = _udp_port(), _udp_port()
    ts = [
        UdpTransport("ins", UdpOptions(host="127.0.0.1", port=p_ins)),
        UdpTransport("usbl", UdpOptions(host="127.0.0.1", port=p_usbl)),
    ]
    specs = {"ins": SourceSpec("bytes", "vectornav"), "usbl": SourceSpec("bytes", "usbl")}
    writer = SessionWriter(tmp_path / "s", specs, flush_interval_s=0.2, flush_by_receive=True)
    acq = Acquisition(ts, writer=writer, priorities={"ins": INS, "usbl": OTHER})
    acq.start()
    assert acq.wait_ready(5.0)
    stop = threading.Event()

    def flood() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            while not stop.is_set():
                for _ in range(50):
                    tx.sendto(b"$\n" * 512, ("127.0.0.1", p_usbl))
                time.sleep(0.01)  # ~2.5 MB/s offered

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    sent = 0
    got = {"ins": 0, "usbl": 0}
    t_end = time.monotonic() + 2.0
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            next_ins = time.monotonic()
            while time.monotonic() < t_end:
                if time.monotonic() >= next_ins:
                    tx.sendto(b"$VNYMR,%06d\r\n" % sent, ("127.0.0.1", p_ins))
                    sent += 1
                    next_ins += 0.01
                for rec in acq.records(0.005):
                    got[rec.source] += 1
                    acq.charge(rec, 2e-3 if rec.source == "usbl" else 1e-5)
            time.sleep(0.1)
            for rec in acq.records(0.05):
                got[rec.source] += 1
    finally:
        stop.set()
        th.join(2)
        acq.stop()
    q = acq.queue_status()
    assert got["ins"] == sent  # the INS source lost nothing
    assert q["ins"]["dropped_records"] == 0
    assert q["usbl"]["dropped_bytes"] > 0 and q["usbl"]["floods"] >= 1  # counted
    # What reached the log of the flood is a trickle, not the flood.
    usbl_logged = sum(len(r.data) for r in SessionReader(tmp_path / "s").iter_source("usbl"))
    assert usbl_logged < 0.1 * q["usbl"]["in_bytes"]
    ins_logged = [r.data for r in SessionReader(tmp_path / "s").iter_source("ins")]
    assert ins_logged == [b"$VNYMR,%06d\r\n" % i for i in range(sent)]


@pytest.mark.slow
def test_record_under_a_flood_keeps_a_sample_and_reports_the_drops(tmp_path: Path) -> None:
    from companion.config import load_config
    from companion.session.record import record

    port = _udp_port()
    cfg = tmp_path / "r.toml"
    cfg.write_text(
        f'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        f'transport = {{ type = "udp", host = "127.0.0.1", port = {port} }}\n'
    )
    stop = threading.Event()

    def flood() -> None:
        time.sleep(0.5)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end and not stop.is_set():
                for _ in range(20):
                    tx.sendto(b"$\n" * 512, ("127.0.0.1", port))
                time.sleep(0.01)  # ~2 MB/s

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    try:
        st = record(load_config(cfg, env={}), tmp_path / "s", duration_s=2.5)
    finally:
        stop.set()
        th.join(3)
    assert st.dropped["usbl"] > 0 and st.lost  # exit 3: recorded with losses
    assert any("records not written" in line for line in st.loss_lines())
    drops = json.loads((tmp_path / "s/queue-drops.json").read_text())
    assert drops["usbl"]["dropped_records"] == st.dropped["usbl"] and drops["usbl"]["floods"] >= 1
    logged = sum(len(r.data) for r in SessionReader(tmp_path / "s").iter_source("usbl"))
    assert logged < drops["usbl"]["dropped_bytes"] / 5  # a sample, not the flood


class _BigBody(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    mode = "length"
    size = 50_000_000

    def log_message(self, *args: Any) -> None:
        pass

    def do_GET(self) -> None:
        with contextlib.suppress(OSError):
            self.send_response(200)
            piece = b"7" * 65536
            if self.mode == "drip":
                self.send_header("Content-Length", "100")
                self.end_headers()
                for _ in range(100):
                    self.wfile.write(b"1")
                    self.wfile.flush()
                    time.sleep(0.05)
                return
            if self.mode == "length":
                self.send_header("Content-Length", str(self.size))
            else:
                self.send_header("Transfer-Encoding", "chunked")
            self.end_headers()
            for _ in range(self.size // len(piece)):
                if self.mode == "length":
                    self.wfile.write(piece)
                else:
                    self.wfile.write(b"%x\r\n" % len(piece) + piece + b"\r\n")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["length", "chunked", "drip"])
def test_a_huge_or_dripping_http_body_is_not_read(mode: str) -> None:
    handler = type("H", (_BigBody,), {"mode": mode})

    class Server(http.server.ThreadingHTTPServer):
        daemon_threads = True

        def handle_error(self, request: Any, client_address: Any) -> None:
            pass

    srv = Server(("127.0.0.1", 0), handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    t = HttpPollTransport(
        "ugps",
        HttpPollOptions(host="127.0.0.1", port=srv.server_address[1], paths=("/a",), timeout_s=1.0),
    )
    rss0 = _rss_kib(os.getpid())
    try:
        t0 = time.monotonic()
        rec = None
        while rec is None and time.monotonic() - t0 < 10:
            rec = t.read(0.5)
        took = time.monotonic() - t0
    finally:
        t.close()
        srv.shutdown()
        srv.server_close()
    if mode == "drip":  # 100 bytes in 5 s: a timeout after timeout_s, counted, not an hour
        assert rec is None or b"body_omitted" not in rec.data
        assert t.stats.errors.get("TimeoutError", 0) >= 1
        return
    assert rec is not None and took < 3.0
    env = json.loads(rec.data)
    answer = env["responses"]["/a"]
    assert "body" not in answer and answer["body_bytes"] > 65536
    assert "max_body_bytes" in answer["body_omitted"]
    assert len(rec.data) < 1024
    assert _rss_kib(os.getpid()) - rss0 < 20 * 1024


# -- companion run under floods, as a process (the bench's rig) --------------------------------
@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Any:
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import bench_reliability
    finally:
        sys.path.remove(str(ROOT / "bench"))
    session = tmp_path_factory.mktemp("flood") / "session"
    bench_reliability.make_session(
        session, 60.0, rate_hz=bench_reliability.FLOOD_RATE_HZ, corrupt=0.0
    )
    return bench_reliability, session


CASES = [
    ("udp", "lines", 0),
    ("tcp", "lines", 0),
    ("http", "lines", 0),
    ("tcp", "long", 100_000_000),
    ("http", "body", 50_000_000),
]


@pytest.mark.slow
@pytest.mark.parametrize(("target", "pattern", "size"), CASES)
def test_a_flood_on_one_source_does_not_stop_navigation(
    rig: Any, tmp_path: Path, target: str, pattern: str, size: int
) -> None:
    bench, session = rig
    r = bench.source_flood(
        tmp_path / "run",
        session,
        target,
        pattern,
        clean_s=5.0,
        flood_s=5.0,
        after_s=2.5,
        size=size or 100_000_000,
    )
    bench.print_source_flood(r)
    assert r["vpe_hz_clean"] > 5.0
    assert r["vpe_ratio"] >= 0.95, r
    # back to clean within 1 s after the flood: the second second after it is a clean one
    assert r["vpe_second_s_after"] >= 0.95 * r["vpe_hz_clean"] - 1, r
    assert r["rss_growth_flood_mib"] < 20.0, r
    assert r["flooded_source_log_mib"] < 1.0, r
    assert r["sigterm_s"] <= 2.0 and r["exit_code"] == 0, r
    assert r["ins_state_flood"] == "ok", r
    # The field log replayed through the same drivers gives the service's own counts.
    assert r["replay"]["stopped"] and not r["replay"]["differ"], r["replay"]
    if pattern == "lines":  # a queue overflowed: the source said so
        assert r["state_flood"] == "degraded" and r["queue"]["dropped_bytes"] > 0, r
        assert any("flood: " in t for t in r["statustext_flood"]), r
    # Tick latency: the flood must not make the service fall behind its INS (p99 under one INS
    # period) nor move the typical tick (p50). The tighter p99 target (<= 2x of clean) is a
    # wall-clock figure of a shared machine and lives in bench/bench_reliability.py, which
    # prints the measured ratio.
    period_ms = 1000.0 / bench.FLOOD_RATE_HZ
    assert r["tick_p99_ms_flood"] < period_ms, r
    assert r["tick_p50_ms_flood"] <= 2.0 * r["tick_p50_ms_clean"] + 1.0, r


# -- kill -9 with flush_interval_s = 0.2 --------------------------------------------------------
def _kill9_config(tmp: Path, port: int) -> Path:
    cfg = tmp / "k.toml"
    cfg.write_text(f"""
version = 1
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {port} }}
[record]
flush_interval_s = 0.2
[logging]
dir = "{tmp / "logs"}"
[status_page]
enabled = false
""")
    return cfg


@pytest.mark.slow
@pytest.mark.parametrize("command", ["record", "run"])
def test_kill_9_loses_at_most_the_flush_interval_of_receptions(
    tmp_path: Path, command: str
) -> None:
    """Records every 2 ms; SIGKILL at a moment unrelated to the flushes; what was received
    in the last ``flush_interval_s`` may be lost, nothing before (the issue: 0.25 and 0.29 s in
    2 of 9 trials, the flush counted from the previous flush, not from the reception)."""
    losses = []
    for trial in range(4):
        d = tmp_path / f"t{trial}"
        d.mkdir()
        port = _udp_port()
        cfg = _kill9_config(d, port)
        out = d / "session"
        args = [sys.executable, "-m", "companion", command, "--config", str(cfg)]
        if command == "record":
            args += ["--out", str(out)]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                t_end = time.monotonic() + 30
                i = 0
                while time.monotonic() < t_end:  # until the first record is on disk
                    tx.sendto(b"$X,%d\r\n" % i, ("127.0.0.1", port))
                    i += 1
                    time.sleep(0.002)
                    if i % 50 == 0 and any(
                        p.stat().st_size for p in d.glob("**/usbl.000.chunks") if p.is_file()
                    ):
                        break
                t_kill = time.monotonic() + 0.5 + 0.037 * trial
                while time.monotonic() < t_kill:
                    tx.sendto(b"$X,%d\r\n" % i, ("127.0.0.1", port))
                    i += 1
                    time.sleep(0.002)
                t_kill = time.monotonic()
                os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.wait(10)
        session = out if command == "record" else next((d / "logs").iterdir())
        recs = list(SessionReader(session).iter_source("usbl"))
        assert recs
        losses.append(t_kill - recs[-1].t_host_s)
    print(f"{command}: kill -9 lost {[round(x, 3) for x in losses]} s")
    # 0.2 s, plus the 2 ms between sends and the scheduler's slack on this shared machine
    assert max(losses) <= 0.2 + 0.03, losses


def test_the_log_flushes_by_reception_time_not_by_the_last_flush(tmp_path: Path) -> None:
    now = [100.0]
    w = SessionWriter(
        tmp_path / "s",
        {"u": SourceSpec("bytes", "usbl")},
        flush_interval_s=0.2,
        clock=lambda: now[0],
        flush_by_receive=True,
    )
    # A record that waited 0.15 s in a queue before it was written: due 0.2 s after its
    # reception, less the lead (0.05 s): at 100.0 (now), not 0.2 s after the last flush.
    w.write(Received("u", 99.85, b"$A\r\n"))  # due at once: written through
    assert (tmp_path / "s/u.000.chunks").read_bytes().startswith(b"99.850000 ")
    assert w.flush_due_in() is None
    now[0] = 100.01
    w.write(Received("u", 100.01, b"$B\r\n"))
    assert w.flush_due_in() == pytest.approx(0.15)
    w.close()


def test_inspect_shows_what_a_flood_dropped_before_the_log(tmp_path: Path) -> None:
    """The field log holds a sample of a flood; `inspect` says how much was dropped unseen."""
    from companion.session.budget import read_drops, write_drops
    from companion.session.inspect import format_report, inspect_session
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    session = tmp_path / "s"
    write_session(simulate(SimConfig(scenario="s1", duration_s=3.0, seed=2)), session)
    assert write_drops(
        session, {"usbl": {"dropped_records": 7, "dropped_bytes": 4096, "floods": 1}}
    )
    assert read_drops(session) == {
        "usbl": {"dropped_records": 7, "dropped_bytes": 4096, "floods": 1}
    }
    rep = inspect_session(session)
    assert rep["sources"]["usbl"]["queue_drops"]["dropped_records"] == 7
    assert "dropped live, before the log (a flood): 7 records" in format_report(rep)
    (session / "queue-drops.json").write_text("{not json")
    assert read_drops(session) == {}  # a broken report is no report, never a crash
