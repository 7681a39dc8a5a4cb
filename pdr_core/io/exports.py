"""The track in the formats other tools read (``docs/outputs.md``, "Tracks for other tools"): GeoJSON (RFC 7946),
GPX 1.1 and CSV. :mod:`pdr_core.io.sinks` feeds them from the estimate stream (``pdr-run --geojson --gpx --csv``).

**Where the track lies on the Earth.** A run's world frame is tied to a place only when the recording has a
geographic origin (the latitude and longitude of its reference's first GPS fix, ``gt_origin_lat_deg`` /
``gt_origin_lon_deg``, or first surveyed landmark, ``origin_lat_deg`` / ``origin_lon_deg``: its reference is in metres
east and north of that point on the WGS84 tangent plane, :mod:`pdr_core.io.importers._geo`) and the run is in that
reference's frame: it started from the reference (``init`` ``gt``, or ``waypoints``: the reference's position and the
phone's orientation) and, from waypoints or fixes, the phone's heading is referenced to north (``heading_reference``),
so that x and y are east and north. Then the track is converted to latitude and longitude by the exact inverse of the
importers' conversion; otherwise it stays in the run's local metres, and says so. With a magnetic heading the axes are
magnetic east and north (the declination is not corrected; the property ``north`` says which).
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

import pdr_core.strict_json as strict_json
from pdr_core.about import install_hint
from pdr_core.config import ErrorState as E
from pdr_core.errors import InputError
from pdr_core.io.display import MIN_WALK_SPEED_M_S
from pdr_core.io.importers._geo import geodetic_from_enu
from pdr_core.io.sequence import atomic_output

# the map tracks (GeoJSON, GPX) hold the run at about this rate: every k-th sample, k = round(rate / 10 Hz), and
# the last one (a walk moves 0.14 m in 0.1 s; an hour at 200 Hz is 36 000 points, not 720 000); the CSV holds every
# sample, as the result file
MAP_TRACK_RATE_HZ = 10.0
NORTH_REFERENCED = ("magnetic north", "true north")
LOCAL_CRS = "local metres of the run's world frame (x, y), not longitude and latitude"


@dataclass(frozen=True)
class TrackFrame:
    """What a run's x and y are: east and north metres of a geographic origin (``geographic``), or local metres.

    ``lat0_deg``, ``lon0_deg``: the origin (None when the recording has none); ``h0_m``: its ellipsoidal height,
    None where the importer ignored heights; ``north``: what y points to (``true north``, ``magnetic north``, or
    ``""`` in a local frame); ``note``: one sentence saying what the coordinates are, or why they are not geographic.
    """

    geographic: bool
    lat0_deg: float | None
    lon0_deg: float | None
    h0_m: float | None
    north: str
    note: str

    def to_wgs84(self, p_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latitude, longitude (deg) of world positions (N, 3) (x east, y north, z up of the origin's height)."""
        p = np.asarray(p_w, dtype=float)
        up = None if self.h0_m is None else p[:, 2]
        return geodetic_from_enu(p[:, 0], p[:, 1], self.lat0_deg, self.lon0_deg, up, 0.0 if self.h0_m is None else self.h0_m)


def _finite(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def unix_time_offset_s(attrs: dict) -> float | None:
    """Unix time minus the recording's clock (s; Sensor Logger's ``unix_time_offset_s``), None where unknown."""
    return _finite((attrs or {}).get("unix_time_offset_s"))


def track_frame(attrs: dict, init_method: str) -> TrackFrame:
    """The frame of a run over a recording with attributes ``attrs`` that started by ``init_method`` (``gt``,
    ``waypoints`` or ``device``, :class:`pdr_core.pipeline.init.InitialState`); the rule of the module docstring."""
    attrs = attrs or {}
    lat0 = _finite(attrs.get("gt_origin_lat_deg", attrs.get("origin_lat_deg")))
    lon0 = _finite(attrs.get("gt_origin_lon_deg", attrs.get("origin_lon_deg")))
    h0 = _finite(attrs.get("gt_origin_alt_m"))
    heading = str(attrs.get("heading_reference", "") or "unknown")
    if lat0 is None or lon0 is None or not (-90.0 <= lat0 <= 90.0 and -180.0 <= lon0 <= 180.0):
        return TrackFrame(False, None, None, None, "", "the recording has no geographic origin (no GPS fixes or surveyed landmarks)")
    if init_method == "gt":
        return TrackFrame(True, lat0, lon0, h0, "the reference's north", "east and north of the reference's origin: the run started from the reference")
    if init_method != "waypoints":
        return TrackFrame(False, lat0, lon0, h0, "", "the run did not start at the reference's position (--init device)")
    if heading not in NORTH_REFERENCED:
        return TrackFrame(False, lat0, lon0, h0, "", f"the run's axes follow the phone's heading, which is not referenced to north ({heading})")
    note = f"east and north of the reference's origin, north the phone's ({heading}" + ("; the magnetic declination is not corrected)" if heading == "magnetic north" else ")")
    return TrackFrame(True, lat0, lon0, h0, heading, note)


def map_track_every(rate_hz: float) -> int:
    """The decimation of the map tracks: every k-th sample, ``k = max(1, round(rate_hz / MAP_TRACK_RATE_HZ))``."""
    return max(1, int(round(float(rate_hz) / MAP_TRACK_RATE_HZ))) if rate_hz and np.isfinite(rate_hz) else 1


def map_track_indices(n: int, every: int) -> np.ndarray:
    """The samples of a run of ``n`` that a map track holds: ``0, k, 2k, ...`` and the last one."""
    idx = np.arange(0, n, max(1, every))
    return idx if n == 0 or idx[-1] == n - 1 else np.append(idx, n - 1)


def horizontal_distance_m(p_w: np.ndarray) -> float:
    """Length (m) of the horizontal polyline through the finite rows of ``p_w`` (N, 2|3)."""
    p = np.asarray(p_w, dtype=float)[:, :2]
    p = p[np.all(np.isfinite(p), axis=1)]
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def _iso_utc(unix_s: float) -> str:
    return datetime.fromtimestamp(unix_s, tz=timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def geojson_track(name: str, t_s: np.ndarray, p_w: np.ndarray, frame: TrackFrame, *, duration_s: float, every: int = 1, unix_time_offset_s: float | None = None) -> dict:
    """An RFC 7946 FeatureCollection of one Feature: the track as a LineString (a Point for a single sample) of the
    finite rows of ``p_w`` (the map track's samples, times ``t_s``), ``[longitude, latitude]`` in a geographic frame,
    else ``[x, y]`` metres of the run's world frame (properties ``georeferenced`` false and ``crs``). Properties:
    name, duration_s (of the run), distance_m (horizontal, along the points), points, samples_per_point,
    start_time (UTC, where the recording has an absolute clock) and the frame."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(p_w, dtype=float)
    ok = np.all(np.isfinite(p[:, :2]), axis=1)
    p, t = p[ok], t[ok]
    if frame.geographic:
        lat, lon = frame.to_wgs84(p)
        coords = [[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat)]  # 1e-8 deg: about 1 mm
    else:
        coords = [[round(float(a), 4), round(float(b), 4)] for a, b in p[:, :2]]
    geometry = None if not coords else ({"type": "Point", "coordinates": coords[0]} if len(coords) == 1 else {"type": "LineString", "coordinates": coords})
    props: dict = {
        "name": name,
        "duration_s": float(duration_s),
        "distance_m": horizontal_distance_m(p),
        "points": len(coords),
        "samples_per_point": int(every),
        "georeferenced": frame.geographic,
        "crs": "WGS84 longitude, latitude (RFC 7946)" if frame.geographic else LOCAL_CRS,
        "frame": frame.note,
    }
    if frame.geographic:
        props["north"] = frame.north
    if frame.lat0_deg is not None:
        props["origin_lat_deg"], props["origin_lon_deg"] = frame.lat0_deg, frame.lon0_deg
    if unix_time_offset_s is not None and len(t):
        props["start_time"] = _iso_utc(float(t[0]) + unix_time_offset_s)
    return {"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": geometry, "properties": props}]}


def write_geojson(path: "str | os.PathLike[str]", doc: dict) -> Path:
    """Write a GeoJSON document (strict JSON) atomically."""
    with atomic_output(path) as tmp:
        tmp.write_text(strict_json.dumps(doc), encoding="utf-8")
    return Path(path)


def require_gpxpy():
    """The ``gpxpy`` module (a maintained GPX writer and parser), or an :class:`InputError` naming the extra."""
    try:
        import gpxpy
        import gpxpy.gpx  # noqa: F401
    except ImportError:
        raise InputError(None, f"--gpx needs gpxpy ({install_hint('export')})") from None
    return gpxpy


def write_gpx(path: "str | os.PathLike[str]", name: str, t_s: np.ndarray, p_w: np.ndarray, frame: TrackFrame, unix_time_offset_s: float | None = None) -> Path:
    """A GPX 1.1 file of one track of one segment: a point per finite row of ``p_w`` in a geographic ``frame``, its
    time ``t_s + unix_time_offset_s`` in UTC (no times where the recording has no absolute clock). Atomic."""
    if not frame.geographic:
        raise ValueError(f"GPX needs a geographic origin: {frame.note}")
    gpxpy = require_gpxpy()
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(p_w, dtype=float)
    ok = np.all(np.isfinite(p[:, :2]), axis=1)
    lat, lon = frame.to_wgs84(p[ok])
    gpx = gpxpy.gpx.GPX()
    gpx.creator = "pdr-run"
    track = gpxpy.gpx.GPXTrack(name=name, description=frame.note)
    seg = gpxpy.gpx.GPXTrackSegment()
    for la, lo, tt in zip(lat, lon, t[ok]):
        when = None if unix_time_offset_s is None else datetime.fromtimestamp(float(tt) + unix_time_offset_s, tz=timezone.utc)
        seg.points.append(gpxpy.gpx.GPXTrackPoint(round(float(la), 8), round(float(lo), 8), time=when))
    track.segments.append(seg)
    gpx.tracks.append(track)
    with atomic_output(path) as tmp:
        tmp.write_text(gpx.to_xml(version="1.1"), encoding="utf-8")
    return Path(path)


# --- CSV --------------------------------------------------------------------------------------------------------

CSV_COLUMNS = ("time_s", "x_m", "y_m", "z_m", "speed_m_s", "heading_deg", "x_sigma_m", "y_sigma_m", "z_sigma_m", "speed_sigma_m_s", "heading_sigma_deg")
_CSV_FORMATS = ("%.9f", "%.9f", "%.9f", "%.9f", "%.6f", "%.4f", "%.6f", "%.6f", "%.6f", "%.6f", "%.4f")


def csv_header() -> str:
    """The CSV's one header line: the column names, their units in them."""
    return ",".join(CSV_COLUMNS) + "\n"


def csv_table(t_s: np.ndarray, est: dict[str, np.ndarray]) -> np.ndarray:
    """The CSV's columns (L, 11) from a piece of the estimate stream (times (L,), ``p_w``, ``v_w``, ``P_diag``).

    speed: the horizontal speed ``|v_xy|``; heading: the direction of travel, the horizontal velocity's, degrees
    clockwise from +y (north in an east-north frame) in [0, 360), NaN below ``MIN_WALK_SPEED_M_S`` (0.2 m/s: standing);
    the sigmas, first order from the diagonal of the error covariance P (the correlations are not kept): x, y, z
    ``sqrt(P_p)``, the filter's 1-sigma of its right-invariant position error (``docs/outputs.md``, "The uncertainty
    shown"); speed ``sqrt(u_x^2 P_vx + u_y^2 P_vy)`` with ``u`` the direction of travel (an orientation error turns
    the velocity across ``u``, not along it); heading ``sqrt(P_yaw + (u_y^2 P_vx + u_x^2 P_vy) / speed^2)``.
    """
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(est["p_w"], dtype=float)
    v = np.asarray(est["v_w"], dtype=float)
    P = np.asarray(est["P_diag"], dtype=float)
    speed = np.hypot(v[:, 0], v[:, 1])
    walking = speed >= MIN_WALK_SPEED_M_S
    with np.errstate(invalid="ignore", divide="ignore"):
        ux, uy = v[:, 0] / speed, v[:, 1] / speed
        heading = np.where(walking, np.degrees(np.arctan2(v[:, 0], v[:, 1])) % 360.0, np.nan)
        var_v = P[:, E.V]
        sig_speed = np.where(speed > 0, np.sqrt(ux**2 * var_v[:, 0] + uy**2 * var_v[:, 1]), np.nan)
        var_across = uy**2 * var_v[:, 0] + ux**2 * var_v[:, 1]
        sig_heading = np.where(walking, np.degrees(np.sqrt(P[:, E.R][:, 2] + var_across / speed**2)), np.nan)
        sig_p = np.sqrt(P[:, E.P])
    return np.column_stack([t, p, speed, heading, sig_p, sig_speed, sig_heading])


def csv_rows(table: np.ndarray) -> str:
    """The CSV lines of :func:`csv_table`'s rows; a missing value (NaN) is an empty field."""
    buf = io.StringIO()
    np.savetxt(buf, table, fmt=_CSV_FORMATS, delimiter=",")
    text = buf.getvalue()
    for missing in ("-nan", "nan", "-inf", "inf"):
        text = text.replace(missing, "")
    return text
