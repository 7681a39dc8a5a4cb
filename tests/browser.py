"""Opening generated pages in headless Chromium (Debian's ``chromium`` package) for the browser tests.

The pages are never changed: :func:`probe_page` opens a copy beside the page (same folder, so a shared script
beside it is found) with two additions, a hook at the top of ``<head>`` that records every JavaScript error,
failed resource load, unhandled promise rejection and ``console.error`` call, and a script at the end of
``<body>`` that, once the page has loaded, writes what it finds (the errors, each Plotly graph's traces, the size of
its SVG, each trace's first point as drawn, the same after pressing each of a graph's buttons (last to first), the
verdict, summary and metrics text, ...) into a ``<pre id="pdr-probe">`` as JSON; Chromium's ``--dump-dom`` prints the DOM after the page's
scripts ran, and the test reads that JSON back.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NO_CHROMIUM = "chromium not installed (Debian: apt-get install chromium; .ci/run installs it)"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--virtual-time-budget=15000", "--allow-file-access-from-files"]

_HOOK = """<script>
window.__pdrErrors = [];
window.addEventListener("error", function (e) {
  if (e.target && e.target !== window && (e.target.src || e.target.href)) {
    window.__pdrErrors.push("failed to load " + (e.target.src || e.target.href));
  } else {
    window.__pdrErrors.push(String(e.message) + " at " + e.filename + ":" + e.lineno);
  }
}, true);
window.addEventListener("unhandledrejection", function (e) { window.__pdrErrors.push("unhandled rejection: " + String(e.reason)); });
(function () { var ce = console.error; console.error = function () {
  window.__pdrErrors.push("console.error: " + Array.prototype.map.call(arguments, String).join(" ")); ce.apply(console, arguments); }; })();
</script>"""

_PROBE = """<script>
window.addEventListener("load", function () { setTimeout(function () {
  var out = {errors: window.__pdrErrors, plots: [], tables: [], sorted: {}, text: {}};
  // each trace's first finite point as Plotly holds it after drawing (its full data, typed arrays decoded)
  var firsts = function (gd) { return gd._fullData.map(function (t) {
    var x = t.x || [], y = t.y || [];
    for (var i = 0; i < x.length; i++) { if (x[i] !== null && y[i] !== null && isFinite(x[i]) && isFinite(y[i])) return [x[i], y[i]]; }
    return null; }); };
  var pending = [];
  try {
    ["verdict", "summary", "metrics"].forEach(function (id) { var el = document.getElementById(id); if (el) out.text[id] = el.innerText; });
    document.querySelectorAll(".js-plotly-plot").forEach(function (gd) {
      var svg = gd.querySelector("svg.main-svg"), box = svg ? svg.getBoundingClientRect() : {width: 0, height: 0};
      var lines = Array.prototype.filter.call(gd.querySelectorAll("g.trace path.js-line, g.trace path.js-fill"),
        function (p) { return (p.getAttribute("d") || "").length > 20; });
      out.plots.push({
        id: gd.id, n_traces: gd.data.length, names: gd.data.map(function (t) { return t.name; }),
        visible: gd.data.map(function (t) { return t.visible === undefined ? true : t.visible; }),
        n_trace_groups: gd.querySelectorAll("g.trace").length, n_drawn_paths: lines.length,
        n_images: gd.querySelectorAll("g.imagelayer image").length,
        image_px: Array.prototype.map.call(gd.querySelectorAll("g.imagelayer image"), function (im) {
          var b = im.getBoundingClientRect(); return [b.width, b.height]; }),
        svg_width: box.width, svg_height: box.height, div_width: gd.clientWidth,
        layout_width: gd._fullLayout.width, layout_height: gd._fullLayout.height,
        first_points: firsts(gd), buttons: [], x_range: gd._fullLayout.xaxis ? gd._fullLayout.xaxis.range.slice() : null});
      var rec = out.plots[out.plots.length - 1], menus = gd.layout.updatemenus || [];
      if (menus.length) {
        // press each button of the first menu in turn, as a click does, and record what is drawn then
        var bs = menus[0].buttons;
        rec.buttons = bs.map(function (b) { return {label: b.label}; });
        var chain = Promise.resolve();
        bs.slice().reverse().forEach(function (b, j) {
          var k = bs.length - 1 - j;
          chain = chain.then(function () { return Plotly.update(gd, b.args[0], b.args[1], b.args[2]); })
                       .then(function () { rec.buttons[k].first_points = firsts(gd); rec.buttons[k].x_range = gd._fullLayout.xaxis.range.slice(); });
        });
        pending.push(chain);
      }
    });
    document.querySelectorAll("table.index").forEach(function (table, i) {
      var heads = Array.prototype.map.call(table.querySelectorAll("th"), function (h) { return h.textContent; });
      out.tables.push({headers: heads, rows: table.tBodies[0].rows.length});
      var col = heads.indexOf(window.__pdrSortColumn);
      if (col >= 0) {
        var values = function () { return Array.prototype.map.call(table.tBodies[0].rows, function (r) { return r.cells[col].dataset.v; }); };
        var th = table.querySelectorAll("th")[col];
        th.click(); out.sorted["t" + i + "_asc"] = values();
        th.click(); out.sorted["t" + i + "_desc"] = values();
      }
    });
  } catch (err) { out.errors.push("probe: " + err); }
  Promise.all(pending).catch(function (err) { out.errors.push("probe: " + err); }).then(function () {
    var pre = document.createElement("pre"); pre.id = "pdr-probe"; pre.textContent = JSON.stringify(out);
    document.body.appendChild(pre);
  });
}, 1000); });
</script>"""


def _chromium(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, HOME=os.environ.get("HOME", "/tmp"))
    return subprocess.run([CHROMIUM, *FLAGS, *args], capture_output=True, text=True, timeout=timeout, env=env)


def probe_page(page: Path, sort_column: str | None = None, window: tuple[int, int] = (1300, 1800)) -> dict:
    """Open a copy of ``page`` with the probe (module notes); the probe's JSON. ``sort_column``: the header of an
    index table to click twice (ascending, then descending), its values recorded under ``sorted``."""
    page = Path(page)
    text = page.read_text(encoding="utf-8")
    hook = _HOOK + (f"<script>window.__pdrSortColumn = {json.dumps(sort_column)};</script>" if sort_column else "")
    assert "<head>" in text and "</body>" in text, "not an HTML page"
    copy = page.with_name(page.stem + ".probe.html")
    copy.write_text(text.replace("<head>", "<head>\n" + hook, 1).replace("</body>", _PROBE + "\n</body>", 1), encoding="utf-8")
    try:
        res = _chromium([f"--window-size={window[0]},{window[1]}", "--dump-dom", copy.resolve().as_uri()])
    finally:
        copy.unlink()
    m = re.search(r'<pre id="pdr-probe">(.*?)</pre>', res.stdout, re.S)
    assert m, f"the probe wrote nothing (chromium exit {res.returncode}): {res.stderr[-2000:]}"
    import html

    return json.loads(html.unescape(m.group(1)))


def screenshot(page: Path, png: Path, window: tuple[int, int] = (1300, 1800)) -> Path:
    """A screenshot of ``page`` (the page itself, unchanged) at ``window`` pixels into ``png``."""
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    res = _chromium([f"--window-size={window[0]},{window[1]}", f"--screenshot={png.resolve()}", Path(page).resolve().as_uri()])
    assert png.is_file(), f"no screenshot (chromium exit {res.returncode}): {res.stderr[-2000:]}"
    return png
