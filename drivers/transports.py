"""Transports move bytes or CAN frames and translate OS errors into ours. Nothing else.

Backends are found by name (``type`` in the config) in :data:`TRANSPORTS`. Each read blocks
for at most ``timeout_s`` (no busy polling) and returns what arrived: an empty result means
the timeout passed with no data; a dead device raises :class:`TransportError`.
"""

from __future__ import annotations

import socket
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from drivers.codecs.base import check_options
from drivers.errors import ConfigError, TransportClosed, TransportError, TransportTimeout


class ByteTransport(Protocol):
    """A byte stream (serial port, pty, UDP socket)."""

    def read(self, timeout_s: float) -> bytes:
        """Bytes received within ``timeout_s`` (b"" if none); TransportError if the link died."""
        ...

    def write(self, data: bytes) -> None:
        """Send bytes (used by ``companion play`` and tests)."""
        ...

    def close(self) -> None: ...


class CanTransport(Protocol):
    """A CAN bus through python-can."""

    def recv(self, timeout_s: float) -> Any | None:
        """One ``can.Message`` (timestamp replaced by host monotonic time) or None on timeout."""
        ...

    def send(self, msg: Any) -> None: ...

    def close(self) -> None: ...


class SerialTransport:
    """A serial port or pyserial URL (``/dev/ttyUSB0``, ``loop://``, ``socket://host:port``)."""

    OPTIONS = frozenset(
        {
            "type",
            "port",
            "baudrate",
            "bytesize",
            "parity",
            "stopbits",
            "rtscts",
            "xonxoff",
            "read_size",
            "write_timeout_s",
        }
    )

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        *,
        bytesize: int = 8,
        parity: str = "N",
        stopbits: float = 1,
        rtscts: bool = False,
        xonxoff: bool = False,
        read_size: int = 4096,
        write_timeout_s: float | None = None,
    ) -> None:
        import serial

        try:
            self._port = serial.serial_for_url(
                port,
                baudrate=baudrate,
                bytesize=bytesize,
                parity=parity,
                stopbits=stopbits,
                rtscts=rtscts,
                xonxoff=xonxoff,
                timeout=0.1,
                write_timeout=write_timeout_s,
                exclusive=None,
            )
        except (serial.SerialException, ValueError, OSError) as e:
            raise TransportError(f"serial {port}: {e}") from e
        self._serial_exc = serial.SerialException
        self._write_timeout_exc = serial.SerialTimeoutException
        self._read_size = read_size
        self.port = port

    def read(self, timeout_s: float) -> bytes:
        try:
            self._port.timeout = timeout_s
            first = self._port.read(1)
            if not first:
                return b""
            waiting = self._port.in_waiting
            rest = self._port.read(min(waiting, self._read_size)) if waiting else b""
            return bytes(first + rest)
        except (self._serial_exc, OSError) as e:
            raise TransportError(f"serial {self.port}: {e}") from e

    def write(self, data: bytes) -> None:
        """Write all bytes; TransportTimeout if ``write_timeout_s`` passed (nobody reading)."""
        try:
            self._port.write(data)
            self._port.flush()
        except self._write_timeout_exc as e:
            raise TransportTimeout(f"serial {self.port}: write timed out") from e
        except (self._serial_exc, OSError) as e:
            raise TransportError(f"serial {self.port}: {e}") from e

    def close(self) -> None:
        self._port.close()


class UdpTransport:
    """Receive datagrams on a bound UDP socket; each datagram is one chunk."""

    OPTIONS = frozenset({"type", "host", "port", "send_to_host", "send_to_port"})

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        send_to_host: str | None = None,
        send_to_port: int | None = None,
    ) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            self._sock = socket.socket(family, socket.SOCK_DGRAM)
            self._sock.bind((host, port))
        except OSError as e:
            raise TransportError(f"udp {host}:{port}: {e}") from e
        self.address = self._sock.getsockname()
        self._dest = (send_to_host, send_to_port) if send_to_host and send_to_port else None

    def read(self, timeout_s: float) -> bytes:
        self._sock.settimeout(timeout_s)
        try:
            data, _ = self._sock.recvfrom(65535)
        except TimeoutError:
            return b""
        except OSError as e:
            raise TransportError(f"udp {self.address}: {e}") from e
        return data

    def write(self, data: bytes) -> None:
        if self._dest is None:
            raise TransportError("udp: no send_to_host/send_to_port configured")
        try:
            self._sock.sendto(data, self._dest)
        except OSError as e:
            raise TransportError(f"udp -> {self._dest}: {e}") from e

    def close(self) -> None:
        self._sock.close()


class PythonCanTransport:
    """Any python-can interface (socketcan, slcan, pcan, virtual, ...)."""

    def __init__(
        self, interface: str, channel: str, clock: Callable[[], float], **kwargs: Any
    ) -> None:
        import can

        if interface == "udp_multicast":
            raise ConfigError(
                "transport can: interface 'udp_multicast' is not allowed "
                "(it sends to a multicast group); use socketcan, slcan or virtual"
            )
        try:
            self._bus = can.Bus(interface=interface, channel=channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise TransportError(f"can {interface}:{channel}: {e}") from e
        self._can_error = can.CanError
        self._clock = clock
        self.channel = channel

    def recv(self, timeout_s: float) -> Any | None:
        try:
            msg = self._bus.recv(timeout=timeout_s)
        except (self._can_error, OSError) as e:
            raise TransportError(f"can {self.channel}: {e}") from e
        if msg is None:
            return None
        # One clock for every source: the host's monotonic time at reception.
        msg.timestamp = self._clock()
        if msg.channel is None:
            msg.channel = self.channel
        return msg

    def send(self, msg: Any) -> None:
        try:
            self._bus.send(msg)
        except (self._can_error, OSError) as e:
            raise TransportError(f"can {self.channel}: {e}") from e

    def close(self) -> None:
        self._bus.shutdown()


def validate_transport(source_kind: str, cfg: Mapping[str, Any]) -> None:
    """Check a transport table without opening anything (ConfigError naming the key)."""
    kind = cfg.get("type")
    if kind is None:
        raise ConfigError("transport: 'type' is required (serial, udp or can)")
    if source_kind == "can":
        if kind != "can":
            raise ConfigError(f"transport: a CAN source needs type = 'can', got {kind!r}")
        if "interface" not in cfg or "channel" not in cfg:
            raise ConfigError("transport can: 'interface' and 'channel' are required")
        if cfg["interface"] == "udp_multicast":
            raise ConfigError(
                "transport can: interface 'udp_multicast' is not allowed "
                "(it sends to a multicast group); use socketcan, slcan or virtual"
            )
        return
    if kind == "serial":
        check_options("transport serial", cfg, set(SerialTransport.OPTIONS))
        if "port" not in cfg:
            raise ConfigError("transport serial: 'port' is required")
    elif kind == "udp":
        check_options("transport udp", cfg, set(UdpTransport.OPTIONS))
    else:
        raise ConfigError(f"transport: unknown type {kind!r} for a byte source; use serial or udp")


def open_byte_transport(cfg: Mapping[str, Any]) -> ByteTransport:
    """Open the byte transport a config table describes (``type = "serial" | "udp"``)."""
    validate_transport("bytes", cfg)
    opts = {k: v for k, v in cfg.items() if k != "type"}
    if cfg["type"] == "serial":
        return SerialTransport(**opts)
    return UdpTransport(**opts)


def open_can_transport(cfg: Mapping[str, Any], clock: Callable[[], float]) -> CanTransport:
    """Open a python-can bus (``type = "can"``, ``interface``, ``channel``, extra kwargs)."""
    validate_transport("can", cfg)
    extra = {k: v for k, v in cfg.items() if k not in ("type", "interface", "channel")}
    return PythonCanTransport(str(cfg["interface"]), str(cfg["channel"]), clock, **extra)


__all__ = [
    "ByteTransport",
    "CanTransport",
    "PythonCanTransport",
    "SerialTransport",
    "TransportClosed",
    "UdpTransport",
    "open_byte_transport",
    "open_can_transport",
    "validate_transport",
]
