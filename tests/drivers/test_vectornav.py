"""Tests for the VectorNav $VNYMR codec (drivers.codecs.vectornav)."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.base import ByteCodec
from drivers.codecs.framing import crc16_xmodem, nmea_xor
from drivers.codecs.vectornav import ChecksumKind, VectorNavCodec, encode_vnymr, parse_vnymr
from drivers.errors import (
    ChecksumError,
    ConfigError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Frame, InsFrame, Rejection, RejectReason

from support import DATA as TESTS_DATA

DATA = TESTS_DATA / "vectornav"
VECTORS = TESTS_DATA / "testvectors"
EXAMPLE = (
    b"$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,"
    b"-00.000018,+00.001122,-00.000551*69"
)
BODY = EXAMPLE[1 : EXAMPLE.index(b"*")]
Item = Frame | Rejection


def _sentence(body: bytes, kind: ChecksumKind = "xor") -> bytes:
    if kind == "xor":
        return b"$" + body + b"*%02X" % nmea_xor(body)
    if kind == "crc16":
        return b"$" + body + b"*%04X" % crc16_xmodem(body)
    return b"$" + body + b"*XX"


def _kind_of(line: bytes) -> ChecksumKind:
    cs = line[line.index(b"*") + 1 :]
    if cs == b"XX":
        return "none"
    return "xor" if len(cs) == 2 else "crc16"


def _feed_all(codec: VectorNavCodec, chunks: list[bytes], t0: float = 0.0) -> list[Item]:
    out: list[Item] = []
    for i, chunk in enumerate(chunks):
        out.extend(codec.feed(chunk, t0 + i))
    out.extend(codec.flush(t0 + len(chunks)))
    return out


def _kinds(items: list[Item]) -> list[str]:
    return [i.reason.value if isinstance(i, Rejection) else "frame" for i in items]


def _good_lines(name: str) -> list[bytes]:
    return [ln for ln in (DATA / name).read_bytes().split(b"\r\n") if ln]


# --- the checked example -------------------------------------------------------------------


def test_example_matches_shared_vector() -> None:
    assert (VECTORS / "vnymr.txt").read_bytes().strip() == EXAMPLE


def test_example_decodes_to_si_values() -> None:
    f = parse_vnymr(EXAMPLE, "ins0", 12.5)
    assert f.source == "ins0"
    assert f.t_host_s == 12.5
    assert f.t_valid_s == 12.5
    assert f.t_sensor_s is None
    assert f.raw == EXAMPLE
    assert f.heading_rad == pytest.approx(math.radians(100.949), abs=1e-12)
    assert f.pitch_rad == pytest.approx(math.radians(-7.330), abs=1e-12)
    assert f.roll_rad == pytest.approx(math.radians(0.715), abs=1e-12)
    assert f.magnetic_body_gauss == (-0.0049, -0.2449, 0.5397)
    assert f.specific_force_body_mps2 == (-1.258, -0.100, -9.701)
    assert f.angular_rate_body_radps == (-0.000018, 0.001122, -0.000551)


def test_example_re_encodes_byte_for_byte() -> None:
    assert encode_vnymr(parse_vnymr(EXAMPLE, "ins0", 0.0)) == EXAMPLE + b"\r\n"


@pytest.mark.parametrize("kind", ["xor", "crc16", "none"])
def test_three_checksum_kinds(kind: ChecksumKind) -> None:
    line = _sentence(BODY, kind)
    f = parse_vnymr(line, "ins0", 1.0)
    ref = parse_vnymr(EXAMPLE, "ins0", 1.0)
    assert f.raw == line
    assert (f.heading_rad, f.angular_rate_body_radps) == (
        ref.heading_rad,
        ref.angular_rate_body_radps,
    )
    assert encode_vnymr(f, kind) == line + b"\r\n"


def test_crc16_of_example_is_known_value() -> None:
    # Independent check of the CRC-16/XMODEM variant: its check value over "123456789".
    assert crc16_xmodem(b"123456789") == 0x31C3
    assert _sentence(BODY, "crc16").endswith(b"*C251")


def test_lower_case_checksums_accepted() -> None:
    assert parse_vnymr(b"$" + BODY + b"*c251", "s", 0.0).raw
    assert parse_vnymr(b"$" + BODY + b"*69".lower(), "s", 0.0).raw


@pytest.mark.parametrize(
    "line",
    [
        EXAMPLE[:-2] + b"68",  # wrong XOR
        _sentence(BODY, "crc16")[:-4] + b"C250",  # wrong CRC
        _sentence(BODY.replace(b"+100.949", b"+100.948"), "crc16")[:-4] + b"C251",  # data changed
        EXAMPLE[:-2] + b"6",  # three forms that are not a checksum
        EXAMPLE[:-2] + b"69A",
        EXAMPLE[:-2] + b"ZZ",
        EXAMPLE + b"*69",
    ],
)
def test_bad_checksums(line: bytes) -> None:
    with pytest.raises(ChecksumError) as info:
        parse_vnymr(line, "s", 0.0)
    assert info.value.raw == line


def test_checksum_required_rejects_unchecked() -> None:
    line = _sentence(BODY, "none")
    with pytest.raises(ChecksumError):
        parse_vnymr(line, "s", 0.0, checksum_required=True)
    assert parse_vnymr(_sentence(BODY, "crc16"), "s", 0.0, checksum_required=True).raw
    codec = VectorNavCodec("s", checksum_required=True)
    out = list(codec.feed(line + b"\r\n" + EXAMPLE + b"\r\n", 3.0))
    assert _kinds(out) == ["checksum", "frame"]


# --- field errors ---------------------------------------------------------------------------


def test_field_count() -> None:
    fields = BODY.split(b",")
    with pytest.raises(TruncatedError):
        parse_vnymr(_sentence(b",".join(fields[:-1])), "s", 0.0)
    with pytest.raises(ParseError) as info:
        parse_vnymr(_sentence(BODY + b",+00.000001"), "s", 0.0)
    assert info.value.reason == "malformed"
    with pytest.raises(TruncatedError):  # cut before '*': the last field may be cut too
        parse_vnymr(EXAMPLE[: EXAMPLE.index(b"*") - 3], "s", 0.0)


@pytest.mark.parametrize("bad", [b"nan", b"+inf", b"-NaN"])
def test_non_finite_field(bad: bytes) -> None:
    with pytest.raises(InvalidMeasurementError) as info:
        parse_vnymr(_sentence(BODY.replace(b"-09.701", bad)), "s", 0.0)
    assert info.value.reason == "not_finite"


@pytest.mark.parametrize("bad", [b"", b"-09,701", b"1e3", b" -9.701", b"--9.7"])
def test_malformed_field(bad: bytes) -> None:
    body = BODY.replace(b"-09.701", bad)
    with pytest.raises(ParseError) as info:
        parse_vnymr(_sentence(body), "s", 0.0)
    assert type(info.value) is ParseError
    assert info.value.reason == "malformed"


@pytest.mark.parametrize("address", [b"VNINS", b"VNERR", b"VNRRG", b"GPGGA"])
def test_other_sentences_unsupported(address: bytes) -> None:
    with pytest.raises(UnsupportedError):
        parse_vnymr(_sentence(address + b",03"), "s", 0.0)


@pytest.mark.parametrize(
    ("yaw", "heading_deg"),
    [(b"-090.000", 270.0), (b"+180.000", 180.0), (b"-180.000", 180.0), (b"+000.000", 0.0)],
)
def test_heading_wraps_to_0_2pi(yaw: bytes, heading_deg: float) -> None:
    f = parse_vnymr(_sentence(BODY.replace(b"+100.949", yaw)), "s", 0.0)
    assert 0.0 <= f.heading_rad < 2 * math.pi
    assert f.heading_rad == pytest.approx(math.radians(heading_deg), abs=1e-12)


def test_negative_zero_yaw_keeps_its_bytes() -> None:
    line = _sentence(BODY.replace(b"+100.949", b"-000.000"))
    f = parse_vnymr(line, "s", 0.0)
    assert f.heading_rad == 0.0 and 0.0 <= f.heading_rad < 2 * math.pi
    assert encode_vnymr(f) == line + b"\r\n"


def test_encode_rejects_frames_it_cannot_write() -> None:
    f = parse_vnymr(EXAMPLE, "s", 0.0)
    no_mag = InsFrame("s", 0.0, 1.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8))
    with pytest.raises(ValueError):
        encode_vnymr(no_mag)
    with pytest.raises(ValueError):
        encode_vnymr(f, "md5")  # type: ignore[arg-type]
    nan_frame = InsFrame("s", 0.0, math.nan, 0.0, 0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError):
        encode_vnymr(nan_frame)


# --- captures -------------------------------------------------------------------------------

CAPTURES = {
    "good_xor.txt": ["frame"] * 11,
    "good_mixed_checksums.txt": ["frame"] * 9,
    "bad_checksum.txt": ["frame", "checksum", "frame", "checksum", "frame"],
    "truncated.txt": ["frame", "truncated", "frame", "truncated", "frame"],
    "garbage_prefix.bin": ["garbage", "frame", "frame"],
    "baud_noise.bin": ["garbage", "frame", "garbage", "frame"],
    "cut_by_next_dollar.txt": ["truncated", "frame", "frame"],
    "oversize_line.txt": ["frame", "oversize", "frame"],
    "other_sentences.txt": ["frame", "unsupported", "unsupported", "unsupported", "frame"],
    "not_finite.txt": ["frame", "not_finite", "frame"],
}


@pytest.mark.parametrize(("name", "expected"), sorted(CAPTURES.items()))
def test_capture_decodes_as_expected(name: str, expected: list[str]) -> None:
    data = (DATA / name).read_bytes()
    out = _feed_all(VectorNavCodec("ins0"), [data])
    assert _kinds(out) == expected
    for item in out:
        assert item.source == "ins0"
        if isinstance(item, Rejection):
            assert item.raw, "a rejection must keep its bytes"
            assert item.detail


def test_every_capture_file_is_covered() -> None:
    assert {p.name for p in DATA.iterdir() if p.suffix != ".md"} == set(CAPTURES)


@pytest.mark.parametrize("name", ["good_xor.txt", "good_mixed_checksums.txt"])
def test_captures_re_encode_byte_for_byte(name: str) -> None:
    for line in _good_lines(name):
        assert encode_vnymr(parse_vnymr(line, "s", 0.0), _kind_of(line)) == line + b"\r\n"


@pytest.mark.parametrize("name", sorted(CAPTURES))
def test_byte_by_byte_equals_whole(name: str) -> None:
    data = (DATA / name).read_bytes()
    whole = _feed_all(VectorNavCodec("s"), [data])
    codec = VectorNavCodec("s")
    single: list[Item] = []
    for byte in data:
        single.extend(codec.feed(bytes([byte]), 0.0))
    single.extend(codec.flush(0.0))
    frames_whole = [(f.raw, f) for f in whole if isinstance(f, InsFrame)]
    frames_single = [(f.raw, f) for f in single if isinstance(f, InsFrame)]
    assert [r for r, _ in frames_single] == [r for r, _ in frames_whole]
    for (_, a), (_, b) in zip(frames_single, frames_whole, strict=True):
        assert (a.heading_rad, a.specific_force_body_mps2) == (
            b.heading_rad,
            b.specific_force_body_mps2,
        )
    # Rejections too, except that the framer reports garbage once per chunk and drops an
    # over-long line in pieces when fed slowly; the bytes are the same either way.
    if name != "oversize_line.txt":
        assert [k for k in _kinds(single) if k != "garbage"] == [
            k for k in _kinds(whole) if k != "garbage"
        ]
    assert _visible(b"".join(i.raw for i in single)) == _visible(b"".join(i.raw for i in whole))


def test_item_gets_time_of_completing_chunk() -> None:
    codec = VectorNavCodec("s")
    line = EXAMPLE + b"\r\n"
    assert list(codec.feed(line[:50], 1.0)) == []
    out = list(codec.feed(line[50:] + b"$VNYMR,+1", 2.0))
    assert len(out) == 1 and isinstance(out[0], InsFrame)
    assert out[0].t_host_s == 2.0 and out[0].t_valid_s == 2.0
    rest = list(codec.flush(3.0))
    assert len(rest) == 1 and isinstance(rest[0], Rejection)
    assert (rest[0].reason, rest[0].t_host_s, rest[0].raw) == (
        RejectReason.TRUNCATED,
        3.0,
        b"$VNYMR,+1",
    )


def test_feed_is_eager() -> None:
    # Bytes are taken when feed() is called, even if its iterator is never read, and the
    # items keep the time of their own chunk however late they are read.
    codec = VectorNavCodec("s")
    line = EXAMPLE + b"\r\n"
    codec.feed(line[:50], 1.0)
    late = codec.feed(line[50:] + line, 2.0)
    assert _kinds(list(codec.feed(line, 3.0))) == ["frame"]
    assert [(i.t_host_s, i.raw) for i in late] == [(2.0, EXAMPLE), (2.0, EXAMPLE)]


# --- options --------------------------------------------------------------------------------


def test_codec_is_a_byte_codec() -> None:
    assert isinstance(VectorNavCodec("s"), ByteCodec)


def test_from_options() -> None:
    codec = VectorNavCodec.from_options("ins0", {"checksum_required": True, "max_line_bytes": 200})
    assert codec.source == "ins0" and codec.checksum_required
    assert not VectorNavCodec.from_options("ins0", {}).checksum_required
    with pytest.raises(ConfigError, match="baud"):
        VectorNavCodec.from_options("ins0", {"baud": 115200})
    for bad in ({"checksum_required": "yes"}, {"max_line_bytes": 64}, {"max_line_bytes": True}):
        with pytest.raises(ConfigError):
            VectorNavCodec.from_options("ins0", bad)


def test_max_line_bytes_is_applied() -> None:
    line = EXAMPLE + b"\r\n"  # 120 bytes + CR before the LF
    assert _kinds(list(VectorNavCodec("s", max_line_bytes=128).feed(line, 0.0))) == ["frame"]
    long_line = _sentence(BODY + b"," + b"0" * 40) + b"\r\n"
    codec = VectorNavCodec("s", max_line_bytes=128)
    # A discard is reported when its garbage run ends: here at the next line.
    out = list(codec.feed(long_line, 0.0)) + list(codec.feed(line, 1.0))
    assert _kinds(out) == ["oversize", "frame"]


# --- properties -----------------------------------------------------------------------------


def _finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


def _vec(lo: float, hi: float) -> st.SearchStrategy[tuple[float, float, float]]:
    return st.tuples(_finite(lo, hi), _finite(lo, hi), _finite(lo, hi))


FRAMES = st.builds(
    InsFrame,
    source=st.just("ins0"),
    t_host_s=_finite(0.0, 1e6),
    heading_rad=_finite(0.0, math.nextafter(2 * math.pi, 0.0)),
    pitch_rad=_finite(-math.pi / 2, math.pi / 2),
    roll_rad=_finite(-math.pi, math.pi),
    angular_rate_body_radps=_vec(-30.0, 30.0),
    specific_force_body_mps2=_vec(-156.0, 156.0),  # within the unit's +-16 g (LIMITS)
    magnetic_body_gauss=_vec(-2.5, 2.5),
)
HALF_ANGLE = math.radians(0.0005) + 1e-12


def _angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


@settings(max_examples=300, deadline=None)
@given(frame=FRAMES, kind=st.sampled_from(["xor", "crc16", "none"]))
def test_round_trip_within_printed_resolution(frame: InsFrame, kind: ChecksumKind) -> None:
    wire = encode_vnymr(frame, kind)
    assert wire.endswith(b"\r\n")
    back = parse_vnymr(wire[:-2], frame.source, frame.t_host_s)
    assert back.t_host_s == frame.t_host_s and back.t_sensor_s is None
    assert 0.0 <= back.heading_rad < 2 * math.pi
    assert _angle_diff(back.heading_rad, frame.heading_rad) <= HALF_ANGLE
    assert abs(back.pitch_rad - frame.pitch_rad) <= HALF_ANGLE
    assert abs(back.roll_rad - frame.roll_rad) <= HALF_ANGLE
    assert frame.magnetic_body_gauss is not None and back.magnetic_body_gauss is not None
    for got, want, half in (
        (back.magnetic_body_gauss, frame.magnetic_body_gauss, 0.5e-4),
        (back.specific_force_body_mps2, frame.specific_force_body_mps2, 0.5e-3),
        (back.angular_rate_body_radps, frame.angular_rate_body_radps, 0.5e-6),
    ):
        assert all(abs(g - w) <= half * (1 + 1e-9) + 1e-12 for g, w in zip(got, want, strict=True))
    # The encoder's output is a fixed point: re-encoding a decoded line gives its bytes back.
    assert encode_vnymr(back, kind) == wire


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


def _visible(data: bytes) -> bytes:
    return data.replace(b"\r", b"").replace(b"\n", b"").replace(b"\x00", b"")


def _check_stream(data: bytes, cuts: list[int]) -> list[Item]:
    out = _feed_all(VectorNavCodec("s"), _chunks(data, cuts))
    for item in out:
        assert isinstance(item, InsFrame | Rejection)
        if isinstance(item, InsFrame):
            assert parse_vnymr(item.raw, "s", 0.0).raw == item.raw
    # No data is lost silently: apart from line ends and NULs, every byte is in some item.
    assert _visible(b"".join(i.raw for i in out)) == _visible(data)
    return out


@settings(max_examples=250, deadline=None)
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=12))
def test_fuzz_random_bytes(data: bytes, cuts: list[int]) -> None:
    _check_stream(data, cuts)


GOOD_STREAM = (DATA / "good_mixed_checksums.txt").read_bytes()


@st.composite
def _mutated(draw: st.DrawFn) -> bytes:
    buf = bytearray(GOOD_STREAM)
    for _ in range(draw(st.integers(1, 8))):
        pos = draw(st.integers(0, len(buf)))
        op = draw(st.sampled_from(["flip", "insert", "delete", "dollar", "newline", "noise"]))
        if op == "flip" and pos < len(buf):
            buf[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            buf[pos:pos] = draw(st.binary(min_size=1, max_size=5))
        elif op == "delete":
            del buf[pos : pos + draw(st.integers(1, 40))]
        elif op == "dollar":
            buf[pos:pos] = b"$"
        elif op == "newline":
            buf[pos:pos] = b"\r\n"
        else:
            buf[pos:pos] = bytes(draw(st.lists(st.integers(0x80, 0xFF), min_size=1, max_size=30)))
    return bytes(buf)


@settings(max_examples=250, deadline=None)
@given(data=_mutated(), cuts=st.lists(st.integers(0, 1200), max_size=20))
def test_fuzz_mutated_capture(data: bytes, cuts: list[int]) -> None:
    out = _check_stream(data, cuts)
    # Lines the mutations did not touch still decode.
    intact = {
        ln for ln in GOOD_STREAM.split(b"\r\n") if ln and b"\r\n" + ln + b"\r\n" in b"\r\n" + data
    }
    assert intact <= {i.raw for i in out if isinstance(i, InsFrame)}
