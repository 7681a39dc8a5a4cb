"""Importer for the Inria attitude benchmark ("On Attitude Estimation with Smartphones", PerCom 2017).

(Just over 600 lines with a reason: three phones' log formats and the motion-capture files, each with the
repairs its published files need.)

Layout (``ROOT`` is the dataset root)::

    ROOT/android/<Person>_Nexus5_<NoDist|Dist>_<Placement>/   gyroscope-calibrated.txt, accelerometer.txt,
                                                              rotation-vector.txt, linear-acceleration.txt,
                                                              timeAlignment.txt, record.properties
    ROOT/ios/<Person>_<iPhone5|iPhone4S>_<NoDist|Dist>_<Placement>/   gyroscope.txt, accelerometer.txt,
                                                              attitude.txt, description.txt, timeAlignment.txt
    ROOT/qualisys/<same name>.mat                             Qualisys QTM export, 60 Hz

Folder names are read case-insensitively (upstream has ``..._NoDist_Backpocket``); the attributes get the
canonical spellings, the sequence keeps the folder's own; a name that does not parse gives
``placement = "unknown"`` and a notice. The ``.mat`` is found in either spelling.

Conventions applied here (see ``shared/data/README.md``, section "inria-attitude"):

- The IMU clock stays the phone's own (the files' time column; iOS: boot-relative, as written).
- Mocap frame ``k`` is at ``k / FrameRate`` on the mocap clock and ``t_mocap = t_phone + timeDiff``
  (iOS: ``t_phone - BootTime + timeDiff``), so the reference is placed on the phone clock by adding
  ``gt_time_offset_s = -timeDiff`` (iOS: ``BootTime - timeDiff``) to mocap time.
- Android ``rotation-vector.txt`` is ``t qx qy qz qw accuracy`` (scalar last), world(ENU)-from-phone.
- iOS ``accelerometer.txt`` is in g with the opposite sign: specific force = ``-9.81 * value``.
  iOS ``attitude.txt`` is ``t qw qx qy qz`` in a frame with x north, z up; east-north-up is reached by a
  +90 degree yaw: ``R_enu_phone = Rz(+90 deg) R_nwu_phone``.
- The mocap rigid body is the phone frame (within about 1.5 degrees): the reference orientation is
  world(mocap)-from-phone. Mocap world is z up, with a yaw of its own relative to east-north-up.
- ``/imu/acc_lin`` is ``acc - 9.81 up_own`` from the importer's own tilt (``pdr_core.io.attitude``), not the phone's
  linear acceleration nor ``acc - R_device^T g``: the phone's tilt is 2-6 deg off the mocap on many recordings
  (the iPhones in pockets) where the importer's is 1-2.5 deg off.
"""

from __future__ import annotations

import bisect
import re
import warnings
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.attitude import bad_spans_notice, judge_device, own_acc_lin
from pdr_core.io.importers._sync import (
    DEFAULT_RATE_HZ,
    GRAVITY_M_S2,
    MAX_GAP_S,
    SyncReport,
    clean_stream,
    clipped_samples,
    gap_free_span,
    interp_linear,
    interp_quat,
    mask_on_clock,
    read_table,
    uniform_clock,
)
from pdr_core.filter.lie import quat_mul, quat_normalize, quat_to_rot, rot_to_quat, rotvec_to_quat, so3_log
from pdr_core.io.sequence import Reference, Sequence, validate

ANDROID_FILES = (
    "gyroscope-calibrated.txt",
    "accelerometer.txt",
    "rotation-vector.txt",
    "linear-acceleration.txt",
    "timeAlignment.txt",
    "record.properties",
)
IOS_FILES = ("gyroscope.txt", "accelerometer.txt", "attitude.txt", "description.txt", "timeAlignment.txt")
PLACEMENTS = ("AR", "Texting", "Phoning", "FrontPocket", "BackPocket", "Swinging", "RunningHand", "RunningPocket")
# folder names read case-insensitively (upstream has e.g. ``..._NoDist_Backpocket``); attributes are canonical
NAME_RE = re.compile(r"^(?P<person>[A-Za-z]+)_(?P<device>[A-Za-z0-9]+)_(?P<dist>NoDist|Dist)_(?P<placement>[A-Za-z]+)$", re.IGNORECASE)
DEVICES = {"nexus5": "Nexus 5", "iphone5": "iPhone 5", "iphone4s": "iPhone 4S"}
UNKNOWN = "unknown"

# the phone's linear acceleration counts as offered (attrs acc_lin_phone_source) only at full rate: median interval below this (s) ...
LIN_ACC_MAX_DT_S = 0.015
# ... and covering the uniform clock to within this (s) at both ends
LIN_ACC_COVER_TOL_S = 0.05
# a stream hole longer than this (s) is not interpolated over: the longest span without one is kept
# the reference is kept this far (s) beyond the IMU span at both ends
GT_MARGIN_S = 0.5
# glitch rules for the reference (see :func:`reference_glitches`)
GT_MAX_SPEED_M_S = 10.0
GT_ROT_TOL_RAD = np.radians(10.0)
GT_LAG_TOL_S = 0.05
GT_BIAS_TOL_RAD_S = 0.1
GT_SCALE_TOL = 0.05
GT_BURST_WINDOW_S = 0.25
GT_BURST_BREAKS = 3

ACC_LIN_DEVICE = "device"
ACC_LIN_DERIVED = "derived: acc - R_device^T g"
ACC_LIN_OWN = "derived: acc - R_own^T g"  # the importer's own gyro + accelerometer tilt (pdr_core/io/attitude.py)


# --- finding recordings ------------------------------------------------------------------------------


def _platform(rec: Path) -> str | None:
    """``"android"``, ``"ios"`` or ``None`` for a folder that is not an Inria recording."""
    if (rec / "gyroscope-calibrated.txt").is_file() or (rec / "record.properties").is_file():
        return "android"
    if (rec / "attitude.txt").is_file() or (rec / "description.txt").is_file():
        return "ios"
    if rec.parent.name in ("android", "ios") and any(
        (rec / f).is_file() for f in ("gyroscope.txt", "accelerometer.txt", "timeAlignment.txt")
    ):
        return rec.parent.name
    return None


def _is_calibration(rec: Path) -> bool:
    return rec.name.startswith("calib_")


def find(src: Path) -> tuple[list[Path], list[str]]:
    """The Inria recording folders under ``src``, sorted, and notices for what was skipped.

    Parameters
    ----------
    src : Path
        A dataset root (holding ``android/`` and/or ``ios/``), one of those two folders, or one
        recording folder.

    Returns
    -------
    recs : list of Path
        Recording folders (static calibration logs ``calib_*`` excluded).
    notices : list of str
        One line per skipped folder.

    Raises
    ------
    InputError
        ``src`` does not exist or holds no Inria recording.
    """
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    if not src.is_dir():
        raise InputError(src, "is a file; expected an Inria dataset root or recording folder")
    if _platform(src) is not None:
        candidates = [src]
    elif src.name in ("android", "ios"):
        candidates = sorted(p for p in src.iterdir() if p.is_dir())
    else:
        candidates = sorted(p for sub in ("android", "ios") if (src / sub).is_dir() for p in (src / sub).iterdir() if p.is_dir())
    recs: list[Path] = []
    notices: list[str] = []
    for c in candidates:
        if _is_calibration(c):
            notices.append(f"{c.name}: static calibration log, no reference: skipped")
        elif _platform(c) is None:
            notices.append(f"{c.name}: not an Inria recording folder (no sensor files): skipped")
        else:
            recs.append(c)
    if not recs:
        why = "; ".join(notices) if notices else "no android/ or ios/ recording folders"
        raise InputError(src, f"holds no Inria recording ({why})")
    return sorted(recs), notices


def name_for(rec: Path, root: Path) -> str:
    """The recording's name: its folder name (e.g. ``Thibaud_Nexus5_NoDist_AR``)."""
    return Path(rec).name


def _parse_name(rec: Path) -> tuple[dict[str, object], list[str]]:
    """Person, placement, motion, magnetic disturbance and device (canonical spellings) from the folder name,
    read case-insensitively, and notices. A name that does not parse gives ``placement = "unknown"`` and a notice."""
    m = NAME_RE.match(rec.name)
    canon = {p.lower(): p for p in PLACEMENTS}
    placement = canon.get(m["placement"].lower()) if m else None
    if m is None or placement is None:
        why = (
            f"placement {m['placement']!r} is not one of {', '.join(PLACEMENTS)}"
            if m
            else "it does not read as <Person>_<Device>_<NoDist|Dist>_<Placement>"
        )
        info: dict[str, object] = {"person": m["person"] if m else UNKNOWN, "placement": UNKNOWN, "motion": UNKNOWN}
        if m:
            info["magnetic_disturbance"] = m["dist"].lower() == "dist"
            info["device"] = DEVICES.get(m["device"].lower(), m["device"])
        return info, [f"{rec.name}: folder name not understood ({why}): placement 'unknown'"]
    dist = "Dist" if m["dist"].lower() == "dist" else "NoDist"
    notices = []
    if (m["dist"], m["placement"]) != (dist, placement):
        notices.append(f"{rec.name}: folder name read case-insensitively ({dist}, {placement})")
    return {
        "person": m["person"],
        "placement": placement,
        "motion": "running" if placement.startswith("Running") else "walking",
        "magnetic_disturbance": m["dist"].lower() == "dist",
        "device": DEVICES.get(m["device"].lower(), m["device"]),
    }, notices


# --- reading files -----------------------------------------------------------------------------------


def _read_numeric(path: Path, ncols: int) -> np.ndarray:
    """A numeric table with at least ``ncols`` columns -> (rows, ncols) float64, finite.

    Fast path ``np.loadtxt``; anything it cannot read goes through ``read_table`` for a precise message.
    """
    data = None
    if path.is_file():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                data = np.loadtxt(path, dtype=float, ndmin=2, comments="#", encoding="utf-8-sig")
        except ValueError:
            data = None
    if data is None or data.shape[0] < 2 or data.shape[1] < ncols:
        data = read_table(path, ncols)
    data = np.ascontiguousarray(data[:, :ncols])
    bad = ~np.all(np.isfinite(data), axis=1)
    if np.any(bad):
        raise InputError(path, f"non-finite value in data row {int(np.argmax(bad)) + 1}")
    return data


def _read_number(path: Path, what: str) -> float:
    if not path.is_file():
        raise InputError(path, "no such file")
    words = path.read_text(encoding="utf-8-sig", errors="replace").split()
    if len(words) != 1:
        raise InputError(path, f"expected one number ({what}), found {len(words)} values")
    try:
        v = float(words[0])
    except ValueError:
        raise InputError(path, f"expected one number ({what}), found {words[0]!r}") from None
    if not np.isfinite(v):
        raise InputError(path, f"{what} is not finite")
    return v


def _read_properties(path: Path) -> dict[str, str]:
    """``key = value`` lines of an INI-like file (sections ignored); keys as written."""
    if not path.is_file():
        raise InputError(path, "no such file")
    props: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8-sig", errors="replace").splitlines():
        if "=" in line and not line.lstrip().startswith(("#", ";", "[")):
            k, v = line.split("=", 1)
            props[k.strip()] = v.strip()
    return props


def _load_struct(mat_path: Path, rec_name: str):
    """The one struct variable of a QTM MAT export (as a numpy record)."""
    import scipy.io

    if not mat_path.is_file():
        raise InputError(mat_path, "no such file (the Qualisys reference of this recording)")
    try:
        m = scipy.io.loadmat(mat_path)
    except Exception as e:  # scipy raises several types for a corrupt or foreign file
        raise InputError(mat_path, f"cannot be read as a MAT file ({type(e).__name__}: {e})") from None
    structs = {k: v for k, v in m.items() if not k.startswith("__") and isinstance(v, np.ndarray) and v.dtype.names}
    if not structs:
        raise InputError(mat_path, "holds no struct variable (expected one Qualisys QTM export)")
    if len(structs) > 1:
        named = [k for k in structs if k.lower() == rec_name.lower()]
        if len(named) != 1:
            raise InputError(mat_path, f"holds several struct variables ({', '.join(sorted(structs))}); expected one")
        structs = {named[0]: structs[named[0]]}
    (v,) = structs.values()
    if v.size != 1:
        raise InputError(mat_path, f"struct variable has shape {v.shape}, expected one element")
    return v.flat[0]


def read_qualisys(mat_path: Path, rec_name: str = "") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a Qualisys QTM MAT export: the first rigid body, on the mocap clock.

    Returns
    -------
    t_mocap_s : (M,) frame ``k`` at ``k / FrameRate``
    p_m : (M, 3) positions, metres (file: millimetres), NaN where lost
    R_wb : (M, 3, 3) world-from-body rotations (file: 9 x M, column-major), NaN where lost
    """
    s = _load_struct(mat_path, rec_name)
    names = s.dtype.names
    if "RigidBodies" not in names:
        raise InputError(mat_path, "holds no rigid body (field 'RigidBodies' missing)")
    rb = s["RigidBodies"]
    if rb.size != 1 or not rb.dtype.names or not {"Positions", "Rotations"} <= set(rb.dtype.names):
        raise InputError(mat_path, "holds no rigid body (no Positions/Rotations)")
    rb = rb.flat[0]
    pos = np.asarray(rb["Positions"], dtype=float)
    rot = np.asarray(rb["Rotations"], dtype=float)
    if pos.ndim == 2:
        pos, rot = pos[None], rot[None]
    if pos.ndim != 3 or pos.shape[0] < 1 or pos.shape[1] != 3 or rot.shape != (pos.shape[0], 9, pos.shape[2]):
        raise InputError(mat_path, f"rigid body arrays have unexpected shapes (Positions {pos.shape}, Rotations {rot.shape})")
    n = pos.shape[2]
    if n < 2:
        raise InputError(mat_path, f"rigid body has {n} frame(s); at least 2 are needed")
    rate = 60.0
    if "FrameRate" in names:
        try:
            rate = float(np.asarray(s["FrameRate"], dtype=float).ravel()[0])
        except (TypeError, ValueError, IndexError):
            raise InputError(mat_path, "FrameRate is not a number") from None
        if not (np.isfinite(rate) and rate > 0):
            raise InputError(mat_path, f"FrameRate is {rate}, not a positive number")
    p_m = pos[0].T / 1000.0
    # column-major 3x3: element (r, c) at index 3 c + r
    R_wb = rot[0].T.reshape(n, 3, 3).transpose(0, 2, 1)
    return np.arange(n) / rate, p_m, R_wb


# --- the reference -----------------------------------------------------------------------------------


def _accept_segments(n_frames: int, idx: np.ndarray, link_ok: np.ndarray, pair_ok) -> np.ndarray:
    """Keep chains of consistent frames that agree with their trusted neighbours, longest first.

    ``idx`` are the candidate frames (increasing); ``link_ok[m]`` says whether frames ``idx[m]`` and
    ``idx[m + 1]`` are consistent; ``pair_ok(i, j)`` tests any two frames ``i < j``. Chains (runs joined
    by consistent links) are visited from the longest to the shortest; the first is trusted, each
    other is trusted when consistent with the nearest trusted frame before it and after it (where
    those exist). Returns a (n_frames,) mask.
    """
    keep = np.zeros(n_frames, dtype=bool)
    if len(idx) == 0:
        return keep
    segs = np.split(idx, np.nonzero(~link_ok)[0] + 1)
    order = sorted(range(len(segs)), key=lambda k: (-len(segs[k]), k))
    starts: list[int] = []  # trusted chains, by start frame
    ends: list[int] = []
    for k in order:
        s0, s1 = int(segs[k][0]), int(segs[k][-1])
        pos = bisect.bisect_left(starts, s0)
        ok = True
        if pos > 0:
            ok = pair_ok(ends[pos - 1], s0)
        if ok and pos < len(starts):
            ok = pair_ok(s1, starts[pos])
        if ok:
            starts.insert(pos, s0)
            ends.insert(pos, s1)
            keep[segs[k]] = True
    return keep


def _gyro_attitude_at(t_query_s: np.ndarray, t_s: np.ndarray, gyro_rad_s: np.ndarray) -> np.ndarray:
    """Gyro-integrated orientation (start-relative, phone frame) at ``t_query_s``, (M, 3, 3).

    Increments between consecutive query times are ``exp(int omega dt)`` (trapezoid integral of the
    gyro, clamped to its span), chained in time order.
    """
    dt = np.diff(t_s)
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (gyro_rad_s[1:] + gyro_rad_s[:-1]) * dt[:, None], axis=0)])
    ang = interp_linear(np.clip(t_query_s, t_s[0], t_s[-1]), t_s, cum)
    q_inc = rotvec_to_quat(np.diff(ang, axis=0))
    q = np.empty((len(t_query_s), 4))
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    q[0] = (w, x, y, z)
    for k, (bw, bx, by, bz) in enumerate(q_inc.tolist(), start=1):
        w, x, y, z = (
            w * bw - x * bx - y * by - z * bz,
            w * bx + x * bw + y * bz - z * by,
            w * by - x * bz + y * bw + z * bx,
            w * bz + x * by - y * bx + z * bw,
        )
        q[k] = (w, x, y, z)
    return quat_to_rot(q)


def reference_glitches(t_s: np.ndarray, p_m: np.ndarray, R_wb: np.ndarray, t_gyro_s: np.ndarray, gyro_rad_s: np.ndarray) -> np.ndarray:
    """Mark the reference frames to trust: finite and free of obvious tracking glitches.

    Rule, applied to positions and to orientations separately:

    1. Two finite frames ``i < j`` are *consistent* when the motion between them is physically
       possible: ``|p_j - p_i| <= 10 m/s * (t_j - t_i)``; and the mocap rotation ``R_i^T R_j`` agrees
       with the gyro's integrated rotation over ``[t_i, t_j]`` to within
       ``10 deg + 0.05 s * (|w_i| + |w_j|) + 0.1 rad/s * (t_j - t_i) + 5 % of the gyro's rotation angle``
       (``w`` the gyro rate at the two frames: the terms absorb clock lag, bias and scale errors).
    2. Consecutive finite frames that are consistent form chains. Chains are visited from the longest
       to the shortest: the first is trusted, and each other is trusted when its ends are consistent
       with the nearest trusted frames before and after it, otherwise it is dropped. This removes
       isolated jumps and also runs of frames stuck in a wrong (for example flipped) orientation,
       without letting a short wrong run decide about the long runs beyond it.
    3. Frames with 3 or more inconsistent links within 0.25 s are dropped as well: in bursts of
       tracking trouble even the runs that pass rule 2 are not to be trusted.

    Parameters
    ----------
    t_s : (M,) reference times on the phone clock, s
    p_m : (M, 3) positions, m (NaN where lost)
    R_wb : (M, 3, 3) world-from-body rotations (NaN where lost)
    t_gyro_s : (N,) gyro times on the phone clock, s
    gyro_rad_s : (N, 3) gyro, rad/s

    Returns
    -------
    valid : (M,) bool
    """
    m = len(t_s)
    finite = np.all(np.isfinite(p_m), axis=1) & np.all(np.isfinite(R_wb.reshape(m, 9)), axis=1)
    idx = np.nonzero(finite)[0]
    if len(idx) < 2:
        return finite
    Rg = _gyro_attitude_at(t_s, t_gyro_s, gyro_rad_s)
    w_abs = np.linalg.norm(gyro_rad_s, axis=1)
    w_ref = np.interp(t_s, t_gyro_s, w_abs)
    cum_abs = np.concatenate([[0.0], np.cumsum(0.5 * (w_abs[1:] + w_abs[:-1]) * np.diff(t_gyro_s))])
    turn = np.interp(t_s, t_gyro_s, cum_abs)  # accumulated gyro rotation angle, rad

    def pos_ok(i, j):
        return np.linalg.norm(p_m[j] - p_m[i], axis=-1) <= GT_MAX_SPEED_M_S * (t_s[j] - t_s[i])

    def rot_ok(i, j):
        rel_mocap = np.swapaxes(R_wb[i], -1, -2) @ R_wb[j]
        rel_gyro = np.swapaxes(Rg[i], -1, -2) @ Rg[j]
        err = np.linalg.norm(so3_log(np.swapaxes(rel_mocap, -1, -2) @ rel_gyro), axis=-1)
        tol = (
            GT_ROT_TOL_RAD
            + GT_LAG_TOL_S * (w_ref[i] + w_ref[j])
            + GT_BIAS_TOL_RAD_S * (t_s[j] - t_s[i])
            + GT_SCALE_TOL * (turn[j] - turn[i])
        )
        return err <= tol

    i0, i1 = idx[:-1], idx[1:]
    link_p, link_r = pos_ok(i0, i1), rot_ok(i0, i1)
    keep_p = _accept_segments(m, idx, link_p, lambda i, j: bool(pos_ok(i, j)))
    keep_r = _accept_segments(m, idx, link_r, lambda i, j: bool(rot_ok(i, j)))
    # 3. bursts: frames with many broken links nearby
    t_break = np.sort(t_s[i1[~(link_p & link_r)]])
    n_near = np.searchsorted(t_break, t_s + GT_BURST_WINDOW_S, side="right") - np.searchsorted(t_break, t_s - GT_BURST_WINDOW_S)
    return finite & keep_p & keep_r & (n_near < GT_BURST_BREAKS)


# --- loading one recording ---------------------------------------------------------------------------


def _require(rec: Path, files: tuple[str, ...]) -> None:
    for f in files:
        if not (rec / f).is_file():
            raise InputError(rec / f, "no such file (required in an Inria recording)")


def _mat_path(root: Path, name: str) -> Path:
    """``ROOT/qualisys/<name>.mat``, or the one file there whose name matches in another capitalisation."""
    exact = root / "qualisys" / (name + ".mat")
    if exact.is_file() or not (root / "qualisys").is_dir():
        return exact
    same = [p for p in (root / "qualisys").iterdir() if p.name.lower() == exact.name.lower() and p.is_file()]
    return same[0] if len(same) == 1 else exact


def _yaw_quat(angle_rad: float) -> np.ndarray:
    return np.array([np.cos(angle_rad / 2), 0.0, 0.0, np.sin(angle_rad / 2)])


def load(rec: Path, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """Load one Inria recording into a validated :class:`Sequence` (not written).

    The IMU is interpolated onto a uniform clock at ``rate_hz`` over the span where gyro,
    accelerometer and the phone's orientation all exist (linear for vectors, slerp for orientations);
    where a stream has a hole longer than :data:`MAX_GAP_S` (some Android logs stop for tens of
    seconds), only the longest span without one is kept (``attrs["imu_span_s"]``, and the seconds
    given up in ``attrs["dropped_for_gaps_s"]``).
    The reference stays at its own rate, on the phone clock, cropped to the IMU span plus
    :data:`GT_MARGIN_S`; frames lost or flagged by :func:`reference_glitches` are invalid (NaN).

    Parameters
    ----------
    rec : Path
        ``ROOT/android/<Name>`` or ``ROOT/ios/<Name>``; the reference is ``ROOT/qualisys/<Name>.mat``.
    rate_hz : float
        Rate of the output clock, Hz.

    Raises
    ------
    InputError
        Missing or malformed files (the message names the file and the problem).
    """
    rec = Path(rec)
    if not rec.is_dir():
        raise InputError(rec, "no such recording folder")
    platform = _platform(rec)
    if platform is None:
        raise InputError(rec, "not an Inria recording folder (no sensor files)")
    if _is_calibration(rec):
        raise InputError(rec, "static calibration log, no reference")
    info, notices = _parse_name(rec)
    root = rec.parent.parent
    mat_path = _mat_path(root, rec.name)
    report = SyncReport()
    files: list[Path]

    if platform == "android":
        _require(rec, ANDROID_FILES)
        files = [rec / f for f in ANDROID_FILES]
        p_gyr, p_acc, p_rv, p_lin, p_ta, p_prop = files
        gyr = _read_numeric(p_gyr, 4)
        acc = _read_numeric(p_acc, 4)
        rv = _read_numeric(p_rv, 5)
        lin = _read_numeric(p_lin, 4)
        time_diff = _read_number(p_ta, "timeDiff, s")
        props = _read_properties(p_prop)
        device = props.get("Model") or info.get("device") or "unknown Android device"
        t_g, w = clean_stream(p_gyr, "gyroscope", gyr[:, 0], gyr[:, 1:4], report)
        t_a, f = clean_stream(p_acc, "accelerometer", acc[:, 0], acc[:, 1:4], report)
        t_o, q = clean_stream(p_rv, "rotation-vector", rv[:, 0], rv[:, [4, 1, 2, 3]], report)  # scalar last
        t_l, la = clean_stream(p_lin, "linear-acceleration", lin[:, 0], lin[:, 1:4], report)
        gt_offset = -time_diff
    else:
        _require(rec, IOS_FILES)
        files = [rec / f for f in IOS_FILES]
        p_gyr, p_acc, p_att, p_desc, p_ta = files
        gyr = _read_numeric(p_gyr, 4)
        acc = _read_numeric(p_acc, 4)
        att = _read_numeric(p_att, 5)
        time_diff = _read_number(p_ta, "timeDiff, s")
        props = _read_properties(p_desc)
        try:
            boot_s = float(props["BootTime"])
        except (KeyError, ValueError):
            raise InputError(p_desc, "no numeric BootTime entry") from None
        device = info.get("device") or "iPhone"
        t_g, w = clean_stream(p_gyr, "gyroscope", gyr[:, 0], gyr[:, 1:4], report)
        t_a, f = clean_stream(p_acc, "accelerometer", acc[:, 0], -GRAVITY_M_S2 * acc[:, 1:4], report)
        t_o, q_nwu = clean_stream(p_att, "attitude", att[:, 0], att[:, 1:5], report)
        q = quat_mul(_yaw_quat(np.pi / 2), quat_normalize(q_nwu))  # x-north z-up -> east-north-up
        t_l = la = None
        gt_offset = boot_s - time_diff
    info.pop("device", None)
    q = quat_normalize(q)

    span = gap_free_span({"gyroscope": t_g, "accelerometer": t_a, "orientation": t_o}, MAX_GAP_S)
    t = uniform_clock(
        rec,
        {"gyroscope": (t_g[0], t_g[-1]), "accelerometer": (t_a[0], t_a[-1]), "orientation": (t_o[0], t_o[-1]), "gap-free span": span},
        rate_hz,
    )
    dropped_s = (min(t_g[-1], t_a[-1], t_o[-1]) - max(t_g[0], t_a[0], t_o[0])) - (span[1] - span[0])
    gyro = interp_linear(t, t_g, w)
    acc_m_s2 = interp_linear(t, t_a, f)
    q_dev = interp_quat(t, t_o, q)
    clip_raw, clip_rails = clipped_samples(f)
    acc_clipped = mask_on_clock(t, t_a, clip_raw)
    full_rate = (
        t_l is not None
        and float(np.median(np.diff(t_l))) < LIN_ACC_MAX_DT_S
        and t_l[0] <= t[0] + LIN_ACC_COVER_TOL_S
        and t_l[-1] >= t[-1] - LIN_ACC_COVER_TOL_S
        and not np.any(np.diff(t_l[(t_l >= t[0] - MAX_GAP_S) & (t_l <= t[-1] + MAX_GAP_S)]) > MAX_GAP_S)
    )
    # what the phone offers (its gravity-free output at full rate, else acc - R_device^T g): recorded, not used
    acc_lin_source = ACC_LIN_DEVICE if full_rate else ACC_LIN_DERIVED
    if not full_rate and platform == "android":
        report.gaps.pop("linear-acceleration", None)  # not used
    judged = judge_device(t, gyro, acc_m_s2, q_dev)
    acc_lin = own_acc_lin(acc_m_s2, judged)  # the phone's (above) is not written: _attitude.py, module docstring
    note = bad_spans_notice(judged, len(t), rate_hz)
    if note:
        notices.append(f"{rec.name}: {note}")

    # reference
    t_mocap, p_m, R_wb = read_qualisys(mat_path, rec.name)
    t_ref = t_mocap + gt_offset
    crop = (t_ref >= t[0] - GT_MARGIN_S) & (t_ref <= t[-1] + GT_MARGIN_S)
    if np.count_nonzero(crop) < 2:
        raise InputError(
            mat_path, f"reference ({t_ref[0]:.2f}-{t_ref[-1]:.2f} s on the phone clock) does not overlap the IMU ({t[0]:.2f}-{t[-1]:.2f} s)"
        )
    t_ref, p_m, R_wb = t_ref[crop], p_m[crop], R_wb[crop]
    finite = np.all(np.isfinite(p_m), axis=1) & np.all(np.isfinite(R_wb.reshape(len(t_ref), 9)), axis=1)
    if not np.any(finite):
        raise InputError(mat_path, "reference has no finite frame over the recording (every position or rotation is NaN)")
    valid = reference_glitches(t_ref, p_m, R_wb, t, gyro)
    q_ref = np.full((len(t_ref), 4), np.nan)
    q_ref[valid] = rot_to_quat(R_wb[valid])
    p_ref = np.where(valid[:, None], p_m, np.nan)
    files.append(mat_path)

    attrs = {
        "source_format": "inria",
        "device": device,
        **info,
        "original_files": [p.relative_to(root).as_posix() for p in files],
        "gt_time_offset_s": float(gt_offset),
        "acc_lin_source": ACC_LIN_OWN,
        "acc_lin_phone_source": acc_lin_source,  # what the phone offers, not used
        "rate_hz": float(rate_hz),
        "sync_report": report.summary(),
        "imu_span_s": [float(t[0]), float(t[-1])],
        "dropped_for_gaps_s": float(dropped_s),
        "acc_clipped_fraction": round(float(np.mean(acc_clipped)), 6),
        "acc_clip_rails": clip_rails,
        # Android's rotation vector: magnetic north; CoreMotion's x-north-z-vertical frame (the dataset's README)
        "heading_reference": "magnetic north",
        **judged.attrs(t),
        "import_notices": notices,
    }
    seq = Sequence(
        t_s=t,
        gyro_rad_s=gyro,
        acc_lin_m_s2=acc_lin,
        acc_m_s2=acc_m_s2,
        q_device_wxyz=q_dev,
        gt=Reference(t_ref, p_ref, q_ref, valid),
        attrs=attrs,
        name=name_for(rec, root),
        acc_clipped=acc_clipped,
    )
    return validate(seq, rec)
