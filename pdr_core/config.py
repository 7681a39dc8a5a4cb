"""One frozen configuration object for every constant, and the error-state layout.

Defaults are the paper's settings (``docs/method.md``, "Constants"). Variances are stored as the
diagonal entries (sigma^2) of P0, Q and N0. A configuration loads from a TOML file whose keys are
the field names; an unknown key or a value of the wrong shape is an :class:`~pdr_core.errors.InputError`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np

from pdr_core.errors import InputError

GRAVITY_M_S2 = 9.81  # the gravity the importers and the filter take (m/s^2)
DEFAULT_RATE_HZ = 200.0  # the IMU rate of the sequence files the importers write and the filter runs at (Hz)

# --- the 18-dim error state, declared once -------------------------------------------------------
STATE_DIM = 18
NOISE_DIM = 15
MEAS_DIM = 3


class ErrorState:
    """Slices of the 18-dim right-invariant error state (orientation, velocity, position, biases, R_bi)."""

    R = slice(0, 3)  # orientation, world frame (right-invariant)
    V = slice(3, 6)  # velocity, world frame (right-invariant)
    P = slice(6, 9)  # position, world frame (right-invariant)
    BG = slice(9, 12)  # gyro bias, IMU frame (additive)
    BA = slice(12, 15)  # accelerometer bias, IMU frame (additive)
    RBI = slice(15, 18)  # IMU-to-body misalignment, right-multiplicative: R_bi = R_bi_hat exp(xi)


class ProcessNoise:
    """Slices of the 15-dim process noise (blocks of Q and columns of G)."""

    GYRO = slice(0, 3)
    ACC = slice(3, 6)
    BG_WALK = slice(6, 9)
    BA_WALK = slice(9, 12)
    RBI_WALK = slice(12, 15)


# IMU channel order used everywhere (sequence files, the adapter's input, the torch replica).
IMU_CHANNELS = ("gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z")
IMU_UNITS = ("rad/s",) * 3 + ("m/s^2",) * 3

ACC_MODES = ("linear", "raw")
SPEED_SOURCES = ("fused", "network", "steps")
BACKENDS = ("auto", "numpy", "numba")
NETWORK_THREADS = ("auto", "on", "off")  # FilterConfig.network_thread


def _triple(x: Any, name: str) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite number or a list of 3 numbers")
    return tuple(float(v) for v in a)  # type: ignore[return-value]


@dataclass(frozen=True)
class FilterConfig:
    """Every constant of the filter (paper defaults). Variances are sigma^2 values."""

    # P0 diagonal blocks (sigma^2): orientation rad^2, velocity (m/s)^2, position m^2, gyro bias (rad/s)^2,
    # acc bias (m/s^2)^2, misalignment rad^2
    p0_rot_rad2: tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    p0_vel_m2_s2: tuple[float, float, float] = (1e-5, 1e-5, 1e-5)
    # velocity (m/s)^2, world frame (east/north/up), of a start whose velocity is assumed zero rather than taken
    # from a dense reference (--init device, and recordings with a sparse reference): a walk may start in motion
    p0_vel_assumed_m2_s2: tuple[float, float, float] = (1e-5, 1e-5, 1e-5)
    p0_pos_m2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p0_bg_rad2_s2: tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    p0_ba_m2_s4: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    p0_rbi_rad2: tuple[float, float, float] = (1e-5, 1e-5, 1e-5)
    # Q diagonal blocks (continuous-time spectral densities, multiplied by dt in the propagation)
    q_gyro: tuple[float, float, float] = (2e-4, 2e-4, 2e-4)
    q_acc: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    q_bg_walk: tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    q_ba_walk: tuple[float, float, float] = (2e-5, 2e-5, 2e-5)
    q_rbi_walk: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    # N0: pseudo-measurement variances (forward, lateral, up), (m/s)^2
    n0_m2_s2: tuple[float, float, float] = (3.0, 2.0, 0.2)
    # forward speed pseudo-measurement
    speed_window_s: float = 5.0
    speed_cap_m_s: float = 2.0
    # sampling
    rate_hz: float = DEFAULT_RATE_HZ
    # acceleration input: "linear" (gravity-free, g = 0) or "raw" (with gravity, g in the propagation)
    acc_mode: str = "linear"
    gravity_m_s2: float = GRAVITY_M_S2
    # velocity mode: factor on the network's velocity variances (overlapping windows give correlated errors)
    velocity_noise_scale: float = 1.0
    # velocity mode: the updates of the run's first window length (whose windows would reach before the first
    # sample, filled with copies of it: a phone at rest) take the first full window's velocity, turned into their
    # own local frame by the gyro (pdr_core.model.velocity.start_from_first_window); False: the padded windows'
    velocity_start_from_first_window: bool = True
    # numerical safety (docs/errors.md, "Divergence"): diagonal entries of P below p_floor (in each block's own
    # units: rad^2, (m/s)^2, m^2, ...) are raised to it after every step; an update whose Mahalanobis distance
    # squared (y - h)^T S^-1 (y - h) exceeds gate_chi2 is skipped (inf: no gating, the paper's filter)
    p_floor: float = 1e-12
    gate_chi2: float = float("inf")
    # velocity mode: False gives P_diag at the updates only, the rows between them holding the last update's (the
    # per-sample covariance inside the blocks is then not computed, nor checked against p_floor there: the hour at
    # 200 Hz 10-20% faster; the estimates are the same; docs/outputs.md)
    p_diag_every_sample: bool = True
    # gyro bias at the start from the phone's own orientation (/imu/q_device; pdr_core.pipeline.init.device_gyro_bias): used
    # where its significance (|median| over its standard error across 10-s blocks) reaches this on some axis;
    # inf: never, the biases start at zero (the paper's filter)
    device_gyro_bias_min_z: float = float("inf")
    # velocity mode, optional yaw aiding from the phone's own orientation (/imu/q_device; pdr_core.model.velocity.DeviceYaw):
    # every yaw_aid_every-th velocity update, the yaw between the filter's world frame and the phone's is measured
    # against its value at the run's first sample, with this standard deviation (deg; inf: off, the default) and
    # skipped where it disagrees by more than yaw_aid_gate_sigmas standard deviations of its innovation
    yaw_aid_std_deg: float = float("inf")
    yaw_aid_every: int = 10
    yaw_aid_gate_sigmas: float = 3.0
    # the yaw aiding only where the recording's orientation is referenced to north (attribute heading_reference:
    # "magnetic north" or "true north"), whose heading does not drift; false: wherever there is one
    yaw_aid_needs_north: bool = True
    # after this many heading updates in a row outside the gate, the next as many are taken whatever their innovation:
    # the filter's heading is then taken as lost, not the phone's (pdr_core.model.aids.DeviceYaw; 0: a gate without
    # recovery)
    yaw_aid_recover_after: int = 0
    # the magnetic-disturbance test: a yaw update is refused where the phone's heading turned away from its gyro by
    # more than yaw_disturbance_deg over the yaw_disturbance_window_s before it (inf: no test; 8 deg: an undisturbed
    # phone's own heading moves that far in a quarter of the windows, a disturbed one's in 40%, docs/results.md, "The
    # disturbance test's threshold and the steps' weight")
    yaw_disturbance_deg: float = 8.0
    yaw_disturbance_window_s: float = 2.0
    # the phone's heading held steady against its gyro: at each update the heading measured is the phone's, turned by
    # the mean over the updates within yaw_aid_window_s on either side (a centred window; those the disturbance test
    # passed) of how far the phone's heading turned away from its gyro since the run's start, less that turn at the
    # update itself. The compass sets the mean heading, the gyro its changes within the window (0: the phone's heading
    # as it is); pdr_core.model.fusion.compass_turn_rad, docs/results.md, "The phone's heading held steady"
    yaw_aid_window_s: float = 0.0
    # velocity mode, the walker's speed: "fused" (the network's velocity and the step measurement, the network's
    # speed set aside where it disagrees with the steps persistently), "network" (the network alone), "steps" (the
    # network gives the direction, the steps the speed); pdr_core.model.fusion
    speed_source: str = "network"
    # velocity mode, the walking direction relative to the phone: each update's the speed-weighted mean of the
    # network's velocities in the phone's axes over the updates within direction_window_s on either side (a
    # centred window; 0: each window's own direction); pdr_core.model.direction
    direction_window_s: float = 0.0
    # ... and where the phone is held in front (screen up, tilted up to 70 deg on average over those updates) and that
    # mean points within 45 deg of its top edge (the y axis), the top edge's direction added to it with this weight
    # times its length (0: none; 1: both alike); pdr_core.model.direction.top_edge_prior
    flat_forward_weight: float = 0.0
    # the step measurement (pdr_core.model.steps): the window it looks at, Weinberg's constant (m per
    # (m/s^2)^(1/4), fitted on training walks: scripts/fit_step_length.py), the speed's standard deviation
    # step_speed_std_m_s + step_speed_rel_std * speed (a single window's scatter, 0.1 + 0.15 speed, times
    # sqrt(20): the 20 updates a 2-s window spans share its errors; times 1.5 since 2026-12-24: a walker's and a
    # phone's step-length bias lasts longer than a window, docs/results.md "The disturbance test's threshold and the
    # steps' weight"), the zero velocity's where the phone is at rest, the gate
    step_window_s: float = 2.0
    step_weinberg_k: float = 0.40
    step_speed_std_m_s: float = 0.675
    step_speed_rel_std: float = 1.0
    step_still_std_m_s: float = 0.05
    step_gate_sigmas: float = 4.0
    # the consistency test between the two speeds: over the last speed_check_window_s, where the steps show a
    # walking rhythm for at least speed_check_min_walk_s, the network's summed speed over the steps' beyond
    # speed_check_ratio (or under its inverse) marks the network lost there: its speed's variance becomes
    # speed_lost_var_m2_s2 (its direction is kept)
    speed_check_window_s: float = 10.0
    speed_check_min_walk_s: float = 4.0
    speed_check_ratio: float = 1.3
    speed_lost_var_m2_s2: float = 100.0
    # the filter loop's implementation (pdr_core.filter.fast): "numpy" (the reference), "numba" (the per-sample
    # propagation and updates of both modes compiled, pdr_core.filter.compiled; needs the fast extra,
    # pip install 'pdr-iekf[fast]'), "auto" (numba where it is installed, else numpy); the same numbers to rounding
    # error (1e-12)
    backend: str = "auto"
    # the NumPy loop's velocity-mode paths (backend "numpy"): the steps between two updates propagated as one block
    # where at most numpy_block_max_b recordings run together (0: step by step), by preintegration where
    # numpy_preintegrate (false: each inner step in turn, checked as computed); the same numbers to 1e-12
    numpy_block_max_b: int = 4
    numpy_preintegrate: bool = True
    # a velocity run in pieces (streamed, direction_window_s > 0) measures the network of the piece ahead in one
    # background thread while the filter runs over the pieces before: "on", "off" (one after the other in the
    # calling thread), "auto" (on with the compiled loop, which releases the GIL as onnxruntime does; off with the
    # NumPy loop, whose many small calls hold it: the two threads would take turns); the same numbers bit for bit
    network_thread: str = "auto"

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.type in ("tuple[float, float, float]",):
                object.__setattr__(self, f.name, _triple(getattr(self, f.name), f.name))
        if self.acc_mode not in ACC_MODES:
            raise ValueError(f"acc_mode must be one of {ACC_MODES}, not {self.acc_mode!r}")
        for name in ("speed_window_s", "speed_cap_m_s", "rate_hz", "gravity_m_s2", "velocity_noise_scale"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number")
            object.__setattr__(self, name, v)
        for f in dataclasses.fields(self):
            if f.name.startswith(("p0_", "q_", "n0_")) and min(getattr(self, f.name)) < 0:
                raise ValueError(f"{f.name} must not be negative")
        p_floor, gate = float(self.p_floor), float(self.gate_chi2)
        if not (np.isfinite(p_floor) and p_floor >= 0):
            raise ValueError("p_floor must be a finite number >= 0 (0: no floor)")
        if not (gate > 0):  # inf allowed (no gating); NaN refused
            raise ValueError("gate_chi2 must be a positive number or inf (no gating)")
        object.__setattr__(self, "p_floor", p_floor)
        object.__setattr__(self, "gate_chi2", gate)
        z = float(self.device_gyro_bias_min_z)
        if not (z > 0):
            raise ValueError("device_gyro_bias_min_z must be a positive number or inf (never)")
        object.__setattr__(self, "device_gyro_bias_min_z", z)
        ys, yg = float(self.yaw_aid_std_deg), float(self.yaw_aid_gate_sigmas)
        if not (ys > 0) or not (yg > 0):  # inf allowed (off, no gate); NaN refused
            raise ValueError("yaw_aid_std_deg and yaw_aid_gate_sigmas must be positive numbers or inf")
        if int(self.yaw_aid_recover_after) != self.yaw_aid_recover_after or int(self.yaw_aid_recover_after) < 0:
            raise ValueError("yaw_aid_recover_after must be a whole number >= 0 (heading updates)")
        object.__setattr__(self, "yaw_aid_recover_after", int(self.yaw_aid_recover_after))
        if int(self.yaw_aid_every) != self.yaw_aid_every or int(self.yaw_aid_every) < 1:
            raise ValueError("yaw_aid_every must be a positive whole number (velocity updates)")
        object.__setattr__(self, "yaw_aid_std_deg", ys)
        object.__setattr__(self, "yaw_aid_gate_sigmas", yg)
        object.__setattr__(self, "yaw_aid_every", int(self.yaw_aid_every))
        if self.speed_source not in SPEED_SOURCES:
            raise ValueError(f"speed_source must be one of {SPEED_SOURCES}, not {self.speed_source!r}")
        for name in ("step_window_s", "step_weinberg_k", "step_speed_std_m_s", "step_still_std_m_s", "step_gate_sigmas", "speed_check_window_s", "speed_check_ratio", "speed_lost_var_m2_s2", "yaw_disturbance_window_s", "yaw_disturbance_deg"):
            v = float(getattr(self, name))
            if not (v > 0):  # inf allowed where it means "none"
                raise ValueError(f"{name} must be a positive number")
            object.__setattr__(self, name, v)
        for name in ("step_speed_rel_std", "speed_check_min_walk_s", "direction_window_s", "flat_forward_weight", "yaw_aid_window_s"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0")
            object.__setattr__(self, name, v)
        if self.speed_check_ratio < 1:
            raise ValueError("speed_check_ratio must be at least 1")
        if not isinstance(self.yaw_aid_needs_north, (bool, np.bool_)):
            raise ValueError("yaw_aid_needs_north must be true or false")
        object.__setattr__(self, "yaw_aid_needs_north", bool(self.yaw_aid_needs_north))
        if isinstance(self.numpy_block_max_b, (bool, np.bool_)) or int(self.numpy_block_max_b) != self.numpy_block_max_b or self.numpy_block_max_b < 0:
            raise ValueError("numpy_block_max_b must be a whole number >= 0 (recordings; 0: step by step)")
        object.__setattr__(self, "numpy_block_max_b", int(self.numpy_block_max_b))
        if not isinstance(self.numpy_preintegrate, (bool, np.bool_)):
            raise ValueError("numpy_preintegrate must be true or false")
        object.__setattr__(self, "numpy_preintegrate", bool(self.numpy_preintegrate))
        if self.network_thread not in NETWORK_THREADS:
            raise ValueError(f"network_thread must be one of {NETWORK_THREADS}, not {self.network_thread!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, not {self.backend!r}")
        if self.backend == "numba" and importlib.util.find_spec("numba") is None:
            raise ValueError("backend 'numba' needs numba, which is not installed (the fast extra: pip install 'pdr-iekf[fast]'; or backend 'auto')")
        if not isinstance(self.velocity_start_from_first_window, (bool, np.bool_)):
            raise ValueError("velocity_start_from_first_window must be true or false")
        object.__setattr__(self, "velocity_start_from_first_window", bool(self.velocity_start_from_first_window))

    # --- derived matrices --------------------------------------------------------------------------
    @property
    def P0(self) -> np.ndarray:
        """Initial covariance, (18, 18)."""
        return np.diag(
            np.concatenate(
                [self.p0_rot_rad2, self.p0_vel_m2_s2, self.p0_pos_m2, self.p0_bg_rad2_s2, self.p0_ba_m2_s4, self.p0_rbi_rad2]
            )
        )

    @property
    def Q(self) -> np.ndarray:
        """Process noise spectral density, (15, 15)."""
        return np.diag(np.concatenate([self.q_gyro, self.q_acc, self.q_bg_walk, self.q_ba_walk, self.q_rbi_walk]))

    @property
    def N0(self) -> np.ndarray:
        """Nominal pseudo-measurement noise diagonal, (3,)."""
        return np.asarray(self.n0_m2_s2, dtype=float)

    @property
    def gravity_w(self) -> np.ndarray:
        """Gravity in the world frame used by the propagation: zero in ``linear`` mode."""
        g = self.gravity_m_s2 if self.acc_mode == "raw" else 0.0
        return np.array([0.0, 0.0, -g])

    def replace(self, **changes: Any) -> "FilterConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: "str | os.PathLike[str] | None" = None) -> "FilterConfig":
        return dataclass_from_dict(cls, d, source)

    @classmethod
    def from_toml(cls, path: "str | os.PathLike[str]") -> "FilterConfig":
        """Load from a TOML file: its ``[filter]`` table, or its top level when there is no such table
        (keys = field names; missing keys keep the defaults)."""
        return dataclass_from_dict(cls, toml_section(path, "filter"), path)


# the defaults of the velocity mode where they differ from the paper's (docs/velocity.md): the raw acceleration
# mode, so that the filter estimates its tilt from gravity, and an accelerometer noise density that admits what
# integrating a phone's accelerometer really costs (tilt errors of a degree or two, clipping at 2 g when
# running), so that the learned velocity, not the integration, holds the velocity; the gyro bias from the phone's
# orientation; and a start of unknown velocity (device, waypoints) with 1 (m/s)^2 horizontally, so that a walk that
# starts in motion is believed at once
# and the fusion (pdr_core.model.fusion): the network's velocity, the steps and, where the recording's orientation is
# referenced to north, the phone's heading (5 deg, gated, with the magnetic-disturbance test; after 3 refusals in a
# row the next 3 are taken: docs/results.md, "The heading gate"); the network's walking direction relative to the
# phone averaged over 30 s on either side (docs/results.md, "The walking direction held steady"), a phone held in front
# pointing its top edge forward as much (docs/results.md, "The phone's top edge"), and the phone's heading held
# steady against its gyro over 30 s on either side (docs/results.md, "The phone's heading held steady")
VELOCITY_MODE_DEFAULTS: dict[str, Any] = {
    "acc_mode": "raw",
    "q_acc": (1e-1, 1e-1, 1e-1),
    "device_gyro_bias_min_z": 20.0,
    "p0_vel_assumed_m2_s2": (1.0, 1.0, 1e-5),
    "speed_source": "fused",
    "yaw_aid_std_deg": 5.0,
    "yaw_aid_recover_after": 3,
    "direction_window_s": 30.0,
    "flat_forward_weight": 1.0,
    "yaw_aid_window_s": 30.0,
}


# each filter mode's keys that differ from FilterConfig's own defaults (the paper's constants); the modes themselves
# are pdr_core.model.modes, whose defaults() reads this table
MODE_DEFAULTS: dict[str, dict[str, Any]] = {"paper": {}, "velocity": VELOCITY_MODE_DEFAULTS}


def mode_defaults(mode: str) -> FilterConfig:
    """The default configuration of a filter mode: ``paper`` (the paper's constants) or ``velocity``."""
    try:
        keys = MODE_DEFAULTS[mode]
    except (KeyError, TypeError):
        raise ValueError(f"unknown filter mode {mode!r} ({', '.join(MODE_DEFAULTS)})") from None
    return FilterConfig(**keys)


def toml_section(path: "str | os.PathLike[str]", section: str) -> dict[str, Any]:
    """The table ``section`` of a TOML file, or the whole file when it has no tables at all."""
    try:
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(path, "no such configuration file") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a configuration file") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(path, f"not valid TOML ({e})") from None
    tables = [k for k, v in d.items() if isinstance(v, dict)]
    if not tables:
        return d
    if set(d) - set(tables):
        loose = sorted(set(d) - set(tables))
        raise InputError(path, f"key(s) outside a table: {', '.join(loose)} (put them under [{section}])")
    return dict(d.get(section, {}))


def dataclass_from_dict(cls, d: dict[str, Any], source: "str | os.PathLike[str] | None" = None):
    """``cls(**d)`` for a frozen configuration dataclass; unknown keys and bad values are an InputError."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise InputError(source, f"unknown configuration key(s): {', '.join(unknown)}")
    try:
        return cls(**d)
    except (TypeError, ValueError) as e:
        raise InputError(source, f"bad configuration: {e}") from None
