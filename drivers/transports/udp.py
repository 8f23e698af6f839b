"""UDP datagrams on a bound socket: one datagram is one chunk."""

from __future__ import annotations

import errno
import socket
from collections.abc import Callable
from dataclasses import dataclass

from drivers.errors import ConfigError, TransportError
from drivers.frames import Received
from drivers.options import opt
from drivers.transports.base import Backoff, Transport

#: bind() errors that will not fix themselves by retrying: they are configuration errors.
_PERMANENT = {errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES, errno.EAFNOSUPPORT}


@dataclass(frozen=True)
class UdpOptions:
    """``transport = { type = "udp", host = "0.0.0.0", port = 10110 }`` (receive), plus
    ``send_to_host``/``send_to_port`` for a sender (``companion play``)."""

    host: str = "127.0.0.1"
    port: int = opt(0, lo=0, hi=65535)
    send_to_host: str | None = None
    send_to_port: int | None = opt(None, lo=1, hi=65535)


class UdpTransport(Transport):
    """Receive (and optionally send) datagrams. A port that cannot be bound is a ConfigError."""

    kind = "bytes"
    Options = UdpOptions

    def __init__(
        self,
        source: str,
        options: UdpOptions,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        super().__init__(source, clock=clock, backoff=backoff)
        self.options = options
        self._sock: socket.socket | None = None
        self.address: tuple[str, int] | None = None
        o = options
        self._dest = (o.send_to_host, o.send_to_port) if o.send_to_host and o.send_to_port else None

    def describe(self) -> str:
        if self._dest is not None:
            return f"udp {self._dest[0]}:{self._dest[1]}"
        return f"udp {self.options.host}:{self.options.port}"

    def _open(self) -> None:
        o = self.options
        family = socket.AF_INET6 if ":" in o.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((o.host, o.port))
        except socket.gaierror as e:  # a host name that does not resolve to a local address
            sock.close()
            raise ConfigError(f"{self.describe()}: host {o.host!r}: {e.strerror or e}") from e
        except OSError as e:
            sock.close()
            if e.errno in _PERMANENT:
                raise ConfigError(f"{self.describe()}: cannot bind: {e.strerror or e}") from e
            raise
        except (OverflowError, TypeError, ValueError) as e:
            sock.close()
            raise ConfigError(f"{self.describe()}: {e}") from e
        self._sock = sock
        self.address = sock.getsockname()[:2]

    def _read(self, timeout_s: float) -> Received | None:
        assert self._sock is not None
        self._sock.settimeout(timeout_s)
        try:
            data, _ = self._sock.recvfrom(65535)
        except TimeoutError:
            return None
        return self._received(data)

    def _write(self, data: bytes) -> int:
        if self._dest is None:
            raise TransportError(f"{self.describe()}: no send_to_host/send_to_port configured")
        assert self._sock is not None
        self._sock.sendto(data, self._dest)
        return 0

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
