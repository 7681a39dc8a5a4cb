"""The PNG plot of a run: the horizontal trajectory (against the reference when present) and the speed over time,
smoothed over a stride like the HTML report's (:mod:`pdr_core.io.display`; matplotlib, the ``plot`` extra)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pdr_core.about import install_hint
from pdr_core.errors import InputError
from pdr_core.io.sequence import atomic_output
from pdr_core.evaluation.reference import gt_on_clock
from pdr_core.io.display import SPEED_WINDOW_S, centred_mean, reference_display, speed_h, window_samples


def write_plot(path: "str | os.PathLike[str]", res, seq, baselines: dict | None = None) -> Path:
    """PNG: horizontal trajectory (against the reference when present) and speed over time.

    The speeds are the centred moving averages of :mod:`pdr_core.io.display` (over
    :data:`~pdr_core.io.display.SPEED_WINDOW_S`): ``res.est["speed_smooth"]`` and ``["v_fw_smooth"]`` when given
    (:class:`pdr_core.io.sinks.PlotSink` smooths at the full rate before decimating), else computed here from
    ``v_w`` and ``v_body``, which must then be every sample of the run.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError(None, f"--plot needs matplotlib ({install_hint('plot')})") from None

    t = res.t_s
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    if seq.gt is not None and not seq.gt.is_dense:  # the waypoints as they are (their frame may differ by a yaw)
        w = seq.gt.p_m[seq.gt.valid]
        ax1.plot(w[:, 0], w[:, 1], "ks--", lw=0.6, ms=4, label=f"{seq.gt.kind} (reference frame)")
    elif seq.gt is not None:
        p_ref, _, ok = gt_on_clock(seq.gt, t, orientations=False)
        ax1.plot(p_ref[:, 0], p_ref[:, 1], "k-", lw=1.5, label="reference")
        ref = reference_display(seq.gt, t[0])
        ax2.plot(ref["t"], ref["speed"], "k-", lw=1, label="reference")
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
    speed, v_fw = res.est.get("speed_smooth"), res.est.get("v_fw_smooth")
    if speed is None or v_fw is None:  # the whole run at its own rate: smoothed here
        n_win = window_samples(1.0 / np.median(np.diff(t))) if len(t) > 1 else 1
        speed, v_fw = centred_mean(speed_h(res.est["v_w"]), n_win), centred_mean(res.est["v_body"][:, 0], n_win)
    ax2.plot(t - t[0], speed, "C0-", lw=1.2, label="IEKF horizontal speed")
    if res.adapter.get("model_mode", "paper") == "paper":  # the body frame is the paper mode's (unused in velocity mode)
        ax2.plot(t - t[0], v_fw, "C0:", lw=0.8, label="body forward velocity")
    ax2.set_xlabel("time since start (s)")
    ax2.set_ylabel(f"speed (m/s), mean over {SPEED_WINDOW_S:g} s")
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)
