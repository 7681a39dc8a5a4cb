"""The adapter network and its export: causal, untrained = constant adapter, onnxruntime = torch."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from pdr_core.model.adapter import ConstantAdapter, OnnxAdapter  # noqa: E402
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


def test_invariant_inputs_do_not_depend_on_how_the_phone_is_held(tmp_path):
    """inputs = "invariant": any rotation of the phone frame (the same for gyro and acceleration at every sample)
    leaves z unchanged; onnxruntime agrees with torch; the plain model does depend on it."""
    from pdr_core.filter.lie import so3_exp

    net = NoiseAdapterNet(head_init_std=0.3, inputs="invariant").double().eval()
    net.set_normalisation(np.array([1.0, 9.0, 0.1, 0.8]), np.array([0.8, 2.0, 0.5, 0.6]))
    x = imu(T=2000)
    x[:, 5] += 9.8
    R = so3_exp(np.array([0.7, -1.9, 2.4]))
    xr = x.copy()
    xr[:, :3] = np.einsum("ij,bjt->bit", R, x[:, :3])
    xr[:, 3:] = np.einsum("ij,bjt->bit", R, x[:, 3:])
    with torch.no_grad():
        z, zr = net(torch.as_tensor(x)).numpy(), net(torch.as_tensor(xr)).numpy()
    assert np.abs(z).max() > 0.1
    assert np.abs(z - zr).max() < 1e-9
    plain = NoiseAdapterNet(head_init_std=0.3).double().eval()
    with torch.no_grad():
        assert np.abs(plain(torch.as_tensor(x)).numpy() - plain(torch.as_tensor(xr)).numpy()).max() > 1e-2
    path = export_onnx(net, tmp_path / "inv.onnx", rate_hz=200.0, acc_input="raw")
    with torch.no_grad():
        zt = net.float()(torch.as_tensor(x, dtype=torch.float32)).numpy()
    assert np.abs(OnnxAdapter(path).z(x) - zt).max() < 1e-5
    with pytest.raises(ValueError, match="inputs"):
        NoiseAdapterNet(inputs="axes")
