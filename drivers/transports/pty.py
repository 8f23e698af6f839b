"""A new pseudo-terminal: the bench stand-in for a serial sensor (``companion play``).

We hold the master side; a reader (``companion run``, minicom, a test) opens :attr:`path`, the
slave. The slave is put in raw mode (no echo, no CR/LF translation: SLCAN ends lines with CR)
and kept open by us, so a reader that closes and reopens it (a service restart) finds the same
pty and writes never fail with EIO while nobody is attached. A reader that does not keep up
costs dropped bytes (counted) after ``grace_s``, never a stalled timeline, as a real UART:
the grace is waited once, when the buffer first stays full; until a write goes through whole
again (the reader is back) every write takes what fits at once and drops the rest, so a
reader that stopped, or never came, costs drops and no time.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from drivers.errors import ConfigError, TransportError
from drivers.frames import Received
from drivers.options import opt
from drivers.transports.base import Backoff, Transport


@dataclass(frozen=True)
class PtyOptions:
    """``{ type = "pty", link = "/tmp/ins" }``: ``link`` is a symlink made to the slave path."""

    link: str | None = None
    grace_s: float = opt(0.2, lo=0.0)


class PtyTransport(Transport):
    """The master side of a new pty; :attr:`path` is the slave a reader opens."""

    kind = "bytes"
    Options = PtyOptions

    def __init__(
        self,
        source: str,
        options: PtyOptions,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        super().__init__(source, clock=clock, backoff=backoff)
        self.options = options
        self._master = self._slave = -1
        self.path: str | None = None
        self.link: Path | None = None
        # The reader has not kept up: no more grace until a write goes through whole.
        self._congested = False

    def describe(self) -> str:
        if self.path is None:
            return "pty (not open)"
        return f"pty {self.path}" + (f" (link {self.options.link})" if self.options.link else "")

    def _open(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        link = self.options.link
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

    def _read(self, timeout_s: float) -> Received | None:
        """What the far side wrote to us (waits at most ``timeout_s``)."""
        readable, _, _ = select.select([self._master], [], [], max(0.0, timeout_s))
        if not readable:
            return None
        chunks = []
        while True:
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno == errno.EIO:  # nobody has the slave open: nothing to read
                    break
                raise
            if not chunk:
                break
            chunks.append(chunk)
        return self._received(b"".join(chunks)) if chunks else None

    def _write(self, data: bytes) -> int:
        view = memoryview(data)
        deadline: float | None = None
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            if self._congested:
                return len(view)
            now = time.monotonic()
            if deadline is None:
                deadline = now + self.options.grace_s
            if now >= deadline:
                self._congested = True
                return len(view)
            select.select([], [self._master], [], deadline - now)
        self._congested = False
        return 0

    @property
    def congested(self) -> bool:
        """Whether the reader has stopped keeping up (writes drop at once until it does)."""
        return self._congested

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def _close(self) -> None:
        if self.link is not None:
            with contextlib.suppress(OSError):
                if self.link.is_symlink() and os.readlink(self.link) == self.path:
                    self.link.unlink()
            self.link = None
        self._close_fds()
