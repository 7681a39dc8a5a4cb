"""The walk simulator: exact consistency with the filter's recursions, walker and gait, placements, noise."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.config import FilterConfig
from pdr_core.filter.lie import quat_to_rot, so3_exp, so3_log
from pdr_core.io.sequence import read_sequence, validate, write_sequence
from pdr_core.sim import PLACEMENTS, SimConfig, simulate_walk

G = FilterConfig().gravity_m_s2


def _integrate(seq, R0, v0, p0):
    """The filter's discrete propagation with zero biases: R, v, p per sample, (N,3,3), (N,3), (N,3)."""
    dt = 1.0 / seq.attrs["rate_hz"]
    E = so3_exp(seq.gyro_rad_s * dt)
    R = np.empty((len(seq), 3, 3))
    R[0] = R0
    for k in range(len(seq) - 1):  # R_{n+1} = R_n exp(gyro_n dt)
        R[k + 1] = R[k] @ E[k]
    dv = np.einsum("nij,nj->ni", R, seq.acc_lin_m_s2) * dt  # v_{n+1} = v_n + R_n a_n dt
    v = np.cumsum(np.vstack([v0, dv[:-1]]), axis=0)
    p = np.cumsum(np.vstack([p0, v[:-1] * dt]), axis=0)  # p_{n+1} = p_n + v_n dt
    return R, v, p


def _runs(mask):
    """(start, stop) index pairs of the runs of True in a boolean array."""
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


@pytest.mark.parametrize("placement", PLACEMENTS)
def test_error_free_imu_reproduces_the_reference(placement):
    seq, truth = simulate_walk(SimConfig(placement=placement, noise=False, duration_s=120.0))
    R0 = quat_to_rot(seq.gt.q_wxyz[0])
    R, v, p = _integrate(seq, R0, truth.v_w[0], seq.gt.p_m[0])
    rot_err = np.linalg.norm(so3_log(np.swapaxes(R, 1, 2) @ quat_to_rot(seq.gt.q_wxyz)), axis=1)
    assert rot_err.max() < 1e-9
    assert np.abs(v - truth.v_w).max() < 1e-9
    assert np.abs(p - seq.gt.p_m).max() < 1e-8
    # the walk is not trivial: the phone moves tens of metres and rotates
    assert np.linalg.norm(seq.gt.p_m[-1] - seq.gt.p_m[0]) > 10.0
    assert np.abs(seq.gyro_rad_s).max() > 0.5
    # the truth's own frames agree: R_wb = R_wi R_bi (the filter's convention), gt is the truth
    assert np.abs(truth.R_wi @ truth.R_bi - truth.R_wb).max() < 1e-12
    assert np.abs(truth.p_w - seq.gt.p_m).max() == 0.0


def test_raw_acc_is_linear_acc_plus_gravity():
    seq, truth = simulate_walk(SimConfig(placement="pocket", seed=4))
    g_i = np.einsum("nji,j->ni", truth.R_wi, np.array([0.0, 0.0, G]))  # R^T [0, 0, g]
    np.testing.assert_allclose(seq.acc_m_s2 - seq.acc_lin_m_s2, g_i, rtol=0, atol=1e-12)
    # at rest, the error-free phone reads +g along its up axis and nothing else
    seq0, truth0 = simulate_walk(SimConfig(placement="pocket", noise=False))
    up_i = truth0.R_wi[0, 2, :]  # world z in phone axes
    np.testing.assert_allclose(seq0.acc_m_s2[0], G * up_i, atol=1e-9)
    assert abs(np.linalg.norm(seq0.acc_m_s2[0]) - G) < 1e-9


@pytest.mark.parametrize("speed_m_s,n_stops", [(1.3, 1), (0.9, 3)])
def test_speed_profile_stops_and_start_at_rest(speed_m_s, n_stops):
    cfg = SimConfig(speed_m_s=speed_m_s, n_stops=n_stops, noise=False, seed=2)
    seq, truth = simulate_walk(cfg)
    speed_h = np.linalg.norm(truth.v_body_w[:, :2], axis=1)
    assert abs(speed_h[truth.walking].mean() - speed_m_s) < 0.1 * speed_m_s
    assert truth.walking.mean() > 0.6
    # standing still: at the start, at each stop, at the end
    stops = _runs(truth.stopped)
    assert len(stops) == n_stops + 2
    assert stops[0][0] == 0 and stops[-1][1] == len(seq)
    for a, b in stops[1:-1]:
        assert abs((b - a) / cfg.rate_hz - cfg.stop_duration_s) < 0.05
    assert speed_h[truth.stopped].max() < 0.05
    assert np.linalg.norm(truth.v_w[truth.stopped], axis=1).max() < 0.05  # the phone too
    # the walk starts at rest
    assert np.all(truth.v_w[0] == 0.0) and np.all(truth.v_body_w[0] == 0.0)
    assert truth.gait_level[0] == 0.0


def test_turns_have_constant_rate_and_the_body_frame_follows_the_walk():
    cfg = SimConfig(n_turns=5, noise=False, seed=7)
    seq, truth = simulate_walk(cfg)
    yaw = np.unwrap(np.arctan2(truth.R_wb[:, 1, 0], truth.R_wb[:, 0, 0]))
    yaw_rate = np.diff(yaw) * cfg.rate_hz
    rate = np.radians(cfg.turn_rate_deg_s)
    turns = _runs(np.abs(yaw_rate) > 0.05)
    assert len(turns) == cfg.n_turns
    assert np.abs(yaw_rate).max() < rate * (1 + 1e-6)
    for a, b in turns:
        angle = abs(yaw[b] - yaw[a])
        assert np.radians(cfg.turn_min_deg) - 1e-6 < angle < np.radians(cfg.turn_max_deg) + 1e-6
    assert np.mean(np.abs(np.abs(yaw_rate[np.abs(yaw_rate) > 0.05]) - rate) < 1e-3 * rate) > 0.3  # plateaus
    # x_B is horizontal and along the walker's horizontal velocity while walking (up to gait sway)
    x_b = truth.R_wb[:, :, 0]
    assert np.abs(x_b[:, 2]).max() == 0.0
    v_h = truth.v_body_w[truth.walking, :2]
    cos = np.sum(x_b[truth.walking, :2] * v_h, axis=1) / np.linalg.norm(v_h, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 10.0


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("step_freq_hz", [1.8, 2.1])
def test_step_frequency_is_the_vertical_acceleration_peak(placement, step_freq_hz):
    cfg = SimConfig(placement=placement, step_freq_hz=step_freq_hz, n_stops=0, noise=False)
    seq, truth = simulate_walk(cfg)
    a, b = max(_runs(truth.walking), key=lambda r: r[1] - r[0])
    acc_z = np.einsum("nij,nj->ni", truth.R_wi[a:b], seq.acc_lin_m_s2[a:b])[:, 2]
    spec = np.abs(np.fft.rfft(acc_z - acc_z.mean()))
    f = np.fft.rfftfreq(b - a, 1.0 / cfg.rate_hz)
    assert abs(f[np.argmax(spec)] - step_freq_hz) < 0.05
    # vertical bounce of the walker: a few centimetres
    z = truth.p_body_w[a:b, 2]
    assert 0.02 < np.ptp(z) < 0.10


def _pitch_range_deg(truth):
    rel = so3_log(truth.R_bi.transpose(0, 2, 1) @ truth.R_bi[0])  # misalignment change, body axes
    return np.degrees(np.ptp(rel[:, 1]))


def test_misalignment_varies_with_the_placement():
    ranges = {p: _pitch_range_deg(simulate_walk(SimConfig(placement=p, noise=False))[1]) for p in PLACEMENTS}
    assert ranges["swinging"] > 40.0
    assert ranges["texting"] < 15.0 and ranges["hand"] < 15.0 and ranges["phoning"] < 15.0
    assert ranges["pocket"] > 2 * ranges["hand"]
    # the phone's velocity differs from the walker's (lever arm), most of all in the swinging hand
    seq, truth = simulate_walk(SimConfig(placement="swinging", noise=False))
    assert np.abs(truth.v_w - truth.v_body_w)[truth.walking].max() > 1.0
    # standing still the misalignment is the placement's rest rotation
    assert np.abs(truth.R_bi[truth.stopped] - truth.R_bi[0]).max() < 1e-12


def test_same_seed_same_walk_different_seed_different_walk():
    a_seq, a_truth = simulate_walk(SimConfig(seed=11, duration_s=60.0, n_turns=2))
    b_seq, b_truth = simulate_walk(SimConfig(seed=11, duration_s=60.0, n_turns=2))
    for name in ("t_s", "gyro_rad_s", "acc_lin_m_s2", "acc_m_s2", "q_device_wxyz"):
        assert np.array_equal(getattr(a_seq, name), getattr(b_seq, name)), name
    assert np.array_equal(a_seq.gt.p_m, b_seq.gt.p_m) and np.array_equal(a_seq.gt.q_wxyz, b_seq.gt.q_wxyz)
    assert np.array_equal(a_truth.gyro_bias_rad_s, b_truth.gyro_bias_rad_s)
    c_seq, c_truth = simulate_walk(SimConfig(seed=12, duration_s=60.0, n_turns=2))
    assert np.abs(c_seq.gyro_rad_s - a_seq.gyro_rad_s).max() > 0.01
    assert np.abs(c_seq.gt.p_m - a_seq.gt.p_m).max() > 1.0  # another walk
    # a fixed path_seed keeps the walk and changes only the sensor errors
    d_seq, d_truth = simulate_walk(SimConfig(seed=1, path_seed=5, duration_s=60.0, n_turns=2))
    e_seq, e_truth = simulate_walk(SimConfig(seed=2, path_seed=5, duration_s=60.0, n_turns=2))
    assert np.array_equal(d_seq.gt.p_m, e_seq.gt.p_m)
    assert np.abs(d_seq.gyro_rad_s - e_seq.gyro_rad_s).max() > 0.01


def test_noise_statistics_match_the_configuration():
    cfg = SimConfig(seed=3, placement="swinging")
    seq, truth = simulate_walk(cfg)
    clean, clean_truth = simulate_walk(SimConfig(seed=3, placement="swinging", noise=False))
    assert np.array_equal(clean.gyro_rad_s, truth.gyro_true_rad_s)
    assert np.array_equal(clean.acc_lin_m_s2, truth.acc_lin_true_m_s2)
    assert np.all(clean_truth.gyro_bias_rad_s == 0.0) and np.all(clean_truth.acc_bias_m_s2 == 0.0)
    np.testing.assert_allclose(quat_to_rot(clean.q_device_wxyz), clean_truth.R_wi, atol=1e-12)
    dt = 1.0 / cfg.rate_hz
    gyro_white = seq.gyro_rad_s - clean.gyro_rad_s - truth.gyro_bias_rad_s
    acc_white = seq.acc_lin_m_s2 - clean.acc_lin_m_s2 - truth.acc_bias_m_s2
    np.testing.assert_allclose(gyro_white.std(axis=0), cfg.gyro_noise_rad_s_rthz / np.sqrt(dt), rtol=0.1)
    np.testing.assert_allclose(acc_white.std(axis=0), cfg.acc_noise_m_s2_rthz / np.sqrt(dt), rtol=0.1)
    np.testing.assert_allclose(np.diff(truth.gyro_bias_rad_s, axis=0).std(axis=0), cfg.gyro_bias_walk_rad_s2_rthz * np.sqrt(dt), rtol=0.1)
    np.testing.assert_allclose(np.diff(truth.acc_bias_m_s2, axis=0).std(axis=0), cfg.acc_bias_walk_m_s3_rthz * np.sqrt(dt), rtol=0.1)
    assert np.all(np.abs(truth.gyro_bias_rad_s[0]) < 5 * cfg.gyro_bias_init_rad_s)
    assert np.any(truth.gyro_bias_rad_s[0] != 0.0)
    # the phone's own orientation: a small error, mostly yaw, nonzero
    err = so3_log(truth.R_device_wi @ np.swapaxes(truth.R_wi, 1, 2))  # world axes
    np.testing.assert_allclose(quat_to_rot(seq.q_device_wxyz), truth.R_device_wi, atol=1e-12)
    assert 1e-4 < np.linalg.norm(err, axis=1).max() < 0.3
    assert np.abs(err[:, :2]).max() < 5 * cfg.device_tilt_error_rad
    # quaternions carry no sign jumps
    assert np.sum(seq.q_device_wxyz[1:] * seq.q_device_wxyz[:-1], axis=1).min() > 0.9


def test_sequence_validates_and_round_trips(tmp_path):
    cfg = SimConfig(placement="texting", duration_s=30.0, n_turns=2, seed=9)
    seq, truth = simulate_walk(cfg)
    validate(seq)
    n = int(cfg.duration_s * cfg.rate_hz)
    assert len(seq) == n and seq.t_s[0] == 0.0
    np.testing.assert_allclose(np.diff(seq.t_s), 1.0 / cfg.rate_hz, rtol=1e-9)
    assert seq.gt.valid.all() and np.array_equal(seq.gt.t_s, seq.t_s)
    path = write_sequence(seq, tmp_path / "walk.h5")
    back = read_sequence(path)
    for name in ("t_s", "gyro_rad_s", "acc_lin_m_s2", "acc_m_s2", "q_device_wxyz"):
        assert np.array_equal(getattr(back, name), getattr(seq, name)), name
    assert np.array_equal(back.gt.p_m, seq.gt.p_m) and np.array_equal(back.gt.q_wxyz, seq.gt.q_wxyz)
    assert back.gt.valid.all()
    expected = {"source_format": "sim", "device": "simulated phone", "placement": "texting", "motion": "walking",
                "acc_lin_source": "simulated", "gt_time_offset_s": 0.0, "rate_hz": 200.0, "original_files": []}
    for k, v in expected.items():
        assert back.attrs[k] == v, k
    assert back.attrs["sim_config"] == cfg.to_dict()
    assert SimConfig(**back.attrs["sim_config"]) == cfg


@pytest.mark.parametrize(
    "changes",
    [
        {"placement": "backpack"},
        {"duration_s": 20.0, "n_stops": 3},
        {"gyro_noise_rad_s_rthz": -1.0},
        {"rate_hz": 0.0},
        {"n_turns": 2.5},
        {"speed_m_s": 0.1},  # slower than the surge: the walker would step backwards
    ],
)
def test_bad_configuration_is_refused(changes):
    with pytest.raises(ValueError):
        SimConfig(**changes)
