"""Tests for the shared NMEA-0183 helpers (drivers.codecs.nmea)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.framing import Discard, Line, nmea_xor
from drivers.codecs.nmea import (
    build_sentence,
    decode_lines,
    hhmmss_to_seconds,
    parse_decimal,
    seconds_to_hhmmss,
    split_body,
    split_checksum,
    split_sentence,
)
from drivers.errors import (
    ChecksumError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
)
from drivers.frames import ReferenceFix, Rejection, RejectReason

from support import DATA

VECTORS = DATA / "testvectors"
GGA_EXAMPLE = b"$GPGGA,123519.00,3042.3461,N,11421.1523,E,4,12,0.6,21.3,M,-12.5,M,1.0,0000*52"


def test_example_matches_shared_vector() -> None:
    assert (VECTORS / "gga.txt").read_bytes().strip() == GGA_EXAMPLE


def test_split_sentence_example() -> None:
    address, fields = split_sentence(GGA_EXAMPLE)
    assert address == "GPGGA"
    assert fields[0] == "123519.00"
    assert fields[-1] == "0000"
    assert len(fields) == 14


def test_lower_case_checksum_is_accepted() -> None:
    assert split_sentence(GGA_EXAMPLE.replace(b"*52", b"*52".lower()))[0] == "GPGGA"
    line = build_sentence("GPXTE,A,A,0.67,L,N").rstrip(b"\r\n")
    assert split_sentence(line[:-2] + line[-2:].lower())[0] == "GPXTE"


@pytest.mark.parametrize("cs", [b"53", b"5", b"", b"523", b"5G", b"52*"])
def test_bad_or_malformed_checksum(cs: bytes) -> None:
    line = GGA_EXAMPLE[: GGA_EXAMPLE.index(b"*") + 1] + cs
    with pytest.raises(ChecksumError) as info:
        split_sentence(line)
    assert info.value.reason == "checksum"
    assert info.value.raw == line


def test_missing_checksum_policy() -> None:
    line = GGA_EXAMPLE[: GGA_EXAMPLE.index(b"*")]
    with pytest.raises(TruncatedError):
        split_sentence(line)
    assert split_sentence(line, require_checksum=False)[0] == "GPGGA"
    # A checksum that is present is verified even when not required.
    with pytest.raises(ChecksumError):
        split_sentence(line + b"*00", require_checksum=False)


@pytest.mark.parametrize(
    "line",
    [
        b"GPGGA,1,2*%02X" % nmea_xor(b"GPGGA,1,2"),  # no '$'
        build_sentence("gpgga,1").rstrip(),  # lower-case address
        build_sentence(",1,2").rstrip(),  # empty address
        b"$GP\x01GGA*%02X" % nmea_xor(b"GP\x01GGA"),  # control byte, checksum right
        b"$GPGGA,\xff*%02X" % nmea_xor(b"GPGGA,\xff"),  # high byte, checksum right
    ],
)
def test_malformed_sentences(line: bytes) -> None:
    with pytest.raises(ParseError) as info:
        split_sentence(line)
    assert type(info.value) is ParseError
    assert info.value.reason == "malformed"


def test_split_checksum_and_body() -> None:
    body, cs = split_checksum(b"$VNYMR,1,2*XX")
    assert (body, cs) == (b"VNYMR,1,2", b"XX")
    assert split_checksum(b"$VNYMR,1") == (b"VNYMR,1", None)
    assert split_body(body, b"raw") == ("VNYMR", ["1", "2"])


def test_build_sentence_example() -> None:
    assert build_sentence(GGA_EXAMPLE[1:-3].decode()) == GGA_EXAMPLE + b"\r\n"


@pytest.mark.parametrize("body", ["GPGGA*1", "GP$GGA", "GPGGA,\r", "GPGGA,é"])
def test_build_sentence_rejects_bad_body(body: str) -> None:
    with pytest.raises(ValueError):
        build_sentence(body)


_FIELD_TEXT = st.text(
    alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters="$*,"),
    max_size=12,
)


@settings(max_examples=200, deadline=None)
@given(
    address=st.from_regex(r"[A-Z0-9]{1,16}", fullmatch=True),
    fields=st.lists(_FIELD_TEXT, max_size=20),
)
def test_build_then_split_round_trip(address: str, fields: list[str]) -> None:
    line = build_sentence(",".join([address, *fields]))
    assert line.endswith(b"\r\n")
    assert split_sentence(line[:-2]) == (address, fields)


@pytest.mark.parametrize(
    ("text", "value"),
    [("+100.949", 100.949), ("-007.330", -7.33), ("0", 0.0), (".5", 0.5), ("12.", 12.0)],
)
def test_parse_decimal_accepts(text: str, value: float) -> None:
    assert parse_decimal(text, "x", b"") == value


@pytest.mark.parametrize("text", ["", " 1", "1 ", "1e3", "1_0", "+-1", "0x10", "1,2", "."])
def test_parse_decimal_rejects(text: str) -> None:
    with pytest.raises(ParseError) as info:
        parse_decimal(text, "x", b"raw")
    assert info.value.reason == "malformed"
    assert info.value.raw == b"raw"


@pytest.mark.parametrize("text", ["nan", "NaN", "+inf", "-Infinity"])
def test_parse_decimal_non_finite(text: str) -> None:
    with pytest.raises(InvalidMeasurementError) as info:
        parse_decimal(text, "x", b"raw")
    assert info.value.reason == "not_finite"


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("123519.00", 45319.0), ("000000", 0.0), ("235959.999", 86399.999), ("235960.5", 86400.5)],
)
def test_hhmmss_to_seconds(text: str, seconds: float) -> None:
    assert hhmmss_to_seconds(text) == pytest.approx(seconds, abs=1e-9)


@pytest.mark.parametrize("text", ["240000", "126000", "123561", "12351", "1235199", "12:35:19", ""])
def test_hhmmss_rejects(text: str) -> None:
    with pytest.raises(ParseError):
        hhmmss_to_seconds(text, b"raw")


def test_seconds_to_hhmmss() -> None:
    assert seconds_to_hhmmss(45319.0) == "123519.000"
    assert seconds_to_hhmmss(45319.0, 2) == "123519.00"
    assert seconds_to_hhmmss(45319.4, 0) == "123519"
    # End of day that rounds up, and a leap second: second 60 of 23:59.
    assert seconds_to_hhmmss(86399.9996) == "235960.000"
    assert seconds_to_hhmmss(86400.25) == "235960.250"
    for bad in (-0.001, 86401.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            seconds_to_hhmmss(bad)


@settings(max_examples=300, deadline=None)
@given(t=st.floats(min_value=0.0, max_value=86400.49), decimals=st.integers(0, 6))
def test_time_of_day_round_trip(t: float, decimals: int) -> None:
    text = seconds_to_hhmmss(t, decimals)
    back = hhmmss_to_seconds(text)
    assert abs(back - t) <= 0.5 * 10.0**-decimals + 1e-9
    assert seconds_to_hhmmss(back, decimals) == text


def test_decode_lines_turns_errors_into_rejections() -> None:
    def parse(line: bytes, source: str, t_host_s: float) -> ReferenceFix:
        if line == b"bad":
            raise ChecksumError("nope", raw=line)
        if line == b"noraw":
            raise ParseError("no raw given")
        raise AssertionError("not reached")

    items: list[Line | Discard] = [
        Discard(b"junk", 1.0, RejectReason.GARBAGE),
        Line(b"bad", 2.0),
        Line(b"noraw", 3.0),
        Discard(b"$cut", 4.0, RejectReason.TRUNCATED),
    ]
    out = list(decode_lines(items, "src", parse))
    assert [(r.reason, r.t_host_s, r.raw) for r in out if isinstance(r, Rejection)] == [
        (RejectReason.GARBAGE, 1.0, b"junk"),
        (RejectReason.CHECKSUM, 2.0, b"bad"),
        (RejectReason.MALFORMED, 3.0, b"noraw"),
        (RejectReason.TRUNCATED, 4.0, b"$cut"),
    ]
    assert all(r.source == "src" for r in out)
