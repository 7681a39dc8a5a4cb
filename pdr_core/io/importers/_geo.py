"""Geodetic coordinates (WGS84 latitude, longitude) -> local metres east and north of an origin, and back.

The conversion is the exact one onto the plane tangent to the WGS84 ellipsoid at the origin: both points go to
Earth-centred Earth-fixed coordinates and their difference is rotated into the origin's east-north-up axes.
Its accuracy as a map of the ground, for a point at a distance ``d`` from the origin (Earth radius ``R``):

- east and north are the tangent-plane coordinates, shorter than the distance along the ground by about
  ``d^3 / (6 R^2)``: 0.5 mm at 5 km, 4 mm at 10 km, 0.5 m at 50 km;
- a height difference ``dh`` between the two points leans them by ``dh * d / R``: 8 cm for 100 m at 5 km, so the
  heights used here are those of the fixes themselves (set them to 0 to ignore them);
- the tangent plane's own up coordinate drops by ``d^2 / (2 R)`` (2 m at 5 km): a height is therefore taken as the
  difference of the altitudes (:func:`enu_from_geodetic` returns that), never as the plane's up.

Over the few kilometres of a walk these errors are far below those of a phone's GPS (metres).
"""

from __future__ import annotations

import numpy as np

WGS84_A_M = 6378137.0  # semi-major axis
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
MEAN_EARTH_RADIUS_M = 6371008.8  # IUGG mean radius (2a + b) / 3, the usual radius of the haversine formula


def geodetic_to_ecef(lat_deg, lon_deg, h_m=0.0) -> np.ndarray:
    """WGS84 latitude, longitude (degrees) and ellipsoidal height (m) -> ECEF coordinates (..., 3), m."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(h_m, dtype=float)
    s = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)  # prime vertical radius of curvature
    return np.stack(
        np.broadcast_arrays((n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * s),
        axis=-1,
    )


def enu_from_geodetic(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float, h_m=None, h0_m: float = 0.0) -> np.ndarray:
    """Positions east, north, up (..., 3), m, of WGS84 points relative to the origin ``(lat0_deg, lon0_deg, h0_m)``.

    East and north are the coordinates in the plane tangent to the ellipsoid at the origin (accuracy: the module
    docstring); up is ``h_m - h0_m``, the difference of the heights (NaN where ``h_m`` is NaN), or 0 when ``h_m``
    is None (and the heights are then ignored in east and north as well).
    """
    lat = np.asarray(lat_deg, dtype=float)
    lon = np.asarray(lon_deg, dtype=float)
    shape = np.broadcast(lat, lon).shape
    if h_m is None:
        h_plane, h0_plane, up = np.zeros(shape), 0.0, np.zeros(shape)
    else:
        h = np.broadcast_to(np.asarray(h_m, dtype=float), shape)
        h_plane, h0_plane, up = np.where(np.isfinite(h), h, h0_m), float(h0_m), h - h0_m
    d = geodetic_to_ecef(lat, lon, h_plane) - geodetic_to_ecef(lat0_deg, lon0_deg, h0_plane)
    east, north, _ = _enu_axes(lat0_deg, lon0_deg)
    return np.stack([d @ east, d @ north, up], axis=-1)


def _enu_axes(lat0_deg: float, lon0_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The east, north and up unit vectors (ECEF) of the plane tangent to the ellipsoid at the origin."""
    phi, lam = np.radians(lat0_deg), np.radians(lon0_deg)
    east = np.array([-np.sin(lam), np.cos(lam), 0.0])
    north = np.array([-np.sin(phi) * np.cos(lam), -np.sin(phi) * np.sin(lam), np.cos(phi)])
    up = np.array([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
    return east, north, up


def tangent_plane_enu(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float) -> np.ndarray:
    """East, north, up (..., 3) m of WGS84 points at zero height in the plane tangent to the ellipsoid at the
    origin (zero height): east and north as :func:`enu_from_geodetic`, up the point's height over that plane
    (below it: negative, the ellipsoid's drop)."""
    d = geodetic_to_ecef(lat_deg, lon_deg) - geodetic_to_ecef(lat0_deg, lon0_deg)
    east, north, up = _enu_axes(lat0_deg, lon0_deg)
    return np.stack([d @ east, d @ north, d @ up], axis=-1)


def ecef_to_geodetic(xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF coordinates (..., 3), m -> WGS84 latitude, longitude (degrees) and ellipsoidal height (m); Bowring's
    iteration (sub-millimetre after five steps away from the poles)."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(5):
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.degrees(lat), np.degrees(np.arctan2(y, x)), p / np.cos(lat) - n


def geodetic_from_enu(east_m, north_m, lat0_deg: float, lon0_deg: float, up_m=None, h0_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 latitude, longitude (degrees) of points ``east_m``, ``north_m`` of the origin: the inverse of
    :func:`enu_from_geodetic`, with the same heights (``up_m`` the height above ``h0_m``, NaN: at ``h0_m``; None:
    heights ignored, as there).

    A point of given east and north lies on the line through ``origin + east e + north n`` along the origin's up
    axis (the forward map drops that component); it is the point of that line at the point's height, found by
    Newton steps on the height (the line meets the ellipsoid's normal at an angle of ``d / R``).
    """
    e = np.asarray(east_m, dtype=float)
    nn = np.asarray(north_m, dtype=float)
    shape = np.broadcast(e, nn).shape
    if up_m is None:
        h, h0 = np.zeros(shape), 0.0
    else:
        up = np.broadcast_to(np.asarray(up_m, dtype=float), shape)
        h, h0 = float(h0_m) + np.where(np.isfinite(up), up, 0.0), float(h0_m)
    phi, lam = np.radians(lat0_deg), np.radians(lon0_deg)
    east = np.array([-np.sin(lam), np.cos(lam), 0.0])
    north = np.array([-np.sin(phi) * np.cos(lam), -np.sin(phi) * np.sin(lam), np.cos(phi)])
    up_axis = np.array([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
    base = geodetic_to_ecef(lat0_deg, lon0_deg, h0) + e[..., None] * east + nn[..., None] * north
    t = (h - h0) - (e**2 + nn**2) / (2.0 * MEAN_EARTH_RADIUS_M)  # the tangent plane rises above the ellipsoid
    for _ in range(4):
        lat, lon, hh = ecef_to_geodetic(base + t[..., None] * up_axis)
        t = t + (h - hh)
    lat, lon, _ = ecef_to_geodetic(base + t[..., None] * up_axis)
    return lat, lon


def haversine_m(lat1_deg, lon1_deg, lat2_deg, lon2_deg, radius_m: float = MEAN_EARTH_RADIUS_M) -> np.ndarray:
    """Great-circle distance (m) on a sphere of ``radius_m``: within about 0.5 % of the distance on the ellipsoid."""
    p1, p2 = np.radians(lat1_deg), np.radians(lat2_deg)
    dp, dl = p2 - p1, np.radians(np.asarray(lon2_deg, dtype=float) - np.asarray(lon1_deg, dtype=float))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2.0 * radius_m * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


# --- the magnetic declination ------------------------------------------------------------------------------------

# the World Magnetic Model's editions that pygeomag ships, by the first year each is valid for (five years each)
WMM_EDITIONS = ((2010.0, "wmm/WMM_2010.COF"), (2015.0, "wmm/WMM_2015v2.COF"), (2020.0, "wmm/WMM_2020.COF"), (2025.0, "wmm/WMM_2025.COF"))


def decimal_year(t_unix_s: float) -> float:
    """A UNIX time (s) as a decimal year (UTC), e.g. 2023.45 for mid-June 2023."""
    import datetime as _dt

    t = _dt.datetime.fromtimestamp(float(t_unix_s), tz=_dt.timezone.utc)
    start = _dt.datetime(t.year, 1, 1, tzinfo=_dt.timezone.utc)
    end = _dt.datetime(t.year + 1, 1, 1, tzinfo=_dt.timezone.utc)
    return t.year + (t - start).total_seconds() / (end - start).total_seconds()


def magnetic_declination(lat_deg: float, lon_deg: float, t_unix_s: float, height_m: float = 0.0) -> tuple[float, str] | None:
    """The magnetic declination at a place and time, ``(degrees east of true north, the model's name)``, from the
    World Magnetic Model edition valid then (pygeomag: NOAA's model and coefficients in pure Python); None outside
    the editions' years (2010-2029) or for a place that is not a number."""
    if not (np.isfinite(lat_deg) and np.isfinite(lon_deg) and np.isfinite(t_unix_s)) or abs(lat_deg) > 90 or abs(lon_deg) > 180:
        return None
    year = decimal_year(t_unix_s)
    edition = [(y0, f) for y0, f in WMM_EDITIONS if y0 <= year < y0 + 5.0]
    if not edition:
        return None
    from pygeomag import GeoMag

    y0, coefficients = edition[0]
    d = GeoMag(coefficients_file=coefficients).calculate(glat=float(lat_deg), glon=float(lon_deg), alt=float(height_m) / 1000.0, time=year).d
    return float(d), f"World Magnetic Model {int(y0)} (pygeomag)"


def true_north_attrs(lat_deg: float, lon_deg: float, t_unix_s: float, where: str) -> dict | None:
    """The attributes of a phone orientation turned to true north by :func:`magnetic_declination` at a place and
    time: ``magnetic_declination_deg``, ``declination_source`` (the model "at" ``where``) and ``heading_reference =
    "true north"``; None where there is no declination (outside the model's years)."""
    got = magnetic_declination(lat_deg, lon_deg, t_unix_s)
    if got is None:
        return None
    return {"magnetic_declination_deg": got[0], "declination_source": f"{got[1]} at {where}", "heading_reference": "true north"}


def to_true_north(q_wxyz: np.ndarray, declination_deg: float) -> np.ndarray:
    """World(east-north-up, magnetic north)-from-phone quaternions (N, 4) w x y z -> world(east-north-up, true
    north)-from-phone: turned by the declination about the vertical (a heading ``D`` east of magnetic north is
    ``D`` less counter-clockwise from east). A new array."""
    q = np.asarray(q_wxyz, dtype=float)
    a = -0.5 * np.radians(float(declination_deg))
    c, s = np.cos(a), np.sin(a)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], axis=1)
