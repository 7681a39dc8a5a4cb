"""How much of the error at waypoints is the heading and how much the speed: the run, and two hybrids of it.

    python -m scripts.waypoint_error_split MODEL.onnx CONFIG.toml K SEQ.h5...

For each recording with waypoints, the fused run (``pdr_core.track``) and step-and-heading PDR (Weinberg constant
``K``) are read at the waypoints inside the recording, and each interval between two waypoints becomes a segment.
Two hybrids are built segment by segment and scored like the run (error at the waypoints after a yaw fit):

- "true lengths": each segment of the run's direction, the reference's length (what a right speed would give);
- "true headings": each segment of the run's length, the reference's direction (what a right heading would give).

Prints the mean over recordings of the three errors, for the run and for PDR. The reference's segments carry the
waypoints' own scatter (taps on a map), so both hybrids lie below what a perfect speed or heading would score.
"""

from __future__ import annotations

import sys

import numpy as np

import pdr_core
from pdr_core.evaluation.baselines import step_heading_pdr_waypoints
from pdr_core.evaluation.metrics import waypoint_metrics
from pdr_core.io.sequence import read_sequence


def _at(t_s: np.ndarray, p_m: np.ndarray, t_wp_s: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_wp_s, t_s, p_m[:, 0]), np.interp(t_wp_s, t_s, p_m[:, 1])], axis=1)


def _score(t_wp_s: np.ndarray, e_m: np.ndarray, w_m: np.ndarray) -> float:
    pad = lambda x: np.column_stack([x, np.zeros(len(x))])  # noqa: E731
    return float(waypoint_metrics(t_wp_s, pad(e_m), t_wp_s, pad(w_m))["wp_rmse_aligned"])


def split(t_wp_s: np.ndarray, e_m: np.ndarray, w_m: np.ndarray) -> tuple[float, float, float]:
    """(as run, true lengths, true headings) errors at the waypoints (m) of an estimate ``e_m`` (K, 2) read at the
    waypoints ``w_m`` (K, 2) of times ``t_wp_s``."""
    de, dw = np.diff(e_m, axis=0), np.diff(w_m, axis=0)
    le, lw = np.linalg.norm(de, axis=1), np.linalg.norm(dw, axis=1)
    ue, uw = de / np.maximum(le, 1e-9)[:, None], dw / np.maximum(lw, 1e-9)[:, None]
    lengths = np.vstack([e_m[:1], e_m[:1] + np.cumsum(ue * lw[:, None], axis=0)])
    headings = np.vstack([w_m[:1], w_m[:1] + np.cumsum(uw * le[:, None], axis=0)])
    return _score(t_wp_s, e_m, w_m), _score(t_wp_s, lengths, w_m), _score(t_wp_s, headings, w_m)


def main() -> None:
    if len(sys.argv) < 5:
        sys.exit(__doc__)
    model, config, k = sys.argv[1], sys.argv[2], float(sys.argv[3])
    rows: dict[str, list] = {"fused": [], "pdr": []}
    for path in sys.argv[4:]:
        seq = read_sequence(path)
        if seq.gt is None or seq.gt.is_dense:
            continue
        ok = seq.gt.valid
        t_wp, p_wp = seq.gt.t_s[ok], seq.gt.p_m[ok, :2]
        inside = (t_wp >= seq.t_s[0]) & (t_wp <= seq.t_s[-1])
        if inside.sum() < 3:
            continue
        t_wp, p_wp = t_wp[inside], p_wp[inside]
        run = pdr_core.track(path, model=model, config=config)
        rows["fused"].append(split(t_wp, _at(run.t_s, run.p_w, t_wp), p_wp))
        pdr = step_heading_pdr_waypoints(seq, seq.gt.t_s, seq.gt.p_m, k)
        rows["pdr"].append(split(t_wp, _at(seq.t_s, pdr, t_wp), p_wp))
    print("| run | recordings | as run | true lengths | true headings |")
    print("|---|---:|---:|---:|---:|")
    for name, v in rows.items():
        a = np.array(v).reshape(-1, 3)
        print(f"| {name} | {len(a)} | {a[:, 0].mean():.2f} | {a[:, 1].mean():.2f} | {a[:, 2].mean():.2f} |")


if __name__ == "__main__":
    main()
