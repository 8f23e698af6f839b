"""Geodetic positions and the project's local metric frame (north/east metres from an origin).

Every position fix (USBL, RTK reference) is turned into ``north_m`` / ``east_m`` around one
origin, so the fusion works in flat metres. The frame is the **azimuthal equidistant** projection
on the WGS84 ellipsoid centred on the origin (PROJ ``aeqd``, which PROJ computes with geodesics
on the ellipsoid):

* a point's distance and azimuth *from the origin* are kept exactly:
  ``north = s cos(azimuth)``, ``east = s sin(azimuth)`` with ``s`` the geodesic distance;
* distances between two other points are stretched across the radial direction by about
  ``1 + s**2 / (6 R**2)`` (``R`` ~ 6371 km, ``s`` their distance from the origin): 0.4 ppm
  (4 mm over 10 km) at 10 km, 10 ppm at 50 km. Measured in ``tests/drivers/test_geodesy.py``;
* the round trip geodetic -> local -> geodetic is exact to well under a millimetre.

The frame is horizontal only: altitudes are carried by :class:`GeoPoint` but not projected.
:class:`UtmZone` converts WGS84 UTM grid coordinates (for sensors that report them).
Each :class:`LocalFrame` owns its own ``pyproj.Transformer`` (Transformers are not meant to be
shared between threads); the module keeps no mutable state.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pyproj
from pyproj.enums import TransformDirection
from pyproj.exceptions import ProjError

FloatArray = npt.NDArray[np.float64]

_WGS84_GEOGRAPHIC = "EPSG:4326"

#: Largest distance from the origin that :meth:`LocalFrame.to_geodetic` accepts. Beyond half the
#: Earth's circumference the projection is not one-to-one; far below that it is no longer a
#: useful "local" frame either.
MAX_LOCAL_DISTANCE_M = 10_000_000.0


def _check_lat_lon(latitude_deg: float, longitude_deg: float) -> None:
    if not (math.isfinite(latitude_deg) and -90.0 <= latitude_deg <= 90.0):
        raise ValueError(f"latitude {latitude_deg!r} deg is not in [-90, 90]")
    if not (math.isfinite(longitude_deg) and -180.0 <= longitude_deg <= 180.0):
        raise ValueError(f"longitude {longitude_deg!r} deg is not in [-180, 180]")


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A WGS84 geodetic position: degrees, and metres above the ellipsoid.

    Raises ValueError when latitude is outside [-90, 90], longitude outside [-180, 180] or
    any value is not finite.
    """

    latitude_deg: float
    longitude_deg: float
    altitude_m: float = 0.0

    def __post_init__(self) -> None:
        _check_lat_lon(self.latitude_deg, self.longitude_deg)
        if not math.isfinite(self.altitude_m):
            raise ValueError(f"altitude {self.altitude_m!r} m is not finite")


class LocalFrame:
    """North/east metres around ``origin`` (azimuthal equidistant on WGS84, see module doc).

    ``to_local`` / ``to_geodetic`` take and return plain floats; the ``_many`` forms take numpy
    arrays (any matching shapes) and return float64 arrays. Inputs that are not finite, or
    latitudes/longitudes out of range, raise ValueError.
    """

    def __init__(self, origin: GeoPoint) -> None:
        self._origin = origin
        crs = pyproj.CRS.from_proj4(
            f"+proj=aeqd +lat_0={origin.latitude_deg!r} +lon_0={origin.longitude_deg!r} "
            "+x_0=0 +y_0=0 +datum=WGS84 +units=m +no_defs"
        )
        # always_xy: geographic axes in (lon, lat) order, projected in (east, north) order.
        self._forward = pyproj.Transformer.from_crs(_WGS84_GEOGRAPHIC, crs, always_xy=True)

    def _project(self, lon: Any, lat: Any) -> tuple[Any, Any]:
        try:
            east, north = self._forward.transform(lon, lat, errcheck=True)
        except ProjError as e:
            raise ValueError(f"projection failed: {e}") from e
        return east, north

    def _inverse(self, east: Any, north: Any) -> tuple[Any, Any]:
        try:
            lon, lat = self._forward.transform(
                east, north, direction=TransformDirection.INVERSE, errcheck=True
            )
        except ProjError as e:
            raise ValueError(f"inverse projection failed: {e}") from e
        # Near the antimeridian PROJ may answer a hair beyond +-180 deg: wrap into the range
        # (what to_local accepts back), keeping +-180 itself.
        wrapped = np.where(np.abs(lon) > 180.0, (np.asarray(lon) + 180.0) % 360.0 - 180.0, lon)
        return (float(wrapped) if np.ndim(wrapped) == 0 else wrapped), lat

    @property
    def origin(self) -> GeoPoint:
        """The geodetic point at north = east = 0."""
        return self._origin

    def __repr__(self) -> str:
        return f"LocalFrame({self._origin!r})"

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north_m, east_m) of a geodetic position (degrees)."""
        _check_lat_lon(lat_deg, lon_deg)
        east, north = self._project(lon_deg, lat_deg)
        return float(north), float(east)

    def to_geodetic(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) of a local position (metres); longitude in [-180, 180]."""
        if not (math.isfinite(north_m) and math.isfinite(east_m)):
            raise ValueError(f"local position ({north_m!r}, {east_m!r}) m is not finite")
        if math.hypot(north_m, east_m) > MAX_LOCAL_DISTANCE_M:
            raise ValueError(f"local position ({north_m!r}, {east_m!r}) m is too far from origin")
        lon, lat = self._inverse(east_m, north_m)
        return float(lat), float(lon)

    def to_local_many(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Vectorised :meth:`to_local`: arrays of north_m and east_m."""
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
            raise ValueError("latitude/longitude arrays contain non-finite values")
        if np.any(np.abs(lat) > 90.0) or np.any(np.abs(lon) > 180.0):
            raise ValueError("latitude/longitude arrays contain out-of-range values")
        east, north = self._project(lon, lat)
        return np.asarray(north, dtype=np.float64), np.asarray(east, dtype=np.float64)

    def to_geodetic_many(
        self, north_m: npt.ArrayLike, east_m: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Vectorised :meth:`to_geodetic`: arrays of lat_deg and lon_deg."""
        north = np.asarray(north_m, dtype=np.float64)
        east = np.asarray(east_m, dtype=np.float64)
        if not (np.all(np.isfinite(north)) and np.all(np.isfinite(east))):
            raise ValueError("north/east arrays contain non-finite values")
        if np.any(np.hypot(north, east) > MAX_LOCAL_DISTANCE_M):
            raise ValueError("north/east arrays contain positions too far from the origin")
        lon, lat = self._inverse(east, north)
        return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)


def offset_geodetic(origin: GeoPoint, north_m: float, east_m: float) -> GeoPoint:
    """The point ``north_m`` / ``east_m`` from ``origin`` in the origin's local frame.

    Same as ``LocalFrame(origin).to_geodetic`` (geodesic of length hypot(n, e) at azimuth
    atan2(e, n)), computed with ``pyproj.Geod`` so no projection has to be built. The altitude
    is the origin's. Raises ValueError on non-finite offsets.
    """
    if not (math.isfinite(north_m) and math.isfinite(east_m)):
        raise ValueError(f"offset ({north_m!r}, {east_m!r}) m is not finite")
    distance = math.hypot(north_m, east_m)
    if distance == 0.0:
        return origin
    azimuth_deg = math.degrees(math.atan2(east_m, north_m))
    lon, lat, _ = pyproj.Geod(ellps="WGS84").fwd(
        origin.longitude_deg, origin.latitude_deg, azimuth_deg, distance
    )
    return GeoPoint(float(lat), float(lon), origin.altitude_m)


class UtmZone:
    """A WGS84 UTM zone (``"32N"``, ``"7S"``): grid easting/northing metres <-> geodetic degrees.

    Built from EPSG:326zz (north) / EPSG:327zz (south). Raises ValueError on a zone text that is
    not 1..60 followed by N or S. Like :class:`LocalFrame`, each instance owns its Transformer.
    """

    def __init__(self, zone: str) -> None:
        m = (
            re.fullmatch(r"([0-9]{1,2})([NS])", zone.strip().upper())
            if isinstance(zone, str)
            else None
        )
        if m is None or not 1 <= int(m.group(1)) <= 60:
            raise ValueError(
                f"UTM zone must be 1..60 followed by N or S (e.g. '32N'), got {zone!r}"
            )
        number, hemisphere = int(m.group(1)), m.group(2)
        self.zone = f"{number}{hemisphere}"
        epsg = (32600 if hemisphere == "N" else 32700) + number
        self._forward = pyproj.Transformer.from_crs(
            _WGS84_GEOGRAPHIC, pyproj.CRS.from_epsg(epsg), always_xy=True
        )

    def __repr__(self) -> str:
        return f"UtmZone({self.zone!r})"

    def to_grid(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(easting_m, northing_m) of a geodetic position (degrees)."""
        _check_lat_lon(lat_deg, lon_deg)
        try:
            easting, northing = self._forward.transform(lon_deg, lat_deg, errcheck=True)
        except ProjError as e:
            raise ValueError(f"UTM projection failed: {e}") from e
        return float(easting), float(northing)

    def to_geodetic(self, easting_m: float, northing_m: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) of a grid position; ValueError when not finite or off the grid."""
        if not (math.isfinite(easting_m) and math.isfinite(northing_m)):
            raise ValueError(f"UTM position ({easting_m!r}, {northing_m!r}) is not finite")
        if not (0.0 <= easting_m <= 1_000_000.0 and 0.0 <= northing_m <= 10_000_000.0):
            raise ValueError(f"UTM position ({easting_m!r}, {northing_m!r}) m is off the grid")
        try:
            lon, lat = self._forward.transform(
                easting_m, northing_m, direction=TransformDirection.INVERSE, errcheck=True
            )
        except ProjError as e:
            raise ValueError(f"inverse UTM projection failed: {e}") from e
        lat, lon = float(lat), float(lon)
        _check_lat_lon(lat, lon)
        return lat, lon
