"""Initial state of a run: from the reference (evaluation, as the paper) or from the device alone.

``init="gt"``: the paper's initialisation (``docs/method.md``, "Initialisation") through
:func:`pdr_core.evaluation.reference.reference_initial_state`; the run starts at the first sample where the reference is
valid.

On a recording whose reference is sparse (``gt_kind`` waypoints or gps: positions without orientation),
``init="gt"`` (and ``auto``) starts at the first sample like ``device`` (orientation from the phone, velocity zero,
walking direction from the first seconds of motion), at the reference's position at that sample: x and y
linearly interpolated between the waypoints around it, or the first waypoint when the recording starts before it
(:func:`pdr_core.evaluation.reference.waypoint_position_at`); method ``"waypoints"``.

``init="device"``: no reference. Orientation from the phone's own orientation (``/imu/q_device``) where the
importer's judgement finds it good over the samples used (:func:`device_orientation_bad`); where it is judged
bad there, from the importer's own gyro + accelerometer orientation (``pdr_core.io.attitude``; heading
turned to the phone's at the first sample); from gravity (mean specific force over the first second; yaw 0)
when the recording has no phone orientation; velocity zero (most
recordings start at rest); position at the origin; the walking direction relative to the phone from the first
seconds of motion (:func:`pdr_core.evaluation.heading.walking_direction`), which sets the misalignment R_bi.

Either way the biases start at zero, unless the configuration asks for the gyro bias that the phone's own
orientation implies (:func:`device_gyro_bias`, :func:`with_device_gyro_bias`; on in the velocity mode): a phone
whose operating system calibrates its gyro internally but logs the uncalibrated rates shows it as a steady
difference between the logged rates and the rate of its orientation.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pdr_core.config import ErrorState, FilterConfig
from pdr_core.errors import InputError
from pdr_core.io.attitude import device_gyro_bias, judge_device, own_orientation, own_up
from pdr_core.filter.lie import quat_to_rot, so3_exp
from pdr_core.evaluation.reference import reference_initial_state, rot_z, waypoint_position_at
from pdr_core.io.sequence import Sequence
from pdr_core.evaluation.heading import walking_direction

INIT_MODES = ("auto", "gt", "device")
STILL_WINDOW_S = 1.0  # the first second is used for the gravity direction when there is no q_device
MOTION_WINDOW_S = 5.0  # seconds of walking used to find the walking direction relative to the phone
MOTION_ACC_STD_M_S2 = 0.6  # std of the acceleration magnitude over 0.5 s above which the walker moves
OWN_MARGIN_S = 10.0  # the own orientation for --init device is computed this far beyond the samples it serves


@dataclass(frozen=True)
class InitialState:
    """Initial state of the filter, and where it comes from."""

    index: int  # first sample of the run
    R_wi: np.ndarray  # (3, 3)
    v_w: np.ndarray  # (3,)
    p_w: np.ndarray  # (3,)
    R_bi: np.ndarray  # (3, 3), world-from-body = R_wi @ R_bi
    speed0_m_s: float  # initial forward speed (the paper's speed measurement during the first window)
    method: str  # "gt", "device" or "waypoints"
    note: str = ""
    bg_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))  # gyro bias at the start, IMU frame
    # the turn about the vertical (rad) that :func:`with_steady_heading` gave the phone's heading R_wi was taken from
    heading_turn_rad: float = 0.0


def significant_device_gyro_bias(seq: Sequence, min_z: float) -> np.ndarray | None:
    """The gyro bias of :func:`device_gyro_bias` on the whole of ``seq`` (rad/s, IMU frame) where it is significant
    (z >= ``min_z`` on some axis), else None (also with no phone orientation, ``min_z`` inf, or a recording too
    short). What the velocity mode's training takes out of its windows, as the runtime does."""
    if not np.isfinite(min_z) or seq.q_device_wxyz is None:
        return None
    est = device_gyro_bias(seq.gyro_rad_s, seq.q_device_wxyz, seq.t_s, seq.rate_hz)
    return None if est is None or est.z.max() < min_z else np.array(est.bg_rad_s)


def with_device_gyro_bias(ini: InitialState, seq: Sequence, min_z: float) -> InitialState:
    """``ini`` with the gyro bias of :func:`device_gyro_bias` on ``seq`` from the run's first sample, where it is
    significant (z >= ``min_z`` on some axis; ``min_z`` inf: never), and a note saying what was found."""
    if not np.isfinite(min_z) or seq.q_device_wxyz is None:
        return ini
    i = ini.index
    est = device_gyro_bias(seq.gyro_rad_s[i:], seq.q_device_wxyz[i:], seq.t_s[i:], seq.rate_hz)
    if est is None:
        return replace(ini, note=f"{ini.note}; gyro bias: recording too short to take it from the phone's orientation")
    deg = np.degrees(est.bg_rad_s)
    found = f"[{deg[0]:.2f}, {deg[1]:.2f}, {deg[2]:.2f}] deg/s (z {est.z.max():.0f})"
    if est.z.max() < min_z:
        return replace(ini, note=f"{ini.note}; gyro bias from the phone's orientation {found} not significant: zero")
    return replace(ini, bg_rad_s=np.array(est.bg_rad_s), note=f"{ini.note}; gyro bias {found} from the phone's orientation")


def with_steady_heading(ini: InitialState, seq: Sequence, cfg: FilterConfig) -> InitialState:
    """``ini`` with its heading held steady against the gyro as the run holds the phone's (``cfg.yaw_aid_window_s``;
    :func:`pdr_core.model.fusion.compass_turn_rad`), where its heading is the phone's own (the device and waypoint
    starts) and the run fuses the phone's heading: turned by the steady turn at its first sample
    (:func:`pdr_core.model.fusion.steady_heading_turn_rad`, ``ini.bg_rad_s`` taken out of the gyro). Without it the
    run would start on the phone's heading of its first sample and only then be drawn to the steady one."""
    from pdr_core.model import fusion
    from pdr_core.model.velocity import yaw_of_rotation

    q, i = seq.q_device_wxyz, ini.index
    if not cfg.yaw_aid_window_s > 0 or q is None or not fusion.uses_heading(cfg, fusion.heading_reference(seq.attrs, True)):
        return ini
    if abs(float(yaw_of_rotation(ini.R_wi @ quat_to_rot(q[i]).T))) > 1e-9:
        return ini  # a start not on the phone's heading (a reference's)
    j = min(len(seq), i + int(round(cfg.yaw_aid_window_s * seq.rate_hz)) + 1)  # what the first sample's window reads
    if j - i < 2:
        return ini
    a = float(fusion.steady_heading_turn_rad(seq.gyro_rad_s[i:j], q[i:j], seq.rate_hz, ini.bg_rad_s, cfg)[0])
    note = f"{ini.note}; heading turned by {np.degrees(a):.1f} deg, the phone's held steady against its gyro"
    return replace(ini, R_wi=rot_z(a) @ ini.R_wi, heading_turn_rad=a, note=note)


def run_start(seq: Sequence, init_mode: str, cfg: FilterConfig) -> InitialState:
    """The initial state of a run of ``seq``: :func:`initial_state`, the gyro bias its phone's orientation implies
    (:func:`with_device_gyro_bias`) and its heading held steady (:func:`with_steady_heading`)."""
    ini = with_device_gyro_bias(initial_state(seq, init_mode), seq, cfg.device_gyro_bias_min_z)
    return with_steady_heading(ini, seq, cfg)


def initial_covariance(cfg: FilterConfig, ini: InitialState) -> np.ndarray:
    """The filter's initial covariance (18, 18) for a run from ``ini``: ``cfg.P0``, with the velocity block
    ``cfg.p0_vel_assumed_m2_s2`` where the start's velocity is assumed zero (methods "device", "waypoints")
    rather than taken from a dense reference."""
    P0 = cfg.P0.copy()
    if ini.method != "gt":
        P0[ErrorState.V, ErrorState.V] = np.diag(cfg.p0_vel_assumed_m2_s2)
    return P0


def resolve_init_mode(seq: Sequence, mode: str) -> str:
    if mode not in INIT_MODES:
        raise InputError(None, f"--init must be one of {', '.join(INIT_MODES)}, not {mode!r}")
    if mode == "auto":
        return "gt" if seq.gt is not None and np.any(seq.gt.valid) else "device"
    return mode


def tilt_from_gravity(acc_m_s2: np.ndarray) -> np.ndarray:
    """World-from-phone rotation (yaw 0) that puts the mean specific force ``acc_m_s2`` (3,) on world +z."""
    f = np.asarray(acc_m_s2, dtype=float)
    z_i = f / np.linalg.norm(f)  # world up, in the phone frame
    x_ref = np.array([1.0, 0.0, 0.0]) if abs(z_i[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_i = x_ref - z_i * (x_ref @ z_i)
    x_i /= np.linalg.norm(x_i)
    y_i = np.cross(z_i, x_i)
    return np.stack([x_i, y_i, z_i], axis=0)  # rows: world axes in the phone frame -> R_wi


def motion_onset(acc_lin_m_s2: np.ndarray, rate_hz: float, threshold: float = MOTION_ACC_STD_M_S2) -> int:
    """First sample where the walker moves (std of |acc_lin| over 0.5 s above ``threshold``), or 0."""
    a = np.linalg.norm(acc_lin_m_s2, axis=1)
    w = max(2, int(round(0.5 * rate_hz)))
    if len(a) < w:
        return 0
    c1 = np.concatenate([[0.0], np.cumsum(a)])
    c2 = np.concatenate([[0.0], np.cumsum(a * a)])
    mean = (c1[w:] - c1[:-w]) / w
    var = np.maximum((c2[w:] - c2[:-w]) / w - mean**2, 0.0)
    moving = np.flatnonzero(np.sqrt(var) > threshold)
    return int(moving[0]) if len(moving) else 0


def device_orientation_bad(seq: Sequence, k1: int) -> bool:
    """Whether the phone's orientation is judged bad anywhere in samples ``0 .. k1 - 1``: from the importer's
    attribute ``q_device_bad_spans_s`` where the file has it, otherwise by the importer's judgement
    (``pdr_core.io.attitude.judge_device``) on those samples and :data:`OWN_MARGIN_S` beyond them.
    False without a phone orientation, or without the accelerometer to judge it by."""
    if seq.q_device_wxyz is None:
        return False
    k1 = max(1, min(int(k1), len(seq)))
    spans = seq.attrs.get("q_device_bad_spans_s")
    if isinstance(spans, list):
        t_end = float(seq.t_s[k1 - 1])
        return any(float(a) <= t_end for a, _ in spans)
    if seq.acc_m_s2 is None or len(seq) < 2:
        return False

    n = min(len(seq), k1 + int(OWN_MARGIN_S * seq.rate_hz))
    j = judge_device(seq.t_s[:n], seq.gyro_rad_s[:n], seq.acc_m_s2[:n], seq.q_device_wxyz[:n])
    return bool(np.any(j.bad[:k1]))


def own_orientation_series(seq: Sequence, k1: int) -> np.ndarray:
    """The importer's own gyro + accelerometer orientation over samples ``0 .. k1 - 1`` (computed on
    :data:`OWN_MARGIN_S` more), (k1, 3, 3) world-from-phone, heading turned to the phone's at the first sample."""

    n = min(len(seq), max(int(k1), 2) + int(OWN_MARGIN_S * seq.rate_hz))
    t, w, f, q = seq.t_s[:n], seq.gyro_rad_s[:n], seq.acc_m_s2[:n], seq.q_device_wxyz[:n]
    up, b, _, _ = own_up(t, w, f, q)
    return quat_to_rot(own_orientation(up, t, w, b, q[0]))[: max(int(k1), 1)]


def device_initial_state(seq: Sequence) -> InitialState:
    """Initial state from the recording alone (no reference)."""

    rate = seq.rate_hz
    k0 = motion_onset(seq.acc_lin_m_s2, rate)
    k1 = min(len(seq), k0 + int(MOTION_WINDOW_S * rate))
    if seq.q_device_wxyz is not None and seq.acc_m_s2 is not None and device_orientation_bad(seq, k1):
        R_series = own_orientation_series(seq, max(k1, 1))
        R_wi = R_series[0]
        src = "the importer's gyro + accelerometer orientation (the phone's is judged bad in tilt there)"
    elif seq.q_device_wxyz is not None:
        R_wi = quat_to_rot(seq.q_device_wxyz[0])
        R_series = quat_to_rot(seq.q_device_wxyz)
        src = "phone orientation"
    else:
        if seq.acc_m_s2 is None:
            raise InputError(seq.name or None, "--init device needs /imu/q_device or /imu/acc (gravity), and the recording has neither")
        n1 = max(1, int(STILL_WINDOW_S * rate))
        R_wi = tilt_from_gravity(seq.acc_m_s2[:n1].mean(axis=0))
        # orientation over the first seconds from the gyro, for the walking-direction estimate

        dt = 1.0 / rate
        steps = so3_exp(seq.gyro_rad_s * dt)
        R_series = np.empty((len(seq), 3, 3))
        R = R_wi
        for k in range(len(seq)):
            R_series[k] = R
            R = R @ steps[k]
        src = "gravity (yaw 0)"
    if k1 - k0 < int(1.0 * rate):
        offset, conf = 0.0, 0.0
    else:
        offset, conf = walking_direction(seq.acc_lin_m_s2[k0:k1], R_series[k0:k1], rate, MOTION_WINDOW_S)
    # body yaw = yaw of the phone's projected x axis + offset
    x_w = R_wi[:, 0]
    yaw_phone = np.arctan2(x_w[1], x_w[0]) if np.hypot(x_w[0], x_w[1]) > 1e-3 else 0.0
    R_wb = rot_z(yaw_phone + offset)
    return InitialState(
        index=0,
        R_wi=R_wi,
        v_w=np.zeros(3),
        p_w=np.zeros(3),
        R_bi=R_wi.T @ R_wb,
        speed0_m_s=0.0,
        method="device",
        note=f"orientation from {src}; walking direction offset {np.degrees(offset):.0f} deg (confidence {conf:.2f}) from samples {k0}-{k1}",
    )


def waypoint_initial_state(seq: Sequence) -> InitialState:
    """The initial state of a recording with a sparse reference: :func:`device_initial_state` (the first sample,
    the phone's orientation, at rest) placed at the reference's position at the first sample
    (:func:`pdr_core.evaluation.reference.waypoint_position_at`)."""
    ini = device_initial_state(seq)
    try:
        p = waypoint_position_at(seq.gt, float(seq.t_s[ini.index]))
    except ValueError as e:
        raise InputError(seq.name or None, str(e)) from None
    t0 = float(seq.gt.t_s[np.flatnonzero(seq.gt.valid)[0]])
    how = "the first waypoint" if seq.t_s[ini.index] <= t0 else "interpolated between waypoints"
    return replace(ini, p_w=p, method="waypoints", note=f"position from the {seq.gt.kind} reference ({how}); {ini.note}")


def initial_state(seq: Sequence, mode: str = "auto") -> InitialState:
    """The initial state for ``seq`` by ``mode`` ("auto": "gt" when a reference exists, else "device"; "gt" on a
    sparse reference: :func:`waypoint_initial_state`)."""
    mode = resolve_init_mode(seq, mode)
    if mode == "gt":
        if seq.gt is None:
            raise InputError(seq.name or None, "--init gt needs a reference (/gt), and the recording has none")
        if not seq.gt.is_dense:
            return waypoint_initial_state(seq)
        try:
            ri = reference_initial_state(seq)
        except ValueError as e:
            raise InputError(seq.name or None, str(e)) from None
        vb = ri.R_wb.T @ ri.v_w
        return InitialState(ri.index, ri.R_wi, ri.v_w, ri.p_w, ri.R_bi, float(vb[0]), "gt", f"from the reference at t = {ri.t_s:.3f} s")
    return device_initial_state(seq)
