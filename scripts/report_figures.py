"""The figures behind docs/outputs.md, "The HTML report": what the speed smoother removes, and how far the
uncertainty the report draws (the invariant position error xi_p of P_diag) is from the position's own.

    python scripts/report_figures.py [examples/inria_Thibaud_Nexus5_NoDist_FrontPocket.h5]

1. The demo walk tracked by the shipped model: the gait band (0.6-3 Hz) of the horizontal speed, raw and smoothed
   (pdr_core.io.display), as a standard deviation; the swing's frequencies.
2. The paper mode with constant noise, run one sample at a time (pdr_core.filter.loop.StreamingFilter, which keeps
   the whole covariance P): every 5 s, the 1-sigma of xi_p (sqrt(P_xx + P_yy), what the report draws) against the
   first-order 1-sigma of the position, from A P A^T with A = [-skew(p_hat), 0, I] on (xi_R, xi_v, xi_p), on the
   demo walk and on a simulated 4-minute walk.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from pdr_core.pipeline.inputs import default_model, load_config
from pdr_core.config import ErrorState as E
from pdr_core.config import FilterConfig
from pdr_core.filter.iekf import make_state
from pdr_core.filter.lie import hat
from pdr_core.filter.loop import StreamingFilter
from pdr_core.io.display import centred_mean, speed_h, window_samples
from pdr_core.io.sequence import read_sequence
from pdr_core.model.adapter import load_adapter
from pdr_core.pipeline.init import initial_covariance, initial_state
from pdr_core.pipeline.run import run_sequences
from pdr_core.sim import SimConfig, simulate_walk


def _band_std(x: np.ndarray, rate_hz: float, lo: float = 0.6, hi: float = 3.0) -> float:
    f = np.fft.rfftfreq(len(x), 1 / rate_hz)
    X = np.fft.rfft(x - np.mean(x))
    X[(f < lo) | (f > hi)] = 0
    return float(np.std(np.fft.irfft(X, len(x))))


def speed_table(seq) -> None:
    adapter = load_adapter(default_model())
    r = run_sequences([seq], adapter, load_config(None, None, adapter.mode))[0]
    s = speed_h(r.est["v_w"])
    sm = centred_mean(s, window_samples(seq.rate_hz))
    f = np.fft.rfftfreq(len(s), 1 / seq.rate_hz)
    P = np.abs(np.fft.rfft(s - s.mean())) ** 2
    band = (f > 0.6) & (f < 3.0)
    peaks = f[band][np.argsort(P[band])[::-1][:2]]
    raw_b, sm_b = _band_std(s, seq.rate_hz), _band_std(sm, seq.rate_hz)
    print(f"| {seq.name} ({adapter.mode}) | {', '.join(f'{p:.2f}' for p in sorted(peaks))} | {raw_b:.3f} | {sm_b:.4f} | {raw_b / sm_b:.0f} |")


def sigma_rows(seq, every_s: float = 5.0, max_s: float | None = None) -> None:
    cfg = FilterConfig()
    ini = initial_state(seq, "gt")
    f = StreamingFilter(make_state(ini.R_wi[None], ini.v_w[None], ini.p_w[None], R_bi=ini.R_bi[None]), initial_covariance(cfg, ini)[None], cfg)
    n0 = np.asarray(cfg.N0)[None]
    stop = len(seq) if max_s is None else min(len(seq), ini.index + int(max_s * seq.rate_hz))
    worst = (0.0, None)
    for k in range(ini.index, stop):
        f.push(seq.t_s[k], seq.gyro_rad_s[k][None], seq.acc_lin_m_s2[k][None], n0)
        if (k - ini.index) % int(every_s * seq.rate_hz) == 0 and k > ini.index:
            P, p = f.P[0], f.state.p_w[0]
            A = np.zeros((3, 18))
            A[:, E.P] = np.eye(3)
            A[:, E.R] = -hat(p[None])[0]
            C = A @ P @ A.T
            s_xi, s_p = np.sqrt(P[E.P.start, E.P.start] + P[E.P.start + 1, E.P.start + 1]), np.sqrt(C[0, 0] + C[1, 1])
            ratio = max(s_xi / s_p, s_p / s_xi)
            if ratio > worst[0]:
                worst = (ratio, (seq.t_s[k] - seq.t_s[ini.index], np.hypot(*p[:2]), s_xi, s_p))
            print(f"| {seq.name} | {seq.t_s[k] - seq.t_s[ini.index]:.0f} | {np.hypot(*p[:2]):.2f} | {s_xi:.3f} | {s_p:.3f} | {np.degrees(np.sqrt(P[2, 2])):.1f} |")
    t, d, a, b = worst[1]
    print(f"\nlargest ratio on {seq.name}: {worst[0]:.2f} at {t:.0f} s ({d:.2f} m from the origin; xi_p {a:.3f} m, position {b:.3f} m)\n")


if __name__ == "__main__":
    demo = read_sequence(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "examples" / "inria_Thibaud_Nexus5_NoDist_FrontPocket.h5")
    print("| recording | swing peaks (Hz) | raw speed, gait band std (m/s) | smoothed | ratio |\n|---|---|---:|---:|---:|")
    speed_table(demo)
    sim, _ = simulate_walk(SimConfig(duration_s=240, placement="pocket", seed=3))
    sim.name = "sim pocket 240 s (seed 3)"
    print("\n| recording | t (s) | distance from origin (m) | 1-sigma xi_p (m) | 1-sigma position (m) | 1-sigma yaw (deg) |\n|---|---:|---:|---:|---:|---:|")
    for s in (demo, sim):
        sigma_rows(s)
