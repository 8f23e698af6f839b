"""The replay reads a session in batches: torn lines still land where the reader met them,
block-wise reading numbers and tears lines as line by line did, and a batch read of a session
transport hands out and counts exactly what one-at-a-time reads do."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.session import format as fmt
from companion.session.format import SessionReader
from companion.session.replay import SessionDecoder, SessionTransport
from drivers.codecs.nmea import build_sentence
from drivers.errors import TransportClosed
from drivers.frames import Rejection, RejectReason
from drivers.transports.base import Transport

_INS = build_sentence(
    "VNYMR,+010.000,+000.100,-000.200,+0.2000,+0.0100,+0.4000,+00.100,-00.050,-09.790,"
    "+0.001000,+0.002000,+0.010000"
)


def _session(d: Path, ins_lines: list[str], usbl_lines: list[str]) -> Path:
    d.mkdir()
    manifest = {
        "format": "companion-session",
        "version": 1,
        "sources": {
            "ins": {"kind": "bytes", "codec": "vectornav"},
            "usbl": {"kind": "bytes", "codec": "usbl"},
        },
    }
    (d / "manifest.json").write_text(json.dumps(manifest))
    (d / "ins.000.chunks").write_text("".join(ins_lines))
    (d / "usbl.000.chunks").write_text("".join(usbl_lines))
    return d


def _chunk(t: float, data: bytes) -> str:
    return f"{t:.6f} {data.hex()}\n"


@pytest.fixture()
def torn_session(tmp_path: Path) -> Path:
    ins = [_chunk(1.0 + 0.05 * i, _INS) for i in range(40)]
    ins[5] = "garbage\n"
    ins[6] = "1.3 abc\n"  # odd hex digits
    ins[30] = "\n"  # an empty line: skipped, not torn
    usbl = [_chunk(1.02 + 0.5 * i, b"$PSONLLD,x*00\r\n") for i in range(4)]
    usbl[2] = "2.0 zz\n"
    usbl.append("9.9 24")  # torn last line (no end)
    return _session(tmp_path / "s", ins, usbl)


def _one_at_a_time(path: Path) -> list[tuple[str, float, str]]:
    """What the replay gives, read through ``Transport.read`` one record per poll."""
    dec = SessionDecoder(path)
    dec.acquisition._batch = 1
    return [(type(i).__name__, i.t_host_s, getattr(i, "detail", "")) for i in dec]


def test_torn_lines_are_reported_where_they_were_met_whatever_the_batch(
    torn_session: Path,
) -> None:
    items = list(SessionDecoder(torn_session))
    torn = [i for i in items if isinstance(i, Rejection) and i.reason is RejectReason.TORN_LINE]
    assert [t.detail for t in torn] == [
        "ins.000.chunks:6: unreadable line",
        "ins.000.chunks:7: unreadable line",
        "usbl.000.chunks:3: unreadable line",
        "usbl.000.chunks:5: unreadable line",
    ]
    got = [(type(i).__name__, i.t_host_s, getattr(i, "detail", "")) for i in items]
    assert got == _one_at_a_time(torn_session)
    # The torn INS lines come before the first record read after them (ins line 8, t=1.35).
    k = next(
        n for n, i in enumerate(items) if getattr(i, "detail", "").endswith(":6: unreadable line")
    )
    assert items[k].t_host_s == pytest.approx(1.35)


def test_block_reads_tear_and_number_lines_as_line_reads(
    torn_session: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    want = list(SessionReader(torn_session).iter_merged())
    want_torn = SessionReader(torn_session)
    list(want_torn.iter_merged())
    monkeypatch.setattr(fmt, "_READ_BLOCK_CHARS", 7)  # lines cut across many blocks
    r = SessionReader(torn_session)
    assert list(r.iter_merged()) == want
    assert r.torn == want_torn.torn and r.torn_before == want_torn.torn_before
    assert [t.line_no for t in r.torn] == [6, 7, 3, 5]


def test_an_over_long_line_across_blocks_is_one_torn_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(fmt, "MAX_LINE_CHARS", 64)
    monkeypatch.setattr(fmt, "_READ_BLOCK_CHARS", 16)
    long = "1.0 " + "ab" * 100 + "\n"
    d = _session(tmp_path / "s", [_chunk(0.5, b"ok"), long, _chunk(1.5, b"ok")], [])
    r = SessionReader(d)
    recs = list(r.iter_source("ins"))
    assert [x.t_host_s for x in recs] == [0.5, 1.5]
    assert [(t.line_no, t.text) for t in r.torn] == [
        (2, long[:64])
    ]  # at most the line limit, as readline(limit) cut it


def test_a_session_transport_batch_counts_like_single_reads(torn_session: Path) -> None:
    batched = SessionTransport(SessionReader(torn_session))
    single = SessionTransport(SessionReader(torn_session))
    got = batched.read_batch(0.0, 7) + batched.read_batch(0.0, 1000)
    with pytest.raises(TransportClosed):
        batched.read_batch(0.0, 10)
    want = Transport.read_batch(single, 0.0, 1000)  # the base loop over read()
    with pytest.raises(TransportClosed):
        single.read_batch(0.0, 10)
    assert got == want and len(got) == 37 + 3
    assert (batched.stats.records, batched.stats.bytes) == (
        single.stats.records,
        single.stats.bytes,
    )
