"""Importer for exports of the Sensor Logger app (Kelvin Choi; iOS and Android), folder or zip form.

(Over 600 lines with a reason: the app's two platforms order, sign and frame their columns and orientations
differently, and each variant's reading sits with its check and its one-line refusal.)

An export is a folder, or a zip of the same files (flat, or inside one folder; read in memory, never extracted),
of CSV files named after the sensors: ``Gyroscope.csv``, ``Accelerometer.csv`` (gravity removed), ``Gravity.csv``,
``Orientation.csv``, ``TotalAcceleration.csv`` (Android), ``Location.csv``, ``Metadata.csv`` and others that are
not read. Conventions, each checked on the real exports (``docs/format.md``, section "Sensor Logger"):

- Columns are read by name (axes are written ``z, y, x``; the orientation and location columns come in another
  order on iOS and on Android). The clock is ``seconds_elapsed`` (seconds from the start of the recording, one
  clock for every file); ``time`` (Unix ns) minus it is the constant ``attrs["unix_time_offset_s"]``.
- iOS without "Standardise Units & Frames" gives ``Accelerometer.csv`` and ``Gravity.csv`` with the opposite
  sign of Android's: a phone lying face up has Gravity ``z = -9.81`` on iOS and ``+9.81`` on Android. Here
  ``acc = s (Accelerometer + Gravity)`` and ``acc_lin = s Accelerometer`` with ``s = -1`` on such an iOS export and
  ``+1`` otherwise, so that a phone at rest reads +9.81 m/s^2 along its up axis.
- ``Orientation.csv`` (qw, qx, qy, qz) is world-from-phone with world z up, on both platforms. Android's world is
  east-north-up (magnetic north); iOS's is x-north-z-vertical (true north, y west), brought to east-north-up by a
  +90 degree yaw. Its rotation rate equals the gyroscope's. Android's is turned to true north (the GPS fixes')
  where the export has a fix and its time: by the magnetic declination at the first fix
  (:func:`~pdr_core.io.importers._geo.magnetic_declination`, the World Magnetic Model; attributes
  ``magnetic_declination_deg``, ``declination_source``, ``heading_reference = "true north"``).
- Streams come at different rates (Android: gyroscope 59 Hz, accelerometer 100 Hz); each is interpolated onto
  one uniform clock (linear for vectors, slerp for orientations) over the span where all of them exist.
- ``Location.csv`` becomes a reference of kind ``gps``: the fixes, metres east and north of the first one
  (:mod:`pdr_core.io.importers._geo`), with their horizontal accuracy.
"""

from __future__ import annotations

import csv
import io
import os
import zipfile
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importers._geo import enu_from_geodetic, to_true_north, true_north_attrs
from pdr_core.io.importers._sync import DEFAULT_RATE_HZ, MAX_GAP_S, SyncReport, clean_stream, gap_free_span, interp_linear, interp_quat, uniform_clock
from pdr_core.filter.lie import quat_mul, quat_normalize, quat_to_rot
from pdr_core.io.sequence import Reference, Sequence, validate

FORMAT = "sensorlogger"
# the CSV files of an export that this importer knows (one export holds some of them)
STREAM_FILES = (
    "Accelerometer.csv",
    "AccelerometerUncalibrated.csv",
    "Gravity.csv",
    "Gyroscope.csv",
    "GyroscopeUncalibrated.csv",
    "Orientation.csv",
    "TotalAcceleration.csv",
    "Magnetometer.csv",
    "MagnetometerUncalibrated.csv",
    "Location.csv",
    "Barometer.csv",
)
METADATA = "Metadata.csv"
ANNOTATION = "Annotation.csv"
XYZ = ("x", "y", "z")
QUAT = ("qw", "qx", "qy", "qz")

# the filter needs the IMU sampled at least this fast (Hz, median rate of the gyroscope and accelerometer files)
MIN_RATE_HZ = 25.0
# a hole in a stream longer than this (s) is not interpolated over: the longest span without one is kept
# GPS fixes are kept this far (s) outside the IMU span (a cached fix from long before the start is dropped)
GPS_MARGIN_S = 1.0
# Orientation.csv and Gravity.csv must agree on the phone's up axis to within this angle (deg, median)
UP_TOL_DEG = 10.0
G0_M_S2 = 9.80665  # the app's standard gravity

ACC_LIN_DEVICE = "device"
ACC_LIN_DERIVED = "derived: acc - R_device^T g"
_IOS_YAW_TO_ENU = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # +90 deg about z: x-north -> ENU


# --- an export: a folder or a zip ----------------------------------------------------------------------


class _Export:
    """The files of one export, by name (``Gyroscope.csv``), read from a folder or from a zip in memory."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.members: dict[str, str] = {}  # file name -> member name in the zip (or the name itself)
        if self.path.is_dir():
            self.zip = None
            self.members = {p.name: p.name for p in self.path.iterdir() if p.is_file() and p.suffix.lower() == ".csv"}
        else:
            try:
                self.zip = zipfile.ZipFile(self.path)
                names = [n for n in self.zip.namelist() if not n.endswith("/")]
            except (zipfile.BadZipFile, OSError, EOFError) as e:
                raise InputError(self.path, f"not a readable zip file ({e})") from None
            self.members = _zip_export_members(names)

    def close(self) -> None:
        if self.zip is not None:
            self.zip.close()

    def __enter__(self) -> "_Export":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def has(self, name: str) -> bool:
        return name in self.members

    def where(self, name: str) -> Path:
        """The path that messages name: ``FOLDER/NAME`` or ``EXPORT.zip/NAME``."""
        return self.path / self.members.get(name, name)

    def size(self, name: str) -> int:
        if self.zip is not None:
            return self.zip.getinfo(self.members[name]).file_size
        return (self.path / name).stat().st_size

    def text(self, name: str) -> str:
        where = self.where(name)
        try:
            if self.zip is not None:
                raw = self.zip.read(self.members[name])
            else:
                raw = (self.path / name).read_bytes()
        except (zipfile.BadZipFile, OSError, EOFError, KeyError) as e:
            raise InputError(where, f"cannot be read ({e})") from None
        try:
            return raw.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise InputError(where, "not a text file") from None


def _zip_export_members(names: list[str]) -> dict[str, str]:
    """The CSV files of an export among zip member names: at the zip's root, or else all inside one folder."""
    known = set(STREAM_FILES) | {METADATA, ANNOTATION}
    names = [n for n in names if n.lower().endswith(".csv")]
    root = {n: n for n in names if "/" not in n and n in known}
    if root:
        return {n: n for n in names if "/" not in n}
    by_folder: dict[str, dict[str, str]] = {}
    for n in names:
        folder, _, base = n.rpartition("/")
        if folder and "/" not in folder and not folder.startswith("__MACOSX"):
            by_folder.setdefault(folder, {})[base] = n
    hits = [m for m in by_folder.values() if known & set(m)]
    return hits[0] if len(hits) == 1 else {}


def _first_line(data: bytes | str) -> str:
    if isinstance(data, bytes):
        data = data.decode("utf-8-sig", errors="replace")
    return data.split("\n", 1)[0].strip()


def _looks_like_export(first_lines: dict[str, str]) -> bool:
    """True when a file's header is Sensor Logger's: ``Metadata.csv`` starting ``version,device name`` or a
    known sensor file starting ``time,seconds_elapsed``."""
    for name, line in first_lines.items():
        if name == METADATA and line.startswith("version,") and "device name" in line:
            return True
        if name in STREAM_FILES and line.startswith("time,seconds_elapsed"):
            return True
    return False


def _is_export_folder(folder: Path) -> bool:
    lines = {}
    for name in (METADATA,) + STREAM_FILES:
        p = folder / name
        if p.is_file():
            try:
                with open(p, "rb") as fh:
                    lines[name] = _first_line(fh.read(512))
            except OSError:
                continue
            if _looks_like_export(lines):
                return True
    return False


def _is_export_zip(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            members = _zip_export_members([n for n in z.namelist() if not n.endswith("/")])
            lines = {}
            for name in (METADATA,) + STREAM_FILES:
                if name in members:
                    with z.open(members[name]) as fh:
                        lines[name] = _first_line(fh.read(512))
                    if _looks_like_export(lines):
                        return True
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, RuntimeError):
        return False
    return False


# --- finding exports -----------------------------------------------------------------------------------


def find(src: Path) -> tuple[list[Path], list[str]]:
    """The Sensor Logger exports under ``src`` (folders and ``.zip`` files), sorted, and notices.

    Parameters
    ----------
    src : Path
        One export (its folder or its zip) or any folder above exports (searched at every depth; an export's own
        folder is not searched further).

    Raises
    ------
    InputError
        ``src`` does not exist, or is neither an export nor a folder holding one.
    """
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_file():
        if src.suffix.lower() == ".zip" and _is_export_zip(src):
            return [src], []
        raise InputError(src, "not a Sensor Logger export (expected its folder or its .zip, holding Metadata.csv and the sensors' CSV files)")
    if _is_export_folder(src):
        return [src], []
    recs: list[Path] = []
    notices: list[str] = []
    for dirpath, dirnames, filenames in os.walk(src):
        d = Path(dirpath)
        dirnames.sort()
        keep = []
        for sub in dirnames:
            if _is_export_folder(d / sub):
                recs.append(d / sub)
            elif not sub.startswith("."):
                keep.append(sub)
        dirnames[:] = keep
        for f in sorted(filenames):
            if f.lower().endswith(".zip"):
                if _is_export_zip(d / f):
                    recs.append(d / f)
                else:
                    notices.append(f"{d / f}: not a Sensor Logger export (no Metadata.csv or sensor CSV inside): skipped")
    if not recs:
        raise InputError(src, "holds no Sensor Logger export (a folder or .zip with Metadata.csv and the sensors' CSV files)")
    return sorted(recs), notices


def name_for(rec: Path, root: Path) -> str:
    """The export's name: its folder name, or the zip's name without ``.zip`` (the app names it after the
    recording time, e.g. ``2022-09-16_11-15-46``)."""
    rec = Path(rec)
    return rec.stem if rec.is_file() else rec.name


# --- reading files -------------------------------------------------------------------------------------


def _read_csv(exp: _Export, name: str, columns: tuple[str, ...], min_rows: int = 2) -> dict[str, np.ndarray]:
    """The named numeric ``columns`` of one CSV file of the export, by header name, as float64 arrays.

    Every data row must have as many fields as the header (a shorter last row is a truncated file) and the
    columns read must be numbers; at least ``min_rows`` rows. Raises :class:`InputError` naming the file and the
    row.
    """
    where = exp.where(name)
    text = exp.text(name)
    if not text.strip():
        raise InputError(where, "file is empty")
    header_line, _, body = text.partition("\n")
    header = [h.strip() for h in header_line.strip().split(",")]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputError(where, f"missing column {missing[0]!r}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "") + f"; the header is {','.join(header)}")
    idx = [header.index(c) for c in columns]
    if not body.strip():
        data = np.zeros((0, len(idx)))
    else:
        try:
            data = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2, dtype=float, usecols=idx)
        except ValueError:
            data = None
        if data is None or _row_lengths_differ(body, len(header)):
            _locate_bad_row(where, body, header, idx)
    if data.shape[0] < min_rows:
        raise InputError(where, f"has {data.shape[0]} data row(s); at least {min_rows} are needed")
    return {c: np.ascontiguousarray(data[:, k]) for k, c in enumerate(columns)}


def _row_lengths_differ(body: str, n_fields: int) -> bool:
    """True when any data row has another number of commas than the header (``loadtxt`` with ``usecols``
    accepts longer rows and a short last row that still reaches the columns read)."""
    lines = body.rstrip("\n").split("\n")
    want = n_fields - 1
    return any(ln.count(",") != want for ln in lines if ln.strip())


def _locate_bad_row(where: Path, body: str, header: list[str], idx: list[int]) -> None:
    """Raise the :class:`InputError` that says which data row is malformed and how."""
    lines = body.split("\n")
    last = max((i for i, ln in enumerate(lines) if ln.strip()), default=-1)
    for i, ln in enumerate(lines):
        if not ln.strip():
            continue
        cells = ln.rstrip("\r").split(",")
        if len(cells) != len(header):
            trunc = " (the file is truncated)" if i == last and len(cells) < len(header) else ""
            raise InputError(where, f"data row {i + 1} has {len(cells)} fields, the header {len(header)}{trunc}")
        for j in idx:
            try:
                float(cells[j])
            except ValueError:
                raise InputError(where, f"data row {i + 1}: {header[j]} is not a number ({cells[j].strip()[:20]!r})") from None
    raise InputError(where, "cannot be read as a numeric table")


def _read_metadata(exp: _Export) -> dict[str, str]:
    """``Metadata.csv`` (one header row, one value row; every version since 2021) as a dict of strings; empty
    when the export has none."""
    if not exp.has(METADATA):
        return {}
    where = exp.where(METADATA)
    rows = [r for r in csv.reader(io.StringIO(exp.text(METADATA))) if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise InputError(where, "expected a header row and a value row")
    header, values = rows[0], rows[1]
    if len(values) != len(header):
        raise InputError(where, f"the value row has {len(values)} fields, the header {len(header)}")
    return {h.strip(): v.strip() for h, v in zip(header, values)}


def _requested_rates_hz(meta: dict[str, str]) -> dict[str, float]:
    """The sampling rates asked for in the app (``sensors`` and ``sampleRateMs``, parallel, ``|``-separated),
    Hz per sensor; sensors without a rate (Annotation, 0 for Location) are left out."""
    sensors = meta.get("sensors", "").split("|") if meta.get("sensors") else []
    rates = meta.get("sampleRateMs", "").split("|") if meta.get("sampleRateMs") else []
    out = {}
    for s, r in zip(sensors, rates):
        try:
            ms = float(r)
        except ValueError:
            continue
        if np.isfinite(ms) and ms > 0:
            out[s.strip()] = 1000.0 / ms
    return out


def _platform(exp: _Export, meta: dict[str, str]) -> str:
    """``"ios"`` or ``"android"``: Metadata's ``platform``, else the files' own layout."""
    p = meta.get("platform", "").strip().lower()
    if p in ("ios", "android"):
        return p
    if exp.has("Orientation.csv"):
        head = _first_line(exp.text("Orientation.csv"))
        if head.startswith("time,seconds_elapsed,yaw,qx"):
            return "ios"
        if head.startswith("time,seconds_elapsed,qz,qy"):
            return "android"
    if exp.has("TotalAcceleration.csv"):
        return "android"  # only Android writes it
    raise InputError(exp.where(METADATA), "cannot tell the platform (iOS or Android): no Metadata.csv 'platform' and no Orientation.csv")


# --- loading one export ----------------------------------------------------------------------------------


def _stream(exp: _Export, name: str, cols: tuple[str, ...], report: SyncReport) -> tuple[np.ndarray, np.ndarray]:
    d = _read_csv(exp, name, ("seconds_elapsed",) + cols)
    x = np.stack([d[c] for c in cols], axis=1)
    bad = ~np.all(np.isfinite(x), axis=1)
    if np.any(bad):
        raise InputError(exp.where(name), f"non-finite value in data row {int(np.argmax(bad)) + 1}")
    return clean_stream(exp.where(name), name[:-4], d["seconds_elapsed"], x, report)


def _median_rate_hz(t_s: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t_s)))


def _check_needs(exp: _Export, meta: dict[str, str]) -> None:
    """Refuse, in one line, an export without what the filter needs: the gyroscope and the accelerometer."""
    missing = []
    if not exp.has("Gyroscope.csv"):
        missing.append("Gyroscope.csv (the gyroscope)")
    if not exp.has("Accelerometer.csv") and not (exp.has("TotalAcceleration.csv") and exp.has("Orientation.csv")):
        missing.append("Accelerometer.csv (the accelerometer)")
    if missing:
        if meta.get("sensors"):
            enabled = f"; the app recorded: {meta['sensors'].replace('|', ', ')}"
        else:
            enabled = f"; the export holds: {', '.join(sorted(exp.members))}"
        raise InputError(exp.path, f"Sensor Logger export without {' and without '.join(missing)}, which the filter needs{enabled}")


def _gps_reference(exp: _Export, t_imu: np.ndarray, report: SyncReport) -> tuple[Reference | None, dict]:
    """``Location.csv`` -> a ``gps`` reference on the IMU clock, and its attributes (origin, frame, counts)."""
    name = "Location.csv"
    head = _first_line(exp.text(name)).split(",")
    optional = tuple(c for c in ("horizontalAccuracy", "altitude", "verticalAccuracy") if c in head)
    d = _read_csv(exp, name, ("seconds_elapsed", "latitude", "longitude") + optional, min_rows=0)
    opt = {c: d[c] for c in optional}
    if len(d["seconds_elapsed"]) == 0:
        return None, {"gps_fixes_in_file": 0, "gps_note": "Location.csv holds no fix: no reference"}
    t = d["seconds_elapsed"]
    order = np.argsort(t, kind="stable")
    t = t[order]
    lat, lon = d["latitude"][order], d["longitude"][order]
    hacc = opt.get("horizontalAccuracy", np.full(len(t), np.nan))[order]
    alt = opt.get("altitude", np.full(len(t), np.nan))[order]
    vacc = opt.get("verticalAccuracy", np.full(len(t), np.nan))[order]
    keep = np.concatenate([[True], np.diff(t) > 0])  # repeated stamps: the first fix
    report.duplicates["Location"] = int(np.sum(~keep))
    span = (t >= t_imu[0] - GPS_MARGIN_S) & (t <= t_imu[-1] + GPS_MARGIN_S)
    n_outside = int(np.sum(keep & ~span))
    keep &= span
    t, lat, lon, hacc, alt, vacc = t[keep], lat[keep], lon[keep], hacc[keep], alt[keep], vacc[keep]
    ok = np.isfinite(t) & np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0))
    if "horizontalAccuracy" in opt:
        ok &= hacc > 0  # negative: invalid (iOS writes -1)
    attrs = {"gps_fixes_in_file": int(len(order)), "gps_fixes_outside_imu_span": n_outside, "gps_fixes_invalid": int(np.sum(~ok))}
    if not np.any(ok):
        attrs["gps_note"] = "Location.csv has no valid fix inside the IMU span: no reference"
        return None, attrs
    i0 = int(np.argmax(ok))
    alt_ok = ok & np.isfinite(alt) & ((vacc > 0) if "verticalAccuracy" in opt else True)
    h0 = float(alt[i0]) if alt_ok[i0] else (float(alt[alt_ok][0]) if np.any(alt_ok) else 0.0)
    p = enu_from_geodetic(np.where(ok, lat, lat[i0]), np.where(ok, lon, lon[i0]), float(lat[i0]), float(lon[i0]), np.where(alt_ok, alt, np.nan), h0)
    p[~ok] = np.nan
    p[ok & ~alt_ok, 2] = np.nan
    acc_m = np.where(ok & (hacc > 0), hacc, np.nan)
    attrs.update(
        {
            "gt_origin_lat_deg": float(lat[i0]),
            "gt_origin_lon_deg": float(lon[i0]),
            "gt_origin_alt_m": h0 if np.any(alt_ok) else float("nan"),
            "gt_frame": "east-north-up: metres east and north of the first fix (WGS84 tangent plane at it); z: GPS altitude "
            "(ellipsoidal) minus that of the first fix with a known one, NaN where its vertical accuracy is unknown",
            "gt_time_offset_s": 0.0,
        }
    )
    return Reference(t, p, None, ok, kind="gps", accuracy_m=acc_m), attrs


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """Load one Sensor Logger export (its folder or its zip) into a validated :class:`Sequence` (not written).

    The IMU is interpolated onto a uniform clock at ``rate_hz`` over the span where every stream used exists
    (the longest span without a hole over :data:`MAX_GAP_S`): ``gyro`` from ``Gyroscope.csv``; ``acc_lin`` from
    ``Accelerometer.csv``; ``acc`` from ``Accelerometer.csv + Gravity.csv`` (signs: module docstring), else
    ``TotalAcceleration.csv``, else ``acc_lin`` plus gravity from ``Orientation.csv``; ``q_device`` from
    ``Orientation.csv`` in east-north-up. ``Location.csv`` gives a ``gps`` reference. Attributes say what came from
    where (``acc_source``, ``acc_lin_source``, ``q_device_source``) and carry Metadata.csv.

    Parameters
    ----------
    rec : Path
        The export's folder or ``.zip``.
    rate_hz : float
        Rate of the output clock, Hz (the default: the shipped models' rate).

    Raises
    ------
    InputError
        An export without the gyroscope or the accelerometer, sampled below :data:`MIN_RATE_HZ`, or with a
        malformed file (the message names the file and the problem, on one line).
    """
    rec = Path(rec)
    if not rec.exists():
        raise InputError(rec, "no such file or folder")
    with _Export(rec) as exp:
        if not exp.members:
            raise InputError(rec, "not a Sensor Logger export (no Metadata.csv or sensor CSV file)")
        return _load(exp, rate_hz)


def _load(exp: _Export, rate_hz: float) -> Sequence:
    rec = exp.path
    meta = _read_metadata(exp)
    _check_needs(exp, meta)
    platform = _platform(exp, meta)
    standardised = meta.get("standardisation", "").strip().lower() == "true"
    sign = -1.0 if platform == "ios" and not standardised else 1.0
    report = SyncReport()

    t_g, w = _stream(exp, "Gyroscope.csv", XYZ, report)
    acc_lin_file = exp.has("Accelerometer.csv")
    if acc_lin_file:
        t_a, a_lin = _stream(exp, "Accelerometer.csv", XYZ, report)
    rates = {"Gyroscope": _median_rate_hz(t_g)}
    if acc_lin_file:
        rates["Accelerometer"] = _median_rate_hz(t_a)
    else:  # TotalAcceleration and Orientation instead (_check_needs)
        t_tot, total = _stream(exp, "TotalAcceleration.csv", XYZ, report)
        rates["TotalAcceleration"] = _median_rate_hz(t_tot)
    slow = {k: r for k, r in rates.items() if r < MIN_RATE_HZ}
    if slow:
        asked = _requested_rates_hz(meta).get("Gyroscope")
        what = ", ".join(f"{k}.csv {r:.3g} Hz" for k, r in slow.items())
        raise InputError(
            rec,
            f"sampled too slowly for the filter ({what}; it needs at least {MIN_RATE_HZ:g} Hz"
            + (f"; the app was set to one sample every {1000.0 / asked:g} ms" if asked else "")
            + "): record at 100 Hz (10 ms)",
        )

    streams: dict[str, np.ndarray] = {"gyroscope": t_g}
    if acc_lin_file:
        streams["accelerometer"] = t_a
    have_grav = exp.has("Gravity.csv")
    have_ori = exp.has("Orientation.csv")
    have_total = exp.has("TotalAcceleration.csv")
    if have_grav:
        t_gr, grav = _stream(exp, "Gravity.csv", XYZ, report)
        streams["gravity"] = t_gr
    if have_ori:
        t_o, q_raw = _stream(exp, "Orientation.csv", QUAT, report)
        streams["orientation"] = t_o
    use_total = have_total and not (have_grav and acc_lin_file)
    if use_total:
        if acc_lin_file:
            t_tot, total = _stream(exp, "TotalAcceleration.csv", XYZ, report)
        streams["total acceleration"] = t_tot
    for k, t in streams.items():
        rates.setdefault(k.title().replace(" ", ""), _median_rate_hz(t))

    span = gap_free_span(streams, MAX_GAP_S)
    full = (max(float(t[0]) for t in streams.values()), min(float(t[-1]) for t in streams.values()))
    t = uniform_clock(rec, {**{k: (float(v[0]), float(v[-1])) for k, v in streams.items()}, "gap-free span": span}, rate_hz)

    gyro = interp_linear(t, t_g, w)
    q_dev = None
    if have_ori:
        q = quat_normalize(q_raw)
        if platform == "ios":
            q = quat_mul(_IOS_YAW_TO_ENU, q)
        q_dev = interp_quat(t, t_o, q)
    acc = acc_lin = None
    if acc_lin_file:
        acc_lin = sign * interp_linear(t, t_a, a_lin)
    if have_grav:
        g_up = sign * interp_linear(t, t_gr, grav)  # gravity as the specific force of a phone at rest: up
    if acc_lin_file and have_grav:
        acc = acc_lin + g_up
        acc_source = "Accelerometer.csv + Gravity.csv"
    elif use_total:
        acc = sign * interp_linear(t, t_tot, total)
        acc_source = "TotalAcceleration.csv"
    elif acc_lin_file and have_ori:
        acc = acc_lin + np.einsum("nji,j->ni", quat_to_rot(q_dev), np.array([0.0, 0.0, G0_M_S2]))
        acc_source = "derived: acc_lin + R_device^T g (no Gravity.csv)"
    else:
        acc_source = "absent: no Gravity.csv, TotalAcceleration.csv or Orientation.csv"
    if acc_lin is None:  # TotalAcceleration and Orientation only
        acc_lin = acc - np.einsum("nji,j->ni", quat_to_rot(q_dev), np.array([0.0, 0.0, G0_M_S2]))
        acc_lin_source = ACC_LIN_DERIVED
    else:
        acc_lin_source = ACC_LIN_DEVICE

    if q_dev is not None and have_grav:
        up_q = quat_to_rot(q_dev)[:, 2, :]  # R^T z: the world's up in the phone frame
        cos = np.sum(up_q * g_up, axis=1) / np.maximum(np.linalg.norm(g_up, axis=1), 1e-9)
        ang = float(np.degrees(np.arccos(np.clip(np.median(cos), -1.0, 1.0))))
        if ang > UP_TOL_DEG:
            raise InputError(
                rec,
                f"Orientation.csv and Gravity.csv disagree on the phone's up axis (median angle {ang:.0f} deg): an unknown "
                f"sign convention (platform {platform}, standardisation {meta.get('standardisation', 'not recorded')})",
            )

    missing = [f[:-4] for f in ("Orientation.csv", "Gravity.csv", "TotalAcceleration.csv", "Location.csv") if not exp.has(f)]
    attrs = {
        "source_format": FORMAT,
        "device": meta.get("device name") or "unknown",
        "platform": platform,
        "app_version": meta.get("appVersion", ""),
        "metadata_version": meta.get("version", ""),
        "recording_time": meta.get("recording time", ""),
        "metadata": {k: v for k, v in meta.items() if k != "device id"},
        "requested_rates_hz": _requested_rates_hz(meta),
        "stream_rates_hz": {k: round(v, 3) for k, v in rates.items()},
        "sign_convention": "iOS (CoreMotion): Accelerometer and Gravity negated" if sign < 0 else "Android (as written)",
        "acc_source": acc_source,
        "acc_lin_source": acc_lin_source,
        "q_device_source": (
            ("Orientation.csv, iOS x-north-z-vertical (true north) turned by +90 deg to east-north-up" + (" (standardised export: frame not verified)" if standardised else ""))
            if platform == "ios"
            else "Orientation.csv, Android rotation vector: east-north-up, magnetic north"
        )
        if q_dev is not None
        else "absent: no Orientation.csv (--init device then starts from gravity with yaw 0)",
        "heading_reference": ("true north" if platform == "ios" else "magnetic north") if q_dev is not None else "none",
        "missing_streams": missing,
        "original_files": [f"{rec.name}/{exp.members[f]}" for f in sorted(exp.members) if f.endswith(".csv")],
        "rate_hz": float(rate_hz),
        "imu_span_s": [float(t[0]), float(t[-1])],
        "dropped_for_gaps_s": float((full[1] - full[0]) - (span[1] - span[0])),
    }
    unix = _unix_offset_s(exp, meta)
    if unix is not None:
        attrs["unix_time_offset_s"] = unix
    notes = _annotations(exp)
    if notes:
        attrs["annotations"] = notes

    gt = None
    if exp.has("Location.csv") and exp.size("Location.csv") > 0:
        gt, gps_attrs = _gps_reference(exp, t, report)
        attrs.update(gps_attrs)
    if q_dev is not None and platform != "ios" and gt is not None and unix is not None:
        # Android's magnetic north turned to true north, the GPS reference's, by the declination at the first fix
        north = true_north_attrs(attrs["gt_origin_lat_deg"], attrs["gt_origin_lon_deg"], unix + float(t[0]), "the first GPS fix")
        if north is not None:
            q_dev = to_true_north(q_dev, north["magnetic_declination_deg"])
            attrs.update(north, q_device_source="Orientation.csv, Android rotation vector: east-north-up, magnetic north turned to true north by the magnetic declination")
    attrs["sync_report"] = report.summary()
    seq = Sequence(t_s=t, gyro_rad_s=gyro, acc_lin_m_s2=acc_lin, acc_m_s2=acc, q_device_wxyz=q_dev, gt=gt, attrs=attrs, name=name_for(rec, rec.parent))
    return validate(seq, rec)


def _unix_offset_s(exp: _Export, meta: dict[str, str]) -> float | None:
    """Unix time (s) of ``seconds_elapsed = 0``: Metadata's ``recording epoch time`` (ms), else ``time / 1e9 -
    seconds_elapsed`` of the gyroscope's first row."""
    v = meta.get("recording epoch time")
    if v:
        try:
            return float(v) / 1000.0
        except ValueError:
            pass
    d = _read_csv(exp, "Gyroscope.csv", ("time", "seconds_elapsed"))
    return float(d["time"][0] / 1e9 - d["seconds_elapsed"][0])


def _annotations(exp: _Export) -> list[list]:
    """``Annotation.csv`` (0 bytes when empty) as ``[[seconds_elapsed, text], ...]``; unreadable rows skipped."""
    if not exp.has(ANNOTATION) or exp.size(ANNOTATION) == 0:
        return []
    rows = list(csv.reader(io.StringIO(exp.text(ANNOTATION))))
    if not rows or "seconds_elapsed" not in rows[0]:
        return []
    i = rows[0].index("seconds_elapsed")
    j = rows[0].index("text") if "text" in rows[0] else None
    out = []
    for r in rows[1:]:
        try:
            out.append([float(r[i]), r[j] if j is not None and j < len(r) else ""])
        except (ValueError, IndexError):
            continue
    return out
