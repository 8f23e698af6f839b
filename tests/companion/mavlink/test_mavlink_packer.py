"""The struct packer against pymavlink: the same bytes for any field values and sequence number,
and the same link and tlog bytes from the adapter on either path."""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.fusion.solution import NavSolution
from companion.mavlink import MavlinkAdapter, MavlinkConfig, Output, signing_timestamp
from companion.mavlink.packer import (
    GPS_INPUT,
    VISION_POSITION_ESTIMATE,
    Layout,
    Packed,
    crc16_mcrf4xx,
    crc16_mcrf4xx_py,
    frame_v2,
)
from drivers.geodesy import GeoPoint, LocalFrame

from mavlink_support import MemoryLink

FRAME = LocalFrame(GeoPoint(45.0, 10.0, 0.0))
WALL0 = 1_740_916_800.0  # 2025-03-02 12:00:00 UTC

_FLOAT = st.one_of(
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 3.4028234663852886e38, 1e-45]),
)
_INT = {"Q": (0, 2**64 - 1), "I": (0, 2**32 - 1), "i": (-(2**31), 2**31 - 1)}
_INT |= {"H": (0, 2**16 - 1), "B": (0, 255)}


def _codes(layout: Layout) -> list[str]:
    """One struct code per wire value (arrays expanded)."""
    fmt = layout.payload.format.lstrip("<")
    out: list[str] = []
    count = ""
    for ch in fmt:
        if ch.isdigit():
            count += ch
        else:
            out += [ch] * int(count or "1")
            count = ""
    return out


def _value(code: str) -> st.SearchStrategy[Any]:
    if code == "f":
        return _FLOAT
    lo, hi = _INT[code]
    return st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0]))


def _values(layout: Layout) -> st.SearchStrategy[tuple[Any, ...]]:
    codes = _codes(layout)
    zeros = tuple(0.0 if c == "f" else 0 for c in codes)
    return st.one_of(st.tuples(*(_value(c) for c in codes)), st.just(zeros))


def _pymavlink_bytes(msg: Packed, seq: int, system: int, component: int) -> bytes:
    mav = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    return bytes(msg.to_message().pack(mav))


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from([GPS_INPUT, VISION_POSITION_ESTIMATE]).flatmap(
        lambda lay: st.tuples(st.just(lay), _values(lay))
    ),
    st.integers(0, 255),
    st.integers(0, 255),
    st.integers(0, 255),
)
def test_frame_is_byte_equal_to_pymavlink(
    case: tuple[Layout, tuple[Any, ...]], seq: int, system: int, component: int
) -> None:
    layout, values = case
    msg = Packed(layout, values)
    assert frame_v2(msg, seq, system, component) == _pymavlink_bytes(msg, seq, system, component)


@pytest.mark.parametrize("layout", [GPS_INPUT, VISION_POSITION_ESTIMATE])
def test_every_sequence_number_and_the_decoded_fields(layout: Layout) -> None:
    codes = _codes(layout)
    values = tuple(1.5 if c == "f" else 7 for c in codes)
    parser = mav2.MAVLink(None)
    for seq in range(256):
        msg = Packed(layout, values)
        raw = frame_v2(msg, seq, 42, 197)
        assert raw == _pymavlink_bytes(msg, seq, 42, 197)
        decoded = parser.decode(bytearray(raw))
        assert decoded.get_type() == layout.name and decoded.get_seq() == seq
        assert decoded.get_srcSystem() == 42 and decoded.get_srcComponent() == 197


def test_a_value_out_of_range_raises_as_pymavlink_does() -> None:
    values = list(Packed(GPS_INPUT, tuple(0 for _ in _codes(GPS_INPUT))).values)
    values[-1] = 70000  # yaw is a uint16
    msg = Packed(GPS_INPUT, tuple(values))
    with pytest.raises(struct.error):
        frame_v2(msg, 0, 1, 1)
    with pytest.raises(struct.error):
        _pymavlink_bytes(msg, 0, 1, 1)


@given(st.binary(max_size=300), st.integers(0, 0xFFFF))
def test_crc_python_table_equals_fastcrc(data: bytes, start: int) -> None:
    assert crc16_mcrf4xx(data, start) == crc16_mcrf4xx_py(data, start)


def test_crc_check_value() -> None:
    assert crc16_mcrf4xx_py(b"123456789") == 0x6F91  # CRC-16/MCRF4XX's catalogue check


def test_packed_reads_fields_like_the_message() -> None:
    codes = _codes(VISION_POSITION_ESTIMATE)
    values = tuple(float(i) if c == "f" else i for i, c in enumerate(codes))
    msg = Packed(VISION_POSITION_ESTIMATE, values)
    assert msg.get_type() == "VISION_POSITION_ESTIMATE"
    assert msg.usec == 0 and msg.covariance == [float(i) for i in range(7, 28)]
    assert msg.reset_counter == 28


# ---------------------------------------------------------------- the adapter on both paths


class _Autopilot:
    """Heartbeats and the vehicle's origin, signed with ``key`` when given."""

    def __init__(self, key: bytes | None) -> None:
        self.out: list[bytes] = []
        self.mav = mav2.MAVLink(self, srcSystem=1, srcComponent=1)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp(WALL0)

    def write(self, b: bytes) -> None:
        self.out.append(bytes(b))

    def packets(self) -> list[bytes]:
        self.out = []
        self.mav.send(mav2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3))
        self.mav.send(mav2.MAVLink_gps_global_origin_message(450002000, 100003000, 500, 0))
        return self.out


def _solution(t: float, k: int) -> NavSolution:
    with_velocity = k % 3 != 0
    return NavSolution.from_variances(
        t,
        0.5 * k + 1e-3 * k * k,
        -0.2 * k,
        3.0 + 0.01 * k if k % 5 else None,
        (0.64 + 0.01 * k, 0.36, 0.0004 * (k % 7)),
        velocity_ned_mps=(0.5, 0.2, 0.0) if with_velocity else None,
        velocity_variance_ned_m2s2=(0.0025, 0.0025, 0.0025) if with_velocity else None,
        heading_rad=0.3 + 0.1 * k if k % 4 else None,
        heading_variance_rad2=0.0009 if k % 4 else None,
    )


def _run(tmp: Path, struct_packer: bool, key_file: Path | None) -> tuple[list[bytes], bytes]:
    cfg = MavlinkConfig(
        connection="udpin:127.0.0.1:0",
        outputs=(Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE),
        rates_hz={"gps_input": 10.0, "vision_position_estimate": 20.0},
        request_rates_hz={},
        signing_key_file=str(key_file) if key_file else None,
    )
    link = MemoryLink()
    t = [1000.0]
    peer = _Autopilot(key_file.read_bytes() if key_file else None)
    pending: list[bytes] = []
    adapter = MavlinkAdapter(
        cfg,
        FRAME,
        clock=lambda: t[0],
        tlog_dir=tmp,
        wall_clock=lambda: WALL0 + (t[0] - 1000.0),
        link=link,
        struct_packer=struct_packer,
    )
    for k in range(1000):  # > 700 packets: the sequence number wraps twice and more
        t[0] += 0.05
        if k % 20 == 0:  # one datagram per poll: the receive budget (wall time) never cuts in
            pending = peer.packets()
        if pending:
            link.inbox.append(pending.pop(0))
        adapter.submit(_solution(t[0] - 0.01, k))
        adapter.poll(0.0)
    status = adapter.status()
    adapter.close()
    assert status.sent["GPS_INPUT"] > 200 and status.sent["VISION_POSITION_ESTIMATE"] > 400
    tlogs = sorted(tmp.glob("*.tlog"))
    assert len(tlogs) == 1
    return link.outbox, tlogs[0].read_bytes()


@pytest.mark.parametrize("signed", [False, True])
def test_adapter_writes_the_same_bytes_on_both_paths(tmp_path: Path, signed: bool) -> None:
    key_file = None
    if signed:
        key_file = tmp_path / "key"
        key_file.write_bytes(bytes(range(32)))
    fast = _run(tmp_path / "struct", True, key_file)
    slow = _run(tmp_path / "pymavlink", False, key_file)
    assert len(fast[0]) > 600 and fast[0] == slow[0]
    assert fast[1] == slow[1]
