"""The sparse (waypoint) reference of the sequence format: round trip, validation, and every command on it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli_helpers import assert_clean_error, run_cli

from pdr_core.errors import InputError
from pdr_core.io.importing import ImportSummary, reference_path_length_m, summarise
from pdr_core.pipeline.init import initial_state
from pdr_core.filter.lie import quat_to_rot
from pdr_core.evaluation.metrics import evaluate as eval_metrics
from pdr_core.evaluation.reference import gt_on_clock, velocity_w, waypoint_position_at
from pdr_core.io.sequence import Reference, Sequence, read_sequence, write_sequence

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "examples" / "inria_Thibaud_Nexus5_NoDist_FrontPocket.h5"


def waypoints_ref(t0: float = 10.0) -> Reference:
    t = t0 + np.array([0.5, 4.0, 9.0, 13.0])
    p = np.array([[0.0, 0.0, np.nan], [3.0, 4.0, np.nan], [3.0, 10.0, np.nan], [np.nan, np.nan, np.nan]])
    valid = np.array([True, True, True, False])
    return Reference(t, p, None, valid, kind="waypoints", floor=np.array([1.0, 1.0, np.nan, 2.0]))


def make_seq(gt: Reference | None = None, n: int = 3000, rate: float = 200.0) -> Sequence:
    rng = np.random.default_rng(3)
    t = 10.0 + np.arange(n) / rate
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Sequence(
        t_s=t,
        gyro_rad_s=0.1 * rng.normal(size=(n, 3)),
        acc_lin_m_s2=rng.normal(size=(n, 3)),
        acc_m_s2=rng.normal(size=(n, 3)) + [0, 0, 9.81],
        q_device_wxyz=q,
        gt=waypoints_ref() if gt is None else gt,
        # the importer's judgement of the phone's orientation (random here): no bad span, so the runs take it
        attrs={"rate_hz": rate, "source_format": "test", "acc_lin_source": "device", "q_device_bad_spans_s": []},
        name="wp",
    )


def test_waypoints_round_trip(tmp_path):
    s = make_seq()
    s.gt.accuracy_m = np.array([0.5, 0.5, 1.0, np.nan])
    r = read_sequence(write_sequence(s, tmp_path / "wp.h5"))
    g = r.gt
    assert g.kind == "waypoints" and not g.is_dense and g.q_wxyz is None
    np.testing.assert_array_equal(g.t_s, s.gt.t_s)
    np.testing.assert_array_equal(g.p_m, s.gt.p_m)  # NaN z and the invalid row kept as written
    np.testing.assert_array_equal(g.valid, s.gt.valid)
    np.testing.assert_array_equal(g.floor, [1.0, 1.0, np.nan, 2.0])
    np.testing.assert_array_equal(g.accuracy_m, [0.5, 0.5, 1.0, np.nan])
    assert r.attrs["gt_kind"] == "waypoints"
    with h5py.File(tmp_path / "wp.h5") as fh:
        assert "q" not in fh["gt"] and fh.attrs["gt_kind"] == "waypoints"
        assert sorted(fh["gt"]) == ["accuracy_m", "floor", "p", "t", "valid"]


def test_dense_files_carry_their_kind_and_old_files_read_as_dense(tmp_path):
    n = 40
    t = np.arange(n) / 50.0
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    s = make_seq(Reference(t + 10.0, np.zeros((n, 3)), q, np.ones(n, bool)))
    path = write_sequence(s, tmp_path / "d.h5")
    with h5py.File(path, "r+") as fh:
        assert fh.attrs["gt_kind"] == "dense" and "floor" not in fh["gt"]
        del fh.attrs["gt_kind"]  # a file written before the attribute existed
    r = read_sequence(path)
    assert r.gt.kind == "dense" and r.gt.is_dense and r.gt.q_wxyz.shape == (n, 4) and r.gt.floor is None
    # dropping the reference drops the attribute too
    r.gt = None
    with h5py.File(write_sequence(r, tmp_path / "none.h5")) as fh:
        assert "gt_kind" not in fh.attrs and "gt" not in fh


def _edit(tmp_path, change, name="bad.h5"):
    path = write_sequence(make_seq(), tmp_path / name)
    with h5py.File(path, "r+") as fh:
        change(fh)
    return path


def _replace(name, data):
    def f(fh):
        del fh[name]
        fh[name] = data

    return f


@pytest.mark.parametrize(
    "change, fragment",
    [
        (lambda fh: fh.attrs.__setitem__("gt_kind", "beacons"), "attribute 'gt_kind' must be one of dense, waypoints, gps, found 'beacons'"),
        (lambda fh: fh["gt"].create_dataset("q", data=np.tile([1.0, 0, 0, 0], (4, 1))), "/gt/q is present but the reference is of kind 'waypoints'"),
        (lambda fh: fh.attrs.__setitem__("gt_kind", "dense"), "missing dataset /gt/q"),
        (_replace("gt/valid", np.zeros(4, bool)), "the waypoints reference has no valid sample"),
        (lambda fh: fh["gt/p"].__setitem__((1, 1), np.nan), "/gt/p has a non-finite x or y where /gt/valid is true (first at row 1)"),
        (lambda fh: fh["gt/p"].__setitem__((0, 2), np.inf), "/gt/p has an infinite z (row 0)"),
        (_replace("gt/floor", np.zeros(3)), "/gt/floor has 3 rows, expected 4"),
        (lambda fh: fh["gt/floor"].__setitem__(2, np.inf), "/gt/floor holds an infinite value (row 2)"),
        (lambda fh: fh["gt"].create_dataset("accuracy_m", data=[1.0, 0.0, 1.0, 1.0]), "/gt/accuracy_m must be positive metres or NaN (unknown), found 0 at row 1"),
        (lambda fh: fh["gt/t"].__setitem__(2, 10.0), "/gt/t is not strictly increasing (at row 2)"),
        (lambda fh: [_replace(f"gt/{k}", np.zeros((0,) + fh[f"gt/{k}"].shape[1:], fh[f"gt/{k}"].dtype))(fh) for k in ("t", "p", "valid", "floor")], "/gt/t has 0 sample(s); a waypoints reference needs at least 1"),
    ],
)
def test_bad_sparse_references_are_one_line_errors(tmp_path, change, fragment):
    path = _edit(tmp_path, change)
    with pytest.raises(InputError) as ei:
        read_sequence(path)
    msg = str(ei.value)
    assert fragment in msg and msg.startswith(str(path)) and "\n" not in msg, msg


def test_a_single_waypoint_is_a_valid_reference(tmp_path):
    g = Reference(np.array([11.0]), np.array([[2.0, -1.0, np.nan]]), None, np.array([True]), kind="waypoints")
    r = read_sequence(write_sequence(make_seq(g), tmp_path / "one.h5"))
    assert len(r.gt.t_s) == 1
    np.testing.assert_array_equal(waypoint_position_at(r.gt, 10.0), [2.0, -1.0, 0.0])


def test_write_refuses_what_read_refuses(tmp_path):
    s = make_seq()
    s.gt.q_wxyz = np.tile([1.0, 0, 0, 0], (4, 1))
    with pytest.raises(InputError, match="/gt/q is present but the reference is of kind 'waypoints'"):
        write_sequence(s, tmp_path / "x.h5")
    assert not list(tmp_path.iterdir())


def test_initial_state_from_waypoints_and_the_phone():
    s = make_seq()  # the IMU starts at 10.0 s, the first waypoint at 10.5 s
    ini = initial_state(s, "auto")
    assert ini.method == "waypoints" and ini.index == 0
    np.testing.assert_array_equal(ini.p_w, [0.0, 0.0, 0.0])  # before the first waypoint: the first waypoint, z 0
    np.testing.assert_allclose(ini.R_wi, quat_to_rot(s.q_device_wxyz[0]), atol=1e-12)  # the phone's orientation
    np.testing.assert_array_equal(ini.v_w, 0.0)
    assert "first waypoint" in ini.note
    assert initial_state(s, "gt").method == "waypoints"
    dev = initial_state(s, "device")
    assert dev.method == "device" and np.all(dev.p_w == 0)
    # starting between two waypoints: interpolated (10.5 s -> (0, 0), 14.0 s -> (3, 4); the IMU from 12.25 s)
    late = replace(s, gt=replace(s.gt, t_s=s.gt.t_s - 2.25))
    ini = initial_state(late, "gt")
    np.testing.assert_allclose(ini.p_w, [1.5, 2.0, 0.0], atol=1e-12)
    assert "interpolated" in ini.note
    # a known height is interpolated too
    p = late.gt.p_m.copy()
    p[:3, 2] = [0.0, 4.0, 4.0]
    ini = initial_state(replace(late, gt=replace(late.gt, p_m=p)), "gt")
    np.testing.assert_allclose(ini.p_w, [1.5, 2.0, 2.0], atol=1e-12)


def test_dense_only_functions_refuse_and_metrics_are_nan():
    s = make_seq()
    for f in (lambda: gt_on_clock(s.gt, s.t_s), lambda: velocity_w(s.gt, s.t_s)):
        with pytest.raises(ValueError, match="needs a dense \\(motion-capture\\) reference; this one is of kind 'waypoints'"):
            f()
    m = eval_metrics(s.t_s, np.zeros((len(s), 3)), s.gt)
    assert set(m) >= {"ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err"}
    dense = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "valid_fraction")  # dist_ref_m: along the waypoints
    assert all(np.isnan(m[k]) for k in dense)
    assert m["duration_s"] == pytest.approx(s.duration_s)
    # the metrics at the waypoints instead (docs/metrics.md): standing at the origin, the first waypoint
    assert m["n_wp"] == 3 and m["dist_err"] == pytest.approx(-1.0)
    assert m["wp_rmse_abs"] == pytest.approx(np.sqrt((5.0**2 + (3.0**2 + 10.0**2)) / 2))  # |w_k - w_0|, k = 1, 2


def test_import_summary_of_a_waypoint_recording():
    s = make_seq()
    assert reference_path_length_m(s) == pytest.approx(5.0 + 6.0)  # along the valid waypoints: (0,0)-(3,4)-(3,10)
    row = summarise(s, None)
    assert row.gt_kind == "waypoints" and row.n_waypoints == 3
    table = ImportSummary([row]).table()
    assert "| wp | 15.0 | 200 | 3 waypoints | 11.0 |" in table


def test_training_refuses_a_waypoint_recording():
    from pdr_core.config import FilterConfig
    from pdr_learn.data import prepare

    with pytest.raises(InputError, match="has a waypoints reference: training needs a dense \\(motion-capture\\) one"):
        prepare(make_seq(), FilterConfig(), "raw")


@pytest.fixture(scope="module")
def demo_pair(tmp_path_factory):
    """The first 40 s of the demo walk twice: with its motion-capture reference, and with waypoints taken from it
    every 5 s instead (the same IMU)."""
    d = tmp_path_factory.mktemp("pair")
    s = read_sequence(DEMO)
    n = int(40 * s.rate_hz)
    s = Sequence(s.t_s[:n], s.gyro_rad_s[:n], s.acc_lin_m_s2[:n], s.acc_m_s2[:n], s.q_device_wxyz[:n], s.gt, dict(s.attrs), s.name)
    keep = s.gt.t_s <= s.t_s[-1]
    s.gt = Reference(s.gt.t_s[keep], s.gt.p_m[keep], s.gt.q_wxyz[keep], s.gt.valid[keep])
    write_sequence(s, d / "dense.h5")
    p, _, ok = gt_on_clock(s.gt, s.t_s[:: int(5 * s.rate_hz)], orientations=False)
    tw = s.t_s[:: int(5 * s.rate_hz)][ok]
    pw = p[ok].copy()
    pw[:, 2] = np.nan
    w = replace(s, gt=Reference(tw, pw, None, np.ones(len(tw), bool), kind="waypoints"), name="waypoints")
    write_sequence(w, d / "waypoints.h5")
    return d, pw


def test_pdr_run_on_a_waypoint_recording(demo_pair, tmp_path):
    d, pw = demo_pair
    res = run_cli("pdr-run", d / "waypoints.h5", "--out-dir", tmp_path, "--plot")
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("| waypoints |"))
    assert "| waypoints | n/a | n/a | n/a |" in line  # init from the waypoints; no dense metric
    assert (tmp_path / "waypoints.png").stat().st_size > 0
    with h5py.File(tmp_path / "waypoints.h5") as fh:
        p0 = fh["est/p_w"][0]
    np.testing.assert_allclose(p0[:2], pw[0, :2], atol=1e-9)  # the first waypoint is at the first sample
    res = run_cli("pdr-run", d / "waypoints.h5", "--out-dir", tmp_path / "nm", "--no-model")
    assert res.returncode == 0, res.stderr


def test_pdr_eval_on_a_folder_mixing_both_kinds(demo_pair, tmp_path):
    d, _ = demo_pair
    mixed = run_cli("pdr-eval", d, "--format", "csv")
    assert mixed.returncode == 0, mixed.stderr
    assert "Traceback" not in mixed.stderr
    alone = run_cli("pdr-eval", d / "dense.h5", "--format", "csv")
    assert alone.returncode == 0, alone.stderr
    rows = lambda out, name: [ln for ln in out.splitlines() if ln.startswith(name + ",")]  # noqa: E731
    dense_name = read_sequence(d / "dense.h5").name
    assert rows(mixed.stdout, dense_name) == rows(alone.stdout, dense_name) and len(rows(alone.stdout, dense_name)) == 5
    wp = rows(mixed.stdout, "waypoints")
    assert len(wp) == 5 and all(",ok" in r for r in wp)


def test_pdr_train_leaves_a_waypoint_recording_out(demo_pair, tmp_path):
    d, _ = demo_pair
    res = run_cli("pdr-train", "--mode", "paper", "--data", d / "waypoints.h5", "--out", tmp_path / "m.onnx", "--epochs", "1")
    assert_clean_error(res, "has a waypoints reference: training needs a dense (motion-capture) one")


def test_streamed_run_of_a_waypoint_recording_equals_the_batch_run(demo_pair, tmp_path):
    """``pdr-run`` streams recordings over 10 minutes: the waypoint initial state and the metrics there too."""
    from pdr_core.model.adapter import load_adapter
    from pdr_core.config import mode_defaults
    from pdr_core.pipeline.run import run_sequences
    from pdr_core.pipeline.stream import stream_run

    d, pw = demo_pair
    adapter = load_adapter(REPO / "models" / "velocity.onnx")
    cfg = mode_defaults("velocity")
    ref = run_sequences([read_sequence(d / "waypoints.h5")], adapter, cfg)[0]
    res = stream_run(d / "waypoints.h5", adapter, cfg, tmp_path / "out.h5", piece_s=7.3)
    assert ref.init.method == res.init.method == "waypoints" and ref.status == res.status == "ok"
    np.testing.assert_array_equal(res.init.p_w, ref.init.p_w)
    assert np.isnan(res.metrics["ate"]) and res.metrics["n_wp"] == ref.metrics["n_wp"] > 1
    assert res.metrics["wp_rmse_aligned"] == pytest.approx(ref.metrics["wp_rmse_aligned"], abs=1e-6)
    with h5py.File(tmp_path / "out.h5") as f:
        for k in ("p_w", "v_w", "q_wi"):  # the float32 network run in pieces: 1.4e-8 m on the dense recording too
            np.testing.assert_allclose(f[f"est/{k}"][()], ref.est[k], rtol=0, atol=1e-7, err_msg=k)
        assert json_init(f)["method"] == "waypoints"


def json_init(f) -> dict:
    import json

    return json.loads(f.attrs["init"])
