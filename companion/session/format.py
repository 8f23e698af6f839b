"""The session directory: what ``record`` writes, ``replay`` and ``inspect`` read.

Layout (documented for users in ``docs/session-format.md``)::

    SESSION/
      manifest.json             sources, codecs, transports, clock anchor, software version
      <source>.000.chunks       byte sources: one received chunk per line: "<t_host_s> <hex>"
      <source>.000.log          CAN sources: candump log lines "(<t_host_s>) <channel> <id>#<data>"
      <source>.001.chunks ...   rotation by size
      <source>.dbc              a copy of the DBC a CAN source was decoded with

Times are host monotonic seconds with microsecond resolution; ``manifest.json`` ties them to
UTC (``created_utc`` at ``monotonic_anchor_s``). Text lines keep the format readable with
``head`` and writable from a ten-line script, and a torn last line (power cut, ``kill -9``)
is detected and skipped on reading instead of corrupting the rest.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import heapq
import json
import math
import os
import re
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from companion import __version__
from drivers.codecs.numbers import finite_number, show
from drivers.errors import ParseError, SessionError
from drivers.frames import CanFrame, Received
from drivers.source import NAME_RE, SourceSpec

SESSION_FORMAT = "companion-session"
SESSION_VERSION = 1
MANIFEST = "manifest.json"
_SUFFIX: dict[str, str] = {"bytes": "chunks", "can": "log"}


#: What a session stores and yields: one received chunk or CAN frame with its host time.
Record = Received


@dataclass(frozen=True, slots=True)
class TornLine:
    """A line that could not be read back (torn by a crash, or hand-edited wrongly)."""

    source: str
    file: str
    line_no: int
    text: str


def utc_now_iso() -> str:
    """Current UTC time as ISO 8601 with a Z suffix and microseconds."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def format_t(t_host_s: float) -> str:
    """Host time as written in session files: fixed 6 decimals (microseconds)."""
    return f"{t_host_s:.6f}"


def format_can_line(
    t_host_s: float,
    channel: str,
    arbitration_id: int,
    *,
    is_extended_id: bool,
    is_error_frame: bool,
    is_remote_frame: bool,
    dlc: int,
    data: bytes,
) -> str:
    """One candump ``-L`` line, as can-utils and python-can's CanutilsLogReader read it."""
    if is_error_frame:
        ident = f"{0x20000000 | (arbitration_id & 0x1FFFFFFF):08X}"
    elif is_extended_id:
        ident = f"{arbitration_id & 0x1FFFFFFF:08X}"
    else:
        ident = f"{arbitration_id & 0x7FF:03X}"
    payload = "R" if is_remote_frame else data.hex().upper()
    if is_remote_frame and dlc:
        payload = f"R{dlc}"
    return f"({format_t(t_host_s)}) {channel} {ident}#{payload}\n"


_CAN_LINE = re.compile(
    r"^\((?P<t>-?\d+(?:\.\d+)?)\) (?P<ch>\S+) (?P<id>[0-9A-Fa-f]{1,8})#(?P<body>R\d?|[0-9A-Fa-f]*)(?: [RT])?$"
)
_CHUNK_LINE = re.compile(r"^(?P<t>-?\d+(?:\.\d+)?) (?P<hex>(?:[0-9a-fA-F]{2})+)$")


def parse_can_line(source: str, line: str) -> Received:
    """Parse one candump log line; ValueError if it is not one."""
    m = _CAN_LINE.match(line)
    if m is None:
        raise ValueError("not a candump log line")
    ident_text = m["id"]
    ident = int(ident_text, 16)
    is_error = len(ident_text) == 8 and bool(ident & 0x20000000)
    is_ext = len(ident_text) == 8 and not is_error
    body = m["body"]
    if body.startswith("R"):
        dlc = int(body[1:]) if len(body) > 1 else 0
        data = b""
        remote = True
    else:
        if len(body) % 2:
            raise ValueError("odd number of hex digits")
        data = bytes.fromhex(body)
        dlc = len(data)
        remote = False
    if len(data) > 8:
        raise ValueError("classic CAN carries at most 8 bytes")
    t = float(m["t"])
    if not math.isfinite(t):  # a 400-digit time: float() gives inf
        raise ValueError("time is not finite")
    frame = CanFrame(t, ident & 0x1FFFFFFF, is_ext, remote, is_error, dlc, data, m["ch"])
    return Received(source, t, b"", frame)


class _RotatingFile:
    """An append-only text file that rotates to ``<stem>.<NNN>.<suffix>`` by size.

    Lines go through a buffer and reach the OS at :meth:`sync`. What has not reached the disk
    is known line by line (``_pending``: payload bytes of each line since the last sync), so a
    failed write or sync can say exactly which records were lost: after the failure the
    file's size on disk tells how many whole pending lines made it (a line cut by a full disk
    is a torn last line, which the reader skips and reports).
    """

    def __init__(
        self,
        directory: Path,
        stem: str,
        suffix: str,
        max_bytes: int,
        index: int,
        fsyncer: _Fsyncer | None = None,
    ) -> None:
        self._dir = directory
        self._fsyncer = fsyncer
        self._stem = stem
        self._suffix = suffix
        self._max = max_bytes
        self.index = index
        self._pending: list[tuple[int, int]] = []  # (line bytes, payload bytes) since the sync
        self._fh: Any = None
        self._size = 0
        self._synced = 0
        self._open()

    def _open(self) -> None:
        path = self._dir / f"{self._stem}.{self.index:03d}.{self._suffix}"
        self._fh = open(path, "ab", buffering=1 << 16)  # noqa: SIM115 (closed in close())
        self._size = self._synced = self._fh.tell()

    def write(self, line: bytes, payload_bytes: int) -> None:
        """Append one line; OSError when the file system refuses it (see :meth:`lost`)."""
        if self._size and self._size + len(line) > self._max:
            if self._fsyncer is not None:  # the old file is synced in the background
                self.flush()
                self._fsyncer.submit([os.dup(self._fh.fileno())], queue=True)
            else:
                self.sync()
            self._fh.close()
            self._fh = None
            self.index += 1
            try:
                self._open()
            except OSError:  # not created: the next try reuses its number (no gap for readers)
                self.index -= 1
                raise
        self._pending.append((len(line), payload_bytes))
        self._fh.write(line)
        self._size += len(line)

    @property
    def pending(self) -> int:
        """Lines written since the last sync (not known to be on disk)."""
        return len(self._pending)

    def flush(self) -> None:
        """Hand the buffer to the OS (a ``kill -9`` loses nothing after this); OSError when the
        file system refuses it (a full disk says so here)."""
        self._fh.flush()
        self._synced = self._size
        self._pending.clear()

    def dup(self) -> int:
        """A new descriptor of the open file (for an fsync elsewhere; the caller closes it)."""
        return os.dup(self._fh.fileno())

    def sync(self) -> None:
        """Flush and fsync; OSError when the file system refuses it."""
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._synced = self._size
        self._pending.clear()

    def lost(self) -> tuple[int, int]:
        """After a failure: (records, payload bytes) of the pending lines not wholly on disk;
        closes the file (whatever the OS still refuses is dropped with it)."""
        fh, self._fh = self._fh, None
        on_disk = self._synced
        if fh is not None:
            with contextlib.suppress(OSError):
                on_disk = os.fstat(fh.fileno()).st_size
            with contextlib.suppress(OSError):  # what the buffer kept is counted below
                fh.close()
        made = on_disk - self._synced
        records = payload = 0
        for line_bytes, payload_bytes in self._pending:
            if made >= line_bytes:
                made -= line_bytes
            else:
                made = 0
                records += 1
                payload += payload_bytes
        self._pending.clear()
        return records, payload

    def close(self) -> None:
        if self._fh is not None and not self._fh.closed:
            self.sync()
            self._fh.close()
        self._fh = None


class _Fsyncer:
    """fsync in a thread of its own, so the writer's loop (the service's: navigation) never
    waits for the disk, a slow or a hung one included.

    :meth:`submit` hands over descriptors (``os.dup`` of the files: closing or rotating the
    file meanwhile is safe); a periodic round is skipped while the previous one still runs
    (``queue=False``), a rotated file's final sync is always queued. The first error is kept
    for the writer (:meth:`take_error`).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._fds: list[int] = []
        self._busy = False
        self._error: OSError | None = None
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None

    def submit(self, fds: list[int], *, queue: bool = False) -> None:
        with self._lock:
            if self._busy and not queue:
                for fd in fds:
                    os.close(fd)
                return
            self._fds.extend(fds)
            self._busy = True
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="session-fsync", daemon=True)
            self._thread.start()
        self._wake.set()

    def take_error(self) -> OSError | None:
        with self._lock:
            err, self._error = self._error, None
        return err

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            while True:
                with self._lock:
                    fds, self._fds = self._fds, []
                    if not fds:
                        self._busy = False
                        break
                for fd in fds:
                    try:
                        os.fsync(fd)
                    except OSError as e:
                        with self._lock:
                            self._error = self._error or e
                    finally:
                        os.close(fd)
            if self._stop:
                return

    def stop(self, timeout_s: float = 5.0) -> None:
        """Finish what was handed over (waiting at most ``timeout_s`` for a slow disk)."""
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)


#: How a field log degrades (:class:`SessionWriter`): first retry after this many seconds,
#: doubling up to the maximum.
RETRY_FIRST_S = 1.0
RETRY_MAX_S = 30.0
#: With ``flush_by_receive``, a record is handed to the OS this much before it is
#: ``flush_interval_s`` old (at most half the interval): the writing loop's own wake-up
#: granularity (the service's loop runs at least every 20 ms), so the flush is never late.
FLUSH_LEAD_S = 0.05


class SessionWriter:
    """Writes a session directory. Not thread-safe: one writer thread owns it.

    Writes reach the OS at least every ``flush_interval_s``, so a ``kill -9`` loses at most
    that much. Counted from the last flush, that bound does not hold for the records: a record
    received just after a flush waited in the acquisition queue, then for the next flush,
    which comes at the loop's first look after the interval. With ``flush_by_receive`` (the
    records' ``t_host_s`` are times of ``clock``: ``record`` and ``run``), the deadline is the
    oldest unflushed record's *reception* plus ``flush_interval_s`` less ``FLUSH_LEAD_S``, so
    what a ``kill -9`` loses is at most ``flush_interval_s`` of receptions while the writing
    loop calls :meth:`tick` at least every ``FLUSH_LEAD_S``. Writes are then fsynced in a
    thread of the writer's own (a power cut loses at most
    that much plus one fsync; the writing loop never waits for the disk); call :meth:`tick`
    from an idle loop so quiet periods get flushed too. :meth:`close` fsyncs everything.

    A file system that refuses a write (a full disk, an I/O error, a removed medium) never
    raises out of :meth:`write` / :meth:`tick` / :meth:`close`: the writer *degrades*. Its
    files are closed, every record not on disk is counted per source (:attr:`dropped_records`,
    :attr:`dropped_bytes`: payload bytes), :attr:`error` says why, and after a back-off
    (``RETRY_FIRST_S`` doubling to ``RETRY_MAX_S``) it tries again with the next file of each
    source (``<source>.<NNN+1>``), so the session stays readable: what was written before is
    intact, a line cut by the failure is a torn line. :meth:`pause` / :meth:`resume` do the
    same on purpose (the service's free-space guard). Creating the session directory is the
    only step that raises (:class:`SessionError`, one line naming the path).
    """

    def __init__(
        self,
        directory: str | Path,
        sources: Mapping[str, SourceSpec],
        *,
        created_utc: str | None = None,
        monotonic_anchor_s: float | None = None,
        origin: Mapping[str, float] | None = None,
        extra: Mapping[str, Any] | None = None,
        max_file_bytes: int = 64 << 20,
        flush_interval_s: float = 1.0,
        dbc_files: Mapping[str, str | Path] | None = None,
        clock: Any = time.monotonic,
        flush_by_receive: bool = False,
    ) -> None:
        self.path = Path(directory)
        if (self.path / MANIFEST).exists():
            raise SessionError(f"{self.path}: a session already exists here")
        for name in sources:
            if not NAME_RE.match(name):
                raise SessionError(f"source name {name!r}: use letters, digits, '_' or '-'")
        self._sources = dict(sources)
        self._flush_interval = flush_interval_s
        self._clock = clock
        self._last_flush = self._clock()
        self._flush_by_receive = flush_by_receive
        self._flush_lead = min(FLUSH_LEAD_S, 0.5 * flush_interval_s)
        #: Reception time of the oldest record not yet handed to the OS (flush_by_receive).
        self._oldest_pending: float | None = None
        self._max_file_bytes = max_file_bytes
        anchor = time.monotonic() if monotonic_anchor_s is None else monotonic_anchor_s
        manifest: dict[str, Any] = {
            "format": SESSION_FORMAT,
            "version": SESSION_VERSION,
            "created_utc": created_utc or utc_now_iso(),
            "monotonic_anchor_s": anchor,
            "software": {"name": "companion-nav", "version": __version__},
            "origin": dict(origin) if origin else None,
            "sources": {n: s.to_json() for n, s in self._sources.items()},
            "extra": dict(extra or {}),
        }
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            for name, dbc in (dbc_files or {}).items():
                target = self.path / f"{name}.dbc"
                target.write_bytes(Path(dbc).read_bytes())
                manifest["sources"][name]["codec_options"]["dbc"] = target.name
            tmp = self.path / (MANIFEST + ".tmp")
            text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, self.path / MANIFEST)
            self._fsyncer = _Fsyncer()
            self._files: dict[str, _RotatingFile | None] = {
                n: _RotatingFile(self.path, n, _SUFFIX[s.kind], max_file_bytes, 0, self._fsyncer)
                for n, s in self._sources.items()
            }
        except OSError as e:
            raise SessionError(
                f"{self.path}: cannot create the session: {e.strerror or e}"
                + (f" ({e.filename})" if e.filename else "")
            ) from None
        self.counts: dict[str, int] = dict.fromkeys(self._sources, 0)
        self.dropped_records: dict[str, int] = dict.fromkeys(self._sources, 0)
        self.dropped_bytes: dict[str, int] = dict.fromkeys(self._sources, 0)
        #: Why the log is degraded (None while it writes); the first failure is kept in
        #: :attr:`first_error`, the number of failures in :attr:`failures`.
        self.error: str | None = None
        self.first_error: str | None = None
        self.failures = 0
        self.paused: str | None = None
        #: True after :meth:`close` (later records are counted as dropped).
        self.closed = False
        self._retry_at: float | None = None
        self._retry_delay = RETRY_FIRST_S
        self._next_index: dict[str, int] = dict.fromkeys(self._sources, 1)

    # -- state -------------------------------------------------------------------------------
    @property
    def writing(self) -> bool:
        """True while records reach the files (not degraded, not paused, not closed)."""
        return self.error is None and self.paused is None and not self.closed

    @property
    def dropped(self) -> int:
        """Records not written, all sources."""
        return sum(self.dropped_records.values())

    def _fail(self, err: OSError, during: str) -> None:
        """Close everything, count what is not on disk, schedule the retry."""
        text = f"{during}: {err.strerror or err}"
        if err.filename:
            text += f" ({Path(str(err.filename)).name})"
        self.failures += 1
        if self.first_error is None:
            self.first_error = text
        self.error = text
        self._close_files()
        now = self._clock()
        self._retry_at = now + self._retry_delay
        self._retry_delay = min(RETRY_MAX_S, self._retry_delay * 2.0)

    def _close_files(self) -> None:
        self._oldest_pending = None
        for name, f in self._files.items():
            if f is None:
                continue
            records, payload = f.lost()
            self.dropped_records[name] += records
            self.dropped_bytes[name] += payload
            self.counts[name] -= records
            self._next_index[name] = f.index + 1
            self._files[name] = None

    def _reopen(self) -> bool:
        """Open the next file of every source; False (and a later retry) if that fails."""
        try:
            for name, spec in self._sources.items():
                self._files[name] = _RotatingFile(
                    self.path,
                    name,
                    _SUFFIX[spec.kind],
                    self._max_file_bytes,
                    self._next_index[name],
                )
        except OSError as e:
            self._fail(e, "reopen")
            return False
        self.error = None
        self._retry_at = None
        self._last_flush = self._clock()
        return True

    def pause(self, reason: str) -> None:
        """Stop writing on purpose (records are counted as dropped) until :meth:`resume`."""
        if self.paused is None and not self.closed:
            self.paused = reason
            self._sync_all()
            if self.error is None:
                self._close_files()

    def resume(self) -> None:
        """Write again after :meth:`pause` (into the next file of each source)."""
        if self.paused is not None and not self.closed:
            self.paused = None
            if self.error is None:
                self._reopen()

    def _drop(self, source: str, payload_bytes: int) -> None:
        self.dropped_records[source] += 1
        self.dropped_bytes[source] += payload_bytes

    def _writable(self) -> bool:
        if self.paused is not None or self.closed:
            return False
        if self.error is not None:
            if self._retry_at is None or self._clock() < self._retry_at:
                return False
            return self._reopen()
        return True

    # -- writing -----------------------------------------------------------------------------
    def _spec(self, source: str, kind: str) -> None:
        spec = self._sources.get(source)
        if spec is None:
            raise SessionError(f"unknown source {source!r}")
        if spec.kind != kind:
            raise SessionError(f"source {source!r} is a {spec.kind} source, not {kind}")

    def _put(self, source: str, line: str, payload_bytes: int, t_host_s: float) -> None:
        if not self._writable():
            self._drop(source, payload_bytes)
            return
        f = self._files[source]
        assert f is not None
        queued = f.pending
        try:
            f.write(line.encode("ascii"), payload_bytes)
        except OSError as e:
            if f.pending > queued:  # in the buffer: _fail's tally decides whether it made it
                self.counts[source] += 1
            else:  # refused before it was queued (rotating to the next file)
                self._drop(source, payload_bytes)
            self._fail(e, "write")
            return
        self.counts[source] += 1
        if self._flush_by_receive and self._oldest_pending is None:
            self._oldest_pending = t_host_s
        self.tick()

    def write_bytes(self, source: str, t_host_s: float, data: bytes) -> None:
        """Record one received chunk exactly as received."""
        if not data:
            return
        self._spec(source, "bytes")
        self._put(source, f"{format_t(t_host_s)} {data.hex()}\n", len(data), t_host_s)

    def write(self, rec: Received) -> None:
        """Record one received record (a chunk, or a CAN frame when ``rec.can`` is set)."""
        if rec.can is not None:
            self.write_can(rec.source, rec.can)
        else:
            self.write_bytes(rec.source, rec.t_host_s, rec.data)

    def write_can(self, source: str, msg: Any) -> None:
        """Record one CAN frame (a :class:`~drivers.frames.CanFrame` or python-can Message;
        ``msg.timestamp`` = host monotonic receive time)."""
        self._spec(source, "can")
        data = bytes(msg.data)
        line = format_can_line(
            float(msg.timestamp),
            str(msg.channel if msg.channel is not None else source),
            int(msg.arbitration_id),
            is_extended_id=bool(msg.is_extended_id),
            is_error_frame=bool(msg.is_error_frame),
            is_remote_frame=bool(msg.is_remote_frame),
            dlc=int(msg.dlc),
            data=data,
        )
        self._put(source, line, len(data), float(msg.timestamp))

    def _sync_all(self) -> bool:
        for f in self._files.values():
            if f is None:
                continue
            try:
                f.sync()
            except OSError as e:
                self._fail(e, "sync")
                return False
        return True

    def _flush_all(self) -> None:
        """Every buffer to the OS, then an fsync round in the background."""
        fds = []
        for f in self._files.values():
            if f is None:
                continue
            try:
                f.flush()
                fds.append(f.dup())
            except OSError as e:
                for fd in fds:
                    os.close(fd)
                self._fail(e, "write")
                return
        self._oldest_pending = None
        if fds:
            self._fsyncer.submit(fds)

    def flush_due_in(self) -> float | None:
        """Seconds until :meth:`tick` flushes the oldest unflushed record (``flush_by_receive``;
        None when nothing waits): a writing loop waits at most this long."""
        oldest = self._oldest_pending
        if oldest is None:
            return None
        return max(0.0, oldest + self._flush_interval - self._flush_lead - self._clock())

    def tick(self) -> None:
        """Flush everything (fsync in the background) if the flush interval has passed, and
        retry a degraded log when its back-off is over."""
        now = self._clock()
        oldest = self._oldest_pending
        if now - self._last_flush >= self._flush_interval or (
            oldest is not None and now >= oldest + self._flush_interval - self._flush_lead
        ):
            self._last_flush = now
            err = self._fsyncer.take_error()
            if err is not None and self.error is None:
                self._fail(err, "fsync")
            if self._writable():
                self._flush_all()

    def close(self) -> None:
        """Flush, fsync and close every file (a failure is counted, never raised). Records
        written after this are counted as dropped."""
        if self.closed:
            return
        if self._sync_all():
            for f in self._files.values():
                if f is not None:
                    try:
                        f.close()
                    except OSError as e:
                        self._fail(e, "close")
                        break
        self._close_files()
        self._fsyncer.stop()
        self.closed = True
        self._retry_at = None

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


#: A data-file line longer than this (characters) is unreadable: a chunk is at most one UDP
#: datagram (65535 bytes, 131070 hex digits) or one serial read.
MAX_LINE_CHARS = 1 << 20
#: Characters read from a data file at a time (lines are split from these blocks).
_READ_BLOCK_CHARS = 1 << 18
_ORIGIN_KEYS = ("latitude_deg", "longitude_deg", "altitude_m")


def _finite(value: Any) -> bool:
    """A JSON number whose float is finite (a 400-digit integer is not: float() overflows)."""
    try:
        finite_number(value, "value")
    except ParseError:
        return False
    return True


def _check_anchor(mpath: Path, manifest: Mapping[str, Any]) -> tuple[float, float] | None:
    """``(created_utc as Unix seconds, monotonic_anchor_s)``; None when either is absent."""
    created = manifest.get("created_utc")
    mono = manifest.get("monotonic_anchor_s")
    if created is not None and not isinstance(created, str):
        raise SessionError(f"{mpath}: 'created_utc' must be an ISO 8601 UTC time, got {created!r}")
    if mono is not None and not _finite(mono):
        raise SessionError(
            f"{mpath}: 'monotonic_anchor_s' must be a finite number, got {show(mono)}"
        )
    if created is None or mono is None:
        return None
    try:
        utc = _dt.datetime.fromisoformat(created.replace("Z", "+00:00"))
    except ValueError:
        raise SessionError(
            f"{mpath}: 'created_utc' {created!r} is not an ISO 8601 time "
            "(e.g. 2026-06-01T10:00:00.000000Z)"
        ) from None
    if utc.tzinfo is None:
        utc = utc.replace(tzinfo=_dt.UTC)
    return utc.timestamp(), float(mono)


def _check_origin(mpath: Path, origin: Any) -> dict[str, float] | None:
    if origin is None:
        return None
    if not isinstance(origin, dict):
        raise SessionError(
            f"{mpath}: 'origin' must be null or an object with latitude_deg, longitude_deg "
            f"(and altitude_m), got {origin!r}"
        )
    unknown = sorted(set(origin) - set(_ORIGIN_KEYS))
    if unknown:
        raise SessionError(f"{mpath}: origin: unknown key(s) {', '.join(unknown)}")
    out: dict[str, float] = {}
    for key in _ORIGIN_KEYS:
        if key not in origin:
            if key == "altitude_m":
                continue
            raise SessionError(f"{mpath}: origin.{key}: is required")
        if not _finite(origin[key]):
            raise SessionError(
                f"{mpath}: origin.{key}: must be a finite number, got {show(origin[key])}"
            )
        out[key] = float(origin[key])
    for key, limit in (("latitude_deg", 90.0), ("longitude_deg", 180.0)):
        if abs(out[key]) > limit:
            raise SessionError(
                f"{mpath}: origin.{key}: {out[key]!r} is outside [-{limit:g}, {limit:g}]"
            )
    return out


class SessionReader:
    """Reads a session directory written by :class:`SessionWriter` (or by a user's script)."""

    def __init__(self, directory: str | Path) -> None:
        """Read and check ``manifest.json``: every expected problem (not JSON, nested too
        deeply, a key of the wrong type, a NaN anchor, an origin out of range or not an object,
        a source name or kind that breaks the rules, an unknown codec) is one SessionError
        naming the manifest and the key."""
        self.path = Path(directory)
        mpath = self.path / MANIFEST
        if not mpath.is_file():
            raise SessionError(f"{self.path}: no {MANIFEST}; not a session directory")
        try:
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise SessionError(f"{mpath}: unreadable manifest: {e}") from None
        except RecursionError:
            raise SessionError(f"{mpath}: unreadable manifest: nested too deeply") from None
        if not isinstance(manifest, dict) or manifest.get("format") != SESSION_FORMAT:
            raise SessionError(f"{mpath}: 'format' must be {SESSION_FORMAT!r}")
        version = manifest.get("version")
        if not isinstance(version, int) or version < 1 or version > SESSION_VERSION:
            raise SessionError(
                f"{mpath}: unsupported session version {show(version)} "
                f"(reader knows 1..{SESSION_VERSION})"
            )
        sources = manifest.get("sources")
        if not isinstance(sources, dict) or not sources:
            raise SessionError(f"{mpath}: 'sources' must be a non-empty object")
        self.manifest: dict[str, Any] = manifest
        self._anchor = _check_anchor(mpath, manifest)
        self._origin = _check_origin(mpath, manifest.get("origin"))
        self.sources: dict[str, SourceSpec] = {}
        for n, spec in sources.items():
            if not NAME_RE.match(n):
                raise SessionError(
                    f"{mpath}: source name {n!r}: use a letter, then letters, digits, '_' or '-' "
                    "(at most 64)"
                )
            try:
                parsed = SourceSpec.from_json(n, spec)
            except SessionError as e:
                raise SessionError(f"{mpath}: {str(e).removeprefix('manifest: ')}") from None
            self.sources[n] = parsed
        self.torn: list[TornLine] = []
        #: Per torn line, the index in :meth:`iter_merged`'s stream of the first record read
        #: after it (the stream's length for one met at the end): where a replay reports it.
        self.torn_before: list[int] = []
        for n in self.sources:
            self._check_files(n)

    @property
    def origin(self) -> dict[str, float] | None:
        """The manifest's origin (checked: finite, in range), or None for "first fix"."""
        return None if self._origin is None else dict(self._origin)

    @property
    def utc_anchor(self) -> tuple[float, float] | None:
        """(Unix UTC seconds, host monotonic seconds) that were read together at start."""
        return self._anchor

    def _indexed(self, source: str) -> list[tuple[int, Path]]:
        """(rotation index, path) of every entry named like a data file of ``source``."""
        suffix = _SUFFIX[self.sources[source].kind]
        pat = re.compile(rf"^{re.escape(source)}\.(\d{{3,}})\.{suffix}$")
        try:
            entries = list(self.path.iterdir())
        except OSError as e:
            raise SessionError(f"{self.path}: cannot list the session: {e.strerror or e}") from None
        return sorted((int(m.group(1)), p) for p in entries if (m := pat.match(p.name)))

    def files(self, source: str) -> list[Path]:
        """The data files of one source in rotation order."""
        found = self._indexed(source)
        for _, p in found:
            if not p.is_file():
                raise SessionError(f"{p}: a data file of {source!r} that is not a regular file")
        return [p for _, p in found]

    def _check_files(self, source: str) -> None:
        """SessionError naming the first data file missing from ``source``'s rotation: the
        writer creates ``<source>.000`` at start and numbers the rest without gaps, so a
        missing one was renamed or removed (reading on would be a silent "0 records")."""
        suffix = _SUFFIX[self.sources[source].kind]
        indices = [i for i, _ in self._indexed(source)]
        for want, have in enumerate(indices):
            if have != want:
                break
        else:
            if indices:
                return
            want = 0
        missing = self.path / f"{source}.{want:03d}.{suffix}"
        raise SessionError(
            f"{missing}: missing: source {source!r} of the manifest has "
            + (
                f"files up to index {indices[-1]:03d} but not this one"
                if indices
                else "no data file"
            )
            + " (renamed or removed? an empty file of that name lets the rest be read)"
        )

    def dbc_path(self, source: str) -> Path | None:
        """The DBC a CAN source's codec options name, resolved inside the session."""
        dbc = self.sources[source].codec_options.get("dbc")
        if not dbc:
            return None
        p = Path(str(dbc))
        return p if p.is_absolute() else self.path / p

    def iter_source(self, source: str) -> Iterator[Record]:
        """Records of one source in file order. Unreadable lines (torn, bad hex, longer than
        ``MAX_LINE_CHARS``) go to :attr:`torn`. SessionError for a file that cannot be read or
        whose lines end in CR LF (all of them would be unreadable: convert it with dos2unix)."""
        spec = self.sources[source]
        for path in self.files(source):
            try:
                yield from self._iter_file(source, spec.kind, path)
            except OSError as e:
                raise SessionError(f"{path}: cannot read: {e.strerror or e}") from None

    def _iter_file(self, source: str, kind: str, path: Path) -> Iterator[Record]:
        # Read in blocks and split them ourselves: one readline per record cost as much as the
        # decoding of it. Lines are numbered, checked and torn exactly as line by line.
        torn = self.torn
        parse_chunk = _CHUNK_LINE.match
        isfinite = math.isfinite
        fromhex = bytes.fromhex
        max_chars = MAX_LINE_CHARS
        with open(path, encoding="ascii", errors="replace", newline="\n") as fh:
            line_no = 0
            rest = ""  # the start of a line whose end is in a later block
            skipping = False  # inside an over-long line, already reported: drop up to its end
            while True:
                block = fh.read(_READ_BLOCK_CHARS)
                if not block:
                    break
                if skipping:
                    cut = block.find("\n")
                    if cut < 0:
                        continue
                    block = block[cut + 1 :]
                    skipping = False
                lines = (rest + block).split("\n") if rest else block.split("\n")
                rest = lines.pop()
                if len(rest) >= max_chars:  # no end in sight: report it, skip the rest
                    line_no += 1
                    torn.append(TornLine(source, path.name, line_no, rest[:max_chars][:80]))
                    rest = ""
                    skipping = True
                for text in lines:
                    line_no += 1
                    if len(text) >= max_chars:
                        torn.append(TornLine(source, path.name, line_no, text[:max_chars][:80]))
                        continue
                    if line_no == 1 and text.endswith("\r"):
                        raise SessionError(
                            f"{path}:1: line ends in CR LF; session files end lines with LF "
                            "only (convert the file with dos2unix)"
                        )
                    if not text:
                        continue
                    try:
                        if kind == "bytes":
                            m = parse_chunk(text)
                            if m is None:
                                raise ValueError("not '<t_host_s> <hex>'")
                            t_text, hex_text = m.group(1, 2)
                            t = float(t_text)
                            if not isfinite(t):  # a 400-digit time: float() gives inf
                                raise ValueError("time is not finite")
                            yield Received(source, t, fromhex(hex_text))
                        else:
                            yield parse_can_line(source, text)
                    except ValueError:
                        torn.append(TornLine(source, path.name, line_no, text[:80]))
            if rest:  # a last line without its end: torn by a crash
                torn.append(TornLine(source, path.name, line_no + 1, rest[:80]))

    def iter_merged(self) -> Iterator[Record]:
        """All sources merged by host time; ties keep manifest source order (deterministic).

        Each source's file is already in time order, so this is a heap of one record per
        source (a tuple heap: no key function per record). A source is read on only after
        its record was handed out, so a torn line is met just before the first record that
        follows it in the merged stream: :attr:`torn_before` says which (its index here).
        """
        torn = self.torn
        before = self.torn_before
        del before[len(torn) :]
        its = [self.iter_source(n) for n in self.sources]
        heap: list[tuple[float, int, Record]] = []
        for i, it in enumerate(its):
            rec = next(it, None)
            if rec is not None:
                heap.append((rec.t_host_s, i, rec))
        heapq.heapify(heap)
        count = 0
        while True:
            if len(torn) != len(before):
                before.extend([count] * (len(torn) - len(before)))
            if not heap:
                return
            _, i, rec = heap[0]
            yield rec
            count += 1
            nxt = next(its[i], None)
            if nxt is None:
                heapq.heappop(heap)
            else:
                heapq.heapreplace(heap, (nxt.t_host_s, i, nxt))
