"""Published irregularities: each variant is made at test time, in tmp_path, from a development file by one
documented transform, and imported to the same numbers as the clean file (or to the documented fallback, within
a stated tolerance), with a one-line notice where something was repaired. Unrepairable input still gets one
error line and exit 2.

The transforms (``docs/format.md``, "Irregular input"):

- ``rename``: an Inria recording folder spelt in another capitalisation (``Thibaud_Nexus5_nodist_Backpocket``;
  the upstream repository has ``..._NoDist_Backpocket``), its ``.mat`` left as it was; and a folder name that
  does not parse at all (``walk_in_the_lab``);
- ``rounded``: the OxIOD time and header columns of both files rounded to three significant digits
  (``1.50E+11,5.53E+04,...``, as in the published OxIOD CSVs); ``constant header``: the header column 0;
- ``drift``: the phone's orientation (``attitude.txt`` of an iPhone) replaced by one whose world frame turns
  away from the gyro at 5 deg/s about the north axis (``q' = exp(5 deg/s t e_north) q``: its tilt runs away);
- ``crlf``: every text file with CRLF line ends; ``trailing``: two empty lines appended; ``bom``: a UTF-8
  byte-order mark before the first line;
- ``nan span``: 0.3 s of one reference column NaN (OxIOD ``vi.csv``: written ``NaN``, and as empty cells; Inria:
  the mocap x position in the ``.mat``).
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from cli_helpers import assert_clean_error, run_cli

from pdr_core.errors import InputError
from pdr_core.io import attitude
from pdr_core.io.importers import inria, oxiod
from pdr_core.io.importers._sync import clipped_samples, derive_acc_lin, mask_on_clock
from pdr_core.io.sequence import read_sequence, write_sequence

IOS = "Thibaud_iPhone4S_NoDist_Texting"  # its phone orientation is good but for the first 1.4 s
ANDROID = "Thibaud_Nexus5_NoDist_BackPocket"
OX = ("handheld", "data1", "3")  # the shortest OxIOD recording (188 s)

BOM = b"\xef\xbb\xbf"
TEXT_TRANSFORMS = {
    "crlf": lambda b: b.replace(b"\n", b"\r\n"),
    "trailing": lambda b: b + b"\n\n",
    "bom": lambda b: BOM + b,
}


# --- making the variants ----------------------------------------------------------------------------------


def inria_copy(raw: Path, dest: Path, name: str, *, folder: str | None = None, text=None) -> Path:
    """``dest/{android,ios}/<folder>/`` and ``dest/qualisys/<name>.mat`` from the raw recording ``name``;
    ``text`` (bytes -> bytes) applied to every text file. Returns the recording folder."""
    src_root = raw / "inria-attitude"
    platform = "ios" if "iPhone" in name else "android"
    rec = dest / platform / (folder or name)
    rec.mkdir(parents=True)
    for f in sorted((src_root / platform / name).iterdir()):
        b = f.read_bytes()
        (rec / f.name).write_bytes(text(b) if text else b)
    (dest / "qualisys").mkdir(exist_ok=True)
    shutil.copyfile(src_root / "qualisys" / f"{name}.mat", dest / "qualisys" / f"{name}.mat")
    return rec


def oxiod_copy(raw: Path, dest: Path, *, text=None, cells=None) -> Path:
    """``dest/handheld/data1/syn/{imu,vi}3.csv``; ``cells(filename, row_cells) -> row_cells`` rewrites every row
    and ``text`` (bytes -> bytes) the whole file. Returns the imu file."""
    place, folder, num = OX
    src = raw / "oxiod" / place / folder / "syn"
    syn = dest / place / folder / "syn"
    syn.mkdir(parents=True)
    for stem in ("imu", "vi"):
        name = f"{stem}{num}.csv"
        data = (src / name).read_bytes()
        if cells is not None:
            rows = data.decode().splitlines()
            data = ("\n".join(",".join(cells(name, k, r.split(","))) for k, r in enumerate(rows)) + "\n").encode()
        (syn / name).write_bytes(text(data) if text else data)
    return syn / f"imu{num}.csv"


def three_digits(name: str, k: int, c: list[str]) -> list[str]:
    c[0] = f"{float(c[0]):.2E}"
    if name.startswith("vi"):
        c[1] = f"{float(c[1]):.2E}"
    return c


def drift_attitude(rec: Path, rate_deg_s: float = 5.0) -> None:
    """Rewrite ``attitude.txt`` (``t qw qx qy qz``, x north z up) with ``q' = exp(rate t e_x) q``."""
    a = np.loadtxt(rec / "attitude.txt")
    t = a[:, 0] - a[0, 0]
    R = Rotation.from_rotvec(np.radians(rate_deg_s) * t[:, None] * np.array([1.0, 0.0, 0.0])) * Rotation.from_quat(a[:, [2, 3, 4, 1]])
    q = R.as_quat()[:, [3, 0, 1, 2]]
    np.savetxt(rec / "attitude.txt", np.c_[a[:, 0], q], fmt=["%.4f"] + ["%.8f"] * 4)


def assert_same_import(a, b, *, acc_lin: bool = True) -> None:
    """Two imports hold the same numbers (bit for bit)."""
    assert np.array_equal(a.t_s, b.t_s)
    for k in ("gyro_rad_s", "acc_m_s2", "q_device_wxyz", "acc_clipped") + (("acc_lin_m_s2",) if acc_lin else ()):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert np.array_equal(a.gt.t_s, b.gt.t_s) and np.array_equal(a.gt.valid, b.gt.valid)
    assert np.array_equal(a.gt.p_m, b.gt.p_m, equal_nan=True) and np.array_equal(a.gt.q_wxyz, b.gt.q_wxyz, equal_nan=True)


@pytest.fixture(scope="module")
def raw(raw_data_dir) -> Path:
    return raw_data_dir


@pytest.fixture(scope="module")
def clean_ios(raw):
    return inria.load(raw / "inria-attitude" / "ios" / IOS)


@pytest.fixture(scope="module")
def clean_android(raw):
    return inria.load(raw / "inria-attitude" / "android" / ANDROID)


@pytest.fixture(scope="module")
def clean_ox(raw):
    place, folder, num = OX
    return oxiod.load(raw / "oxiod" / place / folder / "syn" / f"imu{num}.csv")


# --- names -----------------------------------------------------------------------------------------------


def test_folder_in_another_capitalisation(raw, tmp_path, clean_android):
    rec = inria_copy(raw, tmp_path, ANDROID, folder="Thibaud_Nexus5_nodist_Backpocket")
    s = inria.load(rec)
    assert s.name == "Thibaud_Nexus5_nodist_Backpocket"  # the folder's own spelling
    assert (s.attrs["placement"], s.attrs["magnetic_disturbance"], s.attrs["motion"]) == ("BackPocket", False, "walking")
    assert s.attrs["original_files"][-1] == f"qualisys/{ANDROID}.mat"  # found in its canonical spelling
    assert s.attrs["import_notices"] == ["Thibaud_Nexus5_nodist_Backpocket: folder name read case-insensitively (NoDist, BackPocket)"]
    assert_same_import(s, clean_android)
    assert clean_android.attrs["import_notices"] == []


def test_folder_name_that_does_not_parse(raw, tmp_path, clean_android):
    rec = inria_copy(raw, tmp_path, ANDROID, folder="walk_in_the_lab")
    (tmp_path / "qualisys" / f"{ANDROID}.mat").rename(tmp_path / "qualisys" / "walk_in_the_lab.mat")
    s = inria.load(rec)
    assert s.name == "walk_in_the_lab" and s.attrs["placement"] == "unknown" and s.attrs["device"] == "Nexus 5"
    assert "magnetic_disturbance" not in s.attrs
    (notice,) = s.attrs["import_notices"]
    assert notice.startswith("walk_in_the_lab: folder name not understood") and notice.endswith("placement 'unknown'")
    assert_same_import(s, clean_android)


# --- OxIOD bookkeeping columns ---------------------------------------------------------------------------


def test_oxiod_time_and_header_rounded_to_three_digits(raw, tmp_path, clean_ox):
    s = oxiod.load(oxiod_copy(raw, tmp_path, cells=three_digits))
    assert_same_import(s, clean_ox)
    for k in ("gt_lag_estimate_s", "gt_R_body_phone_q_wxyz", "gt_glitches", "acc_lin_source", "q_device_tilt_vs_own_deg"):
        assert s.attrs[k] == clean_ox.attrs[k], k
    assert "vi3.csv header column rounded (189 distinct values in 18850 rows): row order used (100 Hz)" in s.attrs["sync_report"]
    assert s.attrs["import_notices"] == [
        "oxiod_handheld_data1_3: vi3.csv header column rounded (189 distinct values in 18850 rows): row order used (100 Hz); stale frames found from the values"
    ]
    # the published time column is constant already: said in the clean file's report, no notice
    assert clean_ox.attrs["sync_report"] == "imu3.csv time column constant: row order used (100 Hz); vi3.csv time column constant: row order used (100 Hz)"
    assert clean_ox.attrs["import_notices"] == []


def test_oxiod_constant_header(raw, tmp_path, clean_ox):
    def zero_header(name, k, c):
        if name.startswith("vi"):
            c[1] = "0"
        return c

    s = oxiod.load(oxiod_copy(raw, tmp_path, cells=zero_header))
    assert_same_import(s, clean_ox)
    assert s.attrs["gt_glitches"] == clean_ox.attrs["gt_glitches"] and s.attrs["gt_glitches"]["stale"] == 15
    assert "vi3.csv header column constant: row order used (100 Hz)" in s.attrs["sync_report"]
    assert len(s.attrs["import_notices"]) == 1


# --- line ends, empty lines, byte-order marks ------------------------------------------------------------


@pytest.mark.parametrize("how", sorted(TEXT_TRANSFORMS))
def test_text_variants_import_to_the_same_numbers(raw, tmp_path, how, clean_ios, clean_ox):
    s = inria.load(inria_copy(raw, tmp_path / "inria", IOS, text=TEXT_TRANSFORMS[how]))
    assert_same_import(s, clean_ios)
    assert s.attrs["gt_time_offset_s"] == clean_ios.attrs["gt_time_offset_s"]  # BootTime and timeDiff read through the change
    o = oxiod.load(oxiod_copy(raw, tmp_path / "ox", text=TEXT_TRANSFORMS[how]))
    assert_same_import(o, clean_ox)


# --- the reference with a short NaN span -----------------------------------------------------------------


@pytest.mark.parametrize("written", ["NaN", ""])
def test_oxiod_reference_with_a_nan_span(raw, tmp_path, clean_ox, written):
    rows = range(5000, 5030)  # 0.3 s of the Vicon x translation

    def nan_x(name, k, c):
        if name.startswith("vi") and k in rows:
            c[2] = written
        return c

    s = oxiod.load(oxiod_copy(raw, tmp_path, cells=nan_x))
    g, c = s.gt, clean_ox.gt
    assert np.array_equal(g.t_s, c.t_s)
    assert not np.any(g.valid[list(rows)]) and np.all(np.isnan(g.p_m[list(rows)]))
    # elsewhere the same frames are valid, but for the few the glitch gate re-acquires after the hole
    diff = np.flatnonzero(g.valid != c.valid)
    assert set(diff) - set(rows) <= set(range(5030, 5040)), diff
    ok = g.valid & c.valid
    assert np.array_equal(g.p_m[ok], c.p_m[ok])
    ang = np.degrees(np.linalg.norm((Rotation.from_quat(g.q_wxyz[ok][:, [1, 2, 3, 0]]).inv() * Rotation.from_quat(c.q_wxyz[ok][:, [1, 2, 3, 0]])).as_rotvec(), axis=1))
    assert ang.max() < 0.05  # the body-to-phone rotation re-estimated without those 30 rows (0.011 deg)
    assert abs(s.attrs["gt_lag_estimate_s"] - clean_ox.attrs["gt_lag_estimate_s"]) <= 0.0005
    for k in ("gyro_rad_s", "acc_m_s2", "acc_lin_m_s2", "q_device_wxyz"):
        assert np.array_equal(getattr(s, k), getattr(clean_ox, k)), k


def test_inria_reference_with_a_nan_span(raw, tmp_path, clean_ios):
    rec = inria_copy(raw, tmp_path, IOS)
    mat = tmp_path / "qualisys" / f"{IOS}.mat"
    m = scipy.io.loadmat(mat)
    (var,) = [k for k in m if not k.startswith("__")]
    m[var]["RigidBodies"][0, 0]["Positions"][0, 0][0, 0, 3000:3018] = np.nan  # 0.3 s of mocap x
    scipy.io.savemat(mat, {var: m[var]})
    s = inria.load(rec)
    frames = (np.arange(len(s.gt.t_s)) + np.rint((s.gt.t_s[0] - s.attrs["gt_time_offset_s"]) * 60)).astype(int)
    hole = (frames >= 3000) & (frames < 3018)
    assert hole.sum() == 18 and not np.any(s.gt.valid[hole])
    assert np.array_equal(s.gt.valid[~hole], clean_ios.gt.valid[~hole])
    assert np.array_equal(s.gt.p_m[~hole], clean_ios.gt.p_m[~hole], equal_nan=True)
    for k in ("gyro_rad_s", "acc_m_s2", "acc_lin_m_s2", "q_device_wxyz"):
        assert np.array_equal(getattr(s, k), getattr(clean_ios, k)), k


# --- a phone orientation that drifts away from its gyro --------------------------------------------------


@pytest.fixture(scope="module")
def drifted(raw, tmp_path_factory):
    rec = inria_copy(raw, tmp_path_factory.mktemp("drift"), IOS)
    drift_attitude(rec)
    return inria.load(rec)


def test_drifting_orientation_is_judged_and_replaced(drifted, clean_ios):
    s, c = drifted, clean_ios
    a = s.attrs
    # bad but where the drift has turned the phone's world a whole turn (t = 72 s) and at the very start
    assert a["acc_lin_source"] == "derived: acc - R_own^T g" and a["acc_lin_phone_source"] == "derived: acc - R_device^T g"
    assert a["q_device_good"] is False and a["q_device_bad_fraction"] > 0.95
    assert a["q_device_tilt_drift_deg_s"] == pytest.approx(5.0, abs=0.3)  # the rate it was given
    assert c.attrs["q_device_tilt_drift_deg_s"] < 0.1 and c.attrs["q_device_tilt_vs_own_deg"] < 2.0
    # the drift does not leak into the bias (the bias the clean phone orientation implies, within 1 deg/s; the
    # bias of pdr_core.pipeline.init.device_gyro_bias, which has no drift term, is 0.7 deg/s off on this one)
    assert np.allclose(a["own_gyro_bias_rad_s"], c.attrs["own_gyro_bias_rad_s"], atol=np.radians(1.0))
    (notice,) = a["import_notices"]
    assert notice.startswith(f"{IOS}: the phone's orientation is off in tilt") and notice.endswith("in 3 span(s), 124.8 s): judged bad there")
    # the fallback acc_lin agrees with the clean import's, where the clean phone orientation is good
    good = ~_bad_rows(c)
    rms = np.sqrt(np.mean(np.sum((s.acc_lin_m_s2 - c.acc_lin_m_s2)[good] ** 2, axis=1)))
    assert rms < 0.35, rms  # measured 0.28 m/s^2
    # and with what the phone's drifting orientation gives, it does not at all
    bogus = derive_acc_lin(s.acc_m_s2, s.q_device_wxyz)
    assert np.sqrt(np.mean(np.sum((bogus - c.acc_lin_m_s2)[good] ** 2, axis=1))) > 8.0


def _bad_rows(seq) -> np.ndarray:
    bad = np.zeros(len(seq), dtype=bool)
    for a, b in seq.attrs["q_device_bad_spans_s"]:
        bad |= (seq.t_s >= a) & (seq.t_s <= b)
    return bad


def test_linear_paper_filter_does_not_diverge_on_the_drifted_recording(drifted, clean_ios):
    """The paper filter in linear acceleration (--no-model): with the acc_lin the importer used to derive from a
    drifting phone orientation it ends tens of metres off; with the importer's own orientation it tracks as on
    the clean recording (ATE, m: clean 4.2, drifted with the fallback 2.8, drifted the old way 90)."""
    from pdr_core.model.adapter import ConstantAdapter
    from pdr_core.config import FilterConfig
    from pdr_core.pipeline.run import run_sequences

    old_way = copy.deepcopy(drifted)
    old_way.acc_lin_m_s2 = derive_acc_lin(drifted.acc_m_s2, drifted.q_device_wxyz)
    fixed, broken = run_sequences([drifted, old_way], ConstantAdapter(), FilterConfig(), init_mode="gt")
    assert fixed.status == broken.status == "ok"
    assert fixed.metrics["ate"] < 4.0, fixed.metrics["ate"]
    assert broken.metrics["ate"] > 30.0, broken.metrics["ate"]


def test_init_device_uses_the_same_judgement(drifted, clean_ios, tmp_path):
    from pdr_core.pipeline.init import initial_state

    from pdr_core.pipeline.init import own_orientation_series
    from pdr_core.filter.lie import quat_slerp, quat_to_rot

    ini = initial_state(drifted, "device")
    assert ini.note.startswith("orientation from the importer's gyro + accelerometer orientation")
    R_own = own_orientation_series(drifted, 2000)  # the first 10 s
    assert np.allclose(ini.R_wi, R_own[0], atol=0.01)  # computed over its own span
    # its tilt agrees with the reference's where that is valid (from 2.4 s on)
    g = clean_ios.gt
    k = np.flatnonzero(drifted.t_s[:2000] >= g.t_s[g.valid][0])
    R_ref = quat_to_rot(quat_slerp(drifted.t_s[k], g.t_s[g.valid], g.q_wxyz[g.valid]))
    tilt = np.degrees(np.arccos(np.clip(np.sum(R_own[k, 2] * R_ref[:, 2], axis=1), -1, 1)))
    assert np.median(tilt) < 2.0 and tilt.max() < 5.0, (np.median(tilt), tilt.max())
    # the clean file's phone orientation is judged bad over its first 1.4 s, inside the samples --init device uses
    assert clean_ios.attrs["q_device_bad_spans_s"][0][0] == pytest.approx(clean_ios.t_s[0], abs=0.01)
    assert initial_state(clean_ios, "device").note.startswith("orientation from the importer's")
    # a file without the attributes (another importer, an older file) is judged on the spot, the same way
    bare = copy.deepcopy(drifted)
    bare.attrs = {k: v for k, v in drifted.attrs.items() if not k.startswith("q_device_")}
    assert initial_state(bare, "device").note.startswith("orientation from the importer's")
    good = copy.deepcopy(clean_ios)
    good.attrs = {k: v for k, v in good.attrs.items() if not k.startswith("q_device_")}
    k = int(np.searchsorted(good.t_s, good.attrs["imu_span_s"][0] + 2.0))
    for attr in ("t_s", "gyro_rad_s", "acc_lin_m_s2", "acc_m_s2", "q_device_wxyz"):
        setattr(good, attr, getattr(good, attr)[k:])
    assert initial_state(good, "device").note.startswith("orientation from phone orientation")


# --- clipping ---------------------------------------------------------------------------------------------


def test_clipping_found_from_the_data():
    """A signal cut at a rail (19.5 m/s^2 on one axis, as the Nexus 5's 2 g) is found exactly; the same signal
    uncut, and one that only comes near 2 g, are not."""
    rng = np.random.default_rng(1)
    t = np.arange(20000) / 200.0
    a = np.stack([3.0 * np.sin(2 * np.pi * 1.7 * t), 9.81 + 11.0 * np.sin(2 * np.pi * 2.9 * t) + rng.normal(0, 0.3, len(t)), rng.normal(0, 1, len(t))], axis=1)
    cut = a.copy()
    cut[:, 1] = np.minimum(cut[:, 1], 19.5)
    mask, rails = clipped_samples(cut)
    # from the bottom of the 0.2 m/s^2 bin that piles up: the rail and the few samples just below it
    assert np.array_equal(mask, cut[:, 1] >= 19.3)
    assert np.sum(cut[:, 1] >= 19.5) / np.sum(mask) > 0.9
    assert rails == [{"axis": 1, "sign": 1, "from_m_s2": 19.3, "extreme_m_s2": 19.5, "samples": int(np.sum(mask))}]
    assert not clipped_samples(a)[0].any()
    assert not clipped_samples(0.8 * a)[0].any()
    # onto another clock: a sample interpolated from a clipped one is clipped
    tq = np.array([0.0, 0.0025, 0.005, 0.0075])
    assert mask_on_clock(tq, np.array([0.0, 0.005, 0.01]), np.array([False, True, False])).tolist() == [False, True, True, True]


def test_clipped_running_recording_and_the_dataset(raw, tmp_path, clean_android):
    s = inria.load(raw / "inria-attitude" / "android" / "Guillaume_Nexus5_NoDist_RunningPocket")
    assert s.acc_clipped is not None and s.acc_clipped.dtype == bool
    assert 0.12 < s.attrs["acc_clipped_fraction"] < 0.2  # raw: 3396 samples of 24865 at +19.553 on y alone
    assert s.attrs["acc_clipped_fraction"] == pytest.approx(float(np.mean(s.acc_clipped)), abs=1e-6)
    assert {(r["axis"], r["sign"]) for r in s.attrs["acc_clip_rails"]} >= {(1, 1)}
    # the raw samples at the rails (19.45-19.55 m/s^2 on this phone) and every 200-Hz sample interpolated from one
    peak = np.abs(s.acc_m_s2).max(axis=1)
    assert np.median(peak[s.acc_clipped]) > 19.4
    # a rail touched a few times only is no pile-up: 2 samples at -19.54 on x stay unflagged here
    assert np.sum(peak[~s.acc_clipped] > 19.4) <= 2
    write_sequence(s, tmp_path / "run.h5")
    back = read_sequence(tmp_path / "run.h5")
    assert np.array_equal(back.acc_clipped, s.acc_clipped)
    assert clean_android.attrs["acc_clipped_fraction"] < 0.01  # a walk: a few heel strikes at the rail


# --- through the command line: every variant, and what cannot be repaired --------------------------------


def test_pdr_import_auto_reads_every_variant(raw, tmp_path):
    ds = tmp_path / "raw"
    inria_copy(raw, ds / "inria", ANDROID, folder="Thibaud_Nexus5_NoDist_Backpocket", text=TEXT_TRANSFORMS["crlf"])
    rec = inria_copy(raw, ds / "inria", IOS)
    drift_attitude(rec)
    for f in rec.iterdir():
        f.write_bytes(BOM + f.read_bytes())
    oxiod_copy(raw, ds / "oxiod", cells=three_digits, text=lambda b: BOM + b.replace(b"\n", b"\r\n") + b"\r\n")
    res = run_cli("pdr-import", "auto", ds, tmp_path / "out")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "Thibaud_Nexus5_NoDist_Backpocket.h5", f"{IOS}.h5", "oxiod_handheld_data1_3.h5"
    ]
    notices = [ln.removeprefix("pdr-import: ") for ln in res.stderr.splitlines() if ln.startswith("pdr-import: notice: ")]
    assert "notice: Thibaud_Nexus5_NoDist_Backpocket: folder name read case-insensitively (NoDist, BackPocket)" in notices
    assert any(ln.startswith(f"notice: {IOS}: the phone's orientation is off in tilt") for ln in notices)
    assert any(ln.startswith("notice: oxiod_handheld_data1_3: vi3.csv header column rounded") for ln in notices)
    assert "3 of 3 recording(s) imported" in res.stderr
    assert read_sequence(tmp_path / "out" / "Thibaud_Nexus5_NoDist_Backpocket.h5").attrs["placement"] == "BackPocket"


def test_unrepairable_input_is_one_line_and_exit_2(raw, tmp_path):
    rec = inria_copy(raw, tmp_path / "a", IOS)
    (rec / "gyroscope.txt").unlink()
    line = assert_clean_error(run_cli("pdr-import", "inria", rec, tmp_path / "o1"), "gyroscope.txt: no such file")
    assert len(line) < 300
    # an OxIOD reference with no finite row
    imu = oxiod_copy(raw, tmp_path / "b", cells=lambda name, k, c: c[:2] + ["NaN"] * 7 if name.startswith("vi") else c)
    assert_clean_error(run_cli("pdr-import", "oxiod", imu, tmp_path / "o2"), "vi3.csv: reference has no finite row")
    # an Inria reference with no finite frame
    rec = inria_copy(raw, tmp_path / "c", IOS)
    mat = tmp_path / "c" / "qualisys" / f"{IOS}.mat"
    m = scipy.io.loadmat(mat)
    (var,) = [k for k in m if not k.startswith("__")]
    m[var]["RigidBodies"][0, 0]["Positions"][0, 0][:] = np.nan
    scipy.io.savemat(mat, {var: m[var]})
    assert_clean_error(run_cli("pdr-import", "inria", rec, tmp_path / "o3"), f"{IOS}.mat: reference has no finite frame over the recording")
    with pytest.raises(InputError, match="reference has no finite frame"):
        inria.load(rec)
    for out in ("o1", "o2", "o3"):
        assert not (tmp_path / out).exists() or not any((tmp_path / out).iterdir())


# --- the importer's own orientation on known motion --------------------------------------------------------


def test_own_tilt_on_a_simulated_phone():
    """A phone turning at known rates with a gyro bias, at rest in position: the gyro attitude equals the
    sequential product, the own up direction is exact to 1e-3 deg, and the bias fit recovers the bias."""
    from pdr_core.filter.lie import quat_mul, rotvec_to_quat

    rate = 200.0
    t = np.arange(12000) / rate
    w = np.stack([0.6 * np.sin(0.9 * t), 0.5 * np.cos(0.7 * t + 1.0), 0.3 + 0.2 * np.sin(0.4 * t)], axis=1)
    G = attitude.gyro_attitude(t, w)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    inc = rotvec_to_quat(0.5 * (w[1:] + w[:-1]) / rate)
    seq_q = [q]
    for d in inc:
        q = quat_mul(q, d)
        seq_q.append(q)
    seq_q = np.array(seq_q)
    assert np.allclose(np.abs(np.sum(G.as_quat()[:, [3, 0, 1, 2]] * seq_q, axis=1)), 1.0, atol=1e-12)
    # the true orientation: R0 then the gyro; the accelerometer reads gravity only
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]) * G
    acc = R.inv().apply([0.0, 0.0, 9.81])
    up = attitude.gravity_up(t, w, acc, np.zeros(3))
    assert np.degrees(np.arccos(np.clip(np.sum(up * R.inv().apply([0, 0, 1.0]), axis=1), -1, 1))).max() < 1e-3
    b = np.radians([2.0, -1.0, 0.5])
    fit = attitude.gyro_agreement(t, w + b, R.as_quat()[:, [3, 0, 1, 2]])
    assert np.allclose(fit.bias_rad_s, b, atol=np.radians(0.05)) and np.degrees(np.abs(fit.drift_rad_s)).max() < 0.05
    j = attitude.judge_device(t, w + b, acc, R.as_quat()[:, [3, 0, 1, 2]])
    assert not j.spans and j.tilt_median_deg < 0.05
