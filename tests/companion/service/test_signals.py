"""SIGINT, SIGTERM and SIGHUP are clean stops (a dropped ssh session must not kill mid-write)."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from companion.service.signals import stop_on_signals


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_each_signal_sets_the_stop_flag_and_the_old_handler_comes_back(sig: int) -> None:
    before = signal.getsignal(sig)
    stop = threading.Event()
    with stop_on_signals(stop):
        os.kill(os.getpid(), sig)
        assert stop.wait(2.0)
    assert signal.getsignal(sig) == before
