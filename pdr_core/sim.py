"""Synthetic walks with an exact reference: a walker, a phone placement and a phone-grade IMU.

How the truth is made consistent with the filter (``docs/method.md``, "Propagation")
-----------------------------------------------------------------------------------
The walker and the phone are first described by smooth functions of time (heading, speed, gait,
placement oscillation, lever arm), sampled on the IMU clock ``t_n = n / rate``. The discrete truth is
then *defined* by the filter's own recursions, with inputs chosen from the samples:

- ``gyro_n = log(R_n^T R_{n+1}) / dt`` from the sampled world-from-phone orientation, so that
  ``R_{n+1} = R_n exp(gyro_n dt)`` holds to rounding error;
- the phone velocity ``v_n`` is the sampled path velocity plus the forward difference of the sampled
  offsets (gait and lever arm), and ``acc_lin_n = R_n^T (v_{n+1} - v_n) / dt``, so that
  ``v_{n+1} = v_n + R_n acc_lin_n dt`` holds to rounding error;
- the position is the recursion itself, ``p_{n+1} = p_n + v_n dt`` (a cumulative sum). Because the
  offset part of ``v_n`` is a forward difference, ``p_n`` equals the path point plus the sampled offsets.

Integrating the error-free IMU with those recursions from the true initial state therefore reproduces
the reference to about 1e-12 over a two-minute walk. The raw accelerometer is
``acc_n = acc_lin_n + R_n^T [0, 0, g]`` (specific force: +g along the phone's up axis at rest).

Sensor errors are added afterwards, from ``np.random.default_rng(seed)``: white noise, biases with a
random initial value and a random walk (``omega = omega_true + b_omega + w_omega``, likewise for the
accelerometer, the same error on ``acc_m_s2`` and ``acc_lin_m_s2``), and an error of the phone's own
orientation ``q_device`` (a small slowly varying tilt and a drifting yaw). The walk itself (turn angles
and times, stop times) comes from ``path_seed`` (default: derived from ``seed``), so a fixed
``path_seed`` with several ``seed`` values gives one walk seen by independent IMUs.

Frames: W world (z up), B body (x along the horizontal walking direction, z up), I the phone's IMU
(Android axes: x right, y up along the screen, z out of the screen). Internally the placement model
builds the body-from-phone rotation ``R_b<-i`` (``R_wi = R_wb R_b<-i``); :class:`SimTruth` reports the
misalignment in the filter's convention, ``R_bi = R_b<-i^T`` so that ``R_wb = R_wi R_bi``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pdr_core.config import DEFAULT_RATE_HZ, FilterConfig
from pdr_core.filter.lie import rot_to_quat, so3_exp, so3_log
from pdr_core.io.sequence import Reference, Sequence, validate

PLACEMENTS = ("hand", "texting", "swinging", "pocket", "phoning")


@dataclass(frozen=True)
class SimConfig:
    """Parameters of a simulated walk. Angles in the names' units; noise densities are one-sided PSD roots."""

    duration_s: float = 120.0
    rate_hz: float = DEFAULT_RATE_HZ
    placement: str = "hand"  # one of PLACEMENTS
    # --- walker: speed and path --------------------------------------------------------------------
    speed_m_s: float = 1.3  # mean walking speed while walking (stops and ramps excluded)
    speed_variation: float = 0.05  # relative amplitude of a slow variation of the walking speed
    accel_time_s: float = 1.5  # duration of a smooth start from rest (and of a smooth stop)
    rest_start_s: float = 2.0  # at rest at the start of the walk
    rest_end_s: float = 2.0  # at rest at the end of the walk
    n_stops: int = 1  # stops in the middle of the walk
    stop_duration_s: float = 4.0  # time standing still at each stop
    n_turns: int = 6  # turns in the path
    turn_min_deg: float = 30.0  # turn angles are drawn uniformly in [min, max], left or right
    turn_max_deg: float = 180.0
    turn_rate_deg_s: float = 60.0  # heading rate during the constant-curvature part of a turn
    turn_ramp_s: float = 0.6  # smooth transition into and out of a turn
    # --- gait ----------------------------------------------------------------------------------------
    step_freq_hz: float = 1.8  # steps per second (the stride, one step of each foot, is half of it)
    bounce_m: float = 0.025  # vertical bounce amplitude of the walker (half peak to peak), m
    surge_m_s: float = 0.10  # forward surge amplitude of the speed at the step frequency, m/s
    sway_m: float = 0.02  # lateral sway amplitude at the stride frequency, m
    # --- IMU error model (phone grade) ---------------------------------------------------------------
    # Effective values for a phone carried while walking: the white noise densities are far above a still
    # phone's (about 4e-5 rad/s/sqrt(Hz) and 1e-3 m/s^2/sqrt(Hz) in the Nexus 5 calibration logs of the
    # development recordings) and of the order of the filter's Q; set them lower for a quiet sensor.
    gyro_noise_rad_s_rthz: float = 0.005  # gyro white noise density, rad/s/sqrt(Hz)
    gyro_bias_init_rad_s: float = 0.002  # std of the initial gyro bias, per axis, rad/s
    gyro_bias_walk_rad_s2_rthz: float = 2e-5  # gyro bias random walk density, rad/s^2/sqrt(Hz) (rad/s per sqrt(s))
    acc_noise_m_s2_rthz: float = 0.01  # accelerometer white noise density, m/s^2/sqrt(Hz)
    acc_bias_init_m_s2: float = 0.05  # std of the initial accelerometer bias, per axis, m/s^2
    acc_bias_walk_m_s3_rthz: float = 2e-4  # accelerometer bias random walk density, m/s^3/sqrt(Hz)
    # --- error of the phone's own orientation (q_device) --------------------------------------------
    device_tilt_error_rad: float = 0.01  # std of a slowly varying tilt error (about world x and y), rad
    device_yaw_error_rad: float = 0.05  # std of the initial yaw error, rad
    device_yaw_drift_rad_s: float = 2e-4  # std of the constant yaw drift rate, rad/s
    # --- randomness ------------------------------------------------------------------------------------
    seed: int = 0  # sensor errors (and the walk, unless path_seed is given)
    path_seed: int | None = None  # turn angles and times, stop times; None: derived from seed
    noise: bool = True  # False: error-free IMU and phone orientation

    def __post_init__(self) -> None:
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, not {self.placement!r}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("placement", "noise", "path_seed", "seed"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, not {v!r}")
            if v < 0:
                raise ValueError(f"{f.name} must not be negative")
        for name in ("duration_s", "rate_hz", "speed_m_s", "accel_time_s", "step_freq_hz", "turn_rate_deg_s", "turn_ramp_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        for name in ("n_stops", "n_turns"):
            if not isinstance(getattr(self, name), int) or isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a whole number")
        if not self.turn_min_deg <= self.turn_max_deg <= 360.0:
            raise ValueError("turn angles need turn_min_deg <= turn_max_deg <= 360")
        if self.speed_variation >= 1.0 or self.surge_m_s >= self.speed_m_s * (1.0 - self.speed_variation):
            raise ValueError("speed_m_s * (1 - speed_variation) must exceed surge_m_s (the walker never walks backwards)")
        if self.duration_s * self.rate_hz < 2:
            raise ValueError("the walk must hold at least 2 samples")
        if self.walking_time_s() < self.required_time_s():
            raise ValueError(
                f"duration_s {self.duration_s:g} is too short for {self.n_turns} turn(s) and {self.n_stops} stop(s): "
                f"at least {self.required_time_s() + self.duration_s - self.walking_time_s():.1f} s are needed"
            )

    def walking_time_s(self) -> float:
        """Time available between the end of the first start and the beginning of the final stop, s."""
        return self.duration_s - self.rest_start_s - self.rest_end_s - 2.0 * self.accel_time_s

    def required_time_s(self) -> float:
        """Time that the stops and the longest possible turns need, with a 1 s gap around each, s."""
        turn_s = self.turn_max_deg / self.turn_rate_deg_s + self.turn_ramp_s
        stop_s = self.stop_duration_s + 2.0 * self.accel_time_s
        return self.n_turns * turn_s + self.n_stops * stop_s + (self.n_turns + self.n_stops + 1) * _MIN_GAP_S

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_MIN_GAP_S = 1.0  # shortest straight walk between two events (turns, stops)


@dataclass
class SimTruth:
    """The exact discrete truth of a simulated walk, per IMU sample (N samples).

    World frame W, z up; body frame B with x along the horizontal walking direction; ``R_wb = R_wi R_bi`` (the filter's
    convention, ``docs/method.md``).
    """

    t_s: np.ndarray  # (N,) s
    p_w: np.ndarray  # (N, 3) phone position, m (equals gt.p_m)
    v_w: np.ndarray  # (N, 3) phone velocity, m/s
    R_wi: np.ndarray  # (N, 3, 3) world-from-phone
    R_wb: np.ndarray  # (N, 3, 3) world-from-body (a rotation about z by the heading)
    R_bi: np.ndarray  # (N, 3, 3) misalignment in the filter's convention: world-from-body = R_wi @ R_bi
    p_body_w: np.ndarray  # (N, 3) walker position (path point plus gait bounce and sway), m
    v_body_w: np.ndarray  # (N, 3) walker velocity, m/s
    gyro_bias_rad_s: np.ndarray  # (N, 3) true gyro bias, phone frame
    acc_bias_m_s2: np.ndarray  # (N, 3) true accelerometer bias, phone frame
    gyro_true_rad_s: np.ndarray  # (N, 3) error-free gyro
    acc_lin_true_m_s2: np.ndarray  # (N, 3) error-free gravity-free acceleration
    R_device_wi: np.ndarray  # (N, 3, 3) the phone's own orientation estimate (q_device as matrices)
    gait_level: np.ndarray  # (N,) 0 standing still, 1 walking at full pace, in between while starting/stopping

    @property
    def walking(self) -> np.ndarray:
        """(N,) bool: walking at full pace."""
        return self.gait_level >= 1.0

    @property
    def stopped(self) -> np.ndarray:
        """(N,) bool: standing still."""
        return self.gait_level <= 0.0


# --- placements -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Placement:
    """Phone carried relative to the body: fixed rotation, a pivot and an arm, oscillation amplitudes.

    The oscillation is a rotation vector in body axes, ``osc_b(t) = level(t) * sum_k A_k sin(phase_k)``
    (stride and step harmonics); it turns both the phone and its arm about the pivot:
    ``R_bi = exp(osc_b) R_bi0`` and ``lever_b = pivot_b + exp(osc_b) arm_b``. Equivalently, in the
    phone's axes, ``R_bi = R_bi0 exp(R_bi0^T osc_b)``.
    """

    R_bi0: np.ndarray  # (3, 3) body-from-phone at rest
    pivot_b_m: tuple[float, float, float]  # pivot (elbow, shoulder, hip, neck) from the walker's point, m
    arm_b_m: tuple[float, float, float]  # phone from the pivot at rest, body axes, m
    stride_amp_rad: tuple[float, float, float]  # roll, pitch, yaw amplitudes at the stride frequency
    stride_phase_rad: tuple[float, float, float]
    step_amp_rad: tuple[float, float, float]  # roll, pitch, yaw amplitudes at the step frequency
    step_phase_rad: tuple[float, float, float]


def _rot(axis: str, deg: float) -> np.ndarray:
    v = {"x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0], "z": [0.0, 0.0, 1.0]}[axis]
    return so3_exp(np.radians(deg) * np.asarray(v))


def _placement(name: str) -> _Placement:
    # phone axes as columns in body axes
    flat_top_forward = _rot("z", -90.0)  # screen up, top of the phone forward
    side_top_forward = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # screen facing right
    vertical_top_down = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # screen facing forward
    at_right_ear = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])  # screen facing the head
    if name == "hand":  # held in front at waist height, nearly flat
        return _Placement(flat_top_forward @ _rot("x", 20.0), (0.05, -0.15, 0.25), (0.25, 0.05, 0.0),
                          (0.04, 0.04, 0.05), (1.6, 0.0, 0.7), (0.015, 0.03, 0.015), (0.0, 0.5, 1.0))
    if name == "texting":  # held in front of the chest, screen towards the face
        return _Placement(flat_top_forward @ _rot("x", 40.0), (0.0, -0.1, 0.35), (0.3, 0.1, 0.05),
                          (0.05, 0.03, 0.06), (1.6, 0.0, 0.7), (0.02, 0.03, 0.02), (0.0, 0.5, 1.0))
    if name == "swinging":  # in the right hand, arm swinging as a pendulum from the shoulder
        return _Placement(side_top_forward, (0.0, -0.2, 0.45), (0.0, 0.0, -0.65),
                          (0.04, 0.55, 0.06), (1.57, 0.0, 1.57), (0.01, 0.03, 0.01), (0.0, 0.3, 0.0))
    if name == "pocket":  # front right trouser pocket: follows the thigh
        return _Placement(vertical_top_down, (0.0, -0.1, 0.0), (0.06, 0.0, -0.2),
                          (0.04, 0.35, 0.08), (1.57, 0.0, 1.57), (0.02, 0.03, 0.02), (0.0, 0.4, 0.0))
    if name == "phoning":  # at the right ear, the phone along the jaw
        return _Placement(_rot("y", -40.0) @ at_right_ear, (0.0, 0.0, 0.55), (0.05, -0.08, 0.1),
                          (0.05, 0.03, 0.06), (1.6, 0.0, 0.7), (0.02, 0.03, 0.02), (0.0, 0.5, 1.0))
    raise ValueError(f"unknown placement {name!r}")


# --- smooth building blocks ---------------------------------------------------------------------------


def _ramp(u: np.ndarray) -> np.ndarray:
    """C2 smooth step: 0 for u <= 0, 1 for u >= 1, ``6u^5 - 15u^4 + 10u^3`` between."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _ramp_integral(u: np.ndarray) -> np.ndarray:
    """Integral of :func:`_ramp` from 0 to u: 0 for u <= 0, ``u - 1/2`` for u >= 1."""
    uc = np.clip(u, 0.0, 1.0)
    inside = uc**4 * (2.5 + uc * (-3.0 + uc))
    return np.where(u > 1.0, u - 0.5, inside)


def _slow_signal(rng: np.random.Generator, t: np.ndarray, std: float, f_lo_hz: float, f_hi_hz: float, k: int = 4) -> np.ndarray:
    """A smooth random signal (sum of ``k`` sinusoids of random frequency and phase) of given std, (N,)."""
    f = rng.uniform(f_lo_hz, f_hi_hz, k)
    ph = rng.uniform(0.0, 2.0 * np.pi, k)
    return std * math.sqrt(2.0 / k) * np.sin(2.0 * np.pi * t[:, None] * f + ph).sum(axis=1)


@dataclass(frozen=True)
class _Plan:
    heading0_rad: float
    turns: tuple[tuple[float, float, float], ...]  # (start s, signed rate rad/s, plateau duration s)
    stops: tuple[float, ...]  # start of the deceleration, s
    speed_phase_rad: tuple[float, float]


def _plan_walk(cfg: SimConfig, rng: np.random.Generator) -> _Plan:
    """Draw the order and times of turns and stops, and the turn angles."""
    rate = np.radians(cfg.turn_rate_deg_s)
    angles = np.radians(rng.uniform(cfg.turn_min_deg, cfg.turn_max_deg, cfg.n_turns)) * rng.choice([-1.0, 1.0], cfg.n_turns)
    kinds = rng.permutation(np.array([0] * cfg.n_turns + [1] * cfg.n_stops, dtype=int))
    turn_s = np.abs(angles) / rate + cfg.turn_ramp_s
    stop_s = cfg.stop_duration_s + 2.0 * cfg.accel_time_s
    busy = float(turn_s.sum()) + cfg.n_stops * stop_s + (len(kinds) + 1) * _MIN_GAP_S
    gaps = _MIN_GAP_S + (cfg.walking_time_s() - busy) * rng.dirichlet(np.ones(len(kinds) + 1))
    t = cfg.rest_start_s + cfg.accel_time_s + gaps[0]
    turns, stops, i_turn = [], [], 0
    for j, kind in enumerate(kinds):
        if kind == 0:
            a = angles[i_turn]
            turns.append((t, float(np.sign(a) * rate), float(abs(a) / rate)))
            t += turn_s[i_turn]
            i_turn += 1
        else:
            stops.append(t)
            t += stop_s
        t += gaps[j + 1]
    return _Plan(float(rng.uniform(-np.pi, np.pi)), tuple(turns), tuple(stops), tuple(rng.uniform(0, 2 * np.pi, 2)))


def _gait_level(t: np.ndarray, cfg: SimConfig, plan: _Plan) -> np.ndarray:
    """0 at rest, 1 at full pace, smooth (C2) starts and stops, (N,)."""
    a = cfg.accel_time_s
    level = _ramp((t - cfg.rest_start_s) / a) * (1.0 - _ramp((t - (cfg.duration_s - cfg.rest_end_s - a)) / a))
    for ts in plan.stops:  # the factor is 1 outside [ts, ts + 2a + hold]: evaluate it on that window only
        w = slice(*np.searchsorted(t, [ts, ts + 2.0 * a + cfg.stop_duration_s]))
        level[w] *= 1.0 - _ramp((t[w] - ts) / a) + _ramp((t[w] - ts - a - cfg.stop_duration_s) / a)
    return level


def _heading(t: np.ndarray, cfg: SimConfig, plan: _Plan) -> np.ndarray:
    """Heading (rad, from world x towards y): constant turn rate in each turn, C2 transitions, (N,)."""
    tr = cfg.turn_ramp_s
    done = np.zeros_like(t)  # heading change of the turns already completed, as steps
    during = np.zeros_like(t)  # heading change within the turn in progress
    for t0, rate, dur in plan.turns:
        i0, i1 = np.searchsorted(t, [t0, t0 + dur + tr])
        w = t[i0:i1]
        during[i0:i1] += rate * tr * (_ramp_integral((w - t0) / tr) - _ramp_integral((w - t0 - dur) / tr))
        if i1 < len(t):
            done[i1] += rate * dur
    return plan.heading0_rad + np.cumsum(done) + during


def _rz(psi: np.ndarray) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros(psi.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _continuous_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> quaternions (N, 4) w x y z with no sign jumps between samples."""
    q = rot_to_quat(R)
    flip = np.sum(q[1:] * q[:-1], axis=1) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


# --- the simulation ---------------------------------------------------------------------------------------


def simulate_walk(cfg: SimConfig | None = None) -> tuple[Sequence, SimTruth]:
    """Simulate a walk with a phone: a validated :class:`Sequence` and its exact :class:`SimTruth`.

    Parameters
    ----------
    cfg : SimConfig, optional
        Parameters (defaults: two minutes in the hand at 200 Hz).

    Returns
    -------
    seq : Sequence
        ``t_s`` (N,) uniform from 0; ``gyro_rad_s``, ``acc_lin_m_s2``, ``acc_m_s2`` (N, 3) in the phone
        frame; ``q_device_wxyz`` (N, 4); ``gt`` at the IMU rate, valid everywhere.
    truth : SimTruth
        Per-sample truth; integrating the error-free IMU with the filter's recursions reproduces it.
    """
    cfg = SimConfig() if cfg is None else cfg
    n = int(round(cfg.duration_s * cfg.rate_hz))
    dt = 1.0 / cfg.rate_hz
    # two extra samples: gyro_n needs R_{n+1}, acc_n needs v_{n+1}, which needs the offsets at n + 2
    t = np.arange(n + 2) / cfg.rate_hz
    path_rng = np.random.default_rng([cfg.seed if cfg.path_seed is None else cfg.path_seed, 1])
    plan = _plan_walk(cfg, path_rng)

    # 1. smooth functions of time, sampled
    level = _gait_level(t, cfg, plan)
    psi = _heading(t, cfg, plan)
    step = 2.0 * np.pi * cfg.step_freq_hz * t  # step phase; the stride phase is step / 2
    wander = 0.6 * np.sin(2.0 * np.pi * t / 31.0 + plan.speed_phase_rad[0]) + 0.4 * np.sin(2.0 * np.pi * t / 53.0 + plan.speed_phase_rad[1])
    speed = level * (cfg.speed_m_s * (1.0 + cfg.speed_variation * wander) + cfg.surge_m_s * np.cos(step))
    R_wb = _rz(psi)
    u_w = speed[:, None] * np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)  # path velocity
    gait_b = np.stack([np.zeros_like(t), cfg.sway_m * level * np.sin(0.5 * step), cfg.bounce_m * level * np.sin(step)], axis=1)
    pl = _placement(cfg.placement)
    osc_b = level[:, None] * (
        np.asarray(pl.stride_amp_rad) * np.sin(0.5 * step[:, None] + np.asarray(pl.stride_phase_rad))
        + np.asarray(pl.step_amp_rad) * np.sin(step[:, None] + np.asarray(pl.step_phase_rad))
    )
    E = so3_exp(osc_b)
    R_bi = E @ pl.R_bi0
    lever_b = np.asarray(pl.pivot_b_m) + E @ np.asarray(pl.arm_b_m)
    gait_w = np.einsum("nij,nj->ni", R_wb, gait_b)
    offset_w = gait_w + np.einsum("nij,nj->ni", R_wb, lever_b)  # phone from the path point
    R_wi = R_wb[: n + 1] @ R_bi[: n + 1]

    # 2. discrete truth through the filter's recursions
    v_all = u_w[: n + 1] + np.diff(offset_w, axis=0) / dt  # (N+1, 3)
    v_body = u_w[:n] + np.diff(gait_w[: n + 1], axis=0) / dt
    gyro_true = so3_log(np.swapaxes(R_wi[:n], 1, 2) @ R_wi[1:]) / dt
    acc_lin_true = np.einsum("nji,nj->ni", R_wi[:n], np.diff(v_all, axis=0)) / dt
    v_w = v_all[:n]
    p_w = np.cumsum(np.vstack([offset_w[:1], v_w[:-1] * dt]), axis=0)
    p_body = np.cumsum(np.vstack([gait_w[:1], v_body[:-1] * dt]), axis=0)
    R_wi = R_wi[:n]
    t_s = t[:n]

    # 3. sensor errors
    bg = np.zeros((n, 3))
    ba = np.zeros((n, 3))
    gyro, acc_lin, R_dev = gyro_true.copy(), acc_lin_true.copy(), R_wi.copy()
    if cfg.noise:
        rng = np.random.default_rng(cfg.seed)
        sq = math.sqrt(dt)
        bg = rng.normal(0.0, cfg.gyro_bias_init_rad_s, 3) + np.cumsum(
            np.vstack([np.zeros(3), rng.normal(0.0, cfg.gyro_bias_walk_rad_s2_rthz * sq, (n - 1, 3))]), axis=0)
        ba = rng.normal(0.0, cfg.acc_bias_init_m_s2, 3) + np.cumsum(
            np.vstack([np.zeros(3), rng.normal(0.0, cfg.acc_bias_walk_m_s3_rthz * sq, (n - 1, 3))]), axis=0)
        gyro = gyro_true + bg + rng.normal(0.0, cfg.gyro_noise_rad_s_rthz / sq, (n, 3))
        acc_lin = acc_lin_true + ba + rng.normal(0.0, cfg.acc_noise_m_s2_rthz / sq, (n, 3))
        tilt_w = np.stack([_slow_signal(rng, t_s, cfg.device_tilt_error_rad, 0.005, 0.05) for _ in range(2)] + [np.zeros(n)], axis=1)
        yaw_err = (rng.normal(0.0, cfg.device_yaw_error_rad) + rng.normal(0.0, cfg.device_yaw_drift_rad_s) * t_s
                   + _slow_signal(rng, t_s, cfg.device_tilt_error_rad, 0.002, 0.02))
        R_dev = _rz(yaw_err) @ so3_exp(tilt_w) @ R_wi
    acc = acc_lin + FilterConfig().gravity_m_s2 * R_wi[:, 2, :]  # R^T [0, 0, g] is g times the third row of R

    attrs = {
        "source_format": "sim",
        "device": "simulated phone",
        "placement": cfg.placement,
        "motion": "walking",
        "acc_lin_source": "simulated",
        "gt_time_offset_s": 0.0,
        "rate_hz": float(cfg.rate_hz),
        "original_files": [],
        "sim_config": cfg.to_dict(),
    }
    gt = Reference(t_s.copy(), p_w.copy(), _continuous_quat(R_wi), np.ones(n, dtype=bool))
    seq = Sequence(t_s, gyro, acc_lin, acc, _continuous_quat(R_dev), gt, attrs, name=f"sim-{cfg.placement}-seed{cfg.seed}")
    truth = SimTruth(t_s.copy(), p_w, v_w, R_wi, R_wb[:n], np.swapaxes(R_bi[:n], 1, 2), p_body, v_body, bg, ba, gyro_true, acc_lin_true, R_dev, level[:n])
    return validate(seq), truth
