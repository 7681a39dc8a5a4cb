"""Walking direction relative to the phone, from the IMU alone.

Over a window of walking, the gravity-free acceleration is rotated into the world by the phone's
orientation and then de-rotated by the phone's own yaw, giving a *yaw-free horizontal frame* whose x axis
is the phone's x axis projected on the horizontal plane. In that frame the walker's direction is fixed as
long as the phone is carried the same way, even while the walker turns.

1. Axis: the principal axis of the band-passed horizontal acceleration (walking shakes the phone mostly
   forward-backward).
2. Sign (front/back): gait physics. In walking the centre of mass vaults over the stance leg like an
   inverted pendulum: the vertical acceleration is lowest at mid-stance (top of the arc) and highest at
   double support, while the forward speed is lowest at mid-stance. So the forward acceleration
   *leads* the vertical acceleration by about a quarter of a step: with ``x = cos(w t + phi)``,
   ``phi_fw - phi_up ~ +pi/2``. The sign of ``Im sum_f F_fw(f) conj(F_up(f))`` over the gait band
   picks the forward end of the axis (positive: the axis points forward).

The zero-lag correlation between forward and vertical acceleration is near zero in this model (the two
are in quadrature), so it is not used.
"""

from __future__ import annotations

import numpy as np

GAIT_BAND_HZ = (0.5, 5.0)  # band kept for the gait signals (steps at about 1.5-2.5 Hz, strides at half)
MIN_WINDOW_S = 2.0  # shorter windows hold too few steps for a direction


def phone_yaw(R_wi: np.ndarray) -> np.ndarray:
    """Yaw (rad) of the phone's x axis projected on the horizontal plane, ``atan2(R[1,0], R[0,0])``.

    Parameters
    ----------
    R_wi : (..., 3, 3) world-from-phone rotations.

    Returns
    -------
    (...,) rad. Ill-defined when the phone's x axis is vertical.
    """
    R_wi = np.asarray(R_wi, dtype=float)
    return np.arctan2(R_wi[..., 1, 0], R_wi[..., 0, 0])


def _band_pass(x: np.ndarray, rate_hz: float, band_hz: tuple[float, float]) -> np.ndarray:
    """Zero-phase band-pass of (N, k) signals by zeroing FFT bins outside ``band_hz``."""
    n = x.shape[0]
    f = np.fft.rfftfreq(n, 1.0 / rate_hz)
    X = np.fft.rfft(x - x.mean(axis=0), axis=0)
    X[(f < band_hz[0]) | (f > band_hz[1])] = 0.0
    return np.fft.irfft(X, n=n, axis=0)


def yaw_free_acc(acc_lin_m_s2: np.ndarray, R_wi: np.ndarray) -> np.ndarray:
    """Gravity-free acceleration (N, 3) m/s^2 in the yaw-free frame: world z up, x along the phone's
    projected x axis: ``Rz(-yaw_phone) R_wi a``."""
    a_w = np.einsum("nij,nj->ni", np.asarray(R_wi, dtype=float), np.asarray(acc_lin_m_s2, dtype=float))
    psi = phone_yaw(R_wi)
    c, s = np.cos(psi), np.sin(psi)
    out = np.empty_like(a_w)
    out[:, 0] = c * a_w[:, 0] + s * a_w[:, 1]
    out[:, 1] = -s * a_w[:, 0] + c * a_w[:, 1]
    out[:, 2] = a_w[:, 2]
    return out


def walking_direction(
    acc_lin_m_s2: np.ndarray,
    R_wi: np.ndarray,
    rate_hz: float,
    window_s: float | None = 10.0,
    band_hz: tuple[float, float] = GAIT_BAND_HZ,
) -> tuple[float, float]:
    """Walking direction relative to the phone over the first ``window_s`` of the given samples.

    Parameters
    ----------
    acc_lin_m_s2 : (N, 3) gravity-free acceleration, phone frame, m/s^2, while walking.
    R_wi : (N, 3, 3) world-from-phone orientation (any world yaw: only tilt and yaw changes matter).
    rate_hz : sampling rate, Hz.
    window_s : length used from the start of the arrays, s (``None``: all of them).
    band_hz : gait band kept before the analysis, Hz.

    Returns
    -------
    yaw_offset_rad : float in (-pi, pi], the angle from the phone's projected x axis to the walking
        direction, so that body yaw = :func:`phone_yaw` + offset.
    confidence : float in [0, 1], ``(1 - l2/l1) * |sum Im S_fz| / sum |S_fz|`` (axis elongation times
        coherence of the front/back phase). Zero when the window holds no usable motion.
    """
    a = np.asarray(acc_lin_m_s2, dtype=float)
    R = np.asarray(R_wi, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or R.shape != (len(a), 3, 3):
        raise ValueError(f"acc_lin_m_s2 must be (N, 3) and R_wi (N, 3, 3), found {a.shape} and {R.shape}")
    n = len(a) if window_s is None else min(len(a), int(round(window_s * rate_hz)))
    if n < int(MIN_WINDOW_S * rate_hz):
        return 0.0, 0.0
    a_y = _band_pass(yaw_free_acc(a[:n], R[:n]), rate_hz, band_hz)
    h = a_y[:, :2]
    C = h.T @ h / n
    lam, vec = np.linalg.eigh(C)  # ascending
    if lam[1] <= 1e-12:
        return 0.0, 0.0
    axis = vec[:, 1]
    elong = float(1.0 - lam[0] / lam[1])
    a_fw = h @ axis
    F_fw = np.fft.rfft(a_fw)
    F_up = np.fft.rfft(a_y[:, 2])
    S = F_fw * np.conj(F_up)
    mag = float(np.sum(np.abs(S)))
    if mag <= 0:
        return float(np.arctan2(axis[1], axis[0])), 0.0
    lead = float(np.sum(S.imag))  # > 0: forward acceleration leads the vertical one
    if lead < 0:
        axis = -axis
    yaw = float(np.arctan2(axis[1], axis[0]))
    return yaw, elong * abs(lead) / mag
