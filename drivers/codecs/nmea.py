"""NMEA-0183 sentence helpers shared by the line-oriented codecs (GGA, VectorNav, USBL).

A sentence is ``$<address>,<f1>,<f2>,...*HH`` where ``HH`` is the 8-bit XOR of every byte
between ``$`` and ``*`` as two hex digits. The framer (:class:`drivers.codecs.framing.LineFramer`)
has already removed the line ending; these helpers take one line without it.

Public API (kept small on purpose, other codecs import it):

* :func:`split_sentence` -- verify and split a standard NMEA sentence into address and fields.
* :func:`split_checksum` / :func:`split_body` / :func:`is_hex` -- the halves of it, for
  dialects with their own checksum rules (VectorNav ``*hhhh`` / ``*XX``).
* :func:`build_sentence` -- the inverse: body to ``$body*HH\\r\\n``.
* :func:`parse_decimal` -- a strict fixed-point number field.
* :func:`hhmmss_to_seconds` / :func:`seconds_to_hhmmss` -- UTC time of day fields.
* :func:`restamp_time_of_day` -- the same sentence with another time of day (``companion
  play`` moves recorded UTC stamps to the playback time with it).
* :func:`decode_lines` -- turn framer output into frames and counted rejections.

Every parse function raises only :class:`drivers.errors.ParseError` subclasses, each with
``raw`` set to the whole line so a rejection keeps the exact bytes.

Why our own helpers rather than pynmea2: the sentences we need are mostly proprietary
($PSIMSSB, $PSONLLD, VectorNav's ``*hhhh`` CRC and ``*XX``) and need byte-exact encoders for
the simulator and round-trip tests; we need every failure as a typed, counted rejection with
its raw bytes (pynmea2 raises generic errors and parses leniently); and pynmea2 has had no
release since 2023. What we need of NMEA-0183 itself is this small module.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator

from drivers.codecs.base import rejection_from
from drivers.codecs.framing import Discard, Line, nmea_xor
from drivers.errors import (
    ChecksumError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
)
from drivers.frames import Frame, Rejection, RejectReason

_HEX = frozenset(b"0123456789abcdefABCDEF")
_HEX_BYTES = b"0123456789abcdefABCDEF"
_DECIMAL_CHARS = "0123456789+-."
_ADDRESS = re.compile(r"[A-Z0-9]{1,16}")
_DECIMAL = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)")
_NON_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_HHMMSS = re.compile(r"(\d{2})(\d{2})(\d{2}(?:\.\d+)?)")

SECONDS_PER_DAY = 86400.0


def split_checksum(line: bytes) -> tuple[bytes, bytes | None]:
    """Split ``$body*cs`` into ``(body, cs)``; ``cs`` is None when the line has no ``*``.

    The checksum text is returned unchecked (dialects differ). Raises :class:`ParseError` when
    the line does not start with ``$``.
    """
    if not line.startswith(b"$"):
        raise ParseError("sentence does not start with '$'", raw=line)
    body, star, cs = line[1:].partition(b"*")
    return body, (cs if star else None)


_NON_PRINTABLE = re.compile(rb"[^\x20-\x7e]")


def is_hex(text: bytes) -> bool:
    """True when ``text`` is a non-empty run of hex digits (either case)."""
    if type(text) is bytes:
        return bool(text) and not text.translate(None, _HEX_BYTES)
    return bool(text) and all(b in _HEX for b in text)


def split_body(body: bytes, raw: bytes) -> tuple[str, list[str]]:
    """Split a checked sentence body ``ADDR,f1,f2`` into ``("ADDR", ["f1", "f2"])``.

    Raises :class:`ParseError` on a byte outside printable ASCII (0x20..0x7E) or an address
    that is not 1..16 upper-case letters/digits. ``raw`` is the whole line, for the error.
    """
    if _NON_PRINTABLE.search(body):
        raise ParseError("byte outside printable ASCII in sentence", raw=raw)
    fields = body.decode("ascii").split(",")
    address = fields[0]
    if not _ADDRESS.fullmatch(address):
        raise ParseError(f"bad sentence address {address!r}", raw=raw)
    return address, fields[1:]


def split_sentence(line: bytes, require_checksum: bool = True) -> tuple[str, list[str]]:
    """Verify an NMEA-0183 sentence and split it into ``(address, fields)``.

    ``b"$GPGGA,1,2*hh"`` gives ``("GPGGA", ["1", "2"])``. A checksum that is present is always
    verified (hex digits in either case). A line without ``*`` is accepted only when
    ``require_checksum`` is False.

    Raises:
        TruncatedError: no ``*`` while a checksum is required (the end marker is missing, so
            the line was cut short or its sender does not send checksums).
        ChecksumError: the checksum is not two hex digits or does not match.
        ParseError: no leading ``$``, non-printable bytes, or a bad address.
    """
    body, cs = split_checksum(line)
    if cs is None:
        if require_checksum:
            raise TruncatedError("no '*hh' checksum: cut short or sent without one", raw=line)
    else:
        if len(cs) != 2 or not is_hex(cs):
            raise ChecksumError(f"malformed checksum field {cs!r}", raw=line)
        want = int(cs, 16)
        got = nmea_xor(body)
        if want != got:
            raise ChecksumError(f"checksum {want:02X} != computed {got:02X}", raw=line)
    return split_body(body, line)


def build_sentence(body: str) -> bytes:
    """``"GPGGA,..."`` -> ``b"$GPGGA,...*HH\\r\\n"`` with the upper-case XOR checksum.

    Raises ValueError when ``body`` holds a byte outside printable ASCII or one of the
    delimiters ``$`` / ``*`` (a caller bug: encoders only build from their own fields).
    """
    data = body.encode("ascii", "replace")
    if (
        not body.isascii()
        or any(b < 0x20 or b > 0x7E for b in data)
        or b"$" in data
        or b"*" in data
    ):
        raise ValueError(f"sentence body must be printable ASCII without '$'/'*': {body!r}")
    return b"$" + data + b"*" + f"{nmea_xor(data):02X}".encode() + b"\r\n"


def parse_decimal(text: str, name: str, raw: bytes) -> float:
    """Parse a fixed-point field (``+012.340``, ``-1``, ``.5``): no spaces, exponents or ``_``.

    Raises:
        InvalidMeasurementError: reason ``not_finite`` for ``nan`` / ``inf`` spellings and for
            a digit run too long for a float (it would be inf).
        ParseError: empty or anything else that is not a plain decimal number.
    """
    # Fast path: made only of ASCII digits, signs and points, a field is a plain decimal
    # exactly when float() takes it (float's grammar needs a letter, a space or '_' for
    # anything else), so float() alone decides; the rest goes through the full checks.
    v: float | None = None
    if type(text) is str and not text.lstrip(_DECIMAL_CHARS):
        try:
            v = float(text)
        except ValueError:
            v = None
    if v is None and _DECIMAL.fullmatch(text):
        v = float(text)
    if v is not None:
        if v - v == 0.0:  # finite: a run of 400 digits is inf, and inf - inf is NaN
            return v
        raise InvalidMeasurementError(
            f"field {name}: not finite: a {len(text)}-character number",
            raw=raw,
            reason="not_finite",
        )
    if _NON_FINITE.fullmatch(text):
        raise InvalidMeasurementError(
            f"field {name}: not finite: {text[:40]!r}", raw=raw, reason="not_finite"
        )
    raise ParseError(f"field {name}: not a number: {text[:40]!r}", raw=raw)


def hhmmss_to_seconds(text: str, raw: bytes = b"") -> float:
    """UTC time of day ``hhmmss[.s...]`` -> seconds of the day (0 .. 86401 with a leap second).

    Raises :class:`ParseError` when the field is not ``hhmmss`` digits or out of range
    (hh < 24, mm < 60, ss < 61).
    """
    m = _HHMMSS.fullmatch(text)
    if m is None:
        raise ParseError(f"time field is not hhmmss.ss: {text!r}", raw=raw)
    hh, mm, ss = int(m.group(1)), int(m.group(2)), float(m.group(3))
    if hh > 23 or mm > 59 or ss >= 61.0:
        raise ParseError(f"time of day out of range: {text!r}", raw=raw)
    return hh * 3600.0 + mm * 60.0 + ss


def seconds_to_hhmmss(t_s: float, decimals: int = 3) -> str:
    """Seconds of the UTC day -> ``hhmmss.sss`` (``decimals`` digits after the point).

    A value that rounds to 86400 s or more (end of day, leap second) is written as second 60
    of 23:59, which :func:`hhmmss_to_seconds` reads back to the same value. Raises ValueError
    outside [0, 86401) after rounding.
    """
    if not 0 <= decimals <= 9:
        raise ValueError(f"decimals must be 0..9, got {decimals}")
    scale = 10**decimals
    if not math.isfinite(t_s):
        raise ValueError(f"time of day must be finite, got {t_s!r}")
    ticks = round(t_s * scale)
    day = round(SECONDS_PER_DAY) * scale
    if ticks < 0 or ticks >= day + scale:
        raise ValueError(f"time of day {t_s!r} s outside [0, 86401)")
    if ticks >= day:
        hh, mm, sec_ticks = 23, 59, ticks - day + 60 * scale
    else:
        hh, rem = divmod(ticks, 3600 * scale)
        mm, sec_ticks = divmod(rem, 60 * scale)
    whole, frac = divmod(sec_ticks, scale)
    text = f"{hh:02d}{mm:02d}{whole:02d}"
    return f"{text}.{frac:0{decimals}d}" if decimals else text


#: Sentences whose first field is the UTC time of day: ``xxGGA`` (any talker) and the USBL
#: sentences ``$PSONLLD`` / ``$PSIMSSB`` (:mod:`drivers.codecs.usbl`).
TIME_OF_DAY_FIRST = frozenset({"GGA", "PSONLLD", "PSIMSSB"})


def _time_first(address: bytes) -> bool:
    a = address.decode("ascii", "replace")
    return a in TIME_OF_DAY_FIRST or (len(a) == 5 and a[2:] in TIME_OF_DAY_FIRST)


def restamp_time_of_day(line: bytes, new_time: Callable[[float], float]) -> bytes:
    """``line`` with the UTC time of day in its first field replaced by
    ``new_time(old seconds of day) mod 86400``, written with the same number of decimals, and
    its checksum recomputed: the line keeps its length (bytes around it, a ``\r\n``, stay).

    Only sentences of :data:`TIME_OF_DAY_FIRST` are touched; any other line, a line whose
    first field is empty or not ``hhmmss[.s]``, or whose checksum is there but wrong or
    malformed, is returned unchanged (a corrupt capture stays corrupt); a line without ``*``
    is rewritten without one. Pure: no clock, no I/O.
    """
    start = line.find(b"$")
    if start < 0:
        return line
    comma = line.find(b",", start)
    if comma < 0 or not _time_first(line[start + 1 : comma]):
        return line
    end = comma + 1
    while end < len(line) and line[end : end + 1] not in (b",", b"*", b"\r", b"\n"):
        end += 1
    field = line[comma + 1 : end].decode("ascii", "replace")
    m = _HHMMSS.fullmatch(field)
    if m is None:
        return line
    star = line.find(b"*", end)
    if star >= 0:
        cs = line[star + 1 : star + 3]
        if len(cs) != 2 or not is_hex(cs) or int(cs, 16) != nmea_xor(line[start + 1 : star]):
            return line
    try:
        old = hhmmss_to_seconds(field)
    except ParseError:
        return line
    decimals = len(field) - field.index(".") - 1 if "." in field else 0
    t = new_time(old) % SECONDS_PER_DAY
    text = seconds_to_hhmmss(t, decimals)
    if len(text) != len(field):  # cannot happen for hhmmss.s...; keep the length promise
        return line
    out = line[: comma + 1] + text.encode("ascii") + line[end:]
    if star >= 0:
        body = out[start + 1 : star]
        lower = any(c in b"abcdef" for c in line[star + 1 : star + 3])
        cs_text = f"{nmea_xor(body):02x}" if lower else f"{nmea_xor(body):02X}"
        out = out[: star + 1] + cs_text.encode("ascii") + out[star + 3 :]
    return out


def _discard_detail(d: Discard) -> str:
    if d.fragments > 1:
        return (
            f"garbage run of {len(d.data)} bytes in {d.fragments} pieces (noise, cut or "
            "over-long sentences) with no complete sentence between them"
        )
    if d.reason is RejectReason.GARBAGE:
        return f"{len(d.data)} bytes outside any '$' sentence"
    if d.reason is RejectReason.TRUNCATED:
        return f"sentence cut short after {len(d.data)} bytes (new '$' or end of stream)"
    if d.reason is RejectReason.OVERSIZE:
        return f"line of {len(d.data)}+ bytes exceeds the maximum line length"
    return f"{len(d.data)} bytes discarded by the framer"


def decode_lines(
    items: Iterable[Line | Discard],
    source: str,
    parse: Callable[[bytes, str, float], Frame],
) -> Iterator[Frame | Rejection]:
    """Decode framer output: each line through ``parse``, each discard into a rejection.

    ``parse(line, source, t_host_s)`` must raise only :class:`ParseError`; its errors become
    :class:`Rejection` records with the line's host time and bytes, so nothing is dropped
    silently and nothing raises out of a codec's ``feed``.
    """
    for item in items:
        if isinstance(item, Discard):
            yield Rejection(source, item.t_host_s, item.reason, _discard_detail(item), item.data)
            continue
        try:
            yield parse(item.data, source, item.t_host_s)
        except ParseError as err:
            if not err.raw:
                err.raw = item.data
            yield rejection_from(err, source, item.t_host_s)
