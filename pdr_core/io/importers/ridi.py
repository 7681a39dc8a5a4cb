"""RIDI recordings (``<name>/processed/data.csv``, as published) -> :class:`~pdr_core.io.sequence.Sequence`.

One comma-separated file per recording with a header row of named columns, read by name:

- ``time`` (ns, the phone's sensor clock), ``gyro_x..z`` (rad/s), ``acce_x..z`` (m/s^2, with gravity),
  ``linacce_x..z`` (m/s^2, Android linear acceleration: gravity-free, our sign), ``pos_x..z`` (m, Tango
  position, world z up), ``ori_w, ori_x..z`` (Tango orientation, world-from-phone: RIDI's own code
  rotates ``linacce`` into the world with it) - all required;
- ``game_rv_w..z`` (game rotation vector) or, when absent, ``rv_w..z`` (the published files carry only
  these; RoNIN's RIDI loader uses them as the game rotation vector) -> ``q_device``; optional.

Other columns (``grav_*``, ``magnet_*``, a leading unnamed index) are ignored. The streams already
share one clock: the IMU is resampled onto a uniform clock at ``rate_hz``; the reference stays at the
file's rows (``gt_time_offset_s = 0``), invalid where not finite.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importers._sync import DEFAULT_RATE_HZ, SyncReport, clean_stream, interp_linear, interp_quat, read_table, uniform_clock
from pdr_core.filter.lie import quat_normalize
from pdr_core.io.sequence import Reference, Sequence, validate

NS_TO_S = 1e-9
REQUIRED = {
    "gyro": ["gyro_x", "gyro_y", "gyro_z"],
    "acce": ["acce_x", "acce_y", "acce_z"],
    "linacce": ["linacce_x", "linacce_y", "linacce_z"],
    "pos": ["pos_x", "pos_y", "pos_z"],
    "ori": ["ori_w", "ori_x", "ori_y", "ori_z"],
}
DEVICE_ORIENTATION = (["game_rv_w", "game_rv_x", "game_rv_y", "game_rv_z"], ["rv_w", "rv_x", "rv_y", "rv_z"])
PLACEMENTS = ("handheld", "leg", "bag", "body")
_CSV = Path("processed") / "data.csv"


def _csv_of(rec: Path) -> Path:
    rec = Path(rec)
    return rec if rec.suffix == ".csv" else rec / _CSV


def find(src: Path) -> tuple[list[Path], list[str]]:
    """Recording folders (holding ``processed/data.csv``) under ``src``, sorted, and notices.

    ``src`` may be a dataset root, one recording folder or its ``data.csv`` (returned as given)."""
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_file():
        if src.name != "data.csv":
            raise InputError(src, "not a RIDI recording (expected processed/data.csv)")
        return [src], []
    if (src / _CSV).is_file():
        return [src], []
    recs, notices = [], []
    for proc in sorted(p for p in src.rglob("processed") if p.is_dir()):
        if (proc / "data.csv").is_file():
            recs.append(proc.parent)
        elif (proc / "data.pkl").exists():
            notices.append(f"{proc.parent}: skipped (only processed/data.pkl; pickles are not read)")
        else:
            notices.append(f"{proc.parent}: skipped (no processed/data.csv)")
    if not recs:
        raise InputError(src, "holds no RIDI recording (a folder with processed/data.csv)")
    return sorted(recs), notices


def _folder(rec: Path) -> Path:
    rec = Path(rec)
    if rec.suffix == ".csv":
        return rec.parent.parent if rec.parent.name == "processed" else rec.parent
    return rec


def name_for(rec: Path, root: Path) -> str:
    """The recording folder's name (e.g. ``hang_leg1``)."""
    return _folder(Path(rec).absolute()).name


def read_columns(path: Path) -> dict[str, np.ndarray]:
    """A CSV with a header row -> {column name: (rows,) float64}. :class:`InputError` when unreadable."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, not a data file")
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        header = next((ln for ln in fh if ln.strip()), None)
    if header is None:
        raise InputError(path, "file is empty")
    names = [h.strip().strip('"') for h in header.rstrip("\n").split(",")]
    def numeric(h: str) -> bool:
        try:
            float(h)
            return True
        except ValueError:
            return False

    if all(numeric(h) for h in names if h):
        raise InputError(path, "no header row with column names")
    data = read_table(path, len(names), delimiter=",")
    return {n: data[:, i] for i, n in enumerate(names) if n}


def _take(path: Path, cols: dict[str, np.ndarray], names: list[str]) -> np.ndarray:
    missing = [n for n in names if n not in cols]
    if missing:
        raise InputError(path, f"missing column '{missing[0]}'" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    return np.stack([cols[n] for n in names], axis=1)


def _placement_person(name: str) -> tuple[str, str]:
    parts = name.split("_")
    person = parts[0] if len(parts) > 1 else "unknown"
    for p in parts[1:]:
        base = re.sub(r"\d+$", "", p).lower()
        if base in PLACEMENTS:
            return base, person
    return "unknown", person


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """One RIDI recording (folder or its ``data.csv``) -> a validated :class:`Sequence` at ``rate_hz``."""
    path = _csv_of(rec)
    cols = read_columns(path)
    if "time" not in cols:
        raise InputError(path, "missing column 'time'")
    streams = {k: _take(path, cols, v) for k, v in REQUIRED.items()}
    dev = next((n for n in DEVICE_ORIENTATION if all(c in cols for c in n)), None)
    if dev is not None:
        streams["device_ori"] = _take(path, cols, dev)
    order = list(streams)
    x = np.concatenate([streams[k] for k in order], axis=1)
    report = SyncReport()
    t_raw, x = clean_stream(path, "data.csv", cols["time"] * NS_TO_S, x, report)
    split = np.cumsum([streams[k].shape[1] for k in order])[:-1]
    s = dict(zip(order, np.split(x, split, axis=1)))
    imu_cols = np.concatenate([s["gyro"], s["acce"], s["linacce"]], axis=1)
    if not np.all(np.isfinite(imu_cols)):
        bad = int(np.argmax(~np.all(np.isfinite(imu_cols), axis=1)))
        raise InputError(path, f"non-finite IMU values (first at data row {bad + 1})")
    t = uniform_clock(path, {"imu": (float(t_raw[0]), float(t_raw[-1]))}, rate_hz)
    q_device = None
    if dev is not None:
        q = s["device_ori"]
        ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(np.nan_to_num(q), axis=1) > 0.5)
        if np.sum(ok) >= 2:
            q_device = interp_quat(t, t_raw[ok], quat_normalize(q[ok]))
    p, q = s["pos"], s["ori"]
    valid = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
    valid &= np.linalg.norm(np.where(valid[:, None], q, 0.0), axis=1) > 0.5
    q_gt = np.full_like(q, np.nan)
    q_gt[valid] = quat_normalize(q[valid])
    gt = Reference(t_s=t_raw.copy(), p_m=np.where(valid[:, None], p, np.nan), q_wxyz=q_gt, valid=valid)
    folder = _folder(Path(rec).absolute())
    placement, person = _placement_person(folder.name)
    summary = report.summary()
    attrs = {
        "source_format": "ridi",
        "device": "Android phone with Tango (RIDI)",
        "placement": placement,
        "person": person,
        "motion": "walking",
        "original_files": [str(path.absolute().relative_to(folder.parent))],
        "acc_lin_source": "device: Android linear acceleration (linacce)",
        "q_device_source": "game_rv" if dev is DEVICE_ORIENTATION[0] else ("rv" if dev is not None else "none"),
        # the game rotation vector has no magnetometer: its yaw is arbitrary; the rotation vector's is magnetic north
        "heading_reference": "arbitrary" if dev is DEVICE_ORIENTATION[0] else ("magnetic north" if dev is not None else "none"),
        "rate_hz": float(rate_hz),
        "sync_report": summary if summary else "no duplicate stamps or gaps",
        "gt_time_offset_s": 0.0,
    }
    seq = Sequence(
        t_s=t,
        gyro_rad_s=interp_linear(t, t_raw, s["gyro"]),
        acc_lin_m_s2=interp_linear(t, t_raw, s["linacce"]),
        acc_m_s2=interp_linear(t, t_raw, s["acce"]),
        q_device_wxyz=q_device,
        gt=gt,
        attrs=attrs,
        name=folder.name,
    )
    return validate(seq, path)
