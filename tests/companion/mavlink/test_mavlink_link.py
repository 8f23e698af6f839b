"""MAVLink links: connection strings, UDP out/in, TCP reconnect, serial over a pty."""

from __future__ import annotations

import os
import socket
import time
import tty

import pytest

from companion.mavlink.link import (
    Endpoint,
    LinkKind,
    SerialLink,
    TcpLink,
    UdpLink,
    open_link,
    parse_connection,
)
from drivers.errors import ConfigError


@pytest.mark.parametrize(
    "text, want",
    [
        ("udpout:127.0.0.1:14550", Endpoint(LinkKind.UDP_OUT, host="127.0.0.1", port=14550)),
        ("udpin:0.0.0.0:14551", Endpoint(LinkKind.UDP_IN, host="0.0.0.0", port=14551)),
        ("udp:127.0.0.1:0", Endpoint(LinkKind.UDP_IN, host="127.0.0.1", port=0)),
        ("tcp:localhost:5760", Endpoint(LinkKind.TCP, host="localhost", port=5760)),
        ("udpout:[::1]:14550", Endpoint(LinkKind.UDP_OUT, host="::1", port=14550)),
        ("/dev/ttyACM0,115200", Endpoint(LinkKind.SERIAL, device="/dev/ttyACM0", baudrate=115200)),
        ("/dev/ttyUSB1,57600", Endpoint(LinkKind.SERIAL, device="/dev/ttyUSB1", baudrate=57600)),
        ("/dev/serial0", Endpoint(LinkKind.SERIAL, device="/dev/serial0", baudrate=115200)),
        (
            "serial:/dev/ttyS0,921600",
            Endpoint(LinkKind.SERIAL, device="/dev/ttyS0", baudrate=921600),
        ),
        ("loop://", Endpoint(LinkKind.SERIAL, device="loop://", baudrate=115200)),
        ("COM3,57600", Endpoint(LinkKind.SERIAL, device="COM3", baudrate=57600)),
        ("com12", Endpoint(LinkKind.SERIAL, device="com12", baudrate=115200)),
        (r"\\.\COM10", Endpoint(LinkKind.SERIAL, device=r"\\.\COM10", baudrate=115200)),
        ("socket://127.0.0.1:7000", Endpoint(LinkKind.SERIAL, device="socket://127.0.0.1:7000")),
        ("tcpin:0.0.0.0:5760", Endpoint(LinkKind.TCP_IN, host="0.0.0.0", port=5760)),
        ("tcpin:127.0.0.1:0", Endpoint(LinkKind.TCP_IN, host="127.0.0.1", port=0)),
    ],
)
def test_parse_connection(text: str, want: Endpoint) -> None:
    assert parse_connection(text) == want


@pytest.mark.parametrize(
    "text",
    [
        "",
        "udpout:127.0.0.1",
        "udpout:127.0.0.1:0",
        "udpout:127.0.0.1:99999",
        "udpin::14550",
        "tcp:host:port",
        "/dev/ttyACM0,fast",
        "/dev/ttyACM0,0",
        "bogus:thing",
        ",115200",
        "carrier-pigeon",  # issue 18: silently became a serial device
        "carrier-pigeon,9600",
        "ttyUSB0",  # a device without /dev/
        "serial:carrier-pigeon",
        "COM0",
        "tcpin:127.0.0.1",
        "tcp:127.0.0.1:0",
    ],
)
def test_parse_connection_rejects(text: str) -> None:
    with pytest.raises(ConfigError, match="connection"):
        parse_connection(text)


def test_an_unknown_connection_names_the_key_and_the_forms() -> None:
    from companion.mavlink.config import MavlinkConfig

    with pytest.raises(ConfigError) as e:
        MavlinkConfig.from_mapping({"connection": "carrier-pigeon"})
    msg = str(e.value)
    assert msg.startswith("mavlink.connection: 'carrier-pigeon'")
    assert all(form in msg for form in ("udpout:", "udpin:", "tcp:", "tcpin:", "/dev/", "COMn"))


def test_tcpin_serves_the_newest_client() -> None:
    link = open_link("tcpin:127.0.0.1:0")
    try:
        host, port = link.local_address
        assert not link.is_open and not link.write(b"x")
        first = socket.create_connection((host, port), timeout=2.0)
        first.sendall(b"hello")
        got = b""
        deadline = time.monotonic() + 3.0
        while b"hello" not in got and time.monotonic() < deadline:
            got += link.read(0.1)
        assert got == b"hello" and link.is_open and link.opens == 1
        assert link.write(b"back")
        first.settimeout(2.0)
        assert first.recv(16) == b"back"
        second = socket.create_connection((host, port), timeout=2.0)  # the autopilot again
        second.sendall(b"again")
        got = b""
        deadline = time.monotonic() + 3.0
        while b"again" not in got and time.monotonic() < deadline:
            got += link.read(0.1)
        assert got == b"again" and link.opens == 2
        assert link.write(b"to-second")
        second.settimeout(2.0)
        assert second.recv(16) == b"to-second"
        link.reconnect()  # the heartbeat watchdog drops a silent client
        assert not link.is_open
        first.close()
        second.close()
    finally:
        link.close()


def test_udpout_sends_to_its_peer_only_and_reads_replies() -> None:
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(1.0)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    link = open_link(f"udpout:127.0.0.1:{peer.getsockname()[1]}")
    try:
        assert isinstance(link, UdpLink) and link.is_open
        assert link.write(b"hello")
        data, addr = peer.recvfrom(100)
        assert data == b"hello" and addr == link.local_address
        stranger.sendto(b"not from the peer", link.local_address)  # a connected UDP socket
        peer.sendto(b"reply", addr)  # only delivers datagrams from its peer
        assert link.read(1.0) == b"reply"
        assert link.read(0.05) == b""
    finally:
        link.close()
        peer.close()
        stranger.close()


def test_udpin_listens_and_replies_to_the_pinned_peer() -> None:
    link = open_link("udpin:127.0.0.1:0")
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(1.0)
    try:
        assert not link.write(b"nobody to send to yet")
        peer.sendto(b"ping", link.local_address)
        assert link.read(1.0) == b"ping"
        assert link.last_source == peer.getsockname()
        link.pin_peer(link.last_source)
        assert link.write(b"pong")
        assert peer.recvfrom(100)[0] == b"pong"
    finally:
        link.close()
        peer.close()


def test_udp_read_waits_instead_of_spinning() -> None:
    link = open_link("udpin:127.0.0.1:0")
    try:
        t0 = time.monotonic()
        assert link.read(0.2) == b""
        assert time.monotonic() - t0 >= 0.18
    finally:
        link.close()


def test_udpout_to_nobody_does_not_raise() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now: the kernel answers with ICMP port unreachable
    link = open_link(f"udpout:127.0.0.1:{port}")
    try:
        link.write(b"x")
        assert link.read(0.05) == b""
        link.write(b"y")
        assert link.read(0.05) == b""
    finally:
        link.close()


def _accept(server: socket.socket, timeout: float = 2.0) -> socket.socket:
    server.settimeout(timeout)
    conn, _ = server.accept()
    conn.settimeout(1.0)
    return conn


def _read_until(link: TcpLink, want: bytes, timeout: float = 3.0) -> bytes:
    got = b""
    deadline = time.monotonic() + timeout
    while want not in got and time.monotonic() < deadline:
        got += link.read(0.05)
    return got


def test_tcp_reconnects_after_the_peer_drops() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    link = open_link(f"tcp:127.0.0.1:{server.getsockname()[1]}")
    assert isinstance(link, TcpLink) and not link.is_open
    try:
        link.read(0.05)  # starts the connect
        conn = _accept(server)
        assert _read_until(link, b"") == b"" and link.is_open
        conn.sendall(b"first")
        assert _read_until(link, b"first") == b"first"
        assert link.write(b"up")
        assert conn.recv(10) == b"up"
        conn.close()  # the autopilot side goes away
        deadline = time.monotonic() + 2.0
        while link.is_open and time.monotonic() < deadline:
            link.read(0.05)
        assert not link.is_open and link.errors == 1
        assert not link.write(b"lost")
        for _ in range(20):  # back-off, then a new connection
            link.read(0.05)
            if link.opens == 2 or link.is_open:
                break
        conn2 = _accept(server)
        conn2.sendall(b"second")
        assert _read_until(link, b"second") == b"second"
        assert link.opens == 2
        link.reconnect()  # forced (the adapter does this on a heartbeat timeout)
        assert not link.is_open
        link.read(0.05)
        conn3 = _accept(server)
        conn3.sendall(b"third")
        assert _read_until(link, b"third") == b"third"
        conn2.close()
        conn3.close()
    finally:
        link.close()
        server.close()


def test_tcp_refused_is_counted_not_raised() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    link = open_link(f"tcp:127.0.0.1:{port}")
    try:
        t0 = time.monotonic()
        for _ in range(5):
            assert link.read(0.05) == b""
        assert link.errors >= 1 and not link.is_open
        assert time.monotonic() - t0 >= 0.2  # waited, did not spin
    finally:
        link.close()


def test_serial_over_a_pty() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    link = open_link(f"{os.ttyname(slave)},57600")
    try:
        assert isinstance(link, SerialLink)
        assert link.read(0.05) == b""  # opens the port
        assert link.is_open and link.opens == 1
        os.write(master, b"\xfd\x01\x02")
        got = b""
        deadline = time.monotonic() + 2.0
        while len(got) < 3 and time.monotonic() < deadline:
            got += link.read(0.1)
        assert got == b"\xfd\x01\x02"
        assert link.write(b"abc")
        assert os.read(master, 10) == b"abc"
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def test_missing_serial_device_retries_with_backoff() -> None:
    link = open_link("/dev/does-not-exist-mavlink,115200")
    try:
        for _ in range(3):
            assert link.read(0.05) == b""
        assert not link.is_open and link.errors >= 1
        assert not link.write(b"x")
    finally:
        link.close()


def test_a_missing_serial_device_is_logged_once_per_burst(
    tmp_path: object, caplog: pytest.LogCaptureFixture
) -> None:
    """`connection = "/dev/ttyUSB9"` with nothing plugged in used to log nothing at all."""
    import logging

    from companion.mavlink.link import open_link

    caplog.set_level(logging.INFO, logger="companion.mavlink.link")
    link = open_link(f"{tmp_path}/no-such-tty,57600")
    try:
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            link.read(0.05)
        assert link.errors >= 2  # retried, with back-off
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1
        assert "no-such-tty" in warnings[0].getMessage()
        assert "retrying" in warnings[0].getMessage()
    finally:
        link.close()
