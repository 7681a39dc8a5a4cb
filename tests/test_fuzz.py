"""Property-based tests of the entry points that read untrusted input: random or damaged sequence files,
random text tables and streams, random filter inputs never raise anything but the documented error."""

from __future__ import annotations


import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pdr_core.config import FilterConfig
from pdr_core.errors import InputError
from pdr_core.filter.loop import run_filter
from pdr_core.filter.iekf import make_state
from pdr_core.io.importers._sync import SyncReport, clean_stream, read_table
from pdr_core.io.sequence import REPAIR_MAX_S, Sequence, read_sequence, write_sequence

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
ATTRS = {"format": "pdr-sequence", "format_version": 1, "rate_hz": 200.0, "source_format": "fuzz", "acc_lin_source": "fuzz"}


def _valid_seq(n: int = 300) -> Sequence:
    rng = np.random.default_rng(0)
    t = np.arange(n) / 200.0
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Sequence(t, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), 9.81 + rng.normal(size=(n, 3)), q, attrs=dict(ATTRS, rate_hz=200.0), name="fuzz")


@pytest.fixture(scope="module")
def valid_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("fuzz") / "valid.h5"
    write_sequence(_valid_seq(), p)
    return p.read_bytes()


dtypes = st.sampled_from([np.float64, np.float32, np.float16, np.int32, np.uint8, np.bool_, np.complex64, "S3"])
shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6)


@st.composite
def dataset(draw, rows: int, cols: int | None):
    """Mostly well-formed arrays, sometimes with another shape, dtype or non-finite values."""
    kind = draw(st.sampled_from(["good", "good", "shape", "dtype", "values"]))
    shape = (rows,) if cols is None else (rows, cols)
    if kind == "shape":
        shape = draw(shapes)
    dt = draw(dtypes) if kind == "dtype" else np.float64
    elems = st.floats(allow_nan=True, allow_infinity=True, width=64) if kind == "values" else st.floats(-20, 20)
    if np.dtype(dt).kind == "S":
        return np.full(shape, b"abc")
    if np.dtype(dt).kind == "b":
        return np.zeros(shape, dtype=bool)
    a = draw(hnp.arrays(np.float64, shape, elements=elems))
    with np.errstate(all="ignore"):
        return a.astype(dt)


@FAST
@given(data=st.data(), n=st.integers(0, 40))
def test_reader_on_random_datasets(tmp_path, data, n):
    path = tmp_path / "r.h5"
    t = np.arange(n) / 200.0
    if data.draw(st.booleans()):
        t = data.draw(dataset(n, None))
    with h5py.File(path, "w") as fh:
        for k, v in ATTRS.items():
            fh.attrs[k] = v
        if data.draw(st.booleans()):
            fh.attrs["rate_hz"] = data.draw(st.sampled_from([0.0, -5.0, np.nan, 1e300, "x", 100.0]))
        fh["imu/t"] = t
        fh["imu/gyro"] = data.draw(dataset(n, 3))
        fh["imu/acc_lin"] = data.draw(dataset(n, 3))
        if data.draw(st.booleans()):
            fh["imu/q_device"] = data.draw(dataset(n, 4))
        if data.draw(st.booleans()):
            fh["gt/t"] = data.draw(dataset(n, None))
            fh["gt/p"] = data.draw(dataset(n, 3))
            fh["gt/q"] = data.draw(dataset(n, 4))
            fh["gt/valid"] = data.draw(st.sampled_from([np.ones(n, bool), np.zeros(n, bool), np.ones(n, np.int8)]))
    for repair in (0.0, REPAIR_MAX_S):
        try:
            s = read_sequence(path, repair_max_s=repair)
        except InputError as e:
            assert str(e).startswith(f"{path}: ") and "\n" not in str(e)
            continue
        assert np.all(np.isfinite(s.gyro_rad_s)) and s.gyro_rad_s.shape == (len(s.t_s), 3) and len(s.t_s) >= 2
        assert np.all(np.diff(s.t_s) > 0)


@FAST
@given(data=st.data())
def test_reader_on_corrupt_and_truncated_files(tmp_path, valid_bytes, data):
    b = bytearray(valid_bytes)
    if data.draw(st.booleans()):
        b = b[: data.draw(st.integers(0, len(b) - 1))]
    else:
        for _ in range(data.draw(st.integers(1, 20))):
            i = data.draw(st.integers(0, len(b) - 1))
            b[i] = data.draw(st.integers(0, 255))
    path = tmp_path / "c.h5"
    path.write_bytes(bytes(b))
    try:
        s = read_sequence(path, repair_max_s=REPAIR_MAX_S)
    except InputError as e:
        assert str(e).startswith(f"{path}: ")
    else:
        assert np.all(np.isfinite(s.gyro_rad_s)) and np.all(np.isfinite(s.acc_lin_m_s2))


cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str), st.text(max_size=4), st.just(""))


@FAST
@given(
    lines=st.lists(st.lists(cell, max_size=6), max_size=8),
    sep=st.sampled_from([" ", ",", "\t"]),
    ncols=st.integers(1, 5),
    junk=st.binary(max_size=8),
)
def test_read_table_on_random_text(tmp_path, lines, sep, ncols, junk):
    path = tmp_path / "t.txt"
    path.write_bytes(("\n".join(sep.join(c) for c in lines)).encode("utf-8", "surrogatepass") + junk)
    try:
        a = read_table(path, ncols, delimiter="," if sep == "," else None)
    except InputError as e:
        assert str(e).startswith(f"{path}: ")
    else:
        assert a.ndim == 2 and a.shape[1] == ncols and a.shape[0] >= 2 and a.dtype == np.float64


@FAST
@given(
    t=hnp.arrays(np.float64, st.integers(0, 30), elements=st.floats(allow_nan=True, allow_infinity=True)),
    k=st.integers(0, 32),
    sort=st.booleans(),
)
def test_clean_stream_on_random_columns(t, k, sort):
    if sort:
        t = np.sort(t)
    x = np.arange(min(k, 40) * 2, dtype=float).reshape(-1, 2)
    report = SyncReport()
    try:
        t2, x2 = clean_stream("s.txt", "gyroscope", t, x, report)
    except InputError as e:
        assert str(e).startswith("s.txt: gyroscope")
    else:
        assert np.all(np.diff(t2) > 0) and len(t2) == len(x2) >= 2
        assert report.duplicates["gyroscope"] == len(t) - len(t2)


@FAST
@given(
    B=st.integers(1, 2),
    N=st.integers(0, 40),
    bad=st.sampled_from(["none", "shape", "nan", "time"]),
    seed=st.integers(0, 2**16),
)
def test_run_filter_on_random_inputs(B, N, bad, seed):
    rng = np.random.default_rng(seed)
    cfg = FilterConfig()
    gyro = rng.uniform(-5, 5, (B, N, 3))
    acc = rng.uniform(-20, 20, (B, N, 3))
    noise = np.broadcast_to(cfg.N0, (B, N, 3)) * 10 ** rng.uniform(-2, 2, (B, N, 1))
    t = np.arange(N) / cfg.rate_hz
    if bad == "shape":
        acc = acc[:, : max(0, N - 1)]
    elif bad == "nan" and N:
        gyro[0, rng.integers(N), 0] = np.nan
    elif bad == "time" and N > 2:
        t = t.copy()
        t[1] = t[2]
    R = np.broadcast_to(np.eye(3), (B, 3, 3)).copy()
    state0 = make_state(R_wi=R, v_w=rng.normal(size=(B, 3)), p_w=np.zeros((B, 3)), R_bi=R)
    P0 = np.broadcast_to(cfg.P0, (B, 18, 18)).copy()
    try:
        out = run_filter(gyro, acc, t, noise, state0, P0, cfg)
    except (ValueError, InputError):
        assert bad != "none" or N == 0
        return
    assert bad in ("none", "time") or N == 0 or (bad == "time" and N <= 2)
    assert out.p_w.shape == (B, N, 3) and out.P_diag.shape == (B, N, 18)
    assert np.all(np.isfinite(out.p_w)) and np.all(np.isfinite(out.P_diag)) and np.all(np.isfinite(out.q_wi_wxyz))
