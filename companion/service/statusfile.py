"""The status file, written off the navigation thread.

``companion status``, systemd's health checks and users' scripts read the status file; a slow
or full storage card must not hold up a tick while it is replaced. The tick thread encodes the
status (JSON text: the dict is not shared with another thread) and hands it to one writer
thread through a one-slot mailbox: a status not yet written when the next arrives is replaced
by it (counted ``superseded``: only the newest matters). Write errors are counted and the last
one kept; they never reach the navigation loop.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def encode_status(status: Mapping[str, Any]) -> str:
    """The status file's text."""
    return json.dumps(status, indent=2, sort_keys=True) + "\n"


def replace_file(path: Path, text: str) -> None:
    """Atomically replace ``path`` with ``text`` (write a sibling, then rename over it)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


class StatusFileWriter:
    """Replaces the status file in a thread of its own (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pending: str | None = None
        self._closing = False
        self._stats = {"submitted": 0, "written": 0, "superseded": 0, "errors": 0}
        self._last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="status-file", daemon=True)
        self._thread.start()

    def submit(self, status: Mapping[str, Any]) -> None:
        """Queue ``status`` (encoded now, on the caller's thread) for writing; never blocks on
        the file system."""
        text = encode_status(status)
        with self._lock:
            self._stats["submitted"] += 1
            if self._pending is not None:
                self._stats["superseded"] += 1
            self._pending = text
        self._wake.set()

    def stats(self) -> dict[str, Any]:
        """Counters and the last write error (None when none)."""
        with self._lock:
            return {**self._stats, "last_error": self._last_error}

    def close(self, final: Mapping[str, Any] | None = None, timeout_s: float = 5.0) -> None:
        """Write ``final`` (if given) after anything pending, then stop the thread."""
        if final is not None:
            self.submit(final)
        with self._lock:
            self._closing = True
        self._wake.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            self._wake.wait()
            with self._lock:
                self._wake.clear()
                text, self._pending = self._pending, None
                closing = self._closing
            if text is not None:
                try:
                    replace_file(self.path, text)
                    ok, err = True, None
                except OSError as e:
                    ok, err = False, f"{type(e).__name__}: {e.strerror or e}"
                with self._lock:
                    if ok:
                        self._stats["written"] += 1
                    else:
                        self._stats["errors"] += 1
                        self._last_error = err
            if closing:
                with self._lock:
                    if self._pending is None:
                        return
