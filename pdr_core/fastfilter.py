"""The filter loop of :func:`pdr_core.filter_loop.run_filter` for the body-velocity pseudo-measurement and the
learned velocity measurement, fast.

Same recursions, same outputs (to rounding error) as the per-step reference (``run_filter(..., fast=False)``,
built from :mod:`pdr_core.iekf` and :mod:`pdr_core.measurements`), computed with the structure of the
matrices instead of dense products (equations of ``docs/method.md``):

- the state is held as the 3 x 5 matrix ``X = [R_wi | v_w | p_w]``; propagation is one product ``X Y``
  with ``Y = [[exp((w - bg) dt), (a - ba) dt, 0], [0, 1, dt], [0, 0, 1]]`` (plus ``g dt`` on v), the
  retraction one product ``exp(xi_R) X`` plus ``J [xi_v, xi_p]``;
- ``F = I + A dt`` differs from I only in its first nine rows, and the blocks of A in the bias columns are
  minus those of G in its gyro and accelerometer columns: ``G9 = [[R, 0], [skew(v) R, R], [skew(p) R, 0]]``
  (9 x 6). So ``F P F^T`` is two products with the 9 x 18 top rows of F, and ``G Q G^T dt`` is
  ``G9 Q6 G9^T dt`` on the top-left 9 x 9 block plus the random-walk variances on the diagonal;
- H has only the V and RBI blocks (3 x 6; RBI zero for the velocity measurement), so ``P H^T`` and ``S`` are products of column slices; S (3 x 3)
  is inverted by its adjugate; the Joseph form reduces to ``P - K (P H^T)^T`` for the optimal gain;
- the forward-speed measurement reads the recorded positions a window back (no ring buffer);
- all B recordings advance in lockstep; work arrays are allocated once and updated in place.
"""

from __future__ import annotations

import math

import numpy as np

from pdr_core.config import STATE_DIM, ErrorState, FilterConfig, ProcessNoise
from pdr_core.iekf import State
from pdr_core.lie import rot_to_quat
from pdr_core.measurements import speed_window_samples

E = ErrorState
_VP = slice(E.V.start, E.P.stop)  # velocity and position, contiguous in the layout
_BIAS = slice(E.BG.start, E.BA.stop)  # gyro and accelerometer biases, contiguous in the layout
W = ProcessNoise

# so(3) generators: hat(w) = (w @ _HAT).reshape(..., 3, 3) (constant, never written)
_HAT = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=float)


def _hat_pair_transposed() -> np.ndarray:
    """(6, 18) map from ``[v | p]`` (3 x 2, flattened) to ``[skew(v)^T | skew(p)^T]`` (3 x 6, flattened)."""
    hat3 = _HAT.reshape(3, 3, 3)  # hat3[c] = skew(e_c)
    C = np.zeros((3, 2, 3, 2, 3))  # (component c, column m of [v | p]) -> (row i, block m, column j)
    for m in range(2):
        C[:, m, :, m, :] = hat3.transpose(0, 2, 1)
    return C.reshape(6, 18)


_HAT_PAIR_T = _hat_pair_transposed()
_I3 = np.eye(3)
# error-state components seen by the measurement (velocity, misalignment), and the two rotation corrections
_MEAS_IDX = np.r_[np.arange(STATE_DIM)[E.V], np.arange(STATE_DIM)[E.RBI]]
_ROT_IDX = np.r_[np.arange(STATE_DIM)[E.R], np.arange(STATE_DIM)[E.RBI]]
# up to this many recordings, the 3 x 3 algebra (exponentials, the Cholesky factor of S) is done in Python
# floats: for tiny arrays a NumPy call costs about a microsecond whatever it computes
_SCALAR_MAX_B = 2
# samples converted at once at the end (bounds the temporaries of rot_to_quat)
_CHUNK = 65536


# --- 3 x 3 algebra, batched (NumPy) or per recording (Python floats) ------------------------------------------------
def _so3_exp_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exponentials of ``phi`` (B, k, 3) -> (B, k, 3, 3), and the left Jacobian of ``phi[:, 0]`` (B, 3, 3).

    As :func:`pdr_core.lie.so3_exp_left_jacobian`: ``exp = I + a K + b K^2``, ``J = I + b K + d K^2`` with
    ``a = sin t / t``, ``b = (1 - cos t) / t^2``, ``d = (1 - a) / t^2`` (t floored at 1e-150). At small t, d
    loses digits to cancellation, but only in absolute terms: its error times ``K^2 ~ t^2`` stays at the
    unit roundoff, so no series branch is needed.
    """
    if phi.shape[0] <= _SCALAR_MAX_B:
        return _so3_exp_jacobian_scalar(phi)
    th2 = (phi * phi).sum(-1)[..., None, None]
    th = np.sqrt(np.maximum(th2, 1e-300))
    half_sinc = np.sin(0.5 * th) / th
    a = np.sin(th) / th
    b = 2.0 * half_sinc * half_sinc
    K = (phi.reshape(-1, 3) @ _HAT).reshape(phi.shape + (3,))
    K2 = K @ K
    Exp = _I3 + a * K + b * K2
    a0, b0, th0 = a[:, 0], b[:, 0], th[:, 0]
    return Exp, _I3 + b0 * K[:, 0] + ((1.0 - a0) / (th0 * th0)) * K2[:, 0]


def _so3_exp_jacobian_scalar(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_so3_exp_jacobian` in Python floats, for a few recordings."""
    B, k = phi.shape[:2]
    mats = []  # B * k exponentials, then B Jacobians
    firsts = []
    for i, (x, y, z) in enumerate(phi.reshape(-1, 3).tolist()):
        th = math.sqrt(max(x * x + y * y + z * z, 1e-300))
        half_sinc = math.sin(0.5 * th) / th
        a = math.sin(th) / th
        b = 2.0 * half_sinc * half_sinc
        pairs = ((a, b), (b, (1.0 - a) / (th * th))) if i % k == 0 else ((a, b),)
        xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
        for j, (c1, c2) in enumerate(pairs):  # I + c1 K + c2 K^2
            (mats if j == 0 else firsts).append(
                [1.0 - c2 * (yy + zz), c2 * xy - c1 * z, c2 * xz + c1 * y,
                 c2 * xy + c1 * z, 1.0 - c2 * (xx + zz), c2 * yz - c1 * x,
                 c2 * xz - c1 * y, c2 * yz + c1 * x, 1.0 - c2 * (xx + yy)]
            )
    out = np.array(mats + firsts).reshape(-1, 3, 3)
    return out[: B * k].reshape(B, k, 3, 3), out[B * k :]


def _cholesky_inverse(HPHt: np.ndarray, noise_diag: np.ndarray) -> np.ndarray:
    """``L^-1`` (B, 3, 3) where ``S = HPHt + diag(noise_diag) = L L^T`` (B, 3, 3), by the closed-form factor."""
    if HPHt.shape[0] <= _SCALAR_MAX_B:
        return np.array([
            _cholesky_inverse_scalar(s[0] + n[0], s[3], s[4] + n[1], s[6], s[7], s[8] + n[2])
            for s, n in zip(HPHt.reshape(-1, 9).tolist(), noise_diag.tolist())
        ])
    s = HPHt.reshape(-1, 9).T  # rows: s00 s01 s02 s10 s11 s12 s20 s21 s22, each (B,)
    n = noise_diag.T
    l00 = np.sqrt(s[0] + n[0])
    l10, l20 = s[3] / l00, s[6] / l00
    l11 = np.sqrt(s[4] + n[1] - l10 * l10)
    l21 = (s[7] - l20 * l10) / l11
    l22 = np.sqrt(s[8] + n[2] - l20 * l20 - l21 * l21)
    M = np.zeros((HPHt.shape[0], 3, 3))
    M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = 1.0 / l00, 1.0 / l11, 1.0 / l22
    M[:, 1, 0] = -l10 * M[:, 0, 0] * M[:, 1, 1]
    M[:, 2, 1] = -l21 * M[:, 1, 1] * M[:, 2, 2]
    M[:, 2, 0] = -(l20 * M[:, 0, 0] + l21 * M[:, 1, 0]) * M[:, 2, 2]
    return M


def _cholesky_inverse_scalar(s00: float, s10: float, s11: float, s20: float, s21: float, s22: float) -> list:
    """:func:`_cholesky_inverse` of one matrix given by its lower triangle, in Python floats."""
    l00 = math.sqrt(s00)
    l10, l20 = s10 / l00, s20 / l00
    l11 = math.sqrt(s11 - l10 * l10)
    l21 = (s21 - l20 * l10) / l11
    l22 = math.sqrt(s22 - l20 * l20 - l21 * l21)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    return [[m00, 0.0, 0.0], [m10, m11, 0.0], [-(l20 * m00 + l21 * m10) * m22, -l21 * m11 * m22, m22]]


# --- the filter step ---------------------------------------------------------------------------------------------
class _Work:
    """State and work arrays of one run (B recordings), allocated once and updated in place.

    Transposed factors (``F9t``, ``G9t``) are stored so that the right operand of every product is
    row-contiguous: NumPy's batched products are two to three times slower with a transposed one.
    """

    def __init__(self, state0: State, P0: np.ndarray, cfg: FilterConfig) -> None:
        B = state0.p_w.shape[0]
        self.X = np.concatenate([state0.R_wi, state0.v_w[:, :, None], state0.p_w[:, :, None]], axis=-1)  # (B, 3, 5)
        self.bias = np.concatenate([state0.bg, state0.ba], axis=-1)  # (B, 6): bg, ba
        self.R_bi = np.array(state0.R_bi, dtype=float)
        self.P = np.array(P0, dtype=float)  # (B, 18, 18), never rebound
        st = self.P.strides
        self.P_diag = np.lib.stride_tricks.as_strided(self.P, (B, STATE_DIM), (st[0], st[1] + st[2]))  # a view
        self.walk_diag = self.P_diag[:, 9:]  # the bias and misalignment variances
        self.Y = np.zeros((B, 5, 5))  # propagation factor [[exp, u dt, 0], [0, 1, dt], [0, 0, 1]]
        self.Y[:, 3, 3] = self.Y[:, 4, 4] = 1.0
        self.XsT = np.zeros((B, 3, 9))  # [I | skew(v)^T | skew(p)^T]
        self.XsT[:, :, :3] = _I3
        self.G9t = np.zeros((B, 6, 9))  # G^T, gyro and acc rows, R V P columns
        self.F9t = np.zeros((B, STATE_DIM, 9))  # F^T, R V P columns
        self.F9t[:, :9] = np.eye(9)
        self.H6 = np.zeros((B, 3, 6))  # H restricted to the V and RBI columns
        self.rot = np.empty((B, 2, 3, 3))  # R_wi and R_bi after a correction, re-orthonormalised together
        self.q6 = np.concatenate([cfg.q_gyro, cfg.q_acc])[None, :, None]  # (1, 6, 1)
        self.q_walk = np.concatenate([cfg.q_bg_walk, cfg.q_ba_walk, cfg.q_rbi_walk])[None, :]  # (1, 9)
        g_w = cfg.gravity_w
        self.g_w = g_w if np.any(g_w != 0) else None  # None: gravity-free input, no gravity terms
        self.skew_g_T = (g_w @ _HAT).reshape(3, 3).T


def _propagate(w: _Work, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, dt_s: np.ndarray) -> None:
    """Propagation of the state and covariance over one step, in place (method.md, "Propagation").

    gyro_rad_s, acc_m_s2 (B, 3) of the previous sample; dt_s (B, 1).
    """
    B = dt_s.shape[0]
    R = w.X[:, :, :3]
    # 1. noise Jacobian at the prior state: G^T[GYRO] = R^T [I | skew(v)^T | skew(p)^T], G^T[ACC, V] = R^T
    w.XsT[:, :, 3:] = (w.X[:, :, 3:].reshape(B, 6) @ _HAT_PAIR_T).reshape(B, 3, 6)
    np.matmul(R.mT, w.XsT, out=w.G9t[:, :3])
    w.G9t[:, 3:, 3:6] = R.mT
    # 2. state: R+ = R exp((w - bg) dt), v+ = v + (R (a - ba) + g) dt, p+ = p + v dt, as X+ = X Y
    w.Y[:, :3, :3] = _so3_exp_jacobian(((gyro_rad_s - w.bias[:, :3]) * dt_s)[:, None])[0][:, 0]
    w.Y[:, :3, 3] = (acc_m_s2 - w.bias[:, 3:]) * dt_s
    w.Y[:, 3, 4] = dt_s[:, 0]
    X = w.X @ w.Y
    if w.g_w is not None:
        X[:, :, 3] += w.g_w * dt_s
    w.X = X
    # 3. F^T = I + A^T dt: A[0:9, BG:BA+3] = -G9 (gyro, acc columns), A[P, V] = I, A[V, R] = skew(g)
    dt3 = dt_s[:, :, None]
    np.multiply(w.G9t, -dt3, out=w.F9t[:, _BIAS])
    w.F9t[:, E.V, E.P] = _I3 * dt3
    if w.g_w is not None:
        w.F9t[:, E.R, E.V] = w.skew_g_T * dt3
    # 4. P = F P F^T + G Q G^T dt; F differs from I in rows 0:9 only, G Q G^T dt is G9 Q6 G9^T dt plus the walks
    P = w.P
    M = w.F9t.mT @ P  # rows 0:9 of F P (rows 9:18 are those of P)
    P9 = M @ w.F9t
    P9 += (w.G9t * (w.q6 * dt3)).mT @ w.G9t
    np.add(P9, P9.mT, out=P[:, :9, :9])
    P[:, :9, :9] *= 0.5
    P[:, :9, 9:] = M[:, :, 9:]
    P[:, 9:, :9] = M[:, :, 9:].mT
    w.walk_diag += w.q_walk * dt_s


def _update(w: _Work, y: np.ndarray, noise_diag: np.ndarray, R_il: np.ndarray | None = None) -> None:
    """Update with the measured ``y`` (B, 3) and variances ``noise_diag`` (B, 3), in place.

    Paper (``R_il`` None; method.md, "Pseudo-measurements"): ``h = (R R_bi)^T v``, ``H[V] = (R R_bi)^T``,
    ``H[RBI] = skew(h)``. Velocity mode (:mod:`pdr_core.velocity`): ``h = (R R_il)^T v`` with the known
    ``R_il`` (B, 3, 3), ``H[V] = (R R_il)^T``, ``H[RBI] = 0``.
    """
    B = y.shape[0]
    P = w.P
    # 1. prediction and Jacobian
    R_wb = w.X[:, :, :3] @ (w.R_bi if R_il is None else R_il)
    h = (R_wb.mT @ w.X[:, :, 3:4])[:, :, 0]
    w.H6[:, :, :3] = R_wb.mT
    w.H6[:, :, 3:] = 0.0 if R_il is not None else (h @ _HAT).reshape(B, 3, 3)
    # 2. S = H P H^T + N = L L^T; with HP = H P = (P H^T)^T and Wt = L^-1 HP: K = Wt^T L^-1, K S K^T = Wt^T Wt
    HP = w.H6 @ P[:, _MEAS_IDX]  # (B, 3, 18)
    L_inv = _cholesky_inverse(HP[:, :, _MEAS_IDX] @ w.H6.mT, noise_diag)
    Wt = L_inv @ HP
    z = L_inv @ (y - h)[:, :, None]
    dx = (z.mT @ Wt)[:, 0]  # K (y - h)
    # 3. covariance: Joseph form with the optimal gain, (I-KH) P (I-KH)^T + K N K^T = P - K S K^T = P - Wt^T Wt
    # (a product of two buffers: NumPy's special case for A^T A with one buffer is slow for small matrices)
    P -= Wt.mT @ Wt.copy()
    _retract(w, dx)


def _retract(w: _Work, dx: np.ndarray) -> None:
    """Correction ``dx`` (B, 18) on the manifold, as :func:`pdr_core.iekf.retract`, in place."""
    B = dx.shape[0]
    Exp, J = _so3_exp_jacobian(dx[:, _ROT_IDX].reshape(B, 2, 3))  # xi_R, xi_c
    # (R, v, p) <- exp(xi_R) (R, v, p) + (0, J xi_v, J xi_p); R_bi <- R_bi exp(xi_c); both re-orthonormalised
    X = Exp[:, 0] @ w.X
    X[:, :, 3:] += J @ np.ascontiguousarray(dx[:, _VP].reshape(B, 2, 3).mT)
    rot = w.rot
    rot[:, 0] = X[:, :, :3]
    np.matmul(w.R_bi, Exp[:, 1], out=rot[:, 1])
    rot = rot @ (1.5 * _I3 - 0.5 * (rot.mT @ rot.copy()))  # copy: see step 3 of _update
    X[:, :, :3] = rot[:, 0]
    w.X = X
    w.R_bi = rot[:, 1]
    w.bias += dx[:, _BIAS]


def run_filter_fast(
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    t_s: np.ndarray,
    noise_diag: np.ndarray,
    state0: State,
    P0: np.ndarray,
    cfg: FilterConfig,
    v_fw0_m_s: np.ndarray | None = None,
    velocity=None,
):
    """:func:`pdr_core.filter_loop.run_filter` with the body-velocity pseudo-measurement, or with the learned
    velocity measurement (``velocity``), fast.

    Parameters
    ----------
    gyro_rad_s : (B, N, 3) angular velocity, IMU frame, rad/s.
    acc_m_s2 : (B, N, 3) acceleration, IMU frame, m/s^2 (gravity-free or with gravity per ``cfg.acc_mode``).
    t_s : (N,) or (B, N) sample times, s, strictly increasing, at about ``cfg.rate_hz``.
    noise_diag : (B, N, 3) measurement variances per sample, (m/s)^2.
    state0 : State, the initial state (sample 0).  P0 : (B, 18, 18) its covariance.
    cfg : FilterConfig.
    v_fw0_m_s : (B,) forward speed used during the first window, m/s; default the horizontal speed of ``state0``.
    velocity : a :class:`pdr_core.velocity.LearnedVelocity`: update only at its samples ``ends``, with its
        measured values and rotations and the variances ``noise_diag`` there (velocity mode).

    Returns
    -------
    FilterOutput, the same fields and definitions as :func:`~pdr_core.filter_loop.run_filter`.
    """
    from pdr_core.filter_loop import FilterOutput, body_velocity, prepare_inputs

    gyro, acc, t, noise_diag, P0 = prepare_inputs(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0, P0, cfg)
    B = state0.p_w.shape[0]
    if noise_diag.shape[2] != 3:
        raise ValueError(f"noise_diag must be (B, N, 3) for the body-velocity pseudo-measurement, not {noise_diag.shape}")
    N = gyro.shape[1]
    K_win = speed_window_samples(cfg)
    # 1. time-major inputs (each step reads one contiguous (B, ...) block; no copy for B = 1)
    gyro_T, acc_T, noise_T = (np.ascontiguousarray(np.moveaxis(x, 1, 0)) for x in (gyro, acc, noise_diag))
    dt_T = np.ascontiguousarray(np.diff(t, axis=1).T)[:, :, None]  # (N-1, B, 1)
    # 2. what does not depend on the state: the speed window's span t[n] - t[n-K], the capped initial speed
    span_T = np.ascontiguousarray((t[:, K_win:] - t[:, :-K_win]).T)  # (N-K, B)
    if v_fw0_m_s is None:
        v_fw0_m_s = np.linalg.norm(state0.v_w[:, :2], axis=-1)
    y0_initial = np.minimum(np.broadcast_to(np.asarray(v_fw0_m_s, dtype=float), (B,)), cfg.speed_cap_m_s)

    # 3. the loop, recording time-major outputs
    R_out, R_bi_out = np.empty((N, B, 3, 3)), np.empty((N, B, 3, 3))
    v_out, p_out = np.empty((N, B, 3)), np.empty((N, B, 3))
    bias_out = np.empty((N, B, 6))
    P_diag = np.empty((N, B, STATE_DIM))
    y0_out = np.full((N, B), np.nan)
    w = _Work(state0, P0, cfg)

    def record(n: int) -> None:
        X = w.X
        R_out[n], v_out[n], p_out[n] = X[:, :, :3], X[:, :, 3], X[:, :, 4]
        R_bi_out[n], bias_out[n], P_diag[n] = w.R_bi, w.bias, w.P_diag

    record(0)
    if velocity is not None:
        y_meas = np.full((N, B, 3), np.nan)
        y_T = np.ascontiguousarray(np.moveaxis(velocity.y_l, 1, 0))  # (E, B, 3)
        R_il_T = np.ascontiguousarray(np.moveaxis(velocity.R_il, 1, 0))  # (E, B, 3, 3)
        ends = velocity.ends.tolist()
        e, next_end = 0, (ends[0] if ends else N)
        for n in range(1, N):
            _propagate(w, gyro_T[n - 1], acc_T[n - 1], dt_T[n - 1])
            if n == next_end:
                _update(w, y_T[e], noise_T[n], R_il_T[e])
                y_meas[n] = y_T[e]
                e += 1
                next_end = ends[e] if e < len(ends) else N
            record(n)
        y_meas = np.ascontiguousarray(np.moveaxis(y_meas, 0, 1))
    else:
        y = np.zeros((B, 3))
        for n in range(1, N):
            _propagate(w, gyro_T[n - 1], acc_T[n - 1], dt_T[n - 1])
            # measured forward speed: horizontal distance to the recorded position a window back, over the window
            if n >= K_win:
                d = w.X[:, :2, 4] - p_out[n - K_win, :, :2]
                y0 = np.minimum(np.hypot(d[:, 0], d[:, 1]) / span_T[n - K_win], cfg.speed_cap_m_s)
            else:
                y0 = y0_initial
            y[:, 0] = y0
            _update(w, y, noise_T[n])
            y0_out[n] = y0
            record(n)
        y_meas = np.full((B, N, 3), np.nan)
        y_meas[:, 1:, 0] = y0_out[1:].T
        y_meas[:, 1:, 1:] = 0.0

    # 4. outputs in the layout of run_filter, (B, N, ...); derived quantities in chunks of samples
    def batch_major(x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.moveaxis(x, 0, 1))

    v_w, p_w = batch_major(v_out), batch_major(p_out)
    del v_out, p_out
    q_wi, q_bi, v_body = np.empty((B, N, 4)), np.empty((B, N, 4)), np.empty((B, N, 3))
    for k in range(0, N, _CHUNK):
        sl = slice(k, k + _CHUNK)
        R_wi, R_bi = np.moveaxis(R_out[sl], 0, 1), np.moveaxis(R_bi_out[sl], 0, 1)
        q_wi[:, sl], q_bi[:, sl] = rot_to_quat(R_wi), rot_to_quat(R_bi)
        v_body[:, sl] = body_velocity(R_wi, R_bi, v_w[:, sl])
    del R_out, R_bi_out
    increments = np.concatenate([p_w[:, :1], 0.5 * (v_w[:, :-1] + v_w[:, 1:]) * np.diff(t, axis=1)[..., None]], axis=1)
    bias = batch_major(bias_out)
    state = State(
        R_wi=w.X[:, :, :3].copy(), v_w=w.X[:, :, 3].copy(), p_w=w.X[:, :, 4].copy(),
        bg=w.bias[:, :3].copy(), ba=w.bias[:, 3:].copy(), R_bi=w.R_bi.copy(),
    )
    return FilterOutput(
        t_s=np.array(t),
        p_w=p_w,
        p_inter_w=np.cumsum(increments, axis=1),
        v_w=v_w,
        q_wi_wxyz=q_wi,
        bg=bias[:, :, :3],
        ba=bias[:, :, 3:],
        q_bi_wxyz=q_bi,
        v_body=v_body,
        noise_diag=noise_diag.copy(),
        P_diag=batch_major(P_diag),
        y_meas=y_meas,
        state=state,
        P=w.P.copy(),
    )
