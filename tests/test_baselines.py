"""Baselines and the walking direction, on synthetic data (fast)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pdr_core.evaluation import baselines as B
from pdr_core.evaluation.heading import phone_yaw, walking_direction
from pdr_core.filter.lie import rot_to_quat, so3_exp
from pdr_core.evaluation.reference import ReferenceInit, rot_z
from pdr_core.io.sequence import Sequence

RATE = 200.0


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def _rot_x(a):
    return so3_exp(np.array([a, 0.0, 0.0]))


def _rot_y(a):
    return so3_exp(np.array([0.0, a, 0.0]))


def gait(
    duration_s=60.0,
    f_step=1.8,
    walk_yaw=lambda t: 0.5 + 0.0 * t,
    offset=1.2,
    tilt=(0.5, 0.2),
    noise=0.05,
    seed=0,
    forward_leads=True,
):
    """A synthetic walk: the centre of mass vaults like an inverted pendulum.

    Per step (angular frequency w = 2 pi f_step): height ``H cos(w t)`` (top at mid-stance, so the vertical
    acceleration is lowest there), forward speed ``v0 - c cos(w t)`` (slowest at mid-stance), lateral sway
    ``S sin(w t / 2)`` once per stride. The phone is carried rigidly: body yaw = phone yaw + ``offset``.
    ``forward_leads=False`` flips the forward acceleration's phase (the opposite convention).

    Returns t (N,), acc_lin (N,3) phone frame, R_wi (N,3,3), the true offset (rad) from the phone's
    projected x axis to the walking direction.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * RATE)) / RATE
    w = 2 * np.pi * f_step
    H, c, S = 0.03, 0.15, 0.02
    a_fw = c * w * np.sin(w * t) * (1.0 if forward_leads else -1.0)
    a_up = -H * w**2 * np.cos(w * t) + 0.4 * np.cos(2 * w * t + 0.3)  # with a harmonic
    a_lat = -S * (w / 2) ** 2 * np.sin(w * t / 2)
    psi_b = walk_yaw(t)
    a_w = np.stack(
        [a_fw * np.cos(psi_b) - a_lat * np.sin(psi_b), a_fw * np.sin(psi_b) + a_lat * np.cos(psi_b), a_up], axis=1
    )
    # phone: yaw relative to the body, then a fixed tilt
    R_tilt = _rot_x(tilt[0]) @ _rot_y(tilt[1])
    R_wi = rot_z(psi_b - offset) @ R_tilt
    acc = np.einsum("nji,nj->ni", R_wi, a_w) + rng.normal(scale=noise, size=(len(t), 3))
    true_offset = float(_wrap(psi_b[0] - phone_yaw(R_wi[0])))
    return t, acc, R_wi, true_offset


# --- walking direction -------------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [-2.6, -1.0, 0.0, 0.8, 1.57, 3.0])
def test_walking_direction_recovers_the_offset(offset):
    t, acc, R, true = gait(duration_s=12.0, offset=offset, seed=int(10 * offset) % 7)
    est, conf = walking_direction(acc, R, RATE, 10.0)
    assert abs(_wrap(est - true)) < np.deg2rad(3.0)
    assert conf > 0.5


def test_front_back_comes_from_the_gait_phase():
    # the same walk with the forward acceleration lagging the bounce reads as walking backwards
    _, acc, R, true = gait(duration_s=12.0, offset=0.7, forward_leads=False)
    est, _ = walking_direction(acc, R, RATE, 10.0)
    assert abs(_wrap(est - true - np.pi)) < np.deg2rad(3.0)


def test_walking_direction_is_unaffected_by_turns():
    # the walker turns by 90 degrees over the window, the phone held the same way
    _, acc, R, true = gait(duration_s=10.0, offset=-0.9, walk_yaw=lambda t: 0.3 + np.pi / 2 * t / 10.0)
    est, conf = walking_direction(acc, R, RATE, 10.0)
    assert abs(_wrap(est - true)) < np.deg2rad(5.0)
    assert conf > 0.4


def test_walking_direction_of_a_still_phone_has_no_confidence():
    rng = np.random.default_rng(4)
    n = int(10 * RATE)
    acc = rng.normal(scale=0.05, size=(n, 3))
    R = np.tile(_rot_x(0.4), (n, 1, 1))
    _, conf = walking_direction(acc, R, RATE, 10.0)
    assert conf < 0.1
    # a window too short for any step
    assert walking_direction(acc[:100], R[:100], RATE, 10.0) == (0.0, 0.0)
    with pytest.raises(ValueError):
        walking_direction(acc, R[:10], RATE, 10.0)


# --- baselines -----------------------------------------------------------------------------------------


def _init(R_wi, p=(1.0, 2.0, 0.8), v=(0.0, 0.0, 0.0), index=0, t0=0.0):
    R_wi = np.asarray(R_wi, dtype=float)
    v = np.asarray(v, dtype=float)
    R_wb = rot_z(np.arctan2(v[1], v[0]))
    return ReferenceInit(index=index, t_s=t0, R_wi=R_wi, v_w=v, p_w=np.asarray(p, float), R_wb=R_wb, R_bi=R_wi.T @ R_wb)


def _seq(t, gyro, acc, q_dev=None):
    return Sequence(t_s=t, gyro_rad_s=gyro, acc_lin_m_s2=acc, q_device_wxyz=q_dev, attrs={"rate_hz": RATE}, name="synthetic")


def test_still_phone_all_baselines_stay_put():
    rng = np.random.default_rng(1)
    n = int(60 * RATE)
    t = np.arange(n) / RATE
    R0 = _rot_x(0.3) @ _rot_y(-0.2)
    q = np.tile(rot_to_quat(R0), (n, 1))
    init = _init(R0, index=100, t0=t[100])
    still = _seq(t, np.zeros((n, 3)), np.zeros((n, 3)), q)
    for f in (B.standing_still, B.double_integration, B.step_heading_pdr):
        p = f(still, init)
        assert p.shape == (n - 100, 3)
        np.testing.assert_allclose(p, np.tile(init.p_w, (n - 100, 1)), atol=1e-12)
    # with sensor noise the step detector finds nothing and PDR stays put
    noisy = _seq(t, rng.normal(scale=0.01, size=(n, 3)), rng.normal(scale=0.05, size=(n, 3)), q)
    idx, _ = B.detect_steps(B.step_signal(noisy.acc_lin_m_s2, np.tile(R0, (n, 1, 1))), RATE)
    assert len(idx) == 0
    np.testing.assert_allclose(B.step_heading_pdr(noisy, init), np.tile(init.p_w, (n - 100, 1)), atol=1e-12)


def test_double_integration_reproduces_a_consistent_motion():
    # constant turn rate about a tilted axis, constant world acceleration: exact discrete solution
    n = 24_000
    t = np.arange(n) / RATE
    dt = 1.0 / RATE
    omega = np.array([0.1, -0.3, 0.7])
    R0 = _rot_x(0.4)
    R = R0 @ so3_exp(omega[None, :] * t[:, None])
    a_w = np.array([0.02, -0.01, 0.005])
    acc = np.einsum("nji,j->ni", R, a_w)  # R^T a_w
    v0, p0 = np.array([0.5, -0.2, 0.0]), np.array([1.0, 2.0, 0.8])
    seq = _seq(t, np.tile(omega, (n, 1)), acc)
    t0 = time.perf_counter()
    p = B.double_integration(seq, _init(R0, p=p0, v=v0))
    assert time.perf_counter() - t0 < 2.0
    k = np.arange(n)[:, None]
    want = p0 + v0 * k * dt + a_w * dt**2 * k * (k - 1) / 2
    np.testing.assert_allclose(p, want, atol=1e-8)
    np.testing.assert_allclose(B.integrate_gyro(seq.gyro_rad_s, t, R0)[-1], R[-1], atol=1e-10)


def test_double_integration_matches_the_recursion_step_by_step():
    rng = np.random.default_rng(2)
    n = 3000
    t = np.cumsum(np.full(n, 1.0 / RATE)) + 5.0
    gyro = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    acc = rng.normal(scale=0.5, size=(n, 3))
    R0 = _rot_y(0.3) @ _rot_x(-1.0)
    init = _init(R0, p=(0.2, 0.1, 1.0), v=(0.3, 0.4, 0.0), index=700, t0=t[700])
    p = B.double_integration(_seq(t, gyro, acc), init)
    Rk, vk, pk = init.R_wi.copy(), init.v_w.copy(), init.p_w.copy()
    want = [pk.copy()]
    for i in range(700, n - 1):
        dt = t[i + 1] - t[i]
        Rk, vk, pk = Rk @ so3_exp(gyro[i] * dt), vk + Rk @ acc[i] * dt, pk + vk * dt
        want.append(pk.copy())
    np.testing.assert_allclose(p, np.array(want), atol=1e-10)


@pytest.mark.parametrize("f_step", [1.8, 1.4, 2.3])
def test_step_detection_counts_the_steps(f_step):
    _, acc, R, _ = gait(duration_s=60.0, f_step=f_step, noise=0.3, seed=3)
    idx, swing = B.detect_steps(B.step_signal(acc, R), RATE)
    assert abs(len(idx) - 60.0 * f_step) <= 2
    assert np.all(np.diff(idx) >= B.STEP_MIN_INTERVAL_S * RATE)
    assert np.all(swing >= B.STEP_MIN_SWING_M_S2)


def test_pdr_heads_the_right_way():
    """A phone not held in front (tilted 80 deg: in a pocket, at the ear) walks at the offset that
    walking_direction finds."""
    walk_yaw, offset = 0.6, 1.3  # walking direction in the reference world; phone-to-walk offset
    t, acc, R_wi, _ = gait(duration_s=40.0, walk_yaw=lambda t: walk_yaw + 0.0 * t, offset=offset, tilt=(1.4, 0.2), seed=5)
    assert not B.held_in_front(R_wi)
    n = len(t)
    # the phone's own world frame is yawed by 70 degrees from the reference world
    R_dev = rot_z(np.deg2rad(-70.0)) @ R_wi
    seq = _seq(t, np.zeros((n, 3)), acc, rot_to_quat(R_dev))
    init = _init(R_wi[0], p=(1.0, -2.0, 0.9))
    p = B.step_heading_pdr(seq, init)
    assert p.shape == (n, 3)
    np.testing.assert_allclose(p[0], init.p_w)
    d = p[-1, :2] - p[0, :2]
    assert abs(_wrap(np.arctan2(d[1], d[0]) - walk_yaw)) < np.deg2rad(5.0)
    # one step of plausible length per detected step, height constant
    n_steps = len(B.detect_steps(B.step_signal(acc, R_wi), RATE)[0])
    assert abs(n_steps - 40 * 1.8) <= 2
    assert 0.4 < np.linalg.norm(d) / n_steps < 1.0
    np.testing.assert_allclose(p[:, 2], 0.9)
    # progress is monotone along the walking direction (interpolated between steps)
    along = (p[:, :2] - p[0, :2]) @ np.array([np.cos(walk_yaw), np.sin(walk_yaw)])
    assert np.all(np.diff(along) >= -1e-12)


def test_pdr_of_a_phone_held_in_front_follows_its_top_edge():
    """A phone held in front (screen up, pitched up to 60 deg) walks where its top edge points, 90 deg from its x
    axis, whatever walking_direction would make of the gait: here a gait whose forward acceleration lags (the other
    phase convention), which turns walking_direction's reading round by 180 deg."""
    walk_yaw = 0.6
    for tilt in ((0.3, 0.05), (1.0, 0.0)):
        t, acc, R_wi, true_offset = gait(duration_s=40.0, walk_yaw=lambda t: walk_yaw + 0.0 * t, offset=0.5 * np.pi, tilt=tilt, seed=6, forward_leads=False)
        assert B.held_in_front(R_wi) and abs(_wrap(true_offset - 0.5 * np.pi)) < 0.06
        got, _ = B.walking_direction(acc[:2000], R_wi[:2000], RATE, 10.0)
        assert abs(_wrap(got - true_offset)) > np.radians(150)  # what the offset's estimate would have done
        seq = _seq(t, np.zeros((len(t), 3)), acc, rot_to_quat(R_wi))
        d = B.step_heading_pdr(seq, _init(R_wi[0]))[-1, :2]
        assert abs(_wrap(np.arctan2(d[1], d[0]) - walk_yaw)) < np.deg2rad(4.0), tilt
    assert not B.held_in_front(np.array([rot_z(0.3) @ _rot_x(np.radians(75.0))] * 3))  # past FLAT_TILT_DEG
    assert not B.held_in_front(np.array([_rot_x(np.pi)] * 3))  # face down


def test_pdr_needs_the_device_orientation():
    n = 1000
    t = np.arange(n) / RATE
    with pytest.raises(ValueError, match="q_device"):
        B.step_heading_pdr(_seq(t, np.zeros((n, 3)), np.zeros((n, 3))), _init(np.eye(3)))
