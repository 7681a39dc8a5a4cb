"""GetSensorData logs (the Android app of the IPIN competitions, LOPSI / CAR-CSIC) -> :class:`~pdr_core.io.sequence.Sequence`
with the surveyed landmarks as a waypoint reference.

A recording is one text file: ``%`` header lines (the phone's ``Manufacturer`` and ``Model``, the line formats),
then ``;``-separated lines, the first field the line type. Read here:

- ``ACCE;AppTimestamp;SensorTimestamp;x;y;z;accuracy`` (m/s^2, with gravity) and ``GYRO;...`` (rad/s), Android's axes;
- ``AHRS;AppTimestamp;SensorTimestamp;pitch;roll;yaw (deg);qx;qy;qz;accuracy``: the x y z of Android's rotation
  vector, ``w = sqrt(1 - x^2 - y^2 - z^2)``: world(east-north-up, magnetic north)-from-phone -> ``/imu/q_device``
  (its rate matches the gyro: tested);
- ``POSI;Timestamp;Counter;Latitude;Longitude;floor ID;building ID``: the landmark the actor passed, at the
  AppTimestamp when they passed it -> ``/gt`` with ``gt_kind = "waypoints"``;
- ``GNSS;AppTimestamp;Time (UNIX s);Latitude;Longitude;...``: the phone's satellite fixes, for the place and the
  day of the walk only (the heading's magnetic declination, below); a line whose first four values are not numbers
  is left out.

Other lines (magnetometer, pressure, light, WiFi, Bluetooth, sound...) are ignored.

Time base: ``AppTimestamp`` (s from the start of the log; one clock for every line, the landmarks' included),
with each IMU sample placed by its ``SensorTimestamp`` (the sensor's own clock: regular intervals, where
``AppTimestamp`` carries the app's reading latency) plus that sensor's median ``AppTimestamp - SensorTimestamp``
(attribute ``clock_offsets_s``; the landmarks need no shift: ``gt_time_offset_s = 0``). The IMU (50 Hz in the
IPIN 2023 logs) is interpolated onto a uniform clock at ``rate_hz`` (linear, slerp for the orientation) over the
span where the three streams exist, a hole longer than :data:`MAX_GAP_S` cut out (the longest piece kept). The
gravity-free acceleration is derived, ``acc - R_device^T g``.

Landmarks: metres east (x) and north (y) of the first landmark on the tangent plane of the WGS84 ellipsoid at
it (exact: geodetic -> ECEF at zero height -> east-north-up; the tangent plane's horizontal distance differs from
the geodesic one by less than 1 mm within 1 km), z NaN (the height is not logged); attributes
``origin_lat_deg``, ``origin_lon_deg``. The reference is true-north-referenced, the phone's orientation
magnetic-north-referenced: they differ by the magnetic declination (about 4 degrees east in Nuremberg in 2023).
Where the log has GNSS fixes, the orientation is turned to true north by the declination at their median position
and time (:func:`~pdr_core.io.importers._geo.magnetic_declination`: the World Magnetic Model; attributes
``magnetic_declination_deg``, ``declination_source``, ``heading_reference = "true north"``), so that the run's
east-north track and the phone's heading share the reference's north; without fixes it stays magnetic.
``/gt/floor``: the log's floor ID (the IPIN 2023 museum: 0 = ground floor, -1, -2 below), attribute ``building``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importers._sync import (
    DEFAULT_RATE_HZ,
    MAX_GAP_S,
    SyncReport,
    clean_stream,
    derive_acc_lin,
    gap_free_span,
    interp_linear,
    interp_quat,
    uniform_clock,
)
from pdr_core.io.importers._geo import enu_from_geodetic, to_true_north, true_north_attrs
from pdr_core.io.importers.xyz10 import rotation_vector_to_quat
from pdr_core.io.sequence import Reference, Sequence, validate

# line type -> (stream name, number of values after the two time stamps)
IMU_LINES = {"ACCE": ("accelerometer", 3), "GYRO": ("gyroscope", 3), "AHRS": ("AHRS", 6)}
POSI = "POSI"
ACC_LIN_DERIVED = "derived: acc - R_device^T g"
GT_FRAME = "east-north-up of the first landmark (WGS84 tangent plane), m; true north"
_HEAD_BYTES = 8192
_SIGNATURE = "GetSensorData"
_DATA_LINE = re.compile(r"^(ACCE|GYRO|AHRS|MAGN|POSI);[-+0-9.eE]+;", re.MULTILINE)


def is_log(path: Path) -> bool:
    """True when ``path`` begins like a GetSensorData log (its ``%`` header names the app, or an ``ACCE;``,
    ``GYRO;``, ``AHRS;``, ``MAGN;`` or ``POSI;`` line with a time stamp in the first 8 kB)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEAD_BYTES).decode("utf-8", errors="replace")
    except OSError:
        return False
    return (head.startswith("%") and _SIGNATURE in head) or _DATA_LINE.search(head) is not None


def find(src: Path) -> tuple[list[Path], list[str]]:
    """GetSensorData logs (``*.txt``) under ``src`` (searched recursively, or one file), sorted, and notices."""
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_file():
        if not is_log(src):
            raise InputError(src, "not a GetSensorData log (no '% ... GetSensorData' header, no 'ACCE;t;...' line)")
        return [src], []
    recs = sorted(p for p in src.rglob("*.txt") if p.is_file() and is_log(p))
    if not recs:
        raise InputError(src, "holds no GetSensorData log (*.txt with a '% LogFile created by the GetSensorData App' header)")
    return recs, []


def name_for(rec: Path, root: Path | None = None) -> str:
    """The log file's stem (``IPIN2023_T3_TrainingTrial01_repetition03``)."""
    return Path(rec).stem


def read_log(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict[str, str]]:
    """The IMU lines ``{ACCE|GYRO|AHRS: (n, 2 + k) [app_s, sensor_s, values...]}``, the landmarks (m, 5)
    ``[t_s, lat_deg, lon_deg, floor, building]``, the GNSS fixes (g, 3) ``[unix_s, lat_deg, lon_deg]`` and the
    header's ``key: value`` pairs of a log.

    :class:`InputError` for a value that is not a number, a line with too few fields, or a log without IMU
    lines or landmarks.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, not a log file")
    want = {k: 2 + n for k, (_, n) in IMU_LINES.items()}
    want[POSI] = 6  # Timestamp; Counter; Latitude; Longitude; floor; building
    rows: dict[str, list[list[str]]] = {k: [] for k in want}
    lines_of: dict[str, list[int]] = {k: [] for k in want}
    head: dict[str, str] = {}
    gnss: list[list[float]] = []
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as fh:
            for i, ln in enumerate(fh, 1):
                if ln.startswith("%"):
                    v = re.match(r"%\s*Version\s+(\d\S*)", ln)
                    if v:
                        head.setdefault("Version", v.group(1))
                    m = re.match(r"%\s*([A-Za-z][A-Za-z .]*?):\s*(\S.*)$", ln.rstrip())
                    if m and m.group(1) in ("Manufacturer", "Model", "API Android version", "Android version Release", "Date of creation"):
                        head.setdefault(m.group(1), m.group(2).strip())
                    continue
                typ = ln[:4]
                if typ == "GNSS" and ln[4:5] == ";":
                    try:
                        gnss.append([float(v) for v in ln.split(";")[2:5]])
                    except ValueError:
                        pass
                    continue
                if typ not in want or ln[4:5] != ";":
                    continue
                c = ln.rstrip("\r\n").split(";")
                k = want[typ]
                if len(c) < 1 + k:
                    raise InputError(path, f"line {i}: {typ} has {len(c) - 1} field(s), expected at least {k}")
                rows[typ].append(c[1 : 1 + k])
                lines_of[typ].append(i)
    except UnicodeDecodeError:  # pragma: no cover - errors="replace"
        raise InputError(path, "not a text file") from None
    out: dict[str, np.ndarray] = {}
    for typ, r in rows.items():
        try:
            out[typ] = np.array(r, dtype=float).reshape(len(r), want[typ])
        except ValueError:
            for j, x in enumerate(r):
                try:
                    [float(v) for v in x]
                except ValueError:
                    raise InputError(path, f"line {lines_of[typ][j]}: {typ} has a value that is not a number ({';'.join(x)})") from None
            raise
    missing = [k for k in IMU_LINES if len(out[k]) < 2]
    if len(missing) == len(IMU_LINES):
        raise InputError(path, "no IMU lines (ACCE, GYRO, AHRS): not a GetSensorData log, or an empty one")
    if missing:
        raise InputError(path, f"fewer than 2 {' or '.join(missing)} lines: the accelerometer, gyro and AHRS are all needed")
    posi = out.pop(POSI)
    if len(posi) == 0:
        raise InputError(path, "no POSI line: the log has no landmark to serve as the reference")
    fixes = np.array([g for g in gnss if len(g) == 3], dtype=float).reshape(-1, 3)
    return out, posi[:, [0, 2, 3, 4, 5]], fixes, head


def true_north(gnss: np.ndarray) -> dict | None:
    """The attributes of the turn to true north from a log's GNSS fixes (g, 3) ``[unix_s, lat_deg, lon_deg]``
    (:func:`~pdr_core.io.importers._geo.true_north_attrs` at their median position and time); None without a usable
    fix or outside the magnetic model's years."""
    lat, lon = gnss[:, 1], gnss[:, 2]
    ok = np.all(np.isfinite(gnss), axis=1) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0)) & (gnss[:, 0] > 0)
    if not ok.any():
        return None
    t, lat, lon = np.median(gnss[ok], axis=0)
    return true_north_attrs(float(lat), float(lon), float(t), f"the median of the log's {int(ok.sum())} GNSS fixes ({lat:.4f}, {lon:.4f})")


def sensor_clock(path: Path, name: str, app_s: np.ndarray, sensor_s: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Sample times on the AppTimestamp clock: ``SensorTimestamp + median(AppTimestamp - SensorTimestamp)``; also
    the offset (s) and the spread of the app's stamps about it (1.4826 MAD, s)."""
    d = np.asarray(app_s, float) - np.asarray(sensor_s, float)
    if not np.all(np.isfinite(d)):
        raise InputError(path, f"{name}: non-finite time stamps")
    off = float(np.median(d))
    return np.asarray(sensor_s, float) + off, off, float(1.4826 * np.median(np.abs(d - off)))


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """One GetSensorData log -> a validated :class:`Sequence` at ``rate_hz`` with its landmarks as the reference."""
    rec = Path(rec)
    imu, posi, gnss, head = read_log(rec)
    report = SyncReport()
    t: dict[str, np.ndarray] = {}
    vals: dict[str, np.ndarray] = {}
    offsets: dict[str, float] = {}
    spread: dict[str, float] = {}
    for typ, (name, _) in IMU_LINES.items():
        a = imu[typ]
        ts, offsets[typ], spread[typ] = sensor_clock(rec, name, a[:, 0], a[:, 1])
        t[typ], vals[typ] = clean_stream(rec, name, ts, a[:, 2:], report)
        if not np.all(np.isfinite(vals[typ])):
            raise InputError(rec, f"{name}: non-finite values (first at sample {int(np.argmax(~np.all(np.isfinite(vals[typ]), axis=1)))})")
    span = gap_free_span({IMU_LINES[k][0]: t[k] for k in IMU_LINES}, MAX_GAP_S)
    t_u = uniform_clock(rec, {**{IMU_LINES[k][0]: (t[k][0], t[k][-1]) for k in IMU_LINES}, "gap-free span": span}, rate_hz)
    acc = interp_linear(t_u, t["ACCE"], vals["ACCE"])
    q_dev = interp_quat(t_u, t["AHRS"], rotation_vector_to_quat(vals["AHRS"][:, 3:6]))
    north = true_north(gnss)
    if north is not None:
        q_dev = to_true_north(q_dev, north["magnetic_declination_deg"])

    # landmarks
    if not np.all(np.isfinite(posi[:, :3])):
        i = int(np.argmax(~np.all(np.isfinite(posi[:, :3]), axis=1)))
        raise InputError(rec, f"POSI line {i + 1}: non-finite time, latitude or longitude")
    lat, lon = posi[:, 1], posi[:, 2]
    if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 180):
        raise InputError(rec, "POSI: a latitude or longitude outside [-90, 90] x [-180, 180] degrees")
    order = np.argsort(posi[:, 0], kind="stable")
    posi = posi[order]
    keep = np.concatenate([[True], np.diff(posi[:, 0]) > 0])
    if not keep.all():
        report.duplicates["landmarks"] = int(np.sum(~keep))
    posi = posi[keep]
    lat0, lon0 = float(posi[0, 1]), float(posi[0, 2])
    enu = enu_from_geodetic(posi[:, 1], posi[:, 2], lat0, lon0)
    m = len(posi)
    gt = Reference(
        t_s=posi[:, 0],
        p_m=np.column_stack([enu[:, :2], np.full(m, np.nan)]),
        q_wxyz=None,
        valid=np.ones(m, bool),
        kind="waypoints",
        floor=posi[:, 3],
    )
    buildings = sorted({float(b) for b in posi[:, 4] if np.isfinite(b)})
    summary = report.summary()
    device = " ".join(v for v in (head.get("Manufacturer", ""), head.get("Model", "")) if v)
    attrs: dict[str, object] = {
        "source_format": "gsd",
        "device": device or "unknown Android device",
        "motion": "walking",
        "android": head.get("Android version Release", ""),
        "logger": f"GetSensorData {head.get('Version', '')}".strip(),
        "original_files": [f"logs/{rec.name}" if rec.parent.name == "logs" else rec.name],
        "acc_lin_source": ACC_LIN_DERIVED,
        "rate_hz": float(rate_hz),
        "raw_rate_hz": {IMU_LINES[k][0]: round(1.0 / float(np.median(np.diff(t[k]))), 1) for k in IMU_LINES},
        "clock_offsets_s": {IMU_LINES[k][0]: offsets[k] for k in IMU_LINES},
        "clock_spread_s": {IMU_LINES[k][0]: spread[k] for k in IMU_LINES},
        "gt_time_offset_s": 0.0,
        "gt_frame": GT_FRAME,
        "q_device_frame": "east-north-up, magnetic north (Android rotation vector)" if north is None else "east-north-up, true north (Android rotation vector turned by the magnetic declination)",
        "heading_reference": "magnetic north",
        **(north or {}),  # true north, with the declination
        "origin_lat_deg": lat0,
        "origin_lon_deg": lon0,
        "building": buildings[0] if len(buildings) == 1 else buildings,
        "floors": sorted({float(f) for f in posi[:, 3] if np.isfinite(f)}),
        "sync_report": summary if summary else "no duplicate stamps or gaps",
        "imu_span_s": [float(t_u[0]), float(t_u[-1])],
    }
    seq = Sequence(
        t_s=t_u,
        gyro_rad_s=interp_linear(t_u, t["GYRO"], vals["GYRO"]),
        acc_lin_m_s2=derive_acc_lin(acc, q_dev),
        acc_m_s2=acc,
        q_device_wxyz=q_dev,
        gt=gt,
        attrs=attrs,
        name=name_for(rec),
    )
    return validate(seq, rec)
