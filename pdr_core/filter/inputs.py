"""What both filter loops share: the output types, the input checks, the body-frame velocity and the masking
of a recording that stopped. It sits below :mod:`pdr_core.filter.loop` (the reference loop) and
:mod:`pdr_core.filter.fast` (the fast loop), so neither imports the other for these."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.filter.iekf import State
from pdr_core.filter.measurements import speed_window_samples

# allowed relative difference between the recording's median sample interval and 1 / cfg.rate_hz
RATE_RTOL = 0.01


class Estimate(NamedTuple):
    """The estimate at one sample, batched over B.

    Attributes
    ----------
    t_s : (B,) s.
    p_w : (B, 3) position, the filter state ("IEKF"), world frame, m.
    p_inter_w : (B, 3) integral of ``v_w`` from the initial position ("Inter"), m.
    v_w : (B, 3) velocity, world frame, m/s.
    q_wi_wxyz : (B, 4) world-from-IMU orientation.
    bg : (B, 3) gyro bias, rad/s.  ba : (B, 3) accelerometer bias, m/s^2.
    q_bi_wxyz : (B, 4) misalignment R_bi (body to IMU frame) as a quaternion.
    v_body : (B, 3) ``h(x)``, the velocity in the body frame after the update, m/s.
    noise_diag : (B, 3) measurement variances given for this sample, (m/s)^2.
    P_diag : (B, 18) diagonal of the covariance after the update.
    y_meas : (B, m) the measured value used by the update (NaN at sample 0: no update).
    """

    t_s: np.ndarray
    p_w: np.ndarray
    p_inter_w: np.ndarray
    v_w: np.ndarray
    q_wi_wxyz: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    q_bi_wxyz: np.ndarray
    v_body: np.ndarray
    noise_diag: np.ndarray
    P_diag: np.ndarray
    y_meas: np.ndarray


class FilterOutput(NamedTuple):
    """Per-sample outputs of :func:`run_filter`, the fields of :class:`Estimate` with leading axes (B, N),
    plus the final ``state`` and covariance ``P`` (B, 18, 18)."""

    t_s: np.ndarray
    p_w: np.ndarray
    p_inter_w: np.ndarray
    v_w: np.ndarray
    q_wi_wxyz: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    q_bi_wxyz: np.ndarray
    v_body: np.ndarray
    noise_diag: np.ndarray
    P_diag: np.ndarray
    y_meas: np.ndarray
    state: State
    P: np.ndarray


class EstimateField(NamedTuple):
    """One per-sample estimate of a run: its name in the result file and the sinks, its :class:`FilterOutput`
    attribute, its columns and what it is."""

    name: str
    output: str
    width: int
    description: str


# the estimate schema: the fields, in order, that a run returns and the result file, the sinks and the report hold
ESTIMATES: tuple[EstimateField, ...] = (
    EstimateField("p_w", "p_w", 3, "IEKF position (the state p), m, world"),
    EstimateField("p_inter_w", "p_inter_w", 3, "Inter position (integral of the state v), m, world"),
    EstimateField("v_w", "v_w", 3, "velocity, m/s, world"),
    EstimateField("q_wi", "q_wi_wxyz", 4, "orientation world-from-phone, w x y z"),
    EstimateField("bg", "bg", 3, "gyro bias, rad/s, phone frame"),
    EstimateField("ba", "ba", 3, "accelerometer bias, m/s^2, phone frame"),
    EstimateField("q_bi", "q_bi_wxyz", 4, "misalignment R_bi (body-to-IMU; world-from-body = R_wi R_bi), w x y z"),
    EstimateField("v_body", "v_body", 3, "body-frame velocity (R_wi R_bi)^T v, m/s"),
    EstimateField("noise_diag", "noise_diag", 3, "measurement noise variances used (forward, lateral, up), (m/s)^2"),
    EstimateField("P_diag", "P_diag", 18, "diagonal of the error covariance P (18, layout of docs/method.md)"),
)


def estimates_of(out: "FilterOutput", b: int = 0, n: int | None = None) -> dict[str, np.ndarray]:
    """Recording ``b``'s estimates (its first ``n`` samples; all by default) of a :class:`FilterOutput`, by the
    names of :data:`ESTIMATES`."""
    return {f.name: getattr(out, f.output)[b, :n] for f in ESTIMATES}


def body_velocity(R_wi: np.ndarray, R_bi: np.ndarray, v_w: np.ndarray) -> np.ndarray:
    """``(R_wi R_bi)^T v_w``, over any leading axes: (..., 3, 3), (..., 3, 3), (..., 3) -> (..., 3)."""
    return ((R_wi @ R_bi).mT @ v_w[..., None])[..., 0]


def check_inputs(gyro, acc, t, noise_diag, state0, P0, cfg) -> None:
    B = state0.p_w.shape[0]
    if gyro.ndim != 3 or gyro.shape[0] != B or gyro.shape[2] != 3:
        raise ValueError(f"gyro_rad_s must be (B={B}, N, 3), not {gyro.shape}")
    N = gyro.shape[1]
    if acc.shape != gyro.shape:
        raise ValueError(f"acc_m_s2 must have the shape of gyro_rad_s {gyro.shape}, not {acc.shape}")
    if noise_diag.shape[:2] != (B, N) or noise_diag.ndim != 3:
        raise ValueError(f"noise_diag must be (B={B}, N={N}, m), not {noise_diag.shape}")
    if t.shape != (B, N):
        raise ValueError(f"t_s must be (N={N},) or (B={B}, N={N}), not {t.shape}")
    if P0.shape != (B, 18, 18):
        raise ValueError(f"P0 must be (B={B}, 18, 18), not {P0.shape}")
    if N < 1:
        raise ValueError("at least one sample is needed")
    for name, x in (("gyro_rad_s", gyro), ("acc_m_s2", acc), ("t_s", t), ("noise_diag", noise_diag)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} contains NaN or infinite values")
    dt = np.diff(t, axis=1)
    if N > 1 and not np.all(dt > 0):
        raise ValueError("t_s must be strictly increasing")
    if N > 1 and abs(float(np.median(dt)) * cfg.rate_hz - 1.0) > RATE_RTOL:
        raise ValueError(
            f"median sample interval {float(np.median(dt)):.6g} s does not match cfg.rate_hz = {cfg.rate_hz:g} Hz "
            f"(the speed window spans {speed_window_samples(cfg)} samples)"
        )


def prepare_inputs(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0: State, P0, cfg: FilterConfig):
    """The inputs of a run as float64 arrays, times broadcast to (B, N), checked: ``(gyro, acc, t, noise_diag, P0)``."""
    gyro = np.asarray(gyro_rad_s, dtype=float)
    acc = np.asarray(acc_m_s2, dtype=float)
    noise_diag = np.asarray(noise_diag, dtype=float)
    P0 = np.asarray(P0, dtype=float)
    t = np.asarray(t_s, dtype=float)
    t = np.broadcast_to(t, (state0.p_w.shape[0], t.shape[0])) if t.ndim == 1 else t
    check_inputs(gyro, acc, t, noise_diag, state0, P0, cfg)
    return gyro, acc, t, noise_diag, P0


def mask_stopped(out: FilterOutput, stop: np.ndarray) -> FilterOutput:
    """``out`` with every per-sample estimate (all fields but ``t_s``) NaN from sample ``stop[b]`` on for each
    recording b with ``stop[b] >= 0`` (in place where the arrays are writable); the final state and P of those NaN."""
    stopped = np.flatnonzero(stop >= 0)
    if not len(stopped):
        return out
    fields = {}
    for name in FilterOutput._fields:
        x = getattr(out, name)
        if name == "t_s":
            continue
        if name == "state":
            x = State(*(np.array(a, dtype=float) for a in x))
            for a in x:
                a[stopped] = np.nan
        else:
            x = np.array(x, dtype=float, copy=not x.flags.writeable)
            if name == "P":
                x[stopped] = np.nan
            else:
                for b in stopped:
                    x[b, stop[b]:] = np.nan
        fields[name] = x
    return out._replace(**fields)
