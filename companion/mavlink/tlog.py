"""Telemetry logs (.tlog): every MAVLink packet sent and received, as MAVProxy writes them.

A .tlog is a plain concatenation of records: an 8-byte **big-endian** unsigned count of
microseconds since the Unix epoch, then the raw MAVLink packet exactly as on the wire (v1 or
v2, signature included). MAVProxy, QGroundControl, Mission Planner and pymavlink's
``mavutil.mavlink_connection("x.tlog")`` / ``mavlogdump.py`` read it. Files rotate when the next
record would make them larger than ``max_bytes``; names sort in time order.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from drivers.errors import TransportError

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends timestamped packets to ``directory/<prefix>-YYYYmmdd-HHMMSS-NNN.tlog``.

    ``wall_clock`` gives Unix seconds (the record times). Raises TransportError when the
    directory cannot be created or a file cannot be written.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        max_bytes: int = 64 * 1024 * 1024,
        prefix: str = "mavlink",
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if max_bytes < 64:
            raise ValueError("max_bytes must be at least 64")
        self.directory = Path(directory)
        self.max_bytes = max_bytes
        self.prefix = prefix
        self._wall = wall_clock
        self._file: BinaryIO | None = None
        self._size = 0
        self._index = 0
        self.paths: list[Path] = []
        self.records = 0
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
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(self._wall()))
        self._index += 1
        path = self.directory / f"{self.prefix}-{stamp}-{self._index:03d}.tlog"
        try:
            self._file = path.open("xb")
        except OSError as e:
            raise TransportError(f"tlog {path}: {e}") from e
        self._size = 0
        self.paths.append(path)
        return self._file

    def write(self, packet: bytes, unix_s: float | None = None) -> None:
        """Log one raw MAVLink packet at ``unix_s`` (default: now)."""
        t = self._wall() if unix_s is None else unix_s
        record = _STAMP.pack(max(0, round(t * 1e6))) + bytes(packet)
        f = self._file
        if f is None or (self._size > 0 and self._size + len(record) > self.max_bytes):
            f = self._open_next()
        try:
            f.write(record)
        except OSError as e:
            raise TransportError(f"tlog {self.path}: {e}") from e
        self._size += len(record)
        self.records += 1

    def flush(self) -> None:
        """Push buffered records to the OS."""
        if self._file is not None:
            try:
                self._file.flush()
            except OSError as e:
                raise TransportError(f"tlog {self.path}: {e}") from e

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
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
