"""Parity of the torch replica (pdr_learn.filter, pdr_learn.lie) with the NumPy filter, in float64.

Single functions on random states to 1e-12; whole runs on simulated walks (three placements in one batch,
2200 steps, a varying noise sequence) to 1e-9 in both acceleration modes.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pdr_core.filter import loop as np_loop
from pdr_core.filter import iekf as np_iekf
from pdr_core.filter import lie as np_lie
from pdr_core.filter import measurements as np_meas
from pdr_core.config import STATE_DIM, FilterConfig
from pdr_core.evaluation.reference import reference_initial_state
from pdr_core.sim import SimConfig, simulate_walk
from pdr_learn import filter as tf
from pdr_learn import lie as tl

MODES = ("linear", "raw")
F64 = torch.float64
START = 400  # the runs start 2 s into the walk, at a walking speed
STEPS = 2200


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def T(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=F64)


def to_torch_state(s: np_iekf.State) -> tf.State:
    return tf.State(*(T(x) for x in s))


def random_state(rng: np.random.Generator, B: int) -> np_iekf.State:
    return np_iekf.make_state(
        R_wi=np_lie.so3_exp(rng.normal(size=(B, 3))),
        v_w=1.5 * rng.normal(size=(B, 3)),
        p_w=2.0 * rng.normal(size=(B, 3)),
        bg=0.02 * rng.normal(size=(B, 3)),
        ba=0.2 * rng.normal(size=(B, 3)),
        R_bi=np_lie.so3_exp(0.5 * rng.normal(size=(B, 3))),
    )


def random_cov(rng: np.random.Generator, B: int) -> np.ndarray:
    L = 0.05 * rng.normal(size=(B, STATE_DIM, STATE_DIM))
    return L @ L.mT + 1e-6 * np.eye(STATE_DIM)


def assert_close(a_np, b_t, atol, what=""):
    b = b_t.detach().numpy()
    assert a_np.shape == b.shape, what
    err = np.max(np.abs(a_np - b) / np.maximum(1.0, np.abs(a_np)))
    assert err <= atol, f"{what}: {err:.3g} > {atol:g}"


# --- Lie helpers --------------------------------------------------------------------------------------------------
ANGLES = (0.0, 1e-9, 1e-5, 3e-3, 9.9e-3, 1.01e-2, 0.3, 2.0, 3.1)  # around the series threshold |phi| = 1e-2 too


@pytest.mark.parametrize("angle", ANGLES)
def test_exp_and_left_jacobian_match_numpy(angle):
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(5, 3))
    phi = angle * axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    R_np, J_np = np_lie.so3_exp_left_jacobian(phi)
    R_t, J_t = tl.so3_exp_left_jacobian(T(phi))
    assert_close(R_np, R_t, 1e-15, "exp")
    assert_close(J_np, J_t, 1e-15, "left Jacobian")
    assert_close(np_lie.so3_exp_small(phi), tl.so3_exp_small(T(phi)), 1e-15, "exp_small")
    xi = np.concatenate([phi, rng.normal(size=(5, 6))], axis=-1)
    assert_close(np_lie.se23_exp(xi), tl.se23_exp(T(xi)), 1e-14, "se23_exp")


def test_hat_orthonormalize_and_quaternions_match_numpy():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(4, 7, 3))
    assert_close(np_lie.skew(w), tl.hat(T(w)), 0.0, "hat")
    R = np_lie.so3_exp(rng.normal(size=(200, 3)) * np.array([[1.0], [3.0]]).repeat(100, 0))
    Rn = R + 1e-4 * rng.normal(size=R.shape)
    assert_close(np_lie.so3_orthonormalize(Rn), tl.so3_orthonormalize(T(Rn)), 1e-15, "orthonormalize")
    # rotations near each of Shepperd's four pivots (angles near pi about each axis included)
    R_pi = np_lie.so3_exp(np.concatenate([np.eye(3) * 3.1, rng.normal(size=(3, 3)) * 0.01], axis=0))
    for Rs in (R, R_pi):
        assert_close(np_lie.rot_to_quat(Rs), tl.rot_to_quat(T(Rs)), 1e-15, "rot_to_quat")
    q = rng.normal(size=(50, 4))
    assert_close(np_lie.quat_to_rot(q), tl.quat_to_rot(T(q)), 1e-15, "quat_to_rot")


# --- single filter functions --------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_propagate_and_covariance_match_numpy(mode):
    cfg = FilterConfig(acc_mode=mode)
    rng = np.random.default_rng(3)
    s = random_state(rng, 6)
    gyro, acc = rng.normal(size=(6, 3)), 3.0 * rng.normal(size=(6, 3))
    dt = rng.uniform(0.002, 0.02, 6)
    new_np, F_np, G_np = np_iekf.propagate(s, gyro, acc, dt, cfg)
    new_t, F_t, G_t = tf.propagate(to_torch_state(s), T(gyro), T(acc), T(dt), cfg)
    for name, a, b in zip(np_iekf.State._fields, new_np, new_t):
        assert_close(a, b, 1e-12, name)
    assert_close(F_np, F_t, 1e-12, "F")
    assert_close(G_np, G_t, 1e-12, "G")
    A_np, _ = np_iekf.error_jacobians(s, cfg.gravity_w)
    A_t, _ = tf.error_jacobians(to_torch_state(s), T(cfg.gravity_w))
    assert_close(A_np, A_t, 1e-12, "A")
    P = random_cov(rng, 6)
    assert_close(np_iekf.propagate_cov(P, F_np, G_np, cfg.Q, dt), tf.propagate_cov(T(P), F_t, G_t, T(cfg.Q), T(dt)), 1e-12, "P")
    # scalar dt is accepted the same way
    _, F1_np, _ = np_iekf.propagate(s, gyro, acc, 0.005, cfg)
    _, F1_t, _ = tf.propagate(to_torch_state(s), T(gyro), T(acc), 0.005, cfg)
    assert_close(F1_np, F1_t, 1e-12, "F, scalar dt")


def test_retract_matches_numpy_at_small_and_large_corrections():
    rng = np.random.default_rng(4)
    s = random_state(rng, 8)
    dx = rng.normal(size=(8, STATE_DIM)) * np.array([1e-9, 1e-5, 1e-3, 0.05, 0.5, 1.5, 2.5, 0.0])[:, None]
    for name, a, b in zip(np_iekf.State._fields, np_iekf.retract(s, dx), tf.retract(to_torch_state(s), T(dx))):
        assert_close(a, b, 1e-12, name)


def test_predict_and_update_match_numpy():
    cfg = FilterConfig()
    rng = np.random.default_rng(5)
    s = random_state(rng, 6)
    model_np, model_t = np_meas.BodyVelocityPseudo(cfg), tf.BodyVelocityPseudo(cfg)
    h_np, H_np = model_np.predict(s)
    h_t, H_t = model_t.predict(to_torch_state(s))
    assert_close(h_np, h_t, 1e-12, "h")
    assert_close(H_np, H_t, 1e-12, "H")
    P = random_cov(rng, 6)
    y = np.concatenate([rng.uniform(0, 2, (6, 1)), np.zeros((6, 2))], axis=1)
    for N in (rng.uniform(0.01, 5.0, (6, 3)), np.diag([0.3, 1.0, 2.0]) + 0.1 * np.ones((3, 3))[None].repeat(6, 0)):
        new_np, P_np, info_np = np_iekf.update(s, P, y, h_np, H_np, N)
        new_t, P_t, info_t = tf.update(to_torch_state(s), T(P), T(y), h_t, H_t, T(N))
        for name, a, b in zip(np_iekf.State._fields, new_np, new_t):
            assert_close(a, b, 1e-12, name)
        assert_close(P_np, P_t, 1e-12, "P")
        assert_close(info_np.S, info_t.S, 1e-12, "S")
        assert_close(info_np.innovation, info_t.innovation, 1e-12, "innovation")


def test_speed_memory_matches_numpy():
    cfg = FilterConfig(speed_window_s=0.05)  # K = 10
    rng = np.random.default_rng(6)
    s = random_state(rng, 3)
    mem_np = np_meas.init_speed_memory(s, 0.0, cfg)
    mem_t = tf.init_speed_memory(to_torch_state(s), 0.0, cfg)
    for n in range(1, 25):
        p = rng.normal(size=(3, 3))
        t = np.full(3, n / cfg.rate_hz)
        assert_close(np_meas.forward_speed(mem_np, p, t, cfg), tf.forward_speed(mem_t, T(p), T(t), cfg), 1e-12, f"speed {n}")
        mem_np = np_meas.push_speed_memory(mem_np, p, t)
        mem_t = tf.push_speed_memory(mem_t, T(p), T(t))
        assert mem_t.count == int(mem_np.count)
        # the same samples, oldest first (the NumPy ring buffer read from its head)
        order = (int(mem_np.head) + np.arange(mem_np.p_h_m.shape[1])) % mem_np.p_h_m.shape[1]
        if mem_t.count >= 10:
            assert_close(mem_np.p_h_m[:, order], torch.stack(list(mem_t.p_h_m), 1), 0.0, "stored positions")
            assert_close(mem_np.t_s[:, order], torch.stack(list(mem_t.t_s), 1), 0.0, "stored times")


# --- whole runs -----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def walks():
    """Three simulated recordings (placements, seeds, walks differ), a start state from the reference, a noise sequence."""
    seqs = []
    for placement, seed in (("hand", 11), ("pocket", 12), ("swinging", 13)):
        sim = SimConfig(duration_s=14.0, placement=placement, seed=seed, n_turns=1, n_stops=0, rest_start_s=0.5, rest_end_s=0.5)
        seqs.append(simulate_walk(sim)[0])
    inits = [reference_initial_state(s, START) for s in seqs]
    assert all(i.index == START for i in inits)
    sl = slice(START, START + STEPS)
    rng = np.random.default_rng(7)
    t = seqs[0].t_s[sl]
    u = (t - t[0])[None, :, None]
    # smooth log10 factors in [-2, 2]: a few random sinusoids per channel through tanh
    z = 2.0 * np.tanh(sum(rng.normal(size=(3, 1, 3)) * np.sin(2 * np.pi * rng.uniform(0.05, 1.5, (3, 1, 3)) * u + rng.uniform(0, 7, (3, 1, 3))) for _ in range(4)))
    cfg = FilterConfig()
    return {
        "t": t,
        "gyro": np.stack([s.gyro_rad_s[sl] for s in seqs]),
        "acc_lin": np.stack([s.acc_lin_m_s2[sl] for s in seqs]),
        "acc": np.stack([s.acc_m_s2[sl] for s in seqs]),
        "noise": cfg.N0 * 10.0**z,
        "state0": np_iekf.make_state(
            np.stack([i.R_wi for i in inits]), np.stack([i.v_w for i in inits]), np.stack([i.p_w for i in inits]),
            R_bi=np.stack([i.R_bi for i in inits]),
        ),
        "P0": np.repeat(cfg.P0[None], 3, axis=0),
    }


@pytest.mark.parametrize("mode", MODES)
def test_whole_run_matches_numpy(walks, mode):
    cfg = FilterConfig(acc_mode=mode)
    acc = walks["acc_lin"] if mode == "linear" else walks["acc"]
    w = walks
    assert w["noise"].min() < 0.1 * cfg.N0.min() and w["noise"].max() > 10 * cfg.N0.max()  # the noise really varies
    out_np = np_loop.run_filter(w["gyro"], acc, w["t"], w["noise"], w["state0"], w["P0"], cfg)
    out_t = tf.run_filter(T(w["gyro"]), T(acc), T(w["t"]), T(w["noise"]), to_torch_state(w["state0"]), T(w["P0"]), cfg)
    assert isinstance(out_t, tf.FilterOutput) and out_t._fields == out_np._fields
    assert np.all(np.isnan(out_np.y_meas[:, 0])) and torch.all(torch.isnan(out_t.y_meas[:, 0]))
    for name in np_loop.FilterOutput._fields:
        a, b = getattr(out_np, name), getattr(out_t, name)
        if name == "state":
            for field, x, y in zip(np_iekf.State._fields, a, b):
                assert_close(x, y, 1e-9, f"final {field}")
            continue
        if name == "y_meas":
            a, b = a[:, 1:], b[:, 1:]
        assert_close(a, b, 1e-9, name)
    # a real walk: the speed window filled and the filter moved (the comparison is not of near-constants)
    assert np.ptp(out_np.y_meas[:, 1001:, 0], axis=1).min() > 0.05
    assert np.linalg.norm(out_np.p_w[:, -1] - out_np.p_w[:, 0], axis=-1).min() > 2.0
