"""Session format: write -> read is lossless, torn tails are survived, can-utils compatible."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.session.format import (
    SessionReader,
    SessionWriter,
    SourceSpec,
    format_can_line,
    parse_can_line,
)
from drivers.errors import SessionError

SOURCES = {"ins": SourceSpec("bytes", "vectornav"), "dvl": SourceSpec("can", "dvl_can")}


def _msg(t: float, ident: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=ident, data=data, channel="can0", **kw)


def test_roundtrip_and_merge_order(tmp_path: Path) -> None:
    d = tmp_path / "s"
    chunks = [(round(0.5 + i * 0.01, 6), bytes([i, 255 - i]) * (i + 1)) for i in range(50)]
    with SessionWriter(d, SOURCES, created_utc="2026-01-01T00:00:00Z", monotonic_anchor_s=0.0) as w:
        for i, (t, b) in enumerate(chunks):
            w.write_bytes("ins", t, b)
            w.write_can(
                "dvl", _msg(t + 0.005, 0x210 + i % 3, bytes([i]) * (i % 9), is_extended_id=False)
            )
        w.write_can("dvl", _msg(2.0, 0x1ABCDEF, b"\x01\x02", is_extended_id=True))
        w.write_can("dvl", _msg(2.1, 0x4, b"\x00" * 8, is_error_frame=True, is_extended_id=False))
        w.write_can("dvl", _msg(2.2, 0x123, b"", is_remote_frame=True, dlc=4, is_extended_id=False))
    r = SessionReader(d)
    got = [(rec.t_host_s, rec.data) for rec in r.iter_source("ins")]
    assert got == chunks
    merged = list(r.iter_merged())
    assert [m.t_host_s for m in merged] == sorted(m.t_host_s for m in merged)
    cans = list(r.iter_source("dvl"))
    frames = [c.can for c in cans if c.can is not None]
    assert frames[-3].is_extended_id and frames[-3].arbitration_id == 0x1ABCDEF
    assert frames[-2].is_error_frame and frames[-1].is_remote_frame and frames[-1].dlc == 4
    assert r.torn == []


def test_python_can_reads_our_candump_files(tmp_path: Path) -> None:
    d = tmp_path / "s"
    sent = [_msg(1.0 + i / 20, 0x210, bytes(range(i % 9)), is_extended_id=False) for i in range(20)]
    with SessionWriter(d, SOURCES) as w:
        for m in sent:
            w.write_can("dvl", m)
    got = list(can.CanutilsLogReader(str(d / "dvl.000.log")))
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.timestamp, m.arbitration_id, bytes(m.data)) for m in sent
    ]


def test_we_read_python_can_written_logs(tmp_path: Path) -> None:
    path = tmp_path / "dvl.000.log"
    with can.CanutilsLogWriter(str(path), channel="can0") as wr:
        for i in range(5):
            wr.on_message_received(_msg(10.0 + i, 0x211, bytes([i, i]), is_extended_id=False))
    recs = [parse_can_line("dvl", ln.rstrip("\n")) for ln in path.read_text().splitlines(True)]
    assert [(r.can.arbitration_id, r.can.data) for r in recs if r.can] == [
        (0x211, bytes([i, i])) for i in range(5)
    ]


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0, 1e7, allow_nan=False).map(lambda t: round(t, 6)),
    st.integers(0, 0x7FF),
    st.binary(max_size=8),
)
def test_can_line_roundtrip(t: float, ident: int, data: bytes) -> None:
    line = format_can_line(
        t,
        "can0",
        ident,
        is_extended_id=False,
        is_error_frame=False,
        is_remote_frame=False,
        dlc=len(data),
        data=data,
    )
    rec = parse_can_line("x", line.rstrip("\n"))
    assert rec.can is not None
    assert (rec.t_host_s, rec.can.arbitration_id, rec.can.data) == (t, ident, data)


def test_torn_and_bad_lines_are_reported_not_fatal(tmp_path: Path) -> None:
    d = tmp_path / "s"
    with SessionWriter(d, SOURCES) as w:
        w.write_bytes("ins", 1.0, b"abc")
        w.write_bytes("ins", 2.0, b"def")
    f = d / "ins.000.chunks"
    f.write_text(f.read_text() + "3.000000 zz\n" + "4.000000 6768")  # bad hex, then a torn tail
    r = SessionReader(d)
    assert [rec.data for rec in r.iter_source("ins")] == [b"abc", b"def"]
    assert [t.line_no for t in r.torn] == [3, 4]


def test_rotation_by_size(tmp_path: Path) -> None:
    d = tmp_path / "s"
    with SessionWriter(d, SOURCES, max_file_bytes=1000) as w:
        for i in range(200):
            w.write_bytes("ins", i * 0.05, b"x" * 20)
    r = SessionReader(d)
    assert len(r.files("ins")) > 5
    assert len(list(r.iter_source("ins"))) == 200
    assert all(p.stat().st_size <= 1000 for p in r.files("ins"))


def test_bad_manifests_raise_session_error(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match=r"no manifest\.json"):
        SessionReader(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(SessionError, match="unreadable"):
        SessionReader(tmp_path)
    (tmp_path / "manifest.json").write_text(
        json.dumps({"format": "companion-session", "version": 99, "sources": {}})
    )
    with pytest.raises(SessionError, match="version 99"):
        SessionReader(tmp_path)
    (tmp_path / "manifest.json").write_text(
        json.dumps(
            {
                "format": "companion-session",
                "version": 1,
                "sources": {"a": {"kind": "serial", "codec": "x"}},
            }
        )
    )
    with pytest.raises(SessionError, match="kind"):
        SessionReader(tmp_path)


def test_existing_session_is_not_overwritten(tmp_path: Path) -> None:
    SessionWriter(tmp_path / "s", SOURCES).close()
    with pytest.raises(SessionError, match="already exists"):
        SessionWriter(tmp_path / "s", SOURCES)


WRITER = """
import sys, time
from companion.session.format import SessionWriter
from drivers.source import SourceSpec
w = SessionWriter(sys.argv[1], {"ins": SourceSpec("bytes", "vectornav")}, flush_interval_s=0.2)
i = 0
while True:
    w.write_bytes("ins", time.monotonic(), b"%08d" % i)
    i += 1
    if i % 50 == 0:
        print(i, flush=True)
    time.sleep(0.002)
"""


@pytest.mark.slow
def test_kill_9_loses_at_most_the_last_flush_interval(tmp_path: Path) -> None:
    d = tmp_path / "s"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(d)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    written = 0
    while written < 300:
        written = int(proc.stdout.readline())
    t_kill = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    r = SessionReader(d)
    recs = list(r.iter_source("ins"))
    assert len(recs) >= written - 200  # at 2 ms per record, 0.2 s is ~100 records
    assert [rec.data for rec in recs] == [b"%08d" % i for i in range(len(recs))]
    assert t_kill - recs[-1].t_host_s < 1.0
    assert len(r.torn) <= 1


def test_merge_ties_keep_manifest_source_order(tmp_path: Path) -> None:
    d = tmp_path / "s"
    with SessionWriter(d, SOURCES) as w:
        for t in (1.0, 2.0):
            w.write_can("dvl", _msg(t, 0x210, b"\x01", is_extended_id=False))
            w.write_bytes("ins", t, b"x")
    merged = list(SessionReader(d).iter_merged())
    # The manifest lists sources sorted by name: dvl before ins.
    assert [(m.t_host_s, m.source) for m in merged] == [
        (1.0, "dvl"),
        (1.0, "ins"),
        (2.0, "dvl"),
        (2.0, "ins"),
    ]
