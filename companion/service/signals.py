"""SIGTERM / SIGINT as a stop request: the loop ends and logs are closed cleanly."""

from __future__ import annotations

import signal
import threading
from types import FrameType


def install_stop_signals(stop: threading.Event) -> None:
    """Make SIGTERM and SIGINT set ``stop`` instead of killing the process mid-write."""

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
