"""MAVLink 2 framing with :mod:`struct` for the two messages the service sends every tick.

Why: building a pymavlink message object (an attribute per field, a header object, a
``bytearray`` grown three times) cost more than the rest of the MAVLink path in the tick
profile (``docs/benchmarks.md``, "Where a tick's time goes"). Here a message is its layout
(:class:`Layout`: id, CRC_EXTRA and the payload's wire-order ``struct`` format, taken once from
the generated dialect so that it cannot drift from pymavlink's) and its values in wire order
(:class:`Packed`); :func:`frame_v2` turns them into the packet pymavlink's ``MAVLink.send``
would write: the payload with its trailing zero bytes cut (keeping one), the MAVLink 2 header
(0xFD, length, incompat/compat flags 0, sequence, system, component, 24-bit id), and the
CRC-16/MCRF4XX of everything after the magic byte plus the message's CRC_EXTRA. Unsigned only:
with signing on, the adapter sends :meth:`Packed.to_message` through pymavlink. Pure: no I/O,
no clock; the caller owns the sequence number. Byte-equality with pymavlink is a property test
(``tests/companion/mavlink/test_mavlink_packer.py``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

_fast_mcrf4xx: Callable[[bytes, int], int] | None
try:  # the C CRC pymavlink itself uses (one of its dependencies)
    from fastcrc.crc16 import mcrf4xx as _fast_mcrf4xx
except ImportError:  # pragma: no cover - pymavlink installs fastcrc
    _fast_mcrf4xx = None

#: MAVLink 2 start-of-frame byte.
MAGIC_V2 = 0xFD
#: magic, length, incompat flags, compat flags, seq, system, component, id (low 16, high 8).
_HEADER = struct.Struct("<BBBBBBBHB")


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _crc_table()


def crc16_mcrf4xx_py(data: bytes | bytearray, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (reflected 0x1021, init 0xFFFF, no final xor) in Python: the fallback
    when fastcrc is missing, and the reference its use is tested against."""
    table = _TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


def crc16_mcrf4xx(data: bytes | bytearray, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX of ``data`` continuing from ``crc`` (MAVLink's X.25 checksum)."""
    if _fast_mcrf4xx is not None:
        return int(_fast_mcrf4xx(bytes(data), crc))
    return crc16_mcrf4xx_py(data, crc)  # pragma: no cover - pymavlink installs fastcrc


@dataclass(frozen=True, slots=True)
class Layout:
    """One message's wire layout: ``name`` (pymavlink's ``get_type()``), ``msg_id``,
    ``crc_extra``, the payload ``struct`` in wire order, and ``groups``: (field name, array
    length or 0) in wire order, to rebuild the pymavlink message."""

    name: str
    msg_id: int
    crc_extra: int
    payload: struct.Struct
    groups: tuple[tuple[str, int], ...]
    message_class: Any

    @classmethod
    def of(cls, message_class: Any) -> Layout:
        """The layout of a generated dialect class (its id, CRC_EXTRA and wire format)."""
        c = message_class
        arrays = dict(zip(c.fieldnames, c.array_lengths, strict=True))
        groups = tuple((n, int(arrays[n])) for n in c.ordered_fieldnames)
        return cls(c.msgname, int(c.id), int(c.crc_extra), c.unpacker, groups, c)

    def to_message(self, values: Sequence[Any]) -> Any:
        """The pymavlink message holding ``values`` (wire order, arrays flattened)."""
        kw: dict[str, Any] = {}
        i = 0
        for name, length in self.groups:
            if length:
                kw[name] = list(values[i : i + length])
                i += length
            else:
                kw[name] = values[i]
                i += 1
        return self.message_class(**kw)


GPS_INPUT = Layout.of(mav2.MAVLink_gps_input_message)
VISION_POSITION_ESTIMATE = Layout.of(mav2.MAVLink_vision_position_estimate_message)


class Packed:
    """A message for :func:`frame_v2`: its :class:`Layout` and its values in wire order.

    ``get_type()`` is the message name (as pymavlink's); any other attribute (``lat``,
    ``covariance``) is read from :meth:`to_message`, for tests and logs, not the hot path.
    """

    __slots__ = ("layout", "values")

    def __init__(self, layout: Layout, values: tuple[Any, ...]) -> None:
        self.layout = layout
        self.values = values

    def get_type(self) -> str:
        """The message name, e.g. ``GPS_INPUT``."""
        return self.layout.name

    def to_message(self) -> Any:
        """The equivalent pymavlink message object."""
        return self.layout.to_message(self.values)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.to_message(), name)


def frame_v2(msg: Packed, seq: int, system_id: int, component_id: int) -> bytes:
    """The unsigned MAVLink 2 packet of ``msg`` with sequence number ``seq`` (0..255), as
    pymavlink's ``MAVLink.send`` writes it. struct.error for a value its field cannot hold."""
    lay = msg.layout
    payload = lay.payload.pack(*msg.values)
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:
        n -= 1
    if n != len(payload):
        payload = payload[:n]
    mid = lay.msg_id
    head = _HEADER.pack(MAGIC_V2, n, 0, 0, seq, system_id, component_id, mid & 0xFFFF, mid >> 16)
    body = head[1:] + payload
    crc = crc16_mcrf4xx(body + bytes((lay.crc_extra,)))
    return b"\xfd" + body + crc.to_bytes(2, "little")
