"""Repairs of motion-capture references: a fixed body-to-phone rotation and glitch flags.

Two tools shared by the importers whose reference body is not the phone's own frame, or whose
motion-capture stream holds glitches:

- :func:`estimate_frame_rotation` finds the fixed rotation ``R_ba`` between two frames from the
  angular velocities measured in each (``omega_b = R_ba (omega_a - bias_a)``): the biases are
  removed by centring both series, then the rotation is the least-squares (Wahba / Kabsch) solution
  by SVD, refitted after dropping pairs with large residuals.
- :func:`flag_glitches` marks reference samples that disagree with the gyro or with a walker's
  possible motion (see its docstring for the rules).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pdr_core.filter.lie import quat_conj, quat_mul, quat_normalize, quat_to_rot, quat_to_rotvec, so3_exp, so3_log


def relative_rates(t_s: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Angular velocity between consecutive orientations, in the rotating frame.

    Parameters
    ----------
    t_s : (M,) s, increasing.
    q_wxyz : (M, 4) world-from-body orientations.

    Returns
    -------
    (M-1, 3) rad/s: ``log(q_k^* q_{k+1}) / (t_{k+1} - t_k)`` (NaN where either sample is NaN).
    """
    q = np.asarray(q_wxyz, dtype=float)
    dq = quat_mul(quat_conj(q[:-1]), q[1:])
    dq = np.where(dq[:, :1] < 0, -dq, dq)
    return quat_to_rotvec(dq) / np.diff(np.asarray(t_s, dtype=float))[:, None]


def plausible_rates(omega_a: np.ndarray, omega_b: np.ndarray) -> np.ndarray:
    """(K,) bool: pairs whose rate magnitudes differ by less than ``1 + |omega_a|`` rad/s.

    A magnitude does not depend on the frame, so this holds for any fixed rotation between a and b;
    it fails at orientation flips and spikes of a reference (rates of tens to hundreds of rad/s)."""
    a = np.nan_to_num(np.asarray(omega_a, dtype=float), nan=np.inf)
    b = np.nan_to_num(np.asarray(omega_b, dtype=float), nan=np.inf)
    with np.errstate(invalid="ignore"):
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        return np.abs(nb - na) < 1.0 + na


def wahba_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation ``R`` (3, 3) minimising ``sum ||b_i - R a_i||^2`` over (K, 3) vector pairs (SVD)."""
    H = np.asarray(b, dtype=float).T @ np.asarray(a, dtype=float)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    return U @ np.diag([1.0, 1.0, d]) @ Vt


@dataclass(frozen=True)
class FrameFit:
    """Result of :func:`estimate_frame_rotation`: ``omega_b ~= R_ba (omega_a - bias_a)``."""

    R_ba: np.ndarray  # (3, 3)
    bias_a_rad_s: np.ndarray  # (3,) bias of the frame-a series
    residual_rad_s: float  # RMS of ||omega_b - R_ba (omega_a - bias_a)|| over the pairs kept
    n_used: int  # pairs kept in the final fit
    n_total: int  # finite pairs offered

    @property
    def angle_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(so3_log(self.R_ba))))


def estimate_frame_rotation(omega_a: np.ndarray, omega_b: np.ndarray, ok: np.ndarray | None = None, *, n_iter: int = 3) -> FrameFit:
    """Fixed rotation between two frames from angular velocities measured in both.

    Parameters
    ----------
    omega_a, omega_b : (K, 3) rad/s, the same motion seen in frames a (e.g. the gyro, with a bias)
        and b (e.g. rates from reference orientations).
    ok : (K,) bool, pairs that may be used (default: all finite ones).
    n_iter : refits after discarding pairs whose residual exceeds ``max(3 median, 0.3 rad/s)``.

    Pairs whose rate magnitudes differ by more than ``1 + |omega_a|`` rad/s are left out from the
    start (a magnitude does not depend on the frame), so glitches do not steer the first fit.
    """
    a = np.asarray(omega_a, dtype=float)
    b = np.asarray(omega_b, dtype=float)
    use = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    if ok is not None:
        use &= np.asarray(ok, dtype=bool)
    n_total = int(np.sum(use))
    use &= plausible_rates(a, b)
    if np.sum(use) < 10:
        raise ValueError(f"too few usable angular-rate pairs ({int(np.sum(use))}) to estimate a frame rotation")
    R = np.eye(3)
    bias = np.zeros(3)
    for it in range(n_iter + 1):
        ma, mb = a[use].mean(axis=0), b[use].mean(axis=0)
        R = wahba_rotation(a[use] - ma, b[use] - mb)
        bias = ma - R.T @ mb
        res = np.linalg.norm(b - (a - bias) @ R.T, axis=1)
        if it < n_iter:
            lim = max(3.0 * float(np.median(res[use])), 0.3)
            use = use & (res < lim)
    rms = float(np.sqrt(np.mean(res[use] ** 2)))
    return FrameFit(R, bias, rms, int(np.sum(use)), n_total)


@dataclass(frozen=True)
class GlitchRules:
    """Thresholds of :func:`flag_glitches`."""

    max_speed_m_s: float = 5.0  # implied speed from the last accepted sample
    pos_slack_m: float = 0.03  # jitter allowed on top of the speed limit
    neighbour_m: float = 0.05  # largest distance from the median of the neighbours
    neighbour_half_width: int = 5  # samples each side for that median
    ang_tol_rad: float = 0.1  # orientation disagreement with the gyro-propagated last accepted sample
    ang_drift_rad_s: float = 0.2  # tolerance growth per second since that sample
    reacquire_s: float = 0.5  # after this long without an accepted sample, restart from a self-consistent one
    settle: int = 5  # samples a restart candidate must agree with


def _predict_ok(p_a, R_a, p_k, R_k, R_pred_rel, dt, rules: GlitchRules) -> bool:
    if np.linalg.norm(p_k - p_a) > rules.max_speed_m_s * dt + rules.pos_slack_m:
        return False
    err = np.linalg.norm(so3_log((R_a @ R_pred_rel).T @ R_k))
    return bool(err <= rules.ang_tol_rad + rules.ang_drift_rad_s * dt)


def flag_glitches(
    t_s: np.ndarray,
    p_m: np.ndarray,
    q_wb_wxyz: np.ndarray,
    t_gyro_s: np.ndarray,
    gyro_b_rad_s: np.ndarray,
    usable: np.ndarray,
    rules: GlitchRules = GlitchRules(),
) -> tuple[np.ndarray, dict[str, int]]:
    """Mark reference samples that cannot be right.

    Rules, applied in order:

    1. samples not ``usable`` (e.g. stale repeats, NaN) are rejected;
    2. jumps: a sample farther than ``max(neighbour_m)`` from the component-wise median of the
       usable samples within ``neighbour_half_width`` each side is rejected;
    3. a sequential gate walks forward from an accepted sample ``a``: sample ``k`` is accepted when
       its position is within ``max_speed_m_s (t_k - t_a) + pos_slack_m`` of ``p_a`` (implied speed)
       and its orientation within ``ang_tol_rad + ang_drift_rad_s (t_k - t_a)`` of ``R_a`` propagated
       by the gyro (flips, spikes: an implied angular rate far above the gyro's). After
       ``reacquire_s`` without an accepted sample (or at the start) the gate restarts at the first
       sample that the next ``settle`` candidates agree with.

    Parameters
    ----------
    t_s : (M,) s reference times; p_m (M, 3) m; q_wb_wxyz (M, 4) world-from-body.
    t_gyro_s : (N,) s; gyro_b_rad_s (N, 3) rad/s, bias removed and rotated into the body frame.
    usable : (M,) bool.

    Returns
    -------
    valid : (M,) bool; counts : dict of how many samples each rule rejected.
    """
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(p_m, dtype=float)
    m = len(t)
    usable = np.asarray(usable, dtype=bool) & np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q_wb_wxyz), axis=1)
    counts = {"unusable": int(np.sum(~usable))}
    # 2. jumps against the neighbours' median
    idx = np.nonzero(usable)[0]
    h = rules.neighbour_half_width
    pu = p[idx]
    med = np.empty_like(pu)
    for j in range(len(idx)):
        med[j] = np.median(pu[max(0, j - h): j + h + 1], axis=0)
    far = np.linalg.norm(pu - med, axis=1) > rules.neighbour_m
    cand = usable.copy()
    cand[idx[far]] = False
    counts["jump"] = int(np.sum(far))
    # 3. sequential gate; relative rotations between consecutive reference samples from the gyro
    R_all = quat_to_rot(quat_normalize(np.where(np.isfinite(q_wb_wxyz), q_wb_wxyz, np.array([1.0, 0, 0, 0]))))
    tg = np.asarray(t_gyro_s, dtype=float)
    g = np.asarray(gyro_b_rad_s, dtype=float)
    # mean gyro rate over each reference interval, by the trapezoid rule on the gyro samples
    w_mid = np.stack([np.interp(0.5 * (t[:-1] + t[1:]), tg, g[:, j]) for j in range(3)], axis=1)
    step = so3_exp(w_mid * np.diff(t)[:, None])  # (M-1, 3, 3)
    valid = np.zeros(m, dtype=bool)
    cidx = np.nonzero(cand)[0]

    def consistent_start(i: int) -> bool:
        # candidate i agrees with the next `settle` candidates (one-step prediction chained from i)
        later = cidx[(cidx > i)][: rules.settle]
        if len(later) < rules.settle:
            return False
        Rrel = np.eye(3)
        k_prev = i
        for k in later:
            for s in range(k_prev, k):
                Rrel = Rrel @ step[s]
            if not _predict_ok(p[i], R_all[i], p[k], R_all[k], Rrel, t[k] - t[i], rules):
                return False
            k_prev = k
        return True

    a = -1
    Rrel = np.eye(3)
    last_step = -1
    rejected_gate = 0
    for k in cidx:
        if a < 0 or t[k] - t[a] > rules.reacquire_s:
            if consistent_start(k):
                a, Rrel, last_step = k, np.eye(3), k
                valid[k] = True
            else:
                rejected_gate += 1
            continue
        for s in range(last_step, k):
            Rrel = Rrel @ step[s]
        last_step = k
        if _predict_ok(p[a], R_all[a], p[k], R_all[k], Rrel, t[k] - t[a], rules):
            a, Rrel = k, np.eye(3)
            valid[k] = True
        else:
            rejected_gate += 1
    counts["gate"] = rejected_gate
    return valid, counts


def _moving_average(x: np.ndarray, k: int) -> np.ndarray:
    if k <= 1:
        return x
    ker = np.ones(k) / k
    return np.stack([np.convolve(x[:, j], ker, mode="same") for j in range(x.shape[1])], axis=1)


def estimate_lag(
    t_s: np.ndarray,
    omega_ref: np.ndarray,
    ok: np.ndarray,
    t_gyro_s: np.ndarray,
    omega_gyro: np.ndarray,
    *,
    max_lag_s: float = 0.5,
    step_s: float = 0.005,
    smooth_s: float = 0.09,
) -> tuple[float, float]:
    """Clock lag between reference angular rates and the gyro, from the cross-correlation peak.

    Parameters
    ----------
    t_s : (K,) s, times of the reference rates (e.g. interval midpoints), nearly uniform.
    omega_ref : (K, 3) rad/s; ok : (K,) bool, usable reference rates.
    t_gyro_s : (N,) s; omega_gyro : (N, 3) rad/s, already rotated into the reference's frame, bias removed.
    max_lag_s : search range +-; step_s : search step; smooth_s : moving-average width applied to
        both series (the same filter: it does not move the peak) to tame differentiation noise.
        Reference rates failing :func:`plausible_rates` against the gyro are left out.

    Returns
    -------
    lag_s : the shift with ``omega_ref(t) ~ omega_gyro(t + lag_s)`` (refined by a parabola through the
        peak); corr : the correlation of the stacked axes at the peak.
    """
    t = np.asarray(t_s, dtype=float)
    dt = float(np.median(np.diff(t)))
    k = max(1, int(round(smooth_s / dt)))
    ok = np.asarray(ok, dtype=bool) & np.all(np.isfinite(omega_ref), axis=1)
    tg = np.asarray(t_gyro_s, dtype=float)
    g = np.asarray(omega_gyro, dtype=float)
    g_at_t = np.stack([np.interp(t, tg, g[:, j]) for j in range(3)], axis=1)
    ok &= plausible_rates(g_at_t, omega_ref)
    ref = _moving_average(np.where(ok[:, None], omega_ref, 0.0), k)
    frac = np.convolve(ok.astype(float), np.ones(k) / k, mode="same")
    use = frac > 0.999  # windows made of usable samples only
    edge = int(np.ceil(max_lag_s / dt)) + k
    use[:edge] = False
    use[-edge:] = False
    if np.sum(use) < 10:
        raise ValueError("too few usable reference rates to estimate a lag")
    lags = np.arange(-max_lag_s, max_lag_s + 0.5 * step_s, step_s)
    a = ref[use].ravel()
    corr = np.empty(len(lags))
    for i, lag in enumerate(lags):
        gi = np.stack([np.interp(t + lag, tg, g[:, j]) for j in range(3)], axis=1)
        b = _moving_average(gi, k)[use].ravel()
        corr[i] = np.corrcoef(a, b)[0, 1]
    i = int(np.argmax(corr))
    lag = float(lags[i])
    if 0 < i < len(lags) - 1:
        c0, c1, c2 = corr[i - 1], corr[i], corr[i + 1]
        den = c0 - 2 * c1 + c2
        if den < 0:
            lag += 0.5 * step_s * (c0 - c2) / den
    return lag, float(corr[i])
