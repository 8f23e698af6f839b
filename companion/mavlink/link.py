"""Byte transports under the MAVLink adapter: UDP out/in, TCP client, serial; with reconnect.

Connection strings follow pymavlink's spelling, parsed here (no mavutil):

* ``udpout:HOST:PORT`` send to HOST:PORT from an ephemeral port; the socket is *connected*, so
  the kernel delivers only datagrams coming from that peer;
* ``udpin:HOST:PORT`` (alias ``udp:``) listen on HOST:PORT only; replies go to the peer the
  adapter pins (the sender of the autopilot's messages), until then nowhere;
* ``tcp:HOST:PORT`` TCP client; non-blocking connect, reconnect with back-off after an error,
  end of stream or :meth:`reconnect`;
* ``tcpin:HOST:PORT`` TCP server: listens on HOST:PORT and talks to the newest client (a
  second connection replaces the first, as pymavlink's ``tcpin`` does);
* ``DEVICE[,BAUD]`` / ``serial:DEVICE[,BAUD]`` (``/dev/ttyACM0,115200``, default 115200), a
  Windows port (``COM3``) or a pyserial URL (``loop://``); reopened with back-off after an
  error. A device is an absolute path, ``COMn`` or a URL: anything else (``carrier-pigeon``,
  ``ttyUSB0``) is a ConfigError rather than a serial port that will never open.

Every read waits at most ``timeout_s`` (no busy polling) and returns ``b""`` when nothing came;
a broken stream is closed, counted and reopened later, so a read never raises for link loss.
Reconnect timing uses the real monotonic clock: it is about the OS, not about the navigation.

Why these links are not :class:`drivers.transports.base.Transport` backends: the adapter needs
writes that never raise (a send that cannot go out returns False and is counted as skipped),
every datagram's sender (to pin the autopilot and refuse anyone else) and a reopen on the
heartbeat watchdog's request; they share the transports' :class:`~drivers.transports.base.Backoff`.
The base's ``_open`` is also one blocking attempt, where a TCP client here connects without
blocking across polls (an unreachable host must not stall the output schedule).
"""

from __future__ import annotations

import abc
import contextlib
import enum
import errno
import logging
import re
import select
import socket
import time
from dataclasses import dataclass
from typing import Any, Protocol

from drivers.errors import ConfigError
from drivers.transports.base import Backoff

_DEFAULT_BAUD = 115200
_READ_SIZE = 65535
#: Receive buffer asked for on UDP sockets (bytes; the kernel's rmem_max caps it).
_UDP_RCVBUF = 1 << 20

log = logging.getLogger(__name__)


class LinkKind(enum.Enum):
    """How the link reaches the autopilot."""

    UDP_OUT = "udpout"
    UDP_IN = "udpin"
    TCP = "tcp"
    TCP_IN = "tcpin"
    SERIAL = "serial"


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed connection string: ``host``/``port`` for UDP and TCP, ``device``/``baudrate``
    for serial."""

    kind: LinkKind
    host: str = ""
    port: int = 0
    device: str = ""
    baudrate: int = _DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind is LinkKind.SERIAL:
            return f"{self.device},{self.baudrate}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind.value}:{host}:{self.port}"


def parse_connection(text: str) -> Endpoint:
    """Parse a pymavlink-style connection string; ConfigError naming ``connection`` if bad."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"mavlink.connection: must be a non-empty string, got {text!r}")
    s = text.strip()
    scheme, sep, rest = s.partition(":")
    scheme_l = scheme.lower()
    if sep and scheme_l in _SCHEMES:
        kind = _SCHEMES[scheme_l]
        host, port = _host_port(rest, s)
        if kind in (LinkKind.UDP_OUT, LinkKind.TCP) and port == 0:
            raise ConfigError(f"mavlink.connection: {s!r} needs a destination port")
        return Endpoint(kind, host=host, port=port)
    if sep and scheme_l == "serial":
        s = rest
    device, comma, baud_text = s.rpartition(",") if "," in s else (s, "", "")
    if not device:
        raise ConfigError(f"mavlink.connection: {text!r} names no serial device")
    if not _is_device(device):
        raise ConfigError(
            f"mavlink.connection: {text!r} is not udpout:HOST:PORT, udpin:HOST:PORT, "
            "udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial device "
            "(/dev/..., COMn, serial:DEVICE, a pyserial URL such as loop://)[,BAUD]"
        )
    baud = _DEFAULT_BAUD
    if comma:
        try:
            baud = int(baud_text)
        except ValueError:
            raise ConfigError(
                f"mavlink.connection: baud rate {baud_text!r} is not an integer"
            ) from None
        if baud <= 0:
            raise ConfigError(f"mavlink.connection: baud rate {baud} must be > 0")
    return Endpoint(LinkKind.SERIAL, device=device, baudrate=baud)


_SCHEMES = {
    "udpout": LinkKind.UDP_OUT,
    "udpin": LinkKind.UDP_IN,
    "udp": LinkKind.UDP_IN,
    "tcp": LinkKind.TCP,
    "tcpin": LinkKind.TCP_IN,
}
#: A Windows serial port: COM1 .. COM256, also as ``\\.\COM10``.
_COM_PORT = re.compile(r"(\\\\\.\\)?COM[1-9][0-9]{0,2}", re.IGNORECASE)
#: A pyserial URL (``loop://``, ``socket://host:port``, ``rfc2217://...``, ``spy://...``).
_SERIAL_URL = re.compile(r"[a-z][a-z0-9+.-]*://", re.IGNORECASE)


def _is_device(device: str) -> bool:
    """What pyserial can open: an absolute device path, a COM port or a pyserial URL."""
    return (
        device.startswith("/")
        or _COM_PORT.fullmatch(device) is not None
        or _SERIAL_URL.match(device) is not None
    )


def _host_port(rest: str, whole: str) -> tuple[str, int]:
    if rest.startswith("["):
        host, bracket, tail = rest[1:].partition("]")
        if not bracket or not tail.startswith(":"):
            raise ConfigError(f"mavlink.connection: {whole!r}: expected [IPV6]:PORT")
        port_text = tail[1:]
    else:
        host, colon, port_text = rest.rpartition(":")
        if not colon:
            raise ConfigError(f"mavlink.connection: {whole!r}: expected HOST:PORT")
    if not host:
        raise ConfigError(f"mavlink.connection: {whole!r}: empty host")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            f"mavlink.connection: {whole!r}: port {port_text!r} is not an integer"
        ) from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"mavlink.connection: {whole!r}: port {port} is not in 0..65535")
    return host, port


class Link(Protocol):
    """A byte link to the autopilot. Reads never raise for link loss; see the module doc."""

    endpoint: Endpoint

    @property
    def is_open(self) -> bool:
        """True while the transport is usable (socket bound / TCP connected / port open)."""
        ...

    @property
    def local_address(self) -> Any:
        """The local socket address (``(host, port)``), or the device name."""
        ...

    @property
    def last_source(self) -> Any:
        """Where the bytes of the last successful read came from (UDP), else None."""
        ...

    @property
    def errors(self) -> int:
        """OS errors seen so far (each closes a stream link until it is reopened)."""
        ...

    @property
    def opens(self) -> int:
        """How many times the transport was (re)opened."""
        ...

    def read(self, timeout_s: float) -> bytes:
        """Bytes received within ``timeout_s`` (b"" if none)."""
        ...

    def write(self, data: bytes) -> bool:
        """Send ``data`` whole; False when the link cannot send now (not open, no peer)."""
        ...

    def pin_peer(self, address: Any) -> None:
        """Send to ``address`` from now on (UDP in); ignored by other links."""
        ...

    def reconnect(self) -> None:
        """Drop and reopen a stream link (TCP, serial); ignored by UDP."""
        ...

    def close(self) -> None: ...


def open_link(endpoint: Endpoint | str) -> Link:
    """The link for a connection string or endpoint (ConfigError for a bad string).

    UDP sockets and the ``tcpin`` listener are bound at once (an OSError there, e.g. a port in
    use, is a ConfigError since it will not fix itself); TCP client and serial links start
    closed and open on the first read.
    """
    ep = parse_connection(endpoint) if isinstance(endpoint, str) else endpoint
    if ep.kind in (LinkKind.UDP_OUT, LinkKind.UDP_IN):
        return UdpLink(ep)
    if ep.kind is LinkKind.TCP:
        return TcpLink(ep)
    if ep.kind is LinkKind.TCP_IN:
        return TcpServerLink(ep)
    return SerialLink(ep)


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


class UdpLink:
    """``udpout`` (connected to the destination) or ``udpin`` (bound to the listen address)."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self._errors = 0
        self._peer: Any = None
        self._last_source: Any = None
        try:
            self._sock = socket.socket(_family(endpoint.host), socket.SOCK_DGRAM)
            # Room for a burst of small datagrams (a flood must not push the autopilot's
            # answers out of a 200 kB default buffer between two polls); the kernel caps it.
            with contextlib.suppress(OSError):
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF)
            if endpoint.kind is LinkKind.UDP_IN:
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._sock.connect((endpoint.host, endpoint.port))
                self._peer = self._sock.getpeername()
        except OSError as e:
            raise ConfigError(f"mavlink.connection: {endpoint}: {e}") from e
        self._open = True

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def local_address(self) -> Any:
        try:
            return self._sock.getsockname()
        except OSError:  # closed: the status of a finished run is still readable
            return None

    @property
    def last_source(self) -> Any:
        return self._last_source

    @property
    def errors(self) -> int:
        return self._errors

    @property
    def opens(self) -> int:
        return 1

    @property
    def peer(self) -> Any:
        """Where writes go (None for ``udpin`` until a peer is pinned)."""
        return self._peer

    def read(self, timeout_s: float) -> bytes:
        if not self._open:
            time.sleep(max(0.0, timeout_s))
            return b""
        try:
            self._sock.settimeout(max(0.0, timeout_s))
            data, source = self._sock.recvfrom(_READ_SIZE)
        except (TimeoutError, BlockingIOError):
            return b""
        except OSError:
            # e.g. ECONNREFUSED: an ICMP "port unreachable" for an earlier datagram (udpout to
            # a peer that is not listening yet). The socket stays usable.
            self._errors += 1
            return b""
        self._last_source = source
        return data

    def write(self, data: bytes) -> bool:
        if not self._open:
            return False
        try:
            if self.endpoint.kind is LinkKind.UDP_OUT:
                self._sock.send(data)
            elif self._peer is None:
                return False
            else:
                self._sock.sendto(data, self._peer)
        except OSError:
            self._errors += 1
            return False
        return True

    def pin_peer(self, address: Any) -> None:
        if self.endpoint.kind is LinkKind.UDP_IN and address is not None:
            self._peer = address

    def reconnect(self) -> None:
        """UDP has no connection: loss is seen by the autopilot's heartbeat timeout."""

    def close(self) -> None:
        self._open = False
        self._sock.close()


class _StreamLink(abc.ABC):
    """Common reopen-with-back-off logic for TCP and serial."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self._errors = 0
        self._opens = 0
        self._closed_for_good = False
        self._next_attempt = 0.0
        self._backoff = Backoff()
        self._failing = False

    @property
    def errors(self) -> int:
        return self._errors

    @property
    def opens(self) -> int:
        return self._opens

    @property
    def last_source(self) -> Any:
        return None

    def pin_peer(self, address: Any) -> None:  # noqa: B027  (a deliberate no-op for streams)
        """Streams have one peer: nothing to pin."""

    def _failed(self, why: object = None) -> None:
        self._errors += 1
        self._drop()
        delay = self._backoff.next_delay()
        self._next_attempt = time.monotonic() + delay
        if not self._failing:  # once per burst: an unplugged port must not flood the journal
            self._failing = True
            log.warning(
                "MAVLink %s: %s; retrying every %.2g s or more until it opens",
                self._where(), why or "failed", delay,
            )  # fmt: skip

    def _opened(self) -> None:
        self._opens += 1
        self._backoff.reset()
        if self._failing:
            self._failing = False
            log.info("MAVLink %s: open again after %d error(s)", self._where(), self._errors)

    def _where(self) -> str:
        e = self.endpoint
        return e.device if e.device else f"{e.kind} {e.host}:{e.port}"

    def _wait_for_attempt(self, timeout_s: float) -> bool:
        """True if an open attempt is due now; else sleep (at most ``timeout_s``)."""
        if self._closed_for_good:
            time.sleep(max(0.0, timeout_s))
            return False
        wait = self._next_attempt - time.monotonic()
        if wait <= 0.0:
            return True
        time.sleep(max(0.0, min(timeout_s, wait)))
        return False

    def reconnect(self) -> None:
        if self._closed_for_good:
            return
        self._drop()
        self._next_attempt = 0.0

    def close(self) -> None:
        self._closed_for_good = True
        self._drop()

    @abc.abstractmethod
    def _drop(self) -> None:
        """Close the underlying stream (TCP socket or serial port) so it can be reopened."""


class TcpLink(_StreamLink):
    """A TCP client to ``host:port`` (e.g. ArduPilot SITL's ``tcp:127.0.0.1:5760``)."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._sock: socket.socket | None = None
        self._connecting = False

    @property
    def is_open(self) -> bool:
        return self._sock is not None and not self._connecting

    @property
    def local_address(self) -> Any:
        return self._sock.getsockname() if self._sock is not None else None

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._connecting = False

    def _start_connect(self) -> None:
        try:
            sock = socket.socket(_family(self.endpoint.host), socket.SOCK_STREAM)
        except OSError:
            self._failed()
            return
        sock.setblocking(False)
        rc = sock.connect_ex((self.endpoint.host, self.endpoint.port))
        self._sock = sock
        if rc == 0:
            self._connecting = False
            self._opened()
        elif rc in (errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
            self._connecting = True
        else:
            self._failed()

    def _finish_connect(self, timeout_s: float) -> bool:
        assert self._sock is not None
        _, writable, _ = select.select([], [self._sock], [], max(0.0, timeout_s))
        if not writable:
            return False
        err = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err != 0:
            self._failed()
            return False
        self._connecting = False
        self._opened()
        return True

    def read(self, timeout_s: float) -> bytes:
        start = time.monotonic()
        if self._sock is None:
            if not self._wait_for_attempt(timeout_s):
                return b""
            self._start_connect()
            if self._sock is None:
                return b""
        if self._connecting and not self._finish_connect(timeout_s):
            return b""
        sock = self._sock
        if sock is None:
            return b""
        remaining = max(0.0, timeout_s - (time.monotonic() - start))
        try:
            readable, _, _ = select.select([sock], [], [], remaining)
            if not readable:
                return b""
            data = sock.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self._failed()
            return b""
        if not data:  # orderly end of stream: the peer went away
            self._failed()
            return b""
        return data

    def write(self, data: bytes) -> bool:
        sock = self._sock
        if sock is None or self._connecting:
            return False
        try:
            sock.settimeout(0.1)
            sock.sendall(data)
        except OSError:
            self._failed()
            return False
        finally:
            if self._sock is not None:
                self._sock.setblocking(False)
        return True


class TcpServerLink:
    """``tcpin``: listen on ``host:port`` and talk to the newest client.

    A new connection replaces the current one (the autopilot reconnected, as pymavlink's
    ``tcpin`` takes it); :meth:`reconnect` drops the client and waits for the next one.
    """

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self._errors = 0
        self._opens = 0
        self._client: socket.socket | None = None
        self._closed = False
        try:
            self._server = socket.socket(_family(endpoint.host), socket.SOCK_STREAM)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._server.bind((endpoint.host, endpoint.port))
            self._server.listen(4)
            self._server.setblocking(False)
        except OSError as e:
            raise ConfigError(f"mavlink.connection: {endpoint}: {e}") from e

    @property
    def is_open(self) -> bool:
        return self._client is not None

    @property
    def local_address(self) -> Any:
        try:
            return self._server.getsockname()
        except OSError:
            return None

    @property
    def last_source(self) -> Any:
        return None

    @property
    def errors(self) -> int:
        return self._errors

    @property
    def opens(self) -> int:
        """Clients accepted so far."""
        return self._opens

    def _accept(self) -> None:
        try:
            conn, _ = self._server.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._errors += 1
            return
        self._drop()
        conn.setblocking(False)
        self._client = conn
        self._opens += 1

    def _drop(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = None

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            time.sleep(max(0.0, timeout_s))
            return b""
        watch = [self._server] if self._client is None else [self._server, self._client]
        try:
            readable, _, _ = select.select(watch, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            self._errors += 1
            return b""
        if self._server in readable:
            self._accept()
        client = self._client
        if client is None or client not in readable:
            return b""
        try:
            data = client.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self._errors += 1
            self._drop()
            return b""
        if not data:  # the client went away: wait for the next one
            self._drop()
        return data

    def write(self, data: bytes) -> bool:
        client = self._client
        if client is None:
            return False
        try:
            client.settimeout(0.1)
            client.sendall(data)
        except OSError:
            self._errors += 1
            self._drop()
            return False
        finally:
            if self._client is not None:
                self._client.setblocking(False)
        return True

    def pin_peer(self, address: Any) -> None:
        """One client at a time: nothing to pin."""

    def reconnect(self) -> None:
        """Drop a silent client (half-open); the next connection is taken."""
        self._drop()

    def close(self) -> None:
        self._closed = True
        self._drop()
        self._server.close()


class SerialLink(_StreamLink):
    """A serial port (or pyserial URL) at ``baudrate``, reopened after errors."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._port: Any = None

    @property
    def is_open(self) -> bool:
        return self._port is not None

    @property
    def local_address(self) -> Any:
        return self.endpoint.device

    def _drop(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # closing a dead port may fail in many ways; it is gone anyway
                self._errors += 1
        self._port = None

    def _open(self) -> None:
        import serial

        try:
            self._port = serial.serial_for_url(
                self.endpoint.device, baudrate=self.endpoint.baudrate, timeout=0, exclusive=None
            )
        except (serial.SerialException, ValueError, OSError) as e:
            self._failed(e)
            return
        self._opened()

    def read(self, timeout_s: float) -> bytes:
        import serial

        if self._port is None:
            if not self._wait_for_attempt(timeout_s):
                return b""
            self._open()
            if self._port is None:
                return b""
        try:
            self._port.timeout = max(0.0, timeout_s)
            first = self._port.read(1)
            if not first:
                return b""
            waiting = self._port.in_waiting
            rest = self._port.read(min(waiting, _READ_SIZE)) if waiting else b""
        except (serial.SerialException, OSError) as e:
            self._failed(e)
            return b""
        return bytes(first + rest)

    def write(self, data: bytes) -> bool:
        import serial

        if self._port is None:
            return False
        try:
            self._port.write(data)
        except (serial.SerialException, OSError) as e:
            self._failed(e)
            return False
        return True
