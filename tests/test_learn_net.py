"""The adapter network and its export: causal, untrained = constant adapter, onnxruntime = torch."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from pdr_core.adapter import ConstantAdapter, OnnxAdapter  # noqa: E402
from pdr_core.config import FilterConfig  # noqa: E402
from pdr_learn.export import export_onnx  # noqa: E402
from pdr_learn.net import NoiseAdapterNet  # noqa: E402


def imu(B=2, T=3000, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(B, 6, T))
    x[:, 3:] *= 3.0
    return x


def test_receptive_field_and_causality():
    net = NoiseAdapterNet(head_init_std=0.5).eval()
    assert net.receptive_field == 23
    x = torch.as_tensor(imu(), dtype=torch.float32)
    with torch.no_grad():
        z = net(x)
        z2 = None
    assert z.shape == (2, 3000, 3) and float(z.abs().max()) <= 3.0
    x2 = x.clone()
    x2[:, :, 1000:] += 10.0
    with torch.no_grad():
        z2 = net(x2)
    assert torch.equal(z[:, :1000], z2[:, :1000])  # the past does not see the future
    assert not torch.allclose(z[:, 1000 : 1000 + 23], z2[:, 1000 : 1000 + 23])
    x3 = x.clone()
    x3[:, :, :977] = 0.0  # more than the receptive field before sample 1000 changes nothing at 1000
    with torch.no_grad():
        assert torch.allclose(net(x3)[:, 999:], z[:, 999:])


def test_untrained_model_is_the_constant_adapter(tmp_path):
    net = NoiseAdapterNet()
    export_onnx(net, tmp_path / "m.onnx", rate_hz=200.0, acc_input="linear")
    x = imu()
    g, a = np.swapaxes(x[:, :3], 1, 2), np.swapaxes(x[:, 3:], 1, 2)
    cfg = FilterConfig()
    n_model = OnnxAdapter(tmp_path / "m.onnx").noise_diag(g, a, None, cfg, rate_hz=200.0)
    n_const = ConstantAdapter().noise_diag(g, a, None, cfg)
    np.testing.assert_allclose(n_model, n_const, rtol=1e-6)


def test_onnxruntime_matches_torch(tmp_path):
    net = NoiseAdapterNet(head_init_std=0.3)
    net.set_normalisation(np.array([0.1, -0.2, 0.0, 0.3, 9.0, -1.0]), np.array([1.0, 0.5, 2.0, 3.0, 2.0, 1.5]))
    net.eval()
    path = export_onnx(net, tmp_path / "m.onnx", rate_hz=200.0, acc_input="linear", extra={"training": {"x": 1}})
    a = OnnxAdapter(path, chunk=1234)
    x = imu(T=5000)
    with torch.no_grad():
        zt = net(torch.as_tensor(x, dtype=torch.float32)).numpy()
    assert np.abs(a.z(x) - zt).max() < 1e-5
    md = a.contract.metadata
    assert md["receptive_field"] == "23" and md["acc_input"] == "linear" and md["mode"] == "paper"
    assert '"x": 1' in md["training"]
