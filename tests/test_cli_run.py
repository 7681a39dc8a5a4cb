"""pdr-run and pdr-eval as a user runs them, on short simulated walks: outputs, batching, bad input."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

from cli_helpers import assert_clean_error, run_cli

from pdr_core.io.sequence import read_sequence, write_sequence
from pdr_core.sim import SimConfig, simulate_walk


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    d = tmp_path_factory.mktemp("walks")
    for i, (dur, pl) in enumerate([(40.0, "hand"), (30.0, "pocket")]):
        s, _ = simulate_walk(SimConfig(duration_s=dur, placement=pl, n_turns=2, n_stops=1, seed=i))
        s.name = f"walk{i}"
        write_sequence(s, d / f"walk{i}.h5")
    return d


def test_run_writes_all_outputs(walks, tmp_path):
    out = tmp_path / "out"
    res = run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", out, "--tum", "--plot")
    assert res.returncode == 0, res.stderr
    assert "| walk0 |" in res.stdout
    ate = float(res.stdout.split("| walk0 |")[1].split("|")[3])
    assert np.isfinite(ate)
    # the paper mode's summary too: the distance, the steps (the simulated walk's 1.8 steps/s), the heading's source
    m = re.search(r"walked (\d+) m in ([\d.]+) s, mean speed [\d.]+ m/s \| steps (\d+) at ([\d.]+) steps/s", res.stdout)
    assert m, res.stdout
    assert float(m.group(1)) > 5 and 50 < int(m.group(3)) < 80 and 1.5 < float(m.group(4)) < 2.1
    assert "heading from the gyro" in res.stdout and "the paper's pseudo-measurements" in res.stdout
    seq = read_sequence(walks / "walk0.h5")
    with h5py.File(out / "walk0.h5") as fh:
        t = fh["est/t"][()]
        p = fh["est/p_w"][()]
        assert fh.attrs["status"] == "ok"
        assert json.loads(fh.attrs["config"])["acc_mode"] == "linear"
        assert json.loads(fh.attrs["adapter"]) == {"adapter": "constant"}
        assert fh["est/P_diag"].shape == (len(t), 18)
        for k in ("p_inter_w", "v_w", "q_wi", "bg", "ba", "q_bi", "v_body", "noise_diag"):
            assert len(fh[f"est/{k}"]) == len(t)
    np.testing.assert_array_equal(t, seq.t_s[len(seq) - len(t) :])  # t on the recording's clock
    tum = np.loadtxt(out / "walk0.tum")
    assert tum.shape == (len(t), 8)
    np.testing.assert_allclose(tum[:, 0], t, atol=1e-9)
    np.testing.assert_allclose(tum[:, 1:4], p, atol=1e-8)
    assert np.allclose(np.linalg.norm(tum[:, 4:], axis=1), 1, atol=1e-6)
    assert np.loadtxt(out / "walk0.inter.tum").shape == (len(t), 8)
    assert (out / "walk0.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob("*.part"))
    # an existing output is kept unless --force
    before = (out / "walk0.h5").read_bytes()
    again = run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", out)
    assert_clean_error(again, "exists (use --force to overwrite)")
    assert (out / "walk0.h5").read_bytes() == before
    assert run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", out, "--force").returncode == 0


def test_compress_changes_only_the_size(walks, tmp_path):
    """--compress: the estimates gzipped (HDF5 filters), the same numbers, a smaller file."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", a).returncode == 0
    res = run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", b, "--compress")
    assert res.returncode == 0, res.stderr
    with h5py.File(a / "walk0.h5") as fa, h5py.File(b / "walk0.h5") as fb:
        for k in fa["est"]:
            np.testing.assert_array_equal(fb[f"est/{k}"][()], fa[f"est/{k}"][()], err_msg=k)
            if k != "t":
                assert fa[f"est/{k}"].compression is None and fb[f"est/{k}"].compression == "gzip", k
    assert (b / "walk0.h5").stat().st_size < 0.8 * (a / "walk0.h5").stat().st_size


def test_batch_equals_single(walks, tmp_path):
    both = run_cli("pdr-run", walks, "--no-model", "--out-dir", tmp_path / "both", "--acc-mode", "raw")
    one = run_cli("pdr-run", walks / "walk1.h5", "--no-model", "--out-dir", tmp_path / "one", "--acc-mode", "raw")
    assert both.returncode == 0 and one.returncode == 0, (both.stderr, one.stderr)
    with h5py.File(tmp_path / "both" / "walk1.h5") as a, h5py.File(tmp_path / "one" / "walk1.h5") as b:
        for k in ("p_w", "v_w", "P_diag"):
            np.testing.assert_allclose(a[f"est/{k}"][()], b[f"est/{k}"][()], rtol=0, atol=1e-12)


def test_device_init_runs_without_reference(walks, tmp_path):
    s = read_sequence(walks / "walk0.h5")
    s.gt = None
    write_sequence(s, tmp_path / "noref.h5")
    res = run_cli("pdr-run", tmp_path / "noref.h5", "--no-model", "--out-dir", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    with h5py.File(tmp_path / "o" / "noref.h5") as fh:
        assert json.loads(fh.attrs["init"])["method"] == "device"
        assert np.all(np.isfinite(fh["est/p_w"][()]))


def test_bad_inputs(walks, tmp_path):
    out = tmp_path / "out"
    (tmp_path / "text.h5").write_text("not hdf5")
    assert_clean_error(run_cli("pdr-run", tmp_path / "text.h5", "--no-model", "--out-dir", out), "text.h5: not an HDF5 file")
    bad = tmp_path / "nan.h5"
    bad.write_bytes((walks / "walk0.h5").read_bytes())
    with h5py.File(bad, "a") as fh:
        fh["imu/gyro"][100:200, 0] = np.nan  # 0.5 s: too long to repair
    assert_clean_error(run_cli("pdr-run", bad, "--no-model", "--out-dir", out), "nan.h5: /imu/gyro")
    short = tmp_path / "blip.h5"
    short.write_bytes((walks / "walk0.h5").read_bytes())
    with h5py.File(short, "a") as fh:
        fh["imu/gyro"][100, 0] = np.nan  # one sample: repaired and reported
    rep = run_cli("pdr-run", short, "--no-model", "--out-dir", tmp_path / "rep")
    assert rep.returncode == 0 and "notice" in rep.stderr and "blip.h5" in rep.stderr, rep.stderr
    assert_clean_error(run_cli("pdr-run", tmp_path / "missing.h5", "--out-dir", out), "missing.h5: no such file or folder")
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--model", tmp_path / "text.h5", "--out-dir", out), "text.h5: not a loadable ONNX model")
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--model", tmp_path / "text.h5", "--no-model", "--out-dir", out), "--model and --no-model exclude each other")
    assert not out.exists() or not any(out.iterdir())
    # one bad file among good ones: reported, the others processed, exit 2
    res = run_cli("pdr-run", walks / "walk0.h5", bad, walks / "walk1.h5", "--no-model", "--out-dir", out)
    assert_clean_error(res, "nan.h5")
    assert sorted(p.name for p in out.iterdir()) == ["walk0.h5", "walk1.h5"]


def test_bad_models(walks, tmp_path):
    onnx_models = pytest.importorskip("onnx_models")
    from pdr_core.model.adapter import contract_metadata

    rng = np.random.default_rng(0)
    W, b = rng.normal(size=(3, 4, 5)) * 0.1, np.zeros(3)
    md = contract_metadata("paper", 200.0, "linear", 5, np.zeros(6), np.ones(6))
    m4 = onnx_models.causal_conv_model(tmp_path / "four.onnx", W, b, md, channels=4)
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--model", m4, "--out-dir", tmp_path / "o"), "four.onnx: model input must have shape (batch, 6, time)")
    md100 = contract_metadata("paper", 100.0, "linear", 5, np.zeros(6), np.ones(6))
    m100 = onnx_models.causal_conv_model(tmp_path / "slow.onnx", rng.normal(size=(3, 6, 5)) * 0.1, b, md100)
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--model", m100, "--out-dir", tmp_path / "o"), "slow.onnx: model was trained at 100 Hz but the recording is at 200 Hz")
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_eval_tables(walks, tmp_path):
    res = run_cli("pdr-eval", walks, "--no-model")
    assert res.returncode == 0, res.stderr
    for label in ("IEKF", "Inter", "standing still", "PDR", "double integration"):
        assert f"| walk0 | {label} |" in res.stdout and f"| sim (2) | {label} |" in res.stdout
    js = run_cli("pdr-eval", walks, "--no-model", "--format", "json", "-o", tmp_path / "r.json")
    assert js.returncode == 0, js.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    still = [r for r in rep["recordings"] if r["method"] == "still" and r["recording"] == "walk0"][0]
    ndi = [r for r in rep["recordings"] if r["method"] == "ndi" and r["recording"] == "walk0"][0]
    assert still["dist_err"] == pytest.approx(-1.0)  # standing still travels no distance
    assert ndi["ate"] > 0 and np.isfinite(ndi["ate"])
    csv = run_cli("pdr-eval", walks, "--no-model", "--format", "csv")
    assert csv.stdout.splitlines()[0].startswith("recording,dataset,placement,method,ate,rte")
    # each run's verdict: in the JSON and CSV rows of the filter, and a list of the suspect ones under the tables
    iekf = [r for r in rep["recordings"] if r["method"] == "iekf" and r["recording"] == "walk0"][0]
    assert (iekf["quality"], iekf["quality_reasons"]) == ("ok", "") and "quality" not in still
    assert ",quality,quality_reasons," in csv.stdout.splitlines()[0]
    assert "verdict is suspect" not in res.stdout
    seq = read_sequence(walks / "walk0.h5")  # the same recording with a phone that never moves: no step at all
    rng = np.random.default_rng(0)
    n = len(seq)
    seq.gyro_rad_s = 0.002 * rng.standard_normal((n, 3))
    seq.acc_lin_m_s2 = 0.02 * rng.standard_normal((n, 3))
    seq.acc_m_s2 = seq.acc_lin_m_s2 + np.array([0.0, 0.0, 9.81])
    seq.q_device_wxyz = None
    seq.name = "still0"
    write_sequence(seq, tmp_path / "still0.h5")
    md = run_cli("pdr-eval", tmp_path / "still0.h5", "--no-model")
    assert md.returncode == 0, md.stderr
    assert "### Runs whose verdict is suspect (1 of 1)" in md.stdout and "- still0: no walking cadence" in md.stdout


def test_yaw_aiding_keys_in_the_paper_mode_give_a_notice(walks, tmp_path):
    """The yaw aiding is the velocity mode's: asked for with the paper mode, the run says it runs without it and
    its result equals the run without the keys."""
    cfg = tmp_path / "yaw.toml"
    cfg.write_text("yaw_aid_std_deg = 10.0\n")
    res = run_cli("pdr-run", walks / "walk1.h5", "--no-model", "--config", cfg, "--out-dir", tmp_path / "a")
    assert res.returncode == 0, res.stderr
    assert "yaw_aid_std_deg applies to the velocity mode only" in res.stderr
    plain = run_cli("pdr-run", walks / "walk1.h5", "--no-model", "--out-dir", tmp_path / "b")
    assert plain.returncode == 0 and "yaw_aid" not in plain.stderr
    with h5py.File(tmp_path / "a" / "walk1.h5") as fa, h5py.File(tmp_path / "b" / "walk1.h5") as fb:
        assert np.array_equal(fa["est/p_w"][()], fb["est/p_w"][()])
