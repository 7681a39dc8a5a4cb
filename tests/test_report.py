"""The HTML report and what it shares with the PNG (docs/outputs.md, "The HTML report"): the speed smoother, the
display decimation, the page's contents, its size on a 24-hour recording, and pdr-run / pdr-eval --report. No
browser here (tests/test_report_browser.py opens the pages in Chromium)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from cli_helpers import REPO, assert_clean_error, run_cli
from report_helpers import feed_estimates as _feed, feed_pieces, run_header, turned_reference as _turned_reference, walk_piece

from pdr_core.config import ErrorState as E
from pdr_core.io.display import SPEED_WINDOW_S, CentredMean, Decimator, centred_mean, speed_h, window_samples
from pdr_core.io.sequence import Reference, write_sequence
from pdr_core.sim import SimConfig, simulate_walk

plotly = pytest.importorskip("plotly", reason="plotly not installed (pip install 'pdr-iekf[report]')")

from pdr_core.io import report as rp  # noqa: E402
from pdr_core.io.report import PAGE_DATA_MAX_BYTES, MAX_POINTS, ReportSink  # noqa: E402


# --- the smoother and the decimation (pdr_core.io.display) ----------------------------------------------------


def _direct_mean(x, n_window):
    h = (n_window - 1) // 2
    out = np.full(x.shape, np.nan)
    for i in range(len(x)):
        w = x[max(0, i - h) : i + h + 1]
        ok = np.isfinite(w)
        if np.any(ok, axis=0).all() if w.ndim > 1 else ok.any():
            out[i] = np.nanmean(w, axis=0)
    return out


def test_centred_mean_is_the_mean_of_the_finite_samples_in_the_clipped_window():
    rng = np.random.default_rng(0)
    x = rng.normal(size=200)
    x[[0, 50, 51, 52, 120]] = np.nan
    x[60:75] = np.nan  # a hole longer than the window: NaN in its middle
    for n in (1, 3, 7, 31):
        np.testing.assert_allclose(centred_mean(x, n), _direct_mean(x, n), rtol=0, atol=1e-12, equal_nan=True)
    assert np.isnan(centred_mean(x, 7)[67]) and np.isfinite(centred_mean(x, 7)[62])
    assert window_samples(200.0) == 241 and window_samples(100.0, 1.2) in (119, 121) and window_samples(1.0, 0.1) == 1


def test_the_streamed_smoother_gives_the_whole_array_numbers_for_any_pieces():
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.normal(size=1000), rng.normal(size=1000)])
    x[300:305, 0] = np.nan
    whole = centred_mean(x, 41)
    for sizes in ([1000], [1] * 50 + [950], [7, 13, 19, 500, 461], list(rng.integers(1, 60, size=80))):
        sm, got, pos = CentredMean(41), [], 0
        for L in sizes:
            if pos >= len(x):
                break
            i0, s = sm.push(x[pos : pos + L])
            assert i0 == sum(len(g) for g in got)
            got.append(s)
            pos += L
        if pos < len(x):
            got.append(sm.push(x[pos:])[1])
        got.append(sm.finish()[1])
        np.testing.assert_allclose(np.concatenate(got), whole, rtol=0, atol=1e-12, equal_nan=True)


def test_the_smoother_removes_a_swing_once_per_stride():
    rate = 200.0
    t = np.arange(0, 60, 1 / rate)
    speed = 1.3 + 0.4 * np.sin(2 * np.pi * t / SPEED_WINDOW_S) + 0.2 * np.sin(2 * np.pi * t * 2 / SPEED_WINDOW_S)
    sm = centred_mean(speed, window_samples(rate))
    inner = slice(int(rate), -int(rate))
    # a boxcar of 241 samples (1.205 s) passes sin(pi f L) / (pi f L) of a swing at f: 0.4 % at the stride
    assert np.max(np.abs(sm[inner] - 1.3)) < 0.004
    assert np.ptp(speed) > 1.0


def test_decimator_keeps_every_stride_th_sample_in_bounded_memory():
    rng = np.random.default_rng(2)
    n, m = 100_003, 1000
    x = np.arange(n, dtype=float)
    d, pos = Decimator(m), 0
    while pos < n:
        L = int(rng.integers(1, 3000))
        d.add(pos, {"x": x[pos : pos + L], "y": np.column_stack([x[pos : pos + L], -x[pos : pos + L]])})
        pos += L
        assert d._n_kept <= 2 * m  # the memory bound while it runs
    idx, f = d.result()
    assert len(idx) <= m and len(idx) > m // 2
    np.testing.assert_array_equal(f["x"], x[idx])
    np.testing.assert_array_equal(f["y"][:, 1], -x[idx])
    assert idx[0] == 0 and np.all(np.diff(idx) == idx[1] - idx[0])
    with pytest.raises(ValueError, match="expected"):
        d.add(5, {"x": x[:3], "y": np.zeros((3, 2))})


# --- the sink -----------------------------------------------------------------------------------------------


def _sink(tmp_path, name="walk.html", **kw):
    kw.setdefault("plotlyjs", "directory")
    return ReportSink(tmp_path / name, **kw)


def _figure_json(page: str, div_id: str) -> tuple[list, dict]:
    """The traces and layout that a page hands to Plotly.newPlot for the graph ``div_id``."""
    m = re.search(r'Plotly\.newPlot\(\s*"' + div_id + r'",\s*(\[.*?\]),\s*(\{.*?\}),\s*\{"displaylogo"', page, re.S)
    assert m, f"no Plotly graph {div_id}"
    return json.loads(m.group(1)), json.loads(m.group(2))


def _arr(v) -> np.ndarray:
    """A Plotly array as written in a page: a list or a typed array ({dtype, bdata} base64)."""
    if isinstance(v, dict):
        import base64

        return np.frombuffer(base64.b64decode(v["bdata"]), dtype=np.dtype(v["dtype"])).astype(float)
    return np.asarray(v, dtype=float)


def test_report_in_pieces_equals_report_at_once_and_smooths_at_full_rate(tmp_path):
    n = 30_000  # 150 s at 200 Hz: decimated to stride 4 with max_points 10 000
    res = run_header()
    whole = _sink(tmp_path, "a.html", max_points=10_000)
    feed_pieces([whole], res, n, n)
    pieces = _sink(tmp_path, "b.html", max_points=10_000)
    feed_pieces([pieces], res, n, 777)
    for k in whole.display:
        np.testing.assert_allclose(whole.display[k], pieces.display[k], rtol=0, atol=1e-9, equal_nan=True, err_msg=k)  # cumulative sums: rounding
    t, est = walk_piece(0, n)
    idx = np.arange(0, n, whole.stride)[:: max(1, int(np.ceil(len(range(0, n, whole.stride)) / 10_000)))]
    assert whole.stride == 4 and len(whole.display["t"]) == len(idx) <= 10_000
    # the speed shown is the full-rate speed smoothed, then decimated (not smoothed after decimation)
    np.testing.assert_allclose(whole.display["speed"], centred_mean(speed_h(est["v_w"]), window_samples(200.0))[idx], atol=1e-12)
    np.testing.assert_allclose(whole.display["speed_raw"], speed_h(est["v_w"])[idx], atol=1e-12)
    np.testing.assert_allclose(whole.display["sig_xy"][:, 1], np.sqrt(est["P_diag"][idx, E.P.start + 1]), atol=1e-12)
    np.testing.assert_allclose(whole.display["sig_yaw_deg"], np.degrees(np.sqrt(est["P_diag"][idx, E.R.start + 2])), atol=1e-9)


def test_the_png_speed_panel_is_smoothed_the_same_way(tmp_path):
    from pdr_core.io.sinks import PlotSink

    n = 20_000
    res = run_header()
    png = PlotSink(tmp_path / "w.png", rate_hz=200.0, duration_s=n / 200.0, max_points=3000)  # every 7th sample
    page = _sink(tmp_path)
    feed_pieces([png, page], res, n, 1234)
    t, est = walk_piece(0, n)
    assert png.every == 7
    full = centred_mean(speed_h(est["v_w"]), window_samples(200.0))
    np.testing.assert_allclose(png.est["speed_smooth"], full[::7], atol=1e-12)
    np.testing.assert_allclose(png.est["v_fw_smooth"], centred_mean(est["v_body"][:, 0], window_samples(200.0))[::7], atol=1e-12)
    assert (tmp_path / "w.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the walk's speed swings by 0.8 m/s once per stride; shown, it stays within 1 cm/s of its mean 1.3
    inner = slice(50, -50)
    assert np.max(np.abs(png.est["speed_smooth"][inner] - 1.3)) < 0.01 and np.max(np.abs(page.display["speed"][100:-100] - 1.3)) < 0.01


def test_a_24_hour_recording_gives_a_page_of_bounded_size(tmp_path):
    """A day at 200 Hz (17.3 million samples) fed in pieces of 60 s to two pages at once: one against a dense
    reference (5 Hz here), one against GPS fixes (1 Hz, with accuracy circles) with two baseline tracks."""
    from pdr_core.io.sinks import Sinks

    rate, day = 200.0, 86_400.0
    n = int(day * rate)
    tg = np.arange(0, day, 0.2)
    pg = np.column_stack([1.3 * tg * np.cos(0.3 * np.sin(tg / 300.0)) / 10, 50 * np.sin(tg / 500.0), np.zeros(len(tg))])
    dense = Reference(tg, pg, np.tile([1.0, 0, 0, 0], (len(tg), 1)), np.ones(len(tg), bool))
    tf = np.arange(0, day, 1.0)
    gps = Reference(tf, pg[::5] + 3.0, None, np.ones(len(tf), bool), kind="gps", accuracy_m=np.full(len(tf), 4.0))
    tracks = {"PDR": (tf, pg[::5] * 1.1), "standing still": (tf, np.zeros((len(tf), 3)))}
    res = run_header("day", rate)
    a = _sink(tmp_path, "dense.html", gt=dense)
    b = _sink(tmp_path, "gps.html", gt=gps, baseline_tracks=tracks, baselines={"PDR": {"ate": 12.0}})
    group = Sinks([a, b])
    group.open(res)
    L = int(60 * rate)
    t_base, base = walk_piece(0, L, rate)  # one minute of walk, repeated (moved on) for the whole day
    for i0 in range(0, n, L):
        est = dict(base, p_w=base["p_w"] + [i0 / 1000.0, 0.0, 0.0])
        group.append(t_base + i0 / rate, est)
        assert a._dec._n_kept <= 2 * MAX_POINTS  # memory bound while streaming
    group.close(res)
    for s in (a, b):
        size = s.path.stat().st_size  # directory mode: the page without Plotly's script
        assert size < PAGE_DATA_MAX_BYTES, (s.path.name, size)
        assert MAX_POINTS // 2 < len(s.display["t"]) <= MAX_POINTS
        assert s.display["t"][-1] > day - 2 * s.stride / rate  # the whole day is shown
        traces, _ = _figure_json(s.path.read_text(), "trajectory")
        assert all(len(_arr(tr["x"])) <= 2 * MAX_POINTS for tr in traces)
    from plotly.offline import get_plotlyjs

    b.plotlyjs = "inline"
    assert len(b.render(res).encode()) < PAGE_DATA_MAX_BYTES + len(get_plotlyjs().encode()) + 1000


def _small_run(tmp_path, gt, **kw):
    res = run_header("small")
    s = _sink(tmp_path, gt=gt, **kw)
    feed_pieces([s], res, 6000, 1000)  # 30 s
    return s, res


def test_dense_reference_page(tmp_path):
    t = np.arange(0, 30, 0.01)
    p = np.column_stack([1.3 * t, np.zeros_like(t), np.zeros_like(t)])
    gt = Reference(t, p, np.tile([1.0, 0, 0, 0], (len(t), 1)), np.ones(len(t), bool))
    s, res = _small_run(tmp_path, gt, attrs={"device": "Nexus 5", "rate_hz": 200.0, "acc_lin_source": "device", "sync_report": "3 duplicate stamps removed <b>", "_path": "/x"})
    page = s.path.read_text()
    traces, layout = _figure_json(page, "trajectory")
    names = [tr["name"] for tr in traces]
    assert names[0] == "reference (motion capture)" and "IEKF" in names and "Inter (integral of v)" in names
    ts, _ = _figure_json(page, "timeseries")
    ref_speed = next(tr for tr in ts if tr["name"] == "reference speed")
    assert np.nanmax(np.abs(_arr(ref_speed["y"])[5:-5] - 1.3)) < 1e-4  # a walk at 1.3 m/s straight along x
    colour = {tr["name"]: tr["line"]["color"] for tr in ts}
    assert len({colour["IEKF speed"], colour["IEKF walking direction"], colour["position (m)"]}) == 3  # not one blue
    raw = next(tr for tr in ts if tr["name"] == "IEKF speed, raw")
    assert raw["visible"] == "legendonly"
    assert layout["yaxis"]["scaleanchor"] == "x"  # metres are metres on both axes
    # the ellipses: semi-axes sqrt(P) of x and y at the chosen samples, every second, filled without outline
    ell = next(tr for tr in traces if tr["name"].startswith("1-sigma position"))
    assert ell["fill"] == "toself" and ell["line"]["width"] == 0 and ell["fillcolor"] == rp.SIGMA_FILL
    x, y = _arr(ell["x"]), _arr(ell["y"])
    rings = np.split(np.column_stack([x, y]), np.flatnonzero(np.isnan(x)) + 1)
    rings = [r for r in rings if len(r) and np.isfinite(r[0, 0])]
    assert len(rings) == 30  # t = 0, 1, ..., 29 s of a 30-s run
    ring = rings[15][:-2]  # t = 15 s, less the NaN after it and the closing vertex
    c = ring.mean(axis=0)
    t15, est = walk_piece(3000, 1)
    np.testing.assert_allclose(c, est["p_w"][0, :2], atol=1e-3)
    np.testing.assert_allclose(np.ptp(ring, axis=0) / 2, np.sqrt(est["P_diag"][0, [E.P.start, E.P.start + 1]]), rtol=2e-2)
    assert "Nexus 5" in page and "3 duplicate stamps removed &lt;b&gt;" in page and "/x" not in page.split("<h2>Recording</h2>")[1].split("<h2>Run</h2>")[0]
    assert plotly_asset(tmp_path).is_file() and f'<script src="{rp.plotlyjs_asset_name()}"' in page
    assert not re.search(r'<script[^>]+src="(https?:)?//', page)  # nothing fetched from a network


def plotly_asset(folder):
    return folder / rp.plotlyjs_asset_name()


def test_gps_page_has_accuracy_circles_and_the_floor_plan(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = tmp_path / "plan.png"
    plt.imsave(img, np.tile(np.linspace(0, 1, 40), (20, 1)), cmap="gray")
    tf = np.arange(0, 30, 1.0)
    pf = np.column_stack([tf, 2 * tf, np.full(len(tf), np.nan)])
    acc = np.where(tf < 10, 3.0, 8.0)
    gt = Reference(tf, pf, None, np.ones(len(tf), bool), kind="gps", accuracy_m=acc)
    s, res = _small_run(tmp_path, gt, floor_plan=(img, 40.0, 20.0))
    traces, layout = _figure_json(s.path.read_text(), "trajectory")
    names = [tr["name"] for tr in traces]
    assert names[:2] == ["GPS accuracy (1 sigma)", "GPS fixes"]
    circ = traces[0]
    x, y = _arr(circ["x"]), _arr(circ["y"])
    ok = np.isfinite(x)
    k = np.cumsum(~ok)[ok]  # which circle each vertex belongs to
    r = np.hypot(x[ok] - pf[k, 0], y[ok] - pf[k, 1])
    np.testing.assert_allclose(r, acc[k], rtol=1e-5)  # radius = the fix's 1-sigma accuracy
    im = layout["images"][0]
    assert (im["x"], im["y"], im["sizex"], im["sizey"], im["layer"]) == (0.0, 20.0, 40.0, 20.0, "below")
    assert im["source"].startswith("data:image/png;base64,")
    (tmp_path / "plan.txt").write_text("not an image")
    with pytest.raises(rp.InputError, match="plan.txt: floor plan is not a PNG or JPEG image"):
        ReportSink(tmp_path / "x.html", floor_plan=(tmp_path / "plan.txt", 1, 1))
    with pytest.raises(rp.InputError, match="positive metres"):
        ReportSink(tmp_path / "x.html", floor_plan=(img, 0, 1))


@pytest.mark.parametrize("kind", ["dense", "waypoints", "gps"])
def test_the_reference_is_drawn_in_the_runs_frame_after_the_metrics_fit(tmp_path, kind):
    """The picture matches the number: the reference is drawn through the inverse of the fit that the yaw-fitted
    metrics use (here the whole turn of 140 deg), so a reference that is the track turned lies on the track; the
    button 'as run' holds it as recorded."""
    from pdr_core.evaluation.metrics import evaluate

    t, est, gt, (R, shift), k = _turned_reference(kind)
    res = run_header("turned")
    res.metrics = evaluate(t, est["p_w"], gt)
    assert res.metrics["ate_aligned" if kind == "dense" else "wp_rmse_aligned"] < 1e-2  # (10 Hz interpolated)
    assert np.degrees(res.metrics["fit_yaw_rad"]) == pytest.approx(140.0, abs=1e-6)
    s = _sink(tmp_path, gt=gt)
    _feed(s, res, t, est)
    traces, layout = _figure_json(s.path.read_text(), "trajectory")
    name = {"dense": "reference (motion capture)", "waypoints": "waypoints", "gps": "GPS fixes"}[kind]
    i_ref = next(i for i, tr in enumerate(traces) if tr["name"] == name)
    drawn = np.column_stack([_arr(traces[i_ref]["x"]), _arr(traces[i_ref]["y"])])
    np.testing.assert_allclose(drawn, est["p_w"][k, :2], atol=1e-3)  # on the track, at the reference's times
    iekf = next(tr for tr in traces if tr["name"] == "IEKF")
    np.testing.assert_allclose(_arr(iekf["x"]), est["p_w"][:, 0], atol=1e-4)  # the track as run
    aligned, as_run = layout["updatemenus"][0]["buttons"]
    assert aligned["label"].startswith("aligned") and as_run["label"].startswith("as run")
    j = as_run["args"][2].index(i_ref)
    np.testing.assert_allclose(np.column_stack([as_run["args"][0]["x"][j], as_run["args"][0]["y"][j]]), gt.p_m[:, :2], atol=1e-3)
    np.testing.assert_allclose(np.column_stack([aligned["args"][0]["x"][j], aligned["args"][0]["y"][j]]), drawn, atol=2e-3)
    if kind == "gps":  # the accuracy circles move with their fixes
        circles = np.column_stack([_arr(traces[0]["x"]), _arr(traces[0]["y"])])
        ok = np.isfinite(circles[:, 0])
        np.testing.assert_allclose(np.hypot(*(circles[ok] - est["p_w"][k, :2][np.cumsum(~ok)[ok]]).T), 3.0, rtol=1e-4)
    ts, _ = _figure_json(s.path.read_text(), "timeseries")
    if kind == "dense":  # the reference's walking direction turned with it: the track's own
        ref_dir = next(tr for tr in ts if tr["name"].startswith("reference walking direction"))
        iekf_dir = next(tr for tr in ts if tr["name"] == "IEKF walking direction")
        a, b = _arr(ref_dir["y"])[20:-20], _arr(iekf_dir["y"])[k][20:-20]
        ok = np.isfinite(a) & np.isfinite(b)
        assert ok.sum() > 100 and np.max(np.abs((a[ok] - b[ok] + 180) % 360 - 180)) < 2.0
    assert f"a turn of 140.0 deg" in s.path.read_text()


def test_on_a_floor_plan_the_track_is_turned_onto_the_plan_and_the_view_opens_on_the_walk(tmp_path):
    """A floor plan is in the reference's frame and cannot be turned: the aligned view moves the run's tracks onto
    it by the metrics' fit; the axes open on the walk (about 40 m), not on the 300 m x 200 m plan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pdr_core.evaluation.metrics import evaluate

    img = tmp_path / "plan.png"
    plt.imsave(img, np.tile(np.linspace(0, 1, 60), (40, 1)), cmap="gray")
    t, est, gt, (R, shift), k = _turned_reference("waypoints")
    res = run_header("plan")
    res.metrics = evaluate(t, est["p_w"], gt)
    s = _sink(tmp_path, gt=gt, floor_plan=(img, 300.0, 200.0))
    _feed(s, res, t, est)
    traces, layout = _figure_json(s.path.read_text(), "trajectory")
    wp = next(tr for tr in traces if tr["name"] == "waypoints")
    np.testing.assert_allclose(np.column_stack([_arr(wp["x"]), _arr(wp["y"])]), gt.p_m[:, :2], atol=1e-3)  # on the plan
    iekf = next(tr for tr in traces if tr["name"] == "IEKF")
    np.testing.assert_allclose(np.column_stack([_arr(iekf["x"]), _arr(iekf["y"])]), est["p_w"][:, :2] @ R.T + shift, atol=1e-3)
    xr, yr = layout["xaxis"]["range"], layout["yaxis"]["range"]
    lo, hi = gt.p_m[:, :2].min(axis=0), gt.p_m[:, :2].max(axis=0)
    assert xr[0] < lo[0] and xr[1] > hi[0] and yr[0] < lo[1] and yr[1] > hi[1]
    span = float(np.max(hi - lo))
    assert xr[1] - xr[0] < 1.3 * span + 5 and yr[1] - yr[0] < 1.3 * span + 5 < 100  # the walk, not the plan
    aligned, as_run = layout["updatemenus"][0]["buttons"]
    assert "xaxis.range" in as_run["args"][1]
    j = as_run["args"][2].index(next(i for i, tr in enumerate(traces) if tr["name"] == "IEKF"))
    np.testing.assert_allclose(as_run["args"][0]["x"][j], est["p_w"][:, 0], atol=1e-3)


def test_without_metrics_the_reference_is_drawn_as_recorded_and_no_switch(tmp_path):
    t, est, gt, _, k = _turned_reference("waypoints")
    s = _sink(tmp_path, gt=gt)
    _feed(s, run_header("nometrics"), t, est)
    page = s.path.read_text()
    traces, layout = _figure_json(page, "trajectory")
    wp = next(tr for tr in traces if tr["name"] == "waypoints")
    np.testing.assert_allclose(np.column_stack([_arr(wp["x"]), _arr(wp["y"])]), gt.p_m[:, :2], atol=1e-3)
    assert "updatemenus" not in layout and "drawn in its own frame (no fit" in page


def test_page_top_says_the_verdict_and_the_summary(tmp_path):
    """The page opens with the run's verdict (red when suspect, with its reasons) and what a person asks first."""
    fu = {"heading_reference": "magnetic north", "heading_fused": True, "speed_source": "fused", "steps": 168, "cadence_hz": 1.75,
          "walking_fraction": 0.9, "network_set_aside_fraction": 0.4, "heading_used_fraction": 0.8, "heading_disturbed_fraction": 0.15,
          "heading_gated_fraction": 0.05, "duration_s": 100.0, "distance_m": 123.4, "mean_speed_m_s": 1.234}
    res = run_header("walk", fusion=fu, quality="suspect", quality_reasons=["the speed sources disagree"])
    s = _sink(tmp_path)
    feed_pieces([s], res, 2000, 1000)
    page = s.path.read_text()
    top = page.split('id="verdict"')[1].split("</table>")[0]
    assert "verdict: suspect (the speed sources disagree)" in top
    assert 'class="status bad" id="verdict"' in page and "status ok" not in page
    assert "123 m in 100.0 s, mean speed 1.23 m/s" in top and "168 at 1.75 steps/s" in top
    assert "from the phone (magnetic north): 80% of its updates used" in top and "set aside over 40% of the walk" in top
    ok = run_header("still", fusion=fu)
    s2 = _sink(tmp_path, name="ok.html")
    feed_pieces([s2], ok, 2000, 1000)
    assert 'class="status ok" id="verdict">verdict: ok<' in s2.path.read_text()


def test_waypoint_page_metrics_warnings_and_abort(tmp_path):
    tw = np.arange(0, 30, 5.0)
    gt = Reference(tw, np.column_stack([tw, tw, np.full(len(tw), np.nan)]), None, np.ones(len(tw), bool), kind="waypoints", floor=np.full(len(tw), 2.0))
    res = run_header("wp", status="diverged at sample 4000 (t = 20 s): non-finite state", stop_sample=4000, n_gated=3)
    res.metrics = {"ate": float("nan"), "wp_rmse_aligned": 1.234, "per_waypoint": [1, 2], "n_wp": 168.0, "dist_est_m": 123.456, "fit_yaw_rad": 0.5, "fit_tx_m": 1.0, "fit_ty_m": 2.0}
    res.metrics_inter = {"wp_rmse_aligned": 2.0}
    s = _sink(tmp_path, gt=gt, baselines={"PDR": {"wp_rmse_aligned": 3.5, "dist_err": -0.25}}, notes=["/imu/gyro: 2 non-finite sample(s) repaired"])
    feed_pieces([s], res, 6000, 1000)
    page = s.path.read_text()
    traces, _ = _figure_json(page, "trajectory")
    wp = next(tr for tr in traces if tr["name"] == "waypoints")
    assert wp["mode"] == "lines+markers" and "floor" in wp["hovertemplate"]
    assert 'class="status bad"' in page and "the run stopped: diverged at sample 4000" in page
    assert "3 update(s) skipped by the gate" in page and "2 non-finite sample(s) repaired" in page
    table = page.split('<table class="metrics" id="metrics">')[1].split("</table>")[0]
    rows = dict(re.findall(r"<tr><th>([^<]*)</th>(.*?)</tr>", table))
    assert rows["figure"] == "<th>IEKF</th><th>Inter</th><th>PDR</th>"  # a column per method
    cells = {k: re.findall(r'<td class="num">([^<]*)</td>', v) for k, v in rows.items() if k != "figure"}
    # words with units, counts as integers, angles in degrees; no raw key, no list
    assert cells["RMSE at the waypoints, yaw fitted (m)"] == ["1.23", "2.00", "3.50"]
    assert cells["distance error (%, absolute)"] == ["n/a", "n/a", "25%"]
    assert cells["waypoints used"][0] == "168" and cells["distance estimated (m)"][0] == "123.46" and cells["yaw of the fit (deg)"][0] == "28.6"
    assert not re.search(r"\b[a-z]+_[a-z_]+\b", table), table  # no key like dist_est_m or per_waypoint
    assert "ATE (m)" not in rows  # no row of n/a only
    assert "Inter: the integral of the filter's velocity" in page.split('id="metrics"')[1]
    assert '<details class="how" id="how-to-read"><summary>How to read this</summary>' in page  # the long notes folded
    # a sink that is aborted leaves nothing
    s2 = _sink(tmp_path, "gone.html")
    s2.open(res)
    s2.append(*walk_piece(0, 100))
    s2.abort()
    assert not (tmp_path / "gone.html").exists() and not list(tmp_path.glob("*.part"))
    # a run that produced no sample still gets its page (its status, no curve)
    s3 = _sink(tmp_path, "empty.html")
    s3.open(res)
    s3.close(res)
    assert "the run stopped" in (tmp_path / "empty.html").read_text()


# --- the commands -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    d = tmp_path_factory.mktemp("walks")
    for i, (dur, pl) in enumerate([(30.0, "hand"), (30.0, "pocket")]):
        s, _ = simulate_walk(SimConfig(duration_s=dur, placement=pl, n_turns=2, n_stops=1, seed=10 + i))
        s.name = f"walk{i}"
        s.attrs["device"] = f"simulated phone {i}"
        write_sequence(s, d / f"walk{i}.h5")
    return d


def test_pdr_run_report(walks, tmp_path):
    from plotly.offline import get_plotlyjs

    res = run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", tmp_path, "--report")
    assert res.returncode == 0, res.stderr
    page = (tmp_path / "walk0.html").read_text()
    assert get_plotlyjs()[:2000] in page  # self-contained: Plotly's script inlined
    assert not list(tmp_path.glob("plotly-*.js")) and "simulated phone 0" in page and "<h1>walk0</h1>" in page
    assert_clean_error(run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--out-dir", tmp_path, "--report"), "exists (use --force to overwrite)")
    # without plotly: one line naming the extra, nothing written
    code = "import sys; sys.modules['plotly'] = None; from pdr_core.cli import run_cmd; run_cmd()"
    out = tmp_path / "noplotly"
    p = subprocess.run([sys.executable, "-c", code, str(walks / "walk0.h5"), "--no-model", "--out-dir", str(out), "--report"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert_clean_error(p, "--report needs plotly (pip install 'pdr-iekf[report]')")
    assert not out.exists() or not list(out.iterdir())


def test_pdr_eval_report(walks, tmp_path):
    rep = tmp_path / "rep"
    res = run_cli("pdr-eval", walks, "--no-model", "--format", "json", "-o", tmp_path / "eval.json", "--report", rep)
    assert res.returncode == 0, res.stderr
    rows = json.loads((tmp_path / "eval.json").read_text())
    index = (rep / "index.html").read_text()
    assert sorted(p.name for p in rep.iterdir()) == sorted(["index.html", "walk0.html", "walk1.html", rp.plotlyjs_asset_name()])
    assert '<a href="walk0.html">walk0</a>' in index and '<a href="walk1.html">walk1</a>' in index
    for r in rows["recordings"]:  # the index holds the figures of the evaluation, value for value
        if r["method"] in ("iekf", "pdr"):
            assert f'data-v="{r["ate"]!r}"' in index, r
    mean = next(a for a in rows["averages"] if a["method"] == "iekf")
    assert f'data-v="{mean["ate"]!r}"' in index.split("Mean per dataset")[1]
    page = (rep / "walk1.html").read_text()
    traces, _ = _figure_json(page, "trajectory")
    assert {"standing still", "PDR", "double integration"} <= {tr["name"] for tr in traces}
    assert "<th>PDR</th>" in page.split('<table class="metrics" id="metrics">')[1]
    # an existing report is kept unless --force
    assert_clean_error(run_cli("pdr-eval", walks, "--no-model", "--report", rep), "index.html: exists (use --force to overwrite)")
    assert run_cli("pdr-eval", walks / "walk0.h5", "--no-model", "--report", rep, "--force").returncode == 0


def test_a_streamed_run_writes_the_same_page(walks, tmp_path):
    """pdr-run streams a recording longer than STREAM_MIN_S from its file (lowered here to 10 s): its page, fed
    piece by piece, shows the trajectory of the page of the same recording run whole."""
    whole = run_cli("pdr-run", walks / "walk1.h5", "--no-model", "--out-dir", tmp_path / "whole", "--report")
    assert whole.returncode == 0, whole.stderr
    code = ("import functools, pdr_core.pipeline.stream as s; s.STREAM_MIN_S = 10.0; "
            "s.stream_run = functools.partial(s.stream_run, piece_s=7.0); from pdr_core.cli import run_cmd; run_cmd()")  # pieces of 7 s
    p = subprocess.run([sys.executable, "-c", code, str(walks / "walk1.h5"), "--no-model", "--out-dir", str(tmp_path / "streamed"), "--report"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert p.returncode == 0, p.stderr
    a, b = ((tmp_path / d / "walk1.html").read_text() for d in ("whole", "streamed"))
    ta, _ = _figure_json(a, "trajectory")
    tb, _ = _figure_json(b, "trajectory")
    assert [t["name"] for t in ta] == [t["name"] for t in tb]
    for x, y in zip(ta, tb):
        np.testing.assert_allclose(_arr(x["x"]), _arr(y["x"]), atol=1e-5, err_msg=x["name"])
    assert "simulated phone 1" in b  # the attributes, read from the file for a streamed run
