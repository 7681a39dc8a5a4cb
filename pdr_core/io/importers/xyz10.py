"""Indoor-location-competition path files (XYZ10 / Microsoft Research 2020, also the Kaggle "Indoor Location &
Navigation" files) -> :class:`~pdr_core.io.sequence.Sequence` with a waypoint reference.

A recording is one text file (``<site>/<floor>/path_data_files/<path id>.txt`` upstream, ``train/<site>/<floor>/
<path id>.txt`` on Kaggle, or any folder of them): ``#`` header lines of tab-separated ``key:value`` pairs
(``startTime``, ``SiteID``/``SiteName``, ``FloorId``/``FloorName``, ``Brand``/``Model``, one line per sensor, ``endTime``),
then tab-separated ``unix_ms TYPE values``. Read here:

- ``TYPE_ACCELEROMETER`` x y z (m/s^2, with gravity), ``TYPE_GYROSCOPE`` x y z (rad/s), Android's axes;
- ``TYPE_ROTATION_VECTOR`` x y z of Android's rotation vector, ``w = sqrt(1 - x^2 - y^2 - z^2)``: the phone's
  world(east-north-up, magnetic north)-from-phone orientation -> ``/imu/q_device`` (its rate matches the gyro:
  tested);
- ``TYPE_WAYPOINT`` x y (m): where the surveyor tapped the floor plan -> ``/gt`` with ``gt_kind = "waypoints"``, z NaN.

Other lines (magnetometer, WiFi, Bluetooth, uncalibrated sensors, ``TYPE_DIST*``...) are ignored. Time base: the
file's own clock, unix milliseconds / 1000 (s); the waypoints are on it (``gt_time_offset_s = 0``) and keep their
own times, which may lie slightly outside the IMU's span (in the development files the first waypoint is 96-400
ms before the first IMU sample: the surveyor taps, then the logging starts). The gravity-free acceleration is
derived, ``acc - R_device^T g``. The logger writes the last rotation vector with every accelerometer event, so
a value repeated exactly is a stale one: in the development files 0.3-90% of the rotation-vector rows (median
11%; the phone's fusion pauses for up to 2.5 s while the phone turns). Those rows are replaced by the gyro's
rotation from the last fresh value, corrected linearly to meet the next one
(:func:`~pdr_core.io.importers._sync.bridge_held_orientation`; attributes ``q_device_held_rows`` and
``q_device_longest_hold_s``); the accelerometer and gyro never repeat. The IMU (about 50 Hz) is interpolated onto a uniform clock at ``rate_hz``
(linear, slerp for the orientation) over the span where the three streams exist, a hole longer than
:data:`MAX_GAP_S` in any of them cut out (the longest piece kept).

The waypoints are in the floor plan's frame: metres from the lower-left corner of ``floor_image.png``, x to the
right, y up, not necessarily north-aligned (attribute ``gt_frame``); the phone's orientation is in east-north-up,
so the two may differ by a yaw per floor plan. ``/gt/floor`` and attribute ``floor_number`` number the floors as the Kaggle
competition does: ``F1`` (or ``1F``) = 0, ``F2`` = 1, ..., ``B1`` = -1, ``B2`` = -2 (NaN for another name);
attribute ``floor`` is the header's ``FloorName``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

import pdr_core.strict_json as strict_json
from pdr_core.errors import InputError
from pdr_core.io.importers._sync import (
    DEFAULT_RATE_HZ,
    MAX_GAP_S,
    SyncReport,
    clean_stream,
    bridge_held_orientation,
    derive_acc_lin,
    gap_free_span,
    held_rows,
    interp_linear,
    interp_quat,
    uniform_clock,
)
from pdr_core.filter.lie import quat_normalize
from pdr_core.io.sequence import Reference, Sequence, validate

IMU_TYPES = {"TYPE_ACCELEROMETER": "accelerometer", "TYPE_GYROSCOPE": "gyroscope", "TYPE_ROTATION_VECTOR": "rotation vector"}
WAYPOINT = "TYPE_WAYPOINT"
ACC_LIN_DERIVED = "derived: acc - R_device^T g"
GT_FRAME = "floor plan: m from the lower-left corner of floor_image.png, x right, y up (not necessarily north-aligned)"
_DATA_LINE = re.compile(r"^\d{10,}\tTYPE_[A-Z_0-9]+\t", re.MULTILINE)
_HEAD_BYTES = 8192


def is_path_file(path: Path) -> bool:
    """True when ``path`` is a text file that begins like a path file (a ``#\\tstartTime:`` header or a
    ``unix_ms<TAB>TYPE_...`` data line in its first 8 kB)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEAD_BYTES).decode("utf-8", errors="replace")
    except OSError:
        return False
    first = head.lstrip("\ufeff").split("\n", 1)[0]
    return (first.startswith("#") and "startTime:" in first) or _DATA_LINE.search(head) is not None


def find(src: Path) -> tuple[list[Path], list[str]]:
    """Path files under ``src`` (a folder searched recursively, or one file), sorted, and notices."""
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_file():
        if not is_path_file(src):
            raise InputError(src, "not an indoor-location-competition path file (no '#\tstartTime:' header, no 'unix_ms\tTYPE_...' line)")
        return [src], []
    recs = sorted(p for p in src.rglob("*.txt") if p.is_file() and is_path_file(p))
    if not recs:
        raise InputError(src, "holds no indoor-location-competition path file (*.txt with a '#\tstartTime:' header)")
    return recs, []


def read_header(path: Path) -> dict[str, str]:
    """The ``key:value`` pairs of the ``#`` lines (the sensor lines' ``name`` values under ``sensors``, JSON)."""
    out: dict[str, str] = {}
    sensors: list[str] = []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for ln in fh:
            if not ln.startswith("#"):
                continue
            pairs = [kv.split(":", 1) for kv in ln[1:].strip().split("\t") if ":" in kv]
            keys = [k.strip() for k, _ in pairs]
            if "type" in keys and "name" in keys:
                sensors.append(dict((k.strip(), v.strip()) for k, v in pairs)["name"])
                continue
            for k, v in pairs:
                out.setdefault(k.strip(), v.strip())
    out["sensors"] = strict_json.dumps(sensors, ensure_ascii=False)
    return out


def floor_number(name: str) -> float:
    """The Kaggle competition's floor number of a ``FloorName``: F1/1F -> 0, F2 -> 1, B1/1B -> -1; NaN otherwise."""
    n = (name or "").strip().upper()
    m = re.fullmatch(r"F(\d+)|(\d+)F", n)
    if m:
        return float(int(m.group(1) or m.group(2)) - 1)
    m = re.fullmatch(r"B(\d+)|(\d+)B", n)
    if m:
        return float(-int(m.group(1) or m.group(2)))
    return float("nan")


def _layout(rec: Path) -> tuple[Path, str | None, Path | None]:
    """The dataset root, the site folder's name and the floor folder (holding ``floor_info.json``) of a path
    file, from its folders: ``ROOT[/data]/<site>/<floor>/path_data_files/<id>.txt`` (upstream) or
    ``ROOT/train/<site>/<floor>/<id>.txt`` (Kaggle, plan in ``ROOT/metadata/<site>/<floor>/``); otherwise the
    file's folder is the root and there is no site folder or plan."""
    rec = Path(rec).absolute()
    par = rec.parents
    if rec.parent.name == "path_data_files" and len(par) >= 4:
        floor_dir, site = par[1], par[2].name
        root = par[4] if par[3].name == "data" and len(par) >= 5 else par[3]
        return root, site, floor_dir
    if len(par) >= 4 and par[2].name in ("train", "test"):
        root = par[3]
        meta = root / "metadata" / par[1].name / par[0].name
        return root, par[1].name, meta if meta.is_dir() else None
    return rec.parent, None, None


def name_for(rec: Path, root: Path | None = None) -> str:
    """``xyz10_<site folder>_<floor folder>_<path id>`` (``site1_B1`` upstream), or ``xyz10_<path id>`` for a file
    outside a site/floor layout."""
    rec = Path(rec)
    _, site, floor_dir = _layout(rec)
    if site is None:
        return f"xyz10_{rec.stem}"
    floor = rec.parent.parent.name if rec.parent.name == "path_data_files" else rec.parent.name
    return f"xyz10_{site}_{floor}_{rec.stem}"


def read_lines(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The IMU streams ``{TYPE: (n, 4) [t_s, x, y, z]}`` and the waypoints (m, 3) ``[t_s, x, y]`` of a path file.

    Values beyond the first three (accuracy) are ignored. :class:`InputError` for a value that is not a number,
    a line of a needed type with too few values, or a file without IMU lines or waypoints.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, not a path file")
    want = {**{k: 3 for k in IMU_TYPES}, WAYPOINT: 2}
    rows: dict[str, list[list[str]]] = {k: [] for k in want}
    lines_of: dict[str, list[int]] = {k: [] for k in want}
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for i, ln in enumerate(fh, 1):
            if ln.startswith("#"):
                continue
            c = ln.rstrip("\r\n").split("\t")
            if len(c) < 2 or c[1] not in want:
                continue
            k = want[c[1]]
            if len(c) < 2 + k:
                raise InputError(path, f"line {i}: {c[1]} has {len(c) - 2} value(s), expected {k}")
            rows[c[1]].append([c[0], *c[2 : 2 + k]])
            lines_of[c[1]].append(i)
    out: dict[str, np.ndarray] = {}
    for typ, r in rows.items():
        try:
            a = np.array(r, dtype=float).reshape(len(r), want[typ] + 1)
        except ValueError:
            for j, x in enumerate(r):
                try:
                    [float(v) for v in x]
                except ValueError:
                    raise InputError(path, f"line {lines_of[typ][j]}: {typ} has a value that is not a number ({' '.join(x)})") from None
            raise
        a[:, 0] /= 1000.0  # unix ms -> s (a division: the nearest double to the decimal)
        out[typ] = a
    missing = [k for k in IMU_TYPES if len(out[k]) < 2]
    if len(missing) == len(IMU_TYPES):
        raise InputError(path, "no IMU lines (TYPE_ACCELEROMETER, TYPE_GYROSCOPE, TYPE_ROTATION_VECTOR): not a path file, or an empty one")
    if missing:
        raise InputError(path, f"fewer than 2 {' or '.join(missing)} lines: the accelerometer, gyro and rotation vector are all needed")
    return out, out.pop(WAYPOINT)


def rotation_vector_to_quat(xyz: np.ndarray) -> np.ndarray:
    """Android rotation vector x y z (n, 3) -> unit quaternions (n, 4) w x y z with ``w = sqrt(1 - |xyz|^2)``
    (clipped at 0 where rounding makes ``|xyz|`` exceed 1)."""
    xyz = np.asarray(xyz, dtype=float)
    w = np.sqrt(np.clip(1.0 - np.sum(xyz * xyz, axis=1), 0.0, None))
    return quat_normalize(np.column_stack([w, xyz]))


def _waypoints(path: Path, wp: np.ndarray, report: SyncReport) -> tuple[np.ndarray, np.ndarray]:
    """Waypoint times (m,) s and positions (m, 2) m in time order, repeated stamps dropped (first kept)."""
    if not np.all(np.isfinite(wp)):
        i = int(np.argmax(~np.all(np.isfinite(wp), axis=1)))
        raise InputError(path, f"waypoint {i + 1} is not finite")
    order = np.argsort(wp[:, 0], kind="stable")
    wp = wp[order]
    keep = np.concatenate([[True], np.diff(wp[:, 0]) > 0])
    if not keep.all():
        report.duplicates["waypoints"] = int(np.sum(~keep))
    return wp[keep, 0], wp[keep, 1:3]


def _plan(floor_dir: Path | None, root: Path) -> dict[str, object]:
    """Attributes of the floor plan: its size (floor_info.json) and the image's path relative to ``root``."""
    if floor_dir is None:
        return {}
    out: dict[str, object] = {}
    info = floor_dir / "floor_info.json"
    if info.is_file():
        try:
            mi = json.loads(info.read_text(encoding="utf-8"))["map_info"]
            out["floor_plan_size_m"] = [float(mi["width"]), float(mi["height"])]
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(info, f"no map_info width and height ({type(e).__name__})") from None
    img = floor_dir / "floor_image.png"
    if img.is_file():
        out["floor_image"] = img.relative_to(root).as_posix()
    return out


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """One path file -> a validated :class:`Sequence` at ``rate_hz`` with its waypoints as the reference (none
    without ``TYPE_WAYPOINT`` lines)."""
    rec = Path(rec)
    streams, wp = read_lines(rec)
    head = read_header(rec)
    report = SyncReport()
    t_a, acc = clean_stream(rec, "accelerometer", streams["TYPE_ACCELEROMETER"][:, 0], streams["TYPE_ACCELEROMETER"][:, 1:], report)
    t_g, gyr = clean_stream(rec, "gyroscope", streams["TYPE_GYROSCOPE"][:, 0], streams["TYPE_GYROSCOPE"][:, 1:], report)
    t_r, rv = clean_stream(rec, "rotation vector", streams["TYPE_ROTATION_VECTOR"][:, 0], streams["TYPE_ROTATION_VECTOR"][:, 1:], report)
    for name, a in (("accelerometer", acc), ("gyroscope", gyr), ("rotation vector", rv)):
        if not np.all(np.isfinite(a)):
            raise InputError(rec, f"{name}: non-finite values (first at sample {int(np.argmax(~np.all(np.isfinite(a), axis=1)))})")
    span = gap_free_span({"accelerometer": t_a, "gyroscope": t_g, "rotation vector": t_r}, MAX_GAP_S)
    t = uniform_clock(rec, {"accelerometer": (t_a[0], t_a[-1]), "gyroscope": (t_g[0], t_g[-1]), "rotation vector": (t_r[0], t_r[-1]), "gap-free span": span}, rate_hz)
    acc_u = interp_linear(t, t_a, acc)
    # the logger writes the last rotation vector with every accelerometer event: a repeated value is a stale one,
    # bridged by the gyro between the fresh values around it
    q_raw, n_held, hold_s = bridge_held_orientation(t_r, rotation_vector_to_quat(rv), held_rows(rv), interp_linear(t_r, t_g, gyr))
    q_dev = interp_quat(t, t_r, q_raw)
    floor_name = head.get("FloorName", "")
    fl = floor_number(floor_name)
    gt = None  # a path file without TYPE_WAYPOINT lines tracks like any recording without a reference
    if len(wp):
        t_w, p_w = _waypoints(rec, wp, report)
        gt = Reference(
            t_s=t_w,
            p_m=np.column_stack([p_w, np.full(len(t_w), np.nan)]),
            q_wxyz=None,
            valid=np.ones(len(t_w), bool),
            kind="waypoints",
            floor=np.full(len(t_w), fl),
        )
    root, _, floor_dir = _layout(rec)
    summary = report.summary()
    raw_hz = 1.0 / float(np.median(np.diff(t_a)))
    attrs: dict[str, object] = {
        "source_format": "xyz10",
        "device": " ".join(v for v in (head.get("Brand", ""), head.get("Model", "")) if v) or "unknown Android device",
        "placement": "handheld",
        "motion": "walking",
        "site": head.get("SiteID", ""),
        "site_name": head.get("SiteName", ""),
        "floor": floor_name,
        "floor_id": head.get("FloorId", ""),
        "floor_number": fl,
        "android": head.get("AndroidName", ""),
        "sensors": head["sensors"],
        "original_files": [rec.absolute().relative_to(root).as_posix()],
        "acc_lin_source": ACC_LIN_DERIVED,
        "rate_hz": float(rate_hz),
        "raw_rate_hz": round(raw_hz, 1),
        **({"gt_time_offset_s": 0.0, "gt_frame": GT_FRAME} if gt is not None else {}),
        "q_device_frame": "east-north-up, magnetic north (Android rotation vector)",
        "heading_reference": "magnetic north",
        "sync_report": summary if summary else "no duplicate stamps or gaps",
        "q_device_held_rows": n_held,
        "q_device_longest_hold_s": round(hold_s, 3),
        "imu_span_s": [float(t[0]), float(t[-1])],
        **_plan(floor_dir, root),
    }
    if "startTime" in head:
        try:
            attrs["start_time_s"] = float(head["startTime"]) / 1000.0
        except ValueError:
            pass
    seq = Sequence(
        t_s=t,
        gyro_rad_s=interp_linear(t, t_g, gyr),
        acc_lin_m_s2=derive_acc_lin(acc_u, q_dev),
        acc_m_s2=acc_u,
        q_device_wxyz=q_dev,
        gt=gt,
        attrs=attrs,
        name=name_for(rec),
    )
    return validate(seq, rec)
