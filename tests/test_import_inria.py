"""The Inria attitude-benchmark importer: layout, clocks, frames and reference quality on the real
recordings, and clear errors on broken synthetic recordings."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from pdr_core.errors import InputError
from pdr_core.io.importers import inria
from pdr_core.filter.lie import quat_slerp, quat_to_rot
from pdr_core.io.sequence import Reference, Sequence

from checks import gyro_vs_reference
from synthetic import synthetic_inria_recording, write_rows

GRAVITY = 9.81
# 11 % of this file's mocap frames are lost and bursts of flipped orientations remove 5 % more
LOW_TRACKING = {"Thibaud_Nexus5_Dist_Phoning": 0.80}


# --- real data ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def root(raw_data_dir):
    return raw_data_dir / "inria-attitude"


@pytest.fixture(scope="module")
def seqs(root):
    recs, _ = inria.find(root)
    return {inria.name_for(r, root): inria.load(r) for r in recs}


def test_find_root_lists_all_recordings_and_skips_calibration(root):
    recs, notices = inria.find(root)
    assert len(recs) == 84  # two people, three phones, 14 recordings each
    assert sum(r.parent.name == "android" for r in recs) == 28
    assert sum(r.parent.name == "ios" for r in recs) == 56
    assert sum("iPhone4S" in r.name for r in recs) == 28
    assert recs == sorted(recs)
    assert not any(r.name.startswith("calib_") for r in recs)
    assert "calib_acc_Nexus5_d1: static calibration log, no reference: skipped" in notices
    assert any(n.startswith("calib_gyr_Nexus5_d1:") for n in notices)


def test_find_accepts_platform_folder_and_one_recording(root, tmp_path):
    recs, notices = inria.find(root / "ios")
    assert len(recs) == 56
    assert all(n.startswith("calib_") and "static calibration log" in n for n in notices)
    one = root / "android" / "Thibaud_Nexus5_NoDist_AR"
    assert inria.find(one) == ([one], [])
    assert inria.name_for(one, root) == "Thibaud_Nexus5_NoDist_AR"
    with pytest.raises(InputError, match="calib_acc_Nexus5_d1"):
        inria.find(root / "android" / "calib_acc_Nexus5_d1")
    with pytest.raises(InputError, match="no such"):
        inria.find(tmp_path / "missing")
    with pytest.raises(InputError, match="no Inria recording"):
        inria.find(tmp_path)


def test_clock_and_imu(seqs):
    assert len(seqs) == 84
    for name, s in seqs.items():
        dt = np.diff(s.t_s)
        assert s.attrs["rate_hz"] == 200.0, name
        assert np.allclose(dt, 1 / 200.0, rtol=1e-6), name
        for a in (s.gyro_rad_s, s.acc_lin_m_s2, s.acc_m_s2, s.q_device_wxyz):
            assert np.all(np.isfinite(a)), name
        assert s.duration_s > 60.0, name


def test_attributes(seqs, root):
    for name, s in seqs.items():
        a = s.attrs
        ios = "iPhone" in name
        assert s.name == name
        assert a["source_format"] == "inria"
        assert a["device"] == {"Nexus5": "Nexus 5", "iPhone5": "iPhone 5", "iPhone4S": "iPhone 4S"}[name.split("_")[1]], name
        person, _, dist, placement = name.split("_")
        assert (a["person"], a["placement"]) == (person, placement)
        assert a["magnetic_disturbance"] is (dist == "Dist")
        assert a["motion"] == ("running" if placement.startswith("Running") else "walking")
        assert all((root / f).is_file() for f in a["original_files"]), name
        assert f"qualisys/{name}.mat" in a["original_files"]
        rec = root / ("ios" if ios else "android") / name
        time_diff = float((rec / "timeAlignment.txt").read_text())
        boot = float((rec / "description.txt").read_text().split("=")[1]) if ios else 0.0
        assert a["gt_time_offset_s"] == pytest.approx(boot - time_diff, abs=1e-9), name
        assert a["acc_lin_source"] == "derived: acc - R_own^T g", name  # the importer's own tilt throughout
        if ios:
            assert a["acc_lin_phone_source"].startswith("derived"), name
    sources = {s.attrs["acc_lin_phone_source"] for s in seqs.values() if "Nexus5" in s.name}
    assert sources == {"device", "derived: acc - R_device^T g"}  # both kinds occur on Android


def test_reference_valid_fraction(seqs):
    for name, s in seqs.items():
        g = s.gt
        assert g.valid_fraction > LOW_TRACKING.get(name, 0.85), (name, g.valid_fraction)
        assert np.all(np.isnan(g.p_m[~g.valid])) and np.all(np.isfinite(g.p_m[g.valid]))
        # cropped to a little beyond the IMU span
        assert g.t_s[0] >= s.t_s[0] - 1.0 and g.t_s[-1] <= s.t_s[-1] + 1.0, name
        assert np.allclose(np.diff(g.t_s), 1 / 60.0, rtol=1e-6), name


def test_reference_speed_is_human(seqs):
    half = 15  # frames: central differences over 0.5 s
    for name, s in seqs.items():
        g = s.gt
        p = g.p_m[:, :2]
        ok = g.valid[2 * half :] & g.valid[: -2 * half]
        v = np.linalg.norm(p[2 * half :] - p[: -2 * half], axis=1)[ok] / (g.t_s[2 * half :] - g.t_s[: -2 * half])[ok]
        hi = 4.0 if s.attrs["motion"] == "running" else 2.0
        # in the AR recordings the walker mostly stands and turns, looking at the screen: median 0.09-0.25 m/s
        lo = 0.05 if s.attrs["placement"] == "AR" else 0.3
        assert lo < np.median(v) < hi, (name, np.median(v))
        assert np.percentile(v, 99) < 6.0, (name, np.percentile(v, 99))


def test_gyro_matches_reference_rate(seqs):
    bad = []
    for name, s in seqs.items():
        corr, lag = gyro_vs_reference(s)
        if not (corr > 0.9 and abs(lag) < 0.05):
            bad.append((name, round(corr, 3), lag))
    assert not bad


def test_gyro_check_detects_a_clock_error(seqs):
    s = seqs["Thibaud_Nexus5_NoDist_AR"]
    shifted = Sequence(s.t_s, s.gyro_rad_s, s.acc_lin_m_s2, gt=Reference(s.gt.t_s + 0.2, s.gt.p_m, s.gt.q_wxyz, s.gt.valid))
    corr, lag = gyro_vs_reference(shifted)
    assert lag == pytest.approx(0.2 + gyro_vs_reference(s)[1], abs=0.011)


def _gt_on_clock(s):
    v = s.gt.valid
    inside = (s.t_s >= s.gt.t_s[v][0]) & (s.t_s <= s.gt.t_s[v][-1])
    return inside, quat_to_rot(quat_slerp(s.t_s[inside], s.gt.t_s[v], s.gt.q_wxyz[v]))


def test_specific_force_points_up_and_acc_lin_is_gravity_free(seqs):
    """Over two minutes the mean acceleration is about zero: the world-frame mean of the specific
    force is +g up (catches a sign or unit error), of the gravity-free acceleration about zero (at most
    0.88 m/s^2 on the development walks: Guillaume_iPhone5_Dist_BackPocket, whose phone orientation is 5.6
    degrees off in tilt, below the 9 degrees at which the importer takes its own, g sin 5.6 deg = 0.96)."""
    for name, s in seqs.items():
        inside, R_wi = _gt_on_clock(s)
        f_w = np.einsum("nij,nj->ni", R_wi, s.acc_m_s2[inside]).mean(axis=0)
        a_w = np.einsum("nij,nj->ni", R_wi, s.acc_lin_m_s2[inside]).mean(axis=0)
        if s.attrs["motion"] == "walking":
            assert 9.2 < f_w[2] < 10.3 and np.hypot(f_w[0], f_w[1]) < 1.0, (name, f_w)
            assert np.linalg.norm(a_w) < 1.0, (name, a_w)
        else:  # the Nexus 5 accelerometer clips at 2 g when running
            assert 6.5 < f_w[2] < 10.3, (name, f_w)


def test_device_orientation_frames(seqs):
    """The phone's orientation agrees with the reference in tilt where the importer judges it good, and,
    without magnetic disturbance, iOS and Android see the same yaw between east-north-up and the mocap world
    (catches a wrong direction of the iOS 90-degree yaw). Where the importer judges it bad over most of the
    recording (10 iPhone recordings), the reference says so too (measured 10.5-82.6 deg)."""
    yaw = {"android": [], "ios": []}
    judged_bad = []
    for name, s in seqs.items():
        inside, R_wi = _gt_on_clock(s)
        R_dev = quat_to_rot(s.q_device_wxyz[inside])
        tilt = np.degrees(np.arccos(np.clip(np.sum(R_wi[:, 2, :] * R_dev[:, 2, :], axis=1), -1, 1)))
        if s.attrs["q_device_bad_fraction"] >= 0.5:
            judged_bad.append(name)
            assert np.median(tilt) > 9.0, (name, np.median(tilt))
            continue
        if s.attrs["motion"] == "walking":  # at most 6.2 deg (Thibaud_iPhone4S_Dist_Swinging), Nexus 5 at most 2.3
            assert np.median(tilt) < (7.0 if "iPhone" in name else 3.0), (name, np.median(tilt))
        if not s.attrs["magnetic_disturbance"]:
            D = R_wi @ np.swapaxes(R_dev, 1, 2)
            yaw["ios" if "iPhone" in name else "android"].append(np.angle(np.median(D[:, 0, 0]) + 1j * np.median(D[:, 1, 0])))
    diff = np.angle(np.exp(1j * (np.median(yaw["ios"]) - np.median(yaw["android"]))))
    assert abs(np.degrees(diff)) < 20.0
    assert len(judged_bad) == 10 and all("iPhone" in n for n in judged_bad), judged_bad


# --- synthetic recordings ----------------------------------------------------------------------------


def test_synthetic_recording_loads(tmp_path):
    s = inria.load(synthetic_inria_recording(tmp_path))
    assert s.attrs["acc_lin_source"] == "derived: acc - R_own^T g" and s.attrs["acc_lin_phone_source"] == "device"
    assert s.attrs["gt_time_offset_s"] == pytest.approx(-0.5)
    k = (s.gt.t_s + 0.5) * 60.0  # mocap frame numbers: reference time = k / 60 - timeDiff
    assert np.allclose(k, np.round(k), atol=1e-6) and k[-1] == pytest.approx(239)
    assert np.all(s.gt.valid)
    assert np.allclose(s.gt.p_m, [0.1, 0.2, 1.0]) and np.allclose(s.gt.q_wxyz, [1, 0, 0, 0])
    assert np.allclose(s.acc_lin_m_s2, 0) and np.allclose(s.q_device_wxyz, [1, 0, 0, 0])


def test_missing_gyroscope(tmp_path):
    rec = synthetic_inria_recording(tmp_path)
    (rec / "gyroscope-calibrated.txt").unlink()
    with pytest.raises(InputError, match="gyroscope-calibrated.txt"):
        inria.load(rec)


def test_wrong_column_count(tmp_path):
    rec = synthetic_inria_recording(tmp_path)
    write_rows(rec / "accelerometer.txt", [[0.1 + k / 200, 0.0, 9.81] for k in range(600)])
    with pytest.raises(InputError, match="accelerometer.txt.*column"):
        inria.load(rec)


def test_time_goes_backwards(tmp_path):
    rec = synthetic_inria_recording(tmp_path)
    t = 0.1 + np.arange(600) / 200.0
    t[300] = t[100]
    write_rows(rec / "gyroscope-calibrated.txt", np.c_[t, np.zeros((600, 3))])
    with pytest.raises(InputError, match="gyroscope-calibrated.txt.*backwards"):
        inria.load(rec)


def test_empty_file(tmp_path):
    rec = synthetic_inria_recording(tmp_path)
    (rec / "rotation-vector.txt").write_text("")
    with pytest.raises(InputError, match="rotation-vector.txt.*empty"):
        inria.load(rec)


def test_mat_without_struct(tmp_path):
    rec = synthetic_inria_recording(tmp_path)
    mat = tmp_path / "qualisys" / f"{rec.name}.mat"
    scipy.io.savemat(mat, {"Positions": np.zeros((3, 10))})
    with pytest.raises(InputError, match=f"{rec.name}.mat.*struct"):
        inria.load(rec)
