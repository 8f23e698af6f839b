"""Blue Robotics Ping protocol codec for the Ping360 scanning sonar (``device_data`` pings).

This is our own codec, not the ``bluerobotics-ping`` package: that package owns the serial port
and runs request/response loops, while the bridge needs a pure, push-based codec with no port
and no clock (it is fed bytes plus their host arrival time, like every codec here), that never
raises on bad input and that accounts for every byte.

Wire format (all integers little-endian)::

    'B' 'R' | payload_length u16 | message_id u16 | src_device_id u8 | dst_device_id u8
            | payload (payload_length bytes) | checksum u16

``checksum`` is the sum of every preceding byte of the message, modulo 2**16.

``device_data`` (2300) payload: mode u8, gain_setting u8, angle u16 (gradians, 0..399),
transmit_duration u16 (microseconds), sample_period u16 (25 ns ticks), transmit_frequency u16
(kHz), number_of_samples u16, then the intensities as a u16 length and that many u8.
``auto_device_data`` (2301, sent in auto-transmit mode) adds start_angle u16, stop_angle u16,
num_steps u8 and delay u8 before number_of_samples; it decodes to the same :class:`SonarPing`
(the auto-scan settings are not kept, so only 2300 is re-encoded).

Units are converted once, here: ``angle_rad = gradians * 2*pi/400`` (transducer angle relative
to the bow, clockwise seen from above, for a head mounted upright facing forward),
``sample_period_s = ticks * 25e-9``, ``transmit_duration_s = us * 1e-6``,
``transmit_frequency_hz = kHz * 1e3``. Sample ``i`` (0-based) is centred at the two-way range

    range_i = (i + 0.5) * sample_period_s * speed_of_sound / 2

(speed of sound is not on the wire: :mod:`drivers.sonar` applies it).

Every other well-formed message (ack, nack, ascii_text, device_information, ...) is counted and
rejected as UNSUPPORTED; a ``device_data`` whose data field is empty (the sonar did not
transmit) is rejected as INVALID.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options, rejection_from
from drivers.codecs.framing import GarbageRun, Run
from drivers.errors import (
    ChecksumError,
    ConfigError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Rejection, RejectReason, SonarPing
from drivers.options import opt

SYNC = b"BR"
HEADER = struct.Struct("<2sHHBB")
CHECKSUM = struct.Struct("<H")
HEADER_BYTES = HEADER.size  # 8
OVERHEAD_BYTES = HEADER_BYTES + CHECKSUM.size  # 10
MAX_PAYLOAD_BYTES = 4096
"""Default cap on ``payload_length``: a Ping360 data message is at most ~1.2 kB, so a larger
length is a corrupt header, not a message to wait for."""

DEVICE_DATA_ID = 2300
AUTO_DEVICE_DATA_ID = 2301
GRADIANS_PER_TURN = 400
SAMPLE_TICK_S = 25e-9

MESSAGE_NAMES: dict[int, str] = {
    1: "ack",
    2: "nack",
    3: "ascii_text",
    4: "device_information",
    5: "protocol_version",
    6: "general_request",
    2000: "set_device_id",
    2300: "device_data",
    2301: "auto_device_data",
    2600: "reset",
    2601: "transducer",
    2602: "auto_transmit",
    2903: "motor_off",
}

#: Framing rejections (bytes that are no message) join one garbage run; these do not (a
#: well-formed message that is not a ping is a rejection of its own).
_FRAMING = frozenset(
    {RejectReason.GARBAGE, RejectReason.OVERSIZE, RejectReason.CHECKSUM, RejectReason.TRUNCATED}
)
_B = SYNC[0]
_R = SYNC[1]


@dataclass(frozen=True, slots=True)
class _Layout:
    """Fixed part of a data message: field names and struct codes; one table decodes both ways.

    The fixed part is followed by the u16 data length and the intensity bytes.
    """

    name: str
    fields: tuple[tuple[str, str], ...]

    def packer(self) -> struct.Struct:
        """The fixed part plus the u16 data length, as one struct."""
        return struct.Struct("<" + "".join(code for _, code in self.fields) + "H")


_COMMON_HEAD: tuple[tuple[str, str], ...] = (
    ("mode", "B"),
    ("gain_setting", "B"),
    ("angle", "H"),
    ("transmit_duration", "H"),
    ("sample_period", "H"),
    ("transmit_frequency", "H"),
)

LAYOUTS: dict[int, _Layout] = {
    DEVICE_DATA_ID: _Layout("device_data", (*_COMMON_HEAD, ("number_of_samples", "H"))),
    AUTO_DEVICE_DATA_ID: _Layout(
        "auto_device_data",
        (
            *_COMMON_HEAD,
            ("start_angle", "H"),
            ("stop_angle", "H"),
            ("num_steps", "B"),
            ("delay", "B"),
            ("number_of_samples", "H"),
        ),
    ),
}
_STRUCTS: dict[int, struct.Struct] = {mid: lay.packer() for mid, lay in LAYOUTS.items()}


_BR_BLOCK = SYNC * 2048


def _br_prefix(buf: bytearray) -> int:
    """How many leading bytes of ``buf`` are ``BR`` repeated (an even number)."""
    n, size = 0, len(buf)
    while n + len(_BR_BLOCK) <= size and buf[n : n + len(_BR_BLOCK)] == _BR_BLOCK:
        n += len(_BR_BLOCK)
    while n + 2 <= size and buf[n] == _B and buf[n + 1] == _R:
        n += 2
    return n


def checksum(data: bytes | bytearray | memoryview) -> int:
    """Ping protocol checksum: the byte sum modulo 2**16."""
    return sum(data) & 0xFFFF


def _describe(message_id: int, payload: bytes) -> str:
    """Human-readable summary of a message we do not turn into a frame (for the rejection)."""
    name = MESSAGE_NAMES.get(message_id, "unknown")
    text = f"message {message_id} ({name})"
    if message_id in (1, 2) and len(payload) >= 2:
        ref = int.from_bytes(payload[:2], "little")
        text += f" of message {ref} ({MESSAGE_NAMES.get(ref, 'unknown')})"
        if message_id == 2 and len(payload) > 2:
            text += ": " + payload[2:].split(b"\0", 1)[0].decode("ascii", "replace")
    elif message_id == 3:
        text += ": " + payload.split(b"\0", 1)[0].decode("ascii", "replace")[:80]
    return text + " is not sonar data"


def _decode_payload(
    message_id: int, payload: bytes, raw: bytes, source: str, t_host_s: float
) -> SonarPing:
    """Decode a checked payload into a SonarPing; raises ParseError subclasses."""
    st = _STRUCTS.get(message_id)
    if st is None:
        raise UnsupportedError(_describe(message_id, payload), raw=raw)
    if len(payload) < st.size:
        raise ParseError(
            f"{LAYOUTS[message_id].name}: payload {len(payload)} bytes, fixed part needs {st.size}",
            raw=raw,
        )
    names = [name for name, _ in LAYOUTS[message_id].fields]
    values = st.unpack_from(payload)
    f = dict(zip(names, values[:-1], strict=True))
    data_length = values[-1]
    data = payload[st.size :]
    if len(data) != data_length:
        raise ParseError(
            f"data length field says {data_length} bytes, payload carries {len(data)}", raw=raw
        )
    if data_length == 0:
        raise InvalidMeasurementError("device_data without samples: no transmission", raw=raw)
    if f["number_of_samples"] != data_length:
        raise ParseError(
            f"number_of_samples {f['number_of_samples']} != data length {data_length}", raw=raw
        )
    if f["angle"] >= GRADIANS_PER_TURN:
        raise ParseError(f"angle {f['angle']} gradians out of 0..399", raw=raw)
    if f["sample_period"] == 0:
        raise ParseError("sample_period of 0 ticks", raw=raw)
    return SonarPing(
        source=source,
        t_host_s=t_host_s,
        angle_rad=f["angle"] * (2.0 * math.pi / GRADIANS_PER_TURN),
        gain_setting=f["gain_setting"],
        mode=f["mode"],
        transmit_duration_s=f["transmit_duration"] * 1e-6,
        sample_period_s=f["sample_period"] * SAMPLE_TICK_S,
        transmit_frequency_hz=f["transmit_frequency"] * 1e3,
        intensities=bytes(data),
        raw=raw,
    )


def decode_message(
    buf: bytes, source: str, t_host_s: float, *, max_payload_bytes: int = MAX_PAYLOAD_BYTES
) -> SonarPing:
    """Decode one complete framed message (exactly one, no bytes around it) into a SonarPing.

    Raises TruncatedError (too short), ParseError with reason ``garbage`` (no ``BR`` sync),
    ``oversize`` (payload_length above ``max_payload_bytes``) or ``malformed`` (trailing bytes,
    inconsistent lengths, angle out of range), ChecksumError, UnsupportedError (a message that is
    not sonar data), InvalidMeasurementError (a data message without samples).
    """
    raw = bytes(buf)
    if len(raw) < OVERHEAD_BYTES:
        raise TruncatedError(f"{len(raw)} bytes, a message has at least 10", raw=raw)
    sync, payload_length, message_id, _, _ = HEADER.unpack_from(raw)
    if sync != SYNC:
        raise ParseError(f"no 'BR' sync (got {sync!r})", raw=raw, reason="garbage")
    if payload_length > max_payload_bytes:
        raise ParseError(
            f"payload_length {payload_length} above cap {max_payload_bytes}",
            raw=raw,
            reason="oversize",
        )
    total = OVERHEAD_BYTES + payload_length
    if len(raw) < total:
        raise TruncatedError(f"{len(raw)} of {total} bytes", raw=raw)
    if len(raw) > total:
        raise ParseError(f"{len(raw) - total} bytes after the checksum", raw=raw)
    (got,) = CHECKSUM.unpack_from(raw, total - 2)
    want = checksum(raw[: total - 2])
    if got != want:
        raise ChecksumError(f"checksum 0x{got:04x}, computed 0x{want:04x}", raw=raw)
    return _decode_payload(message_id, raw[HEADER_BYTES : total - 2], raw, source, t_host_s)


def _u16(value: int, name: str) -> int:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{name} = {value} does not fit in u16")
    return value


def encode_device_data(ping: SonarPing, src_device_id: int = 2, dst_device_id: int = 0) -> bytes:
    """Encode a SonarPing as a framed ``device_data`` (2300) message.

    Values are rounded to the wire's resolution: angle to 1 gradian (wrapped into 0..399),
    sample period to 25 ns, transmit duration to 1 us, frequency to 1 kHz. Raises ValueError for
    a value that does not fit its field (it is the caller's frame, not received bytes).
    """
    if not (0 <= src_device_id <= 255 and 0 <= dst_device_id <= 255):
        raise ValueError("device ids must be in 0..255")
    if not (0 <= ping.mode <= 255 and 0 <= ping.gain_setting <= 255):
        raise ValueError("mode and gain_setting must be in 0..255")
    for name, v in (
        ("angle_rad", ping.angle_rad),
        ("sample_period_s", ping.sample_period_s),
        ("transmit_duration_s", ping.transmit_duration_s),
        ("transmit_frequency_hz", ping.transmit_frequency_hz),
    ):
        if not math.isfinite(v):
            raise ValueError(f"{name} is not finite")
    angle = round(ping.angle_rad * GRADIANS_PER_TURN / (2.0 * math.pi)) % GRADIANS_PER_TURN
    n = _u16(len(ping.intensities), "number_of_samples")
    ticks = _u16(round(ping.sample_period_s / SAMPLE_TICK_S), "sample_period")
    if ticks == 0:
        raise ValueError("sample_period_s rounds to 0 ticks of 25 ns")
    values = (
        ping.mode,
        ping.gain_setting,
        angle,
        _u16(round(ping.transmit_duration_s * 1e6), "transmit_duration"),
        ticks,
        _u16(round(ping.transmit_frequency_hz * 1e-3), "transmit_frequency"),
        n,
        n,
    )
    payload = _STRUCTS[DEVICE_DATA_ID].pack(*values) + ping.intensities
    head = HEADER.pack(SYNC, len(payload), DEVICE_DATA_ID, src_device_id, dst_device_id)
    body = head + payload
    return body + CHECKSUM.pack(checksum(body))


@dataclass(frozen=True)
class Ping360Options:
    """``codec_options`` of a ``ping360`` source: ``max_payload_bytes``, the largest message
    payload accepted (a larger header is OVERSIZE; the protocol's length field is 16 bits)."""

    max_payload_bytes: int = opt(MAX_PAYLOAD_BYTES, lo=1, hi=0xFFFF)


class Ping360Codec:
    """Byte-stream parser for Ping360 messages (implements :class:`drivers.codecs.base.ByteCodec`).

    Every byte fed ends up in exactly one output, in order: the ``raw`` of a SonarPing or of a
    Rejection (so joining all ``raw`` gives back the stream). Resynchronisation:

    * bytes before a ``BR`` sync are GARBAGE;
    * a header whose payload_length exceeds ``max_payload_bytes`` is OVERSIZE;
    * a message whose checksum fails is CHECKSUM, or TRUNCATED when a complete valid message
      starts inside it (bytes were lost and the next message began early);
    * after OVERSIZE, CHECKSUM or TRUNCATED the rejection runs only up to the next ``BR``
      inside the bad candidate, and parsing resumes there: a good message that follows is never
      lost;
    * at flush, an unfinished message is TRUNCATED;
    * framing rejections next to each other (garbage, oversize, checksum, truncated: bytes that
      are no message) are ONE rejection, a garbage run (:class:`~drivers.codecs.framing.GarbageRun`),
      reported before the next message, at flush, or every 64 KiB: a flood of ``BR`` or of
      noise costs one rejection per 64 KiB, and the codec never holds more than that plus one
      message. A run of one piece keeps that piece's reason and detail.

    Decisions depend only on the bytes, never on how they were chunked: feeding byte by byte
    gives the same outputs as feeding all at once (only ``t_host_s`` differs). A message is held
    until its last byte arrives, so a corrupt length can delay the next good message by up to
    ``max_payload_bytes``.
    """

    def __init__(self, source: str, max_payload_bytes: int = MAX_PAYLOAD_BYTES) -> None:
        if not 0 < max_payload_bytes <= 0xFFFF:
            raise ConfigError(
                f"ping360: max_payload_bytes must be in 1..65535, got {max_payload_bytes}"
            )
        self.source = source
        self.max_payload_bytes = max_payload_bytes
        self._buf = bytearray()
        self._run = GarbageRun()
        self._counts: dict[str, int] = {}

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[Ping360Options]] = Ping360Options

    @property
    def held_bytes(self) -> int:
        """Bytes held between feeds (a partial packet, a garbage run): bounded under floods."""
        return len(self._buf) + len(self._run.data)

    @classmethod
    def from_config(cls, source: str, options: Ping360Options) -> Ping360Codec:
        """Build from parsed options."""
        return cls(source, max_payload_bytes=options.max_payload_bytes)

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> Ping360Codec:
        """Build from a config table (:class:`Ping360Options`); ConfigError on an unknown key
        or a bad value."""
        return cls.from_config(source, parse_options("ping360", Ping360Options, options))

    @property
    def counts(self) -> dict[str, int]:
        """How many frames (``"frames"``) and rejections (by reason value) were produced."""
        return dict(self._counts)

    def feed(self, data: bytes, t_host_s: float) -> Iterator[SonarPing | Rejection]:
        """Push bytes received at ``t_host_s``; yield pings completed and rejections made."""
        self._buf += data
        yield from self._parse(t_host_s, final=False)

    def flush(self, t_host_s: float) -> Iterator[SonarPing | Rejection]:
        """End of stream: decode what is complete, reject what can never complete."""
        yield from self._parse(t_host_s, final=True)
        yield from self._end_run()

    # -- internals -------------------------------------------------------------------------
    def _count(self, item: SonarPing | Rejection) -> SonarPing | Rejection:
        key = item.reason.value if isinstance(item, Rejection) else "frames"
        self._counts[key] = self._counts.get(key, 0) + 1
        return item

    def _reject(
        self, reason: RejectReason, detail: str, raw: bytes, t_host_s: float
    ) -> Iterator[SonarPing | Rejection]:
        """A framing rejection joins the garbage run (yields the runs it fills up)."""
        for run in self._run.add(raw, t_host_s, reason, detail):
            yield self._count(self._run_rejection(run))

    def _end_run(self) -> Iterator[SonarPing | Rejection]:
        """The garbage run so far, as one rejection (before a message, at flush)."""
        run = self._run.take()
        if run is not None:
            yield self._count(self._run_rejection(run))

    def _run_rejection(self, run: Run) -> Rejection:
        if run.fragments > 1:
            detail = (
                f"garbage run of {len(run.data)} bytes in {run.fragments} pieces (noise, cut, "
                "corrupt or over-long messages) with no good message between them"
            )
        elif run.reason is RejectReason.GARBAGE:
            detail = f"{len(run.data)} bytes outside any message"
        else:
            detail = run.first_detail
        return Rejection(self.source, run.t_host_s, run.reason, detail, run.data)

    def _take(self, n: int) -> bytes:
        """Remove and return the first ``n`` buffered bytes (before yielding anything made from
        them, so a consumer that stops iterating never sees them twice)."""
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _next_sync(self, begin: int, end: int, final: bool) -> int | None:
        """First index in [begin, end) where a message may start; ``end`` if none; None if the
        answer depends on a byte not received yet (a 'B' that is the last byte buffered)."""
        buf = self._buf
        j = buf.find(SYNC, begin, end + 1)
        if j != -1:
            return j
        if not final and end == len(buf) and end > begin and buf[end - 1] == _B:
            return None
        return end

    def _probe(self, at: int, final: bool) -> bool | None:
        """Whether a complete message with a valid checksum starts at ``at`` (None: not known
        yet, more bytes are needed)."""
        buf = self._buf
        if len(buf) < at + HEADER_BYTES:
            return False if final else None
        (payload_length,) = struct.unpack_from("<H", buf, at + 2)
        if payload_length > self.max_payload_bytes:
            return False
        end = at + OVERHEAD_BYTES + payload_length
        if len(buf) < end:
            return False if final else None
        (got,) = CHECKSUM.unpack_from(buf, end - 2)
        return got == checksum(buf[at : end - 2])

    def _parse(self, t_host_s: float, final: bool) -> Iterator[SonarPing | Rejection]:
        buf = self._buf
        while buf:
            # 1. Move bytes before the next sync to the garbage buffer.
            i = buf.find(SYNC)
            if i == -1:
                keep = 1 if (buf[-1] == _B and not final) else 0
                if len(buf) > keep:
                    yield from self._reject(
                        RejectReason.GARBAGE, "", self._take(len(buf) - keep), t_host_s
                    )
                return
            if i > 0:
                yield from self._reject(RejectReason.GARBAGE, "", self._take(i), t_host_s)

            # 2. The header: a length beyond the cap is a corrupt header, not a message to await.
            total = OVERHEAD_BYTES
            if len(buf) >= HEADER_BYTES:
                _, payload_length, message_id, _, _ = HEADER.unpack_from(buf)
                if payload_length > self.max_payload_bytes:
                    bulk = _br_prefix(buf) - HEADER_BYTES
                    if bulk >= 2:
                        # "BRBR...": every sync's header is "BRBRBRBR", oversize, cut at the next
                        # sync. Take all those whose header lies inside the run at once (the
                        # same pieces, one by one, would cost a loop per two bytes of a flood).
                        yield from self._reject(
                            RejectReason.OVERSIZE,
                            f"payload_length {payload_length} above cap {self.max_payload_bytes}",
                            self._take(bulk & ~1),
                            t_host_s,
                        )
                        continue
                    oversize_cut = self._next_sync(1, HEADER_BYTES, final)
                    if oversize_cut is None:  # byte 7 is a 'B': byte 8 tells if it is a sync
                        return
                    yield from self._reject(
                        RejectReason.OVERSIZE,
                        f"payload_length {payload_length} above cap {self.max_payload_bytes}",
                        self._take(oversize_cut),
                        t_host_s,
                    )
                    continue
                total += payload_length

            # 3. Wait for the whole message; at the end of the stream it will never complete.
            if len(buf) < total:
                if not final:
                    return
                cut = self._next_sync(1, len(buf), final) or len(buf)  # final: never None
                yield from self._reject(
                    RejectReason.TRUNCATED,
                    f"stream ended inside a message after {cut} bytes",
                    self._take(cut),
                    t_host_s,
                )
                continue
            (got,) = CHECKSUM.unpack_from(buf, total - 2)
            want = checksum(buf[: total - 2])
            if got != want:
                resync = self._next_sync(1, total, final)
                if resync is None:
                    return
                inner = self._probe(resync, final) if resync < total else False
                if inner is None:
                    return
                reason = RejectReason.TRUNCATED if inner else RejectReason.CHECKSUM
                detail = (
                    f"message {message_id} cut short after {resync} bytes by a new message"
                    if inner
                    else f"checksum 0x{got:04x}, computed 0x{want:04x}"
                )
                yield from self._reject(reason, detail, self._take(resync), t_host_s)
                continue

            # 4. A checked message: a ping, or a counted rejection (after the garbage before it).
            raw = self._take(total)
            yield from self._end_run()
            try:
                ping = _decode_payload(message_id, raw[HEADER_BYTES:-2], raw, self.source, t_host_s)
            except ParseError as err:
                yield self._count(rejection_from(err, self.source, t_host_s))
                continue
            yield self._count(ping)
