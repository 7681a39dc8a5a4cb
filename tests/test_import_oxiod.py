"""OxIOD importer: the five development recordings, a simulated recording with known answers, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pdr_core.errors import InputError
from pdr_core.io.importers import oxiod

from checks import gyro_vs_reference
from pdr_core.filter.lie import quat_mul, quat_to_rot, rot_to_quat, so3_exp, so3_log

EXPECTED = [
    "oxiod_handheld_data1_2",
    "oxiod_handheld_data1_3",
    "oxiod_handheld_data1_4",
    "oxiod_multi_users_user2_4",
    "oxiod_multi_users_user2_5",
]


# --- helpers of the checks (independent of the importer's own estimators) ---------------------------


def _smooth(x: np.ndarray, k: int = 9) -> np.ndarray:
    ker = np.ones(k) / k
    return np.stack([np.convolve(x[:, j], ker, mode="same") for j in range(x.shape[1])], axis=1)


@pytest.fixture(scope="module")
def oxiod_root(raw_data_dir) -> Path:
    return raw_data_dir / "oxiod"


@pytest.fixture(scope="module")
def found(oxiod_root):
    return oxiod.find(oxiod_root)


@pytest.fixture(scope="module")
def sequences(found, oxiod_root):
    recs, _ = found
    return {oxiod.name_for(r, oxiod_root): oxiod.load(r) for r in recs}


# --- discovery and names -------------------------------------------------------------------------------


def test_find_gives_the_five_recordings(found, oxiod_root):
    recs, notices = found
    assert [oxiod.name_for(r, oxiod_root) for r in recs] == EXPECTED
    assert notices == []
    assert all(r.name.startswith("imu") and r.parent.name == "syn" for r in recs)


def test_find_accepts_syn_folder_and_file(oxiod_root):
    syn = oxiod_root / "multi_users" / "user2" / "syn"
    recs, _ = oxiod.find(syn)
    assert [oxiod.name_for(r, syn) for r in recs] == EXPECTED[3:]
    recs, _ = oxiod.find(syn / "imu5.csv")
    assert [oxiod.name_for(r, syn / "imu5.csv") for r in recs] == EXPECTED[4:]
    recs, _ = oxiod.find(oxiod_root / "handheld")
    assert [oxiod.name_for(r, oxiod_root / "handheld") for r in recs] == EXPECTED[:3]


def test_name_outside_known_placements_uses_folders_below_root(tmp_path):
    syn = tmp_path / "campaign" / "walk" / "syn"
    syn.mkdir(parents=True)
    assert oxiod.name_for(syn / "imu7.csv", tmp_path) == "oxiod_campaign_walk_7"
    assert oxiod.name_for(syn / "imu7.csv", tmp_path / "campaign") == "oxiod_walk_7"
    # the recording itself as root: the two folders above syn
    assert oxiod.name_for(syn / "imu7.csv", syn / "imu7.csv") == "oxiod_campaign_walk_7"


# --- the real recordings ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", EXPECTED)
def test_clock_values_and_reference_speed(sequences, name):
    seq = sequences[name]
    assert seq.name == name
    assert np.allclose(np.diff(seq.t_s), 1 / 200, rtol=0, atol=1e-9)
    assert seq.rate_hz == 200.0
    for a in (seq.gyro_rad_s, seq.acc_lin_m_s2, seq.acc_m_s2, seq.q_device_wxyz):
        assert np.all(np.isfinite(a))
    gt = seq.gt
    assert np.allclose(np.diff(gt.t_s), 0.01, atol=1e-9)  # the reference at its own 100 Hz
    assert gt.t_s[0] >= seq.t_s[0] - 1e-9 and gt.t_s[-1] <= seq.t_s[-1] + 1e-9
    assert abs(seq.attrs["gt_time_offset_s"]) < 0.06
    assert seq.attrs["gt_time_offset_s"] == seq.attrs["gt_lag_estimate_s"]
    assert gt.valid_fraction > 0.85
    assert np.all(np.isnan(gt.p_m[~gt.valid])) and np.all(np.isfinite(gt.p_m[gt.valid]))
    pair = gt.valid[:-1] & gt.valid[1:]
    v_h = np.linalg.norm(np.diff(gt.p_m[:, :2], axis=0), axis=1)[pair] / 0.01
    assert 0.3 < np.median(v_h) < 2.0
    assert np.percentile(v_h, 99) < 4.0


@pytest.mark.parametrize("name", EXPECTED)
def test_gyro_agrees_with_reference_rate(sequences, name):
    seq = sequences[name]
    corr, lag_s = gyro_vs_reference(seq, step_s=0.005, smooth_s=0.09)  # Vicon rates are jittery
    assert corr > 0.9, f"{name}: gyro vs reference angular rate correlation {corr:.3f}"
    assert abs(lag_s) < 0.05, f"{name}: residual lag {lag_s * 1000:.0f} ms"
    a = seq.attrs
    q_bp = np.array(a["gt_R_body_phone_q_wxyz"])
    assert q_bp.shape == (4,) and abs(np.linalg.norm(q_bp) - 1) < 1e-9
    # the dataset notes say: roughly 170 degrees about z
    rv = so3_log(quat_to_rot(q_bp))
    assert 150 < np.degrees(np.linalg.norm(rv)) <= 180
    assert abs(rv[2]) / np.linalg.norm(rv) > 0.95
    assert 0 < a["gt_R_body_phone_residual_rad_s"] < 0.5


@pytest.mark.parametrize("name", EXPECTED)
def test_device_attitude_tilt_matches_reference(sequences, name):
    """q_device and gt.q differ by a heading only: the gravity direction in the phone frame agrees."""
    seq = sequences[name]
    idx = np.rint((seq.gt.t_s - seq.t_s[0]) * seq.rate_hz).astype(int)  # nearest IMU sample
    v = seq.gt.valid
    up_dev = quat_to_rot(seq.q_device_wxyz[idx[v]])[:, 2, :]
    up_ref = quat_to_rot(seq.gt.q_wxyz[v])[:, 2, :]
    ang = np.degrees(np.arccos(np.clip(np.sum(up_dev * up_ref, axis=1), -1, 1)))
    assert np.median(ang) < 6.0
    # gravity-free + gravity = specific force, the gravity from the importer's own tilt: closer to the reference's
    # than CoreMotion's (median per recording 1.4-1.6 deg against 1.6-3.4)
    g_i = seq.acc_m_s2 - seq.acc_lin_m_s2
    assert np.allclose(np.linalg.norm(g_i, axis=1), 9.81, atol=1e-6)
    up_own = g_i[idx[v]] / 9.81
    ang_own = np.degrees(np.arccos(np.clip(np.sum(up_own * up_ref, axis=1), -1, 1)))
    assert np.median(ang_own) < 2.0 and np.median(ang_own) <= np.median(ang) + 0.1, (np.median(ang_own), np.median(ang))


@pytest.mark.parametrize("name", EXPECTED)
def test_acc_lin_sign_from_reference_acceleration(sequences, name):
    """Twice-differentiated reference position, in the phone frame, correlates positively with acc_lin."""
    seq = sequences[name]
    gt = seq.gt
    v = gt.valid
    p = np.stack([np.interp(gt.t_s, gt.t_s[v], gt.p_m[v, j]) for j in range(3)], axis=1)
    p = _smooth(_smooth(p))
    a_w = np.gradient(np.gradient(p, gt.t_s, axis=0), gt.t_s, axis=0)
    q = np.where(v[:, None], gt.q_wxyz, 1.0)
    a_i = np.einsum("nji,nj->ni", quat_to_rot(q), a_w)
    acc_lin = _smooth(_smooth(np.stack([np.interp(gt.t_s, seq.t_s, seq.acc_lin_m_s2[:, j]) for j in range(3)], axis=1)))
    m = v.copy()
    m[:50] = m[-50:] = False
    c = np.corrcoef(a_i[m].ravel(), acc_lin[m].ravel())[0, 1]
    assert c > 0.5, f"{name}: acc_lin vs reference acceleration correlation {c:.2f}"


def test_attributes(sequences):
    s = sequences["oxiod_multi_users_user2_4"]
    a = s.attrs
    assert a["source_format"] == "oxiod" and a["device"] == "iPhone (OxIOD)"
    assert a["placement"] == "multi_users" and a["person"] == "user2" and a["motion"] == "walking"
    assert a["original_files"] == ["multi_users/user2/syn/imu4.csv", "multi_users/user2/syn/vi4.csv"]
    assert a["acc_lin_source"] == "derived: acc - R_own^T g" and a["acc_lin_phone_source"] == "device: CoreMotion userAcceleration"
    assert a["rate_hz"] == 200.0
    assert isinstance(a["sync_report"], str)
    h = sequences["oxiod_handheld_data1_2"].attrs
    assert h["placement"] == "handheld" and h["person"] == "user1"


# --- a simulated recording with known answers ----------------------------------------------------------------


def _attitude_from_rot(R: np.ndarray) -> np.ndarray:
    """Inverse of R = Rz(yaw) Rx(pitch) Ry(roll): (N, 3) roll, pitch, yaw."""
    pitch = np.arcsin(np.clip(R[:, 2, 1], -1, 1))
    roll = np.arctan2(-R[:, 2, 0], R[:, 2, 2])
    yaw = np.arctan2(-R[:, 0, 1], R[:, 1, 1])
    return np.stack([roll, pitch, yaw], axis=1)


def _simulate(n: int = 3000, seed: int = 0):
    """A phone turning at known rates, carried on a 1 m circle at 1 m/s; Vicon body rotated from the phone."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 100.0
    def rate(tt):
        return np.stack([0.8 * np.sin(1.3 * tt), 0.6 * np.sin(0.7 * tt + 1.0), 0.5 + 0.4 * np.cos(0.9 * tt)], axis=-1)
    R = np.empty((n, 3, 3))
    R[0] = so3_exp(np.array([0.2, -0.1, 0.3]))
    sub = 20
    for k in range(n - 1):
        Rk = R[k]
        for j in range(sub):
            tm = t[k] + (j + 0.5) * 0.01 / sub
            Rk = Rk @ so3_exp(rate(tm) * 0.01 / sub)
        R[k + 1] = Rk
    w_p = rate(t)
    ang = t * 1.0  # 1 rad/s on a 1 m circle
    p_w = np.stack([np.cos(ang), np.sin(ang), 1.2 + 0 * t], axis=1)
    a_w = np.stack([-np.cos(ang), -np.sin(ang), 0 * t], axis=1)
    a_p = np.einsum("nji,nj->ni", R, a_w)
    grav_g = np.einsum("nji,j->ni", R, np.array([0.0, 0.0, -1.0]))
    user_g = -a_p / 9.81
    bias = np.array([0.01, -0.02, 0.015])
    att = _attitude_from_rot(R)
    imu = np.column_stack([np.full(n, 1.4955e11), att, w_p + bias, grav_g, user_g, rng.normal(0, 1, (n, 3))])
    R_bp = so3_exp(np.array([0.02, -0.03, np.radians(170.0)]))
    q_wb = rot_to_quat(R @ R_bp.T)
    vi = np.column_stack([np.full(n, 1.4955e11), 1000 + np.arange(n), p_w, q_wb[:, [1, 2, 3, 0]]])
    return t, R, w_p, a_p, R_bp, imu, vi


def _write(folder: Path, number: int, imu: np.ndarray, vi: np.ndarray) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / f"imu{number}.csv", imu, delimiter=",", fmt="%.10g")
    np.savetxt(folder / f"vi{number}.csv", vi, delimiter=",", fmt="%.10g")
    return folder / f"imu{number}.csv"


def test_simulated_recording_known_answers(tmp_path):
    t, R, w_p, a_p, R_bp, imu, vi = _simulate()
    glitch = np.zeros(len(t), dtype=bool)
    vi[500:503] = vi[499]  # stale repeats (same sequence number)
    glitch[500:503] = True
    vi[1000:1005, 2] += 0.8  # a jump
    glitch[1000:1005] = True
    flip = rot_to_quat(so3_exp(np.array([np.pi, 0.0, 0.0])))
    q = vi[1500:1504][:, [8, 5, 6, 7]]
    vi[1500:1504, 5:9] = quat_mul(q, flip)[:, [1, 2, 3, 0]]  # a 180-degree flip
    glitch[1500:1504] = True
    q = vi[2000:2001][:, [8, 5, 6, 7]]
    vi[2000, 5:9] = quat_mul(q, rot_to_quat(so3_exp(np.array([0.0, 0.5, 0.0]))))[0, [1, 2, 3, 0]]  # a spike
    glitch[2000] = True
    rec = _write(tmp_path / "handheld" / "data9" / "syn", 3, imu, vi)
    seq = oxiod.load(rec, rate_hz=200.0)
    assert seq.name == "oxiod_handheld_data9_3"
    assert seq.attrs["original_files"] == ["handheld/data9/syn/imu3.csv", "handheld/data9/syn/vi3.csv"]
    # uniform 200 Hz clock; gyro and accelerations equal the written ones, interpolated
    assert np.allclose(np.diff(seq.t_s), 0.005, atol=1e-12) and seq.t_s[0] == 0.0 and len(seq) == 2 * len(t) - 1
    bias = np.array([0.01, -0.02, 0.015])
    for j in range(3):
        assert np.allclose(seq.gyro_rad_s[:, j], np.interp(seq.t_s, t, w_p[:, j] + bias[j]), atol=1e-6)
    assert np.allclose(seq.acc_m_s2[::2], a_p + R[:, 2, :] * 9.81, atol=1e-6)
    # acc_lin from the importer's own tilt: the true gravity-free acceleration within 0.1 m/s^2 RMS (0.07-0.09)
    assert np.sqrt(np.mean((seq.acc_lin_m_s2[::2] - a_p) ** 2, axis=0)).max() < 0.1
    # q_device from the attitude is the simulated world-from-phone orientation
    err = np.linalg.norm(so3_log(np.einsum("nji,njk->nik", quat_to_rot(seq.q_device_wxyz[::2]), R)), axis=1)
    assert err.max() < 1e-6
    # body-phone rotation recovered; gt.q is world-from-phone
    q_bp = np.array(seq.attrs["gt_R_body_phone_q_wxyz"])
    assert np.degrees(np.linalg.norm(so3_log(quat_to_rot(q_bp).T @ R_bp))) < 0.3
    assert abs(seq.attrs["gt_lag_estimate_s"]) < 0.003
    v = seq.gt.valid
    err = np.linalg.norm(so3_log(np.einsum("nji,njk->nik", quat_to_rot(seq.gt.q_wxyz[v]), R[v])), axis=1)
    assert np.degrees(err.max()) < 0.3
    assert np.allclose(seq.gt.p_m[v], vi[v, 2:5], atol=1e-9)
    # every injected glitch flagged, (almost) nothing else
    assert not np.any(v[glitch])
    assert np.sum(~v & ~glitch) <= 3
    counts = seq.attrs["gt_glitches"]
    assert counts["stale"] == 3


def test_acc_lin_from_the_own_tilt_where_coremotion_is_tilted(tmp_path):
    """CoreMotion's gravity (and its attitude) 4 deg off in tilt, below the 9 deg that judge the phone's orientation
    bad, as on the OxIOD user2 recordings (3.3 deg median against the Vicon): its userAcceleration carries
    9.81 sin(4 deg) = 0.68 m/s^2 of gravity, which the paper mode integrates; the importer's acc_lin, from its own
    tilt, stays within 0.1 m/s^2 RMS of the true gravity-free acceleration."""
    t, R, w_p, a_p, R_bp, imu, vi = _simulate()
    R_cm = np.einsum("ij,njk->nik", so3_exp(np.array([np.radians(4.0), 0.0, 0.0])), R)  # CoreMotion's world-from-phone
    grav_cm = np.einsum("nji,j->ni", R_cm, np.array([0.0, 0.0, -1.0]))
    imu[:, 10:13] += imu[:, 7:10] - grav_cm  # the specific force -(gravity + user) 9.81 unchanged
    imu[:, 7:10] = grav_cm
    imu[:, 1:4] = _attitude_from_rot(R_cm)
    seq = oxiod.load(_write(tmp_path / "multi_users" / "user9" / "syn", 1, imu, vi), rate_hz=200.0)
    assert seq.attrs["q_device_good"] and 3.5 < seq.attrs["q_device_tilt_vs_own_deg"] < 4.5
    assert np.allclose(seq.acc_m_s2[::2], a_p + R[:, 2, :] * 9.81, atol=1e-6)
    rms_cm = np.sqrt(np.mean((-9.81 * imu[:, 10:13] - a_p) ** 2, axis=0))
    assert rms_cm.min() > 0.3  # what CoreMotion's userAcceleration gives
    assert np.sqrt(np.mean((seq.acc_lin_m_s2[::2] - a_p) ** 2, axis=0)).max() < 0.1


def test_default_rate_and_other_rate(tmp_path):
    t, *_, imu, vi = _simulate(n=600)
    rec = _write(tmp_path / "pocket" / "data1" / "syn", 1, imu, vi)
    seq = oxiod.load(rec, rate_hz=50.0)
    assert np.allclose(np.diff(seq.t_s), 0.02, atol=1e-12) and seq.attrs["rate_hz"] == 50.0
    assert seq.attrs["placement"] == "pocket" and seq.attrs["person"] == "user1"


# --- bad input --------------------------------------------------------------------------------------------


def test_missing_vi_file(tmp_path):
    *_, imu, vi = _simulate(n=300)
    rec = _write(tmp_path / "handheld" / "data1" / "syn", 2, imu, vi)
    (rec.parent / "vi2.csv").unlink()
    with pytest.raises(InputError, match="vi2.csv"):
        oxiod.load(rec)
    with pytest.raises(InputError, match="vi2.csv"):
        oxiod.find(rec)
    # a folder: the lone imu file is skipped with a notice, so nothing is left
    with pytest.raises(InputError, match="no OxIOD recording"):
        oxiod.find(tmp_path)


def test_find_skips_unpaired_with_notice(tmp_path):
    *_, imu, vi = _simulate(n=300)
    _write(tmp_path / "handheld" / "data1" / "syn", 2, imu, vi)
    rec = _write(tmp_path / "handheld" / "data1" / "syn", 3, imu, vi)
    (rec.parent / "vi3.csv").unlink()
    recs, notices = oxiod.find(tmp_path)
    assert [r.name for r in recs] == ["imu2.csv"]
    assert len(notices) == 1 and "imu3.csv" in notices[0] and "vi3.csv" in notices[0]


def test_wrong_column_count(tmp_path):
    *_, imu, vi = _simulate(n=300)
    rec = _write(tmp_path / "handheld" / "data1" / "syn", 2, imu[:, :13], vi)
    with pytest.raises(InputError, match=r"imu2\.csv.*16"):
        oxiod.load(rec)
    rec = _write(tmp_path / "handheld" / "data2" / "syn", 2, imu, np.column_stack([vi, vi[:, :1]]))
    with pytest.raises(InputError, match=r"vi2\.csv.*9"):
        oxiod.load(rec)


def test_empty_file(tmp_path):
    *_, imu, vi = _simulate(n=300)
    rec = _write(tmp_path / "handheld" / "data1" / "syn", 2, imu, vi)
    rec.write_text("")
    with pytest.raises(InputError, match=r"imu2\.csv.*empty"):
        oxiod.load(rec)


def test_rows_must_correspond(tmp_path):
    *_, imu, vi = _simulate(n=300)
    rec = _write(tmp_path / "handheld" / "data1" / "syn", 2, imu, vi[:-5])
    with pytest.raises(InputError, match=r"vi2\.csv.*one to one"):
        oxiod.load(rec)


def test_missing_source(tmp_path):
    with pytest.raises(InputError, match="no such"):
        oxiod.find(tmp_path / "nothing")
    (tmp_path / "x.csv").write_text("1,2\n")
    with pytest.raises(InputError, match="imuN.csv"):
        oxiod.find(tmp_path / "x.csv")
    with pytest.raises(InputError, match="no such file"):
        oxiod.load(tmp_path / "syn" / "imu1.csv")


def test_reference_lag_is_measured_and_applied(tmp_path):
    """Vicon rows 30 ms late against the IMU rows: the reference times are shifted back by 30 ms."""
    t, R, *_, imu, vi = _simulate(n=1503)
    imu, vi = imu[3:], vi[:-3]  # vi row k shows the phone as at imu row k - 3
    rec = _write(tmp_path / "handheld" / "data1" / "syn", 2, imu, vi)
    seq = oxiod.load(rec)
    assert abs(seq.attrs["gt_lag_estimate_s"] + 0.03) < 0.002
    assert seq.attrs["gt_time_offset_s"] == seq.attrs["gt_lag_estimate_s"]
    assert np.allclose(seq.gt.t_s, np.arange(3, 1500) / 100 + seq.attrs["gt_time_offset_s"])  # rows 0-2 precede the IMU
    plain = oxiod.load(rec, align_clock=False)
    assert plain.attrs["gt_time_offset_s"] == 0.0
    assert np.allclose(plain.gt.t_s, np.arange(1500) / 100)
    assert abs(plain.attrs["gt_lag_estimate_s"] + 0.03) < 0.002
