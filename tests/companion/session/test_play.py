"""companion play: recorded sessions written back onto ptys, SLCAN, python-can and UDP."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.cli.main import main as companion_main
from companion.session.format import SessionWriter
from companion.session.play import (
    LatenessStats,
    OutputSpec,
    Player,
    parse_mapping,
    parse_output,
    play_session,
)
from drivers.codecs.slcan import SlcanDevice, slcan_encode, slcan_reply
from drivers.errors import ConfigError
from drivers.frames import CanFrame
from drivers.source import SourceSpec
from drivers.transports.pty import PtyOptions, PtyTransport

from support import ROOT


@dataclass
class _Msg:
    """What SessionWriter.write_can reads from a python-can Message."""

    timestamp: float
    arbitration_id: int
    is_extended_id: bool = False
    is_error_frame: bool = False
    is_remote_frame: bool = False
    dlc: int = 0
    data: bytes = b""
    channel: str = "can0"


@dataclass
class Bench:
    path: Path
    chunks: list[tuple[float, bytes]]
    frames: list[_Msg]


def _frames(t0: float, n: int, period_s: float) -> list[_Msg]:
    out = []
    for i in range(n):
        t = t0 + i * period_s
        if i == 3:
            out.append(_Msg(t, 0x20000004, is_error_frame=True, dlc=8, data=bytes(8)))
        elif i == 5:
            out.append(_Msg(t, 0x321, is_remote_frame=True, dlc=4))
        elif i == 6:
            out.append(_Msg(t, 0x1ABCDEF0, is_extended_id=True, dlc=0, data=b""))
        elif i % 2:
            out.append(
                _Msg(t, 0x18FF0000 + i, is_extended_id=True, dlc=8, data=bytes(range(i, i + 8)))
            )
        else:
            out.append(_Msg(t, 0x200 + i, dlc=3, data=bytes([i, 0xA5, 0xFF])))
    return out


def _write_session(path: Path, chunks: list[tuple[float, bytes]], frames: list[_Msg]) -> None:
    sources = {"ins": SourceSpec("bytes", "vectornav"), "dvl": SourceSpec("can", "dvl_can")}
    with SessionWriter(path, sources, monotonic_anchor_s=chunks[0][0]) as w:
        for t, data in chunks:
            w.write_bytes("ins", t, data)
        for m in frames:
            w.write_can("dvl", m)


@pytest.fixture
def bench(tmp_path: Path) -> Bench:
    """A 0.6 s session: 30 INS chunks at irregular 10..30 ms spacing, 12 CAN frames at 50 ms."""
    rng = random.Random(7)
    t = 1000.0
    chunks = []
    for i in range(30):
        chunks.append((round(t, 6), f"$VNYMR,{i:03d},{rng.random():.6f}*00\r\n".encode()))
        t += rng.uniform(0.010, 0.030)
    frames = _frames(1000.002, 12, 0.05)
    path = tmp_path / "session"
    _write_session(path, chunks, frames)
    return Bench(path, chunks, frames)


def _in_thread(fn: Callable[[], Any]) -> tuple[threading.Thread, dict[str, Any]]:
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["result"] = fn()
        except BaseException as e:  # surfaced by the test
            box["error"] = e

    th = threading.Thread(target=target, daemon=True)
    th.start()
    return th, box


def _join(th: threading.Thread, box: dict[str, Any], timeout_s: float = 10.0) -> Any:
    th.join(timeout_s)
    assert not th.is_alive(), "playback did not finish"
    if "error" in box:
        raise box["error"]
    return box["result"]


def _timing_errors(due_rel: list[float], arrived: list[float]) -> list[float]:
    """|arrival - due| after removing the common offset (the median of arrival - due).

    Taking the first arrival as the reference would charge its own jitter to every sample.
    """
    lag = [a - d for a, d in zip(arrived, due_rel, strict=True)]
    mid = statistics.median(lag)
    return [abs(x - mid) for x in lag]


# ---------------------------------------------------------------------------------------------
# (a) bytes onto a new pty, read by pyserial


@pytest.mark.slow
def test_pty_delivers_every_byte_in_order_with_recorded_timing(bench: Bench) -> None:
    with Player(bench.path, {"ins": "pty"}) as player:
        opened = player.open()
        slave = player.outputs["ins"].path
        assert slave is not None and opened["ins"] == f"pty {slave}"
        port = serial.Serial(slave, baudrate=115200, timeout=0.005)
        total = sum(len(d) for _, d in bench.chunks)
        th, box = _in_thread(player.play)
        got = bytearray()
        arrivals: list[tuple[float, int]] = []  # (time, cumulative bytes)
        deadline = time.monotonic() + 5.0
        while len(got) < total and time.monotonic() < deadline:
            data = port.read(4096)
            if data:
                got += data
                arrivals.append((time.monotonic(), len(got)))
        stats = _join(th, box)
        port.close()
    assert bytes(got) == b"".join(d for _, d in bench.chunks)
    # Arrival of chunk k: when the byte count first passed the chunk's start offset.
    arrived, offset = [], 0
    for _, data in bench.chunks:
        arrived.append(next(t for t, n in arrivals if n > offset))
        offset += len(data)
    t0 = bench.chunks[0][0]
    errors = _timing_errors([t - t0 for t, _ in bench.chunks], arrived)
    assert max(errors) < 0.030, errors
    assert statistics.median(errors) < 0.005, errors
    assert stats.sent["ins"] == 30
    assert stats.bytes_sent["ins"] == total and stats.dropped_bytes["ins"] == 0
    assert stats.skipped_unmapped["dvl"] == 12  # not mapped: skipped and counted
    assert stats.lateness.count == 30 and stats.lateness.p99_s < 0.02
    assert stats.passes == 1 and not stats.stopped
    assert 0.5 < stats.duration_s < 1.5


# ---------------------------------------------------------------------------------------------
# (b) CAN onto a python-can virtual bus, received by a second Bus


@pytest.mark.slow
def test_virtual_can_frames_arrive_intact_at_double_speed(bench: Bench) -> None:
    channel = f"bench-{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        with Player(bench.path, {"dvl": f"can:virtual:{channel}"}, speed=2.0) as player:
            player.open()
            th, box = _in_thread(player.play)
            got: list[tuple[float, can.Message]] = []
            deadline = time.monotonic() + 5.0
            while len(got) < len(bench.frames) and time.monotonic() < deadline:
                msg = rx.recv(timeout=0.1)
                if msg is not None:
                    got.append((time.monotonic(), msg))
            stats = _join(th, box)
    finally:
        rx.shutdown()
    assert len(got) == len(bench.frames)
    for (_, m), want in zip(got, bench.frames, strict=True):
        ident = want.arbitration_id & 0x1FFFFFFF
        assert (m.arbitration_id, m.is_extended_id) == (ident, want.is_extended_id)
        assert (m.is_error_frame, m.is_remote_frame) == (want.is_error_frame, want.is_remote_frame)
        assert m.dlc == want.dlc and bytes(m.data) == want.data
    t0 = bench.frames[0].timestamp
    errors = _timing_errors([(f.timestamp - t0) / 2.0 for f in bench.frames], [t for t, _ in got])
    assert max(errors) < 0.030, errors
    assert stats.skipped_error_frames["dvl"] == 0  # virtual carries error frames
    assert 0.25 < stats.duration_s < 0.8  # 0.55 s of frames at 2x


# ---------------------------------------------------------------------------------------------
# (c) CAN as SLCAN over a new pty, read by python-can's slcan interface


@pytest.mark.slow
def test_slcan_pty_read_by_python_can_slcan(bench: Bench) -> None:
    with Player(bench.path, {"dvl": "slcan-pty"}) as player:
        player.open()
        slave = player.outputs["dvl"].path
        assert slave is not None
        # bitrate= makes the reader send C, S6 and O first: the player must answer and go on.
        rx = can.Bus(interface="slcan", channel=slave, sleep_after_open=0, bitrate=500000)
        try:
            th, box = _in_thread(player.play)
            want = [f for f in bench.frames if not f.is_error_frame]
            got: list[can.Message] = []
            deadline = time.monotonic() + 5.0
            while len(got) < len(want) and time.monotonic() < deadline:
                msg = rx.recv(timeout=0.05)
                if msg is not None:
                    got.append(msg)
            stats = _join(th, box)
        finally:
            rx.shutdown()
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc) for m in got] == [
        (f.arbitration_id, f.is_extended_id, f.is_remote_frame, f.dlc) for f in want
    ]
    assert [bytes(m.data) for m in got if not m.is_remote_frame] == [
        f.data for f in want if not f.is_remote_frame
    ]
    assert stats.skipped_error_frames["dvl"] == 1  # SLCAN cannot carry an error frame
    assert stats.sent["dvl"] == len(want)


@settings(max_examples=200, deadline=None)
@given(
    ext=st.booleans(),
    remote=st.booleans(),
    ident=st.integers(0, 0x1FFFFFFF),
    data=st.binary(max_size=8),
    rdlc=st.integers(0, 8),
)
def test_slcan_encoding_parses_back_in_python_can(
    slcan_loop: can.BusABC, ext: bool, remote: bool, ident: int, data: bytes, rdlc: int
) -> None:
    ident = ident if ext else ident & 0x7FF
    dlc = rdlc if remote else len(data)
    line = slcan_encode(CanFrame(0.0, ident, ext, remote, False, dlc, b"" if remote else data))
    slcan_loop.serialPortOrig.write(line)  # type: ignore[attr-defined]
    msg = slcan_loop.recv(timeout=1.0)
    assert msg is not None
    assert (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc) == (
        ident,
        ext,
        remote,
        dlc,
    )
    if not remote:
        assert bytes(msg.data) == data


@pytest.fixture(scope="module")
def slcan_loop() -> Iterator[can.BusABC]:
    """python-can's slcan parser on pyserial's loop:// (what we write, it reads)."""
    bus = can.Bus(interface="slcan", channel="loop://", sleep_after_open=0)
    bus.recv(timeout=0.05)  # its own "O\r" comes back through the loop; drop it
    yield bus
    bus.shutdown()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dlc": 9, "data": bytes(9)}, "classic CAN"),
        ({"dlc": 0, "data": b"", "ident": 0x800}, "out of range"),
        ({"dlc": 0, "data": b"", "ident": 0x20000000, "ext": True}, "out of range"),
    ],
)
def test_slcan_encode_refuses_what_slcan_cannot_carry(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        frame = CanFrame(
            0.0,
            kwargs.get("ident", 0x100),
            kwargs.get("ext", False),
            dlc=kwargs["dlc"],
            data=kwargs["data"],
        )
        slcan_encode(frame)


def test_slcan_replies() -> None:
    assert slcan_reply(b"O") == b"\r"
    assert slcan_reply(b"S6") == b"\r"
    assert slcan_reply(b"V").startswith(b"V") and slcan_reply(b"V").endswith(b"\r")
    assert slcan_reply(b"?") == b"\a"
    assert slcan_reply(b"t1230") == b"z\r" and slcan_reply(b"T000001230") == b"Z\r"
    assert slcan_reply(b"") == b""
    dev = SlcanDevice()
    assert dev.feed(b"C\rS6") == b"\r"  # a command split across reads waits for its CR
    assert dev.feed(b"\rO\r") == b"\r\r"


# ---------------------------------------------------------------------------------------------
# (d) UDP to 127.0.0.1


@pytest.fixture
def udp_rx() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    yield sock
    sock.close()


def _recv_all(sock: socket.socket, n: int) -> list[bytes]:
    return [sock.recv(65535) for _ in range(n)]


@pytest.mark.slow
def test_udp_one_datagram_per_chunk(bench: Bench, udp_rx: socket.socket) -> None:
    port = udp_rx.getsockname()[1]
    stats = play_session(bench.path, {"ins": f"udp:127.0.0.1:{port}"}, speed=4.0)
    assert _recv_all(udp_rx, 30) == [d for _, d in bench.chunks]
    assert stats.sent["ins"] == 30 and stats.transport_errors["ins"] == 0


@pytest.mark.slow
def test_start_end_window(bench: Bench, udp_rx: socket.socket) -> None:
    port = udp_rx.getsockname()[1]
    t0 = bench.chunks[0][0]
    want = [d for t, d in bench.chunks if 0.1 <= t - t0 <= 0.3]
    stats = play_session(
        bench.path, {"ins": f"udp:127.0.0.1:{port}"}, speed=4.0, start_s=0.1, end_s=0.3
    )
    assert 3 < len(want) < 30
    assert _recv_all(udp_rx, len(want)) == want
    udp_rx.settimeout(0.1)
    with pytest.raises(TimeoutError):
        udp_rx.recv(65535)
    assert stats.sent["ins"] == len(want)


@pytest.mark.slow
def test_loop_repeats_until_stopped(bench: Bench, udp_rx: socket.socket) -> None:
    port = udp_rx.getsockname()[1]
    stop = threading.Event()
    th, box = _in_thread(
        lambda: play_session(
            bench.path, {"ins": f"udp:127.0.0.1:{port}"}, speed=8.0, loop=True, stop_event=stop
        )
    )
    got = _recv_all(udp_rx, 75)  # two and a half passes
    stop.set()
    stats = _join(th, box)
    one_pass = [d for _, d in bench.chunks]
    assert got == (one_pass * 3)[:75]
    assert stats.stopped and stats.passes >= 2
    # The next pass starts right after the last record: no long pause between passes.
    assert stats.lateness.p99_s < 0.02


@pytest.mark.slow
def test_wait_ready_gives_time_and_reports_outputs(bench: Bench, udp_rx: socket.socket) -> None:
    port = udp_rx.getsockname()[1]
    seen: dict[str, str] = {}
    t = time.monotonic()
    play_session(
        bench.path,
        {"ins": f"udp:127.0.0.1:{port}"},
        speed=100.0,
        wait_ready_s=0.3,
        on_open=seen.update,
    )
    assert time.monotonic() - t >= 0.3
    assert seen == {"ins": f"udp 127.0.0.1:{port}"}


# ---------------------------------------------------------------------------------------------
# Transport strings, mapping errors


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("pty", OutputSpec("pty", {"type": "pty", "link": None}, "pty")),
        ("pty:/tmp/ins", OutputSpec("pty", {"type": "pty", "link": "/tmp/ins"}, "pty:/tmp/ins")),
        ("slcan-pty", OutputSpec("slcan-pty", {"type": "pty", "link": None}, "slcan-pty")),
        (
            "/dev/pts/5",
            OutputSpec("serial", {"type": "serial", "port": "/dev/pts/5"}, "/dev/pts/5"),
        ),
        (
            "serial:/dev/ttyUSB0,115200,rtscts=true",
            OutputSpec(
                "serial",
                {"type": "serial", "port": "/dev/ttyUSB0", "baudrate": 115200, "rtscts": True},
                "serial:/dev/ttyUSB0,115200,rtscts=true",
            ),
        ),
        (
            "slcan:/dev/ttyACM0,921600",
            OutputSpec(
                "slcan",
                {"type": "serial", "port": "/dev/ttyACM0", "baudrate": 921600},
                "slcan:/dev/ttyACM0,921600",
            ),
        ),
        (
            "udp:127.0.0.1:14550",
            OutputSpec(
                "udp",
                {
                    "type": "udp",
                    "host": "127.0.0.1",
                    "port": 0,
                    "send_to_host": "127.0.0.1",
                    "send_to_port": 14550,
                },
                "udp:127.0.0.1:14550",
            ),
        ),
        (
            "udp:[::1]:9000",
            OutputSpec(
                "udp",
                {
                    "type": "udp",
                    "host": "::1",
                    "port": 0,
                    "send_to_host": "::1",
                    "send_to_port": 9000,
                },
                "udp:[::1]:9000",
            ),
        ),
        (
            "can:socketcan:can0",
            OutputSpec(
                "can",
                {"type": "can", "interface": "socketcan", "channel": "can0"},
                "can:socketcan:can0",
            ),
        ),
        (
            "can:pcan:PCAN_USBBUS1,bitrate=500000",
            OutputSpec(
                "can",
                {"type": "can", "interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500000},
                "can:pcan:PCAN_USBBUS1,bitrate=500000",
            ),
        ),
    ],
)
def test_parse_output(text: str, want: OutputSpec) -> None:
    assert parse_output(text) == want


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty transport"),
        ("tcp:1.2.3.4:5", "is not one of"),
        ("pty:", "link path"),
        ("serial:", "is not one of"),
        ("serial:/dev/ttyUSB0,fast", "baudrate must be an integer"),
        ("serial:/dev/ttyUSB0,speed=3", "unknown serial option"),
        ("slcan:/dev/ttyACM0,rtscts=true", "only a baud rate"),
        ("udp:127.0.0.1", "udp:HOST:PORT"),
        ("udp:127.0.0.1:0", "udp:HOST:PORT"),
        ("udp:127.0.0.1:70000", "udp:HOST:PORT"),
        ("can:virtual", "can:INTERFACE:CHANNEL"),
        ("can:udp_multicast:239.0.0.1", "not allowed"),
    ],
)
def test_parse_output_errors(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_output(text)


def test_parse_mapping() -> None:
    assert parse_mapping(["ins=pty", "dvl=can:virtual:x"]) == {
        "ins": "pty",
        "dvl": "can:virtual:x",
    }
    with pytest.raises(ConfigError, match="SOURCE=TRANSPORT"):
        parse_mapping(["ins"])
    with pytest.raises(ConfigError, match="mapped twice"):
        parse_mapping(["ins=pty", "ins=udp:127.0.0.1:5"])


@pytest.mark.parametrize(
    ("mapping", "kwargs", "match"),
    [
        ({}, {}, r"nothing to play: map at least one of dvl \(can\), ins \(bytes\)"),
        ({"usbl": "pty"}, {}, "no source 'usbl'"),
        ({"ins": "slcan-pty"}, {}, "ins is a bytes source"),
        ({"dvl": "pty"}, {}, "use can:..., slcan:... or slcan-pty"),
        ({"ins": "pty"}, {"speed": 0.0}, "--speed must be > 0"),
        ({"ins": "pty"}, {"start_s": 2.0, "end_s": 1.0}, "must be after --start"),
    ],
)
def test_player_refuses_bad_mappings(
    bench: Bench, mapping: dict[str, str], kwargs: dict[str, Any], match: str
) -> None:
    with pytest.raises(ConfigError, match=match):
        Player(bench.path, mapping, **kwargs)


# ---------------------------------------------------------------------------------------------
# Pty details, statistics


@pytest.mark.slow  # wall clock: asserted one test at a time
def test_pty_without_reader_drops_instead_of_stalling() -> None:
    line = PtyTransport("ins", PtyOptions(grace_s=0.05))
    line.open()
    try:
        t = time.monotonic()
        dropped = line.write(bytes(1 << 20))
        assert time.monotonic() - t < 1.0
        assert 0 < dropped < 1 << 20
    finally:
        line.close()


@pytest.mark.slow  # wall clock: asserted one test at a time
def test_pty_waits_its_grace_once_then_drops_at_once_until_the_reader_is_back() -> None:
    """`companion play` with a reader gone: every write used to wait its grace (0.2 s) once
    the buffer was full, so a 200 Hz source fell minutes behind its timeline."""
    line = PtyTransport("ins", PtyOptions(grace_s=0.05))
    line.open()
    try:
        line.write(bytes(1 << 20))  # fills the buffer: the one grace
        assert line.congested
        t = time.monotonic()
        dropped = sum(line.write(b"$VNYMR,1,2,3*00\r\n") for _ in range(1000))
        assert time.monotonic() - t < 1.0  # 1000 graces would be 50 s
        assert dropped == 1000 * 17
        assert line.path is not None
        reader = os.open(line.path, os.O_RDONLY | os.O_NONBLOCK)
        try:  # the reader comes back and drains the buffer: writes go through again
            with contextlib.suppress(BlockingIOError):
                while os.read(reader, 1 << 16):
                    pass
            assert line.write(b"$VNYMR,1,2,3*00\r\n") == 0
            assert not line.congested
        finally:
            os.close(reader)
    finally:
        line.close()


def test_pty_link_is_made_and_removed(tmp_path: Path) -> None:
    link = tmp_path / "ins"
    line = PtyTransport("ins", PtyOptions(link=str(link)))
    line.open()
    assert os.readlink(link) == line.path
    line.close()
    assert not link.exists() and not link.is_symlink()
    regular = tmp_path / "file"
    regular.write_text("x")
    with pytest.raises(ConfigError, match="not a symlink"):
        PtyTransport("ins", PtyOptions(link=str(regular))).open()
    assert regular.read_text() == "x"


def test_lateness_quantiles_and_bounded_sample() -> None:
    lat = LatenessStats(size=1000)
    for i in range(1, 101):
        lat.add(-i * 1e-3 if i % 2 else i * 1e-3)  # |error| is what counts
    assert lat.count == 100
    assert lat.p50_s == pytest.approx(0.050)
    assert lat.p99_s == pytest.approx(0.099)
    assert lat.max_s == pytest.approx(0.100)
    big = LatenessStats(size=100)
    for i in range(10_000):
        big.add(i % 100 * 1e-4)
    assert big.count == 10_000 and big.sample_size == 100
    assert 0.002 < big.p50_s < 0.008
    assert LatenessStats().p99_s == 0.0


# ---------------------------------------------------------------------------------------------
# Command line


@pytest.mark.slow
def test_run_prints_mapping_and_summary(
    bench: Bench, udp_rx: socket.socket, capsys: pytest.CaptureFixture[str]
) -> None:
    port = udp_rx.getsockname()[1]
    rc = companion_main(
        ["play", str(bench.path), "--map", f"ins=udp:127.0.0.1:{port}", "--speed", "10"]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert f"ins -> udp 127.0.0.1:{port}" in out
    assert "not mapped (skipped): dvl" in out
    assert "played 30 records" in out
    assert "dvl: not mapped, 12 records skipped" in out
    assert "timing error |actual - due| over 30 writes: p50" in out
    assert len(_recv_all(udp_rx, 30)) == 30


@pytest.mark.slow
def test_sigterm_stops_cleanly(tmp_path: Path) -> None:
    # 10 s; the first chunk and the first CAN frame share a time stamp (a merge tie).
    chunks = [(100.0 + i * 0.1, f"line {i}\n".encode()) for i in range(100)]
    path = tmp_path / "long"
    _write_session(path, chunks, _frames(100.0, 3, 0.1))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion",
            "play",
            str(path),
            "--map",
            "ins=pty",
            "--quiet",
            "--wait-ready",
            "0.5",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        first = proc.stdout.readline()
        assert first.startswith("ins -> pty /dev/"), first + proc.stderr.read()
        slave = first.split()[3]
        port = serial.Serial(slave, timeout=0.05)  # within --wait-ready: nothing is lost
        got = b""
        deadline = time.monotonic() + 5.0
        while b"line 3\n" not in got and time.monotonic() < deadline:
            got += port.read(256)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5.0)
        port.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert got.startswith(b"line 0\nline 1\nline 2\nline 3\n")
    assert proc.returncode == 0, err
    assert "(stopped)" in out and "Traceback" not in err
