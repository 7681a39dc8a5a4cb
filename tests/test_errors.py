"""Bad input at every entry point: one line ``PROG: error: PATH: problem``, exit 2, no partial output, inputs
untouched; short non-finite runs repaired with a notice; wrong units, broken clocks, unwritable outputs.
The cases and their messages are listed in docs/errors.md."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli_helpers import assert_clean_error, run_cli

from pdr_core.errors import InputError
from pdr_core.io.sequence import REPAIR_MAX_S, Reference, Sequence, read_sequence, write_sequence
from pdr_core.sim import SimConfig, simulate_walk

RATE = 200.0


def _walk(seed: int = 0, duration_s: float = 20.0) -> Sequence:
    s, _ = simulate_walk(SimConfig(duration_s=duration_s, n_turns=1, n_stops=0, seed=seed))
    return s


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    d = tmp_path_factory.mktemp("walks")
    for i in range(2):
        s = _walk(i)
        s.name = f"walk{i}"
        write_sequence(s, d / f"walk{i}.h5")
    return d


def _copy(src: Path, dest: Path, fn=None) -> Path:
    dest.write_bytes(src.read_bytes())
    if fn is not None:
        with h5py.File(dest, "a") as fh:
            fn(fh)
    return dest


def _replace(name: str, data):
    def fn(fh):
        del fh[name]
        fh.create_dataset(name, data=data)

    return fn


def _files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


# --- the sequence reader ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda fh: fh.__delitem__("imu/gyro"), "missing dataset /imu/gyro"),
        (_replace("imu/acc_lin", np.zeros((4000, 3, 1))), "/imu/acc_lin must have shape (N, 3), found (4000, 3, 1)"),
        (_replace("imu/gyro", np.zeros((4000, 3), dtype=bool)), "/imu/gyro must be numeric, found dtype bool"),
        (_replace("imu/gyro", np.zeros((4000, 3), dtype=complex)), "/imu/gyro must be numeric, found dtype complex128"),
        (_replace("imu/t", np.array([b"x"] * 4000)), "/imu/t must be numeric"),
        (_replace("imu/t", 3.0), "/imu/t must have shape (N), found ()"),
        (_replace("gt/valid", np.ones(1000, dtype=np.int8)), "/gt/valid must be a boolean array"),
        (lambda fh: fh.attrs.__setitem__("rate_hz", "fast"), "attribute 'rate_hz' is not a number ('fast')"),
        (lambda fh: fh.attrs.__setitem__("rate_hz", np.nan), "attribute 'rate_hz' must be a positive number of Hz"),
        (lambda fh: fh.attrs.__setitem__("rate_hz", 100.0), "median interval is 0.005 s (200 Hz) but attribute 'rate_hz' is 100"),
        (lambda fh: fh.attrs.__setitem__("format_version", np.array([1, 2])), "unsupported format_version"),
    ],
)
def test_misshapen_datasets_and_wrong_dtypes(walks, tmp_path, mutate, fragment):
    path = _copy(walks / "walk0.h5", tmp_path / "bad.h5", mutate)
    with pytest.raises(InputError) as ei:
        read_sequence(path)
    assert str(ei.value).startswith(f"{path}: ") and fragment in str(ei.value), str(ei.value)


def test_empty_and_one_sample_recordings(tmp_path):
    s = _walk()
    for n, fragment in ((0, "/imu/t has 0 sample(s); at least 2 are needed"), (1, "/imu/t has 1 sample(s); at least 2 are needed")):
        path = tmp_path / f"n{n}.h5"
        with h5py.File(path, "w") as fh:
            fh.attrs.update({"format": "pdr-sequence", "format_version": 1, "rate_hz": RATE, "source_format": "t", "acc_lin_source": "t"})
            fh["imu/t"] = s.t_s[:n]
            fh["imu/gyro"] = s.gyro_rad_s[:n]
            fh["imu/acc_lin"] = s.acc_lin_m_s2[:n]
        with pytest.raises(InputError, match="at least 2 are needed") as ei:
            read_sequence(path)
        assert fragment in str(ei.value)
        assert_clean_error(run_cli("pdr-run", path, "--no-model", "--out-dir", tmp_path / "o"), f"n{n}.h5: {fragment}")
    assert _files(tmp_path / "o") == []


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda t: t.__setitem__(50, t[49]), "/imu/t is not strictly increasing (at row 50): it repeats the time"),
        (lambda t: t.__setitem__(50, t[48]), "/imu/t is not strictly increasing (at row 50): it goes backwards to"),
        (lambda t: t.__setitem__(slice(300, None), t[300:] + 0.2), "/imu/t is not uniform: a gap of 0.205 s at row 300"),
        (lambda t: t.__setitem__(70, t[70] + 0.0004), "/imu/t is not uniform: interval 0.0054 s at row 70"),
    ],
)
def test_clock_duplicates_backwards_gaps_jitter(walks, tmp_path, edit, fragment):
    def fn(fh):
        t = fh["imu/t"][()]
        edit(t)
        fh["imu/t"][...] = t

    path = _copy(walks / "walk0.h5", tmp_path / "clock.h5", fn)
    with pytest.raises(InputError) as ei:
        read_sequence(path)
    assert fragment in str(ei.value), str(ei.value)


def test_short_nonfinite_runs_are_interpolated(walks, tmp_path):
    ref = read_sequence(walks / "walk0.h5")
    rows = [100, 101, 102]

    def fn(fh):
        g = fh["imu/gyro"][()]
        g[rows, 1] = np.nan
        g[0] = np.inf  # a run at the very start is held from the first finite sample
        fh["imu/gyro"][...] = g
        q = fh["imu/q_device"][()]
        q[500:504] = np.nan
        fh["imu/q_device"][...] = q

    path = _copy(walks / "walk0.h5", tmp_path / "holes.h5", fn)
    before = path.read_bytes()
    with pytest.raises(InputError, match=r"/imu/gyro has non-finite values \(first at row 0\)"):
        read_sequence(path)  # the library default is strict
    s = read_sequence(path, repair_max_s=REPAIR_MAX_S)
    assert path.read_bytes() == before
    g = ref.gyro_rad_s
    lin = g[99, 1] + (g[103, 1] - g[99, 1]) * (np.arange(1, 4) / 4.0)
    np.testing.assert_allclose(s.gyro_rad_s[rows, 1], lin, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s.gyro_rad_s[rows][:, [0, 2]], g[rows][:, [0, 2]])  # finite channels kept
    np.testing.assert_array_equal(s.gyro_rad_s[0], g[1])
    np.testing.assert_array_equal(s.gyro_rad_s[4:99], g[4:99])
    assert np.allclose(np.linalg.norm(s.q_device_wxyz, axis=1), 1.0, atol=1e-9)
    assert np.max(np.abs(np.abs(np.sum(s.q_device_wxyz[500:504] * ref.q_device_wxyz[500:504], axis=1)) - 1)) < 1e-6
    assert [(r.dataset, r.samples, r.runs, r.first_row) for r in s.repairs] == [("/imu/gyro", 4, 2, 0), ("/imu/q_device", 4, 1, 500)]
    assert "/imu/gyro: 4 non-finite sample(s) in 2 run(s) from row 0" in s.repairs[0].describe()


def test_long_nonfinite_run_is_an_error(walks, tmp_path):
    def fn(fh):
        a = fh["imu/acc_lin"][()]
        a[1000:1011, 2] = np.nan  # 11 samples = 0.055 s > 0.05 s
        fh["imu/acc_lin"][...] = a

    path = _copy(walks / "walk0.h5", tmp_path / "long.h5", fn)
    with pytest.raises(InputError) as ei:
        read_sequence(path, repair_max_s=REPAIR_MAX_S)
    assert "/imu/acc_lin has non-finite values from row 1000 (11 sample(s), 0.055 s; only runs up to 0.05 s are repaired)" in str(ei.value)
    res = run_cli("pdr-run", path, "--no-model", "--out-dir", tmp_path / "o")
    assert_clean_error(res, "long.h5: /imu/acc_lin has non-finite values from row 1000")
    assert _files(tmp_path / "o") == []


def test_repair_notice_on_the_commands(walks, tmp_path):
    path = _copy(walks / "walk0.h5", tmp_path / "holes.h5", lambda fh: fh["imu/acc_lin"].__setitem__((slice(200, 203), 0), np.nan))
    before = path.read_bytes()
    res = run_cli("pdr-run", path, "--no-model", "--out-dir", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    notice = f"pdr-run: notice: {path}: /imu/acc_lin: 3 non-finite sample(s) in 1 run(s) from row 200"
    assert notice in res.stderr
    assert _files(tmp_path / "o") == ["holes.h5"]
    ev = run_cli("pdr-eval", path, "--no-model", "--format", "csv")
    assert ev.returncode == 0 and notice.replace("pdr-run", "pdr-eval") in ev.stderr, ev.stderr
    assert path.read_bytes() == before


@pytest.mark.parametrize(
    "scale, fragment",
    [
        ({"imu/gyro": 180 / np.pi}, "/imu/gyro looks like deg/s, not rad/s"),
        ({"imu/acc": 1 / 9.81}, "/imu/acc looks like g, not m/s^2"),
        ({"imu/acc": 1000 / 9.81}, "/imu/acc is not in m/s^2"),
        ({"imu/acc_lin": 100.0}, "/imu/acc_lin is not in m/s^2"),
    ],
)
def test_wrong_units_are_refused_with_a_hint(walks, tmp_path, scale, fragment):
    def fn(fh):
        for k, f in scale.items():
            fh[k][...] = fh[k][()] * f

    path = _copy(walks / "walk0.h5", tmp_path / "units.h5", fn)
    with pytest.raises(InputError, match=fragment.replace("^", r"\^")):
        read_sequence(path)
    assert read_sequence(path, units=False).name == "walk0"


def test_wrong_units_on_the_command_line(walks, tmp_path):
    path = _copy(walks / "walk0.h5", tmp_path / "deg.h5", lambda fh: fh["imu/gyro"].__setitem__(Ellipsis, fh["imu/gyro"][()] * 57.3))
    assert_clean_error(run_cli("pdr-eval", path, "--no-model"), "deg.h5: /imu/gyro looks like deg/s")


def test_development_recordings_pass_the_unit_checks(dev_import):
    out, _ = dev_import
    files = sorted(out.glob("*.h5"))
    assert len(files) == 89  # 84 Inria (both people with the Nexus 5, the iPhone 5 and the iPhone 4S), 5 OxIOD
    for f in files:
        s = read_sequence(f)
        assert s.repairs == [] and len(s) > 1000


# --- the commands -----------------------------------------------------------------------------------


def test_missing_file_folder_and_not_hdf5(walks, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "text.h5").write_text("not hdf5")
    assert_clean_error(run_cli("pdr-eval", tmp_path / "nowhere.h5", "--no-model"), "nowhere.h5: no such file or folder")
    assert_clean_error(run_cli("pdr-run", tmp_path / "empty", "--no-model", "--out-dir", tmp_path / "o"), "empty: folder holds no .h5 sequence file")
    assert_clean_error(run_cli("pdr-eval", tmp_path / "text.h5", "--no-model"), "text.h5: not an HDF5 file (or truncated)")
    with pytest.raises(InputError, match="is a folder, not a sequence file"):
        read_sequence(tmp_path / "empty")
    data = (walks / "walk0.h5").read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 3])
    assert_clean_error(run_cli("pdr-run", tmp_path / "cut.h5", "--no-model", "--out-dir", tmp_path / "o"), "cut.h5: ")
    assert _files(tmp_path / "o") == []


def test_too_short_to_run_is_skipped_in_a_batch(walks, tmp_path):
    s = read_sequence(walks / "walk0.h5")
    short = Sequence(s.t_s[:3], s.gyro_rad_s[:3], s.acc_lin_m_s2[:3], s.acc_m_s2[:3], s.q_device_wxyz[:3], s.gt, dict(s.attrs), "short")
    short.gt = Reference(s.gt.t_s[:2], s.gt.p_m[:2], s.gt.q_wxyz[:2], s.gt.valid[:2])
    write_sequence(short, tmp_path / "short.h5")
    out = tmp_path / "o"
    res = run_cli("pdr-run", tmp_path / "short.h5", walks / "walk1.h5", "--no-model", "--out-dir", out)
    line = assert_clean_error(res, f"{tmp_path / 'short.h5'}: the reference is never valid")
    assert line.startswith("pdr-run: error: ") and "short: short" not in line
    assert _files(out) == ["walk1.h5"]
    ev = run_cli("pdr-eval", tmp_path / "short.h5", walks / "walk1.h5", "--no-model", "--format", "csv")
    assert_clean_error(ev, "short.h5: the reference is never valid")
    assert "walk1,sim" in ev.stdout


def test_usage_errors_are_one_line(tmp_path):
    for prog, args, fragment in (
        ("pdr-run", (), "Missing argument 'INPUTS...'"),
        ("pdr-eval", ("x.h5", "--format", "xml"), "Invalid value for '--format'"),
        ("pdr-import", ("inria",), "Missing argument 'SRC'"),
        ("pdr-train", ("--out", "m.onnx"), "Missing option '--data'"),
    ):
        res = run_cli(prog, *args)
        line = assert_clean_error(res, fragment)
        assert line.startswith(f"{prog}: error: ") and res.stderr.strip() == line, res.stderr


def test_binary_config_file(walks, tmp_path):
    (tmp_path / "c.toml").write_bytes(b"\xff\xfe\x00binary")
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--config", tmp_path / "c.toml", "--out-dir", tmp_path / "o"), "c.toml: not valid TOML")


def test_outputs_under_a_regular_file(walks, tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", blocker / "out"), "file.txt/out: cannot create the output folder")
    assert_clean_error(run_cli("pdr-eval", walks / "walk0.h5", "--no-model", "-o", blocker / "r.md"), f"r.md: cannot be created: {blocker} is a file")
    from synthetic import synthetic_inria_recording

    rec = synthetic_inria_recording(tmp_path / "ds")
    assert_clean_error(run_cli("pdr-import", "inria", rec, blocker / "seqs"), f"seqs: cannot be created: {blocker} is a file")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", walks, "--out", blocker / "m.onnx"), f"m.onnx: cannot be created: {blocker} is a file")
    assert blocker.read_text() == "x"


def test_read_only_output_folder(walks, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("running as root: chmod does not stop writes (the variant under a regular file is tested above)")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", ro), "ro: output folder is not writable")
    finally:
        ro.chmod(0o700)


def test_existing_outputs_are_kept(walks, tmp_path):
    # pdr-eval -o
    rep = tmp_path / "r.csv"
    rep.write_text("old")
    assert_clean_error(run_cli("pdr-eval", walks / "walk0.h5", "--no-model", "--format", "csv", "-o", rep), "r.csv: exists (use --force to overwrite)")
    assert rep.read_text() == "old"
    assert_clean_error(run_cli("pdr-eval", walks / "walk0.h5", "--no-model", "-o", tmp_path), "is a folder; give a file name")
    # pdr-run: any output it would write (here the TUM file) counts; --out-dir = the input folder never overwrites inputs
    out = tmp_path / "o"
    out.mkdir()
    (out / "walk0.tum").write_text("old")
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", out, "--tum"), "walk0.tum: exists (use --force to overwrite)")
    assert _files(out) == ["walk0.tum"]
    (tmp_path / "in").mkdir()
    inp = _copy(walks / "walk0.h5", tmp_path / "in" / "walk0.h5")
    before = inp.read_bytes()
    assert_clean_error(run_cli("pdr-run", inp, "--no-model", "--out-dir", inp.parent, "--force"), "is the input itself")
    assert inp.read_bytes() == before
    # pdr-train
    (tmp_path / "m.onnx").write_bytes(b"old")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", walks, "--out", tmp_path / "m.onnx"), "m.onnx: exists (use --force to overwrite)")
    assert (tmp_path / "m.onnx").read_bytes() == b"old"


def test_same_name_twice_in_one_run(walks, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        _copy(walks / "walk0.h5", tmp_path / d / "x.h5")
    res = run_cli("pdr-run", tmp_path / "a" / "x.h5", tmp_path / "b" / "x.h5", "--no-model", "--out-dir", tmp_path / "o")
    assert_clean_error(res, f"{tmp_path / 'b' / 'x.h5'}: has the same name as {tmp_path / 'a' / 'x.h5'}")
    assert _files(tmp_path / "o") == ["x.h5"]


def test_models_that_do_not_fit_pdr_eval(walks, tmp_path):
    onnx_models = pytest.importorskip("onnx_models")
    from pdr_core.model.adapter import contract_metadata

    rng = np.random.default_rng(0)
    (tmp_path / "text.onnx").write_text("nope")
    assert_clean_error(run_cli("pdr-eval", walks / "walk0.h5", "--model", tmp_path / "text.onnx"), "text.onnx: not a loadable ONNX model")
    md100 = contract_metadata("paper", 100.0, "linear", 5, np.zeros(6), np.ones(6))
    m100 = onnx_models.causal_conv_model(tmp_path / "slow.onnx", rng.normal(size=(3, 6, 5)) * 0.1, np.zeros(3), md100)
    res = run_cli("pdr-eval", walks / "walk0.h5", walks / "walk1.h5", "--model", m100)
    line = assert_clean_error(res, "slow.onnx: model was trained at 100 Hz but the recording is at 200 Hz")
    assert "walk0.h5" in line and len([ln for ln in res.stderr.splitlines() if "error:" in ln]) == 2
    md = contract_metadata("paper", 200.0, "raw", 5, np.zeros(6), np.ones(6))
    raw = onnx_models.causal_conv_model(tmp_path / "raw.onnx", rng.normal(size=(3, 6, 5)) * 0.1, np.zeros(3), md)
    s = read_sequence(walks / "walk0.h5")
    s.acc_m_s2 = None
    write_sequence(s, tmp_path / "noacc.h5")
    assert_clean_error(run_cli("pdr-eval", tmp_path / "noacc.h5", "--model", raw), "raw.onnx: model needs the accelerometer with gravity")
    md.pop("rate_hz")
    bad_md = onnx_models.causal_conv_model(tmp_path / "nometa.onnx", rng.normal(size=(3, 6, 5)) * 0.1, np.zeros(3), md)
    assert_clean_error(run_cli("pdr-eval", walks / "walk0.h5", "--model", bad_md), "nometa.onnx: model metadata lacks 'rate_hz'")


@pytest.mark.slow
def test_pdr_train_bad_checkpoint_and_bad_data_file(walks, tmp_path):
    torch = pytest.importorskip("torch")
    (tmp_path / "junk.ckpt").write_text("not a checkpoint")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", walks, "--out", tmp_path / "m.onnx", "--resume", tmp_path / "junk.ckpt"), "junk.ckpt: cannot be read as a checkpoint")
    torch.save({"net": {"w": torch.zeros(2)}}, tmp_path / "other.ckpt")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", walks, "--out", tmp_path / "m.onnx", "--resume", tmp_path / "other.ckpt"), "other.ckpt: is not a pdr-train checkpoint")
    # a bad file among the training data is reported and skipped; the others train; exit 2
    data = tmp_path / "data"
    data.mkdir()
    for f in ("walk0.h5", "walk1.h5"):
        _copy(walks / f, data / f)
    (data / "broken.h5").write_text("x")
    _copy(walks / "walk0.h5", data / "holes.h5", lambda fh: (fh["imu/gyro"].__setitem__((300, 0), np.nan), fh.attrs.__setitem__("name", "holes")))
    cfg = tmp_path / "t.toml"
    cfg.write_text("[train]\nwindow = 300\nbatch = 1\nepochs = 1\nsteps_per_epoch = 1\nval_window = 400\nthreads = 1\n")
    res = run_cli("pdr-train", "--mode", "paper", "--data", data, "--out", tmp_path / "m.onnx", "--config", cfg, "--val", "walk1")
    assert_clean_error(res, "broken.h5: not an HDF5 file")
    assert f"pdr-train: notice: {data / 'holes.h5'}: /imu/gyro: 1 non-finite sample(s)" in res.stderr
    assert "training on 2 recording(s), validating on 1: walk1" in res.stderr, res.stderr[-2000:]
    assert (tmp_path / "m.onnx").is_file() and "| walk1 |" in res.stdout
    assert _files(data) == ["broken.h5", "holes.h5", "walk0.h5", "walk1.h5"]


# --- pdr-import: bad recordings of each format --------------------------------------------------------


def test_import_bad_recordings_of_each_format(tmp_path):
    # OxIOD: a non-numeric IMU row
    syn = tmp_path / "ox" / "handheld" / "data1" / "syn"
    syn.mkdir(parents=True)
    rows = "\n".join(",".join(["0.1"] * 16) for _ in range(50))
    (syn / "imu2.csv").write_text(rows + "\n" + ",".join(["abc"] * 16) + "\n")
    (syn / "vi2.csv").write_text("\n".join(",".join(["0.1"] * 9) for _ in range(51)) + "\n")
    assert_clean_error(run_cli("pdr-import", "oxiod", syn / "imu2.csv", tmp_path / "o1"), "imu2.csv: non-numeric value")
    # RIDI: a column missing
    ridi = tmp_path / "ridi" / "walk_leg1" / "processed"
    ridi.mkdir(parents=True)
    (ridi / "data.csv").write_text("time,gyro_x,gyro_y\n" + "\n".join(f"{k * 5e6},0,0" for k in range(20)) + "\n")
    assert_clean_error(run_cli("pdr-import", "ridi", ridi.parent, tmp_path / "o2"), "data.csv: missing column 'gyro_z'")
    # RoNIN: data.hdf5 that is not HDF5, and one without a needed dataset
    ron = tmp_path / "ronin" / "a000_1"
    ron.mkdir(parents=True)
    (ron / "data.hdf5").write_text("text")
    (ron / "info.json").write_text(json.dumps({"start_calibration": [1, 0, 0, 0]}))
    assert_clean_error(run_cli("pdr-import", "ronin", ron, tmp_path / "o3"), "data.hdf5: not an HDF5 file (or truncated)")
    (ron / "data.hdf5").unlink()
    with h5py.File(ron / "data.hdf5", "w") as fh:
        fh["synced/time"] = np.arange(10) / 200.0
    assert_clean_error(run_cli("pdr-import", "ronin", ron, tmp_path / "o3"), "data.hdf5: missing dataset synced/gyro")
    # the raw files are untouched and nothing was written
    assert (ron / "info.json").read_text().startswith("{")
    for o in ("o1", "o2", "o3"):
        assert _files(tmp_path / o) == []
