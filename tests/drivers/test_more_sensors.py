"""Water Linked DVL (TCP JSON, serial wrz), Nortek PNORBT7/9, Teledyne PD6, Water Linked UGPS:
captures good and corrupt, byte-exact frames, round trips, fuzzing (only frames/rejections)."""

from __future__ import annotations

import math
import random
import typing

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs import nortek_dvl, pd6, wl_dvl_json, wl_dvl_serial, wl_ugps
from drivers.codecs.dvl_common import rotation_option
from drivers.codecs.registry import codec_greeting, make_codec
from drivers.errors import ConfigError
from drivers.frames import (
    DvlBeam,
    DvlBeams,
    DvlDeadReckoning,
    DvlFrame,
    Frame,
    Rejection,
    UsblFix,
    frame_kind,
    to_record,
)
from drivers.geodesy import GeoPoint, LocalFrame

from support import DATA

VECTORS = DATA / "testvectors"


def decode(codec_name: str, data: bytes, chunk: int | None = None, **opts: object) -> list:
    codec = make_codec(codec_name, "s", dict(opts))
    out: list = []
    step = chunk or max(1, len(data))
    for i in range(0, len(data), step):
        out += codec.feed(data[i : i + step], 1.0 + i * 1e-6)
    out += codec.flush(9.0)
    return out


def summary(items: list) -> list[str]:
    return [i.reason.value if isinstance(i, Rejection) else frame_kind(i) for i in items]


CAPTURES = [
    (
        "wl_dvl/tcp_good.jsonl",
        "wl_dvl_json",
        ["dvl", "dvl_beams", "dvl_dead_reckoning"] + ["dvl", "dvl_beams"] * 2 + ["response"] * 2,
    ),
    ("wl_dvl/tcp_no_bottom_lock.jsonl", "wl_dvl_json", ["dvl", "dvl_beams"] * 2),
    ("wl_dvl/tcp_not_json.jsonl", "wl_dvl_json", ["malformed", "malformed", "dvl", "dvl_beams"]),
    ("wl_dvl/tcp_nan.jsonl", "wl_dvl_json", ["not_finite", "dvl", "dvl_beams"]),
    ("wl_dvl/tcp_missing_key.jsonl", "wl_dvl_json", ["truncated", "dvl", "dvl_beams"]),
    ("wl_dvl/tcp_refused.jsonl", "wl_dvl_json", ["refused", "dvl", "dvl_beams"]),
    (
        "wl_dvl/tcp_unknown_type.jsonl",
        "wl_dvl_json",
        ["unsupported", "malformed", "dvl", "dvl_beams"],
    ),
    ("wl_dvl/tcp_oversize.jsonl", "wl_dvl_json", ["oversize", "dvl", "dvl_beams"]),
    ("wl_dvl/tcp_truncated_at_end.jsonl", "wl_dvl_json", ["dvl", "dvl_beams", "truncated"]),
    (
        "wl_dvl/serial_good.txt",
        "wl_dvl_serial",
        ["dvl", "dvl", "dvl_dead_reckoning", "dvl_beams", "dvl", "dvl", "response"],
    ),
    ("wl_dvl/serial_bad_checksum.txt", "wl_dvl_serial", ["checksum", "dvl"]),
    ("wl_dvl/serial_truncated.txt", "wl_dvl_serial", ["truncated", "dvl", "truncated", "dvl"]),
    ("wl_dvl/serial_nan.txt", "wl_dvl_serial", ["not_finite", "dvl"]),
    ("wl_dvl/serial_refused.txt", "wl_dvl_serial", ["refused", "unsupported", "dvl"]),
    ("wl_dvl/serial_garbage.bin", "wl_dvl_serial", ["garbage", "dvl", "garbage", "dvl"]),
    ("nortek_dvl/good.txt", "nortek_dvl", ["dvl"] * 3),
    ("nortek_dvl/no_bottom_lock.txt", "nortek_dvl", ["dvl", "dvl"]),
    ("nortek_dvl/bad_checksum.txt", "nortek_dvl", ["checksum", "dvl"]),
    ("nortek_dvl/truncated.txt", "nortek_dvl", ["truncated", "dvl", "truncated", "dvl"]),
    ("nortek_dvl/other_sentences.txt", "nortek_dvl", ["unsupported", "garbage", "dvl"]),
    ("nortek_dvl/nan.txt", "nortek_dvl", ["not_finite", "dvl"]),
    ("pd6/good.txt", "pd6", ["dvl"] * 3),
    ("pd6/invalid_velocity.txt", "pd6", ["dvl", "dvl"]),
    ("pd6/garbage_and_unknown.txt", "pd6", ["garbage", "unsupported", "malformed", "dvl"]),
    ("pd6/truncated.txt", "pd6", ["truncated", "truncated", "dvl"]),
    ("pd6/missing_bd.txt", "pd6", ["dvl", "dvl"]),
    ("wl_ugps/good_polls.jsonl", "wl_ugps", ["usbl"] * 3),
    ("wl_ugps/http_500.jsonl", "wl_ugps", ["invalid", "usbl"]),
    ("wl_ugps/position_invalid.jsonl", "wl_ugps", ["no_fix", "usbl"]),
    ("wl_ugps/master_no_gps.jsonl", "wl_ugps", ["no_fix", "usbl"]),
    ("wl_ugps/not_an_envelope.jsonl", "wl_ugps", ["malformed", "malformed", "usbl"]),
    ("wl_ugps/nan_body.jsonl", "wl_ugps", ["not_finite", "usbl"]),
]


@pytest.mark.parametrize(("path", "codec", "expected"), CAPTURES, ids=[c[0] for c in CAPTURES])
@pytest.mark.parametrize("chunk", [None, 1, 7])
def test_captures_decode_and_corrupt_ones_are_rejected_with_reasons(
    path: str, codec: str, expected: list[str], chunk: int | None
) -> None:
    items = decode(codec, (DATA / path).read_bytes(), chunk)
    assert summary(items) == expected
    for item in items:
        if isinstance(item, Rejection):
            assert item.detail and item.raw
        else:
            to_record(item)  # every frame dumps as JSON


@pytest.mark.parametrize(
    ("path", "codec"),
    [(p, c) for p, c, _ in CAPTURES if "good" in p],
)
def test_good_captures_decode_byte_exactly(path: str, codec: str) -> None:
    data = (DATA / path).read_bytes()
    frames = [i for i in decode(codec, data) if not isinstance(i, Rejection)]
    lines = [ln.rstrip(b"\r") for ln in data.split(b"\n") if ln.strip()]
    raws = []
    for f in frames:
        if not raws or raws[-1] != f.raw:
            raws.append(f.raw)
    if codec == "pd6":  # one frame per ensemble of five records
        assert b"\r\n".join(raws).split(b"\r\n") == lines
    elif codec == "wl_ugps":  # a repeated solution is no new fix
        assert raws == lines[::2]
    else:
        assert raws == lines


def test_the_checked_wrz_example_decodes_and_re_encodes_byte_exactly() -> None:
    line = (VECTORS / "wrz.txt").read_bytes().strip()
    (frame,) = wl_dvl_serial.decode_sentence(line, "dvl", 1.0)
    assert frame.velocity_body_mps == (0.12, -0.4, 2.0) and frame.velocity_valid
    assert frame.altitude_m == 1.3 and frame.figure_of_merit_mps == 1.855
    assert frame.velocity_covariance_body_m2ps2 == (1e-07, 0, 1.4, 0, 1.2, 0, 0.2, 0, 1e9)
    assert frame.t_sensor_s == 7e-6
    again = wl_dvl_serial.encode_wrz(frame, time_of_transmission_us=14, time_ms=123.0, status=1)
    assert again.rstrip(b"\r\n") == line
    assert wl_dvl_serial.crc8_07(line.split(b"*")[0]) == 0x50


def test_recorded_lines_re_encode_byte_exactly() -> None:
    for line in (DATA / "wl_dvl/tcp_good.jsonl").read_bytes().splitlines():
        frames = wl_dvl_json.decode_report(line, "dvl", 1.0)
        if isinstance(frames[0], DvlFrame):
            import json

            obj = json.loads(line)
            again = wl_dvl_json.encode_velocity(
                frames[0],
                frames[1],  # type: ignore[arg-type]
                time_of_transmission_us=obj["time_of_transmission"],
                time_ms=obj["time"],
            )
            assert again.rstrip(b"\n") == line
    for line in (DATA / "nortek_dvl/good.txt").read_bytes().splitlines():
        f = nortek_dvl.decode_pnorbt(line, "dvl", 1.0)
        sentence = line[1:8].decode()
        assert nortek_dvl.encode_frame(f, sentence, dt1_s=0.011).rstrip(b"\r\n") == line
    data = (DATA / "pd6/good.txt").read_bytes()
    frames = [i for i in decode("pd6", data) if isinstance(i, DvlFrame)]
    assert b"".join(pd6.encode_ensemble(f) for f in frames) == data


def test_invalid_markers_give_frames_that_are_never_measurements() -> None:
    nl = decode("nortek_dvl", (DATA / "nortek_dvl/no_bottom_lock.txt").read_bytes())
    assert not nl[0].velocity_valid and not nl[0].bottom_lock and nl[0].altitude_m is None
    assert nl[0].figure_of_merit_mps is None and nl[1].velocity_valid
    p = decode("pd6", (DATA / "pd6/invalid_velocity.txt").read_bytes())
    assert not p[0].velocity_valid and p[1].velocity_valid and p[1].altitude_m == 4.21
    w = decode("wl_dvl_json", (DATA / "wl_dvl/tcp_no_bottom_lock.jsonl").read_bytes())
    assert not w[0].velocity_valid and w[0].altitude_m is None
    assert w[1].beams[0].distance_m == -1.0


def test_time_of_validity_and_axes() -> None:
    w = decode("wl_dvl_json", (DATA / "wl_dvl/tcp_good.jsonl").read_bytes())
    assert w[0].t_sensor_s == pytest.approx(1765990000.0, abs=1e-6)
    assert w[2].t_sensor_s is None  # dead reckoning does not feed the clock
    n = decode("nortek_dvl", (DATA / "nortek_dvl/good.txt").read_bytes())
    assert n[0].t_sensor_s == pytest.approx(1765990000.011, abs=1e-4)  # ping time + dt1
    p = decode("pd6", (DATA / "pd6/good.txt").read_bytes())
    assert p[0].t_sensor_s == pytest.approx(12 * 3600 + 34 * 60 + 56.78)
    assert p[0].velocity_body_mps == pytest.approx((0.505, -0.034, 0.002))  # :BS -> FRD
    rot = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # DVL turned 90 deg
    r = decode("nortek_dvl", (DATA / "nortek_dvl/good.txt").read_bytes(), body_from_instrument=rot)
    assert r[0].velocity_body_mps == pytest.approx((0.0345, 0.5123, 0.0021))
    inst = decode("pd6", (DATA / "pd6/good.txt").read_bytes(), velocity_from="instrument")
    assert inst[0].velocity_body_mps == pytest.approx(p[0].velocity_body_mps)


def test_ugps_fix_is_the_rotated_acoustic_offset_from_the_master() -> None:
    master = GeoPoint(59.9101, 10.7301)
    codec = make_codec("wl_ugps", "u", {})
    items: list = []
    for k, line in enumerate((DATA / "wl_ugps/good_polls.jsonl").read_bytes().splitlines(True)):
        items += codec.feed(line, 5000.1 + 0.25 * k)  # each answer arrives after its request
    assert codec.repeats == 3  # type: ignore[union-attr]
    fix = items[0]
    assert isinstance(fix, UsblFix)
    n, e = LocalFrame(master).to_local(fix.latitude_deg, fix.longitude_deg)
    assert (n, e) == pytest.approx(LocalFrame(master).to_local(59.9103, 10.7304), abs=2e-3)
    assert fix.depth_m == 11.5 and fix.horizontal_accuracy_m == 0.65
    # New solutions are valid between the previous poll and theirs.
    assert [f.t_valid_s for f in items] == [5000.0, 5000.375, 5000.875]


def test_startup_commands_are_the_configured_ones() -> None:
    opts = {
        "set_config": {"speed_of_sound": 1475.0, "range_mode": "auto"},
        "reset_dead_reckoning_on_connect": True,
    }
    g = codec_greeting("wl_dvl_json", "dvl", opts)
    assert g == (
        b'{"command": "set_config", "parameters": {"speed_of_sound": 1475.0, "range_mode": "auto"}}\n'
        b'{"command": "reset_dead_reckoning"}\n'
    )
    assert codec_greeting(
        "wl_dvl_serial", "dvl", {"reset_dead_reckoning_on_connect": True}
    ).startswith(b"wcr*")
    assert codec_greeting("nortek_dvl", "dvl", {}) == b""


@pytest.mark.parametrize(
    ("codec", "opts", "needle"),
    [
        ("wl_dvl_json", {"set_config": {"speed_of_sond": 1500}}, "speed_of_sond"),
        ("wl_dvl_json", {"set_config": {"acoustic_enabled": 1}}, "wrong type"),
        ("wl_dvl_json", {"reset": True}, "unknown option"),
        ("nortek_dvl", {"body_from_instrument": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "reflection"),
        ("pd6", {"velocity_from": "earth"}, "velocity_from"),
        ("wl_ugps", {"beacon": ""}, "beacon"),
    ],
)
def test_config_typos_are_errors_naming_the_key(codec: str, opts: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        make_codec(codec, "s", opts)


def test_rotation_option_checks_orthonormality() -> None:
    with pytest.raises(ConfigError, match="not a rotation"):
        rotation_option("x", [[1, 0, 0], [0, 2, 0], [0, 0, 1]])
    with pytest.raises(ConfigError, match="3 rows"):
        rotation_option("x", [1, 2, 3])


# --- round trips (hypothesis) ----------------------------------------------------------------
def _q(lo: float, hi: float, step: float) -> st.SearchStrategy[float]:
    return st.integers(round(lo / step), round(hi / step)).map(lambda i: round(i * step, 10))


@settings(max_examples=150, deadline=None)
@given(
    v=st.tuples(_q(-5, 5, 0.001), _q(-5, 5, 0.001), _q(-5, 5, 0.001)),
    valid=st.booleans(),
    alt=st.one_of(st.none(), _q(0, 100, 0.01)),
    fom=_q(0, 10, 0.001),
    tov=st.integers(0, 2**52),
)
def test_wrz_round_trip(v: tuple, valid: bool, alt: float | None, fom: float, tov: int) -> None:
    f = DvlFrame(
        "dvl",
        1.0,
        v,
        valid,
        valid,
        alt,
        fom,
        velocity_covariance_body_m2ps2=(0.0,) * 9,
        t_sensor_s=tov / 1e6,
    )
    raw = wl_dvl_serial.encode_wrz(f)
    (g,) = wl_dvl_serial.decode_sentence(raw.rstrip(b"\r\n"), "dvl", 1.0)
    assert g == DvlFrame(
        "dvl",
        1.0,
        v,
        valid,
        valid,
        alt,
        fom,
        velocity_covariance_body_m2ps2=(0.0,) * 9,
        t_sensor_s=tov / 1e6,
        raw=raw.rstrip(b"\r\n"),
    )


finite = st.floats(-1e6, 1e6, allow_nan=False)
velocity = st.floats(-10, 10)  # the plausible domain (drivers/codecs/dvl_common.DVL_LIMITS)


@settings(max_examples=150, deadline=None)
@given(
    v=st.tuples(velocity, velocity, velocity),
    valid=st.booleans(),
    alt=st.one_of(st.none(), st.floats(0, 200)),
    fom=st.floats(0, 10),
    cov=st.tuples(*[finite] * 9),
    tov=st.integers(0, 2**52),
    beams=st.lists(
        st.tuples(st.integers(0, 3), finite, finite, finite, finite, st.booleans()), max_size=4
    ),
)
def test_json_velocity_round_trip(v, valid, alt, fom, cov, tov, beams) -> None:  # type: ignore[no-untyped-def]
    f = DvlFrame(
        "dvl",
        1.0,
        v,
        valid,
        valid,
        alt,
        fom,
        velocity_covariance_body_m2ps2=cov,
        t_sensor_s=tov / 1e6,
    )
    b = DvlBeams("dvl", 1.0, tuple(DvlBeam(*x) for x in beams))
    raw = wl_dvl_json.encode_velocity(f, b).rstrip(b"\n")
    g, h = wl_dvl_json.decode_report(raw, "dvl", 1.0)
    assert g == DvlFrame(
        "dvl",
        1.0,
        v,
        valid,
        valid,
        alt,
        fom,
        velocity_covariance_body_m2ps2=cov,
        t_sensor_s=tov / 1e6,
        raw=raw,
    )
    assert h == DvlBeams("dvl", 1.0, b.beams, raw=raw)


@settings(max_examples=100, deadline=None)
@given(
    pos=st.tuples(finite, finite, finite),
    std=st.one_of(st.none(), st.floats(0, 100)),
    yaw=st.floats(-3, 3),
)
def test_json_dead_reckoning_round_trip(pos, std, yaw) -> None:  # type: ignore[no-untyped-def]
    f = DvlDeadReckoning("dvl", 1.0, pos, std, 0.0, 0.0, yaw, True)
    raw = wl_dvl_json.encode_position(f).rstrip(b"\n")
    (g,) = wl_dvl_json.decode_report(raw, "dvl", 1.0)
    assert isinstance(g, DvlDeadReckoning)
    assert g.position_ned_m == pos and g.position_std_m == std and g.yaw_rad == pytest.approx(yaw)


@settings(max_examples=150, deadline=None)
@given(
    v=st.tuples(_q(-10, 10, 0.0001), _q(-10, 10, 0.0001), _q(-10, 10, 0.0001)),
    alt=_q(0.01, 200, 0.01),
    fom=_q(0, 9.99, 0.01),
    t=_q(1e9, 2e9, 0.0001),
    nine=st.booleans(),
)
def test_pnorbt_round_trip(v: tuple, alt: float, fom: float, t: float, nine: bool) -> None:
    f = DvlFrame("dvl", 1.0, v, True, True, alt, fom, t_sensor_s=t)
    raw = nortek_dvl.encode_frame(f, "PNORBT9" if nine else "PNORBT7").rstrip(b"\r\n")
    g = nortek_dvl.decode_pnorbt(raw, "dvl", 1.0)
    assert g.velocity_body_mps == v and g.altitude_m == pytest.approx(alt)
    assert g.figure_of_merit_mps == fom and g.t_sensor_s == pytest.approx(t, abs=1e-6)


@settings(max_examples=150, deadline=None)
@given(
    v=st.tuples(_q(-10, 10, 0.001), _q(-10, 10, 0.001), _q(-10, 10, 0.001)),
    alt=_q(0.01, 999, 0.01),
    fom=_q(0.001, 30, 0.001),
    t=_q(0, 86399.99, 0.01),
)
def test_pd6_round_trip(v: tuple, alt: float, fom: float, t: float) -> None:
    f = DvlFrame("dvl", 1.0, v, True, True, alt, fom, t_sensor_s=t)
    (g,) = [i for i in decode("pd6", pd6.encode_ensemble(f)) if isinstance(i, DvlFrame)]
    assert g.velocity_body_mps == pytest.approx(v) and g.altitude_m == pytest.approx(alt)
    assert g.figure_of_merit_mps == pytest.approx(fom) and g.t_sensor_s == pytest.approx(t)


@settings(max_examples=100, deadline=None)
@given(
    north=st.floats(-800, 800),
    east=st.floats(-800, 800),
    heading=st.floats(0, 359.9),
    depth=st.floats(0, 300),
    std=st.floats(0.01, 20),
)
def test_ugps_round_trip(
    north: float, east: float, heading: float, depth: float, std: float
) -> None:
    master = GeoPoint(43.1, -70.7)
    lat, lon = LocalFrame(master).to_geodetic(north, east)
    fix = UsblFix("u", 2.0, lat, lon, depth, std, "locator")
    ms = {"lat": 43.1, "lon": -70.7, "orientation": heading}
    (g,) = decode(
        "wl_ugps", wl_ugps.encode_poll(1.0, wl_ugps.acoustic_for(fix, master, heading), ms)
    )
    n2, e2 = LocalFrame(master).to_local(g.latitude_deg, g.longitude_deg)
    assert n2 == pytest.approx(north, abs=2e-3) and e2 == pytest.approx(east, abs=2e-3)
    assert g.depth_m == pytest.approx(depth, abs=1e-3) and g.horizontal_accuracy_m == pytest.approx(
        std, abs=1e-3
    )


# --- fuzzing: nothing escapes but frames and rejections --------------------------------------
SEEDS = {
    "wl_dvl_json": (DATA / "wl_dvl/tcp_good.jsonl").read_bytes(),
    "wl_dvl_serial": (DATA / "wl_dvl/serial_good.txt").read_bytes(),
    "nortek_dvl": (DATA / "nortek_dvl/good.txt").read_bytes(),
    "pd6": (DATA / "pd6/good.txt").read_bytes(),
    "wl_ugps": (DATA / "wl_ugps/good_polls.jsonl").read_bytes(),
}


def _only_frames(items: list) -> None:
    for i in items:
        assert isinstance(i, (Rejection, *typing.get_args(Frame))), type(i)


@pytest.mark.parametrize("codec", sorted(SEEDS))
@settings(max_examples=120, deadline=None)
@given(data=st.binary(max_size=600), chunk=st.integers(1, 64))
def test_fuzz_random_bytes(codec: str, data: bytes, chunk: int) -> None:
    _only_frames(decode(codec, data, chunk))


@pytest.mark.parametrize("codec", sorted(SEEDS))
@settings(max_examples=120, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), flips=st.integers(1, 12))
def test_fuzz_mutated_captures(codec: str, seed: int, flips: int) -> None:
    rnd = random.Random(seed)
    data = bytearray(SEEDS[codec])
    for _ in range(flips):
        i = rnd.randrange(len(data))
        op = rnd.random()
        if op < 0.4:
            data[i] = rnd.randrange(256)
        elif op < 0.7:
            del data[i]
        else:
            data[i:i] = rnd.choice([b"NaN", b"-1e999", b"*", b",", b"\n", b"{", b"]", b":BS,"])
    items = decode(codec, bytes(data), rnd.randint(1, 80))
    _only_frames(items)
    for i in items:
        if isinstance(i, DvlFrame) and i.velocity_valid:
            assert all(math.isfinite(c) for c in i.velocity_body_mps)
