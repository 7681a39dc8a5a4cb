"""The invariant EKF of ``docs/method.md``: state, propagation, retraction and the Kalman update.

Every function is pure and batched over a leading axis B (one recording is B = 1); NumPy only.

Error state (18, slices in :class:`~pdr_core.config.ErrorState`): right-invariant on the extended pose
(R_wi, v_w, p_w), i.e. ``X = exp(xi) X_hat`` in SE_2(3); additive on the biases; right-multiplicative on
the misalignment, ``R_bi = R_bi_hat exp(xi_c)``.

Rotations are re-orthonormalised in one place only: :func:`retract`, after each multiplicative
correction (once per update). :func:`propagate` leaves the rounding of ``R exp(w dt)`` as it is.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pdr_core.config import NOISE_DIM, STATE_DIM, ErrorState, FilterConfig, ProcessNoise
from pdr_core.filter.lie import so3_exp_left_jacobian, so3_exp_small, so3_left_jacobian_inv, so3_log, so3_orthonormalize, hat

E = ErrorState
W = ProcessNoise
# constant identity matrices (never written)
_I3 = np.eye(3)
_I18 = np.eye(STATE_DIM)


class State(NamedTuple):
    """Filter state, batched over B.

    Attributes
    ----------
    R_wi : (B, 3, 3) world-from-IMU rotation.
    v_w : (B, 3) IMU velocity in the world frame, m/s.
    p_w : (B, 3) IMU position in the world frame, m.
    bg : (B, 3) gyro bias in the IMU frame, rad/s.
    ba : (B, 3) accelerometer bias in the IMU frame, m/s^2.
    R_bi : (B, 3, 3) IMU-to-body misalignment. It maps body-frame vectors into the IMU frame
        (``R_ib`` in the ``R_ab`` convention of :mod:`pdr_core.filter.lie`), so world-from-body is ``R_wi @ R_bi``.
    """

    R_wi: np.ndarray
    v_w: np.ndarray
    p_w: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    R_bi: np.ndarray


class UpdateInfo(NamedTuple):
    """By-products of :func:`update`: innovation ``y - h`` (B, m) and its covariance ``S`` (B, m, m)."""

    innovation: np.ndarray
    S: np.ndarray


# --- numerical safety (docs/errors.md, "Divergence") ------------------------------------------------------------------
# why a recording stops, by code: 0 it does not
STOP_REASONS = ("", "non-finite state or covariance", "covariance not positive definite", "non-finite innovation")
OK, NONFINITE, NOT_PD, BAD_INNOVATION = range(4)


class StepCheck(NamedTuple):
    """What the checks of one step found, per recording (B,): ``gated`` (the update was skipped, its Mahalanobis
    distance squared above ``cfg.gate_chi2``), ``floored`` (diagonal entries of P raised to ``cfg.p_floor``) and
    ``failure`` (a code of :data:`STOP_REASONS`, 0 when the step is sound)."""

    gated: np.ndarray
    floored: np.ndarray
    failure: np.ndarray


class FilterHealth(NamedTuple):
    """Where and why each recording of a run stopped, and how often the safety measures acted.

    Attributes
    ----------
    stop_sample : (B,) int, the first sample whose outputs are NaN (the step that failed), -1 when none.
    stop_time_s : (B,) float, its time, s (NaN when none).
    reason : (B,) tuple of str, one of :data:`STOP_REASONS` ("" when none).
    n_gated : (B,) int, updates skipped by the gate.
    n_floored : (B,) int, steps after which a diagonal entry of P was raised to the floor.
    """

    stop_sample: np.ndarray
    stop_time_s: np.ndarray
    reason: tuple
    n_gated: np.ndarray
    n_floored: np.ndarray

    def status(self, b: int = 0) -> str:
        """``ok``, or ``diverged at sample N (t = T s): REASON`` for recording ``b``."""
        n = int(self.stop_sample[b])
        if n < 0:
            return "ok"
        return f"diverged at sample {n} (t = {float(self.stop_time_s[b]):.2f} s): {self.reason[b]}"


class HealthLog:
    """Accumulates :class:`StepCheck` results over a run (mutable, owned by one loop)."""

    def __init__(self, B: int) -> None:
        self.stop = np.full(B, -1, dtype=np.int64)
        self.stop_t = np.full(B, np.nan)
        self.reason = [""] * B
        self.n_gated = np.zeros(B, dtype=np.int64)
        self.n_floored = np.zeros(B, dtype=np.int64)

    def active(self) -> np.ndarray:
        """(B,) bool: the recordings still running."""
        return self.stop < 0

    def fail(self, b: int, n: int, t_s: float, code: int) -> bool:
        """Record that recording ``b`` fails at sample ``n``; True when it was still running."""
        if self.stop[b] >= 0:
            return False
        self.stop[b], self.stop_t[b], self.reason[b] = n, t_s, STOP_REASONS[code]
        return True

    def freeze(self) -> FilterHealth:
        return FilterHealth(self.stop.copy(), self.stop_t.copy(), tuple(self.reason), self.n_gated.copy(), self.n_floored.copy())


def innovation_test(S: np.ndarray, innovation: np.ndarray, distance: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per recording: a failure code (B,) (:data:`STOP_REASONS`: S non-finite, S not positive definite, the
    innovation non-finite; 0 when sound) and the Mahalanobis distance squared ``z^T z``, ``z = L^-1 (y - h)``,
    ``S = L L^T`` (B,) (NaN where the code is not 0, or everywhere when not ``distance``).
    S (B, m, m), innovation (B, m)."""
    B = S.shape[0]
    code = np.zeros(B, dtype=np.int64)
    d2 = np.full(B, np.nan)
    try:
        L = np.linalg.cholesky(S)
        rows = range(0)
        good = np.ones(B, dtype=bool)
    except np.linalg.LinAlgError:
        L = np.zeros_like(S)
        rows = range(B)
        good = np.zeros(B, dtype=bool)
    for b in rows:  # only when some S is not positive definite (or not finite): one at a time
        if not np.all(np.isfinite(S[b])):
            code[b] = NONFINITE
            continue
        try:
            L[b] = np.linalg.cholesky(S[b])
            good[b] = True
        except np.linalg.LinAlgError:
            code[b] = NOT_PD
    if distance:
        if np.any(good):
            z = np.linalg.solve(L[good], innovation[good][:, :, None])[:, :, 0]
            d2[good] = (z * z).sum(-1)
        code[good & ~np.isfinite(d2)] = BAD_INNOVATION
    else:
        code[good & ~np.all(np.isfinite(innovation), axis=-1)] = BAD_INNOVATION
    return code, d2


def floor_covariance(P: np.ndarray, p_floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raise the diagonal entries of P (B, 18, 18) below ``p_floor`` to it (``p_floor`` 0: no floor).

    Returns P (a new array where anything was raised), ``floored`` (B,) bool and a failure code (B,): non-finite
    entries on the diagonal, or (no floor) a negative one.
    """
    d = np.diagonal(P, axis1=-2, axis2=-1)
    lo, total = d.min(-1), d.sum(-1)
    code = np.where(total < np.inf, OK, NONFINITE)  # NaN or inf anywhere on the diagonal
    low = lo < p_floor if p_floor > 0 else np.zeros_like(lo, dtype=bool)
    if p_floor <= 0:
        code[(code == OK) & (lo < 0)] = NOT_PD
    low &= code == OK
    if np.any(low):
        P = P.copy()
        idx = np.arange(P.shape[-1])
        for b in np.flatnonzero(low):
            P[b, idx, idx] = np.maximum(d[b], p_floor)
    return P, low, code


def make_state(
    R_wi: np.ndarray,
    v_w: np.ndarray,
    p_w: np.ndarray,
    bg: np.ndarray | None = None,
    ba: np.ndarray | None = None,
    R_bi: np.ndarray | None = None,
) -> State:
    """Build a :class:`State` from (B, ...) arrays; missing biases are zero, a missing ``R_bi`` is identity."""
    R_wi = np.array(R_wi, dtype=float)
    B = R_wi.shape[0]
    zeros = np.zeros((B, 3))
    return State(
        R_wi=R_wi,
        v_w=np.array(v_w, dtype=float).reshape(B, 3),
        p_w=np.array(p_w, dtype=float).reshape(B, 3),
        bg=zeros.copy() if bg is None else np.array(bg, dtype=float).reshape(B, 3),
        ba=zeros.copy() if ba is None else np.array(ba, dtype=float).reshape(B, 3),
        R_bi=np.tile(np.eye(3), (B, 1, 1)) if R_bi is None else np.array(R_bi, dtype=float).reshape(B, 3, 3),
    )


def _mv(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product, (..., n, k) @ (..., k) -> (..., n)."""
    return (M @ x[..., None])[..., 0]


def error_jacobians(state: State, g_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous error dynamics ``A`` (B, 18, 18) and noise Jacobian ``G`` (B, 18, 15) (method.md, "Propagation").

    ``g_w`` (3,) is the gravity used by the propagation (zero for gravity-free input); it gives the
    block ``A[V, R] = skew(g)``. The columns of G are the error per unit of input perturbation and
    unit time: gyro and accelerometer noise added to the measured inputs, then the three random walks.
    """
    R = state.R_wi
    B = R.shape[0]
    eye = _I3
    S_vp = hat(np.concatenate([state.v_w[:, None], state.p_w[:, None]], axis=1)) @ R[:, None]  # skew(v) R, skew(p) R
    A = np.zeros((B, STATE_DIM, STATE_DIM))
    A[:, E.R, E.BG] = -R
    A[:, E.V, E.R] = hat(g_w)
    A[:, E.V, E.BG] = -S_vp[:, 0]
    A[:, E.V, E.BA] = -R
    A[:, E.P, E.V] = eye
    A[:, E.P, E.BG] = -S_vp[:, 1]
    G = np.zeros((B, STATE_DIM, NOISE_DIM))
    G[:, E.R, W.GYRO] = R
    G[:, E.V, W.GYRO] = S_vp[:, 0]
    G[:, E.P, W.GYRO] = S_vp[:, 1]
    G[:, E.V, W.ACC] = R
    G[:, E.BG, W.BG_WALK] = eye
    G[:, E.BA, W.BA_WALK] = eye
    G[:, E.RBI, W.RBI_WALK] = eye
    return A, G


def propagate(
    state: State, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, dt_s: np.ndarray | float, cfg: FilterConfig
) -> tuple[State, np.ndarray, np.ndarray]:
    """One propagation step (method.md, "Propagation").

    ``R+ = R exp((w - bg) dt)``, ``v+ = v + (R (a - ba) + g) dt``, ``p+ = p + v dt``; biases and R_bi
    unchanged. ``g = cfg.gravity_w``: zero in ``linear`` mode (gravity-free input), gravity in ``raw``
    mode (the input is the specific force).

    Parameters
    ----------
    state : State, batched over B.
    gyro_rad_s : (B, 3) angular velocity, IMU frame, rad/s.
    acc_m_s2 : (B, 3) acceleration (gravity-free or specific force, per ``cfg.acc_mode``), IMU frame.
    dt_s : scalar or (B,) time step, s.
    cfg : FilterConfig.

    Returns
    -------
    state : the propagated State.
    F : (B, 18, 18) first-order transition ``I + A dt``, A evaluated at the input state.
    G : (B, 18, 15) noise Jacobian at the input state.
    """
    g_w = cfg.gravity_w
    dt = np.reshape(dt_s, (-1, 1))  # (B, 1) or (1, 1)
    R = state.R_wi
    acc_w = _mv(R, acc_m_s2 - state.ba) + g_w
    new = state._replace(
        R_wi=R @ so3_exp_small((gyro_rad_s - state.bg) * dt),
        v_w=state.v_w + acc_w * dt,
        p_w=state.p_w + state.v_w * dt,
    )
    A, G = error_jacobians(state, g_w)
    F = _I18 + A * dt[:, :, None]
    return new, F, G


def propagate_cov(P: np.ndarray, F: np.ndarray, G: np.ndarray, Q: np.ndarray, dt_s: np.ndarray | float) -> np.ndarray:
    """Covariance propagation ``P+ = F P F^T + G Q G^T dt``.

    P (B, 18, 18), F (B, 18, 18), G (B, 18, 15), Q (15, 15) or (B, 15, 15) spectral density, dt_s scalar or (B,).
    """
    dt = np.reshape(dt_s, (-1, 1, 1))
    return F @ P @ F.mT + (G @ Q @ G.mT) * dt


def retract(state: State, dx: np.ndarray) -> State:
    """Apply an error-state correction ``dx`` (B, 18) on the manifold.

    ``(R, v, p) <- exp_SE23(xi) (R, v, p)``: ``R = exp(xi_R) R``, ``v = exp(xi_R) v + J xi_v``,
    ``p = exp(xi_R) p + J xi_p`` (J the SO(3) left Jacobian of ``xi_R``); ``bg += xi_bg``,
    ``ba += xi_ba``; ``R_bi = R_bi exp(xi_c)``. Both rotations are then re-orthonormalised.
    """
    phi = np.concatenate([dx[:, None, E.R], dx[:, None, E.RBI]], axis=1)  # (B, 2, 3): both rotations at once
    Exp, Jl = so3_exp_left_jacobian(phi)
    R_x, J, R_c = Exp[:, 0], Jl[:, 0], Exp[:, 1]
    vp = np.concatenate([state.v_w[:, :, None], state.p_w[:, :, None]], axis=-1)  # (B, 3, 2)
    xi_vp = np.concatenate([dx[:, E.V, None], dx[:, E.P, None]], axis=-1)
    vp = R_x @ vp + J @ xi_vp
    rotations = so3_orthonormalize(np.concatenate([(R_x @ state.R_wi)[:, None], (state.R_bi @ R_c)[:, None]], axis=1))
    return State(
        R_wi=rotations[:, 0],
        v_w=vp[..., 0],
        p_w=vp[..., 1],
        bg=state.bg + dx[:, E.BG],
        ba=state.ba + dx[:, E.BA],
        R_bi=rotations[:, 1],
    )


def local_error(state: State, state_ref: State) -> np.ndarray:
    """Inverse of :func:`retract`: ``dx`` (B, 18) such that ``retract(state_ref, dx) = state``.

    The invariant logarithm on (R, v, p): ``xi_R = log(R R_ref^T)``,
    ``xi_v = J^-1 (v - exp(xi_R) v_ref)`` (likewise p); bias differences; ``xi_c = log(R_bi_ref^T R_bi)``.
    """
    dR = state.R_wi @ state_ref.R_wi.mT
    xi_R = so3_log(dR)
    Jinv = so3_left_jacobian_inv(xi_R)
    xi_v = _mv(Jinv, state.v_w - _mv(dR, state_ref.v_w))
    xi_p = _mv(Jinv, state.p_w - _mv(dR, state_ref.p_w))
    xi_c = so3_log(state_ref.R_bi.mT @ state.R_bi)
    return np.concatenate([xi_R, xi_v, xi_p, state.bg - state_ref.bg, state.ba - state_ref.ba, xi_c], axis=-1)


def update(
    state: State, P: np.ndarray, y: np.ndarray, h: np.ndarray, H: np.ndarray, N: np.ndarray
) -> tuple[State, np.ndarray, UpdateInfo]:
    """Kalman update on the manifold (method.md, "Pseudo-measurements").

    Parameters
    ----------
    state : State (the prior), batched over B.
    P : (B, 18, 18) prior covariance.
    y : (B, m) measured value; h : (B, m) its prediction ``h(state)``; H : (B, m, 18) Jacobian of h.
    N : (B, m, m) measurement covariance, or (B, m) its diagonal.

    Returns
    -------
    state : posterior ``retract(state, K (y - h))``.
    P : (B, 18, 18) posterior, Joseph form ``(I-KH) P (I-KH)^T + K N K^T``, symmetrised.
    info : UpdateInfo (innovation and S).
    """
    if N.ndim == 2:
        N = N[:, :, None] * np.eye(N.shape[-1])
    Ht = H.mT
    PHt = P @ Ht  # (B, 18, m)
    S = H @ PHt + N  # 1. innovation covariance
    K = np.linalg.solve(S, PHt.mT).mT  # 2. gain P H^T S^-1 (S symmetric)
    innovation = y - h
    new = retract(state, _mv(K, innovation))  # 3. correction on the manifold
    IKH = _I18 - K @ H
    P = IKH @ P @ IKH.mT + K @ N @ K.mT  # 4. Joseph form
    P = 0.5 * (P + P.mT)  # 5. symmetrise
    return new, P, UpdateInfo(innovation=innovation, S=S)
