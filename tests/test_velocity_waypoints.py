"""Velocity training on recordings with waypoints: the targets from the intervals between waypoints through the
phone's orientation and the map yaw, the fitted map yaw, and a training run that mixes dense and waypoint
recordings (pdr_learn.velocity_train)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

pytest.importorskip("torch")

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import Reference, write_sequence
from pdr_core.sim import SimConfig, simulate_walk
from pdr_learn import examples as EX
from pdr_learn import velocity_train as VT

YAW_MAP = 0.7  # rad: the map's frame is the world's turned by this


def rot2(yaw, v):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def sim(seed=1, every_s=1.0, placement="texting", yaw_map=YAW_MAP, exact_device=True):
    """A simulated walk and the same walk with waypoints every ``every_s`` s in a map turned by ``yaw_map``."""
    cfg = SimConfig(placement=placement, seed=seed, duration_s=60.0)
    if exact_device:
        cfg = dataclasses.replace(cfg, device_tilt_error_rad=0.0, device_yaw_error_rad=0.0, device_yaw_drift_rad_s=0.0)
    dense, _ = simulate_walk(cfg)
    g = dense.gt
    k = np.arange(0, len(g.t_s), int(every_s * dense.rate_hz))
    p = np.full((len(k), 3), np.nan)
    p[:, :2] = rot2(yaw_map, g.p_m[k, :2]) + [100.0, -40.0]
    wp = dataclasses.replace(dense, gt=Reference(g.t_s[k], p, None, np.ones(len(k), bool), kind="waypoints"), name=f"wp{seed}")
    return dense, wp


VCFG = VT.VelocityTrainConfig(wp_train_every=100, train_every=100)


def test_waypoint_targets_equal_the_dense_ones_for_close_waypoints():
    dense, wp = sim(every_s=0.5)
    x_wp, y_wp = EX.waypoint_examples(wp, VCFG, YAW_MAP)
    x_d, y_d = EX.recording_examples(dense, VCFG)
    # the same windows (both every 100 samples from the first full window, the waypoint ones inside the span)
    n = min(len(y_wp), len(y_d))
    assert n > 50
    np.testing.assert_array_equal(x_wp[:n], x_d[:n])
    # the interval's mean velocity against the reference's at the window end (smoothed over +-0.5 s): the same
    # direction and speed on average (measured: 0.6 deg, 0.995); per window they differ by the gait's sway
    a, b = y_wp[:n, 0] + 1j * y_wp[:n, 1], y_d[:n, 0] + 1j * y_d[:n, 1]
    assert abs(np.degrees(np.angle(np.sum(a * np.conj(b))))) < 1.5
    assert np.mean(np.abs(a)) / np.mean(np.abs(b)) == pytest.approx(1.0, abs=0.03)
    fast = np.abs(b) > 0.5
    assert np.median(np.abs(np.degrees(np.angle(a[fast] / b[fast])))) < 10.0
    # a wrong map yaw turns every target by the error
    _, y_bad = EX.waypoint_examples(wp, VCFG, YAW_MAP + 0.5)
    moving = np.hypot(*y_wp[:n].T) > 0.3
    ang = np.angle((y_bad[:n, 0] + 1j * y_bad[:n, 1])[moving] / (y_wp[:n, 0] + 1j * y_wp[:n, 1])[moving])
    np.testing.assert_allclose(ang, -0.5, atol=1e-6)


def test_map_yaw_recovered_from_right_velocities(monkeypatch):
    dense, wp = sim(seed=2, every_s=4.0)
    # a network that reads the true velocity in each window's L frame (the dense target at the same windows)
    _, y_true = EX.recording_examples(dense, VCFG)

    def oracle(net, x, batch=2048):
        out = np.zeros((len(x), 5), np.float32)
        out[:, :2] = y_true[: len(x)]
        return out

    monkeypatch.setattr(VT, "_predict", oracle)
    yaw = VT.map_yaw(None, wp, VCFG)
    assert abs(yaw - YAW_MAP) < math.radians(2.0), math.degrees(yaw)


def test_speed_scale_undoes_a_network_that_reads_short():
    """A network that reads the true velocity (the dense target at the runtime's spacing) gives a speed scale near
    1; one that reads 20% short gives 1.25 times it; dense recordings and no waypoints give (1.0, 0)."""
    dense, wp = sim(seed=2, every_s=4.0)
    vcfg = VT.VelocityTrainConfig()
    _, y_true = EX.recording_examples(dense, dataclasses.replace(vcfg, train_every=vcfg.update_every))

    def oracle(factor):
        def predict(x):
            out = np.zeros((len(x), 5), np.float32)
            out[:, :2] = factor * y_true[: len(x)]
            return out

        return predict

    s1, n1 = EX.speed_scale(oracle(1.0), [wp, dense], vcfg)
    s08, _ = EX.speed_scale(oracle(0.8), [wp], vcfg)
    assert n1 == 1 and abs(s1 - 1.0) < 0.05, s1
    assert s08 == pytest.approx(1.25 * s1, rel=1e-5)
    assert EX.speed_scale(oracle(1.0), [dense], vcfg) == (1.0, 0)


def test_interval_loss_sees_a_short_reading_and_the_scatter_of_directions():
    """Windows of one interval share its velocity u, each in its own L frame (target R(-psi_k) u): predictions 0.8x
    their targets give (0.2 |u|)^2; predictions turned by +-0.3 rad give the shortening of their mean; all turned
    by 0.3 rad nothing, but |u|^2 (2 - 2 cos 0.3) with the vector term; a slow
    interval, a lone window and the dense windows are left out; the windows of an interval come together in
    the training order."""
    import torch

    rng = np.random.default_rng(0)
    u = np.array([1.2, 0.3])
    psi = rng.uniform(0, 2 * np.pi, 7)
    y = np.stack([rot2(-p, u[None])[0] for p in psi])
    y[6] *= 0.1  # a slow interval (0.12 m/s): no direction to turn by
    group = np.array([0, 0, 0, 1, 1, -1, 2])
    out = np.zeros((7, 5))
    out[:, :2] = 0.8 * y
    f = lambda o: float(VT.interval_loss(torch.tensor(o), torch.tensor(y), torch.tensor(group)))  # noqa: E731
    assert f(out) == pytest.approx((0.2 * np.linalg.norm(u)) ** 2, rel=1e-9)
    turn = np.array([0.3, -0.3, 0.0, 0.3, -0.3, 0.0, 0.0])
    out[:, :2] = np.stack([rot2(d, yy[None])[0] for d, yy in zip(turn, y)])
    short = np.linalg.norm(u) * np.array([1 - (2 * np.cos(0.3) + 1) / 3, 1 - np.cos(0.3)])
    assert f(out) == pytest.approx(np.mean(short**2), rel=1e-9)
    out[:, :2] = y
    assert f(out) == pytest.approx(0.0, abs=1e-20)
    # a direction off by the same angle in every window: the length term does not see it, the vector term does
    out[:, :2] = np.stack([rot2(0.3, yy[None])[0] for yy in y])
    assert f(out) == pytest.approx(0.0, abs=1e-20)
    fv = float(VT.interval_loss(torch.tensor(out), torch.tensor(y), torch.tensor(group), vector=True))
    assert fv == pytest.approx(np.linalg.norm(u) ** 2 * (2 - 2 * np.cos(0.3)), rel=1e-9)
    assert float(VT.interval_loss(torch.tensor(out), torch.tensor(y), torch.tensor([0, 1, 2, 3, 4, -1, 5]))) == 0.0
    # the training order keeps an interval's windows next to each other
    ex = EX.Examples(np.zeros((7, 6, 4), np.float32), y.astype(np.float32), np.zeros(7, int), ["a"], None, group)
    for seed in range(5):
        order = VT._window_order(ex, np.random.default_rng(seed), True).tolist()
        assert sorted(order) == list(range(7))
        for g in (0, 1):
            pos = sorted(order.index(i) for i in np.flatnonzero(group == g))
            assert pos == list(range(pos[0], pos[0] + len(pos)))


def test_training_mixes_dense_and_waypoint_recordings(tmp_path, one_torch_thread):
    paths = []
    for seed in (1, 2):
        d, _ = sim(seed=seed, placement="hand", exact_device=False)
        d.name = f"dense{seed}"
        paths.append(tmp_path / f"dense{seed}.h5")
        write_sequence(d, paths[-1])
    _, wp = sim(seed=3, every_s=4.0, exact_device=False)
    paths.append(tmp_path / "wp3.h5")
    write_sequence(wp, paths[-1])
    vcfg = VT.VelocityTrainConfig(epochs=2, wp_bootstrap_epochs=2, width=16, train_every=100, wp_train_every=100, tempos=(1.0,), threads=1, max_minutes=5, calibrate_speed=True, wp_map_yaw="fitted")
    lines = []
    rep = VT.train_velocity(paths, tmp_path / "m.onnx", vcfg, mode_defaults("velocity"), echo=lines.append)
    assert "wp3" in rep.train_names
    assert any("map yaw" in ln for ln in lines)
    import json

    import onnx

    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "m.onnx")).metadata_props}
    yaws = json.loads(meta["training"])["map_yaw_rad"]
    assert set(yaws) == {"wp3"} and np.isfinite(yaws["wp3"])
    # the speed calibration on the waypoint recording (calibrate_speed, asked for here; off by default)
    [cal] = [ln for ln in lines if ln.startswith("speed calibration on 1 training recordings")]
    if "unscaled" in cal:  # a 2-epoch network may read almost no speed: refused, not written
        assert "speed_scale" not in meta and "outside 0.5-2" in cal
    else:
        assert 0.5 <= float(meta["speed_scale"]) <= 2.0 and cal.endswith(f"x {float(meta['speed_scale']):.3f}")


def test_speed_only_waypoint_loss_needs_no_map_yaw(tmp_path, one_torch_thread):
    """``wp_loss = "speed"``: the waypoint recording's windows, and only they, are flagged speed-only, their
    target's length is the interval's mean speed, no map yaw is fitted, and the training runs to a model."""
    d, _ = sim(seed=1, placement="hand", exact_device=False)
    d.name = "dense1"
    _, wp = sim(seed=3, every_s=4.0, exact_device=False)
    vcfg = VT.VelocityTrainConfig(epochs=1, width=16, train_every=100, wp_train_every=100, tempos=(1.0,), threads=1, max_minutes=5, wp_loss="speed")
    ex = EX.build_examples([d, wp], vcfg, (1.0,), {})
    flagged = ex.speed_only
    assert flagged is not None and flagged[ex.rec == 1].all() and not flagged[ex.rec == 0].any()
    _, _, u_map, _ = EX.waypoint_windows(wp, vcfg)
    np.testing.assert_allclose(np.linalg.norm(ex.target[ex.rec == 1], axis=1), np.linalg.norm(u_map, axis=1), rtol=1e-3)  # (L's up axis: the estimated gravity)
    paths = [tmp_path / "dense1.h5", tmp_path / "wp3.h5"]
    write_sequence(d, paths[0])
    write_sequence(wp, paths[1])
    lines = []
    rep = VT.train_velocity(paths, tmp_path / "m.onnx", vcfg, mode_defaults("velocity"), echo=lines.append)
    assert "wp3" in rep.train_names and not any("map yaw" in ln for ln in lines)
    import json

    import onnx

    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "m.onnx")).metadata_props}
    assert json.loads(meta["training"])["map_yaw_rad"] == {}
    assert "speed_scale" not in meta  # no calibration unless asked for


def test_phone_map_yaw_takes_the_map_as_east_north(tmp_path, one_torch_thread):
    """``wp_map_yaw = "phone"``: no map yaw is fitted (each is 0: the waypoints' frame taken as the phone's
    east/north), so the targets are the intervals' velocities through the phone's orientation alone; a value
    other than "fitted" or "phone" is refused."""
    d, _ = sim(seed=1, placement="hand", exact_device=False)
    d.name = "dense1"
    _, wp = sim(seed=3, every_s=4.0, yaw_map=0.0)
    vcfg = VT.VelocityTrainConfig(epochs=1, width=16, train_every=100, wp_train_every=100, tempos=(1.0,), threads=1, max_minutes=5, wp_map_yaw="phone")
    paths = [tmp_path / "dense1.h5", tmp_path / "wp3.h5"]
    write_sequence(d, paths[0])
    write_sequence(wp, paths[1])
    lines = []
    VT.train_velocity(paths, tmp_path / "m.onnx", vcfg, mode_defaults("velocity"), echo=lines.append)
    assert any('wp_map_yaw = "phone"' in ln for ln in lines) and not any("fitting each one's map yaw" in ln for ln in lines)
    import json

    import onnx

    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "m.onnx")).metadata_props}
    assert json.loads(meta["training"])["map_yaw_rad"] == {"wp3": 0.0}
    with pytest.raises(ValueError, match="wp_map_yaw"):
        VT.VelocityTrainConfig(wp_map_yaw="magnetic")


def test_waypoints_alone_are_refused(tmp_path):
    from pdr_core.errors import InputError

    _, wp = sim(seed=3, every_s=4.0)
    write_sequence(wp, tmp_path / "wp3.h5")
    with pytest.raises(InputError, match="train only beside dense"):
        VT.train_velocity([tmp_path / "wp3.h5"], tmp_path / "m.onnx", VT.VelocityTrainConfig(epochs=1, threads=1), mode_defaults("velocity"), echo=lambda m: None)


def test_pdr_train_takes_waypoint_recordings_in_the_velocity_mode_only(tmp_path):
    from pdr_core.config import FilterConfig
    from pdr_learn.cli import training_files

    d, wp = sim(seed=4, every_s=4.0)
    write_sequence(d, tmp_path / "in" / "dense4.h5")
    write_sequence(wp, tmp_path / "in" / "wp4.h5")
    no_q = dataclasses.replace(wp, q_device_wxyz=None, name="noq")
    write_sequence(no_q, tmp_path / "in" / "noq.h5")
    paths, refused = training_files([tmp_path / "in"], mode_defaults("velocity"), "raw", tmp_path / "t", waypoints_ok=True)
    assert sorted(p.name for p in paths) == ["dense4.h5", "wp4.h5"] and refused == 1
    paths, refused = training_files([tmp_path / "in"], FilterConfig(), "raw", tmp_path / "t")
    assert [p.name for p in paths] == ["dense4.h5"] and refused == 2
