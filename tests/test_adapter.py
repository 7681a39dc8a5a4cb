"""The runtime noise adapter: contract checks, chunking, numbers against a NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnx")

from onnx_models import causal_conv_model, reference_z  # noqa: E402

from pdr_core.model.adapter import ConstantAdapter, OnnxAdapter, contract_metadata  # noqa: E402
from pdr_core.config import FilterConfig  # noqa: E402
from pdr_core.errors import InputError  # noqa: E402

RF = 5


@pytest.fixture()
def model(tmp_path):
    rng = np.random.default_rng(3)
    W = rng.normal(scale=0.2, size=(3, 6, RF))
    b = rng.normal(scale=0.1, size=3)
    md = contract_metadata("paper", 200.0, "linear", RF, np.zeros(6), np.ones(6))
    path = causal_conv_model(tmp_path / "m.onnx", W, b, md)
    return path, W, b


def imu(B=2, N=1000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(B, N, 3)), rng.normal(size=(B, N, 3)) * 2


def test_matches_numpy_reference_and_chunks(model):
    path, W, b = model
    gyro, acc = imu()
    cfg = FilterConfig()
    x = np.swapaxes(np.concatenate([gyro, acc], -1), 1, 2)
    z_ref = reference_z(x, W, b)
    a = OnnxAdapter(path)
    n = a.noise_diag(gyro, acc, None, cfg, rate_hz=200.0)
    np.testing.assert_allclose(n, cfg.N0 * 10**z_ref, rtol=2e-5)
    chunked = OnnxAdapter(path, chunk=97).noise_diag(gyro, acc, None, cfg, rate_hz=200.0)
    np.testing.assert_allclose(chunked, n, rtol=1e-6)


def test_one_intra_op_thread_by_default_and_the_same_numbers_with_more(model):
    """onnxruntime runs on one intra-op thread unless told (its spinning pool competed with the filter beside it:
    benchmarks/README.md, "onnxruntime's threads"); two threads or its own default give the same numbers."""
    path, _, _ = model
    gyro, acc = imu(B=3, N=3000, seed=4)
    cfg = FilterConfig()
    one = OnnxAdapter(path)
    assert one.session.get_session_options().intra_op_num_threads == 1
    n1 = one.noise_diag(gyro, acc, None, cfg, rate_hz=200.0)
    for threads in (2, None):
        other = OnnxAdapter(path, threads=threads)
        assert other.session.get_session_options().intra_op_num_threads == (2 if threads else 0)
        np.testing.assert_allclose(other.noise_diag(gyro, acc, None, cfg, rate_hz=200.0), n1, rtol=1e-6, atol=0)


def test_constant_adapter():
    gyro, acc = imu()
    n = ConstantAdapter().noise_diag(gyro, acc, None, FilterConfig())
    assert n.shape == (2, 1000, 3)
    np.testing.assert_array_equal(n[1, 7], [3.0, 2.0, 0.2])


def test_rate_mismatch(model):
    a = OnnxAdapter(model[0])
    gyro, acc = imu()
    with pytest.raises(InputError, match="trained at 200 Hz but the recording is at 100 Hz"):
        a.noise_diag(gyro, acc, None, FilterConfig(), rate_hz=100.0)


def test_bad_models(tmp_path, model):
    _, W, b = model
    (tmp_path / "junk.onnx").write_bytes(b"\x00\x01junk")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        OnnxAdapter(tmp_path / "junk.onnx")
    with pytest.raises(InputError, match="no such model file"):
        OnnxAdapter(tmp_path / "none.onnx")
    md = contract_metadata("paper", 200.0, "linear", RF, np.zeros(6), np.ones(6))
    del md["receptive_field"]
    p = causal_conv_model(tmp_path / "nometa.onnx", W, b, md)
    with pytest.raises(InputError, match="lacks 'receptive_field'"):
        OnnxAdapter(p)
    md = contract_metadata("paper", 200.0, "linear", RF, np.zeros(6), np.ones(6))
    p = causal_conv_model(tmp_path / "name.onnx", W, b, md, input_name="x")
    with pytest.raises(InputError, match="one input named 'imu'"):
        OnnxAdapter(p)
    p = causal_conv_model(tmp_path / "ch.onnx", W[:, :4], b, md, channels=4)
    with pytest.raises(InputError, match=r"shape \(batch, 6, time\)"):
        OnnxAdapter(p)
    md2 = dict(md, mode="telepathy")
    p = causal_conv_model(tmp_path / "mode.onnx", W, b, md2)
    with pytest.raises(InputError, match="mode 'telepathy' is not supported"):
        OnnxAdapter(p)
