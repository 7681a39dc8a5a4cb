"""Checks shared by the tests of the importers: clocks and frames from the gyro against the reference."""

from __future__ import annotations

import numpy as np

from pdr_core.filter.lie import quat_to_rot, so3_log


def gyro_vs_reference(seq, max_lag_s: float = 0.5, step_s: float = 0.01, smooth_s: float = 0.03) -> tuple[float, float]:
    """Correlation (peak of the normalised cross-correlation, three axes stacked) and lag (s, positive:
    the reference is late against the gyro) between the gyro, bias removed by median, and the reference's
    angular rate in the phone frame ``so3_log(R_k^T R_{k+1}) / dt`` on valid frame pairs. Both series are
    smoothed by a moving average of about ``smooth_s`` (it does not move the peak; mocap jitter needs it)."""
    g = seq.gt
    R = quat_to_rot(np.where(g.valid[:, None], g.q_wxyz, [1.0, 0, 0, 0]))
    pair = g.valid[:-1] & g.valid[1:]
    w_ref = (so3_log(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / np.diff(g.t_s)[:, None])[pair]
    t_ref = (0.5 * (g.t_s[:-1] + g.t_s[1:]))[pair]

    def smooth(x, n):
        k = np.ones(n) / n
        return np.stack([np.convolve(x[:, j], k, mode="same") for j in range(3)], axis=1)

    grid = np.arange(max(t_ref[0], seq.t_s[0]) + 1.0, min(t_ref[-1], seq.t_s[-1]) - 1.0, step_s)
    gyro = smooth(seq.gyro_rad_s - np.median(seq.gyro_rad_s, axis=0), max(1, int(round(smooth_s * seq.rate_hz))))
    G = np.stack([np.interp(grid, seq.t_s, gyro[:, j]) for j in range(3)], axis=1)
    W = smooth(np.stack([np.interp(grid, t_ref, w_ref[:, j]) for j in range(3)], axis=1), max(1, int(round(smooth_s / step_s))))
    j = np.clip(np.searchsorted(t_ref, grid), 1, len(t_ref) - 1)
    near = np.minimum(np.abs(grid - t_ref[j - 1]), np.abs(t_ref[j] - grid)) < 2 * step_s  # no filled gaps
    n = int(round(max_lag_s / step_s))
    lags = np.arange(-n, n + 1)
    cc = np.empty(len(lags))
    for k, L in enumerate(lags):
        a, b, m = (G[L:], W[: len(W) - L], near[: len(W) - L]) if L >= 0 else (G[:L], W[-L:], near[-L:])
        cc[k] = np.corrcoef(a[m].ravel(), b[m].ravel())[0, 1]
    best = int(np.argmax(cc))
    return float(cc[best]), float(-lags[best] * step_s)
