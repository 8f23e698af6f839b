"""UTC time-of-day stamps moved to the playback time: the pure sentence rewrite, the line
reassembly, and ``companion play`` end to end over UDP on 127.0.0.1."""

from __future__ import annotations

import datetime as _dt
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.session.format import SessionWriter
from companion.session.play import play_session
from companion.session.restamp import LineRestamper, time_of_day_mapper
from drivers.codecs.gga import GgaCodec, encode_gga, parse_gga
from drivers.codecs.nmea import restamp_time_of_day, split_sentence
from drivers.codecs.usbl import UsblCodec, encode_psonlld, parse_psonlld
from drivers.frames import ReferenceFix, UsblFix
from drivers.source import SourceSpec

from support import DATA

SIX_HOURS = 6 * 3600.0


def _usbl(t: float) -> bytes:
    fix = UsblFix("usbl", 0.0, 30.5, 114.35, 12.0, 0.5, "1", t_sensor_s=t)
    return encode_psonlld(fix)


def _gga(t: float) -> bytes:
    fix = ReferenceFix("rtk", 0.0, 30.5, 114.35, 21.3, 4, 12, 0.8, t_sensor_s=t)
    return encode_gga(fix)


@pytest.mark.parametrize("sentence", [_usbl, _gga])
def test_the_time_moves_and_the_sentence_stays_valid(sentence: object) -> None:
    line = sentence(36005.12)  # type: ignore[operator]
    out = restamp_time_of_day(line, lambda t: t + SIX_HOURS + 0.5)
    assert len(out) == len(line) and out.endswith(b"\r\n") and out != line
    address, fields = split_sentence(out.rstrip(b"\r\n"))  # the checksum is right
    _, old = split_sentence(line.rstrip(b"\r\n"))
    assert fields[1:] == old[1:]  # only the time field changed
    parse = parse_psonlld if address == "PSONLLD" else parse_gga
    fix = parse(out.rstrip(b"\r\n"), "x", 0.0)
    assert fix.t_sensor_s == pytest.approx(36005.12 + SIX_HOURS + 0.5)


def test_recorded_kongsberg_line_and_lower_case_checksums() -> None:
    line = next(
        ln for ln in (DATA / "usbl" / "psimssb_good.txt").read_bytes().splitlines() if ln.strip()
    )
    out = restamp_time_of_day(line, lambda t: t + 1.0)
    assert split_sentence(out)[0] == "PSIMSSB" and out != line
    # A sender writing lower-case hex keeps it.
    lines = (_gga(100.0 + k).rstrip(b"\r\n") for k in range(100))
    gga = next(ln for ln in lines if any(c in b"ABCDEF" for c in ln[-2:]))
    lower = gga[:-2] + gga[-2:].lower()
    outs = [restamp_time_of_day(lower, lambda t, k=k: t + k) for k in range(1, 100)]
    with_letters = [o for o in outs if any(c in b"abcdefABCDEF" for c in o[-2:])]
    assert with_letters and all(o[-2:] == o[-2:].lower() for o in with_letters)
    for o in with_letters:
        split_sentence(o)  # valid


@pytest.mark.parametrize(
    "line",
    [
        b"$VNYMR,+010.000,-002.000,+001.000,+0.1,+0.2,+0.3,+00.1,+00.2,-09.8,+0.01,+0.02,+0.03*6B",
        b"$GPGGA,,3030.0000,N,11421.0000,E,0,00,,,M,,M,,*4D",  # no time
        _usbl(100.0)[:-4] + b"00\r\n",  # wrong checksum: a corrupt capture stays corrupt
        b"garbage without a dollar",
        b"$PSONLLD,notatime,1,A,30.5,114.35,12.0,0.35,0.35,0.0,,,,,*00",
    ],
)
def test_lines_it_does_not_know_are_left_alone(line: bytes) -> None:
    assert restamp_time_of_day(line, lambda t: t + 100.0) == line


def test_midnight_wraps_and_keeps_the_decimals() -> None:
    out = restamp_time_of_day(_usbl(86399.5), lambda t: t + 1.0)
    assert parse_psonlld(out.rstrip(), "u", 0.0).t_sensor_s == pytest.approx(0.5)
    assert b",000000.50," in out


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=0.0, max_value=86399.99), st.floats(min_value=-2e5, max_value=2e5))
def test_round_trip_property(t: float, shift: float) -> None:
    line = _gga(t)
    fix = parse_gga(restamp_time_of_day(line, lambda s: s + shift).rstrip(), "r", 0.0)
    old = parse_gga(line.rstrip(), "r", 0.0).t_sensor_s
    assert fix.t_sensor_s is not None and old is not None
    want = (old + shift) % 86400.0
    diff = abs(fix.t_sensor_s - want)
    assert min(diff, 86400.0 - diff) <= 0.0005 + 1e-6  # three decimals in GGA


def test_a_line_split_across_reads_is_held_until_it_is_whole() -> None:
    a, b = _usbl(100.0), _usbl(101.0)
    r = LineRestamper()
    stream = a + b
    shift = lambda t: t + 10.0  # noqa: E731
    out1 = r.feed(stream[:20], shift)
    assert out1 == b""  # nothing whole yet
    out2 = r.feed(stream[20 : len(a) + 7], shift)
    out3 = r.feed(stream[len(a) + 7 :], shift)
    assert out2 == restamp_time_of_day(a, shift) and out3 == restamp_time_of_day(b, shift)
    assert r.flush() == b""
    assert r.feed(b"$PSONLLD,0000", shift) == b"" and r.flush() == b"$PSONLLD,0000"
    # Datagrams are whole records.
    d = LineRestamper(datagrams=True)
    assert d.feed(a.rstrip(b"\r\n"), shift) == restamp_time_of_day(a.rstrip(b"\r\n"), shift)


def test_the_day_of_a_time_of_day_is_the_one_nearest_the_record() -> None:
    day = 20_000 * 86400.0
    to_play = lambda u: u + 1000.0  # noqa: E731
    assert time_of_day_mapper(day + 10.0, to_play)(5.0) == day + 5.0 + 1000.0
    # Recorded just after midnight, stamped just before it: the previous day.
    assert time_of_day_mapper(day + 2.0, to_play)(86399.0) == day - 1.0 + 1000.0
    assert time_of_day_mapper(day - 2.0, to_play)(1.0) == day + 1.0 + 1000.0


# --------------------------------------------------------------------- play end to end

RECORDED_UTC = "2026-06-01T04:00:00Z"  # the session was recorded hours (days) ago
ANCHOR = 1000.0


@pytest.fixture
def utc_session(tmp_path: Path) -> Path:
    """USBL (UTC-referenced) at 2 Hz with 0.2 s of acoustic/processing age, 3 s long."""
    path = tmp_path / "utc"
    sources = {"usbl": SourceSpec("bytes", "usbl", clock={"reference": "utc"})}
    unix0 = _dt.datetime.fromisoformat(RECORDED_UTC.replace("Z", "+00:00")).timestamp()
    with SessionWriter(path, sources, created_utc=RECORDED_UTC, monotonic_anchor_s=ANCHOR) as w:
        for k in range(7):
            t_host = ANCHOR + 0.5 * k
            tod = (unix0 + (t_host - ANCHOR) - 0.2) % 86400.0
            line = _usbl(tod)
            w.write_bytes("usbl", t_host, line[:15])  # split reads, as from a UART
            w.write_bytes("usbl", t_host + 0.004, line[15:])
    return path


@pytest.fixture
def udp_rx() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    yield sock
    sock.close()


def _received(sock: socket.socket, n: int) -> list[tuple[float, UsblFix]]:
    codec = UsblCodec("usbl")
    out: list[tuple[float, UsblFix]] = []
    while len(out) < n:
        data = sock.recv(65535)
        now = time.time()
        out += [(now, f) for f in codec.feed(data, 0.0) if isinstance(f, UsblFix)]
    return out


@pytest.mark.slow
def test_play_moves_utc_stamps_to_now(utc_session: Path, udp_rx: socket.socket) -> None:
    port = udp_rx.getsockname()[1]
    box: dict[str, object] = {}
    th = threading.Thread(
        target=lambda: box.update(
            stats=play_session(utc_session, {"usbl": f"udp:127.0.0.1:{port}"}, speed=2.0)
        ),
        daemon=True,
    )
    th.start()
    got = _received(udp_rx, 7)  # as they arrive
    th.join(10.0)
    stats = box["stats"]
    assert stats.sent["usbl"] == 7  # type: ignore[attr-defined]  # whole lines, split reads joined
    for arrived, fix in got:
        assert fix.t_sensor_s is not None
        now_tod = arrived % 86400.0
        age = (now_tod - fix.t_sensor_s) % 86400.0
        # Recorded 0.2 s old; at double speed 0.1 s, plus the write's own few ms.
        assert 0.05 < age < 0.3, age


@pytest.mark.slow
def test_play_keeps_utc_stamps_when_asked(utc_session: Path, udp_rx: socket.socket) -> None:
    port = udp_rx.getsockname()[1]
    play_session(utc_session, {"usbl": f"udp:127.0.0.1:{port}"}, speed=4.0, utc="recorded")
    chunks = [udp_rx.recv(65535) for _ in range(14)]  # the recorded reads, as they were
    codec = UsblCodec("usbl")
    fixes = [f for c in chunks for f in codec.feed(c, 0.0) if isinstance(f, UsblFix)]
    unix0 = _dt.datetime.fromisoformat(RECORDED_UTC.replace("Z", "+00:00")).timestamp()
    assert [f.t_sensor_s for f in fixes] == pytest.approx(
        [(unix0 + 0.5 * k - 0.2) % 86400.0 for k in range(7)], abs=0.006
    )


def test_gga_codec_reads_what_was_rewritten() -> None:
    out = restamp_time_of_day(_gga(1.0), lambda t: t + 7200.0)
    frames = list(GgaCodec("rtk").feed(out, 5.0))
    assert isinstance(frames[0], ReferenceFix) and frames[0].t_sensor_s == pytest.approx(7201.0)
