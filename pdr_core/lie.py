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
