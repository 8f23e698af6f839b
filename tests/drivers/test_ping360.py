"""Ping360 codec: the checked example, corrupt captures, resync, round trips and fuzzing."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.codecs.base import ByteCodec
from drivers.codecs.ping360 import (
    MAX_PAYLOAD_BYTES,
    Ping360Codec,
    decode_message,
    encode_device_data,
)
from drivers.codecs.registry import make_codec
from drivers.errors import (
    ChecksumError,
    ConfigError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import Rejection, RejectReason, SonarPing

from support import DATA as TESTS_DATA

DATA = TESTS_DATA / "ping360"
EXAMPLE = bytes.fromhex(
    (TESTS_DATA / "testvectors" / "ping360.hex").read_text()
)
FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])

Out = SonarPing | Rejection


def run(data: bytes, chunks: list[int] | None = None, **kw: int) -> list[Out]:
    """Feed ``data`` (split at ``chunks`` offsets if given), then flush; all at t = 0."""
    codec = Ping360Codec("sonar", **kw)
    cuts = sorted({c for c in (chunks or []) if 0 < c < len(data)})
    out: list[Out] = []
    prev = 0
    for c in [*cuts, len(data)]:
        out.extend(codec.feed(data[prev:c], 0.0))
        prev = c
    out.extend(codec.flush(0.0))
    return out


def kinds(out: list[Out]) -> list[str]:
    return [o.reason.value if isinstance(o, Rejection) else "ping" for o in out]


def pack(mid: int, payload: bytes, src: int = 0, dst: int = 0) -> bytes:
    """Frame a payload by hand (independent of the encoder under test)."""
    body = b"BR" + struct.pack("<HHBB", len(payload), mid, src, dst) + payload
    return body + struct.pack("<H", sum(body) & 0xFFFF)


def device_data_payload(
    angle: int, samples: bytes, mode: int = 1, gain: int = 0, tx_us: int = 32, period: int = 80,
    khz: int = 740,
) -> bytes:  # fmt: skip
    return struct.pack("<BBHHHHHH", mode, gain, angle, tx_us, period, khz, len(samples),
                       len(samples)) + samples  # fmt: skip


# -- the checked example ------------------------------------------------------------------------
def test_checked_example_decodes_every_field() -> None:
    p = decode_message(EXAMPLE, "sonar", 12.5)
    assert p.source == "sonar"
    assert p.t_host_s == p.t_valid_s == 12.5
    assert p.t_sensor_s is None
    assert p.mode == 1
    assert p.gain_setting == 0
    assert p.angle_rad == pytest.approx(100 * 2 * math.pi / 400)  # 100 grad = 90 deg
    assert p.transmit_duration_s == pytest.approx(32e-6)
    assert p.sample_period_s == pytest.approx(80 * 25e-9)  # 2 us
    assert p.transmit_frequency_hz == pytest.approx(740e3)
    assert p.intensities == bytes([0x00, 0x0A, 0xC8, 0x05])
    assert p.raw == EXAMPLE


def test_checked_example_reencodes_byte_for_byte() -> None:
    assert encode_device_data(decode_message(EXAMPLE, "s", 0.0), 0, 0) == EXAMPLE
    assert (DATA / "device_data_example.bin").read_bytes() == EXAMPLE


def test_auto_device_data_decodes_to_a_ping() -> None:
    (p,) = run((DATA / "auto_device_data.bin").read_bytes())
    assert isinstance(p, SonarPing)
    assert p.angle_rad == pytest.approx(399 * 2 * math.pi / 400)
    assert p.gain_setting == 2
    assert p.transmit_duration_s == pytest.approx(80e-6)
    assert p.sample_period_s == pytest.approx(4e-6)
    assert p.transmit_frequency_hz == pytest.approx(750e3)
    assert p.intensities == bytes([3, 9, 40, 200, 120, 30, 7, 2])


# -- corrupt captures --------------------------------------------------------------------------
CAPTURES = {
    "device_data_example.bin": ["ping"],
    "bad_checksum.bin": ["checksum", "ping"],
    "truncated.bin": ["truncated", "ping"],
    "truncated_at_end.bin": ["ping", "truncated"],
    "garbage.bin": ["garbage", "ping"],
    "garbage_with_false_sync.bin": ["garbage", "ping"],  # one garbage run: noise + cut message
    "oversize_length.bin": ["oversize", "ping"],
    "unknown_message_id.bin": ["unsupported", "ping"],
    "nack.bin": ["unsupported", "ping"],
    "ack.bin": ["unsupported", "ping"],
    "no_samples.bin": ["invalid", "ping"],
    "auto_device_data.bin": ["ping"],
}


@pytest.mark.parametrize("name", sorted(CAPTURES))
def test_capture_rejections_and_next_good_message(name: str) -> None:
    data = (DATA / name).read_bytes()
    out = run(data)
    assert kinds(out) == CAPTURES[name]
    assert b"".join(o.raw for o in out) == data  # every byte accounted for, in order
    for p in out:  # recorded device_data bytes re-encode exactly
        if isinstance(p, SonarPing) and p.raw[4:6] == b"\xfc\x08":
            assert encode_device_data(p, p.raw[6], p.raw[7]) == p.raw
    if name not in ("auto_device_data.bin", "truncated_at_end.bin"):
        last = out[-1]
        assert isinstance(last, SonarPing) and last.raw == EXAMPLE


@pytest.mark.parametrize("name", sorted(CAPTURES))
def test_byte_by_byte_equals_whole_buffer(name: str) -> None:
    data = (DATA / name).read_bytes()
    assert run(data, list(range(len(data)))) == run(data)


def test_good_message_decodes_before_flush_after_each_corruption() -> None:
    # The following message must come out of feed() itself, not only at end of stream.
    for name, want in CAPTURES.items():
        if name in ("truncated_at_end.bin", "auto_device_data.bin"):
            continue
        codec = Ping360Codec("sonar")
        out = list(codec.feed((DATA / name).read_bytes(), 1.0))
        assert kinds(out) == want, name


def test_rejection_details_name_the_problem() -> None:
    (nack, _) = run((DATA / "nack.bin").read_bytes())
    assert isinstance(nack, Rejection)
    assert "nack" in nack.detail and "2601" in nack.detail and "angle out of range" in nack.detail
    (unk, _) = run((DATA / "unknown_message_id.bin").read_bytes())
    assert isinstance(unk, Rejection) and "9999" in unk.detail


def test_counts_frames_and_rejections() -> None:
    codec = Ping360Codec("sonar")
    for name in ("bad_checksum.bin", "nack.bin", "ack.bin", "garbage.bin"):
        list(codec.feed((DATA / name).read_bytes(), 0.0))
    list(codec.flush(0.0))
    assert codec.counts == {"frames": 4, "checksum": 1, "unsupported": 2, "garbage": 1}


def test_oversize_cap_is_configurable() -> None:
    big = pack(2300, device_data_payload(10, bytes(range(200))))
    assert kinds(run(big)) == ["ping"]
    out = run(big, max_payload_bytes=100)
    assert kinds(out)[0] == "oversize"
    assert not any(isinstance(o, SonarPing) for o in out)


def test_oversize_header_holding_a_sync_resyncs_inside_it() -> None:
    # payload_length bytes spell "BR": the real message starts at byte 2 of the bad header.
    data = b"BR" + EXAMPLE
    assert kinds(run(data)) == ["oversize", "ping"]
    assert run(data)[0].raw == b"BR"


# -- single-message decode errors ----------------------------------------------------------------
def _with_checksum(body: bytes) -> bytes:
    return body + struct.pack("<H", sum(body) & 0xFFFF)


@pytest.mark.parametrize(
    ("raw", "error", "reason"),
    [
        (EXAMPLE[:9], TruncatedError, "truncated"),
        (EXAMPLE[:-1], TruncatedError, "truncated"),
        (b"XR" + EXAMPLE[2:], ParseError, "garbage"),
        (b"BR\xff\xff" + EXAMPLE[4:], ParseError, "oversize"),
        (EXAMPLE + b"\x00", ParseError, "malformed"),
        (EXAMPLE[:-2] + b"\x00\x00", ChecksumError, "checksum"),
        (pack(5, b"\x01\x02\x03\x04"), UnsupportedError, "unsupported"),
        (pack(2300, device_data_payload(10, b"")), InvalidMeasurementError, "invalid"),
        (pack(2300, device_data_payload(400, b"\x01")), ParseError, "malformed"),
        (pack(2300, device_data_payload(10, b"\x01", period=0)), ParseError, "malformed"),
        (pack(2300, device_data_payload(10, b"\x01\x02")[:-1]), ParseError, "malformed"),
        (pack(2300, b"\x01\x02\x03"), ParseError, "malformed"),
        (
            _with_checksum(EXAMPLE[:18] + b"\x03\x00" + EXAMPLE[20:-2]),  # number_of_samples 3
            ParseError,
            "malformed",
        ),
    ],
)
def test_decode_message_raises_the_right_error(
    raw: bytes, error: type[ParseError], reason: str
) -> None:
    with pytest.raises(error) as info:
        decode_message(raw, "s", 0.0)
    assert info.value.reason == reason
    assert info.value.raw == raw


# -- encode --------------------------------------------------------------------------------------
def _ping(**kw: object) -> SonarPing:
    base: dict[str, object] = dict(
        source="s",
        t_host_s=0.0,
        angle_rad=0.5,
        gain_setting=1,
        mode=1,
        transmit_duration_s=50e-6,
        sample_period_s=4e-6,
        transmit_frequency_hz=750e3,
        intensities=b"\x01\x02",
    )
    base.update(kw)
    return SonarPing(**base)  # type: ignore[arg-type]


def test_encode_wraps_angle_and_uses_device_ids() -> None:
    raw = encode_device_data(_ping(angle_rad=-math.pi / 2), src_device_id=7, dst_device_id=9)
    assert raw[6:8] == b"\x07\x09"
    assert decode_message(raw, "s", 0.0).angle_rad == pytest.approx(1.5 * math.pi)


@pytest.mark.parametrize(
    "kw",
    [
        {"sample_period_s": 1.0},
        {"sample_period_s": 5e-9},
        {"transmit_duration_s": -1e-3},
        {"angle_rad": math.nan},
        {"gain_setting": 256},
        {"intensities": bytes(70000)},
    ],
)
def test_encode_refuses_values_that_do_not_fit(kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        encode_device_data(_ping(**kw))


# -- options and registry ------------------------------------------------------------------------
def test_from_options_and_registry() -> None:
    codec = make_codec("ping360", "sonar", {"max_payload_bytes": 2048})
    assert isinstance(codec, Ping360Codec) and isinstance(codec, ByteCodec)
    assert codec.max_payload_bytes == 2048
    assert Ping360Codec.from_options("s", {}).max_payload_bytes == MAX_PAYLOAD_BYTES
    with pytest.raises(ConfigError, match="baud"):
        Ping360Codec.from_options("s", {"baud": 115200})
    for bad in ("big", 0, 70000, True):
        with pytest.raises(ConfigError):
            Ping360Codec.from_options("s", {"max_payload_bytes": bad})


# -- property tests ------------------------------------------------------------------------------
u8 = st.integers(0, 255)
u16 = st.integers(0, 0xFFFF)


@FUZZ
@given(
    fields=st.tuples(st.integers(0, 399), u8, u8, u16, st.integers(1, 0xFFFF), u16),
    samples=st.binary(min_size=1, max_size=300),
    ids=st.tuples(u8, u8),
)
def test_recorded_bytes_reencode_exactly(
    fields: tuple[int, int, int, int, int, int], samples: bytes, ids: tuple[int, int]
) -> None:
    angle, mode, gain, tx_us, period, khz = fields
    raw = pack(2300, device_data_payload(angle, samples, mode, gain, tx_us, period, khz), *ids)
    assert encode_device_data(decode_message(raw, "s", 0.0), *ids) == raw


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@FUZZ
@given(
    angle=st.floats(-20.0, 20.0),
    period=st.floats(25e-9, 0xFFFF * 25e-9),
    tx=st.floats(0.0, 0xFFFF * 1e-6),
    hz=st.floats(0.0, 0xFFFF * 1e3),
    samples=st.binary(min_size=1, max_size=1200),
)
def test_decode_encode_round_trip_within_resolution(
    angle: float, period: float, tx: float, hz: float, samples: bytes
) -> None:
    ping = _ping(
        angle_rad=angle,
        sample_period_s=period,
        transmit_duration_s=tx,
        transmit_frequency_hz=hz,
        intensities=samples,
    )
    back = decode_message(encode_device_data(ping), "s", 0.0)
    assert _angle_diff(back.angle_rad, angle) <= math.pi / 400 + 1e-12
    assert 0.0 <= back.angle_rad < 2 * math.pi
    assert abs(back.sample_period_s - period) <= 12.5e-9 + 1e-15
    assert abs(back.transmit_duration_s - tx) <= 0.5e-6 + 1e-12
    assert abs(back.transmit_frequency_hz - hz) <= 500.0 + 1e-6
    assert (back.intensities, back.mode, back.gain_setting) == (samples, ping.mode, 1)


@FUZZ
@given(st.binary(max_size=400))
def test_decode_message_fuzz_raises_only_parse_errors(data: bytes) -> None:
    with contextlib.suppress(ParseError):
        decode_message(data, "s", 0.0)


def _good_messages() -> st.SearchStrategy[list[bytes]]:
    msg = st.builds(
        lambda a, s: pack(2300, device_data_payload(a, s), 2, 0),
        st.integers(0, 399),
        st.binary(min_size=1, max_size=60),
    )
    other = st.sampled_from([pack(1, b"\x29\x0a"), pack(3, b"hello\0"), EXAMPLE])
    return st.lists(st.one_of(msg, other), min_size=1, max_size=6)


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(b"".join(draw(_good_messages())))
    for _ in range(draw(st.integers(0, 6))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "sync"]))
        i = draw(st.integers(0, len(data)))
        if op == "flip" and i < len(data):
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[i : i + draw(st.integers(1, 12))]
        else:
            data[i:i] = b"BR" + draw(st.binary(max_size=6))
    return bytes(data)


def _check_stream(data: bytes, cuts: list[int]) -> list[Out]:
    whole = run(data)
    assert all(isinstance(o, SonarPing | Rejection) for o in whole)
    assert b"".join(o.raw for o in whole) == data  # nothing lost, nothing invented
    assert run(data, cuts) == whole  # chunking does not matter
    return whole


@FUZZ
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=30))
def test_fuzz_random_stream_in_random_chunks(data: bytes, cuts: list[int]) -> None:
    _check_stream(data, cuts)


@FUZZ
@given(mutated(), st.lists(st.integers(0, 600), max_size=30))
def test_fuzz_mutated_stream_in_random_chunks(data: bytes, cuts: list[int]) -> None:
    _check_stream(data, cuts)


@settings(FUZZ, derandomize=True)  # a false sync can match its 16-bit checksum by chance
@given(
    st.lists(st.one_of(st.binary(max_size=12), st.just(b"BR")), max_size=8).map(b"".join),
    _good_messages(),
    st.lists(st.integers(0, 800), max_size=20),
)
def test_fuzz_good_messages_after_garbage_are_never_lost(
    junk: bytes, good: list[bytes], cuts: list[int]
) -> None:
    out = _check_stream(junk + b"".join(good), cuts)
    tail = out[len(out) - len(good) :]
    assert [o.raw for o in tail] == good
    assert all(isinstance(o, SonarPing) or o.reason is RejectReason.UNSUPPORTED for o in tail)
