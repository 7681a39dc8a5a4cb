"""RIDI and RoNIN importers on small files written here in the published layouts, from a simulated walk."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from pdr_core.errors import InputError
from pdr_core.io.importers import ridi, ronin
from pdr_core.filter.lie import quat_conj, quat_mul, quat_to_rotvec, rotvec_to_quat

AXIS = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
Q0 = rotvec_to_quat(np.array([0.2, -0.1, 0.4]))
Q_GAME = rotvec_to_quat(np.array([0.0, 0.0, np.radians(40.0)]))  # the game rotation vector's own heading
G = 9.81


def _sim(n: int = 1200, seed: int = 1):
    """Phone turning about a fixed axis at 0.8 + 0.5 cos(1.5 t) rad/s, carried on a 1 m circle at 1 m/s;
    stamps at about 200 Hz with jitter."""
    rng = np.random.default_rng(seed)
    t = 1000.0 + np.arange(n) / 200.0 + rng.uniform(-0.001, 0.001, n)
    tau = t - t[0]
    theta = 0.8 * tau + 0.5 / 1.5 * np.sin(1.5 * tau)
    q_wp = quat_mul(Q0[None, :], rotvec_to_quat(AXIS[None, :] * theta[:, None]))
    w_p = AXIS[None, :] * (0.8 + 0.5 * np.cos(1.5 * tau))[:, None]
    p_w = np.stack([np.cos(tau), np.sin(tau), 1.1 + 0 * tau], axis=1)
    a_w = -np.stack([np.cos(tau), np.sin(tau), 0 * tau], axis=1)
    R = _rot(q_wp)
    lin_p = np.einsum("nji,nj->ni", R, a_w)
    acc_p = lin_p + R[:, 2, :] * G
    q_dev = quat_mul(Q_GAME[None, :], q_wp)
    return dict(t=t, q_wp=q_wp, w_p=w_p, p_w=p_w, lin_p=lin_p, acc_p=acc_p, q_dev=q_dev)


def _rot(q):
    from pdr_core.filter.lie import quat_to_rot

    return quat_to_rot(q)


def _interp(tq, t, x):
    return np.stack([np.interp(tq, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def _rates(t, q):
    dq = quat_mul(quat_conj(q[:-1]), q[1:])
    dq = np.where(dq[:, :1] < 0, -dq, dq)
    return quat_to_rotvec(dq) / np.diff(t)[:, None]


def _check_common(seq, sim, rate_hz):
    t = sim["t"]
    assert np.allclose(np.diff(seq.t_s), 1.0 / rate_hz, rtol=0, atol=1e-9)
    assert seq.attrs["rate_hz"] == rate_hz
    assert seq.t_s[0] == pytest.approx(seq.gt.t_s[0]) and seq.t_s[-1] <= seq.gt.t_s[-1] + 1e-9
    assert np.allclose(seq.gyro_rad_s, _interp(seq.t_s, t, sim["w_p"]), atol=1e-6)
    assert np.allclose(seq.acc_lin_m_s2, _interp(seq.t_s, t, sim["lin_p"]), atol=1e-6)
    # reference: positions as written; orientation agrees with the gyro (phone frame)
    gt = seq.gt
    assert np.all(gt.valid)
    assert np.allclose(gt.p_m, sim["p_w"][-len(gt.t_s):], atol=1e-9)
    w_ref = _rates(gt.t_s, gt.q_wxyz)
    w_gyro = _interp(0.5 * (gt.t_s[:-1] + gt.t_s[1:]), seq.t_s, seq.gyro_rad_s)
    assert np.sqrt(np.mean(np.sum((w_ref - w_gyro) ** 2, axis=1))) < 2e-3
    # q_device: the simulated orientation up to the game rotation vector's constant heading
    rel = quat_mul(seq.q_device_wxyz, quat_conj(_interp_q(seq.t_s, gt.t_s, gt.q_wxyz)))
    rel = np.where(rel[:, :1] < 0, -rel, rel)
    assert np.allclose(rel, Q_GAME[None, :], atol=1e-3)


def _interp_q(tq, t, q):
    from pdr_core.filter.lie import quat_slerp

    return quat_slerp(tq, t, q)


# --- RIDI -------------------------------------------------------------------------------------------------

RIDI_COLUMNS = (
    ["time"] + [f"gyro_{a}" for a in "xyz"] + [f"acce_{a}" for a in "xyz"] + [f"linacce_{a}" for a in "xyz"]
    + [f"grav_{a}" for a in "xyz"] + [f"magnet_{a}" for a in "xyz"] + [f"pos_{a}" for a in "xyz"]
    + [f"ori_{a}" for a in "wxyz"] + [f"rv_{a}" for a in "wxyz"]
)


def _ridi_table(sim):
    R = _rot(sim["q_wp"])
    grav = R[:, 2, :] * G
    n = len(sim["t"])
    return np.column_stack([
        np.round(sim["t"] * 1e9), sim["w_p"], sim["acc_p"], sim["lin_p"], grav, np.ones((n, 3)),
        sim["p_w"], sim["q_wp"], sim["q_dev"],
    ])


def _write_ridi(folder: Path, table: np.ndarray, columns=RIDI_COLUMNS, index: bool = True) -> Path:
    path = folder / "processed" / "data.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write(("," if index else "") + ",".join(columns) + "\n")
        for i, row in enumerate(table):
            fh.write((f"{i}," if index else "") + ",".join(repr(float(v)) for v in row) + "\n")
    return path


def test_ridi_import(tmp_path):
    sim = _sim()
    rec = tmp_path / "ridi" / "hang_leg2"
    _write_ridi(rec, _ridi_table(sim))
    recs, notices = ridi.find(tmp_path / "ridi")
    assert recs == [rec] and notices == []
    assert ridi.name_for(recs[0], tmp_path / "ridi") == "hang_leg2"
    for rate in (200.0, 100.0):
        seq = ridi.load(rec, rate_hz=rate)
        _check_common(seq, sim, rate)
    assert seq.name == "hang_leg2"
    # the gt orientation is the written (Tango) one
    assert np.allclose(np.abs(np.sum(seq.gt.q_wxyz * sim["q_wp"], axis=1)), 1.0, atol=1e-9)
    assert np.allclose(seq.acc_m_s2, _interp(seq.t_s, sim["t"], sim["acc_p"]), atol=1e-6)
    a = seq.attrs
    assert a["source_format"] == "ridi" and a["placement"] == "leg" and a["person"] == "hang"
    assert a["original_files"] == ["hang_leg2/processed/data.csv"] and a["q_device_source"] == "rv"
    assert a["acc_lin_source"].startswith("device") and a["gt_time_offset_s"] == 0.0
    # the csv itself, and a file with game_rv columns and no index column
    assert ridi.find(rec / "processed" / "data.csv")[0] == [rec / "processed" / "data.csv"]
    cols = [c.replace("rv_", "game_rv_") if c.startswith("rv_") else c for c in RIDI_COLUMNS]
    rec2 = tmp_path / "other" / "dan_bag1"
    _write_ridi(rec2, _ridi_table(sim), cols, index=False)
    seq2 = ridi.load(rec2 / "processed" / "data.csv")
    assert seq2.attrs["q_device_source"] == "game_rv" and seq2.attrs["placement"] == "bag"
    assert np.allclose(seq2.gyro_rad_s, ridi.load(rec).gyro_rad_s, atol=1e-12)


def test_ridi_find_notices_and_missing(tmp_path):
    sim = _sim(n=100)
    _write_ridi(tmp_path / "a_body1", _ridi_table(sim))
    (tmp_path / "b_body1" / "processed").mkdir(parents=True)
    (tmp_path / "b_body1" / "processed" / "data.pkl").write_bytes(b"x")
    recs, notices = ridi.find(tmp_path)
    assert [r.name for r in recs] == ["a_body1"]
    assert len(notices) == 1 and "b_body1" in notices[0] and "pkl" in notices[0]
    with pytest.raises(InputError, match="no such"):
        ridi.find(tmp_path / "nothing")
    with pytest.raises(InputError, match="no RIDI recording"):
        ridi.find(tmp_path / "b_body1")


@pytest.mark.parametrize("missing", ["pos_y", "linacce_x", "ori_w", "time"])
def test_ridi_missing_column(tmp_path, missing):
    sim = _sim(n=100)
    table = _ridi_table(sim)
    keep = [i for i, c in enumerate(RIDI_COLUMNS) if c != missing]
    path = _write_ridi(tmp_path / "x_leg1", table[:, keep], [RIDI_COLUMNS[i] for i in keep])
    with pytest.raises(InputError, match=rf"data\.csv: missing column '{missing}'"):
        ridi.load(tmp_path / "x_leg1")
    assert path.exists()


def test_ridi_bad_files(tmp_path):
    sim = _sim(n=100)
    table = _ridi_table(sim)
    with pytest.raises(InputError, match=r"data\.csv: no such file"):
        ridi.load(tmp_path / "none_leg1")
    back = table.copy()
    back[50, 0] = back[40, 0]
    _write_ridi(tmp_path / "back_leg1", back)
    with pytest.raises(InputError, match=r"data\.csv.*backwards"):
        ridi.load(tmp_path / "back_leg1")
    path = _write_ridi(tmp_path / "empty_leg1", table)
    path.write_text("")
    with pytest.raises(InputError, match=r"data\.csv: file is empty"):
        ridi.load(tmp_path / "empty_leg1")
    path.write_text(",".join(RIDI_COLUMNS) + "\n")
    with pytest.raises(InputError, match=r"data\.csv.*no data"):
        ridi.load(tmp_path / "empty_leg1")
    path.write_text("1,2,3\n4,5,6\n")
    with pytest.raises(InputError, match=r"data\.csv: no header"):
        ridi.load(tmp_path / "empty_leg1")


# --- RoNIN ------------------------------------------------------------------------------------------------

Q_IT = rotvec_to_quat(np.array([0.1, 0.05, 1.2]))  # IMU-to-Tango rotation measured at the start


def _write_ronin(folder: Path, sim, *, start_frame: int = 0, drop: str | None = None, info_extra=None, t=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    n = len(sim["t"])
    tau = sim["t"] - sim["t"][0]
    # the body-worn Tango phone: its own orientation, aligned with the IMU phone only at the start frame
    heading = rotvec_to_quat(np.stack([0 * tau, 0 * tau, tau - tau[start_frame]], axis=1))
    tango0 = quat_mul(sim["q_wp"][start_frame], quat_conj(Q_IT))
    tango_ori = quat_mul(heading, tango0[None, :])
    sets = {
        "synced/time": sim["t"] if t is None else t,
        "synced/gyro": sim["w_p"],
        "synced/gyro_uncalib": sim["w_p"] + np.array([0.01, 0.02, -0.03]),
        "synced/acce": sim["acc_p"],
        "synced/linacce": sim["lin_p"],
        "synced/game_rv": sim["q_dev"],
        "synced/rv": sim["q_dev"],
        "pose/tango_pos": sim["p_w"],
        "pose/tango_ori": tango_ori,
    }
    with h5py.File(folder / "data.hdf5", "w") as fh:
        for k, v in sets.items():
            if k != drop:
                fh.create_dataset(k, data=v)
    info = {"device": "asus4", "start_frame": start_frame, "start_calibration": list(Q_IT), "grv_ori_error": 3.5,
            "imu_init_gyro_bias": [0.01, 0.02, -0.03], "length": n}
    info.update(info_extra or {})
    (folder / "info.json").write_text(json.dumps(info))
    return folder


def test_ronin_import(tmp_path):
    sim = _sim()
    rec = _write_ronin(tmp_path / "ronin" / "a012_3", sim)
    recs, notices = ronin.find(tmp_path / "ronin")
    assert recs == [rec] and notices == []
    assert ronin.name_for(rec, tmp_path / "ronin") == "a012_3"
    assert ronin.find(rec / "data.hdf5")[0] == [rec]
    for rate in (200.0, 50.0):
        seq = ronin.load(rec, rate_hz=rate)
        _check_common(seq, sim, rate)
    # gt.q is the aligned game rotation vector (the phone), not the Tango phone's orientation
    assert np.allclose(np.abs(np.sum(seq.gt.q_wxyz * sim["q_wp"], axis=1)), 1.0, atol=1e-9)
    a = seq.attrs
    assert a["source_format"] == "ronin" and a["device"] == "asus4" and a["gyro_source"] == "synced/gyro"
    assert a["original_files"] == ["a012_3/data.hdf5", "a012_3/info.json"] and a["gt_ori_error"] == 3.5
    assert a["q_device_source"] == "synced/game_rv" and a["gt_time_offset_s"] == 0.0
    assert a["acc_lin_source"].startswith("device")


def test_ronin_start_frame_and_fallbacks(tmp_path):
    sim = _sim(n=400)
    rec = _write_ronin(tmp_path / "b001_1", sim, start_frame=20, drop="synced/gyro")
    seq = ronin.load(rec)
    assert seq.gt.t_s[0] == sim["t"][20] and seq.attrs["start_frame"] == 20
    assert seq.attrs["gyro_source"].startswith("synced/gyro_uncalib")
    assert np.allclose(seq.gyro_rad_s, _interp(seq.t_s, sim["t"], sim["w_p"]), atol=1e-6)
    assert np.allclose(np.abs(np.sum(seq.gt.q_wxyz * sim["q_wp"][20:], axis=1)), 1.0, atol=1e-9)
    rec = _write_ronin(tmp_path / "b001_2", sim, drop="synced/game_rv")
    assert ronin.load(rec).attrs["q_device_source"] == "synced/rv"


@pytest.mark.parametrize("missing", ["synced/time", "synced/linacce", "synced/acce", "pose/tango_pos", "pose/tango_ori"])
def test_ronin_missing_dataset(tmp_path, missing):
    rec = _write_ronin(tmp_path / "c", _sim(n=100), drop=missing)
    with pytest.raises(InputError, match=rf"data\.hdf5: missing dataset {missing}"):
        ronin.load(rec)


def test_ronin_bad_files(tmp_path):
    sim = _sim(n=100)
    with pytest.raises(InputError, match=r"data\.hdf5: no such file"):
        ronin.load(tmp_path / "none")
    t = sim["t"].copy()
    t[60] = t[50]
    rec = _write_ronin(tmp_path / "back", sim, t=t)
    with pytest.raises(InputError, match=r"data\.hdf5.*backwards"):
        ronin.load(rec)
    rec = _write_ronin(tmp_path / "empty", sim)
    (rec / "data.hdf5").write_bytes(b"")
    with pytest.raises(InputError, match=r"data\.hdf5: not an HDF5"):
        ronin.load(rec)
    rec = _write_ronin(tmp_path / "noinfo", sim)
    (rec / "info.json").unlink()
    with pytest.raises(InputError, match=r"info\.json: no such file"):
        ronin.load(rec)
    with pytest.raises(InputError, match=r"info\.json"):
        ronin.find(rec)
    rec = _write_ronin(tmp_path / "badinfo", sim)
    (rec / "info.json").write_text("")
    with pytest.raises(InputError, match=r"info\.json: not valid JSON"):
        ronin.load(rec)
    rec = _write_ronin(tmp_path / "nocal", sim)
    info = json.loads((rec / "info.json").read_text())
    del info["start_calibration"]
    (rec / "info.json").write_text(json.dumps(info))
    with pytest.raises(InputError, match=r"info\.json: missing key 'start_calibration'"):
        ronin.load(rec)
    with h5py.File(rec / "data.hdf5", "w") as fh:
        fh.create_dataset("synced/time", data=np.zeros(0))
    with pytest.raises(InputError, match=r"data\.hdf5: synced/time is empty"):
        ronin.load(rec)
    with pytest.raises(InputError, match="no RoNIN recording"):
        ronin.find(tmp_path / "none_dir" if (tmp_path / "none_dir").mkdir() is None else tmp_path)
