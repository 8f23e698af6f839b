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

import datetime as _dt
import heapq
import json
import os
import re
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from companion import __version__
from drivers.errors import SessionError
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
    frame = CanFrame(t, ident & 0x1FFFFFFF, is_ext, remote, is_error, dlc, data, m["ch"])
    return Received(source, t, b"", frame)


class _RotatingFile:
    """An append-only text file that rotates to ``<stem>.<NNN>.<suffix>`` by size."""

    def __init__(self, directory: Path, stem: str, suffix: str, max_bytes: int) -> None:
        self._dir = directory
        self._stem = stem
        self._suffix = suffix
        self._max = max_bytes
        self._index = 0
        self._fh = self._open()
        self._size = 0

    def _open(self) -> Any:
        path = self._dir / f"{self._stem}.{self._index:03d}.{self._suffix}"
        return open(path, "a", encoding="ascii", newline="\n")

    def write(self, line: str) -> None:
        if self._size and self._size + len(line) > self._max:
            self.sync()
            self._fh.close()
            self._index += 1
            self._fh = self._open()
            self._size = 0
        self._fh.write(line)
        self._size += len(line)

    def sync(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if not self._fh.closed:
            self.sync()
            self._fh.close()


class SessionWriter:
    """Writes a session directory. Not thread-safe: one writer thread owns it.

    Writes reach the OS at least every ``flush_interval_s`` (flush + fsync), so a ``kill -9``
    or a power cut loses at most that much; call :meth:`tick` from an idle loop so quiet
    periods get flushed too.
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
    ) -> None:
        self.path = Path(directory)
        if (self.path / MANIFEST).exists():
            raise SessionError(f"{self.path}: a session already exists here")
        for name in sources:
            if not NAME_RE.match(name):
                raise SessionError(f"source name {name!r}: use letters, digits, '_' or '-'")
        self.path.mkdir(parents=True, exist_ok=True)
        self._sources = dict(sources)
        self._flush_interval = flush_interval_s
        self._clock = time.monotonic
        self._last_flush = self._clock()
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
        for name, dbc in (dbc_files or {}).items():
            target = self.path / f"{name}.dbc"
            target.write_bytes(Path(dbc).read_bytes())
            manifest["sources"][name]["codec_options"]["dbc"] = target.name
        tmp = self.path / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, self.path / MANIFEST)
        self._files = {
            n: _RotatingFile(self.path, n, _SUFFIX[s.kind], max_file_bytes)
            for n, s in self._sources.items()
        }
        self.counts: dict[str, int] = dict.fromkeys(self._sources, 0)

    def _spec(self, source: str, kind: str) -> _RotatingFile:
        spec = self._sources.get(source)
        if spec is None:
            raise SessionError(f"unknown source {source!r}")
        if spec.kind != kind:
            raise SessionError(f"source {source!r} is a {spec.kind} source, not {kind}")
        return self._files[source]

    def write_bytes(self, source: str, t_host_s: float, data: bytes) -> None:
        """Record one received chunk exactly as received."""
        if not data:
            return
        self._spec(source, "bytes").write(f"{format_t(t_host_s)} {data.hex()}\n")
        self.counts[source] += 1
        self.tick()

    def write(self, rec: Received) -> None:
        """Record one received record (a chunk, or a CAN frame when ``rec.can`` is set)."""
        if rec.can is not None:
            self.write_can(rec.source, rec.can)
        else:
            self.write_bytes(rec.source, rec.t_host_s, rec.data)

    def write_can(self, source: str, msg: Any) -> None:
        """Record one CAN frame (a :class:`~drivers.frames.CanFrame` or python-can Message;
        ``msg.timestamp`` = host monotonic receive time)."""
        f = self._spec(source, "can")
        f.write(
            format_can_line(
                float(msg.timestamp),
                str(msg.channel if msg.channel is not None else source),
                int(msg.arbitration_id),
                is_extended_id=bool(msg.is_extended_id),
                is_error_frame=bool(msg.is_error_frame),
                is_remote_frame=bool(msg.is_remote_frame),
                dlc=int(msg.dlc),
                data=bytes(msg.data),
            )
        )
        self.counts[source] += 1
        self.tick()

    def tick(self) -> None:
        """Flush and fsync everything if the flush interval has passed."""
        now = self._clock()
        if now - self._last_flush >= self._flush_interval:
            for f in self._files.values():
                f.sync()
            self._last_flush = now

    def close(self) -> None:
        """Flush, fsync and close every file."""
        for f in self._files.values():
            f.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class SessionReader:
    """Reads a session directory written by :class:`SessionWriter` (or by a user's script)."""

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory)
        mpath = self.path / MANIFEST
        if not mpath.is_file():
            raise SessionError(f"{self.path}: no {MANIFEST}; not a session directory")
        try:
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SessionError(f"{mpath}: unreadable manifest: {e}") from e
        if not isinstance(manifest, dict) or manifest.get("format") != SESSION_FORMAT:
            raise SessionError(f"{mpath}: 'format' must be {SESSION_FORMAT!r}")
        version = manifest.get("version")
        if not isinstance(version, int) or version < 1 or version > SESSION_VERSION:
            raise SessionError(
                f"{mpath}: unsupported session version {version!r} (reader knows 1..{SESSION_VERSION})"
            )
        sources = manifest.get("sources")
        if not isinstance(sources, dict) or not sources:
            raise SessionError(f"{mpath}: 'sources' must be a non-empty object")
        self.manifest: dict[str, Any] = manifest
        self.sources: dict[str, SourceSpec] = {
            n: SourceSpec.from_json(n, s) for n, s in sources.items()
        }
        self.torn: list[TornLine] = []

    @property
    def origin(self) -> dict[str, float] | None:
        o = self.manifest.get("origin")
        return dict(o) if isinstance(o, dict) else None

    @property
    def utc_anchor(self) -> tuple[float, float] | None:
        """(Unix UTC seconds, host monotonic seconds) that were read together at start."""
        created = self.manifest.get("created_utc")
        mono = self.manifest.get("monotonic_anchor_s")
        if not isinstance(created, str) or not isinstance(mono, int | float):
            return None
        try:
            utc = _dt.datetime.fromisoformat(created.replace("Z", "+00:00"))
        except ValueError:
            return None
        if utc.tzinfo is None:
            utc = utc.replace(tzinfo=_dt.UTC)
        return utc.timestamp(), float(mono)

    def files(self, source: str) -> list[Path]:
        """The data files of one source in rotation order."""
        spec = self.sources[source]
        suffix = _SUFFIX[spec.kind]
        pat = re.compile(rf"^{re.escape(source)}\.(\d{{3,}})\.{suffix}$")
        found = []
        for p in self.path.iterdir():
            m = pat.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return [p for _, p in sorted(found)]

    def dbc_path(self, source: str) -> Path | None:
        """The DBC a CAN source's codec options name, resolved inside the session."""
        dbc = self.sources[source].codec_options.get("dbc")
        if not dbc:
            return None
        p = Path(str(dbc))
        return p if p.is_absolute() else self.path / p

    def iter_source(self, source: str) -> Iterator[Record]:
        """Records of one source in file order. Unreadable lines go to :attr:`torn`."""
        spec = self.sources[source]
        for path in self.files(source):
            with open(path, encoding="ascii", errors="replace", newline="\n") as fh:
                for line_no, line in enumerate(fh, 1):
                    text = line.rstrip("\n")
                    if not line.endswith("\n") or not text:
                        if text:
                            self.torn.append(TornLine(source, path.name, line_no, text[:80]))
                        continue
                    try:
                        if spec.kind == "bytes":
                            m = _CHUNK_LINE.match(text)
                            if m is None:
                                raise ValueError("not '<t_host_s> <hex>'")
                            yield Received(source, float(m["t"]), bytes.fromhex(m["hex"]))
                        else:
                            yield parse_can_line(source, text)
                    except ValueError:
                        self.torn.append(TornLine(source, path.name, line_no, text[:80]))

    def iter_merged(self) -> Iterator[Record]:
        """All sources merged by host time; ties keep manifest source order (deterministic)."""
        order = {n: i for i, n in enumerate(self.sources)}
        yield from heapq.merge(
            *(self.iter_source(n) for n in self.sources),
            key=lambda r: (r.t_host_s, order[r.source]),
        )
