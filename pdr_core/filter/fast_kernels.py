"""The small kernels of the fast loop (:mod:`pdr_core.filter.fast`): the so(3) generators, the batched exponential
with its left Jacobian (and a scalar one), and the closed-form Cholesky inverse of the 3 x 3 innovation covariance
with its pivot checks. Private to the fast loop (their names keep the underscore); tested through it."""

from __future__ import annotations

import math

import numpy as np

from pdr_core.filter.iekf import NONFINITE, NOT_PD, OK
from pdr_core.filter.lie import _rotation_coefficients

_I3 = np.eye(3)
# up to this many recordings, the 3 x 3 algebra (exponentials, the Cholesky factor of S) is done in Python
# floats: for tiny arrays a NumPy call costs about a microsecond whatever it computes
_SCALAR_MAX_B = 2
_INF = math.inf
_TINY = 1e-300  # floor of a pivot under the square root (failed recordings only: a real pivot is far larger)
_ZERO33 = [[0.0] * 3] * 3

# so(3) generators: hat(w) = (w @ _HAT).reshape(..., 3, 3) (constant, never written)
_HAT = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=float)


def _hat_pair_transposed() -> np.ndarray:
    """(6, 18) map from ``[v | p]`` (3 x 2, flattened) to ``[skew(v)^T | skew(p)^T]`` (3 x 6, flattened)."""
    hat3 = _HAT.reshape(3, 3, 3)  # hat3[c] = skew(e_c)
    C = np.zeros((3, 2, 3, 2, 3))  # (component c, column m of [v | p]) -> (row i, block m, column j)
    for m in range(2):
        C[:, m, :, m, :] = hat3.transpose(0, 2, 1)
    return C.reshape(6, 18)


# --- 3 x 3 algebra, batched (NumPy) or per recording (Python floats) ------------------------------------------------
def _so3_exp_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exponentials of ``phi`` (B, k, 3) -> (B, k, 3, 3), and the left Jacobian of ``phi[:, 0]`` (B, 3, 3).

    As :func:`pdr_core.filter.lie.so3_exp_left_jacobian`: ``exp = I + a K + b K^2``, ``J = I + b K + d K^2`` with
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


def _so3_exp(phi: np.ndarray) -> np.ndarray:
    """Exponentials of ``phi`` (M, 3) -> (M, 3, 3): ``(1 - b t^2) I + a K + b phi phi^T`` (Rodrigues with ``K^2 =
    phi phi^T - t^2 I``, no batched K @ K), with the coefficients a, b of :func:`pdr_core.filter.lie._rotation_coefficients`."""
    a, b, th2 = _rotation_coefficients(phi)
    Exp = b * (phi[:, :, None] * phi[:, None, :])
    Exp += a * (phi @ _HAT).reshape(-1, 3, 3)
    Exp += (1.0 - b * th2) * _I3
    return Exp


def _so3_exp_jacobian_scalar(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_so3_exp_jacobian` in Python floats, for a few recordings."""
    B, k = phi.shape[:2]
    mats = []  # B * k exponentials, then B Jacobians
    firsts = []
    for i, (x, y, z) in enumerate(phi.reshape(-1, 3).tolist()):
        th = math.sqrt(max(x * x + y * y + z * z, 1e-300))
        if not th < _INF:  # an overflowed correction (a diverging run): NaN, for the checks to find
            th = math.nan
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
    return _cholesky_inverse_checked(HPHt, noise_diag)[0]


def _cholesky_inverse_checked(HPHt: np.ndarray, noise_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``L^-1`` (B, 3, 3) where ``S = HPHt + diag(noise_diag) = L L^T`` (B, 3, 3), by the closed-form factor, and
    the failure codes (B,) of :data:`pdr_core.filter.iekf.STOP_REASONS` where a pivot is not a positive finite number
    (None when every pivot is; the factor of a failed recording is garbage, finite or not)."""
    B = HPHt.shape[0]
    if B <= _SCALAR_MAX_B:
        rows, codes = [], None
        for b, (s, n) in enumerate(zip(HPHt.reshape(-1, 9).tolist(), noise_diag.tolist())):
            r = _cholesky_inverse_scalar(s[0] + n[0], s[3], s[4] + n[1], s[6], s[7], s[8] + n[2])
            if type(r) is int:
                codes = np.zeros(B, dtype=np.int64) if codes is None else codes
                codes[b] = r
                r = _ZERO33
            rows.append(r)
        return np.array(rows), codes
    s = HPHt.reshape(-1, 9).T  # rows: s00 s01 s02 s10 s11 s12 s20 s21 s22, each (B,)
    n = noise_diag.T
    with np.errstate(all="ignore"):  # the factors of failed recordings may overflow; they are not used
        p0 = s[0] + n[0]
        l00 = np.sqrt(np.maximum(p0, _TINY))
        l10, l20 = s[3] / l00, s[6] / l00
        p1 = s[4] + n[1] - l10 * l10
        l11 = np.sqrt(np.maximum(p1, _TINY))
        l21 = (s[7] - l20 * l10) / l11
        p2 = s[8] + n[2] - l20 * l20 - l21 * l21
        l22 = np.sqrt(np.maximum(p2, _TINY))
        M = np.zeros((B, 3, 3))
        M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = 1.0 / l00, 1.0 / l11, 1.0 / l22
        M[:, 1, 0] = -l10 * M[:, 0, 0] * M[:, 1, 1]
        M[:, 2, 1] = -l21 * M[:, 1, 1] * M[:, 2, 2]
        M[:, 2, 0] = -(l20 * M[:, 0, 0] + l21 * M[:, 1, 0]) * M[:, 2, 2]
    pivots = np.stack([p0, p1, p2])
    if np.all((pivots > 0) & (pivots < np.inf)):
        return M, None
    finite = np.all(np.isfinite(pivots), axis=0)
    codes = np.where(finite, np.where(np.all(pivots > 0, axis=0), OK, NOT_PD), NONFINITE)
    return M, codes


def _cholesky_inverse_scalar(s00: float, s10: float, s11: float, s20: float, s21: float, s22: float) -> list | int:
    """:func:`_cholesky_inverse` of one matrix given by its lower triangle, in Python floats; a failure code
    instead when a pivot is not a positive finite number."""
    if not 0.0 < s00 < _INF:
        return _pivot_failure(s00)
    l00 = math.sqrt(s00)
    l10, l20 = s10 / l00, s20 / l00
    p1 = s11 - l10 * l10
    if not 0.0 < p1 < _INF:
        return _pivot_failure(p1)
    l11 = math.sqrt(p1)
    l21 = (s21 - l20 * l10) / l11
    p2 = s22 - l20 * l20 - l21 * l21
    if not 0.0 < p2 < _INF:
        return _pivot_failure(p2)
    l22 = math.sqrt(p2)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    return [[m00, 0.0, 0.0], [m10, m11, 0.0], [-(l20 * m00 + l21 * m10) * m22, -l21 * m11 * m22, m22]]


def _pivot_failure(p: float) -> int:
    return NOT_PD if -_INF < p <= 0.0 else NONFINITE
