"""Tests for the NMEA GGA reference codec (drivers.codecs.gga)."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.base import ByteCodec
from drivers.codecs.gga import FixQuality, GgaCodec, encode_gga, parse_gga
from drivers.codecs.nmea import build_sentence
from drivers.errors import (
    ChecksumError,
    ConfigError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Frame, ReferenceFix, Rejection, RejectReason

from support import DATA as TESTS_DATA

DATA = TESTS_DATA / "gga"
VECTORS = TESTS_DATA / "testvectors"
EXAMPLE = b"$GPGGA,123519.00,3042.3461,N,11421.1523,E,4,12,0.6,21.3,M,-12.5,M,1.0,0000*52"
FIELDS = EXAMPLE[1 : EXAMPLE.index(b"*")].decode().split(",")
Item = Frame | Rejection


def _with(**changes: str) -> bytes:
    """The example with some fields replaced (index names ``f0``.. after the address)."""
    f = list(FIELDS)
    for key, value in changes.items():
        f[int(key[1:]) + 1] = value
    return build_sentence(",".join(f)).rstrip(b"\r\n")


def _feed_all(codec: GgaCodec, chunks: list[bytes]) -> list[Item]:
    out: list[Item] = []
    for i, chunk in enumerate(chunks):
        out.extend(codec.feed(chunk, float(i)))
    out.extend(codec.flush(float(len(chunks))))
    return out


def _kinds(items: list[Item]) -> list[str]:
    return [i.reason.value if isinstance(i, Rejection) else "fix" for i in items]


# --- the checked example -------------------------------------------------------------------


def test_example_matches_shared_vector() -> None:
    assert (VECTORS / "gga.txt").read_bytes().strip() == EXAMPLE


def test_example_decodes() -> None:
    fix = parse_gga(EXAMPLE, "rtk", 7.25)
    assert fix.source == "rtk"
    assert (fix.t_host_s, fix.t_valid_s) == (7.25, 7.25)
    assert fix.t_sensor_s == pytest.approx(12 * 3600 + 35 * 60 + 19.0, abs=1e-9)
    assert fix.latitude_deg == pytest.approx(30 + 42.3461 / 60, abs=1e-12)
    assert fix.longitude_deg == pytest.approx(114 + 21.1523 / 60, abs=1e-12)
    assert fix.fix_quality == FixQuality.RTK_FIXED == 4
    assert (fix.satellites, fix.hdop, fix.altitude_m) == (12, 0.6, 21.3)
    assert (fix.north_m, fix.east_m) == (None, None)
    assert fix.raw == EXAMPLE


@pytest.mark.parametrize("talker", ["GP", "GN", "GA", "GL", "GB"])
def test_any_talker(talker: str) -> None:
    line = build_sentence(talker + EXAMPLE[3 : EXAMPLE.index(b"*")].decode()).rstrip()
    assert parse_gga(line, "s", 0.0).latitude_deg == pytest.approx(30.705768333, abs=1e-9)


def test_southern_western_hemispheres() -> None:
    fix = parse_gga(_with(f2="S", f4="W"), "s", 0.0)
    assert fix.latitude_deg == pytest.approx(-(30 + 42.3461 / 60), abs=1e-12)
    assert fix.longitude_deg == pytest.approx(-(114 + 21.1523 / 60), abs=1e-12)


def test_rtk_float_and_optional_fields() -> None:
    fix = parse_gga(_with(f0="", f5="5", f6="", f7="", f8="", f9=""), "s", 0.0)
    assert fix.fix_quality == FixQuality.RTK_FLOAT
    assert (fix.t_sensor_s, fix.satellites, fix.hdop, fix.altitude_m) == (None, None, None, None)


def test_no_fix_is_rejected() -> None:
    with pytest.raises(InvalidMeasurementError) as info:
        parse_gga(build_sentence("GPGGA,123521.00,,,,,0,00,99.99,,,,,,").rstrip(), "s", 0.0)
    assert info.value.reason == "no_fix"


def test_checksum_enforced() -> None:
    with pytest.raises(ChecksumError):
        parse_gga(EXAMPLE[:-2] + b"53", "s", 0.0)
    with pytest.raises(ChecksumError):
        parse_gga(EXAMPLE.replace(b"21.3", b"21.4"), "s", 0.0)
    with pytest.raises(TruncatedError):  # no checksum at all
        parse_gga(EXAMPLE[: EXAMPLE.index(b"*")], "s", 0.0)


def test_field_count() -> None:
    with pytest.raises(TruncatedError):
        parse_gga(build_sentence(",".join(FIELDS[:12])).rstrip(), "s", 0.0)
    with pytest.raises(ParseError) as info:
        parse_gga(build_sentence(",".join([*FIELDS, "x"])).rstrip(), "s", 0.0)
    assert info.value.reason == "malformed"


@pytest.mark.parametrize("address", ["GPRMC", "GNGSA", "PUBX", "GPGGAX"])
def test_other_sentences_unsupported(address: str) -> None:
    with pytest.raises(UnsupportedError):
        parse_gga(build_sentence(address + ",1,2").rstrip(), "s", 0.0)


def test_altitude_not_in_metres_unsupported() -> None:
    with pytest.raises(UnsupportedError):
        parse_gga(_with(f9="F"), "s", 0.0)


@pytest.mark.parametrize(
    "change",
    [
        {"f0": "253519.00"},  # hour 25
        {"f0": "12:35:19"},
        {"f1": "3062.3461"},  # minutes >= 60
        {"f1": "9100.0000"},  # > 90 deg
        {"f1": "30.4"},  # no minutes
        {"f1": ""},  # empty position with a fix
        {"f2": "E"},  # wrong hemisphere letter
        {"f3": "18100.0000"},
        {"f4": ""},
        {"f5": "9"},
        {"f5": ""},
        {"f5": "4a"},
        {"f6": "-1"},
        {"f7": "-0.6"},
        {"f7": "0.6e1"},
        {"f8": "21,3"},
    ],
)
def test_malformed_fields(change: dict[str, str]) -> None:
    with pytest.raises(ParseError) as info:
        parse_gga(_with(**change), "s", 0.0)
    assert info.value.reason == "malformed"
    assert info.value.raw


def test_non_finite_altitude() -> None:
    with pytest.raises(InvalidMeasurementError) as info:
        parse_gga(_with(f8="nan"), "s", 0.0)
    assert info.value.reason == "not_finite"


# --- encode ---------------------------------------------------------------------------------


def test_encode_example() -> None:
    wire = encode_gga(parse_gga(EXAMPLE, "s", 0.0))
    assert wire == b"$GPGGA,123519.000,3042.3461000,N,11421.1523000,E,4,12,0.60,21.300,M,,,,*05\r\n"
    assert encode_gga(parse_gga(EXAMPLE, "s", 0.0), talker="GN").startswith(b"$GNGGA,")


def test_encode_minute_carry_and_hemisphere_of_zero() -> None:
    # 59.99999999 minutes rounds up into the next degree, not to "60.0000000".
    fix = ReferenceFix("s", 0.0, 10 + 59.99999999 / 60, -0.0, None, 4, None, None)
    wire = encode_gga(fix)
    assert b",1100.0000000,N,00000.0000000,E," in wire
    tiny_south = ReferenceFix("s", 0.0, -1e-12, 0.0, None, 4, None, None)
    assert b",0000.0000000,N," in encode_gga(tiny_south)


@pytest.mark.parametrize(
    "fix",
    [
        ReferenceFix("s", 0.0, 91.0, 0.0, None, 4, None, None),
        ReferenceFix("s", 0.0, 0.0, math.nan, None, 4, None, None),
        ReferenceFix("s", 0.0, 0.0, 0.0, None, 9, None, None),
        ReferenceFix("s", 0.0, 0.0, 0.0, None, 4, -1, None),
        ReferenceFix("s", 0.0, 0.0, 0.0, None, 4, None, -0.5),
        ReferenceFix("s", 0.0, 0.0, 0.0, math.inf, 4, None, None),
        ReferenceFix("s", 0.0, 0.0, 0.0, None, 4, None, None, t_sensor_s=90000.0),
    ],
)
def test_encode_rejects_unwritable_fixes(fix: ReferenceFix) -> None:
    with pytest.raises(ValueError):
        encode_gga(fix)


def test_encode_rejects_bad_talker() -> None:
    fix = parse_gga(EXAMPLE, "s", 0.0)
    for talker in ("G", "gp", "GPS", "G1"):
        with pytest.raises(ValueError):
            encode_gga(fix, talker)


FIXES = st.builds(
    ReferenceFix,
    source=st.just("rtk"),
    t_host_s=st.floats(0.0, 1e6),
    latitude_deg=st.floats(-90.0, 90.0),
    longitude_deg=st.floats(-180.0, 180.0),
    altitude_m=st.none() | st.floats(-1000.0, 10000.0),
    fix_quality=st.integers(1, 8),
    satellites=st.none() | st.integers(0, 99),
    hdop=st.none() | st.floats(0.0, 99.99),
    t_sensor_s=st.none() | st.floats(0.0, 86400.999),
)
HALF_MINUTE_DEG = 0.5e-7 / 60


def _close(a: float | None, b: float | None, half: float) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a - b) <= half * (1 + 1e-9) + 1e-9 * half


@settings(max_examples=300, deadline=None)
@given(fix=FIXES, talker=st.sampled_from(["GP", "GN", "GA"]))
def test_round_trip_within_resolution(fix: ReferenceFix, talker: str) -> None:
    wire = encode_gga(fix, talker)
    assert wire.endswith(b"\r\n") and len(wire) <= 82
    back = parse_gga(wire[:-2], fix.source, fix.t_host_s)
    assert (back.source, back.t_host_s) == (fix.source, fix.t_host_s)
    assert (back.fix_quality, back.satellites) == (fix.fix_quality, fix.satellites)
    assert abs(back.latitude_deg - fix.latitude_deg) <= HALF_MINUTE_DEG + 1e-13
    assert abs(back.longitude_deg - fix.longitude_deg) <= HALF_MINUTE_DEG + 1e-13
    assert _close(back.altitude_m, fix.altitude_m, 0.5e-3)
    assert _close(back.hdop, fix.hdop, 0.5e-2)
    assert _close(back.t_sensor_s, fix.t_sensor_s, 0.5e-3)
    # The encoder's output is a fixed point: decode then encode gives the same bytes.
    assert encode_gga(back, talker) == wire


def test_one_millimetre_is_resolved() -> None:
    # 1 mm north is about 9e-9 degrees of latitude; the 7-decimal minutes must show it.
    base = ReferenceFix("s", 0.0, 30.705768, 114.352538, None, 4, None, None)
    moved = ReferenceFix("s", 0.0, 30.705768 + 1e-3 / 111_000.0, 114.352538, None, 4, None, None)
    a, b = parse_gga(encode_gga(base)[:-2], "s", 0.0), parse_gga(encode_gga(moved)[:-2], "s", 0.0)
    assert (b.latitude_deg - a.latitude_deg) * 111_000.0 == pytest.approx(1e-3, abs=0.2e-3)


# --- captures -------------------------------------------------------------------------------

CAPTURES = {
    "good_rtk.txt": ["fix"] * 11,
    "bad_checksum.txt": ["fix", "checksum", "fix"],
    "truncated.txt": ["fix", "truncated", "fix", "truncated", "fix"],
    "garbage_prefix.bin": ["garbage", "fix"],
    "baud_noise.bin": ["garbage", "fix", "garbage", "fix"],
    "cut_by_next_dollar.txt": ["truncated", "fix"],
    "oversize_line.txt": ["fix", "oversize", "fix"],
    "no_fix_and_other_sentences.txt": ["no_fix", "fix", "unsupported", "unsupported", "fix"],
}


@pytest.mark.parametrize(("name", "expected"), sorted(CAPTURES.items()))
def test_capture_decodes_as_expected(name: str, expected: list[str]) -> None:
    out = _feed_all(GgaCodec("rtk"), [(DATA / name).read_bytes()])
    assert _kinds(out) == expected
    for item in out:
        assert item.source == "rtk"
        if isinstance(item, Rejection):
            assert item.raw and item.detail


def test_every_capture_file_is_covered() -> None:
    assert {p.name for p in DATA.iterdir() if p.suffix != ".md"} == set(CAPTURES)


def test_good_capture_values() -> None:
    fixes = _feed_all(GgaCodec("rtk"), [(DATA / "good_rtk.txt").read_bytes()])
    assert all(isinstance(f, ReferenceFix) for f in fixes)
    times = [f.t_sensor_s for f in fixes if isinstance(f, ReferenceFix)]
    assert times[1:] == pytest.approx([45319.0 + 0.2 * i for i in range(10)], abs=1e-9)
    qualities = [f.fix_quality for f in fixes if isinstance(f, ReferenceFix)]
    assert qualities == [4] * 7 + [5] * 4


@pytest.mark.parametrize("name", sorted(CAPTURES))
def test_byte_by_byte_equals_whole(name: str) -> None:
    data = (DATA / name).read_bytes()
    whole = _feed_all(GgaCodec("s"), [data])
    single = _feed_all(GgaCodec("s"), [bytes([b]) for b in data])
    assert [f.raw for f in single if isinstance(f, ReferenceFix)] == [
        f.raw for f in whole if isinstance(f, ReferenceFix)
    ]
    if name != "oversize_line.txt":  # garbage is reported once per chunk; see test_vectornav
        assert [k for k in _kinds(single) if k != "garbage"] == [
            k for k in _kinds(whole) if k != "garbage"
        ]


def test_item_gets_time_of_completing_chunk() -> None:
    codec = GgaCodec("s")
    assert list(codec.feed(EXAMPLE[:30], 1.0)) == []
    out = list(codec.feed(EXAMPLE[30:] + b"\r\n", 2.0))
    assert len(out) == 1 and out[0].t_host_s == 2.0


def test_feed_is_eager() -> None:
    codec = GgaCodec("s")
    codec.feed(EXAMPLE[:30], 1.0)  # iterator never read: the bytes are still taken
    out = list(codec.feed(EXAMPLE[30:] + b"\r\n", 2.0))
    assert _kinds(out) == ["fix"] and out[0].raw == EXAMPLE


def test_codec_options() -> None:
    assert isinstance(GgaCodec("s"), ByteCodec)
    assert GgaCodec.from_options("rtk", {"max_line_bytes": 100}).source == "rtk"
    with pytest.raises(ConfigError, match="talker"):
        GgaCodec.from_options("rtk", {"talker": "GP"})
    for bad in (81, "256", True):
        with pytest.raises(ConfigError):
            GgaCodec.from_options("rtk", {"max_line_bytes": bad})
    out = list(GgaCodec("s", max_line_bytes=82).feed(EXAMPLE + b"\r\n", 0.0))
    assert _kinds(out) == ["fix"]


# --- fuzz -----------------------------------------------------------------------------------


def _visible(data: bytes) -> bytes:
    return data.replace(b"\r", b"").replace(b"\n", b"").replace(b"\x00", b"")


def _check_stream(data: bytes, cuts: list[int]) -> list[Item]:
    points = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    out = _feed_all(GgaCodec("s"), [data[a:b] for a, b in itertools.pairwise(points)])
    for item in out:
        assert isinstance(item, ReferenceFix | Rejection)
        if isinstance(item, Rejection):
            assert isinstance(item.reason, RejectReason)
    assert _visible(b"".join(i.raw for i in out)) == _visible(data)
    return out


@settings(max_examples=250, deadline=None)
@given(data=st.binary(max_size=500), cuts=st.lists(st.integers(0, 500), max_size=10))
def test_fuzz_random_bytes(data: bytes, cuts: list[int]) -> None:
    _check_stream(data, cuts)


GOOD_STREAM = (DATA / "good_rtk.txt").read_bytes()


@settings(max_examples=250, deadline=None)
@given(
    edits=st.lists(
        st.tuples(st.integers(0, len(GOOD_STREAM)), st.binary(max_size=4), st.integers(0, 12)),
        min_size=1,
        max_size=8,
    ),
    cuts=st.lists(st.integers(0, 1000), max_size=16),
)
def test_fuzz_mutated_capture(edits: list[tuple[int, bytes, int]], cuts: list[int]) -> None:
    buf = bytearray(GOOD_STREAM)
    for pos, insert, n_delete in edits:
        buf[pos : pos + n_delete] = insert  # replace, insert or delete a span
    data = bytes(buf)
    out = _check_stream(data, cuts)
    intact = {
        ln for ln in GOOD_STREAM.split(b"\r\n") if ln and b"\r\n" + ln + b"\r\n" in b"\r\n" + data
    }
    assert intact <= {i.raw for i in out if isinstance(i, ReferenceFix)}
