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
import json
from typing import Callable, Iterable

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.evaluation.metrics import evaluate as eval_metrics
from pdr_core.pipeline.run import DEFAULT_BATCH, run_sequences
from pdr_core.io.sequence import Sequence

METHODS = ("iekf", "inter", "still", "pdr", "ndi")
METHOD_LABELS = {"iekf": "IEKF", "inter": "Inter", "still": "standing still", "pdr": "PDR", "ndi": "double integration"}
METRIC_KEYS = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err")
WP_KEYS = ("wp_rmse_aligned", "wp_rmse_abs", "dist_err", "seg_vel_rmse")
WP_LABELS = {"wp_rmse_aligned": "wp RMSE al. (m)", "wp_rmse_abs": "wp RMSE abs (m)", "dist_err": "|dist err|", "seg_vel_rmse": "seg vel RMSE (m/s)"}
WP_P75_LABELS = {"wp_p75_aligned": "p75 al. (m)", "wp_p75_abs": "p75 abs (m)"}
METRIC_LABELS = {
    "ate": "ATE (m)",
    "rte": "RTE (m)",
    "ate_aligned": "ATE al. (m)",
    "rte_aligned": "RTE al. (m)",
    "rte_10s": "RTE 10s (m)",
    "vel_rmse": "vel RMSE (m/s)",
    "dist_err": "|dist err|",
}


def baseline_positions(seq: Sequence, init, pdr_step_length: float | None = None) -> dict[str, np.ndarray]:
    """Positions of the baselines from the reference initial state, for ``seq.t_s[init.index:]``; on a sparse
    reference standing still at the first waypoint and PDR through it with the phone's heading (``pdr_step_length``:
    the Weinberg constant, default the generic one), NaN where a baseline cannot run (no phone orientation)."""
    from pdr_core.evaluation.baselines import WEINBERG_K, double_integration, standing_still, standing_still_waypoints, step_heading_pdr, step_heading_pdr_waypoints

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
    return {"still": standing_still(seq, init), "pdr": step_heading_pdr(seq, init), "ndi": double_integration(seq, init)}


def evaluate_sequences(
    seqs: list[Sequence],
    adapter,
    cfg: FilterConfig,
    methods: Iterable[str] = METHODS,
    progress: Callable[[Iterable], Iterable] | None = None,
    pdr_step_length: float | None = None,
    batch_size: int = DEFAULT_BATCH,
) -> list[dict]:
    """One row per (recording, method): name, dataset, placement, reference kind (``gt_kind``), method and the
    metrics of :func:`pdr_core.evaluation.metrics.evaluate` (on a sparse reference: those at its positions, with
    the per-waypoint errors ``err_aligned_m``, ``err_abs_m`` for the dataset percentiles). Recordings without a
    reference are skipped by the caller. ``pdr_step_length``: PDR's Weinberg constant on sparse references.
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
            from pdr_core.pipeline.init import initial_state

            init = initial_state(seq, "gt")
        if {"still", "pdr", "ndi"} & set(methods):
            t = seq.t_s[init.index :]
            for m, p in baseline_positions(seq, init, pdr_step_length).items():
                if m in methods:
                    per[m] = eval_metrics(t, p, seq.gt)
        sparse = base["gt_kind"] not in ("", "dense")
        for m in methods:
            got = per.get(m, {})
            row = {**base, "method": m, **{k: float(got.get(k, np.nan)) for k in METRIC_KEYS}}
            if sparse:
                row.update({k: float(got.get(k, np.nan)) for k in WP_KEYS})
                row.update({k: list(got.get(k, [])) for k in ("err_aligned_m", "err_abs_m")})
            row["status"] = run.status if (run is not None and m in ("iekf", "inter")) else "ok"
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
            avg = {by: g, "method": m, "n": len(sel), "gt_kind": sel[0].get("gt_kind", "dense") or "dense"}
            keys = WP_KEYS if avg["gt_kind"] != "dense" else METRIC_KEYS
            for k in keys:
                v = np.array([abs(r[k]) if k == "dist_err" else r[k] for r in sel], dtype=float)
                avg[k] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
            if avg["gt_kind"] != "dense":
                from pdr_core.evaluation.metrics import WP_PERCENTILE

                for key, name in (("err_aligned_m", "wp_p75_aligned"), ("err_abs_m", "wp_p75_abs")):
                    errs = np.concatenate([np.asarray(r.get(key, []), dtype=float) for r in sel] or [np.zeros(0)])
                    errs = errs[np.isfinite(errs)]
                    avg[name] = float(np.percentile(errs, WP_PERCENTILE)) if len(errs) else float("nan")
            out.append(avg)
    return out


def _fmt(v: float, k: str) -> str:
    if not np.isfinite(v):
        return "n/a"
    if k == "dist_err":
        return f"{100 * abs(v):.0f}%"
    return f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}"


def markdown_table(rows: list[dict], key_cols: list[str], labels: dict[str, str] = METRIC_LABELS) -> str:
    keys_m = list(labels)
    head = [*key_cols, *(labels[k] for k in keys_m)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(key_cols) + "---:|" * len(keys_m)]
    for r in rows:
        keys = [METHOD_LABELS.get(r[c], r[c]) if c == "method" else str(r[c]) for c in key_cols]
        lines.append("| " + " | ".join(keys + [_fmt(r.get(k, float("nan")), k) for k in keys_m]) + " |")
    return "\n".join(lines)


def _is_sparse(r: dict) -> bool:
    return r.get("gt_kind", "dense") not in ("", "dense")


def format_report(rows: list[dict], fmt: str = "markdown") -> str:
    """The per-recording table and the averages per dataset, as Markdown, CSV or JSON."""
    avg = averages(rows)
    if fmt == "json":
        return json.dumps({"recordings": rows, "averages": avg}, indent=1, default=float)
    wp_avg = [a for a in avg if _is_sparse(a)]
    avg = [a for a in avg if not _is_sparse(a)]
    if fmt == "csv":
        buf = io.StringIO()
        cols = ["recording", "dataset", "placement", "gt_kind", "method", *METRIC_KEYS, *(k for k in WP_KEYS if k not in METRIC_KEYS), *WP_P75_LABELS, "status"]
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
        for a in avg + wp_avg:
            w.writerow({"recording": f"mean ({a['n']})", **{k: v for k, v in a.items() if k != "n"}})
        return buf.getvalue()
    dense_rows = [r for r in rows if not _is_sparse(r)]
    wp_rows = [r for r in rows if _is_sparse(r)]
    parts = []
    if dense_rows or not wp_rows:
        per = markdown_table(dense_rows, ["recording", "method"])
        mean = markdown_table([{**a, "dataset": f"{a['dataset']} ({a['n']})"} for a in avg], ["dataset", "method"])
        parts.append(f"### Per recording\n\n{per}\n\n### Mean per dataset\n\n{mean}\n")
    if wp_rows:
        per = markdown_table(wp_rows, ["recording", "method"], WP_LABELS)
        mean = markdown_table([{**a, "dataset": f"{a['dataset']} ({a['n']})"} for a in wp_avg], ["dataset", "method"], {**WP_LABELS, **WP_P75_LABELS})
        parts.append(f"### Per recording, at the waypoints\n\n{per}\n\n### Mean per dataset, at the waypoints\n\n{mean}\n")
    return "\n".join(parts)
