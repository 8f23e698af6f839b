"""Plausibility limits: absurd values with a valid checksum are counted rejections, never wrapped.

The issue's cases, each through the codec that reads it: yaw 540 deg (was wrapped to 180),
pitch -7e6 deg, 1e6 m/s^2, 1000 rad/s, a DVL at 30 m/s, a USBL depth of 195 km, a GGA altitude
of 2e7 m; then the per-source configuration, and a source whose rejection share rises turning
``degraded`` (with its reason) in the bridge's health.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.config import EngineConfig
from companion.service.bridge import Bridge, SourceState, load_engine, nav_settings
from companion.service.nav import NavCore
from drivers.codecs import (
    dvl_can,
    gga,
    nortek_dvl,
    pd6,
    usbl,
    vectornav,
    wl_dvl_json,
    wl_dvl_serial,
    wl_ugps,
)
from drivers.codecs.dvl_can import DvlCanCodec, DvlCanEncoder
from drivers.codecs.gga import GgaCodec
from drivers.codecs.limits import Limit, Limits
from drivers.codecs.nmea import build_sentence
from drivers.codecs.registry import make_codec
from drivers.codecs.usbl import UsblCodec
from drivers.codecs.vectornav import VectorNavCodec
from drivers.errors import ConfigError, ImplausibleError
from drivers.frames import (
    DvlDeadReckoning,
    DvlFrame,
    Frame,
    InsFrame,
    Received,
    Rejection,
    RejectReason,
)
from drivers.frontend import Frontend
from drivers.source import SourceSpec

from support import vnymr


def feed(codec: object, data: bytes) -> list[Frame | Rejection]:
    out = list(codec.feed(data, 1.0))  # type: ignore[attr-defined]
    return out + list(codec.flush(2.0))  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("field", "value", "name"),
    [
        ("yaw", "+540.000", "yaw_deg"),
        ("yaw", "-180.001", "yaw_deg"),
        ("pitch", "-7000000.000", "pitch_deg"),
        ("pitch", "+090.001", "pitch_deg"),
        ("roll", "+180.500", "roll_deg"),
        ("ax", "+1000000.000", "accel_mps2"),
        ("gz", "+1000.000000", "gyro_radps"),
        ("mx", "+09.0000", "mag_gauss"),
    ],
)
def test_vectornav_out_of_range_is_implausible_never_wrapped(
    field: str, value: str, name: str
) -> None:
    (item,) = feed(VectorNavCodec("ins"), vnymr(**{field: value}))
    assert isinstance(item, Rejection), item
    assert item.reason is RejectReason.IMPLAUSIBLE
    assert name in item.detail and item.raw.startswith(b"$VNYMR")


def test_vectornav_edges_of_the_range_are_accepted() -> None:
    line = vnymr(yaw="+180.000", pitch="-090.000", roll="-180.000", ax="+156.906")
    (item,) = feed(VectorNavCodec("ins"), line)
    assert isinstance(item, InsFrame)
    assert item.heading_rad == pytest.approx(math.pi)


def test_dvl_at_30_mps_is_implausible_and_a_flagged_invalid_one_is_not_checked() -> None:
    enc = DvlCanEncoder()
    codec = DvlCanCodec("dvl")
    fast = DvlFrame("dvl", 1.0, (30.0, 0.0, 0.0), True, True, 5.0, 0.01, t_sensor_s=1.0)
    out = [i for m in enc.encode_dvl(fast, 1) for i in codec.feed_message(m)]
    assert [type(i) for i in out] == [Rejection]
    assert out[0].reason is RejectReason.IMPLAUSIBLE and "velocity_mps = 30" in out[0].detail
    assert len(out[0].raw) == sum(4 + len(m.data) for m in enc.encode_dvl(fast, 1))
    flagged = DvlFrame("dvl", 1.0, (30.0, 0.0, 0.0), False, False, 5.0, 0.01, t_sensor_s=1.1)
    out = [i for m in enc.encode_dvl(flagged, 2) for i in codec.feed_message(m)]
    assert [type(i) for i in out] == [DvlFrame]  # the DVL says invalid: kept, not used
    ok = DvlFrame("dvl", 1.0, (1.5, -0.2, 0.1), True, True, 5.0, 0.01, t_sensor_s=1.2)
    assert [type(i) for m in enc.encode_dvl(ok, 3) for i in codec.feed_message(m)] == [DvlFrame]


def test_usbl_depth_of_195_km_and_a_far_cartesian_offset_are_implausible() -> None:
    deep = build_sentence(
        "PSONLLD,170004.53,ALVIN 914,A,28.8114807,-87.80925696,195000.0,13.96,13.96,0.00,2.62,,,,"
    )
    (item,) = feed(UsblCodec("usbl"), deep)
    assert isinstance(item, Rejection) and item.reason is RejectReason.IMPLAUSIBLE
    assert "depth_m = 195000" in item.detail
    codec = UsblCodec.from_options(
        "usbl", {"transceiver_latitude_deg": 28.8, "transceiver_longitude_deg": -87.8}
    )
    far = build_sentence("PSIMSSB,180554.432,M44,A,,C,N,M,60000.0,0.0,34.0,0.07,N,,")
    (item,) = feed(codec, far)
    assert isinstance(item, Rejection) and "range_m = 60000" in item.detail


def test_gga_altitude_of_2e7_m_is_implausible() -> None:
    line = build_sentence(
        "GPGGA,123519.000,4807.0380000,N,01131.0000000,E,4,12,0.80,20000000.000,M,,,,"
    )
    (item,) = feed(GgaCodec("rtk"), line)
    assert isinstance(item, Rejection) and item.reason is RejectReason.IMPLAUSIBLE
    assert "altitude_m" in item.detail


# --- the newer codecs (issue 18): every value the issue saw accepted, through its codec --------
def _dvl(
    valid: bool = True, v: tuple[float, float, float] = (0.4, 0.0, 0.0), **kw: object
) -> DvlFrame:
    args: dict[str, object] = {"altitude_m": 2.0, "figure_of_merit_mps": 0.002}
    args.update(kw)
    return DvlFrame(
        "dvl",
        1.0,
        v,
        valid,
        valid,
        velocity_covariance_body_m2ps2=(0.0,) * 9,
        t_sensor_s=1.7e9,
        **args,  # type: ignore[arg-type]
    )


def _reason(codec: str, data: bytes, **opts: object) -> str:
    items = feed(make_codec(codec, "s", opts), data)
    frames = [i for i in items if isinstance(i, DvlFrame)]
    rejected = [i for i in items if isinstance(i, Rejection)]
    if rejected:
        return f"{rejected[0].reason.value}: {rejected[0].detail}"
    return "frame" if frames and frames[0].velocity_valid else "invalid frame"


@pytest.mark.parametrize(
    ("frame", "expected"),
    [
        (_dvl(v=(1e300, 0.0, 0.0)), "implausible: velocity_mps = 1e+300"),
        (_dvl(v=(0.0, 30.0, 0.0)), "implausible: velocity_mps = 30"),
        (_dvl(v=(0.0, 0.0, -10.5)), "implausible: velocity_mps = -10.5"),
        (_dvl(altitude_m=30000.0), "implausible: altitude_m = 30000"),
        (_dvl(figure_of_merit_mps=50.0), "implausible: fom_mps = 50"),
        (_dvl(v=(10.0, -10.0, 0.0), altitude_m=1000.0), "frame"),  # the edges are accepted
        (_dvl(valid=False, v=(30.0, 0.0, 0.0)), "invalid frame"),  # the DVL says invalid
    ],
)
def test_water_linked_dvl_json_and_serial_limits(frame: DvlFrame, expected: str) -> None:
    assert _reason("wl_dvl_json", wl_dvl_json.encode_velocity(frame)).startswith(expected)
    assert _reason("wl_dvl_serial", wl_dvl_serial.encode_wrz(frame)).startswith(expected)


@pytest.mark.parametrize("token", [b"Infinity", b"-Infinity", b"1e999", b"NaN"])
def test_water_linked_json_infinite_velocity_is_not_finite(token: bytes) -> None:
    line = wl_dvl_json.encode_velocity(_dvl()).replace(b'"vx": 0.4', b'"vx": ' + token)
    assert _reason("wl_dvl_json", line).startswith("not_finite")


def test_water_linked_dead_reckoning_attitude_is_checked() -> None:
    dr = DvlDeadReckoning("dvl", 1.0, (1.0, 2.0, 3.0), 0.1, 0.0, 0.0, math.radians(720.0), True)
    (item,) = feed(make_codec("wl_dvl_json", "s", {}), wl_dvl_json.encode_position(dr))
    assert isinstance(item, Rejection) and "attitude_deg = 720" in item.detail


@pytest.mark.parametrize(
    ("frame", "expected"),
    [
        (_dvl(v=(-34500.0, 0.0, 0.0)), "implausible: velocity_mps = -34500"),
        (_dvl(v=(0.0, 12.0, 0.0)), "implausible: velocity_mps = 12"),
        (_dvl(altitude_m=30000.0), "implausible: altitude_m = 30000"),
        (_dvl(v=(10.0, -10.0, 0.0), altitude_m=999.0), "frame"),
        (_dvl(valid=False), "invalid frame"),  # -32.768 is Nortek's marker, not a velocity
    ],
)
def test_nortek_limits(frame: DvlFrame, expected: str) -> None:
    assert _reason("nortek_dvl", nortek_dvl.encode_frame(frame)).startswith(expected)


@pytest.mark.parametrize(
    ("frame", "expected"),
    [
        (_dvl(v=(99.999, 0.0, 0.0)), "implausible: velocity_mps = 99.999"),
        (_dvl(v=(0.0, -11.0, 0.0)), "implausible: velocity_mps = -11"),
        (_dvl(altitude_m=3000.0), "implausible: altitude_m = 3000"),
        (_dvl(v=(10.0, -10.0, 0.0), altitude_m=999.0), "frame"),
        (_dvl(valid=False), "invalid frame"),  # -32768 (PD6's invalid marker) with V
    ],
)
def test_pd6_limits(frame: DvlFrame, expected: str) -> None:
    ensemble = pd6.encode_ensemble(dataclasses.replace(frame, t_sensor_s=36000.0))
    assert _reason("pd6", ensemble).startswith(expected)


def test_pd6_99999_mm_per_s_marked_v_is_an_invalid_frame_not_a_rejection() -> None:
    f = dataclasses.replace(_dvl(v=(99.999, 0.0, 0.0)), t_sensor_s=36000.0)
    ensemble = pd6.encode_ensemble(f).replace(b",A\r\n", b",V\r\n")
    assert _reason("pd6", ensemble) == "invalid frame"


def _ugps(**acoustic: object) -> bytes:
    ans: dict[str, object] = {"x": 10.0, "y": -3.0, "z": 12.0, "std": 0.4, "position_valid": True}
    ans.update(acoustic)
    master = {"lat": 43.1, "lon": -70.7, "orientation": 45.0}
    return wl_ugps.encode_poll(1.0, ans, master)


@pytest.mark.parametrize(
    ("acoustic", "expected"),
    [
        ({"z": 1.8e19}, "implausible: depth_m = 1.8e+19"),
        ({"std": 0.0}, "implausible: std_m = 0"),
        ({"std": 5000.0}, "implausible: std_m = 5000"),
        ({"x": 6000.0}, "implausible: range_m = 6000"),
        ({"std": -1.0}, "invalid"),
        ({"z": 10999.0, "std": 0.001}, "frame"),
    ],
)
def test_ugps_limits(acoustic: dict[str, object], expected: str) -> None:
    (item,) = feed(make_codec("wl_ugps", "u", {}), _ugps(**acoustic))
    got = f"{item.reason.value}: {item.detail}" if isinstance(item, Rejection) else "frame"
    assert got.startswith(expected), got


def test_ugps_infinite_std_is_not_finite() -> None:
    line = _ugps().replace(b'\\"std\\": 0.4', b'\\"std\\": Infinity')
    assert b"Infinity" in line
    (item,) = feed(make_codec("wl_ugps", "u", {}), line)
    assert isinstance(item, Rejection) and item.reason is RejectReason.NOT_FINITE


def test_limits_are_configurable_per_source() -> None:
    wide = VectorNavCodec.from_options("ins", {"limits": {"accel_mps2": [-2e6, 2e6]}})
    (item,) = feed(wide, vnymr(ax="+1000000.000"))
    assert isinstance(item, InsFrame)
    narrow = make_codec("vectornav", "ins", {"limits": {"yaw_deg": [-10, 10]}})
    (item,) = feed(narrow, vnymr())
    assert isinstance(item, Rejection) and "configured" in item.detail
    assert vectornav.LIMITS.bounds("yaw_deg") == (-180.0, 180.0)  # the defaults are untouched


@pytest.mark.parametrize(
    ("limits", "match"),
    [
        ({"yaw_deg": [10, -10]}, "limits.yaw_deg: lo must be below hi"),
        ({"nope": [0, 1]}, "limits.nope: unknown"),
        ({"yaw_deg": [0, float("inf")]}, "two finite numbers"),
        ({"yaw_deg": 5}, "two finite numbers"),
        ([1, 2], "must be a table"),
    ],
)
def test_bad_limits_are_config_errors(limits: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        VectorNavCodec.from_options("ins", {"limits": limits})


def test_every_codec_with_limits_takes_the_option() -> None:
    tables = {
        "vectornav": vectornav.LIMITS,
        "dvl_can": dvl_can.LIMITS,
        "usbl": usbl.LIMITS,
        "gga": gga.LIMITS,
        "wl_dvl_json": wl_dvl_json.LIMITS,
        "wl_dvl_serial": wl_dvl_serial.LIMITS,
        "nortek_dvl": nortek_dvl.LIMITS,
        "pd6": pd6.LIMITS,
        "wl_ugps": wl_ugps.LIMITS,
    }
    for codec, table in tables.items():
        name = next(iter(table))
        lo, hi = table.bounds(name)
        opts: dict[str, object] = {"limits": {name: [lo, hi + 1.0]}}
        assert make_codec(codec, "s", opts).limits.bounds(name) == (lo, hi + 1.0)  # type: ignore[union-attr]


def test_limits_refuse_an_empty_range() -> None:
    with pytest.raises(ValueError, match="lo must be below hi"):
        Limits("x", {"a": Limit(1.0, 1.0)})
    lim = Limits("x", {"a": Limit(0.0, 1.0, "why")})
    with pytest.raises(ImplausibleError, match=r"a = 2 outside \[0, 1\] \(why\)"):
        lim.check("a", 2.0)
    with pytest.raises(ImplausibleError):
        lim.check("a", math.nan)  # NaN is outside every range


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _bridge(clock: Clock) -> Bridge:
    frontend = Frontend({"ins": SourceSpec("bytes", "vectornav")})
    cfg = EngineConfig()
    eng = load_engine(cfg)
    nav = NavCore(eng.model, eng.params, eng.options, nav_settings(cfg))
    return Bridge(frontend, nav, clock=clock, codecs={"ins": "vectornav"})


def test_rising_rejection_share_turns_a_source_degraded_with_its_reason() -> None:
    clock = Clock()
    bridge = _bridge(clock)
    changes: list[str] = []

    def push(line: bytes) -> None:
        clock.t += 0.05
        bridge.push(Received("ins", clock.t, line))
        changes.extend(bridge.tick())

    for _ in range(100):
        push(vnymr())
    assert bridge.source_health()["ins"].state is SourceState.OK
    for i in range(200):  # 10 % of the lines: yaw +540 (the case)
        push(vnymr(yaw="+540.000") if i % 10 == 0 else vnymr())
    h = bridge.source_health()["ins"]
    assert h.state is SourceState.DEGRADED and h.rejected == 20
    text = [c for c in changes if "degraded" in c]
    assert text and "implausible" in text[0] and "ins ok -> degraded" in text[0]
    st = bridge.status()["sources"]["ins"]
    assert st["rejected_by_reason"] == {"implausible": 20} and st["state"] == "degraded"
    for _ in range(200):  # clean again: back to ok once the share is below half the limit
        push(vnymr())
    assert bridge.source_health()["ins"].state is SourceState.OK
    assert any("degraded -> ok" in c for c in changes)


def test_one_percent_corruption_stays_ok() -> None:
    clock = Clock()
    bridge = _bridge(clock)
    states = set()
    for i in range(2000):
        clock.t += 0.05
        line = vnymr()
        if i % 100 == 50:
            line = line[:20] + b"X" + line[21:]  # a bad checksum
        bridge.push(Received("ins", clock.t, line))
        bridge.tick()
        states.add(bridge.source_health()["ins"].state)
    assert states == {SourceState.OK}
