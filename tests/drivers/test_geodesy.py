"""The local metric frame: round trips, agreement with independent calculations, edge cases."""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.geodesy import GeoPoint, LocalFrame, offset_geodetic

GEOD = pyproj.Geod(ellps="WGS84")

# WGS84 constants for the hand-written ECEF/ENU check (independent of PROJ).
A_M = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)

latitudes = st.floats(min_value=-80.0, max_value=80.0)
longitudes = st.floats(min_value=-180.0, max_value=180.0)
offsets_10km = st.floats(min_value=-7000.0, max_value=7000.0)  # hypot <= 9.9 km


def ecef(lat_deg: float, lon_deg: float, h_m: float = 0.0) -> np.ndarray:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = A_M / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
    return np.array(
        [
            (n + h_m) * math.cos(lat) * math.cos(lon),
            (n + h_m) * math.cos(lat) * math.sin(lon),
            (n * (1.0 - E2) + h_m) * math.sin(lat),
        ]
    )


def enu_north_east(origin: GeoPoint, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """Topocentric (tangent-plane) north/east of a point, by hand."""
    lat0, lon0 = math.radians(origin.latitude_deg), math.radians(origin.longitude_deg)
    d = ecef(lat_deg, lon_deg) - ecef(origin.latitude_deg, origin.longitude_deg)
    east = -math.sin(lon0) * d[0] + math.cos(lon0) * d[1]
    north = (
        -math.sin(lat0) * math.cos(lon0) * d[0]
        - math.sin(lat0) * math.sin(lon0) * d[1]
        + math.cos(lat0) * d[2]
    )
    return north, east


@pytest.mark.parametrize(
    ("lat", "lon", "alt"),
    [
        (91.0, 0.0, 0.0),
        (-90.5, 0.0, 0.0),
        (0.0, 180.5, 0.0),
        (math.nan, 0.0, 0.0),
        (0.0, math.inf, 0.0),
        (0.0, 0.0, math.nan),
    ],
)
def test_geopoint_rejects_out_of_range(lat: float, lon: float, alt: float) -> None:
    with pytest.raises(ValueError):
        GeoPoint(lat, lon, alt)


def test_origin_maps_to_zero() -> None:
    frame = LocalFrame(GeoPoint(59.9, 10.7, 12.0))
    n, e = frame.to_local(59.9, 10.7)
    assert abs(n) < 1e-9 and abs(e) < 1e-9
    assert frame.origin == GeoPoint(59.9, 10.7, 12.0)


def test_axes_point_north_and_east() -> None:
    frame = LocalFrame(GeoPoint(45.0, 7.0))
    n, e = frame.to_local(45.001, 7.0)
    assert 110.0 < n < 112.0 and abs(e) < 1e-6
    n, e = frame.to_local(45.0, 7.001)
    assert abs(n) < 0.01 and 78.0 < e < 79.5  # 111.3 km * cos(45 deg) per degree


@settings(max_examples=60, deadline=None)
@given(
    latitudes, longitudes, st.lists(st.tuples(offsets_10km, offsets_10km), min_size=5, max_size=10)
)
def test_round_trips_within_10_km_below_1mm(
    lat0: float, lon0: float, offsets: list[tuple[float, float]]
) -> None:
    """local -> geodetic -> local and geodetic -> local -> geodetic, both < 1 mm.

    (Several offsets per origin: building a frame costs ~15 ms, a conversion ~5 us.)"""
    frame = LocalFrame(GeoPoint(lat0, lon0))
    for north, east in offsets:
        lat, lon = frame.to_geodetic(north, east)
        n2, e2 = frame.to_local(lat, lon)
        assert math.hypot(n2 - north, e2 - east) < 1e-3
        lat2, lon2 = frame.to_geodetic(n2, e2)
        _, _, dist = GEOD.inv(lon, lat, lon2, lat2)
        assert dist < 1e-3


@pytest.mark.parametrize(
    ("origin", "target"),
    [
        (GeoPoint(28.8, -87.8), (28.81148, -87.80926)),
        (GeoPoint(-33.9, 18.4), (-33.95, 18.45)),
        (GeoPoint(78.2, 15.6), (78.25, 15.9)),  # Svalbard: meridians converge
        (GeoPoint(0.0, 179.99), (0.01, -179.99)),  # across the antimeridian
        (GeoPoint(-0.005, 0.0), (0.005, 0.0)),  # across the equator
    ],
)
def test_matches_geodesic_distance_and_azimuth(
    origin: GeoPoint, target: tuple[float, float]
) -> None:
    """north = s cos(az), east = s sin(az) with pyproj.Geod's inverse geodesic."""
    frame = LocalFrame(origin)
    n, e = frame.to_local(*target)
    az, _, s = GEOD.inv(origin.longitude_deg, origin.latitude_deg, target[1], target[0])
    assert n == pytest.approx(s * math.cos(math.radians(az)), abs=1e-3)
    assert e == pytest.approx(s * math.sin(math.radians(az)), abs=1e-3)


@pytest.mark.parametrize(("distance_m", "tolerance_m"), [(1000.0, 1e-4), (10_000.0, 1e-2)])
@pytest.mark.parametrize("origin", [GeoPoint(28.8, -87.8), GeoPoint(63.4, 10.4)])
def test_close_to_hand_computed_tangent_plane(
    origin: GeoPoint, distance_m: float, tolerance_m: float
) -> None:
    """Against an independent ECEF -> ENU calculation: the two frames differ only by the
    curvature term s**3 / (6 R**2) (4 mm at 10 km, 4 um at 1 km)."""
    frame = LocalFrame(origin)
    for az_deg in range(0, 360, 30):
        n0 = distance_m * math.cos(math.radians(az_deg))
        e0 = distance_m * math.sin(math.radians(az_deg))
        lat, lon = frame.to_geodetic(n0, e0)
        n1, e1 = enu_north_east(origin, lat, lon)
        assert math.hypot(n1 - n0, e1 - e0) < tolerance_m


def test_distance_distortion_at_10_km_below_1_ppm() -> None:
    """Two points 10 km from the origin and 1 km apart across the radial direction: the flat
    distance in the frame and the geodesic distance agree to < 1 ppm (expected ~0.4 ppm)."""
    origin = GeoPoint(28.8, -87.8)
    frame = LocalFrame(origin)
    pts = [(10_000.0, -500.0), (10_000.0, 500.0)]
    (la1, lo1), (la2, lo2) = (frame.to_geodetic(n, e) for n, e in pts)
    _, _, s = GEOD.inv(lo1, la1, lo2, la2)
    flat = math.dist(pts[0], pts[1])
    assert abs(flat - s) / s < 1e-6


def test_vectorised_matches_scalar() -> None:
    frame = LocalFrame(GeoPoint(28.8, -87.8))
    rng = np.random.default_rng(1)
    north = rng.uniform(-5000, 5000, 50)
    east = rng.uniform(-5000, 5000, 50)
    lat, lon = frame.to_geodetic_many(north, east)
    assert lat.shape == (50,) and lon.dtype == np.float64
    for i in range(50):
        assert (lat[i], lon[i]) == pytest.approx(frame.to_geodetic(north[i], east[i]), abs=1e-12)
    n2, e2 = frame.to_local_many(lat, lon)
    np.testing.assert_allclose(n2, north, atol=1e-6)
    np.testing.assert_allclose(e2, east, atol=1e-6)


def test_offset_geodetic_matches_local_frame() -> None:
    origin = GeoPoint(28.8, -87.8, -3.0)
    frame = LocalFrame(origin)
    for n, e in [(0.0, 0.0), (100.0, -40.0), (-2500.0, 7000.0)]:
        p = offset_geodetic(origin, n, e)
        assert (p.latitude_deg, p.longitude_deg) == pytest.approx(
            frame.to_geodetic(n, e), abs=1e-10
        )
        assert p.altitude_m == -3.0


def test_frames_do_not_share_state() -> None:
    a = LocalFrame(GeoPoint(10.0, 20.0))
    before = a.to_local(10.01, 20.01)
    b = LocalFrame(GeoPoint(-40.0, -70.0))
    b.to_local(-40.01, -70.01)
    assert a.to_local(10.01, 20.01) == before
    assert b.to_local(10.01, 20.01) != before


@pytest.mark.parametrize(
    "call",
    [
        lambda f: f.to_local(90.5, 0.0),
        lambda f: f.to_local(0.0, math.nan),
        lambda f: f.to_geodetic(math.inf, 0.0),
        lambda f: f.to_geodetic(2e7, 0.0),  # beyond the frame's domain
        lambda f: f.to_local_many(np.array([1.0, math.nan]), np.array([1.0, 1.0])),
        lambda f: f.to_local_many(np.array([1.0, 95.0]), np.array([1.0, 1.0])),
        lambda f: f.to_geodetic_many(np.array([1.0, math.nan]), np.array([1.0, 1.0])),
        lambda f: offset_geodetic(f.origin, math.nan, 0.0),
    ],
)
def test_bad_input_raises_value_error(call: object) -> None:
    frame = LocalFrame(GeoPoint(0.0, 0.0))
    with pytest.raises(ValueError):
        call(frame)  # type: ignore[operator]
