"""The velocity mode in torch: the replica's measurement against the NumPy filter (float64, both acceleration
modes), gradients of a position loss with respect to the network's measurements by finite differences, and the
network's yaw equivariance after training is not assumed: only its output bounds and the training loop."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pdr_core.config import FilterConfig, mode_defaults  # noqa: E402
from pdr_core.filter.loop import run_filter as np_run  # noqa: E402
from pdr_core.model.velocity import LearnedVelocity as NpLV  # noqa: E402
from pdr_core.model.velocity import VAR_MAX_M2_S2, VAR_MIN_M2_S2, dense_noise, recording_windows  # noqa: E402
from pdr_learn import filter as tf  # noqa: E402
from tests.test_fastfilter import walks  # noqa: E402

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(mode, n=2200, seed=0):
    gyro, acc, t, s0 = walks(["hand", "swinging"], mode)
    _, acc_raw, _, _ = walks(["hand", "swinging"], "raw")
    gyro, acc, acc_raw, t = gyro[:, :n], acc[:, :n], acc_raw[:, :n], t[:n]
    B = gyro.shape[0]
    rw = [recording_windows(gyro[b], acc_raw[b], 200.0, 400, 20) for b in range(B)]
    ends = rw[0][0]
    rng = np.random.default_rng(seed)
    y = np.concatenate([rng.normal(0, 1, (B, len(ends), 2)), np.zeros((B, len(ends), 1))], -1)
    noise_e = 10 ** rng.uniform(-2, 0, (B, len(ends), 3))
    return gyro, acc, t, s0, ends, y, np.stack([r[2] for r in rw]), noise_e


def _onnx_matches_torch(net, x, path) -> None:
    """The exported ``net`` run by onnxruntime on ``x`` (float32) gives torch's numbers (1e-5)."""
    from pdr_core.model.adapter import load_adapter
    from pdr_learn.export import export_velocity_onnx

    with torch.no_grad():
        out = net(x)
    ad = load_adapter(export_velocity_onnx(net, path, rate_hz=200.0, update_every=20))
    got = ad.session.run(None, {ad.session.get_inputs()[0].name: x.numpy()})[0]
    np.testing.assert_allclose(got, out.numpy(), atol=1e-5)


@pytest.mark.parametrize("mode", ["linear", "raw"])
def test_replica_matches_numpy(mode):
    cfg = FilterConfig(acc_mode=mode)
    gyro, acc, t, s0, ends, y, R_il, noise_e = _inputs(mode)
    B, N = gyro.shape[:2]
    nd = dense_noise(N, ends, noise_e, cfg.N0)
    P0 = np.broadcast_to(cfg.P0, (B, 18, 18)).copy()
    ref = np_run(gyro, acc, t, nd, s0, P0, cfg, model=NpLV(ends, y, R_il))
    T = lambda x: torch.as_tensor(np.asarray(x), dtype=F64)  # noqa: E731
    out = tf.run_filter(T(gyro), T(acc), t, T(nd), tf.State(*(T(x) for x in s0)), T(P0), cfg, model=tf.LearnedVelocity(ends, T(y), T(R_il)))
    for name in ("p_w", "v_w", "q_wi_wxyz", "bg", "ba", "P_diag"):
        a, b = getattr(ref, name), getattr(out, name).numpy()
        err = np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a)))
        assert err < 1e-9, (name, err)
    assert np.array_equal(np.isnan(ref.y_meas), np.isnan(out.y_meas.numpy()))


def test_gradient_of_the_measurements_by_finite_differences():
    cfg = mode_defaults("velocity")
    gyro, acc, t, s0, ends, y, R_il, noise_e = _inputs("raw", n=500, seed=1)
    B, N = gyro.shape[:2]
    T = lambda x: torch.as_tensor(np.asarray(x), dtype=F64)  # noqa: E731
    P0 = T(np.broadcast_to(cfg.P0, (B, 18, 18)))
    state0 = tf.State(*(T(x) for x in s0))
    ends_t = torch.as_tensor(ends)

    def loss(y_l, var):
        noise = T(np.broadcast_to(cfg.N0, (B, N, 3))).clone()
        noise = noise.index_put((slice(None), ends_t), torch.cat([var, noise[:, ends_t, 2:]], dim=-1)) if False else torch.cat(
            [noise[:, : ends[0]], *[torch.cat([torch.cat([var[:, e : e + 1], noise[:, n : n + 1, 2:]], -1), noise[:, n + 1 : (ends[e + 1] if e + 1 < len(ends) else N)]], 1) for e, n in enumerate(ends)]], 1
        )
        out = tf.run_filter(T(gyro), T(acc), t, noise, state0, P0, cfg, model=tf.LearnedVelocity(ends, y_l, T(R_il)), outputs="train")
        return (out.p_w[:, -1, :2] ** 2).sum()

    y_l = T(y).requires_grad_(True)
    var = T(noise_e[..., :2]).requires_grad_(True)
    L = loss(y_l, var)
    gy, gv = torch.autograd.grad(L, (y_l, var))
    rng = np.random.default_rng(2)
    for _ in range(4):
        b, e, c = int(rng.integers(B)), int(rng.integers(len(ends))), int(rng.integers(2))
        for g, x, which in ((gy, y_l, "y"), (gv, var, "var")):
            h = 1e-6 * max(1.0, abs(float(x[b, e, c])))
            xp, xm = x.detach().clone(), x.detach().clone()
            xp[b, e, c] += h
            xm[b, e, c] -= h
            args_p = (xp, var.detach()) if which == "y" else (y_l.detach(), xp)
            args_m = (xm, var.detach()) if which == "y" else (y_l.detach(), xm)
            fd = (float(loss(*args_p)) - float(loss(*args_m))) / (2 * h)
            assert abs(fd - float(g[b, e, c])) <= 1e-5 * max(1.0, abs(fd)), (which, b, e, c, fd, float(g[b, e, c]))


def test_network_output_bounds_and_yaw_of_the_untrained_head():
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(0)
    net = VelocityNet().eval()
    with torch.no_grad():
        net.head.weight.normal_(std=10.0)
        out = net(torch.randn(64, 6, 400) * 5)
    assert out.shape == (64, 5)
    assert float(out[:, 2:4].min()) >= VAR_MIN_M2_S2 * (1 - 1e-6) and float(out[:, 2:4].max()) <= VAR_MAX_M2_S2 * (1 + 1e-6)
    assert float(out[:, 4].abs().max()) <= 3.0


@pytest.mark.slow
def test_pdr_train_velocity_mode(tmp_path):
    """pdr-train --mode velocity on simulated walks: a velocity model the runtime loads, a fine-tuning pass
    through the filter, the validation table, and the CSV log."""
    from pdr_core.model.adapter import load_adapter
    from pdr_core.io.sequence import write_sequence
    from pdr_core.sim import SimConfig, simulate_walk
    from tests.cli_helpers import run_cli

    data = tmp_path / "data"
    for k, placement in enumerate(("hand", "pocket", "swinging")):
        seq, _ = simulate_walk(SimConfig(duration_s=30.0, n_turns=1, n_stops=0, placement=placement, seed=10 + k))
        seq.name = f"sim_{placement}"
        write_sequence(seq, data / f"sim_{placement}.h5")
    cfg = tmp_path / "train.toml"
    cfg.write_text("[velocity]\nepochs = 2\nft_minutes = 0.05\nft_window_s = 3.0\nft_batch_size = 2\n")
    out = tmp_path / "v.onnx"
    res = run_cli("pdr-train", "--mode", "velocity", "--data", data, "--out", out, "--config", cfg, "--val", "sim_swinging")
    assert res.returncode == 0, res.stderr
    assert load_adapter(out).mode == "velocity"
    assert "| sim_swinging |" in res.stdout
    log = (tmp_path / "v.csv").read_text().splitlines()
    assert log[0].startswith("epoch,") and len(log) == 4 and log[-1].startswith("fine-tuning")


def test_augmentation_turns_window_and_target_together():
    """Yaw augmentation rotates the horizontal channels and the target by one angle per window; tilt rotates the
    window only, about a horizontal axis by a small angle; bias and noise are as configured."""
    from pdr_learn.velocity_train import VelocityTrainConfig, _augment

    rng = np.random.default_rng(0)
    x = rng.normal(size=(32, 6, 400)).astype(np.float32)
    y = rng.normal(size=(32, 2)).astype(np.float32)
    quiet = VelocityTrainConfig(gyro_bias_std_rad_s=0.0, acc_noise_std_m_s2=0.0, tilt_std_rad=0.0, acc_scale_range=(1.0, 1.0))
    xa, ya = _augment(x, y, quiet, np.random.default_rng(1))
    th_y = np.arctan2(ya[:, 1], ya[:, 0]) - np.arctan2(y[:, 1], y[:, 0])
    for c in (0, 3):
        th_x = np.arctan2(xa[:, c + 1, 0], xa[:, c, 0]) - np.arctan2(x[:, c + 1, 0], x[:, c, 0])
        np.testing.assert_allclose(np.cos(th_x - th_y), 1.0, atol=1e-5)
        np.testing.assert_allclose(xa[:, c + 2], x[:, c + 2], atol=1e-6)  # vertical untouched by yaw
    np.testing.assert_allclose(np.hypot(ya[:, 0], ya[:, 1]), np.hypot(y[:, 0], y[:, 1]), rtol=1e-5)
    tilted = VelocityTrainConfig(gyro_bias_std_rad_s=0.0, acc_noise_std_m_s2=0.0, tilt_std_rad=0.03, acc_scale_range=(1.0, 1.0))
    xt, _ = _augment(x, y, tilted, np.random.default_rng(1))
    norm = lambda a: np.linalg.norm(a.reshape(32, 2, 3, 400), axis=2)  # noqa: E731
    np.testing.assert_allclose(norm(xt), norm(x), rtol=1e-4)  # rotations keep each vector's length
    assert 0 < np.max(np.abs(xt[:, 2] - xa[:, 2])) < 0.5  # and move the vertical a little


def test_acceleration_scale_augmentation():
    """acc_scale_range scales each window's acceleration channels by one factor in the range (gyro and target
    untouched); (1, 1) is off; a reversed range is refused."""
    from pdr_learn.velocity_train import VelocityTrainConfig, _augment

    rng = np.random.default_rng(0)
    x = rng.normal(size=(64, 6, 400)).astype(np.float32)
    y = rng.normal(size=(64, 2)).astype(np.float32)
    base = dict(gyro_bias_std_rad_s=0.0, acc_noise_std_m_s2=0.0)
    x0, y0 = _augment(x, y, VelocityTrainConfig(acc_scale_range=(1.0, 1.0), **base), np.random.default_rng(1))
    x1, y1 = _augment(x, y, VelocityTrainConfig(acc_scale_range=(0.7, 1.4), **base), np.random.default_rng(1))
    np.testing.assert_allclose(y1, y0)
    np.testing.assert_allclose(x1[:, :3], x0[:, :3])
    ratio = np.linalg.norm(x1[:, 3:], axis=(1, 2)) / np.linalg.norm(x0[:, 3:], axis=(1, 2))
    assert 0.7 - 1e-5 <= ratio.min() and ratio.max() <= 1.4 + 1e-5 and ratio.max() - ratio.min() > 0.3
    np.testing.assert_allclose(x1[:, 3:], x0[:, 3:] * ratio[:, None, None], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="acc_scale_range"):
        VelocityTrainConfig(acc_scale_range=(1.4, 0.7))


def test_polar_head_gives_speed_times_unit_direction(tmp_path):
    """head = "polar": |v| is the softplus of the speed logit whatever the direction logits' length, the direction
    is theirs, the variances and z_up are the Cartesian head's; onnxruntime gives the same numbers as torch."""
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(1)
    net = VelocityNet(head="polar", mean=np.zeros(6), std=np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])).eval()
    with torch.no_grad():
        net.head.weight.normal_(std=0.3)
        x = torch.randn(16, 6, 400)
        out = net(x)
        f = net.features(net.normalise(x))
        o = net.head(torch.cat([f.mean(dim=-1), f[:, :, -1]], dim=-1))
    speed = torch.nn.functional.softplus(o[:, 5])
    np.testing.assert_allclose(out[:, :2].norm(dim=-1).numpy(), speed.numpy(), rtol=1e-6)
    cos = (out[:, :2] * o[:, :2]).sum(-1) / (out[:, :2].norm(dim=-1) * o[:, :2].norm(dim=-1))
    np.testing.assert_allclose(cos.numpy(), 1.0, atol=1e-6)
    assert out.shape == (16, 5) and float(out[:, 4].abs().max()) <= 3.0
    _onnx_matches_torch(net, x, tmp_path / "polar.onnx")
    with pytest.raises(ValueError, match="head"):
        VelocityNet(head="spherical")


def test_shape_channels_separate_the_amplitude(tmp_path):
    """acc_channels = "shape": the acceleration channels do not change when the acceleration is scaled (only the
    log-RMS channel does, by the log of the factor), they turn with a yaw of the window, and onnxruntime gives the
    numbers of torch."""
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(2)
    net = VelocityNet(acc_channels="shape", mean=np.zeros(6), std=np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])).eval()
    x = torch.randn(8, 6, 400, dtype=torch.float64)
    x2 = x.clone()
    x2[:, 3:] *= 2.5
    a, b = net.inputs(x), net.inputs(x2)
    assert a.shape == (8, 7, 400)
    torch.testing.assert_close(a[:, :6], b[:, :6], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(b[:, 6] - a[:, 6], torch.full_like(a[:, 6], np.log(2.5)), rtol=0, atol=1e-4)
    c, s = np.cos(0.7), np.sin(0.7)
    xr = x.clone()
    for i, j in ((0, 1), (3, 4)):
        xr[:, i], xr[:, j] = c * x[:, i] - s * x[:, j], s * x[:, i] + c * x[:, j]
    r = net.inputs(xr)
    torch.testing.assert_close(r[:, 3], c * a[:, 3] - s * a[:, 4])
    torch.testing.assert_close(r[:, 6], a[:, 6])
    with torch.no_grad():
        net.head.weight.normal_(std=0.3)
    _onnx_matches_torch(net, x.float(), tmp_path / "shape.onnx")
    with pytest.raises(ValueError, match="acc_channels"):
        VelocityNet(acc_channels="relative")


def test_beta_nll_weights_by_the_variance_held_constant():
    """nll_beta = 0 is the plain Gaussian likelihood; nll_beta = 1 gives the mean the gradient of a squared error
    (half the squared difference) whatever the variance, and the variance the plain likelihood's gradient times the
    variance; outside [0, 1] is refused."""
    from pdr_learn.velocity_train import VelocityTrainConfig, nll_loss

    rng = np.random.default_rng(0)
    target = torch.tensor(rng.normal(size=(16, 2)))
    mean = torch.tensor(rng.normal(size=(16, 2)), requires_grad=True)
    var = torch.tensor(10 ** rng.uniform(-2, 0, (16, 2)), requires_grad=True)
    out = lambda: torch.cat([mean, var, torch.zeros(16, 1, dtype=F64)], -1)  # noqa: E731
    plain = float(0.5 * ((mean - target) ** 2 / var + torch.log(var)).sum(-1).mean())
    assert float(nll_loss(out(), target)) == pytest.approx(plain, rel=1e-12)
    g_mean0, g_var0 = torch.autograd.grad(nll_loss(out(), target), (mean, var))
    g_mean1, g_var1 = torch.autograd.grad(nll_loss(out(), target, beta=1.0), (mean, var))
    np.testing.assert_allclose(g_mean1.numpy(), ((mean - target) / 16).detach().numpy(), rtol=1e-12)
    np.testing.assert_allclose(g_var1.numpy(), (g_var0 * var).detach().numpy(), rtol=1e-12)
    assert not np.allclose(g_mean0.numpy(), g_mean1.numpy())
    with pytest.raises(ValueError, match="nll_beta"):
        VelocityTrainConfig(nll_beta=1.5)


def test_gyro_shape_channels_and_lowpass(tmp_path):
    """gyro_channels = "shape" divides the gyro by its window RMS (its log RMS a channel of its own, after the
    acceleration's); lowpass_samples smooths every channel with a normalised Hann kernel (a constant stays, a
    Nyquist-rate oscillation goes); onnxruntime gives the numbers of torch."""
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(3)
    net = VelocityNet(acc_channels="shape", gyro_channels="shape", mean=np.zeros(6), std=np.ones(6)).eval()
    x = torch.randn(4, 6, 400, dtype=torch.float64)
    x2 = x.clone()
    x2[:, :3] *= 3.0
    a, b = net.inputs(x), net.inputs(x2)
    assert a.shape == (4, 8, 400)
    torch.testing.assert_close(a[:, :7], b[:, :7], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(b[:, 7] - a[:, 7], torch.full_like(a[:, 7], np.log(3.0)), rtol=0, atol=1e-4)
    smooth = VelocityNet(lowpass_samples=9, mean=np.zeros(6), std=np.ones(6)).eval()
    n = torch.arange(400, dtype=torch.float64)
    z = torch.stack([torch.full_like(n, 2.0), torch.cos(np.pi * n)] * 3)[None]
    s = smooth.inputs(z)
    torch.testing.assert_close(s[0, 0, 10:-10], torch.full_like(n[10:-10], 2.0))
    assert s[0, 1, 10:-10].abs().max() < 1e-12 and s.shape == z.shape
    for k, model in enumerate((net, smooth)):
        with torch.no_grad():
            model.head.weight.normal_(std=0.3)
        _onnx_matches_torch(model, x.float(), tmp_path / f"m{k}.onnx")
    with pytest.raises(ValueError, match="gyro_channels"):
        VelocityNet(gyro_channels="relative")


def test_speed_only_windows_learn_the_length_of_their_target():
    """``wp_loss = "speed"``: a flagged window's loss is the likelihood of its speed (the variance the mean of the
    two, counted twice), so that turning its target, as an error of the phone's heading or of the map yaw does,
    changes nothing; the other windows keep the vector likelihood; the gradient is finite at a zero velocity;
    another value of ``wp_loss`` is refused."""
    from pdr_learn.velocity_train import VelocityTrainConfig, nll_loss

    rng = np.random.default_rng(1)
    n = 12
    target = torch.tensor(rng.normal(size=(n, 2)))
    mean = torch.tensor(rng.normal(size=(n, 2)), requires_grad=True)
    var = torch.tensor(10 ** rng.uniform(-2, 0, (n, 2)))
    out = torch.cat([mean, var, torch.zeros(n, 1, dtype=F64)], -1)
    flag = torch.tensor([True, False] * (n // 2))
    a = float(rng.uniform(0.3, 3.0))
    turned = target @ torch.tensor([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    v = var.mean(-1)
    speed = ((torch.linalg.vector_norm(mean, dim=-1) - torch.linalg.vector_norm(target, dim=-1)) ** 2 / v + torch.log(v))
    vector = 0.5 * ((mean - target) ** 2 / var + torch.log(var)).sum(-1)
    expect = float(torch.where(flag, speed, vector).mean())
    assert float(nll_loss(out, target, speed_only=flag)) == pytest.approx(expect, rel=1e-9)
    all_flag = torch.ones(n, dtype=torch.bool)
    assert float(nll_loss(out, turned, speed_only=all_flag)) == pytest.approx(float(nll_loss(out, target, speed_only=all_flag)), rel=1e-9)
    assert float(nll_loss(out, turned)) != pytest.approx(float(nll_loss(out, target)), rel=1e-3)
    zero = torch.cat([torch.zeros(n, 2, dtype=F64, requires_grad=True), var, torch.zeros(n, 1, dtype=F64)], -1)
    (g,) = torch.autograd.grad(nll_loss(zero, target, speed_only=all_flag), zero)
    assert torch.isfinite(g).all()
    # "speed_direction": plus 1 - cos of the angle between the velocity and the target, on the flagged windows
    cos = (mean * target).sum(-1) / (torch.linalg.vector_norm(mean, dim=-1) * torch.linalg.vector_norm(target, dim=-1))
    extra = float(torch.where(flag, 1.0 - cos, torch.zeros_like(cos)).sum()) / n
    diff = float(nll_loss(out, target, speed_only=flag, direction=True)) - float(nll_loss(out, target, speed_only=flag))
    assert diff == pytest.approx(extra, rel=1e-4)
    with pytest.raises(ValueError, match="wp_loss"):
        VelocityTrainConfig(wp_loss="heading")
