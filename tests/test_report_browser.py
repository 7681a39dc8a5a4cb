"""The HTML reports opened in a real browser (headless Chromium, Debian's ``chromium``; tests/browser.py): no
JavaScript error, every graph rendered at its size with its traces, the index sortable, and a screenshot kept as an
artefact (under ``$PDR_TEST_ARTIFACTS`` when set, else the test's temporary folder). Without chromium these tests
skip, unless ``PDR_REQUIRE_BROWSER=1`` (as .ci/run sets), where they fail."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from browser import CHROMIUM, NO_CHROMIUM, probe_page, screenshot
from cli_helpers import run_cli
from report_helpers import feed_pieces, run_header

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
    res = run_cli("pdr-run", d / "walk0.h5", "--no-model", "--out-dir", d / "run", "--report")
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
