"""A TCP client: connect to a device's server (a Water Linked DVL on port 16171) and read bytes.

Each read returns what ``recv`` had. The peer closing the connection, a refused or reset
connection, or a timeout while connecting are ordinary failures: the base class counts them
and reconnects after its back-off, so a DVL that reboots is picked up again by itself. After
every (re)connect the base writes the codec's start-up commands (:attr:`Transport.greeting`).
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from dataclasses import dataclass

from drivers.frames import Received
from drivers.options import opt
from drivers.transports.base import Backoff, Transport


@dataclass(frozen=True)
class TcpClientOptions:
    """``transport = { type = "tcp", host = "192.168.194.95", port = 16171 }``."""

    host: str = opt()
    port: int = opt(lo=1, hi=65535)
    connect_timeout_s: float = opt(2.0, lo=0.0, lo_open=True, hi=60.0)


class PeerClosed(ConnectionError):
    """The device closed the connection (recv returned no bytes)."""


class TcpClientTransport(Transport):
    """Read (and write commands to) a TCP server; reconnect with the base's back-off."""

    kind = "bytes"
    Options = TcpClientOptions

    def __init__(
        self,
        source: str,
        options: TcpClientOptions,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        super().__init__(source, clock=clock, backoff=backoff)
        self.options = options
        self._sock: socket.socket | None = None

    def describe(self) -> str:
        return f"tcp {self.options.host}:{self.options.port}"

    def _open(self) -> None:
        o = self.options
        sock = socket.create_connection((o.host, o.port), timeout=o.connect_timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock

    def _read(self, timeout_s: float) -> Received | None:
        assert self._sock is not None
        self._sock.settimeout(max(timeout_s, 1e-3))
        try:
            data = self._sock.recv(65536)
        except TimeoutError:
            return None
        if not data:
            raise PeerClosed("the device closed the connection")
        return self._received(data)

    def _write(self, data: bytes) -> int:
        assert self._sock is not None
        self._sock.settimeout(self.options.connect_timeout_s)
        self._sock.sendall(data)
        return 0

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
