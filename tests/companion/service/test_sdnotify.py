"""sd_notify against real AF_UNIX datagram sockets (a path in a temp dir, and an abstract one)."""

from __future__ import annotations

import logging
import os
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.service.sdnotify import Notifier, WatchdogPinger


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    addr = str(tmp_path / "notify.sock")
    sock.bind(addr)
    sock.settimeout(2.0)
    yield sock, addr
    sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[socket.socket, str]]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"companion-test-{uuid.uuid4().hex}"
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    yield sock, "@" + name
    sock.close()


def _recv(sock: socket.socket) -> bytes:
    return sock.recv(4096)


def test_messages_arrive_as_exact_bytes(path_socket: tuple[socket.socket, str]) -> None:
    sock, addr = path_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": addr})
    assert n.enabled
    assert n.ready()
    assert _recv(sock) == b"READY=1"
    assert n.ready("fusing 4 sources")
    assert _recv(sock) == b"READY=1\nSTATUS=fusing 4 sources"
    assert n.status("ins ok, dvl lost\nsecond line")
    assert _recv(sock) == b"STATUS=ins ok, dvl lost second line"
    assert n.watchdog()
    assert _recv(sock) == b"WATCHDOG=1"
    assert n.stopping()
    assert _recv(sock) == b"STOPPING=1"
    assert n.reloading(monotonic_usec=123456789)
    assert _recv(sock) == b"RELOADING=1\nMONOTONIC_USEC=123456789"
    assert n.errno(5, "serial /dev/ttyUSB0 gone")
    assert _recv(sock) == b"ERRNO=5\nSTATUS=serial /dev/ttyUSB0 gone"
    n.close()


def test_reloading_stamps_clock_monotonic(path_socket: tuple[socket.socket, str]) -> None:
    sock, addr = path_socket
    with Notifier(addr) as n:
        lo = time.monotonic_ns() // 1000
        assert n.reloading()
        hi = time.monotonic_ns() // 1000
    lines = _recv(sock).decode().split("\n")
    assert lines[0] == "RELOADING=1"
    key, value = lines[1].split("=")
    assert key == "MONOTONIC_USEC"
    assert lo <= int(value) <= hi


def test_abstract_socket(abstract_socket: tuple[socket.socket, str]) -> None:
    sock, addr = abstract_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": addr})
    assert n.enabled
    assert n.ready("up")
    assert _recv(sock) == b"READY=1\nSTATUS=up"
    assert n.watchdog()
    assert _recv(sock) == b"WATCHDOG=1"
    n.close()


def test_no_socket_is_a_noop() -> None:
    n = Notifier.from_env({})
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog()
    assert n.watchdog_interval_s() is None
    assert not WatchdogPinger(n).tick()


def test_relative_path_is_refused_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="companion.service.sdnotify"):
        n = Notifier.from_env({"NOTIFY_SOCKET": "relative/notify.sock"})
    assert not n.enabled
    assert not n.ready()
    assert "neither an absolute path" in caplog.text


def test_send_error_is_logged_not_raised(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    n = Notifier(str(tmp_path / "nobody-listens.sock"))
    with caplog.at_level(logging.WARNING, logger="companion.service.sdnotify"):
        assert n.enabled
        assert not n.ready()
        assert not n.watchdog()
    assert "sd_notify to" in caplog.text
    n.close()


def test_socket_reopened_after_receiver_restarts(tmp_path: Path) -> None:
    addr = str(tmp_path / "n.sock")
    n = Notifier(addr)
    assert not n.watchdog()  # nobody there yet
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(addr)
    sock.settimeout(2.0)
    try:
        assert n.watchdog()
        assert _recv(sock) == b"WATCHDOG=1"
    finally:
        sock.close()
        n.close()


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "5000000"}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "abc"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": "/run/systemd/notify", **env})
    assert n.watchdog_interval_s() == expected


def test_pinger_pings_once_per_period(path_socket: tuple[socket.socket, str]) -> None:
    sock, addr = path_socket
    now = [100.0]
    n = Notifier.from_env({"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "2000000"})
    p = WatchdogPinger(n, clock=lambda: now[0])
    assert p.period_s == 1.0
    sent = []
    for t in (100.0, 100.4, 100.99, 101.0, 101.5, 102.2):
        now[0] = t
        sent.append(p.tick())
    assert sent == [True, False, False, True, False, True]
    assert [_recv(sock) for _ in range(3)] == [b"WATCHDOG=1"] * 3
    sock.settimeout(0.05)
    with pytest.raises(TimeoutError):
        sock.recv(4096)
    n.close()
