"""Measurement models for the invariant EKF, all with one interface (:class:`MeasurementModel`).

A model predicts ``h(state)`` and its Jacobian, and produces the measured value ``y`` at each step
from an explicit memory (arrays) that the filter loop passes in and gets back: models are pure, so a
replica in another array library can mirror them line by line.

:class:`BodyVelocityPseudo` is the paper's pseudo-measurement (method.md, "Pseudo-measurements"):
the IMU velocity in the walker's body frame is ``[v_fw, 0, 0]``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import numpy as np

from pdr_core.config import MEAS_DIM, STATE_DIM, ErrorState, FilterConfig
from pdr_core.filter.iekf import State
from pdr_core.filter.lie import hat

E = ErrorState


class MeasurementModel(Protocol):
    """Interface of a measurement model used by :func:`pdr_core.filter.loop.filter_step`.

    At each step the loop calls ``measure`` (the measured value, from the propagated state and the
    memory; None: no update at this step), ``predict`` (``h`` and ``H`` at the propagated state), the
    update, then ``remember`` with the updated state. ``init_memory`` gives the memory for the initial state (sample 0).
    """

    dim: int

    def init_memory(self, state0: State, t0_s: np.ndarray) -> Any: ...

    def measure(self, state: State, memory: Any, t_s: np.ndarray) -> np.ndarray | None: ...

    def predict(self, state: State, memory: Any = None) -> tuple[np.ndarray, np.ndarray]: ...

    def remember(self, state: State, memory: Any, t_s: np.ndarray) -> Any: ...


class SpeedMemory(NamedTuple):
    """Ring buffer of the filter's past horizontal positions, for the forward-speed measurement.

    Attributes
    ----------
    p_h_m : (B, K, 2) horizontal positions (x, y) of the last K samples, world frame, m.
    t_s : (B, K) their times, s.
    head : () int, the slot written next; once ``count >= K`` it holds the sample K steps back.
    count : () int, samples written so far.
    v_fw0_m_s : (B,) forward speed used until K samples are stored, m/s.
    """

    p_h_m: np.ndarray
    t_s: np.ndarray
    head: np.ndarray
    count: np.ndarray
    v_fw0_m_s: np.ndarray


def speed_window_samples(cfg: FilterConfig) -> int:
    """Number of samples K spanned by the speed window, ``round(cfg.speed_window_s * cfg.rate_hz)``."""
    return max(1, int(round(cfg.speed_window_s * cfg.rate_hz)))


def init_speed_memory(
    state0: State, t0_s: np.ndarray | float, cfg: FilterConfig, v_fw0_m_s: np.ndarray | None = None
) -> SpeedMemory:
    """Memory holding the initial sample; ``v_fw0_m_s`` (B,) defaults to the horizontal speed of ``state0.v_w``."""
    B = state0.p_w.shape[0]
    K = speed_window_samples(cfg)
    if v_fw0_m_s is None:
        v_fw0_m_s = np.linalg.norm(state0.v_w[:, :2], axis=-1)
    p_h = np.repeat(state0.p_w[:, None, :2], K, axis=1)
    t = np.repeat(np.broadcast_to(np.asarray(t0_s, dtype=float), (B,))[:, None], K, axis=1)
    memory = SpeedMemory(p_h, t, np.int64(0), np.int64(0), np.broadcast_to(np.asarray(v_fw0_m_s, float), (B,)).copy())
    return push_speed_memory(memory, state0.p_w, t[:, 0])


def push_speed_memory(memory: SpeedMemory, p_w: np.ndarray, t_s: np.ndarray) -> SpeedMemory:
    """Store position ``p_w`` (B, 3) at time ``t_s`` (B,) in the slot ``head`` and advance it (a new memory)."""
    K = memory.p_h_m.shape[1]
    p_h = memory.p_h_m.copy()
    t = memory.t_s.copy()
    p_h[:, memory.head] = p_w[:, :2]
    t[:, memory.head] = t_s
    return memory._replace(p_h_m=p_h, t_s=t, head=(memory.head + 1) % K, count=memory.count + 1)


def forward_speed(memory: SpeedMemory, p_w: np.ndarray, t_s: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    """Measured forward speed (B,), m/s.

    Horizontal distance from the stored position K samples back to ``p_w`` (B, 3), divided by the time
    between them (the window, ``cfg.speed_window_s``, on a uniform clock at ``cfg.rate_hz``), capped
    at ``cfg.speed_cap_m_s``; the initial speed while fewer than K samples are stored.
    """
    full = memory.count >= memory.p_h_m.shape[1]
    p_old = memory.p_h_m[:, memory.head]
    span_s = np.where(full, t_s - memory.t_s[:, memory.head], 1.0)
    d = p_w[:, :2] - p_old
    dist_m = np.sqrt((d * d).sum(-1))
    v_fw = np.where(full, dist_m / span_s, memory.v_fw0_m_s)
    return np.minimum(v_fw, cfg.speed_cap_m_s)


class BodyVelocityPseudo:
    """Body-frame velocity pseudo-measurement ``y = [v_fw, 0, 0]``, ``h(x) = (R_wi R_bi)^T v_w``.

    Jacobian (right-invariant error, ``R_bi = R_bi_hat exp(xi_c)``): ``H[V] = (R_wi R_bi)^T``,
    ``H[RBI] = skew(h)``, zero elsewhere (h does not depend on xi_R, exactly).
    """

    dim = MEAS_DIM
    # the fast loop (pdr_core.filter.fast) runs this model itself (a subclass runs the reference loop)
    fast_path = "pseudo"

    def __init__(self, cfg: FilterConfig, v_fw0_m_s: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.v_fw0_m_s = v_fw0_m_s

    def h(self, state: State) -> np.ndarray:
        """Predicted body-frame velocity (B, 3), m/s."""
        return self.predict(state)[0]

    def jacobian(self, state: State) -> np.ndarray:
        """H (B, 3, 18)."""
        return self.predict(state)[1]

    def predict(self, state: State, memory: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """``h`` (B, 3) and ``H`` (B, 3, 18) from one evaluation of ``(R_wi R_bi)^T`` (no memory needed)."""
        R_bw = (state.R_wi @ state.R_bi).mT
        h = (R_bw @ state.v_w[:, :, None])[:, :, 0]
        H = np.zeros(h.shape[:1] + (self.dim, STATE_DIM))
        H[:, :, E.V] = R_bw
        H[:, :, E.RBI] = hat(h)
        return h, H

    def init_memory(self, state0: State, t0_s: np.ndarray | float) -> SpeedMemory:
        return init_speed_memory(state0, t0_s, self.cfg, self.v_fw0_m_s)

    def measure(self, state: State, memory: SpeedMemory, t_s: np.ndarray) -> np.ndarray:
        """``[v_fw, 0, 0]`` (B, 3) with v_fw from the propagated position and the stored one a window back."""
        y = np.zeros((state.p_w.shape[0], self.dim))
        y[:, 0] = forward_speed(memory, state.p_w, t_s, self.cfg)
        return y

    def remember(self, state: State, memory: SpeedMemory, t_s: np.ndarray) -> SpeedMemory:
        """Store the updated position."""
        return push_speed_memory(memory, state.p_w, t_s)


def row_gain(P: np.ndarray, H: np.ndarray, innovation: np.ndarray, var: np.ndarray, at: np.ndarray, gate_sigmas: "float | np.ndarray"):
    """One scalar row's update from P (B, 18, 18): the gain ``K`` (B, 18) and ``S`` (B,) (both zero where not taken), the
    recordings that take it (``at``, finite, inside the gate) and those it gates (B,) bool."""
    PH = (P @ H[:, :, None])[:, :, 0]
    S = np.einsum("bi,bi->b", PH, H) + var
    with np.errstate(invalid="ignore"):
        ok = at & np.isfinite(innovation) & np.isfinite(S) & (S > 0)
        inside = innovation * innovation <= gate_sigmas**2 * S
    take = ok & inside
    return np.where(take[:, None], PH / np.where(take, S, 1.0)[:, None], 0.0), np.where(take, S, 0.0), take, ok & ~inside
