"""The systemd notification protocol (``sd_notify``), spoken directly: no dependency.

A ``Type=notify`` service tells systemd it is up (``READY=1``), what it is doing
(``STATUS=...``, shown by ``systemctl status``), that its main loop is alive (``WATCHDOG=1``,
within ``WatchdogSec``), that it is stopping or reloading. Each message is one datagram of
newline-separated ``KEY=VALUE`` assignments sent over ``AF_UNIX``/``SOCK_DGRAM`` to the socket
named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the Linux abstract namespace).

Outside systemd (no ``$NOTIFY_SOCKET``) the notifier is a no-op, so the same code runs from a
terminal, in tests and under the unit. A failed send is logged and reported as ``False``: the
service must never die because its supervisor's socket is gone.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping
from types import TracebackType

log = logging.getLogger(__name__)


def _address(value: str) -> bytes | None:
    """The sockaddr of a ``NOTIFY_SOCKET`` value, or None if we cannot use it."""
    if value.startswith("@") and len(value) > 1:
        return b"\0" + os.fsencode(value[1:])
    if value.startswith("/"):
        return os.fsencode(value)
    return None


class Notifier:
    """Sends sd_notify messages to one socket; a no-op when ``address`` is None.

    Not thread-safe by design: the service's main loop owns it (that is also the thread whose
    liveness ``WATCHDOG=1`` should prove).
    """

    def __init__(
        self,
        address: str | None,
        *,
        watchdog_usec: str | None = None,
        watchdog_pid: str | None = None,
        pid: int | None = None,
    ) -> None:
        """``address`` as in ``$NOTIFY_SOCKET``; the watchdog values as in the environment."""
        self.address = address
        self._sockaddr = _address(address) if address else None
        if address and self._sockaddr is None:
            log.warning(
                "NOTIFY_SOCKET=%r is neither an absolute path nor '@abstract'; "
                "systemd notifications disabled",
                address,
            )
        self._watchdog_usec = watchdog_usec
        self._watchdog_pid = watchdog_pid
        self._pid = os.getpid() if pid is None else pid
        self._sock: socket.socket | None = None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> Notifier:
        """The notifier systemd set up for this process (no-op if ``NOTIFY_SOCKET`` is unset)."""
        return cls(
            environ.get("NOTIFY_SOCKET") or None,
            watchdog_usec=environ.get("WATCHDOG_USEC"),
            watchdog_pid=environ.get("WATCHDOG_PID"),
        )

    @property
    def enabled(self) -> bool:
        """True when messages are actually sent (running under a ``Type=notify`` unit)."""
        return self._sockaddr is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments as one datagram; True if it was sent.

        Newlines inside an assignment would start a new one, so they are replaced by spaces.
        Send errors are logged (warning) and return False; nothing is raised.
        """
        if self._sockaddr is None or not assignments:
            return False
        payload = "\n".join(a.replace("\n", " ") for a in assignments).encode("utf-8")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(payload, self._sockaddr)
        except OSError as e:
            log.warning("sd_notify to %s failed: %s", self.address, e)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up finished (``READY=1``), optionally with a status line."""
        return self.notify("READY=1", *([f"STATUS={status}"] if status is not None else []))

    def status(self, text: str) -> bool:
        """Free-form one-line status shown by ``systemctl status``."""
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        """Keep-alive ping (``WATCHDOG=1``): send it from the main loop, not from a timer thread."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """Shutdown began (``STOPPING=1``)."""
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status is not None else []))

    def reloading(self, monotonic_usec: int | None = None) -> bool:
        """Reload began (``RELOADING=1`` + ``MONOTONIC_USEC``, which systemd >= 253 requires).

        ``monotonic_usec`` defaults to ``CLOCK_MONOTONIC`` now, in microseconds; send
        :meth:`ready` when the reload is done.
        """
        usec = time.monotonic_ns() // 1000 if monotonic_usec is None else monotonic_usec
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def errno(self, code: int, status: str | None = None) -> bool:
        """Report a failure as an errno value (``ERRNO=``), shown by ``systemctl status``."""
        return self.notify(f"ERRNO={int(code)}", *([f"STATUS={status}"] if status else []))

    def watchdog_interval_s(self) -> float | None:
        """How often to ping, in seconds: half of ``WATCHDOG_USEC``; None if no watchdog.

        None too when ``WATCHDOG_PID`` names another process (the watchdog is not ours) or
        when a value does not parse (logged).
        """
        if not self._watchdog_usec:
            return None
        if self._watchdog_pid:
            try:
                if int(self._watchdog_pid) != self._pid:
                    return None
            except ValueError:
                log.warning("WATCHDOG_PID=%r is not a number; watchdog ignored", self._watchdog_pid)
                return None
        try:
            usec = int(self._watchdog_usec)
        except ValueError:
            log.warning("WATCHDOG_USEC=%r is not a number; watchdog ignored", self._watchdog_usec)
            return None
        if usec <= 0:
            return None
        return usec / 2e6

    def close(self) -> None:
        """Close the socket (a later message reopens it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class WatchdogPinger:
    """Sends ``WATCHDOG=1`` at most once per period; call :meth:`tick` every loop iteration.

    The loop must block for less than :attr:`period_s` per iteration (its read timeouts), so a
    loop that hangs stops pinging and systemd restarts the service after ``WatchdogSec``.
    """

    def __init__(
        self,
        notifier: Notifier,
        *,
        period_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``period_s`` defaults to :meth:`Notifier.watchdog_interval_s` (None: never ping)."""
        self._notifier = notifier
        self.period_s = notifier.watchdog_interval_s() if period_s is None else period_s
        self._clock = clock
        self._last: float | None = None

    def tick(self) -> bool:
        """Ping if a period has passed since the last ping; True if a ping was sent."""
        if self.period_s is None:
            return False
        now = self._clock()
        if self._last is not None and now - self._last < self.period_s:
            return False
        self._last = now
        return self._notifier.watchdog()


__all__ = ["Notifier", "WatchdogPinger"]
