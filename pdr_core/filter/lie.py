"""SO(3) helpers, batched over leading axes: skew, exp, log, quaternions (w x y z), slerp.

Conventions: rotation matrices map frame-B vectors to frame-A (``R_ab``); quaternions are Hamilton,
scalar first (``q_wxyz``) and represent the same rotation as the matrix.
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-8


def skew(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of ``w``, (..., 3) -> (..., 3, 3), so that ``skew(a) @ b = a x b``."""
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1] = -w[..., 2]
    S[..., 0, 2] = w[..., 1]
    S[..., 1, 0] = w[..., 2]
    S[..., 1, 2] = -w[..., 0]
    S[..., 2, 0] = -w[..., 1]
    S[..., 2, 1] = w[..., 0]
    return S


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (..., 3) rad -> (..., 3, 3); exact series near zero."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.sum(phi * phi, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < _SMALL
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(th_safe) / th_safe)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - np.cos(th_safe)) / (th_safe * th_safe))
    K = skew(phi)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`so3_exp`, (..., 3, 3) -> (..., 3) rad, angle in [0, pi]."""
    R = np.asarray(R, dtype=float)
    q = rot_to_quat(R)
    # q and -q are the same rotation: take w >= 0 so the angle is in [0, pi]
    q = np.where(q[..., :1] < 0, -q, q)
    return quat_to_rotvec(q)


def quat_to_rotvec(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) -> rotation vector (..., 3) rad (angle 2 atan2(|v|, w))."""
    q = np.asarray(q_wxyz, dtype=float)
    w = q[..., 0]
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(n, w)
    small = n < 1e-12
    scale = np.where(small, 2.0 / np.where(np.abs(w) < 1e-300, 1.0, w), ang / np.where(small, 1.0, n))
    return v * scale[..., None]


def rotvec_to_quat(phi: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) rad -> unit quaternion (..., 4), w >= 0 for angles below pi."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)
    half = 0.5 * th
    small = th < 1e-8
    k = np.where(small, 0.5 - th * th / 48.0, np.sin(half) / np.where(small, 1.0, th))
    return np.concatenate([np.cos(half)[..., None], phi * k[..., None]], axis=-1)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (..., 4) w x y z quaternions."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) w x y z -> rotation matrix (..., 3, 3). The input is normalised first."""
    q = quat_normalize(q_wxyz)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) w x y z (Shepperd's method, w >= 0)."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack(
        [
            np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    k = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def quat_slerp(t_query: np.ndarray, t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of quaternions sampled at increasing times ``t`` onto ``t_query``.

    Queries outside ``[t[0], t[-1]]`` are clamped to the end samples. Signs of consecutive samples are
    made consistent first, so the shortest arc is always taken.
    """
    t = np.asarray(t, dtype=float)
    tq = np.asarray(t_query, dtype=float)
    q = quat_normalize(q_wxyz).copy()
    # shortest-arc sign continuity
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    q = q * flips[:, None]
    if len(t) == 1:
        return np.repeat(q, len(tq), axis=0)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    u = np.clip((tq - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
    q0, q1 = q[i], q[i + 1]
    rel = quat_mul(quat_conj(q0), q1)
    rel = np.where(rel[..., :1] < 0, -rel, rel)
    return quat_normalize(quat_mul(q0, rotvec_to_quat(quat_to_rotvec(rel) * u[:, None])))


# --- SO(3) left Jacobian, SE_2(3) exponential and logarithm, re-orthonormalisation ----------------
# Below this squared angle (rad^2) the coefficients (t - sin t)/t^3 and that of the inverse Jacobian use
# their Taylor series (first neglected term below 1e-17 there): their closed forms lose digits to cancellation.
_SMALL_J = 1e-4
# generators of so(3): skew(w) = w @ _SO3_GENERATORS, reshaped to 3 x 3 (constant, never written)
_SO3_GENERATORS = np.array(
    [[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=float
)
_I3 = np.eye(3)


def hat(w: np.ndarray) -> np.ndarray:
    """The so(3) hat map, equal to :func:`skew`, as one product with the generators: (..., 3) -> (..., 3, 3)."""
    return (w @ _SO3_GENERATORS).reshape(w.shape[:-1] + (3, 3))


def _rotation_coefficients(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sin(t)/t``, ``(1 - cos t)/t^2 = 2 (sin(t/2)/t)^2`` and ``t^2`` for t = |phi|, each (..., 1, 1).

    Both forms are free of cancellation, so no small-angle branch is needed; t is floored at 1e-150,
    where they already equal their limits 1 and 1/2.
    """
    th2 = (phi * phi).sum(-1)[..., None, None]
    th = np.sqrt(np.maximum(th2, 1e-300))
    half_sinc = np.sin(0.5 * th) / th
    return np.sin(th) / th, 2.0 * half_sinc * half_sinc, th2


def so3_exp_small(phi: np.ndarray) -> np.ndarray:
    """:func:`so3_exp` in fewer operations (no small-angle branch), (..., 3) rad -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    a, b, _ = _rotation_coefficients(phi)
    K = hat(phi)
    return _I3 + a * K + b * (K @ K)


def so3_exp_left_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exponential and left Jacobian of SO(3) from one evaluation of the coefficients.

    Parameters
    ----------
    phi : (..., 3) rotation vector, rad.

    Returns
    -------
    R : (..., 3, 3) ``exp(phi) = I + a K + b K^2``.
    J : (..., 3, 3) left Jacobian ``J(phi) = I + b K + d K^2`` (K = skew(phi), d = (1 - a)/t^2,
        by its series below ``t^2 = 1e-4``), so that ``exp(phi + dphi) ~ exp(J dphi) exp(phi)``.
    """
    phi = np.asarray(phi, dtype=float)
    a, b, th2 = _rotation_coefficients(phi)
    small = th2 < _SMALL_J
    d = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0, (1.0 - a) / np.where(small, 1.0, th2))
    K = hat(phi)
    K2 = K @ K
    return _I3 + a * K + b * K2, _I3 + b * K + d * K2


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3), (..., 3) rad -> (..., 3, 3); see :func:`so3_exp_left_jacobian`."""
    return so3_exp_left_jacobian(phi)[1]


def so3_left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of the SO(3) left Jacobian, (..., 3) rad -> (..., 3, 3), valid for |phi| < 2 pi.

    ``J^-1 = I - K/2 + e K^2`` with ``e = 1/t^2 - (1 + cos t) / (2 t sin t)``.
    """
    phi = np.asarray(phi, dtype=float)
    th2 = (phi * phi).sum(-1)[..., None, None]
    small = th2 < _SMALL_J
    th = np.sqrt(np.where(small, 1.0, th2))
    e = np.where(
        small,
        1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0,
        1.0 / (th * th) - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)),
    )
    K = hat(phi)
    return _I3 - 0.5 * K + e * (K @ K)


def se23_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of SE_2(3) (extended poses: rotation, velocity, position).

    Parameters
    ----------
    xi : (..., 9) tangent vector ``[xi_R (rad), xi_v (m/s), xi_p (m)]``.

    Returns
    -------
    (..., 5, 5) matrix ``[[exp(xi_R), J xi_v, J xi_p], [0, 1, 0], [0, 0, 1]]``, J the SO(3) left Jacobian.
    """
    xi = np.asarray(xi, dtype=float)
    R, J = so3_exp_left_jacobian(xi[..., 0:3])
    T = np.zeros(xi.shape[:-1] + (5, 5))
    T[..., :3, :3] = R
    T[..., :3, 3] = (J @ xi[..., 3:6, None])[..., 0]
    T[..., :3, 4] = (J @ xi[..., 6:9, None])[..., 0]
    T[..., 3, 3] = 1.0
    T[..., 4, 4] = 1.0
    return T


def se23_log(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`se23_exp`, (..., 5, 5) -> (..., 9), rotation angle in [0, pi]."""
    T = np.asarray(T, dtype=float)
    phi = so3_log(T[..., :3, :3])
    Jinv = so3_left_jacobian_inv(phi)
    xi_v = (Jinv @ T[..., :3, 3, None])[..., 0]
    xi_p = (Jinv @ T[..., :3, 4, None])[..., 0]
    return np.concatenate([phi, xi_v, xi_p], axis=-1)


def so3_orthonormalize(R: np.ndarray) -> np.ndarray:
    """One Newton step towards the nearest rotation: ``R (3 I - R^T R) / 2``, (..., 3, 3).

    For a matrix that is orthonormal up to rounding (error e) the result is orthonormal up to O(e^2);
    it leaves an exact rotation unchanged up to rounding.
    """
    R = np.asarray(R, dtype=float)
    return R @ (1.5 * _I3 - 0.5 * (R.mT @ R))
