"""The HTML reports opened in a real browser (headless Chromium, Debian's ``chromium``; tests/browser.py): no
JavaScript error, every graph rendered at its size with its traces, the index sortable, and a screenshot kept as an
artefact (under ``$PDR_TEST_ARTIFACTS`` when set, else the test's temporary folder). Without chromium these tests
skip, unless ``PDR_REQUIRE_BROWSER=1`` (as .ci/run sets), where they fail."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from browser import CHROMIUM, NO_CHROMIUM, probe_page, screenshot
from cli_helpers import run_cli
from report_helpers import feed_estimates, feed_pieces, run_header, turned_reference

from pdr_core.io.sequence import Reference, write_sequence
from pdr_core.sim import SimConfig, simulate_walk

pytestmark = pytest.mark.slow  # trainings, browsers or long filter runs: make test-fast leaves this module out

pytest.importorskip("plotly", reason="plotly not installed (pip install 'pdr-iekf[report]')")

if CHROMIUM is None:
    if os.environ.get("PDR_REQUIRE_BROWSER"):
        pytest.fail(f"PDR_REQUIRE_BROWSER is set but {NO_CHROMIUM}", pytrace=False)
    pytest.skip(NO_CHROMIUM, allow_module_level=True)

WINDOW = (1300, 1900)


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory) -> Path:
    d = Path(os.environ["PDR_TEST_ARTIFACTS"]) if os.environ.get("PDR_TEST_ARTIFACTS") else tmp_path_factory.mktemp("artefacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    """A pdr-run page (self-contained) and a pdr-eval report (index, pages, shared script) of simulated walks,
    and a sink-fed page of GPS fixes over a floor plan."""
    d = tmp_path_factory.mktemp("pages")
    for i, pl in enumerate(("hand", "pocket")):
        s, _ = simulate_walk(SimConfig(duration_s=30.0, placement=pl, n_turns=2, n_stops=1, seed=20 + i))
        s.name = f"walk{i}"
        write_sequence(s, d / f"walk{i}.h5")
    res = run_cli("pdr-run", d / "walk0.h5", "--out-dir", d / "run", "--report")  # the default model: a summary
    assert res.returncode == 0, res.stderr
    res = run_cli("pdr-eval", d / "walk0.h5", d / "walk1.h5", "--no-model", "--report", d / "eval")
    assert res.returncode == 0, res.stderr
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plan = d / "plan.png"
    img = np.ones((100, 200, 3))
    img[40:60, :, :] = 0.6  # a corridor
    plt.imsave(plan, img)
    tf = np.arange(0, 30, 1.0)
    gt = Reference(tf, np.column_stack([tf, 2 + 0.1 * tf, np.full(len(tf), np.nan)]), None, np.ones(len(tf), bool), kind="gps", accuracy_m=np.full(len(tf), 2.5))
    from pdr_core.io.report import ReportSink

    feed_pieces([ReportSink(d / "gps.html", gt=gt, floor_plan=(plan, 40.0, 20.0))], run_header("gps"), 6000, 1500)
    # waypoints that are the track turned by 140 deg, scored by the real metrics: alone, and on a 300 m x 150 m plan
    from pdr_core.evaluation.metrics import evaluate

    t, est, wp, _, _ = turned_reference("waypoints")
    for name, plan_m in (("turned", None), ("turned-plan", (plan, 300.0, 150.0))):
        res = run_header(name)
        res.metrics = evaluate(t, est["p_w"], wp)
        feed_estimates(ReportSink(d / f"{name}.html", gt=wp, floor_plan=plan_m), res, t, est)
    return d


def _check_graphs(probe: dict, expected: dict[str, tuple[int, int]]) -> None:
    """No error; each graph (id -> (traces, height px)) has its traces, draws the visible ones, fills its width."""
    assert probe["errors"] == [], probe["errors"]
    got = {p["id"]: p for p in probe["plots"]}
    assert set(got) == set(expected), got.keys()
    for gid, (n_traces, height) in expected.items():
        p = got[gid]
        assert p["n_traces"] == n_traces, (gid, p["names"])
        n_visible = sum(v is True for v in p["visible"])
        assert p["n_trace_groups"] == n_visible, (gid, p)  # a legend-only trace is not drawn until clicked
        assert p["n_drawn_paths"] >= 3, p
        assert p["svg_height"] == height == p["layout_height"], p
        assert p["svg_width"] == p["div_width"] == p["layout_width"] and p["svg_width"] > 0.8 * WINDOW[0], p


def _check_screenshot(png: Path, min_blue_px: int = 300) -> None:
    """The screenshot has the window's size and shows the IEKF trajectory's colour (#1f77b4)."""
    from PIL import Image

    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert im.shape[:2] == (WINDOW[1], WINDOW[0]), im.shape
    blue = np.all(np.abs(im - [31, 119, 180]) <= 30, axis=-1).sum()
    assert blue >= min_blue_px, blue
    assert len(np.unique(im.reshape(-1, 3), axis=0)) > 50  # not a blank page


def test_pdr_run_page_in_the_browser(pages, artefacts):
    page = pages / "run" / "walk0.html"
    probe = probe_page(page, window=WINDOW)
    # map: reference, ellipses, Inter, IEKF, start; time series: speed (smoothed, raw), reference speed, walking
    # direction (IEKF, reference), phone yaw, position and heading uncertainty
    _check_graphs(probe, {"trajectory": (5, 640), "timeseries": (8, 720)})
    # the page's top: the verdict and the summary of what a person asks first
    assert probe["text"]["verdict"].startswith("verdict: ")
    assert re.search(r"walked\s+\d+ m in [\d.]+ s, mean speed [\d.]+ m/s", probe["text"]["summary"]), probe["text"]["summary"]
    assert "ATE (m)" in probe["text"]["metrics"] and "dist_err" not in probe["text"]["metrics"]
    traj = next(p for p in probe["plots"] if p["id"] == "trajectory")
    assert [b["label"].split(":")[0] for b in traj["buttons"]] == ["aligned", "as run"]
    _check_screenshot(screenshot(page, artefacts / "report-pdr-run.png", WINDOW))


def test_pdr_eval_pages_and_index_in_the_browser(pages, artefacts):
    ev = pages / "eval"
    probe = probe_page(ev / "walk1.html", window=WINDOW)  # the shared script beside it, found and run
    _check_graphs(probe, {"trajectory": (8, 640), "timeseries": (8, 720)})  # + the three baselines (legend only)
    _check_screenshot(screenshot(ev / "walk1.html", artefacts / "report-pdr-eval-walk1.png", WINDOW))
    idx = probe_page(ev / "index.html", sort_column="IEKF ATE (m)", window=WINDOW)
    assert idx["errors"] == [] and idx["plots"] == []
    assert [t["rows"] for t in idx["tables"]] == [2, 1]
    asc = [float(v) for v in idx["sorted"]["t0_asc"]]
    assert asc == sorted(asc) and [float(v) for v in idx["sorted"]["t0_desc"]] == sorted(asc, reverse=True)
    screenshot(ev / "index.html", artefacts / "report-pdr-eval-index.png", (1300, 700))


def test_gps_page_on_a_floor_plan_in_the_browser(pages, artefacts):
    probe = probe_page(pages / "gps.html", window=WINDOW)
    # map: circles, fixes, ellipses, Inter, IEKF, start; time series: no reference speed or direction
    _check_graphs(probe, {"trajectory": (6, 640), "timeseries": (6, 720)})
    traj = next(p for p in probe["plots"] if p["id"] == "trajectory")
    assert traj["n_images"] == 1  # the floor plan, drawn with its aspect (40 m x 20 m; equal axes)
    w, h = traj["image_px"][0]
    assert w > 200 and abs(w / h - 2.0) < 0.02, traj["image_px"]
    _check_screenshot(screenshot(pages / "gps.html", artefacts / "report-gps-floor-plan.png", WINDOW))


def _trace_point(plot: dict, name: str, where=None):
    return np.asarray((where or plot)["first_points"][plot["names"].index(name)], dtype=float)


def test_the_reference_is_drawn_where_the_metrics_put_it_in_the_browser(pages, artefacts):
    """The waypoints are the track turned by 140 deg: drawn after the metrics' fit, the first one lies on the track
    (its first point, the anchor of the fit); the button 'as run' moves it back to where it was recorded."""
    from report_helpers import turned_reference

    t, est, wp, _, k = turned_reference("waypoints")
    probe = probe_page(pages / "turned.html", window=WINDOW)
    assert probe["errors"] == [], probe["errors"]
    traj = next(p for p in probe["plots"] if p["id"] == "trajectory")
    np.testing.assert_allclose(_trace_point(traj, "waypoints"), est["p_w"][k[0], :2], atol=1e-3)  # drawn on the track
    np.testing.assert_allclose(_trace_point(traj, "IEKF"), est["p_w"][0, :2], atol=1e-3)
    aligned, as_run = traj["buttons"]
    np.testing.assert_allclose(_trace_point(traj, "waypoints", as_run), wp.p_m[0, :2], atol=1e-3)  # as recorded
    np.testing.assert_allclose(_trace_point(traj, "waypoints", aligned), est["p_w"][k[0], :2], atol=1e-3)  # and back
    _check_screenshot(screenshot(pages / "turned.html", artefacts / "report-turned.png", WINDOW))


def test_on_a_floor_plan_the_view_opens_on_the_walk_in_the_browser(pages, artefacts):
    from report_helpers import turned_reference

    t, est, wp, (R, shift), k = turned_reference("waypoints")
    probe = probe_page(pages / "turned-plan.html", window=WINDOW)
    assert probe["errors"] == [], probe["errors"]
    traj = next(p for p in probe["plots"] if p["id"] == "trajectory")
    assert traj["n_images"] == 1
    np.testing.assert_allclose(_trace_point(traj, "waypoints"), wp.p_m[0, :2], atol=1e-3)  # on the plan
    np.testing.assert_allclose(_trace_point(traj, "IEKF"), R @ est["p_w"][0, :2] + shift, atol=1e-3)  # the run onto it
    x0, x1 = traj["x_range"]
    walk = np.ptp(wp.p_m[:, 0])
    assert x0 < wp.p_m[:, 0].min() and x1 > wp.p_m[:, 0].max() and x1 - x0 < 3 * walk + 10 < 300, traj["x_range"]
    _check_screenshot(screenshot(pages / "turned-plan.html", artefacts / "report-turned-plan.png", WINDOW))


def test_the_probe_sees_errors(pages, tmp_path):
    """The probe is not blind: a script error in a page, and a page whose shared script is missing."""
    bad = tmp_path / "bad.html"
    bad.write_text((pages / "gps.html").read_text().replace("</body>", "<script>notAFunction();</script></body>", 1))
    errors = probe_page(bad)["errors"]
    assert any("notAFunction" in e for e in errors), errors
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    shutil.copy(pages / "eval" / "walk0.html", lonely)
    errors = probe_page(lonely / "walk0.html")["errors"]
    assert any(e.startswith("failed to load") and "plotly-" in e for e in errors), errors
