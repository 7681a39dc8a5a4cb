"""The filter step of both modes compiled with numba (the ``fast`` extra), beside the NumPy loop of
:mod:`pdr_core.filter.fast`, which stays the reference.

Why numba: the filter is sequential by nature (each step's exponentials depend on the bias the last update set,
each gain on the covariance the last step left), and in NumPy every one of its ~60 small calls a block costs 1-5 us
whatever it computes. Compiled, the per-sample recursion costs its arithmetic.

Same recursions, step by step, as :func:`pdr_core.filter.fast._propagate` and :func:`pdr_core.filter.fast._update`
(``docs/method.md``, "Propagation"; the structure of F and G is used the same way: F differs from I only in its
first nine rows, ``G Q G^T dt = G9 Q6 G9^T dt`` plus the random walks, S (3 x 3) by its closed-form Cholesky
factor, ``P - Wt^T Wt`` for the Joseph form with the optimal gain). The numbers agree with the NumPy path to
rounding error (the parity tests: 1e-12 over whole recordings). Recordings of a batch are computed one after the
other in the compiled loop, so a recording gives the same numbers alone and in a batch.

:func:`velocity_steps` (the velocity mode) and :func:`paper_steps` (the paper mode: the body-velocity
pseudo-measurement at every sample) run a piece's samples and return to Python where Python has work: after an
update that failed or was gated, before an update whose measured values are not finite, after a step whose
covariance check fails, and after an update with rows of an aid other than the shipped ones; the caller
(:class:`pdr_core.filter.fast.FastFilter`) does that work with the NumPy path's own bookkeeping and resumes. The
shipped aids (:mod:`pdr_core.model.aids`: :class:`~pdr_core.model.aids.DeviceYaw`,
:class:`~pdr_core.model.aids.StepSpeed`) are compiled whole, their prediction, update and counts
(:func:`aid_updates`, the numbers of their ``predict`` and ``count``), inside the loop; any other aid keeps its
``predict`` in Python (generic), :func:`aid_row` applying its row (gain, covariance, retraction) compiled.

Every function is jitted with ``cache=True``: the first call after an install compiles them (a few seconds, stated
in ``benchmarks/README.md``) and stores the machine code beside this module (or in numba's user cache where that is
not writable); later processes load it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pdr_core.filter.iekf import BAD_INNOVATION, NONFINITE, NOT_PD, OK

# what velocity_steps stopped for
DONE = 0  # the piece's last sample is recorded
Y_BAD = 1  # step i is propagated; its update's measured values are not finite for some recording (not updated yet)
AFTER_UPDATE = 2  # step i is propagated and updated; its aids, failures or gating are Python's (not checked, not recorded)
CHECK = 3  # step i is done; its covariance check failed for some recording (not recorded)

_TINY = 1e-300  # floor of a pivot under the square root (failed recordings only)
_INF = math.inf


@njit(cache=True)
def _rotation(x, y, z, c1, c2, out):
    """``I + c1 K + c2 K^2`` into out (3, 3), ``K = skew((x, y, z))``."""
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    out[0, 0] = 1.0 - c2 * (yy + zz)
    out[0, 1] = c2 * xy - c1 * z
    out[0, 2] = c2 * xz + c1 * y
    out[1, 0] = c2 * xy + c1 * z
    out[1, 1] = 1.0 - c2 * (xx + zz)
    out[1, 2] = c2 * yz - c1 * x
    out[2, 0] = c2 * xz - c1 * y
    out[2, 1] = c2 * yz + c1 * x
    out[2, 2] = 1.0 - c2 * (xx + yy)


@njit(cache=True)
def _coefficients(x, y, z):
    """``a = sin t / t``, ``b = (1 - cos t) / t^2`` (as ``2 (sin(t/2) / t)^2``) and t of the rotation vector, t floored
    at 1e-150 (:func:`pdr_core.filter.fast_kernels._so3_exp_jacobian`); an overflowed t gives NaN."""
    th = math.sqrt(max(x * x + y * y + z * z, 1e-300))
    if not th < _INF:
        th = math.nan
    half_sinc = math.sin(0.5 * th) / th
    return math.sin(th) / th, 2.0 * half_sinc * half_sinc, th


@njit(cache=True)
def _orthonormalise(R, out, C):
    """``R (1.5 I - 0.5 R^T R)`` into out (3, 3) (one Newton step towards the nearest rotation); C (3, 3) work."""
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += R[k, i] * R[k, j]
            C[i, j] = -0.5 * s
        C[i, i] += 1.5
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += R[i, k] * C[k, j]
            out[i, j] = s


@njit(cache=True)
def _retract(X, bias, R_bi, b, dx, ws):
    """Correction dx (18) of recording b on the manifold, in place (:func:`pdr_core.filter.iekf.retract`):
    ``(R, v, p) <- exp(xi_R) (R, v, p) + (0, J xi_v, J xi_p)``, ``R_bi <- R_bi exp(xi_c)``, both re-orthonormalised,
    the biases added. ws: the work arrays of :func:`work_arrays`."""
    m33, Xn = ws[0], ws[1]
    Exp, J, Ec, rot, C, Rc = m33[0], m33[1], m33[2], m33[3], m33[4], m33[5]
    x, y, z = dx[0], dx[1], dx[2]
    a, bb, th = _coefficients(x, y, z)
    _rotation(x, y, z, a, bb, Exp)
    _rotation(x, y, z, bb, (1.0 - a) / (th * th), J)
    a, bb, th = _coefficients(dx[15], dx[16], dx[17])
    _rotation(dx[15], dx[16], dx[17], a, bb, Ec)
    for i in range(3):
        for j in range(5):
            s = 0.0
            for k in range(3):
                s += Exp[i, k] * X[b, k, j]
            Xn[i, j] = s
        sv, sp = 0.0, 0.0
        for k in range(3):
            sv += J[i, k] * dx[3 + k]
            sp += J[i, k] * dx[6 + k]
        Xn[i, 3] += sv
        Xn[i, 4] += sp
    _orthonormalise(Xn[:, :3], rot, C)
    for i in range(3):
        for j in range(3):
            X[b, i, j] = rot[i, j]
        X[b, i, 3] = Xn[i, 3]
        X[b, i, 4] = Xn[i, 4]
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += R_bi[b, i, k] * Ec[k, j]
            Rc[i, j] = s
    _orthonormalise(Rc, rot, C)
    for i in range(3):
        for j in range(3):
            R_bi[b, i, j] = rot[i, j]
    for k in range(6):
        bias[b, k] += dx[9 + k]


@njit(cache=True)
def _propagate(X, bias, P, b, gyro, acc, dt, g_w, q6, q_walk, ws):
    """One step of recording b, in place (:func:`pdr_core.filter.fast._propagate`): the state ``X = [R | v | p]`` and
    ``P = F P F^T + G Q G^T dt``. gyro, acc (3,) of the previous sample; ws: the work arrays of :func:`work_arrays`."""
    G9, M, P9, Exp, Rn = ws[2], ws[3], ws[4], ws[0][6], ws[0][7]
    # 1. noise Jacobian at the prior state: G9 = [[R, 0], [skew(v) R, R], [skew(p) R, 0]]
    for j in range(3):
        r0, r1, r2 = X[b, 0, j], X[b, 1, j], X[b, 2, j]
        for blk in range(2):
            c = 3 + blk
            u0, u1, u2 = X[b, 0, c], X[b, 1, c], X[b, 2, c]
            G9[3 + 3 * blk, j] = u1 * r2 - u2 * r1
            G9[4 + 3 * blk, j] = u2 * r0 - u0 * r2
            G9[5 + 3 * blk, j] = u0 * r1 - u1 * r0
        for i in range(3):
            G9[i, j] = X[b, i, j]
            G9[i, 3 + j] = 0.0
            G9[3 + i, 3 + j] = X[b, i, j]
            G9[6 + i, 3 + j] = 0.0
    # 2. state: R+ = R exp((w - bg) dt), v+ = v + R (a - ba) dt + g dt, p+ = p + v dt
    px, py, pz = (gyro[0] - bias[b, 0]) * dt, (gyro[1] - bias[b, 1]) * dt, (gyro[2] - bias[b, 2]) * dt
    a, bb, th = _coefficients(px, py, pz)
    _rotation(px, py, pz, a, bb, Exp)
    u0, u1, u2 = (acc[0] - bias[b, 3]) * dt, (acc[1] - bias[b, 4]) * dt, (acc[2] - bias[b, 5]) * dt
    for i in range(3):
        for j in range(3):
            Rn[i, j] = X[b, i, 0] * Exp[0, j] + X[b, i, 1] * Exp[1, j] + X[b, i, 2] * Exp[2, j]
    for i in range(3):
        v = X[b, i, 3]
        X[b, i, 4] = X[b, i, 4] + v * dt
        X[b, i, 3] = v + (X[b, i, 0] * u0 + X[b, i, 1] * u1 + X[b, i, 2] * u2) + g_w[i] * dt
        for j in range(3):
            X[b, i, j] = Rn[i, j]
    # 3. M = rows 0:9 of F P: P + A9 P dt, A9 = [A_nav | -G9 | 0] (A_nav: skew(g) in (V, R), I in (P, V))
    g0, g1, g2 = g_w[0], g_w[1], g_w[2]
    Pb = P[b]
    for r in range(9):  # (the sums over k accumulated along rows of P: contiguous, vectorised)
        for c in range(18):
            M[r, c] = 0.0
        for k in range(6):
            g = G9[r, k]
            for c in range(18):
                M[r, c] += g * Pb[9 + k, c]
        for c in range(18):
            M[r, c] = Pb[r, c] - M[r, c] * dt
    for c in range(18):
        q0, q1, q2 = P[b, 0, c], P[b, 1, c], P[b, 2, c]
        M[3, c] += (g1 * q2 - g2 * q1) * dt  # skew(g) rows: [0, -g2, g1], [g2, 0, -g0], [-g1, g0, 0]
        M[4, c] += (g2 * q0 - g0 * q2) * dt
        M[5, c] += (g0 * q1 - g1 * q0) * dt
        for r in range(3):
            M[6 + r, c] += P[b, 3 + r, c] * dt
    # 4. P9 = M F9^T + G9 Q6 G9^T dt on the top-left block, symmetrised; the bias and misalignment rows: M's
    for r in range(9):
        for s_ in range(9):
            s = 0.0
            for k in range(6):
                s += M[r, 9 + k] * G9[s_, k]
            n = 0.0
            for k in range(6):
                n += G9[r, k] * q6[k] * G9[s_, k]
            P9[r, s_] = M[r, s_] - s * dt + n * dt
        m0, m1, m2 = M[r, 0], M[r, 1], M[r, 2]
        P9[r, 3] += (g1 * m2 - g2 * m1) * dt
        P9[r, 4] += (g2 * m0 - g0 * m2) * dt
        P9[r, 5] += (g0 * m1 - g1 * m0) * dt
        for s_ in range(3):
            P9[r, 6 + s_] += M[r, 3 + s_] * dt
    for r in range(9):
        for s_ in range(9):
            P[b, r, s_] = 0.5 * (P9[r, s_] + P9[s_, r])
        for c in range(9, 18):
            P[b, r, c] = M[r, c]
            P[b, c, r] = M[r, c]
    for k in range(9):
        P[b, 9 + k, 9 + k] += q_walk[k] * dt


@njit(cache=True)
def _cholesky_inverse(S, noise, scalar, Linv):
    """``L^-1`` into Linv (3, 3), ``S + diag(noise) = L L^T`` (lower triangle of S read), and the failure code (``OK``,
    ``NOT_PD``, ``NONFINITE``) of :func:`pdr_core.filter.fast_kernels._cholesky_inverse_checked`: with ``scalar`` the
    first pivot that is not a positive finite number decides (its per-recording form), else all three pivots
    (its batched form)."""
    p0 = S[0, 0] + noise[0]
    l00 = math.sqrt(max(p0, _TINY))
    l10, l20 = S[1, 0] / l00, S[2, 0] / l00
    p1 = S[1, 1] + noise[1] - l10 * l10
    l11 = math.sqrt(max(p1, _TINY))
    l21 = (S[2, 1] - l20 * l10) / l11
    p2 = S[2, 2] + noise[2] - l20 * l20 - l21 * l21
    l22 = math.sqrt(max(p2, _TINY))
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    Linv[0, 0], Linv[0, 1], Linv[0, 2] = m00, 0.0, 0.0
    Linv[1, 0], Linv[1, 1], Linv[1, 2] = m10, m11, 0.0
    Linv[2, 0], Linv[2, 1], Linv[2, 2] = -(l20 * m00 + l21 * m10) * m22, -l21 * m11 * m22, m22
    if scalar:
        for p in (p0, p1, p2):
            if not (0.0 < p < _INF):
                return NOT_PD if -_INF < p <= 0.0 else NONFINITE
        return OK
    if not (math.isfinite(p0) and math.isfinite(p1) and math.isfinite(p2)):
        return NONFINITE
    if p0 > 0.0 and p1 > 0.0 and p2 > 0.0:
        return OK
    return NOT_PD


@njit(cache=True)
def _update(X, bias, R_bi, P, y, R_rel, pseudo, noise, gate_chi2, scalar, codes, gated, ws):
    """The update of every recording by a 3-dim measurement ``h = (R R_rel)^T v``, in place
    (:func:`pdr_core.filter.fast._update`). Velocity mode: ``R_rel = R_il`` (B, 3, 3), ``H[V] = (R R_il)^T``; the
    paper's pseudo-measurement (``pseudo``): ``R_rel = R_bi``, and ``H[RBI] = skew(h)``. codes, gated (B,) out; a
    recording whose S fails, whose innovation is not finite (with a gate) or that is gated keeps its propagated state
    and P. Returns whether any failed or was gated. ws: the work arrays of :func:`work_arrays`."""
    B = X.shape[0]
    m33, m318, v3, dxs, reject = ws[0], ws[5], ws[6], ws[7], ws[8]
    Rwb, S, Linv, Kh = m33[8], m33[9], m33[10], m33[11]  # Kh: skew(h), H[RBI] of the pseudo-measurement (diagonal 0)
    HP, Wt, h, r, z = m318[0], m318[1], v3[0], v3[1], v3[2]
    event = False
    for b in range(B):
        for i in range(3):  # 1. R_wb = R R_rel, h = R_wb^T v, H P = R_wb^T P[V] (+ skew(h) P[RBI])
            for j in range(3):
                Rwb[i, j] = X[b, i, 0] * R_rel[b, 0, j] + X[b, i, 1] * R_rel[b, 1, j] + X[b, i, 2] * R_rel[b, 2, j]
        for j in range(3):
            h[j] = Rwb[0, j] * X[b, 0, 3] + Rwb[1, j] * X[b, 1, 3] + Rwb[2, j] * X[b, 2, 3]
        for j in range(3):
            for c in range(18):
                HP[j, c] = Rwb[0, j] * P[b, 3, c] + Rwb[1, j] * P[b, 4, c] + Rwb[2, j] * P[b, 5, c]
        if pseudo:
            Kh[0, 1], Kh[0, 2], Kh[1, 0], Kh[1, 2], Kh[2, 0], Kh[2, 1] = -h[2], h[1], h[2], -h[0], -h[1], h[0]
            for j in range(3):
                for c in range(18):
                    HP[j, c] += Kh[j, 0] * P[b, 15, c] + Kh[j, 1] * P[b, 16, c] + Kh[j, 2] * P[b, 17, c]
        for j in range(3):  # 2. S = H P H^T (+ N in the factor)
            for l in range(3):
                s = HP[j, 3] * Rwb[0, l] + HP[j, 4] * Rwb[1, l] + HP[j, 5] * Rwb[2, l]
                if pseudo:
                    s += HP[j, 15] * Kh[l, 0] + HP[j, 16] * Kh[l, 1] + HP[j, 17] * Kh[l, 2]
                S[j, l] = s
        code = _cholesky_inverse(S, noise[b], scalar, Linv)
        for j in range(3):
            r[j] = y[b, j] - h[j]
        d2 = 0.0
        for j in range(3):
            z[j] = Linv[j, 0] * r[0] + Linv[j, 1] * r[1] + Linv[j, 2] * r[2]
            d2 += z[j] * z[j]
        g = False
        if gate_chi2 < _INF and code == OK:  # 3. the gate on z^T z
            if not math.isfinite(d2):
                code = BAD_INNOVATION
            elif d2 > gate_chi2:
                g = True
        codes[b], gated[b] = code, g
        reject[b] = code != OK or g
        if reject[b]:
            event = True
            for c in range(18):
                dxs[b, c] = 0.0
            continue
        for j in range(3):  # Wt = L^-1 H P, dx = z^T Wt
            for c in range(18):
                Wt[j, c] = Linv[j, 0] * HP[0, c] + Linv[j, 1] * HP[1, c] + Linv[j, 2] * HP[2, c]
        for c in range(18):
            dxs[b, c] = z[0] * Wt[0, c] + z[1] * Wt[1, c] + z[2] * Wt[2, c]
        for i in range(18):  # 4. P - K S K^T = P - Wt^T Wt
            for j in range(18):
                P[b, i, j] -= Wt[0, i] * Wt[0, j] + Wt[1, i] * Wt[1, j] + Wt[2, i] * Wt[2, j]
    if event:
        all_rejected = True
        for b in range(B):
            all_rejected = all_rejected and reject[b]
        if all_rejected:  # nothing retracted (as the NumPy path)
            return True
    for b in range(B):  # the rejected recordings are retracted by zero (re-orthonormalised), as in the NumPy path
        _retract(X, bias, R_bi, b, dxs[b], ws)
    return event


@njit(cache=True, nogil=True)
def work_arrays(B):
    """The work arrays of one loop over B recordings (allocated once; every entry read is written first, but for the
    zero diagonal of the skew matrix ws[0][11])."""
    return (np.zeros((12, 3, 3)), np.empty((3, 5)), np.zeros((9, 6)), np.empty((9, 18)), np.empty((9, 9)),
            np.empty((2, 3, 18)), np.empty((3, 3)), np.zeros((B, 18)), np.zeros(B, dtype=np.bool_))


@njit(cache=True, nogil=True)
def check_and_record(i, X, bias, R_bi, P, floor, R_out, v_out, p_out, R_bi_out, bias_out, P_diag):
    """The covariance check after step i (every diagonal entry at least the floor, their sum finite); where it passes
    for every recording, the step's outputs recorded. Returns whether it passed."""
    B = X.shape[0]
    for b in range(B):
        s, low = 0.0, False
        for k in range(18):
            d = P[b, k, k]
            s += d
            if not d >= floor:
                low = True
        if low or not s < _INF:
            return False
    for b in range(B):
        for r in range(3):
            for c in range(3):
                R_out[i, b, r, c] = X[b, r, c]
                R_bi_out[i, b, r, c] = R_bi[b, r, c]
            v_out[i, b, r] = X[b, r, 3]
            p_out[i, b, r] = X[b, r, 4]
        for k in range(6):
            bias_out[i, b, k] = bias[b, k]
        for k in range(18):
            P_diag[i, b, k] = P[b, k, k]
    return True


@njit(cache=True)
def _aid_row(X, bias, R_bi, P, H, innovation, var, at, gate_sigmas, take, gated, K, Ss, PH, dx, ws):
    """:func:`aid_row` with its work arrays: K (B, 18), Ss (B,), PH, dx (18,), ws (:func:`work_arrays`)."""
    B = X.shape[0]
    any_take = False
    for b in range(B):
        s = 0.0
        for i in range(18):
            t = 0.0
            for j in range(18):
                t += P[b, i, j] * H[b, j]
            PH[i] = t
            s += t * H[b, i]
        s += var[b]
        inn = innovation[b]
        ok = at[b] and math.isfinite(inn) and math.isfinite(s) and s > 0.0
        inside = inn * inn <= gate_sigmas[b] * gate_sigmas[b] * s
        take[b] = ok and inside
        gated[b] = ok and not inside
        Ss[b] = 0.0
        for i in range(18):
            K[b, i] = 0.0
        if take[b]:
            any_take = True
            Ss[b] = s
            for i in range(18):
                K[b, i] = PH[i] / s
    if not any_take:
        return False
    for b in range(B):
        for i in range(18):
            ks = K[b, i] * Ss[b]
            for j in range(18):
                P[b, i, j] -= ks * K[b, j]
        inn = innovation[b] if take[b] else 0.0
        for i in range(18):
            dx[i] = K[b, i] * inn
        _retract(X, bias, R_bi, b, dx, ws)
    return True


@njit(cache=True, nogil=True)
def aid_row(X, bias, R_bi, P, H, innovation, var, at, gate_sigmas, take, gated):
    """One scalar aid row (:mod:`pdr_core.model.aids`) of every recording, in place: the arithmetic of
    :func:`pdr_core.filter.measurements.row_gain`, then ``P -= S K K^T`` and the retraction by ``K (y - h)`` where
    taken (every recording is retracted, by zero where not taken, when any takes it). H (B, 18), innovation, var,
    gate_sigmas (B,), at (B,) bool; take, gated (B,) bool out. (The row of an aid whose ``predict`` is Python; the
    shipped aids' rows are :func:`aid_updates`.)"""
    B = X.shape[0]
    return _aid_row(X, bias, R_bi, P, H, innovation, var, at, gate_sigmas, take, gated, np.zeros((B, 18)), np.zeros(B),
                    np.empty(18), np.empty(18), work_arrays(B))


# the shipped aids (pdr_core.model.aids), by kind: their prediction compiled (aid_updates)
AID_YAW = 0  # DeviceYaw: the phone's heading
AID_STEPS = 1  # StepSpeed: the speed from the steps, or zero horizontal velocity at rest
_TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True)
def aid_work(B):
    """The work arrays of :func:`aid_updates` for B recordings: H (B, 18), innovation, var, gate (B,), at (B,) bool,
    take, gated (B,) bool, K (B, 18), S (B,), PH, dx (18,)."""
    return (np.zeros((B, 18)), np.empty(B), np.empty(B), np.empty(B), np.zeros(B, dtype=np.bool_), np.zeros(B, dtype=np.bool_),
            np.zeros(B, dtype=np.bool_), np.zeros((B, 18)), np.zeros(B), np.empty(18), np.empty(18))


@njit(cache=True, error_model="numpy")
def _yaw_predict(X, e, yaw, H, innovation, var, gate):
    """:meth:`pdr_core.model.aids.DeviceYaw.predict` (and its ``gate_sigmas``) of every recording at update e into
    H (B, 18), innovation, var, gate (B,): ``M = R_wi R_di^T``, ``h = atan2(M10 - M01, M00 + M11)``, the innovation
    ``yaw0 - h`` wrapped to [-pi, pi)."""
    at, R_di, yaw0, var_rad2, gate_sigmas, recover_after, gated_run = yaw[0], yaw[1], yaw[2], yaw[3], yaw[4], yaw[5], yaw[6]
    B = X.shape[0]
    for b in range(B):
        D = R_di[b, e]
        m00 = X[b, 0, 0] * D[0, 0] + X[b, 0, 1] * D[0, 1] + X[b, 0, 2] * D[0, 2]
        m01 = X[b, 0, 0] * D[1, 0] + X[b, 0, 1] * D[1, 1] + X[b, 0, 2] * D[1, 2]
        m10 = X[b, 1, 0] * D[0, 0] + X[b, 1, 1] * D[0, 1] + X[b, 1, 2] * D[0, 2]
        m11 = X[b, 1, 0] * D[1, 0] + X[b, 1, 1] * D[1, 1] + X[b, 1, 2] * D[1, 2]
        m20 = X[b, 2, 0] * D[0, 0] + X[b, 2, 1] * D[0, 1] + X[b, 2, 2] * D[0, 2]
        m21 = X[b, 2, 0] * D[1, 0] + X[b, 2, 1] * D[1, 1] + X[b, 2, 2] * D[1, 2]
        a = m10 - m01
        c = m00 + m11
        r2 = a * a + c * c
        for k in range(18):
            H[b, k] = 0.0
        H[b, 0] = (a * m21 - c * m20) / r2
        H[b, 1] = -(c * m21 + a * m20) / r2
        H[b, 2] = 1.0
        h = math.atan2(a, c)
        innovation[b] = (yaw0[b] - h + math.pi) % _TWO_PI - math.pi
        var[b] = var_rad2
        gate[b] = _INF if (recover_after > 0 and gated_run[b] >= recover_after) else gate_sigmas


@njit(cache=True)
def _yaw_count(yaw, take, gated):
    """:meth:`pdr_core.model.aids.DeviceYaw.count`, in place: the counts and the gate's recovery count."""
    recover_after, gated_run, n_used, n_gated = yaw[5], yaw[6], yaw[7], yaw[8]
    k = recover_after
    for b in range(take.shape[0]):
        n_used[b, 0] += 1 if take[b] else 0
        n_gated[b, 0] += 1 if gated[b] else 0
        if k <= 0:
            continue
        r = gated_run[b]
        recovering = r >= k
        if gated[b]:
            r = r + 1
        elif take[b] and not recovering:
            r = 0
        elif take[b] and recovering:
            r = r + 1
        gated_run[b] = 0 if r >= 2 * k else r


@njit(cache=True, error_model="numpy")
def _nan_to_num(x):
    """``np.nan_to_num`` of one number: NaN 0, infinities the largest finite number of their sign."""
    if x != x:
        return 0.0
    if x == _INF:
        return 1.7976931348623157e308
    if x == -_INF:
        return -1.7976931348623157e308
    return x


@njit(cache=True, error_model="numpy")
def _steps_predict(X, e, j, steps, H, innovation, var, gate):
    """:meth:`pdr_core.model.aids.StepSpeed.predict` of row j of every recording at update e into H (B, 18),
    innovation, var, gate (B,): ``h = a^T v_w``; row 0 along the network's direction ``a = R_wi R_dir x`` (``H[R] = 0``)
    where it gave one, else along the estimate's horizontal velocity (``H[R] = (v x a)^T``), skipped (innovation NaN)
    when that is under the minimum speed, or ``v_x = 0`` at rest; row 1 ``v_y = 0`` at rest. ``H[V] = a^T``."""
    still_a, dir_ok, R_dir, speed_m_s, var_a, gate_sigmas, min_speed = steps[1], steps[2], steps[3], steps[4], steps[5], steps[6], steps[9]
    B = X.shape[0]
    for b in range(B):
        v0, v1, v2 = X[b, 0, 3], X[b, 1, 3], X[b, 2, 3]
        still = still_a[b, e]
        speed = math.hypot(v0, v1)
        along_net = j == 0 and (not still) and dir_ok[b, e]
        a0, a1, a2 = 0.0, 0.0, 0.0
        if j == 0:
            if still:
                a0, a1 = 1.0, 0.0
            else:
                a0, a1 = v0 / speed, v1 / speed
            if along_net:
                D = R_dir[b, e]
                a0 = X[b, 0, 0] * D[0, 0] + X[b, 0, 1] * D[1, 0] + X[b, 0, 2] * D[2, 0]
                a1 = X[b, 1, 0] * D[0, 0] + X[b, 1, 1] * D[1, 0] + X[b, 1, 2] * D[2, 0]
                a2 = X[b, 2, 0] * D[0, 0] + X[b, 2, 1] * D[1, 0] + X[b, 2, 2] * D[2, 0]
        else:
            a1 = 1.0
        a0, a1, a2 = _nan_to_num(a0), _nan_to_num(a1), _nan_to_num(a2)
        h = a0 * v0 + a1 * v1 + a2 * v2
        y = 0.0 if still else speed_m_s[b, e]
        inn = y - h
        if j == 0 and not (still or along_net or speed >= min_speed):
            inn = math.nan  # no direction to measure a speed along: no update (neither taken nor gated)
        for k in range(18):
            H[b, k] = 0.0
        if not along_net:
            H[b, 0] = v1 * a2 - v2 * a1
            H[b, 1] = v2 * a0 - v0 * a2
            H[b, 2] = v0 * a1 - v1 * a0
        H[b, 3], H[b, 4], H[b, 5] = a0, a1, a2
        innovation[b] = inn
        var[b] = var_a[b, e]
        gate[b] = gate_sigmas


@njit(cache=True, nogil=True)
def aid_updates(e, X, bias, R_bi, P, kinds, yaw, steps, gated_any, aw, ws):
    """The shipped aids' rows at velocity update e (:mod:`pdr_core.model.aids`), in place, in the order of ``kinds``
    (``AID_YAW``, ``AID_STEPS``): each row's prediction, its update (:func:`_aid_row`) and the aid's counts, as
    :func:`pdr_core.filter.fast._aid_updates` with the aids' own ``predict`` and ``count``. A row that no recording
    measures at e is skipped (nothing taken, gated or counted). gated_any (B,) bool out: the recordings an aid row
    gated. Returns whether any was gated.

    yaw: the heading aid's ``(at (B, E, 1), R_di (B, E, 3, 3), yaw0 (B,), var, gate, recover_after, gated_run (B,),
    n_used, n_gated (B, 1))``; steps: the step aid's ``(at (B, E, 2), still, dir_ok (B, E), R_dir (B, E, 3, 3),
    speed, var (B, E), gate, n_used, n_gated (B, 2), min_speed)`` (:func:`pdr_core.filter.fast.compiled_aids`); aw:
    :func:`aid_work`, ws: :func:`work_arrays`."""
    H, innovation, var, gate, at, take, gated, K, Ss, PH, dx = aw
    B = X.shape[0]
    for b in range(B):
        gated_any[b] = False
    any_gated = False
    for kind in kinds:
        if kind == AID_YAW:
            at_a, rows = yaw[0], 1
        else:
            at_a, rows = steps[0], 2
        for j in range(rows):
            some = False
            for b in range(B):
                at[b] = at_a[b, e, j]
                some = some or at[b]
            if not some:
                continue
            if kind == AID_YAW:
                _yaw_predict(X, e, yaw, H, innovation, var, gate)
            else:
                _steps_predict(X, e, j, steps, H, innovation, var, gate)
            _aid_row(X, bias, R_bi, P, H, innovation, var, at, gate, take, gated, K, Ss, PH, dx, ws)
            if kind == AID_YAW:
                _yaw_count(yaw, take, gated)
            else:
                n_used, n_gated = steps[7], steps[8]
                for b in range(B):
                    n_used[b, j] += 1 if take[b] else 0
                    n_gated[b, j] += 1 if gated[b] else 0
            for b in range(B):
                if gated[b]:
                    gated_any[b] = True
                    any_gated = True
    return any_gated


@njit(cache=True, nogil=True)
def velocity_steps(i, phase, e, X, bias, R_bi, P, gyro_T, acc_T, dt_T, noise_T, ends, y_T, R_il_T, y_bad, hand_over,
                   g_w, q6, q_walk, floor, gate_chi2, scalar, R_out, v_out, p_out, R_bi_out, bias_out, P_diag, y_meas,
                   codes, gated, kinds, yaw, steps, stop, n_gated):
    """The velocity mode's samples ``i..L-1`` of a piece, in place, until Python has work. Returns ``(status, i, e)``:
    the status (``DONE``, ``Y_BAD``, ``AFTER_UPDATE``, ``CHECK``), the step it stopped at and the next update.

    phase 0 starts at step i's propagation; 1 at its update (propagated, its non-finite measured values dealt
    with). State X (B, 3, 5), bias (B, 6), R_bi (B, 3, 3), P (B, 18, 18); inputs of each step gyro_T, acc_T
    (L, B, 3), dt_T (L, B), noise_T (L, B, 3); the updates at steps ``ends`` (E,) with y_T (E, B, 3) (finite),
    R_il_T (E, B, 3, 3), y_bad (E,) (some recording's measured values not finite), hand_over (E,) (rows of an aid
    whose ``predict`` is Python after it); the outputs (L, B, ...) of the piece; codes, gated (B,): the last update's.
    The shipped aids (``kinds``, ``yaw``, ``steps``: :func:`aid_updates`; ``kinds`` empty: none) are updated here
    after a velocity update that neither failed nor was gated, and the recordings they gate are counted into
    n_gated (B,) where still running (``stop`` (B,) < 0), as the NumPy loop's health log; after an update that
    failed or was gated Python does them (``AFTER_UPDATE``).
    """
    L, B = gyro_T.shape[0], gyro_T.shape[1]
    E = ends.shape[0]
    ws = work_arrays(B)
    aw = aid_work(B)
    aid_gated = np.zeros(B, dtype=np.bool_)
    next_end = ends[e] if e < E else -1
    while i < L:
        if phase == 0:
            for b in range(B):
                _propagate(X, bias, P, b, gyro_T[i, b], acc_T[i, b], dt_T[i, b], g_w, q6, q_walk, ws)
        if i == next_end:
            if phase == 0 and y_bad[e]:
                return Y_BAD, i, e
            event = _update(X, bias, R_bi, P, y_T[e], R_il_T[e], False, noise_T[i], gate_chi2, scalar, codes, gated, ws)
            e += 1
            if event or hand_over[e - 1]:
                return AFTER_UPDATE, i, e
            if kinds.shape[0] and aid_updates(e - 1, X, bias, R_bi, P, kinds, yaw, steps, aid_gated, aw, ws):
                for b in range(B):
                    if aid_gated[b] and stop[b] < 0:
                        n_gated[b] += 1
            for b in range(B):
                for j in range(3):
                    y_meas[i, b, j] = y_T[e - 1, b, j]
            next_end = ends[e] if e < E else -1
        phase = 0
        if not check_and_record(i, X, bias, R_bi, P, floor, R_out, v_out, p_out, R_bi_out, bias_out, P_diag):
            return CHECK, i, e
        i += 1
    return DONE, L, e


@njit(cache=True, nogil=True)
def paper_steps(i, X, bias, R_bi, P, gyro_T, acc_T, dt_T, noise_T, p_ext, span_T, y0_initial, n0, K, speed_cap, g_w, q6,
                q_walk, floor, gate_chi2, scalar, R_out, v_out, R_bi_out, bias_out, P_diag, y_meas, codes, gated):
    """The paper mode's samples ``i..L-1`` of a piece, in place, until Python has work: each step propagated, then
    updated by the body-velocity pseudo-measurement ``[v_fw, 0, 0]`` (v_fw: the horizontal distance to the position
    recorded K samples back over the time between them, capped at speed_cap; ``y0_initial`` (B,) while the run has
    fewer than K samples, n0 the run's sample of the piece's first). Returns ``(status, i)``: ``DONE``,
    ``AFTER_UPDATE`` (step i updated, some recording failed or was gated; not checked, not recorded) or ``CHECK``.

    p_ext (K + L, B, 3): the K positions before the piece, then the piece's (written here); span_T (L, B) the time
    from sample n - K to n; y_meas[i, :, 0] is written at every step (the measured speed).
    """
    L, B = gyro_T.shape[0], gyro_T.shape[1]
    ws = work_arrays(B)
    y = np.zeros((B, 3))
    p_out = p_ext[K:]
    while i < L:
        for b in range(B):
            _propagate(X, bias, P, b, gyro_T[i, b], acc_T[i, b], dt_T[i, b], g_w, q6, q_walk, ws)
            if n0 + i >= K:
                d0, d1 = X[b, 0, 4] - p_ext[i, b, 0], X[b, 1, 4] - p_ext[i, b, 1]
                y[b, 0] = min(math.hypot(d0, d1) / span_T[i, b], speed_cap)
            else:
                y[b, 0] = y0_initial[b]
            y_meas[i, b, 0] = y[b, 0]
        if _update(X, bias, R_bi, P, y, R_bi, True, noise_T[i], gate_chi2, scalar, codes, gated, ws):
            return AFTER_UPDATE, i
        if not check_and_record(i, X, bias, R_bi, P, floor, R_out, v_out, p_out, R_bi_out, bias_out, P_diag):
            return CHECK, i
        i += 1
    return DONE, L


@njit(cache=True)
def _quaternion(R, q):
    """Rotation matrix R (3, 3) -> unit quaternion w x y z into q (4,), w >= 0: the numbers of
    :func:`pdr_core.filter.lie.rot_to_quat` (Shepperd's method: the candidate of the largest of the trace and the
    diagonal, the first on ties or NaN, as ``np.argmax``)."""
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    k, best = 0, tr
    if tr == tr:
        for idx, val in ((1, m00), (2, m11), (3, m22)):
            if val != val:
                k = idx
                break
            if val > best:
                k, best = idx, val
    if k == 0:
        q[0], q[1], q[2], q[3] = 1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    elif k == 1:
        q[0], q[1], q[2], q[3] = R[2, 1] - R[1, 2], 1 + m00 - m11 - m22, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]
    elif k == 2:
        q[0], q[1], q[2], q[3] = R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 - m00 + m11 - m22, R[1, 2] + R[2, 1]
    else:
        q[0], q[1], q[2], q[3] = R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - m00 - m11 + m22
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[0] / n < 0 else 1.0
    for j in range(4):
        q[j] = sign * (q[j] / n)


@njit(cache=True, nogil=True)
def outputs(R_out, R_bi_out, v_w, q_wi, q_bi, v_body):
    """The derived outputs of a piece, batch-major: ``q_wi``, ``q_bi`` (B, L, 4) of the time-major R_out, R_bi_out
    (L, B, 3, 3) (:func:`_quaternion`) and the body-frame velocity ``v_body = (R_wi R_bi)^T v_w`` (B, L, 3) of v_w
    (B, L, 3) (:func:`pdr_core.filter.inputs.body_velocity`)."""
    L, B = R_out.shape[0], R_out.shape[1]
    Rwb = np.empty((3, 3))
    for i in range(L):
        for b in range(B):
            R, Rc = R_out[i, b], R_bi_out[i, b]
            _quaternion(R, q_wi[b, i])
            _quaternion(Rc, q_bi[b, i])
            for r in range(3):
                for c in range(3):
                    Rwb[r, c] = R[r, 0] * Rc[0, c] + R[r, 1] * Rc[1, c] + R[r, 2] * Rc[2, c]
            for j in range(3):
                v_body[b, i, j] = Rwb[0, j] * v_w[b, i, 0] + Rwb[1, j] * v_w[b, i, 1] + Rwb[2, j] * v_w[b, i, 2]
