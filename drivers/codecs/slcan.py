"""SLCAN (Lawicel ASCII CAN): classic CAN frames as text lines over a serial line.

How a USB-CAN adapter speaks to its host, and how CAN crosses processes on a machine without
vcan (``companion play`` writes it onto a pty; python-can's ``slcan`` interface reads it). Pure:
frames and command lines in, bytes out.
"""

from __future__ import annotations

from drivers.frames import CanFrame


def slcan_encode(frame: CanFrame) -> bytes:
    """One classic CAN frame as an SLCAN line (``t``/``T``/``r``/``R`` ... ``\\r``).

    Raises ValueError for what SLCAN cannot carry: DLC or data over 8 bytes, an identifier
    out of range, an error frame.
    """
    if frame.is_error_frame:
        raise ValueError("SLCAN has no form for an error frame")
    dlc, data = frame.dlc, frame.data
    if not 0 <= dlc <= 8 or len(data) > 8:
        raise ValueError(f"SLCAN carries classic CAN only (DLC 0..8), got dlc={dlc}")
    ext = frame.is_extended_id
    limit = 0x1FFFFFFF if ext else 0x7FF
    if not 0 <= frame.arbitration_id <= limit:
        raise ValueError(f"identifier 0x{frame.arbitration_id:X} out of range")
    ident = f"{frame.arbitration_id:08X}" if ext else f"{frame.arbitration_id:03X}"
    if frame.is_remote_frame:
        return f"{'R' if ext else 'r'}{ident}{dlc}\r".encode("ascii")
    return f"{'T' if ext else 't'}{ident}{len(data)}{data.hex().upper()}\r".encode("ascii")


def slcan_reply(command: bytes) -> bytes:
    """What an SLCAN adapter answers to one host command (without its ``\\r``).

    Set-up commands (open, close, bit rate, filters, time stamps) are acknowledged with
    ``\\r``; a frame the host asks to transmit with ``z``/``Z`` (a bench adapter discards it:
    the recording is the only talker); version and serial-number queries get a plausible
    answer; anything else BEL (the protocol's "error").
    """
    if not command:
        return b""
    head = command[:1]
    if head in (b"t", b"r"):
        return b"z\r"
    if head in (b"T", b"R"):
        return b"Z\r"
    if head == b"V":
        return b"V0101\r"
    if head == b"v":
        return b"v0101\r"
    if head == b"N":
        return b"NPLAY\r"
    if head in (b"O", b"C", b"L", b"S", b"s", b"Z", b"M", b"m", b"F", b"Y", b"W", b"X", b"U"):
        return b"\r"
    return b"\a"


class SlcanDevice:
    """The adapter side of an SLCAN line: splits the host's bytes into commands, answers each."""

    def __init__(self) -> None:
        self._pending = b""

    def feed(self, data: bytes) -> bytes:
        """Bytes from the host in; the replies to every complete command out."""
        self._pending += data
        out = []
        while True:
            cut = self._pending.find(b"\r")
            if cut < 0:
                break
            command, self._pending = self._pending[:cut], self._pending[cut + 1 :]
            out.append(slcan_reply(command.strip(b"\n")))
        self._pending = self._pending[-64:]
        return b"".join(out)
