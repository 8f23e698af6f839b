"""UTC time-of-day stamps of a played session moved to the playback time (``companion play``).

A source whose clock is referenced to UTC (``clock = { reference = "utc" }``: a GNSS-
disciplined USBL top-side, an RTK receiver) stamps each sentence with the UTC time of day it
was valid. Played back as recorded, those stamps are hours or days old, and a live bridge with
the same clock setting maps every fix that far into the past. So ``play`` rewrites them: the
recorded UTC timeline is moved onto the playback's (``W(u) = W0 + (u - U0) / speed``, ``U0``
the recorded UTC of the first record of a pass and ``W0`` the wall clock when it is played), so
each sentence keeps its recorded age relative to when it is written (scaled with ``--speed``).
``--keep-utc`` writes them as recorded.

The sentence rewriting itself is the pure :func:`drivers.codecs.nmea.restamp_time_of_day`
(same length, checksum recomputed, anything it does not know left alone). This module only
reassembles lines: a line split across two recorded reads is written whole when its last part
is due (a few milliseconds later at most for the first part); a datagram source is complete
per record.
"""

from __future__ import annotations

from collections.abc import Callable

from drivers.codecs.nmea import SECONDS_PER_DAY, restamp_time_of_day

#: An incomplete line longer than this is not a sentence: it is passed on as it is.
MAX_HELD_BYTES = 4096


def time_of_day_mapper(
    recorded_unix_s: float, to_playback: Callable[[float], float]
) -> Callable[[float], float]:
    """The time-of-day rewrite for one record: a recorded time of day (s) is placed on the day
    nearest to the record's recorded UTC ``recorded_unix_s`` and mapped by ``to_playback``
    (recorded Unix seconds -> playback Unix seconds); the result is Unix seconds (the
    sentence keeps its time of day modulo a day)."""

    def new_time(tod_s: float) -> float:
        day = (recorded_unix_s // SECONDS_PER_DAY) * SECONDS_PER_DAY
        t = day + tod_s
        if t - recorded_unix_s > SECONDS_PER_DAY / 2:
            t -= SECONDS_PER_DAY
        elif recorded_unix_s - t > SECONDS_PER_DAY / 2:
            t += SECONDS_PER_DAY
        return to_playback(t)

    return new_time


class LineRestamper:
    """One source's byte stream with its time-of-day fields rewritten (see the module doc)."""

    def __init__(self, *, datagrams: bool = False) -> None:
        self._datagrams = datagrams
        self._held = b""

    def feed(self, data: bytes, new_time: Callable[[float], float]) -> bytes:
        """The bytes to write now for one recorded chunk: its complete lines rewritten
        (a datagram is always complete), an unfinished last line held back."""
        buf = self._held + data
        if self._datagrams:
            done, self._held = buf, b""
        else:
            cut = buf.rfind(b"\n") + 1
            done, self._held = buf[:cut], buf[cut:]
            if len(self._held) > MAX_HELD_BYTES:
                done, self._held = buf, b""
        return b"".join(
            restamp_time_of_day(line, new_time) for line in done.splitlines(keepends=True)
        )

    def flush(self) -> bytes:
        """What is still held (an unfinished last line), as it is."""
        out, self._held = self._held, b""
        return out
