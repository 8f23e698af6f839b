"""MAVLink builders: fields as documented, GPS time, ArduPilot's NED, wire round trips."""

from __future__ import annotations

import calendar
import io
import math
from datetime import UTC, datetime, timedelta

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.fusion.solution import NavSolution
from companion.mavlink.config import PosErrRule
from companion.mavlink.geo import (
    ARDUPILOT_SCALING_M_PER_E7,
    VehicleFrame,
    ardupilot_ne,
    ardupilot_offset,
)
from companion.mavlink.gpstime import gps_minus_utc_s, gps_week_time, unix_from_gps_week_time
from companion.mavlink.messages import (
    DOP_UNKNOWN,
    HDOP_MAX,
    YAW_VARIANCE_UNKNOWN_RAD2,
    GpsQualityMap,
    ardupilot_errors,
    build_gps_input,
    build_heartbeat,
    build_request_message,
    build_set_gps_global_origin,
    build_set_message_interval,
    build_statustext,
    build_vision_position_estimate,
    build_vision_speed_estimate,
    inflate,
    message_interval_us,
    origin_from_message,
    vision_covariance,
)
from drivers.geodesy import GeoPoint, LocalFrame

ORIGIN = GeoPoint(45.0, 10.0, 0.0)
FRAME = LocalFrame(ORIGIN)  # built once: a LocalFrame costs ~15 ms
QUALITY = GpsQualityMap()
F = mav2.GPS_INPUT_IGNORE_FLAG_ALT  # shorthand below
T_2017 = calendar.timegm((2017, 1, 1, 0, 0, 0))


def roundtrip(msg: mav2.MAVLink_message) -> mav2.MAVLink_message:
    """Pack with one MAVLink object (v2 framing), parse with another."""
    out = io.BytesIO()
    tx = mav2.MAVLink(out, srcSystem=1, srcComponent=197)
    tx.send(msg)
    raw = out.getvalue()
    assert raw[0] == 0xFD  # MAVLink 2 framing from the v20 dialect module
    rx = mav2.MAVLink(None, srcSystem=2, srcComponent=1)
    msgs = rx.parse_buffer(raw)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def sol(**kw: object) -> NavSolution:
    base: dict[str, object] = {
        "t_valid_s": 100.0,
        "north_m": 12.5,
        "east_m": -7.25,
        "down_m": 3.0,
        "variance_ned_m2": (0.81, 0.64, 0.0004),
    }
    base.update(kw)
    return NavSolution.from_variances(**base)  # type: ignore[arg-type]


# ---------------------------------------------------------------- NavSolution


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"north_m": math.nan}, "north_m"),
        ({"t_valid_s": math.inf}, "t_valid_s"),
        ({"variance_ned_m2": (-1.0, 1.0, 1.0)}, "negative"),
        ({"heading_rad": 1.0}, "heading"),
        ({"velocity_ned_mps": (1.0, 0.0, 0.0)}, "velocity"),
        (
            {"velocity_ned_mps": (1.0, 0.0, 0.0), "velocity_variance_ned_m2s2": (1.0, -1.0, 1.0)},
            "negative",
        ),
    ],
)
def test_navsolution_rejects_bad_input(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        sol(**kw)


_num = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e308, -1e308, 1e-320]),
)


def _construct(fn: object, args: tuple[object, ...]) -> tuple[str, object]:
    try:
        return "ok", fn(*args)  # type: ignore[operator]
    except (ValueError, TypeError, OverflowError) as e:
        return type(e).__name__, str(e)


@settings(max_examples=400, deadline=None)
@given(
    t=_num,
    ne=st.tuples(_num, _num),
    down=st.one_of(st.none(), _num),
    cov=st.tuples(_num, _num, _num, _num, _num, _num, _num, _num, _num),
    symmetric=st.booleans(),
    heading=st.one_of(st.none(), st.tuples(_num, _num)),
    velocity=st.one_of(
        st.none(), st.tuples(st.tuples(_num, _num, _num), st.tuples(_num, _num, _num))
    ),
    flags=st.tuples(st.booleans(), st.booleans()),
)
def test_trusted_solution_equals_the_checked_one(
    t: float,
    ne: tuple[float, float],
    down: float | None,
    cov: tuple[float, ...],
    symmetric: bool,
    heading: tuple[float, float] | None,
    velocity: tuple[tuple[float, ...], tuple[float, ...]] | None,
    flags: tuple[bool, bool],
) -> None:
    """The navigation core's fast constructor gives the constructor's solution, or its error."""
    a, b, c, d, e, f, g, h, i = cov
    if symmetric:  # the core's case (and the one the fast path takes)
        a, e, i = abs(a), abs(e), abs(i)
        d, g, h = b, c, f
    matrix = ((a, b, c), (d, e, f), (g, h, i))
    hd, hv = heading if heading is not None else (None, None)
    vel, var = velocity if velocity is not None else (None, None)
    args = (t, ne[0], ne[1], down, matrix, hd, hv, vel, var, flags[0], flags[1])
    want = _construct(NavSolution, args)
    got = _construct(NavSolution.trusted, args)
    assert got[0] == want[0]
    if want[0] == "ok":
        assert repr(got[1]) == repr(want[1])
    else:
        assert got[1] == want[1]


def test_trusted_solution_keeps_the_types() -> None:
    import numpy as np

    cov = ((np.float64(0.5), 0.1, 0.0), (0.1, 0.4, 0.0), (0.0, 0.0, 0.0025))
    s = NavSolution.trusted(1.0, np.float64(2.0), 3.0, 4.0, cov, 0.1, 0.01, (1, 2, 3), (1, 1, 1))
    assert s == NavSolution(1.0, np.float64(2.0), 3.0, 4.0, cov, 0.1, 0.01, (1, 2, 3), (1, 1, 1))
    assert type(s.covariance_ned_m2[0][0]) is float and type(s.velocity_ned_mps[0]) is float  # type: ignore[index]


def test_navsolution_covariance_checks() -> None:
    good = ((1.0, 0.5, 0.0), (0.5, 1.0, 0.0), (0.0, 0.0, 0.01))
    NavSolution(1.0, 0.0, 0.0, 1.0, good)
    with pytest.raises(ValueError, match="symmetric"):
        NavSolution(1.0, 0.0, 0.0, 1.0, ((1.0, 0.5, 0.0), (0.4, 1.0, 0.0), (0.0, 0.0, 0.01)))
    with pytest.raises(ValueError, match="exceeds"):
        NavSolution(1.0, 0.0, 0.0, 1.0, ((1.0, 2.0, 0.0), (2.0, 1.0, 0.0), (0.0, 0.0, 0.01)))
    # Unknown depth: the z row may be NaN, it is ignored.
    nan_z = ((1.0, 0.0, math.nan), (0.0, 1.0, math.nan), (math.nan, math.nan, math.nan))
    s = NavSolution(1.0, 0.0, 0.0, None, nan_z)
    assert s.down_variance_m2 is None


def test_horizontal_sigma_is_worst_axis() -> None:
    assert sol(variance_ned_m2=(4.0, 1.0, 0.0)).horizontal_sigma_m == pytest.approx(2.0)
    # Correlated: eigenvalues of [[2, 1], [1, 2]] are 3 and 1.
    s = NavSolution(1.0, 0.0, 0.0, 0.0, ((2.0, 1.0, 0.0), (1.0, 2.0, 0.0), (0.0, 0.0, 0.0)))
    assert s.horizontal_sigma_m == pytest.approx(math.sqrt(3.0))


def test_inflate_grows_horizontal_only_and_drops_velocity() -> None:
    s = sol(
        velocity_ned_mps=(0.5, 0.0, 0.1),
        velocity_variance_ned_m2s2=(0.01, 0.01, 0.01),
        reset=True,
    )
    i = inflate(s, age_s=4.0, growth_mps=0.5)
    assert i.covariance_ned_m2[0][0] == pytest.approx(0.81 + 4.0)
    assert i.covariance_ned_m2[1][1] == pytest.approx(0.64 + 4.0)
    assert i.covariance_ned_m2[2][2] == pytest.approx(0.0004)
    assert i.velocity_ned_mps is None and not i.reset
    assert (i.north_m, i.east_m, i.down_m) == (s.north_m, s.east_m, s.down_m)


# ---------------------------------------------------------------- GPS time


def test_gps_week_known_instants() -> None:
    # The GPS epoch itself, and the second week rollover (week 2048 began at
    # 2019-04-06 23:59:42 UTC, 18 leap seconds after the epoch).
    assert gps_week_time(calendar.timegm((1980, 1, 6, 0, 0, 0))) == (0, 0)
    assert gps_week_time(calendar.timegm((2019, 4, 6, 23, 59, 42))) == (2048, 0)
    assert gps_week_time(calendar.timegm((2019, 4, 6, 23, 59, 41))) == (2047, 604_799_000)
    # 2017-01-01 (a Sunday): week 1930 began 18 s of GPS time earlier, in UTC 23:59:42.
    assert gps_week_time(T_2017) == (1930, 18_000)
    assert gps_week_time(T_2017 + 0.1234) == (1930, 18_123)


def test_leap_seconds_table() -> None:
    assert gps_minus_utc_s(calendar.timegm((1981, 6, 30, 23, 59, 59))) == 0
    assert gps_minus_utc_s(calendar.timegm((1981, 7, 1, 0, 0, 0))) == 1
    assert gps_minus_utc_s(calendar.timegm((1999, 1, 1, 0, 0, 0))) == 13
    assert gps_minus_utc_s(T_2017 - 1) == 17
    assert gps_minus_utc_s(T_2017) == 18
    with pytest.raises(ValueError):
        gps_week_time(0.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=3.2e8, max_value=4.0e9))
def test_gps_week_matches_datetime_and_inverts(unix_s: float) -> None:
    week, ms = gps_week_time(unix_s)
    epoch = datetime(1980, 1, 6, tzinfo=UTC)
    t = datetime.fromtimestamp(round(unix_s * 1e6) / 1e6, UTC)
    gps = (t - epoch) + timedelta(seconds=gps_minus_utc_s(unix_s))
    total_ms = gps // timedelta(milliseconds=1)
    assert (week, ms) == divmod(total_ms, 604_800_000)
    assert unix_from_gps_week_time(week, ms) == pytest.approx(unix_s, abs=1.1e-3)


# ---------------------------------------------------------------- ArduPilot's NED


def test_ardupilot_scaling_constant() -> None:
    # ArduPilot's LOCATION_SCALING_FACTOR.
    assert pytest.approx(0.011131884502145034, rel=1e-15) == ARDUPILOT_SCALING_M_PER_E7


def test_ardupilot_ne_formula_and_sphere_vs_ellipsoid() -> None:
    n, e = ardupilot_ne(ORIGIN, 45.001, 10.001)
    assert n == pytest.approx(10_000 * ARDUPILOT_SCALING_M_PER_E7)
    assert e == pytest.approx(10_000 * ARDUPILOT_SCALING_M_PER_E7 * math.cos(math.radians(45.0005)))
    # Our frame is on the ellipsoid: 100 m north of the origin is ~100.17 m in ArduPilot's.
    lat, lon = FRAME.to_geodetic(100.0, 0.0)
    n_ap, _ = ardupilot_ne(ORIGIN, lat, lon)
    assert 100.1 < n_ap < 100.25


@settings(max_examples=200, deadline=None)
@given(
    st.floats(min_value=-70.0, max_value=70.0),
    st.floats(min_value=-179.0, max_value=179.0),
    st.floats(min_value=-5000.0, max_value=5000.0),
    st.floats(min_value=-5000.0, max_value=5000.0),
)
def test_ardupilot_offset_inverts_ne(lat: float, lon: float, n: float, e: float) -> None:
    o = GeoPoint(lat, lon)
    plat, plon = ardupilot_offset(o, n, e)
    n2, e2 = ardupilot_ne(o, plat, plon)
    assert n2 == pytest.approx(n, abs=1e-6)
    assert e2 == pytest.approx(e, abs=1e-6)


def test_vehicle_frame_reproduces_our_geodetic_position() -> None:
    vehicle = GeoPoint(45.0003, 9.9996, 1.5)  # ~50 m from ours, 1.5 m higher
    vf = VehicleFrame(FRAME, vehicle)
    for n, e, d in [(0.0, 0.0, 0.0), (250.0, -130.0, 12.0), (-3000.0, 4000.0, 80.0)]:
        x, y, z = vf.vehicle_ned(n, e, d)
        lat, lon = ardupilot_offset(vehicle, x, y)
        want_lat, want_lon = FRAME.to_geodetic(n, e)
        assert lat == pytest.approx(want_lat, abs=1e-9)
        assert lon == pytest.approx(want_lon, abs=1e-9)
        assert z == pytest.approx(d + 1.5)


# ---------------------------------------------------------------- GPS_INPUT


def test_gps_input_fields() -> None:
    s = sol(
        velocity_ned_mps=(0.5, -0.25, 0.05),
        velocity_variance_ned_m2s2=(0.0004, 0.0009, 0.0001),
        heading_rad=math.radians(90.0),
        heading_variance_rad2=0.01,
    )
    m = build_gps_input(
        s,
        FRAME,
        unix_valid_s=T_2017 + 0.5,
        gps_week=1930,
        gps_week_ms=18_500,
        quality=QUALITY,
        gps_id=1,
        send_yaw=True,
    )
    m = roundtrip(m)
    lat, lon = FRAME.to_geodetic(12.5, -7.25)
    assert abs(m.lat * 1e-7 - lat) <= 0.5e-7 and abs(m.lon * 1e-7 - lon) <= 0.5e-7
    assert m.time_usec == round((T_2017 + 0.5) * 1e6)
    assert (m.time_week, m.time_week_ms, m.gps_id) == (1930, 18_500, 1)
    assert m.fix_type == mav2.GPS_FIX_TYPE_3D_FIX
    assert m.ignore_flags == mav2.GPS_INPUT_IGNORE_FLAG_VDOP
    assert m.vdop == DOP_UNKNOWN
    assert m.alt == pytest.approx(-3.0)
    assert m.horiz_accuracy == pytest.approx(0.9)  # sqrt(max(0.81, 0.64))
    assert m.vert_accuracy == pytest.approx(0.02)
    assert m.hdop == pytest.approx(0.9)
    assert m.satellites_visible == 10
    assert (m.vn, m.ve, m.vd) == pytest.approx((0.5, -0.25, 0.05))
    assert m.speed_accuracy == pytest.approx(0.03)
    assert m.yaw == 9000  # an extension field: carried by MAVLink 2


def test_gps_input_ignores_what_we_do_not_know() -> None:
    nan_z = ((0.25, 0.0, math.nan), (0.0, 0.25, math.nan), (math.nan, math.nan, math.nan))
    s = NavSolution(1.0, 0.0, 0.0, None, nan_z, heading_rad=0.0, heading_variance_rad2=0.1)
    m = build_gps_input(
        s, FRAME, unix_valid_s=T_2017, gps_week=1, gps_week_ms=2, quality=QUALITY, send_yaw=True
    )
    want = (
        mav2.GPS_INPUT_IGNORE_FLAG_VDOP
        | mav2.GPS_INPUT_IGNORE_FLAG_ALT
        | mav2.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
        | mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
        | mav2.GPS_INPUT_IGNORE_FLAG_VEL_VERT
        | mav2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
    )
    assert m.ignore_flags == want
    assert m.yaw == 36000  # north is 36000: 0 would mean "no yaw"
    no_yaw = build_gps_input(
        s, FRAME, unix_valid_s=T_2017, gps_week=1, gps_week_ms=2, quality=QUALITY
    )
    assert no_yaw.yaw == 0


@pytest.mark.parametrize(
    "sigma, sats, hdop",
    [(0.5, 10, 0.5), (2.5, 10, 2.5), (2.6, 4, 2.6), (40.0, 4, 40.0), (500.0, 4, HDOP_MAX)],
)
def test_gps_quality_mapping(sigma: float, sats: int, hdop: float) -> None:
    s = sol(variance_ned_m2=(sigma**2, 0.0, 0.01))
    m = build_gps_input(s, FRAME, unix_valid_s=T_2017, gps_week=1, gps_week_ms=2, quality=QUALITY)
    assert m.satellites_visible == sats
    assert m.hdop == pytest.approx(hdop)
    # EKF3's checks (HDOP <= 2.5 and >= 6 satellites) pass together or fail together.
    assert (m.hdop <= 2.5) == (m.satellites_visible >= 6)


# ---------------------------------------------------------------- VISION_*


def test_vision_covariance_layout_and_what_ardupilot_reads() -> None:
    c = ((0.81, 0.1, 0.01), (0.1, 0.64, 0.01), (0.01, 0.01, 0.0004))
    s = NavSolution(1.0, 0.0, 0.0, 2.0, c)
    sigma = s.horizontal_sigma_m  # the worst horizontal axis: sqrt(0.8655...) m
    assert sigma == pytest.approx(math.sqrt(0.725 + math.sqrt(0.085**2 + 0.01)))
    for rule in PosErrRule:
        cov = vision_covariance(s, 0.05, rule)
        assert len(cov) == 21 and all(math.isfinite(v) for v in cov)
        # Only the position block, roll/pitch (0) and yaw: attitude cross terms stay 0.
        assert all(cov[k] == 0.0 for k in range(21) if k not in (0, 1, 2, 6, 7, 11, 20))
        # The estimator's shape is kept (one factor on the horizontal block) ...
        assert cov[1] / cov[0] == pytest.approx(0.1 / 0.81) and cov[6] / cov[0] == pytest.approx(
            0.64 / 0.81
        )
        assert cov[11] == pytest.approx(0.0004)  # the honest depth variance
        # ... and ArduPilot's one number is our sigma, its angle error our yaw sigma.
        pos_err, ang_err = ardupilot_errors(cov, rule)
        assert pos_err == pytest.approx(sigma, rel=1e-12)
        assert ang_err == pytest.approx(math.sqrt(0.05), rel=1e-12)
    cb = vision_covariance(s, 0.05, PosErrRule.CBRT)
    assert (cb[0] ** 2 + cb[6] ** 2 + cb[11] ** 2) ** (1 / 3) == pytest.approx(sigma)
    sq = vision_covariance(s, 0.05, PosErrRule.SQRT)
    assert math.sqrt(sq[0] + sq[6] + sq[11]) == pytest.approx(sigma)
    # The variances sent as they are (the old layout): ArduPilot 4.5 reads 1.02 m, not 0.925.
    as_is = (0.81**2 + 0.64**2 + 0.0004**2) ** (1 / 3)
    assert as_is == pytest.approx(1.0214, abs=1e-4)
    assert sigma == pytest.approx(0.9253, abs=1e-4)


@pytest.mark.parametrize("rule", list(PosErrRule))
@pytest.mark.parametrize("sigma", [0.001, 0.01, 0.05, 0.3, 1.0, 7.0, 99.0])
def test_vision_covariance_matches_ardupilot_at_every_scale(rule: PosErrRule, sigma: float) -> None:
    """Tiny sigmas too: a depth variance that alone exceeds what posErr allows is cut."""
    s = NavSolution.from_variances(1.0, 0.0, 0.0, 2.0, (sigma**2, 0.25 * sigma**2, 0.0025))
    cov = vision_covariance(s, math.radians(2.0) ** 2, rule)
    pos_err, ang_err = ardupilot_errors(cov, rule)
    assert pos_err == pytest.approx(sigma, rel=1e-9)
    assert ang_err == pytest.approx(math.radians(2.0), rel=1e-9)
    assert 0.0 <= cov[11] <= 0.0025 and cov[6] == pytest.approx(0.25 * cov[0])


def test_vision_position_estimate_on_the_wire() -> None:
    vf = VehicleFrame(FRAME, ORIGIN)
    s = sol(heading_rad=math.radians(350.0), heading_variance_rad2=0.002)
    m = roundtrip(
        build_vision_position_estimate(s, vf, unix_valid_s=T_2017 + 1.25, reset_counter=257)
    )
    x, y, z = vf.vehicle_ned(12.5, -7.25, 3.0)
    assert (m.x, m.y, m.z) == pytest.approx((x, y, z), abs=1e-3)
    assert m.usec == round((T_2017 + 1.25) * 1e6)
    assert m.yaw == pytest.approx(math.radians(-10.0), abs=1e-6)
    # Extension fields (covariance, reset_counter) survive MAVLink 2 packing.
    assert m.reset_counter == 1  # 257 mod 256
    want = vision_covariance(s, 0.002)
    assert list(m.covariance) == pytest.approx(want, rel=1e-6)
    assert ardupilot_errors(m.covariance, PosErrRule.CBRT)[0] == pytest.approx(0.9, rel=1e-6)


def test_vision_position_yaw_fallbacks() -> None:
    vf = VehicleFrame(FRAME, ORIGIN)
    s = sol()
    m = build_vision_position_estimate(
        s,
        vf,
        unix_valid_s=T_2017,
        reset_counter=0,
        attitude_rad=(0.1, -0.2, 1.5),
        attitude_yaw_variance_rad2=0.003,
    )
    assert (m.roll, m.pitch, m.yaw) == pytest.approx((0.1, -0.2, 1.5))
    # angErr (cbrt of c20^2) is the fallback's yaw sigma.
    assert ardupilot_errors(m.covariance, PosErrRule.CBRT)[1] == pytest.approx(math.sqrt(0.003))
    m = build_vision_position_estimate(s, vf, unix_valid_s=T_2017, reset_counter=0)
    assert (m.roll, m.pitch, m.yaw) == (0.0, 0.0, 0.0)
    # "Unknown" yaw: angErr pi rad, which ArduPilot clamps to its 1.5 rad "no information".
    assert ardupilot_errors(m.covariance, PosErrRule.CBRT)[1] == pytest.approx(
        math.sqrt(YAW_VARIANCE_UNKNOWN_RAD2), rel=1e-6
    )
    nan_z = ((0.25, 0.0, math.nan), (0.0, 0.25, math.nan), (math.nan, math.nan, math.nan))
    with pytest.raises(ValueError, match="down_m"):
        build_vision_position_estimate(
            NavSolution(1.0, 0.0, 0.0, None, nan_z), vf, unix_valid_s=T_2017, reset_counter=0
        )


def test_vision_speed_estimate() -> None:
    s = sol(velocity_ned_mps=(0.3, 0.4, -0.1), velocity_variance_ned_m2s2=(0.01, 0.02, 0.03))
    m = roundtrip(build_vision_speed_estimate(s, unix_valid_s=T_2017, reset_counter=3))
    assert (m.x, m.y, m.z) == pytest.approx((0.3, 0.4, -0.1))
    assert m.covariance == pytest.approx([0.01, 0, 0, 0, 0.02, 0, 0, 0, 0.03])
    assert m.reset_counter == 3
    with pytest.raises(ValueError):
        build_vision_speed_estimate(sol(), unix_valid_s=T_2017, reset_counter=0)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(min_value=-900.0, max_value=900.0),
    st.floats(min_value=-900.0, max_value=900.0),
    st.floats(min_value=0.0, max_value=300.0),
    st.floats(min_value=1e-4, max_value=1e4),
    st.integers(min_value=0, max_value=10_000),
)
def test_wire_roundtrip_property(n: float, e: float, d: float, var: float, reset: int) -> None:
    s = NavSolution.from_variances(5.0, n, e, d, (var, var * 0.5, 1e-4))
    gps = roundtrip(
        build_gps_input(
            s, FRAME, unix_valid_s=T_2017, gps_week=1930, gps_week_ms=1, quality=QUALITY
        )
    )
    lat, lon = FRAME.to_geodetic(n, e)
    assert abs(gps.lat * 1e-7 - lat) <= 0.51e-7 and abs(gps.lon * 1e-7 - lon) <= 0.51e-7
    assert gps.horiz_accuracy == pytest.approx(math.sqrt(var), rel=1e-6)
    vf = VehicleFrame(FRAME, ORIGIN)
    vpe = roundtrip(build_vision_position_estimate(s, vf, unix_valid_s=T_2017, reset_counter=reset))
    assert (vpe.x, vpe.y, vpe.z) == pytest.approx(vf.vehicle_ned(n, e, d), abs=1e-3)
    assert vpe.reset_counter == reset % 256
    pos_err, _ = ardupilot_errors(vpe.covariance, PosErrRule.CBRT)
    assert pos_err == pytest.approx(math.sqrt(var), rel=1e-5)  # float32 on the wire


# ---------------------------------------------------------------- small messages


def test_heartbeat_is_an_onboard_controller() -> None:
    m = roundtrip(build_heartbeat(mav2.MAV_STATE_ACTIVE))
    assert m.type == mav2.MAV_TYPE_ONBOARD_CONTROLLER
    assert m.autopilot == mav2.MAV_AUTOPILOT_INVALID
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)


def test_command_builders() -> None:
    m = roundtrip(build_set_message_interval(1, 1, 30, 10.0, confirmation=2))
    assert (m.command, m.param1, m.param2, m.confirmation) == (511, 30.0, 100_000.0, 2)
    assert message_interval_us(4.0) == 250_000
    assert message_interval_us(0.0) == -1
    r = roundtrip(build_request_message(1, 1, 49))
    assert (r.command, r.param1, r.target_system, r.target_component) == (512, 49.0, 1, 1)


def test_set_origin_altitude_in_millimetres() -> None:
    o = GeoPoint(45.1234567, -10.7654321, -2.345)
    m = roundtrip(build_set_gps_global_origin(1, o, T_2017))
    assert (m.latitude, m.longitude, m.altitude) == (451234567, -107654321, -2345)
    back = origin_from_message(mav2.MAVLink_gps_global_origin_message(451234567, -107654321, -2345))
    assert back == o


def test_statustext_chunks() -> None:
    one = build_statustext(4, "DVL lost bottom lock", 7)
    assert len(one) == 1 and one[0].id == 0 and one[0].text == "DVL lost bottom lock"
    long = "x" * 120
    parts = [roundtrip(p) for p in build_statustext(6, long, 7)]
    assert [p.chunk_seq for p in parts] == [0, 1, 2]
    assert {p.id for p in parts} == {7}
    assert "".join(p.text for p in parts) == long
    exact = build_statustext(6, "y" * 100, 8)  # a full last chunk needs an empty terminator
    assert [len(p.text) for p in exact] == [50, 50, 0]
    assert roundtrip(build_statustext(6, "é", 1)[0]).text == "?"
    with pytest.raises(ValueError):
        build_statustext(9, "bad severity", 1)
