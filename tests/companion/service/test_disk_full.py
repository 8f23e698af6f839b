"""A disk that refuses writes: the logs degrade, count what they lost, retry, and stay readable.

Two real sources of ENOSPC: ``/dev/full`` (every write fails with ENOSPC; a data file symlinked
to it is a disk that is full from that file on, no root needed) and, where this process may
mount one, a small tmpfs filled up with a filler file (a real full file system, freed again
by deleting the filler).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.mavlink.tlog import TlogWriter, iter_tlog_records
from companion.service.fieldlog import FieldLog, GuardedText
from companion.session.format import RETRY_FIRST_S, SessionReader, SessionWriter
from drivers.errors import SessionError
from drivers.source import SourceSpec

SOURCES = {"ins": SourceSpec("bytes", "vectornav")}


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs (skipped where this process may not mount one: the /dev/full tests
    cover ENOSPC there)."""
    mnt = tmp_path / "fs"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(fs: Path, leave_bytes: int) -> Path:
    """Fill ``fs`` until about ``leave_bytes`` are free; returns the filler file."""
    filler = fs / "filler"
    st = os.statvfs(fs)
    free = st.f_bavail * st.f_frsize
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, free - leave_bytes))
    return filler


def _chunk(i: int) -> bytes:
    return b"%05d" % i + b"x" * 11  # 16 bytes: 42-byte lines


def test_full_disk_degrades_counts_every_record_and_resumes_in_the_next_file(
    tmp_path: Path,
) -> None:
    clock = Clock()
    d = tmp_path / "s"
    w = SessionWriter(d, SOURCES, max_file_bytes=200, flush_interval_s=0.1, clock=clock)
    (d / "ins.001.chunks").symlink_to("/dev/full")  # the disk is full from file 001 on
    for i in range(12):
        w.write_bytes("ins", float(i), _chunk(i))
        clock.t += 0.05
    assert w.error is not None and "No space left on device" in w.error
    assert not w.writing
    during = w.dropped
    assert during > 0
    for i in range(12, 15):  # still inside the back-off: dropped, counted
        w.write_bytes("ins", float(i), _chunk(i))
    assert w.dropped == during + 3
    clock.t += RETRY_FIRST_S
    for i in range(15, 20):  # the retry opens file 002, a file the disk takes
        w.write_bytes("ins", float(i), _chunk(i))
    assert w.writing and w.error is None
    w.close()
    with pytest.raises(SessionError, match="not a regular file"):
        list(SessionReader(d).iter_source("ins"))  # a reader never reads a device
    (d / "ins.001.chunks").unlink()
    (d / "ins.001.chunks").touch()  # what a real full disk leaves: a file that stayed empty
    r = SessionReader(d)
    got = [rec.data for rec in r.iter_source("ins")]
    assert len(got) + w.dropped == 20  # every record either on disk or counted
    assert got == sorted(got)  # in order, none twice
    assert got[-5:] == [_chunk(i) for i in range(15, 20)]
    assert w.counts["ins"] == len(got)
    assert w.dropped_bytes["ins"] == 16 * w.dropped
    assert w.failures == 1 and w.first_error is not None


def test_unusable_session_directory_is_one_session_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SessionError, match="cannot create the session"):
        SessionWriter(blocker / "s", SOURCES)


def test_tmpfs_filled_up_mid_session(small_fs: Path) -> None:
    clock = Clock()
    d = small_fs / "s"
    w = SessionWriter(d, SOURCES, flush_interval_s=0.1, clock=clock)
    filler = _fill(small_fs, 8192)
    i = 0
    while w.writing and i < 10_000:
        w.write_bytes("ins", float(i), _chunk(i))
        clock.t += 0.01
        i += 1
    assert not w.writing and w.error is not None and "No space left" in w.error
    for _ in range(5):
        w.write_bytes("ins", float(i), _chunk(i))
        i += 1
    before = i
    filler.unlink()  # space again: the next retry takes it
    clock.t += RETRY_FIRST_S
    for _ in range(10):
        w.write_bytes("ins", float(i), _chunk(i))
        clock.t += 0.01
        i += 1
    w.close()
    assert w.closed and not w.writing
    r = SessionReader(d)
    got = list(r.iter_source("ins"))
    assert len(got) + w.dropped == i
    assert [rec.data for rec in got[-10:]] == [_chunk(k) for k in range(before, i)]
    assert len(r.torn) <= 1  # at most the line the full disk cut


def test_tlog_on_a_full_tmpfs_drops_counts_and_reopens(small_fs: Path) -> None:
    clock = Clock()
    w = TlogWriter(small_fs / "tlog", wall_clock=lambda: 1.7e9, clock=clock)
    filler = _fill(small_fs, 4096)
    packet = b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00" + bytes(9) + b"\x00\x00"
    n = 0
    while w.error is None and n < 100_000:
        w.write(packet)
        n += 1
        if n % 50 == 0:
            w.flush()
    assert w.error is not None and "No space" in w.error
    w.write(packet)
    n += 1
    filler.unlink()
    clock.t += 1.0
    for _ in range(20):
        w.write(packet)
        n += 1
    w.close()
    assert w.error is None and len(w.paths) == 2
    on_disk = sum(1 for p in w.paths for _ in iter_tlog_records(p))
    assert on_disk == w.records and w.records + w.dropped == n


def test_estimates_file_on_a_full_disk_never_raises(tmp_path: Path) -> None:
    clock = Clock()
    (tmp_path / "estimates.csv").symlink_to("/dev/full")
    g = GuardedText(tmp_path / "estimates.csv", header="a,b\n", clock=clock)
    for i in range(3):
        g.write(f"{i},{i}\n")
    g.flush()
    assert g.error is not None and g.dropped == 3 and g.lines == 0
    g.write("3,3\n")
    assert g.dropped == 4


def test_field_log_pauses_below_min_free_and_says_so(tmp_path: Path) -> None:
    clock = Clock()
    fl = FieldLog(
        tmp_path / "run",
        lambda p: SessionWriter(p, SOURCES, clock=clock),
        min_free_mib=1e12,  # never enough
        clock=clock,
    )
    assert fl.writer is not None
    lines = fl.check()
    assert fl.state()[0] == "degraded" and lines and "paused" in lines[0]
    fl.writer.write_bytes("ins", 1.0, b"abc")
    assert fl.status()["dropped_records"] == {"ins": 1}
    fl.close()


@pytest.mark.slow
def test_record_ends_cleanly_on_a_full_disk(tmp_path: Path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    cfg = tmp_path / "rec.toml"
    cfg.write_text(
        f'version = 1\n[sources.ins]\ncodec = "vectornav"\n'
        f'transport = {{ type = "serial", port = "{os.ttyname(slave)}" }}\n'
        "[record]\nflush_interval_s = 0.1\n"
    )
    out = tmp_path / "session"
    out.mkdir()
    (out / "ins.000.chunks").symlink_to("/dev/full")
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "record", "--config", str(cfg), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(300):
            os.write(master, b"$VNYMR,+000.000*XX\r\n")
            if proc.poll() is not None:
                break
            import time

            time.sleep(0.02)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
        os.close(slave)
    assert proc.returncode == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "No space left on device" in lines[0], stderr
    assert "Traceback" not in stderr
    assert "records not written to disk" in stdout
    SessionReader(out)  # the manifest is intact: a readable session


@pytest.mark.slow
def test_the_service_keeps_sending_positions_while_its_disk_is_full(small_fs: Path) -> None:
    """companion run with its field log on a 1 MiB tmpfs that fills up mid-run: positions go
    on, the status and a STATUSTEXT say the log is degraded, and once space is back the log
    resumes and the session is readable."""
    import json
    import socket
    import threading
    import time
    import uuid

    from companion.config import load_config
    from companion.service.run import run_service
    from companion.session.play import play_session
    from companion.sim.autopilot import BenchAutopilot
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    tmp = small_fs.parent
    session = tmp / "sim"
    write_session(simulate(SimConfig(scenario="s1", duration_s=40.0, seed=4)), session)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        usbl_port = s.getsockname()[1]
    link, channel = tmp / "ins-pty", f"full-{uuid.uuid4().hex}"
    ap = BenchAutopilot()
    status_path = tmp / "status.json"
    cfg_path = tmp / "bridge.toml"
    cfg_path.write_text(f"""
version = 1
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{link}" }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "virtual", channel = "{channel}" }}
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
[engine]
alpha = 0.8
[mavlink]
connection = "udpout:127.0.0.1:{ap.port}"
outputs = ["vision_position_estimate"]
[service]
status_file = "{status_path}"
status_interval_s = 0.2
[logging]
dir = "{small_fs / "logs"}"
min_free_mib = 0
[record]
flush_interval_s = 0.2
""")
    stop_play, stop_run = threading.Event(), threading.Event()
    opened = threading.Event()
    player = threading.Thread(
        target=play_session,
        args=(
            session,
            {
                "ins": f"pty:{link}",
                "dvl": f"can:virtual:{channel}",
                "usbl": f"udp:127.0.0.1:{usbl_port}",
            },
        ),
        kwargs={
            "speed": 2.0,
            "wait_ready_s": 1.5,
            "stop_event": stop_play,
            "on_open": lambda _d: opened.set(),
        },
    )
    player.start()
    assert opened.wait(10)
    runner = threading.Thread(
        target=run_service, args=(load_config(cfg_path, env={}),), kwargs={"stop": stop_run}
    )
    runner.start()

    def pump(seconds: float) -> dict[str, object]:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            ap.pump(time.monotonic())
            time.sleep(0.01)
        return dict(json.loads(status_path.read_text()))

    try:
        st = pump(6.0)
        assert st["logging"]["state"] == "ok"  # type: ignore[index]
        vpe_before = ap.counts["VISION_POSITION_ESTIMATE"]
        filler = _fill(small_fs, 0)  # the disk is full now
        st = pump(4.0)
        log_state = st["logging"]
        assert log_state["state"] == "degraded", log_state  # type: ignore[index]
        assert sum(log_state["dropped_records"].values()) > 0  # type: ignore[index]
        vpe_full = ap.counts["VISION_POSITION_ESTIMATE"]
        assert vpe_full > vpe_before + 20  # positions keep going out (10 Hz)
        told = "".join(m.text for m in ap.of("STATUSTEXT"))
        assert "logging ok -> degraded (raw log: write: No space left on device)" in told
        filler.unlink()  # space again
        st = pump(5.0)
        assert st["logging"]["state"] == "ok", st["logging"]  # type: ignore[index]
        assert ap.counts["VISION_POSITION_ESTIMATE"] > vpe_full + 20
    finally:
        stop_play.set()
        stop_run.set()
        player.join(10)
        runner.join(10)
        ap.close()
    run_dir = next((small_fs / "logs").iterdir())
    r = SessionReader(run_dir)
    assert sum(1 for _ in r.iter_source("ins")) > 0
    assert len(r.files("ins")) >= 2  # the log went on in a new file after the failure
