"""SO(3) and SE_2(3) helpers in torch, batched over leading axes: the replica of :mod:`pdr_core.filter.lie`.

Same conventions (rotation matrices ``R_ab`` map frame-B vectors to frame-A; quaternions Hamilton, w x y z)
and the same formulas, so that float64 results agree with the NumPy side to rounding error. Every function
is differentiable with finite gradients everywhere, zero angle included: small-angle coefficients switch
to their Taylor series by ``torch.where`` below ``|phi|^2 = SMALL_ANGLE2_RAD2`` (the threshold of
:mod:`pdr_core.filter.lie`), and the closed forms only ever see a safe denominator.
"""

from __future__ import annotations

import torch

from pdr_core.filter.lie import _SMALL_J as SMALL_ANGLE2_RAD2

Tensor = torch.Tensor


def hat(w: Tensor) -> Tensor:
    """The so(3) hat map (``skew``), (..., 3) -> (..., 3, 3), so that ``hat(a) @ b = a x b``."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(w.shape[:-1] + (3, 3))


skew = hat


def _rotation_coefficients(phi: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``a = sin(t)/t``, ``b = (1 - cos t)/t^2``, ``d = (1 - a)/t^2`` and ``t^2`` for t = |phi|, each (..., 1, 1).

    Below ``t^2 = SMALL_ANGLE2_RAD2`` the series (first neglected term under 1e-21) replace the closed forms,
    whose gradients lose digits to cancellation near zero (and would divide by zero at zero).
    """
    th2 = (phi * phi).sum(-1)[..., None, None]
    small = th2 < SMALL_ANGLE2_RAD2
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    s2 = th2 * th2
    a_series = 1.0 - th2 / 6.0 + s2 / 120.0 - s2 * th2 / 5040.0
    b_series = 0.5 - th2 / 24.0 + s2 / 720.0 - s2 * th2 / 40320.0
    d_series = 1.0 / 6.0 - th2 / 120.0 + s2 / 5040.0 - s2 * th2 / 362880.0
    a_closed = torch.sin(th) / th
    half_sinc = torch.sin(0.5 * th) / th
    a = torch.where(small, a_series, a_closed)
    b = torch.where(small, b_series, 2.0 * half_sinc * half_sinc)
    d = torch.where(small, d_series, (1.0 - a_closed) / (th * th))
    return a, b, d, th2


def _eye3(like: Tensor) -> Tensor:
    return torch.eye(3, dtype=like.dtype, device=like.device)


def so3_exp_small(phi: Tensor) -> Tensor:
    """Rodrigues' formula ``I + a K + b K^2`` (K = hat(phi)), (..., 3) rad -> (..., 3, 3)."""
    a, b, _, _ = _rotation_coefficients(phi)
    K = hat(phi)
    return _eye3(phi) + a * K + b * (K @ K)


so3_exp = so3_exp_small


def so3_exp_left_jacobian(phi: Tensor) -> tuple[Tensor, Tensor]:
    """Exponential ``I + a K + b K^2`` and left Jacobian ``I + b K + d K^2`` of SO(3), each (..., 3, 3).

    ``phi`` (..., 3) rad; ``exp(phi + dphi) ~ exp(J dphi) exp(phi)``.
    """
    a, b, d, _ = _rotation_coefficients(phi)
    K = hat(phi)
    K2 = K @ K
    eye = _eye3(phi)
    return eye + a * K + b * K2, eye + b * K + d * K2


def so3_left_jacobian(phi: Tensor) -> Tensor:
    """Left Jacobian of SO(3), (..., 3) rad -> (..., 3, 3)."""
    return so3_exp_left_jacobian(phi)[1]


def se23_exp(xi: Tensor) -> Tensor:
    """Exponential of SE_2(3): (..., 9) ``[xi_R rad, xi_v m/s, xi_p m]`` -> (..., 5, 5)
    ``[[exp(xi_R), J xi_v, J xi_p], [0, 1, 0], [0, 0, 1]]`` (J the SO(3) left Jacobian)."""
    R, J = so3_exp_left_jacobian(xi[..., 0:3])
    vp = J @ torch.stack([xi[..., 3:6], xi[..., 6:9]], dim=-1)  # (..., 3, 2)
    top = torch.cat([R, vp], dim=-1)  # (..., 3, 5)
    bottom = torch.eye(5, dtype=xi.dtype, device=xi.device)[3:].expand(xi.shape[:-1] + (2, 5))
    return torch.cat([top, bottom], dim=-2)


def so3_orthonormalize(R: Tensor) -> Tensor:
    """One Newton step towards the nearest rotation, ``R (3 I - R^T R) / 2``, (..., 3, 3)."""
    return R @ (1.5 * _eye3(R) - 0.5 * (R.mT @ R))


def quat_to_rot(q_wxyz: Tensor) -> Tensor:
    """Unit quaternion (..., 4) w x y z -> rotation matrix (..., 3, 3); the input is normalised first."""
    q = q_wxyz / torch.linalg.vector_norm(q_wxyz, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rot_to_quat(R: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) w x y z, w >= 0 (Shepperd's method).

    The candidate with the largest pivot is chosen by index (no branch on values); it is then normalised.
    """
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    r01, r02, r10, r12, r20, r21 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0], R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    tr = m00 + m11 + m22
    cands = torch.stack(
        [
            torch.stack([1 + tr, r21 - r12, r02 - r20, r10 - r01], -1),
            torch.stack([r21 - r12, 1 + m00 - m11 - m22, r01 + r10, r02 + r20], -1),
            torch.stack([r02 - r20, r01 + r10, 1 - m00 + m11 - m22, r12 + r21], -1),
            torch.stack([r10 - r01, r02 + r20, r12 + r21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )
    k = torch.argmax(torch.stack([tr, m00, m11, m22], -1), dim=-1)
    q = torch.take_along_dim(cands, k[..., None, None], dim=-2)[..., 0, :]
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)
