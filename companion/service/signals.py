"""SIGTERM / SIGINT / SIGHUP as a stop request: the loop ends and logs are closed cleanly."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """While inside, SIGINT, SIGTERM and SIGHUP set ``stop`` instead of killing the process mid-write.

    Only the main thread can install handlers; elsewhere (a test running a command in a
    thread) this does nothing. The previous handlers come back on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    # SIGHUP too: a closed terminal (an ssh session dropped on the boat) is a clean stop.
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
