"""The Sensor Logger importer: the ten real exports (iOS and Android, 2021-2026, folder and zip), their signs,
orientation and GPS reference, the local-metres conversion, and one-line errors on broken exports."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import assert_clean_error, run_cli

from pdr_core.errors import InputError
from pdr_core.filter.lie import quat_to_rot, so3_log
from pdr_core.io.importers import get_importer, sensorlogger as sl
from pdr_core.io.importers._geo import WGS84_A_M, WGS84_E2, enu_from_geodetic, haversine_m
from pdr_core.io.sequence import read_sequence

G0 = 9.80665
WALK = "parabiomech__25.GPS-TRACKING__data2"  # the one walking export (Android, with GPS)
IOS_SKI = "parabiomech__25.GPS-TRACKING__data"  # iOS with GPS, no Orientation.csv, a cached fix at -108 s
LYNCH = "Lynch1206__5ARB0_1_1__data__2022-09-16_11-15-46"  # iOS 1.10.4; the same recording as a zip below

# each export of sensorlogger/MANIFEST.md: what it imports to, or the reason it is refused
# (platform, device, app version, duration s, GPS fixes kept, q_device, acc from)
OK = {
    WALK: ("android", "SM-S931N", "1.49.0", 158.4, 168, True, "Accelerometer.csv + Gravity.csv"),
    IOS_SKI: ("ios", "iPhone 12 Pro Max", "1.49", 362.9, 363, False, "Accelerometer.csv + Gravity.csv"),
    "Santollan__ML-Project---Driving__root": ("android", "SM-S926U1", "1.28", 202.9, 205, True, "Accelerometer.csv + Gravity.csv"),
    "jmandzak__ActivityDetection__root@c78494b": ("ios", "iPhone 13", "1.11", 109.3, None, True, "Accelerometer.csv + Gravity.csv"),
    LYNCH: ("ios", "iPhone 12 mini", "1.10.4", 20.5, None, True, "Accelerometer.csv + Gravity.csv"),
    LYNCH + ".zip": ("ios", "iPhone 12 mini", "1.10.4", 20.5, None, True, "Accelerometer.csv + Gravity.csv"),
    "IGORFREIRETENORIOCAVALCANTI__VisaoComputacionalTrabalho2__1": ("android", "SM-S721B", "1.60.0", 57.0, None, False, "TotalAcceleration.csv"),
}
REFUSED = {
    "jmandzak__ActivityDetection__root@e3ee571": "sampled too slowly for the filter (Gyroscope.csv 0.998 Hz, Accelerometer.csv 0.998 Hz; it needs at least 25 Hz; the app was set to one sample every 1000 ms): record at 100 Hz (10 ms)",
    "tinnytintin10__fall-detection__data": "Sensor Logger export without Accelerometer.csv (the accelerometer), which the filter needs; the export holds: Gyroscope.csv, Metadata.csv, Orientation.csv, fall.csv",
    "malimsZen__APT3010-AI__2023-11-24_07-25-54.zip": "Sensor Logger export without Gyroscope.csv (the gyroscope), which the filter needs; the app recorded: Accelerometer, Annotation, TotalAcceleration, AccelerometerUncalibrated",
}


# --- real exports ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sl_dir(raw_data_dir) -> Path:
    d = raw_data_dir / "sensorlogger"
    if not d.is_dir():
        pytest.skip(f"{d} not unpacked")
    return d


@pytest.fixture(scope="module")
def loaded(sl_dir):
    """Every export: its path (the folder, or the zip inside a staging folder) -> Sequence or InputError."""
    out = {}
    for name in list(OK) + list(REFUSED):
        (rec,), _ = sl.find(sl_dir / name)
        try:
            out[name] = (rec, sl.load(rec))
        except InputError as e:
            out[name] = (rec, e)
    return out


def _csv(path: Path) -> dict[str, np.ndarray]:
    with open(path) as fh:
        head = fh.readline().strip().split(",")
    d = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {k: d[:, i] for i, k in enumerate(head)}


def test_find_lists_the_ten_exports_folders_and_zips(sl_dir):
    recs, notices = sl.find(sl_dir)
    assert len(recs) == 10 and notices == []
    assert sum(r.suffix == ".zip" for r in recs) == 2 and all(r.suffix != ".zip" or r.is_file() for r in recs)
    assert sorted(r.name for r in recs if r.suffix == ".zip") == ["2022-09-16_11-15-46.zip", "2023-11-24_07-25-54.zip"]
    assert sl.name_for(sl_dir / (LYNCH + ".zip") / "2022-09-16_11-15-46.zip", sl_dir) == "2022-09-16_11-15-46"
    assert get_importer("sensorlogger") is sl
    # the other importers do not claim an export
    for fmt in ("inria", "oxiod", "ridi", "ronin"):
        with pytest.raises(InputError):
            get_importer(fmt).find(sl_dir / WALK)


@pytest.mark.parametrize("name", list(OK) + list(REFUSED))
def test_every_export_imports_or_is_refused_with_its_reason(loaded, name):
    rec, got = loaded[name]
    if name in REFUSED:
        assert isinstance(got, InputError)
        assert str(got) == f"{rec}: {REFUSED[name]}"
        assert "\n" not in str(got)
        return
    platform, device, app, duration, n_fix, has_q, acc_from = OK[name]
    s = got
    assert s.attrs["source_format"] == "sensorlogger" and s.attrs["platform"] == platform
    assert s.attrs["device"] == device and s.attrs["app_version"] == app
    assert s.rate_hz == 200.0 and np.allclose(np.diff(s.t_s), 1 / 200, rtol=1e-9)
    assert abs(s.duration_s - duration) < 0.1
    assert s.attrs["acc_source"] == acc_from and s.attrs["acc_lin_source"] == "device"
    assert s.acc_m_s2 is not None and (s.q_device_wxyz is not None) == has_q
    assert ("Orientation" in s.attrs["missing_streams"]) == (not has_q)
    assert "device id" not in s.attrs["metadata"] and s.attrs["metadata"]["platform"] == platform
    if n_fix is None:
        assert s.gt is None
    else:
        assert s.gt.kind == "gps" and len(s.gt.t_s) == n_fix and s.gt.valid.all()


def test_metadata_and_stream_rates(loaded):
    walk = loaded[WALK][1]
    r = walk.attrs["stream_rates_hz"]
    # Android: gyroscope at about 59 Hz, accelerometer, gravity and orientation at 100 Hz
    assert 58.5 < r["Gyroscope"] < 59.5 and abs(r["Accelerometer"] - 100) < 0.1 and abs(r["Orientation"] - 100) < 0.1
    assert walk.attrs["requested_rates_hz"]["Gyroscope"] == 100.0
    assert walk.attrs["metadata"]["recording timezone"] == "Asia/Seoul"
    assert walk.attrs["unix_time_offset_s"] == 1766385749.329
    assert walk.attrs["annotations"] == [[38.90499975585937, "My Annotation 1"]]
    ios = loaded[LYNCH][1]
    assert abs(ios.attrs["stream_rates_hz"]["Gyroscope"] - 100.4) < 0.1 and ios.attrs["metadata_version"] == "3"
    assert ios.attrs["sign_convention"].startswith("iOS")


def _still(s, win_s: float = 1.0) -> np.ndarray:
    """Samples in 1-s windows where the phone is at rest (|gyro| < 0.15 rad/s, acc spread < 0.15 m/s^2)."""
    n = int(win_s * s.rate_hz)
    g = np.linalg.norm(s.gyro_rad_s, axis=1)
    still = np.zeros(len(s), bool)
    for i in range(0, len(s) - n, n // 2):
        if g[i : i + n].max() < 0.15 and np.linalg.norm(s.acc_m_s2[i : i + n].std(0)) < 0.15:
            still[i : i + n] = True
    return still


@pytest.mark.parametrize("name", [WALK, "Santollan__ML-Project---Driving__root", LYNCH])
def test_a_phone_at_rest_reads_plus_g_along_its_up_axis(loaded, name):
    s = loaded[name][1]
    still = _still(s)
    assert still.sum() > 0.5 * s.rate_hz  # at least half a second at rest
    acc_w = np.einsum("nij,nj->ni", quat_to_rot(s.q_device_wxyz[still]), s.acc_m_s2[still])
    med = np.median(acc_w, axis=0)
    assert abs(med[2] - 9.81) < 0.06 and np.hypot(med[0], med[1]) < 0.1, med
    # acc - acc_lin is gravity, up in the phone frame: R^T [0, 0, g]
    g_i = quat_to_rot(s.q_device_wxyz)[:, 2, :] * G0
    assert np.median(np.linalg.norm(s.acc_m_s2 - s.acc_lin_m_s2 - g_i, axis=1)) < 1e-3


@pytest.mark.parametrize("name", list(OK))
def test_acc_agrees_with_the_raw_uncalibrated_accelerometer(sl_dir, loaded, name):
    """An independent check of the signs, with or without Orientation.csv: iOS writes the raw accelerometer in g
    with CoreMotion's sign (face up reads z = -1), Android in m/s^2 as the specific force."""
    rec, s = loaded[name]
    folder = sl_dir / (LYNCH if name.endswith(".zip") else name)
    u = _csv(folder / "AccelerometerUncalibrated.csv")
    k = -G0 if s.attrs["platform"] == "ios" else 1.0
    raw = k * np.stack([np.interp(s.t_s, u["seconds_elapsed"], u[c]) for c in "xyz"], axis=1)
    assert np.all(np.abs(np.median(s.acc_m_s2 - raw, axis=0)) < 0.15)
    assert np.median(np.linalg.norm(s.acc_m_s2, axis=1)) > 9.0


def _rates_from_orientation(s, lag_s: float = 0.0, n: int = 10):
    """Body rotation rate of q_device over n samples, ``log(R_k^T R_{k+n}) / (n dt)``, and the gyro's mean over
    the same interval shifted by ``lag_s``."""
    R = quat_to_rot(s.q_device_wxyz)
    w_q = so3_log(np.swapaxes(R[:-n], -1, -2) @ R[n:]) / (n / s.rate_hz)
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(s.gyro_rad_s, axis=0)])
    tq = s.t_s[:-n] + lag_s
    cq = np.stack([np.interp(tq, s.t_s, c[:-1, j]) for j in range(3)], axis=1)
    cq_end = np.stack([np.interp(tq + n / s.rate_hz, s.t_s, c[:-1, j]) for j in range(3)], axis=1)
    return w_q, (cq_end - cq) / n


@pytest.mark.parametrize(
    "name,corr_min,scale_tol",
    # measured over 50 ms: 0.978/0.983/0.990 and scale 0.982 (Android S25: its orientation turns 1.8 % slower than
    # its gyro); 0.998/0.997/1.000, 0.998 and 0.999/0.995/0.998, 0.993 (iPhones)
    [(WALK, 0.97, 0.03), (LYNCH, 0.995, 0.01), ("jmandzak__ActivityDetection__root@c78494b", 0.99, 0.01)],
)
def test_orientation_turns_at_the_gyroscope_rate(loaded, name, corr_min, scale_tol):
    """/imu/q_device is world-from-phone in the gyro's own frame: its rotation rate over 50 ms equals the gyro's,
    per axis, with scale 1 and no lag (Android's orientation comes at 100 Hz, its gyro at 59 Hz)."""
    s = loaded[name][1]
    w_q, w_g = _rates_from_orientation(s)
    moving = np.linalg.norm(w_g, axis=1) > 0.05
    corr = [np.corrcoef(w_q[moving, j], w_g[moving, j])[0, 1] for j in range(3)]
    scale = float(np.sum(w_q[moving] * w_g[moving]) / np.sum(w_g[moving] ** 2))
    assert min(corr) > corr_min and abs(scale - 1.0) < scale_tol, (corr, scale)
    lags = np.arange(-0.03, 0.0301, 0.005)
    err = [np.sqrt(np.mean(np.sum((np.subtract(*_rates_from_orientation(s, lag))) ** 2, axis=1))) for lag in lags]
    assert abs(lags[int(np.argmin(err))]) <= 0.0101, dict(zip(np.round(lags, 3), np.round(err, 4)))


def test_ios_orientation_is_turned_to_east_north_up(sl_dir, loaded):
    """iOS's x-north-z-vertical world, turned by +90 deg: the magnetic field points north (+y), tilted down."""
    s = loaded["jmandzak__ActivityDetection__root@c78494b"][1]
    m = _csv(sl_dir / "jmandzak__ActivityDetection__root@c78494b" / "Magnetometer.csv")
    b = np.stack([np.interp(s.t_s, m["seconds_elapsed"], m[c]) for c in "xyz"], axis=1)
    b_w = np.einsum("nij,nj->ni", quat_to_rot(s.q_device_wxyz), b)
    azimuth = np.degrees(np.arctan2(b_w[:, 0], b_w[:, 1]))  # from north towards east
    assert abs(np.median(azimuth)) < 15.0  # the declination
    assert np.median(b_w[:, 2]) < -20.0  # northern hemisphere: the field points down


def test_zip_form_equals_folder_form_bit_for_bit(loaded, tmp_path):
    (_, a), (_, b) = loaded[LYNCH], loaded[LYNCH + ".zip"]
    for k in ("t_s", "gyro_rad_s", "acc_lin_m_s2", "acc_m_s2", "q_device_wxyz"):
        assert getattr(a, k).tobytes() == getattr(b, k).tobytes(), k
    drop = ("original_files",)
    assert {k: v for k, v in a.attrs.items() if k not in drop} == {k: v for k, v in b.attrs.items() if k not in drop}
    assert [f.split("/", 1)[1] for f in a.attrs["original_files"]] == [f.split("/", 1)[1] for f in b.attrs["original_files"]]


def test_gps_reference_of_the_walk(sl_dir, loaded):
    s = loaded[WALK][1]
    loc = _csv(sl_dir / WALK / "Location.csv")
    g = s.gt
    assert g.kind == "gps" and len(g.t_s) == len(loc["latitude"]) == 168 and g.q_wxyz is None
    np.testing.assert_array_equal(g.t_s, loc["seconds_elapsed"])
    np.testing.assert_array_equal(g.accuracy_m, loc["horizontalAccuracy"])
    assert 3.0 < np.median(g.accuracy_m) < 4.5
    assert s.attrs["gt_origin_lat_deg"] == loc["latitude"][0] and s.attrs["gt_origin_lon_deg"] == loc["longitude"][0]
    # metres east/north of the first fix against the great-circle distance (sphere: within 0.5 %)
    d = np.hypot(g.p_m[:, 0], g.p_m[:, 1])
    hv = haversine_m(loc["latitude"][0], loc["longitude"][0], loc["latitude"], loc["longitude"])
    assert np.all(np.abs(d - hv) <= 0.005 * hv + 0.01)
    assert abs(d[-1] - 100.1) < 0.5  # start to end, as MANIFEST.md measured
    bearing = np.degrees(np.arctan2(g.p_m[-1, 0], g.p_m[-1, 1]))
    assert abs(bearing - (-0.8)) < 1.0  # nearly due north
    np.testing.assert_allclose(g.p_m[:, 2], loc["altitude"] - loc["altitude"][0], atol=1e-9)
    path = np.sum(np.linalg.norm(np.diff(g.p_m[:, :2], axis=0), axis=1))
    assert abs(path - 135.2) < 0.5


def test_gps_reference_drops_a_cached_fix_from_before_the_recording(sl_dir, loaded):
    s = loaded[IOS_SKI][1]
    loc = _csv(sl_dir / IOS_SKI / "Location.csv")
    assert loc["seconds_elapsed"][0] < -100 and len(loc["latitude"]) == 364
    assert s.attrs["gps_fixes_in_file"] == 364 and s.attrs["gps_fixes_outside_imu_span"] == 1
    assert s.gt.t_s[0] == loc["seconds_elapsed"][1] and s.attrs["gt_origin_lat_deg"] == loc["latitude"][1]
    np.testing.assert_array_equal(s.gt.accuracy_m, loc["horizontalAccuracy"][1:])


def test_pdr_import_auto_on_the_ten_exports(sl_dir, tmp_path):
    out = tmp_path / "out"
    res = run_cli("pdr-import", "auto", sl_dir, out)
    assert res.returncode == 2, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 3 and "7 of 10 recording(s) imported" in res.stderr
    for name, why in REFUSED.items():
        assert sum(why in ln and name in ln for ln in errors) == 1, (name, errors)
    files = sorted(p.stem for p in out.glob("*.h5"))
    assert files == sorted([n for n in OK if not n.endswith(".zip")] + ["2022-09-16_11-15-46"])
    walk = read_sequence(out / f"{WALK}.h5")
    assert walk.gt.kind == "gps" and walk.attrs["gt_kind"] == "gps" and len(walk.gt.t_s) == 168
    assert "| 168 gps fixes | 135.2 |" in res.stdout


def test_pdr_import_sensorlogger_reads_a_zip_in_memory(sl_dir, tmp_path):
    src = tmp_path / "exports"
    shutil.copytree(sl_dir / (LYNCH + ".zip"), src)
    before = sorted(p.name for p in src.iterdir())
    res = run_cli("pdr-import", "sensorlogger", src / "2022-09-16_11-15-46.zip", tmp_path / "walk.h5")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in src.iterdir()) == before  # nothing extracted beside the zip
    assert read_sequence(tmp_path / "walk.h5").attrs["device"] == "iPhone 12 mini"


def test_baselines_on_gps_exports_with_and_without_the_phone_orientation(loaded):
    """pdr-eval's baselines on a GPS reference: no crash without /imu/q_device (PDR, which needs it, is n/a), and the
    dense metrics are NaN against fixes."""
    from pdr_core.config import FilterConfig
    from pdr_core.pipeline.evaluate import evaluate_sequences

    rows = evaluate_sequences([loaded[WALK][1], loaded[IOS_SKI][1]], None, FilterConfig(), methods=("still", "pdr"))
    assert [(r["recording"], r["method"]) for r in rows] == [(WALK, "still"), (WALK, "pdr"), (IOS_SKI, "still"), (IOS_SKI, "pdr")]
    assert all(np.isnan(r["ate"]) and r["dataset"] == "sensorlogger" for r in rows)


# --- the local metres ---------------------------------------------------------------------------------


def test_geo_known_distances():
    # one minute of arc along the equator (the geographical mile) and along the meridian at the equator
    np.testing.assert_allclose(enu_from_geodetic(0.0, 1 / 60, 0.0, 0.0), [1855.3248, 0.0, 0.0], atol=1e-3)
    m0 = WGS84_A_M * (1 - WGS84_E2)  # meridional radius of curvature at the equator
    np.testing.assert_allclose(enu_from_geodetic(1 / 60, 0.0, 0.0, 0.0), [0.0, m0 * np.pi / 10800, 0.0], atol=1e-3)
    assert abs(m0 * np.pi / 10800 - 1842.905) < 1e-3
    # small offsets at 37 deg: the local radii of curvature
    lat0 = 37.3287405
    s = np.sin(np.radians(lat0))
    n = WGS84_A_M / np.sqrt(1 - WGS84_E2 * s * s)
    m = n * (1 - WGS84_E2) / (1 - WGS84_E2 * s * s)
    d = 1e-3  # degrees, about 100 m
    e = enu_from_geodetic(lat0, 127.0 + d, lat0, 127.0)[0]
    nn = enu_from_geodetic(lat0 + d, 127.0, lat0, 127.0)[1]
    assert abs(e - n * np.cos(np.radians(lat0)) * np.radians(d)) < 1e-4 and abs(nn - m * np.radians(d)) < 1e-3
    # the stated accuracy: 50 km along the equator, the tangent plane is shorter by d^3 / (6 a^2) = 0.51 m
    dl = 50_000.0 / WGS84_A_M
    east = enu_from_geodetic(0.0, np.degrees(dl), 0.0, 0.0)[0]
    assert abs((50_000.0 - east) - 50_000.0**3 / (6 * WGS84_A_M**2)) < 1e-3
    # against the haversine on a sphere, within 0.5 %, 5 km in every direction
    ang = np.radians(np.arange(0, 360, 30))
    lat, lon = 37.0 + 0.045 * np.cos(ang), 127.0 + 0.056 * np.sin(ang)
    p = enu_from_geodetic(lat, lon, 37.0, 127.0)
    hv = haversine_m(37.0, 127.0, lat, lon)
    assert np.all(np.abs(np.hypot(p[:, 0], p[:, 1]) / hv - 1) < 0.005)
    # heights: up is the difference of the altitudes, NaN where unknown
    np.testing.assert_array_equal(enu_from_geodetic([37.0, 37.0], [127.0, 127.0], 37.0, 127.0, [110.0, np.nan], 100.0)[:, 2], [10.0, np.nan])


# --- synthetic exports ----------------------------------------------------------------------------------


def _write(path: Path, header: list[str], rows: np.ndarray, fmt=repr) -> None:
    lines = [",".join(header)] + [",".join(str(int(v)) if i == 0 else fmt(float(v)) for i, v in enumerate(r)) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def synthetic_export(
    folder: Path, platform: str = "android", rate_hz: float = 100.0, duration_s: float = 10.0, *, standardised: bool = False, gyro_hole_s=None, fixes=None
) -> Path:
    """A Sensor Logger export of a phone lying face up, turning about its z axis at 0.3 rad/s and shaken along
    x (0.5 sin(2 pi t) m/s^2), written with each platform's conventions (column orders, signs, world frame).

    ``standardised``: an iOS export with "Standardise Units & Frames" on (Android's signs). ``gyro_hole_s``:
    ``(a, b)``, gyroscope rows in that span left out. ``fixes``: rows ``(t, lat, lon, horizontalAccuracy)`` of an
    Android ``Location.csv``."""
    folder.mkdir(parents=True)
    epoch_s = 1.7e9
    t = 0.05 + np.arange(int(duration_s * rate_hz)) / rate_hz
    ns = np.round((epoch_s + t) * 1e9)
    yaw_enu = 0.3 * t
    a = np.c_[0.5 * np.sin(2 * np.pi * t), np.zeros_like(t), np.zeros_like(t)]
    gyro = np.c_[np.zeros_like(t), np.zeros_like(t), np.full_like(t, 0.3)]
    up = np.c_[np.zeros_like(t), np.zeros_like(t), np.full_like(t, G0)]
    xyz = ["time", "seconds_elapsed", "z", "y", "x"]
    zyx = lambda v: np.c_[ns, t, v[:, 2], v[:, 1], v[:, 0]]  # noqa: E731
    ios = platform == "ios"
    s = -1.0 if ios and not standardised else 1.0
    keep = np.ones(len(t), bool) if gyro_hole_s is None else ~((t > gyro_hole_s[0]) & (t < gyro_hole_s[1]))
    _write(folder / "Gyroscope.csv", xyz, zyx(gyro)[keep])
    _write(folder / "Accelerometer.csv", xyz, zyx(s * a))
    _write(folder / "Gravity.csv", xyz, zyx(s * up))
    yaw = yaw_enu - np.pi / 2 if ios else yaw_enu  # iOS: x-north world
    qw, qz = np.cos(yaw / 2), np.sin(yaw / 2)
    zero = np.zeros_like(t)
    if ios:
        _write(folder / "Orientation.csv", ["time", "seconds_elapsed", "yaw", "qx", "qz", "roll", "qw", "qy", "pitch"], np.c_[ns, t, yaw, zero, qz, zero, qw, zero, zero])
        meta = "version,device name,recording time,platform,appVersion,device id,sensors,sampleRateMs,standardisation\n3,iPhone Test,2024-01-01_00-00-00,ios,1.49,x,Accelerometer|Gravity|Gyroscope|Orientation,{ms}|{ms}|{ms}|{ms}," + ("true" if standardised else "false")
    else:
        _write(folder / "Orientation.csv", ["time", "seconds_elapsed", "qz", "qy", "qx", "qw", "roll", "pitch", "yaw"], np.c_[ns, t, qz, zero, zero, qw, zero, zero, -yaw])
        meta = (
            "version,device name,recording epoch time,recording time,recording timezone,platform,appVersion,device id,sensors,sampleRateMs,standardisation\n"
            f"3,Pixel Test,{int(epoch_s * 1000)},2024-01-01_00-00-00,UTC,android,1.49.0,x,Accelerometer|Gravity|Gyroscope|Orientation,{{ms}}|{{ms}}|{{ms}}|{{ms}},false"
        )
    (folder / "Metadata.csv").write_text(meta.format(ms=int(round(1000 / rate_hz))))  # no trailing newline, as the app
    (folder / "Annotation.csv").write_text("")
    if fixes is not None:
        head = "time,seconds_elapsed,bearingAccuracy,speedAccuracy,verticalAccuracy,horizontalAccuracy,speed,bearing,altitude,longitude,latitude"
        rows = [f"{int((epoch_s + f[0]) * 1e9)},{f[0]!r},0,0,-1,{f[3]!r},0,0,0,{f[2]!r},{f[1]!r}" for f in fixes]
        (folder / "Location.csv").write_text("\n".join([head] + rows) + "\n")
    return folder


def test_synthetic_ios_and_android_exports_import_to_the_same_motion(tmp_path):
    a = sl.load(synthetic_export(tmp_path / "android"))
    i = sl.load(synthetic_export(tmp_path / "ios", "ios"))
    t = a.t_s
    np.testing.assert_allclose(a.acc_lin_m_s2[:, 0], 0.5 * np.sin(2 * np.pi * t), atol=2e-3)  # linear interpolation
    np.testing.assert_allclose(a.acc_m_s2[:, 2], G0, atol=1e-12)
    for k in ("gyro_rad_s", "acc_lin_m_s2", "acc_m_s2"):
        np.testing.assert_allclose(getattr(i, k), getattr(a, k), atol=1e-12, err_msg=k)
    # both in east-north-up: yaw 0.3 t (slerp between 100 Hz samples)
    for s in (a, i):
        yaw = 2 * np.arctan2(s.q_device_wxyz[:, 3], s.q_device_wxyz[:, 0])
        np.testing.assert_allclose(np.unwrap(yaw), 0.3 * t, atol=1e-9)


def test_synthetic_standardised_ios_export(tmp_path):
    """"Standardise Units & Frames" on: iOS written with Android's signs; the import is the same motion."""
    a = sl.load(synthetic_export(tmp_path / "android"))
    i = sl.load(synthetic_export(tmp_path / "ios", "ios", standardised=True))
    assert i.attrs["sign_convention"] == "Android (as written)" and "not verified" in i.attrs["q_device_source"]
    for k in ("acc_lin_m_s2", "acc_m_s2", "q_device_wxyz"):
        np.testing.assert_allclose(getattr(i, k), getattr(a, k), atol=1e-9, err_msg=k)


def test_synthetic_gap_keeps_the_longest_span(tmp_path):
    s = sl.load(synthetic_export(tmp_path / "e", duration_s=20.0, gyro_hole_s=(4.0, 6.0)))
    assert abs(s.t_s[0] - 6.0) < 0.011 and abs(s.t_s[-1] - 20.04) < 0.006
    assert abs(s.attrs["dropped_for_gaps_s"] - 5.95) < 0.02 and "Gyroscope: 1 gap(s), longest 2.0" in s.attrs["sync_report"]


def test_synthetic_location_fixes(tmp_path):
    fixes = [(-50.0, 48.0, 2.0, 5.0), (1.0, 48.0, 2.0, 4.0), (3.0, 48.0001, 2.0, -1.0), (5.0, 48.0002, 2.0001, 6.0), (40.0, 48.1, 2.0, 3.0)]
    s = sl.load(synthetic_export(tmp_path / "e", fixes=fixes))
    g = s.gt
    assert g.kind == "gps" and list(g.t_s) == [1.0, 3.0, 5.0]  # -50 s and 40 s are outside the IMU span
    assert list(g.valid) == [True, False, True] and np.isnan(g.p_m[1]).all()  # accuracy -1: invalid
    np.testing.assert_array_equal(g.accuracy_m, [4.0, np.nan, 6.0])
    assert np.isnan(g.p_m[:, 2]).all()  # verticalAccuracy -1: height unknown
    np.testing.assert_allclose(g.p_m[2, :2], enu_from_geodetic(48.0002, 2.0001, 48.0, 2.0)[:2], rtol=1e-12)
    assert s.attrs["gps_fixes_outside_imu_span"] == 2 and s.attrs["gps_fixes_invalid"] == 1
    header_only = synthetic_export(tmp_path / "h", fixes=[])
    assert sl.load(header_only).gt is None
    # Android's magnetic north turned to true north by the declination at the first fix (48 N, 2 E, late 2023: the
    # World Magnetic Model's 1.5-2 deg east); an export without a fix keeps it
    a = s.attrs
    assert a["heading_reference"] == "true north" and 1.0 < a["magnetic_declination_deg"] < 2.5 and "first GPS fix" in a["declination_source"]
    plain = sl.load(synthetic_export(tmp_path / "p"))
    assert plain.attrs["heading_reference"] == "magnetic north" and "magnetic_declination_deg" not in plain.attrs
    yaw = lambda q: np.unwrap(2 * np.arctan2(q[:, 3], q[:, 0]))  # noqa: E731 (the phone turns about z only)
    np.testing.assert_allclose(yaw(s.q_device_wxyz) - yaw(plain.q_device_wxyz), -np.radians(a["magnetic_declination_deg"]), atol=1e-9)


def test_synthetic_export_with_total_acceleration_and_no_accelerometer(tmp_path):
    """Some Android phones give only TotalAcceleration.csv (with gravity): acc from it, acc_lin derived with
    Orientation.csv."""
    rec = synthetic_export(tmp_path / "e")
    ref = sl.load(rec)
    text = (rec / "Accelerometer.csv").read_text().splitlines()
    tot = [text[0]] + [",".join(c if k < 2 else repr(float(c) + (G0 if k == 2 else 0.0)) for k, c in enumerate(ln.split(","))) for ln in text[1:]]
    (rec / "TotalAcceleration.csv").write_text("\n".join(tot) + "\n")
    (rec / "Accelerometer.csv").unlink()
    (rec / "Gravity.csv").unlink()
    s = sl.load(rec)
    assert s.attrs["acc_source"] == "TotalAcceleration.csv" and s.attrs["acc_lin_source"] == "derived: acc - R_device^T g"
    np.testing.assert_allclose(s.acc_m_s2, ref.acc_m_s2, atol=1e-9)
    np.testing.assert_allclose(s.acc_lin_m_s2, ref.acc_lin_m_s2, atol=1e-9)
    (rec / "Orientation.csv").unlink()
    with pytest.raises(InputError, match="without Accelerometer.csv"):
        sl.load(rec)


def test_synthetic_rates_and_one_second_sampling(tmp_path):
    s = sl.load(synthetic_export(tmp_path / "a"), rate_hz=100.0)
    assert s.rate_hz == 100.0 and abs(s.duration_s - 9.99) < 1e-9
    with pytest.raises(InputError, match=r"sampled too slowly for the filter \(Gyroscope.csv 1 Hz, Accelerometer.csv 1 Hz; it needs at least 25 Hz; the app was set to one sample every 1000 ms\): record at 100 Hz"):
        sl.load(synthetic_export(tmp_path / "slow", rate_hz=1.0, duration_s=60.0))


@pytest.mark.parametrize(
    "how,fragment",
    [
        ("no gyroscope", "{rec}: Sensor Logger export without Gyroscope.csv (the gyroscope), which the filter needs; the app recorded: Accelerometer, Gravity, Gyroscope, Orientation"),
        ("no accelerometer", "{rec}: Sensor Logger export without Accelerometer.csv (the accelerometer), which the filter needs"),
        ("truncated", "{rec}/Accelerometer.csv: data row 1000 has 4 fields, the header 5 (the file is truncated)"),
        ("missing column", "{rec}/Gyroscope.csv: missing column 'x'; the header is time,seconds_elapsed,z,y"),
        ("not a number", "{rec}/Gravity.csv: data row 7: y is not a number ('abc')"),
        ("empty", "{rec}/Orientation.csv: file is empty"),
        ("time backwards", "{rec}/Gyroscope.csv: Gyroscope: time goes backwards at row 500"),
        ("gravity flipped", "{rec}: Orientation.csv and Gravity.csv disagree on the phone's up axis (median angle 180 deg): an unknown sign convention (platform android, standardisation false)"),
    ],
)
def test_broken_exports_give_one_line_and_no_output(tmp_path, how, fragment):
    rec = synthetic_export(tmp_path / "export")
    if how == "no gyroscope":
        (rec / "Gyroscope.csv").unlink()
    elif how == "no accelerometer":
        (rec / "Accelerometer.csv").unlink()
    elif how == "truncated":
        lines = (rec / "Accelerometer.csv").read_text().splitlines()
        cells = lines[-1].split(",")
        lines[-1] = ",".join(cells[:3]) + "," + cells[3][:4]  # cut inside the 4th field of the last row
        (rec / "Accelerometer.csv").write_text("\n".join(lines))
    elif how == "missing column":
        lines = (rec / "Gyroscope.csv").read_text().splitlines()
        (rec / "Gyroscope.csv").write_text("\n".join(ln.rsplit(",", 1)[0] for ln in lines) + "\n")
    elif how == "not a number":
        lines = (rec / "Gravity.csv").read_text().splitlines()
        cells = lines[7].split(",")
        cells[3] = "abc"
        lines[7] = ",".join(cells)
        (rec / "Gravity.csv").write_text("\n".join(lines) + "\n")
    elif how == "empty":
        (rec / "Orientation.csv").write_text("")
    elif how == "time backwards":
        lines = (rec / "Gyroscope.csv").read_text().splitlines()
        lines[500], lines[501] = lines[501], lines[500]
        (rec / "Gyroscope.csv").write_text("\n".join(lines) + "\n")
    elif how == "gravity flipped":
        lines = (rec / "Gravity.csv").read_text().splitlines()
        flip = [",".join(c if k < 2 else repr(-float(c)) for k, c in enumerate(ln.split(","))) for ln in lines[1:]]
        (rec / "Gravity.csv").write_text("\n".join(lines[:1] + flip) + "\n")
    msg = fragment.format(rec=rec)
    with pytest.raises(InputError) as exc:
        sl.load(rec)
    assert str(exc.value).startswith(msg) and "\n" not in str(exc.value), str(exc.value)
    # the same as a zip export
    zpath = tmp_path / "export.zip"
    with zipfile.ZipFile(zpath, "w") as z:
        for p in sorted(rec.iterdir()):
            z.write(p, p.name)
    with pytest.raises(InputError) as zexc:
        sl.load(zpath)
    assert str(zexc.value) == str(exc.value).replace(str(rec), str(zpath))
    if how == "truncated":  # and on the command line: one line, exit 2, no output
        out = tmp_path / "out"
        line = assert_clean_error(run_cli("pdr-import", "sensorlogger", rec, out), msg)
        assert line == f"pdr-import: error: {exc.value}"
        assert not out.exists() or not any(out.iterdir())


def test_find_refuses_what_is_not_an_export(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no Sensor Logger export"):
        sl.find(tmp_path / "empty")
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bad.zip: not a Sensor Logger export"):
        sl.find(tmp_path / "bad.zip")
    synthetic_export(tmp_path / "tree" / "a" / "exp1")
    synthetic_export(tmp_path / "tree" / "exp2")
    (tmp_path / "tree" / "other.zip").write_bytes(b"junk")
    recs, notices = sl.find(tmp_path / "tree")
    assert [r.name for r in recs] == ["exp1", "exp2"] and len(notices) == 1 and "other.zip: not a Sensor Logger export" in notices[0]
