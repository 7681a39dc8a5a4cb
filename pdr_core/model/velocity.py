"""The learned velocity measurement ("velocity" mode): its input frame, its windows, its measurement model.

Every ``update_every`` samples, a network looks at the last ``window`` samples of raw IMU (gyro, and the
accelerometer with gravity) and predicts the walker's horizontal velocity with its variance. Its input is
expressed in a **local frame L** built from the window alone:

- each sample of the window is rotated into the IMU frame of the window's last sample by integrating the gyro
  backwards (``Q_k = R_end^T R_k``, ``Q_k = Q_{k+1} exp(-w_k dt)``);
- ``z_L`` is the direction of the window's mean specific force there (gravity, up);
- ``x_L`` is the horizontal projection of the IMU's x axis (its y axis when x points nearly up or down), so L
  is gravity-aligned and its yaw follows the phone, whatever way the phone is held;
- the acceleration's window mean is removed (no window-mean horizontal acceleration reaches the network, so a
  tilt error cannot leak gravity into it).

``R_il`` (IMU-from-L at the window's end) is known from the data, so the measurement is the paper's form with
``R_bi`` replaced by a known rotation: ``h(x) = (R_wi R_il)^T v_w``, measured ``y = [v_x^L, v_y^L, 0]`` (the
third row is the zero-vertical-velocity pseudo-measurement), and with the right-invariant error
``H[V] = (R_wi R_il)^T`` exactly, zero elsewhere. The heading therefore comes from the filter's own gyro
integration (with its bias estimate), the speed and direction relative to the phone from the network; an optional
yaw aiding from the phone's own orientation (:class:`DeviceYaw`, ``FilterConfig.yaw_aid_std_deg``; on by default where
the recording's orientation is north-referenced, :mod:`pdr_core.model.fusion`) measures the turn between the
filter's world frame and the phone's.
"""

from __future__ import annotations

import numpy as np

from pdr_core.config import MEAS_DIM, STATE_DIM, ErrorState
from pdr_core.filter.iekf import State
from pdr_core.filter.lie import so3_exp
from pdr_core.model.aids import DeviceYaw, StepSpeed, wrap_angle  # noqa: F401 (the aids live in pdr_core.model.aids)

E = ErrorState
# an IMU axis whose horizontal part is shorter than this (|cos| of its angle to the vertical above ~0.94)
# gives way to the other one as the local frame's x axis
_MIN_HORIZONTAL = 0.35
_CHUNK_WINDOWS = 256  # windows rotated at once (bounds the temporaries: 256 x W x 3 x 2 x 8 bytes, 5 MB at 400 samples; the same numbers in any chunks)

# the network's model contract (velocity mode): input and output names, output bounds, default window
INPUT_NAME = "imu_local"  # (batch, 6, W) float32: gyro x y z, acceleration x y z in L
OUTPUT_NAME = "vel"  # (batch, 5): v_x, v_y (m/s, L), var_x, var_y ((m/s)^2), z_up
VAR_MIN_M2_S2 = 0.03**2
VAR_MAX_M2_S2 = 3.0**2
Z_UP_MAX = 3.0
DEFAULT_WINDOW = 400  # 2 s at 200 Hz
DEFAULT_UPDATE_EVERY = 20  # 10 Hz
# windows per onnxruntime call: its memory arena grows with the largest batch and keeps it (the peak of an hour at
# 200 Hz: 302 MB at 64, 307 at 128, 320 at 256), its speed does not (52-62 us a window from 64 to 600)
ONNX_BATCH = 64


def window_ends(n_samples: int, update_every: int) -> np.ndarray:
    """Samples at which the velocity measurement updates the filter: ``update_every, 2 update_every, ... < N``."""
    if update_every < 1:
        raise ValueError(f"update_every must be at least 1, not {update_every}")
    return np.arange(update_every, n_samples, update_every, dtype=np.int64)


def gather_windows(x: np.ndarray, ends: np.ndarray, window: int) -> np.ndarray:
    """Windows ``x[..., end - window + 1 : end + 1, :]`` for each end: (..., N, C) -> (..., E, window, C).

    Before the first sample the window repeats sample 0 (a phone that was as it is at the start).
    """
    idx = np.clip(ends[:, None] - (window - 1) + np.arange(window)[None, :], 0, None)
    return x[..., idx, :]


def local_frame_windows(gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, dt_s: float, up_i: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The network input and the local frame of windows of raw IMU.

    Parameters
    ----------
    gyro_rad_s : (E, W, 3) angular velocity, IMU frame, rad/s (the last sample is the window's end).
    acc_m_s2 : (E, W, 3) specific force with gravity, IMU frame, m/s^2.
    dt_s : sample interval, s.
    up_i : (E, 3) the up direction at each window's end in IMU axes (for example the phone's own gravity
        estimate); default the direction of the window's mean specific force.

    Returns
    -------
    imu_local : (E, 6, W) float32, channels gyro x y z then acceleration x y z in L (acceleration minus its
        window mean), rad/s and m/s^2.
    R_il : (E, 3, 3) the rotation from L to the IMU frame at the window's end (columns: L's axes in IMU axes).
    """
    gyro = np.asarray(gyro_rad_s, dtype=float)
    acc = np.asarray(acc_m_s2, dtype=float)
    if gyro.ndim != 3 or gyro.shape[-1] != 3 or acc.shape != gyro.shape:
        raise ValueError(f"gyro and acc windows must both be (E, W, 3), not {gyro.shape} and {acc.shape}")
    n_win, W = gyro.shape[:2]
    imu = np.empty((n_win, 6, W), dtype=np.float32)
    R_il = np.empty((n_win, 3, 3))
    for s in range(0, n_win, _CHUNK_WINDOWS):
        sl = slice(s, s + _CHUNK_WINDOWS)
        imu[sl], R_il[sl] = _local_frame_chunk(gyro[sl], acc[sl], float(dt_s), None if up_i is None else np.asarray(up_i, float)[sl])
    return imu, R_il


def _local_frame_chunk(gyro: np.ndarray, acc: np.ndarray, dt_s: float, up_i: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    steps = so3_exp(-gyro * dt_s)  # (E, W, 3, 3)
    ga = np.stack([gyro, acc], axis=-1)  # (E, W, 3, 2)
    return _in_local_frame(*_rotated_to_end(lambda x, k: x[:, k], steps, ga, gyro.shape[0], gyro.shape[1]), up_i)


def _rotated_to_end(at, steps: np.ndarray, ga: np.ndarray, n_win: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Each window's samples rotated into the IMU frame of its last one: ``Q_k = Q_{k+1} exp(-w_k dt)``,
    ``Q_{W-1} = I``. ``at(x, k)``: the k-th sample of every window of ``steps`` (the ``exp(-w dt)``) or of ``ga``
    (gyro and acceleration as the two columns of (3, 2) blocks). Returns g_end, a_end (E, W, 3)."""
    rotated = np.empty((window, n_win, 3, 2))
    rotated[-1] = at(ga, window - 1)
    Q = np.broadcast_to(np.eye(3), (n_win, 3, 3)).copy()
    for k in range(window - 2, -1, -1):
        Q = Q @ at(steps, k)
        np.matmul(Q, at(ga, k), out=rotated[k])
    return rotated[..., 0].transpose(1, 0, 2), rotated[..., 1].transpose(1, 0, 2)


def _in_local_frame(g_end: np.ndarray, a_end: np.ndarray, up_i: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Windows already rotated into the IMU frame of their end (E, W, 3) -> the network input and R_il."""
    mean_a = a_end.mean(axis=1)
    R_il = _local_axes(mean_a if up_i is None else up_i)
    # the window in L (channel by channel, written in place); acceleration without its window mean
    imu = np.empty((len(R_il), 6, g_end.shape[1]), dtype=np.float32)
    for c, (x, m0) in enumerate(((g_end, None), (a_end, mean_a))):
        parts = [x[:, :, i] if m0 is None else x[:, :, i] - m0[:, i, None] for i in range(3)]
        for j in range(3):
            imu[:, 3 * c + j] = parts[0] * R_il[:, 0, j, None] + parts[1] * R_il[:, 1, j, None] + parts[2] * R_il[:, 2, j, None]
    return imu, R_il


def _local_axes(up: np.ndarray) -> np.ndarray:
    """R_il (E, 3, 3) from the up direction (E, 3) in IMU axes: z up, x the IMU's x (or y) axis made horizontal."""
    up = up / np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-12)
    hx = np.array([1.0, 0.0, 0.0]) - up[:, :1] * up
    hy = np.array([0.0, 1.0, 0.0]) - up[:, 1:2] * up
    nx = np.linalg.norm(hx, axis=-1, keepdims=True)
    ny = np.linalg.norm(hy, axis=-1, keepdims=True)
    x_l = np.where(nx >= _MIN_HORIZONTAL, hx / np.maximum(nx, 1e-12), hy / np.maximum(ny, 1e-12))
    y_l = np.cross(up, x_l)
    return np.stack([x_l, y_l, up], axis=-1)


def _recording_chunk(gyro: np.ndarray, acc: np.ndarray, ends: np.ndarray, window: int, dt_s: float, up_i: np.ndarray | None, imu_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`local_frame_windows` of the windows ending at ``ends`` of a recording (N, 3), to rounding: the step
    rotations ``exp(-w_k dt)`` that overlapping windows share are computed once per sample, and evenly spaced
    windows (the runtime's, the training's) also share their segments' products (:func:`_by_segments`); others go
    through the per-window recursion (:func:`_rotated_to_end`). ``imu_out`` (E, 6, window) float32: where the
    network input is written (and returned), else a new array."""
    lo, hi = int(ends.min()) - (window - 1), int(ends.max()) + 1
    if hi - lo > 4 * len(ends) * window:  # sparse windows share few samples: rotate each on its own
        return _into(imu_out, *local_frame_windows(gather_windows(gyro, ends, window), gather_windows(acc, ends, window), dt_s, up_i))
    idx = np.clip(np.arange(lo, hi), 0, None)  # before sample 0: copies of sample 0, as gather_windows
    g, a = gyro[idx], acc[idx]
    steps = so3_exp(-g * dt_s)  # (span, 3, 3)
    ga = np.stack([g, a], axis=-1)  # (span, 3, 2): gyro and acceleration as the columns of one product
    first = ends - lo - (window - 1)  # each window's first sample in the span
    n_win = len(ends)
    d = np.diff(first)
    if n_win > 1 and np.all(d == d[0]) and d[0] > 0 and window % d[0] == 0:  # evenly spaced, segments of d samples
        return _by_segments(steps, ga, int(first[0]), int(d[0]), n_win, window, up_i, imu_out)
    at = lambda x, k: x[first + k]  # noqa: E731
    return _into(imu_out, *_in_local_frame(*_rotated_to_end(at, steps, ga, n_win, window), up_i))


def _into(imu_out: np.ndarray | None, imu: np.ndarray, R_il: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if imu_out is None:
        return imu, R_il
    imu_out[...] = imu
    return imu_out, R_il


def _by_segments(steps: np.ndarray, ga: np.ndarray, first: int, d: int, n_win: int, window: int, up_i: np.ndarray | None, imu_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The network input and R_il of ``n_win`` windows of ``window`` samples whose first samples in the span are
    ``first, first + d, ...`` (``window = M d``), from the span's step rotations ``steps`` (S_j = exp(-w_j dt)) and
    samples ``ga`` (gyro and acceleration as the columns of (3, 2) blocks).

    The span from ``first`` is cut into G = n_win + M - 1 segments of d samples, each window being M consecutive
    ones. For sample j of the segment whose last sample is b, and a window ending at e: ``Q_j = S_{e-1} ... S_j =
    C (S_{b-1} ... S_j) = C T_j`` with C the product over the whole segments between b and e. The T_j, the rotated
    samples ``u_j = T_j [w_j | a_j]`` and the segment products are computed once per segment (shared by the M
    windows that contain it), C by a recursion over M segments per window; the rotation into L is folded into C,
    and the acceleration's window mean comes from the segments' sums. The same numbers as the per-window
    recursion to rounding, and the same in any cut of a recording into pieces (segments start on the grid of the
    window ends). The network input is written into ``imu_out`` (E, 6, window) float32 where given."""
    M = window // d
    G = n_win + M - 1
    S = steps[first : first + G * d].reshape(G, d, 3, 3)
    T = np.empty((G, d, 3, 3))
    T[:, d - 1] = np.eye(3)
    for o in range(d - 2, -1, -1):
        np.matmul(T[:, o + 1], S[:, o], out=T[:, o])
    u = T @ ga[first : first + G * d].reshape(G, d, 3, 2)  # (G, d, 3, 2)
    # the whole segment below the end b of segment g: S_{b-1} ... S_{b-d} = T_{b-d+1} S_{b-d}, for g >= 1
    seg = np.empty((G, 3, 3))
    seg[1:] = T[1:, 0] @ S[:-1, d - 1]
    # C[w, m]: segment m counted from the window's end (segment g = w + M - 1 - m); C[:, 0] = I
    C = np.empty((n_win, M, 3, 3))
    C[:, 0] = np.eye(3)
    for m in range(M - 1):
        g0 = M - 1 - m
        np.matmul(C[:, m], seg[g0 : g0 + n_win], out=C[:, m + 1])
    a_sum = u[..., 1].sum(axis=1)  # (G, 3): each segment's acceleration, rotated to its end
    mean_a = np.zeros((n_win, 3))  # IMU frame at the window's end
    for m in range(M):
        g0 = M - 1 - m
        mean_a += (C[:, m] @ a_sum[g0 : g0 + n_win, :, None])[..., 0]
    mean_a /= window
    R_il = _local_axes(mean_a if up_i is None else up_i)
    CL = R_il.mT[:, None] @ C  # (E, M, 3, 3): into L
    U = np.ascontiguousarray(u.transpose(0, 2, 3, 1)).reshape(G, 3, 2 * d)  # columns: gyro o = 0..d-1, acc o = 0..d-1
    out = np.empty((n_win, M, 3, 2, d))  # (E, M, axis, kind, o)
    for m in range(M):
        g0 = M - 1 - m
        np.matmul(CL[:, m], U[g0 : g0 + n_win], out=out[:, m].reshape(n_win, 3, 2 * d))
    imu = np.empty((n_win, 6, window), dtype=np.float32) if imu_out is None else imu_out  # (E, kind axis, time)
    by_time = np.transpose(out[:, ::-1], (0, 3, 2, 1, 4))  # (E, kind, axis, M, d): segment m from the end, a view
    imu5 = imu.reshape(n_win, 2, 3, M, d)
    imu5[:, 0] = by_time[:, 0]
    # the acceleration without its window mean, in L: the difference in float64, rounded to float32 as it is written
    np.subtract(by_time[:, 1], (R_il.mT @ mean_a[:, :, None])[..., None], out=imu5[:, 1], casting="same_kind")
    return imu, R_il


def recording_windows(
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    rate_hz: float,
    window: int,
    update_every: int,
    gravity_i: np.ndarray | None = None,
    ends: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network inputs of a whole recording: ``(ends (E,), imu_local (E, 6, W), R_il (E, 3, 3))``.

    gyro_rad_s, acc_m_s2 : (N, 3) raw IMU (accelerometer with gravity).
    gravity_i : (N, 3) the phone's own gravity estimate in IMU axes (``acc - acc_lin``): its direction at each
        window's end is L's up axis; default the window's mean specific force.
    ends : (E,) the window ends, indices into these arrays; default :func:`window_ends` (every
        ``update_every`` samples from the first). A recording processed in pieces passes the ends of each piece
        relative to the piece, with ``window - 1`` samples of the previous piece in front: the numbers are those
        of one call on the whole recording.
    """
    gyro = np.asarray(gyro_rad_s, dtype=float)
    ends = window_ends(len(gyro), update_every) if ends is None else np.asarray(ends, dtype=np.int64)
    imu = np.empty((len(ends), 6, window), dtype=np.float32)
    R_il = np.empty((len(ends), 3, 3))
    acc = np.asarray(acc_m_s2, dtype=float)
    if len(ends) and (ends.min() < 0 or ends.max() >= len(gyro)):
        raise ValueError(f"window ends must lie in [0, {len(gyro)}), not {ends.min()}..{ends.max()}")
    for s in range(0, len(ends), _CHUNK_WINDOWS):
        e = ends[s : s + _CHUNK_WINDOWS]
        R_il[s : s + len(e)] = _recording_chunk(
            gyro, acc, e, window, 1.0 / rate_hz, None if gravity_i is None else np.asarray(gravity_i, dtype=float)[e], imu[s : s + len(e)]
        )[1]
    return ends, imu, R_il


def start_from_first_window(ends: np.ndarray, y_l: np.ndarray, noise: np.ndarray, R_il: np.ndarray, gyro_rad_s: np.ndarray, dt_s: float, window: int) -> tuple[np.ndarray, np.ndarray]:
    """The measurements of the windows that reach before the arrays' first sample (``ends < window - 1``: filled
    with copies of sample 0, a phone at rest, which reads a walk that starts in motion as slow) replaced by the
    first full window's, turned into each one's L frame: ``y(e) = yaw(R_il(e)^T D_e R_il(f)) y(f)`` with ``f``
    the first full window's end and ``D_e = exp(w_e dt) ... exp(w_{f-1} dt)`` (IMU at ``f`` to IMU at ``e``, the
    gyro), the horizontal variances turned likewise (the diagonal of ``R diag R^T``). The velocity over the first
    2 s stands for each update inside them. Unchanged when there is no early window or no full one.
    ``(y_l, noise)``, new arrays where changed."""
    ends = np.asarray(ends, dtype=np.int64)
    early = np.flatnonzero(ends < window - 1)
    full = np.flatnonzero(ends >= window - 1)
    if not len(early) or not len(full):
        return y_l, noise
    j = int(full[0])
    f = int(ends[j])
    lo = int(ends[early].min())
    steps = so3_exp(np.asarray(gyro_rad_s, dtype=float)[lo:f] * dt_s)  # steps[k - lo]: IMU(k + 1) to IMU(k)
    D = np.empty((f - lo + 1, 3, 3))  # D[k - lo] = IMU(f) to IMU(k)
    D[-1] = np.eye(3)
    for k in range(f - lo - 1, -1, -1):
        D[k] = steps[k] @ D[k + 1]
    M = np.swapaxes(R_il[early], -1, -2) @ D[ends[early] - lo] @ R_il[j]
    psi = yaw_of_rotation(M)
    c, s = np.cos(psi), np.sin(psi)
    y_l, noise = np.array(y_l, dtype=float), np.array(noise, dtype=float)
    vx, vy = y_l[j, 0], y_l[j, 1]
    y_l[early, 0], y_l[early, 1], y_l[early, 2] = c * vx - s * vy, s * vx + c * vy, 0.0
    nx, ny = noise[j, 0], noise[j, 1]
    noise[early, 0], noise[early, 1], noise[early, 2] = c * c * nx + s * s * ny, s * s * nx + c * c * ny, noise[j, 2]
    return y_l, noise


def yaw_of_rotation(M: np.ndarray) -> np.ndarray:
    """Yaw (rad) of rotations (..., 3, 3) that are close to a turn about z: ``atan2(M10 - M01, M00 + M11)``."""
    return np.arctan2(M[..., 1, 0] - M[..., 0, 1], M[..., 0, 0] + M[..., 1, 1])


def device_yaw(q_device_wxyz: np.ndarray | None, ends: np.ndarray, cfg, n_e: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The :class:`DeviceYaw` rows of one recording: which of the velocity updates ``ends`` carry a yaw update
    (every ``cfg.yaw_aid_every``-th of the run's; ``n_e``: the number of the first of ``ends`` among them, for a
    piece) and the phone's orientation there; ``(at (E,), R_di (E, 3, 3))``, all off without a phone orientation."""
    from pdr_core.filter.lie import quat_to_rot

    E_ = len(ends)
    if q_device_wxyz is None or not np.isfinite(cfg.yaw_aid_std_deg):
        return np.zeros(E_, dtype=bool), np.broadcast_to(np.eye(3), (E_, 3, 3))
    at = (n_e + np.arange(E_) + 1) % cfg.yaw_aid_every == 0
    return at, quat_to_rot(np.asarray(q_device_wxyz, dtype=float)[np.asarray(ends, dtype=np.int64)])


def device_yaw_offset(R_wi0: np.ndarray, q0_device_wxyz: np.ndarray) -> float:
    """The measured value of the yaw aiding: the yaw of ``R_wi R_di^T`` at the run's first sample (rad)."""
    from pdr_core.filter.lie import quat_to_rot

    return float(yaw_of_rotation(R_wi0 @ quat_to_rot(np.asarray(q0_device_wxyz, dtype=float)[None])[0].T))


class LearnedVelocity:
    """The learned velocity measurement (interface of :class:`pdr_core.filter.measurements.MeasurementModel`), and the
    scalar aids that follow it at its updates (:mod:`pdr_core.model.aids`: the phone's heading, the steps).

    Parameters
    ----------
    ends : (E,) the samples where it updates (the same for the B recordings run together).
    y_l : (B, E, 3) measured ``[v_x^L, v_y^L, 0]``, m/s.
    R_il : (B, E, 3, 3) IMU-from-L rotations at those samples.
    aids : the aids (a list, one aid, or None), applied in order after the velocity update.

    The memory is the index of the current step; at other steps ``measure`` returns None (no update). The
    variances come from the loop's ``noise_diag`` at the update samples.
    """

    dim = MEAS_DIM
    # the fast loop (pdr_core.filter.fast) runs this model itself (its velocity path)
    fast_path = "velocity"

    def __init__(self, ends: np.ndarray, y_l: np.ndarray, R_il: np.ndarray, aids=None) -> None:
        self.ends = np.asarray(ends, dtype=np.int64)
        self.aids = [] if aids is None else ([aids] if not isinstance(aids, (list, tuple)) else [a for a in aids if a is not None])
        self.y_l = np.asarray(y_l, dtype=float)
        self.R_il = np.asarray(R_il, dtype=float)
        E_ = len(self.ends)
        if self.y_l.ndim != 3 or self.y_l.shape[1:] != (E_, self.dim) or self.R_il.shape != self.y_l.shape[:2] + (3, 3):
            raise ValueError(f"y_l must be (B, E={E_}, 3) and R_il (B, E, 3, 3), not {self.y_l.shape} and {self.R_il.shape}")
        if E_ and (np.any(np.diff(self.ends) <= 0) or self.ends[0] < 1):
            raise ValueError("ends must be strictly increasing sample indices >= 1")
        for aid in self.aids:
            if aid.at.shape[:2] != self.y_l.shape[:2]:
                raise ValueError(f"an aid must have one row per recording and update, (B, E) = {self.y_l.shape[:2]}, not {aid.at.shape[:2]}")
        self._epoch = {int(n): e for e, n in enumerate(self.ends)}

    @property
    def yaw(self) -> DeviceYaw | None:
        """The heading aid, if any."""
        return next((a for a in self.aids if isinstance(a, DeviceYaw)), None)

    def init_memory(self, state0: State, t0_s: np.ndarray) -> int:
        return 0

    def measure(self, state: State, memory: int, t_s: np.ndarray) -> np.ndarray | None:
        """The measured value at step ``memory + 1``, or None when that step has no velocity update."""
        e = self._epoch.get(memory + 1)
        return None if e is None else self.y_l[:, e]

    def predict(self, state: State, memory: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``h = (R_wi R_il)^T v_w`` (B, 3) and ``H`` (B, 3, 18) at the step after ``memory``."""
        R_lw = (state.R_wi @ self.R_il[:, self._epoch[memory + 1]]).mT
        h = (R_lw @ state.v_w[:, :, None])[:, :, 0]
        H = np.zeros(h.shape[:1] + (self.dim, STATE_DIM))
        H[:, :, E.V] = R_lw
        return h, H

    def remember(self, state: State, memory: int, t_s: np.ndarray) -> int:
        return memory + 1

    def extra_update(self, state: State, P: np.ndarray, memory: int) -> tuple[State, np.ndarray, np.ndarray]:
        """After the velocity update of the step after ``memory``: each aid's rows there, one scalar update after
        the other (Joseph form); returns the state, P and the gated recordings (B,)."""
        from pdr_core.filter.iekf import update
        from pdr_core.filter.measurements import row_gain

        B = state.p_w.shape[0]
        gated_any = np.zeros(B, dtype=bool)
        e = self._epoch.get(memory + 1)
        if e is None:
            return state, P, gated_any
        for aid in self.aids:
            if not aid.any_at[e]:
                continue
            for j in range(aid.rows):
                h, innovation, H_row, var = aid.predict(state.R_wi, state.v_w, e, j)
                _, _, take, gated = row_gain(P, H_row, innovation, var, aid.at[:, e, j], aid.gate_sigmas)
                aid.count(j, take, gated)
                gated_any |= gated
                if not np.any(take):
                    continue
                new, P_new, _ = update(state, P, np.where(take, h + innovation, h)[:, None], h[:, None], H_row[:, None], np.where(take, var, 1.0)[:, None])
                if np.all(take):
                    state, P = new, P_new
                else:
                    state = State(*(np.where(take.reshape((B,) + (1,) * (a.ndim - 1)), a, b) for a, b in zip(new, state)))
                    P = np.where(take[:, None, None], P_new, P)
        return state, P, gated_any


def velocity_noise(var_l: np.ndarray, z_up: np.ndarray, n0_up_m2_s2: float) -> np.ndarray:
    """Variances (..., 3) of the measurement: the network's horizontal ones and ``N0_up 10**z_up``."""
    return np.concatenate([var_l, (n0_up_m2_s2 * 10.0 ** np.asarray(z_up))[..., None]], axis=-1)


def dense_noise(n_samples: int, ends: np.ndarray, noise_e: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Per-sample variances (B, N, 3) for the loop: ``noise_e`` (B, E, 3) at ``ends``, ``fill`` (3,) elsewhere (unused)."""
    out = np.empty(noise_e.shape[:1] + (n_samples, 3))
    out[...] = fill
    out[:, ends] = noise_e
    return out
