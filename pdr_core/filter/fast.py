"""The filter loop of :func:`pdr_core.filter.loop.run_filter` for the body-velocity pseudo-measurement and the
learned velocity measurement, fast. (Over 600 lines on purpose: one loop whose step, block and piece paths share
their work arrays; its small kernels are in :mod:`pdr_core.filter.fast_kernels`.)

Where to enter: :meth:`FastFilter.advance` runs one piece of B recordings in these steps, one method each:

1. :meth:`~FastFilter._prepare_piece`: the inputs checked and made time-major, the output buffers (:class:`_Piece`);
   the run's state and work arrays (:class:`_FilterArrays`) at its first piece;
2. :meth:`~FastFilter._run_steps`: the per-step ``record`` and ``check`` (:meth:`~FastFilter._recorders`), then the
   path by the mode and the configuration: paper mode, :meth:`~FastFilter._paper_steps` (NumPy) or
   :meth:`~FastFilter._compiled_paper_piece`; velocity mode, :meth:`~FastFilter._velocity_piece`, which picks
   :meth:`~FastFilter._compiled_piece` (``cfg.backend``), :meth:`~FastFilter._preintegrated_piece`
   (``cfg.numpy_block_max_b``, ``cfg.numpy_preintegrate``: :meth:`~FastFilter._propagate_blocks`,
   :meth:`~FastFilter._record_block_states`, :meth:`~FastFilter._inner_diagonals_checked`) or
   :meth:`~FastFilter._stepped_piece`, each with :meth:`~FastFilter._velocity_update` at the windows' ends;
3. :meth:`~FastFilter._hold_between_updates` (velocity mode, ``cfg.p_diag_every_sample`` false);
4. :meth:`~FastFilter._carry_over`: what the next piece reads;
5. :meth:`~FastFilter._finish_piece`: the outputs (:meth:`~FastFilter._blank_stopped`,
   :meth:`~FastFilter._rotation_outputs`, :meth:`~FastFilter._inter_positions`).

The maths of one step are module functions: :func:`_propagate`, :func:`_update` (with :func:`_retract`), the blocks
:func:`_propagate_block_checked` and :func:`_propagate_block`, the aids :func:`_aid_updates`.

Same recursions, same outputs (to rounding error) as the per-step reference (``run_filter(..., fast=False)``,
built from :mod:`pdr_core.filter.iekf` and :mod:`pdr_core.filter.measurements`), computed with the structure of the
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
- velocity mode: the steps between two updates are one block, taken by preintegration
  (:mod:`pdr_core.filter.preintegration`, :func:`_propagate_block`): the states of its steps as prefix products
  of 6 x 6 step matrices (a Hillis-Steele scan), the covariance at its end in closed form (one product with the
  stacked noise factors), then the update; the covariance inside the blocks is recovered after the piece's loop,
  for all its blocks at once; a check that fails inside a block (a floor, a stop) redoes the piece with the
  previous block path (:func:`_propagate_block_checked`: each inner step checked as it is computed, step by step
  from where one fails), and the run stays on it; within 1e-12 of the step-by-step recursion;
- the small kernels (exponentials, the 3 x 3 Cholesky inverse) are in :mod:`pdr_core.filter.fast_kernels`;
- all B recordings advance in lockstep; work arrays are allocated once and updated in place;
- :class:`FastFilter` runs the recordings piece after piece (the last K positions of the speed window, the last
  sample's inputs, the velocity and Inter position cross the boundary; in the velocity mode the block still open
  at a piece's end, recomputed whole from its start in the next piece), with the same numbers as one piece.

``cfg.backend`` chooses the loop of both modes: this module's NumPy loop (``"numpy"``, the reference) or the compiled
one of :mod:`pdr_core.filter.compiled` (``"numba"``; ``"auto"``: where numba is installed), which this module drives
(:meth:`FastFilter._compiled_piece`, :meth:`FastFilter._compiled_paper_piece`) with the same bookkeeping.

Numerical safety (``docs/errors.md``, "Divergence"), the checks of :func:`pdr_core.filter.loop.filter_step`
without extra products: a pivot of the closed-form Cholesky factor of S that is not a positive finite number
refuses the update; with a finite ``cfg.gate_chi2`` the Mahalanobis distance squared is ``z^T z`` of the
``z = L^-1 (y - h)`` the update computes anyway; the diagonal of P is checked after each step by one conversion
to Python floats (its minimum against ``cfg.p_floor``, its sum finite).
"""

from __future__ import annotations

import warnings

import numpy as np

from pdr_core.config import STATE_DIM, ErrorState, FilterConfig
from pdr_core.filter.iekf import BAD_INNOVATION, NONFINITE, NOT_PD, OK, FilterHealth, HealthLog, State
from pdr_core.filter.lie import rot_to_quat
from pdr_core.filter.inputs import FilterOutput, body_velocity, mask_stopped, prepare_inputs
from pdr_core.filter.fast_kernels import (
    _HAT, _I3, _INF, _SCALAR_MAX_B, _cholesky_inverse_checked, _hat_pair_transposed, _so3_exp, _so3_exp_jacobian,
)
from pdr_core.filter.measurements import speed_window_samples
from pdr_core.filter.preintegration import PreintWork, block_constants, inner_diagonals, propagate_to_end

_VP = slice(ErrorState.V.start, ErrorState.P.stop)  # velocity and position, contiguous in the layout
_BIAS = slice(ErrorState.BG.start, ErrorState.BA.stop)  # gyro and accelerometer biases, contiguous in the layout


_HAT_PAIR_T = _hat_pair_transposed()
# error-state components seen by the measurement (velocity, misalignment), and the two rotation corrections
_MEAS_IDX = np.r_[np.arange(STATE_DIM)[ErrorState.V], np.arange(STATE_DIM)[ErrorState.RBI]]
_ROT_IDX = np.r_[np.arange(STATE_DIM)[ErrorState.R], np.arange(STATE_DIM)[ErrorState.RBI]]
# samples converted at once at the end (bounds the temporaries of rot_to_quat)
_CHUNK = 65536
# velocity mode, NumPy loop: every run of steps between two updates is propagated as a block (all of them, so that a
# piece boundary inside a run changes no number) for up to cfg.numpy_block_max_b recordings (0: never): the block's
# products are larger, which pays where NumPy's per-call cost dominates (per recording-step, B = 1: 14 against 43
# us; B = 4: 12 against 16; B = 8: 10 against 9; B = 16: 9.5 against 7.7); by preintegration where
# cfg.numpy_preintegrate (pdr_core.filter.preintegration; false: the previous block path, each inner step checked as
# it is computed, which is also the fallback; benchmarks compare the two)


def compiled_module(cfg: FilterConfig):
    """The compiled loop (:mod:`pdr_core.filter.compiled`) where ``cfg.backend`` asks for it ("numba", or "auto"
    with numba installed), else None (the NumPy loop of this module)."""
    if cfg.backend == "numpy":
        return None
    try:
        from pdr_core.filter import compiled
    except ImportError:
        if cfg.backend == "numba":
            raise
        return None
    return compiled


# --- the filter step ---------------------------------------------------------------------------------------------
class _FilterArrays:
    """State and work arrays of one run (B recordings), allocated once and updated in place (``fa`` in this module).

    The state: ``X`` (B, 3, 5) ``[R_wi | v_w | p_w]`` (world frame; m/s, m), ``bias`` (B, 6) ``[bg (rad/s) | ba
    (m/s^2)]`` (IMU frame), ``R_bi`` (B, 3, 3) the misalignment, ``P`` (B, 18, 18) the error-state covariance
    (layout :class:`~pdr_core.config.ErrorState`) with ``P_diag`` a view of its diagonal. The rest are work arrays.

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
        self.checked_blocks: dict[int, _CheckedBlockArrays] = {}  # work arrays of _propagate_block_checked, by block length

    def checked_block(self, n: int) -> "_CheckedBlockArrays":
        """The work arrays for a block of n steps (made once per length)."""
        blk = self.checked_blocks.get(n)
        if blk is None:
            blk = self.checked_blocks[n] = _CheckedBlockArrays(n, self.P.shape[0], self.g_w)
        return blk


class _CheckedBlockArrays:
    """Work arrays of :func:`_propagate_block_checked` for blocks of n steps of B recordings; their constant entries (zeros,
    identities, gravity) are set once, every other entry is overwritten by each block."""

    def __init__(self, n: int, B: int, g_w: np.ndarray | None) -> None:
        D, M = STATE_DIM, n * B
        self.Y = np.zeros((n, B, 6, 5))  # [[exp, u dt, 0], [0, 1, dt], [0, 0, 1], [0, dt, 0]] (last row: gravity)
        self.Y[:, :, 3, 3] = self.Y[:, :, 4, 4] = 1.0
        self.Xs = np.empty((n + 1, B, 3, 6))  # Xs[s, :, :, :5]: the state before step s; column 5: gravity
        self.Xs[:, :, :, 5] = 0.0 if g_w is None else g_w
        self.XsT = np.zeros((M, 3, 9))
        self.XsT[:, :, :3] = _I3
        self.G9t = np.zeros((M, 6, 9))
        self.L = np.zeros((M, D, 15))  # noise factor, Q_d = L L^T
        self.FQ = np.zeros((M, 2 * D, D))  # [[F^T], [Q_d]]; F^T's columns 9: are [0; I]
        self.FQ[:, :9, :9] = np.eye(9)
        self.FQ[:, 9:D, 9:] = np.eye(D - 9)
        self.F9t = self.FQ[:, :D, :9]  # a view: F^T's R V P columns
        self.FP = np.empty((B, D, 2 * D))  # [F P | I]
        self.FP[:, :, D:] = np.eye(D)
        self.Ps = np.empty((n + 1, B, D, D))


def _noise_jacobian_T(X: np.ndarray, XsT: np.ndarray, G9t: np.ndarray) -> None:
    """G^T at the prior states X (M, 3, 5), into G9t (M, 6, 9): ``G^T[GYRO] = R^T [I | skew(v)^T | skew(p)^T]``,
    ``G^T[ACC, V] = R^T``. XsT (M, 3, 9) is a work array whose first three columns hold I; the other entries of
    G9t stay zero."""
    M = X.shape[0]
    R = X[:, :, :3]
    XsT[:, :, 3:] = (X[:, :, 3:].reshape(M, 6) @ _HAT_PAIR_T).reshape(M, 3, 6)
    np.matmul(R.mT, XsT, out=G9t[:, :3])
    G9t[:, 3:, 3:6] = R.mT


def _transition_T(fa: _FilterArrays, G9t: np.ndarray, dt3: np.ndarray, F9t: np.ndarray) -> None:
    """F^T = I + A^T dt in its R V P columns, into F9t (M, 18, 9) whose rows 0:9 hold I: A[0:9, BG:BA+3] = -G9
    (gyro, acc columns), A[P, V] = I, A[V, R] = skew(g). dt3 (M, 1, 1)."""
    np.multiply(G9t, -dt3, out=F9t[:, _BIAS])
    F9t[:, ErrorState.V, ErrorState.P] = _I3 * dt3
    if fa.g_w is not None:
        F9t[:, ErrorState.R, ErrorState.V] = fa.skew_g_T * dt3


def _propagate(fa: _FilterArrays, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, dt_s: np.ndarray) -> None:
    """Propagation of the state and covariance over one step, in place (method.md, "Propagation").

    gyro_rad_s, acc_m_s2 (B, 3) of the previous sample; dt_s (B, 1).
    """
    # 1. noise Jacobian at the prior state
    _noise_jacobian_T(fa.X, fa.XsT, fa.G9t)
    # 2. state: R+ = R exp((w - bg) dt), v+ = v + (R (a - ba) + g) dt, p+ = p + v dt, as X+ = X Y
    phi = (gyro_rad_s - fa.bias[:, :3]) * dt_s
    fa.Y[:, :3, :3] = _so3_exp_jacobian(phi[:, None])[0][:, 0] if phi.shape[0] <= _SCALAR_MAX_B else _so3_exp(phi)
    fa.Y[:, :3, 3] = (acc_m_s2 - fa.bias[:, 3:]) * dt_s
    fa.Y[:, 3, 4] = dt_s[:, 0]
    X = fa.X @ fa.Y
    if fa.g_w is not None:
        X[:, :, 3] += fa.g_w * dt_s
    fa.X = X
    # 3. F^T
    dt3 = dt_s[:, :, None]
    _transition_T(fa, fa.G9t, dt3, fa.F9t)
    # 4. P = F P F^T + G Q G^T dt; F differs from I in rows 0:9 only, G Q G^T dt is G9 Q6 G9^T dt plus the walks
    P = fa.P
    M = fa.F9t.mT @ P  # rows 0:9 of F P (rows 9:18 are those of P)
    P9 = M @ fa.F9t
    P9 += (fa.G9t * (fa.q6 * dt3)).mT @ fa.G9t
    np.add(P9, P9.mT, out=P[:, :9, :9])
    P[:, :9, :9] *= 0.5
    P[:, :9, 9:] = M[:, :, 9:]
    P[:, 9:, :9] = M[:, :, 9:].mT
    fa.walk_diag += fa.q_walk * dt_s


def _propagate_block(fa: _FilterArrays, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, cst: tuple, work: PreintWork) -> tuple[np.ndarray, np.ndarray]:
    """One velocity-mode block from the state of ``fa`` by preintegration (:func:`pdr_core.filter.preintegration.propagate_to_end`):
    the states ``Z`` (n + 1, B, 3, 6) and the covariance after the last step (not symmetrised); ``fa`` unchanged."""
    return propagate_to_end(fa.X, fa.bias, fa.P, gyro_rad_s, acc_m_s2, cst, work)


def _propagate_block_checked(fa: _FilterArrays, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, dt_s: np.ndarray, R_out, v_out, p_out, P_diag_out, symmetrise: bool) -> None:
    """:func:`_propagate` over n steps without a measurement between them, in place, recording the state and the
    diagonal of P after each step into the (n, B, ...) outputs.

    gyro_rad_s, acc_m_s2 (n, B, 3), dt_s (n, B, 1). The biases do not change within the block, so the
    exponentials, the noise Jacobians and ``G Q G^T dt`` of all n steps are computed at once; only the state
    product and the covariance recursion go step by step. ``symmetrise``: P is made symmetric after the last step
    (before an update); a block cut by the end of a piece is not, so that the next piece continues it with the
    numbers of one piece.
    """
    n, B = gyro_rad_s.shape[:2]
    blk = fa.checked_block(n)
    # 1. the states: X_{s+1} = [X_s | g] [[Y_s], [0 0 0 dt 0]] (X Y plus g dt on v, one product a step)
    Y = blk.Y
    Y[:, :, :3, :3] = _so3_exp(((gyro_rad_s - fa.bias[:, :3]) * dt_s).reshape(n * B, 3)).reshape(n, B, 3, 3)
    Y[:, :, :3, 3] = (acc_m_s2 - fa.bias[:, 3:]) * dt_s
    Y[:, :, 3, 4] = Y[:, :, 5, 3] = dt_s[..., 0]
    Xs = blk.Xs
    Xs[0, :, :, :5] = fa.X
    for k in range(n):
        np.matmul(Xs[k], Y[k], out=Xs[k + 1, :, :, :5])
    fa.X = Xs[n, :, :, :5].copy()
    R_out[:], v_out[:], p_out[:] = Xs[1:, :, :, :3], Xs[1:, :, :, 3], Xs[1:, :, :, 4]
    # 2. noise Jacobians at the prior states and F^T, all steps at once (as _propagate)
    _noise_jacobian_T(Xs[:n, :, :, :5].reshape(n * B, 3, 5), blk.XsT, blk.G9t)
    dt3 = dt_s.reshape(n * B, 1, 1)
    _transition_T(fa, blk.G9t, dt3, blk.F9t)
    # 3. P = F P F^T + Q_d, two products a step: [F P | I] (F P written into a buffer whose right half is the
    # identity) times [[F^T], [Q_d]] (Q_d = L L^T of all steps in one call; L: the 9 x 6 noise factor G9 sqrt(q dt)
    # and the random walks' standard deviations). F's identity rows and zero blocks are exact in the products. P is
    # symmetrised once, before the update.
    D = STATE_DIM
    L, FQ = blk.L, blk.FQ
    np.multiply(blk.G9t.mT, np.sqrt(fa.q6 * dt3).mT, out=L[:, :9, :6])
    L.reshape(n * B, D * 15)[:, 9 * 15 + 6 :: 16] = np.sqrt(fa.q_walk * dt_s).reshape(n * B, 9)
    np.matmul(L, L.mT, out=FQ[:, D:])
    FQn = FQ.reshape(n, B, 2 * D, D)
    F = np.ascontiguousarray(FQn[:, :, :D].mT)
    FP, Ps = blk.FP, blk.Ps
    Ps[0] = fa.P
    for k in range(n):
        np.matmul(F[k], Ps[k], out=FP[:, :, :D])
        np.matmul(FP, FQn[k], out=Ps[k + 1])
    P = fa.P
    P[:] = Ps[n]
    P_diag_out[:] = np.diagonal(Ps[1:], axis1=2, axis2=3)
    if symmetrise:
        np.add(P, P.mT.copy(), out=P)
        P *= 0.5


def _update(
    fa: _FilterArrays, y: np.ndarray, noise_diag: np.ndarray, R_il: np.ndarray | None = None, gate_chi2: float = _INF
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Update with the measured ``y`` (B, 3) and variances ``noise_diag`` (B, 3), in place.

    Paper (``R_il`` None; method.md, "Pseudo-measurements"): ``h = (R R_bi)^T v``, ``H[V] = (R R_bi)^T``,
    ``H[RBI] = skew(h)``. Velocity mode (:mod:`pdr_core.model.velocity`): ``h = (R R_il)^T v`` with the known
    ``R_il`` (B, 3, 3), ``H[V] = (R R_il)^T``, ``H[RBI] = 0``.

    Returns the failure codes (B,) where a pivot of S is not a positive finite number (or, with a gate, the
    innovation is not finite), and the gated recordings (B,) bool (with a finite ``gate_chi2``: ``z^T z`` above
    it); None for each when there is none. Those recordings keep their propagated state and P.
    """
    B = y.shape[0]
    P = fa.P
    # 1. prediction and Jacobian
    R_wb = fa.X[:, :, :3] @ (fa.R_bi if R_il is None else R_il)
    h = (R_wb.mT @ fa.X[:, :, 3:4])[:, :, 0]
    fa.H6[:, :, :3] = R_wb.mT
    fa.H6[:, :, 3:] = 0.0 if R_il is not None else (h @ _HAT).reshape(B, 3, 3)
    # 2. S = H P H^T + N = L L^T; with HP = H P = (P H^T)^T and Wt = L^-1 HP: K = Wt^T L^-1, K S K^T = Wt^T Wt
    if R_il is None:
        HP = fa.H6 @ P[:, _MEAS_IDX]  # (B, 3, 18)
        L_inv, codes = _cholesky_inverse_checked(HP[:, :, _MEAS_IDX] @ fa.H6.mT, noise_diag)
    else:  # H[RBI] = 0: H P and S from the velocity rows and columns alone (the same sums, without the zero terms)
        HP = R_wb.mT @ P[:, ErrorState.V]
        L_inv, codes = _cholesky_inverse_checked(HP[:, :, ErrorState.V] @ R_wb, noise_diag)
    z = L_inv @ (y - h)[:, :, None]
    gated = None
    if gate_chi2 < _INF:  # 3. the gate on the Mahalanobis distance squared z^T z
        if B <= _SCALAR_MAX_B:
            d2 = np.array([a * a + b * b + c * c for a, b, c in z.reshape(B, 3).tolist()])
        else:
            d2 = (z * z).sum(axis=(1, 2))
        ok = np.ones(B, dtype=bool) if codes is None else codes == OK  # S factored
        if not np.all(np.isfinite(d2[ok])):
            codes = np.zeros(B, dtype=np.int64) if codes is None else codes
            codes[ok & ~np.isfinite(d2)] = BAD_INNOVATION
            ok &= np.isfinite(d2)
        g = ok & (d2 > gate_chi2)
        gated = g if np.any(g) else None
    if codes is not None or gated is not None:
        reject = np.zeros(B, dtype=bool) if codes is None else codes != OK
        if gated is not None:
            reject |= gated
        if np.all(reject):
            return codes, gated
        z[reject] = 0.0
    Wt = L_inv @ HP
    if codes is not None or gated is not None:
        Wt[reject] = 0.0
    dx = (z.mT @ Wt)[:, 0]  # K (y - h)
    # 4. covariance: Joseph form with the optimal gain, (I-KH) P (I-KH)^T + K N K^T = P - K S K^T = P - Wt^T Wt
    # (a product of two buffers: NumPy's special case for A^T A with one buffer is slow for small matrices)
    P -= Wt.mT @ Wt.copy()
    _retract(fa, dx)
    return codes, gated


def _yaw_arrays(aid) -> tuple:
    """The heading aid's arrays as :func:`pdr_core.filter.compiled.aid_updates` reads them (its counts and recovery
    count by reference: updated in place)."""
    aid.gated_run = np.ascontiguousarray(aid.gated_run, dtype=np.int64)
    return (np.ascontiguousarray(aid.at), np.ascontiguousarray(aid.R_di, dtype=np.float64), np.ascontiguousarray(aid.yaw0_rad, dtype=np.float64),
            float(aid.var_rad2), float(aid.gate), int(aid.recover_after), aid.gated_run, aid.n_used, aid.n_gated)


def _steps_arrays(aid) -> tuple:
    """The step aid's arrays as :func:`pdr_core.filter.compiled.aid_updates` reads them (its counts by reference)."""
    R_dir = np.zeros(aid.at.shape[:2] + (3, 3)) if aid.R_dir is None else np.ascontiguousarray(aid.R_dir, dtype=np.float64)
    return (np.ascontiguousarray(aid.at), np.ascontiguousarray(aid.still), np.ascontiguousarray(aid.dir_ok), R_dir,
            np.ascontiguousarray(aid.speed_m_s, dtype=np.float64), np.ascontiguousarray(aid.var, dtype=np.float64),
            float(aid.gate_sigmas), aid.n_used, aid.n_gated, float(aid.MIN_DIRECTION_M_S))


def _no_yaw() -> tuple:
    i64 = np.int64
    return (np.zeros((1, 1, 1), dtype=bool), np.zeros((1, 1, 3, 3)), np.zeros(1), 0.0, 0.0, 0, np.zeros(1, dtype=i64), np.zeros((1, 1), dtype=i64), np.zeros((1, 1), dtype=i64))


def _no_steps() -> tuple:
    z, i64 = np.zeros((1, 1), dtype=bool), np.int64
    return (np.zeros((1, 1, 2), dtype=bool), z, z, np.zeros((1, 1, 3, 3)), np.zeros((1, 1)), np.zeros((1, 1)), 0.0, np.zeros((1, 2), dtype=i64), np.zeros((1, 2), dtype=i64), 0.0)


def compiled_aid(aid, compiled) -> tuple | None:
    """``(kinds, yaw, steps)`` of :func:`pdr_core.filter.compiled.aid_updates` for one of the shipped aids (the
    classes whose own ``compiled_as`` names the compiled code of their ``predict`` and ``count``:
    :class:`~pdr_core.model.aids.DeviceYaw` "yaw", :class:`~pdr_core.model.aids.StepSpeed` "steps"; a subclass, which
    may predict otherwise, does not inherit it), whose prediction and counts are then compiled; None for any other
    aid (its ``predict`` and ``count`` stay Python, its row's update compiled by ``aid_row``)."""
    kind = type(aid).__dict__.get("compiled_as")
    if kind == "yaw":
        return np.array([compiled.AID_YAW], dtype=np.int64), _yaw_arrays(aid), _no_steps()
    if kind == "steps" and (aid.R_dir is not None or not aid.dir_ok.any()):
        return np.array([compiled.AID_STEPS], dtype=np.int64), _no_yaw(), _steps_arrays(aid)
    return None


def compiled_aids(aids, compiled) -> tuple | None:
    """``(kinds, yaw, steps)`` of all of ``aids`` for the compiled loop (:func:`pdr_core.filter.compiled.velocity_steps`
    updates them itself) where each is a shipped aid (:func:`compiled_aid`), at most one of each kind; else None
    (the loop hands over to Python after every update with aid rows)."""
    packed = [compiled_aid(a, compiled) for a in aids]
    if any(p is None for p in packed):
        return None
    kinds = [int(p[0][0]) for p in packed]
    if len(set(kinds)) != len(kinds):
        return None
    yaw = next((p[1] for p in packed if p[0][0] == compiled.AID_YAW), _no_yaw())
    steps = next((p[2] for p in packed if p[0][0] == compiled.AID_STEPS), _no_steps())
    return np.array(kinds, dtype=np.int64), yaw, steps


def _aid_updates(fa: _FilterArrays, aids, e: int, compiled=None) -> np.ndarray | None:
    """The aids' scalar rows at velocity update ``e`` (:mod:`pdr_core.model.aids`), one after the other, in place:
    ``P -= S K K^T``, the state retracted by ``K (y - h)``. With ``compiled`` (:mod:`pdr_core.filter.compiled`;
    ``fa``'s arrays are contiguous, as the compiled loop needs): the shipped aids' rows (their prediction, update and
    counts) by its ``aid_updates``, any other aid's ``predict`` in Python and its row's gain, covariance and
    retraction by its ``aid_row``. Returns the gated recordings (B,) or None."""
    from pdr_core.filter.measurements import row_gain

    gated_any = None
    B = fa.P.shape[0]
    f64 = np.float64
    for aid in aids:
        if not aid.any_at[e]:
            continue
        packed = None if compiled is None else compiled_aid(aid, compiled)
        if packed is not None:
            g = np.zeros(B, dtype=bool)
            if compiled.aid_updates(e, fa.X, fa.bias, fa.R_bi, fa.P, *packed, g, compiled.aid_work(B), compiled.work_arrays(B)):
                gated_any = g if gated_any is None else gated_any | g
            continue
        for j in range(aid.rows):
            at = aid.at[:, e, j]
            if not at.any():  # no recording measures this row here: nothing taken, gated or counted
                continue
            _, innovation, H, var = aid.predict(fa.X[:, :, :3], fa.X[:, :, 3], e, j)
            if compiled is None:
                K, S, take, gated = row_gain(fa.P, H, innovation, var, at, aid.gate_sigmas)
                if np.any(take):
                    fa.P -= (K * S[:, None])[:, :, None] * K[:, None, :]
                    _retract(fa, K * np.where(take, innovation, 0.0)[:, None])
            else:
                take, gated = np.empty(B, dtype=bool), np.empty(B, dtype=bool)
                compiled.aid_row(fa.X, fa.bias, fa.R_bi, fa.P, np.ascontiguousarray(H, dtype=f64), np.ascontiguousarray(innovation, dtype=f64),
                                 np.ascontiguousarray(var, dtype=f64), np.ascontiguousarray(at), np.ascontiguousarray(np.broadcast_to(aid.gate_sigmas, (B,)), dtype=f64), take, gated)
            aid.count(j, take, gated)
            if np.any(gated):
                gated_any = gated if gated_any is None else gated_any | gated
    return gated_any


def _retract(fa: _FilterArrays, dx: np.ndarray) -> None:
    """Correction ``dx`` (B, 18) on the manifold, as :func:`pdr_core.filter.iekf.retract`, in place."""
    B = dx.shape[0]
    Exp, J = _so3_exp_jacobian(dx[:, _ROT_IDX].reshape(B, 2, 3))  # xi_R, xi_c
    # (R, v, p) <- exp(xi_R) (R, v, p) + (0, J xi_v, J xi_p); R_bi <- R_bi exp(xi_c); both re-orthonormalised
    X = Exp[:, 0] @ fa.X
    X[:, :, 3:] += J @ np.ascontiguousarray(dx[:, _VP].reshape(B, 2, 3).mT)
    rot = fa.rot
    rot[:, 0] = X[:, :, :3]
    np.matmul(fa.R_bi, Exp[:, 1], out=rot[:, 1])
    rot = rot @ (1.5 * _I3 - 0.5 * (rot.mT @ rot.copy()))  # copy: see step 3 of _update
    X[:, :, :3] = rot[:, 0]
    fa.X = X
    fa.R_bi = rot[:, 1]
    fa.bias += dx[:, _BIAS]


class _OpenBlock:
    """A velocity-mode block not closed by an update at the end of a piece: its start (state, biases, R_bi, P) and
    the inputs of its steps so far (gyro, acc (m, B, 3), dt (m, B, 1))."""

    def __init__(self, X, bias, R_bi, P, gyro, acc, dt) -> None:
        self.X, self.bias, self.R_bi, self.P = X, bias, R_bi, P
        self.gyro, self.acc, self.dt = np.array(gyro), np.array(acc), np.array(dt)


class _Piece:
    """One piece of the run as the loop reads and writes it: its inputs time-major (row i: step i, from sample i - 1 to
    sample i) and the buffers of its outputs (row i: after step i), made once per piece.

    Inputs: ``gyro_T`` (L, B, 3) rad/s and ``acc_T`` (L, B, 3) m/s^2 of sample i - 1 (IMU frame; the previous piece's
    last sample for row 0), ``dt_T`` (L, B, 1) s, ``noise_T`` (L, B, 3) (m/s)^2 and ``t_T`` (L, B) s of sample i.
    Outputs: ``R_out`` (R_wi) and ``R_bi_out`` (L, B, 3, 3), ``v_out`` (L, B, 3) m/s world, ``bias_out`` (L, B, 6) (bg
    rad/s, ba m/s^2), ``P_diag`` (L, B, 18), ``y_meas`` (L, B, 3) m/s; the positions ``p_ext`` (K + L, B, 3) m world and
    times ``t_ext`` (K + L, B) s with the previous pieces' last ``K = n_window`` in front (the speed window): sample i
    at row K + i. ``i0``: the first step (1 in the run's first piece, whose sample 0 is the initial state)."""

    def __init__(self, n0: int, n_window: int, t, gyro, acc, noise_diag, prev_t, prev_g, prev_a, p_hist, t_hist) -> None:
        B, L = gyro.shape[:2]
        K = n_window
        self.n0, self.n_window, self.first, self.i0, self.B, self.L = n0, n_window, n0 == 0, 1 if n0 == 0 else 0, B, L
        self.t, self.gyro, self.acc, self.noise_diag = t, gyro, acc, noise_diag  # (B, L, ...): the outputs' inputs
        # time-major inputs of each step: the previous sample's gyro and acc, dt to the previous sample
        self.gyro_T = np.concatenate([prev_g[None], np.moveaxis(gyro[:, :-1], 1, 0)])
        self.acc_T = np.concatenate([prev_a[None], np.moveaxis(acc[:, :-1], 1, 0)])
        self.t_T = np.ascontiguousarray(t.T)  # (L, B)
        self.dt_T = (self.t_T - np.concatenate([prev_t[None], self.t_T[:-1]]))[:, :, None]
        self.noise_T = np.ascontiguousarray(np.moveaxis(noise_diag, 1, 0))
        # time-major outputs; positions and times with the previous K in front (speed window)
        self.R_out, self.R_bi_out = np.empty((L, B, 3, 3)), np.empty((L, B, 3, 3))
        self.v_out = np.empty((L, B, 3))
        self.p_ext = np.empty((K + L, B, 3))
        self.p_ext[:K] = p_hist
        self.t_ext = np.concatenate([t_hist, self.t_T])
        self.bias_out = np.empty((L, B, 6))
        self.P_diag = np.empty((L, B, STATE_DIM))
        self.y_meas = np.full((L, B, 3), np.nan)


class _Updates:
    """The velocity updates of a piece (velocity mode), one row per update: ``ends`` (list) the piece's samples where
    they are, ascending; ``y_T`` (E, B, 3) the measured velocities, m/s in each window's frame L; ``R_il_T`` (E, B, 3, 3)
    the rotations from L to the IMU frame; ``y_bad`` (E, B) where the measured values are not finite (``y_bad_any``
    (E,): in any recording); ``aids`` the model's aids."""

    def __init__(self, velocity, n0: int, i0: int, L: int) -> None:
        ends = velocity.ends - n0
        if np.any(ends < i0) or np.any(ends >= L):
            raise ValueError(f"the velocity updates of this piece must be at samples {n0 + i0}..{n0 + L - 1} of the run")
        self.aids = velocity.aids
        self.y_T = np.ascontiguousarray(np.moveaxis(velocity.y_l, 1, 0))  # (E, B, 3)
        self.R_il_T = np.ascontiguousarray(np.moveaxis(velocity.R_il, 1, 0))  # (E, B, 3, 3)
        self.y_bad = ~np.all(np.isfinite(self.y_T), axis=-1)  # (E, B): measured values not finite
        self.y_bad_any = self.y_bad.any(axis=1)
        self.ends = ends.tolist()


class _BlockPlan:
    """The preintegrated blocks of a velocity-mode piece, in extended step indices (piece index + ``n_carried``: the
    steps of the block left open by earlier pieces in front): ``blocks`` (first step, steps, closed by an update), the
    first ``len(ends)`` closed by update e in turn and at most one open at the end; ``groups`` the blocks of each length;
    the extended inputs ``gyro`` rad/s, ``acc`` m/s^2 (n, B, 3), ``dt`` s (n, B, 1); ``k0`` the first step."""

    def __init__(self, ends: list, n_carried: int, k0: int, gyro, acc, dt) -> None:
        n_steps = dt.shape[0]
        blocks, s = [], k0
        for end in ends:
            blocks.append((s, end + n_carried - s + 1, True))
            s = end + n_carried + 1
        if s < n_steps:
            blocks.append((s, n_steps - s, False))
        groups: dict[int, list[int]] = {}
        for b_i, (s, n_b, _) in enumerate(blocks):
            groups.setdefault(n_b, []).append(b_i)
        self.blocks, self.groups, self.n_carried, self.k0 = blocks, groups, n_carried, k0
        self.gyro, self.acc, self.dt = gyro, acc, dt


def _batch_major(x: np.ndarray) -> np.ndarray:
    """(L, B, ...) time-major rows -> (B, L, ...), contiguous."""
    return np.ascontiguousarray(np.moveaxis(x, 0, 1))


class FastFilter:
    """The fast loop over consecutive pieces of the same B recordings (:meth:`advance` piece after piece, the
    first holding sample 0): the outputs of the pieces, put end to end, are those of one call on the whole
    recordings (:func:`run_filter_fast`). What crosses a boundary: the state and P, the last sample's inputs,
    the last ``K`` positions and times of the speed window (paper mode), the last velocity and Inter position.

    Parameters
    ----------
    state0 : State, the initial state (sample 0).  P0 : (B, 18, 18) its covariance.  cfg : FilterConfig.
    v_fw0_m_s : (B,) forward speed used during the first window, m/s; default the horizontal speed of ``state0``.
    velocity : True for the learned velocity measurement (each piece then gets its :class:`LearnedVelocity`).
    """

    def __init__(self, state0: State, P0: np.ndarray, cfg: FilterConfig, v_fw0_m_s: np.ndarray | None = None, velocity: bool = False) -> None:
        B = state0.p_w.shape[0]
        self.cfg, self.state0, self.P0, self.velocity = cfg, state0, np.asarray(P0, dtype=float), velocity
        self.B = B
        self.n = 0  # samples processed so far
        self.n_window = speed_window_samples(cfg)  # K, the speed window's samples (paper mode)
        self.log = HealthLog(B)
        self._arrays: _FilterArrays | None = None
        self._all_stopped = False
        if v_fw0_m_s is None:
            v_fw0_m_s = np.linalg.norm(state0.v_w[:, :2], axis=-1)
        self._y0_initial = np.minimum(np.broadcast_to(np.asarray(v_fw0_m_s, dtype=float), (B,)), cfg.speed_cap_m_s)
        self._p_hist = np.zeros((self.n_window, B, 3))  # the last K recorded positions (time-major)
        self._t_hist = np.zeros((self.n_window, B))  # and their times
        self._last = None  # t (B,), gyro (B, 3), acc (B, 3), v_w (B, 3), p_inter_w (B, 3) of the last sample
        # velocity mode, preintegrated blocks: the block still open at the end of the last piece (its start state and
        # covariance, the inputs of its steps so far), recomputed whole in the next piece; _stepwise: the blocks are
        # propagated with their inner steps checked one by one instead (after a check failed inside a block)
        self._open: _OpenBlock | None = None
        self._stepwise = False
        self._preint: dict[int, PreintWork] = {}
        self._inner_buffers: dict = {}  # the work arrays of inner_diagonals, kept between pieces (freed with the filter)
        self._p_anchor: np.ndarray | None = None  # P_diag after the last update (cfg.p_diag_every_sample False)
        # the loop compiled (cfg.backend; pdr_core.filter.compiled), or None: the NumPy loop
        self._compiled = compiled_module(cfg)

    @property
    def health(self) -> FilterHealth:
        """Where and why recordings stopped so far, and the counts of the safety measures."""
        return self.log.freeze()

    # --- the preintegrated path's bookkeeping -------------------------------------------------------------------
    def _snapshot(self) -> tuple:
        fa, log = self._arrays, self.log
        return (fa.X.copy(), fa.P.copy(), fa.bias.copy(), fa.R_bi.copy(), log.stop.copy(), log.stop_t.copy(), list(log.reason),
                log.n_gated.copy(), log.n_floored.copy(), self._all_stopped, self._open)

    def _restore(self, snap: tuple) -> None:
        fa, log = self._arrays, self.log
        X, P, bias, R_bi, log.stop, log.stop_t, log.reason, log.n_gated, log.n_floored, self._all_stopped, self._open = snap
        fa.X, fa.bias, fa.R_bi = X, bias, R_bi
        fa.P[:] = P

    def _preint_arrays(self, n: int) -> PreintWork:
        """The work arrays of a preintegrated block of n steps (made once per length)."""
        pw = self._preint.get(n)
        if pw is None:
            pw = self._preint[n] = PreintWork(n, self.B, self._arrays.g_w)
        return pw

    def _hold_between_updates(self, P_diag: np.ndarray, update_rows: np.ndarray, first: bool) -> None:
        """P_diag (L, B, 18) of a piece, in place: every row but those of the updates (and the run's first) takes the
        row of the last update before it (of an earlier piece where the piece has none before it)."""
        L = P_diag.shape[0]
        anchor = np.zeros(L, dtype=bool)
        anchor[np.asarray(update_rows, dtype=np.int64)] = True
        anchor[0] |= first
        last = np.maximum.accumulate(np.where(anchor, np.arange(L), -1))
        src = last[~anchor]
        vals = P_diag[np.maximum(src, 0)]
        if np.any(src < 0):
            vals[src < 0] = self._p_anchor
        P_diag[~anchor] = vals
        if anchor.any():
            self._p_anchor = P_diag[np.flatnonzero(anchor)[-1]].copy()

    # --- failures and the covariance check ----------------------------------------------------------------------
    def _fail(self, b: int, n: int, t_s: float, code: int) -> None:
        """Stop recording b at sample n; it goes on from its initial state, unseen (its outputs are NaN)."""
        self.log.fail(b, n, t_s, code)
        self._all_stopped = not np.any(self.log.active())
        fa, s0 = self._arrays, self.state0
        X = fa.X.copy()
        X[b] = np.concatenate([s0.R_wi[b], s0.v_w[b][:, None], s0.p_w[b][:, None]], axis=-1)
        fa.X = X
        fa.bias[b] = np.concatenate([s0.bg[b], s0.ba[b]])
        R_bi = fa.R_bi.copy()
        R_bi[b] = s0.R_bi[b]
        fa.R_bi = R_bi
        fa.P[b] = self.P0[b]

    def _diag_event(self, b: int, n: int, t_s: float) -> None:
        """The diagonal of P of recording b failed the quick check: floor it, or stop the recording."""
        row = self._arrays.P_diag[b]
        floor = self.cfg.p_floor
        if not float(np.sum(row)) < _INF:
            self._fail(b, n, t_s, NONFINITE)
        elif floor > 0:
            np.maximum(row, floor, out=row)
            if self.log.stop[b] < 0:
                self.log.n_floored[b] += 1
        else:
            self._fail(b, n, t_s, NOT_PD)

    def _after_update(self, codes, gated, n: int, t_n: np.ndarray) -> None:
        if gated is not None:
            self.log.n_gated += gated & self.log.active()
        if codes is not None:
            for b in np.flatnonzero(codes):
                self._fail(int(b), n, float(t_n[b]), int(codes[b]))

    def _compiled_piece(self, pc: _Piece, velocity, upd: _Updates, record, check) -> None:
        """The velocity mode's steps i0.. of a piece by the compiled loop (:func:`pdr_core.filter.compiled.velocity_steps`),
        in place: where it hands over (an update's non-finite measured values, aids, failures or gating, a failed covariance
        check) the same bookkeeping as the NumPy loop's, then on."""
        C, fa = self._compiled, self._arrays
        L, B, n0, t_T, y_T, y_bad = pc.L, pc.B, pc.n0, pc.t_T, upd.y_T, upd.y_bad
        ends = np.ascontiguousarray(velocity.ends - n0, dtype=np.int64)
        aids = upd.aids
        hand_over = np.zeros(len(ends), dtype=bool)
        in_loop = compiled_aids(aids, C)  # the shipped aids, updated by the loop itself
        if in_loop is None:
            in_loop = (np.zeros(0, dtype=np.int64), _no_yaw(), _no_steps())
            for aid in aids:  # an aid whose predict is Python: the loop hands over after its updates
                hand_over |= aid.any_at
        log = self.log
        y_clean = np.where(np.isfinite(y_T), y_T, 0.0)
        y_bad_any = y_bad.any(axis=1)
        dt2 = np.ascontiguousarray(pc.dt_T[:, :, 0])
        gyro_T, acc_T, noise_T, R_il_T = (np.ascontiguousarray(x, dtype=float) for x in (pc.gyro_T, pc.acc_T, pc.noise_T, upd.R_il_T))
        g_w = np.ascontiguousarray(self.cfg.gravity_w, dtype=float)
        q6, q_walk = np.ascontiguousarray(fa.q6.ravel()), np.ascontiguousarray(fa.q_walk.ravel())
        codes, gated = np.zeros(B, dtype=np.int64), np.zeros(B, dtype=bool)
        floor, gate, scalar = float(self.cfg.p_floor), float(self.cfg.gate_chi2), B <= _SCALAR_MAX_B
        R_out, v_out, p_out, R_bi_out, bias_out, P_diag, y_meas = pc.R_out, pc.v_out, pc.p_ext[pc.n_window :], pc.R_bi_out, pc.bias_out, pc.P_diag, pc.y_meas
        i, phase, e = pc.i0, 0, 0
        while i < L and not self._all_stopped:
            fa.X, fa.bias, fa.R_bi = np.ascontiguousarray(fa.X), np.ascontiguousarray(fa.bias), np.ascontiguousarray(fa.R_bi)
            status, i, e = C.velocity_steps(
                i, phase, e, fa.X, fa.bias, fa.R_bi, fa.P, gyro_T, acc_T, dt2, noise_T, ends, y_clean, R_il_T, y_bad_any, hand_over,
                g_w, q6, q_walk, floor, gate, scalar, R_out, v_out, p_out, R_bi_out, bias_out, P_diag, y_meas, codes, gated,
                *in_loop, log.stop, log.n_gated,
            )
            phase = 0
            if status == C.DONE:
                break
            if status == C.Y_BAD:  # stop those recordings (they go on from their initial state), then the update
                for b in np.flatnonzero(y_bad[e]):
                    self._fail(int(b), n0 + i, float(t_T[i, b]), BAD_INNOVATION)
                phase = 1
                continue
            if status == C.AFTER_UPDATE:
                c_e = codes.copy() if codes.any() else None
                g_e = gated.copy() if gated.any() else None
                if aids:
                    aid_gated = _aid_updates(fa, aids, e - 1, C)
                    if aid_gated is not None:
                        g_e = aid_gated if g_e is None else g_e | aid_gated
                if c_e is not None or g_e is not None:
                    self._after_update(c_e, g_e, n0 + i, t_T[i])
                y_meas[i] = y_T[e - 1]
                fa.X, fa.R_bi = np.ascontiguousarray(fa.X), np.ascontiguousarray(fa.R_bi)
                if C.check_and_record(i, fa.X, fa.bias, fa.R_bi, fa.P, floor, R_out, v_out, p_out, R_bi_out, bias_out, P_diag):
                    i += 1  # checked and recorded compiled; else the check's events and the record in Python
                    continue
            check(i)
            record(i)
            i += 1

    def _compiled_paper_piece(self, pc: _Piece, record, check) -> None:
        """The paper mode's steps i0.. of a piece by the compiled loop (:func:`pdr_core.filter.compiled.paper_steps`), in
        place: where it hands over (a failed or gated update, a failed covariance check) the NumPy loop's bookkeeping,
        then on."""
        C, fa, cfg = self._compiled, self._arrays, self.cfg
        L, B, K, n0, t_T = pc.L, pc.B, pc.n_window, pc.n0, pc.t_T
        span_T = np.ascontiguousarray(pc.t_ext[K:] - pc.t_ext[:L])  # t[n] - t[n - K], read for n >= K only
        dt2 = np.ascontiguousarray(pc.dt_T[:, :, 0])
        gyro_T, acc_T, noise_T = (np.ascontiguousarray(x, dtype=float) for x in (pc.gyro_T, pc.acc_T, pc.noise_T))
        g_w = np.ascontiguousarray(cfg.gravity_w, dtype=float)
        q6, q_walk = np.ascontiguousarray(fa.q6.ravel()), np.ascontiguousarray(fa.q_walk.ravel())
        y0_initial = np.ascontiguousarray(self._y0_initial, dtype=float)
        codes, gated = np.zeros(B, dtype=np.int64), np.zeros(B, dtype=bool)
        floor, gate, scalar = float(cfg.p_floor), float(cfg.gate_chi2), B <= _SCALAR_MAX_B
        R_out, v_out, R_bi_out, bias_out, P_diag, y_meas = pc.R_out, pc.v_out, pc.R_bi_out, pc.bias_out, pc.P_diag, pc.y_meas
        i = pc.i0
        while i < L and not self._all_stopped:
            fa.X, fa.bias, fa.R_bi = np.ascontiguousarray(fa.X), np.ascontiguousarray(fa.bias), np.ascontiguousarray(fa.R_bi)
            status, i = C.paper_steps(
                i, fa.X, fa.bias, fa.R_bi, fa.P, gyro_T, acc_T, dt2, noise_T, pc.p_ext, span_T, y0_initial, n0, K,
                float(cfg.speed_cap_m_s), g_w, q6, q_walk, floor, gate, scalar, R_out, v_out, R_bi_out, bias_out, P_diag, y_meas, codes, gated,
            )
            if status == C.DONE:
                break
            if status == C.AFTER_UPDATE:
                self._after_update(codes.copy() if codes.any() else None, gated.copy() if gated.any() else None, n0 + i, t_T[i])
            check(i)
            record(i)
            i += 1
        y_meas[pc.i0 :, :, 1:] = 0.0

    # --- one piece ----------------------------------------------------------------------------------------------
    def advance(self, gyro_rad_s, acc_m_s2, t_s, noise_diag, velocity=None):
        """Run the next piece of the recordings.

        Parameters
        ----------
        gyro_rad_s, acc_m_s2 : (B, L, 3) the inputs of the piece's samples (see :func:`run_filter_fast`).
        t_s : (L,) or (B, L) their times, s, after those of the previous piece.
        noise_diag : (B, L, 3) measurement variances.
        velocity : velocity mode, a :class:`pdr_core.model.velocity.LearnedVelocity` whose ``ends`` are the samples of
            the run (counted from its sample 0) inside this piece where it updates.

        Returns
        -------
        FilterOutput of the piece's L samples; ``state`` and ``P`` after its last sample.
        """
        pc = self._prepare_piece(gyro_rad_s, acc_m_s2, t_s, noise_diag, velocity)
        self._run_steps(pc, velocity)
        if velocity is not None and not self.cfg.p_diag_every_sample:
            self._hold_between_updates(pc.P_diag, velocity.ends - pc.n0, pc.first)
        self._carry_over(pc)
        return self._finish_piece(pc)

    def _prepare_piece(self, gyro_rad_s, acc_m_s2, t_s, noise_diag, velocity) -> _Piece:
        """The piece's inputs checked and made time-major (:class:`_Piece`: gyro rad/s, acc m/s^2, IMU frame; dt s), its
        output buffers; the run's state and work arrays made at its first piece."""
        cfg = self.cfg
        gyro, acc, t, noise_diag, _ = prepare_inputs(gyro_rad_s, acc_m_s2, t_s, noise_diag, self.state0, self.P0, cfg)
        if noise_diag.shape[2] != 3:
            raise ValueError(f"noise_diag must be (B, N, 3) for the body-velocity pseudo-measurement, not {noise_diag.shape}")
        if (velocity is not None) != self.velocity:
            raise ValueError("a LearnedVelocity must be given with every piece in the velocity mode, and only there")
        if self.n == 0:
            self._arrays = _FilterArrays(self.state0, self.P0, cfg)
            prev_t, prev_g, prev_a = t[:, 0], gyro[:, 0], acc[:, 0]
        else:
            prev_t, prev_g, prev_a = self._last[:3]
            if not np.all(t[:, 0] > prev_t):
                raise ValueError("t_s must be strictly increasing (across pieces too)")
        return _Piece(self.n, self.n_window, t, gyro, acc, noise_diag, prev_t, prev_g, prev_a, self._p_hist, self._t_hist)

    def _run_steps(self, pc: _Piece, velocity) -> None:
        """The piece's steps, each propagated (IMU rates) and updated where the mode measures, checked and recorded, by
        the path of the mode and of ``cfg.backend``; nothing where every recording has stopped."""
        record, check = self._recorders(pc)
        if pc.first:
            record(0)
        # a diverging recording's arithmetic overflows: no warnings (np.errstate would cost ~2 us a step; these
        # filters cost nothing until a warning is raised)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            if not np.any(self.log.active()):
                pass  # every recording has stopped: all NaN
            elif velocity is not None:
                self._velocity_piece(pc, velocity, record, check)
            elif self._compiled is not None:
                self._compiled_paper_piece(pc, record, check)
            else:
                self._paper_steps(pc, record, check)

    def _recorders(self, pc: _Piece) -> tuple:
        """``(record, check)``, the two per-step closures of the piece (closures on locals: they run every sample).
        ``record(i)``: the state after step i (R_wi, v_w m/s and p_w m world, R_bi, bg rad/s and ba m/s^2, P's
        diagonal) into the piece's row i. ``check(i)``: P's diagonal after step i, one conversion to Python floats, its
        minimum against ``cfg.p_floor`` and its sum finite; a recording that fails is floored or stopped."""
        fa, n0, K, t_T = self._arrays, pc.n0, pc.n_window, pc.t_T
        R_out, v_out, p_ext, R_bi_out, bias_out, P_diag = pc.R_out, pc.v_out, pc.p_ext, pc.R_bi_out, pc.bias_out, pc.P_diag
        floor = self.cfg.p_floor
        scalar = pc.B <= _SCALAR_MAX_B

        def record(i: int) -> None:
            X = fa.X
            R_out[i], v_out[i], p_ext[K + i] = X[:, :, :3], X[:, :, 3], X[:, :, 4]
            R_bi_out[i], bias_out[i], P_diag[i] = fa.R_bi, fa.bias, fa.P_diag

        def check(i: int) -> None:  # the covariance after step n0 + i: one conversion, then Python floats
            if scalar:
                for b, row in enumerate(fa.P_diag.tolist()):
                    if not (min(row) >= floor and sum(row) < _INF):
                        self._diag_event(b, n0 + i, float(t_T[i, b]))
            elif not (fa.P_diag.min() >= floor and fa.P_diag.sum() < _INF):
                for b, row in enumerate(fa.P_diag.tolist()):
                    if not (min(row) >= floor and sum(row) < _INF):
                        self._diag_event(b, n0 + i, float(t_T[i, b]))

        return record, check

    # --- the paper mode (the body-velocity pseudo-measurement at every sample) -----------------------------------
    def _paper_steps(self, pc: _Piece, record, check) -> None:
        """The paper mode's steps by the NumPy loop: each step's propagation, then the update with the measured forward
        speed (m/s: the horizontal distance to the recorded position a window back over the window's time, capped at
        ``cfg.speed_cap_m_s``; the initial speed during the run's first window), the check, the record."""
        fa, cfg, n0, K = self._arrays, self.cfg, pc.n0, pc.n_window
        gyro_T, acc_T, dt_T, noise_T, t_T, p_ext, y_meas = pc.gyro_T, pc.acc_T, pc.dt_T, pc.noise_T, pc.t_T, pc.p_ext, pc.y_meas
        span_T = pc.t_ext[K:] - pc.t_ext[: pc.L]  # t[n] - t[n - K], read for n >= K only
        gate = cfg.gate_chi2
        y = np.zeros((pc.B, 3))
        y0_initial = self._y0_initial
        for i in range(pc.i0, pc.L):
            _propagate(fa, gyro_T[i], acc_T[i], dt_T[i])
            # measured forward speed: horizontal distance to the recorded position a window back, over the window
            if n0 + i >= K:
                d = fa.X[:, :2, 4] - p_ext[i, :, :2]
                y0 = np.minimum(np.hypot(d[:, 0], d[:, 1]) / span_T[i], cfg.speed_cap_m_s)
            else:
                y0 = y0_initial
            y[:, 0] = y0
            codes, gated = _update(fa, y, noise_T[i], None, gate)
            if codes is not None or gated is not None:
                self._after_update(codes, gated, n0 + i, t_T[i])
            check(i)
            y_meas[i, :, 0] = y0
            record(i)
            if self._all_stopped:
                break
        y_meas[pc.i0 :, :, 1:] = 0.0

    # --- the velocity mode (the learned velocity at the windows' ends) -----------------------------------------
    def _velocity_piece(self, pc: _Piece, velocity, record, check) -> None:
        """The velocity mode's steps of the piece by the path the configuration picks: the compiled loop
        (``cfg.backend``), else preintegrated blocks (B <= ``cfg.numpy_block_max_b`` and ``cfg.numpy_preintegrate``,
        until a check fails inside a block: then the piece again and the run on the next path), else
        :meth:`_stepped_piece`."""
        upd = _Updates(velocity, pc.n0, pc.i0, pc.L)
        cfg = self.cfg
        if self._compiled is not None:
            self._open = None
            self._compiled_piece(pc, velocity, upd, record, check)
            return
        if pc.B <= cfg.numpy_block_max_b and cfg.numpy_preintegrate and not self._stepwise:
            snap = self._snapshot()
            if self._preintegrated_piece(pc, upd, record, check):
                return
            # a check failed inside a block: the piece again, its blocks' inner steps checked one by one
            self._restore(snap)
            self._stepwise = True
        self._open = None
        self._stepped_piece(pc, upd, record, check)

    def _update_then_next(self, pc, upd, e: int, k: int, ends: np.ndarray, L: int) -> tuple[int, int]:
        """The velocity update ``e`` at step ``k`` (:meth:`_velocity_update`); the next update's number and step
        (``L``: none left in the piece)."""
        self._velocity_update(pc, upd, e, k)
        e += 1
        return e, int(ends[e]) if e < len(ends) else L

    def _velocity_update(self, pc: _Piece, upd: _Updates, e: int, i: int) -> None:
        """Velocity update e, after step i's propagation (its window's end): the recordings whose measured values
        (m/s, frame L) are not finite stop, then the update, the aids' updates, their failures and gating counted;
        the measured values into ``y_meas`` row i."""
        fa, y_T = self._arrays, upd.y_T
        if upd.y_bad_any[e]:
            for b in np.flatnonzero(upd.y_bad[e]):
                self._fail(int(b), pc.n0 + i, float(pc.t_T[i, b]), BAD_INNOVATION)
            y_e = np.where(np.isfinite(y_T[e]), y_T[e], 0.0)
        else:
            y_e = y_T[e]
        codes, gated = _update(fa, y_e, pc.noise_T[i], upd.R_il_T[e], self.cfg.gate_chi2)
        if upd.aids:  # the aids' updates (heading, steps; gated: counted once a step)
            aid_gated = _aid_updates(fa, upd.aids, e)
            if aid_gated is not None:
                gated = aid_gated if gated is None else gated | aid_gated
        if codes is not None or gated is not None:
            self._after_update(codes, gated, pc.n0 + i, pc.t_T[i])
        pc.y_meas[i] = y_T[e]

    def _stepped_piece(self, pc: _Piece, upd: _Updates, record, check) -> None:
        """The velocity mode's steps by the NumPy loop without preintegration: the steps up to each update (or the
        piece's end) as one block whose inner steps are checked as computed (B <= ``cfg.numpy_block_max_b``), step by
        step where a check fails inside it (a floor or a stop changes P there) or for larger batches; each update
        (:meth:`_velocity_update`) at its window's end, then the check and the record."""
        fa, L, K = self._arrays, pc.L, pc.n_window
        gyro_T, acc_T, dt_T = pc.gyro_T, pc.acc_T, pc.dt_T
        R_out, v_out, p_ext, R_bi_out, bias_out, P_diag = pc.R_out, pc.v_out, pc.p_ext, pc.R_bi_out, pc.bias_out, pc.P_diag
        ends, floor, as_blocks = upd.ends, self.cfg.p_floor, pc.B <= self.cfg.numpy_block_max_b
        e, next_end = 0, (ends[0] if ends else L)  # the next update and its step
        i = pc.i0
        while i < L and not self._all_stopped:
            j = min(next_end, L - 1)  # the last step of this block
            if as_blocks:
                X0, P0 = fa.X.copy(), fa.P.copy()
                sl = slice(i, j + 1)
                _propagate_block_checked(fa, gyro_T[sl], acc_T[sl], dt_T[sl], R_out[sl], v_out[sl], p_ext[K + i : K + j + 1], P_diag[sl], j == next_end)
                R_bi_out[sl], bias_out[sl] = fa.R_bi, fa.bias
                inner = P_diag[i:j]  # the steps before j: checked right after their propagation
                if j == i or (inner.min() >= floor and inner.sum() < _INF):
                    if j == next_end:
                        e, next_end = self._update_then_next(pc, upd, e, j, ends, L)
                    check(j)
                    record(j)
                    i = j + 1
                    continue
                fa.X = X0
                fa.P[:] = P0
            for k in range(i, j + 1):
                _propagate(fa, gyro_T[k], acc_T[k], dt_T[k])
                if k == next_end:
                    e, next_end = self._update_then_next(pc, upd, e, k, ends, L)
                check(k)
                record(k)
                if self._all_stopped:
                    break
            i = j + 1

    def _preintegrated_piece(self, pc: _Piece, upd: _Updates, record, check) -> bool:
        """The velocity mode's steps of the piece by preintegrated blocks (:mod:`pdr_core.filter.preintegration`), the
        block left open by the previous piece recomputed whole from its start; False (the caller restores the state)
        where a check fails inside a block."""
        fa, op = self._arrays, self._open
        n_carried = 0 if op is None else op.gyro.shape[0]  # the open block's steps of earlier pieces
        if op is None:
            plan = _BlockPlan(upd.ends, 0, pc.i0, pc.gyro_T, pc.acc_T, pc.dt_T)
        else:  # the open block from its start: its earlier steps in front (extended index k = piece index + n_carried)
            plan = _BlockPlan(upd.ends, n_carried, 0, np.concatenate([op.gyro, pc.gyro_T]), np.concatenate([op.acc, pc.acc_T]), np.concatenate([op.dt, pc.dt_T]))
            fa.X, fa.bias, fa.R_bi = op.X.copy(), op.bias.copy(), op.R_bi.copy()
            fa.P[:] = op.P
        n_done, X_prior, P_start = self._propagate_blocks(pc, upd, plan, record, check)
        self._record_block_states(pc, plan, n_done, X_prior)
        blocks = plan.blocks
        if not blocks or blocks[-1][2] or n_done < len(blocks):
            self._open = None  # no block left open (or the run stopped before it)
        if not self.cfg.p_diag_every_sample:  # P_diag held at the updates': no covariance inside the blocks
            return True
        return self._inner_diagonals_checked(pc, plan, n_done, X_prior, P_start)

    def _propagate_blocks(self, pc: _Piece, upd: _Updates, plan: _BlockPlan, record, check) -> tuple:
        """The plan's blocks one after the other, each by preintegration from the state after the previous one's update
        (:meth:`_velocity_update`, then the check and the record, at each closed block's end); the open block at the
        piece's end kept for the next piece (``self._open``). Returns the blocks done, the state before each step
        ``X_prior`` (n + 1, B, 3, 5) and P at each block's start (blocks, B, 18, 18)."""
        fa, B, m = self._arrays, pc.B, plan.n_carried
        blocks, gyro_x, acc_x, dt_x = plan.blocks, plan.gyro, plan.acc, plan.dt
        consts, pos = {}, {}  # the constants of the blocks of each length, and each block's row in them
        for n_b, ids in plan.groups.items():
            idx = np.array([blocks[b_i][0] for b_i in ids])[:, None] + np.arange(n_b)
            consts[n_b] = block_constants(dt_x[idx, :, 0], fa.g_w, fa.q6.ravel(), fa.q_walk.ravel())
            pos.update((b_i, k) for k, b_i in enumerate(ids))
        X_prior = np.empty((dt_x.shape[0] + 1, B, 3, 5))  # the state before each step (after the update at a block's end)
        P_start = np.empty((len(blocks), B, STATE_DIM, STATE_DIM))
        n_done = 0
        for b_i, (s, n_b, closed) in enumerate(blocks):
            if self._all_stopped:
                break
            if not closed:  # kept for the next piece: the block's start and its steps
                self._open = _OpenBlock(fa.X.copy(), fa.bias.copy(), fa.R_bi.copy(), fa.P.copy(), gyro_x[s:], acc_x[s:], dt_x[s:])
            P_start[b_i] = fa.P
            Z, P_end = _propagate_block(fa, gyro_x[s : s + n_b], acc_x[s : s + n_b], consts[n_b].at(pos[b_i]), self._preint_arrays(n_b))
            X_prior[s : s + n_b + 1] = Z[:, :, :, :5]
            first, stop = max(s, m) - m, s + n_b - m  # piece indices of the block's steps in this piece
            pc.R_bi_out[first:stop], pc.bias_out[first:stop] = fa.R_bi, fa.bias
            fa.X = Z[n_b, :, :, :5].copy()
            P = fa.P
            if closed:  # block b_i ends at update b_i
                np.add(P_end, P_end.mT, out=P)
                P *= 0.5
                self._velocity_update(pc, upd, b_i, stop - 1)
                check(stop - 1)
                record(stop - 1)
            else:
                P[:] = P_end
            n_done = b_i + 1
        return n_done, X_prior, P_start

    def _record_block_states(self, pc: _Piece, plan: _BlockPlan, n_done: int, X_prior: np.ndarray) -> None:
        """The state after each step of the blocks done (R_wi, v_w m/s, p_w m world) into the piece's rows: X_prior one
        step on (after its update at a block's end)."""
        if not n_done:
            return
        m, K, fa = plan.n_carried, pc.n_window, self._arrays
        s_last, n_last, _ = plan.blocks[n_done - 1]
        X_prior[s_last + n_last] = fa.X
        first, stop = max(plan.k0, m) - m, s_last + n_last - m
        X_after = X_prior[first + m + 1 : stop + m + 1]
        pc.R_out[first:stop], pc.v_out[first:stop], pc.p_ext[K + first : K + stop] = X_after[:, :, :, :3], X_after[:, :, :, 3], X_after[:, :, :, 4]

    def _inner_diagonals_checked(self, pc: _Piece, plan: _BlockPlan, n_done: int, X_prior: np.ndarray, P_start: np.ndarray) -> bool:
        """The diagonal of P inside the blocks done (:func:`pdr_core.filter.preintegration.inner_diagonals`), all blocks
        of a length at once, into ``P_diag``, and its checks; False where one fails (its minimum against
        ``cfg.p_floor``, its sum finite)."""
        fa, m, blocks, floor = self._arrays, plan.n_carried, plan.blocks, self.cfg.p_floor
        for n_b, ids in plan.groups.items():
            ids = [b_i for b_i in ids if b_i < n_done]
            if not ids:
                continue
            first_steps = np.array([blocks[b_i][0] for b_i in ids])
            idx = first_steps[:, None] + np.arange(n_b)
            diag = inner_diagonals(P_start[ids], X_prior[idx], plan.dt[idx, :, 0], fa.g_w, fa.q6.ravel(), fa.q_walk.ravel(), self._inner_buffers)
            keep = idx >= m  # this piece's steps
            keep[[k for k, b_i in enumerate(ids) if blocks[b_i][2]], -1] = False  # recorded after the update
            rows = diag[keep]
            if rows.size and not (rows.min() >= floor and rows.sum() < _INF):
                return False
            pc.P_diag[idx[keep] - m] = rows
        return True

    # --- the piece's end ----------------------------------------------------------------------------------------
    def _carry_over(self, pc: _Piece) -> None:
        """What the next piece reads: the samples done, the last K positions (m, world) and times (s) of the speed
        window."""
        self.n = pc.n0 + pc.L
        self._p_hist = pc.p_ext[pc.L :].copy()
        self._t_hist = pc.t_ext[pc.L :].copy()

    def _finish_piece(self, pc: _Piece) -> FilterOutput:
        """The piece's outputs in the layout of run_filter, (B, L, ...): NaN from a recording's stop on, quaternions
        (w, x, y, z) of R_wi and R_bi, the body velocity (m/s), the Inter positions (m, world); ``state`` and ``P``
        after the last sample. Drops the piece's time-major buffers as it goes (memory)."""
        stop_local = self._blank_stopped(pc)
        v_w, p_w = _batch_major(pc.v_out), _batch_major(pc.p_ext[pc.n_window :])
        pc.v_out = pc.p_ext = None  # (memory)
        q_wi, q_bi, v_body = self._rotation_outputs(pc, v_w)
        pc.R_out = pc.R_bi_out = None  # (memory)
        p_inter = self._inter_positions(pc, v_w, p_w)
        self._last = (pc.t[:, -1].copy(), pc.gyro[:, -1].copy(), pc.acc[:, -1].copy(), v_w[:, -1].copy(), p_inter[:, -1].copy())
        bias = _batch_major(pc.bias_out)
        fa = self._arrays
        state = State(
            R_wi=fa.X[:, :, :3].copy(), v_w=fa.X[:, :, 3].copy(), p_w=fa.X[:, :, 4].copy(),
            bg=fa.bias[:, :3].copy(), ba=fa.bias[:, 3:].copy(), R_bi=fa.R_bi.copy(),
        )
        out = FilterOutput(
            t_s=np.array(pc.t),
            p_w=p_w,
            p_inter_w=p_inter,
            v_w=v_w,
            q_wi_wxyz=q_wi,
            bg=bias[:, :, :3],
            ba=bias[:, :, 3:],
            q_bi_wxyz=q_bi,
            v_body=v_body,
            noise_diag=pc.noise_diag.copy(),
            P_diag=_batch_major(pc.P_diag),
            y_meas=_batch_major(pc.y_meas),
            state=state,
            P=fa.P.copy(),
        )
        return mask_stopped(out, stop_local)

    def _blank_stopped(self, pc: _Piece) -> np.ndarray:
        """NaN in the piece's rows from each stopped recording's stop on (never read what it left, or never wrote);
        returns those rows (B,), -1 for a recording still running."""
        log, K = self.log, pc.n_window
        stop_local = np.where(log.stop >= 0, np.maximum(log.stop - pc.n0, 0), -1)
        for b in np.flatnonzero(stop_local >= 0):
            for x in (pc.R_out, pc.R_bi_out, pc.v_out, pc.bias_out, pc.P_diag, pc.y_meas):
                x[stop_local[b]:, b] = np.nan
            pc.p_ext[K + stop_local[b]:, b] = np.nan
        return stop_local

    def _rotation_outputs(self, pc: _Piece, v_w: np.ndarray) -> tuple:
        """``(q_wi, q_bi, v_body)`` (B, L, ...): the quaternions (w, x, y, z) of R_wi and R_bi and the body velocity
        (m/s, from v_w (B, L, 3) m/s world), by the compiled loop or in chunks of samples."""
        B, L = pc.B, pc.L
        q_wi, q_bi, v_body = np.empty((B, L, 4)), np.empty((B, L, 4)), np.empty((B, L, 3))
        if self._compiled is not None:
            self._compiled.outputs(pc.R_out, pc.R_bi_out, v_w, q_wi, q_bi, v_body)
        else:
            with np.errstate(invalid="ignore"):
                for k in range(0, L, _CHUNK):
                    sl = slice(k, k + _CHUNK)
                    R_wi, R_bi = np.moveaxis(pc.R_out[sl], 0, 1), np.moveaxis(pc.R_bi_out[sl], 0, 1)
                    q_wi[:, sl], q_bi[:, sl] = rot_to_quat(R_wi), rot_to_quat(R_bi)
                    v_body[:, sl] = body_velocity(R_wi, R_bi, v_w[:, sl])
        return q_wi, q_bi, v_body

    def _inter_positions(self, pc: _Piece, v_w: np.ndarray, p_w: np.ndarray) -> np.ndarray:
        """Inter positions (B, L, 3), m world: trapezoid increments of v_w (m/s) from the previous sample (the run's
        first: the initial position), summed on from the previous piece's last."""
        dt_b = pc.dt_T[:, :, 0].T
        if pc.first:
            increments = np.concatenate([p_w[:, :1], 0.5 * (v_w[:, :-1] + v_w[:, 1:]) * dt_b[:, 1:, None]], axis=1)
            return np.cumsum(increments, axis=1)
        v_prev = np.concatenate([self._last[3][:, None], v_w[:, :-1]], axis=1)
        increments = np.concatenate([self._last[4][:, None], 0.5 * (v_prev + v_w) * dt_b[..., None]], axis=1)
        return np.cumsum(increments, axis=1)[:, 1:]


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
    """:func:`pdr_core.filter.loop.run_filter` with the body-velocity pseudo-measurement, or with the learned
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
    velocity : a :class:`pdr_core.model.velocity.LearnedVelocity`: update only at its samples ``ends``, with its
        measured values and rotations and the variances ``noise_diag`` there (velocity mode).

    Returns
    -------
    FilterOutput, the same fields and definitions as :func:`~pdr_core.filter.loop.run_filter`.
    """
    return run_filter_fast_checked(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0, P0, cfg, v_fw0_m_s, velocity)[0]


def run_filter_fast_checked(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0: State, P0, cfg: FilterConfig, v_fw0_m_s=None, velocity=None):
    """:func:`run_filter_fast` and the :class:`~pdr_core.filter.iekf.FilterHealth` of the run (one piece of :class:`FastFilter`)."""
    ff = FastFilter(state0, P0, cfg, v_fw0_m_s=v_fw0_m_s, velocity=velocity is not None)
    out = ff.advance(gyro_rad_s, acc_m_s2, t_s, noise_diag, velocity=velocity)
    return out, ff.health
