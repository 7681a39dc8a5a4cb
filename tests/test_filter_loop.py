"""The filter loop on synthetic walks: batch = single = streaming, covariance health, the speed measurement."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.config import STATE_DIM, FilterConfig
from pdr_core.filter.loop import FilterOutput, StreamingFilter, run_filter
from pdr_core.filter.iekf import State, make_state
from pdr_core.filter.lie import quat_to_rot, rot_to_quat, so3_exp
from pdr_core.filter.measurements import BodyVelocityPseudo, forward_speed, init_speed_memory, push_speed_memory

RATE_HZ = 200.0
MODES = ("linear", "raw")


def rot_z(yaw_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.zeros(np.shape(yaw_rad) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def synthetic_walk(n, mode, *, speed_m_s=1.2, ramp_s=0.0, yaw_rate_rad_s=0.0, yaw0_rad=0.0, gait=True,
                   bob_m=0.03, R_bi=None, noise=0.0, seed=0):
    """A walker on level ground: speed (ramped up from rest over ``ramp_s``), constant turn rate, gait bobbing.

    The phone (IMU) is held with a fixed misalignment ``R_bi`` (body to IMU). Returns t (n,), gyro (n, 3),
    acc (n, 3) in the IMU frame (gravity-free or specific force per ``mode``), the true initial state and the
    true world velocity (n, 3).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE_HZ
    R_bi = np.eye(3) if R_bi is None else R_bi
    f = 2.0  # step frequency, Hz
    u = np.clip(t / ramp_s, 0.0, 1.0) if ramp_s > 0 else np.ones(n)
    ramp, dramp = u * u * (3 - 2 * u), (6 * u * (1 - u) / ramp_s if ramp_s > 0 else np.zeros(n))
    surge, dsurge = (0.1 * np.sin(2 * np.pi * f * t), 0.1 * 2 * np.pi * f * np.cos(2 * np.pi * f * t)) if gait else (0 * t, 0 * t)
    s = speed_m_s * ramp * (1 + surge)
    ds = speed_m_s * (dramp * (1 + surge) + ramp * dsurge)
    yaw = yaw0_rad + yaw_rate_rad_s * t
    zb = bob_m if gait else 0.0
    w = 2 * np.pi * f
    vz, az = zb * w * np.cos(w * t) * ramp, -zb * w * w * np.sin(w * t) * ramp
    fwd = np.stack([np.cos(yaw), np.sin(yaw), 0 * t], -1)
    left = np.stack([-np.sin(yaw), np.cos(yaw), 0 * t], -1)
    v_w = s[:, None] * fwd + vz[:, None] * np.array([0, 0, 1.0])
    a_w = ds[:, None] * fwd + (s * yaw_rate_rad_s)[:, None] * left + az[:, None] * np.array([0, 0, 1.0])
    R_wi = rot_z(yaw) @ R_bi.T
    g_w = FilterConfig(acc_mode=mode).gravity_w
    acc = (R_wi.swapaxes(-1, -2) @ (a_w - g_w)[..., None])[..., 0]
    gyro = (R_wi.swapaxes(-1, -2) @ np.array([0, 0, yaw_rate_rad_s]))
    gyro = gyro + noise * 0.01 * rng.normal(size=gyro.shape)
    acc = acc + noise * 0.1 * rng.normal(size=acc.shape)
    state0 = make_state(R_wi[None, 0], v_w[None, 0], np.zeros((1, 3)), R_bi=R_bi[None])
    return t, gyro, acc, state0, v_w


def stack_states(states):
    return State(*(np.concatenate(parts) for parts in zip(*states)))


def constant_noise(cfg, B, n):
    return np.broadcast_to(cfg.N0, (B, n, 3)).copy()


def run_streaming(t, gyro, acc, noise, state0, P0, cfg) -> list:
    f = StreamingFilter(state0, P0, cfg)
    return [f.push(t[..., k] if t.ndim == 2 else t[k], gyro[:, k], acc[:, k], noise[:, k]) for k in range(gyro.shape[1])], f


def three_recordings(mode, n):
    specs = [
        dict(ramp_s=2.0, seed=1, noise=1.0),
        dict(yaw_rate_rad_s=0.4, yaw0_rad=1.0, R_bi=so3_exp(np.array([0.3, -0.2, 1.5])), seed=2, noise=1.0),
        dict(speed_m_s=0.8, yaw_rate_rad_s=-0.2, R_bi=so3_exp(np.array([1.2, 0.4, -0.6])), seed=3, noise=3.0),
    ]
    recs = [synthetic_walk(n, mode, **s) for s in specs]
    rng = np.random.default_rng(7)
    cfg = FilterConfig(acc_mode=mode)
    noise = cfg.N0 * rng.uniform(0.3, 3.0, size=(3, n, 3))
    return recs, noise


# --- batch = single = streaming ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_batch_equals_single_equals_streaming(mode):
    cfg = FilterConfig(acc_mode=mode)
    n = 1300  # more than the 1000-sample speed window
    recs, noise = three_recordings(mode, n)
    t = recs[0][0]
    gyro = np.stack([r[1] for r in recs])
    acc = np.stack([r[2] for r in recs])
    state0 = stack_states([r[3] for r in recs])
    P0 = np.tile(cfg.P0, (3, 1, 1))
    batch = run_filter(gyro, acc, t, noise, state0, P0, cfg)
    for b in range(3):
        single = run_filter(gyro[b : b + 1], acc[b : b + 1], t, noise[b : b + 1], recs[b][3], cfg.P0[None], cfg)
        for name in FilterOutput._fields[:-2]:
            np.testing.assert_allclose(getattr(batch, name)[b : b + 1], getattr(single, name), rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(batch.P[b : b + 1], single.P, rtol=0, atol=1e-12)
    # streaming over the batch, with per-recording times
    estimates, f = run_streaming(np.tile(t, (3, 1)), gyro, acc, noise, state0, P0, cfg)
    for name in FilterOutput._fields[:-2]:
        streamed = np.stack([getattr(e, name) for e in estimates], axis=1)
        np.testing.assert_allclose(streamed, getattr(batch, name), rtol=0, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(f.P, batch.P, rtol=0, atol=1e-12)
    for a, b in zip(f.state, batch.state):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    # the three recordings really differ, and the filter moved
    assert np.abs(batch.p_w[0, -1] - batch.p_w[1, -1]).max() > 0.5
    assert np.all(np.linalg.norm(batch.p_w[:, -1, :2], axis=-1) > 0.5)


def test_outputs_layout_and_initial_sample():
    cfg = FilterConfig()
    t, gyro, acc, state0, _ = synthetic_walk(300, "linear", yaw_rate_rad_s=0.3, R_bi=so3_exp(np.array([0.1, 0.2, 0.3])))
    out = run_filter(gyro[None], acc[None], t, constant_noise(cfg, 1, 300), state0, cfg.P0[None], cfg)
    for name in ("p_w", "p_inter_w", "v_w", "bg", "ba", "v_body", "noise_diag"):
        assert getattr(out, name).shape == (1, 300, 3), name
    assert out.q_wi_wxyz.shape == out.q_bi_wxyz.shape == (1, 300, 4)
    assert out.P_diag.shape == (1, 300, STATE_DIM) and out.y_meas.shape == (1, 300, 3)
    # sample 0 is the initial state, untouched
    np.testing.assert_array_equal(out.p_w[:, 0], state0.p_w)
    np.testing.assert_array_equal(out.v_w[:, 0], state0.v_w)
    np.testing.assert_allclose(out.q_wi_wxyz[:, 0], rot_to_quat(state0.R_wi), rtol=0, atol=0)
    np.testing.assert_array_equal(out.P_diag[0, 0], np.diag(cfg.P0))
    assert np.all(np.isnan(out.y_meas[:, 0])) and np.all(np.isfinite(out.y_meas[:, 1:]))
    np.testing.assert_allclose(out.p_inter_w[:, 0], state0.p_w, rtol=0, atol=0)
    # Inter is the trapezoid integral of v_w
    dp = np.diff(out.p_inter_w, axis=1)
    np.testing.assert_allclose(dp, 0.5 * (out.v_w[:, 1:] + out.v_w[:, :-1]) / RATE_HZ, rtol=0, atol=1e-13)
    # the body-frame velocity output is h(x) of the recorded state
    R_wb = quat_to_rot(out.q_wi_wxyz) @ quat_to_rot(out.q_bi_wxyz)
    np.testing.assert_allclose(out.v_body, (R_wb.swapaxes(-1, -2) @ out.v_w[..., None])[..., 0], rtol=0, atol=1e-12)


def test_noise_of_sample_n_is_used_by_the_update_of_step_n():
    cfg = FilterConfig()
    n, n0 = 400, 250
    t, gyro, acc, state0, _ = synthetic_walk(n, "linear", ramp_s=1.0, noise=1.0, seed=4)
    free = np.full((1, n, 3), 1e14)  # updates with huge variances: dead reckoning
    out_free = run_filter(gyro[None], acc[None], t, free, state0, cfg.P0[None], cfg)
    one = free.copy()
    one[0, n0] = 1e-8  # one confident measurement at sample n0
    out_one = run_filter(gyro[None], acc[None], t, one, state0, cfg.P0[None], cfg)
    np.testing.assert_allclose(out_one.v_w[:, :n0], out_free.v_w[:, :n0], rtol=0, atol=1e-9)
    assert np.abs(out_one.v_w[:, n0] - out_free.v_w[:, n0]).max() > 1e-3
    # a confident lateral/vertical zero and a forward speed: the body velocity snaps to y at that sample
    np.testing.assert_allclose(out_one.v_body[0, n0], out_one.y_meas[0, n0], rtol=0, atol=0.01)  # up to linearisation
    assert np.abs(out_free.v_body[0, n0] - out_free.y_meas[0, n0]).max() > 0.3


# --- analytic cases -----------------------------------------------------------------------------------------------------
def test_still_phone_stays_exactly_at_rest_through_the_loop():
    cfg = FilterConfig(acc_mode="linear")
    n = 1500
    R0 = so3_exp(np.array([[0.4, -1.0, 2.0]]))
    state0 = make_state(R0, np.zeros((1, 3)), np.array([[1.0, -2.0, 0.5]]))
    zero = np.zeros((1, n, 3))
    out = run_filter(zero, zero, np.arange(n) / RATE_HZ, constant_noise(cfg, 1, n), state0, cfg.P0[None], cfg)
    np.testing.assert_array_equal(out.v_w, 0.0)
    np.testing.assert_array_equal(out.p_w, np.broadcast_to(state0.p_w[:, None], (1, n, 3)))
    np.testing.assert_array_equal(out.y_meas[:, 1:], 0.0)
    np.testing.assert_array_equal(out.bg, 0.0)
    np.testing.assert_allclose(out.state.R_wi, R0, rtol=0, atol=1e-14)


def test_constant_velocity_walk_stays_on_its_line():
    cfg = FilterConfig()
    n = 1600
    t, gyro, acc, state0, v_w = synthetic_walk(n, "linear", speed_m_s=1.3, yaw0_rad=0.7, gait=False)
    out = run_filter(gyro[None], acc[None], t, constant_noise(cfg, 1, n), state0, cfg.P0[None], cfg)
    np.testing.assert_allclose(out.v_w[0], v_w, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.p_w[0], t[:, None] * v_w, rtol=0, atol=1e-10)
    np.testing.assert_allclose(out.p_inter_w[0], t[:, None] * v_w, rtol=0, atol=1e-10)
    np.testing.assert_allclose(out.v_body[0], np.broadcast_to([1.3, 0, 0], (n, 3)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.y_meas[0, 1:, 0], 1.3, rtol=0, atol=1e-10)


# --- the forward-speed pseudo-measurement ---------------------------------------------------------------------------------
def test_forward_speed_window_and_cap():
    cfg = FilterConfig(speed_window_s=0.05, rate_hz=100.0)  # a window of 5 samples
    state0 = make_state(np.eye(3)[None], np.array([[0.3, 0.4, 0.0]]), np.zeros((1, 3)))
    mem = init_speed_memory(state0, 0.0, cfg)
    speeds = []
    for k in range(1, 12):
        tk = np.array([k / 100.0])
        p = np.array([[1.2 * tk[0], 0.05 * np.sin(k), 3.0 * tk[0]]]) if k < 9 else np.array([[1.2 * tk[0] + 0.5 * (k - 8), 0.0, 0.0]])
        speeds.append(forward_speed(mem, p, tk, cfg)[0])
        mem = push_speed_memory(mem, p, tk)
    # first window: the initial horizontal speed (0.5 m/s)
    np.testing.assert_allclose(speeds[:4], 0.5, rtol=0, atol=0)
    # sample 5 compares with sample 0 (at the origin): horizontal distance only, over 0.05 s
    np.testing.assert_allclose(speeds[4], np.hypot(1.2 * 0.05, 0.05 * np.sin(5)) / 0.05, rtol=1e-12)
    # sample 6 with sample 1
    np.testing.assert_allclose(speeds[5], np.hypot(1.2 * 0.05, 0.05 * (np.sin(6) - np.sin(1))) / 0.05, rtol=1e-12)
    # jumps of 0.5 m per sample: 10 m/s, capped
    assert speeds[-1] == cfg.speed_cap_m_s


@pytest.mark.parametrize("mode", MODES)
def test_forward_speed_converges_on_a_straight_walk(mode):
    cfg = FilterConfig(acc_mode=mode)
    n = int(20 * RATE_HZ)
    t, gyro, acc, state0, v_w = synthetic_walk(n, mode, speed_m_s=1.2, yaw0_rad=-0.4, noise=0.5, bob_m=0.01,
                                               R_bi=so3_exp(np.array([0.2, 0.1, 0.8])), seed=5)
    out = run_filter(gyro[None], acc[None], t, constant_noise(cfg, 1, n), state0, cfg.P0[None], cfg)
    window = int(cfg.speed_window_s * RATE_HZ)
    # first window: the initial forward speed; then the distance the filter travelled over the last 5 s
    np.testing.assert_allclose(out.y_meas[0, 1:window, 0], 1.2, rtol=0, atol=1e-12)
    late = t > 8.0
    y_fw = out.y_meas[0, late, 0]
    assert abs(y_fw.mean() - 1.2) < 0.03 and np.abs(y_fw - 1.2).max() < 0.06
    assert abs(out.v_body[0, late, 0].mean() - 1.2) < 0.03
    assert np.abs(out.v_body[0, late, 1]).mean() < 0.05
    # the measured speed is the horizontal distance of the filter's own track over the window
    k = n - 1
    d = np.linalg.norm(out.p_w[0, k - 1, :2] - out.p_w[0, k - 1 - window, :2])
    assert abs(out.y_meas[0, k, 0] - d / cfg.speed_window_s) < 0.01


def test_vertical_variance_governs_a_bouncing_gait():
    # a 3 cm bounce at 2 Hz is a vertical velocity of +-0.38 m/s: the constant sigma_up^2 = 0.2 fights it and
    # the forward speed collapses; a larger vertical variance (what the adapter is for) keeps it
    cfg = FilterConfig()
    n = int(20 * RATE_HZ)
    t, gyro, acc, state0, _ = synthetic_walk(n, "linear", speed_m_s=1.2, bob_m=0.03, R_bi=so3_exp(np.array([0.2, 0.1, 0.8])))
    nominal = constant_noise(cfg, 1, n)
    relaxed = nominal.copy()
    relaxed[..., 2] *= 50.0
    y_nominal = run_filter(gyro[None], acc[None], t, nominal, state0, cfg.P0[None], cfg).y_meas[0, -1, 0]
    y_relaxed = run_filter(gyro[None], acc[None], t, relaxed, state0, cfg.P0[None], cfg).y_meas[0, -1, 0]
    assert y_nominal < 0.5
    assert abs(y_relaxed - 1.2) < 0.02


# --- covariance over a long run ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_covariance_stays_symmetric_positive_semidefinite(mode):
    cfg = FilterConfig(acc_mode=mode)
    n, chunks = 60_000, 6  # 5 minutes of walking at 200 Hz per mode
    t, gyro, acc, state0, _ = synthetic_walk(n, mode, yaw_rate_rad_s=0.25, R_bi=so3_exp(np.array([0.5, -0.3, 2.0])),
                                             noise=2.0, seed=6)
    state, P = state0, cfg.P0[None]
    m = n // chunks
    for c in range(chunks):
        sl = slice(c * m, (c + 1) * m)
        out = run_filter(gyro[None, sl], acc[None, sl], t[sl], constant_noise(cfg, 1, m), state, P, cfg)
        state, P = out.state, out.P
        assert np.all(np.isfinite(out.P_diag)) and np.all(out.P_diag[:, 1:] > 0)
        np.testing.assert_array_equal(P, P.swapaxes(-1, -2))
        eig = np.linalg.eigvalsh(P[0])
        assert eig.min() > -1e-12 * eig.max()
    assert np.all(np.isfinite(out.p_w)) and np.all(np.isfinite(out.v_w))


# --- input checks -----------------------------------------------------------------------------------------------------------------
def test_bad_inputs_are_refused():
    cfg = FilterConfig()
    n = 50
    t, gyro, acc, state0, _ = synthetic_walk(n, "linear")
    g, a, nd, P0 = gyro[None], acc[None], constant_noise(cfg, 1, n), cfg.P0[None]
    with pytest.raises(ValueError, match="gyro_rad_s"):
        run_filter(gyro, a, t, nd, state0, P0, cfg)
    with pytest.raises(ValueError, match="acc_m_s2"):
        run_filter(g, a[:, :-1], t, nd, state0, P0, cfg)
    with pytest.raises(ValueError, match="noise_diag"):
        run_filter(g, a, t, nd[:, :-1], state0, P0, cfg)
    with pytest.raises(ValueError, match="t_s"):
        run_filter(g, a, t[:-1], nd, state0, P0, cfg)
    with pytest.raises(ValueError, match="increasing"):
        run_filter(g, a, t[::-1], nd, state0, P0, cfg)
    with pytest.raises(ValueError, match="rate_hz"):
        run_filter(g, a, 2 * t, nd, state0, P0, cfg)
    bad = g.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        run_filter(bad, a, t, nd, state0, P0, cfg)
    f = StreamingFilter(state0, P0, cfg)
    f.push(0.0, gyro[:1], acc[:1], cfg.N0[None])
    with pytest.raises(ValueError, match="increasing"):
        f.push(0.0, gyro[:1], acc[:1], cfg.N0[None])


def test_model_is_pluggable():
    cfg = FilterConfig()
    n = 200
    t, gyro, acc, state0, _ = synthetic_walk(n, "linear", ramp_s=1.0)
    out_default = run_filter(gyro[None], acc[None], t, constant_noise(cfg, 1, n), state0, cfg.P0[None], cfg)
    out_slow = run_filter(gyro[None], acc[None], t, constant_noise(cfg, 1, n), state0, cfg.P0[None], cfg,
                          model=BodyVelocityPseudo(cfg, v_fw0_m_s=np.array([0.7])))
    np.testing.assert_array_equal(out_slow.y_meas[0, 1:, 0], 0.7)
    np.testing.assert_array_equal(out_default.y_meas[0, 1:, 0], 0.0)
