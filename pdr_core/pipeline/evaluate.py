"""Library entry point of ``pdr-eval``: every method on every recording, one table.

Methods: the filter's two position estimates ("IEKF" = the state p, "Inter" = the integral of v), standing still
at the start, naive double integration (NDI) and step-and-heading PDR. All start at the reference initial state
(``docs/method.md``), so every method is compared from the same pose.

Recordings with a sparse reference (waypoints, landmarks, GPS fixes) get the metrics at the reference's positions
(``docs/metrics.md``): the filter starts at the reference's position at its first sample with the phone's
orientation, standing still stands at the first waypoint, PDR takes the phone's own heading and a step length
constant (``pdr_step_length``; fit it on training recordings only with
:func:`pdr_core.evaluation.baselines.fit_step_length`).
"""

from __future__ import annotations

import csv
import io
from typing import Callable, Iterable

import numpy as np

from pdr_core.config import FilterConfig
import pdr_core.strict_json as strict_json
from pdr_core.evaluation.metrics import evaluate as eval_metrics, format_metric, metric_label, METRIC_LABELS, points_word, WP_LABELS, WP_P75_LABELS, WP_PERCENTILE
from pdr_core.pipeline.run import DEFAULT_BATCH, run_sequences
from pdr_core.io.sequence import Sequence
from pdr_core.errors import InputError
from pdr_core.evaluation.baselines import WEINBERG_K, double_integration, standing_still, standing_still_waypoints, step_heading_pdr, step_heading_pdr_waypoints
from pdr_core.io.report import ReportSink, require_plotly, write_index
from pdr_core.io.sinks import feed
from pdr_core.pipeline.init import initial_state

METHODS = ("iekf", "inter", "still", "pdr", "ndi")
METHOD_LABELS = {"iekf": "IEKF", "inter": "Inter", "still": "standing still", "pdr": "PDR", "ndi": "double integration"}
METRIC_KEYS = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err")
WP_KEYS = ("wp_rmse_aligned", "wp_rmse_abs", "dist_err", "seg_vel_rmse")


def baseline_positions(seq: Sequence, init, pdr_step_length: float | None = None) -> dict[str, np.ndarray]:
    """Positions of the baselines from the reference initial state, for ``seq.t_s[init.index:]``; on a sparse
    reference standing still at the first waypoint and PDR through it with the phone's heading (``pdr_step_length``:
    the Weinberg constant, default the generic one), NaN where a baseline cannot run (no phone orientation)."""

    if seq.gt is not None and not seq.gt.is_dense:
        t = seq.t_s[init.index :]
        v = seq.gt.valid
        t_wp, p_wp = seq.gt.t_s[v], seq.gt.p_m[v]
        out = {"still": standing_still_waypoints(t, t_wp, p_wp), "ndi": double_integration(seq, init)}
        try:
            out["pdr"] = step_heading_pdr_waypoints(seq, t_wp, p_wp, WEINBERG_K if pdr_step_length is None else pdr_step_length)[init.index :]
        except ValueError:
            out["pdr"] = np.full((len(t), 3), np.nan)
        return out
    still = standing_still(seq, init)
    pdr = step_heading_pdr(seq, init) if seq.q_device_wxyz is not None else np.full_like(still, np.nan)
    return {"still": still, "pdr": pdr, "ndi": double_integration(seq, init)}


def evaluate_sequences(
    seqs: list[Sequence],
    adapter,
    cfg: FilterConfig,
    methods: Iterable[str] = METHODS,
    progress: Callable[[Iterable], Iterable] | None = None,
    pdr_step_length: float | None = None,
    on_recording: Callable | None = None,
    batch_size: int = DEFAULT_BATCH,
) -> list[dict]:
    """One row per (recording, method): name, dataset, placement, reference kind (``gt_kind``), method and the
    metrics of :func:`pdr_core.evaluation.metrics.evaluate` (on a sparse reference: those at its positions, with
    the per-waypoint errors ``err_aligned_m``, ``err_abs_m`` for the dataset percentiles). Recordings without a
    reference are skipped by the caller. ``pdr_step_length``: PDR's Weinberg constant on sparse references.

    ``on_recording(seq, run, per, positions)``, when given, is called for each recording with its run (a
    :class:`~pdr_core.pipeline.run.RunResult`, None without ``iekf``), the metrics per method and the baselines'
    positions (``{method: (N, 3)}`` on ``seq.t_s[run.init.index:]``): :class:`EvalReport` writes its page.
    ``batch_size``: recordings run in lockstep (:func:`pdr_core.pipeline.run.run_sequences`)."""
    methods = list(methods)
    rows: list[dict] = []
    runs = run_sequences(seqs, adapter, cfg, init_mode="gt", evaluate=True, batch_size=batch_size, progress=progress) if {"iekf", "inter"} & set(methods) else [None] * len(seqs)
    for seq, run in zip(seqs, runs):
        base = {
            "recording": seq.name,
            "dataset": str(seq.attrs.get("source_format", "")),
            "placement": str(seq.attrs.get("placement", "")),
            "gt_kind": seq.gt.kind if seq.gt is not None else "",
        }
        per: dict[str, dict] = {}
        if run is not None:
            per["iekf"] = run.metrics or {}
            per["inter"] = run.metrics_inter or {}
            init = run.init
        else:

            init = initial_state(seq, "gt")
        positions: dict[str, np.ndarray] = {}
        if {"still", "pdr", "ndi"} & set(methods):
            t = seq.t_s[init.index :]
            for m, p in baseline_positions(seq, init, pdr_step_length).items():
                if m in methods:
                    per[m] = eval_metrics(t, p, seq.gt)
                    positions[m] = p
        if on_recording is not None:
            on_recording(seq, run, per, positions)
        sparse = base["gt_kind"] not in ("", "dense")
        for m in methods:
            got = per.get(m, {})
            row = {**base, "method": m, **{k: float(got.get(k, np.nan)) for k in METRIC_KEYS}}
            if sparse:
                row.update({k: float(got.get(k, np.nan)) for k in WP_KEYS})
                row.update({k: list(got.get(k, [])) for k in ("err_aligned_m", "err_abs_m")})
            row["status"] = run.status if (run is not None and m in ("iekf", "inter")) else "ok"
            if run is not None and m in ("iekf", "inter"):
                row["gated_updates"] = int(run.n_gated)  # updates the gates refused (the yaw aiding's among them)
                row["quality"], row["quality_reasons"] = run.quality, "; ".join(run.quality_reasons)  # the run's verdict
            rows.append(row)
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
            avg = {by: g, "method": m, "gt_kind": sel[0].get("gt_kind", "dense") or "dense"}
            keys = WP_KEYS if avg["gt_kind"] != "dense" else METRIC_KEYS
            # a recording none of whose figures is finite (a run stopped at once, no reference in its span) is not
            # in the mean: it is counted apart so that "n" is the number the mean is over
            scored = [r for r in sel if any(np.isfinite(float(r.get(k, float("nan")))) for k in keys)]
            avg["n"], avg["n_unscored"] = len(scored), len(sel) - len(scored)
            for k in keys:
                v = np.array([r.get(k, float("nan")) for r in scored], dtype=float)
                v = np.abs(v) if k == "dist_err" else v
                avg[k] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
            if avg["gt_kind"] != "dense":

                for key, name in (("err_aligned_m", "wp_p75_aligned"), ("err_abs_m", "wp_p75_abs")):
                    errs = np.concatenate([np.asarray(r.get(key, []), dtype=float) for r in sel] or [np.zeros(0)])
                    errs = errs[np.isfinite(errs)]
                    avg[name] = float(np.percentile(errs, WP_PERCENTILE)) if len(errs) else float("nan")
            out.append(avg)
    return out


def markdown_table(rows: list[dict], key_cols: list[str], labels: dict[str, str] = METRIC_LABELS) -> str:
    keys_m = list(labels)
    head = [*key_cols, *(labels[k] for k in keys_m)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(key_cols) + "---:|" * len(keys_m)]
    for r in rows:
        keys = [METHOD_LABELS.get(r[c], r[c]) if c == "method" else str(r[c]) for c in key_cols]
        lines.append("| " + " | ".join(keys + [format_metric(r.get(k), k) for k in keys_m]) + " |")
    return "\n".join(lines)


def _is_sparse(r: dict) -> bool:
    return r.get("gt_kind", "dense") not in ("", "dense")


def _count_text(a: dict) -> str:
    """"12" or "12; 2 unscored": the recordings a mean is over, and those left out of it."""
    return f"{a['n']}; {a['n_unscored']} unscored" if a.get("n_unscored") else f"{a['n']}"


def _counted(a: dict) -> str:
    return f"{a['dataset']} ({_count_text(a)})"


HOW_TO_READ = (
    "How to read this: IEKF is the filter's position, Inter the integral of its velocity (a second estimate from the "
    "same run). ATE: the RMS of the horizontal position error over the run; RTE: the RMS error of the displacement "
    "over every 60 s (or 10 s) window; a 2-D fit first turns and moves the whole track onto the reference (least "
    "squares), as a yaw fit does about the first reference point. Distance error: the distance travelled against "
    "the reference's, in percent (a mean is of its absolute value). p75: the 75th percentile of the errors at the "
    "reference points of all recordings pooled (docs/metrics.md)."
)


def format_report(rows: list[dict], fmt: str = "markdown") -> str:
    """The per-recording table and the averages per dataset, as Markdown, CSV or JSON (strict: a missing figure
    is ``null``, never ``NaN``)."""
    avg = averages(rows)
    if fmt == "json":
        return strict_json.dumps({"recordings": rows, "averages": avg}, indent=1, default=float)
    wp_avg = [a for a in avg if _is_sparse(a)]
    avg = [a for a in avg if not _is_sparse(a)]
    if fmt == "csv":
        buf = io.StringIO()
        cols = ["recording", "dataset", "placement", "method", *METRIC_KEYS, *(k for k in WP_KEYS if k not in METRIC_KEYS), *WP_P75_LABELS, "status", "quality", "quality_reasons", "gt_kind"]
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
        for a in avg + wp_avg:
            w.writerow({"recording": f"mean ({_count_text(a)})", **{k: v for k, v in a.items() if k not in ("n", "n_unscored")}})
        return buf.getvalue()
    dense_rows = [r for r in rows if not _is_sparse(r)]
    wp_rows = [r for r in rows if _is_sparse(r)]
    parts = []
    if dense_rows or not wp_rows:
        per = markdown_table(dense_rows, ["recording", "method"])
        mean = markdown_table([{**a, "dataset": _counted(a)} for a in avg], ["dataset", "method"])
        parts.append(f"### Per recording\n\n{per}\n\n### Mean per dataset\n\n{mean}\n")
    if wp_rows:
        points = points_word({r["gt_kind"] for r in wp_rows})
        labels = {k: metric_label(k, points) for k in (*WP_LABELS, *WP_P75_LABELS)}
        per = markdown_table(wp_rows, ["recording", "method"], {k: labels[k] for k in WP_LABELS})
        mean = markdown_table([{**a, "dataset": _counted(a)} for a in wp_avg], ["dataset", "method"], labels)
        parts.append(f"### Per recording, at the {points}\n\n{per}\n\n### Mean per dataset, at the {points}\n\n{mean}\n")
    suspect = [r for r in rows if r["method"] == "iekf" and r.get("quality") == "suspect"]
    if suspect:
        lines = "\n".join(f"- {r['recording']}: {r.get('quality_reasons') or 'suspect'}" for r in suspect)
        parts.append(f"### Runs whose verdict is suspect ({len(suspect)} of {sum(r['method'] == 'iekf' for r in rows)})\n\n{lines}\n")
    parts.append(HOW_TO_READ + "\n")
    return "\n".join(parts)


# --- the HTML report of an evaluation (pdr-eval --report DIR) ------------------------------------------------

# the index's columns per method: the dense figures, and those at the waypoints for recordings that have them
INDEX_METRICS = {
    "iekf": (*METRIC_KEYS, "wp_rmse_aligned", "wp_rmse_abs", "seg_vel_rmse"),
    "inter": ("ate", "wp_rmse_aligned"),
    "still": ("ate", "wp_rmse_aligned"),
    "pdr": ("ate", "wp_rmse_aligned"),
    "ndi": ("ate",),
}
INDEX_LABELS = {**METRIC_LABELS, **WP_LABELS}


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
    shared beside them) as the evaluation goes (pass it as ``on_recording`` to :func:`evaluate_sequences`, in this
    process or on a cluster's worker: it pickles), then :meth:`write_index`, the index page. :meth:`check` first,
    in the command's process: it names the pages, and an existing page is kept unless ``force``. Recordings are
    known by their input path (``seq.attrs["_path"]``)."""

    def __init__(self, out_dir, force: bool = False) -> None:
        from pathlib import Path


        require_plotly()
        self.out_dir = Path(out_dir)
        self.force = force
        self._used: set[str] = set()
        self._planned: dict[str, str] = {}  # input path -> page file name
        self.pages: dict[str, dict] = {}  # input path -> recording, page, status, duration_s (the pages written)

    def check(self, recordings: "Iterable[tuple[object, str]]") -> None:
        """Name the page of each ``(input path, name)``; :class:`InputError` when a page or the index exists
        (unless ``force``)."""

        for key, name in recordings:
            self._planned[str(key)] = _page_name(name, self._used)
        if not self.force:
            for name in ["index.html", *self._planned.values()]:
                if (self.out_dir / name).exists():
                    raise InputError(self.out_dir / name, "exists (use --force to overwrite)")

    def page_paths(self) -> list:
        """The pages :meth:`check` named, as paths in the report folder."""
        return [self.out_dir / name for name in self._planned.values()]

    def moved(self, out_dir, where: Callable) -> "EvalReport":
        """A copy that writes into ``out_dir`` and knows the recordings by ``where(input path)`` (the paths as a
        cluster's workers see them, :meth:`pdr_core.pipeline.cluster.DaskExecutor.where`)."""
        import copy
        from pathlib import Path

        other = copy.copy(self)
        other.out_dir, other.pages = Path(out_dir), {}
        other._planned = {str(where(k)): v for k, v in self._planned.items()}
        return other

    def __call__(self, seq: Sequence, run, per: dict, positions: dict) -> None:

        key = str(seq.attrs.get("_path", seq.name))
        page = self._planned.get(key) or _page_name(seq.name, self._used)
        if run is None:  # no filter run (methods without iekf): no page
            self.pages[key] = {"recording": seq.name, "page": None, "status": "", "duration_s": float("nan")}
            return
        t = seq.t_s[run.init.index :]
        sink = ReportSink(
            self.out_dir / page, gt=seq.gt, attrs=seq.attrs, notes=[r.describe() for r in seq.repairs], plotlyjs="directory",
            baselines={METHOD_LABELS[m]: per[m] for m in ("still", "pdr", "ndi") if m in per},
            baseline_tracks={METHOD_LABELS[m]: (t, p) for m, p in positions.items()},
        )
        feed(run, [sink])
        self.pages[key] = {"recording": seq.name, "page": page, "status": run.status, "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0}

    def write_index(self, rows: list[dict], pages: "list[dict] | None" = None):
        """The index page, ``DIR/index.html``: a row per recording (its metrics, a link to its page) and the means
        per dataset, from :func:`evaluate_sequences`' rows; ``pages``: the pages of those recordings in the same
        order (default: those this object wrote, in the order written)."""

        per_rec: list[dict] = []
        n_methods = len(dict.fromkeys(r["method"] for r in rows))
        for i, r in enumerate(rows):  # each recording's rows follow each other (one per method), in the pages' order
            if i % n_methods == 0:
                per_rec.append({"recording": r["recording"], "dataset": r["dataset"], "placement": r["placement"]})
            cur = per_rec[-1]
            for k in INDEX_METRICS.get(r["method"], ()):
                cur[f"{r['method']}:{k}"] = r.get(k, float("nan"))
            if r["method"] == "iekf":
                cur["status"] = r["status"]
        for cur, pg in zip(per_rec, list(self.pages.values()) if pages is None else pages):
            cur["page"], cur["duration_s"] = pg["page"], pg["duration_s"]
        metric_cols = [(f"{m}:{k}", f"{METHOD_LABELS[m]} {INDEX_LABELS[k]}") for m, ks in INDEX_METRICS.items() for k in ks]
        cols = [("recording", "recording"), ("dataset", "dataset"), ("placement", "placement"), ("duration_s", "duration (s)"), ("status", "status"), *metric_cols]
        means = []
        for a in averages(rows):
            row = next((x for x in means if x["dataset"] == a["dataset"]), None)
            if row is None:
                row = {"dataset": a["dataset"], "n": a["n"]}
                means.append(row)
            for k in INDEX_METRICS.get(a["method"], ()):
                row[f"{a['method']}:{k}"] = a.get(k, float("nan"))
        return write_index(self.out_dir / "index.html", per_rec, means, cols, [("dataset", "dataset"), ("n", "recordings"), *metric_cols])

