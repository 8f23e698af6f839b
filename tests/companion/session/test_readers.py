"""Supervised readers over real ptys: a malformed SLCAN line, a pty that goes away and comes back,
a shutdown in the middle of a blocked read, and ``record`` saying what was lost.

CAN crosses the pty as SLCAN text read by python-can's own ``slcan`` interface, exactly as
``companion run`` reads ``companion play``'s ``slcan-pty`` output (and a USB SLCAN adapter).
"""

from __future__ import annotations

import os
import socket
import threading
import time
import tty
from pathlib import Path

import pytest

from companion.cli.main import main
from companion.config import load_config
from companion.session.acquire import Acquisition
from companion.session.format import SessionReader
from companion.session.record import open_transports, stats_of
from drivers.codecs.slcan import slcan_encode
from drivers.frames import CanFrame
from drivers.transports.pty import PtyOptions, PtyTransport

pytestmark = pytest.mark.slow


def _frame(i: int) -> bytes:
    return slcan_encode(CanFrame(0.0, 0x210, False, False, False, 8, bytes([i % 256] * 8)))


def _cfg(tmp_path: Path, channel: str) -> Path:
    p = tmp_path / "rec.toml"
    p.write_text(
        'version = 1\n[sources.dvl]\ncodec = "dvl_can"\n'
        f'transport = {{ type = "can", interface = "slcan", channel = "{channel}", '
        "sleep_after_open = 0 }\n[record]\nflush_interval_s = 0.1\n"
    )
    return p


def _drain(acq: Acquisition, seconds: float) -> int:
    n = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        n += len(acq.poll(0.05))
    return n


def test_a_malformed_slcan_line_costs_one_frame_not_the_reader(tmp_path: Path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    cfg = load_config(_cfg(tmp_path, os.ttyname(slave)), env={})
    acq = Acquisition(open_transports(cfg))
    acq.start()
    try:
        assert acq.wait_ready(5.0)
        for i in range(150):
            os.write(master, b"t21G8ZZ\r" if i == 50 else _frame(i))  # python-can: ValueError
            time.sleep(0.002)
        got = _drain(acq, 1.0)
    finally:
        acq.stop()
        os.close(master)
        os.close(slave)
    t = acq.transports[0]
    assert got == 149  # only the malformed line is lost (the issue: 100 of 150 were)
    assert t.stats.bad_input == {"ValueError": 1}
    assert t.stats.opens == 1 and t.stats.reconnects == 0  # no reopen, no back-off gap
    assert sum(t.stats.errors.values()) == 0


def test_an_slcan_pty_that_goes_away_comes_back(tmp_path: Path) -> None:
    link = tmp_path / "dvl-pty"
    cfg = load_config(_cfg(tmp_path, str(link)), env={})

    def player() -> PtyTransport:
        p = PtyTransport("dvl", PtyOptions(link=str(link)))
        p.open()
        return p

    first = player()
    acq = Acquisition(open_transports(cfg))
    acq.start()
    try:
        assert acq.wait_ready(5.0)
        for i in range(20):
            first.write(_frame(i))
        before = _drain(acq, 0.5)
        first.close()  # the sensor (or companion play) goes away: the pty and its link too
        _drain(acq, 1.0)
        second = player()  # and comes back on the same link
        deadline = time.monotonic() + 15.0
        after = 0
        i = 0
        while after < 20 and time.monotonic() < deadline:
            second.write(_frame(i))
            i += 1
            after += _drain(acq, 0.05)
        second.close()
    finally:
        acq.stop()
    t = acq.transports[0]
    assert before == 20 and after >= 20
    assert sum(t.stats.errors.values()) >= 1 and t.stats.opens >= 2
    assert t.stats.down_s > 0.0


def test_closing_during_a_blocked_read_is_not_a_transport_error(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = tmp_path / "udp.toml"
    p.write_text(
        f'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        f'transport = {{ type = "udp", host = "127.0.0.1", port = {port} }}\n'
    )
    acq = Acquisition(open_transports(load_config(p, env={})))
    acq.start()
    acq.wait_ready(5.0)
    _drain(acq, 0.3)
    acq.stop()
    st = stats_of(acq)
    assert st.transport_errors["usbl"] == 0
    # Nothing was sent to it: not an error, but a loss (a UDP socket opens with no sensor).
    assert st.never_delivered == ["usbl"] and st.lost
    assert st.loss_lines() == ["usbl: opened but never delivered a record (nothing arrived)"]


def test_record_reports_what_was_lost_and_exits_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    cfg = _cfg(tmp_path, os.ttyname(slave))
    out = tmp_path / "session"
    stop = threading.Event()

    def sensor() -> None:
        i = 0
        while not stop.is_set():
            os.write(master, b"t21G8ZZ\r" if i == 30 else _frame(i))  # not hex
            i += 1
            time.sleep(0.01)

    th = threading.Thread(target=sensor)
    th.start()
    try:
        rc = main(
            ["record", "--config", str(cfg), "--out", str(out), "--duration", "1.5", "--quiet"]
        )
    finally:
        stop.set()
        th.join()
        os.close(master)
        os.close(slave)
    text = capsys.readouterr().out
    assert rc == 3, text
    assert "lost: dvl: 1 inputs the backend could not read (ValueError 1)" in text
    recorded = sum(1 for _ in SessionReader(out).iter_source("dvl"))
    assert f"recorded {recorded} records" in text and recorded > 50
