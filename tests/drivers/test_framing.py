"""LineFramer resynchronisation and the shared checksums."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.framing import Discard, Line, LineFramer, crc16_xmodem, nmea_xor
from drivers.frames import RejectReason

GOOD = b"$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,-00.000018,+00.001122,-00.000551*69"


def _run(chunks: list[bytes]) -> list[Line | Discard]:
    f = LineFramer((b"$",), max_line_bytes=256)
    out: list[Line | Discard] = []
    for i, c in enumerate(chunks):
        out += list(f.feed(c, float(i)))
    out += list(f.flush(99.0))
    return out


def test_checksums_match_checked_examples() -> None:
    assert nmea_xor(GOOD[1 : GOOD.index(b"*")]) == 0x69
    assert crc16_xmodem(b"123456789") == 0x31C3  # the CRC-16/XMODEM check value


def test_garbage_cut_line_and_oversize_are_discarded_and_stream_goes_on() -> None:
    out = _run(
        [b"\x00\xffnoise" + GOOD[:40], GOOD + b"\r\n", b"$" + b"A" * 300 + b"\n", GOOD + b"\n"]
    )
    kinds = [
        (type(o).__name__, getattr(o, "reason", None), getattr(o, "fragments", None)) for o in out
    ]
    assert kinds == [
        ("Discard", RejectReason.GARBAGE, 2),  # noise + the cut line: one garbage run
        ("Line", None, None),
        ("Discard", RejectReason.OVERSIZE, 1),
        ("Line", None, None),
    ]
    assert out[0].data == b"\x00\xffnoise" + GOOD[:40]
    lines = [o for o in out if isinstance(o, Line)]
    assert all(ln.data == GOOD for ln in lines)
    assert lines[0].t_host_s == 1.0  # the time of the chunk that completed the line


def test_unfinished_line_at_end_is_truncated() -> None:
    out = _run([GOOD[:30]])
    assert len(out) == 1 and isinstance(out[0], Discard) and out[0].reason is RejectReason.TRUNCATED


def test_multibyte_start_marker_split_across_chunks() -> None:
    f = LineFramer((b"wrz",))
    out = list(f.feed(b"xxw", 0.0)) + list(f.feed(b"rz,1,2*00\n", 1.0))
    lines = [o for o in out if isinstance(o, Line)]
    assert [ln.data for ln in lines] == [b"wrz,1,2*00"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=64), max_size=20), st.integers(1, 7))
def test_chunking_does_not_change_lines(noise: list[bytes], split: int) -> None:
    stream = b"".join(
        n.replace(b"$", b"").replace(b"\n", b"") + b"\n" + GOOD + b"\r\n" for n in noise
    )
    whole = [o for o in _run([stream]) if isinstance(o, Line)]
    pieces = [stream[i : i + split] for i in range(0, len(stream), split)]
    chunked = [o for o in _run(pieces) if isinstance(o, Line)]
    assert [ln.data for ln in whole] == [ln.data for ln in chunked] == [GOOD] * len(noise)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=10))
def test_fuzz_every_byte_accounted_for(chunks: list[bytes]) -> None:
    out = _run(chunks)
    total = sum(len(c) for c in chunks)
    accounted = sum(len(o.data) for o in out)
    # Lines lose their terminator (LF, optional CR); only idle noise may go unreported.
    assert accounted <= total
    for o in out:
        if isinstance(o, Line):
            assert o.data.startswith(b"$")


def test_garbage_count_does_not_depend_on_chunking() -> None:
    stream = b"\x01\x02noise noise" + GOOD + b"\r\n" + b"#" * 40 + GOOD + b"\n"
    whole = _run([stream])
    bytewise = _run([stream[i : i + 1] for i in range(len(stream))])
    assert [(type(o), o.data) for o in whole] == [(type(o), o.data) for o in bytewise]
    assert sum(isinstance(o, Discard) for o in whole) == 2


def test_oversize_line_is_one_discard_even_when_split() -> None:
    long_line = b"$" + b"B" * 400 + b"\r\n"
    out = _run([long_line[i : i + 50] for i in range(0, len(long_line), 50)] + [GOOD + b"\n"])
    assert [getattr(o, "reason", None) for o in out] == [RejectReason.OVERSIZE, None]
    assert out[0].data == long_line
