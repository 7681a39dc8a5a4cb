"""pdr-import as a user runs it: outputs, summary, and bad input (one line, exit 2, no partial output)."""

from __future__ import annotations

import numpy as np
import scipy.io

from cli_helpers import assert_clean_error, run_cli
from synthetic import synthetic_inria_recording, write_rows

from pdr_core.io.sequence import read_sequence


def no_outputs(folder) -> bool:
    return not folder.exists() or not any(p.suffix in (".h5", ".part") or p.name.endswith(".part") for p in folder.rglob("*"))


def test_import_one_recording_and_existing_output(tmp_path):
    rec = synthetic_inria_recording(tmp_path / "ds")
    out = tmp_path / "out"
    res = run_cli("pdr-import", "inria", tmp_path / "ds", out)
    assert res.returncode == 0, res.stderr
    seq = read_sequence(out / "Tester_Nexus5_NoDist_AR.h5")
    assert seq.rate_hz == 200.0 and seq.gt is not None
    assert "| Tester_Nexus5_NoDist_AR |" in res.stdout and "1 of 1 recording(s) imported" in res.stderr
    before = (out / "Tester_Nexus5_NoDist_AR.h5").stat().st_mtime_ns
    again = run_cli("pdr-import", "inria", rec, out)
    assert_clean_error(again, "exists (use --force to overwrite)")
    assert (out / "Tester_Nexus5_NoDist_AR.h5").stat().st_mtime_ns == before
    forced = run_cli("pdr-import", "inria", rec, out / "renamed.h5", "--rate", "100")
    assert forced.returncode == 0, forced.stderr
    assert read_sequence(out / "renamed.h5").rate_hz == 100.0


def test_input_is_not_modified(tmp_path):
    rec = synthetic_inria_recording(tmp_path / "ds")
    files = sorted(p for p in (tmp_path / "ds").rglob("*") if p.is_file())
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in files}
    assert run_cli("pdr-import", "inria", rec, tmp_path / "o").returncode == 0
    assert sorted(p for p in (tmp_path / "ds").rglob("*") if p.is_file()) == files
    assert all((p.stat().st_mtime_ns, p.read_bytes()) == before[p] for p in files)


def test_missing_source_and_unknown_format(tmp_path):
    res = run_cli("pdr-import", "inria", tmp_path / "nowhere", tmp_path / "o")
    assert_clean_error(res, f"{tmp_path / 'nowhere'}: no such file or folder")
    res = run_cli("pdr-import", "vicon9000", tmp_path, tmp_path / "o")
    assert_clean_error(res, "unknown format 'vicon9000'")
    assert no_outputs(tmp_path / "o")


def _broken(tmp_path, how):
    rec = synthetic_inria_recording(tmp_path / "ds")
    t = 0.1 + np.arange(600) / 200.0
    if how == "columns":
        write_rows(rec / "accelerometer.txt", [[0.1 + k / 200, 0.0, 9.81] for k in range(600)])
        return rec, "accelerometer.txt"
    if how == "backwards":
        t[300] = t[100]
        write_rows(rec / "gyroscope-calibrated.txt", np.c_[t, np.zeros((600, 3))])
        return rec, "gyroscope-calibrated.txt"
    if how == "empty":
        (rec / "rotation-vector.txt").write_text("")
        return rec, "rotation-vector.txt"
    if how == "missing":
        (rec / "gyroscope-calibrated.txt").unlink()
        return rec, "gyroscope-calibrated.txt"
    if how == "no-rigid-body":
        mat = tmp_path / "ds" / "qualisys" / f"{rec.name}.mat"
        scipy.io.savemat(mat, {"Positions": np.zeros((3, 10))})
        return rec, f"{rec.name}.mat"
    raise AssertionError(how)


def test_bad_recordings_give_one_line_and_no_output(tmp_path):
    for how in ("columns", "backwards", "empty", "missing", "no-rigid-body"):
        base = tmp_path / how
        rec, name = _broken(base, how)
        out = base / "out"
        res = run_cli("pdr-import", "inria", rec, out)
        line = assert_clean_error(res, name)
        assert len(line) < 400, line
        assert no_outputs(out), how


def test_one_bad_recording_in_a_dataset_is_skipped(tmp_path):
    ds = tmp_path / "ds"
    synthetic_inria_recording(ds, name="Good_Nexus5_NoDist_AR")
    rec = ds / "android" / "Bad_Nexus5_NoDist_AR"
    rec.mkdir()
    for f in (ds / "android" / "Good_Nexus5_NoDist_AR").iterdir():
        (rec / f.name).write_bytes(f.read_bytes())
    (rec / "accelerometer.txt").write_text("")
    (ds / "qualisys" / "Bad_Nexus5_NoDist_AR.mat").write_bytes((ds / "qualisys" / "Good_Nexus5_NoDist_AR.mat").read_bytes())
    res = run_cli("pdr-import", "auto", ds, tmp_path / "out")
    assert_clean_error(res, "accelerometer.txt")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["Good_Nexus5_NoDist_AR.h5"]
    assert "1 of 2 recording(s) imported" in res.stderr
