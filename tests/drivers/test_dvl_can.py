"""DVL-over-CAN codec (drivers/codecs/dvl_can.py): default DBC, pairing, captures, user DBC, bus."""

from __future__ import annotations

import dataclasses
import itertools
import math
import uuid
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codecs.base import CanCodec
from drivers.codecs.dvl_can import (
    DEFAULT_MAPPING,
    STANDARD_GRAVITY_MPS2,
    DvlCanCodec,
    DvlCanEncoder,
    default_dbc_path,
    load_dbc,
)
from drivers.codecs.dvl_can import LIMITS as DVL_LIMITS
from drivers.errors import ConfigError, ParseError
from drivers.frames import (
    CanFrame,
    DepthFrame,
    DvlFrame,
    Frame,
    Rejection,
    RejectReason,
    frame_bytes,
)

from support import DATA as TESTS_DATA
from support import ROOT

DATA = TESTS_DATA / "dvl_can"
USER_DBC = DATA / "user_gateway.dbc"
USER_MAPPING = {
    "velocity_x": "GW_BottomTrack.Vfwd",
    "velocity_y": "GW_BottomTrack.Vstbd",
    "velocity_z": "GW_BottomTrack.Vdown",
    "velocity_valid": "GW_BottomTrack.Ok",
    "bottom_lock": "GW_BottomTrack.Lock",
    "altitude": "GW_BottomTrack.Range",
    "pressure": "GW_Pressure.AbsPressure",
    "temperature": "GW_Pressure.WaterTemp",
}
PROTOCOLS_EXAMPLE = bytes.fromhex("780070FED0070651")

Out = Frame | Rejection


def read_log(path: Path) -> list[can.Message]:
    return list(can.CanutilsLogReader(path))


def run(codec: DvlCanCodec, msgs: Iterable[can.Message], t_end: float = 0.0) -> list[Out]:
    out: list[Out] = []
    for m in msgs:
        out.extend(codec.feed_message(m))
    out.extend(codec.flush(t_end))
    return out


def dvl(out: Iterable[Out]) -> list[DvlFrame]:
    return [o for o in out if isinstance(o, DvlFrame)]


def depth(out: Iterable[Out]) -> list[DepthFrame]:
    return [o for o in out if isinstance(o, DepthFrame)]


def reasons(out: Iterable[Out]) -> Counter[RejectReason]:
    return Counter(o.reason for o in out if isinstance(o, Rejection))


def sample(t: float = 1.0, counter: int = 0, vx: float = 0.5) -> DvlFrame:
    return DvlFrame(
        "dvl", t, (vx, -0.1, 0.02), True, True, 3.21, 0.004, counter=counter, t_sensor_s=42.5
    )


def sample_msgs(enc: DvlCanEncoder, counter: int, t: float = 1.0) -> list[can.Message]:
    return enc.encode_dvl(sample(t, counter), counter)


def msg(ident: int, data: bytes, t: float = 0.0, is_extended_id: bool = False) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=ident, data=data, is_extended_id=is_extended_id)


@pytest.fixture
def codec() -> DvlCanCodec:
    return DvlCanCodec("dvl")


@pytest.fixture(scope="module")
def enc() -> DvlCanEncoder:
    return DvlCanEncoder()


# -- default DBC --------------------------------------------------------------------------


def test_default_dbc_is_packaged_and_documented() -> None:
    db = load_dbc(None)
    assert default_dbc_path().is_file()
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"DVL_Velocity": 0x210, "DVL_Status": 0x211, "DVL_Time": 0x212, "Depth": 0x220}
    for m in db.messages:
        assert m.comment, m.name
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name}"
    doc = (ROOT / "docs" / "dvl_can.md").read_text()
    for m in db.messages:
        for s in m.signals:
            assert s.name in doc, s.name


def test_codec_satisfies_protocol(codec: DvlCanCodec) -> None:
    assert isinstance(codec, CanCodec)


@pytest.mark.parametrize(
    "content",
    [
        "this is not a DBC\n",
        'BO_ 12 X: 1 Y\n SG_ TooLong : 0|16@1+ (1,0) [0|0] "" Y\n',  # signal outside its frame
        "",
    ],
)
def test_load_dbc_bad_file_names_the_file(tmp_path: Path, content: str) -> None:
    bad = tmp_path / "broken_gateway.dbc"
    bad.write_text(content)
    with pytest.raises(ConfigError, match=r"broken_gateway\.dbc"):
        load_dbc(bad)
    with pytest.raises(ConfigError, match=r"no_such\.dbc"):
        load_dbc(tmp_path / "no_such.dbc")


def test_protocols_example_decodes_sensibly(codec: DvlCanCodec) -> None:
    """210#780070FED0070651 = the wrz example's velocity, counter 6, valid, bottom lock."""
    ml = codec.layout.by_key[(0x210, False)]
    raw = frame_bytes(msg(0x210, PROTOCOLS_EXAMPLE))
    v = ml.decode(PROTOCOLS_EXAMPLE, raw)
    assert v == {
        "velocity_x": pytest.approx(0.120),
        "velocity_y": pytest.approx(-0.400),
        "velocity_z": pytest.approx(2.000),
        "velocity_valid": 1.0,
        "bottom_lock": 1.0,
        "counter": 6.0,
    }
    out = run(codec, read_log(DATA / "good_protocols_example.log"))
    (f,) = out
    assert isinstance(f, DvlFrame)
    assert f.velocity_body_mps == pytest.approx((0.12, -0.4, 2.0))
    assert (f.velocity_valid, f.bottom_lock, f.counter) == (True, True, 6)
    assert f.altitude_m == pytest.approx(1.30) and f.figure_of_merit_mps == pytest.approx(1.855)
    assert f.t_sensor_s == pytest.approx(123.0)
    assert f.t_host_s == pytest.approx(1638191471.563417)
    # Re-encoding gives the same bytes except reserved bit 62, which the example sets.
    (again, *_) = DvlCanEncoder().encode_dvl(f, 6)
    assert bytes(again.data) == bytes.fromhex("780070FED0070611")


def test_default_stream(codec: DvlCanCodec) -> None:
    msgs = read_log(DATA / "good_default_stream.log")
    out = run(codec, msgs)
    assert reasons(out) == Counter()
    frames, depths = dvl(out), depth(out)
    assert len(frames) == 20 and len(depths) == 10
    assert [f.counter for f in frames] == [(10 + i) % 16 for i in range(20)]  # wraps 15 -> 0
    assert frames[0].velocity_body_mps == pytest.approx((0.5, -0.02, 0.0))
    assert frames[0].altitude_m == pytest.approx(4.0)
    assert frames[0].figure_of_merit_mps == pytest.approx(0.002)
    # Sample 6: the DVL says not valid; delivered as sent (zeros here), flagged.
    assert not frames[6].velocity_valid and frames[6].figure_of_merit_mps is None
    # Sample 13: velocity sent as the Invalid raw value: NaN, never zero.
    assert not frames[13].velocity_valid
    assert all(math.isnan(v) for v in frames[13].velocity_body_mps)
    # Sample 9: valid velocity without bottom lock, no altitude.
    assert frames[9].velocity_valid and not frames[9].bottom_lock
    assert frames[9].altitude_m is None
    # Time of validity is the sensor clock in seconds; it wraps at 2**32 ms.
    tov = [f.t_sensor_s for f in frames]
    assert tov[0] == pytest.approx(4294966.0) and tov[13] == pytest.approx(0.004)
    # t_host_s is the timestamp of the frame that completed the sample.
    by_id = {0x210: 0, 0x211: 1, 0x212: 2}
    last = [m.timestamp for m in msgs if m.arbitration_id in by_id][2::3]
    assert [f.t_host_s for f in frames] == last
    d = depths[0]
    assert d.depth_m == pytest.approx(10.0) and d.temperature_c == pytest.approx(12.5)
    assert d.pressure_pa == round(10.0 * 1025.0 * STANDARD_GRAVITY_MPS2 + 101325.0)


@pytest.mark.parametrize("name", ["good_default_stream.log", "good_protocols_example.log"])
def test_reencode_recorded_bytes(codec: DvlCanCodec, enc: DvlCanEncoder, name: str) -> None:
    """encode(decode(raw)) == raw on recorded frames (bar the example's reserved bit)."""
    out = run(codec, read_log(DATA / name))
    assert out
    for f in out:
        if isinstance(f, DvlFrame):
            assert f.counter is not None
            again = b"".join(frame_bytes(m) for m in enc.encode_dvl(f, f.counter))
            if name == "good_protocols_example.log":
                assert again[:11] == f.raw[:11] and again[11] == f.raw[11] & ~0x40
                assert again[12:] == f.raw[12:]
            else:
                assert again == f.raw
        elif isinstance(f, DepthFrame):
            assert frame_bytes(enc.encode_depth(f)) == f.raw


def as_message(f: CanFrame) -> can.Message:
    """A python-can Message of one of our frames (to send on a real bus)."""
    return can.Message(
        timestamp=f.timestamp,
        arbitration_id=f.arbitration_id,
        is_extended_id=f.is_extended_id,
        dlc=f.dlc,
        data=f.data,
        channel=f.channel,
    )


# -- pairing ------------------------------------------------------------------------------


@pytest.mark.parametrize("order", list(itertools.permutations(range(3))))
def test_pairing_in_any_order(enc: DvlCanEncoder, order: Sequence[int]) -> None:
    codec = DvlCanCodec("dvl")
    msgs = sample_msgs(enc, 3)
    outs = []
    for k, i in enumerate(order):
        msgs[i] = dataclasses.replace(msgs[i], timestamp=10.0 + k)
        outs.append(list(codec.feed_message(msgs[i])))
    assert outs[0] == [] and outs[1] == []
    (f,) = outs[2]
    assert isinstance(f, DvlFrame)
    assert f.counter == 3 and f.t_host_s == 12.0
    assert f.raw == b"".join(frame_bytes(m) for m in msgs)  # DBC order, not arrival order
    assert list(codec.flush(13.0)) == []


def test_counter_wrap_is_not_a_gap(enc: DvlCanEncoder, codec: DvlCanCodec) -> None:
    counters = [12, 13, 14, 15, 0, 1, 2]
    msgs = [m for i, c in enumerate(counters) for m in sample_msgs(enc, c, t=float(i))]
    out = run(codec, msgs)
    assert reasons(out) == Counter()
    assert [f.counter for f in dvl(out)] == counters


def test_counter_gap_counts_incomplete(enc: DvlCanEncoder, codec: DvlCanCodec) -> None:
    counters = [14, 15, 1, 2, 3]  # 0 never arrives
    msgs = [m for i, c in enumerate(counters) for m in sample_msgs(enc, c, t=float(i))]
    out = run(codec, msgs)
    assert reasons(out) == Counter({RejectReason.INCOMPLETE: 1})
    (rej,) = [o for o in out if isinstance(o, Rejection)]
    assert "sample 0" in rej.detail and rej.raw == b""
    assert [f.counter for f in dvl(out)] == counters


def test_large_gap_beyond_window_is_one_rejection(enc: DvlCanEncoder) -> None:
    codec = DvlCanCodec("dvl", max_pending=2)
    msgs = sample_msgs(enc, 0) + sample_msgs(enc, 8)
    out = run(codec, msgs)
    rej = [o for o in out if isinstance(o, Rejection)]
    # 1..6 fell out of the window at once, 7 was kept open and closed at flush.
    assert [r.reason for r in rej] == [RejectReason.INCOMPLETE] * 2
    assert "6 DVL sample(s) never seen" in rej[0].detail and "sample 7" in rej[1].detail
    assert len(dvl(out)) == 2


def test_incomplete_sample_reported_when_window_passes(enc: DvlCanEncoder) -> None:
    codec = DvlCanCodec("dvl", max_pending=3)
    first = sample_msgs(enc, 5)[:2]  # DVL_Time of sample 5 lost
    out: list[Out] = []
    for m in first:
        out += codec.feed_message(m)
    for c in (6, 7):
        for m in sample_msgs(enc, c):
            out += codec.feed_message(m)
    assert reasons(out) == Counter()  # still within the window: it could yet complete
    for m in sample_msgs(enc, 8):
        out += codec.feed_message(m)
    assert reasons(out) == Counter({RejectReason.INCOMPLETE: 1})
    rej = next(o for o in out if isinstance(o, Rejection))
    assert "missing DVL_Time" in rej.detail
    assert rej.raw == b"".join(frame_bytes(m) for m in first)
    assert len(dvl(out)) == 3


def test_flush_reports_open_sample(enc: DvlCanEncoder, codec: DvlCanCodec) -> None:
    out = run(codec, sample_msgs(enc, 9)[1:], t_end=99.0)
    (rej,) = out
    assert isinstance(rej, Rejection)
    assert rej.reason is RejectReason.INCOMPLETE and rej.t_host_s == 99.0
    # After flush the codec starts afresh: any counter opens a new sample.
    assert len(dvl(run(codec, sample_msgs(enc, 2)))) == 1


def test_neighbouring_samples_may_interleave(enc: DvlCanEncoder, codec: DvlCanCodec) -> None:
    a, b = sample_msgs(enc, 4, t=1.0), sample_msgs(enc, 5, t=2.0)
    out = run(codec, [a[0], a[1], b[0], b[2], a[2], b[1]])
    assert reasons(out) == Counter()
    assert [f.counter for f in dvl(out)] == [4, 5]


def test_duplicate_frames(enc: DvlCanEncoder, codec: DvlCanCodec) -> None:
    m = sample_msgs(enc, 1)
    changed = msg(0x211, b"\x01\x02\x03\x04\x01")
    out = run(codec, [m[0], m[1], m[1], changed, m[2], m[0]])
    assert reasons(out) == Counter({RejectReason.DUPLICATE: 3})
    (f,) = dvl(out)
    assert f.altitude_m == pytest.approx(3.21)  # the first DVL_Status is kept
    details = [o.detail for o in out if isinstance(o, Rejection)]
    assert "same data" in details[0] and "different data" in details[1]
    assert "already delivered" in details[2]


def test_late_frame_of_given_up_sample(enc: DvlCanEncoder) -> None:
    codec = DvlCanCodec("dvl", max_pending=1)
    a = sample_msgs(enc, 3)
    out = run(codec, [a[0], a[1], *sample_msgs(enc, 4), a[2]])
    assert [o.reason for o in out if isinstance(o, Rejection)] == [RejectReason.INCOMPLETE] * 2
    assert "late DVL_Time" in [o for o in out if isinstance(o, Rejection)][1].detail
    assert [f.counter for f in dvl(out)] == [4]


# -- corrupt captures ---------------------------------------------------------------------

CORRUPT = {
    # file: (rejection reasons, DVL frames, depth frames)
    "corrupt_unknown_id.log": ({RejectReason.UNKNOWN_ID: 2}, 20, 10),
    "corrupt_error_frame.log": ({RejectReason.ERROR_FRAME: 1}, 20, 10),
    "corrupt_remote_frame.log": ({RejectReason.UNSUPPORTED: 1}, 20, 10),
    "corrupt_bad_dlc.log": ({RejectReason.BAD_DLC: 2, RejectReason.INCOMPLETE: 1}, 19, 9),
    "corrupt_temperature_out_of_range.log": ({RejectReason.MALFORMED: 1}, 20, 9),
    "corrupt_depth_no_value.log": ({RejectReason.INVALID: 1}, 20, 9),
    "corrupt_duplicate_frame.log": ({RejectReason.DUPLICATE: 2}, 20, 10),
    "corrupt_counter_gap.log": ({RejectReason.INCOMPLETE: 1}, 19, 10),
    "corrupt_incomplete_sample.log": ({RejectReason.INCOMPLETE: 1}, 19, 10),
}


def test_every_corrupt_capture_is_listed() -> None:
    on_disk = {p.name for p in DATA.glob("corrupt_*.log")}
    assert on_disk == set(CORRUPT) | {"corrupt_user_not_finite.log"}


@pytest.mark.parametrize("name", sorted(CORRUPT))
def test_corrupt_capture(codec: DvlCanCodec, name: str) -> None:
    want, n_dvl, n_depth = CORRUPT[name]
    msgs = read_log(DATA / name)
    out = run(codec, msgs)
    assert reasons(out) == Counter(want)
    assert (len(dvl(out)), len(depth(out))) == (n_dvl, n_depth)
    # The stream goes on: the last sample of the capture is still delivered, and every
    # frame that is delivered matches the clean capture's frame with the same timestamp.
    clean = {
        f.t_host_s: f
        for f in dvl(run(DvlCanCodec("dvl"), read_log(DATA / "good_default_stream.log")))
    }
    assert dvl(out)[-1].t_host_s == max(clean)
    for f in dvl(out):
        assert f.raw == clean[f.t_host_s].raw
    # A single-frame rejection keeps that frame's exact bytes.
    wire = {frame_bytes(m) for m in msgs}
    for r in out:
        if isinstance(r, Rejection) and r.reason is not RejectReason.INCOMPLETE:
            assert r.raw in wire


def test_wrong_dlc_field_is_bad_dlc(codec: DvlCanCodec) -> None:
    m = msg(0x210, PROTOCOLS_EXAMPLE)
    m.dlc = 7
    (r,) = codec.feed_message(m)
    assert isinstance(r, Rejection) and r.reason is RejectReason.BAD_DLC


def test_raw_layout() -> None:
    data = bytes.fromhex("0102")
    assert frame_bytes(msg(0x210, data)) == bytes.fromhex("00000210") + data
    ext = msg(0x18FF5001, data, is_extended_id=True)
    assert frame_bytes(ext) == bytes.fromhex("98FF5001") + data
    rtr = can.Message(arbitration_id=0x211, is_remote_frame=True, is_extended_id=False)
    assert frame_bytes(rtr) == bytes.fromhex("40000211")
    assert frame_bytes(can.Message(is_error_frame=True, is_extended_id=False))[:4] == bytes.fromhex(
        "20000000"
    )


# -- user DBC with a mapping --------------------------------------------------------------


def test_user_dbc_single_frame_samples() -> None:
    codec = DvlCanCodec("gw", dbc=USER_DBC, mapping=USER_MAPPING, atmospheric_pa=101325.0)
    out = run(codec, read_log(DATA / "user_gateway_stream.log"))
    assert reasons(out) == Counter()
    frames, depths = dvl(out), depth(out)
    assert len(frames) == 6 and len(depths) == 6
    assert all(f.counter is None and f.t_sensor_s is None for f in frames)
    assert all(f.figure_of_merit_mps is None for f in frames)
    assert frames[0].velocity_body_mps == pytest.approx((0.8, 0.05, 0.0))  # mm/s -> m/s
    assert frames[0].altitude_m == pytest.approx(6.5)
    assert frames[3].altitude_m is None and not frames[3].velocity_valid
    assert not frames[3].bottom_lock
    d = depths[0]
    assert d.pressure_pa == pytest.approx(301325.0, abs=0.02)  # kPa float32 -> Pa
    assert d.depth_m == pytest.approx(200000.0 / (1025.0 * STANDARD_GRAVITY_MPS2), abs=1e-5)
    assert d.temperature_c == pytest.approx(14.0)
    enc = DvlCanEncoder(USER_DBC, USER_MAPPING)
    for f in frames:
        (m,) = enc.encode_dvl(f, 0)
        assert frame_bytes(m) == f.raw
    for d in depths:
        assert frame_bytes(enc.encode_depth(d)) == d.raw
    # The default DBC's IDs mean nothing here.
    (r,) = codec.feed_message(msg(0x210, PROTOCOLS_EXAMPLE))
    assert isinstance(r, Rejection) and r.reason is RejectReason.UNKNOWN_ID


def test_user_dbc_not_finite() -> None:
    codec = DvlCanCodec("gw", dbc=USER_DBC, mapping=USER_MAPPING)
    out = run(codec, read_log(DATA / "corrupt_user_not_finite.log"))
    assert reasons(out) == Counter({RejectReason.NOT_FINITE: 2})
    assert (len(dvl(out)), len(depth(out))) == (6, 4)


def test_user_dbc_bottom_lock_follows_valid_when_unmapped() -> None:
    mapping = {k: v for k, v in USER_MAPPING.items() if k != "bottom_lock"}
    codec = DvlCanCodec("gw", dbc=USER_DBC, mapping=mapping)
    frames = dvl(run(codec, read_log(DATA / "user_gateway_stream.log")))
    assert [f.bottom_lock for f in frames] == [f.velocity_valid for f in frames]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"velocity_x": "GW_Velocity.Vfwd"}, "no message 'GW_Velocity'"),
        ({"altitude": "GW_BottomTrack.Altitude"}, "no signal 'Altitude'"),
        ({"velocity_z": "GW_BottomTrack"}, "Message.Signal"),
        ({"heading": "GW_BottomTrack.Vfwd"}, "unknown field"),
        ({"velocity_valid": "GW_BottomTrack.Lock"}, "both use"),
        ({"altitude": "GW_BottomTrack.Ok", "velocity_valid": ""}, "unit ''"),
        ({"counter": "GW_BottomTrack.Range", "altitude": ""}, "unscaled unsigned"),
        ({"figure_of_merit": "GW_Pressure.WaterTemp"}, "unit 'degC'"),
        ({"time_of_validity": "GW_Pressure.WaterTemp"}, "unit 'degC'"),
    ],
)
def test_user_mapping_errors(change: dict[str, str], match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        mapping = {k: v for k, v in {**USER_MAPPING, **change}.items() if v}
        DvlCanCodec("gw", dbc=USER_DBC, mapping=mapping)
    assert "user_gateway.dbc" in str(info.value)


def test_multi_frame_without_counter_is_config_error() -> None:
    mapping = {k: v for k, v in DEFAULT_MAPPING.items() if k != "counter"}
    with pytest.raises(ConfigError, match="no 'counter'"):
        DvlCanCodec("dvl", mapping=mapping)
    with pytest.raises(ConfigError, match="no signal in DVL_Time"):
        DvlCanCodec(
            "dvl",
            mapping={**DEFAULT_MAPPING, "counter": "DVL_Velocity.Counter, DVL_Status.Counter"},
        )


def test_from_options(tmp_path: Path) -> None:
    mapping: dict[str, object] = dict(DEFAULT_MAPPING)
    mapping["counter"] = ["DVL_Velocity.Counter", "DVL_Status.Counter", "DVL_Time.Counter"]
    codec = DvlCanCodec.from_options(
        "dvl", {"dbc": str(default_dbc_path()), "mapping": mapping, "max_pending": 4}
    )
    assert codec.window == 4 and codec.source == "dvl"
    assert len(dvl(run(codec, read_log(DATA / "good_default_stream.log")))) == 20
    with pytest.raises(ConfigError, match="unknown option"):
        DvlCanCodec.from_options("dvl", {"dbc_file": "x.dbc"})
    for bad in (
        {"max_pending": 0},
        {"max_pending": 2.5},
        {"depth_density_kgpm3": -1.0},
        {"atmospheric_pa": math.nan},
        {"mapping": "DVL_Velocity.VelocityX"},
    ):
        with pytest.raises(ConfigError):
            DvlCanCodec.from_options("dvl", bad)


def test_can_filters_pass_only_mapped_ids() -> None:
    codec = DvlCanCodec("gw", dbc=USER_DBC, mapping=USER_MAPPING)
    assert sorted(f["can_id"] for f in codec.can_filters) == [0x18FF5001, 0x18FF5101]
    assert all(f["extended"] for f in codec.can_filters)
    assert codec.sensor_clock_wrap_s is None  # this gateway sends no time of validity
    default = DvlCanCodec("dvl")
    assert sorted(f["can_id"] for f in default.can_filters) == KNOWN
    assert default.sensor_clock_wrap_s == 2**32 / 1000.0


def test_encoder_refuses_what_the_dbc_cannot_carry(enc: DvlCanEncoder) -> None:
    with pytest.raises(ValueError, match="VelocityX"):
        enc.encode_dvl(sample(vx=40.0), 0)
    nan_valid = DvlFrame("dvl", 0.0, (math.nan, 0.0, 0.0), True, True, None, None, t_sensor_s=1.0)
    with pytest.raises(ValueError, match="not finite"):
        enc.encode_dvl(nan_valid, 0)
    no_time = DvlFrame("dvl", 0.0, (0.0, 0.0, 0.0), True, True, None, None)
    with pytest.raises(ValueError, match="t_sensor_s"):
        enc.encode_dvl(no_time, 0)


# -- python-can virtual bus ---------------------------------------------------------------


def test_through_virtual_bus(enc: DvlCanEncoder) -> None:
    channel = f"test_dvl_{uuid.uuid4().hex}"
    frames = [sample(t=float(i), counter=i % 16, vx=0.1 * i) for i in range(20)]
    d_sent = DepthFrame("depth", 5.0, 12.5, pressure_pa=227000.0, temperature_c=9.25)
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        for f in frames:
            for sent_msg in enc.encode_dvl(f, f.counter or 0, channel=channel):
                tx.send(as_message(sent_msg))
        tx.send(as_message(enc.encode_depth(d_sent)))
        received: list[can.Message] = []
        while (got_msg := rx.recv(timeout=1.0)) is not None:
            received.append(got_msg)
            if len(received) == 3 * len(frames) + 1:
                break
    finally:
        tx.shutdown()
        rx.shutdown()
    codec = DvlCanCodec("dvl")
    out = run(codec, received)
    assert reasons(out) == Counter()
    got = dvl(out)
    assert len(got) == len(frames)
    for sent, f, last in zip(frames, got, received[2::3], strict=False):
        assert f.t_host_s == last.timestamp  # the virtual bus stamps its own time
        assert f.velocity_body_mps == pytest.approx(sent.velocity_body_mps)
        assert (f.counter, f.velocity_valid, f.bottom_lock) == (sent.counter, True, True)
        assert f.altitude_m == pytest.approx(3.21) and f.t_sensor_s == pytest.approx(42.5)
    (d,) = depth(out)
    assert (d.depth_m, d.pressure_pa, d.temperature_c) == pytest.approx((12.5, 227000.0, 9.25))


# -- property tests -----------------------------------------------------------------------
# Loading a DBC takes ~10 ms, so the properties share one codec per layout; each example
# starts from a flushed (empty) codec.

SHARED_ENC = DvlCanEncoder()
#: The round trips cover each signal's whole DBC range, beyond what a DVL can physically report
#: (the codec's plausibility LIMITS, tested in test_limits.py): these codecs take every value.
WIDE = DVL_LIMITS.configured(
    {"velocity_mps": [-1e3, 1e3], "altitude_m": [0.0, 1e6], "depth_m": [-1e6, 1e6]}
)
SHARED_CODEC = DvlCanCodec("dvl", limits=WIDE)
FUZZ_CODEC = DvlCanCodec("dvl", max_pending=3)
RHO, ATM = 1030.0, 100000.0
USER_ENC = DvlCanEncoder(USER_DBC, USER_MAPPING, depth_density_kgpm3=RHO, atmospheric_pa=ATM)
USER_CODEC = DvlCanCodec(
    "gw",
    dbc=USER_DBC,
    mapping=USER_MAPPING,
    depth_density_kgpm3=RHO,
    atmospheric_pa=ATM,
    limits=WIDE,
)


def fresh(codec: DvlCanCodec) -> DvlCanCodec:
    list(codec.flush(0.0))
    return codec


maybe = st.none()


def grid(lo: int, hi: int, scale: float) -> st.SearchStrategy[float]:
    return st.integers(lo, hi).map(lambda k: k * scale)


@st.composite
def dvl_frames(draw: st.DrawFn) -> tuple[DvlFrame, int]:
    valid = draw(st.booleans())
    comp = st.floats(-32.7674, 32.7674, allow_nan=False)
    velocity = (draw(comp), draw(comp), draw(comp))
    if not valid and draw(st.booleans()):
        velocity = (math.nan, math.nan, math.nan)
    counter = draw(st.integers(0, 15))
    frame = DvlFrame(
        "dvl",
        draw(st.floats(0, 1e6, allow_nan=False)),
        velocity,
        valid,
        draw(st.booleans()),
        draw(maybe | st.floats(0, 655.3449)),
        draw(maybe | st.floats(0, 65.5344)),
        counter=counter,
        t_sensor_s=draw(st.floats(0, 4294967.2949)),
    )
    return frame, counter


def close(a: float | None, b: float | None, tol: float) -> bool:
    if a is None or b is None:
        return a is b
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= tol


@settings(max_examples=250, deadline=None)
@given(dvl_frames())
def test_dvl_round_trip(case: tuple[DvlFrame, int]) -> None:
    f, counter = case
    enc = SHARED_ENC
    out = run(fresh(SHARED_CODEC), enc.encode_dvl(f, counter))
    (g,) = out
    assert isinstance(g, DvlFrame)
    assert (g.t_host_s, g.counter, g.velocity_valid, g.bottom_lock) == (
        f.t_host_s,
        counter,
        f.velocity_valid,
        f.bottom_lock,
    )
    for a, b in zip(g.velocity_body_mps, f.velocity_body_mps, strict=True):
        assert close(a, b, 0.0005 + 1e-12)
    assert close(g.altitude_m, f.altitude_m, 0.005 + 1e-12)
    assert close(g.figure_of_merit_mps, f.figure_of_merit_mps, 0.0005 + 1e-12)
    assert close(g.t_sensor_s, f.t_sensor_s, 0.0005 + 1e-9)
    assert [frame_bytes(m) for m in enc.encode_dvl(g, counter)] == [
        frame_bytes(m) for m in enc.encode_dvl(f, counter)
    ]


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-9.99, 8388.6, allow_nan=False),
    maybe | grid(0, 16777214, 1.0),
    maybe | st.floats(-39.99, 124.99),
)
def test_depth_round_trip(depth_m: float, pressure: float | None, temp: float | None) -> None:
    f = DepthFrame("dvl", 7.0, depth_m, pressure_pa=pressure, temperature_c=temp)
    (g,) = run(fresh(SHARED_CODEC), [SHARED_ENC.encode_depth(f)])
    assert isinstance(g, DepthFrame)
    assert close(g.depth_m, f.depth_m, 0.0005 + 1e-9)
    assert g.pressure_pa == f.pressure_pa
    assert close(g.temperature_c, f.temperature_c, 0.005 + 1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 20000, allow_nan=False), st.floats(-5, 40, allow_nan=False))
def test_user_depth_from_pressure_round_trip(p_kpa: float, temp: float) -> None:
    """Only pressure is mapped: depth_m is derived, and float32 keeps ~7 digits."""
    p = p_kpa * 1000.0
    f = DepthFrame("gw", 1.0, (p - ATM) / (RHO * STANDARD_GRAVITY_MPS2), p, temp)
    (g,) = run(fresh(USER_CODEC), [USER_ENC.encode_depth(f)])
    assert isinstance(g, DepthFrame) and g.pressure_pa is not None
    assert g.pressure_pa == pytest.approx(p, rel=1e-7, abs=1e-3)
    assert g.depth_m == pytest.approx(f.depth_m, abs=p * 1e-7 / (RHO * 9.8) + 1e-6)
    assert close(g.temperature_c, temp, abs(temp) * 1e-7 + 1e-9)


# -- fuzz ---------------------------------------------------------------------------------

KNOWN = [0x210, 0x211, 0x212, 0x220]
REAL = read_log(DATA / "good_default_stream.log")


LENGTHS = {0x210: 8, 0x211: 5, 0x212: 5, 0x220: 8}


def mutate(draw: st.DrawFn, base: can.Message) -> can.Message:
    data = bytearray(base.data)
    for _ in range(draw(st.integers(1, 3))):
        if data:
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
    if draw(st.integers(0, 3)) == 0:
        data = data[: draw(st.integers(0, len(data)))]
    return msg(base.arbitration_id, bytes(data), t=base.timestamp)


@st.composite
def random_message(draw: st.DrawFn) -> can.Message:
    kind = draw(st.sampled_from(["random", "known", "flags"]))
    ext = kind != "known" and draw(st.booleans())
    ident = (
        draw(st.sampled_from(KNOWN))
        if kind == "known"
        else draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    )
    m = can.Message(
        timestamp=draw(st.floats(0, 1e6)),
        arbitration_id=ident,
        is_extended_id=ext,
        data=draw(st.binary(min_size=0, max_size=8)),
        is_remote_frame=kind == "flags" and draw(st.booleans()),
        is_error_frame=kind == "flags" and draw(st.booleans()),
    )
    if draw(st.integers(0, 3)) == 0:
        m.dlc = draw(st.integers(0, 15))
    return m


@st.composite
def fuzz_streams(draw: st.DrawFn) -> list[can.Message]:
    """A slice of a real capture, some frames mutated, dropped or repeated, noise inserted."""
    start = draw(st.integers(0, len(REAL) - 1))
    out: list[can.Message] = []
    for m in REAL[start : start + draw(st.integers(0, 16))]:
        action = draw(st.sampled_from(["keep"] * 5 + ["mutate", "drop", "repeat"]))
        if action == "mutate":
            out.append(mutate(draw, m))
        elif action == "keep":
            out.append(m)
        elif action == "repeat":
            out += [m, m]
        if draw(st.integers(0, 5)) == 0:
            out.append(draw(random_message()))
    return out


def pieces(raw: bytes) -> list[bytes]:
    """Split the raw of a DVL frame or of an INCOMPLETE / IMPLAUSIBLE rejection into its CAN
    frames."""
    out, i = [], 0
    while i < len(raw):
        n = 4 + LENGTHS[int.from_bytes(raw[i : i + 4], "big")]
        out.append(raw[i : i + n])
        i += n
    return out


def check_output(msgs: Sequence[can.Message], out: Sequence[Out]) -> None:
    """Only frames and rejections come out, sane, and every input is in exactly one output."""
    seen: list[bytes] = []
    for o in out:
        assert isinstance(o, DvlFrame | DepthFrame | Rejection)
        if isinstance(o, DvlFrame):
            assert o.counter is not None and 0 <= o.counter < 16
            if o.velocity_valid:
                assert all(map(math.isfinite, o.velocity_body_mps))
            seen += pieces(o.raw)
        elif isinstance(o, DepthFrame):
            assert math.isfinite(o.depth_m)
            seen.append(o.raw)
        elif o.reason in (RejectReason.INCOMPLETE, RejectReason.IMPLAUSIBLE):
            seen += pieces(o.raw)  # a whole sample's frames (a DVL at an absurd velocity)
        else:
            seen.append(o.raw)
    assert Counter(seen) == Counter(frame_bytes(m) for m in msgs)


@settings(max_examples=200, deadline=None)
@given(fuzz_streams())
def test_fuzz_never_raises_nothing_lost(msgs: list[can.Message]) -> None:
    check_output(msgs, run(fresh(FUZZ_CODEC), msgs))


@settings(max_examples=200, deadline=None)
@given(st.lists(random_message(), max_size=12))
def test_fuzz_random_frames(msgs: list[can.Message]) -> None:
    check_output(msgs, run(fresh(SHARED_CODEC), msgs))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8)), max_size=20
    )
)
def test_fuzz_foreign_ids_only_rejections(frames: list[tuple[bool, int, bytes]]) -> None:
    msgs = []
    for ext, ident, data in frames:
        ident = ident if ext else ident & 0x7FF
        if not ext and ident in KNOWN:
            continue
        msgs.append(can.Message(arbitration_id=ident, is_extended_id=ext, data=data))
    out = run(fresh(SHARED_CODEC), msgs)
    assert len(out) == len(msgs)
    assert all(isinstance(o, Rejection) and o.reason is RejectReason.UNKNOWN_ID for o in out)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(KNOWN), st.binary(max_size=8))
def test_fuzz_wrong_length_only_rejections(ident: int, data: bytes) -> None:
    expected = {0x210: 8, 0x211: 5, 0x212: 5, 0x220: 8}[ident]
    if len(data) == expected:
        data = data[:-1]
    out = run(fresh(SHARED_CODEC), [msg(ident, data)])
    assert [o.reason for o in out if isinstance(o, Rejection)] == [RejectReason.BAD_DLC]
    assert len(out) == 1


# -- the decode plan (public cantools API only) ---------------------------------------------


@pytest.mark.parametrize(("dbc", "mapping"), [(None, None), (USER_DBC, USER_MAPPING)])
def test_decode_plan_is_used_and_agrees_with_cantools(
    dbc: Path | None, mapping: dict[str, str] | None
) -> None:
    from drivers.codecs.dbc_layout import DvlCanLayout
    from drivers.codecs.dbc_plan import DecodePlan

    layout = DvlCanLayout(dbc, mapping)
    rng = np.random.default_rng(5)
    for ml in layout.by_key.values():
        plan = DecodePlan(ml, False)
        # Little- and big-endian integers and IEEE floats all take the fast path.
        assert plan.usable, ml.name
        n = plan.length
        for _ in range(300):
            data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            fast = plan.decode(data)
            try:
                full = ml.decode(data, b"")
            except ParseError:
                assert fast is None  # out of range / not finite: the full decode names it
                continue
            if fast is not None:
                assert fast == pytest.approx(full, nan_ok=True), ml.name
