"""The HDF5 sequence format, version 1: read, validate, write (atomically). See ``docs/format.md``.

A file holds one recording: the IMU on a uniform clock (``/imu``) and, optionally, a motion-capture
reference brought onto the same clock (``/gt``). Every problem found while reading raises
:class:`~pdr_core.errors.InputError` naming the file and the problem.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

import pdr_core.strict_json as strict_json
from pdr_core.errors import InputError
from pdr_core.filter.lie import quat_slerp
from pdr_core.io.importers._sync import clipped_samples

FORMAT_NAME = "pdr-sequence"
FORMAT_VERSION = 1
# relative tolerance on the sample interval for a clock to count as uniform
UNIFORM_RTOL = 1e-3
# attributes every file carries (others are optional)
REQUIRED_ATTRS = ("format", "format_version", "rate_hz", "source_format", "acc_lin_source")
# longest run of non-finite IMU samples that the commands repair by interpolation (s)
REPAIR_MAX_S = 0.05
# an interval longer than this many nominal intervals is reported as a gap rather than jitter
GAP_FACTOR = 1.5
# plausibility of the units (generous: running recordings stay far inside; see docs/errors.md)
GYRO_P99_MAX_RAD_S = 35.0  # 99th percentile of |gyro|; a phone in a running pocket reaches about 13
GYRO_MEDIAN_MAX_RAD_S = 10.0  # median of |gyro|; walking and running stay below about 4
ACC_G_MEDIAN_RANGE = (0.5, 1.3)  # median of |acc| in this range: the specific force is in g, not m/s^2
ACC_MEDIAN_MAX_M_S2 = 50.0  # median of |acc| (with gravity, about 10 walking, 16 running) above this: not m/s^2
ACC_LIN_MEDIAN_MAX_M_S2 = 50.0  # median of |acc_lin| (below 2 walking, about 15 running) above this: not m/s^2


GT_KINDS = ("dense", "waypoints", "gps")  # values of the root attribute ``gt_kind``; a file without it is dense


@dataclass
class Reference:
    """The reference of a recording, on the recording's clock.

    ``kind`` (the file's root attribute ``gt_kind``):

    - ``"dense"``: motion capture at its own rate (60-100 Hz), position and world-from-phone orientation
      ``q_wxyz``; ``p_m`` and ``q_wxyz`` hold NaN where ``valid`` is false;
    - ``"waypoints"``: a few positions a minute (a surveyor's taps on a map, surveyed landmarks), no orientation
      (``q_wxyz`` None); x and y are finite where ``valid``, z is NaN where unknown;
    - ``"gps"``: position fixes (as waypoints), with their horizontal accuracy ``accuracy_m``.

    ``floor`` (M,) is the floor number where known (NaN elsewhere), ``accuracy_m`` (M,) the horizontal 1-sigma
    accuracy (m, NaN where unknown); both optional for every kind.
    """

    t_s: np.ndarray  # (M,)
    p_m: np.ndarray  # (M, 3), world frame, z up
    q_wxyz: np.ndarray | None  # (M, 4), world-from-phone; None unless dense
    valid: np.ndarray  # (M,) bool
    kind: str = "dense"
    floor: np.ndarray | None = None  # (M,) floor number, NaN where unknown
    accuracy_m: np.ndarray | None = None  # (M,) horizontal 1-sigma accuracy, m, NaN where unknown

    @property
    def is_dense(self) -> bool:
        """True for a motion-capture reference (position and orientation at its own rate)."""
        return self.kind == "dense"

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid)) if len(self.valid) else 0.0


@dataclass(frozen=True)
class Repair:
    """Non-finite IMU samples replaced by interpolation while reading (see :func:`read_sequence`).

    ``dataset`` is the HDF5 path (``/imu/gyro``...), ``samples`` the number of rows repaired, ``runs`` the
    number of consecutive stretches, ``first_row`` the first row repaired, ``longest_s`` the longest stretch (s).
    """

    dataset: str
    samples: int
    runs: int
    first_row: int
    longest_s: float

    def describe(self) -> str:
        """One line: which dataset, how many samples, where."""
        how = "slerp" if self.dataset == "/imu/q_device" else "linear interpolation"
        return (
            f"{self.dataset}: {self.samples} non-finite sample(s) in {self.runs} run(s) from row {self.first_row} "
            f"(longest {self.longest_s:.3g} s) repaired by {how}"
        )


@dataclass
class Sequence:
    """One recording in memory. Arrays are float64; frames: phone (I) for the IMU, world (W) for the reference.

    ``repairs`` lists the non-finite samples that :func:`read_sequence` interpolated (empty for a clean file).
    ``acc_clipped`` (N,) bool, optional: accelerometer samples at the sensor's range (``/imu/acc_clipped``).
    """

    t_s: np.ndarray  # (N,) seconds, recording's own sensor clock, uniform
    gyro_rad_s: np.ndarray  # (N, 3)
    acc_lin_m_s2: np.ndarray  # (N, 3) gravity-free
    acc_m_s2: np.ndarray | None = None  # (N, 3) with gravity (specific force)
    q_device_wxyz: np.ndarray | None = None  # (N, 4) the phone's own world-from-phone orientation
    gt: Reference | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    repairs: list[Repair] = field(default_factory=list)
    acc_clipped: np.ndarray | None = None  # (N,) bool, accelerometer samples at the sensor's range

    @property
    def rate_hz(self) -> float:
        return float(self.attrs.get("rate_hz", 1.0 / np.median(np.diff(self.t_s))))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0

    def __len__(self) -> int:
        return len(self.t_s)


# --- validation ------------------------------------------------------------------------------------


def _check_array(path, name: str, a: Any, shape_tail: tuple[int, ...], n: int | None, *, finite: bool = True) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise InputError(path, f"{name} must be numeric, found dtype {a.dtype}")
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
        raise InputError(path, f"{name} must have shape {want}, found {a.shape}")
    if n is not None and a.shape[0] != n:
        raise InputError(path, f"{name} has {a.shape[0]} rows, expected {n} (as many as its time column)")
    a = a.astype(np.float64, copy=False)
    if finite and not np.all(np.isfinite(a)):
        bad = int(np.argmax(~np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)))
        raise InputError(path, f"{name} has non-finite values (first at row {bad})")
    return a


def check_uniform_clock(path, name: str, t: np.ndarray, rate_hz: float | None = None) -> float:
    """Check that ``t`` (N,) s is strictly increasing and uniform; return its rate (Hz).

    Each interval must be within :data:`UNIFORM_RTOL` of ``1 / rate_hz`` (of the median interval when
    ``rate_hz`` is None). The message says where the clock breaks: a repeated stamp, time going backwards,
    a gap (an interval over :data:`GAP_FACTOR` nominal ones) or jitter.
    """
    if len(t) < 2:
        raise InputError(path, f"{name} has {len(t)} sample(s); at least 2 are needed")
    dt = np.diff(t)
    if not np.all(dt > 0):
        i = int(np.argmax(~(dt > 0)))
        how = "repeats the time" if dt[i] == 0 else "goes backwards to"
        raise InputError(path, f"{name} is not strictly increasing (at row {i + 1}): it {how} {t[i + 1]:.6f} s after {t[i]:.6f} s")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(path, f"attribute 'rate_hz' must be a positive number of Hz, found {rate_hz!r}")
    dt_med = float(np.median(dt))
    dt_nom = 1.0 / rate_hz if rate_hz else dt_med
    if abs(dt_med - dt_nom) > UNIFORM_RTOL * dt_nom:
        raise InputError(path, f"{name} is not uniform at the stated rate: its median interval is {dt_med:.6g} s ({1.0 / dt_med:.6g} Hz) but attribute 'rate_hz' is {rate_hz:g}")
    err = np.abs(dt - dt_nom) / dt_nom
    if np.max(err) > UNIFORM_RTOL:
        i = int(np.argmax(err > UNIFORM_RTOL))
        kind = f"a gap of {dt[i]:.6g} s" if dt[i] > GAP_FACTOR * dt_nom else f"interval {dt[i]:.6g} s"
        raise InputError(path, f"{name} is not uniform: {kind} at row {i + 1} (t = {t[i]:.6f} s), expected {dt_nom:.6g} s (re-import the recording onto a uniform clock)")
    return 1.0 / dt_nom


def _median_norm(a: np.ndarray) -> float:
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.median(np.linalg.norm(a, axis=1))) if len(a) else 0.0


def check_units(seq: Sequence, path: "str | os.PathLike[str] | None" = None) -> None:
    """Refuse IMU values that suggest wrong units (gyro in deg/s, acceleration in g or mg).

    Thresholds (module constants) are generous: every development recording, running ones included,
    is far inside them. Raises :class:`InputError` with a hint.
    """
    if len(seq.t_s) == 0:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        g = np.linalg.norm(seq.gyro_rad_s, axis=1)
        p99, med = float(np.percentile(g, 99)), float(np.median(g))
    if not (p99 <= GYRO_P99_MAX_RAD_S and med <= GYRO_MEDIAN_MAX_RAD_S):
        raise InputError(
            path,
            f"/imu/gyro looks like deg/s, not rad/s (|gyro| median {med:.3g}, 99th percentile {p99:.3g}; "
            f"a walking or running phone stays below {GYRO_MEDIAN_MAX_RAD_S:g} and {GYRO_P99_MAX_RAD_S:g} rad/s)",
        )
    if seq.acc_m_s2 is not None:
        m = _median_norm(seq.acc_m_s2)
        lo, hi = ACC_G_MEDIAN_RANGE
        if lo <= m <= hi:
            raise InputError(path, f"/imu/acc looks like g, not m/s^2 (median |acc| {m:.3g}; with gravity it is about 9.8 m/s^2)")
        if not m <= ACC_MEDIAN_MAX_M_S2:
            raise InputError(path, f"/imu/acc is not in m/s^2 (median |acc| {m:.3g}; with gravity it is about 9.8 m/s^2: mg or cm/s^2?)")
    m = _median_norm(seq.acc_lin_m_s2)
    if not m <= ACC_LIN_MEDIAN_MAX_M_S2:
        raise InputError(path, f"/imu/acc_lin is not in m/s^2 (median |acc_lin| {m:.3g}; walking stays below 2 m/s^2 and running below 20: mg or cm/s^2?)")


def validate_reference(g: Reference, path: "str | os.PathLike[str] | None" = None) -> Reference:
    """Validate a reference of any kind (:data:`GT_KINDS`); return it with float64 arrays.

    Every kind: ``/gt/t`` finite and strictly increasing, ``/gt/valid`` boolean, ``/gt/p`` (M, 3); the optional
    ``/gt/floor`` (M,) finite or NaN, ``/gt/accuracy_m`` (M,) positive or NaN. Dense: at least 2 samples,
    ``/gt/q`` (M, 4), position and a unit orientation where valid. Waypoints and GPS: no ``/gt/q``, x and y
    finite where valid (z may be NaN), at least one valid sample. Raises :class:`InputError`.
    """
    kind = g.kind
    if not (isinstance(kind, str) and kind in GT_KINDS):
        raise InputError(path, f"attribute 'gt_kind' must be one of {', '.join(GT_KINDS)}, found {kind!r}")
    gt_t = _check_array(path, "/gt/t", g.t_s, (), None)
    m = len(gt_t)
    need = 2 if kind == "dense" else 1
    if m < need:
        raise InputError(path, f"/gt/t has {m} sample(s); a {kind} reference needs at least {need}")
    dgt = np.diff(gt_t)
    if not np.all(dgt > 0):
        i = int(np.argmax(~(dgt > 0)))
        raise InputError(path, f"/gt/t is not strictly increasing (at row {i + 1}): {gt_t[i + 1]:.6f} s after {gt_t[i]:.6f} s")
    valid = np.asarray(g.valid)
    if valid.dtype != bool or valid.shape != (m,):
        raise InputError(path, f"/gt/valid must be a boolean array of shape ({m},), found {valid.dtype} {valid.shape}")
    p = _check_array(path, "/gt/p", g.p_m, (3,), m, finite=False)
    floor = accuracy = None
    if g.floor is not None:
        floor = _check_array(path, "/gt/floor", g.floor, (), m, finite=False)
        if np.any(np.isinf(floor)):
            raise InputError(path, f"/gt/floor holds an infinite value (row {int(np.argmax(np.isinf(floor)))}); NaN marks an unknown floor")
    if g.accuracy_m is not None:
        accuracy = _check_array(path, "/gt/accuracy_m", g.accuracy_m, (), m, finite=False)
        bad = np.isinf(accuracy) | (accuracy <= 0)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(path, f"/gt/accuracy_m must be positive metres or NaN (unknown), found {accuracy[i]:g} at row {i}")
    if kind == "dense":
        if g.q_wxyz is None:
            raise InputError(path, "missing dataset /gt/q (a dense reference has orientations; a sparse one says so in attribute 'gt_kind')")
        q = _check_array(path, "/gt/q", g.q_wxyz, (4,), m, finite=False)
        ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
        if np.any(valid & ~ok):
            i = int(np.argmax(valid & ~ok))
            raise InputError(path, f"/gt has non-finite values where /gt/valid is true (first at row {i})")
        if np.any(valid) and np.any(np.abs(np.linalg.norm(q[valid], axis=1) - 1.0) > 1e-3):
            raise InputError(path, "/gt/q holds quaternions that are not unit length")
    else:
        if g.q_wxyz is not None:
            raise InputError(path, f"/gt/q is present but the reference is of kind {kind!r} (orientations belong to a dense reference)")
        q = None
        ok = np.all(np.isfinite(p[:, :2]), axis=1)
        if np.any(valid & ~ok):
            i = int(np.argmax(valid & ~ok))
            raise InputError(path, f"/gt/p has a non-finite x or y where /gt/valid is true (first at row {i})")
        if np.any(np.isinf(p[:, 2])):
            raise InputError(path, f"/gt/p has an infinite z (row {int(np.argmax(np.isinf(p[:, 2])))}); NaN marks an unknown height")
        if not np.any(valid):
            raise InputError(path, f"the {kind} reference has no valid sample (/gt/valid is false everywhere)")
    return Reference(gt_t, p, q, valid, kind, floor, accuracy)


def validate(seq: Sequence, path: "str | os.PathLike[str] | None" = None, *, units: bool = True) -> Sequence:
    """Validate shapes, dtypes, finiteness, the clock and (``units``) the plausibility of the units of ``seq``;
    return it with float64 arrays. Raises :class:`InputError` naming ``path`` and the problem."""
    path = path if path is not None else (seq.name or None)
    t = _check_array(path, "/imu/t", seq.t_s, (), None)
    n = len(t)
    rate = seq.attrs.get("rate_hz")
    if rate is not None:
        try:
            rate = float(rate)
        except (TypeError, ValueError):
            raise InputError(path, f"attribute 'rate_hz' is not a number ({rate!r})") from None
    rate = check_uniform_clock(path, "/imu/t", t, rate)
    seq.t_s = t
    seq.gyro_rad_s = _check_array(path, "/imu/gyro", seq.gyro_rad_s, (3,), n)
    seq.acc_lin_m_s2 = _check_array(path, "/imu/acc_lin", seq.acc_lin_m_s2, (3,), n)
    if seq.acc_m_s2 is not None:
        seq.acc_m_s2 = _check_array(path, "/imu/acc", seq.acc_m_s2, (3,), n)
    if seq.q_device_wxyz is not None:
        q = _check_array(path, "/imu/q_device", seq.q_device_wxyz, (4,), n)
        nrm = np.linalg.norm(q, axis=1)
        if np.any(np.abs(nrm - 1.0) > 1e-3):
            i = int(np.argmax(np.abs(nrm - 1.0) > 1e-3))
            raise InputError(path, f"/imu/q_device holds quaternions that are not unit length (first at row {i}, norm {nrm[i]:.6g})")
        seq.q_device_wxyz = q
    if seq.acc_clipped is not None:
        c = np.asarray(seq.acc_clipped)
        if c.dtype != bool or c.shape != (n,):
            raise InputError(path, f"/imu/acc_clipped must be a boolean array of shape ({n},), found {c.dtype} {c.shape}")
        seq.acc_clipped = c
    seq.attrs.setdefault("rate_hz", rate)
    if units:
        check_units(seq, path)
    if seq.gt is not None:
        seq.gt = validate_reference(seq.gt, path)
    return seq


# --- repairing ---------------------------------------------------------------------------------------


def check_preconditions(seq: Sequence, rate_hz: float | None, mode=None, acc_mode: str = "linear", *, acc_input: str = "linear", path=None) -> None:
    """What running (or training) on ``seq`` needs of it, checked in one place: its rate equal to the filter's
    ``rate_hz`` (None: not checked), what the measurement ``mode`` needs (a class or an object of
    :mod:`pdr_core.model.modes`, its ``check_recording``: ``/imu/acc`` for the velocity mode; None: nothing), and
    ``/imu/acc`` (the accelerometer with gravity) for the raw ``acc_mode`` or a raw ``acc_input`` (training).
    Raises :class:`InputError` about ``path`` (default the recording's name)."""
    who = path if path is not None else (seq.name or None)
    if rate_hz is not None and abs(seq.rate_hz - rate_hz) > 1e-6 * rate_hz:
        raise InputError(who, f"recording is at {seq.rate_hz:g} Hz but the filter is configured for {rate_hz:g} Hz (re-import with --rate {rate_hz:g} or set rate_hz)")
    if mode is not None:
        mode.check_recording(seq, who)
    if seq.acc_m_s2 is not None:
        return
    if acc_mode == "raw" or acc_input == "raw":
        raise InputError(who, "raw acceleration mode needs /imu/acc (accelerometer with gravity), which the recording lacks")


def _runs(bad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start rows and lengths of the runs of True in ``bad`` (N,)."""
    d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return starts, ends - starts


def repair_nonfinite(path, name: str, t_s: np.ndarray, a: np.ndarray, max_s: float) -> tuple[np.ndarray, Repair | None]:
    """Replace short runs of non-finite rows of ``a`` (N, k) sampled at ``t_s`` (N,) s by interpolation.

    Vectors are interpolated linearly per column from the finite samples around each run (held at the ends
    of the recording); quaternions (``/imu/q_device``, k = 4) by slerp of whole rows. A run longer than
    ``max_s`` seconds (``run length / rate``) raises :class:`InputError` naming the dataset and its first row.
    Returns the repaired copy and a :class:`Repair` (None when nothing was repaired).
    """
    a = np.asarray(a, dtype=np.float64)
    finite = np.isfinite(a)
    bad = ~np.all(finite, axis=1)
    if not np.any(bad):
        return a, None
    starts, lengths = _runs(bad)
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else float("inf")
    too_long = lengths * dt > max_s * (1.0 + 1e-9)
    if np.all(bad) or np.any(too_long):
        k = int(np.argmax(too_long)) if np.any(too_long) else 0
        raise InputError(
            path,
            f"{name} has non-finite values from row {int(starts[k])} ({int(lengths[k])} sample(s), {lengths[k] * dt:.3g} s; "
            f"only runs up to {max_s:g} s are repaired)",
        )
    out = a.copy()
    if name == "/imu/q_device":

        good = ~bad & (np.linalg.norm(np.where(finite, a, 0.0), axis=1) > 0.5)
        out[bad] = quat_slerp(t_s[bad], t_s[good], a[good])
    else:
        for j in range(a.shape[1]):
            bj = ~finite[:, j]
            if np.any(bj):
                out[bj, j] = np.interp(t_s[bj], t_s[~bj], a[~bj, j])
    rep = Repair(name, int(bad.sum()), len(starts), int(starts[0]), float(lengths.max() * dt))
    return out, rep


# --- reading -----------------------------------------------------------------------------------------


def _attr_value(v: Any) -> Any:
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


def read_sequence(path: "str | os.PathLike[str]", *, repair_max_s: float = 0.0, units: bool = True) -> Sequence:
    """Read and validate a sequence file. Raises :class:`InputError` naming the file and the problem.

    Parameters
    ----------
    path : path-like
        The ``.h5`` sequence file (opened read-only, never modified).
    repair_max_s : float
        Runs of non-finite IMU samples (``/imu/gyro``, ``/imu/acc_lin``, ``/imu/acc``, ``/imu/q_device``) up to
        this many seconds are interpolated (:func:`repair_nonfinite`) and listed in ``seq.repairs``; longer ones
        are an error. 0 (the default) refuses any non-finite sample; the commands use :data:`REPAIR_MAX_S`.
    units : bool
        Refuse values that suggest wrong units (:func:`check_units`).
    """
    import h5py

    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, not a sequence file")
    try:
        fh = h5py.File(path, "r")
    except OSError:
        raise InputError(path, "not an HDF5 file (or truncated)") from None
    except Exception as e:  # noqa: BLE001 - h5py raises several types for damaged files
        raise InputError(path, f"cannot be opened as an HDF5 file ({type(e).__name__})") from None
    try:
        with fh:
            attrs = {k: _attr_value(v) for k, v in fh.attrs.items()}
            fmt = attrs.get("format")
            if not (isinstance(fmt, str) and fmt == FORMAT_NAME):
                raise InputError(path, f"not a {FORMAT_NAME} file (attribute 'format' is {fmt!r})")
            version = attrs.get("format_version")
            if isinstance(version, bool) or not (isinstance(version, (int, float)) and version == FORMAT_VERSION):
                raise InputError(path, f"unsupported format_version {version!r} (this version reads {FORMAT_VERSION})")
            for k in REQUIRED_ATTRS:
                if k not in attrs:
                    raise InputError(path, f"missing attribute '{k}'")

            def get(name: str, required: bool = True):
                if name not in fh:
                    if required:
                        raise InputError(path, f"missing dataset {name}")
                    return None
                obj = fh[name]
                if not isinstance(obj, h5py.Dataset):
                    raise InputError(path, f"{name} is not a dataset")
                try:
                    return obj[()]
                except (OSError, RuntimeError, ValueError):
                    raise InputError(path, f"{name} cannot be read (file truncated or corrupt)") from None

            seq = Sequence(
                t_s=get("/imu/t"),
                gyro_rad_s=get("/imu/gyro"),
                acc_lin_m_s2=get("/imu/acc_lin"),
                acc_m_s2=get("/imu/acc", False),
                q_device_wxyz=get("/imu/q_device", False),
                acc_clipped=get("/imu/acc_clipped", False),
                attrs=attrs,
                name=str(attrs.get("name") or path.stem),
            )
            if "/gt" in fh:
                kind = attrs.get("gt_kind", "dense")
                seq.gt = Reference(
                    get("/gt/t"),
                    get("/gt/p"),
                    get("/gt/q", kind == "dense"),
                    np.asarray(get("/gt/valid")),
                    kind,
                    get("/gt/floor", False),
                    get("/gt/accuracy_m", False),
                )
    except InputError:
        raise
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001 - anything h5py raises on a damaged file is bad input
        raise InputError(path, f"cannot be read as a sequence file ({type(e).__name__}: {e})") from None
    rate_attr = seq.attrs["rate_hz"]
    try:
        rate = float(rate_attr)
    except (TypeError, ValueError):
        raise InputError(path, f"attribute 'rate_hz' is not a number ({rate_attr!r})") from None
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(path, f"attribute 'rate_hz' must be a positive number of Hz, found {rate!r}")
    seq.attrs["rate_hz"] = rate
    if repair_max_s > 0:
        _repair_imu(seq, path, repair_max_s)
    return validate(seq, path, units=units)


def _repair_imu(seq: Sequence, path: Path, max_s: float) -> None:
    """Interpolate short runs of non-finite IMU samples in place (the clock must be usable first)."""
    t = _check_array(path, "/imu/t", seq.t_s, (), None)
    check_uniform_clock(path, "/imu/t", t, seq.attrs["rate_hz"])
    for attr, name, tail in (
        ("gyro_rad_s", "/imu/gyro", 3),
        ("acc_lin_m_s2", "/imu/acc_lin", 3),
        ("acc_m_s2", "/imu/acc", 3),
        ("q_device_wxyz", "/imu/q_device", 4),
    ):
        a = getattr(seq, attr)
        if a is None:
            continue
        a = _check_array(path, name, a, (tail,), len(t), finite=False)
        a, rep = repair_nonfinite(path, name, t, a, max_s)
        setattr(seq, attr, a)
        if rep is not None:
            seq.repairs.append(rep)


# --- writing -----------------------------------------------------------------------------------------


# --- reading in pieces -------------------------------------------------------------------------------

_IMU = (("t_s", "/imu/t"), ("gyro_rad_s", "/imu/gyro"), ("acc_lin_m_s2", "/imu/acc_lin"), ("acc_m_s2", "/imu/acc"), ("q_device_wxyz", "/imu/q_device"), ("acc_clipped", "/imu/acc_clipped"))


def clipped_count(seq: Sequence, i0: int = 0) -> int:
    """Accelerometer samples at the sensor's range from row ``i0``: the importer's ``/imu/acc_clipped`` where the
    file has it, else the importers' own test on the samples (:func:`pdr_core.io.importers._sync.clipped_samples`, the test the importers write ``/imu/acc_clipped`` with)."""
    if seq.acc_clipped is not None:
        return int(np.count_nonzero(seq.acc_clipped[i0:]))
    if seq.acc_m_s2 is None or len(seq) - i0 < 2:
        return 0
    return int(np.count_nonzero(clipped_samples(seq.acc_m_s2[i0:])[0]))


def recording_size(path: "str | os.PathLike[str]") -> tuple[int, float] | None:
    """Samples (rows of ``/imu/t``) and ``rate_hz`` of a sequence file without reading its data; None when the file
    cannot be read that way (the regular reader then reports why)."""
    try:
        with h5py.File(path, "r") as fh:
            return int(fh["/imu/t"].shape[0]), float(fh.attrs["rate_hz"])
    except Exception:  # noqa: BLE001 - any problem is for read_sequence to report
        return None


class SequenceReader:
    """Slices of one sequence file, for a run in pieces: its attributes, the IMU by rows (:meth:`piece`), the
    reference (``with`` closes the file)."""

    def __init__(self, path: "str | os.PathLike[str]") -> None:
        self.path = Path(path)
        try:
            self.fh = h5py.File(self.path, "r")
        except OSError:
            raise InputError(self.path, "not an HDF5 file (or truncated)") from None
        try:
            self.attrs = {k: _attr_value(v) for k, v in self.fh.attrs.items()}
            self.n = int(self.fh["/imu/t"].shape[0])
        except Exception as e:  # noqa: BLE001
            self.fh.close()
            raise InputError(self.path, f"cannot be read as a sequence file ({type(e).__name__}: {e})") from None
        self.rate_hz = float(self.attrs.get("rate_hz", np.nan))
        self.name = str(self.attrs.get("name") or self.path.stem)

    def __enter__(self) -> "SequenceReader":
        return self

    def __exit__(self, *exc) -> None:
        self.fh.close()

    def reference(self, orientations: bool = True) -> Reference | None:
        """The whole reference (``/gt``), or None; ``orientations=False`` leaves its orientations unread (None: the
        metrics need positions only)."""
        return self._reference(None, orientations)

    def _reference(self, t_end_s: float | None, orientations: bool = True) -> Reference | None:
        """The reference up to ``t_end_s`` (all of it when None, and always all of a sparse one: a few samples a
        minute), or None when the file has none."""
        if "/gt" not in self.fh:
            return None
        g = self.fh["/gt"]
        kind = self.attrs.get("gt_kind", "dense")
        m = None if t_end_s is None or kind != "dense" else int(np.searchsorted(g["t"][()], t_end_s, side="right"))
        part = lambda name: g[name][:m] if name in g else None  # noqa: E731
        return Reference(part("t"), part("p"), part("q") if orientations else None, np.asarray(part("valid")), kind, part("floor"), part("accuracy_m"))

    def piece(self, a: int, b: int, repair_max_s: float = 0.0, units: bool = False, gt: bool = False) -> Sequence:
        """Rows ``a:b`` as a validated :class:`Sequence` (short non-finite runs repaired up to ``repair_max_s``);
        ``gt``: with the reference samples up to 2 s after the piece's end."""
        kw = {}
        try:
            for attr, name in _IMU:
                kw[attr] = self.fh[name][a:b] if name in self.fh else None
        except (OSError, RuntimeError, ValueError):
            raise InputError(self.path, f"{name} cannot be read (file truncated or corrupt)") from None
        if kw["t_s"] is None or kw["gyro_rad_s"] is None or kw["acc_lin_m_s2"] is None:
            raise InputError(self.path, "missing dataset /imu/t, /imu/gyro or /imu/acc_lin")
        seq = Sequence(**kw, attrs=dict(self.attrs), name=self.name)
        if gt:
            seq.gt = self._reference(float(seq.t_s[-1]) + 2.0)
        try:
            if repair_max_s > 0:
                _repair_imu(seq, self.path, repair_max_s)
            return validate(seq, self.path, units=units)
        except InputError as e:
            if a == 0:
                raise
            raise InputError(self.path, f"{e.problem} (in the rows from {a}; row numbers above count from there)") from None


def atomic_output(path: "str | os.PathLike[str]"):
    """Context manager yielding a temporary path beside ``path``; renamed onto ``path`` only on success."""
    import contextlib

    @contextlib.contextmanager
    def _cm():
        final = Path(path)
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".part", dir=final.parent)
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # the permissions of an ordinary new file, not mkstemp's 0600
        try:
            yield Path(tmp)
            os.replace(tmp, final)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise

    return _cm()


def check_creatable(path: "str | os.PathLike[str]") -> None:
    """:class:`InputError` when ``path`` (a file or folder to be written) cannot be created: its nearest existing
    ancestor is a file, or is not writable."""
    path = Path(path)
    anc = path if path.is_dir() else path.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(path, f"cannot be created: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK):
        raise InputError(path, f"cannot be created: {anc} is not writable")


def _attr_store(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (list, tuple, dict)):
        return strict_json.dumps(v)
    return v


# the sequence file's float arrays: HDF5's shuffle filter before gzip. Sensor floats (interpolated onto the
# run's clock) barely compress by gzip alone (4-7%); byte-shuffled they do (an hour at 200 Hz: 70.4 -> 61.6 MB), and
# read 1.8x and write 1.6x faster (benchmarks/README.md)
_PACKED = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def write_sequence(seq: Sequence, path: "str | os.PathLike[str]") -> Path:
    """Validate ``seq`` and write it to ``path`` atomically (a temporary file renamed when complete)."""
    import h5py

    validate(seq, path)
    attrs = dict(seq.attrs)
    attrs["format"] = FORMAT_NAME
    attrs["format_version"] = FORMAT_VERSION
    attrs.setdefault("source_format", "unknown")
    attrs.setdefault("acc_lin_source", "unknown")
    if seq.name:
        attrs["name"] = seq.name
    attrs.pop("gt_kind", None)
    if seq.gt is not None:
        attrs["gt_kind"] = seq.gt.kind
    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w") as fh:
            for k, v in attrs.items():
                fh.attrs[k] = _attr_store(v)
            imu = fh.create_group("imu")
            imu.create_dataset("t", data=seq.t_s)
            imu.create_dataset("gyro", data=seq.gyro_rad_s, **_PACKED)
            imu.create_dataset("acc_lin", data=seq.acc_lin_m_s2, **_PACKED)
            if seq.acc_m_s2 is not None:
                imu.create_dataset("acc", data=seq.acc_m_s2, **_PACKED)
            if seq.q_device_wxyz is not None:
                imu.create_dataset("q_device", data=seq.q_device_wxyz, **_PACKED)
            if seq.acc_clipped is not None:
                imu.create_dataset("acc_clipped", data=np.asarray(seq.acc_clipped, dtype=bool), **_PACKED)
            if seq.gt is not None:
                gt = fh.create_group("gt")
                gt.create_dataset("t", data=seq.gt.t_s)
                gt.create_dataset("p", data=seq.gt.p_m, **_PACKED)
                if seq.gt.q_wxyz is not None:
                    gt.create_dataset("q", data=seq.gt.q_wxyz, **_PACKED)
                gt.create_dataset("valid", data=np.asarray(seq.gt.valid, dtype=bool))
                for name, a in (("floor", seq.gt.floor), ("accuracy_m", seq.gt.accuracy_m)):
                    if a is not None:
                        gt.create_dataset(name, data=a)
    return Path(path)


def sequence_files(paths) -> list[Path]:
    """Files as given; folders -> the ``*.h5`` files inside, sorted. A missing path, or a folder without a
    ``.h5`` file, is an :class:`InputError`."""
    files: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise InputError(p, "no such file or folder")
        if p.is_dir():
            found = sorted(x for x in p.glob("*.h5") if x.is_file())
            if not found:
                raise InputError(p, "folder holds no .h5 sequence file")
            files.extend(found)
        else:
            files.append(p)
    return files
