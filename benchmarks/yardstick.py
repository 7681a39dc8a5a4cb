"""The yardstick: a plain per-step 18-state invariant EKF for one recording, with dense matrices.

This is the straightforward implementation of ``docs/method.md`` (body-velocity pseudo-measurement): it builds
the full F (18 x 18), G (18 x 15) and H (3 x 18) at every step, propagates ``P = F P F^T + G Q G^T dt`` with
dense products, inverts the 3 x 3 innovation covariance with ``np.linalg.inv`` and applies the Joseph form.
It is the baseline the benchmarks compare against; ``check_parity`` asserts that it gives the numbers of
:func:`pdr_core.filter.loop.run_filter`, so the comparison is fair.

With ``velocity=(ends, y_l, R_il)`` it is the velocity mode's plain filter instead: the same dense propagation at
every step, and the learned velocity measurement (``h = (R_wi R_il)^T v_w``, ``H[V] = (R_wi R_il)^T``) as a dense
3-dim update at the samples ``ends`` only (``check_parity_velocity``).
"""

from __future__ import annotations

import numpy as np

from pdr_core.config import ErrorState, FilterConfig, ProcessNoise
from pdr_core.filter.lie import skew, so3_exp, so3_left_jacobian, so3_orthonormalize
from pdr_core.filter.measurements import speed_window_samples

E = ErrorState
W = ProcessNoise


def yardstick_filter(
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    t_s: np.ndarray,
    noise_diag: np.ndarray,
    R_wi: np.ndarray,
    v_w: np.ndarray,
    p_w: np.ndarray,
    R_bi: np.ndarray,
    cfg: FilterConfig,
    v_fw0_m_s: float | None = None,
    velocity: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Run the dense per-step filter over one recording.

    Parameters
    ----------
    gyro_rad_s, acc_m_s2 : (N, 3) IMU frame, rad/s and m/s^2 (per ``cfg.acc_mode``).
    t_s : (N,) s.  noise_diag : (N, 3) measurement variances, (m/s)^2.
    R_wi : (3, 3), v_w : (3,) m/s, p_w : (3,) m, R_bi : (3, 3): the initial state (biases zero, P = cfg.P0).
    v_fw0_m_s : forward speed used during the first window; default the initial horizontal speed.
    velocity : ``(ends (E,), y_l (E, 3), R_il (E, 3, 3))`` of the velocity mode: update only at ``ends`` with the
        learned velocity measurement; None: the paper's pseudo-measurement at every step.

    Returns
    -------
    dict with ``R_wi`` (N, 3, 3), ``v_w``, ``p_w``, ``bg``, ``ba`` (N, 3), ``R_bi`` (N, 3, 3), ``P_diag`` (N, 18),
    ``y_meas`` (N, 3) (NaN at sample 0) and the final ``P`` (18, 18).
    """
    N = len(t_s)
    K_win = speed_window_samples(cfg)
    Q = cfg.Q
    g = cfg.gravity_w
    I3, I18 = np.eye(3), np.eye(18)
    R, v, p, R_c = R_wi.copy(), v_w.copy(), p_w.copy(), R_bi.copy()
    bg, ba = np.zeros(3), np.zeros(3)
    P = cfg.P0.copy()
    v0 = float(np.linalg.norm(v_w[:2])) if v_fw0_m_s is None else float(v_fw0_m_s)
    out = {k: np.empty((N, 3)) for k in ("v_w", "p_w", "bg", "ba")}
    out["R_wi"], out["R_bi"] = np.empty((N, 3, 3)), np.empty((N, 3, 3))
    out["P_diag"], out["y_meas"] = np.empty((N, 18)), np.full((N, 3), np.nan)
    epoch = {} if velocity is None else {int(n): e for e, n in enumerate(velocity[0])}

    def record(n):
        out["R_wi"][n], out["v_w"][n], out["p_w"][n] = R, v, p
        out["bg"][n], out["ba"][n], out["R_bi"][n] = bg, ba, R_c
        out["P_diag"][n] = np.diag(P)

    record(0)
    for n in range(1, N):
        dt = t_s[n] - t_s[n - 1]
        w, a = gyro_rad_s[n - 1], acc_m_s2[n - 1]
        # Jacobians at the state before propagation
        A = np.zeros((18, 18))
        A[E.R, E.BG] = -R
        A[E.V, E.R] = skew(g)
        A[E.V, E.BG] = -skew(v) @ R
        A[E.V, E.BA] = -R
        A[E.P, E.V] = I3
        A[E.P, E.BG] = -skew(p) @ R
        G = np.zeros((18, 15))
        G[E.R, W.GYRO] = R
        G[E.V, W.GYRO] = skew(v) @ R
        G[E.P, W.GYRO] = skew(p) @ R
        G[E.V, W.ACC] = R
        G[E.BG, W.BG_WALK] = I3
        G[E.BA, W.BA_WALK] = I3
        G[E.RBI, W.RBI_WALK] = I3
        F = I18 + A * dt
        # propagation
        R, v, p = R @ so3_exp((w - bg) * dt), v + (R @ (a - ba) + g) * dt, p + v * dt
        P = F @ P @ F.T + G @ Q @ G.T * dt
        if velocity is not None:
            e = epoch.get(n)
            if e is None:  # no measurement at this step
                P = 0.5 * (P + P.T)
                record(n)
                continue
            y = velocity[1][e]
            R_lw = (R @ velocity[2][e]).T
            h = R_lw @ v
            H = np.zeros((3, 18))
            H[:, E.V] = R_lw
        else:
            # measured forward speed, a window back along the filter's own positions
            if n >= K_win:
                d = p[:2] - out["p_w"][n - K_win, :2]
                v_fw = np.sqrt(d @ d) / (t_s[n] - t_s[n - K_win])
            else:
                v_fw = v0
            y = np.array([min(v_fw, cfg.speed_cap_m_s), 0.0, 0.0])
            # prediction and Jacobian
            R_bw = (R @ R_c).T
            h = R_bw @ v
            H = np.zeros((3, 18))
            H[:, E.V] = R_bw
            H[:, E.RBI] = skew(h)
        # update
        Nn = np.diag(noise_diag[n])
        S = H @ P @ H.T + Nn
        K = P @ H.T @ np.linalg.inv(S)
        dx = K @ (y - h)
        R_x, J = so3_exp(dx[E.R]), so3_left_jacobian(dx[E.R])
        R = so3_orthonormalize(R_x @ R)
        v = R_x @ v + J @ dx[E.V]
        p = R_x @ p + J @ dx[E.P]
        bg, ba = bg + dx[E.BG], ba + dx[E.BA]
        R_c = so3_orthonormalize(R_c @ so3_exp(dx[E.RBI]))
        IKH = I18 - K @ H
        P = IKH @ P @ IKH.T + K @ Nn @ K.T
        P = 0.5 * (P + P.T)
        out["y_meas"][n] = y
        record(n)
    out["P"] = P
    return out


def check_parity(gyro, acc, t_s, noise_diag, state0, cfg, v_fw0_m_s=None, atol=1e-8) -> float:
    """Assert that the yardstick reproduces ``run_filter`` (reference per-step path) on recording 0 of ``state0``.

    gyro, acc (1, N, 3), t_s (N,), noise_diag (1, N, 3), state0 a batch-of-one State with zero biases.
    Returns the largest absolute difference over the compared outputs.
    """
    from pdr_core.filter.loop import run_filter
    from pdr_core.filter.measurements import BodyVelocityPseudo

    v0 = None if v_fw0_m_s is None else np.atleast_1d(v_fw0_m_s)
    ref = run_filter(gyro, acc, t_s, noise_diag, state0, cfg.P0[None], cfg, model=BodyVelocityPseudo(cfg, v0), fast=False)
    ys = yardstick_filter(gyro[0], acc[0], t_s, noise_diag[0], state0.R_wi[0], state0.v_w[0], state0.p_w[0], state0.R_bi[0],
                          cfg, None if v_fw0_m_s is None else float(np.atleast_1d(v_fw0_m_s)[0]))
    return _compare(ys, ref, atol, with_y_meas=True)


def check_parity_velocity(gyro, acc, t_s, noise_diag, state0, cfg, velocity, atol=1e-8) -> float:
    """Assert that the yardstick with ``velocity=(ends, y_l (1, E, 3), R_il (1, E, 3, 3))`` reproduces ``run_filter``
    (reference per-step path) with :class:`pdr_core.model.velocity.LearnedVelocity` on recording 0; returns the largest
    relative difference."""
    from pdr_core.filter.loop import run_filter
    from pdr_core.model.velocity import LearnedVelocity

    ends, y_l, R_il = velocity
    ref = run_filter(gyro, acc, t_s, noise_diag, state0, cfg.P0[None], cfg, model=LearnedVelocity(ends, y_l, R_il), fast=False)
    ys = yardstick_filter(gyro[0], acc[0], t_s, noise_diag[0], state0.R_wi[0], state0.v_w[0], state0.p_w[0], state0.R_bi[0],
                          cfg, velocity=(ends, y_l[0], R_il[0]))
    return _compare(ys, ref, atol)


def _compare(ys: dict, ref, atol: float, with_y_meas: bool = False) -> float:
    """Largest relative difference between the yardstick's outputs and ``run_filter``'s (recording 0); asserts ``atol``."""
    from pdr_core.filter.lie import rot_to_quat

    pairs = {
        "p_w": (ys["p_w"], ref.p_w[0]), "v_w": (ys["v_w"], ref.v_w[0]), "bg": (ys["bg"], ref.bg[0]),
        "ba": (ys["ba"], ref.ba[0]), "q_wi_wxyz": (rot_to_quat(ys["R_wi"]), ref.q_wi_wxyz[0]),
        "q_bi_wxyz": (rot_to_quat(ys["R_bi"]), ref.q_bi_wxyz[0]), "P_diag": (ys["P_diag"], ref.P_diag[0]),
        "P": (ys["P"], ref.P[0]),
    }
    if with_y_meas:
        pairs["y_meas"] = (ys["y_meas"][1:], ref.y_meas[0, 1:])
    worst = 0.0
    for name, (a, b) in pairs.items():
        err = float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))
        assert err <= atol, f"yardstick differs from run_filter in {name}: {err:.3g}"
        worst = max(worst, err)
    return worst
