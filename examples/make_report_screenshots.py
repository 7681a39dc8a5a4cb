"""Write the report screenshots of the documentation: ``docs/report-mocap.png``, ``docs/report-waypoints.png``
and, given the unpacked development data (``python examples/make_report_screenshots.py RAW``, RAW from
``../shared/data/unpack RAW``), ``docs/report-xyz10.png`` (a real indoor-location walk on its floor plan) and
``docs/report-sensorlogger.png`` (the Sensor Logger walk against its GPS fixes), both by ``pdr-run RAW_FILE --report``.

- report-mocap: ``pdr-run --report`` on ``examples/inria_Thibaud_Nexus5_NoDist_FrontPocket.h5`` (a real walk with
  its motion-capture reference), with the shipped model.
- report-waypoints: the same walk with a sparse reference made from its motion capture, a waypoint every 5 s,
  drawn on a made-up floor plan of the 6 x 6.5 m room (no real waypoint recording is bundled; the
  indoor-location importer gives real ones). The reference is shifted by (4, 4) m onto the plan; the run starts at
  the first waypoint with the phone's own yaw, so its frame differs from the plan's by a rotation, as with a real
  waypoint recording.

Needs plotly, matplotlib, Pillow and Debian's ``chromium``: ``python examples/make_report_screenshots.py``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

WINDOW = (1300, 1750)  # the map and the time series
SHIFT_M = np.array([4.0, 4.0])
PLAN_M = (8.0, 8.5)  # width, height of the made-up plan


def _made_up_plan(path: Path) -> None:
    """A plan of the room: walls, a door, two tables (metres, y up), as a PNG spanning PLAN_M."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    w, h = PLAN_M
    fig = plt.figure(figsize=(w, h), dpi=60)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.axis("off")
    ax.add_patch(Rectangle((0, 0), w, h, color="#f4f1ea"))
    ax.add_patch(Rectangle((0.8, 0.6), 6.4, 7.1, fill=False, lw=6, color="#6b6b6b"))  # walls
    ax.add_patch(Rectangle((3.4, 0.5), 1.2, 0.25, color="#f4f1ea"))  # door
    for x, y in ((1.1, 6.6), (6.0, 1.0)):
        ax.add_patch(Rectangle((x, y), 0.9, 0.7, color="#c8b99a"))  # tables
    fig.savefig(path, dpi=60)
    plt.close(fig)


def _screenshot(page: Path, png: Path) -> None:
    """Chromium's screenshot of ``page``, as a palette PNG (small)."""
    from PIL import Image

    from browser import screenshot

    raw = png.with_suffix(".raw.png")
    screenshot(page, raw, WINDOW)
    Image.open(raw).convert("RGB").quantize(colors=96, method=Image.Quantize.MEDIANCUT).save(png, optimize=True)
    raw.unlink()
    print(f"wrote {png} ({png.stat().st_size / 1e3:.0f} kB)")


XYZ10_WALK = "xyz10-indoor/data/site2/F7/path_data_files/5dd4c96927889b0006b7799f.txt"
SENSORLOGGER_WALK = "sensorlogger/parabiomech__25.GPS-TRACKING__data2"


def raw_pages(raw: Path, docs: Path, tmp: Path) -> None:
    """The real recordings' pages, straight from their raw files."""
    for rel, png in ((XYZ10_WALK, "report-xyz10.png"), (SENSORLOGGER_WALK, "report-sensorlogger.png")):
        out = tmp / png.removesuffix(".png")
        subprocess.run([sys.executable, "-c", "from pdr_core.cli import run_cmd; run_cmd()", str(raw / rel), "--out-dir", str(out), "--report", "-q"], check=True, cwd=REPO)
        [page] = out.glob("*.html")
        _screenshot(page, docs / png)


def main() -> None:
    from dataclasses import replace

    from pdr_core.pipeline.inputs import default_model, load_config
    from pdr_core.evaluation.reference import gt_on_clock
    from pdr_core.io.report import ReportSink
    from pdr_core.io.sequence import Reference, read_sequence
    from pdr_core.io.sinks import feed
    from pdr_core.model.adapter import load_adapter
    from pdr_core.pipeline.run import run_sequences

    src = REPO / "examples" / "inria_Thibaud_Nexus5_NoDist_FrontPocket.h5"
    docs = REPO / "docs"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([sys.executable, "-c", "from pdr_core.cli import run_cmd; run_cmd()", str(src), "--out-dir", str(tmp), "--report", "-q"], check=True, cwd=REPO)
        _screenshot(tmp / f"{src.stem}.html", docs / "report-mocap.png")

        seq = read_sequence(src)
        t_w = seq.t_s[:: int(5 * seq.rate_hz)]
        p, _, ok = gt_on_clock(seq.gt, t_w, orientations=False)
        p_w = p[ok].copy()
        p_w[:, :2] += SHIFT_M
        p_w[:, 2] = np.nan
        wp = replace(seq, gt=Reference(t_w[ok], p_w, None, np.ones(int(ok.sum()), bool), kind="waypoints"), name="Thibaud_Nexus5_NoDist_FrontPocket (waypoints every 5 s)")
        wp.attrs = dict(seq.attrs, gt_kind="waypoints", gt_frame="made-up plan of the room: the motion capture's axes, shifted by (4, 4) m")
        adapter = load_adapter(default_model())
        run = run_sequences([wp], adapter, load_config(None, None, adapter.mode))[0]
        run.input_path = src
        _made_up_plan(tmp / "plan.png")
        feed(run, [ReportSink(tmp / "waypoints.html", gt=wp.gt, attrs=wp.attrs, floor_plan=(tmp / "plan.png", *PLAN_M))])
        _screenshot(tmp / "waypoints.html", docs / "report-waypoints.png")
        if len(sys.argv) > 1:
            raw_pages(Path(sys.argv[1]), docs, tmp)


if __name__ == "__main__":
    if shutil.which("chromium") is None:
        sys.exit("needs chromium (Debian: apt-get install chromium)")
    main()
