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

import numpy as np

from pdr_core.errors import InputError

FORMAT_NAME = "pdr-sequence"
FORMAT_VERSION = 1
# relative tolerance on the sample interval for a clock to count as uniform
UNIFORM_RTOL = 1e-3
# attributes every file carries (others are optional)
REQUIRED_ATTRS = ("format", "format_version", "rate_hz", "source_format", "acc_lin_source")


@dataclass
class Reference:
    """Motion-capture reference on the recording's clock.

    ``p_m`` and ``q_wxyz`` (world-from-phone) hold NaN where ``valid`` is false.
    """

    t_s: np.ndarray  # (M,)
    p_m: np.ndarray  # (M, 3), world frame, z up
    q_wxyz: np.ndarray  # (M, 4), world-from-phone
    valid: np.ndarray  # (M,) bool

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid)) if len(self.valid) else 0.0


@dataclass
class Sequence:
    """One recording in memory. Arrays are float64; frames: phone (I) for the IMU, world (W) for the reference."""

    t_s: np.ndarray  # (N,) seconds, recording's own sensor clock, uniform
    gyro_rad_s: np.ndarray  # (N, 3)
    acc_lin_m_s2: np.ndarray  # (N, 3) gravity-free
    acc_m_s2: np.ndarray | None = None  # (N, 3) with gravity (specific force)
    q_device_wxyz: np.ndarray | None = None  # (N, 4) the phone's own world-from-phone orientation
    gt: Reference | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    name: str = ""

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
    if a.dtype.kind not in "fiu" or a.dtype.kind == "c":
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
    """Check that ``t`` is strictly increasing and uniform; return its rate (Hz)."""
    if len(t) < 2:
        raise InputError(path, f"{name} has {len(t)} sample(s); at least 2 are needed")
    dt = np.diff(t)
    if not np.all(dt > 0):
        i = int(np.argmax(~(dt > 0)))
        raise InputError(path, f"{name} is not strictly increasing (at row {i + 1})")
    dt_nom = 1.0 / rate_hz if rate_hz else float(np.median(dt))
    err = np.abs(dt - dt_nom) / dt_nom
    if np.max(err) > UNIFORM_RTOL:
        i = int(np.argmax(err))
        raise InputError(path, f"{name} is not uniform: interval {dt[i]:.6g} s at row {i + 1}, expected {dt_nom:.6g} s")
    return 1.0 / dt_nom


def validate(seq: Sequence, path: "str | os.PathLike[str] | None" = None) -> Sequence:
    """Validate shapes, dtypes, finiteness and the clock of ``seq``; return it with float64 arrays."""
    path = path if path is not None else (seq.name or None)
    t = _check_array(path, "/imu/t", seq.t_s, (), None)
    n = len(t)
    rate = seq.attrs.get("rate_hz")
    rate = check_uniform_clock(path, "/imu/t", t, float(rate) if rate is not None else None)
    seq.t_s = t
    seq.gyro_rad_s = _check_array(path, "/imu/gyro", seq.gyro_rad_s, (3,), n)
    seq.acc_lin_m_s2 = _check_array(path, "/imu/acc_lin", seq.acc_lin_m_s2, (3,), n)
    if seq.acc_m_s2 is not None:
        seq.acc_m_s2 = _check_array(path, "/imu/acc", seq.acc_m_s2, (3,), n)
    if seq.q_device_wxyz is not None:
        q = _check_array(path, "/imu/q_device", seq.q_device_wxyz, (4,), n)
        nrm = np.linalg.norm(q, axis=1)
        if np.any(np.abs(nrm - 1.0) > 1e-3):
            raise InputError(path, "/imu/q_device holds quaternions that are not unit length")
        seq.q_device_wxyz = q
    seq.attrs.setdefault("rate_hz", rate)
    if seq.gt is not None:
        g = seq.gt
        gt_t = _check_array(path, "/gt/t", g.t_s, (), None)
        m = len(gt_t)
        if m < 2:
            raise InputError(path, f"/gt/t has {m} sample(s); at least 2 are needed")
        if not np.all(np.diff(gt_t) > 0):
            raise InputError(path, "/gt/t is not strictly increasing")
        valid = np.asarray(g.valid)
        if valid.dtype != bool or valid.shape != (m,):
            raise InputError(path, f"/gt/valid must be a boolean array of shape ({m},)")
        p = _check_array(path, "/gt/p", g.p_m, (3,), m, finite=False)
        q = _check_array(path, "/gt/q", g.q_wxyz, (4,), m, finite=False)
        ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
        if np.any(valid & ~ok):
            i = int(np.argmax(valid & ~ok))
            raise InputError(path, f"/gt has non-finite values where /gt/valid is true (first at row {i})")
        if np.any(valid) and np.any(np.abs(np.linalg.norm(q[valid], axis=1) - 1.0) > 1e-3):
            raise InputError(path, "/gt/q holds quaternions that are not unit length")
        seq.gt = Reference(gt_t, p, q, valid)
    return seq


# --- reading -----------------------------------------------------------------------------------------


def _attr_value(v: Any) -> Any:
    if isinstance(v, bytes):
        v = v.decode("utf-8")
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


def read_sequence(path: "str | os.PathLike[str]") -> Sequence:
    """Read and validate a sequence file. Raises :class:`InputError` naming the file and the problem."""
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
    try:
        with fh:
            attrs = {k: _attr_value(v) for k, v in fh.attrs.items()}
            if attrs.get("format") != FORMAT_NAME:
                raise InputError(path, f"not a {FORMAT_NAME} file (attribute 'format' is {attrs.get('format')!r})")
            version = attrs.get("format_version")
            if version != FORMAT_VERSION:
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
                except OSError:
                    raise InputError(path, f"{name} cannot be read (file truncated or corrupt)") from None

            seq = Sequence(
                t_s=get("/imu/t"),
                gyro_rad_s=get("/imu/gyro"),
                acc_lin_m_s2=get("/imu/acc_lin"),
                acc_m_s2=get("/imu/acc", False),
                q_device_wxyz=get("/imu/q_device", False),
                attrs=attrs,
                name=str(attrs.get("name") or path.stem),
            )
            if "/gt" in fh:
                gt_t = get("/gt/t")
                seq.gt = Reference(gt_t, get("/gt/p"), get("/gt/q"), np.asarray(get("/gt/valid")))
    except InputError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise InputError(path, f"cannot be read as a sequence file ({type(e).__name__}: {e})") from None
    try:
        rate = float(seq.attrs["rate_hz"])
    except (TypeError, ValueError):
        raise InputError(path, "attribute 'rate_hz' is not a number") from None
    seq.attrs["rate_hz"] = rate
    return validate(seq, path)


# --- writing -----------------------------------------------------------------------------------------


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


def _attr_store(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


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
    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w") as fh:
            for k, v in attrs.items():
                fh.attrs[k] = _attr_store(v)
            imu = fh.create_group("imu")
            imu.create_dataset("t", data=seq.t_s)
            imu.create_dataset("gyro", data=seq.gyro_rad_s, compression="gzip", compression_opts=4)
            imu.create_dataset("acc_lin", data=seq.acc_lin_m_s2, compression="gzip", compression_opts=4)
            if seq.acc_m_s2 is not None:
                imu.create_dataset("acc", data=seq.acc_m_s2, compression="gzip", compression_opts=4)
            if seq.q_device_wxyz is not None:
                imu.create_dataset("q_device", data=seq.q_device_wxyz, compression="gzip", compression_opts=4)
            if seq.gt is not None:
                gt = fh.create_group("gt")
                gt.create_dataset("t", data=seq.gt.t_s)
                gt.create_dataset("p", data=seq.gt.p_m, compression="gzip", compression_opts=4)
                gt.create_dataset("q", data=seq.gt.q_wxyz, compression="gzip", compression_opts=4)
                gt.create_dataset("valid", data=np.asarray(seq.gt.valid, dtype=bool))
    return Path(path)
