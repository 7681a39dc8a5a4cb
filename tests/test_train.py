"""pdr-train: a short run end to end, repeatability and resume, skipped non-finite batches, bad input."""

from __future__ import annotations

import csv

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cli_helpers import assert_clean_error, run_cli  # noqa: E402

from pdr_core.model.adapter import OnnxAdapter  # noqa: E402
from pdr_core.config import FilterConfig  # noqa: E402
from pdr_core.io.sequence import write_sequence  # noqa: E402
from pdr_core.sim import SimConfig, simulate_walk  # noqa: E402
from pdr_learn import data as D  # noqa: E402
from pdr_learn import train as T  # noqa: E402
from pdr_learn.net import NoiseAdapterNet  # noqa: E402

pytestmark = pytest.mark.slow  # trainings, browsers or long filter runs: make test-fast leaves this module out

TOML = """
[train]
window = 300
batch = 2
epochs = 3
steps_per_epoch = 2
val_window = 400
max_minutes = 10
seed = 3
threads = 1
lr = 1e-3
lr_min = 1e-3  # a constant rate: a run stopped early and resumed must equal one run
"""


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("train_data")
    for i, pl in enumerate(["hand", "pocket", "swinging"]):
        s, _ = simulate_walk(SimConfig(duration_s=20.0, placement=pl, n_turns=1, n_stops=0, seed=10 + i, rest_start_s=0.5))
        s.name = f"sim_{pl}"
        write_sequence(s, d / f"sim_{pl}.h5")
    (d / "train.toml").write_text(TOML)
    return d


def test_train_end_to_end_and_resume(data_dir, tmp_path):
    out = tmp_path / "full.onnx"
    res = run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", out, "--config", data_dir / "train.toml", "--val", "sim_pocket")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| sim_pocket |" in res.stdout and "validating on 1: sim_pocket" in res.stderr
    a = OnnxAdapter(out)
    assert a.contract.mode == "paper" and a.contract.receptive_field == 23
    assert '"validation"' in a.contract.metadata["training"]
    rows = list(csv.DictReader(open(out.with_suffix(".csv"))))
    assert [r["epoch"] for r in rows] == ["-1", "0", "1", "2"]
    assert all(np.isfinite(float(r["train_loss"])) for r in rows[1:])
    # the same run in two halves (stop after 2 epochs, resume to 3) gives the same model
    half = tmp_path / "half.onnx"
    r1 = run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", half, "--config", data_dir / "train.toml", "--val", "sim_pocket", "--epochs", "2")
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", half, "--config", data_dir / "train.toml", "--val", "sim_pocket", "--resume", half.with_suffix(".ckpt"))
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "resumed from" in r2.stderr
    x = np.random.default_rng(0).normal(size=(1, 6, 500))
    np.testing.assert_allclose(OnnxAdapter(half).z(x), a.z(x), atol=1e-6)


def test_normalisation_from_the_training_recordings_or_none(data_dir, tmp_path):
    """The exported model carries the training recordings' per-channel mean and std, or 0 and 1 with
    ``normalise = false``; the invariant inputs have four channels."""
    import json

    for extra, n_ch in (("", 6), ('inputs = "invariant"\nacc_input = "raw"\n', 4), ("normalise = false\n", 6)):
        cfg = tmp_path / "c.toml"
        cfg.write_text(TOML.replace("[train]\n", "[train]\n" + extra).replace("epochs = 3", "epochs = 1"))
        out = tmp_path / "n.onnx"
        res = run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", out, "--config", cfg, "--val", "sim_pocket", "--force")
        assert res.returncode == 0, res.stderr[-3000:]
        norm = json.loads(OnnxAdapter(out).contract.metadata["normalisation"])
        assert len(norm["mean"]) == n_ch
        if "normalise = false" in extra:
            assert norm["mean"] == [0.0] * 6 and norm["std"] == [1.0] * 6
        else:
            assert max(norm["std"]) > 0.5 and norm["std"] != [1.0] * n_ch


def test_non_finite_batch_is_skipped_and_weights_untouched(data_dir):
    cfg = FilterConfig()
    tcfg = T.TrainConfig(window=200, batch=2)
    recs = D.load_recordings([data_dir], cfg, "linear")
    net = NoiseAdapterNet(head_init_std=0.1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    rng = np.random.default_rng(0)
    b = D.batch_arrays([D.random_window(recs[0], 200, 22, rng) for _ in range(2)], 1 / 200, "linear")
    before = [p.detach().clone() for p in net.parameters()]
    bad = dict(b, target=b["target"].copy())
    bad["target"][0, 50, 0] = np.nan
    bad["mask"] = b["mask"].copy()
    bad["mask"][0, 50] = True
    assert np.isnan(T.train_step(net, opt, bad, cfg, tcfg, 22))
    assert all(torch.equal(p, q) for p, q in zip(net.parameters(), before))
    assert np.isfinite(T.train_step(net, opt, b, cfg, tcfg, 22))
    assert not all(torch.equal(p, q) for p, q in zip(net.parameters(), before))


def test_bad_input(data_dir, tmp_path):
    cfgf = data_dir / "train.toml"
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", tmp_path / "none", "--out", tmp_path / "m.onnx", "--config", cfgf), "none: no such file or folder")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", tmp_path / "m.txt", "--config", cfgf), "must end in .onnx")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", tmp_path / "m.onnx", "--config", cfgf, "--val", "nothing*"), "no recording matches the validation patterns")
    (tmp_path / "exists.onnx").write_bytes(b"x")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", tmp_path / "exists.onnx", "--config", cfgf), "exists (use --force to overwrite)")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nwindoww = 3\n")
    assert_clean_error(run_cli("pdr-train", "--mode", "paper", "--data", data_dir, "--out", tmp_path / "m.onnx", "--config", bad), "unknown configuration key(s): windoww")
    assert not (tmp_path / "m.onnx").exists()
