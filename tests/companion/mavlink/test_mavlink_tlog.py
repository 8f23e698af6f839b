"""tlog writer: the MAVProxy format, rotation, and read back by pymavlink's own reader."""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.fusion.solution import NavSolution
from companion.mavlink.geo import VehicleFrame
from companion.mavlink.messages import (
    build_heartbeat,
    build_vision_position_estimate,
    vision_covariance,
)
from companion.mavlink.tlog import TlogWriter, iter_tlog_records
from drivers.errors import TransportError
from drivers.geodesy import GeoPoint, LocalFrame

T0 = 1_700_000_000.0

# pymavlink's reader runs in a child process: mavutil keeps module-level state (dialect,
# MAVLINK20 in os.environ) that must not leak into this test process.
READER = r"""
import json, sys
from pymavlink import mavutil
out = []
for path in sys.argv[1:]:
    m = mavutil.mavlink_connection(path)
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        d = {"type": msg.get_type(), "t": msg._timestamp, "sys": msg.get_srcSystem()}
        if msg.get_type() == "VISION_POSITION_ESTIMATE":
            d["cov0"] = msg.covariance[0]
            d["reset"] = msg.reset_counter
        out.append(d)
print(json.dumps(out))
"""


def read_with_pymavlink(*paths: Path) -> list[dict[str, object]]:
    res = subprocess.run(
        [sys.executable, "-c", READER, *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return list(json.loads(res.stdout))


def packets(n: int) -> list[bytes]:
    """n packets: heartbeats and VISION_POSITION_ESTIMATEs with extension fields set."""
    out = io.BytesIO()
    mav = mav2.MAVLink(out, srcSystem=1, srcComponent=197)
    vf = VehicleFrame(LocalFrame(GeoPoint(45.0, 10.0)), GeoPoint(45.0, 10.0))
    raw = []
    for k in range(n):
        start = out.tell()
        if k % 2 == 0:
            mav.send(build_heartbeat(mav2.MAV_STATE_ACTIVE))
        else:
            s = NavSolution.from_variances(float(k), k * 0.5, -k * 0.25, 2.0, (0.5, 0.5, 0.01))
            mav.send(build_vision_position_estimate(s, vf, unix_valid_s=T0, reset_counter=k))
        raw.append(out.getvalue()[start:])
    return raw


def test_record_format_is_big_endian_microseconds_then_packet(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, wall_clock=lambda: T0)
    pkt = packets(1)[0]
    w.write(pkt, T0 + 0.123456)
    w.close()
    assert w.path is not None
    data = w.path.read_bytes()
    assert data[:8] == struct.pack(">Q", round((T0 + 0.123456) * 1e6))
    assert data[8:] == pkt
    assert list(iter_tlog_records(w.path)) == [(pytest.approx(T0 + 0.123456), pkt)]


def test_pymavlink_reads_it_back(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, wall_clock=lambda: T0)
    raws = packets(40)
    for k, p in enumerate(raws):
        w.write(p, T0 + 0.1 * k)
    w.close()
    assert w.path is not None
    got = read_with_pymavlink(w.path)
    assert [g["type"] for g in got] == ["HEARTBEAT", "VISION_POSITION_ESTIMATE"] * 20
    assert [g["t"] for g in got] == pytest.approx([T0 + 0.1 * k for k in range(40)], abs=1e-6)
    vpes = [g for g in got if g["type"] == "VISION_POSITION_ESTIMATE"]
    assert [g["reset"] for g in vpes] == list(range(1, 40, 2))  # extension field read back
    # covariance[0] as sent: scaled so that ArduPilot's posErr is sqrt(0.5) (vision_covariance)
    sent = vision_covariance(NavSolution.from_variances(1.0, 0.0, 0.0, 2.0, (0.5, 0.5, 0.01)), 0.0)
    assert all(g["cov0"] == pytest.approx(sent[0], rel=1e-6) for g in vpes)


def test_rotation_by_size_keeps_every_record(tmp_path: Path) -> None:
    raws = packets(60)
    w = TlogWriter(tmp_path, max_bytes=1000, wall_clock=lambda: T0)
    for k, p in enumerate(raws):
        w.write(p, T0 + k)
    w.close()
    assert len(w.paths) > 3
    assert all(p.stat().st_size <= 1000 for p in w.paths)
    assert sorted(w.paths) == w.paths  # names sort in write order
    records = [r for p in w.paths for _, r in iter_tlog_records(p)]
    assert records == raws
    assert len(read_with_pymavlink(*w.paths)) == 60


def test_torn_last_record_is_not_returned(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, wall_clock=lambda: T0)
    raws = packets(3)
    for p in raws:
        w.write(p, T0)
    w.close()
    assert w.path is not None
    data = w.path.read_bytes()
    w.path.write_bytes(data[:-5])
    assert [r for _, r in iter_tlog_records(w.path)] == raws[:2]


def test_unwritable_directory_is_a_transport_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(TransportError):
        TlogWriter(blocker / "sub")


class StepClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def full_fs(tmp_path: Path) -> Iterator[tuple[Path, Path]]:
    """A 1 MiB tmpfs filled up (a real ENOSPC: creating a file still works, writing does
    not), and the filler file that frees it again; skipped where no tmpfs can be mounted."""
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
        filler = mnt / "filler"
        with open(filler, "wb") as f, contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        yield mnt, filler
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_full_disk_backs_off_and_makes_no_empty_files(full_fs: tuple[Path, Path]) -> None:
    """Issue 18: on a full disk the tlog made a new empty file every second (27 in 27 s).
    Now it retries the same file after 1, 2, 4, 8, 16 s."""
    mnt, filler = full_fs
    clock = StepClock()
    w = TlogWriter(mnt / "tlog", wall_clock=lambda: T0, clock=clock)
    raw = packets(2)
    n = 0
    opens_at: list[float] = []
    while clock.t < 27.0:
        before = w.opens
        w.write(raw[n % 2])
        n += 1
        if w.opens != before:
            opens_at.append(round(clock.t, 1))
        w.flush()  # the adapter flushes every poll
        clock.t += 0.1
    assert w.error is not None and "No space left on device" in w.error
    assert w.path is not None and list((mnt / "tlog").iterdir()) == [w.path] == w.paths
    gaps = [b - a for a, b in itertools.pairwise(opens_at)]
    assert len(opens_at) == 5  # not 27: 1 s doubling, never reset by a mere open
    assert gaps == pytest.approx([1.0, 2.0, 4.0, 8.0], abs=0.15)
    assert w.records == 0 and w.dropped == n
    # The disk has room again: the next retry writes into the same name, and it reads back.
    filler.unlink()
    clock.t = 31.6
    for k in range(10):
        w.write(raw[k % 2])
    w.flush()
    assert w.error is None and w.records == 10 and len(w.paths) == 1
    w.write(raw[0])
    w.close()
    assert len(list(iter_tlog_records(w.path))) == 11 == w.records
    assert w.records + w.dropped == n + 11


FSIZE_CHILD = r"""
import json, resource, signal, sys
from pathlib import Path
from companion.mavlink.tlog import TlogWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))  # no file may grow: every write fails
t = [0.0]
w = TlogWriter(Path(sys.argv[1]), wall_clock=lambda: 1.7e9, clock=lambda: t[0])
pkt = bytes.fromhex(sys.argv[2])
opens_at, n = [], 0
while t[0] < 27.0:
    before = w.opens
    w.write(pkt)
    n += 1
    if w.opens != before:
        opens_at.append(t[0])
    w.flush()
    t[0] += 0.1
error = w.error
resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))  # room again
t[0] = 31.6
for _ in range(10):
    w.write(pkt)
w.close()
files = sorted(p.name for p in Path(sys.argv[1]).iterdir())
print(json.dumps({"opens_at": opens_at, "error": error, "n": n, "files": files,
                  "records": w.records, "dropped": w.dropped, "after": w.error}))
"""


def test_refused_writes_back_off_without_root(tmp_path: Path) -> None:
    """The same without a tmpfs (no root needed): a child whose RLIMIT_FSIZE is 0 has every
    write refused by the OS (EFBIG) while files can still be created, as on a full disk."""
    res = subprocess.run(
        [sys.executable, "-c", FSIZE_CHILD, str(tmp_path / "tlog"), packets(1)[0].hex()],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    r = json.loads(res.stdout)
    assert r["error"] is not None and "too large" in r["error"].lower()
    assert len(r["opens_at"]) == 5  # 1, 2, 4, 8 s apart: not one file a second
    gaps = [b - a for a, b in itertools.pairwise(r["opens_at"])]
    assert gaps == pytest.approx([1.0, 2.0, 4.0, 8.0], abs=0.15)
    assert len(r["files"]) == 1  # the refused empty file was retried under its name
    assert r["after"] is None and r["records"] == 10 and r["dropped"] == r["n"]
    assert len(list(iter_tlog_records(tmp_path / "tlog" / r["files"][0]))) == 10
