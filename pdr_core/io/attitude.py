"""The phone's tilt estimated from its gyro and accelerometer, its gyro bias from its own orientation, and the
judgement of that orientation (maths, no files: the importers and the initial state, ``pdr_core.pipeline.init``, use it).

A phone's own orientation (``/imu/q_device``) is the output of its operating system's fusion, and it can be
wrong: on the Inria iPhone 4S recordings it starts tens of degrees off and converges only slowly, or not at
all, while following its gyro (``docs/format.md``, "The phone's orientation"). The gravity-free acceleration
derived from it, ``acc - R_device^T g``, is then wrong by ``g sin(tilt error)``: metres per second squared.

The importer's own estimate of the gravity direction is a two-sided complementary filter, computed offline
and vectorised: the specific force of every sample ``j`` within +-:data:`HALF_WINDOW_S` of sample ``k``,
carried into the phone frame at ``k`` by the bias-corrected gyro (``R_kj = G_k^T G_j``, ``G`` the gyro's
integrated orientation), averaged with triangular weights::

    up_k = normalise( sum_j w(t_j - t_k) G_k^T G_j acc_j )

Linear accelerations average out over a window of several steps and turns; gravity does not; the gyro carries
the samples exactly up to its bias times the window, first-order symmetric and so cancelled. ``G`` is one
prefix product of the gyro's increments (a Hillis-Steele scan of vectorised quaternion products, no Python
loop over samples; rotations applied with ``scipy.spatial.transform.Rotation``), and the windowed sums are
cumulative sums. The gyro bias comes from the phone's orientation, fitted jointly with a drift of the phone's
world frame away from the gyro's (:func:`gyro_agreement`), so that an orientation whose tilt runs away from its
gyro does not corrupt it; without a phone orientation it is zero.

The judgement (:func:`judge_device`): the angle between the phone's own up direction ``R_device^T e_z`` and
the importer's, averaged over 1 s. Where it exceeds :data:`TILT_MAX_DEG` for at least :data:`MIN_SPAN_S`, the
phone's orientation is judged bad there (``--init device`` starts from the importer's own orientation there). The
rate agreement (the drift of :func:`gyro_agreement`) is recorded too; it does not decide, because the phones of
the development data that are wrong are wrong by an offset that follows the gyro.

``acc_lin`` of the motion-capture importers is the importer's own ``acc - g up_own`` throughout
(:func:`own_acc_lin`), whatever the judgement: below the threshold the phone's tilt is still 2-6 deg off the motion
capture on many recordings (the OxIOD user2 ones, the iPhones in pockets) where the importer's is 1-2.5 deg off,
and ``g sin(3 deg)`` is 0.5 m/s^2, which the paper mode integrates (``docs/results.md``, "The paper mode, held
out, 2026-12-24").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pdr_core.config import GRAVITY_M_S2
from pdr_core.filter.lie import quat_mul, quat_normalize, quat_to_rot, rotvec_to_quat, so3_log

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation


def _Rotation():
    """SciPy's ``Rotation``, imported on first use (``scipy.spatial`` takes about half a second to import, which
    every ``pdr-run`` would pay though a run on an imported file rarely needs it)."""
    from scipy.spatial.transform import Rotation

    return Rotation

HALF_WINDOW_S = 5.0  # half-width of the triangular window of the own gravity estimate
TILT_MAX_DEG = 9.0  # disagreement above which the phone's orientation is judged bad (the own estimate: at most 5.0 deg off the mocap)
SMOOTH_S = 1.0  # the disagreement is averaged over this long before the threshold
MIN_SPAN_S = 1.0  # a bad span must last this long
AGREE_SPAN_S = 0.1  # the phone's rotation rate against the gyro's mean rate over spans this long
AGREE_MIN_SPANS = 30
AGREE_RIDGE = 0.05  # on the drift, relative to the weight of the bias: a drift must explain clearly more than a bias


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(q_wxyz, dtype=float)[..., [1, 2, 3, 0]]


def gyro_attitude(t_s: np.ndarray, gyro_rad_s: np.ndarray) -> Rotation:
    """The gyro's integrated world-from-phone orientation ``G_k`` (N rotations), ``G_0 = I``.

    ``G_{k+1} = G_k exp((w_k + w_{k+1}) / 2 dt_k)``, computed as one prefix product: log2 N vectorised
    quaternion products (:func:`pdr_core.filter.lie.quat_mul`, about 30 times faster than ``Rotation.__mul__`` here),
    renormalised. Only relative rotations ``G_k^T G_j`` are meaningful (the start is arbitrary).
    """
    t = np.asarray(t_s, dtype=float)
    w = np.asarray(gyro_rad_s, dtype=float)
    inc = 0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None]
    P = np.concatenate([[[1.0, 0.0, 0.0, 0.0]], rotvec_to_quat(inc)])
    s = 1
    while s < len(P):
        P = np.concatenate([P[:s], quat_normalize(quat_mul(P[:-s], P[s:]))])
        s *= 2
    return _Rotation().from_quat(P[:, [1, 2, 3, 0]])


def _box_sum(x: np.ndarray, h: int) -> np.ndarray:
    """Sums of ``x`` (N, k) over rows ``k - h .. k + h`` (clipped at the ends)."""
    n = len(x)
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    k = np.arange(n)
    return c[np.minimum(k + h + 1, n)] - c[np.maximum(k - h, 0)]


def _window_sums(G: Rotation, acc_m_s2: np.ndarray, half: int) -> np.ndarray:
    """Triangular-window sums (two boxes of half-width ``half / 2``) of the specific force, in the phone frame at k."""
    h = max(1, half // 2)
    s = _box_sum(_box_sum(G.apply(acc_m_s2), h), h)
    return G.inv().apply(s)


def gravity_up(t_s: np.ndarray, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, bias_rad_s: np.ndarray, half_window_s: float = HALF_WINDOW_S) -> np.ndarray:
    """The world's up direction in the phone frame (N, 3), unit: the gyro-aligned triangular-window mean of the
    specific force ``acc_m_s2`` (N, 3) m/s^2 (module docstring); ``gyro_rad_s`` (N, 3) minus ``bias_rad_s`` (3,)."""
    rate = 1.0 / float(np.median(np.diff(t_s)))
    half = max(2, int(round(half_window_s * rate)))
    G = gyro_attitude(t_s, np.asarray(gyro_rad_s) - bias_rad_s)
    s = _window_sums(G, np.asarray(acc_m_s2, dtype=float), half)
    return s / np.maximum(np.linalg.norm(s, axis=1, keepdims=True), 1e-12)


def own_orientation(up_i: np.ndarray, t_s: np.ndarray, gyro_rad_s: np.ndarray, bias_rad_s: np.ndarray, q_yaw_ref_wxyz: np.ndarray | None = None) -> np.ndarray:
    """A world-from-phone orientation (N, 4) w x y z whose up direction is ``up_i`` (N, 3) and whose heading
    follows the bias-corrected gyro: ``R_k = T_k G_k`` with ``T_k`` the smallest rotation taking ``G_k up_k`` to
    the world's +z. With ``q_yaw_ref_wxyz`` (4,), the whole is turned about z so that the phone's x axis at the
    first sample has that orientation's heading."""
    G = gyro_attitude(t_s, np.asarray(gyro_rad_s) - bias_rad_s)
    z_w = G.apply(up_i)
    ez = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z_w, ez)
    sin = np.linalg.norm(axis, axis=1)
    cos = np.clip(z_w @ ez, -1.0, 1.0)
    ang = np.arctan2(sin, cos)
    rv = np.where(sin[:, None] > 1e-12, axis / np.maximum(sin, 1e-12)[:, None] * ang[:, None], 0.0)
    R = _Rotation().from_rotvec(rv) * G
    if q_yaw_ref_wxyz is not None:
        x_ref = _Rotation().from_quat(_xyzw(q_yaw_ref_wxyz)).apply([1.0, 0.0, 0.0])
        x_own = R[0].apply([1.0, 0.0, 0.0])
        dyaw = np.arctan2(x_ref[1], x_ref[0]) - np.arctan2(x_own[1], x_own[0])
        R = _Rotation().from_rotvec([0.0, 0.0, dyaw]) * R
    q = R.as_quat()[:, [3, 0, 1, 2]]
    return np.where(q[:, :1] < 0, -q, q)


def device_up(q_device_wxyz: np.ndarray) -> np.ndarray:
    """The world's up direction in the phone frame from the phone's orientation (N, 4): ``R_device^T e_z``."""
    return _Rotation().from_quat(_xyzw(q_device_wxyz)).inv().apply([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class GyroAgreement:
    """The phone's orientation against its gyro (:func:`gyro_agreement`): ``gyro - rate(q_device) = bias - R_device^T drift``."""

    bias_rad_s: np.ndarray  # (3,) gyro bias, phone frame
    drift_rad_s: np.ndarray  # (3,) rate at which the phone's world frame turns away from the gyro's, world frame
    residual_rad_s: float  # RMS of what neither explains, over the spans kept


DEVICE_BIAS_SPAN_S = 0.1  # the phone orientation's rate from rotations this far apart
DEVICE_BIAS_BLOCK_S = 10.0  # the bias is the median of the medians of blocks this long
DEVICE_BIAS_MIN_BLOCKS = 3


@dataclass(frozen=True)
class GyroBiasEstimate:
    """The gyro bias implied by the phone's own orientation (:func:`device_gyro_bias`)."""

    bg_rad_s: np.ndarray  # (3,) median over blocks of (logged rate - rate of the orientation), IMU frame
    z: np.ndarray  # (3,) |bg| over its standard error (1.4826 MAD of the block medians / sqrt(blocks))
    n_blocks: int


def device_gyro_bias(gyro_rad_s: np.ndarray, q_device_wxyz: np.ndarray, t_s: np.ndarray, rate_hz: float) -> GyroBiasEstimate | None:
    """The gyro bias that the phone's orientation implies: over spans of 0.1 s, the mean logged rate minus the
    rotation rate of ``q_device`` (``log(R_k^T R_{k+n}) / (t_{k+n} - t_k)``), its median in each 10-s block, the
    median of those, and its significance per axis. None when the recording holds fewer than three blocks."""
    n = len(t_s)
    k = max(1, int(round(DEVICE_BIAS_SPAN_S * rate_hz)))
    L = int(round(DEVICE_BIAS_BLOCK_S * rate_hz))
    if n - k < DEVICE_BIAS_MIN_BLOCKS * L:
        return None

    R = quat_to_rot(q_device_wxyz)
    w_dev = so3_log(np.einsum("nji,njk->nik", R[:-k], R[k:])) / (t_s[k:] - t_s[:-k])[:, None]
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(gyro_rad_s, axis=0)])
    d = (c[k:n] - c[: n - k]) / k - w_dev  # (n - k, 3)
    blocks = np.array([np.median(d[a : a + L], axis=0) for a in range(0, len(d) - L + 1, L)])
    b = np.median(blocks, axis=0)
    se = 1.4826 * np.median(np.abs(blocks - b), axis=0) / np.sqrt(len(blocks))
    return GyroBiasEstimate(b, np.abs(b) / np.maximum(se, 1e-12), len(blocks))


def gyro_agreement(t_s: np.ndarray, gyro_rad_s: np.ndarray, q_device_wxyz: np.ndarray) -> GyroAgreement | None:
    """How the phone's orientation follows its gyro: a constant gyro bias (phone frame) and a constant drift of
    the phone's world frame away from the gyro's (world frame), fitted jointly.

    Over consecutive spans of :data:`AGREE_SPAN_S`, the mean logged rate minus the rotation rate of
    ``q_device`` (``log(R_k^T R_{k+n}) / (t_{k+n} - t_k)``) is ``b - R_k^T w`` with ``b`` the bias and ``w`` the
    drift: six unknowns, linear least squares over every span (a phone that turns separates them; a ridge of
    :data:`AGREE_RIDGE` on ``w`` gives everything to ``b`` where it does not), refitted twice without the spans
    whose residual exceeds three times the median (and 5 deg/s). A phone orientation that follows its gyro reads
    ``w`` about 0 (0.0-0.4 deg/s in tilt on the development recordings walking); one whose tilt runs away reads the
    rate it runs away at, without corrupting ``b``. None for a recording shorter than :data:`AGREE_MIN_SPANS` spans.
    """
    t = np.asarray(t_s, dtype=float)
    rate = 1.0 / float(np.median(np.diff(t)))
    k = max(1, int(round(AGREE_SPAN_S * rate)))
    idx = np.arange(0, len(t) - k, k)
    if len(idx) < AGREE_MIN_SPANS:
        return None
    R = _Rotation().from_quat(_xyzw(q_device_wxyz))
    w_dev = (R[idx].inv() * R[idx + k]).as_rotvec() / (t[idx + k] - t[idx])[:, None]
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(np.asarray(gyro_rad_s, dtype=float), axis=0)])
    d = (c[idx + k] - c[idx]) / k - w_dev  # (m, 3)
    m = len(idx)
    A = np.zeros((m, 3, 6))
    A[:, :, :3] = np.eye(3)
    A[:, :, 3:] = -np.swapaxes(R[idx].as_matrix(), 1, 2)
    ridge = AGREE_RIDGE * np.diag([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    use = np.ones(m, dtype=bool)
    for it in range(3):
        Au, du = A[use].reshape(-1, 6), d[use].reshape(-1)
        x = np.linalg.solve(Au.T @ Au + ridge * np.sum(use), Au.T @ du)
        r = np.linalg.norm(d - np.einsum("mij,j->mi", A, x), axis=1)
        if it < 2:
            use = r < max(3.0 * float(np.median(r)), np.radians(5.0))
    return GyroAgreement(x[:3], x[3:], float(np.sqrt(np.mean(r[use] ** 2))))


@dataclass(frozen=True)
class DeviceJudgement:
    """What :func:`judge_device` found (angles in degrees, rates in deg/s, the bias in rad/s)."""

    tilt_median_deg: float  # median over the recording of the phone's up direction against the importer's
    tilt_p90_deg: float
    drift_deg_s: np.ndarray  # (3,) :attr:`GyroAgreement.drift_rad_s` in deg/s (NaN without a fit)
    bias_rad_s: np.ndarray  # (3,) gyro bias used by the own estimate
    bias_source: str  # "phone orientation and gyro" (:func:`gyro_agreement`) or "zero"
    bad: np.ndarray  # (N,) bool, samples where the phone's orientation is judged bad
    spans: list[tuple[int, int]]  # [start, stop) rows of the bad spans
    up_own: np.ndarray  # (N, 3) the importer's up direction in the phone frame

    @property
    def bad_fraction(self) -> float:
        return float(np.mean(self.bad)) if len(self.bad) else 0.0

    def attrs(self, t_s: np.ndarray) -> dict:
        """The attributes a sequence file records (``docs/format.md``); spans as ``[start, end]`` on ``t_s`` (s)."""
        t = np.asarray(t_s, dtype=float)
        return {
            "q_device_tilt_vs_own_deg": round(self.tilt_median_deg, 3),
            "q_device_tilt_vs_own_p90_deg": round(self.tilt_p90_deg, 3),
            "q_device_tilt_drift_deg_s": round(float(np.hypot(self.drift_deg_s[0], self.drift_deg_s[1])), 3),
            "q_device_yaw_drift_deg_s": round(float(self.drift_deg_s[2]), 3),
            "q_device_bad_fraction": round(self.bad_fraction, 5),
            "q_device_bad_spans_s": [[round(float(t[a]), 3), round(float(t[b - 1]), 3)] for a, b in self.spans],
            "q_device_good": not self.spans,
            "own_gyro_bias_rad_s": [float(v) for v in self.bias_rad_s],
            "own_gyro_bias_source": self.bias_source,
        }


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def own_up(t_s: np.ndarray, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, q_device_wxyz: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, str, GyroAgreement | None]:
    """The importer's up direction (N, 3) in the phone frame, the gyro bias (3,) rad/s it used, where that bias
    came from, and the fit :func:`gyro_agreement` (None without a phone orientation or when too short).

    The bias is that of :func:`gyro_agreement` where the recording has a phone orientation, otherwise zero.
    """
    fit = gyro_agreement(t_s, gyro_rad_s, q_device_wxyz) if q_device_wxyz is not None else None
    b, src = (fit.bias_rad_s, "phone orientation and gyro") if fit is not None else (np.zeros(3), "zero")
    return gravity_up(t_s, gyro_rad_s, acc_m_s2, b), b, src, fit


def judge_device(t_s: np.ndarray, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, q_device_wxyz: np.ndarray) -> DeviceJudgement:
    """Compare the phone's orientation with the importer's own tilt (module docstring).

    Parameters
    ----------
    t_s : (N,) s, uniform; gyro_rad_s : (N, 3) rad/s; acc_m_s2 : (N, 3) m/s^2 specific force, phone frame;
    q_device_wxyz : (N, 4) the phone's world-from-phone orientation (z up).
    """
    t = np.asarray(t_s, dtype=float)
    rate = 1.0 / float(np.median(np.diff(t)))
    up, b, src, fit = own_up(t, gyro_rad_s, acc_m_s2, q_device_wxyz)
    ud = device_up(q_device_wxyz)
    ang = np.degrees(np.arccos(np.clip(np.sum(up * ud, axis=1), -1.0, 1.0)))
    k = max(1, int(round(SMOOTH_S * rate)))
    smooth = _box_sum(ang[:, None], k // 2)[:, 0] / _box_sum(np.ones((len(ang), 1)), k // 2)[:, 0]
    spans = [(a, z) for a, z in _runs(smooth > TILT_MAX_DEG) if z - a >= MIN_SPAN_S * rate]
    bad = np.zeros(len(t), dtype=bool)
    for a, z in spans:
        bad[a:z] = True
    return DeviceJudgement(
        tilt_median_deg=float(np.median(ang)),
        tilt_p90_deg=float(np.percentile(ang, 90)),
        drift_deg_s=np.degrees(fit.drift_rad_s) if fit is not None else np.full(3, np.nan),
        bias_rad_s=b,
        bias_source=src,
        bad=bad,
        spans=spans,
        up_own=up,
    )


def own_acc_lin(acc_m_s2: np.ndarray, judgement: DeviceJudgement, g_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """The gravity-free acceleration (N, 3) m/s^2 from the importer's own tilt, ``acc - g up_own``: what the importers
    of the motion-capture recordings (Inria, OxIOD) write as ``acc_lin`` throughout (module docstring)."""
    return np.asarray(acc_m_s2, dtype=float) - g_m_s2 * judgement.up_own


def bad_spans_notice(judgement: DeviceJudgement, n: int, rate_hz: float) -> str:
    """The import notice for the spans where the phone's orientation is judged bad ("" without one): there
    ``--init device`` starts from the importer's own orientation (``pdr_core.pipeline.init``)."""
    if not judgement.spans:
        return ""
    rows = sum(z - a for a, z in judgement.spans)
    why = f"the phone's orientation is off in tilt from the gyro and accelerometer (median {judgement.tilt_median_deg:.1f} deg; over {TILT_MAX_DEG:g} deg"
    where = "throughout" if rows >= n else f"in {len(judgement.spans)} span(s), {rows / rate_hz:.1f} s"
    return f"{why} {where}): judged bad there"
