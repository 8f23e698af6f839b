"""Byte-stream framing shared by the line-oriented (NMEA-style) codecs.

A :class:`LineFramer` is pushed bytes as they arrive and yields complete lines, plus the bytes
it had to discard (garbage before a start marker, a line cut short by a new start marker, an
over-long line). It never reads a clock or a port: the caller passes the host time of each
chunk along, and every emitted line carries the time of the chunk that completed it.

Discards next to each other make one *garbage run*, reported as ONE :class:`Discard` (its
``fragments`` say how many pieces it joined) when the next line completes, at :meth:`flush`,
or once it holds ``RUN_MAX_BYTES``: a flood of ``$`` costs one rejection per 64 KiB, not one
per byte, and a framer never holds more than that (plus one line) whatever it is fed.
"""

from __future__ import annotations

import binascii
from dataclasses import dataclass

from drivers.frames import RejectReason


@dataclass(frozen=True, slots=True)
class Line:
    """One complete line without its terminator, with the host time of its last byte."""

    data: bytes
    t_host_s: float


#: A garbage run is reported (and a new one begun) once it holds this many bytes.
RUN_MAX_BYTES = 64 * 1024


@dataclass(frozen=True, slots=True)
class Discard:
    """Bytes the framer could not place in a line, and why. ``fragments`` > 1: a garbage run
    of that many pieces (noise, cut or over-long lines) with no line between them; its
    reason is that of the first piece."""

    data: bytes
    t_host_s: float
    reason: RejectReason
    fragments: int = 1


@dataclass(frozen=True, slots=True)
class Run:
    """A finished garbage run: its bytes, the time of its last byte, its reason (that of its
    first piece: what went wrong first), how many pieces, the first piece's detail."""

    data: bytes
    t_host_s: float
    reason: RejectReason
    fragments: int
    first_detail: str


class GarbageRun:
    """Adjacent rejected pieces joined into one report (shared by the byte framers).

    Consecutive pieces of the same reason count as one piece (so the report does not depend on
    how the bytes were chunked), and a run is cut at exactly ``cap`` bytes: a flood costs one
    report per ``cap`` bytes and the run never holds more.
    """

    __slots__ = ("_cap", "_last", "data", "first_detail", "fragments", "reason", "t_host_s")

    def __init__(self, cap: int = RUN_MAX_BYTES) -> None:
        self._cap = cap
        self.data = bytearray()
        self.fragments = 0
        self.reason: RejectReason | None = None
        self.t_host_s = 0.0
        self.first_detail = ""
        self._last: RejectReason | None = None

    def add(
        self, data: bytes | bytearray, t_host_s: float, reason: RejectReason, detail: str = ""
    ) -> list[Run]:
        """Add one piece; the runs it filled up (each exactly ``cap`` bytes)."""
        full: list[Run] = []
        view = memoryview(bytes(data))
        while True:
            if reason is not self._last:
                self.fragments += 1
                if self.fragments == 1:
                    self.first_detail = detail
            self._last = reason
            if self.reason is None:
                self.reason = reason
            self.t_host_s = t_host_s
            room = self._cap - len(self.data)
            self.data += view[:room]
            view = view[room:]
            if len(self.data) < self._cap:
                return full
            run = self.take()
            assert run is not None
            full.append(run)
            if not view:
                return full

    def take(self) -> Run | None:
        """The run so far (None if empty), and start a new one."""
        if not self.fragments:
            return None
        assert self.reason is not None
        run = Run(bytes(self.data), self.t_host_s, self.reason, self.fragments, self.first_detail)
        self.data = bytearray()
        self.fragments = 0
        self.reason = None
        self._last = None
        self.first_detail = ""
        return run


class LineFramer:
    """Split a byte stream into lines that begin with one of ``starts`` and end with LF.

    Resynchronisation rules (what a noisy serial line needs):

    * bytes before a start marker are garbage; they are held until the next start marker (or
      until ``max_line_bytes`` of them piled up, or :meth:`flush`) and reported as ONE discard,
      so the count does not depend on how the bytes were chunked. Line ends and NULs alone are
      idle-line noise and are not reported;
    * a start marker inside an unfinished line means bytes were lost: the unfinished part is
      discarded as truncated and a new line begins at the marker;
    * a line longer than ``max_line_bytes`` is discarded as oversize, up to and including its
      LF (or up to the next start marker), as one discard;
    * CR, if present before LF, is stripped.

    :meth:`feed` does its work at once and returns a list, so every byte pushed is consumed
    and every line carries the time of the chunk that completed it.
    """

    _IDLE, _LINE, _SKIP = range(3)

    def __init__(self, starts: tuple[bytes, ...], max_line_bytes: int = 1024) -> None:
        if not starts or any(len(s) == 0 for s in starts):
            raise ValueError("LineFramer needs non-empty start markers")
        self._starts = tuple(starts)
        self._keep = max(len(s) for s in starts) - 1
        self._max = max_line_bytes
        self._buf = bytearray()
        self._junk = bytearray()
        self._state = self._IDLE
        self._run = GarbageRun()
        # One single-byte start marker: a run of them ($$$$...) is cut in one step.
        self._single = starts[0] if len(starts) == 1 and len(starts[0]) == 1 else None

    @property
    def held_bytes(self) -> int:
        """Bytes the framer holds between feeds (a partial line, junk, a garbage run): what a
        flood could grow, so bounded memory can be checked from outside."""
        return len(self._buf) + len(self._junk) + len(self._run.data)

    def _find_start(self, begin: int, end: int) -> int:
        best = -1
        for s in self._starts:
            i = self._buf.find(s, begin, end)
            if i != -1 and (best == -1 or i < best):
                best = i
        return best

    @staticmethod
    def _noise_only(data: bytes | bytearray) -> bool:
        return not data.strip(b"\r\n\x00")

    def _take_junk(self, out: list[Line | Discard], t_host_s: float, reason: RejectReason) -> None:
        if self._junk and not self._noise_only(self._junk):
            self._discard(out, self._junk, t_host_s, reason)
        self._junk.clear()

    def _discard(
        self,
        out: list[Line | Discard],
        data: bytes | bytearray,
        t_host_s: float,
        reason: RejectReason,
    ) -> None:
        """Add to the garbage run; report it once it is full."""
        for run in self._run.add(data, t_host_s, reason):
            out.append(Discard(run.data, run.t_host_s, run.reason, run.fragments))

    def _take_run(self, out: list[Line | Discard]) -> None:
        run = self._run.take()
        if run is not None:
            out.append(Discard(run.data, run.t_host_s, run.reason, run.fragments))

    def _line(self, out: list[Line | Discard], line: Line) -> None:
        """A complete line: the garbage run before it is reported first."""
        self._take_run(out)
        out.append(line)

    def feed(self, data: bytes, t_host_s: float) -> list[Line | Discard]:
        """Push received bytes; return every line completed and every discard made."""
        out: list[Line | Discard] = []
        buf = self._buf
        if (
            not buf
            and self._state == self._IDLE
            and not self._junk
            and not self._run.fragments
            and type(data) is bytes
        ):
            # Fast path: from the idle state with nothing held, take the complete lines at
            # the start of ``data`` that need no resynchronisation (a start marker first, no
            # other marker before the LF, not over-long). The state machine below then
            # takes the rest from the same idle state, so the result is the same as running
            # it on all of ``data``.
            starts, limit, pos, n = self._starts, self._max, 0, len(data)
            while pos < n and data.startswith(starts, pos):
                lf = data.find(b"\n", pos)
                if lf == -1 or lf - pos > limit:
                    break
                if len(starts) == 1:
                    if data.find(starts[0], pos + 1, lf) != -1:
                        break
                elif any(data.find(s, pos + 1, lf) != -1 for s in starts):
                    break
                end = lf - 1 if lf > pos and data[lf - 1] == 0x0D else lf  # CR is stripped
                out.append(Line(data[pos:end], t_host_s))
                pos = lf + 1
            if pos == n:
                return out
            buf += data[pos:] if pos else data
        else:
            buf += data
        while buf:
            if self._state == self._SKIP:
                lf = buf.find(b"\n")
                stop = self._find_start(0, lf if lf != -1 else len(buf))
                if stop == -1 and lf == -1:
                    cut = len(buf) - self._keep
                    if cut > 0:
                        self._junk += buf[:cut]
                        del buf[:cut]
                    if len(self._junk) >= RUN_MAX_BYTES:  # bounded, however long the line
                        self._take_junk(out, t_host_s, RejectReason.OVERSIZE)
                    return out
                cut = stop if stop != -1 else lf + 1
                self._junk += buf[:cut]
                del buf[:cut]
                self._take_junk(out, t_host_s, RejectReason.OVERSIZE)
                self._state = self._IDLE
                continue
            if self._state == self._IDLE:
                i = self._find_start(0, len(buf))
                if i == -1:
                    cut = len(buf) - self._keep
                    if cut > 0:
                        self._junk += buf[:cut]
                        del buf[:cut]
                    if len(self._junk) >= self._max:
                        self._take_junk(out, t_host_s, RejectReason.GARBAGE)
                    return out
                self._junk += buf[:i]
                del buf[:i]
                self._take_junk(out, t_host_s, RejectReason.GARBAGE)
                self._state = self._LINE
            lf = buf.find(b"\n")
            end = lf if lf != -1 else len(buf)
            restart = self._find_start(1, end)
            if restart == 1 and self._single is not None:
                # A run of start markers: each would cut the one before. Cut them all at once,
                # up to the last (which may begin a line).
                run = len(buf) - len(buf.lstrip(self._single))
                if run == len(buf):
                    self._discard(out, buf[: run - 1], t_host_s, RejectReason.TRUNCATED)
                    del buf[: run - 1]
                    return out
                restart = run - 1
            if restart != -1 and restart <= self._max:
                self._discard(out, buf[:restart], t_host_s, RejectReason.TRUNCATED)
                del buf[:restart]
                continue
            if end > self._max:
                if lf != -1:
                    self._discard(out, buf[: lf + 1], t_host_s, RejectReason.OVERSIZE)
                    del buf[: lf + 1]
                    self._state = self._IDLE
                else:
                    self._junk += buf
                    buf.clear()
                    self._state = self._SKIP
                continue
            if lf == -1:
                return out
            line = bytes(buf[:lf])
            del buf[: lf + 1]
            self._state = self._IDLE
            if line.endswith(b"\r"):
                line = line[:-1]
            self._line(out, Line(line, t_host_s))
        return out

    def flush(self, t_host_s: float) -> list[Discard]:
        """End of stream: whatever is buffered can never complete."""
        out: list[Line | Discard] = []
        if self._state == self._LINE:
            self._take_junk(out, t_host_s, RejectReason.GARBAGE)
            if self._buf:
                self._discard(out, self._buf, t_host_s, RejectReason.TRUNCATED)
        else:
            self._junk += self._buf
            reason = RejectReason.OVERSIZE if self._state == self._SKIP else RejectReason.GARBAGE
            self._take_junk(out, t_host_s, reason)
        self._take_run(out)
        self._buf.clear()
        self._state = self._IDLE
        return [d for d in out if isinstance(d, Discard)]


def _xor_folds(n: int) -> tuple[tuple[int, int], ...]:
    """(shift, low mask) steps that XOR the upper half of an ``n``-byte integer onto its
    lower half until at most 8 bytes are left; the XOR of all bytes is unchanged by each."""
    steps = []
    while n > 8:
        n = (n + 1) >> 1
        steps.append((8 * n, (1 << (8 * n)) - 1))
    return tuple(steps)


_XOR_FOLDS = tuple(_xor_folds(n) for n in range(513))  # payloads up to 512 bytes


def nmea_xor(payload: bytes) -> int:
    """8-bit XOR of every byte (NMEA 0183 and VectorNav 8-bit checksum).

    Computed on the payload as one integer folded onto itself, a few big-integer operations
    instead of one Python step per byte (payloads up to 512 bytes; longer ones loop).
    """
    if type(payload) is not bytes or len(payload) > 512:
        c = 0
        for b in payload:
            c ^= b
        return c
    x = int.from_bytes(payload, "little")
    for shift, low in _XOR_FOLDS[len(payload)]:
        x = (x >> shift) ^ (x & low)
    x ^= x >> 32
    x ^= x >> 16
    x ^= x >> 8
    return x & 0xFF


def crc16_xmodem(payload: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection): VectorNav's 16-bit checksum.

    :func:`binascii.crc_hqx` is exactly this CRC (CRC-CCITT, non-reflected) computed in C.
    """
    if type(payload) is bytes:
        return binascii.crc_hqx(payload, 0)
    crc = 0
    for b in payload:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc
