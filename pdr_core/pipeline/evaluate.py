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
    """Positions of the baselines from the reference initial state, for ``seq.t_s[init.index:]``; step-and-heading
    PDR is NaN (its metrics n/a) on a recording without the phone's own orientation, which it needs."""
    from pdr_core.evaluation.baselines import double_integration, standing_still, step_heading_pdr

    still = standing_still(seq, init)
    pdr = step_heading_pdr(seq, init) if seq.q_device_wxyz is not None else np.full_like(still, np.nan)
    return {"still": still, "pdr": pdr, "ndi": double_integration(seq, init)}


def evaluate_sequences(
    seqs: list[Sequence],
    adapter,
    cfg: FilterConfig,
    methods: Iterable[str] = METHODS,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> list[dict]:
    """One row per (recording, method): name, dataset, placement, method and the metrics of
    :func:`pdr_core.evaluation.metrics.evaluate`. Recordings without a reference are skipped by the caller."""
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
        if {"still", "pdr", "ndi"} & set(methods):
            t = seq.t_s[init.index :]
            for m, p in baseline_positions(seq, init).items():
                if m in methods:
                    per[m] = eval_metrics(t, p, seq.gt)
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
