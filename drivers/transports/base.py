"""The transport base: one supervised read loop for every backend, live or recorded.

A backend implements ``_open``, ``_read`` and ``_close``: one attempt each, raising whatever
the OS or library raises. :meth:`Transport.read` owns everything around them (python-can's
``BusABC.recv`` does the same for its timeout and filters):

* it blocks for at most ``timeout_s`` (no busy polling) and returns one :class:`Received`
  record, or None when the timeout passed with nothing;
* *any* exception of a backend is caught, counted by type (:attr:`TransportStats.errors`),
  logged once per burst (the first error at WARNING, the recovery at INFO), the device closed
  and reopened after a back-off that doubles up to ``backoff_max_s``: a reader never dies on a
  malformed SLCAN line or an unplugged adapter;
* an exception a backend lists in :attr:`Transport.DATA_ERRORS` is one unreadable input (python-can's
  slcan backend raises ValueError on a malformed line, its buffer already cleared): it is counted
  (:attr:`TransportStats.bad_input`) and reading goes on without a reopen, unless
  ``DATA_ERROR_LIMIT`` of them come in a row (then the device is treated as failed);
* only two things leave :meth:`read`: :class:`~drivers.errors.ConfigError` (a setting that will
  not fix itself: a port number that cannot be bound, an interface that does not exist) and
  :class:`~drivers.errors.TransportClosed` (the end of a recorded stream, or :meth:`close`; an
  error raised because :meth:`close` pulled the device from under a read is not counted).

:attr:`TransportStats.down_s` adds up the time between each failure and the next successful
open, so a report can say how long a source could not be read (what was lost on the wire).

Outputs (``companion play``) use :meth:`write` / :meth:`send`, which open on demand and raise
:class:`~drivers.errors.TransportError` for the caller to count.
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from drivers.errors import ConfigError, TransportClosed, TransportError
from drivers.frames import CanFrame, Received
from drivers.source import SourceKind

log = logging.getLogger(__name__)

BACKOFF_FIRST_S = 0.25
BACKOFF_MAX_S = 5.0
#: This many DATA_ERRORS in a row, with no good record between, count as a device failure.
DATA_ERROR_LIMIT = 50
#: Unreadable inputs are logged at most this often (each is counted).
BAD_INPUT_LOG_INTERVAL_S = 60.0


class Backoff:
    """Delays between reopen attempts: ``first_s``, doubling, at most ``max_s``."""

    __slots__ = ("_next", "first_s", "max_s")

    def __init__(self, first_s: float = BACKOFF_FIRST_S, max_s: float = BACKOFF_MAX_S) -> None:
        self.first_s = first_s
        self.max_s = max_s
        self._next = first_s

    def next_delay(self) -> float:
        """The delay before the next attempt (and double the one after)."""
        d = self._next
        self._next = min(self.max_s, self._next * 2.0)
        return d

    def reset(self) -> None:
        """After a success: the next failure waits ``first_s`` again."""
        self._next = self.first_s


@dataclass
class TransportStats:
    """What one transport did: open attempts and successes, records and bytes read, errors by
    exception type (every error is followed by a reopen attempt after the back-off), unreadable
    inputs by exception type (no reopen), and seconds spent failed (``down_s``: from each
    failure to the next open; an outage still going on is counted up to now by :meth:`lost_s`)."""

    attempts: int = 0
    opens: int = 0
    records: int = 0
    bytes: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    bad_input: Counter[str] = field(default_factory=Counter)
    last_error: str | None = None
    down_s: float = 0.0
    down_since: float | None = None

    @property
    def reconnects(self) -> int:
        """Open attempts after the first (each follows an error)."""
        return max(0, self.attempts - 1)

    def lost_s(self, now: float) -> float:
        """Seconds this transport could not be read so far (``now``: ``time.monotonic()``)."""
        ongoing = 0.0 if self.down_since is None else max(0.0, now - self.down_since)
        return self.down_s + ongoing


class Transport(abc.ABC):
    """Base of every transport (see the module docstring).

    ``source`` names the records it delivers. ``clock`` is the host monotonic clock that stamps
    them (injectable for tests). Subclasses set :attr:`kind` and implement the three methods.
    """

    kind: ClassVar[SourceKind] = "bytes"
    #: The backend's options dataclass (parsed from a config table by the registry).
    Options: ClassVar[type[Any]]
    #: Exceptions that end :meth:`read` instead of a reopen: settings that cannot work. A
    #: recorded stream makes every error fatal (a reopen would replay it from the start).
    FATAL: ClassVar[tuple[type[BaseException], ...]] = (ConfigError,)
    #: Exceptions of ``_read`` that mean one unreadable input, not a failed device: counted,
    #: no reopen (see the module docstring).
    DATA_ERRORS: ClassVar[tuple[type[BaseException], ...]] = ()

    def __init__(
        self,
        source: str,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        self.source = source
        #: The settings key this transport comes from (``sources.usbl.transport``), so a
        #: ConfigError found when it opens can name it; set by the registry.
        self.config_key: str | None = None
        self.clock = clock or time.monotonic
        self.stats = TransportStats()
        self._backoff = backoff or Backoff()
        self._is_open = False
        self._closed = False
        self._next_attempt = 0.0
        self._in_burst = 0
        self._data_errors_in_row = 0
        self._next_bad_log = 0.0
        self._wake = threading.Event()
        #: Bytes written after every successful (re)open: the codec's start-up commands (a
        #: DVL's configuration and reset, :func:`drivers.codecs.registry.codec_greeting`).
        self.greeting = b""

    # -- what a backend implements -----------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None:
        """Open the device once; raise on failure (ConfigError if it can never work)."""

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> Received | None:
        """One record within ``timeout_s`` or None; raise on failure (TransportClosed at an end)."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the device; may raise (the base swallows and counts it)."""

    def _write(self, data: bytes) -> int:
        """Write ``data``; return how many bytes were dropped (0 normally)."""
        raise TransportError(f"{self.describe()}: does not write bytes")

    def _send(self, frame: CanFrame) -> None:
        """Transmit one CAN frame."""
        raise TransportError(f"{self.describe()}: does not send CAN frames")

    def describe(self) -> str:
        """A short human-readable name (for logs and errors)."""
        return f"{type(self).__name__}({self.source})"

    # -- helpers for backends ----------------------------------------------------------------
    def _received(self, data: bytes) -> Received:
        """A chunk stamped with the host time now, the moment the read returned."""
        return Received(self.source, self.clock(), data)

    # -- the supervised loop -----------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        """True while the device is open (it may be between a failure and its reopen)."""
        return self._is_open

    def open(self) -> None:
        """Open now; TransportError (or ConfigError) if it fails. Optional: :meth:`read`
        opens on demand, and reopens after failures by itself."""
        if self._closed:
            raise TransportClosed(f"{self.describe()}: closed")
        if not self._is_open:
            self.stats.attempts += 1
            try:
                self._open()
            except TransportClosed:
                raise
            except self.FATAL:
                raise
            except Exception as e:
                self._failed(e, "open")
                raise TransportError(f"{self.describe()}: {e}") from e
            if not self._opened():
                raise TransportError(f"{self.describe()}: {self.stats.last_error}")

    def read(self, timeout_s: float) -> Received | None:
        """The next record within ``timeout_s``, or None (see the module docstring)."""
        deadline: float | None = None
        while True:
            if self._closed:
                raise TransportClosed(f"{self.describe()}: closed")
            if not self._is_open:
                now = time.monotonic()
                if deadline is None:
                    deadline = now + max(0.0, timeout_s)
                wait = self._next_attempt - now
                if wait > 0:
                    remaining = deadline - now
                    if remaining <= 0:
                        return None
                    self._wake.wait(min(wait, remaining))
                    continue
                self.stats.attempts += 1
                try:
                    self._open()
                except TransportClosed:
                    raise
                except self.FATAL:
                    raise
                except Exception as e:
                    self._failed(e, "open")
                    continue
                if not self._opened():
                    continue
            try:
                rec = self._read(timeout_s if deadline is None else self._left(deadline))
            except TransportClosed:
                self.close()
                raise
            except self.FATAL:
                raise
            except Exception as e:
                if self._closed:  # close() pulled the device from under this read
                    raise TransportClosed(f"{self.describe()}: closed") from None
                if deadline is None:
                    deadline = time.monotonic() + max(0.0, timeout_s)
                if isinstance(e, self.DATA_ERRORS) and self._bad_input(e):
                    continue
                self._failed(e, "read")
                continue
            if rec is not None:
                self._data_errors_in_row = 0
                st = self.stats
                st.records += 1
                st.bytes += len(rec.data) if rec.can is None else len(rec.can.data)
                if self._in_burst:
                    log.info("%s: recovered after %d error(s)", self.describe(), self._in_burst)
                    self._in_burst = 0
            return rec

    def read_batch(self, timeout_s: float, limit: int) -> list[Received]:
        """Up to ``limit`` records: the first within ``timeout_s``, then only those already
        there (:meth:`read` with no wait). An empty list when the timeout passed with nothing;
        TransportClosed only when nothing was read (the next call raises it). A backend that
        can hand out many records at once (a recorded session) overrides this."""
        out: list[Received] = []
        wait = timeout_s
        while len(out) < limit:
            try:
                rec = self.read(wait)
            except TransportClosed:
                if out:
                    return out
                raise
            if rec is None:
                break
            out.append(rec)
            wait = 0.0
        return out

    @staticmethod
    def _left(deadline: float) -> float:
        return max(0.0, deadline - time.monotonic())

    def write(self, data: bytes) -> int:
        """Write bytes (opening first if needed); returns bytes dropped. TransportError on failure."""
        self._ensure_open()
        try:
            return self._write(data)
        except TransportError:
            raise
        except Exception as e:
            self._failed(e, "write")
            raise TransportError(f"{self.describe()}: {e}") from e

    def send(self, frame: CanFrame) -> None:
        """Transmit a CAN frame (opening first if needed). TransportError on failure."""
        self._ensure_open()
        try:
            self._send(frame)
        except TransportError:
            raise
        except Exception as e:
            self._failed(e, "send")
            raise TransportError(f"{self.describe()}: {e}") from e

    def _ensure_open(self) -> None:
        if self._closed:
            raise TransportClosed(f"{self.describe()}: closed")
        if not self._is_open:
            if time.monotonic() < self._next_attempt:
                raise TransportError(f"{self.describe()}: not open (reopening after an error)")
            self.open()

    def close(self) -> None:
        """Close for good: later reads raise TransportClosed. Never raises."""
        self._closed = True
        self._wake.set()
        self._drop()

    def _drop(self) -> None:
        if not self._is_open:
            return
        self._is_open = False
        try:
            self._close()
        except Exception as e:  # a dead device fails to close in many ways; it is gone anyway
            self.stats.errors[type(e).__name__] += 1
            log.debug("%s: close: %s", self.describe(), e)

    def _opened(self) -> bool:
        """Mark open and write the greeting; False (counted, dropped) if writing it failed."""
        self._is_open = True
        st = self.stats
        st.opens += 1
        if st.down_since is not None:
            st.down_s += max(0.0, time.monotonic() - st.down_since)
            st.down_since = None
        if self.greeting:
            try:
                self._write(self.greeting)
            except Exception as e:
                self._failed(e, "greeting")
                return False
        self._backoff.reset()
        return True

    def _bad_input(self, err: BaseException) -> bool:
        """Count one unreadable input; False once too many came in a row (then it fails)."""
        name = type(err).__name__
        self.stats.bad_input[name] += 1
        self._data_errors_in_row += 1
        if self._data_errors_in_row >= DATA_ERROR_LIMIT:
            self._data_errors_in_row = 0
            return False
        now = time.monotonic()
        if now >= self._next_bad_log:  # at most one line a minute, however many come
            total = sum(self.stats.bad_input.values())
            log.warning(
                "%s: unreadable input dropped by the backend (%s: %s; %d so far); reading goes on",
                self.describe(),
                name,
                err,
                total,
            )
            self._next_bad_log = now + BAD_INPUT_LOG_INTERVAL_S
        return True

    def _failed(self, err: BaseException, during: str) -> None:
        name = type(err).__name__
        self.stats.errors[name] += 1
        self.stats.last_error = f"{during}: {name}: {err}"
        delay = self._backoff.next_delay()
        if self._in_burst == 0:
            log.warning(
                "%s: %s failed (%s: %s); reopening in %.2f s (further errors of this burst "
                "are counted, not logged)",
                self.describe(),
                during,
                name,
                err,
                delay,
            )
        self._in_burst += 1
        self._drop()
        now = time.monotonic()
        if self.stats.down_since is None:
            self.stats.down_since = now
        self._next_attempt = now + delay

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
