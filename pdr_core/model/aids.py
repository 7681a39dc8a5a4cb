"""Scalar measurements that update the velocity mode's filter after the network's velocity, at its updates.

Each aid is an object with ``rows`` scalar rows per velocity update and one interface, used by the reference
loop (:mod:`pdr_core.filter.loop`) and the fast loop (:mod:`pdr_core.filter.fast`) alike:

- ``at`` (B, E, rows) bool: which rows of which update it measures; ``any_at`` (E,): whether update e has any;
- ``predict(R_wi, v_w, e, j)``: for row ``j`` at update ``e``, from the current estimate (R_wi (B, 3, 3),
  v_w (B, 3)): the prediction ``h`` (B,), the innovation ``y - h`` (B,), the Jacobian ``H`` (B, 18) of the
  right-invariant error (:class:`pdr_core.config.ErrorState`) and the variance (B,);
- ``gate_sigmas``: a row whose innovation exceeds that many standard deviations of its prediction is skipped;
- ``n_used`` / ``n_gated`` (B,): the rows taken and skipped so far (what the result reports).

The two shipped aids' ``predict`` and ``count`` also exist compiled (:func:`pdr_core.filter.compiled.aid_updates`,
the same numbers to 1e-12), which the compiled loop runs itself; the class's own ``compiled_as`` names that code (a
subclass does not inherit it: its ``predict`` runs in Python, as any other aid's).

The rows are processed one after the other (a sequential Kalman update, each at the state the previous one left).
:func:`pdr_core.filter.measurements.row_gain` is the update's arithmetic, shared by both loops.

The aids:

- :class:`DeviceYaw`: the phone's own north-referenced heading (``/imu/q_device``), with a magnetic-disturbance test;
- :class:`StepSpeed`: the walker's horizontal speed from the steps (:mod:`pdr_core.model.steps`), or zero horizontal
  velocity where the phone is at rest.
"""

from __future__ import annotations

import numpy as np

from pdr_core.config import STATE_DIM, ErrorState

E = ErrorState


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (rad) into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class _Aid:
    rows = 1
    name = "aid"

    def _init_counts(self) -> None:
        self.any_at = self.at.any(axis=(0, 2))
        B = self.at.shape[0]
        self.n_used = np.zeros((B, self.rows), dtype=np.int64)
        self.n_gated = np.zeros((B, self.rows), dtype=np.int64)

    def count(self, j: int, take: np.ndarray, gated: np.ndarray) -> None:
        self.n_used[:, j] += take
        self.n_gated[:, j] += gated


def _linear_rows(v_w: np.ndarray, a_w: np.ndarray) -> np.ndarray:
    """H (B, 18) of ``h = a^T v_w`` for a fixed world direction ``a`` (B, 3): with the right-invariant error
    ``v = exp(xi_R) v_hat + J xi_v``, ``H[R] = (v x a)^T``, ``H[V] = a^T``."""
    H = np.zeros((v_w.shape[0], STATE_DIM))
    (v0, v1, v2), (a0, a1, a2) = v_w.T, a_w.T  # v x a by components: np.cross's numbers at a tenth of its cost
    H[:, E.R.start] = v1 * a2 - v2 * a1
    H[:, E.R.start + 1] = v2 * a0 - v0 * a2
    H[:, E.R.start + 2] = v0 * a1 - v1 * a0
    H[:, E.V] = a_w
    return H


class DeviceYaw(_Aid):
    """The yaw between the filter's world frame and the phone's (``M = R_wi R_di^T``, ``R_di`` the phone's
    orientation, world from IMU), a turn about the vertical that does not change while both are right, measured
    against its value at the run's first sample: ``h(x) = yaw(R_wi R_di^T)``, ``y = yaw0``, innovation wrapped to
    [-pi, pi). With the left (world-frame) rotation error ``R_wi = exp(xi_R) R_wi_hat``,
    ``H[R] = [(a M21 - b M20) / r^2, -(b M21 + a M20) / r^2, 1]`` with ``a = M10 - M01``, ``b = M00 + M11``,
    ``r^2 = a^2 + b^2``, zero elsewhere.

    Parameters
    ----------
    at : (B, E) bool, the velocity updates that carry a yaw update (off where the magnetic-disturbance test fails).
    R_di : (B, E, 3, 3) the phone's orientation at those samples.
    yaw0_rad : (B,) the yaw of ``R_wi R_di^T`` at the run's first sample.
    var_rad2 : its variance; gate_sigmas : the gate (inf: none).
    disturbed : (B, E) bool, the updates the disturbance test refused (counted, never measured).
    recover_after : after this many heading updates in a row outside the gate, the next as many are taken whatever
        their innovation (the filter's heading, which the network's direction also turns, is then taken as lost, not
        the phone's: the disturbance test, not the gate, is what refuses a disturbed compass); 0: never.
    gated_run : (B,) where each recording stands in that count (:attr:`gated_run` of the previous piece's aid).
    """

    name = "heading"
    compiled_as = "yaw"  # pdr_core.filter.compiled's code of predict and count (this class only, not a subclass)

    def __init__(self, at, R_di, yaw0_rad, var_rad2: float, gate_sigmas: float, disturbed=None, recover_after: int = 0, gated_run=None) -> None:
        at = np.asarray(at, dtype=bool)
        self.R_di = np.asarray(R_di, dtype=float)
        self.yaw0_rad = np.asarray(yaw0_rad, dtype=float)
        if at.ndim != 2 or self.R_di.shape != at.shape + (3, 3) or self.yaw0_rad.shape != at.shape[:1]:
            raise ValueError(f"at must be (B, E), R_di (B, E, 3, 3) and yaw0_rad (B,), not {at.shape}, {self.R_di.shape}, {self.yaw0_rad.shape}")
        self.at = at[:, :, None]
        self.var_rad2, self.gate = float(var_rad2), float(gate_sigmas)  # the configured gate
        self.disturbed = np.zeros(at.shape, dtype=bool) if disturbed is None else np.asarray(disturbed, dtype=bool)
        self.recover_after = int(recover_after)
        self.gated_run = np.zeros(at.shape[0], dtype=np.int64) if gated_run is None else np.array(gated_run, dtype=np.int64)
        if self.gated_run.shape != at.shape[:1]:
            raise ValueError(f"gated_run must be (B,) = {at.shape[:1]}, not {self.gated_run.shape}")
        self._init_counts()

    @classmethod
    def from_config(cls, at, R_di, yaw0_rad, cfg, disturbed=None, gated_run=None) -> "DeviceYaw":
        """With the variance, gate and recovery of ``cfg`` (``yaw_aid_std_deg``, ``yaw_aid_gate_sigmas``,
        ``yaw_aid_recover_after``)."""
        return cls(at, R_di, yaw0_rad, np.radians(cfg.yaw_aid_std_deg) ** 2, cfg.yaw_aid_gate_sigmas, disturbed, cfg.yaw_aid_recover_after, gated_run)

    @property
    def gate_sigmas(self) -> np.ndarray:
        """The gate of each recording's next update (B,): none while it recovers."""
        k = self.recover_after
        return np.where((k > 0) & (self.gated_run >= k), np.inf, self.gate)

    def count(self, j: int, take: np.ndarray, gated: np.ndarray) -> None:
        """The counts, and the recovery's: a gated update adds one, a taken one inside the gate ends the count; the
        ``recover_after`` updates taken while it recovers add one each, and the count starts again after them."""
        super().count(j, take, gated)
        k = self.recover_after
        if k <= 0:
            return
        r = self.gated_run
        recovering = r >= k
        r = np.where(gated, r + 1, np.where(take & ~recovering, 0, np.where(take & recovering, r + 1, r)))
        self.gated_run = np.where(r >= 2 * k, 0, r)

    def predict(self, R_wi: np.ndarray, v_w: np.ndarray | None, e: int, j: int = 0):
        M = R_wi @ self.R_di[:, e].mT
        a = M[:, 1, 0] - M[:, 0, 1]
        b = M[:, 0, 0] + M[:, 1, 1]
        r2 = a * a + b * b
        H = np.zeros((R_wi.shape[0], STATE_DIM))
        H[:, E.R] = np.stack([(a * M[:, 2, 1] - b * M[:, 2, 0]) / r2, -(b * M[:, 2, 1] + a * M[:, 2, 0]) / r2, np.ones_like(a)], axis=-1)
        h = np.arctan2(a, b)
        return h, wrap_angle(self.yaw0_rad - h), H, np.full(h.shape, self.var_rad2)


class StepSpeed(_Aid):
    """The step measurement (:mod:`pdr_core.model.steps`). Where the steps show a walking rhythm, row 0 measures the
    walker's speed along the network's walking direction: ``h = a^T v_w`` with ``a = R_wi R_dir x`` the world
    direction of the network's velocity (``R_dir``: its L frame turned so that x lies along that velocity), so that
    ``H[V] = a^T`` and ``H[R] = 0`` exactly (the direction turns with the estimate, as the network's measurement
    does); where the network's speed is under :data:`MIN_DIRECTION_M_S` (no direction) the speed along the
    estimate's own horizontal velocity, ``h = |v_h|`` (``H[R] = (v x a)^T``, ``H[V] = a^T``, ``a = v_h / |v_h|``),
    skipped while that is under :data:`MIN_DIRECTION_M_S` too. Where the phone is at rest, rows 0 and 1 measure
    ``v_x = 0`` and ``v_y = 0``.

    Parameters
    ----------
    speed_m_s, std_m_s : (B, E) the step measurement and its standard deviation (NaN: none).
    walking, still : (B, E) bool.
    gate_sigmas : the gate.
    R_dir : (B, E, 3, 3) IMU-from-walking-direction frames; dir_ok : (B, E) bool, where the network gave a direction.
    """

    rows = 2
    name = "steps"
    compiled_as = "steps"  # pdr_core.filter.compiled's code of predict and count (this class only, not a subclass)
    MIN_DIRECTION_M_S = 0.2

    def __init__(self, speed_m_s, std_m_s, walking, still, gate_sigmas: float, R_dir=None, dir_ok=None) -> None:
        self.speed_m_s = np.asarray(speed_m_s, dtype=float)
        self.var = np.asarray(std_m_s, dtype=float) ** 2
        self.walking = np.asarray(walking, dtype=bool)
        self.still = np.asarray(still, dtype=bool) & ~self.walking
        if self.speed_m_s.ndim != 2 or not (self.speed_m_s.shape == self.var.shape == self.walking.shape == self.still.shape):
            raise ValueError("speed_m_s, std_m_s, walking and still must all be (B, E)")
        self.R_dir = None if R_dir is None else np.asarray(R_dir, dtype=float)
        self.dir_ok = np.zeros(self.walking.shape, dtype=bool) if dir_ok is None else np.asarray(dir_ok, dtype=bool)
        self.at = np.stack([self.walking | self.still, self.still], axis=-1)
        self.gate_sigmas = float(gate_sigmas)
        self._init_counts()

    def predict(self, R_wi: np.ndarray, v_w: np.ndarray, e: int, j: int = 0):
        B = v_w.shape[0]
        still = self.still[:, e]
        a = np.zeros((B, 3))
        speed = np.hypot(v_w[:, 0], v_w[:, 1])
        along_net = (~still) & self.dir_ok[:, e] if j == 0 else np.zeros(B, dtype=bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            if j == 0:
                a[:, 0] = np.where(still, 1.0, v_w[:, 0] / speed)
                a[:, 1] = np.where(still, 0.0, v_w[:, 1] / speed)
                if np.any(along_net):
                    a_net = (R_wi @ self.R_dir[:, e])[:, :, 0]
                    a = np.where(along_net[:, None], a_net, a)
            else:
                a[:, 1] = 1.0
        if not np.isfinite(a).all():  # (nan_to_num costs tens of microseconds even where there is nothing to replace)
            a = np.nan_to_num(a)
        h = np.einsum("bi,bi->b", a, v_w)
        y = np.where(still, 0.0, self.speed_m_s[:, e])
        innovation = y - h
        if j == 0:  # no direction to measure a speed along: no update (neither taken nor gated)
            innovation = np.where(still | along_net | (speed >= self.MIN_DIRECTION_M_S), innovation, np.nan)
        H = _linear_rows(v_w, a)
        H[along_net, E.R] = 0.0
        return h, innovation, H, self.var[:, e]
