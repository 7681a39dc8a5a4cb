"""OxIOD "syn" recordings (iPhone at 100 Hz, Vicon reference) -> :class:`~pdr_core.io.sequence.Sequence`.

A recording is ``.../<placement>/<folder>/syn/imuN.csv`` with ``viN.csv`` beside it; rows of the two
files correspond one to one and the time is the row index / 100 (the stored time column has too few
digits to be used). The time and header columns are never used; where they carry no order (constant,
rounded, not increasing) ``sync_report`` says so, and a header that is not a counter gets a notice. The
rows are not quite simultaneous: the gyro against the Vicon angular rate shows a constant lag of -50 to
+29 ms on the development recordings (-50 ms on handheld/data1 #4). By default that lag, measured per
recording (:func:`~pdr_core.io.importers._reference_fix.estimate_lag`), is added to the reference times and
recorded in ``attrs["gt_time_offset_s"]``; ``align_clock=False`` keeps ``row / 100``
(``gt_time_offset_s = 0.0``) and records the lag only in ``gt_lag_estimate_s``.

``imuN.csv`` (16 columns, no header): time, roll pitch yaw (rad), rotation rate x y z (rad/s),
gravity x y z (g), user acceleration x y z (g), magnetic field x y z (uT). CoreMotion signs:

- specific force ``acc = -(gravity + user) 9.81``;
- CoreMotion's gravity-free acceleration is ``-9.81 user``. Checked on the five development recordings: the
  Vicon position, smoothed and differentiated twice, rotated into the phone frame, correlates with
  ``-9.81 user`` at +0.66 to +0.88 (stacked axes), and with ``+9.81 user`` at the opposite value. It is not
  written: ``/imu/acc_lin`` is ``acc - 9.81 up_own`` from the importer's own tilt
  (:func:`~pdr_core.io.attitude.own_acc_lin`), because CoreMotion's gravity is 3.3-3.4 deg off the
  Vicon's in tilt (median) on the user2 recordings, against 1.5-1.6 deg for the importer's, and the paper mode
  integrates the 0.5 m/s^2 that leaks into the horizontal (``attrs["acc_lin_phone_source"]`` names it);
- attitude: ``R_world_phone = Rz(yaw) Rx(pitch) Ry(roll)`` (CoreMotion's frame, z up, arbitrary
  heading). Checked: ``R^T [0, 0, -1]`` reproduces the gravity columns within 1e-4 g, the opposite
  yaw sign does not reproduce the gyro; against the Vicon orientation the tilt agrees within a few
  degrees after a yaw offset (which drifts: that frame has no magnetic heading).

``viN.csv`` (9 columns): time, sequence number, translation x y z (m), quaternion x y z w (scalar
last) of the Vicon body, world z up. The body is not the phone: the fixed rotation ``R_body_phone``
is estimated per recording from the gyro and the reference angular rate
(:func:`~pdr_core.io.importers._reference_fix.estimate_frame_rotation`: biases removed by centring,
Wahba/Kabsch by SVD, refitted without outliers, the gyro shifted by the lag found from the
cross-correlation peak), and ``gt.q = q_world_body * q_body_phone`` is world-from-phone. The rotation
is stored in ``attrs["gt_R_body_phone_q_wxyz"]``, its angle and RMS residual (rad/s) beside it; the
measured lag in ``attrs["gt_lag_estimate_s"]``.

Vicon glitch rules (``valid = False``; the reference stays at its own 100 Hz, NaN where invalid):

1. stale frames: a row equal to the previous one (the values decide: the header column, a sequence number,
   is informational and in published files may be rounded to three digits or constant);
2. jumps: a position more than 5 cm from the median of its 5 usable neighbours each side;
3. a gate that walks forward from the last accepted sample: a sample is rejected when the implied
   speed exceeds 5 m/s (+3 cm jitter), or when its orientation differs from the last accepted one
   propagated by the gyro by more than 0.1 rad + 0.2 rad/s * elapsed (180-degree flips and spikes:
   an angular rate far above the gyro's). After 0.5 s without an accepted sample the gate restarts
   at a sample that its next five neighbours agree with.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importers._reference_fix import (
    GlitchRules,
    estimate_frame_rotation,
    estimate_lag,
    flag_glitches,
    relative_rates,
)
from pdr_core.io.attitude import bad_spans_notice, judge_device, own_acc_lin
from pdr_core.io.importers._sync import (
    DEFAULT_RATE_HZ,
    GRAVITY_M_S2,
    SyncReport,
    clean_stream,
    clipped_samples,
    interp_linear,
    interp_quat,
    mask_on_clock,
    read_table,
    uniform_clock,
)
from pdr_core.filter.lie import quat_mul, quat_normalize, rot_to_quat, so3_exp
from pdr_core.io.sequence import Reference, Sequence, validate

RATE_RAW_HZ = 100.0
IMU_COLUMNS = 16
VI_COLUMNS = 9
ACC_LIN_DEVICE = "device: CoreMotion userAcceleration"
ACC_LIN_OWN = "derived: acc - R_own^T g"  # the importer's own gyro + accelerometer tilt (pdr_core/io/attitude.py)
# top-level folders of the published dataset (spaces as on the download, underscores as unpacked here)
PLACEMENTS = ("handheld", "pocket", "handbag", "trolley", "slow_walking", "running", "multi_devices", "multi_users", "large_scale")
COUNTER_MIN_STEPS = 0.9  # a column counts rows when this fraction of its steps increase
_IMU_RE = re.compile(r"^imu(\d+)\.csv$")
_USER_RE = re.compile(r"^user\d+$")


def _norm(name: str) -> str:
    return name.strip().lower().replace(" ", "_")


def _number(rec: Path) -> int:
    m = _IMU_RE.match(rec.name)
    if m is None:
        raise InputError(rec, "not an OxIOD recording (expected a file named imuN.csv)")
    return int(m.group(1))


def _vi_path(rec: Path) -> Path:
    return rec.parent / f"vi{_number(rec)}.csv"


def find(src: Path) -> tuple[list[Path], list[str]]:
    """Recordings (``imuN.csv`` paths inside ``syn`` folders) under ``src``, sorted, and notices.

    ``src`` may be the dataset root, any folder above ``syn``, a ``syn`` folder or one ``imuN.csv``.
    An ``imuN.csv`` without ``viN.csv`` beside it is skipped with a notice.
    """
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if src.is_file():
        _number(src)
        if not _vi_path(src).exists():
            raise InputError(_vi_path(src), "no such file (the reference viN.csv beside imuN.csv)")
        return [src], []
    cands = [p for p in src.rglob("imu*.csv") if p.is_file() and _IMU_RE.match(p.name)]
    notices: list[str] = []
    recs: list[Path] = []
    for p in cands:
        if p.parent.name != "syn":
            notices.append(f"{p}: skipped (not inside a 'syn' folder)")
        elif not _vi_path(p).exists():
            notices.append(f"{p}: skipped (no {_vi_path(p).name} beside it)")
        else:
            recs.append(p)
    if not recs:
        raise InputError(src, "holds no OxIOD recording (syn/imuN.csv with viN.csv beside it)")
    recs.sort(key=lambda p: (str(p.parent), _number(p)))
    notices.sort()
    return recs, notices


def _layout(rec: Path, root: Path | None) -> tuple[Path, list[str]]:
    """The dataset root for ``rec`` and the folders between it and ``syn``.

    A known placement folder among the ancestors of ``syn`` marks the top (the root is the folder
    above it); otherwise the folders between ``root`` and ``syn``; otherwise the two folders above ``syn``.
    """
    rec = Path(rec).absolute()
    syn = rec.parent
    ancestors = list(syn.parents)  # nearest first
    known = [i for i, a in enumerate(ancestors) if _norm(a.name) in PLACEMENTS]
    if known:
        top = known[-1]
    else:
        top = None
        if root is not None:
            root = Path(root).absolute()
            for i, a in enumerate(ancestors):
                if a == root:
                    top = i - 1 if i > 0 else None
                    break
        if top is None:
            top = min(1, len(ancestors) - 1)
    between = [ancestors[i].name for i in range(top, -1, -1)]
    return ancestors[top].parent, between


def name_for(rec: Path, root: Path) -> str:
    """``oxiod_`` + the folders between the dataset root and ``syn`` + ``_N``, e.g. ``oxiod_handheld_data1_2``."""
    _, between = _layout(Path(rec), root)
    return "_".join(["oxiod"] + [_norm(b) for b in between] + [str(_number(Path(rec)))])


def _read(path: Path, ncols: int, *, empty_as_nan: bool = False) -> np.ndarray:
    data = read_table(path, ncols, delimiter=",", empty_as_nan=empty_as_nan)
    with open(path, "r", encoding="utf-8-sig") as fh:
        first = next(ln for ln in fh if ln.strip())
    n = len(first.split(","))
    if n != ncols:
        raise InputError(path, f"expected {ncols} comma-separated columns, found {n}")
    return data


def _column_order(x: np.ndarray) -> str:
    """How an informational column (the files' time, the Vicon header) reads: ``"counter"`` when at least
    :data:`COUNTER_MIN_STEPS` of its steps are positive (repeats at stale frames and dropped frames allowed),
    otherwise a phrase saying why it carries no order (constant, rounded, non-increasing)."""
    x = np.asarray(x, dtype=float)
    finite = x[np.isfinite(x)]
    distinct = len(np.unique(finite))
    if distinct <= 1:
        return "constant"
    up = float(np.mean(np.diff(x) > 0)) if len(x) > 1 else 0.0
    if up >= COUNTER_MIN_STEPS:
        return "counter"
    if distinct < 0.5 * len(x):
        return f"rounded ({distinct} distinct values in {len(x)} rows)"
    return f"not increasing ({100 * up:.0f}% of its steps increase)"


def attitude_to_quat(roll_rad: np.ndarray, pitch_rad: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """CoreMotion attitude -> world-from-phone quaternion (N, 4) w x y z: ``Rz(yaw) Rx(pitch) Ry(roll)``."""
    n = len(roll_rad)
    z = np.zeros(n)
    Rz = so3_exp(np.stack([z, z, yaw_rad], axis=1))
    Rx = so3_exp(np.stack([pitch_rad, z, z], axis=1))
    Ry = so3_exp(np.stack([z, roll_rad, z], axis=1))
    return rot_to_quat(Rz @ Rx @ Ry)


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ, *, align_clock: bool = True) -> Sequence:
    """One OxIOD recording (its ``imuN.csv`` path) -> a validated :class:`Sequence` at ``rate_hz``.

    IMU resampled onto a uniform clock (linear / slerp); the reference kept at 100 Hz on the IMU
    clock with glitches marked invalid (module docstring). With ``align_clock`` the reference times
    are ``row / 100 + gt_lag_estimate_s`` (the lag measured against the gyro), otherwise ``row / 100``;
    ``attrs["gt_time_offset_s"]`` holds the shift applied.
    """
    rec = Path(rec)
    if not rec.exists():
        raise InputError(rec, "no such file")
    if rec.is_dir():
        raise InputError(rec, "is a folder; give an imuN.csv file")
    vi_path = _vi_path(rec)
    if not vi_path.exists():
        raise InputError(vi_path, "no such file (the reference viN.csv beside imuN.csv)")
    imu = _read(rec, IMU_COLUMNS)
    vi = _read(vi_path, VI_COLUMNS, empty_as_nan=True)
    if len(imu) != len(vi):
        raise InputError(vi_path, f"has {len(vi)} rows but {rec.name} has {len(imu)}; the rows must correspond one to one")
    if not np.all(np.isfinite(imu[:, 1:13])):
        bad = int(np.argmax(~np.all(np.isfinite(imu[:, 1:13]), axis=1)))
        raise InputError(rec, f"non-finite IMU values (first at data row {bad + 1})")
    n = len(imu)
    t_raw = np.arange(n) / RATE_RAW_HZ
    report = SyncReport()
    # the time and header columns are informational (module docstring): never used; said when they carry no order
    for label, col in ((f"{rec.name} time", imu[:, 0]), (f"{vi_path.name} time", vi[:, 0]), (f"{vi_path.name} header", vi[:, 1])):
        how = _column_order(col)
        if how != "counter":
            report.notes.append(f"{label} column {how}: row order used (100 Hz)")
    t_imu, cols = clean_stream(rec, "imu", t_raw, imu, report)
    gyro = cols[:, 4:7]
    grav_g, user_g = cols[:, 7:10], cols[:, 10:13]
    acc = -(grav_g + user_g) * GRAVITY_M_S2
    q_dev = attitude_to_quat(cols[:, 1], cols[:, 2], cols[:, 3])

    t = uniform_clock(rec, {"imu": (float(t_imu[0]), float(t_imu[-1]))}, rate_hz)
    gyro_u = interp_linear(t, t_imu, gyro)

    # --- reference ---
    p_m = vi[:, 2:5]
    q_wb = vi[:, [8, 5, 6, 7]]
    finite = np.all(np.isfinite(vi[:, 2:9]), axis=1) & (np.linalg.norm(np.nan_to_num(q_wb), axis=1) > 0.5)
    q_wb = np.where(finite[:, None], quat_normalize(np.where(finite[:, None], q_wb, 1.0)), np.nan)
    if not np.any(finite):
        raise InputError(vi_path, "reference has no finite row (every position or quaternion is NaN or missing)")
    stale = np.zeros(n, dtype=bool)
    stale[1:] = np.all(vi[1:, 2:9] == vi[:-1, 2:9], axis=1)  # a row equal to the previous one: the values decide
    usable = finite & ~stale
    w_ref = relative_rates(t_raw, q_wb)  # (n-1, 3) body frame
    t_mid = 0.5 * (t_raw[:-1] + t_raw[1:])
    pair_ok = usable[:-1] & usable[1:]

    def gyro_at(tq: np.ndarray) -> np.ndarray:
        return interp_linear(tq, t_imu, gyro)

    try:
        # rotation and lag, each refined with the other: first on all usable pairs, then on valid ones
        fit = estimate_frame_rotation(gyro_at(t_mid), w_ref, pair_ok)
        lag_s, _ = estimate_lag(t_mid, w_ref, pair_ok, t_imu, (gyro - fit.bias_a_rad_s) @ fit.R_ba.T)
        fit = estimate_frame_rotation(gyro_at(t_mid + lag_s), w_ref, pair_ok)
        gyro_b = (gyro - fit.bias_a_rad_s) @ fit.R_ba.T
        valid, glitches = flag_glitches(t_raw, p_m, q_wb, t_imu - lag_s, gyro_b, usable, GlitchRules())
        valid_pair = valid[:-1] & valid[1:]
        lag_s, _ = estimate_lag(t_mid, w_ref, valid_pair, t_imu, gyro_b)
        fit = estimate_frame_rotation(gyro_at(t_mid + lag_s), w_ref, valid_pair)
    except ValueError as e:
        raise InputError(vi_path, f"reference unusable: {e}") from None
    glitches["stale"] = int(np.sum(stale))
    R_bp = fit.R_ba
    q_bp = rot_to_quat(R_bp)
    q_wp = quat_mul(np.where(valid[:, None], q_wb, 1.0), q_bp[None, :])
    lag_s = round(float(lag_s), 4) + 0.0  # 0.1 ms steps, far below the estimate's precision
    offset_s = lag_s if align_clock else 0.0
    t_gt = t_raw + offset_s
    inside = (t_gt >= t[0] - 1e-9) & (t_gt <= t[-1] + 1e-9)  # keep the reference within the IMU's span
    gt = Reference(
        t_s=t_gt[inside],
        p_m=np.where(valid[:, None], p_m, np.nan)[inside],
        q_wxyz=np.where(valid[:, None], quat_normalize(q_wp), np.nan)[inside],
        valid=valid[inside],
    )

    clip_raw, clip_rails = clipped_samples(acc)
    acc_clipped = mask_on_clock(t, t_imu, clip_raw)
    acc_u = interp_linear(t, t_imu, acc)
    q_dev_u = interp_quat(t, t_imu, q_dev)
    judged = judge_device(t, gyro_u, acc_u, q_dev_u)
    acc_lin_u = own_acc_lin(acc_u, judged)  # not CoreMotion's userAcceleration (module docstring)
    note = bad_spans_notice(judged, len(t), rate_hz)

    root, between = _layout(rec, None)
    name = name_for(rec, root)
    notices = [f"{name}: {note}"] if note else []
    notices += [f"{name}: {msg}; stale frames found from the values" for msg in report.notes if " header " in msg]
    rel = [str(rec.absolute().relative_to(root)), str(vi_path.absolute().relative_to(root))]
    person = next((b for b in between if _USER_RE.match(_norm(b))), "user1")
    summary = report.summary()
    attrs = {
        "source_format": "oxiod",
        # CoreMotion's attitude of the dataset's files: its reference frame is not stated (treated as arbitrary)
        "heading_reference": "arbitrary",
        "device": "iPhone (OxIOD)",
        "placement": _norm(between[0]),
        "person": _norm(person),
        "motion": "walking",
        "original_files": rel,
        "acc_lin_source": ACC_LIN_OWN,
        "acc_lin_phone_source": ACC_LIN_DEVICE,  # what the file offers, not used
        "rate_hz": float(rate_hz),
        "sync_report": summary if summary else "no duplicate stamps or gaps",
        "gt_time_offset_s": offset_s,
        "gt_lag_estimate_s": float(lag_s),
        "gt_R_body_phone_q_wxyz": [float(v) for v in q_bp],
        "gt_R_body_phone_angle_deg": fit.angle_deg,
        "gt_R_body_phone_residual_rad_s": fit.residual_rad_s,
        "gt_glitches": glitches,
        "acc_clipped_fraction": round(float(np.mean(acc_clipped)), 6),
        "acc_clip_rails": clip_rails,
        **judged.attrs(t),
        "import_notices": notices,
    }
    seq = Sequence(
        t_s=t,
        gyro_rad_s=gyro_u,
        acc_lin_m_s2=acc_lin_u,
        acc_m_s2=acc_u,
        q_device_wxyz=q_dev_u,
        gt=gt,
        attrs=attrs,
        name=name,
        acc_clipped=acc_clipped,
    )
    return validate(seq, rec)
