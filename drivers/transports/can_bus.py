"""CAN through python-can (socketcan, slcan, pcan, virtual, ...): frames on the host clock."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import ConfigError
from drivers.frames import CanFrame, Received
from drivers.options import opt
from drivers.transports.base import Backoff, Transport

#: Interfaces that send to other hosts by design: never allowed (tests, demos and the
#: bench stay on the loopback; a vehicle's CAN bus is socketcan or a USB adapter).
FORBIDDEN_INTERFACES = frozenset({"udp_multicast"})


def known_interfaces() -> frozenset[str]:
    """python-can's interface names this bridge accepts (imports python-can)."""
    from can.interfaces import VALID_INTERFACES

    return frozenset(VALID_INTERFACES) - FORBIDDEN_INTERFACES


@dataclass(frozen=True)
class CanOptions:
    """``transport = { type = "can", interface = "socketcan", channel = "can0" }``.

    ``bitrate``, ``tty_baudrate`` (slcan), ``receive_own_messages`` and ``sleep_after_open``
    (slcan) are passed to ``can.Bus`` when given; ``options`` holds any other keyword an
    interface takes.
    """

    interface: str = opt()
    channel: str = opt()
    bitrate: int | None = opt(None, lo=1)
    tty_baudrate: int | None = opt(None, lo=1)
    receive_own_messages: bool | None = None
    sleep_after_open: float | None = opt(None, lo=0.0)
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.interface in FORBIDDEN_INTERFACES:
            raise ConfigError(
                f"interface {self.interface!r} is not allowed (it sends to a multicast group); "
                "use socketcan, slcan or virtual"
            )
        known = known_interfaces()
        if self.interface not in known:
            raise ConfigError(
                f"interface {self.interface!r} is not a python-can interface; "
                f"known: {', '.join(sorted(known))}"
            )

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` beyond interface and channel."""
        out = {
            k: getattr(self, k)
            for k in ("bitrate", "tty_baudrate", "receive_own_messages", "sleep_after_open")
            if getattr(self, k) is not None
        }
        return {**out, **dict(self.options)}


class PythonCanTransport(Transport):
    """Any python-can bus. Each received message is stamped with the host monotonic time
    (one clock for every source) and handed on as a :class:`~drivers.frames.CanFrame`."""

    kind = "can"
    Options = CanOptions
    #: python-can's text backends (slcan, ...) parse each line with int()/fromhex() and raise
    #: these on a malformed one, after dropping it from their buffer: one lost frame, counted,
    #: while the bus itself is fine (no reopen, which would cost every frame of the back-off).
    DATA_ERRORS = (ValueError, IndexError)

    def __init__(
        self,
        source: str,
        options: CanOptions,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        super().__init__(source, clock=clock, backoff=backoff)
        self.options = options
        self._bus: Any = None

    def describe(self) -> str:
        return f"can {self.options.interface}:{self.options.channel}"

    @property
    def can_filters(self) -> Any:
        """The bus's filters (None: every frame)."""
        return None if self._bus is None else self._bus.filters

    def _open(self) -> None:
        import can

        o = self.options
        try:
            self._bus = can.Bus(interface=o.interface, channel=o.channel, **o.bus_kwargs())
        except (can.CanInterfaceNotImplementedError, TypeError) as e:
            raise ConfigError(f"{self.describe()}: {e}") from e

    def _read(self, timeout_s: float) -> Received | None:
        msg = self._bus.recv(timeout=timeout_s)
        if msg is None:
            return None
        t = self.clock()
        frame = CanFrame(
            t,
            int(msg.arbitration_id),
            bool(msg.is_extended_id),
            bool(msg.is_remote_frame),
            bool(msg.is_error_frame),
            int(msg.dlc),
            bytes(msg.data),
            str(msg.channel) if msg.channel is not None else self.options.channel,
        )
        return Received(self.source, t, b"", frame)

    def _send(self, frame: CanFrame) -> None:
        import can

        self._bus.send(
            can.Message(
                arbitration_id=frame.arbitration_id,
                is_extended_id=frame.is_extended_id,
                is_remote_frame=frame.is_remote_frame,
                is_error_frame=frame.is_error_frame,
                dlc=frame.dlc,
                data=frame.data,
            )
        )

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()
