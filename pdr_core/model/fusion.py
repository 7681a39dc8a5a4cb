"""The velocity mode's measurements of a recording, composed in one place: the network's velocity, the steps, the
phone's heading, and the consistency test between the two speeds.

:func:`recording_updates` computes, for the window ends of a recording (or of a piece of one, with its context in
front: the same numbers), everything the run needs; :func:`velocity_model` makes one
:class:`~pdr_core.model.velocity.LearnedVelocity` with its aids (:mod:`pdr_core.model.aids`) of B recordings.
Which measurements go in is decided here only, from the configuration (``speed_source``, ``yaw_aid_*``):

- ``speed_source = "network"``: the network's velocity alone (plus the heading);
- ``"steps"``: the step measurement gives the speed, the network only the direction (its speed's variance
  :data:`~pdr_core.config.FilterConfig.speed_lost_var_m2_s2` wherever the steps show a walking rhythm);
- ``"fused"``: both, and where the network's speed disagrees with the steps' persistently (:func:`lost_updates`: a
  phone or carry it never saw) its speed is set aside as in ``"steps"``, and the run says for how long.

Setting the speed aside: the network's measurement is turned into the frame whose x axis is its own velocity
(``R_il Rz(psi)``, ``y = [|v|, 0, 0]``, the variances turned likewise), whose x variance is then raised. Elsewhere
its numbers are untouched.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pdr_core.filter.lie import quat_to_rot
from pdr_core.model.aids import DeviceYaw, StepSpeed
from pdr_core.model.direction import half_width_updates, smooth_directions, window_sums
from pdr_core.model.steps import StepWindows, step_windows
from pdr_core.model.velocity import LearnedVelocity, dense_noise, device_yaw, yaw_of_rotation

NORTH_REFERENCES = ("magnetic north", "true north")


def heading_reference(attrs: dict, has_q_device: bool) -> str:
    """What the recording's orientation (``/imu/q_device``) is referenced to, from the importer's attribute
    ``heading_reference``: "magnetic north", "true north", "arbitrary", or "unknown" (a file without it);
    "none" without a phone orientation."""
    if not has_q_device:
        return "none"
    v = attrs.get("heading_reference") if attrs else None
    if v:
        return str(v)
    # files written before the attribute existed: what their importer said of the orientation's frame
    said = " ".join(str(attrs.get(k, "")) for k in ("q_device_frame", "q_device_source")).lower() if attrs else ""
    if "true north" in said:
        return "true north"
    if "magnetic north" in said or said.strip() == "rv" or said.strip() == "synced/rv":
        return "magnetic north"
    return "unknown"


def uses_heading(cfg, reference: str) -> bool:
    """Whether the run fuses the phone's heading: the yaw aiding is on and the reference suits it."""
    if not np.isfinite(cfg.yaw_aid_std_deg) or reference == "none":
        return False
    return reference in NORTH_REFERENCES or not cfg.yaw_aid_needs_north


@dataclass
class SpeedHistory:
    """The last updates' speeds that the consistency test of the next piece needs (a recording run in pieces)."""

    net_m_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_m_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    walking: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


@dataclass
class RecordingUpdates:
    """The measurements of one recording (or piece) at its E window ends."""

    y_l: np.ndarray  # (E, 3) the network's velocity, m/s (in R_il's frame; set aside where lost)
    noise: np.ndarray  # (E, 3) its variances
    R_il: np.ndarray  # (E, 3, 3)
    steps: StepWindows
    lost: np.ndarray  # (E,) bool: the network's speed set aside
    net_speed_m_s: np.ndarray  # (E,) the network's horizontal speed as it said it
    yaw_at: np.ndarray  # (E,) bool: a heading update (schedule, disturbance test passed)
    yaw_disturbed: np.ndarray  # (E,) bool: a scheduled heading update refused by the disturbance test
    R_di: np.ndarray  # (E, 3, 3) the phone's orientation at the ends (identity without heading)
    history: SpeedHistory
    R_dir: np.ndarray | None = None  # (E, 3, 3) the network's L frame turned to its velocity (x along it)
    dir_ok: np.ndarray | None = None  # (E,) bool: the network gave a direction (speed >= StepSpeed.MIN_DIRECTION_M_S)


def rot_z(psi: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about the vertical by ``psi`` (...,) rad."""
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros(psi.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def walking_frames(y_l: np.ndarray, R_il: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The network's L frames turned so that x lies along its measured velocity: ``(R_dir = R_il Rz(psi) (E, 3, 3),
    psi (E,))``."""
    psi = np.arctan2(y_l[:, 1], y_l[:, 0])
    return np.asarray(R_il, dtype=float) @ rot_z(psi), psi


def set_speed_aside(y_l: np.ndarray, noise: np.ndarray, R_il: np.ndarray, lost: np.ndarray, var_m2_s2: float, frames=None):
    """The network's measurements with the speed of the ``lost`` ones set aside (module notes); new arrays.
    ``frames``: :func:`walking_frames` of these measurements, when already computed."""
    y_l, noise, R_il = np.array(y_l, dtype=float), np.array(noise, dtype=float), np.array(R_il, dtype=float)
    k = np.flatnonzero(lost)
    if not len(k):
        return y_l, noise, R_il
    R_dir, psi = walking_frames(y_l, R_il) if frames is None else frames
    psi = psi[k]
    c2, s2 = np.cos(psi) ** 2, np.sin(psi) ** 2
    nx, ny = noise[k, 0], noise[k, 1]
    R_il[k] = R_dir[k]
    y_l[k, 0], y_l[k, 1] = np.hypot(y_l[k, 0], y_l[k, 1]), 0.0
    noise[k, 0], noise[k, 1] = np.maximum(var_m2_s2, c2 * nx + s2 * ny), s2 * nx + c2 * ny
    return y_l, noise, R_il


def lost_updates(net_m_s: np.ndarray, step_m_s: np.ndarray, walking: np.ndarray, cfg, update_dt_s: float, history: SpeedHistory | None = None):
    """The consistency test of the two speeds at E updates (module notes): ``(lost (E,) bool, the history to carry)``.
    Over each update's last ``speed_check_window_s`` (the history's updates in front), where the steps walk for at
    least ``speed_check_min_walk_s``: lost when the network's summed speed exceeds ``speed_check_ratio`` times the
    steps' or falls below it by that factor."""
    h = history or SpeedHistory()
    n_w = max(1, int(round(cfg.speed_check_window_s / update_dt_s)))
    walk = np.concatenate([h.walking, np.asarray(walking, dtype=bool)])
    net = np.concatenate([h.net_m_s, np.where(walking, net_m_s, 0.0)])
    step = np.concatenate([h.step_m_s, np.where(walking, step_m_s, 0.0)])
    E_, m = len(net_m_s), len(h.net_m_s)
    idx = m + np.arange(E_)[:, None] - np.arange(n_w)[None, ::-1]  # (E, n_w), oldest first
    valid = idx >= 0
    idx = np.clip(idx, 0, None)
    count = np.where(valid, walk[idx], False).sum(axis=1)
    s_net = np.where(valid, net[idx], 0.0).sum(axis=1)
    s_step = np.where(valid, step[idx], 0.0).sum(axis=1)
    r = cfg.speed_check_ratio
    lost = (count * update_dt_s >= cfg.speed_check_min_walk_s) & ((s_net > r * s_step) | (r * s_net < s_step)) & np.asarray(walking, dtype=bool)
    keep = slice(max(0, len(net) - (n_w - 1)), None)
    return lost, SpeedHistory(net[keep].copy(), step[keep].copy(), walk[keep].copy())


def heading_drift_rad(gyro_rad_s: np.ndarray, q_device_wxyz: np.ndarray, ends: np.ndarray, rate_hz: float, bg_rad_s: np.ndarray, window_s: float) -> np.ndarray:
    """How far the phone's world frame turned about the vertical away from its gyro (less ``bg_rad_s``) over the
    ``window_s`` before each of ``ends`` (E,) rad. Per sample ``k``: ``yaw(R_{k+1} R_k^T) - (R_k (w_k - b_g))_z dt``,
    summed over the window (samples before the arrays' first are not counted)."""
    ends = np.asarray(ends, dtype=np.int64)
    if not len(ends):
        return np.zeros(0)
    lo = max(0, int(ends.min()) - int(round(window_s * rate_hz)))
    hi = int(ends.max()) + 1
    R = quat_to_rot(np.asarray(q_device_wxyz, dtype=float)[lo:hi])
    w = np.asarray(gyro_rad_s, dtype=float)[lo:hi] - bg_rad_s
    d = yaw_of_rotation(R[1:] @ R[:-1].mT) - np.einsum("nj,nj->n", R[:-1, 2, :], w[:-1]) / rate_hz  # d[k - lo]: sample k to k + 1
    W = max(1, int(round(window_s * rate_hz)))
    idx = (ends - lo)[:, None] - W + np.arange(W)[None, :]
    return np.where(idx >= 0, d[np.clip(idx, 0, None)], 0.0).sum(axis=1)


def compass_less_gyro_rad(gyro_rad_s: np.ndarray, q_device_wxyz: np.ndarray, rate_hz: float, bg_rad_s: np.ndarray, first: int, before: float | None = None) -> np.ndarray:
    """How far the phone's heading has turned away from its gyro (less ``bg_rad_s``) since the run's first sample, at
    each row from ``first`` on (rows before it: a piece's context), rad: the running sum of :func:`heading_drift_rad`'s
    per-sample terms. ``before``: that turn at row ``first - 1`` (the run's earlier pieces; the step from that row is
    added to it, in the whole run's order: the same numbers); None: the run's start (0 at row ``first``)."""
    lo = first if before is None else first - 1
    R = quat_to_rot(np.asarray(q_device_wxyz, dtype=float)[lo:])
    w = np.asarray(gyro_rad_s, dtype=float)[lo:] - bg_rad_s
    d = yaw_of_rotation(R[1:] @ R[:-1].mT) - np.einsum("nj,nj->n", R[:-1, 2, :], w[:-1]) / rate_hz
    c = np.cumsum(np.concatenate([[0.0 if before is None else float(before)], d]))
    return c if before is None else c[1:]


COMPASS_SUM_COLUMNS = 2  # the compass sums' columns: the turn away from the gyro where the test passed (rad), the count


def compass_sums(turn_rad: np.ndarray, passed: np.ndarray, before: np.ndarray | None = None) -> np.ndarray:
    """The running sums (E + 1, 2) of the updates' turn away from the gyro (:func:`compass_less_gyro_rad`) where the
    disturbance test ``passed``, and of their count; ``before`` (2,): those of the updates before (a run's earlier
    pieces), each added in the whole run's order (:func:`pdr_core.model.direction.phone_sums`'s arrangement)."""
    ok = np.asarray(passed, dtype=bool)
    v = np.stack([np.where(ok, turn_rad, 0.0), ok.astype(float)], axis=1)
    return np.cumsum(np.concatenate([np.zeros((1, COMPASS_SUM_COLUMNS)) if before is None else np.asarray(before, dtype=float)[None], v]), axis=0)


def compass_turn_rad(turn_rad: np.ndarray, m_i: np.ndarray) -> np.ndarray:
    """The turn (E,) rad that holds the phone's heading steady against its gyro at each update: the mean of the turns
    away from the gyro over its window (``m_i`` (E, 2), sums of :func:`compass_sums`) less its own turn ``turn_rad``;
    0 where no update of the window passed the disturbance test (the phone's heading as it is)."""
    m_i = np.asarray(m_i, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(m_i[:, 1] > 0, m_i[:, 0] / m_i[:, 1] - turn_rad, 0.0)


STEADY_STEP_S = 0.1  # steady_heading_turn_rad: the phone's turn away from its gyro is averaged on this grid


def steady_heading_turn_rad(gyro_rad_s: np.ndarray, q_device_wxyz: np.ndarray, rate_hz: float, bg_rad_s: np.ndarray, cfg) -> np.ndarray:
    """The turn (N,) rad that holds a whole recording's heading steady against its gyro (``cfg.yaw_aid_window_s``),
    for what looks at the recording before its run (its start, its gyro bias): at each sample the mean, over the
    samples of a :data:`STEADY_STEP_S` grid within the window on either side where the disturbance test passes, of how
    far the phone's heading has turned away from its gyro (:func:`compass_less_gyro_rad`), linearly interpolated from
    that grid, less the turn at the sample itself; 0 where no grid sample of the window passes. A run's own updates
    use :func:`compass_turn_rad` on its updates (the same rule on their grid)."""
    n = len(q_device_wxyz)
    turn = compass_less_gyro_rad(gyro_rad_s, q_device_wxyz, rate_hz, bg_rad_s, 0)
    grid = np.arange(0, n, max(1, int(round(STEADY_STEP_S * rate_hz))))
    passed = ~heading_disturbed(gyro_rad_s, q_device_wxyz, grid, rate_hz, bg_rad_s, cfg)
    h = half_width_updates(cfg.yaw_aid_window_s, STEADY_STEP_S)
    m = window_sums(compass_sums(turn[grid], passed), np.arange(len(grid)), h, len(grid))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(m[:, 1] > 0, m[:, 0] / m[:, 1], turn[grid])  # no sample passed: the turn itself (0 below)
    return np.interp(np.arange(n), grid, mean) - turn


def heading_disturbed(gyro_rad_s: np.ndarray, q_device_wxyz: np.ndarray, ends: np.ndarray, rate_hz: float, bg_rad_s: np.ndarray, cfg) -> np.ndarray:
    """The magnetic-disturbance test at the window ends (E,) bool: the :func:`heading_drift_rad` over the
    ``yaw_disturbance_window_s`` before each beyond ``yaw_disturbance_deg``."""
    if not np.isfinite(cfg.yaw_disturbance_deg) or not len(ends):
        return np.zeros(len(ends), dtype=bool)
    drift = heading_drift_rad(gyro_rad_s, q_device_wxyz, ends, rate_hz, bg_rad_s, cfg.yaw_disturbance_window_s)
    return np.abs(drift) > np.radians(cfg.yaw_disturbance_deg)


def update_interval_s(adapter, ends: np.ndarray | None = None, rate_hz: float = 1.0) -> float:
    """The time between two velocity updates: the model contract's ``update_every`` (else the ends' spacing)."""
    c = getattr(adapter, "contract", None)
    ue = getattr(c, "update_every", None)
    if ue is None:
        ue = int(np.diff(ends).min()) if ends is not None and len(ends) > 1 else 1
    return float(ue) / rate_hz


def network_measurements(adapter, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, gravity_i: np.ndarray, cfg, rate_hz: float, bg_rad_s: np.ndarray, ends: np.ndarray | None = None):
    """The network's measurements of a recording's arrays at ``ends`` (default every ``update_every`` samples):
    ``(ends (E,), y_l (E, 3), noise (E, 3), R_il (E, 3, 3))`` (``adapter.velocity_measurements`` on the gyro less
    ``bg_rad_s``)."""
    return adapter.velocity_measurements(gyro_rad_s - bg_rad_s, acc_m_s2, gravity_i, cfg, rate_hz=rate_hz, ends=ends)


def direction_half_width(adapter, ends: np.ndarray | None, cfg, rate_hz: float) -> int:
    """``cfg.direction_window_s`` in updates (:func:`~pdr_core.model.direction.half_width_updates`; 0: off)."""
    return half_width_updates(cfg.direction_window_s, update_interval_s(adapter, ends, rate_hz))


def steady_directions(adapter, ends: np.ndarray, y_l: np.ndarray, R_il: np.ndarray, cfg, rate_hz: float, n_samples: int | None = None) -> np.ndarray:
    """The network's velocities with their directions held steady relative to the phone over
    ``cfg.direction_window_s``, the phone's top edge added where it is held in front (``cfg.flat_forward_weight``,
    :func:`~pdr_core.model.direction.smooth_directions`); the updates at or past
    ``n_samples`` (padding) neither move nor take part in a mean. A new array."""
    m = len(ends) if n_samples is None else int(np.searchsorted(ends, n_samples))
    k = direction_half_width(adapter, ends, cfg, rate_hz)
    return np.concatenate([smooth_directions(y_l[:m], R_il[:m], k, cfg.flat_forward_weight), np.array(y_l[m:], dtype=float)])


def recording_updates(
    adapter,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    gravity_i: np.ndarray,
    cfg,
    rate_hz: float,
    bg_rad_s: np.ndarray,
    ends: np.ndarray | None = None,
    q_device_wxyz: np.ndarray | None = None,
    heading: bool = False,
    n_e: int = 0,
    history: SpeedHistory | None = None,
    network: tuple | None = None,
    n_samples: int | None = None,
    compass: tuple | None = None,
) -> tuple[np.ndarray, RecordingUpdates]:
    """The measurements of one recording (arrays (N, 3) from the run's first sample) at ``ends`` (default every
    ``update_every`` samples), and the ends. ``bg_rad_s``: the gyro bias the run starts with (taken out of the
    network's windows and the disturbance test). ``heading``: fuse the phone's heading (:func:`uses_heading`), every
    ``yaw_aid_every``-th update (``n_e``: the number of the first of ``ends`` among the run's, for a piece).
    ``history``: the consistency test's, for a piece after the first. ``network``: the network's measurements
    (:func:`network_measurements`, directions held steady), where already computed; else they are computed here, the
    directions held steady over these arrays (``n_samples``: the recording's own samples, the rest padding that no
    mean reaches). ``compass``: ``(turn (E,) rad, passed (E,) bool)``, the phone's heading held steady against its
    gyro (:func:`compass_turn_rad`) and the disturbance test at every update, where the look-ahead computed them
    (``cfg.yaw_aid_window_s``); None: the phone's heading as it is."""
    if network is None:
        ends, y, noise, R_il = network_measurements(adapter, gyro_rad_s, acc_m_s2, gravity_i, cfg, rate_hz, bg_rad_s, ends)
        y = steady_directions(adapter, ends, y, R_il, cfg, rate_hz, n_samples)
    else:
        ends, y, noise, R_il = network
    E_ = len(ends)
    steps = step_windows(acc_m_s2, ends, rate_hz, cfg)
    net = np.hypot(y[:, 0], y[:, 1])
    dt_u = update_interval_s(adapter, ends, rate_hz)
    if cfg.speed_source == "fused":
        lost, history = lost_updates(net, steps.speed_m_s, steps.walking, cfg, dt_u, history)
    elif cfg.speed_source == "steps":
        lost = steps.walking.copy()
    else:
        lost = np.zeros(E_, dtype=bool)
    R_dir, psi = walking_frames(y, R_il)
    dir_ok = net >= StepSpeed.MIN_DIRECTION_M_S
    y, noise, R_il = set_speed_aside(y, noise, R_il, lost, cfg.speed_lost_var_m2_s2, (R_dir, psi))
    sched, R_di = device_yaw(q_device_wxyz if heading else None, ends, cfg, n_e)
    if compass is not None and sched.any():
        turn, passed = compass
        R_di = rot_z(np.asarray(turn, dtype=float)) @ R_di
        disturbed = sched & ~np.asarray(passed, dtype=bool)
    else:
        disturbed = sched & heading_disturbed(gyro_rad_s, q_device_wxyz, ends, rate_hz, bg_rad_s, cfg) if sched.any() else np.zeros(E_, dtype=bool)
    yaw_at = sched & ~disturbed
    return ends, RecordingUpdates(y, noise, R_il, steps, lost, net, yaw_at, disturbed, R_di, history or SpeedHistory(), R_dir, dir_ok)


def velocity_model(ends: np.ndarray, recs: list[RecordingUpdates], yaw0_rad: np.ndarray, valid: np.ndarray, n_samples: int, cfg, heading: np.ndarray, noise_ends: np.ndarray | None = None, yaw_gated_run: np.ndarray | None = None) -> tuple[LearnedVelocity, np.ndarray]:
    """The :class:`LearnedVelocity` of B recordings run together (their updates at the same ``ends``) with its aids,
    and the per-sample variances (B, n_samples, 3). ``valid`` (B, E): the updates inside each recording (not its
    padding); ``yaw0_rad`` (B,) the heading aid's measured value; ``heading`` (B,) bool: which fuse the heading;
    ``noise_ends``: the rows of the variances' array that the updates fall on (default ``ends``; a piece's own);
    ``yaw_gated_run``: the heading gate's recovery count (:attr:`DeviceYaw.gated_run`) the previous piece left."""
    y = np.stack([r.y_l for r in recs])
    noise_e = np.stack([r.noise for r in recs])
    R_il = np.stack([r.R_il for r in recs])
    aids = []
    if np.any(heading):
        at = np.stack([r.yaw_at for r in recs]) & valid & np.asarray(heading)[:, None]
        aids.append(DeviceYaw.from_config(at, np.stack([r.R_di for r in recs]), np.asarray(yaw0_rad, dtype=float), cfg, np.stack([r.yaw_disturbed for r in recs]) & valid, yaw_gated_run))
    if cfg.speed_source != "network":
        st = [r.steps for r in recs]
        aids.append(StepSpeed(
            np.stack([s.speed_m_s for s in st]), np.stack([s.std_m_s for s in st]), np.stack([s.walking for s in st]) & valid,
            np.stack([s.still for s in st]) & valid, cfg.step_gate_sigmas, np.stack([r.R_dir for r in recs]), np.stack([r.dir_ok for r in recs]),
        ))
    return LearnedVelocity(ends, y, R_il, aids), dense_noise(n_samples, ends if noise_ends is None else noise_ends, noise_e, cfg.N0)


# --- what a run reports of its measurements, and its verdict ------------------------------------------------------

# the verdict's thresholds
WALKING_MIN_FRACTION = 0.1  # of the run's updates with a walking rhythm, in a run of at least VERDICT_MIN_S
VERDICT_MIN_S = 20.0
LOST_MAX_FRACTION = 0.3  # of the walking updates where the network's speed was set aside
# of the scheduled heading updates refused (disturbance) or gated: an undisturbed phone's own orientation turns away
# from its gyro by more than the disturbance test's 8 deg per 2 s in about a quarter of the windows (Inria's
# recordings without a disturbance 26%, with one 40%; the museum 25%; docs/results.md, "The verdict's heading rule"),
# so only a run that took almost none of it is suspect
HEADING_MAX_REJECTED = 0.8
CLIPPED_MAX_FRACTION = 0.005  # of the samples at the accelerometer's range (/imu/acc_clipped, or the importers' test)
VEHICLE_SPEED_M_S = 2.5  # a median speed above this is no walk


class FusionCounts:
    """The counts a run adds up over its updates (whole or piece by piece) and reports (:meth:`summary`)."""

    KEYS = ("updates", "walking", "still", "lost", "steps", "yaw_scheduled", "yaw_disturbed", "yaw_used", "yaw_gated", "step_used", "step_gated", "samples", "clipped")
    # the estimate's horizontal speed at the updates, kept for the verdict's median

    def __init__(self, reference: str, heading: bool, speed_source: str, update_dt_s: float) -> None:
        self.reference, self.heading, self.speed_source, self.update_dt_s = reference, bool(heading), speed_source, float(update_dt_s)
        self.n = dict.fromkeys(self.KEYS, 0.0)
        self.cadence: list[np.ndarray] = []
        self.speeds: list[np.ndarray] = []

    def add_updates(self, rec: RecordingUpdates, valid: np.ndarray) -> None:
        v = np.asarray(valid, dtype=bool)
        self.add_steps(rec.steps, v)
        self.n["lost"] += int((rec.lost & v & rec.steps.walking).sum())
        self.n["yaw_scheduled"] += int(((rec.yaw_at | rec.yaw_disturbed) & v).sum())
        self.n["yaw_disturbed"] += int((rec.yaw_disturbed & v).sum())

    def add_steps(self, st: StepWindows, valid: np.ndarray) -> None:
        """The step measurement at the ``valid`` updates: walking, standing, the steps and their cadence."""
        v = np.asarray(valid, dtype=bool)
        self.n["updates"] += int(v.sum())
        self.n["walking"] += int((st.walking & v).sum())
        self.n["still"] += int((st.still & v).sum())
        self.n["steps"] += float(np.nansum(np.where(st.walking & v, st.cadence_hz, 0.0)) * self.update_dt_s)
        self.cadence.append(st.cadence_hz[st.walking & v])

    def add_aids(self, model: LearnedVelocity, b: int) -> None:
        for aid in model.aids:
            if isinstance(aid, DeviceYaw):
                self.n["yaw_used"] += int(aid.n_used[b].sum())
                self.n["yaw_gated"] += int(aid.n_gated[b].sum())
            elif isinstance(aid, StepSpeed):
                self.n["step_used"] += int(aid.n_used[b].sum())
                self.n["step_gated"] += int(aid.n_gated[b].sum())

    def add_samples(self, n_samples: int, n_clipped: int) -> None:
        """Samples of the run, and those at the accelerometer's range."""
        self.n["samples"] += int(n_samples)
        self.n["clipped"] += int(n_clipped)

    def add_speeds(self, v_w: np.ndarray) -> None:
        """The estimate's velocity (K, 3) at the run's updates."""
        self.speeds.append(np.hypot(v_w[:, 0], v_w[:, 1]))

    def summary(self) -> dict:
        """The run's figures (plain numbers and strings, for the result file and the printout)."""
        n = self.n
        cad = np.concatenate(self.cadence) if self.cadence else np.zeros(0)
        sp = np.concatenate(self.speeds) if self.speeds else np.zeros(0)
        frac = lambda a, b: float(a / b) if b else float("nan")  # noqa: E731
        return {
            "heading_reference": self.reference,
            "heading_fused": self.heading,
            "speed_source": self.speed_source,
            "steps": int(round(n["steps"])),
            "cadence_hz": float(np.median(cad)) if len(cad) else float("nan"),
            "walking_fraction": frac(n["walking"], n["updates"]),
            "still_fraction": frac(n["still"], n["updates"]),
            "network_set_aside_fraction": frac(n["lost"], n["walking"]),
            "heading_updates": int(n["yaw_scheduled"]),
            "heading_used_fraction": frac(n["yaw_used"], n["yaw_scheduled"]),
            "heading_disturbed_fraction": frac(n["yaw_disturbed"], n["yaw_scheduled"]),
            "heading_gated_fraction": frac(n["yaw_gated"], n["yaw_scheduled"]),
            "step_rows_used": int(n["step_used"]),
            "step_rows_gated": int(n["step_gated"]),
            "clipped_fraction": frac(n["clipped"], n["samples"]),
            "duration_s": float(n["updates"] * self.update_dt_s),
            "median_speed_m_s": float(np.nanmedian(sp)) if np.any(np.isfinite(sp)) else float("nan"),
            # the estimate's horizontal speed integrated over the updates: the distance the run says was covered
            "distance_m": float(np.nansum(sp) * self.update_dt_s),
            "mean_speed_m_s": frac(float(np.nansum(sp)), np.isfinite(sp).sum()),
        }


def describe(summary: dict, quality: str, reasons: list[str]) -> list[tuple[str, str]]:
    """What a person asks first about a run, as ``(label, text)`` pairs, from its :meth:`FusionCounts.summary` and
    verdict: the verdict, distance and duration, steps and cadence, where the heading came from, the speed's source."""
    pct = lambda x: "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.0f}%"  # noqa: E731
    num = lambda x, f: "n/a" if x is None or not np.isfinite(x) else format(x, f)  # noqa: E731
    out = [("verdict", quality + (f" ({'; '.join(reasons)})" if quality != "ok" and reasons else ""))]
    if not summary:
        return out
    out.append(("walked", f"{num(summary.get('distance_m'), '.0f')} m in {num(summary.get('duration_s'), '.1f')} s, mean speed {num(summary.get('mean_speed_m_s'), '.2f')} m/s"))
    cad = summary.get("cadence_hz")
    out.append(("steps", ("n/a (no /imu/acc)" if summary.get("steps", 0) is None else f"{summary.get('steps', 0)}") + (f" at {cad:.2f} steps/s" if cad is not None and np.isfinite(cad) else "") + f", walking in {pct(summary.get('walking_fraction'))} of the run"))
    if summary.get("heading_fused"):
        out.append(("heading", f"from the phone ({summary['heading_reference']}): {pct(summary.get('heading_used_fraction'))} of its updates used, {pct(summary.get('heading_disturbed_fraction'))} refused as disturbed, {pct(summary.get('heading_gated_fraction'))} gated"))
    else:
        out.append(("heading", f"from the gyro (the phone's orientation: {summary.get('heading_reference', 'none')})"))
    speed = str(summary.get("speed_source"))
    if speed == "fused":
        speed += f" (network and steps), the network's set aside over {pct(summary.get('network_set_aside_fraction'))} of the walk"
    out.append(("speed", speed))
    return out


def verdict(summary: dict, status: str = "ok") -> tuple[str, list[str]]:
    """The run's quality, ``("ok" | "suspect", reasons)``, from its :meth:`FusionCounts.summary` and its status."""
    reasons = []
    median_speed_m_s = summary.get("median_speed_m_s", float("nan"))
    if status != "ok":
        reasons.append(f"the filter stopped ({status})")
    if summary.get("duration_s", 0.0) >= VERDICT_MIN_S and not (summary.get("walking_fraction", 0.0) >= WALKING_MIN_FRACTION):
        reasons.append(f"no walking cadence: the accelerometer shows steps in {100 * summary.get('walking_fraction', 0.0):.0f}% of the run (a vehicle, a lift, a phone put down or a carry without steps)")
    if median_speed_m_s > VEHICLE_SPEED_M_S:
        reasons.append(f"the speed of a vehicle: median {median_speed_m_s:.1f} m/s")
    lost = summary.get("network_set_aside_fraction", float("nan"))
    if summary.get("speed_source") == "fused" and lost > LOST_MAX_FRACTION:
        reasons.append(f"the speed sources disagree: the network's speed was set aside for the steps' over {100 * lost:.0f}% of the walk (a phone or carry it never saw)")
    if summary.get("heading_fused") and summary.get("heading_updates", 0) >= 10:
        rej = summary["heading_disturbed_fraction"] + summary["heading_gated_fraction"]
        if rej > HEADING_MAX_REJECTED:
            reasons.append(f"the phone's heading was mostly rejected ({100 * rej:.0f}% of its updates: magnetic disturbance or disagreement with the gyro)")
    if summary.get("clipped_fraction", 0.0) > CLIPPED_MAX_FRACTION:
        reasons.append(f"the accelerometer clipped in {100 * summary['clipped_fraction']:.1f}% of the samples (its range is too small for this motion)")
    return ("suspect" if reasons else "ok"), reasons
