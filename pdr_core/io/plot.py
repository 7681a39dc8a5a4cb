"""The PNG plot of a run: the horizontal trajectory (against the reference when present) and the speed over time
(matplotlib, the ``plot`` extra)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.sequence import atomic_output


def write_plot(path: "str | os.PathLike[str]", res, seq, baselines: dict | None = None) -> Path:
    """PNG: horizontal trajectory (against the reference when present) and speed over time."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError(None, "--plot needs matplotlib (pip install 'pdr[plot]')") from None
    from pdr_core.evaluation.reference import gt_on_clock, velocity_w

    t = res.t_s
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    if seq.gt is not None and not seq.gt.is_dense:  # the waypoints as they are (their frame may differ by a yaw)
        w = seq.gt.p_m[seq.gt.valid]
        ax1.plot(w[:, 0], w[:, 1], "ks--", lw=0.6, ms=4, label=f"{seq.gt.kind} (reference frame)")
    elif seq.gt is not None:
        p_ref, _, ok = gt_on_clock(seq.gt, t, orientations=False)
        ax1.plot(p_ref[:, 0], p_ref[:, 1], "k-", lw=1.5, label="reference")
        v_ref, okv = velocity_w(seq.gt, t)
        ax2.plot(t - t[0], np.where(okv, np.hypot(v_ref[:, 0], v_ref[:, 1]), np.nan), "k-", lw=1, label="reference")
    ax1.plot(res.est["p_w"][:, 0], res.est["p_w"][:, 1], "C0-", lw=1.2, label="IEKF")
    ax1.plot(res.est["p_inter_w"][:, 0], res.est["p_inter_w"][:, 1], "C1--", lw=0.8, label="Inter")
    for i, (name, p) in enumerate((baselines or {}).items()):
        ax1.plot(p[:, 0], p[:, 1], f"C{i + 2}:", lw=0.8, label=name)
    ax1.plot(res.est["p_w"][0, 0], res.est["p_w"][0, 1], "ko", ms=5)
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.legend(loc="best", fontsize=8)
    title = res.name
    if res.metrics and np.isfinite(res.metrics.get("ate", np.nan)):
        title += f"   ATE {res.metrics['ate']:.2f} m, RTE {res.metrics['rte']:.2f} m"
    ax1.set_title(title, fontsize=10)
    v = res.est["v_w"]
    ax2.plot(t - t[0], np.hypot(v[:, 0], v[:, 1]), "C0-", lw=1, label="IEKF horizontal speed")
    if res.adapter.get("model_mode", "paper") == "paper":  # the body frame is the paper mode's (unused in velocity mode)
        ax2.plot(t - t[0], res.est["v_body"][:, 0], "C0:", lw=0.8, label="body forward velocity")
    ax2.set_xlabel("time since start (s)")
    ax2.set_ylabel("speed (m/s)")
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)
