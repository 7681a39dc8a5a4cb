"""The sequence format: round trip, validation errors, atomic writes."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from pdr_core.errors import InputError
from pdr_core.io.sequence import FORMAT_VERSION, Reference, Sequence, read_sequence, write_sequence


def make_seq(n: int = 400, rate: float = 200.0, with_gt: bool = True) -> Sequence:
    rng = np.random.default_rng(1)
    t = 12.5 + np.arange(n) / rate
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    gt = None
    if with_gt:
        m = n // 4
        tg = t[0] + np.arange(m) / 50.0
        valid = np.ones(m, bool)
        valid[10:14] = False
        p = rng.normal(size=(m, 3))
        qg = q[:m].copy()
        p[~valid] = np.nan
        qg[~valid] = np.nan
        gt = Reference(tg, p, qg, valid)
    return Sequence(
        t_s=t,
        gyro_rad_s=rng.normal(size=(n, 3)),
        acc_lin_m_s2=rng.normal(size=(n, 3)),
        acc_m_s2=rng.normal(size=(n, 3)),
        q_device_wxyz=q,
        gt=gt,
        attrs={"rate_hz": rate, "source_format": "test", "acc_lin_source": "device", "original_files": ["a.txt", "b.txt"], "device": "x"},
        name="unit",
    )


def test_round_trip(tmp_path):
    s = make_seq()
    path = write_sequence(s, tmp_path / "a.h5")
    r = read_sequence(path)
    for k in ("t_s", "gyro_rad_s", "acc_lin_m_s2", "acc_m_s2", "q_device_wxyz"):
        np.testing.assert_array_equal(getattr(r, k), getattr(s, k))
    np.testing.assert_array_equal(r.gt.valid, s.gt.valid)
    np.testing.assert_array_equal(r.gt.p_m[r.gt.valid], s.gt.p_m[s.gt.valid])
    assert r.attrs["original_files"] == ["a.txt", "b.txt"]
    assert r.attrs["format_version"] == FORMAT_VERSION
    assert r.rate_hz == 200.0 and r.name == "unit"
    assert not list(tmp_path.glob("*.part"))


def test_optional_parts_absent(tmp_path):
    s = make_seq(with_gt=False)
    s.acc_m_s2 = None
    s.q_device_wxyz = None
    r = read_sequence(write_sequence(s, tmp_path / "b.h5"))
    assert r.gt is None and r.acc_m_s2 is None and r.q_device_wxyz is None


def _corrupt(tmp_path, fn, name="c.h5"):
    path = write_sequence(make_seq(), tmp_path / name)
    with h5py.File(path, "a") as fh:
        fn(fh)
    return path


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda fh: fh["imu/gyro"].__setitem__((5, 1), np.nan), "/imu/gyro has non-finite values"),
        (lambda fh: (fh.__delitem__("imu/acc_lin")), "missing dataset /imu/acc_lin"),
        (lambda fh: (fh.__delitem__("imu/gyro"), fh.create_dataset("imu/gyro", data=np.zeros((400, 2)))), "/imu/gyro must have shape (N, 3)"),
        (lambda fh: (fh.__delitem__("imu/gyro"), fh.create_dataset("imu/gyro", data=np.zeros((399, 3)))), "/imu/gyro has 399 rows"),
        (lambda fh: (fh.__delitem__("imu/gyro"), fh.create_dataset("imu/gyro", data=np.array([[b"a", b"b", b"c"]] * 400))), "must be numeric"),
        (lambda fh: fh["imu/t"].__setitem__(7, fh["imu/t"][5]), "/imu/t is not strictly increasing (at row 7)"),
        (lambda fh: fh["imu/t"].__setitem__(slice(200, None), fh["imu/t"][200:] + 0.5), "/imu/t is not uniform"),
        (lambda fh: fh.attrs.__setitem__("format_version", 99), "unsupported format_version 99"),
        (lambda fh: fh.attrs.__setitem__("format", "other"), "not a pdr-sequence file"),
        (lambda fh: fh.attrs.__delitem__("acc_lin_source"), "missing attribute 'acc_lin_source'"),
        (lambda fh: fh["gt/p"].__setitem__((0, 0), np.nan), "/gt has non-finite values where /gt/valid is true"),
        (lambda fh: fh["imu/q_device"].__setitem__(3, [2.0, 0, 0, 0]), "not unit length"),
    ],
)
def test_validation_errors_name_file_and_problem(tmp_path, mutate, fragment):
    path = _corrupt(tmp_path, mutate)
    with pytest.raises(InputError) as ei:
        read_sequence(path)
    msg = str(ei.value)
    assert msg.startswith(str(path)) and fragment in msg, msg
    assert "\n" not in msg


def test_not_hdf5_missing_folder_truncated(tmp_path):
    (tmp_path / "x.h5").write_text("hello")
    with pytest.raises(InputError, match="not an HDF5 file"):
        read_sequence(tmp_path / "x.h5")
    with pytest.raises(InputError, match="no such file"):
        read_sequence(tmp_path / "missing.h5")
    with pytest.raises(InputError, match="is a folder"):
        read_sequence(tmp_path)
    good = write_sequence(make_seq(n=20000), tmp_path / "big.h5")
    data = good.read_bytes()
    (tmp_path / "trunc.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError):
        read_sequence(tmp_path / "trunc.h5")


def test_write_refuses_invalid_and_leaves_nothing(tmp_path):
    s = make_seq()
    s.gyro_rad_s[3, 0] = np.inf
    with pytest.raises(InputError):
        write_sequence(s, tmp_path / "bad.h5")
    assert list(tmp_path.iterdir()) == []


def test_write_is_atomic_on_failure(tmp_path, monkeypatch):
    s = make_seq()
    dest = tmp_path / "out.h5"
    dest.write_bytes(b"previous")
    import pdr_core.io.sequence as sq

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(sq, "_attr_store", boom)
    with pytest.raises(RuntimeError):
        write_sequence(s, dest)
    assert dest.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["out.h5"]
