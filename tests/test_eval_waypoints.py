"""pdr-eval on recordings with a sparse reference: the metrics at the waypoints for the filter and the baselines,
the dataset means and percentiles, and the report of a folder mixing dense and waypoint recordings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli_helpers import run_cli
from pdr_core.config import FilterConfig
from pdr_core.evaluation.metrics import evaluate, waypoint_metrics
from pdr_core.io.sequence import Reference, write_sequence
from pdr_core.model.adapter import load_adapter
from pdr_core.pipeline.evaluate import averages, evaluate_sequences, format_report
from pdr_core.sim import SimConfig, simulate_walk


def waypoint_walk(seed: int = 3, every_s: float = 4.0):
    """A simulated texting walk whose dense reference is replaced by waypoints every ``every_s`` seconds."""
    seq, _ = simulate_walk(SimConfig(placement="texting", seed=seed, duration_s=60.0))
    dense = seq.gt
    k = np.arange(0, len(dense.t_s), int(every_s * seq.rate_hz))
    p = dense.p_m[k].copy()
    p[:, 2] = np.nan
    seq.gt = Reference(dense.t_s[k], p, None, np.ones(len(k), bool), kind="waypoints")
    seq.name = f"wp{seed}"
    seq.attrs["source_format"] = "simwp"
    return seq, dense


def test_sparse_evaluate_gives_the_waypoint_metrics():
    seq, dense = waypoint_walk()
    # the truth itself scores zero at the waypoints; a track 1.1x as long scores dist_err 0.1
    m = evaluate(dense.t_s, dense.p_m, seq.gt)
    assert np.isnan(m["ate"]) and m["n_wp"] == len(seq.gt.t_s)
    assert m["wp_rmse_aligned"] < 1e-9 and m["wp_rmse_abs"] < 1e-9 and abs(m["dist_err"]) < 1e-9
    p0 = dense.p_m[0]
    m2 = evaluate(dense.t_s, p0 + 1.1 * (dense.p_m - p0), seq.gt)
    assert m2["dist_err"] == pytest.approx(0.1, abs=1e-9)
    json.dumps(m2)  # JSON-ready (the result file stores it)


def test_gps_fixes_are_weighted_by_their_accuracy():
    seq, dense = waypoint_walk()
    g = seq.gt
    est = dense.p_m.copy()
    # one fix far off, with a huge accuracy figure: it must not move the aligned fit
    bad = len(g.t_s) // 2
    p = g.p_m.copy()
    p[bad, :2] += 30.0
    acc = np.full(len(g.t_s), 3.0)
    acc[bad] = 1e4
    gps = Reference(g.t_s, p, None, g.valid, kind="gps", accuracy_m=acc)
    m = evaluate(dense.t_s, est, gps)
    err = np.asarray(m["err_aligned_m"])
    assert abs(m["yaw_rad"]) < 1e-6 and np.sort(err)[-2] < 1e-6  # all fixes but the bad one fit exactly
    unweighted = waypoint_metrics(dense.t_s, est, g.t_s, p)
    assert m["wp_rmse_aligned"] < 0.01 * unweighted["wp_rmse_aligned"]


def test_evaluate_sequences_on_waypoint_recordings(tmp_path):
    seqs = [waypoint_walk(s)[0] for s in (3, 4)]
    rows = evaluate_sequences(seqs, load_adapter(None), FilterConfig(), pdr_step_length=0.5)
    by = {(r["recording"], r["method"]): r for r in rows}
    for s in seqs:
        still = by[(s.name, "still")]
        w = s.gt.p_m[:, :2]
        d = np.linalg.norm(w[1:] - w[0], axis=1)
        # standing at w_0: every waypoint error is its distance from w_0 (the fit cannot rotate a point)
        assert still["wp_rmse_abs"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-9)
        assert still["dist_err"] == pytest.approx(-1.0)
        for m in ("iekf", "pdr"):
            assert np.isfinite(by[(s.name, m)]["wp_rmse_aligned"]), m
        assert by[(s.name, "iekf")]["gt_kind"] == "waypoints" and np.isnan(by[(s.name, "iekf")]["ate"])
    avg = {a["method"]: a for a in averages(rows)}
    errs = np.concatenate([by[(s.name, "still")]["err_aligned_m"] for s in seqs])
    assert avg["still"]["wp_p75_aligned"] == pytest.approx(np.percentile(errs, 75))
    assert avg["still"]["dist_err"] == pytest.approx(1.0)  # the mean |dist err|
    md = format_report(rows)
    assert "### Per recording, at the waypoints" in md and "| 75th percentile at the waypoints, yaw fitted (m) |" in md
    assert "Inter the integral of its velocity" in md  # the table's words explained below it
    # the same rows as GPS fixes: the columns say so, not "waypoints"
    gps = format_report([{**r, "gt_kind": "gps"} for r in rows])
    assert "### Per recording, at the GPS fixes" in gps and "| RMSE at the GPS fixes, yaw fitted (m) |" in gps and "waypoint" not in gps
    # strict JSON for library callers too: no bare NaN (the dense figures of a sparse recording are missing)
    text = format_report(rows, "json")
    assert "NaN" not in text and json.loads(text)["recordings"][0]["ate"] is None
    header = format_report(rows, "csv").splitlines()[0].split(",")
    assert {"gt_kind", "wp_rmse_aligned", "seg_vel_rmse", "wp_p75_abs"} <= set(header)


def test_pdr_eval_on_a_folder_mixing_dense_and_waypoint_recordings(tmp_path):
    wp, _ = waypoint_walk(5)
    dense, _ = simulate_walk(SimConfig(placement="hand", seed=6, duration_s=60.0))
    dense.name = "dense6"
    write_sequence(wp, tmp_path / "in" / "wp5.h5")
    write_sequence(dense, tmp_path / "in" / "dense6.h5")
    res = run_cli("pdr-eval", tmp_path / "in", "--no-model", "--format", "json", "-q", "--pdr-step-length", "0.45")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    kinds = {r["recording"]: r["gt_kind"] for r in rep["recordings"]}
    assert kinds == {"wp5": "waypoints", "dense6": "dense"}
    dense_iekf = next(r for r in rep["recordings"] if r["recording"] == "dense6" and r["method"] == "iekf")
    assert np.isfinite(dense_iekf["ate"])
    bad = run_cli("pdr-eval", tmp_path / "in", "--no-model", "--pdr-step-length", "-1")
    assert bad.returncode == 2 and "--pdr-step-length must be a positive number" in bad.stderr


def test_eval_report_on_a_mixed_folder_shows_the_waypoint_figures(tmp_path):
    pytest.importorskip("plotly")
    wp, _ = waypoint_walk(5)
    dense, _ = simulate_walk(SimConfig(placement="hand", seed=6, duration_s=60.0))
    dense.name = "dense6"
    write_sequence(wp, tmp_path / "in" / "wp5.h5")
    write_sequence(dense, tmp_path / "in" / "dense6.h5")
    res = run_cli("pdr-eval", tmp_path / "in", "--no-model", "--format", "json", "-q", "--report", tmp_path / "rep")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    iekf = next(r for r in rep["recordings"] if r["recording"] == "wp5" and r["method"] == "iekf")
    index = (tmp_path / "rep" / "index.html").read_text()
    assert f'data-v="{iekf["wp_rmse_aligned"]!r}"' in index  # the index holds the waypoint figure, value for value
    assert (tmp_path / "rep" / "wp5.html").exists() and (tmp_path / "rep" / "dense6.html").exists()


def test_means_count_only_the_recordings_they_are_over():
    """A recording whose figures are all NaN (no reference inside its run) is left out of the mean and counted
    apart; the mean and its count are those of the others."""
    nan = float("nan")
    rows = [
        {"recording": "a", "dataset": "d", "placement": "", "method": "iekf", "gt_kind": "dense", "ate": 1.0, "vel_rmse": 0.2, "dist_err": -0.1},
        {"recording": "b", "dataset": "d", "placement": "", "method": "iekf", "gt_kind": "dense", "ate": 3.0, "vel_rmse": 0.4, "dist_err": 0.3},
        {"recording": "c", "dataset": "d", "placement": "", "method": "iekf", "gt_kind": "dense", "ate": nan, "vel_rmse": nan, "dist_err": nan},
    ]
    (avg,) = averages(rows)
    assert (avg["n"], avg["n_unscored"]) == (2, 1)
    assert avg["ate"] == pytest.approx(2.0) and avg["dist_err"] == pytest.approx(0.2)
    assert "d (2; 1 unscored)" in format_report(rows)
    assert "mean (2; 1 unscored)" in format_report(rows, "csv")
    (avg,) = averages(rows[:2])
    assert avg["n_unscored"] == 0 and "d (2)" in format_report(rows[:2])
