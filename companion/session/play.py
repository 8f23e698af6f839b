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

Sources whose clock is referenced to UTC (``clock.reference = "utc"`` in the session) carry
UTC time-of-day stamps; they are moved to the playback time (``utc="playback"``, the default;
:mod:`companion.session.restamp`), so a live bridge with the same clock setting sees fixes of
*now*, or written as recorded with ``utc="recorded"`` (``--keep-utc``).
"""

from __future__ import annotations

import logging
import math
import random
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from companion.session.format import SessionReader
from companion.session.restamp import LineRestamper, time_of_day_mapper
from drivers.codecs.slcan import SlcanDevice, slcan_encode
from drivers.errors import ConfigError, TransportError
from drivers.frames import Received
from drivers.source import SourceKind
from drivers.transports.base import Transport
from drivers.transports.pty import PtyTransport
from drivers.transports.registry import open_transport

log = logging.getLogger(__name__)

OutputKind = Literal["serial", "pty", "udp", "can", "slcan", "slcan-pty"]
_BYTE_KINDS = frozenset({"serial", "pty", "udp"})
_SLCAN_KINDS = frozenset({"slcan", "slcan-pty"})
_SERIAL_KEYS = frozenset({"baudrate", "bytesize", "parity", "stopbits", "rtscts", "xonxoff"})
# python-can interfaces that pass an error frame through unchanged. A real controller cannot
# be told to transmit one (socketcan would send a data frame with a strange ID instead).
_ERROR_FRAME_INTERFACES = frozenset({"virtual"})
# Idle waits are cut into slices this long so pty/SLCAN input gets drained while waiting.
_POLL_SLICE_S = 0.05
_RESERVOIR = 65536


# ---------------------------------------------------------------------------------------------
# Transport strings


@dataclass(frozen=True)
class OutputSpec:
    """A parsed ``TRANSPORT`` string: its kind and the transport table it opens
    (:mod:`drivers.transports.registry`, as a config's ``transport = {...}``)."""

    kind: OutputKind
    table: Mapping[str, Any]
    text: str = ""

    @property
    def source_kind(self) -> SourceKind:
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
        return OutputSpec(pty_kind, {"type": "pty", "link": rest or None}, text)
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
        return OutputSpec(line_kind, {"type": "serial", "port": path, **opts}, text)
    if scheme == "udp":
        host, _, port_text = rest.rpartition(":")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        try:
            port = int(port_text)
        except ValueError:
            port = -1
        if not host or not 0 < port < 65536:
            raise ConfigError(f"transport {text!r}: use udp:HOST:PORT with PORT in 1..65535")
        # Sent from an ephemeral port on the loopback when the target is on it.
        bind = "::" if ":" in host else "0.0.0.0"
        if host in ("127.0.0.1", "localhost"):
            bind = "127.0.0.1"
        elif host == "::1":
            bind = "::1"
        table = {"type": "udp", "host": bind, "port": 0, "send_to_host": host, "send_to_port": port}
        return OutputSpec("udp", table, text)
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
        known = {"bitrate", "tty_baudrate", "receive_own_messages", "sleep_after_open"}
        extra = {k: v for k, v in opts.items() if k not in known}
        table = {
            "type": "can",
            "interface": interface,
            "channel": channel,
            **{k: v for k, v in opts.items() if k in known},
            **({"options": extra} if extra else {}),
        }
        return OutputSpec("can", table, text)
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
# Outputs


class Output:
    """Where one recorded source goes: a transport of :mod:`drivers.transports`, and, for CAN
    frames over a byte line (``slcan``), the adapter side of SLCAN answering the reader."""

    def __init__(self, spec: OutputSpec, transport: Transport) -> None:
        self.spec = spec
        self.transport = transport
        self._slcan = SlcanDevice() if spec.kind in ("slcan", "slcan-pty") else None
        self.carries_error_frames = (
            spec.kind == "can" and spec.table.get("interface") in _ERROR_FRAME_INTERFACES
        )

    @property
    def description(self) -> str:
        d = self.transport.describe()
        return f"slcan over {d}" if self._slcan is not None else d

    @property
    def path(self) -> str | None:
        """A new pty's slave path (what a reader opens), else None."""
        return self.transport.path if isinstance(self.transport, PtyTransport) else None

    def open(self) -> None:
        self.transport.open()

    def send(self, rec: Received) -> int:
        """Write one record; return the bytes dropped. ValueError if it cannot be carried."""
        if rec.can is None:
            return self.transport.write(rec.data)
        if self._slcan is None:
            self.transport.send(rec.can)
            return 0
        self.poll()
        return self.transport.write(slcan_encode(rec.can))

    def poll(self) -> None:
        """Read what the reader wrote towards the "sensor": SLCAN commands are answered, the
        rest (a reader's configuration commands) is discarded."""
        if self.spec.kind == "can" or self.spec.kind == "udp":
            return
        rec = self.transport.read(0.0)
        if rec is None:
            return
        if self._slcan is not None:
            reply = self._slcan.feed(rec.data)
            if reply:
                self.transport.write(reply)
        else:
            log.debug("%s: reader sent %d bytes (ignored)", self.description, len(rec.data))

    def close(self) -> None:
        self.transport.close()


def open_output(spec: OutputSpec, source: str = "play") -> Output:
    """The output an :class:`OutputSpec` names, opened (TransportError if the OS refuses)."""
    kind: SourceKind = "bytes" if spec.kind in _BYTE_KINDS or spec.kind in _SLCAN_KINDS else "can"
    out = Output(spec, open_transport(source, kind, spec.table, prefix=f"--map {spec.text}"))
    out.open()
    return out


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

    @property
    def sample_size(self) -> int:
        """How many errors the reservoir holds (at most its size, however long the playback)."""
        return len(self._sample)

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
        utc: Literal["playback", "recorded"] = "playback",
    ) -> None:
        """Check the session and mapping; ConfigError/SessionError before anything is opened.

        ``utc``: UTC time-of-day stamps of UTC-referenced sources moved to the playback time
        (``"playback"``) or written as recorded (``"recorded"``).
        """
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
        if utc not in ("playback", "recorded"):
            raise ConfigError(f"utc must be 'playback' or 'recorded', got {utc!r}")
        #: Sources whose UTC stamps are moved to the playback time.
        self.restamped: list[str] = []
        self._restampers: dict[str, LineRestamper] = {}
        utc_sources = [
            n
            for n, spec in self.specs.items()
            if spec.source_kind == "bytes" and sources[n].clock.get("reference") == "utc"
        ]
        if utc == "playback" and utc_sources:
            if self.reader.utc_anchor is None:
                log.warning(
                    "%s: the session has no UTC anchor: UTC stamps of %s are played as recorded",
                    session,
                    ", ".join(utc_sources),
                )
            else:
                for n in utc_sources:  # recorded from UDP: every record is whole datagrams
                    udp = sources[n].transport.get("type") == "udp"
                    self._restampers[n] = LineRestamper(datagrams=udp)
                self.restamped = utc_sources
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
                self.outputs[name] = open_output(spec, name)
        except BaseException:
            self.close()
            raise
        return {n: o.description for n, o in self.outputs.items()}

    def _records(self) -> Iterator[Received]:
        """One pass: the merged records inside the --start/--end window."""
        t0: float | None = None
        for rec in self.reader.iter_merged():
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

    def _restamp(self, rec: Received, to_playback: Callable[[float], float]) -> Received | None:
        """``rec`` with its UTC stamps moved to the playback time (None: nothing to write
        yet, an unfinished line is held); ``rec`` itself for sources not restamped."""
        restamper = self._restampers.get(rec.source)
        anchor = self.reader.utc_anchor
        if restamper is None or anchor is None or rec.can is not None:
            return rec
        recorded_unix = anchor[0] + (rec.t_host_s - anchor[1])
        data = restamper.feed(rec.data, time_of_day_mapper(recorded_unix, to_playback))
        if not data:
            return None
        return Received(rec.source, rec.t_host_s, data)

    def _send(self, name: str, out: Output, rec: Received, stats: PlayStats) -> None:
        if rec.can is not None and rec.can.is_error_frame and not out.carries_error_frames:
            stats.skipped_error_frames[name] += 1
            return
        size = len(rec.data) if rec.can is None else len(rec.can.data)
        try:
            # Player.__init__ checked that every output carries its source's kind.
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
                    to_playback = self._utc_map(base, t_first)
                due_rel = (rec.t_host_s - t_first) / self.speed
                due = base + due_rel
                if not self._wait_until(due, stop):
                    stats.stopped = True
                    break
                # Lateness is taken as the write starts: what follows is the line's own time.
                stats.lateness.add(self._clock() - due)
                to_send = self._restamp(rec, to_playback)
                if to_send is not None:
                    self._send(rec.source, out, to_send, stats)
                last_due_rel = due_rel
                played += 1
            for name, restamper in self._restampers.items():
                rest = restamper.flush()  # an unfinished last line: as recorded
                if rest and name in self.outputs:
                    self._send(name, self.outputs[name], Received(name, t_first, rest), stats)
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

    def _utc_map(self, base: float, t_first: float) -> Callable[[float], float]:
        """Recorded Unix seconds -> playback Unix seconds for a pass whose first record (host
        time ``t_first``) is due at ``base`` on the monotonic clock."""
        anchor = self.reader.utc_anchor
        wall_base = time.time() + (base - self._clock())
        u_first = 0.0 if anchor is None else anchor[0] + (t_first - anchor[1])
        speed = self.speed
        return lambda u: wall_base + (u - u_first) / speed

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
    utc: Literal["playback", "recorded"] = "playback",
    on_outputs: Callable[[Mapping[str, Output]], None] | None = None,
) -> PlayStats:
    """Open the outputs, call ``on_outputs(source -> Output)`` and ``on_open(source ->
    description)``, wait ``wait_ready_s``, play.

    Raises ConfigError (bad mapping), SessionError (bad session), TransportError (an output
    that cannot be opened). Errors while writing are counted in the returned stats instead.
    """
    stop = stop_event or threading.Event()
    with Player(
        path, mapping, speed=speed, loop=loop, start_s=start_s, end_s=end_s, utc=utc
    ) as player:
        opened = player.open()
        if on_outputs is not None:
            on_outputs(player.outputs)
        if on_open is not None:
            on_open(opened)
        if wait_ready_s > 0 and stop.wait(wait_ready_s):
            stats = PlayStats()
            stats.stopped = True
            return stats
        return player.play(stop)
