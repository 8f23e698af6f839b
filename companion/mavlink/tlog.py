"""Telemetry logs (.tlog): every MAVLink packet sent and received, as MAVProxy writes them.

A .tlog is a plain concatenation of records: an 8-byte **big-endian** unsigned count of
microseconds since the Unix epoch, then the raw MAVLink packet exactly as on the wire (v1 or
v2, signature included). MAVProxy, QGroundControl, Mission Planner and pymavlink's
``mavutil.mavlink_connection("x.tlog")`` / ``mavlogdump.py`` read it. Files rotate when the next
record would make them larger than ``max_bytes``; names sort in time order.
"""

from __future__ import annotations

import contextlib
import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from drivers.errors import TransportError

_STAMP = struct.Struct(">Q")


#: After a failed write, the next file is tried after this many seconds, doubling to the max.
RETRY_FIRST_S = 1.0
RETRY_MAX_S = 30.0


class TlogWriter:
    """Appends timestamped packets to ``directory/<prefix>-YYYYmmdd-HHMMSS-NNN.tlog``.

    ``wall_clock`` gives Unix seconds (the record times). Raises TransportError when the
    directory cannot be created. A file system that refuses a write later (a full disk) never
    raises out of :meth:`write` / :meth:`flush`: the file is closed, the packets not on disk
    are counted (:attr:`dropped`), :attr:`error` says why, and the file is tried again after
    a back-off (``RETRY_FIRST_S`` doubling to ``RETRY_MAX_S``): the MAVLink link never stops
    for its log. The back-off is reset only when records reached the disk (a flush that
    succeeded), not when a file could merely be opened (on a full file system creating a file
    still works); a file the disk refused while still empty is retried under its own name, so
    a full disk does not fill the directory with empty files (:attr:`opens` counts attempts).
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        max_bytes: int = 64 * 1024 * 1024,
        prefix: str = "mavlink",
        wall_clock: Callable[[], float] = time.time,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_bytes < 64:
            raise ValueError("max_bytes must be at least 64")
        self.directory = Path(directory)
        self.max_bytes = max_bytes
        self.prefix = prefix
        self._wall = wall_clock
        self._clock = clock
        self._file: BinaryIO | None = None
        self._size = 0
        self._synced = 0
        self._pending: list[int] = []  # record sizes since the last flush
        self._index = 0
        self.paths: list[Path] = []
        self.records = 0
        self.dropped = 0
        self.error: str | None = None
        self._retry_at: float | None = None
        self._retry_delay = RETRY_FIRST_S
        self._reuse: Path | None = None  # a refused, still empty file: retried in place
        self.opens = 0
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise TransportError(f"tlog directory {self.directory}: {e}") from e

    @property
    def path(self) -> Path | None:
        """The file being written (None before the first record)."""
        return self.paths[-1] if self.paths else None

    def _open_next(self) -> BinaryIO:
        if self._file is not None:
            self._file.close()
            self._file = None
        self.opens += 1
        reuse, self._reuse = self._reuse, None
        if reuse is not None:
            self._file = reuse.open("wb")  # empty anyway: no torn record to append to
        else:
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(self._wall()))
            self._index += 1
            path = self.directory / f"{self.prefix}-{stamp}-{self._index:03d}.tlog"
            self._file = path.open("xb")
            self.paths.append(path)
        self._size = self._synced = 0
        self._pending.clear()
        return self._file

    def _fail(self, err: OSError) -> None:
        """Close the file, count the packets that did not reach it, schedule a retry."""
        f, self._file = self._file, None
        on_disk = self._synced
        if f is not None:
            with contextlib.suppress(OSError):
                on_disk = os.fstat(f.fileno()).st_size
            with contextlib.suppress(OSError):
                f.close()
        if f is not None:
            self._reuse = self.path if on_disk == 0 else None
        made = on_disk - self._synced
        for n in self._pending:
            if made >= n:
                made -= n
            else:
                made = 0
                self.dropped += 1
                self.records -= 1
        self._pending.clear()
        self.error = f"tlog {self.path}: {err.strerror or err}"
        self._retry_at = self._clock() + self._retry_delay
        self._retry_delay = min(RETRY_MAX_S, self._retry_delay * 2.0)

    def write(self, packet: bytes, unix_s: float | None = None) -> None:
        """Log one raw MAVLink packet at ``unix_s`` (default: now)."""
        if self.error is not None and (self._retry_at is None or self._clock() < self._retry_at):
            self.dropped += 1
            return
        t = self._wall() if unix_s is None else unix_s
        record = _STAMP.pack(max(0, round(t * 1e6))) + bytes(packet)
        queued = False
        try:
            f = self._file
            if f is None or (self._size > 0 and self._size + len(record) > self.max_bytes):
                if f is not None:
                    self.flush()
                    if self.error is not None:
                        self.dropped += 1
                        return
                f = self._open_next()
            self._pending.append(len(record))
            queued = True
            f.write(record)
        except OSError as e:
            if queued:  # in the buffer: _fail's tally decides whether it made it
                self.records += 1
            else:  # refused before it was queued (opening the next file)
                self.dropped += 1
            self._fail(e)
            return
        self._size += len(record)
        self.records += 1

    def flush(self) -> None:
        """Push buffered records to the OS (a refusal degrades the log, see the class)."""
        if self._file is not None:
            try:
                self._file.flush()
            except OSError as e:
                self._fail(e)
                return
            if self.error is not None and self._size > self._synced:
                self.error = None  # records reached the disk again: the log is back
                self._retry_at = None
                self._retry_delay = RETRY_FIRST_S
            self._synced = self._size
            self._pending.clear()

    def close(self) -> None:
        self.flush()
        if self._file is not None:
            try:
                self._file.close()
            except OSError as e:
                self._fail(e)
            self._file = None


def iter_tlog_records(path: str | Path) -> Iterator[tuple[float, bytes]]:
    """(Unix seconds, packet bytes) of each record, framed by each packet's own length field.

    A small independent reader for tests and tools (pymavlink's reader is the reference);
    stops at a torn last record.
    """
    data = Path(path).read_bytes()
    i = 0
    while i + 8 + 3 <= len(data):
        (usec,) = _STAMP.unpack_from(data, i)
        magic, plen = data[i + 8], data[i + 9]
        if magic == 0xFD:
            signed = data[i + 10] & 0x01
            n = 10 + plen + 2 + (13 if signed else 0)
        elif magic == 0xFE:
            n = 6 + plen + 2
        else:
            return
        if i + 8 + n > len(data):
            return
        yield usec / 1e6, data[i + 8 : i + 8 + n]
        i += 8 + n
