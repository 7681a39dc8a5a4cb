"""Library entry point of ``pdr-eval``: every method on every recording, one table.

Methods: the filter's two position estimates ("IEKF" = the state p, "Inter" = the integral of v), standing still
at the start, naive double integration (NDI) and step-and-heading PDR. All start at the reference initial state
(``docs/method.md``), so every method is compared from the same pose.
"""

from __future__ import annotations

import csv
import io
import json
from typing import Callable, Iterable

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.evaluation.metrics import evaluate as eval_metrics
from pdr_core.pipeline.run import run_sequences
from pdr_core.io.sequence import Sequence

METHODS = ("iekf", "inter", "still", "pdr", "ndi")
METHOD_LABELS = {"iekf": "IEKF", "inter": "Inter", "still": "standing still", "pdr": "PDR", "ndi": "double integration"}
METRIC_KEYS = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err")
METRIC_LABELS = {
    "ate": "ATE (m)",
    "rte": "RTE (m)",
    "ate_aligned": "ATE al. (m)",
    "rte_aligned": "RTE al. (m)",
    "rte_10s": "RTE 10s (m)",
    "vel_rmse": "vel RMSE (m/s)",
    "dist_err": "|dist err|",
}


def baseline_positions(seq: Sequence, init) -> dict[str, np.ndarray]:
    """Positions of the baselines from the reference initial state, for ``seq.t_s[init.index:]``."""
    from pdr_core.evaluation.baselines import double_integration, standing_still, step_heading_pdr

    return {"still": standing_still(seq, init), "pdr": step_heading_pdr(seq, init), "ndi": double_integration(seq, init)}


def evaluate_sequences(
    seqs: list[Sequence],
    adapter,
    cfg: FilterConfig,
    methods: Iterable[str] = METHODS,
    progress: Callable[[Iterable], Iterable] | None = None,
    on_recording: Callable | None = None,
) -> list[dict]:
    """One row per (recording, method): name, dataset, placement, method and the metrics of
    :func:`pdr_core.evaluation.metrics.evaluate`. Recordings without a reference are skipped by the caller.

    ``on_recording(seq, run, per, positions)``, when given, is called for each recording with its run (a
    :class:`~pdr_core.pipeline.run.RunResult`, None without ``iekf``), the metrics per method and the baselines'
    positions (``{method: (N, 3)}`` on ``seq.t_s[run.init.index:]``): :class:`EvalReport` writes its page."""
    methods = list(methods)
    rows: list[dict] = []
    runs = run_sequences(seqs, adapter, cfg, init_mode="gt", evaluate=True, progress=progress) if {"iekf", "inter"} & set(methods) else [None] * len(seqs)
    for seq, run in zip(seqs, runs):
        base = {
            "recording": seq.name,
            "dataset": str(seq.attrs.get("source_format", "")),
            "placement": str(seq.attrs.get("placement", "")),
        }
        per: dict[str, dict] = {}
        if run is not None:
            per["iekf"] = run.metrics or {}
            per["inter"] = run.metrics_inter or {}
            init = run.init
        else:
            from pdr_core.pipeline.init import initial_state

            init = initial_state(seq, "gt")
        positions: dict[str, np.ndarray] = {}
        if {"still", "pdr", "ndi"} & set(methods):
            t = seq.t_s[init.index :]
            for m, p in baseline_positions(seq, init).items():
                if m in methods:
                    per[m] = eval_metrics(t, p, seq.gt)
                    positions[m] = p
        if on_recording is not None:
            on_recording(seq, run, per, positions)
        for m in methods:
            rows.append({**base, "method": m, **{k: float(per.get(m, {}).get(k, np.nan)) for k in METRIC_KEYS}, "status": run.status if (run is not None and m in ("iekf", "inter")) else "ok"})
    return rows


def averages(rows: list[dict], by: str = "dataset") -> list[dict]:
    """Mean of each metric (|dist err| as a mean absolute value) per (group, method)."""
    out = []
    groups = sorted({r[by] for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for g in groups:
        for m in methods:
            sel = [r for r in rows if r[by] == g and r["method"] == m]
            if not sel:
                continue
            avg = {by: g, "method": m, "n": len(sel)}
            for k in METRIC_KEYS:
                v = np.array([abs(r[k]) if k == "dist_err" else r[k] for r in sel], dtype=float)
                avg[k] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
            out.append(avg)
    return out


def _fmt(v: float, k: str) -> str:
    if not np.isfinite(v):
        return "n/a"
    if k == "dist_err":
        return f"{100 * abs(v):.0f}%"
    return f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}"


def markdown_table(rows: list[dict], key_cols: list[str]) -> str:
    head = [*key_cols, *(METRIC_LABELS[k] for k in METRIC_KEYS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(key_cols) + "---:|" * len(METRIC_KEYS)]
    for r in rows:
        keys = [METHOD_LABELS.get(r[c], r[c]) if c == "method" else str(r[c]) for c in key_cols]
        lines.append("| " + " | ".join(keys + [_fmt(r[k], k) for k in METRIC_KEYS]) + " |")
    return "\n".join(lines)


def format_report(rows: list[dict], fmt: str = "markdown") -> str:
    """The per-recording table and the averages per dataset, as Markdown, CSV or JSON."""
    avg = averages(rows)
    if fmt == "json":
        return json.dumps({"recordings": rows, "averages": avg}, indent=1, default=float)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["recording", "dataset", "placement", "method", *METRIC_KEYS, "status"], extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
        for a in avg:
            w.writerow({"recording": f"mean ({a['n']})", "dataset": a["dataset"], "method": a["method"], **{k: a[k] for k in METRIC_KEYS}})
        return buf.getvalue()
    per = markdown_table(rows, ["recording", "method"])
    mean = markdown_table([{**a, "dataset": f"{a['dataset']} ({a['n']})"} for a in avg], ["dataset", "method"])
    return f"### Per recording\n\n{per}\n\n### Mean per dataset\n\n{mean}\n"


# --- the HTML report of an evaluation (pdr-eval --report DIR) ------------------------------------------------

INDEX_METRICS = {"iekf": METRIC_KEYS, "inter": ("ate",), "still": ("ate",), "pdr": ("ate",), "ndi": ("ate",)}


def _page_name(name: str, used: set[str]) -> str:
    """A file name for a recording's page: its name with unsafe characters replaced, unique in ``used``."""
    import re

    base = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "recording"
    page, k = f"{base}.html", 2
    while page in used or page == "index.html":
        page, k = f"{base}-{k}.html", k + 1
    used.add(page)
    return page


class EvalReport:
    """``pdr-eval --report DIR``: one page per recording (:class:`pdr_core.io.report.ReportSink`, Plotly's script
    shared beside them) as the evaluation goes (pass it as ``on_recording`` to :func:`evaluate_sequences`), then
    :meth:`write_index`, the index page. :meth:`check` first: an existing page is kept unless ``force``."""

    def __init__(self, out_dir, force: bool = False) -> None:
        from pathlib import Path

        from pdr_core.io.report import require_plotly

        require_plotly()
        self.out_dir = Path(out_dir)
        self.force = force
        self._used: set[str] = set()
        self._planned: dict[int, str] = {}
        self.pages: list[dict] = []  # per recording in order: recording, page, status, duration_s

    def check(self, seqs: list[Sequence]) -> None:
        """Plan each recording's page; :class:`InputError` when a page or the index exists (unless ``force``)."""
        from pdr_core.errors import InputError

        for s in seqs:
            self._planned[id(s)] = _page_name(s.name, self._used)
        if not self.force:
            for name in ["index.html", *self._planned.values()]:
                if (self.out_dir / name).exists():
                    raise InputError(self.out_dir / name, "exists (use --force to overwrite)")

    def __call__(self, seq: Sequence, run, per: dict, positions: dict) -> None:
        from pdr_core.io.report import ReportSink
        from pdr_core.io.sinks import feed

        page = self._planned.get(id(seq)) or _page_name(seq.name, self._used)
        if run is None:  # no filter run (methods without iekf): no page
            self.pages.append({"recording": seq.name, "page": None, "status": "", "duration_s": float("nan")})
            return
        t = seq.t_s[run.init.index :]
        sink = ReportSink(
            self.out_dir / page, gt=seq.gt, attrs=seq.attrs, notes=[r.describe() for r in seq.repairs], plotlyjs="directory",
            baselines={METHOD_LABELS[m]: per[m] for m in ("still", "pdr", "ndi") if m in per},
            baseline_tracks={METHOD_LABELS[m]: (t, p) for m, p in positions.items()},
        )
        feed(run, [sink])
        self.pages.append({"recording": seq.name, "page": page, "status": run.status, "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0})

    def write_index(self, rows: list[dict]):
        """The index page, ``DIR/index.html``: a row per recording (its metrics, a link to its page) and the means
        per dataset, from :func:`evaluate_sequences`' rows."""
        from pdr_core.io.report import write_index

        per_rec: list[dict] = []
        n_methods = len(dict.fromkeys(r["method"] for r in rows))
        for i, r in enumerate(rows):  # each recording's rows follow each other (one per method), in the pages' order
            if i % n_methods == 0:
                per_rec.append({"recording": r["recording"], "dataset": r["dataset"], "placement": r["placement"]})
            cur = per_rec[-1]
            for k in INDEX_METRICS.get(r["method"], ()):
                cur[f"{r['method']}:{k}"] = r[k]
            if r["method"] == "iekf":
                cur["status"] = r["status"]
        for cur, pg in zip(per_rec, self.pages):
            cur["page"], cur["duration_s"] = pg["page"], pg["duration_s"]
        metric_cols = [(f"{m}:{k}", f"{METHOD_LABELS[m]} {METRIC_LABELS[k]}") for m, ks in INDEX_METRICS.items() for k in ks]
        cols = [("recording", "recording"), ("dataset", "dataset"), ("placement", "placement"), ("duration_s", "duration (s)"), ("status", "status"), *metric_cols]
        means = []
        for a in averages(rows):
            row = next((x for x in means if x["dataset"] == a["dataset"]), None)
            if row is None:
                row = {"dataset": a["dataset"], "n": a["n"]}
                means.append(row)
            for k in INDEX_METRICS.get(a["method"], ()):
                row[f"{a['method']}:{k}"] = a[k]
        return write_index(self.out_dir / "index.html", per_rec, means, cols, [("dataset", "dataset"), ("n", "recordings"), *metric_cols])

