"""The phone's own orientation against its gyro: how well the rotation rate of ``/imu/q_device`` matches the gyro."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def orientation_rate_error(seq, span_s: float = 0.1) -> dict[str, float]:
    """RMS of (rotation rate of the orientation - mean gyro rate) over spans of ``span_s``, relative to the RMS of
    the gyro, for three readings of ``/imu/q_device``: ``"world_from_phone"`` (the body rate
    ``log(R_k^T R_{k+n}) / dt``, the format's convention), ``"phone_from_world"`` (the quaternion read as the
    inverse rotation) and ``"world_rate"`` (``log(R_{k+n} R_k^T) / dt``, a rate in the world frame). The right
    convention gives a small value (the phone's fusion filter and its lag apart), a wrong one a value near or
    above 1."""
    q = np.asarray(seq.q_device_wxyz)
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    k = max(1, int(round(span_s * seq.rate_hz)))
    dt = float(seq.t_s[k] - seq.t_s[0])
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(seq.gyro_rad_s, axis=0)])
    g = (c[k : len(q)] - c[: len(q) - k]) / k  # mean gyro over each span
    a, b = R[:-k], R[k:]
    rates = {
        "world_from_phone": (a.inv() * b).as_rotvec() / dt,
        "phone_from_world": (a * b.inv()).as_rotvec() / dt,
        "world_rate": (b * a.inv()).as_rotvec() / dt,
    }
    scale = float(np.sqrt(np.mean(g**2)))
    return {name: float(np.sqrt(np.mean((w - g) ** 2))) / scale for name, w in rates.items()}
