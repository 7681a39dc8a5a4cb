"""RoNIN recordings (``<name>/data.hdf5`` + ``<name>/info.json``, as published) -> :class:`Sequence`.

Datasets read by name from ``data.hdf5``:

- ``synced/time`` (s), ``synced/gyro`` (rad/s, calibrated; when absent ``synced/gyro_uncalib`` minus
  ``info["imu_init_gyro_bias"]``), ``synced/acce`` (m/s^2 with gravity; corrected as
  ``imu_acce_scale * (acce - imu_acce_bias)`` when info.json gives both), ``synced/linacce`` (Android
  linear acceleration), ``synced/game_rv`` or else ``synced/rv`` (w x y z) -> ``q_device``;
- ``pose/tango_pos`` (m) and ``pose/tango_ori`` (w x y z): the pose of the Tango phone worn on the
  body, not of the IMU phone.

The IMU phone's orientation in the Tango world is what RoNIN's published loader uses: the game
rotation vector aligned once at the start through ``info["start_calibration"]`` (the IMU-to-Tango
rotation measured while both phones were held together):
``q_world_phone(t) = tango_ori[0] * start_calibration * game_rv[0]^* * game_rv(t)``. That is
``gt.q``; its quality is what ``info["grv_ori_error"]`` states (RoNIN's end-alignment error of the
game rotation vector; its loader falls back to other sources above 20), copied to
``attrs["gt_ori_error"]``. Frames before ``info["start_frame"]`` are dropped, as the loader does.
The reference stays at the file's rows (``gt_time_offset_s = 0``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importers._sync import DEFAULT_RATE_HZ, SyncReport, clean_stream, interp_linear, interp_quat, uniform_clock
from pdr_core.filter.lie import quat_conj, quat_mul, quat_normalize
from pdr_core.io.sequence import Reference, Sequence, validate

DATA = "data.hdf5"
INFO = "info.json"


def find(src: Path) -> tuple[list[Path], list[str]]:
    """Recording folders (holding ``data.hdf5`` and ``info.json``) under ``src``, sorted, and notices.

    ``src`` may be a dataset root, one recording folder or its ``data.hdf5``."""
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_file():
        if src.name != DATA:
            raise InputError(src, f"not a RoNIN recording (expected a folder with {DATA} and {INFO})")
        src = src.parent
    if (src / DATA).is_file():
        if not (src / INFO).is_file():
            raise InputError(src / INFO, f"no such file (the recording's {INFO})")
        return [src], []
    recs, notices = [], []
    for d in sorted(p.parent for p in src.rglob(DATA) if p.is_file()):
        if (d / INFO).is_file():
            recs.append(d)
        else:
            notices.append(f"{d}: skipped (no {INFO} beside {DATA})")
    if not recs:
        raise InputError(src, f"holds no RoNIN recording (a folder with {DATA} and {INFO})")
    return recs, notices


def _folder(rec: Path) -> Path:
    rec = Path(rec).absolute()
    return rec.parent if rec.name == DATA else rec


def name_for(rec: Path, root: Path) -> str:
    """The recording folder's name (e.g. ``a000_1``)."""
    return _folder(rec).name


def _read_info(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"not valid JSON ({e})") from None
    if not isinstance(info, dict):
        raise InputError(path, "expected a JSON object")
    return info


def _vector(path: Path, info: dict, key: str, n: int) -> np.ndarray:
    if key not in info:
        raise InputError(path, f"missing key '{key}'")
    try:
        v = np.asarray(info[key], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(path, f"'{key}' is not a list of numbers") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise InputError(path, f"'{key}' must hold {n} finite numbers")
    return v


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """One RoNIN recording (folder or its ``data.hdf5``) -> a validated :class:`Sequence` at ``rate_hz``."""
    import h5py

    folder = _folder(rec)
    data_path, info_path = folder / DATA, folder / INFO
    if not data_path.is_file():
        raise InputError(data_path, "no such file")
    info = _read_info(info_path)
    try:
        fh = h5py.File(data_path, "r")
    except OSError:
        raise InputError(data_path, "not an HDF5 file (or truncated)") from None

    def get(name: str, ncols: int | None, required: bool = True):
        if name not in fh:
            if required:
                raise InputError(data_path, f"missing dataset {name}")
            return None
        obj = fh[name]
        if not isinstance(obj, h5py.Dataset):
            raise InputError(data_path, f"{name} is not a dataset")
        a = np.asarray(obj[()], dtype=float)
        want = (ncols,) if ncols else ()
        if a.ndim != 1 + len(want) or a.shape[1:] != want:
            raise InputError(data_path, f"{name} must have shape (N{', ' + str(ncols) if ncols else ''}), found {a.shape}")
        return a

    notes: dict[str, str] = {}
    with fh:
        t_raw = get("synced/time", None)
        n = len(t_raw)
        if n == 0:
            raise InputError(data_path, "synced/time is empty")
        gyro = get("synced/gyro", 3, required=False)
        if gyro is None:
            gyro_u = get("synced/gyro_uncalib", 3, required=False)
            if gyro_u is None:
                raise InputError(data_path, "missing dataset synced/gyro (nor synced/gyro_uncalib)")
            gyro = gyro_u - _vector(info_path, info, "imu_init_gyro_bias", 3)
            notes["gyro_source"] = "synced/gyro_uncalib - imu_init_gyro_bias"
        else:
            notes["gyro_source"] = "synced/gyro"
        acce = get("synced/acce", 3)
        if "imu_acce_scale" in info and "imu_acce_bias" in info:
            acce = _vector(info_path, info, "imu_acce_scale", 3) * (acce - _vector(info_path, info, "imu_acce_bias", 3))
            notes["acc_calibration"] = "imu_acce_scale * (acce - imu_acce_bias)"
        linacce = get("synced/linacce", 3)
        grv = get("synced/game_rv", 4, required=False)
        notes["q_device_source"] = "synced/game_rv"
        if grv is None:
            grv = get("synced/rv", 4, required=False)
            notes["q_device_source"] = "synced/rv"
            if grv is None:
                raise InputError(data_path, "missing dataset synced/game_rv (nor synced/rv)")
        tango_pos = get("pose/tango_pos", 3)
        tango_ori = get("pose/tango_ori", 4)
    for name, a in (("synced/gyro", gyro), ("synced/acce", acce), ("synced/linacce", linacce), ("synced/game_rv", grv),
                    ("pose/tango_pos", tango_pos), ("pose/tango_ori", tango_ori)):
        if len(a) != n:
            raise InputError(data_path, f"{name} has {len(a)} rows, synced/time has {n}")
    q_it = _vector(info_path, info, "start_calibration", 4)  # IMU-to-Tango rotation, w x y z
    start = info.get("start_frame", 0)
    if not isinstance(start, int) or not 0 <= start < n - 1:
        raise InputError(info_path, f"'start_frame' must be an integer in [0, {n - 2}], found {start!r}")

    x = np.concatenate([gyro, acce, linacce, grv, tango_pos, tango_ori], axis=1)[start:]
    report = SyncReport()
    t_s, x = clean_stream(data_path, "synced/time", t_raw[start:], x, report)
    gyro, acce, linacce, grv, p, q_to = np.split(x, [3, 6, 9, 13, 16], axis=1)
    if not np.all(np.isfinite(np.concatenate([gyro, acce, linacce], axis=1))):
        raise InputError(data_path, "non-finite IMU values")
    if not np.all(np.isfinite(grv)) or np.any(np.linalg.norm(grv, axis=1) < 0.5):
        raise InputError(data_path, f"{notes['q_device_source']} holds non-finite or zero quaternions")
    grv = quaternion_continuous(quat_normalize(grv))
    valid = np.all(np.isfinite(p), axis=1)
    ok_ori = np.all(np.isfinite(q_to), axis=1) & (np.linalg.norm(np.nan_to_num(q_to), axis=1) > 0.5)
    if not ok_ori[0]:
        raise InputError(data_path, "pose/tango_ori is not valid at the first frame used (needed for the alignment)")
    # the loader's alignment: q_wp(t) = tango_ori[0] * start_calibration * grv[0]^* * grv(t)
    rotor = quat_mul(quat_mul(quat_normalize(q_to[0]), quat_normalize(q_it)), quat_conj(grv[0]))
    q_wp = quat_normalize(quat_mul(rotor[None, :], grv))

    t = uniform_clock(data_path, {"imu": (float(t_s[0]), float(t_s[-1]))}, rate_hz)
    gt = Reference(
        t_s=t_s.copy(),
        p_m=np.where(valid[:, None], p, np.nan),
        q_wxyz=np.where(valid[:, None], q_wp, np.nan),
        valid=valid,
    )
    summary = report.summary()
    attrs = {
        "source_format": "ronin",
        "heading_reference": "magnetic north" if notes.get("q_device_source") == "synced/rv" else "arbitrary",
        "device": str(info.get("device", "unknown")),
        "placement": str(info.get("placement", "unknown")),
        "person": str(info.get("person", info.get("subject", "unknown"))),
        "motion": "walking",
        "original_files": [f"{folder.name}/{DATA}", f"{folder.name}/{INFO}"],
        "acc_lin_source": "device: Android linear acceleration (synced/linacce)",
        "rate_hz": float(rate_hz),
        "sync_report": summary if summary else "no duplicate stamps or gaps",
        "gt_time_offset_s": 0.0,
        "gt_orientation": "game rotation vector aligned at the start (tango_ori[0] * start_calibration * game_rv[0]^*)",
        "gt_position": "pose/tango_pos: the body-worn Tango phone",
        "gt_ori_error": float(info["grv_ori_error"]) if isinstance(info.get("grv_ori_error"), (int, float)) else None,
        "start_frame": start,
        **notes,
    }
    seq = Sequence(
        t_s=t,
        gyro_rad_s=interp_linear(t, t_s, gyro),
        acc_lin_m_s2=interp_linear(t, t_s, linacce),
        acc_m_s2=interp_linear(t, t_s, acce),
        q_device_wxyz=interp_quat(t, t_s, grv),
        gt=gt,
        attrs=attrs,
        name=folder.name,
    )
    return validate(seq, data_path)


def quaternion_continuous(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions with signs flipped so that consecutive ones have a non-negative dot product."""
    q = np.asarray(q_wxyz, dtype=float)
    dots = np.sum(q[1:] * q[:-1], axis=1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    return q * flips[:, None]
