"""Fit the step measurement's Weinberg constant (``FilterConfig.step_weinberg_k``) on training recordings.

    python -m scripts.fit_step_length SEQ_GLOB... [--exclude-site SITE_ID ...]

For each recording, the step speed with K = 1 (:func:`pdr_core.model.steps.step_windows`) is integrated over
the walking updates and compared with the reference: a dense reference's path length over the same updates, or,
on waypoint walks, the straight distances between consecutive waypoints over the step distance between them.
K is the ratio of the pooled sums (it makes the pooled distance of the training recordings right). Prints K per
group (dataset / phone / carry) and pooled.

    python -m scripts.fit_step_length SEQ_GLOB... --walking [--k K]

What the walker's steps are, per group: over the intervals (the spans between consecutive waypoints, or 10 s of a
dense reference) where the reference moves at least 0.5 m/s and the steps show a walking rhythm for at least 95% of
the interval, the mean cadence, the mean Weinberg term ``(a_max - a_min)^(1/4)``, the reference's distance per step
and the K that would make the group's distance right; with ``--k``, the distance that K gives over the reference's.
"""

from __future__ import annotations

import argparse
import glob
from collections import defaultdict

import numpy as np

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import read_sequence
from pdr_core.model.steps import step_windows


def ref_and_step_m(seq, cfg, every: int = 20) -> tuple[float, float]:
    """(reference distance, step distance with K = 1) over the recording, metres."""
    ends = np.arange(every, len(seq), every)
    st = step_windows(seq.acc_m_s2, ends, seq.rate_hz, cfg)
    dt = every / seq.rate_hz
    sp = np.where(st.walking, st.speed_m_s, 0.0)
    g = seq.gt
    ok = g.valid
    if g.is_dense:
        px, py = (np.interp(seq.t_s[ends], g.t_s[ok], g.p_m[ok, j]) for j in (0, 1))
        step_len = np.hypot(np.diff(px), np.diff(py))
        w = st.walking[1:]
        return float(step_len[w].sum()), float((sp[1:] * dt)[w].sum())
    t_wp, p_wp = g.t_s[ok], g.p_m[ok]
    inside = (t_wp >= seq.t_s[ends[0]]) & (t_wp <= seq.t_s[ends[-1]])
    t_wp, p_wp = t_wp[inside], p_wp[inside]
    if len(t_wp) < 2:
        return 0.0, 0.0
    c = np.concatenate([[0.0], np.cumsum(sp * dt)])
    t_e = np.concatenate([[seq.t_s[ends[0]] - dt], seq.t_s[ends]])
    s_at = np.interp(t_wp, t_e, c)
    return float(np.hypot(*np.diff(p_wp[:, :2], axis=0).T).sum()), float(s_at[-1] - s_at[0])


WALK_SPEED_M_S = 0.5  # --walking: intervals where the reference moves at least this fast
WALK_FRACTION = 0.95  # and the steps show a walking rhythm for at least this part of the interval
DENSE_INTERVAL_S = 10.0  # --walking: the intervals of a dense reference


def walking_intervals(seq, cfg, every: int = 20) -> np.ndarray:
    """(M, 4) over the recording's intervals (the --walking notes) that qualify: reference distance (m), steps, sum of
    the steps' Weinberg terms, walking time (s)."""
    ends = np.arange(every, len(seq), every)
    if len(ends) < 2:
        return np.zeros((0, 4))
    st = step_windows(seq.acc_m_s2, ends, seq.rate_hz, cfg)
    dt = every / seq.rate_hz
    w = st.walking
    cad = np.where(w, st.cadence_hz, 0.0)
    quart = np.where(w, st.speed_m_s / np.where(w, st.cadence_hz, 1.0), 0.0)  # K = 1: the speed is cadence x term
    te = seq.t_s[ends]
    c = np.vstack([np.zeros((1, 3)), np.cumsum(np.stack([dt * cad, dt * cad * quart, dt * w], 1), axis=0)])
    t_c = np.concatenate([[te[0] - dt], te])
    g = seq.gt
    ok = g.valid
    if g.is_dense:
        px, py = (np.interp(te, g.t_s[ok], g.p_m[ok, j]) for j in (0, 1))
        path = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
        t_b = np.arange(te[0], te[-1], DENSE_INTERVAL_S)
        d = np.diff(np.interp(t_b, te, path))
    else:
        t_b, p_wp = g.t_s[ok], g.p_m[ok]
        inside = (t_b >= te[0]) & (t_b <= te[-1])
        t_b, p_wp = t_b[inside], p_wp[inside]
        d = np.hypot(*np.diff(p_wp[:, :2], axis=0).T)
    if len(t_b) < 2:
        return np.zeros((0, 4))
    f = np.diff(np.stack([np.interp(t_b, t_c, c[:, j]) for j in range(3)], 1), axis=0)
    span = np.diff(t_b)
    keep = (d >= WALK_SPEED_M_S * span) & (f[:, 2] >= WALK_FRACTION * span)
    return np.column_stack([d, f])[keep]


def print_walking(groups: dict, k: float | None) -> None:
    print(f"{'group':60s} {'intervals':>9s} {'cadence':>8s} {'term':>6s} {'m/step':>7s} {'K':>6s}" + ("  distance with --k" if k else ""))
    for name, rows in sorted(groups.items()):
        x = np.concatenate(rows) if rows else np.zeros((0, 4))
        if not len(x) or x[:, 1].sum() <= 0:
            continue
        d, n, q, tw = x.sum(axis=0)
        line = f"{name:60s} {len(x):9d} {n / tw:8.2f} {q / n:6.2f} {d / n:7.3f} {d / q:6.3f}"
        print(line + (f"  {k * q / d:.3f} of the reference's" if k else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("globs", nargs="+")
    ap.add_argument("--exclude-site", action="append", default=[])
    ap.add_argument("--walking", action="store_true", help="what the walker's steps are, per group (module notes)")
    ap.add_argument("--k", type=float, default=None, help="--walking: the distance this K gives, per group")
    a = ap.parse_args()
    walking: dict[str, list] = defaultdict(list)
    cfg = mode_defaults("velocity").replace(step_weinberg_k=1.0)
    groups: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for pat in a.globs:
        for p in sorted(glob.glob(pat)):
            s = read_sequence(p)
            if s.gt is None or s.acc_m_s2 is None or str(s.attrs.get("site", "")) in a.exclude_site:
                continue
            key = f"{s.attrs.get('source_format', '?')} / {s.attrs.get('device', s.attrs.get('phone', '?'))} / {s.attrs.get('placement', s.attrs.get('motion', ''))}"
            if a.walking:
                iv = walking_intervals(s, cfg)
                walking[key].append(iv)
                walking["pooled"].append(iv)
                continue
            r, e = ref_and_step_m(s, cfg)
            for k in (key, "pooled"):
                groups[k][0] += r
                groups[k][1] += e
    if a.walking:
        print_walking(walking, a.k)
        return
    for k, (r, e) in sorted(groups.items()):
        print(f"{k:60s} ref {r:9.1f} m  steps(K=1) {e:9.1f} m  K {r / e if e else float('nan'):.3f}")


if __name__ == "__main__":
    main()
