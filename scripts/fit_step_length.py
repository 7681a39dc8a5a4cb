"""Fit the step measurement's Weinberg constant (``FilterConfig.step_weinberg_k``) on training recordings.

    python -m scripts.fit_step_length SEQ_GLOB... [--exclude-site SITE_ID ...]

For each recording, the step speed with K = 1 (:func:`pdr_core.model.steps.step_windows`) is integrated over
the walking updates and compared with the reference: a dense reference's path length over the same updates, or,
on waypoint walks, the straight distances between consecutive waypoints over the step distance between them.
K is the ratio of the pooled sums (it makes the pooled distance of the training recordings right). Prints K per
group (dataset / phone / carry) and pooled.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("globs", nargs="+")
    ap.add_argument("--exclude-site", action="append", default=[])
    a = ap.parse_args()
    cfg = mode_defaults("velocity").replace(step_weinberg_k=1.0)
    groups: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for pat in a.globs:
        for p in sorted(glob.glob(pat)):
            s = read_sequence(p)
            if s.gt is None or s.acc_m_s2 is None or str(s.attrs.get("site", "")) in a.exclude_site:
                continue
            r, e = ref_and_step_m(s, cfg)
            key = f"{s.attrs.get('source_format', '?')} / {s.attrs.get('device', s.attrs.get('phone', '?'))} / {s.attrs.get('placement', s.attrs.get('motion', ''))}"
            for k in (key, "pooled"):
                groups[k][0] += r
                groups[k][1] += e
    for k, (r, e) in sorted(groups.items()):
        print(f"{k:60s} ref {r:9.1f} m  steps(K=1) {e:9.1f} m  K {r / e if e else float('nan'):.3f}")


if __name__ == "__main__":
    main()
