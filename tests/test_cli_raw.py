"""pdr-run and pdr-eval on raw recordings: any file or folder that an importer recognises is imported in memory and
tracked, with the same numbers as the import-then-run path; what no importer recognises gets one error line."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from cli_helpers import assert_clean_error, run_cli

XYZ10_FILE = "xyz10-indoor/data/site1/B1/path_data_files/5dda14979191710006b5720e.txt"


def test_raw_file_runs_like_its_imported_sequence(raw_data_dir, tmp_path):
    raw = raw_data_dir / XYZ10_FILE
    if not raw.exists():
        pytest.skip(f"{raw} not in the development data")
    direct = run_cli("pdr-run", raw, "--out-dir", tmp_path / "direct", "--no-model")
    assert direct.returncode == 0, direct.stderr
    imp = run_cli("pdr-import", "xyz10", raw, tmp_path / "seq.h5")
    assert imp.returncode == 0, imp.stderr
    staged = run_cli("pdr-run", tmp_path / "seq.h5", "--out-dir", tmp_path / "staged", "--no-model")
    assert staged.returncode == 0, staged.stderr
    name = "xyz10_site1_B1_5dda14979191710006b5720e"
    with h5py.File(tmp_path / "direct" / f"{name}.h5") as a, h5py.File(tmp_path / "staged" / "seq.h5") as b:
        np.testing.assert_array_equal(a["est/p_w"][()], b["est/p_w"][()])
        assert a.attrs["input"].endswith(".txt")
    assert f"| {name} |" in direct.stdout and "waypoints" in direct.stdout


def test_folder_of_nothing_known_is_one_error_line(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("hello\n")
    res = run_cli("pdr-run", tmp_path / "junk", "--out-dir", tmp_path / "o", "--no-model")
    assert_clean_error(res, "holds no .h5 sequence file and no raw recording of a known format")
    res = run_cli("pdr-run", tmp_path / "junk" / "notes.txt", "--out-dir", tmp_path / "o", "--no-model")
    assert_clean_error(res, "notes.txt")
    assert not any((tmp_path / "o").glob("*.h5"))


def test_raw_indoor_location_file_reports_on_its_floor_plan(raw_data_dir, tmp_path):

    pytest.importorskip("plotly")
    raw = raw_data_dir / XYZ10_FILE
    if not raw.exists():
        pytest.skip(f"{raw} not in the development data")
    import json

    width_m = json.loads((raw.parents[1] / "floor_info.json").read_text())["map_info"]["width"]
    plan = f'"images":[{{"layer":"below","opacity":0.9,"sizex":{width_m!r}'  # the plan under the track, at its size
    res = run_cli("pdr-run", raw, "--out-dir", tmp_path / "o", "--no-model", "--report")
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "o" / "xyz10_site1_B1_5dda14979191710006b5720e.html").read_text()
    assert plan in page
    # a sequence file does not know where its dataset lies: the plan comes with --floor-plans
    imp = run_cli("pdr-import", "xyz10", raw, tmp_path / "seq.h5")
    assert imp.returncode == 0, imp.stderr
    res = run_cli("pdr-run", tmp_path / "seq.h5", "--out-dir", tmp_path / "s", "--no-model", "--report")
    assert res.returncode == 0 and plan not in (tmp_path / "s" / "seq.html").read_text()
    res = run_cli("pdr-run", tmp_path / "seq.h5", "--out-dir", tmp_path / "r", "--no-model", "--report", "--floor-plans", raw_data_dir / "xyz10-indoor")
    assert res.returncode == 0 and plan in (tmp_path / "r" / "seq.html").read_text()
