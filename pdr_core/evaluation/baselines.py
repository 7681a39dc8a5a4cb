"""Baseline trackers to compare the filter against (``docs/method.md``, "Outputs and metrics").

All start at a :class:`~pdr_core.evaluation.reference.ReferenceInit` and return world positions ``(N - index, 3)`` m
for the samples ``t_s[index:]`` of the sequence:

- :func:`standing_still`: the initial position throughout.
- :func:`double_integration` (NDI): the gravity-free acceleration integrated twice, the orientation
  integrated from the gyro.
- :func:`step_heading_pdr`: classic step-and-heading dead reckoning (peak step detection, Weinberg step
  length, heading from the phone's own orientation plus the walking direction relative to the phone).

For recordings with a sparse reference (waypoints, no reference orientation) the baselines start at the first
waypoint ``w_0`` instead: :func:`standing_still_waypoints`, and :func:`step_heading_pdr_waypoints` with the
heading of the phone's own orientation and a step length constant fitted on training recordings by
:func:`fit_step_length` (``docs/metrics.md``).
"""

from __future__ import annotations

import numpy as np

from pdr_core.config import GRAVITY_M_S2

from pdr_core.evaluation.heading import phone_yaw, walking_direction
from pdr_core.filter.lie import quat_to_rot, so3_exp
from pdr_core.evaluation.metrics import waypoint_metrics, waypoints_in_span
from pdr_core.evaluation.reference import ReferenceInit, rot_z
from pdr_core.model.direction import screen_up
from pdr_core.model.steps import STEP_LOWPASS_S, STEP_MIN_INTERVAL_S, STEP_MIN_PEAK_M_S2, STEP_MIN_SWING_M_S2  # noqa: F401 (defined once, there)

# Weinberg constant (m per (m/s^2)^(1/4)): a generic value, not fitted to any recording. A typical walking
# step (about 0.7 m) swings the low-passed specific-force magnitude by about 4 m/s^2 peak to peak:
# 0.7 / 4^(1/4) = 0.495.
WEINBERG_K = 0.5
HEADING_WINDOW_S = 10.0  # walking used for the walking-direction offset, from the first step
STEP_MODELS = ("weinberg", "constant")  # step length K (a_max - a_min)^(1/4), or a constant length


def _n_out(seq, init: ReferenceInit) -> int:
    n = len(seq.t_s) - int(init.index)
    if n < 1:
        raise ValueError(f"{seq.name}: initial index {init.index} is past the end ({len(seq.t_s)} samples)")
    return n


def standing_still(seq, init: ReferenceInit) -> np.ndarray:
    """The initial position ``init.p_w`` at every sample from ``init.index``, (N - index, 3) m."""
    return np.tile(np.asarray(init.p_w, dtype=float), (_n_out(seq, init), 1))


def _prefix_products(M: np.ndarray) -> np.ndarray:
    """Inclusive left-to-right products ``P_k = M_0 M_1 ... M_k`` of (K, 3, 3) matrices.

    Hillis-Steele scan: log2(K) rounds of batched products instead of K sequential ones.
    """
    P = np.array(M, dtype=float, copy=True)
    shift = 1
    while shift < len(P):
        P[shift:] = P[:-shift] @ P[shift:]
        shift *= 2
    return P


def integrate_gyro(gyro_rad_s: np.ndarray, t_s: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """Orientations ``R_{n+1} = R_n exp(gyro_n dt_n)`` from ``R_0 = R0``, (N, 3, 3) for (N, 3) rad/s and (N,) s."""
    t_s = np.asarray(t_s, dtype=float)
    R = np.empty((len(t_s), 3, 3))
    R[0] = R0
    if len(t_s) > 1:
        dR = so3_exp(np.asarray(gyro_rad_s, dtype=float)[:-1] * np.diff(t_s)[:, None])
        R[1:] = np.asarray(R0, dtype=float) @ _prefix_products(dR)
    return R


def double_integration(seq, init: ReferenceInit) -> np.ndarray:
    """Naive double integration (NDI) from the reference initial state, (N - index, 3) m.

    ``R_{n+1} = R_n exp(omega_n dt)``, ``v_{n+1} = v_n + R_n a_n dt``, ``p_{n+1} = p_n + v_n dt`` with
    ``a`` the gravity-free acceleration and ``dt`` from the timestamps; no bias, no correction.
    """
    i0 = int(init.index)
    n = _n_out(seq, init)
    t = np.asarray(seq.t_s, dtype=float)[i0:]
    R = integrate_gyro(np.asarray(seq.gyro_rad_s)[i0:], t, init.R_wi)
    a_w = np.einsum("nij,nj->ni", R, np.asarray(seq.acc_lin_m_s2, dtype=float)[i0:])
    p = np.empty((n, 3))
    p[0] = init.p_w
    if n > 1:
        dt = np.diff(t)[:, None]
        v = np.empty((n, 3))
        v[0] = init.v_w
        v[1:] = init.v_w + np.cumsum(a_w[:-1] * dt, axis=0)
        p[1:] = init.p_w + np.cumsum(v[:-1] * dt, axis=0)
    return p


def step_signal(acc_lin_m_s2: np.ndarray, R_wi: np.ndarray, gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """Specific-force magnitude minus 1 g, (N,) m/s^2: ``|R_wi a + g z| - g`` from the gravity-free
    acceleration (N, 3) and the orientation (N, 3, 3). It peaks once per step."""
    a_w = np.einsum("nij,nj->ni", np.asarray(R_wi, dtype=float), np.asarray(acc_lin_m_s2, dtype=float))
    a_w[:, 2] += gravity_m_s2
    return np.linalg.norm(a_w, axis=1) - gravity_m_s2


def _smooth(x: np.ndarray, rate_hz: float, length_s: float) -> np.ndarray:
    """Zero-phase low-pass: convolution with a normalised Hann window of ``length_s``, edges padded."""
    m = max(3, int(round(length_s * rate_hz)) | 1)
    w = np.hanning(m + 2)[1:-1]
    w /= w.sum()
    h = m // 2
    xp = np.concatenate([np.full(h, x[0]), x, np.full(h, x[-1])])
    return np.convolve(xp, w, mode="valid")


def detect_steps(
    signal_m_s2: np.ndarray,
    rate_hz: float,
    min_interval_s: float = STEP_MIN_INTERVAL_S,
    min_peak_m_s2: float = STEP_MIN_PEAK_M_S2,
    min_swing_m_s2: float = STEP_MIN_SWING_M_S2,
    lowpass_s: float = STEP_LOWPASS_S,
) -> tuple[np.ndarray, np.ndarray]:
    """Steps as peaks of the low-passed step signal (see :func:`step_signal`).

    A step is a local maximum at least ``min_peak_m_s2`` high, at least ``min_interval_s`` from any higher
    accepted peak, and at least ``min_swing_m_s2`` above the lowest value since the previous step.

    Returns
    -------
    idx : (K,) int sample indices of the steps, increasing.
    swing_m_s2 : (K,) ``a_max - a_min`` of each step (peak minus the trough before it) for the step length.
    """
    s = _smooth(np.asarray(signal_m_s2, dtype=float), rate_hz, lowpass_s)
    if len(s) < 3:
        return np.zeros(0, int), np.zeros(0)
    cand = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:]) & (s[1:-1] >= min_peak_m_s2)) + 1
    gap = max(1, int(round(min_interval_s * rate_hz)))
    taken = np.zeros(len(s), bool)
    keep = []
    for i in cand[np.argsort(-s[cand], kind="stable")]:
        lo, hi = max(0, i - gap + 1), min(len(s), i + gap)
        if not taken[lo:hi].any():
            keep.append(i)
            taken[i] = True
    idx = np.sort(np.asarray(keep, dtype=int))
    if len(idx) == 0:
        return idx, np.zeros(0)
    # trough before each peak: since the previous peak (the first: over one typical step before it)
    typical = int(np.median(np.diff(idx))) if len(idx) > 1 else gap
    starts = np.concatenate([[max(0, idx[0] - typical)], idx[:-1]])
    swing = np.array([s[i] - s[a : i + 1].min() for a, i in zip(starts, idx)])
    ok = swing >= min_swing_m_s2
    return idx[ok], swing[ok]


def _circ_mean(a: np.ndarray) -> float:
    return float(np.angle(np.mean(np.exp(1j * a))))


def step_heading_pdr(
    seq,
    init: ReferenceInit,
    step_length_k: float = WEINBERG_K,
    heading_window_s: float = HEADING_WINDOW_S,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> np.ndarray:
    """Step-and-heading dead reckoning from the reference initial position, (N - index, 3) m.

    1. The phone's own orientation ``seq.q_device_wxyz`` is brought to the reference world by the yaw of
       ``init.R_wi R_dev(index)^T`` (its world frame differs from the reference's by a yaw).
    2. Steps: :func:`detect_steps` on :func:`step_signal`; each step is ``L = K (a_max - a_min)^(1/4)`` long.
    3. Heading of a step: the circular mean of the phone's yaw since the previous step plus the walking direction
       relative to the phone: its top edge (90 degrees from its x axis) when it is held in front over the recording
       (:func:`held_in_front`: what the phone's own heading means), else the offset of
       :func:`~pdr_core.evaluation.heading.walking_direction` over the first ``heading_window_s`` after the first
       step.
    4. Positions advance by one step at each step sample, linearly in between; height stays at the start.

    Raises ``ValueError`` when the sequence has no device orientation.
    """
    if seq.q_device_wxyz is None:
        raise ValueError(f"{seq.name}: step-and-heading PDR needs the phone's own orientation (q_device)")
    i0 = int(init.index)
    _n_out(seq, init)
    t = np.asarray(seq.t_s, dtype=float)[i0:]
    rate = float(seq.rate_hz)
    R_dev = quat_to_rot(np.asarray(seq.q_device_wxyz, dtype=float)[i0:])
    d_yaw = phone_yaw(np.asarray(init.R_wi) @ R_dev[0].T)
    R_wi = rot_z(d_yaw) @ R_dev
    acc = np.asarray(seq.acc_lin_m_s2, dtype=float)[i0:]
    return step_heading_track(t, acc, R_wi, rate, init.p_w, step_length_k, "weinberg", heading_window_s, gravity_m_s2)


def held_in_front(R_wi: np.ndarray) -> bool:
    """Whether a phone (world-from-phone ``R_wi`` (N, 3, 3)) is held in front, screen up: its z axis within
    :data:`~pdr_core.model.direction.FLAT_TILT_DEG` of the vertical at the median sample (the velocity mode's
    prior of the phone's top edge, :func:`~pdr_core.model.direction.top_edge_prior`)."""
    R = np.asarray(R_wi, dtype=float)
    return bool(len(R)) and bool(screen_up(np.median(R[:, 2, 2])))


def step_heading_track(
    t_s: np.ndarray,
    acc_lin_m_s2: np.ndarray,
    R_wi: np.ndarray,
    rate_hz: float,
    p0_w: np.ndarray,
    step_length: float = WEINBERG_K,
    step_model: str = "weinberg",
    heading_window_s: float = HEADING_WINDOW_S,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> np.ndarray:
    """Step-and-heading positions (N, 3) m from ``p0_w`` (3,) at ``t_s[0]``, in the world of ``R_wi``.

    Steps 2-4 of :func:`step_heading_pdr` on arrays: ``acc_lin_m_s2`` (N, 3) phone frame, ``R_wi`` (N, 3, 3)
    world-from-phone (its yaw gives the heading), ``rate_hz`` Hz. A step's length is
    ``step_length * (a_max - a_min)^(1/4)`` (``step_model = "weinberg"``, ``step_length`` the Weinberg constant
    K) or ``step_length`` metres (``"constant"``). The displacement from ``p0_w`` is proportional to
    ``step_length`` (what :func:`fit_step_length` relies on).
    """
    if step_model not in STEP_MODELS:
        raise ValueError(f"step_model must be one of {STEP_MODELS}, not {step_model!r}")
    t = np.asarray(t_s, dtype=float)
    acc = np.asarray(acc_lin_m_s2, dtype=float)
    R_wi = np.asarray(R_wi, dtype=float)
    rate = float(rate_hz)
    n = len(t)
    p = np.tile(np.asarray(p0_w, dtype=float), (n, 1))
    idx, swing = detect_steps(step_signal(acc, R_wi, gravity_m_s2), rate)
    if len(idx) == 0:
        return p
    w = slice(idx[0], min(n, idx[0] + int(round(heading_window_s * rate))))
    if held_in_front(R_wi):  # the phone's top edge points the way: 90 deg from its x axis
        offset = 0.5 * np.pi
    else:
        offset, _ = walking_direction(acc[w], R_wi[w], rate, heading_window_s)
    yaw = phone_yaw(R_wi)
    if step_model == "weinberg":
        length = step_length * np.maximum(swing, 0.0) ** 0.25
    else:
        length = np.full(len(idx), float(step_length))
    typical = int(np.median(np.diff(idx))) if len(idx) > 1 else int(round(0.5 * rate))
    starts = np.concatenate([[max(0, idx[0] - typical)], idx[:-1]])
    head = np.array([_circ_mean(yaw[a : b + 1]) for a, b in zip(starts, idx)]) + offset
    steps = length[:, None] * np.stack([np.cos(head), np.sin(head)], axis=1)
    knots_xy = np.vstack([np.zeros(2), np.cumsum(steps, axis=0)]) + np.asarray(p0_w, dtype=float)[:2]
    knots_t = np.concatenate([[t[starts[0]]], t[idx]])
    for j in range(2):
        p[:, j] = np.interp(t, knots_t, knots_xy[:, j])
    return p


# --- baselines of recordings with a sparse reference (waypoints) ------------------------------------------


def _first_waypoint(t_s: np.ndarray, p_ref: np.ndarray, t_wp_s: np.ndarray, p_wp: np.ndarray) -> tuple[float, np.ndarray]:
    """Time (s) and position (3,) m (z 0 where unknown) of the first waypoint that the metrics at waypoints
    use for an estimate on ``t_s`` (finite ``p_ref``: any finite estimate)."""
    used = waypoints_in_span(t_s, p_ref, t_wp_s, p_wp)
    if not used.any():
        raise ValueError("no waypoint inside the recording's time span")
    k = int(np.argmax(used))
    w = np.asarray(p_wp, dtype=float)[k]
    z = float(w[2]) if len(w) > 2 and np.isfinite(w[2]) else 0.0
    return float(np.asarray(t_wp_s, dtype=float)[k]), np.array([w[0], w[1], z])


def standing_still_waypoints(t_s: np.ndarray, t_wp_s: np.ndarray, p_wp: np.ndarray) -> np.ndarray:
    """Standing still at ``w_0``: the first used waypoint's position (z 0 where unknown) at every sample, (N, 3) m.

    Parameters
    ----------
    t_s : (N,) s, the estimate's clock. t_wp_s : (K,) s. p_wp : (K, 2|3) m.
    """
    t_s = np.asarray(t_s, dtype=float)
    _, w0 = _first_waypoint(t_s, np.zeros((len(t_s), 2)), t_wp_s, p_wp)
    return np.tile(w0, (len(t_s), 1))


def step_heading_pdr_waypoints(
    seq,
    t_wp_s: np.ndarray,
    p_wp: np.ndarray,
    step_length: float = WEINBERG_K,
    step_model: str = "weinberg",
    heading_window_s: float = HEADING_WINDOW_S,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> np.ndarray:
    """Step-and-heading PDR on a recording with waypoints, (N, 3) m on ``seq.t_s``.

    :func:`step_heading_track` with the heading from the phone's own orientation ``seq.q_device_wxyz`` as it is
    (its world frame: east-north-up with magnetic north on Android, not the map's frame; the yaw fit of
    :func:`~pdr_core.evaluation.metrics.waypoint_metrics` absorbs the map's rotation), translated so that it passes
    through the first used waypoint ``w_0`` at its time (z 0 where unknown). ``step_length``: see
    :func:`fit_step_length` (fit it on training recordings only).

    Raises ``ValueError`` when the sequence has no device orientation or no waypoint inside its span.
    """
    if seq.q_device_wxyz is None:
        raise ValueError(f"{seq.name}: step-and-heading PDR needs the phone's own orientation (q_device)")
    t = np.asarray(seq.t_s, dtype=float)
    R_dev = quat_to_rot(np.asarray(seq.q_device_wxyz, dtype=float))
    p = step_heading_track(t, seq.acc_lin_m_s2, R_dev, seq.rate_hz, np.zeros(3), step_length, step_model, heading_window_s, gravity_m_s2)
    try:
        t0, w0 = _first_waypoint(t, p, t_wp_s, p_wp)
    except ValueError as exc:
        raise ValueError(f"{seq.name}: {exc}") from None
    shift = w0 - np.array([np.interp(t0, t, p[:, 0]), np.interp(t0, t, p[:, 1]), 0.0])
    return p + shift


def fit_step_length(recordings, step_model: str = "weinberg", heading_window_s: float = HEADING_WINDOW_S) -> float:
    """The step length constant of :func:`step_heading_pdr_waypoints` fitted on TRAINING recordings.

    ``recordings``: an iterable of ``(seq, t_wp_s, p_wp)``, the training recordings only. The PDR track's
    displacement is proportional to the constant, so the fit is the ratio of pooled path lengths at the
    waypoints: ``sum_rec dist_ref_m / sum_rec dist_est_m(constant = 1)`` (the sums of
    :func:`~pdr_core.evaluation.metrics.waypoint_metrics`); it makes the pooled distance error of the training
    recordings zero; recordings with fewer than 2 waypoints inside their span are skipped. Returns K (m per (m/s^2)^(1/4)) for ``"weinberg"``, the step length (m) for
    ``"constant"``. Raises ``ValueError`` when no training recording has a detected step between two waypoints.
    """
    ref = est = 0.0
    for seq, t_wp_s, p_wp in recordings:
        if waypoints_in_span(seq.t_s, np.zeros((len(seq.t_s), 2)), t_wp_s, p_wp).sum() < 2:
            continue  # nothing to compare a distance with
        p = step_heading_pdr_waypoints(seq, t_wp_s, p_wp, 1.0, step_model, heading_window_s)
        m = waypoint_metrics(seq.t_s, p, t_wp_s, p_wp)
        if m["n_wp"] >= 2:
            ref += m["dist_ref_m"]
            est += m["dist_est_m"]
    if not est > 0:
        raise ValueError("no step detected between two waypoints in the training recordings: no step length to fit")
    return float(ref / est)
