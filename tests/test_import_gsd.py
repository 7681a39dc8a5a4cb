"""The GetSensorData (gsd) importer: real IPIN 2023 logs, synthetic ones (the clock, the landmarks), bad ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import run_cli
from rate_checks import orientation_rate_error

from pdr_core.errors import InputError
from pdr_core.io.importers import gsd
from pdr_core.io.importers._geo import tangent_plane_enu
from pdr_core.io.sequence import read_sequence, write_sequence

# a ground-floor walk and the one that goes down two floors and back twice
REAL = ("IPIN2023_T3_TrainingTrial01_repetition03", "IPIN2023_T3_TrainingTrial51_repetition02")


@pytest.fixture(scope="module")
def logs(raw_data_dir) -> Path:
    return raw_data_dir / "ipin2023-t3" / "logs"


def raw(path: Path, typ: str) -> np.ndarray:
    return np.array([[float(v) for v in ln.strip().split(";")[1:] if v != ""] for ln in open(path, encoding="utf-8", errors="replace") if ln.startswith(typ + ";")])


def test_find_counts_every_log(logs):
    recs, notices = gsd.find(logs.parent)  # the dataset root: the supplementary files are not logs
    assert len(recs) == 26 and not notices and all(r.parent == logs for r in recs)
    assert gsd.name_for(recs[0]) == "IPIN2023_T3_TrainingTrial01_repetition03"


@pytest.fixture(scope="module")
def real(logs):
    return {n: gsd.load(logs / f"{n}.txt") for n in REAL}


def test_real_logs(real, logs):
    for name, seq in real.items():
        path = logs / f"{name}.txt"
        a = seq.attrs
        assert seq.name == name and a["source_format"] == "gsd" and a["device"] == "samsung SM-G930F"
        assert a["original_files"] == [f"logs/{name}.txt"] and a["logger"] == "GetSensorData 2.21"
        assert a["heading_reference"] == "true north" and 3.95 < a["magnetic_declination_deg"] < 4.08  # the museum, June 2023
        assert a["raw_rate_hz"] == {"accelerometer": 50.0, "gyroscope": 50.0, "AHRS": 50.0} and seq.rate_hz == 200.0
        # the clock: SensorTimestamp + the sensor's median (AppTimestamp - SensorTimestamp)
        acc = raw(path, "ACCE")
        off = np.median(acc[:, 0] - acc[:, 1])
        assert a["clock_offsets_s"]["accelerometer"] == pytest.approx(off, abs=1e-9)
        assert seq.t_s[0] == pytest.approx(max(acc[0, 1] + off, raw(path, "GYRO")[0, 1] + a["clock_offsets_s"]["gyroscope"], raw(path, "AHRS")[0, 1] + a["clock_offsets_s"]["AHRS"]), abs=1e-9)
        assert a["clock_spread_s"]["accelerometer"] < 0.02  # the app reads each sample within a few ms
        t_raw = acc[:, 1] + off
        inside = (t_raw >= seq.t_s[0]) & (t_raw <= seq.t_s[-1])
        back = np.stack([np.interp(t_raw[inside], seq.t_s, seq.acc_m_s2[:, j]) for j in range(3)], axis=1)
        assert np.median(np.abs(back - acc[inside, 2:5])) < 0.05
        # the landmarks: on the app clock, metres east/north of the first, their floors
        posi = raw(path, "POSI")
        g = seq.gt
        assert g.kind == "waypoints" and g.q_wxyz is None and len(g.t_s) == len(posi)
        np.testing.assert_array_equal(g.t_s, posi[:, 0])
        np.testing.assert_array_equal(g.floor, posi[:, 4])
        assert a["origin_lat_deg"] == posi[0, 2] and a["origin_lon_deg"] == posi[0, 3] and a["building"] == 100.0
        np.testing.assert_array_equal(g.p_m[0, :2], [0.0, 0.0])
        assert np.isnan(g.p_m[:, 2]).all()
        assert 60.0 < g.t_s[0] < 64.0  # the first minute: the phone waved (calibration), then still, then the walk
    assert list(real[REAL[1]].gt.floor[:5]) == [0.0, -1.0, -1.0, -2.0, -2.0] and real[REAL[1]].attrs["floors"] == [-2.0, -1.0, 0.0]


def test_ahrs_is_world_from_phone(real):
    for seq in real.values():
        e = orientation_rate_error(seq)
        assert e["world_from_phone"] < 0.35, (seq.name, e)
        assert e["phone_from_world"] > 1.0 and e["world_rate"] > 1.0, (seq.name, e)


def test_gravity_free_acceleration(real):
    for seq in real.values():
        np.testing.assert_allclose(np.linalg.norm(seq.acc_m_s2 - seq.acc_lin_m_s2, axis=1), 9.81, atol=1e-9)
        assert np.linalg.norm(seq.acc_lin_m_s2.mean(axis=0)) < 0.5  # gravity removed along the right direction


def test_landmarks_in_metres():
    lat0, lon0 = 49.4612, 11.1111
    e2 = (1 / 298.257223563) * (2 - 1 / 298.257223563)
    s = np.sin(np.radians(lat0))
    M = 6378137.0 * (1 - e2) / (1 - e2 * s * s) ** 1.5  # meridian radius of curvature, m
    N = 6378137.0 / np.sqrt(1 - e2 * s * s)  # prime vertical radius, m
    d = 1e-4  # degrees: about 11 m north, 7 m east
    enu = tangent_plane_enu(np.array([lat0 + d, lat0, lat0]), np.array([lon0, lon0 + d, lon0]), lat0, lon0)
    np.testing.assert_allclose(enu[0, :2], [0.0, M * np.radians(d)], atol=2e-6)
    # east along the parallel, which curves north of the plane: x^2 tan(lat) / 2N = 5 um
    np.testing.assert_allclose(enu[1, :2], [N * np.cos(np.radians(lat0)) * np.radians(d), 4.8e-6], atol=2e-7)
    np.testing.assert_array_equal(enu[2], 0.0)
    # 300 m away the plane's horizontal distance is the ellipsoid's within 1 mm (the drop below the plane is 7 mm)
    far = tangent_plane_enu(np.array([lat0 + 300 / M * 180 / np.pi]), np.array([lon0]), lat0, lon0)[0]
    assert abs(far[1] - 300.0) < 1e-3 and -0.008 < far[2] < -0.006


def test_magnetic_declination_and_the_turn_to_true_north():
    from pdr_core.io.importers._geo import decimal_year, magnetic_declination, to_true_north

    assert decimal_year(1686735345.765) == pytest.approx(2023.4504, abs=1e-4)  # 2023-06-14
    d, model = magnetic_declination(49.4613, 11.1108, 1686735345.765)
    assert 3.95 < d < 4.08 and model == "World Magnetic Model 2020 (pygeomag)"
    assert magnetic_declination(49.4613, 11.1108, 1.3e9)[1] == "World Magnetic Model 2010 (pygeomag)"  # 2011
    assert magnetic_declination(49.4613, 11.1108, 1.0e9) is None and magnetic_declination(49.4613, 11.1108, 1.95e9) is None  # 2001, 2031
    assert magnetic_declination(float("nan"), 11.1, 1.7e9) is None and magnetic_declination(95.0, 11.1, 1.7e9) is None
    # a heading a few degrees east of Boulder's magnetic north (declination about 8 deg east in 2025)
    d, _ = magnetic_declination(40.015, -105.27, 1.75e9)
    assert 7.0 < d < 8.5
    q = Rotation.from_euler("ZXY", [[30.0, 20.0, 5.0], [-170.0, 0.0, 0.0]], degrees=True).as_quat()[:, [3, 0, 1, 2]]
    turned = to_true_north(q, 4.0)
    np.testing.assert_allclose(np.linalg.norm(turned, axis=1), 1.0, atol=1e-15)
    R0, R1 = Rotation.from_quat(q[:, [1, 2, 3, 0]]), Rotation.from_quat(turned[:, [1, 2, 3, 0]])
    np.testing.assert_allclose((R1 * R0.inv()).as_rotvec(), [[0, 0, -np.radians(4.0)]] * 2, atol=1e-12)  # -D about up


# --- synthetic logs --------------------------------------------------------------------------------------------

HEAD = """% LogFile created by the 'GetSensorData' App for Android.
% Version 2.21 July 2021
% Manufacturer:            \tacme
% Model:                   \tX-1
% Android version Release: \t8.0.0
%
"""
OFF_ACC, OFF_GYR, OFF_AHRS = -1000.0, -1000.002, -999.999  # AppTimestamp - SensorTimestamp, per sensor (s)


def synthetic_log(n: int = 600, seed: int = 0, posi=((2.0, 49.4612, 11.1111, 0), (6.0, 49.46129, 11.1111, 0), (10.0, 49.46129, 11.11122, -1))) -> str:
    """50 Hz lines whose values are linear in sensor time (so that interpolation is exact), the app's stamps
    late by a random 0-20 ms, and landmarks on the app's clock."""
    rng = np.random.default_rng(seed)
    ts = 1000.0 + 0.02 * np.arange(n)  # sensor clock
    lines = []
    for k, t in enumerate(ts):
        u = t - 1000.0
        lat = rng.uniform(0.0, 0.02, 3)
        R = Rotation.from_euler("z", 0.3 * u)  # a flat phone turning at 0.3 rad/s
        x, y, z, w = R.as_quat()
        xyz = np.array([x, y, z]) * (1.0 if w >= 0 else -1.0)
        lines.append(f"ACCE;{t + OFF_ACC + lat[0]:.4f};{t:.4f};{0.1 * u:.5f};{-0.05 * u:.5f};9.81000;3")
        lines.append(f"MAGN;{t + OFF_ACC + lat[0]:.4f};{t:.4f};1.0;2.0;3.0;0")
        lines.append(f"GYRO;{t + OFF_GYR + lat[1]:.4f};{t:.4f};0.00000;0.00000;0.30000;3")
        lines.append(f"AHRS;{t + OFF_AHRS + lat[2]:.4f};{t:.4f};0.0;0.0;{np.degrees(0.3 * u):.4f};{xyz[0]:.8f};{xyz[1]:.8f};{xyz[2]:.8f};3")
    for k, (tp, la, lo, fl) in enumerate(posi):
        lines.insert(4 * int(tp * 50), f"POSI;{tp:.4f};{k + 1};{la:.12f};{lo:.12f};{fl};7")
    lines.insert(10, "GNSS;0.2;1686739901.999;49.461279;11.111441;380.2;171.7;4.0;0.4;18;8")
    return HEAD + "\n".join(lines) + "\n"


def test_synthetic_clock_and_landmarks(tmp_path):
    path = tmp_path / "walk_7.txt"
    path.write_text(synthetic_log())
    seq = gsd.load(path, rate_hz=100.0)
    assert seq.name == "walk_7" and seq.attrs["device"] == "acme X-1" and seq.attrs["building"] == 7.0
    offs = seq.attrs["clock_offsets_s"]
    # the median of (app - sensor): the offset plus the median latency (10 ms, of a uniform 0-20 ms)
    for k, off in (("accelerometer", OFF_ACC), ("gyroscope", OFF_GYR), ("AHRS", OFF_AHRS)):
        assert off + 0.007 < offs[k] < off + 0.013
    # every sample placed by its sensor time: a signal linear in sensor time stays linear (the app's jittered
    # stamps would bend it by up to 20 ms x 0.1 m/s^3)
    u = seq.t_s - offs["accelerometer"] - 1000.0
    inside = (u >= 0) & (u <= 0.02 * 599)
    np.testing.assert_allclose(seq.acc_m_s2[inside, 0], 0.1 * u[inside], atol=2e-5)
    np.testing.assert_allclose(seq.acc_m_s2[inside, 1], -0.05 * u[inside], atol=2e-5)
    # the orientation on the AHRS's own offset, turned to true north by the declination at the GNSS fix: NOAA's
    # World Magnetic Model 2020 gives 4.0 deg east there (49.46 N, 11.11 E) in June 2023
    a = seq.attrs
    assert a["heading_reference"] == "true north" and "true north" in a["q_device_frame"]
    assert 3.95 < a["magnetic_declination_deg"] < 4.08 and "World Magnetic Model 2020" in a["declination_source"] and "1 GNSS fixes" in a["declination_source"]
    R = Rotation.from_quat(seq.q_device_wxyz[:, [1, 2, 3, 0]])
    yaw_true = 0.3 * (seq.t_s - offs["AHRS"] - 1000.0) - np.radians(a["magnetic_declination_deg"])
    err = np.angle(np.exp(1j * (R.as_euler("zyx")[:, 0] - yaw_true)))
    assert np.max(np.abs(err)) < 2e-5  # w = sqrt(1 - |xyz|^2) from 8 decimals: 1e-8 rad, 1e-5 rad near 180 degrees
    assert orientation_rate_error(seq)["world_from_phone"] < 1e-4
    # the landmarks: at their app times, east/north of the first, floors as logged
    np.testing.assert_array_equal(seq.gt.t_s, [2.0, 6.0, 10.0])
    north = 6_372_360.0 * np.radians(9e-5)  # about 10.0 m (the meridian radius of curvature there: 6372.36 km)
    east = 6_390_503.0 * np.cos(np.radians(49.4612)) * np.radians(1.2e-4)  # about 8.7 m (the prime vertical: 6390.50 km)
    np.testing.assert_allclose(seq.gt.p_m[:, :2], [[0, 0], [0, north], [east, north]], atol=2e-3)
    np.testing.assert_array_equal(seq.gt.floor, [0.0, 0.0, -1.0])
    r = read_sequence(write_sequence(seq, tmp_path / "w.h5"))
    assert r.gt.kind == "waypoints" and r.attrs["clock_offsets_s"] == offs


def test_without_gnss_the_heading_stays_magnetic(tmp_path):
    """A log without a usable GNSS fix (none, one whose values are not numbers, one from before the magnetic model's
    years, or the 0, 0 of a phone without a fix) keeps the rotation vector's magnetic north, as logged."""
    base = synthetic_log()
    fix = "GNSS;0.2;1686739901.999;49.461279;11.111441;380.2;171.7;4.0;0.4;18;8"
    ref = gsd.load(_write(tmp_path / "with.txt", base))
    cases = (
        ("none", base.replace(fix + "\n", "")),
        ("bad", base.replace(fix, "GNSS;0.2;x;49.46;11.11")),
        ("old", base.replace("1686739901.999", "946684800.0")),  # 2000: before the magnetic model's editions
        ("null island", base.replace("49.461279;11.111441", "0.0;0.0")),  # no fix yet
    )
    for name, text in cases:
        seq = gsd.load(_write(tmp_path / f"{name}.txt", text))
        a = seq.attrs
        assert a["heading_reference"] == "magnetic north" and "magnetic_declination_deg" not in a, name
        turn = Rotation.from_quat(seq.q_device_wxyz[:, [1, 2, 3, 0]]) * Rotation.from_quat(ref.q_device_wxyz[:, [1, 2, 3, 0]]).inv()
        np.testing.assert_allclose(np.degrees(turn.as_rotvec()[:, 2]), ref.attrs["magnetic_declination_deg"], atol=1e-9)  # only the turn


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _edit(text: str, f) -> str:
    head, body = text.split("%\n", 1)
    return head + "%\n" + "\n".join(f(body.splitlines())) + "\n"


def _keep(pred):
    return lambda lines: [ln for ln in lines if pred(ln)]


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (_keep(lambda ln: ln.startswith("POSI")), "no IMU lines (ACCE, GYRO, AHRS)"),
        (_keep(lambda ln: not ln.startswith("POSI")), "no POSI line: the log has no landmark"),
        (_keep(lambda ln: not ln.startswith("AHRS")), "fewer than 2 AHRS lines"),
        (lambda lines: [*lines[:9], "GYRO;0.5;1000.5;x;0;0;3", *lines[9:]], "line 16: GYRO has a value that is not a number (0.5;1000.5;x;0;0)"),
        (lambda lines: [*lines[:9], "ACCE;0.5;1000.5;1.0", *lines[9:]], "line 16: ACCE has 3 field(s), expected at least 5"),
        (lambda lines: [ln.replace(";49.461290000000;11.111220000000;", ";94.461290000000;11.111220000000;") for ln in lines], "POSI: a latitude or longitude outside"),
        (lambda lines: [*lines[:40], lines[0], *lines[40:]], "accelerometer: time goes backwards"),
    ],
)
def test_bad_logs_are_one_line_errors(tmp_path, edit, fragment):
    path = tmp_path / "bad.txt"
    path.write_text(_edit(synthetic_log(), edit))
    with pytest.raises(InputError) as ei:
        gsd.load(path)
    msg = str(ei.value)
    assert fragment in msg and msg.startswith(str(path)) and "\n" not in msg, msg


def test_find_refuses_what_is_not_a_log(tmp_path):
    (tmp_path / "ZZ_README.txt").write_text("This package contains the datasets\n")
    with pytest.raises(InputError, match="holds no GetSensorData log"):
        gsd.find(tmp_path)


def test_cli_import_of_a_real_log(logs, tmp_path):
    res = run_cli("pdr-import", "gsd", logs / f"{REAL[0]}.txt", tmp_path / "a.h5")
    assert res.returncode == 0, res.stderr
    s = read_sequence(tmp_path / "a.h5")
    w = s.gt.p_m[:, :2]
    length = np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1))
    assert f"| {REAL[0]} | {s.duration_s:.1f} | 200 | 14 waypoints | {length:.1f} |" in res.stdout
