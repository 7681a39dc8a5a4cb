"""The velocity mode's optional yaw aiding from the phone's own orientation (pdr_core.model.velocity.DeviceYaw): its
Jacobian by finite differences, the fast loop against the reference loop (gates and recordings without it
included), the block path, the batch against the streamed run, and what it is for: a heading that does not drift
with a gyro bias about the vertical when the phone's orientation is right, and a gate that refuses a wrong one."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.filter.loop import run_filter, run_filter_checked
from pdr_core.filter.iekf import retract
from pdr_core.filter.lie import quat_to_rot, rot_to_quat, so3_exp
from pdr_core.filter.measurements import row_gain
from pdr_core.model.velocity import DeviceYaw, LearnedVelocity, dense_noise, device_yaw, device_yaw_offset, wrap_angle, yaw_of_rotation
from tests.test_fastfilter import assert_same, walks
from tests.test_velocity import _random_state, _velocity_inputs


def test_jacobian_by_finite_differences():
    """h = yaw(R_wi R_di^T) through the retraction, for phone orientations whose tilt differs from the filter's
    (H[R] is then not [0, 0, 1]); zero on every other block."""
    rng = np.random.default_rng(4)
    B = 5
    state = _random_state(B, rng)
    tilt = so3_exp(np.concatenate([0.3 * rng.normal(size=(B, 2)), rng.uniform(-3, 3, (B, 1))], axis=1))
    R_di = (tilt @ state.R_wi)[:, None]  # M = R_wi R_di^T = tilt^T: a yaw and a tilt of up to ~0.6 rad
    yaw = DeviceYaw(np.ones((B, 1), bool), R_di, np.zeros(B), 0.01, np.inf)
    h, innovation, H, var = yaw.predict(state.R_wi, None, 0)
    H_R = H[:, :3]
    assert np.all(H[:, 3:] == 0.0) and np.all(var == 0.01)
    np.testing.assert_allclose(h, yaw_of_rotation(state.R_wi @ R_di[:, 0].mT), atol=1e-12)
    np.testing.assert_allclose(innovation, wrap_angle(-h), atol=1e-12)
    assert np.abs(H_R[:, :2]).max() > 0.05  # the tilt terms are exercised
    eps = 1e-6
    for i in range(18):
        dx = np.zeros((B, 18))
        dx[:, i] = eps
        hp = yaw.predict(retract(state, dx).R_wi, None, 0)[0]
        hm = yaw.predict(retract(state, -dx).R_wi, None, 0)[0]
        fd = wrap_angle(hp - hm) / (2 * eps)
        np.testing.assert_allclose(fd, H_R[:, i] if i < 3 else 0.0, atol=1e-7, err_msg=f"column {i}")


def _with_yaw(model: LearnedVelocity, s0, every: int, std_deg: float, gate: float, jump_rad: float = 0.0):
    """``model`` with a yaw aiding whose phone orientation is the initial one turned by a constant yaw (the walks
    turn: updates far from it are gated), recording 1 off, recording 2 turned by ``jump_rad`` over its second half."""
    B, E_ = model.y_l.shape[:2]
    at = np.zeros((B, E_), bool)
    at[:, every - 1 :: every] = True
    at[1] = False
    R_di = np.broadcast_to(so3_exp(np.array([[0.0, 0.0, 0.7]])) @ s0.R_wi[:, None], (B, E_, 3, 3)).copy()
    R_di[2, E_ // 2 :] = so3_exp(np.array([[0.0, 0.0, jump_rad]])) @ R_di[2, E_ // 2 :]
    yaw0 = yaw_of_rotation(s0.R_wi @ R_di[:, 0].mT)
    return LearnedVelocity(model.ends, model.y_l, model.R_il, DeviceYaw(at, R_di, yaw0, np.radians(std_deg) ** 2, gate))


def _three_walks(cfg, seed: int, **yaw):
    """Three simulated walks in ``cfg``'s acceleration mode, random velocity measurements, and the yaw aiding."""
    gyro, acc, t, s0 = walks(["hand", "pocket", "swinging"], cfg.acc_mode)
    acc_raw = acc if cfg.acc_mode == "raw" else walks(["hand", "pocket", "swinging"], "raw")[1]
    B, N = gyro.shape[:2]
    base, noise_e = _velocity_inputs(gyro, acc_raw, B, seed)
    nd = dense_noise(N, base.ends, noise_e, cfg.N0)
    return gyro, acc, t, s0, nd, np.broadcast_to(cfg.P0, (B, 18, 18)).copy(), base, _with_yaw(base, s0, **yaw)


@pytest.mark.parametrize("mode", ["linear", "raw"])
def test_fast_loop_matches_reference(mode):
    cfg = FilterConfig(acc_mode=mode)
    gyro, acc, t, s0, nd, P0, base, model = _three_walks(cfg, 1, every=3, std_deg=5.0, gate=3.0, jump_rad=1.0)
    fast, h_fast = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg, model, True)
    ref, h_ref = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg, model, False)
    assert_same(fast, ref)
    assert h_fast.n_gated.tolist() == h_ref.n_gated.tolist()
    # the phone orientation given here is constant while these walks turn, so recordings 0 and 2 see both updates
    # and gated ones (2 more: its jump); recording 1 (off) none
    assert h_ref.n_gated[1] == 0 and h_ref.n_gated[2] > h_ref.n_gated[0] > 0
    # the aiding changed recordings 0 and 2 and left recording 1 (off) as without it
    plain = run_filter(gyro, acc, t, nd, s0, P0, cfg, model=base, fast=False)
    assert np.array_equal(ref.p_w[1], plain.p_w[1])
    assert np.abs(ref.q_wi_wxyz[0] - plain.q_wi_wxyz[0]).max() > 1e-4


def test_block_propagation_equals_step_by_step():
    cfg = mode_defaults("velocity").replace(backend="numpy")  # the NumPy loop's block paths
    gyro, acc, t, s0, nd, P0, _, model = _three_walks(cfg, 2, every=2, std_deg=3.0, gate=3.0, jump_rad=0.8)
    out_block, h_block = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg, model, True)
    out_step, h_step = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg.replace(numpy_block_max_b=0), model, True)
    assert_same(out_block, out_step, tol=1e-12)
    assert h_block.n_gated.tolist() == h_step.n_gated.tolist()


def _yaw_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(wrap_angle(yaw_of_rotation(R_est @ R_true.mT))))


def test_a_right_phone_orientation_stops_the_heading_drift_and_a_wrong_one_is_gated():
    """A gyro bias about the vertical (nothing else observes it) turns the heading steadily; with a phone
    orientation that is right up to a constant yaw, the aiding holds the heading; with one that jumps by 60 deg
    for a while (a magnetic disturbance), the gate refuses those updates and the heading stays close; with the gate's
    recovery (the default) the heading follows the wrong phone after 3 refusals and comes back once it is right."""
    from pdr_core.pipeline.init import initial_state
    from pdr_core.pipeline.run import run_sequences
    from pdr_core.sim import SimConfig, simulate_walk

    seq, truth = simulate_walk(SimConfig(duration_s=90.0, n_turns=3, placement="hand", seed=8))
    R_true = truth.R_wi
    # the phone's own orientation: the truth turned by a constant 40 deg about the vertical (its world frame)
    R_dev = so3_exp(np.array([[0.0, 0.0, np.radians(40.0)]])) @ R_true
    seq.q_device_wxyz = rot_to_quat(R_dev)
    # a gyro bias about the phone's z (held flat in the hand: about the vertical), 0.5 deg/s
    seq.gyro_rad_s = seq.gyro_rad_s + np.array([0.0, 0.0, np.radians(0.5)])
    adapter = _ExactVelocity(truth)
    seq.attrs["heading_reference"] = "magnetic north"  # as an importer says of a rotation vector
    # the phone's heading as it is (the window that holds it steady against the gyro: below)
    cfg = replace(mode_defaults("velocity"), device_gyro_bias_min_z=np.inf, speed_source="network", yaw_aid_std_deg=np.inf, yaw_aid_window_s=0.0)
    ini = initial_state(seq, "gt")
    i0 = ini.index
    yaw_err = {}
    for name, c in (("off", cfg), ("on", replace(cfg, yaw_aid_std_deg=3.0)), ("steady", replace(cfg, yaw_aid_std_deg=3.0, yaw_aid_window_s=30.0))):
        res = run_sequences([seq], adapter, c)[0]
        yaw_err[name] = _yaw_error_deg(quat_to_rot(res.est["q_wi"]), R_true[i0:])
    assert yaw_err["off"][-1] > 20.0, yaw_err["off"][-1]  # 0.5 deg/s for 90 s, less what tilt observes
    assert yaw_err["on"].max() < 5.0 and yaw_err["on"][-1] < 3.0, (yaw_err["on"].max(), yaw_err["on"][-1])
    # held steady against the gyro over 30 s on either side, the compass still stops the drift where the window is
    # whole; in the last 30 s the window is cut, and its mean lags the drift by up to the bias times 15 s (7.5 deg)
    t_run = seq.t_s[i0:] - seq.t_s[0]
    mid = (t_run > 30.0) & (t_run < 60.0)
    assert yaw_err["steady"][mid].max() < 3.0 and yaw_err["steady"].max() < 7.5, (yaw_err["steady"][mid].max(), yaw_err["steady"].max())
    # a disturbed phone orientation: 60 deg off between 30 and 60 s
    n = len(seq.t_s)
    bad = (seq.t_s - seq.t_s[0] > 30.0) & (seq.t_s - seq.t_s[0] < 60.0)
    R_bad = R_dev.copy()
    R_bad[bad] = so3_exp(np.array([[0.0, 0.0, np.radians(60.0)]])) @ R_dev[bad]
    seq.q_device_wxyz = rot_to_quat(R_bad)
    res = run_sequences([seq], adapter, replace(cfg, yaw_aid_std_deg=3.0, yaw_aid_recover_after=0))[0]
    err = _yaw_error_deg(quat_to_rot(res.est["q_wi"]), R_true[i0:])
    assert res.n_gated >= 25 and err.max() < 8.0, (res.n_gated, err.max(), n)
    # the default gate recovers after 3 refusals: a phone heading that stays wrong for 30 s without a change the
    # disturbance test sees is then followed, and left again once it is right (the price of not locking out)
    res = run_sequences([seq], adapter, replace(cfg, yaw_aid_std_deg=3.0))[0]
    err = _yaw_error_deg(quat_to_rot(res.est["q_wi"]), R_true[i0:])
    t = seq.t_s[i0:] - seq.t_s[0]
    assert err[(t > 40) & (t < 60)].max() > 20.0 and err[t > 75].max() < 8.0, (err[(t > 40) & (t < 60)].max(), err[t > 75].max())


class _ExactVelocity:
    """A velocity 'model' that returns the true velocity in L (the truth of a simulated walk) at every update."""

    mode = "velocity"

    def __init__(self, truth) -> None:
        self.truth = truth

    def describe(self) -> dict:
        return {"adapter": "exact"}

    def velocity_measurements(self, gyro_rad_s, acc_m_s2, gravity_i, cfg, rate_hz=None, ends=None):
        from pdr_core.model.velocity import recording_windows

        e, _, R_il = recording_windows(gyro_rad_s, acc_m_s2, rate_hz, 400, 20, gravity_i=gravity_i, ends=ends)
        n0 = len(self.truth.R_wi) - len(gyro_rad_s)  # the run's first sample in the truth
        R_wl = self.truth.R_wi[n0 + e] @ R_il
        v_l = (R_wl.mT @ self.truth.v_w[n0 + e][:, :, None])[:, :, 0]
        y = np.zeros((len(e), 3))
        y[:, :2] = v_l[:, :2]
        noise = np.zeros((len(e), 3))
        noise[:, :2] = 0.05**2
        noise[:, 2] = cfg.N0[2]
        return e, y, noise, R_il


def test_gate_recovery_takes_the_phone_after_a_run_of_refusals():
    """With ``recover_after = 2``, a recording whose every innovation lies outside the gate is refused twice, then
    taken twice (the gate off), then refused twice again; one whose innovations lie inside is always taken; the
    count goes on from a previous piece's ``gated_run``."""
    B = 2
    aid = DeviceYaw(np.ones((B, 8), bool), np.broadcast_to(np.eye(3), (B, 8, 3, 3)), np.zeros(B), 0.01, 3.0, recover_after=2)
    P = np.zeros((B, 18, 18))
    P[:, 2, 2] = 1e-4
    taken = []
    for e in range(8):
        R_wi = so3_exp(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.05]]))  # 57 deg off (outside), 3 deg off (inside)
        _, innovation, H, var = aid.predict(R_wi, None, e)
        _, _, take, gated = row_gain(P, H, innovation, var, aid.at[:, e, 0], aid.gate_sigmas)
        aid.count(0, take, gated)
        taken.append(take.tolist())
    assert [t[0] for t in taken] == [False, False, True, True, False, False, True, True]
    assert all(t[1] for t in taken)
    assert aid.n_gated[:, 0].tolist() == [4, 0] and aid.n_used[:, 0].tolist() == [4, 8]
    # a piece after one that left recording 0 one refusal short of recovering
    piece = DeviceYaw(np.ones((B, 2), bool), np.broadcast_to(np.eye(3), (B, 2, 3, 3)), np.zeros(B), 0.01, 3.0, recover_after=2, gated_run=[1, 0])
    assert np.isfinite(piece.gate_sigmas).all()
    piece.count(0, np.array([False, True]), np.array([True, False]))
    assert piece.gate_sigmas.tolist() == [np.inf, 3.0]
    # without recovery (0) the gate never opens
    never = DeviceYaw(np.ones((1, 3), bool), np.broadcast_to(np.eye(3), (1, 3, 3, 3)), np.zeros(1), 0.01, 3.0)
    for _ in range(5):
        never.count(0, np.array([False]), np.array([True]))
    assert never.gate_sigmas.tolist() == [3.0]
    with pytest.raises(ValueError, match="yaw_aid_recover_after"):
        FilterConfig(yaw_aid_recover_after=-1)


def test_device_yaw_rows_and_config():
    cfg = replace(mode_defaults("velocity"), yaw_aid_std_deg=5.0, yaw_aid_every=3)
    ends = np.arange(20, 400, 20)
    q = rot_to_quat(so3_exp(np.random.default_rng(0).normal(size=(400, 3))))
    at, R_di = device_yaw(q, ends, cfg)
    assert np.flatnonzero(at).tolist() == [2, 5, 8, 11, 14, 17]
    np.testing.assert_allclose(R_di, quat_to_rot(q[ends]), atol=1e-15)
    assert device_yaw_offset(np.eye(3), q[0]) == pytest.approx(float(yaw_of_rotation(quat_to_rot(q[:1])[0].T)))
    # a piece whose first update is the run's 5th: the same updates as the whole run
    at_piece = device_yaw(q, ends[4:], cfg, n_e=4)[0]
    assert np.array_equal(at_piece, at[4:])
    assert not device_yaw(None, ends, cfg)[0].any()
    assert not device_yaw(q, ends, mode_defaults("paper"))[0].any()  # off in the paper mode
    assert device_yaw(q, ends, mode_defaults("velocity"))[0].any()  # on by default in the velocity mode (where north-referenced)
    for bad in ({"yaw_aid_std_deg": 0.0}, {"yaw_aid_std_deg": float("nan")}, {"yaw_aid_every": 0}, {"yaw_aid_every": 1.5}, {"yaw_aid_gate_sigmas": -1.0}):
        with pytest.raises(ValueError, match="yaw_aid"):
            FilterConfig(**bad)
