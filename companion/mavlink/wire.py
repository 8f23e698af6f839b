"""The pymavlink ``MAVLink`` object of one link: built, signed and reset in one place.

pymavlink's parser keeps a partial packet across ``parse_buffer`` calls. On a datagram link a
datagram that ends inside a packet must not let that torn packet swallow the start of the next
datagram, so the adapter drops it. pymavlink has no public call for that: the state lives in
the private fields ``buf``, ``buf_index`` and ``expected_length`` of the generated dialect's
``MAVLink`` class. :func:`drop_partial_packet` is the only code that writes them, and
:func:`new_mavlink` checks at start-up that the installed pymavlink has them (a clear
ConfigError naming the version, instead of an AttributeError on the first torn datagram).
Checked against :data:`PYMAVLINK_CHECKED`; ``pyproject.toml`` asks for pymavlink>=2.4.40.
"""

from __future__ import annotations

import importlib.metadata
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from drivers.errors import ConfigError

#: The pymavlink release whose parser fields :func:`drop_partial_packet` was checked against.
PYMAVLINK_CHECKED = "2.4.50"
#: The private parser state :func:`drop_partial_packet` resets, with the type each must have.
PARSER_FIELDS: dict[str, type] = {"buf": bytearray, "buf_index": int, "expected_length": int}
#: Unix time of the MAVLink signing epoch (2015-01-01).
_SIGNING_EPOCH_UNIX_S = 1420070400
#: What ``signing_accept_unsigned`` lets through unsigned: exactly ArduPilot's own list
#: (GCS_Signing.cpp, accept_unsigned_callback): RADIO_STATUS and RADIO, which SiK telemetry
#: radios inject and cannot sign. The adapter uses neither; every other message must be signed.
UNSIGNED_ACCEPTED = frozenset({mav2.MAVLINK_MSG_ID_RADIO_STATUS, mav2.MAVLINK_MSG_ID_RADIO})


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp: 10-microsecond ticks since 2015-01-01 00:00:00 UTC."""
    return max(0, int((unix_s - _SIGNING_EPOCH_UNIX_S) * 100_000))


def pymavlink_version() -> str:
    """The installed pymavlink's version ("unknown" when its metadata is missing)."""
    try:
        return importlib.metadata.version("pymavlink")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def check_parser(mav: Any) -> None:
    """ConfigError unless ``mav`` has the private parser fields :func:`drop_partial_packet`
    writes, with their types (a pymavlink whose parser changed shape)."""
    wrong = [
        name
        for name, kind in PARSER_FIELDS.items()
        if not isinstance(getattr(mav, name, None), kind)
    ]
    if wrong or not callable(getattr(mav, "buf_len", None)):
        raise ConfigError(
            f"pymavlink {pymavlink_version()}: its MAVLink parser has no "
            f"{', '.join(wrong) or 'buf_len()'} of the expected type (the adapter resets them "
            f"to drop a torn datagram; checked with pymavlink {PYMAVLINK_CHECKED}): install a "
            "pymavlink release with that parser"
        )


def drop_partial_packet(mav: Any) -> None:
    """Forget the partial packet ``mav``'s parser holds (the state of a fresh parser)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mav2.HEADER_LEN_V1 + 2


def _accept_unsigned(mav: Any, msg_id: int) -> bool:
    """pymavlink's allow_unsigned_callback: only the messages ArduPilot itself accepts."""
    return msg_id in UNSIGNED_ACCEPTED


def new_mavlink(
    sink: Any,
    system_id: int,
    component_id: int,
    *,
    signing_key: bytes | None = None,
    signing_link_id: int = 0,
    accept_unsigned: bool = False,
    wall_clock: Callable[[], float] = time.time,
) -> Any:
    """A robust-parsing MAVLink 2 object writing packed packets to ``sink.write``; signing
    outgoing packets and checking incoming ones when ``signing_key`` is given (its timestamp
    starts at ``wall_clock()``, Unix seconds). ConfigError
    when the installed pymavlink's parser is not the shape :func:`drop_partial_packet` needs."""
    mav = mav2.MAVLink(sink, srcSystem=system_id, srcComponent=component_id)
    check_parser(mav)
    mav.robust_parsing = True
    if signing_key is not None:
        s = mav.signing
        s.secret_key = signing_key
        s.sign_outgoing = True
        s.link_id = signing_link_id
        s.timestamp = signing_timestamp(wall_clock())
        if accept_unsigned:
            s.allow_unsigned_callback = _accept_unsigned
    return mav
