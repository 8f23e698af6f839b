"""A per-message decode plan that reads a DBC's signals without cantools' per-frame work.

Built from cantools' public signal attributes only (start bit, length, byte order, sign, float,
scale, offset, range) and checked against cantools' own ``Message.decode`` on fixed payloads
when it is made: a message the plan would decode differently gets no plan, and the codec keeps
cantools' decode for it. ``bench/bench_frontend.py`` measures what the plan buys.
"""

from __future__ import annotations

import math
import struct
from typing import Any

from drivers.codecs.dbc_layout import Decoded, MessageLayout

_VALUE, _FLAG, _COUNTER = 0, 1, 2
_KIND_CODES = {"value": _VALUE, "flag": _FLAG, "counter": _COUNTER}

_F32_BITS, _F32 = struct.Struct("<I").pack, struct.Struct("<f").unpack
_F64_BITS, _F64 = struct.Struct("<Q").pack, struct.Struct("<d").unpack

# Payloads the fast decoder must decode as cantools does before it is trusted.
_CHECK_PATTERNS = (
    b"\x00",
    b"\xff",
    b"\x55",
    b"\xaa",
    b"\x80",
    b"\x7f",
    bytes(range(0x5A, 0x5A + 64)),
    bytes(range(0xFF, 0xBF, -1)),
)


class DecodePlan:
    """Everything :meth:`MessageLayout.decode` looks up per frame, resolved once.

    :meth:`decode` reads the payload as one little-endian and one big-endian integer, takes each
    mapped signal's bits out of the one its byte order calls for (from the signal's public start
    bit and length), reinterprets float signals' bits, and converts with precomputed constants
    in the same float operations as :meth:`SignalField.decode`. It returns None for anything
    that is not plainly good (a value out of its DBC range, a non-finite value): the caller then
    runs the full cantools decode, which makes the exact error. A message whose plan disagrees
    with cantools on the check payloads (multiplexed, a container, a future cantools) gets
    ``usable = False`` and is always decoded by cantools.
    """

    __slots__ = ("_signals", "is_depth", "layout", "length", "name", "usable")

    def __init__(self, layout: MessageLayout, is_depth: bool) -> None:
        self.layout = layout
        self.name = layout.name
        self.length = int(layout.message.length)
        self.is_depth = is_depth
        total = 8 * self.length
        # Per signal: (our name, kind, big-endian?, shift, mask, sign bit (0: unsigned),
        # float struct (None: integer), Invalid raws, scale, offset, lowest/highest accepted
        # physical value, SI factor, SI offset).
        signals: list[tuple[Any, ...]] = []
        for f in layout.all_fields:
            sig = f.signal
            n = int(sig.length)
            big = sig.byte_order == "big_endian"
            if big:  # DBC numbers a big-endian signal's start bit at its MSB, sawtooth order
                msb = 8 * (sig.start // 8) + (7 - sig.start % 8)
                shift = total - msb - n
            else:
                shift = int(sig.start)
            fmt = None
            if sig.is_float:
                fmt = {32: (_F32_BITS, _F32), 64: (_F64_BITS, _F64)}.get(n)
            sign = (1 << (n - 1)) if sig.is_signed and fmt is None else 0
            tol = 0.0 if sig.is_float else abs(sig.scale) / 2
            lo = -math.inf if sig.minimum is None else sig.minimum - tol
            hi = math.inf if sig.maximum is None else sig.maximum + tol
            signals.append(
                (f.name, _KIND_CODES[f.kind], big, shift, (1 << n) - 1, sign, fmt,
                 f.invalid_raw, sig.scale, sig.offset, lo, hi, f.si_factor, f.si_offset)
            )  # fmt: skip
        self._signals = tuple(signals)
        self.usable = all(s[3] >= 0 for s in signals) and self._agrees_with_cantools()

    def _raws(self, data: bytes) -> dict[str, Any]:
        """Raw values by our field name, as cantools' ``decode(scaling=False)`` gives them."""
        little = int.from_bytes(data, "little")
        big = int.from_bytes(data, "big")
        out: dict[str, Any] = {}
        for name, _, is_big, shift, mask, sign, fmt, *_ in self._signals:
            raw = ((big if is_big else little) >> shift) & mask
            if fmt is not None:
                raw = fmt[1](fmt[0](raw))[0]
            elif raw & sign:
                raw -= sign << 1
            out[name] = raw
        return out

    def _agrees_with_cantools(self) -> bool:
        message = self.layout.message
        if message.is_container or message.is_multiplexed():
            return False
        signal_of = {f.name: f.signal.name for f in self.layout.all_fields}
        for pattern in _CHECK_PATTERNS:
            data = (pattern * self.length)[: self.length]
            try:
                want = message.decode(
                    data, decode_choices=False, scaling=False, allow_truncated=False
                )
            except Exception:  # whatever cantools raises: no plan, cantools decodes
                return False
            got = self._raws(data)
            if not isinstance(want, dict) or len(got) != len(signal_of):
                return False
            for name, sig_name in signal_of.items():
                a, b = got.get(name), want.get(sig_name)
                if type(a) is not type(b) or repr(a) != repr(b):
                    return False
        return True

    def decode(self, data: bytes) -> Decoded | None:
        """Our fields (SI) of ``len(data) == length`` bytes, or None: use the full decode."""
        little = int.from_bytes(data, "little")
        big = int.from_bytes(data, "big")
        out: Decoded = {}
        for (
            name, kind, is_big, shift, mask, sign, fmt, invalid, scale, offset, lo, hi, factor, add
        ) in self._signals:  # fmt: skip
            raw: Any = ((big if is_big else little) >> shift) & mask
            if fmt is not None:
                raw = fmt[1](fmt[0](raw))[0]
                if raw - raw != 0.0:  # inf or nan: the full decode names it
                    return None
            elif raw & sign:
                raw -= sign << 1
            if kind == _VALUE:
                if raw in invalid:
                    out[name] = None
                    continue
                phys = raw * scale + offset
                if not lo <= phys <= hi:
                    return None
                si = phys * factor + add
                if si - si != 0.0:  # inf or nan
                    return None
                out[name] = si
            elif kind == _FLAG:
                out[name] = 1.0 if raw else 0.0
            else:
                out[name] = float(raw)
        return out
