"""IMU preintegration between two updates of the velocity mode, for the fast loop (:mod:`pdr_core.filter.fast`).

The velocity mode updates every ``update_every`` samples; the n steps between two updates are one *block*. The
fast loop takes one propagation step per block (:func:`propagate_to_end`) and recovers the covariance of the
samples inside the blocks afterwards, for all blocks of a piece at once (:func:`inner_diagonals`). Same
recursions as the step-by-step loop, to rounding error (``docs/method.md``, "Propagation"):

- **state**: with ``Z = [R | v | p | g]`` (3 x 6), one step is ``Z+ = Z A`` with ``A = [[exp((w - bg) dt), (a - ba)
  dt, 0, 0], [0, 1, dt, 0], [0, 0, 1, 0], [0, dt, 0, 1]]`` (6 x 6); the states of all n steps are the prefix
  products ``Z_0 A_0 ... A_k``, computed by a Hillis-Steele scan in ceil(log2(n + 1)) batched products (the value
  at step k depends only on the steps up to k, whatever the block's length);
- **covariance at the block's end**: ``F_j = [[N_j, C_j, 0], [0, I, 0], [0, 0, I]]`` with the state-independent
  ``N_j = I + A_nav dt_j`` and ``C_j = -G9_j dt_j`` (:mod:`pdr_core.filter.fast`). Then ``P_n = Phi P_0 Phi^T +
  sum_j (Phi_{n<-j+1} L_j)(Phi_{n<-j+1} L_j)^T`` (``Q_j = L_j L_j^T``), with ``Phi = F_{n-1} ... F_0``. The
  products of the N's have a closed form (``[[I, 0, 0], [S t1, I, 0], [S t2, t1 I, I]]``, ``S = skew(g)``, t1 the
  sum of the dt's, t2 the sum of their products two by two), so ``N_{n<-j+1} G9_j`` is G9 at the *flowed* state
  ``(R_j, v_j + g t1, p_j + t1 v_j + t2 g)`` plus ``t1 R_j`` in its (position, accelerometer) block: the terms
  ``T_j = N_{n<-j+1} C_j`` of all steps come in a few batched calls, ``Phi``'s bias block is their sum and
  ``Phi_{n<-j+1}``'s their suffix sums. ``P_n`` is then one product ``[Phi P_0 | M^T] [[Phi^T], [M]]`` with the
  stacked noise factors M (15 n x 18);
- **covariance inside the blocks**: the step recursion ``P+ = F P F^T + Q`` on the nine rows that change (the
  bias and misalignment rows only gain their random walks), batched over the blocks of a piece (the state and
  block-start covariance of each block are known by then).

The dt-only quantities of a block (the flow weights t1, t2, the noise scalings) are computed for all blocks of a
length at once (:func:`block_constants`). Every block is computed from its own start: a block cut by the end of a
piece is recomputed whole in the next piece (:class:`pdr_core.filter.fast.FastFilter` carries its start and its
inputs), so pieces give the numbers of one run bit for bit.
"""

from __future__ import annotations

import numpy as np

from pdr_core.config import STATE_DIM
from pdr_core.filter.fast_kernels import _HAT, _hat_pair_transposed
from pdr_core.filter.lie import _rotation_coefficients

_HAT_PAIR_T = _hat_pair_transposed()
_I3 = np.eye(3)
D = STATE_DIM


class BlockConstants:
    """The dt-only quantities of ``nb`` blocks of n steps of B recordings (leading axis: the block).

    Attributes: ``dt`` (nb, n, B, 1); ``flow`` (nb, n, B, 3, 2) the weights ``[[1, t1], [0, 1], [t1, t2]]`` of the
    flowed velocity and position of each step (to the block's end); ``t1`` (nb, n, B, 1, 1); ``NT`` (nb, B, 9, 9)
    the transpose of the product of the N's over the block; ``f6`` (nb, n, B, 6, 1) ``-sqrt(q / dt)`` of the gyro
    and accelerometer noise; ``sqb`` (nb, n, B, 6, 1) ``sqrt(q dt)`` of the bias walks; ``sqw`` (nb, n, B, 9) of
    the bias and misalignment walks; ``rows`` (nb, n, B, 3, 6) the last three rows of the step matrices A.
    """

    def __init__(self, dt_s: np.ndarray, g_w: np.ndarray | None, q6: np.ndarray, q_walk: np.ndarray) -> None:
        nb, n, B = dt_s.shape
        dt = np.ascontiguousarray(dt_s, dtype=float)
        # t1_j = sum_{i > j} dt_i, t2_j = sum_{i > j} dt_i t1_i (to the block's end); T1, T2 over the whole block
        rc = np.cumsum(dt[:, ::-1], axis=1)[:, ::-1]
        t1 = np.zeros_like(dt)
        t1[:, :-1] = rc[:, 1:]
        r2 = np.cumsum((dt * t1)[:, ::-1], axis=1)[:, ::-1]
        t2 = np.zeros_like(dt)
        t2[:, :-1] = r2[:, 1:]
        T1, T2 = rc[:, 0], r2[:, 0]  # (nb, B)
        self.n, self.B = n, B
        self.dt = dt[..., None]  # (nb, n, B, 1)
        self.dt3 = dt[..., None, None]  # (nb, n, B, 1, 1)
        self.t1 = t1[..., None, None]
        flow = np.zeros((nb, n, B, 3, 2))
        flow[..., 0, 0] = flow[..., 1, 1] = 1.0
        flow[..., 0, 1] = flow[..., 2, 0] = t1
        flow[..., 2, 1] = t2
        self.flow = flow
        NT = np.broadcast_to(np.eye(9), (nb, B, 9, 9)).copy()
        if g_w is not None:
            S = (g_w @ _HAT).reshape(3, 3)
            NT[:, :, 0:3, 3:6] = -S * T1[..., None, None]
            NT[:, :, 0:3, 6:9] = -S * T2[..., None, None]
        NT[:, :, 3:6, 6:9] = _I3 * T1[..., None, None]
        self.NT = NT
        q6 = np.asarray(q6, dtype=float).reshape(6)
        q_walk = np.asarray(q_walk, dtype=float).reshape(9)
        self.f6 = -np.sqrt(q6 / dt[..., None])[..., None]
        self.sqb = np.sqrt(q_walk[:6] * dt[..., None])[..., None]
        self.sqw = np.sqrt(q_walk * dt[..., None])
        rows = np.zeros((nb, n, B, 3, 6))
        rows[..., 0, 3] = rows[..., 1, 4] = rows[..., 2, 5] = 1.0
        rows[..., 0, 4] = rows[..., 2, 3] = dt
        self.rows = rows

    def at(self, k: int) -> tuple:
        """The quantities of block k: dt (n, B, 1), dt3, flow, t1, NT, f6, sqb, sqw, rows (views)."""
        return self.dt[k], self.dt3[k], self.flow[k], self.t1[k], self.NT[k], self.f6[k], self.sqb[k], self.sqw[k], self.rows[k]


def block_constants(dt_s: np.ndarray, g_w: np.ndarray | None, q6: np.ndarray, q_walk: np.ndarray) -> BlockConstants:
    """:class:`BlockConstants` of blocks whose step intervals are ``dt_s`` (nb, n, B), s; ``g_w`` gravity (3,) or
    None (gravity-free input); q6 the gyro and accelerometer noise densities (6,), q_walk the bias and
    misalignment random walks (9,)."""
    return BlockConstants(dt_s, g_w, q6, q_walk)


class PreintWork:
    """Work arrays of :func:`propagate_to_end` for blocks of n steps of B recordings; constant entries set once."""

    def __init__(self, n: int, B: int, g_w: np.ndarray | None) -> None:
        self.C = np.zeros((n + 1, B, 6, 6))  # C[0]: [[R v p g], [0 I]], C[1:]: the step matrices, then their prefix products
        self.C[0, :, 3:, 3:] = np.eye(3)
        if g_w is not None:
            self.C[0, :, :3, 5] = g_w
        self.XsT = np.zeros((n, B, 3, 9))  # [I | skew(v~)^T | skew(p~)^T]
        self.XsT[..., :3] = _I3
        self.Tt = np.zeros((n, B, 6, 9))  # T_j^T: the flowed noise Jacobians times -dt (R V P columns)
        self.V = np.zeros((B, D + 15 * n, D))  # [[Phi^T], [M]]
        self.V[:, :D, :D] = np.eye(D)
        self.Mt = _view(self.V[:, D:], (B, n, 15, D))  # the noise factors of the steps (B, n, 15, 18)
        self.MtT = self.Mt.transpose(1, 0, 2, 3)  # (n, B, 15, 18)
        self.U = np.empty((B, D, D + 15 * n))  # [Phi P_0 | M^T]
        self.UMt = _view(self.U[:, :, D:], (B, D, n, 15))
        self.PhiT = self.V[:, :D]  # (B, 18, 18)
        sB, sn, sr, sc = self.Mt.strides
        self.walk_diag = np.lib.stride_tricks.as_strided(self.Mt[:, :, 6:, 9:], (n, B, 9), (sn, sB, sr + sc))  # diagonal of the walk factors
        self.E33 = _view(self.C[1:, :, :3, :3], (n * B, 3, 3))  # the step rotations


def _view(a: np.ndarray, shape: tuple) -> np.ndarray:
    """``a`` reshaped without a copy (raises where that is impossible)."""
    v = a.view()
    v.shape = shape
    return v


def _so3_exp_into(phi: np.ndarray, out: np.ndarray) -> None:
    """Exponentials of ``phi`` (M, 3) into ``out`` (M, 3, 3): ``(1 - b t^2) I + a K + b phi phi^T``, as
    :func:`pdr_core.filter.fast_kernels._so3_exp`."""
    a, b, th2 = _rotation_coefficients(phi)
    np.multiply(b, phi[:, :, None] * phi[:, None, :], out=out)
    out += a * (phi @ _HAT).reshape(-1, 3, 3)
    out += (1.0 - b * th2) * _I3


def propagate_to_end(X: np.ndarray, bias: np.ndarray, P: np.ndarray, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, cst: tuple, work: PreintWork) -> tuple[np.ndarray, np.ndarray]:
    """The n steps of one block from the state ``X`` (B, 3, 5), biases (B, 6) and covariance P (B, 18, 18).

    gyro_rad_s, acc_m_s2 (n, B, 3): the inputs of the steps (each step's previous sample); ``cst``: the block's
    :meth:`BlockConstants.at`. Returns ``Z`` (n + 1, B, 3, 6), ``[R | v | p | g]`` before the first step and after
    each (a view into the work arrays, valid until the next call), and the covariance after the last step
    (B, 18, 18), not symmetrised.
    """
    dt, dt3, flow, t1, NT, f6, sqb, sqw, rows = cst
    n, B = gyro_rad_s.shape[:2]
    C = work.C
    # 1. the step matrices A_j and their prefix products Z_0 A_0 ... A_k (Hillis-Steele)
    C[0, :, :3, :5] = X
    C[1:, :, 3:] = rows
    _so3_exp_into(((gyro_rad_s - bias[:, :3]) * dt).reshape(n * B, 3), work.E33)
    C[1:, :, :3, 3] = (acc_m_s2 - bias[:, 3:]) * dt
    C[1:, :, :3, 4:] = 0.0
    s = 1
    while s <= n:
        np.matmul(C[:-s], C[s:], out=C[s:])
        s *= 2
    Z = C[:, :, :3]
    # 2. the flowed noise Jacobians T_j^T = -dt (N_{n<-j+1} G9_j)^T: gyro rows R^T [I | skew(v~)^T | skew(p~)^T],
    # accelerometer rows [0 | R^T | t1 R^T], with [v~ | p~] = [v | p | g] flow
    R = Z[:n, :, :, :3]
    vp = Z[:n, :, :, 3:6] @ flow  # (n, B, 3, 2)
    XsT, Tt = work.XsT, work.Tt
    XsT[..., 3:] = (vp.reshape(n * B, 6) @ _HAT_PAIR_T).reshape(n, B, 3, 6)
    Rt = R.mT * -dt3
    np.matmul(Rt, XsT, out=Tt[:, :, :3])
    Tt[:, :, 3:, 3:6] = Rt
    np.multiply(Rt, t1, out=Tt[:, :, 3:, 6:9])
    # suffix sums: cs[j] = sum_{i >= j} T_i^T; Phi's bias block is cs[0], Phi_{n<-j+1}'s is cs[j + 1]
    cs = np.cumsum(Tt[::-1], axis=0)[::-1]
    # 3. the noise factors M_j^T = (Phi_{n<-j+1} L_j)^T (15 x 18): [T_j^T (-sqrt(q / dt)) | 0], [cs[j+1] sqrt(qb dt) |
    # diag(sqrt(qb dt)) | 0], [0 | 0 | diag(sqrt(qr dt))]
    Mt = work.MtT
    np.multiply(Tt, f6, out=Mt[:, :, :6, :9])
    np.multiply(cs[1:], sqb[:-1], out=Mt[:-1, :, 6:12, :9])
    work.walk_diag[:] = sqw
    # 4. P_n = [Phi P_0 | M^T] [[Phi^T], [M]]
    PhiT = work.PhiT
    PhiT[:, :9, :9] = NT
    PhiT[:, 9:15, :9] = cs[0]
    U = work.U
    np.matmul(PhiT.mT, P, out=U[:, :, :D])
    work.UMt[:] = work.Mt.transpose(0, 3, 1, 2)
    return Z, U @ work.V


_CHUNK_BLOCKS = 128  # blocks of inner_diagonals at once (its work arrays stay in the cache)


def inner_diagonals(P0: np.ndarray, X_prior: np.ndarray, dt_s: np.ndarray, g_w: np.ndarray | None, q6: np.ndarray, q_walk: np.ndarray, buffers: dict | None = None) -> np.ndarray:
    """The diagonal of P after each step of ``nb`` blocks of n steps of B recordings: :func:`_inner_diagonals` in
    chunks of :data:`_CHUNK_BLOCKS` blocks. Returns (nb, n, B, 18). ``buffers``: a dict that keeps the work arrays
    between calls (the caller's, freed with it; fresh pages cost more than the arithmetic here), or None."""
    nb = dt_s.shape[0]
    buffers = {} if buffers is None else buffers
    if nb <= _CHUNK_BLOCKS:
        return _inner_diagonals(P0, X_prior, dt_s, g_w, q6, q_walk, buffers)
    out = np.empty(dt_s.shape + (D,))
    for a in range(0, nb, _CHUNK_BLOCKS):
        sl = slice(a, a + _CHUNK_BLOCKS)
        out[sl] = _inner_diagonals(P0[sl], X_prior[sl], dt_s[sl], g_w, q6, q_walk, buffers)
    return out


def _buffers(n: int, M: int, kept: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """G (n, M, 9, 15), G9 (n, M, 9, 6) and [0 | C q / dt] (n, M, 9, 15) of :func:`_inner_diagonals`, kept in
    ``kept`` by size (a few sizes per run: the blocks of a chunk). Their entries that are written are written at
    every call."""
    key = (n, M)
    bufs = kept.get(key)
    if bufs is None:
        if len(kept) > 8:
            kept.clear()
        bufs = kept[key] = (np.zeros((n, M, 9, 15)), np.zeros((n, M, 9, 6)), np.zeros((n, M, 9, 15)))
    return bufs


def _inner_diagonals(P0: np.ndarray, X_prior: np.ndarray, dt_s: np.ndarray, g_w: np.ndarray | None, q6: np.ndarray, q_walk: np.ndarray, buffers: dict) -> np.ndarray:
    """The diagonal of P after each step of ``nb`` blocks of n steps of B recordings, all blocks at once.

    P0 (nb, B, 18, 18): the covariance at each block's start; X_prior (nb, n, B, 3, 5): the state before each step;
    dt_s (nb, n, B). Returns (nb, n, B, 18). The recursion ``P+ = F P F^T + Q`` (as
    :func:`pdr_core.filter.fast._propagate`, without its per-step symmetrisation) on the rows that change: F's
    top rows are ``[I + G | 0]`` with ``G = [A_nav dt | -G9 dt]`` (9 x 15), so the first 15 rows W of P become
    ``FT = W[:9] + G W`` (rows 0:9 of F P) and ``P9 = FT[:, :9] + (FT[:, :15] + [0 | C q / dt]) G^T`` (with the
    noise ``G9 Q6 G9^T dt = C (q / dt) C^T``, ``C = -G9 dt``); the bias rows take FT's bias columns and their walks.
    """
    nb, n, B = dt_s.shape
    M = nb * B
    Xp = np.moveaxis(X_prior, 1, 0).reshape(n, M, 3, 5)  # step-major
    dt = np.moveaxis(dt_s, 1, 0).reshape(n, M)
    dt3 = dt[..., None, None]
    R = Xp[..., :3]
    # G (n, M, 9, 15): [A_nav dt | C], C = -dt G9, G9 = [[R, 0], [skew(v) R, R], [skew(p) R, 0]] (buffers kept
    # between calls: their zero entries stay zero)
    G, G9, Cq = _buffers(n, M, buffers)
    G9[..., 0:3, 0:3] = R
    G9[..., 3:6, 3:6] = R
    vp_hat = (Xp[..., 3:].reshape(n * M, 3, 2).transpose(0, 2, 1).reshape(n * M * 2, 3) @ _HAT).reshape(n, M, 2, 3, 3)
    np.matmul(vp_hat[:, :, 0], R, out=G9[..., 3:6, 0:3])
    np.matmul(vp_hat[:, :, 1], R, out=G9[..., 6:9, 0:3])
    np.multiply(G9, -dt3, out=G[..., 9:15])
    flat = G.reshape(n, M, 135)
    for i in range(3):  # A_nav dt: P row += V dt, V row += skew(g) R dt
        flat[:, :, (6 + i) * 15 + 3 + i] = dt
    S = np.zeros((3, 3)) if g_w is None else (g_w @ _HAT).reshape(3, 3)
    for i in range(3):
        for j in range(3):  # all nine: the buffer may hold another gravity's
            flat[:, :, (3 + i) * 15 + j] = S[i, j] * dt
    Gt = G.mT
    # [0 | C q / dt] = [0 | -G9 q]: one product of the stacked rows of G9 with diag(-q)
    Cq[..., 9:15] = (G9.reshape(n * M * 9, 6) @ np.diag(-np.asarray(q6, dtype=float).reshape(6))).reshape(n, M, 9, 6)
    P = np.array(P0, dtype=float).reshape(M, D, D)
    W = P[:, :15].copy()  # rows R V P and the biases
    bias_diag = np.lib.stride_tricks.as_strided(W[:, 9:, 9:], (M, 6), (W.strides[0], W.strides[1] + W.strides[2]))
    walk = np.cumsum(np.asarray(q_walk, dtype=float) * dt[..., None], axis=0)  # (n, M, 9)
    diag0 = np.diagonal(P, axis1=1, axis2=2)[:, 9:15]
    out = np.empty((n, M, D))
    out[:, :, 9:] = np.diagonal(P, axis1=1, axis2=2)[:, 9:] + walk
    for k in range(n):
        FT = G[k] @ W
        FT += W[:, :9]
        P9 = (FT[:, :, :15] + Cq[k]) @ Gt[k]
        P9 += FT[:, :, :9]
        W[:, :9, :9] = P9
        W[:, :9, 9:] = FT[:, :, 9:]
        W[:, 9:15, :9] = FT[:, :, 9:15].mT
        bias_diag[:] = diag0 + walk[k, :, :6]
        out[k, :, :9] = np.diagonal(P9, axis1=1, axis2=2)
    return np.moveaxis(out.reshape(n, nb, B, D), 0, 1)
