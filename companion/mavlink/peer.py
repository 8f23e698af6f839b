"""The peer guard: who may change the adapter's state, as pure decisions (no socket).

Only the configured autopilot (system *and* component id) counts; our own ids coming back are
echoes, any other sender is foreign, and a HEARTBEAT with ``MAV_AUTOPILOT_INVALID`` is not an
autopilot whatever its ids say. All of these are counted and ignored (the adapter still logs
their packets in the tlog).

On a datagram link (UDP) the autopilot is also *pinned* to an address: the first one whose
HEARTBEAT carries its ids (:attr:`Verdict.PIN`: the adapter then replies there). Messages with
the autopilot's ids before that heartbeat are ignored. Any other address claiming those ids is
an impostor (:attr:`Verdict.IMPOSTOR`): ignored and counted per address (at most
:data:`MAX_IMPOSTOR_ADDRESSES`, the rest under "other"), and reported once per address per
:data:`IMPOSTOR_REPORT_S`, and in all at most once per :data:`IMPOSTOR_REPORT_ANY_S`. The pin
is released only by :meth:`PeerGuard.link_lost` (the autopilot may come back from another
port). MAVLink 2 signing is what makes a shared network safe: pinning only keeps a second
sender out while the real autopilot talks; with signing on, a packet whose signature failed is
rejected even where ``signing_accept_unsigned`` let pymavlink pass it.

The cheap path: an unsigned HEARTBEAT datagram from the pinned autopilot, byte for byte the
last one fully handled (sequence number and CRC aside) and with a valid CRC, is recognised
from its bytes (:meth:`PeerGuard.repeated_heartbeat`), so a heartbeat flood costs the reads
and little more.
"""

from __future__ import annotations

import enum
from collections import Counter
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

#: Distinct impostor addresses counted one by one; more are counted under "other".
MAX_IMPOSTOR_ADDRESSES = 64
#: An impostor address is reported (event, STATUSTEXT) at most this often ...
IMPOSTOR_REPORT_S = 60.0
#: ... and impostors at most this often in all, new addresses included.
IMPOSTOR_REPORT_ANY_S = 5.0
#: A MAVLink 2 HEARTBEAT datagram, unsigned: 10 header + 9 payload + 2 CRC bytes.
HEARTBEAT_LEN = 21
_HB_CRC_EXTRA = bytes([mav2.MAVLink_heartbeat_message.crc_extra])


class Verdict(enum.Enum):
    """What to do with one message (:meth:`PeerGuard.admit`)."""

    ACCEPT = "accept"  # the autopilot's
    PIN = "pin"  # the autopilot's first heartbeat on a datagram link: pin its address
    OWN_ECHO = "own_echo"  # our own ids
    FOREIGN = "foreign"  # another system, a non-autopilot, or before the pinning heartbeat
    IMPOSTOR = "impostor"  # the autopilot's ids from another address than the pinned one


@dataclass(frozen=True, slots=True)
class Admission:
    """A :class:`Verdict`, and for an impostor the text to report now (None: not now)."""

    verdict: Verdict
    report: str | None = None


_ACCEPT = Admission(Verdict.ACCEPT)
_PIN = Admission(Verdict.PIN)
_OWN = Admission(Verdict.OWN_ECHO)
_FOREIGN = Admission(Verdict.FOREIGN)
_IMPOSTOR = Admission(Verdict.IMPOSTOR)


def address(source: Any) -> str:
    """A datagram sender as ``host:port`` (``[host]:port`` for IPv6)."""
    if isinstance(source, tuple) and len(source) >= 2:
        host, port = source[0], source[1]
        return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"
    return str(source)


class PeerGuard:
    """See the module doc. ``own``: our (system, component) ids; ``autopilot``: the
    autopilot's; ``datagrams``: the link is UDP (senders have addresses, pinning applies);
    ``signing``: the link is signed."""

    def __init__(
        self,
        own: tuple[int, int],
        autopilot: tuple[int, int],
        *,
        datagrams: bool,
        signing: bool,
    ) -> None:
        self._own = own
        self._autopilot = autopilot
        self._datagrams = datagrams
        self._signing = signing
        self._pin: Any = None
        self._impostors: Counter[str] = Counter()
        self._impostor_told: dict[str, float] = {}
        self._impostor_any_at: float | None = None
        self._hb_bytes: bytes | None = None
        self.ignored_foreign = 0
        self.own_echoes = 0
        self.bad_data = 0
        self.signature_rejected = 0

    # ------------------------------------------------------------------ packets

    def unreadable(self, reason: str) -> None:
        """A BAD_DATA from the parser: a failed signature or other bad data, counted."""
        if "signature" in reason.lower():
            self.signature_rejected += 1
        else:
            self.bad_data += 1

    def count_bad_data(self) -> None:
        """Input that parsed but cannot be used (a torn datagram, an impossible origin)."""
        self.bad_data += 1

    def signature_ok(self, marked_signed: bool, verified: bool) -> bool:
        """False (counted) for a packet marked signed whose signature failed, on a signed link
        (pymavlink passes it when ``signing_accept_unsigned`` is on)."""
        if self._signing and marked_signed and not verified:
            self.signature_rejected += 1
            return False
        return True

    # ------------------------------------------------------------------ senders

    @property
    def pinned(self) -> Any:
        """The autopilot's address (datagram links, once it sent a heartbeat), else None."""
        return self._pin

    def admit(
        self,
        kind: str,
        src: tuple[int, int],
        source: Any,
        now: float,
        *,
        autopilot_type: int | None = None,
    ) -> Admission:
        """The verdict on a message of type ``kind`` from ids ``src`` sent from ``source`` (a
        datagram's address, None on a stream); ``autopilot_type``: a HEARTBEAT's
        ``autopilot`` field."""
        if src == self._own:
            self.own_echoes += 1
            return _OWN
        if src != self._autopilot:
            self.ignored_foreign += 1
            return _FOREIGN
        if kind == "HEARTBEAT" and autopilot_type == mav2.MAV_AUTOPILOT_INVALID:
            self.ignored_foreign += 1  # not an autopilot, whatever its ids say
            return _FOREIGN
        if self._datagrams and source is not None:
            if self._pin is None:
                if kind != "HEARTBEAT":
                    self.ignored_foreign += 1  # the autopilot is known by its heartbeat
                    return _FOREIGN
                self._pin = source
                return _PIN
            if source != self._pin:
                return self._impostor(source, kind, now)
        return _ACCEPT

    def _impostor(self, source: Any, kind: str, now: float) -> Admission:
        addr = address(source)
        if addr not in self._impostors and len(self._impostors) >= MAX_IMPOSTOR_ADDRESSES:
            addr = "other"  # a spoofer cycling source ports cannot grow this without bound
        self._impostors[addr] += 1
        told = self._impostor_told.get(addr)
        if told is not None and now - told < IMPOSTOR_REPORT_S:
            return _IMPOSTOR
        any_at = self._impostor_any_at
        if any_at is not None and now - any_at < IMPOSTOR_REPORT_ANY_S:
            return _IMPOSTOR  # reported later: its next packet after the pause
        self._impostor_told[addr] = self._impostor_any_at = now
        ap_sys, ap_comp = self._autopilot
        others = len(self._impostors) - 1
        text = (
            f"MAVLink impostor: {addr} claims autopilot {ap_sys}/{ap_comp} "
            f"({self._impostors[addr]} packets, last {kind}"
            + (f"; {others} other addresses" if others else "")
            + f"); ignored, the autopilot is {address(self._pin)}"
        )
        return Admission(Verdict.IMPOSTOR, text)

    @property
    def impostors(self) -> Counter[str]:
        """Packets per impostor address."""
        return self._impostors

    def link_lost(self) -> None:
        """The autopilot went silent: release the pin (it may come back from another
        address, a router restarted) and forget its heartbeat's bytes."""
        self._pin = None
        self._hb_bytes = None

    # ------------------------------------------------------------------ the cheap path

    def remember_heartbeat(self, data: bytes, messages: int, link_up: bool) -> None:
        """The autopilot's HEARTBEAT was fully handled from datagram ``data`` (holding
        ``messages`` messages): it becomes the cheap path's reference when it is the only
        message, unsigned, on an unsigned datagram link that is up."""
        if (
            self._datagrams
            and not self._signing
            and messages == 1
            and len(data) == HEARTBEAT_LEN
            and link_up
        ):
            self._hb_bytes = bytes(data[1:3] + data[5:19])

    def repeated_heartbeat(self, data: bytes, source: Any) -> bool:
        """``data`` is one unsigned HEARTBEAT datagram from the pinned autopilot, byte for
        byte the last one handled (sequence number and CRC aside), with a valid CRC."""
        sig = self._hb_bytes
        if (
            sig is None
            or len(data) != HEARTBEAT_LEN
            or data[1:3] + data[5:19] != sig
            or data[0] != mav2.PROTOCOL_MARKER_V2
            or source != self._pin
        ):
            return False
        crc = mav2.x25crc(data[1:19])
        crc.accumulate(_HB_CRC_EXTRA)
        return bool(crc.crc == data[19] | data[20] << 8)
