"""Velocity mode (pdr_core.model.velocity): the local frame, the measurement's Jacobian, the fast loop against the
reference loop, the filter fed exact velocities, the ONNX contract, and the commands."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.filter.loop import run_filter
from pdr_core.filter.iekf import make_state, retract
from pdr_core.pipeline.init import initial_state
from pdr_core.filter.lie import so3_exp
from pdr_core.evaluation.metrics import evaluate
from pdr_core.sim import SimConfig, simulate_walk
from pdr_core.model.velocity import (
    LearnedVelocity,
    dense_noise,
    gather_windows,
    local_frame_windows,
    recording_windows,
    start_from_first_window,
    window_ends,
)
from tests.test_fastfilter import assert_same, walks

RATE = 200.0


@pytest.fixture(scope="module")
def walk():
    return simulate_walk(SimConfig(duration_s=40.0, n_turns=2, placement="swinging", seed=3))


def test_window_ends_and_gather():
    ends = window_ends(95, 20)
    assert ends.tolist() == [20, 40, 60, 80]
    x = np.arange(100.0)[:, None] * np.ones(3)
    w = gather_windows(x, np.array([2, 50]), 5)
    assert w.shape == (2, 5, 3)
    assert w[0, :, 0].tolist() == [0, 0, 0, 1, 2]  # before sample 0: sample 0 repeated
    assert w[1, :, 0].tolist() == [46, 47, 48, 49, 50]


@pytest.mark.parametrize("ends,gravity", [(None, True), (None, False), (list(range(7, 8000, 40)), False), ([3, 399, 400, 1000, 7999], True), (list(range(1, 3000, 7)), True)])
def test_recording_windows_equal_the_per_window_frames(walk, ends, gravity):
    """A whole recording's windows share their step rotations and segment products (evenly spaced ends, the up
    axis from the phone's gravity or from the window's mean), or only the step rotations (irregular, sparse ends):
    the numbers of local_frame_windows on each window cut on its own, to rounding."""
    seq, _ = walk
    grav = seq.acc_m_s2 - seq.acc_lin_m_s2
    e, imu, R_il = recording_windows(seq.gyro_rad_s, seq.acc_m_s2, RATE, 400, 20, gravity_i=grav if gravity else None, ends=None if ends is None else np.array(ends))
    imu1, R1 = local_frame_windows(gather_windows(seq.gyro_rad_s, e, 400), gather_windows(seq.acc_m_s2, e, 400), 1 / RATE, grav[e] if gravity else None)
    np.testing.assert_allclose(imu, imu1, rtol=0, atol=1e-6)
    np.testing.assert_allclose(R_il, R1, rtol=0, atol=1e-12)


def _network_input_reference(steps, ga, first, d, n_win, window, up_i):
    """The network input of evenly spaced windows as :func:`pdr_core.model.velocity._by_segments` cut it before
    2026-12-24 (the acceleration's window mean taken off in place in float64, then the whole tensor transposed into
    a new float32 array): the reference the written-in-place version must equal bit for bit."""
    from pdr_core.model import velocity as V

    M = window // d
    G = n_win + M - 1
    S = steps[first : first + G * d].reshape(G, d, 3, 3)
    T = np.empty((G, d, 3, 3))
    T[:, d - 1] = np.eye(3)
    for o in range(d - 2, -1, -1):
        np.matmul(T[:, o + 1], S[:, o], out=T[:, o])
    u = T @ ga[first : first + G * d].reshape(G, d, 3, 2)
    seg = np.empty((G, 3, 3))
    seg[1:] = T[1:, 0] @ S[:-1, d - 1]
    C = np.empty((n_win, M, 3, 3))
    C[:, 0] = np.eye(3)
    for m in range(M - 1):
        np.matmul(C[:, m], seg[M - 1 - m : M - 1 - m + n_win], out=C[:, m + 1])
    a_sum = u[..., 1].sum(axis=1)
    mean_a = np.zeros((n_win, 3))
    for m in range(M):
        mean_a += (C[:, m] @ a_sum[M - 1 - m : M - 1 - m + n_win, :, None])[..., 0]
    mean_a /= window
    R_il = V._local_axes(mean_a if up_i is None else up_i)
    CL = R_il.mT[:, None] @ C
    U = np.ascontiguousarray(u.transpose(0, 2, 3, 1)).reshape(G, 3, 2 * d)
    out = np.empty((n_win, M, 3, 2, d))
    for m in range(M):
        np.matmul(CL[:, m], U[M - 1 - m : M - 1 - m + n_win], out=out[:, m].reshape(n_win, 3, 2 * d))
    out[:, :, :, 1] -= (R_il.mT @ mean_a[:, :, None])[:, None]
    imu = np.empty((n_win, 6, window), dtype=np.float32)
    imu.reshape(n_win, 2, 3, M, d)[:] = np.transpose(out[:, ::-1], (0, 3, 2, 1, 4))
    return imu, R_il


@pytest.mark.parametrize("gravity", [True, False])
def test_recording_windows_equal_their_reference_bit_for_bit(walk, gravity, monkeypatch):
    """The network input written in place (the mean taken off as it is rounded to float32) is the reference's bit for
    bit: the evenly spaced windows of a whole walk and of pieces (with the previous piece's samples in front)."""
    from pdr_core.model import velocity as V

    seq, _ = walk
    grav = seq.acc_m_s2 - seq.acc_lin_m_s2 if gravity else None
    got = recording_windows(seq.gyro_rad_s, seq.acc_m_s2, RATE, 400, 20, gravity_i=grav)
    monkeypatch.setattr(V, "_by_segments", lambda *a: V._into(a[7], *_network_input_reference(*a[:7])))
    want = recording_windows(seq.gyro_rad_s, seq.acc_m_s2, RATE, 400, 20, gravity_i=grav)
    for x, y in zip(got, want):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    monkeypatch.undo()
    piece = slice(3001, 6000)  # a piece's ends (relative to it) with 399 samples of the previous piece in front
    lo = piece.start - 399
    ends = np.arange(3020, 6000, 20) - lo
    args = (seq.gyro_rad_s[lo : piece.stop], seq.acc_m_s2[lo : piece.stop], RATE, 400, 20)
    g_piece = None if grav is None else grav[lo : piece.stop]
    got = recording_windows(*args, gravity_i=g_piece, ends=ends)
    monkeypatch.setattr(V, "_by_segments", lambda *a: V._into(a[7], *_network_input_reference(*a[:7])))
    want = recording_windows(*args, gravity_i=g_piece, ends=ends)
    assert all(np.array_equal(x, y) for x, y in zip(got, want))


def test_local_frame_is_gravity_aligned_and_follows_the_phone(walk):
    seq, truth = walk
    ends = window_ends(len(seq), 100)
    g = gather_windows(seq.gyro_rad_s, ends, 400)
    a = gather_windows(seq.acc_m_s2, ends, 400)
    up_true = truth.R_wi[ends, 2, :]  # world z in phone axes
    imu, R_il = local_frame_windows(g, a, 1 / RATE, up_i=up_true)
    assert imu.shape == (len(ends), 6, 400) and imu.dtype == np.float32
    # L is a rotation, its z axis is up, its x axis is horizontal
    np.testing.assert_allclose(R_il.mT @ R_il, np.broadcast_to(np.eye(3), R_il.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R_il), 1.0, atol=1e-12)
    R_wl = truth.R_wi[ends] @ R_il
    np.testing.assert_allclose(R_wl[:, :, 2], np.broadcast_to([0, 0, 1.0], (len(ends), 3)), atol=1e-12)
    assert np.max(np.abs(R_wl[:, 2, 0])) < 1e-12
    # the acceleration channels have zero window mean
    assert np.max(np.abs(imu[:, 3:].mean(axis=-1))) < 1e-4
    # without a given up, the mean specific force gives it: within a few degrees on this simulated swinging gait
    # (the simulated gyro bias bends the window's rotations; an axis or sign error would be tens of degrees off)
    _, R_il_mean = local_frame_windows(g, a, 1 / RATE)
    tilt = np.degrees(np.arccos(np.clip(np.sum(R_il_mean[:, :, 2] * up_true, axis=1), -1, 1)))
    assert np.median(tilt) < 6.0


def test_local_frame_does_not_depend_on_how_the_phone_is_held(walk):
    """Holding the phone rotated by a fixed C changes the input only by a yaw rotation about L's z."""
    seq, truth = walk
    ends = window_ends(len(seq), 200)
    C = so3_exp(np.array([0.3, -1.1, 0.7]))  # new phone axes = C^T old ones
    g, a = gather_windows(seq.gyro_rad_s, ends, 400), gather_windows(seq.acc_m_s2, ends, 400)
    up = truth.R_wi[ends, 2, :]
    imu1, R1 = local_frame_windows(g, a, 1 / RATE, up_i=up)
    imu2, R2 = local_frame_windows(g @ C, a @ C, 1 / RATE, up_i=up @ C)
    x1, x2 = imu1.astype(float), imu2.astype(float)
    for c in (0, 3):  # gyro, acceleration
        np.testing.assert_allclose(x2[:, c + 2], x1[:, c + 2], atol=1e-4)  # vertical channels equal
        np.testing.assert_allclose(np.hypot(x2[:, c], x2[:, c + 1]), np.hypot(x1[:, c], x1[:, c + 1]), atol=1e-4)
    # and the two local frames are the same world frame up to a yaw: (C^T R1)^T R2 is a rotation about z
    D = (C.T @ R1).mT @ R2
    np.testing.assert_allclose(D[:, 2, 2], 1.0, atol=1e-9)


def _random_state(B, rng):
    return make_state(
        R_wi=so3_exp(rng.normal(size=(B, 3))), v_w=rng.normal(size=(B, 3)), p_w=rng.normal(size=(B, 3)),
        bg=0.01 * rng.normal(size=(B, 3)), ba=0.1 * rng.normal(size=(B, 3)), R_bi=so3_exp(rng.normal(size=(B, 3))),
    )


def test_start_from_first_window_turns_its_velocity_into_each_early_frame():
    """A phone lying flat (L = IMU) turning at 30 deg/s about the vertical: the updates of the first 2 s take the
    first full window's velocity (end 400) turned by the phone's turn from their end to 400, and its horizontal
    variances turned likewise; the full windows and a recording without any full window are unchanged."""
    n, w, ue = 1000, 400, 20
    omega = np.radians(30.0)
    gyro = np.tile([0.0, 0.0, omega], (n, 1))
    ends = window_ends(n, ue)
    R_il = np.broadcast_to(np.eye(3), (len(ends), 3, 3)).copy()
    y = np.zeros((len(ends), 3))
    y[:, 0], y[:, 1] = np.linspace(0.1, 0.9, len(ends)), 0.2
    noise = np.tile([0.04, 0.01, 0.5], (len(ends), 1))
    y1, n1 = start_from_first_window(ends, y, noise, R_il, gyro, 1.0 / RATE, w)
    j = int(np.flatnonzero(ends == 400)[0])
    early = ends < w - 1
    assert early.sum() == 19 and np.array_equal(y1[~early], y[~early]) and np.array_equal(n1[~early], noise[~early])
    for k in np.flatnonzero(early):
        psi = omega * (400 - ends[k]) / RATE  # the phone turned by psi from this end to 400: L(400) is turned by psi
        c, s = np.cos(psi), np.sin(psi)
        np.testing.assert_allclose(y1[k, :2], [c * y[j, 0] - s * y[j, 1], s * y[j, 0] + c * y[j, 1]], atol=1e-12)
        np.testing.assert_allclose(n1[k], [c * c * 0.04 + s * s * 0.01, s * s * 0.04 + c * c * 0.01, 0.5], atol=1e-12)
        assert y1[k, 2] == 0.0
    # no full window (a recording shorter than one): the padded windows' measurements stay
    y2, n2 = start_from_first_window(ends[:10], y[:10], noise[:10], R_il[:10], gyro, 1.0 / RATE, w)
    assert y2 is y[:10] or np.array_equal(y2, y[:10])
    with pytest.raises(ValueError, match="velocity_start_from_first_window"):
        FilterConfig(velocity_start_from_first_window="yes")


def test_jacobian_by_finite_differences():
    rng = np.random.default_rng(0)
    B = 4
    state = _random_state(B, rng)
    R_il = so3_exp(rng.normal(size=(B, 1, 3)))
    m = LearnedVelocity(np.array([1]), np.zeros((B, 1, 3)), R_il)
    h, H = m.predict(state, 0)
    np.testing.assert_allclose(h, ((state.R_wi @ R_il[:, 0]).mT @ state.v_w[:, :, None])[:, :, 0], atol=1e-12)
    eps = 1e-6
    for i in range(18):
        dx = np.zeros((B, 18))
        dx[:, i] = eps
        hp = m.predict(retract(state, dx), 0)[0]
        hm = m.predict(retract(state, -dx), 0)[0]
        np.testing.assert_allclose((hp - hm) / (2 * eps), H[:, :, i], atol=1e-7, err_msg=f"column {i}")
    # the orientation columns are zero exactly (right-invariant error): a wrong block would fail above
    assert np.all(H[:, :, 0:3] == 0) and np.all(H[:, :, 15:18] == 0)


def _velocity_inputs(gyro, acc_raw, B, seed):
    rw = [recording_windows(gyro[b], acc_raw[b], RATE, 400, 20) for b in range(B)]
    ends = rw[0][0]
    rng = np.random.default_rng(seed)
    y = np.concatenate([rng.normal(0, 1, (B, len(ends), 2)), np.zeros((B, len(ends), 1))], -1)
    noise_e = 10 ** rng.uniform(-2, 0, (B, len(ends), 3))
    return LearnedVelocity(ends, y, np.stack([r[2] for r in rw])), noise_e


@pytest.mark.parametrize("mode", ["linear", "raw"])
def test_fast_loop_matches_reference(mode):
    cfg = FilterConfig(acc_mode=mode)
    gyro, acc, t, s0 = walks(["hand", "pocket"], mode)
    _, acc_raw, _, _ = walks(["hand", "pocket"], "raw")
    B, N = gyro.shape[:2]
    model, noise_e = _velocity_inputs(gyro, acc_raw, B, 1)
    nd = dense_noise(N, model.ends, noise_e, cfg.N0)
    P0 = np.broadcast_to(cfg.P0, (B, 18, 18)).copy()
    fast = run_filter(gyro, acc, t, nd, s0, P0, cfg, model=model, fast=True)
    ref = run_filter(gyro, acc, t, nd, s0, P0, cfg, model=model, fast=False)
    assert_same(fast, ref)
    # updates happen exactly at the model's samples
    upd = ~np.isnan(ref.y_meas[0, :, 0])
    assert np.flatnonzero(upd).tolist() == model.ends.tolist()


@pytest.mark.parametrize("p_floor, absurd", [(1e-12, False), (1e-5, False), (1e-12, True)])
def test_block_propagation_equals_step_by_step(p_floor, absurd, monkeypatch):
    """The fast loop propagates the steps between two velocity updates as one block; it must give the numbers of
    the step-by-step loop. With p_floor = 1e-5 the bias variances (1e-6) are floored inside the first block, so
    the block is refused and redone step by step there (the fallback), and blocks resume after. With an absurd
    acceleration inside a block, that recording stops at the same sample and the others go on alike."""
    from dataclasses import replace

    from pdr_core.filter import fast as fastfilter
    from pdr_core.filter.loop import run_filter_checked

    cfg = replace(mode_defaults("velocity"), p_floor=p_floor, backend="numpy")  # the NumPy loop's block paths
    gyro, acc, t, s0 = walks(["hand", "pocket", "swinging"], "raw")
    B, N = gyro.shape[:2]
    model, noise_e = _velocity_inputs(gyro, acc, B, 2)
    if absurd:
        acc = acc.copy()
        acc[1, 1005:1010] = 1e200
    nd = dense_noise(N, model.ends, noise_e, cfg.N0)
    P0 = np.broadcast_to(cfg.P0, (B, 18, 18)).copy()
    calls = []
    block = fastfilter._propagate_block
    monkeypatch.setattr(fastfilter, "_propagate_block", lambda *a: calls.append(1) or block(*a))
    out_block, h_block = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg, model, True)
    assert len(calls) >= len(model.ends) - 1  # the block path did run
    out_step, h_step = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg.replace(numpy_block_max_b=0), model, True)
    assert_same(out_block, out_step, tol=1e-12)
    assert h_block.n_floored.tolist() == h_step.n_floored.tolist()
    assert (max(h_step.n_floored) > 0) == (p_floor > 1e-6)
    assert h_block.stop_sample.tolist() == h_step.stop_sample.tolist() == ([-1, 1007, -1] if absurd else [-1, -1, -1])


@pytest.mark.parametrize("mode", ["linear", "raw"])
def test_exact_velocities_track_the_walk(mode):
    """Fed the true velocity in L, the filter follows the simulated walk: far closer than standing still and with
    the right distance (a frame or sign error in L, in h or in H would send it off). The heading still drifts
    with the gyro bias (the measurement does not observe yaw), so the bound is relative."""
    from pdr_core.evaluation.baselines import standing_still

    seq, truth = simulate_walk(SimConfig(duration_s=60.0, n_turns=3, placement="pocket", seed=5))
    # exact velocities let the filter learn the simulated gyro bias: give it the room (a wider initial bias prior)
    cfg = mode_defaults("velocity").replace(acc_mode=mode, p0_bg_rad2_s2=(1e-3, 1e-3, 1e-3))
    if mode == "linear":  # not the mode's setting (raw): with gravity-free input keep the paper's accelerometer noise
        cfg = cfg.replace(q_acc=FilterConfig().q_acc)
    ini = initial_state(seq, "gt")
    i0 = ini.index
    gyro, acc_raw, t = seq.gyro_rad_s[i0:], seq.acc_m_s2[i0:], seq.t_s[i0:]
    acc = acc_raw if mode == "raw" else seq.acc_lin_m_s2[i0:]
    ends, _, R_il = recording_windows(gyro, acc_raw, RATE, 400, 20, gravity_i=(seq.acc_m_s2 - seq.acc_lin_m_s2)[i0:])
    R_wl = truth.R_wi[i0:][ends] @ R_il
    v_l = (R_wl.mT @ truth.v_w[i0:][ends][:, :, None])[:, :, 0]
    y = np.zeros((1, len(ends), 3))
    y[0, :, :2] = v_l[:, :2]
    noise_e = np.zeros((1, len(ends), 3))
    noise_e[..., :2] = 0.05**2
    noise_e[..., 2] = cfg.N0[2]
    # the position state relative to the start (method.md: heading corrections swing p about the origin)
    state0 = make_state(R_wi=ini.R_wi[None], v_w=ini.v_w[None], p_w=np.zeros((1, 3)), R_bi=ini.R_bi[None])
    out = run_filter(gyro[None], acc[None], t, dense_noise(len(t), ends, noise_e, cfg.N0), state0, cfg.P0[None], cfg, model=LearnedVelocity(ends, y, R_il[None]))
    m = evaluate(t, out.p_inter_w[0] + ini.p_w, seq.gt)  # "Inter", the integral of v
    still = evaluate(t, standing_still(seq, ini), seq.gt)
    assert m["vel_rmse"] < 0.25 * still["vel_rmse"], (m, still["vel_rmse"])
    if mode == "raw":  # the expected mode: tilt from gravity; in linear mode the heading drifts further
        assert m["rte_10s"] < 1.0, m
    assert abs(m["dist_err"]) < 0.03, m


def test_assumed_start_velocity_prior_lets_a_walk_that_starts_in_motion_catch_up():
    """A run started 10 s into a walk at the assumed velocity zero, fed the true velocity in L with a wide
    variance: with ``p0_vel_assumed_m2_s2`` wide the first second's speed is far closer to the truth than with
    the tight prior; a start from a dense reference ("gt") keeps ``p0_vel_m2_s2`` (the same numbers either way)."""
    from pdr_core.pipeline.init import InitialState, initial_covariance

    seq, truth = simulate_walk(SimConfig(duration_s=40.0, n_turns=2, placement="pocket", seed=5))
    i0 = int(10 * RATE)
    assert np.linalg.norm(truth.v_w[i0, :2]) > 1.0  # walking there
    gyro, acc, t = seq.gyro_rad_s[i0:], seq.acc_m_s2[i0:], seq.t_s[i0:]
    ends, _, R_il = recording_windows(gyro, acc, RATE, 400, 20, gravity_i=(seq.acc_m_s2 - seq.acc_lin_m_s2)[i0:])
    v_l = ((truth.R_wi[i0:][ends] @ R_il).mT @ truth.v_w[i0:][ends][:, :, None])[:, :, 0]
    y = np.zeros((1, len(ends), 3))
    y[0, :, :2] = v_l[:, :2]
    base = mode_defaults("velocity")
    noise_e = np.zeros((1, len(ends), 3))
    noise_e[..., :2] = 1.0  # (m/s)^2: the network's variances as the runtime widens them
    noise_e[..., 2] = base.N0[2]
    speed_true = np.linalg.norm(truth.v_w[i0:, :2], axis=1)
    first_s = slice(0, int(RATE))
    err = {}
    for method in ("gt", "device"):
        for name, prior in (("tight", (1e-5,) * 3), ("wide", (1.0, 1.0, 1e-5))):
            cfg = base.replace(p0_vel_assumed_m2_s2=prior)
            ini = InitialState(0, truth.R_wi[i0], np.zeros(3), np.zeros(3), truth.R_bi[i0], 0.0, method)
            P0 = initial_covariance(cfg, ini)
            assert np.allclose(np.diag(P0)[3:6], cfg.p0_vel_m2_s2 if method == "gt" else prior)
            s0 = make_state(R_wi=ini.R_wi[None], v_w=ini.v_w[None], p_w=ini.p_w[None], R_bi=ini.R_bi[None])
            out = run_filter(gyro[None], acc[None], t, dense_noise(len(t), ends, noise_e, cfg.N0), s0, P0[None], cfg, model=LearnedVelocity(ends, y, R_il[None]))
            speed = np.linalg.norm(out.v_w[0, :, :2], axis=1)
            err[method, name] = float(np.mean(speed[first_s] - speed_true[first_s]))
    assert err["gt", "tight"] == err["gt", "wide"]
    assert err["device", "tight"] == err["gt", "tight"]
    assert err["device", "tight"] < -0.6, err  # the tight prior holds the walker near rest through the first second
    assert abs(err["device", "wide"]) < 0.5 * abs(err["device", "tight"]), err


# --- the model: ONNX against torch, the contract, the commands -------------------------------------------------------
torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def velocity_model(tmp_path_factory):
    """An untrained velocity network with a non-zero head, exported (its numbers are arbitrary but deterministic)."""
    from pdr_learn.export import export_velocity_onnx
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(0)
    net = VelocityNet(mean=np.zeros(6), std=np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0]))
    with torch.no_grad():
        net.head.weight.normal_(std=0.1)
    path = tmp_path_factory.mktemp("vmodel") / "velocity.onnx"
    export_velocity_onnx(net, path, rate_hz=RATE, update_every=20)
    return net.eval(), path


def test_onnx_matches_torch_and_selects_the_mode(velocity_model, walk):
    from pdr_core.model.adapter import load_adapter

    net, path = velocity_model
    ad = load_adapter(path)
    assert ad.mode == "velocity" and ad.contract.window_samples == 400 and ad.contract.update_every == 20
    seq, _ = walk
    cfg = dataclasses.replace(mode_defaults("velocity"), velocity_start_from_first_window=False)
    grav = seq.acc_m_s2 - seq.acc_lin_m_s2
    ends, y, noise, R_il = ad.velocity_measurements(seq.gyro_rad_s, seq.acc_m_s2, grav, cfg, rate_hz=RATE)
    _, imu, R_il2 = recording_windows(seq.gyro_rad_s, seq.acc_m_s2, RATE, 400, 20, gravity_i=grav)
    with torch.no_grad():
        ref = net(torch.from_numpy(imu)).double().numpy()
    np.testing.assert_allclose(y[:, :2], ref[:, :2], atol=1e-5)
    np.testing.assert_allclose(noise[:, :2], ref[:, 2:4], rtol=1e-5)
    np.testing.assert_allclose(noise[:, 2], cfg.N0[2] * 10.0 ** ref[:, 4], rtol=1e-5)
    assert np.all(y[:, 2] == 0) and np.array_equal(R_il, R_il2)
    # the default: the first 2 s take the first full window's velocity (start_from_first_window), the rest as above
    ends1, y1, noise1, _ = ad.velocity_measurements(seq.gyro_rad_s, seq.acc_m_s2, grav, mode_defaults("velocity"), rate_hz=RATE)
    full = ends >= 399
    assert np.array_equal(ends1, ends) and np.array_equal(y1[full], y[full]) and np.array_equal(noise1[full], noise[full])
    y2, n2 = start_from_first_window(ends, y, noise, R_il, seq.gyro_rad_s, 1.0 / RATE, 400)
    assert np.array_equal(y1, y2) and np.array_equal(noise1, n2) and not np.allclose(y1[~full], y[~full])
    # a velocity model gives measurements, not noise scalings
    from pdr_core.errors import InputError

    with pytest.raises(InputError, match="not noise scalings"):
        ad.noise_diag(seq.gyro_rad_s[None], seq.acc_lin_m_s2[None], seq.acc_m_s2[None], cfg, rate_hz=RATE)


def test_contract_refuses_a_velocity_model_without_its_window(velocity_model, tmp_path):
    import onnx

    from pdr_core.model.adapter import load_adapter
    from pdr_core.errors import InputError

    _, path = velocity_model
    m = onnx.load(str(path))
    keep = [p for p in m.metadata_props if p.key != "window_samples"]
    del m.metadata_props[:]
    m.metadata_props.extend(keep)
    bad = tmp_path / "bad.onnx"
    onnx.save(m, str(bad))
    with pytest.raises(InputError, match="lacks 'window_samples'"):
        load_adapter(bad)


def test_speed_scale_metadata_scales_velocities_and_their_variances(velocity_model, walk, tmp_path):
    """A model's ``speed_scale`` (its training's speed calibration) multiplies the velocities and their
    variances by its square; an implausible one is refused."""
    import onnx

    from pdr_core.errors import InputError
    from pdr_core.model.adapter import load_adapter

    _, path = velocity_model
    seq, _ = walk
    grav = seq.acc_m_s2 - seq.acc_lin_m_s2
    cfg = mode_defaults("velocity")

    def with_scale(value: str):
        m = onnx.load(str(path))
        m.metadata_props.add(key="speed_scale", value=value)
        out = tmp_path / f"scaled_{value}.onnx"
        onnx.save(m, str(out))
        return out

    _, y0, n0, _ = load_adapter(path).velocity_measurements(seq.gyro_rad_s, seq.acc_m_s2, grav, cfg, rate_hz=RATE)
    ad = load_adapter(with_scale("1.3"))
    assert ad.contract.speed_scale == 1.3
    _, y1, n1, _ = ad.velocity_measurements(seq.gyro_rad_s, seq.acc_m_s2, grav, cfg, rate_hz=RATE)
    np.testing.assert_allclose(y1, 1.3 * y0, rtol=1e-12)
    np.testing.assert_allclose(n1[:, :2], 1.69 * n0[:, :2], rtol=1e-12)
    np.testing.assert_array_equal(n1[:, 2], n0[:, 2])
    for bad in ("3.0", "nan", "fast"):
        with pytest.raises(InputError, match="speed_scale"):
            load_adapter(with_scale(bad))


def test_pdr_run_velocity_mode(velocity_model, walk, tmp_path):
    from pdr_core.io.sequence import write_sequence
    from tests.cli_helpers import assert_clean_error, run_cli

    _, path = velocity_model
    seq, _ = walk
    src = tmp_path / "walk.h5"
    write_sequence(seq, src)
    res = run_cli("pdr-run", src, "--model", path, "--out-dir", tmp_path / "out", "--quiet")
    assert res.returncode == 0, res.stderr
    import h5py

    with h5py.File(tmp_path / "out" / "walk.h5") as f:
        assert np.all(np.isfinite(f["est/p_w"][()]))
    # --mode must agree with the model; the velocity mode needs a model
    assert_clean_error(run_cli("pdr-run", src, "--model", path, "--mode", "paper", "--out-dir", tmp_path / "o2"), "is a velocity model but --mode paper")
    assert_clean_error(run_cli("pdr-run", src, "--no-model", "--mode", "velocity", "--out-dir", tmp_path / "o3"), "needs a velocity model")
    assert not (tmp_path / "o2").exists() or not any((tmp_path / "o2").iterdir())


def test_shipped_velocity_model_tracks_the_demo_walk():
    """The shipped default model on the bundled real walk (one of its training recordings): it loads as a velocity
    model and tracks better than standing still, and its distance (measured with the model trained on every
    development recording with the interval term, the phone's map frame and the acceleration scaling: ATE 1.06 m
    against 2.84 m; 1.91, 1.46, 0.67, 1.01, 0.52 and 0.79 m with earlier trainings: one recording's ATE moves with the draw,
    so its bound is relative and loose; the distance error is the sharper check: a model that under-reads the
    speed fails it)."""
    from pathlib import Path

    from pdr_core.model.adapter import load_adapter
    from pdr_core.evaluation.baselines import standing_still
    from pdr_core.pipeline.run import run_sequences
    from pdr_core.io.sequence import read_sequence

    root = Path(__file__).resolve().parents[1]
    ad = load_adapter(root / "models" / "velocity.onnx")
    assert ad.mode == "velocity" and ad.contract.noise_scale > 1.0
    seq = read_sequence(root / "examples" / "inria_Thibaud_Nexus5_NoDist_FrontPocket.h5")
    [res] = run_sequences([seq], ad, mode_defaults("velocity"), init_mode="gt")
    still = evaluate(res.t_s, standing_still(seq, res.init), seq.gt)
    assert res.metrics["ate"] < 0.7 * still["ate"], (res.metrics, still["ate"])
    assert abs(res.metrics["dist_err"]) < 0.15, res.metrics


def test_velocity_mode_refuses_a_recording_without_the_accelerometer(velocity_model, walk, tmp_path):
    """The velocity mode (the default) needs /imu/acc: one line naming the file and the way out, exit 2, no output."""
    import dataclasses

    from pdr_core.io.sequence import write_sequence
    from tests.cli_helpers import assert_clean_error, run_cli

    _, path = velocity_model
    seq, _ = walk
    src = tmp_path / "noacc.h5"
    write_sequence(dataclasses.replace(seq, acc_m_s2=None), src)
    line = assert_clean_error(run_cli("pdr-run", src, "--model", path, "--out-dir", tmp_path / "o"), "needs /imu/acc")
    assert "noacc.h5" in line and "--mode paper" in line
    assert not (tmp_path / "o" / "noacc.h5").exists()
