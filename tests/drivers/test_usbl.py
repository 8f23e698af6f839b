"""USBL codecs: checked examples, rejections, corrupt captures, UDP, round trips, fuzzing."""

from __future__ import annotations

import math
import random
import socket
import time

import pyproj
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.base import ByteCodec
from drivers.codecs.nmea import build_sentence
from drivers.codecs.usbl import (
    MAX_RANGE_M,
    UsblCodec,
    encode_psimssb,
    encode_psonlld,
    parse_psimssb,
    parse_psonlld,
)
from drivers.errors import ConfigError, InvalidMeasurementError, ParseError, UnsupportedError
from drivers.frames import Rejection, RejectReason, UsblFix
from drivers.geodesy import GeoPoint, LocalFrame, UtmZone

from support import DATA as TESTS_DATA

DATA = TESTS_DATA / "usbl"
VECTORS = TESTS_DATA / "testvectors"

PSONLLD = (
    b"$PSONLLD,170004.53,ALVIN 914,A,28.8114807,-87.80925696,1951.156,13.96,13.96,0.00,2.62,,,,*6F"
)
PSIMSSB = b"$PSIMSSB,180554.432,M44,A,,C,N,M,-61.300,39.017,34.026,0.072,T,0.050576,*47"
TRANSCEIVER = GeoPoint(28.8, -87.8)
FRAME = LocalFrame(TRANSCEIVER)  # built once: a LocalFrame costs ~15 ms
UTM_32N = UtmZone("32N")
FRAME_32N = LocalFrame(GeoPoint(59.9, 9.5))  # a transceiver inside UTM zone 32N
GEOD = pyproj.Geod(ellps="WGS84")


def sentence(body: str) -> bytes:
    """A line as the parse functions take it: checksum, no line ending."""
    return build_sentence(body).rstrip(b"\r\n")


def decode_all(codec: UsblCodec, data: bytes, chunks: list[int] | None = None) -> list[object]:
    out: list[object] = []
    pos, t = 0, 100.0
    for size in chunks or [len(data)]:
        out += codec.feed(data[pos : pos + size], t)
        pos, t = pos + size, t + 0.01
    out += codec.feed(data[pos:], t)
    out += codec.flush(t)
    return out


def summary(items: list[object]) -> list[str]:
    """Rejection reasons and 'fix' for fixes, in order, consecutive repeats collapsed (how
    many discards a run of garbage gives depends on the chunking)."""
    out: list[str] = []
    for item in items:
        label = item.reason.value if isinstance(item, Rejection) else "fix"
        if not out or out[-1] != label:
            out.append(label)
    return out


# --- checked examples -------------------------------------------------------------------------


def test_checked_vectors_match_the_shared_files() -> None:
    assert (VECTORS / "psonlld.txt").read_bytes().strip() == PSONLLD
    assert (VECTORS / "psimssb.txt").read_bytes().strip() == PSIMSSB


def test_psonlld_checked_example() -> None:
    fix = parse_psonlld(PSONLLD, "usbl", 12.5)
    assert fix.latitude_deg == 28.8114807
    assert fix.longitude_deg == -87.80925696
    assert fix.depth_m == 1951.156
    assert fix.horizontal_accuracy_m == pytest.approx(math.hypot(13.96, 13.96))  # 19.74 m DRMS
    assert fix.t_sensor_s == pytest.approx(17 * 3600 + 4.53)
    assert fix.beacon == "ALVIN 914"
    assert (fix.source, fix.t_host_s, fix.t_valid_s, fix.raw) == ("usbl", 12.5, 12.5, PSONLLD)
    assert fix.north_m is None and fix.east_m is None


def test_psonlld_without_ellipse_has_no_accuracy() -> None:
    line = (DATA / "psonlld_good.txt").read_bytes().splitlines()[1]
    fix = parse_psonlld(line, "usbl", 0.0)
    assert (fix.latitude_deg, fix.longitude_deg, fix.depth_m) == (50.02495, 8.873323, 425.3)
    assert fix.horizontal_accuracy_m is None
    assert fix.t_sensor_s == pytest.approx(15 * 3600 + 30 * 60 + 5.253)
    assert fix.beacon == "24"


def test_psimssb_checked_example_cartesian_north_up() -> None:
    """X = -61.300 m east, Y = 39.017 m north of the transceiver; checked against an
    independent geodesic from the transceiver."""
    fix = parse_psimssb(PSIMSSB, "usbl", 3.0, transceiver=TRANSCEIVER)
    azimuth = math.degrees(math.atan2(-61.300, 39.017))
    lon, lat, _ = GEOD.fwd(
        TRANSCEIVER.longitude_deg, TRANSCEIVER.latitude_deg, azimuth, math.hypot(-61.300, 39.017)
    )
    assert fix.latitude_deg == pytest.approx(lat, abs=1e-9)
    assert fix.longitude_deg == pytest.approx(lon, abs=1e-9)
    assert fix.latitude_deg > TRANSCEIVER.latitude_deg  # north of it
    assert fix.longitude_deg < TRANSCEIVER.longitude_deg  # west of it
    assert fix.depth_m == 34.026
    assert fix.horizontal_accuracy_m == 0.072
    assert fix.t_sensor_s == pytest.approx(18 * 3600 + 5 * 60 + 54.432)
    assert fix.beacon == "M44"
    # a prebuilt frame gives the same answer
    assert parse_psimssb(PSIMSSB, "usbl", 3.0, transceiver=FRAME) == fix


def test_recorded_lines_re_encode_byte_for_byte() -> None:
    fix = parse_psonlld(PSONLLD, "usbl", 0.0)
    assert encode_psonlld(fix, 13.96, 13.96, 0.0, 2.62) == PSONLLD + b"\r\n"
    fix = parse_psimssb(PSIMSSB, "usbl", 0.0, transceiver=FRAME)
    again = encode_psimssb(
        fix, transceiver=FRAME, additional_info="T", first_additional_value=0.050576
    )
    assert again == PSIMSSB + b"\r\n"
    filtered = (DATA / "psimssb_good.txt").read_bytes().splitlines()[1]
    fix = parse_psimssb(filtered, "usbl", 0.0, transceiver=FRAME)
    assert encode_psimssb(fix, transceiver=FRAME, sw_filter="F") == filtered + b"\r\n"


# --- status V and other rejections ------------------------------------------------------------


def test_psonlld_status_v_is_invalid() -> None:
    line = (DATA / "psonlld_status_v.txt").read_bytes().splitlines()[0]
    with pytest.raises(InvalidMeasurementError, match="status V") as e:
        parse_psonlld(line, "usbl", 0.0)
    assert e.value.reason == "invalid" and e.value.raw == line


def test_psimssb_status_v_names_its_error_code() -> None:
    line = (DATA / "psimssb_status_v.txt").read_bytes().splitlines()[0]
    with pytest.raises(InvalidMeasurementError, match=r"status V.*NRy.*no reply") as e:
        parse_psimssb(line, "usbl", 0.0, transceiver=FRAME)
    assert e.value.reason == "invalid"


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("PSIMSSB,180554.432,M44,A,Rej,C,N,M,-61.3,39.0,34.0,0.07,N,,", "Rej.*rejected by"),
        ("PSIMSSB,180554.432,M44,A,Xy1,C,N,M,-61.3,39.0,34.0,0.07,N,,", "error code 'Xy1'"),
        ("PSIMSSB,180554.432,M44,A,,C,N,P,-61.3,39.0,34.0,0.07,N,,", "predicted"),
    ],
)
def test_psimssb_invalid_measurements(body: str, match: str) -> None:
    with pytest.raises(InvalidMeasurementError, match=match):
        parse_psimssb(sentence(body), "usbl", 0.0, transceiver=FRAME)


def test_psimssb_beyond_the_range_limit_is_implausible() -> None:
    body = f"PSIMSSB,180554.432,M44,A,,C,N,M,{MAX_RANGE_M + 1:.1f},0.0,34.0,0.07,N,,"
    with pytest.raises(ParseError, match="range_m") as e:
        parse_psimssb(sentence(body), "usbl", 0.0, transceiver=FRAME)
    assert e.value.reason == "implausible"


@pytest.mark.parametrize(
    ("body", "transceiver", "zone", "match"),
    [
        ("PSIMSSB,180554.432,M44,A,,C,H,M,-61.3,39.0,34.0,,N,,", FRAME, None, "heading"),
        ("PSIMSSB,180554.432,M44,A,,C,E,M,-61.3,39.0,34.0,,N,,", FRAME, None, "orientation E"),
        ("PSIMSSB,180554.432,M44,A,,P,N,M,72.7,302.0,34.0,,N,,", FRAME, None, "polar"),
        ("PSIMSSB,180554.432,M44,A,,U,E,M,500000,6600000,34.0,,N,,", FRAME, None, "utm_zone"),
        (
            "PSIMSSB,180554.432,M44,A,,C,N,M,-61.3,39.0,34.0,,N,,",
            None,
            None,
            "no transceiver position",
        ),
        ("PSIMSSB,180554.432,M44,A,,R,N,M,0.5,0.2,34.0,,N,,", None, None, "order undocumented"),
    ],
)
def test_psimssb_unsupported_variants(
    body: str, transceiver: LocalFrame | None, zone: UtmZone | None, match: str
) -> None:
    with pytest.raises(UnsupportedError, match=match):
        parse_psimssb(sentence(body), "usbl", 0.0, transceiver=transceiver, utm_zone=zone)


@pytest.mark.parametrize(
    ("parse", "body", "reason"),
    [
        (parse_psonlld, "PSONLLD,170004.53,B,A,91.0,1.0,5.0,1,1,0,1,,,,", "malformed"),
        (parse_psonlld, "PSONLLD,170004.53,B,A,1.0,1.0,5.0,-1,1,0,1,,,,", "malformed"),
        (parse_psonlld, "PSONLLD,170004.53,B,X,1.0,1.0,5.0,1,1,0,1,,,,", "malformed"),
        (parse_psonlld, "PSONLLD,250004.53,B,A,1.0,1.0,5.0,1,1,0,1,,,,", "malformed"),
        (parse_psonlld, "PSONLLD,170004.53,B,A,1.0,1.0,5.0,1,1,0,1,,,,,", "malformed"),
        (parse_psonlld, "PSONLLD,170004.53,B,A,1.0,1e3,5.0,1,1,0,1,,,,", "malformed"),
        (parse_psonlld, "PSONLLD,170004.53,B,A,1.0,inf,5.0,1,1,0,1,,,,", "not_finite"),
        (parse_psonlld, "PSONLLD,170004.53,B,A,1.0,1.0", "truncated"),
        (parse_psimssb, "PSIMSSB,18055.432,M44,A,,C,N,M,1.0,1.0,34.0,,N,,", "malformed"),
        (parse_psonlld, "PSIMSSB,170004.53,B,A,1.0,1.0", "unsupported"),
        (parse_psimssb, "PSONLLD,170004.53,B,A,1.0,1.0", "unsupported"),
        (parse_psimssb, "PSIMSSB,180554.432,M44,A,,Q,N,M,1.0,1.0,34.0,,N,,", "malformed"),
        (parse_psimssb, "PSIMSSB,180554.432,M44,A,,C,X,M,1.0,1.0,34.0,,N,,", "malformed"),
        (parse_psimssb, "PSIMSSB,180554.432,M44,A,,C,N,Z,1.0,1.0,34.0,,N,,", "malformed"),
        (parse_psimssb, "PSIMSSB,180554.432,M44,A,,C,N,M,,1.0,34.0,,N,,", "malformed"),
        (parse_psimssb, "PSIMSSB,180554.432,M44,A,,C,N,M,1.0,1.0,34.0,-0.1,N,,", "malformed"),
        (parse_psimssb, "PSIMSSB,180554.432,M44,A,,R,N,M,2.0,4.0,34.0,,N,,", "malformed"),
    ],
)
def test_bad_fields_raise_parse_errors(parse: object, body: str, reason: str) -> None:
    with pytest.raises(ParseError) as e:
        if parse is parse_psimssb:
            parse_psimssb(sentence(body), "usbl", 0.0, transceiver=FRAME)
        else:
            parse_psonlld(sentence(body), "usbl", 0.0)
    assert e.value.reason == reason


# --- other coordinate systems -----------------------------------------------------------------


def test_psimssb_utm_decodes_with_the_configured_zone() -> None:
    """(500000 E, 0 N) in zone 32N is the equator on the zone's central meridian, 9 deg E."""
    line = sentence("PSIMSSB,180554.432,M44,A,,U,E,M,500000.000,0.000,34.0,0.5,N,,")
    fix = parse_psimssb(line, "usbl", 0.0, transceiver=None, utm_zone="32N")
    assert fix.latitude_deg == pytest.approx(0.0, abs=1e-12)
    assert fix.longitude_deg == pytest.approx(9.0, abs=1e-12)
    off_grid = sentence("PSIMSSB,180554.432,M44,A,,U,E,M,-5.0,0.000,34.0,0.5,N,,")
    with pytest.raises(ParseError, match="off the grid"):
        parse_psimssb(off_grid, "usbl", 0.0, transceiver=None, utm_zone=UTM_32N)


def test_psimssb_radians_either_axis_order_near_the_transceiver() -> None:
    lat, lon = math.radians(28.8003), math.radians(-87.8006)
    a = parse_psimssb(
        sentence(f"PSIMSSB,180554.432,M44,A,,R,N,M,{lat:.10f},{lon:.10f},34,,N,,"),
        "usbl",
        0.0,
        transceiver=FRAME,
    )
    b = parse_psimssb(
        sentence(f"PSIMSSB,180554.432,M44,A,,R,N,M,{lon:.10f},{lat:.10f},34,,N,,"),
        "usbl",
        0.0,
        transceiver=FRAME,
    )
    assert (a.latitude_deg, a.longitude_deg) == pytest.approx((28.8003, -87.8006), abs=1e-8)
    assert (b.latitude_deg, b.longitude_deg) == (a.latitude_deg, a.longitude_deg)
    # |X| > pi/2 can only be a longitude: no transceiver needed
    lat, lon = math.radians(10.0), math.radians(120.0)
    c = parse_psimssb(
        sentence(f"PSIMSSB,180554.432,M44,A,,R,N,M,{lon:.10f},{lat:.10f},34,,N,,"),
        "usbl",
        0.0,
        transceiver=None,
    )
    assert (c.latitude_deg, c.longitude_deg) == pytest.approx((10.0, 120.0), abs=1e-8)
    far = sentence("PSIMSSB,180554.432,M44,A,,R,N,M,0.1,0.2,34,,N,,")
    with pytest.raises(ParseError, match="either axis order") as e:
        parse_psimssb(far, "usbl", 0.0, transceiver=FRAME)
    assert e.value.reason == "implausible"


# --- the codec: captures, UDP, options ----------------------------------------------------------


CAPTURES = {
    "psonlld_good.txt": ["fix"],
    "psimssb_good.txt": ["fix"],
    "psonlld_status_v.txt": ["invalid", "fix"],
    "psimssb_status_v.txt": ["invalid", "fix"],
    "bad_checksum.txt": ["checksum", "fix"],
    "truncated.txt": ["truncated", "fix"],
    "garbage.bin": ["garbage", "fix"],
    "missing_fields.txt": ["truncated", "fix"],
    "nan_text.txt": ["not_finite", "fix"],
    "udp_two_sentences.bin": ["fix"],
}
GOOD_FIXES = {
    "psonlld_good.txt": 2,
    "psimssb_good.txt": 2,
    "truncated.txt": 2,
    "garbage.bin": 2,
    "udp_two_sentences.bin": 2,
    "bad_checksum.txt": 1,
}


@pytest.mark.parametrize("name", sorted(CAPTURES))
@pytest.mark.parametrize("seed", [None, 1, 2, 3])
def test_captures_reject_the_bad_and_decode_the_rest(name: str, seed: int | None) -> None:
    data = (DATA / name).read_bytes()
    chunks = None
    if seed is not None:
        rng = random.Random(seed)
        chunks = [rng.randint(1, 17) for _ in range(len(data) // 4)]
    items = decode_all(UsblCodec("usbl", transceiver=TRANSCEIVER), data, chunks)
    assert summary(items) == CAPTURES[name]
    fixes = [i for i in items if isinstance(i, UsblFix)]
    assert len(fixes) == GOOD_FIXES.get(name, 1)
    assert all(f.raw in data for f in fixes)
    assert all(isinstance(i, Rejection) and i.raw for i in items if not isinstance(i, UsblFix))


def test_truncated_capture_keeps_the_cut_bytes() -> None:
    items = decode_all(
        UsblCodec("usbl", transceiver=TRANSCEIVER), (DATA / "truncated.txt").read_bytes()
    )
    cut = [i for i in items if isinstance(i, Rejection)]
    assert [r.reason for r in cut] == [RejectReason.TRUNCATED, RejectReason.TRUNCATED]
    assert cut[0].raw == PSONLLD[:40] and cut[1].raw == PSIMSSB[:30]


def test_udp_datagram_with_several_sentences_and_no_final_line_end() -> None:
    codec = UsblCodec("usbl", transceiver=TRANSCEIVER)
    items = list(codec.feed((DATA / "udp_two_sentences.bin").read_bytes(), 1.0))
    assert [type(i) for i in items] == [UsblFix, UsblFix]  # at once, not at the next datagram
    items = list(codec.feed(PSONLLD, 2.0)) + list(codec.feed(PSIMSSB + b"\r\n", 3.0))
    assert [(type(i), i.t_host_s) for i in items] == [(UsblFix, 2.0), (UsblFix, 3.0)]
    assert list(codec.flush(4.0)) == []


def test_serial_line_end_after_a_complete_sentence_is_not_a_rejection() -> None:
    codec = UsblCodec("usbl", transceiver=TRANSCEIVER)
    items = list(codec.feed(PSONLLD[:50], 1.0)) + list(codec.feed(PSONLLD[50:], 1.1))
    items += list(codec.feed(b"\r", 1.2)) + list(codec.feed(b"\n", 1.3))
    assert [(type(i), i.t_host_s) for i in items] == [(UsblFix, 1.1)]


def test_udp_round_trip_on_loopback() -> None:
    """Datagrams sent to 127.0.0.1 through real sockets, decoded as they arrive."""
    fix = parse_psimssb(PSIMSSB, "sim", 0.0, transceiver=FRAME)
    datagrams = [
        PSONLLD + b"\r\n" + PSIMSSB + b"\r\n",
        encode_psonlld(parse_psonlld(PSONLLD, "sim", 0.0)).rstrip(b"\r\n"),
        encode_psimssb(fix, transceiver=FRAME),
    ]
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        for d in datagrams:
            tx.sendto(d, rx.getsockname())
        codec = UsblCodec("usbl", transceiver=TRANSCEIVER)
        items: list[object] = []
        for _ in datagrams:
            data, _ = rx.recvfrom(2048)
            items += codec.feed(data, time.monotonic())
        items += codec.flush(time.monotonic())
    finally:
        rx.close()
        tx.close()
    assert [type(i) for i in items] == [UsblFix] * 4
    assert [i.beacon for i in items] == ["ALVIN 914", "M44", "ALVIN 914", "M44"]  # type: ignore[attr-defined]
    assert items[3].latitude_deg == pytest.approx(fix.latitude_deg, abs=1e-8)  # type: ignore[attr-defined]


def test_other_and_disabled_sentences_are_unsupported() -> None:
    gga = build_sentence("GPGGA,120000.00,5954.0000,N,01042.0000,E,1,08,0.9,10.0,M,,,,")
    codec = UsblCodec("usbl", transceiver=TRANSCEIVER, sentences=("PSONLLD",))
    items = decode_all(codec, gga + PSIMSSB + b"\r\n" + PSONLLD + b"\r\n")
    assert summary(items) == ["unsupported", "fix"]
    rejections = [i for i in items if isinstance(i, Rejection)]
    assert "not a USBL fix" in rejections[0].detail
    assert "not enabled" in rejections[1].detail


def test_cartesian_without_transceiver_is_a_rejection_not_a_crash() -> None:
    items = decode_all(UsblCodec("usbl"), PSIMSSB + b"\r\n" + PSONLLD + b"\r\n")
    assert summary(items) == ["unsupported", "fix"]
    assert "no transceiver position" in items[0].detail  # type: ignore[attr-defined]


def test_codec_is_a_byte_codec() -> None:
    assert isinstance(UsblCodec("usbl"), ByteCodec)


def test_from_options() -> None:
    codec = UsblCodec.from_options(
        "usbl",
        {
            "transceiver_latitude_deg": 28.8,
            "transceiver_longitude_deg": -87.8,
            "transceiver_altitude_m": -4,
            "utm_zone": "16N",
            "sentences": ["PSIMSSB"],
        },
    )
    assert codec.transceiver == GeoPoint(28.8, -87.8, -4.0)
    items = decode_all(codec, PSIMSSB + b"\r\n" + PSONLLD + b"\r\n")
    assert summary(items) == ["fix", "unsupported"]
    assert UsblCodec.from_options("usbl", {}).transceiver is None


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"baud": 9600}, "unknown option"),
        ({"transceiver_latitude_deg": 28.8}, "both"),
        ({"transceiver_altitude_m": 1.0}, "without a transceiver"),
        ({"transceiver_latitude_deg": True, "transceiver_longitude_deg": 1.0}, "number"),
        ({"transceiver_latitude_deg": "28.8", "transceiver_longitude_deg": 1.0}, "number"),
        ({"transceiver_latitude_deg": 95.0, "transceiver_longitude_deg": 1.0}, "latitude"),
        ({"utm_zone": "99Q"}, "utm_zone"),
        ({"utm_zone": 32}, "utm_zone"),
        ({"sentences": "PSONLLD"}, "list"),
        ({"sentences": ["PSONLLD", "GPGGA"]}, "subset"),
        ({"sentences": []}, "subset"),
    ],
)
def test_bad_options_are_config_errors(options: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        UsblCodec.from_options("usbl", options)


# --- encoders -----------------------------------------------------------------------------------


def make_fix(lat: float, lon: float, **kw: object) -> UsblFix:
    base: dict[str, object] = {
        "source": "sim",
        "t_host_s": 0.0,
        "latitude_deg": lat,
        "longitude_deg": lon,
        "depth_m": 30.0,
        "horizontal_accuracy_m": 2.0,
        "beacon": "B1",
        "t_sensor_s": 3600.0,
    }
    base.update(kw)
    return UsblFix(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "call",
    [
        lambda: encode_psonlld(make_fix(28.8, -87.8, beacon="A,B")),
        lambda: encode_psonlld(make_fix(28.8, -87.8, beacon="A*B")),
        lambda: encode_psonlld(make_fix(28.8, -87.8), ellipse_major_m=1.0),
        lambda: encode_psonlld(make_fix(91.0, -87.8)),
        lambda: encode_psonlld(make_fix(28.8, -87.8, t_sensor_s=86401.5)),
        lambda: encode_psonlld(make_fix(28.8, -87.8, depth_m=math.nan)),
        lambda: encode_psimssb(make_fix(28.8, -87.8), transceiver=FRAME, coordinate_system="P"),
        lambda: encode_psimssb(make_fix(28.8, -87.8), transceiver=FRAME, coordinate_system="U"),
        lambda: encode_psimssb(make_fix(29.8, -87.8), transceiver=FRAME),  # 111 km away
    ],
)
def test_encoders_refuse_what_they_cannot_write(call: object) -> None:
    with pytest.raises(ValueError):
        call()  # type: ignore[operator]


def test_encoders_write_empty_fields_for_missing_values() -> None:
    fix = make_fix(28.8, -87.8, depth_m=None, horizontal_accuracy_m=None, t_sensor_s=None)
    line = encode_psonlld(fix)
    assert line == b"$PSONLLD,,B1,A,28.8000000,-87.80000000,,,,,,,,,*" + line[-4:-2] + b"\r\n"
    back = parse_psonlld(line.rstrip(b"\r\n"), "sim", 0.0)
    assert (back.t_sensor_s, back.depth_m, back.horizontal_accuracy_m) == (None, None, None)


# --- property tests -----------------------------------------------------------------------------

beacons = st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 _-", max_size=12)
times = st.floats(min_value=0.0, max_value=86399.99)
optional_depths = st.none() | st.floats(min_value=-10.0, max_value=7000.0)
optional_accuracies = st.none() | st.floats(min_value=0.0, max_value=500.0)


@settings(max_examples=250, deadline=None)
@given(
    st.floats(-90.0, 90.0),
    st.floats(-180.0, 180.0),
    optional_depths,
    optional_accuracies,
    beacons,
    st.none() | times,
)
def test_psonlld_round_trip(
    lat: float, lon: float, depth: float | None, acc: float | None, beacon: str, t: float | None
) -> None:
    fix = make_fix(lat, lon, depth_m=depth, horizontal_accuracy_m=acc, beacon=beacon, t_sensor_s=t)
    line = encode_psonlld(fix)
    back = parse_psonlld(line.rstrip(b"\r\n"), "sim", 0.0)
    assert back.latitude_deg == pytest.approx(lat, abs=5.1e-8)
    assert back.longitude_deg == pytest.approx(lon, abs=5.1e-9)
    assert back.beacon == beacon
    if depth is None:
        assert back.depth_m is None
    else:
        assert back.depth_m == pytest.approx(depth, abs=5.1e-4)
    if acc is None:
        assert back.horizontal_accuracy_m is None
    else:
        assert back.horizontal_accuracy_m == pytest.approx(acc, abs=0.0072)  # 2 x 0.005 axes
    if t is None:
        assert back.t_sensor_s is None
    else:
        assert back.t_sensor_s == pytest.approx(t, abs=0.0051)
    assert encode_psonlld(back, *_axes(line)) == line  # encode(decode(raw)) == raw


def _axes(line: bytes) -> tuple[float | None, ...]:
    f = line.rstrip(b"\r\n").split(b"*")[0].split(b",")[7:11]
    return tuple(float(v) if v else None for v in f)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-7000.0, 7000.0),
    st.floats(-7000.0, 7000.0),
    optional_depths,
    optional_accuracies,
    beacons,
    times,
    st.sampled_from(["M", "F"]),
)
def test_psimssb_cartesian_round_trip(
    north: float,
    east: float,
    depth: float | None,
    acc: float | None,
    beacon: str,
    t: float,
    sw_filter: str,
) -> None:
    lat, lon = FRAME.to_geodetic(north, east)
    fix = make_fix(lat, lon, depth_m=depth, horizontal_accuracy_m=acc, beacon=beacon, t_sensor_s=t)
    line = encode_psimssb(fix, transceiver=FRAME, sw_filter=sw_filter)
    back = parse_psimssb(line.rstrip(b"\r\n"), "sim", 0.0, transceiver=FRAME)
    n2, e2 = FRAME.to_local(back.latitude_deg, back.longitude_deg)
    assert abs(n2 - north) <= 5.1e-4 and abs(e2 - east) <= 5.1e-4
    assert back.beacon == beacon and back.t_sensor_s == pytest.approx(t, abs=5.1e-4)
    assert back.depth_m == (None if depth is None else pytest.approx(depth, abs=5.1e-4))
    assert back.horizontal_accuracy_m == (None if acc is None else pytest.approx(acc, abs=5.1e-4))
    assert encode_psimssb(back, transceiver=FRAME, sw_filter=sw_filter) == line


@settings(max_examples=60, deadline=None)
@given(st.floats(-7000.0, 7000.0), st.floats(-7000.0, 7000.0), st.sampled_from(["U", "R"]))
def test_psimssb_utm_and_radians_round_trip(north: float, east: float, system: str) -> None:
    frame = FRAME_32N
    lat, lon = frame.to_geodetic(north, east)
    fix = make_fix(lat, lon)
    line = encode_psimssb(fix, transceiver=frame, coordinate_system=system, utm_zone=UTM_32N)
    back = parse_psimssb(line.rstrip(b"\r\n"), "sim", 0.0, transceiver=frame, utm_zone=UTM_32N)
    n2, e2 = frame.to_local(back.latitude_deg, back.longitude_deg)
    assert math.hypot(n2 - north, e2 - east) < 1e-3
    assert (
        encode_psimssb(back, transceiver=frame, coordinate_system=system, utm_zone=UTM_32N) == line
    )


# --- fuzzing --------------------------------------------------------------------------------------

FUZZ_CODEC = UsblCodec("fuzz", transceiver=TRANSCEIVER, utm_zone="16N")
CORPUS = b"".join((DATA / n).read_bytes() + b"\r\n" for n in sorted(CAPTURES))


def _check_stream(data: bytes, cuts: list[int]) -> None:
    FUZZ_CODEC.flush(0.0)  # start clean (the codec is shared: building one costs ~30 ms)
    out: list[object] = []
    pos = 0
    for n in cuts:
        out += FUZZ_CODEC.feed(data[pos : pos + n], 1.0)
        pos += n
    out += FUZZ_CODEC.feed(data[pos:], 1.0)
    out += FUZZ_CODEC.flush(2.0)
    for item in out:
        assert isinstance(item, UsblFix | Rejection)
        if isinstance(item, Rejection):
            assert isinstance(item.reason, RejectReason) and item.raw


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(1, 64), max_size=20))
def test_fuzz_random_bytes(data: bytes, cuts: list[int]) -> None:
    _check_stream(data, cuts)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, len(CORPUS) - 1),
            st.integers(0, 255),
            st.sampled_from(["flip", "insert", "delete"]),
        ),
        max_size=12,
    ),
    st.lists(st.integers(1, 80), max_size=30),
)
def test_fuzz_mutated_captures(edits: list[tuple[int, int, str]], cuts: list[int]) -> None:
    data = bytearray(CORPUS)
    for pos, value, op in edits:
        pos = min(pos, len(data) - 1)
        if op == "flip":
            data[pos] = value
        elif op == "insert":
            data.insert(pos, value)
        elif len(data) > 1:
            del data[pos]
    _check_stream(bytes(data), cuts)


FIELD_TEXT = st.sampled_from(
    [
        "",
        "A",
        "V",
        "C",
        "P",
        "U",
        "R",
        "H",
        "N",
        "E",
        "M",
        "F",
        "T",
        "NRy",
        "nan",
        "-inf",
        "0",
        "-61.300",
        "39.017",
        "180554.432",
        "235960.999",
        "1e5",
        "9" * 20,
        "0.5",
        "3.2",
        "-1.6",
        "500000",
        "6600000",
        " ",
        ".",
    ]
) | st.text(alphabet="0123456789.-+eE ", max_size=10)


@settings(max_examples=250, deadline=None)
@given(
    st.sampled_from(["PSONLLD", "PSIMSSB"]),
    st.lists(FIELD_TEXT, max_size=16),
    st.sampled_from([None, FRAME]),
)
def test_fuzz_fields_with_valid_checksums(
    address: str, fields: list[str], frame: LocalFrame | None
) -> None:
    """Sentences that pass the checksum reach every field check: only ParseErrors come out."""
    line = sentence(",".join([address, *fields]))
    try:
        if address == "PSONLLD":
            fix = parse_psonlld(line, "fuzz", 0.0)
        else:
            fix = parse_psimssb(line, "fuzz", 0.0, transceiver=frame, utm_zone=UTM_32N)
    except ParseError:
        return
    assert -90.0 <= fix.latitude_deg <= 90.0 and -180.0 <= fix.longitude_deg <= 180.0
    assert all(math.isfinite(v) for v in (fix.depth_m or 0.0, fix.horizontal_accuracy_m or 0.0))
