"""``companion play``: write a recorded session back onto real transports, with its timing.

This is the bench half of record/replay (what can-utils' ``canplayer`` does for CAN): each
recorded source is mapped onto an output (``--map ins=pty --map dvl=slcan-pty``) and every
chunk or frame is written there when it is due, on the monotonic clock, relative to the first
record played. ``companion run`` (or any other reader) on the far side then sees the same
bytes and frames, with the same spacing, as it would from the sensors.

Outputs (``TRANSPORT`` strings):

``serial:PATH[,BAUD][,key=value...]`` or a bare ``/dev/...`` path
    an existing serial port or pty slave (pyserial; keys: baudrate, bytesize, parity,
    stopbits, rtscts, xonxoff)
``pty[:LINK]``
    a new pseudo-terminal; its slave path is printed (and symlinked at LINK if given)
``udp:HOST:PORT``
    one datagram per recorded chunk (``udp:[::1]:PORT`` for IPv6)
``can:INTERFACE:CHANNEL[,key=value...]``
    any python-can interface: ``can:socketcan:can0``, ``can:virtual:bench`` (in-process)
``slcan:PATH[,BAUD]`` / ``slcan-pty[:LINK]``
    CAN frames as SLCAN ASCII (``t``/``T``/``r``/``R`` lines) over a serial line or a new
    pty, read on the far side with python-can's ``slcan`` interface: this is how CAN crosses
    processes on a machine without vcan

Error frames go only where they can be carried (python-can ``virtual``); elsewhere they are
counted and skipped, as are records of sources that are not mapped. A pty whose reader does not
keep up drops bytes (counted) instead of stalling the timeline, as a real UART would.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import heapq
import logging
import math
import os
import random
import select
import signal
import sys
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Literal, Protocol

from companion.session.format import ByteRecord, CanRecord, Record, SessionReader
from drivers.errors import ConfigError, TransportError
from drivers.transports import PythonCanTransport, SerialTransport, UdpTransport

log = logging.getLogger(__name__)

OutputKind = Literal["serial", "pty", "udp", "can", "slcan", "slcan-pty"]
_BYTE_KINDS = frozenset({"serial", "pty", "udp"})
_SERIAL_KEYS = frozenset({"baudrate", "bytesize", "parity", "stopbits", "rtscts", "xonxoff"})
# python-can interfaces that pass an error frame through unchanged. A real controller cannot
# be told to transmit one (socketcan would send a data frame with a strange ID instead).
_ERROR_FRAME_INTERFACES = frozenset({"virtual"})
# How long a full pty buffer may hold up the timeline before the rest of a chunk is dropped.
_PTY_GRACE_S = 0.2
# Idle waits are cut into slices this long so pty/SLCAN input gets drained while waiting.
_POLL_SLICE_S = 0.05
_RESERVOIR = 65536


# ---------------------------------------------------------------------------------------------
# Transport strings


@dataclass(frozen=True)
class OutputSpec:
    """A parsed ``TRANSPORT`` string (see the module docstring for the grammar)."""

    kind: OutputKind
    target: str = ""
    port: int = 0
    options: Mapping[str, Any] = field(default_factory=dict)
    text: str = ""

    @property
    def source_kind(self) -> Literal["bytes", "can"]:
        """Which kind of recorded source this output carries."""
        return "bytes" if self.kind in _BYTE_KINDS else "can"


def _value(text: str) -> Any:
    """``key=value`` option values: int, float, true/false, else the string."""
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def _options(text: str, items: Sequence[str], positional: str | None) -> dict[str, Any]:
    """Parse ``,BAUD`` / ``,key=value`` suffixes; ConfigError naming the transport."""
    out: dict[str, Any] = {}
    for i, item in enumerate(items):
        if "=" not in item:
            if i == 0 and positional is not None:
                try:
                    out[positional] = int(item)
                except ValueError:
                    raise ConfigError(
                        f"transport {text!r}: {positional} must be an integer, got {item!r}"
                    ) from None
                continue
            raise ConfigError(f"transport {text!r}: expected key=value, got {item!r}")
        key, _, value = item.partition("=")
        if not key:
            raise ConfigError(f"transport {text!r}: empty option name in {item!r}")
        out[key] = _value(value)
    return out


def parse_output(text: str) -> OutputSpec:
    """Parse a ``TRANSPORT`` string; ConfigError with the accepted forms if it is not one."""
    forms = (
        "serial:PATH[,BAUD], /dev/PATH, pty[:LINK], udp:HOST:PORT, "
        "can:INTERFACE:CHANNEL[,key=value], slcan:PATH[,BAUD], slcan-pty[:LINK]"
    )
    if not text:
        raise ConfigError(f"empty transport; use one of {forms}")
    text_ = "serial:" + text if text.startswith("/") else text
    scheme, sep, rest = text_.partition(":")
    if scheme in ("pty", "slcan-pty"):
        if sep and not rest:
            raise ConfigError(f"transport {text!r}: give a link path after ':' or none at all")
        pty_kind: OutputKind = "pty" if scheme == "pty" else "slcan-pty"
        return OutputSpec(pty_kind, target=rest, text=text)
    if not sep or not rest:
        raise ConfigError(f"transport {text!r} is not one of {forms}")
    if scheme in ("serial", "slcan"):
        path, *items = rest.split(",")
        if not path:
            raise ConfigError(f"transport {text!r}: no port path")
        opts = _options(text, items, "baudrate")
        if scheme == "slcan" and set(opts) - {"baudrate"}:
            raise ConfigError(f"transport {text!r}: slcan takes only a baud rate")
        unknown = sorted(set(opts) - _SERIAL_KEYS)
        if unknown:
            raise ConfigError(
                f"transport {text!r}: unknown serial option(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(_SERIAL_KEYS))}"
            )
        line_kind: OutputKind = "serial" if scheme == "serial" else "slcan"
        return OutputSpec(line_kind, target=path, options=opts, text=text)
    if scheme == "udp":
        host, _, port_text = rest.rpartition(":")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        try:
            port = int(port_text)
        except ValueError:
            port = -1
        if not host or not 0 < port < 65536:
            raise ConfigError(f"transport {text!r}: use udp:HOST:PORT with PORT in 1..65535")
        return OutputSpec("udp", target=host, port=port, text=text)
    if scheme == "can":
        interface, _, chan_opts = rest.partition(":")
        channel, *items = chan_opts.split(",")
        if not interface or not channel:
            raise ConfigError(f"transport {text!r}: use can:INTERFACE:CHANNEL")
        if interface == "udp_multicast":
            raise ConfigError(
                f"transport {text!r}: interface 'udp_multicast' is not allowed "
                "(it sends to a multicast group); use socketcan, slcan or virtual"
            )
        opts = _options(text, items, None)
        opts["channel"] = channel
        return OutputSpec("can", target=interface, options=opts, text=text)
    raise ConfigError(f"transport {text!r} is not one of {forms}")


def parse_mapping(items: Sequence[str]) -> dict[str, str]:
    """``SOURCE=TRANSPORT`` items (the ``--map`` arguments) as a dict; ConfigError if malformed."""
    out: dict[str, str] = {}
    for item in items:
        source, sep, transport = item.partition("=")
        if not sep or not source or not transport:
            raise ConfigError(f"--map {item!r}: use SOURCE=TRANSPORT, e.g. ins=pty")
        if source in out:
            raise ConfigError(f"--map: source {source!r} is mapped twice")
        out[source] = transport
    return out


# ---------------------------------------------------------------------------------------------
# SLCAN


def slcan_encode(
    arbitration_id: int, *, is_extended_id: bool, is_remote_frame: bool, dlc: int, data: bytes
) -> bytes:
    """One classic CAN frame as an SLCAN line (``t``/``T``/``r``/``R`` ... ``\\r``).

    Raises ValueError for what SLCAN cannot carry: DLC or data over 8 bytes, an identifier
    out of range. (Error frames have no SLCAN form; the caller skips them.)
    """
    if not 0 <= dlc <= 8 or len(data) > 8:
        raise ValueError(f"SLCAN carries classic CAN only (DLC 0..8), got dlc={dlc}")
    limit = 0x1FFFFFFF if is_extended_id else 0x7FF
    if not 0 <= arbitration_id <= limit:
        raise ValueError(f"identifier 0x{arbitration_id:X} out of range")
    ident = f"{arbitration_id:08X}" if is_extended_id else f"{arbitration_id:03X}"
    if is_remote_frame:
        return f"{'R' if is_extended_id else 'r'}{ident}{dlc}\r".encode("ascii")
    return f"{'T' if is_extended_id else 't'}{ident}{len(data)}{data.hex().upper()}\r".encode(
        "ascii"
    )


def slcan_reply(command: bytes) -> bytes:
    """What an SLCAN adapter answers to one host command (without its ``\\r``).

    Set-up commands (open, close, bit rate, filters, time stamps) are acknowledged with
    ``\\r``; a frame the reader asks to transmit with ``z``/``Z`` (and then discarded: the
    recording is the only talker); version and serial-number queries get a plausible
    answer; anything else BEL.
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


# ---------------------------------------------------------------------------------------------
# Outputs


class _Line(Protocol):
    """A byte line an output writes to (a pty master, a serial port, a UDP socket)."""

    description: str

    def write(self, data: bytes) -> int:
        """Write ``data``; return how many bytes were dropped (0 normally)."""
        ...

    def read_available(self) -> bytes:
        """Whatever the far side wrote to us (never blocks)."""
        ...

    def close(self) -> None: ...


class PtyLine:
    """A new pseudo-terminal: we write the master side, a reader opens :attr:`path`.

    The slave side is put in raw mode (no echo, no CR/LF translation: SLCAN ends lines with
    CR) and kept open by us, so a reader that closes and reopens it (a service restart)
    finds the same pty, and writes never fail with EIO while nobody is attached.
    """

    def __init__(self, link: str | None = None, *, grace_s: float = _PTY_GRACE_S) -> None:
        try:
            self._master, self._slave = os.openpty()
        except OSError as e:
            raise TransportError(f"pty: cannot create one: {e}") from e
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._grace_s = grace_s
        self.link: Path | None = None
        if link:
            p = Path(link)
            if p.exists() and not p.is_symlink():
                self._close_fds()
                raise ConfigError(f"pty:{link}: {link} exists and is not a symlink; not replacing")
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            try:
                p.symlink_to(self.path)
            except OSError as e:
                self._close_fds()
                raise TransportError(f"pty: cannot link {link} -> {self.path}: {e}") from e
            self.link = p
        self.description = f"pty {self.path}" + (f" (link {link})" if link else "")

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        deadline: float | None = None
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            except OSError as e:
                raise TransportError(f"{self.description}: {e}") from e
            now = time.monotonic()
            if deadline is None:
                deadline = now + self._grace_s
            if now >= deadline:
                return len(view)
            select.select([], [self._master], [], deadline - now)
        return 0

    def read_available(self) -> bytes:
        chunks = []
        while True:
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno == errno.EIO:
                    break
                raise TransportError(f"{self.description}: {e}") from e
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def close(self) -> None:
        if self.link is not None:
            with contextlib.suppress(OSError):
                if self.link.is_symlink() and os.readlink(self.link) == self.path:
                    self.link.unlink()
            self.link = None
        self._close_fds()
        self._master = self._slave = -1


class _SerialLine:
    """An existing serial port through :class:`drivers.transports.SerialTransport`."""

    def __init__(self, path: str, options: Mapping[str, Any]) -> None:
        self._t = SerialTransport(path, **dict(options))
        baud = options.get("baudrate")
        self.description = f"serial {path}" + (f" at {baud} Bd" if baud else "")

    def write(self, data: bytes) -> int:
        self._t.write(data)
        return 0

    def read_available(self) -> bytes:
        return self._t.read(0.0)

    def close(self) -> None:
        self._t.close()


class _UdpLine:
    """Datagrams to HOST:PORT from an ephemeral local port (one chunk, one datagram)."""

    def __init__(self, host: str, port: int) -> None:
        bind = "::" if ":" in host else "0.0.0.0"
        if host in ("127.0.0.1", "localhost"):
            bind = "127.0.0.1"
        elif host == "::1":
            bind = "::1"
        self._t = UdpTransport(bind, 0, send_to_host=host, send_to_port=port)
        self.description = f"udp {host}:{port}"

    def write(self, data: bytes) -> int:
        self._t.write(data)
        return 0

    def read_available(self) -> bytes:
        return b""

    def close(self) -> None:
        self._t.close()


class ByteOutput:
    """Where a byte source's chunks go."""

    carries_error_frames = False

    def __init__(self, line: _Line) -> None:
        self.line = line
        self.description = line.description
        self.path: str | None = line.path if isinstance(line, PtyLine) else None

    def send(self, rec: ByteRecord) -> int:
        """Write one chunk; return the bytes dropped."""
        return self.line.write(rec.data)

    def poll(self) -> None:
        """Discard what the reader wrote towards the "sensor" (config commands and such)."""
        data = self.line.read_available()
        if data:
            log.debug("%s: reader sent %d bytes (ignored)", self.description, len(data))

    def close(self) -> None:
        self.line.close()


class SlcanOutput:
    """CAN frames as SLCAN lines over a byte line; answers the reader's set-up commands."""

    carries_error_frames = False

    def __init__(self, line: _Line) -> None:
        self.line = line
        self.description = f"slcan over {line.description}"
        self.path: str | None = line.path if isinstance(line, PtyLine) else None
        self._pending = b""

    def send(self, rec: CanRecord) -> int:
        """Write one frame; return the bytes dropped. ValueError if SLCAN cannot carry it."""
        self.poll()
        return self.line.write(
            slcan_encode(
                rec.arbitration_id,
                is_extended_id=rec.is_extended_id,
                is_remote_frame=rec.is_remote_frame,
                dlc=rec.dlc,
                data=rec.data,
            )
        )

    def poll(self) -> None:
        """Read the reader's commands (``O\\r``, ``S6\\r``, ...) and answer each one."""
        self._pending += self.line.read_available()
        while True:
            cut = self._pending.find(b"\r")
            if cut < 0:
                break
            command, self._pending = self._pending[:cut], self._pending[cut + 1 :]
            reply = slcan_reply(command.strip(b"\n"))
            if reply:
                self.line.write(reply)
        self._pending = self._pending[-64:]

    def close(self) -> None:
        self.line.close()


class CanOutput:
    """A python-can bus (:class:`drivers.transports.PythonCanTransport`)."""

    path: str | None = None

    def __init__(self, interface: str, options: Mapping[str, Any]) -> None:
        import can

        opts = dict(options)
        channel = str(opts.pop("channel"))
        self._t = PythonCanTransport(interface, channel, time.monotonic, **opts)
        self._message = can.Message
        self.carries_error_frames = interface in _ERROR_FRAME_INTERFACES
        self.description = f"can {interface}:{channel}"

    def send(self, rec: CanRecord) -> int:
        self._t.send(
            self._message(
                arbitration_id=rec.arbitration_id,
                is_extended_id=rec.is_extended_id,
                is_remote_frame=rec.is_remote_frame,
                is_error_frame=rec.is_error_frame,
                dlc=rec.dlc,
                data=rec.data,
            )
        )
        return 0

    def poll(self) -> None:
        return None

    def close(self) -> None:
        self._t.close()


Output = ByteOutput | SlcanOutput | CanOutput


def open_output(spec: OutputSpec) -> Output:
    """Open what an :class:`OutputSpec` names (TransportError if the OS refuses)."""
    if spec.kind == "pty":
        return ByteOutput(PtyLine(spec.target or None))
    if spec.kind == "serial":
        return ByteOutput(_SerialLine(spec.target, spec.options))
    if spec.kind == "udp":
        return ByteOutput(_UdpLine(spec.target, spec.port))
    if spec.kind == "slcan-pty":
        return SlcanOutput(PtyLine(spec.target or None))
    if spec.kind == "slcan":
        return SlcanOutput(_SerialLine(spec.target, spec.options))
    return CanOutput(spec.target, spec.options)


# ---------------------------------------------------------------------------------------------
# Statistics


class LatenessStats:
    """|actual - due| of every write, in seconds: count, max, and a uniform sample for percentiles.

    The sample is a fixed-size reservoir (Vitter's algorithm R, seeded), so a looped playback
    of any length uses bounded memory and still gives honest percentiles.
    """

    def __init__(self, size: int = _RESERVOIR, seed: int = 0) -> None:
        self.count = 0
        self.max_s = 0.0
        self._size = size
        self._sample: list[float] = []
        self._rng = random.Random(seed)

    def add(self, error_s: float) -> None:
        e = abs(error_s)
        self.count += 1
        self.max_s = max(self.max_s, e)
        if len(self._sample) < self._size:
            self._sample.append(e)
        else:
            j = self._rng.randrange(self.count)
            if j < self._size:
                self._sample[j] = e

    def quantile_s(self, q: float) -> float:
        """Nearest-rank quantile (``q`` in 0..1) of the sample; 0.0 when nothing was written."""
        if not self._sample:
            return 0.0
        s = sorted(self._sample)
        return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]

    @property
    def p50_s(self) -> float:
        return self.quantile_s(0.50)

    @property
    def p99_s(self) -> float:
        return self.quantile_s(0.99)


@dataclass
class PlayStats:
    """What a playback wrote, per source, and how well it kept time."""

    sent: Counter[str] = field(default_factory=Counter)
    bytes_sent: Counter[str] = field(default_factory=Counter)
    dropped_bytes: Counter[str] = field(default_factory=Counter)
    skipped_unmapped: Counter[str] = field(default_factory=Counter)
    skipped_error_frames: Counter[str] = field(default_factory=Counter)
    skipped_unencodable: Counter[str] = field(default_factory=Counter)
    transport_errors: Counter[str] = field(default_factory=Counter)
    torn_lines: int = 0
    passes: int = 0
    duration_s: float = 0.0
    stopped: bool = False
    lateness: LatenessStats = field(default_factory=LatenessStats)


# ---------------------------------------------------------------------------------------------
# Player


class Player:
    """Plays one session onto mapped outputs: :meth:`open`, then :meth:`play`, then :meth:`close`.

    Opening first lets a caller attach readers to new ptys before the clock starts (pyserial
    flushes a port's input when it opens it, so anything written earlier would be lost).
    """

    def __init__(
        self,
        session: str | Path,
        mapping: Mapping[str, str],
        *,
        speed: float = 1.0,
        loop: bool = False,
        start_s: float | None = None,
        end_s: float | None = None,
    ) -> None:
        """Check the session and mapping; ConfigError/SessionError before anything is opened."""
        if not speed > 0:
            raise ConfigError(f"--speed must be > 0, got {speed}")
        if start_s is not None and start_s < 0:
            raise ConfigError(f"--start must be >= 0 s, got {start_s}")
        if end_s is not None and start_s is not None and end_s <= start_s:
            raise ConfigError(f"--end ({end_s} s) must be after --start ({start_s} s)")
        self.reader = SessionReader(session)
        self.session = Path(session)
        sources = self.reader.sources
        listing = ", ".join(f"{n} ({s.kind})" for n, s in sources.items())
        if not mapping:
            raise ConfigError(f"nothing to play: map at least one of {listing}")
        self.specs: dict[str, OutputSpec] = {}
        for name, text in mapping.items():
            if name not in sources:
                raise ConfigError(
                    f"--map {name}=...: no source {name!r}; the session has {listing}"
                )
            spec = parse_output(text)
            kind = sources[name].kind
            if spec.source_kind != kind:
                hint = (
                    "use can:..., slcan:... or slcan-pty"
                    if kind == "can"
                    else "use pty, serial:... or udp:..."
                )
                raise ConfigError(
                    f"--map {name}={text}: {name} is a {kind} source and {spec.kind} carries "
                    f"{spec.source_kind}; {hint}"
                )
            self.specs[name] = spec
        self.unmapped = [n for n in sources if n not in self.specs]
        self.speed = speed
        self.loop = loop
        self.start_s = start_s
        self.end_s = end_s
        self._clock = time.monotonic
        self.outputs: dict[str, Output] = {}

    def open(self) -> dict[str, str]:
        """Open every output; source -> description (a new pty's slave path is in it)."""
        try:
            for name, spec in self.specs.items():
                self.outputs[name] = open_output(spec)
        except BaseException:
            self.close()
            raise
        return {n: o.description for n, o in self.outputs.items()}

    def _merged(self) -> Iterator[Record]:
        """All sources merged by host time, ties in manifest order.

        Not ``SessionReader.iter_merged``: that one raises TypeError when two sources have a
        record at the same time and index (its generator binds the source name late).
        """
        order = {n: i for i, n in enumerate(self.reader.sources)}
        streams = [self.reader.iter_source(n) for n in self.reader.sources]
        return heapq.merge(*streams, key=lambda r: (r.t_host_s, order[r.source]))

    def _records(self) -> Iterator[Record]:
        """One pass: the merged records inside the --start/--end window."""
        t0: float | None = None
        for rec in self._merged():
            if t0 is None:
                t0 = rec.t_host_s
            rel = rec.t_host_s - t0
            if self.start_s is not None and rel < self.start_s:
                continue
            if self.end_s is not None and rel > self.end_s:
                return
            yield rec

    def _poll(self) -> None:
        for out in self.outputs.values():
            try:
                out.poll()
            except TransportError as e:
                log.debug("%s: %s", out.description, e)

    def _wait_until(self, due: float, stop: threading.Event) -> bool:
        """Sleep (no busy loop) until ``due`` on the clock; False if ``stop`` was set."""
        while True:
            remaining = due - self._clock()
            if remaining <= 0:
                return not stop.is_set()
            if stop.wait(min(remaining, _POLL_SLICE_S)):
                return False
            if remaining > _POLL_SLICE_S:
                self._poll()

    def _send(self, name: str, out: Output, rec: Record, stats: PlayStats) -> None:
        if isinstance(rec, CanRecord) and rec.is_error_frame and not out.carries_error_frames:
            stats.skipped_error_frames[name] += 1
            return
        size = len(rec.data)
        try:
            # Player.__init__ checked that every output carries its source's kind.
            if isinstance(out, ByteOutput):
                assert isinstance(rec, ByteRecord)
                dropped = out.send(rec)
            else:
                assert isinstance(rec, CanRecord)
                dropped = out.send(rec)
        except ValueError as e:
            stats.skipped_unencodable[name] += 1
            log.debug("%s: %s", out.description, e)
            return
        except TransportError as e:
            stats.transport_errors[name] += 1
            if stats.transport_errors[name] == 1:
                log.warning("%s: %s (counting further errors)", out.description, e)
            return
        stats.sent[name] += 1
        stats.bytes_sent[name] += size - min(dropped, size)
        stats.dropped_bytes[name] += dropped

    def play(self, stop: threading.Event | None = None) -> PlayStats:
        """Write every record when it is due; returns when done, or soon after ``stop`` is set.

        The first record played is written at once; record *i* is due
        ``(t_i - t_first) / speed`` seconds later. With ``loop`` the next pass starts right
        after the last record of the previous one, until ``stop``.
        """
        if not self.outputs:
            self.open()
        stop = stop or threading.Event()
        stats = PlayStats()
        started = self._clock()
        offset = 0.0  # seconds of playback time before this pass
        while True:
            if stop.is_set():
                stats.stopped = True
                break
            base: float | None = None
            t_first = 0.0
            last_due_rel = 0.0
            played = 0
            for rec in self._records():
                out = self.outputs.get(rec.source)
                if out is None:
                    if stats.passes == 0:
                        stats.skipped_unmapped[rec.source] += 1
                    continue
                if base is None:
                    base = started + offset if stats.passes else self._clock()
                    t_first = rec.t_host_s
                due_rel = (rec.t_host_s - t_first) / self.speed
                due = base + due_rel
                if not self._wait_until(due, stop):
                    stats.stopped = True
                    break
                # Lateness is taken as the write starts: what follows is the line's own time.
                stats.lateness.add(self._clock() - due)
                self._send(rec.source, out, rec, stats)
                last_due_rel = due_rel
                played += 1
            if stats.passes == 0:
                stats.torn_lines = len(self.reader.torn)
            if stats.stopped:
                break
            stats.passes += 1
            if played == 0 or not self.loop:
                break
            assert base is not None
            offset = base - started + last_due_rel
        self._poll()
        stats.duration_s = self._clock() - started
        return stats

    def close(self) -> None:
        """Close every output (removes pty links)."""
        for out in self.outputs.values():
            try:
                out.close()
            except (OSError, TransportError) as e:
                log.debug("%s: close: %s", out.description, e)
        self.outputs.clear()

    def __enter__(self) -> Player:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def play_session(
    path: str | Path,
    mapping: Mapping[str, str],
    *,
    speed: float = 1.0,
    loop: bool = False,
    start_s: float | None = None,
    end_s: float | None = None,
    wait_ready_s: float = 0.0,
    stop_event: threading.Event | None = None,
    on_open: Callable[[Mapping[str, str]], None] | None = None,
) -> PlayStats:
    """Open the outputs, call ``on_open(source -> description)``, wait ``wait_ready_s``, play.

    Raises ConfigError (bad mapping), SessionError (bad session), TransportError (an output
    that cannot be opened). Errors while writing are counted in the returned stats instead.
    """
    stop = stop_event or threading.Event()
    with Player(path, mapping, speed=speed, loop=loop, start_s=start_s, end_s=end_s) as player:
        opened = player.open()
        if on_open is not None:
            on_open(opened)
        if wait_ready_s > 0 and stop.wait(wait_ready_s):
            stats = PlayStats()
            stats.stopped = True
            return stats
        return player.play(stop)


# ---------------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``companion play`` (the lead registers the subcommand)."""
    parser.description = (
        "Write a recorded session back onto real transports with its original timing, "
        "so a reader (companion run) is tested exactly as against the sensors."
    )
    parser.add_argument("session", help="session directory (written by record, run or simulate)")
    parser.add_argument(
        "--map",
        dest="maps",
        action="append",
        default=[],
        metavar="SOURCE=TRANSPORT",
        help=(
            "where a source goes: pty[:LINK], serial:PATH[,BAUD], /dev/PATH, udp:HOST:PORT, "
            "can:INTERFACE:CHANNEL, slcan:PATH[,BAUD], slcan-pty[:LINK] (repeat per source; "
            "unmapped sources are skipped)"
        ),
    )
    parser.add_argument(
        "--speed", type=float, default=1.0, help="this many times faster (0.5: half speed)"
    )
    parser.add_argument("--loop", action="store_true", help="start over at the end, until stopped")
    parser.add_argument(
        "--start", type=float, default=None, metavar="S", help="skip the first S seconds"
    )
    parser.add_argument(
        "--end", type=float, default=None, metavar="S", help="stop S seconds into the session"
    )
    parser.add_argument(
        "--wait-ready",
        type=float,
        default=0.0,
        metavar="S",
        help="pause S seconds after opening (time to start a reader on a new pty)",
    )
    parser.add_argument("--quiet", action="store_true", help="print only the summary")


def format_summary(stats: PlayStats, sources: Sequence[str]) -> str:
    """The end-of-playback report: per source counts, then the timing error."""
    lines = []
    for n in sources:
        parts = [f"{stats.sent[n]} records", f"{stats.bytes_sent[n]} bytes"]
        for label, counter in (
            ("dropped bytes", stats.dropped_bytes),
            ("error frames skipped", stats.skipped_error_frames),
            ("unencodable skipped", stats.skipped_unencodable),
            ("transport errors", stats.transport_errors),
        ):
            if counter[n]:
                parts.append(f"{counter[n]} {label}")
        lines.append(f"  {n}: " + ", ".join(parts))
    for n, c in sorted(stats.skipped_unmapped.items()):
        lines.append(f"  {n}: not mapped, {c} records skipped")
    lat = stats.lateness
    lines.append(
        f"timing error |actual - due| over {lat.count} writes: p50 {lat.p50_s * 1e3:.3f} ms, "
        f"p99 {lat.p99_s * 1e3:.3f} ms, max {lat.max_s * 1e3:.3f} ms"
    )
    head = (
        f"played {sum(stats.sent.values())} records in {stats.duration_s:.2f} s, "
        f"{stats.passes} pass{'es' if stats.passes != 1 else ''}"
        + (" (stopped)" if stats.stopped else "")
    )
    if stats.torn_lines:
        head += f", {stats.torn_lines} torn lines skipped"
    return "\n".join([head, *lines])


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (main thread only); the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run(args: argparse.Namespace) -> int:
    """``companion play``: returns 0 (also when stopped by SIGINT/SIGTERM)."""
    mapping = parse_mapping(args.maps)
    stop = threading.Event()

    def on_open(opened: Mapping[str, str]) -> None:
        for name, desc in opened.items():
            print(f"{name} -> {desc}", flush=True)
        skipped = [n for n in sources if n not in opened]
        if skipped and not args.quiet:
            print(f"not mapped (skipped): {', '.join(skipped)}", flush=True)
        if args.wait_ready > 0 and not args.quiet:
            print(f"waiting {args.wait_ready:g} s for readers ...", flush=True)

    sources = list(SessionReader(args.session).sources)
    with _stop_on_signals(stop):
        stats = play_session(
            args.session,
            mapping,
            speed=args.speed,
            loop=args.loop,
            start_s=args.start,
            end_s=args.end,
            wait_ready_s=args.wait_ready,
            stop_event=stop,
            on_open=on_open,
        )
    print(format_summary(stats, [n for n in sources if n in mapping]), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m companion.session.play`` (same as ``companion play``)."""
    from drivers.errors import CompanionError

    parser = argparse.ArgumentParser(prog="companion play")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except CompanionError as e:
        print(f"companion play: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "ByteOutput",
    "CanOutput",
    "LatenessStats",
    "OutputSpec",
    "PlayStats",
    "Player",
    "PtyLine",
    "SlcanOutput",
    "add_arguments",
    "format_summary",
    "open_output",
    "parse_mapping",
    "parse_output",
    "play_session",
    "run",
    "slcan_encode",
    "slcan_reply",
]
