"""Garbage floods: one rejection per garbage run (or per 64 KiB of one), bounded memory, and
the good data after it decoded, for the line framer (NMEA-style codecs) and Ping360's binary one.

The issue measured 1 MiB of ``$`` as 1,048,583 rejections, 45 s and 487 MB offline.
"""

from __future__ import annotations

import itertools
import os
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.framing import RUN_MAX_BYTES, Discard, Line, LineFramer
from drivers.codecs.ping360 import Ping360Codec
from drivers.codecs.vectornav import VectorNavCodec
from drivers.frames import InsFrame, Rejection, RejectReason, SonarPing

from support import DATA

GOOD = (
    b"$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,"
    b"-00.000018,+00.001122,-00.000551*69\r\n"
)


def _ping() -> bytes:
    return (DATA / "ping360" / "device_data_example.bin").read_bytes()


def _feed(codec: object, data: bytes, chunk: int = 4096) -> list[object]:
    out: list[object] = []
    for i in range(0, len(data), chunk):
        out += list(codec.feed(data[i : i + chunk], float(i)))  # type: ignore[attr-defined]
    return out


def test_a_mebibyte_of_dollars_is_a_handful_of_rejections() -> None:
    codec = VectorNavCodec("ins")
    flood = b"$" * (1 << 20)
    out = _feed(codec, flood + GOOD)
    rejections = [o for o in out if isinstance(o, Rejection)]
    frames = [o for o in out if isinstance(o, InsFrame)]
    assert len(frames) == 1  # the line after the flood is decoded
    assert len(rejections) == (1 << 20) // RUN_MAX_BYTES  # one per 64 KiB of the run
    assert sum(len(r.raw) for r in rejections) == (1 << 20)  # every byte accounted for
    assert all(r.reason is RejectReason.TRUNCATED for r in rejections)
    assert codec.held_bytes < 300


@pytest.mark.slow
def test_a_mebibyte_of_dollars_takes_well_under_two_seconds() -> None:
    """Wall clock, so the slow lane (one test at a time): the issue measured 45 s."""
    codec = VectorNavCodec("ins")
    t0 = time.perf_counter()
    _feed(codec, b"$" * (1 << 20) + GOOD)
    dt = time.perf_counter() - t0
    assert dt < 2.0, f"{dt:.2f} s for 1 MiB"


def test_framer_memory_stays_bounded_under_endless_floods() -> None:
    for flood in (b"$" * 4096, b"$" + b"A" * 4095, os.urandom(4096), b"\x00\xff" * 2048):
        f = LineFramer((b"$",), max_line_bytes=256)
        peak = 0
        for i in range(400):  # 1.6 MiB, no line ever completes
            f.feed(flood, float(i))
            peak = max(peak, f.held_bytes)
        assert peak <= RUN_MAX_BYTES + 4096 + 256, (flood[:8], peak)


def test_garbage_run_between_lines_is_one_rejection() -> None:
    stream = GOOD + b"\xff\x00noise$$$$$VNYMR,1,2$$" + b"$junk junk" * 20 + GOOD
    out = list(VectorNavCodec("ins").feed(stream, 1.0))
    assert [type(o) for o in out] == [InsFrame, Rejection, InsFrame]
    rej = out[1]
    assert isinstance(rej, Rejection)
    assert rej.raw == stream[len(GOOD) : -len(GOOD)]
    assert "garbage run" in rej.detail


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.sampled_from([b"$", b"$$$", b"junk", b"\n", b"\r\n", b"$VNY", GOOD]), max_size=40),
    st.integers(1, 50),
)
def test_runs_do_not_depend_on_chunking(pieces: list[bytes], split: int) -> None:
    stream = b"".join(pieces)

    def run(chunks: list[bytes]) -> list[tuple[type, bytes, object, int]]:
        f = LineFramer((b"$",), max_line_bytes=256)
        out: list[Line | Discard] = []
        for c in chunks:
            out += f.feed(c, 0.0)
        out += f.flush(0.0)
        return [
            (type(o), o.data, getattr(o, "reason", None), getattr(o, "fragments", 0)) for o in out
        ]

    whole = run([stream])
    chunked = run([stream[i : i + split] for i in range(0, len(stream), split)])
    assert whole == chunked
    discards = [o for o in whole if o[0] is Discard]
    lines = [o for o in whole if o[0] is Line]
    # No two discards in a row unless the first was full: a run is one report.
    for a, b in itertools.pairwise(whole):
        if a[0] is Discard and b[0] is Discard:
            assert len(a[1]) == RUN_MAX_BYTES
    assert len(discards) <= len(lines) + 1 + len(stream) // RUN_MAX_BYTES


def test_ping360_floods_of_noise_and_of_sync_bytes() -> None:
    good = _ping()
    for flood in (b"BR" * (1 << 19), os.urandom(1 << 20), bytes(1 << 20)):
        codec = Ping360Codec("sonar")
        out = _feed(codec, flood + good) + list(codec.flush(9.0))
        pings = [o for o in out if isinstance(o, SonarPing)]
        rejections = [o for o in out if isinstance(o, Rejection)]
        assert len(pings) >= 1 and pings[-1].raw == good
        assert len(rejections) <= (1 << 20) // RUN_MAX_BYTES + 2
        assert b"".join(o.raw for o in out) == flood + good  # every byte accounted, in order
        assert codec.held_bytes == 0


@pytest.mark.slow
def test_ping360_floods_take_well_under_two_seconds() -> None:
    """Wall clock, so the slow lane (one test at a time)."""
    good = _ping()
    for flood in (b"BR" * (1 << 19), os.urandom(1 << 20), bytes(1 << 20)):
        codec = Ping360Codec("sonar")
        t0 = time.perf_counter()
        _feed(codec, flood + good)
        list(codec.flush(9.0))
        dt = time.perf_counter() - t0
        assert dt < 2.0, f"{dt:.2f} s for 1 MiB of {flood[:4]!r}"
