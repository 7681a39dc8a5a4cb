"""The indoor-location-competition (xyz10) importer: real path files, synthetic ones, bad ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import run_cli
from rate_checks import orientation_rate_error

from pdr_core.errors import InputError
from pdr_core.io.importers import xyz10
from pdr_core.io.importing import plan_import
from pdr_core.io.sequence import read_sequence, write_sequence

# three real walks: the shortest kind (4 waypoints, basement), the top floor of the other mall, and one whose last
# waypoint comes after the last IMU sample
REAL = {
    "site1/B1/path_data_files/5dda14979191710006b5720e.txt": (-1.0, 4),
    "site2/F8/path_data_files/5dd4da9cd48f840006f144e0.txt": (7.0, 8),
    "site1/F1/path_data_files/5dd9efa99191710006b57090.txt": (0.0, None),
}


@pytest.fixture(scope="module")
def root(raw_data_dir) -> Path:
    return raw_data_dir / "xyz10-indoor"


def raw_lines(path: Path, typ: str) -> np.ndarray:
    rows = [ln.rstrip("\n").split("\t") for ln in open(path, encoding="utf-8") if f"\t{typ}\t" in ln]
    return np.array([[float(r[0]) / 1000.0] + [float(v) for v in r[2:5] if v != ""] for r in rows])


def test_find_counts_every_path_file(root):
    recs, notices = xyz10.find(root)
    assert len(recs) == 988 and not notices
    assert len({xyz10.name_for(r, root) for r in recs}) == 988
    assert sum("/site1/" in r.as_posix() for r in recs) == 571 and sum("/site2/" in r.as_posix() for r in recs) == 417


@pytest.fixture(scope="module")
def real(root):
    return {rel: xyz10.load(root / "data" / rel) for rel in REAL}


def test_real_recordings(real, root):
    for rel, seq in real.items():
        path = root / "data" / rel
        site, floor = rel.split("/")[:2]
        fl, n_wp = REAL[rel]
        assert seq.name == f"xyz10_{site}_{floor}_{path.stem}"
        a = seq.attrs
        assert a["source_format"] == "xyz10" and a["device"] == "OPPO PBCM10" and a["floor"] == floor
        assert a["site"] == ("5dd3d7732a57a34356595932" if site == "site1" else "5dbc1d84c1eb61796cf7c010")
        assert a["original_files"] == [f"data/{rel}"] and a["rate_hz"] == 200.0 and a["raw_rate_hz"] == 50.0
        info = json.loads((root / "data" / site / floor / "floor_info.json").read_text())["map_info"]
        assert a["floor_plan_size_m"] == [info["width"], info["height"]]
        assert (root / a["floor_image"]).is_file() and a["floor_image"] == f"data/{site}/{floor}/floor_image.png"
        assert a["acc_lin_source"] == "derived: acc - R_device^T g" and "not necessarily north-aligned" in a["gt_frame"]
        # the clock: the file's unix milliseconds / 1000, uniform at 200 Hz over the IMU's span
        acc = raw_lines(path, "TYPE_ACCELEROMETER")
        assert seq.t_s[0] == pytest.approx(acc[0, 0], abs=1e-6) and seq.t_s[-1] == pytest.approx(acc[-1, 0], abs=5e-3)
        assert np.allclose(np.diff(seq.t_s), 0.005, rtol=1e-4)
        # the waypoints as in the file, on the same clock, z unknown, the floor from the folder
        wp = raw_lines(path, "TYPE_WAYPOINT")
        g = seq.gt
        assert g.kind == "waypoints" and g.q_wxyz is None and g.valid.all()
        assert n_wp is None or len(g.t_s) == n_wp
        np.testing.assert_array_equal(g.t_s, wp[:, 0])
        np.testing.assert_array_equal(g.p_m[:, :2], wp[:, 1:3])
        assert np.isnan(g.p_m[:, 2]).all() and np.all(g.floor == fl) and a["floor_number"] == fl
        assert 0.09 < seq.t_s[0] - g.t_s[0] < 0.41  # the surveyor taps the start, then the logging starts
        # the accelerometer at its own samples (inside the 200-Hz grid's span): linear interpolation keeps them
        inside = (acc[:, 0] >= seq.t_s[0]) & (acc[:, 0] <= seq.t_s[-1])
        back = np.stack([np.interp(acc[inside, 0], seq.t_s, seq.acc_m_s2[:, j]) for j in range(3)], axis=1)
        assert np.median(np.abs(back - acc[inside, 1:4])) < 0.05


def test_rotation_vector_is_world_from_phone(real):
    for seq in real.values():
        e = orientation_rate_error(seq)
        assert e["world_from_phone"] < 0.4, (seq.name, e)
        assert e["phone_from_world"] > 1.0 and e["world_rate"] > 1.5 * e["world_from_phone"], (seq.name, e)


def test_gravity_free_acceleration(real):
    for seq in real.values():
        np.testing.assert_allclose(np.linalg.norm(seq.acc_m_s2 - seq.acc_lin_m_s2, axis=1), 9.81, atol=1e-9)
        assert np.linalg.norm(seq.acc_lin_m_s2.mean(axis=0)) < 0.5  # gravity removed along the right direction
        assert abs(np.median(np.linalg.norm(seq.acc_m_s2, axis=1)) - 9.81) < 0.5  # m/s^2 (walking: 9.8 on average)


def test_round_trip_and_summary(real, root, tmp_path):
    rel = "site2/F8/path_data_files/5dd4da9cd48f840006f144e0.txt"
    seq = real[rel]
    r = read_sequence(write_sequence(seq, tmp_path / "a.h5"))
    assert r.gt.kind == "waypoints" and r.attrs["floor_plan_size_m"] == seq.attrs["floor_plan_size_m"]
    np.testing.assert_array_equal(r.gt.floor, seq.gt.floor)
    res = run_cli("pdr-import", "xyz10", root / "data" / rel, tmp_path / "b.h5")
    assert res.returncode == 0, res.stderr
    w = seq.gt.p_m[:, :2]
    length = np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1))
    assert f"| {seq.name} | {seq.duration_s:.1f} | 200 | 8 waypoints | {length:.1f} |" in res.stdout


# --- synthetic path files -------------------------------------------------------------------------------------

T0_MS = 1_600_000_000_000
OMEGA_RAD_S = 0.5  # a constant turn about the vertical, the phone tilted 30 degrees about its x axis
TILT = Rotation.from_euler("x", 30, degrees=True)
HEADER = [
    f"#\tstartTime:{T0_MS}",
    "#\tSiteID:s0\tSiteName:Test mall\tFloorId:f0\tFloorName:B2",
    "#\tBrand:ACME\tModel:Phone 1\tAndroidName:10\tAPILevel:29\t",
    "#\ttype:1\tname:Test Accelerometer\tversion:1\tvendor:x\tresolution:0.01\tpower:0.1\tmaximumRange:40",
]


def synthetic_lines(n: int = 500, waypoints=((0, 1.0, 2.0), (4000, 5.0, 2.0), (9000, 5.0, 8.0))) -> list[str]:
    """A phone turning at OMEGA about the vertical, 50 Hz for n samples, every 20 ms except a jitter of 1 ms."""
    lines = list(HEADER)
    ms = T0_MS + 100 + 20 * np.arange(n) + (np.arange(n) % 7 == 3)
    for t_ms in ms:
        t = (t_ms - T0_MS - 100) / 1000.0
        R = Rotation.from_euler("z", OMEGA_RAD_S * t) * TILT  # world-from-phone
        acc = R.inv().apply([0.0, 0.0, 9.81])
        gyro = TILT.inv().apply([0.0, 0.0, OMEGA_RAD_S])
        x, y, z, w = R.as_quat()
        xyz = np.array([x, y, z]) * (1.0 if w >= 0 else -1.0)  # Android: w >= 0
        lines.append(f"{t_ms}\tTYPE_ACCELEROMETER\t{acc[0]:.9f}\t{acc[1]:.9f}\t{acc[2]:.9f}\t3")
        lines.append(f"{t_ms}\tTYPE_MAGNETIC_FIELD\t1.0\t2.0\t3.0\t3")
        lines.append(f"{t_ms}\tTYPE_GYROSCOPE\t{gyro[0]:.9f}\t{gyro[1]:.9f}\t{gyro[2]:.9f}\t3")
        lines.append(f"{t_ms}\tTYPE_ROTATION_VECTOR\t{xyz[0]:.9f}\t{xyz[1]:.9f}\t{xyz[2]:.9f}\t3")
    for dt_ms, x, y in waypoints:
        lines.insert(len(HEADER) + 4 * min(n - 1, dt_ms // 20), f"{T0_MS + 90 + dt_ms}\tTYPE_WAYPOINT\t{x}\t{y}")
    lines.append(f"{T0_MS + 100 + 20 * n}\tTYPE_WIFI\tssid\t0e:74:9c:a7:b2:e4\t-43\t5805\t1")
    lines.append(f"#\tendTime:{T0_MS + 100 + 20 * n}")
    return lines


def write_lines(path: Path, lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_synthetic_turn(tmp_path):
    path = write_lines(tmp_path / "site9" / "B2" / "path_data_files" / "abc.txt", synthetic_lines())
    (tmp_path / "site9" / "B2" / "floor_info.json").write_text('{"map_info": {"height": 50.0, "width": 80.0}}')
    seq = xyz10.load(path, rate_hz=100.0)
    assert seq.name == "xyz10_site9_B2_abc" and seq.rate_hz == 100.0 and seq.attrs["device"] == "ACME Phone 1"
    assert seq.attrs["floor_plan_size_m"] == [80.0, 50.0] and "floor_image" not in seq.attrs
    assert seq.attrs["site"] == "s0" and seq.attrs["site_name"] == "Test mall" and json.loads(seq.attrs["sensors"]) == ["Test Accelerometer"]
    t = seq.t_s - (T0_MS + 100) / 1000.0
    # unix seconds: the 200-Hz grid from the first stamp to the last (9.98 s) within float64's 0.24 us there
    assert t[0] == pytest.approx(0.0, abs=1e-6) and 9.98 - 0.01 < t[-1] <= 9.98 + 1e-6
    # the orientation: the analytic rotation at every sample (slerp is exact on a constant-rate turn), through the
    # w >= 0 sign changes of Android's rotation vector (the turn passes 180 degrees)
    R_true = Rotation.from_euler("z", OMEGA_RAD_S * t[:, None]) * TILT
    R_imp = Rotation.from_quat(seq.q_device_wxyz[:, [1, 2, 3, 0]])
    assert np.max((R_true.inv() * R_imp).magnitude()) < 2e-5
    np.testing.assert_allclose(seq.gyro_rad_s, np.tile(TILT.inv().apply([0, 0, OMEGA_RAD_S]), (len(seq), 1)), atol=1e-8)
    # at rest apart from the turn: no gravity-free acceleration
    assert np.max(np.abs(seq.acc_lin_m_s2)) < 1e-3
    # the waypoints in time order (the first lies before the IMU), at their own times, on floor B2 = -2
    np.testing.assert_allclose(seq.gt.t_s - (T0_MS + 100) / 1000.0, [-0.01, 3.99, 8.99], atol=1e-6)
    np.testing.assert_array_equal(seq.gt.p_m[:, :2], [[1.0, 2.0], [5.0, 2.0], [5.0, 8.0]])
    np.testing.assert_array_equal(seq.gt.floor, [-2.0, -2.0, -2.0])


def test_waypoints_out_of_line_order_and_duplicate_stamps(tmp_path):
    lines = synthetic_lines()
    i = _at(lines, "TYPE_ACCELEROMETER", 1)
    lines.insert(i + 1, lines[i])  # a repeated accelerometer line
    lines.insert(len(lines) - 2, f"{T0_MS + 90 + 2000}\tTYPE_WAYPOINT\t3.0\t2.0")  # logged late, as upstream does
    seq = xyz10.load(write_lines(tmp_path / "a.txt", lines))
    np.testing.assert_array_equal(seq.gt.p_m[:, 0], [1.0, 3.0, 5.0, 5.0])
    assert "accelerometer: 1 duplicate stamps removed" in seq.attrs["sync_report"]
    assert seq.name == "xyz10_a"  # outside a site/floor layout: the path id alone


def test_kaggle_layout(tmp_path):
    path = write_lines(tmp_path / "train" / "5a0546857ecc773753327266" / "B2" / "5e15730aa280850006f3d005.txt", synthetic_lines())
    meta = tmp_path / "metadata" / "5a0546857ecc773753327266" / "B2"
    meta.mkdir(parents=True)
    (meta / "floor_info.json").write_text('{"map_info": {"height": 10.0, "width": 20.0}}')
    (meta / "floor_image.png").write_bytes(b"\x89PNG")
    seq = xyz10.load(path)
    assert seq.name == "xyz10_5a0546857ecc773753327266_B2_5e15730aa280850006f3d005"
    assert seq.attrs["floor_plan_size_m"] == [20.0, 10.0]
    assert seq.attrs["floor_image"] == "metadata/5a0546857ecc773753327266/B2/floor_image.png"
    assert seq.attrs["original_files"] == ["train/5a0546857ecc773753327266/B2/5e15730aa280850006f3d005.txt"]


def test_floor_numbers():
    for name, n in (("F1", 0), ("1F", 0), ("F8", 7), ("B1", -1), ("B2", -2), ("2B", -2)):
        assert xyz10.floor_number(name) == n
    for name in ("G", "L1", "", "P1"):
        assert np.isnan(xyz10.floor_number(name))


def test_auto_finds_both_layouts(tmp_path):
    write_lines(tmp_path / "xyz" / "site1" / "F1" / "path_data_files" / "p1.txt", synthetic_lines())
    (tmp_path / "xyz" / "notes.txt").write_text("not a path file\n")
    from test_import_gsd import synthetic_log

    (tmp_path / "gsd").mkdir()
    (tmp_path / "gsd" / "walk_1.txt").write_text(synthetic_log())
    plan, _ = plan_import("auto", tmp_path, tmp_path / "out")
    assert sorted((f, n) for f, _, n, _ in plan) == [("gsd", "walk_1"), ("xyz10", "xyz10_site1_F1_p1")]


def _drop(typ: str):
    return lambda lines: [ln for ln in lines if f"\t{typ}\t" not in ln]


def _at(lines: list[str], typ: str, k: int = 0) -> int:
    """Index of the k-th line of type ``typ``."""
    return [i for i, ln in enumerate(lines) if f"\t{typ}\t" in ln][k]


def _bad_value(lines):
    i = _at(lines, "TYPE_GYROSCOPE", 3)
    return [*lines[:i], lines[i].replace("TYPE_GYROSCOPE\t", "TYPE_GYROSCOPE\tabc\t", 1), *lines[i + 1 :]]


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda lines: lines[: len(HEADER)], "no IMU lines (TYPE_ACCELEROMETER, TYPE_GYROSCOPE, TYPE_ROTATION_VECTOR)"),
        (_drop("TYPE_ROTATION_VECTOR"), "fewer than 2 TYPE_ROTATION_VECTOR lines"),
        (lambda lines: [ln.replace("\t3.0\t3", "\tx\t3") if "TYPE_MAGNETIC" in ln else ln for ln in lines], None),  # ignored lines may hold anything
        (_bad_value, "line 20: TYPE_GYROSCOPE has a value that is not a number (1600000000161 abc"),
        (lambda lines: [*lines[:7], "1600000000120\tTYPE_ACCELEROMETER\t1.0", *lines[7:]], "line 8: TYPE_ACCELEROMETER has 1 value(s), expected 3"),
        (lambda lines: [*lines[:400], lines[_at(lines, "TYPE_ACCELEROMETER")], *lines[400:]], "accelerometer: time goes backwards"),
        (lambda lines: [ln.replace("TYPE_WAYPOINT\t5.0\t8.0", "TYPE_WAYPOINT\tnan\t8.0") for ln in lines], "waypoint 3 is not finite"),
    ],
)
def test_bad_files_are_one_line_errors(tmp_path, edit, fragment):
    path = write_lines(tmp_path / "bad.txt", edit(synthetic_lines()))
    if fragment is None:
        assert xyz10.load(path).gt.kind == "waypoints"
        return
    with pytest.raises(InputError) as ei:
        xyz10.load(path)
    msg = str(ei.value)
    assert fragment in msg and msg.startswith(str(path)) and "\n" not in msg, msg


def test_a_path_file_without_waypoints_tracks_without_a_reference(tmp_path):
    path = write_lines(tmp_path / "in" / "nowp.txt", _drop("TYPE_WAYPOINT")(synthetic_lines()))
    seq = xyz10.load(path)
    assert seq.gt is None and "gt_frame" not in seq.attrs and seq.q_device_wxyz is not None
    with_wp = xyz10.load(write_lines(tmp_path / "wp.txt", synthetic_lines()))
    np.testing.assert_array_equal(seq.acc_m_s2, with_wp.acc_m_s2)  # the same IMU, only the reference differs
    res = run_cli("pdr-run", path, "--out-dir", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "out" / "xyz10_nowp.h5").exists()
    assert "verdict: xyz10_nowp" in res.stdout and " | walked " in res.stdout


def test_find_refuses_what_is_not_a_path_file(tmp_path):
    (tmp_path / "readme.txt").write_text("hello\n")
    with pytest.raises(InputError, match="holds no indoor-location-competition path file"):
        xyz10.find(tmp_path)
    with pytest.raises(InputError, match="not an indoor-location-competition path file"):
        xyz10.find(tmp_path / "readme.txt")


def test_cli_reports_a_bad_file_and_imports_the_others(tmp_path):
    write_lines(tmp_path / "in" / "good.txt", synthetic_lines())
    write_lines(tmp_path / "in" / "norv.txt", _drop("TYPE_ROTATION_VECTOR")(synthetic_lines()))
    res = run_cli("pdr-import", "xyz10", tmp_path / "in", tmp_path / "out")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "| xyz10_good | 10.0 | 200 | 3 waypoints |" in res.stdout
    assert "fewer than 2 TYPE_ROTATION_VECTOR lines" in res.stdout
    assert (tmp_path / "out" / "xyz10_good.h5").exists() and not (tmp_path / "out" / "xyz10_norv.h5").exists()
    assert "1 of 2 recording(s) imported" in res.stderr


def test_held_rotation_vector_rows_are_bridged_by_the_gyro(tmp_path):
    lines = synthetic_lines()
    rv = [i for i, ln in enumerate(lines) if "\tTYPE_ROTATION_VECTOR\t" in ln]
    for i in rv[100:130]:  # the logger repeats the value of sample 99 for 30 samples (0.6 s) while the phone turns
        lines[i] = lines[i].split("\t")[0] + "\t" + lines[rv[99]].split("\t", 1)[1]
    seq = xyz10.load(write_lines(tmp_path / "held.txt", lines), rate_hz=100.0)
    assert seq.attrs["q_device_held_rows"] == 30 and seq.attrs["q_device_longest_hold_s"] == pytest.approx(0.62, abs=0.002)
    t = seq.t_s - (T0_MS + 100) / 1000.0
    R_true = Rotation.from_euler("z", OMEGA_RAD_S * t[:, None]) * TILT
    R_imp = Rotation.from_quat(seq.q_device_wxyz[:, [1, 2, 3, 0]])
    assert np.max((R_true.inv() * R_imp).magnitude()) < 2e-5  # the turn through the hold, not a 17-degree pause


def test_bridge_spreads_the_mismatch_over_the_hold():
    from pdr_core.io.importers._sync import bridge_held_orientation, held_rows

    t = np.arange(11) * 0.1
    q = np.tile([1.0, 0.0, 0.0, 0.0], (11, 1))
    q[10] = Rotation.from_euler("z", 0.2).as_quat()[[3, 0, 1, 2]]  # fresh again at 1.0 s, 0.2 rad further
    held = held_rows(q)
    assert held.tolist() == [False] + [True] * 9 + [False]
    gyro = np.tile([0.0, 0.0, 0.1], (11, 1))  # the gyro says 0.1 rad over the hold; the phone says 0.2
    out, n, longest = bridge_held_orientation(t, q, held, gyro)
    assert n == 9 and longest == pytest.approx(1.0)
    yaw = Rotation.from_quat(out[:, [1, 2, 3, 0]]).as_euler("zyx")[:, 0]
    np.testing.assert_allclose(yaw, 0.1 * t + 0.1 * t, atol=1e-12)  # gyro 0.1 rad/s, the 0.1 rad left spread linearly
    # a hold at the end: the gyro alone
    out, n, longest = bridge_held_orientation(t, np.tile([1.0, 0.0, 0.0, 0.0], (11, 1)), np.array([False] + [True] * 10), gyro)
    np.testing.assert_allclose(Rotation.from_quat(out[:, [1, 2, 3, 0]]).as_euler("zyx")[:, 0], 0.1 * t, atol=1e-12)
    assert n == 10 and longest == pytest.approx(1.0)


def test_bridge_equals_the_step_by_step_rotation():
    """The vectorised bridge against the definition, row by row, on a gyro that does not commute."""
    from pdr_core.io.importers._sync import bridge_held_orientation

    rng = np.random.default_rng(0)
    n = 300
    t = np.cumsum(rng.uniform(0.018, 0.022, n))
    w = rng.normal(size=(n, 3))
    q = Rotation.random(n, random_state=1).as_quat()[:, [3, 0, 1, 2]]
    held = rng.random(n) < 0.6
    held[0] = False
    out, n_held, _ = bridge_held_orientation(t, q, held, w)
    assert n_held == held.sum()
    ref = q.copy()
    fresh = list(np.flatnonzero(~held)) + [None]
    for a, b in zip(fresh[:-1], fresh[1:]):
        R = [Rotation.from_quat(q[a, [1, 2, 3, 0]])]
        for k in range(a, n - 1 if b is None else b):
            R.append(R[-1] * Rotation.from_rotvec(0.5 * (w[k] + w[k + 1]) * (t[k + 1] - t[k])))
        phi = np.zeros(3) if b is None else (R[-1].inv() * Rotation.from_quat(q[b, [1, 2, 3, 0]])).as_rotvec()
        for j, k in enumerate(range(a + 1, n if b is None else b), 1):
            u = 0.0 if b is None else (t[k] - t[a]) / (t[b] - t[a])
            ref[k] = (R[j] * Rotation.from_rotvec(u * phi)).as_quat()[[3, 0, 1, 2]]
    err = (Rotation.from_quat(out[:, [1, 2, 3, 0]]).inv() * Rotation.from_quat(ref[:, [1, 2, 3, 0]])).magnitude()
    assert err.max() < 1e-12


def test_kaggle_indoor_counts_sites_and_phones(raw_data_dir):
    """kaggle-indoor (three more malls, three vivo phones; its README's table) is found and imported as xyz10 is, and
    ``pdr-import auto`` over the development data finds both folders' walks under distinct names."""
    from collections import Counter

    root = raw_data_dir / "kaggle-indoor"
    recs, notices = xyz10.find(root)
    assert len(recs) == 99 and not notices
    sites = Counter((h["SiteID"], h["Model"]) for h in map(xyz10.read_header, recs))
    assert sites == {("5cdbc652853bc856e89a8694", "vivo X20A"): 79, ("5cd969e439e2fc0b4afea869", "vivo X21A"): 12, ("5cd56c0ce2acfd2d33b6ab27", "vivo X20"): 8}
    seq = xyz10.load(recs[0])
    assert seq.attrs["heading_reference"] == "magnetic north" and seq.attrs["device"].startswith("vivo")
    assert seq.gt.kind == "waypoints" and seq.gt.valid.sum() >= 4
    plan, _ = plan_import("auto", raw_data_dir, raw_data_dir / "never-written")
    names = [n for f, _, n, _ in plan if f == "xyz10"]
    assert len(names) == 988 + 99 and len(set(names)) == len(names)
