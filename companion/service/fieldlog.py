"""The service's field log, kept going through a full or failing disk without stopping navigation.

``companion run`` logs three things per run into ``<logging.dir>/<UTC start>/``: the raw session
(:class:`~companion.session.format.SessionWriter`), the MAVLink tlog (written by the adapter,
:class:`~companion.mavlink.tlog.TlogWriter`) and ``estimates.csv``. Each of them *degrades*
instead of raising when the file system refuses a write: it closes what it had open, counts what
it could not write, and tries again after a back-off. :class:`FieldLog` holds the session and
the estimates, adds the free-space guard (below ``logging.min_free_mib`` the raw log is paused;
it resumes once there is ``RESUME_MARGIN`` more), and sums all three up as one health:

* ``ok``: everything is written;
* ``degraded``: something is not (a write failed and waits for its retry, the guard paused the
  raw log, or the run directory could not be created yet), with the reason and the counts;
* ``off``: ``logging.enabled = false``.

Every change of that state is returned by :meth:`FieldLog.check` as one line, which the service
logs and sends to the vehicle as STATUSTEXT. Navigation and MAVLink output never wait for it.

A flood is never logged whole: the raw session holds what the service decoded, and a flooding
source is decoded at a trickle (:mod:`companion.session.budget`), so the log keeps a bounded
sample of it; what its queue dropped unseen is counted in ``queue-drops.json`` beside the data
files (:meth:`FieldLog.note_drops`, replaced at every status interval while it changes).
"""

from __future__ import annotations

import contextlib
import errno
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from companion.service.status_model import LoggingStatus, WriterCounts, as_dict
from companion.session.budget import write_drops
from companion.session.format import SessionWriter
from drivers.errors import SessionError
from drivers.transports.base import Backoff

#: errno values that say "the disk is (temporarily) unusable" rather than "this path is wrong":
#: the service degrades on them; any other OSError on the log directory is a config error.
DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG})
#: The raw log resumes when free space is this much above ``logging.min_free_mib`` (MiB).
RESUME_MARGIN_MIB = 16.0


def free_mib(path: Path) -> float:
    """Free space of the file system holding ``path`` (inf when it cannot be asked)."""
    try:
        return shutil.disk_usage(path).free / (1 << 20)
    except OSError:
        return float("inf")


class GuardedText:
    """A text file (``estimates.csv``) whose writes never raise.

    Opened on the first write (so it can wait for its directory); ``header`` is written at the
    top of the file when it is created. A refused write closes the file and counts the lines
    not written (:attr:`dropped`); it is reopened for appending after a back-off.
    """

    def __init__(self, path: Path, *, header: str = "", clock: Callable[[], float]) -> None:
        self.path = path
        self.lines = 0
        self.dropped = 0
        self.error: str | None = None
        self._header = header
        self._fh: IO[str] | None = None
        self._pending = 0
        self._backoff = Backoff(1.0, 30.0)
        self._retry_at = 0.0
        self._clock = clock
        self._created = False

    def _open(self) -> bool:
        try:
            fh = open(self.path, "a" if self._created else "w", encoding="utf-8", newline="\n")  # noqa: SIM115
            self._fh = fh
            if not self._created and self._header:
                fh.write(self._header)
        except OSError as e:
            self._failed(e)
            return False
        self._created = True
        self.error = None
        self._backoff.reset()
        return True

    def _failed(self, e: OSError) -> None:
        fh, self._fh = self._fh, None
        if fh is not None:
            with contextlib.suppress(OSError):
                fh.close()
        self.dropped += self._pending
        self.lines -= self._pending
        self._pending = 0
        self.error = f"{self.path.name}: {e.strerror or e}"
        self._retry_at = self._clock() + self._backoff.next_delay()

    def write(self, text: str) -> int:
        """Write ``text`` (whole lines); returns len(text) as ``IO.write`` does."""
        n = text.count("\n")
        if self._fh is None and (self._clock() < self._retry_at or not self._open()):
            self.dropped += n
            return len(text)
        assert self._fh is not None
        self._pending += n
        self.lines += n
        try:
            self._fh.write(text)
        except OSError as e:
            self._failed(e)
        return len(text)

    def flush(self) -> None:
        if self._fh is None:
            return
        try:
            self._fh.flush()
        except OSError as e:
            self._failed(e)
            return
        self._pending = 0

    def close(self) -> None:
        self.flush()
        fh, self._fh = self._fh, None
        if fh is not None:
            try:
                fh.close()
            except OSError as e:
                self._fh = fh
                self._failed(e)


class FieldLog:
    """The run's session writer and estimates file, their retries and the free-space guard.

    ``make_writer(directory)`` creates the SessionWriter (``record``'s settings); it is retried
    with back-off while the disk refuses it. ``tlog`` is a callable returning the adapter's
    ``(dropped, error)`` (or None without MAVLink). ``clock``: host monotonic seconds.
    """

    def __init__(
        self,
        run_dir: Path | None,
        make_writer: Callable[[Path], SessionWriter],
        *,
        min_free_mib: float,
        clock: Callable[[], float],
        tlog: Callable[[], tuple[int, str | None]] | None = None,
        estimates_header: str = "",
    ) -> None:
        self.run_dir = run_dir
        self.writer: SessionWriter | None = None
        self.estimates: GuardedText | None = None
        self._make = make_writer
        self._min_free = min_free_mib
        self._clock = clock
        self._tlog = tlog
        self._backoff = Backoff(1.0, 30.0)
        self._retry_at = 0.0
        self.create_error: str | None = None
        self._announced = "off" if run_dir is None else "ok"
        self._reason: str | None = None
        self._closed: tuple[str, str | None] | None = None
        self._drops_written: dict[str, tuple[int, int]] = {}
        if run_dir is not None:
            self.estimates = GuardedText(
                run_dir / "estimates.csv", header=estimates_header, clock=clock
            )
            self._create()

    def _create(self) -> None:
        assert self.run_dir is not None
        try:
            self.writer = self._make(self.run_dir)
        except SessionError as e:
            self.create_error = str(e)
            self._retry_at = self._clock() + self._backoff.next_delay()
            return
        self.create_error = None

    def check(self) -> list[str]:
        """Retry what is due, apply the free-space guard; the state changes, as lines."""
        if self.run_dir is None:
            return []
        if self.writer is None and self._clock() >= self._retry_at:
            self._create()
        w = self.writer
        if w is not None:
            free = free_mib(self.run_dir)
            if w.paused is None and free < self._min_free:
                w.pause(f"{free:.0f} MiB free < logging.min_free_mib {self._min_free:g}")
            elif w.paused is not None and free >= self._min_free + RESUME_MARGIN_MIB:
                w.resume()
            w.tick()  # retries a failed writer when its back-off is over
        if self.estimates is not None:
            self.estimates.flush()
        state, reason = self.state()
        out: list[str] = []
        if state != self._announced or (state == "degraded" and reason != self._reason):
            if state == "degraded":
                out.append(f"companion: field log degraded: {reason}")
            else:
                out.append(f"companion: field log {self._announced} -> {state}")
            self._announced = state
        self._reason = reason
        return out

    def state(self) -> tuple[str, str | None]:
        """(``ok`` | ``degraded`` | ``off``, the reason when degraded); after :meth:`close`,
        the state it closed in."""
        if self._closed is not None:
            return self._closed
        if self.run_dir is None:
            return "off", None
        if self.writer is None:
            return "degraded", self.create_error or "field log not created"
        w = self.writer
        if w.paused is not None:
            return "degraded", f"raw log paused: {w.paused}"
        if w.error is not None:
            return "degraded", f"raw log: {w.error}"
        if self._tlog is not None:
            _, err = self._tlog()
            if err is not None:
                return "degraded", err
        if self.estimates is not None and self.estimates.error is not None:
            return "degraded", self.estimates.error
        return "ok", None

    def status(self) -> dict[str, Any]:
        """The ``logging`` part of the service status, as the status file writes it."""
        return as_dict(self.logging_status())

    def logging_status(self) -> LoggingStatus:
        """The ``logging`` part of the service status."""
        state, reason = self.state()
        w = self.writer
        return LoggingStatus(
            dir=None if self.run_dir is None else str(self.run_dir),
            state=state,
            reason=reason,
            paused=reason is not None and reason.startswith("raw log paused"),
            writer=None
            if w is None
            else WriterCounts(
                written=dict(w.counts),
                dropped_records=dict(w.dropped_records),
                dropped_bytes=dict(w.dropped_bytes),
                failures=w.failures,
                first_error=w.first_error,
            ),
            tlog_dropped=None if self._tlog is None else self._tlog()[0],
            estimates_dropped=None if self.estimates is None else self.estimates.dropped,
        )

    def note_drops(self, queues: dict[str, Any]) -> None:
        """Keep the session's ``queue-drops.json`` (per source: records and bytes its queue
        dropped unseen, the floods) up to date; written only when a count changed, never
        raises (:func:`companion.session.budget.write_drops`)."""
        if self.run_dir is None or self.writer is None:
            return
        counts = {
            n: (int(q.get("dropped_records", 0)), int(q.get("dropped_bytes", 0)))
            for n, q in queues.items()
        }
        if counts != self._drops_written and write_drops(self.run_dir, queues):
            self._drops_written = counts

    def close(self) -> None:
        state = self.state()
        if self.estimates is not None:
            self.estimates.close()
        if self.writer is not None:
            self.writer.close()
        self._closed = state
