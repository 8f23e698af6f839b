"""Serial ports and pyserial URLs (``/dev/ttyUSB0``, a pty slave, ``loop://``, ``socket://``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.errors import TransportTimeout
from drivers.frames import Received
from drivers.options import opt
from drivers.transports.base import Backoff, Transport


@dataclass(frozen=True)
class SerialOptions:
    """``transport = { type = "serial", port = "/dev/ttyUSB0", baudrate = 115200, ... }``."""

    port: str = opt()
    baudrate: int = opt(115200, lo=1)
    bytesize: int = opt(8, choices=(5, 6, 7, 8))
    parity: str = opt("N", choices=("N", "E", "O", "M", "S"))
    stopbits: float = opt(1.0, choices=(1.0, 1.5, 2.0))
    rtscts: bool = False
    xonxoff: bool = False
    read_size: int = opt(4096, lo=1)
    write_timeout_s: float | None = opt(None, lo=0.0)


class SerialTransport(Transport):
    """A serial port. A device that goes away is reopened with back-off (USB re-plugged)."""

    kind = "bytes"
    Options = SerialOptions

    def __init__(
        self,
        source: str,
        options: SerialOptions,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        super().__init__(source, clock=clock, backoff=backoff)
        self.options = options
        self._port: Any = None
        self._timeout: float | None = None

    def describe(self) -> str:
        return f"serial {self.options.port}"

    def _open(self) -> None:
        import serial

        o = self.options
        self._port = serial.serial_for_url(
            o.port,
            baudrate=o.baudrate,
            bytesize=o.bytesize,
            parity=o.parity,
            stopbits=o.stopbits,
            rtscts=o.rtscts,
            xonxoff=o.xonxoff,
            timeout=0.1,
            write_timeout=o.write_timeout_s,
            exclusive=None,
        )
        self._timeout = 0.1

    def _read(self, timeout_s: float) -> Received | None:
        port = self._port
        if timeout_s != self._timeout:  # a port reconfiguration: only when it changes
            port.timeout = timeout_s
            self._timeout = timeout_s
        first = port.read(1)
        if not first:
            return None
        waiting = port.in_waiting
        data = first + port.read(min(waiting, self.options.read_size)) if waiting else first
        return self._received(bytes(data))

    def _write(self, data: bytes) -> int:
        import serial

        try:
            self._port.write(data)
            self._port.flush()
        except serial.SerialTimeoutException as e:
            raise TransportTimeout(f"{self.describe()}: write timed out (nobody reading)") from e
        return 0

    def _close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            port.close()
