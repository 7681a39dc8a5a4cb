"""Mean metrics per group of recordings from ``pdr-eval --format json`` reports, one column block per method.

    python scripts/group_table.py LABEL=REPORT.json [LABEL=REPORT.json ...] --group "NAME=GLOB" [--group ...]

The IEKF rows come from each report (labelled), the baselines (standing still, PDR, double integration) from the
first one. |distance error| is averaged as an absolute value.
"""

from __future__ import annotations

import argparse
import fnmatch
import json

import numpy as np

KEYS = (("ate", "ATE (m)"), ("rte", "RTE (m)"), ("rte_10s", "RTE 10 s (m)"), ("vel_rmse", "vel RMSE (m/s)"), ("dist_err", "|dist err|"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reports", nargs="+")
    ap.add_argument("--group", action="append", required=True)
    a = ap.parse_args()
    reports = [(r.split("=", 1)[0], json.load(open(r.split("=", 1)[1]))["recordings"]) for r in a.reports]
    groups = [g.split("=", 1) for g in a.group]
    methods = [(f"IEKF, {lab}", rows, "iekf") for lab, rows in reports]
    methods += [(lab, reports[0][1], m) for lab, m in (("standing still", "still"), ("PDR", "pdr"), ("double integration", "ndi"))]
    print("| group | method | " + " | ".join(k[1] for k in KEYS) + " |")
    print("|---|---|" + "---:|" * len(KEYS))
    for gname, pat in groups:
        for label, rows, m in methods:
            sel = [r for r in rows if r["method"] == m and any(fnmatch.fnmatch(r["recording"], p) for p in pat.split(","))]
            if not sel:
                continue
            cells = []
            for k, _ in KEYS:
                v = np.array([abs(r[k]) if k == "dist_err" else r[k] for r in sel], float)
                mean = float(np.nanmean(v))
                cells.append(f"{100 * mean:.0f}%" if k == "dist_err" else (f"{mean:.2f}" if mean < 100 else f"{mean:.0f}"))
            print(f"| {gname} ({len(sel)}) | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
