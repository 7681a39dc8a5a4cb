"""The gyro bias taken from the phone's own orientation (velocity mode): found where it is large and steady, left at
zero where it is not significant, the same in the batch and the streamed runs, never in the paper mode."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from pdr_core.model.adapter import load_adapter
from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.pipeline.init import device_gyro_bias, initial_state, with_device_gyro_bias
from pdr_core.pipeline.run import run_sequences
from pdr_core.io.sequence import read_sequence, write_sequence
from pdr_core.sim import SimConfig, simulate_walk
from pdr_core.pipeline.stream import stream_run


def biased_walk(bias_rad_s: float, seed: int):
    return simulate_walk(SimConfig(duration_s=90.0, gyro_bias_init_rad_s=bias_rad_s, gyro_bias_walk_rad_s2_rthz=0.0, seed=seed))


def test_a_large_steady_bias_is_found_a_small_one_is_not():
    seq, truth = biased_walk(0.1, seed=1)
    est = device_gyro_bias(seq.gyro_rad_s, seq.q_device_wxyz, seq.t_s, seq.rate_hz)
    b_true = truth.gyro_bias_rad_s[0]
    assert np.linalg.norm(b_true) > np.radians(3.0)
    assert np.abs(est.bg_rad_s - b_true).max() < np.radians(0.15)  # the phone's yaw drift is the residual
    assert est.z.max() > 20 and est.n_blocks == 8
    ini = with_device_gyro_bias(initial_state(seq, "gt"), seq, 20.0)
    i = ini.index  # from the run's first sample on
    np.testing.assert_array_equal(ini.bg_rad_s, device_gyro_bias(seq.gyro_rad_s[i:], seq.q_device_wxyz[i:], seq.t_s[i:], 200.0).bg_rad_s)
    assert "from the phone's orientation" in ini.note
    # a calibrated gyro (the simulator's default 0.1 deg/s): the difference is the phone's own error, not used
    seq2, _ = biased_walk(0.002, seed=2)
    est2 = device_gyro_bias(seq2.gyro_rad_s, seq2.q_device_wxyz, seq2.t_s, seq2.rate_hz)
    assert est2.z.max() < 10
    ini2 = with_device_gyro_bias(initial_state(seq2, "gt"), seq2, 20.0)
    assert not np.any(ini2.bg_rad_s) and "not significant" in ini2.note
    # inf (the paper mode), no phone orientation, or too short a recording: nothing
    never = with_device_gyro_bias(initial_state(seq, "gt"), seq, float("inf"))
    assert not np.any(never.bg_rad_s) and never.note == initial_state(seq, "gt").note
    n = int(25.0 * 200)  # 25 s: fewer than three 10-s blocks
    assert device_gyro_bias(seq.gyro_rad_s[:n], seq.q_device_wxyz[:n], seq.t_s[:n], 200.0) is None
    with pytest.raises(ValueError, match="device_gyro_bias_min_z"):
        FilterConfig(device_gyro_bias_min_z=0.0)


def test_the_velocity_mode_starts_from_it_batch_and_stream_alike(tmp_path):
    pytest.importorskip("torch", reason="the velocity model is built with torch")
    import torch

    from pdr_learn.export import export_velocity_onnx
    from pdr_learn.velocity_net import VelocityNet

    seq, truth = biased_walk(0.1, seed=1)
    rec = tmp_path / "walk.h5"
    write_sequence(seq, rec)
    torch.manual_seed(0)
    net = VelocityNet(mean=np.zeros(6), std=np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0]))
    export_velocity_onnx(net, tmp_path / "v.onnx", rate_hz=200.0, update_every=20)
    adapter = load_adapter(tmp_path / "v.onnx")
    cfg = mode_defaults("velocity")
    ref = run_sequences([read_sequence(rec)], adapter, cfg, init_mode="gt")[0]
    b0 = ref.init.bg_rad_s
    assert np.abs(b0 - truth.gyro_bias_rad_s[0]).max() < np.radians(0.15)
    np.testing.assert_allclose(ref.est["bg"][0], b0, atol=1e-12)  # row 0: the initial state
    # the same without the estimate, on the gyro with it subtracted: the filter sees the same numbers
    seq_c = read_sequence(rec)
    seq_c.gyro_rad_s = seq_c.gyro_rad_s - b0
    plain = run_sequences([seq_c], adapter, cfg.replace(device_gyro_bias_min_z=float("inf")), init_mode="gt")[0]
    np.testing.assert_allclose(plain.est["p_w"], ref.est["p_w"], atol=1e-8)
    np.testing.assert_allclose(plain.est["bg"] + b0, ref.est["bg"], atol=1e-10)
    res = stream_run(rec, adapter, cfg, tmp_path / "out.h5", init_mode="gt", piece_s=7.0)
    np.testing.assert_array_equal(res.init.bg_rad_s, b0)
    with h5py.File(tmp_path / "out.h5") as f:
        np.testing.assert_allclose(f["est/p_w"][()], ref.est["p_w"], atol=1e-9)
        assert json.loads(f.attrs["init"])["bg_rad_s"] == [float(x) for x in b0]
    # the paper mode keeps its zero biases
    paper = run_sequences([read_sequence(rec)], load_adapter(None), FilterConfig(), init_mode="gt")[0]
    assert not np.any(paper.init.bg_rad_s) and not np.any(paper.est["bg"][0])


def test_velocity_training_takes_out_the_bias_the_runtime_uses():
    """Training sees the gyro the runtime feeds its network: the significant bias of the phone's orientation
    taken out (the same numbers as the run's initial bias), a calibrated gyro and the paper mode left as they are."""
    pytest.importorskip("torch", reason="velocity training is torch")
    from pdr_core.pipeline.init import significant_device_gyro_bias
    from pdr_learn.examples import gyro_bias_removed

    seq, truth = biased_walk(0.1, seed=1)
    cfg = mode_defaults("velocity")
    out = gyro_bias_removed(seq, cfg, echo=lambda m: None)
    b = significant_device_gyro_bias(seq, cfg.device_gyro_bias_min_z)
    np.testing.assert_array_equal(b, device_gyro_bias(seq.gyro_rad_s, seq.q_device_wxyz, seq.t_s, 200.0).bg_rad_s)
    np.testing.assert_allclose(seq.gyro_rad_s - out.gyro_rad_s, np.broadcast_to(b, seq.gyro_rad_s.shape), atol=1e-15)
    # what remains of the true bias is the small part the phone's orientation cannot explain
    assert np.abs(np.median(out.gyro_rad_s - (seq.gyro_rad_s - truth.gyro_bias_rad_s), axis=0)).max() < np.radians(0.15)
    seq2, _ = biased_walk(0.002, seed=2)
    assert gyro_bias_removed(seq2, cfg, echo=lambda m: None) is seq2
    assert gyro_bias_removed(seq, FilterConfig(), echo=lambda m: None) is seq
