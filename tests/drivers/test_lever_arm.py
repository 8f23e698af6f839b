"""The lever arm of a position source (drivers.frontend): a USBL transponder or an RTK antenna
is not at the vehicle's reference point, so each fix is moved by ``R(heading) [fwd, right]``
with the INS heading at the fix's time of validity.

Real codecs only: sentences are written by the codecs' own encoders and fed to
:meth:`Frontend.push` as :class:`Received` records. The USBL sentences carry no time of day,
so a fix's time of validity is its arrival minus the source's ``latency_s``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import pyproj
import pytest

from drivers.codecs.gga import encode_gga
from drivers.codecs.usbl import encode_psimssb, encode_psonlld
from drivers.codecs.vectornav import encode_vnymr
from drivers.errors import ConfigError
from drivers.frames import InsFrame, Received, ReferenceFix, Rejection, RejectReason, UsblFix
from drivers.frontend import HEADING_HISTORY_S, LEVER_ARM_KEYS, Frontend, lever_arm_of
from drivers.geodesy import GeoPoint, LocalFrame
from drivers.source import SourceSpec

ORIGIN = GeoPoint(28.8, -87.8)
LOCAL = LocalFrame(ORIGIN)  # built once: a LocalFrame costs ~15 ms
GEOD = pyproj.Geod(ellps="WGS84")
#: Where the USBL fixes put the transponder: ~110 m north, ~100 m east of the origin.
FIX_LAT, FIX_LON = 28.801, -87.799
ARM = [2.0, 1.0, 0.5]  # forward, right, down (m)
LATENCY_S = 0.8


def ins_line(heading_deg: float) -> bytes:
    frame = InsFrame(
        "ins",
        0.0,
        math.radians(heading_deg),
        0.0,
        0.0,
        (0.0, 0.0, 0.0),
        (0.0, 0.0, -9.81),
        magnetic_body_gauss=(0.2, 0.0, 0.4),
    )
    return encode_vnymr(frame)


def psonlld_line(lat: float = FIX_LAT, lon: float = FIX_LON) -> bytes:
    return encode_psonlld(UsblFix("usbl", 0.0, lat, lon, 100.0, 1.0, "B1"))


def make_frontend(
    extra: Mapping[str, Any] | None = None,
    latency_s: float = LATENCY_S,
    origin: GeoPoint | None = ORIGIN,
    ins_latency_s: float = 0.0,
) -> Frontend:
    return Frontend(
        {
            "usbl": SourceSpec("bytes", "usbl", latency_s=latency_s, extra=dict(extra or {})),
            "ins": SourceSpec("bytes", "vectornav", latency_s=ins_latency_s),
        },
        origin=origin,
    )


def push_ins(fe: Frontend, t_host_s: float, heading_deg: float) -> InsFrame:
    (frame,) = fe.push(Received("ins", t_host_s, ins_line(heading_deg)))
    assert isinstance(frame, InsFrame)
    return frame


def push_usbl(fe: Frontend, t_host_s: float, line: bytes | None = None) -> UsblFix | Rejection:
    (item,) = fe.push(Received("usbl", t_host_s, line or psonlld_line()))
    assert isinstance(item, UsblFix | Rejection)
    return item


def expected_shift(heading_rad: float, fwd: float, right: float) -> tuple[float, float]:
    """North/east by which the fix moves: minus the arm rotated into north-east."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return -(c * fwd - s * right), -(s * fwd + c * right)


def plain_fix(t_host_s: float = 10.0, line: bytes | None = None) -> UsblFix:
    """The same fix through a frontend without a lever arm."""
    fix = push_usbl(make_frontend(), t_host_s, line)
    assert isinstance(fix, UsblFix)
    return fix


# --- the fix is moved with the heading at its time of validity ------------------------------


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 90.0, 135.0, 180.0, 250.0, 359.5])
def test_fix_is_moved_by_the_rotated_arm(heading_deg: float) -> None:
    fe = make_frontend({"lever_arm_body_m": ARM})
    ins = push_ins(fe, 9.0, heading_deg)
    fix = push_usbl(fe, 10.0)
    ref = plain_fix()
    assert isinstance(fix, UsblFix)
    assert fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    dn, de = expected_shift(ins.heading_rad, ARM[0], ARM[1])
    assert fix.north_m - ref.north_m == pytest.approx(dn, abs=1e-9)
    assert fix.east_m - ref.east_m == pytest.approx(de, abs=1e-9)
    assert math.hypot(fix.north_m - ref.north_m, fix.east_m - ref.east_m) == pytest.approx(
        math.hypot(ARM[0], ARM[1])
    )
    # Nothing else about the fix changes.
    assert (fix.t_valid_s, fix.t_host_s, fix.depth_m, fix.beacon, fix.raw) == (
        ref.t_valid_s,
        ref.t_host_s,
        ref.depth_m,
        ref.beacon,
        ref.raw,
    )
    assert fix.horizontal_accuracy_m == ref.horizontal_accuracy_m


def test_heading_north_moves_the_fix_back_along_the_arm() -> None:
    """Hand-checked: heading 90 deg (east), transponder 2 m ahead and 1 m to the right: the
    vehicle is 2 m west and 1 m north of the transponder."""
    fe = make_frontend({"lever_arm_body_m": ARM})
    push_ins(fe, 9.0, 90.0)
    fix, ref = push_usbl(fe, 10.0), plain_fix()
    assert isinstance(fix, UsblFix) and fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    assert fix.north_m - ref.north_m == pytest.approx(1.0, abs=1e-9)
    assert fix.east_m - ref.east_m == pytest.approx(-2.0, abs=1e-9)


@pytest.mark.parametrize(
    ("latency_s", "heading_used_deg"),
    [(0.8, 0.0), (0.5, 90.0), (0.3, 90.0), (0.0, 180.0), (2.0, 0.0)],
)
def test_heading_at_the_fixs_time_of_validity_not_the_latest(
    latency_s: float, heading_used_deg: float
) -> None:
    """INS headings 0 deg at 9.0 s, 90 deg at 9.5 s, 180 deg at 10.0 s; a fix arriving at
    10.0 s is valid at 10.0 - latency_s and takes the last heading at or before then (the
    oldest kept when it is older than all of them)."""
    fe = make_frontend({"lever_arm_body_m": ARM}, latency_s=latency_s)
    for t, h in [(9.0, 0.0), (9.5, 90.0), (10.0, 180.0)]:
        push_ins(fe, t, h)
    fix = push_usbl(fe, 10.0)
    assert isinstance(fix, UsblFix)
    assert fix.t_valid_s == pytest.approx(10.0 - latency_s)
    assert fe.heading_at(fix.t_valid_s) == pytest.approx(math.radians(heading_used_deg))
    ref = plain_fix()
    assert fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    dn, de = expected_shift(math.radians(heading_used_deg), ARM[0], ARM[1])
    assert (fix.north_m - ref.north_m, fix.east_m - ref.east_m) == pytest.approx((dn, de))
    if heading_used_deg != 180.0:  # the latest heading would have moved it elsewhere
        wrong = expected_shift(math.pi, ARM[0], ARM[1])
        assert math.dist((fix.north_m - ref.north_m, fix.east_m - ref.east_m), wrong) > 1.0


def test_time_of_validity_from_the_sentences_utc_stamp() -> None:
    """A USBL on a UTC clock: the sentence's time of day, not the arrival, picks the heading."""
    day = 20_000 * 86_400.0
    anchor = (day + 3600.0, 0.0)  # host monotonic t is UTC 01:00:00 + t
    spec = SourceSpec("bytes", "usbl", clock={"reference": "utc"}, extra={"lever_arm_body_m": ARM})
    fe = Frontend(
        {"usbl": spec, "ins": SourceSpec("bytes", "vectornav")}, origin=ORIGIN, utc_anchor=anchor
    )
    for t, h in [(9.0, 0.0), (9.5, 90.0), (10.0, 180.0)]:
        push_ins(fe, t, h)
    line = encode_psonlld(
        UsblFix("usbl", 0.0, FIX_LAT, FIX_LON, 100.0, 1.0, "B1", t_sensor_s=3609.2)
    )
    fix = push_usbl(fe, 10.1, line)
    assert isinstance(fix, UsblFix)
    assert fix.t_valid_s == pytest.approx(9.2, abs=1e-6)
    ref = plain_fix()
    assert fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    dn, de = expected_shift(0.0, ARM[0], ARM[1])  # the heading at 9.2 s, not 180 deg
    assert (fix.north_m - ref.north_m, fix.east_m - ref.east_m) == pytest.approx((dn, de))


def test_ins_latency_puts_its_headings_at_their_own_time_of_validity() -> None:
    fe = make_frontend({"lever_arm_body_m": ARM}, latency_s=0.5, ins_latency_s=0.3)
    push_ins(fe, 9.0, 0.0)  # valid at 8.7
    push_ins(fe, 9.7, 90.0)  # valid at 9.4: at or before the fix's 9.5
    push_ins(fe, 9.9, 180.0)  # valid at 9.6: after it
    fix = push_usbl(fe, 10.0)
    assert isinstance(fix, UsblFix)
    assert fe.heading_at(9.5) == pytest.approx(math.pi / 2)
    assert fe.heading_at(9.4) == pytest.approx(math.pi / 2)  # at a frame's own time: that frame
    assert fe.heading_at(9.39) == pytest.approx(0.0)


def test_latitude_and_longitude_move_with_north_and_east() -> None:
    fe = make_frontend({"lever_arm_body_m": [3.0, -4.0, 0.0]})
    push_ins(fe, 9.0, 40.0)
    fix, ref = push_usbl(fe, 10.0), plain_fix()
    assert isinstance(fix, UsblFix) and fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    # The geodetic position is the local one, in the same frame...
    n, e = LOCAL.to_local(fix.latitude_deg, fix.longitude_deg)
    assert (n, e) == pytest.approx((fix.north_m, fix.east_m), abs=1e-6)
    # ...and, checked with an independent geodesic, moved by the same 5 m the same way.
    az, _, dist = GEOD.inv(ref.longitude_deg, ref.latitude_deg, fix.longitude_deg, fix.latitude_deg)
    dn, de = fix.north_m - ref.north_m, fix.east_m - ref.east_m
    assert dist == pytest.approx(5.0, abs=1e-3)
    assert math.radians(az) == pytest.approx(math.atan2(de, dn), abs=1e-4)
    assert fix.latitude_deg != ref.latitude_deg and fix.longitude_deg != ref.longitude_deg


def test_frontend_without_a_configured_origin_moves_fixes_too() -> None:
    fe = make_frontend({"lever_arm_body_m": ARM}, origin=None)
    push_ins(fe, 9.0, 90.0)
    fix = push_usbl(fe, 10.0)
    assert isinstance(fix, UsblFix) and fe.local is not None and fe.origin is not None
    # The first fix's (unmoved) position becomes the origin; the moved fix lies off it by the arm.
    assert (fe.origin.latitude_deg, fe.origin.longitude_deg) == pytest.approx((FIX_LAT, FIX_LON))
    assert (fix.north_m, fix.east_m) == pytest.approx((1.0, -2.0), abs=1e-9)
    assert fe.local.to_local(fix.latitude_deg, fix.longitude_deg) == pytest.approx(
        (1.0, -2.0), abs=1e-6
    )


def test_psimssb_cartesian_fixes_are_moved_the_same_way() -> None:
    opts = {"transceiver_latitude_deg": 28.8, "transceiver_longitude_deg": -87.8}
    line = encode_psimssb(
        UsblFix("usbl", 0.0, FIX_LAT, FIX_LON, 50.0, 0.5, "M44"), transceiver=LOCAL
    )

    def frontend(extra: dict[str, Any]) -> Frontend:
        spec = SourceSpec("bytes", "usbl", codec_options=opts, latency_s=LATENCY_S, extra=extra)
        return Frontend({"usbl": spec, "ins": SourceSpec("bytes", "vectornav")}, origin=ORIGIN)

    fe, plain = frontend({"lever_arm_body_m": ARM}), frontend({})
    ins = push_ins(fe, 9.0, 200.0)
    fix, ref = push_usbl(fe, 10.0, line), push_usbl(plain, 10.0, line)
    assert isinstance(fix, UsblFix) and isinstance(ref, UsblFix)
    assert fix.raw.startswith(b"$PSIMSSB")
    assert fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    dn, de = expected_shift(ins.heading_rad, ARM[0], ARM[1])
    assert (fix.north_m - ref.north_m, fix.east_m - ref.east_m) == pytest.approx((dn, de))


def test_rtk_reference_fix_honours_the_older_antenna_key() -> None:
    line = encode_gga(ReferenceFix("rtk", 0.0, FIX_LAT, FIX_LON, 1.0, 4, 12, 0.6))

    def frontend(extra: dict[str, Any]) -> Frontend:
        spec = SourceSpec("bytes", "gga", latency_s=0.2, extra=extra)
        return Frontend({"rtk": spec, "ins": SourceSpec("bytes", "vectornav")}, origin=ORIGIN)

    fe, plain = frontend({"antenna_lever_arm_body_m": [-0.5, 0.25, -1.2]}), frontend({})
    ins = push_ins(fe, 9.0, 300.0)
    (fix,) = fe.push(Received("rtk", 10.0, line))
    (ref,) = plain.push(Received("rtk", 10.0, line))
    assert isinstance(fix, ReferenceFix) and isinstance(ref, ReferenceFix)
    assert fix.north_m is not None and fix.east_m is not None
    assert ref.north_m is not None and ref.east_m is not None
    dn, de = expected_shift(ins.heading_rad, -0.5, 0.25)
    assert (fix.north_m - ref.north_m, fix.east_m - ref.east_m) == pytest.approx((dn, de))


# --- no heading yet ---------------------------------------------------------------------------


def test_fix_before_any_ins_frame_is_a_counted_no_fix_rejection() -> None:
    fe = make_frontend({"lever_arm_body_m": ARM})
    assert fe.heading_at(10.0) is None
    line = psonlld_line()
    item = push_usbl(fe, 10.0, line)
    assert isinstance(item, Rejection)
    assert item.reason is RejectReason.NO_FIX
    assert (item.source, item.t_host_s, item.raw) == ("usbl", 10.0, line.rstrip(b"\r\n"))
    assert "lever arm" in item.detail
    stats = fe.pipelines["usbl"].stats
    assert stats.rejected["no_fix"] == 1 and stats.decoded["usbl"] == 0
    # Once a heading is known, fixes go through (and are counted as such).
    push_ins(fe, 10.5, 90.0)
    assert isinstance(push_usbl(fe, 11.0), UsblFix)
    assert stats.rejected["no_fix"] == 1 and stats.decoded["usbl"] == 1


def test_without_a_lever_arm_no_heading_is_needed() -> None:
    fe = make_frontend()
    fix = push_usbl(fe, 10.0)
    assert isinstance(fix, UsblFix)
    assert fe.heading_at(10.0) is None  # headings are only kept when a source has an arm


def test_fix_older_than_every_heading_kept_takes_the_oldest() -> None:
    fe = make_frontend({"lever_arm_body_m": ARM}, latency_s=3.0)
    push_ins(fe, 9.0, 45.0)
    fix = push_usbl(fe, 10.0)  # valid at 7.0, before the only heading
    assert isinstance(fix, UsblFix)
    assert fe.heading_at(7.0) == pytest.approx(math.radians(45.0))


def test_heading_history_is_bounded() -> None:
    fe = make_frontend({"lever_arm_body_m": ARM})
    for k in range(31):
        push_ins(fe, float(k), float(k))  # heading k deg at k s
    assert fe.heading_at(30.0) == pytest.approx(math.radians(30.0))
    assert fe.heading_at(25.5) == pytest.approx(math.radians(25.0))
    oldest = 30.0 - HEADING_HISTORY_S
    assert fe.heading_at(oldest) == pytest.approx(math.radians(oldest))
    assert fe.heading_at(oldest - 5.0) == pytest.approx(math.radians(oldest))  # forgotten: oldest


# --- configuration ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        [1.0, 2.0],
        [1.0, 2.0, 3.0, 4.0],
        [1.0, math.nan, 0.0],
        [math.inf, 0.0, 0.0],
        ["a", 0.0, 0.0],
        "forward",
        "1,2,3",
        None,
        7.0,
        [],
    ],
    ids=[
        "two_numbers",
        "four_numbers",
        "nan",
        "inf",
        "text_item",
        "string",
        "csv_string",
        "none",
        "scalar",
        "empty",
    ],
)
@pytest.mark.parametrize("key", LEVER_ARM_KEYS)
def test_malformed_lever_arm_is_a_config_error_naming_the_source(key: str, bad: object) -> None:
    with pytest.raises(ConfigError, match=r"source 'usbl'.*" + key):
        make_frontend({key: bad})
    with pytest.raises(ConfigError, match="source 'rtk'"):
        lever_arm_of("rtk", {key: bad})


@pytest.mark.parametrize(
    "bad",
    ["123", b"123", {1: "a", 2: "b", 3: "c"}, [True, False, True]],
    ids=["str", "bytes", "dict", "bools"],
)
def test_lever_arm_of_three_characters_is_a_config_error(bad: object) -> None:
    with pytest.raises(ConfigError):
        lever_arm_of("usbl", {"lever_arm_body_m": bad})


@pytest.mark.parametrize("arm", [[0.0, 0.0, 0.0], [0.0, 0.0, 1.5], [-0.0, 0.0, -2.0], (0, 0, 3)])
def test_zero_or_purely_vertical_arm_changes_nothing(arm: object) -> None:
    assert lever_arm_of("usbl", {"lever_arm_body_m": arm}) is None
    fe = make_frontend({"lever_arm_body_m": arm})
    early = push_usbl(fe, 5.0)  # before any heading: not refused, there is nothing to move
    assert isinstance(early, UsblFix)
    push_ins(fe, 9.0, 123.0)
    fix, ref = push_usbl(fe, 10.0), plain_fix()
    assert fix == ref


def test_older_key_is_honoured_like_the_new_one() -> None:
    new = make_frontend({"lever_arm_body_m": ARM})
    old = make_frontend({"antenna_lever_arm_body_m": ARM})
    for fe in (new, old):
        push_ins(fe, 9.0, 60.0)
    a, b = push_usbl(new, 10.0), push_usbl(old, 10.0)
    assert isinstance(a, UsblFix) and a == b
    assert a != plain_fix()
    assert lever_arm_of("x", {"antenna_lever_arm_body_m": [1, -2, 3]}) == (1.0, -2.0)


def test_new_key_wins_when_both_are_given() -> None:
    extra = {"antenna_lever_arm_body_m": [9.0, 9.0, 0.0], "lever_arm_body_m": [1.0, 2.0, 0.0]}
    assert lever_arm_of("usbl", extra) == (1.0, 2.0)


def test_lever_arm_accepts_any_sequence_of_numbers() -> None:
    assert lever_arm_of("usbl", {"lever_arm_body_m": (1, 2, 3)}) == (1.0, 2.0)
    with pytest.raises(ConfigError):  # numbers, not text that looks like them
        lever_arm_of("usbl", {"lever_arm_body_m": ["0.5", "-1", "0"]})
    assert lever_arm_of("usbl", {}) is None
    assert lever_arm_of("usbl", {"other": [1, 2, 3]}) is None
