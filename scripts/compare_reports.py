"""One row per recording from several ``pdr-eval --format json`` reports: ATE (m) and |distance error| of each.

    python scripts/compare_reports.py LABEL=REPORT.json [LABEL=REPORT.json ...]

The baselines (standing still, PDR, double integration) are taken from the first report.
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main(args: list[str]) -> None:
    reports = [(a.split("=", 1)[0], json.load(open(a.split("=", 1)[1]))) for a in args]
    first = reports[0][1]["recordings"]
    names = list(dict.fromkeys(r["recording"] for r in first))
    get = lambda rows, n, m, k: next(r[k] for r in rows if r["recording"] == n and r["method"] == m)  # noqa: E731
    head = ["recording"] + [f"IEKF {lab}" for lab, _ in reports] + ["standing still", "PDR", "double integration"]
    print("ATE (m), and |distance error| in brackets\n")
    print("| " + " | ".join(head) + " |")
    print("|---|" + "---:|" * (len(head) - 1))
    for n in names:
        cells = [n]
        for _, rep in reports:
            rows = rep["recordings"]
            cells.append(f"{get(rows, n, 'iekf', 'ate'):.2f} ({100 * abs(get(rows, n, 'iekf', 'dist_err')):.0f}%)")
        for m in ("still", "pdr", "ndi"):
            v = get(first, n, m, "ate")
            cells.append(f"{v:.2f}" if v < 100 else f"{v:.0f}")
        print("| " + " | ".join(cells) + " |")
    wins = {lab: int(sum(get(rep["recordings"], n, "iekf", "ate") < get(first, n, "still", "ate") for n in names)) for lab, rep in reports}
    ratio = {lab: np.array([get(first, n, "ndi", "ate") / get(rep["recordings"], n, "iekf", "ate") for n in names]) for lab, rep in reports}
    print()
    for lab in wins:
        r = ratio[lab]
        print(f"- IEKF {lab}: lower ATE than standing still on {wins[lab]} of {len(names)}; double integration's ATE is {np.median(r):.0f}x the filter's (median; smallest {r.min():.1f}x, {names[int(np.argmin(r))]})")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
