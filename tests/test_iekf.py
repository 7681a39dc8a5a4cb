"""The invariant EKF maths: SE_2(3), retraction, Jacobians by finite differences, analytic cases, update."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from pdr_core.config import NOISE_DIM, STATE_DIM, ErrorState as E, FilterConfig, ProcessNoise as W
from pdr_core.filter.iekf import error_jacobians, local_error, make_state, propagate, propagate_cov, retract, update
from pdr_core.filter.lie import (
    se23_exp,
    se23_log,
    skew,
    so3_exp,
    so3_exp_small,
    so3_exp_left_jacobian,
    so3_left_jacobian,
    so3_left_jacobian_inv,
    so3_log,
    so3_orthonormalize,
)
from pdr_core.filter.measurements import BodyVelocityPseudo

MODES = ("linear", "raw")


def random_state(rng: np.random.Generator, B: int = 1):
    return make_state(
        R_wi=so3_exp(rng.normal(size=(B, 3))),
        v_w=1.5 * rng.normal(size=(B, 3)),
        p_w=2.0 * rng.normal(size=(B, 3)),
        bg=0.02 * rng.normal(size=(B, 3)),
        ba=0.2 * rng.normal(size=(B, 3)),
        R_bi=so3_exp(0.5 * rng.normal(size=(B, 3))),
    )


def tile_state(state, n: int):
    return type(state)(*(np.repeat(x, n, axis=0) for x in state))


def state_close(a, b, atol):
    return all(np.allclose(x, y, rtol=0, atol=atol) for x, y in zip(a, b))


def rot_z(yaw_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.zeros(np.shape(yaw_rad) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


# --- SO(3) / SE_2(3) ----------------------------------------------------------------------------------------------
def se23_hat(xi: np.ndarray) -> np.ndarray:
    T = np.zeros(xi.shape[:-1] + (5, 5))
    T[..., :3, :3] = skew(xi[..., :3])
    T[..., :3, 3] = xi[..., 3:6]
    T[..., :3, 4] = xi[..., 6:9]
    return T


@pytest.mark.parametrize("angle", [0.0, 1e-160, 1e-7, 1e-3, 0.0099, 0.0101, 0.5, 2.0, 3.0])
def test_se23_exp_matches_matrix_exponential(angle):
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(20, 9))
    axis = xi[:, :3] / np.linalg.norm(xi[:, :3], axis=-1, keepdims=True)
    xi[:, :3] = angle * axis
    T = se23_exp(xi)
    T_ref = np.stack([scipy.linalg.expm(X) for X in se23_hat(xi)])
    np.testing.assert_allclose(T, T_ref, rtol=0, atol=1e-13)
    np.testing.assert_allclose(se23_log(T), xi, rtol=0, atol=1e-9 if angle > 2.5 else 1e-12)


def test_left_jacobian_by_finite_differences_and_inverse():
    rng = np.random.default_rng(2)
    for scale in (1e-6, 1e-2, 1.0, 2.5):
        phi = scale * rng.normal(size=(10, 3))
        J = so3_left_jacobian(phi)
        eps = 1e-6
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            # exp(phi + d) = exp(J d) exp(phi) to first order
            col = (so3_log(so3_exp(phi + d) @ so3_exp(phi).swapaxes(-1, -2)) - so3_log(so3_exp(phi - d) @ so3_exp(phi).swapaxes(-1, -2))) / (2 * eps)
            np.testing.assert_allclose(col, J[:, :, k], rtol=0, atol=1e-8)
        np.testing.assert_allclose(so3_left_jacobian_inv(phi) @ J, np.broadcast_to(np.eye(3), J.shape), rtol=0, atol=1e-12)
        R, J2 = so3_exp_left_jacobian(phi)
        np.testing.assert_allclose(R, so3_exp(phi), rtol=0, atol=1e-15)
        np.testing.assert_allclose(so3_exp_small(phi), so3_exp(phi), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(J2, J)


def test_orthonormalize_removes_small_errors_and_keeps_rotations():
    rng = np.random.default_rng(3)
    R = so3_exp(rng.normal(size=(50, 3)))
    R_bad = R + 1e-7 * rng.normal(size=R.shape)
    R_fixed = so3_orthonormalize(R_bad)
    err0 = np.abs(R_bad.swapaxes(-1, -2) @ R_bad - np.eye(3)).max()
    err = np.abs(R_fixed.swapaxes(-1, -2) @ R_fixed - np.eye(3)).max()
    assert err0 > 1e-7 and err < 1e-11  # quadratic convergence
    assert np.abs(R_fixed - R).max() < 1e-6  # stays the nearby rotation
    np.testing.assert_allclose(so3_orthonormalize(R), R, rtol=0, atol=1e-15)


# --- retraction -----------------------------------------------------------------------------------------------------
def test_retract_local_error_round_trip():
    rng = np.random.default_rng(4)
    x = random_state(rng, 30)
    dx = rng.normal(size=(30, STATE_DIM)) * np.r_[[0.8] * 3, [1.0] * 6, [0.05] * 6, [0.8] * 3]
    np.testing.assert_allclose(local_error(retract(x, dx), x), dx, rtol=0, atol=1e-11)
    y = random_state(rng, 30)
    assert state_close(retract(x, local_error(y, x)), y, 1e-11)
    np.testing.assert_allclose(local_error(x, x), 0.0, rtol=0, atol=1e-14)


def test_retract_is_the_se23_exponential_on_the_left():
    rng = np.random.default_rng(5)
    x = random_state(rng, 10)
    dx = rng.normal(size=(10, STATE_DIM))
    X = np.tile(np.eye(5), (10, 1, 1))
    X[:, :3, :3], X[:, :3, 3], X[:, :3, 4] = x.R_wi, x.v_w, x.p_w
    X_new = se23_exp(dx[:, :9]) @ X
    r = retract(x, dx)
    np.testing.assert_allclose(r.R_wi, X_new[:, :3, :3], rtol=0, atol=1e-13)
    np.testing.assert_allclose(r.v_w, X_new[:, :3, 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.p_w, X_new[:, :3, 4], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.bg, x.bg + dx[:, E.BG], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.ba, x.ba + dx[:, E.BA], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.R_bi, x.R_bi @ so3_exp(dx[:, E.RBI]), rtol=0, atol=1e-13)


def test_retract_reorthonormalises_rotations():
    rng = np.random.default_rng(6)
    x = random_state(rng, 5)
    drift = 1e-8 * rng.normal(size=(5, 3, 3))
    x = x._replace(R_wi=x.R_wi + drift, R_bi=x.R_bi - drift)
    r = retract(x, np.zeros((5, STATE_DIM)))
    for R in (r.R_wi, r.R_bi):
        assert np.abs(R.swapaxes(-1, -2) @ R - np.eye(3)).max() < 1e-14


# --- Jacobians by finite differences ----------------------------------------------------------------------------------
DT_S = 1e-4
EPS = 1e-6


def imu_sample(rng, B=1):
    return 0.8 * rng.normal(size=(B, 3)), 3.0 * rng.normal(size=(B, 3))


def propagate_with_noise(x, gyro, acc, dt, cfg, w):
    """The noise model G refers to: gyro and acc noise added to the inputs, then the three random walks."""
    new, _, _ = propagate(x, gyro + w[:, W.GYRO], acc + w[:, W.ACC], dt, cfg)
    return new._replace(
        bg=new.bg + w[:, W.BG_WALK] * dt,
        ba=new.ba + w[:, W.BA_WALK] * dt,
        R_bi=new.R_bi @ so3_exp(w[:, W.RBI_WALK] * dt),
    )


def fd_transition(x, gyro, acc, dt, cfg):
    """Phi (18, 18): columns = central differences of the propagated error for errors eps e_k at the input."""
    ref, _, _ = propagate(x, gyro, acc, dt, cfg)
    n = STATE_DIM
    xs = tile_state(x, 2 * n)
    dx = np.concatenate([EPS * np.eye(n), -EPS * np.eye(n)])
    out, _, _ = propagate(retract(xs, dx), np.repeat(gyro, 2 * n, 0), np.repeat(acc, 2 * n, 0), dt, cfg)
    err = local_error(out, tile_state(ref, 2 * n))
    return ((err[:n] - err[n:]) / (2 * EPS)).T


def fd_noise(x, gyro, acc, dt, cfg):
    """G (18, 15) by central differences: propagated error per unit noise and unit time."""
    ref, _, _ = propagate(x, gyro, acc, dt, cfg)
    m = NOISE_DIM
    w = np.concatenate([EPS * np.eye(m), -EPS * np.eye(m)])
    out = propagate_with_noise(tile_state(x, 2 * m), np.repeat(gyro, 2 * m, 0), np.repeat(acc, 2 * m, 0), dt, cfg, w)
    err = local_error(out, tile_state(ref, 2 * m))
    return ((err[:m] - err[m:]) / (2 * EPS * dt)).T


def transition_error(F, Phi, dt):
    """Largest mismatch in the continuous dynamics, ``|(Phi - I)/dt - (F - I)/dt|``."""
    return np.abs((Phi - F) / dt).max()


@pytest.mark.parametrize("mode", MODES)
def test_F_matches_finite_differences(mode):
    cfg = FilterConfig(acc_mode=mode)
    rng = np.random.default_rng(10)
    for _ in range(3):
        x = random_state(rng)
        gyro, acc = imu_sample(rng)
        _, F, _ = propagate(x, gyro, acc, DT_S, cfg)
        Phi = fd_transition(x, gyro, acc, DT_S, cfg)
        # the first-order F differs from the discrete transition by O(dt^2): O(dt) in A units
        assert transition_error(F[0], Phi, DT_S) < 1e-2


@pytest.mark.parametrize("mode", MODES)
def test_F_error_is_second_order_in_dt(mode):
    cfg = FilterConfig(acc_mode=mode)
    rng = np.random.default_rng(11)
    x = random_state(rng)
    gyro, acc = imu_sample(rng)
    errs = []
    for dt in (1e-3, 2e-3):
        _, F, _ = propagate(x, gyro, acc, dt, cfg)
        errs.append(np.abs(fd_transition(x, gyro, acc, dt, cfg) - F[0]).max())
    assert 3.0 < errs[1] / errs[0] < 5.0


# (row block, column block, how to corrupt A there): each must be detected by the check above
CORRUPTIONS = [
    (E.R, E.BG, "flip"),
    (E.V, E.BG, "flip"),
    (E.V, E.BA, "flip"),
    (E.P, E.V, "zero"),
    (E.P, E.BG, "flip"),
    (E.V, E.R, "wrong_gravity_sign"),
]


@pytest.mark.parametrize(
    "mode, rows, cols, how",
    [(m, r, c, h) for m in MODES for r, c, h in CORRUPTIONS if m == "raw" or h != "wrong_gravity_sign"],
)
def test_F_check_detects_a_wrong_block(mode, rows, cols, how):
    cfg = FilterConfig(acc_mode=mode)
    rng = np.random.default_rng(12)
    x = random_state(rng)
    gyro, acc = imu_sample(rng)
    _, F, _ = propagate(x, gyro, acc, DT_S, cfg)
    Phi = fd_transition(x, gyro, acc, DT_S, cfg)
    A = (F[0] - np.eye(STATE_DIM)) / DT_S
    if how == "flip":
        A[rows, cols] *= -1
    elif how == "zero":
        A[rows, cols] = 0.0
    else:
        A[rows, cols] = -skew(FilterConfig(acc_mode="raw").gravity_w)
    assert transition_error(np.eye(STATE_DIM) + A * DT_S, Phi, DT_S) > 0.3


def test_F_has_the_gravity_block_only_in_raw_mode():
    rng = np.random.default_rng(13)
    x = random_state(rng)
    A_lin, _ = error_jacobians(x, FilterConfig(acc_mode="linear").gravity_w)
    A_raw, _ = error_jacobians(x, FilterConfig(acc_mode="raw").gravity_w)
    np.testing.assert_array_equal(A_lin[0, E.V, E.R], 0.0)
    np.testing.assert_allclose(A_raw[0, E.V, E.R], skew(np.array([0.0, 0.0, -9.81])), rtol=0, atol=0)


@pytest.mark.parametrize("mode", MODES)
def test_G_matches_finite_differences(mode):
    cfg = FilterConfig(acc_mode=mode)
    rng = np.random.default_rng(14)
    for _ in range(3):
        x = random_state(rng)
        gyro, acc = imu_sample(rng)
        _, _, G = propagate(x, gyro, acc, DT_S, cfg)
        G_fd = fd_noise(x, gyro, acc, DT_S, cfg)
        assert np.abs(G_fd - G[0]).max() < 1e-2
        for rows, cols in ((E.V, W.GYRO), (E.P, W.GYRO), (E.V, W.ACC), (E.RBI, W.RBI_WALK)):
            G_bad = G[0].copy()
            G_bad[rows, cols] *= -1
            assert np.abs(G_fd - G_bad).max() > 0.3


def test_H_matches_finite_differences_exactly():
    model = BodyVelocityPseudo(FilterConfig())
    rng = np.random.default_rng(15)
    x = random_state(rng, 4)
    h, H = model.predict(x)
    np.testing.assert_allclose(h, model.h(x), rtol=0, atol=0)
    np.testing.assert_allclose(H, model.jacobian(x), rtol=0, atol=0)
    np.testing.assert_allclose(h, ((x.R_wi @ x.R_bi).swapaxes(-1, -2) @ x.v_w[..., None])[..., 0], rtol=0, atol=1e-14)
    eps = 1e-5
    for b in range(4):
        xb = tile_state(type(x)(*(a[b : b + 1] for a in x)), 2 * STATE_DIM)
        dx = np.concatenate([eps * np.eye(STATE_DIM), -eps * np.eye(STATE_DIM)])
        hs = model.h(retract(xb, dx))
        H_fd = ((hs[:STATE_DIM] - hs[STATE_DIM:]) / (2 * eps)).T
        np.testing.assert_allclose(H_fd, H[b], rtol=0, atol=1e-6)
        H_bad = H[b].copy()
        H_bad[:, E.RBI] *= -1
        assert np.abs(H_fd - H_bad).max() > 0.1


# --- analytic propagation cases -----------------------------------------------------------------------------------------
def test_still_phone_with_zero_input_stays_exactly_at_rest():
    cfg = FilterConfig(acc_mode="linear")
    rng = np.random.default_rng(20)
    x0 = make_state(so3_exp(rng.normal(size=(3, 3))), np.zeros((3, 3)), rng.normal(size=(3, 3)))
    x = x0
    zero = np.zeros((3, 3))
    for _ in range(2000):
        x, _, _ = propagate(x, zero, zero, 0.005, cfg)
    np.testing.assert_array_equal(x.v_w, 0.0)
    np.testing.assert_array_equal(x.p_w, x0.p_w)
    np.testing.assert_array_equal(x.R_wi, x0.R_wi)


def test_raw_mode_still_phone_measuring_gravity_up_keeps_zero_velocity():
    cfg = FilterConfig(acc_mode="raw")
    rng = np.random.default_rng(21)
    R0 = so3_exp(rng.normal(size=(3, 3)))
    x = make_state(R0, np.zeros((3, 3)), np.zeros((3, 3)))
    # specific force of a phone at rest: +g up, in the IMU frame
    acc_i = (R0.swapaxes(-1, -2) @ np.array([0.0, 0.0, cfg.gravity_m_s2]))
    for _ in range(2000):
        x, _, _ = propagate(x, np.zeros((3, 3)), acc_i, 0.005, cfg)
    assert np.abs(x.v_w).max() < 1e-12
    assert np.abs(x.p_w).max() < 1e-12
    # the same input in linear mode is an acceleration of g: the velocity grows
    y = make_state(R0, np.zeros((3, 3)), np.zeros((3, 3)))
    for _ in range(200):
        y, _, _ = propagate(y, np.zeros((3, 3)), acc_i, 0.005, FilterConfig(acc_mode="linear"))
    np.testing.assert_allclose(y.v_w[:, 2], cfg.gravity_m_s2 * 1.0, rtol=1e-12)


def test_constant_turn_rate_integrates_exactly():
    cfg = FilterConfig()
    rng = np.random.default_rng(22)
    R0 = so3_exp(rng.normal(size=(2, 3)))
    bg = np.array([[0.0, 0.0, 0.05], [0.01, -0.02, 0.0]])
    w_z = 0.7  # rad/s about the IMU z axis, after the bias
    gyro = np.array([0.0, 0.0, w_z]) + bg
    x = make_state(R0, np.zeros((2, 3)), np.zeros((2, 3)), bg=bg)
    dt, n = 0.005, 4000
    for _ in range(n):
        x, _, _ = propagate(x, gyro, np.zeros((2, 3)), dt, cfg)
    t = n * dt
    np.testing.assert_allclose(x.R_wi, R0 @ rot_z(np.array(w_z * t)), rtol=0, atol=1e-9)


def test_constant_turn_yaw_from_level_start():
    cfg = FilterConfig()
    x = make_state(np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3)))
    w_z, dt = 0.3, 0.005
    yaws = []
    for k in range(1, 1001):
        x, _, _ = propagate(x, np.array([[0.0, 0.0, w_z]]), np.zeros((1, 3)), dt, cfg)
        yaws.append(np.arctan2(x.R_wi[0, 1, 0], x.R_wi[0, 0, 0]))
    t = dt * np.arange(1, 1001)
    np.testing.assert_allclose(np.unwrap(yaws), w_z * t, rtol=0, atol=1e-9)


# --- covariance and update --------------------------------------------------------------------------------------------
def test_propagate_cov_formula_and_scalar_dt():
    rng = np.random.default_rng(30)
    cfg = FilterConfig()
    x = random_state(rng, 2)
    gyro, acc = imu_sample(rng, 2)
    _, F, G = propagate(x, gyro, acc, 0.005, cfg)
    L = rng.normal(size=(2, STATE_DIM, STATE_DIM))
    P = L @ L.swapaxes(-1, -2)
    P1 = propagate_cov(P, F, G, cfg.Q, 0.005)
    ref = np.stack([F[b] @ P[b] @ F[b].T + G[b] @ cfg.Q @ G[b].T * 0.005 for b in range(2)])
    np.testing.assert_allclose(P1, ref, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(propagate_cov(P, F, G, cfg.Q, np.array([0.005, 0.005])), P1, rtol=0, atol=0)


def test_update_matches_textbook_kalman_and_diagonal_noise():
    rng = np.random.default_rng(31)
    model = BodyVelocityPseudo(FilterConfig())
    x = random_state(rng, 3)
    L = 0.1 * rng.normal(size=(3, STATE_DIM, STATE_DIM))
    P = L @ L.swapaxes(-1, -2) + 1e-4 * np.eye(STATE_DIM)
    h, H = model.predict(x)
    y = h + rng.normal(size=(3, 3))
    n_diag = np.array([3.0, 2.0, 0.2]) * rng.uniform(0.5, 2.0, size=(3, 3))
    xd, Pd, info_d = update(x, P, y, h, H, n_diag)
    N = n_diag[:, :, None] * np.eye(3)
    xf, Pf, info_f = update(x, P, y, h, H, N)
    assert state_close(xd, xf, 0.0)
    np.testing.assert_array_equal(Pd, Pf)
    for b in range(3):
        S = H[b] @ P[b] @ H[b].T + N[b]
        K = P[b] @ H[b].T @ np.linalg.inv(S)
        np.testing.assert_allclose(info_d.S[b], S, rtol=1e-12)
        np.testing.assert_allclose(info_d.innovation[b], y[b] - h[b], rtol=0, atol=0)
        # with the optimal gain the Joseph form equals (I - K H) P
        np.testing.assert_allclose(Pd[b], (np.eye(STATE_DIM) - K @ H[b]) @ P[b], rtol=0, atol=1e-12)
        np.testing.assert_allclose(local_error(type(x)(*(a[b : b + 1] for a in xd)), type(x)(*(a[b : b + 1] for a in x)))[0], K @ (y[b] - h[b]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(Pd, Pd.swapaxes(-1, -2))
    assert np.linalg.eigvalsh(Pd).min() > 0
    # the update shrinks the uncertainty of what is observed
    assert np.all(np.diagonal(H @ Pd @ H.swapaxes(-1, -2), axis1=1, axis2=2) < np.diagonal(H @ P @ H.swapaxes(-1, -2), axis1=1, axis2=2))
